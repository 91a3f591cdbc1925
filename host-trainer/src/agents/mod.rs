//! The trained agents, each in its own run directory (configuration, seed, metrics, atomic
//! checkpoints, the best model, exact resume): the task policy and the adversary ([`train`]), the
//! safety policy ([`safety`]) and the paper's constrained baselines ([`baselines`]). The task
//! policy and the adversary also train in a Gymnasium environment through the bridge ([`gym`]).

pub mod baselines;
pub mod gym;
pub mod safety;
pub mod train;

use crate::Result;
use crate::config::TrainConfig;

/// Train `config`'s agent into a run directory: plain SAC (the task policy or the adversary), or
/// a baseline plugged into the same loop ([`train::Extension`]).
pub fn train_run(config: &TrainConfig, options: &train::TrainOptions) -> Result<train::TrainSummary> {
    train::train_with(config, options, |rng| baselines::extension(config, rng))
}
