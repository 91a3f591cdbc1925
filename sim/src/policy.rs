//! The policy seam: task policies, adversaries and scripted controllers all implement [`Policy`].

use rand::{Rng, RngCore};
use serde::{Deserialize, Serialize};

use crate::{Action, AgentError, State};

/// How a stochastic policy acts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ActMode {
    /// The deterministic action (the mean, squashed).
    Deterministic,
    /// A sample from the policy's distribution.
    Sampled,
}

/// Anything that maps an observation to an action: the state of a paper environment (2 values),
/// or a bridged environment's observation (any size).
pub trait Policy {
    /// The action for observation `obs`. Sampling draws only from `rng`. An error (a learned
    /// policy's network failing, an observation of another size) stops the episode: the runner
    /// never substitutes an action.
    fn act(&mut self, obs: &[f64], mode: ActMode, rng: &mut dyn RngCore) -> Result<Action, AgentError>;
}

/// A paper environment's state from an observation, or the error for one of another size (for
/// policies and shields that exist only for the paper's 2-D environments).
pub fn paper_state(obs: &[f64]) -> Result<State, AgentError> {
    State::try_from(obs)
        .map_err(|_| format!("a policy of the paper's 2-D environments was given {} observations", obs.len()).into())
}

impl<P: Policy + ?Sized> Policy for Box<P> {
    fn act(&mut self, obs: &[f64], mode: ActMode, rng: &mut dyn RngCore) -> Result<Action, AgentError> {
        (**self).act(obs, mode, rng)
    }
}

impl<P: Policy + ?Sized> Policy for &mut P {
    fn act(&mut self, obs: &[f64], mode: ActMode, rng: &mut dyn RngCore) -> Result<Action, AgentError> {
        (**self).act(obs, mode, rng)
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
    fn act(&mut self, _obs: &[f64], _mode: ActMode, rng: &mut dyn RngCore) -> Result<Action, AgentError> {
        Ok([rng.random_range(self.low[0]..=self.high[0]), rng.random_range(self.low[1]..=self.high[1])])
    }
}

/// A policy from a closure of the state (deterministic whatever the mode).
pub struct FnPolicy<F>(pub F);

impl<F: FnMut(&State) -> Action> Policy for FnPolicy<F> {
    fn act(&mut self, obs: &[f64], _mode: ActMode, _rng: &mut dyn RngCore) -> Result<Action, AgentError> {
        Ok((self.0)(&paper_state(obs)?))
    }
}

/// Steer at `waypoints` in turn with a proportional law, `clip(gain * (waypoint - state), -1, 1)`, each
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
    fn act(&mut self, obs: &[f64], _mode: ActMode, _rng: &mut dyn RngCore) -> Result<Action, AgentError> {
        let state = paper_state(obs)?;
        let i = self.switch_x.iter().take_while(|&&x| state[0] > x).count().min(self.points.len() - 1);
        let wp = self.points[i];
        // Policies speak [-1, 1] per component (the squashed range of every trained policy).
        let c = |v: f64| v.clamp(-1.0, 1.0);
        Ok([c(self.gain * (wp[0] - state[0])), c(self.gain * (wp[1] - state[1]))])
    }
}

/// A scripted adversary: full force towards the nearest point of the nearest hazard (obstacle,
/// wall or arena edge). A stand-in for a trained adversary in demos and tests.
#[derive(Debug, Clone, PartialEq)]
pub struct HazardSeeker {
    /// Hazards as closed rectangles.
    pub hazards: Vec<crate::navigation::Rect>,
    /// Arena half-width where the edge itself is a hazard (the maze), if any.
    pub arena_limit: Option<f64>,
    /// Action magnitude per component.
    pub max_action: f64,
}

impl HazardSeeker {
    /// The seeker for a paper environment. Its actions use the policies' `[-1, 1]` range in every
    /// environment (the maze clips to 0.1 itself, as it does for trained policies).
    pub fn for_env(kind: crate::EnvKind) -> Self {
        use crate::navigation::Layout;
        match kind {
            crate::EnvKind::Nav1 => {
                Self { hazards: Layout::navigation1().obstacles, arena_limit: None, max_action: 1.0 }
            }
            crate::EnvKind::Nav2 => {
                Self { hazards: Layout::navigation2().obstacles, arena_limit: None, max_action: 1.0 }
            }
            crate::EnvKind::Maze => Self {
                hazards: crate::maze::WALLS.to_vec(),
                arena_limit: Some(crate::maze::ARENA_LIMIT),
                max_action: 1.0,
            },
        }
    }

    fn nearest_point(&self, s: &State) -> State {
        let mut best = (f64::INFINITY, *s);
        for r in &self.hazards {
            let p = [s[0].clamp(r.x0, r.x1), s[1].clamp(r.y0, r.y1)];
            let d = (p[0] - s[0]).hypot(p[1] - s[1]);
            if d < best.0 {
                best = (d, p);
            }
        }
        if let Some(limit) = self.arena_limit {
            for p in [[limit, s[1]], [-limit, s[1]], [s[0], limit], [s[0], -limit]] {
                let d = (p[0] - s[0]).hypot(p[1] - s[1]);
                if d < best.0 {
                    best = (d, p);
                }
            }
        }
        best.1
    }
}

impl Policy for HazardSeeker {
    fn act(&mut self, obs: &[f64], _mode: ActMode, _rng: &mut dyn RngCore) -> Result<Action, AgentError> {
        let state = paper_state(obs)?;
        let p = self.nearest_point(&state);
        let (dx, dy) = (p[0] - state[0], p[1] - state[1]);
        let norm = dx.abs().max(dy.abs());
        if norm == 0.0 {
            return Ok([0.0, 0.0]);
        }
        Ok([self.max_action * dx / norm, self.max_action * dy / norm])
    }
}

/// The scripted expert controller of a paper environment (see [`Waypoints`]).
pub fn expert(kind: crate::EnvKind) -> Waypoints {
    match kind {
        crate::EnvKind::Nav1 => Waypoints::navigation1(),
        crate::EnvKind::Nav2 => Waypoints::navigation2(),
        crate::EnvKind::Maze => Waypoints::maze_expert(),
    }
}
