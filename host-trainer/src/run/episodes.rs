//! The training-loop skeleton every run shares: `train` (the task policy, the adversary and the
//! baselines, through [`crate::agents::train`]) and `train-safety` ([`crate::agents::safety`]).
//!
//! The skeleton owns what is the same for every run: a fresh run directory or the resume from
//! its newest checkpoint (tensors, replay buffer, best score, the trainer's own progress record,
//! `metrics.csv` truncated to the checkpoint), the per-episode order (one episode, evaluation
//! every `eval_every`, the best model, the metrics row, the progress bar, a checkpoint every
//! `checkpoint_every`), and the summary. A trainer says what an episode, an evaluation, a metrics
//! row and its checkpointed state are ([`Episodes`]).
//!
//! A resumed run continues exactly as the uninterrupted one would: everything a trainer draws
//! from comes back from the checkpoint (or is derived from the episode number).

use std::collections::HashMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{Device, Tensor};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::rl::replay::Replay;
use crate::run::dir::{
    create_run_dir, latest_checkpoint, read_json, read_replay, truncate_metrics, write_atomic, write_checkpoint,
};
use crate::{Error, Result};

/// What one kind of training run does; [`run`] does the rest.
pub trait Episodes {
    /// An evaluation, as `best.json` and the metrics rows record it.
    type Eval: Copy + Serialize + DeserializeOwned;
    /// How evaluations rank for the best model (the later of equal scores wins, as in the
    /// reference).
    type Score: Copy + PartialOrd + Serialize + DeserializeOwned;
    /// The trainer's part of a checkpoint's `progress.json` (generator positions, say), beside
    /// the skeleton's fields.
    type Resume: Serialize + DeserializeOwned;
    /// What one episode reports for its metrics row and the progress bar.
    type Row;

    /// Continue from a checkpoint: its tensors and the trainer's progress record.
    fn restore(&mut self, state: &HashMap<String, Tensor>, resume: Self::Resume) -> Result<()>;
    /// Before the first episode of a fresh run, once its directory exists.
    fn begin(&mut self) -> Result<()>;
    /// Train one episode, its transitions into `replay`.
    fn episode(&mut self, episode: usize, replay: &mut Replay) -> Result<Self::Row>;
    /// Evaluate the current model (`&mut`: a bridged environment is driven to evaluate).
    fn evaluate(&mut self) -> Result<(Self::Eval, Self::Score)>;
    /// Save the current model as the best one, at `path` (safetensors).
    fn save_model(&self, path: &Path) -> Result<()>;
    /// The episode's `metrics.csv` row (its wall-time column from `wall_s`).
    fn csv_row(&self, row: &Self::Row, eval: Option<&Self::Eval>, wall_s: f64) -> Result<String>;
    /// The progress bar's message after an episode.
    fn progress_message(&mut self, row: &Self::Row, last_eval: Option<&Self::Eval>) -> String;
    /// Everything to checkpoint: tensors, and the trainer's progress record.
    fn checkpoint(&self) -> Result<(HashMap<String, Tensor>, Self::Resume)>;
}

/// The schedule and the run directory's fixed contents.
pub struct Schedule<'a> {
    /// Episodes of the whole run.
    pub episodes: usize,
    /// Evaluate every this many episodes (and after the last).
    pub eval_every: usize,
    /// Checkpoint every this many episodes (and after the last).
    pub checkpoint_every: usize,
    /// Checkpoints kept.
    pub keep_checkpoints: usize,
    /// Replay buffer capacity.
    pub replay_capacity: usize,
    /// Observations per transition in the replay buffer.
    pub obs_dim: usize,
    /// The master seed (`seed` file).
    pub seed: u64,
    /// The resolved configuration (`config.toml`).
    pub config_toml: &'a str,
    /// `metrics.csv`'s header.
    pub csv_header: &'a str,
    /// The progress bar's prefix.
    pub label: String,
}

/// Where and how a run goes.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Run directory.
    pub out: PathBuf,
    /// Continue the run in `out`.
    pub resume: bool,
    /// Show a progress bar (only drawn when stderr is a terminal).
    pub progress: bool,
}

/// What a finished run reports.
#[derive(Debug, Clone)]
pub struct Finished<E, S> {
    /// The best evaluation and its score.
    pub best: Option<(E, S)>,
    /// The last evaluation.
    pub last_eval: Option<E>,
    /// Wall time of this invocation, seconds.
    pub wall_s: f64,
}

/// Everything besides tensors that a checkpoint records: the skeleton's fields and the
/// trainer's (flattened into the same JSON object).
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Progress<S, R> {
    /// Episodes completed.
    episode: usize,
    best_score: Option<S>,
    #[serde(flatten)]
    trainer: R,
    replay_next: usize,
    replay_len: usize,
    elapsed_s: f64,
}

/// The part of `best.json` a resume reads back.
#[derive(Deserialize)]
struct BestRecord<E> {
    eval: E,
}

/// Train `trainer` into `options.out` on `schedule`: a fresh run, or the resume of the one there.
pub fn run<T: Episodes>(
    trainer: &mut T,
    schedule: &Schedule<'_>,
    options: &RunOptions,
) -> Result<Finished<T::Eval, T::Score>>
where
    T::Resume: Clone,
{
    crate::keep_freed_memory();
    let out = &options.out;
    let started = Instant::now();
    let mut replay = Replay::with_obs_dim(schedule.replay_capacity, schedule.obs_dim);
    let mut first_episode = 0;
    let mut best: Option<(T::Eval, T::Score)> = None;
    let mut elapsed_before = 0.0;
    if options.resume {
        let checkpoint = latest_checkpoint(out)?.ok_or_else(|| Error::RunDir {
            path: out.clone(),
            reason: "no complete checkpoint to resume from".into(),
        })?;
        let progress: Progress<T::Score, T::Resume> = read_json(&checkpoint.join("progress.json"))?;
        let state = candle_core::safetensors::load(checkpoint.join("state.safetensors"), &Device::Cpu)?;
        trainer.restore(&state, progress.trainer)?;
        replay = read_replay(
            &checkpoint,
            schedule.replay_capacity,
            schedule.obs_dim,
            progress.replay_next,
            progress.replay_len,
        )?;
        first_episode = progress.episode;
        elapsed_before = progress.elapsed_s;
        if let Some(score) = progress.best_score {
            let record: BestRecord<T::Eval> = read_json(&out.join("best.json"))?;
            best = Some((record.eval, score));
        }
        truncate_metrics(&out.join("metrics.csv"), first_episode)?;
    } else {
        create_run_dir(out, schedule.config_toml, schedule.seed, schedule.csv_header)?;
        trainer.begin()?;
    }

    let metrics_path = out.join("metrics.csv");
    let mut metrics = fs::OpenOptions::new().append(true).open(&metrics_path).map_err(Error::io(&metrics_path))?;
    let bar = progress_bar(options.progress, schedule.episodes, first_episode, schedule.label.clone());
    let mut last_eval = None;
    let mut last_checkpoint = (first_episode > 0).then_some(first_episode);
    for episode in first_episode..schedule.episodes {
        let interrupted =
            |e: Error| Error::Interrupted { run: out.clone(), episode, last_checkpoint, source: Box::new(e) };
        let row = trainer.episode(episode, &mut replay).map_err(interrupted)?;
        let done_episodes = episode + 1;
        let mut eval = None;
        if done_episodes % schedule.eval_every == 0 || done_episodes == schedule.episodes {
            let (report, score) = trainer.evaluate().map_err(interrupted)?;
            if best.as_ref().is_none_or(|(_, b)| score >= *b) {
                best = Some((report, score));
                save_best(trainer, out, done_episodes, &report)?;
            }
            eval = Some(report);
            last_eval = Some(report);
        }
        let wall_s = elapsed_before + started.elapsed().as_secs_f64();
        writeln!(metrics, "{}", trainer.csv_row(&row, eval.as_ref(), wall_s)?).map_err(Error::io(&metrics_path))?;
        if let Some(bar) = &bar {
            bar.set_message(trainer.progress_message(&row, last_eval.as_ref()));
            bar.inc(1);
        }
        if done_episodes % schedule.checkpoint_every == 0 || done_episodes == schedule.episodes {
            metrics.flush().map_err(Error::io(&metrics_path))?;
            let (state, resume) = trainer.checkpoint()?;
            let progress = Progress {
                episode: done_episodes,
                best_score: best.as_ref().map(|(_, s)| *s),
                trainer: resume,
                replay_next: replay.to_parts().1,
                replay_len: replay.len(),
                elapsed_s: elapsed_before + started.elapsed().as_secs_f64(),
            };
            let json = serde_json::to_string_pretty(&progress)
                .map_err(|e| Error::Internal(format!("serialising a checkpoint's progress record: {e}")))?;
            write_checkpoint(out, schedule.keep_checkpoints, done_episodes, &state, &replay, &json)?;
            last_checkpoint = Some(done_episodes);
        }
    }
    if let Some(bar) = bar {
        bar.finish();
    }
    Ok(Finished { best, last_eval, wall_s: started.elapsed().as_secs_f64() })
}

/// `best.safetensors` and `best.json`, each written aside and renamed into place.
fn save_best<T: Episodes>(trainer: &T, out: &Path, episode: usize, eval: &T::Eval) -> Result<()> {
    let tmp = out.join("best.safetensors.tmp");
    trainer.save_model(&tmp)?;
    fs::rename(&tmp, out.join("best.safetensors")).map_err(Error::io(out.join("best.safetensors")))?;
    let json = serde_json::json!({ "episode": episode, "eval": eval });
    write_atomic(&out.join("best.json"), json.to_string().as_bytes())
}

/// The episode progress bar on stderr (indicatif hides it when stderr is not a terminal).
fn progress_bar(enabled: bool, total: usize, done: usize, prefix: String) -> Option<indicatif::ProgressBar> {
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
