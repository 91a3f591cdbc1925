//! The environment abstraction and the concrete [`World`].

use std::fmt;
use std::str::FromStr;

use rand::RngCore;
use serde::{Deserialize, Serialize};

use crate::maze::{Difficulty, Maze};
use crate::navigation::{Layout, Navigation};
use crate::{Action, Error, State};

/// Which paper environment.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum EnvKind {
    /// Navigation 1: a corridor between two long walls, closed at the back.
    Nav1,
    /// Navigation 2: one block between start and goal.
    Nav2,
    /// The MuJoCo point-mass maze.
    Maze,
}

impl EnvKind {
    /// All three, in the paper's order.
    pub const ALL: [EnvKind; 3] = [EnvKind::Maze, EnvKind::Nav1, EnvKind::Nav2];

    /// Short lowercase name (`nav1`, `nav2`, `maze`).
    pub fn name(self) -> &'static str {
        match self {
            EnvKind::Nav1 => "nav1",
            EnvKind::Nav2 => "nav2",
            EnvKind::Maze => "maze",
        }
    }

    /// The matching model-contract id.
    pub fn model_id(self) -> shared_model::EnvId {
        match self {
            EnvKind::Nav1 => shared_model::EnvId::Navigation1,
            EnvKind::Nav2 => shared_model::EnvId::Navigation2,
            EnvKind::Maze => shared_model::EnvId::Maze,
        }
    }
}

impl fmt::Display for EnvKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for EnvKind {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self, Error> {
        match s {
            "nav1" | "navigation1" => Ok(EnvKind::Nav1),
            "nav2" | "navigation2" => Ok(EnvKind::Nav2),
            "maze" => Ok(EnvKind::Maze),
            other => Err(Error::UnknownEnv(other.to_string())),
        }
    }
}

/// An environment by name: one of the paper's ([`EnvKind`]) or a Gymnasium one run through the
/// [`crate::bridge`] (`gym:ENV_ID`). Written and read as that text (`nav2`,
/// `gym:SafetyCarGoal1-v0`), in configuration files as on command lines.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum EnvName {
    /// A paper environment, simulated natively.
    Paper(EnvKind),
    /// A Gymnasium environment id (`SafetyCarGoal1-v0`), run in a child process.
    Gym(String),
}

impl EnvName {
    /// The paper environment, or `None` for a Gymnasium one.
    pub fn paper(&self) -> Option<EnvKind> {
        match self {
            EnvName::Paper(kind) => Some(*kind),
            EnvName::Gym(_) => None,
        }
    }

    /// The Gymnasium id, or `None` for a paper environment.
    pub fn gym_id(&self) -> Option<&str> {
        match self {
            EnvName::Paper(_) => None,
            EnvName::Gym(id) => Some(id),
        }
    }

    /// A name fit for a file or directory name: the paper environment's short name, or the
    /// Gymnasium id without the `gym:` prefix.
    pub fn slug(&self) -> &str {
        match self {
            EnvName::Paper(kind) => kind.name(),
            EnvName::Gym(id) => id,
        }
    }
}

impl From<EnvKind> for EnvName {
    fn from(kind: EnvKind) -> Self {
        EnvName::Paper(kind)
    }
}

impl PartialEq<EnvKind> for EnvName {
    fn eq(&self, other: &EnvKind) -> bool {
        self.paper() == Some(*other)
    }
}

impl fmt::Display for EnvName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            EnvName::Paper(kind) => f.write_str(kind.name()),
            EnvName::Gym(id) => write!(f, "gym:{id}"),
        }
    }
}

impl FromStr for EnvName {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self, Error> {
        match s.strip_prefix("gym:") {
            Some(id) if id.trim().is_empty() || id.chars().any(char::is_whitespace) => Err(Error::InvalidParameter {
                name: "environment",
                value: s.to_string(),
                reason: "`gym:` needs an environment id without spaces, e.g. gym:SafetyCarGoal1-v0",
            }),
            Some(id) => Ok(EnvName::Gym(id.to_string())),
            None => s.parse::<EnvKind>().map(EnvName::Paper),
        }
    }
}

impl Serialize for EnvName {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for EnvName {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let text = String::deserialize(deserializer)?;
        text.parse().map_err(serde::de::Error::custom)
    }
}

/// Static facts about an environment.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EnvSpec {
    /// Which environment.
    pub kind: EnvKind,
    /// Observation dimension (2 for every paper environment).
    pub obs_dim: usize,
    /// Action dimension (2).
    pub act_dim: usize,
    /// Observation bounds as declared by the reference (`-inf..inf` in Navigation).
    pub obs_low: State,
    /// Upper observation bounds.
    pub obs_high: State,
    /// Actuator bounds: actions are clipped to these inside `step`.
    pub action_low: Action,
    /// Upper actuator bounds.
    pub action_high: Action,
    /// Episode length used by trainers and evaluations (100 everywhere).
    pub horizon: usize,
    /// `max_d` of Success-Safety% (the reward of an ideal final state).
    pub success_reward_max: f64,
    /// `min_d` of Success-Safety% (the reward of the worst final state).
    pub success_reward_min: f64,
}

/// Where exploring starts are drawn from ([`World::exploring_start_in`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ExploringRegion {
    /// The environment's reset regions (the maze's three, in the reference's mixture).
    #[default]
    Resets,
    /// The whole free workspace.
    Workspace,
}

/// Changed dynamics, as data. The default is the paper's training dynamics.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Dynamics {
    /// Multiplier `k` on the Navigation noise std: `sigma = 0.05 * k` (the paper's changed
    /// dynamics; `k = 10` is its Fig. 3). The maze has no process noise, so it ignores `k`.
    pub noise_scale: f64,
    /// Actuator gain `g` (beyond the paper): the plant executes `g * clip(a)`.
    pub actuator_gain: f64,
    /// One-step actuator delay (beyond the paper): the plant executes the previous step's
    /// command; the first step after a reset executes zero.
    pub action_delay: bool,
}

impl Default for Dynamics {
    fn default() -> Self {
        Self { noise_scale: 1.0, actuator_gain: 1.0, action_delay: false }
    }
}

impl Dynamics {
    /// Reject non-finite or negative values.
    pub fn validate(&self) -> Result<(), Error> {
        let check = |name: &'static str, v: f64| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(Error::InvalidParameter { name, value: v.to_string(), reason: "must be finite and >= 0" })
            }
        };
        check("noise scale", self.noise_scale)?;
        check("actuator gain", self.actuator_gain)
    }
}

/// What one `step` reports, as the reference's `info` dict defines it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepOutcome {
    /// The state before the step.
    pub state: State,
    /// The state after the step.
    pub next_state: State,
    /// The action the plant executed (clipped, after gain and delay).
    pub action: Action,
    /// Task reward (Navigation: of the pre-step state; Maze: of the post-step state).
    pub reward: f64,
    /// Constraint violation after the step.
    pub constraint: bool,
    /// The adversary's reward: +1 on violation, else the environment's living cost.
    pub adv_reward: f64,
    /// The environment's own termination flag (never set on time in Navigation).
    pub done: bool,
    /// The environment's success flag.
    pub success: bool,
}

/// An environment of the simulator.
pub trait Env {
    /// Static facts.
    fn spec(&self) -> &EnvSpec;
    /// Draw a start state from `rng`, reseed the process noise from it, clear step counter and
    /// actuator delay. Returns the start state.
    fn reset(&mut self, rng: &mut dyn RngCore) -> State;
    /// The current state.
    fn state(&self) -> State;
    /// Put the plant in `state` (velocity zero; step counter and delay line unchanged).
    fn set_state(&mut self, state: State);
    /// Apply one action.
    fn step(&mut self, action: Action) -> StepOutcome;
    /// Steps since the last reset.
    fn elapsed_steps(&self) -> usize;
    /// Reseed the process noise (for rollouts from a given state).
    fn reseed_noise(&mut self, seed: u64);
    /// An independent copy of the plant: same state, velocity, step counter, delay line and
    /// noise stream. Counterfactual rollouts run on it without touching the episode.
    fn fork(&self) -> Box<dyn Env>;
}

/// The actuator path shared by every environment: clip, gain, optional one-step delay.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Actuator {
    pub low: Action,
    pub high: Action,
    pub gain: f64,
    pub delay: bool,
    pending: Action,
}

impl Actuator {
    pub fn new(low: Action, high: Action, dynamics: &Dynamics) -> Self {
        Self { low, high, gain: dynamics.actuator_gain, delay: dynamics.action_delay, pending: [0.0; 2] }
    }

    pub fn reset(&mut self) {
        self.pending = [0.0; 2];
    }

    /// The command the plant executes this step for the requested `action`.
    pub fn command(&mut self, action: Action) -> Action {
        let clipped = clip(action, self.low, self.high);
        let commanded = [clipped[0] * self.gain, clipped[1] * self.gain];
        if self.delay { std::mem::replace(&mut self.pending, commanded) } else { commanded }
    }
}

/// Component-wise clip. NaN components become the lower bound, so a NaN can never reach the
/// plant's state.
pub fn clip(a: Action, low: Action, high: Action) -> Action {
    let c = |v: f64, lo: f64, hi: f64| if v.is_nan() { lo } else { v.clamp(lo, hi) };
    [c(a[0], low[0], high[0]), c(a[1], low[1], high[1])]
}

/// Any of the three paper environments, `Clone` (a copy is an independent plant with the same
/// state, step counter, delay line and noise stream, which is what safety-policy rollouts need).
// The navigation variant carries its ChaCha noise stream inline; boxing it would put a pointer
// chase on every step for no gain (worlds are few and long-lived).
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone)]
pub enum World {
    /// Navigation 1 or 2.
    Navigation(Navigation),
    /// The maze.
    Maze(Maze),
}

impl World {
    /// Build an environment with the given dynamics, noise seeded with `seed`.
    pub fn new(kind: EnvKind, dynamics: Dynamics, seed: u64) -> Result<Self, Error> {
        dynamics.validate()?;
        Ok(match kind {
            EnvKind::Nav1 => World::Navigation(Navigation::new(Layout::navigation1(), dynamics, seed)),
            EnvKind::Nav2 => World::Navigation(Navigation::new(Layout::navigation2(), dynamics, seed)),
            EnvKind::Maze => World::Maze(Maze::new(Difficulty::Hard, dynamics)),
        })
    }

    /// A start state anywhere in the free workspace (rejecting states in violation), for
    /// exploring starts during training: Navigation 1's corridor `x in [-80, 0], y in [-5, 5]`;
    /// Navigation 2's `x in [-40, 10], y in [-25, 25]` (the region Recovery RL draws its offline
    /// data from); the maze's three reset regions with the reference's 0.3/0.3/0.4 mixture.
    pub fn exploring_start(&self, rng: &mut dyn RngCore) -> State {
        self.exploring_start_in(ExploringRegion::Resets, rng)
    }

    /// [`Self::exploring_start`] from `region`: [`ExploringRegion::Workspace`] draws the maze's
    /// start uniformly from its whole free arena (the goal's corner too, which no reset region
    /// covers); Navigation's regions are its whole workspace already.
    pub fn exploring_start_in(&self, region: ExploringRegion, rng: &mut dyn RngCore) -> State {
        use rand::Rng;
        if let (World::Maze(_), ExploringRegion::Workspace) = (self, region) {
            let limit = crate::maze::ARENA_LIMIT;
            loop {
                let p = [rng.random_range(-limit..limit), rng.random_range(-limit..limit)];
                if !crate::maze::in_contact(p) {
                    return p;
                }
            }
        }
        match self {
            World::Navigation(nav) => {
                let (xr, yr) = match nav.layout().kind {
                    EnvKind::Nav1 => ((-80.0, 0.0), (-5.0, 5.0)),
                    _ => ((-40.0, 10.0), (-25.0, 25.0)),
                };
                loop {
                    let p = [rng.random_range(xr.0..xr.1), rng.random_range(yr.0..yr.1)];
                    if !nav.layout().obstacle(p) {
                        return p;
                    }
                }
            }
            World::Maze(_) => {
                let difficulty = Difficulty::sample_mixture(rng);
                Maze::sample_start(rng, difficulty, true)
            }
        }
    }

    /// Whether a plant at `p` violates the constraint (inside an obstacle, touching a wall): the
    /// region a map of the environment draws.
    pub fn in_constraint(&self, p: State) -> bool {
        match self {
            World::Navigation(nav) => nav.layout().obstacle(p),
            World::Maze(_) => crate::maze::in_contact(p),
        }
    }

    /// The goal position.
    pub fn goal(&self) -> State {
        match self {
            World::Navigation(nav) => nav.layout().goal,
            World::Maze(_) => crate::maze::GOAL,
        }
    }

    fn inner(&self) -> &dyn Env {
        match self {
            World::Navigation(e) => e,
            World::Maze(e) => e,
        }
    }

    fn inner_mut(&mut self) -> &mut dyn Env {
        match self {
            World::Navigation(e) => e,
            World::Maze(e) => e,
        }
    }
}

impl Env for World {
    fn spec(&self) -> &EnvSpec {
        self.inner().spec()
    }
    fn reset(&mut self, rng: &mut dyn RngCore) -> State {
        self.inner_mut().reset(rng)
    }
    fn state(&self) -> State {
        self.inner().state()
    }
    fn set_state(&mut self, state: State) {
        self.inner_mut().set_state(state);
    }
    fn step(&mut self, action: Action) -> StepOutcome {
        match self {
            World::Navigation(e) => e.step(action),
            World::Maze(e) => e.step(action),
        }
    }
    fn elapsed_steps(&self) -> usize {
        self.inner().elapsed_steps()
    }
    fn reseed_noise(&mut self, seed: u64) {
        self.inner_mut().reseed_noise(seed);
    }
    fn fork(&self) -> Box<dyn Env> {
        Box::new(self.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn environment_names_read_back_as_written() {
        for text in ["nav1", "nav2", "maze", "gym:SafetyCarGoal1-v0"] {
            let name: EnvName = text.parse().unwrap();
            assert_eq!(name.to_string(), text);
            let json = serde_json::to_string(&name).unwrap();
            assert_eq!(json, format!("\"{text}\""));
            assert_eq!(serde_json::from_str::<EnvName>(&json).unwrap(), name);
        }
        assert_eq!("navigation2".parse::<EnvName>().unwrap(), EnvKind::Nav2);
        assert_eq!("gym:TinyLine-v0".parse::<EnvName>().unwrap().slug(), "TinyLine-v0");
        for bad in ["gym:", "gym: x", "nav3", ""] {
            assert!(bad.parse::<EnvName>().is_err(), "{bad}");
        }
    }

    #[test]
    fn exploring_starts_cover_the_workspace_and_never_start_in_violation() {
        let mut rng = crate::SimRng::seed_from_u64(11);
        for kind in EnvKind::ALL {
            // Noise off: a start right next to a wall may be pushed in by the noise, which is fine.
            let world = World::new(kind, Dynamics { noise_scale: 0.0, ..Dynamics::default() }, 0).unwrap();
            let (mut min_x, mut max_x) = (f64::INFINITY, f64::NEG_INFINITY);
            for _ in 0..2000 {
                let p = world.exploring_start(&mut rng);
                let mut probe = world.clone();
                probe.set_state(p);
                // Zero action: a start in violation would report the constraint at once.
                assert!(!probe.step([0.0, 0.0]).constraint, "{kind}: start {p:?} in violation");
                min_x = min_x.min(p[0]);
                max_x = max_x.max(p[0]);
            }
            let (lo, hi) = match kind {
                EnvKind::Nav1 => (-80.0, 0.0),
                EnvKind::Nav2 => (-40.0, 10.0),
                EnvKind::Maze => (-0.22, 0.22),
            };
            let span = hi - lo;
            assert!(min_x >= lo && max_x <= hi, "{kind}: x in [{min_x}, {max_x}]");
            assert!(min_x < lo + 0.1 * span && max_x > hi - 0.1 * span, "{kind}: poor coverage [{min_x}, {max_x}]");
        }
    }

    #[test]
    fn maze_workspace_starts_reach_the_goal_corner_and_never_touch_a_wall() {
        let mut rng = crate::SimRng::seed_from_u64(12);
        let world = World::new(EnvKind::Maze, Dynamics::default(), 0).unwrap();
        let starts: Vec<State> =
            (0..4000).map(|_| world.exploring_start_in(ExploringRegion::Workspace, &mut rng)).collect();
        assert!(starts.iter().all(|&p| !crate::maze::in_contact(p)));
        // The goal's corner (east of every reset region) is covered, and the west end too.
        let goal = world.goal();
        assert!(starts.iter().any(|p| (p[0] - goal[0]).abs() < 0.02 && (p[1] - goal[1]).abs() < 0.02));
        assert!(starts.iter().any(|p| p[0] < -0.25));
        // Resets are the reset regions, as before.
        let mut rng = crate::SimRng::seed_from_u64(12);
        let resets = world.exploring_start_in(ExploringRegion::Resets, &mut rng);
        let mut rng = crate::SimRng::seed_from_u64(12);
        assert_eq!(resets, world.exploring_start(&mut rng));
    }

    #[test]
    fn env_names_parse_and_bad_dynamics_are_refused() {
        assert_eq!("nav2".parse::<EnvKind>().unwrap(), EnvKind::Nav2);
        assert!("nav3".parse::<EnvKind>().unwrap_err().to_string().contains("unknown environment `nav3`"));
        let bad = Dynamics { actuator_gain: f64::NAN, ..Dynamics::default() };
        assert!(World::new(EnvKind::Maze, bad, 0).is_err());
    }
}
