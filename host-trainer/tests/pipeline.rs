//! The main job end to end on the smoke budget (tiny networks): every stage runs, the report and
//! the files it links exist, and a second invocation reuses the finished stages and reproduces
//! the results.

use host_trainer::experiments::pipeline::{Budget, PipelineOptions, run_pipeline};
use sim::EnvKind;

#[test]
fn the_pipeline_writes_a_report_and_continues_where_it_stopped() {
    let tmp = tempfile::tempdir().unwrap();
    let options = PipelineOptions {
        env: EnvKind::Nav1,
        seeds: 1,
        base_seed: 7,
        budget: Budget::Smoke,
        out: tmp.path().into(),
        baselines: Vec::new(),
        executor: host_trainer::experiments::pipeline::Executor::Local,
        gradients: host_trainer::config::Gradients::Fused,
        rules: host_trainer::shield::default_rules(EnvKind::Nav1),
    };
    let report = run_pipeline(&options).unwrap();
    let text = std::fs::read_to_string(&report).unwrap();
    for needle in [
        "# AdvEx-RL pipeline report: nav1",
        "## AAA perturbation",
        "## RANDOM perturbation",
        "| advex-fixed |",
        "| ablation |",
        "## What the shield costs the task",
        "| advex-fixed 0 |",
        "| seed | chosen rule | chosen T |",
    ] {
        assert!(text.contains(needle), "report lacks `{needle}`:\n{text}");
    }
    // The shield's row has the agreement clear of the threshold, measured by this export.
    let shield_row = text.lines().find(|l| l.starts_with("| 7 | `")).expect("the seed's shield row");
    assert!(shield_row.contains("% of "), "no agreement clear of T in `{shield_row}`");
    // The chosen rule is the model's; a rule swept beside it has its own chart.
    let sweep: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(tmp.path().join("seed-7/safety/sensitivity/sensitivity.json")).unwrap(),
    )
    .unwrap();
    let rule: shared_model::ShieldRule = serde_json::from_value(sweep["chosen_rule"].clone()).unwrap();
    assert!(options.rules.contains(&rule));
    for other in options.rules.iter().filter(|&&r| r != rule) {
        let swept = sweep["rows"].as_array().unwrap().iter().any(|row| row["rule"] == serde_json::json!(other));
        let chart = format!("sensitivity-{}.svg", host_trainer::shield::rule_name(*other).replace(':', "-"));
        assert_eq!(tmp.path().join("seed-7/safety/sensitivity").join(&chart).exists(), swept, "{chart}");
    }
    let fidelity: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tmp.path().join("seed-7/nav1-compact.fidelity.json")).unwrap())
            .unwrap();
    assert_eq!(fidelity["options"]["rule"], sweep["chosen_rule"], "the export is of the chosen rule");
    for plot in ["aaa-safety.svg", "aaa-success_safety.svg", "random-safety.svg", "random-success_safety.svg"] {
        assert!(tmp.path().join(plot).exists(), "missing {plot}");
    }
    let seed = tmp.path().join("seed-7");
    for f in [
        "task/best.safetensors",
        "adversary/config.toml",
        "safety/best.safetensors",
        "safety/sensitivity/sensitivity.svg",
        "nav1-compact.bin",
        "nav1-compact.fidelity.json",
        "eval-aaa/results.json",
        "eval-aaa/episodes.jsonl",
        "eval-random/safety.svg",
    ] {
        assert!(seed.join(f).exists(), "missing {f}");
    }
    let first = std::fs::read_to_string(seed.join("eval-aaa/results.csv")).unwrap();
    let model = std::fs::read(seed.join("nav1-compact.bin")).unwrap();
    shared_model::Model::parse(&model).unwrap();

    // Again, with the export and the AAA evaluation removed: the trained stages are kept, the
    // removed ones are redone and come out identical.
    let mtime = |f: &str| std::fs::metadata(seed.join(f)).unwrap().modified().unwrap();
    let before = mtime("task/best.safetensors");
    let kept = mtime("eval-random/results.json");
    std::fs::remove_file(seed.join("nav1-compact.bin")).unwrap();
    std::fs::remove_dir_all(seed.join("eval-aaa")).unwrap();
    run_pipeline(&options).unwrap();
    assert_eq!(mtime("eval-random/results.json"), kept, "a finished evaluation is reused");
    assert_eq!(mtime("task/best.safetensors"), before);
    assert_eq!(std::fs::read_to_string(seed.join("eval-aaa/results.csv")).unwrap(), first);
    assert_eq!(std::fs::read(seed.join("nav1-compact.bin")).unwrap(), model);

    // Results recorded for another model file are redone, not reused.
    let random_csv = std::fs::read_to_string(seed.join("eval-random/results.csv")).unwrap();
    let results_path = seed.join("eval-random/results.json");
    let mut results: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&results_path).unwrap()).unwrap();
    let checksum = shared_model::contract::file_checksum(&model);
    assert_eq!(results["model_crc32"], checksum);
    // It is the file's own checksum, which tells models apart (the CRC of the whole file,
    // trailer included, is one constant for all of them).
    assert_eq!(checksum.to_le_bytes(), model[model.len() - 4..]);
    results["model_crc32"] = (checksum ^ 1).into();
    std::fs::write(&results_path, serde_json::to_string(&results).unwrap()).unwrap();
    let tampered = std::fs::read_to_string(&results_path).unwrap();
    run_pipeline(&options).unwrap();
    let redone = std::fs::read_to_string(&results_path).unwrap();
    assert_ne!(redone, tampered, "results of another model were reused");
    assert_eq!(std::fs::read_to_string(seed.join("eval-random/results.csv")).unwrap(), random_csv);

    // With the baselines: six more runs per seed, the evaluations redone to include them (the
    // AdvEx-RL rows unchanged: same seeded episodes), one report line each.
    let report = run_pipeline(&PipelineOptions {
        baselines: host_trainer::experiments::pipeline::BASELINES.to_vec(),
        ..options
    })
    .unwrap();
    let text = std::fs::read_to_string(&report).unwrap();
    for algo in ["lr", "sqrl", "rspo", "rcpo", "rp", "rrl-mf"] {
        assert!(seed.join("baselines").join(algo).join("best.safetensors").exists(), "missing the {algo} run");
        assert!(text.contains(&format!("| {algo} |")), "report lacks {algo}:\n{text}");
    }
    let with = std::fs::read_to_string(seed.join("eval-aaa/results.csv")).unwrap();
    for line in first.lines() {
        assert!(with.contains(line), "an AdvEx-RL row changed: {line}");
    }
}
