#!/usr/bin/env bash
# The pipeline's local executor against its Ray executor on a one-node cluster of this machine:
# the same pipeline, one after the other, into the same output path (the model files name it),
# then the two results compared. Usage:
#
#   bash scripts/bench-executors.sh [ENV [SEEDS [OUT]]]      # default: nav1 4 runs/bench-executors
#
# Needs the release binary (cargo build --release -p host-trainer) and Ray
# (bash scripts/python-env.sh ray). Nothing else should run meanwhile: it measures wall time.
set -euo pipefail
cd "$(dirname "$0")/.."
env="${1:-nav1}"
seeds="${2:-4}"
out="${3:-runs/bench-executors}"
bin=target/release/host-trainer
ray=.venv/bin/ray
port=6411
[ -x "$bin" ] || { echo "build it first: cargo build --release -p host-trainer" >&2; exit 1; }
[ -x "$ray" ] || { echo "install Ray first: bash scripts/python-env.sh ray" >&2; exit 1; }
export RAY_AUTH_MODE=token
rm -rf "$out" && mkdir -p "$out"
run="$out/run"

seconds() { date +%s.%N; }
echo "local executor: $env, $seeds seed(s) (log: $out/local.log)"
t0=$(seconds)
"$bin" pipeline --env "$env" --seeds "$seeds" --out "$run" > /dev/null 2> "$out/local.log"
local_s=$(echo "$(seconds) - $t0" | bc)
mv "$run" "$out/local"

"$ray" start --head --node-ip-address 127.0.0.1 --port "$port" --num-cpus "$(nproc)" \
    --include-dashboard false --disable-usage-stats > "$out/ray-start.log" 2>&1
trap '"$ray" stop --force > /dev/null 2>&1 || true' EXIT
echo "ray executor: one-node cluster, $(nproc) CPUs (log: $out/ray.log)"
t0=$(seconds)
"$bin" pipeline --env "$env" --seeds "$seeds" --out "$run" --executor ray --ray-address "127.0.0.1:$port" \
    > /dev/null 2> "$out/ray.log"
ray_s=$(echo "$(seconds) - $t0" | bc)

section() { sed -n '/^## The shield/,/^## Stage times/p' "$1"; }
if diff <(section "$out/local/report.md") <(section "$run/report.md") > /dev/null; then same=yes; else same=NO; fi
differ=0
while IFS= read -r f; do
    cmp -s "$out/local/$f" "$run/$f" || { echo "differs: $f"; differ=$((differ + 1)); }
done < <(cd "$out/local" && find . -type f \( -name '*.bin' -o -name 'results.csv' -o -name '*.jsonl' \
    -o -name '*.safetensors' -o -name 'sensitivity.csv' \) | sort)
printf 'local %.0f s, ray %.0f s, ratio ray/local %.2f; reports agree: %s; result files that differ: %d\n' \
    "$local_s" "$ray_s" "$(echo "$ray_s / $local_s" | bc -l)" "$same" "$differ"
