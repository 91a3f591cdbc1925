//! The smallest deployable image: what a board carries, without the PIL harness.
//!
//! Boot-time model validation, then the fixed-rate loop ([`ControlLoop::tick`]) with memory-mapped
//! sensors and actuators (here two reserved RAM blocks a host or DMA would fill) and SysTick as the
//! clock; no semihosting, no printing, no recorded inputs. It exists to measure the product's
//! own flash footprint (`tests/tests/qemu.rs` builds it and reports its `.text`); in QEMU it just
//! runs forever.
#![no_std]
#![no_main]
// Volatile access to the sensor and actuator blocks and to SysTick is the unsafe part.
#![allow(unsafe_code)]

use core::ptr::{addr_of, addr_of_mut, read_volatile, write_volatile};

use cortex_m_rt::entry;
use firmware_shield::{Actuators, Clock, ControlLoop, MAX_ACT_DIM, MAX_OBS_DIM, Reading, Sensors};

// The build script's facts about the embedded model; this image needs only two of them.
#[allow(dead_code)]
mod info {
    include!(concat!(env!("OUT_DIR"), "/model_info.rs"));
}

static MODEL: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/model.bin"));

/// Filled by the board's sensor path: observation, proposed action, and a valid flag.
static mut SENSOR_BLOCK: [f32; 5] = [0.0; 5];
/// Read by the board's actuator path.
static mut ACTUATOR_BLOCK: [f32; 2] = [0.0; 2];

const SYST_CSR: *mut u32 = 0xE000_E010 as *mut u32;
const SYST_RVR: *mut u32 = 0xE000_E014 as *mut u32;
const SYST_CVR: *const u32 = 0xE000_E018 as *const u32;

struct Board;

impl Sensors for Board {
    fn read(&mut self) -> Option<Reading> {
        // SAFETY: a word-aligned static only this loop reads; the board writes it by DMA.
        let block = unsafe { read_volatile(addr_of!(SENSOR_BLOCK)) };
        let [x, y, ax, ay, valid] = block;
        if valid == 0.0 {
            return None;
        }
        let mut obs = [0.0; MAX_OBS_DIM];
        let mut proposed = [0.0; MAX_ACT_DIM];
        obs[..2].copy_from_slice(&[x, y]);
        proposed[..2].copy_from_slice(&[ax, ay]);
        Some(Reading { obs, obs_len: 2, proposed, act_len: 2 })
    }
}

impl Actuators for Board {
    fn write(&mut self, action: &[f32]) {
        let block = addr_of_mut!(ACTUATOR_BLOCK).cast::<f32>();
        for (k, &v) in action.iter().take(2).enumerate() {
            // SAFETY: `k < 2`, inside a static only this loop writes; the board reads it.
            unsafe { write_volatile(block.add(k), v) };
        }
    }
}

impl Clock for Board {
    fn now(&self) -> u32 {
        // SAFETY: reading SysTick's current value (it counts down; negate to count up).
        0u32.wrapping_sub(unsafe { read_volatile(SYST_CVR) })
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
    // SAFETY: SysTick is a core peripheral owned by this image: free-running, processor clock.
    unsafe {
        write_volatile(SYST_RVR, 0x00FF_FFFF);
        write_volatile(SYST_CSR, 0b101);
    }
    let mut ctl = ControlLoop::<{ info::WIDTH }>::new(&[0.0, 0.0], info::SYSTICK_HZ / 1000);
    ctl.load(MODEL);
    let mut board = Board;
    loop {
        ctl.tick(&mut Board, &mut board, &Board);
        cortex_m::asm::wfi();
    }
}
