//! `sim`: replay action files through the paper's environments, or run a scripted demo.

use std::io::{BufRead, BufReader, Write};
use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use sim::metrics::episode_metrics;
use sim::perturbation::{Attack, Perturbation};
use sim::policy::{ActMode, HazardSeeker, expert};
use sim::runner::EpisodeConfig;
use sim::{Dynamics, Env, EnvKind, Summary, World, run_episode};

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
    #[command(
        after_long_help = "Examples:\n  printf '1,0\\n1,0.5\\n' | sim rollout --env nav1 --start=-50,0 --actions - --noise-scale 0\n  printf '1,-1\\n1,1\\n' | sim rollout --env gym:SafetyCarGoal1-v0 --seed 5 --actions -"
    )]
    Rollout {
        /// Environment: nav1, nav2, maze, or gym:ENV_ID (a Gymnasium environment).
        #[arg(long, value_parser = parse_env)]
        env: EnvArg,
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

/// A paper environment or a bridged Gymnasium one.
#[derive(Clone)]
enum EnvArg {
    Native(EnvKind),
    Gym(String),
}

fn parse_env(text: &str) -> Result<EnvArg, String> {
    match text.strip_prefix("gym:") {
        Some("") => Err("`gym:` needs an environment id, e.g. gym:SafetyCarGoal1-v0".into()),
        Some(id) => Ok(EnvArg::Gym(id.to_string())),
        None => text.parse::<EnvKind>().map(EnvArg::Native).map_err(|e| format!("{e}, or gym:ENV_ID")),
    }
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

#[derive(serde::Serialize)]
struct StepLine {
    t: usize,
    state: [f64; 2],
    action: [f64; 2],
    reward: f64,
    constraint: bool,
    done: bool,
}

fn rollout(kind: EnvKind, start: [f64; 2], actions: &PathBuf, dynamics: Dynamics, seed: u64) -> Result<(), String> {
    let actions = read_actions(actions)?;
    let mut env = World::new(kind, dynamics, seed).map_err(|e| e.to_string())?;
    env.set_state(start);
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    for (t, &a) in actions.iter().enumerate() {
        let step = env.step(a);
        let line = StepLine {
            t,
            state: step.next_state,
            action: step.action,
            reward: step.reward,
            constraint: step.constraint,
            done: step.done,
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
}

fn gym_rollout(id: &str, imports: Vec<PathBuf>, actions: &PathBuf, seed: u64) -> Result<(), String> {
    let actions = read_lines(actions, parse_values)?;
    let options =
        sim::bridge::BridgeOptions { imports, ..sim::bridge::BridgeOptions::new(sim::bridge::default_python()) };
    let mut env = sim::bridge::GymEnv::spawn(id, &options).map_err(|e| e.to_string())?;
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    let mut print = |line: &GymLine| -> Result<(), String> {
        let json = serde_json::to_string(line).map_err(|e| e.to_string())?;
        writeln!(out, "{json}").map_err(|e| format!("cannot write output: {e}"))
    };
    let obs = env.reset(seed).map_err(|e| e.to_string())?;
    print(&GymLine { t: -1, obs: &obs, action: None, reward: 0.0, cost: 0.0, terminated: false, truncated: false })?;
    for (t, action) in actions.iter().enumerate() {
        let step = env.step(action).map_err(|e| e.to_string())?;
        print(&GymLine {
            t: t as i64,
            obs: &step.obs,
            action: Some(action),
            reward: step.reward,
            cost: step.cost,
            terminated: step.terminated,
            truncated: step.truncated,
        })?;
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
        Command::Rollout { env: EnvArg::Gym(id), actions, imports, seed, .. } => {
            gym_rollout(&id, imports, &actions, seed)
        }
        Command::Rollout { env: EnvArg::Native(env), start, actions, noise_scale, gain, delay, seed, .. } => {
            let dynamics = Dynamics { noise_scale, actuator_gain: gain, action_delay: delay };
            match start {
                Some(start) => rollout(env, start, &actions, dynamics, seed),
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
