//! Shield decisions per second on the host: fixed point (what the firmware runs) against the
//! float reference on the same networks, for the paper-size shield and two compact widths.
//!
//! `cargo bench -p shared-model --bench decide`. The MAC count of each shape is printed first.
// criterion's macros generate undocumented items.
#![allow(missing_docs)]

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use shared_model::golden::SplitMix64;
use shared_model::golden::{nav_like_spec, random_mlp};
use shared_model::quantize::{FloatNetworks, QuantizeOptions, quantize};
use shared_model::{EnvId, FixedShield, Model, Provenance};
use std::hint::black_box;

fn networks(width: usize, seed: u64) -> FloatNetworks {
    let mut rng = SplitMix64(seed);
    let critic_widths = [4, width, width, width, 1];
    let critic = [random_mlp(&critic_widths, &mut rng), random_mlp(&critic_widths, &mut rng)];
    let policy = random_mlp(&[2, width, width, 2], &mut rng);
    // Threshold far below every Q: the shield always fires, so each decision runs the critic and
    // the safety policy (the worst case).
    FloatNetworks { env: EnvId::Custom, spec: nav_like_spec(-1e9), critic, policy }
}

fn bench(c: &mut Criterion) {
    let mut group = c.benchmark_group("decide");
    let provenance = Provenance { seed: 0, config_digest: 0, description: Some(b"bench") };
    let inputs: Vec<([f32; 2], [f32; 2])> = {
        let mut rng = SplitMix64(3);
        (0..256)
            .map(|_| {
                (
                    [rng.uniform(-60.0, 20.0) as f32, rng.uniform(-20.0, 20.0) as f32],
                    [rng.uniform(-1.0, 1.0) as f32, 0.0],
                )
            })
            .collect()
    };
    for (label, width) in [("compact-64", 64usize), ("compact-128", 128), ("paper-512", 512)] {
        let nets = networks(width, 1);
        let bytes = quantize(&nets, &[], provenance, &QuantizeOptions::default()).expect("quantises");
        let model = Model::parse(&bytes).expect("valid");
        let macs = model.body().macs();
        println!("{label}: {macs} MACs per worst-case decision ({} model bytes)", bytes.len());
        let fixed = FixedShield::<512>::new(model).expect("fits");
        let views = nets.views();
        let float = views.shield::<512>().expect("valid");
        group.throughput(Throughput::Elements(1));
        let mut i = 0usize;
        group.bench_function(BenchmarkId::new("fixed", label), |b| {
            b.iter(|| {
                i = (i + 1) % inputs.len();
                let (o, a) = &inputs[i];
                black_box(fixed.decide(black_box(o), black_box(a)))
            })
        });
        group.bench_function(BenchmarkId::new("float", label), |b| {
            b.iter(|| {
                i = (i + 1) % inputs.len();
                let (o, a) = &inputs[i];
                black_box(float.decide(black_box(o), black_box(a)))
            })
        });
    }
    group.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20).warm_up_time(std::time::Duration::from_millis(500))
        .measurement_time(std::time::Duration::from_secs(2));
    targets = bench
}
criterion_main!(benches);
