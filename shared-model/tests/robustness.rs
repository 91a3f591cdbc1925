//! Nothing a sensor, a flash bit or a careless exporter can produce makes the shield panic, and
//! every corruption of a model file is refused.

use proptest::prelude::*;
use shared_model::golden::{GOLDEN_WIDTH, golden_inputs, nav_like_spec};
use shared_model::quantize::{FloatNetworks, OwnedLayer, QuantizeOptions, quantize};
use shared_model::{EnvId, Error, FixedShield, Model, Provenance, Source};

const MODEL: &[u8] = include_bytes!("golden/model.bin");

fn golden_shield() -> FixedShield<'static, GOLDEN_WIDTH> {
    FixedShield::new(Model::parse(MODEL).expect("golden model is valid")).expect("fits")
}

fn valid(v: f32, lo: f32, hi: f32) -> bool {
    v.is_finite() && lo <= v && v <= hi
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 4000, ..ProptestConfig::default() })]

    /// Arbitrary bit patterns (NaN payloads, infinities, subnormals, huge values): the decision
    /// is total, fails safe exactly when an input is invalid, and always stays in bounds.
    #[test]
    fn decide_is_total_on_arbitrary_bits(o0: u32, o1: u32, a0: u32, a1: u32) {
        let shield = golden_shield();
        let obs = [f32::from_bits(o0), f32::from_bits(o1)];
        let act = [f32::from_bits(a0), f32::from_bits(a1)];
        let d = shield.decide(&obs, &act);
        let spec = shield.model().spec();
        let inputs_valid = valid(obs[0], spec.obs_low[0], spec.obs_high[0])
            && valid(obs[1], spec.obs_low[1], spec.obs_high[1])
            && valid(act[0], -1.0, 1.0)
            && valid(act[1], -1.0, 1.0);
        prop_assert_eq!(d.source() == Source::FailSafe, !inputs_valid);
        prop_assert_eq!(d.fail_reason().is_some(), !inputs_valid);
        for &a in d.action.as_slice() {
            prop_assert!(a.is_finite() && (-1.0..=1.0).contains(&a));
        }
    }

    /// Arbitrary bytes never panic the parser (and essentially never parse).
    #[test]
    fn parse_is_total_on_arbitrary_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        let _ = Model::parse(&bytes);
    }

    /// A valid header with arbitrary payload bytes and a matching CRC reaches the decoder and the
    /// validator; neither panics.
    #[test]
    fn decoder_and_validator_are_total(payload in proptest::collection::vec(any::<u8>(), 0..2048)) {
        let mut bytes = b"AXSH\x01\x00".to_vec();
        bytes.extend_from_slice(&(payload.len() as u32).to_le_bytes());
        bytes.extend_from_slice(&payload);
        let crc = shared_model::contract::crc32(&bytes);
        bytes.extend_from_slice(&crc.to_le_bytes());
        let _ = Model::parse(&bytes);
    }

    /// Arbitrary weights, biases and scales (zero, tiny, enormous, mixed signs) quantise into a
    /// valid model whose decisions never panic and stay in bounds.
    #[test]
    fn arbitrary_weights_never_panic(
        seed in any::<u64>(),
        log_scale in -30.0f64..30.0,
        zero_layer in 0usize..4,
    ) {
        let mut rng = shared_model::golden::SplitMix64(seed);
        let scale = log_scale.exp2();
        let mut layer = |i: usize, o: usize, relu: bool, k: usize| OwnedLayer {
            in_dim: i,
            out_dim: o,
            weights: (0..i * o).map(|_| if k == zero_layer { 0.0 } else { (rng.uniform(-1.0, 1.0) * scale) as f32 }).collect(),
            bias: (0..o).map(|_| (rng.uniform(-1.0, 1.0) * scale) as f32).collect(),
            relu,
        };
        let critic_a = vec![layer(4, 8, true, 0), layer(8, 8, true, 1), layer(8, 1, false, 2)];
        let critic_b = vec![layer(4, 8, true, 0), layer(8, 1, false, 3)];
        let policy = vec![layer(2, 8, true, 1), layer(8, 2, false, 2)];
        let networks = FloatNetworks { env: EnvId::Custom, spec: nav_like_spec(0.0), critic: [critic_a, critic_b], policy };
        let provenance = Provenance { seed, config_digest: 0, description: Some(b"") };
        let options = QuantizeOptions { random_samples: 64, ..QuantizeOptions::default() };
        let bytes = quantize(&networks, &[], provenance, &options);
        let bytes = match bytes {
            Ok(b) => b,
            // Weights beyond f32 range after scaling are refused cleanly; that is fine too.
            Err(e) => { prop_assert!(matches!(e, Error::BadSpec | Error::BadQuantisation)); return Ok(()); }
        };
        let shield = FixedShield::<8>::new(Model::parse(&bytes).expect("quantiser output is valid")).expect("fits");
        for (obs, act) in golden_inputs().iter().step_by(37) {
            let d = shield.decide(obs, act);
            for &a in d.action.as_slice() {
                prop_assert!(a.is_finite() && (-1.0..=1.0).contains(&a));
            }
        }
    }
}

#[test]
fn every_single_bit_flip_is_rejected() {
    for byte in 0..MODEL.len() {
        for bit in 0..8 {
            let mut corrupt = MODEL.to_vec();
            corrupt[byte] ^= 1 << bit;
            let err = Model::parse(&corrupt).expect_err("a flipped bit must be detected");
            // Flips in the magic, version and length fields are named as such; the rest is the CRC.
            let expected = match byte {
                0..=3 => Error::BadMagic,
                // A flip to another readable version leaves the frame intact: the CRC catches it.
                4..=5 => match u16::from_le_bytes([corrupt[4], corrupt[5]]) {
                    v if (shared_model::contract::OLDEST_READ_VERSION..=shared_model::contract::FORMAT_VERSION)
                        .contains(&v) =>
                    {
                        Error::Checksum
                    }
                    v => Error::UnsupportedVersion(v),
                },
                6..=9 => err, // length: Truncated or LengthMismatch, depending on the direction
                _ => Error::Checksum,
            };
            assert_eq!(err, expected, "byte {byte} bit {bit}");
            if (6..=9).contains(&byte) {
                assert!(matches!(err, Error::Truncated | Error::LengthMismatch), "byte {byte} bit {bit}: {err:?}");
            }
        }
    }
}

#[test]
fn every_truncation_and_extension_is_rejected() {
    for len in 0..MODEL.len() {
        assert!(Model::parse(&MODEL[..len]).is_err(), "truncated to {len} bytes was accepted");
    }
    let mut longer = MODEL.to_vec();
    longer.push(0);
    assert_eq!(Model::parse(&longer).unwrap_err(), Error::LengthMismatch);
}

#[test]
fn error_messages_are_clear() {
    let mut corrupt = MODEL.to_vec();
    let last = corrupt.len() - 20;
    corrupt[last] ^= 0x10;
    let message = Model::parse(&corrupt).unwrap_err().to_string();
    assert_eq!(message, "model checksum mismatch (corrupted file)");
    assert!(Error::UnsupportedVersion(9).to_string().contains("(9, this build reads 1 to 3)"));
}

#[test]
fn provenance_round_trips() {
    let model = Model::parse(MODEL).unwrap();
    let p = model.body().provenance;
    assert_eq!(p.seed, shared_model::golden::GOLDEN_SEED);
    assert_eq!(p.description(), b"shared-model golden vectors");
    assert_eq!(model.body().env, EnvId::Custom);
    assert_eq!(model.body().macs(), 2 * (4 * 32 + 32 * 32 * 2 + 32) + (2 * 32 + 32 * 32 + 32 * 2));
}

#[test]
fn out_of_range_biases_and_wide_weights_are_refused() {
    let model = Model::parse(MODEL).unwrap();
    let layer = model.body().critic[0][0];
    assert_eq!(layer.weight_bytes, 4, "the golden input layer uses wide weights");

    let mut bias = layer.bias.to_vec();
    bias[..8].copy_from_slice(&((1i64 << 61) + 1).to_le_bytes());
    let mut body = model.body().clone();
    body.critic[0][0].bias = &bias;
    assert_eq!(body.validate(), Err(Error::BadQuantisation));

    let mut weights = layer.weights.to_vec();
    weights[..4].copy_from_slice(&((1i32 << 24) + 1).to_le_bytes());
    let mut body = model.body().clone();
    body.critic[0][0].weights = &weights;
    assert_eq!(body.validate(), Err(Error::BadQuantisation));

    // At the limits themselves the model is still valid.
    let mut edge_weights = layer.weights.to_vec();
    edge_weights[..4].copy_from_slice(&(-(1i32 << 24)).to_le_bytes());
    let mut edge_bias = layer.bias.to_vec();
    edge_bias[..8].copy_from_slice(&(1i64 << 61).to_le_bytes());
    let mut body = model.body().clone();
    body.critic[0][0].weights = &edge_weights;
    body.critic[0][0].bias = &edge_bias;
    assert_eq!(body.validate(), Ok(()));
}

#[test]
fn a_build_time_record_admits_exactly_the_bytes_it_was_made_from() {
    let record = shared_model::Validated::check(MODEL).expect("the golden model validates");
    assert_eq!(record.len(), MODEL.len());
    let mut slot = None;
    FixedShield::<GOLDEN_WIDTH>::load_validated_into(&mut slot, MODEL, record).expect("the recorded bytes load");
    let trusted = slot.expect("loaded");
    // The same model, so the same decisions as after full validation.
    assert_eq!(trusted.model(), golden_shield().model());
    for (obs, act) in golden_inputs().into_iter().take(300) {
        assert_eq!(trusted.decide(&obs, &act), golden_shield().decide(&obs, &act));
    }
    // Flash corruption is still caught by the frame checks, and other bytes are refused.
    for byte in [0, 5, 8, 100, MODEL.len() - 1] {
        let mut corrupt = MODEL.to_vec();
        corrupt[byte] ^= 0x20;
        let mut slot = None;
        let err = FixedShield::<GOLDEN_WIDTH>::load_validated_into(&mut slot, &corrupt, record).unwrap_err();
        assert!(slot.is_none());
        assert_eq!(err, Model::parse(&corrupt).unwrap_err(), "byte {byte}");
    }
    let other: &[u8] = include_bytes!("../../firmware-shield/models/nav2-compact.bin");
    let mut slot = None;
    let err = FixedShield::<32>::load_validated_into(&mut slot, other, record).unwrap_err();
    assert_eq!(err, Error::NotValidated);
    let same_length = shared_model::Validated::from_parts(other.len(), record.crc());
    let err = FixedShield::<32>::load_validated_into(&mut slot, other, same_length).unwrap_err();
    assert_eq!(err, Error::NotValidated);
    // A file whose frame is intact but whose contents are invalid gets no record.
    let mut body = Model::parse(MODEL).unwrap().body().clone();
    body.spec.threshold = f32::NAN;
    let payload = postcard::to_stdvec(&body).unwrap();
    let mut file = shared_model::contract::MAGIC.to_vec();
    file.extend_from_slice(&shared_model::contract::FORMAT_VERSION.to_le_bytes());
    file.extend_from_slice(&(payload.len() as u32).to_le_bytes());
    file.extend_from_slice(&payload);
    let crc = shared_model::contract::crc32(&file);
    file.extend_from_slice(&crc.to_le_bytes());
    assert_eq!(shared_model::Validated::check(&file).unwrap_err(), Error::BadSpec);
    assert_eq!(Model::parse(&file).unwrap_err(), Error::BadSpec);
}
