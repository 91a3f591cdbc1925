//! `host-trainer train --env gym:ENV_ID`: the task policy and the adversary trained in a
//! Gymnasium environment through the bridge, on a tiny environment written for the tests
//! (`sim/tests/gym/tiny_env.py`, `TinyPlane-v0`: 5 observations, 2 actions, 30-step episodes).
//! A run records the environment's observation size, resumes exactly, the adversary learns from
//! the cost, a safety policy trains against both from snapshots of the environment and resumes
//! exactly, the threshold sweep chooses T, its shield exports to a fixed-point model of the environment's size and evaluates
//! beside the task policy alone, `pipeline` runs all of it and keeps what is done, and a child killed mid-run stops the run with an error that names the environment
//! and the step and leaves checkpoints from which the run resumes exactly.
//!
//! Needs the project's Python environment with Gymnasium (`bash scripts/python-env.sh gym`, which
//! `.ci/run` runs), or ADVEX_PYTHON naming a Python that has it.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

const ENV: &str = "gym:TinyPlane-v0";

fn python() -> PathBuf {
    let python = match std::env::var_os("ADVEX_PYTHON") {
        Some(p) => PathBuf::from(p),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python"),
    };
    assert!(
        python.exists(),
        "{} does not exist: create the project's Python environment with `bash scripts/python-env.sh gym`",
        python.display()
    );
    python
}

fn tiny_env() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../sim/tests/gym/tiny_env.py")
}

fn trainer() -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_host-trainer"));
    cmd.env("ADVEX_PYTHON", python());
    cmd
}

/// `train --env gym:TinyPlane-v0 --role ROLE` into `out` with tiny networks.
fn train_args(out: &Path, role: &str, episodes: usize) -> Vec<String> {
    let mut args: Vec<String> =
        ["train", "--env", ENV, "--role", role, "--quiet", "--import"].iter().map(|s| s.to_string()).collect();
    args.push(tiny_env().display().to_string());
    args.extend(["--out".to_string(), out.display().to_string()]);
    for set in common::small_overrides(episodes, &["updates_per_episode=4"]) {
        args.extend(["--set".to_string(), set]);
    }
    args
}

fn check(out: Output, what: &str) -> Output {
    assert!(
        out.status.success(),
        "{what} failed:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn resume(out: &Path, episodes: usize) -> Output {
    let out = trainer()
        .args(["train", "--resume", "--quiet", "--out"])
        .arg(out)
        .args(["--episodes", &episodes.to_string()])
        .output()
        .expect("runs");
    check(out, "the resume")
}

fn best(dir: &Path) -> Vec<u8> {
    std::fs::read(dir.join("best.safetensors")).expect("a best model")
}

#[test]
fn a_gym_run_records_its_observation_size_and_resumes_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let (whole, split) = (tmp.path().join("whole"), tmp.path().join("split"));
    check(trainer().args(train_args(&whole, "task", 12)).output().expect("runs"), "the whole run");
    check(trainer().args(train_args(&split, "task", 5)).output().expect("runs"), "the first half");
    resume(&split, 12);

    let config = std::fs::read_to_string(whole.join("config.toml")).unwrap();
    assert!(config.contains("env = \"gym:TinyPlane-v0\""), "{config}");
    assert!(config.contains("obs_dim = 5"), "{config}");
    assert!(config.contains("tiny_env.py"), "the import is recorded: {config}");

    let rows = common::metrics(&whole);
    assert_eq!(rows.len(), 13, "a header and 12 episodes");
    assert!(rows[1..].iter().all(|r| r.split(',').nth(2) == Some("30")), "30-step episodes: {rows:?}");
    assert_eq!(common::metrics(&split), rows, "the resumed run's metrics equal the uninterrupted run's");
    assert_eq!(best(&split), best(&whole), "and so does its best model");

    let score = trainer().args(["score", "--episodes", "2", "--run"]).arg(&whole).output().expect("runs");
    let text = String::from_utf8_lossy(&check(score, "score").stdout).into_owned();
    assert!(text.contains("gym:TinyPlane-v0 task (2 episodes"), "{text}");
}

#[test]
fn the_adversary_learns_from_the_cost() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("adv");
    check(trainer().args(train_args(&dir, "adversary", 6)).output().expect("runs"), "the adversary's run");
    for row in &common::metrics(&dir)[1..] {
        let cols: Vec<&str> = row.split(',').collect();
        let (ret, violations): (f64, f64) = (cols[1].parse().unwrap(), cols[3].parse().unwrap());
        assert_eq!(ret, violations, "the adversary's return is the episode's cost (0/1 per step): {row}");
    }
}

/// `train-safety` against a gym task run and adversary run.
fn safety_args(task: &Path, adversary: &Path, out: &Path, episodes: usize) -> Vec<String> {
    let mut args: Vec<String> = ["train-safety", "--quiet", "--task"].iter().map(|s| s.to_string()).collect();
    args.push(task.display().to_string());
    args.push("--adversary".into());
    args.push(adversary.display().to_string());
    args.extend(["--out".to_string(), out.display().to_string()]);
    let sets = [
        format!("episodes={episodes}"),
        "hidden=16".into(),
        "batch_size=32".into(),
        "updates_per_episode=3".into(),
        "rollout_every=4".into(),
        "eval_every=3".into(),
        "eval_episodes=2".into(),
        "checkpoint_every=3".into(),
    ];
    for set in sets {
        args.extend(["--set".to_string(), set]);
    }
    args
}

#[test]
fn a_safety_policy_trains_against_gym_runs_from_snapshots_and_resumes_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let (task, adversary) = (tmp.path().join("task"), tmp.path().join("adv"));
    check(trainer().args(train_args(&task, "task", 6)).output().expect("runs"), "the task run");
    check(trainer().args(train_args(&adversary, "adversary", 6)).output().expect("runs"), "the adversary run");
    let (whole, split) = (tmp.path().join("safety"), tmp.path().join("safety-split"));
    let out = check(trainer().args(safety_args(&task, &adversary, &whole, 7)).output().expect("runs"), "train-safety");
    let report = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(report.contains("cost-free") && report.contains("cost per episode"), "{report}");
    check(trainer().args(safety_args(&task, &adversary, &split, 3)).output().expect("runs"), "the first part");
    let resumed =
        trainer().args(["train-safety", "--resume", "--quiet", "--episodes", "7", "--out"]).arg(&split).output();
    check(resumed.expect("runs"), "the safety resume");

    let config = std::fs::read_to_string(whole.join("config.toml")).unwrap();
    assert!(config.contains("env = \"gym:TinyPlane-v0\"") && config.contains("obs_dim = 5"), "{config}");
    let rows = common::metrics(&whole);
    assert_eq!(rows.len(), 8);
    for row in &rows[1..] {
        let cols: Vec<&str> = row.split(',').collect();
        // 30 demo steps, a snapshot at every 4th: 8 rollouts of up to 10 steps.
        assert_eq!(cols[1], "30", "{row}");
        let transitions: usize = cols[2].parse().unwrap();
        assert!((8..=80).contains(&transitions), "{row}");
    }
    assert_eq!(common::metrics(&split), rows, "the resumed safety run's metrics equal the uninterrupted run's");
    assert_eq!(best(&split), best(&whole));
    let best_json = std::fs::read_to_string(whole.join("best.json")).unwrap();
    assert!(best_json.contains("\"alone_cost\"") && best_json.contains("\"shielded_cost\""), "{best_json}");

    // The threshold sweep under AAA, then the export at the chosen threshold.
    let sweep = trainer()
        .args(["sensitivity", "--thresholds", "0.02,0.2", "--rates", "0,1", "--episodes", "1", "--safety"])
        .arg(&whole)
        .output()
        .expect("runs");
    let text = String::from_utf8_lossy(&check(sweep, "sensitivity").stdout).into_owned();
    assert!(text.contains("<- chosen") && text.contains("cost/ep"), "{text}");
    let sweep: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(whole.join("sensitivity/sensitivity.json")).unwrap()).unwrap();
    let chosen = sweep["chosen"].as_f64().unwrap();
    assert!(chosen == 0.02 || chosen == 0.2, "{sweep}");

    // Export: a compact fixed-point shield of the environment's size, its report and parity inputs.
    let model = tmp.path().join("tiny.bin");
    let export = trainer()
        .args(["export", "--distill-steps", "300", "--episodes", "1", "--safety"])
        .arg(&whole)
        .arg("--out")
        .arg(&model)
        .output()
        .expect("runs");
    let text = String::from_utf8_lossy(&check(export, "export").stdout).into_owned();
    assert!(
        text.contains("gym:TinyPlane-v0 Compact shield") && text.contains("fixed point vs its float networks"),
        "{text}"
    );
    let bytes = std::fs::read(&model).unwrap();
    let decoded = shared_model::Model::parse(&bytes).expect("a valid model");
    assert_eq!((decoded.spec().obs_dim, decoded.spec().act_dim), (5, 2));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(model.with_extension("fidelity.json")).unwrap()).unwrap();
    assert!(report["fixed_vs_float"]["decision_agreement"].as_f64().unwrap() >= 0.99, "{report}");
    let vectors = std::fs::read_to_string(model.with_extension("vectors.txt")).unwrap();
    assert!(vectors.lines().all(|l| l.split(' ').count() == 7), "5 observations and 2 actions per input");

    // Eval: the task policy alone and behind the model, per rate, on the same episodes.
    let eval_dir = tmp.path().join("eval");
    let eval = trainer()
        .args(["eval", "--attack", "random", "--rates", "0,1", "--episodes", "2", "--safety"])
        .arg(&whole)
        .arg("--model")
        .arg(&model)
        .arg("--out")
        .arg(&eval_dir)
        .output()
        .expect("runs");
    check(eval, "eval");
    let csv = std::fs::read_to_string(eval_dir.join("results.csv")).unwrap();
    let rows: Vec<Vec<&str>> = csv.lines().skip(1).map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 4, "{csv}");
    for row in &rows {
        let share: f64 = row[11].parse().unwrap();
        match row[0] {
            "task only" => assert_eq!(share, 0.0, "{csv}"),
            "fixed-point shield" => {}
            other => panic!("unexpected method {other}"),
        }
    }
}

#[test]
fn the_gym_pipeline_runs_every_stage_and_keeps_what_is_done() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("pipeline");
    let run = || {
        let output = trainer()
            .args(["pipeline", "--env", ENV, "--budget", "smoke", "--seeds", "1", "--import"])
            .arg(tiny_env())
            .arg("--out")
            .arg(&out)
            .output()
            .expect("runs");
        check(output, "the pipeline");
        std::fs::read_to_string(out.join("report.md")).expect("a report")
    };
    let first = run();
    for needle in
        ["# gym:TinyPlane-v0 (smoke budget)", "## Seed 123456", "| 0 | task only |", "fixed-point shield", "random:"]
    {
        assert!(first.contains(needle), "`{needle}` missing from:\n{first}");
    }
    let seed = out.join("seed-123456");
    for file in ["task/best.json", "adversary/best.json", "safety/best.json", "safety/sensitivity/sensitivity.json"] {
        assert!(seed.join(file).exists(), "{file}");
    }
    assert!(seed.join("TinyPlane-v0-compact.bin").exists() && seed.join("eval-aaa/results.csv").exists());
    // A second run keeps every stage: the same tables (the provenance line differs in its time).
    let model = std::fs::read(seed.join("TinyPlane-v0-compact.bin")).unwrap();
    let second = run();
    let tables = |r: &str| {
        r.lines().filter(|l| l.starts_with('|') || l.starts_with("T = ")).map(String::from).collect::<Vec<_>>()
    };
    assert_eq!(tables(&second), tables(&first));
    assert_eq!(std::fs::read(seed.join("TinyPlane-v0-compact.bin")).unwrap(), model);
}

/// The direct children of process `pid`.
fn children(pid: u32) -> Vec<u32> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/task/{pid}/children")).unwrap_or_default();
    text.split_whitespace().filter_map(|p| p.parse().ok()).collect()
}

#[test]
fn killing_the_child_stops_the_run_with_a_clear_error_and_resumable_checkpoints() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("killed");
    let mut run = trainer()
        .args(train_args(&dir, "task", 100_000))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("starts");
    let started = Instant::now();
    // Any complete checkpoint: tiny episodes are fast, so older ones may already be rotated away.
    let checkpointed = || {
        std::fs::read_dir(dir.join("checkpoints"))
            .map(|d| d.filter_map(|e| e.ok()).any(|e| e.path().join("progress.json").exists()))
            .unwrap_or(false)
    };
    while !checkpointed() {
        assert!(run.try_wait().unwrap().is_none(), "the run ended before its first checkpoint");
        assert!(started.elapsed() < Duration::from_secs(120), "no checkpoint within two minutes");
        std::thread::sleep(Duration::from_millis(50));
    }
    let child = children(run.id());
    assert_eq!(child.len(), 1, "one environment process: {child:?}");
    let killed = Command::new("kill").args(["-9", &child[0].to_string()]).status().expect("kill runs");
    assert!(killed.success());
    let out = run.wait_with_output().expect("the trainer ends");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "the run must fail: {stderr}");
    for needle in ["training stopped in episode", "environment TinyPlane-v0", "--resume", "without an answer"] {
        assert!(stderr.contains(needle), "`{needle}` missing from: {stderr}");
    }
    // The kill lands in a step or, between episodes, in a reset: the error names which.
    assert!(stderr.contains(", step ") || stderr.contains(", reset (seed "), "no step or reset named: {stderr}");

    // The newest complete checkpoint resumes exactly as an uninterrupted run.
    let newest = std::fs::read_dir(dir.join("checkpoints"))
        .unwrap()
        .filter_map(|e| e.ok())
        .filter_map(|e| std::fs::read_to_string(e.path().join("progress.json")).ok())
        .map(|text| serde_json::from_str::<serde_json::Value>(&text).unwrap()["episode"].as_u64().unwrap())
        .max()
        .expect("a complete checkpoint");
    assert!(stderr.contains(&format!("the checkpoint after episode {newest}")), "{stderr}");
    let resumed_to = newest as usize + 3;
    resume(&dir, resumed_to);
    let fresh = tmp.path().join("fresh");
    check(trainer().args(train_args(&fresh, "task", resumed_to)).output().expect("runs"), "the fresh run");
    assert_eq!(common::metrics(&dir), common::metrics(&fresh));
    assert_eq!(best(&dir), best(&fresh));
}
