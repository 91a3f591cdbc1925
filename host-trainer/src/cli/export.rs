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
    /// Hidden width of the compact critic heads.
    #[arg(long, default_value_t = 32)]
    compact_width: usize,
    /// Hidden layers of each compact critic head (2 x 32 fits the firmware's 34,000-cycle
    /// decision budget on a Cortex-M4 with the default rule, at about 28,100 cycles; a third layer
    /// adds 4,096 MACs to the worst decision).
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
        compact_policy_width,
        distill_steps,
        episodes,
        safety_episodes,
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
