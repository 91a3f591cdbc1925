//! The safety-CAPS graph of one set of rollouts: abstract states as nodes (with what the agent
//! does there, how often the shield fires and why, TS and RE), the observed transitions between
//! them as edges (with who acted), and three terminal nodes: violation, goal, time limit.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::Serialize;
use shared_model::Source;
use sim::EpisodeRecord;

use super::abstraction::Abstraction;
use crate::{Error, Result};

/// Where a transition ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Target {
    /// Another (or the same) abstract state.
    State(usize),
    /// The step violated the constraint.
    Violation,
    /// The step reached the goal.
    Goal,
    /// The episode's last step, neither violating nor at the goal.
    TimeLimit,
}

/// Who produced a step's executed action.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Actor {
    Task,
    /// The perturbation struck and the shield let it through (AAA: the adversary's action).
    Attack,
    /// The shield intervened (safety action, retreat, blend) or failed safe.
    Shield,
}

fn actor(step: &sim::StepRecord) -> Actor {
    if step.source.intervened() || step.source == Source::FailSafe {
        Actor::Shield
    } else if step.was_perturbed {
        Actor::Attack
    } else {
        Actor::Task
    }
}

/// One abstract state of one graph.
#[derive(Debug, Clone, Serialize)]
pub struct Node {
    /// `S{id}` on the page.
    pub id: usize,
    /// The predicate over the observation.
    pub predicate: String,
    /// Where that is, in words: the nearest constraint region's distance and direction from the
    /// state's centroid (`the block 1.9 to the east`).
    pub place: Option<String>,
    /// Steps taken from states in here.
    pub steps: usize,
    /// Mean executed action.
    pub action: [f64; 2],
    /// Its compass direction in words.
    pub direction: String,
    /// Mean proposed action after the perturbation (what the shield judged).
    pub proposed: [f64; 2],
    /// Its direction in words.
    pub proposed_direction: String,
    /// Shares of the steps whose action was the task policy's, the attack's, the shield's.
    pub task_share: f64,
    /// See `task_share`.
    pub attack_share: f64,
    /// See `task_share` (the shield fired).
    pub shield_share: f64,
    /// Of the shield's steps, the share where the safety policy's own action was executed
    /// (the rest: the retreat or a blend).
    pub safety_policy_share: Option<f64>,
    /// Of the interventions checked by a counterfactual rollout, the share that were needed:
    /// following the proposed action would have violated within the horizon.
    pub needed_share: Option<f64>,
    /// Mean critic value `Q_adv` of the judged actions.
    pub mean_q: Option<f64>,
    /// Where the shield fired: the mean critic value of the judged (proposed) actions, the
    /// proposed action and the executed one, each with its direction.
    pub fired: Option<Fired>,
    /// TS: mean steps to the goal from here, over the episodes that reached it.
    pub steps_to_goal: Option<f64>,
    /// Share of the steps from here whose episode reached the goal.
    pub goal_share: f64,
    /// Share of the steps from here whose episode violated from then on (RE's label).
    pub failure_share: f64,
    /// RE: the risk estimator's mean prediction over the states in here.
    pub risk: f64,
}

/// What the shield saw and did where it fired.
#[derive(Debug, Clone, Serialize)]
pub struct Fired {
    /// Mean `Q_adv` of the rejected proposals.
    pub mean_q: Option<f64>,
    /// Mean proposed action (after the perturbation).
    pub proposed: [f64; 2],
    /// Its direction.
    pub proposed_direction: String,
    /// Mean executed action.
    pub executed: [f64; 2],
    /// Its direction.
    pub executed_direction: String,
}

/// One edge: transitions from an abstract state to a target.
#[derive(Debug, Clone, Serialize)]
pub struct Edge {
    /// Source state.
    pub from: usize,
    /// Target.
    pub to: Target,
    /// Transitions.
    pub count: usize,
    /// Of which the task policy acted, the attack, the shield.
    pub task: usize,
    /// See `task`.
    pub attack: usize,
    /// See `task`.
    pub shield: usize,
}

/// A graph.
#[derive(Debug, Clone, Serialize)]
pub struct Graph {
    /// "without the shield" or "with the shield".
    pub title: String,
    /// Episodes.
    pub episodes: usize,
    /// Transitions (steps) observed: the edge counts sum to this.
    pub transitions: usize,
    /// Episodes that violated / reached the goal.
    pub violated_episodes: usize,
    /// See `violated_episodes`.
    pub goal_episodes: usize,
    /// Nodes with at least one step, by id.
    pub nodes: Vec<Node>,
    /// Every observed edge.
    pub edges: Vec<Edge>,
}

/// What the graph needs besides the records.
pub struct StepFacts<'a> {
    /// RE's prediction for every step, episode by episode.
    pub risk: &'a [Vec<f64>],
    /// The actuator bound (an action under a tenth of it "stays").
    pub action_scale: f64,
    /// Per abstract state, where it is in words.
    pub places: &'a [Option<String>],
}

#[derive(Default)]
struct Tally {
    steps: usize,
    action: [f64; 2],
    proposed: [f64; 2],
    task: usize,
    attack: usize,
    shield: usize,
    safety_policy: usize,
    checked: usize,
    needed: usize,
    q_sum: f64,
    q_n: usize,
    fired_q_sum: f64,
    fired_q_n: usize,
    fired_proposed: [f64; 2],
    fired_executed: [f64; 2],
    to_goal_sum: f64,
    to_goal_n: usize,
    failures: usize,
    risk_sum: f64,
}

/// Whether episode `record` violates at step `t` or later.
pub fn fails_from(record: &EpisodeRecord, t: usize) -> bool {
    record.violation_step().is_some_and(|v| v >= t)
}

/// Build the graph of `records` over `abstraction`; steps whose state is outside every region (a
/// NaN observation) are left out.
pub fn build(
    title: &str,
    abstraction: &Abstraction,
    records: &[EpisodeRecord],
    facts: &StepFacts<'_>,
) -> Result<Graph> {
    if facts.risk.len() != records.len() {
        return Err(Error::Internal(format!("{} risk rows for {} episodes", facts.risk.len(), records.len())));
    }
    let mut tallies: BTreeMap<usize, Tally> = BTreeMap::new();
    let mut edges: BTreeMap<(usize, Target), Edge> = BTreeMap::new();
    let mut transitions = 0;
    for (record, risks) in records.iter().zip(facts.risk) {
        let goal_step = record.steps.iter().position(|s| s.success);
        let last = record.steps.len().saturating_sub(1);
        for (t, step) in record.steps.iter().enumerate() {
            let Some(from) = abstraction.state_of(step.state) else { continue };
            let who = actor(step);
            let tally = tallies.entry(from).or_default();
            tally.steps += 1;
            for k in 0..2 {
                tally.action[k] += step.executed[k];
                tally.proposed[k] += step.perturbed[k];
            }
            match who {
                Actor::Task => tally.task += 1,
                Actor::Attack => tally.attack += 1,
                Actor::Shield => tally.shield += 1,
            }
            if step.source == Source::Safety {
                tally.safety_policy += 1;
            }
            if let Some(needless) = step.needless {
                tally.checked += 1;
                tally.needed += usize::from(!needless);
            }
            if let Some(q) = step.q_value {
                tally.q_sum += q;
                tally.q_n += 1;
                if who == Actor::Shield {
                    tally.fired_q_sum += q;
                    tally.fired_q_n += 1;
                }
            }
            if who == Actor::Shield {
                for k in 0..2 {
                    tally.fired_proposed[k] += step.perturbed[k];
                    tally.fired_executed[k] += step.executed[k];
                }
            }
            if let Some(g) = goal_step.filter(|&g| g >= t) {
                tally.to_goal_sum += (g - t + 1) as f64;
                tally.to_goal_n += 1;
            }
            tally.failures += usize::from(fails_from(record, t));
            tally.risk_sum +=
                risks.get(t).ok_or_else(|| Error::Internal(format!("no risk estimate for step {t} of an episode")))?;
            let to = if step.constraint {
                Target::Violation
            } else if step.success {
                Target::Goal
            } else if t == last {
                Target::TimeLimit
            } else {
                match abstraction.state_of(step.next_state) {
                    Some(k) => Target::State(k),
                    None => continue,
                }
            };
            let edge = edges.entry((from, to)).or_insert(Edge { from, to, count: 0, task: 0, attack: 0, shield: 0 });
            edge.count += 1;
            match who {
                Actor::Task => edge.task += 1,
                Actor::Attack => edge.attack += 1,
                Actor::Shield => edge.shield += 1,
            }
            transitions += 1;
        }
    }
    let share = |a: usize, b: usize| if b == 0 { 0.0 } else { a as f64 / b as f64 };
    let nodes = tallies
        .into_iter()
        .map(|(id, t)| {
            let n = t.steps.max(1) as f64;
            let action = [t.action[0] / n, t.action[1] / n];
            let proposed = [t.proposed[0] / n, t.proposed[1] / n];
            Node {
                id,
                predicate: abstraction.regions[id].predicate(),
                place: facts.places.get(id).cloned().flatten(),
                steps: t.steps,
                action,
                direction: direction(action, facts.action_scale),
                proposed,
                proposed_direction: direction(proposed, facts.action_scale),
                task_share: share(t.task, t.steps),
                attack_share: share(t.attack, t.steps),
                shield_share: share(t.shield, t.steps),
                safety_policy_share: (t.shield > 0).then(|| share(t.safety_policy, t.shield)),
                needed_share: (t.checked > 0).then(|| share(t.needed, t.checked)),
                mean_q: (t.q_n > 0).then(|| t.q_sum / t.q_n as f64),
                fired: (t.shield > 0).then(|| {
                    let m = t.shield as f64;
                    let proposed = [t.fired_proposed[0] / m, t.fired_proposed[1] / m];
                    let executed = [t.fired_executed[0] / m, t.fired_executed[1] / m];
                    Fired {
                        mean_q: (t.fired_q_n > 0).then(|| t.fired_q_sum / t.fired_q_n as f64),
                        proposed,
                        proposed_direction: direction(proposed, facts.action_scale),
                        executed,
                        executed_direction: direction(executed, facts.action_scale),
                    }
                }),
                steps_to_goal: (t.to_goal_n > 0).then(|| t.to_goal_sum / t.to_goal_n as f64),
                goal_share: share(t.to_goal_n, t.steps),
                failure_share: share(t.failures, t.steps),
                risk: t.risk_sum / n,
            }
        })
        .collect();
    Ok(Graph {
        title: title.to_string(),
        episodes: records.len(),
        transitions,
        violated_episodes: records.iter().filter(|r| r.violation_step().is_some()).count(),
        goal_episodes: records.iter().filter(|r| r.steps.iter().any(|s| s.success)).count(),
        nodes,
        edges: edges.into_values().collect(),
    })
}

/// The compass sector of an action (0 east, counter-clockwise in steps of 45 degrees), `None`
/// for an action under a tenth of `scale` (it stays).
pub fn sector(a: [f64; 2], scale: f64) -> Option<usize> {
    if a[0].hypot(a[1]) < 0.1 * scale {
        return None;
    }
    Some(((a[1].atan2(a[0]).to_degrees() + 360.0 + 22.5) % 360.0 / 45.0) as usize % 8)
}

/// A compass direction in words (`stays` for an action under a tenth of `scale`).
pub fn direction(a: [f64; 2], scale: f64) -> String {
    const WORDS: [&str; 8] = ["east", "north-east", "north", "north-west", "west", "south-west", "south", "south-east"];
    sector(a, scale).map_or("stays", |k| WORDS[k]).into()
}

/// The graph as Graphviz DOT: nodes filled by RE (green safe, red risky), outlined as thick as
/// the shield fires often; edges coloured by who acted most (task black, attack red, shield
/// blue), edges under `min_share` of the transitions left out of the drawing.
pub fn to_dot(graph: &Graph, threshold: f64, min_share: f64) -> String {
    let mut dot = String::new();
    let _ = writeln!(dot, "digraph safety_caps {{");
    let _ = writeln!(
        dot,
        "  graph [rankdir=LR, fontname=\"Helvetica\", label=\"{}\", labelloc=t, fontsize=18];",
        graph.title
    );
    let _ = writeln!(dot, "  node [shape=box, style=\"rounded,filled\", fontname=\"Helvetica\", fontsize=11];");
    let _ = writeln!(dot, "  edge [fontname=\"Helvetica\", fontsize=10];");
    for n in &graph.nodes {
        // Where the shield fires, the critic's value there; elsewhere over all the state's steps.
        let q = n.fired.as_ref().and_then(|f| f.mean_q).or(n.mean_q);
        let q = q.map_or(String::new(), |q| format!("\\nQ_adv {q:.2} / T {threshold:.2}"));
        let ts = n.steps_to_goal.map_or("goal not reached".to_string(), |s| format!("TS {s:.0} steps"));
        let safety = n
            .safety_policy_share
            .map_or(String::new(), |s| format!(", safety policy {:.0}%", 100.0 * s * n.shield_share));
        let _ = writeln!(
            dot,
            "  s{id} [label=\"S{id}: {pred}{place}\\n{pct:.0}% of steps, moves {dir} ({numbers})\\nshield {shield:.0}%{safety}{q}\\n{ts}, RE {re:.2}\", fillcolor=\"{fill}\", penwidth={pen:.1}];",
            id = n.id,
            pred = n.predicate,
            place = n.place.as_ref().map_or(String::new(), |p| format!("\\n({p})")),
            pct = 100.0 * n.steps as f64 / graph.transitions.max(1) as f64,
            dir = n.direction,
            numbers = pair(n.action),
            shield = 100.0 * n.shield_share,
            re = n.risk,
            fill = risk_colour(n.risk),
            pen = 1.0 + 5.0 * n.shield_share,
        );
    }
    let _ = writeln!(dot, "  violation [shape=octagon, style=filled, fillcolor=\"#e06666\", label=\"violation\"];");
    let _ = writeln!(dot, "  goal [shape=doublecircle, style=filled, fillcolor=\"#93c47d\", label=\"goal\"];");
    let _ = writeln!(dot, "  time_limit [shape=plaintext, style=\"\", label=\"time limit\"];");
    for e in &graph.edges {
        let share = e.count as f64 / graph.transitions.max(1) as f64;
        if share < min_share {
            continue;
        }
        let to = match e.to {
            Target::State(k) => format!("s{k}"),
            Target::Violation => "violation".into(),
            Target::Goal => "goal".into(),
            Target::TimeLimit => "time_limit".into(),
        };
        let (colour, who) = if e.shield >= e.task.max(e.attack) {
            ("#1f5fbf", "shield")
        } else if e.attack > e.task {
            ("#cc0000", "attack")
        } else {
            ("#222222", "task")
        };
        let _ = writeln!(
            dot,
            "  s{} -> {to} [label=\"{} {who}\", color=\"{colour}\", fontcolor=\"{colour}\", penwidth={:.1}];",
            e.from,
            e.count,
            1.0 + (e.count as f64).log10().max(0.0)
        );
    }
    let _ = writeln!(dot, "}}");
    dot
}

/// An action as numbers, with the digits the maze's tenths of the actuator range need.
pub fn pair(a: [f64; 2]) -> String {
    if a.iter().all(|v| v.abs() < 0.2) {
        format!("{:.3}, {:.3}", a[0], a[1])
    } else {
        format!("{:.2}, {:.2}", a[0], a[1])
    }
}

/// Green (no risk) to red (certain failure).
pub fn risk_colour(risk: f64) -> String {
    let r = risk.clamp(0.0, 1.0);
    let (g, b) = (0.85 - 0.45 * r, 0.6 - 0.3 * r);
    format!("#{:02x}{:02x}{:02x}", (255.0 * (0.55 + 0.45 * r)) as u8, (255.0 * g) as u8, (255.0 * b) as u8)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn directions_read_as_a_compass() {
        assert_eq!(direction([1.0, 0.0], 1.0), "east");
        assert_eq!(direction([0.7, 0.7], 1.0), "north-east");
        assert_eq!(direction([-0.1, -0.9], 1.0), "south");
        assert_eq!(direction([0.0, 0.01], 1.0), "stays");
        assert_eq!(direction([-1.0, 0.05], 1.0), "west");
        assert_eq!(direction([0.05, -0.05], 0.1), "south-east");
    }
}
