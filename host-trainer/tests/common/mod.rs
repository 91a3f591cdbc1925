//! Helpers shared by the integration tests: tiny-network settings and run-directory readers.
// Each test crate uses the part it needs.
#![allow(dead_code)]

use std::path::Path;

use host_trainer::agents::train::TrainOptions;

/// Tiny networks and short schedules: the plumbing is under test, not the learning.
pub const TINY: [&str; 7] = [
    "hidden=16",
    "hidden_layers=2",
    "batch_size=32",
    "updates_per_episode=2",
    "train_start=2",
    "eval_every=5",
    "eval_episodes=2",
];

/// [`TINY`] plus checkpoints every 5 episodes, a fast learning rate, `extra`, and `episodes`.
pub fn small_overrides(episodes: usize, extra: &[&str]) -> Vec<String> {
    TINY.iter()
        .chain(&["checkpoint_every=5", "lr=0.001"])
        .chain(extra)
        .map(|s| s.to_string())
        .chain([format!("episodes={episodes}")])
        .collect()
}

/// `metrics.csv` without the wall-time column.
pub fn metrics(dir: &Path) -> Vec<String> {
    std::fs::read_to_string(dir.join("metrics.csv"))
        .unwrap()
        .lines()
        .map(|l| l.rsplit_once(',').unwrap().0.to_string())
        .collect()
}

/// Quiet training options for `dir`.
pub fn opts(dir: &Path, resume: bool) -> TrainOptions {
    TrainOptions { out: dir.to_path_buf(), resume, progress: false }
}
