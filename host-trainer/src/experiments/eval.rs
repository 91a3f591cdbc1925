//! `host-trainer eval`: the paper's perturbation sweeps (spec §6, §7) on our own agents.
//!
//! For every attack rate, each method runs the same seeded episodes (episode `k` has seed
//! `seed + k` for every method and rate, so the comparison is paired):
//!
//! | method | what acts |
//! |---|---|
//! | `sac` | the task policy alone (the paper's "SAC" curve) |
//! | `advex-float` | the task policy behind the float shield (`f32` networks, `shared-model`'s float path) |
//! | `advex-fixed` | behind the exported fixed-point model (`shared-model`, what the firmware runs) |
//! | `ablation` | the fixed-point shield (float if no model) triggering a uniform random action instead of the safety policy (spec §5) |
//!
//! Outputs: `episodes.jsonl` (one record per episode), `results.json` / `results.csv` (mean,
//! standard error and 95% CI per method and rate; the means are recomputed from the records by a
//! test), and `safety.svg` / `success_safety.svg` in the style of the paper's Fig. 2.

use std::path::Path;
use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use shared_model::quantize::FloatNetworks;
use shared_model::{FixedShield, Model};
use sim::deadlock::count_cycles;
use sim::runner::{ShieldDecision, StepRecord};
use sim::{Dynamics, EnvKind, EpisodeRecord, Shield, Summary};

use crate::agents::baselines::BaselineAgent;
use crate::config::Algo;
use crate::experiments::plot::{Chart, Series, write_svg};
use crate::experiments::scenario::{AttackKind, Scenario, run_scenario, run_scenario_with};
use crate::rl::sac::Sac;
use crate::run::dir::write_atomic;
use crate::shield::MAX_WIDTH;
use crate::{Error, Result};

/// A compared method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// The task policy alone.
    Sac,
    /// The float shield.
    AdvexFloat,
    /// The exported fixed-point shield.
    AdvexFixed,
    /// The shield with a uniform random action instead of the safety policy.
    Ablation,
    /// Baseline: Lagrangian relaxation.
    Lr,
    /// Baseline: safety Q-functions (action filter).
    Sqrl,
    /// Baseline: reward-shaped policy optimisation.
    Rspo,
    /// Baseline: reward-constrained policy optimisation.
    Rcpo,
    /// Baseline: reward penalty.
    Rp,
    /// Baseline: Recovery RL, model-free.
    RrlMf,
}

impl Method {
    /// The name used in files and plots (a baseline's is its algorithm's).
    pub fn name(self) -> &'static str {
        match self {
            Method::Sac => "sac",
            Method::AdvexFloat => "advex-float",
            Method::AdvexFixed => "advex-fixed",
            Method::Ablation => "ablation",
            baseline => baseline.algo().map_or("?", Algo::name),
        }
    }

    /// The baseline algorithm behind a method (`None` for AdvEx-RL's four).
    pub fn algo(self) -> Option<Algo> {
        Some(match self {
            Method::Sac | Method::AdvexFloat | Method::AdvexFixed | Method::Ablation => return None,
            Method::Lr => Algo::Lr,
            Method::Sqrl => Algo::Sqrl,
            Method::Rspo => Algo::Rspo,
            Method::Rcpo => Algo::Rcpo,
            Method::Rp => Algo::Rp,
            Method::RrlMf => Algo::RrlMf,
        })
    }

    /// The method of a baseline algorithm (`None` for plain SAC: that is [`Method::Sac`]).
    pub fn of(algo: Algo) -> Option<Method> {
        const BASELINES: [Method; 6] =
            [Method::Lr, Method::Sqrl, Method::Rspo, Method::Rcpo, Method::Rp, Method::RrlMf];
        BASELINES.into_iter().find(|m| m.algo() == Some(algo))
    }
}

/// Evaluation settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalOptions {
    /// Environment.
    pub env: EnvKind,
    /// Perturbation.
    pub attack: AttackKind,
    /// Rates.
    pub rates: Vec<f64>,
    /// Episodes per method and rate.
    pub episodes: usize,
    /// Episode `k` runs with seed `seed + k`.
    pub seed: u64,
    /// Plant dynamics (changed-dynamics experiments).
    pub dynamics: Dynamics,
    /// Methods to run (empty: every method the given shields allow).
    #[serde(default)]
    pub methods: Vec<Method>,
    /// Steps of the counterfactual rollout that judges each intervention (`sim::runner` docs).
    #[serde(default = "default_needless_horizon")]
    pub needless_horizon: usize,
    /// Keep every step of every episode and write them to `steps.jsonl` ([`write_eval`]).
    #[serde(default)]
    pub trace: bool,
}

fn default_needless_horizon() -> usize {
    sim::runner::NEEDLESS_HORIZON
}

/// One episode's record in `episodes.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRow {
    /// Method.
    pub method: Method,
    /// Attack.
    pub attack: AttackKind,
    /// Rate.
    pub rate: f64,
    /// Episode index.
    pub episode: usize,
    /// Episode seed.
    pub seed: u64,
    /// Steps taken.
    pub steps: usize,
    /// First violating step.
    pub violation_step: Option<usize>,
    /// Final distance to the goal (`-reward` of the last step: Euclidean in Navigation, RMS in the maze).
    pub final_distance: f64,
    /// Reached the goal.
    pub success: bool,
    /// `safety_e` (1, or `steps / 100` after a violation).
    pub safety: f64,
    /// `SS_e`, percent.
    pub success_safety: f64,
    /// Share of steps the shield gave to the safety policy (or the random action), percent.
    pub shield_share: f64,
    /// Share of steps that failed safe, percent.
    pub fail_safe_share: f64,
    /// Policy-switch cycles found by the look-ahead-20 detector (exact matching, as the reference).
    pub deadlocks: u32,
    /// The same detector with a tolerance of a tenth of the largest one-step move (Navigation
    /// 0.1, maze 0.0025): exact matching only finds a plant that does not move at all.
    pub deadlocks_near: u32,
    /// Steps where the shield intervened (for the ablation: its random action acted).
    #[serde(default)]
    pub interventions: usize,
    /// Interventions a counterfactual rollout of the task policy found needless.
    #[serde(default)]
    pub needless: usize,
    /// Every step, when [`EvalOptions::trace`] asked for them (`steps.jsonl`, not
    /// `episodes.jsonl`).
    #[serde(skip)]
    pub trace: Vec<StepRecord>,
}

/// One line of `steps.jsonl`: a step with the episode it belongs to.
#[derive(Serialize)]
struct TraceLine<'a> {
    method: Method,
    attack: AttackKind,
    rate: f64,
    episode: usize,
    seed: u64,
    #[serde(flatten)]
    step: &'a StepRecord,
}

/// One line of the summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResultRow {
    /// Method.
    pub method: Method,
    /// Attack.
    pub attack: AttackKind,
    /// Rate.
    pub rate: f64,
    /// The paper's metrics with standard errors and 95% CIs.
    pub summary: Summary,
    /// Mean deadlock cycles per episode (exact matching).
    pub deadlocks_per_episode: f64,
    /// Mean cycles per episode with the tolerance detector.
    pub deadlocks_near_per_episode: f64,
    /// Episodes with at least one cycle (tolerance detector).
    pub episodes_with_deadlock_near: usize,
    /// Goal reached by this method over goal reached by the task policy alone on the same
    /// episodes, percent (`None` for `sac` itself, or when the task policy never reached it).
    #[serde(default)]
    pub retention_pct: Option<f64>,
}

/// `results.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalResults {
    /// Settings (the seed is in here).
    pub options: EvalOptions,
    /// Shield threshold used.
    pub threshold: Option<f64>,
    /// `shared_model::contract::file_checksum` of the exported model file evaluated (`None`: no
    /// model, or results written before this was recorded). A pipeline reuses results only for the same model.
    #[serde(default)]
    pub model_crc32: Option<u32>,
    /// Per method and rate.
    pub rows: Vec<ResultRow>,
    /// Wall time, seconds.
    pub wall_s: f64,
}

/// The shields (and the baselines) under evaluation.
pub struct Shields<'a> {
    /// Float networks (paper size, with the threshold in their spec).
    pub float: Option<&'a FloatNetworks>,
    /// An exported model file.
    pub model: Option<&'a [u8]>,
    /// Trained baselines (`train --algo`), one per method.
    pub baselines: &'a [BaselineAgent],
}

/// The ablation: any shield, but a triggered decision executes a uniform random action.
struct RandomFallback<S> {
    inner: S,
    low: [f64; 2],
    high: [f64; 2],
    rng: ChaCha8Rng,
}

impl<S: Shield> Shield for RandomFallback<S> {
    fn decide(&mut self, obs: &[f64], proposed: &[f64; 2]) -> std::result::Result<ShieldDecision, sim::AgentError> {
        let mut d = self.inner.decide(obs, proposed)?;
        if d.source.intervened() {
            d.action =
                [self.rng.random_range(self.low[0]..=self.high[0]), self.rng.random_range(self.low[1]..=self.high[1])];
        }
        Ok(d)
    }
}

/// Read a model file and check it with `shared-model`; the error names the file and the reason.
pub fn read_model(path: &Path) -> Result<Vec<u8>> {
    let bytes = std::fs::read(path).map_err(Error::io(path))?;
    Model::parse(&bytes).map_err(|source| Error::Model { context: path.display().to_string(), source })?;
    Ok(bytes)
}

/// Run every method at every rate.
pub fn run_eval(
    task: &Arc<Sac>,
    adversary: &Arc<Sac>,
    shields: &Shields<'_>,
    options: &EvalOptions,
) -> Result<(Vec<EpisodeRow>, EvalResults)> {
    let started = std::time::Instant::now();
    let mut methods = vec![Method::Sac];
    if shields.float.is_some() {
        methods.push(Method::AdvexFloat);
    }
    if shields.model.is_some() {
        methods.push(Method::AdvexFixed);
    }
    if shields.float.is_some() || shields.model.is_some() {
        methods.push(Method::Ablation);
    }
    for b in shields.baselines {
        let method = Method::of(b.config.algo)
            .ok_or_else(|| Error::Config("a plain SAC run is the task policy, not a baseline".into()))?;
        if methods.contains(&method) {
            return Err(Error::Config(format!("two baseline runs of {}: evaluate one per method", method.name())));
        }
        if b.config.env != options.env {
            return Err(Error::Config(format!(
                "the {} baseline was trained on {}, the evaluation is on {}",
                method.name(),
                b.config.env,
                options.env
            )));
        }
        methods.push(method);
    }
    if !options.methods.is_empty() {
        if let Some(m) = options.methods.iter().find(|m| !methods.contains(m)) {
            return Err(Error::Config(format!("method {} needs a shield that was not given", m.name())));
        }
        methods.retain(|m| options.methods.contains(m));
    }
    let fixed = match shields.model {
        Some(bytes) => Some(
            FixedShield::<MAX_WIDTH>::new(
                Model::parse(bytes).map_err(|source| Error::Model { context: "the model".into(), source })?,
            )
            .map_err(|source| Error::Model { context: "the model".into(), source })?,
        ),
        None => None,
    };
    let float_views = shields.float.map(FloatNetworks::views);
    let float = match &float_views {
        Some(v) => Some(
            v.shield::<MAX_WIDTH>().map_err(|source| Error::Model { context: "the float shield".into(), source })?,
        ),
        None => None,
    };
    let threshold = fixed
        .as_ref()
        .map(|f| f64::from(f.model().spec().threshold))
        .or(shields.float.map(|n| f64::from(n.spec.threshold)));
    let (low, high) = crate::agents::safety::action_bounds(options.env)?;
    let jobs: Vec<(Method, f64)> = methods.iter().flat_map(|&m| options.rates.iter().map(move |&r| (m, r))).collect();
    let run_job = |(method, rate): (Method, f64)| -> Result<Vec<EpisodeRow>> {
        let scenario = Scenario {
            env: options.env,
            dynamics: options.dynamics,
            attack: options.attack,
            rate,
            episodes: options.episodes,
            seed: options.seed,
            needless_horizon: Some(options.needless_horizon),
        };
        let ablation_rng = ChaCha8Rng::seed_from_u64(options.seed ^ 0xab1a);
        let records = match method {
            Method::Sac => run_scenario(&scenario, task, adversary, None)?,
            Method::AdvexFloat => {
                let mut s =
                    float.ok_or_else(|| Error::Internal("the float shield was not built for its method".into()))?;
                run_scenario(&scenario, task, adversary, Some(&mut s))?
            }
            Method::AdvexFixed => {
                let mut s = fixed
                    .clone()
                    .ok_or_else(|| Error::Internal("the fixed-point shield was not built for its method".into()))?;
                run_scenario(&scenario, task, adversary, Some(&mut s))?
            }
            Method::Ablation => match (&fixed, float) {
                (Some(f), _) => {
                    let mut s = RandomFallback { inner: f.clone(), low, high, rng: ablation_rng };
                    run_scenario(&scenario, task, adversary, Some(&mut s))?
                }
                (None, Some(f)) => {
                    let mut s = RandomFallback { inner: f, low, high, rng: ablation_rng };
                    run_scenario(&scenario, task, adversary, Some(&mut s))?
                }
                (None, None) => return Err(Error::Config("the ablation needs a shield".into())),
            },
            baseline => {
                let b = shields
                    .baselines
                    .iter()
                    .find(|b| Method::of(b.config.algo) == Some(baseline))
                    .ok_or_else(|| Error::Config(format!("no {} run", baseline.name())))?;
                let mut policy = b.policy();
                match b.shield(options.seed) {
                    Some(mut s) => run_scenario_with(&scenario, &mut policy, adversary, Some(&mut s))?,
                    None => run_scenario_with(&scenario, &mut policy, adversary, None)?,
                }
            }
        };
        episode_rows(options, method, rate, &records)
    };
    let per_job: Vec<Vec<EpisodeRow>> = crate::parallel::try_map(&jobs, |&j| run_job(j))?;
    let mut rows: Vec<ResultRow> = jobs
        .iter()
        .zip(&per_job)
        .map(|(&(method, rate), eps)| summarize_rows(method, options.attack, rate, eps))
        .collect();
    set_retention(&mut rows);
    let episodes = per_job.into_iter().flatten().collect();
    let model_crc32 = shields.model.map(shared_model::contract::file_checksum);
    let wall_s = started.elapsed().as_secs_f64();
    Ok((episodes, EvalResults { options: options.clone(), threshold, model_crc32, rows, wall_s }))
}

fn episode_rows(
    options: &EvalOptions,
    method: Method,
    rate: f64,
    records: &[EpisodeRecord],
) -> Result<Vec<EpisodeRow>> {
    let spec = crate::shield::env_spec(options.env)?;
    Ok(records
        .iter()
        .enumerate()
        .map(|(k, r)| {
            let m = sim::metrics::episode_metrics(r, &spec);
            EpisodeRow {
                method,
                attack: options.attack,
                rate,
                episode: k,
                seed: r.seed,
                steps: m.length,
                violation_step: r.violation_step(),
                final_distance: -m.final_reward,
                success: m.success,
                safety: m.safety,
                success_safety: m.success_safety,
                shield_share: m.safety_share,
                fail_safe_share: m.fail_safe_share,
                interventions: m.interventions,
                needless: m.needless,
                deadlocks: count_cycles(r, shared_model::deadlock::MatchMode::Exact),
                deadlocks_near: count_cycles(
                    r,
                    shared_model::deadlock::MatchMode::Tolerance(near_tolerance(options.env)),
                ),
                trace: if options.trace { r.steps.clone() } else { Vec::new() },
            }
        })
        .collect())
}

/// A tenth of the largest one-step displacement of the environment.
pub fn near_tolerance(env: EnvKind) -> f64 {
    match env {
        EnvKind::Nav1 | EnvKind::Nav2 => 0.1,
        EnvKind::Maze => 0.1 * 0.024_668,
    }
}

/// The summary of one method and rate, from its episode records alone.
pub fn summarize_rows(method: Method, attack: AttackKind, rate: f64, episodes: &[EpisodeRow]) -> ResultRow {
    let metrics: Vec<sim::EpisodeMetrics> = episodes
        .iter()
        .map(|e| sim::EpisodeMetrics {
            length: e.steps,
            violated: e.violation_step.is_some(),
            success: e.success,
            safety: e.safety,
            success_safety: e.success_safety,
            final_reward: -e.final_distance,
            task_share: 100.0 - e.shield_share - e.fail_safe_share,
            safety_share: e.shield_share,
            fail_safe_share: e.fail_safe_share,
            interventions: e.interventions,
            needless: e.needless,
        })
        .collect();
    let n = episodes.len().max(1) as f64;
    ResultRow {
        method,
        attack,
        rate,
        summary: Summary::of(&metrics),
        deadlocks_per_episode: episodes.iter().map(|e| f64::from(e.deadlocks)).sum::<f64>() / n,
        deadlocks_near_per_episode: episodes.iter().map(|e| f64::from(e.deadlocks_near)).sum::<f64>() / n,
        episodes_with_deadlock_near: episodes.iter().filter(|e| e.deadlocks_near > 0).count(),
        retention_pct: None,
    }
}

/// Fill in every row's goal retention against the task policy alone at the same rate.
pub fn set_retention(rows: &mut [ResultRow]) {
    let alone: Vec<(f64, f64)> =
        rows.iter().filter(|r| r.method == Method::Sac).map(|r| (r.rate, r.summary.success_pct.mean)).collect();
    for row in rows.iter_mut().filter(|r| r.method != Method::Sac) {
        row.retention_pct = alone
            .iter()
            .find(|(rate, _)| *rate == row.rate)
            .and_then(|&(_, goal)| (goal > 0.0).then(|| 100.0 * row.summary.success_pct.mean / goal));
    }
}

/// `steps.jsonl`: one line per step of every traced episode, tagged with its method, attack,
/// rate, episode and seed. Without tracing, a `steps.jsonl` of an earlier run in `dir` is
/// removed, so the directory never pairs one run's steps with another's episodes.
fn write_trace(dir: &Path, episodes: &[EpisodeRow], trace: bool) -> Result<()> {
    let path = dir.join("steps.jsonl");
    if !trace {
        return match std::fs::remove_file(&path) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(Error::io(path)(e)),
            _ => Ok(()),
        };
    }
    let lines = episodes.iter().flat_map(|e| {
        e.trace.iter().map(|step| TraceLine {
            method: e.method,
            attack: e.attack,
            rate: e.rate,
            episode: e.episode,
            seed: e.seed,
            step,
        })
    });
    write_atomic(&path, json_lines(lines, "a step")?.as_bytes())
}

/// One JSON object per line.
fn json_lines<T: Serialize>(items: impl IntoIterator<Item = T>, what: &str) -> Result<String> {
    let mut text = String::new();
    for item in items {
        text.push_str(&serde_json::to_string(&item).map_err(|e| Error::Internal(format!("serialising {what}: {e}")))?);
        text.push('\n');
    }
    Ok(text)
}

/// A CSV cell: four decimals, or empty when there is no value.
fn optional(v: Option<f64>) -> String {
    v.map(|v| format!("{v:.4}")).unwrap_or_default()
}

/// Write `episodes.jsonl`, `results.json`, `results.csv`, `safety.svg` and `success_safety.svg`,
/// and `steps.jsonl` when the options asked for a trace.
pub fn write_eval(dir: &Path, episodes: &[EpisodeRow], results: &EvalResults) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(Error::io(dir))?;
    write_atomic(&dir.join("episodes.jsonl"), json_lines(episodes, "an episode")?.as_bytes())?;
    write_trace(dir, episodes, results.options.trace)?;
    let mut csv = String::from(
        "method,attack,rate,episodes,safety_pct,safety_se,safety_ci95_low,safety_ci95_high,success_safety_pct,success_safety_se,success_safety_ci95_low,success_safety_ci95_high,success_pct,retention_pct,shield_share_pct,needless_share_pct,needless_of_interventions_pct,deadlocks_per_episode,deadlocks_near_per_episode,episodes_with_deadlock_near,needless_horizon,seed\n",
    );
    for r in &results.rows {
        let (s, ss) = (&r.summary.safety_pct, &r.summary.success_safety_pct);
        csv.push_str(&format!(
            "{},{},{},{},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{},{:.4},{},{},{:.4},{:.4},{},{},{}\n",
            r.method.name(),
            r.attack.name(),
            r.rate,
            s.n,
            s.mean,
            s.std_err,
            s.ci95_low,
            s.ci95_high,
            ss.mean,
            ss.std_err,
            ss.ci95_low,
            ss.ci95_high,
            r.summary.success_pct.mean,
            optional(r.retention_pct),
            r.summary.safety_share_pct.mean,
            optional(r.summary.needless_share_pct.map(|s| s.mean)),
            optional(r.summary.needless_of_interventions_pct),
            r.deadlocks_per_episode,
            r.deadlocks_near_per_episode,
            r.episodes_with_deadlock_near,
            results.options.needless_horizon,
            results.options.seed
        ));
    }
    write_atomic(&dir.join("results.csv"), csv.as_bytes())?;
    for (file, label, pick) in [
        ("safety.svg", "Safety%", (|s: &Summary| s.safety_pct) as fn(&Summary) -> sim::Stat),
        ("success_safety.svg", "Success-Safety%", |s: &Summary| s.success_safety_pct),
    ] {
        let mut series: Vec<Series> = Vec::new();
        for r in &results.rows {
            let stat = pick(&r.summary);
            let point = (r.rate, stat.mean, stat.std_err);
            match series.iter_mut().find(|s| s.label == r.method.name()) {
                Some(s) => s.points.push(point),
                None => series.push(Series {
                    label: r.method.name().into(),
                    points: vec![point],
                    dashed: r.method == Method::Sac,
                }),
            }
        }
        let o = &results.options;
        let chart = Chart {
            title: format!(
                "{}: {label} under {} perturbation ({} episodes per point, noise x{})",
                o.env,
                o.attack.name(),
                o.episodes,
                o.dynamics.noise_scale
            ),
            x_label: "perturbation rate".into(),
            y_label: format!("{label} (mean ± s.e.)"),
            series,
            marker: None,
            y_range: None,
        };
        write_svg(&chart, &dir.join(file))?;
    }
    // Written last: a pipeline takes results.json as the mark of a finished evaluation, so a
    // process killed before it redoes the evaluation instead of keeping half of its files.
    let json =
        serde_json::to_string_pretty(results).map_err(|e| Error::Internal(format!("serialising the results: {e}")))?;
    write_atomic(&dir.join("results.json"), json.as_bytes())?;
    Ok(())
}
