//! The quantiser (host only, feature `std`): float networks in, a model file out.
//!
//! Steps, per network:
//!
//! 1. **Input map.** Each input `v` in `[low, high]` (from the [`ShieldSpec`]) is normalised to
//!    `(v - mid) * 2 / (high - low)`, in `[-1, 1]`, as `i32` with [`QuantizeOptions::input_frac`]
//!    fraction bits, or, for a network of at least [`QuantizeOptions::narrow_inputs_from`] inputs,
//!    as `i16` with [`QuantizeOptions::narrow_input_frac`]. The first layer absorbs the map:
//!    `W' = W / scale` per column, `b' = b + W * mid`.
//! 2. **Weights.** Output channel `o` gets `w_frac[o] = floor(log2(32767 / max|W'[o]|))`: the
//!    largest power-of-two scale at which its row fits `i16`.
//! 3. **Activations.** The float network runs on calibration inputs (the caller's recorded
//!    states and actions, plus [`QuantizeOptions::random_samples`] uniform points of the input
//!    box); each layer's `out_frac` is the largest that holds `headroom * max|activation|`.
//!    Both critic heads share the smaller of their output scales, so `min` is taken in integers.
//! 4. **Bias** at the accumulator scale `2^-(in_frac + w_frac[o])`, as `i64`.
//!
//! All computation here is `f64`; only the resulting integers matter downstream.

// Host-only code, never on the decision path: indices come from shapes validated up front.
#![allow(clippy::indexing_slicing, clippy::arithmetic_side_effects)]

use std::vec::Vec;

use crate::contract::{EnvId, InputMap, LayerData, MAX_FRAC, ModelBody, Net, Provenance, ShieldSpec};
use crate::float::FloatLayer;
use crate::golden::SplitMix64;
use crate::{Error, FloatShield, MAX_IN_DIM};

/// A float layer that owns its parameters (`weights` row-major `[out][in]`).
#[derive(Debug, Clone, PartialEq)]
pub struct OwnedLayer {
    /// Input width.
    pub in_dim: usize,
    /// Output width.
    pub out_dim: usize,
    /// `out_dim * in_dim` weights.
    pub weights: Vec<f32>,
    /// `out_dim` biases.
    pub bias: Vec<f32>,
    /// ReLU after this layer.
    pub relu: bool,
}

impl OwnedLayer {
    /// Borrowed view for [`crate::float`].
    pub fn view(&self) -> FloatLayer<'_> {
        FloatLayer {
            in_dim: self.in_dim,
            out_dim: self.out_dim,
            weights: &self.weights,
            bias: &self.bias,
            relu: self.relu,
        }
    }
}

/// The float networks of a shield: the adversary's twin critic and the safety policy's mean.
#[derive(Debug, Clone, PartialEq)]
pub struct FloatNetworks {
    /// Environment.
    pub env: EnvId,
    /// Dimensions, bounds, threshold.
    pub spec: ShieldSpec,
    /// The twin critic heads (input: observation then action; output: 1); an empty second
    /// head makes a single-head critic (`Q` = the first head).
    pub critic: [Vec<OwnedLayer>; 2],
    /// The safety policy's mean network (input: observation; output: `act_dim`, before `tanh`).
    pub policy: Vec<OwnedLayer>,
}

/// Borrowed views of [`FloatNetworks`], from which a [`FloatShield`] is built.
#[derive(Debug, Clone)]
pub struct FloatViews<'a> {
    spec: ShieldSpec,
    critic: [Vec<FloatLayer<'a>>; 2],
    policy: Vec<FloatLayer<'a>>,
}

impl FloatNetworks {
    /// Layer views for the float shield.
    pub fn views(&self) -> FloatViews<'_> {
        fn view(net: &[OwnedLayer]) -> Vec<FloatLayer<'_>> {
            net.iter().map(OwnedLayer::view).collect()
        }
        FloatViews {
            spec: self.spec,
            critic: [view(&self.critic[0]), view(&self.critic[1])],
            policy: view(&self.policy),
        }
    }

    /// Multiply-accumulates of a worst-case decision: both critic heads once per critic
    /// evaluation of the rule, and the policy (as [`crate::contract::ModelBody::macs`]).
    pub fn macs(&self) -> usize {
        let critic: usize = self.critic.iter().flatten().map(|l| l.in_dim * l.out_dim).sum();
        let policy: usize = self.policy.iter().map(|l| l.in_dim * l.out_dim).sum();
        self.spec.rule.decision_macs(critic, policy)
    }
}

impl<'a> FloatViews<'a> {
    /// The float reference shield over these networks.
    pub fn shield<const W: usize>(&'a self) -> Result<FloatShield<'a, W>, Error> {
        FloatShield::new(self.spec, [&self.critic[0], &self.critic[1]], &self.policy)
    }
}

/// Quantiser settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QuantizeOptions {
    /// Fraction bits of the normalised inputs (`i32`; inputs are in `[-1, 1]`, 24 bits keep the
    /// full precision of an `f32` observation).
    pub input_frac: u8,
    /// Networks with at least this many inputs get narrow (`i16`) inputs and `i16` first-layer
    /// weights ([`InputMap::narrow`]): on wide observations the first layer dominates the
    /// decision's cost, and `i16` lets it run on the `SMLAD` kernel.
    pub narrow_inputs_from: usize,
    /// Fraction bits of narrow inputs: 14 holds the normalised `[-1, 1]` with a factor of two
    /// to spare, at a resolution of `2^-14`.
    pub narrow_input_frac: u8,
    /// Hidden activation ranges are `headroom * max` over the calibration data.
    pub hidden_headroom: f64,
    /// Last-layer ranges (Q values, policy means) get a wider margin: values outside the
    /// calibration data are likelier there and saturation would distort the threshold test.
    pub output_headroom: f64,
    /// Upper limit of last-layer fraction bits.
    pub max_output_frac: u8,
    /// Uniform random points of the input box added to the calibration data.
    pub random_samples: usize,
    /// Seed of those points.
    pub seed: u64,
}

impl Default for QuantizeOptions {
    fn default() -> Self {
        Self {
            input_frac: 24,
            narrow_inputs_from: 13,
            narrow_input_frac: 14,
            hidden_headroom: 1.25,
            output_headroom: 4.0,
            max_output_frac: 24,
            random_samples: 2048,
            seed: 0x5eed,
        }
    }
}

/// One calibration point: an observation and a proposed action.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationPoint {
    /// Observation (`obs_dim` values).
    pub obs: Vec<f32>,
    /// Proposed action (`act_dim` values).
    pub action: Vec<f32>,
}

/// Quantise `networks` into a complete model file.
pub fn quantize(
    networks: &FloatNetworks,
    calibration: &[CalibrationPoint],
    provenance: Provenance<'_>,
    options: &QuantizeOptions,
) -> Result<Vec<u8>, Error> {
    let spec = networks.spec;
    spec.validate()?;
    // Shapes are checked here once, before any arithmetic relies on them.
    networks.views().shield::<{ u16::MAX as usize }>()?;
    let (n, m) = (spec.obs_len(), spec.act_len());

    let critic_map = input_map(
        spec.obs_low.iter().take(n).chain(spec.task_action_low.iter().take(m)),
        spec.obs_high.iter().take(n).chain(spec.task_action_high.iter().take(m)),
        n + m,
        options,
    );
    // The policy's map is the critic's observation part (the contract requires it: a decision
    // quantises the observation once for both networks), narrow inputs included.
    let mut policy_map = critic_map;
    for (o, s) in policy_map.offset.iter_mut().zip(policy_map.scale.iter_mut()).skip(n) {
        (*o, *s) = (0.0, 0.0);
    }

    let mut rng = SplitMix64(options.seed);
    let mut critic_inputs = Vec::new();
    let mut policy_inputs = Vec::new();
    for p in calibration {
        if p.obs.len() != n || p.action.len() != m {
            return Err(Error::ShapeMismatch);
        }
        let raw: Vec<f64> = p.obs.iter().chain(&p.action).map(|&v| f64::from(v)).collect();
        critic_inputs.push(normalise(&raw, &critic_map));
        policy_inputs.push(normalise(&raw[..n], &policy_map));
    }
    for _ in 0..options.random_samples {
        let critic_point: Vec<f64> = (0..n + m).map(|_| rng.uniform(-1.0, 1.0)).collect();
        policy_inputs.push(critic_point[..n].to_vec());
        critic_inputs.push(critic_point);
    }

    let folded_a = fold_input(&networks.critic[0], &critic_map);
    let folded_p = fold_input(&networks.policy, &policy_map);
    let mut plan_a = plan(&folded_a, &critic_inputs, &critic_map, options);
    let plan_p = plan(&folded_p, &policy_inputs, &policy_map, options);
    // A single-head critic (an empty second head) keeps its head's output scale; twin heads end
    // on the smaller of theirs, so that `min` is taken in integers.
    let folded_b = fold_input(&networks.critic[1], &critic_map);
    let mut plan_b = (!folded_b.is_empty()).then(|| plan(&folded_b, &critic_inputs, &critic_map, options));
    if let Some(b) = plan_b.take() {
        let q_frac = plan_a.last_out_frac().min(b.last_out_frac());
        plan_a = plan_a.with_last_out_frac(q_frac);
        plan_b = Some(b.with_last_out_frac(q_frac));
    }

    let bytes_a = encode(&folded_a, &plan_a);
    let bytes_b = plan_b.as_ref().map(|b| encode(&folded_b, b));
    let bytes_p = encode(&folded_p, &plan_p);
    let head_b = match (&bytes_b, &plan_b) {
        (Some(bytes), Some(b)) => net_of(bytes, b)?,
        _ => Net::new(),
    };
    let body = ModelBody {
        env: networks.env,
        spec,
        critic_input: critic_map,
        policy_input: policy_map,
        critic: [net_of(&bytes_a, &plan_a)?, head_b],
        policy: net_of(&bytes_p, &plan_p)?,
        provenance,
    };
    body.to_bytes()
}

fn input_map<'a>(
    low: impl Iterator<Item = &'a f32>,
    high: impl Iterator<Item = &'a f32>,
    inputs: usize,
    options: &QuantizeOptions,
) -> InputMap {
    let narrow = inputs >= options.narrow_inputs_from;
    let frac = if narrow { options.narrow_input_frac } else { options.input_frac };
    let mut map = InputMap { offset: [0.0; MAX_IN_DIM], scale: [0.0; MAX_IN_DIM], frac, narrow };
    for ((o, s), (&lo, &hi)) in map.offset.iter_mut().zip(map.scale.iter_mut()).zip(low.zip(high)) {
        *o = (lo + hi) * 0.5;
        *s = 2.0 / (hi - lo);
    }
    map
}

fn normalise(raw: &[f64], map: &InputMap) -> Vec<f64> {
    raw.iter().zip(map.offset.iter().zip(&map.scale)).map(|(&v, (&o, &s))| (v - f64::from(o)) * f64::from(s)).collect()
}

/// A layer in `f64` with the input map folded into the first one.
struct FoldedLayer {
    in_dim: usize,
    weights: Vec<f64>,
    bias: Vec<f64>,
    relu: bool,
}

fn fold_input(net: &[OwnedLayer], map: &InputMap) -> Vec<FoldedLayer> {
    net.iter()
        .enumerate()
        .map(|(k, l)| {
            let mut weights: Vec<f64> = l.weights.iter().map(|&w| f64::from(w)).collect();
            let mut bias: Vec<f64> = l.bias.iter().map(|&b| f64::from(b)).collect();
            if k == 0 {
                for (row, b) in weights.chunks_exact_mut(l.in_dim).zip(bias.iter_mut()) {
                    for (w, (&o, &s)) in row.iter_mut().zip(map.offset.iter().zip(&map.scale)) {
                        *b += *w * f64::from(o);
                        *w /= f64::from(s);
                    }
                }
            }
            FoldedLayer { in_dim: l.in_dim, weights, bias, relu: l.relu }
        })
        .collect()
}

fn forward_f64(net: &[FoldedLayer], input: &[f64], mut observe: impl FnMut(usize, &[f64])) {
    let mut x = input.to_vec();
    for (k, l) in net.iter().enumerate() {
        let y: Vec<f64> = l
            .weights
            .chunks_exact(l.in_dim)
            .zip(&l.bias)
            .map(|(row, &b)| {
                let v = row.iter().zip(&x).fold(b, |acc, (w, xi)| acc + w * xi);
                if l.relu { v.max(0.0) } else { v }
            })
            .collect();
        observe(k, &y);
        x = y;
    }
}

/// Fraction bits chosen for one network.
struct Plan {
    /// Narrow inputs: the first layer's weights are `i16` too.
    narrow: bool,
    /// The first layer's width ([`InputMap::network_width`]: narrow inputs are padded).
    input_width: usize,
    in_frac: Vec<u8>,
    out_frac: Vec<u8>,
    weight_frac: Vec<Vec<u8>>,
}

impl Plan {
    fn last_out_frac(&self) -> u8 {
        self.out_frac.last().copied().unwrap_or(0)
    }

    fn with_last_out_frac(mut self, frac: u8) -> Self {
        if let Some(last) = self.out_frac.last_mut() {
            *last = frac;
        }
        self
    }
}

/// The input layer (index 0) of an `i32`-input network is small and sees the widest raw ranges:
/// it gets 4-byte weights with 23 significant bits; every other layer gets `i16`, and so does the
/// input layer of a narrow-input network.
fn wide_weights(layer: usize, narrow: bool) -> bool {
    layer == 0 && !narrow
}

fn weight_limit(layer: usize, narrow: bool) -> f64 {
    if wide_weights(layer, narrow) { f64::from(1u32 << 23) } else { 32767.0 }
}

fn weight_bytes(layer: usize, narrow: bool) -> u8 {
    if wide_weights(layer, narrow) { 4 } else { 2 }
}

/// `floor(log2(limit / value))`, clamped to `0..=cap`; `cap` when `value` is 0.
fn frac_for(value: f64, limit: f64, cap: u8) -> u8 {
    if value <= 0.0 || !value.is_finite() {
        return cap;
    }
    let f = (limit / value).log2().floor();
    f.clamp(0.0, f64::from(cap)) as u8
}

fn plan(net: &[FoldedLayer], inputs: &[Vec<f64>], map: &InputMap, options: &QuantizeOptions) -> Plan {
    let mut max_abs = vec![0f64; net.len()];
    for x in inputs {
        forward_f64(net, x, |k, y| {
            let m = y.iter().fold(0f64, |a, v| a.max(v.abs()));
            max_abs[k] = max_abs[k].max(m);
        });
    }
    let mut in_frac = Vec::new();
    let mut out_frac = Vec::new();
    let mut weight_frac = Vec::new();
    let mut frac = map.frac;
    let last = net.len() - 1;
    for (k, l) in net.iter().enumerate() {
        let wf: Vec<u8> = l
            .weights
            .chunks_exact(l.in_dim)
            .zip(&l.bias)
            // The accumulator scale in_frac + w_frac stays <= 48 so that biases up to 2^15 fit i64.
            .map(|(row, &b)| {
                let cap = MAX_FRAC.min(48 - frac);
                let max = row.iter().fold(0f64, |a, w| a.max(w.abs()));
                let fits = frac_for(max, weight_limit(k, map.narrow), cap);
                if k == 0 && map.narrow {
                    // Narrow inputs are at most 2^frac (the normalised range is [-1, 1]): with
                    // sum |w| + |b| below 2^30 at the accumulator scale, no partial sum of an
                    // accepted input leaves i32 (rounding adds at most half a unit per weight),
                    // so the 32-bit SMLAD kernel never hands the row to the 64-bit path and the
                    // worst decision's cost is the kernel's.
                    let sum = row.iter().fold(b.abs(), |a, w| a + w.abs());
                    fits.min(frac_for(sum, f64::from(1u32 << 30) / f64::from(frac).exp2(), cap))
                } else {
                    fits
                }
            })
            .collect();
        let min_wf = wf.iter().copied().min().unwrap_or(0);
        let of = if k == last {
            frac_for(max_abs[k] * options.output_headroom, f64::from(i32::MAX), options.max_output_frac)
        } else {
            frac_for(max_abs[k] * options.hidden_headroom, 32767.0, 15)
        };
        // Shifts must be non-negative: out_frac <= in_frac + w_frac for every channel.
        let of = of.min(frac + min_wf);
        in_frac.push(frac);
        out_frac.push(of);
        weight_frac.push(wf);
        frac = of;
    }
    let input_width = map.network_width(net.first().map_or(0, |l| l.in_dim));
    Plan { narrow: map.narrow, input_width, in_frac, out_frac, weight_frac }
}

struct LayerBytes {
    in_dim: u16,
    out_dim: u16,
    relu: bool,
    weights: Vec<u8>,
    bias: Vec<u8>,
}

fn encode(net: &[FoldedLayer], plan: &Plan) -> Vec<LayerBytes> {
    net.iter()
        .enumerate()
        .map(|(k, l)| {
            let (limit, bytes) = (weight_limit(k, plan.narrow), weight_bytes(k, plan.narrow));
            // The padding of narrow inputs weighs nothing.
            let width = if k == 0 { plan.input_width } else { l.in_dim };
            let mut weights = Vec::with_capacity(l.bias.len() * width * usize::from(bytes));
            let mut bias = Vec::with_capacity(l.bias.len() * 8);
            for ((row, &b), &wf) in l.weights.chunks_exact(l.in_dim).zip(&l.bias).zip(&plan.weight_frac[k]) {
                let padding = std::iter::repeat_n(&0.0, width - l.in_dim);
                for &w in row.iter().chain(padding) {
                    let q = (w * f64::from(wf).exp2()).round().clamp(-limit, limit);
                    if bytes == 4 {
                        weights.extend_from_slice(&(q as i32).to_le_bytes());
                    } else {
                        weights.extend_from_slice(&(q as i16).to_le_bytes());
                    }
                }
                let acc_frac = f64::from(plan.in_frac[k]) + f64::from(wf);
                let limit = crate::fixed::BIAS_LIMIT as f64;
                let q = (b * acc_frac.exp2()).round().clamp(-limit, limit) as i64;
                bias.extend_from_slice(&q.to_le_bytes());
            }
            LayerBytes { in_dim: width as u16, out_dim: l.bias.len() as u16, relu: l.relu, weights, bias }
        })
        .collect()
}

fn net_of<'a>(layers: &'a [LayerBytes], plan: &'a Plan) -> Result<Net<'a>, Error> {
    let mut net = Net::new();
    for (k, l) in layers.iter().enumerate() {
        net.push(LayerData {
            in_dim: l.in_dim,
            out_dim: l.out_dim,
            relu: l.relu,
            in_frac: plan.in_frac[k],
            out_frac: plan.out_frac[k],
            weight_frac: &plan.weight_frac[k],
            weight_bytes: weight_bytes(k, plan.narrow),
            weights: &l.weights,
            bias: &l.bias,
        })
        .map_err(|_| Error::CapacityExceeded)?;
    }
    Ok(net)
}
