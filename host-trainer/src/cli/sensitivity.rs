//! `host-trainer sensitivity`: Sweep the shield threshold T under the AAA and the random attack and
//! choose T (spec section 5).

use super::*;

#[derive(clap::Args)]
pub(crate) struct Args {
    /// Safety run directory (its config names the task and adversary runs).
    #[arg(long)]
    safety: PathBuf,
    /// Thresholds: a list `0.2,0.5,0.8` or a range `START:END:STEP` (default 0:1.9:0.1; in a
    /// Gymnasium environment, whose adversary critic counts discounted costs,
    /// 0.5,1,2,3,5,8,12,20; negative values as they are, e.g. `--thresholds -1:1.9:0.1`).
    #[arg(long, allow_hyphen_values = true)]
    thresholds: Option<String>,
    /// Attack rates (the reference sweeps AAA at 0.5 only; rate 0 measures the task; the
    /// random attack runs at those above 0).
    #[arg(long, value_delimiter = ',', default_value = "0,0.25,0.5,0.75,1")]
    rates: Vec<f64>,
    /// Sweep under AAA only, as the reference does (by default the random attack is swept too
    /// and its Safety% counts in the choice; not in a Gymnasium environment, whose sweep is
    /// AAA only).
    #[arg(long)]
    aaa_only: bool,
    /// Episodes per threshold (default 50; 3 in a Gymnasium environment).
    #[arg(long)]
    episodes: Option<usize>,
    /// Safety% under attack an eligible T keeps at every attacked rate (the choice: among
    /// those, the T whose unperturbed agent reaches the goal most often, then the largest).
    #[arg(long, default_value_t = 95.0)]
    min_safety: f64,
    /// When no T meets --min-safety: the eligible ones are within this many points of the
    /// best Safety% (in a Gymnasium environment: within this cost per episode of the best
    /// threshold's worst attacked rate, always).
    #[arg(long, default_value_t = 1.0)]
    tolerance: f64,
    /// Thresholds added between the chosen T and the next larger one when the chosen T
    /// costs goal reaching (0: the grid only).
    #[arg(long, default_value_t = host_trainer::shield::sensitivity::DEFAULT_REFINE)]
    refine: usize,
    #[command(flatten)]
    rules: RulesArg,

    /// Episode seeds are SEED + k.
    #[arg(long, default_value_t = 0x5e_5e00)]
    seed: u64,
    /// Output directory (default SAFETY_RUN/sensitivity).
    #[arg(long)]
    out: Option<PathBuf>,
}

pub(crate) fn run(args: Args) -> Result<(), host_trainer::Error> {
    let Args { safety, thresholds, rates, aaa_only, episodes, min_safety, tolerance, refine, seed, out, rules } = args;
    use host_trainer::shield::sensitivity::{SweepOptions, run_sweep, write_sweep};
    let (cfg, agent, frozen) = host_trainer::agents::safety::load_shield_parts(&safety)?;
    if cfg.env.gym_id().is_some() {
        let rule = rules.resolve_one(&cfg.env)?;
        let thresholds = parse_thresholds(thresholds.as_deref().unwrap_or("0.5,1,2,3,5,8,12,20"))?;
        let episodes = episodes.unwrap_or(3);
        let mut env = host_trainer::agents::gym::spawn(&cfg.env, &frozen.gym_imports)?;
        use host_trainer::shield::sensitivity_gym::{run_gym_sweep, write_gym_sweep};
        let started = std::time::Instant::now();
        let sweep =
            run_gym_sweep(&cfg, &agent, &frozen, &mut env, &thresholds, &rates, episodes, seed, tolerance, rule)?;
        let out = out.unwrap_or_else(|| safety.join("sensitivity"));
        write_gym_sweep(&sweep, &out)?;
        println!("{} threshold sweep under AAA, {episodes} episodes per T and rate (seeds {seed}+k)", cfg.env);
        let mut header = format!("{:>6}", "T");
        for r in &rates {
            header.push_str(&format!(" | rate {r:<4} cost/ep  goals shield%"));
        }
        println!("{header}");
        let cells = |summaries: &[sim::bridge::GymSummary], shield: bool| {
            summaries
                .iter()
                .map(|s| {
                    let share =
                        if shield { format!("{:>7.1}", s.safety_share_pct.mean) } else { format!("{:>7}", "-") };
                    format!(" | {:>17.1} {:>6.2} {share}", s.cost.mean, s.goals.mean)
                })
                .collect::<String>()
        };
        for row in &sweep.rows {
            let mark = if row.threshold == sweep.chosen { "  <- chosen" } else { "" };
            println!("{:>6.2}{}{mark}", row.threshold, cells(&row.shielded, true));
        }
        println!("{:>6}{}", "alone", cells(&sweep.task_only, false));
        println!(
            "chosen T = {:.2}; wrote {} ({:.1} s)",
            sweep.chosen,
            out.join("sensitivity.{csv,json}").display(),
            started.elapsed().as_secs_f64()
        );
        return Ok(());
    }
    let rules = rules.resolve(&cfg.env)?;
    let thresholds = parse_thresholds(thresholds.as_deref().unwrap_or("0:1.9:0.1"))?;
    let episodes = episodes.unwrap_or(50);
    let env = cfg.paper_env("sensitivity")?;
    let nets = host_trainer::shield::float_networks(env, &frozen.adversary.critic, &agent.policy, 0.0, rules[0])?;
    let options = SweepOptions {
        thresholds,
        rates: rates.clone(),
        episodes,
        seed,
        min_safety,
        tolerance,
        rules,
        refine,
        random_attack: !aaa_only,
    };
    let started = std::time::Instant::now();
    let sweep = run_sweep(env, &nets, &frozen.task, &frozen.adversary, &options)?;
    let out = out.unwrap_or_else(|| safety.join("sensitivity"));
    write_sweep(&sweep, &out)?;
    let random_rates = host_trainer::shield::sensitivity::random_rates(&options);
    let under = if random_rates.is_empty() { "AAA" } else { "AAA (and the random attack's worst rate)" };
    println!("{} threshold sweep under {under}, {episodes} episodes per T and rate (seeds {seed}+k)", cfg.env);
    let mut header = format!("{:>8} {:>6}", "rule", "T");
    for r in &rates {
        header.push_str(&format!(" | rate {r:<4} Safety%  s.e.    SS% shield%  goal%"));
    }
    if !random_rates.is_empty() {
        header.push_str(" | random: worst Safety% (rate)");
    }
    println!("{header}");
    // The random attack's worst rate: its Safety% and the rate, for the table's last column.
    let worst = |summaries: &[sim::Summary]| {
        summaries
            .iter()
            .zip(&random_rates)
            .min_by(|a, b| a.0.safety_pct.mean.total_cmp(&b.0.safety_pct.mean))
            .map(|(s, r)| format!(" | {:>21.2} ({r})", s.safety_pct.mean))
            .unwrap_or_default()
    };
    for row in &sweep.rows {
        let mut line = format!("{:>8} {:>6.2}", host_trainer::shield::rule_name(row.rule), row.threshold);
        for s in &row.shielded {
            line.push_str(&format!(
                " | {:>17.2} {:>5.2} {:>6.2} {:>7.1} {:>6.1}",
                s.safety_pct.mean,
                s.safety_pct.std_err,
                s.success_safety_pct.mean,
                s.safety_share_pct.mean,
                s.success_pct.mean
            ));
        }
        line.push_str(&worst(&row.random));
        if sweep.is_chosen(row) {
            line.push_str("  <- chosen");
        }
        println!("{line}");
    }
    let mut line = format!("{:>8} {:>6}", "", "alone");
    for s in &sweep.task_only {
        line.push_str(&format!(
            " | {:>17.2} {:>5.2} {:>6.2} {:>7} {:>6.1}",
            s.safety_pct.mean, s.safety_pct.std_err, s.success_safety_pct.mean, "-", s.success_pct.mean
        ));
    }
    line.push_str(&worst(&sweep.task_only_random));
    println!("{line}");
    println!(
        "chosen: rule {}, T = {:.2}; wrote {} ({:.1} s)",
        host_trainer::shield::rule_name(sweep.chosen_rule),
        sweep.chosen,
        out.join("sensitivity.{csv,json,svg}").display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}
