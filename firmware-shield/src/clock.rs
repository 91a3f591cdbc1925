//! The loop's time base: the [`Clock`] contract, and the clocks a Cortex-M board has.
//!
//! [`ControlLoop::step`](crate::ControlLoop::step) times every decision as
//! `clock.now().wrapping_sub(start)` and compares that with the tick budget. That difference is
//! the true elapsed time only if the counter behaves as the contract below says; a counter that
//! wraps anywhere else (a 24-bit SysTick value read raw, a negated down-counter) turns a decision
//! that straddles the wrap into a huge "elapsed" time and a spurious overrun.
//!
//! With the `cortex-m` feature on an ARM target this module also provides the two clocks most
//! boards need:
//!
//! * `DwtClock`: the DWT cycle counter (`CYCCNT`) of real Cortex-M3/M4/M7 parts, 32 bits at
//!   the core clock, so it meets the contract by itself. QEMU does not model it;
//!   `DwtClock::start` then returns `None`.
//! * `SysTickClock`: SysTick as a 1 kHz (or any rate) tick interrupt that both paces the loop
//!   ([`Pacer`]) and, extended by the interrupt's period count, serves as the clock. It works
//!   everywhere, QEMU included.

/// A free-running tick counter, the time base of the overrun check.
///
/// # Contract
///
/// * `now` counts up by one per clock tick, at a fixed rate (the unit of the loop's budget).
/// * It wraps from `u32::MAX` to `0`, over the full 32-bit range and nowhere else, so that
///   `later.wrapping_sub(earlier)` is the elapsed ticks for any interval shorter than 2^32 ticks
///   (25 s at 168 MHz).
/// * It may be read from the control loop at any time, also while the interrupt that extends it
///   is pending.
pub trait Clock {
    /// Ticks since an arbitrary origin.
    fn now(&self) -> u32;
}

/// What paces a fixed-rate loop: returns at the next period boundary.
pub trait Pacer {
    /// Sleep until a period boundary that this call has not returned for yet; returns how many
    /// boundaries passed since the previous return (1 when the loop kept its rate, more when a
    /// tick took longer than a period and boundaries were missed).
    fn wait_tick(&mut self) -> u32;
}

#[cfg(all(feature = "cortex-m", target_arch = "arm"))]
pub use cortex::{DwtClock, SysTickClock};

#[cfg(all(feature = "cortex-m", target_arch = "arm"))]
mod cortex {
    use core::sync::atomic::{AtomicU32, Ordering};

    use cortex_m::peripheral::syst::SystClkSource;
    use cortex_m::peripheral::{DCB, DWT, SCB, SYST};

    use super::{Clock, Pacer};

    /// The DWT cycle counter: 32 bits at the core clock.
    pub struct DwtClock {
        _owned: (),
    }

    impl DwtClock {
        /// Enable the cycle counter; `None` when the part has none or it does not count (QEMU).
        pub fn start(dcb: &mut DCB, dwt: &mut DWT) -> Option<Self> {
            if !DWT::has_cycle_counter() {
                return None;
            }
            dcb.enable_trace();
            dwt.enable_cycle_counter();
            let before = DWT::cycle_count();
            cortex_m::asm::delay(16);
            (DWT::cycle_count() != before).then_some(Self { _owned: () })
        }
    }

    impl Clock for DwtClock {
        fn now(&self) -> u32 {
            DWT::cycle_count()
        }
    }

    /// Periods completed since [`SysTickClock::start`], counted by the SysTick interrupt. One
    /// SysTick per core, so one counter per image.
    static PERIODS: AtomicU32 = AtomicU32::new(0);

    /// SysTick as the loop's tick interrupt and clock.
    ///
    /// The counter's 24-bit down-count alone wraps every period; the clock combines it with the
    /// interrupt's period count into the 32-bit up-count the [`Clock`] contract asks for:
    /// `periods * period + (period - 1 - current)`, modulo 2^32. The image must route the
    /// exception here:
    ///
    /// ```ignore
    /// #[cortex_m_rt::exception]
    /// fn SysTick() {
    ///     firmware_shield::SysTickClock::on_interrupt();
    /// }
    /// ```
    pub struct SysTickClock {
        period: u32,
        /// The period count at the previous [`Pacer::wait_tick`] return.
        paced: u32,
        _syst: SYST,
    }

    impl SysTickClock {
        /// Take SysTick (by value: nothing else may reprogram it) and start it with an interrupt
        /// every `period` core-clock ticks (`core_hz / rate_hz`; at most 2^24).
        pub fn start(mut syst: SYST, period: u32) -> Self {
            let period = period.clamp(2, 1 << 24);
            syst.disable_counter();
            syst.set_clock_source(SystClkSource::Core);
            syst.set_reload(period.wrapping_sub(1));
            syst.clear_current();
            PERIODS.store(0, Ordering::Release);
            syst.enable_interrupt();
            syst.enable_counter();
            Self { period, paced: 0, _syst: syst }
        }

        /// The SysTick exception handler's whole job.
        pub fn on_interrupt() {
            // Single core: the handler cannot preempt itself, so load + store is a safe
            // increment (and thumbv6 parts have no atomic read-modify-write).
            PERIODS.store(PERIODS.load(Ordering::Relaxed).wrapping_add(1), Ordering::Release);
        }

        /// Core-clock ticks per period.
        pub fn period(&self) -> u32 {
            self.period
        }

        /// Periods completed so far.
        pub fn periods() -> u32 {
            PERIODS.load(Ordering::Acquire)
        }
    }

    impl Clock for SysTickClock {
        fn now(&self) -> u32 {
            let top = self.period.wrapping_sub(1);
            cortex_m::interrupt::free(|_| {
                let periods = PERIODS.load(Ordering::Acquire);
                let current = SYST::get_current();
                let pending = SCB::is_pendst_pending();
                // With interrupts masked, a reload that has happened but not been counted shows
                // as a pending SysTick; `current` read before the reload is then still small,
                // after it near the top. And the interrupt fires as the counter reaches 0, one
                // tick before the reload: a 0 with nothing pending is the last tick of a period
                // that `periods` already counts.
                let periods = if pending && current > top / 2 {
                    periods.wrapping_add(1)
                } else if current == 0 && !pending {
                    periods.wrapping_sub(1)
                } else {
                    periods
                };
                periods.wrapping_mul(self.period).wrapping_add(top.wrapping_sub(current))
            })
        }
    }

    impl Pacer for SysTickClock {
        fn wait_tick(&mut self) -> u32 {
            loop {
                // Check and sleep with interrupts masked: a SysTick that fires between the check
                // and `wfi` stays pending, and a pending interrupt wakes `wfi` even when masked,
                // so no boundary is slept through. The handler runs when `free` unmasks.
                let passed = cortex_m::interrupt::free(|_| {
                    let periods = PERIODS.load(Ordering::Acquire);
                    let passed = periods.wrapping_sub(self.paced);
                    if passed == 0 {
                        cortex_m::asm::wfi();
                    } else {
                        self.paced = periods;
                    }
                    passed
                });
                if passed != 0 {
                    return passed;
                }
            }
        }
    }
}
