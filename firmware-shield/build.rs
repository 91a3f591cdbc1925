//! Build script of the PIL image (only with the `qemu` feature; the library needs nothing).
//!
//! * Embeds the shield model (`SHIELD_MODEL`, default: the trained Navigation 2 compact shield
//!   in `models/`, exported by `host-trainer export`) after validating it with `shared-model`
//!   itself, and the recorded inputs (`SHIELD_INPUTS`, default: the inputs that export recorded;
//!   one input per line, its first `obs_dim + act_dim` columns the observation and proposed
//!   action bits).
//! * Picks the board's memory map and refuses, with a message, a model that does not fit it.
//! * Passes `-Tlink.x` to binaries only (a `RUSTFLAGS` variable would otherwise drop it).

use std::env;
use std::fmt::Write as _;
use std::fs;
use std::path::PathBuf;

struct Board {
    name: &'static str,
    memory: &'static str,
    flash: usize,
    ram: usize,
    /// SysTick clock (the processor clock as QEMU models the board).
    systick_hz: u32,
}

const MPS2_AN386: Board =
    Board { name: "mps2-an386", memory: "boards/mps2-an386.x", flash: 4 << 20, ram: 4 << 20, systick_hz: 25_000_000 };
const STM32F405: Board = Board {
    name: "STM32F405 (netduinoplus2)",
    memory: "boards/stm32f405.x",
    flash: 1 << 20,
    ram: 128 << 10,
    systick_hz: 168_000_000,
};

/// Flash kept for code and constants besides the model, and RAM for stack and statics.
const CODE_RESERVE: usize = 64 << 10;
const RAM_RESERVE: usize = 16 << 10;

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-changed=boards");
    println!("cargo:rerun-if-env-changed=SHIELD_MODEL");
    println!("cargo:rerun-if-env-changed=SHIELD_INPUTS");
    if env::var_os("CARGO_FEATURE_QEMU").is_none() {
        return;
    }
    let manifest = PathBuf::from(env::var("CARGO_MANIFEST_DIR").expect("cargo sets CARGO_MANIFEST_DIR"));
    let out = PathBuf::from(env::var("OUT_DIR").expect("cargo sets OUT_DIR"));
    // The default: the trained Navigation 2 compact shield and the inputs its export recorded.
    let models = manifest.join("models");
    let model_path = env::var_os("SHIELD_MODEL").map_or(models.join("nav2-compact.bin"), PathBuf::from);
    let inputs_path = env::var_os("SHIELD_INPUTS").map_or(models.join("nav2-compact.vectors.txt"), PathBuf::from);
    println!("cargo:rerun-if-changed={}", model_path.display());
    println!("cargo:rerun-if-changed={}", inputs_path.display());

    let board = if env::var_os("CARGO_FEATURE_BOARD_STM32F405").is_some() { STM32F405 } else { MPS2_AN386 };
    let model =
        fs::read(&model_path).unwrap_or_else(|e| panic!("cannot read the shield model {}: {e}", model_path.display()));
    let parsed = shared_model::Model::parse(&model)
        .unwrap_or_else(|e| panic!("the shield model {} is not valid: {e}", model_path.display()));
    // The record an image that trusts this build's validation boots with (`shield-min`).
    let validated = shared_model::Validated::check(&model)
        .unwrap_or_else(|e| panic!("the shield model {} is not valid: {e}", model_path.display()));
    let width = parsed.body().max_width();
    let macs = parsed.body().macs();
    if model.len() + CODE_RESERVE > board.flash {
        panic!(
            "\n\nthe shield model {} ({} bytes, {macs} MACs per decision) does not fit the {}'s {} KiB of flash \
             (with {} KiB kept for code). Export the compact shield, or build for a larger part.\n",
            model_path.display(),
            model.len(),
            board.name,
            board.flash >> 10,
            CODE_RESERVE >> 10
        );
    }
    // The scratch (`shared_model::fixed::Scratch`): 32 i64 accumulators, two i16 rows of the
    // widest layer, and the quantised input as i32 and as i16.
    let scratch = 256 + 10 * width;
    if scratch + RAM_RESERVE > board.ram {
        panic!("\n\nthe shield's scratch ({scratch} bytes for width {width}) does not fit the {}'s RAM\n", board.name);
    }
    fs::write(out.join("model.bin"), &model).expect("write model.bin");

    let text =
        fs::read_to_string(&inputs_path).unwrap_or_else(|e| panic!("cannot read {}: {e}", inputs_path.display()));
    let (obs_dim, act_dim) = (parsed.spec().obs_len(), parsed.spec().act_len());
    let columns = obs_dim + act_dim;
    let mut inputs = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let fields: Vec<&str> = line.split_whitespace().collect();
        assert!(
            fields.len() >= columns,
            "{} line {}: expected at least {columns} hex fields (the model's {obs_dim} observations and {act_dim} \
             actions)",
            inputs_path.display(),
            i + 1
        );
        for f in &fields[..columns] {
            let bits = u32::from_str_radix(f, 16)
                .unwrap_or_else(|_| panic!("{} line {}: `{f}` is not hex", inputs_path.display(), i + 1));
            inputs.extend_from_slice(&bits.to_le_bytes());
        }
    }
    fs::write(out.join("inputs.bin"), &inputs).expect("write inputs.bin");

    let mut info = String::new();
    writeln!(info, "/// Scratch width: the widest layer of the embedded model.").unwrap();
    writeln!(info, "pub const WIDTH: usize = {width};").unwrap();
    writeln!(info, "/// Observation values the model takes.").unwrap();
    writeln!(info, "pub const OBS_DIM: usize = {obs_dim};").unwrap();
    writeln!(info, "/// Action values the model takes and returns.").unwrap();
    writeln!(info, "pub const ACT_DIM: usize = {act_dim};").unwrap();
    writeln!(info, "/// Worst-case multiply-accumulates per decision.").unwrap();
    writeln!(info, "pub const MACS: usize = {macs};").unwrap();
    writeln!(info, "/// Bytes of the embedded model (the weights and everything else in the file).").unwrap();
    writeln!(info, "pub const MODEL_BYTES: usize = {};", model.len()).unwrap();
    writeln!(info, "/// CRC-32 of the embedded model, which this build validated in full.").unwrap();
    writeln!(info, "pub const MODEL_CRC: u32 = {:#010x};", validated.crc()).unwrap();
    writeln!(info, "/// Board the image is linked for.").unwrap();
    writeln!(info, "pub const BOARD: &str = {:?};", board.name).unwrap();
    writeln!(info, "/// SysTick clock of the board.").unwrap();
    writeln!(info, "pub const SYSTICK_HZ: u32 = {};", board.systick_hz).unwrap();
    fs::write(out.join("model_info.rs"), info).expect("write model_info.rs");

    fs::copy(manifest.join(board.memory), out.join("memory.x")).expect("copy memory.x");
    println!("cargo:rustc-link-search={}", out.display());
    println!("cargo:rustc-link-arg-bins=-Tlink.x");
}
