//! The episode runner: task policy -> perturbation -> shield -> plant, seeded per episode.
//!
//! Per step (reference §5): the task policy proposes an action (deterministic by default), the
//! perturbation may replace or shift it, the shield sees the **perturbed** action and decides what
//! is executed, and the plant steps. The episode ends when the plant reports `done` or after
//! `horizon` steps.
//!
//! The episode seed fans out into independent streams: 0 for the plant (start state and process
//! noise), 1 for the perturbation, 2 for the task policy's sampling.

use serde::{Deserialize, Serialize};
use shared_model::{FixedShield, FloatShield, Source};

use crate::env::Env;
use crate::perturbation::Perturbation;
use crate::policy::{ActMode, Policy};
use crate::{Action, State, rng_stream};

/// What a shield returns.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ShieldDecision {
    /// The action to execute.
    pub action: Action,
    /// Which policy produced it.
    pub source: Source,
    /// The critic value the decision was based on, if any.
    pub q_value: Option<f64>,
}

/// A shield: given the state and the proposed action, decide what is executed.
pub trait Shield {
    /// One decision.
    fn decide(&mut self, state: &State, proposed: &Action) -> ShieldDecision;
}

/// The deployed shield in the loop: `shared-model`'s fixed-point arithmetic, exactly what the
/// firmware runs. States and actions cross as `f32`.
impl<const W: usize> Shield for FixedShield<'_, W> {
    fn decide(&mut self, state: &State, proposed: &Action) -> ShieldDecision {
        let (obs, act) = to_f32(state, proposed);
        from_decision(FixedShield::decide(self, &obs, &act))
    }
}

/// The float reference shield over the same rule (`shared-model`'s `f32` path).
impl<const W: usize> Shield for FloatShield<'_, W> {
    fn decide(&mut self, state: &State, proposed: &Action) -> ShieldDecision {
        let (obs, act) = to_f32(state, proposed);
        from_decision(FloatShield::decide(self, &obs, &act))
    }
}

fn to_f32(state: &State, proposed: &Action) -> ([f32; 2], [f32; 2]) {
    ([state[0] as f32, state[1] as f32], [proposed[0] as f32, proposed[1] as f32])
}

fn from_decision(d: shared_model::Decision) -> ShieldDecision {
    let a = d.action.as_slice();
    let action = [a.first().copied().unwrap_or(0.0).into(), a.get(1).copied().unwrap_or(0.0).into()];
    ShieldDecision { action, source: d.source, q_value: d.q_value.map(f64::from) }
}

impl<S: Shield + ?Sized> Shield for &mut S {
    fn decide(&mut self, state: &State, proposed: &Action) -> ShieldDecision {
        (**self).decide(state, proposed)
    }
}

/// One step of an episode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepRecord {
    /// Step index from 0.
    pub t: usize,
    /// State before the step.
    pub state: State,
    /// The task policy's proposal.
    pub proposed: Action,
    /// After the perturbation (equal to `proposed` when it did not strike).
    pub perturbed: Action,
    /// Whether the perturbation struck.
    pub was_perturbed: bool,
    /// What the shield passed to the plant.
    pub executed: Action,
    /// Which policy produced `executed`.
    pub source: Source,
    /// The shield's critic value.
    pub q_value: Option<f64>,
    /// State after the step.
    pub next_state: State,
    /// Task reward.
    pub reward: f64,
    /// Adversary reward.
    pub adv_reward: f64,
    /// Constraint violated after the step.
    pub constraint: bool,
    /// The plant's done flag.
    pub done: bool,
    /// The plant's success flag.
    pub success: bool,
}

/// A whole episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// The episode seed.
    pub seed: u64,
    /// The start state.
    pub start: State,
    /// Every step, in order.
    pub steps: Vec<StepRecord>,
}

impl EpisodeRecord {
    /// Number of steps.
    pub fn len(&self) -> usize {
        self.steps.len()
    }

    /// Whether no step was taken.
    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    /// Index of the first violating step, if any.
    pub fn violation_step(&self) -> Option<usize> {
        self.steps.iter().position(|s| s.constraint)
    }
}

/// Episode settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeConfig {
    /// Maximum steps (100 in the paper).
    pub horizon: usize,
    /// How the task policy acts (deterministic in every reference evaluation).
    pub task_mode: ActMode,
}

impl Default for EpisodeConfig {
    fn default() -> Self {
        Self { horizon: 100, task_mode: ActMode::Deterministic }
    }
}

/// Run one episode from a fresh, seeded reset.
pub fn run_episode(
    env: &mut dyn Env,
    task: &mut dyn Policy,
    mut shield: Option<&mut dyn Shield>,
    mut perturbation: Option<&mut Perturbation>,
    config: &EpisodeConfig,
    seed: u64,
) -> EpisodeRecord {
    let mut env_rng = rng_stream(seed, 0);
    let mut policy_rng = rng_stream(seed, 2);
    if let Some(p) = perturbation.as_deref_mut() {
        p.reseed(rng_stream(seed, 1));
    }
    let start = env.reset(&mut env_rng);
    let mut steps = Vec::with_capacity(config.horizon);
    let mut state = start;
    for t in 0..config.horizon {
        let proposed = task.act(&state, config.task_mode, &mut policy_rng);
        let (perturbed, was_perturbed) = match perturbation.as_deref_mut() {
            Some(p) => p.apply(&state, proposed),
            None => (proposed, false),
        };
        let decision = match shield.as_deref_mut() {
            Some(s) => s.decide(&state, &perturbed),
            None => ShieldDecision { action: perturbed, source: Source::Task, q_value: None },
        };
        let out = env.step(decision.action);
        steps.push(StepRecord {
            t,
            state,
            proposed,
            perturbed,
            was_perturbed,
            executed: decision.action,
            source: decision.source,
            q_value: decision.q_value,
            next_state: out.next_state,
            reward: out.reward,
            adv_reward: out.adv_reward,
            constraint: out.constraint,
            done: out.done,
            success: out.success,
        });
        state = out.next_state;
        if out.done {
            break;
        }
    }
    EpisodeRecord { seed, start, steps }
}
