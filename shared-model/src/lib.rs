//! # shared-model: the AdvEx-RL shield as exact integer arithmetic
//!
//! This crate is the single source of truth for the numbers of a deployed shield. The firmware
//! runs it, the simulator runs it in software-in-the-loop tests, and `host-trainer export` writes
//! models for it. Nobody else implements inference or the shield rule.
//!
//! ## What it does
//!
//! * **Fixed-point MLP inference** ([`fixed`]): Linear layers with ReLU, `i16` weights with one
//!   power-of-two scale per output channel, `i16` activations with one power-of-two scale per
//!   layer, `i64` accumulators. The twin critic heads are combined with `min`; the safety
//!   policy's output goes through a table-driven fixed-point `tanh` ([`tanh`]) and is scaled by
//!   `max_action`.
//! * **A float (`f32`) reference path** ([`float`]) for the same network shapes, so every
//!   fixed-point result can be compared with the model it came from.
//! * **The model contract** ([`contract`]): one versioned, self-describing, checksummed binary
//!   format (postcard payload framed by a magic number, a format version, a length and a CRC-32).
//! * **The shield rule** ([`shield`]): `decide(observation, task_action) -> Decision`. When
//!   `min(Q_adv,1, Q_adv,2)(s, a_task) >= threshold` the shield intervenes as the model's rule
//!   says: the paper's switch executes the safety policy's deterministic action; the checked
//!   rule has the critic judge that action too and executes the reverse of the proposed action
//!   if it fails; the blend rule executes the action nearest the task's, between it and the
//!   safety action, that the critic passes; the slide rule the first of the task action's
//!   one-component replacements by the safety action's that the critic passes, else the checked
//!   rule's; the trim rule the first one-component part of the safety action (the others zero)
//!   that the critic passes, else the reverse of the proposed action. A critic with an empty
//!   second head is a single head (`Q` = the first). Invalid inputs produce the model's
//!   fail-safe action.
//! * **The deadlock window** ([`deadlock`]), a fixed-capacity detector usable on the firmware.
//! * With the `std` feature only: the quantiser ([`quantize`]) that turns float networks into a
//!   model file, and the golden-vector generator ([`golden`]).
//! * With the `defmt` feature: `defmt::Format` for the types a firmware logs ([`Error`],
//!   [`Decision`], [`Outcome`], [`Source`], [`FailReason`], [`ShieldRule`], [`EnvId`]).
//!
//! ## Number formats (all documented again where they are used)
//!
//! | quantity | type | scale |
//! |---|---|---|
//! | network input (normalised observation / action) | `i32` (at most `2^30`); `i16` for a narrow input map (wide observations), zero-padded to a multiple of four | `2^-in_frac`, `in_frac` = 24 from the quantiser (14 for narrow inputs) |
//! | weight of output channel `o` | `i16`; input layer `i32` clamped to `+-2^24` | `2^-w_frac[o]` |
//! | bias of output channel `o` | `i64` | `2^-(in_frac + w_frac[o])`, i.e. the accumulator scale |
//! | accumulator | `i64` | products are at most `2^30` (`i16 x i16`) or `2^54` (`i32` input x 4-byte weight, first layer, `in_dim <= 100`): no overflow (see `fixed::Activation`) |
//! | hidden activation | `i16` | `2^-out_frac` of its layer, after round-and-saturate, then ReLU |
//! | last-layer output (Q value, policy mean) | `i32` | `2^-out_frac` |
//! | `tanh` output | `i16` | Q15 (`2^-15`) |
//!
//! **Why Q15 and not int8.** Measured under QEMU on standalone kernels, the best Q15 kernel
//! (SMLAD, two rows) needs 1.54 instructions per MAC on a Cortex-M4 and the best int8 kernel
//! 1.66: 16-bit is no slower, because SMLAD consumes 16-bit pairs and int8 must be
//! unpacked with SXTB16 first. It is 256 times finer, which matters here: the shield compares a Q
//! value with a threshold, and decisions near the threshold flip on small errors. The price is
//! twice the weight memory, irrelevant for the compact shield (a few thousand weights) and
//! decisive only for the paper-size one, which does not fit a 1 MiB part in either format.
//!
//! **Rounding**: every right shift by `s > 0` adds `2^(s-1)` first (round half up, towards
//! +infinity), with saturating addition; the result then saturates to the target type. Inputs are
//! quantised with `libm::roundf` (half away from zero) and a saturating cast. These rules are
//! integer-only or IEEE-exact `f32` operations, so the host (x86-64) and the firmware (Cortex-M4F)
//! produce bit-identical results; the golden vectors in `tests/golden/` pin them.
//!
//! **Error bounds** (stated and checked by `tests/fidelity.rs` and [`tanh`]): the fixed-point
//! `tanh` is within `6e-5` of `tanh` over all inputs. End to end on calibrated random networks
//! (widths 32 to 512, and Safety Gym's 72 and 88 observations through narrow inputs) the
//! fixed-point Q value is within `1e-3` of the Q spread of the float value (measured `9.6e-5` to
//! `4.6e-4`), the safety action within `3e-3 * max_action` (measured up to `1.6e-3`), and at least
//! 99.9% of shield decisions agree with a threshold at the median Q.
//! The limit is the `i16` hidden activations: `2^-15..2^-14` of each layer's largest value.
//!
//! ## Embed a model and decide
//!
//! A firmware embeds the file `host-trainer export` wrote, validates it once at boot and decides
//! every tick; nothing allocates. The scratch width `W` of [`FixedShield`] must be at least
//! [`Model::required_width`] (the widest layer; 32 for the compact shields), or `new` fails with
//! [`Error::CapacityExceeded`]. Its scratch ([`fixed::Scratch`]) takes `8 * 32 + 4 * W` bytes;
//! one whole decision of a compact shield measures 520 bytes of stack on a Cortex-M4F.
//!
//! ```
//! use shared_model::{FixedShield, Model, Source};
//!
//! // In flash: the firmware's committed Navigation 2 shield.
//! static MODEL: &[u8] = include_bytes!("../../firmware-shield/models/nav2-compact.bin");
//!
//! let model = Model::parse(MODEL)?; // magic, version, length, CRC and every shape and scale
//! assert!(model.required_width() <= 32);
//! let shield = FixedShield::<32>::new(model)?;
//!
//! // Each tick: the observation and the task policy's proposed action.
//! let decision = shield.decide(&[-30.0, 2.0], &[1.0, 0.0]);
//! assert_eq!(decision.action.as_slice().len(), 2);
//! assert_ne!(decision.source(), Source::FailSafe);
//!
//! // Invalid inputs never reach the networks: the model's fail-safe action, with the reason.
//! let refused = shield.decide(&[f32::NAN, 0.0], &[1.0, 0.0]);
//! assert_eq!(refused.source(), Source::FailSafe);
//! assert_eq!(refused.fail_reason(), Some(shared_model::FailReason::NonFiniteObservation));
//!
//! // A corrupted file is refused before anything runs.
//! let mut corrupt = MODEL.to_vec();
//! corrupt[100] ^= 1;
//! assert_eq!(Model::parse(&corrupt).unwrap_err(), shared_model::Error::Checksum);
//! # Ok::<(), shared_model::Error>(())
//! ```
//!
//! ## Invariants
//!
//! * `#![no_std]`, no allocator (the `std` feature adds host-only writers, never used by the
//!   decision path).
//! * The decision path cannot panic: no `unwrap`, no unchecked indexing, no unchecked arithmetic.
//!   Clippy enforces this for the whole crate outside tests (`indexing_slicing`, `unwrap_used`,
//!   `expect_used`, `panic`, `arithmetic_side_effects` are denied).
//! * A [`contract::Model`] only exists after full validation: every shape, every shift, the chain
//!   of scales between layers and the CRC have been checked, at boot or, for a model compiled
//!   into the image, by the build on a host ([`Validated`]; the boot then checks that the bytes
//!   in flash are those bytes). Inference code can therefore rely on shapes without re-checking
//!   them, and still never indexes unchecked.
//!
//! ## What it deliberately does not do
//!
//! I/O, training, randomness, allocation on the decision path, or any float maths whose result
//! could differ between targets (no transcendental `f32` functions at decision time: `tanh` is a
//! table).
#![cfg_attr(not(feature = "std"), no_std)]
#![cfg_attr(
    not(test),
    deny(
        clippy::unwrap_used,
        clippy::expect_used,
        clippy::panic,
        clippy::indexing_slicing,
        clippy::arithmetic_side_effects,
        clippy::unreachable,
        clippy::todo,
        clippy::unimplemented
    )
)]

pub mod contract;
pub mod deadlock;
pub mod fixed;
pub mod float;
pub mod shield;
pub mod tanh;

#[cfg(feature = "std")]
pub mod golden;
#[cfg(feature = "std")]
pub mod quantize;

pub use contract::{EnvId, Model, Provenance, ShieldRule, ShieldSpec, Validated};
pub use deadlock::{DeadlockDetector, MatchMode};
pub use shield::{Decision, FailReason, FixedShield, FloatShield, Outcome, Source};

/// Largest observation dimension a model may declare: Safety-Gymnasium's Point and Car tasks
/// (CarGoal1 72, CarButton1 88) with room to spare. Fixed arrays of this size sit in
/// [`ShieldSpec`] and the firmware's sensor readings; the model file stores only the declared
/// dimensions.
pub const MAX_OBS_DIM: usize = 96;
/// Largest action dimension a model may declare.
pub const MAX_ACT_DIM: usize = 4;
/// Largest network input (the critic sees observation and action side by side).
pub const MAX_IN_DIM: usize = MAX_OBS_DIM + MAX_ACT_DIM;
/// Largest number of layers in one network (a critic head or the policy).
pub const MAX_LAYERS: usize = 6;

/// Everything that can go wrong when loading, validating or writing a model.
///
/// Small and `Copy` so that firmware can store and report it without allocation. New reasons may
/// be added in later versions, so a `match` on it needs a catch-all arm.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[non_exhaustive]
pub enum Error {
    /// The byte stream is shorter than its header or its declared length.
    Truncated,
    /// The first four bytes are not [`contract::MAGIC`].
    BadMagic,
    /// The format version is not one this build understands.
    UnsupportedVersion(u16),
    /// The declared payload length does not match the bytes present.
    LengthMismatch,
    /// The CRC-32 over header and payload does not match.
    Checksum,
    /// The payload does not decode as a model of this format version.
    Malformed,
    /// Layer shapes do not chain, or do not match the declared dimensions.
    ShapeMismatch,
    /// A dimension, layer count or width exceeds a fixed capacity of this build.
    CapacityExceeded,
    /// A quantisation parameter is out of range (shift, fraction bits, scale chain).
    BadQuantisation,
    /// A shield parameter is invalid (non-finite bound, empty range, bad threshold).
    BadSpec,
    /// The output buffer is too small to hold the serialised model.
    BufferTooSmall,
    /// The bytes are not the ones a [`contract::Validated`] record vouches for (other length or
    /// CRC).
    NotValidated,
}

impl core::fmt::Display for Error {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let text = match self {
            Error::Truncated => "model data is truncated",
            Error::BadMagic => "not an advex-shield model (bad magic number)",
            Error::UnsupportedVersion(_) => "unsupported model format version",
            Error::LengthMismatch => "declared model length does not match the data",
            Error::Checksum => "model checksum mismatch (corrupted file)",
            Error::Malformed => "model payload is malformed",
            Error::ShapeMismatch => "layer shapes are inconsistent",
            Error::CapacityExceeded => "model exceeds a fixed capacity of this build",
            Error::BadQuantisation => "invalid quantisation parameters",
            Error::BadSpec => "invalid shield parameters",
            Error::BufferTooSmall => "output buffer too small",
            Error::NotValidated => "model is not the one validated when the image was built",
        };
        f.write_str(text)?;
        if let Error::UnsupportedVersion(v) = self {
            write!(f, " ({v}, this build reads {} to {})", contract::OLDEST_READ_VERSION, contract::FORMAT_VERSION)?;
        }
        Ok(())
    }
}

impl core::error::Error for Error {}

/// The unit tests' random source: one xorshift64 step of `state`, returning the new state.
#[cfg(test)]
pub(crate) fn xorshift64(state: &mut u64) -> u64 {
    *state ^= *state << 13;
    *state ^= *state >> 7;
    *state ^= *state << 17;
    *state
}
