//! What the QEMU images share (feature `qemu`): ending the emulation with a status code.

/// Exit QEMU with `code` as its process status (semihosting `SYS_EXIT_EXTENDED`; the plain
/// `SYS_EXIT` only knows success and failure).
#[allow(unsafe_code)]
pub fn exit(code: u32) -> ! {
    let block = [0x20026u32, code];
    // SAFETY: the semihosting call reads the two-word parameter block and does not return.
    unsafe {
        cortex_m_semihosting::syscall(0x20, &block);
    }
    loop {
        cortex_m::asm::wfi();
    }
}
