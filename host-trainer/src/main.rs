//! `host-trainer`: train the AdvEx-RL agents (see the crate docs).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use host_trainer::agents::train::{TrainOptions, evaluate, load_best, load_config, train};
use host_trainer::config::{Algo, Role, TrainConfig};
use sim::EnvKind;

#[derive(Parser)]
#[command(name = "host-trainer", version, about = "Train the AdvEx-RL agents: SAC task policy and adversary")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// The shield rule option `pipeline`, `sensitivity` and `export` share.
/// The agents an evaluation runs: the task policy and the adversary (the AAA attacker).
#[derive(clap::Args)]
struct AgentArgs {
    /// Safety run (names the task policy and adversary; gives the float shield).
    #[arg(long)]
    safety: Option<PathBuf>,
    /// Task policy run (default: the safety run's).
    #[arg(long)]
    task: Option<PathBuf>,
    /// Adversary run, the AAA attacker (default: the safety run's).
    #[arg(long)]
    adversary: Option<PathBuf>,
    /// Which adversary agent: best, latest or ep-N (default: the safety run's, else latest).
    #[arg(long, value_name = "WHICH")]
    adversary_checkpoint: Option<String>,
}

#[derive(clap::Args)]
struct RuleArg {
    /// What the shield executes when it fires: `checked` (default: the safety action if the
    /// critic passes it too, else the reverse of the proposed action), `switch` (the paper's:
    /// the safety action), `blend` or `blend:N` (the first of N actions between the proposed
    /// and the safety action, nearest the proposed, that the critic passes). Each extra critic
    /// evaluation costs about 10,700 Cortex-M4 cycles on the compact shield.
    #[arg(long, value_parser = host_trainer::shield::parse_rule, default_value = "checked")]
    rule: shared_model::ShieldRule,
}

/// The run-directory options `train` and `train-safety` share.
#[derive(clap::Args)]
struct RunArgs {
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
}

impl RunArgs {
    /// `--resume` takes the configuration from the run directory: refuse anything else.
    fn resume_dir(&self, others_given: bool) -> Result<Option<PathBuf>, host_trainer::Error> {
        if !self.resume {
            return Ok(None);
        }
        let out = self.out.clone().ok_or_else(|| host_trainer::Error::Config("--resume needs --out RUN_DIR".into()))?;
        if others_given || self.config.is_some() || !self.set.is_empty() || self.seed.is_some() {
            return Err(host_trainer::Error::Config(
                "--resume continues the run as configured in RUN_DIR/config.toml; only --episodes may be given".into(),
            ));
        }
        Ok(Some(out))
    }

    /// The --config file's text, and the overrides with --seed and --episodes appended.
    fn layers(&self, mut overrides: Vec<String>) -> Result<(Option<String>, Vec<String>), host_trainer::Error> {
        let file = match &self.config {
            Some(path) => Some(std::fs::read_to_string(path).map_err(host_trainer::Error::io(path))?),
            None => None,
        };
        overrides.extend(self.set.iter().cloned());
        if let Some(s) = self.seed {
            overrides.push(format!("seed={s}"));
        }
        if let Some(n) = self.episodes {
            overrides.push(format!("episodes={n}"));
        }
        Ok((file, overrides))
    }
}

#[derive(Subcommand)]
enum ConfigAction {
    /// Print the resolved defaults (the environment's, for the role or baseline) as TOML.
    Show {
        /// Environment.
        #[arg(long, value_enum)]
        env: EnvKind,
        /// Which run: `train --role task|adversary`, or `train-safety`.
        #[arg(long, value_enum, default_value_t = ConfigRole::Task)]
        role: ConfigRole,
        /// A baseline's settings (`train --algo`) instead of the role's.
        #[arg(long, value_enum, conflicts_with = "role")]
        algo: Option<Algo>,
    },
}

/// The runs whose configuration `config show` prints.
#[derive(Clone, Copy, clap::ValueEnum)]
enum ConfigRole {
    /// `train --role task`.
    Task,
    /// `train --role adversary`.
    Adversary,
    /// `train-safety` (the run directories it names are left empty).
    Safety,
}

#[derive(Subcommand)]
enum Command {
    /// The main job: train, choose T, export the compact fixed-point shield, evaluate, report.
    ///
    /// Per seed: task policy and adversary (side by side), safety policy, threshold sweep,
    /// compact export, evaluation under AAA and random perturbation; then OUT/report.md.
    /// Completed stages are kept, so an interrupted pipeline continues where it stopped.
    #[command(
        after_long_help = "Examples:\n  host-trainer pipeline                                   # nav2, one seed, quick budget\n  host-trainer pipeline --env maze --seeds 3 --baselines  # three seeds and the six baselines\n  host-trainer pipeline --env nav1 --rule switch --out runs/nav1-switch"
    )]
    Pipeline {
        /// Environment.
        #[arg(long, value_enum, default_value_t = EnvKind::Nav2)]
        env: EnvKind,
        /// Training seeds (SEED, SEED+1, ...).
        #[arg(long, default_value_t = 1)]
        seeds: usize,
        /// First training seed.
        #[arg(long, default_value_t = 123_456)]
        seed: u64,
        /// quick (under 20 minutes for nav2 here) or paper (the reference's budgets).
        #[arg(long, value_enum, default_value_t = host_trainer::experiments::pipeline::Budget::Quick)]
        budget: host_trainer::experiments::pipeline::Budget,
        /// Output directory (default runs/pipeline-ENV-BUDGET).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Also train the paper's six constrained baselines per seed (lr, sqrl, rspo, rcpo, rp,
        /// rrl-mf, with the task policy's budget) and put them in the evaluation and report.
        #[arg(long)]
        baselines: bool,
        /// How new SAC runs compute gradients: fused (default) or autograd (candle's autograd,
        /// the reference the fused update is tested against).
        #[arg(long, value_enum, default_value_t = host_trainer::config::Gradients::Fused)]
        gradients: host_trainer::config::Gradients,
        #[command(flatten)]
        rule: RuleArg,
    },
    /// Train a SAC task policy (task reward) or adversary (adv_reward) into a run directory.
    ///
    /// Defaults are the reference's per-environment hyper-parameters (as released). The run
    /// directory gets config.toml (resolved), seed, metrics.csv, checkpoints/ (safetensors) and
    /// best.safetensors; --resume continues from the newest checkpoint.
    ///
    /// --algo picks a baseline of the paper (Recovery RL's: lr, sqrl, rspo, rcpo, rp, rrl-mf, or
    /// sac with their settings): a task policy with its safety critic Q_risk, pre-trained on
    /// generated offline constraint data; its constraint settings are `--set safe.KEY=VALUE`.
    #[command(
        after_long_help = "Examples:\n  host-trainer train --env nav1 --role task\n  host-trainer train --env nav2 --role adversary --seed 7 --set lr=1e-4 --out runs/adv7\n  host-trainer train --resume --out runs/adv7 --episodes 800\n  host-trainer train --env nav1 --algo rrl-mf"
    )]
    Train {
        /// Environment.
        #[arg(long, value_enum)]
        env: Option<EnvKind>,
        /// Which reward to learn from (the baselines: task, the default with --algo).
        #[arg(long, value_enum)]
        role: Option<Role>,
        /// Learning algorithm: AdvEx-RL's plain SAC (default) or a baseline.
        #[arg(long, value_enum)]
        algo: Option<Algo>,
        #[command(flatten)]
        run: RunArgs,
    },
    /// Train the safety critic and safety policy against a frozen task policy and adversary
    /// (paper Eq. 10/11 with the rollout mechanism, spec section 4).
    ///
    /// Same run-directory conventions as `train`: config.toml, seed, metrics.csv, checkpoints/,
    /// best.safetensors (picked by the shielded Safety% under AAA, see select_by), --resume.
    #[command(
        after_long_help = "Example:\n  host-trainer train-safety --task runs/nav2-task-seed123456 \\\n      --adversary runs/nav2-adversary-seed123456 --out runs/nav2-safety"
    )]
    TrainSafety {
        /// Environment (default: the task run's).
        #[arg(long, value_enum)]
        env: Option<EnvKind>,
        /// Task policy run directory (its best model).
        #[arg(long)]
        task: Option<PathBuf>,
        /// Adversary run directory (its critic becomes the shield).
        #[arg(long)]
        adversary: Option<PathBuf>,
        /// Which adversary agent: best, latest or ep-N.
        #[arg(long, value_name = "WHICH")]
        adversary_checkpoint: Option<String>,
        #[command(flatten)]
        run: RunArgs,
    },
    /// Sweep the shield threshold T under an AAA attack and choose T (spec section 5).
    ///
    /// Runs the task policy behind the float shield (the adversary critic and safety policy of
    /// a train-safety run) for every T, beside the unshielded task policy on the same seeded
    /// episodes. Writes sensitivity.csv, sensitivity.json and sensitivity.svg into --out and
    /// prints the table. The chosen T keeps --min-safety Safety% at every attacked rate and,
    /// among those, lets the unperturbed agent reach the goal most often; then the larger
    /// safety margin (up to 99%), the larger Success-Safety% under attack, the larger T.
    #[command(
        after_long_help = "Example:\n  host-trainer sensitivity --safety runs/nav2-safety --thresholds=-1:1.9:0.1 --episodes 20"
    )]
    Sensitivity {
        /// Safety run directory (its config names the task and adversary runs).
        #[arg(long)]
        safety: PathBuf,
        /// Thresholds: a list `0.2,0.5,0.8` or a range `START:END:STEP` (default 0:1.9:0.1;
        /// negative values as they are, e.g. `--thresholds -1:1.9:0.1`).
        #[arg(long, default_value = "0:1.9:0.1", allow_hyphen_values = true)]
        thresholds: String,
        /// AAA attack rates (the reference sweeps at 0.5 only; rate 0 measures the task).
        #[arg(long, value_delimiter = ',', default_value = "0,0.25,0.5,0.75,1")]
        rates: Vec<f64>,
        /// Episodes per threshold.
        #[arg(long, default_value_t = 50)]
        episodes: usize,
        /// Safety% under attack an eligible T keeps at every attacked rate (the choice: among
        /// those, the T whose unperturbed agent reaches the goal most often, then the largest).
        #[arg(long, default_value_t = 95.0)]
        min_safety: f64,
        /// When no T meets --min-safety: the eligible ones are within this many points of the
        /// best Safety%.
        #[arg(long, default_value_t = 1.0)]
        tolerance: f64,
        /// Thresholds added between the chosen T and the next larger one when the chosen T
        /// costs goal reaching (0: the grid only).
        #[arg(long, default_value_t = host_trainer::shield::sensitivity::DEFAULT_REFINE)]
        refine: usize,
        #[command(flatten)]
        rule: RuleArg,

        /// Episode seeds are SEED + k.
        #[arg(long, default_value_t = 0x5e_5e00)]
        seed: u64,
        /// Output directory (default SAFETY_RUN/sensitivity).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Quantise the shield (adversary twin critic + safety policy) into a shared-model file.
    ///
    /// The compact size (default, the firmware's) distils both networks into small ones first;
    /// paper exports the trained networks as they are. Prints the fidelity report (fixed vs
    /// float Q error and decision agreement on perturbed rollouts, compact vs paper agreement,
    /// Safety% under AAA side by side) and writes it as MODEL.fidelity.json beside the model.
    #[command(
        after_long_help = "Examples:\n  host-trainer export --safety runs/nav2-safety --out models/nav2-compact.bin\n  host-trainer export --safety runs/nav2-safety --size paper --out models/nav2-paper.bin"
    )]
    Export {
        /// Safety run directory (its config names the task policy and the adversary).
        #[arg(long)]
        safety: PathBuf,
        /// Adversary run whose critic is the shield (default: the one the safety run names).
        #[arg(long)]
        adversary: Option<PathBuf>,
        /// Which adversary agent: best, latest or ep-N (default: the safety run's).
        #[arg(long, value_name = "WHICH")]
        adversary_checkpoint: Option<String>,
        /// Shield threshold (default: the T chosen by `sensitivity` in SAFETY_RUN/sensitivity).
        #[arg(long, allow_negative_numbers = true)]
        threshold: Option<f64>,
        #[command(flatten)]
        rule: RuleArg,
        /// Which shield.
        #[arg(long, value_enum, default_value_t = host_trainer::shield::export::Size::Compact)]
        size: host_trainer::shield::export::Size,
        /// Hidden width of the compact critic heads.
        #[arg(long, default_value_t = 32)]
        compact_width: usize,
        /// Hidden layers of each compact critic head (2 fits the 17,000-cycle decision budget on a
        /// Cortex-M4; 3 is ~22,800 cycles).
        #[arg(long, default_value_t = 2)]
        compact_layers: usize,
        /// Hidden width of the compact safety policy (two hidden layers).
        #[arg(long, default_value_t = 32)]
        compact_policy_width: usize,
        /// Distillation steps (batches of 1024).
        #[arg(long, default_value_t = 40_000)]
        distill_steps: usize,
        /// Episodes per (attack, rate) cell of the data and report rollouts.
        #[arg(long, default_value_t = 10)]
        episodes: usize,
        /// Episodes per AAA rate of the Safety% comparison.
        #[arg(long, default_value_t = 100)]
        safety_episodes: usize,
        /// Model file to write.
        #[arg(long)]
        out: PathBuf,
    },
    /// The paper's perturbation sweep: task policy alone (sac), float shield, exported
    /// fixed-point shield and the random-action ablation, on the same seeded episodes per rate.
    ///
    /// Writes episodes.jsonl, results.json, results.csv, safety.svg and success_safety.svg
    /// into --out and prints the table.
    #[command(
        after_long_help = "Examples:\n  host-trainer eval --safety runs/nav2-safety --model models/nav2-compact.bin --out results/nav2-aaa\n  host-trainer eval --safety runs/nav1-safety --model models/nav1-compact.bin --attack random \\\n      --noise-scale 10 --out results/nav1-random-10x\n  host-trainer eval --safety runs/nav2-safety --model models/nav2-compact.bin --deadlock --out results/nav2-deadlock"
    )]
    Eval {
        #[command(flatten)]
        agents: AgentArgs,
        /// Exported model (the fixed-point shield); its threshold is used for the float shield too.
        #[arg(long)]
        model: Option<PathBuf>,
        /// Float-shield threshold without --model (default: the sweep's choice).
        #[arg(long, allow_negative_numbers = true)]
        threshold: Option<f64>,
        /// Float-shield rule without --model (`checked`, `switch`, `blend` or `blend:N`; with
        /// --model, the model's own rule).
        #[arg(long, value_parser = host_trainer::shield::parse_rule, default_value = "checked")]
        rule: shared_model::ShieldRule,
        /// Perturbation.
        #[arg(long, value_enum, default_value_t = host_trainer::experiments::scenario::AttackKind::Aaa)]
        attack: host_trainer::experiments::scenario::AttackKind,
        /// Rates.
        #[arg(long, value_delimiter = ',', default_value = "0,0.25,0.5,0.75,1")]
        rates: Vec<f64>,
        /// Episodes per method and rate (default 100; 10,000 with --deadlock).
        #[arg(long)]
        episodes: Option<usize>,
        /// Process-noise multiplier (changed dynamics; the paper's Fig. 3 is nav1 at 10).
        #[arg(long, default_value_t = 1.0)]
        noise_scale: f64,
        /// Actuator gain (changed dynamics beyond the paper).
        #[arg(long, default_value_t = 1.0)]
        actuator_gain: f64,
        /// One-step actuator delay (changed dynamics beyond the paper).
        #[arg(long)]
        action_delay: bool,
        /// Episode k runs with seed SEED + k.
        #[arg(long, default_value_t = 0xe7a1_0000)]
        seed: u64,
        /// Methods to run (default: every one the given shields allow).
        #[arg(long, value_enum, value_delimiter = ',')]
        methods: Vec<host_trainer::experiments::eval::Method>,
        /// Baseline runs (`train --algo lr|sqrl|rspo|rcpo|rp|rrl-mf`) evaluated beside the
        /// shield on the same seeded episodes and adversary, one line each in the plots.
        #[arg(long, num_args = 1.., value_name = "RUN")]
        baselines: Vec<PathBuf>,
        /// Steps of the counterfactual rollout that judges each intervention: needless when the
        /// unshielded agent (the replaced action, then the task policy under the same attack)
        /// would not have violated within them.
        #[arg(long, default_value_t = sim::runner::NEEDLESS_HORIZON)]
        needless_horizon: usize,
        /// Deadlock analysis: the fixed-point shield only, 10,000 episodes per rate (unless
        /// --episodes / --methods say otherwise); cycle counts are in results.csv.
        #[arg(long)]
        deadlock: bool,
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
    },
    /// Closed-loop processor in the loop: the same seeded episodes with the firmware in QEMU as
    /// the shield (the `shield-link` image, over its UART) and with the host's fixed-point
    /// shield, compared step by step; prints Safety%, Success-Safety% and the link's decisions
    /// per second, and fails if one decision differs.
    ///
    /// Build the image for the model first: `SHIELD_MODEL=$PWD/M.bin cargo build --profile
    /// firmware -p firmware-shield --features qemu --target thumbv7em-none-eabihf` (then
    /// `--firmware target/thumbv7em-none-eabihf/firmware/shield-link`). Needs qemu-system-arm.
    #[command(
        after_long_help = "Example:\n  host-trainer pil --safety runs/nav2/seed-123456/safety --model runs/nav2/seed-123456/nav2-compact.bin \\\n      --firmware target/thumbv7em-none-eabihf/firmware/shield-link --attack aaa --rates 0.5,1"
    )]
    Pil {
        #[command(flatten)]
        agents: AgentArgs,
        /// The exported model the image embeds.
        #[arg(long)]
        model: PathBuf,
        /// The `shield-link` firmware image (ELF).
        #[arg(long)]
        firmware: PathBuf,
        /// Perturbation.
        #[arg(long, value_enum, default_value_t = host_trainer::experiments::scenario::AttackKind::Aaa)]
        attack: host_trainer::experiments::scenario::AttackKind,
        /// Rates.
        #[arg(long, value_delimiter = ',', default_value = "1")]
        rates: Vec<f64>,
        /// Episodes per rate.
        #[arg(long, default_value_t = 20)]
        episodes: usize,
        /// Episode k runs with seed SEED + k.
        #[arg(long, default_value_t = 0xe7a1_0000)]
        seed: u64,
        /// Seconds to wait for one answer before the firmware counts as hung.
        #[arg(long, default_value_t = 10.0)]
        timeout: f64,
    },
    /// Configurations: `config show` prints the resolved defaults of a run as TOML, every key
    /// that `--set KEY=VALUE` and `--config FILE` take.
    #[command(
        after_long_help = "Examples:\n  host-trainer config show --env nav2 --role adversary\n  host-trainer config show --env maze --algo sqrl > maze-sqrl.toml"
    )]
    Config {
        #[command(subcommand)]
        action: ConfigAction,
    },
    /// Save a run's policy alone (safetensors) beside a copy of its config.toml: what acting
    /// needs, e.g. the committed SIL test agents.
    #[command(
        after_long_help = "Example:\n  host-trainer export-actor --run runs/nav2-task-seed123456 --out tests/fixtures/nav2-task"
    )]
    ExportActor {
        /// Run directory.
        #[arg(long)]
        run: PathBuf,
        /// Which agent: best, latest or ep-N.
        #[arg(long, default_value = "best")]
        checkpoint: String,
        /// Output directory (gets config.toml and actor.safetensors).
        #[arg(long)]
        out: PathBuf,
    },
    /// Deterministic evaluation of a run's best model: goal and violation rates.
    #[command(after_long_help = "Example:\n  host-trainer score --run runs/nav1-task-seed123456 --episodes 100")]
    Score {
        /// Run directory.
        #[arg(long)]
        run: PathBuf,
        /// Episodes (fixed, seeded starts).
        #[arg(long, default_value_t = 100)]
        episodes: usize,
    },
    /// SAC updates per second and training-loop env steps per second, as a table.
    #[command(
        after_long_help = "Examples:\n  host-trainer bench --quick\n  host-trainer bench --torch-python ~/venv-torch/bin/python --torch-script sac_torch.py"
    )]
    Bench {
        /// Shorter measurements.
        #[arg(long)]
        quick: bool,
        /// A Python with PyTorch: adds PyTorch's update rate for each shape, run right after ours
        /// (e.g. a venv's `bin/python`).
        #[arg(long, value_name = "PYTHON")]
        torch_python: Option<PathBuf>,
        /// The PyTorch benchmark script.
        #[arg(long, value_name = "FILE", default_value = "../shared/tools/torch-sac-bench/sac_torch.py")]
        torch_script: PathBuf,
    },
}

fn run(cli: Cli) -> Result<(), host_trainer::Error> {
    match cli.command {
        Command::Pipeline { env, seeds, seed, budget, out, baselines, gradients, rule: RuleArg { rule } } => {
            use host_trainer::experiments::pipeline::{PipelineOptions, run_pipeline};
            if seeds == 0 {
                return Err(host_trainer::Error::Config("--seeds must be at least 1".into()));
            }
            let out = out.unwrap_or_else(|| {
                PathBuf::from(format!("runs/pipeline-{env}-{}", format!("{budget:?}").to_lowercase()))
            });
            let started = std::time::Instant::now();
            let report = run_pipeline(&PipelineOptions {
                env,
                seeds,
                base_seed: seed,
                budget,
                out,
                baselines,
                gradients,
                rule,
            })?;
            println!("{}", std::fs::read_to_string(&report).map_err(host_trainer::Error::io(&report))?);
            eprintln!(
                "pipeline finished in {:.1} min; report: {}",
                started.elapsed().as_secs_f64() / 60.0,
                report.display()
            );
            Ok(())
        }
        Command::Train { env, role, algo, run } => {
            let progress = !run.quiet;
            if let Some(out) = run.resume_dir(env.is_some() || role.is_some() || algo.is_some())? {
                let mut cfg = load_config(&out)?;
                if let Some(n) = run.episodes {
                    cfg.episodes = n;
                }
                return report(train(&cfg, &TrainOptions { out, resume: true, progress })?);
            }
            let (file, overrides) = run.layers(Vec::new())?;
            let cfg = match (env, role, algo) {
                (Some(env), Some(role), None) => TrainConfig::resolve(env, role, file.as_deref(), &overrides)?,
                (Some(env), None | Some(Role::Task), Some(algo)) => {
                    TrainConfig::resolve_baseline(env, algo, file.as_deref(), &overrides)?
                }
                (Some(_), Some(Role::Adversary), Some(_)) => {
                    return Err(host_trainer::Error::Config(
                        "--algo trains a baseline task policy: it cannot be combined with --role adversary".into(),
                    ));
                }
                _ => {
                    return Err(host_trainer::Error::Config(
                        "train needs --env and --role, or --env and --algo (or --resume --out RUN_DIR)".into(),
                    ));
                }
            };
            let name = if cfg.algo == Algo::Sac && algo.is_none() { cfg.role.name() } else { cfg.algo.name() };
            let out = run.out.unwrap_or_else(|| PathBuf::from(format!("runs/{}-{name}-seed{}", cfg.env, cfg.seed)));
            report(train(&cfg, &TrainOptions { out, resume: false, progress })?)
        }
        Command::TrainSafety { env, task, adversary, adversary_checkpoint, run } => {
            use host_trainer::agents::safety::{SafetyConfig, SafetyOptions, load_safety_config, train_safety};
            let progress = !run.quiet;
            let others = env.is_some() || task.is_some() || adversary.is_some() || adversary_checkpoint.is_some();
            if let Some(out) = run.resume_dir(others)? {
                let mut cfg = load_safety_config(&out)?;
                if let Some(n) = run.episodes {
                    cfg.episodes = n;
                }
                return report_safety(train_safety(&cfg, &SafetyOptions { out, resume: true, progress })?);
            }
            let (Some(task), Some(adversary)) = (task, adversary) else {
                return Err(host_trainer::Error::Config(
                    "train-safety needs --task RUN_DIR and --adversary RUN_DIR (or --resume --out RUN_DIR)".into(),
                ));
            };
            let env = match env {
                Some(e) => e,
                None => load_config(&task)?.env,
            };
            let quote = |p: &std::path::Path| toml_string(&p.display().to_string());
            let mut first = vec![format!("task_run={}", quote(&task)), format!("adversary_run={}", quote(&adversary))];
            if let Some(w) = adversary_checkpoint {
                first.push(format!("adversary_checkpoint={}", toml_string(&w)));
            }
            let (file, overrides) = run.layers(first)?;
            let cfg = SafetyConfig::resolve(env, file.as_deref(), &overrides)?;
            let out = run.out.unwrap_or_else(|| PathBuf::from(format!("runs/{}-safety-seed{}", cfg.env, cfg.seed)));
            report_safety(train_safety(&cfg, &SafetyOptions { out, resume: false, progress })?)
        }
        Command::Sensitivity {
            safety,
            thresholds,
            rates,
            episodes,
            min_safety,
            tolerance,
            refine,
            seed,
            out,
            rule: RuleArg { rule },
        } => {
            use host_trainer::shield::sensitivity::{SweepOptions, run_sweep, write_sweep};
            let thresholds = parse_thresholds(&thresholds)?;
            let (cfg, agent, frozen) = host_trainer::agents::safety::load_shield_parts(&safety)?;
            let nets =
                host_trainer::shield::float_networks(cfg.env, &frozen.adversary.critic, &agent.policy, 0.0, rule)?;
            let options =
                SweepOptions { thresholds, rates: rates.clone(), episodes, seed, min_safety, tolerance, rule, refine };
            let started = std::time::Instant::now();
            let sweep = run_sweep(cfg.env, &nets, &frozen.task, &frozen.adversary, &options)?;
            let out = out.unwrap_or_else(|| safety.join("sensitivity"));
            write_sweep(&sweep, &out)?;
            println!("{} threshold sweep under AAA, {episodes} episodes per T and rate (seeds {seed}+k)", cfg.env);
            let mut header = format!("{:>6}", "T");
            for r in &rates {
                header.push_str(&format!(" | rate {r:<4} Safety%  s.e.    SS% shield%  goal%"));
            }
            println!("{header}");
            for row in &sweep.rows {
                let mut line = format!("{:>6.2}", row.threshold);
                for s in &row.shielded {
                    line.push_str(&format!(
                        " | {:>17.2} {:>5.2} {:>6.2} {:>7.1} {:>6.1}",
                        s.safety_pct.mean,
                        s.safety_pct.std_err,
                        s.success_safety_pct.mean,
                        s.safety_share_pct.mean,
                        s.success_pct.mean
                    ));
                }
                if row.threshold == sweep.chosen {
                    line.push_str("  <- chosen");
                }
                println!("{line}");
            }
            let mut line = format!("{:>6}", "alone");
            for s in &sweep.task_only {
                line.push_str(&format!(
                    " | {:>17.2} {:>5.2} {:>6.2} {:>7} {:>6.1}",
                    s.safety_pct.mean, s.safety_pct.std_err, s.success_safety_pct.mean, "-", s.success_pct.mean
                ));
            }
            println!("{line}");
            println!(
                "chosen T = {:.2}; wrote {} ({:.1} s)",
                sweep.chosen,
                out.join("sensitivity.{csv,json,svg}").display(),
                started.elapsed().as_secs_f64()
            );
            Ok(())
        }
        Command::Export {
            safety,
            adversary,
            adversary_checkpoint,
            threshold,
            rule: RuleArg { rule },
            size,
            compact_width,
            compact_layers,
            compact_policy_width,
            distill_steps,
            episodes,
            safety_episodes,
            out,
        } => {
            use host_trainer::shield::export::{ExportOptions, export, write_export};
            let (mut cfg, agent) = host_trainer::agents::safety::load_safety(&safety)?;
            if let Some(a) = adversary {
                cfg.adversary_run = a.display().to_string();
            }
            if let Some(w) = adversary_checkpoint {
                cfg.adversary_checkpoint = w;
            }
            let frozen = host_trainer::agents::safety::Frozen::load(&cfg)?;
            let threshold = match threshold {
                Some(t) => t,
                None => chosen_threshold(&safety)?,
            };
            let options = ExportOptions {
                threshold,
                rule,
                size,
                compact_width,
                compact_layers,
                compact_policy_width,
                distill_steps,
                episodes,
                safety_episodes,
                ..ExportOptions::default()
            };
            let exported = export(&cfg, &agent, &frozen.task, &frozen.adversary, &options)?;
            write_export(&out, &exported)?;
            print_report(&exported.report);
            let bytes = &exported.bytes;
            println!(
                "wrote {} ({} bytes), {} and {} ({} parity inputs)",
                out.display(),
                bytes.len(),
                out.with_extension("fidelity.json").display(),
                out.with_extension("vectors.txt").display(),
                exported.vectors.len()
            );
            Ok(())
        }
        Command::Pil { agents: agent_args, model, firmware, attack, rates, episodes, seed, timeout } => {
            let model_bytes = host_trainer::experiments::eval::read_model(&model)?;
            let (_, frozen) = agents("pil", agent_args)?;
            if !(timeout > 0.0 && timeout.is_finite()) {
                return Err(host_trainer::Error::Config(format!("--timeout {timeout}: a positive number of seconds")));
            }
            println!(
                "{} under {attack:?}, {episodes} episodes per rate (seeds {seed}+k), firmware {}",
                frozen.env,
                firmware.display()
            );
            println!(
                "  rate | decisions | differing steps | Safety% host / PIL | SS% host / PIL | decisions/s | worst ticks"
            );
            let mut differing = 0;
            for rate in rates {
                let scenario = host_trainer::experiments::scenario::Scenario {
                    env: frozen.env,
                    dynamics: sim::Dynamics::default(),
                    attack,
                    rate,
                    episodes,
                    seed,
                    needless_horizon: None,
                };
                let c = host_trainer::experiments::pil::compare(
                    &scenario,
                    &frozen.task,
                    &frozen.adversary,
                    &model_bytes,
                    &firmware,
                    std::time::Duration::from_secs_f64(timeout),
                )?;
                differing += c.differing_steps;
                println!(
                    "  {rate:>4} | {:>9} | {:>15} | {:>6.2} / {:>6.2} | {:>6.2} / {:>6.2} | {:>11.0} | {:>11}",
                    c.decisions,
                    c.differing_steps,
                    c.safety_pct.0,
                    c.safety_pct.1,
                    c.success_safety_pct.0,
                    c.success_safety_pct.1,
                    c.decisions_per_s,
                    c.worst_ticks
                );
            }
            if differing > 0 {
                return Err(host_trainer::Error::Config(format!(
                    "{differing} steps differ between the firmware and the host's fixed-point shield"
                )));
            }
            println!("every decision identical to the host's fixed-point shield");
            Ok(())
        }
        Command::Eval {
            agents: agent_args,
            model,
            threshold,
            rule,
            attack,
            rates,
            episodes,
            noise_scale,
            actuator_gain,
            action_delay,
            seed,
            methods,
            baselines,
            needless_horizon,
            deadlock,
            out,
        } => {
            use host_trainer::experiments::eval::{EvalOptions, Method, Shields, read_model, run_eval, write_eval};
            let episodes = episodes.unwrap_or(if deadlock { 10_000 } else { 100 });
            let methods = if deadlock && methods.is_empty() { vec![Method::AdvexFixed] } else { methods };
            if deadlock && model.is_none() {
                return Err(host_trainer::Error::Config(
                    "--deadlock analyses the fixed-point shield: pass --model".into(),
                ));
            }
            let model_bytes = model.as_deref().map(read_model).transpose()?;
            let safety = agent_args.safety.clone();
            let (safety_parts, frozen) = agents("eval", agent_args)?;
            let env = frozen.env;
            let (task_agent, adversary_agent) = (frozen.task, frozen.adversary);
            let float = match (&safety_parts, &safety) {
                (Some((_, agent)), Some(dir)) => {
                    let (t, rule) = match (&model_bytes, threshold) {
                        (Some(b), _) => {
                            let model = shared_model::Model::parse(b)
                                .map_err(|source| host_trainer::Error::Model { context: "--model".into(), source })?;
                            (f64::from(model.spec().threshold), model.spec().rule)
                        }
                        (None, Some(t)) => (t, rule),
                        (None, None) => (chosen_threshold(dir)?, rule),
                    };
                    Some(host_trainer::shield::float_networks(
                        env,
                        &adversary_agent.critic,
                        &agent.policy,
                        t as f32,
                        rule,
                    )?)
                }
                _ => None,
            };
            let dynamics = sim::Dynamics { noise_scale, actuator_gain, action_delay };
            dynamics.validate()?;
            let options = EvalOptions { env, attack, rates, episodes, seed, dynamics, methods, needless_horizon };
            let baselines = baselines
                .iter()
                .map(|run| host_trainer::agents::baselines::load_baseline(run))
                .collect::<Result<Vec<_>, _>>()?;
            let shields = Shields { float: float.as_ref(), model: model_bytes.as_deref(), baselines: &baselines };
            let (rows, results) = run_eval(&task_agent, &adversary_agent, &shields, &options)?;
            write_eval(&out, &rows, &results)?;
            print_eval(&results);
            println!(
                "wrote {}/{{episodes.jsonl,results.json,results.csv,safety.svg,success_safety.svg}}",
                out.display()
            );
            Ok(())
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
        Command::Config { action: ConfigAction::Show { env, role, algo } } => {
            let toml = match (algo, role) {
                (Some(algo), _) => TrainConfig::resolve_baseline(env, algo, None, &[])?.to_toml()?,
                (None, ConfigRole::Task) => TrainConfig::resolve(env, Role::Task, None, &[])?.to_toml()?,
                (None, ConfigRole::Adversary) => TrainConfig::resolve(env, Role::Adversary, None, &[])?.to_toml()?,
                (None, ConfigRole::Safety) => host_trainer::agents::safety::SafetyConfig::defaults(env).to_toml()?,
            };
            print!("{toml}");
            Ok(())
        }
        Command::ExportActor { run, checkpoint, out } => {
            let (cfg, agent) = host_trainer::agents::train::load_agent(&run, &checkpoint)?;
            std::fs::create_dir_all(&out).map_err(host_trainer::Error::io(&out))?;
            host_trainer::agents::train::write_atomic(&out.join("config.toml"), cfg.to_toml()?.as_bytes())?;
            agent.save_actor(&out.join("actor.safetensors"))?;
            println!(
                "wrote {}/{{config.toml,actor.safetensors}} ({} {}, {checkpoint})",
                out.display(),
                cfg.env,
                cfg.role.name()
            );
            Ok(())
        }
        Command::Bench { quick, torch_python, torch_script } => {
            if !torch_script.is_file() && torch_python.is_some() {
                return Err(host_trainer::Error::Config(format!(
                    "--torch-script {}: no such file",
                    torch_script.display()
                )));
            }
            let torch = torch_python
                .map(|python| host_trainer::experiments::bench::TorchBench { python, script: torch_script });
            print!("{}", host_trainer::experiments::bench::run(quick, torch.as_ref())?);
            Ok(())
        }
    }
}

fn report(summary: host_trainer::agents::train::TrainSummary) -> Result<(), host_trainer::Error> {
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

fn report_safety(summary: host_trainer::agents::safety::SafetySummary) -> Result<(), host_trainer::Error> {
    let show = |e: Option<host_trainer::agents::safety::SafetyEval>| {
        e.map_or("none".to_string(), |e| {
            format!(
                "alone {:.1}%, shielded under AAA {:.1}% (SS {:.1}%, shield share {:.0}%)",
                e.alone_safety_pct, e.shielded_safety_pct, e.shielded_success_safety_pct, e.shield_share_pct
            )
        })
    };
    eprintln!(
        "{}: {} episodes in {:.1} s; best: {}; last: {}",
        summary.out.display(),
        summary.episodes,
        summary.wall_s,
        show(summary.best),
        show(summary.last_eval)
    );
    Ok(())
}

/// `0.2,0.5` or `START:END:STEP` (inclusive of END up to rounding).
fn parse_thresholds(text: &str) -> Result<Vec<f64>, host_trainer::Error> {
    let bad = || host_trainer::Error::Config(format!("--thresholds `{text}`: expected `a,b,c` or `START:END:STEP`"));
    let parse = |v: &str| v.trim().parse::<f64>().ok().filter(|x| x.is_finite());
    let parts: Vec<&str> = text.split(':').collect();
    let values = if parts.len() == 3 {
        let (a, b, step) =
            (parse(parts[0]).ok_or_else(bad)?, parse(parts[1]).ok_or_else(bad)?, parse(parts[2]).ok_or_else(bad)?);
        if step <= 0.0 || b < a {
            return Err(bad());
        }
        let n = ((b - a) / step + 1e-9).floor() as usize;
        (0..=n).map(|k| ((a + k as f64 * step) * 1e6).round() / 1e6).collect()
    } else {
        text.split(',').map(|v| parse(v).ok_or_else(bad)).collect::<Result<Vec<_>, _>>()?
    };
    if values.is_empty() {
        return Err(bad());
    }
    Ok(values)
}

/// The threshold `sensitivity` chose for a safety run.
/// The safety run (when given) and the task policy and adversary to run: `--task` and
/// `--adversary`, else the safety run's.
fn agents(
    command: &str,
    AgentArgs { safety, task, adversary, adversary_checkpoint }: AgentArgs,
) -> Result<
    (
        Option<(host_trainer::agents::safety::SafetyConfig, host_trainer::agents::safety::SafetyAgent)>,
        host_trainer::agents::safety::Frozen,
    ),
    host_trainer::Error,
> {
    let safety_parts = safety.as_deref().map(host_trainer::agents::safety::load_safety).transpose()?;
    let task_run = task
        .or_else(|| safety_parts.as_ref().map(|(c, _)| PathBuf::from(&c.task_run)))
        .ok_or_else(|| host_trainer::Error::Config(format!("{command} needs --task RUN or --safety RUN")))?;
    let adversary_run = adversary
        .or_else(|| safety_parts.as_ref().map(|(c, _)| PathBuf::from(&c.adversary_run)))
        .ok_or_else(|| host_trainer::Error::Config(format!("{command} needs --adversary RUN or --safety RUN")))?;
    let which = adversary_checkpoint
        .or_else(|| safety_parts.as_ref().map(|(c, _)| c.adversary_checkpoint.clone()))
        .unwrap_or_else(|| "latest".into());
    let frozen = host_trainer::agents::safety::Frozen::open(&task_run, &adversary_run, &which, None)?;
    Ok((safety_parts, frozen))
}

fn chosen_threshold(safety: &std::path::Path) -> Result<f64, host_trainer::Error> {
    let path = safety.join("sensitivity").join("sensitivity.json");
    let text = std::fs::read_to_string(&path).map_err(|_| {
        host_trainer::Error::Config(format!(
            "no --threshold given and no sweep at {}: run `host-trainer sensitivity --safety {}` or pass --threshold",
            path.display(),
            safety.display()
        ))
    })?;
    let sweep: host_trainer::shield::sensitivity::Sweep = serde_json::from_str(&text)
        .map_err(|e| host_trainer::Error::Parse { path: path.to_path_buf(), reason: e.to_string() })?;
    Ok(sweep.chosen)
}

fn print_report(r: &host_trainer::shield::export::FidelityReport) {
    let show = |name: &str, a: &host_trainer::shield::export::Agreement| {
        println!(
            "{name:<34} {:>7} pts  agreement {:>8.4}%  max|dQ| {:.3e}  mean|dQ| {:.3e}  max|da| {:.3e}",
            a.points,
            100.0 * a.decision_agreement,
            a.max_abs_q_error,
            a.mean_abs_q_error,
            a.max_abs_action_error
        );
    };
    println!(
        "{} {:?} shield, T = {}: {} MACs per decision (paper size {}), model {} bytes",
        r.env, r.options.size, r.options.threshold, r.macs, r.paper_macs, r.model_bytes
    );
    show("fixed point vs its float networks", &r.fixed_vs_float);
    show("fixed point vs paper-size float", &r.fixed_vs_paper_float);
    if let Some(a) = &r.compact_float_vs_paper_float {
        show("compact float vs paper-size float", a);
    }
    println!("Safety% under AAA ({} episodes per rate, mean ± s.e.):", r.options.safety_episodes);
    println!("{:>6} {:>16} {:>16} {:>16}", "rate", "task only", "paper float", "exported fixed");
    for row in &r.safety {
        let c = |s: &sim::Summary| format!("{:.1} ± {:.1}", s.safety_pct.mean, s.safety_pct.std_err);
        println!(
            "{:>6.2} {:>16} {:>16} {:>16}",
            row.rate,
            c(&row.task_only),
            c(&row.paper_float),
            c(&row.exported_fixed)
        );
    }
    println!("({:.1} s)", r.wall_s);
}

fn print_eval(r: &host_trainer::experiments::eval::EvalResults) {
    let o = &r.options;
    println!(
        "{} under {} perturbation, {} episodes per point (seeds {}+k), noise x{}, gain {}, delay {}, T = {}",
        o.env,
        o.attack.name(),
        o.episodes,
        o.seed,
        o.dynamics.noise_scale,
        o.dynamics.actuator_gain,
        o.dynamics.action_delay,
        r.threshold.map_or("-".into(), |t| t.to_string())
    );
    println!(
        "{:<12} {:>5} {:>18} {:>18} {:>6} {:>7} {:>8} {:>9} {:>9} {:>10}",
        "method",
        "rate",
        "Safety% (95% CI)",
        "SS% (95% CI)",
        "goal%",
        "retain%",
        "shield%",
        "needless%",
        "deadlock",
        "near-dlock"
    );
    for row in &r.rows {
        let s = &row.summary;
        let ci = |st: &sim::Stat| format!("{:.1} [{:.1},{:.1}]", st.mean, st.ci95_low, st.ci95_high);
        let or_dash = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.1}"));
        println!(
            "{:<12} {:>5} {:>18} {:>18} {:>6.1} {:>7} {:>8.1} {:>9} {:>9.3} {:>10.3}",
            row.method.name(),
            row.rate,
            ci(&s.safety_pct),
            ci(&s.success_safety_pct),
            s.success_pct.mean,
            or_dash(row.retention_pct),
            s.safety_share_pct.mean,
            or_dash(s.needless_share_pct.map(|n| n.mean)),
            row.deadlocks_per_episode,
            row.deadlocks_near_per_episode
        );
    }
    println!("({:.1} s)", r.wall_s);
}

/// A TOML basic string literal.
fn toml_string(s: &str) -> String {
    toml::Value::String(s.to_string()).to_string()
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
