//! The trained agents, each in its own run directory (configuration, seed, metrics, atomic
//! checkpoints, the best model, exact resume): the task policy and the adversary ([`train`]), the
//! safety policy ([`safety`]) and the paper's constrained baselines ([`baselines`]).

pub mod baselines;
pub mod safety;
pub mod train;
