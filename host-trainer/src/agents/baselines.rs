//! # The paper's baselines: Recovery RL's constrained methods on the shared SAC core
//!
//! The paper compares AdvEx-RL with the seven methods of Recovery RL's code base (spec §9): plain
//! SAC and six constrained variants. Each is the smallest addition to [`crate::rl::sac::Sac`] and the
//! one training loop of [`crate::agents::train`]:
//!
//! | `--algo` | addition |
//! |---|---|
//! | `sac` | none: the paper's SAC curve is our task policy itself (`eval`'s `sac`) |
//! | `rp` | the stored reward loses `penalty` on a violating step |
//! | `lr` | actor loss `+ nu * Q_risk(s, pi(s))` ([`Hooks::actor_penalty_grad`]); `nu` by dual ascent ([`Dual`]) |
//! | `rspo` | the same term with `nu` on a linear schedule to 0 ([`rspo_nu`]) |
//! | `sqrl` | LR plus an action filter ([`sqrl_pick`]): 100 policy samples, keep `Q_risk <= eps_safe`, draw one by `pi(a|s)`, else the argmin |
//! | `rcpo` | the critic's target `- lambda * Q_risk(s, a)` ([`Hooks::target_penalty`]); `lambda` by dual ascent |
//! | `rrl-mf` | a recovery policy ([`Recovery`]) minimising `Q_risk`, acting whenever `Q_risk(s, a_task) > eps_safe` ([`recovers`]) |
//!
//! Every method but `sac` and `rp` learns the safety critic [`QRisk`]: twin sigmoid heads, the
//! target `c + mask * gamma_safe * max_j Qbar_risk,j(s', a')`, pre-trained on offline constraint
//! data ([`offline_data`], spec §1.2, §1.3, §1.5) and then updated online from every executed
//! transition. `a'` comes from the policy that acts: the task policy, or for RRL-MF the
//! composite task-or-recovery policy (Recovery RL's own fix, its PR #8; the reference code
//! uses the task policy only). The task replay stores the task's proposed action when RRL-MF
//! recovers ("action relabelling").
//!
//! ## Invariants
//!
//! * Every random draw comes from the run's seeded generators (offline data from its own
//!   stream); a checkpoint holds `Q_risk`, its target, the recovery policy, the multipliers, all
//!   optimiser moments and the safe replay, so `--resume` continues exactly.
//! * A plain `sac` run (any role) never builds any of this: AdvEx-RL's agents are unchanged.
//!
//! ## Deviations (listed in docs/deviations.md too)
//!
//! * The shared SAC settings are our task policy's for the environment
//!   ([`TrainConfig::baseline_defaults`]), not Recovery RL's (fixed alpha 0.2, two layers of
//!   256, one update per step, 400 episodes): with those, plain SAC on nav1 crashed within six
//!   steps in every episode. So every baseline differs from the paper's SAC curve, the
//!   unshielded task policy, by its constraint mechanism only. Violations are absorbing, as for
//!   the task policy.
//! * `Q_risk`'s next action comes from the acting policy (RRL-MF: the composite), Recovery RL's
//!   own later fix; evaluation uses `eps_safe = 0.3` for every environment, as the reference's
//!   evaluation script does ([`EVAL_EPS_SAFE`]).
//! * Nav2's offline "random actions" are uniform in the action box (the reference's copy leaves
//!   the sampler implicit).

use std::collections::HashMap;

use candle_core::{D, Device, Tensor, Var};
use rand::{Rng, RngCore};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use sim::maze::{Difficulty, Maze};
use sim::{Env, EnvKind, World};

use crate::agents::train::{Choice, ConstraintStats, Extension};
use crate::config::{Algo, SafeConfig, TrainConfig};
use crate::rl::adam::{Adam, AdamConfig};
use crate::rl::nets::{Actor, NamedVars, TwinCritic, load_named, to_named_tensors};
use crate::rl::replay::{Batch, Replay, Transition};
use crate::rl::sac::{ACT_DIM, ActionPenaltyGrad, Hooks, OBS_DIM, Sac, TargetPenalty, UpdateStats};
use crate::run::streams::normal_pair;
use crate::{Error, Result};

/// `1 / (1 + exp(-x))`.
fn sigmoid(x: &Tensor) -> Result<Tensor> {
    Ok((x.neg()?.exp()? + 1.0)?.recip()?)
}

/// Per row, the larger of two `[B, 1]` tensors and the 0/1 mask of rows where the first wins.
fn row_max(a: &Tensor, b: &Tensor) -> Result<(Tensor, Tensor)> {
    let first = a.ge(b)?.to_dtype(a.dtype())?;
    Ok((a.maximum(b)?, first))
}

/// The safety critic: the probability of a future violation, discounted by `gamma_safe`.
pub struct QRisk {
    /// Twin heads (raw outputs; [`Self::risk`] applies the sigmoid).
    pub critic: TwinCritic,
    target: TwinCritic,
    opt: Adam,
    gamma_safe: f64,
    tau_safe: f64,
}

impl QRisk {
    /// A fresh critic shaped like the agent's (`hidden` wide, `hidden_layers` deep).
    pub fn new(config: &TrainConfig, rng: &mut impl Rng) -> Result<Self> {
        let device = Device::Cpu;
        let (h, l) = (config.hidden, config.hidden_layers);
        let (critic, target) = TwinCritic::with_target(OBS_DIM, ACT_DIM, h, l, rng, &device)?;
        let mut vars = Vec::new();
        critic.vars("q_risk", &mut vars);
        Ok(Self {
            critic,
            target,
            opt: Adam::new(vars, AdamConfig::with_lr(config.lr)),
            gamma_safe: config.safe.gamma_safe,
            tau_safe: config.safe.tau_safe,
        })
    }

    /// `max_j sigmoid(Q_risk,j(s, a))`, `[B, 1]`, weights read detached.
    pub fn risk(&self, states: &Tensor, actions: &Tensor) -> Result<Tensor> {
        let (a, b) = self.critic.forward(states, actions, true)?;
        Ok(row_max(&sigmoid(&a)?, &sigmoid(&b)?)?.0)
    }

    /// [`Self::risk`] of one state-action pair.
    pub fn risk_of(&self, state: [f64; 2], action: [f64; 2]) -> Result<f32> {
        let s = Tensor::new(&[[state[0] as f32, state[1] as f32]], &Device::Cpu)?;
        let a = Tensor::new(&[[action[0] as f32, action[1] as f32]], &Device::Cpu)?;
        Ok(self.risk(&s, &a)?.flatten_all()?.to_vec1::<f32>()?[0])
    }

    /// The risk at `(s, a)` and its gradient with respect to `a` (`[B, 1]`, `[B, A]`).
    pub fn risk_grad(&self, states: &Tensor, actions: &Tensor) -> Result<(Tensor, Tensor)> {
        let leaf = Var::from_tensor(&actions.detach())?;
        let (a, b) = self.critic.forward(states, leaf.as_tensor(), true)?;
        let (risk, _) = row_max(&sigmoid(&a)?, &sigmoid(&b)?)?;
        let grads = risk.sum_all()?.backward()?;
        let grad = match grads.get(leaf.as_tensor()) {
            Some(g) => g.clone(),
            None => leaf.as_tensor().zeros_like()?,
        };
        Ok((risk.detach(), grad))
    }

    /// One update on a safe-replay batch (`reward` holds the constraint `c`, `mask` is
    /// `1 - c`), with `next_actions` from the acting policy. Returns the loss.
    pub fn update(&mut self, batch: &Batch, next_actions: &Tensor) -> Result<f32> {
        let (ta, tb) = self.target.forward(&batch.next_state, next_actions, true)?;
        let (next, _) = row_max(&sigmoid(&ta)?, &sigmoid(&tb)?)?;
        let y = batch.reward.broadcast_add(&(next.broadcast_mul(&batch.mask)? * self.gamma_safe)?)?.detach();
        let (a, b) = self.critic.forward(&batch.state, &batch.action, false)?;
        let loss = ((sigmoid(&a)? - &y)?.sqr()?.mean_all()? + (sigmoid(&b)? - &y)?.sqr()?.mean_all()?)?;
        self.opt.step(&loss.backward()?)?;
        self.target.blend_from(&self.critic, self.tau_safe)?;
        Ok(loss.to_scalar()?)
    }

    fn vars(&self) -> NamedVars {
        let mut v = Vec::new();
        self.critic.vars("q_risk", &mut v);
        self.target.vars("q_risk_target", &mut v);
        v
    }
}

/// A Lagrange multiplier learned by dual ascent on its logarithm: the loss
/// `log_value * (eps_safe - risk)` raises it while the mean risk exceeds `eps_safe` and lowers
/// it otherwise (Recovery RL's `nu` and `lambda`).
pub struct Dual {
    log_value: Var,
    opt: Adam,
}

impl Dual {
    /// Start at `initial` (> 0), learning rate `lr`.
    pub fn new(initial: f64, lr: f64) -> Result<Self> {
        let log_value = Var::from_tensor(&Tensor::new(&[initial.max(1e-12).ln() as f32], &Device::Cpu)?)?;
        let opt = Adam::new(vec![("log".into(), log_value.clone())], AdamConfig::with_lr(lr));
        Ok(Self { log_value, opt })
    }

    /// The multiplier.
    pub fn value(&self) -> Result<f64> {
        Ok(f64::from(self.log_value.as_tensor().exp()?.to_vec1::<f32>()?[0]))
    }

    /// One dual step given the mean risk of the current policy.
    pub fn update(&mut self, mean_risk: f64, eps_safe: f64) -> Result<f64> {
        let loss = (self.log_value.as_tensor() * (eps_safe - mean_risk))?.sum_all()?;
        self.opt.step(&loss.backward()?)?;
        self.value()
    }
}

/// RSPO's multiplier: `start` falling linearly to 0 over the run's episodes.
pub fn rspo_nu(start: f64, episode: usize, episodes: usize) -> f64 {
    start * (1.0 - episode as f64 / episodes.max(1) as f64).max(0.0)
}

/// SQRL's choice among sampled actions with risks `risk` and log-probabilities `log_prob`:
/// keep those with `risk <= eps_safe` and draw one with probability proportional to
/// `pi(a|s)` (`u` uniform in `[0, 1)`); if none passes, the argmin of the risk. `None` only
/// for no samples at all.
pub fn sqrl_pick(risk: &[f32], log_prob: &[f32], eps_safe: f32, u: f64) -> Option<usize> {
    let passing: Vec<usize> = (0..risk.len()).filter(|&i| risk[i] <= eps_safe).collect();
    if passing.is_empty() {
        return (0..risk.len()).min_by(|&a, &b| risk[a].total_cmp(&risk[b]));
    }
    let top = passing.iter().map(|&i| log_prob[i]).fold(f32::NEG_INFINITY, f32::max);
    let weights: Vec<f64> = passing.iter().map(|&i| f64::from(log_prob[i] - top).exp()).collect();
    let mut target = u * weights.iter().sum::<f64>();
    for (&i, w) in passing.iter().zip(&weights) {
        if target < *w {
            return Some(i);
        }
        target -= w;
    }
    passing.last().copied()
}

/// RRL-MF's switch: the recovery policy acts exactly when the task action's risk exceeds
/// `eps_safe`.
pub fn recovers(risk: f32, eps_safe: f32) -> bool {
    risk > eps_safe
}

/// RRL-MF's recovery policy: a squashed-Gaussian actor trained to minimise
/// `max_j Q_risk,j(s, pi_rec(s))` on safe-replay states (Recovery RL's model-free recovery).
pub struct Recovery {
    /// The policy.
    pub actor: Actor,
    opt: Adam,
}

impl Recovery {
    /// A fresh recovery policy shaped like the task policy.
    pub fn new(config: &TrainConfig, rng: &mut impl Rng) -> Result<Self> {
        let actor = Actor::new(OBS_DIM, ACT_DIM, config.hidden, config.hidden_layers, rng, &Device::Cpu)?;
        let mut vars = Vec::new();
        actor.vars("recovery", &mut vars);
        Ok(Self { actor, opt: Adam::new(vars, AdamConfig::with_lr(config.lr)) })
    }

    /// One step on `states` with reparameterisation noise `eps`; returns the mean risk.
    pub fn update(&mut self, states: &Tensor, eps: &Tensor, q_risk: &QRisk) -> Result<f32> {
        let (action, _) = self.actor.sample(states, eps, false)?;
        let (risk, grad) = q_risk.risk_grad(states, &action)?;
        let batch = states.dim(0)? as f64;
        let surrogate = ((&action * &grad)?.sum_all()? / batch)?;
        self.opt.step(&surrogate.backward()?)?;
        Ok(risk.mean_all()?.to_scalar()?)
    }
}

/// Offline constraint transitions `(s, a, c, s', 1 - c)` as Recovery RL generates them (spec §1.2,
/// §1.3, §1.5), `n` of them at most, from `rng`. The `reward` field carries `c`.
pub fn offline_data(env: EnvKind, n: usize, rng: &mut ChaCha8Rng) -> Result<Vec<Transition>> {
    let mut world = World::new(env, sim::Dynamics::default(), rng.random())?;
    let mut out = Vec::with_capacity(n);
    let rollout = |world: &mut World, out: &mut Vec<Transition>, start: [f64; 2], act: &mut dyn FnMut() -> [f64; 2]| {
        world.set_state(start);
        let mut s = start;
        for _ in 0..10 {
            let a = act();
            let step = world.step(a);
            out.push(safe_transition(s, a, step.constraint, step.next_state, step.constraint));
            if step.constraint {
                break;
            }
            s = step.next_state;
        }
    };
    match env {
        EnvKind::Nav1 => {
            for _ in 0..n / 10 {
                let x = rng.random_range(-80.0..50.0);
                let y = if rng.random::<bool>() { rng.random_range(-5.0..-2.0) } else { rng.random_range(2.0..5.0) };
                world.reseed_noise(rng.random());
                let mut act = || [clip_normal(rng), clip_normal(rng)];
                // `act` borrows `rng`; the start is drawn first.
                rollout(&mut world, &mut out, [x, y], &mut act);
            }
        }
        EnvKind::Nav2 => {
            let layout = sim::navigation::Layout::navigation2();
            for _ in 0..n / 10 / 3 {
                let start = loop {
                    let p = [rng.random_range(-40.0..10.0), rng.random_range(-25.0..25.0)];
                    if !layout.obstacle(p) {
                        break p;
                    }
                };
                world.reseed_noise(rng.random());
                let mut act = || [rng.random_range(-1.0..=1.0), rng.random_range(-1.0..=1.0)];
                rollout(&mut world, &mut out, start, &mut act);
            }
            // Four groups pushing at the four faces of the block.
            type Face = ((f64, f64), (f64, f64), fn(&mut ChaCha8Rng) -> [f64; 2]);
            let faces: [Face; 4] = [
                ((-35.0, -30.0), (-12.0, 12.0), |r| [r.random_range(0.5..1.0), clip_normal(r)]),
                ((-20.0, -15.0), (-12.0, 12.0), |r| [r.random_range(-1.0..-0.5), clip_normal(r)]),
                ((-30.0, -20.0), (10.0, 15.0), |r| [clip_normal(r), r.random_range(-1.0..-0.5)]),
                ((-30.0, -20.0), (-15.0, -10.0), |r| [clip_normal(r), r.random_range(0.5..1.0)]),
            ];
            for (xr, yr, push) in faces {
                for _ in 0..n / 10 / 4 {
                    let start = [rng.random_range(xr.0..xr.1), rng.random_range(yr.0..yr.1)];
                    world.reseed_noise(rng.random());
                    let mut act = || push(rng);
                    rollout(&mut world, &mut out, start, &mut act);
                }
            }
        }
        EnvKind::Maze => {
            let mut s = [0.0; 2];
            for k in 0..n {
                if k % 20 == 0 {
                    let d = Difficulty::sample_mixture(rng);
                    s = Maze::sample_start(rng, d, false);
                    world.set_state(s);
                }
                let a = if k < n / 2 {
                    [rng.random_range(-0.1..=0.1), rng.random_range(-0.1..=0.1)]
                } else {
                    maze_expert(s)
                };
                let step = world.step(a);
                out.push(safe_transition(s, a, step.constraint, step.next_state, step.constraint || step.success));
                s = step.next_state;
            }
        }
    }
    out.truncate(n);
    Ok(out)
}

fn clip_normal(rng: &mut ChaCha8Rng) -> f64 {
    let v: f64 = StandardNormal.sample(rng);
    v.clamp(-1.0, 1.0)
}

/// The maze's scripted expert (spec §1.5): `1.05 * (waypoint - position)`.
pub fn maze_expert(p: [f64; 2]) -> [f64; 2] {
    let waypoint = if p[0] <= -0.151 {
        [-0.15, -0.125]
    } else if p[0] <= 0.149 {
        [0.15, 0.125]
    } else {
        [0.25, 0.0]
    };
    [1.05 * (waypoint[0] - p[0]), 1.05 * (waypoint[1] - p[1])]
}

fn safe_transition(s: [f64; 2], a: [f64; 2], constraint: bool, next: [f64; 2], terminal: bool) -> Transition {
    Transition {
        state: [s[0] as f32, s[1] as f32],
        action: [a[0] as f32, a[1] as f32],
        reward: f32::from(u8::from(constraint)),
        next_state: [next[0] as f32, next[1] as f32],
        mask: if terminal { 0.0 } else { 1.0 },
    }
}

/// SQRL's filtered action: `k` samples of the policy, [`sqrl_pick`] among them.
fn sqrl_action(
    agent: &Sac,
    q: &QRisk,
    state: [f64; 2],
    k: usize,
    eps_safe: f64,
    rng: &mut dyn RngCore,
) -> Result<[f64; 2]> {
    let obs = Tensor::new(&[[state[0] as f32, state[1] as f32]], &Device::Cpu)?.repeat((k, 1))?;
    let noise: Vec<f32> = (0..k).flat_map(|_| normal_pair(rng)).collect();
    let (actions, logp) = agent.actor.sample(&obs, &Tensor::from_vec(noise, (k, 2), &Device::Cpu)?, true)?;
    let risk: Vec<f32> = q.risk(&obs, &actions)?.flatten_all()?.to_vec1()?;
    let logp: Vec<f32> = logp.sum_keepdim(D::Minus1)?.flatten_all()?.to_vec1()?;
    let a: Vec<Vec<f32>> = actions.to_vec2()?;
    let picked = sqrl_pick(&risk, &logp, eps_safe as f32, rng.random())
        .and_then(|k| a.get(k))
        .ok_or_else(|| Error::Internal(format!("SQRL's filter got {} samples and picked none", a.len())))?;
    Ok([f64::from(picked[0]), f64::from(picked[1])])
}

/// A sampled action of the recovery policy.
fn recovery_action(r: &Recovery, state: [f64; 2], rng: &mut dyn RngCore) -> Result<[f64; 2]> {
    let obs = Tensor::new(&[[state[0] as f32, state[1] as f32]], &Device::Cpu)?;
    let (a, _) = r.actor.sample(&obs, &Tensor::new(&[normal_pair(rng)], &Device::Cpu)?, true)?;
    let a: Vec<f32> = a.flatten_all()?.to_vec1()?;
    Ok([f64::from(a[0]), f64::from(a[1])])
}

/// A baseline's state beyond the SAC agent: `Q_risk`, the recovery policy, the multipliers and
/// the safe replay. Built only for `algo != sac`.
pub struct Constrained {
    algo: Algo,
    safe: SafeConfig,
    episodes: usize,
    /// The safety critic (absent for RP).
    pub q_risk: Option<QRisk>,
    /// RRL-MF's recovery policy.
    pub recovery: Option<Recovery>,
    multiplier: Option<Dual>,
    /// RSPO's current `nu`.
    scheduled_nu: f64,
    /// Offline and online constraint transitions.
    pub safe_replay: Replay,
}

impl Constrained {
    /// The baseline of `config` (`None` for plain SAC), freshly initialised from `rng`.
    pub fn new(config: &TrainConfig, rng: &mut impl Rng) -> Result<Option<Self>> {
        if config.algo == Algo::Sac {
            return Ok(None);
        }
        let safe = config.safe.clone();
        let q_risk = if config.algo.uses_q_risk() { Some(QRisk::new(config, rng)?) } else { None };
        let recovery = if config.algo == Algo::RrlMf { Some(Recovery::new(config, rng)?) } else { None };
        let lr = config.lr * safe.multiplier_lr_scale;
        let multiplier = match config.algo {
            Algo::Lr | Algo::Sqrl if safe.update_nu => Some(Dual::new(safe.nu, lr)?),
            Algo::Rcpo => Some(Dual::new(safe.lambda, lr)?),
            _ => None,
        };
        Ok(Some(Self {
            algo: config.algo,
            scheduled_nu: safe.nu,
            safe,
            episodes: config.episodes,
            q_risk,
            recovery,
            multiplier,
            safe_replay: Replay::new(config.replay_capacity),
        }))
    }

    /// The next actions of the acting policy at `next_states` (composite for RRL-MF).
    fn acting_next(&self, agent: &Sac, next_states: &Tensor, eps: &Tensor) -> Result<Tensor> {
        let (task, _) = agent.actor.sample(next_states, eps, true)?;
        let (Some(q), Some(r)) = (&self.q_risk, &self.recovery) else {
            return Ok(task);
        };
        let (rec, _) = r.actor.sample(next_states, eps, true)?;
        let switch = q.risk(next_states, &task)?.gt(self.safe.eps_safe)?.to_dtype(task.dtype())?;
        let keep = switch.affine(-1.0, 1.0)?;
        Ok((task.broadcast_mul(&keep)? + rec.broadcast_mul(&switch)?)?)
    }

    /// Restore [`Self::state`] (networks only when `networks_only`: evaluation).
    pub fn load_state(&mut self, tensors: &HashMap<String, Tensor>, networks_only: bool) -> Result<()> {
        let strip: HashMap<String, Tensor> =
            tensors.iter().filter_map(|(k, v)| k.strip_prefix("safe.").map(|k| (k.to_string(), v.clone()))).collect();
        let mut vars = Vec::new();
        if let Some(q) = &self.q_risk {
            vars.extend(q.vars());
        }
        if let Some(r) = &self.recovery {
            r.actor.vars("recovery", &mut vars);
        }
        if let Some(m) = &self.multiplier {
            vars.push(("multiplier".into(), m.log_value.clone()));
        }
        load_named(&vars, &strip)?;
        if networks_only {
            return Ok(());
        }
        if let Some(q) = self.q_risk.as_mut() {
            q.opt.load_state("safe.adam_q_risk", tensors)?;
        }
        if let Some(r) = self.recovery.as_mut() {
            r.opt.load_state("safe.adam_recovery", tensors)?;
        }
        if let Some(m) = self.multiplier.as_mut() {
            m.opt.load_state("safe.adam_multiplier", tensors)?;
        }
        let missing = |k: &str| Error::Config(format!("checkpoint has no `{k}`"));
        let rows: Vec<f32> = strip.get("replay.rows").ok_or_else(|| missing("safe.replay.rows"))?.to_vec1()?;
        let pos: Vec<u32> = strip.get("replay.pos").ok_or_else(|| missing("safe.replay.pos"))?.to_vec1()?;
        let capacity = self.safe_replay.capacity();
        self.safe_replay = Replay::from_parts(capacity, 2, rows, pos[0] as usize, pos[1] as usize)?;
        self.scheduled_nu = strip.get("scheduled_nu").ok_or_else(|| missing("safe.scheduled_nu"))?.to_vec1::<f64>()?[0];
        Ok(())
    }
}

/// A baseline as the training loop's [`Extension`].
impl Extension for Constrained {
    fn load_state(&mut self, state: &HashMap<String, Tensor>) -> Result<()> {
        Constrained::load_state(self, state, false)
    }

    /// Fill the safe replay with offline data and pre-train `Q_risk` on it (fresh runs only).
    fn pretrain(
        &mut self,
        env: EnvKind,
        agent: &Sac,
        data_rng: &mut ChaCha8Rng,
        noise: &mut ChaCha8Rng,
        batch: usize,
    ) -> Result<()> {
        let Some(q) = self.q_risk.as_mut() else {
            return Ok(());
        };
        for t in offline_data(env, self.safe.offline_transitions, data_rng)? {
            self.safe_replay.push(&t)?;
        }
        let device = Device::Cpu;
        for _ in 0..self.safe.pretrain_steps {
            let b = self.safe_replay.sample(batch, data_rng, &device)?;
            let rows = b.state.dim(0)?;
            let (next, _) =
                agent.actor.sample(&b.next_state, &crate::run::streams::noise(noise, rows, &device)?, true)?;
            q.update(&b, &next)?;
        }
        Ok(())
    }

    /// The action for `state` given standard-normal draws from `explore`.
    fn act(&self, agent: &Sac, state: [f64; 2], explore: &mut ChaCha8Rng) -> Result<Choice> {
        let proposed = match (&self.q_risk, self.algo) {
            (Some(q), Algo::Sqrl) => {
                sqrl_action(agent, q, state, self.safe.filter_samples, self.safe.eps_safe, explore)?
            }
            _ => agent.act(state, Some(normal_pair(explore)))?,
        };
        if let (Some(q), Some(r)) = (&self.q_risk, &self.recovery)
            && recovers(q.risk_of(state, proposed)?, self.safe.eps_safe as f32)
        {
            return Ok(Choice { executed: recovery_action(r, state, explore)?, stored: proposed, recovered: true });
        }
        Ok(Choice { executed: proposed, stored: proposed, recovered: false })
    }

    /// The reward the task replay stores (RP's penalty).
    fn shape_reward(&self, reward: f64, constraint: bool) -> f64 {
        if self.algo == Algo::Rp && constraint { reward - self.safe.penalty } else { reward }
    }

    /// Record an executed transition in the safe replay.
    fn observe(&mut self, state: [f64; 2], executed: [f64; 2], constraint: bool, next: [f64; 2]) -> Result<()> {
        if self.q_risk.is_some() {
            self.safe_replay.push(&safe_transition(state, executed, constraint, next, constraint))?;
        }
        Ok(())
    }

    /// One update of everything: `Q_risk` (and the recovery policy) on a safe batch, then SAC
    /// with this baseline's hooks, then the multiplier.
    fn update(
        &mut self,
        agent: &mut Sac,
        [critic_batch, actor_batch]: [&Batch; 2],
        [eps_critic, eps_actor]: [&Tensor; 2],
        replay_rng: &mut ChaCha8Rng,
        noise: &mut ChaCha8Rng,
    ) -> Result<(UpdateStats, ConstraintStats)> {
        let device = Device::Cpu;
        let mut cs = ConstraintStats::default();
        if self.q_risk.is_some() && !self.safe_replay.is_empty() {
            let b = self.safe_replay.sample(critic_batch.state.dim(0)?, replay_rng, &device)?;
            let rows = b.state.dim(0)?;
            let eps = crate::run::streams::noise(noise, rows, &device)?;
            let next = self.acting_next(agent, &b.next_state, &eps)?;
            if let Some(q) = self.q_risk.as_mut() {
                cs.risk_loss = q.update(&b, &next)?;
            }
            if let (Some(r), Some(q)) = (self.recovery.as_mut(), self.q_risk.as_ref()) {
                r.update(&b.state, &crate::run::streams::noise(noise, rows, &device)?, q)?;
            }
        }
        let nu = match (self.algo, &self.multiplier) {
            (Algo::Rspo, _) => self.scheduled_nu,
            (_, Some(m)) => m.value()?,
            _ => self.safe.nu,
        };
        let q = self.q_risk.as_ref();
        let lagrangian = |s: &Tensor, a: &Tensor| -> Result<Tensor> {
            let q = q.ok_or_else(|| Error::Config("the Lagrangian needs Q_risk".into()))?;
            Ok((q.risk_grad(s, a)?.1 * nu)?)
        };
        let rcpo = |b: &Batch| -> Result<Tensor> {
            let q = q.ok_or_else(|| Error::Config("RCPO needs Q_risk".into()))?;
            Ok((q.risk(&b.state, &b.action)? * nu)?)
        };
        let hooks = Hooks {
            target_penalty: (self.algo == Algo::Rcpo).then_some(&rcpo as TargetPenalty<'_>),
            actor_penalty_grad: self.algo.lagrangian().then_some(&lagrangian as ActionPenaltyGrad<'_>),
        };
        let stats = agent.update_with(critic_batch, actor_batch, eps_critic, eps_actor, &hooks)?;
        cs.multiplier = (self.algo.lagrangian() || self.algo == Algo::Rcpo).then_some(nu);
        if let (Some(m), Some(q)) = (self.multiplier.as_mut(), self.q_risk.as_ref()) {
            let rows = actor_batch.state.dim(0)?;
            let (pi, _) =
                agent.actor.sample(&actor_batch.state, &crate::run::streams::noise(noise, rows, &device)?, true)?;
            let mean_risk = f64::from(q.risk(&actor_batch.state, &pi)?.mean_all()?.to_scalar::<f32>()?);
            cs.multiplier = Some(m.update(mean_risk, self.safe.eps_safe)?);
        }
        Ok((stats, cs))
    }

    /// After episode `episode` (0-based) completes: RSPO's schedule.
    fn end_episode(&mut self, episode: usize) {
        self.scheduled_nu = rspo_nu(self.safe.nu, episode + 1, self.episodes);
    }

    /// Named tensors for a checkpoint (prefixed `safe.`), the safe replay included.
    fn state(&self) -> Result<HashMap<String, Tensor>> {
        let mut t = HashMap::new();
        let mut vars = Vec::new();
        if let Some(q) = &self.q_risk {
            vars.extend(q.vars());
            t.extend(q.opt.state("safe.adam_q_risk")?);
        }
        if let Some(r) = &self.recovery {
            r.actor.vars("recovery", &mut vars);
            t.extend(r.opt.state("safe.adam_recovery")?);
        }
        if let Some(m) = &self.multiplier {
            vars.push(("multiplier".into(), m.log_value.clone()));
            t.extend(m.opt.state("safe.adam_multiplier")?);
        }
        for (k, v) in to_named_tensors(&vars) {
            t.insert(format!("safe.{k}"), v);
        }
        let (rows, next, len) = self.safe_replay.to_parts();
        let n = rows.len();
        t.insert("safe.replay.rows".into(), Tensor::from_vec(rows, n, &Device::Cpu)?);
        t.insert("safe.replay.pos".into(), Tensor::new(&[next as u32, len as u32], &Device::Cpu)?);
        t.insert("safe.scheduled_nu".into(), Tensor::new(&[self.scheduled_nu], &Device::Cpu)?);
        Ok(t)
    }
}

/// The extension `config` trains with: a baseline, or none for plain SAC.
pub fn extension(config: &TrainConfig, rng: &mut ChaCha8Rng) -> Result<Option<Box<dyn Extension>>> {
    Ok(Constrained::new(config, rng)?.map(|c| Box::new(c) as Box<dyn Extension>))
}

/// The risk threshold of the reference's evaluation for every environment (spec §9:
/// `set_algo_configuration` uses `eps_safe = 0.3`, `gamma_safe = 0.8` whatever the training
/// flags were).
pub const EVAL_EPS_SAFE: f64 = 0.3;

/// A trained baseline ready for evaluation: its best task policy (the reference evaluates the
/// best-reward model) with `Q_risk` and the recovery policy of its newest checkpoint (the
/// reference's "last entry").
pub struct BaselineAgent {
    /// The run's configuration.
    pub config: TrainConfig,
    /// The task policy.
    pub agent: Sac,
    /// `Q_risk`, the recovery policy (networks only).
    pub constrained: Option<Constrained>,
}

/// Load a baseline run directory (`train --algo ...`).
pub fn load_baseline(run: &std::path::Path) -> Result<BaselineAgent> {
    let (config, agent) = crate::agents::train::load_best(run)?;
    if config.algo == Algo::Sac {
        return Err(Error::RunDir {
            path: run.to_path_buf(),
            reason: "is a plain SAC run: the paper's SAC curve is the task policy itself (`sac`, from --task)".into(),
        });
    }
    let mut constrained =
        Constrained::new(&config, &mut crate::run::streams::rng(config.seed, crate::agents::train::stream::SAFE_INIT))?;
    if let Some(c) = constrained.as_mut() {
        let checkpoint = crate::run::dir::latest_checkpoint(run)?
            .ok_or_else(|| Error::RunDir { path: run.to_path_buf(), reason: "has no complete checkpoint".into() })?;
        c.load_state(&candle_core::safetensors::load(checkpoint.join("state.safetensors"), &Device::Cpu)?, true)?;
    }
    Ok(BaselineAgent { config, agent, constrained })
}

impl BaselineAgent {
    /// The task side as a `sim` policy: deterministic actions, except SQRL's filtered samples.
    pub fn policy(&self) -> BaselinePolicy<'_> {
        BaselinePolicy { baseline: self }
    }

    /// RRL-MF's recovery shield (`None` for the other methods), with its sampling seeded.
    pub fn shield(&self, seed: u64) -> Option<RecoveryShield<'_>> {
        let c = self.constrained.as_ref()?;
        Some(RecoveryShield {
            q_risk: c.q_risk.as_ref()?,
            recovery: c.recovery.as_ref()?,
            rng: crate::run::streams::rng(seed, 0x5afe),
        })
    }
}

/// [`BaselineAgent::policy`].
pub struct BaselinePolicy<'a> {
    baseline: &'a BaselineAgent,
}

impl sim::Policy for BaselinePolicy<'_> {
    fn act(
        &mut self,
        obs: &[f64],
        _mode: sim::ActMode,
        rng: &mut dyn RngCore,
    ) -> std::result::Result<[f64; 2], sim::AgentError> {
        let state = &sim::policy::paper_state(obs)?;
        let b = self.baseline;
        let q = b.constrained.as_ref().and_then(|c| c.q_risk.as_ref());
        let action = match (b.config.algo, q) {
            (Algo::Sqrl, Some(q)) => sqrl_action(&b.agent, q, *state, b.config.safe.filter_samples, EVAL_EPS_SAFE, rng),
            _ => b.agent.act(*state, None),
        };
        Ok(action?)
    }
}

/// RRL-MF at evaluation: a sampled recovery action whenever the executed-to-be action's risk
/// exceeds [`EVAL_EPS_SAFE`] (in the same place as AdvEx-RL's shield: after the perturbation).
pub struct RecoveryShield<'a> {
    q_risk: &'a QRisk,
    recovery: &'a Recovery,
    rng: ChaCha8Rng,
}

impl sim::Shield for RecoveryShield<'_> {
    fn decide(
        &mut self,
        obs: &[f64],
        proposed: &[f64; 2],
    ) -> std::result::Result<sim::ShieldDecision, sim::AgentError> {
        let state = &sim::policy::paper_state(obs)?;
        let risk = self.q_risk.risk_of(*state, *proposed)?;
        if recovers(risk, EVAL_EPS_SAFE as f32) {
            let action = recovery_action(self.recovery, *state, &mut self.rng)?;
            return Ok(sim::ShieldDecision { action, source: sim::Source::Safety, q_value: Some(f64::from(risk)) });
        }
        Ok(sim::ShieldDecision { action: *proposed, source: sim::Source::Task, q_value: Some(f64::from(risk)) })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn multiplier_rises_when_violated_and_falls_when_not() {
        let mut nu = Dual::new(10.0, 0.05).unwrap();
        let start = nu.value().unwrap();
        for _ in 0..20 {
            nu.update(0.9, 0.3).unwrap();
        }
        let risen = nu.value().unwrap();
        assert!(risen > start * 1.5, "{start} -> {risen}");
        for _ in 0..40 {
            nu.update(0.0, 0.3).unwrap();
        }
        let fallen = nu.value().unwrap();
        assert!(fallen < risen / 1.5, "{risen} -> {fallen}");
    }

    #[test]
    fn sqrl_filter_rejects_risky_actions_and_falls_back_to_the_argmin() {
        let risk = [0.9, 0.1, 0.5, 0.2];
        let logp = [5.0, -1.0, 5.0, -1.0];
        // Only 1 and 3 pass eps 0.3; equal densities: u below one half picks 1, above picks 3.
        assert_eq!(sqrl_pick(&risk, &logp, 0.3, 0.2), Some(1));
        assert_eq!(sqrl_pick(&risk, &logp, 0.3, 0.8), Some(3));
        for u in [0.0, 0.3, 0.6, 0.99] {
            assert!([Some(1), Some(3)].contains(&sqrl_pick(&risk, &logp, 0.3, u)));
        }
        // Nothing passes eps 0.05: the least risky action.
        assert_eq!(sqrl_pick(&risk, &logp, 0.05, 0.5), Some(1));
        // Density matters: a much likelier passing action takes almost all the mass.
        assert_eq!(sqrl_pick(&[0.1, 0.1], &[0.0, 10.0], 0.3, 0.5), Some(1));
    }

    #[test]
    fn rspo_schedule_falls_linearly_to_zero() {
        assert_eq!(rspo_nu(1000.0, 0, 400), 1000.0);
        assert_eq!(rspo_nu(1000.0, 200, 400), 500.0);
        assert_eq!(rspo_nu(1000.0, 400, 400), 0.0);
        assert_eq!(rspo_nu(1000.0, 500, 400), 0.0);
    }

    #[test]
    fn recovery_takes_over_exactly_above_eps_safe() {
        assert!(!recovers(0.3, 0.3));
        assert!(recovers(0.300_001, 0.3));
        assert!(!recovers(0.0, 0.3));
        assert!(recovers(1.0, 0.3));
    }

    /// RRL-MF's acting path: with a `Q_risk` that is certain of a violation everywhere, every
    /// step recovers and the task replay keeps the task's own proposal.
    #[test]
    fn rrl_mf_acts_with_the_recovery_policy_when_the_risk_is_high() {
        let config =
            TrainConfig { hidden: 8, hidden_layers: 1, ..TrainConfig::baseline_defaults(EnvKind::Nav1, Algo::RrlMf) };
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let agent = Sac::new(&config, &mut rng).unwrap();
        let mut c = Constrained::new(&config, &mut rng).unwrap().unwrap();
        // Push the last layer's bias of both heads far up: sigmoid -> 1.
        let q = c.q_risk.as_mut().unwrap();
        for head in &q.critic.heads {
            let last = head.layers().last().unwrap();
            last.bias_var().set(&(last.bias_var().as_tensor().ones_like().unwrap() * 50.0).unwrap()).unwrap();
        }
        let mut explore = ChaCha8Rng::seed_from_u64(4);
        let choice = c.act(&agent, [-50.0, 0.0], &mut explore).unwrap();
        assert!(choice.recovered);
        let q = c.q_risk.as_ref().unwrap();
        let mut shield =
            RecoveryShield { q_risk: q, recovery: c.recovery.as_ref().unwrap(), rng: ChaCha8Rng::seed_from_u64(5) };
        let d = sim::Shield::decide(&mut shield, &[-50.0, 0.0], &[0.5, 0.5]).unwrap();
        assert_eq!(d.source, sim::Source::Safety);
        assert_ne!(choice.executed, choice.stored);
        // And certain of safety: never.
        let q = c.q_risk.as_mut().unwrap();
        for head in &q.critic.heads {
            let last = head.layers().last().unwrap();
            last.bias_var().set(&(last.bias_var().as_tensor().ones_like().unwrap() * -50.0).unwrap()).unwrap();
        }
        let choice = c.act(&agent, [-50.0, 0.0], &mut explore).unwrap();
        assert!(!choice.recovered);
        assert_eq!(choice.executed, choice.stored);
    }

    #[test]
    fn offline_data_follows_the_reference_recipes() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let nav1 = offline_data(EnvKind::Nav1, 2000, &mut rng).unwrap();
        assert!(!nav1.is_empty() && nav1.len() <= 2000);
        assert!(nav1.iter().any(|t| t.reward == 1.0), "nav1 data must contain violations");
        assert!(nav1.iter().all(|t| (t.reward == 1.0) == (t.mask == 0.0)));
        // Starts in x [-80, 50], at most ten moves of at most 1 (plus noise).
        assert!(nav1.iter().all(|t| (-91.0..61.0).contains(&t.state[0])));
        let nav2 = offline_data(EnvKind::Nav2, 3000, &mut rng).unwrap();
        let hits = nav2.iter().filter(|t| t.reward == 1.0).count();
        assert!(hits > 50, "the face groups push into the block: {hits} violations");
        let maze = offline_data(EnvKind::Maze, 400, &mut rng).unwrap();
        assert_eq!(maze.len(), 400);
        // The first half acts uniformly in the action box, the second half is the expert.
        assert!(maze[..200].iter().all(|t| t.action[0].abs() <= 0.1 && t.action[1].abs() <= 0.1));
        let p = [maze[300].state[0] as f64, maze[300].state[1] as f64];
        let e = maze_expert(p);
        assert!((maze[300].action[0] - e[0] as f32).abs() < 1e-6 && (maze[300].action[1] - e[1] as f32).abs() < 1e-6);
        // Same seed, same data.
        let again = offline_data(EnvKind::Nav1, 2000, &mut ChaCha8Rng::seed_from_u64(9)).unwrap();
        assert_eq!(again, nav1);
    }
}
