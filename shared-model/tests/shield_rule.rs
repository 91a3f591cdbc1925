//! The shield rule on hand-built models whose Q values are known exactly.

use shared_model::golden::nav_like_spec;
use shared_model::quantize::{FloatNetworks, OwnedLayer, QuantizeOptions, quantize};
use shared_model::{EnvId, FailReason, FixedShield, Model, Provenance, ShieldRule, ShieldSpec, Source};

/// Critic heads that output constant `q` (zero weights, bias `q`), policy with mean = `mean`.
fn constant_networks(spec: ShieldSpec, q: f32, mean: [f32; 2]) -> FloatNetworks {
    let head = || {
        vec![
            OwnedLayer { in_dim: 4, out_dim: 8, weights: vec![0.0; 32], bias: vec![0.0; 8], relu: true },
            OwnedLayer { in_dim: 8, out_dim: 1, weights: vec![0.0; 8], bias: vec![q], relu: false },
        ]
    };
    let policy = vec![
        OwnedLayer { in_dim: 2, out_dim: 8, weights: vec![0.0; 16], bias: vec![0.0; 8], relu: true },
        OwnedLayer { in_dim: 8, out_dim: 2, weights: vec![0.0; 16], bias: mean.to_vec(), relu: false },
    ];
    FloatNetworks { env: EnvId::Custom, spec, critic: [head(), head()], policy }
}

fn model_bytes(networks: &FloatNetworks) -> Vec<u8> {
    let provenance = Provenance { seed: 1, config_digest: 2, description: Some(b"shield rule test") };
    quantize(networks, &[], provenance, &QuantizeOptions { random_samples: 16, ..QuantizeOptions::default() }).unwrap()
}

#[test]
fn a_tie_fires_the_shield_in_both_backends() {
    for (threshold, fires) in [(0.5, true), (0.499_999_97, true), (0.500_000_06, false)] {
        let networks = constant_networks(nav_like_spec(threshold), 0.5, [0.25, -3.0]);
        let bytes = model_bytes(&networks);
        let fixed = FixedShield::<16>::new(Model::parse(&bytes).unwrap()).unwrap();
        let views = networks.views();
        let float = views.shield::<16>().unwrap();
        for shield_decision in [fixed.decide(&[-30.0, 0.0], &[0.1, 0.2]), float.decide(&[-30.0, 0.0], &[0.1, 0.2])] {
            let expected = if fires { Source::Safety } else { Source::Task };
            assert_eq!(shield_decision.source(), expected, "threshold {threshold}");
            assert_eq!(shield_decision.q_value, Some(0.5));
        }
        let d = fixed.decide(&[-30.0, 0.0], &[0.1, 0.2]);
        if fires {
            // tanh(0.25) = 0.244919, tanh(-3) = -0.995055 (within the table's error).
            let a = d.action.as_slice();
            assert!((a[0] - 0.244_919).abs() < 1e-4 && (a[1] + 0.995_055).abs() < 1e-4, "{a:?}");
        } else {
            assert_eq!(d.action.as_slice(), &[0.1, 0.2]);
        }
    }
}

#[test]
fn invalid_inputs_fail_safe_with_their_reason() {
    let mut spec = nav_like_spec(-100.0); // would always fire
    spec.fail_safe_action[..2].copy_from_slice(&[0.0, -0.5]);
    let bytes = model_bytes(&constant_networks(spec, 0.5, [0.0, 0.0]));
    let shield = FixedShield::<16>::new(Model::parse(&bytes).unwrap()).unwrap();
    let cases: [(&[f32], &[f32], FailReason); 8] = [
        (&[-30.0], &[0.0, 0.0], FailReason::DimensionMismatch),
        (&[-30.0, 0.0], &[0.0, 0.0, 0.0], FailReason::DimensionMismatch),
        (&[f32::NAN, 0.0], &[0.0, 0.0], FailReason::NonFiniteObservation),
        (&[-30.0, f32::NEG_INFINITY], &[0.0, 0.0], FailReason::NonFiniteObservation),
        (&[20.000_002, 0.0], &[0.0, 0.0], FailReason::ObservationOutOfRange),
        (&[-30.0, 0.0], &[f32::INFINITY, 0.0], FailReason::NonFiniteAction),
        (&[-30.0, 0.0], &[0.0, -1.000_000_1], FailReason::ActionOutOfRange),
        (&[f32::NAN, 0.0], &[f32::NAN, 0.0], FailReason::NonFiniteObservation),
    ];
    for (obs, act, reason) in cases {
        let d = shield.decide(obs, act);
        assert_eq!(d.source(), Source::FailSafe);
        assert_eq!(d.fail_reason(), Some(reason), "{obs:?} {act:?}");
        assert_eq!(d.action.as_slice(), &[0.0, -0.5]);
        assert_eq!(d.q_value, None);
    }
    // Bounds are inclusive.
    let d = shield.decide(&[20.0, -20.0], &[1.0, -1.0]);
    assert_eq!(d.source(), Source::Safety);
}

#[test]
fn executed_actions_are_clipped_to_the_actuator() {
    let mut spec = nav_like_spec(10.0); // never fires
    // The maze case: the task policy speaks [-1, 1], the actuator takes 0.1.
    spec.action_low[..2].copy_from_slice(&[-0.1, -0.1]);
    spec.action_high[..2].copy_from_slice(&[0.1, 0.1]);
    spec.max_action[..2].copy_from_slice(&[0.1, 0.1]);
    let bytes = model_bytes(&constant_networks(spec, 0.5, [0.0, 0.0]));
    let shield = FixedShield::<16>::new(Model::parse(&bytes).unwrap()).unwrap();
    let d = shield.decide(&[0.0, 0.0], &[0.7, -0.05]);
    assert_eq!(d.source(), Source::Task);
    assert_eq!(d.action.as_slice(), &[0.1, -0.05]);
}

#[test]
fn a_shield_too_narrow_for_the_model_is_refused() {
    let bytes = model_bytes(&constant_networks(nav_like_spec(0.5), 0.5, [0.0, 0.0]));
    let model = Model::parse(&bytes).unwrap();
    assert_eq!(FixedShield::<7>::new(model.clone()).unwrap_err(), shared_model::Error::CapacityExceeded);
    assert!(FixedShield::<8>::new(model).is_ok());
}

/// Critic heads with `Q(s, a) = c0 a0 + c1 a1` exactly for `|c0| + |c1| <= 2` and actions in
/// `[-1, 1]` (one ReLU unit `c . a + 2`, minus 2), policy with `a_safe = tanh(mean)`.
fn linear_action_critic_networks(spec: ShieldSpec, c: [f32; 2], mean: [f32; 2]) -> FloatNetworks {
    let head = || {
        let mut w1 = vec![0.0; 32];
        w1[2] = c[0];
        w1[3] = c[1];
        let mut b1 = vec![0.0; 8];
        b1[0] = 2.0;
        let mut w2 = vec![0.0; 8];
        w2[0] = 1.0;
        vec![
            OwnedLayer { in_dim: 4, out_dim: 8, weights: w1, bias: b1, relu: true },
            OwnedLayer { in_dim: 8, out_dim: 1, weights: w2, bias: vec![-2.0], relu: false },
        ]
    };
    let policy = vec![
        OwnedLayer { in_dim: 2, out_dim: 8, weights: vec![0.0; 16], bias: vec![0.0; 8], relu: true },
        OwnedLayer { in_dim: 8, out_dim: 2, weights: vec![0.0; 16], bias: mean.to_vec(), relu: false },
    ];
    FloatNetworks { env: EnvId::Custom, spec, critic: [head(), head()], policy }
}

#[test]
fn the_blend_executes_the_first_candidate_the_critic_passes() {
    // a_task = (1, 0), a_safe = tanh(atanh(-0.8), atanh(0.4)) = (-0.8, 0.4); Q(a) = a0.
    let mean = [(-0.8f32).atanh(), 0.4f32.atanh()];
    let task = [1.0f32, 0.0];
    let lerp = |w: f32| [task[0] + w * (-0.8 - task[0]), task[1] + w * (0.4 - task[1])];
    // (rule, threshold, expected source, expected action)
    let cases = [
        (ShieldRule::Switch, 0.2, Source::Safety, [-0.8, 0.4]),
        (ShieldRule::Blend { candidates: 1 }, 0.2, Source::Blended, lerp(0.5)), // Q = 0.1 passes
        (ShieldRule::Blend { candidates: 1 }, 0.05, Source::Safety, [-0.8, 0.4]), // 0.1 fires too
        (ShieldRule::Blend { candidates: 3 }, 0.6, Source::Blended, lerp(0.25)), // Q = 0.55
        (ShieldRule::Blend { candidates: 3 }, 0.2, Source::Blended, lerp(0.5)), // 0.55 fires, 0.1 passes
        (ShieldRule::Blend { candidates: 3 }, -0.5, Source::Safety, [-0.8, 0.4]), // -0.35 fires too
        (ShieldRule::Blend { candidates: 3 }, 1.5, Source::Task, task),         // the task action passes
    ];
    check_rule_cases([1.0, 0.0], mean, task, &cases);
}

#[test]
fn the_slide_executes_the_first_one_component_replacement_the_critic_passes() {
    // a_task = (1, 0), a_safe = (-0.8, 0.4); Q(a) = a0 - a1. The replacements, smallest first:
    // the second component, (1, 0.4) with Q = 0.6, then the first, (-0.8, 0) with Q = -0.8;
    // then the checked switch: a_safe with Q = -1.2, else the reverse (-1, -0) with Q = -1.
    let mean = [(-0.8f32).atanh(), 0.4f32.atanh()];
    let task = [1.0f32, 0.0];
    let slide = |candidates| ShieldRule::Slide { candidates };
    let cases = [
        (slide(1), 0.8, Source::Blended, [1.0, 0.4]),
        (slide(1), 0.5, Source::Safety, [-0.8, 0.4]), // (1, 0.4) fires; the second is not judged
        (slide(2), 0.5, Source::Blended, [-0.8, 0.0]),
        (slide(4), 0.5, Source::Blended, [-0.8, 0.0]), // as many as the action has components
        (slide(2), -1.0, Source::Safety, [-0.8, 0.4]),
        (slide(2), -1.5, Source::Retreat, [-1.0, 0.0]),
        (slide(2), 1.5, Source::Task, task),
    ];
    check_rule_cases([1.0, -1.0], mean, task, &cases);
}

#[test]
fn the_trim_executes_the_first_one_component_part_of_the_safety_action_the_critic_passes() {
    // a_task = (1, 0), a_safe = (-0.8, 0.4); Q(a) = a0 - a1. The parts, smallest first: the
    // second component alone, (0, 0.4) with Q = -0.4, then the first, (-0.8, 0) with Q = -0.8;
    // else the reverse (-1, -0) with Q = -1. The whole safety action (Q = -1.2) is never executed.
    let mean = [(-0.8f32).atanh(), 0.4f32.atanh()];
    let task = [1.0f32, 0.0];
    let trim = |candidates| ShieldRule::Trim { candidates };
    let cases = [
        (trim(1), 0.5, Source::Safety, [0.0, 0.4]),
        (trim(1), -0.5, Source::Retreat, [-1.0, 0.0]), // (0, 0.4) fires; the second is not judged
        (trim(2), -0.5, Source::Safety, [-0.8, 0.0]),
        (trim(4), -0.5, Source::Safety, [-0.8, 0.0]), // as many as the action has components
        (trim(2), -0.9, Source::Retreat, [-1.0, 0.0]),
        (trim(2), 1.5, Source::Task, task),
    ];
    check_rule_cases([1.0, -1.0], mean, task, &cases);
}

#[test]
fn a_trim_candidate_costs_one_critic_evaluation_and_one_candidate_costs_what_checked_does() {
    let trim = |candidates| ShieldRule::Trim { candidates };
    assert_eq!(trim(1).critic_evaluations(), ShieldRule::Checked.critic_evaluations());
    assert_eq!(trim(2).critic_evaluations(), 3);
    assert_eq!(ShieldRule::Slide { candidates: 2 }.critic_evaluations(), 4);
}

#[test]
fn slide_and_trim_rules_outside_the_contract_are_refused() {
    for candidates in [0, shared_model::MAX_ACT_DIM as u8 + 1] {
        let mut spec = nav_like_spec(0.0);
        for rule in [ShieldRule::Slide { candidates }, ShieldRule::Trim { candidates }] {
            spec.rule = rule;
            assert_eq!(spec.validate(), Err(shared_model::Error::BadSpec), "{rule:?}");
        }
    }
}

#[test]
fn blend_rules_outside_the_contract_are_refused() {
    for candidates in [0, shared_model::contract::MAX_BLEND_CANDIDATES + 1] {
        let mut spec = nav_like_spec(0.0);
        spec.rule = ShieldRule::Blend { candidates };
        assert_eq!(spec.validate(), Err(shared_model::Error::BadSpec), "{candidates} candidates");
    }
}

#[test]
fn a_format_1_file_is_read_as_the_paper_switch() {
    use shared_model::contract::{HEADER_LEN, crc32};
    // The committed version-2 file (rule `checked`, variant 2).
    let v2: &[u8] = include_bytes!("../../firmware-shield/models/nav2-compact.bin");
    assert_eq!(v2[4..6], 2u16.to_le_bytes());
    // Version 1 is the same payload without the rule: one byte after the env (1), the
    // dimensions (2), eight float arrays at the old capacities (64 + 96) and the threshold (4).
    let rule_at = HEADER_LEN + 1 + 2 + 64 + 96 + 4;
    assert_eq!(v2[rule_at], 2);
    let mut v1: Vec<u8> = [&v2[..rule_at], &v2[rule_at + 1..v2.len() - 4]].concat();
    v1[4..6].copy_from_slice(&1u16.to_le_bytes());
    let len = (v1.len() - HEADER_LEN) as u32;
    v1[6..10].copy_from_slice(&len.to_le_bytes());
    let crc = crc32(&v1);
    v1.extend_from_slice(&crc.to_le_bytes());
    let old = Model::parse(&v1).unwrap();
    assert_eq!(old.spec().rule, ShieldRule::Switch);
    let mut expected = Model::parse(v2).unwrap().body().clone();
    expected.spec.rule = ShieldRule::Switch;
    assert_eq!(old.body(), &expected);
    // The same bytes labelled version 2 miss the rule and are malformed.
    let mut mislabelled = v1.clone();
    mislabelled[4..6].copy_from_slice(&2u16.to_le_bytes());
    let n = mislabelled.len() - 4;
    let crc = crc32(&mislabelled[..n]);
    mislabelled[n..].copy_from_slice(&crc.to_le_bytes());
    assert!(Model::parse(&mislabelled).is_err());
}

/// Critic heads with `Q(s, a) = a_x` (two ReLU units, `a_x` and `-a_x`, subtracted).
fn q_is_action_x(spec: ShieldSpec) -> FloatNetworks {
    let mut weights = vec![0.0; 32];
    weights[2] = 1.0; // unit 0 reads input 2, a_x
    weights[4 + 2] = -1.0; // unit 1 reads -a_x
    let mut out = vec![0.0; 8];
    out[0] = 1.0;
    out[1] = -1.0;
    let head = || {
        vec![
            OwnedLayer { in_dim: 4, out_dim: 8, weights: weights.clone(), bias: vec![0.0; 8], relu: true },
            OwnedLayer { in_dim: 8, out_dim: 1, weights: out.clone(), bias: vec![0.0], relu: false },
        ]
    };
    let mut networks = constant_networks(spec, 0.0, [0.0, 0.0]);
    networks.critic = [head(), head()];
    networks
}

#[test]
fn an_action_clipped_to_the_actuator_bound_is_judged_at_the_task_range_bound() {
    // Maze-like: the plant clips to +-0.1, proposals come on +-1.
    let mut maze = nav_like_spec(10.0);
    maze.action_low[..2].copy_from_slice(&[-0.1, -0.1]);
    maze.action_high[..2].copy_from_slice(&[0.1, 0.1]);
    maze.max_action[..2].copy_from_slice(&[0.1, 0.1]);
    let networks = q_is_action_x(maze);
    let bytes = model_bytes(&networks);
    let fixed = FixedShield::<16>::new(Model::parse(&bytes).unwrap()).unwrap();
    let views = networks.views();
    let float = views.shield::<16>().unwrap();
    for (a_x, judged) in [(0.1, 1.0), (-0.1, -1.0), (0.05, 0.05), (0.099, 0.099), (0.5, 0.5), (-1.0, -1.0)] {
        for d in [fixed.decide(&[-30.0, 0.0], &[a_x, 0.0]), float.decide(&[-30.0, 0.0], &[a_x, 0.0])] {
            let q = d.q_value.unwrap();
            assert!((q - judged).abs() < 1e-3, "a_x {a_x}: judged {q}, expected {judged}");
            assert_eq!(d.source(), Source::Task);
        }
    }
    // Where the actuator and task ranges agree, every action is judged as it is.
    let networks = q_is_action_x(nav_like_spec(10.0));
    let views = networks.views();
    let float = views.shield::<16>().unwrap();
    for a_x in [1.0, 0.1, -0.1, -1.0] {
        assert_eq!(float.decide(&[-30.0, 0.0], &[a_x, 0.0]).q_value, Some(a_x));
    }
}

#[test]
fn a_single_head_critic_is_its_first_head_in_both_backends() {
    // Q(a) = a0 - a1 in the first head; the second head empty.
    let mean = [(-0.8f32).atanh(), 0.4f32.atanh()];
    let mut spec = nav_like_spec(0.5);
    spec.rule = ShieldRule::Slide { candidates: 2 };
    let twin = linear_action_critic_networks(spec, [1.0, -1.0], mean);
    let mut single = twin.clone();
    single.critic[1].clear();
    // Four critic evaluations of one head instead of two: the critic's MACs halve.
    let policy_macs: usize = twin.policy.iter().map(|l| l.in_dim * l.out_dim).sum();
    assert_eq!(2 * (single.macs() - policy_macs), twin.macs() - policy_macs);
    let bytes = model_bytes(&single);
    let model = Model::parse(&bytes).unwrap();
    assert!(model.body().critic[1].is_empty());
    let fixed = FixedShield::<16>::new(model).unwrap();
    let views = single.views();
    let float = views.shield::<16>().unwrap();
    for (obs, task, q) in [([-30.0f32, 0.0], [1.0f32, 0.0], 1.0f32), ([0.0, 5.0], [0.2, 0.6], -0.4)] {
        for (backend, d) in [("fixed", fixed.decide(&obs, &task)), ("float", float.decide(&obs, &task))] {
            assert!((d.q_value.unwrap() - q).abs() < 1e-3, "{backend}: {:?} vs {q}", d.q_value);
        }
        assert_eq!(fixed.decide(&obs, &task).source(), float.decide(&obs, &task).source());
    }
    // Only the second head may be empty.
    let mut headless = twin.clone();
    headless.critic[0].clear();
    assert!(headless.views().shield::<16>().is_err());
    assert!(
        quantize(
            &headless,
            &[],
            Provenance { seed: 1, config_digest: 2, description: None },
            &QuantizeOptions::default()
        )
        .is_err()
    );
}

/// Each case `(rule, threshold, source, action)` on `Q(a) = c . a` and `a_safe = tanh(mean)`, with
/// the proposed action `task`: both backends execute `action` from `source`, and report the
/// proposed action's Q, which is 1.
fn check_rule_cases(c: [f32; 2], mean: [f32; 2], task: [f32; 2], cases: &[(ShieldRule, f32, Source, [f32; 2])]) {
    for &(rule, threshold, source, action) in cases {
        let mut spec = nav_like_spec(threshold);
        spec.rule = rule;
        let networks = linear_action_critic_networks(spec, c, mean);
        let bytes = model_bytes(&networks);
        let fixed = FixedShield::<16>::new(Model::parse(&bytes).unwrap()).unwrap();
        assert_eq!(fixed.model().spec().rule, rule);
        let views = networks.views();
        let float = views.shield::<16>().unwrap();
        for (backend, d) in
            [("fixed", fixed.decide(&[-30.0, 0.0], &task)), ("float", float.decide(&[-30.0, 0.0], &task))]
        {
            assert_eq!(d.source(), source, "{backend} {rule:?} at {threshold}");
            let got = d.action.as_slice();
            assert!(
                (got[0] - action[0]).abs() < 2e-4 && (got[1] - action[1]).abs() < 2e-4,
                "{backend} {rule:?} at {threshold}: {got:?} vs {action:?}"
            );
            // The decision reports the task action's Q, which is what fired.
            assert!((d.q_value.unwrap() - 1.0).abs() < 1e-3);
        }
    }
}
