//! The smallest deployable image: what a board carries, and the template to copy.
//!
//! Boot-time model check (the frame and CRC of the bytes in flash against the record of the
//! build script, which validated the model in full), then the fixed-rate loop ([`ControlLoop::run`]): SysTick
//! interrupts at 1 kHz pace it and, extended across reloads, time every decision
//! ([`SysTickClock`]). Sensor readings arrive through a [`Mailbox`] that the board's sensor
//! interrupt (or DMA-complete interrupt) publishes into, so the loop never sees half a reading;
//! actions go to a block the board's actuator path reads. No semihosting, no printing, no
//! recorded inputs: `tests/tests/qemu.rs` builds it to measure the product's own flash
//! footprint, and `board-check` runs the same pieces under QEMU to prove their timing. Nothing
//! publishes readings in QEMU, so there every tick is a counted sensor fault with the fail-safe
//! action.
//!
//! On a real part, prefer the cycle counter for timing: `DwtClock::start(&mut p.DCB, &mut
//! p.DWT)` and pace with `SysTickClock` (the loop takes one value that is both clock and pacer).
#![no_std]
#![no_main]
// The DMA buffer and the actuator block are accessed with volatile loads and stores.
#![allow(unsafe_code)]

use core::ptr::{addr_of, addr_of_mut, read_volatile, write_volatile};

use cortex_m_rt::{entry, exception};
use firmware_shield::{Actuators, ControlLoop, Mailbox, MailboxSensors, SysTickClock};
use shared_model::Validated;

// The build script's facts about the embedded model; this image needs only some of them.
#[allow(dead_code)]
mod info {
    include!(concat!(env!("OUT_DIR"), "/model_info.rs"));
}

static MODEL: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/model.bin"));

/// Values of one reading: the model's observation, then the task policy's proposed action.
const READING: usize = info::OBS_DIM + info::ACT_DIM;
/// The loop's readings (Navigation's: x, y, then ax, ay), published by the sensor interrupt
/// below.
static SENSORS: Mailbox<READING> = Mailbox::new();
/// Where the board's sensor DMA lands one reading.
static mut SENSOR_DMA: [f32; READING] = [0.0; READING];
/// The device interrupt that says a reading has landed (the DMA stream's transfer-complete
/// interrupt on the board at hand).
const SENSOR_IRQ: i16 = 0;
/// Read by the board's actuator path.
static mut ACTUATOR_BLOCK: [f32; info::ACT_DIM] = [0.0; info::ACT_DIM];

/// The control rate.
const RATE_HZ: u32 = 1000;

struct Board;

impl Actuators for Board {
    fn write(&mut self, action: &[f32]) {
        let block = addr_of_mut!(ACTUATOR_BLOCK).cast::<f32>();
        for (k, &v) in action.iter().take(info::ACT_DIM).enumerate() {
            // SAFETY: `k < ACT_DIM`, inside a static only this loop writes; the board reads it.
            unsafe { write_volatile(block.add(k), v) };
        }
    }
}

#[exception]
fn SysTick() {
    SysTickClock::on_interrupt();
}

/// Device interrupts. The DMA engine cannot take part in the mailbox's sequence protocol, so
/// its transfer-complete interrupt copies the finished buffer into the mailbox.
#[exception]
unsafe fn DefaultHandler(irqn: i16) {
    if irqn == SENSOR_IRQ {
        // SAFETY: the transfer is complete, so the engine is not writing the buffer now.
        let reading = unsafe { read_volatile(addr_of!(SENSOR_DMA)) };
        SENSORS.publish_f32(&reading);
    }
}

#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    loop {
        cortex_m::asm::wfi();
    }
}

#[entry]
fn main() -> ! {
    // The first `take` in an image always succeeds; the loop below only guards the type.
    let Some(peripherals) = cortex_m::Peripherals::take() else {
        loop {
            cortex_m::asm::wfi();
        }
    };
    let period = info::SYSTICK_HZ / RATE_HZ;
    // A decision may use the whole period; one that takes longer is an overrun.
    let mut ctl = ControlLoop::<{ info::WIDTH }>::new(&[0.0; info::ACT_DIM], period);
    // The build script validated the embedded model in full; the boot checks that the bytes in
    // flash are still those (frame and CRC) and decodes them, without repeating the validation.
    ctl.load_validated(MODEL, Validated::from_parts(info::MODEL_BYTES, info::MODEL_CRC));
    // A reading may be reused for one tick (sensor and loop rates drift), not for two.
    let mut sensors = MailboxSensors::<{ info::OBS_DIM }, READING>::new(&SENSORS, 1);
    let mut time = SysTickClock::start(peripherals.SYST, period);
    ctl.run(&mut sensors, &mut Board, &mut time, |_| true);
    loop {
        cortex_m::asm::wfi();
    }
}
