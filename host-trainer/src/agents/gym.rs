//! A Gymnasium environment (Safety-Gymnasium's among them) as the trainers' plant, through
//! `sim`'s bridge: the child process, the episode seeds, the action scale, the deterministic
//! evaluation of [`crate::agents::train`], and the safety policy's demonstrations, rollouts and
//! evaluation of [`crate::agents::safety`].
//!
//! ## The safety policy's episode
//!
//! As in the paper environments (see [`crate::agents::safety`]), with two differences. The
//! rollouts start from a snapshot of the environment's whole state
//! ([`sim::bridge::GymEnv::snapshot`]) taken at every `rollout_every`-th demo state, and run one
//! after the other; the adversary's reward, the constraint signal, is the step's cost. A rollout
//! ends at its horizon or when the environment ends the episode, not at a cost (a cost does not
//! end a Safety Gym episode).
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

use std::path::PathBuf;

use rand::{Rng, RngCore};
use rand_distr::{Distribution, StandardNormal};
use sim::bridge::{BridgeOptions, GymEnv, GymEpisodeConfig, GymStep, GymSummary, default_python, gym_episode_metrics};
use sim::{ActMode, Attack, EnvName, Perturbation};

use crate::agents::safety::{
    EpisodeData, Frozen, SafetyActor, SafetyAgent, SafetyConfig, SafetyEval, episode_rng, stream,
};
use crate::agents::train::{EVAL_SEED_BASE, EvalReport, SacPolicy};
use crate::config::{Role, TrainConfig};
use crate::rl::replay::Experience;
use crate::rl::sac::Sac;
use crate::run::streams::rng;
use crate::shield::{MAX_WIDTH, float_networks_for, open_gym_spec, paper_rule};
use crate::{Error, Result};

/// Start `env`'s child, importing `imports` first.
pub fn spawn(env: &EnvName, imports: &[PathBuf]) -> Result<GymEnv> {
    let id =
        env.gym_id().ok_or_else(|| Error::Internal(format!("a Gymnasium child for the paper environment {env}")))?;
    let options = BridgeOptions { imports: imports.to_vec(), ..BridgeOptions::new(default_python()) };
    Ok(GymEnv::spawn(id, &options)?)
}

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
}

impl GymPlant {
    /// Start `config.env`'s child (its `gym_imports` first) and check that the trainer can drive
    /// it: two finite action bounds per component, and the observation size `config.obs_dim`
    /// when that is set (non-zero).
    pub fn spawn(config: &TrainConfig) -> Result<GymPlant> {
        let env = spawn(&config.env, &config.gym_imports)?;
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
        Ok(GymPlant { env })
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
        let scaled = self.env.spec().from_unit(&action);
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
    Ok(EvalReport::of_totals(ret, success, violation, episodes))
}

/// Steps 1 and 2 of a safety-policy training episode in a Gymnasium environment (see the module
/// docs): the demonstration, a snapshot at every `rollout_every`-th of its states, and one
/// sampled safety rollout from each.
pub fn collect_safety_episode(
    config: &SafetyConfig,
    agent: &SafetyAgent,
    frozen: &Frozen,
    env: &mut GymEnv,
    episode: usize,
) -> Result<EpisodeData> {
    let mut demo_rng = episode_rng(config.seed, episode, stream::DEMO);
    let mut rollout_rng = episode_rng(config.seed, episode, stream::ROLLOUT);
    let mut obs = env.reset(episode_seed(config.seed, episode as u64))?;
    let mut starts = Vec::new();
    let mut demo_steps = 0;
    for t in 0..config.horizon {
        if t % config.rollout_every == 0 {
            starts.push(env.snapshot()?);
        }
        let action = if demo_rng.random::<f64>() < config.demo_task_prob {
            frozen.task.act_obs(&obs, None)?
        } else if demo_rng.random::<f64>() < config.demo_adversary_prob {
            frozen.adversary.act_obs(&obs, None)?
        } else {
            [demo_rng.random_range(-1.0..=1.0), demo_rng.random_range(-1.0..=1.0)]
        };
        let step = env.step(&env.spec().from_unit(&action))?;
        demo_steps += 1;
        obs = step.obs;
        if step.terminated || step.truncated {
            break;
        }
    }
    let as_f32 = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    let mut transitions = Vec::with_capacity(starts.len() * config.rollout_horizon);
    let mut violating = 0;
    for start in &starts {
        let mut obs = env.restore(start)?;
        let mut cost = false;
        for _ in 0..config.rollout_horizon {
            let eps = [StandardNormal.sample(&mut rollout_rng), StandardNormal.sample(&mut rollout_rng)];
            let action = agent.act(&obs, Some(eps))?;
            let step = env.step(&env.spec().from_unit(&action))?;
            transitions.push(Experience {
                state: as_f32(&obs),
                action: [action[0] as f32, action[1] as f32],
                reward: step.cost as f32,
                next_state: as_f32(&step.obs),
                mask: if step.terminated { 0.0 } else { 1.0 },
            });
            cost |= step.cost > 0.0;
            obs = step.obs;
            if step.terminated || step.truncated {
                break;
            }
        }
        violating += usize::from(cost);
    }
    env.forget_snapshots()?;
    Ok(EpisodeData { demo_steps, transitions, violating_rollouts: violating })
}

/// The safety policy's evaluation in a Gymnasium environment: alone and behind the float shield
/// under the monitoring AAA attack, on the evaluation seeds; Safety% counts cost-free episodes.
pub fn evaluate_safety(
    config: &SafetyConfig,
    agent: &SafetyAgent,
    frozen: &Frozen,
    env: &mut GymEnv,
) -> Result<SafetyEval> {
    let episode_config = GymEpisodeConfig { horizon: config.horizon, task_mode: ActMode::Deterministic };
    let spec = open_gym_spec(config.obs_dim, config.monitor_threshold as f32)?;
    let nets =
        float_networks_for(shared_model::EnvId::Custom, spec, &frozen.adversary.critic, &agent.policy, paper_rule())?;
    let views = nets.views();
    let mut shield =
        views.shield::<MAX_WIDTH>().map_err(|source| Error::Model { context: "the float shield".into(), source })?;
    let attack = Attack::Aaa { adversary: Box::new(SacPolicy(frozen.adversary.clone())), mode: ActMode::Sampled };
    let mut perturbation = Perturbation::new(attack, config.monitor_rate, [-1.0; 2], [1.0; 2])?;
    let (mut alone, mut shielded) = (Vec::new(), Vec::new());
    for k in 0..config.eval_episodes {
        let seed = config.seed ^ (crate::agents::safety::EVAL_SEED_BASE + k as u64);
        let reset = episode_seed(seed, 0);
        let record =
            sim::bridge::run_gym_episode(env, &mut SafetyActor(agent), None, None, &episode_config, reset, seed)?;
        alone.push(gym_episode_metrics(&record));
        let mut task = SacPolicy(frozen.task.as_ref());
        let record = sim::bridge::run_gym_episode(
            env,
            &mut task,
            Some(&mut shield),
            Some(&mut perturbation),
            &episode_config,
            reset,
            seed,
        )?;
        shielded.push(gym_episode_metrics(&record));
    }
    let (alone, shielded) = (GymSummary::of(&alone), GymSummary::of(&shielded));
    Ok(SafetyEval {
        alone_safety_pct: alone.cost_free_pct.mean,
        shielded_safety_pct: shielded.cost_free_pct.mean,
        shielded_success_safety_pct: 0.0,
        shield_share_pct: shielded.safety_share_pct.mean,
        episodes: config.eval_episodes,
        alone_cost: Some(alone.cost.mean),
        shielded_cost: Some(shielded.cost.mean),
    })
}
