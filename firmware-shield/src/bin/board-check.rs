//! QEMU checks of the board pieces `shield-min` is built from (`mps2-an386`; run by
//! `tests/tests/qemu.rs`, which asserts on the lines this prints over semihosting).
//!
//! * `DWT available=..`: whether `DwtClock::start` found a counting cycle counter (QEMU models
//!   none, so the SysTick clock is what runs here).
//! * `CAL ..`: the APB timer's ticks over 10,000 NOPs (under `-icount shift=0`, 10 us).
//! * `BUSY ..`: the extended SysTick clock against the timer over ten periods of busy waiting.
//! * `PACE ..`: the loop of `shield-min` ([`ControlLoop::run`] paced by [`SysTickClock`]) for
//!   1,000 ticks, with the SysTick interrupt publishing each tick's reading into a [`Mailbox`]
//!   as a board's sensor interrupt would. The elapsed time is also read from the CMSDK APB
//!   timer 0, a counter independent of SysTick at the same 25 MHz. (While the core runs the two
//!   agree tick for tick, `BUSY`; across `wfi` QEMU 7.2 does not keep them in step: with
//!   `-icount sleep=off` its jump over idle time advances the timer by two periods per sleep,
//!   with `sleep=on` idle time follows the host's clock.)
//! * `STRADDLE ..`: the slowest recorded input decided so that a SysTick reload falls inside
//!   the decision, `d` ticks after its start, timed by the extended SysTick clock and, for
//!   contrast, by the raw counter negated (a clock that breaks the [`Clock`] contract).
#![no_std]
#![no_main]
// Register access to the APB timer is the unsafe part.
#![allow(unsafe_code)]

use core::ptr::{read_volatile, write_volatile};
use core::sync::atomic::{AtomicUsize, Ordering};

use cortex_m::peripheral::SYST;
use cortex_m_rt::{entry, exception};
use cortex_m_semihosting::hprintln;
use firmware_shield::{
    Actuators, Clock, ControlLoop, DwtClock, Mailbox, MailboxSensors, Pacer, SysTickClock, TickOutput,
};

// The build script's facts about the embedded model; this image needs three of them.
#[allow(dead_code)]
mod info {
    include!(concat!(env!("OUT_DIR"), "/model_info.rs"));
}

static MODEL: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/model.bin"));
static INPUTS: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/inputs.bin"));

const PERIOD: u32 = info::SYSTICK_HZ / 1000;
const PACED_TICKS: u32 = 1000;

static SENSORS: Mailbox<4> = Mailbox::new();
/// Which recorded input the interrupt publishes next.
static NEXT_INPUT: AtomicUsize = AtomicUsize::new(0);

/// Recorded input `k` (wrapping): observation then proposed action.
fn input(k: usize) -> [f32; 4] {
    let count = INPUTS.len() / 16;
    let base = (k % count) * 16;
    core::array::from_fn(|w| {
        let at = base + 4 * w;
        f32::from_bits(u32::from_le_bytes([INPUTS[at], INPUTS[at + 1], INPUTS[at + 2], INPUTS[at + 3]]))
    })
}

#[exception]
fn SysTick() {
    SysTickClock::on_interrupt();
    // The board's sensor interrupt: a fresh reading every tick.
    SENSORS.publish_f32(&input(NEXT_INPUT.fetch_add(1, Ordering::Relaxed)));
}

/// CMSDK APB timer 0 of the mps2-an386 (25 MHz, counting down from its reload value).
const TIMER0_CTRL: *mut u32 = 0x4000_0000 as *mut u32;
const TIMER0_VALUE: *mut u32 = 0x4000_0004 as *mut u32;
const TIMER0_RELOAD: *mut u32 = 0x4000_0008 as *mut u32;

struct ApbTimer;

impl ApbTimer {
    fn start() -> Self {
        // SAFETY: timer 0 is used by nothing else in this image.
        unsafe {
            write_volatile(TIMER0_RELOAD, u32::MAX);
            write_volatile(TIMER0_VALUE, u32::MAX);
            write_volatile(TIMER0_CTRL, 1);
        }
        Self
    }
}

impl Clock for ApbTimer {
    fn now(&self) -> u32 {
        // SAFETY: a read of the timer's value register.
        !unsafe { read_volatile(TIMER0_VALUE) }
    }
}

/// SysTick's raw down-count negated: wraps every period, against the [`Clock`] contract.
struct RawSysTick;

impl Clock for RawSysTick {
    fn now(&self) -> u32 {
        0u32.wrapping_sub(SYST::get_current())
    }
}

struct Sink;

impl Actuators for Sink {
    fn write(&mut self, _: &[f32]) {}
}

/// Decide `reading` starting `d` ticks before a SysTick reload, timed by the extended SysTick
/// clock or, with `raw`, by [`RawSysTick`]; also says whether the reload happened during the
/// decision.
fn straddle(
    ctl: &mut ControlLoop<'_, { info::WIDTH }>,
    time: &mut SysTickClock,
    d: u32,
    reading: [f32; 4],
    raw: bool,
) -> (TickOutput, bool) {
    let [x, y, ax, ay] = reading;
    time.wait_tick();
    // The counter counts down to 0, then reloads.
    while SYST::get_current() > d {}
    let before = SysTickClock::periods();
    let out = if raw { ctl.step(&[x, y], &[ax, ay], &RawSysTick) } else { ctl.step(&[x, y], &[ax, ay], &*time) };
    (out, SysTickClock::periods() != before)
}

#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    firmware_shield::qemu::exit(1)
}

#[entry]
fn main() -> ! {
    let mut p = cortex_m::Peripherals::take().expect("first take");
    let dwt = DwtClock::start(&mut p.DCB, &mut p.DWT);
    hprintln!("DWT available={}", u8::from(dwt.is_some()));

    let mut ctl = ControlLoop::<{ info::WIDTH }>::new(&[0.0, 0.0], PERIOD);
    ctl.load(MODEL);
    let timer = ApbTimer::start();
    // The timer's rate against the emulated clock: under `-icount shift=0` one instruction is
    // one nanosecond, so timing 10,000 NOPs gives the timer's ticks per 10 us.
    let start = timer.now();
    // SAFETY: NOPs only.
    unsafe { core::arch::asm!(".rept 10000", "nop", ".endr", options(nomem, nostack, preserves_flags)) };
    hprintln!("CAL instructions=10000 timer_ticks={}", timer.now().wrapping_sub(start));
    let mut time = SysTickClock::start(p.SYST, PERIOD);

    // The extended SysTick clock against the timer over ten periods of busy waiting (no sleep:
    // deterministic under -icount).
    {
        let p0 = SysTickClock::periods();
        while SysTickClock::periods() == p0 {}
        let (t0, c0) = (timer.now(), time.now());
        while SysTickClock::periods().wrapping_sub(p0) <= 10 {}
        let (t1, c1) = (timer.now(), time.now());
        hprintln!("BUSY periods=10 timer_ticks={} clock_ticks={}", t1.wrapping_sub(t0), c1.wrapping_sub(c0));
    }
    // The loop at its rate.
    let mut sensors = MailboxSensors::<2, 4>::new(&SENSORS, 0);
    let mut ticks = 0u32;
    time.wait_tick();
    let (t0, p0) = (timer.now(), SysTickClock::periods());
    ctl.run(&mut sensors, &mut Sink, &mut time, |_: &TickOutput| {
        ticks += 1;
        ticks < PACED_TICKS
    });
    // The tick after the last one starts the measured span's end.
    time.wait_tick();
    let (t1, p1) = (timer.now(), SysTickClock::periods());
    let n = ctl.counters();
    hprintln!(
        "PACE ticks={} periods={} timer_ticks={} period_ticks={} missed={} sensor_fault={} overrun={} task={} interventions={}",
        n.ticks,
        p1.wrapping_sub(p0),
        t1.wrapping_sub(t0),
        PERIOD,
        n.missed_periods,
        n.sensor_fault,
        n.overrun,
        n.task,
        n.safety + n.blended + n.retreat
    );

    // The slowest of the first inputs, decided at the start of a period.
    let (mut slowest, mut baseline) = (0, 0);
    for k in 0..200 {
        let [x, y, ax, ay] = input(k);
        time.wait_tick();
        let out = ctl.step(&[x, y], &[ax, ay], &time);
        if out.elapsed > baseline {
            (slowest, baseline) = (k, out.elapsed);
        }
    }
    for d in [1, baseline / 4, baseline / 2, 3 * baseline / 4, baseline.saturating_sub(2)] {
        let (out, crossed) = straddle(&mut ctl, &mut time, d, input(slowest), false);
        let (raw, raw_crossed) = straddle(&mut ctl, &mut time, d, input(slowest), true);
        hprintln!(
            "STRADDLE d={} baseline={} crossed={} status={} elapsed={} raw_crossed={} raw_status={} raw_elapsed={}",
            d,
            baseline,
            u8::from(crossed),
            char::from(out.status.code()),
            out.elapsed,
            u8::from(raw_crossed),
            char::from(raw.status.code()),
            raw.elapsed
        );
    }
    firmware_shield::qemu::exit(0)
}
