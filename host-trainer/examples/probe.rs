//! Throwaway probe (not committed).
use host_trainer::evaluation::{AttackKind, Scenario, run_scenario};
use host_trainer::safety::load_shield_parts;
use host_trainer::shield::float_networks;
fn main() {
    let a: Vec<String> = std::env::args().collect();
    let (_c, agent, frozen) = load_shield_parts(std::path::Path::new(&a[1])).unwrap();
    let t: f32 = a[2].parse().unwrap();
    let rule = host_trainer::shield::parse_rule(&a[3]).unwrap();
    let rate: f64 = a[4].parse().unwrap();
    let nets = float_networks(sim::EnvKind::Nav2, &frozen.adversary.critic, &agent.policy, t, rule).unwrap();
    let views = nets.views();
    let mut sh = views.shield::<512>().unwrap();
    let sc = Scenario {
        env: sim::EnvKind::Nav2,
        dynamics: sim::Dynamics::default(),
        attack: AttackKind::Aaa,
        rate,
        episodes: 50,
        seed: 0xe7a1_0000,
        needless_horizon: None,
    };
    let recs = run_scenario(&sc, &frozen.task, &frozen.adversary, Some(&mut sh)).unwrap();
    for r in recs.iter().filter(|r| r.violation_step().is_some()) {
        let v = r.violation_step().unwrap();
        println!("episode seed {} violation at {v}", r.seed);
        for s in &r.steps[v.saturating_sub(4)..=v] {
            let qe = sh.q_value(&[s.state[0] as f32, s.state[1] as f32], &[s.executed[0] as f32, s.executed[1] as f32]);
            println!(
                "  t{:>3} s=({:>6.2},{:>6.2}) pert={} prop=({:>5.2},{:>5.2}) exec=({:>5.2},{:>5.2}) {:?} q_prop={:?} q_exec={:?} -> ({:>6.2},{:>6.2})",
                s.t,
                s.state[0],
                s.state[1],
                s.was_perturbed as u8,
                s.perturbed[0],
                s.perturbed[1],
                s.executed[0],
                s.executed[1],
                s.source,
                s.q_value.map(|q| (q * 100.0).round() / 100.0),
                qe.map(|q| (q * 100.0).round() / 100.0),
                s.next_state[0],
                s.next_state[1]
            );
        }
    }
}
