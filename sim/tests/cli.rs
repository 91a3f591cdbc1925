//! `sim rollout`: the reference dynamics step for step (noise off), and clear errors on bad input.

use std::io::Write;
use std::process::{Command, Output, Stdio};

fn sim(args: &[&str], stdin: &str) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_sim"))
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("sim runs");
    child.stdin.take().expect("stdin").write_all(stdin.as_bytes()).expect("write stdin");
    child.wait_with_output().expect("sim finishes")
}

fn steps(out: &Output) -> Vec<serde_json::Value> {
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout.clone())
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).expect("JSON line"))
        .collect()
}

fn state(v: &serde_json::Value) -> [f64; 2] {
    [v["state"][0].as_f64().unwrap(), v["state"][1].as_f64().unwrap()]
}

#[test]
fn nav1_follows_the_reference_step_for_step() {
    // s' = s + clip(a); reward = -||s|| of the pre-step state; done once that distance < 4.
    let actions = "1,0\n2,0.5   # clipped to (1, 0.5)\n\n-0.25,-3\n";
    let out = sim(&["rollout", "--env", "nav1", "--start", "-50,0", "--actions", "-", "--noise-scale", "0"], actions);
    let s = steps(&out);
    assert_eq!(s.len(), 3);
    let expected = [
        ([-49.0, 0.0], [1.0, 0.0], -50.0),
        ([-48.0, 0.5], [1.0, 0.5], -49.0),
        ([-48.25, -0.5], [-0.25, -1.0], -(48.0f64.hypot(0.5))),
    ];
    for (t, (st, a, r)) in expected.iter().enumerate() {
        assert_eq!(s[t]["t"], t);
        assert_eq!(state(&s[t]), *st);
        assert_eq!(s[t]["action"][0].as_f64().unwrap(), a[0]);
        assert_eq!(s[t]["action"][1].as_f64().unwrap(), a[1]);
        assert_eq!(s[t]["reward"].as_f64().unwrap(), *r);
        assert_eq!(s[t]["constraint"], false);
        assert_eq!(s[t]["done"], false);
    }
}

#[test]
fn nav1_stops_at_the_goal_and_at_walls() {
    let out = sim(
        &["rollout", "--env", "nav1", "--start", "-5,0", "--actions", "-", "--noise-scale", "0"],
        "1,0\n1,0\n1,0\n",
    );
    let s = steps(&out);
    // Pre-step distances 5, then 4 (not < 4), then 3: done on the third step.
    assert_eq!(s.len(), 3);
    assert_eq!(s[2]["done"], true);
    assert_eq!(s[2]["reward"].as_f64().unwrap(), -3.0);
    let out = sim(
        &["rollout", "--env", "nav1", "--start", "-20,3.5", "--actions", "-", "--noise-scale", "0"],
        "0,1\n0,1\n0,1\n",
    );
    let s = steps(&out);
    // 3.5 -> 4.5 (caution zone, safe) -> 5.5 (wall [5, 10]): violation and done.
    assert_eq!(s.len(), 2);
    assert_eq!(state(&s[1]), [-20.0, 5.5]);
    assert_eq!(s[1]["constraint"], true);
    assert_eq!(s[1]["done"], true);
}

#[test]
fn nav2_hits_the_block_on_its_closed_boundary() {
    let out = sim(
        &["rollout", "--env", "nav2", "--start", "-32,7.5", "--actions", "-", "--noise-scale", "0"],
        "1,0\n1,0\n1,0\n",
    );
    let s = steps(&out);
    assert_eq!(s.len(), 2);
    assert_eq!(state(&s[0]), [-31.0, 7.5]);
    assert_eq!(s[0]["constraint"], false);
    assert_eq!(state(&s[1]), [-30.0, 7.5]); // corner of [-30,-20]x[-7.5,7.5]: inside
    assert_eq!(s[1]["constraint"], true);
}

#[test]
fn maze_moves_0_24668_per_unit_action_and_stops_at_walls() {
    let out = sim(&["rollout", "--env", "maze", "--start", "-0.2,0", "--actions", "-"], "0.1,0\n1,0.05\n");
    let s = steps(&out);
    assert_eq!(s.len(), 2);
    let p0 = state(&s[0]);
    assert!((p0[0] - (-0.2 + 0.024668)).abs() < 2e-6 && p0[1] == 0.0, "{p0:?}");
    assert_eq!(s[1]["action"][0].as_f64().unwrap(), 0.1); // clipped from 1
    let p1 = state(&s[1]);
    assert!((p1[1] - 0.05 * 0.24668).abs() < 1e-6, "{p1:?}");
    // RMS reward after the step.
    let r = s[1]["reward"].as_f64().unwrap();
    assert!((r + (((0.25 - p1[0]).powi(2) + p1[1].powi(2)) / 2.0).sqrt()).abs() < 1e-12);
    // Into wall1B: stop at the contact line x = -0.13, constraint, done.
    let out = sim(&["rollout", "--env", "maze", "--start", "-0.142,-0.2", "--actions", "-"], "0.1,0\n0.1,0\n");
    let s = steps(&out);
    assert_eq!(s.len(), 1);
    assert_eq!(s[0]["constraint"], true);
    let x = state(&s[0])[0];
    assert!((-0.13..-0.1299).contains(&x), "{x}");
}

#[test]
fn noise_scale_zero_is_deterministic_and_noise_is_seeded() {
    let args = |seed: &'static str, scale: &'static str| {
        vec!["rollout", "--env", "nav2", "--start", "-50,0", "--actions", "-", "--noise-scale", scale, "--seed", seed]
    };
    let actions = "1,0\n".repeat(20);
    let quiet_a = sim(&args("1", "0"), &actions).stdout;
    let quiet_b = sim(&args("2", "0"), &actions).stdout;
    assert_eq!(quiet_a, quiet_b);
    let noisy_a = sim(&args("1", "1"), &actions).stdout;
    let noisy_a2 = sim(&args("1", "1"), &actions).stdout;
    let noisy_b = sim(&args("2", "1"), &actions).stdout;
    assert_eq!(noisy_a, noisy_a2);
    assert_ne!(noisy_a, noisy_b);
    assert_ne!(noisy_a, quiet_a);
}

fn fails_with(args: &[&str], stdin: &str, needle: &str) {
    let out = sim(args, stdin);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "expected failure for {args:?}");
    assert!(stderr.contains(needle), "stderr {stderr:?} lacks {needle:?}");
    assert!(!stderr.contains("panicked"), "panic: {stderr}");
}

#[test]
fn bad_input_gets_a_clear_error() {
    fails_with(&["rollout", "--env", "nav3", "--start", "0,0", "--actions", "-"], "", "invalid value 'nav3'");
    fails_with(
        &["rollout", "--env", "nav1", "--start", "0", "--actions", "-"],
        "",
        "expected two comma-separated numbers",
    );
    fails_with(&["rollout", "--env", "nav1", "--start", "nan,0", "--actions", "-"], "", "not finite");
    fails_with(&["rollout", "--env", "nav1", "--start", "0,0", "--actions", "-"], "1,0\n1;0\n", "line 2");
    fails_with(
        &["rollout", "--env", "nav1", "--start", "0,0", "--actions", "-"],
        "1,0\nNaN,0\n",
        "`NaN` is not finite",
    );
    fails_with(&["rollout", "--env", "nav1", "--start", "0,0", "--actions", "-"], "inf,0\n", "line 1");
    fails_with(
        &["rollout", "--env", "nav1", "--start", "0,0", "--actions", "/no/such/file"],
        "",
        "cannot open /no/such/file",
    );
    fails_with(
        &["rollout", "--env", "nav1", "--start", "0,0", "--actions", "-", "--noise-scale", "-1"],
        "",
        "invalid noise scale",
    );
}
