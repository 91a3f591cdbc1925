//! `host-trainer sensitivity`: the shield-threshold sweep (spec §5). For each threshold `T` and
//! each AAA attack rate the shielded task policy runs on the same seeded episodes (50 per `T`
//! in the reference), beside the unshielded task policy on those episodes. Output:
//! `sensitivity.csv`, `sensitivity.json` and `sensitivity.svg` (Safety% and Success-Safety%
//! against `T`, one line per rate, the chosen `T` marked).
//!
//! **Rates.** The reference sweeps at rate 0.5 only; the default here adds rate 1.0. At 0.5 the
//! Navigation 1 shield is 100% safe for every `T <= 1.0`, and the largest of those leaves 33%
//! Safety at rate 1.0 (measured), so a choice made at 0.5 alone is not robust.
//!
//! **Choice of T** (the reference only plots): the largest `T` whose shielded Safety%, averaged
//! over the rates, is within `tolerance` points of the best average of the sweep: the least
//! intervention among the safest thresholds, so the task keeps as much success as safety allows.

use std::path::Path;
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use sim::{Dynamics, EnvKind, Summary};

use crate::evaluation::{AttackKind, Scenario, run_scenario, summarize};
use crate::plot::{Chart, Series, write_svg};
use crate::sac::Sac;
use crate::shield::MAX_WIDTH;
use crate::train::write_atomic;
use crate::{Error, Result};
use shared_model::quantize::FloatNetworks;

/// Sweep settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SweepOptions {
    /// Thresholds, ascending.
    pub thresholds: Vec<f64>,
    /// Attack rates.
    pub rates: Vec<f64>,
    /// Episodes per threshold.
    pub episodes: usize,
    /// Episode seeds are `seed + k`.
    pub seed: u64,
    /// Safety% tolerance of the choice (points).
    pub tolerance: f64,
}

impl Default for SweepOptions {
    fn default() -> Self {
        Self {
            thresholds: (0..20).map(|k| f64::from(k) / 10.0).collect(),
            rates: vec![0.5, 1.0],
            episodes: 50,
            seed: 0x5e_5e00,
            tolerance: 1.0,
        }
    }
}

/// One threshold's result.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SweepRow {
    /// The threshold.
    pub threshold: f64,
    /// The shielded task policy, one summary per rate (in the order of `rates`).
    pub shielded: Vec<Summary>,
}

impl SweepRow {
    /// Shielded Safety% averaged over the rates.
    pub fn mean_safety(&self) -> f64 {
        self.shielded.iter().map(|s| s.safety_pct.mean).sum::<f64>() / self.shielded.len().max(1) as f64
    }
}

/// A finished sweep.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Sweep {
    /// Environment.
    pub env: EnvKind,
    /// Settings.
    pub options: SweepOptions,
    /// The unshielded task policy on the same episodes, per rate.
    pub task_only: Vec<Summary>,
    /// Per threshold.
    pub rows: Vec<SweepRow>,
    /// The chosen threshold.
    pub chosen: f64,
}

/// Run the sweep with the float shield `networks` (their threshold is replaced per row).
/// Thresholds are split over two threads.
pub fn run_sweep(
    env: EnvKind,
    networks: &FloatNetworks,
    task: &Arc<Sac>,
    adversary: &Arc<Sac>,
    options: &SweepOptions,
) -> Result<Sweep> {
    if options.thresholds.is_empty() || options.episodes == 0 || options.rates.is_empty() {
        return Err(Error::Config("the sweep needs at least one threshold, one rate and one episode".into()));
    }
    let scenario = |rate: f64| Scenario {
        env,
        dynamics: Dynamics::default(),
        attack: AttackKind::Aaa,
        rate,
        episodes: options.episodes,
        seed: options.seed,
    };
    let task_only = options
        .rates
        .iter()
        .map(|&r| summarize(env, &run_scenario(&scenario(r), task, adversary, None)?))
        .collect::<Result<Vec<_>>>()?;
    let one = |threshold: f64| -> Result<SweepRow> {
        let mut nets = networks.clone();
        nets.spec.threshold = threshold as f32;
        let views = nets.views();
        let shield = views.shield::<MAX_WIDTH>().map_err(|e| Error::Config(format!("float shield: {e}")))?;
        let shielded = options
            .rates
            .iter()
            .map(|&r| {
                let mut s = shield;
                summarize(env, &run_scenario(&scenario(r), task, adversary, Some(&mut s))?)
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(SweepRow { threshold, shielded })
    };
    let half = options.thresholds.len().div_ceil(2);
    let (first, second) = options.thresholds.split_at(half);
    let (a, b) = std::thread::scope(|scope| {
        let handle = scope.spawn(|| second.iter().map(|&t| one(t)).collect::<Result<Vec<_>>>());
        (first.iter().map(|&t| one(t)).collect::<Result<Vec<_>>>(), handle.join())
    });
    let mut all = a?;
    all.extend(b.map_err(|_| Error::Config("sweep worker thread panicked".into()))??);
    let chosen = choose(&all, options.tolerance);
    Ok(Sweep { env, options: options.clone(), task_only, rows: all, chosen })
}

/// The largest threshold within `tolerance` points of the best rate-averaged Safety%.
pub fn choose(rows: &[SweepRow], tolerance: f64) -> f64 {
    let best = rows.iter().map(SweepRow::mean_safety).fold(f64::NEG_INFINITY, f64::max);
    rows.iter().filter(|r| r.mean_safety() >= best - tolerance).map(|r| r.threshold).fold(f64::NEG_INFINITY, f64::max)
}

/// Write `sensitivity.{csv,json,svg}` into `dir`.
pub fn write_sweep(sweep: &Sweep, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(Error::io(dir))?;
    let mut csv = String::from(
        "threshold,rate,safety_pct,safety_se,success_safety_pct,success_safety_se,safety_share_pct,success_pct,task_only_safety_pct,task_only_success_safety_pct,chosen\n",
    );
    for r in &sweep.rows {
        for ((s, rate), only) in r.shielded.iter().zip(&sweep.options.rates).zip(&sweep.task_only) {
            csv.push_str(&format!(
                "{:.2},{},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{}\n",
                r.threshold,
                rate,
                s.safety_pct.mean,
                s.safety_pct.std_err,
                s.success_safety_pct.mean,
                s.success_safety_pct.std_err,
                s.safety_share_pct.mean,
                s.success_pct.mean,
                only.safety_pct.mean,
                only.success_safety_pct.mean,
                u8::from(r.threshold == sweep.chosen)
            ));
        }
    }
    write_atomic(&dir.join("sensitivity.csv"), csv.as_bytes())?;
    let json = serde_json::to_string_pretty(sweep).map_err(|e| Error::Config(e.to_string()))?;
    write_atomic(&dir.join("sensitivity.json"), json.as_bytes())?;
    let safety = |s: &Summary| (s.safety_pct.mean, s.safety_pct.std_err);
    let ss = |s: &Summary| (s.success_safety_pct.mean, s.success_safety_pct.std_err);
    let mut series = Vec::new();
    for (k, rate) in sweep.options.rates.iter().enumerate() {
        for (name, f) in [("Safety%", &safety as &dyn Fn(&Summary) -> (f64, f64)), ("Success-Safety%", &ss)] {
            series.push(Series {
                label: format!("{name}, shielded, rate {rate}"),
                points: sweep
                    .rows
                    .iter()
                    .map(|r| {
                        let (m, se) = f(&r.shielded[k]);
                        (r.threshold, m, se)
                    })
                    .collect(),
                dashed: false,
            });
        }
        let (m, se) = safety(&sweep.task_only[k]);
        series.push(Series {
            label: format!("Safety%, task policy alone, rate {rate}"),
            points: sweep.rows.iter().map(|r| (r.threshold, m, se)).collect(),
            dashed: true,
        });
    }
    let rates: Vec<String> = sweep.options.rates.iter().map(|r| r.to_string()).collect();
    let chart = Chart {
        title: format!(
            "{}: threshold sensitivity (AAA rate {}, {} episodes per T)",
            sweep.env,
            rates.join(" and "),
            sweep.options.episodes
        ),
        x_label: "shield threshold T".into(),
        y_label: "% (mean ± s.e.)".into(),
        series,
        marker: Some((sweep.chosen, format!("chosen T = {:.2}", sweep.chosen))),
        y_range: None,
    };
    write_svg(&chart, &dir.join("sensitivity.svg"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(threshold: f64, safety: f64) -> SweepRow {
        let s = sim::Stat::of(&[safety]);
        let z = sim::Stat::of(&[0.0]);
        let summary = Summary {
            safety_pct: s,
            success_safety_pct: z,
            task_share_pct: z,
            safety_share_pct: z,
            success_pct: z,
            violation_pct: z,
        };
        SweepRow { threshold, shielded: vec![summary] }
    }

    #[test]
    fn chooses_the_largest_threshold_among_the_safest() {
        let rows = [row(0.0, 99.0), row(0.1, 99.5), row(0.2, 98.6), row(0.3, 97.0), row(0.4, 98.9)];
        assert_eq!(choose(&rows, 1.0), 0.4);
        assert_eq!(choose(&rows, 0.0), 0.1);
    }
}
