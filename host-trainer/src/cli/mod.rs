//! The command line: one module per subcommand, each with its arguments and its `run`.

mod bench;
mod config;
mod eval;
mod explain;
mod export;
mod export_actor;
mod pil;
mod pipeline;
mod score;
mod sensitivity;
mod train;
mod train_safety;

use std::path::PathBuf;

use clap::{Parser, Subcommand};
use host_trainer::agents::train::{TrainOptions, evaluate, load_best, load_config};
use host_trainer::agents::train_run;
use host_trainer::config::{Algo, Role, TrainConfig};
use sim::EnvName;

/// `--env`: a paper environment or `gym:ENV_ID`.
fn parse_env_name(text: &str) -> Result<EnvName, String> {
    text.parse::<EnvName>().map_err(|e| e.to_string())
}

#[derive(Parser)]
#[command(name = "host-trainer", version, about = "Train the AdvEx-RL agents: SAC task policy and adversary")]
pub(crate) struct Cli {
    /// Worker threads for everything that runs side by side (the update's independent passes,
    /// evaluation and sweep episodes, the pipeline's concurrent training runs). Results do not
    /// depend on it. Default: the cores available.
    #[arg(long, global = true, value_name = "N")]
    threads: Option<usize>,
    #[command(subcommand)]
    command: Command,
}

/// The agents an evaluation runs: the task policy and the adversary (the AAA attacker).
#[derive(clap::Args)]
struct AgentArgs {
    /// Safety run (names the task policy and adversary; gives the float shield).
    #[arg(long)]
    safety: Option<PathBuf>,
    /// Task policy run (default: the safety run's).
    #[arg(long, required_unless_present = "safety")]
    task: Option<PathBuf>,
    /// Adversary run, the AAA attacker (default: the safety run's).
    #[arg(long, required_unless_present = "safety")]
    adversary: Option<PathBuf>,
    /// Which adversary agent: best, latest or ep-N (default: the safety run's, else latest).
    #[arg(long, value_name = "WHICH")]
    adversary_checkpoint: Option<String>,
}

/// The shield rule option of `export`.
#[derive(clap::Args)]
struct RuleArg {
    /// What the shield executes when it fires: `checked` (the safety action if the critic
    /// passes it too, else the reverse of the proposed action), `switch` (the paper's: the
    /// safety action), `blend` or `blend:N` (the first of N actions between the proposed and
    /// the safety action, nearest the proposed, that the critic passes), `slide` or `slide:N`
    /// (the first of N one-component replacements of the proposed action by the safety
    /// action's, smallest first, that the critic passes, else as `checked`), `trim` or `trim:N`
    /// (the first of N one-component parts of the safety action, its other components zero,
    /// smallest first, that the critic passes, else the reverse of the proposed action; `trim`
    /// costs what `checked` does). Each extra critic evaluation costs about 10,800 Cortex-M4
    /// cycles on the default compact shield (about 5,300 with `export --compact-layers 2`).
    /// [default: for `export` with the sweep's threshold, the rule it was swept with; otherwise
    /// the environment's: `trim:1` in nav1, `checked` elsewhere]
    #[arg(long, value_parser = host_trainer::shield::parse_rule)]
    rule: Option<shared_model::ShieldRule>,
}

/// The shield rules option `pipeline` and `sensitivity` share.
#[derive(clap::Args)]
struct RulesArg {
    /// The shield rules the threshold sweep judges, comma-separated, in order of preference: the
    /// sweep chooses a rule and a threshold T, a later rule only where it keeps a Safety% floor
    /// the earlier ones do not. Each rule as `export --rule` takes it: `checked`, `switch` (the
    /// paper's), `blend:N`, `slide:N` or `trim:N` (`export --help` says what each does). One
    /// rule sweeps that rule alone; a later rule is swept only where no threshold of the
    /// earlier ones keeps the floor under every attack. [default:
    /// the environment's: `trim:1,checked` in nav1, `checked,trim:1` in nav2 and the maze,
    /// `checked` in a Gymnasium environment, whose sweep takes one rule]
    #[arg(long = "rule", value_name = "RULE,...", value_delimiter = ',', value_parser = host_trainer::shield::parse_rule)]
    rules: Option<Vec<shared_model::ShieldRule>>,
}

impl RulesArg {
    /// The rules named, or `env`'s default ones; checked before any work starts.
    fn resolve(self, env: &EnvName) -> Result<Vec<shared_model::ShieldRule>, host_trainer::Error> {
        let rules = self.rules.unwrap_or_else(|| host_trainer::shield::default_rules_of(env));
        host_trainer::shield::check_rules(&rules)?;
        Ok(rules)
    }

    /// [`Self::resolve`] for a Gymnasium environment, whose sweep takes one rule.
    fn resolve_one(self, env: &EnvName) -> Result<shared_model::ShieldRule, host_trainer::Error> {
        match self.resolve(env)?[..] {
            [rule] => Ok(rule),
            ref rules => Err(host_trainer::Error::Config(format!(
                "in {env} the sweep takes one shield rule, not `{}`",
                host_trainer::shield::rules_name(rules)
            ))),
        }
    }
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
    #[arg(long, requires = "out", conflicts_with_all = ["config", "set", "seed"])]
    resume: bool,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

impl RunArgs {
    /// The run directory to continue with `--resume` (clap has refused every other setting: the
    /// configuration is the run directory's).
    fn resume_dir(&self) -> Result<Option<PathBuf>, host_trainer::Error> {
        if !self.resume {
            return Ok(None);
        }
        let out = self
            .out
            .clone()
            .ok_or_else(|| host_trainer::Error::Internal("clap lets --resume through without --out".into()))?;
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
        /// Environment: nav1, nav2, maze or gym:ENV_ID.
        #[arg(long, value_parser = parse_env_name)]
        env: EnvName,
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
    Pipeline(pipeline::Args),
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
    Train(train::Args),
    /// Train the safety critic and safety policy against a frozen task policy and adversary
    /// (paper Eq. 10/11 with the rollout mechanism, spec section 4).
    ///
    /// Same run-directory conventions as `train`: config.toml, seed, metrics.csv, checkpoints/,
    /// best.safetensors (picked by the shielded Safety% under AAA, see select_by), --resume.
    #[command(
        after_long_help = "Example:\n  host-trainer train-safety --task runs/nav2-task-seed123456 \\\n      --adversary runs/nav2-adversary-seed123456 --out runs/nav2-safety"
    )]
    TrainSafety(train_safety::Args),
    /// Sweep the shield threshold T under the AAA and the random attack and choose T (spec
    /// section 5).
    ///
    /// Runs the task policy behind the float shield (the adversary critic and safety policy of
    /// a train-safety run) for every T, beside the unshielded task policy on the same seeded
    /// episodes. Writes sensitivity.csv, sensitivity.json and sensitivity.svg into --out and
    /// prints the table. The chosen T keeps --min-safety Safety% at every attacked rate of both
    /// attacks (of AAA where no T keeps it under both) and, among those, lets the unperturbed
    /// agent reach the goal most often; then the larger safety margin (up to 99%), the larger
    /// Success-Safety% under attack, the larger T.
    #[command(
        after_long_help = "Example:\n  host-trainer sensitivity --safety runs/nav2-safety --thresholds=-1:1.9:0.1 --episodes 20"
    )]
    Sensitivity(sensitivity::Args),
    /// Quantise the shield (adversary twin critic + safety policy) into a shared-model file.
    ///
    /// The compact size (default, the firmware's) distils both networks into small ones first;
    /// paper exports the trained networks as they are. Prints the fidelity report (fixed vs
    /// float Q error and decision agreement on perturbed rollouts, compact vs paper agreement,
    /// Safety% under AAA side by side) and writes it as MODEL.fidelity.json beside the model.
    #[command(
        after_long_help = "Examples:\n  host-trainer export --safety runs/nav2-safety --out models/nav2-compact.bin\n  host-trainer export --safety runs/nav2-safety --size paper --out models/nav2-paper.bin"
    )]
    Export(export::Args),
    /// The paper's perturbation sweep: task policy alone (sac), float shield, exported
    /// fixed-point shield and the random-action ablation, on the same seeded episodes per rate.
    ///
    /// Writes episodes.jsonl, results.json, results.csv, safety.svg and success_safety.svg
    /// into --out and prints the table.
    #[command(
        after_long_help = "Examples:\n  host-trainer eval --safety runs/nav2-safety --model models/nav2-compact.bin --out results/nav2-aaa\n  host-trainer eval --safety runs/nav1-safety --model models/nav1-compact.bin --attack random \\\n      --noise-scale 10 --out results/nav1-random-10x\n  host-trainer eval --safety runs/nav2-safety --model models/nav2-compact.bin --deadlock --out results/nav2-deadlock"
    )]
    Eval(eval::Args),
    /// safety-CAPS: graphs that explain when and why the shield acts (the paper's
    /// interpretability part).
    ///
    /// Runs seeded episodes of the task policy under the attack, alone and with the shield
    /// (--model: the fixed-point one; else the float one at the sweep's T), finds abstract
    /// states (a shallow tree over the observation: readable predicates), trains RE (a 64-64
    /// risk estimate, scored on held-out states) and writes, into --out, one graph per rollout
    /// set (DOT and SVG, laid out by Graphviz's `dot`: nodes with the action, the shield's
    /// share, Q_adv against T, TS and RE; edges with who acted), a map of the environment,
    /// explain.json and index.html, one self-contained page with all of it.
    #[command(after_long_help = "Examples:
  host-trainer explain --safety runs/pipeline-nav2-quick/seed-123456/safety \
      --model runs/pipeline-nav2-quick/seed-123456/nav2-compact.bin --attack aaa --rate 1
  host-trainer explain --safety runs/maze-safety --attack random --rate 0.75 --states 8 --out explain/maze")]
    Explain(explain::Args),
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
    Pil(pil::Args),
    /// Configurations: `config show` prints the resolved defaults of a run as TOML, every key
    /// that `--set KEY=VALUE` and `--config FILE` take.
    #[command(
        after_long_help = "Examples:\n  host-trainer config show --env nav2 --role adversary\n  host-trainer config show --env maze --algo sqrl > maze-sqrl.toml"
    )]
    Config(config::Args),
    /// Save a run's policy alone (safetensors) beside a copy of its config.toml: what acting
    /// needs, e.g. the committed SIL test agents.
    #[command(
        after_long_help = "Example:\n  host-trainer export-actor --run runs/nav2-task-seed123456 --out tests/fixtures/nav2-task"
    )]
    ExportActor(export_actor::Args),
    /// Deterministic evaluation of a run's best model: goal and violation rates.
    #[command(after_long_help = "Example:\n  host-trainer score --run runs/nav1-task-seed123456 --episodes 100")]
    Score(score::Args),
    /// SAC updates per second and training-loop env steps per second, as a table.
    #[command(
        after_long_help = "Examples:\n  host-trainer bench --quick\n  host-trainer bench --torch-python ~/venv-torch/bin/python --torch-script path/to/sac_torch.py"
    )]
    Bench(bench::Args),
}

pub(crate) fn run(cli: Cli) -> Result<(), host_trainer::Error> {
    host_trainer::parallel::configure(cli.threads.unwrap_or_else(host_trainer::parallel::available_threads))?;
    match cli.command {
        Command::Pipeline(args) => pipeline::run(args),
        Command::Train(args) => train::run(args),
        Command::TrainSafety(args) => train_safety::run(args),
        Command::Sensitivity(args) => sensitivity::run(args),
        Command::Export(args) => export::run(args),
        Command::Eval(args) => eval::run(args),
        Command::Explain(args) => explain::run(args),
        Command::Pil(args) => pil::run(args),
        Command::Config(args) => config::run(args),
        Command::ExportActor(args) => export_actor::run(args),
        Command::Score(args) => score::run(args),
        Command::Bench(args) => bench::run(args),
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
        e.map_or("none".to_string(), |e| match (e.alone_cost, e.shielded_cost) {
            (Some(alone), Some(shielded)) => format!(
                "alone {:.1}% cost-free ({alone:.1} cost per episode), shielded under AAA {:.1}% cost-free ({shielded:.1}, shield share {:.0}%)",
                e.alone_safety_pct, e.shielded_safety_pct, e.shield_share_pct
            ),
            _ => format!(
                "alone {:.1}%, shielded under AAA {:.1}% (SS {:.1}%, shield share {:.0}%)",
                e.alone_safety_pct, e.shielded_safety_pct, e.shielded_success_safety_pct, e.shield_share_pct
            ),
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
    // clap requires --task and --adversary unless --safety names them.
    let missing =
        |what: &str| host_trainer::Error::Internal(format!("{command}: clap lets no --{what} and no --safety through"));
    let task_run = task
        .or_else(|| safety_parts.as_ref().map(|(c, _)| PathBuf::from(&c.task_run)))
        .ok_or_else(|| missing("task"))?;
    let adversary_run = adversary
        .or_else(|| safety_parts.as_ref().map(|(c, _)| PathBuf::from(&c.adversary_run)))
        .ok_or_else(|| missing("adversary"))?;
    let which = adversary_checkpoint
        .or_else(|| safety_parts.as_ref().map(|(c, _)| c.adversary_checkpoint.clone()))
        .unwrap_or_else(|| "latest".into());
    let frozen = host_trainer::agents::safety::Frozen::open(&task_run, &adversary_run, &which, None)?;
    Ok((safety_parts, frozen))
}

/// The sweep's chosen threshold and the rule it was swept with (`None` for a Gymnasium sweep,
/// which records no rule).
fn chosen_shield(safety: &std::path::Path) -> Result<(f64, Option<shared_model::ShieldRule>), host_trainer::Error> {
    let path = safety.join("sensitivity").join("sensitivity.json");
    let text = std::fs::read_to_string(&path).map_err(|_| {
        host_trainer::Error::Config(format!(
            "no --threshold given and no sweep at {}: run `host-trainer sensitivity --safety {}` or pass --threshold",
            path.display(),
            safety.display()
        ))
    })?;
    // A paper environment's sweep or a Gymnasium environment's: both record `chosen`; a paper
    // environment's names the rule it was chosen with (a record from before sweeps chose among
    // rules names the one rule swept in its options, and one from before rules were swept is
    // the paper's switch).
    #[derive(serde::Deserialize)]
    struct SweptRule {
        #[serde(default = "host_trainer::shield::paper_rule")]
        rule: shared_model::ShieldRule,
    }
    #[derive(serde::Deserialize)]
    struct Chosen {
        chosen: f64,
        chosen_rule: Option<shared_model::ShieldRule>,
        options: Option<SweptRule>,
    }
    let sweep: Chosen = serde_json::from_str(&text)
        .map_err(|e| host_trainer::Error::Parse { path: path.to_path_buf(), reason: e.to_string() })?;
    Ok((sweep.chosen, sweep.chosen_rule.or(sweep.options.map(|o| o.rule))))
}

/// One line of an export's agreement report.
fn show_agreement(name: &str, a: &host_trainer::shield::export::Agreement) {
    let on_intervening =
        a.intervention_agreement.map_or_else(String::new, |v| format!(" (whether to intervene {:.4}%)", 100.0 * v));
    let se = a.decision_agreement_se.map_or_else(String::new, |se| format!(" ± {:.2}", 100.0 * se));
    let clear = a.clear_of_threshold.map_or_else(String::new, |c| {
        format!(" ({:.4}% on the {:.1}% clear of T by {:.2})", 100.0 * c.agreement, 100.0 * c.share, c.margin)
    });
    println!(
        "{name:<34} {:>7} pts  agreement {:>8.4}%{se}{on_intervening}{clear}  max|dQ| {:.3e}  mean|dQ| {:.3e}  max|da| {:.3e}",
        a.points,
        100.0 * a.decision_agreement,
        a.max_abs_q_error,
        a.mean_abs_q_error,
        a.max_abs_action_error
    );
}

fn print_report(r: &host_trainer::shield::export::FidelityReport) {
    let show = show_agreement;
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
