//! `host-trainer export` for a safety run in a Gymnasium environment: the shield distilled into
//! the compact size that fits the firmware's cycle budget at Safety Gym's observation sizes,
//! quantised into the same contract as the paper environments' shields, with a fidelity report.
//!
//! The data are recorded in the environment itself, through the bridge: episodes of the task
//! policy behind the paper-size float shield under AAA and under the random attack (Safety Gym's:
//! the action replaced by a uniform one) at rates 0 to 1. The compact networks regress the
//! paper-size ones on the recorded inputs and on the same observations with uniform actions
//! (`export::distill_on`, shared with the paper environments). The shield accepts the
//! observations the data span: each value's recorded range, widened by a tenth of it (lidar-like
//! values in `[0, 1]` are kept there), so an observation outside it fails safe.
//!
//! It differs from the paper environments' export in what it leaves to `eval`: the report holds
//! the agreement of the fixed point with the float networks, not Safety% by rate (an episode of
//! CarGoal1 takes seconds; `eval --env gym:...` measures those).

use std::path::Path;
use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use shared_model::contract::Provenance;
use shared_model::quantize::{CalibrationPoint, FloatNetworks, QuantizeOptions, quantize};
use shared_model::{EnvId, FixedShield, Model, Source};
use sim::bridge::{GymEnv, GymEpisodeConfig, run_gym_episode};
use sim::{ActMode, Attack, EnvName, Perturbation};

use super::export::{Agreement, ExportOptions, Size, distill_on};
use super::{MAX_WIDTH, float_networks_for, float_networks_of, gym_spec, open_gym_spec};
use crate::agents::gym::episode_seed;
use crate::agents::safety::{SafetyAgent, SafetyConfig};
use crate::agents::train::SacPolicy;
use crate::rl::nets::SafetyPolicy;
use crate::rl::sac::Sac;
use crate::{Error, Result};

/// The export's defaults in a Gymnasium environment, which `export` and the Gymnasium pipeline
/// share:
/// * the compact size: twin critic heads `obs+2 -> 16 -> 16 -> 1`, policy `obs -> 16 -> 16 -> 2`
///   (at Safety Gym's observation sizes the first layer dominates the cost, and these are the
///   shapes the firmware's cycle table measures there). With the checked rule its worst
///   decision costs 7,392 MACs at CarGoal1's 72 observations (about 30,300 Cortex-M4 cycles)
///   and 8,672 at CarButton1's 88 (about 33,900 of the 34,000 budget), measured in QEMU
///   (docs/firmware.md);
/// * a MAC budget of 8,700 (CarButton1's 88 observations at that size);
/// * 10,000 distillation steps on 2 rollout episodes per cell (a Safety Gym episode is 1,000
///   steps).
pub fn gym_export_defaults() -> ExportOptions {
    ExportOptions {
        compact_width: 16,
        compact_layers: 2,
        compact_heads: 2,
        compact_policy_width: 16,
        mac_budget: 8_700,
        distill_steps: 10_000,
        episodes: 2,
        ..ExportOptions::default()
    }
}

/// The export report in a Gymnasium environment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GymFidelityReport {
    /// Environment.
    pub env: EnvName,
    /// Settings.
    pub options: ExportOptions,
    /// Size of the model file, bytes.
    pub model_bytes: usize,
    /// Worst-case MACs per decision of the exported shield.
    pub macs: usize,
    /// Worst-case MACs of the paper-size shield.
    pub paper_macs: usize,
    /// Recorded inputs the networks were distilled and calibrated on, and held-out ones.
    pub points: (usize, usize),
    /// Exported fixed point vs the float networks it came from (held out).
    pub fixed_vs_float: Agreement,
    /// Exported fixed point vs the paper-size float shield (held out).
    pub fixed_vs_paper_float: Agreement,
    /// Distilled float networks vs the paper-size float shield (compact only).
    pub compact_float_vs_paper_float: Option<Agreement>,
    /// The accepted observation range, per value.
    pub obs_low: Vec<f32>,
    /// Upper bounds.
    pub obs_high: Vec<f32>,
    /// Wall time of the export, seconds.
    pub wall_s: f64,
}

/// A recorded shield input: the observation and the proposed (perturbed) action.
type Point = (Vec<f32>, [f32; 2]);

/// Export the shield of a safety run in a Gymnasium environment (`env` is its child).
pub fn export_gym(
    config: &SafetyConfig,
    agent: &SafetyAgent,
    task: &Arc<Sac>,
    adversary: &Arc<Sac>,
    env: &mut GymEnv,
    options: &ExportOptions,
) -> Result<(Vec<u8>, GymFidelityReport, Vec<Vec<f32>>)> {
    let started = std::time::Instant::now();
    let threshold = options.threshold as f32;
    let obs_dim = config.obs_dim;
    let open_spec = open_gym_spec(obs_dim, threshold)?;
    let paper = float_networks_for(EnvId::Custom, open_spec, &adversary.critic, &agent.policy, options.rule)?;
    let paper_views = paper.views();
    let paper_shield = paper_views.shield::<MAX_WIDTH>().map_err(model_err)?;

    let mut collect = |seed: u64| -> Result<(Vec<Point>, Vec<u32>)> {
        let (mut points, mut episodes) = (Vec::new(), Vec::new());
        for aaa in [true, false] {
            for rate in [0.0, 0.25, 0.5, 0.75, 1.0] {
                let attack = if aaa {
                    Attack::Aaa { adversary: Box::new(SacPolicy(adversary.clone())), mode: ActMode::Sampled }
                } else {
                    Attack::Replace
                };
                let mut perturbation = Perturbation::new(attack, rate, [-1.0; 2], [1.0; 2])?;
                for k in 0..options.episodes {
                    let run_seed = seed ^ ((k as u64) << 8) ^ ((rate * 4.0) as u64) ^ (u64::from(aaa) << 4);
                    let mut shield = paper_shield;
                    let record = run_gym_episode(
                        env,
                        &mut SacPolicy(task.as_ref()),
                        Some(&mut shield),
                        Some(&mut perturbation),
                        &GymEpisodeConfig { horizon: config.horizon, task_mode: ActMode::Deterministic },
                        episode_seed(run_seed, 0),
                        run_seed,
                    )?;
                    points.extend(record.steps.iter().map(|s| {
                        (s.obs.iter().map(|&v| v as f32).collect(), [s.perturbed[0] as f32, s.perturbed[1] as f32])
                    }));
                    super::export::number_episode(&mut episodes, points.len());
                }
            }
        }
        Ok((points, episodes))
    };
    let (train_points, _) = collect(options.seed)?;
    let (report_points, report_episodes) = collect(options.seed ^ (1 << 33))?;
    let (obs_low, obs_high) = data_bounds(&train_points, obs_dim);

    let mut rng = ChaCha8Rng::seed_from_u64(options.seed);
    let spec = gym_spec(&obs_low, &obs_high, threshold)?;
    let exported: FloatNetworks = match options.size {
        Size::Paper => float_networks_for(EnvId::Custom, spec, &adversary.critic, &agent.policy, options.rule)?,
        Size::Compact => {
            let mut inputs = Vec::with_capacity(train_points.len() * 3 * (obs_dim + 2));
            for (obs, action) in &train_points {
                inputs.extend_from_slice(obs);
                inputs.extend_from_slice(action);
                for _ in 0..2 {
                    inputs.extend_from_slice(obs);
                    inputs.extend([rng.random_range(-1.0..=1.0f32), rng.random_range(-1.0..=1.0f32)]);
                }
            }
            let max_action = agent.policy.max_action()?;
            let device = candle_core::Device::Cpu;
            let student = |rng: &mut ChaCha8Rng| -> Result<SafetyPolicy> {
                SafetyPolicy::new(obs_dim, &max_action, options.compact_policy_width, 2, 0.1, rng, &device)
            };
            let (critic, policy) =
                distill_on(&inputs, obs_dim, &adversary.critic, &agent.policy, student, &mut rng, options)?;
            float_networks_of(EnvId::Custom, spec, critic, &policy, options.rule)?
        }
    };
    let macs = exported.macs();
    if options.size == Size::Compact && macs > options.mac_budget {
        return Err(Error::Config(format!(
            "the compact shield costs {macs} MACs per decision, over the budget of {}: lower --compact-width",
            options.mac_budget
        )));
    }
    let calibration: Vec<CalibrationPoint> = train_points
        .iter()
        .step_by((train_points.len() / 4000).max(1))
        .map(|(obs, action)| CalibrationPoint { obs: obs.clone(), action: action.to_vec() })
        .collect();
    let quantize_options = QuantizeOptions { random_samples: 0, ..QuantizeOptions::default() };
    let description = format!(
        "{} {:?} shield, T = {}, safety run seed {}, adversary {} ({})",
        config.env, options.size, options.threshold, config.seed, config.adversary_run, config.adversary_checkpoint
    );
    let provenance =
        Provenance { seed: config.seed, config_digest: config.digest()?, description: Some(description.as_bytes()) };
    let bytes = quantize(&exported, &calibration, provenance, &quantize_options).map_err(model_err)?;

    let fixed = FixedShield::<MAX_WIDTH>::new(Model::parse(&bytes).map_err(model_err)?).map_err(model_err)?;
    let exported_views = exported.views();
    let exported_float = exported_views.shield::<MAX_WIDTH>().map_err(model_err)?;
    let held_out = || report_points.iter().map(|(o, a)| (o.as_slice(), a.as_slice()));
    let report = GymFidelityReport {
        env: config.env.clone(),
        options: options.clone(),
        model_bytes: bytes.len(),
        macs,
        paper_macs: paper.macs(),
        points: (train_points.len(), report_points.len()),
        fixed_vs_float: super::export::compare_on(
            held_out(),
            &report_episodes,
            threshold,
            |o, a| fixed.decide(o, a),
            |o, a| exported_float.decide(o, a),
        ),
        fixed_vs_paper_float: super::export::compare_on(
            held_out(),
            &report_episodes,
            threshold,
            |o, a| fixed.decide(o, a),
            |o, a| paper_shield.decide(o, a),
        ),
        compact_float_vs_paper_float: (options.size == Size::Compact).then(|| {
            super::export::compare_on(
                held_out(),
                &report_episodes,
                threshold,
                |o, a| exported_float.decide(o, a),
                |o, a| paper_shield.decide(o, a),
            )
        }),
        obs_low,
        obs_high,
        wall_s: started.elapsed().as_secs_f64(),
    };
    let vectors = parity_vectors(&fixed, &report_points, options.seed);
    drop(fixed);
    Ok((bytes, report, vectors))
}

/// Each observation value's recorded range, widened by a tenth of it (at least 1e-3) on each
/// side; a range inside `[0, 1]` (Safety Gym's lidars) stays within it.
fn data_bounds(points: &[Point], obs_dim: usize) -> (Vec<f32>, Vec<f32>) {
    let (mut lo, mut hi) = (vec![f32::INFINITY; obs_dim], vec![f32::NEG_INFINITY; obs_dim]);
    for (obs, _) in points {
        for (d, &v) in obs.iter().enumerate() {
            lo[d] = lo[d].min(v);
            hi[d] = hi[d].max(v);
        }
    }
    for d in 0..obs_dim {
        if lo[d] > hi[d] {
            (lo[d], hi[d]) = (-1.0, 1.0);
        }
        let unit = lo[d] >= 0.0 && hi[d] <= 1.0;
        let margin = 0.1 * (hi[d] - lo[d]).max(1e-2);
        lo[d] -= margin;
        hi[d] += margin;
        if unit {
            (lo[d], hi[d]) = (lo[d].max(0.0), hi[d].min(1.0));
        }
    }
    (lo, hi)
}

/// Up to 600 held-out inputs of each outcome and 40 invalid ones, shuffled (one row per input:
/// the observation, then the action).
fn parity_vectors(shield: &FixedShield<'_, MAX_WIDTH>, points: &[Point], seed: u64) -> Vec<Vec<f32>> {
    let row = |(obs, action): &Point| obs.iter().chain(action).copied().collect::<Vec<f32>>();
    let (mut task, mut safe) = (Vec::new(), Vec::new());
    for p in points {
        match shield.decide(&p.0, &p.1).source() {
            Source::Task => task.push(row(p)),
            s if s.intervened() => safe.push(row(p)),
            _ => {}
        }
    }
    let pick = |v: &[Vec<f32>]| v.iter().step_by((v.len() / 600).max(1)).take(600).cloned().collect::<Vec<_>>();
    let mut out = pick(&task);
    out.extend(pick(&safe));
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x9a1);
    if let Some(base) = out.first().cloned() {
        for k in 0..40 {
            let mut v = base.clone();
            let slot = rng.random_range(0..v.len());
            v[slot] = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 1e30][k % 4];
            out.push(v);
        }
    }
    for i in (1..out.len()).rev() {
        out.swap(i, rng.random_range(0..=i));
    }
    out
}

fn model_err(source: shared_model::Error) -> Error {
    Error::Model { context: "the exported shield".into(), source }
}

/// Write the model, `MODEL.fidelity.json` and `MODEL.vectors.txt` beside it (as
/// [`super::export::write_export`]).
pub fn write_gym_export(path: &Path, bytes: &[u8], report: &GymFidelityReport, vectors: &[Vec<f32>]) -> Result<()> {
    super::export::write_model_files(path, bytes, vectors, report)
}
