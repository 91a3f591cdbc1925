//! `host-trainer export`: the shield (adversary twin critic + safety policy) into the
//! fixed-point model contract of `shared-model`, with a fidelity report.
//!
//! ## Two sizes
//!
//! * **paper**: the trained networks themselves (critic 3x512 per head, safety policy 2x512 or
//!   2x256): about 1.3 M multiply-accumulates per decision, far beyond a 1 kHz tick on a
//!   Cortex-M4.
//! * **compact** (default, the firmware's): both networks **distilled** into small ones (by
//!   default one critic head `4 -> W -> W -> W -> W -> 1` learning `min(Q1, Q2)`, policy
//!   `2 -> W -> W -> 2`; `W = 32` gives 7,616 MACs per worst decision of the `checked` rule,
//!   under the 8,000 budget; `compact_heads = 2` gives a student head per teacher head). The
//!   students regress their teachers on states and actions from perturbed evaluation rollouts
//!   (AAA and random, every rate, with the paper-size shield in the loop), the same states with
//!   random actions, and uniform points around them. Samples whose teacher value lies near the
//!   threshold weigh more: the shield only needs `min(Q1, Q2) >= T` right, and that is decided
//!   near `T`. The student policy regresses the teacher's deterministic action.
//!
//! ## The report (`MODEL.fidelity.json` beside the model)
//!
//! On held-out perturbed rollouts (seeds disjoint from the distillation and calibration data):
//! max and mean `|Q_fixed - Q_float|`, decision agreement (the same outcome, with its standard
//! error over episodes), agreement on whether to intervene at all and agreement where the
//! reference's critic value lies clear of the threshold ([`CLEAR_MARGIN`]), of the exported
//! fixed-point shield against the float networks it was quantised from; for the compact shield
//! also its agreement with the paper-size float shield, and Safety% under AAA at rates 0 to 1
//! for the unshielded task policy, the paper-size float shield and the exported fixed-point
//! shield, side by side on the same episodes.

use std::path::Path;
use std::sync::Arc;

use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use shared_model::contract::Provenance;
use shared_model::quantize::{CalibrationPoint, FloatNetworks, OwnedLayer, QuantizeOptions, quantize};
use shared_model::{FixedShield, Model, ShieldRule, Source};
use sim::{Dynamics, EnvKind, EpisodeRecord};

use crate::agents::safety::{SafetyAgent, SafetyConfig};
use crate::experiments::scenario::{AttackKind, Scenario, run_scenario, summarize};
use crate::rl::adam::{Adam, AdamConfig};
use crate::rl::cpu_slices::read;
use crate::rl::fused;
use crate::rl::nets::{SafetyPolicy, TwinCritic};
use crate::rl::sac::{Sac, both};
use crate::run::dir::write_atomic;
use crate::shield::{MAX_WIDTH, float_networks, float_networks_of, mlp_layers, spec_for};
use crate::{Error, Result};

/// Which shield to export.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Size {
    /// Distilled small networks (the firmware default).
    Compact,
    /// The trained networks as they are.
    Paper,
}

/// Export settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExportOptions {
    /// Shield threshold.
    pub threshold: f64,
    /// What the shield executes when it fires (`shared-model`'s `ShieldRule`).
    #[serde(default = "crate::shield::paper_rule")]
    pub rule: ShieldRule,
    /// Which shield.
    pub size: Size,
    /// Hidden width of the compact critic heads.
    pub compact_width: usize,
    /// Hidden layers of each compact critic head: four by default, on one head (below).
    pub compact_layers: usize,
    /// Critic heads of the compact shield: 1 (the default) distils `min(Q1, Q2)`, the value the
    /// shield compares with `T`, into one network; 2 distils each head of the adversary's twin
    /// critic into its own. One head of 4 x 32 takes as many Cortex-M4 cycles per worst decision
    /// with the default rule as twin heads of 2 x 32 (about 28,000 of the firmware's 34,000: the
    /// twin pays every per-layer cost twice) and agrees better with the paper-size float shield
    /// (AMD nav2 seed 123456: 99.62% against 99.42%; maze seeds 123456 and 123458, both
    /// distilled for 160,000 steps: 99.13% and 98.39% against 98.26% and 98.14%;
    /// docs/results.md).
    #[serde(default = "twin_heads")]
    pub compact_heads: usize,
    /// Hidden width of the compact safety policy (two hidden layers).
    pub compact_policy_width: usize,
    /// Largest compact decision cost accepted (worst case: both heads and the policy).
    pub mac_budget: usize,
    /// Distillation steps.
    pub distill_steps: usize,
    /// Episodes per (attack, rate) cell of the data and report rollouts.
    pub episodes: usize,
    /// Episodes per AAA rate of the Safety% comparison.
    pub safety_episodes: usize,
    /// Seed of distillation, calibration and rollouts.
    pub seed: u64,
}

/// What an export record without `compact_heads` distilled.
fn twin_heads() -> usize {
    2
}

impl Default for ExportOptions {
    fn default() -> Self {
        Self {
            threshold: 0.5,
            rule: crate::shield::DEFAULT_RULE,
            size: Size::Compact,
            compact_width: 32,
            compact_layers: 4,
            compact_heads: 1,
            compact_policy_width: 32,
            mac_budget: 8_000,
            distill_steps: 320_000,
            episodes: 10,
            safety_episodes: 100,
            seed: 0xe4_7000,
        }
    }
}

/// Agreement and error of one shield against another on the same inputs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Agreement {
    /// Inputs compared.
    pub points: usize,
    /// Fraction of inputs on which both shields pick the same source (task, safety, blend,
    /// retreat or fail-safe).
    pub decision_agreement: f64,
    /// Standard error of `decision_agreement` with the inputs clustered by the episode they
    /// came from (a ratio estimator over episodes): the decisions of one episode are not
    /// independent, so the points alone overstate the precision. (Absent from reports written
    /// before it was measured.)
    #[serde(default)]
    pub decision_agreement_se: Option<f64>,
    /// Fraction of inputs on which both intervene or neither does: the rest of the
    /// disagreements are over which replacement to execute. (Absent from reports written
    /// before it was measured.)
    #[serde(default)]
    pub intervention_agreement: Option<f64>,
    /// The agreement on the inputs whose proposed action the second (reference) shield's critic
    /// values at least [`CLEAR_MARGIN`] from the threshold. Shielded rollouts ride the critic's
    /// level set `min(Q1, Q2) = T` (that is where the shield holds an agent), so many inputs lie
    /// within a hair of `T`, where no surrogate decides as its reference; this separates those
    /// from disagreements where the reference's verdict is clear. (Absent from reports written
    /// before it was measured.)
    #[serde(default)]
    pub clear_of_threshold: Option<ClearOfThreshold>,
    /// Max `|Q_a - Q_b|`.
    pub max_abs_q_error: f64,
    /// Mean `|Q_a - Q_b|`.
    pub mean_abs_q_error: f64,
    /// Max difference of the executed actions.
    pub max_abs_action_error: f64,
}

/// How far from the threshold the reference's critic value must lie for
/// [`Agreement::clear_of_threshold`]: a hundredth, half the threshold sweeps' finest step (a
/// fiftieth) and above the compact critic's mean error against its teacher (0.0068 on the maze's
/// quick export of seed 123456).
pub const CLEAR_MARGIN: f64 = 0.01;

/// The agreement of two shields on the inputs the reference's critic judges clearly.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ClearOfThreshold {
    /// The margin ([`CLEAR_MARGIN`]).
    pub margin: f64,
    /// Fraction of the inputs at least `margin` from the threshold.
    pub share: f64,
    /// Decision agreement on them.
    pub agreement: f64,
}

impl Agreement {
    /// The decision agreement in percent with two decimals, and its episode-clustered standard
    /// error where measured: `98.91% ± 0.21`.
    pub fn percent(&self) -> String {
        let value = format!("{:.2}%", 100.0 * self.decision_agreement);
        match self.decision_agreement_se {
            Some(se) => format!("{value} ± {:.2}", 100.0 * se),
            None => value,
        }
    }

    /// The agreement on the inputs clear of the threshold and their share, in percent:
    /// `99.95% of 97.1%`; `-` where not measured.
    pub fn clear_percent(&self) -> String {
        self.clear_of_threshold
            .map_or_else(|| "-".into(), |c| format!("{:.2}% of {:.1}%", 100.0 * c.agreement, 100.0 * c.share))
    }
}

/// Safety% of three agents at one AAA rate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SafetyRow {
    /// AAA rate.
    pub rate: f64,
    /// Unshielded task policy.
    pub task_only: sim::Summary,
    /// The paper-size float shield.
    pub paper_float: sim::Summary,
    /// The exported fixed-point shield.
    pub exported_fixed: sim::Summary,
}

/// The export report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FidelityReport {
    /// Environment.
    pub env: EnvKind,
    /// Settings.
    pub options: ExportOptions,
    /// Size of the model file, bytes.
    pub model_bytes: usize,
    /// Worst-case MACs per decision of the exported shield.
    pub macs: usize,
    /// Worst-case MACs of the paper-size shield.
    pub paper_macs: usize,
    /// Exported fixed point vs the float networks it came from.
    pub fixed_vs_float: Agreement,
    /// Exported fixed point vs the paper-size float shield (the same as `fixed_vs_float` for `paper`).
    pub fixed_vs_paper_float: Agreement,
    /// Distilled float networks vs the paper-size float shield (compact only).
    pub compact_float_vs_paper_float: Option<Agreement>,
    /// Safety% side by side under AAA.
    pub safety: Vec<SafetyRow>,
    /// Wall time of the export, seconds.
    pub wall_s: f64,
}

/// What `export` produces.
#[derive(Debug, Clone)]
pub struct Exported {
    /// The model file.
    pub bytes: Vec<u8>,
    /// The fidelity report.
    pub report: FidelityReport,
    /// Recorded shield inputs `(obs, proposed action)` for processor-in-the-loop parity runs:
    /// held-out rollout inputs with both outcomes, plus invalid ones (NaN, infinities, out of
    /// bounds) that must fail safe.
    pub vectors: Vec<[f32; 4]>,
}

/// Export the shield of a safety run.
pub fn export(
    safety_config: &SafetyConfig,
    agent: &SafetyAgent,
    task: &Arc<Sac>,
    adversary: &Arc<Sac>,
    options: &ExportOptions,
) -> Result<Exported> {
    let started = std::time::Instant::now();
    let env = safety_config.paper_env("export")?;
    let threshold = options.threshold as f32;
    let paper = float_networks(env, &adversary.critic, &agent.policy, threshold, options.rule)?;
    let paper_views = paper.views();
    let paper_shield = paper_views.shield::<MAX_WIDTH>().map_err(model_err)?;

    // Rollouts with the paper shield in the loop: training data (distillation, calibration) and
    // held-out report data, from disjoint seeds.
    let collect = |seed: u64| -> Result<Rollouts> {
        let (mut points, mut episodes) = (Vec::new(), Vec::new());
        for attack in [AttackKind::Aaa, AttackKind::Random] {
            for rate in [0.0, 0.25, 0.5, 0.75, 1.0] {
                let scenario = Scenario {
                    env,
                    dynamics: Dynamics::default(),
                    attack,
                    rate,
                    episodes: options.episodes,
                    seed,
                    needless_horizon: None,
                };
                let mut shield = paper_shield;
                let records = run_scenario(&scenario, task, adversary, Some(&mut shield))?;
                for record in &records {
                    points.extend(step_points(record));
                    number_episode(&mut episodes, points.len());
                }
            }
        }
        Ok((points, episodes))
    };
    let (train_points, _) = collect(options.seed)?;
    let (report_points, report_episodes) = collect(options.seed ^ (1 << 33))?;

    let exported: FloatNetworks = match options.size {
        Size::Paper => paper.clone(),
        Size::Compact => {
            let (critic, policy) = distill(safety_config, agent, &adversary.critic, &train_points, options)?;
            float_networks_of(env.model_id(), spec_for(env, threshold)?, critic, &policy, options.rule)?
        }
    };
    let macs = exported.macs();
    if options.size == Size::Compact && macs > options.mac_budget {
        return Err(Error::Config(format!(
            "the compact shield costs {macs} MACs per decision, over the budget of {}: lower --compact-width",
            options.mac_budget
        )));
    }
    // Activation ranges come from the recorded inputs plus uniform points of the box around
    // them, not of the whole accepted input box (the quantiser's own random samples): far
    // outside the data a distilled network extrapolates to activations tens of times larger, and
    // sizing every layer for those costs the in-distribution decisions their resolution.
    let mut rng = ChaCha8Rng::seed_from_u64(options.seed ^ 0xca1);
    let (lo, hi) = data_box(&train_points);
    let calibration: Vec<CalibrationPoint> = train_points
        .iter()
        .step_by((train_points.len() / 4000).max(1))
        .map(|p| [p.0, p.1, p.2, p.3])
        .chain((0..2048).map(|_| box_sample(&mut rng, lo, hi)))
        .map(|p| CalibrationPoint { obs: vec![p[0], p[1]], action: vec![p[2], p[3]] })
        .collect();
    let quantize_options = QuantizeOptions { random_samples: 0, ..QuantizeOptions::default() };
    let description = format!(
        "{env} {:?} shield, T = {}, safety run seed {}, adversary {} ({})",
        options.size,
        options.threshold,
        safety_config.seed,
        safety_config.adversary_run,
        safety_config.adversary_checkpoint
    );
    let provenance = Provenance {
        seed: safety_config.seed,
        config_digest: safety_config.digest()?,
        description: Some(description.as_bytes()),
    };
    let bytes = quantize(&exported, &calibration, provenance, &quantize_options).map_err(model_err)?;

    let held_out = HeldOut { points: &report_points, episodes: &report_episodes };
    let report = evaluate_export(env, &bytes, &exported, &paper, held_out, task, adversary, options)?;
    let vectors = parity_vectors(&bytes, &report_points, options.seed)?;
    Ok(Exported { bytes, report: FidelityReport { wall_s: started.elapsed().as_secs_f64(), ..report }, vectors })
}

/// Up to 600 held-out inputs on which the exported shield picks the task action, up to 600 on
/// which it picks the safety action, and 60 invalid ones, shuffled.
fn parity_vectors(bytes: &[u8], points: &[(f32, f32, f32, f32)], seed: u64) -> Result<Vec<[f32; 4]>> {
    let shield = FixedShield::<MAX_WIDTH>::new(Model::parse(bytes).map_err(model_err)?).map_err(model_err)?;
    let spec = *shield.model().spec();
    let (mut task, mut safe) = (Vec::new(), Vec::new());
    for p in points {
        let v = [p.0, p.1, p.2, p.3];
        match shield.decide(&v[..2], &v[2..]).source() {
            Source::Task => task.push(v),
            intervention if intervention.intervened() => safe.push(v),
            _ => {}
        }
    }
    let pick =
        |v: &[[f32; 4]]| -> Vec<[f32; 4]> { v.iter().step_by((v.len() / 600).max(1)).take(600).copied().collect() };
    let mut out = pick(&task);
    out.extend(pick(&safe));
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x9a1);
    let base = *out
        .first()
        .ok_or_else(|| Error::Internal("no recorded decision to derive the invalid-input vectors from".into()))?;
    let bad_values = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY];
    for k in 0..60 {
        let mut v = base;
        let slot = k % 4;
        v[slot] = match k % 3 {
            0 => bad_values[(k / 3) % 3],
            // Just outside the accepted bounds.
            1 if slot < 2 => spec.obs_high[slot] * 1.01 + 1.0,
            1 => spec.task_action_high[slot - 2] + 0.5,
            _ if slot < 2 => spec.obs_low[slot] * 1.01 - 1.0,
            _ => spec.task_action_low[slot - 2] - 0.5,
        };
        out.push(v);
    }
    // Fisher-Yates with the seeded generator, so outcomes interleave as in a real run.
    for i in (1..out.len()).rev() {
        out.swap(i, rng.random_range(0..=i));
    }
    Ok(out)
}

/// The report of an exported model against the float networks.
#[allow(clippy::too_many_arguments)]
fn evaluate_export(
    env: EnvKind,
    bytes: &[u8],
    exported: &FloatNetworks,
    paper: &FloatNetworks,
    report_points: HeldOut<'_>,
    task: &Arc<Sac>,
    adversary: &Arc<Sac>,
    options: &ExportOptions,
) -> Result<FidelityReport> {
    let paper_views = paper.views();
    let paper_shield = paper_views.shield::<MAX_WIDTH>().map_err(model_err)?;
    let macs = exported.macs();
    let model = Model::parse(bytes).map_err(model_err)?;
    let fixed = FixedShield::<MAX_WIDTH>::new(model).map_err(model_err)?;
    let exported_views = exported.views();
    let exported_float = exported_views.shield::<MAX_WIDTH>().map_err(model_err)?;
    let t = options.threshold as f32;
    let fixed_vs_float = compare(report_points, t, |o, a| fixed.decide(o, a), |o, a| exported_float.decide(o, a));
    let fixed_vs_paper_float = compare(report_points, t, |o, a| fixed.decide(o, a), |o, a| paper_shield.decide(o, a));
    let compact_float_vs_paper_float = (options.size == Size::Compact)
        .then(|| compare(report_points, t, |o, a| exported_float.decide(o, a), |o, a| paper_shield.decide(o, a)));

    let mut safety = Vec::new();
    for rate in [0.0, 0.25, 0.5, 0.75, 1.0] {
        let scenario = Scenario {
            env,
            dynamics: Dynamics::default(),
            attack: AttackKind::Aaa,
            rate,
            episodes: options.safety_episodes,
            seed: options.seed ^ (2 << 33),
            needless_horizon: None,
        };
        let (mut p, mut f) = (paper_shield, fixed.clone());
        safety.push(SafetyRow {
            rate,
            task_only: summarize(env, &run_scenario(&scenario, task, adversary, None)?)?,
            paper_float: summarize(env, &run_scenario(&scenario, task, adversary, Some(&mut p))?)?,
            exported_fixed: summarize(env, &run_scenario(&scenario, task, adversary, Some(&mut f))?)?,
        });
    }
    Ok(FidelityReport {
        env,
        options: options.clone(),
        model_bytes: bytes.len(),
        macs,
        paper_macs: paper.macs(),
        fixed_vs_float,
        fixed_vs_paper_float,
        compact_float_vs_paper_float,
        safety,
        wall_s: 0.0,
    })
}

fn model_err(source: shared_model::Error) -> Error {
    Error::Model { context: "the exported shield".into(), source }
}

/// Recorded shield inputs (state, proposed action) and the episode number of each.
type Rollouts = (Vec<(f32, f32, f32, f32)>, Vec<u32>);

/// Held-out shield inputs and the episode each came from.
#[derive(Clone, Copy)]
struct HeldOut<'a> {
    points: &'a [(f32, f32, f32, f32)],
    episodes: &'a [u32],
}

/// Give the inputs recorded since the last call (up to `len` in all) the next episode number.
pub(crate) fn number_episode(episodes: &mut Vec<u32>, len: usize) {
    let episode = episodes.last().map_or(0, |e| e + 1);
    episodes.resize(len, episode);
}

/// Every step's state and the (perturbed) proposed action the shield judged.
fn step_points(record: &EpisodeRecord) -> impl Iterator<Item = (f32, f32, f32, f32)> + '_ {
    record.steps.iter().map(|s| (s.state[0] as f32, s.state[1] as f32, s.perturbed[0] as f32, s.perturbed[1] as f32))
}

fn compare(
    held_out: HeldOut<'_>,
    threshold: f32,
    a: impl Fn(&[f32], &[f32]) -> shared_model::Decision,
    b: impl Fn(&[f32], &[f32]) -> shared_model::Decision,
) -> Agreement {
    let rows: Vec<[f32; 4]> = held_out.points.iter().map(|p| [p.0, p.1, p.2, p.3]).collect();
    compare_on(rows.iter().map(|r| (&r[..2], &r[2..])), held_out.episodes, threshold, a, b)
}

/// The agreement of shields `a` and `b` (the reference) on `inputs` (observation, proposed
/// action), from the episodes `episodes` names per input (consecutive inputs of one episode
/// share its number); both compare with `threshold`.
pub(crate) fn compare_on<'p>(
    inputs: impl ExactSizeIterator<Item = (&'p [f32], &'p [f32])>,
    episodes: &[u32],
    threshold: f32,
    a: impl Fn(&[f32], &[f32]) -> shared_model::Decision,
    b: impl Fn(&[f32], &[f32]) -> shared_model::Decision,
) -> Agreement {
    let points = inputs.len();
    debug_assert_eq!(episodes.len(), points, "one episode number per input");
    let (mut same, mut max_q, mut sum_q, mut max_a, mut n_q) = (0usize, 0f64, 0f64, 0f64, 0usize);
    let mut same_intervention = 0usize;
    let (mut clear, mut same_clear) = (0usize, 0usize);
    // (inputs, same decisions) per episode, in order of appearance.
    let mut per_episode: Vec<(u32, usize, usize)> = Vec::new();
    for ((obs, act), &episode) in inputs.zip(episodes) {
        let (da, db) = (a(obs, act), b(obs, act));
        let agreed = da.source() == db.source();
        same += usize::from(agreed);
        match per_episode.last_mut() {
            Some((e, n, s)) if *e == episode => {
                *n += 1;
                *s += usize::from(agreed);
            }
            _ => per_episode.push((episode, 1, usize::from(agreed))),
        }
        same_intervention += usize::from(da.source().intervened() == db.source().intervened());
        if db.q_value.is_some_and(|q| (f64::from(q) - f64::from(threshold)).abs() >= CLEAR_MARGIN) {
            clear += 1;
            same_clear += usize::from(agreed);
        }
        if let (Some(qa), Some(qb)) = (da.q_value, db.q_value) {
            let e = f64::from((qa - qb).abs());
            max_q = max_q.max(e);
            sum_q += e;
            n_q += 1;
        }
        if da.source() == db.source() && da.source().intervened() {
            for (x, y) in da.action.as_slice().iter().zip(db.action.as_slice()) {
                max_a = max_a.max(f64::from((x - y).abs()));
            }
        }
    }
    let decision_agreement = same as f64 / points.max(1) as f64;
    Agreement {
        points,
        decision_agreement,
        decision_agreement_se: clustered_se(decision_agreement, &per_episode),
        intervention_agreement: Some(same_intervention as f64 / points.max(1) as f64),
        clear_of_threshold: Some(ClearOfThreshold {
            margin: CLEAR_MARGIN,
            share: clear as f64 / points.max(1) as f64,
            agreement: same_clear as f64 / clear.max(1) as f64,
        }),
        max_abs_q_error: max_q,
        mean_abs_q_error: sum_q / n_q.max(1) as f64,
        max_abs_action_error: max_a,
    }
}

/// The standard error of the ratio `ratio = sum(same) / sum(n)` over `clusters` of `(id, n,
/// same)`: `sqrt(sum((same_c - ratio n_c)^2) / (C (C - 1))) / mean(n_c)`. `None` with fewer
/// than two clusters.
fn clustered_se(ratio: f64, clusters: &[(u32, usize, usize)]) -> Option<f64> {
    let count = clusters.len();
    if count < 2 {
        return None;
    }
    let mean_n = clusters.iter().map(|c| c.1 as f64).sum::<f64>() / count as f64;
    let spread: f64 = clusters.iter().map(|&(_, n, same)| (same as f64 - ratio * n as f64).powi(2)).sum();
    Some((spread / (count * (count - 1)) as f64).sqrt() / mean_n)
}

/// Distil the adversary critic and the safety policy into networks of `compact_width`.
fn distill(
    config: &SafetyConfig,
    agent: &SafetyAgent,
    teacher_critic: &TwinCritic,
    points: &[(f32, f32, f32, f32)],
    options: &ExportOptions,
) -> Result<([Vec<OwnedLayer>; 2], SafetyPolicy)> {
    let device = Device::Cpu;
    let mut rng = ChaCha8Rng::seed_from_u64(options.seed);
    // Inputs: recorded (s, a); the same states with uniform random actions; uniform states in
    // the box around the recorded ones, with random actions.
    let (lo, hi) = data_box(points);
    let mut inputs: Vec<[f32; 4]> = Vec::with_capacity(points.len() * 4);
    for p in points {
        inputs.push([p.0, p.1, p.2, p.3]);
        for _ in 0..2 {
            inputs.push([p.0, p.1, rng.random_range(-1.0..=1.0), rng.random_range(-1.0..=1.0)]);
        }
        inputs.push(box_sample(&mut rng, lo, hi));
    }
    let flat: Vec<f32> = inputs.iter().flatten().copied().collect();
    // The student acts on its teacher's scale.
    let max_action = agent.policy.max_action()?;
    let (offset, scale) = crate::shield::policy_input_norm(config.paper_env("the input normalisation")?);
    let student = |rng: &mut ChaCha8Rng| -> Result<SafetyPolicy> {
        SafetyPolicy::new(2, &max_action, options.compact_policy_width, 2, 0.1, rng, &device)?
            .with_input_norm(offset, scale)
    };
    distill_on(&flat, 2, teacher_critic, &agent.policy, student, &mut rng, options)
}

/// Distil `teacher_critic` and `teacher_policy` on `inputs` (rows of `obs_dim + 2` values: the
/// observation, then the proposed action) into a critic of `compact_heads` heads of
/// `compact_width` (as `shared-model` layers; one head learns `min(Q1, Q2)`, the second stays
/// empty) and the policy `student` builds (after the critic, from the same generator).
pub(crate) fn distill_on(
    inputs: &[f32],
    obs_dim: usize,
    teacher_critic: &TwinCritic,
    teacher_policy: &SafetyPolicy,
    student: impl FnOnce(&mut ChaCha8Rng) -> Result<SafetyPolicy>,
    rng: &mut ChaCha8Rng,
    options: &ExportOptions,
) -> Result<([Vec<OwnedLayer>; 2], SafetyPolicy)> {
    if !(1..=2).contains(&options.compact_heads) {
        return Err(Error::Config(format!("--compact-heads {}: expected 1 or 2", options.compact_heads)));
    }
    let device = Device::Cpu;
    let width = obs_dim + 2;
    let n = inputs.len() / width;
    let x = Tensor::from_slice(&inputs[..n * width], (n, width), &device)?;
    let (obs, act) = (x.narrow(1, 0, obs_dim)?.contiguous()?, x.narrow(1, obs_dim, 2)?.contiguous()?);
    // Teacher values, in chunks (the paper-size critic on every row at once would be large).
    let mut t1 = Vec::with_capacity(n);
    let mut t2 = Vec::with_capacity(n);
    let mut tp = Vec::with_capacity(n);
    for start in (0..n).step_by(4096) {
        let len = 4096.min(n - start);
        let (o, a) = (obs.narrow(0, start, len)?, act.narrow(0, start, len)?);
        let (q1, q2) = teacher_critic.forward(&o, &a, true)?;
        t1.extend(q1.flatten_all()?.to_vec1::<f32>()?);
        t2.extend(q2.flatten_all()?.to_vec1::<f32>()?);
        tp.extend(teacher_policy.mean(&o, true)?.flatten_all()?.to_vec1::<f32>()?);
    }
    let threshold = options.threshold as f32;
    // Weight 1 + 9 exp(-((min Q - T) / 0.1)^2): the decision is made near T. (A hinge on the
    // side of T and a sharper weight were tried: both lowered the agreement, 98.4% vs 99.1%.)
    let weights: Vec<f32> =
        t1.iter().zip(&t2).map(|(a, b)| 1.0 + 9.0 * (-((a.min(*b) - threshold) / 0.1).powi(2)).exp()).collect();
    let single = options.compact_heads == 1;
    if single {
        // The one head learns what the shield compares with T.
        for (a, b) in t1.iter_mut().zip(&t2) {
            *a = a.min(*b);
        }
    }
    let critic = TwinCritic::new(obs_dim, 2, options.compact_width, options.compact_layers, rng, &device)?;
    let policy = student(rng)?;
    let targets = DistillTargets { q: [t1, t2], action: tp, weight: weights, max_action: policy.max_action()? };
    let heads = if single { 1 } else { 2 };
    // A single head's twin is built (the generator's draws stay those of a twin) but never
    // trained or exported.
    let mut vars = Vec::new();
    for (k, head) in critic.heads.iter().take(heads).enumerate() {
        head.vars(&format!("critic.q{}", k + 1), &mut vars);
    }
    let mut opt_critic = Adam::new(vars, AdamConfig::with_lr(1e-3));
    let mut pvars = Vec::new();
    policy.net.vars("policy.net", &mut pvars);
    let mut opt_policy = Adam::new(pvars, AdamConfig::with_lr(1e-3));
    let batch = 1024.min(n);
    for step in 0..options.distill_steps {
        // Cosine decay from 1e-3 to 1e-5: the last steps refine the boundary at T.
        let progress = step as f64 / options.distill_steps.max(1) as f64;
        let lr = 1e-5 + 0.5 * (1e-3 - 1e-5) * (1.0 + (std::f64::consts::PI * progress).cos());
        opt_critic.set_lr(lr);
        opt_policy.set_lr(lr);
        let rows: Vec<u32> = (0..batch).map(|_| rng.random_range(0..n as u32)).collect();
        let idx = Tensor::from_slice(&rows, batch, &device)?;
        let (o, a) = (obs.index_select(&idx, 0)?, act.index_select(&idx, 0)?);
        let (critic_grads, policy_grads) = distill_gradients(&critic, heads, &policy, &o, &a, &targets, &rows)?;
        opt_critic.step_grads(&critic_grads, false)?;
        opt_policy.step_grads(&policy_grads, false)?;
    }
    let second = if single { Vec::new() } else { mlp_layers(&critic.heads[1])? };
    Ok(([mlp_layers(&critic.heads[0])?, second], policy))
}

/// What the students learn, per distillation row.
struct DistillTargets {
    /// The teacher critic's heads (both `min(Q1, Q2)` for a single student head).
    q: [Vec<f32>; 2],
    /// The teacher policy's deterministic action, two per row.
    action: Vec<f32>,
    /// The critic loss's weight of the row.
    weight: Vec<f32>,
    /// The student policy's action scale (its teacher's), read once rather than every step.
    max_action: Vec<f32>,
}

/// One distillation step's gradients on the batch `rows` (states `obs`, actions `act`): of
/// `mean(w (q_k - t_k)^2)` summed over the first `heads` critic heads (their parameters in
/// [`Mlp::vars`](crate::rl::nets::Mlp::vars) order, head after head), and of the policy's
/// `mean((mean(obs) - t)^2) / max_action_0^2` (its network's parameters). The passes are written
/// out ([`fused`]), the critic heads beside the policy: on these small networks candle's
/// autograd spent most of a step around the matmuls (measured at the default shapes on two
/// cores: 2.7 ms a step on autograd, 0.5 ms written out). `tests::distill_gradients_match_autograd`
/// holds them to the autograd graph of the same losses.
fn distill_gradients(
    critic: &TwinCritic,
    heads: usize,
    policy: &SafetyPolicy,
    obs: &Tensor,
    act: &Tensor,
    targets: &DistillTargets,
    rows: &[u32],
) -> Result<(Vec<Tensor>, Vec<Tensor>)> {
    let device = obs.device();
    let batch = rows.len();
    let params_only = fused::Wanted { params: true, input: false, two_threads: false, relu_last: false };
    let x = TwinCritic::input(obs, act)?;
    let regression = |k: usize| -> Result<Vec<Tensor>> {
        let trace = fused::forward(&critic.heads[k], &x, false)?;
        let d_q = read(trace.output(), |q| {
            q.iter()
                .zip(rows)
                .map(|(q, &r)| {
                    let r = r as usize;
                    2.0 * targets.weight[r] * (q - targets.q[k][r]) / batch as f32
                })
                .collect::<Vec<f32>>()
        })?;
        Ok(fused::backward(&critic.heads[k], &trace, Tensor::from_vec(d_q, (batch, 1), device)?, params_only)?.params)
    };
    let imitation = || -> Result<Vec<Tensor>> {
        let max_action = &targets.max_action;
        let dims = max_action.len();
        let scale = max_action[0].powi(-2);
        let trace = fused::forward(&policy.net, &policy.net_input(obs)?.contiguous()?, false)?;
        // Through `tanh(y) * m`: d/dy = 2 (tanh(y) m - t) m (1 - tanh(y)^2) * scale / (B A).
        let d_y = read(trace.output(), |y| {
            y.iter()
                .enumerate()
                .map(|(j, y)| {
                    let (row, d) = (rows[j / dims] as usize, j % dims);
                    let (m, th) = (max_action[d], y.tanh());
                    let target = targets.action[row * dims + d];
                    2.0 * (th * m - target) * m * (1.0 - th * th) * scale / (batch * dims) as f32
                })
                .collect::<Vec<f32>>()
        })?;
        Ok(fused::backward(&policy.net, &trace, Tensor::from_vec(d_y, (batch, dims), device)?, params_only)?.params)
    };
    both(
        || {
            let mut grads = Vec::new();
            for k in 0..heads {
                grads.extend(regression(k)?);
            }
            Ok(grads)
        },
        imitation,
    )
}

/// The bounding box of the recorded states, widened by 10% on each side.
fn data_box(points: &[(f32, f32, f32, f32)]) -> ([f32; 2], [f32; 2]) {
    let (mut lo, mut hi) = ([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]);
    for p in points {
        for (d, v) in [p.0, p.1].into_iter().enumerate() {
            lo[d] = lo[d].min(v);
            hi[d] = hi[d].max(v);
        }
    }
    for d in 0..2 {
        if lo[d] > hi[d] {
            (lo[d], hi[d]) = (-1.0, 1.0);
        }
        let margin = 0.1 * (hi[d] - lo[d]).max(1e-3);
        lo[d] -= margin;
        hi[d] += margin;
    }
    (lo, hi)
}

/// A uniform state in `[lo, hi]` with a uniform proposed action in `[-1, 1]^2`.
fn box_sample(rng: &mut ChaCha8Rng, lo: [f32; 2], hi: [f32; 2]) -> [f32; 4] {
    [
        rng.random_range(lo[0]..=hi[0]),
        rng.random_range(lo[1]..=hi[1]),
        rng.random_range(-1.0..=1.0),
        rng.random_range(-1.0..=1.0),
    ]
}

/// Write the model, `MODEL.fidelity.json` and `MODEL.vectors.txt` (one input per line: four
/// `f32` bit patterns in hex, the format `firmware-shield`'s `SHIELD_INPUTS` reads) beside it.
pub fn write_export(path: &Path, exported: &Exported) -> Result<()> {
    write_model_files(path, &exported.bytes, &exported.vectors, &exported.report)
}

/// The model at `path`, its inputs `MODEL.vectors.txt` (one per line, `f32` bit patterns in hex)
/// and its `report` as `MODEL.fidelity.json`, each written aside and renamed into place.
pub(crate) fn write_model_files(
    path: &Path,
    bytes: &[u8],
    vectors: &[impl AsRef<[f32]>],
    report: &impl Serialize,
) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(Error::io(dir))?;
    }
    write_atomic(path, bytes)?;
    let mut text = String::new();
    for v in vectors {
        let hex: Vec<String> = v.as_ref().iter().map(|x| format!("{:08x}", x.to_bits())).collect();
        text.push_str(&hex.join(" "));
        text.push('\n');
    }
    write_atomic(&path.with_extension("vectors.txt"), text.as_bytes())?;
    // Last: a pipeline keeps an export whose fidelity report is there.
    let json = serde_json::to_string_pretty(report)
        .map_err(|e| Error::Internal(format!("serialising the fidelity report: {e}")))?;
    write_atomic(&path.with_extension("fidelity.json"), json.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_distr::{Distribution, StandardNormal};

    /// The clustered standard error against a hand computation: clusters (n, same) of (4, 4),
    /// (4, 2), (2, 2) give the ratio 0.8, residuals 0.8, -1.2, 0.4, whose squares sum to 2.24;
    /// sqrt(2.24 / 6) / (10 / 3).
    #[test]
    fn clustered_standard_error_is_the_ratio_estimators() {
        let clusters = [(0, 4, 4), (1, 4, 2), (2, 2, 2)];
        let se = clustered_se(0.8, &clusters).unwrap();
        assert!((se - (2.24f64 / 6.0).sqrt() / (10.0 / 3.0)).abs() < 1e-12, "{se}");
        assert_eq!(clustered_se(1.0, &[(0, 5, 5), (1, 3, 3)]), Some(0.0));
        assert_eq!(clustered_se(0.5, &[(0, 4, 2)]), None);
        // compare_on clusters by the episode numbers it is given.
        let rows = [[0.0f32; 4]; 10];
        let episodes = [0, 0, 0, 0, 1, 1, 1, 1, 2, 2];
        let inputs = || rows.iter().map(|r| (&r[..2], &r[2..]));
        let shield = shared_model::golden::golden_networks(0.5);
        let views = shield.views();
        let fixed = views.shield::<MAX_WIDTH>().unwrap();
        let same = compare_on(inputs(), &episodes, 0.5, |o, a| fixed.decide(o, a), |o, a| fixed.decide(o, a));
        assert_eq!((same.decision_agreement, same.decision_agreement_se), (1.0, Some(0.0)));
    }

    /// Two shields whose thresholds differ by less than the margin disagree only on inputs
    /// within the margin of the reference's threshold: the agreement clear of it is complete,
    /// the whole agreement is not.
    #[test]
    fn disagreements_within_the_margin_of_the_threshold_are_told_apart() {
        let inputs = shared_model::golden::golden_inputs();
        let reference_networks = shared_model::golden::golden_networks(0.0);
        let views = reference_networks.views();
        let probe = views.shield::<MAX_WIDTH>().unwrap();
        // A threshold at the median critic value of the inputs, so some lie within the band.
        let mut qs: Vec<f32> = inputs.iter().filter_map(|(o, a)| probe.decide(o, a).q_value).collect();
        qs.sort_by(f32::total_cmp);
        let t = qs[qs.len() / 2];
        let (lower, reference) =
            (shared_model::golden::golden_networks(t - 0.005), shared_model::golden::golden_networks(t));
        let (lower_views, reference_views) = (lower.views(), reference.views());
        let (a, b) = (lower_views.shield::<MAX_WIDTH>().unwrap(), reference_views.shield::<MAX_WIDTH>().unwrap());
        let episodes: Vec<u32> = (0..inputs.len() as u32).map(|k| k / 10).collect();
        let rows = || inputs.iter().map(|(o, a)| (&o[..], &a[..]));
        let agreement = compare_on(rows(), &episodes, t, |o, x| a.decide(o, x), |o, x| b.decide(o, x));
        let clear = agreement.clear_of_threshold.unwrap();
        assert!(agreement.decision_agreement < 1.0, "{agreement:?}");
        assert_eq!(clear.agreement, 1.0, "{agreement:?}");
        assert!(clear.share > 0.5 && clear.share < 1.0, "{agreement:?}");
        assert_eq!(clear.margin, CLEAR_MARGIN);
    }

    /// The written-out distillation passes compute the gradients of candle's autograd graph of
    /// the same losses, for one and for two critic heads, with and without the policy's input
    /// normalisation.
    #[test]
    fn distill_gradients_match_autograd() {
        let device = Device::Cpu;
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (rows, batch) = (40usize, 24usize);
        let mut n = || -> f32 { StandardNormal.sample(&mut rng) };
        let data: Vec<f32> = (0..rows * 4).map(|_| n()).collect();
        let targets = DistillTargets {
            q: [(0..rows).map(|_| n()).collect(), (0..rows).map(|_| n()).collect()],
            action: (0..rows * 2).map(|_| n().tanh() * 0.4).collect(),
            weight: (0..rows).map(|_| 1.0 + n().abs()).collect(),
            max_action: vec![0.5, 0.5],
        };
        let picked: Vec<u32> = (0..batch as u32).map(|k| (k * 7) % rows as u32).collect();
        let x = Tensor::from_vec(data, (rows, 4), &device).unwrap();
        let idx = Tensor::from_slice(&picked, batch, &device).unwrap();
        let (obs, act) = (
            x.narrow(1, 0, 2).unwrap().contiguous().unwrap().index_select(&idx, 0).unwrap(),
            x.narrow(1, 2, 2).unwrap().contiguous().unwrap().index_select(&idx, 0).unwrap(),
        );
        let column = |v: &[f32]| -> Tensor {
            let picked: Vec<f32> = picked.iter().map(|&r| v[r as usize]).collect();
            Tensor::from_vec(picked, (batch, 1), &device).unwrap()
        };
        for (heads, normalised) in [(2, true), (1, false)] {
            let mut rng = ChaCha8Rng::seed_from_u64(9);
            let critic = TwinCritic::new(2, 2, 12, 2, &mut rng, &device).unwrap();
            let mut policy = SafetyPolicy::new(2, &[0.5, 0.5], 10, 2, 0.1, &mut rng, &device).unwrap();
            if normalised {
                policy = policy.with_input_norm([0.3, -0.2], [1.5, 0.7]).unwrap();
            }
            let (critic_grads, policy_grads) =
                distill_gradients(&critic, heads, &policy, &obs, &act, &targets, &picked).unwrap();

            let input = TwinCritic::input(&obs, &act).unwrap();
            let mut loss = Tensor::zeros((), candle_core::DType::F32, &device).unwrap();
            let mut critic_vars = Vec::new();
            for k in 0..heads {
                let q = critic.heads[k].forward(&input, false).unwrap();
                let err = (q - column(&targets.q[k])).unwrap();
                let head_loss = (err.sqr().unwrap() * column(&targets.weight)).unwrap().mean_all().unwrap();
                loss = (loss + head_loss).unwrap();
                critic.heads[k].vars("q", &mut critic_vars);
            }
            let wanted_action: Vec<f32> =
                picked.iter().flat_map(|&r| targets.action[2 * r as usize..2 * r as usize + 2].to_vec()).collect();
            let wanted_action = Tensor::from_vec(wanted_action, (batch, 2), &device).unwrap();
            let err = (policy.mean(&obs, false).unwrap() - wanted_action).unwrap();
            let policy_loss = (err.sqr().unwrap().mean_all().unwrap() * 4.0).unwrap();
            let mut policy_vars = Vec::new();
            policy.net.vars("p", &mut policy_vars);

            let check =
                |grads: &[Tensor], vars: &[(String, candle_core::Var)], store: &candle_core::backprop::GradStore| {
                    assert_eq!(grads.len(), vars.len());
                    for (g, (name, var)) in grads.iter().zip(vars) {
                        let reference =
                            store.get(var.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
                        let fused = g.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                        let scale = reference.iter().fold(1e-3f32, |m, v| m.max(v.abs()));
                        let worst = fused.iter().zip(&reference).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
                        assert!(worst < 1e-5 * scale, "{name} ({heads} heads): differs by {worst} of {scale}");
                    }
                };
            check(&critic_grads, &critic_vars, &loss.backward().unwrap());
            check(&policy_grads, &policy_vars, &policy_loss.backward().unwrap());
        }
    }
}
