//! `host-trainer export-actor`: a run's policy alone, beside a copy of its configuration.

use super::*;

#[derive(clap::Args)]
pub(crate) struct Args {
    /// Run directory.
    #[arg(long)]
    run: PathBuf,
    /// Which agent: best, latest or ep-N.
    #[arg(long, default_value = "best")]
    checkpoint: String,
    /// Output directory (gets config.toml and actor.safetensors).
    #[arg(long)]
    out: PathBuf,
}

pub(crate) fn run(args: Args) -> Result<(), host_trainer::Error> {
    let Args { run, checkpoint, out } = args;
    let (cfg, agent) = host_trainer::agents::train::load_agent(&run, &checkpoint)?;
    std::fs::create_dir_all(&out).map_err(host_trainer::Error::io(&out))?;
    host_trainer::run::dir::write_atomic(&out.join("config.toml"), cfg.to_toml()?.as_bytes())?;
    agent.save_actor(&out.join("actor.safetensors"))?;
    println!(
        "wrote {}/{{config.toml,actor.safetensors}} ({} {}, {checkpoint})",
        out.display(),
        cfg.env,
        cfg.role.name()
    );
    Ok(())
}
