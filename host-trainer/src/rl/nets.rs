//! The networks of the paper (spec §2) on candle `Var`s.
//!
//! Weights are stored `[in, out]` so that a layer is one `x.matmul(w)` with no transpose;
//! `export` transposes them into `shared-model`'s `[out][in]`. Initial weights are
//! Xavier-uniform (gain 1) from the caller's seeded generator, biases zero, as the reference.

use std::collections::HashMap;
use std::f64::consts::PI;

use candle_core::{D, Device, Tensor, Var};
use rand::Rng;

use crate::Result;
use crate::rl::cpu_slices;

/// Named parameters, in a fixed order (safetensors names, optimiser slots).
pub type NamedVars = Vec<(String, Var)>;

/// A dense layer `y = x w + b`.
#[derive(Clone)]
pub struct Linear {
    w: Var,
    b: Var,
    /// Detached views sharing the parameters' storage: used where no gradient is wanted.
    w_view: Tensor,
    b_view: Tensor,
}

impl Linear {
    /// Xavier-uniform weights, zero bias.
    pub fn new(in_dim: usize, out_dim: usize, rng: &mut impl Rng, device: &Device) -> Result<Self> {
        let limit = (6.0 / (in_dim + out_dim) as f64).sqrt();
        let data: Vec<f32> = (0..in_dim * out_dim).map(|_| rng.random_range(-limit..limit) as f32).collect();
        let w = Var::from_tensor(&Tensor::from_vec(data, (in_dim, out_dim), device)?)?;
        let b = Var::from_tensor(&Tensor::zeros(out_dim, candle_core::DType::F32, device)?)?;
        Ok(Self::from_vars(w, b))
    }

    fn from_vars(w: Var, b: Var) -> Self {
        let (w_view, b_view) = (w.as_tensor().detach(), b.as_tensor().detach());
        Self { w, b, w_view, b_view }
    }

    /// With gradient tracking.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.matmul(self.w.as_tensor())?.broadcast_add(self.b.as_tensor())?)
    }

    /// Without gradient tracking (targets, acting).
    pub fn forward_detached(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.matmul(&self.w_view)?.broadcast_add(&self.b_view)?)
    }

    /// The weights `[in, out]`, detached (the fused update computes their gradient itself).
    pub(crate) fn weight(&self) -> &Tensor {
        &self.w_view
    }

    /// The bias `[out]`, detached.
    pub(crate) fn bias(&self) -> &Tensor {
        &self.b_view
    }

    /// The bias parameter (tests set it to pin a network's output).
    #[cfg(test)]
    pub(crate) fn bias_var(&self) -> &Var {
        &self.b
    }

    /// Input and output width.
    pub fn dims(&self) -> (usize, usize) {
        let d = self.w.dims();
        (d[0], d[1])
    }

    /// Weights `[in][out]` and bias as plain vectors.
    pub fn to_vecs(&self) -> Result<(Vec<Vec<f32>>, Vec<f32>)> {
        Ok((self.w.as_tensor().to_vec2()?, self.b.as_tensor().to_vec1()?))
    }

    fn vars(&self, prefix: &str, out: &mut NamedVars) {
        out.push((format!("{prefix}.w"), self.w.clone()));
        out.push((format!("{prefix}.b"), self.b.clone()));
    }

    /// Copy `other`'s parameters (hard) or blend them in (`tau`): `self = (1 - tau) self + tau other`.
    fn blend_from(&self, other: &Linear, tau: f64) -> Result<()> {
        let (keep, take) = ((1.0 - tau) as f32, tau as f32);
        for (mine, theirs) in [(&self.w, &other.w), (&self.b, &other.b)] {
            if tau >= 1.0 {
                mine.set(theirs.as_tensor())?;
            } else {
                cpu_slices::modify_with(mine.as_tensor(), theirs.as_tensor(), |p, o| {
                    p.iter_mut().zip(o).for_each(|(p, o)| *p = *p * keep + o * take);
                })?;
            }
        }
        Ok(())
    }
}

/// `in -> [Linear, ReLU] x layers -> out` (the last layer has no activation).
#[derive(Clone)]
pub struct Mlp {
    layers: Vec<Linear>,
}

impl Mlp {
    /// Widths `in, hidden x hidden_layers, out`.
    pub fn new(
        in_dim: usize,
        hidden: usize,
        hidden_layers: usize,
        out_dim: usize,
        rng: &mut impl Rng,
        device: &Device,
    ) -> Result<Self> {
        let mut widths = vec![in_dim];
        widths.extend(std::iter::repeat_n(hidden, hidden_layers));
        widths.push(out_dim);
        let layers = widths.windows(2).map(|w| Linear::new(w[0], w[1], rng, device)).collect::<Result<_>>()?;
        Ok(Self { layers })
    }

    /// Forward pass; `detached` skips gradient tracking.
    pub fn forward(&self, x: &Tensor, detached: bool) -> Result<Tensor> {
        let mut h = x.clone();
        let last = self.layers.len() - 1;
        for (k, l) in self.layers.iter().enumerate() {
            h = if detached { l.forward_detached(&h)? } else { l.forward(&h)? };
            if k < last {
                h = h.relu()?;
            }
        }
        Ok(h)
    }

    /// The layers, input first.
    pub fn layers(&self) -> &[Linear] {
        &self.layers
    }

    /// Named parameters.
    pub fn vars(&self, prefix: &str, out: &mut NamedVars) {
        for (k, l) in self.layers.iter().enumerate() {
            l.vars(&format!("{prefix}.l{k}"), out);
        }
    }

    /// Polyak-blend (or, with `tau = 1`, copy) `other` into `self`.
    pub fn blend_from(&self, other: &Mlp, tau: f64) -> Result<()> {
        for (a, b) in self.layers.iter().zip(&other.layers) {
            a.blend_from(b, tau)?;
        }
        Ok(())
    }
}

/// The squashed Gaussian actor: trunk `obs -> [H, ReLU] x L`, heads `mean` and `log_std`.
///
/// `u = mean + exp(log_std) * eps`, `a = tanh(u)`, `log_std` clamped to `[-20, 2]`; the
/// per-dimension log-probability is `log N(u) - log(1 - tanh(u)^2)`, the correction computed as
/// `2 (ln 2 - u - softplus(-2u))` for stability. Deterministic action: `tanh(mean)`.
#[derive(Clone)]
pub struct Actor {
    trunk: Mlp,
    mean: Linear,
    log_std: Linear,
}

/// Bounds of the actor's log standard deviation (the reference's).
pub const LOG_STD_RANGE: (f64, f64) = (-20.0, 2.0);

impl Actor {
    /// A new actor.
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        hidden: usize,
        hidden_layers: usize,
        rng: &mut impl Rng,
        device: &Device,
    ) -> Result<Self> {
        // The trunk is an MLP whose last layer is a hidden layer too: build `hidden_layers`
        // layers and apply ReLU after every one of them in `features`.
        let trunk = Mlp::new(obs_dim, hidden, hidden_layers - 1, hidden, rng, device)?;
        let mean = Linear::new(hidden, act_dim, rng, device)?;
        let log_std = Linear::new(hidden, act_dim, rng, device)?;
        Ok(Self { trunk, mean, log_std })
    }

    /// Trunk, mean head and log-std head (the fused update walks them itself).
    pub(crate) fn parts(&self) -> (&Mlp, &Linear, &Linear) {
        (&self.trunk, &self.mean, &self.log_std)
    }

    fn features(&self, obs: &Tensor, detached: bool) -> Result<Tensor> {
        Ok(self.trunk.forward(obs, detached)?.relu()?)
    }

    /// Mean and clamped log-std.
    pub fn heads(&self, obs: &Tensor, detached: bool) -> Result<(Tensor, Tensor)> {
        let h = self.features(obs, detached)?;
        let (mean, log_std) = if detached {
            (self.mean.forward_detached(&h)?, self.log_std.forward_detached(&h)?)
        } else {
            (self.mean.forward(&h)?, self.log_std.forward(&h)?)
        };
        Ok((mean, log_std.clamp(LOG_STD_RANGE.0, LOG_STD_RANGE.1)?))
    }

    /// Reparameterised sample with the caller's standard-normal noise `eps` (`[B, A]`).
    /// Returns the action and the per-dimension log-probabilities (`[B, A]`).
    pub fn sample(&self, obs: &Tensor, eps: &Tensor, detached: bool) -> Result<(Tensor, Tensor)> {
        let (mean, log_std) = self.heads(obs, detached)?;
        let u = (&mean + (log_std.exp()? * eps)?)?;
        let action = u.tanh()?;
        let gauss = ((eps.sqr()? * -0.5)? - &log_std)?.affine(1.0, -0.5 * (2.0 * PI).ln())?;
        let minus_2u = u.affine(-2.0, 0.0)?;
        let softplus = (minus_2u.relu()? + ((minus_2u.abs()?.neg()?.exp()? + 1.0)?.log()?))?;
        let correction = ((u.affine(-1.0, 2f64.ln())? - softplus)? * 2.0)?;
        Ok((action, (gauss - correction)?))
    }

    /// `tanh(mean)`.
    pub fn deterministic(&self, obs: &Tensor) -> Result<Tensor> {
        Ok(self.heads(obs, true)?.0.tanh()?)
    }

    /// Named parameters.
    pub fn vars(&self, prefix: &str, out: &mut NamedVars) {
        self.trunk.vars(&format!("{prefix}.trunk"), out);
        self.mean.vars(&format!("{prefix}.mean"), out);
        self.log_std.vars(&format!("{prefix}.log_std"), out);
    }
}

impl Actor {
    /// Summed log-density `[B, 1]` of given actions `a` in `(-1, 1)` under this actor: `u =
    /// atanh(a)` (with `a` clamped to `1 - 1e-6` in magnitude), `log N(u) - log(1 - a^2 + 1e-6)`
    /// per dimension. Gradients flow into `actions`, not into the actor (its weights are read
    /// detached): the equation-faithful safety objective uses it to push the safety action away
    /// from where the adversary puts its mass.
    pub fn log_prob_of(&self, obs: &Tensor, actions: &Tensor) -> Result<Tensor> {
        let (mean, log_std) = self.heads(obs, true)?;
        let a = actions.clamp(-1.0 + 1e-6, 1.0 - 1e-6)?;
        // atanh(a) = 0.5 * ln((1 + a) / (1 - a))
        let u = ((a.affine(1.0, 1.0)?.log()? - a.affine(-1.0, 1.0)?.log()?)? * 0.5)?;
        let z = ((u - mean)? / log_std.exp()?)?;
        let gauss = ((z.sqr()? * -0.5)? - &log_std)?.affine(1.0, -0.5 * (2.0 * PI).ln())?;
        let jacobian = (a.sqr()?.affine(-1.0, 1.0 + 1e-6)?).log()?;
        Ok((gauss - jacobian)?.sum_keepdim(D::Minus1)?)
    }
}

/// A fixed input normalisation `(obs - offset) * scale`, kept as numbers (for export) and as
/// tensors (for the forward pass).
#[derive(Clone)]
struct InputNorm {
    offset: [f32; 2],
    scale: [f32; 2],
    offset_t: Tensor,
    scale_t: Tensor,
}

/// The safety policy (the reference's `StochasticPolicy`, spec §2): `obs -> [H, ReLU] x L ->
/// act`, then `tanh * max_action`; a **state-independent** log-std parameter, initialised to
/// `ln(init_std)` and clamped only from below at `ln(1e-6)`; samples `mean + std * eps` with no
/// squashing and a log-probability summed over dimensions. Its deterministic action is the mean,
/// which is exactly what `shared-model` evaluates (`tanh(net(obs)) * max_action`).
#[derive(Clone)]
pub struct SafetyPolicy {
    /// The mean network, before `tanh` (exported with the input normalisation folded into its
    /// first layer, see [`Self::input_norm`]).
    pub net: Mlp,
    log_std: Var,
    max_action: Tensor,
    /// `(offset, scale)`: the network sees `(obs - offset) * scale`; also as tensors.
    input: Option<InputNorm>,
}

/// Lower clamp of the safety policy's log-std (the reference's `ln(1e-6)`).
pub const SAFETY_MIN_LOG_STD: f64 = -13.815510557964274;

impl SafetyPolicy {
    /// A new policy with `hidden_layers` hidden layers of width `hidden`.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        obs_dim: usize,
        max_action: &[f32],
        hidden: usize,
        hidden_layers: usize,
        init_std: f64,
        rng: &mut impl Rng,
        device: &Device,
    ) -> Result<Self> {
        let act_dim = max_action.len();
        let net = Mlp::new(obs_dim, hidden, hidden_layers, act_dim, rng, device)?;
        let log_std = Var::from_tensor(&Tensor::full(init_std.ln() as f32, act_dim, device)?)?;
        let max_action = Tensor::from_slice(max_action, act_dim, device)?;
        Ok(Self { net, log_std, max_action, input: None })
    }

    /// Feed the network `(obs - offset) * scale` instead of the raw observation. Raw navigation
    /// coordinates (`x` near -50) drive a freshly initialised `tanh` output into saturation, where
    /// its gradient vanishes and the policy stays the constant action it started as (measured:
    /// seed 123457's nav2 safety policy answered `(+1, +1)` everywhere, into the block).
    pub fn with_input_norm(mut self, offset: [f32; 2], scale: [f32; 2]) -> Result<Self> {
        let device = self.max_action.device().clone();
        let (offset_t, scale_t) = (Tensor::from_slice(&offset, 2, &device)?, Tensor::from_slice(&scale, 2, &device)?);
        self.input = Some(InputNorm { offset, scale, offset_t, scale_t });
        Ok(self)
    }

    /// The action scale: the deterministic action is `tanh(net(obs)) * max_action`.
    pub fn max_action(&self) -> Result<Vec<f32>> {
        Ok(self.max_action.to_vec1::<f32>()?)
    }

    /// `(offset, scale)` of [`Self::with_input_norm`], if any.
    pub fn input_norm(&self) -> Option<([f32; 2], [f32; 2])> {
        self.input.as_ref().map(|n| (n.offset, n.scale))
    }

    /// What [`Self::net`] sees of `obs`: `(obs - offset) * scale` with an input normalisation,
    /// else `obs`.
    pub fn net_input(&self, obs: &Tensor) -> Result<Tensor> {
        Ok(match &self.input {
            Some(n) => obs.broadcast_sub(&n.offset_t)?.broadcast_mul(&n.scale_t)?,
            None => obs.clone(),
        })
    }

    /// The deterministic action `tanh(net(obs)) * max_action`, `[B, A]`.
    pub fn mean(&self, obs: &Tensor, detached: bool) -> Result<Tensor> {
        Ok(self.net.forward(&self.net_input(obs)?, detached)?.tanh()?.broadcast_mul(&self.max_action)?)
    }

    /// The clamped log-std `[A]`.
    pub fn log_std(&self, detached: bool) -> Result<Tensor> {
        let t = if detached { self.log_std.as_tensor().detach() } else { self.log_std.as_tensor().clone() };
        Ok(t.maximum(SAFETY_MIN_LOG_STD)?)
    }

    /// Reparameterised sample `mean + std * eps` and its summed log-probability `[B, 1]`.
    pub fn sample(&self, obs: &Tensor, eps: &Tensor, detached: bool) -> Result<(Tensor, Tensor)> {
        let mean = self.mean(obs, detached)?;
        let log_std = self.log_std(detached)?;
        let action = (mean + eps.broadcast_mul(&log_std.exp()?)?)?;
        let logp = (eps.sqr()? * -0.5)?.broadcast_sub(&log_std)?.affine(1.0, -0.5 * (2.0 * PI).ln())?;
        Ok((action, logp.sum_keepdim(D::Minus1)?))
    }

    /// The current standard deviations.
    pub fn std(&self) -> Result<Vec<f32>> {
        Ok(self.log_std(true)?.exp()?.to_vec1()?)
    }

    /// Named parameters.
    pub fn vars(&self, prefix: &str, out: &mut NamedVars) {
        self.net.vars(&format!("{prefix}.net"), out);
        out.push((format!("{prefix}.log_std"), self.log_std.clone()));
    }
}

/// Two independent critic heads on `concat(obs, action)`.
#[derive(Clone)]
pub struct TwinCritic {
    /// The heads.
    pub heads: [Mlp; 2],
}

impl TwinCritic {
    /// A new twin critic.
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        hidden: usize,
        hidden_layers: usize,
        rng: &mut impl Rng,
        device: &Device,
    ) -> Result<Self> {
        let a = Mlp::new(obs_dim + act_dim, hidden, hidden_layers, 1, rng, device)?;
        let b = Mlp::new(obs_dim + act_dim, hidden, hidden_layers, 1, rng, device)?;
        Ok(Self { heads: [a, b] })
    }

    /// A new twin critic and its Polyak target, starting equal.
    pub fn with_target(
        obs_dim: usize,
        act_dim: usize,
        hidden: usize,
        hidden_layers: usize,
        rng: &mut impl Rng,
        device: &Device,
    ) -> Result<(Self, Self)> {
        let critic = Self::new(obs_dim, act_dim, hidden, hidden_layers, rng, device)?;
        let target = Self::new(obs_dim, act_dim, hidden, hidden_layers, rng, device)?;
        target.blend_from(&critic, 1.0)?;
        Ok((critic, target))
    }

    /// What each head reads: `concat(obs, action)`.
    pub fn input(obs: &Tensor, action: &Tensor) -> Result<Tensor> {
        Ok(Tensor::cat(&[obs, action], D::Minus1)?)
    }

    /// Both heads' values, `[B, 1]` each.
    pub fn forward(&self, obs: &Tensor, action: &Tensor, detached: bool) -> Result<(Tensor, Tensor)> {
        let x = Self::input(obs, action)?;
        Ok((self.heads[0].forward(&x, detached)?, self.heads[1].forward(&x, detached)?))
    }

    /// `min` of the heads.
    pub fn min(&self, obs: &Tensor, action: &Tensor, detached: bool) -> Result<Tensor> {
        let (a, b) = self.forward(obs, action, detached)?;
        Ok(a.minimum(&b)?)
    }

    /// Named parameters.
    pub fn vars(&self, prefix: &str, out: &mut NamedVars) {
        self.heads[0].vars(&format!("{prefix}.q1"), out);
        self.heads[1].vars(&format!("{prefix}.q2"), out);
    }

    /// Polyak-blend `other` into `self`.
    pub fn blend_from(&self, other: &TwinCritic, tau: f64) -> Result<()> {
        self.heads[0].blend_from(&other.heads[0], tau)?;
        self.heads[1].blend_from(&other.heads[1], tau)
    }
}

/// Named tensors of a parameter list (for safetensors).
pub fn to_named_tensors(vars: &[(String, Var)]) -> HashMap<String, Tensor> {
    vars.iter().map(|(n, v)| (n.clone(), v.as_tensor().clone())).collect()
}

/// Load named tensors into existing variables; every name must be present with the right shape.
pub fn load_named(vars: &[(String, Var)], tensors: &HashMap<String, Tensor>) -> Result<()> {
    for (name, var) in vars {
        let t = tensors.get(name).ok_or_else(|| crate::Error::Config(format!("checkpoint lacks `{name}`")))?;
        if t.dims() != var.dims() {
            return Err(crate::Error::Config(format!(
                "checkpoint tensor `{name}` has shape {:?}, the network expects {:?}",
                t.dims(),
                var.dims()
            )));
        }
        var.set(t)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn log_prob_matches_the_closed_form() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let actor = Actor::new(2, 2, 16, 2, &mut rng, &Device::Cpu).unwrap();
        let obs = Tensor::new(&[[0.3f32, -0.7], [1.5, 2.0]], &Device::Cpu).unwrap();
        let eps = Tensor::new(&[[0.1f32, -1.2], [2.0, 0.0]], &Device::Cpu).unwrap();
        let (a, logp) = actor.sample(&obs, &eps, true).unwrap();
        let (mean, log_std) = actor.heads(&obs, true).unwrap();
        let (a, logp) = (a.to_vec2::<f32>().unwrap(), logp.to_vec2::<f32>().unwrap());
        let (mean, log_std, eps) =
            (mean.to_vec2::<f32>().unwrap(), log_std.to_vec2::<f32>().unwrap(), eps.to_vec2::<f32>().unwrap());
        for b in 0..2 {
            for d in 0..2 {
                let (m, ls, e) = (f64::from(mean[b][d]), f64::from(log_std[b][d]), f64::from(eps[b][d]));
                let u = m + ls.exp() * e;
                let expected = -0.5 * e * e - ls - 0.5 * (2.0 * PI).ln() - (1.0 - u.tanh().powi(2)).ln();
                assert!((f64::from(logp[b][d]) - expected).abs() < 1e-4, "{b} {d}");
                assert!((f64::from(a[b][d]) - u.tanh()).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn log_prob_of_a_sample_is_the_sample_log_prob() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let actor = Actor::new(2, 2, 16, 2, &mut rng, &Device::Cpu).unwrap();
        let obs = Tensor::new(&[[0.3f32, -0.7], [1.5, 2.0], [-3.0, 0.1]], &Device::Cpu).unwrap();
        let eps = Tensor::new(&[[0.1f32, -1.2], [0.5, 0.0], [-0.3, 0.8]], &Device::Cpu).unwrap();
        let (a, logp) = actor.sample(&obs, &eps, true).unwrap();
        let summed = logp.sum_keepdim(D::Minus1).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let again = actor.log_prob_of(&obs, &a).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (x, y) in summed.iter().zip(&again) {
            assert!((x - y).abs() < 2e-3, "{x} vs {y}");
        }
    }

    #[test]
    fn safety_policy_samples_around_its_scaled_mean() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(6);
        let policy = SafetyPolicy::new(2, &[0.1, 0.1], 8, 2, 0.1, &mut rng, &Device::Cpu).unwrap();
        let obs = Tensor::new(&[[0.05f32, -0.2]], &Device::Cpu).unwrap();
        let eps = Tensor::new(&[[1.0f32, -2.0]], &Device::Cpu).unwrap();
        let mean = policy.mean(&obs, true).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(mean.iter().all(|m| m.abs() <= 0.1));
        let (a, logp) = policy.sample(&obs, &eps, true).unwrap();
        let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!((a[0] - (mean[0] + 0.1)).abs() < 1e-6 && (a[1] - (mean[1] - 0.2)).abs() < 1e-6);
        let expected = -0.5 * (1.0 + 4.0) - 2.0 * (0.1f64.ln() + 0.5 * (2.0 * PI).ln());
        let logp = f64::from(logp.flatten_all().unwrap().to_vec1::<f32>().unwrap()[0]);
        assert!((logp - expected).abs() < 1e-4, "{logp} vs {expected}");
        assert!((policy.std().unwrap()[0] - 0.1).abs() < 1e-6);
    }

    #[test]
    fn polyak_blends_and_copies() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let a = Mlp::new(2, 4, 1, 1, &mut rng, &Device::Cpu).unwrap();
        let b = Mlp::new(2, 4, 1, 1, &mut rng, &Device::Cpu).unwrap();
        let before_a = a.layers()[0].to_vecs().unwrap().0;
        let bw = b.layers()[0].to_vecs().unwrap().0;
        a.blend_from(&b, 0.25).unwrap();
        let after = a.layers()[0].to_vecs().unwrap().0;
        assert!((after[1][2] - (0.75 * before_a[1][2] + 0.25 * bw[1][2])).abs() < 1e-6);
        a.blend_from(&b, 1.0).unwrap();
        assert_eq!(a.layers()[0].to_vecs().unwrap().0, bw);
    }
}
