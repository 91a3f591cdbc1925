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
    #[command(
        after_long_help = "Example:\n  printf '1,0\\n1,0.5\\n' | sim rollout --env nav1 --start=-50,0 --actions - --noise-scale 0"
    )]
    Rollout {
        /// Environment.
        #[arg(long, value_enum)]
        env: EnvKind,
        /// Start state as `X,Y`.
        #[arg(long, value_parser = parse_pair, allow_hyphen_values = true)]
        start: [f64; 2],
        /// File with one `ax,ay` action per line (`-` for stdin); blank lines and `#` comments
        /// are skipped.
        #[arg(long)]
        actions: PathBuf,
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
        /// Seed of the process noise.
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

fn parse_pair(text: &str) -> Result<[f64; 2], String> {
    let parts: Vec<&str> = text.split(',').map(str::trim).collect();
    let [x, y] = parts.as_slice() else {
        return Err(format!("expected two comma-separated numbers `X,Y`, got `{text}`"));
    };
    let parse = |s: &str| -> Result<f64, String> {
        let v: f64 = s.parse().map_err(|_| format!("`{s}` is not a number"))?;
        if v.is_finite() { Ok(v) } else { Err(format!("`{s}` is not finite")) }
    };
    Ok([parse(x)?, parse(y)?])
}

fn read_actions(path: &PathBuf) -> Result<Vec<[f64; 2]>, String> {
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
        let action = parse_pair(content).map_err(|e| format!("{} line {}: {e}", path.display(), i + 1))?;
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
        Command::Rollout { env, start, actions, noise_scale, gain, delay, seed } => {
            let dynamics = Dynamics { noise_scale, actuator_gain: gain, action_delay: delay };
            rollout(env, start, &actions, dynamics, seed)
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
