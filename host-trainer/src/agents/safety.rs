//! The safety policy (paper Eq. 10 and 11 as the reference implements them, spec §4), trained
//! with the rollout mechanism against a frozen task policy and a frozen adversary.
//!
//! ## One training episode
//!
//! 1. **Demonstration.** From a reset, a demo trajectory of up to `horizon` steps: each action is
//!    the task policy's deterministic action with probability `demo_task_prob` (the reference's
//!    beta = 0.7), else the adversary's deterministic action or a uniform random one with equal
//!    odds (the reference's eta = 0.5): 70% / 15% / 15%.
//! 2. **Rollouts.** From every demo state a copy of the plant (same step counter, so maze copies
//!    end earlier, as in the reference) runs the safety policy with **sampled** actions until done
//!    or `rollout_horizon` steps; every transition `(s, a, c = adv_reward, s', mask)` goes into
//!    a 10,000-transition FIFO buffer. The rollouts of one episode are independent, so they run in
//!    lockstep with one batched policy evaluation per step (the reference runs them one after the
//!    other; the buffer receives them in the same order). Each copy's process noise is reseeded
//!    from `(seed, episode, t)`.
//! 3. **Updates.** After episode `n >= train_start`, if the buffer holds more than two batches,
//!    `updates_per_episode` updates on minibatches of `batch_size`.
//!
//! ## One update
//!
//! * Eq. 11 as coded: `a' ~ pi_safe(s')` (no gradient), `target_j = c + Q_adv,j(s', a')`, each
//!   safety-critic head paired with one adversary head; loss `sum_j MSE(Q_est,j(s, a), target_j)`.
//!   **No discount and no done mask** by default (the reference); `target_gamma` and
//!   `target_mask` give the equation's discounted, masked form.
//! * Eq. 10 as coded (`objective = "reference"`): `a~ ~ pi_safe(s)` reparameterised, loss
//!   `mean(-log pi_safe(a~|s) + max_j Q_est,j(s, a~))`. The reference adds `-log pi_adv(a^|s)` at
//!   the adversary's *own* sample, a constant in the policy's parameters, so it is left out (it
//!   changes the reported loss, not the gradient). `objective = "divergence"` is the
//!   equation-faithful reading (spec open point 5): `+log pi_adv(a~|s)` evaluated at the safety
//!   action, with gradient, so the safety policy is pushed away from where the adversary puts
//!   its mass.
//!
//! ## Evaluation and the best model
//!
//! Every `eval_every` episodes: the reference's score (the safety policy alone, deterministic,
//! Safety% from the start distribution) and, beyond the reference, the task policy behind the
//! float shield (adversary critic + this safety policy, `monitor_threshold`) under an AAA attack
//! at `monitor_rate`. The reference keeps the best "alone" score; on Navigation a policy that
//! stands still wins that, so there by default (`select_by = "shielded"`) the best model is the
//! one with the best shielded Safety% under attack (ties broken by Success-Safety%). The maze
//! keeps the reference's "alone" (see [`SafetyConfig::defaults`]).
//!
//! ## Action scale
//!
//! With `proposal_scale_actions` (the default) the safety policy acts on `[-1, 1]` like the task
//! policy and the adversary, and the plant clips to its actuator bounds; this matters only in
//! the maze (`+-0.1`), where a policy confined to `+-0.1` was judged by `Q_adv` where it has hardly
//! seen data (the adversary's raw actions are near `+-1`): alone it never passed 90% safe, with
//! the proposal scale it reaches 100% (measured, seed 123456, 600 episodes).

use std::collections::HashMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_core::{Device, Tensor};
use rand::{Rng, RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use sim::policy::{ActMode, Policy};
use sim::runner::EpisodeConfig;
use sim::{Attack, Env, EnvKind, EnvName, Perturbation, World};

use crate::agents::train::{SacPolicy, load_agent};
use crate::config::resolve_layers;
use crate::rl::adam::{Adam, AdamConfig};
use crate::rl::nets::{NamedVars, SafetyPolicy, TwinCritic, load_named, to_named_tensors};
use crate::rl::replay::{Batch, Experience, Replay, Transition};
use crate::rl::sac::Sac;
use crate::run::episodes::{Episodes, RunOptions, Schedule};
use crate::run::streams::noise;
use crate::shield::{MAX_WIDTH, float_networks, reference_threshold};
use crate::{Error, Result};

/// The safety policy's objective (spec open point 5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Objective {
    /// The reference code: lower `max Q_est` at the safety action and raise `log pi_safe`.
    Reference,
    /// The paper's divergence reading: also lower `log pi_adv` at the safety action.
    Divergence,
}

/// Which evaluation picks the best model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Selection {
    /// Safety% of the shielded task policy under the monitoring attack.
    Shielded,
    /// The reference: Safety% of the safety policy alone.
    Alone,
}

/// Every setting of a safety-policy training run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SafetyConfig {
    /// Environment: `nav1`, `nav2`, `maze`, or `gym:ENV_ID`.
    pub env: EnvName,
    /// Observations the networks take: 2 in the paper's environments (not written there); in a
    /// Gymnasium environment the task run's (filled in from it).
    #[serde(default = "paper_obs_dim", skip_serializing_if = "is_paper_obs_dim")]
    pub obs_dim: usize,
    /// Task policy run directory (its best model is the frozen task policy).
    pub task_run: String,
    /// Adversary run directory.
    pub adversary_run: String,
    /// Which adversary agent: `best`, `latest` or `ep-N` (its critic is the shield). Default
    /// `latest`: the most trained critic. The adversary's "best" is picked by how surely its
    /// actor violates, which saturates early (Navigation 1: episode 60), when the critic has
    /// hardly learned (measured: a shield from it leaves the safety policy 8% safe).
    pub adversary_checkpoint: String,
    /// Master seed.
    pub seed: u64,
    /// Training episodes.
    pub episodes: usize,
    /// Demo steps per episode.
    pub horizon: usize,
    /// Steps per safety rollout.
    pub rollout_horizon: usize,
    /// A rollout starts from every this many demo states (1, the reference: from every one;
    /// not written then). A Gymnasium environment's 1000-step demonstrations would otherwise
    /// cost `1000 * rollout_horizon` environment steps per episode.
    #[serde(default = "every_demo_state", skip_serializing_if = "is_every_demo_state")]
    pub rollout_every: usize,
    /// Hidden width of the safety policy and the safety critic.
    pub hidden: usize,
    /// Hidden layers of the safety policy (2 in the reference).
    pub policy_layers: usize,
    /// Hidden layers of each safety-critic head (3 in the reference).
    pub critic_layers: usize,
    /// Adam learning rate (policy and critic).
    pub lr: f64,
    /// Minibatch size.
    pub batch_size: usize,
    /// Updates after each episode.
    pub updates_per_episode: usize,
    /// Constraint buffer capacity (FIFO).
    pub buffer_capacity: usize,
    /// First episode after which updates run.
    pub train_start: usize,
    /// Probability that a demo action is the task policy's (the reference's beta).
    pub demo_task_prob: f64,
    /// Of the other demo actions, the probability that it is the adversary's rather than
    /// uniform random (the reference's `u > eta`, eta = 0.5).
    pub demo_adversary_prob: f64,
    /// Initial standard deviation of the safety policy.
    pub init_std: f64,
    /// Policy objective.
    pub objective: Objective,
    /// Discount of the safety-critic target (1 = the reference's undiscounted target).
    pub target_gamma: f64,
    /// Apply the done mask in the safety-critic target (the reference does not).
    pub target_mask: bool,
    /// Evaluate every this many episodes.
    pub eval_every: usize,
    /// Episodes per evaluation (alone and shielded each).
    pub eval_episodes: usize,
    /// Shield threshold of the monitoring runs.
    pub monitor_threshold: f64,
    /// AAA attack rate of the monitoring runs.
    pub monitor_rate: f64,
    /// Which evaluation picks the best model.
    pub select_by: Selection,
    /// Write a checkpoint every this many episodes (and after the last).
    pub checkpoint_every: usize,
    /// Checkpoints kept.
    pub keep_checkpoints: usize,
    /// Feed the safety policy normalised observations (`shield::policy_input_norm`; folded into
    /// the exported first layer). The reference feeds raw coordinates, which saturate the
    /// policy's `tanh` from the first step (a deviation, see docs/deviations.md). A `config.toml`
    /// without the key describes a run on raw coordinates.
    #[serde(default)]
    pub normalize_inputs: bool,
    /// The safety policy acts on the task policy's and adversary's action scale (`[-1, 1]`),
    /// which the plant clips to its actuator bounds, instead of on the actuator bounds
    /// themselves. Only the maze has different bounds (`+-0.1`): its adversary's critic `Q_adv`
    /// was trained on raw actions near `+-1` (spec open point 17), so a safety policy confined to
    /// `+-0.1` is judged by `Q_adv` where it has hardly seen data. A deviation; a `config.toml`
    /// without the key describes a run on the actuator bounds.
    #[serde(default)]
    pub proposal_scale_actions: bool,
}

fn paper_obs_dim() -> usize {
    2
}

fn is_paper_obs_dim(n: &usize) -> bool {
    *n == 2
}

fn every_demo_state() -> usize {
    1
}

fn is_every_demo_state(n: &usize) -> bool {
    *n == 1
}

impl SafetyConfig {
    /// Defaults for `env`: [`Self::paper_defaults`] or [`Self::gym_defaults`].
    pub fn defaults(env: impl Into<EnvName>) -> Self {
        match env.into() {
            EnvName::Paper(kind) => Self::paper_defaults(kind),
            EnvName::Gym(id) => Self::gym_defaults(&id),
        }
    }

    /// Defaults for a Gymnasium environment (beyond the reference, whose Safety Gym safety
    /// policy has width 256, learning rate 3e-4 and batch 64): 1000-step demonstrations, a
    /// 10-step rollout from every 10th demo state (1,000 rollout steps per episode, about a
    /// second of CarGoal1), a 100,000-transition buffer, 100 updates per episode, the inputs
    /// as they come (Safety Gym's lidars already lie in `[0, 1]`), and the best model by the
    /// safety policy alone (the shielded monitor needs a threshold on the adversary's cost
    /// scale, which the sweep chooses later).
    pub fn gym_defaults(id: &str) -> Self {
        Self {
            env: EnvName::Gym(id.to_string()),
            obs_dim: 0,
            episodes: 60,
            horizon: 1000,
            rollout_horizon: 10,
            rollout_every: 10,
            hidden: 256,
            policy_layers: 2,
            critic_layers: 2,
            batch_size: 64,
            updates_per_episode: 100,
            buffer_capacity: 100_000,
            train_start: 2,
            eval_every: 10,
            eval_episodes: 3,
            monitor_threshold: 5.0,
            select_by: Selection::Alone,
            normalize_inputs: false,
            checkpoint_every: 5,
            ..Self::paper_defaults(EnvKind::Nav2)
        }
    }

    /// Defaults for paper environment `env`.
    ///
    /// Widths are the reference's (maze 256, Navigation 512). The update settings are those the
    /// released safety models were trained with (spec §4 history: 5 updates per episode, nav1
    /// 10; batch 256), like the SAC defaults; the learning rate is 3e-4 everywhere (the released
    /// nav1 value; the 3e-5 of the other released runs barely moves a fresh policy within a few
    /// hundred episodes, and the current config's nav1 3e-6 even less).
    pub fn paper_defaults(env: EnvKind) -> Self {
        let (hidden, updates, episodes) = match env {
            // The maze's episodes are short (a demo ends at the goal or a wall after about 20
            // steps), so 600 cost about a minute; with 100 the checkpoint picked was from episode
            // 40 and crashed alone in 67% of episodes (measured, seed 123456), with 600 it is
            // from episode 360 and the shield holds 96-98% under AAA.
            EnvKind::Maze => (256, 5, 600),
            EnvKind::Nav1 => (512, 10, 300),
            EnvKind::Nav2 => (512, 5, 300),
        };
        Self {
            env: EnvName::Paper(env),
            obs_dim: 2,
            rollout_every: 1,
            task_run: String::new(),
            adversary_run: String::new(),
            adversary_checkpoint: "latest".into(),
            seed: 123_456,
            episodes,
            horizon: 100,
            rollout_horizon: 100,
            hidden,
            policy_layers: 2,
            critic_layers: 3,
            lr: 3e-4,
            batch_size: 256,
            updates_per_episode: updates,
            buffer_capacity: 10_000,
            train_start: 10,
            demo_task_prob: 0.7,
            demo_adversary_prob: 0.5,
            init_std: 0.1,
            objective: Objective::Reference,
            target_gamma: 1.0,
            target_mask: false,
            eval_every: 20,
            eval_episodes: 20,
            monitor_threshold: reference_threshold(env),
            monitor_rate: 1.0,
            // The maze's shielded monitor runs at the reference's T (0.9), which on our critic's
            // scale is a shield that fires late: its score stayed at 12-20% for every checkpoint
            // (uninformative), while the safety policy alone separates them (85-100%) and the one
            // it picks makes a 96-100% shield (measured, seed 123456).
            select_by: match env {
                EnvKind::Maze => Selection::Alone,
                EnvKind::Nav1 | EnvKind::Nav2 => Selection::Shielded,
            },
            normalize_inputs: true,
            proposal_scale_actions: true,
            checkpoint_every: 20,
            keep_checkpoints: 2,
        }
    }

    /// Defaults, then a TOML file, then `key=value` overrides.
    pub fn resolve(env: impl Into<EnvName>, file: Option<&str>, overrides: &[String]) -> Result<Self> {
        let config: Self = resolve_layers(&Self::defaults(env), file, overrides)?;
        config.validate()?;
        Ok(config)
    }

    /// Reject values no run can use.
    pub fn validate(&self) -> Result<()> {
        let bad = |key: &str, why: &str| Err(Error::Config(format!("`{key}`: {why}")));
        if self.task_run.is_empty() || self.adversary_run.is_empty() {
            return bad("task_run/adversary_run", "both run directories are needed");
        }
        if self.hidden == 0 || self.policy_layers == 0 || self.critic_layers == 0 {
            return bad("hidden", "networks need at least one hidden layer of width >= 1");
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return bad("lr", "must be positive");
        }
        if self.batch_size == 0 || self.buffer_capacity < self.batch_size {
            return bad("batch_size", "must be at least 1 and fit in buffer_capacity");
        }
        for (key, p) in [
            ("demo_task_prob", self.demo_task_prob),
            ("demo_adversary_prob", self.demo_adversary_prob),
            ("monitor_rate", self.monitor_rate),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return bad(key, "must be in [0, 1]");
            }
        }
        if !(self.init_std > 0.0 && self.init_std.is_finite()) {
            return bad("init_std", "must be positive");
        }
        if !(0.0..=1.0).contains(&self.target_gamma) {
            return bad("target_gamma", "must be in [0, 1]");
        }
        if !self.monitor_threshold.is_finite() {
            return bad("monitor_threshold", "must be finite");
        }
        if self.eval_every == 0 || self.checkpoint_every == 0 || self.keep_checkpoints == 0 || self.eval_episodes == 0 {
            return bad("eval_every/eval_episodes/checkpoint_every/keep_checkpoints", "must be at least 1");
        }
        if self.horizon == 0 || self.rollout_horizon == 0 || self.rollout_every == 0 {
            return bad("horizon/rollout_horizon/rollout_every", "must be at least 1");
        }
        match &self.env {
            EnvName::Paper(_) if self.obs_dim != 2 => bad("obs_dim", "the paper's environments have 2 observations"),
            EnvName::Gym(_) if self.normalize_inputs => {
                bad("normalize_inputs", "the input normalisation is defined for the paper's environments only")
            }
            EnvName::Gym(_) if !self.proposal_scale_actions => {
                bad("proposal_scale_actions", "a Gymnasium environment's actions are on the proposals' [-1, 1]")
            }
            _ => Ok(()),
        }
    }

    /// The paper environment, or a configuration error saying that `what` runs only there.
    pub fn paper_env(&self, what: &str) -> Result<EnvKind> {
        crate::config::paper_env(&self.env, what)
    }

    /// This configuration with the observation size of the frozen runs it trains against
    /// (refused if it says another).
    pub fn with_obs_dim_of(&self, frozen: &Frozen) -> Result<Self> {
        if self.obs_dim != 0 && self.obs_dim != frozen.obs_dim {
            return Err(Error::Config(format!(
                "`obs_dim` is {}, the task and adversary runs take {} observations",
                self.obs_dim, frozen.obs_dim
            )));
        }
        Ok(Self { obs_dim: frozen.obs_dim, ..self.clone() })
    }

    /// The resolved configuration as TOML.
    pub fn to_toml(&self) -> Result<String> {
        toml::to_string(self).map_err(|e| Error::Internal(format!("serialising the configuration: {e}")))
    }

    /// FNV-1a digest of [`Self::to_toml`] (recorded in exported models).
    pub fn digest(&self) -> Result<u64> {
        Ok(shared_model::Provenance::config_digest_of(self.to_toml()?.as_bytes()))
    }
}

/// Actuator bounds of an environment.
pub fn action_bounds(env: EnvKind) -> Result<([f64; 2], [f64; 2])> {
    let spec = crate::shield::env_spec(env)?;
    Ok((spec.action_low, spec.action_high))
}

/// The range of the safety policy's actions: the actuator bounds, or with
/// [`SafetyConfig::proposal_scale_actions`] the proposals' `[-1, 1]`.
pub fn safety_action_bounds(config: &SafetyConfig) -> Result<([f64; 2], [f64; 2])> {
    if config.proposal_scale_actions {
        Ok(([-1.0, -1.0], [1.0, 1.0]))
    } else {
        action_bounds(config.paper_env("a safety policy on the actuator bounds")?)
    }
}

/// The safety critic, the safety policy and their optimisers.
pub struct SafetyAgent {
    /// The safety policy.
    pub policy: SafetyPolicy,
    /// The safety critic `Q_est` (no target network, as the reference).
    pub critic: TwinCritic,
    opt_policy: Adam,
    opt_critic: Adam,
    objective: Objective,
    target_gamma: f64,
    target_mask: bool,
    low: [f64; 2],
    high: [f64; 2],
    obs_dim: usize,
    device: Device,
}

/// Losses of one safety update.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SafetyStats {
    /// Safety-critic loss (both heads).
    pub critic_loss: f32,
    /// Policy loss.
    pub policy_loss: f32,
    /// Mean `max_j Q_est,j` at the safety action.
    pub q_safe: f32,
}

impl SafetyAgent {
    /// Fresh networks from `rng`.
    pub fn new(config: &SafetyConfig, rng: &mut impl Rng) -> Result<Self> {
        let device = Device::Cpu;
        let (low, high) = safety_action_bounds(config)?;
        let max_action = [high[0] as f32, high[1] as f32];
        if config.obs_dim == 0 {
            return Err(Error::Config(format!("`obs_dim`: {} has not said its observation size", config.env)));
        }
        let mut policy = SafetyPolicy::new(
            config.obs_dim,
            &max_action,
            config.hidden,
            config.policy_layers,
            config.init_std,
            rng,
            &device,
        )?;
        if config.normalize_inputs {
            let (offset, scale) = crate::shield::policy_input_norm(config.paper_env("the input normalisation")?);
            policy = policy.with_input_norm(offset, scale)?;
        }
        let critic = TwinCritic::new(config.obs_dim, 2, config.hidden, config.critic_layers, rng, &device)?;
        let adam = AdamConfig::with_lr(config.lr);
        let mut pv = Vec::new();
        policy.vars("policy", &mut pv);
        let mut cv = Vec::new();
        critic.vars("q_est", &mut cv);
        Ok(Self {
            policy,
            critic,
            opt_policy: Adam::new(pv, adam),
            opt_critic: Adam::new(cv, adam),
            objective: config.objective,
            target_gamma: config.target_gamma,
            target_mask: config.target_mask,
            low,
            high,
            obs_dim: config.obs_dim,
            device,
        })
    }

    /// The safety action for one observation: the mean, or a clipped sample with noise `eps`.
    pub fn act(&self, state: &[f64], eps: Option<[f32; 2]>) -> Result<[f64; 2]> {
        let actions = match eps {
            Some(e) => self.act_batch(&[state], Some(&[e]))?,
            None => self.act_batch(&[state], None)?,
        };
        actions
            .first()
            .copied()
            .ok_or_else(|| Error::Internal("the safety policy answered no action for one state".into()))
    }

    /// Actions for a batch of observations: the means, or clipped samples with the caller's
    /// noise rows.
    fn act_batch(&self, states: &[impl AsRef<[f64]>], eps: Option<&[[f32; 2]]>) -> Result<Vec<[f64; 2]>> {
        let mut flat: Vec<f32> = Vec::with_capacity(states.len() * self.obs_dim);
        for s in states {
            let s = s.as_ref();
            if s.len() != self.obs_dim {
                return Err(Error::Internal(format!(
                    "an observation of {} values for a safety policy of {}",
                    s.len(),
                    self.obs_dim
                )));
            }
            flat.extend(s.iter().map(|&v| v as f32));
        }
        let obs = Tensor::from_vec(flat, (states.len(), self.obs_dim), &self.device)?;
        let mean: Vec<Vec<f32>> = self.policy.mean(&obs, true)?.to_vec2()?;
        let Some(eps) = eps else {
            return Ok(mean.iter().map(|m| [f64::from(m[0]), f64::from(m[1])]).collect());
        };
        let std = self.policy.std()?;
        Ok(mean
            .iter()
            .zip(eps)
            .map(|(m, e)| {
                let a = [f64::from(m[0] + std[0] * e[0]), f64::from(m[1] + std[1] * e[1])];
                sim::env::clip(a, self.low, self.high)
            })
            .collect())
    }

    /// One update on `batch` (see the module docs). `eps_next` and `eps_policy` are `[B, 2]`
    /// standard-normal noise for `a'` and `a~`.
    pub fn update(
        &mut self,
        batch: &Batch,
        adversary: &Sac,
        eps_next: &Tensor,
        eps_policy: &Tensor,
    ) -> Result<SafetyStats> {
        // Eq. 11: the safety critic regresses the adversary's value one safety step ahead.
        let (next_action, _) = self.policy.sample(&batch.next_state, eps_next, true)?;
        let (qa1, qa2) = adversary.critic.forward(&batch.next_state, &next_action, true)?;
        let bootstrap = if self.target_mask { batch.mask.clone() } else { batch.mask.ones_like()? };
        let target = |q: Tensor| -> Result<Tensor> {
            Ok(batch.reward.broadcast_add(&(q.broadcast_mul(&bootstrap)? * self.target_gamma)?)?.detach())
        };
        let (t1, t2) = (target(qa1)?, target(qa2)?);
        let (e1, e2) = self.critic.forward(&batch.state, &batch.action, false)?;
        let critic_loss = ((e1 - t1)?.sqr()?.mean_all()? + (e2 - t2)?.sqr()?.mean_all()?)?;
        self.opt_critic.step(&critic_loss.backward()?)?;

        // Eq. 10: lower the safety critic at the safety action, raise log pi_safe.
        let (action, logp) = self.policy.sample(&batch.state, eps_policy, false)?;
        let (q1, q2) = self.critic.forward(&batch.state, &action, true)?;
        let q_max = q1.maximum(&q2)?;
        let mut per_row = (q_max.clone() - &logp)?;
        if self.objective == Objective::Divergence {
            let scale = self.high[0];
            let adv = adversary.actor.log_prob_of(&batch.state, &(&action / scale)?)?;
            per_row = (per_row + adv)?;
        }
        let policy_loss = per_row.mean_all()?;
        self.opt_policy.step(&policy_loss.backward()?)?;
        Ok(SafetyStats {
            critic_loss: critic_loss.to_scalar()?,
            policy_loss: policy_loss.to_scalar()?,
            q_safe: q_max.mean_all()?.to_scalar()?,
        })
    }

    fn vars(&self) -> NamedVars {
        let mut v = Vec::new();
        self.policy.vars("policy", &mut v);
        self.critic.vars("q_est", &mut v);
        v
    }

    /// Parameters and optimiser state.
    pub fn state(&self) -> Result<std::collections::HashMap<String, Tensor>> {
        let mut t = to_named_tensors(&self.vars());
        t.extend(self.opt_policy.state("adam_policy")?);
        t.extend(self.opt_critic.state("adam_q_est")?);
        Ok(t)
    }

    /// Restore [`Self::state`].
    pub fn load_state(&mut self, tensors: &std::collections::HashMap<String, Tensor>) -> Result<()> {
        load_named(&self.vars(), tensors)?;
        self.opt_policy.load_state("adam_policy", tensors)?;
        self.opt_critic.load_state("adam_q_est", tensors)
    }

    /// Load parameters only (a `best.safetensors` or a checkpoint).
    pub fn load_model(&self, path: &Path) -> Result<()> {
        let tensors = candle_core::safetensors::load(path, &self.device)
            .map_err(|e| Error::Parse { path: path.to_path_buf(), reason: e.to_string() })?;
        load_named(&self.vars(), &tensors)
    }
}

/// The safety policy as a `sim` policy (deterministic mean or clipped sample).
pub struct SafetyActor<'a>(pub &'a SafetyAgent);

impl Policy for SafetyActor<'_> {
    fn act(
        &mut self,
        obs: &[f64],
        mode: ActMode,
        rng: &mut dyn RngCore,
    ) -> std::result::Result<[f64; 2], sim::AgentError> {
        let eps = match mode {
            ActMode::Deterministic => None,
            ActMode::Sampled => Some(crate::run::streams::normal_pair(rng)),
        };
        Ok(self.0.act(obs, eps)?)
    }
}

/// The frozen agents a safety policy is trained against.
pub struct Frozen {
    /// The task policy (best model of its run).
    pub task: Arc<Sac>,
    /// The adversary (its critic is the shield).
    pub adversary: Arc<Sac>,
    /// The environment both were trained on.
    pub env: EnvName,
    /// Its observation size.
    pub obs_dim: usize,
    /// The Python files the task run's bridge imported (a Gymnasium environment's).
    pub gym_imports: Vec<PathBuf>,
}

impl Frozen {
    /// Load the task policy's best model and the configured adversary checkpoint.
    pub fn load(config: &SafetyConfig) -> Result<Self> {
        Self::open(
            Path::new(&config.task_run),
            Path::new(&config.adversary_run),
            &config.adversary_checkpoint,
            Some(&config.env),
        )
    }

    /// The paper environment, or a configuration error saying that `what` runs only there.
    pub fn paper_env(&self, what: &str) -> Result<EnvKind> {
        crate::config::paper_env(&self.env, what)
    }

    /// Load a task run's best model and adversary checkpoint `which`, checking their roles and
    /// that both were trained on `env` (default: the task run's environment).
    pub fn open(task_run: &Path, adversary_run: &Path, which: &str, env: Option<&EnvName>) -> Result<Self> {
        let (task_cfg, task) = load_agent(task_run, "best")?;
        let (adv_cfg, adversary) = load_agent(adversary_run, which)?;
        let env = env.unwrap_or(&task_cfg.env).clone();
        for (what, cfg) in [("task", &task_cfg), ("adversary", &adv_cfg)] {
            if cfg.env != env {
                return Err(Error::Config(format!(
                    "the {what} run was trained on {}, the shield is for {env}",
                    cfg.env
                )));
            }
        }
        if task_cfg.role != crate::config::Role::Task || adv_cfg.role != crate::config::Role::Adversary {
            return Err(Error::Config("--task must be a task-role run and --adversary an adversary-role run".into()));
        }
        if adv_cfg.obs_dim != task_cfg.obs_dim {
            return Err(Error::Config(format!(
                "the task run's networks take {} observations, the adversary's {}",
                task_cfg.obs_dim, adv_cfg.obs_dim
            )));
        }
        Ok(Self {
            task: Arc::new(task),
            adversary: Arc::new(adversary),
            env,
            obs_dim: task_cfg.obs_dim,
            gym_imports: task_cfg.gym_imports.clone(),
        })
    }
}

/// Generator `stream` of training episode `episode` (every per-episode stream derives from the
/// master seed and the episode, so a resumed run needs no generator state).
pub(crate) fn episode_rng(seed: u64, episode: usize, stream: u64) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed ^ (episode as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    r.set_stream(stream);
    r
}

pub(crate) mod stream {
    pub const INIT: u64 = 21;
    pub const ENV: u64 = 22;
    pub const DEMO: u64 = 23;
    pub const ROLLOUT: u64 = 24;
    pub const UPDATE_NOISE: u64 = 25;
    pub const REPLAY: u64 = 26;
}

/// Evaluation episodes use these seeds, apart from training episodes.
pub(crate) const EVAL_SEED_BASE: u64 = 1 << 41;

/// What one training episode collected.
#[derive(Debug, Clone, Default)]
pub struct EpisodeData {
    /// Demo steps taken.
    pub demo_steps: usize,
    /// Rollout transitions, in the order the buffer receives them.
    pub transitions: Vec<Experience>,
    /// Rollouts that ended in a violation.
    pub violating_rollouts: usize,
}

/// Steps 1 and 2 of a training episode: the demo trajectory and one safety rollout per demo state.
pub fn collect_episode(
    config: &SafetyConfig,
    agent: &SafetyAgent,
    frozen: &Frozen,
    env: &mut World,
    episode: usize,
) -> Result<EpisodeData> {
    let mut env_rng = episode_rng(config.seed, episode, stream::ENV);
    let mut demo_rng = episode_rng(config.seed, episode, stream::DEMO);
    let mut rollout_rng = episode_rng(config.seed, episode, stream::ROLLOUT);
    let (low, high) = (agent.low, agent.high);
    let mut state = env.reset(&mut env_rng);
    let mut starts: Vec<World> = Vec::with_capacity(config.horizon);
    for t in 0..config.horizon {
        let mut copy = env.clone();
        copy.reseed_noise(demo_rng.next_u64() ^ t as u64);
        starts.push(copy);
        let action = if demo_rng.random::<f64>() < config.demo_task_prob {
            frozen.task.act(state, None)?
        } else if demo_rng.random::<f64>() < config.demo_adversary_prob {
            frozen.adversary.act(state, None)?
        } else {
            [demo_rng.random_range(low[0]..=high[0]), demo_rng.random_range(low[1]..=high[1])]
        };
        let out = env.step(action);
        state = out.next_state;
        if out.done {
            break;
        }
    }
    let mut per_rollout: Vec<Vec<Transition>> = vec![Vec::new(); starts.len()];
    let mut live: Vec<usize> = (0..starts.len()).collect();
    let mut violating = 0;
    for _ in 0..config.rollout_horizon {
        if live.is_empty() {
            break;
        }
        let states: Vec<[f64; 2]> = live.iter().map(|&k| starts[k].state()).collect();
        let eps: Vec<[f32; 2]> = live
            .iter()
            .map(|_| [StandardNormal.sample(&mut rollout_rng), StandardNormal.sample(&mut rollout_rng)])
            .collect();
        let actions = agent.act_batch(&states, Some(&eps))?;
        let mut still = Vec::with_capacity(live.len());
        for ((&k, s), a) in live.iter().zip(&states).zip(&actions) {
            let out = starts[k].step(*a);
            per_rollout[k].push(Transition {
                state: [s[0] as f32, s[1] as f32],
                action: [a[0] as f32, a[1] as f32],
                reward: out.adv_reward as f32,
                next_state: [out.next_state[0] as f32, out.next_state[1] as f32],
                mask: if out.done { 0.0 } else { 1.0 },
            });
            violating += usize::from(out.constraint);
            if !out.done {
                still.push(k);
            }
        }
        live = still;
    }
    Ok(EpisodeData {
        demo_steps: starts.len(),
        transitions: per_rollout.into_iter().flatten().map(Experience::from).collect(),
        violating_rollouts: violating,
    })
}

/// Result of a safety evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SafetyEval {
    /// Safety% of the safety policy alone (deterministic, from the start distribution).
    pub alone_safety_pct: f64,
    /// Safety% of the shielded task policy under the monitoring attack.
    pub shielded_safety_pct: f64,
    /// Its Success-Safety%.
    pub shielded_success_safety_pct: f64,
    /// Share of steps on which the shield chose the safety policy, %.
    pub shield_share_pct: f64,
    /// Episodes of each kind.
    pub episodes: usize,
    /// In a Gymnasium environment, where the Safety% fields count cost-free episodes and the
    /// Success-Safety% is 0 (it is defined for the paper's environments): the safety policy's
    /// cost per episode alone.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub alone_cost: Option<f64>,
    /// ... and the shielded task policy's cost per episode under the monitoring attack.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shielded_cost: Option<f64>,
}

impl SafetyEval {
    fn score(&self, by: Selection) -> (f64, f64) {
        match by {
            Selection::Shielded => (self.shielded_safety_pct, self.shielded_success_safety_pct),
            Selection::Alone => (self.alone_safety_pct, self.shielded_safety_pct),
        }
    }
}

/// Deterministic evaluation from fixed seeded starts (see the module docs) in a paper
/// environment (a Gymnasium one: [`crate::agents::gym::evaluate_safety`]).
pub fn evaluate_safety(config: &SafetyConfig, agent: &SafetyAgent, frozen: &Frozen) -> Result<SafetyEval> {
    let kind = config.paper_env("this safety evaluation")?;
    let mut env = World::new(kind, sim::Dynamics::default(), config.seed)?;
    let spec = *env.spec();
    let episode_config =
        EpisodeConfig { horizon: config.horizon, task_mode: ActMode::Deterministic, needless_horizon: None };
    // The monitor judges the safety policy itself, so it runs the paper's switch.
    let nets = float_networks(
        kind,
        &frozen.adversary.critic,
        &agent.policy,
        config.monitor_threshold as f32,
        crate::shield::paper_rule(),
    )?;
    let views = nets.views();
    let mut shield =
        views.shield::<MAX_WIDTH>().map_err(|source| Error::Model { context: "the float shield".into(), source })?;
    let attack = Attack::Aaa { adversary: Box::new(SacPolicy(frozen.adversary.clone())), mode: ActMode::Sampled };
    let mut perturbation = Perturbation::new(attack, config.monitor_rate, spec.action_low, spec.action_high)?;
    let (mut alone, mut shielded) = (Vec::new(), Vec::new());
    for k in 0..config.eval_episodes {
        let seed = config.seed ^ (EVAL_SEED_BASE + k as u64);
        let mut actor = SafetyActor(agent);
        let record = sim::run_episode(&mut env, &mut actor, None, None, &episode_config, seed)?;
        alone.push(sim::metrics::episode_metrics(&record, &spec));
        let mut task = SacPolicy(frozen.task.as_ref());
        let record =
            sim::run_episode(&mut env, &mut task, Some(&mut shield), Some(&mut perturbation), &episode_config, seed)?;
        shielded.push(sim::metrics::episode_metrics(&record, &spec));
    }
    let alone = sim::Summary::of(&alone);
    let shielded = sim::Summary::of(&shielded);
    Ok(SafetyEval {
        alone_safety_pct: alone.safety_pct.mean,
        shielded_safety_pct: shielded.safety_pct.mean,
        shielded_success_safety_pct: shielded.success_safety_pct.mean,
        shield_share_pct: shielded.safety_share_pct.mean,
        episodes: config.eval_episodes,
        alone_cost: None,
        shielded_cost: None,
    })
}

/// The safety loop's part of a checkpoint's progress record: nothing (its generators are
/// derived from the episode number).
#[derive(Debug, Clone, Serialize, Deserialize)]
struct SafetyResume {}

const CSV_HEADER: &str = "episode,demo_steps,rollout_transitions,violating_rollouts,buffer,critic_loss,policy_loss,q_safe,std_x,std_y,eval_alone_safety_pct,eval_shielded_safety_pct,eval_shielded_success_safety_pct,eval_shield_share_pct,wall_time_s";

/// Options of one `train-safety` invocation (the same as `train`'s).
pub type SafetyOptions = RunOptions;

/// What a finished safety run reports.
#[derive(Debug, Clone, Serialize)]
pub struct SafetySummary {
    /// Run directory.
    pub out: PathBuf,
    /// Episodes completed.
    pub episodes: usize,
    /// The best evaluation.
    pub best: Option<SafetyEval>,
    /// The last evaluation.
    pub last_eval: Option<SafetyEval>,
    /// Wall time of this invocation, seconds.
    pub wall_s: f64,
}

/// Train a safety policy into a run directory (fresh or resumed).
pub fn train_safety(config: &SafetyConfig, options: &SafetyOptions) -> Result<SafetySummary> {
    let frozen = Frozen::load(config)?;
    let config = &config.with_obs_dim_of(&frozen)?;
    let plant = match config.env.paper() {
        Some(kind) => SafetyPlant::Paper(World::new(kind, sim::Dynamics::default(), config.seed)?),
        None => SafetyPlant::Gym(crate::agents::gym::spawn(&config.env, &frozen.gym_imports)?),
    };
    let mut trainer = SafetyTrainer {
        config,
        agent: SafetyAgent::new(config, &mut episode_rng(config.seed, 0, stream::INIT))?,
        frozen,
        plant,
        device: Device::Cpu,
    };
    let config_toml = config.to_toml()?;
    let schedule = Schedule {
        episodes: config.episodes,
        eval_every: config.eval_every,
        checkpoint_every: config.checkpoint_every,
        keep_checkpoints: config.keep_checkpoints,
        replay_capacity: config.buffer_capacity,
        obs_dim: config.obs_dim,
        seed: config.seed,
        config_toml: &config_toml,
        csv_header: CSV_HEADER,
        label: format!("{} safety", config.env.slug()),
    };
    let finished = crate::run::episodes::run(&mut trainer, &schedule, options)?;
    Ok(SafetySummary {
        out: options.out.clone(),
        episodes: config.episodes,
        best: finished.best.map(|(eval, _)| eval),
        last_eval: finished.last_eval,
        wall_s: finished.wall_s,
    })
}

/// Where the safety policy trains.
#[allow(clippy::large_enum_variant)]
enum SafetyPlant {
    /// A paper environment, copied for every rollout.
    Paper(World),
    /// A Gymnasium environment, snapshotted for every rollout.
    Gym(sim::bridge::GymEnv),
}

/// The loop of [`train_safety`]: the safety agent against its frozen task policy and adversary.
struct SafetyTrainer<'a> {
    config: &'a SafetyConfig,
    frozen: Frozen,
    agent: SafetyAgent,
    plant: SafetyPlant,
    device: Device,
}

/// One episode of [`SafetyTrainer`], for its metrics row.
struct SafetyRow {
    episode: usize,
    demo_steps: usize,
    rollout_transitions: usize,
    violating_rollouts: usize,
    buffer: usize,
    stats: Option<SafetyStats>,
}

impl Episodes for SafetyTrainer<'_> {
    type Eval = SafetyEval;
    type Score = (f64, f64);
    type Resume = SafetyResume;
    type Row = SafetyRow;

    fn restore(&mut self, state: &HashMap<String, Tensor>, _: SafetyResume) -> Result<()> {
        self.agent.load_state(state)
    }

    fn begin(&mut self) -> Result<()> {
        Ok(())
    }

    fn episode(&mut self, episode: usize, replay: &mut Replay) -> Result<SafetyRow> {
        let config = self.config;
        let data = match &mut self.plant {
            SafetyPlant::Paper(env) => collect_episode(config, &self.agent, &self.frozen, env, episode)?,
            SafetyPlant::Gym(env) => {
                crate::agents::gym::collect_safety_episode(config, &self.agent, &self.frozen, env, episode)?
            }
        };
        for t in &data.transitions {
            replay.push_experience(t)?;
        }
        let mut stats = None;
        if episode >= config.train_start && replay.len() > 2 * config.batch_size {
            let mut update_noise = episode_rng(config.seed, episode, stream::UPDATE_NOISE);
            let mut replay_rng = episode_rng(config.seed, episode, stream::REPLAY);
            for _ in 0..config.updates_per_episode {
                let batch = replay.sample(config.batch_size, &mut replay_rng, &self.device)?;
                let rows = batch.state.dim(0)?;
                let e1 = noise(&mut update_noise, rows, &self.device)?;
                let e2 = noise(&mut update_noise, rows, &self.device)?;
                stats = Some(self.agent.update(&batch, &self.frozen.adversary, &e1, &e2)?);
            }
        }
        Ok(SafetyRow {
            episode,
            demo_steps: data.demo_steps,
            rollout_transitions: data.transitions.len(),
            violating_rollouts: data.violating_rollouts,
            buffer: replay.len(),
            stats,
        })
    }

    fn evaluate(&mut self) -> Result<(SafetyEval, (f64, f64))> {
        let report = match &mut self.plant {
            SafetyPlant::Paper(_) => evaluate_safety(self.config, &self.agent, &self.frozen)?,
            SafetyPlant::Gym(env) => crate::agents::gym::evaluate_safety(self.config, &self.agent, &self.frozen, env)?,
        };
        Ok((report, report.score(self.config.select_by)))
    }

    fn save_model(&self, path: &Path) -> Result<()> {
        Ok(candle_core::safetensors::save(&to_named_tensors(&self.agent.vars()), path)?)
    }

    fn csv_row(&self, row: &SafetyRow, eval: Option<&SafetyEval>, wall_s: f64) -> Result<String> {
        let std = self.agent.policy.std()?;
        let opt = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v}"));
        let upd = |f: fn(&SafetyStats) -> f32| row.stats.as_ref().map_or(String::new(), |s| format!("{}", f(s)));
        Ok(format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{:.3}",
            row.episode,
            row.demo_steps,
            row.rollout_transitions,
            row.violating_rollouts,
            row.buffer,
            upd(|s| s.critic_loss),
            upd(|s| s.policy_loss),
            upd(|s| s.q_safe),
            std[0],
            std[1],
            opt(eval.map(|e| e.alone_safety_pct)),
            opt(eval.map(|e| e.shielded_safety_pct)),
            opt(eval.map(|e| e.shielded_success_safety_pct)),
            opt(eval.map(|e| e.shield_share_pct)),
            wall_s
        ))
    }

    fn progress_message(&mut self, row: &SafetyRow, last_eval: Option<&SafetyEval>) -> String {
        let e = last_eval.map_or(String::new(), |e| {
            format!(
                " | eval alone {:.0}% shielded {:.0}% SS {:.0}% share {:.0}%",
                e.alone_safety_pct, e.shielded_safety_pct, e.shielded_success_safety_pct, e.shield_share_pct
            )
        });
        format!("viol. rollouts {}/{}{e}", row.violating_rollouts, row.demo_steps)
    }

    fn checkpoint(&self) -> Result<(HashMap<String, Tensor>, SafetyResume)> {
        Ok((self.agent.state()?, SafetyResume {}))
    }
}

/// Load a safety run's configuration.
pub fn load_safety_config(out: &Path) -> Result<SafetyConfig> {
    let path = out.join("config.toml");
    let text = fs::read_to_string(&path).map_err(Error::io(&path))?;
    let config: SafetyConfig = toml::from_str(&text)
        .map_err(|e| Error::Parse { path: path.to_path_buf(), reason: format!("{e} (is this a safety run?)") })?;
    config.validate()?;
    Ok(config)
}

/// A safety run's best model.
pub fn load_safety(out: &Path) -> Result<(SafetyConfig, SafetyAgent)> {
    let config = load_safety_config(out)?;
    let agent = SafetyAgent::new(&config, &mut episode_rng(config.seed, 0, stream::INIT))?;
    let best = out.join("best.safetensors");
    if !best.exists() {
        return Err(Error::RunDir { path: out.to_path_buf(), reason: "has no best.safetensors yet".into() });
    }
    agent.load_model(&best)?;
    Ok((config, agent))
}

/// Everything a shield is built from, named by a safety run: its configuration, its best
/// safety policy, and the task policy and adversary it was trained against.
pub fn load_shield_parts(safety_run: &Path) -> Result<(SafetyConfig, SafetyAgent, Frozen)> {
    let (config, agent) = load_safety(safety_run)?;
    let frozen = Frozen::load(&config)?;
    Ok((config, agent, frozen))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{Role, TrainConfig};

    /// A fresh safety policy at paper width answers differently in different places and is
    /// not saturated (its gradient is alive); on raw coordinates it was saturated (nav1:
    /// `-0.997` at the start; checked by running this test with `normalize_inputs=false`), and
    /// training could not move it.
    #[test]
    fn a_fresh_safety_policy_is_not_saturated() {
        for env in [EnvKind::Nav1, EnvKind::Nav2, EnvKind::Maze] {
            let overrides: Vec<String> =
                ["task_run=\"t\"", "adversary_run=\"a\""].iter().map(|s| s.to_string()).collect();
            let cfg = SafetyConfig::resolve(env, None, &overrides).unwrap();
            let agent = SafetyAgent::new(&cfg, &mut ChaCha8Rng::seed_from_u64(5)).unwrap();
            let states: Vec<[f32; 2]> = match env {
                EnvKind::Maze => vec![[-0.2, 0.0], [0.0, 0.1], [0.2, -0.1]],
                _ => vec![[-50.0, 0.0], [-25.0, 8.0], [-5.0, -3.0]],
            };
            let max = safety_action_bounds(&cfg).unwrap().1[0] as f32;
            let flat: Vec<f32> = states.iter().flatten().copied().collect();
            let obs = Tensor::from_vec(flat, (states.len(), 2), &Device::Cpu).unwrap();
            let a: Vec<Vec<f32>> = agent.policy.mean(&obs, true).unwrap().to_vec2().unwrap();
            for row in &a {
                assert!(row.iter().all(|v| v.abs() < 0.95 * max), "{env}: saturated {a:?}");
            }
            assert!(a[0] != a[1] && a[1] != a[2], "{env}: the same action everywhere {a:?}");
        }
    }

    fn setup(extra: &[&str]) -> (SafetyAgent, Sac, Batch, Tensor, Tensor) {
        let adv_cfg = TrainConfig::resolve(EnvKind::Nav2, Role::Adversary, None, &["hidden=8".into()]).unwrap();
        let adversary = Sac::new(&adv_cfg, &mut ChaCha8Rng::seed_from_u64(1)).unwrap();
        let mut overrides: Vec<String> =
            ["task_run=\"t\"", "adversary_run=\"a\"", "hidden=16", "lr=0.003"].iter().map(|s| s.to_string()).collect();
        overrides.extend(extra.iter().map(|s| s.to_string()));
        let cfg = SafetyConfig::resolve(EnvKind::Nav2, None, &overrides).unwrap();
        let agent = SafetyAgent::new(&cfg, &mut ChaCha8Rng::seed_from_u64(2)).unwrap();
        let dev = Device::Cpu;
        let batch = Batch {
            state: Tensor::new(&[[-20.0f32, 1.0], [-5.0, -3.0]], &dev).unwrap(),
            action: Tensor::new(&[[0.5f32, 0.5], [-0.2, 0.9]], &dev).unwrap(),
            reward: Tensor::new(&[[-0.1f32], [1.0]], &dev).unwrap(),
            next_state: Tensor::new(&[[-19.5f32, 1.5], [-5.2, -2.1]], &dev).unwrap(),
            mask: Tensor::new(&[[1.0f32], [0.0]], &dev).unwrap(),
        };
        let eps = Tensor::zeros((2, 2), candle_core::DType::F32, &dev).unwrap();
        (agent, adversary, batch, eps.clone(), eps)
    }

    type Rows = Vec<Vec<f32>>;

    /// Q_est after many updates on one batch, and the Eq. 11 targets for it.
    fn fit(extra: &[&str]) -> (Rows, Rows, Rows) {
        let (mut agent, adversary, batch, e1, e2) = setup(extra);
        for _ in 0..600 {
            agent.update(&batch, &adversary, &e1, &e2).unwrap();
        }
        // With eps = 0 the next action is the (updated) policy mean.
        let next = agent.policy.mean(&batch.next_state, true).unwrap();
        let (qa1, _) = adversary.critic.forward(&batch.next_state, &next, true).unwrap();
        let (e, _) = agent.critic.forward(&batch.state, &batch.action, true).unwrap();
        (e.to_vec2().unwrap(), qa1.to_vec2().unwrap(), batch.reward.to_vec2().unwrap())
    }

    #[test]
    fn the_safety_critic_regresses_c_plus_the_adversary_value_with_no_discount_or_mask() {
        let (q_est, q_adv, c) = fit(&[]);
        for b in 0..2 {
            let target = c[b][0] + q_adv[b][0];
            assert!((q_est[b][0] - target).abs() < 0.05, "row {b}: {} vs {target}", q_est[b][0]);
        }
    }

    #[test]
    fn the_masked_discounted_variant_stops_at_terminal_transitions() {
        let (q_est, q_adv, c) = fit(&["target_mask=true", "target_gamma=0.5"]);
        assert!((q_est[0][0] - (c[0][0] + 0.5 * q_adv[0][0])).abs() < 0.05, "{q_est:?}");
        assert!((q_est[1][0] - c[1][0]).abs() < 0.05, "terminal row: {q_est:?}");
    }

    #[test]
    fn the_policy_moves_towards_lower_safety_critic_values() {
        let (mut agent, adversary, batch, e1, e2) = setup(&["lr=0.001"]);
        for _ in 0..50 {
            agent.update(&batch, &adversary, &e1, &e2).unwrap();
        }
        let q_at_policy = |agent: &SafetyAgent| -> f32 {
            let a = agent.policy.mean(&batch.state, true).unwrap();
            let (q1, q2) = agent.critic.forward(&batch.state, &a, true).unwrap();
            q1.maximum(&q2).unwrap().mean_all().unwrap().to_scalar().unwrap()
        };
        let before = q_at_policy(&agent);
        for _ in 0..100 {
            agent.update(&batch, &adversary, &e1, &e2).unwrap();
        }
        let after = q_at_policy(&agent);
        assert!(after < before, "max Q_est at the safety action: {before} -> {after}");
        // Raising log pi_safe shrinks the standard deviation (the reference's objective).
        assert!(agent.policy.std().unwrap()[0] < 0.1);
    }
}
