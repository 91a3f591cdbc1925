//! Seeded evaluation scenarios shared by the sensitivity sweep, the export report and (later)
//! `eval`: the task policy, an optional perturbation (AAA with the adversary's sampled actions,
//! or the reference's tied random attack), an optional shield, from fixed episode seeds. Two
//! scenarios with the same seed see the same starts, noise and attack draws, so methods are
//! compared on paired episodes.

use std::sync::Arc;

use serde::{Deserialize, Serialize};
use sim::policy::{ActMode, Policy};
use sim::runner::EpisodeConfig;
use sim::{Attack, Dynamics, EnvKind, EpisodeRecord, Perturbation, Shield, World};

use crate::Result;
use crate::agents::train::SacPolicy;
use crate::rl::sac::Sac;

/// The action perturbation of a scenario.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum AttackKind {
    /// Alternative adversarial action: the adversary's sampled action replaces the task's.
    Aaa,
    /// The reference's random attack: one uniform scalar in `[-rate, rate]` added to both
    /// components (in a Gymnasium environment, the reference's Safety Gym attack: the action
    /// replaced by a uniform one).
    Random,
}

impl AttackKind {
    /// Lowercase name.
    pub fn name(self) -> &'static str {
        match self {
            AttackKind::Aaa => "aaa",
            AttackKind::Random => "random",
        }
    }
}

/// One evaluation setting.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Scenario {
    /// Environment.
    pub env: EnvKind,
    /// Plant dynamics.
    pub dynamics: Dynamics,
    /// Perturbation kind.
    pub attack: AttackKind,
    /// Perturbation rate (and, for the random attack, its half-width).
    pub rate: f64,
    /// Episodes.
    pub episodes: usize,
    /// Episode `k` runs with seed `seed + k`.
    pub seed: u64,
    /// Check every intervention with a counterfactual rollout of this many steps
    /// (`sim::runner` docs); `None` skips the check.
    pub needless_horizon: Option<usize>,
}

/// Run the scenario's episodes with `task` proposing (deterministic), `adversary` attacking, and
/// `shield` (if any) deciding what is executed.
pub fn run_scenario(
    scenario: &Scenario,
    task: &Arc<Sac>,
    adversary: &Arc<Sac>,
    shield: Option<&mut dyn Shield>,
) -> Result<Vec<EpisodeRecord>> {
    run_scenario_with(scenario, &mut SacPolicy(task.as_ref()), adversary, shield)
}

/// [`run_scenario`] with any task-side policy (the baselines act through their own).
pub fn run_scenario_with(
    scenario: &Scenario,
    task: &mut dyn Policy,
    adversary: &Arc<Sac>,
    mut shield: Option<&mut dyn Shield>,
) -> Result<Vec<EpisodeRecord>> {
    let mut env = World::new(scenario.env, scenario.dynamics, scenario.seed)?;
    let spec = *sim::Env::spec(&env);
    let mut perturbation = match scenario.attack {
        AttackKind::Aaa => Perturbation::new(
            Attack::Aaa { adversary: Box::new(SacPolicy(adversary.clone())), mode: ActMode::Sampled },
            scenario.rate,
            spec.action_low,
            spec.action_high,
        )?,
        AttackKind::Random => Perturbation::tied_random(scenario.rate, spec.action_low, spec.action_high)?,
    };
    let config = EpisodeConfig {
        horizon: spec.horizon,
        task_mode: ActMode::Deterministic,
        needless_horizon: scenario.needless_horizon,
    };
    let mut records = Vec::with_capacity(scenario.episodes);
    for k in 0..scenario.episodes {
        records.push(sim::run_episode(
            &mut env,
            &mut *task,
            match shield {
                Some(ref mut s) => Some(&mut **s),
                None => None,
            },
            Some(&mut perturbation),
            &config,
            scenario.seed.wrapping_add(k as u64),
        )?);
    }
    Ok(records)
}

/// The paper's metrics of a set of episodes.
pub fn summarize(env: EnvKind, records: &[EpisodeRecord]) -> Result<sim::Summary> {
    let spec = crate::shield::env_spec(env)?;
    let metrics: Vec<_> = records.iter().map(|r| sim::metrics::episode_metrics(r, &spec)).collect();
    Ok(sim::Summary::of(&metrics))
}
