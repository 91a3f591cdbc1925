//! `host-trainer bench`: SAC updates per second and training-loop env steps per second.
//!
//! Shapes: the paper's adversary (3 hidden layers of 512, batch 256), the candle probe's
//! (2 x 256) and a compact one (2 x 64). Each row times the fused update (the default) beside
//! candle's autograd in the same run, and, given a Python with PyTorch and the PyTorch side of
//! the comparison (`--torch-python`, `--torch-script`), `SCRIPT update 2 H N L` right after it:
//! the same networks, batch and update, two threads. This VM is noisy; measurements alternate and each
//! is the median of five blocks.

use std::time::Instant;

use candle_core::Device;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use sim::{Env, EnvKind, World};

use crate::Result;
use crate::config::{Gradients, Role, TrainConfig};
use crate::rl::replay::{Replay, Transition};
use crate::rl::sac::Sac;
use crate::run::streams::noise;

/// One row of the update benchmark.
#[derive(Debug, Clone, serde::Serialize)]
pub struct UpdateRow {
    /// Hidden width.
    pub hidden: usize,
    /// Hidden layers.
    pub layers: usize,
    /// Batch size.
    pub batch: usize,
    /// Timed updates.
    pub updates: usize,
    /// Updates per second.
    pub per_second: f64,
}

/// Time `updates` SAC updates (after a short warm-up) on random transitions.
pub fn bench_updates(
    hidden: usize,
    layers: usize,
    batch: usize,
    updates: usize,
    gradients: Gradients,
) -> Result<UpdateRow> {
    let mut config = TrainConfig::defaults(EnvKind::Nav2, Role::Adversary);
    config.gradients = gradients;
    config.hidden = hidden;
    config.hidden_layers = layers;
    config.batch_size = batch;
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut agent = Sac::new(&config, &mut rng)?;
    let mut replay = Replay::new(10_000);
    for _ in 0..10_000 {
        let mut n = || -> f32 { StandardNormal.sample(&mut rng) };
        replay.push(&Transition {
            state: [n(), n()],
            action: [n(), n()],
            reward: n(),
            next_state: [n(), n()],
            mask: 1.0,
        })?;
    }
    let device = Device::Cpu;
    let mut run = |n: usize, rng: &mut ChaCha8Rng| -> Result<()> {
        for _ in 0..n {
            let (b1, b2) = (replay.sample(batch, rng, &device)?, replay.sample(batch, rng, &device)?);
            let (e1, e2) = (noise(rng, batch, &device)?, noise(rng, batch, &device)?);
            agent.update(&b1, &b2, &e1, &e2)?;
        }
        Ok(())
    };
    run(5, &mut rng)?;
    // This machine is a noisy VM: time several blocks and report the median block.
    let blocks = 5;
    let per_block = updates.div_ceil(blocks).max(1);
    let mut rates: Vec<f64> = (0..blocks)
        .map(|_| {
            let start = Instant::now();
            run(per_block, &mut rng).map(|()| per_block as f64 / start.elapsed().as_secs_f64())
        })
        .collect::<Result<_>>()?;
    rates.sort_by(f64::total_cmp);
    Ok(UpdateRow { hidden, layers, batch, updates: per_block * blocks, per_second: rates[blocks / 2] })
}

/// Env steps per second of the training loop's acting path (sampled actions from a 3 x `hidden`
/// actor, plant step), and of the bare plant for comparison.
pub fn bench_env_steps(kind: EnvKind, hidden: usize, steps: usize) -> Result<(f64, f64)> {
    let mut config = TrainConfig::defaults(kind, Role::Task);
    config.hidden = hidden;
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let agent = Sac::new(&config, &mut rng)?;
    let mut env = World::new(kind, config.dynamics(), 1)?;
    let mut state = env.reset(&mut rng);
    let start = Instant::now();
    for t in 0..steps {
        let eps = [StandardNormal.sample(&mut rng), StandardNormal.sample(&mut rng)];
        let a = agent.act(state, Some(eps))?;
        let out = env.step(a);
        state = if out.done || t % 100 == 99 { env.reset(&mut rng) } else { out.next_state };
    }
    let with_policy = steps as f64 / start.elapsed().as_secs_f64();
    let start = Instant::now();
    let plant_steps = steps * 100;
    for t in 0..plant_steps {
        let out = env.step([1.0, 0.3]);
        if out.done || t % 100 == 99 {
            env.reset(&mut rng);
        }
    }
    let plant = plant_steps as f64 / start.elapsed().as_secs_f64();
    Ok((with_policy, plant))
}

/// Where the PyTorch side of the comparison comes from.
#[derive(Debug, Clone)]
pub struct TorchBench {
    /// A Python interpreter with `torch` installed.
    pub python: std::path::PathBuf,
    /// The PyTorch side of the comparison (`host-trainer bench --torch-script`).
    pub script: std::path::PathBuf,
}

/// PyTorch's updates per second for one shape, from `sac_torch.py update 2 H N L` (two threads).
pub fn torch_updates(torch: &TorchBench, hidden: usize, layers: usize, updates: usize) -> Result<f64> {
    let out = std::process::Command::new(&torch.python)
        .arg(&torch.script)
        .args(["update", "2", &hidden.to_string(), &updates.to_string(), &layers.to_string()])
        .output()
        .map_err(crate::Error::io(&torch.python))?;
    let stdout = String::from_utf8_lossy(&out.stdout);
    let rate = stdout.split_whitespace().find_map(|w| w.strip_prefix("upd_per_s=")).and_then(|v| v.parse::<f64>().ok());
    rate.ok_or_else(|| {
        crate::Error::Config(format!(
            "{} {}: no `upd_per_s=` in its output (exit {}): {}",
            torch.python.display(),
            torch.script.display(),
            out.status,
            String::from_utf8_lossy(&out.stderr).lines().last().unwrap_or("")
        ))
    })
}

/// Run the whole benchmark and print a table; `quick` shortens every measurement.
pub fn run(quick: bool, torch: Option<&TorchBench>) -> Result<String> {
    let scale = if quick { 1 } else { 4 };
    let mut out = String::new();
    out.push_str(&format!("threads: RAYON_NUM_THREADS={}\n\n", std::env::var("RAYON_NUM_THREADS").unwrap_or_default()));
    out.push_str(
        "| network (hidden x layers) | batch | updates | fused, updates/s | autograd, updates/s | fused / autograd | PyTorch 2 threads, updates/s | fused / PyTorch |\n|---|---|---|---|---|---|---|---|\n",
    );
    for (h, l, n) in [(512, 3, 10 * scale), (256, 2, 25 * scale), (64, 2, 100 * scale)] {
        let fused = bench_updates(h, l, 256, n, Gradients::Fused)?;
        let autograd = bench_updates(h, l, 256, n, Gradients::Autograd)?;
        let (torch_rate, torch_ratio) = match torch {
            // PyTorch times one block after 20 warm-up updates: at least 100 timed ones, so that
            // its figure is not a short block's.
            Some(t) => {
                let rate = torch_updates(t, h, l, fused.updates.max(100))?;
                (format!("{rate:.1}"), format!("{:.2}", fused.per_second / rate))
            }
            None => ("(no --torch-python)".to_string(), "-".to_string()),
        };
        out.push_str(&format!(
            "| {} x {} | {} | {} | {:.1} | {:.1} | {:.2} | {torch_rate} | {torch_ratio} |\n",
            fused.hidden,
            fused.layers,
            fused.batch,
            fused.updates,
            fused.per_second,
            autograd.per_second,
            fused.per_second / autograd.per_second
        ));
    }
    out.push_str("\n| env | policy (3 x 512) + plant, steps/s | plant alone, steps/s |\n|---|---|---|\n");
    for kind in EnvKind::ALL {
        let (with_policy, plant) = bench_env_steps(kind, 512, 500 * scale)?;
        out.push_str(&format!("| {kind} | {with_policy:.0} | {plant:.0} |\n"));
    }
    Ok(out)
}
