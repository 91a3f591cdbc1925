//! `host-trainer pipeline`: The main job: train, choose T, export the compact fixed-point shield, evaluate, report.

use super::*;

#[derive(clap::Args)]
pub(crate) struct Args {
    /// Environment.
    #[arg(long, value_enum, default_value_t = EnvKind::Nav2)]
    env: EnvKind,
    /// Training seeds (SEED, SEED+1, ...).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..))]
    seeds: u16,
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
}

pub(crate) fn run(args: Args) -> Result<(), host_trainer::Error> {
    let Args { env, seeds, seed, budget, out, baselines, gradients, rule: RuleArg { rule } } = args;
    use host_trainer::experiments::pipeline::{PipelineOptions, run_pipeline};
    let out =
        out.unwrap_or_else(|| PathBuf::from(format!("runs/pipeline-{env}-{}", format!("{budget:?}").to_lowercase())));
    let started = std::time::Instant::now();
    let report = run_pipeline(&PipelineOptions {
        env,
        seeds: usize::from(seeds),
        base_seed: seed,
        budget,
        out,
        baselines,
        gradients,
        rule,
    })?;
    println!("{}", std::fs::read_to_string(&report).map_err(host_trainer::Error::io(&report))?);
    eprintln!("pipeline finished in {:.1} min; report: {}", started.elapsed().as_secs_f64() / 60.0, report.display());
    Ok(())
}
