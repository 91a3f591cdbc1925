//! Results do not depend on the thread count: the smoke pipeline (training, safety policy, sweep,
//! export, evaluation) with one thread and with two writes the same numbers.

use std::path::Path;
use std::process::Command;

/// `results.json` without its wall time (which threads change) and the model's checksum (the
/// model's provenance text names its run directory, which differs here).
fn results(dir: &Path, attack: &str) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("seed-7").join(format!("eval-{attack}/results.json"))).unwrap();
    let mut json: serde_json::Value = serde_json::from_str(&text).unwrap();
    if let Some(map) = json.as_object_mut() {
        map.remove("wall_s");
        map.remove("model_crc32");
    }
    json
}

#[test]
fn one_thread_and_two_give_the_same_results() {
    let tmp = tempfile::tempdir().unwrap();
    for threads in ["1", "2"] {
        let out = tmp.path().join(threads);
        let status = Command::new(env!("CARGO_BIN_EXE_host-trainer"))
            .args(["pipeline", "--env", "nav1", "--budget", "smoke", "--seed", "7", "--threads", threads])
            .arg("--out")
            .arg(&out)
            .output()
            .expect("runs");
        assert!(status.status.success(), "{}", String::from_utf8_lossy(&status.stderr));
    }
    let (one, two) = (tmp.path().join("1"), tmp.path().join("2"));
    for attack in ["aaa", "random"] {
        assert_eq!(results(&one, attack), results(&two, attack), "{attack}");
    }
    let sweep = |d: &Path| std::fs::read(d.join("seed-7/safety/sensitivity/sensitivity.csv")).unwrap();
    assert_eq!(sweep(&one), sweep(&two));
    let metrics = |d: &Path, run: &str| {
        let text = std::fs::read_to_string(d.join("seed-7").join(run).join("metrics.csv")).unwrap();
        // Every column but the last (wall time).
        text.lines().map(|l| l.rsplit_once(',').map_or(l, |(head, _)| head).to_owned()).collect::<Vec<_>>()
    };
    for run in ["task", "adversary", "safety"] {
        assert_eq!(metrics(&one, run), metrics(&two, run), "{run}");
    }
    // The exported shield: the same spec and networks (its provenance names the run directory).
    let (a, b) = (
        std::fs::read(one.join("seed-7/nav1-compact.bin")).unwrap(),
        std::fs::read(two.join("seed-7/nav1-compact.bin")).unwrap(),
    );
    let (a, b) = (shared_model::Model::parse(&a).unwrap(), shared_model::Model::parse(&b).unwrap());
    let (a, b) = (a.body(), b.body());
    assert_eq!(a.spec, b.spec);
    assert_eq!((a.critic_input, a.policy_input), (b.critic_input, b.policy_input));
    assert_eq!(a.critic, b.critic);
    assert_eq!(a.policy, b.policy);
}
