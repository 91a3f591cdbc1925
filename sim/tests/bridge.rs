//! The environment bridge on tiny Gymnasium environments written for this test
//! (`tests/gym/tiny_env.py`): an episode is a function of its seed and actions, the shapes and
//! the cost come through, and every way a child can misbehave ends in an error that names the
//! environment and the step, without a hang.
//!
//! Needs the project's Python environment with Gymnasium (`bash scripts/python-env.sh gym`, which
//! `.ci/test` runs), or ADVEX_PYTHON naming a Python that has it.

use std::io::Write;
mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use sim::bridge::{BridgeOptions, GymEnv, GymStep};

fn python() -> PathBuf {
    common::python("gym")
}

fn tiny_env() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/gym/tiny_env.py")
}

fn options() -> BridgeOptions {
    BridgeOptions { imports: vec![tiny_env()], timeout: Duration::from_secs(30), ..BridgeOptions::new(python()) }
}

fn episode(env: &mut GymEnv, seed: u64, actions: &[f64]) -> (Vec<f64>, Vec<GymStep>) {
    let first = env.reset(seed).unwrap();
    let mut steps = Vec::new();
    for &a in actions {
        let step = env.step(&[a]).unwrap();
        let end = step.terminated || step.truncated;
        steps.push(step);
        if end {
            break;
        }
    }
    (first, steps)
}

#[test]
fn an_episode_through_the_bridge_is_a_function_of_its_seed_and_actions() {
    let mut env = GymEnv::spawn("TinyLine-v0", &options()).unwrap();
    assert_eq!(env.spec().obs_dim, 3);
    assert_eq!((env.spec().action_low.as_slice(), env.spec().action_high.as_slice()), (&[-1.0][..], &[1.0][..]));
    let push: Vec<f64> = (0..60).map(|k| if k < 30 { 1.0 } else { -0.5 }).collect();
    let a = episode(&mut env, 5, &push);
    let again = episode(&mut env, 5, &push);
    let fresh = episode(&mut GymEnv::spawn("TinyLine-v0", &options()).unwrap(), 5, &push);
    assert_eq!(a, again, "the same seed and actions on the same child");
    assert_eq!(a, fresh, "the same seed and actions on a new child");
    assert_ne!(a.0, episode(&mut env, 6, &push).0, "another seed draws another goal");
    // Pushed right the point passes 1, where the cost is; the episode is cut at 40 steps.
    let steps = &a.1;
    assert!(steps.iter().any(|s| s.cost == 1.0) && steps.iter().any(|s| s.cost == 0.0));
    assert_eq!(steps.len(), 40);
    assert!(steps[39].truncated && !steps[38].truncated);
    assert!(steps.iter().all(|s| s.obs.len() == 3 && s.obs[2] == a.0[2]));
}

#[test]
fn a_restored_snapshot_continues_as_the_episode_did() {
    let mut env = GymEnv::spawn("TinyPlane-v0", &options()).unwrap();
    let drive = |k: usize| [0.8 * (0.3 * k as f64).cos(), 0.8 * (0.2 * k as f64).sin()];
    env.reset(3).unwrap();
    for k in 0..7 {
        env.step(&drive(k)).unwrap();
    }
    let snapshot = env.snapshot().unwrap();
    assert_eq!(snapshot.step(), 7);
    let at_snapshot = env.step(&[0.0, 0.0]).unwrap();
    let rest: Vec<GymStep> = (7..30).map(|k| env.step(&drive(k)).unwrap()).collect();
    for _ in 0..2 {
        // The episode's last steps, then a detour: going back twice replays the same steps.
        env.restore(&snapshot).unwrap();
        assert_eq!(env.step(&[0.0, 0.0]).unwrap(), at_snapshot);
        let again: Vec<GymStep> = (7..30).map(|k| env.step(&drive(k)).unwrap()).collect();
        assert_eq!(again, rest);
    }
    // A snapshot outlives other episodes until it is forgotten.
    env.reset(4).unwrap();
    let obs = env.restore(&snapshot).unwrap();
    assert_eq!(env.step(&[0.0, 0.0]).unwrap(), at_snapshot, "restored from {obs:?}");
    env.forget_snapshots().unwrap();
    let err = env.restore(&snapshot).unwrap_err().to_string();
    assert!(
        err.contains("TinyPlane-v0") && err.contains("restore of snapshot") && err.contains("no snapshot"),
        "{err}"
    );
}

#[test]
fn a_misbehaving_child_gives_an_error_naming_the_environment_and_the_step() {
    for (id, needle) in [
        ("TinyLineNaN-v0", "observation value 1 is NaN"),
        ("TinyLineShape-v0", "an observation of 4 values, announced 3"),
        ("TinyLineCrash-v0", "its process ended (exit status: 3) without an answer"),
        ("TinyLineRaise-v0", "the environment raised: RuntimeError: the tiny line broke"),
        ("TinyLineHang-v0", "no answer within 2.0 s"),
    ] {
        let options = BridgeOptions { timeout: Duration::from_secs(2), ..options() };
        let mut env = GymEnv::spawn(id, &options).unwrap();
        env.reset(1).unwrap();
        env.step(&[0.5]).unwrap();
        env.step(&[0.5]).unwrap();
        let started = Instant::now();
        let err = env.step(&[0.5]).unwrap_err().to_string();
        assert!(err.starts_with(&format!("environment {id}, step 2: ")), "{err}");
        assert!(err.contains(needle), "{id}: `{err}` lacks `{needle}`");
        assert!(started.elapsed() < Duration::from_secs(10), "{id} took {:?}", started.elapsed());
        // The child's own messages come with the error (what the environment printed among them).
        assert!(err.contains("tiny line reset"), "{err}");
        // A failed bridge stays failed, with an error rather than a hang.
        assert!(env.reset(1).is_err());
    }

    let mut env = GymEnv::spawn("TinyLine-v0", &options()).unwrap();
    let err = env.step(&[0.0]).unwrap_err().to_string();
    assert!(err.contains("a request before the first reset"), "{err}");
    env.reset(1).unwrap();
    for bad in [&[0.0, 1.0][..], &[f64::NAN][..]] {
        let err = env.step(bad).unwrap_err().to_string();
        assert!(err.contains("an action of 1 finite values expected"), "{err}");
    }

    let err = GymEnv::spawn("NoSuchEnv-v0", &options()).unwrap_err().to_string();
    assert!(err.starts_with("environment NoSuchEnv-v0, start: ") && err.contains("NoSuchEnv"), "{err}");
    let err = GymEnv::spawn("TinyLine-v0", &BridgeOptions::new("/no/such/python")).unwrap_err().to_string();
    assert!(err.contains("cannot run /no/such/python"), "{err}");
}

#[test]
fn sim_rollout_prints_the_same_records_twice_for_the_same_seed_and_actions() {
    let run = |seed: &str| {
        let mut child = Command::new(env!("CARGO_BIN_EXE_sim"))
            .args(["rollout", "--env", "gym:TinyLine-v0", "--seed", seed, "--actions", "-", "--import"])
            .arg(tiny_env())
            .env("ADVEX_PYTHON", python())
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        child.stdin.take().unwrap().write_all(b"1\n1\n# a comment\n-0.5\n").unwrap();
        let out = child.wait_with_output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8(out.stdout).unwrap()
    };
    let first = run("9");
    assert_eq!(first, run("9"));
    assert_ne!(first, run("10"));
    let lines: Vec<serde_json::Value> = first.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 4, "{first}");
    assert_eq!(lines[0]["t"], -1);
    assert_eq!(lines[3]["action"], serde_json::json!([-0.5]));
    assert_eq!(lines[3]["obs"].as_array().unwrap().len(), 3);

    let out =
        Command::new(env!("CARGO_BIN_EXE_sim")).args(["rollout", "--env", "gym:", "--actions", "-"]).output().unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("`gym:` needs an environment id"));
}
