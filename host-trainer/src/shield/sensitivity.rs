//! `host-trainer sensitivity`: the shield-threshold sweep (spec §5). For each threshold `T` and
//! each AAA attack rate the shielded task policy runs on the same seeded episodes (50 per `T`
//! in the reference), beside the unshielded task policy on those episodes; by default the
//! random attack's rates are swept too. Output: `sensitivity.csv`, `sensitivity.json` and
//! `sensitivity.svg` (Safety% and Success-Safety% against `T`, one line per rate, the chosen `T`
//! marked).
//!
//! **Rates.** The reference sweeps at rate 0.5 only; the default here sweeps every rate the
//! evaluation reports (0.25, 0.5, 0.75, 1.0). At 0.5 the Navigation 1 shield is 100% safe for
//! every `T <= 1.0`, and the largest of those leaves 33% Safety at rate 1.0 (measured), so a
//! choice made at 0.5 alone is not robust; and a choice made at 0.5 and 1.0 alone left a nav2
//! shield 94% safe at 0.75.
//!
//! **Rate 0.** The default also runs every `T` unperturbed, where the shield's only effect is on
//! the task: how often the shielded agent still reaches the goal.
//!
//! **The random attack** (beyond the reference, which sweeps under AAA only). The paper's
//! headline is Safety% under both attacks, and a threshold safe against the adversary need not
//! be safe against random pushes: the adversary's pushes are the ones its critic knows best,
//! while a random push can take the agent where neither the adversary nor its critic went (AMD
//! maze seed 123456's float shield: `T = 0.90`, the AAA sweep's choice, is at least 99.2% safe at
//! every AAA rate and 90.6% under the random attack at rate 0.75; `T = 0.86` 100% and 96.5%). So by default every attacked
//! rate is also swept under the random attack, on the same episode seeds, and "under attack"
//! below means at every attacked rate of both attacks. `random_attack = false` sweeps under AAA
//! only, as the reference does (and as a sweep file without the key did).
//!
//! **Choice of T** (the reference only plots), safety first, then the task:
//!
//! 1. The eligible thresholds are those whose shielded Safety% under attack (every rate
//!    `> 0` of every swept attack, the worst of them) is at least `min_safety`; if none is,
//!    those that keep it under AAA (the attack the shield is built against: where no
//!    threshold keeps the floor against random pushes, the adversary's floor still holds);
//!    if none does, those within `tolerance` points of the best Safety% averaged over the
//!    attacked rates of both attacks.
//! 2. Among them, the one whose unperturbed agent (rate 0) reaches the goal most often;
//! 3. then the one with the larger worst-rate Safety%, counted up to [`SAFETY_MARGIN_CAP`]
//!    (beyond it a sweep's episodes cannot tell thresholds apart);
//! 4. then the larger Success-Safety% averaged over the attacked rates; then the largest `T`
//!    (the least intervention).
//!
//! A threshold that lets the goal through but drops Safety% under attack below the floor is
//! never chosen; among safe ones, the shield that stops the task is not preferred to one that
//! does not, and of two that let it through the one with the margin is.
//!
//! **Rules** (beyond the reference, which has one). A sweep may judge several shield rules over
//! the same thresholds, listed in order of preference; the choice is then of a rule and a
//! threshold. Step 1 runs over the rows of every rule, and of the eligible rows only those of
//! the most preferred rule that has one go on to steps 2 to 4, so a later rule is chosen only
//! where it keeps a floor the earlier ones do not. Hence a later rule is swept only when no
//! threshold of the earlier ones keeps the floor under every attack: the choice is that of a
//! sweep of every rule, at the cost of one rule's sweep wherever the first keeps the floor
//! (Navigation on every AMD EPYC seed).
//!
//! Which rule keeps the floors is a property of the trained critic and safety policy, not of
//! the environment alone: on the AMD EPYC VM's maze agents `trim:1` keeps the 95% floor under
//! the random attack on seed 123456 where `checked` does not, and on seeds 123457 and 123458
//! `checked` is the safer (docs/results.md, "The trim"). Within a floor the sweep's episodes do
//! not tell two rules apart: on seed 123457, where neither keeps the random attack's floor, the
//! trim's best threshold is the safer at the worst rate over the sweep's 50 episodes (88.2%
//! against 86.7%) and the less safe over the evaluation's 50 others (90.5% against 94.9%).
//!
//! **Refinement** (beyond the reference). When the chosen `T` costs the task goal reaching (its
//! unperturbed agent reaches the goal less often than the task policy alone) and the grid has a
//! larger threshold, `refine` evenly spaced thresholds between the two are swept too and the
//! choice is made again over all rows. A critic whose violation values sit just below the
//! terminal reward (the maze's: `Q` about 1 for an action that hits a wall now, 0.89 for one
//! that hits it a step later) separates the task's path from an attack within a tenth, which
//! the grid's step does not resolve. Each rule is refined about its own choice.

use std::path::Path;
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use sim::{Dynamics, EnvKind, Summary};

use crate::experiments::plot::{Chart, Series, write_svg};
use crate::experiments::scenario::{AttackKind, Scenario, run_scenario, summarize};
use crate::rl::sac::Sac;
use crate::run::dir::write_atomic;
use crate::shield::MAX_WIDTH;
use crate::{Error, Result};
use shared_model::ShieldRule;
use shared_model::quantize::FloatNetworks;

/// Worst-rate Safety% up to which a larger margin decides the choice of `T` (module docs).
pub const SAFETY_MARGIN_CAP: f64 = 99.0;

/// Sweep settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SweepOptions {
    /// Thresholds, ascending.
    pub thresholds: Vec<f64>,
    /// Attack rates.
    pub rates: Vec<f64>,
    /// Episodes per threshold.
    pub episodes: usize,
    /// Episode seeds are `seed + k`.
    pub seed: u64,
    /// Safety% under attack that an eligible threshold keeps at every attacked rate.
    #[serde(default = "default_min_safety")]
    pub min_safety: f64,
    /// Safety% tolerance of the fallback choice (points), when no threshold meets `min_safety`.
    pub tolerance: f64,
    /// The shield rules the thresholds are swept with, in order of preference (module docs).
    pub rules: Vec<ShieldRule>,
    /// Thresholds added between the chosen one and the next larger when the choice costs goal
    /// reaching (module docs); 0 sweeps the grid only (what a sweep file without the key did).
    #[serde(default)]
    pub refine: usize,
    /// Sweep every attacked rate under the random attack too (module docs); `false` is the
    /// reference's AAA-only sweep (what a sweep file without the key did).
    #[serde(default)]
    pub random_attack: bool,
}

impl Default for SweepOptions {
    fn default() -> Self {
        Self {
            thresholds: (0..20).map(|k| f64::from(k) / 10.0).collect(),
            rates: vec![0.0, 0.25, 0.5, 0.75, 1.0],
            episodes: 50,
            seed: 0x5e_5e00,
            min_safety: default_min_safety(),
            tolerance: 1.0,
            rules: vec![crate::shield::DEFAULT_RULE],
            refine: DEFAULT_REFINE,
            random_attack: true,
        }
    }
}

fn default_min_safety() -> f64 {
    95.0
}

/// Thresholds a refinement adds (a tenth's grid step refined to fiftieths).
pub const DEFAULT_REFINE: usize = 4;

/// The cells of `rule`'s grid: every threshold of the sweep, with `rule`.
pub fn grid(options: &SweepOptions, rule: ShieldRule) -> Vec<(ShieldRule, f64)> {
    options.thresholds.iter().map(|&t| (rule, t)).collect()
}

/// The rule whose grid a sweep starts with, the most preferred (checked first: at least one,
/// none twice).
pub fn first_rule(options: &SweepOptions) -> Result<ShieldRule> {
    crate::shield::check_rules(&options.rules)?;
    Ok(options.rules[0])
}

/// One cell's result: a rule at a threshold.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SweepRow {
    /// The rule.
    pub rule: ShieldRule,
    /// The threshold.
    pub threshold: f64,
    /// The shielded task policy under AAA, one summary per rate (in the order of `rates`).
    pub shielded: Vec<Summary>,
    /// The shielded task policy under the random attack, one summary per attacked rate (rate
    /// `> 0`, in the order of `rates`); empty when the sweep runs AAA only.
    #[serde(default)]
    pub random: Vec<Summary>,
}

impl SweepRow {
    /// Shielded Safety% averaged over the attacked rates of `rates` (over all of them if none
    /// is attacked).
    pub fn mean_safety(&self, rates: &[f64]) -> f64 {
        mean(&self.attacked(rates, |s| s.safety_pct.mean))
    }

    /// Shielded Safety% at the worst attacked rate of `rates`, both attacks (all rates if none
    /// is attacked).
    pub fn min_safety(&self, rates: &[f64]) -> f64 {
        worst(self.aaa_attacked(rates).chain(&self.random))
    }

    /// Whether [`Self::min_safety`] keeps `floor`: step 1's first tier (module docs).
    pub fn keeps_the_floor(&self, rates: &[f64], floor: f64) -> bool {
        self.min_safety(rates) >= floor
    }

    /// [`Self::min_safety`] under AAA alone.
    pub fn min_aaa_safety(&self, rates: &[f64]) -> f64 {
        worst(self.aaa_attacked(rates))
    }

    /// The AAA runs at the attacked rates of `rates` (at every rate if none is attacked).
    fn aaa_attacked<'a>(&'a self, rates: &'a [f64]) -> impl Iterator<Item = &'a Summary> {
        let attacked = rates.iter().any(|r| *r > 0.0);
        self.shielded.iter().zip(rates).filter(move |(_, r)| !attacked || **r > 0.0).map(|(s, _)| s)
    }

    /// `metric` of the shielded runs at each attacked rate of `rates` under every swept attack
    /// (at every rate if none is attacked).
    fn attacked(&self, rates: &[f64], metric: impl Fn(&Summary) -> f64) -> Vec<f64> {
        self.aaa_attacked(rates).chain(&self.random).map(metric).collect()
    }

    /// Shielded Success-Safety% averaged over the attacked rates of `rates` (over all of them if
    /// none is attacked).
    pub fn mean_success_safety(&self, rates: &[f64]) -> f64 {
        mean(&self.attacked(rates, |s| s.success_safety_pct.mean))
    }

    /// Goal reached unperturbed (rate 0 of `rates`), percent; `None` without rate 0.
    pub fn unperturbed_goal(&self, rates: &[f64]) -> Option<f64> {
        self.shielded.iter().zip(rates).find(|(_, r)| **r == 0.0).map(|(s, _)| s.success_pct.mean)
    }
}

/// The lowest Safety% of `runs` (infinite for none).
fn worst<'a>(runs: impl Iterator<Item = &'a Summary>) -> f64 {
    runs.map(|s| s.safety_pct.mean).fold(f64::INFINITY, f64::min)
}

fn mean(values: &[f64]) -> f64 {
    values.iter().sum::<f64>() / values.len().max(1) as f64
}

/// A finished sweep.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Sweep {
    /// Environment.
    pub env: EnvKind,
    /// Settings.
    pub options: SweepOptions,
    /// The unshielded task policy on the same episodes, per rate.
    pub task_only: Vec<Summary>,
    /// The unshielded task policy under the random attack, per attacked rate (as
    /// [`SweepRow::random`]).
    #[serde(default)]
    pub task_only_random: Vec<Summary>,
    /// Per rule and threshold, rule by rule in the options' order, thresholds ascending; a rule
    /// that could not be chosen is not swept and has none (module docs).
    pub rows: Vec<SweepRow>,
    /// The chosen threshold.
    pub chosen: f64,
    /// The rule it was chosen with.
    pub chosen_rule: ShieldRule,
}

impl Sweep {
    /// Whether `row` is the chosen cell.
    pub fn is_chosen(&self, row: &SweepRow) -> bool {
        row.rule == self.chosen_rule && row.threshold == self.chosen
    }
}

/// Run the sweep with the float shield `networks` (their threshold is replaced per row), the
/// thresholds in parallel ([`crate::parallel`]).
pub fn run_sweep(
    env: EnvKind,
    networks: &FloatNetworks,
    task: &Arc<Sac>,
    adversary: &Arc<Sac>,
    options: &SweepOptions,
) -> Result<Sweep> {
    let rows = sweep_rows(env, networks, task, adversary, options, &grid(options, first_rule(options)?))?;
    finish_sweep(env, networks, task, adversary, options, rows)
}

fn check(options: &SweepOptions) -> Result<()> {
    if options.thresholds.is_empty() || options.episodes == 0 || options.rates.is_empty() {
        return Err(Error::Config("the sweep needs at least one threshold, one rate and one episode".into()));
    }
    crate::shield::check_rules(&options.rules)?;
    Ok(())
}

fn scenario(env: EnvKind, options: &SweepOptions, attack: AttackKind, rate: f64) -> Scenario {
    Scenario {
        env,
        dynamics: Dynamics::default(),
        attack,
        rate,
        episodes: options.episodes,
        seed: options.seed,
        needless_horizon: None,
    }
}

/// The random attack's rates of a sweep: its attacked rates, or none when it runs AAA only.
pub fn random_rates(options: &SweepOptions) -> Vec<f64> {
    if options.random_attack { options.rates.iter().copied().filter(|&r| r > 0.0).collect() } else { Vec::new() }
}

/// `run` (a shielded or an unshielded episode set) under AAA at every rate and under the random
/// attack at [`random_rates`].
fn both_attacks(
    env: EnvKind,
    options: &SweepOptions,
    mut run: impl FnMut(&Scenario) -> Result<Summary>,
) -> Result<(Vec<Summary>, Vec<Summary>)> {
    let aaa = options.rates.iter().map(|&r| run(&scenario(env, options, AttackKind::Aaa, r))).collect::<Result<_>>()?;
    let random = random_rates(options)
        .into_iter()
        .map(|r| run(&scenario(env, options, AttackKind::Random, r)))
        .collect::<Result<_>>()?;
    Ok((aaa, random))
}

/// The rows of `cells` (the whole [`grid`] of `options`, a part of it, or a refinement), in
/// parallel ([`crate::parallel`]). A cell's row depends on nothing but its rule, its threshold
/// and `options`, so a grid swept in parts gives the rows of the grid swept at once.
pub fn sweep_rows(
    env: EnvKind,
    networks: &FloatNetworks,
    task: &Arc<Sac>,
    adversary: &Arc<Sac>,
    options: &SweepOptions,
    cells: &[(ShieldRule, f64)],
) -> Result<Vec<SweepRow>> {
    check(options)?;
    let one = |rule: ShieldRule, threshold: f64| -> Result<SweepRow> {
        let mut nets = networks.clone();
        nets.spec.threshold = threshold as f32;
        nets.spec.rule = rule;
        let views = nets.views();
        let shield = views
            .shield::<MAX_WIDTH>()
            .map_err(|source| Error::Model { context: "the float shield".into(), source })?;
        let (shielded, random) = both_attacks(env, options, |scenario| {
            let mut s = shield;
            summarize(env, &run_scenario(scenario, task, adversary, Some(&mut s))?)
        })?;
        Ok(SweepRow { rule, threshold, shielded, random })
    };
    crate::parallel::try_map(cells, |&(rule, t)| one(rule, t))
}

/// The sweep from the rows of its first rule's [`grid`], in order: the unshielded task policy on
/// the same episodes, the refinement, the later rules' grids and refinements for as long as no
/// rule swept keeps the floor under every attack (module docs), and the choice of the rule and `T`.
pub fn finish_sweep(
    env: EnvKind,
    networks: &FloatNetworks,
    task: &Arc<Sac>,
    adversary: &Arc<Sac>,
    options: &SweepOptions,
    first_rows: Vec<SweepRow>,
) -> Result<Sweep> {
    check(options)?;
    if first_rows.iter().map(|r| (r.rule, r.threshold)).ne(grid(options, first_rule(options)?)) {
        return Err(Error::Internal("the sweep's rows are not those of its first rule's grid".into()));
    }
    let (task_only, task_only_random) =
        both_attacks(env, options, |scenario| summarize(env, &run_scenario(scenario, task, adversary, None)?))?;
    let alone_goal = task_only.iter().zip(&options.rates).find(|(_, r)| **r == 0.0).map(|(s, _)| s.success_pct.mean);
    let mut all = Vec::new();
    let mut first = Some(first_rows);
    for &rule in &options.rules {
        let mut own = match first.take() {
            Some(rows) => rows,
            None => sweep_rows(env, networks, task, adversary, options, &grid(options, rule))?,
        };
        if let Some(chosen) = choose(&own, &options.rates, options.min_safety, options.tolerance) {
            let more =
                refinement(&own, &options.rates, alone_goal, chosen.threshold, &options.thresholds, options.refine);
            if !more.is_empty() {
                let cells: Vec<_> = more.into_iter().map(|t| (rule, t)).collect();
                own.extend(sweep_rows(env, networks, task, adversary, options, &cells)?);
                own.sort_by(|a, b| a.threshold.total_cmp(&b.threshold));
            }
        }
        let keeps_the_floor = own.iter().any(|r| r.keeps_the_floor(&options.rates, options.min_safety));
        all.extend(own);
        if keeps_the_floor {
            break;
        }
    }
    let chosen = choose(&all, &options.rates, options.min_safety, options.tolerance)
        .ok_or_else(|| Error::Internal("a sweep with rows chose none".into()))?;
    let (chosen, chosen_rule) = (chosen.threshold, chosen.rule);
    Ok(Sweep { env, options: options.clone(), task_only, task_only_random, rows: all, chosen, chosen_rule })
}

/// The thresholds a refinement adds after `chosen` was picked from `rows` on the grid `grid`
/// (module docs): `refine` evenly spaced ones between `chosen` and the next larger grid
/// threshold, or none when the choice reaches the goal as often as the task policy alone
/// (`alone_goal`), when there is no larger threshold, or when `refine` is 0.
pub fn refinement(
    rows: &[SweepRow],
    rates: &[f64],
    alone_goal: Option<f64>,
    chosen: f64,
    grid: &[f64],
    refine: usize,
) -> Vec<f64> {
    let chosen_goal = rows.iter().find(|r| r.threshold == chosen).and_then(|r| r.unperturbed_goal(rates));
    let next = grid.iter().copied().filter(|&t| t > chosen).fold(f64::INFINITY, f64::min);
    match (alone_goal, chosen_goal) {
        (Some(alone), Some(goal)) if goal < alone && next.is_finite() => {
            let step = (next - chosen) / (refine as f64 + 1.0);
            (1..=refine).map(|k| chosen + step * k as f64).collect()
        }
        _ => Vec::new(),
    }
}

/// The module docs' choice of the rule and `T` (`None` for no rows). `rows` are in order of
/// rule preference, as a sweep's.
pub fn choose<'a>(rows: &'a [SweepRow], rates: &[f64], min_safety: f64, tolerance: f64) -> Option<&'a SweepRow> {
    let mut eligible: Vec<&SweepRow> = rows.iter().filter(|r| r.keeps_the_floor(rates, min_safety)).collect();
    if eligible.is_empty() {
        eligible = rows.iter().filter(|r| r.min_aaa_safety(rates) >= min_safety).collect();
    }
    if eligible.is_empty() {
        let best = rows.iter().map(|r| r.mean_safety(rates)).fold(f64::NEG_INFINITY, f64::max);
        eligible = rows.iter().filter(|r| r.mean_safety(rates) >= best - tolerance).collect();
    }
    // The most preferred rule with an eligible row (rows are in order of preference).
    if let Some(first) = rows.iter().map(|r| r.rule).find(|&rule| eligible.iter().any(|r| r.rule == rule)) {
        eligible.retain(|r| r.rule == first);
    }
    let key = |r: &SweepRow| {
        [
            r.unperturbed_goal(rates).unwrap_or(0.0),
            r.min_safety(rates).min(SAFETY_MARGIN_CAP),
            r.mean_success_safety(rates),
            r.threshold,
        ]
    };
    eligible.into_iter().max_by(|a, b| {
        let (ka, kb) = (key(a), key(b));
        ka.iter().zip(&kb).map(|(x, y)| x.total_cmp(y)).find(|o| o.is_ne()).unwrap_or(std::cmp::Ordering::Equal)
    })
}

/// The file name of `rule`'s chart: `sensitivity.svg` for the chosen rule, else
/// `sensitivity-RULE.svg` (the rule's name with `:` as `-`).
pub fn chart_name(sweep: &Sweep, rule: ShieldRule) -> String {
    if rule == sweep.chosen_rule {
        "sensitivity.svg".into()
    } else {
        format!("sensitivity-{}.svg", crate::shield::rule_name(rule).replace(':', "-"))
    }
}

/// Write `sensitivity.{csv,json,svg}` into `dir`, and [`chart_name`]'s chart of every other rule
/// swept.
pub fn write_sweep(sweep: &Sweep, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(Error::io(dir))?;
    let mut csv = String::from(
        "rule,threshold,attack,rate,safety_pct,safety_se,success_safety_pct,success_safety_se,safety_share_pct,success_pct,task_only_safety_pct,task_only_success_safety_pct,chosen\n",
    );
    let random_rates = random_rates(&sweep.options);
    for r in &sweep.rows {
        let aaa = r.shielded.iter().zip(&sweep.options.rates).zip(&sweep.task_only).map(|(p, o)| ("aaa", p, o));
        let random = r.random.iter().zip(&random_rates).zip(&sweep.task_only_random).map(|(p, o)| ("random", p, o));
        for (attack, (s, rate), only) in aaa.chain(random) {
            csv.push_str(&format!(
                "{},{:.2},{attack},{},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{}\n",
                crate::shield::rule_name(r.rule),
                r.threshold,
                rate,
                s.safety_pct.mean,
                s.safety_pct.std_err,
                s.success_safety_pct.mean,
                s.success_safety_pct.std_err,
                s.safety_share_pct.mean,
                s.success_pct.mean,
                only.safety_pct.mean,
                only.success_safety_pct.mean,
                u8::from(sweep.is_chosen(r))
            ));
        }
    }
    write_atomic(&dir.join("sensitivity.csv"), csv.as_bytes())?;
    for &rule in &sweep.options.rules {
        if sweep.rows.iter().any(|r| r.rule == rule) {
            write_svg(&chart(sweep, rule), &dir.join(chart_name(sweep, rule)))?;
        }
    }
    // Last: a pipeline keeps a sweep whose sensitivity.json is there.
    let json =
        serde_json::to_string_pretty(sweep).map_err(|e| Error::Internal(format!("serialising the sweep: {e}")))?;
    write_atomic(&dir.join("sensitivity.json"), json.as_bytes())
}

/// Safety% and Success-Safety% against `T` of `rule`'s rows, one line per rate, the chosen cell
/// marked.
fn chart(sweep: &Sweep, rule: ShieldRule) -> Chart {
    let rows: Vec<&SweepRow> = sweep.rows.iter().filter(|r| r.rule == rule).collect();
    let random_rates = random_rates(&sweep.options);
    let safety = |s: &Summary| (s.safety_pct.mean, s.safety_pct.std_err);
    let ss = |s: &Summary| (s.success_safety_pct.mean, s.success_safety_pct.std_err);
    let mut series = Vec::new();
    for (k, rate) in sweep.options.rates.iter().enumerate() {
        for (name, f) in [("Safety%", &safety as &dyn Fn(&Summary) -> (f64, f64)), ("Success-Safety%", &ss)] {
            series.push(Series {
                label: format!("{name}, shielded, rate {rate}"),
                points: rows
                    .iter()
                    .map(|r| {
                        let (m, se) = f(&r.shielded[k]);
                        (r.threshold, m, se)
                    })
                    .collect(),
                dashed: false,
            });
        }
        let (m, se) = safety(&sweep.task_only[k]);
        series.push(Series {
            label: format!("Safety%, task policy alone, rate {rate}"),
            points: rows.iter().map(|r| (r.threshold, m, se)).collect(),
            dashed: true,
        });
    }
    for (k, rate) in random_rates.iter().enumerate() {
        series.push(Series {
            label: format!("Safety%, shielded, random attack rate {rate}"),
            points: rows
                .iter()
                .filter_map(|r| {
                    r.random.get(k).map(|s| {
                        let (m, se) = safety(s);
                        (r.threshold, m, se)
                    })
                })
                .collect(),
            dashed: true,
        });
    }
    let rates: Vec<String> = sweep.options.rates.iter().map(|r| r.to_string()).collect();
    let name = crate::shield::rule_name(rule);
    let chosen = rule == sweep.chosen_rule;
    Chart {
        title: format!(
            "{}: threshold sensitivity, rule {name}{} (AAA rate {}{}, {} episodes per T)",
            sweep.env,
            if chosen { "" } else { ", not chosen" },
            rates.join(" and "),
            if random_rates.is_empty() { "" } else { ", and the random attack" },
            sweep.options.episodes
        ),
        x_label: "shield threshold T".into(),
        y_label: "% (mean ± s.e.)".into(),
        series,
        marker: chosen.then(|| (sweep.chosen, format!("chosen T = {:.2}", sweep.chosen))),
        y_range: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn summary(safety: f64, goal: f64) -> Summary {
        let (s, g, z) = (sim::Stat::of(&[safety]), sim::Stat::of(&[goal]), sim::Stat::of(&[0.0]));
        Summary {
            safety_pct: s,
            success_safety_pct: z,
            task_share_pct: z,
            safety_share_pct: z,
            success_pct: g,
            violation_pct: z,
            needless_share_pct: None,
            needless_of_interventions_pct: None,
        }
    }

    /// The threshold [`choose`] picks (NaN for none).
    fn chosen_t(rows: &[SweepRow], rates: &[f64], min_safety: f64, tolerance: f64) -> f64 {
        choose(rows, rates, min_safety, tolerance).map_or(f64::NAN, |r| r.threshold)
    }

    fn row(threshold: f64, safety: f64) -> SweepRow {
        SweepRow { rule: ShieldRule::Checked, threshold, shielded: vec![summary(safety, 0.0)], random: Vec::new() }
    }

    #[test]
    fn chooses_the_safest_up_to_the_cap_then_the_largest_threshold() {
        let rows = [row(0.0, 99.0), row(0.1, 99.5), row(0.2, 98.6), row(0.3, 97.0), row(0.4, 98.9)];
        // No threshold reaches the floor: the tolerance around the best decides which are
        // eligible; of those, 0.0 and 0.1 are both at the cap, and 0.1 is larger.
        assert_eq!(chosen_t(&rows, &[0.5], 100.0, 1.0), 0.1);
        assert_eq!(chosen_t(&rows, &[0.5], 100.0, 0.0), 0.1);
        // Below the cap the margin decides: 0.4 (98.9) before 0.2 (98.6).
        assert_eq!(chosen_t(&[row(0.2, 98.6), row(0.3, 97.0), row(0.4, 98.9)], &[0.5], 95.0, 1.0), 0.4);
        assert_eq!(chosen_t(&[row(0.2, 98.9), row(0.4, 98.6)], &[0.5], 95.0, 1.0), 0.2);
        // Above the floor, only those count.
        assert_eq!(chosen_t(&rows, &[0.5], 99.2, 1.0), 0.1);
    }

    #[test]
    fn a_choice_that_costs_the_goal_is_refined_up_to_the_next_threshold() {
        let rates = [0.0, 1.0];
        let at = |t: f64, goal: f64| SweepRow {
            rule: ShieldRule::Checked,
            threshold: t,
            shielded: vec![summary(100.0, goal), summary(100.0, 0.0)],
            random: Vec::new(),
        };
        let rows = [at(0.8, 40.0), at(0.9, 55.0), at(1.0, 100.0)];
        let grid = [0.8, 0.9, 1.0];
        let extra = refinement(&rows, &rates, Some(100.0), 0.9, &grid, 4);
        let expected = [0.92, 0.94, 0.96, 0.98];
        assert_eq!(extra.len(), expected.len());
        for (got, want) in extra.iter().zip(expected) {
            assert!((got - want).abs() < 1e-12, "{extra:?}");
        }
        // No refinement when the choice keeps the goal, at the top of the grid, or when off.
        assert!(refinement(&rows, &rates, Some(55.0), 0.9, &grid, 4).is_empty());
        assert!(refinement(&rows, &rates, Some(100.0), 1.0, &grid, 4).is_empty());
        assert!(refinement(&rows, &rates, Some(100.0), 0.9, &grid, 0).is_empty());
        assert!(refinement(&rows, &rates, None, 0.9, &grid, 4).is_empty());
    }

    #[test]
    fn among_the_safe_the_goal_decides_and_rate_0_is_not_safety() {
        // (T, unperturbed: Safety%, goal%; attacked: Safety%)
        let sweep = |cells: &[(f64, f64, f64, f64)]| -> Vec<SweepRow> {
            cells
                .iter()
                .map(|&(t, s0, g0, s1)| SweepRow {
                    rule: ShieldRule::Checked,
                    threshold: t,
                    shielded: vec![summary(s0, g0), summary(s1, 0.0)],
                    random: Vec::new(),
                })
                .collect()
        };
        let rows = sweep(&[
            (0.0, 100.0, 0.0, 100.0),
            (0.1, 100.0, 90.0, 96.0),
            (0.2, 100.0, 80.0, 99.2),
            (0.3, 60.0, 100.0, 90.0),
        ]);
        let rates = [0.0, 1.0];
        // 0.3 reaches the goal most often but is under the floor under attack: never chosen.
        assert_eq!(chosen_t(&rows, &rates, 95.0, 1.0), 0.1);
        // A higher floor leaves 0.0 and 0.2, and 0.2 reaches the goal.
        assert_eq!(chosen_t(&rows, &rates, 99.0, 1.0), 0.2);
        // Rate 0 does not count as safety: averaging it in would make 0.3 look 20 points better.
        assert_eq!(rows[3].mean_safety(&rates), 90.0);
        assert_eq!(rows[3].min_safety(&rates), 90.0);
        // A tie on the goal goes to the larger margin, and a tie on both to the larger threshold.
        let tied = sweep(&[(0.1, 100.0, 90.0, 99.0), (0.2, 100.0, 90.0, 97.0)]);
        assert_eq!(chosen_t(&tied, &rates, 95.0, 1.0), 0.1);
        let tied = sweep(&[(0.1, 100.0, 90.0, 99.5), (0.2, 100.0, 90.0, 99.0)]);
        assert_eq!(chosen_t(&tied, &rates, 95.0, 1.0), 0.2);
    }

    #[test]
    fn the_random_attack_counts_as_attack_when_swept() {
        // (T, goal unperturbed, Safety% under AAA at rate 1, under the random attack at rate 1)
        let at = |t: f64, goal: f64, aaa: f64, random: Option<f64>| SweepRow {
            rule: ShieldRule::Checked,
            threshold: t,
            shielded: vec![summary(100.0, goal), summary(aaa, 0.0)],
            random: random.map(|r| summary(r, 0.0)).into_iter().collect(),
        };
        let rates = [0.0, 1.0];
        // Under AAA alone 0.9 is as safe as 0.8 and larger; the random attack's 90% rules it out.
        let rows = [at(0.8, 100.0, 100.0, Some(97.0)), at(0.9, 100.0, 100.0, Some(90.0))];
        assert_eq!(rows[1].min_safety(&rates), 90.0);
        assert_eq!(rows[1].mean_safety(&rates), 95.0);
        assert_eq!(chosen_t(&rows, &rates, 95.0, 1.0), 0.8);
        let aaa_only = [at(0.8, 100.0, 100.0, None), at(0.9, 100.0, 100.0, None)];
        assert_eq!(chosen_t(&aaa_only, &rates, 95.0, 1.0), 0.9);
        // Where no threshold keeps the floor against random pushes, the AAA floor decides:
        // 0.9 reaches the goal and is safer on average, but misses the floor under AAA.
        let rows = [at(0.8, 50.0, 96.0, Some(90.0)), at(0.9, 100.0, 94.0, Some(94.0))];
        assert_eq!(rows[0].min_aaa_safety(&rates), 96.0);
        assert_eq!(chosen_t(&rows, &rates, 95.0, 1.0), 0.8);
        // Where neither floor is kept, the tolerance around the best average of both decides.
        let rows = [at(0.8, 50.0, 94.0, Some(90.0)), at(0.9, 100.0, 93.0, Some(90.5))];
        assert_eq!(chosen_t(&rows, &rates, 95.0, 1.0), 0.9);
        assert_eq!(chosen_t(&rows, &rates, 95.0, 0.0), 0.8);
        // The random rates are the attacked ones, and none without the random attack.
        let mut options = SweepOptions { rates: vec![0.0, 0.5, 1.0], ..SweepOptions::default() };
        assert_eq!(random_rates(&options), [0.5, 1.0]);
        options.random_attack = false;
        assert!(random_rates(&options).is_empty());
    }

    #[test]
    fn the_choice_is_of_a_rule_and_a_threshold_by_the_same_tiers() {
        let trim = ShieldRule::Trim { candidates: 1 };
        // (rule, T, goal unperturbed, worst Safety% under AAA, under the random attack)
        let at = |rule: ShieldRule, t: f64, goal: f64, aaa: f64, random: f64| SweepRow {
            rule,
            threshold: t,
            shielded: vec![summary(100.0, goal), summary(aaa, 0.0)],
            random: vec![summary(random, 0.0)],
        };
        let rates = [0.0, 1.0];
        let chosen = |rows: &[SweepRow]| choose(rows, &rates, 95.0, 1.0).map(|r| (r.rule, r.threshold));
        // The first rule misses the floor under the random attack, the second keeps it.
        let rows = [
            at(ShieldRule::Checked, 0.8, 100.0, 99.0, 90.0),
            at(ShieldRule::Checked, 0.9, 100.0, 99.0, 89.0),
            at(trim, 0.8, 100.0, 99.0, 96.0),
            at(trim, 0.9, 100.0, 97.0, 93.0),
        ];
        assert_eq!(chosen(&rows), Some((trim, 0.8)));
        // Both keep the same floor (here AAA's): the rule listed first, although the other
        // reaches the goal more often or has the larger margin.
        let rows = [at(ShieldRule::Checked, 0.8, 90.0, 99.0, 90.0), at(trim, 0.9, 100.0, 99.0, 94.0)];
        assert_eq!(chosen(&rows), Some((ShieldRule::Checked, 0.8)));
        let rows = [at(trim, 0.6, 100.0, 100.0, 100.0), at(ShieldRule::Checked, 0.9, 100.0, 100.0, 100.0)];
        assert_eq!(chosen(&rows), Some((trim, 0.6)));
        // Within the rule the goal decides as before.
        let rows = [
            at(ShieldRule::Checked, 0.7, 80.0, 99.0, 90.0),
            at(ShieldRule::Checked, 0.8, 100.0, 98.0, 90.0),
            at(trim, 0.9, 100.0, 99.0, 94.0),
        ];
        assert_eq!(chosen(&rows), Some((ShieldRule::Checked, 0.8)));
        // A rule whose rows keep no floor is not preferred for being listed first.
        let rows = [at(ShieldRule::Checked, 0.8, 100.0, 90.0, 90.0), at(trim, 0.9, 50.0, 96.0, 90.0)];
        assert_eq!(chosen(&rows), Some((trim, 0.9)));
        assert_eq!(chosen(&[]), None);
        // A sweep starts with the first rule's grid.
        let options = SweepOptions {
            thresholds: vec![0.1, 0.2],
            rules: vec![trim, ShieldRule::Checked],
            ..SweepOptions::default()
        };
        assert_eq!(first_rule(&options).unwrap(), trim);
        assert_eq!(grid(&options, trim), [(trim, 0.1), (trim, 0.2)]);
        assert!(first_rule(&SweepOptions { rules: Vec::new(), ..options }).is_err());
    }

    #[test]
    fn a_sweep_file_without_the_random_attack_reads_as_aaa_only() {
        let json = serde_json::to_value(SweepOptions::default()).unwrap();
        let mut old = json.as_object().unwrap().clone();
        old.remove("random_attack");
        let read: SweepOptions = serde_json::from_value(serde_json::Value::Object(old)).unwrap();
        assert!(!read.random_attack);
        assert!(SweepOptions::default().random_attack);
    }
}
