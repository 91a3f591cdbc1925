//! The Ray executor: every stage of every seed as a Ray task.
//!
//! The pipeline writes its stage graph (`OUT/ray/dag.json`: per stage the command line, the
//! CPUs it declares, the stages it needs and its log file) and runs the driver
//! (`ray_driver.py`, compiled into this binary and written to `OUT/ray/driver.py`) with the
//! project's Python. The driver submits one Ray task per stage with its dependencies; each task
//! runs this same `host-trainer` binary as `pipeline ... --seeds 1 --seed S --stage NAME` in the
//! pipeline's working directory and waits for it. The driver shows the graph's progress, retries
//! a stage whose worker died (the stage resumes from its run directory's checkpoints), stops the
//! graph at the first stage that fails, and writes `OUT/ray/result.json`. The pipeline then
//! reads the stages' files and writes the report exactly as the local executor does.
//!
//! The cluster sees the same paths as this process: the binary, the working directory and the
//! output directory must be on storage every node mounts at the same place (on a one-node
//! cluster, local disk). It does not copy files between nodes, and it does not start or stop a
//! cluster it was given an address of.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use serde::{Deserialize, Serialize};

use super::{PipelineOptions, Stage};
use crate::run::dir::write_atomic;
use crate::{Error, Result};

/// The driver program, written next to the graph it runs.
const DRIVER: &str = include_str!("ray_driver.py");

/// How a worker's death is retried before the pipeline gives up.
const MAX_RETRIES: u32 = 3;

/// Where and how the Ray executor runs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RayOptions {
    /// A running cluster's address (`HOST:PORT`, or `auto` for the one `ray start` left on this
    /// machine); `None` starts a one-node cluster for this pipeline and stops it at the end.
    pub address: Option<String>,
    /// The Python interpreter that has Ray (`sim::bridge::default_python`: the project's
    /// environment unless `ADVEX_PYTHON` names another).
    pub python: PathBuf,
    /// CPUs every stage declares, and the worker threads it runs.
    pub cpus_per_stage: u16,
}

/// The graph the driver runs.
#[derive(Debug, Serialize)]
struct Dag {
    address: Option<String>,
    max_retries: u32,
    result: PathBuf,
    stages: Vec<DagStage>,
}

#[derive(Debug, Serialize)]
struct DagStage {
    id: String,
    seed: u64,
    stage: String,
    argv: Vec<String>,
    cwd: PathBuf,
    cpus: u16,
    needs: Vec<String>,
    log: PathBuf,
}

/// What the driver reports.
#[derive(Debug, Deserialize)]
struct DriverResult {
    ok: bool,
    #[serde(default)]
    error: Option<String>,
    #[serde(default)]
    stages: Vec<StageRecord>,
}

#[derive(Debug, Deserialize)]
struct StageRecord {
    seed: u64,
    stage: String,
    seconds: f64,
    attempts: u32,
}

fn stage_id(seed: u64, stage: Stage) -> String {
    format!("seed-{seed}/{}", stage.name())
}

/// The command line that runs `stage` of `seed` alone: the pipeline's own options, one seed.
fn stage_argv(exe: &Path, options: &PipelineOptions, ray: &RayOptions, seed: u64, stage: Stage) -> Vec<String> {
    let mut argv = vec![
        exe.display().to_string(),
        "--threads".into(),
        ray.cpus_per_stage.to_string(),
        "pipeline".into(),
        "--env".into(),
        options.env.to_string(),
        "--budget".into(),
        options.budget.name().into(),
        "--out".into(),
        options.out.display().to_string(),
        "--gradients".into(),
        options.gradients.name().into(),
        "--rule".into(),
        crate::shield::rules_name(&options.rules),
        "--seeds".into(),
        "1".into(),
        "--seed".into(),
        seed.to_string(),
    ];
    if !options.baselines.is_empty() {
        argv.push("--baselines".into());
        argv.push(options.baselines.iter().map(|a| a.name()).collect::<Vec<_>>().join(","));
    }
    argv.extend(["--stage".into(), stage.name()]);
    argv
}

fn dag(options: &PipelineOptions, ray: &RayOptions, dir: &Path) -> Result<Dag> {
    let exe = std::env::current_exe().map_err(Error::io("the host-trainer executable"))?;
    let cwd = std::env::current_dir().map_err(Error::io("the working directory"))?;
    let logs = cwd.join(dir).join("logs");
    let mut stages = Vec::new();
    for seed in super::seeds(options) {
        for stage in Stage::all(&options.baselines) {
            stages.push(DagStage {
                id: stage_id(seed, stage),
                seed,
                stage: stage.name(),
                argv: stage_argv(&exe, options, ray, seed, stage),
                cwd: cwd.clone(),
                cpus: ray.cpus_per_stage,
                needs: stage.needs(&options.baselines).into_iter().map(|n| stage_id(seed, n)).collect(),
                log: logs.join(format!("seed-{seed}-{}.log", stage.name())),
            });
        }
    }
    Ok(Dag {
        address: ray.address.clone(),
        max_retries: MAX_RETRIES,
        result: cwd.join(dir).join("result.json"),
        stages,
    })
}

/// Fails with the way to install Ray when `python` cannot import it.
fn check_python(python: &Path) -> Result<()> {
    let tool = || format!("ray ({})", python.display());
    let output =
        Command::new(python).args(["-c", "import ray; print(ray.__version__)"]).stdin(Stdio::null()).output().map_err(
            |e| Error::Tool {
                tool: tool(),
                reason: format!(
                    "cannot run the Python interpreter: {e}; create the project's environment with \
                 `bash scripts/python-env.sh ray`, or name one with ADVEX_PYTHON"
                ),
            },
        )?;
    if !output.status.success() {
        let stderr = String::from_utf8_lossy(&output.stderr);
        let last = stderr.lines().last().unwrap_or("no message");
        return Err(Error::Tool {
            tool: tool(),
            reason: format!("this Python cannot import Ray ({last}); install it with `bash scripts/python-env.sh ray`"),
        });
    }
    Ok(())
}

/// Run every stage of every seed on Ray; the wall times of each seed's stages, in stage order.
pub fn run(options: &PipelineOptions, ray: &RayOptions) -> Result<HashMap<u64, Vec<(String, f64)>>> {
    if ray.cpus_per_stage == 0 {
        return Err(Error::Config("--ray-cpus-per-stage must be at least 1".into()));
    }
    check_python(&ray.python)?;
    let dir = options.out.join("ray");
    std::fs::create_dir_all(dir.join("logs")).map_err(Error::io(&dir))?;
    let graph = dag(options, ray, &dir)?;
    let json =
        serde_json::to_string_pretty(&graph).map_err(|e| Error::Internal(format!("serialising the graph: {e}")))?;
    let (dag_path, driver_path) = (dir.join("dag.json"), dir.join("driver.py"));
    write_atomic(&dag_path, json.as_bytes())?;
    write_atomic(&driver_path, DRIVER.as_bytes())?;
    crate::run::dir::remove_if_present(&graph.result)?;
    eprintln!(
        "ray: {} stages of {} seed(s) on {}; logs in {}",
        graph.stages.len(),
        options.seeds,
        ray.address.as_deref().unwrap_or("a one-node cluster started for this run"),
        dir.join("logs").display()
    );
    let status = Command::new(&ray.python)
        .arg(&driver_path)
        .arg(&dag_path)
        .stdin(Stdio::null())
        .status()
        .map_err(|e| Error::Tool { tool: "ray driver".into(), reason: format!("cannot start it: {e}") })?;
    let result: Option<DriverResult> =
        std::fs::read_to_string(&graph.result).ok().and_then(|t| serde_json::from_str(&t).ok());
    let result = match result {
        Some(r) if r.ok => r,
        Some(r) => {
            let error = r.error.unwrap_or_else(|| "no message".into());
            return Err(Error::Tool {
                tool: "ray".into(),
                reason: format!("{error}\nEvery finished stage is kept: run the same pipeline again to continue."),
            });
        }
        None => {
            return Err(Error::Tool {
                tool: "ray driver".into(),
                reason: format!("ended ({status}) without writing {}; its messages are above", graph.result.display()),
            });
        }
    };
    let mut times: HashMap<u64, Vec<(String, f64)>> = HashMap::new();
    for seed in super::seeds(options) {
        let seed_times = times.entry(seed).or_default();
        for stage in Stage::all(&options.baselines) {
            let record = result.stages.iter().find(|r| r.seed == seed && r.stage == stage.name()).ok_or_else(|| {
                Error::Tool { tool: "ray driver".into(), reason: format!("no record of {}", stage_id(seed, stage)) }
            })?;
            let retried = if record.attempts > 1 { format!(", {} attempts", record.attempts) } else { String::new() };
            seed_times.push((format!("{}{retried}", stage.name()), record.seconds));
        }
    }
    Ok(times)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Algo;

    #[test]
    fn a_stage_command_repeats_the_pipeline_options_for_one_seed() {
        let options = PipelineOptions {
            env: sim::EnvKind::Nav1,
            seeds: 3,
            base_seed: 10,
            budget: super::super::Budget::Smoke,
            out: "runs/x".into(),
            baselines: vec![Algo::Lr, Algo::Rcpo],
            gradients: crate::config::Gradients::Fused,
            rules: vec![shared_model::ShieldRule::Switch, shared_model::ShieldRule::Checked],
            executor: super::super::Executor::Local,
        };
        let ray = RayOptions { address: None, python: "python3".into(), cpus_per_stage: 1 };
        let argv = stage_argv(Path::new("/bin/ht"), &options, &ray, 11, Stage::Sweep).join(" ");
        assert_eq!(
            argv,
            "/bin/ht --threads 1 pipeline --env nav1 --budget smoke --out runs/x --gradients fused --rule switch,checked \
             --seeds 1 --seed 11 --baselines lr,rcpo --stage sweep"
        );
        let graph = dag(&options, &ray, Path::new("runs/x/ray")).unwrap();
        assert_eq!(graph.stages.len(), 3 * Stage::all(&options.baselines).len());
        let eval = graph.stages.iter().find(|s| s.id == "seed-12/eval-aaa").unwrap();
        assert_eq!(eval.needs, ["seed-12/export", "seed-12/baseline-lr", "seed-12/baseline-rcpo"]);
        assert!(eval.log.is_absolute() && graph.result.is_absolute());
    }
}
