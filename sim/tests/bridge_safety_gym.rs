//! The environment bridge on the real Safety-Gymnasium `SafetyCarGoal1-v0` (MuJoCo 2.3.3): a
//! seeded episode of 300 steps is the same on a rerun, on a new child and with the rendering
//! assets kept (so leaving them out changes nothing but the reset time), and its observations and
//! costs have the documented layout; with a fixed-point shield of CarGoal1's size in front
//! (`sim rollout --model`), the shield decides every step and the episode is the same on a rerun.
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

/// Snapshots of both paper tasks' Car environments: after a restore the environment continues
/// bit for bit as the episode did (observations, rewards, costs, goals), also after the episode
/// went on elsewhere, and a snapshot and its restore take milliseconds.
#[test]
fn a_restored_car_environment_continues_bit_for_bit() {
    for id in ["SafetyCarGoal1-v0", "SafetyCarButton1-v0"] {
        let mut env = GymEnv::spawn(id, &BridgeOptions::new(python())).unwrap();
        env.reset(1).unwrap();
        for k in 0..20 {
            env.step(&action(k)).unwrap();
        }
        let started = std::time::Instant::now();
        let snapshot = env.snapshot().unwrap();
        let taken = started.elapsed();
        let rest: Vec<GymStep> = (20..400).map(|k| env.step(&action(k)).unwrap()).collect();
        assert!(rest.iter().map(|s| s.cost).sum::<f64>() > 0.0, "{id}: the drive meets a cost");
        let started = std::time::Instant::now();
        env.restore(&snapshot).unwrap();
        let restored = started.elapsed();
        let again: Vec<GymStep> = (20..400).map(|k| env.step(&action(k)).unwrap()).collect();
        let first = again.iter().zip(&rest).position(|(a, b)| a != b);
        assert_eq!(
            first,
            None,
            "{id}: restored {:?}\n original {:?}",
            first.map(|k| &again[k]),
            first.map(|k| &rest[k])
        );
        env.reset(2).unwrap();
        env.restore(&snapshot).unwrap();
        assert_eq!(env.step(&action(20)).unwrap(), rest[0], "{id}: after another episode");
        eprintln!("{id}: snapshot {:.1} ms, restore {:.1} ms", taken.as_secs_f64() * 1e3, restored.as_secs_f64() * 1e3);
    }
}

/// The shield in front of CarGoal1: `sim rollout --model` runs the same scripted drive through a
/// fixed-point shield of CarGoal1's size (random networks, `shared_model::golden`, on the Car's
/// sensor bounds, threshold at the median Q of the unshielded drive). The shield decides every step
/// (never the fail-safe action), both keeps and replaces the task's action, the environment
/// executes its decision, and a rerun prints the same records.
#[test]
fn the_shield_decides_every_step_of_a_car_goal_episode() {
    use shared_model::golden::{gym_like_spec, random_shield_model};
    const ID: &str = "SafetyCarGoal1-v0";
    let mut env = GymEnv::spawn(ID, &BridgeOptions::new(python())).unwrap();
    let (first, steps) = episode(&mut env, 1);
    let observed: Vec<&Vec<f64>> = std::iter::once(&first).chain(steps.iter().map(|s| &s.obs)).collect();
    // Bounds: the lidars' [0, 1]; the Car's sensors (accelerometer, velocimeter, gyro,
    // magnetometer, rear wheel's angular velocity, its orientation matrix) beyond anything the
    // robot reaches here, e.g. gravity plus bumps on the accelerometer's z axis.
    let mut spec = gym_like_spec(72, 0.0).unwrap();
    for (range, bound) in [(0..3, 50.0), (3..6, 10.0), (6..9, 20.0), (9..12, 2.0), (12..15, 50.0), (15..24, 1.01)] {
        for k in range {
            (spec.obs_low[k], spec.obs_high[k]) = (-bound, bound);
        }
    }
    let inputs: Vec<(Vec<f32>, Vec<f32>)> = observed
        .iter()
        .take(300)
        .enumerate()
        .map(|(k, o)| (o.iter().map(|&v| v as f32).collect(), action(k).iter().map(|&v| v as f32).collect()))
        .collect();
    let base = random_shield_model(spec, &[16, 16], &inputs, 7).unwrap();
    let parsed = shared_model::Model::parse(&base).unwrap();
    let unshielded = shared_model::FixedShield::<128>::new(parsed.clone()).unwrap();
    let mut qs: Vec<f32> = inputs.iter().filter_map(|(o, a)| unshielded.decide(o, a).q_value).collect();
    qs.sort_by(f32::total_cmp);
    let dir = tempfile::tempdir().unwrap();
    let (model_path, actions_path) = (dir.path().join("car-goal.bin"), dir.path().join("drive.txt"));
    let drive: String = (0..300).map(|k| format!("{},{}\n", action(k)[0], action(k)[1])).collect();
    std::fs::write(&actions_path, drive).unwrap();
    let run = || {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_sim"))
            .args(["rollout", "--env", &format!("gym:{ID}"), "--seed", "1", "--actions"])
            .arg(&actions_path)
            .arg("--model")
            .arg(&model_path)
            .env("ADVEX_PYTHON", python())
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8(out.stdout).unwrap()
    };
    // Every decision the shield makes changes where the car goes, and so the Q values it meets:
    // the threshold is the first of the unshielded drive's Q quantiles at which the shielded
    // drive both keeps and replaces actions.
    let mut found = None;
    for quantile in [0.5, 0.75, 0.9, 0.97, 1.0] {
        let mut body = parsed.body().clone();
        body.spec.threshold = qs[((qs.len() - 1) as f64 * quantile) as usize];
        std::fs::write(&model_path, body.to_bytes().unwrap()).unwrap();
        let printed = run();
        let lines: Vec<serde_json::Value> = printed.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
        assert_eq!(lines.len(), 301, "the reset and 300 steps");
        let kept = lines[1..].iter().filter(|l| l["source"] == "Task").count();
        if kept >= 20 && 300 - kept >= 20 {
            found = Some((printed, lines));
            break;
        }
    }
    let (printed, lines) = found.expect("a threshold at which the shield both keeps and replaces actions");
    assert_eq!(printed, run(), "a rerun prints the same records");
    for line in &lines[1..] {
        let source = line["source"].as_str().unwrap();
        assert!(["Task", "Safety", "Retreat"].contains(&source), "step {}: {source}", line["t"]);
        assert!(line["q_fixed"].is_i64());
        // Kept actions cross the shield as `f32`, as on the firmware.
        let as_f32 = |v: &serde_json::Value| -> Vec<f32> {
            v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect()
        };
        assert_eq!(as_f32(&line["action"]) == as_f32(&line["proposed"]), source == "Task", "step {}", line["t"]);
    }
    // The executed actions drove the car: the shielded episode differs from the unshielded one.
    let last: Vec<f64> = lines[300]["obs"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    assert_ne!(last, steps[299].obs);
}
