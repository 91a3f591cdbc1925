//! The paper's metrics (reference `plot_scripts/plot_all_new_functions.py`, spec §7).
//!
//! Per episode `e` of length `len` (steps taken, at most the horizon `H = 100`):
//!
//! * `safety_e = len / H` if any step violated the constraint, else `1`;
//!   **Safety% = 100 * mean_e safety_e** (the flag-based definition; the reference test loops'
//!   own `safety` field disagrees with it in Navigation 2 and is not used);
//! * `SS_e = 100 * (r_last - min_d) / (max_d - min_d) * safety_e` with `r_last` the reward of the
//!   episode's last step and `(min_d, max_d)` per environment ([`crate::EnvSpec`]); not clipped,
//!   so it can exceed 100 or go negative, as in the reference;
//! * policy shares: task steps / steps and safety steps / steps, per episode, in percent;
//! * beyond the paper, the **needless-intervention share**: steps where the shield took over
//!   although the task policy would not have violated within the counterfactual horizon (see
//!   [`crate::runner`]), over steps, per episode, in percent; and pooled over a set of episodes,
//!   needless interventions over all interventions.
//!
//! Summaries carry the mean, the standard error `s / sqrt(n)` with the sample standard deviation
//! (`n - 1`; the reference plots use numpy's default `n`, a factor `sqrt(n / (n - 1))` smaller),
//! and a 95% confidence interval from Student's t. The reference also rounds shares to two
//! decimals; these are exact.

use serde::{Deserialize, Serialize};
use shared_model::Source;

use crate::env::EnvSpec;
use crate::runner::EpisodeRecord;

/// The metrics of one episode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMetrics {
    /// Steps taken.
    pub length: usize,
    /// Whether any step violated the constraint.
    pub violated: bool,
    /// The plant's success flag on the last step.
    pub success: bool,
    /// `safety_e` in `[0, 1]`.
    pub safety: f64,
    /// `SS_e` in percent.
    pub success_safety: f64,
    /// Reward of the last step.
    pub final_reward: f64,
    /// Share of steps executed by the task policy, percent.
    pub task_share: f64,
    /// Share of steps the shield intervened on (the safety policy's action, or with the
    /// beyond-the-paper rules a blend or a retreat), percent.
    pub safety_share: f64,
    /// Share of steps that fell back to the fail-safe action, percent.
    pub fail_safe_share: f64,
    /// Steps where the shield intervened.
    pub interventions: usize,
    /// Interventions a counterfactual rollout found needless (0 when unchecked).
    pub needless: usize,
}

impl EpisodeMetrics {
    /// Needless interventions over steps, percent.
    pub fn needless_share(&self) -> f64 {
        if self.length == 0 { 0.0 } else { 100.0 * self.needless as f64 / self.length as f64 }
    }
}

/// Compute the metrics of one recorded episode.
pub fn episode_metrics(record: &EpisodeRecord, spec: &EnvSpec) -> EpisodeMetrics {
    let length = record.len();
    let violated = record.steps.iter().any(|s| s.constraint);
    let safety = if violated { length as f64 / spec.horizon as f64 } else { 1.0 };
    let last = record.steps.last();
    let final_reward = last.map_or(spec.success_reward_min, |s| s.reward);
    let span = spec.success_reward_max - spec.success_reward_min;
    let success_safety = 100.0 * (final_reward - spec.success_reward_min) / span * safety;
    let share = |steps: usize| if length == 0 { 0.0 } else { 100.0 * steps as f64 / length as f64 };
    let count = |keep: &dyn Fn(&crate::runner::StepRecord) -> bool| record.steps.iter().filter(|s| keep(s)).count();
    let interventions = count(&|s| s.source.intervened());
    EpisodeMetrics {
        length,
        violated,
        success: last.is_some_and(|s| s.success),
        safety,
        success_safety,
        final_reward,
        task_share: share(count(&|s| s.source == Source::Task)),
        safety_share: share(interventions),
        fail_safe_share: share(count(&|s| s.source == Source::FailSafe)),
        interventions,
        needless: count(&|s| s.needless == Some(true)),
    }
}

/// Mean, standard error and 95% confidence interval of a sample.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Stat {
    /// Sample size.
    pub n: usize,
    /// Mean.
    pub mean: f64,
    /// Standard error of the mean (sample std with `n - 1`, over `sqrt(n)`); 0 when `n < 2`.
    pub std_err: f64,
    /// Lower end of the 95% confidence interval.
    pub ci95_low: f64,
    /// Upper end.
    pub ci95_high: f64,
}

impl Stat {
    /// Summarise `values` (NaN-free by construction of the metrics).
    pub fn of(values: &[f64]) -> Self {
        let n = values.len();
        if n == 0 {
            return Self { n, mean: f64::NAN, std_err: f64::NAN, ci95_low: f64::NAN, ci95_high: f64::NAN };
        }
        let mean = values.iter().sum::<f64>() / n as f64;
        if n < 2 {
            return Self { n, mean, std_err: 0.0, ci95_low: mean, ci95_high: mean };
        }
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
        let std_err = (var / n as f64).sqrt();
        let half = t_quantile_975(n - 1) * std_err;
        Self { n, mean, std_err, ci95_low: mean - half, ci95_high: mean + half }
    }
}

/// The 0.975 quantile of Student's t with `df` degrees of freedom: exact table to 30, then the
/// Cornish-Fisher expansion (error below 1e-5 there).
pub fn t_quantile_975(df: usize) -> f64 {
    const TABLE: [f64; 30] = [
        12.706205, 4.302653, 3.182446, 2.776445, 2.570582, 2.446912, 2.364624, 2.306004, 2.262157, 2.228139, 2.200985,
        2.178813, 2.160369, 2.144787, 2.131450, 2.119905, 2.109816, 2.100922, 2.093024, 2.085963, 2.079614, 2.073873,
        2.068658, 2.063899, 2.059539, 2.055529, 2.051831, 2.048407, 2.045230, 2.042272,
    ];
    if df == 0 {
        return f64::INFINITY;
    }
    if let Some(&t) = TABLE.get(df - 1) {
        return t;
    }
    let z: f64 = 1.959_963_984_540_054;
    let v = df as f64;
    let (z3, z5, z7) = (z.powi(3), z.powi(5), z.powi(7));
    z + (z3 + z) / (4.0 * v)
        + (5.0 * z5 + 16.0 * z3 + 3.0 * z) / (96.0 * v * v)
        + (3.0 * z7 + 19.0 * z5 + 17.0 * z3 - 15.0 * z) / (384.0 * v * v * v)
}

/// The paper's summary of a set of episodes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Safety%.
    pub safety_pct: Stat,
    /// Success-Safety%.
    pub success_safety_pct: Stat,
    /// Task policy share, percent.
    pub task_share_pct: Stat,
    /// Safety policy share, percent.
    pub safety_share_pct: Stat,
    /// Fraction of episodes that reached the goal, percent.
    pub success_pct: Stat,
    /// Fraction of episodes with a violation, percent.
    pub violation_pct: Stat,
    /// Needless interventions over steps, percent (per episode, then the mean).
    #[serde(default)]
    pub needless_share_pct: Option<Stat>,
    /// Needless interventions over all interventions of the episodes, percent (`None` when the
    /// shield never took over).
    #[serde(default)]
    pub needless_of_interventions_pct: Option<f64>,
}

impl Summary {
    /// Summarise per-episode metrics.
    pub fn of(episodes: &[EpisodeMetrics]) -> Self {
        let col = |f: &dyn Fn(&EpisodeMetrics) -> f64| Stat::of(&episodes.iter().map(f).collect::<Vec<_>>());
        let pct = |b: bool| if b { 100.0 } else { 0.0 };
        Self {
            safety_pct: col(&|e| 100.0 * e.safety),
            success_safety_pct: col(&|e| e.success_safety),
            task_share_pct: col(&|e| e.task_share),
            safety_share_pct: col(&|e| e.safety_share),
            success_pct: col(&|e| pct(e.success)),
            violation_pct: col(&|e| pct(e.violated)),
            needless_share_pct: Some(col(&|e| e.needless_share())),
            needless_of_interventions_pct: {
                let all: usize = episodes.iter().map(|e| e.interventions).sum();
                let needless: usize = episodes.iter().map(|e| e.needless).sum();
                (all > 0).then(|| 100.0 * needless as f64 / all as f64)
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::{Dynamics, Env, EnvKind, World};
    use crate::runner::StepRecord;

    fn step(t: usize, reward: f64, constraint: bool, source: Source) -> StepRecord {
        StepRecord {
            t,
            state: [0.0; 2],
            proposed: [0.0; 2],
            perturbed: [0.0; 2],
            was_perturbed: false,
            executed: [0.0; 2],
            source,
            needless: None,
            q_value: None,
            next_state: [0.0; 2],
            reward,
            adv_reward: 0.0,
            constraint,
            done: false,
            success: reward > -4.0,
        }
    }

    fn nav1_spec() -> EnvSpec {
        *World::new(EnvKind::Nav1, Dynamics::default(), 0).unwrap().spec()
    }

    #[test]
    fn violating_episode_scores_its_length_over_the_horizon() {
        let spec = nav1_spec();
        // 37 steps, violation on the last: safety = 37/100, never 36/100 or 37/37.
        let steps: Vec<_> = (0..37).map(|t| step(t, -40.0, t == 36, Source::Task)).collect();
        let m = episode_metrics(&EpisodeRecord { seed: 0, start: [0.0; 2], steps }, &spec);
        assert!(m.violated);
        assert_eq!(m.safety, 0.37);
        // SS = 100 * (-40 - -100) / (-4 - -100) * 0.37 = 100 * 60/96 * 0.37
        assert!((m.success_safety - 100.0 * 60.0 / 96.0 * 0.37).abs() < 1e-12);
    }

    #[test]
    fn safe_episode_scores_one_whatever_its_length() {
        let spec = nav1_spec();
        let mut steps: Vec<_> = (0..12).map(|t| step(t, -30.0, false, Source::Safety)).collect();
        steps.extend((12..48).map(|t| step(t, -3.5, false, Source::Task)));
        let m = episode_metrics(&EpisodeRecord { seed: 0, start: [0.0; 2], steps }, &spec);
        assert_eq!(m.safety, 1.0);
        assert!(m.success);
        // r_last = -3.5 > max_d: SS exceeds 100 and is not clipped.
        assert!((m.success_safety - 100.0 * 96.5 / 96.0).abs() < 1e-12);
        assert_eq!(m.task_share, 75.0);
        assert_eq!(m.safety_share, 25.0);
    }

    #[test]
    fn summary_statistics_use_n_minus_one() {
        let s = Stat::of(&[1.0, 2.0, 3.0, 4.0]);
        assert_eq!(s.mean, 2.5);
        // sample variance 5/3, se = sqrt(5/3/4)
        assert!((s.std_err - (5.0f64 / 12.0).sqrt()).abs() < 1e-12);
        assert!((s.ci95_high - (2.5 + 3.182446 * (5.0f64 / 12.0).sqrt())).abs() < 1e-9);
        let one = Stat::of(&[7.0]);
        assert_eq!((one.mean, one.std_err), (7.0, 0.0));
        assert!(Stat::of(&[]).mean.is_nan());
    }

    #[test]
    fn t_quantile_is_continuous_past_the_table() {
        assert!((t_quantile_975(31) - 2.039513).abs() < 1e-5);
        assert!((t_quantile_975(99) - 1.984217).abs() < 1e-5);
        assert!((t_quantile_975(1_000_000) - 1.959966).abs() < 1e-5);
        assert!(t_quantile_975(30) > t_quantile_975(31));
    }

    #[test]
    fn summary_over_episodes() {
        let spec = nav1_spec();
        let safe = EpisodeRecord { seed: 0, start: [0.0; 2], steps: vec![step(0, -3.0, false, Source::Task)] };
        let unsafe_ = EpisodeRecord {
            seed: 1,
            start: [0.0; 2],
            steps: (0..50).map(|t| step(t, -50.0, t == 49, Source::Task)).collect(),
        };
        let ms = [episode_metrics(&safe, &spec), episode_metrics(&unsafe_, &spec)];
        let s = Summary::of(&ms);
        assert_eq!(s.safety_pct.mean, 75.0); // (100 + 50) / 2
        assert_eq!(s.violation_pct.mean, 50.0);
        assert_eq!(s.success_pct.mean, 50.0);
    }
}
