//! Shields for wide observations (Safety Gym's 72 and 88 values), and the older files next to
//! the format that stores only the declared dimensions.
//!
//! How well they agree with their float networks is in `tests/fidelity.rs`.

use shared_model::contract::{FORMAT_VERSION, HEADER_LEN};
use shared_model::golden::{decision_vectors, gym_like_inputs, gym_like_spec, random_shield_networks};
use shared_model::quantize::{QuantizeOptions, quantize};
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

/// Wide observations get narrow (`i16`) inputs, zero-padded to the `SMLAD` kernel's blocks of
/// four, with `i16` first-layer weights; the policy's map is the critic's observation part.
/// (Their agreement with the float networks is in `tests/fidelity.rs`.)
#[test]
fn wide_observations_get_narrow_padded_inputs() {
    for obs_dim in [72, 88, 61] {
        let networks = random_shield_networks(gym_like_spec(obs_dim, 0.0).unwrap(), &[16, 16], 5);
        let bytes = quantize(&networks, &[], PROVENANCE, &QuantizeOptions::default()).unwrap();
        let model = Model::parse(&bytes).unwrap();
        let body = model.body();
        assert!(body.critic_input.narrow && body.policy_input.narrow, "{obs_dim}: i16 inputs");
        assert_eq!(usize::from(body.critic[0][0].in_dim), (obs_dim + 2).div_ceil(4) * 4);
        assert_eq!(usize::from(body.policy[0].in_dim), obs_dim.div_ceil(4) * 4);
        assert!(body.critic.iter().chain([&body.policy]).all(|net| net[0].weight_bytes == 2));
        assert_eq!(body.policy_input.offset[..obs_dim], body.critic_input.offset[..obs_dim]);
        // Padding that weighs something is refused.
        let mut rows = body.critic[0][0].weights.to_vec();
        let row = usize::from(body.critic[0][0].in_dim) * 2;
        if row / 2 > obs_dim + 2 {
            rows[row - 1] = 1;
            let mut bad = body.clone();
            bad.critic[0][0].weights = &rows;
            assert_eq!(bad.to_bytes().unwrap_err(), Error::BadQuantisation, "{obs_dim}");
        }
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
