//! `host-trainer train-safety`: the safety critic and policy against a frozen task policy and adversary.

use super::*;

#[derive(clap::Args)]
pub(crate) struct Args {
    /// Environment: nav1, nav2, maze or gym:ENV_ID (default: the task run's).
    #[arg(long, value_parser = parse_env_name, conflicts_with = "resume")]
    env: Option<EnvName>,
    /// Task policy run directory (its best model).
    #[arg(long, required_unless_present = "resume", conflicts_with = "resume")]
    task: Option<PathBuf>,
    /// Adversary run directory (its critic becomes the shield).
    #[arg(long, required_unless_present = "resume", conflicts_with = "resume")]
    adversary: Option<PathBuf>,
    /// Which adversary agent: best, latest or ep-N.
    #[arg(long, value_name = "WHICH", conflicts_with = "resume")]
    adversary_checkpoint: Option<String>,
    #[command(flatten)]
    run: RunArgs,
}

pub(crate) fn run(args: Args) -> Result<(), host_trainer::Error> {
    let Args { env, task, adversary, adversary_checkpoint, run } = args;
    use host_trainer::agents::safety::{SafetyConfig, SafetyOptions, load_safety_config, train_safety};
    let progress = !run.quiet;
    if let Some(out) = run.resume_dir()? {
        let mut cfg = load_safety_config(&out)?;
        if let Some(n) = run.episodes {
            cfg.episodes = n;
        }
        return report_safety(train_safety(&cfg, &SafetyOptions { out, resume: true, progress })?);
    }
    let (Some(task), Some(adversary)) = (task, adversary) else {
        return Err(host_trainer::Error::Internal(
            "clap lets train-safety through without --task and --adversary".into(),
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
    let out = run.out.unwrap_or_else(|| PathBuf::from(format!("runs/{}-safety-seed{}", cfg.env.slug(), cfg.seed)));
    report_safety(train_safety(&cfg, &SafetyOptions { out, resume: false, progress })?)
}
