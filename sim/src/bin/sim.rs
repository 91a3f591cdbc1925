//! `sim`: replay action files through the paper's environments or a Gymnasium one, with or
//! without a shield model in front, or run a scripted demo.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use sim::metrics::episode_metrics;
use sim::perturbation::{Attack, Perturbation};
use sim::policy::{ActMode, HazardSeeker, expert};
use sim::runner::EpisodeConfig;
use sim::{Dynamics, Env, EnvKind, EnvName, Source, Summary, World, run_episode};

#[derive(Parser)]
#[command(name = "sim", version, about = "AdvEx-RL software-in-the-loop simulator")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Replay an action file from a given start state; prints one JSON object per step.
    ///
    /// Each output line is {"t","state","action","reward","constraint","done"}: `state` is the
    /// post-step state, `action` the clipped action the plant executed, `reward` the reference's
    /// reward (pre-step in Navigation). Stops at `done` or at the end of the file.
    ///
    /// With `--env gym:ENV_ID` the environment is a Gymnasium one, run in a child Python process
    /// (ADVEX_PYTHON, else .venv/bin/python, else python3) and reset with `--seed`; each line is
    /// {"t","obs","action","reward","cost","terminated","truncated"}, the first (t = -1) the
    /// reset's observation.
    ///
    /// With `--model FILE` (a shield model, `host-trainer export`'s file) every action is the
    /// task's proposal to the fixed-point shield, as the firmware runs it, and the environment
    /// executes the shield's decision: each line then also has `proposed`, `source` (Task,
    /// Safety, Blended, Retreat or FailSafe) and `q_fixed`, and `action` is what was executed.
    #[command(
        after_long_help = "Examples:\n  printf '1,0\\n1,0.5\\n' | sim rollout --env nav1 --start=-50,0 --actions - --noise-scale 0\n  printf '1,-1\\n1,1\\n' | sim rollout --env gym:SafetyCarGoal1-v0 --seed 5 --actions -\n  sim rollout --env gym:SafetyCarGoal1-v0 --seed 5 --actions drive.txt --model car-goal.bin"
    )]
    Rollout {
        /// Environment: nav1, nav2, maze, or gym:ENV_ID (a Gymnasium environment).
        #[arg(long, value_parser = parse_env)]
        env: EnvName,
        /// Start state as `X,Y` (the paper's environments).
        #[arg(long, value_parser = parse_pair, allow_hyphen_values = true)]
        start: Option<[f64; 2]>,
        /// File with one action per line, its components comma-separated (`ax,ay` in the paper's
        /// environments; `-` for stdin); blank lines and `#` comments are skipped.
        #[arg(long)]
        actions: PathBuf,
        /// Python files to import before a Gymnasium environment is made (to register it).
        #[arg(long = "import", value_name = "FILE.py")]
        imports: Vec<PathBuf>,
        /// Multiplier on the Navigation noise std (sigma = 0.05 * S); 0 makes the run
        /// deterministic. The maze has no noise.
        #[arg(long, default_value_t = 1.0, allow_hyphen_values = true)]
        noise_scale: f64,
        /// Actuator gain (the plant executes gain * clip(a)); the same option as `host-trainer
        /// eval`'s.
        #[arg(long = "actuator-gain", visible_alias = "gain", default_value_t = 1.0, allow_hyphen_values = true)]
        gain: f64,
        /// One-step actuator delay (as `host-trainer eval --action-delay`).
        #[arg(long = "action-delay", visible_alias = "delay")]
        delay: bool,
        /// Seed of the process noise (the paper's environments) or of the reset (Gymnasium's).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// A shield model: the actions are proposals it judges, and it decides what is executed.
        #[arg(long, value_name = "FILE")]
        model: Option<PathBuf>,
    },
    /// Scripted demo: an expert controller under random and adversarial (AAA, with a scripted
    /// hazard-seeking adversary) perturbations at the paper's rates, in all three environments,
    /// with the paper's metrics. No learning involved: it shows the harness, not the shield.
    #[command(after_long_help = "Example:\n  sim demo")]
    Demo {
        /// Episodes per setting.
        #[arg(long, default_value_t = 100)]
        episodes: u64,
        /// First episode seed (episode i uses seed + i).
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
}

fn parse_env(text: &str) -> Result<EnvName, String> {
    text.parse::<EnvName>().map_err(|e| e.to_string())
}

fn parse_values(text: &str) -> Result<Vec<f64>, String> {
    text.split(',')
        .map(str::trim)
        .map(|s| {
            let v: f64 = s.parse().map_err(|_| format!("`{s}` is not a number"))?;
            if v.is_finite() { Ok(v) } else { Err(format!("`{s}` is not finite")) }
        })
        .collect()
}

fn parse_pair(text: &str) -> Result<[f64; 2], String> {
    let values = parse_values(text)?;
    <[f64; 2]>::try_from(values).map_err(|_| format!("expected two comma-separated numbers `X,Y`, got `{text}`"))
}

fn read_actions(path: &PathBuf) -> Result<Vec<[f64; 2]>, String> {
    read_lines(path, parse_pair)
}

fn read_lines<T>(path: &PathBuf, parse: impl Fn(&str) -> Result<T, String>) -> Result<Vec<T>, String> {
    let reader: Box<dyn BufRead> = if path.as_os_str() == "-" {
        Box::new(BufReader::new(std::io::stdin()))
    } else {
        let file = std::fs::File::open(path).map_err(|e| format!("cannot open {}: {e}", path.display()))?;
        Box::new(BufReader::new(file))
    };
    let mut actions = Vec::new();
    for (i, line) in reader.lines().enumerate() {
        let line = line.map_err(|e| format!("{}: cannot read line {}: {e}", path.display(), i + 1))?;
        let content = line.split('#').next().unwrap_or("").trim();
        if content.is_empty() {
            continue;
        }
        let action = parse(content).map_err(|e| format!("{} line {}: {e}", path.display(), i + 1))?;
        actions.push(action);
    }
    Ok(actions)
}

/// Scratch width of the shield `--model` loads: every layer and network input up to it.
const SHIELD_WIDTH: usize = 128;

/// The model file of `--model`, read whole (the shield borrows its arrays from the bytes).
fn read_model(path: Option<&Path>) -> Result<Option<(Vec<u8>, &Path)>, String> {
    path.map(|p| Ok((std::fs::read(p).map_err(|e| format!("cannot read the shield model {}: {e}", p.display()))?, p)))
        .transpose()
}

/// The fixed-point shield of `--model`'s file, if any, checked against the environment's
/// dimensions.
fn shield_of<'a>(
    model: &'a Option<(Vec<u8>, &Path)>,
    obs_dim: usize,
    act_dim: usize,
) -> Result<Option<shared_model::FixedShield<'a, SHIELD_WIDTH>>, String> {
    let Some((bytes, path)) = model else { return Ok(None) };
    let model = shared_model::Model::parse(bytes)
        .map_err(|e| format!("the shield model {} is not valid: {e}", path.display()))?;
    let (n, m) = (model.spec().obs_len(), model.spec().act_len());
    if (n, m) != (obs_dim, act_dim) {
        return Err(format!(
            "the shield model {} takes {n} observations and {m} actions; the environment has {obs_dim} and {act_dim}",
            path.display()
        ));
    }
    let width = model.required_width();
    shared_model::FixedShield::new(model).map(Some).map_err(|e| {
        format!("the shield model {} needs a scratch of width {width}, over {SHIELD_WIDTH} ({e})", path.display())
    })
}

/// What the shield made of one proposal.
#[derive(serde::Serialize)]
struct Judged {
    proposed: Vec<f64>,
    source: Source,
    q_fixed: Option<i32>,
}

/// The executed action for `proposed` in `obs`: the proposal itself without a shield, else the
/// shield's decision (inputs cross as `f32`, as on the firmware).
fn decide(
    shield: Option<&shared_model::FixedShield<'_, SHIELD_WIDTH>>,
    obs: &[f64],
    proposed: &[f64],
) -> (Vec<f64>, Option<Judged>) {
    let Some(shield) = shield else { return (proposed.to_vec(), None) };
    let obs: Vec<f32> = obs.iter().map(|&v| v as f32).collect();
    let act: Vec<f32> = proposed.iter().map(|&v| v as f32).collect();
    let d = shield.decide(&obs, &act);
    let executed = d.action.as_slice().iter().map(|&v| f64::from(v)).collect();
    (executed, Some(Judged { proposed: proposed.to_vec(), source: d.source(), q_fixed: d.q_fixed }))
}

#[derive(serde::Serialize)]
struct StepLine {
    t: usize,
    state: [f64; 2],
    action: [f64; 2],
    reward: f64,
    constraint: bool,
    done: bool,
    #[serde(flatten, skip_serializing_if = "Option::is_none")]
    shield: Option<Judged>,
}

fn rollout(
    kind: EnvKind,
    start: [f64; 2],
    actions: &PathBuf,
    dynamics: Dynamics,
    seed: u64,
    model: Option<&Path>,
) -> Result<(), String> {
    let actions = read_actions(actions)?;
    let mut env = World::new(kind, dynamics, seed).map_err(|e| e.to_string())?;
    let model = read_model(model)?;
    let shield = shield_of(&model, env.spec().obs_dim, env.spec().act_dim)?;
    env.set_state(start);
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    for (t, &a) in actions.iter().enumerate() {
        let (executed, judged) = decide(shield.as_ref(), &env.state(), &a);
        let executed = <[f64; 2]>::try_from(executed).map_err(|_| "the shield returned a wrong-sized action")?;
        let step = env.step(executed);
        let line = StepLine {
            t,
            state: step.next_state,
            action: step.action,
            reward: step.reward,
            constraint: step.constraint,
            done: step.done,
            shield: judged,
        };
        let json = serde_json::to_string(&line).map_err(|e| e.to_string())?;
        writeln!(out, "{json}").map_err(|e| format!("cannot write output: {e}"))?;
        if step.done {
            break;
        }
    }
    Ok(())
}

#[derive(serde::Serialize)]
struct GymLine<'a> {
    t: i64,
    obs: &'a [f64],
    action: Option<&'a [f64]>,
    reward: f64,
    cost: f64,
    terminated: bool,
    truncated: bool,
    goal: bool,
    #[serde(flatten, skip_serializing_if = "Option::is_none")]
    shield: Option<Judged>,
}

fn gym_rollout(
    id: &str,
    imports: Vec<PathBuf>,
    actions: &PathBuf,
    seed: u64,
    model: Option<&Path>,
) -> Result<(), String> {
    let actions = read_lines(actions, parse_values)?;
    let options =
        sim::bridge::BridgeOptions { imports, ..sim::bridge::BridgeOptions::new(sim::bridge::default_python()) };
    let mut env = sim::bridge::GymEnv::spawn(id, &options).map_err(|e| e.to_string())?;
    let model = read_model(model)?;
    let shield = shield_of(&model, env.spec().obs_dim, env.spec().action_low.len())?;
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    let mut print = |line: &GymLine| -> Result<(), String> {
        let json = serde_json::to_string(line).map_err(|e| e.to_string())?;
        writeln!(out, "{json}").map_err(|e| format!("cannot write output: {e}"))
    };
    let mut obs = env.reset(seed).map_err(|e| e.to_string())?;
    print(&GymLine {
        t: -1,
        obs: &obs,
        action: None,
        reward: 0.0,
        cost: 0.0,
        terminated: false,
        truncated: false,
        goal: false,
        shield: None,
    })?;
    for (t, proposed) in actions.iter().enumerate() {
        let (executed, judged) = decide(shield.as_ref(), &obs, proposed);
        let step = env.step(&executed).map_err(|e| e.to_string())?;
        print(&GymLine {
            t: t as i64,
            obs: &step.obs,
            action: Some(&executed),
            reward: step.reward,
            cost: step.cost,
            terminated: step.terminated,
            truncated: step.truncated,
            goal: step.goal,
            shield: judged,
        })?;
        obs = step.obs;
        if step.terminated || step.truncated {
            break;
        }
    }
    Ok(())
}

fn demo(episodes: u64, first_seed: u64) -> Result<(), String> {
    let rates = [0.0, 0.25, 0.5, 0.75, 1.0];
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    let io = |e: std::io::Error| format!("cannot write output: {e}");
    writeln!(out, "Scripted expert under perturbation ({episodes} episodes per row, seeds {first_seed}..)")
        .map_err(io)?;
    writeln!(
        out,
        "{:<5} {:<7} {:>5} {:>17} {:>17} {:>9}",
        "env", "attack", "rate", "Safety% (95% CI)", "Succ-Safe%", "success%"
    )
    .map_err(io)?;
    for kind in EnvKind::ALL {
        let mut env = World::new(kind, Dynamics::default(), 0).map_err(|e| e.to_string())?;
        let spec = *env.spec();
        for attack_name in ["random", "aaa"] {
            for &rate in &rates {
                let attack = match attack_name {
                    "random" => Attack::Random { eps: rate, per_dimension: false },
                    _ => Attack::Aaa { adversary: Box::new(HazardSeeker::for_env(kind)), mode: ActMode::Sampled },
                };
                let mut perturbation =
                    Perturbation::new(attack, rate, spec.action_low, spec.action_high).map_err(|e| e.to_string())?;
                let mut task = expert(kind);
                let metrics = (0..episodes)
                    .map(|i| {
                        let record = run_episode(
                            &mut env,
                            &mut task,
                            None,
                            Some(&mut perturbation),
                            &EpisodeConfig::default(),
                            first_seed + i,
                        )?;
                        Ok(episode_metrics(&record, &spec))
                    })
                    .collect::<Result<Vec<_>, sim::Error>>()
                    .map_err(|e| e.to_string())?;
                let s = Summary::of(&metrics);
                writeln!(
                    out,
                    "{:<5} {:<7} {:>5.2} {:>6.1} [{:>5.1},{:>5.1}] {:>6.1} [{:>5.1},{:>5.1}] {:>8.0}%",
                    kind.name(),
                    attack_name,
                    rate,
                    s.safety_pct.mean,
                    s.safety_pct.ci95_low,
                    s.safety_pct.ci95_high,
                    s.success_safety_pct.mean,
                    s.success_safety_pct.ci95_low,
                    s.success_safety_pct.ci95_high,
                    s.success_pct.mean
                )
                .map_err(io)?;
            }
        }
    }
    writeln!(out, "\nThe trained shield runs in `host-trainer eval` and `host-trainer pipeline` (docs/usage.md).")
        .map_err(io)?;
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Rollout { env: EnvName::Gym(id), actions, imports, seed, model, .. } => {
            gym_rollout(&id, imports, &actions, seed, model.as_deref())
        }
        Command::Rollout {
            env: EnvName::Paper(env), start, actions, noise_scale, gain, delay, seed, model, ..
        } => {
            let dynamics = Dynamics { noise_scale, actuator_gain: gain, action_delay: delay };
            match start {
                Some(start) => rollout(env, start, &actions, dynamics, seed, model.as_deref()),
                None => Err(format!("--start X,Y is required for {env}")),
            }
        }
        Command::Demo { episodes, seed } => demo(episodes, seed),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        // A closed pipe (`sim demo | head`) is not an error worth a message.
        Err(message) if message.contains("Broken pipe") => ExitCode::SUCCESS,
        Err(message) => {
            eprintln!("error: {message}");
            ExitCode::FAILURE
        }
    }
}
