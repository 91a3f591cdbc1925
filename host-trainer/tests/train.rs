//! The training loop: determinism, exact resume, kill safety, and that it learns.

use std::fs;

use host_trainer::agents::train::{evaluate, load_best};
use host_trainer::agents::train_run;
use host_trainer::config::{Role, TrainConfig};
use host_trainer::run::dir::latest_checkpoint;
use sim::EnvKind;

mod common;
use common::{metrics, opts, small_overrides};

fn small(env: EnvKind, role: Role, episodes: usize) -> TrainConfig {
    TrainConfig::resolve(env, role, None, &small_overrides(episodes, &[])).unwrap()
}

#[test]
fn same_seed_same_run_other_seed_other_run() {
    let tmp = tempfile::tempdir().unwrap();
    let config = small(EnvKind::Nav2, Role::Adversary, 20);
    train_run(&config, &opts(&tmp.path().join("a"), false)).unwrap();
    train_run(&config, &opts(&tmp.path().join("b"), false)).unwrap();
    let mut other = config.clone();
    other.seed += 1;
    train_run(&other, &opts(&tmp.path().join("c"), false)).unwrap();
    let (a, b, c) = (metrics(&tmp.path().join("a")), metrics(&tmp.path().join("b")), metrics(&tmp.path().join("c")));
    assert_eq!(a.len(), 21);
    assert_eq!(a, b);
    assert_ne!(a, c);
    // The run directory has everything the conventions promise.
    let dir = tmp.path().join("a");
    for f in ["config.toml", "seed", "metrics.csv", "best.safetensors", "best.json"] {
        assert!(dir.join(f).exists(), "missing {f}");
    }
    assert_eq!(fs::read_to_string(dir.join("seed")).unwrap().trim(), config.seed.to_string());
    assert!(latest_checkpoint(&dir).unwrap().unwrap().ends_with("ep-0000020"));
}

#[test]
fn an_interrupted_run_resumes_to_the_same_result() {
    let tmp = tempfile::tempdir().unwrap();
    let full = small(EnvKind::Maze, Role::Task, 20);
    train_run(&full, &opts(&tmp.path().join("full"), false)).unwrap();

    // "Kill" after episode 12: the last checkpoint is at 10, metrics has rows past it, and a
    // half-written checkpoint and best model lie around.
    let cut = tmp.path().join("cut");
    let mut short = full.clone();
    short.episodes = 12;
    train_run(&short, &opts(&cut, false)).unwrap();
    fs::remove_dir_all(cut.join("checkpoints/ep-0000012")).unwrap();
    fs::create_dir_all(cut.join("checkpoints/.tmp-ep-0000015")).unwrap();
    fs::write(cut.join("checkpoints/.tmp-ep-0000015/state.safetensors"), b"partial").unwrap();
    fs::write(cut.join("best.safetensors.tmp"), b"partial").unwrap();
    assert!(latest_checkpoint(&cut).unwrap().unwrap().ends_with("ep-0000010"));

    train_run(&full, &opts(&cut, true)).unwrap();
    assert_eq!(metrics(&cut), metrics(&tmp.path().join("full")));
}

#[test]
fn refuses_to_overwrite_or_resume_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let config = small(EnvKind::Nav1, Role::Task, 3);
    let dir = tmp.path().join("run");
    train_run(&config, &opts(&dir, false)).unwrap();
    let e = train_run(&config, &opts(&dir, false)).unwrap_err().to_string();
    assert!(e.contains("already holds a run"), "{e}");
    let e = train_run(&config, &opts(&tmp.path().join("empty"), true)).unwrap_err().to_string();
    assert!(e.contains("no complete checkpoint"), "{e}");
}

#[test]
fn learns_to_reach_the_goal_in_navigation1() {
    let tmp = tempfile::tempdir().unwrap();
    // The reference's released Navigation 1 settings (width 128, lr 1e-4, batch 64, one update
    // per episode); evaluations every 50 episodes only choose the best model, they do not
    // change the training trajectory.
    let overrides: Vec<String> = ["episodes=3000", "eval_every=50"].iter().map(|s| s.to_string()).collect();
    let config = TrainConfig::resolve(EnvKind::Nav1, Role::Task, None, &overrides).unwrap();
    let dir = tmp.path().join("nav1");
    train_run(&config, &opts(&dir, false)).unwrap();
    let (config, agent) = load_best(&dir).unwrap();
    let report = evaluate(&agent, &config, 50).unwrap();
    assert!(report.success_rate >= 0.9, "goal reached in only {:.0}% of episodes", 100.0 * report.success_rate);
    assert!(report.violation_rate <= 0.1);
}
