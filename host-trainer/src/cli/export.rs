//! `host-trainer export`: Quantise the shield (adversary twin critic + safety policy) into a shared-model file.

use super::*;

#[derive(clap::Args)]
pub(crate) struct Args {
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
    /// Hidden width of the compact critic heads [default: 32; 16 in a Gymnasium environment,
    /// which fits the cycle budget at Safety Gym's observation sizes].
    #[arg(long)]
    compact_width: Option<usize>,
    /// Hidden layers of each compact critic head [default: 4; 2 in a Gymnasium environment]. One
    /// head of 4 x 32 takes about 28,000 Cortex-M4 cycles per worst decision with the default
    /// rule, of the firmware's 34,000.
    #[arg(long)]
    compact_layers: Option<usize>,
    /// Compact critic heads [default: 1; 2 in a Gymnasium environment]: 1 distils min(Q1, Q2),
    /// the value the shield compares with T, into one network; 2 distils each head of the
    /// adversary's twin critic into its own (each critic evaluation then costs twice a head's).
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=2))]
    compact_heads: Option<u8>,
    /// Hidden width of the compact safety policy (two hidden layers) [default: 32; 16 in a
    /// Gymnasium environment].
    #[arg(long)]
    compact_policy_width: Option<usize>,
    /// Distillation steps (batches of 1024) [default: 320000; 10000 in a Gymnasium environment].
    #[arg(long)]
    distill_steps: Option<usize>,
    /// Episodes per (attack, rate) cell of the data and report rollouts [default: 10; 2 in a
    /// Gymnasium environment, whose episodes are ten times longer].
    #[arg(long)]
    episodes: Option<usize>,
    /// Episodes per AAA rate of the Safety% comparison.
    #[arg(long, default_value_t = 100)]
    safety_episodes: usize,
    /// Largest compact decision cost accepted, in multiply-accumulates of the worst decision
    /// (every critic evaluation of the rule and the policy) [default: 8000; 8700 in a Gymnasium
    /// environment]. The default compact shield costs 7,616 (about 28,000 Cortex-M4 cycles of the
    /// firmware's 34,000). A model over it is refused before quantisation; the firmware's cost
    /// table (`PIL_MODEL=MODEL.bin cargo test -p advex-tests --test qemu firmware_runs_the_exported
    /// -- --nocapture`) is the real measure.
    #[arg(long)]
    mac_budget: Option<usize>,
    /// Model file to write.
    #[arg(long)]
    out: PathBuf,
}

pub(crate) fn run(args: Args) -> Result<(), host_trainer::Error> {
    let Args {
        safety,
        adversary,
        adversary_checkpoint,
        threshold,
        rule: RuleArg { rule },
        size,
        compact_width,
        compact_layers,
        compact_heads,
        compact_policy_width,
        distill_steps,
        episodes,
        safety_episodes,
        mac_budget,
        out,
    } = args;
    use host_trainer::shield::export::{ExportOptions, export, write_export};
    let (mut cfg, agent) = host_trainer::agents::safety::load_safety(&safety)?;
    if let Some(a) = adversary {
        cfg.adversary_run = a.display().to_string();
    }
    if let Some(w) = adversary_checkpoint {
        cfg.adversary_checkpoint = w;
    }
    let frozen = host_trainer::agents::safety::Frozen::load(&cfg)?;
    let gym = cfg.env.gym_id().is_some();
    // The sweep's rule goes with its threshold: a threshold is chosen for the rule it was swept
    // with.
    let (threshold, swept_rule) = match threshold {
        Some(t) => (t, None),
        None => chosen_shield(&safety)?,
    };
    let rule = rule.or(swept_rule).unwrap_or_else(|| host_trainer::shield::default_rule_of(&cfg.env));
    let defaults = if gym { host_trainer::shield::export_gym::gym_export_defaults() } else { ExportOptions::default() };
    let options = ExportOptions {
        threshold,
        rule,
        size,
        compact_width: compact_width.unwrap_or(defaults.compact_width),
        compact_layers: compact_layers.unwrap_or(defaults.compact_layers),
        compact_heads: compact_heads.map_or(defaults.compact_heads, usize::from),
        compact_policy_width: compact_policy_width.unwrap_or(defaults.compact_policy_width),
        distill_steps: distill_steps.unwrap_or(defaults.distill_steps),
        episodes: episodes.unwrap_or(defaults.episodes),
        safety_episodes,
        mac_budget: mac_budget.unwrap_or(defaults.mac_budget),
        ..defaults
    };
    if gym {
        let mut env = host_trainer::agents::gym::spawn(&cfg.env, &frozen.gym_imports)?;
        let (bytes, report, vectors) = host_trainer::shield::export_gym::export_gym(
            &cfg,
            &agent,
            &frozen.task,
            &frozen.adversary,
            &mut env,
            &options,
        )?;
        host_trainer::shield::export_gym::write_gym_export(&out, &bytes, &report, &vectors)?;
        print_gym_report(&report);
        print_written(&out, bytes.len(), vectors.len());
        return Ok(());
    }
    let exported = export(&cfg, &agent, &frozen.task, &frozen.adversary, &options)?;
    write_export(&out, &exported)?;
    print_report(&exported.report);
    print_written(&out, exported.bytes.len(), exported.vectors.len());
    Ok(())
}

fn print_gym_report(r: &host_trainer::shield::export_gym::GymFidelityReport) {
    println!(
        "{} {:?} shield, T = {}: {} MACs per decision (paper size {}), model {} bytes, {} recorded inputs ({} held out)",
        r.env, r.options.size, r.options.threshold, r.macs, r.paper_macs, r.model_bytes, r.points.0, r.points.1
    );
    show_agreement("fixed point vs its float networks", &r.fixed_vs_float);
    show_agreement("fixed point vs paper-size float", &r.fixed_vs_paper_float);
    if let Some(a) = &r.compact_float_vs_paper_float {
        show_agreement("compact float vs paper-size float", a);
    }
}

fn print_written(out: &std::path::Path, bytes: usize, vectors: usize) {
    println!(
        "wrote {} ({bytes} bytes), {} and {} ({vectors} parity inputs)",
        out.display(),
        out.with_extension("fidelity.json").display(),
        out.with_extension("vectors.txt").display(),
    );
}
