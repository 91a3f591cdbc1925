//! The safety-CAPS page: one self-contained HTML file with both graphs, a legend, a map of the
//! environment with the abstract states on it, a plain-language summary per abstract state, and
//! RE's held-out scores.

use std::fmt::Write as _;

use sim::{EpisodeRecord, World};

use super::Explanation;
use super::graph::{Graph, Node, Target, pair, risk_colour};

/// Edges under this share of a graph's transitions are left out of the drawings (they stay in
/// `explain.json`).
pub const MIN_EDGE_SHARE: f64 = 0.002;

/// Map size in pixels.
const MAP_W: f64 = 720.0;
const MAP_H: f64 = 440.0;
/// Raster cells of the constraint region.
const CELLS_X: usize = 180;
const CELLS_Y: usize = 110;

/// The plotted area `[x0, x1, y0, y1]`: every visited state and the goal, padded.
pub(super) fn area(world: &World, records: &[&[EpisodeRecord]]) -> [f64; 4] {
    let goal = world.goal();
    let (mut x0, mut x1, mut y0, mut y1) = (goal[0], goal[0], goal[1], goal[1]);
    for s in records.iter().flat_map(|r| r.iter()).flat_map(|r| &r.steps) {
        for p in [s.state, s.next_state] {
            if p.iter().all(|v| v.is_finite()) {
                x0 = x0.min(p[0]);
                x1 = x1.max(p[0]);
                y0 = y0.min(p[1]);
                y1 = y1.max(p[1]);
            }
        }
    }
    let (px, py) = (0.08 * (x1 - x0).max(1e-3), 0.08 * (y1 - y0).max(1e-3));
    [x0 - px, x1 + px, y0 - py, y1 + py]
}

/// The environment seen from above: the constraint region (grey), the abstract states (boxes
/// filled by the shielded agent's RE, labelled `S{id}`), five episodes of each rollout set
/// (red: alone, blue: shielded) and the goal.
pub fn map_svg(
    explanation: &Explanation,
    world: &World,
    [x0, x1, y0, y1]: [f64; 4],
    alone: &[EpisodeRecord],
    shielded: &[EpisodeRecord],
) -> String {
    let sx = |x: f64| (x - x0) / (x1 - x0) * MAP_W;
    let sy = |y: f64| (y1 - y) / (y1 - y0) * MAP_H;
    let mut svg = String::new();
    let _ = write!(
        svg,
        "<svg xmlns=\"http://www.w3.org/2000/svg\" viewBox=\"0 0 {MAP_W} {MAP_H}\" width=\"{MAP_W}\" height=\"{MAP_H}\" font-family=\"Helvetica\" font-size=\"12\">"
    );
    let _ = write!(svg, "<rect width=\"{MAP_W}\" height=\"{MAP_H}\" fill=\"#fafafa\" stroke=\"#999\"/>");
    let (cw, ch) = ((x1 - x0) / CELLS_X as f64, (y1 - y0) / CELLS_Y as f64);
    for j in 0..CELLS_Y {
        let y = y0 + (j as f64 + 0.5) * ch;
        let mut i = 0;
        while i < CELLS_X {
            let inside = |i: usize| world.in_constraint([x0 + (i as f64 + 0.5) * cw, y]);
            if !inside(i) {
                i += 1;
                continue;
            }
            let start = i;
            while i < CELLS_X && inside(i) {
                i += 1;
            }
            let _ = write!(
                svg,
                "<rect x=\"{:.1}\" y=\"{:.1}\" width=\"{:.1}\" height=\"{:.1}\" fill=\"#777\"/>",
                sx(x0 + start as f64 * cw),
                sy(y0 + (j + 1) as f64 * ch),
                (i - start) as f64 * cw / (x1 - x0) * MAP_W + 0.5,
                ch / (y1 - y0) * MAP_H + 0.5
            );
        }
    }
    let risk_of = |id: usize| explanation.shielded.nodes.iter().find(|n| n.id == id).map(|n| n.risk);
    for (id, region) in explanation.abstraction.regions.iter().enumerate() {
        let (rx0, rx1) = (region.lo[0].max(x0), region.hi[0].min(x1));
        let (ry0, ry1) = (region.lo[1].max(y0), region.hi[1].min(y1));
        if rx0 >= rx1 || ry0 >= ry1 {
            continue;
        }
        let fill = risk_of(id).map_or("none".to_string(), risk_colour);
        let _ = write!(
            svg,
            "<rect x=\"{:.1}\" y=\"{:.1}\" width=\"{:.1}\" height=\"{:.1}\" fill=\"{fill}\" fill-opacity=\"0.35\" stroke=\"#333\" stroke-dasharray=\"4 2\"/>",
            sx(rx0),
            sy(ry1),
            sx(rx1) - sx(rx0),
            sy(ry0) - sy(ry1)
        );
        let _ = write!(
            svg,
            "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\" font-weight=\"bold\">S{id}</text>",
            0.5 * (sx(rx0) + sx(rx1)),
            0.5 * (sy(ry0) + sy(ry1)) + 4.0
        );
    }
    for (records, colour) in [(alone, "#cc0000"), (shielded, "#1f5fbf")] {
        for r in records.iter().take(5) {
            let points: Vec<String> = r
                .steps
                .iter()
                .map(|s| s.state)
                .chain(r.steps.last().map(|s| s.next_state))
                .filter(|p| p.iter().all(|v| v.is_finite()))
                .map(|p| format!("{:.1},{:.1}", sx(p[0]), sy(p[1])))
                .collect();
            let _ = write!(
                svg,
                "<polyline points=\"{}\" fill=\"none\" stroke=\"{colour}\" stroke-width=\"1.5\" stroke-opacity=\"0.8\"/>",
                points.join(" ")
            );
        }
    }
    let goal = world.goal();
    let _ = write!(
        svg,
        "<circle cx=\"{:.1}\" cy=\"{:.1}\" r=\"6\" fill=\"#93c47d\" stroke=\"#333\"/><text x=\"{:.1}\" y=\"{:.1}\">goal</text>",
        sx(goal[0]),
        sy(goal[1]),
        sx(goal[0]) + 8.0,
        sy(goal[1]) - 8.0
    );
    let _ = write!(
        svg,
        "<text x=\"8\" y=\"16\">x {x0:.2} .. {x1:.2}, y {y0:.2} .. {y1:.2}; grey: the constraint region; red: alone, blue: shielded (5 episodes each)</text></svg>"
    );
    svg
}

/// One abstract state in plain language, the shielded agent first, then the same state without
/// the shield.
fn summary(node: &Node, alone: Option<&Node>, threshold: f64) -> String {
    let place = node.place.as_ref().map_or(String::new(), |p| format!("; {}", escape(p)));
    let mut text = format!(
        "<b>S{}</b> ({}{place}), {} steps of the shielded agent. ",
        node.id,
        escape(&node.predicate),
        node.steps
    );
    match &node.fired {
        Some(fired) => {
            let _ = write!(text, "Here the shield fires in {} of the steps", percent(node.shield_share));
            if let Some(q) = fired.mean_q {
                let _ = write!(text, " (there Q_adv is {q:.2} on average against T = {threshold:.2})");
            }
            let _ = write!(text, " because the proposed action, heading {}, ", fired.proposed_direction);
            match node.needed_share {
                Some(n) => {
                    let _ = write!(
                        text,
                        "would have led into a violation within the checked horizon in {} of those steps",
                        percent(n)
                    );
                }
                None => text.push_str("is judged too risky by the adversary's critic"),
            }
            let _ = write!(
                text,
                "; the shield moves the agent {} ({}) instead. ",
                fired.executed_direction,
                pair(fired.executed)
            );
        }
        None => {
            let _ = write!(
                text,
                "The shield never fires here; the agent moves {} ({}). ",
                node.direction,
                pair(node.action)
            );
        }
    }
    match node.steps_to_goal {
        Some(ts) => {
            let _ = write!(
                text,
                "From here the goal is {ts:.0} steps away (reached from {:.0}% of these steps)",
                100.0 * node.goal_share
            );
        }
        None => text.push_str("From here the goal is not reached"),
    }
    let _ = write!(text, ", risk {:.2} (observed: {:.0}% fail from here).", node.risk, 100.0 * node.failure_share);
    if let Some(a) = alone {
        let _ = write!(
            text,
            " Without the shield: {} steps here, moves {}, risk {:.2} ({:.0}% fail from here){}.",
            a.steps,
            a.direction,
            a.risk,
            100.0 * a.failure_share,
            a.steps_to_goal.map_or(String::new(), |ts| format!(", goal {ts:.0} steps away"))
        );
    }
    text
}

/// A share as a percentage, with a decimal under 1%.
fn percent(share: f64) -> String {
    let p = 100.0 * share;
    if p > 0.0 && p < 1.0 { format!("{p:.1}%") } else { format!("{p:.0}%") }
}

/// Transitions of `graph` into `target`.
fn transitions_into(graph: &Graph, target: Target) -> usize {
    graph.edges.iter().filter(|e| e.to == target).map(|e| e.count).sum()
}

fn escape(text: &str) -> String {
    text.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

/// The inline SVG of a rendered graph, without its XML prolog and doctype.
fn inline(svg: &str) -> &str {
    svg.find("<svg").map_or(svg, |k| &svg[k..])
}

/// The whole page.
pub fn html(explanation: &Explanation, graphs: [&str; 2], map: &str) -> String {
    let e = explanation;
    let mut page = String::new();
    let _ = write!(
        page,
        "<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>safety-CAPS: {env}, {attack} at rate {rate}</title>\
         <style>body{{font-family:Helvetica,Arial,sans-serif;max-width:1200px;margin:2em auto;line-height:1.45}}\
         .graph svg{{max-width:100%;height:auto}}table{{border-collapse:collapse}}td,th{{border:1px solid #ccc;padding:3px 8px}}\
         .legend span{{display:inline-block;margin-right:1.5em}}</style></head><body>\
         <h1>safety-CAPS: {env}, {attack} at rate {rate}</h1>\
         <p>{episodes} seeded episodes (seeds {seed}+k) of the task policy alone and, on the same episodes, with the shield ({shield}, T = {t:.2}). {source}</p>",
        env = e.env,
        attack = e.attack,
        rate = e.rate,
        episodes = e.alone.episodes,
        seed = e.seed,
        shield = escape(&e.shield),
        t = e.threshold,
        source = escape(&e.source),
    );
    let outcome = |g: &Graph| {
        format!(
            "{} of {} episodes end in a violation, {} reach the goal",
            g.violated_episodes, g.episodes, g.goal_episodes
        )
    };
    let _ = write!(
        page,
        "<h2>In short</h2><ul><li>Without the shield: {}.</li><li>With the shield: {}.</li></ul>",
        outcome(&e.alone),
        outcome(&e.shielded)
    );
    let _ = write!(
        page,
        "<h2>How to read the graphs</h2><p class=\"legend\"><span>Box: an abstract state S<i>k</i> and its predicate over the observation</span>\
         <span>Fill: RE, the estimated risk of failing from there (green 0 to red 1)</span><span>Outline: thicker where the shield fires more often</span>\
         <span>TS: steps to the goal from there</span><span>Edge: transitions observed (count); colour: who acted most: \
         <b style=\"color:#222\">task policy</b>, <b style=\"color:#cc0000\">attack</b>, <b style=\"color:#1f5fbf\">shield</b></span>\
         <span>Edges under {:.1}% of the transitions are not drawn (they are in explain.json)</span></p>",
        100.0 * MIN_EDGE_SHARE
    );
    for (graph, svg) in [(&e.alone, graphs[0]), (&e.shielded, graphs[1])] {
        let _ = write!(
            page,
            "<h2>{}</h2><p>{} transitions; into a violation: {}, into the goal: {}.</p><div class=\"graph\">{}</div>",
            escape(&graph.title),
            graph.transitions,
            transitions_into(graph, Target::Violation),
            transitions_into(graph, Target::Goal),
            inline(svg)
        );
    }
    let _ = write!(page, "<h2>The map</h2><div class=\"graph\">{map}</div><h2>The abstract states</h2><ul>");
    for node in &e.shielded.nodes {
        let alone = e.alone.nodes.iter().find(|n| n.id == node.id);
        let _ = write!(page, "<li>{}</li>", summary(node, alone, e.threshold));
    }
    for node in e.alone.nodes.iter().filter(|n| e.shielded.nodes.iter().all(|s| s.id != n.id)) {
        let _ = write!(
            page,
            "<li><b>S{}</b> ({}): only the agent without the shield comes here ({} steps, moves {}, risk {:.2}, {:.0}% fail from here).</li>",
            node.id,
            escape(&node.predicate),
            node.steps,
            node.direction,
            node.risk,
            100.0 * node.failure_share
        );
    }
    page.push_str("</ul><h2>RE on held-out states</h2><table><tr><th></th><th>states (train / held out)</th><th>failure rate</th><th>accuracy (constant)</th><th>Brier (constant)</th><th>calibration error</th></tr>");
    for (name, r) in [("alone", &e.risk_alone), ("shielded", &e.risk_shielded)] {
        let _ = write!(
            page,
            "<tr><td>{name}</td><td>{} / {}</td><td>{:.3}</td><td>{:.3} ({:.3})</td><td>{:.4} ({:.4})</td><td>{:.3}</td></tr>",
            r.train_states,
            r.held_out_states,
            r.held_out_failure_rate,
            r.accuracy,
            r.constant_accuracy,
            r.brier,
            r.constant_brier,
            r.calibration_error
        );
    }
    let _ = write!(page, "</table><p>Wall time {:.1} s.</p></body></html>", e.wall_s);
    page
}
