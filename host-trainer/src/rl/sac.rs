//! Soft actor-critic: one update as the reference runs it (spec §3), with its noise supplied.
//!
//! 1. Critic on minibatch 1: `a' ~ pi(s')`, `y = r + gamma * mask * (min_j Qbar_j(s', a') -
//!    alpha * log pi(a'|s'))`, loss `sum_j mean (Q_j(s, a) - y)^2`; with `critic_entropy = false`
//!    the `alpha` term is left out of `y` (the adversary's default: a calibrated shield critic).
//! 2. Actor on an independent minibatch 2: `mean(alpha * log pi(a~|s) - min_j Q_j(s, a~))`.
//! 3. Temperature: `-mean(log_alpha * (log pi + target_entropy))`, target `-|A|`.
//! 4. Polyak update of the target critic (`tau`), after every update.
//!
//! All noise (`eps` of the reparameterised samples) comes from the caller, who draws it from a
//! seeded generator: candle's own RNG cannot be seeded.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{D, Device, Tensor, Var};
use rand::Rng;

use crate::config::{Gradients, LogProb, TrainConfig};
use crate::rl::adam::{Adam, AdamConfig};
use crate::rl::cpu_slices::read;
use crate::rl::fused;
use crate::rl::nets::{Actor, NamedVars, TwinCritic, load_named, to_named_tensors};
use crate::rl::replay::Batch;
use crate::{Error, Result};

/// Observation dimension of every paper environment.
pub const OBS_DIM: usize = 2;
/// Action dimension.
pub const ACT_DIM: usize = 2;

/// Losses and temperature of one update.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct UpdateStats {
    /// Critic loss (both heads).
    pub critic_loss: f32,
    /// Actor loss.
    pub actor_loss: f32,
    /// Temperature after the update.
    pub alpha: f32,
    /// Mean log-probability of the actor's samples (minus the entropy estimate).
    pub log_prob: f32,
}

/// Run two independent computations side by side (the critic heads, the actor's samples) on the
/// trainer's pool ([`crate::parallel`]).
pub(crate) fn both<A: Send, B: Send>(
    a: impl FnOnce() -> Result<A> + Send,
    b: impl FnOnce() -> Result<B> + Send,
) -> Result<(A, B)> {
    let (ra, rb) = crate::parallel::join(a, b);
    Ok((ra?, rb?))
}

/// A critic-target penalty: `[B, 1]` for a critic minibatch.
pub type TargetPenalty<'a> = &'a dyn Fn(&Batch) -> Result<Tensor>;
/// An actor-loss term's action gradient: `[B, A]` for states and actions.
pub type ActionPenaltyGrad<'a> = &'a dyn Fn(&Tensor, &Tensor) -> Result<Tensor>;

/// What a constrained baseline adds to one SAC update (spec §9): the smallest additions to the
/// shared core, both optional.
#[derive(Default)]
pub struct Hooks<'a> {
    /// Subtracted from the critic's target, `[B, 1]` for the critic minibatch (RCPO:
    /// `lambda * max_j Q_risk,j(s, a)`).
    pub target_penalty: Option<TargetPenalty<'a>>,
    /// The gradient, with respect to the action, of a term added to the actor loss, `[B, A]`,
    /// given the actor minibatch's states and the actor's (detached) sampled actions (the
    /// Lagrangian `nu * max_j Q_risk,j(s, a)` of LR, SQRL and RSPO).
    pub actor_penalty_grad: Option<ActionPenaltyGrad<'a>>,
}

/// A SAC agent.
pub struct Sac {
    /// The policy.
    pub actor: Actor,
    /// The twin critic.
    pub critic: TwinCritic,
    /// Its Polyak-averaged copy.
    pub target: TwinCritic,
    log_alpha: Var,
    opt_actor: Adam,
    opt_critic: Adam,
    opt_alpha: Adam,
    gamma: f64,
    tau: f64,
    log_prob: LogProb,
    automatic_entropy: bool,
    critic_entropy: bool,
    gradients: Gradients,
    target_entropy: f64,
    /// Observations the networks take.
    obs_dim: usize,
    device: Device,
}

impl Sac {
    /// A fresh agent with weights drawn from `rng`.
    pub fn new(config: &TrainConfig, rng: &mut impl Rng) -> Result<Self> {
        let device = Device::Cpu;
        let (h, l) = (config.hidden, config.hidden_layers);
        let obs_dim = config.obs_dim;
        if obs_dim == 0 {
            return Err(Error::Config(format!("`obs_dim`: {} has not said its observation size", config.env)));
        }
        let actor = Actor::new(obs_dim, ACT_DIM, h, l, rng, &device)?;
        let (critic, target) = TwinCritic::with_target(obs_dim, ACT_DIM, h, l, rng, &device)?;
        let log_alpha = Var::from_tensor(&Tensor::new(&[config.alpha.ln() as f32], &device)?)?;
        let adam = AdamConfig::with_lr(config.lr);
        let named = |f: &dyn Fn(&mut NamedVars)| {
            let mut v = Vec::new();
            f(&mut v);
            v
        };
        let opt_actor = Adam::new(named(&|v| actor.vars("actor", v)), adam);
        let opt_critic = Adam::new(named(&|v| critic.vars("critic", v)), adam);
        let opt_alpha = Adam::new(vec![("log_alpha".into(), log_alpha.clone())], adam);
        Ok(Self {
            actor,
            critic,
            target,
            log_alpha,
            opt_actor,
            opt_critic,
            opt_alpha,
            gamma: config.gamma,
            tau: config.tau,
            log_prob: config.log_prob,
            automatic_entropy: config.automatic_entropy,
            critic_entropy: config.critic_entropy,
            gradients: config.gradients,
            target_entropy: -(ACT_DIM as f64),
            obs_dim,
            device,
        })
    }

    /// The current temperature.
    pub fn alpha(&self) -> Result<f32> {
        Ok(self.log_alpha.as_tensor().exp()?.to_vec1::<f32>()?[0])
    }

    /// An action for one state: sampled with the given standard-normal noise, or the
    /// deterministic `tanh(mean)` when `eps` is `None`.
    pub fn act(&self, state: [f64; 2], eps: Option<[f32; 2]>) -> Result<[f64; 2]> {
        self.act_obs(&state, eps)
    }

    /// [`Self::act`] for an observation of any width (the agent's own).
    pub fn act_obs(&self, state: &[f64], eps: Option<[f32; 2]>) -> Result<[f64; 2]> {
        if state.len() != self.obs_dim {
            return Err(Error::Internal(format!(
                "an observation of {} values for an agent of {}",
                state.len(),
                self.obs_dim
            )));
        }
        let values: Vec<f32> = state.iter().map(|&v| v as f32).collect();
        let obs = Tensor::from_vec(values, (1, self.obs_dim), &self.device)?;
        let action = match eps {
            Some(e) => self.actor.sample(&obs, &Tensor::new(&[e], &self.device)?, true)?.0,
            None => self.actor.deterministic(&obs)?,
        };
        let a: Vec<f32> = action.flatten_all()?.to_vec1()?;
        Ok([f64::from(a[0]), f64::from(a[1])])
    }

    /// Deterministic actions for a batch of states `[B, 2]`.
    pub fn act_batch(&self, states: &Tensor) -> Result<Tensor> {
        self.actor.deterministic(states)
    }

    /// Per-dimension log-probs reduced as configured: summed (`[B, 1]`) or kept (`[B, A]`).
    fn reduce(&self, logp: Tensor) -> Result<Tensor> {
        Ok(match self.log_prob {
            LogProb::Summed => logp.sum_keepdim(D::Minus1)?,
            LogProb::PerDimension => logp,
        })
    }

    /// One SAC update. `eps_critic` and `eps_actor` are `[B, 2]` standard-normal noise.
    ///
    /// The two critic heads are independent, so their forward and backward passes run on two
    /// threads (scoped; candle tensors are `Send + Sync`). For the actor, the gradient of
    /// `min(Q1, Q2)` is taken with respect to the action only (each head on its own thread, the
    /// weights read detached) and chained into the actor with the surrogate
    /// `-sum(a * dQ/da) / B`, whose gradient equals that of `-mean(min Q)`. The arithmetic is
    /// the same as one fused graph, minus the critic weight gradients nobody uses.
    pub fn update(
        &mut self,
        critic_batch: &Batch,
        actor_batch: &Batch,
        eps_critic: &Tensor,
        eps_actor: &Tensor,
    ) -> Result<UpdateStats> {
        self.update_with(critic_batch, actor_batch, eps_critic, eps_actor, &Hooks::default())
    }

    /// [`Self::update`] with a baseline's [`Hooks`].
    pub fn update_with(
        &mut self,
        critic_batch: &Batch,
        actor_batch: &Batch,
        eps_critic: &Tensor,
        eps_actor: &Tensor,
        hooks: &Hooks<'_>,
    ) -> Result<UpdateStats> {
        match self.gradients {
            Gradients::Fused => self.update_fused(critic_batch, actor_batch, eps_critic, eps_actor, hooks),
            Gradients::Autograd => self.update_autograd(critic_batch, actor_batch, eps_critic, eps_actor, hooks),
        }
    }

    /// The number of log-probability terms the losses average over, per sample.
    fn log_prob_terms(&self) -> f32 {
        match self.log_prob {
            LogProb::Summed => 1.0,
            LogProb::PerDimension => ACT_DIM as f32,
        }
    }

    /// The update with the passes of [`crate::rl::fused`]: the same steps as
    /// [`Self::update_autograd`], with its independent passes side by side.
    fn update_fused(
        &mut self,
        critic_batch: &Batch,
        actor_batch: &Batch,
        eps_critic: &Tensor,
        eps_actor: &Tensor,
        hooks: &Hooks<'_>,
    ) -> Result<UpdateStats> {
        let alpha = self.alpha()?;
        let [head1, head2] = &self.critic.heads;
        let [target1, target2] = &self.target.heads;
        let b = critic_batch;

        // The next-state sample for the critic's target and the actor's own sample do not
        // depend on the critic step: both first.
        let actor = &self.actor;
        let (next, sample) = both(
            || fused::actor_sample(actor, &b.next_state, eps_critic),
            || fused::actor_sample(actor, &actor_batch.state, eps_actor),
        )?;

        // 1. Critic.
        let next_input = Tensor::cat(&[&b.next_state, &next.action], D::Minus1)?;
        let (qt1, qt2) =
            both(|| fused::forward(target1, &next_input, false), || fused::forward(target2, &next_input, false))?;
        let entropy_weight = if self.critic_entropy { alpha } else { 0.0 };
        let terms = self.log_prob_terms();
        let gamma = self.gamma as f32;
        let rows = b.reward.dim(0)?;
        let mut y = vec![0f32; rows];
        read(qt1.output(), |q1| {
            read(qt2.output(), |q2| {
                read(&next.log_prob, |lp| {
                    read(&b.reward, |r| {
                        read(&b.mask, |m| {
                            for i in 0..rows {
                                // Per-dimension log-probs broadcast against the [B, 1] value
                                // and are averaged by the loss: their mean is what counts for
                                // the gradient (the reported loss leaves out their spread).
                                let lp: f32 = lp[i * ACT_DIM..(i + 1) * ACT_DIM].iter().sum::<f32>() / terms;
                                let soft = q1[i].min(q2[i]) - entropy_weight * lp;
                                y[i] = r[i] + soft * m[i] * gamma;
                            }
                        })
                    })
                })
            })
        })?????;
        let mut y = Tensor::from_vec(y, (rows, 1), &self.device)?;
        if let Some(penalty) = hooks.target_penalty {
            y = (y - penalty(b)?)?.contiguous()?;
        }
        let input = Tensor::cat(&[&b.state, &b.action], D::Minus1)?;
        let regression = |head: &crate::rl::nets::Mlp| -> Result<(f32, Vec<Tensor>)> {
            let trace = fused::forward(head, &input, false)?;
            let (loss, d_q) = read(trace.output(), |q| {
                read(&y, |y| {
                    let mut loss = 0f32;
                    let d: Vec<f32> = q
                        .iter()
                        .zip(y)
                        .map(|(q, y)| {
                            loss += (q - y) * (q - y);
                            2.0 * (q - y) / rows as f32
                        })
                        .collect();
                    (loss / rows as f32, d)
                })
            })??;
            let d_q = Tensor::from_vec(d_q, (rows, 1), &self.device)?;
            let wanted = fused::Wanted { params: true, input: false, two_threads: false, relu_last: false };
            Ok((loss, fused::backward(head, &trace, d_q, wanted)?.params))
        };
        let ((loss1, mut grads), (loss2, grads2)) = both(|| regression(head1), || regression(head2))?;
        grads.extend(grads2);
        self.opt_critic.step_grads(&grads, true)?;

        // 2. Actor, against the updated critic.
        let action = &sample.action;
        let actor_input = Tensor::cat(&[&actor_batch.state, action], D::Minus1)?;
        let (t1, t2) =
            both(|| fused::forward(head1, &actor_input, false), || fused::forward(head2, &actor_input, false))?;
        let (q1, q2) = (read(t1.output(), <[f32]>::to_vec)?, read(t2.output(), <[f32]>::to_vec)?);
        let actor_rows = q1.len();
        // Rows where head 1 is the minimum take its gradient, the others head 2's.
        let pick = |first: bool| -> Result<Tensor> {
            let p: Vec<f32> = q1.iter().zip(&q2).map(|(a, b)| if (a <= b) == first { 1.0 } else { 0.0 }).collect();
            Ok(Tensor::from_vec(p, (actor_rows, 1), &self.device)?)
        };
        let to_input = fused::Wanted { params: false, input: true, two_threads: false, relu_last: false };
        let (g1, g2) = both(
            || fused::backward(head1, &t1, pick(true)?, to_input),
            || fused::backward(head2, &t2, pick(false)?, to_input),
        )?;
        let input_grad = |g: fused::Gradients| {
            g.input.ok_or_else(|| Error::Internal("the fused pass computed no input gradient".into()))
        };
        let (g1, g2) = (input_grad(g1)?, input_grad(g2)?);
        let mut dq_da = (g1.narrow(1, self.obs_dim, ACT_DIM)? + g2.narrow(1, self.obs_dim, ACT_DIM)?)?;
        if let Some(penalty_grad) = hooks.actor_penalty_grad {
            // The loss gains `+penalty(a)`: the surrogate's action gradient loses its gradient.
            dq_da = (dq_da - penalty_grad(&actor_batch.state, action)?)?;
        }
        let dq_da = dq_da.contiguous()?;
        let coef = alpha / (actor_rows as f32 * terms);
        let actor_grads = fused::actor_backward(&self.actor, &sample, &dq_da, coef)?;
        self.opt_actor.step_grads(&actor_grads, true)?;
        let (logp_mean, actor_loss) = read(&sample.log_prob, |lp| {
            let mut loss = 0f64;
            let mut logp_sum = 0f64;
            for i in 0..actor_rows {
                let row = &lp[i * ACT_DIM..(i + 1) * ACT_DIM];
                let lp = row.iter().sum::<f32>() / terms;
                logp_sum += f64::from(lp);
                loss += f64::from(alpha * lp - q1[i].min(q2[i]));
            }
            (logp_sum / actor_rows as f64, loss / actor_rows as f64)
        })?;

        // 3. Temperature: d/d log_alpha of -mean(log_alpha * (log pi + target)).
        if self.automatic_entropy {
            let grad = -(logp_mean + self.target_entropy) as f32;
            self.opt_alpha.step_grads(&[Tensor::new(&[grad], &self.device)?], false)?;
        }

        // 4. Target critic, one head per thread.
        both(|| target1.blend_from(head1, self.tau), || target2.blend_from(head2, self.tau))?;

        Ok(UpdateStats {
            critic_loss: loss1 + loss2,
            actor_loss: actor_loss as f32,
            alpha: self.alpha()?,
            log_prob: logp_mean as f32,
        })
    }

    /// The update on candle's autograd (`gradients = "autograd"`).
    fn update_autograd(
        &mut self,
        critic_batch: &Batch,
        actor_batch: &Batch,
        eps_critic: &Tensor,
        eps_actor: &Tensor,
        hooks: &Hooks<'_>,
    ) -> Result<UpdateStats> {
        let alpha = self.log_alpha.as_tensor().exp()?.detach();
        let [head1, head2] = &self.critic.heads;
        let [target1, target2] = &self.target.heads;

        // 1. Critic.
        let b = critic_batch;
        let (next_action, next_logp) = self.actor.sample(&b.next_state, eps_critic, true)?;
        let next_logp = self.reduce(next_logp)?;
        let next_input = Tensor::cat(&[&b.next_state, &next_action], D::Minus1)?;
        let (qt1, qt2) = both(|| target1.forward(&next_input, true), || target2.forward(&next_input, true))?;
        let soft = if self.critic_entropy {
            qt1.minimum(&qt2)?.broadcast_sub(&next_logp.broadcast_mul(&alpha)?)?
        } else {
            qt1.minimum(&qt2)?
        };
        let mut y = b.reward.broadcast_add(&(soft.broadcast_mul(&b.mask)? * self.gamma)?)?.detach();
        if let Some(penalty) = hooks.target_penalty {
            y = (y - penalty(b)?)?.detach();
        }
        let input = Tensor::cat(&[&b.state, &b.action], D::Minus1)?;
        let head_loss = |head: &crate::rl::nets::Mlp| -> Result<(Tensor, candle_core::backprop::GradStore)> {
            let loss = head.forward(&input, false)?.broadcast_sub(&y)?.sqr()?.mean_all()?;
            let grads = loss.backward()?;
            Ok((loss, grads))
        };
        let ((loss1, grads1), (loss2, grads2)) = both(|| head_loss(head1), || head_loss(head2))?;
        self.opt_critic.step_from(&[&grads1, &grads2])?;
        let critic_loss = (loss1 + loss2)?;

        // 2. Actor.
        let (action, logp) = self.actor.sample(&actor_batch.state, eps_actor, false)?;
        let logp = self.reduce(logp)?;
        let action_leaf = Var::from_tensor(&action.detach())?;
        let actor_input = Tensor::cat(&[&actor_batch.state, action_leaf.as_tensor()], D::Minus1)?;
        let (q1, q2) = both(|| head1.forward(&actor_input, true), || head2.forward(&actor_input, true))?;
        // Rows where head 1 is the minimum take its gradient, the others head 2's.
        let first = q1.le(&q2)?.to_dtype(q1.dtype())?;
        let second = first.affine(-1.0, 1.0)?;
        let action_grad = |q: &Tensor, pick: &Tensor| -> Result<Tensor> {
            let grads = (q * pick)?.sum_all()?.backward()?;
            match grads.get(action_leaf.as_tensor()) {
                Some(g) => Ok(g.clone()),
                None => Ok(action_leaf.as_tensor().zeros_like()?),
            }
        };
        let (g1, g2) = both(|| action_grad(&q1, &first), || action_grad(&q2, &second))?;
        let mut dq_da = (g1 + g2)?.detach();
        if let Some(penalty_grad) = hooks.actor_penalty_grad {
            // The loss gains `+penalty(a)`: the surrogate's action gradient loses its gradient.
            dq_da = (dq_da - penalty_grad(&actor_batch.state, &action.detach())?)?.detach();
        }
        let batch = actor_batch.state.dim(0)? as f64;
        let entropy_term = logp.broadcast_mul(&alpha)?.mean_all()?;
        let surrogate = (&entropy_term - ((&action * &dq_da)?.sum_all()? / batch)?)?;
        self.opt_actor.step(&surrogate.backward()?)?;
        let q_min = q1.minimum(&q2)?;
        let actor_loss = logp.broadcast_mul(&alpha)?.broadcast_sub(&q_min)?.mean_all()?;

        // 3. Temperature.
        let logp_detached = logp.detach();
        if self.automatic_entropy {
            let alpha_loss = (self
                .log_alpha
                .as_tensor()
                .broadcast_mul(&(logp_detached.affine(1.0, self.target_entropy)?))?
                .mean_all()?
                * -1.0)?;
            self.opt_alpha.step(&alpha_loss.backward()?)?;
        }

        // 4. Target critic, one head per thread.
        both(|| target1.blend_from(head1, self.tau), || target2.blend_from(head2, self.tau))?;

        Ok(UpdateStats {
            critic_loss: critic_loss.to_scalar()?,
            actor_loss: actor_loss.to_scalar()?,
            alpha: self.alpha()?,
            log_prob: logp_detached.mean_all()?.to_scalar()?,
        })
    }

    /// Every learnable and target parameter, named.
    pub fn vars(&self) -> NamedVars {
        let mut v = Vec::new();
        self.actor.vars("actor", &mut v);
        self.critic.vars("critic", &mut v);
        self.target.vars("target", &mut v);
        v.push(("log_alpha".into(), self.log_alpha.clone()));
        v
    }

    /// Parameters and optimiser state as named tensors.
    pub fn state(&self) -> Result<HashMap<String, Tensor>> {
        let mut t = to_named_tensors(&self.vars());
        t.extend(self.opt_actor.state("adam_actor")?);
        t.extend(self.opt_critic.state("adam_critic")?);
        t.extend(self.opt_alpha.state("adam_alpha")?);
        Ok(t)
    }

    /// Restore [`Self::state`].
    pub fn load_state(&mut self, tensors: &HashMap<String, Tensor>) -> Result<()> {
        load_named(&self.vars(), tensors)?;
        self.opt_actor.load_state("adam_actor", tensors)?;
        self.opt_critic.load_state("adam_critic", tensors)?;
        self.opt_alpha.load_state("adam_alpha", tensors)
    }

    /// Save the policy and critic only (the "best model").
    pub fn save_model(&self, path: &Path) -> Result<()> {
        let mut v = Vec::new();
        self.actor.vars("actor", &mut v);
        self.critic.vars("critic", &mut v);
        candle_core::safetensors::save(&to_named_tensors(&v), path)?;
        Ok(())
    }

    /// Save the policy only (what acting needs: test fixtures, an AAA attacker).
    pub fn save_actor(&self, path: &Path) -> Result<()> {
        let mut v = Vec::new();
        self.actor.vars("actor", &mut v);
        candle_core::safetensors::save(&to_named_tensors(&v), path)?;
        Ok(())
    }

    /// Load a policy saved by [`Self::save_actor`] (or any file holding the actor's tensors).
    pub fn load_actor(&self, path: &Path) -> Result<()> {
        let tensors = candle_core::safetensors::load(path, &self.device)
            .map_err(|e| Error::Parse { path: path.to_path_buf(), reason: e.to_string() })?;
        let mut v = Vec::new();
        self.actor.vars("actor", &mut v);
        load_named(&v, &tensors)
    }

    /// Load a model saved by [`Self::save_model`] (or a full checkpoint) into this agent.
    pub fn load_model(&self, path: &Path) -> Result<()> {
        let tensors = candle_core::safetensors::load(path, &self.device)
            .map_err(|e| Error::Parse { path: path.to_path_buf(), reason: e.to_string() })?;
        let mut v = Vec::new();
        self.actor.vars("actor", &mut v);
        self.critic.vars("critic", &mut v);
        load_named(&v, &tensors)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Role;
    use crate::rl::replay::{Replay, Transition};
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};
    use sim::EnvKind;

    /// The fused passes and candle's autograd make the same updates: three updates from the
    /// same start, with and without the entropy bonus in the target, per-dimension or summed
    /// log-probs, and a baseline's hooks; every parameter compared.
    #[test]
    fn fused_update_matches_autograd() {
        let device = Device::Cpu;
        let penalty = |b: &Batch| -> Result<Tensor> { Ok((b.state.narrow(1, 0, 1)? * 0.3)?) };
        let penalty_grad = |s: &Tensor, a: &Tensor| -> Result<Tensor> { Ok(((s * 0.2)? + (a * 0.5)?)?) };
        for (critic_entropy, log_prob, hooked) in
            [(true, LogProb::Summed, false), (false, LogProb::PerDimension, false), (true, LogProb::Summed, true)]
        {
            let mut config = TrainConfig::defaults(EnvKind::Nav1, Role::Task);
            (config.hidden, config.critic_entropy, config.log_prob) = (24, critic_entropy, log_prob);
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
            let mut replay = Replay::new(64);
            let mut n = || -> f32 { StandardNormal.sample(&mut rng) };
            for _ in 0..64 {
                let t = Transition {
                    state: [n(), n()],
                    action: [n().tanh(), n().tanh()],
                    reward: n(),
                    next_state: [n(), n()],
                    mask: if n() > 1.5 { 0.0 } else { 1.0 },
                };
                replay.push(&t).unwrap();
            }
            let agent = |gradients| {
                let mut c = config.clone();
                c.gradients = gradients;
                Sac::new(&c, &mut rand_chacha::ChaCha8Rng::seed_from_u64(5)).unwrap()
            };
            let (mut fused, mut reference) = (agent(Gradients::Fused), agent(Gradients::Autograd));
            let hooks = if hooked {
                Hooks { target_penalty: Some(&penalty), actor_penalty_grad: Some(&penalty_grad) }
            } else {
                Hooks::default()
            };
            for _ in 0..3 {
                let (b1, b2) =
                    (replay.sample(32, &mut rng, &device).unwrap(), replay.sample(32, &mut rng, &device).unwrap());
                let (e1, e2) = (
                    crate::run::streams::noise(&mut rng, 32, &device).unwrap(),
                    crate::run::streams::noise(&mut rng, 32, &device).unwrap(),
                );
                let a = fused.update_with(&b1, &b2, &e1, &e2, &hooks).unwrap();
                let b = reference.update_with(&b1, &b2, &e1, &e2, &hooks).unwrap();
                assert!((a.actor_loss - b.actor_loss).abs() < 1e-4 * b.actor_loss.abs().max(1.0), "{a:?} {b:?}");
                assert!((a.alpha - b.alpha).abs() < 1e-6 && (a.log_prob - b.log_prob).abs() < 1e-4, "{a:?} {b:?}");
                if log_prob == LogProb::Summed {
                    assert!((a.critic_loss - b.critic_loss).abs() < 1e-4 * b.critic_loss.max(1.0), "{a:?} {b:?}");
                }
            }
            for ((name, x), (_, y)) in fused.vars().iter().zip(&reference.vars()) {
                let (x, y) = (
                    x.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                    y.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                );
                // Three Adam steps of 3e-4 move a weight by about 1e-3: agreement to 2e-6 is
                // far below the step and far above float noise.
                let worst = x.iter().zip(&y).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
                assert!(worst < 2e-6, "{name}: differs by {worst} ({critic_entropy}, {log_prob:?}, hooks {hooked})");
            }
        }
    }
}
