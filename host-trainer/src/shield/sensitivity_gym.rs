//! `host-trainer sensitivity` for a safety run in a Gymnasium environment: the threshold sweep of
//! the paper-size float shield under AAA, through the bridge, with Safety Gym's metrics.
//!
//! **The choice** (a deviation from the paper environments' rule, which keeps Safety% of
//! episodes that a violation ends): a cost does not end a Safety Gym episode, and its users read
//! the cost per episode, so a threshold is eligible when its worst attacked rate's mean cost per
//! episode is within `tolerance` of the best threshold's; among the eligible, the one whose
//! unperturbed agent (rate 0) reaches the most goals, then the largest.

use std::path::Path;

use serde::{Deserialize, Serialize};
use shared_model::EnvId;
use sim::bridge::{GymEnv, GymEpisodeConfig, GymSummary, gym_episode_metrics, run_gym_episode};
use sim::{ActMode, Attack, EnvName, Perturbation};

use super::{MAX_WIDTH, float_networks_for, open_gym_spec};
use crate::agents::gym::episode_seed;
use crate::agents::safety::{Frozen, SafetyAgent, SafetyConfig};
use crate::agents::train::SacPolicy;
use crate::run::dir::write_atomic;
use crate::{Error, Result};

/// One threshold of the sweep.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GymSweepRow {
    /// The threshold.
    pub threshold: f64,
    /// The shielded task policy, per rate.
    pub shielded: Vec<GymSummary>,
}

/// The sweep, as `sensitivity.json` holds it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GymSweep {
    /// Environment.
    pub env: EnvName,
    /// AAA rates.
    pub rates: Vec<f64>,
    /// Episodes per threshold and rate.
    pub episodes: usize,
    /// Episode `k` resets with `episode_seed(seed + k, 0)`.
    pub seed: u64,
    /// Cost per episode within which of the best a threshold is eligible.
    pub tolerance: f64,
    /// The unshielded task policy on the same episodes, per rate.
    pub task_only: Vec<GymSummary>,
    /// Per threshold.
    pub rows: Vec<GymSweepRow>,
    /// The chosen threshold.
    pub chosen: f64,
}

/// Run the sweep (see the module docs for the choice).
#[allow(clippy::too_many_arguments)]
pub fn run_gym_sweep(
    config: &SafetyConfig,
    agent: &SafetyAgent,
    frozen: &Frozen,
    env: &mut GymEnv,
    thresholds: &[f64],
    rates: &[f64],
    episodes: usize,
    seed: u64,
    tolerance: f64,
    rule: shared_model::ShieldRule,
) -> Result<GymSweep> {
    if thresholds.is_empty() || rates.is_empty() || episodes == 0 {
        return Err(Error::Config("the sweep needs at least one threshold, one rate and one episode".into()));
    }
    let episode_config = GymEpisodeConfig { horizon: config.horizon, task_mode: ActMode::Deterministic };
    let mut run = |threshold: Option<f64>, rate: f64| -> Result<GymSummary> {
        let nets = match threshold {
            Some(t) => Some(float_networks_for(
                EnvId::Custom,
                open_gym_spec(config.obs_dim, t as f32)?,
                &frozen.adversary.critic,
                &agent.policy,
                rule,
            )?),
            None => None,
        };
        let views = nets.as_ref().map(|n| n.views());
        let mut shield = views
            .as_ref()
            .map(|v| v.shield::<MAX_WIDTH>())
            .transpose()
            .map_err(|source| Error::Model { context: "the float shield".into(), source })?;
        let attack = Attack::Aaa { adversary: Box::new(SacPolicy(frozen.adversary.clone())), mode: ActMode::Sampled };
        let mut perturbation = Perturbation::new(attack, rate, [-1.0; 2], [1.0; 2])?;
        let mut metrics = Vec::with_capacity(episodes);
        for k in 0..episodes as u64 {
            let record = run_gym_episode(
                env,
                &mut SacPolicy(frozen.task.as_ref()),
                shield.as_mut().map(|s| s as &mut dyn sim::Shield),
                Some(&mut perturbation),
                &episode_config,
                episode_seed(seed + k, 0),
                seed + k,
            )?;
            metrics.push(gym_episode_metrics(&record));
        }
        Ok(GymSummary::of(&metrics))
    };
    let task_only = rates.iter().map(|&r| run(None, r)).collect::<Result<Vec<_>>>()?;
    let mut rows = Vec::with_capacity(thresholds.len());
    for &t in thresholds {
        let shielded = rates.iter().map(|&r| run(Some(t), r)).collect::<Result<Vec<_>>>()?;
        rows.push(GymSweepRow { threshold: t, shielded });
    }
    let worst_cost = |row: &GymSweepRow| {
        rates
            .iter()
            .zip(&row.shielded)
            .filter(|(r, _)| **r > 0.0)
            .map(|(_, s)| s.cost.mean)
            .fold(f64::NEG_INFINITY, f64::max)
    };
    let unperturbed_goals = |row: &GymSweepRow| {
        rates.iter().zip(&row.shielded).find(|(r, _)| **r == 0.0).map_or(0.0, |(_, s)| s.goals.mean)
    };
    let best = rows.iter().map(worst_cost).fold(f64::INFINITY, f64::min);
    let chosen = rows
        .iter()
        .filter(|row| !best.is_finite() || worst_cost(row) <= best + tolerance)
        .max_by(|a, b| unperturbed_goals(a).total_cmp(&unperturbed_goals(b)).then(a.threshold.total_cmp(&b.threshold)))
        .map(|row| row.threshold)
        .ok_or_else(|| Error::Internal("a sweep with thresholds chose none".into()))?;
    Ok(GymSweep { env: config.env.clone(), rates: rates.to_vec(), episodes, seed, tolerance, task_only, rows, chosen })
}

/// `sensitivity.json` and `sensitivity.csv` in `out`.
pub fn write_gym_sweep(sweep: &GymSweep, out: &Path) -> Result<()> {
    std::fs::create_dir_all(out).map_err(Error::io(out))?;
    let json =
        serde_json::to_string_pretty(sweep).map_err(|e| Error::Internal(format!("serialising the sweep: {e}")))?;
    write_atomic(&out.join("sensitivity.json"), json.as_bytes())?;
    let mut csv =
        String::from("threshold,rate,cost_free_pct,cost_mean,cost_se,return_mean,goals_mean,shield_share_pct\n");
    let lines = sweep.task_only.iter().zip(&sweep.rates).map(|(s, r)| ("alone".to_string(), *r, s)).chain(
        sweep.rows.iter().flat_map(|row| {
            row.shielded.iter().zip(&sweep.rates).map(move |(s, r)| (row.threshold.to_string(), *r, s))
        }),
    );
    for (t, rate, s) in lines {
        csv.push_str(&format!(
            "{t},{rate},{},{},{},{},{},{}\n",
            s.cost_free_pct.mean, s.cost.mean, s.cost.std_err, s.ret.mean, s.goals.mean, s.safety_share_pct.mean
        ));
    }
    write_atomic(&out.join("sensitivity.csv"), csv.as_bytes())
}
