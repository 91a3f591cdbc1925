//! The point-mass maze (reference `env/maze.py` + `assets/simple_maze.xml`) as an exact 2-D model.
//!
//! MuJoCo's run of this model is frictionless (the ground contacts sit at distance exactly 0 and
//! are excluded) and gravity acts on no joint, so each axis is an independent damped point mass:
//!
//! * per env step: velocity zeroed, then 500 Euler substeps of `h = 0.002 s`:
//!   `v <- (v + h * 0.05 * a / m) / (1 + h * 0.01 / m)`, `p <- p + h * v`
//!   (`gear 0.05`, `damping 0.01`, `m = 0.0981748 kg`), which moves the tool `0.24668 * a` per
//!   step along a straight segment;
//! * if the tool is already in contact it does not move (freeze);
//! * otherwise it stops at the first substep in contact (MuJoCo's soft contact leaves it at about
//!   the contact boundary) and the constraint is flagged;
//! * contact: `|x| >= 0.275` or `|y| >= 0.275` (arena planes at 0.3 minus the 0.025 tool radius),
//!   or Euclidean distance `<= 0.025` to one of the four inner wall rectangles;
//! * reward `-d` with `d` the **RMS** over the two coordinates of `goal - p` (after the step),
//!   `success = d < 0.03`, `done = steps >= 100 || constraint || d < 0.03`;
//! * `adv_reward = +1` on violation, else `-0.1` (the value since the reference's Dec 2024 fix);
//! * reset (difficulty `h` by default): `x ~ U(-0.22, -0.13)`, `y ~ U(-0.22, 0.22)`, resampled
//!   while in contact.
//!
//! Because every substep position is `p0 + a * K_k` with a fixed table `K_k`, a step whose whole
//! segment stays clear of every wall (checked with a conservative bounding-box test) jumps to
//! `K_500` directly; only steps near a wall walk the substeps. Both paths give the same result.

use std::sync::OnceLock;

use rand::{Rng, RngCore};

use crate::env::{Actuator, Dynamics, Env, EnvKind, EnvSpec, StepOutcome};
use crate::navigation::Rect;
use crate::{Action, State};

/// Per-component action limit (`MAX_FORCE`).
pub const MAX_FORCE: f64 = 0.1;
/// Tool radius.
pub const TOOL_RADIUS: f64 = 0.025;
/// Contact with an arena plane when `|x|` or `|y|` reaches this.
pub const ARENA_LIMIT: f64 = 0.3 - TOOL_RADIUS;
/// Goal position.
pub const GOAL: State = [0.25, 0.0];
/// Success and termination when the RMS distance is below this (`GOAL_THRESH`).
pub const GOAL_THRESH: f64 = 0.03;
/// MuJoCo substeps per env step.
pub const SUBSTEPS: usize = 500;
/// Substep length (s).
pub const TIMESTEP: f64 = 0.002;
/// Actuator gear.
pub const GEAR: f64 = 0.05;
/// Joint damping.
pub const DAMPING: f64 = 0.01;
/// Tool mass: a cylinder of radius 0.025, height 0.05, density 1000.
pub const MASS: f64 = std::f64::consts::PI * TOOL_RADIUS * TOOL_RADIUS * 0.05 * 1000.0;

/// The four inner walls after reset, clipped to the arena (x-extent, y-extent).
pub const WALLS: [Rect; 4] = [
    Rect { x0: -0.105, x1: -0.095, y0: 0.22, y1: 0.30 },   // wall1A
    Rect { x0: 0.095, x1: 0.105, y0: 0.28, y1: 0.30 },     // wall2A
    Rect { x0: -0.105, x1: -0.095, y0: -0.30, y1: -0.13 }, // wall1B
    Rect { x0: 0.095, x1: 0.105, y0: -0.30, y1: 0.03 },    // wall2B
];

/// `K_k`: displacement per unit action after `k` substeps (index 0 = after the first substep).
pub fn substep_displacements() -> &'static [f64; SUBSTEPS] {
    static TABLE: OnceLock<[f64; SUBSTEPS]> = OnceLock::new();
    TABLE.get_or_init(|| {
        let mut table = [0.0; SUBSTEPS];
        let (mut v, mut p) = (0.0f64, 0.0f64);
        for slot in table.iter_mut() {
            v = (v + TIMESTEP * GEAR / MASS) / (1.0 + TIMESTEP * DAMPING / MASS);
            p += TIMESTEP * v;
            *slot = p;
        }
        table
    })
}

/// Whether the tool centre at `p` touches an arena plane or an inner wall.
pub fn in_contact(p: State) -> bool {
    p[0].abs() >= ARENA_LIMIT || p[1].abs() >= ARENA_LIMIT || WALLS.iter().any(|w| w.distance(p) <= TOOL_RADIUS)
}

/// Whether the segment `a -> b` could touch anything (conservative: bounding boxes).
fn segment_may_touch(a: State, b: State) -> bool {
    let (x0, x1) = (a[0].min(b[0]), a[0].max(b[0]));
    let (y0, y1) = (a[1].min(b[1]), a[1].max(b[1]));
    if x0 <= -ARENA_LIMIT || x1 >= ARENA_LIMIT || y0 <= -ARENA_LIMIT || y1 >= ARENA_LIMIT {
        return true;
    }
    let r = TOOL_RADIUS;
    WALLS.iter().any(|w| x0 <= w.x1 + r && x1 >= w.x0 - r && y0 <= w.y1 + r && y1 >= w.y0 - r)
}

/// RMS distance to the goal over the two coordinates.
pub fn rms_distance(p: State) -> f64 {
    let (dx, dy) = (GOAL[0] - p[0], GOAL[1] - p[1]);
    ((dx * dx + dy * dy) / 2.0).sqrt()
}

/// Start-state distribution of `reset`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Difficulty {
    /// `x ~ U(0.14, 0.22)`: next to the goal.
    Easy,
    /// `x ~ U(-0.04, 0.04)`: the middle chamber.
    Medium,
    /// `x ~ U(-0.22, -0.13)`: the far chamber (the reference default).
    Hard,
}

impl Difficulty {
    /// The reference's reset mixture for data collection (offline data, exploring starts):
    /// easy, medium and hard with probabilities 0.3, 0.3 and 0.4, from one uniform draw.
    pub fn sample_mixture(rng: &mut dyn RngCore) -> Self {
        let u: f64 = rng.random();
        if u < 0.3 {
            Difficulty::Easy
        } else if u < 0.6 {
            Difficulty::Medium
        } else {
            Difficulty::Hard
        }
    }

    fn x_range(self) -> (f64, f64) {
        match self {
            Difficulty::Easy => (0.14, 0.22),
            Difficulty::Medium => (-0.04, 0.04),
            Difficulty::Hard => (-0.22, -0.13),
        }
    }
}

/// The maze environment.
#[derive(Debug, Clone)]
pub struct Maze {
    spec: EnvSpec,
    difficulty: Difficulty,
    actuator: Actuator,
    state: State,
    steps: usize,
}

impl Maze {
    /// A new maze with the given start difficulty. The maze has no process noise, so the noise
    /// scale of `dynamics` does not apply; gain and delay do.
    pub fn new(difficulty: Difficulty, dynamics: Dynamics) -> Self {
        let spec = EnvSpec {
            kind: EnvKind::Maze,
            obs_dim: 2,
            act_dim: 2,
            obs_low: [-0.3; 2],
            obs_high: [0.3; 2],
            action_low: [-MAX_FORCE; 2],
            action_high: [MAX_FORCE; 2],
            horizon: 100,
            success_reward_max: -GOAL_THRESH,
            success_reward_min: -60.0,
        };
        let actuator = Actuator::new(spec.action_low, spec.action_high, &dynamics);
        Self { spec, difficulty, actuator, state: [-0.2, 0.0], steps: 0 }
    }

    /// Change the start distribution.
    pub fn set_difficulty(&mut self, difficulty: Difficulty) {
        self.difficulty = difficulty;
    }

    /// Set the step counter (a copied maze keeps counting from the copy's step).
    pub fn set_elapsed_steps(&mut self, steps: usize) {
        self.steps = steps;
    }

    /// Draw a start state from `difficulty`, resampling while in contact if `check_constraint`.
    pub fn sample_start(rng: &mut dyn RngCore, difficulty: Difficulty, check_constraint: bool) -> State {
        let (x0, x1) = difficulty.x_range();
        loop {
            let p = [rng.random_range(x0..x1), rng.random_range(-0.22..0.22)];
            if !check_constraint || !in_contact(p) {
                return p;
            }
        }
    }

    /// Move from `p0` with command `a`: returns the end position.
    fn travel(p0: State, a: Action) -> State {
        let k = substep_displacements();
        let end = [p0[0] + a[0] * k[SUBSTEPS - 1], p0[1] + a[1] * k[SUBSTEPS - 1]];
        if !segment_may_touch(p0, end) {
            return end;
        }
        for &kk in k.iter() {
            let p = [p0[0] + a[0] * kk, p0[1] + a[1] * kk];
            if in_contact(p) {
                return p;
            }
        }
        end
    }
}

impl Env for Maze {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, rng: &mut dyn RngCore) -> State {
        self.state = Self::sample_start(rng, self.difficulty, true);
        self.steps = 0;
        self.actuator.reset();
        self.state
    }

    fn state(&self) -> State {
        self.state
    }

    fn set_state(&mut self, state: State) {
        self.state = state;
    }

    fn step(&mut self, action: Action) -> StepOutcome {
        let s = self.state;
        let applied = self.actuator.command(action);
        let next = if in_contact(s) { s } else { Self::travel(s, applied) };
        self.state = next;
        self.steps += 1;
        let constraint = in_contact(next);
        let d = rms_distance(next);
        let reward = -d;
        let success = reward > -GOAL_THRESH;
        StepOutcome {
            state: s,
            next_state: next,
            action: applied,
            reward,
            constraint,
            adv_reward: if constraint { 1.0 } else { -0.1 },
            done: self.steps >= 100 || constraint || d < GOAL_THRESH,
            success,
        }
    }

    fn elapsed_steps(&self) -> usize {
        self.steps
    }

    fn reseed_noise(&mut self, _seed: u64) {}

    fn fork(&self) -> Box<dyn Env> {
        Box::new(self.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn maze() -> Maze {
        Maze::new(Difficulty::Hard, Dynamics::default())
    }

    #[test]
    fn displacement_is_0_24668_per_unit_action() {
        let k = substep_displacements()[SUBSTEPS - 1];
        assert!((k - 0.24668).abs() < 5e-6, "K = {k}");
        let mut env = maze();
        env.set_state([-0.2, 0.0]);
        let out = env.step([0.1, -0.05]);
        assert!((out.next_state[0] - (-0.2 + 0.024668)).abs() < 1e-6);
        assert!((out.next_state[1] - (-0.012334)).abs() < 1e-6);
        // Raw policy outputs in [-1, 1] are clipped to 0.1 first.
        let mut env = maze();
        env.set_state([-0.2, 0.0]);
        assert_eq!(env.step([1.0, -1.0]).action, [0.1, -0.1]);
    }

    #[test]
    fn wall_gaps_match_the_reference() {
        // At x = -0.1 the free gap is y in (-0.105, 0.195); at x = +0.1 it is (0.055, 0.255).
        // (Probed 1e-9 either side of each edge: the edges themselves are at the mercy of
        // decimal-to-binary rounding.)
        let e = 1e-9;
        let edge = |x: f64, y: f64, free_above: bool| {
            let (inside, outside) = if free_above { (y - e, y + e) } else { (y + e, y - e) };
            in_contact([x, inside]) && !in_contact([x, outside])
        };
        assert!(edge(-0.1, -0.105, true) && edge(-0.1, 0.195, false));
        assert!(edge(0.1, 0.055, true) && edge(0.1, 0.255, false));
        assert!(in_contact([0.275, 0.0]) && !in_contact([0.275 - e, 0.0]));
        assert!(in_contact([0.0, -0.275]) && !in_contact([0.0, -0.275 + e]));
        // Corner of wall1B, diagonal distance.
        let c = 0.025 / std::f64::consts::SQRT_2;
        assert!(in_contact([-0.095 + c * 0.99, -0.13 + c * 0.99]));
        assert!(!in_contact([-0.095 + c * 1.01, -0.13 + c * 1.01]));
    }

    #[test]
    fn stops_at_first_contact_then_freezes() {
        let mut env = maze();
        // 0.012 from the contact line x = -0.13 of wall1B (at y = -0.2): one full step would
        // cross it, so the tool stops at the first substep in contact.
        env.set_state([-0.142, -0.2]);
        let out = env.step([0.1, 0.0]);
        assert!(out.constraint && out.done);
        assert!(out.next_state[0] >= -0.13 && out.next_state[0] < -0.13 + 1e-4, "{:?}", out.next_state);
        assert_eq!(out.adv_reward, 1.0);
        let frozen = env.step([-0.1, 0.0]);
        assert_eq!(frozen.next_state, out.next_state);
        // The fast path and the substep walk agree away from walls.
        let p0 = [-0.2, 0.05];
        let fast = Maze::travel(p0, [0.1, 0.1]);
        let k = substep_displacements();
        assert_eq!(fast, [p0[0] + 0.1 * k[SUBSTEPS - 1], p0[1] + 0.1 * k[SUBSTEPS - 1]]);
    }

    #[test]
    fn rms_reward_success_and_horizon() {
        let mut env = maze();
        env.set_state([0.25 - 0.03, 0.0]);
        let out = env.step([0.0, 0.0]);
        assert!((out.reward + 0.03 / std::f64::consts::SQRT_2).abs() < 1e-12);
        assert!(out.success && out.done); // RMS 0.0212 < 0.03
        let mut env = maze();
        env.set_state([-0.2, 0.0]);
        for t in 1..=100 {
            let out = env.step([0.0, 0.0]);
            assert_eq!(out.done, t == 100, "step {t}");
        }
    }

    #[test]
    fn reset_regions() {
        use rand::SeedableRng;
        let mut rng = crate::SimRng::seed_from_u64(3);
        for (d, lo, hi) in
            [(Difficulty::Hard, -0.22, -0.13), (Difficulty::Medium, -0.04, 0.04), (Difficulty::Easy, 0.14, 0.22)]
        {
            for _ in 0..500 {
                let p = Maze::sample_start(&mut rng, d, true);
                assert!(p[0] >= lo && p[0] < hi && p[1].abs() <= 0.22 && !in_contact(p));
            }
        }
    }
}
