//! RE, the risk estimate of safety-CAPS (after Uesato et al. 2018): a network with two hidden
//! layers of 64 that predicts, from the observation alone, whether the episode violates the
//! constraint from that step on. Trained on the rollouts' states (80%, seeded split), scored on
//! the other 20%: accuracy against the constant predictor, Brier score, and calibration in ten
//! bins.

use std::path::Path;

use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::Result;
use crate::rl::adam::{Adam, AdamConfig};
use crate::rl::nets::{Mlp, NamedVars, to_named_tensors};

/// Full-batch Adam steps; enough for a 2-D input (the loss is flat long before).
const STEPS: usize = 1500;
const LEARNING_RATE: f64 = 3e-3;

/// How well RE predicts the held-out states.
#[derive(Debug, Clone, Serialize)]
pub struct RiskReport {
    /// Training states.
    pub train_states: usize,
    /// Held-out states.
    pub held_out_states: usize,
    /// Share of held-out states whose episode violates from there on.
    pub held_out_failure_rate: f64,
    /// Held-out accuracy at 0.5.
    pub accuracy: f64,
    /// Accuracy of predicting the majority class everywhere.
    pub constant_accuracy: f64,
    /// Held-out mean squared error of the probability.
    pub brier: f64,
    /// Brier score of the constant predictor (the training failure rate everywhere).
    pub constant_brier: f64,
    /// Expected calibration error over ten equal-width bins.
    pub calibration_error: f64,
    /// Per bin: `[mean predicted, observed failure rate, states]`.
    pub calibration: Vec<[f64; 3]>,
    /// The seed of the split and the initial weights.
    pub seed: u64,
}

/// A trained risk estimator.
pub struct Risk {
    net: Mlp,
    offset: [f32; 2],
    scale: [f32; 2],
    device: Device,
}

impl Risk {
    /// Train on `states` with `failed` labels; returns the estimator and its held-out report.
    pub fn train(states: &[[f64; 2]], failed: &[bool], seed: u64) -> Result<(Self, RiskReport)> {
        let device = Device::Cpu;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut order: Vec<usize> = (0..states.len()).collect();
        order.shuffle(&mut rng);
        let cut = (states.len() * 4) / 5;
        let (train, held_out) = order.split_at(cut);
        let (offset, scale) = normaliser(train.iter().map(|&i| states[i]));
        let net = Mlp::new(2, 64, 2, 1, &mut rng, &device)?;
        let mut vars = NamedVars::new();
        net.vars("risk", &mut vars);
        let mut adam = Adam::new(vars, AdamConfig::with_lr(LEARNING_RATE));
        let risk = Self { net, offset, scale, device };
        if !train.is_empty() {
            let x = risk.inputs(train.iter().map(|&i| states[i]))?;
            let y: Vec<f32> = train.iter().map(|&i| f32::from(u8::from(failed[i]))).collect();
            let y = Tensor::from_vec(y, (train.len(), 1), &risk.device)?;
            for _ in 0..STEPS {
                // Binary cross-entropy on logits, in its stable form: max(z, 0) - z y + log(1 + e^-|z|).
                let z = risk.net.forward(&x, false)?;
                let loss = (z.relu()? - (&z * &y)? + ((z.abs()?.neg()?.exp()? + 1.0)?.log()?))?.mean_all()?;
                adam.step(&loss.backward()?)?;
            }
        }
        let base_rate = train.iter().filter(|&&i| failed[i]).count() as f64 / train.len().max(1) as f64;
        let probs = risk.predict(&held_out.iter().map(|&i| states[i]).collect::<Vec<_>>())?;
        let labels: Vec<bool> = held_out.iter().map(|&i| failed[i]).collect();
        let report = score(&probs, &labels, base_rate, train.len(), seed);
        Ok((risk, report))
    }

    fn inputs(&self, states: impl Iterator<Item = [f64; 2]>) -> Result<Tensor> {
        let data: Vec<f32> = states
            .flat_map(|s| {
                [(s[0] as f32 - self.offset[0]) * self.scale[0], (s[1] as f32 - self.offset[1]) * self.scale[1]]
            })
            .collect();
        let n = data.len() / 2;
        Ok(Tensor::from_vec(data, (n, 2), &self.device)?)
    }

    /// The failure probability at each state.
    pub fn predict(&self, states: &[[f64; 2]]) -> Result<Vec<f64>> {
        if states.is_empty() {
            return Ok(Vec::new());
        }
        let z = self.net.forward(&self.inputs(states.iter().copied())?, true)?;
        let p = (z.neg()?.exp()? + 1.0)?.recip()?;
        Ok(p.flatten_all()?.to_vec1::<f32>()?.into_iter().map(f64::from).collect())
    }

    /// Save the weights (and the input normalisation, as two more tensors) as safetensors.
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut vars = NamedVars::new();
        self.net.vars("risk", &mut vars);
        let mut tensors = to_named_tensors(&vars);
        tensors.insert("input.offset".into(), Tensor::new(&self.offset, &self.device)?);
        tensors.insert("input.scale".into(), Tensor::new(&self.scale, &self.device)?);
        candle_core::safetensors::save(&tensors, path)?;
        Ok(())
    }
}

/// Per-component mean and `1 / std` (1 where a component does not vary).
fn normaliser(states: impl Iterator<Item = [f64; 2]>) -> ([f32; 2], [f32; 2]) {
    let states: Vec<[f64; 2]> = states.collect();
    let n = states.len().max(1) as f64;
    let mut offset = [0f32; 2];
    let mut scale = [1f32; 2];
    for f in 0..2 {
        let mean = states.iter().map(|s| s[f]).sum::<f64>() / n;
        let var = states.iter().map(|s| (s[f] - mean).powi(2)).sum::<f64>() / n;
        offset[f] = mean as f32;
        if var > 1e-12 {
            scale[f] = (1.0 / var.sqrt()) as f32;
        }
    }
    (offset, scale)
}

fn score(probs: &[f64], labels: &[bool], base_rate: f64, train_states: usize, seed: u64) -> RiskReport {
    let n = labels.len().max(1) as f64;
    let failures = labels.iter().filter(|&&l| l).count() as f64;
    let correct = probs.iter().zip(labels).filter(|(p, l)| (**p >= 0.5) == **l).count() as f64;
    let y = |l: bool| f64::from(u8::from(l));
    let brier = probs.iter().zip(labels).map(|(p, &l)| (p - y(l)).powi(2)).sum::<f64>() / n;
    let constant_brier = labels.iter().map(|&l| (base_rate - y(l)).powi(2)).sum::<f64>() / n;
    let mut bins = vec![[0.0f64; 3]; 10];
    for (p, &l) in probs.iter().zip(labels) {
        let b = ((p * 10.0) as usize).min(9);
        bins[b][0] += p;
        bins[b][1] += y(l);
        bins[b][2] += 1.0;
    }
    let mut calibration_error = 0.0;
    for bin in &mut bins {
        if bin[2] > 0.0 {
            bin[0] /= bin[2];
            bin[1] /= bin[2];
            calibration_error += bin[2] / n * (bin[0] - bin[1]).abs();
        }
    }
    RiskReport {
        train_states,
        held_out_states: labels.len(),
        held_out_failure_rate: failures / n,
        accuracy: correct / n,
        constant_accuracy: (failures / n).max(1.0 - failures / n),
        brier,
        constant_brier,
        calibration_error,
        calibration: bins,
        seed,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn re_beats_the_constant_predictor_on_held_out_states() {
        // Failures east of x = 2 (with 10% label noise), 30% of the states.
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let states: Vec<[f64; 2]> = (0..1500)
            .map(|_| [rand::Rng::random_range(&mut rng, -5.0..5.0), rand::Rng::random_range(&mut rng, -1.0..1.0)])
            .collect();
        let failed: Vec<bool> =
            states.iter().map(|s| (s[0] > 2.0) != (rand::Rng::random::<f64>(&mut rng) < 0.1)).collect();
        let (risk, report) = Risk::train(&states, &failed, 11).unwrap();
        assert!(report.accuracy > report.constant_accuracy + 0.1, "{report:?}");
        assert!(report.brier < report.constant_brier, "{report:?}");
        let p = risk.predict(&[[4.0, 0.0], [-4.0, 0.0]]).unwrap();
        assert!(p[0] > 0.7 && p[1] < 0.3, "{p:?}");
        // Seeded: the same data and seed give the same estimator.
        let (again, _) = Risk::train(&states, &failed, 11).unwrap();
        assert_eq!(again.predict(&[[1.0, 0.5]]).unwrap(), risk.predict(&[[1.0, 0.5]]).unwrap());
    }
}
