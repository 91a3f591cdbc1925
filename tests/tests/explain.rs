//! safety-CAPS (`host-trainer explain`) on the committed Navigation 2 agents and compact shield:
//! the abstraction partitions the plane, the graphs account for every transition, the output is
//! a function of the seed, and the page carries both graphs and every abstract state.

mod common;

use common::agent;
use host_trainer::experiments::explain::graph::Target;
use host_trainer::experiments::explain::{ExplainOptions, ExplainedShield, Explanation, run_explain};
use host_trainer::experiments::scenario::AttackKind;
use sim::EnvKind;

const MODEL: &[u8] = include_bytes!("../../firmware-shield/models/nav2-compact.bin");

fn explain(out: &std::path::Path) -> Explanation {
    let options = ExplainOptions {
        env: EnvKind::Nav2,
        attack: AttackKind::Aaa,
        rate: 0.5,
        episodes: 30,
        seed: 0xca95_0001,
        states: 8,
        min_steps: 20,
        needless_horizon: sim::runner::NEEDLESS_HORIZON,
        out: out.to_path_buf(),
        source: "the committed model".into(),
        require_layout: true,
    };
    run_explain(&agent("nav2-task"), &agent("nav2-adversary"), ExplainedShield::Fixed(MODEL), &options).unwrap()
}

#[test]
fn explain_accounts_for_every_transition_and_is_a_function_of_its_seed() {
    let tmp = tempfile::tempdir().unwrap();
    let e = explain(&tmp.path().join("a"));
    let regions = &e.abstraction.regions;
    assert!((2..=8).contains(&regions.len()), "{} abstract states", regions.len());
    // The abstract states partition the plane: each point lies in exactly one.
    for i in 0..200 {
        let p = [-60.0 + 0.4 * f64::from(i), -20.0 + 0.2 * f64::from(i % 200)];
        assert_eq!(regions.iter().filter(|r| r.contains(p)).count(), 1, "{p:?}");
    }
    for g in [&e.alone, &e.shielded] {
        assert_eq!(g.episodes, 30);
        let edges: usize = g.edges.iter().map(|e| e.count).sum();
        let steps: usize = g.nodes.iter().map(|n| n.steps).sum();
        assert_eq!(edges, g.transitions, "{}", g.title);
        assert_eq!(steps, g.transitions, "{}", g.title);
        for edge in &g.edges {
            assert_eq!(edge.task + edge.attack + edge.shield, edge.count);
        }
    }
    let into = |g: &host_trainer::experiments::explain::graph::Graph, t: Target| -> usize {
        g.edges.iter().filter(|e| e.to == t).map(|e| e.count).sum()
    };
    // The shield is what keeps the agent out of the block.
    assert!(into(&e.alone, Target::Violation) > into(&e.shielded, Target::Violation), "{:?}", e.alone.edges);
    assert_eq!(e.alone.violated_episodes, into(&e.alone, Target::Violation));
    assert!(e.shielded.nodes.iter().any(|n| n.shield_share > 0.0));

    // Deterministic: the same seed, the same explanation (wall time aside).
    let again = explain(&tmp.path().join("b"));
    let strip = |e: &Explanation| {
        let mut v = serde_json::to_value(e).unwrap();
        v["wall_s"] = 0.0.into();
        v
    };
    assert_eq!(strip(&e), strip(&again));
    for file in ["graph-alone.dot", "graph-shielded.dot", "map.svg"] {
        assert_eq!(
            std::fs::read(tmp.path().join("a").join(file)).unwrap(),
            std::fs::read(tmp.path().join("b").join(file)).unwrap(),
            "{file}"
        );
    }

    // The page: both graphs and the map inline, a summary per abstract state.
    let html = std::fs::read_to_string(tmp.path().join("a/index.html")).unwrap();
    assert!(html.matches("<svg").count() >= 3);
    for n in &e.shielded.nodes {
        assert!(html.contains(&format!("<b>S{}</b>", n.id)), "no summary of S{}", n.id);
    }
    for file in ["graph-alone.svg", "graph-shielded.svg", "risk-alone.safetensors", "risk-shielded.safetensors"] {
        assert!(tmp.path().join("a").join(file).exists(), "{file}");
    }
    in_a_browser(&tmp.path().join("a/index.html"), &e);
}

/// The page in headless Chromium (Debian's `chromium`, which `.ci/run` installs): it loads
/// without a console error, its DOM holds both graphs and the map, and it renders.
fn in_a_browser(page: &std::path::Path, e: &Explanation) {
    let chromium = |args: &[&str]| {
        std::process::Command::new("chromium")
            .args(["--headless", "--no-sandbox", "--disable-gpu", "--enable-logging=stderr", "--v=0"])
            .args(args)
            .arg(format!("file://{}", page.display()))
            .output()
            .expect("chromium is required for the page test (.ci/run installs Debian's chromium)")
    };
    let dom = chromium(&["--dump-dom"]);
    assert!(dom.status.success(), "{}", String::from_utf8_lossy(&dom.stderr));
    let (html, log) = (String::from_utf8_lossy(&dom.stdout), String::from_utf8_lossy(&dom.stderr));
    assert!(!log.lines().any(|l| l.contains(":CONSOLE(")), "console messages: {log}");
    assert_eq!(html.matches("<svg").count(), 3, "two graphs and the map");
    assert!(html.contains("class=\"node\""), "the graphs have no nodes");
    for n in &e.shielded.nodes {
        assert!(html.contains(&format!("S{}: ", n.id)), "S{} is not drawn", n.id);
    }
    let shot = page.with_file_name("page.png");
    let out = chromium(&["--window-size=1280,2400", &format!("--screenshot={}", shot.display())]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let png = std::fs::read(&shot).unwrap();
    assert!(png.starts_with(b"\x89PNG") && png.len() > 50_000, "a {}-byte screenshot", png.len());
}
