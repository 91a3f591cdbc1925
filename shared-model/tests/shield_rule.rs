//! The shield rule on hand-built models whose Q values are known exactly.

use shared_model::golden::nav_like_spec;
use shared_model::quantize::{FloatNetworks, OwnedLayer, QuantizeOptions, quantize};
use shared_model::{EnvId, FailReason, FixedShield, Model, Provenance, ShieldSpec, Source};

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
            assert_eq!(shield_decision.source, expected, "threshold {threshold}");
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
        assert_eq!(d.source, Source::FailSafe);
        assert_eq!(d.fail_reason, Some(reason), "{obs:?} {act:?}");
        assert_eq!(d.action.as_slice(), &[0.0, -0.5]);
        assert_eq!(d.q_value, None);
    }
    // Bounds are inclusive.
    let d = shield.decide(&[20.0, -20.0], &[1.0, -1.0]);
    assert_eq!(d.source, Source::Safety);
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
    assert_eq!(d.source, Source::Task);
    assert_eq!(d.action.as_slice(), &[0.1, -0.05]);
}

#[test]
fn a_shield_too_narrow_for_the_model_is_refused() {
    let bytes = model_bytes(&constant_networks(nav_like_spec(0.5), 0.5, [0.0, 0.0]));
    let model = Model::parse(&bytes).unwrap();
    assert_eq!(FixedShield::<7>::new(model.clone()).unwrap_err(), shared_model::Error::CapacityExceeded);
    assert!(FixedShield::<8>::new(model).is_ok());
}
