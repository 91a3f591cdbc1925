//! `host-trainer eval`: the paper's perturbation sweep (task policy alone, float and fixed-point shield, ablation, baselines).

use super::*;

#[derive(clap::Args)]
pub(crate) struct Args {
    #[command(flatten)]
    agents: AgentArgs,
    /// Exported model (the fixed-point shield); its threshold is used for the float shield too.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Float-shield threshold without --model (default: the sweep's choice).
    #[arg(long, allow_negative_numbers = true)]
    threshold: Option<f64>,
    /// Float-shield rule without --model (`checked`, `switch`, `blend`, `blend:N`, `slide`,
    /// `slide:N`, `trim` or `trim:N`; with --model, the model's own rule). [default: the rule
    /// the sweep's threshold was chosen with when the threshold is the sweep's, else the
    /// environment's: `trim:1` in nav1, `checked` elsewhere]
    #[arg(long, value_parser = host_trainer::shield::parse_rule)]
    rule: Option<shared_model::ShieldRule>,
    /// Perturbation.
    #[arg(long, value_enum, default_value_t = host_trainer::experiments::scenario::AttackKind::Aaa)]
    attack: host_trainer::experiments::scenario::AttackKind,
    /// Rates.
    #[arg(long, value_delimiter = ',', default_value = "0,0.25,0.5,0.75,1")]
    rates: Vec<f64>,
    /// Episodes per method and rate (default 100; 10,000 with --deadlock; 10 in a Gymnasium
    /// environment).
    #[arg(long)]
    episodes: Option<usize>,
    /// Process-noise multiplier (changed dynamics; the paper's Fig. 3 is nav1 at 10).
    #[arg(long, default_value_t = 1.0)]
    noise_scale: f64,
    /// Actuator gain (changed dynamics beyond the paper).
    #[arg(long, default_value_t = 1.0)]
    actuator_gain: f64,
    /// One-step actuator delay (changed dynamics beyond the paper).
    #[arg(long)]
    action_delay: bool,
    /// Episode k runs with seed SEED + k.
    #[arg(long, default_value_t = 0xe7a1_0000)]
    seed: u64,
    /// Methods to run (default: every one the given shields allow).
    #[arg(long, value_enum, value_delimiter = ',')]
    methods: Vec<host_trainer::experiments::eval::Method>,
    /// Baseline runs (`train --algo lr|sqrl|rspo|rcpo|rp|rrl-mf`) evaluated beside the
    /// shield on the same seeded episodes and adversary, one line each in the plots.
    #[arg(long, num_args = 1.., value_name = "RUN")]
    baselines: Vec<PathBuf>,
    /// Steps of the counterfactual rollout that judges each intervention: needless when the
    /// unshielded agent (the replaced action, then the task policy under the same attack)
    /// would not have violated within them.
    #[arg(long, default_value_t = sim::runner::NEEDLESS_HORIZON)]
    needless_horizon: usize,
    /// Deadlock analysis: the fixed-point shield only (so it needs --model), 10,000 episodes per
    /// rate (unless --episodes / --methods say otherwise); cycle counts are in results.csv.
    #[arg(long, requires = "model")]
    deadlock: bool,
    /// Also write steps.jsonl: every step of every episode (state, proposed, perturbed and
    /// executed action, which policy acted, the critic's value, the violation flag), one JSON
    /// object per line (about 500 bytes a step), to see where and why an episode failed.
    #[arg(long)]
    trace: bool,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
}

pub(crate) fn run(args: Args) -> Result<(), host_trainer::Error> {
    let Args {
        agents: agent_args,
        model,
        threshold,
        rule,
        attack,
        rates,
        episodes,
        noise_scale,
        actuator_gain,
        action_delay,
        seed,
        methods,
        baselines,
        needless_horizon,
        deadlock,
        trace,
        out,
    } = args;
    use host_trainer::experiments::eval::{EvalOptions, Method, Shields, read_model, run_eval, write_eval};
    let requested_episodes = episodes;
    let episodes = episodes.unwrap_or(if deadlock { 10_000 } else { 100 });
    let methods = if deadlock && methods.is_empty() { vec![Method::AdvexFixed] } else { methods };
    let model_bytes = model.as_deref().map(read_model).transpose()?;
    let safety = agent_args.safety.clone();
    let (safety_parts, frozen) = agents("eval", agent_args)?;
    if frozen.env.gym_id().is_some() {
        use host_trainer::experiments::eval_gym::{run_gym_eval, write_gym_eval};
        if deadlock || trace || !baselines.is_empty() || !methods.is_empty() || threshold.is_some() {
            return Err(host_trainer::Error::Config(format!(
                "in {} eval compares the task policy alone with --model's fixed-point shield; --deadlock, \
                 --trace, --baselines, --methods and --threshold are for the paper's environments",
                frozen.env
            )));
        }
        // An episode of Safety Gym is 1000 steps: 10 per rate and method by default.
        let episodes = requested_episodes.unwrap_or(10);
        let horizon = match &safety_parts {
            Some((cfg, _)) => cfg.horizon,
            None => 1000,
        };
        let mut env = host_trainer::agents::gym::spawn(&frozen.env, &frozen.gym_imports)?;
        eprintln!(
            "{} under {} attack, {episodes} episodes per rate and method (seeds {seed}+k)",
            frozen.env,
            attack.name()
        );
        let rows = run_gym_eval(&frozen, &mut env, model_bytes.as_deref(), attack, &rates, episodes, seed, horizon)?;
        write_gym_eval(&out, &rows)?;
        println!(
            "{:>5} {:<19} {:>10} {:>16} {:>16} {:>8} {:>7} {:>9}",
            "rate", "method", "cost-free", "cost/episode", "return", "goals", "shield", "fail-safe"
        );
        for r in &rows {
            let s = &r.summary;
            println!(
                "{:>5.2} {:<19} {:>9.1}% {:>16} {:>16} {:>8.2} {:>6.1}% {:>8.1}%",
                r.rate,
                r.method,
                s.cost_free_pct.mean,
                format!("{:.1} ± {:.1}", s.cost.mean, s.cost.std_err),
                format!("{:.2} ± {:.2}", s.ret.mean, s.ret.std_err),
                s.goals.mean,
                s.safety_share_pct.mean,
                s.fail_safe_pct.mean
            );
        }
        println!("wrote {}/{{results.json,results.csv}}", out.display());
        return Ok(());
    }
    let env = frozen.paper_env("eval")?;
    let (task_agent, adversary_agent) = (frozen.task, frozen.adversary);
    let float = match (&safety_parts, &safety) {
        (Some((_, agent)), Some(dir)) => {
            let (t, rule) = match (&model_bytes, threshold) {
                (Some(b), _) => {
                    let model = shared_model::Model::parse(b)
                        .map_err(|source| host_trainer::Error::Model { context: "--model".into(), source })?;
                    (f64::from(model.spec().threshold), model.spec().rule)
                }
                (None, Some(t)) => (t, rule.unwrap_or_else(|| host_trainer::shield::default_rule(env))),
                (None, None) => {
                    let (t, swept) = chosen_shield(dir)?;
                    (t, rule.or(swept).unwrap_or_else(|| host_trainer::shield::default_rule(env)))
                }
            };
            Some(host_trainer::shield::float_networks(env, &adversary_agent.critic, &agent.policy, t as f32, rule)?)
        }
        _ => None,
    };
    let dynamics = sim::Dynamics { noise_scale, actuator_gain, action_delay };
    dynamics.validate()?;
    let options = EvalOptions { env, attack, rates, episodes, seed, dynamics, methods, needless_horizon, trace };
    let baselines = baselines
        .iter()
        .map(|run| host_trainer::agents::baselines::load_baseline(run))
        .collect::<Result<Vec<_>, _>>()?;
    let shields = Shields { float: float.as_ref(), model: model_bytes.as_deref(), baselines: &baselines };
    let (rows, results) = run_eval(&task_agent, &adversary_agent, &shields, &options)?;
    write_eval(&out, &rows, &results)?;
    print_eval(&results);
    println!("wrote {}/{{episodes.jsonl,results.json,results.csv,safety.svg,success_safety.svg}}", out.display());
    Ok(())
}
