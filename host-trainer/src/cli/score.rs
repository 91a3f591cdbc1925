//! `host-trainer score`: Deterministic evaluation of a run's best model: goal and violation rates.

use super::*;

#[derive(clap::Args)]
pub(crate) struct Args {
    /// Run directory.
    #[arg(long)]
    run: PathBuf,
    /// Episodes (fixed, seeded starts).
    #[arg(long, default_value_t = 100)]
    episodes: usize,
}

pub(crate) fn run(args: Args) -> Result<(), host_trainer::Error> {
    let Args { run, episodes } = args;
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
