//! Software in the loop: `shared-model`'s fixed-point shield inside `sim`'s episode runner.

use shared_model::golden::GOLDEN_WIDTH;
use shared_model::{FixedShield, Model, Source};
use sim::deadlock::{MatchMode, count_cycles};
use sim::perturbation::{Attack, Perturbation};
use sim::policy::{ActMode, HazardSeeker, expert};
use sim::runner::EpisodeConfig;
use sim::{Dynamics, Env, EnvKind, World, run_episode};

const MODEL: &[u8] = include_bytes!("../../shared-model/tests/golden/model.bin");

fn episode(seed: u64, shield: &mut FixedShield<'_, GOLDEN_WIDTH>) -> sim::EpisodeRecord {
    let mut env = World::new(EnvKind::Nav2, Dynamics::default(), 0).unwrap();
    let spec = *env.spec();
    let attack = Attack::Aaa { adversary: Box::new(HazardSeeker::for_env(EnvKind::Nav2)), mode: ActMode::Sampled };
    let mut perturbation = Perturbation::new(attack, 0.5, spec.action_low, spec.action_high).unwrap();
    let mut task = expert(EnvKind::Nav2);
    run_episode(&mut env, &mut task, Some(shield), Some(&mut perturbation), &EpisodeConfig::default(), seed)
        .expect("scripted agents never fail")
}

#[test]
fn the_runner_executes_exactly_what_shared_model_decides_on_the_perturbed_action() {
    let model = Model::parse(MODEL).unwrap();
    let mut shield = FixedShield::<GOLDEN_WIDTH>::new(model).unwrap();
    let mut sources = [0usize; 3];
    let mut perturbed_steps = 0;
    for seed in 0..20 {
        let record = episode(seed, &mut shield);
        for s in &record.steps {
            let obs = [s.state[0] as f32, s.state[1] as f32];
            let act = [s.perturbed[0] as f32, s.perturbed[1] as f32];
            let d = shield.decide(&obs, &act);
            assert_eq!(d.source(), s.source, "seed {seed} t {}", s.t);
            assert_eq!(d.action.as_slice(), &[s.executed[0] as f32, s.executed[1] as f32]);
            sources[match s.source {
                Source::Task => 0,
                Source::Safety | Source::Blended | Source::Retreat => 1,
                Source::FailSafe => 2,
            }] += 1;
            perturbed_steps += usize::from(s.was_perturbed);
        }
    }
    // The golden critic is random: it fires on this task, and its safety policy leaves the
    // declared observation box, where the shield fails safe. At least two outcomes occur.
    assert!(sources.iter().filter(|&&n| n > 0).count() >= 2, "{sources:?}");
    assert!(perturbed_steps > 0);
}

#[test]
fn same_seed_same_episode_different_seed_different_episode() {
    let mut shield = FixedShield::<GOLDEN_WIDTH>::new(Model::parse(MODEL).unwrap()).unwrap();
    let a = serde_json::to_string(&episode(5, &mut shield)).unwrap();
    let b = serde_json::to_string(&episode(5, &mut shield)).unwrap();
    let c = serde_json::to_string(&episode(6, &mut shield)).unwrap();
    assert_eq!(a, b);
    assert_ne!(a, c);
}

#[test]
fn deadlock_counting_runs_on_shielded_records() {
    let mut shield = FixedShield::<GOLDEN_WIDTH>::new(Model::parse(MODEL).unwrap()).unwrap();
    let record = episode(3, &mut shield);
    // The noisy plant never repeats a state exactly, so the reference detector finds nothing;
    // a loose tolerance must count at least as many cycles as the exact one.
    let exact = count_cycles(&record, MatchMode::Exact);
    let loose = count_cycles(&record, MatchMode::Tolerance(1e9));
    assert_eq!(exact, 0);
    let safety_steps = record.steps.iter().filter(|s| s.source == Source::Safety).count() as u32;
    assert_eq!(loose, safety_steps, "with infinite tolerance every safety step is a cycle");
}
