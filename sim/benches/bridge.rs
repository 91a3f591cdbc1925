//! Steps per second through the environment bridge, with the bridge's own cost in the same run.
//!
//! `cargo bench -p sim --bench bridge` (needs `bash scripts/python-env.sh safety-gym`).
//! `TinyNull-v0` (`sim/tests/gym/tiny_env.py`) answers 72 zeros to every step, so its row is
//! the bridge's cost per step (framing, pipe, the child's Gymnasium wrappers) with an observation
//! of CarGoal1's size; `SafetyCarGoal1-v0` is the real environment through the same bridge, and
//! `null / car goal` is the share of a step the bridge takes.
// criterion's macros generate undocumented items.
#![allow(missing_docs)]

use std::path::Path;
use std::time::Duration;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use sim::bridge::{BridgeOptions, GymEnv};
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let python = std::env::var_os("ADVEX_PYTHON").map_or_else(|| root.join("../.venv/bin/python"), Into::into);
    let options = BridgeOptions { imports: vec![root.join("tests/gym/tiny_env.py")], ..BridgeOptions::new(python) };
    let mut group = c.benchmark_group("bridge_step");
    group.throughput(Throughput::Elements(1));
    group.measurement_time(Duration::from_secs(10));
    for id in ["TinyNull-v0", "SafetyCarGoal1-v0"] {
        let mut env = GymEnv::spawn(id, &options).expect("the bridge starts (scripts/python-env.sh safety-gym)");
        env.reset(1).expect("reset");
        let mut k = 0u64;
        group.bench_function(id, |b| {
            b.iter(|| {
                k += 1;
                let t = k as f64;
                let step = env.step(black_box(&[(0.05 * t).sin(), (0.031 * t).cos()])).expect("step");
                // CarGoal1's episodes are 1000 steps.
                if step.truncated || step.terminated {
                    env.reset(k).expect("reset");
                }
                black_box(step)
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
