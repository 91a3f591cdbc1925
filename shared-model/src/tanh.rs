//! Fixed-point `tanh`: a 513-entry Q15 table over `[0, 8]` with linear interpolation.
//!
//! Why a table: it is integer-only, so host and firmware agree bit for bit, it costs one
//! multiply per call, and its 1 KiB lives in flash.
//!
//! Error: interpolation between knots 1/64 apart adds at most `h^2/8 * max|tanh''| ~ 2.3e-5`,
//! table rounding `1.5e-5`, output rounding `1.5e-5`; beyond 8 the result saturates to
//! `32767/32768` (true value `1 - 2.3e-7`). The stated bound, checked exhaustively over a dense
//! grid by the tests, is [`MAX_ABS_ERROR`].

#[path = "tanh_table.rs"]
mod table;
use table::TANH_TABLE;

/// Largest absolute error of [`tanh_q15`] against `tanh`, in real units.
pub const MAX_ABS_ERROR: f64 = 6.0e-5;

/// Knots per unit of input.
const KNOTS_PER_UNIT_LOG2: u32 = 6;
/// Fraction bits of the interpolation position.
const POS_FRAC: u32 = 16;
const LAST_KNOT: u64 = 512;

/// `tanh(x)` in Q15, where `x = value * 2^-frac`.
///
/// Total over all inputs: saturates to +-32767 for `|x| >= 8`, never panics.
pub fn tanh_q15(value: i32, frac: u8) -> i16 {
    let magnitude = u64::from(value.unsigned_abs());
    // Position in knot units with POS_FRAC fraction bits: |x| * 64 * 2^16.
    let target = KNOTS_PER_UNIT_LOG2 + POS_FRAC;
    let frac = u32::from(frac);
    let pos = if frac >= target {
        magnitude.wrapping_shr(frac.wrapping_sub(target).min(63))
    } else {
        // magnitude < 2^31 and the shift is at most 22, so this cannot overflow a u64.
        magnitude.wrapping_shl(target.wrapping_sub(frac))
    };
    let knot = pos.wrapping_shr(POS_FRAC);
    let magnitude_q15: i64 = if knot >= LAST_KNOT {
        i64::from(i16::MAX)
    } else {
        let within = (pos & ((1u64 << POS_FRAC).wrapping_sub(1))) as i64;
        let lo = knot_value(knot);
        let hi = knot_value(knot.wrapping_add(1));
        let step = hi.wrapping_sub(lo).wrapping_mul(within);
        lo.wrapping_add(step.wrapping_add(1 << (POS_FRAC - 1)).wrapping_shr(POS_FRAC))
    };
    let signed = if value < 0 { magnitude_q15.wrapping_neg() } else { magnitude_q15 };
    signed.clamp(i64::from(i16::MIN).wrapping_add(1), i64::from(i16::MAX)) as i16
}

fn knot_value(knot: u64) -> i64 {
    usize::try_from(knot).ok().and_then(|k| TANH_TABLE.get(k)).map_or(i64::from(i16::MAX), |&v| i64::from(v))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_matches_libm() {
        for (k, &entry) in TANH_TABLE.iter().enumerate() {
            let exact = libm::round(libm::tanh(k as f64 / 64.0) * 32768.0).min(32767.0);
            assert_eq!(f64::from(entry), exact, "entry {k}");
        }
    }

    #[test]
    fn error_bound_holds_on_dense_grid() {
        let frac = 16u8;
        let mut worst = 0.0f64;
        // Every input step of 2^-12 over [-10, 10], plus a few fraction formats.
        for f in [frac, 8, 24, 30] {
            let step = 1i64 << (f.saturating_sub(12));
            let limit = 10i64 << f;
            let limit = limit.min(i64::from(i32::MAX));
            let mut v = -limit;
            while v <= limit {
                let x = v as f64 / (1u64 << f) as f64;
                let got = f64::from(tanh_q15(v as i32, f)) / 32768.0;
                worst = worst.max((got - libm::tanh(x)).abs());
                v += step;
            }
        }
        assert!(worst <= MAX_ABS_ERROR, "worst error {worst}");
        assert!(worst > 1e-6, "suspiciously exact: {worst}");
    }

    #[test]
    fn odd_monotone_and_saturating() {
        let mut prev = i16::MIN;
        for v in (-(9 << 16)..(9 << 16)).step_by(97) {
            let y = tanh_q15(v, 16);
            assert_eq!(y, -tanh_q15(-v, 16));
            assert!(y >= prev, "not monotone at {v}");
            prev = y;
        }
        assert_eq!(tanh_q15(i32::MAX, 0), 32767);
        assert_eq!(tanh_q15(i32::MIN, 0), -32767);
        assert_eq!(tanh_q15(0, 0), 0);
        assert_eq!(tanh_q15(i32::MIN, 255), 0);
    }
}
