//! The training loop behind `host-trainer train`, and the run directory it fills.
//!
//! ## Run directory
//!
//! | file | content |
//! |---|---|
//! | `config.toml` | the resolved configuration (what ran) |
//! | `seed` | the master seed, as text |
//! | `metrics.csv` | one row per episode (return, violations, success, losses, alpha, eval, wall time) |
//! | `checkpoints/ep-NNNNNN/` | `state.safetensors` (weights, targets, Adam moments), `replay.safetensors`, `progress.json` |
//! | `best.safetensors`, `best.json` | actor + critic with the best evaluation score so far |
//!
//! Checkpoints are written into `checkpoints/.tmp-*` and renamed into place, and `best.*` are
//! written as `*.tmp` and renamed, so a kill at any moment leaves a loadable run. `--resume`
//! restores the newest complete checkpoint, truncates `metrics.csv` to it and continues; the
//! continuation is identical to an uninterrupted run (every random stream is restored).
//!
//! ## Schedule (the reference's, spec §3)
//!
//! Stochastic actions in every episode; the sampled (unclipped) action is stored. After episode
//! `n >= train_start`, if the buffer holds more than `updates_per_episode * batch_size`
//! transitions, `updates_per_episode` updates run. Every `eval_every` episodes a deterministic
//! evaluation on a separate environment instance, over fixed starts, scores the policy; the best
//! score (`>=`, as the reference) is kept.

use std::collections::HashMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{Device, Tensor};
use rand::{Rng, RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use sim::policy::{ActMode, Policy};
use sim::runner::EpisodeConfig;
use sim::{Env, EnvKind, StepOutcome, World};

use crate::config::{Role, TrainConfig, Violation};
use crate::rl::replay::{Batch, Replay, Transition};
use crate::rl::sac::{Sac, UpdateStats};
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
    fn observe(&mut self, state: [f64; 2], executed: [f64; 2], constraint: bool, next: [f64; 2]);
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
const EVAL_SEED_BASE: u64 = 1 << 40;

pub(crate) fn rng(seed: u64, stream: u64) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(stream);
    r
}

/// Where a generator is, for checkpoints (`word_pos` as a decimal string: it is a `u128`).
#[derive(Debug, Clone, Serialize, Deserialize)]
struct RngPos {
    stream: u64,
    word_pos: String,
}

impl RngPos {
    fn of(r: &ChaCha8Rng) -> Self {
        Self { stream: r.get_stream(), word_pos: r.get_word_pos().to_string() }
    }

    fn restore(&self, seed: u64) -> Result<ChaCha8Rng> {
        let mut r = rng(seed, self.stream);
        let pos: u128 =
            self.word_pos.parse().map_err(|_| Error::Config(format!("bad RNG position `{}`", self.word_pos)))?;
        r.set_word_pos(pos);
        Ok(r)
    }
}

/// Everything besides tensors that a checkpoint records.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Progress {
    /// Episodes completed.
    episode: usize,
    best_score: Option<f64>,
    explore: RngPos,
    update_noise: RngPos,
    replay_rng: RngPos,
    replay_next: usize,
    replay_len: usize,
    elapsed_s: f64,
}

/// A SAC agent as a `sim` policy (deterministic `tanh(mean)` or a sample), by reference or
/// shared (`Arc<Sac>`, for policies that must be owned, such as an AAA adversary).
pub struct SacPolicy<A>(pub A);

impl<A: std::ops::Deref<Target = Sac>> Policy for SacPolicy<A> {
    fn act(
        &mut self,
        state: &[f64; 2],
        mode: ActMode,
        rng: &mut dyn RngCore,
    ) -> std::result::Result<[f64; 2], sim::AgentError> {
        let eps = match mode {
            ActMode::Deterministic => None,
            ActMode::Sampled => Some(normal_pair(rng)),
        };
        Ok(self.0.act(*state, eps)?)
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

/// Deterministic episodes of `agent` from the fixed evaluation starts `0..episodes`.
pub fn evaluate(agent: &Sac, config: &TrainConfig, episodes: usize) -> Result<EvalReport> {
    let mut env = World::new(config.env, config.dynamics(), config.seed)?;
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
    let n = episodes.max(1) as f64;
    Ok(EvalReport {
        mean_return: ret / n,
        success_rate: success as f64 / n,
        violation_rate: violation as f64 / n,
        episodes,
    })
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
    eval: Option<EvalReport>,
    /// A baseline's `Q_risk` loss and multiplier (empty for plain SAC).
    constraint: Option<ConstraintStats>,
    /// Steps a baseline's recovery policy acted (RRL-MF).
    recovered: usize,
    wall_s: f64,
}

const CSV_HEADER: &str = "episode,return,length,violations,success,critic_loss,actor_loss,alpha,log_prob,eval_return,eval_success_rate,eval_violation_rate,risk_loss,multiplier,recovered_steps,wall_time_s";

impl Row {
    fn csv(&self) -> String {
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
            opt(self.eval.map(|e| e.mean_return)),
            opt(self.eval.map(|e| e.success_rate)),
            opt(self.eval.map(|e| e.violation_rate)),
            opt(constraint.filter(|c| c.risk_loss > 0.0).map(|c| f64::from(c.risk_loss))),
            opt(constraint.and_then(|c| c.multiplier)),
            self.recovered,
            self.wall_s
        )
    }
}

/// Options of one `train` or `train-safety` invocation.
#[derive(Debug, Clone)]
pub struct TrainOptions {
    /// Run directory.
    pub out: PathBuf,
    /// Continue the run in `out`.
    pub resume: bool,
    /// Show a progress bar (only drawn when stderr is a terminal).
    pub progress: bool,
}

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
    crate::keep_freed_memory();
    let out = &options.out;
    let started = Instant::now();
    let device = Device::Cpu;
    let mut agent = Sac::new(config, &mut rng(config.seed, stream::INIT))?;
    let mut constrained = extension(&mut rng(config.seed, stream::SAFE_INIT))?;
    let mut replay = Replay::new(config.replay_capacity);
    let mut explore = rng(config.seed, stream::EXPLORE);
    let mut update_noise = rng(config.seed, stream::UPDATE_NOISE);
    let mut replay_rng = rng(config.seed, stream::REPLAY);
    let mut first_episode = 0;
    let mut best_score: Option<f64> = None;
    let mut elapsed_before = 0.0;

    if options.resume {
        let checkpoint = latest_checkpoint(out)?.ok_or_else(|| Error::RunDir {
            path: out.clone(),
            reason: "no complete checkpoint to resume from".into(),
        })?;
        let progress: Progress = read_json(&checkpoint.join("progress.json"))?;
        let state = candle_core::safetensors::load(checkpoint.join("state.safetensors"), &device)?;
        agent.load_state(&state)?;
        if let Some(c) = constrained.as_mut() {
            c.load_state(&state)?;
        }
        replay = read_replay(&checkpoint, config.replay_capacity, progress.replay_next, progress.replay_len)?;
        explore = progress.explore.restore(config.seed)?;
        update_noise = progress.update_noise.restore(config.seed)?;
        replay_rng = progress.replay_rng.restore(config.seed)?;
        first_episode = progress.episode;
        best_score = progress.best_score;
        elapsed_before = progress.elapsed_s;
        truncate_metrics(&out.join("metrics.csv"), first_episode)?;
    } else {
        create_run_dir(out, &config.to_toml()?, config.seed, CSV_HEADER)?;
        if let Some(c) = constrained.as_mut() {
            let (mut data, mut noise) = (rng(config.seed, stream::OFFLINE), rng(config.seed, stream::OFFLINE_NOISE));
            c.pretrain(config.env, &agent, &mut data, &mut noise, config.batch_size)?;
        }
    }

    let mut metrics = fs::OpenOptions::new()
        .append(true)
        .open(out.join("metrics.csv"))
        .map_err(Error::io(out.join("metrics.csv")))?;
    let mut env = World::new(config.env, config.dynamics(), config.seed)?;
    let prefix = format!("{} {}", config.env, config.role.name());
    let bar = progress_bar(options.progress, config.episodes, first_episode, prefix);
    let mut last_eval = None;
    let mut recent: std::collections::VecDeque<(f64, bool)> = std::collections::VecDeque::new();

    for episode in first_episode..config.episodes {
        let mut env_rng = rng(config.seed ^ episode as u64, stream::ENV_NOISE);
        let mut state = env.reset(&mut env_rng);
        if config.exploring_starts > 0.0 && env_rng.random::<f64>() < config.exploring_starts {
            state = env.exploring_start(&mut env_rng);
            env.set_state(state);
        }
        let mut row = Row { episode, ..Row::default() };
        for _ in 0..config.horizon {
            let (action, stored_action) = match &constrained {
                None => {
                    let a = agent.act(state, Some(normal_pair(&mut explore)))?;
                    (a, a)
                }
                Some(c) => {
                    let choice = c.act(&agent, state, &mut explore)?;
                    row.recovered += usize::from(choice.recovered);
                    (choice.executed, choice.stored)
                }
            };
            let out = env.step(action);
            let (mut reward, mask) = stored_reward_and_mask(config, &env, &out);
            if let Some(c) = constrained.as_mut() {
                reward = c.shape_reward(reward, out.constraint);
                c.observe(state, action, out.constraint, out.next_state);
            }
            replay.push(&Transition {
                state: [state[0] as f32, state[1] as f32],
                action: [stored_action[0] as f32, stored_action[1] as f32],
                reward: reward as f32,
                next_state: [out.next_state[0] as f32, out.next_state[1] as f32],
                mask: mask as f32,
            });
            row.ret += role_reward(config.role, out.reward, out.adv_reward);
            row.length += 1;
            row.violations += usize::from(out.constraint);
            row.success = out.success;
            state = out.next_state;
            if out.done {
                break;
            }
        }

        if episode >= config.train_start && replay.len() > config.updates_per_episode * config.batch_size {
            for _ in 0..config.updates_per_episode {
                let b1 = replay.sample(config.batch_size, &mut replay_rng, &device)?;
                let b2 = replay.sample(config.batch_size, &mut replay_rng, &device)?;
                let e1 = noise(&mut update_noise, config.batch_size.min(replay.len()), &device)?;
                let e2 = noise(&mut update_noise, config.batch_size.min(replay.len()), &device)?;
                match constrained.as_mut() {
                    None => row.stats = agent.update(&b1, &b2, &e1, &e2)?,
                    Some(c) => {
                        let (stats, cs) =
                            c.update(&mut agent, [&b1, &b2], [&e1, &e2], &mut replay_rng, &mut update_noise)?;
                        row.stats = stats;
                        row.constraint = Some(cs);
                    }
                }
                row.updated = true;
            }
        }
        if let Some(c) = constrained.as_mut() {
            c.end_episode(episode);
        }

        let done_episodes = episode + 1;
        if done_episodes % config.eval_every == 0 || done_episodes == config.episodes {
            let report = evaluate(&agent, config, config.eval_episodes)?;
            if best_score.is_none_or(|b| report.mean_return >= b) {
                best_score = Some(report.mean_return);
                save_best(out, &agent, done_episodes, &report)?;
            }
            row.eval = Some(report);
            last_eval = Some(report);
        }
        row.wall_s = elapsed_before + started.elapsed().as_secs_f64();
        writeln!(metrics, "{}", row.csv()).map_err(Error::io(out.join("metrics.csv")))?;

        recent.push_back((row.ret, row.violations > 0));
        if recent.len() > 20 {
            recent.pop_front();
        }
        if let Some(bar) = &bar {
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
            bar.set_message(format!("ret {mean_ret:.1} viol {viol:.0}% alpha {:.3}{eval}", row.stats.alpha));
            bar.inc(1);
        }

        if done_episodes % config.checkpoint_every == 0 || done_episodes == config.episodes {
            let progress = Progress {
                episode: done_episodes,
                best_score,
                explore: RngPos::of(&explore),
                update_noise: RngPos::of(&update_noise),
                replay_rng: RngPos::of(&replay_rng),
                replay_next: replay.to_parts().1,
                replay_len: replay.len(),
                elapsed_s: elapsed_before + started.elapsed().as_secs_f64(),
            };
            metrics.flush().map_err(Error::io(out.join("metrics.csv")))?;
            let json = serde_json::to_string_pretty(&progress)
                .map_err(|e| Error::Internal(format!("serialising the best model record: {e}")))?;
            let mut state = agent.state()?;
            if let Some(c) = &constrained {
                state.extend(c.state()?);
            }
            write_checkpoint(out, config.keep_checkpoints, done_episodes, &state, &replay, &json)?;
        }
    }
    if let Some(bar) = bar {
        bar.finish();
    }
    Ok(TrainSummary {
        out: out.clone(),
        episodes: config.episodes,
        best_score,
        last_eval,
        wall_s: started.elapsed().as_secs_f64(),
    })
}

/// The episode progress bar on stderr (indicatif hides it when stderr is not a terminal).
pub(crate) fn progress_bar(enabled: bool, total: usize, done: usize, prefix: String) -> Option<indicatif::ProgressBar> {
    if !enabled {
        return None;
    }
    let bar = indicatif::ProgressBar::with_draw_target(Some(total as u64), indicatif::ProgressDrawTarget::stderr());
    let style = indicatif::ProgressStyle::with_template(
        "{prefix} [{elapsed_precise}] {bar:30} {pos}/{len} ep (ETA {eta}) {msg}",
    )
    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar());
    bar.set_style(style);
    bar.set_prefix(prefix);
    bar.set_position(done as u64);
    Some(bar)
}

/// Two standard-normal draws (one action's reparameterisation noise).
pub(crate) fn normal_pair(rng: &mut dyn RngCore) -> [f32; 2] {
    [StandardNormal.sample(&mut *rng), StandardNormal.sample(&mut *rng)]
}

/// `[rows, 2]` standard-normal noise from a seeded generator (candle's RNG cannot be seeded).
pub(crate) fn noise(rng: &mut ChaCha8Rng, rows: usize, device: &Device) -> Result<Tensor> {
    let data: Vec<f32> = (0..rows * 2).map(|_| StandardNormal.sample(&mut *rng)).collect();
    Ok(Tensor::from_vec(data, (rows, 2), device)?)
}

/// Start a fresh run directory: refuse one that already holds a run, then write the resolved
/// configuration, the seed and the metrics header (shared by every trainer).
pub(crate) fn create_run_dir(out: &Path, config_toml: &str, seed: u64, csv_header: &str) -> Result<()> {
    if out.join("config.toml").exists() {
        return Err(Error::RunDir {
            path: out.to_path_buf(),
            reason: "already holds a run: pass --resume to continue it, or choose another --out".into(),
        });
    }
    fs::create_dir_all(out.join("checkpoints")).map_err(Error::io(out))?;
    write_atomic(&out.join("config.toml"), config_toml.as_bytes())?;
    write_atomic(&out.join("seed"), format!("{seed}\n").as_bytes())?;
    write_atomic(&out.join("metrics.csv"), format!("{csv_header}\n").as_bytes())
}

/// Write `bytes` to `path` via a temporary file and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    fs::write(&tmp, bytes).map_err(Error::io(&tmp))?;
    fs::rename(&tmp, path).map_err(Error::io(path))
}

pub(crate) fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T> {
    let text = fs::read_to_string(path).map_err(Error::io(path))?;
    serde_json::from_str(&text).map_err(|e| Error::Parse { path: path.to_path_buf(), reason: e.to_string() })
}

fn save_best(out: &Path, agent: &Sac, episode: usize, report: &EvalReport) -> Result<()> {
    let tmp = out.join("best.safetensors.tmp");
    agent.save_model(&tmp)?;
    fs::rename(&tmp, out.join("best.safetensors")).map_err(Error::io(out.join("best.safetensors")))?;
    let json = serde_json::json!({ "episode": episode, "eval": report });
    write_atomic(&out.join("best.json"), json.to_string().as_bytes())
}

fn checkpoint_name(episode: usize) -> String {
    format!("ep-{episode:07}")
}

/// Write checkpoint `ep-{episode}` (tensors, replay rows, progress JSON) atomically and keep
/// the newest `keep`.
pub(crate) fn write_checkpoint(
    out: &Path,
    keep: usize,
    episode: usize,
    state: &std::collections::HashMap<String, Tensor>,
    replay: &Replay,
    progress_json: &str,
) -> Result<()> {
    let dir = out.join("checkpoints");
    let name = checkpoint_name(episode);
    let tmp = dir.join(format!(".tmp-{name}"));
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(Error::io(&tmp))?;
    }
    fs::create_dir_all(&tmp).map_err(Error::io(&tmp))?;
    candle_core::safetensors::save(state, tmp.join("state.safetensors"))?;
    let (rows, _, _) = replay.to_parts();
    let n = rows.len();
    let rows = std::collections::HashMap::from([("rows".to_string(), Tensor::from_vec(rows, n, &Device::Cpu)?)]);
    candle_core::safetensors::save(&rows, tmp.join("replay.safetensors"))?;
    fs::write(tmp.join("progress.json"), progress_json).map_err(Error::io(&tmp))?;
    let final_dir = dir.join(&name);
    if final_dir.exists() {
        fs::remove_dir_all(&final_dir).map_err(Error::io(&final_dir))?;
    }
    fs::rename(&tmp, &final_dir).map_err(Error::io(&final_dir))?;
    let mut all = complete_checkpoints(out)?;
    while all.len() > keep {
        let old = all.remove(0);
        fs::remove_dir_all(&old).map_err(Error::io(&old))?;
    }
    Ok(())
}

/// The replay buffer of a checkpoint directory.
pub(crate) fn read_replay(checkpoint: &Path, capacity: usize, next: usize, len: usize) -> Result<Replay> {
    let tensors = candle_core::safetensors::load(checkpoint.join("replay.safetensors"), &Device::Cpu)?;
    let rows: Vec<f32> = match tensors.get("rows") {
        Some(t) => t.to_vec1()?,
        None => Vec::new(),
    };
    Ok(Replay::from_parts(capacity, rows, next, len))
}

fn complete_checkpoints(out: &Path) -> Result<Vec<PathBuf>> {
    let dir = out.join("checkpoints");
    let mut found: Vec<PathBuf> = match fs::read_dir(&dir) {
        Ok(entries) => entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("ep-"))
                    && p.join("progress.json").exists()
            })
            .collect(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
        Err(e) => {
            return Err(Error::Io { path: dir, source: e });
        }
    };
    found.sort();
    Ok(found)
}

/// The newest complete checkpoint of a run.
pub fn latest_checkpoint(out: &Path) -> Result<Option<PathBuf>> {
    Ok(complete_checkpoints(out)?.pop())
}

/// Drop metrics rows of episodes at or after `episodes` (they are redone on resume).
pub(crate) fn truncate_metrics(path: &Path, episodes: usize) -> Result<()> {
    let text = fs::read_to_string(path).map_err(Error::io(path))?;
    let mut kept = String::new();
    for (i, line) in text.lines().enumerate() {
        if i == 0 {
            kept.push_str(line);
            kept.push('\n');
            continue;
        }
        let episode: Option<usize> = line.split(',').next().and_then(|v| v.parse().ok());
        if episode.is_some_and(|e| e < episodes) {
            kept.push_str(line);
            kept.push('\n');
        }
    }
    write_atomic(path, kept.as_bytes())
}

/// Load a run's resolved configuration.
pub fn load_config(out: &Path) -> Result<TrainConfig> {
    let path = out.join("config.toml");
    let text = fs::read_to_string(&path).map_err(Error::io(&path))?;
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
