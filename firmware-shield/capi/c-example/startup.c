/*
 * The smallest Cortex-M4F start-up for the C example on QEMU's mps2-an386: the vector table,
 * the reset handler (copy .data, zero .bss, enable the FPU, call main) and the two semihosting
 * calls the example uses.
 */
#include <stdint.h>

extern uint32_t _sidata, _sdata, _edata, _sbss, _ebss, _stack_top;
int main(void);
void semihosting_exit(uint32_t code);

static uint32_t semihosting(uint32_t op, const void *arg) {
    register uint32_t r0 __asm__("r0") = op;
    register const void *r1 __asm__("r1") = arg;
    __asm__ volatile("bkpt 0xab" : "+r"(r0) : "r"(r1) : "memory");
    return r0;
}

/* The host's standard output: SYS_OPEN of ":tt" for writing (SYS_WRITE0 would go to QEMU's
 * console, which is not its stdout when that is a pipe). */
static uint32_t host_stdout(void) {
    static uint32_t handle;
    static int opened;
    if (!opened) {
        const uint32_t block[3] = {(uint32_t)":tt", 4, 3};
        handle = semihosting(0x01, block);
        opened = 1;
    }
    return handle;
}

void semihosting_write0(const char *text) {
    uint32_t len = 0;
    while (text[len]) {
        len++;
    }
    const uint32_t block[3] = {host_stdout(), (uint32_t)text, len};
    semihosting(0x05, block); /* SYS_WRITE */
}

void semihosting_exit(uint32_t code) {
    /* SYS_EXIT_EXTENDED: ADP_Stopped_ApplicationExit with the exit code. */
    const uint32_t block[2] = {0x20026, code};
    semihosting(0x20, block);
    for (;;) {
    }
}

void Reset_Handler(void) {
    for (uint32_t *src = &_sidata, *dst = &_sdata; dst < &_edata;) {
        *dst++ = *src++;
    }
    for (uint32_t *dst = &_sbss; dst < &_ebss;) {
        *dst++ = 0;
    }
    /* CP10 and CP11 full access: the library uses the FPU (hard-float ABI). */
    *(volatile uint32_t *)0xE000ED88 |= 0xFu << 20;
    __asm__ volatile("dsb\n isb");
    semihosting_exit((uint32_t)main());
}

static void Fault_Handler(void) {
    semihosting_exit(101);
}

__attribute__((section(".isr_vector"), used)) static const void *const vectors[16] = {
    &_stack_top, Reset_Handler, Fault_Handler, Fault_Handler, Fault_Handler, Fault_Handler, Fault_Handler,
};
