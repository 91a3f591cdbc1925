//! `host-trainer` on bad input: clear messages, non-zero exit, nothing half-written.

use std::process::Command;

fn run(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_host-trainer")).args(args).output().expect("runs");
    (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned())
}

fn fails_with(args: &[&str], needle: &str) {
    let (ok, stderr) = run(args);
    assert!(!ok, "expected failure: {args:?}");
    assert!(stderr.contains(needle), "stderr {stderr:?} lacks {needle:?}");
    assert!(!stderr.contains("panicked"), "{stderr}");
}

#[test]
fn bad_configuration_is_refused_naming_the_key() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let out = out.to_str().unwrap();
    fails_with(
        &["train", "--env", "nav1", "--role", "task", "--set", "learning_rate=3", "--out", out],
        "unknown key `learning_rate`",
    );
    fails_with(
        &["train", "--env", "nav1", "--role", "task", "--set", "hidden=wide", "--out", out],
        "`hidden`: expected an integer",
    );
    fails_with(&["train", "--env", "nav1", "--role", "task", "--set", "lr", "--out", out], "expected key=value");
    let bad = tmp.path().join("bad.toml");
    std::fs::write(&bad, "gama = 0.9\n").unwrap();
    fails_with(
        &["train", "--env", "nav1", "--role", "task", "--config", bad.to_str().unwrap(), "--out", out],
        "unknown key `gama`",
    );
    fails_with(
        &["train", "--env", "nav1", "--role", "task", "--config", "/no/such.toml", "--out", out],
        "/no/such.toml",
    );
    fails_with(&["train", "--env", "nav9", "--role", "task"], "invalid value 'nav9'");
    fails_with(&["train", "--role", "task"], "required arguments were not provided:\n  --env <ENV>");
    fails_with(&["train", "--env", "nav1"], "required arguments were not provided:\n  --role <ROLE>");
    fails_with(&["train", "--resume"], "required arguments were not provided:\n  --out <OUT>");
    fails_with(&["train", "--resume", "--out", out, "--seed", "3"], "'--resume' cannot be used with '--seed <SEED>'");
    fails_with(&["train", "--resume", "--out", out, "--env", "nav1"], "'--resume' cannot be used with '--env <ENV>'");
    fails_with(&["train-safety", "--env", "nav1"], "--task <TASK>\n  --adversary <ADVERSARY>");
    fails_with(&["pipeline", "--seeds", "0"], "invalid value '0' for '--seeds <SEEDS>'");
    fails_with(&["pipeline", "--baselines", "sac"], "`sac` is not a baseline");
    fails_with(&["pipeline", "--baselines", "lr,nope"], "invalid value 'nope' for '--baselines");
    fails_with(&["pipeline", "--ray-address", "auto"], "--ray-address needs --executor ray");
    fails_with(&["pipeline", "--stage", "sweep", "--seeds", "2"], "--stage runs one seed");
    fails_with(&["pipeline", "--stage", "evaluate"], "unknown pipeline stage `evaluate`");
    fails_with(&["pipeline", "--stage", "sweep", "--executor", "ray"], "cannot be used with");
    // A stage whose inputs are missing names the stage to run first.
    let none = tmp.path().join("no-pipeline");
    fails_with(
        &["pipeline", "--env", "nav1", "--budget", "smoke", "--out", none.to_str().unwrap(), "--stage", "export"],
        "seed-123456/safety",
    );
    // The Ray executor without Ray says how to install it.
    let (ok, stderr) = {
        let out = Command::new(env!("CARGO_BIN_EXE_host-trainer"))
            .args(["pipeline", "--budget", "smoke", "--out", none.to_str().unwrap(), "--executor", "ray"])
            .env("ADVEX_PYTHON", "/no/such/python")
            .output()
            .expect("runs");
        (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned())
    };
    assert!(!ok && stderr.contains("scripts/python-env.sh ray"), "{stderr}");
    fails_with(&["train", "--resume", "--out", out], "config.toml");
    fails_with(&["score", "--run", out], "config.toml");
    // None of that created the run directory.
    assert!(!tmp.path().join("run").exists());
}

#[test]
fn a_tiny_run_trains_scores_and_resumes() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let out = out.to_str().unwrap();
    let small = [
        "--set",
        "hidden=8",
        "--set",
        "hidden_layers=1",
        "--set",
        "batch_size=16",
        "--set",
        "train_start=1",
        "--set",
        "eval_every=2",
        "--set",
        "eval_episodes=1",
        "--set",
        "checkpoint_every=2",
    ];
    let mut args = vec!["train", "--env", "maze", "--role", "adversary", "--episodes", "4", "--out", out, "--quiet"];
    args.extend(small);
    let (ok, stderr) = run(&args);
    assert!(ok, "{stderr}");
    assert!(stderr.contains("4 episodes"), "{stderr}");
    let (ok, stderr) = run(&["train", "--resume", "--out", out, "--episodes", "6", "--quiet"]);
    assert!(ok, "{stderr}");
    let rows = std::fs::read_to_string(tmp.path().join("run/metrics.csv")).unwrap().lines().count();
    assert_eq!(rows, 7);
    let out_score = Command::new(env!("CARGO_BIN_EXE_host-trainer"))
        .args(["score", "--run", out, "--episodes", "3"])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out_score.stdout);
    assert!(out_score.status.success() && text.contains("maze adversary (3 episodes"), "{text}");
}

#[test]
fn eval_refuses_a_corrupt_model_by_name() {
    let tmp = tempfile::tempdir().unwrap();
    let model = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../firmware-shield/models/nav2-compact.bin");
    let mut bytes = std::fs::read(model).unwrap();
    bytes[100] ^= 1;
    let path = tmp.path().join("corrupt.bin");
    std::fs::write(&path, bytes).unwrap();
    let p = path.display().to_string();
    let out = tmp.path().join("out").display().to_string();
    fails_with(
        &["eval", "--task", "nowhere", "--adversary", "nowhere", "--model", &p, "--out", &out],
        "corrupt.bin: shared-model refused the model: model checksum mismatch",
    );
}

/// `config show` prints the resolved defaults as TOML that `--config` reads back unchanged.
#[test]
fn config_show_prints_defaults_that_read_back() {
    use host_trainer::config::{Role, TrainConfig};
    let show = |args: &[&str]| -> String {
        let out = Command::new(env!("CARGO_BIN_EXE_host-trainer")).args(args).output().expect("runs");
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8(out.stdout).unwrap()
    };
    let text = show(&["config", "show", "--env", "nav2", "--role", "adversary"]);
    let defaults = TrainConfig::resolve(sim::EnvKind::Nav2, Role::Adversary, None, &[]).unwrap();
    // What `--config FILE` does with the file's text.
    let read = TrainConfig::resolve(sim::EnvKind::Nav2, Role::Adversary, Some(&text), &[]).unwrap();
    assert_eq!(read.to_toml().unwrap(), defaults.to_toml().unwrap());
    assert!(text.contains("role = \"adversary\"") && text.contains("env = \"nav2\""), "{text}");
    assert!(show(&["config", "show", "--env", "maze", "--role", "safety"]).contains("rollout_horizon"));
    assert!(show(&["config", "show", "--env", "nav1", "--algo", "rrl-mf"]).contains("algo = \"rrl-mf\""));
}
