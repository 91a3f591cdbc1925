//! `host-trainer pipeline`: The main job: train, choose T, export the compact fixed-point shield, evaluate, report.

use super::*;
use host_trainer::experiments::pipeline::{Budget, Executor, PipelineOptions, Stage, run_pipeline, run_stage};

/// Where the stages run.
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum ExecutorKind {
    /// In this process, one seed after the other.
    Local,
    /// Every stage of every seed as a Ray task (needs Ray: `bash scripts/python-env.sh ray`).
    Ray,
}

#[derive(clap::Args)]
pub(crate) struct Args {
    /// Environment: nav1, nav2, maze, or gym:ENV_ID (the protocol through the Gymnasium bridge:
    /// task, adversary, safety policy, sweep, export, evaluation; no baselines, local executor).
    #[arg(long, value_parser = parse_env_name, default_value = "nav2")]
    env: EnvName,
    /// Python files the bridge imports before it makes a gym:ENV_ID environment.
    #[arg(long = "import", value_name = "FILE.py")]
    imports: Vec<PathBuf>,

    /// Training seeds (SEED, SEED+1, ...).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..))]
    seeds: u16,
    /// First training seed.
    #[arg(long, default_value_t = 123_456)]
    seed: u64,
    /// quick (under 20 minutes for nav2 here) or paper (the reference's budgets).
    #[arg(long, value_enum, default_value_t = Budget::Quick)]
    budget: Budget,
    /// Output directory (default runs/pipeline-ENV-BUDGET).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Also train the paper's constrained baselines per seed, with the task policy's budget and
    /// settings, and put them in the evaluation and report: all six (lr, sqrl, rspo, rcpo, rp,
    /// rrl-mf) without a value, or those named (`--baselines lr,rcpo`).
    #[arg(long, value_enum, num_args = 0.., value_delimiter = ',', value_name = "ALGO,...")]
    baselines: Option<Vec<Algo>>,
    /// How new SAC runs compute gradients: fused (default) or autograd (candle's autograd,
    /// the reference the fused update is tested against).
    #[arg(long, value_enum, default_value_t = host_trainer::config::Gradients::Fused)]
    gradients: host_trainer::config::Gradients,
    #[command(flatten)]
    rules: RulesArg,
    /// Where the stages run: local (this process) or ray (every stage of every seed as a task
    /// on a Ray cluster, run by this same binary; results are the same). The Python with Ray
    /// is ADVEX_PYTHON, else .venv/bin/python, else python3.
    #[arg(long, value_enum, default_value_t = ExecutorKind::Local)]
    executor: ExecutorKind,
    /// A running Ray cluster (HOST:PORT, or `auto` for the one `ray start` runs on this
    /// machine); without it a one-node cluster is started for the run. The binary, the working
    /// directory and --out must be at the same paths on every node.
    #[arg(long, value_name = "ADDR")]
    ray_address: Option<String>,
    /// CPUs each stage declares to Ray, and the threads it runs.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..), value_name = "N")]
    ray_cpus_per_stage: u16,
    /// Run one stage of one seed (--seed; what the Ray executor's tasks run), e.g. `sweep`.
    #[arg(long, hide = true, value_parser = parse_stage, conflicts_with_all = ["executor", "ray_address"])]
    stage: Option<Stage>,
}

fn parse_stage(text: &str) -> Result<Stage, String> {
    Stage::parse(text).map_err(|e| e.to_string())
}

/// The baselines named on the command line, in report order; all six for a bare `--baselines`.
fn baselines(named: Option<Vec<Algo>>) -> Result<Vec<Algo>, host_trainer::Error> {
    use host_trainer::experiments::pipeline::BASELINES;
    let Some(named) = named else { return Ok(Vec::new()) };
    if named.is_empty() {
        return Ok(BASELINES.to_vec());
    }
    if let Some(bad) = named.iter().find(|a| !BASELINES.contains(a)) {
        return Err(host_trainer::Error::Config(format!(
            "--baselines: `{}` is not a baseline (lr, sqrl, rspo, rcpo, rp, rrl-mf)",
            bad.name()
        )));
    }
    Ok(BASELINES.into_iter().filter(|a| named.contains(a)).collect())
}

pub(crate) fn run(args: Args) -> Result<(), host_trainer::Error> {
    let Args {
        env,
        imports,
        seeds,
        seed,
        budget,
        out,
        baselines: named,
        gradients,
        rules,
        executor,
        ray_address,
        ray_cpus_per_stage,
        stage,
    } = args;
    if ray_address.is_some() && executor != ExecutorKind::Ray {
        return Err(host_trainer::Error::Config("--ray-address needs --executor ray".into()));
    }
    let out = out.unwrap_or_else(|| PathBuf::from(format!("runs/pipeline-{}-{}", env.slug(), budget.name())));
    let env = match env {
        EnvName::Paper(kind) => kind,
        EnvName::Gym(_) => {
            use host_trainer::experiments::pipeline::gym::{GymPipelineOptions, GymPlan, run_gym_pipeline};
            if named.is_some() || executor != ExecutorKind::Local || stage.is_some() {
                return Err(host_trainer::Error::Config(format!(
                    "in {env} the pipeline runs locally without baselines: --baselines, --executor and --stage are for the paper's environments"
                )));
            }
            let rule = rules.resolve_one(&env)?;
            let plan = GymPlan::of(budget);
            let imports = imports
                .iter()
                .map(|p| std::path::absolute(p).map_err(host_trainer::Error::io(p)))
                .collect::<Result<Vec<_>, _>>()?;
            let options = GymPipelineOptions {
                env,
                imports,
                seeds: usize::from(seeds),
                base_seed: seed,
                budget,
                plan,
                out,
                rule,
            };
            let started = std::time::Instant::now();
            let report = run_gym_pipeline(&options)?;
            println!("{}", std::fs::read_to_string(&report).map_err(host_trainer::Error::io(&report))?);
            eprintln!(
                "pipeline finished in {:.1} min; report: {}",
                started.elapsed().as_secs_f64() / 60.0,
                report.display()
            );
            return Ok(());
        }
    };
    if !imports.is_empty() {
        return Err(host_trainer::Error::Config("--import is for a gym:ENV_ID environment".into()));
    }
    let rules = rules.resolve(&EnvName::Paper(env))?;
    let executor = match executor {
        ExecutorKind::Local => Executor::Local,
        ExecutorKind::Ray => Executor::Ray(host_trainer::experiments::pipeline::ray::RayOptions {
            address: ray_address,
            python: sim::bridge::default_python(),
            cpus_per_stage: ray_cpus_per_stage,
        }),
    };
    let options = PipelineOptions {
        env,
        seeds: usize::from(seeds),
        base_seed: seed,
        budget,
        out,
        baselines: baselines(named)?,
        gradients,
        rules,
        executor,
    };
    if let Some(stage) = stage {
        if seeds != 1 {
            return Err(host_trainer::Error::Config("--stage runs one seed: give --seed, not --seeds".into()));
        }
        return run_stage(&options, seed, stage);
    }
    let started = std::time::Instant::now();
    let report = run_pipeline(&options)?;
    println!("{}", std::fs::read_to_string(&report).map_err(host_trainer::Error::io(&report))?);
    eprintln!("pipeline finished in {:.1} min; report: {}", started.elapsed().as_secs_f64() / 60.0, report.display());
    Ok(())
}
