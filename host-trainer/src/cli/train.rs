//! `host-trainer train`: Train a SAC task policy (task reward) or adversary (adv_reward) into a run directory.

use super::*;

#[derive(clap::Args)]
pub(crate) struct Args {
    /// Environment: nav1, nav2, maze, or gym:ENV_ID (a Gymnasium environment in a child Python
    /// process, e.g. gym:SafetyCarGoal1-v0; `scripts/python-env.sh safety-gym` installs
    /// Safety-Gymnasium).
    #[arg(long, value_parser = parse_env_name, required_unless_present = "resume", conflicts_with = "resume")]
    env: Option<EnvName>,
    /// Which reward to learn from (the baselines: task, the default with --algo).
    #[arg(long, value_enum, required_unless_present_any = ["resume", "algo"], conflicts_with = "resume")]
    role: Option<Role>,
    /// Learning algorithm: AdvEx-RL's plain SAC (default) or a baseline.
    #[arg(long, value_enum, conflicts_with = "resume")]
    algo: Option<Algo>,
    /// A Python file the bridge imports before it makes a gym:ENV_ID environment (to register
    /// your own); repeatable, recorded in the run's configuration.
    #[arg(long = "import", value_name = "FILE.py", conflicts_with = "resume")]
    imports: Vec<PathBuf>,
    #[command(flatten)]
    run: RunArgs,
}

pub(crate) fn run(args: Args) -> Result<(), host_trainer::Error> {
    let Args { env, role, algo, imports, run } = args;
    let progress = !run.quiet;
    if let Some(out) = run.resume_dir()? {
        let mut cfg = load_config(&out)?;
        if let Some(n) = run.episodes {
            cfg.episodes = n;
        }
        return report(train_run(&cfg, &TrainOptions { out, resume: true, progress })?);
    }
    let (file, overrides) = run.layers(Vec::new())?;
    let mut cfg = match (env, role, algo) {
        (Some(env), Some(role), None) => TrainConfig::resolve(env, role, file.as_deref(), &overrides)?,
        (Some(EnvName::Paper(env)), None | Some(Role::Task), Some(algo)) => {
            TrainConfig::resolve_baseline(env, algo, file.as_deref(), &overrides)?
        }
        (Some(env @ EnvName::Gym(_)), None | Some(Role::Task), Some(_)) => {
            return Err(host_trainer::Error::Config(format!(
                "the baselines (--algo) run in the paper's environments (nav1, nav2, maze), not in {env}"
            )));
        }
        (Some(_), Some(Role::Adversary), Some(_)) => {
            return Err(host_trainer::Error::Config(
                "--algo trains a baseline task policy: it cannot be combined with --role adversary".into(),
            ));
        }
        (None, ..) | (Some(_), None, None) => {
            return Err(host_trainer::Error::Internal(
                "clap lets train through without --env and --role or --algo".into(),
            ));
        }
    };
    if !imports.is_empty() {
        cfg.gym_imports = imports
            .iter()
            .map(|p| std::path::absolute(p).map_err(host_trainer::Error::io(p)))
            .collect::<Result<_, _>>()?;
        cfg.validate()?;
    }
    let name = if cfg.algo == Algo::Sac && algo.is_none() { cfg.role.name() } else { cfg.algo.name() };
    let out = run.out.unwrap_or_else(|| PathBuf::from(format!("runs/{}-{name}-seed{}", cfg.env.slug(), cfg.seed)));
    report(train_run(&cfg, &TrainOptions { out, resume: false, progress })?)
}
