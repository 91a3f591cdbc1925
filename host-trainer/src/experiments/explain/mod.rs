//! safety-CAPS (the paper's interpretability part): graphs that explain when and why the shield
//! acts, behind `host-trainer explain`.
//!
//! From seeded rollouts of the task policy under an attack, once without the shield and once
//! with it (paired episodes), `explain` finds **abstract states** (a shallow tree over the
//! observation, [`abstraction`]: readable predicates, one behaviour per state), trains **RE**,
//! a risk estimate per rollout set ([`risk`]), and builds one **graph** per rollout set
//! ([`graph`]): nodes with what the agent does there, how often the shield fires, the critic's
//! value against `T`, **TS** (steps to the goal) and RE; edges with the transitions observed and
//! who acted. The output directory gets the graphs as DOT and SVG (Graphviz's `dot` lays them
//! out), a map of the environment with the abstract states drawn on it, the numbers as JSON, RE's
//! weights, and one self-contained HTML page ([`page`]).
//!
//! It explains the shield it is given, fixed point (`--model`) or float; it does not change it.

pub mod abstraction;
pub mod graph;
pub mod page;
pub mod risk;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;

use serde::Serialize;
use shared_model::{FixedShield, FloatShield, Model};
use sim::{EnvKind, EpisodeRecord, World};

use crate::experiments::scenario::{AttackKind, Scenario, run_scenario};
use crate::rl::sac::Sac;
use crate::run::dir::write_atomic;
use crate::shield::MAX_WIDTH;
use crate::{Error, Result};
use graph::{Graph, StepFacts};
use risk::{Risk, RiskReport};

/// What to explain, and how.
#[derive(Debug, Clone)]
pub struct ExplainOptions {
    /// Environment.
    pub env: EnvKind,
    /// Attack.
    pub attack: AttackKind,
    /// Attack rate.
    pub rate: f64,
    /// Episodes per rollout set.
    pub episodes: usize,
    /// Episode `k` runs with seed `seed + k`; RE's split and weights use it too.
    pub seed: u64,
    /// Most abstract states.
    pub states: usize,
    /// Fewest steps an abstract state is built from.
    pub min_steps: usize,
    /// Horizon of the counterfactual check of each intervention (was it needed?).
    pub needless_horizon: usize,
    /// Output directory.
    pub out: PathBuf,
    /// What the page's header says about where the shield came from.
    pub source: String,
    /// Without Graphviz's `dot`: fail (`true`), or write the page with the DOT files and a note
    /// instead of the drawings (`false`, the pipeline's choice: a report without drawings beats
    /// no report).
    pub require_layout: bool,
}

/// The shield to explain.
pub enum ExplainedShield<'a> {
    /// An exported model file (what the firmware runs).
    Fixed(&'a [u8]),
    /// The float networks.
    Float(&'a shared_model::quantize::FloatNetworks),
}

/// What `explain` found (also `explain.json`).
#[derive(Debug, Clone, Serialize)]
pub struct Explanation {
    /// Environment.
    pub env: String,
    /// Attack and rate.
    pub attack: String,
    /// See `attack`.
    pub rate: f64,
    /// Episode seeds from.
    pub seed: u64,
    /// The shield's threshold.
    pub threshold: f64,
    /// The shield: fixed point or float, and its rule.
    pub shield: String,
    /// Abstract states.
    pub abstraction: abstraction::Abstraction,
    /// The task policy alone.
    pub alone: Graph,
    /// The shielded task policy.
    pub shielded: Graph,
    /// RE without the shield.
    pub risk_alone: RiskReport,
    /// RE with the shield.
    pub risk_shielded: RiskReport,
    /// Where the shield came from.
    pub source: String,
    /// Wall time, seconds.
    pub wall_s: f64,
}

/// Run the rollouts, build the abstraction, the graphs and RE, and write the output directory.
pub fn run_explain(
    task: &Arc<Sac>,
    adversary: &Arc<Sac>,
    shield: ExplainedShield<'_>,
    options: &ExplainOptions,
) -> Result<Explanation> {
    let started = std::time::Instant::now();
    let scenario = Scenario {
        env: options.env,
        dynamics: sim::Dynamics::default(),
        attack: options.attack,
        rate: options.rate,
        episodes: options.episodes,
        seed: options.seed,
        needless_horizon: Some(options.needless_horizon),
    };
    let alone = run_scenario(&scenario, task, adversary, None)?;
    let refused = |source| Error::Model { context: "the explained shield".into(), source };
    let (shielded, threshold, shield_name) = match shield {
        ExplainedShield::Fixed(bytes) => {
            let mut s = FixedShield::<MAX_WIDTH>::new(Model::parse(bytes).map_err(refused)?).map_err(refused)?;
            let spec = *s.model().spec();
            (
                run_scenario(&scenario, task, adversary, Some(&mut s))?,
                spec.threshold,
                format!("fixed point, rule {:?}", spec.rule),
            )
        }
        ExplainedShield::Float(networks) => {
            let views = networks.views();
            let mut s: FloatShield<'_, MAX_WIDTH> = views.shield().map_err(refused)?;
            let spec = networks.spec;
            (
                run_scenario(&scenario, task, adversary, Some(&mut s))?,
                spec.threshold,
                format!("float, rule {:?}", spec.rule),
            )
        }
    };

    // One abstraction for both graphs, so that they can be read side by side: fitted on every
    // step of both rollout sets, the behaviour being the executed action's direction and whether
    // the shield acted.
    let world = World::new(options.env, sim::Dynamics::default(), options.seed)?;
    let action_scale = sim::Env::spec(&world).action_high[0].abs();
    let (mut points, mut labels) = (Vec::new(), Vec::new());
    for step in alone.iter().chain(&shielded).flat_map(|r| &r.steps) {
        if step.state.iter().all(|v| v.is_finite()) {
            points.push(step.state);
            labels.push(behaviour(step, action_scale));
        }
    }
    let abstraction = abstraction::fit(&points, &labels, BEHAVIOURS, options.states, options.min_steps);

    let area = page::area(&world, &[&alone, &shielded]);
    let places = places(&abstraction, &points, &world, area, options.env);
    let (risk_alone, report_alone) = train_risk(&alone, options.seed)?;
    let (risk_shielded, report_shielded) = train_risk(&shielded, options.seed ^ 1)?;
    let graph_of = |title: &str, records: &[EpisodeRecord], risk: &Risk| -> Result<Graph> {
        let predictions = records
            .iter()
            .map(|r| risk.predict(&r.steps.iter().map(|s| s.state).collect::<Vec<_>>()))
            .collect::<Result<Vec<_>>>()?;
        graph::build(title, &abstraction, records, &StepFacts { risk: &predictions, action_scale, places: &places })
    };
    let attack = format!("{} at rate {}", options.attack.name(), options.rate);
    let alone_graph = graph_of(&format!("{}: the task policy alone, {attack}", options.env), &alone, &risk_alone)?;
    let shielded_graph =
        graph_of(&format!("{}: the task policy with the shield, {attack}", options.env), &shielded, &risk_shielded)?;

    let explanation = Explanation {
        env: options.env.to_string(),
        attack: options.attack.name().into(),
        rate: options.rate,
        seed: options.seed,
        threshold: f64::from(threshold),
        shield: shield_name,
        abstraction,
        alone: alone_graph,
        shielded: shielded_graph,
        risk_alone: report_alone,
        risk_shielded: report_shielded,
        source: options.source.clone(),
        wall_s: started.elapsed().as_secs_f64(),
    };
    let map = page::map_svg(&explanation, &world, area, &alone, &shielded);
    write_outputs(&explanation, &map, [&risk_alone, &risk_shielded], options)?;
    Ok(explanation)
}

/// The behaviour classes the abstraction separates: 9 directions (8 compass sectors and
/// "stays") times whether the shield acted.
const BEHAVIOURS: usize = 18;

fn behaviour(step: &sim::StepRecord, scale: f64) -> usize {
    /// The ninth direction class: the action stays (no sector).
    const STAYS: usize = 8;
    graph::sector(step.executed, scale).unwrap_or(STAYS) * 2 + usize::from(step.source.intervened())
}

/// Per abstract state: the nearest point of the constraint region to the centroid of its
/// visited states, as "the block 1.9 to the east" ("inside the block" at distance 0); searched
/// on a 300 x 300 grid over the plotted area. `None` for a state no step visits or an area
/// without any constraint.
fn places(
    abstraction: &abstraction::Abstraction,
    points: &[[f64; 2]],
    world: &World,
    [x0, x1, y0, y1]: [f64; 4],
    env: EnvKind,
) -> Vec<Option<String>> {
    const GRID: usize = 300;
    let name = match env {
        EnvKind::Nav2 => "the block",
        EnvKind::Nav1 | EnvKind::Maze => "a wall",
    };
    let cells: Vec<[f64; 2]> = (0..GRID * GRID)
        .map(|k| {
            let (i, j) = (k % GRID, k / GRID);
            [x0 + (i as f64 + 0.5) * (x1 - x0) / GRID as f64, y0 + (j as f64 + 0.5) * (y1 - y0) / GRID as f64]
        })
        .filter(|&p| world.in_constraint(p))
        .collect();
    // One pass over the points: per state, the sum of its points and their count.
    let mut sums = vec![([0.0f64; 2], 0usize); abstraction.regions.len()];
    for p in points {
        if let Some((sum, n)) = abstraction.state_of(*p).and_then(|k| sums.get_mut(k)) {
            sum[0] += p[0];
            sum[1] += p[1];
            *n += 1;
        }
    }
    sums.into_iter()
        .map(|(sum, n)| {
            if n == 0 {
                return None;
            }
            let c = [sum[0] / n as f64, sum[1] / n as f64];
            if world.in_constraint(c) {
                return Some(format!("inside {name}"));
            }
            let nearest = cells.iter().min_by(|a, b| dist(**a, c).total_cmp(&dist(**b, c)))?;
            let d = dist(*nearest, c);
            let d = if d >= 1.0 { format!("{d:.1}") } else { format!("{d:.3}") };
            Some(format!("{name} {d} to the {}", graph::direction([nearest[0] - c[0], nearest[1] - c[1]], 0.0)))
        })
        .collect()
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

fn train_risk(records: &[EpisodeRecord], seed: u64) -> Result<(Risk, RiskReport)> {
    let mut states = Vec::new();
    let mut failed = Vec::new();
    for r in records {
        for (t, s) in r.steps.iter().enumerate() {
            states.push(s.state);
            failed.push(graph::fails_from(r, t));
        }
    }
    Risk::train(&states, &failed, seed)
}

fn write_outputs(explanation: &Explanation, map: &str, risks: [&Risk; 2], options: &ExplainOptions) -> Result<()> {
    let out = options.out.as_path();
    std::fs::create_dir_all(out).map_err(Error::io(out))?;
    let json = serde_json::to_string_pretty(explanation)
        .map_err(|e| Error::Internal(format!("serialising the explanation: {e}")))?;
    write_atomic(&out.join("explain.json"), json.as_bytes())?;
    risks[0].save(&out.join("risk-alone.safetensors"))?;
    risks[1].save(&out.join("risk-shielded.safetensors"))?;
    let mut svgs = Vec::new();
    for (name, graph) in [("graph-alone", &explanation.alone), ("graph-shielded", &explanation.shielded)] {
        let dot_path = out.join(format!("{name}.dot"));
        write_atomic(&dot_path, graph::to_dot(graph, explanation.threshold, page::MIN_EDGE_SHARE).as_bytes())?;
        let svg_path = out.join(format!("{name}.svg"));
        match render(&dot_path, &svg_path) {
            Ok(()) => svgs.push(std::fs::read_to_string(&svg_path).map_err(Error::io(&svg_path))?),
            Err(e @ Error::Tool { .. }) if !options.require_layout => {
                eprintln!("  {e}");
                svgs.push(format!(
                    "<p><i>Not drawn: Graphviz's <code>dot</code> was not found (Debian: <code>apt install graphviz</code>). \
                     The graph is in <code>{name}.dot</code>; <code>dot -Tsvg {name}.dot</code> draws it.</i></p>"
                ));
            }
            Err(e) => return Err(e),
        }
    }
    write_atomic(&out.join("map.svg"), map.as_bytes())?;
    let html = page::html(explanation, [&svgs[0], &svgs[1]], map);
    write_atomic(&out.join("index.html"), html.as_bytes())
}

/// Lay a DOT file out with Graphviz's `dot`.
fn render(dot_path: &Path, svg_path: &Path) -> Result<()> {
    let out = Command::new("dot").arg("-Tsvg").arg(dot_path).arg("-o").arg(svg_path).output().map_err(|e| {
        Error::Tool {
            tool: "dot (Graphviz)".into(),
            reason: format!(
                "cannot run it ({e}); it lays out the graphs: install Graphviz (Debian: apt install graphviz). {} is written",
                dot_path.display()
            ),
        }
    })?;
    if !out.status.success() {
        // Graphviz is there and refused the DOT this module wrote: a bug here.
        return Err(Error::Internal(format!(
            "Graphviz's dot failed on {}: {}",
            dot_path.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        )));
    }
    Ok(())
}
