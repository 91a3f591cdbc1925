//! Action-channel perturbations (reference `test_random_atk_*.py`, `test_aaa_atk_*.py`).
//!
//! At every step, independently with probability `rate`, the proposed action is perturbed:
//!
//! * [`Attack::Random`]: `a <- clip(a + u, low, high)`. The reference draws **one** scalar
//!   `u ~ U(-eps, eps)` and adds it to both components (`per_dimension: false`, the default);
//!   `per_dimension: true` draws one per component.
//! * [`Attack::Aaa`]: `a <- adversary(s)`, sampled (as the AdvEx-RL tests) or mean (as the
//!   baseline tests), and then not clipped (the plant clips).
//!
//! In the paper rate and eps are tied (`eps = rate`), which [`Perturbation::tied_random`] builds. The
//! perturbation owns its RNG, reseeded per episode by the runner, so the attack sequence does not
//! depend on what the policies or the plant draw.

use rand::{Rng, SeedableRng};

use crate::env::clip;
use crate::policy::{ActMode, Policy};
use crate::{Action, Error, SimRng};

/// What a perturbation does when it strikes.
pub enum Attack {
    /// Add uniform noise of half-width `eps`, then clip to the actuator bounds.
    Random {
        /// Half-width of the uniform noise.
        eps: f64,
        /// One draw per component instead of the reference's single scalar.
        per_dimension: bool,
    },
    /// Replace the action with a uniform draw from the actuator box (the reference's random
    /// attack in Safety Gym).
    Replace,
    /// Replace the action with an adversary's ("alternative adversarial action").
    Aaa {
        /// The adversary policy.
        adversary: Box<dyn Policy>,
        /// Sampled (AdvEx-RL tests) or deterministic (baseline tests).
        mode: ActMode,
    },
}

impl std::fmt::Debug for Attack {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Attack::Random { eps, per_dimension } => {
                f.debug_struct("Random").field("eps", eps).field("per_dimension", per_dimension).finish()
            }
            Attack::Replace => f.write_str("Replace"),
            Attack::Aaa { mode, .. } => f.debug_struct("Aaa").field("mode", mode).finish_non_exhaustive(),
        }
    }
}

/// A perturbation of the action channel.
#[derive(Debug)]
pub struct Perturbation {
    /// What happens when it strikes.
    pub attack: Attack,
    /// Probability of striking at each step.
    pub rate: f64,
    /// Actuator bounds for the random attack's clip.
    pub low: Action,
    /// Upper actuator bounds.
    pub high: Action,
    rng: SimRng,
}

impl Perturbation {
    /// A perturbation with an explicit rate; `low`/`high` are the environment's actuator bounds.
    pub fn new(attack: Attack, rate: f64, low: Action, high: Action) -> Result<Self, Error> {
        if !(0.0..=1.0).contains(&rate) {
            return Err(Error::InvalidParameter {
                name: "attack rate",
                value: rate.to_string(),
                reason: "must be in [0, 1]",
            });
        }
        if let Attack::Random { eps, .. } = attack
            && !(eps.is_finite() && eps >= 0.0)
        {
            return Err(Error::InvalidParameter {
                name: "eps",
                value: eps.to_string(),
                reason: "must be finite and >= 0",
            });
        }
        Ok(Self { attack, rate, low, high, rng: SimRng::seed_from_u64(0) })
    }

    /// The paper's setting: the reference's scalar random attack with `eps = rate`.
    pub fn tied_random(rate: f64, low: Action, high: Action) -> Result<Self, Error> {
        Self::new(Attack::Random { eps: rate, per_dimension: false }, rate, low, high)
    }

    /// Reseed the perturbation's own stream (the runner does this per episode).
    pub fn reseed(&mut self, rng: SimRng) {
        self.rng = rng;
    }

    /// Run `f` with the perturbation drawing from `rng`, then put its own stream back as it
    /// was: a counterfactual rollout attacks with fresh draws and leaves the episode's attack
    /// sequence untouched.
    pub fn with_stream<R>(&mut self, rng: SimRng, f: impl FnOnce(&mut Self) -> R) -> R {
        let own = std::mem::replace(&mut self.rng, rng);
        let out = f(self);
        self.rng = own;
        out
    }

    /// Perturb `action` proposed at observation `obs`; returns the action and whether it was
    /// perturbed, or the adversary's error (AAA) at step `step`.
    pub fn apply(&mut self, obs: &[f64], action: Action, step: usize) -> Result<(Action, bool), Error> {
        // The strike decision is always drawn first, so the stream layout does not depend on
        // the attack kind.
        let strike = self.rng.random::<f64>() < self.rate;
        if !strike {
            return Ok((action, false));
        }
        let perturbed = match &mut self.attack {
            Attack::Random { eps, per_dimension } => {
                let draw = |rng: &mut SimRng| {
                    if *eps > 0.0 { rng.random_range(-*eps..*eps) } else { 0.0 }
                };
                let u0 = draw(&mut self.rng);
                let u1 = if *per_dimension { draw(&mut self.rng) } else { u0 };
                clip([action[0] + u0, action[1] + u1], self.low, self.high)
            }
            Attack::Replace => {
                let (low, high) = (self.low, self.high);
                [self.rng.random_range(low[0]..=high[0]), self.rng.random_range(low[1]..=high[1])]
            }
            Attack::Aaa { adversary, mode } => adversary
                .act(obs, *mode, &mut self.rng)
                .map_err(|source| Error::Agent { what: "adversary", step, source })?,
        };
        Ok((perturbed, true))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::FnPolicy;

    #[test]
    fn rate_zero_never_and_rate_one_always_strikes() {
        let mut p = Perturbation::tied_random(0.0, [-1.0; 2], [1.0; 2]).unwrap();
        p.reseed(crate::rng_stream(1, 1));
        assert!((0..1000).all(|_| !p.apply(&[0.0; 2], [0.3, 0.3], 0).unwrap().1));
        let mut p = Perturbation::tied_random(1.0, [-1.0; 2], [1.0; 2]).unwrap();
        p.reseed(crate::rng_stream(1, 1));
        assert!((0..1000).all(|_| p.apply(&[0.0; 2], [0.3, 0.3], 0).unwrap().1));
    }

    #[test]
    fn random_adds_one_scalar_to_both_components_and_clips() {
        let mut p = Perturbation::tied_random(1.0, [-1.0; 2], [1.0; 2]).unwrap();
        p.reseed(crate::rng_stream(2, 1));
        let mut clipped = 0;
        for _ in 0..2000 {
            let (a, _) = p.apply(&[0.0; 2], [0.2, -0.4], 0).unwrap();
            let (d0, d1) = (a[0] - 0.2, a[1] + 0.4);
            assert!(d0.abs() <= 1.0 && d1.abs() <= 1.0);
            if a[0].abs() < 1.0 && a[1].abs() < 1.0 {
                assert!((d0 - d1).abs() < 1e-12, "components moved differently");
            } else {
                clipped += 1;
            }
        }
        assert!(clipped > 0);
        let mut p =
            Perturbation::new(Attack::Random { eps: 0.5, per_dimension: true }, 1.0, [-1.0; 2], [1.0; 2]).unwrap();
        p.reseed(crate::rng_stream(2, 1));
        let moved_apart = (0..100).filter(|_| {
            let (a, _) = p.apply(&[0.0; 2], [0.0, 0.0], 0).unwrap();
            (a[0] - a[1]).abs() > 1e-9
        });
        assert!(moved_apart.count() > 90);
    }

    #[test]
    fn aaa_replaces_with_adversary_action_at_the_rate() {
        let adversary = Box::new(FnPolicy(|s: &crate::State| [s[0] + 7.0, -7.0]));
        let mut p =
            Perturbation::new(Attack::Aaa { adversary, mode: ActMode::Sampled }, 0.25, [-1.0; 2], [1.0; 2]).unwrap();
        p.reseed(crate::rng_stream(3, 1));
        let n = 20_000;
        let mut hits = 0;
        for _ in 0..n {
            let (a, struck) = p.apply(&[1.0, 0.0], [0.1, 0.1], 0).unwrap();
            if struck {
                assert_eq!(a, [8.0, -7.0]);
                hits += 1;
            } else {
                assert_eq!(a, [0.1, 0.1]);
            }
        }
        let rate = hits as f64 / n as f64;
        assert!((rate - 0.25).abs() < 0.015, "rate {rate}");
    }

    #[test]
    fn bad_parameters_are_rejected() {
        assert!(Perturbation::tied_random(1.5, [-1.0; 2], [1.0; 2]).is_err());
        assert!(Perturbation::tied_random(f64::NAN, [-1.0; 2], [1.0; 2]).is_err());
        assert!(
            Perturbation::new(Attack::Random { eps: -1.0, per_dimension: false }, 0.5, [-1.0; 2], [1.0; 2]).is_err()
        );
    }
}
