#!/usr/bin/env bash
# Estimated Cortex-M4 cycles of the PIL image's decision code, with the qemu-pcprof TCG plugin
# (exact instruction counts per function under QEMU, and a static TRM-based cycle cost per
# instruction). The plugin is not part of this repository: PCPROF_DIR names a checkout of it
# (its pcprof.c and analyze.py).
#
#   PCPROF_DIR=path/to/qemu-pcprof firmware-shield/pcprof.sh        # the committed nav2 compact shield
#   PCPROF_DIR=... SHIELD_MODEL=m.bin SHIELD_INPUTS=m.vectors.txt firmware-shield/pcprof.sh
#
# Prints the per-function table and the cycles per instruction (CPI) of the decision code (every
# function but the PIL harness's and the boot path's). docs/firmware.md's estimated cycles per decision
# are the QEMU parity test's worst-case instruction count times this CPI.
# Needs gcc, qemu-system-arm (with plugin support, as Debian's), binutils-arm-none-eabi, python3.
set -euo pipefail
cd "$(dirname "$0")/.."
tool=${PCPROF_DIR:?set PCPROF_DIR to a checkout of the qemu-pcprof plugin (pcprof.c, analyze.py)}
[ -f "$tool/pcprof.c" ] || { echo "error: $tool/pcprof.c not found: PCPROF_DIR must name the qemu-pcprof plugin's directory" >&2; exit 1; }
out=target/pcprof
mkdir -p "$out"
gcc -O2 -shared -fPIC -Wall -o "$out/libpcprof.so" "$tool/pcprof.c"
# v0 mangling keeps const-generic monomorphs apart in the symbol names.
RUSTFLAGS="-C symbol-mangling-version=v0" CARGO_TARGET_DIR="$out/build" \
    cargo build -q --profile firmware -p firmware-shield --target thumbv7em-none-eabihf --features qemu
elf="$out/build/thumbv7em-none-eabihf/firmware/shield-pil"
timeout 600 qemu-system-arm -machine mps2-an386 -cpu cortex-m4 -nographic \
    -semihosting-config enable=on,target=native -icount shift=0,align=off,sleep=off \
    -plugin "$out/libpcprof.so,out=$out/prof.txt" -d plugin -kernel "$elf" > "$out/run.txt" 2>&1 || true
grep SUMMARY "$out/run.txt"
python3 "$tool/analyze.py" "$out/prof.txt" "$elf" > "$out/functions.txt"
head -16 "$out/functions.txt"
awk 'NR > 1 && $1 !~ /shield_pil::|Reset@|SysTick@|memcpy|validate|VecInner|Deserialize|deserialize|crc/ {
         ins += $2 * $3; cyc += $2 * $4 }
     END { printf "decision code: %d instructions, %d est. cycles, CPI %.3f\n", ins, cyc, cyc / ins }' \
    "$out/functions.txt"
