//! The environment bridge: a Gymnasium environment (Safety-Gymnasium's among them) in a child
//! Python process, driven over the child's stdin and stdout.
//!
//! The child runs `server.py` (compiled into this crate and handed to Python with `-c`), which
//! makes the environment, calls `reset()` once (Safety-Gymnasium's Car environments answer the
//! first seeded reset after `make()` differently from every later one), and then serves
//! `reset(seed)` and `step(action)` requests until its stdin closes.
//!
//! **Framing** (little-endian, one frame per request and per answer):
//!
//! * requests: `R`, `u64` seed; `S`, `u32` n, n `f64` (the action); `C` (snapshot the
//!   environment's whole state); `B`, `u32` snapshot (go back to it); `F` (forget every
//!   snapshot); `Q` (quit);
//! * answers, each starting with the byte `G`:
//!   * `H`, `u32` observation size, `u32` action size, the action bounds (low, then high, `f64`
//!     each): once, at start;
//!   * `O`, `u32` n, n `f64` (the observation), `f64` reward, `f64` cost, `u8` terminated, `u8`
//!     truncated, `u8` goal: after every reset and step (reward, cost and the flags 0 after a
//!     reset);
//!   * `K`, `u32`: the new snapshot's number (after `C`), the snapshots forgotten (after `F`);
//!   * `E`, `u32` length, that many bytes of UTF-8: the environment's error.
//!
//! A restored snapshot (`B`) answers with the observation it was taken at, and the environment
//! continues from it bit for bit as it did when the snapshot was taken (MuJoCo environments keep
//! their simulation state fields, anything else is deep-copied: `server.py` says how).
//!
//! The cost is the step's cost of Safety-Gymnasium's six-value `step`, else `info["cost"]`, else 0.
//! The goal flag is `info["goal_met"]` (Safety-Gymnasium: the goal was reached this step, and a new
//! one drawn), else `info["is_success"]` (Gymnasium-Robotics' convention), else 0.
//!
//! **Invariants.** Every answer is checked before it is used: the frame's marker and kind, the
//! observation's size against the one announced, and every number finite. A child that dies,
//! closes its pipe, sends a malformed frame, a wrong shape or a non-finite number, or does not
//! answer within the time-out gives a [`crate::Error::Bridge`] naming the environment and the
//! reset or step; the bridge never waits without a time-out and never hands on a value it has not
//! checked. The child's stderr (everything it prints: the server moves Python's stdout there) is
//! kept, its last lines going into the error.
//!
//! **What it does not do**: it does not install Python or Gymnasium (`scripts/python-env.sh`
//! does), and it does not retry: a failed child is gone, and the caller decides.

use std::collections::VecDeque;
use std::io::{BufReader, Read, Write};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc::{Receiver, RecvTimeoutError, channel};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use crate::Error;

pub mod episode;

pub use episode::{
    GymEpisodeConfig, GymEpisodeMetrics, GymEpisodeRecord, GymSummary, gym_episode_metrics, run_gym_episode,
};

/// The server program the child runs.
const SERVER: &str = include_str!("server.py");

/// The last lines of the child's stderr that are kept for error messages.
const STDERR_LINES: usize = 20;

/// Where in the bridge's life a failure happened.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BridgeAt {
    /// Starting the child, making the environment, its first answer.
    Start,
    /// A seeded reset.
    Reset {
        /// The seed.
        seed: u64,
    },
    /// A step of the current episode (0 is the first after the reset).
    Step {
        /// The step.
        step: u64,
    },
    /// Taking a snapshot at a step of the current episode.
    Snapshot {
        /// The step.
        step: u64,
    },
    /// Going back to a snapshot.
    Restore {
        /// The snapshot's number.
        snapshot: u32,
    },
    /// Forgetting the snapshots.
    Forget,
}

impl std::fmt::Display for BridgeAt {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            BridgeAt::Start => write!(f, "start"),
            BridgeAt::Reset { seed } => write!(f, "reset (seed {seed})"),
            BridgeAt::Step { step } => write!(f, "step {step}"),
            BridgeAt::Snapshot { step } => write!(f, "snapshot at step {step}"),
            BridgeAt::Restore { snapshot } => write!(f, "restore of snapshot {snapshot}"),
            BridgeAt::Forget => write!(f, "forgetting the snapshots"),
        }
    }
}

/// How the child is started.
#[derive(Debug, Clone, PartialEq)]
pub struct BridgeOptions {
    /// The Python interpreter that has Gymnasium.
    pub python: PathBuf,
    /// Python files imported before the environment is made (to register environments).
    pub imports: Vec<PathBuf>,
    /// The longest wait for any one answer.
    pub timeout: Duration,
    /// Keep Safety-Gymnasium's rendering assets. Without them (the default) a reset takes
    /// 0.03-0.06 s instead of 1.5-5.6 s, with the same observations, rewards and costs.
    pub render_assets: bool,
}

impl BridgeOptions {
    /// `python`, no imports, a 60-second time-out, no rendering assets.
    pub fn new(python: impl Into<PathBuf>) -> Self {
        BridgeOptions {
            python: python.into(),
            imports: Vec::new(),
            timeout: Duration::from_secs(60),
            render_assets: false,
        }
    }
}

/// The project's Python: `ADVEX_PYTHON` if set, else its environment `.venv/bin/python` (what
/// `scripts/python-env.sh` creates) if it exists here, else `python3`. The bridge's and the
/// pipeline's Ray executor's default.
pub fn default_python() -> PathBuf {
    if let Some(p) = std::env::var_os("ADVEX_PYTHON") {
        return PathBuf::from(p);
    }
    let venv = PathBuf::from(".venv/bin/python");
    if venv.exists() { venv } else { PathBuf::from("python3") }
}

/// The environment's shapes, as the child announced them.
#[derive(Debug, Clone, PartialEq)]
pub struct GymSpec {
    /// Observation size (the flattened observation).
    pub obs_dim: usize,
    /// Lowest value of each action component.
    pub action_low: Vec<f64>,
    /// Highest value of each action component.
    pub action_high: Vec<f64>,
}

/// One answer of the environment.
#[derive(Debug, Clone, PartialEq)]
pub struct GymStep {
    /// The observation after the reset or step.
    pub obs: Vec<f64>,
    /// The step's reward (0 after a reset).
    pub reward: f64,
    /// The step's cost: the constraint signal (0 after a reset).
    pub cost: f64,
    /// The episode ended in a terminal state.
    pub terminated: bool,
    /// The episode was cut (time limit).
    pub truncated: bool,
    /// The task's goal was reached this step (see the module's framing).
    pub goal: bool,
}

/// A saved state of a bridged environment ([`GymEnv::snapshot`]), valid until
/// [`GymEnv::forget_snapshots`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Snapshot {
    /// The child's number for it.
    id: u32,
    /// The episode's step it was taken at.
    step: u64,
}

impl Snapshot {
    /// The episode's step it was taken at (0: right after the reset).
    pub fn step(&self) -> u64 {
        self.step
    }
}

/// A frame the reader thread took off the child's stdout.
enum Frame {
    Hello { obs_dim: usize, low: Vec<f64>, high: Vec<f64> },
    Step(GymStep),
    Kept(u32),
    Failed(String),
}

/// A Gymnasium environment in a child process.
pub struct GymEnv {
    id: String,
    /// The longest wait for an answer.
    timeout: Duration,
    child: Child,
    stdin: Option<ChildStdin>,
    frames: Receiver<Result<Frame, String>>,
    stderr: Arc<Mutex<VecDeque<String>>>,
    /// The thread that keeps the child's last stderr lines; it ends when the child's stderr closes.
    stderr_reader: std::thread::JoinHandle<()>,
    spec: GymSpec,
    /// Steps since the last reset (`None` before the first reset).
    step: Option<u64>,
}

impl std::fmt::Debug for GymEnv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GymEnv").field("id", &self.id).field("spec", &self.spec).finish_non_exhaustive()
    }
}

fn read_exact<const N: usize>(r: &mut impl Read) -> std::io::Result<[u8; N]> {
    let mut buf = [0u8; N];
    r.read_exact(&mut buf)?;
    Ok(buf)
}

fn read_u32(r: &mut impl Read) -> std::io::Result<u32> {
    read_exact::<4>(r).map(u32::from_le_bytes)
}

fn read_f64s(r: &mut impl Read, n: usize) -> std::io::Result<Vec<f64>> {
    (0..n).map(|_| read_exact::<8>(r).map(f64::from_le_bytes)).collect()
}

/// Sizes beyond this in a frame are a malformed frame, not an allocation.
const MAX_FRAME_VALUES: u32 = 1 << 20;

fn count(r: &mut impl Read) -> Result<usize, String> {
    let n = read_u32(r).map_err(|e| format!("reading its answer: {e}"))?;
    if n > MAX_FRAME_VALUES {
        return Err(format!("a malformed frame (a length of {n})"));
    }
    Ok(n as usize)
}

fn read_frame(r: &mut impl Read) -> Result<Option<Frame>, String> {
    let io = |e: std::io::Error| format!("reading its answer: {e}");
    let mut marker = [0u8; 1];
    match r.read(&mut marker) {
        Ok(0) => return Ok(None),
        Ok(_) => {}
        Err(e) => return Err(io(e)),
    }
    if marker[0] != b'G' {
        return Err(format!("a malformed frame (marker byte {:#04x}, expected 'G')", marker[0]));
    }
    let [kind] = read_exact::<1>(r).map_err(io)?;
    let frame = match kind {
        b'H' => {
            let obs_dim = count(r)?;
            let act_dim = count(r)?;
            let low = read_f64s(r, act_dim).map_err(io)?;
            let high = read_f64s(r, act_dim).map_err(io)?;
            Frame::Hello { obs_dim, low, high }
        }
        b'O' => {
            let n = count(r)?;
            let obs = read_f64s(r, n).map_err(io)?;
            let [reward, cost] = <[f64; 2]>::try_from(read_f64s(r, 2).map_err(io)?).map_err(|_| "short frame")?;
            let [terminated, truncated, goal] = read_exact::<3>(r).map_err(io)?;
            Frame::Step(GymStep {
                obs,
                reward,
                cost,
                terminated: terminated != 0,
                truncated: truncated != 0,
                goal: goal != 0,
            })
        }
        b'K' => Frame::Kept(read_u32(r).map_err(io)?),
        b'E' => {
            let n = count(r)?;
            let mut text = vec![0u8; n];
            r.read_exact(&mut text).map_err(io)?;
            Frame::Failed(String::from_utf8_lossy(&text).into_owned())
        }
        other => return Err(format!("a malformed frame (kind byte {other:#04x})")),
    };
    Ok(Some(frame))
}

impl GymEnv {
    /// Start the child and make environment `id` (a Gymnasium id, e.g. `SafetyCarGoal1-v0`).
    pub fn spawn(id: &str, options: &BridgeOptions) -> Result<GymEnv, Error> {
        let fail = |reason: String| Error::Bridge { env: id.to_string(), at: BridgeAt::Start, reason };
        let mut cmd = Command::new(&options.python);
        cmd.arg("-u").arg("-c").arg(SERVER).arg(id);
        for import in &options.imports {
            cmd.arg("--import").arg(import);
        }
        if options.render_assets {
            cmd.arg("--render-assets");
        }
        let mut child = cmd
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| fail(format!("cannot run {}: {e}", options.python.display())))?;
        let (stdout, stderr) = match (child.stdout.take(), child.stderr.take()) {
            (Some(out), Some(err)) => (out, err),
            _ => return Err(fail("the child's pipes were not opened".into())),
        };
        let kept = Arc::new(Mutex::new(VecDeque::new()));
        let sink = Arc::clone(&kept);
        let stderr_reader = std::thread::spawn(move || {
            let mut lines = String::new();
            let mut reader = BufReader::new(stderr);
            loop {
                lines.clear();
                match std::io::BufRead::read_line(&mut reader, &mut lines) {
                    Ok(0) | Err(_) => break,
                    Ok(_) => {
                        if let Ok(mut kept) = sink.lock() {
                            if kept.len() == STDERR_LINES {
                                kept.pop_front();
                            }
                            kept.push_back(lines.trim_end().to_string());
                        }
                    }
                }
            }
        });
        let (sender, frames) = channel();
        std::thread::spawn(move || {
            let mut reader = BufReader::new(stdout);
            loop {
                match read_frame(&mut reader) {
                    Ok(Some(frame)) => {
                        if sender.send(Ok(frame)).is_err() {
                            break;
                        }
                    }
                    Ok(None) => break,
                    Err(e) => {
                        let _ = sender.send(Err(e));
                        break;
                    }
                }
            }
        });
        let stdin = child.stdin.take();
        let mut env = GymEnv {
            id: id.to_string(),
            timeout: options.timeout,
            child,
            stdin,
            frames,
            stderr: kept,
            stderr_reader,
            spec: GymSpec { obs_dim: 0, action_low: Vec::new(), action_high: Vec::new() },
            step: None,
        };
        match env.answer(BridgeAt::Start)? {
            Frame::Hello { obs_dim, low, high } => {
                if obs_dim == 0 || low.is_empty() || low.iter().chain(&high).any(|v| v.is_nan()) {
                    return Err(env.fail(
                        BridgeAt::Start,
                        format!("announced unusable shapes: obs {obs_dim}, action bounds {low:?} to {high:?}"),
                    ));
                }
                env.spec = GymSpec { obs_dim, action_low: low, action_high: high };
                Ok(env)
            }
            _ => Err(env.fail(BridgeAt::Start, "answered before announcing its shapes".into())),
        }
    }

    /// The environment's id.
    pub fn id(&self) -> &str {
        &self.id
    }

    /// Its shapes.
    pub fn spec(&self) -> &GymSpec {
        &self.spec
    }

    /// Start an episode: `reset(seed=seed)`; the first observation.
    pub fn reset(&mut self, seed: u64) -> Result<Vec<f64>, Error> {
        let at = BridgeAt::Reset { seed };
        let mut request = vec![b'R'];
        request.extend(seed.to_le_bytes());
        self.send(at, &request)?;
        let answer = self.step_answer(at)?;
        self.step = Some(0);
        Ok(answer.obs)
    }

    /// One step with `action` (one value per action component, finite).
    pub fn step(&mut self, action: &[f64]) -> Result<GymStep, Error> {
        let step = self.started(|step| BridgeAt::Step { step })?;
        let at = BridgeAt::Step { step };
        if action.len() != self.spec.action_low.len() || action.iter().any(|a| !a.is_finite()) {
            return Err(Error::Bridge {
                env: self.id.clone(),
                at,
                reason: format!("an action of {} finite values expected, got {action:?}", self.spec.action_low.len()),
            });
        }
        let mut request = vec![b'S'];
        request.extend((action.len() as u32).to_le_bytes());
        for a in action {
            request.extend(a.to_le_bytes());
        }
        self.send(at, &request)?;
        let answer = self.step_answer(at)?;
        self.step = Some(step + 1);
        Ok(answer)
    }

    /// Save the environment's whole state (after a reset or a step), to go back to with
    /// [`Self::restore`].
    pub fn snapshot(&mut self) -> Result<Snapshot, Error> {
        let step = self.started(|step| BridgeAt::Snapshot { step })?;
        let at = BridgeAt::Snapshot { step };
        self.send(at, b"C")?;
        match self.answer(at)? {
            Frame::Kept(id) => Ok(Snapshot { id, step }),
            _ => Err(self.fail(at, "answered a snapshot request with something else".into())),
        }
    }

    /// Go back to `snapshot`: the observation it was taken at. The environment then continues
    /// exactly as it did from there; the snapshot stays, to go back to again.
    pub fn restore(&mut self, snapshot: &Snapshot) -> Result<Vec<f64>, Error> {
        let at = BridgeAt::Restore { snapshot: snapshot.id };
        let mut request = vec![b'B'];
        request.extend(snapshot.id.to_le_bytes());
        self.send(at, &request)?;
        let answer = self.step_answer(at)?;
        self.step = Some(snapshot.step);
        Ok(answer.obs)
    }

    /// Forget every snapshot (they hold memory in the child).
    pub fn forget_snapshots(&mut self) -> Result<(), Error> {
        let at = BridgeAt::Forget;
        self.send(at, b"F")?;
        match self.answer(at)? {
            Frame::Kept(_) => Ok(()),
            _ => Err(self.fail(at, "answered a request to forget its snapshots with something else".into())),
        }
    }

    /// The current step, or the error for a request before the first reset.
    fn started(&self, at: impl Fn(u64) -> BridgeAt) -> Result<u64, Error> {
        self.step.ok_or_else(|| Error::Bridge {
            env: self.id.clone(),
            at: at(0),
            reason: "a request before the first reset".into(),
        })
    }

    fn send(&mut self, at: BridgeAt, request: &[u8]) -> Result<(), Error> {
        let written = match self.stdin.as_mut() {
            Some(stdin) => stdin.write_all(request).and_then(|()| stdin.flush()),
            None => Err(std::io::Error::new(std::io::ErrorKind::BrokenPipe, "the pipe is closed")),
        };
        written.map_err(|e| self.fail(at, format!("cannot send the request: {e}")))
    }

    /// An observation answer, checked: its size and every number.
    fn step_answer(&mut self, at: BridgeAt) -> Result<GymStep, Error> {
        let answer = match self.answer(at)? {
            Frame::Step(step) => step,
            _ => return Err(self.fail(at, "answered with something other than an observation".into())),
        };
        if answer.obs.len() != self.spec.obs_dim {
            let reason = format!("an observation of {} values, announced {}", answer.obs.len(), self.spec.obs_dim);
            return Err(self.fail(at, reason));
        }
        if let Some(k) = answer.obs.iter().position(|v| !v.is_finite()) {
            return Err(self.fail(at, format!("observation value {k} is {}", answer.obs[k])));
        }
        if !answer.reward.is_finite() || !answer.cost.is_finite() {
            return Err(self.fail(at, format!("reward {} and cost {}", answer.reward, answer.cost)));
        }
        Ok(answer)
    }

    fn answer(&mut self, at: BridgeAt) -> Result<Frame, Error> {
        match self.frames.recv_timeout(self.timeout) {
            Ok(Ok(Frame::Failed(message))) => Err(self.fail(at, format!("the environment raised: {message}"))),
            Ok(Ok(frame)) => Ok(frame),
            Ok(Err(malformed)) => Err(self.fail(at, malformed)),
            Err(RecvTimeoutError::Timeout) => {
                let _ = self.child.kill();
                Err(self
                    .fail(at, format!("no answer within {:.1} s (the child was stopped)", self.timeout.as_secs_f64())))
            }
            Err(RecvTimeoutError::Disconnected) => {
                let status = self.child.wait().map_or_else(|e| format!("unknown ({e})"), |s| s.to_string());
                Err(self.fail(at, format!("its process ended ({status}) without an answer")))
            }
        }
    }

    /// The error for `reason`, with the child's last messages; the child is stopped (a failed
    /// bridge is not used again).
    fn fail(&mut self, at: BridgeAt, reason: String) -> Error {
        self.stdin = None;
        let _ = self.child.kill();
        let _ = self.child.wait();
        // The child is gone, so its stderr closes and the reader ends once it has the last lines
        // (bounded: a grandchild could keep the pipe open).
        for _ in 0..100 {
            if self.stderr_reader.is_finished() {
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        let tail = self.stderr.lock().map(|k| k.iter().cloned().collect::<Vec<_>>().join("\n")).unwrap_or_default();
        let reason = if tail.is_empty() { reason } else { format!("{reason}; its last messages:\n{tail}") };
        Error::Bridge { env: self.id.clone(), at, reason }
    }
}

impl Drop for GymEnv {
    fn drop(&mut self) {
        if let Some(mut stdin) = self.stdin.take() {
            let _ = stdin.write_all(b"Q");
        }
        // Give the child a moment to leave on its own, then make sure it is gone.
        for _ in 0..20 {
            if matches!(self.child.try_wait(), Ok(Some(_))) {
                return;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
