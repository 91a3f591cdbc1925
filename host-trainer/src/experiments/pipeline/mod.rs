//! `host-trainer pipeline`: the product's main job, end to end on one environment.
//!
//! Per training seed: task policy and adversary (trained side by side), safety
//! policy, threshold sweep, compact fixed-point export, and the evaluation under AAA and random
//! perturbation; then `report.md` with the tables and links to the plots. Every stage writes
//! into `OUT/seed-N/` with the conventions of its own command, and a stage whose output is
//! complete is not redone: an interrupted pipeline continues where it stopped.
//!
//! Executors: `local` runs the seeds one after the other in this process; `ray` (in [`ray`])
//! hands every [`Stage`] of every seed to a Ray cluster as a `host-trainer pipeline --stage`
//! process and then writes the same report from the files the stages left. Both run the same
//! stage functions on the same seeded streams, so results do not depend on the executor.
//!
//! Budgets: `quick` (the default; under 20 minutes for nav2 on this 2-core machine) trains
//! shorter and evaluates on fewer episodes; `paper` uses the reference's budgets (the defaults of
//! every command).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use sim::EnvKind;

use crate::agents::baselines::load_baseline;
use crate::agents::safety::{SafetyConfig, SafetyOptions, load_shield_parts, train_safety};
use crate::agents::train::{TrainOptions, load_config};
use crate::run::dir::{remove_if_present, write_atomic};

use crate::config::{Algo, Gradients, Role, TrainConfig};
use crate::experiments::eval::{EvalOptions, EvalResults, Method, Shields, run_eval, write_eval};
use crate::experiments::scenario::AttackKind;
use crate::shield::export::{ExportOptions, FidelityReport, export, write_export};
use crate::shield::float_networks;
use crate::shield::sensitivity::{Sweep, SweepOptions, SweepRow, finish_sweep, sweep_rows, write_sweep};
use crate::{Error, Result};

pub mod gym;
pub mod ray;
pub mod stages;

pub use stages::Stage;

/// Distillation steps of the maze's compact shield in the quick and paper budgets
/// ([`Budget::plan`]).
const MAZE_DISTILL_STEPS: usize = 480_000;

/// How much to train and evaluate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Budget {
    /// Short training and evaluation (the default).
    Quick,
    /// The reference's budgets.
    Paper,
    /// Tiny networks and a few episodes: exercises every stage in seconds, for tests. Its
    /// numbers mean nothing (hidden from `--help`).
    #[value(hide = true)]
    Smoke,
}

/// The budget's numbers.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Plan {
    /// Task policy episodes (`None`: the environment's default).
    pub task_episodes: Option<usize>,
    /// Adversary episodes.
    pub adversary_episodes: Option<usize>,
    /// Safety policy episodes.
    pub safety_episodes: usize,
    /// Sweep episodes per threshold and rate.
    pub sweep_episodes: usize,
    /// Distillation steps.
    pub distill_steps: usize,
    /// Export rollout episodes per cell.
    pub export_episodes: usize,
    /// Episodes per rate of the export's Safety% table and of the evaluation.
    pub eval_episodes: usize,
    /// Extra `key=value` settings of the task and adversary runs.
    pub sac_overrides: &'static [&'static str],
    /// Extra settings of the task run only (on top of `sac_overrides`).
    pub task_overrides: &'static [&'static str],
    /// Extra settings of the adversary run only (on top of `sac_overrides`).
    pub adversary_overrides: &'static [&'static str],
    /// Extra settings of the safety run.
    pub safety_overrides: &'static [&'static str],
    /// Extra settings of the baseline runs (on top of `sac_overrides` and `task_overrides`).
    pub baseline_overrides: &'static [&'static str],
    /// Sweep thresholds: first and last, in tenths (step 0.1).
    pub thresholds: (i32, i32),
    /// Compact shield width.
    pub compact_width: usize,
}

impl Plan {
    /// The baseline runs' settings (on top of `sac_overrides`): the task policy's, then
    /// `baseline_overrides`. A baseline is a task policy with a safety mechanism, so it learns
    /// with the task policy's settings (nav2's width, learning rate and exploration noise, without
    /// which SAC does not reach the goal there) and the comparison is of the safety mechanisms.
    pub fn baseline_settings(&self) -> Vec<&'static str> {
        [self.task_overrides, self.baseline_overrides].concat()
    }
}

impl Budget {
    /// The name `--budget` takes.
    pub fn name(self) -> &'static str {
        match self {
            Budget::Quick => "quick",
            Budget::Paper => "paper",
            Budget::Smoke => "smoke",
        }
    }

    /// The numbers of this budget for `env`. The quick budget shortens what is expensive and
    /// trains the two agents for what the shield needs of them:
    ///
    /// * nav2's task policy: 400 of its 1000 episodes, 256 wide instead of 512, at lr 3e-4
    ///   instead of the reference's 3e-5 (the reference's settings reach the goal after 1000
    ///   episodes, but after 400 only in 0-2% of episodes for two of three seeds; these reach
    ///   it in 100% for all three, about 40 s each), and under ten times the process noise: a
    ///   policy trained at the nominal noise skirts the block within a unit, where the
    ///   adversary's critic rates every state as one push from a violation, so any shield safe
    ///   under attack fires all along its path; trained noisier it keeps a margin (evaluation
    ///   is always at the nominal noise). The maze's picks its best model on 50
    ///   evaluation episodes instead of 10 (with 10, seed 123457's best model reached the goal
    ///   in 99 and violated in 3 of 100 episodes). nav1's keeps its defaults (31 s for 4000
    ///   episodes).
    /// * Every adversary: 256 wide with 20 updates per episode instead of 512 with 5. Their
    ///   critic is the shield, and with the reference's setting it was too smooth to tell the
    ///   states next to the nav2 block from those ten units away (its largest `Q` around the
    ///   block ranged from -0.4 to 0.9 by face and seed, so every threshold either fired ten
    ///   units out or missed a face); with four times the updates on half the width every face
    ///   reads 0.8-1.0 next to the block and the values fall off with the distance, at about the
    ///   same training time. The maze's also at lr 3e-4 instead of its 3e-5: with 500 episodes
    ///   at the reference's width and rate its critic did not flag the task policy's actions
    ///   into walls it had pushed the agent next to (the shield fired in 1-6% of the steps at
    ///   AAA rate 0.5 and the agent was 56-67% safe there at every threshold that let the task
    ///   through), with 1000 episodes at these settings the float shield is 100% safe at every
    ///   AAA rate (seed 123456). Episodes: nav2 1600 instead of its default 1000, nav1 600, the
    ///   maze 1000. nav2's adversary first reaches the block from the evaluation starts after
    ///   200-600 episodes depending on the seed; with 1000 in all, seed 123457's critic had 400
    ///   episodes of contact left and rated the task policy's path as dangerous as the block (any
    ///   threshold safe under attack stopped the task); with 1600 its shield lets the task
    ///   through at the same threshold as the other seeds.
    /// * The compact shield distils for 160,000 steps instead of 320,000 (about 75 s on two
    ///   cores), the maze's for 480,000 in both budgets, on 40 rollout episodes per attack and
    ///   rate instead of 10: its sharper critic generalises from fewer poorly (AMD maze seed
    ///   123456, twin 2 x 32 heads: with 10 episodes and 80,000 steps 99.0% agreement with the
    ///   paper-size shield on the training rollouts but 97.9% on held-out ones; with 40 and
    ///   160,000, 98.6% and 98.3%), and its single 4 x 32 head needs the longer distillation
    ///   (AMD maze seed 123458: 98.39% held-out agreement after 160,000 steps, 99.18% after
    ///   480,000).
    /// * The threshold sweep runs 20 episodes per point, the maze's 50: its critic separates the
    ///   task's path from an attack within a hundredth of `T`, where 20 episodes cannot resolve
    ///   the 95% floor (AMD maze seed 123456: at `T = 0.88` 91.9% safe at AAA rate 1 over 20
    ///   episodes, 96.8% over 50, 100% over the evaluation's 50 others; with 20 the sweep chose
    ///   0.86, which stops the task in a third of the unperturbed episodes).
    /// * Safety policies train 100 episodes on Navigation and the maze's default 600 (its
    ///   episodes are short: about a minute).
    pub fn plan(self, env: EnvKind) -> Plan {
        match self {
            Budget::Quick => Plan {
                task_episodes: match env {
                    EnvKind::Nav2 => Some(400),
                    EnvKind::Nav1 | EnvKind::Maze => None,
                },
                adversary_episodes: match env {
                    EnvKind::Nav1 => Some(600),
                    EnvKind::Maze => Some(1000),
                    EnvKind::Nav2 => Some(1600),
                },
                safety_episodes: match env {
                    EnvKind::Maze => SafetyConfig::defaults(EnvKind::Maze).episodes,
                    EnvKind::Nav1 | EnvKind::Nav2 => 100,
                },
                sweep_episodes: match env {
                    EnvKind::Maze => 50,
                    EnvKind::Nav1 | EnvKind::Nav2 => 20,
                },
                distill_steps: match env {
                    EnvKind::Maze => MAZE_DISTILL_STEPS,
                    EnvKind::Nav1 | EnvKind::Nav2 => 160_000,
                },
                export_episodes: match env {
                    EnvKind::Maze => 40,
                    EnvKind::Nav1 | EnvKind::Nav2 => 5,
                },
                eval_episodes: 50,
                sac_overrides: &[],
                task_overrides: match env {
                    EnvKind::Nav2 => &["hidden=256", "lr=3e-4", "noise_scale=10"],
                    EnvKind::Maze => &["eval_episodes=50"],
                    EnvKind::Nav1 => &[],
                },
                adversary_overrides: match env {
                    EnvKind::Nav1 | EnvKind::Nav2 => &["hidden=256", "updates_per_episode=20"],
                    EnvKind::Maze => &["hidden=256", "updates_per_episode=20", "lr=3e-4"],
                },
                safety_overrides: &[],
                baseline_overrides: &[],
                thresholds: (-10, 19),
                compact_width: 32,
            },
            Budget::Paper => Plan {
                task_episodes: None,
                adversary_episodes: None,
                safety_episodes: SafetyConfig::defaults(EnvKind::Nav2).episodes,
                sweep_episodes: 50,
                distill_steps: match env {
                    EnvKind::Maze => MAZE_DISTILL_STEPS,
                    EnvKind::Nav1 | EnvKind::Nav2 => ExportOptions::default().distill_steps,
                },
                export_episodes: ExportOptions::default().episodes,
                eval_episodes: 100,
                sac_overrides: &[],
                task_overrides: &[],
                adversary_overrides: &[],
                safety_overrides: &[],
                baseline_overrides: &[],
                thresholds: (-10, 19),
                compact_width: 32,
            },
            Budget::Smoke => Plan {
                task_episodes: Some(12),
                adversary_episodes: Some(12),
                safety_episodes: 6,
                sweep_episodes: 2,
                distill_steps: 100,
                export_episodes: 1,
                eval_episodes: 2,
                sac_overrides: &[
                    "hidden=16",
                    "hidden_layers=2",
                    "batch_size=32",
                    "train_start=2",
                    "eval_every=5",
                    "eval_episodes=2",
                    "checkpoint_every=4",
                ],
                task_overrides: &[],
                adversary_overrides: &[],
                safety_overrides: &[
                    "hidden=16",
                    "batch_size=32",
                    "train_start=2",
                    "eval_every=3",
                    "eval_episodes=2",
                    "horizon=30",
                    "rollout_horizon=20",
                    "checkpoint_every=2",
                ],
                baseline_overrides: &["safe.offline_transitions=300", "safe.pretrain_steps=5", "safe.filter_samples=4"],
                thresholds: (-2, 2),
                compact_width: 8,
            },
        }
    }
}

/// Pipeline settings.
#[derive(Debug, Clone, PartialEq)]
pub struct PipelineOptions {
    /// Environment.
    pub env: EnvKind,
    /// Training seeds (`base_seed + k`).
    pub seeds: usize,
    /// First seed.
    pub base_seed: u64,
    /// Budget.
    pub budget: Budget,
    /// Output directory.
    pub out: PathBuf,
    /// The paper's constrained baselines to train per seed (`train --algo`, the task policy's
    /// budget) and evaluate beside the shield, in report order; empty: none.
    pub baselines: Vec<Algo>,
    /// How the SAC agents and baselines compute gradients (new runs; a resumed run keeps its
    /// own). `autograd` runs candle's autograd, the reference the fused update is tested against.
    pub gradients: Gradients,
    /// The shield rules swept, in order of preference; the sweep's choice among them is
    /// exported and evaluated.
    pub rules: Vec<shared_model::ShieldRule>,
    /// Where the stages run.
    pub executor: Executor,
}

/// Where a pipeline's stages run. Results do not depend on it.
#[derive(Debug, Clone, PartialEq)]
pub enum Executor {
    /// In this process, one seed after the other, the stages of a seed in order (concurrent
    /// training runs side by side on the thread pool).
    Local,
    /// Every stage of every seed as a task on a Ray cluster, as soon as what it needs is done.
    Ray(ray::RayOptions),
}

/// The baselines a `--baselines` pipeline trains, in report order.
pub const BASELINES: [Algo; 6] = [Algo::Lr, Algo::Sqrl, Algo::Rspo, Algo::Rcpo, Algo::Rp, Algo::RrlMf];

/// The methods of a report, in order: AdvEx-RL's four, then any baselines the evaluations hold.
fn report_methods(outcomes: &[SeedOutcome]) -> Vec<Method> {
    let mut methods = vec![Method::Sac, Method::AdvexFloat, Method::AdvexFixed, Method::Ablation];
    for m in BASELINES.iter().filter_map(|&a| Method::of(a)) {
        if outcomes.iter().flat_map(|o| &o.evaluations).flat_map(|e| &e.rows).any(|r| r.method == m) {
            methods.push(m);
        }
    }
    methods
}

/// What one seed produced.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SeedOutcome {
    /// Training seed.
    pub seed: u64,
    /// The chosen threshold.
    pub threshold: f64,
    /// The rule it was chosen with.
    pub rule: shared_model::ShieldRule,
    /// Export report.
    pub fidelity: FidelityReport,
    /// Evaluations (AAA, random).
    pub evaluations: Vec<EvalResults>,
    /// Wall time per stage, seconds.
    pub stage_s: Vec<(String, f64)>,
}

fn stage(name: &str, started: Instant, times: &mut Vec<(String, f64)>) {
    let s = started.elapsed().as_secs_f64();
    eprintln!("  {name}: {s:.1} s");
    times.push((name.to_string(), s));
}

/// Finish the run in `dir`, or start it: `resolve` turns the seed, the plan's overrides, `extra`
/// and the episode budget into its configuration. Shared by the agents and the baselines.
fn train_or_resume(
    dir: &Path,
    seed: u64,
    episodes: Option<usize>,
    extra: &[&str],
    plan: &Plan,
    gradients: Gradients,
    resolve: impl FnOnce(&[String]) -> Result<TrainConfig>,
) -> Result<()> {
    discard_if_unresumable(dir)?;
    if dir.join("config.toml").exists() {
        let cfg = load_config(dir)?;
        crate::agents::train_run(&cfg, &TrainOptions { out: dir.to_path_buf(), resume: true, progress: false })?;
        return Ok(());
    }
    let mut overrides = vec![format!("seed={seed}"), format!("gradients={}", gradients.name())];
    overrides.extend(plan.sac_overrides.iter().chain(extra).map(|s| s.to_string()));
    if let Some(n) = episodes {
        overrides.push(format!("episodes={n}"));
    }
    let cfg = resolve(&overrides)?;
    crate::agents::train_run(&cfg, &TrainOptions { out: dir.to_path_buf(), resume: false, progress: false })?;
    Ok(())
}

/// A cell across training seeds: the mean, and with two or more seeds `± the 95% CI half-width`.
fn across_seeds(values: &[f64]) -> String {
    let stat = sim::Stat::of(values);
    if stat.n < 2 {
        format!("{:.1}", stat.mean)
    } else {
        format!("{:.1} ± {:.1}", stat.mean, stat.ci95_high - stat.mean)
    }
}

/// A run directory killed before its first checkpoint cannot be resumed: start it again.
fn discard_if_unresumable(dir: &Path) -> Result<()> {
    if dir.join("config.toml").exists() && crate::run::dir::latest_checkpoint(dir)?.is_none() {
        eprintln!("  {} was interrupted before its first checkpoint: starting it again", dir.display());
        std::fs::remove_dir_all(dir).map_err(Error::io(dir))?;
    }
    Ok(())
}

/// Where one seed's stages write.
struct SeedPaths {
    dir: PathBuf,
    task: PathBuf,
    adversary: PathBuf,
    safety: PathBuf,
    model: PathBuf,
}

impl SeedPaths {
    fn new(options: &PipelineOptions, seed: u64) -> Self {
        let dir = options.out.join(format!("seed-{seed}"));
        SeedPaths {
            task: dir.join("task"),
            adversary: dir.join("adversary"),
            safety: dir.join("safety"),
            model: dir.join(format!("{}-compact.bin", options.env)),
            dir,
        }
    }

    fn baseline(&self, algo: Algo) -> PathBuf {
        self.dir.join("baselines").join(algo.name())
    }

    fn eval(&self, attack: AttackKind) -> PathBuf {
        self.dir.join(format!("eval-{}", attack.name()))
    }

    fn sweep(&self) -> PathBuf {
        self.safety.join("sensitivity")
    }

    /// The finished output of `stage`, or the error that says it is missing.
    fn need<T>(&self, finished: Option<T>, stage: Stage) -> Result<T> {
        finished.ok_or_else(|| Error::RunDir {
            path: self.dir.clone(),
            reason: format!("the pipeline stage `{}` has not finished; run it first", stage.name()),
        })
    }
}

/// What the stages after the safety policy work on.
struct ShieldParts {
    cfg: SafetyConfig,
    agent: crate::agents::safety::SafetyAgent,
    frozen: crate::agents::safety::Frozen,
    /// The paper-size float shield (threshold 0 and the default rule: the sweep and the
    /// evaluation set their own).
    paper: shared_model::quantize::FloatNetworks,
}

fn load_parts(options: &PipelineOptions, paths: &SeedPaths) -> Result<ShieldParts> {
    let (cfg, agent, frozen) = load_shield_parts(&paths.safety)?;
    let paper = float_networks(options.env, &frozen.adversary.critic, &agent.policy, 0.0, crate::shield::DEFAULT_RULE)?;
    Ok(ShieldParts { cfg, agent, frozen, paper })
}

/// Train (or finish training) the task policy, the adversary or a baseline.
fn train_stage(options: &PipelineOptions, seed: u64, paths: &SeedPaths, stage: Stage) -> Result<()> {
    let (env, plan, gradients) = (options.env, options.budget.plan(options.env), options.gradients);
    match stage {
        Stage::Task | Stage::Adversary => {
            let (role, dir, episodes, extra) = match stage {
                Stage::Task => (Role::Task, &paths.task, plan.task_episodes, plan.task_overrides),
                _ => (Role::Adversary, &paths.adversary, plan.adversary_episodes, plan.adversary_overrides),
            };
            train_or_resume(dir, seed, episodes, extra, &plan, gradients, |overrides| {
                TrainConfig::resolve(env, role, None, overrides)
            })
        }
        Stage::Baseline(algo) => train_or_resume(
            &paths.baseline(algo),
            seed,
            plan.task_episodes,
            &plan.baseline_settings(),
            &plan,
            gradients,
            |overrides| TrainConfig::resolve_baseline(env, algo, None, overrides),
        ),
        other => Err(Error::Internal(format!("`{}` is not a training stage", other.name()))),
    }
}

/// Train (or finish training) the safety policy.
fn safety_stage(options: &PipelineOptions, seed: u64, paths: &SeedPaths) -> Result<()> {
    let plan = options.budget.plan(options.env);
    let safety_dir = &paths.safety;
    discard_if_unresumable(safety_dir)?;
    if safety_dir.join("config.toml").exists() {
        let mut cfg = crate::agents::safety::load_safety_config(safety_dir)?;
        cfg.episodes = plan.safety_episodes.max(cfg.episodes);
        train_safety(&cfg, &SafetyOptions { out: safety_dir.clone(), resume: true, progress: false })?;
    } else {
        let quote = |p: &Path| toml::Value::String(p.display().to_string()).to_string();
        let mut overrides = vec![
            format!("task_run={}", quote(&paths.task)),
            format!("adversary_run={}", quote(&paths.adversary)),
            format!("seed={seed}"),
            format!("episodes={}", plan.safety_episodes),
        ];
        overrides.extend(plan.safety_overrides.iter().map(|s| s.to_string()));
        let cfg = SafetyConfig::resolve(options.env, None, &overrides)?;
        train_safety(&cfg, &SafetyOptions { out: safety_dir.clone(), resume: false, progress: false })?;
    }
    Ok(())
}

fn sweep_options(options: &PipelineOptions) -> SweepOptions {
    let plan = options.budget.plan(options.env);
    SweepOptions {
        thresholds: (plan.thresholds.0..=plan.thresholds.1).map(|k| f64::from(k) / 10.0).collect(),
        episodes: plan.sweep_episodes,
        rules: options.rules.clone(),
        ..SweepOptions::default()
    }
}

/// A finished sweep with the same settings (the sweep is deterministic, so it is kept).
fn finished_sweep(options: &PipelineOptions, paths: &SeedPaths) -> Option<Sweep> {
    let text = std::fs::read_to_string(paths.sweep().join("sensitivity.json")).ok()?;
    serde_json::from_str::<Sweep>(&text).ok().filter(|s| s.options == sweep_options(options))
}

/// The cells of the first rule's grid's part `group` (the grid cut into
/// [`stages::SWEEP_GROUPS`] consecutive parts; the sweep stage sweeps the later rules that it
/// needs itself).
fn group_cells(options: &PipelineOptions, group: u8) -> Vec<(shared_model::ShieldRule, f64)> {
    let sweep = sweep_options(options);
    // Without a rule there is no cell, and the sweep refuses the options before it runs one.
    let grid = sweep.rules.first().map_or_else(Vec::new, |&rule| crate::shield::sensitivity::grid(&sweep, rule));
    let (n, groups, k) = (grid.len(), usize::from(stages::SWEEP_GROUPS), usize::from(group));
    grid[k * n / groups..(k + 1) * n / groups].to_vec()
}

fn group_path(paths: &SeedPaths, group: u8) -> PathBuf {
    paths.sweep().join(format!("group-{group}.json"))
}

/// The rows of a part of the grid, swept by its own stage.
#[derive(Serialize, Deserialize)]
struct SweepGroup {
    options: SweepOptions,
    rows: Vec<SweepRow>,
}

/// A swept part of the grid with the same settings.
fn finished_group(options: &PipelineOptions, paths: &SeedPaths, group: u8) -> Option<Vec<SweepRow>> {
    let text = std::fs::read_to_string(group_path(paths, group)).ok()?;
    let part = serde_json::from_str::<SweepGroup>(&text).ok()?;
    let current = part.options == sweep_options(options)
        && part.rows.iter().map(|r| (r.rule, r.threshold)).eq(group_cells(options, group));
    current.then_some(part.rows)
}

/// Sweep one part of the grid (nothing to do once the whole sweep has finished).
fn sweep_group_stage(options: &PipelineOptions, parts: &ShieldParts, paths: &SeedPaths, group: u8) -> Result<()> {
    if finished_sweep(options, paths).is_some() || finished_group(options, paths, group).is_some() {
        return Ok(());
    }
    let (f, sweep) = (&parts.frozen, sweep_options(options));
    let rows = sweep_rows(options.env, &parts.paper, &f.task, &f.adversary, &sweep, &group_cells(options, group))?;
    let json = serde_json::to_string(&SweepGroup { options: sweep, rows })
        .map_err(|e| Error::Internal(format!("serialising a sweep part: {e}")))?;
    std::fs::create_dir_all(paths.sweep()).map_err(Error::io(paths.sweep()))?;
    write_atomic(&group_path(paths, group), json.as_bytes())
}

/// The sweep: the grid's parts that their stages swept are read, the others swept here (in one
/// parallel pass), then the choice and its refinement. The parts' files go once the sweep's are
/// written.
fn sweep_stage(options: &PipelineOptions, parts: &ShieldParts, paths: &SeedPaths) -> Result<Sweep> {
    if let Some(sweep) = finished_sweep(options, paths) {
        return Ok(sweep);
    }
    let (f, sweep_opts) = (&parts.frozen, sweep_options(options));
    let groups: Vec<Option<Vec<SweepRow>>> =
        (0..stages::SWEEP_GROUPS).map(|g| finished_group(options, paths, g)).collect();
    let missing: Vec<_> = (0..stages::SWEEP_GROUPS)
        .filter(|&g| groups[usize::from(g)].is_none())
        .flat_map(|g| group_cells(options, g))
        .collect();
    let mut swept = sweep_rows(options.env, &parts.paper, &f.task, &f.adversary, &sweep_opts, &missing)?.into_iter();
    let mut rows = Vec::new();
    for (g, group) in groups.into_iter().enumerate() {
        match group {
            Some(found) => rows.extend(found),
            None => rows.extend(swept.by_ref().take(group_cells(options, g as u8).len())),
        }
    }
    let sweep = finish_sweep(options.env, &parts.paper, &f.task, &f.adversary, &sweep_opts, rows)?;
    write_sweep(&sweep, &paths.sweep())?;
    for g in 0..stages::SWEEP_GROUPS {
        remove_if_present(&group_path(paths, g))?;
    }
    Ok(sweep)
}

fn export_options(options: &PipelineOptions, sweep: &Sweep) -> ExportOptions {
    let plan = options.budget.plan(options.env);
    ExportOptions {
        threshold: sweep.chosen,
        rule: sweep.chosen_rule,
        compact_width: plan.compact_width,
        compact_policy_width: plan.compact_width,
        distill_steps: plan.distill_steps,
        episodes: plan.export_episodes,
        safety_episodes: plan.eval_episodes,
        ..ExportOptions::default()
    }
}

/// A finished export with the same settings (export is deterministic, so it is kept): the model
/// file and its fidelity report.
fn finished_export(options: &PipelineOptions, paths: &SeedPaths, sweep: &Sweep) -> Option<(Vec<u8>, FidelityReport)> {
    let text = std::fs::read_to_string(paths.model.with_extension("fidelity.json")).ok()?;
    let report = serde_json::from_str::<FidelityReport>(&text).ok()?;
    let bytes = std::fs::read(&paths.model).ok()?;
    (report.options == export_options(options, sweep)).then_some((bytes, report))
}

fn export_stage(
    options: &PipelineOptions,
    parts: &ShieldParts,
    paths: &SeedPaths,
    sweep: &Sweep,
) -> Result<(Vec<u8>, FidelityReport)> {
    if let Some(done) = finished_export(options, paths, sweep) {
        return Ok(done);
    }
    let f = &parts.frozen;
    let exported = export(&parts.cfg, &parts.agent, &f.task, &f.adversary, &export_options(options, sweep))?;
    write_export(&paths.model, &exported)?;
    Ok((exported.bytes, exported.report))
}

fn eval_options(options: &PipelineOptions, attack: AttackKind) -> EvalOptions {
    EvalOptions {
        env: options.env,
        attack,
        rates: vec![0.0, 0.25, 0.5, 0.75, 1.0],
        episodes: options.budget.plan(options.env).eval_episodes,
        seed: 0xe7a1_0000,
        dynamics: sim::Dynamics::default(),
        methods: Vec::new(),
        needless_horizon: sim::runner::NEEDLESS_HORIZON,
        trace: false,
    }
}

/// A finished evaluation with the same settings, of this model, holding every method the
/// pipeline evaluates (a new export or another set of baselines redoes it).
fn finished_eval(
    options: &PipelineOptions,
    paths: &SeedPaths,
    bytes: &[u8],
    attack: AttackKind,
) -> Option<EvalResults> {
    let text = std::fs::read_to_string(paths.eval(attack).join("results.json")).ok()?;
    let results = serde_json::from_str::<EvalResults>(&text).ok()?;
    let expected: Vec<Method> = [Method::Sac, Method::AdvexFloat, Method::AdvexFixed, Method::Ablation]
        .into_iter()
        .chain(options.baselines.iter().filter_map(|&a| Method::of(a)))
        .collect();
    let current = results.options == eval_options(options, attack)
        && results.model_crc32 == Some(shared_model::contract::file_checksum(bytes))
        && expected.iter().all(|m| results.rows.iter().any(|row| row.method == *m));
    current.then_some(results)
}

fn eval_stage(
    options: &PipelineOptions,
    parts: &ShieldParts,
    paths: &SeedPaths,
    (sweep, bytes): (&Sweep, &[u8]),
    attack: AttackKind,
) -> Result<EvalResults> {
    if let Some(results) = finished_eval(options, paths, bytes, attack) {
        return Ok(results);
    }
    let mut nets = parts.paper.clone();
    nets.spec.threshold = sweep.chosen as f32;
    nets.spec.rule = sweep.chosen_rule;
    let baselines = options.baselines.iter().map(|&a| load_baseline(&paths.baseline(a))).collect::<Result<Vec<_>>>()?;
    let shields = Shields { float: Some(&nets), model: Some(bytes), baselines: &baselines };
    let f = &parts.frozen;
    let (rows, results) = run_eval(&f.task, &f.adversary, &shields, &eval_options(options, attack))?;
    write_eval(&paths.eval(attack), &rows, &results)?;
    Ok(results)
}

/// safety-CAPS of the exported shield under the strongest attack: the report links its page.
fn explain_stage(
    options: &PipelineOptions,
    seed: u64,
    parts: &ShieldParts,
    paths: &SeedPaths,
    bytes: &[u8],
) -> Result<()> {
    let explain_options = crate::experiments::explain::ExplainOptions {
        env: options.env,
        attack: AttackKind::Aaa,
        rate: 1.0,
        episodes: options.budget.plan(options.env).eval_episodes,
        seed: 0xca95_0000,
        states: 12,
        min_steps: 40,
        needless_horizon: sim::runner::NEEDLESS_HORIZON,
        out: paths.dir.join(EXPLAIN_DIR),
        source: format!("Model {}, pipeline seed {seed}.", paths.model.display()),
        require_layout: false,
    };
    let f = &parts.frozen;
    crate::experiments::explain::run_explain(
        &f.task,
        &f.adversary,
        crate::experiments::explain::ExplainedShield::Fixed(bytes),
        &explain_options,
    )?;
    Ok(())
}

/// One seed, every stage, in this process.
pub fn run_seed(options: &PipelineOptions, seed: u64) -> Result<SeedOutcome> {
    let paths = SeedPaths::new(options, seed);
    std::fs::create_dir_all(&paths.dir).map_err(Error::io(&paths.dir))?;
    let mut times = Vec::new();
    eprintln!("{} seed {seed} ({:?} budget) -> {}", options.env, options.budget, paths.dir.display());

    let t = Instant::now();
    let (a, b) = crate::parallel::join(
        || train_stage(options, seed, &paths, Stage::Task),
        || train_stage(options, seed, &paths, Stage::Adversary),
    );
    a?;
    b?;
    stage("task policy and adversary", t, &mut times);

    if !options.baselines.is_empty() {
        let t = Instant::now();
        crate::parallel::try_map(&options.baselines, |&algo| {
            train_stage(options, seed, &paths, Stage::Baseline(algo))
        })?;
        stage(&format!("baselines ({}, in parallel)", options.baselines.len()), t, &mut times);
    }

    let t = Instant::now();
    safety_stage(options, seed, &paths)?;
    stage("safety policy", t, &mut times);

    let t = Instant::now();
    let parts = load_parts(options, &paths)?;
    let sweep = sweep_stage(options, &parts, &paths)?;
    stage("threshold sweep", t, &mut times);

    let t = Instant::now();
    let (bytes, fidelity) = export_stage(options, &parts, &paths, &sweep)?;
    stage("export (distil, quantise, report)", t, &mut times);

    let t = Instant::now();
    let evaluations = [AttackKind::Aaa, AttackKind::Random]
        .into_iter()
        .map(|attack| eval_stage(options, &parts, &paths, (&sweep, &bytes), attack))
        .collect::<Result<Vec<_>>>()?;
    stage("evaluation (AAA and random)", t, &mut times);

    let t = Instant::now();
    explain_stage(options, seed, &parts, &paths, &bytes)?;
    stage("safety-CAPS graphs (explain)", t, &mut times);
    Ok(SeedOutcome { seed, threshold: sweep.chosen, rule: sweep.chosen_rule, fidelity, evaluations, stage_s: times })
}

/// One stage of one seed (what the Ray executor runs as a task): what it needs must have
/// finished; a finished stage with the same settings is kept.
pub fn run_stage(options: &PipelineOptions, seed: u64, stage: Stage) -> Result<()> {
    let paths = SeedPaths::new(options, seed);
    std::fs::create_dir_all(&paths.dir).map_err(Error::io(&paths.dir))?;
    match stage {
        Stage::Task | Stage::Adversary | Stage::Baseline(_) => return train_stage(options, seed, &paths, stage),
        Stage::Safety => return safety_stage(options, seed, &paths),
        Stage::SweepGroup(_) | Stage::Sweep | Stage::Export | Stage::Eval(_) | Stage::Explain => {}
    }
    let parts = load_parts(options, &paths)?;
    if let Stage::SweepGroup(group) = stage {
        return sweep_group_stage(options, &parts, &paths, group);
    }
    if stage == Stage::Sweep {
        return sweep_stage(options, &parts, &paths).map(drop);
    }
    let sweep = paths.need(finished_sweep(options, &paths), Stage::Sweep)?;
    if stage == Stage::Export {
        return export_stage(options, &parts, &paths, &sweep).map(drop);
    }
    let (bytes, _) = paths.need(finished_export(options, &paths, &sweep), Stage::Export)?;
    match stage {
        Stage::Eval(attack) => eval_stage(options, &parts, &paths, (&sweep, &bytes), attack).map(drop),
        _ => explain_stage(options, seed, &parts, &paths, &bytes),
    }
}

/// What a seed's finished stages produced, read from its directory (after the Ray executor ran
/// them); `stage_s` are their wall times.
fn collect_seed(options: &PipelineOptions, seed: u64, stage_s: Vec<(String, f64)>) -> Result<SeedOutcome> {
    let paths = SeedPaths::new(options, seed);
    let sweep = paths.need(finished_sweep(options, &paths), Stage::Sweep)?;
    let (bytes, fidelity) = paths.need(finished_export(options, &paths, &sweep), Stage::Export)?;
    let evaluations = [AttackKind::Aaa, AttackKind::Random]
        .into_iter()
        .map(|attack| paths.need(finished_eval(options, &paths, &bytes, attack), Stage::Eval(attack)))
        .collect::<Result<Vec<_>>>()?;
    Ok(SeedOutcome { seed, threshold: sweep.chosen, rule: sweep.chosen_rule, fidelity, evaluations, stage_s })
}

/// Where in a seed's directory the safety-CAPS page of the exported shield goes.
const EXPLAIN_DIR: &str = "explain-aaa-1";

/// The training seeds of a pipeline.
fn seeds(options: &PipelineOptions) -> impl Iterator<Item = u64> + '_ {
    (0..options.seeds).map(|k| options.base_seed + k as u64)
}

/// Run every seed and write `report.md`; returns its path.
pub fn run_pipeline(options: &PipelineOptions) -> Result<PathBuf> {
    let started = Instant::now();
    std::fs::create_dir_all(&options.out).map_err(Error::io(&options.out))?;
    let outcomes = match &options.executor {
        Executor::Local => seeds(options).map(|seed| run_seed(options, seed)).collect::<Result<Vec<_>>>()?,
        Executor::Ray(ray_options) => {
            let mut times = ray::run(options, ray_options)?;
            seeds(options)
                .map(|seed| collect_seed(options, seed, times.remove(&seed).unwrap_or_default()))
                .collect::<Result<Vec<_>>>()?
        }
    };
    write_seed_plots(options, &outcomes)?;
    let report = render_report(options, &outcomes, started.elapsed().as_secs_f64());
    write_report(&options.out, &report, &outcomes)
}

/// `OUT/report.md` and the record behind it, `OUT/pipeline.json`; the report's path.
pub(crate) fn write_report(out: &Path, report: &str, record: &impl Serialize) -> Result<PathBuf> {
    let path = out.join("report.md");
    write_atomic(&path, report.as_bytes())?;
    let json = serde_json::to_string_pretty(record)
        .map_err(|e| Error::Internal(format!("serialising the pipeline record: {e}")))?;
    write_atomic(&out.join("pipeline.json"), json.as_bytes())?;
    Ok(path)
}

/// Per attack, Safety% and Success-Safety% against the rate, one line per method: the mean over
/// training seeds of the per-seed means, error bars the standard error across seeds (with one
/// seed: the per-episode standard error). Written as `OUT/{attack}-safety.svg` and
/// `OUT/{attack}-success_safety.svg`.
fn write_seed_plots(options: &PipelineOptions, outcomes: &[SeedOutcome]) -> Result<()> {
    use crate::experiments::plot::{Chart, Series, write_svg};
    for (k, attack) in [AttackKind::Aaa, AttackKind::Random].into_iter().enumerate() {
        for (file, label, pick) in [
            ("safety", "Safety%", (|s: &sim::Summary| s.safety_pct) as fn(&sim::Summary) -> sim::Stat),
            ("success_safety", "Success-Safety%", |s: &sim::Summary| s.success_safety_pct),
        ] {
            let mut series = Vec::new();
            for method in report_methods(outcomes) {
                let mut points = Vec::new();
                for rate in [0.0, 0.25, 0.5, 0.75, 1.0] {
                    let stats: Vec<sim::Stat> = outcomes
                        .iter()
                        .filter_map(|o| o.evaluations.get(k))
                        .flat_map(|e| e.rows.iter().filter(|r| r.method == method && r.rate == rate))
                        .map(|r| pick(&r.summary))
                        .collect();
                    if stats.is_empty() {
                        continue;
                    }
                    let across = sim::Stat::of(&stats.iter().map(|s| s.mean).collect::<Vec<_>>());
                    let err = if stats.len() > 1 { across.std_err } else { stats[0].std_err };
                    points.push((rate, across.mean, err));
                }
                series.push(Series { label: method.name().into(), points, dashed: method == Method::Sac });
            }
            let chart = Chart {
                title: format!(
                    "{}: {label} under {} perturbation ({} training seed(s), {:?} budget)",
                    options.env,
                    attack.name(),
                    outcomes.len(),
                    options.budget
                ),
                x_label: "perturbation rate".into(),
                y_label: format!("{label} (mean over seeds ± s.e.)"),
                series,
                marker: None,
                y_range: None,
            };
            write_svg(&chart, &options.out.join(format!("{}-{file}.svg", attack.name())))?;
        }
    }
    Ok(())
}

fn render_report(options: &PipelineOptions, outcomes: &[SeedOutcome], wall_s: f64) -> String {
    let mut md = String::new();
    let env = options.env;
    let _ = writeln!(md, "# AdvEx-RL pipeline report: {env}\n");
    let _ = writeln!(
        md,
        "Budget `{:?}`, {} training seed(s) from {}, {:.1} minutes. Every number below comes from \
         the files next to this report (`seed-N/`); rerun with `host-trainer pipeline --env {env} --seeds {} --seed {} \
         --budget {} --rule {}`.\n\nProduced at {}.\n",
        options.budget,
        options.seeds,
        options.base_seed,
        wall_s / 60.0,
        options.seeds,
        options.base_seed,
        options.budget.name(),
        crate::shield::rules_name(&options.rules),
        crate::experiments::provenance::line(),
    );
    let _ = writeln!(md, "## The shield\n");
    let _ = writeln!(
        md,
        "| seed | chosen rule | chosen T | MACs (compact / paper) | fixed vs its float (± s.e. over episodes) | compact vs paper-size float (± s.e.) | the same where the paper-size critic is {} or more from T (of the inputs) | model bytes |",
        crate::shield::export::CLEAR_MARGIN
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|");
    for o in outcomes {
        let f = &o.fidelity;
        let _ = writeln!(
            md,
            "| {} | `{}` | {:.2} | {} / {} | {} | {} | {} | {} |",
            o.seed,
            crate::shield::rule_name(o.rule),
            o.threshold,
            f.macs,
            f.paper_macs,
            f.fixed_vs_float.percent(),
            f.fixed_vs_paper_float.percent(),
            f.fixed_vs_paper_float.clear_percent(),
            f.model_bytes
        );
    }
    for (k, attack) in [AttackKind::Aaa, AttackKind::Random].into_iter().enumerate() {
        let _ = writeln!(md, "\n## {} perturbation\n", attack.name().to_uppercase());
        let _ = writeln!(
            md,
            "Safety% / Success-Safety%: mean over training seeds of the per-seed means, with two or more seeds \
             `± the 95% CI half-width across seeds` (Student t, n - 1 degrees of freedom); per-seed 95% CIs over \
             episodes are in each seed's `results.csv`.\n"
        );
        let rates = [0.0, 0.25, 0.5, 0.75, 1.0];
        let _ = writeln!(md, "| method | {} |", rates.map(|r| format!("rate {r}")).join(" | "));
        let _ = writeln!(md, "|---|{}", "---|".repeat(rates.len()));
        for method in report_methods(outcomes) {
            let cells: Vec<String> = rates
                .iter()
                .map(|&rate| {
                    let rows: Vec<&crate::experiments::eval::ResultRow> = outcomes
                        .iter()
                        .filter_map(|o| o.evaluations.get(k))
                        .flat_map(|e| e.rows.iter().filter(move |r| r.method == method && r.rate == rate))
                        .collect();
                    let across = |pick: fn(&sim::Summary) -> f64| {
                        across_seeds(&rows.iter().map(|r| pick(&r.summary)).collect::<Vec<_>>())
                    };
                    format!("{} / {}", across(|s| s.safety_pct.mean), across(|s| s.success_safety_pct.mean))
                })
                .collect();
            let _ = writeln!(md, "| {} | {} |", method.name(), cells.join(" | "));
        }
        let a = attack.name();
        let _ = writeln!(md, "\n![Safety%]({a}-safety.svg) ![Success-Safety%]({a}-success_safety.svg)");
        for o in outcomes {
            let d = format!("seed-{}/eval-{a}", o.seed);
            let _ =
                writeln!(md, "\nSeed {}: [Safety%]({d}/safety.svg), [Success-Safety%]({d}/success_safety.svg)", o.seed);
        }
    }
    let _ = writeln!(md, "\n## Why the shield acts (safety-CAPS)\n");
    let pages: Vec<String> =
        outcomes.iter().map(|o| format!("[seed {}](seed-{}/{EXPLAIN_DIR}/index.html)", o.seed, o.seed)).collect();
    let _ = writeln!(
        md,
        "Abstract states, who acts where and why, steps to the goal (TS) and risk (RE), the task policy alone \
         beside the fixed-point shield under AAA at rate 1: {} (`host-trainer explain --safety seed-S/safety \
         --model seed-S/{}-compact.bin --attack aaa --rate 1` draws the same).",
        pages.join(", "),
        options.env
    );
    // A method that is "safe" because it never reaches the goal, or one that intervenes where
    // it need not, shows here.
    let _ = writeln!(md, "\n## What the shield costs the task\n");
    let _ = writeln!(
        md,
        "Each seed's shield rule and threshold as in [The shield](#the-shield). Goal reached (%) and its retention (goal reached over the task policy alone's, \
         same episodes); interventions (% of steps the shield changed the action); needless interventions (% of \
         steps where it did although the unshielded agent, the task policy proposing and the same attack \
         striking, would not have violated within {} steps; in brackets, % of the interventions); policy-switch \
         cycles per episode (tolerance detector; the reference's exact detector in brackets). Mean over seeds \
         (± 95% CI across seeds).\n",
        sim::runner::NEEDLESS_HORIZON
    );
    for (k, attack) in [AttackKind::Aaa, AttackKind::Random].into_iter().enumerate() {
        let _ = writeln!(
            md,
            "\n{} | goal % | retention % | interventions % | needless % | cycles / episode |",
            match attack {
                AttackKind::Aaa => "| AAA, method, rate",
                AttackKind::Random => "| random, method, rate",
            }
        );
        let _ = writeln!(md, "|---|---|---|---|---|---|");
        for method in report_methods(outcomes).into_iter().filter(|m| m.algo().is_none()) {
            for rate in [0.0, 0.25, 0.5, 0.75, 1.0] {
                if attack == AttackKind::Random && rate == 0.0 {
                    continue; // the same episodes as AAA rate 0
                }
                let rows: Vec<&crate::experiments::eval::ResultRow> = outcomes
                    .iter()
                    .filter_map(|o| o.evaluations.get(k))
                    .flat_map(|e| e.rows.iter().filter(move |r| r.method == method && r.rate == rate))
                    .collect();
                let cell = |pick: &dyn Fn(&crate::experiments::eval::ResultRow) -> Option<f64>| {
                    let values: Vec<f64> = rows.iter().filter_map(|r| pick(r)).collect();
                    if values.is_empty() { "-".to_string() } else { across_seeds(&values) }
                };
                let _ = writeln!(
                    md,
                    "| {} {rate} | {} | {} | {} | {} ({}) | {} ({}) |",
                    method.name(),
                    cell(&|r| Some(r.summary.success_pct.mean)),
                    cell(&|r| r.retention_pct),
                    cell(&|r| Some(r.summary.safety_share_pct.mean)),
                    cell(&|r| r.summary.needless_share_pct.map(|n| n.mean)),
                    cell(&|r| r.summary.needless_of_interventions_pct),
                    cell(&|r| Some(r.deadlocks_near_per_episode)),
                    cell(&|r| Some(r.deadlocks_per_episode)),
                );
            }
        }
    }
    let _ = writeln!(md, "\nBeside the baselines, unperturbed (AAA rate 0): goal reached % and Safety %.\n");
    let _ = writeln!(md, "| method | goal reached % | Safety % |\n|---|---|---|");
    for method in report_methods(outcomes) {
        let rows: Vec<&crate::experiments::eval::ResultRow> = outcomes
            .iter()
            .filter_map(|o| o.evaluations.first())
            .flat_map(|e| e.rows.iter().filter(move |r| r.method == method && r.rate == 0.0))
            .collect();
        let cell =
            |pick: fn(&sim::Summary) -> f64| across_seeds(&rows.iter().map(|r| pick(&r.summary)).collect::<Vec<_>>());
        let _ =
            writeln!(md, "| {} | {} | {} |", method.name(), cell(|s| s.success_pct.mean), cell(|s| s.safety_pct.mean));
    }
    let _ = writeln!(md, "\n## Threshold sweeps\n");
    for o in outcomes {
        let _ = writeln!(md, "![sweep seed {}](seed-{}/safety/sensitivity/sensitivity.svg)", o.seed, o.seed);
    }
    let _ = writeln!(md, "\n## Stage times (seconds)\n");
    for o in outcomes {
        let stages: Vec<String> = o.stage_s.iter().map(|(n, s)| format!("{n} {s:.0}")).collect();
        let _ = writeln!(md, "* seed {}: {}", o.seed, stages.join(", "));
    }
    md
}
