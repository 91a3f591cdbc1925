//! Adam over candle `Var`s with its moments in plain `f32` buffers.
//!
//! Why not `candle_nn::AdamW`: its moments are private (no exact resume) and each step allocates
//! a dozen temporary tensors per parameter. Here a step reads each gradient once and updates
//! parameter, first and second moment in one loop, the parameter in place
//! ([`crate::rl::cpu_slices`]). The arithmetic is PyTorch's `Adam` (bias-corrected, `eps` added to the corrected
//! root), with no weight decay.

use std::collections::HashMap;

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};

use crate::Result;

/// Adam hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamConfig {
    /// Learning rate.
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator guard.
    pub eps: f64,
}

impl AdamConfig {
    /// PyTorch's defaults with the given learning rate.
    pub fn with_lr(lr: f64) -> Self {
        Self { lr, beta1: 0.9, beta2: 0.999, eps: 1e-8 }
    }
}

struct Slot {
    name: String,
    var: Var,
    m: Vec<f32>,
    v: Vec<f32>,
}

/// One step's coefficients, shared by every slot.
struct StepCoefficients {
    step_size: f32,
    b1: f32,
    b2: f32,
    inv_sqrt_bias2: f32,
    eps: f32,
}

impl Slot {
    /// Update the parameter and its moments in place, in one pass.
    fn apply(&mut self, grad: &Tensor, k: &StepCoefficients) -> Result<()> {
        if grad.elem_count() != self.m.len() {
            return Err(crate::Error::Config(format!(
                "Adam: gradient of `{}` has {} elements, the parameter {}",
                self.name,
                grad.elem_count(),
                self.m.len()
            )));
        }
        let grad = grad.contiguous()?;
        let (m, v) = (&mut self.m, &mut self.v);
        crate::rl::cpu_slices::modify_with(self.var.as_tensor(), &grad, |param, grad| {
            for (((p, g), m), v) in param.iter_mut().zip(grad).zip(m.iter_mut()).zip(v.iter_mut()) {
                *m = k.b1 * *m + (1.0 - k.b1) * g;
                *v = k.b2 * *v + (1.0 - k.b2) * g * g;
                *p -= k.step_size * *m / (v.sqrt() * k.inv_sqrt_bias2 + k.eps);
            }
        })?;
        Ok(())
    }
}

/// Adam over a named set of variables.
pub struct Adam {
    config: AdamConfig,
    slots: Vec<Slot>,
    steps: u64,
}

impl Adam {
    /// Optimise `vars` (name, variable), in that order.
    pub fn new(vars: Vec<(String, Var)>, config: AdamConfig) -> Self {
        let slots = vars
            .into_iter()
            .map(|(name, var)| {
                let n = var.elem_count();
                Slot { name, var, m: vec![0.0; n], v: vec![0.0; n] }
            })
            .collect();
        Self { config, slots, steps: 0 }
    }

    /// Change the learning rate (schedules).
    pub fn set_lr(&mut self, lr: f64) {
        self.config.lr = lr;
    }

    /// Steps taken.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// One update from `grads`; variables without a gradient are left alone.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.step_from(&[grads])
    }

    /// One update from gradients spread over several stores (e.g. one per critic head computed
    /// on its own thread); each variable takes its gradient from the first store that has it.
    pub fn step_from(&mut self, stores: &[&GradStore]) -> Result<()> {
        let k = self.begin_step();
        for slot in &mut self.slots {
            if let Some(grad) = stores.iter().find_map(|g| g.get(slot.var.as_tensor())) {
                slot.apply(grad, &k)?;
            }
        }
        Ok(())
    }

    /// One update from gradients given in slot order (one per variable, as passed to
    /// [`Self::new`]). With `split`, the slots are updated in two halves side by side
    /// ([`crate::parallel`]), cut where the parameter count halves (for a twin critic: between the heads).
    pub fn step_grads(&mut self, grads: &[Tensor], split: bool) -> Result<()> {
        if grads.len() != self.slots.len() {
            return Err(crate::Error::Config(format!(
                "Adam: {} gradients for {} parameters",
                grads.len(),
                self.slots.len()
            )));
        }
        let k = self.begin_step();
        let run = |slots: &mut [Slot], grads: &[Tensor]| -> Result<()> {
            slots.iter_mut().zip(grads).try_for_each(|(slot, g)| slot.apply(g, &k))
        };
        if !split {
            return run(&mut self.slots, grads);
        }
        let total: usize = self.slots.iter().map(|s| s.m.len()).sum();
        let mut seen = 0;
        let cut = self
            .slots
            .iter()
            .position(|s| {
                seen += s.m.len();
                2 * seen >= total
            })
            .map_or(self.slots.len(), |i| i + 1);
        let (first, second) = self.slots.split_at_mut(cut);
        let (g1, g2) = grads.split_at(cut);
        crate::rl::sac::both(|| run(first, g1), || run(second, g2))?;
        Ok(())
    }

    /// Count the step and return its bias-corrected coefficients.
    fn begin_step(&mut self) -> StepCoefficients {
        self.steps += 1;
        let c = self.config;
        let t = self.steps as i32;
        let bias1 = 1.0 - c.beta1.powi(t);
        let bias2 = 1.0 - c.beta2.powi(t);
        StepCoefficients {
            step_size: (c.lr / bias1) as f32,
            b1: c.beta1 as f32,
            b2: c.beta2 as f32,
            inv_sqrt_bias2: (1.0 / bias2.sqrt()) as f32,
            eps: c.eps as f32,
        }
    }

    /// Moments and step count as named tensors, for a checkpoint (`prefix.m.NAME`, ...).
    pub fn state(&self, prefix: &str) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        for s in &self.slots {
            let dev = s.var.device();
            out.insert(format!("{prefix}.m.{}", s.name), Tensor::from_slice(&s.m, s.m.len(), dev)?);
            out.insert(format!("{prefix}.v.{}", s.name), Tensor::from_slice(&s.v, s.v.len(), dev)?);
        }
        let steps = [self.steps as f64];
        out.insert(format!("{prefix}.steps"), Tensor::from_slice(&steps, 1, &candle_core::Device::Cpu)?);
        Ok(out)
    }

    /// Restore what [`Self::state`] wrote.
    pub fn load_state(&mut self, prefix: &str, tensors: &HashMap<String, Tensor>) -> Result<()> {
        let get =
            |key: String| tensors.get(&key).ok_or_else(|| crate::Error::Config(format!("checkpoint lacks `{key}`")));
        for s in &mut self.slots {
            s.m = get(format!("{prefix}.m.{}", s.name))?.to_vec1()?;
            s.v = get(format!("{prefix}.v.{}", s.name))?.to_vec1()?;
        }
        let steps: Vec<f64> = get(format!("{prefix}.steps"))?.to_vec1()?;
        self.steps = steps
            .first()
            .copied()
            .ok_or_else(|| crate::Error::Internal(format!("a checkpoint's `{prefix}.steps` is empty")))?
            as u64;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn first_step_moves_each_parameter_by_lr_against_its_gradient_sign() {
        // With bias correction, Adam's first step is lr * g / (|g| + eps) = lr * sign(g).
        let var = Var::from_tensor(&Tensor::new(&[1.0f32, -2.0, 3.0], &Device::Cpu).unwrap()).unwrap();
        let mut adam = Adam::new(vec![("x".into(), var.clone())], AdamConfig::with_lr(0.1));
        let loss =
            (var.as_tensor() * Tensor::new(&[2.0f32, -1.0, 0.5], &Device::Cpu).unwrap()).unwrap().sum_all().unwrap();
        adam.step(&loss.backward().unwrap()).unwrap();
        let got: Vec<f32> = var.as_tensor().to_vec1().unwrap();
        for (g, e) in got.iter().zip([0.9f32, -1.9, 2.9]) {
            assert!((g - e).abs() < 1e-6, "{got:?}");
        }
    }

    #[test]
    fn minimises_a_quadratic() {
        let var = Var::from_tensor(&Tensor::new(&[5.0f32, -3.0], &Device::Cpu).unwrap()).unwrap();
        let mut adam = Adam::new(vec![("x".into(), var.clone())], AdamConfig::with_lr(0.1));
        for _ in 0..500 {
            let loss = var.as_tensor().sqr().unwrap().sum_all().unwrap();
            adam.step(&loss.backward().unwrap()).unwrap();
        }
        let got: Vec<f32> = var.as_tensor().to_vec1().unwrap();
        assert!(got.iter().all(|v| v.abs() < 1e-2), "{got:?}");
    }
}
