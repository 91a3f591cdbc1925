//! # firmware-shield: the shield in a fixed-rate control loop
//!
//! The deployable part of advex-shield. Each control tick takes the observation and the task
//! policy's proposed action, asks the `shared-model` shield, and returns the action to actuate
//! with a [`Status`]. This crate adds only what a controller needs around the shield rule (which
//! lives in `shared-model` and nowhere else):
//!
//! * **Boot-time validation**: [`ControlLoop::load`] parses and validates the model (magic,
//!   version, length, CRC, every shape and scale) and checks that it fits the loop's scratch
//!   width. A model that fails leaves the loop in a permanent fail-safe mode that actuates the
//!   board's own fallback action and counts every tick; it never panics or hangs.
//! * **Fail-safe on bad input**: non-finite or out-of-bounds observations and actions produce
//!   the model's fail-safe action (decided by `shared-model`), counted per tick.
//! * **Overrun detection**: every decision is timed with the board's [`Clock`]; one that takes
//!   longer than the tick budget actuates the fail-safe action instead (the decision cannot be
//!   trusted to have arrived in time) and is counted.
//! * **Seams**: [`Sensors`], [`Actuators`], [`Clock`] and [`Pacer`] are traits, so a board crate
//!   or a test harness plugs in. The [`Clock`] contract (a 32-bit up-counter wrapping over its
//!   full range) is what makes the overrun check right across counter wraps.
//! * **Board pieces** that are easy to get subtly wrong: the [`clock`] module's `SysTickClock`
//!   (tick interrupt, race-free pacing, and a clock extended across reloads) and `DwtClock`
//!   (feature `cortex-m`), and [`Mailbox`], a tear-free hand-off of sensor words from an
//!   interrupt handler to the loop.
//!
//! ## Invariants
//!
//! `#![no_std]`, no heap, no panics on the control path (the same clippy lints as
//! `shared-model`). The scratch width `W` is a const generic: the loop's stack use is fixed at
//! compile time. The model (about 1 KB decoded) is parsed straight into the loop
//! ([`ControlLoop::new`], then [`ControlLoop::load`]) and never moved: a firmware built that way
//! carries no `memcpy` and boots in about 2 KB of stack.
//!
//! ## The PIL image
//!
//! `src/bin/shield-pil.rs` (feature `qemu`) runs this loop on QEMU's `mps2-an386` (Cortex-M4F)
//! over recorded inputs, emits every decision over semihosting, and exits with a status code;
//! `tests/tests/qemu.rs` compares every output with the host's `shared-model` bit for bit.
#![cfg_attr(not(test), no_std)]
#![cfg_attr(
    not(test),
    deny(
        clippy::unwrap_used,
        clippy::expect_used,
        clippy::panic,
        clippy::indexing_slicing,
        clippy::arithmetic_side_effects
    )
)]

use shared_model::fixed::Scratch;
pub use shared_model::{Decision, FailReason, FixedShield, MAX_ACT_DIM, MAX_OBS_DIM, Model, Outcome, Source};

pub mod clock;
pub mod link;
pub mod mailbox;
#[cfg(all(feature = "qemu", target_arch = "arm"))]
pub mod qemu;

pub use clock::{Clock, Pacer};
#[cfg(all(feature = "cortex-m", target_arch = "arm"))]
pub use clock::{DwtClock, SysTickClock};
pub use mailbox::{Mailbox, MailboxSensors, Snapshot};

/// One sensor reading: the observation and the task policy's proposed action, borrowed from the
/// sensors' own storage, so that a tick copies nothing (a reading of Safety Gym's 88 values is
/// 350 bytes). Their lengths are checked against the model by the shield: a reading of the wrong
/// size is answered with the fail-safe action.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reading<'s> {
    /// Observation values.
    pub obs: &'s [f32],
    /// Proposed action.
    pub proposed: &'s [f32],
}

/// Where readings come from. A failed read is a fault, answered with the fail-safe action.
pub trait Sensors {
    /// The reading of this tick, or `None` on a sensor fault.
    fn read(&mut self) -> Option<Reading<'_>>;
}

/// Where actions go.
pub trait Actuators {
    /// Command the actuators.
    fn write(&mut self, action: &[f32]);
}

/// Why the loop fell back to a fail-safe action.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum FailCause {
    /// The shield rejected the inputs.
    Input(FailReason),
    /// The model failed validation at boot; the loop runs the board's fallback action.
    Model(shared_model::Error),
    /// The sensors reported a fault.
    SensorFault,
}

/// What one tick did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Status {
    /// The task policy's action went through.
    Task,
    /// The shield fired: the safety policy's action (with the `Trim` rule, one component of
    /// it, the others zero).
    Safety,
    /// The shield fired and passed a blend of the task and the safety action (the model's
    /// rule is `Blend` or `Slide`).
    Blended,
    /// The shield fired and its critic rejected the safety action too: the reverse of the
    /// proposed action (the model's rule is `Checked`, `Slide` or `Trim`).
    Retreat,
    /// A fail-safe action, and why.
    FailSafe(FailCause),
    /// The decision took longer than the tick budget: fail-safe action.
    Overrun,
}

impl Status {
    /// One letter per outcome, as the PIL images print and send it: `T` task, `S` safety,
    /// `B` blended, `R` retreat, `F` invalid input, `M` model or sensor fault, `O` overrun.
    pub fn code(self) -> u8 {
        match self {
            Status::Task => b'T',
            Status::Safety => b'S',
            Status::Blended => b'B',
            Status::Retreat => b'R',
            Status::FailSafe(FailCause::Input(_)) => b'F',
            Status::FailSafe(_) => b'M',
            Status::Overrun => b'O',
        }
    }
}

/// Event counters since boot (saturating).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Counters {
    /// Ticks run.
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
    /// Fail-safe because of a sensor fault.
    pub sensor_fault: u32,
    /// Overruns.
    pub overrun: u32,
    /// Period boundaries [`ControlLoop::run`] slept through because a tick took longer than a
    /// period (the loop then ran late, not at its rate).
    pub missed_periods: u32,
}

/// The output of one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickOutput {
    /// The action to actuate.
    pub action: [f32; MAX_ACT_DIM],
    /// Its dimension.
    pub len: usize,
    /// What happened.
    pub status: Status,
    /// The critic's fixed-point value, when the critic ran.
    pub q_fixed: Option<i32>,
    /// Clock ticks the decision took.
    pub elapsed: u32,
}

impl TickOutput {
    /// The action components.
    pub fn action(&self) -> &[f32] {
        self.action.get(..self.len).unwrap_or(&[])
    }
}

/// The control loop around one shield.
pub struct ControlLoop<'a, const W: usize> {
    /// `None` when the model failed validation at boot (`model_error` says why). Built in place
    /// ([`FixedShield::parse_into`]): the model is never copied.
    shield: Option<FixedShield<'a, W>>,
    model_error: shared_model::Error,
    /// Kept across ticks: zeroing it every decision would cost about 160 instructions.
    scratch: Scratch<W>,
    fallback: [f32; MAX_ACT_DIM],
    fallback_len: usize,
    budget: u32,
    counters: Counters,
}

impl<'a, const W: usize> ControlLoop<'a, W> {
    /// A loop without a model yet (every tick actuates `fallback` and counts a model fault until
    /// [`Self::load`] succeeds). `fallback` is the board's own safe action, used only when the
    /// model is unusable; `budget` is the longest acceptable decision in clock ticks.
    pub fn new(fallback: &[f32], budget: u32) -> Self {
        let mut fb = [0f32; MAX_ACT_DIM];
        for (slot, &v) in fb.iter_mut().zip(fallback) {
            *slot = v;
        }
        Self {
            shield: None,
            // What parsing no bytes at all reports.
            model_error: shared_model::Error::Truncated,
            scratch: Scratch::new(),
            fallback: fb,
            fallback_len: fallback.len().min(MAX_ACT_DIM),
            budget,
            counters: Counters::default(),
        }
    }

    /// Boot-time validation: parse and validate `model_bytes` into this loop, in place (the model
    /// is never copied; a firmware's `main` does `new`, then `load`). On an error the loop stays
    /// in fail-safe mode and [`Self::model_error`] says why.
    pub fn load(&mut self, model_bytes: &'a [u8]) {
        if let Err(e) = FixedShield::parse_into(&mut self.shield, model_bytes) {
            self.model_error = e;
        }
    }

    /// [`Self::load`] for a model compiled into the image and validated by its build script
    /// ([`shared_model::Validated::check`], whose record the image carries): the frame and the
    /// CRC of the bytes in flash are checked, the shapes and scales are not checked again, and
    /// bytes other than the recorded ones leave the loop in fail-safe mode with
    /// [`shared_model::Error::NotValidated`]. Saves the validation's code (about 1.3 KB of flash).
    pub fn load_validated(&mut self, model_bytes: &'a [u8], record: shared_model::Validated) {
        if let Err(e) = FixedShield::load_validated_into(&mut self.shield, model_bytes, record) {
            self.model_error = e;
        }
    }

    /// [`Self::new`] then [`Self::load`], returning the loop by value (which moves the model once;
    /// fine on a host, a firmware uses the two steps).
    pub fn boot(model_bytes: &'a [u8], fallback: &[f32], budget: u32) -> Self {
        let mut this = Self::new(fallback, budget);
        this.load(model_bytes);
        this
    }

    /// The boot-time validation result.
    pub fn model_error(&self) -> Option<shared_model::Error> {
        match self.shield {
            Some(_) => None,
            None => Some(self.model_error),
        }
    }

    /// The shield, when the model validated.
    pub fn shield(&self) -> Option<&FixedShield<'a, W>> {
        self.shield.as_ref()
    }

    /// Counters since boot.
    pub fn counters(&self) -> Counters {
        self.counters
    }

    fn fail_safe_action(&self) -> ([f32; MAX_ACT_DIM], usize) {
        match &self.shield {
            Some(shield) => {
                let spec = shield.model().spec();
                (spec.fail_safe_action, spec.act_len())
            }
            None => (self.fallback, self.fallback_len),
        }
    }

    /// One decision, timed with `clock`.
    pub fn step(&mut self, obs: &[f32], proposed: &[f32], clock: &impl Clock) -> TickOutput {
        self.counters.ticks = self.counters.ticks.saturating_add(1);
        let Some(shield) = &self.shield else {
            self.counters.model_fault = self.counters.model_fault.saturating_add(1);
            return self.fail_safe(Status::FailSafe(FailCause::Model(self.model_error)), None, 0);
        };
        let start = clock.now();
        let d = shield.decide_in(&mut self.scratch, obs, proposed);
        let elapsed = clock.now().wrapping_sub(start);
        if elapsed > self.budget {
            self.counters.overrun = self.counters.overrun.saturating_add(1);
            return self.fail_safe(Status::Overrun, d.q_fixed, elapsed);
        }
        let status = match d.outcome {
            Outcome::Task => {
                self.counters.task = self.counters.task.saturating_add(1);
                Status::Task
            }
            Outcome::Safety => {
                self.counters.safety = self.counters.safety.saturating_add(1);
                Status::Safety
            }
            Outcome::Blended => {
                self.counters.blended = self.counters.blended.saturating_add(1);
                Status::Blended
            }
            Outcome::Retreat => {
                self.counters.retreat = self.counters.retreat.saturating_add(1);
                Status::Retreat
            }
            Outcome::FailSafe(reason) => {
                self.counters.invalid_input = self.counters.invalid_input.saturating_add(1);
                Status::FailSafe(FailCause::Input(reason))
            }
        };
        let mut action = [0f32; MAX_ACT_DIM];
        for (slot, &v) in action.iter_mut().zip(d.action.as_slice()) {
            *slot = v;
        }
        TickOutput { action, len: d.action.as_slice().len(), status, q_fixed: d.q_fixed, elapsed }
    }

    fn fail_safe(&self, status: Status, q_fixed: Option<i32>, elapsed: u32) -> TickOutput {
        let (action, len) = self.fail_safe_action();
        TickOutput { action, len, status, q_fixed, elapsed }
    }

    /// A whole tick: read the sensors, decide, actuate. A sensor fault actuates the fail-safe
    /// action.
    pub fn tick(
        &mut self,
        sensors: &mut impl Sensors,
        actuators: &mut impl Actuators,
        clock: &impl Clock,
    ) -> TickOutput {
        let out = match sensors.read() {
            Some(r) => self.step(r.obs, r.proposed, clock),
            None => {
                self.counters.ticks = self.counters.ticks.saturating_add(1);
                self.counters.sensor_fault = self.counters.sensor_fault.saturating_add(1);
                self.fail_safe(Status::FailSafe(FailCause::SensorFault), None, 0)
            }
        };
        actuators.write(out.action());
        out
    }

    /// The fixed-rate loop: wait for each period boundary, then [`Self::tick`]. `after` sees each
    /// tick's output and says whether to go on; a board's `main` passes `|_| true`.
    pub fn run<T: Clock + Pacer>(
        &mut self,
        sensors: &mut impl Sensors,
        actuators: &mut impl Actuators,
        time: &mut T,
        mut after: impl FnMut(&TickOutput) -> bool,
    ) {
        loop {
            let passed = time.wait_tick();
            self.counters.missed_periods = self.counters.missed_periods.saturating_add(passed.saturating_sub(1));
            let out = self.tick(sensors, actuators, time);
            if !after(&out) {
                return;
            }
        }
    }
}
