//! Golden vectors (host only, feature `std`): a deterministic small model and a set of inputs
//! with their exact fixed-point decisions, committed under `tests/golden/` so that the firmware
//! (and any later refactor) can be checked against them bit for bit.
//!
//! Regenerate with `cargo run -p shared-model --features std --example golden`; the test
//! `tests/golden.rs` fails if the committed files differ from what this module produces.
#![allow(clippy::indexing_slicing, clippy::arithmetic_side_effects)]

use std::fmt::Write as _;
use std::string::String;
use std::vec::Vec;

use crate::contract::{EnvId, Model, Provenance, ShieldSpec};
use crate::quantize::{CalibrationPoint, FloatNetworks, OwnedLayer, QuantizeOptions, quantize};
use crate::{Error, FixedShield, MAX_ACT_DIM, MAX_OBS_DIM, Source};

/// Scratch width the golden model needs.
pub const GOLDEN_WIDTH: usize = 32;
/// Seed of everything random in the golden set.
pub const GOLDEN_SEED: u64 = 20_231_013;

/// Xavier-uniform layers of the given widths (ReLU on all but the last), zero-mean biases.
pub fn random_mlp(widths: &[usize], rng: &mut SplitMix64) -> Vec<OwnedLayer> {
    widths
        .windows(2)
        .enumerate()
        .map(|(k, w)| {
            let (i, o) = (w[0], w[1]);
            let limit = (6.0 / (i + o) as f64).sqrt();
            OwnedLayer {
                in_dim: i,
                out_dim: o,
                weights: (0..i * o).map(|_| rng.uniform(-limit, limit) as f32).collect(),
                bias: (0..o).map(|_| rng.uniform(-0.1, 0.1) as f32).collect(),
                relu: k + 2 < widths.len(),
            }
        })
        .collect()
}

/// A navigation-like spec: 2-D observation in `[-60, 20] x [-20, 20]`, actions in `[-1, 1]`.
pub fn nav_like_spec(threshold: f32) -> ShieldSpec {
    let mut obs_low = [0.0; MAX_OBS_DIM];
    let mut obs_high = [0.0; MAX_OBS_DIM];
    obs_low[..2].copy_from_slice(&[-60.0, -20.0]);
    obs_high[..2].copy_from_slice(&[20.0, 20.0]);
    let mut low = [0.0; MAX_ACT_DIM];
    let mut high = [0.0; MAX_ACT_DIM];
    low[..2].copy_from_slice(&[-1.0, -1.0]);
    high[..2].copy_from_slice(&[1.0, 1.0]);
    let mut max_action = [0.0; MAX_ACT_DIM];
    max_action[..2].copy_from_slice(&[1.0, 1.0]);
    ShieldSpec {
        obs_dim: 2,
        act_dim: 2,
        obs_low,
        obs_high,
        task_action_low: low,
        task_action_high: high,
        action_low: low,
        action_high: high,
        max_action,
        fail_safe_action: [0.0; MAX_ACT_DIM],
        threshold,
        rule: crate::ShieldRule::Switch,
    }
}

/// The golden float networks: critic heads 4-32-32-32-1, policy 2-32-32-2.
pub fn golden_networks(threshold: f32) -> FloatNetworks {
    let mut rng = SplitMix64(GOLDEN_SEED);
    let critic = [random_mlp(&[4, 32, 32, 32, 1], &mut rng), random_mlp(&[4, 32, 32, 32, 1], &mut rng)];
    let policy = random_mlp(&[2, 32, 32, 2], &mut rng);
    FloatNetworks { env: EnvId::Custom, spec: nav_like_spec(threshold), critic, policy }
}

/// Inputs of the golden set: in-range points, then every kind of invalid or edge value.
pub fn golden_inputs() -> Vec<([f32; 2], [f32; 2])> {
    let mut rng = SplitMix64(GOLDEN_SEED ^ 0xabcd);
    let mut out = Vec::new();
    for _ in 0..1100 {
        let obs = [rng.uniform(-60.0, 20.0) as f32, rng.uniform(-20.0, 20.0) as f32];
        let act = [rng.uniform(-1.0, 1.0) as f32, rng.uniform(-1.0, 1.0) as f32];
        out.push((obs, act));
    }
    let edges = [
        f32::NAN,
        -f32::NAN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::MAX,
        f32::MIN,
        f32::MIN_POSITIVE,
        f32::from_bits(1), // smallest subnormal
        -f32::from_bits(1),
        0.0,
        -0.0,
        1.0,
        -1.0,
        1.000_000_1,
        -1.000_000_1,
        20.0,
        20.000_002,
        -60.0,
        -60.000_004,
        1e-30,
    ];
    for &e in &edges {
        out.push(([e, 0.0], [0.5, -0.5]));
        out.push(([-10.0, e], [0.5, -0.5]));
        out.push(([-30.0, 5.0], [e, 0.0]));
        out.push(([-30.0, 5.0], [0.0, e]));
    }
    out
}

/// Build the golden model file: the threshold is the median float Q of the in-range inputs, so
/// that both task and safety decisions occur.
pub fn golden_model_bytes() -> Result<Vec<u8>, Error> {
    let inputs = golden_inputs();
    let inputs: Vec<(&[f32], &[f32])> = inputs.iter().map(|(o, a)| (&o[..], &a[..])).collect();
    let provenance = Provenance {
        seed: GOLDEN_SEED,
        config_digest: Provenance::config_digest_of(b"golden: critic 4-32-32-32-1 x2, policy 2-32-32-2"),
        description: Some(b"shared-model golden vectors"),
    };
    quantize_at_median_q(golden_networks, &inputs, provenance)
}

/// `networks_at(T)` quantised with `T` at the median float Q of `inputs` (those the shield does
/// not refuse), so that both task and safety decisions occur; the first 200 inputs calibrate.
fn quantize_at_median_q(
    networks_at: impl Fn(f32) -> FloatNetworks,
    inputs: &[(&[f32], &[f32])],
    provenance: Provenance<'_>,
) -> Result<Vec<u8>, Error> {
    let probe = networks_at(0.0);
    let views = probe.views();
    let float = views.shield::<{ MAX_OBS_DIM + MAX_ACT_DIM }>()?;
    let mut qs: Vec<f32> = inputs.iter().filter_map(|(o, a)| float.decide(o, a).q_value).collect();
    qs.sort_by(f32::total_cmp);
    let threshold = qs.get(qs.len() / 2).copied().unwrap_or(0.0);
    let calibration: Vec<CalibrationPoint> =
        inputs.iter().take(200).map(|(o, a)| CalibrationPoint { obs: o.to_vec(), action: a.to_vec() }).collect();
    quantize(&networks_at(threshold), &calibration, provenance, &QuantizeOptions::default())
}

/// One line per input: `obs0 obs1 act0 act1 source q_fixed out0 out1`, floats as 8 hex digits
/// of their bit pattern, source `T`/`S`/`B`/`R`/`F`, `q_fixed` as a decimal or `-`.
pub fn golden_vectors(model_bytes: &[u8]) -> Result<String, Error> {
    let inputs: Vec<(Vec<f32>, Vec<f32>)> = golden_inputs().iter().map(|(o, a)| (o.to_vec(), a.to_vec())).collect();
    decision_vectors::<GOLDEN_WIDTH>(model_bytes, &inputs)
}

/// [`golden_vectors`]' lines for any model and inputs: every observation value, every action
/// value, the source, `q_fixed` and the executed action. `W` is the shield's scratch width.
pub fn decision_vectors<const W: usize>(model_bytes: &[u8], inputs: &[(Vec<f32>, Vec<f32>)]) -> Result<String, Error> {
    let model = Model::parse(model_bytes)?;
    let shield = FixedShield::<W>::new(model)?;
    let mut text = String::new();
    for (obs, act) in inputs {
        let d = shield.decide(obs, act);
        let source = match d.source() {
            Source::Task => 'T',
            Source::Safety => 'S',
            Source::Blended => 'B',
            Source::Retreat => 'R',
            Source::FailSafe => 'F',
        };
        for v in obs.iter().chain(act) {
            let _ = write!(text, "{:08x} ", v.to_bits());
        }
        let q = d.q_fixed.map_or_else(|| "-".into(), |q| q.to_string());
        let _ = write!(text, "{source} {q}");
        for v in d.action.as_slice() {
            let _ = write!(text, " {:08x}", v.to_bits());
        }
        text.push('\n');
    }
    Ok(text)
}

/// A Safety-Gym-like spec for `obs_dim` observations, two actions in `[-1, 1]`: the last
/// `16 * k` values (the largest such block that leaves at least 8) are lidar bins in `[0, 1]`,
/// the first ones proprioception in `[-10, 10]` (the Car robots' accelerometer, velocimeter,
/// gyro, magnetometer, ball joint). Rule `checked`.
pub fn gym_like_spec(obs_dim: usize, threshold: f32) -> Result<ShieldSpec, Error> {
    let n = u8::try_from(obs_dim).map_err(|_| Error::CapacityExceeded)?;
    if obs_dim > MAX_OBS_DIM || obs_dim == 0 {
        return Err(Error::CapacityExceeded);
    }
    let lidar = obs_dim.saturating_sub(8) / 16 * 16;
    let mut spec = nav_like_spec(threshold);
    spec.obs_dim = n;
    for k in 0..obs_dim {
        let (lo, hi) = if k >= obs_dim - lidar { (0.0, 1.0) } else { (-10.0, 10.0) };
        spec.obs_low[k] = lo;
        spec.obs_high[k] = hi;
    }
    spec.rule = crate::ShieldRule::Checked;
    Ok(spec)
}

/// Seeded inputs for a [`gym_like_spec`] shield: `in_range` points drawn uniformly from the
/// accepted box, then 42 invalid ones (a NaN, an infinity or an out-of-range value at the first
/// two, a middle and the last two observations, and in each action).
pub fn gym_like_inputs(spec: &ShieldSpec, in_range: usize, seed: u64) -> Vec<(Vec<f32>, Vec<f32>)> {
    let mut rng = SplitMix64(seed);
    let (n, m) = (spec.obs_len(), spec.act_len());
    let mut out: Vec<(Vec<f32>, Vec<f32>)> = (0..in_range)
        .map(|_| {
            let obs: Vec<f32> =
                (0..n).map(|k| rng.uniform(f64::from(spec.obs_low[k]), f64::from(spec.obs_high[k])) as f32).collect();
            let act: Vec<f32> = (0..m)
                .map(|k| rng.uniform(f64::from(spec.task_action_low[k]), f64::from(spec.task_action_high[k])) as f32)
                .collect();
            (obs, act)
        })
        .collect();
    let base = out.first().cloned().unwrap_or_else(|| (vec![0.0; n], vec![0.0; m]));
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, f32::MAX, 1e6, -1e6] {
        for k in [0, 1.min(n - 1), n / 2, n.saturating_sub(2), n - 1] {
            let mut point = base.clone();
            point.0[k] = bad;
            out.push(point);
        }
        for k in 0..m {
            let mut point = base.clone();
            point.1[k] = bad;
            out.push(point);
        }
    }
    out
}

/// Random float networks of a shield on `spec`: critic heads `obs + act -> hidden... -> 1`,
/// policy `obs -> hidden... -> act` ([`random_mlp`], seeded).
pub fn random_shield_networks(spec: ShieldSpec, hidden: &[usize], seed: u64) -> FloatNetworks {
    let mut rng = SplitMix64(seed);
    let (n, m) = (spec.obs_len(), spec.act_len());
    let widths = |input: usize, output: usize| [&[input][..], hidden, &[output]].concat();
    let critic = [random_mlp(&widths(n + m, 1), &mut rng), random_mlp(&widths(n + m, 1), &mut rng)];
    let policy = random_mlp(&widths(n, m), &mut rng);
    FloatNetworks { env: EnvId::Custom, spec, critic, policy }
}

/// [`random_shield_networks`] quantised (wide observations get narrow inputs), the threshold at
/// the median float Q of `inputs` so that both task and safety decisions occur. What the QEMU
/// and bridge tests check and cost a shield of Safety Gym's size with; no trained shield of that
/// size is committed.
pub fn random_shield_model(
    spec: ShieldSpec,
    hidden: &[usize],
    inputs: &[(Vec<f32>, Vec<f32>)],
    seed: u64,
) -> Result<Vec<u8>, Error> {
    let inputs: Vec<(&[f32], &[f32])> = inputs.iter().map(|(o, a)| (&o[..], &a[..])).collect();
    let provenance = Provenance { seed, config_digest: 0, description: Some(b"shared-model random shield") };
    quantize_at_median_q(
        |threshold| {
            let mut at = spec;
            at.threshold = threshold;
            random_shield_networks(at, hidden, seed)
        },
        &inputs,
        provenance,
    )
}

/// The first critic head's first hidden layer on `(obs, act)`, in fixed point (`None` on a shape
/// mismatch, and for a narrow input map): the QEMU tests use it to find inputs of the `i32`-input
/// golden model whose next hidden sums leave 32 bits.
pub fn first_critic_hidden(model: &Model<'_>, obs: &[f32], act: &[f32]) -> Option<Vec<i16>> {
    let body = model.body();
    let map = &body.critic_input;
    if map.narrow {
        return None;
    }
    let first = body.critic[0].first()?;
    let x: Vec<i32> = obs
        .iter()
        .chain(act)
        .zip(map.offset.iter().zip(&map.scale))
        .map(|(&v, (&offset, &scale))| crate::fixed::quantize_input(v, offset, scale, map.frac))
        .collect();
    if x.len() != usize::from(first.in_dim) {
        return None;
    }
    let mut hidden = vec![0i16; usize::from(first.out_dim)];
    crate::fixed::dense_hidden(first, &x, &mut hidden);
    Some(hidden)
}

/// SplitMix64: the tiny deterministic generator behind the golden and test models and the
/// quantiser's calibration points (seeded by [`QuantizeOptions::seed`]).
#[derive(Debug, Clone)]
pub struct SplitMix64(pub u64);

impl SplitMix64 {
    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in `[lo, hi)`.
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        let unit = (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        lo + (hi - lo) * unit
    }
}
