//! Closed-loop processor-in-the-loop image for QEMU's `mps2-an386`: the shield as the host
//! simulator's shield, over the board's UART.
//!
//! The host (`host-trainer pil`) runs whole episodes; every step it sends the observation and the
//! proposed action in one frame of [`firmware_shield::link`] over UART0 (QEMU `-serial stdio`),
//! and this image answers with the decision: action, status, fixed-point Q and the decision's
//! SysTick ticks. A corrupt frame reaches the control loop as a sensor fault: the loop actuates
//! its fail-safe action, counts it, and the answer carries [`LINK_FAULT`]. `Bye` ends the
//! session with a summary and exits QEMU with status 0.
//!
//! Build it for a model with `SHIELD_MODEL=path/model.bin cargo build --profile firmware -p
//! firmware-shield --features qemu --target thumbv7em-none-eabihf` (the image is
//! `target/thumbv7em-none-eabihf/firmware/shield-link`); the host refuses an image whose model
//! checksum is not its own.
#![no_std]
#![no_main]
// Register access to the UART is the unsafe part.
#![allow(unsafe_code)]

use core::ptr::{read_volatile, write_volatile};

use cortex_m_rt::{entry, exception};
use firmware_shield::link::{self, FrameReader, LINK_FAULT, LinkDecision, MAX_FRAME, ToFirmware, ToHost};
use firmware_shield::{Actuators, ControlLoop, Reading, Sensors, SysTickClock};

// The build script's facts about the embedded model; this image needs two of them.
#[allow(dead_code)]
mod info {
    include!(concat!(env!("OUT_DIR"), "/model_info.rs"));
}

static MODEL: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/model.bin"));

/// A 1 kHz control rate: the decision budget is one period.
const PERIOD_TICKS: u32 = info::SYSTICK_HZ / 1000;

/// CMSDK APB UART0 of the mps2-an386.
const UART_DATA: *mut u32 = 0x4000_4000 as *mut u32;
const UART_STATE: *const u32 = 0x4000_4004 as *const u32;
const UART_CTRL: *mut u32 = 0x4000_4008 as *mut u32;
const UART_BAUDDIV: *mut u32 = 0x4000_4010 as *mut u32;
const STATE_TX_FULL: u32 = 1;
const STATE_RX_FULL: u32 = 2;

struct Uart;

impl Uart {
    fn start() -> Self {
        // SAFETY: UART0 is used by nothing else in this image.
        unsafe {
            write_volatile(UART_BAUDDIV, 16);
            write_volatile(UART_CTRL, 0b11); // transmitter and receiver on
        }
        Self
    }

    fn read(&mut self) -> u8 {
        // SAFETY: reads of the UART's state and data registers.
        unsafe {
            while read_volatile(UART_STATE) & STATE_RX_FULL == 0 {}
            (read_volatile(UART_DATA) & 0xff) as u8
        }
    }

    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            // SAFETY: reads of the state register, writes of the data register.
            unsafe {
                while read_volatile(UART_STATE) & STATE_TX_FULL != 0 {}
                write_volatile(UART_DATA, u32::from(b));
            }
        }
    }

    fn send(&mut self, message: &ToHost) {
        let mut frame = [0u8; MAX_FRAME];
        if let Ok(n) = link::encode(message, &mut frame) {
            self.write(&frame[..n]);
        }
    }
}

/// This step's reading, as the link delivered it (`None`: the frame was corrupt).
struct LinkSensors<'m>(Option<Reading<'m>>);

impl Sensors for LinkSensors<'_> {
    fn read(&mut self) -> Option<Reading<'_>> {
        self.0.take()
    }
}

/// The action goes back to the host in the answer, not to a plant.
struct ToAnswer;

impl Actuators for ToAnswer {
    fn write(&mut self, _: &[f32]) {}
}

#[exception]
fn SysTick() {
    SysTickClock::on_interrupt();
}

#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    firmware_shield::qemu::exit(101)
}

#[entry]
fn main() -> ! {
    let Some(peripherals) = cortex_m::Peripherals::take() else { firmware_shield::qemu::exit(3) };
    let mut ctl = ControlLoop::<{ info::WIDTH }>::new(&[0.0, 0.0], PERIOD_TICKS);
    ctl.load(MODEL);
    let model_crc = shared_model::contract::file_checksum(MODEL);
    let clock = SysTickClock::start(peripherals.SYST, PERIOD_TICKS);
    let mut uart = Uart::start();
    let mut reader = FrameReader::new();
    let (mut expected, mut decisions, mut link_faults, mut worst) = (0u32, 0u32, 0u32, 0u32);
    loop {
        let byte = uart.read();
        let Some(message) = reader.push::<ToFirmware>(byte) else { continue };
        let (seq, reading) = match &message {
            Ok(ToFirmware::Hello) => {
                expected = 0;
                uart.send(&ToHost::Ready { model_crc, model_valid: ctl.model_error().is_none() });
                continue;
            }
            Ok(ToFirmware::Bye) => {
                uart.send(&ToHost::Summary { decisions, link_faults, worst_ticks: worst });
                firmware_shield::qemu::exit(0)
            }
            Ok(ToFirmware::Decide { seq, obs, proposed }) => {
                if *seq != expected {
                    // Requests were lost (or repeated): counted; this one is still decided.
                    link_faults = link_faults.saturating_add(1);
                }
                expected = seq.wrapping_add(1);
                (*seq, Some(Reading { obs, proposed }))
            }
            Err(_) => {
                link_faults = link_faults.saturating_add(1);
                (expected, None)
            }
        };
        let corrupt = reading.is_none();
        let out = ctl.tick(&mut LinkSensors(reading), &mut ToAnswer, &clock);
        decisions = decisions.saturating_add(1);
        worst = worst.max(out.elapsed);
        let mut action = heapless::Vec::new();
        let _ = action.extend_from_slice(out.action());
        uart.send(&ToHost::Decision(LinkDecision {
            seq,
            status: if corrupt { LINK_FAULT } else { out.status.code() },
            q_fixed: out.q_fixed,
            action,
            ticks: out.elapsed,
        }));
    }
}
