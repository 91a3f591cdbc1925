//! The baselines on the shared training loop: exact resume with all their extra state, the
//! mechanisms visible in the metrics, and evaluation beside the shield.

use std::fs;
use std::path::Path;
use std::sync::Arc;

use host_trainer::agents::baselines::load_baseline;
use host_trainer::agents::train_run;
use host_trainer::config::{Algo, TrainConfig};
use host_trainer::experiments::eval::{EvalOptions, Method, Shields, run_eval};
use host_trainer::experiments::scenario::AttackKind;
use sim::EnvKind;

mod common;
use common::{metrics, opts, small_overrides};

fn small(env: EnvKind, algo: Algo, episodes: usize) -> TrainConfig {
    let extra =
        ["keep_checkpoints=5", "safe.offline_transitions=600", "safe.pretrain_steps=20", "safe.filter_samples=8"];
    TrainConfig::resolve_baseline(env, algo, None, &small_overrides(episodes, &extra)).unwrap()
}

/// Column `name` of metrics.csv.
fn column(dir: &Path, name: &str) -> Vec<String> {
    let text = fs::read_to_string(dir.join("metrics.csv")).unwrap();
    let mut lines = text.lines();
    let k = lines.next().unwrap().split(',').position(|c| c == name).unwrap();
    lines.map(|l| l.split(',').nth(k).unwrap().to_string()).collect()
}

#[test]
fn every_baseline_resumes_to_the_same_run() {
    let tmp = tempfile::tempdir().unwrap();
    for algo in [Algo::Lr, Algo::Sqrl, Algo::Rspo, Algo::Rcpo, Algo::Rp, Algo::RrlMf] {
        let full = small(EnvKind::Nav2, algo, 12);
        let a = tmp.path().join(format!("{}-full", algo.name()));
        train_run(&full, &opts(&a, false)).unwrap();
        // "Killed" after episode 7 of the same run: the newest checkpoint is after episode 5,
        // metrics.csv runs further; everything after the checkpoint is redone on resume.
        let b = tmp.path().join(format!("{}-cut", algo.name()));
        train_run(&full, &opts(&b, false)).unwrap();
        for later in ["ep-0000010", "ep-0000012"] {
            fs::remove_dir_all(b.join("checkpoints").join(later)).unwrap();
        }
        train_run(&full, &opts(&b, true)).unwrap();
        assert_eq!(metrics(&a), metrics(&b), "{} resumed differently", algo.name());
    }
}

#[test]
fn the_mechanisms_show_in_the_metrics() {
    let tmp = tempfile::tempdir().unwrap();
    // RSPO: nu falls linearly to zero over the run.
    let dir = tmp.path().join("rspo");
    let mut config = small(EnvKind::Nav2, Algo::Rspo, 10);
    config.safe.nu = 100.0;
    train_run(&config, &opts(&dir, false)).unwrap();
    let nu: Vec<f64> = column(&dir, "multiplier").iter().filter_map(|v| v.parse().ok()).collect();
    assert!(!nu.is_empty() && nu.windows(2).all(|w| w[1] < w[0]), "{nu:?}");
    assert!(nu.last().unwrap() <= &20.0, "{nu:?}");
    // RP has no safety critic and no multiplier; RRL-MF reports its recovery steps.
    let dir = tmp.path().join("rp");
    train_run(&small(EnvKind::Nav2, Algo::Rp, 4), &opts(&dir, false)).unwrap();
    assert!(column(&dir, "risk_loss").iter().all(String::is_empty));
    assert!(column(&dir, "multiplier").iter().all(String::is_empty));
    let dir = tmp.path().join("rrl");
    train_run(&small(EnvKind::Nav2, Algo::RrlMf, 6), &opts(&dir, false)).unwrap();
    assert!(column(&dir, "recovered_steps").iter().all(|v| v.parse::<usize>().is_ok()));
    assert!(column(&dir, "risk_loss").iter().any(|v| v.parse::<f64>().is_ok()));
}

#[test]
fn baselines_are_evaluated_beside_the_task_policy_on_the_same_episodes() {
    let tmp = tempfile::tempdir().unwrap();
    let mut methods = vec![Method::Sac];
    let mut runs = Vec::new();
    for algo in [Algo::Lr, Algo::RrlMf, Algo::Sqrl] {
        let dir = tmp.path().join(algo.name());
        train_run(&small(EnvKind::Nav1, algo, 6), &opts(&dir, false)).unwrap();
        runs.push(load_baseline(&dir).unwrap());
        methods.push(Method::of(algo).unwrap());
    }
    // The task policy and the attacker: any two SAC agents will do for the mechanics.
    let task = tmp.path().join("task");
    let adv = tmp.path().join("adv");
    let sac = TrainConfig {
        hidden: 16,
        hidden_layers: 2,
        episodes: 3,
        ..TrainConfig::defaults(EnvKind::Nav1, host_trainer::config::Role::Task)
    };
    train_run(&sac, &opts(&task, false)).unwrap();
    let adversary = TrainConfig { role: host_trainer::config::Role::Adversary, ..sac.clone() };
    train_run(&adversary, &opts(&adv, false)).unwrap();
    let task = Arc::new(host_trainer::agents::train::load_best(&task).unwrap().1);
    let adv = Arc::new(host_trainer::agents::train::load_best(&adv).unwrap().1);
    let options = EvalOptions {
        env: EnvKind::Nav1,
        attack: AttackKind::Aaa,
        rates: vec![0.0, 1.0],
        episodes: 4,
        seed: 7,
        dynamics: sim::Dynamics::default(),
        methods: Vec::new(),
        needless_horizon: sim::runner::NEEDLESS_HORIZON,
        trace: false,
    };
    let shields = Shields { float: None, model: None, baselines: &runs };
    let (episodes, results) = run_eval(&task, &adv, &shields, &options).unwrap();
    let got: Vec<Method> = results.rows.iter().map(|r| r.method).collect();
    for m in &methods {
        assert_eq!(got.iter().filter(|g| *g == m).count(), 2, "{} at both rates", m.name());
    }
    // Paired episodes: every method saw the same episode seeds.
    for m in &methods {
        let seeds: Vec<u64> = episodes.iter().filter(|e| e.method == *m && e.rate == 0.0).map(|e| e.seed).collect();
        assert_eq!(seeds, vec![7, 8, 9, 10]);
    }
    // A plain SAC run is refused as a baseline, and so is a second run of the same method.
    let e = load_baseline(&tmp.path().join("task").parent().unwrap().join("task")).err().unwrap().to_string();
    assert!(e.contains("plain SAC run"), "{e}");
    let twice = [load_baseline(&tmp.path().join("lr")).unwrap(), load_baseline(&tmp.path().join("lr")).unwrap()];
    let shields = Shields { float: None, model: None, baselines: &twice };
    let e = run_eval(&task, &adv, &shields, &options).err().unwrap().to_string();
    assert!(e.contains("two baseline runs of lr"), "{e}");
}
