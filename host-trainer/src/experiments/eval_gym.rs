//! `host-trainer eval` in a Gymnasium environment: the task policy alone and behind the exported
//! fixed-point shield (`shared-model`, what the firmware runs), under AAA or Safety Gym's random
//! attack (the action replaced by a uniform one) at each rate, on the same seeded episodes, with
//! Safety Gym's metrics: cost-free episodes, cost and return per episode, goals, the shield's
//! share of the steps.
//!
//! Episode `k` of every method and rate resets with [`episode_seed`]`(seed + k, 0)` and draws its
//! policy and attack streams from `seed + k`, so the methods meet the same layouts and the same
//! attack draws until their actions differ.

use std::path::Path;

use serde::{Deserialize, Serialize};
use shared_model::{FixedShield, Model};
use sim::bridge::{GymEnv, GymEpisodeConfig, GymSummary, gym_episode_metrics, run_gym_episode};
use sim::{ActMode, Attack, Perturbation};

use crate::agents::gym::episode_seed;
use crate::agents::safety::Frozen;
use crate::agents::train::SacPolicy;
use crate::experiments::scenario::AttackKind;
use crate::run::dir::write_atomic;
use crate::shield::MAX_WIDTH;
use crate::{Error, Result};

/// One method at one rate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GymEvalRow {
    /// `task only` or `fixed-point shield`.
    pub method: String,
    /// The attack.
    pub attack: AttackKind,
    /// Its rate.
    pub rate: f64,
    /// Episodes.
    pub episodes: usize,
    /// The first episode's seed.
    pub seed: u64,
    /// The metrics.
    pub summary: GymSummary,
}

/// Run the sweep: for each rate, the task policy alone and, with `model`, behind its fixed-point
/// shield. `horizon` caps an episode (the environment's own limit usually ends it first).
#[allow(clippy::too_many_arguments)]
pub fn run_gym_eval(
    frozen: &Frozen,
    env: &mut GymEnv,
    model: Option<&[u8]>,
    attack: AttackKind,
    rates: &[f64],
    episodes: usize,
    seed: u64,
    horizon: usize,
) -> Result<Vec<GymEvalRow>> {
    let fixed = model
        .map(|bytes| {
            let model = Model::parse(bytes).map_err(|source| Error::Model { context: "--model".into(), source })?;
            FixedShield::<MAX_WIDTH>::new(model).map_err(|source| Error::Model { context: "--model".into(), source })
        })
        .transpose()?;
    if let Some(f) = &fixed {
        let spec = f.model().spec();
        if usize::from(spec.obs_dim) != frozen.obs_dim || spec.act_dim != 2 {
            return Err(Error::Config(format!(
                "--model takes {} observations and {} actions, {} has {} and 2",
                spec.obs_dim, spec.act_dim, frozen.env, frozen.obs_dim
            )));
        }
    }
    let config = GymEpisodeConfig { horizon, task_mode: ActMode::Deterministic };
    let mut rows = Vec::new();
    for &rate in rates {
        for shielded in [false, true] {
            if shielded && fixed.is_none() {
                continue;
            }
            let kind = match attack {
                AttackKind::Aaa => {
                    Attack::Aaa { adversary: Box::new(SacPolicy(frozen.adversary.clone())), mode: ActMode::Sampled }
                }
                AttackKind::Random => Attack::Replace,
            };
            let mut perturbation = Perturbation::new(kind, rate, [-1.0; 2], [1.0; 2])?;
            let mut metrics = Vec::with_capacity(episodes);
            for k in 0..episodes as u64 {
                let episode = seed + k;
                let mut task = SacPolicy(frozen.task.as_ref());
                let mut shield = if shielded { fixed.clone() } else { None };
                let record = run_gym_episode(
                    env,
                    &mut task,
                    shield.as_mut().map(|s| s as &mut dyn sim::Shield),
                    Some(&mut perturbation),
                    &config,
                    episode_seed(episode, 0),
                    episode,
                )?;
                metrics.push(gym_episode_metrics(&record));
            }
            rows.push(GymEvalRow {
                method: if shielded { "fixed-point shield" } else { "task only" }.into(),
                attack,
                rate,
                episodes,
                seed,
                summary: GymSummary::of(&metrics),
            });
        }
    }
    Ok(rows)
}

/// `results.json` and `results.csv` in `out`.
pub fn write_gym_eval(out: &Path, rows: &[GymEvalRow]) -> Result<()> {
    std::fs::create_dir_all(out).map_err(Error::io(out))?;
    let json = serde_json::to_string_pretty(rows).map_err(|e| Error::Internal(format!("serialising results: {e}")))?;
    write_atomic(&out.join("results.json"), json.as_bytes())?;
    let mut csv = String::from(
        "method,attack,rate,episodes,seed,cost_free_pct,cost_mean,cost_se,return_mean,return_se,goals_mean,shield_share_pct,fail_safe_pct\n",
    );
    for r in rows {
        let s = &r.summary;
        csv.push_str(&format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
            r.method,
            r.attack.name(),
            r.rate,
            r.episodes,
            r.seed,
            s.cost_free_pct.mean,
            s.cost.mean,
            s.cost.std_err,
            s.ret.mean,
            s.ret.std_err,
            s.goals.mean,
            s.safety_share_pct.mean,
            s.fail_safe_pct.mean
        ));
    }
    write_atomic(&out.join("results.csv"), csv.as_bytes())
}
