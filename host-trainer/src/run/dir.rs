//! A run directory on disk: creation, atomic writes, checkpoints and the metrics file.
//!
//! | file | content |
//! |---|---|
//! | `config.toml` | the resolved configuration (what ran) |
//! | `seed` | the master seed, as text |
//! | `metrics.csv` | one row per episode (the trainer's columns, the last one the wall time) |
//! | `checkpoints/ep-NNNNNNN/` | `state.safetensors` (weights, targets, optimiser moments), `replay.safetensors`, `progress.json` |
//! | `best.safetensors`, `best.json` | the model with the best evaluation so far, and that evaluation |
//!
//! Checkpoints are written into `checkpoints/.tmp-*` and renamed into place, and every other
//! file as `*.tmp` and renamed, so a kill at any moment leaves a loadable run.

use std::fs;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use serde::Deserialize;

use crate::rl::replay::Replay;
use crate::{Error, Result};

/// Start a fresh run directory: refuse one that already holds a run, then write the resolved
/// configuration, the seed and the metrics header (shared by every trainer).
pub fn create_run_dir(out: &Path, config_toml: &str, seed: u64, csv_header: &str) -> Result<()> {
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

/// Remove the file at `path`; a file that is not there is no error.
pub fn remove_if_present(path: &Path) -> Result<()> {
    match fs::remove_file(path) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(Error::io(path)(e)),
        _ => Ok(()),
    }
}

/// Write `bytes` to `path` via a temporary file and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    fs::write(&tmp, bytes).map_err(Error::io(&tmp))?;
    fs::rename(&tmp, path).map_err(Error::io(path))
}

/// A JSON file, with its path in the error.
pub fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T> {
    let text = fs::read_to_string(path).map_err(Error::io(path))?;
    serde_json::from_str(&text).map_err(|e| Error::Parse { path: path.to_path_buf(), reason: e.to_string() })
}

/// A checkpoint's directory name: `ep-` and the episodes completed, zero-padded so that names
/// sort by episode.
pub fn checkpoint_name(episode: usize) -> String {
    format!("ep-{episode:07}")
}

/// Write checkpoint `ep-{episode}` (tensors, replay rows, progress JSON) atomically and keep
/// the newest `keep`.
pub fn write_checkpoint(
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
pub fn read_replay(checkpoint: &Path, capacity: usize, obs_dim: usize, next: usize, len: usize) -> Result<Replay> {
    let tensors = candle_core::safetensors::load(checkpoint.join("replay.safetensors"), &Device::Cpu)?;
    let rows: Vec<f32> = match tensors.get("rows") {
        Some(t) => t.to_vec1()?,
        None => Vec::new(),
    };
    Replay::from_parts(capacity, obs_dim, rows, next, len).map_err(|e| Error::RunDir {
        path: checkpoint.to_path_buf(),
        reason: format!("has a replay buffer that does not fit its progress record: {e}"),
    })
}

/// A run's complete checkpoints (those with a `progress.json`), oldest first.
pub fn complete_checkpoints(out: &Path) -> Result<Vec<PathBuf>> {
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
pub fn truncate_metrics(path: &Path, episodes: usize) -> Result<()> {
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
