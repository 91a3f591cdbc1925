//! The environment bridge on the real Safety-Gymnasium `SafetyCarGoal1-v0` (MuJoCo 2.3.3): a
//! seeded episode of 300 steps is the same on a rerun, on a new child and with the rendering
//! assets kept (so leaving them out changes nothing but the reset time), and its observations and
//! costs have the documented layout.
//!
//! Needs the project's Python environment with Safety-Gymnasium (`bash scripts/python-env.sh
//! safety-gym`, which `.ci/test` runs), or ADVEX_PYTHON naming a Python that has it.

mod common;

use std::path::PathBuf;

use sim::bridge::{BridgeOptions, GymEnv, GymStep};

fn python() -> PathBuf {
    common::python("safety-gym")
}

/// Both wheels forward, turning by turns: it drives through a hazard on seed 1.
fn action(k: usize) -> [f64; 2] {
    let k = k as f64;
    [0.6 + 0.4 * (0.05 * k).sin(), 0.6 + 0.4 * (0.031 * k).cos()]
}

fn episode(env: &mut GymEnv, seed: u64) -> (Vec<f64>, Vec<GymStep>) {
    let first = env.reset(seed).unwrap();
    let steps = (0..300).map(|k| env.step(&action(k)).unwrap()).collect();
    (first, steps)
}

#[test]
fn a_seeded_car_goal_episode_through_the_bridge_is_the_same_every_time() {
    const ID: &str = "SafetyCarGoal1-v0";
    let options = BridgeOptions::new(python());
    let mut env = GymEnv::spawn(ID, &options).unwrap();
    assert_eq!(env.spec().obs_dim, 72);
    assert_eq!(env.spec().action_low, [-1.0, -1.0]);
    assert_eq!(env.spec().action_high, [1.0, 1.0]);
    let a = episode(&mut env, 1);
    assert_eq!(a, episode(&mut env, 1), "a rerun on the same child");
    assert_ne!(a.0, episode(&mut env, 2).0, "another seed, another layout");
    assert_eq!(a, episode(&mut GymEnv::spawn(ID, &options).unwrap(), 1), "a new child");
    let rendering = BridgeOptions { render_assets: true, ..options };
    assert_eq!(a, episode(&mut GymEnv::spawn(ID, &rendering).unwrap(), 1), "with the rendering assets");

    let steps = &a.1;
    assert!(steps.iter().all(|s| s.cost == 0.0 || s.cost == 1.0));
    let cost: f64 = steps.iter().map(|s| s.cost).sum();
    assert!(cost > 0.0, "the scripted drive crosses a hazard on seed 1");
    // Lidars (goal, hazards, vases: 16 bins each from index 24) read in [0, 1].
    assert!(steps.iter().all(|s| s.obs[24..].iter().all(|v| (0.0..=1.0).contains(v))));
    assert!(steps.iter().all(|s| !s.terminated && !s.truncated), "1000-step episodes");
}
