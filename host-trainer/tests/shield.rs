//! The safety policy, the threshold sweep and the export, end to end on tiny networks: run
//! directories, determinism, exact resume, the sweep's files, and a model `shared-model` loads.

use std::fs;
use std::path::{Path, PathBuf};

use host_trainer::agents::safety::{SafetyConfig, SafetyOptions, load_shield_parts, train_safety};
use host_trainer::agents::train::TrainOptions;
use host_trainer::agents::train_run;
use host_trainer::config::{Role, TrainConfig};
use host_trainer::shield::export::{ExportOptions, Size, export, write_export};
use host_trainer::shield::float_networks;
use host_trainer::shield::sensitivity::{Sweep, SweepOptions, run_sweep, write_sweep};
use sim::EnvKind;

mod common;
use common::TINY;

/// A tiny task policy and adversary for `env` (not good ones: the plumbing is under test).
fn agents(root: &Path, env: EnvKind) -> (PathBuf, PathBuf) {
    let mut dirs = Vec::new();
    for role in [Role::Task, Role::Adversary] {
        let overrides: Vec<String> = TINY.iter().map(|s| s.to_string()).chain(["episodes=12".into()]).collect();
        let cfg = TrainConfig::resolve(env, role, None, &overrides).unwrap();
        let out = root.join(role.name());
        train_run(&cfg, &TrainOptions { out: out.clone(), resume: false, progress: false }).unwrap();
        dirs.push(out);
    }
    (dirs[0].clone(), dirs[1].clone())
}

fn safety_config(env: EnvKind, task: &Path, adversary: &Path, episodes: usize) -> SafetyConfig {
    let overrides: Vec<String> = [
        format!("task_run={:?}", task.display().to_string()),
        format!("adversary_run={:?}", adversary.display().to_string()),
        "adversary_checkpoint=\"latest\"".into(),
        "hidden=16".into(),
        "batch_size=32".into(),
        "train_start=2".into(),
        "updates_per_episode=2".into(),
        "eval_every=4".into(),
        "eval_episodes=2".into(),
        "checkpoint_every=4".into(),
        "horizon=30".into(),
        "rollout_horizon=20".into(),
        format!("episodes={episodes}"),
    ]
    .into_iter()
    .collect();
    SafetyConfig::resolve(env, None, &overrides).unwrap()
}

fn metrics(dir: &Path) -> Vec<String> {
    fs::read_to_string(dir.join("metrics.csv"))
        .unwrap()
        .lines()
        .map(|l| l.rsplit_once(',').unwrap().0.to_string())
        .collect()
}

fn opts(dir: &Path, resume: bool) -> SafetyOptions {
    SafetyOptions { out: dir.to_path_buf(), resume, progress: false }
}

#[test]
fn safety_training_is_deterministic_resumable_and_exports_a_loadable_shield() {
    let tmp = tempfile::tempdir().unwrap();
    let (task, adversary) = agents(tmp.path(), EnvKind::Nav2);
    let config = safety_config(EnvKind::Nav2, &task, &adversary, 12);

    let a = tmp.path().join("safety-a");
    train_safety(&config, &opts(&a, false)).unwrap();
    let mut first_part = config.clone();
    first_part.episodes = 8;
    let b = tmp.path().join("safety-b");
    train_safety(&first_part, &opts(&b, false)).unwrap();
    train_safety(&config, &opts(&b, true)).unwrap();
    assert_eq!(metrics(&a).len(), 13);
    assert_eq!(metrics(&a), metrics(&b), "a resumed run must equal an uninterrupted one");
    for f in ["config.toml", "seed", "metrics.csv", "best.safetensors", "best.json"] {
        assert!(a.join(f).exists(), "missing {f}");
    }
    let err = train_safety(&config, &opts(&a, false)).unwrap_err().to_string();
    assert!(err.contains("already holds a run"), "{err}");
    let mut other = config.clone();
    other.seed += 1;
    let c = tmp.path().join("safety-c");
    train_safety(&other, &opts(&c, false)).unwrap();
    assert_ne!(metrics(&a), metrics(&c));

    // The sweep: one row per threshold, files written, the choice among the rows.
    let (cfg, agent, frozen) = load_shield_parts(&a).unwrap();
    let nets = float_networks(
        cfg.env.paper().unwrap(),
        &frozen.adversary.critic,
        &agent.policy,
        0.0,
        host_trainer::shield::DEFAULT_RULE,
    )
    .unwrap();
    let sweep_opts = SweepOptions { thresholds: vec![-5.0, 0.0, 5.0], episodes: 3, ..SweepOptions::default() };
    let sweep = run_sweep(cfg.env.paper().unwrap(), &nets, &frozen.task, &frozen.adversary, &sweep_opts).unwrap();
    assert_eq!(sweep.rows.len(), 3);
    assert!(sweep_opts.thresholds.contains(&sweep.chosen));
    // A threshold above every value never fires: the shielded runs are the task policy's.
    let never = sweep.rows.iter().find(|r| r.threshold == 5.0).unwrap();
    // Under both attacks: the random attack at every attacked rate, on the same episodes.
    let attacked = sweep_opts.rates.iter().filter(|&&r| r > 0.0).count();
    assert_eq!((never.random.len(), sweep.task_only_random.len()), (attacked, attacked));
    let all = never.shielded.iter().chain(&never.random).zip(sweep.task_only.iter().chain(&sweep.task_only_random));
    for (shielded, alone) in all {
        assert_eq!(shielded.safety_share_pct.mean, 0.0);
        assert_eq!(shielded.safety_pct.mean, alone.safety_pct.mean);
    }
    let out = tmp.path().join("sweep");
    write_sweep(&sweep, &out).unwrap();
    // A header and one line per (rule, threshold, attack, rate).
    let csv = fs::read_to_string(out.join("sensitivity.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 3 * (sweep_opts.rates.len() + attacked));
    assert_eq!(csv.lines().filter(|l| l.split(',').nth(2) == Some("random")).count(), 3 * attacked);
    assert!(csv.lines().skip(1).all(|l| l.starts_with("checked,")), "{csv}");
    assert!(fs::read_to_string(out.join("sensitivity.svg")).unwrap().contains("chosen T"));

    // A later rule is swept only where no threshold of the earlier keeps the floor: above 100%
    // none can, so both rules are; at 0% the first does, so it alone is, and its rows are the
    // single-rule sweep's.
    let trim = shared_model::ShieldRule::Trim { candidates: 1 };
    let two = |min_safety: f64| SweepOptions {
        rules: vec![shared_model::ShieldRule::Checked, trim],
        min_safety,
        refine: 0,
        ..sweep_opts.clone()
    };
    let env = cfg.env.paper().unwrap();
    let both = run_sweep(env, &nets, &frozen.task, &frozen.adversary, &two(101.0)).unwrap();
    assert_eq!(both.rows.iter().filter(|r| r.rule == trim).count(), 3);
    let first = run_sweep(env, &nets, &frozen.task, &frozen.adversary, &two(0.0)).unwrap();
    assert!(first.rows.iter().all(|r| r.rule == shared_model::ShieldRule::Checked));
    assert_eq!(first.chosen_rule, shared_model::ShieldRule::Checked);
    let safety = |s: &Sweep| s.rows.iter().map(|r| r.min_safety(&s.options.rates)).collect::<Vec<_>>();
    let single =
        run_sweep(env, &nets, &frozen.task, &frozen.adversary, &SweepOptions { refine: 0, ..sweep_opts.clone() })
            .unwrap();
    assert_eq!(safety(&first), safety(&single));

    // Export: a compact model within budget that shared-model loads, and its report.
    let options = ExportOptions {
        threshold: 0.0,
        size: Size::Compact,
        compact_width: 8,
        compact_policy_width: 8,
        distill_steps: 200,
        episodes: 1,
        safety_episodes: 2,
        ..ExportOptions::default()
    };
    let exported = export(&cfg, &agent, &frozen.task, &frozen.adversary, &options).unwrap();
    let (bytes, report) = (&exported.bytes, &exported.report);
    let model = shared_model::Model::parse(bytes).unwrap();
    assert_eq!(model.body().macs(), report.macs);
    assert!(report.macs <= options.mac_budget && report.macs < report.paper_macs);
    assert_eq!(report.safety.len(), 5);
    assert!(report.fixed_vs_float.points > 0);
    assert!(report.fixed_vs_float.decision_agreement >= 0.99, "{:?}", report.fixed_vs_float);
    // Agreeing on the source implies agreeing on whether to intervene.
    for a in [&report.fixed_vs_float, &report.fixed_vs_paper_float] {
        let on_intervening = a.intervention_agreement.expect("measured by every export");
        assert!((a.decision_agreement..=1.0).contains(&on_intervening), "{a:?}");
        let se = a.decision_agreement_se.expect("the held-out rollouts have several episodes");
        assert!(se.is_finite() && se >= 0.0, "{a:?}");
        let clear = a.clear_of_threshold.expect("measured by every export");
        assert!((0.0..=1.0).contains(&clear.share) && (0.0..=1.0).contains(&clear.agreement), "{a:?}");
    }
    let path = tmp.path().join("m").join("shield.bin");
    write_export(&path, &exported).unwrap();
    assert!(tmp.path().join("m").join("shield.fidelity.json").exists());
    let vectors = fs::read_to_string(tmp.path().join("m").join("shield.vectors.txt")).unwrap();
    assert_eq!(vectors.lines().count(), exported.vectors.len());
    assert!(exported.vectors.iter().filter(|v| v.iter().any(|x| !x.is_finite())).count() >= 20);
    let mut corrupt = fs::read(&path).unwrap();
    let mid = corrupt.len() / 2;
    corrupt[mid] ^= 0x10;
    assert!(shared_model::Model::parse(&corrupt).is_err());

    // Over the MAC budget is refused with the reason.
    let wide = ExportOptions { compact_width: 64, ..options };
    let err = export(&cfg, &agent, &frozen.task, &frozen.adversary, &wide).unwrap_err().to_string();
    assert!(err.contains("over the budget"), "{err}");
}

#[test]
fn safety_runs_refuse_mismatched_agents() {
    let tmp = tempfile::tempdir().unwrap();
    let (task, adversary) = agents(tmp.path(), EnvKind::Nav1);
    // Roles swapped.
    let config = safety_config(EnvKind::Nav1, &adversary, &task, 4);
    let err = train_safety(&config, &opts(&tmp.path().join("s"), false)).unwrap_err().to_string();
    assert!(err.contains("task-role run"), "{err}");
    // Environment mismatch.
    let config = safety_config(EnvKind::Nav2, &task, &adversary, 4);
    let err = train_safety(&config, &opts(&tmp.path().join("t"), false)).unwrap_err().to_string();
    assert!(err.contains("trained on nav1"), "{err}");
}
