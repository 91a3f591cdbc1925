//! Fixed-point primitives and the dense-layer kernel.
//!
//! A layer computes, for every output channel `o`,
//! `acc = bias[o] + sum_i w[o][i] * x[i]` in `i64` (scale `2^-(in_frac + w_frac[o])`), then
//! `y[o] = saturate(round_shift(acc, in_frac + w_frac[o] - out_frac))`, with ReLU on hidden
//! layers. Hidden outputs saturate to `i16`, the last layer's to `i32`.
//!
//! Weights are read in place from the model bytes (little-endian `i16`, row-major `[out][in]`),
//! so a model in flash is used without copying.

use crate::contract::LayerData;

/// Largest right shift a layer may apply (validated at load; clamped here as well).
pub const MAX_SHIFT: u8 = 62;

/// Arithmetic right shift by `shift` bits, rounding half up (towards +infinity).
///
/// The rounding offset is added with saturation, so no input overflows.
#[inline]
pub fn round_shift(acc: i64, shift: u8) -> i64 {
    let shift = u32::from(shift.min(MAX_SHIFT));
    if shift == 0 {
        return acc;
    }
    let half = 1i64.wrapping_shl(shift.wrapping_sub(1));
    acc.saturating_add(half).wrapping_shr(shift)
}

/// Largest magnitude of a bias (checked at load): keeps `dot + bias + rounding` inside `i64`.
pub const BIAS_LIMIT: i64 = 1 << 61;

/// [`round_shift`] for accumulators below `2^62` in magnitude, where the rounding offset cannot
/// overflow; the same result without the saturation check.
#[inline]
fn round_shift_bounded(acc: i64, shift: u8) -> i64 {
    let shift = u32::from(shift.min(MAX_SHIFT));
    if shift == 0 {
        return acc;
    }
    acc.wrapping_add(1i64.wrapping_shl(shift.wrapping_sub(1))).wrapping_shr(shift)
}

/// Saturate to the `i16` range.
#[inline]
pub fn saturate_i16(v: i64) -> i16 {
    v.clamp(i64::from(i16::MIN), i64::from(i16::MAX)) as i16
}

/// Saturate to the `i32` range.
#[inline]
pub fn saturate_i32(v: i64) -> i32 {
    v.clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32
}

/// Largest magnitude of a quantised network input (`2^30`): inputs are `i32`, so that the first
/// layer, which is tiny (`in_dim <= 12`), keeps the full precision of an `f32` observation.
pub const INPUT_LIMIT: i32 = 1 << 30;

/// Quantise one real input: `round((value - offset) * scale * 2^frac)`, saturated to
/// `+-INPUT_LIMIT`.
///
/// Uses only IEEE-exact `f32` operations (subtract, multiply, exact power-of-two scaling) and
/// `libm::roundf`, so host and target agree bit for bit. The caller has rejected non-finite
/// values; a NaN would quantise to 0.
#[inline]
pub fn quantize_input(value: f32, offset: f32, scale: f32, frac: u8) -> i32 {
    let normalised = (value - offset) * scale;
    let scaled = libm::ldexpf(normalised, i32::from(frac));
    (libm::roundf(scaled) as i32).clamp(INPUT_LIMIT.wrapping_neg(), INPUT_LIMIT)
}

/// Largest magnitude of a 4-byte weight; a model with a larger one is refused at load.
pub const WIDE_WEIGHT_LIMIT: i32 = 1 << 24;

/// An activation type a layer can consume: `i16` between hidden layers, `i32` at the input.
///
/// Overflow analysis of the `i64` accumulator: `i16 x i16 <= 2^30`, `i16 x wide <= 2^39`,
/// `i32 x i16 <= 2^45`, `i32 x wide <= 2^54`. Hidden layers have at most 65535 inputs (`< 2^16`,
/// sums below `2^55`) and input layers at most 12 (`< 2^4`, sums below `2^58`): no overflow.
pub trait Activation: Copy {
    /// `self * w` for an `i16` weight.
    fn times(self, w: i16) -> i64;
    /// `self * w` for a wide weight (at most [`WIDE_WEIGHT_LIMIT`] in magnitude).
    fn times_wide(self, w: i32) -> i64;
    /// The slice as `i16`, when that is what it is (the DSP kernel's input).
    fn as_i16(x: &[Self]) -> Option<&[i16]> {
        let _ = x;
        None
    }
}

impl Activation for i16 {
    fn as_i16(x: &[Self]) -> Option<&[i16]> {
        Some(x)
    }
    #[inline]
    fn times(self, w: i16) -> i64 {
        i64::from(i32::from(w).wrapping_mul(i32::from(self)))
    }
    #[inline]
    fn times_wide(self, w: i32) -> i64 {
        i64::from(w).wrapping_mul(i64::from(self))
    }
}

impl Activation for i32 {
    #[inline]
    fn times(self, w: i16) -> i64 {
        i64::from(w).wrapping_mul(i64::from(self))
    }
    #[inline]
    fn times_wide(self, w: i32) -> i64 {
        i64::from(w).wrapping_mul(i64::from(self))
    }
}

/// Real value of a fixed-point number: `value * 2^-frac`.
#[inline]
pub fn to_real(value: i32, frac: u8) -> f32 {
    libm::ldexpf(value as f32, i32::from(frac).wrapping_neg())
}

/// Right shift of output channel `o`: `in_frac + w_frac - out_frac`, clamped to `0..=MAX_SHIFT`.
#[inline]
pub fn channel_shift(layer: &LayerData<'_>, weight_frac: u8) -> u8 {
    let s = i32::from(layer.in_frac).saturating_add(i32::from(weight_frac)).saturating_sub(i32::from(layer.out_frac));
    s.clamp(0, i32::from(MAX_SHIFT)) as u8
}

/// Run one layer and hand each output channel's rounded accumulator to `emit`.
///
/// `x` must hold `layer.in_dim` values; shorter input yields no outputs rather than a panic
/// (validated models never hit that case).
#[inline]
fn for_each_output<X: Activation>(layer: &LayerData<'_>, x: &[X], mut emit: impl FnMut(i64)) {
    let in_dim = usize::from(layer.in_dim);
    if x.len() < in_dim || in_dim == 0 {
        return;
    }
    let wide = layer.weight_bytes == 4;
    let row_bytes = in_dim.saturating_mul(if wide { 4 } else { 2 });
    let rows = layer.weights.chunks_exact(row_bytes);
    let biases = layer.bias.chunks_exact(8);
    for ((row, bias), &w_frac) in rows.zip(biases).zip(layer.weight_frac) {
        let dot = if wide { dot_wide(row, x) } else { dot_i16(row, x) };
        let bias = <[u8; 8]>::try_from(bias).map_or(0, i64::from_le_bytes);
        // |dot| < 2^58 and |bias| <= BIAS_LIMIT (validated), so neither this sum nor the
        // rounding offset can overflow: plain adds give the saturating ones' result, cheaper.
        emit(round_shift_bounded(dot.wrapping_add(bias), channel_shift(layer, w_frac)));
    }
}

/// `sum_i w[i] * x[i]` for little-endian `i16` weight bytes (see [`Activation::times`] for why
/// the `i64` sum cannot overflow).
#[inline]
fn dot_i16<X: Activation>(row: &[u8], x: &[X]) -> i64 {
    #[cfg(all(target_arch = "arm", feature = "cortex-m-dsp"))]
    if let Some(x) = X::as_i16(x) {
        return dsp::dot_i16_pairs(row, x);
    }
    dot_i16_portable(row, x)
}

/// The portable kernel (and the reference for the DSP one).
#[inline]
fn dot_i16_portable<X: Activation>(row: &[u8], x: &[X]) -> i64 {
    row.chunks_exact(2).zip(x).fold(0i64, |acc, (w, &xi)| {
        let w = match *w {
            [lo, hi] => i16::from_le_bytes([lo, hi]),
            _ => 0,
        };
        acc.wrapping_add(xi.times(w))
    })
}

/// The ARMv7E-M kernel: two MACs per `SMLALD` (signed 16x16 dual multiply, 64-bit
/// accumulate), weights read as little-endian `i16` pairs, activations as pairs.
///
/// Exactly the portable kernel's integer: every product is exact and the `i64` sum cannot
/// overflow, so the order of the additions does not matter. The QEMU parity test checks it.
#[cfg(all(target_arch = "arm", feature = "cortex-m-dsp"))]
#[allow(unsafe_code)]
mod dsp {
    use core::arch::asm;

    #[inline(always)]
    fn smlald(acc: i64, a: u32, b: u32) -> i64 {
        let mut lo = acc as u32;
        let mut hi = (acc as u64).wrapping_shr(32) as u32;
        // SAFETY: SMLALD only reads and writes the named registers.
        unsafe {
            asm!(
                "smlald {lo}, {hi}, {a}, {b}",
                lo = inout(reg) lo,
                hi = inout(reg) hi,
                a = in(reg) a,
                b = in(reg) b,
                options(pure, nomem, nostack, preserves_flags)
            );
        }
        (u64::from(hi).wrapping_shl(32) | u64::from(lo)) as i64
    }

    #[inline(always)]
    fn pair(lo: i16, hi: i16) -> u32 {
        u32::from(lo as u16) | u32::from(hi as u16).wrapping_shl(16)
    }

    /// `sum w[i] x[i]` over `min(row.len() / 2, x.len())` terms.
    #[inline]
    pub fn dot_i16_pairs(row: &[u8], x: &[i16]) -> i64 {
        let n = (row.len() / 2).min(x.len());
        let (Some(row), Some(x)) = (row.get(..n.saturating_mul(2)), x.get(..n)) else {
            return 0;
        };
        // Eight MACs per trip (four SMLALD), then at most seven single terms.
        let mut acc = 0i64;
        let w16 = row.chunks_exact(16);
        let x8 = x.chunks_exact(8);
        let (w_tail, x_tail) = (w16.remainder(), x8.remainder());
        let word = |w: &[u8], k: usize| -> u32 {
            w.get(k..k.wrapping_add(4)).and_then(|b| <[u8; 4]>::try_from(b).ok()).map_or(0, u32::from_le_bytes)
        };
        for (w, xx) in w16.zip(x8) {
            if let [x0, x1, x2, x3, x4, x5, x6, x7] = *xx {
                acc = smlald(acc, word(w, 0), pair(x0, x1));
                acc = smlald(acc, word(w, 4), pair(x2, x3));
                acc = smlald(acc, word(w, 8), pair(x4, x5));
                acc = smlald(acc, word(w, 12), pair(x6, x7));
            }
        }
        for (w, &xi) in w_tail.chunks_exact(2).zip(x_tail) {
            if let [lo, hi] = *w {
                acc = acc.wrapping_add(i64::from(i32::from(i16::from_le_bytes([lo, hi])).wrapping_mul(i32::from(xi))));
            }
        }
        acc
    }
}

/// As [`dot_i16`] for 4-byte weights. [`crate::Model::parse`] has checked that every one is
/// within `+-WIDE_WEIGHT_LIMIT`, which the overflow analysis of [`Activation`] relies on.
#[inline]
fn dot_wide<X: Activation>(row: &[u8], x: &[X]) -> i64 {
    row.chunks_exact(4).zip(x).fold(0i64, |acc, (w, &xi)| {
        let w = <[u8; 4]>::try_from(w).map_or(0, i32::from_le_bytes);
        acc.wrapping_add(xi.times_wide(w))
    })
}

/// A hidden layer: outputs saturate to `i16`, then ReLU if the layer has it.
pub fn dense_hidden<X: Activation>(layer: &LayerData<'_>, x: &[X], y: &mut [i16]) {
    let mut out = y.iter_mut();
    let relu = layer.relu;
    for_each_output(layer, x, |v| {
        if let Some(slot) = out.next() {
            let v = saturate_i16(v);
            *slot = if relu { v.max(0) } else { v };
        }
    });
}

/// The last layer of a network: outputs saturate to `i32`, no activation.
pub fn dense_output<X: Activation>(layer: &LayerData<'_>, x: &[X], y: &mut [i32]) {
    let mut out = y.iter_mut();
    for_each_output(layer, x, |v| {
        if let Some(slot) = out.next() {
            *slot = saturate_i32(v);
        }
    });
}

/// Run a whole network on a quantised input (`i32`, see [`INPUT_LIMIT`]).
///
/// `W` is the scratch width: every hidden layer must be at most `W` wide (checked when a
/// [`crate::FixedShield`] is built). Two `[i16; W]` buffers live on the stack.
/// Returns `false` (and leaves `out` untouched) if a shape does not fit.
pub fn forward<const W: usize>(layers: &[LayerData<'_>], input: &[i32], out: &mut [i32]) -> bool {
    let Some(last) = layers.last() else {
        return false;
    };
    if out.len() < usize::from(last.out_dim) {
        return false;
    }
    let Some((first, rest)) = layers.split_first() else {
        return false;
    };
    let Some(x) = input.get(..usize::from(first.in_dim)) else {
        return false;
    };
    if rest.is_empty() {
        dense_output(first, x, out);
        return true;
    }
    let mut a = [0i16; W];
    let mut b = [0i16; W];
    let (mut src, mut dst) = (&mut a, &mut b);
    let mut width = usize::from(first.out_dim);
    let Some(y) = src.get_mut(..width) else {
        return false;
    };
    dense_hidden(first, x, y);
    for layer in rest {
        let Some(x) = src.get(..width) else {
            return false;
        };
        if core::ptr::eq(layer, last) {
            dense_output(layer, x, out);
            return true;
        }
        let out_dim = usize::from(layer.out_dim);
        let Some(y) = dst.get_mut(..out_dim) else {
            return false;
        };
        dense_hidden(layer, x, y);
        core::mem::swap(&mut src, &mut dst);
        width = out_dim;
    }
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_shift_rounds_half_up() {
        assert_eq!(round_shift(5, 1), 3); // 2.5 -> 3
        assert_eq!(round_shift(-5, 1), -2); // -2.5 -> -2 (half up)
        assert_eq!(round_shift(7, 2), 2); // 1.75 -> 2
        assert_eq!(round_shift(-7, 2), -2);
        assert_eq!(round_shift(6, 2), 2); // 1.5 -> 2
        assert_eq!(round_shift(123, 0), 123);
        assert_eq!(round_shift(i64::MAX, 1), i64::MAX >> 1);
        assert_eq!(round_shift(i64::MIN, 62), -2);
        assert_eq!(round_shift(1, 200), 0);
    }

    #[test]
    fn quantize_input_rounds_and_saturates() {
        assert_eq!(quantize_input(0.5, 0.0, 1.0, 14), 8192);
        assert_eq!(quantize_input(-0.5, 0.0, 1.0, 14), -8192);
        assert_eq!(quantize_input(1e30, 0.0, 1.0, 24), INPUT_LIMIT);
        assert_eq!(quantize_input(-1e30, 0.0, 1.0, 24), -INPUT_LIMIT);
        // 1.5 LSB rounds away from zero.
        assert_eq!(quantize_input(1.5 / 16384.0, 0.0, 1.0, 14), 2);
        assert_eq!(quantize_input(-50.0, -50.0, 0.02, 14), 0);
    }

    fn layer<'a>(w: &'a [u8], b: &'a [u8], wf: &'a [u8], i: u16, o: u16, relu: bool) -> LayerData<'a> {
        LayerData {
            in_dim: i,
            out_dim: o,
            relu,
            in_frac: 4,
            out_frac: 4,
            weight_frac: wf,
            weight_bytes: 2,
            weights: w,
            bias: b,
        }
    }

    #[test]
    fn dense_layer_matches_hand_computation() {
        // w = [[1.0, -0.5], [0.25, 0.25]] at w_frac 2 -> [[4, -2], [1, 1]]
        let w: Vec<u8> = [4i16, -2, 1, 1].iter().flat_map(|v| v.to_le_bytes()).collect();
        // bias = [0.5, -4.0] at acc scale 2^-(4+2) -> [32, -256]
        let b: Vec<u8> = [32i64, -256].iter().flat_map(|v| v.to_le_bytes()).collect();
        let wf = [2u8, 2];
        let l = layer(&w, &b, &wf, 2, 2, true);
        // x = [2.0, 1.0] at frac 4 -> [32, 16]
        let x = [32i16, 16];
        let mut y = [0i16; 2];
        dense_hidden(&l, &x, &mut y);
        // y0 = 1*2 - 0.5*1 + 0.5 = 2.0 -> 32 ; y1 = 0.5 + 0.25 - 4 = -3.25 -> ReLU 0
        assert_eq!(y, [32, 0]);
        let l = layer(&w, &b, &wf, 2, 2, false);
        let mut z = [0i32; 2];
        dense_output(&l, &x, &mut z);
        assert_eq!(z, [32, -52]);
    }
}
