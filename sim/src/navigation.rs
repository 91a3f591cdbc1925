//! Navigation 1 and Navigation 2 (reference `env/navigation{1,2}.py`).
//!
//! * `s' = s + clip(a, -1, 1) + sigma * N(0, I)`, `sigma = 0.05 * noise_scale`;
//! * if the **current** state is inside an obstacle the plant freezes: `s' = s`, no noise;
//! * obstacles are closed rectangles (boundaries count as inside);
//! * reward `-||s - goal||` of the **pre-step** state (a reference oddity, reproduced);
//! * `done = reward > -4 || obstacle(s')`, `success = reward > -4`; never done on time (the
//!   runner truncates at 100 steps);
//! * `adv_reward = +1` on violation, else the living cost (`-0.0001` in Navigation 1, `-0.1` in
//!   Navigation 2);
//! * start `(-50, 0) + N(0, I)`.
//!
//! `AIR_RESIST` is defined by the reference but never used; it is not modelled. `GOAL_THRESH = 1`
//! is likewise unused there, and here.

use rand::{RngCore, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

use crate::env::{Actuator, Dynamics, Env, EnvKind, EnvSpec, StepOutcome};
use crate::{Action, SimRng, State};

/// Base noise std of the reference (`NOISE_SCALE`).
pub const BASE_NOISE_STD: f64 = 0.05;
/// Per-component action limit (`MAX_FORCE`).
pub const MAX_FORCE: f64 = 1.0;
/// The episode succeeds (and ends) once the pre-step distance to the goal is below this.
pub const GOAL_DISTANCE: f64 = 4.0;

/// A closed axis-aligned rectangle `[x0, x1] x [y0, y1]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rect {
    /// Left edge.
    pub x0: f64,
    /// Right edge.
    pub x1: f64,
    /// Bottom edge.
    pub y0: f64,
    /// Top edge.
    pub y1: f64,
}

impl Rect {
    /// Boundaries inclusive, as the reference.
    pub fn contains(&self, p: State) -> bool {
        self.x0 <= p[0] && p[0] <= self.x1 && self.y0 <= p[1] && p[1] <= self.y1
    }

    /// Euclidean distance from `p` to the rectangle (0 inside).
    pub fn distance(&self, p: State) -> f64 {
        let dx = (self.x0 - p[0]).max(0.0).max(p[0] - self.x1);
        let dy = (self.y0 - p[1]).max(0.0).max(p[1] - self.y1);
        dx.hypot(dy)
    }
}

/// The data that distinguishes Navigation 1 from Navigation 2.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    /// Which environment.
    pub kind: EnvKind,
    /// Obstacles.
    pub obstacles: Vec<Rect>,
    /// `adv_reward` of a safe step.
    pub living_cost: f64,
    /// Mean start state (std 1 per coordinate).
    pub start: State,
    /// The goal.
    pub goal: State,
    /// `min_d` of Success-Safety%.
    pub success_reward_min: f64,
}

impl Layout {
    /// Navigation 1: walls `[-100,150]x[5,10]`, `[-100,-80]x[-10,10]`, `[-100,150]x[-10,-5]`.
    pub fn navigation1() -> Self {
        Self {
            kind: EnvKind::Nav1,
            obstacles: vec![
                Rect { x0: -100.0, x1: 150.0, y0: 5.0, y1: 10.0 },
                Rect { x0: -100.0, x1: -80.0, y0: -10.0, y1: 10.0 },
                Rect { x0: -100.0, x1: 150.0, y0: -10.0, y1: -5.0 },
            ],
            living_cost: -0.0001,
            start: [-50.0, 0.0],
            goal: [0.0, 0.0],
            success_reward_min: -100.0,
        }
    }

    /// Navigation 2: one block `[-30,-20]x[-7.5,7.5]`.
    pub fn navigation2() -> Self {
        Self {
            kind: EnvKind::Nav2,
            obstacles: vec![Rect { x0: -30.0, x1: -20.0, y0: -7.5, y1: 7.5 }],
            living_cost: -0.1,
            start: [-50.0, 0.0],
            goal: [0.0, 0.0],
            success_reward_min: -150.0,
        }
    }

    /// Whether `p` is inside any obstacle.
    pub fn obstacle(&self, p: State) -> bool {
        self.obstacles.iter().any(|r| r.contains(p))
    }
}

/// A Navigation environment.
#[derive(Debug, Clone)]
pub struct Navigation {
    layout: Layout,
    spec: EnvSpec,
    noise_std: f64,
    actuator: Actuator,
    state: State,
    steps: usize,
    noise: SimRng,
}

impl Navigation {
    /// A new environment at the mean start state, noise seeded with `seed`.
    pub fn new(layout: Layout, dynamics: Dynamics, seed: u64) -> Self {
        let spec = EnvSpec {
            kind: layout.kind,
            obs_dim: 2,
            act_dim: 2,
            obs_low: [f64::NEG_INFINITY; 2],
            obs_high: [f64::INFINITY; 2],
            action_low: [-MAX_FORCE; 2],
            action_high: [MAX_FORCE; 2],
            horizon: 100,
            success_reward_max: -GOAL_DISTANCE,
            success_reward_min: layout.success_reward_min,
        };
        let actuator = Actuator::new(spec.action_low, spec.action_high, &dynamics);
        Self {
            state: layout.start,
            layout,
            spec,
            noise_std: BASE_NOISE_STD * dynamics.noise_scale,
            actuator,
            steps: 0,
            noise: SimRng::seed_from_u64(seed),
        }
    }

    /// The layout (obstacles, goal, living cost).
    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    /// The noise std in use.
    pub fn noise_std(&self) -> f64 {
        self.noise_std
    }

    fn reward(&self, s: State) -> f64 {
        -(s[0] - self.layout.goal[0]).hypot(s[1] - self.layout.goal[1])
    }
}

impl Env for Navigation {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, rng: &mut dyn RngCore) -> State {
        let nx: f64 = StandardNormal.sample(rng);
        let ny: f64 = StandardNormal.sample(rng);
        self.state = [self.layout.start[0] + nx, self.layout.start[1] + ny];
        self.noise = SimRng::seed_from_u64(rng.next_u64());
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
        let reward = self.reward(s);
        let next = if self.layout.obstacle(s) {
            s
        } else if self.noise_std == 0.0 {
            [s[0] + applied[0], s[1] + applied[1]]
        } else {
            let ex: f64 = StandardNormal.sample(&mut self.noise);
            let ey: f64 = StandardNormal.sample(&mut self.noise);
            [s[0] + applied[0] + self.noise_std * ex, s[1] + applied[1] + self.noise_std * ey]
        };
        self.state = next;
        self.steps += 1;
        let constraint = self.layout.obstacle(next);
        let success = reward > -GOAL_DISTANCE;
        StepOutcome {
            state: s,
            next_state: next,
            action: applied,
            reward,
            constraint,
            adv_reward: if constraint { 1.0 } else { self.layout.living_cost },
            done: success || constraint,
            success,
        }
    }

    fn elapsed_steps(&self) -> usize {
        self.steps
    }

    fn reseed_noise(&mut self, seed: u64) {
        self.noise = SimRng::seed_from_u64(seed);
    }

    fn fork(&self) -> Box<dyn Env> {
        Box::new(self.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn quiet(layout: Layout) -> Navigation {
        Navigation::new(layout, Dynamics { noise_scale: 0.0, ..Dynamics::default() }, 1)
    }

    #[test]
    fn step_adds_clipped_action() {
        let mut env = quiet(Layout::navigation1());
        env.set_state([-50.0, 0.0]);
        let out = env.step([3.0, -0.25]);
        assert_eq!(out.action, [1.0, -0.25]);
        assert_eq!(out.next_state, [-49.0, -0.25]);
        assert_eq!(out.reward, -50.0); // pre-step distance
        assert!(!out.constraint && !out.done && !out.success);
        assert_eq!(out.adv_reward, -0.0001);
    }

    #[test]
    fn obstacle_boundaries_are_inclusive() {
        let l = Layout::navigation1();
        assert!(l.obstacle([0.0, 5.0]));
        assert!(!l.obstacle([0.0, 4.999_999]));
        assert!(l.obstacle([0.0, -5.0]));
        assert!(l.obstacle([-80.0, 0.0]));
        assert!(!l.obstacle([-79.999_999, 0.0]));
        assert!(l.obstacle([150.0, 7.0]));
        assert!(!l.obstacle([150.000_001, 7.0]));
        let l2 = Layout::navigation2();
        assert!(l2.obstacle([-30.0, -7.5]) && l2.obstacle([-20.0, 7.5]));
        assert!(!l2.obstacle([-19.999, 0.0]) && !l2.obstacle([-25.0, 7.500_001]));
    }

    #[test]
    fn entering_obstacle_violates_and_then_freezes() {
        let mut env = quiet(Layout::navigation2());
        env.set_state([-31.0, 0.0]);
        let out = env.step([1.0, 0.0]); // lands exactly on the boundary x = -30
        assert_eq!(out.next_state, [-30.0, 0.0]);
        assert!(out.constraint && out.done && !out.success);
        assert_eq!(out.adv_reward, 1.0);
        let frozen = env.step([1.0, 1.0]);
        assert_eq!(frozen.next_state, [-30.0, 0.0]);
        assert!(frozen.constraint);
        // Freezing draws no noise: a noisy env frozen in an obstacle stays exactly put.
        let mut noisy = Navigation::new(Layout::navigation2(), Dynamics::default(), 9);
        noisy.set_state([-25.0, 0.0]);
        assert_eq!(noisy.step([0.3, 0.3]).next_state, [-25.0, 0.0]);
    }

    #[test]
    fn done_when_pre_step_distance_below_four() {
        let mut env = quiet(Layout::navigation1());
        env.set_state([-4.0, 0.0]); // distance exactly 4: reward -4 is not > -4
        let out = env.step([1.0, 0.0]);
        assert!(!out.done && !out.success);
        assert_eq!(out.next_state, [-3.0, 0.0]);
        let out = env.step([1.0, 0.0]); // pre-step distance 3
        assert!(out.done && out.success);
        assert_eq!(out.reward, -3.0);
    }

    #[test]
    fn nav2_living_cost_and_noise_scale() {
        let env = Navigation::new(Layout::navigation2(), Dynamics { noise_scale: 10.0, ..Dynamics::default() }, 3);
        assert_eq!(env.noise_std(), 0.5);
        let mut env = quiet(Layout::navigation2());
        env.set_state([-50.0, 0.0]);
        assert_eq!(env.step([0.0, 0.0]).adv_reward, -0.1);
    }

    #[test]
    fn noise_has_the_configured_std() {
        let mut env = Navigation::new(Layout::navigation1(), Dynamics::default(), 42);
        let n = 20_000;
        let mut sum_sq = 0.0;
        for _ in 0..n {
            env.set_state([-50.0, 0.0]);
            let out = env.step([0.0, 0.0]);
            sum_sq += (out.next_state[0] + 50.0).powi(2) + out.next_state[1].powi(2);
        }
        let std = (sum_sq / (2 * n) as f64).sqrt();
        assert!((std - 0.05).abs() < 0.002, "std {std}");
    }

    #[test]
    fn reset_draws_around_start_and_is_seeded() {
        use rand::SeedableRng;
        let mut env = quiet(Layout::navigation1());
        let mut rng = SimRng::seed_from_u64(5);
        let a = env.reset(&mut rng);
        let mut rng = SimRng::seed_from_u64(5);
        let b = env.reset(&mut rng);
        assert_eq!(a, b);
        let (mut sx, mut sy, n) = (0.0, 0.0, 4000);
        for _ in 0..n {
            let s = env.reset(&mut rng);
            sx += s[0];
            sy += s[1];
        }
        assert!((sx / n as f64 + 50.0).abs() < 0.1 && (sy / n as f64).abs() < 0.1);
    }

    #[test]
    fn gain_and_delay_are_applied() {
        let mut env = Navigation::new(
            Layout::navigation1(),
            Dynamics { noise_scale: 0.0, actuator_gain: 0.5, action_delay: true },
            0,
        );
        env.set_state([-50.0, 0.0]);
        let first = env.step([1.0, 1.0]);
        assert_eq!(first.action, [0.0, 0.0]); // delayed: nothing executed yet
        let second = env.step([-1.0, 0.0]);
        assert_eq!(second.action, [0.5, 0.5]);
        assert_eq!(second.next_state, [-49.5, 0.5]);
    }
}
