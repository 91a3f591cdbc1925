//! # host-trainer: learning the AdvEx-RL agents on the host
//!
//! This crate trains, for each environment of `sim`, the agents of the paper: the two SAC agents
//! (spec sections 2 and 3), the **task policy** on the task reward and the **adversary** on the
//! constraint-violation signal `adv_reward`, whose twin critic becomes the shield; then the
//! **safety policy** (Eq. 10/11 with the rollout mechanism, spec section 4). It chooses the
//! shield threshold by a sweep and exports the shield to `shared-model`'s fixed-point contract,
//! as the paper-size networks or distilled into a compact shield that fits a Cortex-M4 tick.
//! `eval` runs the paper's perturbation sweeps, `explain` draws the paper's safety-CAPS graphs, and
//! `pipeline` chains everything into a report.
//! The paper's six constrained baselines (Recovery RL's) train on the same SAC core and loop
//! (`train --algo`) and are evaluated in the same sweeps (`eval --baselines`). The same protocol,
//! without the baselines, runs in any Gymnasium environment through `sim`'s bridge
//! (`--env gym:ENV_ID`: [`agents::gym`], [`shield::sensitivity_gym`], [`shield::export_gym`],
//! [`experiments::eval_gym`], [`experiments::pipeline::gym`]).
//!
//! The modules, by job:
//!
//! * [`config`]: every hyper-parameter, with the reference's per-environment values (the ones the
//!   released models were trained with) as defaults, TOML files and `key=value` overrides.
//! * [`rl`]: the learning core: MLPs and the squashed Gaussian actor ([`rl::nets`]), Adam over
//!   plain buffers ([`rl::adam`]), one SAC update ([`rl::sac`]) and its passes written out
//!   ([`rl::fused`], tested against candle's autograd), the replay buffer ([`rl::replay`]).
//! * [`run`]: what every training run shares: seeded random streams, the run directory with its
//!   checkpoints and metrics, and the one loop skeleton with exact resume, evaluation, the best
//!   model, progress and checkpoints ([`run::episodes`]).
//! * [`agents`]: what is trained, each an episode on that skeleton: the task policy and the
//!   adversary ([`agents::train`]), the safety policy ([`agents::safety`]), the paper's six
//!   constrained baselines ([`agents::baselines`], hooks into the task loop), and what the
//!   trainers do differently in a bridged Gymnasium environment ([`agents::gym`]).
//! * [`shield`]: candle networks to `shared-model` float networks and each environment's shield
//!   interface; the threshold sweep ([`shield::sensitivity`]); distillation, quantisation and the
//!   fidelity report ([`shield::export`]).
//! * [`experiments`]: seeded scenarios ([`experiments::scenario`]), the paper's perturbation
//!   sweeps ([`experiments::eval`]), safety-CAPS graphs of when and why the shield acts
//!   ([`experiments::explain`]), the main job ([`experiments::pipeline`]: its stages, run in
//!   this process or as tasks on a Ray cluster, [`experiments::pipeline::ray`]), closed-loop
//!   processor in the loop ([`experiments::pil`]), plots, benchmarks and the provenance line of
//!   every report.
//!
//! The command line (`src/main.rs`) only parses arguments and calls these.
//!
//! Every shield decision on the host, float or fixed point, is taken by `shared-model`'s
//! `FloatShield` / `FixedShield`: the rule exists once.
//!
//! ## Invariants
//!
//! * Every random number (initial weights, exploration noise, replay sampling, episode starts)
//!   comes from seeded ChaCha streams of this crate; candle's own RNG, which cannot be seeded, is
//!   never used. A run is a pure function of its configuration, whatever the thread count
//!   (`--threads`, [`parallel`]; candle's own per-op threads stay off, `RAYON_NUM_THREADS=1`).
//! * A run directory is always loadable: checkpoints are written to a temporary directory and
//!   renamed into place.
//!
//! ## Deviations from the reference
//!
//! Every deliberate deviation (summed log-probabilities, absorbing violations for the task
//! role, exploring starts, the adversary's entropy-free critic, the safety policy's input
//! normalisation and action scale, the threshold chosen by a sweep, the quick budget) is listed
//! once, with its reason, in `docs/deviations.md`; the code that implements each says so where it
//! lives.

pub mod agents;
pub mod config;
pub mod experiments;
pub mod parallel;
pub mod rl;
pub mod run;
pub mod shield;

/// Keep freed memory in the heap instead of returning it to the kernel.
///
/// candle allocates a fresh buffer for every op and frees it soon after. With glibc's defaults
/// the larger ones are mmapped and unmapped each time, and the heap is trimmed eagerly, so every
/// update faults in (and the kernel zeroes) hundreds of megabytes: the candle probe counted ~860k
/// minor faults per 200 updates. Measured here, this does as well as mimalloc with eager commit.
/// Called once by [`run::episodes::run`] and by the binary; harmless to call again. glibc only:
/// elsewhere (musl, macOS, Windows) it does nothing.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    static ONCE: std::sync::Once = std::sync::Once::new();
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    ONCE.call_once(|| {
        // SAFETY: mallopt only changes allocator thresholds; it is thread-safe in glibc.
        #[allow(unsafe_code)]
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
            libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
            libc::mallopt(libc::M_TOP_PAD, 256 << 20);
        }
    });
}

/// Everything that can go wrong in the trainer.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A tensor operation failed (shape bugs, I/O of safetensors).
    #[error("tensor error: {0}")]
    Candle(#[from] candle_core::Error),
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory.
        path: std::path::PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A configuration or a command-line value is malformed, out of range or names an unknown
    /// key.
    #[error("configuration error: {0}")]
    Config(String),
    /// `shared-model` refused a model file or an exported shield.
    #[error("{context}: shared-model refused the model: {source}")]
    Model {
        /// The file, or what was being built.
        context: String,
        /// Why.
        source: shared_model::Error,
    },
    /// A file this crate reads (JSON or TOML: a run's records, a configuration) does not parse.
    #[error("{}: {reason}", path.display())]
    Parse {
        /// The file.
        path: std::path::PathBuf,
        /// The parser's message.
        reason: String,
    },
    /// A bug in this crate: a worker thread panicked, a value it built does not serialise.
    #[error("internal error: {0}")]
    Internal(String),
    /// A run directory is missing pieces or inconsistent.
    #[error("run directory {path}: {reason}")]
    RunDir {
        /// The run directory.
        path: std::path::PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The simulator refused a parameter, or a bridged environment's child failed.
    #[error(transparent)]
    Sim(#[from] sim::Error),
    /// A training episode failed (a bridged environment's child died, hung or misbehaved, say).
    /// The run directory keeps its checkpoints: `--resume` continues from the newest one exactly
    /// as the uninterrupted run would have.
    #[error("{}: training stopped in episode {episode} ({}): {source}", run.display(), resume_hint(*last_checkpoint))]
    Interrupted {
        /// The run directory.
        run: std::path::PathBuf,
        /// The episode that failed (0-based).
        episode: usize,
        /// Episodes completed at the newest checkpoint, if one was written.
        last_checkpoint: Option<usize>,
        /// Why.
        source: Box<Error>,
    },
    /// An external program this crate runs (Graphviz's `dot`, the Ray executor's driver) is
    /// missing or failed, or a pipeline stage it ran on Ray failed.
    #[error("{tool}: {reason}")]
    Tool {
        /// The program.
        tool: String,
        /// What went wrong, and what to do about it.
        reason: String,
    },
    /// The processor-in-the-loop link failed: the firmware crashed, hung, answered wrongly or
    /// runs another model.
    #[error("processor in the loop ({}): {reason}", firmware.display())]
    Pil {
        /// The firmware image.
        firmware: std::path::PathBuf,
        /// What went wrong, and at which step.
        reason: String,
    },
}

impl Error {
    /// Attach a path to an I/O error.
    pub fn io(path: impl Into<std::path::PathBuf>) -> impl FnOnce(std::io::Error) -> Self {
        let path = path.into();
        move |source| Error::Io { path, source }
    }
}

fn resume_hint(last_checkpoint: Option<usize>) -> String {
    match last_checkpoint {
        Some(n) => format!("`--resume` continues from the checkpoint after episode {n}"),
        None => "no checkpoint was written yet: start the run afresh".into(),
    }
}

/// The crate's result type.
pub type Result<T> = std::result::Result<T, Error>;
