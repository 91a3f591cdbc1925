//! Closed-loop processor in the loop: the firmware, running in QEMU, is the simulator's shield.
//!
//! [`PilLink`] starts `qemu-system-arm` with the `shield-link` image, its UART on QEMU's standard
//! input and output, and speaks `firmware_shield::link` with it: one framed, checksummed request
//! per step, one answer. It refuses an image whose model is not the host's (the checksum in the
//! firmware's `Ready`), and turns every failure into an [`Error::Pil`] that names the step: no
//! answer within the time-out (the child is killed, never waited on forever), a corrupt frame
//! from the firmware, an answer to another step, a link fault the firmware reported, QEMU
//! exiting. [`PilShield`] puts the link behind `sim`'s `Shield` seam, so episodes run exactly as
//! with the host's fixed-point shield, and [`compare`] runs both on the same seeded episodes.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::Arc;
use std::sync::mpsc::{Receiver, RecvTimeoutError, channel};
use std::time::{Duration, Instant};

use firmware_shield::link::{self, FrameReader, LINK_FAULT, LinkDecision, LinkError, MAX_FRAME, ToFirmware, ToHost};
use shared_model::{FixedShield, Model};
use sim::Action;
use sim::runner::{EpisodeRecord, Shield, ShieldDecision};

use crate::experiments::scenario::{AttackKind, Scenario, run_scenario};
use crate::rl::sac::Sac;
use crate::shield::MAX_WIDTH;
use crate::{Error, Result};

/// How long the host waits for one answer before it gives up on the firmware.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(10);

/// A session with the firmware in QEMU.
pub struct PilLink {
    firmware: PathBuf,
    child: Child,
    input: ChildStdin,
    answers: Receiver<std::result::Result<ToHost, LinkError>>,
    timeout: Duration,
    seq: u32,
    model_q_frac: u8,
}

impl PilLink {
    /// Start QEMU with `firmware` and open the session; the image must embed `model` (the bytes
    /// of the model file the host evaluates).
    pub fn start(firmware: &Path, model: &[u8], timeout: Duration) -> Result<Self> {
        let parsed = Model::parse(model).map_err(|source| Error::Model { context: "the model".into(), source })?;
        let model_q_frac = parsed.q_frac();
        if !firmware.is_file() {
            return Err(Error::Pil {
                firmware: firmware.to_path_buf(),
                reason:
                    "no such image; build it with `cargo build --profile firmware -p firmware-shield --features qemu \
                         --target thumbv7em-none-eabihf` (SHIELD_MODEL=the model file)"
                        .into(),
            });
        }
        let mut child = Command::new("qemu-system-arm")
            .args(["-machine", "mps2-an386", "-cpu", "cortex-m4", "-display", "none", "-monitor", "none"])
            .args(["-serial", "stdio", "-semihosting-config", "enable=on,target=native"])
            .args(["-icount", "shift=0,align=off,sleep=off", "-kernel"])
            .arg(firmware)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .map_err(|e| Error::Pil {
                firmware: firmware.to_path_buf(),
                reason: format!(
                    "cannot start qemu-system-arm ({e}); install it with `apt-get install qemu-system-arm`"
                ),
            })?;
        let (input, mut output) = match (child.stdin.take(), child.stdout.take()) {
            (Some(i), Some(o)) => (i, o),
            _ => return Err(Error::Pil { firmware: firmware.to_path_buf(), reason: "QEMU has no stdio pipes".into() }),
        };
        let (send, answers) = channel();
        std::thread::spawn(move || {
            let mut reader = FrameReader::new();
            let mut bytes = [0u8; 256];
            while let Ok(n @ 1..) = output.read(&mut bytes) {
                for &b in &bytes[..n] {
                    if let Some(message) = reader.push::<ToHost>(b)
                        && send.send(message).is_err()
                    {
                        return;
                    }
                }
            }
        });
        let mut link = Self { firmware: firmware.to_path_buf(), child, input, answers, timeout, seq: 0, model_q_frac };
        link.send(&ToFirmware::Hello, "the greeting")?;
        match link.receive("the greeting")? {
            ToHost::Ready { model_crc, model_valid } => {
                let ours = shared_model::contract::file_checksum(model);
                if model_crc != ours {
                    return Err(link.fail(format!(
                        "the image embeds another model (checksum {model_crc:#010x}, the host's is {ours:#010x}); \
                         rebuild it with SHIELD_MODEL set to the host's model file"
                    )));
                }
                if !model_valid {
                    return Err(link.fail("the image's model failed boot validation".into()));
                }
            }
            other => return Err(link.fail(format!("expected Ready, got {other:?}"))),
        }
        Ok(link)
    }

    fn fail(&mut self, reason: String) -> Error {
        let _ = self.child.kill();
        let _ = self.child.wait();
        Error::Pil { firmware: self.firmware.clone(), reason }
    }

    fn send(&mut self, message: &ToFirmware, what: &str) -> Result<()> {
        let mut frame = [0u8; MAX_FRAME];
        let n = link::encode(message, &mut frame).map_err(|e| self.fail(format!("cannot frame {what}: {e:?}")))?;
        self.send_raw(&frame[..n], what)
    }

    /// Write bytes as they are (the tests corrupt frames this way).
    pub fn send_raw(&mut self, bytes: &[u8], what: &str) -> Result<()> {
        let written = self.input.write_all(bytes).and_then(|()| self.input.flush());
        written.map_err(|e| {
            let exited = self.exit_note();
            self.fail(format!("cannot send {what}: {e}{exited}"))
        })
    }

    fn exit_note(&mut self) -> String {
        match self.child.try_wait() {
            Ok(Some(status)) => format!(" (QEMU exited: {status})"),
            _ => String::new(),
        }
    }

    fn receive(&mut self, what: &str) -> Result<ToHost> {
        match self.answers.recv_timeout(self.timeout) {
            Ok(Ok(message)) => Ok(message),
            Ok(Err(e)) => Err(self.fail(format!("corrupt frame from the firmware for {what}: {e:?}"))),
            Err(RecvTimeoutError::Timeout) => {
                Err(self.fail(format!("no answer for {what} within {:.1} s", self.timeout.as_secs_f64())))
            }
            Err(RecvTimeoutError::Disconnected) => {
                let exited = self.exit_note();
                Err(self.fail(format!("the firmware closed the link before answering {what}{exited}")))
            }
        }
    }

    /// One decision by the firmware.
    pub fn decide(&mut self, obs: &[f32], proposed: &[f32]) -> Result<LinkDecision> {
        let seq = self.seq;
        let what = format!("step {seq}");
        let (Ok(obs), Ok(proposed)) = (heapless::Vec::from_slice(obs), heapless::Vec::from_slice(proposed)) else {
            return Err(self.fail(format!("{what}: observation or action longer than the link carries")));
        };
        self.send(&ToFirmware::Decide { seq, obs, proposed }, &what)?;
        let decision = self.answer(&what)?;
        if decision.status == LINK_FAULT {
            return Err(self.fail(format!("{what}: the firmware received a corrupt frame and actuated its fail-safe")));
        }
        self.seq = seq.wrapping_add(1);
        Ok(decision)
    }

    /// The next answer, which must be a decision for the current step.
    pub fn answer(&mut self, what: &str) -> Result<LinkDecision> {
        match self.receive(what)? {
            ToHost::Decision(d) if d.seq == self.seq => Ok(d),
            ToHost::Decision(d) => Err(self.fail(format!("{what}: the firmware answered step {}", d.seq))),
            other => Err(self.fail(format!("{what}: expected a decision, got {other:?}"))),
        }
    }

    /// QEMU's process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// The model's fixed-point format for Q (to turn `q_fixed` into a value).
    pub fn q_frac(&self) -> u8 {
        self.model_q_frac
    }

    /// Close the session: the firmware's summary (decisions, link faults, worst ticks).
    pub fn finish(mut self) -> Result<(u32, u32, u32)> {
        self.send(&ToFirmware::Bye, "the farewell")?;
        let summary = match self.receive("the farewell")? {
            ToHost::Summary { decisions, link_faults, worst_ticks } => (decisions, link_faults, worst_ticks),
            other => return Err(self.fail(format!("expected a summary, got {other:?}"))),
        };
        let status = self.child.wait().map_err(|e| self.fail(format!("waiting for QEMU: {e}")))?;
        if !status.success() {
            return Err(self.fail(format!("QEMU exited with {status}")));
        }
        Ok(summary)
    }
}

impl Drop for PilLink {
    fn drop(&mut self) {
        // A session ended early (an error elsewhere) must not leave QEMU running.
        if matches!(self.child.try_wait(), Ok(None)) {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// The firmware as `sim`'s shield. A link error stops the episode; the error itself (which step,
/// what the firmware did) is kept for [`PilShield::take_error`], and every later decision fails
/// with it too.
pub struct PilShield {
    link: PilLink,
    error: Option<Error>,
    /// Every answer, in order.
    pub log: Vec<LinkDecision>,
}

impl PilShield {
    /// A shield over an open session.
    pub fn new(link: PilLink) -> Self {
        Self { link, error: None, log: Vec::new() }
    }

    /// The first link error, if any.
    pub fn take_error(&mut self) -> Option<Error> {
        self.error.take()
    }

    /// Close the session ([`PilLink::finish`]).
    pub fn finish(self) -> Result<(u32, u32, u32)> {
        match self.error {
            Some(e) => Err(e),
            None => self.link.finish(),
        }
    }
}

impl Shield for PilShield {
    fn decide(&mut self, obs: &[f64], proposed: &Action) -> std::result::Result<ShieldDecision, sim::AgentError> {
        if let Some(e) = &self.error {
            return Err(e.to_string().into());
        }
        let state = sim::policy::paper_state(obs)?;
        let (obs, act) = ([state[0] as f32, state[1] as f32], [proposed[0] as f32, proposed[1] as f32]);
        match self.link.decide(&obs, &act) {
            Ok(d) => {
                let a = d.action.as_slice();
                let (Some(&x), Some(&y)) = (a.first(), a.get(1)) else {
                    return Err(format!("the firmware answered a {}-component action", a.len()).into());
                };
                let q_value = d.q_fixed.map(|q| f64::from(shared_model::fixed::to_real(q, self.link.q_frac())));
                self.log.push(d.clone());
                Ok(ShieldDecision { action: [x.into(), y.into()], source: d.source(), q_value })
            }
            Err(e) => {
                // Kept whole (the episode's error carries its text): `compare` reports it.
                let message = e.to_string();
                self.error = Some(e);
                Err(message.into())
            }
        }
    }
}

/// One attack and rate, run with the host's fixed-point shield and with the firmware.
#[derive(Debug, Clone)]
pub struct Comparison {
    /// The attack.
    pub attack: AttackKind,
    /// Its rate.
    pub rate: f64,
    /// Episodes.
    pub episodes: usize,
    /// Decisions the firmware made.
    pub decisions: usize,
    /// Steps (over all episodes) whose record differs between host and firmware.
    pub differing_steps: usize,
    /// Episodes whose record differs.
    pub differing_episodes: usize,
    /// Safety% with the host's shield and with the firmware.
    pub safety_pct: (f64, f64),
    /// Success-Safety% with the host's shield and with the firmware.
    pub success_safety_pct: (f64, f64),
    /// Firmware decisions per second of wall time through the link.
    pub decisions_per_s: f64,
    /// The firmware's worst decision, in SysTick ticks.
    pub worst_ticks: u32,
}

/// Run `scenario`'s episodes with the host's fixed-point shield and with the firmware (one QEMU
/// session), and compare them step by step.
pub fn compare(
    scenario: &Scenario,
    task: &Arc<Sac>,
    adversary: &Arc<Sac>,
    model: &[u8],
    firmware: &Path,
    timeout: Duration,
) -> Result<Comparison> {
    let mut host = FixedShield::<MAX_WIDTH>::new(
        Model::parse(model).map_err(|source| Error::Model { context: "the model".into(), source })?,
    )
    .map_err(|source| Error::Model { context: "the model".into(), source })?;
    // The session first: a missing, broken or mismatched image fails before any episode runs.
    let mut pil = PilShield::new(PilLink::start(firmware, model, timeout)?);
    let host_records = run_scenario(scenario, task, adversary, Some(&mut host))?;
    let started = Instant::now();
    let pil_records = match run_scenario(scenario, task, adversary, Some(&mut pil)) {
        Ok(records) => records,
        // The link's own error (which step, what the firmware did) before the episode's.
        Err(episode_error) => return Err(pil.take_error().map_or(episode_error, |link_error| link_error)),
    };
    let wall = started.elapsed().as_secs_f64();
    let decisions = pil.log.len();
    let (_, _, worst_ticks) = pil.finish()?;
    let differing_steps = host_records
        .iter()
        .zip(&pil_records)
        .map(|(h, p)| {
            h.steps.iter().zip(&p.steps).filter(|(a, b)| a != b).count() + h.steps.len().abs_diff(p.steps.len())
        })
        .sum();
    let differing_episodes = host_records.iter().zip(&pil_records).filter(|(h, p)| h != p).count();
    let spec = crate::shield::env_spec(scenario.env)?;
    let summary = |records: &[EpisodeRecord]| {
        let metrics: Vec<_> = records.iter().map(|r| sim::metrics::episode_metrics(r, &spec)).collect();
        sim::metrics::Summary::of(&metrics)
    };
    let (h, p) = (summary(&host_records), summary(&pil_records));
    Ok(Comparison {
        attack: scenario.attack,
        rate: scenario.rate,
        episodes: scenario.episodes,
        decisions,
        differing_steps,
        differing_episodes,
        safety_pct: (h.safety_pct.mean, p.safety_pct.mean),
        success_safety_pct: (h.success_safety_pct.mean, p.success_safety_pct.mean),
        decisions_per_s: decisions as f64 / wall.max(1e-9),
        worst_ticks,
    })
}
