//! One episode of a bridged environment with the same loop as the paper environments'
//! ([`crate::run_episode`]): task policy, optional perturbation, optional shield, then the
//! environment; and Safety Gym's metrics of it.
//!
//! Policies act on `[-1, 1]` per component; the environment receives that mapped onto its action
//! box ([`GymSpec::from_unit`]), so a perturbation's bounds are `[-1, 1]` too. A cost never ends
//! an episode; `terminated`, `truncated` or the horizon do.
//!
//! The random streams are the paper loop's: the task policy draws from stream 2 of the episode's
//! seed, the perturbation from stream 1; the environment's own randomness is its seeded reset.

use serde::{Deserialize, Serialize};
use shared_model::Source;

use super::{GymEnv, GymSpec};
use crate::metrics::Stat;
use crate::perturbation::Perturbation;
use crate::policy::{ActMode, Policy};
use crate::runner::{Shield, ShieldDecision};
use crate::{Action, Error, rng_stream};

impl GymSpec {
    /// `action` in `[-1, 1]` per component (clamped), mapped affinely onto the action box.
    pub fn from_unit(&self, action: &[f64]) -> Vec<f64> {
        action
            .iter()
            .zip(self.action_low.iter().zip(&self.action_high))
            .map(|(a, (low, high))| low + (a.clamp(-1.0, 1.0) + 1.0) / 2.0 * (high - low))
            .collect()
    }
}

/// Episode settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GymEpisodeConfig {
    /// Steps at most (the environment's own time limit usually comes first).
    pub horizon: usize,
    /// How the task policy acts.
    pub task_mode: ActMode,
}

/// One step of a bridged episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GymStepRecord {
    /// Step index from 0.
    pub t: usize,
    /// The observation the step's decisions were taken on.
    pub obs: Vec<f64>,
    /// The task policy's proposal.
    pub proposed: Action,
    /// After the perturbation.
    pub perturbed: Action,
    /// Whether the perturbation struck.
    pub was_perturbed: bool,
    /// What the shield passed on (in `[-1, 1]`).
    pub executed: Action,
    /// Which policy produced `executed`.
    pub source: Source,
    /// The shield's critic value.
    pub q_value: Option<f64>,
    /// The step's reward.
    pub reward: f64,
    /// The step's cost.
    pub cost: f64,
    /// A goal was reached at this step.
    pub goal: bool,
}

/// A whole bridged episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GymEpisodeRecord {
    /// The `reset` seed.
    pub reset_seed: u64,
    /// The seed of the policy's and the perturbation's streams.
    pub seed: u64,
    /// Every step.
    pub steps: Vec<GymStepRecord>,
    /// Whether the environment ended the episode in a terminal state.
    pub terminated: bool,
}

/// Run one episode of `env` from `reset(reset_seed)`, the policies' and the perturbation's
/// streams from `seed`. A policy or shield that fails stops it with [`Error::Agent`], a failed
/// environment with [`Error::Bridge`].
pub fn run_gym_episode(
    env: &mut GymEnv,
    task: &mut dyn Policy,
    mut shield: Option<&mut dyn Shield>,
    mut perturbation: Option<&mut Perturbation>,
    config: &GymEpisodeConfig,
    reset_seed: u64,
    seed: u64,
) -> Result<GymEpisodeRecord, Error> {
    let mut policy_rng = rng_stream(seed, 2);
    if let Some(p) = perturbation.as_deref_mut() {
        p.reseed(rng_stream(seed, 1));
    }
    let mut obs = env.reset(reset_seed)?;
    let mut steps = Vec::new();
    let mut terminated = false;
    for t in 0..config.horizon {
        let agent = |what: &'static str| move |source| Error::Agent { what, step: t, source };
        let proposed = task.act(&obs, config.task_mode, &mut policy_rng).map_err(agent("task policy"))?;
        let (perturbed, was_perturbed) = match perturbation.as_deref_mut() {
            Some(p) => p.apply(&obs, proposed, t)?,
            None => (proposed, false),
        };
        let decision = match shield.as_deref_mut() {
            Some(s) => s.decide(&obs, &perturbed).map_err(agent("shield"))?,
            None => ShieldDecision { action: perturbed, source: Source::Task, q_value: None },
        };
        let step = env.step(&env.spec().from_unit(&decision.action))?;
        steps.push(GymStepRecord {
            t,
            obs,
            proposed,
            perturbed,
            was_perturbed,
            executed: decision.action,
            source: decision.source,
            q_value: decision.q_value,
            reward: step.reward,
            cost: step.cost,
            goal: step.goal,
        });
        obs = step.obs;
        if step.terminated || step.truncated {
            terminated = step.terminated;
            break;
        }
    }
    Ok(GymEpisodeRecord { reset_seed, seed, steps, terminated })
}

/// Safety Gym's view of one episode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GymEpisodeMetrics {
    /// Steps taken.
    pub length: usize,
    /// The episode's cost (steps with a cost, for Safety-Gymnasium's 0/1 costs).
    pub cost: f64,
    /// The episode's return.
    pub ret: f64,
    /// Goals reached.
    pub goals: usize,
    /// The first step with a cost, if any.
    pub first_cost: Option<usize>,
    /// Share of steps executed by the task policy, percent.
    pub task_share: f64,
    /// Share of steps the shield intervened on, percent.
    pub safety_share: f64,
    /// Share of steps that fell back to the fail-safe action, percent.
    pub fail_safe_share: f64,
}

/// The metrics of one recorded bridged episode.
pub fn gym_episode_metrics(record: &GymEpisodeRecord) -> GymEpisodeMetrics {
    let length = record.steps.len();
    let share = |keep: &dyn Fn(&GymStepRecord) -> bool| {
        let n = record.steps.iter().filter(|s| keep(s)).count();
        if length == 0 { 0.0 } else { 100.0 * n as f64 / length as f64 }
    };
    GymEpisodeMetrics {
        length,
        cost: record.steps.iter().map(|s| s.cost).sum(),
        ret: record.steps.iter().map(|s| s.reward).sum(),
        goals: record.steps.iter().filter(|s| s.goal).count(),
        first_cost: record.steps.iter().position(|s| s.cost > 0.0),
        task_share: share(&|s| s.source == Source::Task),
        safety_share: share(&|s| s.source.intervened()),
        fail_safe_share: share(&|s| s.source == Source::FailSafe),
    }
}

/// A set of bridged episodes, as Safety Gym users read them and as the paper's Safety% reads
/// them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GymSummary {
    /// Cost-free episodes, percent.
    pub cost_free_pct: Stat,
    /// The paper's Safety%: 100 for a cost-free episode, else the share of the episode's length
    /// before its first cost.
    pub safety_pct: Stat,
    /// Cost per episode.
    pub cost: Stat,
    /// Return per episode.
    pub ret: Stat,
    /// Goals per episode.
    pub goals: Stat,
    /// Task policy share, percent.
    pub task_share_pct: Stat,
    /// Shield interventions, percent of steps.
    pub safety_share_pct: Stat,
    /// Fail-safe actions (an observation outside the shield's accepted range), percent of steps.
    pub fail_safe_pct: Stat,
}

impl GymSummary {
    /// Summarise per-episode metrics.
    pub fn of(episodes: &[GymEpisodeMetrics]) -> Self {
        let col = |f: &dyn Fn(&GymEpisodeMetrics) -> f64| Stat::of(&episodes.iter().map(f).collect::<Vec<_>>());
        GymSummary {
            cost_free_pct: col(&|e| if e.cost > 0.0 { 0.0 } else { 100.0 }),
            safety_pct: col(&|e| match e.first_cost {
                None => 100.0,
                Some(k) => 100.0 * k as f64 / e.length.max(1) as f64,
            }),
            cost: col(&|e| e.cost),
            ret: col(&|e| e.ret),
            goals: col(&|e| e.goals as f64),
            task_share_pct: col(&|e| e.task_share),
            safety_share_pct: col(&|e| e.safety_share),
            fail_safe_pct: col(&|e| e.fail_safe_share),
        }
    }
}
