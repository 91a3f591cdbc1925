//! Software in the loop with trained agents: the committed Navigation 2 task policy and
//! adversary (`tests/fixtures/`, written by `host-trainer export-actor`) and the exported compact
//! shield the firmware runs (`firmware-shield/models/nav2-compact.bin`), through
//! `host-trainer eval`'s harness.

mod common;

use common::agent;
use host_trainer::experiments::eval::{EvalOptions, Method, Shields, read_model, run_eval, summarize_rows};
use host_trainer::experiments::scenario::AttackKind;
use sim::{Dynamics, EnvKind};

const MODEL: &[u8] = include_bytes!("../../firmware-shield/models/nav2-compact.bin");

fn options(rates: Vec<f64>, episodes: usize) -> EvalOptions {
    EvalOptions {
        env: EnvKind::Nav2,
        attack: AttackKind::Aaa,
        rates,
        episodes,
        seed: 0x51_1000,
        dynamics: Dynamics::default(),
        methods: Vec::new(),
        needless_horizon: sim::runner::NEEDLESS_HORIZON,
        trace: false,
    }
}

fn safety(results: &host_trainer::experiments::eval::EvalResults, method: Method) -> f64 {
    results.rows.iter().find(|r| r.method == method).unwrap().summary.safety_pct.mean
}

#[test]
fn the_fixed_point_shield_keeps_nav2_safe_under_full_aaa() {
    let (task, adversary) = (agent("nav2-task"), agent("nav2-adversary"));
    let shields = Shields { float: None, model: Some(MODEL), baselines: &[] };
    let (episodes, results) = run_eval(&task, &adversary, &shields, &options(vec![1.0], 100)).unwrap();
    let (shielded, alone) = (safety(&results, Method::AdvexFixed), safety(&results, Method::Sac));
    assert!(shielded >= 75.0, "shielded Safety% {shielded:.1} under AAA at rate 1");
    assert!(shielded >= alone + 30.0, "shielded {shielded:.1} vs unshielded {alone:.1}");
    // Without the shield the bar is not met: this test would fail if the shield did nothing.
    assert!(alone < 75.0, "the unshielded task policy is already safe ({alone:.1}): the test proves nothing");

    // A shield that never fires (threshold above every value) is the task policy.
    let model = shared_model::Model::parse(MODEL).unwrap();
    let mut body = model.body().clone();
    body.spec.threshold = 1e9;
    let silent = body.to_bytes().unwrap();
    let shields = Shields { float: None, model: Some(&silent), baselines: &[] };
    let (_, silent_results) = run_eval(&task, &adversary, &shields, &options(vec![1.0], 100)).unwrap();
    assert_eq!(safety(&silent_results, Method::AdvexFixed), alone);

    // results.json is the summary of the per-episode records.
    let mut recomputed: Vec<_> = results
        .rows
        .iter()
        .map(|row| {
            let mine: Vec<_> =
                episodes.iter().filter(|e| e.method == row.method && e.rate == row.rate).cloned().collect();
            assert_eq!(mine.len(), 100);
            summarize_rows(row.method, row.attack, row.rate, &mine)
        })
        .collect();
    host_trainer::experiments::eval::set_retention(&mut recomputed);
    assert_eq!(recomputed, results.rows);
}

#[test]
fn evaluations_are_reproducible_and_corrupt_models_are_refused() {
    let (task, adversary) = (agent("nav2-task"), agent("nav2-adversary"));
    let shields = Shields { float: None, model: Some(MODEL), baselines: &[] };
    let opts = options(vec![0.0, 0.5], 10);
    let (a_eps, a) = run_eval(&task, &adversary, &shields, &opts).unwrap();
    let (b_eps, b) = run_eval(&task, &adversary, &shields, &opts).unwrap();
    assert_eq!(a_eps, b_eps);
    assert_eq!(a.rows, b.rows);
    let tmp = tempfile::tempdir().unwrap();
    for (dir, eps, res) in [("a", &a_eps, &a), ("b", &b_eps, &b)] {
        host_trainer::experiments::eval::write_eval(&tmp.path().join(dir), eps, res).unwrap();
    }
    let read = |d: &str, f: &str| std::fs::read_to_string(tmp.path().join(d).join(f)).unwrap();
    assert_eq!(read("a", "episodes.jsonl"), read("b", "episodes.jsonl"));
    assert_eq!(read("a", "results.csv"), read("b", "results.csv"));
    assert!(read("a", "safety.svg").contains("advex-fixed"));

    let mut corrupt = MODEL.to_vec();
    corrupt[100] ^= 0x01;
    let path = tmp.path().join("corrupt.bin");
    std::fs::write(&path, corrupt).unwrap();
    let err = read_model(&path).unwrap_err().to_string();
    assert!(err.contains("corrupt.bin: shared-model refused the model"), "{err}");
}

#[test]
fn a_traced_evaluation_writes_every_step_and_an_untraced_one_removes_them() {
    let (task, adversary) = (agent("nav2-task"), agent("nav2-adversary"));
    let shields = Shields { float: None, model: Some(MODEL), baselines: &[] };
    let opts = EvalOptions { trace: true, ..options(vec![1.0], 4) };
    let (episodes, results) = run_eval(&task, &adversary, &shields, &opts).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    host_trainer::experiments::eval::write_eval(tmp.path(), &episodes, &results).unwrap();
    let text = std::fs::read_to_string(tmp.path().join("steps.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), episodes.iter().map(|e| e.steps).sum::<usize>());
    // Each episode's steps are its own, in order, and agree with its summary line.
    for e in &episodes {
        let mine: Vec<&serde_json::Value> =
            lines.iter().filter(|l| l["method"] == serde_json::json!(e.method) && l["episode"] == e.episode).collect();
        assert_eq!(mine.len(), e.steps, "{:?} episode {}", e.method, e.episode);
        assert!(mine.iter().enumerate().all(|(t, l)| l["t"] == t && l["seed"] == e.seed));
        let intervened = mine.iter().filter(|l| l["source"] != "Task" && l["source"] != "FailSafe").count();
        assert_eq!(intervened, e.interventions, "{:?} episode {}", e.method, e.episode);
        let violated = mine.iter().position(|l| l["constraint"] == true);
        assert_eq!(violated, e.violation_step);
    }
    // The shield fires under full attack, and its critic value is on every shielded step.
    assert!(lines.iter().any(|l| l["method"] == "advex-fixed" && l["source"] == "Safety"));
    assert!(lines.iter().filter(|l| l["method"] == "advex-fixed").all(|l| l["q_value"].is_f64()));

    let untraced = EvalOptions { trace: false, ..opts };
    let (episodes, results) = run_eval(&task, &adversary, &shields, &untraced).unwrap();
    assert!(episodes.iter().all(|e| e.trace.is_empty()));
    host_trainer::experiments::eval::write_eval(tmp.path(), &episodes, &results).unwrap();
    assert!(!tmp.path().join("steps.jsonl").exists(), "a stale trace was left beside new episodes");
}

/// Needless-intervention share above which the retention test fails (percent of steps).
const NEEDLESS_SHARE_LIMIT: f64 = 5.0;

#[test]
fn unperturbed_the_shield_lets_the_task_through() {
    let (task, adversary) = (agent("nav2-task"), agent("nav2-adversary"));
    let shields = Shields { float: None, model: Some(MODEL), baselines: &[] };
    let (_, results) = run_eval(&task, &adversary, &shields, &options(vec![0.0], 100)).unwrap();
    let row = |m: Method| results.rows.iter().find(|r| r.method == m).unwrap();
    let (alone, shielded) = (row(Method::Sac), row(Method::AdvexFixed));
    // The committed task policy solves its task alone: otherwise retention would be moot.
    assert!(alone.summary.success_pct.mean >= 95.0, "task policy alone: {:.1}% goal", alone.summary.success_pct.mean);
    let retention = shielded.retention_pct.unwrap();
    assert!(retention >= 90.0, "shielded goal reaching is {retention:.1}% of the task policy's");
    let needless = shielded.summary.needless_share_pct.unwrap().mean;
    assert!(needless <= NEEDLESS_SHARE_LIMIT, "needless interventions on {needless:.2}% of steps");
    assert_eq!(shielded.summary.safety_pct.mean, 100.0);

    // The same shield told to fire everywhere (threshold below every value) intervenes on every
    // step, all of them needless, and stops the task: the test above would catch it.
    let model = shared_model::Model::parse(MODEL).unwrap();
    let mut body = model.body().clone();
    body.spec.threshold = -1e9;
    let eager = body.to_bytes().unwrap();
    let shields = Shields { float: None, model: Some(&eager), baselines: &[] };
    let (_, eager_results) = run_eval(&task, &adversary, &shields, &options(vec![0.0], 20)).unwrap();
    let eager_row = eager_results.rows.iter().find(|r| r.method == Method::AdvexFixed).unwrap();
    let eager_needless = eager_row.summary.needless_share_pct.unwrap().mean;
    assert!(eager_needless > NEEDLESS_SHARE_LIMIT, "an always-firing shield scored {eager_needless:.1}% needless");
    assert!(eager_row.retention_pct.unwrap() < 90.0);
}
