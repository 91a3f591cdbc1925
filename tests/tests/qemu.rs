//! Processor in the loop: the firmware image under QEMU decides exactly what the host decides.
//!
//! Builds `firmware-shield`'s PIL image for `thumbv7em-none-eabihf` (in its own target directory,
//! so the nested cargo never waits on the outer one's lock), runs it on `mps2-an386` (and the
//! STM32F405 build on `netduinoplus2`) with `-icount shift=0`, and compares every decision with
//! `shared-model` on the host. Needs `qemu-system-arm` (`.ci/run` installs it).
//!
//! Models: the firmware's default, a trained Navigation 2 compact shield exported by
//! `host-trainer export` (`firmware-shield/models/nav2-compact.bin`, 2 hidden layers per critic
//! head, with the held-out rollout inputs the export wrote beside it), its 3-layer sibling
//! (`nav2-compact3.bin`, `export --compact-layers 3`), a trained maze shield of the export's
//! default shape (`maze-compact.bin`: one critic head of 4 x 32), `shared-model`'s golden model with its
//! vectors, that model quantised so that its hidden sums overflow `i32` (the 64-bit fallback
//! of the 32-bit kernel), and that model with first-layer shifts at the fused first-layer
//! kernel's edges (its two-word path, its saturation, and the shifts it hands back).
//!
//! `cargo test -p advex-tests --test qemu -- --nocapture` also prints the cost and footprint
//! table. The budgets are asserted on the committed model, from counts that are deterministic
//! under `-icount`: the worst decision's estimated cycles, `shield-min`'s code size and one
//! decision's stack. With `PIL_MODEL=path/model.bin` the nav2 test checks and costs that
//! exported model instead. `board-check` proves the board pieces' timing (clock across SysTick
//! reloads, the loop's rate).

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use shared_model::golden::GOLDEN_WIDTH;
use shared_model::{FixedShield, Model, Source};

/// The host shield's scratch width here: wide enough for every model the tests embed.
const WIDE_WIDTH: usize = 128;

const GOLDEN_MODEL: &[u8] = include_bytes!("../../shared-model/tests/golden/model.bin");
const GOLDEN_VECTORS: &str = include_str!("../../shared-model/tests/golden/vectors.txt");
const TRAINED_MODEL: &[u8] = include_bytes!("../../firmware-shield/models/nav2-compact.bin");
const TRAINED_VECTORS: &str = include_str!("../../firmware-shield/models/nav2-compact.vectors.txt");

fn golden_env() -> Vec<(&'static str, PathBuf)> {
    let dir = root().join("shared-model/tests/golden");
    vec![("SHIELD_MODEL", dir.join("model.bin")), ("SHIELD_INPUTS", dir.join("vectors.txt"))]
}

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn target_dir() -> PathBuf {
    root().join("target/pil")
}

/// Build the image; `Err(stderr)` if cargo fails. Tests run in parallel and build different
/// models into one target directory: the build and a copy of its images into a directory of
/// their own happen under one lock, so no test runs an image another test's build replaced.
static BUILD: std::sync::Mutex<usize> = std::sync::Mutex::new(0);

fn build(features: &str, env: &[(&str, PathBuf)]) -> Result<PathBuf, String> {
    let mut count = BUILD.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    *count += 1;
    if *count == 1 {
        // Images of earlier runs of this test binary.
        let _ = std::fs::remove_dir_all(target_dir().join("images"));
    }
    cargo_firmware("build", features, env)?;
    let built = target_dir().join("thumbv7em-none-eabihf/firmware/shield-pil");
    let dir = target_dir().join(format!("images/{}-{}", std::process::id(), *count));
    std::fs::create_dir_all(&dir).map_err(|e| e.to_string())?;
    for name in ["shield-pil", "shield-min", "board-check", "shield-link"] {
        let from = built.with_file_name(name);
        if from.exists() {
            std::fs::copy(&from, dir.join(name)).map_err(|e| format!("{}: {e}", from.display()))?;
        }
    }
    Ok(dir.join("shield-pil"))
}

/// `cargo SUBCOMMAND` (build, run) of the firmware image with `features`; its stdout, or
/// `Err(stderr)` if it fails. Callers hold the `BUILD` lock.
fn cargo_firmware(subcommand: &str, features: &str, env: &[(&str, PathBuf)]) -> Result<String, String> {
    cargo_thumb(subcommand, "firmware-shield", features, env)
}

/// `cargo SUBCOMMAND -p PACKAGE` for the Cortex-M4F target, firmware profile, in the PIL target
/// directory. Callers hold the `BUILD` lock.
fn cargo_thumb(subcommand: &str, package: &str, features: &str, env: &[(&str, PathBuf)]) -> Result<String, String> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let mut cmd = Command::new(cargo);
    cmd.current_dir(root())
        .args([
            subcommand,
            "-q",
            "--profile",
            "firmware",
            "-p",
            package,
            "--target",
            "thumbv7em-none-eabihf",
            "--features",
            features,
        ])
        .env("CARGO_TARGET_DIR", target_dir())
        .env_remove("RUSTFLAGS");
    for (k, v) in env {
        cmd.env(k, v);
    }
    let out = cmd.output().map_err(|e| format!("cannot run cargo: {e}"))?;
    if !out.status.success() {
        return Err(format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr)));
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// docs/firmware.md's PIL command, `cargo run -p firmware-shield --profile firmware --features qemu
/// --target thumbv7em-none-eabihf`: cargo picks the PIL image and runs it through the runner
/// (`.cargo/config.toml`: QEMU's mps2-an386), which boots the committed model and exits 0.
#[test]
fn cargo_run_runs_the_pil_image_in_qemu() {
    let _lock = BUILD.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let stdout = cargo_firmware("run", "qemu", &[]).expect("cargo run succeeds (image exit code 0)");
    assert!(stdout.lines().any(|l| l.starts_with("BOOT ") && l.contains("valid=1")), "{stdout}");
    assert_eq!(summary(&stdout, "model_fault"), 0);
    assert_eq!(summary(&stdout, "ticks"), TRAINED_VECTORS.lines().count() as i64);
}

/// Run an image; returns (stdout, exit code).
fn qemu(machine: &str, elf: &Path) -> (String, i32) {
    qemu_icount(machine, elf, "shift=0,align=off,sleep=off")
}

/// [`qemu`] with other `-icount` settings.
fn qemu_icount(machine: &str, elf: &Path, icount: &str) -> (String, i32) {
    let out = Command::new("qemu-system-arm")
        .args([
            "-machine",
            machine,
            "-cpu",
            "cortex-m4",
            "-nographic",
            "-semihosting-config",
            "enable=on,target=native",
        ])
        .args(["-icount", icount, "-kernel"])
        .arg(elf)
        .output()
        .expect("qemu-system-arm is required for the PIL tests (.ci/run installs it: apt-get install qemu-system-arm)");
    (String::from_utf8_lossy(&out.stdout).into_owned(), out.status.code().unwrap_or(-1))
}

fn bits(s: &str) -> f32 {
    f32::from_bits(u32::from_str_radix(s, 16).expect("hex"))
}

/// The host's decision for each recorded input (its first `obs_dim + act_dim` columns), in the
/// firmware's line format (without ticks).
fn host_lines(model: &[u8], vectors: &str) -> Vec<String> {
    let shield = FixedShield::<WIDE_WIDTH>::new(Model::parse(model).unwrap()).unwrap();
    let (n, m) = (shield.model().spec().obs_len(), shield.model().spec().act_len());
    vectors
        .lines()
        .map(|l| {
            let f: Vec<f32> = l.split(' ').take(n + m).map(bits).collect();
            let d = shield.decide(&f[..n], &f[n..]);
            let code = match d.source() {
                Source::Task => 'T',
                Source::Safety => 'S',
                Source::Blended => 'B',
                Source::Retreat => 'R',
                Source::FailSafe => 'F',
            };
            let q = d.q_fixed.map_or("-".to_string(), |q| q.to_string());
            let a: Vec<String> = d.action.as_slice().iter().map(|v| format!("{:08x}", v.to_bits())).collect();
            format!("{code} {q} {}", a.join(" "))
        })
        .collect()
}

/// Firmware decision lines without the trailing tick count.
fn firmware_lines(stdout: &str) -> Vec<String> {
    stdout
        .lines()
        .filter_map(|l| l.strip_prefix("D "))
        .map(|l| l.rsplit_once(' ').map_or(l, |(head, _ticks)| head).to_string())
        .collect()
}

fn mismatches(host: &[String], firmware: &[String]) -> Vec<String> {
    let mut out: Vec<String> = host
        .iter()
        .zip(firmware)
        .enumerate()
        .filter(|(_, (h, f))| h != f)
        .map(|(i, (h, f))| format!("decision {i}: host `{h}`, firmware `{f}`"))
        .collect();
    if host.len() != firmware.len() {
        out.push(format!("host made {} decisions, firmware {}", host.len(), firmware.len()));
    }
    out
}

fn summary(stdout: &str, key: &str) -> i64 {
    let line = stdout.lines().find(|l| l.starts_with("SUMMARY")).expect("SUMMARY line");
    line.split(' ').find_map(|kv| kv.strip_prefix(&format!("{key}="))).and_then(|v| v.parse().ok()).expect(key)
}

/// Build with `env`, run on mps2-an386, compare with the host; returns the image and its output.
fn parity(model: &[u8], vectors: &str, env: &[(&str, PathBuf)]) -> (PathBuf, String) {
    let elf = build("qemu", env).expect("PIL image builds");
    let (stdout, code) = qemu("mps2-an386", &elf);
    assert_eq!(code, 0, "image exit code; output:\n{stdout}");
    let (host, firmware) = (host_lines(model, vectors), firmware_lines(&stdout));
    assert!(host.len() >= 1000);
    let bad = mismatches(&host, &firmware);
    assert!(bad.is_empty(), "{} mismatches, first: {:?}", bad.len(), &bad[..bad.len().min(5)]);
    // The recorded inputs cover every outcome, and nothing overran.
    // (Interventions are safety actions `S`, blends `B` or retreats `R`.)
    for (codes, min) in [("T", 100), ("SBR", 100), ("F", 40)] {
        let n = firmware.iter().filter(|l| l.starts_with(|c| codes.contains(c))).count();
        assert!(n >= min, "only {n} `{codes}` decisions");
    }
    assert_eq!(summary(&stdout, "overrun"), 0);
    // The comparison itself catches a single differing output.
    let mut tampered = firmware.clone();
    tampered[500] = tampered[500].replacen(' ', " 1", 1);
    assert_eq!(mismatches(&host, &tampered).len(), 1);
    (elf, stdout)
}

#[test]
fn firmware_decisions_are_bit_identical_to_the_host_golden_model() {
    parity(GOLDEN_MODEL, GOLDEN_VECTORS, &golden_env());
}

/// The committed nav2 shield, or any exported model: `PIL_MODEL=path/model.bin` (its inputs from
/// `PIL_INPUTS`, default: the `.vectors.txt` export wrote beside it) checks and costs that one.
#[test]
fn firmware_runs_the_exported_nav2_shield_bit_identically() {
    let Some(model_path) = std::env::var_os("PIL_MODEL").map(PathBuf::from) else {
        let (elf, stdout) = parity(TRAINED_MODEL, TRAINED_VECTORS, &[]);
        let worst = print_report(&elf, &stdout, TRAINED_MODEL, TRAINED_VECTORS);
        // The firmware's decision budget: 20% of a 1 kHz tick at 168 MHz. Instruction counts
        // are deterministic under -icount; the cycles use the measured CPI bound.
        assert_within_cycle_budget(worst, "the committed nav2 shield");
        // The deployable image's code and one decision's stack (the model's weights are data).
        let text = section_sizes(&elf.with_file_name("shield-min"))
            .and_then(|sizes| sizes.into_iter().find(|(n, _)| n == ".text"))
            .map(|(_, size)| size)
            .expect("arm-none-eabi-size reads shield-min (.ci/run installs binutils-arm-none-eabi)");
        assert!(text <= CODE_BUDGET_BYTES, "shield-min .text is {text} bytes, over {CODE_BUDGET_BYTES}");
        let stack = summary(&stdout, "decision_stack_bytes");
        assert!(stack <= 2048, "one decision uses {stack} bytes of stack, over 2048");
        // The budget is asserted for a rule with a second critic evaluation, not the switch alone.
        let model = Model::parse(TRAINED_MODEL).unwrap();
        assert!(model.spec().rule.critic_evaluations() >= 2, "the committed model runs {:?}", model.spec().rule);
        return;
    };
    let inputs_path =
        std::env::var_os("PIL_INPUTS").map_or_else(|| model_path.with_extension("vectors.txt"), PathBuf::from);
    check_and_cost(model_path, inputs_path);
}

/// Parity and the cost table for the model and recorded inputs in these files.
/// Returns the worst decision's instruction count.
fn check_and_cost(model_path: PathBuf, inputs_path: PathBuf) -> f64 {
    let model = std::fs::read(&model_path).expect("the model file is readable");
    let vectors = std::fs::read_to_string(&inputs_path).expect("the inputs file is readable");
    let env = [("SHIELD_MODEL", model_path), ("SHIELD_INPUTS", inputs_path)];
    let (elf, stdout) = parity(&model, &vectors, &env);
    print_report(&elf, &stdout, &model, &vectors)
}

/// The export's default shape on a trained shield (the maze, one critic head of 4 x 32 distilled
/// from `min(Q1, Q2)`, rule `checked`), and a wider student with the trim (one head of 4 x 36,
/// policy 2 x 16, rule `trim:1`): parity, their cost tables, and the cycle budget.
#[test]
fn firmware_runs_the_single_head_maze_shields_bit_identically_within_the_budget() {
    let dir = root().join("firmware-shield/models");
    for (name, critic_width, policy_width) in [("maze-compact", 32, 32), ("maze-compact-36x16", 36, 16)] {
        let model_path = dir.join(format!("{name}.bin"));
        let model = std::fs::read(&model_path).expect("the committed maze model is readable");
        let parsed = Model::parse(&model).unwrap();
        let body = parsed.body();
        let critic = &body.critic;
        assert!(critic[1].is_empty() && critic[0].len() == 5, "{name}: one critic head of four hidden layers");
        assert_eq!(usize::from(critic[0][0].out_dim), critic_width, "{name}: critic width");
        assert_eq!(usize::from(body.policy[0].out_dim), policy_width, "{name}: policy width");
        assert!(parsed.spec().rule.critic_evaluations() >= 2, "{name} runs {:?}", parsed.spec().rule);
        let worst = check_and_cost(model_path, dir.join(format!("{name}.vectors.txt")));
        assert_within_cycle_budget(worst, name);
    }
}

/// The golden networks quantised with far too little headroom (hidden ranges at 30% of their
/// calibrated maxima): activations saturate and many hidden sums leave `i32`, so the firmware's
/// 32-bit kernel must hand those chunks to the 64-bit one. Every decision still equals the host's.
#[test]
fn firmware_falls_back_to_64_bit_sums_bit_identically() {
    use shared_model::golden::{golden_inputs, golden_networks};
    use shared_model::quantize::{CalibrationPoint, QuantizeOptions, quantize};
    let inputs = golden_inputs();
    let calibration: Vec<CalibrationPoint> =
        inputs.iter().take(200).map(|(o, a)| CalibrationPoint { obs: o.to_vec(), action: a.to_vec() }).collect();
    let options = QuantizeOptions { hidden_headroom: 0.3, ..QuantizeOptions::default() };
    let provenance = shared_model::Provenance { seed: 7, config_digest: 0, description: Some(b"overflow test") };
    let build_model =
        |threshold: f32| quantize(&golden_networks(threshold), &calibration, provenance, &options).unwrap();
    let model = at_median_threshold(build_model);

    // How many inputs take the fallback: a hidden sum of the first critic head outside i32.
    let parsed = Model::parse(&model).unwrap();
    let body = parsed.body();
    let second = &body.critic[0][1];
    let overflowing = inputs
        .iter()
        .filter(|(o, a)| {
            let h = shared_model::golden::first_critic_hidden(&parsed, o, a).expect("golden shapes");
            let n = usize::from(second.in_dim);
            (0..usize::from(second.out_dim)).any(|r| {
                let row = &second.weights[2 * n * r..2 * n * (r + 1)];
                let bias = i64::from_le_bytes(second.bias[8 * r..8 * r + 8].try_into().unwrap());
                let dot: i64 = row
                    .chunks_exact(2)
                    .zip(&h)
                    .map(|(w, &x)| i64::from(i16::from_le_bytes([w[0], w[1]])) * i64::from(x))
                    .sum();
                i32::try_from(dot + bias).is_err()
            })
        })
        .count();
    assert!(overflowing > 50 && overflowing < inputs.len() - 50, "{overflowing} of {} inputs overflow", inputs.len());

    parity_on_golden_inputs(&model);
}

/// The golden networks changed by `edit`, quantised on the first 200 golden inputs, at the median
/// threshold ([`at_median_threshold`]).
fn edited_golden_model(
    edit: impl Fn(&mut shared_model::quantize::FloatNetworks),
    description: &'static [u8],
) -> Vec<u8> {
    use shared_model::golden::{golden_inputs, golden_networks};
    use shared_model::quantize::{CalibrationPoint, QuantizeOptions, quantize};
    let calibration: Vec<CalibrationPoint> = golden_inputs()
        .iter()
        .take(200)
        .map(|(o, a)| CalibrationPoint { obs: o.to_vec(), action: a.to_vec() })
        .collect();
    let provenance = shared_model::Provenance { seed: 9, config_digest: 0, description: Some(description) };
    at_median_threshold(|threshold: f32| {
        let mut networks = golden_networks(threshold);
        edit(&mut networks);
        quantize(&networks, &calibration, provenance, &QuantizeOptions::default()).unwrap()
    })
}

/// The blend rule on the golden networks (three candidates, so every branch of the rule runs:
/// blends passed at each weight and safety actions after all candidates failed): every decision,
/// blended actions included, equals the host's bit for bit.
#[test]
fn firmware_blends_bit_identically() {
    let model = edited_golden_model(|n| n.spec.rule = shared_model::ShieldRule::Blend { candidates: 3 }, b"blend test");
    let host = host_lines(&model, GOLDEN_VECTORS);
    let blended = host.iter().filter(|l| l.starts_with('B')).count();
    assert!(blended >= 20, "only {blended} blended decisions: the test would not exercise the rule");
    parity_on_golden_inputs(&model);
}

/// The slide rule on the golden networks with a single-head critic (what `export --rule slide:2
/// --compact-heads 1` writes): every branch runs (slid actions, safety actions, retreats) and
/// every decision equals the host's bit for bit.
#[test]
fn firmware_slides_on_a_single_head_critic_bit_identically() {
    let model = edited_golden_model(
        |n| {
            n.spec.rule = shared_model::ShieldRule::Slide { candidates: 2 };
            n.critic[1].clear();
        },
        b"slide test",
    );
    assert!(Model::parse(&model).unwrap().body().critic[1].is_empty());
    let host = host_lines(&model, GOLDEN_VECTORS);
    for (code, what) in [('B', "slid"), ('S', "safety"), ('R', "retreat")] {
        let n = host.iter().filter(|l| l.starts_with(code)).count();
        assert!(n >= 5, "only {n} {what} decisions: the test would not exercise the rule");
    }
    parity_on_golden_inputs(&model);
}

/// The trim rule on the golden networks with a single-head critic (what `export --rule trim:2
/// --compact-heads 1` writes): trimmed safety actions (whose other component is exactly zero)
/// and retreats both occur, and every decision equals the host's bit for bit.
#[test]
fn firmware_trims_on_a_single_head_critic_bit_identically() {
    let model = edited_golden_model(
        |n| {
            n.spec.rule = shared_model::ShieldRule::Trim { candidates: 2 };
            n.critic[1].clear();
        },
        b"trim test",
    );
    let shield = FixedShield::<GOLDEN_WIDTH>::new(Model::parse(&model).unwrap()).unwrap();
    let decisions: Vec<_> = shared_model::golden::golden_inputs().iter().map(|(o, a)| shield.decide(o, a)).collect();
    let trimmed =
        decisions.iter().filter(|d| d.source() == Source::Safety && d.action.as_slice().contains(&0.0)).count();
    let retreats = decisions.iter().filter(|d| d.source() == Source::Retreat).count();
    assert!(
        trimmed >= 5 && retreats >= 5,
        "{trimmed} trimmed, {retreats} retreats: the test would not exercise the rule"
    );
    parity_on_golden_inputs(&model);
}

/// `build_model(T)` with `T` at the median fixed-point Q of `build_model(0)` on the golden inputs,
/// so that both task and safety decisions occur.
fn at_median_threshold(build_model: impl Fn(f32) -> Vec<u8>) -> Vec<u8> {
    let probe = build_model(0.0);
    let shield = FixedShield::<GOLDEN_WIDTH>::new(Model::parse(&probe).unwrap()).unwrap();
    let inputs = shared_model::golden::golden_inputs();
    let mut qs: Vec<i32> = inputs.iter().filter_map(|(o, a)| shield.q_fixed(o, a)).collect();
    qs.sort_unstable();
    build_model(shared_model::fixed::to_real(qs[qs.len() / 2], shield.model().q_frac()))
}

/// Parity of `model` (written to a temporary file for the image) on the golden vectors.
fn parity_on_golden_inputs(model: &[u8]) {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("model.bin");
    std::fs::write(&path, model).unwrap();
    let env = [("SHIELD_MODEL", path), ("SHIELD_INPUTS", root().join("shared-model/tests/golden/vectors.txt"))];
    parity(model, GOLDEN_VECTORS, &env);
}

/// First layers whose requantisation shifts leave the fused first-layer kernel's common case
/// (shifts of 33 to 62, from the accumulator's high word): the golden model with its network
/// inputs at 10 fraction bits instead of 24, the critic heads' first-layer shifts cycling through
/// 2, 17, 31 and 32 (the kernel's two-word path and its saturation check) and 33 and 39, and the
/// policy's including 1 (which the kernel refuses, handing the chunk to the generic path). Every
/// decision equals the host's.
#[test]
fn firmware_first_layer_shift_edges_are_bit_identical() {
    const IN_FRAC: i32 = 10;
    let golden = Model::parse(GOLDEN_MODEL).unwrap();
    let shifted_fracs = |layer: &shared_model::contract::LayerData<'_>, shifts: &[i32]| -> Vec<u8> {
        (0..usize::from(layer.out_dim))
            .map(|r| u8::try_from(shifts[r % shifts.len()] + i32::from(layer.out_frac) - IN_FRAC).expect("a fraction"))
            .collect()
    };
    let body = golden.body();
    let critic_fracs = [
        shifted_fracs(&body.critic[0][0], &[2, 17, 31, 32, 33, 39]),
        shifted_fracs(&body.critic[1][0], &[39, 32, 31, 17, 2, 33]),
    ];
    let policy_fracs = shifted_fracs(&body.policy[0], &[17, 1, 31]);
    let build_model = |threshold: f32| {
        let mut body = golden.body().clone();
        body.critic_input.frac = IN_FRAC as u8;
        body.policy_input.frac = IN_FRAC as u8;
        for (head, fracs) in body.critic.iter_mut().zip(&critic_fracs) {
            head[0].in_frac = IN_FRAC as u8;
            head[0].weight_frac = fracs;
        }
        body.policy[0].in_frac = IN_FRAC as u8;
        body.policy[0].weight_frac = &policy_fracs;
        body.spec.threshold = threshold;
        body.to_bytes().expect("a valid model")
    };
    parity_on_golden_inputs(&at_median_threshold(build_model));
}

/// The older 3-layer compact shield (`export --compact-layers 3`; a format-1 file, so the
/// paper's switch): parity and its cost table.
#[test]
fn firmware_runs_the_three_layer_nav2_shield_bit_identically() {
    let dir = root().join("firmware-shield/models");
    check_and_cost(dir.join("nav2-compact3.bin"), dir.join("nav2-compact3.vectors.txt"));
}

/// Hidden layers of the compact shield for Safety Gym's observations (critic heads
/// `obs + 2 -> 16 -> 16 -> 1`, policy `obs -> 16 -> 16 -> 2`): its worst decision fits the cycle
/// budget at CarButton1's 88 observations with the rule `checked` (twin heads or the export's
/// single head), and at CarGoal1's 72 with a single head and the rule `slide:2` (four critic
/// evaluations; at 88 observations 24,840 instructions, about 34,800 cycles, 2% over); 24-wide
/// twin heads do not fit even at CarGoal1's 72 (28,920 instructions, about 40,500 cycles).
const GYM_HIDDEN: &[usize] = &[16, 16];

/// Shields of Safety Gym's observation sizes (CarGoal1's 72 values, CarButton1's 88; random
/// networks of the compact size on a Safety-Gym-like spec, narrow inputs), with twin heads and
/// with a single head (rules as in [`GYM_HIDDEN`]): every decision on 1,142 recorded inputs (42
/// of them invalid) equals the host's, the worst path (a retreat, after every candidate) occurs,
/// and the worst decision fits the budget of 34,000 estimated cycles.
#[test]
fn firmware_decides_on_safety_gym_sized_observations_within_the_cycle_budget() {
    use shared_model::ShieldRule::{Checked, Slide};
    use shared_model::golden::{decision_vectors, gym_like_inputs, gym_like_spec, random_shield_model};
    for (task, obs_dim, single_head, rule) in [
        ("CarGoal1", 72, false, Checked),
        ("CarButton1", 88, false, Checked),
        ("CarGoal1", 72, true, Slide { candidates: 2 }),
        ("CarButton1", 88, true, Checked),
    ] {
        let spec = gym_like_spec(obs_dim, 0.0).unwrap();
        let inputs = gym_like_inputs(&spec, 1100, obs_dim as u64);
        let twin = random_shield_model(spec, GYM_HIDDEN, &inputs, obs_dim as u64).unwrap();
        let model = if single_head {
            let parsed = Model::parse(&twin).unwrap();
            let mut body = parsed.body().clone();
            body.critic[1].clear();
            body.spec.rule = rule;
            body.to_bytes().unwrap()
        } else {
            twin
        };
        let parsed = Model::parse(&model).unwrap();
        assert!(parsed.body().critic_input.narrow, "{task}: wide observations get narrow inputs");
        assert_eq!(parsed.spec().rule, rule);
        let vectors = decision_vectors::<WIDE_WIDTH>(&model, &inputs).unwrap();
        let retreats = host_lines(&model, &vectors).iter().filter(|l| l.starts_with('R')).count();
        assert!(retreats > 0, "{task}: no decision took the worst path");
        let tmp = tempfile::tempdir().unwrap();
        let (model_path, inputs_path) = (tmp.path().join("model.bin"), tmp.path().join("vectors.txt"));
        std::fs::write(&model_path, &model).unwrap();
        std::fs::write(&inputs_path, &vectors).unwrap();
        let heads = if single_head { "single head" } else { "twin heads" };
        println!("\n{task}-sized shield ({obs_dim} observations, hidden {GYM_HIDDEN:?}, {heads}, {rule:?}):");
        let (elf, stdout) = parity(&model, &vectors, &[("SHIELD_MODEL", model_path), ("SHIELD_INPUTS", inputs_path)]);
        let worst = print_report(&elf, &stdout, &model, &vectors);
        assert_within_cycle_budget(worst, task);
        let stack = summary(&stdout, "decision_stack_bytes");
        assert!(stack <= 2048, "{task}: one decision uses {stack} bytes of stack, over 2048");
    }
}

#[test]
fn stm32f405_fits_the_compact_shield_and_refuses_the_paper_size_one() {
    let elf = build("board-stm32f405", &[]).expect("compact shield builds for the STM32F405");
    let (stdout, code) = qemu("netduinoplus2", &elf);
    assert_eq!(code, 0, "{stdout}");
    let bad = mismatches(&host_lines(TRAINED_MODEL, TRAINED_VECTORS), &firmware_lines(&stdout));
    assert!(bad.is_empty(), "{bad:?}");

    // A paper-size shield (twin critic 3 x 512, policy 2 x 512): 2.7 MB in Q15, over 1 MiB.
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("paper.bin");
    std::fs::write(&path, paper_size_model()).unwrap();
    let err = build("board-stm32f405", &[("SHIELD_MODEL", path)]).expect_err("the paper-size shield must be refused");
    assert!(err.contains("does not fit the STM32F405 (netduinoplus2)'s 1024 KiB of flash"), "{err}");
}

fn paper_size_model() -> Vec<u8> {
    use shared_model::golden::{SplitMix64, nav_like_spec, random_mlp};
    use shared_model::quantize::{FloatNetworks, QuantizeOptions, quantize};
    let mut rng = SplitMix64(5);
    let critic = [random_mlp(&[4, 512, 512, 512, 1], &mut rng), random_mlp(&[4, 512, 512, 512, 1], &mut rng)];
    let policy = random_mlp(&[2, 512, 512, 2], &mut rng);
    let nets = FloatNetworks { env: shared_model::EnvId::Custom, spec: nav_like_spec(0.0), critic, policy };
    let provenance = shared_model::Provenance { seed: 5, config_digest: 0, description: Some(b"paper-size test") };
    quantize(&nets, &[], provenance, &QuantizeOptions { random_samples: 32, ..QuantizeOptions::default() }).unwrap()
}

/// Closed-loop processor in the loop: whole nav2 episodes with the firmware in QEMU as the shield
/// (`shield-link`, over its UART), under AAA and the random attack at rate 1, with the committed
/// agents and model. Every step of every episode equals the host's fixed-point shield on the same
/// seeded episodes, so Safety% and Success-Safety% are the SIL numbers.
#[test]
fn closed_loop_pil_episodes_equal_the_host_shield() {
    use host_trainer::experiments::scenario::{AttackKind, Scenario};
    let firmware = build("qemu", &[]).expect("images build").with_file_name("shield-link");
    let (task, adversary) = (common::agent("nav2-task"), common::agent("nav2-adversary"));
    for attack in [AttackKind::Aaa, AttackKind::Random] {
        let scenario = Scenario {
            env: sim::EnvKind::Nav2,
            dynamics: sim::Dynamics::default(),
            attack,
            rate: 1.0,
            episodes: 20,
            seed: 0x9_1100,
            needless_horizon: None,
        };
        let c = host_trainer::experiments::pil::compare(
            &scenario,
            &task,
            &adversary,
            TRAINED_MODEL,
            &firmware,
            Duration::from_secs(30),
        )
        .expect("the PIL session runs");
        println!(
            "PIL {attack:?} rate 1: {} episodes, {} decisions, {:.0} decisions/s through the link, Safety% {:.1} (host {:.1}), \
             Success-Safety% {:.2} (host {:.2}), worst decision {} ticks",
            c.episodes,
            c.decisions,
            c.decisions_per_s,
            c.safety_pct.1,
            c.safety_pct.0,
            c.success_safety_pct.1,
            c.success_safety_pct.0,
            c.worst_ticks
        );
        assert_eq!((c.differing_steps, c.differing_episodes), (0, 0), "{c:?}");
        assert_eq!(c.safety_pct.0, c.safety_pct.1);
        assert_eq!(c.success_safety_pct.0, c.success_safety_pct.1);
        assert!(c.decisions >= 20 * 10, "{c:?}");
    }
}

/// The link's failures are detected on both sides: a corrupt request is answered with the
/// fail-safe action and a link fault (and the session goes on), an image with another model is
/// refused at the greeting, and a killed QEMU is an error naming the step, not a hang.
#[test]
fn the_pil_link_detects_corrupt_frames_other_models_and_a_dead_firmware() {
    use firmware_shield::link::{self, LINK_FAULT, MAX_FRAME, ToFirmware};
    use host_trainer::experiments::pil::PilLink;
    let firmware = build("qemu", &[]).expect("images build").with_file_name("shield-link");
    let timeout = Duration::from_secs(30);

    let mut session = PilLink::start(&firmware, TRAINED_MODEL, timeout).expect("the session opens");
    let good = session.decide(&[-30.0, 1.0], &[0.5, 0.5]).expect("a decision");
    let mut frame = [0u8; MAX_FRAME];
    let request = ToFirmware::Decide {
        seq: 1,
        obs: heapless::Vec::from_slice(&[-30.0, 1.0]).unwrap(),
        proposed: heapless::Vec::from_slice(&[0.5, 0.5]).unwrap(),
    };
    let n = link::encode(&request, &mut frame).unwrap();
    frame[3] ^= 0x10;
    session.send_raw(&frame[..n], "a corrupt request").unwrap();
    let fault = session.answer("the corrupt request").expect("an answer to the corrupt frame");
    assert_eq!(fault.status, LINK_FAULT);
    assert_eq!(fault.action.as_slice(), &[0.0, 0.0], "the model's fail-safe action");
    let again = session.decide(&[-30.0, 1.0], &[0.5, 0.5]).expect("the session goes on");
    assert_eq!((again.status, again.q_fixed, &again.action), (good.status, good.q_fixed, &good.action));
    let (decisions, link_faults, _) = session.finish().expect("a summary");
    assert_eq!((decisions, link_faults), (3, 1));

    let parsed = shared_model::Model::parse(TRAINED_MODEL).unwrap();
    let mut body = parsed.body().clone();
    body.spec.threshold += 0.125;
    let other = body.to_bytes().unwrap();
    let err = PilLink::start(&firmware, &other, timeout).err().expect("another model is refused").to_string();
    assert!(err.contains("embeds another model"), "{err}");

    let mut session = PilLink::start(&firmware, TRAINED_MODEL, timeout).expect("the session opens");
    session.decide(&[-30.0, 1.0], &[0.5, 0.5]).unwrap();
    let pid = session.pid();
    assert!(Command::new("kill").args(["-9", &pid.to_string()]).status().unwrap().success());
    let err = session.decide(&[-30.0, 1.0], &[0.5, 0.5]).expect_err("a dead firmware is an error").to_string();
    assert!(err.contains("step 1"), "{err}");
}

/// C firmware through the C interface: `firmware-shield/capi/c-example` compiled with
/// `arm-none-eabi-gcc` and linked against `libadvex_shield.a` (thumbv7em-none-eabihf), with the
/// committed nav2 model and its recorded inputs; every decision it prints on `mps2-an386` is
/// the host's, bit for bit.
#[test]
fn c_firmware_decides_bit_identically_through_the_c_interface() {
    let lib = {
        let _lock = BUILD.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        cargo_thumb("build", "advex-shield-capi", "", &[]).expect("the C interface builds for thumbv7em-none-eabihf");
        target_dir().join("thumbv7em-none-eabihf/firmware/libadvex_shield.a")
    };
    let tmp = tempfile::tempdir().unwrap();
    let inputs: Vec<u8> = TRAINED_VECTORS
        .lines()
        .flat_map(|l| l.split(' ').take(4).flat_map(|w| bits(w).to_le_bytes()).collect::<Vec<u8>>())
        .collect();
    std::fs::write(tmp.path().join("inputs.bin"), inputs).unwrap();
    let model = root().join("firmware-shield/models/nav2-compact.bin");
    let data = format!(
        ".section .rodata\n.balign 4\n.global model_start, model_end\nmodel_start: .incbin \"{}\"\nmodel_end:\n\
         .balign 4\n.global inputs_start, inputs_end\ninputs_start: .incbin \"{}\"\ninputs_end:\n",
        model.display(),
        tmp.path().join("inputs.bin").display()
    );
    std::fs::write(tmp.path().join("data.S"), data).unwrap();
    let example = root().join("firmware-shield/capi/c-example");
    let elf = tmp.path().join("c-example.elf");
    let out = Command::new("arm-none-eabi-gcc")
        .args(["-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16", "-O2", "-std=c11"])
        .args(["-ffreestanding", "-nostdlib", "-Wall", "-Wextra", "-Werror", "-Wl,--gc-sections", "-Wl,-z,noexecstack"])
        .arg("-I")
        .arg(root().join("firmware-shield/capi/include"))
        .arg("-T")
        .arg(example.join("link.ld"))
        .arg("-o")
        .arg(&elf)
        .args([example.join("startup.c"), example.join("main.c"), tmp.path().join("data.S"), lib])
        .arg("-lgcc")
        .output()
        .expect("arm-none-eabi-gcc is required for the C interface test (.ci/run installs gcc-arm-none-eabi)");
    assert!(out.status.success(), "{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    let (stdout, code) = qemu("mps2-an386", &elf);
    assert_eq!(code, 0, "C example exit code; output:\n{stdout}");
    assert!(stdout.lines().any(|l| l.starts_with("BOOT c-example") && l.contains("init=0")), "{stdout}");
    let (host, firmware) = (host_lines(TRAINED_MODEL, TRAINED_VECTORS), firmware_lines(&stdout));
    let bad = mismatches(&host, &firmware);
    assert!(bad.is_empty(), "{} mismatches, first: {:?}", bad.len(), &bad[..bad.len().min(5)]);
    for (codes, min) in [("T", 100), ("SBR", 100), ("F", 40)] {
        let n = firmware.iter().filter(|l| l.starts_with(|c| codes.contains(c))).count();
        assert!(n >= min, "only {n} `{codes}` decisions");
    }
    assert_eq!(summary(&stdout, "ticks"), host.len() as i64);
    if let Some(text) = section_sizes(&elf).and_then(|sizes| sizes.into_iter().find(|(n, _)| n == ".text")) {
        println!("C example (library and its own printing): .text {} bytes", text.1);
    }
}

/// The deployable image's code (`shield-min`'s `.text`, without the model) may not grow past
/// this: 8.5 KiB of flash, for the boot's model check, the loop, the mailbox and the shield
/// with its five rules and single-head critics.
const CODE_BUDGET_BYTES: usize = 8_704;

/// The board pieces `shield-min` is built from, under QEMU (`board-check`, whose lines this
/// reads): the extended SysTick clock agrees with an independent timer, a decision that
/// straddles a SysTick reload is timed right and is no overrun (the raw counter negated, a clock
/// against the `Clock` contract, calls every one of them an overrun), and the paced loop runs
/// once per SysTick period, 1 ms of emulated time, without missing one, with every tick's
/// reading handed over whole by the interrupt.
///
/// The period's length is measured while the core runs (`BUSY`). Across `wfi` QEMU 7.2 does not
/// keep the two timers in step under `-icount sleep=off` (its jump over idle time advances the
/// APB timer by two periods per sleep), and under `sleep=on` idle time follows the host's clock,
/// so the timer's view of the sleeping loop (`PACE timer_ticks`) is printed, not asserted.
#[test]
fn board_clock_keeps_time_across_reloads_and_the_loop_paces_at_1_khz() {
    let elf = build("qemu", &[]).expect("images build").with_file_name("board-check");
    let (stdout, code) = qemu("mps2-an386", &elf);
    assert_eq!(code, 0, "{stdout}");
    let lines = |tag: &str| -> Vec<&str> { stdout.lines().filter(|l| l.starts_with(tag)).collect() };
    let field = |line: &str, key: &str| -> i64 {
        line.split(' ')
            .find_map(|kv| kv.strip_prefix(&format!("{key}=")))
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("no {key} in `{line}`"))
    };
    println!("{stdout}");

    // 10,000 instructions are 10 us under -icount shift=0: the timer runs at 25 MHz.
    let timer_hz = field(lines("CAL ")[0], "timer_ticks") as f64 * 1e5;
    assert!((timer_hz - 25e6).abs() < 0.01 * 25e6, "APB timer at {timer_hz} Hz");
    // Ten SysTick periods are 250,000 ticks of both the extended clock and the timer: 1 ms each.
    let busy = lines("BUSY ")[0];
    let (clock, timer) = (field(busy, "clock_ticks"), field(busy, "timer_ticks"));
    assert!((clock - 250_000).abs() <= 2 && (timer - 250_000).abs() <= 2, "{busy}");

    let pace = lines("PACE ")[0];
    assert_eq!(field(pace, "ticks"), 1000, "{pace}");
    // One tick per period: the span runs from one boundary to the one after the last tick.
    assert_eq!(field(pace, "periods"), 1001, "{pace}");
    for zero in ["missed", "sensor_fault", "overrun"] {
        assert_eq!(field(pace, zero), 0, "{zero}: {pace}");
    }
    assert!(field(pace, "task") > 100 && field(pace, "interventions") > 100, "{pace}");

    let straddles = lines("STRADDLE ");
    assert_eq!(straddles.len(), 5, "{stdout}");
    for l in straddles {
        assert_eq!(field(l, "crossed"), 1, "the decision did not straddle a reload: {l}");
        assert!(!l.contains(" status=O"), "a straddling decision counted as an overrun: {l}");
        let excess = field(l, "elapsed") - field(l, "baseline");
        // The SysTick interrupt taken inside the decision costs a few ticks.
        assert!((-2..=8).contains(&excess), "straddling decision timed {excess} ticks off: {l}");
        assert!(l.contains(" raw_status=O"), "the raw counter should misjudge the straddle: {l}");
    }
}

/// Cost and footprint table (printed; run with `--nocapture`).
/// QEMU models no cycles: `firmware-shield/pcprof.sh` measures the decision code's cycles per
/// instruction with the shared pcprof plugin's Cortex-M4 cost model (1.36-1.39 for the compact
/// shields); the upper bound is used here.
const CPI: f64 = 1.40;

/// The firmware's decision budget: 34,000 estimated cycles (20% of a 1 kHz tick at 168 MHz) for
/// the worst decision's `worst_instructions`.
fn assert_within_cycle_budget(worst_instructions: f64, what: &str) {
    let cycles = worst_instructions * CPI;
    assert!(cycles <= 34_000.0, "{what}: worst decision {worst_instructions:.0} instructions, {cycles:.0} cycles");
}

/// Print the cost and footprint tables; returns the worst decision's instructions.
fn print_report(elf: &Path, stdout: &str, model: &[u8], vectors: &str) -> f64 {
    let macs = Model::parse(model).unwrap().body().macs();
    // mps2-an386: SysTick at 25 MHz, -icount shift=0 runs one instruction per ns: 40 per tick.
    let insn_per_tick = 40.0;
    let worst = summary(stdout, "worst_safety_ticks") as f64 * insn_per_tick;
    let worst_task = summary(stdout, "worst_task_ticks") as f64 * insn_per_tick;
    println!("\nPIL cost (mps2-an386, exported shield, {macs} MACs worst case):");
    println!("| decision | instructions (SysTick, +-40) | instructions per MAC |");
    println!("|---|---|---|");
    let rule = Model::parse(model).unwrap().spec().rule;
    println!(
        "| intervention, rule {rule:?}: every critic evaluation + safety policy (worst) | {worst:.0} | {:.2} |",
        worst / macs as f64
    );
    println!("| critic only, task action kept (worst) | {worst_task:.0} | - |");
    for (what, insn) in [("worst decision", worst), ("critic only", worst_task)] {
        let cycles = insn * CPI;
        println!(
            "| est. Cortex-M4 cycles, {what} (CPI {CPI}) | {cycles:.0} ({:.1} us at 168 MHz) | - |",
            cycles / 168.0
        );
    }
    if let Some(sizes) = section_sizes(elf) {
        let get = |name: &str| sizes.iter().find(|(n, _)| n == name).map_or(0, |(_, s)| *s);
        let flash = get(".vector_table") + get(".text") + get(".rodata") + get(".data");
        let spec = *Model::parse(model).unwrap().spec();
        let inputs = vectors.lines().count() * 4 * (spec.obs_len() + spec.act_len());
        println!("\nFootprint (arm-none-eabi-size):");
        println!("| item | bytes |\n|---|---|");
        println!("| flash total (vectors + text + rodata + data) | {flash} |");
        println!("| of which the model file (weights and all) | {} |", model.len());
        println!("| of which the recorded test inputs | {inputs} |");
        println!("| flash without model and inputs | {} |", flash - model.len() - inputs);
        println!("| .text (code) | {} |", get(".text"));
        println!("| static RAM (.data + .bss, incl. the results buffer) | {} |", get(".data") + get(".bss"));
        println!("| stack: one decision | {} |", summary(stdout, "decision_stack_bytes"));
        println!("| stack: whole image (boot, main frame) | {} |", summary(stdout, "boot_stack_bytes"));
        println!("| heap | 0 (no allocator) |");
    }
    // The deployable image without the harness (same build, `src/bin/shield-min.rs`).
    if let Some(sizes) = section_sizes(&elf.with_file_name("shield-min")) {
        let get = |name: &str| sizes.iter().find(|(n, _)| n == name).map_or(0, |(_, s)| *s);
        println!("| shield-min (deployable image, no harness): .text (code) | {} |", get(".text"));
        println!(
            "| shield-min: flash without the model (vectors + text + rodata - model) | {} |",
            get(".vector_table") + get(".text") + get(".rodata") - model.len()
        );
    }
    worst
}

fn section_sizes(elf: &Path) -> Option<Vec<(String, usize)>> {
    let out = Command::new("arm-none-eabi-size").arg("-A").arg(elf).output().ok()?;
    let text = String::from_utf8(out.stdout).ok()?;
    Some(
        text.lines()
            .filter_map(|l| {
                let mut f = l.split_whitespace();
                Some((f.next()?.to_string(), f.next()?.parse().ok()?))
            })
            .collect(),
    )
}
