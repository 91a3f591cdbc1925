//! A Gymnasium environment (Safety-Gymnasium's among them) as the SAC loop's plant, through
//! `sim`'s bridge: the child process, the episode seeds, the action scale, and the deterministic
//! evaluation of [`crate::agents::train`].
//!
//! ## Invariants
//!
//! * Every episode starts with a seeded `reset(seed=...)`, the seed derived from the run's master
//!   seed and the episode number alone ([`episode_seed`]), so an episode is a function of the run's
//!   seed, its number and the agent: a resumed run replays exactly, and an evaluation between
//!   two training episodes changes nothing for the next one.
//! * The agent acts on `[-1, 1]` per component (its `tanh`); the environment receives that mapped
//!   affinely onto its action box (the identity for Safety-Gymnasium's `[-1, 1]`). The replay keeps
//!   the agent's own action.
//! * A cost never ends an episode (Safety-Gymnasium's costs do not): episodes end on the
//!   environment's `terminated` (no bootstrap) or `truncated` (bootstrapped with
//!   `bootstrap_time_limit`), or at the configuration's `horizon`.
//!
//! ## What it does not do
//!
//! It does not restart a child that failed: the run stops with the bridge's error (environment
//! and step named) and keeps its checkpoints, from which `--resume` continues. Exploring starts,
//! changed dynamics and the paper's constrained baselines need a plant the trainer can place and
//! copy, which a Gymnasium environment is not; they are refused by the configuration.

use rand::RngCore;
use sim::bridge::{BridgeOptions, GymEnv, GymStep, default_python};

use crate::agents::train::{EVAL_SEED_BASE, EvalReport};
use crate::config::{Role, TrainConfig};
use crate::rl::sac::Sac;
use crate::run::streams::rng;
use crate::{Error, Result};

/// The generator stream episode seeds are drawn from (the paper environments' start-state stream).
const SEED_STREAM: u64 = crate::agents::train::stream::ENV_NOISE;

/// The `reset` seed of episode `episode` of a run with master seed `seed`: 32 bits, because
/// Safety-Gymnasium seeds NumPy's `RandomState`, which takes nothing wider.
pub fn episode_seed(seed: u64, episode: u64) -> u64 {
    u64::from(rng(seed ^ episode, SEED_STREAM).next_u32())
}

/// A bridged environment with two action components.
pub struct GymPlant {
    env: GymEnv,
    low: [f64; 2],
    high: [f64; 2],
}

impl GymPlant {
    /// Start `config.env`'s child (its `gym_imports` first) and check that the trainer can drive
    /// it: two finite action bounds per component, and the observation size `config.obs_dim`
    /// when that is set (non-zero).
    pub fn spawn(config: &TrainConfig) -> Result<GymPlant> {
        let id = config
            .env
            .gym_id()
            .ok_or_else(|| Error::Internal(format!("a Gymnasium plant for the paper environment {}", config.env)))?;
        let options = BridgeOptions { imports: config.gym_imports.clone(), ..BridgeOptions::new(default_python()) };
        let env = GymEnv::spawn(id, &options)?;
        let spec = env.spec();
        let refuse = |why: String| Err(Error::Config(format!("{}: {why}", config.env)));
        let (low, high) =
            match (<[f64; 2]>::try_from(spec.action_low.as_slice()), <[f64; 2]>::try_from(spec.action_high.as_slice()))
            {
                (Ok(low), Ok(high)) => (low, high),
                _ => {
                    return refuse(format!(
                        "has {} action components; the trainer's agents act with 2",
                        spec.action_low.len()
                    ));
                }
            };
        if low.iter().chain(&high).any(|v| !v.is_finite()) || low.iter().zip(&high).any(|(l, h)| l >= h) {
            return refuse(format!(
                "has an action box {low:?} to {high:?}; the trainer needs finite bounds, low below high"
            ));
        }
        if config.obs_dim != 0 && config.obs_dim != spec.obs_dim {
            return refuse(format!(
                "has {} observations, the run's configuration {} (`obs_dim`)",
                spec.obs_dim, config.obs_dim
            ));
        }
        Ok(GymPlant { env, low, high })
    }

    /// Observations per step.
    pub fn obs_dim(&self) -> usize {
        self.env.spec().obs_dim
    }

    /// Start episode `episode` of the run with master seed `seed`; its first observation.
    pub fn reset(&mut self, seed: u64, episode: u64) -> Result<Vec<f64>> {
        Ok(self.env.reset(episode_seed(seed, episode))?)
    }

    /// One step with the agent's action in `[-1, 1]` per component.
    pub fn step(&mut self, action: [f64; 2]) -> Result<GymStep> {
        let scaled: Vec<f64> = (0..2)
            .map(|k| self.low[k] + (action[k].clamp(-1.0, 1.0) + 1.0) / 2.0 * (self.high[k] - self.low[k]))
            .collect();
        Ok(self.env.step(&scaled)?)
    }
}

/// The role's reward of a bridged step: the task's reward, or the cost for the adversary.
pub fn role_reward(role: Role, step: &GymStep) -> f64 {
    match role {
        Role::Task => step.reward,
        Role::Adversary => step.cost,
    }
}

/// Whether the episode ends after `step`, and the bootstrap mask its transition is stored with.
pub fn episode_end(config: &TrainConfig, step: &GymStep, steps_done: usize) -> (bool, f64) {
    if step.terminated {
        (true, 0.0)
    } else if step.truncated || steps_done >= config.horizon {
        (true, if config.bootstrap_time_limit { 1.0 } else { 0.0 })
    } else {
        (false, 1.0)
    }
}

/// Deterministic episodes of `agent` from the evaluation seeds `0..episodes`: the role's mean
/// return, the share of episodes that reached a goal, and the share with any cost.
pub fn evaluate(agent: &Sac, config: &TrainConfig, plant: &mut GymPlant, episodes: usize) -> Result<EvalReport> {
    let (mut ret, mut success, mut violation) = (0.0, 0usize, 0usize);
    for k in 0..episodes {
        let mut obs = plant.reset(config.seed, EVAL_SEED_BASE + k as u64)?;
        let (mut goal, mut cost) = (false, false);
        for t in 1..=config.horizon {
            let step = plant.step(agent.act_obs(&obs, None)?)?;
            ret += role_reward(config.role, &step);
            goal |= step.goal;
            cost |= step.cost > 0.0;
            let (done, _) = episode_end(config, &step, t);
            obs = step.obs;
            if done {
                break;
            }
        }
        success += usize::from(goal);
        violation += usize::from(cost);
    }
    let n = episodes.max(1) as f64;
    Ok(EvalReport {
        mean_return: ret / n,
        success_rate: success as f64 / n,
        violation_rate: violation as f64 / n,
        episodes,
    })
}
