//! # advex-shield-capi: the shield for C firmware
//!
//! A C interface to `firmware-shield`'s control loop, built as a static library
//! (`libadvex_shield.a`) for `thumbv7em-none-eabihf` and for the host, with the header
//! `include/advex_shield.h` generated from this file by cbindgen. A C firmware:
//!
//! 1. reserves an [`AxshShield`] (statically sized, e.g. a `static`; no allocation anywhere),
//! 2. calls [`axsh_init`] once at boot with the model bytes (in flash: they are read in place and
//!    must stay valid and unchanged while the shield is used),
//! 3. calls [`axsh_decide`] every control tick with the observation and the task policy's
//!    proposed action, and actuates the returned action,
//! 4. reads [`axsh_counters`] and [`axsh_model_error`] for its diagnostics.
//!
//! ## Invariants
//!
//! * Every function checks its pointers and returns an integer code ([`AXSH_OK`] or a negative
//!   `AXSH_ERR_*`); nothing panics across the boundary (the crate denies the panicking
//!   constructs, as `shared-model` does), nothing allocates.
//! * A shield whose model failed validation still answers every [`axsh_decide`] with the
//!   fallback action given to [`axsh_init`] and counts it, exactly as the Rust loop does; the
//!   decisions are `firmware-shield`'s, bit for bit (the QEMU test runs a C program against the
//!   host's `shared-model`).
//! * Timing is optional: with a clock function the decision is timed and one over the budget is
//!   an overrun (fail-safe action); the clock must follow `firmware_shield::Clock`'s contract (a
//!   32-bit up-counter wrapping over its full range).
//!
//! ## Not here
//!
//! The loop's pacing and the sensor hand-off belong to the C firmware (its RTOS or timer); this
//! library is the decision only. Models wider than [`AXSH_MAX_WIDTH`] are refused
//! ([`AXSH_ERR_MODEL_CAPACITY`]).
#![cfg_attr(target_os = "none", no_std)]
#![deny(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing,
    clippy::arithmetic_side_effects
)]
// The C boundary: raw pointers from the caller, memory the caller provides.
#![allow(unsafe_code)]

use core::mem::{align_of, size_of};

use firmware_shield::{Clock, ControlLoop, FailCause, FailReason, Status};

/// The widest layer a model may have.
pub const AXSH_MAX_WIDTH: usize = 128;
/// The most action components (the action buffer of [`AxshOutput`]).
pub const AXSH_MAX_ACT_DIM: usize = 4;
/// Bytes of caller memory one shield needs (see [`AxshShield`]).
pub const AXSH_SHIELD_BYTES: usize = 6144;

/// Success.
pub const AXSH_OK: i32 = 0;
/// A pointer argument was null.
pub const AXSH_ERR_NULL: i32 = -1;
/// The shield memory was not initialised by [`axsh_init`].
pub const AXSH_ERR_NOT_INITIALISED: i32 = -2;
/// The model is shorter than its header or its declared length.
pub const AXSH_ERR_MODEL_TRUNCATED: i32 = -10;
/// The bytes are not an advex-shield model.
pub const AXSH_ERR_MODEL_MAGIC: i32 = -11;
/// The model's format version is not one this build reads.
pub const AXSH_ERR_MODEL_VERSION: i32 = -12;
/// The declared length does not match the bytes.
pub const AXSH_ERR_MODEL_LENGTH: i32 = -13;
/// The checksum does not match (a corrupt model).
pub const AXSH_ERR_MODEL_CHECKSUM: i32 = -14;
/// The payload does not decode.
pub const AXSH_ERR_MODEL_MALFORMED: i32 = -15;
/// Layer shapes do not chain.
pub const AXSH_ERR_MODEL_SHAPE: i32 = -16;
/// The model exceeds a capacity of this build (e.g. a layer wider than [`AXSH_MAX_WIDTH`]).
pub const AXSH_ERR_MODEL_CAPACITY: i32 = -17;
/// A quantisation parameter is out of range.
pub const AXSH_ERR_MODEL_QUANTISATION: i32 = -18;
/// A shield parameter is invalid.
pub const AXSH_ERR_MODEL_SPEC: i32 = -19;
/// Any other model error.
pub const AXSH_ERR_MODEL_OTHER: i32 = -20;

/// [`AxshOutput::status`]: the task policy's action went through.
pub const AXSH_STATUS_TASK: i32 = 0;
/// The shield fired: the safety policy's action.
pub const AXSH_STATUS_SAFETY: i32 = 1;
/// The shield fired and passed a blend of the task and the safety action.
pub const AXSH_STATUS_BLENDED: i32 = 2;
/// The shield fired and rejected the safety action too: the reverse of the proposed action.
pub const AXSH_STATUS_RETREAT: i32 = 3;
/// Fail-safe action: the inputs were invalid (`detail` says how).
pub const AXSH_STATUS_FAIL_INPUT: i32 = 4;
/// Fail-safe (fallback) action: the model failed validation (`detail` is its error code).
pub const AXSH_STATUS_FAIL_MODEL: i32 = 5;
/// Fail-safe action: the decision took longer than the budget.
pub const AXSH_STATUS_OVERRUN: i32 = 6;

/// [`AxshOutput::detail`] with [`AXSH_STATUS_FAIL_INPUT`]: wrong observation or action length.
pub const AXSH_INPUT_DIMENSION: i32 = 1;
/// An observation component is NaN or infinite.
pub const AXSH_INPUT_NONFINITE_OBSERVATION: i32 = 2;
/// An observation component is out of range.
pub const AXSH_INPUT_OBSERVATION_RANGE: i32 = 3;
/// A proposed action component is NaN or infinite.
pub const AXSH_INPUT_NONFINITE_ACTION: i32 = 4;
/// A proposed action component is out of range.
pub const AXSH_INPUT_ACTION_RANGE: i32 = 5;

/// Caller-provided memory for one shield: declare it `static` (or on a stack that outlives its
/// use) and hand it to [`axsh_init`].
#[repr(C, align(8))]
pub struct AxshShield {
    /// Private to the library: never read or written by the caller.
    pub opaque: [u8; AXSH_SHIELD_BYTES],
}

/// One decision.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxshOutput {
    /// The action to actuate (the first `len` components).
    pub action: [f32; AXSH_MAX_ACT_DIM],
    /// Its dimension.
    pub len: u32,
    /// What happened: an `AXSH_STATUS_*` code.
    pub status: i32,
    /// With [`AXSH_STATUS_FAIL_INPUT`] an `AXSH_INPUT_*` code, with [`AXSH_STATUS_FAIL_MODEL`]
    /// an `AXSH_ERR_MODEL_*` code; otherwise 0.
    pub detail: i32,
    /// 1 when the critic ran and `q_fixed` holds its fixed-point value.
    pub has_q: u32,
    /// The critic's value in the model's fixed point.
    pub q_fixed: i32,
    /// Clock ticks the decision took (0 without a clock).
    pub elapsed: u32,
}

/// Event counters since [`axsh_init`] (saturating).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct AxshCounters {
    /// Decisions made.
    pub ticks: u32,
    /// Task actions.
    pub task: u32,
    /// Safety-policy actions.
    pub safety: u32,
    /// Blended actions.
    pub blended: u32,
    /// Retreats.
    pub retreat: u32,
    /// Fail-safe because of invalid inputs.
    pub invalid_input: u32,
    /// Fail-safe because the model is unusable.
    pub model_fault: u32,
    /// Overruns.
    pub overrun: u32,
}

/// A clock: ticks of a free-running 32-bit up-counter (`firmware_shield::Clock`'s contract).
pub type AxshClock = Option<unsafe extern "C" fn() -> u32>;

/// Marks memory that [`axsh_init`] set up.
const INITIALISED: u32 = 0x4158_5348;

/// What lives in an [`AxshShield`].
struct State {
    initialised: u32,
    clock: AxshClock,
    ctl: ControlLoop<'static, AXSH_MAX_WIDTH>,
}

const _: () = assert!(size_of::<State>() <= AXSH_SHIELD_BYTES, "AXSH_SHIELD_BYTES is too small");
const _: () = assert!(align_of::<State>() <= align_of::<AxshShield>(), "AxshShield is not aligned enough");
const _: () = assert!(AXSH_MAX_ACT_DIM == firmware_shield::MAX_ACT_DIM, "AXSH_MAX_ACT_DIM differs");

struct ExternClock(unsafe extern "C" fn() -> u32);

impl Clock for ExternClock {
    fn now(&self) -> u32 {
        // SAFETY: the caller's clock function, as given to `axsh_init`.
        unsafe { (self.0)() }
    }
}

/// Stands in when the caller gave no clock: every decision takes 0 ticks.
struct NoClock;

impl Clock for NoClock {
    fn now(&self) -> u32 {
        0
    }
}

fn model_error_code(e: shared_model::Error) -> i32 {
    use shared_model::Error as E;
    match e {
        E::Truncated => AXSH_ERR_MODEL_TRUNCATED,
        E::BadMagic => AXSH_ERR_MODEL_MAGIC,
        E::UnsupportedVersion(_) => AXSH_ERR_MODEL_VERSION,
        E::LengthMismatch => AXSH_ERR_MODEL_LENGTH,
        E::Checksum => AXSH_ERR_MODEL_CHECKSUM,
        E::Malformed => AXSH_ERR_MODEL_MALFORMED,
        E::ShapeMismatch => AXSH_ERR_MODEL_SHAPE,
        E::CapacityExceeded => AXSH_ERR_MODEL_CAPACITY,
        E::BadQuantisation => AXSH_ERR_MODEL_QUANTISATION,
        E::BadSpec => AXSH_ERR_MODEL_SPEC,
        _ => AXSH_ERR_MODEL_OTHER,
    }
}

fn input_code(reason: FailReason) -> i32 {
    match reason {
        FailReason::DimensionMismatch => AXSH_INPUT_DIMENSION,
        FailReason::NonFiniteObservation => AXSH_INPUT_NONFINITE_OBSERVATION,
        FailReason::ObservationOutOfRange => AXSH_INPUT_OBSERVATION_RANGE,
        FailReason::NonFiniteAction => AXSH_INPUT_NONFINITE_ACTION,
        FailReason::ActionOutOfRange => AXSH_INPUT_ACTION_RANGE,
    }
}

/// A slice from a C pointer and length; `None` for a null pointer with a non-zero length.
///
/// # Safety
/// A non-null `ptr` must point to `len` readable values that stay unchanged during the call.
unsafe fn slice<'a, T>(ptr: *const T, len: usize) -> Option<&'a [T]> {
    if len == 0 {
        return Some(&[]);
    }
    // SAFETY: non-null, and the caller vouches for `len` values.
    (!ptr.is_null()).then(|| unsafe { core::slice::from_raw_parts(ptr, len) })
}

/// The initialised state in `shield`, or the error code.
///
/// # Safety
/// `shield` is null or points to an `AxshShield` not otherwise borrowed during the call.
unsafe fn state<'a>(shield: *mut AxshShield) -> Result<&'a mut State, i32> {
    if shield.is_null() {
        return Err(AXSH_ERR_NULL);
    }
    let state = shield.cast::<State>();
    // SAFETY: `AxshShield` is at least as large and aligned as `State` (the const asserts). The
    // marker word is read on its own first (any bit pattern is a valid `u32`); only memory that
    // `axsh_init` wrote carries it, and only then is the whole taken as a `State`.
    if unsafe { core::ptr::addr_of!((*state).initialised).read() } != INITIALISED {
        return Err(AXSH_ERR_NOT_INITIALISED);
    }
    // SAFETY: initialised by `axsh_init`, and not otherwise borrowed per the contract.
    Ok(unsafe { &mut *state })
}

/// Set up a shield in `shield`'s memory and validate the model (magic, version, length, CRC,
/// every shape and scale). Returns [`AXSH_OK`], [`AXSH_ERR_NULL`], or the model's
/// `AXSH_ERR_MODEL_*` code; after a model error the shield still works and answers every
/// decision with `fallback` (the board's own safe action, `fallback_len` values, at most
/// [`AXSH_MAX_ACT_DIM`]). `budget` is the longest acceptable decision in `clock` ticks (ignored
/// without a clock).
///
/// # Safety
/// `shield` points to writable memory for one [`AxshShield`]; `model` to `model_len` bytes that
/// stay valid and unchanged for as long as the shield is used (flash, or a `static`);
/// `fallback` to `fallback_len` floats.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn axsh_init(
    shield: *mut AxshShield,
    model: *const u8,
    model_len: usize,
    fallback: *const f32,
    fallback_len: usize,
    clock: AxshClock,
    budget: u32,
) -> i32 {
    // SAFETY: per this function's contract.
    let (Some(model), Some(fallback)) = (unsafe { slice(model, model_len) }, unsafe { slice(fallback, fallback_len) })
    else {
        return AXSH_ERR_NULL;
    };
    if shield.is_null() {
        return AXSH_ERR_NULL;
    }
    let slot = shield.cast::<State>();
    // SAFETY: `slot` is valid for a write of `State` (size and alignment asserted above); the
    // previous contents are bytes, never dropped.
    unsafe {
        slot.write(State {
            initialised: INITIALISED,
            clock,
            ctl: ControlLoop::new(fallback, if clock.is_some() { budget } else { u32::MAX }),
        })
    };
    // SAFETY: just written; the model outlives the shield per the contract (hence `'static`).
    let state = unsafe { &mut *slot };
    let model: &'static [u8] = unsafe { core::slice::from_raw_parts(model.as_ptr(), model.len()) };
    state.ctl.load(model);
    state.ctl.model_error().map_or(AXSH_OK, model_error_code)
}

/// One decision: the observation (`obs_len` values) and the task policy's proposed action
/// (`act_len` values) in, the action to actuate and what happened in `*out`. Returns
/// [`AXSH_OK`] (also for fail-safe decisions: `out->status` says which), [`AXSH_ERR_NULL`] or
/// [`AXSH_ERR_NOT_INITIALISED`] (then `*out` is untouched and nothing was decided).
///
/// # Safety
/// `shield` points to an [`AxshShield`] (initialised or not); `obs` and `proposed` to their
/// lengths of floats; `out` to a writable [`AxshOutput`].
#[unsafe(no_mangle)]
pub unsafe extern "C" fn axsh_decide(
    shield: *mut AxshShield,
    obs: *const f32,
    obs_len: usize,
    proposed: *const f32,
    act_len: usize,
    out: *mut AxshOutput,
) -> i32 {
    // SAFETY: per this function's contract.
    let state = match unsafe { state(shield) } {
        Ok(s) => s,
        Err(code) => return code,
    };
    // SAFETY: per this function's contract.
    let (Some(obs), Some(proposed)) = (unsafe { slice(obs, obs_len) }, unsafe { slice(proposed, act_len) }) else {
        return AXSH_ERR_NULL;
    };
    if out.is_null() {
        return AXSH_ERR_NULL;
    }
    let tick = match state.clock {
        Some(f) => state.ctl.step(obs, proposed, &ExternClock(f)),
        None => state.ctl.step(obs, proposed, &NoClock),
    };
    let (status, detail) = match tick.status {
        Status::Task => (AXSH_STATUS_TASK, 0),
        Status::Safety => (AXSH_STATUS_SAFETY, 0),
        Status::Blended => (AXSH_STATUS_BLENDED, 0),
        Status::Retreat => (AXSH_STATUS_RETREAT, 0),
        Status::FailSafe(FailCause::Input(reason)) => (AXSH_STATUS_FAIL_INPUT, input_code(reason)),
        Status::FailSafe(FailCause::Model(e)) => (AXSH_STATUS_FAIL_MODEL, model_error_code(e)),
        // `step` reads no sensors (the C firmware does), so it never reports their fault.
        Status::FailSafe(FailCause::SensorFault) => (AXSH_STATUS_FAIL_INPUT, AXSH_INPUT_DIMENSION),
        Status::Overrun => (AXSH_STATUS_OVERRUN, 0),
    };
    let output = AxshOutput {
        action: tick.action,
        len: u32::try_from(tick.len).unwrap_or(u32::MAX),
        status,
        detail,
        has_q: u32::from(tick.q_fixed.is_some()),
        q_fixed: tick.q_fixed.unwrap_or(0),
        elapsed: tick.elapsed,
    };
    // SAFETY: non-null and writable per the contract.
    unsafe { out.write(output) };
    AXSH_OK
}

/// Copy the counters into `*out`. Returns [`AXSH_OK`], [`AXSH_ERR_NULL`] or
/// [`AXSH_ERR_NOT_INITIALISED`].
///
/// # Safety
/// `shield` points to an [`AxshShield`]; `out` to a writable [`AxshCounters`].
#[unsafe(no_mangle)]
pub unsafe extern "C" fn axsh_counters(shield: *mut AxshShield, out: *mut AxshCounters) -> i32 {
    // SAFETY: per this function's contract.
    let state = match unsafe { state(shield) } {
        Ok(s) => s,
        Err(code) => return code,
    };
    if out.is_null() {
        return AXSH_ERR_NULL;
    }
    let n = state.ctl.counters();
    let counters = AxshCounters {
        ticks: n.ticks,
        task: n.task,
        safety: n.safety,
        blended: n.blended,
        retreat: n.retreat,
        invalid_input: n.invalid_input,
        model_fault: n.model_fault,
        overrun: n.overrun,
    };
    // SAFETY: non-null and writable per the contract.
    unsafe { out.write(counters) };
    AXSH_OK
}

/// The model's validation result: [`AXSH_OK`] when it is in use, its `AXSH_ERR_MODEL_*` code
/// when the shield runs on the fallback action, or [`AXSH_ERR_NULL`] /
/// [`AXSH_ERR_NOT_INITIALISED`].
///
/// # Safety
/// `shield` points to an [`AxshShield`].
#[unsafe(no_mangle)]
pub unsafe extern "C" fn axsh_model_error(shield: *mut AxshShield) -> i32 {
    // SAFETY: per this function's contract.
    match unsafe { state(shield) } {
        Ok(state) => state.ctl.model_error().map_or(AXSH_OK, model_error_code),
        Err(code) => code,
    }
}

#[cfg(target_os = "none")]
#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    // Unreachable by construction (the crate denies panicking code); a trap, should it happen.
    loop {
        core::hint::spin_loop();
    }
}
