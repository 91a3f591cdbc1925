//! Shields for wide observations (Safety Gym's 72 and 88 values), and the older files next to
//! the format that stores only the declared dimensions.
//!
//! Tolerances as in `tests/fidelity.rs`: `max |Q_fixed - Q_float| <= 1e-3 * (spread of Q)`, safety
//! actions within `3e-3 * max_action`, at least 99.9% of decisions agree at the median threshold.
//! The narrow (`i16`) inputs resolve `2^-14` of each input's normalised range.

use shared_model::contract::{FORMAT_VERSION, HEADER_LEN};
use shared_model::golden::{decision_vectors, gym_like_inputs, gym_like_spec, random_shield_networks};
use shared_model::quantize::{CalibrationPoint, QuantizeOptions, quantize};
use shared_model::{Error, FailReason, FixedShield, MAX_OBS_DIM, Model, Provenance, Source};

const WIDTH: usize = 128;
const PROVENANCE: Provenance<'static> = Provenance { seed: 9, config_digest: 0, description: Some(b"wide test") };

fn version(bytes: &[u8]) -> u16 {
    u16::from_le_bytes([bytes[4], bytes[5]])
}

/// The committed version-2 and version-1 files read as before, and written again in the current
/// format they are the same model: equal bodies, the same decisions on their recorded inputs,
/// and a smaller file (no padding).
#[test]
fn older_files_decode_to_the_same_model_as_their_current_encoding() {
    for (file, vectors, old_version) in [
        (
            &include_bytes!("../../firmware-shield/models/nav2-compact.bin")[..],
            include_str!("../../firmware-shield/models/nav2-compact.vectors.txt"),
            2,
        ),
        (
            &include_bytes!("../../firmware-shield/models/nav2-compact3.bin")[..],
            include_str!("../../firmware-shield/models/nav2-compact3.vectors.txt"),
            1,
        ),
    ] {
        assert_eq!(version(file), old_version);
        let old = Model::parse(file).expect("an older file still reads");
        let rewritten = old.body().to_bytes().expect("re-encodes");
        assert_eq!(version(&rewritten), FORMAT_VERSION);
        assert!(rewritten.len() < file.len(), "{} -> {} bytes", file.len(), rewritten.len());
        let new = Model::parse(&rewritten).expect("the re-encoded file reads");
        assert_eq!(new.body(), old.body());
        let inputs: Vec<(Vec<f32>, Vec<f32>)> = vectors
            .lines()
            .map(|l| {
                let f: Vec<f32> =
                    l.split(' ').take(4).map(|h| f32::from_bits(u32::from_str_radix(h, 16).unwrap())).collect();
                (f[..2].to_vec(), f[2..].to_vec())
            })
            .collect();
        assert!(inputs.len() > 1000);
        assert_eq!(
            decision_vectors::<32>(file, &inputs).unwrap(),
            decision_vectors::<32>(&rewritten, &inputs).unwrap()
        );
    }
}

struct Fidelity {
    q_max_err: f64,
    q_spread: f64,
    action_max_err: f64,
    agreement: f64,
}

fn fidelity(obs_dim: usize, hidden: &[usize], seed: u64) -> Fidelity {
    let spec = gym_like_spec(obs_dim, 0.0).unwrap();
    let test = gym_like_inputs(&spec, 3000, seed ^ 1);
    let test: Vec<_> = test.into_iter().take(3000).collect();
    let probe = random_shield_networks(gym_like_spec(obs_dim, 0.0).unwrap(), hidden, seed);
    let views = probe.views();
    let float = views.shield::<WIDTH>().unwrap();
    let mut qs: Vec<f32> = test.iter().map(|(o, a)| float.q_value(o, a).unwrap()).collect();
    qs.sort_by(f32::total_cmp);
    let threshold = qs[qs.len() / 2];
    let spread = f64::from(qs[qs.len() - 1] - qs[0]);
    let networks = random_shield_networks(gym_like_spec(obs_dim, threshold).unwrap(), hidden, seed);
    let calibration: Vec<CalibrationPoint> = gym_like_inputs(&spec, 400, seed ^ 2)
        .into_iter()
        .take(400)
        .map(|(obs, action)| CalibrationPoint { obs, action })
        .collect();
    let bytes = quantize(&networks, &calibration, PROVENANCE, &QuantizeOptions::default()).unwrap();
    let model = Model::parse(&bytes).unwrap();
    assert!(model.body().critic_input.narrow && model.body().policy_input.narrow, "wide observations get i16 inputs");
    assert_eq!(model.body().critic[0][0].weight_bytes, 2);
    // Padded to the SMLAD kernel's blocks of four.
    assert_eq!(usize::from(model.body().critic[0][0].in_dim), (obs_dim + 2).div_ceil(4) * 4);
    let fixed = FixedShield::<WIDTH>::new(model).unwrap();
    let views = networks.views();
    let float = views.shield::<WIDTH>().unwrap();
    let (mut q_max_err, mut action_max_err, mut agree) = (0f64, 0f64, 0usize);
    for (o, a) in &test {
        let (df, dx) = (float.decide(o, a), fixed.decide(o, a));
        q_max_err = q_max_err.max(f64::from((df.q_value.unwrap() - dx.q_value.unwrap()).abs()));
        if df.source() == dx.source() {
            agree += 1;
        }
    }
    for (o, _) in test.iter().take(500) {
        let float_action: Vec<f32> = float.policy_mean(o).unwrap()[..2].iter().map(|m| m.tanh()).collect();
        let fixed_action = fixed_safety_action(&bytes, o);
        for (f, x) in float_action.iter().zip(&fixed_action) {
            action_max_err = action_max_err.max(f64::from((f - x).abs()));
        }
    }
    Fidelity { q_max_err, q_spread: spread, action_max_err, agreement: agree as f64 / test.len() as f64 }
}

/// The fixed-point safety action for `obs`: the same model with its threshold at the lowest Q, so
/// that the shield always fires, under the paper's switch (which executes the safety action).
fn fixed_safety_action(bytes: &[u8], obs: &[f32]) -> Vec<f32> {
    let model = Model::parse(bytes).unwrap();
    let mut body = model.body().clone();
    body.spec.threshold = -1e30;
    body.spec.rule = shared_model::ShieldRule::Switch;
    let always = body.to_bytes().unwrap();
    let shield = FixedShield::<WIDTH>::new(Model::parse(&always).unwrap()).unwrap();
    let d = shield.decide(obs, &[0.0, 0.0]);
    assert_eq!(d.source(), Source::Safety);
    d.action.as_slice().to_vec()
}

#[test]
fn wide_observation_shields_agree_with_their_float_networks() {
    for (obs_dim, hidden) in [(72, &[24, 24][..]), (88, &[24, 24][..]), (72, &[64, 64][..])] {
        let r = fidelity(obs_dim, hidden, 11 + obs_dim as u64);
        println!(
            "obs {obs_dim}, hidden {hidden:?}: Q error {:.2e} of spread {:.3} ({:.1e}), action error {:.2e}, \
             decisions agree {:.2}%",
            r.q_max_err,
            r.q_spread,
            r.q_max_err / r.q_spread,
            r.action_max_err,
            100.0 * r.agreement
        );
        assert!(r.q_max_err <= 1e-3 * r.q_spread, "obs {obs_dim}: Q error {} of spread {}", r.q_max_err, r.q_spread);
        assert!(r.action_max_err <= 3e-3, "obs {obs_dim}: action error {}", r.action_max_err);
        assert!(r.agreement >= 0.999, "obs {obs_dim}: {:.4} of decisions agree", r.agreement);
    }
}

/// Every observation value is checked: a NaN, an infinity or an out-of-range value anywhere,
/// the last of 88 included, gives the fail-safe action with its reason.
#[test]
fn a_bad_value_anywhere_in_a_wide_observation_fails_safe() {
    let spec = gym_like_spec(88, 0.0).unwrap();
    let inputs = gym_like_inputs(&spec, 50, 3);
    let networks = random_shield_networks(spec, &[24, 24], 3);
    let bytes = quantize(&networks, &[], PROVENANCE, &QuantizeOptions::default()).unwrap();
    let shield = FixedShield::<WIDTH>::new(Model::parse(&bytes).unwrap()).unwrap();
    let (obs, act) = &inputs[0];
    assert_ne!(shield.decide(obs, act).source(), Source::FailSafe);
    for k in [0, 43, 87] {
        for (bad, reason) in [
            (f32::NAN, FailReason::NonFiniteObservation),
            (f32::NEG_INFINITY, FailReason::NonFiniteObservation),
            (spec.obs_high[k] + 0.5, FailReason::ObservationOutOfRange),
            (spec.obs_low[k] - 0.5, FailReason::ObservationOutOfRange),
        ] {
            let mut o = obs.clone();
            o[k] = bad;
            assert_eq!(shield.decide(&o, act).fail_reason(), Some(reason), "value {bad} at {k}");
        }
    }
    assert_eq!(shield.decide(&obs[..87], act).fail_reason(), Some(FailReason::DimensionMismatch));
    // A scratch narrower than the input is refused when the shield is built.
    assert_eq!(FixedShield::<64>::new(Model::parse(&bytes).unwrap()).unwrap_err(), Error::CapacityExceeded);
}

/// The capacity is `MAX_OBS_DIM` observations; one more is refused when the model is written.
#[test]
fn observation_capacity_is_enforced() {
    let networks = random_shield_networks(gym_like_spec(MAX_OBS_DIM, 0.0).unwrap(), &[8], 1);
    let bytes = quantize(&networks, &[], PROVENANCE, &QuantizeOptions::default()).unwrap();
    assert_eq!(Model::parse(&bytes).unwrap().spec().obs_len(), MAX_OBS_DIM);
    assert_eq!(gym_like_spec(MAX_OBS_DIM + 1, 0.0).unwrap_err(), Error::CapacityExceeded);
    // A file that declares more observations than this build holds is refused, not misread.
    let mut file = bytes.clone();
    let obs_dim_at = HEADER_LEN + 1; // after the environment's variant byte
    assert_eq!(usize::from(file[obs_dim_at]), MAX_OBS_DIM);
    file[obs_dim_at] = (MAX_OBS_DIM + 1) as u8;
    let len = file.len();
    let crc = shared_model::contract::crc32(&file[..len - 4]);
    file[len - 4..].copy_from_slice(&crc.to_le_bytes());
    assert!(Model::parse(&file).is_err());
}
