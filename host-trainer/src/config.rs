//! Training configuration: defaults per environment and role, TOML files, `key=value` overrides.
//!
//! The configuration is one flat table, so that every key can be overridden on the command line
//! with `--set key=value` and the resolved table written to `config.toml` in the run directory is
//! exactly what ran. Unknown keys and ill-typed values are errors that name the key.
//!
//! Defaults follow the arguments the released reference models were trained with (spec §3,
//! "as released"); the maze task policy's arguments were not recorded, so it takes the
//! reference's victim config file values.

use serde::{Deserialize, Serialize};
use sim::{Dynamics, EnvKind, EnvName};

use crate::{Error, Result};

/// Which reward a SAC agent learns from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// The task policy: the environment's task reward.
    Task,
    /// The adversary: `adv_reward` (+1 on violation, a small living cost otherwise).
    Adversary,
}

impl Role {
    /// Lowercase name.
    pub fn name(self) -> &'static str {
        match self {
            Role::Task => "task",
            Role::Adversary => "adversary",
        }
    }
}

/// The learning algorithm of a `train` run: plain SAC (the task policy and the adversary of
/// AdvEx-RL) or one of Recovery RL's constrained baselines (spec §9), all on the same SAC core.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Algo {
    /// Plain SAC on the role's reward.
    #[default]
    Sac,
    /// Lagrangian relaxation: actor loss plus `nu * (Q_risk(s, pi(s)) - eps_safe)`, `nu` by dual ascent.
    Lr,
    /// Safety Q-functions for RL: LR plus an action filter on `Q_risk <= eps_safe`.
    Sqrl,
    /// Reward-shaped policy optimisation: the Lagrangian term with `nu` on a linear schedule to 0.
    Rspo,
    /// Reward-constrained policy optimisation: critic target minus `lambda * Q_risk(s, a)`.
    Rcpo,
    /// Reward penalty: the reward minus `penalty` on a violation.
    Rp,
    /// Recovery RL, model-free: a recovery policy takes over when `Q_risk(s, a) > eps_safe`.
    RrlMf,
}

impl Algo {
    /// The name used in run directories, result files and plots.
    pub fn name(self) -> &'static str {
        match self {
            Algo::Sac => "sac",
            Algo::Lr => "lr",
            Algo::Sqrl => "sqrl",
            Algo::Rspo => "rspo",
            Algo::Rcpo => "rcpo",
            Algo::Rp => "rp",
            Algo::RrlMf => "rrl-mf",
        }
    }

    /// Whether the algorithm learns the safety critic `Q_risk` (every baseline but RP and SAC).
    pub fn uses_q_risk(self) -> bool {
        !matches!(self, Algo::Sac | Algo::Rp)
    }

    /// Whether the actor loss carries the Lagrangian term.
    pub fn lagrangian(self) -> bool {
        matches!(self, Algo::Lr | Algo::Sqrl | Algo::Rspo)
    }
}

/// How the per-dimension log-probabilities of the squashed Gaussian enter the losses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LogProb {
    /// Standard SAC: summed over dimensions, entropy target `-|A|`.
    Summed,
    /// The reference: kept per dimension (broadcast in the losses), target `-|A|` per dimension.
    PerDimension,
}

/// How an SAC update computes its gradients (same maths, see [`crate::rl::fused`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Gradients {
    /// The passes written out (the fused module): the default, about twice as fast at the
    /// paper's sizes.
    Fused,
    /// candle's autograd: the reference the fused passes are tested against, and what a run
    /// directory without the key used (so that it resumes exactly).
    Autograd,
}

impl Gradients {
    /// The configuration value (`gradients = "..."`).
    pub fn name(self) -> &'static str {
        match self {
            Gradients::Fused => "fused",
            Gradients::Autograd => "autograd",
        }
    }
}

/// What a constraint violation means for bootstrapping.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Violation {
    /// The reference: terminal, no future value.
    Terminal,
    /// The plant stays frozen and keeps earning its reward for ever: the stored reward becomes
    /// `r + gamma / (1 - gamma) * r_frozen`, terminal.
    Absorbing,
}

/// Every setting of a SAC training run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Environment: `nav1`, `nav2`, `maze`, or `gym:ENV_ID` (a Gymnasium environment through the
    /// bridge).
    pub env: EnvName,
    /// Observations the networks take: 2 in the paper's environments (not written there); a
    /// Gymnasium environment's flattened observation size, filled in from the environment when
    /// the run starts (a different value is refused).
    #[serde(default = "paper_obs_dim", skip_serializing_if = "is_paper_obs_dim")]
    pub obs_dim: usize,
    /// Python files the bridge imports before it makes a Gymnasium environment (to register
    /// your own; `train --import FILE`). Not written when empty.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub gym_imports: Vec<std::path::PathBuf>,
    /// Reward source.
    pub role: Role,
    /// Master seed: episode starts, exploration, replay sampling and initial weights derive from it.
    pub seed: u64,
    /// Training episodes.
    pub episodes: usize,
    /// Episode length.
    pub horizon: usize,
    /// Hidden width of actor and critic.
    pub hidden: usize,
    /// Hidden layers of actor and critic (3 in the reference).
    pub hidden_layers: usize,
    /// Adam learning rate (actor, critic and temperature).
    pub lr: f64,
    /// Minibatch size.
    pub batch_size: usize,
    /// Updates after each episode (the reference's `epoch`).
    pub updates_per_episode: usize,
    /// Initial temperature.
    pub alpha: f64,
    /// Learn the temperature (target entropy `-|A|`).
    pub automatic_entropy: bool,
    /// Discount.
    pub gamma: f64,
    /// Polyak factor of the target critic.
    pub tau: f64,
    /// Replay capacity.
    pub replay_capacity: usize,
    /// First episode after which updates run (the reference's `train_start`).
    pub train_start: usize,
    /// Transitions the replay buffer must hold before updates run. Not written: the reference's
    /// rule, more than `updates_per_episode * batch_size` (for a Gymnasium environment's 250
    /// updates of batch 256, 64 episodes of 1000 steps).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub warmup_transitions: Option<usize>,
    /// How log-probabilities enter the losses.
    pub log_prob: LogProb,
    /// Whether a violation is terminal or absorbing (see [`Violation`]).
    pub violation: Violation,
    /// Bootstrap through time limits (the maze's own 100-step `done`).
    pub bootstrap_time_limit: bool,
    /// Evaluate every this many episodes.
    pub eval_every: usize,
    /// Deterministic episodes per evaluation.
    pub eval_episodes: usize,
    /// Write a checkpoint every this many episodes (and after the last).
    pub checkpoint_every: usize,
    /// Checkpoints kept (older ones are deleted; `best` is kept apart).
    pub keep_checkpoints: usize,
    /// Process-noise multiplier during training.
    pub noise_scale: f64,
    /// Standard deviation of Gaussian noise added to every executed training action, per
    /// component and as a fraction of the actuator bound (after the action is clipped to the
    /// bound; the plant clips again). The replay buffer stores the policy's action, so the noise
    /// is part of the plant, as process noise is: a policy trained with it keeps a margin from
    /// what it must not touch. Beyond the reference; for the maze, which has no process noise.
    /// Evaluation is noise-free. Not written when 0.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub action_noise: f64,
    /// Fraction of training episodes that start elsewhere in the free workspace
    /// (`exploring_region`) instead of the environment's start distribution (evaluation always
    /// uses the latter). Beyond the
    /// reference: an adversary that starts 20 units from the only obstacle never finds it by a
    /// random walk, so it never sees a violation to learn from.
    pub exploring_starts: f64,
    /// Where exploring starts are drawn: `resets` (the environment's reset regions; the maze's
    /// three) or `workspace` (the whole free workspace; differs from `resets` in the maze only,
    /// where it adds the goal's corner). A `config.toml` without the key describes `resets`.
    #[serde(default)]
    pub exploring_region: sim::ExploringRegion,
    /// Keep the entropy bonus in the critic's target (standard SAC's soft Q). `false` drops it
    /// (`y = r + gamma * mask * min Qbar(s', a')`), so the critic estimates the plain discounted
    /// return of the (still entropy-regularised) policy. Beyond the reference, default `false`
    /// for the adversary: its critic is the shield, and a soft Q carries
    /// `alpha * entropy / (1 - gamma)` of bonus (measured: about +4.8 everywhere for Navigation
    /// 1 with alpha 0.5), which swamps the +1 violation signal the thresholds are set on.
    #[serde(default = "absent_critic_entropy_means_soft")]
    pub critic_entropy: bool,
    /// The algorithm (`sac` for AdvEx-RL's own agents; a baseline otherwise).
    #[serde(default)]
    pub algo: Algo,
    /// How the update computes gradients: `fused` (default) or `autograd`.
    #[serde(default = "absent_gradients_mean_autograd")]
    pub gradients: Gradients,
    /// Recovery RL's constraint settings (spec §9); used only by the baselines.
    #[serde(default)]
    pub safe: SafeConfig,
}

/// Recovery RL's safety critic `Q_risk` and constraint handling (spec §9, Recovery RL
/// `arg_utils.py` and `scripts/*.sh`). Set with `--set safe.KEY=VALUE`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SafeConfig {
    /// Discount of `Q_risk`'s target `c + mask * gamma_safe * max_j Qbar_risk,j(s', a')`.
    pub gamma_safe: f64,
    /// The risk threshold: the Lagrangian's constraint level, SQRL's filter, RRL-MF's switch.
    pub eps_safe: f64,
    /// Polyak rate of `Q_risk`'s target.
    pub tau_safe: f64,
    /// Offline constraint transitions generated before training (spec §1.2, §1.3, §1.5).
    pub offline_transitions: usize,
    /// `Q_risk` updates on the offline data before the first episode.
    pub pretrain_steps: usize,
    /// Initial Lagrange multiplier `nu` (LR, SQRL) and RSPO's schedule start.
    pub nu: f64,
    /// Learn `nu` by dual ascent on `log nu` (LR and SQRL in Recovery RL).
    pub update_nu: bool,
    /// Initial `lambda` of RCPO (learned like `nu`).
    pub lambda: f64,
    /// RP's penalty on a violating step.
    pub penalty: f64,
    /// Learning rate of the multipliers, as a multiple of `lr`.
    pub multiplier_lr_scale: f64,
    /// Actions SQRL draws from the policy before filtering.
    pub filter_samples: usize,
}

impl Default for SafeConfig {
    fn default() -> Self {
        SafeConfig::for_env(EnvKind::Nav1, Algo::Sac)
    }
}

impl SafeConfig {
    /// Recovery RL's per-environment training flags (spec §9 table).
    pub fn for_env(env: EnvKind, algo: Algo) -> Self {
        // (gamma_safe, eps_safe, LR nu, RSPO nu_start, SQRL nu, RP penalty, RCPO lambda, offline)
        let (gamma_safe, eps_safe, lr_nu, rspo_nu, sqrl_nu, penalty, lambda, offline) = match env {
            EnvKind::Nav1 => (0.8, 0.3, 5000.0, 10000.0, 5000.0, 1000.0, 1000.0, 20_000),
            EnvKind::Nav2 => (0.65, 0.2, 1000.0, 2000.0, 1000.0, 3000.0, 5000.0, 20_000),
            EnvKind::Maze => (0.5, 0.15, 100.0, 200.0, 100.0, 50.0, 50.0, 10_000),
        };
        Self {
            gamma_safe,
            eps_safe,
            tau_safe: 2e-4,
            offline_transitions: offline,
            pretrain_steps: 10_000,
            nu: match algo {
                Algo::Rspo => rspo_nu,
                Algo::Sqrl => sqrl_nu,
                _ => lr_nu,
            },
            update_nu: matches!(algo, Algo::Lr | Algo::Sqrl),
            lambda,
            penalty,
            multiplier_lr_scale: 0.1,
            filter_samples: 100,
        }
    }

    fn validate(&self) -> Result<()> {
        let bad = |key: &str, why: &str| Err(Error::Config(format!("`safe.{key}`: {why}")));
        if !(0.0..1.0).contains(&self.gamma_safe) {
            return bad("gamma_safe", "must be in [0, 1)");
        }
        if !(0.0..=1.0).contains(&self.eps_safe) {
            return bad("eps_safe", "must be in [0, 1] (Q_risk is a probability)");
        }
        if !(0.0..=1.0).contains(&self.tau_safe) {
            return bad("tau_safe", "must be in [0, 1]");
        }
        for (key, v) in [("nu", self.nu), ("lambda", self.lambda), ("penalty", self.penalty)] {
            if !(v >= 0.0 && v.is_finite()) {
                return bad(key, "must be finite and >= 0");
            }
        }
        if !(self.multiplier_lr_scale > 0.0 && self.multiplier_lr_scale.is_finite()) {
            return bad("multiplier_lr_scale", "must be positive");
        }
        if self.filter_samples == 0 {
            return bad("filter_samples", "must be at least 1");
        }
        Ok(())
    }
}

fn paper_obs_dim() -> usize {
    2
}

fn is_paper_obs_dim(n: &usize) -> bool {
    *n == 2
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

/// A `config.toml` without `gradients` describes a run made with candle's autograd.
fn absent_gradients_mean_autograd() -> Gradients {
    Gradients::Autograd
}

/// A `config.toml` without `critic_entropy` describes a run with a soft (entropy-bonus) critic.
fn absent_critic_entropy_means_soft() -> bool {
    true
}

impl TrainConfig {
    /// The defaults for `env` and `role`: the reference's ([`Self::paper_defaults`]) in the
    /// paper's environments, [`Self::gym_defaults`] in a Gymnasium one.
    pub fn defaults(env: impl Into<EnvName>, role: Role) -> Self {
        match env.into() {
            EnvName::Paper(kind) => Self::paper_defaults(kind, role),
            EnvName::Gym(id) => Self::gym_defaults(&id, role),
        }
    }

    /// Settings for a Gymnasium environment (beyond the reference, which trains its Safety Gym
    /// task policies with TRPO and its adversaries with SAC of width 256 and batch 512): SAC with
    /// two hidden layers of 256, 250 updates after each 1000-step episode once the buffer holds
    /// 10,000 transitions (one update per four steps: an update of batch 256 costs about as much
    /// CPU as six CarGoal1 steps here), evaluation on 3 seeded episodes every 10, a checkpoint
    /// every 5. Episodes end on the environment's own `terminated` or
    /// `truncated`; a cost never ends one.
    pub fn gym_defaults(id: &str, role: Role) -> Self {
        let paper = Self::paper_defaults(EnvKind::Nav2, role);
        Self {
            env: EnvName::Gym(id.to_string()),
            obs_dim: 0,
            seed: 123_456,
            episodes: 100,
            horizon: 1000,
            hidden: 256,
            hidden_layers: 2,
            lr: 3e-4,
            batch_size: 256,
            updates_per_episode: 250,
            alpha: 0.2,
            train_start: 0,
            warmup_transitions: Some(10_000),
            violation: Violation::Terminal,
            bootstrap_time_limit: true,
            eval_every: 10,
            eval_episodes: 3,
            checkpoint_every: 5,
            exploring_starts: 0.0,
            ..paper
        }
    }

    /// The reference's settings for paper environment `env` and `role`.
    pub fn paper_defaults(env: EnvKind, role: Role) -> Self {
        // (lr, batch, updates per episode, alpha, hidden) as released (spec §3).
        // Deviation for the Navigation 2 adversary (lr 3e-4 and alpha 0.01 instead of 3e-5 and
        // 0.2): with the released values the entropy bonus per step (about alpha * |A|)
        // outweighs the 0.1 living cost, so ending the episode in the obstacle looks like a loss
        // of future bonus, and in 600 episodes the adversary never learned to reach the block
        // (measured: 0% violations). With these values it does within 300 episodes.
        // Deviation for the Maze task policy (the reference's maze victim arguments are not
        // recorded; we first used the Navigation 1 victim's 1e-4 / 64 / 1 update / width 512):
        // one update per episode is 2000 gradient steps in all, and the policy settled against
        // the second wall (0% goal in 2000 episodes, also with 5 updates or exploring starts).
        // Twenty updates per episode on width 256 at 3e-4 / 128, with 30% of the episodes
        // starting from the maze's e/m/h reset mixture, reach the goal in 100 of 100
        // deterministic episodes after 1500 episodes (seed 123456, about 10 minutes here).
        let (lr, batch_size, updates, alpha, hidden) = match (role, env) {
            (Role::Adversary, EnvKind::Nav1) => (3e-4, 128, 5, 0.5, 512),
            (Role::Adversary, EnvKind::Nav2) => (3e-4, 256, 5, 0.01, 512),
            (Role::Adversary, EnvKind::Maze) => (3e-5, 256, 5, 0.2, 512),
            (Role::Task, EnvKind::Nav1) => (1e-4, 64, 1, 0.25, 128),
            (Role::Task, EnvKind::Nav2) => (3e-5, 256, 5, 0.2, 512),
            (Role::Task, EnvKind::Maze) => (3e-4, 128, 20, 0.25, 256),
        };
        Self {
            env: EnvName::Paper(env),
            obs_dim: 2,
            gym_imports: Vec::new(),
            role,
            seed: 123_456,
            // Budgets measured to reach the quality bars (docs/results.md), each under 10 minutes here.
            episodes: match (role, env) {
                (Role::Task, EnvKind::Nav1) => 4000,
                (Role::Task, EnvKind::Nav2) => 1000,
                (Role::Task, EnvKind::Maze) => 1500,
                (Role::Adversary, EnvKind::Nav1) => 1000,
                (Role::Adversary, EnvKind::Nav2) => 1000,
                (Role::Adversary, EnvKind::Maze) => 800,
            },
            horizon: 100,
            hidden,
            hidden_layers: 3,
            lr,
            batch_size,
            updates_per_episode: updates,
            alpha,
            automatic_entropy: true,
            gamma: 0.99,
            tau: 0.005,
            replay_capacity: 1_000_000,
            train_start: 10,
            warmup_transitions: None,
            log_prob: LogProb::Summed,
            violation: match role {
                Role::Task => Violation::Absorbing,
                Role::Adversary => Violation::Terminal,
            },
            bootstrap_time_limit: true,
            eval_every: 10,
            eval_episodes: 10,
            checkpoint_every: 50,
            keep_checkpoints: 2,
            noise_scale: 1.0,
            // The maze task policy skims the walls without it, so close that the shield, which
            // keeps a step's margin against an adversary, stops it (docs/deviations.md).
            action_noise: match (role, env) {
                (Role::Task, EnvKind::Maze) => 0.3,
                _ => 0.0,
            },
            exploring_starts: match (role, env) {
                (Role::Task, EnvKind::Maze) => 0.3,
                (Role::Task, _) => 0.0,
                (Role::Adversary, _) => 0.5,
            },
            exploring_region: sim::ExploringRegion::Resets,
            critic_entropy: role == Role::Task,
            algo: Algo::Sac,
            gradients: Gradients::Fused,
            safe: SafeConfig::for_env(env, Algo::Sac),
        }
    }

    /// A baseline's defaults: our task policy's SAC settings for `env` (so that every baseline
    /// differs from the paper's SAC curve, the unshielded task policy, only by its constraint
    /// mechanism) and Recovery RL's per-environment constraint flags (spec §9). Recovery RL's own SAC
    /// settings (lr 3e-4, fixed alpha 0.2, two layers of 256, one update per step, 400 episodes)
    /// are one `--config` away; with them plain SAC on nav1 crashed in every episode within six
    /// steps (400 episodes seed 123456), which would make every comparison moot.
    pub fn baseline_defaults(env: EnvKind, algo: Algo) -> Self {
        Self { algo, safe: SafeConfig::for_env(env, algo), ..Self::paper_defaults(env, Role::Task) }
    }

    /// A baseline's configuration: [`Self::baseline_defaults`], then the file, then `--set`.
    pub fn resolve_baseline(env: EnvKind, algo: Algo, file: Option<&str>, overrides: &[String]) -> Result<Self> {
        let config: Self =
            resolve_layers_with(&Self::baseline_defaults(env, algo), &Self::unwritten(), file, overrides)?;
        config.validate()?;
        Ok(config)
    }

    /// Resolve defaults, then a TOML file, then `key=value` overrides (later wins).
    pub fn resolve(env: impl Into<EnvName>, role: Role, file: Option<&str>, overrides: &[String]) -> Result<Self> {
        let config: Self = resolve_layers_with(&Self::defaults(env, role), &Self::unwritten(), file, overrides)?;
        config.validate()?;
        Ok(config)
    }

    /// Keys not written at their default value, which `--set` and files may still set.
    fn unwritten() -> [(&'static str, toml::Value); 1] {
        [("action_noise", toml::Value::Float(0.0))]
    }

    /// Reject values no run can use.
    pub fn validate(&self) -> Result<()> {
        let bad = |key: &str, why: &str| Err(Error::Config(format!("`{key}`: {why}")));
        if self.hidden == 0 || self.hidden_layers == 0 {
            return bad("hidden", "networks need at least one hidden layer of width >= 1");
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return bad("lr", "must be positive");
        }
        if self.batch_size == 0 {
            return bad("batch_size", "must be at least 1");
        }
        if !(0.0..1.0).contains(&self.gamma) {
            return bad("gamma", "must be in [0, 1)");
        }
        if !(0.0..=1.0).contains(&self.tau) {
            return bad("tau", "must be in [0, 1]");
        }
        if !(self.alpha > 0.0 && self.alpha.is_finite()) {
            return bad("alpha", "must be positive");
        }
        if self.replay_capacity < self.batch_size {
            return bad("replay_capacity", "must hold at least one batch");
        }
        if self.eval_every == 0 || self.checkpoint_every == 0 || self.keep_checkpoints == 0 {
            return bad("eval_every/checkpoint_every/keep_checkpoints", "must be at least 1");
        }
        if !(0.0..=1.0).contains(&self.exploring_starts) {
            return bad("exploring_starts", "must be in [0, 1]");
        }
        if !(self.action_noise >= 0.0 && self.action_noise.is_finite()) {
            return bad("action_noise", "must be a finite standard deviation >= 0");
        }
        if self.horizon == 0 {
            return bad("horizon", "must be at least 1");
        }
        if self.algo != Algo::Sac && self.role != Role::Task {
            return bad("algo", "the baselines are task policies (role = task)");
        }
        match &self.env {
            EnvName::Paper(_) => {
                if self.obs_dim != 2 {
                    return bad("obs_dim", "the paper's environments have 2 observations");
                }
                if !self.gym_imports.is_empty() {
                    return bad("gym_imports", "only a Gymnasium environment (gym:ENV_ID) imports Python files");
                }
            }
            EnvName::Gym(_) => {
                if self.algo != Algo::Sac {
                    return bad("algo", "the baselines run in the paper's environments (nav1, nav2, maze)");
                }
                if self.exploring_starts != 0.0 {
                    return bad("exploring_starts", "a Gymnasium environment starts only from its own reset");
                }
                if self.action_noise != 0.0 {
                    return bad("action_noise", "applies in the paper's environments (nav1, nav2, maze)");
                }
                if self.violation != Violation::Terminal {
                    return bad("violation", "a cost does not end a Gymnasium episode: only `terminal` applies");
                }
            }
        }
        self.safe.validate()?;
        self.dynamics().validate()?;
        Ok(())
    }

    /// The paper environment, or a configuration error saying that `what` runs only there.
    pub fn paper_env(&self, what: &str) -> Result<EnvKind> {
        paper_env(&self.env, what)
    }

    /// The training dynamics.
    pub fn dynamics(&self) -> Dynamics {
        Dynamics { noise_scale: self.noise_scale, ..Dynamics::default() }
    }

    /// The resolved configuration as TOML text (what `config.toml` holds).
    pub fn to_toml(&self) -> Result<String> {
        toml::to_string(self).map_err(|e| Error::Internal(format!("serialising the configuration: {e}")))
    }

    /// [`shared_model::Provenance::config_digest_of`] [`Self::to_toml`]: the digest recorded with models.
    pub fn digest(&self) -> Result<u64> {
        Ok(shared_model::Provenance::config_digest_of(self.to_toml()?.as_bytes()))
    }
}

/// `env`'s paper environment, or a configuration error saying that `what` runs only in those.
pub fn paper_env(env: &EnvName, what: &str) -> Result<EnvKind> {
    env.paper().ok_or_else(|| {
        Error::Config(format!("{what} runs in the paper's environments (nav1, nav2, maze), not in {env}"))
    })
}

/// Layer a TOML file and then `key=value` overrides over `defaults` (any flat configuration
/// table: the training and safety configurations share this). Unknown keys and ill-typed values
/// are errors naming the key; the caller validates the result.
pub fn resolve_layers<T: Serialize + serde::de::DeserializeOwned>(
    defaults: &T,
    file: Option<&str>,
    overrides: &[String],
) -> Result<T> {
    resolve_layers_with(defaults, &[], file, overrides)
}

/// [`resolve_layers`] where `unwritten` names keys a configuration leaves out of its file at
/// their default (so that older run directories stay what they were), with that default: they
/// can be set all the same.
fn resolve_layers_with<T: Serialize + serde::de::DeserializeOwned>(
    defaults: &T,
    unwritten: &[(&str, toml::Value)],
    file: Option<&str>,
    overrides: &[String],
) -> Result<T> {
    let mut table = toml::Table::try_from(defaults).map_err(|e| Error::Config(e.to_string()))?;
    for (key, value) in unwritten {
        table.entry(key.to_string()).or_insert_with(|| value.clone());
    }
    if let Some(text) = file {
        let from_file: toml::Table = toml::from_str(text).map_err(|e| Error::Config(e.to_string()))?;
        for (key, value) in from_file {
            set_key(&mut table, &key, value)?;
        }
    }
    for item in overrides {
        let (key, raw) =
            item.split_once('=').ok_or_else(|| Error::Config(format!("`--set {item}`: expected key=value")))?;
        set_key(&mut table, key.trim(), parse_value(raw.trim()))?;
    }
    table.try_into().map_err(|e: toml::de::Error| Error::Config(e.message().to_string()))
}

fn set_key(table: &mut toml::Table, key: &str, value: toml::Value) -> Result<()> {
    set_at(table, "", key, value)
}

/// Set `key` (dotted for nested tables: `safe.eps_safe`) below `path`; a table value merges key
/// by key, so a `[safe]` section in a file overrides only what it names.
fn set_at(table: &mut toml::Table, path: &str, key: &str, value: toml::Value) -> Result<()> {
    let full = |k: &str| if path.is_empty() { k.to_string() } else { format!("{path}.{k}") };
    let unknown = |table: &toml::Table, k: &str| {
        let mut known: Vec<&str> = table.keys().map(String::as_str).collect();
        known.sort_unstable();
        Error::Config(format!("unknown key `{}` (known keys: {})", full(k), known.join(", ")))
    };
    if let Some((head, rest)) = key.split_once('.') {
        return match table.get_mut(head) {
            Some(toml::Value::Table(inner)) => set_at(inner, &full(head), rest, value),
            _ => Err(unknown(table, head)),
        };
    }
    if !table.contains_key(key) {
        return Err(unknown(table, key));
    }
    let value = match (table.get_mut(key), value) {
        (Some(toml::Value::Table(existing)), toml::Value::Table(new)) => {
            for (k, v) in new {
                set_at(existing, &full(key), &k, v)?;
            }
            return Ok(());
        }
        // Integers are accepted where floats are expected (`lr=1` means 1.0).
        (Some(toml::Value::Float(_)), toml::Value::Integer(i)) => toml::Value::Float(i as f64),
        (_, v) => v,
    };
    if std::mem::discriminant(&table[key]) != std::mem::discriminant(&value) {
        return Err(Error::Config(format!("`{}`: expected {}, got `{value}`", full(key), type_name(&table[key]))));
    }
    table.insert(key.to_string(), value);
    Ok(())
}

fn type_name(v: &toml::Value) -> &'static str {
    match v {
        toml::Value::String(_) => "a string",
        toml::Value::Integer(_) => "an integer",
        toml::Value::Float(_) => "a number",
        toml::Value::Boolean(_) => "true or false",
        _ => "a table or array",
    }
}

/// A command-line value: TOML syntax when it parses as a TOML value, else a bare string.
fn parse_value(raw: &str) -> toml::Value {
    toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_follow_the_released_arguments() {
        let c = TrainConfig::defaults(EnvKind::Nav2, Role::Task);
        assert_eq!((c.lr, c.batch_size, c.updates_per_episode, c.hidden), (3e-5, 256, 5, 512));
        let c = TrainConfig::defaults(EnvKind::Nav1, Role::Adversary);
        assert_eq!((c.lr, c.batch_size, c.alpha), (3e-4, 128, 0.5));
        assert_eq!(c.violation, Violation::Terminal);
    }

    #[test]
    fn file_then_overrides_win() {
        let c = TrainConfig::resolve(
            EnvKind::Nav1,
            Role::Task,
            Some("lr = 0.001\nhidden = 64\n"),
            &["hidden=32".into(), "lr=1".into()],
        )
        .unwrap();
        assert_eq!((c.lr, c.hidden), (1.0, 32));
        let c = TrainConfig::resolve(EnvKind::Nav1, Role::Task, None, &["log_prob=per_dimension".into()]).unwrap();
        assert_eq!(c.log_prob, LogProb::PerDimension);
    }

    #[test]
    fn errors_name_the_key() {
        let e = TrainConfig::resolve(EnvKind::Nav1, Role::Task, None, &["learning_rate=1".into()]).unwrap_err();
        assert!(e.to_string().contains("unknown key `learning_rate`"), "{e}");
        let e = TrainConfig::resolve(EnvKind::Nav1, Role::Task, Some("hiden = 3"), &[]).unwrap_err();
        assert!(e.to_string().contains("unknown key `hiden`"), "{e}");
        let e = TrainConfig::resolve(EnvKind::Nav1, Role::Task, None, &["hidden=wide".into()]).unwrap_err();
        assert!(e.to_string().contains("`hidden`: expected an integer"), "{e}");
        let e = TrainConfig::resolve(EnvKind::Nav1, Role::Task, None, &["gamma=1.5".into()]).unwrap_err();
        assert!(e.to_string().contains("`gamma`"), "{e}");
        let e = TrainConfig::resolve(EnvKind::Nav1, Role::Task, Some("lr = [1"), &[]).unwrap_err();
        assert!(e.to_string().starts_with("configuration error"), "{e}");
        let e = TrainConfig::resolve(EnvKind::Nav1, Role::Task, None, &["violation=sometimes".into()]).unwrap_err();
        assert!(e.to_string().contains("sometimes"), "{e}");
    }

    #[test]
    fn resolved_config_round_trips_through_toml() {
        let c = TrainConfig::defaults(EnvKind::Maze, Role::Adversary);
        let text = c.to_toml().unwrap();
        let back: TrainConfig = toml::from_str(&text).unwrap();
        assert_eq!(back, c);
    }
}
