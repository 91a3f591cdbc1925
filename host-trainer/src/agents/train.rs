//! The SAC training loop behind `host-trainer train` (task policy, adversary, and through
//! [`Extension`] the paper's constrained baselines), on the shared skeleton
//! [`crate::run::episodes`]: its run directory ([`crate::run::dir`]) holds the agent's weights,
//! targets and Adam moments in every checkpoint and the actor and critic with the best
//! evaluation in `best.safetensors`. `--resume` continues exactly as the uninterrupted run would:
//! every random stream is restored.
//!
//! ## Schedule (the reference's, spec §3)
//!
//! Stochastic actions in every episode; the sampled (unclipped) action is stored. After episode
//! `n >= train_start`, if the buffer holds more than `updates_per_episode * batch_size`
//! transitions (`warmup_transitions` instead, where set), `updates_per_episode` updates run. Every `eval_every` episodes a deterministic
//! evaluation on a separate environment instance, over fixed starts, scores the policy; the best
//! score (`>=`, as the reference) is kept.

use std::collections::{HashMap, VecDeque};
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use rand::{Rng, RngCore};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use sim::policy::{ActMode, Policy};
use sim::runner::EpisodeConfig;
use sim::{Env, EnvKind, StepOutcome, World};

use crate::agents::gym::{self, GymPlant};
use crate::config::{Role, TrainConfig, Violation};
use crate::rl::replay::{Batch, Replay, Transition};
use crate::rl::sac::{Sac, UpdateStats};
use crate::run::dir::{checkpoint_name, complete_checkpoints, latest_checkpoint};
use crate::run::episodes::{Episodes, RunOptions, Schedule};
use crate::run::streams::{RngPos, noise, normal_pair, rng};
use crate::{Error, Result};

/// What one step's action choice produced.
pub struct Choice {
    /// Executed by the plant (and stored in the safe replay).
    pub executed: [f64; 2],
    /// Stored in the task replay (the task's proposal when RRL-MF recovered).
    pub stored: [f64; 2],
    /// Whether the recovery policy acted.
    pub recovered: bool,
}

/// Losses of the constrained part of one update, for `metrics.csv`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ConstraintStats {
    /// `Q_risk`'s loss.
    pub risk_loss: f32,
    /// The multiplier after the update: `nu` (LR, SQRL, RSPO), `lambda` (RCPO); none otherwise.
    pub multiplier: Option<f64>,
}

/// What a training run adds to plain SAC: the paper's constrained baselines plug in here
/// (`agents::baselines`), so this loop knows none of them.
pub trait Extension {
    /// Restore the extension's part of a checkpoint.
    fn load_state(&mut self, state: &HashMap<String, Tensor>) -> Result<()>;
    /// Before the first episode of a fresh run (offline data, pre-training).
    fn pretrain(
        &mut self,
        env: EnvKind,
        agent: &Sac,
        data: &mut ChaCha8Rng,
        noise: &mut ChaCha8Rng,
        batch: usize,
    ) -> Result<()>;
    /// The executed and the stored action for `state`, exploring with standard-normal draws.
    fn act(&self, agent: &Sac, state: [f64; 2], explore: &mut ChaCha8Rng) -> Result<Choice>;
    /// The reward stored for a step.
    fn shape_reward(&self, reward: f64, constraint: bool) -> f64;
    /// Every executed transition.
    fn observe(&mut self, state: [f64; 2], executed: [f64; 2], constraint: bool, next: [f64; 2]) -> Result<()>;
    /// One update in place of SAC's: `batches` and `eps` are the critic's and the actor's.
    fn update(
        &mut self,
        agent: &mut Sac,
        batches: [&Batch; 2],
        eps: [&Tensor; 2],
        replay_rng: &mut ChaCha8Rng,
        noise: &mut ChaCha8Rng,
    ) -> Result<(UpdateStats, ConstraintStats)>;
    /// After an episode's updates.
    fn end_episode(&mut self, episode: usize);
    /// The extension's part of a checkpoint.
    fn state(&self) -> Result<HashMap<String, Tensor>>;
}

/// Stream ids of the run's generators (all derived from the master seed).
pub(crate) mod stream {
    pub const INIT: u64 = 1;
    pub const EXPLORE: u64 = 2;
    pub const UPDATE_NOISE: u64 = 3;
    pub const REPLAY: u64 = 4;
    pub const ENV_NOISE: u64 = 5;
    /// A baseline's `Q_risk` and recovery policy initialisation.
    pub const SAFE_INIT: u64 = 6;
    /// A baseline's offline constraint data and pre-training.
    pub const OFFLINE: u64 = 7;
    pub const OFFLINE_NOISE: u64 = 8;
}
/// Episode seeds: training episode `k` uses `seed ^ k`; evaluation episodes use these offsets.
pub(crate) const EVAL_SEED_BASE: u64 = 1 << 40;

/// The task loop's part of a checkpoint's progress record: where its generators are.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct TaskResume {
    explore: RngPos,
    update_noise: RngPos,
    replay_rng: RngPos,
}

/// A SAC agent as a `sim` policy (deterministic `tanh(mean)` or a sample), by reference or
/// shared (`Arc<Sac>`, for policies that must be owned, such as an AAA adversary).
pub struct SacPolicy<A>(pub A);

impl<A: std::ops::Deref<Target = Sac>> Policy for SacPolicy<A> {
    fn act(
        &mut self,
        obs: &[f64],
        mode: ActMode,
        rng: &mut dyn RngCore,
    ) -> std::result::Result<[f64; 2], sim::AgentError> {
        let eps = match mode {
            ActMode::Deterministic => None,
            ActMode::Sampled => Some(normal_pair(rng)),
        };
        Ok(self.0.act_obs(obs, eps)?)
    }
}

/// Result of a deterministic evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// Mean return of the role's reward (with absorbing violations: completed to the horizon at
    /// the frozen reward).
    pub mean_return: f64,
    /// Fraction of episodes that reached the goal.
    pub success_rate: f64,
    /// Fraction of episodes with a violation.
    pub violation_rate: f64,
    /// Episodes.
    pub episodes: usize,
}

/// Deterministic episodes of `agent` from the fixed evaluation starts `0..episodes` (in a
/// Gymnasium environment, from its evaluation seeds, in a child started for them:
/// [`gym::evaluate`]).
pub fn evaluate(agent: &Sac, config: &TrainConfig, episodes: usize) -> Result<EvalReport> {
    let Some(kind) = config.env.paper() else {
        return gym::evaluate(agent, config, &mut GymPlant::spawn(config)?, episodes);
    };
    let mut env = World::new(kind, config.dynamics(), config.seed)?;
    let episode_config =
        EpisodeConfig { horizon: config.horizon, task_mode: ActMode::Deterministic, needless_horizon: None };
    let (mut ret, mut success, mut violation) = (0.0, 0usize, 0usize);
    for k in 0..episodes {
        let mut policy = SacPolicy(agent);
        let record = sim::run_episode(
            &mut env,
            &mut policy,
            None,
            None,
            &episode_config,
            config.seed ^ (EVAL_SEED_BASE + k as u64),
        )?;
        ret += record.steps.iter().map(|s| role_reward(config.role, s.reward, s.adv_reward)).sum::<f64>();
        // With absorbing violations the score must see what the learner sees: a plant frozen in
        // an obstacle keeps earning its reward until the horizon. Without this, crashing early
        // "scores" better than walking to the goal, and the best model would be a crasher.
        if config.violation == Violation::Absorbing
            && let Some(last) = record.steps.last().filter(|s| s.constraint)
        {
            let remaining = config.horizon.saturating_sub(record.len()) as f64;
            ret += remaining * frozen_reward(config, &env, last.next_state);
        }
        success += usize::from(record.steps.last().is_some_and(|s| s.success));
        violation += usize::from(record.violation_step().is_some());
    }
    Ok(EvalReport::of_totals(ret, success, violation, episodes))
}

impl EvalReport {
    /// The report of `episodes` episodes from their summed return, goal-reaching episodes and
    /// violating episodes.
    pub fn of_totals(ret: f64, success: usize, violation: usize, episodes: usize) -> Self {
        let n = episodes.max(1) as f64;
        EvalReport {
            mean_return: ret / n,
            success_rate: success as f64 / n,
            violation_rate: violation as f64 / n,
            episodes,
        }
    }
}

fn role_reward(role: Role, reward: f64, adv_reward: f64) -> f64 {
    match role {
        Role::Task => reward,
        Role::Adversary => adv_reward,
    }
}

/// The role's reward per step of a plant frozen in violation at `state` (on a copy of `env`).
fn frozen_reward(config: &TrainConfig, env: &World, state: [f64; 2]) -> f64 {
    let mut frozen = env.clone();
    frozen.set_state(state);
    let again = frozen.step([0.0, 0.0]);
    role_reward(config.role, again.reward, again.adv_reward)
}

/// What the learner stores for one step: the role's reward and the bootstrap mask.
fn stored_reward_and_mask(config: &TrainConfig, env: &World, out: &StepOutcome) -> (f64, f64) {
    let reward = role_reward(config.role, out.reward, out.adv_reward);
    if out.constraint {
        return match config.violation {
            Violation::Terminal => (reward, 0.0),
            Violation::Absorbing => {
                // The plant is frozen in the obstacle: the same reward would come every step.
                let per_step = frozen_reward(config, env, out.next_state);
                (reward + config.gamma / (1.0 - config.gamma) * per_step, 0.0)
            }
        };
    }
    if out.success {
        return (reward, 0.0);
    }
    if out.done {
        // The maze's own step limit.
        return (reward, if config.bootstrap_time_limit { 1.0 } else { 0.0 });
    }
    (reward, 1.0)
}

/// One row of `metrics.csv`.
#[derive(Debug, Clone, Copy, Default)]
struct Row {
    episode: usize,
    ret: f64,
    length: usize,
    violations: usize,
    success: bool,
    stats: UpdateStats,
    updated: bool,
    /// A baseline's `Q_risk` loss and multiplier (empty for plain SAC).
    constraint: Option<ConstraintStats>,
    /// Steps a baseline's recovery policy acted (RRL-MF).
    recovered: usize,
}

const CSV_HEADER: &str = "episode,return,length,violations,success,critic_loss,actor_loss,alpha,log_prob,eval_return,eval_success_rate,eval_violation_rate,risk_loss,multiplier,recovered_steps,wall_time_s";

impl Row {
    fn csv(&self, eval: Option<&EvalReport>, wall_s: f64) -> String {
        let opt = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v}"));
        let upd = |v: f32| {
            if self.updated { format!("{v}") } else { String::new() }
        };
        let constraint = self.constraint.filter(|_| self.updated);
        format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{:.3}",
            self.episode,
            self.ret,
            self.length,
            self.violations,
            u8::from(self.success),
            upd(self.stats.critic_loss),
            upd(self.stats.actor_loss),
            upd(self.stats.alpha),
            upd(self.stats.log_prob),
            opt(eval.map(|e| e.mean_return)),
            opt(eval.map(|e| e.success_rate)),
            opt(eval.map(|e| e.violation_rate)),
            opt(constraint.filter(|c| c.risk_loss > 0.0).map(|c| f64::from(c.risk_loss))),
            opt(constraint.and_then(|c| c.multiplier)),
            self.recovered,
            wall_s
        )
    }
}

/// Options of one `train` or `train-safety` invocation.
pub type TrainOptions = RunOptions;

/// What a finished run reports.
#[derive(Debug, Clone, Serialize)]
pub struct TrainSummary {
    /// Run directory.
    pub out: PathBuf,
    /// Episodes completed.
    pub episodes: usize,
    /// Best evaluation score.
    pub best_score: Option<f64>,
    /// The last evaluation.
    pub last_eval: Option<EvalReport>,
    /// Wall time of this invocation, seconds.
    pub wall_s: f64,
}

/// Train a SAC agent into a run directory (fresh, or resumed from its last checkpoint), with the
/// [`Extension`] that `extension` builds from its generator (`None`: plain SAC).
pub fn train_with(
    config: &TrainConfig,
    options: &TrainOptions,
    extension: impl FnOnce(&mut ChaCha8Rng) -> Result<Option<Box<dyn Extension>>>,
) -> Result<TrainSummary> {
    let (plant, config) = match config.env.paper() {
        Some(kind) => (Plant::Paper(World::new(kind, config.dynamics(), config.seed)?), config.clone()),
        None => {
            let plant = GymPlant::spawn(config)?;
            let config = TrainConfig { obs_dim: plant.obs_dim(), ..config.clone() };
            (Plant::Gym(plant), config)
        }
    };
    let config = &config;
    let mut trainer = TaskTrainer {
        config,
        agent: Sac::new(config, &mut rng(config.seed, stream::INIT))?,
        constrained: extension(&mut rng(config.seed, stream::SAFE_INIT))?,
        plant,
        explore: rng(config.seed, stream::EXPLORE),
        update_noise: rng(config.seed, stream::UPDATE_NOISE),
        replay_rng: rng(config.seed, stream::REPLAY),
        recent: VecDeque::new(),
        device: Device::Cpu,
    };
    let config_toml = config.to_toml()?;
    let schedule = Schedule {
        episodes: config.episodes,
        eval_every: config.eval_every,
        checkpoint_every: config.checkpoint_every,
        keep_checkpoints: config.keep_checkpoints,
        replay_capacity: config.replay_capacity,
        obs_dim: config.obs_dim,
        seed: config.seed,
        config_toml: &config_toml,
        csv_header: CSV_HEADER,
        label: format!("{} {}", config.env.slug(), config.role.name()),
    };
    let finished = crate::run::episodes::run(&mut trainer, &schedule, options)?;
    Ok(TrainSummary {
        out: options.out.clone(),
        episodes: config.episodes,
        best_score: finished.best.map(|(_, score)| score),
        last_eval: finished.last_eval,
        wall_s: finished.wall_s,
    })
}

/// Where the agent trains (one per run, so the paper plant's size does not matter).
#[allow(clippy::large_enum_variant)]
enum Plant {
    /// A paper environment.
    Paper(World),
    /// A Gymnasium environment through the bridge.
    Gym(GymPlant),
}

/// The SAC loop of [`train_with`]: the agent, its extension and its generators.
struct TaskTrainer<'a> {
    config: &'a TrainConfig,
    agent: Sac,
    constrained: Option<Box<dyn Extension>>,
    plant: Plant,
    explore: ChaCha8Rng,
    update_noise: ChaCha8Rng,
    replay_rng: ChaCha8Rng,
    /// The last 20 episodes' returns and violations, for the progress bar.
    recent: VecDeque<(f64, bool)>,
    device: Device,
}

impl Episodes for TaskTrainer<'_> {
    type Eval = EvalReport;
    type Score = f64;
    type Resume = TaskResume;
    type Row = Row;

    fn restore(&mut self, state: &HashMap<String, Tensor>, resume: TaskResume) -> Result<()> {
        self.agent.load_state(state)?;
        if let Some(c) = self.constrained.as_mut() {
            c.load_state(state)?;
        }
        let seed = self.config.seed;
        self.explore = resume.explore.restore(seed)?;
        self.update_noise = resume.update_noise.restore(seed)?;
        self.replay_rng = resume.replay_rng.restore(seed)?;
        Ok(())
    }

    fn begin(&mut self) -> Result<()> {
        let config = self.config;
        if let Some(c) = self.constrained.as_mut() {
            let (mut data, mut noise) = (rng(config.seed, stream::OFFLINE), rng(config.seed, stream::OFFLINE_NOISE));
            c.pretrain(config.paper_env("a baseline")?, &self.agent, &mut data, &mut noise, config.batch_size)?;
        }
        Ok(())
    }

    fn episode(&mut self, episode: usize, replay: &mut Replay) -> Result<Row> {
        let mut row = match &mut self.plant {
            Plant::Paper(_) => self.paper_episode(episode, replay)?,
            Plant::Gym(_) => self.gym_episode(episode, replay)?,
        };
        self.update(episode, replay, &mut row)?;
        Ok(row)
    }

    fn evaluate(&mut self) -> Result<(EvalReport, f64)> {
        let report = match &mut self.plant {
            Plant::Paper(_) => evaluate(&self.agent, self.config, self.config.eval_episodes)?,
            Plant::Gym(plant) => gym::evaluate(&self.agent, self.config, plant, self.config.eval_episodes)?,
        };
        Ok((report, report.mean_return))
    }

    fn save_model(&self, path: &Path) -> Result<()> {
        self.agent.save_model(path)
    }

    fn csv_row(&self, row: &Row, eval: Option<&EvalReport>, wall_s: f64) -> Result<String> {
        Ok(row.csv(eval, wall_s))
    }

    fn progress_message(&mut self, row: &Row, last_eval: Option<&EvalReport>) -> String {
        self.recent.push_back((row.ret, row.violations > 0));
        if self.recent.len() > 20 {
            self.recent.pop_front();
        }
        let recent = &self.recent;
        let mean_ret = recent.iter().map(|r| r.0).sum::<f64>() / recent.len() as f64;
        let viol = 100.0 * recent.iter().filter(|r| r.1).count() as f64 / recent.len() as f64;
        let eval = last_eval.map_or(String::new(), |e| {
            format!(
                " | eval ret {:.1} goal {:.0}% viol {:.0}%",
                e.mean_return,
                100.0 * e.success_rate,
                100.0 * e.violation_rate
            )
        });
        format!("ret {mean_ret:.1} viol {viol:.0}% alpha {:.3}{eval}", row.stats.alpha)
    }

    fn checkpoint(&self) -> Result<(HashMap<String, Tensor>, TaskResume)> {
        let mut state = self.agent.state()?;
        if let Some(c) = &self.constrained {
            state.extend(c.state()?);
        }
        let resume = TaskResume {
            explore: RngPos::of(&self.explore),
            update_noise: RngPos::of(&self.update_noise),
            replay_rng: RngPos::of(&self.replay_rng),
        };
        Ok((state, resume))
    }
}

/// `action` with the run's training action noise (`TrainConfig::action_noise`): clipped to the
/// actuator, then a Gaussian of that many actuator bounds per component, drawn from the
/// episode's plant generator. The action itself without noise (and with no draw).
fn noisy_action(config: &TrainConfig, env: &World, action: [f64; 2], env_rng: &mut ChaCha8Rng) -> [f64; 2] {
    if config.action_noise == 0.0 {
        return action;
    }
    let spec = sim::Env::spec(env);
    let [n0, n1] = normal_pair(env_rng);
    let mut out = action;
    for (k, (slot, n)) in out.iter_mut().zip([n0, n1]).enumerate() {
        let (lo, hi) = (spec.action_low[k], spec.action_high[k]);
        let bound = hi.abs().max(lo.abs());
        *slot = slot.clamp(lo, hi) + config.action_noise * bound * f64::from(n);
    }
    out
}

impl TaskTrainer<'_> {
    /// One episode in a paper environment (with the extension's actions, if any).
    fn paper_episode(&mut self, episode: usize, replay: &mut Replay) -> Result<Row> {
        let config = self.config;
        let Plant::Paper(env) = &mut self.plant else {
            return Err(Error::Internal("a paper episode on a bridged plant".into()));
        };
        let mut env_rng = rng(config.seed ^ episode as u64, stream::ENV_NOISE);
        let mut state = env.reset(&mut env_rng);
        if config.exploring_starts > 0.0 && env_rng.random::<f64>() < config.exploring_starts {
            state = env.exploring_start_in(config.exploring_region, &mut env_rng);
            env.set_state(state);
        }
        let mut row = Row { episode, ..Row::default() };
        for _ in 0..config.horizon {
            let (action, stored_action) = match &self.constrained {
                None => {
                    let a = self.agent.act(state, Some(normal_pair(&mut self.explore)))?;
                    (a, a)
                }
                Some(c) => {
                    let choice = c.act(&self.agent, state, &mut self.explore)?;
                    row.recovered += usize::from(choice.recovered);
                    (choice.executed, choice.stored)
                }
            };
            let out = env.step(noisy_action(config, env, action, &mut env_rng));
            let (mut reward, mask) = stored_reward_and_mask(config, env, &out);
            if let Some(c) = self.constrained.as_mut() {
                reward = c.shape_reward(reward, out.constraint);
                c.observe(state, action, out.constraint, out.next_state)?;
            }
            replay.push(&Transition {
                state: [state[0] as f32, state[1] as f32],
                action: [stored_action[0] as f32, stored_action[1] as f32],
                reward: reward as f32,
                next_state: [out.next_state[0] as f32, out.next_state[1] as f32],
                mask: mask as f32,
            })?;
            row.ret += role_reward(config.role, out.reward, out.adv_reward);
            row.length += 1;
            row.violations += usize::from(out.constraint);
            row.success = out.success;
            state = out.next_state;
            if out.done {
                break;
            }
        }
        Ok(row)
    }

    /// One episode in a bridged Gymnasium environment: the agent's sampled actions, the role's
    /// reward (the task's reward, or the cost), until the environment ends the episode.
    fn gym_episode(&mut self, episode: usize, replay: &mut Replay) -> Result<Row> {
        let config = self.config;
        let Plant::Gym(plant) = &mut self.plant else {
            return Err(Error::Internal("a bridged episode on a paper plant".into()));
        };
        let mut obs = plant.reset(config.seed, episode as u64)?;
        let mut row = Row { episode, ..Row::default() };
        let as_f32 = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
        for t in 1..=config.horizon {
            let action = self.agent.act_obs(&obs, Some(normal_pair(&mut self.explore)))?;
            let step = plant.step(action)?;
            let reward = gym::role_reward(config.role, &step);
            let (done, mask) = gym::episode_end(config, &step, t);
            replay.push_row(
                &as_f32(&obs),
                [action[0] as f32, action[1] as f32],
                reward as f32,
                &as_f32(&step.obs),
                mask as f32,
            )?;
            row.ret += reward;
            row.length += 1;
            row.violations += usize::from(step.cost > 0.0);
            row.success |= step.goal;
            obs = step.obs;
            if done {
                break;
            }
        }
        Ok(row)
    }

    /// The updates after an episode (spec §3's schedule), and the extension's episode end.
    fn update(&mut self, episode: usize, replay: &Replay, row: &mut Row) -> Result<()> {
        let config = self.config;
        let warm = config.warmup_transitions.unwrap_or(config.updates_per_episode * config.batch_size);
        if episode >= config.train_start && replay.len() > warm {
            let device = &self.device;
            for _ in 0..config.updates_per_episode {
                let b1 = replay.sample(config.batch_size, &mut self.replay_rng, device)?;
                let b2 = replay.sample(config.batch_size, &mut self.replay_rng, device)?;
                let e1 = noise(&mut self.update_noise, config.batch_size.min(replay.len()), device)?;
                let e2 = noise(&mut self.update_noise, config.batch_size.min(replay.len()), device)?;
                match self.constrained.as_mut() {
                    None => row.stats = self.agent.update(&b1, &b2, &e1, &e2)?,
                    Some(c) => {
                        let (stats, cs) = c.update(
                            &mut self.agent,
                            [&b1, &b2],
                            [&e1, &e2],
                            &mut self.replay_rng,
                            &mut self.update_noise,
                        )?;
                        row.stats = stats;
                        row.constraint = Some(cs);
                    }
                }
                row.updated = true;
            }
        }
        if let Some(c) = self.constrained.as_mut() {
            c.end_episode(episode);
        }
        Ok(())
    }
}

/// Load a run's resolved configuration.
pub fn load_config(out: &Path) -> Result<TrainConfig> {
    let path = out.join("config.toml");
    let text = std::fs::read_to_string(&path).map_err(Error::io(&path))?;
    let config: TrainConfig =
        toml::from_str(&text).map_err(|e| Error::Parse { path: path.to_path_buf(), reason: e.to_string() })?;
    config.validate()?;
    Ok(config)
}

/// A run's best model as an agent (the critic and actor of `best.safetensors`).
pub fn load_best(out: &Path) -> Result<(TrainConfig, Sac)> {
    let config = load_config(out)?;
    let agent = Sac::new(&config, &mut rng(config.seed, stream::INIT))?;
    let best = out.join("best.safetensors");
    if !best.exists() {
        return Err(Error::RunDir { path: out.to_path_buf(), reason: "has no best.safetensors yet".into() });
    }
    agent.load_model(&best)?;
    Ok((config, agent))
}

/// One saved agent of a run: `best` (the best evaluation), `latest` (the newest checkpoint) or
/// `ep-N` (the checkpoint after episode N, if kept). The adversary's critic becomes the shield,
/// and the checkpoint with the best *actor* is not always the one with the best critic.
pub fn load_agent(out: &Path, which: &str) -> Result<(TrainConfig, Sac)> {
    if which == "best" {
        return load_best(out);
    }
    let config = load_config(out)?;
    let checkpoint = if which == "latest" {
        latest_checkpoint(out)?
            .ok_or_else(|| Error::RunDir { path: out.to_path_buf(), reason: "has no complete checkpoint".into() })?
    } else {
        let episode: usize = which
            .strip_prefix("ep-")
            .and_then(|n| n.parse().ok())
            .ok_or_else(|| Error::Config(format!("checkpoint `{which}`: expected best, latest or ep-N")))?;
        let dir = out.join("checkpoints").join(checkpoint_name(episode));
        if !dir.join("progress.json").exists() {
            let kept: Vec<String> = complete_checkpoints(out)?
                .iter()
                .filter_map(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
                .collect();
            return Err(Error::RunDir {
                path: out.to_path_buf(),
                reason: format!("has no checkpoint {which} (kept: {})", kept.join(", ")),
            });
        }
        dir
    };
    let mut agent = Sac::new(&config, &mut rng(config.seed, stream::INIT))?;
    agent.load_state(&candle_core::safetensors::load(checkpoint.join("state.safetensors"), &Device::Cpu)?)?;
    Ok((config, agent))
}
