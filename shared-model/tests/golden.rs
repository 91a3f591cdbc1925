//! The committed golden vectors are exactly what the generator produces, and the shield
//! reproduces every one of them bit for bit.

use shared_model::golden::{GOLDEN_WIDTH, golden_model_bytes, golden_vectors};
use shared_model::{FixedShield, Model};

const MODEL: &[u8] = include_bytes!("golden/model.bin");
const VECTORS: &str = include_str!("golden/vectors.txt");

#[test]
fn generator_reproduces_committed_model_and_vectors() {
    let model = golden_model_bytes().expect("golden model builds");
    assert!(model == MODEL, "tests/golden/model.bin is stale: rerun the `golden` example");
    let vectors = golden_vectors(&model).expect("vectors build");
    assert!(vectors == VECTORS, "tests/golden/vectors.txt is stale: rerun the `golden` example");
}

fn bits(s: &str) -> f32 {
    f32::from_bits(u32::from_str_radix(s, 16).expect("hex"))
}

#[test]
fn every_committed_vector_matches_the_shield() {
    let shield = FixedShield::<GOLDEN_WIDTH>::new(Model::parse(MODEL).expect("valid")).expect("fits");
    let mut counts = [0usize; 3];
    for (line_no, line) in VECTORS.lines().enumerate() {
        let f: Vec<&str> = line.split(' ').collect();
        let (obs, act) = ([bits(f[0]), bits(f[1])], [bits(f[2]), bits(f[3])]);
        let d = shield.decide(&obs, &act);
        let source = match d.source() {
            shared_model::Source::Task => "T",
            shared_model::Source::Safety => "S",
            shared_model::Source::Blended => "B",
            shared_model::Source::Retreat => "R",
            shared_model::Source::FailSafe => "F",
        };
        assert_eq!(source, f[4], "line {}", line_no + 1);
        let q = d.q_fixed.map_or("-".to_string(), |q| q.to_string());
        assert_eq!(q, f[5], "line {}", line_no + 1);
        let out: Vec<u32> = d.action.as_slice().iter().map(|v| v.to_bits()).collect();
        let expected: Vec<u32> = f[6..].iter().map(|s| u32::from_str_radix(s, 16).expect("hex")).collect();
        assert_eq!(out, expected, "line {}", line_no + 1);
        counts[match source {
            "T" => 0,
            "S" => 1,
            "F" => 2,
            other => panic!("the golden model runs the paper's switch: no `{other}` decisions"),
        }] += 1;
    }
    // The set must exercise all three outcomes, enough of each for a parity test.
    assert!(counts.iter().all(|&c| c >= 40), "outcome counts {counts:?}");
    assert!(counts.iter().sum::<usize>() >= 1000);
}
