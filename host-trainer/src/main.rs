//! `host-trainer`: train the AdvEx-RL agents (see the crate docs).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use host_trainer::config::{Role, TrainConfig};
use host_trainer::train::{TrainOptions, evaluate, load_best, load_config, train};
use sim::EnvKind;

#[derive(Parser)]
#[command(name = "host-trainer", version, about = "Train the AdvEx-RL agents: SAC task policy and adversary")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train a SAC task policy (task reward) or adversary (adv_reward) into a run directory.
    ///
    /// Defaults are the reference's per-environment hyper-parameters (as released). The run
    /// directory gets config.toml (resolved), seed, metrics.csv, checkpoints/ (safetensors) and
    /// best.safetensors; --resume continues from the newest checkpoint.
    Train {
        /// Environment.
        #[arg(long, value_enum)]
        env: Option<EnvKind>,
        /// Which reward to learn from.
        #[arg(long, value_enum)]
        role: Option<Role>,
        /// TOML file of settings (any key of the resolved config.toml).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Override one setting, e.g. `--set lr=1e-4` (repeatable; wins over --config).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
        /// Master seed (default 123456, the reference's).
        #[arg(long)]
        seed: Option<u64>,
        /// Training episodes.
        #[arg(long)]
        episodes: Option<usize>,
        /// Run directory (default runs/ENV-ROLE-seedSEED).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Continue the run in --out from its newest checkpoint (only --episodes may change).
        #[arg(long)]
        resume: bool,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
    },
    /// Deterministic evaluation of a run's best model: goal and violation rates.
    Score {
        /// Run directory.
        #[arg(long)]
        run: PathBuf,
        /// Episodes (fixed, seeded starts).
        #[arg(long, default_value_t = 100)]
        episodes: usize,
    },
    /// SAC updates per second and training-loop env steps per second, as a table.
    Bench {
        /// Shorter measurements.
        #[arg(long)]
        quick: bool,
    },
}

fn run(cli: Cli) -> Result<(), host_trainer::Error> {
    match cli.command {
        Command::Train { env, role, config, set, seed, episodes, out, resume, quiet } => {
            let progress = !quiet;
            if resume {
                let out = out.ok_or_else(|| host_trainer::Error::Config("--resume needs --out RUN_DIR".into()))?;
                if env.is_some() || role.is_some() || config.is_some() || !set.is_empty() || seed.is_some() {
                    return Err(host_trainer::Error::Config(
                        "--resume continues the run as configured in RUN_DIR/config.toml; only --episodes may be given"
                            .into(),
                    ));
                }
                let mut cfg = load_config(&out)?;
                if let Some(n) = episodes {
                    cfg.episodes = n;
                }
                return report(train(&cfg, &TrainOptions { out, resume: true, progress })?);
            }
            let (Some(env), Some(role)) = (env, role) else {
                return Err(host_trainer::Error::Config(
                    "train needs --env and --role (or --resume --out RUN_DIR)".into(),
                ));
            };
            let file = match &config {
                Some(path) => Some(std::fs::read_to_string(path).map_err(host_trainer::Error::io(path))?),
                None => None,
            };
            let mut overrides = set;
            if let Some(s) = seed {
                overrides.push(format!("seed={s}"));
            }
            if let Some(n) = episodes {
                overrides.push(format!("episodes={n}"));
            }
            let cfg = TrainConfig::resolve(env, role, file.as_deref(), &overrides)?;
            let out =
                out.unwrap_or_else(|| PathBuf::from(format!("runs/{}-{}-seed{}", cfg.env, cfg.role.name(), cfg.seed)));
            report(train(&cfg, &TrainOptions { out, resume: false, progress })?)
        }
        Command::Score { run, episodes } => {
            let (cfg, agent) = load_best(&run)?;
            let r = evaluate(&agent, &cfg, episodes)?;
            println!(
                "{} {} ({} episodes, deterministic): goal {:.1}%, violation {:.1}%, mean return {:.2}",
                cfg.env,
                cfg.role.name(),
                r.episodes,
                100.0 * r.success_rate,
                100.0 * r.violation_rate,
                r.mean_return
            );
            Ok(())
        }
        Command::Bench { quick } => {
            print!("{}", host_trainer::bench::run(quick)?);
            Ok(())
        }
    }
}

fn report(summary: host_trainer::train::TrainSummary) -> Result<(), host_trainer::Error> {
    let eval = summary.last_eval.map_or("no evaluation".to_string(), |e| {
        format!(
            "last eval: return {:.2}, goal {:.0}%, violation {:.0}%",
            e.mean_return,
            100.0 * e.success_rate,
            100.0 * e.violation_rate
        )
    });
    eprintln!("{}: {} episodes in {:.1} s; {eval}", summary.out.display(), summary.episodes, summary.wall_s);
    Ok(())
}

fn main() -> ExitCode {
    host_trainer::keep_freed_memory();
    // candle reads the thread count from the environment on every matmul when unset (a
    // /proc/cpuinfo parse each time, candle probe); one thread is also the fastest here.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: first thing in main, before any other thread exists.
        #[allow(unsafe_code)]
        unsafe {
            std::env::set_var("RAYON_NUM_THREADS", "1");
        }
    }
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
