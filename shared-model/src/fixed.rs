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
//! Every layer, whatever its kind (network input or hidden activations, 2- or 4-byte weights,
//! hidden or last), runs through one function, `run_layer`, in chunks of up to `CHUNK` rows:
//! accumulators (bias first, `accumulate`), then their requantisation (`requantize_chunk`, the
//! 32-bit shortcuts of `requantize_i32` and `requantize_narrow`, each equal to
//! `round_shift`). The kinds differ only inside those two, so the firmware carries one copy of
//! the chunk loop: the whole kernel is about 2.6 KB of Cortex-M4 code.
//!
//! On ARM with the `cortex-m-dsp` feature a chunk of a ReLU layer first tries a fused assembly
//! kernel that writes the layer's outputs directly:
//! * `dsp::relu_quads` (`i16` activations and weights): four rows at a time in 32-bit
//!   accumulators, one `SMLAD` per weight pair (1.25 instructions per MAC). Its sums are the
//!   `i64` ones unless an `SMLAD` overflowed (the hardware's sticky Q flag says so) or a bias does
//!   not fit `i32`;
//! * `dsp::wide_relu` (the first layer: two or four `i32` inputs in registers, 4-byte weights):
//!   one `SMLAL` per weight into a 64-bit accumulator, requantised from the registers.
//!
//! When a fused kernel refuses a chunk (overflow, an unusual shape or shift) the generic path
//! redoes it; the generic accumulation runs row by row (`SMLALD` for `i16` rows on ARM, portable
//! `dot` otherwise). Which path ran never shows in the integers: every product is exact and no
//! `i64` sum can overflow (see `Acts`); QEMU parity tests check it, one on a model built to
//! overflow.

use crate::contract::{InputMap, LayerData};

/// Largest right shift a layer may apply (validated at load; clamped here as well).
pub const MAX_SHIFT: u8 = 62;

/// Arithmetic right shift by `shift` bits, rounding half up (towards +infinity).
///
/// The rounding offset is added with saturation, so no input overflows.
#[inline]
#[cfg_attr(not(test), allow(dead_code))]
pub(crate) fn round_shift(acc: i64, shift: u8) -> i64 {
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
pub(crate) fn saturate_i32(v: i64) -> i32 {
    v.clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32
}

/// Largest magnitude of a quantised network input (`2^30`): inputs are `i32`, so that a small
/// first layer keeps the full precision of an `f32` observation. Narrow inputs
/// ([`crate::contract::InputMap::narrow`]) saturate to `i16` instead.
pub const INPUT_LIMIT: i32 = 1 << 30;

/// Quantise one real input: `round((value - offset) * scale * 2^frac)`, saturated to
/// `+-INPUT_LIMIT`.
///
/// Uses only IEEE-exact `f32` operations (subtract, multiply, exact power-of-two scaling) and
/// an exact rounding to the nearest integer, halves away from zero ([`round_half_away`]), so
/// host and target agree bit for bit. The caller has rejected non-finite values; a NaN would
/// quantise to 0.
#[cfg(any(test, feature = "std"))]
#[inline]
pub(crate) fn quantize_input(value: f32, offset: f32, scale: f32, frac: u8) -> i32 {
    quantize_scaled(value, offset, scale, scale_pow2(1.0, i32::from(frac)))
}

/// [`quantize_input`] with `2^frac` computed once (`factor`): the same multiplication, so the
/// same bits.
#[inline]
pub(crate) fn quantize_scaled(value: f32, offset: f32, scale: f32, factor: f32) -> i32 {
    round_half_away((value - offset) * scale * factor).clamp(INPUT_LIMIT.wrapping_neg(), INPUT_LIMIT)
}

/// `roundf(x) as i32` (nearest integer, halves away from zero, saturating, NaN to 0) without the
/// library call (about twenty instructions per input on a Cortex-M4F, and Safety Gym's inputs
/// are 74 per critic evaluation): truncate, then look at the remainder, which is exact in `f32`
/// (the fraction of a float has no more significant bits than the float).
#[inline]
pub(crate) fn round_half_away(x: f32) -> i32 {
    let t = x as i32;
    let rest = x - t as f32;
    if rest >= 0.5 {
        t.saturating_add(1)
    } else if rest <= -0.5 {
        t.saturating_sub(1)
    } else {
        t
    }
}

/// Largest magnitude of a 4-byte weight; a model with a larger one is refused at load.
pub const WIDE_WEIGHT_LIMIT: i32 = 1 << 24;

/// The activations a layer reads: the network's quantised input (`i32`, see [`INPUT_LIMIT`]) or
/// a hidden layer's outputs (`i16`).
///
/// Overflow analysis of the `i64` accumulator: `i16 x i16 <= 2^30`, `i16 x wide <= 2^39`,
/// `i32 x i16 <= 2^45`, `i32 x wide <= 2^54` (wide weights are at most [`WIDE_WEIGHT_LIMIT`]).
/// Hidden layers have at most 65535 inputs (`< 2^16`, sums below `2^55`) and `i32` input layers
/// at most [`crate::MAX_IN_DIM`] (100, `< 2^7`: sums below `2^61`); with a bias of at most
/// [`BIAS_LIMIT`] (`2^61`) no sum leaves `i64`, so every kernel may add in any order.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Acts<'a> {
    /// The quantised network input.
    Input(&'a [i32]),
    /// A hidden layer's outputs.
    Hidden(&'a [i16]),
}

impl<'a> Acts<'a> {
    /// How many values.
    fn len(self) -> usize {
        match self {
            Self::Input(x) => x.len(),
            Self::Hidden(x) => x.len(),
        }
    }

    /// The first `n` values, if there are that many.
    fn first(self, n: usize) -> Option<Self> {
        match self {
            Self::Input(x) => x.get(..n).map(Self::Input),
            Self::Hidden(x) => x.get(..n).map(Self::Hidden),
        }
    }
}

/// A slice of activations a layer can consume: `i16` between hidden layers, `i32` at the input.
#[cfg_attr(not(any(test, feature = "std")), allow(dead_code))]
pub(crate) trait Activation: Copy {
    /// The slice as [`Acts`].
    fn acts(x: &[Self]) -> Acts<'_>;
}

impl Activation for i16 {
    fn acts(x: &[Self]) -> Acts<'_> {
        Acts::Hidden(x)
    }
}

impl Activation for i32 {
    fn acts(x: &[Self]) -> Acts<'_> {
        Acts::Input(x)
    }
}

/// Real value of a fixed-point number: `value * 2^-frac`.
#[inline]
pub fn to_real(value: i32, frac: u8) -> f32 {
    scale_pow2(value as f32, i32::from(frac).wrapping_neg())
}

/// `x * 2^n` for `n` in `-126..=127`, exactly `libm::ldexpf(x, n)` there: one multiply by the
/// exact power of two (correctly rounded, as `ldexpf`), which on the Cortex-M4F is one `VMUL`
/// instead of a library call. Every caller scales by a model's fraction bits (at most
/// [`crate::contract::MAX_FRAC`], validated at load), far inside that range; an `n` outside it is
/// clamped to it (so the firmware carries no `ldexpf`).
#[inline]
pub(crate) fn scale_pow2(x: f32, n: i32) -> f32 {
    let n = n.clamp(-126, 127);
    x * f32::from_bits((n.wrapping_add(127) as u32).wrapping_shl(23))
}

/// Right shift of output channel `o`: `in_frac + w_frac - out_frac`, not yet clamped (validated
/// models keep it in `0..=MAX_SHIFT`; [`requantize`] clamps whatever reaches its general path).
#[inline]
pub(crate) fn channel_shift(layer: &LayerData<'_>, weight_frac: u8) -> i32 {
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
pub(crate) fn requantize_i32(acc: i64, shift: u8) -> i32 {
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

/// How a layer's outputs saturate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Saturation {
    /// The last layer's `i32`.
    I32,
    /// A hidden layer without activation: `i16`.
    I16,
    /// A hidden layer with ReLU: `0..=i16::MAX` (one `USAT` on ARM).
    Relu,
}

/// `round_shift(acc, shift)` with `shift` clamped to `0..=MAX_SHIFT`, saturated as `sat` says:
/// every layer's requantisation ([`requantize_i32`] for the last layer, `requantize_narrow` for
/// hidden ones), and the reference the fused assembly kernels are held to.
#[inline]
pub(crate) fn requantize(acc: i64, shift: i32, sat: Saturation) -> i32 {
    let low = match sat {
        Saturation::I32 => return requantize_i32(acc, shift.clamp(0, i32::from(MAX_SHIFT)) as u8),
        Saturation::I16 => i32::from(i16::MIN),
        Saturation::Relu => 0,
    };
    requantize_narrow(acc, shift).clamp(low, i32::from(i16::MAX))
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
    // The high-word case first: the first layer's shifts (the hot caller on the Cortex-M4) sit
    // just above 32.
    let t = if s1.wrapping_sub(32) < 30 {
        hi.wrapping_shr(s1.wrapping_sub(32))
    } else if s1.wrapping_sub(1) < 31 {
        let t = (lo.wrapping_shr(s1) | (hi as u32).wrapping_shl(32u32.wrapping_sub(s1))) as i32;
        if hi.wrapping_shr(s1) != t.wrapping_shr(31) {
            return if hi < 0 { i32::MIN } else { i32::MAX };
        }
        t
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

/// `acc[k] = bias[k] + sum_i w[k][i] x[i]` for the rows of one chunk of a layer (`rows` and
/// `biases` hold the chunk's weight rows and bias bytes); returns how many accumulators it wrote.
///
/// Row by row: on ARMv7E-M with `cortex-m-dsp` an `i16 x i16` row of whole 4-term blocks takes
/// `SMLALD` (`dsp::accumulate_row`), every other row, and every target without the feature,
/// the portable [`dot`]. Both
/// give the same integers (see [`Acts`]: no sum can overflow).
#[inline(never)]
fn accumulate(
    rows: &[u8],
    row_bytes: usize,
    weight_bytes: u8,
    biases: &[u8],
    x: Acts<'_>,
    acc: &mut Accumulators,
) -> usize {
    let mut written = 0usize;
    for ((row, bias), slot) in rows.chunks_exact(row_bytes).zip(biases.chunks_exact(8)).zip(acc.iter_mut()) {
        #[cfg(all(target_arch = "arm", feature = "cortex-m-dsp"))]
        if let Acts::Hidden(x) = x
            && weight_bytes == 2
            && dsp::accumulate_row(row, bias, x, slot)
        {
            written = written.saturating_add(1);
            continue;
        }
        // |dot| < 2^61 and |bias| <= BIAS_LIMIT (validated): the sum cannot overflow.
        *slot = dot(row, weight_bytes, x).wrapping_add(read_i64(bias, 0));
        written = written.saturating_add(1);
    }
    written
}

/// The portable kernel (and the reference for the DSP ones): `sum_i w[i] * x[i]` for a row of
/// little-endian weights of `weight_bytes` bytes (2: `i16`, 4: `i32`).
fn dot(row: &[u8], weight_bytes: u8, x: Acts<'_>) -> i64 {
    fn sum<const B: usize, X: Copy + Into<i64>>(row: &[u8], x: &[X]) -> i64 {
        row.chunks_exact(B).zip(x).fold(0i64, |acc, (w, &xi)| {
            let w = match (B, w) {
                (2, &[lo, hi]) => i64::from(i16::from_le_bytes([lo, hi])),
                (4, &[b0, b1, b2, b3]) => i64::from(i32::from_le_bytes([b0, b1, b2, b3])),
                _ => 0,
            };
            acc.wrapping_add(w.wrapping_mul(xi.into()))
        })
    }
    match (weight_bytes, x) {
        (2, Acts::Hidden(x)) => sum::<2, i16>(row, x),
        (2, Acts::Input(x)) => sum::<2, i32>(row, x),
        (_, Acts::Hidden(x)) => sum::<4, i16>(row, x),
        (_, Acts::Input(x)) => sum::<4, i32>(row, x),
    }
}

/// Where a layer's outputs go.
enum Outs<'a> {
    /// A hidden layer's `i16` outputs (ReLU or not, as the layer says).
    Hidden(&'a mut [i16]),
    /// The last layer's `i32` outputs.
    Last(&'a mut [i32]),
}

impl Outs<'_> {
    fn len(&self) -> usize {
        match self {
            Self::Hidden(y) => y.len(),
            Self::Last(y) => y.len(),
        }
    }
}

/// Requantise a chunk's accumulators into `out[start..]` ([`requantize`]: `i32` for the last
/// layer, `i16` or ReLU for a hidden one).
#[inline(never)]
fn requantize_chunk(acc: &[i64], fracs: &[u8], base: i32, relu: bool, out: &mut Outs<'_>, start: usize) {
    let shift = |f: u8| base.wrapping_add(i32::from(f));
    match out {
        Outs::Last(y) => {
            for ((&a, &f), slot) in acc.iter().zip(fracs).zip(y.get_mut(start..).unwrap_or(&mut [])) {
                *slot = requantize(a, shift(f), Saturation::I32);
            }
        }
        Outs::Hidden(y) => {
            // One loop for both saturations: on the Cortex-M4 the fused kernels take the ReLU
            // layers of exported models, so this loop's speed matters little there.
            let sat = if relu { Saturation::Relu } else { Saturation::I16 };
            for ((&a, &f), slot) in acc.iter().zip(fracs).zip(y.get_mut(start..).unwrap_or(&mut [])) {
                *slot = requantize(a, shift(f), sat) as i16;
            }
        }
    }
}

/// The ARMv7E-M kernels: the two fused ReLU-layer kernels and one `SMLALD` row (two 16x16
/// products, 64-bit accumulate).
///
/// Exactly the portable kernel's integers: every product is exact and the `i64` sums cannot
/// overflow, so the order of the additions does not matter. The QEMU parity tests check it.
#[cfg(all(target_arch = "arm", feature = "cortex-m-dsp"))]
#[allow(unsafe_code)]
mod dsp {
    use core::arch::asm;

    /// A ReLU layer's chunk, four rows at a time, with 32-bit accumulators and the
    /// requantisation fused in: one `SMLAD` (two 16 x 16 products plus a 32-bit accumulate) per
    /// weight pair, each activation word loaded once for the four rows (20 instructions per 16
    /// MACs), then per row `t = acc >> (s - 1)`, `(t >> 1) + (t & 1)`, `USAT #15`: exactly
    /// [`super::requantize`] with `Saturation::Relu`, because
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

    /// The requantisation tail of [`wide_relu`]'s row loop, shared by its two blocks: the
    /// accumulator `hi:lo` of one row to its ReLU output, exactly `requantize(acc, shift,
    /// Saturation::Relu)`. `s1 = shift - 1` from the row's weight fraction and the
    /// layer's base (the high half of `cb`); for `32 <= s1 <= 61`, `t = hi >> (s1 - 32)`; for
    /// `1 <= s1 <= 31`, `t` from both words (`x0` lent as a temporary on the stack) and a `t`
    /// outside `i32` saturates to the sign of `hi`; any other shift leaves with `s = 0` (the
    /// caller redoes the chunk). Then `(t >> 1) + (t & 1)` and `USAT #15`. The row count is the
    /// low half of `cb`.
    macro_rules! wide_relu_tail {
        () => {
            concat!(
                "ldrb {s}, [{f}], #1\n",
                "add {s}, {s}, {cb}, asr #16\n",
                "sub {s}, {s}, #32\n",
                "cmp {s}, #30\n",
                "bhs 3f\n",
                "asr {lo}, {hi}, {s}\n",
                "4:\n",
                "and {s}, {lo}, #1\n",
                "add {lo}, {s}, {lo}, asr #1\n",
                "usat {lo}, #15, {lo}\n",
                "5:\n",
                "strh {lo}, [{y}], #2\n",
                "sub {cb}, {cb}, #1\n",
                "lsls {s}, {cb}, #16\n",
                "bne 1b\n",
                "movs {s}, #1\n",
                "b 6f\n",
                "3:\n",
                "push {{{x0}}}\n",
                "adds {x0}, {s}, #31\n",
                "cmp {x0}, #31\n",
                "bhs 7f\n",
                "add {s}, {s}, #32\n",
                "lsr {lo}, {lo}, {s}\n",
                "rsb {x0}, {s}, #32\n",
                "lsl {x0}, {hi}, {x0}\n",
                "orr {lo}, {lo}, {x0}\n",
                "asr {x0}, {hi}, {s}\n",
                "cmp {x0}, {lo}, asr #31\n",
                "pop {{{x0}}}\n",
                "beq 4b\n",
                // |t| >= 2^31: the result is 0 for a negative accumulator, i16::MAX otherwise.
                "asr {lo}, {hi}, #31\n",
                "mvn {lo}, {lo}\n",
                "lsr {lo}, {lo}, #17\n",
                "b 5b\n",
                "7:\n",
                "pop {{{x0}}}\n",
                "movs {s}, #0\n",
                "6:\n",
            )
        };
    }

    /// A first layer's chunk (4-byte weights, two or four `i32` inputs, ReLU) with the
    /// requantisation fused in: per row the bias, one `SMLAL` per weight with the inputs in
    /// registers, then [`wide_relu_tail`] straight from the accumulator registers. Exactly the
    /// generic path's outputs (`accumulate`, then `requantize_chunk`); `false` if the shape does
    /// not qualify or a shift is outside `2..=62` (then the caller runs the generic path on the
    /// chunk, overwriting whatever this one wrote).
    #[inline]
    #[allow(clippy::too_many_arguments)]
    pub fn wide_relu(
        rows: &[u8],
        row_bytes: usize,
        biases: &[u8],
        fracs: &[u8],
        base: i32,
        x: &[i32],
        y: &mut [i16],
    ) -> bool {
        let count = rows.len().checked_div(row_bytes).unwrap_or(0).min(biases.len() / 8).min(fracs.len()).min(y.len());
        if count == 0 || count > super::CHUNK || x.len().saturating_mul(4) != row_bytes {
            return false;
        }
        // Low half: rows left; high half: `base - 1` (a small signed number).
        let cb = (base.wrapping_sub(1) as u32).wrapping_shl(16).wrapping_add(count as u32);
        let ok: u32;
        // SAFETY (both blocks): for each of `count` rows the block reads `row_bytes` weight bytes,
        // 8 bias bytes and one fraction byte and writes one `i16` of `y`, all in bounds (checked
        // above); `x` has the 2 or 4 values read. It pushes and pops one register, restoring
        // `sp`, and writes only its named registers and the flags. `LDR` accepts the unaligned
        // addresses of weights and biases inside the model bytes on ARMv7-M.
        match *x {
            [x0, x1, x2, x3] => unsafe {
                asm!(
                    "1:",
                    "ldr {lo}, [{b}], #4",
                    "ldr {hi}, [{b}], #4",
                    "ldr {s}, [{w}], #4",
                    "smlal {lo}, {hi}, {s}, {x0}",
                    "ldr {s}, [{w}], #4",
                    "smlal {lo}, {hi}, {s}, {x1}",
                    "ldr {s}, [{w}], #4",
                    "smlal {lo}, {hi}, {s}, {x2}",
                    "ldr {s}, [{w}], #4",
                    "smlal {lo}, {hi}, {s}, {x3}",
                    wide_relu_tail!(),
                    x0 = in(reg) x0,
                    x1 = in(reg) x1,
                    x2 = in(reg) x2,
                    x3 = in(reg) x3,
                    b = inout(reg) biases.as_ptr() => _,
                    w = inout(reg) rows.as_ptr() => _,
                    f = inout(reg) fracs.as_ptr() => _,
                    y = inout(reg) y.as_mut_ptr() => _,
                    cb = inout(reg) cb => _,
                    lo = out(reg) _,
                    hi = out(reg) _,
                    s = out(reg) ok,
                );
            },
            [x0, x1] => unsafe {
                asm!(
                    "1:",
                    "ldr {lo}, [{b}], #4",
                    "ldr {hi}, [{b}], #4",
                    "ldr {s}, [{w}], #4",
                    "smlal {lo}, {hi}, {s}, {x0}",
                    "ldr {s}, [{w}], #4",
                    "smlal {lo}, {hi}, {s}, {x1}",
                    wide_relu_tail!(),
                    x0 = in(reg) x0,
                    x1 = in(reg) x1,
                    b = inout(reg) biases.as_ptr() => _,
                    w = inout(reg) rows.as_ptr() => _,
                    f = inout(reg) fracs.as_ptr() => _,
                    y = inout(reg) y.as_mut_ptr() => _,
                    cb = inout(reg) cb => _,
                    lo = out(reg) _,
                    hi = out(reg) _,
                    s = out(reg) ok,
                );
            },
            _ => return false,
        }
        ok != 0
    }
}

/// A hidden layer: outputs saturate to `i16`, then ReLU if the layer has it.
#[cfg_attr(not(any(test, feature = "std")), allow(dead_code))]
pub(crate) fn dense_hidden<X: Activation>(layer: &LayerData<'_>, x: &[X], y: &mut [i16]) {
    run_layer(layer, X::acts(x), Outs::Hidden(y), &mut [0; CHUNK]);
}

/// The last layer of a network: outputs saturate to `i32`, no activation.
#[cfg_attr(not(test), allow(dead_code))]
pub(crate) fn dense_output<X: Activation>(layer: &LayerData<'_>, x: &[X], y: &mut [i32]) {
    run_layer(layer, X::acts(x), Outs::Last(y), &mut [0; CHUNK]);
}

/// Scratch accumulators of one chunk of rows.
pub(crate) type Accumulators = [i64; CHUNK];

/// One layer into `out`, [`CHUNK`] rows at a time: accumulators (bias first), then their
/// requantisation. On ARMv7E-M a chunk of a ReLU layer of `i16` weights first tries the fused
/// 32-bit kernel ([`dsp::relu_quads`]), whose integers are the 64-bit path's whenever it
/// accepts the chunk. `x` must hold `layer.in_dim` values and `out` at most `layer.out_dim`
/// outputs are written; shorter input yields no outputs rather than a panic (validated models
/// never hit that case).
///
/// One function for every kind of layer (input or hidden activations, 2- or 4-byte weights,
/// hidden or last): the kinds differ only inside [`accumulate`] and [`requantize_chunk`], so
/// the firmware carries one copy of the chunk loop.
fn run_layer(layer: &LayerData<'_>, x: Acts<'_>, mut out: Outs<'_>, acc: &mut Accumulators) {
    let in_dim = usize::from(layer.in_dim);
    let Some(x) = x.first(in_dim) else {
        return;
    };
    let row_bytes = in_dim.saturating_mul(usize::from(layer.weight_bytes));
    if row_bytes == 0 {
        return;
    }
    // `channel_shift(layer, f)`, its per-layer part hoisted out of the row loops.
    let base = channel_shift(layer, 0);
    let rows = usize::from(layer.out_dim).min(out.len());
    // The arrays still to run, a chunk split off the front of each per round (validated sizes:
    // no product here can wrap, and a short array ends the layer instead of panicking).
    let (mut weights, mut biases, mut fracs) = (layer.weights, layer.bias, layer.weight_frac);
    let mut start = 0;
    while start < rows {
        let n = rows.wrapping_sub(start).min(CHUNK);
        let (Some((w, w_rest)), Some((b, b_rest)), Some((f, f_rest))) = (
            weights.split_at_checked(n.wrapping_mul(row_bytes)),
            biases.split_at_checked(n.wrapping_mul(8)),
            fracs.split_at_checked(n),
        ) else {
            return;
        };
        (weights, biases, fracs) = (w_rest, b_rest, f_rest);
        #[cfg(all(target_arch = "arm", feature = "cortex-m-dsp"))]
        if let (Outs::Hidden(y), true) = (&mut out, layer.relu) {
            let y = y.get_mut(start..).unwrap_or(&mut []);
            let fused = match (x, layer.weight_bytes) {
                (Acts::Hidden(x), 2) => dsp::relu_quads(w, row_bytes, b, f, base, x, y),
                (Acts::Input(x), 4) => dsp::wide_relu(w, row_bytes, b, f, base, x, y),
                _ => false,
            };
            if fused {
                start = start.wrapping_add(n);
                continue;
            }
        }
        let written = accumulate(w, row_bytes, layer.weight_bytes, b, x, acc);
        requantize_chunk(acc.get(..written).unwrap_or(&[]), f, base, layer.relu, &mut out, start);
        start = start.wrapping_add(n);
    }
}

/// The working memory of a decision's network evaluations: the accumulators, two activation
/// buffers of width `W` and the quantised network input (`i32`, or `i16` for a narrow input
/// map; `W` is at least the input width, see [`crate::Model::required_width`]). One per decision
/// serves every network evaluated in it (zeroing it is not free: about 190 instructions on a
/// Cortex-M4 for `W = 32`).
#[derive(Debug, Clone)]
pub struct Scratch<const W: usize> {
    acc: Accumulators,
    a: [i16; W],
    b: [i16; W],
    wide: [i32; W],
    narrow: [i16; W],
}

impl<const W: usize> Scratch<W> {
    /// Zeroed scratch.
    pub const fn new() -> Self {
        Self { acc: [0; CHUNK], a: [0; W], b: [0; W], wide: [0; W], narrow: [0; W] }
    }

    /// Quantise `values` through `map`'s entries `start..` into the input buffer (and, for a
    /// narrow map, on into its `i16` copy); `None` if they exceed the scratch or the map. One
    /// out-of-line copy serves the observation, quantised once per decision, and each critic
    /// evaluation's action.
    #[inline(never)]
    pub(crate) fn quantize_at(&mut self, map: &InputMap, start: usize, values: &[f32]) -> Option<()> {
        let end = start.checked_add(values.len())?;
        let (wide, offsets, scales) =
            (self.wide.get_mut(start..end)?, map.offset.get(start..end)?, map.scale.get(start..end)?);
        let factor = scale_pow2(1.0, i32::from(map.frac));
        for (slot, (&v, (&o, &s))) in wide.iter_mut().zip(values.iter().zip(offsets.iter().zip(scales))) {
            *slot = quantize_scaled(v, o, s, factor);
        }
        if map.narrow {
            for (slot, &q) in self.narrow.get_mut(start..end)?.iter_mut().zip(wide.iter()) {
                *slot = q.clamp(i32::from(i16::MIN), i32::from(i16::MAX)) as i16;
            }
        }
        Some(())
    }

    /// The network input of `inputs` quantised values for `map` (a narrow map's padding keeps
    /// whatever it held: the columns it feeds weigh nothing, validated, and any `i16` times zero
    /// is zero); `None` if it exceeds the scratch.
    pub(crate) fn input(&self, map: &InputMap, inputs: usize) -> Option<NetInput> {
        let len = map.network_width(inputs);
        if len > W {
            return None;
        }
        Some(if map.narrow { NetInput::Narrow(len) } else { NetInput::Wide(len) })
    }
}

/// Which of the scratch's input buffers a network reads, and how many of its values.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum NetInput {
    /// `i32` inputs.
    Wide(usize),
    /// `i16` inputs.
    Narrow(usize),
}

impl<const W: usize> Default for Scratch<W> {
    fn default() -> Self {
        Self::new()
    }
}

/// Run a whole network on the quantised input in the scratch ([`Scratch::quantize_at`]; the
/// rest of the scratch is overwritten before it is read). `W` is the scratch width: every
/// hidden layer must be at most `W` wide (checked when a [`crate::FixedShield`] is built).
/// Returns `false` (and leaves `out` untouched) if a shape does not fit.
pub(crate) fn forward_with<const W: usize>(
    scratch: &mut Scratch<W>,
    layers: &[LayerData<'_>],
    input: NetInput,
    out: &mut [i32],
) -> bool {
    let Some((last, hidden)) = layers.split_last() else {
        return false;
    };
    let in_dim = layers.first().map_or(0, |l| usize::from(l.in_dim));
    let Scratch { acc, a, b, wide, narrow } = scratch;
    let input = match input {
        NetInput::Wide(n) => wide.get(..n).map(Acts::Input),
        NetInput::Narrow(n) => narrow.get(..n).map(Acts::Hidden),
    };
    let Some(input) = input.filter(|x| x.len() >= in_dim) else {
        return false;
    };
    if out.len() < usize::from(last.out_dim) {
        return false;
    }
    // Hidden layer k writes buffer `a` for even k, `b` for odd k, and reads the other one.
    let mut width = 0;
    for (k, layer) in hidden.iter().enumerate() {
        let (src, dst) = if k % 2 == 0 { (&*b, &mut *a) } else { (&*a, &mut *b) };
        let x = if k == 0 { input } else { Acts::Hidden(src.get(..width).unwrap_or(&[])) };
        let out_dim = usize::from(layer.out_dim);
        let Some(y) = dst.get_mut(..out_dim) else {
            return false;
        };
        run_layer(layer, x, Outs::Hidden(y), acc);
        width = out_dim;
    }
    let x = match hidden.len() {
        0 => input,
        n if n % 2 == 1 => Acts::Hidden(a.get(..width).unwrap_or(&[])),
        _ => Acts::Hidden(b.get(..width).unwrap_or(&[])),
    };
    run_layer(last, x, Outs::Last(out), acc);
    true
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
            crate::xorshift64(&mut state);
            let bits = (state % 62) as u32;
            accs.push(((state as i64) >> (63 - bits)).clamp(-(BIAS_LIMIT * 2 - 1), BIAS_LIMIT * 2 - 1));
        }
        for &acc in &accs {
            for shift in 0..=70u8 {
                let exact = round_shift(acc, shift);
                let sat16 = exact.clamp(-32768, 32767) as i32;
                assert_eq!(requantize_i32(acc, shift), saturate_i32(exact), "i32 acc {acc} shift {shift}");
                let s = i32::from(shift);
                assert_eq!(requantize(acc, s, Saturation::I32), saturate_i32(exact), "acc {acc} shift {shift}");
                assert_eq!(requantize(acc, s, Saturation::I16), sat16, "i16 acc {acc} shift {shift}");
                assert_eq!(requantize(acc, s, Saturation::Relu), sat16.max(0), "relu acc {acc} shift {shift}");
            }
        }
    }

    #[test]
    fn scale_pow2_is_ldexpf_in_range_and_clamps_outside() {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        for _ in 0..100_000 {
            crate::xorshift64(&mut state);
            let x = f32::from_bits(state as u32);
            let n = ((state >> 32) % 254) as i32 - 126;
            let (ours, reference) = (scale_pow2(x, n), libm::ldexpf(x, n));
            assert!(ours.to_bits() == reference.to_bits() || (ours.is_nan() && reference.is_nan()), "{x:e} {n}");
            // Outside the range: clamped.
            let far = n.signum() * 200;
            let (ours, clamped) = (scale_pow2(x, far), libm::ldexpf(x, far.clamp(-126, 127)));
            assert!(ours.to_bits() == clamped.to_bits() || (ours.is_nan() && clamped.is_nan()), "{x:e} {far}");
        }
    }

    #[test]
    fn round_half_away_is_roundf() {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let check = |x: f32| {
            let expected = libm::roundf(x) as i32;
            assert_eq!(round_half_away(x), expected, "{x:e} ({:08x})", x.to_bits());
        };
        for _ in 0..1_000_000 {
            crate::xorshift64(&mut state);
            check(f32::from_bits(state as u32));
            // Small magnitudes and exact halves, where rounding is decided.
            check((state >> 40) as i32 as f32 / 4.0 - 2.0e6);
        }
        for x in [0.5, -0.5, 1.5, -1.5, 0.499_999_97, -0.499_999_97, 8_388_607.5, 8_388_608.5, 2_147_483_520.0] {
            check(x);
            check(f32::from_bits(f32::to_bits(x) + 1));
            check(f32::from_bits(f32::to_bits(x) - 1));
        }
        for x in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, f32::MAX, f32::MIN, 2_147_483_648.0, -2_147_483_648.0] {
            check(x);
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

    /// Every kind of layer (input or hidden activations, 2- or 4-byte weights, ReLU, plain
    /// hidden or last; widths across the chunk size) equals the plain `i64` dot product, shift and
    /// saturation of the module's definition.
    #[test]
    fn every_layer_kind_matches_the_definition() {
        let mut state = 0x6a09_e667_f3bc_c908u64;
        let mut next = move || crate::xorshift64(&mut state);
        for case in 0..400 {
            let in_dim = 1 + (next() % 40) as usize;
            let out_dim = 1 + (next() % 70) as usize;
            let weight_bytes = if next() % 2 == 0 { 2u8 } else { 4 };
            let input_acts = next() % 2 == 0;
            let kind = next() % 3; // 0: ReLU hidden, 1: plain hidden, 2: last
            let in_frac = (next() % 16) as u8;
            let out_frac = (next() % 16) as u8;
            let weights: Vec<i64> = (0..in_dim * out_dim)
                .map(|_| {
                    let r = next() as i64;
                    if weight_bytes == 2 { i64::from(r as i16) } else { r % i64::from(WIDE_WEIGHT_LIMIT) }
                })
                .collect();
            let weight_bytes_le: Vec<u8> = weights
                .iter()
                .flat_map(|&w| {
                    if weight_bytes == 2 {
                        (w as i16).to_le_bytes().to_vec()
                    } else {
                        (w as i32).to_le_bytes().to_vec()
                    }
                })
                .collect();
            let biases: Vec<i64> = (0..out_dim).map(|_| (next() as i64) >> (20 + next() % 40)).collect();
            let bias_le: Vec<u8> = biases.iter().flat_map(|b| b.to_le_bytes()).collect();
            let fracs: Vec<u8> = (0..out_dim).map(|_| (next() % 24) as u8).collect();
            let layer = LayerData {
                in_dim: in_dim as u16,
                out_dim: out_dim as u16,
                relu: kind == 0,
                in_frac,
                out_frac,
                weight_frac: &fracs,
                weight_bytes,
                weights: &weight_bytes_le,
                bias: &bias_le,
            };
            let x16: Vec<i16> = (0..in_dim).map(|_| next() as i16).collect();
            let x32: Vec<i32> = (0..in_dim).map(|_| (next() as i32) >> (1 + next() % 8)).collect();
            let xs: Vec<i64> = if input_acts {
                x32.iter().map(|&v| i64::from(v)).collect()
            } else {
                x16.iter().map(|&v| i64::from(v)).collect()
            };
            let expected: Vec<i64> = (0..out_dim)
                .map(|o| {
                    let dot: i64 = (0..in_dim).map(|i| weights[o * in_dim + i] * xs[i]).sum();
                    let shift = i32::from(in_frac) + i32::from(fracs[o]) - i32::from(out_frac);
                    let exact = round_shift(dot + biases[o], shift.clamp(0, i32::from(MAX_SHIFT)) as u8);
                    match kind {
                        0 => exact.clamp(0, 32767),
                        1 => exact.clamp(-32768, 32767),
                        _ => exact.clamp(i64::from(i32::MIN), i64::from(i32::MAX)),
                    }
                })
                .collect();
            let got: Vec<i64> = if kind == 2 {
                let mut y = vec![0i32; out_dim];
                if input_acts {
                    dense_output(&layer, &x32, &mut y)
                } else {
                    dense_output(&layer, &x16, &mut y)
                }
                y.into_iter().map(i64::from).collect()
            } else {
                let mut y = vec![0i16; out_dim];
                if input_acts {
                    dense_hidden(&layer, &x32, &mut y)
                } else {
                    dense_hidden(&layer, &x16, &mut y)
                }
                y.into_iter().map(i64::from).collect()
            };
            assert_eq!(got, expected, "case {case}: {in_dim} -> {out_dim}, {weight_bytes}-byte weights, kind {kind}");
        }
    }
}
