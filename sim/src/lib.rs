//! # sim: the software-in-the-loop world of AdvEx-RL
//!
//! The simulator in which shields are trained and judged. It reproduces the paper's reference
//! environments constant for constant (the reference's sections 1, 6, 7 and 8, cited as "spec";
//! `docs/deviations.md` lists where the project deviates) and wraps them in the machinery of an experiment:
//!
//! * [`env`](mod@env): the [`Env`] abstraction and [`World`], the concrete environments behind it;
//!   [`navigation`] (Navigation 1 and 2) and [`maze`] (the MuJoCo point-mass maze as an exact
//!   2-D model); [`Dynamics`] variants (noise scale, actuator gain, one-step delay) as data.
//! * [`perturbation`]: action-channel middleware with its own seeded RNG: `Random` (the
//!   reference's one scalar added to both components, or per dimension) and `Aaa` (replace the
//!   action by an adversary's).
//! * [`policy`]: the [`Policy`] trait (any task policy or adversary) and simple policies.
//! * [`runner`]: one seeded episode of task policy + optional [`Shield`] + perturbation + env,
//!   returning a full per-step record; optionally each intervention judged by a counterfactual
//!   rollout on a fork of the plant (needless when the unshielded agent would not have violated).
//! * [`metrics`]: Safety%, Success-Safety% and policy shares exactly as the reference computes
//!   them, with mean, standard error and a 95% confidence interval; beyond the reference, the
//!   needless-intervention share.
//! * [`deadlock`]: cycle counting over an episode record with `shared-model`'s detector.
//! * [`bridge`]: any Gymnasium environment (Safety-Gymnasium's among them) in a child Python
//!   process, over a checked binary framing on its stdin/stdout, with snapshots of its whole
//!   state; its episode loop and Safety Gym's metrics (cost per episode, cost-free episodes).
//!
//! ## Invariants
//!
//! * Every random draw comes from a seeded ChaCha stream; an episode is a pure function of its
//!   seed, its policies and its configuration.
//! * States and actions are `f64` (the reference environments are float64). All three paper
//!   environments are 2-D, so their states and actions are `[f64; 2]`: fast, `Copy`, no
//!   allocation per step. Bridged environments ([`bridge`]) have observations of any size, as
//!   `Vec<f64>`, and are driven through their own [`bridge::GymEnv`] and episode loop
//!   ([`bridge::run_gym_episode`]), not [`Env`]; [`Policy`] and [`Shield`] take observations as
//!   slices, so the same policies, perturbations and shields serve both loops (two-action
//!   environments only).
//!
//! ## Deliberate reproductions of reference oddities (defaults; see each module)
//!
//! * Navigation rewards are computed on the **pre-step** state; success and termination use
//!   that reward.
//! * "Air resistance" is defined by the reference but never applied, so the changed-dynamics
//!   multiplier only scales the noise.
//! * Maze distances are RMS over the two coordinates, and its step counter keeps running in a
//!   copied environment.
//!
//! ## What it does not do
//!
//! Learning, quantisation, or any shield arithmetic of its own: a deployed shield runs through
//! `shared-model` (see [`runner::Shield`]'s implementation for [`shared_model::FixedShield`]).

pub mod bridge;
pub mod deadlock;
pub mod env;
pub mod maze;
pub mod metrics;
pub mod navigation;
pub mod perturbation;
pub mod policy;
pub mod runner;

pub use env::{Dynamics, Env, EnvKind, EnvName, EnvSpec, ExploringRegion, StepOutcome, World};
pub use metrics::{EpisodeMetrics, Stat, Summary};
pub use perturbation::{Attack, Perturbation};
pub use policy::{ActMode, Policy};
pub use runner::{EpisodeRecord, Shield, ShieldDecision, StepRecord, run_episode};
pub use shared_model::Source;

/// A 2-D state (= observation in every paper environment).
pub type State = [f64; 2];
/// A 2-D action.
pub type Action = [f64; 2];

/// The simulator's error type.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A configuration value is out of its valid range.
    #[error("invalid {name}: {value} ({reason})")]
    InvalidParameter {
        /// Which parameter.
        name: &'static str,
        /// The offending value, as given.
        value: String,
        /// What is expected.
        reason: &'static str,
    },
    /// An environment name is not one of `nav1`, `nav2`, `maze` or `gym:ENV_ID`.
    #[error("unknown environment `{0}` (expected nav1, nav2, maze or gym:ENV_ID, e.g. gym:SafetyCarGoal1-v0)")]
    UnknownEnv(String),
    /// A policy or a shield in the loop failed (a learned network's shape error, a dead
    /// processor-in-the-loop link): the episode stops rather than act on a made-up action.
    #[error("{what} failed at step {step}: {source}")]
    Agent {
        /// Which part of the loop: `task policy`, `adversary`, `shield`.
        what: &'static str,
        /// The episode step.
        step: usize,
        /// The agent's own error.
        source: AgentError,
    },
    /// A bridged environment's child process failed: it could not start, died, hung, closed its
    /// pipe, or answered with a malformed frame, a wrong shape or a non-finite number.
    #[error("environment {env}, {at}: {reason}")]
    Bridge {
        /// The environment's id.
        env: String,
        /// Where: the start, a reset, a step.
        at: bridge::BridgeAt,
        /// What happened, with the child's last messages.
        reason: String,
    },
}

/// What a [`Policy`] or [`runner::Shield`] reports when it cannot act: its own error, boxed.
pub type AgentError = Box<dyn std::error::Error + Send + Sync>;

/// Seeded ChaCha generator used everywhere in the simulator.
pub type SimRng = rand_chacha::ChaCha8Rng;

/// Independent stream `stream` of seed `seed` (episode seeds fan out into env, perturbation and
/// policy streams this way, so adding draws to one never shifts another).
pub fn rng_stream(seed: u64, stream: u64) -> SimRng {
    use rand::SeedableRng;
    let mut rng = SimRng::seed_from_u64(seed);
    rng.set_stream(stream);
    rng
}
