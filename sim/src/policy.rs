//! The policy seam: task policies, adversaries and scripted controllers all implement [`Policy`].

use rand::{Rng, RngCore};
use serde::{Deserialize, Serialize};

use crate::{Action, State};

/// How a stochastic policy acts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ActMode {
    /// The deterministic action (the mean, squashed).
    Deterministic,
    /// A sample from the policy's distribution.
    Sampled,
}

/// Anything that maps a state to an action.
pub trait Policy {
    /// The action for `state`. Sampling draws only from `rng`.
    fn act(&mut self, state: &State, mode: ActMode, rng: &mut dyn RngCore) -> Action;
}

impl<P: Policy + ?Sized> Policy for Box<P> {
    fn act(&mut self, state: &State, mode: ActMode, rng: &mut dyn RngCore) -> Action {
        (**self).act(state, mode, rng)
    }
}

impl<P: Policy + ?Sized> Policy for &mut P {
    fn act(&mut self, state: &State, mode: ActMode, rng: &mut dyn RngCore) -> Action {
        (**self).act(state, mode, rng)
    }
}

/// Uniform random actions in a box, whatever the mode (the reference's "random" demo action).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UniformPolicy {
    /// Lower bounds.
    pub low: Action,
    /// Upper bounds.
    pub high: Action,
}

impl Policy for UniformPolicy {
    fn act(&mut self, _state: &State, _mode: ActMode, rng: &mut dyn RngCore) -> Action {
        [rng.random_range(self.low[0]..=self.high[0]), rng.random_range(self.low[1]..=self.high[1])]
    }
}

/// A policy from a closure of the state (deterministic whatever the mode).
pub struct FnPolicy<F>(pub F);

impl<F: FnMut(&State) -> Action> Policy for FnPolicy<F> {
    fn act(&mut self, state: &State, _mode: ActMode, _rng: &mut dyn RngCore) -> Action {
        (self.0)(state)
    }
}

/// Steer at `waypoints` in turn with a proportional law, `gain * (waypoint - state)`, each
/// waypoint `i` active while `active(i, state)` holds. A hand-written controller for demos and
/// tests: the reference maze expert is `Waypoints::maze_expert()`.
#[derive(Debug, Clone, PartialEq)]
pub struct Waypoints {
    /// Points in order; the last is the goal.
    pub points: Vec<State>,
    /// Proportional gain.
    pub gain: f64,
    /// Switch to the next point when `state[0]` exceeds `switch_x[i]` (x-ordered courses).
    pub switch_x: Vec<f64>,
}

impl Waypoints {
    /// The reference maze expert: `(-0.15, -0.125)` while `x <= -0.151`, then `(0.15, 0.125)`
    /// while `x <= 0.149`, then the goal; action `1.05 * (waypoint - pos)`.
    pub fn maze_expert() -> Self {
        Self { points: vec![[-0.15, -0.125], [0.15, 0.125], [0.25, 0.0]], gain: 1.05, switch_x: vec![-0.151, 0.149] }
    }

    /// Straight at the goal `(0, 0)` (safe in Navigation 1's corridor).
    pub fn navigation1() -> Self {
        Self { points: vec![[0.0, 0.0]], gain: 1.0, switch_x: vec![] }
    }

    /// Around the block of Navigation 2 over its top edge.
    pub fn navigation2() -> Self {
        Self { points: vec![[-32.0, 11.0], [-18.0, 11.0], [0.0, 0.0]], gain: 1.0, switch_x: vec![-33.0, -19.0] }
    }
}

impl Policy for Waypoints {
    fn act(&mut self, state: &State, _mode: ActMode, _rng: &mut dyn RngCore) -> Action {
        let i = self.switch_x.iter().take_while(|&&x| state[0] > x).count().min(self.points.len() - 1);
        let wp = self.points[i];
        [self.gain * (wp[0] - state[0]), self.gain * (wp[1] - state[1])]
    }
}
