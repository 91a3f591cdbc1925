//! `docs/configuration.md` is generated from the code: every configuration key, its doc comment
//! and its default per environment, and the keys the pipeline's quick budget overrides. This test
//! regenerates it and fails if the committed file differs; `UPDATE_DOCS=1` rewrites it.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use host_trainer::agents::safety::SafetyConfig;
use host_trainer::config::{Algo, Role, TrainConfig};
use host_trainer::experiments::pipeline::Budget;
use sim::{EnvKind, EnvName};

const ENVS: [EnvKind; 3] = [EnvKind::Nav1, EnvKind::Nav2, EnvKind::Maze];

/// The Gymnasium column's environment (every id has the same defaults; `env` shows this one).
const GYM: &str = "gym:ENV_ID";

/// The `///` comment above each `pub FIELD:` of `struct NAME` in `source`, joined into one line.
fn field_docs(source: &str, name: &str) -> BTreeMap<String, String> {
    let start = source.find(&format!("pub struct {name} {{")).unwrap_or_else(|| panic!("no struct {name}"));
    let body = &source[start..];
    let body = &body[..body.find("\n}").expect("struct ends")];
    let mut docs = BTreeMap::new();
    let mut pending: Vec<&str> = Vec::new();
    for line in body.lines().skip(1) {
        let line = line.trim();
        if let Some(doc) = line.strip_prefix("///") {
            pending.push(doc.trim());
        } else if let Some(field) = line.strip_prefix("pub ").and_then(|l| l.split_once(':')).map(|(f, _)| f) {
            // Rustdoc links read as plain code here.
            let text = pending.join(" ").replace("[`", "`").replace("`]", "`").replace('|', "\\|");
            docs.insert(field.to_owned(), text);
            pending.clear();
        } else if !line.starts_with("#[") {
            pending.clear();
        }
    }
    docs
}

/// A TOML document flattened to `key -> value` (`[safe]` keys as `safe.KEY`).
fn flatten(toml_text: &str) -> BTreeMap<String, String> {
    let table: toml::Table = toml_text.parse().expect("valid TOML");
    let mut out = BTreeMap::new();
    for (key, value) in table {
        match value {
            toml::Value::Table(inner) => {
                for (k, v) in inner {
                    out.insert(format!("{key}.{k}"), v.to_string());
                }
            }
            v => {
                out.insert(key, v.to_string());
            }
        }
    }
    out
}

/// One table: key, meaning, default per environment (`columns`), in the order the first TOML
/// writes them, then the keys only the others write.
fn table(md: &mut String, columns: &[&str], tomls: &[String], docs: &BTreeMap<String, String>) {
    let defaults: Vec<BTreeMap<String, String>> = tomls.iter().map(|t| flatten(t)).collect();
    let _ = writeln!(md, "| key | meaning | {} |\n|---|---|{}", columns.join(" | "), "---|".repeat(columns.len()));
    let mut ordered: Vec<String> = Vec::new();
    for toml in tomls {
        let mut section = String::new();
        for line in toml.lines().map(str::trim) {
            if let Some(name) = line.strip_prefix('[').and_then(|l| l.strip_suffix(']')) {
                section = format!("{name}.");
            } else if let Some((key, _)) = line.split_once(" = ") {
                let key = format!("{section}{}", key.trim());
                if !ordered.contains(&key) {
                    ordered.push(key);
                }
            }
        }
    }
    for key in ordered {
        let field = key.rsplit('.').next().unwrap_or(&key);
        let meaning = docs.get(field).unwrap_or_else(|| panic!("`{key}` has no doc comment"));
        let cells: Vec<String> =
            defaults.iter().map(|d| d.get(&key).map_or("-".to_owned(), |v| format!("`{v}`"))).collect();
        let _ = writeln!(md, "| `{key}` | {meaning} | {} |", cells.join(" | "));
    }
    md.push('\n');
}

fn generate() -> String {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let config_rs = std::fs::read_to_string(root.join("src/config.rs")).expect("config.rs");
    let safety_rs = std::fs::read_to_string(root.join("src/agents/safety.rs")).expect("safety.rs");
    let mut train_docs = field_docs(&config_rs, "TrainConfig");
    train_docs.extend(field_docs(&config_rs, "SafeConfig"));
    let safety_docs = field_docs(&safety_rs, "SafetyConfig");

    let mut md = String::from(
        "# Configuration\n\n\
         Every key of a run's `config.toml`, with its default per environment. Set keys with `--config FILE.toml` \
         (any subset of them) or `--set KEY=VALUE` (repeatable; `safe.KEY` for the baselines' table); unknown keys and \
         ill-typed values are refused by name. `host-trainer config show --env ENV --role task|adversary|safety` \
         (or `--algo ALGO`) prints the resolved defaults as TOML. A run in a Gymnasium environment (`--env gym:ENV_ID`) \
         also records `gym_imports`, the Python files `train --import` names, when there are any.\n\n\
         This file is generated from the code (`host-trainer/tests/configuration_doc.rs`, which fails when it is out of \
         date; `UPDATE_DOCS=1 cargo test -p host-trainer --test configuration_doc` rewrites it).\n\n",
    );
    for (title, role) in [("task policy", Role::Task), ("adversary", Role::Adversary)] {
        let mut tomls: Vec<String> = ENVS
            .iter()
            .map(|&env| TrainConfig::resolve(env, role, None, &[]).expect("defaults resolve").to_toml().expect("toml"))
            .collect();
        let gym = TrainConfig::resolve(GYM.parse::<EnvName>().expect("a gym name"), role, None, &[]).expect("resolves");
        tomls.push(gym.to_toml().expect("serialises"));
        let _ = writeln!(md, "## `train --role {}` ({title})\n", role.name());
        table(&mut md, &["nav1", "nav2", "maze", "gym:ENV_ID"], &tomls, &train_docs);
    }
    let _ = writeln!(
        md,
        "## `train --algo ALGO` (the baselines)\n\nThe task policy's keys above, with `algo` set and these per-algorithm \
         `safe.*` defaults where they differ from LR's (the `safe` keys of the task table):\n"
    );
    let _ = writeln!(md, "| algo | nav1 | nav2 | maze |\n|---|---|---|---|");
    let lr = ENVS.map(|env| {
        flatten(&TrainConfig::resolve_baseline(env, Algo::Lr, None, &[]).expect("lr").to_toml().expect("toml"))
    });
    for algo in [Algo::Lr, Algo::Sqrl, Algo::Rspo, Algo::Rcpo, Algo::Rp, Algo::RrlMf] {
        let cells: Vec<String> = ENVS
            .iter()
            .zip(&lr)
            .map(|(&env, base)| {
                let own = flatten(
                    &TrainConfig::resolve_baseline(env, algo, None, &[]).expect("resolves").to_toml().expect("toml"),
                );
                let diff: Vec<String> = own
                    .iter()
                    .filter(|(k, v)| {
                        k.as_str() != "algo" && (base.get(*k) != Some(v) || algo == Algo::Lr && k.starts_with("safe."))
                    })
                    .map(|(k, v)| format!("`{k} = {v}`"))
                    .collect();
                if diff.is_empty() { "-".to_owned() } else { diff.join(", ") }
            })
            .collect();
        let _ = writeln!(md, "| `{}` | {} |", algo.name(), cells.join(" | "));
    }
    md.push('\n');
    let _ = writeln!(md, "## `train-safety` (the safety policy)\n");
    let mut tomls: Vec<String> = ENVS.iter().map(|&env| SafetyConfig::defaults(env).to_toml().expect("toml")).collect();
    let gym = SafetyConfig::defaults(GYM.parse::<EnvName>().expect("a gym name"));
    tomls.push(gym.to_toml().expect("serialises"));
    table(&mut md, &["nav1", "nav2", "maze", "gym:ENV_ID"], &tomls, &safety_docs);

    let _ = writeln!(
        md,
        "## What `pipeline --budget quick` changes\n\nThe pipeline's default budget overrides these keys (`Budget::plan` in \
         `host-trainer/src/experiments/pipeline/mod.rs` says why); `--budget paper` keeps every default above.\n"
    );
    let _ = writeln!(md, "| run | nav1 | nav2 | maze |\n|---|---|---|---|");
    let plans = ENVS.map(|env| Budget::Quick.plan(env));
    let row = |md: &mut String, name: &str, cell: &dyn Fn(usize) -> String| {
        let _ = writeln!(md, "| {name} | {} | {} | {} |", cell(0), cell(1), cell(2));
    };
    let list = |episodes: Option<usize>, overrides: &[&str]| {
        let mut items: Vec<String> = episodes.map(|e| format!("`episodes={e}`")).into_iter().collect();
        items.extend(overrides.iter().map(|o| format!("`{o}`")));
        if items.is_empty() { "-".to_owned() } else { items.join(", ") }
    };
    row(&mut md, "task policy", &|k| list(plans[k].task_episodes, plans[k].task_overrides));
    row(&mut md, "adversary", &|k| list(plans[k].adversary_episodes, plans[k].adversary_overrides));
    row(&mut md, "safety policy", &|k| list(Some(plans[k].safety_episodes), plans[k].safety_overrides));
    row(&mut md, "baselines (`--baselines`)", &|k| list(plans[k].task_episodes, &plans[k].baseline_settings()));
    row(&mut md, "sweep / evaluation episodes per point", &|k| {
        format!("{} / {}", plans[k].sweep_episodes, plans[k].eval_episodes)
    });
    md
}

#[test]
fn configuration_doc_is_current() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/configuration.md");
    let generated = generate();
    if std::env::var_os("UPDATE_DOCS").is_some() {
        std::fs::write(&path, &generated).expect("write docs/configuration.md");
        return;
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        committed == generated,
        "docs/configuration.md is out of date with the code; regenerate it with \
         `UPDATE_DOCS=1 cargo test -p host-trainer --test configuration_doc`"
    );
}
