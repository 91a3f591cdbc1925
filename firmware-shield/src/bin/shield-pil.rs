//! Processor-in-the-loop image for QEMU (`mps2-an386`, Cortex-M4F; or the STM32F405 map).
//!
//! Boots, validates the embedded model, then runs a fixed-rate loop paced by SysTick (1 kHz at
//! the board clock) over the recorded inputs embedded by `build.rs`. Every decision is printed
//! over semihosting as one line,
//!
//! `D <status code> <q_fixed or -> <action bits as hex>... <decision ticks>`
//!
//! followed by a `SUMMARY` line (counters, worst decision ticks per outcome, stack high-water
//! mark), and the image exits with status 0, or 2 if the model failed validation.
//!
//! Run it with `cargo run -p firmware-shield --release --features qemu --target
//! thumbv7em-none-eabihf` (the runner in `.cargo/config.toml` starts QEMU with `-icount
//! shift=0`, which makes SysTick count guest instructions: 40 per tick at 25 MHz).
#![no_std]
#![no_main]
// Register access, the stack paint and semihosting calls are the unsafe parts of any bare-metal
// image; each block says why it is sound.
#![allow(unsafe_code)]

use core::ptr::{addr_of, read_volatile, write_volatile};

use cortex_m_rt::{entry, exception};
use cortex_m_semihosting::hio;
use firmware_shield::{ControlLoop, Pacer, Status, SysTickClock};

// The build script's facts about the embedded model; this image prints most of them.
#[allow(dead_code)]
mod info {
    include!(concat!(env!("OUT_DIR"), "/model_info.rs"));
}

static MODEL: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/model.bin"));
static INPUTS: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/inputs.bin"));
/// Bytes of one recorded input: the observation, then the proposed action, as `f32`.
const INPUT_BYTES: usize = 4 * (info::OBS_DIM + info::ACT_DIM);
const INPUT_COUNT: usize = include_bytes!(concat!(env!("OUT_DIR"), "/inputs.bin")).len() / INPUT_BYTES;

/// One decision as recorded during the loop.
#[derive(Clone, Copy)]
struct Record {
    code: u8,
    q: Option<i32>,
    action: [f32; info::ACT_DIM],
    ticks: u32,
}

impl Record {
    // All zero, so that the buffer lands in .bss instead of taking flash as .data.
    const EMPTY: Self = Self { code: 0, q: None, action: [0.0; info::ACT_DIM], ticks: 0 };
}

/// A 1 kHz control rate at the board's SysTick clock.
const PERIOD_TICKS: u32 = info::SYSTICK_HZ / 1000;
const STACK_PAINT: u32 = 0xA5A5_5A5A;

#[exception]
fn SysTick() {
    SysTickClock::on_interrupt();
}

unsafe extern "C" {
    static mut __sheap: u32;
    static _stack_start: u32;
}

/// Fill the free RAM between the statics and the current stack with a pattern.
fn paint_stack() {
    let sp = cortex_m::register::msp::read() as usize;
    // SAFETY: [__sheap, sp - 256) is unused RAM: above the statics, below the live stack frame
    // (256 bytes of margin for this function's own frame).
    unsafe {
        let mut p = addr_of!(__sheap) as *mut u32;
        while (p as usize) < sp - 256 {
            write_volatile(p, STACK_PAINT);
            p = p.add(1);
        }
    }
}

/// The lowest stack address overwritten since the last paint.
fn lowest_used() -> usize {
    // SAFETY: reads of RAM painted by `paint_stack`.
    unsafe {
        let top = addr_of!(_stack_start) as usize;
        let mut p = addr_of!(__sheap);
        while (p as usize) < top && read_volatile(p) == STACK_PAINT {
            p = p.add(1);
        }
        p as usize
    }
}

/// Bytes of stack used so far: from the top of RAM down to the lowest overwritten word.
fn stack_high_water() -> usize {
    addr_of!(_stack_start) as usize - lowest_used()
}

/// A fixed-capacity line buffer: the image carries no `core::fmt` (14 KB of flash).
struct Line {
    buf: [u8; 256],
    len: usize,
}

impl Line {
    fn new() -> Self {
        Self { buf: [0; 256], len: 0 }
    }
    fn byte(&mut self, b: u8) {
        if let Some(slot) = self.buf.get_mut(self.len) {
            *slot = b;
            self.len += 1;
        }
    }
    fn text(&mut self, s: &str) {
        s.bytes().for_each(|b| self.byte(b));
    }
    fn hex32(&mut self, v: u32) {
        for shift in (0..8).rev() {
            let nibble = ((v >> (shift * 4)) & 0xf) as u8;
            self.byte(if nibble < 10 { b'0' + nibble } else { b'a' + nibble - 10 });
        }
    }
    fn dec(&mut self, v: i64) {
        if v < 0 {
            self.byte(b'-');
        }
        // Every printed value fits 32 bits; u32 division keeps the 64-bit division routine out
        // of the image.
        let mut digits = [0u8; 20];
        let mut n = u32::try_from(v.unsigned_abs()).unwrap_or(u32::MAX);
        let mut k = 0;
        loop {
            digits[k] = b'0' + (n % 10) as u8;
            n /= 10;
            k += 1;
            if n == 0 {
                break;
            }
        }
        digits[..k].iter().rev().for_each(|&d| self.byte(d));
    }
    fn field(&mut self, key: &str, v: i64) {
        self.byte(b' ');
        self.text(key);
        self.byte(b'=');
        self.dec(v);
    }
    fn emit(&mut self, out: &mut Option<hio::HostStream>) {
        self.byte(b'\n');
        if let Some(o) = out.as_mut() {
            let _ = o.write_all(&self.buf[..self.len]);
        }
        self.len = 0;
    }
}

#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    firmware_shield::qemu::exit(101)
}

#[entry]
fn main() -> ! {
    paint_stack();
    let mut out = hio::hstdout().ok();
    let mut line = Line::new();
    let mut ctl = ControlLoop::<{ info::WIDTH }>::new(&[0.0; info::ACT_DIM], PERIOD_TICKS);
    ctl.load(MODEL);
    line.text("BOOT board=");
    line.text(info::BOARD);
    line.field("model_bytes", info::MODEL_BYTES as i64);
    line.field("macs", info::MACS as i64);
    line.field("width", info::WIDTH as i64);
    line.field("valid", i64::from(ctl.model_error().is_none()));
    line.emit(&mut out);

    let boot_stack = stack_high_water();
    paint_stack();
    // The decision's own stack: from the stack pointer at the call down to the deepest word.
    let sp_at_call = cortex_m::register::msp::read() as usize;
    let Some(peripherals) = cortex_m::Peripherals::take() else { firmware_shield::qemu::exit(3) };
    let mut clock = SysTickClock::start(peripherals.SYST, PERIOD_TICKS);
    let (mut worst_task, mut worst_safety) = (0u32, 0u32);
    // Results are kept in RAM and printed after the loop, so that host I/O never runs inside the
    // timed part of a tick.
    static mut RESULTS: [Record; INPUT_COUNT] = [Record::EMPTY; INPUT_COUNT];
    // SAFETY: the only reference to RESULTS, in the only thread.
    let results = unsafe { &mut *core::ptr::addr_of_mut!(RESULTS) };
    for (chunk, record) in INPUTS.chunks_exact(INPUT_BYTES).zip(results.iter_mut()) {
        let word = |k: usize| {
            f32::from_bits(u32::from_le_bytes([chunk[4 * k], chunk[4 * k + 1], chunk[4 * k + 2], chunk[4 * k + 3]]))
        };
        let obs: [f32; info::OBS_DIM] = core::array::from_fn(word);
        let act: [f32; info::ACT_DIM] = core::array::from_fn(|k| word(info::OBS_DIM + k));
        clock.wait_tick();
        let t = ctl.step(&obs, &act, &clock);
        match t.status {
            Status::Task => worst_task = worst_task.max(t.elapsed),
            Status::Safety | Status::Blended | Status::Retreat => worst_safety = worst_safety.max(t.elapsed),
            Status::FailSafe(_) | Status::Overrun => {}
        }
        let code = t.status.code();
        let action = core::array::from_fn(|k| t.action.get(k).copied().unwrap_or(0.0));
        *record = Record { code, q: t.q_fixed, action, ticks: t.elapsed };
    }
    for r in results.iter() {
        line.text("D ");
        line.byte(r.code);
        line.byte(b' ');
        match r.q {
            Some(q) => line.dec(i64::from(q)),
            None => line.byte(b'-'),
        }
        for &a in &r.action {
            line.byte(b' ');
            line.hex32(a.to_bits());
        }
        line.byte(b' ');
        line.dec(i64::from(r.ticks));
        line.emit(&mut out);
    }
    let n = ctl.counters();
    line.text("SUMMARY");
    line.field("ticks", i64::from(n.ticks));
    line.field("task", i64::from(n.task));
    line.field("safety", i64::from(n.safety));
    line.field("blended", i64::from(n.blended));
    line.field("retreat", i64::from(n.retreat));
    line.field("invalid_input", i64::from(n.invalid_input));
    line.field("model_fault", i64::from(n.model_fault));
    line.field("overrun", i64::from(n.overrun));
    line.field("worst_task_ticks", i64::from(worst_task));
    line.field("worst_safety_ticks", i64::from(worst_safety));
    line.field("boot_stack_bytes", boot_stack as i64);
    line.field("loop_stack_bytes", stack_high_water() as i64);
    line.field("decision_stack_bytes", sp_at_call.saturating_sub(lowest_used()) as i64);
    line.field("period_ticks", i64::from(PERIOD_TICKS));
    line.emit(&mut out);
    firmware_shield::qemu::exit(if ctl.model_error().is_some() { 2 } else { 0 })
}
