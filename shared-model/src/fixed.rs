//! Fixed-point primitives and the dense-layer kernel.
//!
//! A layer computes, for every output channel `o`,
//! `acc = bias[o] + sum_i w[o][i] * x[i]` in `i64` (scale `2^-(in_frac + w_frac[o])`), then
//! `y[o] = saturate(round_shift(acc, in_frac + w_frac[o] - out_frac))`, with ReLU on hidden
//! layers. Hidden outputs saturate to `i16`, the last layer's to `i32`.
//!
//! Weights are read in place from the model bytes (little-endian `i16`, row-major `[out][in]`),
//! so a model in flash is used without copying.
//!
//! A layer runs in chunks of up to [`CHUNK`] rows, each in two steps: accumulators (bias first),
//! then their requantisation. The first step has a portable kernel and, with the `cortex-m-dsp`
//! feature on ARM, assembly kernels: `SMLALD` two rows at a time for the `i16` layers (1.375
//! instructions per MAC), `SMLAL` with the inputs in registers for a first layer of 2 or 4
//! inputs. Both produce the same integers because every product is exact and no `i64` sum can
//! overflow. The second step takes the 32-bit shortcuts of [`requantize_i32`], each equal to
//! [`round_shift`].
//!
//! A hidden ReLU layer on ARM first tries one more kernel, `dsp::relu_quads`: four rows at a time
//! in 32-bit accumulators (`SMLAD`, 1.25 instructions per MAC) with the requantisation fused in.
//! Its sums are the `i64` ones unless an `SMLAD` overflowed (the hardware's sticky Q flag says so)
//! or a bias does not fit `i32`; then the chunk is redone by the 64-bit kernels. Which path ran
//! never shows in the integers (QEMU parity tests, one of them on a model built to overflow).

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
    let scaled = scale_pow2(normalised, i32::from(frac));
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
    /// The slice as `i32`, when that is what it is (the wide kernel's input).
    fn as_i32(x: &[Self]) -> Option<&[i32]> {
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
    fn as_i32(x: &[Self]) -> Option<&[i32]> {
        Some(x)
    }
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
    scale_pow2(value as f32, i32::from(frac).wrapping_neg())
}

/// `x * 2^n`, exactly `libm::ldexpf(x, n)`: for `n` in the normal exponent range one multiply by
/// the exact power of two (correctly rounded, as `ldexpf`), which on the Cortex-M4F is one `VMUL`
/// instead of a library call; `ldexpf` itself outside it.
#[inline]
pub fn scale_pow2(x: f32, n: i32) -> f32 {
    if (-126..=127).contains(&n) {
        x * f32::from_bits((n.wrapping_add(127) as u32).wrapping_shl(23))
    } else {
        libm::ldexpf(x, n)
    }
}

/// Right shift of output channel `o`: `in_frac + w_frac - out_frac`, not yet clamped (validated
/// models keep it in `0..=MAX_SHIFT`; [`requantize`] clamps whatever reaches its general path).
#[inline]
pub fn channel_shift(layer: &LayerData<'_>, weight_frac: u8) -> i32 {
    i32::from(layer.in_frac).wrapping_add(i32::from(weight_frac)).wrapping_sub(i32::from(layer.out_frac))
}

/// `round_shift(acc, shift)` saturated to `i32`, for accumulators below `2^62` in magnitude.
///
/// Uses `floor((acc + 2^(s-1)) / 2^s) = floor((t + 1) / 2) = (t >> 1) + (t & 1)` with
/// `t = floor(acc / 2^(s-1))`, which cannot overflow, and takes `t` from one 32-bit word
/// whenever it can: from the high word when `s - 1 >= 32` (the first layer, whose inputs carry
/// 24 fraction bits), from the low word when the accumulator fits `i32` (every later layer).
/// Only a wide accumulator with a small shift needs the 64-bit shift. All three paths give
/// [`round_shift`]'s integer (tested).
#[inline]
pub fn requantize_i32(acc: i64, shift: u8) -> i32 {
    let shift = shift.min(MAX_SHIFT);
    if shift == 0 {
        return saturate_i32(acc);
    }
    let lo = acc as i32;
    let hi = (acc as u64).wrapping_shr(32) as i32;
    let s1 = u32::from(shift).wrapping_sub(1);
    let t = if s1 >= 32 {
        hi.wrapping_shr(s1.wrapping_sub(32))
    } else if hi == lo.wrapping_shr(31) {
        lo.wrapping_shr(s1)
    } else {
        let t = acc.wrapping_shr(s1);
        return saturate_i32(t.wrapping_shr(1).wrapping_add(t & 1));
    };
    t.wrapping_shr(1).wrapping_add(t & 1)
}

/// Saturation of a layer's outputs: the last layer's `i32`.
pub const SAT_I32: u8 = 0;
/// Saturation of a hidden layer without activation: `i16`.
pub const SAT_I16: u8 = 1;
/// Saturation of a hidden layer with ReLU: `0..=i16::MAX` (one `USAT` on ARM).
pub const SAT_RELU: u8 = 2;

/// [`requantize_i32`], then the saturation `SAT` ([`SAT_I32`], [`SAT_I16`], [`SAT_RELU`]).
#[inline]
pub fn requantize<const SAT: u8>(acc: i64, shift: u8) -> i32 {
    if SAT == SAT_I32 { requantize_i32(acc, shift) } else { saturate::<SAT>(requantize_narrow(acc, i32::from(shift))) }
}

/// The saturation `SAT` of a requantised value.
#[inline(always)]
fn saturate<const SAT: u8>(v: i32) -> i32 {
    match SAT {
        SAT_I16 => v.clamp(i32::from(i16::MIN), i32::from(i16::MAX)),
        SAT_RELU => v.clamp(0, i32::from(i16::MAX)),
        _ => v,
    }
}

/// [`requantize_i32`] where only results inside `+-2^30` need to be exact (an `i16` output
/// saturates long before), for any `shift` (outside `0..=MAX_SHIFT` it is clamped).
/// `t = acc >> (s - 1)` takes 32-bit shifts: for `1 <= s - 1 <= 31` from both words (the first
/// layer's wide accumulators, whose shifts sit near 32), for `32 <= s - 1 <= 61` from the high
/// word alone; a `t` outside `i32` saturates to its sign (`|t| >= 2^31` means
/// `|result| >= 2^30`).
#[inline(always)]
fn requantize_narrow(acc: i64, shift: i32) -> i32 {
    let lo = acc as u32;
    let hi = (acc as u64).wrapping_shr(32) as i32;
    let s1 = shift.wrapping_sub(1) as u32;
    let t = if s1.wrapping_sub(1) < 31 {
        let t = (lo.wrapping_shr(s1) | (hi as u32).wrapping_shl(32u32.wrapping_sub(s1))) as i32;
        if hi.wrapping_shr(s1) != t.wrapping_shr(31) {
            return if hi < 0 { i32::MIN } else { i32::MAX };
        }
        t
    } else if s1.wrapping_sub(32) < 30 {
        hi.wrapping_shr(s1.wrapping_sub(32))
    } else {
        return requantize_narrow_edge(acc, shift);
    };
    t.wrapping_shr(1).wrapping_add(t & 1)
}

/// [`requantize_narrow`] for the shifts its fast paths leave: `<= 0` (none), 1, and beyond
/// [`MAX_SHIFT`] (clamped to it).
#[cold]
#[inline(never)]
fn requantize_narrow_edge(acc: i64, shift: i32) -> i32 {
    if shift <= 0 {
        return saturate_i32(acc);
    }
    if shift > i32::from(MAX_SHIFT) {
        return requantize_narrow(acc, i32::from(MAX_SHIFT));
    }
    // shift == 1: t = acc.
    let t = saturate_i32(acc);
    t.wrapping_shr(1).wrapping_add(t & 1)
}

/// The little-endian `i64` at `bytes[at..at + 8]` (0 if out of range, which validation excludes).
#[inline]
fn read_i64(bytes: &[u8], at: usize) -> i64 {
    bytes.get(at..at.wrapping_add(8)).and_then(|b| <[u8; 8]>::try_from(b).ok()).map_or(0, i64::from_le_bytes)
}

/// Rows per accumulate-then-requantise round of a layer: 256 bytes of `i64` accumulators on
/// the stack, whatever the layer's width.
const CHUNK: usize = 32;

/// `acc[o] = bias[o] + sum_i w[o][i] x[i]` for the rows of one chunk of a layer with `i16`
/// weights and activations (every layer after the first); returns how many rows it wrote. Rows
/// two at a time on ARMv7E-M (each activation pair is loaded once for both rows) and an odd last
/// row alone, the portable kernel elsewhere and for shapes the DSP kernels do not take.
#[inline]
fn accumulate_i16(rows: &[u8], row_bytes: usize, biases: &[u8], x: &[i16], acc: &mut [i64; CHUNK]) -> usize {
    #[cfg(all(target_arch = "arm", feature = "cortex-m-dsp"))]
    let done = dsp::accumulate_pairs(rows, row_bytes, biases, x, acc);
    #[cfg(not(all(target_arch = "arm", feature = "cortex-m-dsp")))]
    let done = 0usize;
    accumulate_rest(rows, row_bytes, biases, acc, done, |row, bias, slot| {
        #[cfg(all(target_arch = "arm", feature = "cortex-m-dsp"))]
        if dsp::accumulate_row(row, bias, x, slot) {
            return;
        }
        *slot = dot_i16_portable(row, x).wrapping_add(read_i64(bias, 0));
    })
}

/// As [`accumulate_i16`] for a layer with 4-byte weights and `i32` activations (the first layer
/// of a network): on ARMv7E-M the activations of a 2- or 4-input layer stay in registers and
/// each row is one `SMLAL` per input.
#[inline]
fn accumulate_wide(rows: &[u8], row_bytes: usize, biases: &[u8], x: &[i32], acc: &mut [i64; CHUNK]) -> usize {
    #[cfg(all(target_arch = "arm", feature = "cortex-m-dsp"))]
    let done = dsp::accumulate_wide(rows, row_bytes, biases, x, acc);
    #[cfg(not(all(target_arch = "arm", feature = "cortex-m-dsp")))]
    let done = 0usize;
    accumulate_rest(rows, row_bytes, biases, acc, done, |row, bias, slot| {
        *slot = dot_wide(row, x).wrapping_add(read_i64(bias, 0));
    })
}

/// The rows of a chunk from `done` on, one `row_kernel(row, bias bytes, accumulator)` call
/// each; returns the number of accumulators written in all.
#[inline(always)]
fn accumulate_rest(
    rows: &[u8],
    row_bytes: usize,
    biases: &[u8],
    acc: &mut [i64; CHUNK],
    mut done: usize,
    mut row_kernel: impl FnMut(&[u8], &[u8], &mut i64),
) -> usize {
    let start_row = done.saturating_mul(row_bytes);
    let start_bias = done.saturating_mul(8);
    let (Some(rows), Some(biases), Some(acc)) = (rows.get(start_row..), biases.get(start_bias..), acc.get_mut(done..))
    else {
        return done;
    };
    for ((row, bias), slot) in rows.chunks_exact(row_bytes).zip(biases.chunks_exact(8)).zip(acc.iter_mut()) {
        row_kernel(row, bias, slot);
        done = done.saturating_add(1);
    }
    done
}

/// [`requantize`] with the unclamped [`channel_shift`], and the fast path
/// inline: an accumulator that fits `i32` with a shift in `1..=32` needs one 32-bit shift.
#[inline(always)]
fn requantize_channel<const SAT: u8>(acc: i64, shift: i32) -> i32 {
    let lo = acc as i32;
    let hi = (acc as u64).wrapping_shr(32) as i32;
    let s1 = shift.wrapping_sub(1) as u32;
    if s1 < 32 && hi == lo.wrapping_shr(31) {
        let t = lo.wrapping_shr(s1);
        return saturate::<SAT>(t.wrapping_shr(1).wrapping_add(t & 1));
    }
    requantize_rare::<SAT>(acc, shift)
}

/// [`requantize_wide`] out of line: the rare accumulators of the `i16` layers that do not fit
/// `i32` (keeps the common path of the requantisation loop straight).
#[cold]
#[inline(never)]
fn requantize_rare<const SAT: u8>(acc: i64, shift: i32) -> i32 {
    requantize_wide::<SAT>(acc, shift)
}

/// [`requantize`] with an unclamped [`channel_shift`]: what the first layer's wide
/// accumulators take (their shifts sit near 32, see [`requantize_narrow`]).
#[inline(always)]
fn requantize_wide<const SAT: u8>(acc: i64, shift: i32) -> i32 {
    if SAT == SAT_I32 {
        return requantize_i32(acc, shift.clamp(0, i32::from(MAX_SHIFT)) as u8);
    }
    saturate::<SAT>(requantize_narrow(acc, shift))
}

/// The portable kernel (and the reference for the DSP one): `sum_i w[i] * x[i]` for
/// little-endian `i16` weight bytes (see [`Activation::times`] for why the `i64` sum cannot
/// overflow).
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

/// The ARMv7E-M kernel: two rows at a time, two MACs per `SMLALD` (signed 16x16 dual multiply,
/// 64-bit accumulate). Each trip of the inner loop loads eight activations (four words) once and
/// uses them for both rows: 22 instructions per 16 MACs. The loop over row pairs is in the same
/// assembly block (its state lives in a 16-byte stack frame), so nothing spills per pair.
///
/// Exactly the portable kernel's integers: every product is exact and the `i64` sums cannot
/// overflow, so the order of the additions does not matter. The QEMU parity test checks it.
#[cfg(all(target_arch = "arm", feature = "cortex-m-dsp"))]
#[allow(unsafe_code)]
mod dsp {
    use core::arch::asm;

    /// Accumulators of the first `2 * pairs` rows (bias included), for rows of a positive whole
    /// number of 8-term blocks (every hidden width of an exported model); returns the number of
    /// rows written, 0 when the shape does not qualify.
    #[inline]
    pub fn accumulate_pairs(
        rows: &[u8],
        row_bytes: usize,
        biases: &[u8],
        x: &[i16],
        acc: &mut super::Accumulators,
    ) -> usize {
        let n = row_bytes / 2;
        let pairs = rows.len().checked_div(row_bytes).unwrap_or(0).min(biases.len() / 8).min(super::CHUNK) / 2;
        if n == 0 || !n.is_multiple_of(8) || x.len() != n || pairs == 0 {
            return 0;
        }
        // SAFETY: for each of the `pairs` row pairs the block reads `n` activations of `x`,
        // `2 * row_bytes` bytes of `rows` and 16 bytes of `biases`, and writes 16 bytes of `acc`,
        // all in bounds (`2 * pairs` rows, biases and accumulators exist, checked above, and `n`
        // is a positive multiple of 8). It restores `sp` and writes only its named registers.
        // `LDR` accepts unaligned addresses on ARMv7-M (weights and biases sit at any offset of
        // the model bytes); `acc` is 8-byte aligned for `STRD`.
        unsafe {
            asm!(
                "sub sp, sp, #16",
                "str {xa}, [sp, #0]",
                "str {xb}, [sp, #4]",
                "str {wa}, [sp, #8]",
                "str {wb}, [sp, #12]",
                "1:",
                "ldr {xa}, [sp, #4]",
                "ldr {a0l}, [{xa}], #4",
                "ldr {a0h}, [{xa}], #4",
                "ldr {a1l}, [{xa}], #4",
                "ldr {a1h}, [{xa}], #4",
                "str {xa}, [sp, #4]",
                "ldr {xb}, [sp, #0]",
                "sub {xp}, {x_end}, {xb}",
                "mov {w0}, {w1}",
                "add {w1}, {w1}, {xb}",
                "2:",
                "ldr {xa}, [{xp}], #4",
                "ldr {xb}, [{xp}], #4",
                "ldr {wa}, [{w0}], #4",
                "ldr {wb}, [{w0}], #4",
                "smlald {a0l}, {a0h}, {wa}, {xa}",
                "smlald {a0l}, {a0h}, {wb}, {xb}",
                "ldr {wa}, [{w1}], #4",
                "ldr {wb}, [{w1}], #4",
                "smlald {a1l}, {a1h}, {wa}, {xa}",
                "smlald {a1l}, {a1h}, {wb}, {xb}",
                "ldr {xa}, [{xp}], #4",
                "ldr {xb}, [{xp}], #4",
                "ldr {wa}, [{w0}], #4",
                "ldr {wb}, [{w0}], #4",
                "smlald {a0l}, {a0h}, {wa}, {xa}",
                "smlald {a0l}, {a0h}, {wb}, {xb}",
                "ldr {wa}, [{w1}], #4",
                "ldr {wb}, [{w1}], #4",
                "smlald {a1l}, {a1h}, {wa}, {xa}",
                "smlald {a1l}, {a1h}, {wb}, {xb}",
                "cmp {xp}, {x_end}",
                "bne 2b",
                "ldr {xa}, [sp, #8]",
                "strd {a0l}, {a0h}, [{xa}], #8",
                "strd {a1l}, {a1h}, [{xa}], #8",
                "str {xa}, [sp, #8]",
                "ldr {xa}, [sp, #12]",
                "subs {xa}, {xa}, #1",
                "str {xa}, [sp, #12]",
                "bne 1b",
                "add sp, sp, #16",
                x_end = in(reg) x.as_ptr().wrapping_add(n),
                w1 = inout(reg) rows.as_ptr() => _,
                xa = inout(reg) row_bytes => _,
                xb = inout(reg) biases.as_ptr() => _,
                wa = inout(reg) acc.as_mut_ptr() => _,
                wb = inout(reg) pairs => _,
                xp = out(reg) _,
                w0 = out(reg) _,
                a0l = out(reg) _,
                a0h = out(reg) _,
                a1l = out(reg) _,
                a1h = out(reg) _,
            );
        }
        pairs.saturating_mul(2)
    }

    /// A ReLU layer's chunk, four rows at a time, with 32-bit accumulators and the
    /// requantisation fused in: one `SMLAD` (two 16 x 16 products plus a 32-bit accumulate) per
    /// weight pair, each activation word loaded once for the four rows (20 instructions per 16
    /// MACs), then per row `t = acc >> (s - 1)`, `(t >> 1) + (t & 1)`, `USAT #15`: exactly
    /// [`super::requantize_channel`] for `SAT_RELU`, because
    ///
    /// * the 32-bit sums are the `i64` ones: every bias of the chunk fits `i32` (checked per row)
    ///   and no `SMLAD` left `i32`, which it reports in the sticky Q flag (cleared before each
    ///   quad's sums, read after them: the `USAT`s set it too);
    /// * for an accumulator in `i32`, `ASR` by a register (which shifts by its low byte, and by
    ///   32 or more gives the sign) yields `round_shift`'s integer for every `s - 1` in
    ///   `0..=254` (for `s >= 33` both are 0); other shifts are refused per row.
    ///
    /// Otherwise it returns `false` and the caller runs the 64-bit kernel on the chunk (whatever
    /// this one wrote is overwritten), so the integers never depend on which path ran. Takes
    /// rows of a positive whole number of 4-term blocks and chunks of a positive multiple of 4
    /// rows; `false` (nothing written) for other shapes.
    #[inline]
    #[allow(clippy::too_many_arguments)]
    pub fn relu_quads(
        rows: &[u8],
        row_bytes: usize,
        biases: &[u8],
        fracs: &[u8],
        base: i32,
        x: &[i16],
        y: &mut [i16],
    ) -> bool {
        let n = row_bytes / 2;
        let count = rows.len().checked_div(row_bytes).unwrap_or(0).min(biases.len() / 8).min(fracs.len()).min(y.len());
        if n == 0 || !n.is_multiple_of(4) || x.len() != n || count == 0 || !count.is_multiple_of(4) {
            return false;
        }
        let status: u32;
        // SAFETY: for each of the `count / 4` row quads the block reads `n` activations of `x`
        // (`n` a positive multiple of 4), `4 * row_bytes` bytes of `rows`, 32 bytes of `biases`
        // and 4 of `fracs`, and writes 4 outputs of `y`, all in bounds (checked above). It
        // restores `sp` and writes only its named registers and the flags (Q included, which
        // nothing else reads). `LDR` accepts the unaligned addresses of weights and biases inside
        // the model bytes on ARMv7-M (`LDRD` would fault).
        unsafe {
            asm!(
                "sub sp, sp, #24",
                "str {a0}, [sp, #0]",
                "str {a1}, [sp, #4]",
                "str {a2}, [sp, #8]",
                "str {a3}, [sp, #12]",
                "str {xp}, [sp, #16]",
                "str {xv}, [sp, #20]",
                "movs {t}, #0",
                "msr APSR_nzcvq, {t}",
                "1:",
                "ldr {t}, [sp, #0]",
                "ldr {a0}, [{t}], #4",
                "ldr {xv}, [{t}], #4",
                "cmp {xv}, {a0}, asr #31",
                "bne 8f",
                "ldr {a1}, [{t}], #4",
                "ldr {xv}, [{t}], #4",
                "cmp {xv}, {a1}, asr #31",
                "bne 8f",
                "ldr {a2}, [{t}], #4",
                "ldr {xv}, [{t}], #4",
                "cmp {xv}, {a2}, asr #31",
                "bne 8f",
                "ldr {a3}, [{t}], #4",
                "ldr {xv}, [{t}], #4",
                "cmp {xv}, {a3}, asr #31",
                "bne 8f",
                "str {t}, [sp, #0]",
                "ldr {xp}, [sp, #12]",
                "add {wp2}, {wp}, {off}, lsl #1",
                "2:",
                "ldr {xv}, [{xp}], #4",
                "ldr {t}, [{wp}, {off}]",
                "smlad {a1}, {t}, {xv}, {a1}",
                "ldr {t}, [{wp2}, {off}]",
                "smlad {a3}, {t}, {xv}, {a3}",
                "ldr {t}, [{wp}], #4",
                "smlad {a0}, {t}, {xv}, {a0}",
                "ldr {t}, [{wp2}], #4",
                "smlad {a2}, {t}, {xv}, {a2}",
                "ldr {xv}, [{xp}], #4",
                "ldr {t}, [{wp}, {off}]",
                "smlad {a1}, {t}, {xv}, {a1}",
                "ldr {t}, [{wp2}, {off}]",
                "smlad {a3}, {t}, {xv}, {a3}",
                "ldr {t}, [{wp}], #4",
                "smlad {a0}, {t}, {xv}, {a0}",
                "ldr {t}, [{wp2}], #4",
                "smlad {a2}, {t}, {xv}, {a2}",
                "cmp {xp}, {x_end}",
                "bne 2b",
                // Overflow check now: the `USAT`s below set Q too (on saturation).
                "mrs {t}, apsr",
                "tst {t}, #0x08000000",
                "bne 8f",
                // Row 0 of the quad has advanced one row, row 2 (wp2) three: the next quad
                // starts one row after wp2.
                "add {wp}, {wp2}, {off}",
                "ldr {xp}, [sp, #16]",
                "ldr {wp2}, [sp, #4]",
                "ldr {xv}, [sp, #20]",
                "ldrb {t}, [{xp}], #1",
                "add {t}, {t}, {xv}",
                "cmp {t}, #254",
                "bhi 8f",
                "asr {a0}, {a0}, {t}",
                "and {t}, {a0}, #1",
                "add {a0}, {t}, {a0}, asr #1",
                "usat {a0}, #15, {a0}",
                "strh {a0}, [{wp2}], #2",
                "ldrb {t}, [{xp}], #1",
                "add {t}, {t}, {xv}",
                "cmp {t}, #254",
                "bhi 8f",
                "asr {a1}, {a1}, {t}",
                "and {t}, {a1}, #1",
                "add {a1}, {t}, {a1}, asr #1",
                "usat {a1}, #15, {a1}",
                "strh {a1}, [{wp2}], #2",
                "ldrb {t}, [{xp}], #1",
                "add {t}, {t}, {xv}",
                "cmp {t}, #254",
                "bhi 8f",
                "asr {a2}, {a2}, {t}",
                "and {t}, {a2}, #1",
                "add {a2}, {t}, {a2}, asr #1",
                "usat {a2}, #15, {a2}",
                "strh {a2}, [{wp2}], #2",
                "ldrb {t}, [{xp}], #1",
                "add {t}, {t}, {xv}",
                "cmp {t}, #254",
                "bhi 8f",
                "asr {a3}, {a3}, {t}",
                "and {t}, {a3}, #1",
                "add {a3}, {t}, {a3}, asr #1",
                "usat {a3}, #15, {a3}",
                "strh {a3}, [{wp2}], #2",
                "str {xp}, [sp, #16]",
                "str {wp2}, [sp, #4]",
                "movs {t}, #0",
                "msr APSR_nzcvq, {t}",
                "ldr {t}, [sp, #8]",
                "subs {t}, {t}, #1",
                "str {t}, [sp, #8]",
                "bne 1b",
                "movs {t}, #0",
                "b 9f",
                "8:",
                "movs {t}, #1",
                "9:",
                "add sp, sp, #24",
                x_end = in(reg) x.as_ptr().wrapping_add(n),
                off = in(reg) row_bytes,
                wp = inout(reg) rows.as_ptr() => _,
                a0 = inout(reg) biases.as_ptr() => _,
                a1 = inout(reg) y.as_mut_ptr() => _,
                a2 = inout(reg) count / 4 => _,
                a3 = inout(reg) x.as_ptr() => _,
                xp = inout(reg) fracs.as_ptr() => _,
                xv = inout(reg) base.wrapping_sub(1) => _,
                wp2 = out(reg) _,
                t = out(reg) status,
            );
        }
        status == 0
    }

    /// One row alone (the odd last row of a layer, e.g. a critic's single output), for rows of
    /// a positive whole number of 4-term blocks; `false` (nothing written) otherwise.
    #[inline]
    pub fn accumulate_row(row: &[u8], bias: &[u8], x: &[i16], slot: &mut i64) -> bool {
        let n = row.len() / 2;
        if n == 0 || !n.is_multiple_of(4) || x.len() != n || bias.len() < 8 {
            return false;
        }
        // SAFETY: reads `n` activations, `2 * n` weight bytes and 8 bias bytes, all in bounds
        // (checked above), and writes the one 8-byte-aligned `i64` behind `slot`.
        unsafe {
            asm!(
                "ldr {lo}, [{b}]",
                "ldr {hi}, [{b}, #4]",
                "1:",
                "ldr {xa}, [{xp}], #4",
                "ldr {xb}, [{xp}], #4",
                "ldr {wa}, [{w}], #4",
                "ldr {wb}, [{w}], #4",
                "smlald {lo}, {hi}, {wa}, {xa}",
                "smlald {lo}, {hi}, {wb}, {xb}",
                "cmp {xp}, {x_end}",
                "bne 1b",
                "strd {lo}, {hi}, [{slot}]",
                x_end = in(reg) x.as_ptr().wrapping_add(n),
                slot = in(reg) core::ptr::from_mut(slot),
                b = in(reg) bias.as_ptr(),
                xp = inout(reg) x.as_ptr() => _,
                w = inout(reg) row.as_ptr() => _,
                lo = out(reg) _,
                hi = out(reg) _,
                xa = out(reg) _,
                xb = out(reg) _,
                wa = out(reg) _,
                wb = out(reg) _,
            );
        }
        true
    }

    /// Accumulators of a chunk's rows (bias included) for a layer of 4-byte weights and two or
    /// four `i32` inputs, which stay in registers: one `SMLAL` (32 x 32 + 64 bits) per weight.
    /// Returns the number of rows written, 0 for any other shape.
    #[inline]
    pub fn accumulate_wide(
        rows: &[u8],
        row_bytes: usize,
        biases: &[u8],
        x: &[i32],
        acc: &mut super::Accumulators,
    ) -> usize {
        let count = rows.len().checked_div(row_bytes).unwrap_or(0).min(biases.len() / 8).min(super::CHUNK);
        if count == 0 || x.len().saturating_mul(4) != row_bytes {
            return 0;
        }
        // SAFETY (both blocks): for each of `count` rows the block reads `row_bytes` weight bytes
        // and 8 bias bytes and writes one 8-byte-aligned accumulator, all in bounds (`count`
        // rows, biases and accumulators exist, checked above); `x` has the 2 or 4 values read.
        match *x {
            [x0, x1, x2, x3] => unsafe {
                asm!(
                    "1:",
                    "ldr {lo}, [{b}], #4",
                    "ldr {hi}, [{b}], #4",
                    "ldr {w0}, [{w}], #4",
                    "ldr {w1}, [{w}], #4",
                    "smlal {lo}, {hi}, {w0}, {x0}",
                    "smlal {lo}, {hi}, {w1}, {x1}",
                    "ldr {w0}, [{w}], #4",
                    "ldr {w1}, [{w}], #4",
                    "smlal {lo}, {hi}, {w0}, {x2}",
                    "smlal {lo}, {hi}, {w1}, {x3}",
                    "strd {lo}, {hi}, [{a}], #8",
                    "subs {n}, {n}, #1",
                    "bne 1b",
                    x0 = in(reg) x0,
                    x1 = in(reg) x1,
                    x2 = in(reg) x2,
                    x3 = in(reg) x3,
                    b = inout(reg) biases.as_ptr() => _,
                    w = inout(reg) rows.as_ptr() => _,
                    a = inout(reg) acc.as_mut_ptr() => _,
                    n = inout(reg) count => _,
                    lo = out(reg) _,
                    hi = out(reg) _,
                    w0 = out(reg) _,
                    w1 = out(reg) _,
                );
            },
            [x0, x1] => unsafe {
                asm!(
                    "1:",
                    "ldr {lo}, [{b}], #4",
                    "ldr {hi}, [{b}], #4",
                    "ldr {w0}, [{w}], #4",
                    "ldr {w1}, [{w}], #4",
                    "smlal {lo}, {hi}, {w0}, {x0}",
                    "smlal {lo}, {hi}, {w1}, {x1}",
                    "strd {lo}, {hi}, [{a}], #8",
                    "subs {n}, {n}, #1",
                    "bne 1b",
                    x0 = in(reg) x0,
                    x1 = in(reg) x1,
                    b = inout(reg) biases.as_ptr() => _,
                    w = inout(reg) rows.as_ptr() => _,
                    a = inout(reg) acc.as_mut_ptr() => _,
                    n = inout(reg) count => _,
                    lo = out(reg) _,
                    hi = out(reg) _,
                    w0 = out(reg) _,
                    w1 = out(reg) _,
                );
            },
            _ => return 0,
        }
        count
    }
}

/// As [`dot_i16_portable`] for 4-byte weights. [`crate::Model::parse`] has checked that every one is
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
    hidden_with(layer, x, y, &mut [0; CHUNK]);
}

/// The last layer of a network: outputs saturate to `i32`, no activation.
pub fn dense_output<X: Activation>(layer: &LayerData<'_>, x: &[X], y: &mut [i32]) {
    output_with(layer, x, y, &mut [0; CHUNK]);
}

fn hidden_with<X: Activation>(layer: &LayerData<'_>, x: &[X], y: &mut [i16], acc: &mut Accumulators) {
    #[cfg(all(target_arch = "arm", feature = "cortex-m-dsp"))]
    if let Some(x) = X::as_i16(x)
        && relu_layer_dsp(layer, x, y, acc)
    {
        return;
    }
    if layer.relu {
        layer_into::<X, SAT_RELU, i16>(layer, x, y, acc, |v| v as i16);
    } else {
        layer_into::<X, SAT_I16, i16>(layer, x, y, acc, |v| v as i16);
    }
}

fn output_with<X: Activation>(layer: &LayerData<'_>, x: &[X], y: &mut [i32], acc: &mut Accumulators) {
    layer_into::<X, SAT_I32, i32>(layer, x, y, acc, |v| v);
}

/// Scratch accumulators of the `i16` layers, allocated once per network evaluation.
pub type Accumulators = [i64; CHUNK];

/// One layer into `y`. Layers with `i16` weights and activations: accumulators for up to
/// [`CHUNK`] rows (in `acc`), then their requantisation, chunk after chunk. Other layers (the
/// first, `i32` inputs): row by row. `x` must hold `layer.in_dim` values; shorter input yields no
/// outputs rather than a panic (validated models never hit that case).
#[inline]
fn layer_into<X: Activation, const SAT: u8, Y>(
    layer: &LayerData<'_>,
    x: &[X],
    y: &mut [Y],
    acc: &mut Accumulators,
    cast: fn(i32) -> Y,
) {
    let in_dim = usize::from(layer.in_dim);
    let Some(x) = x.get(..in_dim) else {
        return;
    };
    let wide = layer.weight_bytes == 4;
    let row_bytes = in_dim.saturating_mul(if wide { 4 } else { 2 });
    if row_bytes == 0 {
        return;
    }
    // `channel_shift(layer, f)`, its per-layer part hoisted out of the row loops.
    let base = channel_shift(layer, 0);
    let shift = |f: u8| base.wrapping_add(i32::from(f));
    match (wide, X::as_i16(x), X::as_i32(x)) {
        (false, Some(x), _) => {
            let accumulate =
                |rows: &[u8], biases: &[u8], acc: &mut Accumulators| accumulate_i16(rows, row_bytes, biases, x, acc);
            return by_chunk(layer, row_bytes, y, acc, accumulate, |a, f| cast(requantize_channel::<SAT>(a, shift(f))));
        }
        (true, _, Some(x)) => {
            let accumulate =
                |rows: &[u8], biases: &[u8], acc: &mut Accumulators| accumulate_wide(rows, row_bytes, biases, x, acc);
            return by_chunk(layer, row_bytes, y, acc, accumulate, |a, f| cast(requantize_wide::<SAT>(a, shift(f))));
        }
        _ => {}
    }
    let mut by_row = |dot: fn(&[u8], &[X]) -> i64| {
        let rows = layer.weights.chunks_exact(row_bytes).zip(layer.bias.chunks_exact(8)).zip(layer.weight_frac);
        for (((row, bias), &f), slot) in rows.zip(y.iter_mut()) {
            // |dot| < 2^58 and |bias| <= BIAS_LIMIT (validated): the sum cannot overflow.
            *slot = cast(requantize_channel::<SAT>(dot(row, x).wrapping_add(read_i64(bias, 0)), shift(f)));
        }
    };
    if wide { by_row(dot_wide) } else { by_row(dot_i16_portable) }
}

/// A hidden ReLU layer of `i16` weights on ARMv7E-M: each chunk through the 32-bit kernel with
/// its requantisation fused in ([`dsp::relu_quads`]) when that kernel's sums are exact, else
/// (overflow, an unusual shape or shift) through the 64-bit kernel. Returns `false` if the layer
/// is not of that kind (nothing written).
#[cfg(all(target_arch = "arm", feature = "cortex-m-dsp"))]
#[inline(always)]
fn relu_layer_dsp(layer: &LayerData<'_>, x: &[i16], y: &mut [i16], acc: &mut Accumulators) -> bool {
    let in_dim = usize::from(layer.in_dim);
    if !layer.relu || layer.weight_bytes != 2 || x.len() < in_dim {
        return false;
    }
    let Some(x) = x.get(..in_dim) else {
        return false;
    };
    let row_bytes = in_dim.saturating_mul(2);
    let base = channel_shift(layer, 0);
    let chunks = layer
        .weights
        .chunks(row_bytes.saturating_mul(CHUNK))
        .zip(layer.bias.chunks(8 * CHUNK))
        .zip(layer.weight_frac.chunks(CHUNK))
        .zip(y.chunks_mut(CHUNK));
    for (((rows, biases), fracs), ys) in chunks {
        if dsp::relu_quads(rows, row_bytes, biases, fracs, base, x, ys) {
            continue;
        }
        let n = accumulate_i16(rows, row_bytes, biases, x, acc);
        for ((&a, &f), slot) in acc.get(..n).unwrap_or(&[]).iter().zip(fracs).zip(ys.iter_mut()) {
            *slot = requantize_channel::<SAT_RELU>(a, base.wrapping_add(i32::from(f))) as i16;
        }
    }
    true
}

/// A layer chunk after chunk: `accumulate(rows, biases, acc)` fills up to [`CHUNK`]
/// accumulators and returns how many, `requantize(acc, weight_frac)` turns each into an output.
#[inline(always)]
fn by_chunk<Y>(
    layer: &LayerData<'_>,
    row_bytes: usize,
    y: &mut [Y],
    acc: &mut Accumulators,
    accumulate: impl Fn(&[u8], &[u8], &mut Accumulators) -> usize,
    requantize: impl Fn(i64, u8) -> Y,
) {
    let chunks = layer
        .weights
        .chunks(row_bytes.saturating_mul(CHUNK))
        .zip(layer.bias.chunks(8 * CHUNK))
        .zip(layer.weight_frac.chunks(CHUNK))
        .zip(y.chunks_mut(CHUNK));
    for (((rows, biases), fracs), ys) in chunks {
        let n = accumulate(rows, biases, acc);
        for ((&a, &f), slot) in acc.get(..n).unwrap_or(&[]).iter().zip(fracs).zip(ys.iter_mut()) {
            *slot = requantize(a, f);
        }
    }
}

/// The working memory of [`forward_with`]: the accumulators and two activation buffers of
/// width `W`. One per decision serves every network evaluated in it (zeroing it is not free:
/// about 190 instructions on a Cortex-M4 for `W = 32`).
#[derive(Debug, Clone)]
pub struct Scratch<const W: usize> {
    acc: Accumulators,
    a: [i16; W],
    b: [i16; W],
}

impl<const W: usize> Scratch<W> {
    /// Zeroed scratch.
    pub const fn new() -> Self {
        Self { acc: [0; CHUNK], a: [0; W], b: [0; W] }
    }
}

impl<const W: usize> Default for Scratch<W> {
    fn default() -> Self {
        Self::new()
    }
}

/// Run a whole network on a quantised input (`i32`, see [`INPUT_LIMIT`]).
///
/// `W` is the scratch width: every hidden layer must be at most `W` wide (checked when a
/// [`crate::FixedShield`] is built). Returns `false` (and leaves `out` untouched) if a shape does
/// not fit.
pub fn forward<const W: usize>(layers: &[LayerData<'_>], input: &[i32], out: &mut [i32]) -> bool {
    forward_with(&mut Scratch::<W>::new(), layers, input, out)
}

/// [`forward`] in caller-provided scratch (whatever it holds is overwritten before it is read).
pub fn forward_with<const W: usize>(
    scratch: &mut Scratch<W>,
    layers: &[LayerData<'_>],
    input: &[i32],
    out: &mut [i32],
) -> bool {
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
    let Scratch { acc, a, b } = scratch;
    if rest.is_empty() {
        output_with(first, x, out, acc);
        return true;
    }
    let (mut src, mut dst) = (a, b);
    let mut width = usize::from(first.out_dim);
    let Some(y) = src.get_mut(..width) else {
        return false;
    };
    hidden_with(first, x, y, acc);
    for layer in rest {
        let Some(x) = src.get(..width) else {
            return false;
        };
        if core::ptr::eq(layer, last) {
            output_with(layer, x, out, acc);
            return true;
        }
        let out_dim = usize::from(layer.out_dim);
        let Some(y) = dst.get_mut(..out_dim) else {
            return false;
        };
        hidden_with(layer, x, y, acc);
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

    /// Every requantiser path equals the saturating reference on edge and random accumulators.
    #[test]
    fn requantizers_match_round_shift() {
        let mut accs: Vec<i64> = vec![0, 1, -1, 2, -2, 3, -3, i64::from(i32::MAX), i64::from(i32::MIN)];
        for k in [15, 16, 30, 31, 32, 33, 40, 47, 48, 55, 61] {
            let p = 1i64 << k;
            accs.extend([p, -p, p - 1, -p + 1, p + 1, -p - 1, p / 2 * 3, -(p / 2 * 3)]);
        }
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        for _ in 0..20_000 {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            let bits = (state % 62) as u32;
            accs.push(((state as i64) >> (63 - bits)).clamp(-(BIAS_LIMIT * 2 - 1), BIAS_LIMIT * 2 - 1));
        }
        for &acc in &accs {
            for shift in 0..=70u8 {
                let exact = round_shift(acc, shift);
                let sat16 = exact.clamp(-32768, 32767) as i32;
                assert_eq!(requantize_i32(acc, shift), saturate_i32(exact), "i32 acc {acc} shift {shift}");
                assert_eq!(requantize::<SAT_I32>(acc, shift), saturate_i32(exact), "acc {acc} shift {shift}");
                assert_eq!(requantize::<SAT_I16>(acc, shift), sat16, "i16 acc {acc} shift {shift}");
                assert_eq!(requantize::<SAT_RELU>(acc, shift), sat16.max(0), "relu acc {acc} shift {shift}");
                let s = i32::from(shift);
                assert_eq!(requantize_wide::<SAT_I32>(acc, s), saturate_i32(exact), "wide acc {acc} shift {shift}");
                assert_eq!(requantize_wide::<SAT_I16>(acc, s), sat16, "wide i16 acc {acc} shift {shift}");
                assert_eq!(requantize_wide::<SAT_RELU>(acc, s), sat16.max(0), "wide relu acc {acc} shift {shift}");
                assert_eq!(requantize_channel::<SAT_RELU>(acc, s), sat16.max(0), "channel acc {acc} shift {shift}");
            }
        }
    }

    #[test]
    fn scale_pow2_is_ldexpf() {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        for _ in 0..100_000 {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            let x = f32::from_bits(state as u32);
            let n = ((state >> 32) % 300) as i32 - 150;
            let (ours, reference) = (scale_pow2(x, n), libm::ldexpf(x, n));
            assert!(ours.to_bits() == reference.to_bits() || (ours.is_nan() && reference.is_nan()), "{x:e} {n}");
        }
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
