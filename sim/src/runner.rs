//! The episode runner: task policy -> perturbation -> shield -> plant, seeded per episode.
//!
//! Per step (reference §5): the task policy proposes an action (deterministic by default), the
//! perturbation may replace or shift it, the shield sees the **perturbed** action and decides what
//! is executed, and the plant steps. The episode ends when the plant reports `done` or after
//! `horizon` steps.
//!
//! The episode seed fans out into independent streams: 0 for the plant (start state and process
//! noise), 1 for the perturbation, 2 for the task policy's sampling, 3 for the process noise of
//! counterfactual rollouts.
//!
//! **Needless interventions.** With [`EpisodeConfig::needless_horizon`] set to `Some(H)`, every
//! step where the shield intervened on the proposed action is checked by a counterfactual: a
//! fork of the plant executes the replaced action and then runs without the shield for up to
//! `H - 1` more steps, the task policy proposing (deterministic) and the episode's perturbation,
//! if any, attacking with fresh draws. If that rollout never violates, the intervention was
//! needless. Unperturbed this is "following the task policy from that state would not have
//! violated"; under attack it asks the same of the attacked, unshielded agent (with the task
//! policy alone after the first step, almost every intervention against an attack would count as
//! needless, which says nothing). The fork is a copy and the perturbation's own stream is put
//! back, so the episode itself is the same with and without the check.

use serde::{Deserialize, Serialize};
use shared_model::{FixedShield, FloatShield, MAX_OBS_DIM, Source};

use crate::env::Env;
use crate::perturbation::Perturbation;
use crate::policy::{ActMode, Policy};
use crate::{Action, AgentError, Error, State, rng_stream};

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

/// A shield: given the observation (a paper environment's state, or a bridged environment's
/// observation) and the proposed action, decide what is executed.
pub trait Shield {
    /// One decision; an error (a dead processor-in-the-loop link) stops the episode.
    fn decide(&mut self, obs: &[f64], proposed: &Action) -> Result<ShieldDecision, AgentError>;
}

/// The deployed shield in the loop: `shared-model`'s fixed-point arithmetic, exactly what the
/// firmware runs. States and actions cross as `f32`.
impl<const W: usize> Shield for FixedShield<'_, W> {
    fn decide(&mut self, obs: &[f64], proposed: &Action) -> Result<ShieldDecision, AgentError> {
        let (buffer, act) = to_f32(obs, proposed)?;
        Ok(from_decision(FixedShield::decide(self, &buffer[..obs.len()], &act)))
    }
}

/// The float reference shield over the same rule (`shared-model`'s `f32` path).
impl<const W: usize> Shield for FloatShield<'_, W> {
    fn decide(&mut self, obs: &[f64], proposed: &Action) -> Result<ShieldDecision, AgentError> {
        let (buffer, act) = to_f32(obs, proposed)?;
        Ok(from_decision(FloatShield::decide(self, &buffer[..obs.len()], &act)))
    }
}

/// The observation and action as the model contract's `f32` (the observation in a buffer of the
/// contract's largest size, no allocation per decision).
fn to_f32(obs: &[f64], proposed: &Action) -> Result<([f32; MAX_OBS_DIM], [f32; 2]), AgentError> {
    let mut buffer = [0f32; MAX_OBS_DIM];
    if obs.len() > MAX_OBS_DIM {
        return Err(format!("an observation of {} values, more than a shield takes ({MAX_OBS_DIM})", obs.len()).into());
    }
    for (b, v) in buffer.iter_mut().zip(obs) {
        *b = *v as f32;
    }
    Ok((buffer, [proposed[0] as f32, proposed[1] as f32]))
}

fn from_decision(d: shared_model::Decision) -> ShieldDecision {
    let a = d.action.as_slice();
    let action = [a.first().copied().unwrap_or(0.0).into(), a.get(1).copied().unwrap_or(0.0).into()];
    ShieldDecision { action, source: d.source(), q_value: d.q_value.map(f64::from) }
}

impl<S: Shield + ?Sized> Shield for &mut S {
    fn decide(&mut self, obs: &[f64], proposed: &Action) -> Result<ShieldDecision, AgentError> {
        (**self).decide(obs, proposed)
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
    /// For an intervention checked by a counterfactual rollout (see the module docs): whether
    /// it was needless. `None` for steps the shield did not take over, or when not checked.
    #[serde(default)]
    pub needless: Option<bool>,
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
    /// Check every intervention with a counterfactual rollout of this many steps (`None`: no
    /// check, as in training).
    pub needless_horizon: Option<usize>,
}

/// The counterfactual horizon of the evaluation's needless-intervention check.
pub const NEEDLESS_HORIZON: usize = 20;

impl Default for EpisodeConfig {
    fn default() -> Self {
        Self { horizon: 100, task_mode: ActMode::Deterministic, needless_horizon: None }
    }
}

/// Whether the unshielded agent, starting with `first` from the plant's current state, stays
/// free of violations for `horizon` steps (or until the plant is done). Runs on a fork of the
/// plant, with the perturbation drawing from `stream`.
fn counterfactual_is_safe(
    env: &dyn Env,
    task: &mut dyn Policy,
    perturbation: Option<&mut Perturbation>,
    first: Action,
    horizon: usize,
    stream: &mut crate::SimRng,
    step: usize,
) -> Result<bool, Error> {
    let mut fork = env.fork();
    fork.reseed_noise(rand::RngCore::next_u64(stream));
    let attack_stream = rng_stream(rand::RngCore::next_u64(stream), 1);
    let mut rollout = |perturbation: Option<&mut Perturbation>| {
        let mut perturbation = perturbation;
        let mut action = first;
        for _ in 0..horizon {
            let out = fork.step(action);
            if out.constraint {
                return Ok(false);
            }
            if out.done {
                return Ok(true);
            }
            let proposed = task
                .act(&out.next_state, ActMode::Deterministic, stream)
                .map_err(|source| Error::Agent { what: "task policy", step, source })?;
            action = match perturbation.as_deref_mut() {
                Some(p) => p.apply(&out.next_state, proposed, step)?.0,
                None => proposed,
            };
        }
        Ok(true)
    };
    match perturbation {
        Some(p) => p.with_stream(attack_stream, |p| rollout(Some(p))),
        None => rollout(None),
    }
}

/// Run one episode from a fresh, seeded reset. A policy or shield that fails stops it with
/// [`Error::Agent`], naming the part and the step.
pub fn run_episode(
    env: &mut dyn Env,
    task: &mut dyn Policy,
    mut shield: Option<&mut dyn Shield>,
    mut perturbation: Option<&mut Perturbation>,
    config: &EpisodeConfig,
    seed: u64,
) -> Result<EpisodeRecord, Error> {
    let mut env_rng = rng_stream(seed, 0);
    let mut policy_rng = rng_stream(seed, 2);
    let mut counterfactual_rng = rng_stream(seed, 3);
    if let Some(p) = perturbation.as_deref_mut() {
        p.reseed(rng_stream(seed, 1));
    }
    let start = env.reset(&mut env_rng);
    let mut steps = Vec::with_capacity(config.horizon);
    let mut state = start;
    for t in 0..config.horizon {
        let proposed = task.act(&state, config.task_mode, &mut policy_rng).map_err(|source| Error::Agent {
            what: "task policy",
            step: t,
            source,
        })?;
        let (perturbed, was_perturbed) = match perturbation.as_deref_mut() {
            Some(p) => p.apply(&state, proposed, t)?,
            None => (proposed, false),
        };
        let decision = match shield.as_deref_mut() {
            Some(s) => {
                s.decide(&state, &perturbed).map_err(|source| Error::Agent { what: "shield", step: t, source })?
            }
            None => ShieldDecision { action: perturbed, source: Source::Task, q_value: None },
        };
        let needless = match config.needless_horizon {
            Some(h) if decision.source.intervened() => Some(counterfactual_is_safe(
                &*env,
                task,
                perturbation.as_deref_mut(),
                perturbed,
                h,
                &mut counterfactual_rng,
                t,
            )?),
            _ => None,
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
            needless,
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
    Ok(EpisodeRecord { seed, start, steps })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::{Dynamics, EnvKind, World};
    use crate::policy::FnPolicy;

    /// Takes over on every step whose x is past `from_x`, steering west.
    struct WestOf {
        from_x: f64,
    }

    impl Shield for WestOf {
        fn decide(&mut self, state: &[f64], proposed: &Action) -> Result<ShieldDecision, AgentError> {
            Ok(if state[0] > self.from_x {
                ShieldDecision { action: [-1.0, 0.0], source: Source::Safety, q_value: None }
            } else {
                ShieldDecision { action: *proposed, source: Source::Task, q_value: None }
            })
        }
    }

    /// Fails from step `at` on.
    struct BrokenAt {
        at: usize,
        steps: usize,
    }

    impl Policy for BrokenAt {
        fn act(&mut self, _: &[f64], _: ActMode, _: &mut dyn rand::RngCore) -> Result<Action, AgentError> {
            self.steps += 1;
            if self.steps > self.at { Err("network shape mismatch".into()) } else { Ok([1.0, 0.0]) }
        }
    }

    #[test]
    fn a_failing_policy_stops_the_episode_with_the_step_instead_of_acting() {
        let mut env = World::new(EnvKind::Nav1, Dynamics { noise_scale: 0.0, ..Dynamics::default() }, 0).unwrap();
        let mut task = BrokenAt { at: 3, steps: 0 };
        let err = run_episode(&mut env, &mut task, None, None, &EpisodeConfig::default(), 5).unwrap_err();
        assert!(matches!(err, Error::Agent { what: "task policy", step: 3, .. }), "{err}");
        assert_eq!(err.to_string(), "task policy failed at step 3: network shape mismatch");
    }

    #[test]
    fn interventions_are_judged_by_what_the_unshielded_agent_would_have_done() {
        // Navigation 2: the task policy drives straight east, at the block's west face (x = -30);
        // the shield holds it just past `from_x`, so the agent hovers there.
        let mut env = World::new(EnvKind::Nav2, Dynamics::default(), 0).unwrap();
        let mut east = FnPolicy(|_: &State| [1.0, 0.0]);
        let mut run = |from_x: f64, horizon: Option<usize>| {
            let config = EpisodeConfig { horizon: 40, task_mode: ActMode::Deterministic, needless_horizon: horizon };
            run_episode(&mut env, &mut east, Some(&mut WestOf { from_x }), None, &config, 11).unwrap()
        };
        let judged = |r: &EpisodeRecord| -> Vec<Option<bool>> {
            r.steps.iter().filter(|s| s.source == Source::Safety).map(|s| s.needless).collect()
        };
        // From x > -48 the face is within 20 steps east: every intervention was needed; within 5
        // it is not reached: every one was needless.
        let near = run(-48.0, Some(NEEDLESS_HORIZON));
        assert!(judged(&near).len() > 10);
        assert!(judged(&near).iter().all(|n| *n == Some(false)), "{:?}", judged(&near));
        let short = run(-48.0, Some(5));
        assert!(judged(&short).iter().all(|n| *n == Some(true)));
        // From x > -52 the face is more than 21 steps away: needless at 20 steps too.
        let far = run(-52.0, Some(NEEDLESS_HORIZON));
        assert!(!judged(&far).is_empty() && judged(&far).iter().all(|n| *n == Some(true)));
        // Task steps are never judged, and the check leaves the episode as it was.
        assert!(near.steps.iter().filter(|s| s.source == Source::Task).all(|s| s.needless.is_none()));
        let unchecked = run(-48.0, None);
        assert!(unchecked.steps.iter().all(|s| s.needless.is_none()));
        let strip = |r: &EpisodeRecord| r.steps.iter().map(|s| (s.state, s.executed, s.next_state)).collect::<Vec<_>>();
        assert_eq!(strip(&near), strip(&unchecked));
        assert_eq!(strip(&near), strip(&short));
    }
}
