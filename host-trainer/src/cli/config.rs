//! `host-trainer config show`: the resolved defaults of a run as TOML.

use super::*;

#[derive(clap::Args)]
pub(crate) struct Args {
    #[command(subcommand)]
    action: ConfigAction,
}

pub(crate) fn run(args: Args) -> Result<(), host_trainer::Error> {
    let Args { action: ConfigAction::Show { env, role, algo } } = args;
    let toml = match (algo, role) {
        (Some(algo), _) => {
            let env = env.paper().ok_or_else(|| {
                host_trainer::Error::Config(format!(
                    "the baselines (--algo) run in the paper's environments, not in {env}"
                ))
            })?;
            TrainConfig::resolve_baseline(env, algo, None, &[])?.to_toml()?
        }
        (None, ConfigRole::Task) => TrainConfig::resolve(env, Role::Task, None, &[])?.to_toml()?,
        (None, ConfigRole::Adversary) => TrainConfig::resolve(env, Role::Adversary, None, &[])?.to_toml()?,
        (None, ConfigRole::Safety) => host_trainer::agents::safety::SafetyConfig::defaults(env).to_toml()?,
    };
    print!("{toml}");
    Ok(())
}
