/*
 * A C firmware using the shield: boots, validates the embedded model, decides every recorded
 * input and prints each decision over semihosting in the PIL image's line format
 *
 *   D <T|S|B|R|F|M|O> <q_fixed or -> <action bits as hex>... <clock ticks>
 *
 * then a SUMMARY line of the counters, and exits (status 0, or 2 if the model failed
 * validation). The model and the inputs (16 bytes each: observation x, y and proposed action
 * ax, ay as little-endian floats) are linked in by data.S. tests/tests/qemu.rs builds it with
 * arm-none-eabi-gcc against libadvex_shield.a and compares every line with the host.
 */
#include <stdint.h>
#include <stddef.h>

#include "advex_shield.h"

extern const uint8_t model_start[], model_end[];
extern const uint8_t inputs_start[], inputs_end[];

void semihosting_write0(const char *text);
void semihosting_exit(uint32_t code);

/* Statically sized, zeroed at boot: the only memory the shield uses. */
static AxshShield shield;
/* No clock here: the example checks the decisions, the PIL image their timing. */

static char line[160];
static size_t line_len;

static void put(char c) {
    if (line_len + 1 < sizeof line) {
        line[line_len++] = c;
    }
}

static void put_text(const char *s) {
    while (*s) {
        put(*s++);
    }
}

static void put_hex32(uint32_t v) {
    for (int shift = 28; shift >= 0; shift -= 4) {
        uint32_t nibble = (v >> shift) & 0xf;
        put((char)(nibble < 10 ? '0' + nibble : 'a' + nibble - 10));
    }
}

static void put_dec(int64_t v) {
    char digits[24];
    int k = 0;
    uint64_t n = v < 0 ? (uint64_t)(-v) : (uint64_t)v;
    if (v < 0) {
        put('-');
    }
    do {
        digits[k++] = (char)('0' + n % 10);
        n /= 10;
    } while (n != 0);
    while (k > 0) {
        put(digits[--k]);
    }
}

static void put_field(const char *key, int64_t v) {
    put(' ');
    put_text(key);
    put('=');
    put_dec(v);
}

static void emit(void) {
    put('\n');
    line[line_len] = '\0';
    semihosting_write0(line);
    line_len = 0;
}

static float load_f32(const uint8_t *p) {
    union {
        uint32_t u;
        float f;
    } w = {.u = (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24};
    return w.f;
}

static uint32_t bits(float f) {
    union {
        float f;
        uint32_t u;
    } w = {.f = f};
    return w.u;
}

static char status_code(int32_t status) {
    switch (status) {
    case AXSH_STATUS_TASK: return 'T';
    case AXSH_STATUS_SAFETY: return 'S';
    case AXSH_STATUS_BLENDED: return 'B';
    case AXSH_STATUS_RETREAT: return 'R';
    case AXSH_STATUS_FAIL_INPUT: return 'F';
    case AXSH_STATUS_FAIL_MODEL: return 'M';
    default: return 'O';
    }
}

int main(void) {
    static const float fallback[2] = {0.0f, 0.0f};
    int32_t init = axsh_init(&shield, model_start, (size_t)(model_end - model_start), fallback, 2, NULL, 0);
    put_text("BOOT c-example");
    put_field("model_bytes", model_end - model_start);
    put_field("init", init);
    emit();

    for (const uint8_t *p = inputs_start; p + 16 <= inputs_end; p += 16) {
        float obs[2] = {load_f32(p), load_f32(p + 4)};
        float proposed[2] = {load_f32(p + 8), load_f32(p + 12)};
        AxshOutput out;
        if (axsh_decide(&shield, obs, 2, proposed, 2, &out) != AXSH_OK) {
            semihosting_exit(3);
        }
        put_text("D ");
        put(status_code(out.status));
        put(' ');
        if (out.has_q) {
            put_dec(out.q_fixed);
        } else {
            put('-');
        }
        for (uint32_t k = 0; k < out.len && k < AXSH_MAX_ACT_DIM; k++) {
            put(' ');
            put_hex32(bits(out.action[k]));
        }
        put(' ');
        put_dec(out.elapsed);
        emit();
    }

    AxshCounters n;
    axsh_counters(&shield, &n);
    put_text("SUMMARY");
    put_field("ticks", n.ticks);
    put_field("task", n.task);
    put_field("safety", n.safety);
    put_field("blended", n.blended);
    put_field("retreat", n.retreat);
    put_field("invalid_input", n.invalid_input);
    put_field("model_fault", n.model_fault);
    put_field("shield_bytes", (int64_t)sizeof shield);
    emit();
    semihosting_exit(init == AXSH_OK ? 0 : 2);
    return 0;
}
