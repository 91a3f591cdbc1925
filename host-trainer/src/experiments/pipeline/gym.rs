//! `host-trainer pipeline --env gym:ENV_ID`: the paper's protocol in a Gymnasium environment,
//! per training seed (the seeds in parallel, one thread and one environment process each):
//! task policy, adversary, safety policy, threshold sweep, compact fixed-point export, and the
//! evaluation of the task policy alone and behind the exported shield under AAA and Safety Gym's
//! random attack, into `OUT/report.md`.
//!
//! A stage whose output is complete is kept, a training run that stopped resumes from its
//! checkpoint, so running the same command again finishes an interrupted pipeline.
//!
//! Budgets are in environment steps, because the environment is the cost: Safety-Gymnasium's
//! CarGoal1 runs at about 300 steps per second per core here, CarButton1 at about 80. The quick
//! budget (about 0.4 M steps per seed, most of it training) finishes CarGoal1 with two seeds in
//! under an hour on this machine, and its agents are correspondingly modest.

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use sim::EnvName;

use super::Budget;
use crate::agents::safety::{Frozen, SafetyConfig, SafetyOptions, load_safety, train_safety};
use crate::agents::train::{TrainOptions, load_config};
use crate::agents::{gym, train_run};
use crate::config::{Role, TrainConfig};
use crate::experiments::eval_gym::{GymEvalRow, run_gym_eval, write_gym_eval};
use crate::experiments::scenario::AttackKind;
use crate::run::dir::{latest_checkpoint, read_json};
use crate::shield::export::{ExportOptions, Size};
use crate::shield::export_gym::{GymFidelityReport, export_gym, gym_export_defaults, write_gym_export};
use crate::shield::sensitivity_gym::{GymSweep, run_gym_sweep, write_gym_sweep};
use crate::{Error, Result};

/// What a budget runs per seed in a Gymnasium environment.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GymPlan {
    /// Task policy episodes (1000 steps each in Safety Gym).
    pub task_episodes: usize,
    /// Adversary episodes.
    pub adversary_episodes: usize,
    /// Safety policy episodes.
    pub safety_episodes: usize,
    /// Sweep episodes per threshold and rate.
    pub sweep_episodes: usize,
    /// Recorded export episodes per attack and rate.
    pub export_episodes: usize,
    /// Evaluation episodes per method, attack and rate.
    pub eval_episodes: usize,
}

impl GymPlan {
    /// The budget's plan. `quick`: the counts measured to finish CarGoal1 with two seeds within
    /// an hour here (task 100 episodes, about 7 minutes; adversary 150, 7; safety 40, 3; sweep,
    /// export and evaluation about 6). `paper`: ten times the training, 20 evaluation episodes
    /// per rate (the reference's Safety Gym tests).
    pub fn of(budget: Budget) -> GymPlan {
        match budget {
            Budget::Quick => GymPlan {
                task_episodes: 100,
                adversary_episodes: 150,
                safety_episodes: 40,
                sweep_episodes: 3,
                export_episodes: 2,
                eval_episodes: 5,
            },
            Budget::Paper => GymPlan {
                task_episodes: 1000,
                adversary_episodes: 1500,
                safety_episodes: 400,
                sweep_episodes: 10,
                export_episodes: 10,
                eval_episodes: 20,
            },
            Budget::Smoke => GymPlan {
                task_episodes: 6,
                adversary_episodes: 6,
                safety_episodes: 4,
                sweep_episodes: 1,
                export_episodes: 1,
                eval_episodes: 1,
            },
        }
    }
}

/// A Gymnasium pipeline's settings.
#[derive(Debug, Clone)]
pub struct GymPipelineOptions {
    /// The environment (`gym:ENV_ID`).
    pub env: EnvName,
    /// Python files the bridge imports first.
    pub imports: Vec<PathBuf>,
    /// Training seeds.
    pub seeds: usize,
    /// The first.
    pub base_seed: u64,
    /// The budget (its name goes into the report).
    pub budget: Budget,
    /// What it runs: [`GymPlan::of`] the budget, or a plan of one's own.
    pub plan: GymPlan,
    /// Output directory.
    pub out: PathBuf,
    /// The exported shield's rule.
    pub rule: shared_model::ShieldRule,
}

/// One seed's results.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct GymSeedOutcome {
    /// The training seed.
    pub seed: u64,
    /// The chosen threshold.
    pub threshold: f64,
    /// The export's report.
    pub export: GymFidelityReport,
    /// The evaluation, both attacks.
    pub eval: Vec<GymEvalRow>,
    /// Wall time of this seed's stages run now, seconds.
    pub wall_s: f64,
}

/// What a training stage in `dir` must do: nothing (its newest checkpoint is after `episodes`),
/// resume from that checkpoint, or start afresh (whatever is there without a checkpoint is
/// removed).
enum StageRun {
    Done,
    Resume,
    Fresh,
}

fn stage_run(dir: &Path, episodes: usize) -> Result<StageRun> {
    if let Some(checkpoint) = latest_checkpoint(dir)? {
        let done: serde_json::Value = read_json(&checkpoint.join("progress.json"))?;
        return Ok(if done["episode"].as_u64() == Some(episodes as u64) { StageRun::Done } else { StageRun::Resume });
    }
    if dir.exists() {
        std::fs::remove_dir_all(dir).map_err(Error::io(dir))?;
    }
    Ok(StageRun::Fresh)
}

/// Train `config` into `dir`: kept when complete, resumed when a checkpoint is there, else fresh.
fn train_stage(config: &TrainConfig, dir: &Path) -> Result<()> {
    let options = |resume| TrainOptions { out: dir.to_path_buf(), resume, progress: false };
    match stage_run(dir, config.episodes)? {
        StageRun::Done => {}
        StageRun::Resume => {
            train_run(&TrainConfig { episodes: config.episodes, ..load_config(dir)? }, &options(true))?;
        }
        StageRun::Fresh => {
            train_run(config, &options(false))?;
        }
    }
    Ok(())
}

/// The safety stage, kept, resumed or fresh like [`train_stage`].
fn safety_stage(config: &SafetyConfig, dir: &Path) -> Result<()> {
    let options = |resume| SafetyOptions { out: dir.to_path_buf(), resume, progress: false };
    match stage_run(dir, config.episodes)? {
        StageRun::Done => {}
        StageRun::Resume => {
            let resumed = crate::agents::safety::load_safety_config(dir)?;
            train_safety(&SafetyConfig { episodes: config.episodes, ..resumed }, &options(true))?;
        }
        StageRun::Fresh => {
            train_safety(config, &options(false))?;
        }
    }
    Ok(())
}

/// One seed's protocol in `OUT/seed-N`.
fn run_gym_seed(options: &GymPipelineOptions, seed: u64) -> Result<GymSeedOutcome> {
    let started = Instant::now();
    let plan = options.plan;
    let dir = options.out.join(format!("seed-{seed}"));
    let id =
        options.env.gym_id().ok_or_else(|| Error::Internal("a Gymnasium pipeline for a paper environment".into()))?;
    let label = |stage: &str| eprintln!("{} seed {seed}: {stage}", options.env);
    for (role, episodes, name) in
        [(Role::Task, plan.task_episodes, "task"), (Role::Adversary, plan.adversary_episodes, "adversary")]
    {
        label(name);
        let mut config =
            TrainConfig { seed, episodes, gym_imports: options.imports.clone(), ..TrainConfig::gym_defaults(id, role) };
        if options.budget == Budget::Smoke {
            config = TrainConfig {
                hidden: 16,
                batch_size: 32,
                updates_per_episode: 4,
                warmup_transitions: Some(64),
                eval_every: 3,
                eval_episodes: 1,
                checkpoint_every: 3,
                ..config
            };
        }
        config.validate()?;
        train_stage(&config, &dir.join(name))?;
    }
    label("safety");
    let safety_dir = dir.join("safety");
    let mut safety = SafetyConfig {
        seed,
        episodes: plan.safety_episodes,
        task_run: dir.join("task").display().to_string(),
        adversary_run: dir.join("adversary").display().to_string(),
        ..SafetyConfig::gym_defaults(id)
    };
    if options.budget == Budget::Smoke {
        safety = SafetyConfig {
            hidden: 16,
            batch_size: 32,
            updates_per_episode: 3,
            rollout_every: 4,
            eval_every: 2,
            eval_episodes: 1,
            checkpoint_every: 2,
            ..safety
        };
    }
    safety.validate()?;
    safety_stage(&safety, &safety_dir)?;
    let (config, agent) = load_safety(&safety_dir)?;
    let frozen = Frozen::load(&config)?;
    let mut env = gym::spawn(&options.env, &frozen.gym_imports)?;

    let sweep_path = safety_dir.join("sensitivity").join("sensitivity.json");
    let sweep: GymSweep = if sweep_path.exists() {
        read_json(&sweep_path)?
    } else {
        label("sweep");
        let thresholds = [0.5, 1.0, 2.0, 3.0, 5.0, 8.0, 12.0, 20.0];
        let sweep = run_gym_sweep(
            &config,
            &agent,
            &frozen,
            &mut env,
            &thresholds,
            &[0.0, 0.5, 1.0],
            plan.sweep_episodes,
            seed.wrapping_mul(0x5e5e) ^ 0x5e_5e00,
            1.0,
            options.rule,
        )?;
        write_gym_sweep(&sweep, &safety_dir.join("sensitivity"))?;
        sweep
    };

    let model_path = dir.join(format!("{}-compact.bin", options.env.slug()));
    let report_path = model_path.with_extension("fidelity.json");
    let export: GymFidelityReport = if report_path.exists() {
        read_json(&report_path)?
    } else {
        label("export");
        let defaults = gym_export_defaults();
        let export_options = ExportOptions {
            threshold: sweep.chosen,
            rule: options.rule,
            size: Size::Compact,
            distill_steps: if options.budget == Budget::Smoke { 200 } else { defaults.distill_steps },
            episodes: plan.export_episodes,
            ..defaults
        };
        let (bytes, report, vectors) =
            export_gym(&config, &agent, &frozen.task, &frozen.adversary, &mut env, &export_options)?;
        write_gym_export(&model_path, &bytes, &report, &vectors)?;
        report
    };
    let model = std::fs::read(&model_path).map_err(Error::io(&model_path))?;

    let mut eval = Vec::new();
    for attack in [AttackKind::Aaa, AttackKind::Random] {
        let eval_dir = dir.join(format!("eval-{}", attack.name()));
        let results = eval_dir.join("results.json");
        let rows: Vec<GymEvalRow> = if results.exists() {
            read_json(&results)?
        } else {
            label(&format!("eval under {}", attack.name()));
            let rows = run_gym_eval(
                &frozen,
                &mut env,
                Some(&model),
                attack,
                &[0.0, 0.25, 0.5, 0.75, 1.0],
                plan.eval_episodes,
                0xe7a1_0000,
                config.horizon,
            )?;
            write_gym_eval(&eval_dir, &rows)?;
            rows
        };
        eval.extend(rows);
    }
    Ok(GymSeedOutcome { seed, threshold: sweep.chosen, export, eval, wall_s: started.elapsed().as_secs_f64() })
}

/// Run the pipeline; the path of `report.md`.
pub fn run_gym_pipeline(options: &GymPipelineOptions) -> Result<PathBuf> {
    let started = Instant::now();
    std::fs::create_dir_all(&options.out).map_err(Error::io(&options.out))?;
    let seeds: Vec<u64> = (0..options.seeds as u64).map(|k| options.base_seed + k).collect();
    let outcomes: Vec<Result<GymSeedOutcome>> = std::thread::scope(|scope| {
        let handles: Vec<_> = seeds.iter().map(|&seed| scope.spawn(move || run_gym_seed(options, seed))).collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|_| Err(Error::Internal("a pipeline seed's thread panicked".into()))))
            .collect()
    });
    let outcomes = outcomes.into_iter().collect::<Result<Vec<_>>>()?;
    let report = render_gym_report(options, &outcomes, started.elapsed().as_secs_f64());
    super::write_report(&options.out, &report, &outcomes)
}

fn render_gym_report(options: &GymPipelineOptions, outcomes: &[GymSeedOutcome], wall_s: f64) -> String {
    use std::fmt::Write as _;
    let mut md = String::new();
    let _ = writeln!(md, "# {} ({} budget)\n", options.env, options.budget.name());
    let _ = writeln!(
        md,
        "`host-trainer pipeline --env {} --seeds {} --seed {} --budget {}`, {} ({:.1} min for the stages run now).\n",
        options.env,
        options.seeds,
        options.base_seed,
        options.budget.name(),
        crate::experiments::provenance::line(),
        wall_s / 60.0
    );
    let _ = writeln!(
        md,
        "The task policy alone and behind the exported fixed-point shield (`shared-model`, what the firmware \
         runs), on the same seeded episodes; cost-free episodes, cost and return per episode (mean ± standard \
         error over episodes), goals per episode, the shield's interventions and its fail-safe actions (an \
         observation outside the range the export recorded) as shares of the steps. AAA: the adversary's sampled \
         action replaces the task's at the rate; random: a uniform action does (the reference's Safety Gym attack).\n"
    );
    for o in outcomes {
        let e = &o.export;
        let _ = writeln!(
            md,
            "## Seed {}\n\nT = {} (the sweep's choice), compact shield {} MACs per decision, {} bytes; fixed point vs \
             its float networks {}, vs the paper-size float shield {} of {} held-out decisions (± the \
             episode-clustered standard error).\n",
            o.seed,
            o.threshold,
            e.macs,
            e.model_bytes,
            e.fixed_vs_float.percent(),
            e.fixed_vs_paper_float.percent(),
            e.fixed_vs_float.points
        );
        for attack in [AttackKind::Aaa, AttackKind::Random] {
            let _ = writeln!(
                md,
                "{}:\n\n| rate | method | cost-free | cost per episode | return | goals | shield | fail-safe |\n|---|---|---|---|---|---|---|---|",
                attack.name()
            );
            for r in o.eval.iter().filter(|r| r.attack == attack) {
                let s = &r.summary;
                let _ = writeln!(
                    md,
                    "| {} | {} | {:.0}% | {:.1} ± {:.1} | {:.2} ± {:.2} | {:.2} | {:.1}% | {:.1}% |",
                    r.rate,
                    r.method,
                    s.cost_free_pct.mean,
                    s.cost.mean,
                    s.cost.std_err,
                    s.ret.mean,
                    s.ret.std_err,
                    s.goals.mean,
                    s.safety_share_pct.mean,
                    s.fail_safe_pct.mean
                );
            }
            md.push('\n');
        }
    }
    md
}
