//! `host-trainer explain`: safety-CAPS graphs of when and why the shield acts.

use super::*;

#[derive(clap::Args)]
pub(crate) struct Args {
    /// Safety run directory (names the task policy and adversary; gives the float shield).
    #[arg(long)]
    safety: PathBuf,
    /// Exported model to explain (the fixed-point shield the firmware runs); default: the
    /// safety run's float shield at the sweep's threshold.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Perturbation.
    #[arg(long, value_enum, default_value_t = host_trainer::experiments::scenario::AttackKind::Aaa)]
    attack: host_trainer::experiments::scenario::AttackKind,
    /// Attack rate.
    #[arg(long, default_value_t = 1.0)]
    rate: f64,
    /// Episodes per rollout set (the task policy alone, and with the shield).
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u32).range(1..))]
    episodes: u32,
    /// Most abstract states.
    #[arg(long, default_value_t = 12, value_parser = clap::value_parser!(u16).range(1..=64))]
    states: u16,
    /// Fewest steps an abstract state is built from.
    #[arg(long, default_value_t = 40)]
    min_steps: usize,
    /// Episode seeds are SEED + k (RE's split and weights derive from it too).
    #[arg(long, default_value_t = 0xca95_0000)]
    seed: u64,
    /// Output directory (default SAFETY_RUN/explain-ATTACK-RATE).
    #[arg(long)]
    out: Option<PathBuf>,
}

pub(crate) fn run(args: Args) -> Result<(), host_trainer::Error> {
    let Args { safety, model, attack, rate, episodes, states, min_steps, seed, out } = args;
    use host_trainer::experiments::explain::{ExplainOptions, ExplainedShield, run_explain};
    if !(0.0..=1.0).contains(&rate) {
        return Err(host_trainer::Error::Config(format!("--rate {rate}: an attack rate is in [0, 1]")));
    }
    let (cfg, agent, frozen) = host_trainer::agents::safety::load_shield_parts(&safety)?;
    let env = cfg.paper_env("explain")?;
    let model_bytes = model.as_deref().map(host_trainer::experiments::eval::read_model).transpose()?;
    // The float shield only when no model is given (a model carries its own threshold).
    let float;
    let shield = match &model_bytes {
        Some(b) => ExplainedShield::Fixed(b),
        None => {
            let (threshold, swept) = chosen_shield(&safety)?;
            let rule = swept.unwrap_or_else(|| host_trainer::shield::default_rule(env));
            float = host_trainer::shield::float_networks(
                env,
                &frozen.adversary.critic,
                &agent.policy,
                threshold as f32,
                rule,
            )?;
            ExplainedShield::Float(&float)
        }
    };
    let out = out.unwrap_or_else(|| safety.join(format!("explain-{}-{rate}", attack.name())));
    let source = match &model {
        Some(m) => format!("Model {}, safety run {}.", m.display(), safety.display()),
        None => format!("Safety run {} (float shield, the sweep's T and rule).", safety.display()),
    };
    let options = ExplainOptions {
        env,
        attack,
        rate,
        episodes: episodes as usize,
        seed,
        states: usize::from(states),
        min_steps,
        needless_horizon: sim::runner::NEEDLESS_HORIZON,
        out: out.clone(),
        source: format!("{source} {}", host_trainer::experiments::provenance::line()),
        require_layout: true,
    };
    let e = run_explain(&frozen.task, &frozen.adversary, shield, &options)?;
    println!(
        "{} under {} at rate {rate}, {episodes} episodes: {} abstract states, {:.1} s",
        e.env,
        attack.name(),
        e.abstraction.regions.len(),
        e.wall_s
    );
    for (name, g, r) in [("alone", &e.alone, &e.risk_alone), ("shielded", &e.shielded, &e.risk_shielded)] {
        println!(
            "  {name:>8}: {} of {} episodes violate, {} reach the goal; RE held-out accuracy {:.3} (constant {:.3}), calibration error {:.3}",
            g.violated_episodes, g.episodes, g.goal_episodes, r.accuracy, r.constant_accuracy, r.calibration_error
        );
    }
    println!("wrote {}/{{index.html,graph-alone.svg,graph-shielded.svg,map.svg,explain.json,...}}", out.display());
    Ok(())
}
