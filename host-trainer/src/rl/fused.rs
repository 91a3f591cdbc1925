//! The SAC networks' forward and backward passes written out, for the update's hot path
//! ([`crate::rl::sac::Sac::update`] with `gradients = "fused"`, the default).
//!
//! Why not candle's autograd here: measured at the paper's adversary shape (3 x 512, batch
//! 256), a third of an autograd update went to element-wise passes, zero-filled gradient
//! accumulators and temporary buffers around the matmuls: each ReLU's backward alone is five
//! passes (`ge`, `to_dtype`, `mul`, a zeroed accumulator and its `add`). Written out:
//!
//! * every matmul is still candle's (`Tensor::matmul`, gemm underneath; `x^T dz` and `dz w^T`
//!   are strided views, not copies);
//! * everything element-wise after a matmul is one pass over the matmul's fresh output, in
//!   place ([`crate::rl::cpu_slices`]): bias + ReLU forward, the ReLU mask backward, the squashed
//!   Gaussian's sample and its gradient in one loop each;
//! * only the gradients that are used are computed: no input gradient for a critic's
//!   regression, no weight gradients for the critics inside the actor loss;
//! * the actor's backward overlaps each layer's weight gradient with the input gradient of
//!   the next one down, side by side ([`crate::parallel`]).
//!
//! Invariant: the maths is that of the autograd graph (`gradients = "autograd"`, kept as the
//! reference and for run directories recorded with it); `sac::tests` holds one update of
//! each path to the other, parameter by parameter.
//!
//! Also used by the export's distillation (`shield::export`). Not here: the safety policy's
//! training and the baselines' extra critics still run on candle's autograd (they are not the
//! throughput bottleneck of any run).

use std::f32::consts::{LN_2, PI};

use candle_core::Tensor;

use crate::Result;
use crate::rl::cpu_slices::{modify, modify_with, read};
use crate::rl::nets::{Actor, LOG_STD_RANGE, Linear, Mlp};
use crate::rl::sac::both;

/// Activations of one forward pass through an [`Mlp`]: `acts[0]` is the input, `acts[k + 1]`
/// layer `k`'s output (after its ReLU where it has one).
pub struct Trace {
    acts: Vec<Tensor>,
}

impl Trace {
    /// The network's output.
    pub fn output(&self) -> &Tensor {
        self.acts.last().expect("a trace holds at least its input")
    }
}

/// `x w + b`, with a ReLU when `relu`: one matmul and one in-place pass.
fn linear(x: &Tensor, layer: &Linear, relu: bool) -> Result<Tensor> {
    let z = x.matmul(layer.weight())?;
    read(layer.bias(), |b| {
        modify(&z, |z| {
            // Two loops rather than a flag inside one: each compiles to straight vector code.
            if relu {
                for row in z.chunks_exact_mut(b.len()) {
                    row.iter_mut().zip(b).for_each(|(v, bias)| *v = (*v + bias).max(0.0));
                }
            } else {
                for row in z.chunks_exact_mut(b.len()) {
                    row.iter_mut().zip(b).for_each(|(v, bias)| *v += bias);
                }
            }
        })
    })??;
    Ok(z)
}

/// Forward pass keeping the activations; ReLU after every layer but the last, and after the
/// last too when `relu_last` (the actor's trunk).
pub fn forward(mlp: &Mlp, x: &Tensor, relu_last: bool) -> Result<Trace> {
    let layers = mlp.layers();
    let mut acts = Vec::with_capacity(layers.len() + 1);
    acts.push(x.clone());
    for (k, layer) in layers.iter().enumerate() {
        let relu = relu_last || k + 1 < layers.len();
        let next = linear(acts.last().expect("input pushed"), layer, relu)?;
        acts.push(next);
    }
    Ok(Trace { acts })
}

/// Column sums of a `[B, n]` matrix: a bias gradient.
fn column_sums(dz: &Tensor) -> Result<Tensor> {
    let n = dz.dim(1)?;
    let sums = read(dz, |d| {
        let mut s = vec![0f32; n];
        for row in d.chunks_exact(n) {
            s.iter_mut().zip(row).for_each(|(s, v)| *s += v);
        }
        s
    })?;
    Ok(Tensor::from_vec(sums, n, dz.device())?)
}

/// What [`backward`] computes.
#[derive(Clone, Copy)]
pub struct Wanted {
    /// Weight and bias gradients of every layer.
    pub params: bool,
    /// The gradient with respect to the network's input.
    pub input: bool,
    /// Run each layer's weight gradient beside the next input gradient, side by side (for a
    /// network that has the machine to itself).
    pub two_threads: bool,
    /// The last layer has a ReLU (the actor's trunk).
    pub relu_last: bool,
}

/// Gradients of one backward pass: `params` as `[w0, b0, w1, b1, ...]` (the order of
/// [`Mlp::vars`]) when wanted, the input gradient when wanted.
pub struct Gradients {
    /// Weight and bias gradients, input layer first.
    pub params: Vec<Tensor>,
    /// `[B, in]`.
    pub input: Option<Tensor>,
}

/// Backward pass from `d_out`, the loss gradient at the network's output (`[B, out]`). `d_out`
/// is consumed and overwritten: it must not share storage with anything the caller keeps.
pub fn backward(mlp: &Mlp, trace: &Trace, d_out: Tensor, wanted: Wanted) -> Result<Gradients> {
    let layers = mlp.layers();
    let mut params: Vec<Tensor> = Vec::with_capacity(2 * layers.len());
    let mut d_h = d_out;
    let mut input = None;
    for k in (0..layers.len()).rev() {
        let relu = wanted.relu_last || k + 1 < layers.len();
        if relu {
            // Through the ReLU: the gradient passes where the output is positive.
            modify_with(&d_h, &trace.acts[k + 1], |d, h| {
                // A select, not a branch: it vectorises.
                d.iter_mut().zip(h).for_each(|(d, h)| *d = if *h > 0.0 { *d } else { 0.0 });
            })?;
        }
        let dz = d_h;
        let x = &trace.acts[k];
        let need_input = k > 0 || wanted.input;
        let weight_grads = || -> Result<Option<(Tensor, Tensor)>> {
            if !wanted.params {
                return Ok(None);
            }
            Ok(Some((x.t()?.matmul(&dz)?, column_sums(&dz)?)))
        };
        let input_grad = || -> Result<Option<Tensor>> {
            if !need_input {
                return Ok(None);
            }
            Ok(Some(dz.matmul(&layers[k].weight().t()?)?))
        };
        let (w, dx) = if wanted.two_threads && wanted.params && need_input {
            both(weight_grads, input_grad)?
        } else {
            (weight_grads()?, input_grad()?)
        };
        if let Some((dw, db)) = w {
            params.push(db);
            params.push(dw);
        }
        match dx {
            Some(dx) if k > 0 => d_h = dx,
            Some(dx) => {
                input = Some(dx);
                break;
            }
            None => break,
        }
    }
    params.reverse();
    Ok(Gradients { params, input })
}

/// One reparameterised sample of the squashed Gaussian, with what its backward needs.
pub struct ActorSample {
    trunk: Trace,
    /// `tanh(u)`, `[B, A]`.
    pub action: Tensor,
    /// Per-dimension log-probability `log N(u) - log(1 - tanh(u)^2)`, `[B, A]`.
    pub log_prob: Tensor,
    /// `exp(log_std) * eps`, `[B, A]`.
    std_eps: Vec<f32>,
    /// Whether `log_std` was inside its clamp range (the gradient passes), `[B, A]`.
    inside: Vec<bool>,
}

/// The actor's sample (as `Actor::sample`): `u = mean + exp(log_std) * eps`, `a = tanh(u)`.
pub fn actor_sample(actor: &Actor, obs: &Tensor, eps: &Tensor) -> Result<ActorSample> {
    let (trunk, mean_head, log_std_head) = actor.parts();
    let trunk = forward(trunk, obs, true)?;
    let h = trunk.output();
    let (mean, log_std) = (linear(h, mean_head, false)?, linear(h, log_std_head, false)?);
    let n = mean.elem_count();
    let (mut std_eps, mut inside) = (vec![0f32; n], vec![false; n]);
    let mut log_prob = vec![0f32; n];
    let (lo, hi) = (LOG_STD_RANGE.0 as f32, LOG_STD_RANGE.1 as f32);
    let half_ln_2pi = 0.5 * (2.0 * PI).ln();
    // `mean` becomes the action in place.
    read(&log_std, |ls| {
        read(eps, |e| {
            modify(&mean, |m| {
                for i in 0..n {
                    let raw = ls[i];
                    inside[i] = (lo..=hi).contains(&raw);
                    let log_std = raw.clamp(lo, hi);
                    std_eps[i] = log_std.exp() * e[i];
                    let u = m[i] + std_eps[i];
                    let minus_2u = -2.0 * u;
                    let softplus = minus_2u.max(0.0) + ((-minus_2u.abs()).exp() + 1.0).ln();
                    let gauss = -0.5 * e[i] * e[i] - log_std - half_ln_2pi;
                    log_prob[i] = gauss - 2.0 * (LN_2 - u - softplus);
                    m[i] = u.tanh();
                }
            })
        })
    })???;
    let log_prob = Tensor::from_vec(log_prob, mean.shape(), mean.device())?;
    Ok(ActorSample { trunk, action: mean, log_prob, std_eps, inside })
}

/// Parameter gradients of the actor loss `coef * sum(log_prob) - sum(a * dq_da) / B`, in the
/// order of [`Actor::vars`]. `coef` is the temperature over the number of averaged log-prob
/// terms (`B` summed, `B * A` per dimension); `dq_da` is `[B, A]`.
pub fn actor_backward(actor: &Actor, sample: &ActorSample, dq_da: &Tensor, coef: f32) -> Result<Vec<Tensor>> {
    let (trunk, mean_head, log_std_head) = actor.parts();
    let batch = sample.action.dim(0)? as f32;
    let n = sample.action.elem_count();
    let (mut d_mean, mut d_log_std) = (vec![0f32; n], vec![0f32; n]);
    read(&sample.action, |a| {
        read(dq_da, |g| {
            for i in 0..n {
                // d log_prob / du = 2 tanh(u); d u / d log_std = std * eps; d log_prob / d log_std
                // also has -1 from the Gaussian's normaliser.
                let d_u = -g[i] / batch * (1.0 - a[i] * a[i]) + coef * 2.0 * a[i];
                d_mean[i] = d_u;
                d_log_std[i] = if sample.inside[i] { -coef + d_u * sample.std_eps[i] } else { 0.0 };
            }
        })
    })??;
    let shape = sample.action.shape();
    let device = sample.action.device();
    let d_mean = Tensor::from_vec(d_mean, shape, device)?;
    let d_log_std = Tensor::from_vec(d_log_std, shape, device)?;
    let h = sample.trunk.output();
    let head = |d: &Tensor| -> Result<[Tensor; 2]> { Ok([h.t()?.matmul(d)?, column_sums(d)?]) };
    let [d_mean_w, d_mean_b] = head(&d_mean)?;
    let [d_std_w, d_std_b] = head(&d_log_std)?;
    let d_h = (d_mean.matmul(&mean_head.weight().t()?)? + d_log_std.matmul(&log_std_head.weight().t()?)?)?;
    let wanted = Wanted { params: true, input: false, two_threads: true, relu_last: true };
    let mut grads = backward(trunk, &sample.trunk, d_h, wanted)?.params;
    grads.extend([d_mean_w, d_mean_b, d_std_w, d_std_b]);
    Ok(grads)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{D, Device, Var};
    use rand::SeedableRng;

    fn close(a: &Tensor, b: &Tensor, tol: f32) {
        let (a, b) =
            (a.flatten_all().unwrap().to_vec1::<f32>().unwrap(), b.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        assert_eq!(a.len(), b.len());
        let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-3);
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() <= tol * scale, "{x} vs {y} (scale {scale})");
        }
    }

    #[test]
    fn mlp_gradients_match_autograd() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let dev = Device::Cpu;
        let mlp = Mlp::new(4, 16, 2, 3, &mut rng, &dev).unwrap();
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (9, 4), &dev).unwrap()).unwrap();
        let d_out = Tensor::randn(0f32, 1.0, (9, 3), &dev).unwrap();
        let trace = forward(&mlp, x.as_tensor(), false).unwrap();
        let reference = mlp.forward(x.as_tensor(), false).unwrap();
        close(trace.output(), &reference, 1e-6);
        let grads = (reference * &d_out).unwrap().sum_all().unwrap().backward().unwrap();
        for two_threads in [false, true] {
            let wanted = Wanted { params: true, input: true, two_threads, relu_last: false };
            let ours = backward(&mlp, &trace, d_out.copy().unwrap(), wanted).unwrap();
            let mut vars = Vec::new();
            mlp.vars("m", &mut vars);
            assert_eq!(ours.params.len(), vars.len());
            for ((name, var), g) in vars.iter().zip(&ours.params) {
                eprintln!("{name}");
                close(g, grads.get(var.as_tensor()).unwrap(), 1e-5);
            }
            close(ours.input.as_ref().unwrap(), grads.get(x.as_tensor()).unwrap(), 1e-5);
        }
    }

    #[test]
    fn actor_gradients_match_autograd() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let dev = Device::Cpu;
        let actor = Actor::new(2, 2, 16, 3, &mut rng, &dev).unwrap();
        let obs = Tensor::randn(0f32, 1.0, (7, 2), &dev).unwrap();
        let eps = Tensor::randn(0f32, 1.0, (7, 2), &dev).unwrap();
        let dq_da = Tensor::randn(0f32, 1.0, (7, 2), &dev).unwrap();
        let alpha = 0.3f32;
        let ours = actor_sample(&actor, &obs, &eps).unwrap();
        let (action, logp) = actor.sample(&obs, &eps, false).unwrap();
        close(&ours.action, &action, 1e-6);
        close(&ours.log_prob, &logp, 1e-5);
        // The summed reduction: coef = alpha / B.
        let loss = ((logp.sum_keepdim(D::Minus1).unwrap().mean_all().unwrap() * f64::from(alpha)).unwrap()
            - ((&action * &dq_da).unwrap().sum_all().unwrap() / 7.0).unwrap())
        .unwrap();
        let grads = loss.backward().unwrap();
        let mine = actor_backward(&actor, &ours, &dq_da, alpha / 7.0).unwrap();
        let mut vars = Vec::new();
        actor.vars("actor", &mut vars);
        assert_eq!(mine.len(), vars.len());
        for ((name, var), g) in vars.iter().zip(&mine) {
            eprintln!("{name}");
            close(g, grads.get(var.as_tensor()).unwrap(), 1e-4);
        }
    }
}
