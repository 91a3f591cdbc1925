//! The C interface on the host: every golden vector decided through it equals `shared-model`'s
//! decision bit for bit, bad arguments get their codes, a corrupt model leaves a working shield
//! on the fallback action, and the committed header is the one cbindgen generates.
#![allow(unsafe_code)]

use advex_shield::*;
use shared_model::golden::GOLDEN_WIDTH;
use shared_model::{FixedShield, Model, Source};

const MODEL: &[u8] = include_bytes!("../../../shared-model/tests/golden/model.bin");
const VECTORS: &str = include_str!("../../../shared-model/tests/golden/vectors.txt");

fn bits(s: &str) -> f32 {
    f32::from_bits(u32::from_str_radix(s, 16).unwrap())
}

fn new_shield() -> Box<AxshShield> {
    // Zeroed, as a C `static` is.
    unsafe { Box::new(std::mem::zeroed()) }
}

fn init(shield: &mut AxshShield, model: &'static [u8], clock: AxshClock, budget: u32) -> i32 {
    let fallback = [0.25f32, -0.25];
    unsafe { axsh_init(shield, model.as_ptr(), model.len(), fallback.as_ptr(), 2, clock, budget) }
}

fn decide(shield: &mut AxshShield, obs: &[f32], act: &[f32]) -> (i32, AxshOutput) {
    let mut out =
        AxshOutput { action: [f32::NAN; 4], len: 99, status: -1, detail: -1, has_q: 9, q_fixed: 0, elapsed: 9 };
    let code = unsafe { axsh_decide(shield, obs.as_ptr(), obs.len(), act.as_ptr(), act.len(), &mut out) };
    (code, out)
}

#[test]
fn every_golden_vector_is_decided_as_shared_model_decides_it() {
    let mut shield = new_shield();
    assert_eq!(init(&mut shield, MODEL, None, 0), AXSH_OK);
    let reference = FixedShield::<GOLDEN_WIDTH>::new(Model::parse(MODEL).unwrap()).unwrap();
    let mut seen = [0usize; 5];
    for line in VECTORS.lines() {
        let f: Vec<&str> = line.split(' ').collect();
        let (obs, act) = ([bits(f[0]), bits(f[1])], [bits(f[2]), bits(f[3])]);
        let (code, out) = decide(&mut shield, &obs, &act);
        assert_eq!(code, AXSH_OK);
        let d = reference.decide(&obs, &act);
        let status = match d.source() {
            Source::Task => AXSH_STATUS_TASK,
            Source::Safety => AXSH_STATUS_SAFETY,
            Source::Blended => AXSH_STATUS_BLENDED,
            Source::Retreat => AXSH_STATUS_RETREAT,
            Source::FailSafe => AXSH_STATUS_FAIL_INPUT,
        };
        assert_eq!(out.status, status, "{line}");
        seen[status as usize] += 1;
        let got: Vec<u32> = out.action[..out.len as usize].iter().map(|v| v.to_bits()).collect();
        let want: Vec<u32> = d.action.as_slice().iter().map(|v| v.to_bits()).collect();
        assert_eq!(got, want, "{line}");
        assert_eq!((out.has_q == 1).then_some(out.q_fixed), d.q_fixed, "{line}");
        assert_eq!(out.elapsed, 0);
        if out.status == AXSH_STATUS_FAIL_INPUT {
            assert!((AXSH_INPUT_DIMENSION..=AXSH_INPUT_ACTION_RANGE).contains(&out.detail), "{line}");
        }
    }
    assert!(seen[0] > 100 && seen[1] > 100 && seen[4] > 10, "{seen:?}");
    let mut n = AxshCounters::default();
    assert_eq!(unsafe { axsh_counters(&mut *shield, &mut n) }, AXSH_OK);
    assert_eq!(n.ticks as usize, VECTORS.lines().count());
    assert_eq!((n.task as usize, n.safety as usize, n.invalid_input as usize), (seen[0], seen[1], seen[4]));
}

#[test]
fn bad_arguments_get_their_codes_and_touch_nothing() {
    let mut shield = new_shield();
    let (code, out) = decide(&mut shield, &[0.0, 0.0], &[0.0, 0.0]);
    assert_eq!(code, AXSH_ERR_NOT_INITIALISED);
    assert_eq!(out.len, 99, "the output is untouched");
    assert_eq!(unsafe { axsh_model_error(&mut *shield) }, AXSH_ERR_NOT_INITIALISED);
    let fallback = [0.0f32; 2];
    unsafe {
        assert_eq!(
            axsh_init(std::ptr::null_mut(), MODEL.as_ptr(), MODEL.len(), fallback.as_ptr(), 2, None, 0),
            AXSH_ERR_NULL
        );
        assert_eq!(axsh_init(&mut *shield, std::ptr::null(), 10, fallback.as_ptr(), 2, None, 0), AXSH_ERR_NULL);
        assert_eq!(axsh_model_error(std::ptr::null_mut()), AXSH_ERR_NULL);
    }
    assert_eq!(init(&mut shield, MODEL, None, 0), AXSH_OK);
    let mut n = AxshCounters::default();
    unsafe {
        assert_eq!(
            axsh_decide(
                &mut *shield,
                std::ptr::null(),
                2,
                [0.0f32; 2].as_ptr(),
                2,
                &mut AxshOutput { action: [0.0; 4], len: 0, status: 0, detail: 0, has_q: 0, q_fixed: 0, elapsed: 0 }
            ),
            AXSH_ERR_NULL
        );
        assert_eq!(
            axsh_decide(&mut *shield, [0.0f32; 2].as_ptr(), 2, [0.0f32; 2].as_ptr(), 2, std::ptr::null_mut()),
            AXSH_ERR_NULL
        );
        assert_eq!(axsh_counters(&mut *shield, std::ptr::null_mut()), AXSH_ERR_NULL);
        assert_eq!(axsh_counters(&mut *shield, &mut n), AXSH_OK);
    }
    assert_eq!(n.ticks, 0, "refused calls decide nothing");
    // A wrong length is a fail-safe decision, not an API error.
    let (code, out) = decide(&mut shield, &[0.0, 0.0, 0.0], &[0.0, 0.0]);
    assert_eq!((code, out.status, out.detail), (AXSH_OK, AXSH_STATUS_FAIL_INPUT, AXSH_INPUT_DIMENSION));
}

#[test]
fn a_corrupt_model_leaves_a_shield_on_the_fallback_action() {
    let mut corrupt = MODEL.to_vec();
    corrupt[100] ^= 4;
    let corrupt: &'static [u8] = Box::leak(corrupt.into_boxed_slice());
    let mut shield = new_shield();
    assert_eq!(init(&mut shield, corrupt, None, 0), AXSH_ERR_MODEL_CHECKSUM);
    assert_eq!(unsafe { axsh_model_error(&mut *shield) }, AXSH_ERR_MODEL_CHECKSUM);
    for _ in 0..3 {
        let (code, out) = decide(&mut shield, &[-30.0, 1.0], &[0.5, 0.5]);
        assert_eq!((code, out.status, out.detail), (AXSH_OK, AXSH_STATUS_FAIL_MODEL, AXSH_ERR_MODEL_CHECKSUM));
        assert_eq!(&out.action[..out.len as usize], &[0.25, -0.25]);
    }
    let truncated: &'static [u8] = &MODEL[..10];
    assert_eq!(init(&mut shield, truncated, None, 0), AXSH_ERR_MODEL_TRUNCATED);
}

static TICKS: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(u32::MAX - 5);

/// Advances by 7 per read, starting just before the wrap.
unsafe extern "C" fn stepping_clock() -> u32 {
    TICKS.fetch_add(7, std::sync::atomic::Ordering::Relaxed)
}

#[test]
fn with_a_clock_decisions_are_timed_and_overruns_fail_safe() {
    let mut shield = new_shield();
    assert_eq!(init(&mut shield, MODEL, Some(stepping_clock), 7), AXSH_OK);
    let (_, out) = decide(&mut shield, &[-30.0, 1.0], &[0.5, 0.5]);
    assert_eq!((out.elapsed, out.status == AXSH_STATUS_OVERRUN), (7, false));
    assert_eq!(init(&mut shield, MODEL, Some(stepping_clock), 6), AXSH_OK);
    let (_, out) = decide(&mut shield, &[-30.0, 1.0], &[0.5, 0.5]);
    assert_eq!((out.elapsed, out.status), (7, AXSH_STATUS_OVERRUN));
    let mut n = AxshCounters::default();
    unsafe { axsh_counters(&mut *shield, &mut n) };
    assert_eq!((n.ticks, n.overrun), (1, 1), "init starts the counters afresh");
}

/// `include/advex_shield.h` is what cbindgen generates from the source (`UPDATE_HEADER=1`
/// rewrites it).
#[test]
fn the_committed_header_is_the_generated_one() {
    let generated = include_str!(concat!(env!("OUT_DIR"), "/advex_shield.h"));
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/include/advex_shield.h");
    if std::env::var_os("UPDATE_HEADER").is_some() {
        std::fs::write(path, generated).unwrap();
    }
    let committed = std::fs::read_to_string(path).unwrap_or_default();
    assert!(committed == generated, "{path} is stale: rerun with UPDATE_HEADER=1");
}
