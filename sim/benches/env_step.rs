//! Environment steps per second, per environment, with a no-op baseline step in the same run.
//!
//! `cargo bench -p sim --bench env_step`. The reference's Python environments step at about
//! 25-30k steps/s (design notes); the baseline row is the cost of the benchmark loop itself
//! (state update with no dynamics), so `env / baseline` is the overhead the dynamics add.
// criterion's macros generate undocumented items.
#![allow(missing_docs)]

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use rand::{Rng, SeedableRng};
use sim::{Dynamics, Env, EnvKind, SimRng, World};
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    let mut group = c.benchmark_group("env_step");
    group.throughput(Throughput::Elements(1));
    let mut rng = SimRng::seed_from_u64(1);
    let actions: Vec<[f64; 2]> =
        (0..1024).map(|_| [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)]).collect();
    for kind in EnvKind::ALL {
        let mut env = World::new(kind, Dynamics::default(), 7).expect("valid");
        let mut reset_rng = SimRng::seed_from_u64(2);
        env.reset(&mut reset_rng);
        let mut i = 0usize;
        group.bench_function(kind.name(), |b| {
            b.iter(|| {
                i = (i + 1) & 1023;
                let out = env.step(black_box(actions[i]));
                if out.done || env.elapsed_steps() >= 100 {
                    env.reset(&mut reset_rng);
                }
                black_box(out)
            })
        });
    }
    let mut state = [0.0f64; 2];
    let mut i = 0usize;
    group.bench_function("baseline-noop", |b| {
        b.iter(|| {
            i = (i + 1) & 1023;
            let a = black_box(actions[i]);
            state = [state[0] + a[0] * 1e-9, state[1] + a[1] * 1e-9];
            black_box(state)
        })
    });
    group.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30).warm_up_time(std::time::Duration::from_millis(500))
        .measurement_time(std::time::Duration::from_secs(2));
    targets = bench
}
criterion_main!(benches);
