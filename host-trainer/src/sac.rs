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

use crate::adam::{Adam, AdamConfig};
use crate::config::{LogProb, TrainConfig};
use crate::nets::{Actor, NamedVars, TwinCritic, load_named, to_named_tensors};
use crate::replay::Batch;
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

/// Run two independent computations on two threads (the critic heads); the first runs on the
/// calling thread.
fn both<A: Send, B: Send>(
    a: impl FnOnce() -> Result<A> + Send,
    b: impl FnOnce() -> Result<B> + Send,
) -> Result<(A, B)> {
    std::thread::scope(|scope| {
        let handle = scope.spawn(b);
        let ra = a();
        let rb = handle.join().map_err(|_| Error::Config("critic worker thread panicked".into()))?;
        Ok((ra?, rb?))
    })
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
    target_entropy: f64,
    device: Device,
}

impl Sac {
    /// A fresh agent with weights drawn from `rng`.
    pub fn new(config: &TrainConfig, rng: &mut impl Rng) -> Result<Self> {
        let device = Device::Cpu;
        let (h, l) = (config.hidden, config.hidden_layers);
        let actor = Actor::new(OBS_DIM, ACT_DIM, h, l, rng, &device)?;
        let (critic, target) = TwinCritic::with_target(OBS_DIM, ACT_DIM, h, l, rng, &device)?;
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
            target_entropy: -(ACT_DIM as f64),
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
        let obs = Tensor::new(&[[state[0] as f32, state[1] as f32]], &self.device)?;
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
        let head_loss = |head: &crate::nets::Mlp| -> Result<(Tensor, candle_core::backprop::GradStore)> {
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
            .map_err(|e| Error::Config(format!("{}: {e}", path.display())))?;
        let mut v = Vec::new();
        self.actor.vars("actor", &mut v);
        load_named(&v, &tensors)
    }

    /// Load a model saved by [`Self::save_model`] (or a full checkpoint) into this agent.
    pub fn load_model(&self, path: &Path) -> Result<()> {
        let tensors = candle_core::safetensors::load(path, &self.device)
            .map_err(|e| Error::Config(format!("{}: {e}", path.display())))?;
        let mut v = Vec::new();
        self.actor.vars("actor", &mut v);
        self.critic.vars("critic", &mut v);
        load_named(&v, &tensors)
    }
}
