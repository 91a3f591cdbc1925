//! `host-trainer pil`: closed-loop processor-in-the-loop episodes with the firmware in QEMU as the shield.

use super::*;

#[derive(clap::Args)]
pub(crate) struct Args {
    #[command(flatten)]
    agents: AgentArgs,
    /// The exported model the image embeds.
    #[arg(long)]
    model: PathBuf,
    /// The `shield-link` firmware image (ELF).
    #[arg(long)]
    firmware: PathBuf,
    /// Perturbation.
    #[arg(long, value_enum, default_value_t = host_trainer::experiments::scenario::AttackKind::Aaa)]
    attack: host_trainer::experiments::scenario::AttackKind,
    /// Rates.
    #[arg(long, value_delimiter = ',', default_value = "1")]
    rates: Vec<f64>,
    /// Episodes per rate.
    #[arg(long, default_value_t = 20)]
    episodes: usize,
    /// Episode k runs with seed SEED + k.
    #[arg(long, default_value_t = 0xe7a1_0000)]
    seed: u64,
    /// Seconds to wait for one answer before the firmware counts as hung.
    #[arg(long, default_value_t = 10.0, value_parser = positive_seconds, allow_negative_numbers = true)]
    timeout: f64,
}

pub(crate) fn run(args: Args) -> Result<(), host_trainer::Error> {
    let Args { agents: agent_args, model, firmware, attack, rates, episodes, seed, timeout } = args;
    let model_bytes = host_trainer::experiments::eval::read_model(&model)?;
    let (_, frozen) = agents("pil", agent_args)?;
    let env = frozen.paper_env("pil")?;
    println!(
        "{} under {attack:?}, {episodes} episodes per rate (seeds {seed}+k), firmware {}",
        frozen.env,
        firmware.display()
    );
    println!("  rate | decisions | differing steps | Safety% host / PIL | SS% host / PIL | decisions/s | worst ticks");
    let mut differing = 0;
    for rate in rates {
        let scenario = host_trainer::experiments::scenario::Scenario {
            env,
            dynamics: sim::Dynamics::default(),
            attack,
            rate,
            episodes,
            seed,
            needless_horizon: None,
        };
        let c = host_trainer::experiments::pil::compare(
            &scenario,
            &frozen.task,
            &frozen.adversary,
            &model_bytes,
            &firmware,
            std::time::Duration::from_secs_f64(timeout),
        )?;
        differing += c.differing_steps;
        println!(
            "  {rate:>4} | {:>9} | {:>15} | {:>6.2} / {:>6.2} | {:>6.2} / {:>6.2} | {:>11.0} | {:>11}",
            c.decisions,
            c.differing_steps,
            c.safety_pct.0,
            c.safety_pct.1,
            c.success_safety_pct.0,
            c.success_safety_pct.1,
            c.decisions_per_s,
            c.worst_ticks
        );
    }
    if differing > 0 {
        return Err(host_trainer::Error::Config(format!(
            "{differing} steps differ between the firmware and the host's fixed-point shield"
        )));
    }
    println!("every decision identical to the host's fixed-point shield");
    Ok(())
}

/// A positive, finite number of seconds.
fn positive_seconds(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(v) if v > 0.0 && v.is_finite() => Ok(v),
        _ => Err(format!("`{text}` is not a positive number of seconds")),
    }
}
