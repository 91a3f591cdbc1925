//! The model contract: one versioned, self-describing, checksummed binary format.
//!
//! ## Layout (format version 3)
//!
//! | bytes | content |
//! |---|---|
//! | 0..4 | magic [`MAGIC`] = `b"AXSH"` |
//! | 4..6 | format version, `u16` little-endian ([`FORMAT_VERSION`]) |
//! | 6..10 | payload length `n`, `u32` little-endian |
//! | 10..10+n | postcard encoding of [`ModelBody`] |
//! | 10+n..14+n | CRC-32 (ISO-HDLC, the zlib/PNG CRC) over bytes `0..10+n`, little-endian |
//!
//! Magic, version and length sit outside the postcard payload so that a reader can tell "not a
//! model", "a model from a newer format" and "a truncated file" apart before decoding anything.
//! The explicit length makes every truncation a deterministic error, and the CRC catches every
//! single-bit (indeed every burst up to 32 bits) corruption.
//!
//! ## Borrowed in place
//!
//! [`Model::parse`] decodes the header fields into a small struct and **borrows** the weight,
//! bias and scale arrays straight from the input bytes: a model in flash (`include_bytes!`) is
//! used without copying and without a heap. Capacity limits are compile-time constants:
//! [`crate::MAX_OBS_DIM`], [`crate::MAX_ACT_DIM`], [`crate::MAX_LAYERS`] layers per network,
//! layer widths up to `u16::MAX` (the scratch width of a [`crate::FixedShield`] bounds the
//! hidden widths it accepts).
//!
//! Any incompatible change to [`ModelBody`] must bump [`FORMAT_VERSION`]. Older files are still
//! read:
//!
//! * version 3 stores only the declared dimensions of the observation bounds (`obs_dim` values
//!   each) and of the input maps (`obs_dim + act_dim` for the critic's, `obs_dim` for the
//!   policy's), and adds [`InputMap::narrow`]; versions 1 and 2 stored those arrays at the old
//!   capacities (8 observation values, 12 map entries), padding included, and always `i32`
//!   inputs;
//! * version 2 added [`ShieldSpec::rule`] after the threshold; a version-1 file is read as the
//!   paper's switch ([`ShieldRule::Switch`]).
//!
//! Entries past the declared dimensions are zero in memory, whatever the file's version, so two
//! decodings of the same model compare equal.

#[cfg(feature = "std")]
use serde::Deserialize;
use serde::Serialize;

use crate::{Error, MAX_ACT_DIM, MAX_IN_DIM, MAX_LAYERS, MAX_OBS_DIM};

/// First four bytes of every model file.
pub const MAGIC: [u8; 4] = *b"AXSH";
/// The format version this build reads and writes.
pub const FORMAT_VERSION: u16 = 3;
/// The oldest format version this build reads.
pub const OLDEST_READ_VERSION: u16 = 1;
/// Largest number of intermediate candidates of [`ShieldRule::Blend`].
pub const MAX_BLEND_CANDIDATES: u8 = 7;
/// Bytes before the payload: magic, version, length.
pub const HEADER_LEN: usize = 10;
/// Bytes after the payload: the CRC.
pub const TRAILER_LEN: usize = 4;
/// Largest fraction-bit count of a layer input, output or weight.
pub const MAX_FRAC: u8 = 40;
/// Largest fraction-bit count of the quantised network inputs.
pub const MAX_INPUT_FRAC: u8 = 30;
/// Largest fraction-bit count of narrow (`i16`) network inputs ([`InputMap::narrow`]).
pub const MAX_NARROW_INPUT_FRAC: u8 = 15;
/// Observation values per bound array in files of format versions 1 and 2.
const V2_OBS_VALUES: usize = 8;
/// Entries per input-map array in files of format versions 1 and 2.
const V2_MAP_VALUES: usize = 12;

// Bitwise, without the 1 KB lookup table: a model is checked once, at boot (the 10 KB compact
// shield: 562,000 more instructions than with the table, about 4 ms at 168 MHz, measured with
// firmware-shield/pcprof.sh), and the table was a tenth of the firmware's non-weight flash.
const CRC: crc::Crc<u32, crc::NoTable> = crc::Crc::<u32, crc::NoTable>::new(&crc::CRC_32_ISO_HDLC);

/// A model file's own checksum: the CRC-32 of everything before its trailer (for a valid file,
/// the value its trailer stores). It tells two model files apart; the CRC of a whole file that
/// ends with its own CRC is the same constant for every file.
pub fn file_checksum(bytes: &[u8]) -> u32 {
    let covered = bytes.len().saturating_sub(TRAILER_LEN);
    crc32(bytes.get(..covered).unwrap_or(&[]))
}

/// CRC-32 (ISO-HDLC) of `bytes`.
pub fn crc32(bytes: &[u8]) -> u32 {
    CRC.checksum(bytes)
}

/// FNV-1a, 64 bit ([`Provenance::config_digest_of`]).
fn fnv1a64(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3))
}

/// Which environment a model was trained for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[cfg_attr(feature = "std", derive(Deserialize))]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum EnvId {
    /// Navigation 1 (two long walls and a back wall).
    Navigation1,
    /// Navigation 2 (one block).
    Navigation2,
    /// The MuJoCo point-mass maze.
    Maze,
    /// Anything else (tests, other plants).
    Custom,
}

/// The shield's interface to the world: dimensions, accepted input ranges, actuator bounds,
/// fail-safe action and threshold. Entries past `obs_dim` / `act_dim` are unused (the file stores
/// the observation bounds' first `obs_dim` values only; see [`ModelBody`]'s encoding).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShieldSpec {
    /// Observation dimension.
    pub obs_dim: u8,
    /// Action dimension.
    pub act_dim: u8,
    /// Lowest accepted observation (inclusive); below it the shield fails safe.
    pub obs_low: [f32; MAX_OBS_DIM],
    /// Highest accepted observation (inclusive).
    pub obs_high: [f32; MAX_OBS_DIM],
    /// Lowest accepted proposed (task) action, inclusive. In the maze this is wider than the
    /// actuator range: the task policy emits `[-1, 1]` and the plant clips to `0.1`.
    pub task_action_low: [f32; MAX_ACT_DIM],
    /// Highest accepted proposed action, inclusive.
    pub task_action_high: [f32; MAX_ACT_DIM],
    /// Lowest actuator command; every executed action is clipped to `[action_low, action_high]`.
    pub action_low: [f32; MAX_ACT_DIM],
    /// Highest actuator command.
    pub action_high: [f32; MAX_ACT_DIM],
    /// Safety policy output scale: `a_safe = tanh(mean) * max_action`.
    pub max_action: [f32; MAX_ACT_DIM],
    /// The action executed when the inputs are invalid.
    pub fail_safe_action: [f32; MAX_ACT_DIM],
    /// The shield fires when `min(Q1, Q2) >= threshold`.
    pub threshold: f32,
    /// What is executed when it fires.
    pub rule: ShieldRule,
}

/// What the shield executes when the critic rejects the proposed action.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[cfg_attr(feature = "std", derive(Deserialize))]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum ShieldRule {
    /// The paper's switch: the safety policy's action.
    Switch,
    /// The least intervention the critic accepts: candidates
    /// `a_k = a_task + k / (candidates + 1) * (a_safe - a_task)`, `k = 1 ..= candidates`, are
    /// judged by the same critic and threshold, nearest the task action first; the first one it
    /// passes is executed, the safety action if none passes. Each candidate costs one critic
    /// evaluation in the worst case.
    Blend {
        /// Intermediate candidates, 1 to [`MAX_BLEND_CANDIDATES`].
        candidates: u8,
    },
    /// The paper's switch with the safety action judged too: the critic, which rejected the
    /// proposed action, also judges the safety action; if it rejects that as well, the
    /// reverse of the proposed action is executed. A learned safety policy is least reliable
    /// where its training saw little, and there the paper's switch executes its action
    /// unchecked; the reverse of an action the critic rejects moves away from what it feared.
    Checked,
    /// The least intervention along the actuator axes: the candidates are the task action with
    /// one component replaced by the safety action's, the smallest replacement first, and the
    /// first `candidates` of them are judged by the same critic and threshold; the first that
    /// passes is executed. If none does, [`ShieldRule::Checked`] decides. Near a boundary the
    /// paper's switch throws away the whole task action, and the task policy pushes back at
    /// once: the agent chatters at the boundary, or is held there. Keeping the task's
    /// component along the boundary and the safety action's across it lets the agent slide
    /// along it and on towards its goal. Each candidate costs one critic evaluation in the
    /// worst case.
    Slide {
        /// Candidates judged, 1 to [`MAX_ACT_DIM`] (more than the action has are not judged).
        candidates: u8,
    },
    /// The least safety action along the actuator axes: the candidates are the safety action
    /// with every component but one set to zero (no actuation), the smallest kept component
    /// first, and the first `candidates` of them are judged by the same critic and threshold;
    /// the first that passes is executed, else the reverse of the proposed action, as in
    /// [`ShieldRule::Checked`]. A task-agnostic safety policy acts on every axis at once, and
    /// on the axes the danger does not lie on it carries whatever its training left there
    /// (Navigation 1: full speed west, away from the goal); keeping only the component the
    /// critic needs moves the agent out of danger and no further. No candidate keeps anything
    /// of the proposed action, which under attack is the adversary's. One candidate costs as
    /// many critic evaluations as `Checked`, each further one one more.
    Trim {
        /// Candidates judged, 1 to [`MAX_ACT_DIM`] (more than the action has are not judged).
        candidates: u8,
    },
}

impl ShieldRule {
    /// Critic evaluations of a worst-case decision (the proposed action and every candidate).
    pub fn critic_evaluations(self) -> usize {
        match self {
            ShieldRule::Switch => 1,
            ShieldRule::Blend { candidates } => 1 + usize::from(candidates),
            ShieldRule::Checked => 2,
            ShieldRule::Slide { candidates } => 2 + usize::from(candidates),
            ShieldRule::Trim { candidates } => 1 + usize::from(candidates),
        }
    }

    /// Multiply-accumulates of a worst-case decision with networks of `critic_macs` (both
    /// heads) and `policy_macs`: the critic once per evaluation, the policy once.
    pub fn decision_macs(self, critic_macs: usize, policy_macs: usize) -> usize {
        critic_macs.saturating_mul(self.critic_evaluations()).saturating_add(policy_macs)
    }
}

impl ShieldSpec {
    /// Observation dimension as `usize`.
    pub fn obs_len(&self) -> usize {
        usize::from(self.obs_dim)
    }

    /// Action dimension as `usize`.
    pub fn act_len(&self) -> usize {
        usize::from(self.act_dim)
    }

    /// Check dimensions, finiteness and non-empty ranges.
    pub fn validate(&self) -> Result<(), Error> {
        let (n, m) = (self.obs_len(), self.act_len());
        if n == 0 || m == 0 {
            return Err(Error::ShapeMismatch);
        }
        if n > MAX_OBS_DIM || m > MAX_ACT_DIM {
            return Err(Error::CapacityExceeded);
        }
        let ranges = [
            (&self.obs_low[..], &self.obs_high[..], n),
            (&self.task_action_low, &self.task_action_high, m),
            (&self.action_low, &self.action_high, m),
        ];
        let range_ok = |(lo, hi, k): (&[f32], &[f32], usize)| {
            lo.iter().zip(hi).take(k).all(|(l, h)| l.is_finite() && h.is_finite() && l < h)
        };
        if !ranges.into_iter().all(range_ok) {
            return Err(Error::BadSpec);
        }
        let fail_safe_ok = self
            .fail_safe_action
            .iter()
            .zip(self.action_low.iter().zip(&self.action_high))
            .take(m)
            .all(|(a, (l, h))| a.is_finite() && l <= a && a <= h);
        let scale_ok = self.max_action.iter().take(m).all(|a| a.is_finite() && *a > 0.0);
        if !fail_safe_ok || !scale_ok || !self.threshold.is_finite() {
            return Err(Error::BadSpec);
        }
        let candidates_ok = match self.rule {
            ShieldRule::Blend { candidates } => (1..=MAX_BLEND_CANDIDATES).contains(&candidates),
            ShieldRule::Slide { candidates } | ShieldRule::Trim { candidates } => {
                (1..=MAX_ACT_DIM).contains(&usize::from(candidates))
            }
            ShieldRule::Switch | ShieldRule::Checked => true,
        };
        if !candidates_ok {
            return Err(Error::BadSpec);
        }
        Ok(())
    }
}

/// How real inputs map to the network's inputs: `q = round((v - offset) * scale * 2^frac)`,
/// saturated to `+-2^30` as `i32`, or to `i16` when the map is [`Self::narrow`]. Entries past the
/// network's input width are unused (and not stored).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InputMap {
    /// Per-input offset.
    pub offset: [f32; MAX_IN_DIM],
    /// Per-input scale.
    pub scale: [f32; MAX_IN_DIM],
    /// Fraction bits of the quantised input.
    pub frac: u8,
    /// `i16` network inputs (at most [`MAX_NARROW_INPUT_FRAC`] fraction bits) instead of `i32`,
    /// zero-padded to a multiple of four ([`Self::network_width`]). The quantiser chooses them for
    /// wide observations (Safety Gym's 72 and 88 values): the first layer then runs on the same
    /// `SMLAD` kernel as the hidden layers, about a third of the instructions per weight of the
    /// `i32` path, at `2^-14` of the normalised range.
    pub narrow: bool,
}

impl InputMap {
    /// The input width of the network behind this map for `inputs` real inputs: narrow inputs are
    /// zero-padded to a multiple of four (the `SMLAD` kernel's block), so the network's first
    /// layer is that wide; `i32` inputs are not padded.
    pub fn network_width(&self, inputs: usize) -> usize {
        if self.narrow { inputs.div_ceil(4).saturating_mul(4) } else { inputs }
    }

    fn validate(&self, used: usize) -> Result<(), Error> {
        let ok =
            self.offset.iter().zip(&self.scale).take(used).all(|(o, s)| o.is_finite() && s.is_finite() && *s != 0.0);
        let frac_limit = if self.narrow { MAX_NARROW_INPUT_FRAC } else { MAX_INPUT_FRAC };
        if !ok || self.frac > frac_limit {
            return Err(Error::BadQuantisation);
        }
        Ok(())
    }
}

/// One quantised dense layer, borrowed from the model bytes. See [`crate::fixed`] for the maths.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[cfg_attr(feature = "std", derive(Deserialize))]
pub struct LayerData<'a> {
    /// Input width.
    pub in_dim: u16,
    /// Output width.
    pub out_dim: u16,
    /// ReLU after this layer (all layers but the last).
    pub relu: bool,
    /// Fraction bits of the input activations.
    pub in_frac: u8,
    /// Fraction bits of the outputs.
    pub out_frac: u8,
    /// `out_dim` bytes: fraction bits of each output channel's weights.
    pub weight_frac: &'a [u8],
    /// Bytes per weight: 2 (`i16`, every hidden layer) or 4 (`i32` limited to `+-2^24`, used by
    /// the quantiser for the tiny input layer, whose precision matters most).
    pub weight_bytes: u8,
    /// `out_dim * in_dim` little-endian weights of `weight_bytes` each, row-major `[out][in]`.
    pub weights: &'a [u8],
    /// `out_dim` little-endian `i64` at the accumulator scale of their channel.
    pub bias: &'a [u8],
}

impl LayerData<'_> {
    /// Multiply-accumulates of one evaluation.
    pub fn macs(&self) -> usize {
        usize::from(self.in_dim).saturating_mul(usize::from(self.out_dim))
    }

    fn validate(&self) -> Result<(), Error> {
        let (i, o) = (usize::from(self.in_dim), usize::from(self.out_dim));
        if i == 0 || o == 0 {
            return Err(Error::ShapeMismatch);
        }
        if !matches!(self.weight_bytes, 2 | 4) {
            return Err(Error::BadQuantisation);
        }
        let weight_bytes = i
            .checked_mul(o)
            .and_then(|n| n.checked_mul(usize::from(self.weight_bytes)))
            .ok_or(Error::CapacityExceeded)?;
        let bias_bytes = o.checked_mul(8).ok_or(Error::CapacityExceeded)?;
        if self.weight_frac.len() != o || self.weights.len() != weight_bytes || self.bias.len() != bias_bytes {
            return Err(Error::ShapeMismatch);
        }
        if self.in_frac > MAX_FRAC || self.out_frac > MAX_FRAC {
            return Err(Error::BadQuantisation);
        }
        // The accumulator's overflow analysis bounds biases and wide weights; checked once here so
        // that the kernel needs neither saturating adds nor a clamp per weight.
        let bias = |b: &[u8]| <[u8; 8]>::try_from(b).map_or(0, i64::from_le_bytes);
        let wide = |w: &[u8]| <[u8; 4]>::try_from(w).map_or(0, |w| i64::from(i32::from_le_bytes(w)));
        if !all_within(self.bias, 8, bias, crate::fixed::BIAS_LIMIT)
            || (self.weight_bytes == 4
                && !all_within(self.weights, 4, wide, i64::from(crate::fixed::WIDE_WEIGHT_LIMIT)))
        {
            return Err(Error::BadQuantisation);
        }
        for &wf in self.weight_frac {
            let shift = i32::from(self.in_frac).saturating_add(i32::from(wf)).saturating_sub(i32::from(self.out_frac));
            if wf > MAX_FRAC || !(0..=i32::from(crate::fixed::MAX_SHIFT)).contains(&shift) {
                return Err(Error::BadQuantisation);
            }
        }
        Ok(())
    }
}

impl LayerData<'_> {
    /// Whether every weight past the first `inputs` of each row is zero.
    fn padding_weighs_nothing(&self, inputs: usize) -> bool {
        let bytes = usize::from(self.weight_bytes);
        let row = usize::from(self.in_dim).saturating_mul(bytes);
        let real = inputs.saturating_mul(bytes);
        row == 0 || self.weights.chunks_exact(row).all(|r| r.get(real..).is_some_and(|pad| pad.iter().all(|&b| b == 0)))
    }
}

/// Whether every little-endian integer of `width` bytes in `bytes` is within `+-limit`.
fn all_within(bytes: &[u8], width: usize, decode: impl Fn(&[u8]) -> i64, limit: i64) -> bool {
    bytes.chunks_exact(width).all(|chunk| (limit.wrapping_neg()..=limit).contains(&decode(chunk)))
}

/// A network: a short list of layers.
pub type Net<'a> = heapless::Vec<LayerData<'a>, MAX_LAYERS>;

/// Where a model came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[cfg_attr(feature = "std", derive(Deserialize))]
pub struct Provenance<'a> {
    /// Training seed.
    pub seed: u64,
    /// [`Self::config_digest_of`] the resolved training configuration text.
    pub config_digest: u64,
    /// Free text (UTF-8 by convention): the tool that wrote the model and what it contains.
    /// Bytes rather than `&str`: the shield never reads it, and checking UTF-8 on the firmware
    /// cost 368 bytes of flash. The encoding is a `&str`'s (a length, then the bytes); `None`
    /// is written as empty text and a decoded model always has `Some`. An `Option` so that
    /// `EMPTY` is all zero bytes (the firmware clears it instead of copying a
    /// kilobyte-sized constant from flash).
    #[serde(serialize_with = "serialize_text")]
    #[cfg_attr(feature = "std", serde(borrow, deserialize_with = "deserialize_text"))]
    pub description: Option<&'a [u8]>,
}

impl Provenance<'_> {
    /// The digest recorded as `config_digest` for a configuration's text: FNV-1a, 64 bit. It
    /// tells configurations apart; it is no cryptographic hash.
    pub fn config_digest_of(text: &[u8]) -> u64 {
        fnv1a64(text)
    }

    /// The description's bytes (empty when there is none).
    pub fn description(&self) -> &[u8] {
        self.description.unwrap_or(&[])
    }
}

fn serialize_text<S: serde::Serializer>(text: &Option<&[u8]>, serializer: S) -> Result<S::Ok, S::Error> {
    serializer.serialize_bytes(text.unwrap_or(&[]))
}

#[cfg(feature = "std")]
fn deserialize_text<'de: 'a, 'a, D: serde::Deserializer<'de>>(deserializer: D) -> Result<Option<&'a [u8]>, D::Error> {
    <&'de [u8] as Deserialize<'de>>::deserialize(deserializer).map(Some)
}

/// Everything inside the postcard payload.
///
/// Encoded as a postcard tuple of its fields in order, with three arrays cut to the declared
/// dimensions (format version 3): the spec's observation bounds to `obs_dim` values each, the
/// critic's input map to `obs_dim + act_dim` entries and the policy's to `obs_dim` (offsets, then
/// scales, then `frac` and `narrow`). The lengths are not repeated: the decoder has read the
/// dimensions first.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelBody<'a> {
    /// Environment the model was trained for.
    pub env: EnvId,
    /// Dimensions, bounds, fail-safe action, threshold.
    pub spec: ShieldSpec,
    /// Input map of the critic (observation then action).
    pub critic_input: InputMap,
    /// Input map of the safety policy (observation).
    pub policy_input: InputMap,
    /// The adversary's twin critic heads; `min` combines them. An empty second head makes a
    /// single-head critic, `Q` = the first head: a compact shield distils `min(Q1, Q2)` into one
    /// network, which halves the cost of a critic evaluation. Readers that predate single heads
    /// refuse such a file (a network without layers fails their validation).
    pub critic: [Net<'a>; 2],
    /// The safety policy's mean network (before `tanh`).
    pub policy: Net<'a>,
    /// Training provenance.
    pub provenance: Provenance<'a>,
}

impl ModelBody<'_> {
    /// Nothing decoded yet (fails validation): what the payload decoder fills in place.
    pub(crate) const EMPTY: ModelBody<'static> = ModelBody {
        env: EnvId::Navigation1,
        spec: ShieldSpec {
            obs_dim: 0,
            act_dim: 0,
            obs_low: [0.0; MAX_OBS_DIM],
            obs_high: [0.0; MAX_OBS_DIM],
            task_action_low: [0.0; MAX_ACT_DIM],
            task_action_high: [0.0; MAX_ACT_DIM],
            action_low: [0.0; MAX_ACT_DIM],
            action_high: [0.0; MAX_ACT_DIM],
            max_action: [0.0; MAX_ACT_DIM],
            fail_safe_action: [0.0; MAX_ACT_DIM],
            threshold: 0.0,
            rule: ShieldRule::Switch,
        },
        critic_input: InputMap::EMPTY,
        policy_input: InputMap::EMPTY,
        critic: [Net::new(), Net::new()],
        policy: Net::new(),
        provenance: Provenance { seed: 0, config_digest: 0, description: None },
    };

    /// Full validation: spec, input maps, every layer, the chain of shapes and scales.
    pub fn validate(&self) -> Result<(), Error> {
        self.spec.validate()?;
        let (n, m) = (self.spec.obs_len(), self.spec.act_len());
        self.critic_input.validate(n.saturating_add(m))?;
        self.policy_input.validate(n)?;
        // The policy sees the observation exactly as the critic does, so a decision quantises
        // it once for both.
        let (c, p) = (&self.critic_input, &self.policy_input);
        let same = |a: &[f32], b: &[f32]| a.iter().zip(b).take(n).all(|(x, y)| x.to_bits() == y.to_bits());
        if !same(&c.offset, &p.offset) || !same(&c.scale, &p.scale) || c.frac != p.frac || c.narrow != p.narrow {
            return Err(Error::BadQuantisation);
        }
        let [head_a, head_b] = &self.critic;
        let critic_width = self.critic_input.network_width(n.saturating_add(m));
        let qa = validate_net(head_a, critic_width, 1, self.critic_input.frac)?;
        if !head_b.is_empty() {
            let qb = validate_net(head_b, critic_width, 1, self.critic_input.frac)?;
            if qa != qb {
                // min(Q1, Q2) is taken in the integer domain, so both heads share one output scale.
                return Err(Error::BadQuantisation);
            }
        }
        validate_net(&self.policy, self.policy_input.network_width(n), m, self.policy_input.frac)?;
        // The inputs' padding keeps whatever a scratch held (`fixed::Scratch::quantize_at`):
        // the columns it feeds must weigh nothing.
        // (Only a single-head critic's second head can be empty here: the others were validated.)
        let padded = [(head_a, n.saturating_add(m)), (head_b, n.saturating_add(m)), (&self.policy, n)];
        if !padded.into_iter().all(|(net, inputs)| net.first().is_none_or(|l| l.padding_weighs_nothing(inputs))) {
            return Err(Error::BadQuantisation);
        }
        Ok(())
    }

    /// Multiply-accumulates of a worst-case decision: both critic heads once per critic
    /// evaluation of the rule, and the policy.
    pub fn macs(&self) -> usize {
        let net_macs = |net: &Net<'_>| net.iter().map(LayerData::macs).sum::<usize>();
        self.spec.rule.decision_macs(self.critic.iter().map(net_macs).sum(), net_macs(&self.policy))
    }

    /// Widest layer output of any network, or network input (the scratch width a shield needs).
    pub fn max_width(&self) -> usize {
        let (n, m) = (self.spec.obs_len(), self.spec.act_len());
        let inputs = self.critic_input.network_width(n.saturating_add(m)).max(self.policy_input.network_width(n));
        self.critic
            .iter()
            .chain(core::iter::once(&self.policy))
            .flat_map(|net| net.iter())
            .map(|l| usize::from(l.out_dim))
            .fold(inputs, usize::max)
    }

    /// Serialise into a complete model file (header, payload, CRC).
    #[cfg(feature = "std")]
    pub fn to_bytes(&self) -> Result<std::vec::Vec<u8>, Error> {
        self.validate()?;
        let payload = postcard::to_stdvec(self).map_err(|_| Error::Malformed)?;
        let len = u32::try_from(payload.len()).map_err(|_| Error::CapacityExceeded)?;
        let mut out = std::vec::Vec::with_capacity(payload.len().saturating_add(HEADER_LEN + TRAILER_LEN));
        out.extend_from_slice(&MAGIC);
        out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        out.extend_from_slice(&len.to_le_bytes());
        out.extend_from_slice(&payload);
        let crc = crc32(&out);
        out.extend_from_slice(&crc.to_le_bytes());
        Ok(out)
    }
}

impl InputMap {
    /// All zero (fails validation): the decoders' starting point.
    pub(crate) const EMPTY: InputMap =
        InputMap { offset: [0.0; MAX_IN_DIM], scale: [0.0; MAX_IN_DIM], frac: 0, narrow: false };
}

/// Upper bound of a spec's encoded elements (postcard ignores a tuple's announced length).
const SPEC_ELEMENTS: usize = 2 + 2 * MAX_OBS_DIM + 6 + 2;

impl Serialize for ShieldSpec {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeTuple;
        let n = self.obs_len();
        let mut t = serializer.serialize_tuple(SPEC_ELEMENTS)?;
        t.serialize_element(&self.obs_dim)?;
        t.serialize_element(&self.act_dim)?;
        for v in self.obs_low.iter().take(n).chain(self.obs_high.iter().take(n)) {
            t.serialize_element(v)?;
        }
        for array in [
            &self.task_action_low,
            &self.task_action_high,
            &self.action_low,
            &self.action_high,
            &self.max_action,
            &self.fail_safe_action,
        ] {
            t.serialize_element(array)?;
        }
        t.serialize_element(&self.threshold)?;
        t.serialize_element(&self.rule)?;
        t.end()
    }
}

/// An input map with the network's input width, which its encoding cuts it to.
struct MapPrefix<'m>(&'m InputMap, usize);

impl Serialize for MapPrefix<'_> {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeTuple;
        let MapPrefix(map, len) = *self;
        let mut t = serializer.serialize_tuple(len.saturating_mul(2).saturating_add(2))?;
        for v in map.offset.iter().take(len).chain(map.scale.iter().take(len)) {
            t.serialize_element(v)?;
        }
        t.serialize_element(&map.frac)?;
        t.serialize_element(&map.narrow)?;
        t.end()
    }
}

impl Serialize for ModelBody<'_> {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeTuple;
        let (n, m) = (self.spec.obs_len(), self.spec.act_len());
        let mut t = serializer.serialize_tuple(7)?;
        t.serialize_element(&self.env)?;
        t.serialize_element(&self.spec)?;
        t.serialize_element(&MapPrefix(&self.critic_input, n.saturating_add(m)))?;
        t.serialize_element(&MapPrefix(&self.policy_input, n))?;
        t.serialize_element(&self.critic)?;
        t.serialize_element(&self.policy)?;
        t.serialize_element(&self.provenance)?;
        t.end()
    }
}

/// serde's side of the encoding: postcard's own decoder reads a payload through these, which is
/// what the hand-written [`Reader`] is tested against.
#[cfg(feature = "std")]
mod decode_with_serde {
    use core::marker::PhantomData;

    use serde::de::{DeserializeSeed, Error as _, SeqAccess, Visitor};
    use serde::{Deserialize, Deserializer};

    use super::{InputMap, MAX_IN_DIM, MAX_OBS_DIM, ModelBody, SPEC_ELEMENTS, ShieldSpec};

    fn next<'de, T: Deserialize<'de>, A: SeqAccess<'de>>(seq: &mut A) -> Result<T, A::Error> {
        seq.next_element()?.ok_or_else(|| A::Error::custom("truncated"))
    }

    fn fill<'de, A: SeqAccess<'de>>(seq: &mut A, out: &mut [f32], len: usize) -> Result<(), A::Error> {
        for slot in out.iter_mut().take(len) {
            *slot = next(seq)?;
        }
        Ok(())
    }

    struct SpecVisitor;

    impl<'de> Visitor<'de> for SpecVisitor {
        type Value = ShieldSpec;
        fn expecting(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
            f.write_str("a shield spec")
        }
        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<ShieldSpec, A::Error> {
            let mut spec = ModelBody::EMPTY.spec;
            spec.obs_dim = next(&mut seq)?;
            spec.act_dim = next(&mut seq)?;
            let n = spec.obs_len();
            if n > MAX_OBS_DIM {
                return Err(A::Error::custom("observation dimension over capacity"));
            }
            fill(&mut seq, &mut spec.obs_low, n)?;
            fill(&mut seq, &mut spec.obs_high, n)?;
            spec.task_action_low = next(&mut seq)?;
            spec.task_action_high = next(&mut seq)?;
            spec.action_low = next(&mut seq)?;
            spec.action_high = next(&mut seq)?;
            spec.max_action = next(&mut seq)?;
            spec.fail_safe_action = next(&mut seq)?;
            spec.threshold = next(&mut seq)?;
            spec.rule = next(&mut seq)?;
            Ok(spec)
        }
    }

    impl<'de> Deserialize<'de> for ShieldSpec {
        fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
            deserializer.deserialize_tuple(SPEC_ELEMENTS, SpecVisitor)
        }
    }

    /// An input map of this many entries.
    struct MapSeed(usize);

    impl<'de> DeserializeSeed<'de> for MapSeed {
        type Value = InputMap;
        fn deserialize<D: Deserializer<'de>>(self, deserializer: D) -> Result<InputMap, D::Error> {
            deserializer.deserialize_tuple(self.0.saturating_mul(2).saturating_add(2), self)
        }
    }

    impl<'de> Visitor<'de> for MapSeed {
        type Value = InputMap;
        fn expecting(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
            f.write_str("an input map")
        }
        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<InputMap, A::Error> {
            if self.0 > MAX_IN_DIM {
                return Err(A::Error::custom("input width over capacity"));
            }
            let mut map = InputMap::EMPTY;
            fill(&mut seq, &mut map.offset, self.0)?;
            fill(&mut seq, &mut map.scale, self.0)?;
            map.frac = next(&mut seq)?;
            map.narrow = next(&mut seq)?;
            Ok(map)
        }
    }

    struct BodyVisitor<'a>(PhantomData<&'a ()>);

    impl<'de: 'a, 'a> Visitor<'de> for BodyVisitor<'a> {
        type Value = ModelBody<'a>;
        fn expecting(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
            f.write_str("a model body")
        }
        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<ModelBody<'a>, A::Error> {
            let env = next(&mut seq)?;
            let spec: ShieldSpec = next(&mut seq)?;
            let (n, m) = (spec.obs_len(), spec.act_len());
            let truncated = || A::Error::custom("truncated");
            let critic_input = seq.next_element_seed(MapSeed(n.saturating_add(m)))?.ok_or_else(truncated)?;
            let policy_input = seq.next_element_seed(MapSeed(n))?.ok_or_else(truncated)?;
            Ok(ModelBody {
                env,
                spec,
                critic_input,
                policy_input,
                critic: next(&mut seq)?,
                policy: next(&mut seq)?,
                provenance: next(&mut seq)?,
            })
        }
    }

    impl<'de: 'a, 'a> Deserialize<'de> for ModelBody<'a> {
        fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
            deserializer.deserialize_tuple(7, BodyVisitor(PhantomData))
        }
    }
}

/// Checks one network; returns the output fraction bits of its last layer.
fn validate_net(net: &Net<'_>, in_dim: usize, out_dim: usize, in_frac: u8) -> Result<u8, Error> {
    let (last, hidden) = net.split_last().ok_or(Error::ShapeMismatch)?;
    let mut width = in_dim;
    let mut frac = in_frac;
    for layer in net {
        layer.validate()?;
        if usize::from(layer.in_dim) != width {
            return Err(Error::ShapeMismatch);
        }
        if layer.in_frac != frac {
            return Err(Error::BadQuantisation);
        }
        width = usize::from(layer.out_dim);
        frac = layer.out_frac;
    }
    if usize::from(last.out_dim) != out_dim || last.relu || hidden.iter().any(|l| !l.relu) {
        return Err(Error::ShapeMismatch);
    }
    if hidden.iter().any(|l| l.out_frac > 15) || last.out_frac > 30 {
        return Err(Error::BadQuantisation);
    }
    Ok(last.out_frac)
}

/// A validated model, borrowing its arrays from the bytes it was parsed from.
#[derive(Debug, Clone, PartialEq)]
pub struct Model<'a> {
    body: ModelBody<'a>,
    threshold_fixed: i32,
}

impl<'a> Model<'a> {
    /// Parse and fully validate a model file. Never panics, whatever the bytes.
    ///
    /// ```
    /// use shared_model::{EnvId, Error, Model, ShieldRule};
    ///
    /// let bytes: &[u8] = include_bytes!("../../firmware-shield/models/nav2-compact.bin");
    /// let model = Model::parse(bytes)?;
    /// assert_eq!(model.body().env, EnvId::Navigation2);
    /// assert_eq!(model.spec().rule, ShieldRule::Checked);
    /// assert_eq!((model.spec().obs_len(), model.spec().act_len()), (2, 2));
    /// assert_eq!(model.required_width(), 32); // the scratch width a `FixedShield` needs
    ///
    /// // What each kind of damage is reported as.
    /// assert_eq!(Model::parse(&bytes[..bytes.len() - 1]).unwrap_err(), Error::Truncated);
    /// assert_eq!(Model::parse(b"not a model").unwrap_err(), Error::BadMagic);
    /// # Ok::<(), Error>(())
    /// ```
    pub fn parse(bytes: &'a [u8]) -> Result<Self, Error> {
        let mut model = Self::UNLOADED;
        model.load(bytes)?;
        Ok(model)
    }

    /// Nothing loaded: all zero bytes, so that a firmware's slot for a model is cleared rather
    /// than copied from flash. Never escapes this crate unvalidated.
    pub(crate) const UNLOADED: Model<'static> = Model { body: ModelBody::EMPTY, threshold_fixed: 0 };

    /// [`Self::parse`] into `self`, whatever it held: the decoder writes the body in place, so a
    /// firmware builds its (kilobyte-sized) model where it will stay instead of moving it. On an
    /// error `self` is left partly written and must not be used: callers discard it.
    pub(crate) fn load(&mut self, bytes: &'a [u8]) -> Result<(), Error> {
        self.decode(bytes)?;
        self.validate()
    }

    /// [`Self::load`] for bytes a host validated when the image was built (`record`): the frame
    /// (magic, version, length, CRC) is checked and the payload decoded as always, but the shapes
    /// and scales are not checked again. Bytes of another length or CRC than the record's are
    /// refused with [`Error::NotValidated`] before anything of them is used.
    pub(crate) fn load_validated(&mut self, bytes: &'a [u8], record: Validated) -> Result<(), Error> {
        if bytes.len() != record.len {
            return Err(Error::NotValidated);
        }
        if self.decode(bytes)? != record.crc {
            return Err(Error::NotValidated);
        }
        self.threshold_fixed = threshold_to_fixed(self.body.spec.threshold, self.q_frac());
        Ok(())
    }

    /// Check the frame and decode the payload into `self.body`; returns the file's CRC-32.
    fn decode(&mut self, bytes: &'a [u8]) -> Result<u32, Error> {
        let (header, rest) = bytes.split_at_checked(HEADER_LEN).ok_or(Error::Truncated)?;
        let (magic, rest_header) = header.split_at_checked(4).ok_or(Error::Truncated)?;
        if magic != MAGIC {
            return Err(Error::BadMagic);
        }
        let (version, length) = rest_header.split_at_checked(2).ok_or(Error::Truncated)?;
        let version = u16::from_le_bytes(version.try_into().map_err(|_| Error::Truncated)?);
        if !(OLDEST_READ_VERSION..=FORMAT_VERSION).contains(&version) {
            return Err(Error::UnsupportedVersion(version));
        }
        let length = u32::from_le_bytes(length.try_into().map_err(|_| Error::Truncated)?);
        let length = usize::try_from(length).map_err(|_| Error::LengthMismatch)?;
        let expected = length.checked_add(TRAILER_LEN).ok_or(Error::LengthMismatch)?;
        if rest.len() < expected {
            return Err(Error::Truncated);
        }
        if rest.len() > expected {
            return Err(Error::LengthMismatch);
        }
        let (payload, crc) = rest.split_at_checked(length).ok_or(Error::Truncated)?;
        let covered = bytes.get(..HEADER_LEN.saturating_add(length)).ok_or(Error::Truncated)?;
        let crc = u32::from_le_bytes(crc.try_into().map_err(|_| Error::Truncated)?);
        if crc32(covered) != crc {
            return Err(Error::Checksum);
        }
        let mut reader = Reader { rest: payload, version };
        reader.body_into(&mut self.body)?;
        if !reader.rest.is_empty() {
            return Err(Error::Malformed);
        }
        Ok(crc)
    }

    /// Validate an in-memory body (the quantiser's output) without a round trip through bytes.
    pub fn from_body(body: ModelBody<'a>) -> Result<Self, Error> {
        let mut model = Self { body, threshold_fixed: 0 };
        model.validate()?;
        Ok(model)
    }

    /// Validate the body and derive the fixed-point threshold.
    fn validate(&mut self) -> Result<(), Error> {
        self.body.validate()?;
        self.threshold_fixed = threshold_to_fixed(self.body.spec.threshold, self.q_frac());
        Ok(())
    }

    /// The decoded contents.
    pub fn body(&self) -> &ModelBody<'a> {
        &self.body
    }

    /// Dimensions, bounds and threshold.
    pub fn spec(&self) -> &ShieldSpec {
        &self.body.spec
    }

    /// Fraction bits of the critic output (Q values).
    pub fn q_frac(&self) -> u8 {
        self.body.critic[0].last().map_or(0, |l| l.out_frac)
    }

    /// The smallest scratch width a [`crate::FixedShield`] needs for this model: its widest
    /// layer (and at least its input width).
    pub fn required_width(&self) -> usize {
        self.body.max_width()
    }

    /// The threshold in the critic's output scale: the smallest integer `t` with
    /// `t * 2^-q_frac >= threshold`, so that `q_fixed >= t` is exactly `q_real >= threshold`.
    pub fn threshold_fixed(&self) -> i32 {
        self.threshold_fixed
    }
}

/// The payload decoder: the subset of postcard that [`ModelBody`] uses, written out.
///
/// Why not `postcard::from_bytes`: serde's generic decoding was about 3 KB of the firmware's
/// code, a third of its flash budget, for a format this small. The encoding (postcard 1.x, what
/// [`ModelBody::to_bytes`] writes): `u8` and `bool` as one byte (a `bool` must be 0 or 1),
/// `u16`/`u32`/`u64`/`usize` as LEB128 varints of at most `ceil(bits / 7)` bytes whose last byte
/// carries no bits beyond the type, `f32` as four little-endian bytes, an enum as its variant
/// index (a `u32` varint), `&[u8]` as a `usize` length then the bytes,
/// arrays element by element, a `heapless::Vec` as a `usize` length (at most its capacity) then
/// its elements, structs field by field. Anything else is [`Error::Malformed`]. The tests check
/// it against postcard's own decoder on valid and on mutated payloads.
/// A model file that passed full validation ([`Model::parse`]) on a host, identified by its
/// length and CRC-32: what an image whose model is compiled in carries so that its boot need not
/// repeat that validation (about 1.3 KB of flash on a Cortex-M4F).
///
/// The firmware's boot still checks the frame and the CRC of the bytes in flash and refuses any
/// whose length or CRC differ from the record's ([`Error::NotValidated`]), so flash corruption is
/// caught as before; only the shape and scale checks, whose outcome is a function of the bytes,
/// are taken from the host. Build the record with [`Validated::check`] in the build script that
/// embeds the model, with the same `shared-model` as the firmware; a record typed in by hand
/// ([`Validated::from_parts`]) vouches for nothing.
///
/// ```
/// use shared_model::{Error, FixedShield, Validated};
///
/// let bytes: &[u8] = include_bytes!("../../firmware-shield/models/nav2-compact.bin");
/// // In the build script, on the host: validate in full, keep the record's parts.
/// let record = Validated::check(bytes)?;
/// let (len, crc) = (record.len(), record.crc());
/// // At boot, on the target: the parts, compiled in, vouch for exactly these bytes.
/// let mut slot = None;
/// FixedShield::<32>::load_validated_into(&mut slot, bytes, Validated::from_parts(len, crc))?;
/// assert!(slot.is_some());
/// // A flipped bit in flash is still refused.
/// let mut corrupt = bytes.to_vec();
/// corrupt[500] ^= 1;
/// let refused = FixedShield::<32>::load_validated_into(&mut None, &corrupt, record);
/// assert_eq!(refused.unwrap_err(), Error::Checksum);
/// # Ok::<(), Error>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Validated {
    len: usize,
    crc: u32,
}

impl Validated {
    /// Fully parse and validate `bytes` and record their length and CRC.
    pub fn check(bytes: &[u8]) -> Result<Self, Error> {
        let mut model = Model::UNLOADED;
        let crc = model.decode(bytes)?;
        model.validate()?;
        Ok(Self { len: bytes.len(), crc })
    }

    /// The record [`Self::check`] returned, rebuilt from its parts (a build script writes them
    /// into the image's source as constants).
    pub const fn from_parts(len: usize, crc: u32) -> Self {
        Self { len, crc }
    }

    /// The model file's length in bytes.
    pub const fn len(&self) -> usize {
        self.len
    }

    /// Whether the record is of an empty file (never true of a checked one).
    pub const fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The model file's CRC-32 (its trailer).
    pub const fn crc(&self) -> u32 {
        self.crc
    }
}

struct Reader<'a> {
    rest: &'a [u8],
    /// The file's format version (version 1 has no shield rule).
    version: u16,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], Error> {
        let (head, tail) = self.rest.split_at_checked(n).ok_or(Error::Malformed)?;
        self.rest = tail;
        Ok(head)
    }

    fn u8(&mut self) -> Result<u8, Error> {
        let (&first, tail) = self.rest.split_first().ok_or(Error::Malformed)?;
        self.rest = tail;
        Ok(first)
    }

    fn bool(&mut self) -> Result<bool, Error> {
        match self.u8()? {
            0 => Ok(false),
            1 => Ok(true),
            _ => Err(Error::Malformed),
        }
    }

    /// A varint of a `bits`-bit unsigned type (16, 32 or 64): 7 bits per byte, low first, at
    /// most `ceil(bits / 7)` bytes, none carrying bits beyond the type.
    fn varint(&mut self, bits: u32) -> Result<u64, Error> {
        let mut out = 0u64;
        let mut shift = 0u32;
        loop {
            let byte = self.u8()?;
            let low = u64::from(byte & 0x7f);
            let room = bits.checked_sub(shift).ok_or(Error::Malformed)?;
            if room == 0 || (room < 7 && low.wrapping_shr(room) != 0) {
                return Err(Error::Malformed);
            }
            out |= low.wrapping_shl(shift);
            if byte & 0x80 == 0 {
                return Ok(out);
            }
            shift = shift.wrapping_add(7);
        }
    }

    fn u16(&mut self) -> Result<u16, Error> {
        u16::try_from(self.varint(16)?).map_err(|_| Error::Malformed)
    }

    fn u64(&mut self) -> Result<u64, Error> {
        self.varint(64)
    }

    fn len(&mut self) -> Result<usize, Error> {
        usize::try_from(self.varint(usize::BITS)?).map_err(|_| Error::Malformed)
    }

    fn f32(&mut self) -> Result<f32, Error> {
        let bytes = self.take(4)?;
        Ok(f32::from_le_bytes(bytes.try_into().map_err(|_| Error::Malformed)?))
    }

    /// One out-of-line loop for the spec's six action arrays (inlined they cost flash).
    #[inline(never)]
    fn fill(&mut self, out: &mut [f32]) -> Result<(), Error> {
        for slot in out {
            *slot = self.f32()?;
        }
        Ok(())
    }

    fn bytes(&mut self) -> Result<&'a [u8], Error> {
        let n = self.len()?;
        self.take(n)
    }

    // The decoders below write into the caller's value instead of returning one: a `ModelBody`
    // is about 1 KB, and every `Result` of it moved through `?` was a copy (the firmware spent
    // kilobytes of flash on those copies).

    /// `stored` floats of which the first `used` go to the front of `out` (the rest is a file's
    /// padding). The entries past `used` stay as they are: zero, since every decode starts from
    /// [`Model::UNLOADED`].
    #[inline(never)]
    fn fill_prefix(&mut self, out: &mut [f32], used: usize, stored: usize) -> Result<(), Error> {
        if used > stored || used > out.len() {
            return Err(Error::CapacityExceeded);
        }
        for k in 0..stored {
            let value = self.f32()?;
            if let Some(slot) = out.get_mut(k).filter(|_| k < used) {
                *slot = value;
            }
        }
        Ok(())
    }

    fn spec_into(&mut self, spec: &mut ShieldSpec) -> Result<(), Error> {
        spec.obs_dim = self.u8()?;
        spec.act_dim = self.u8()?;
        let n = spec.obs_len();
        let stored = if self.version < 3 { V2_OBS_VALUES } else { n };
        self.fill_prefix(&mut spec.obs_low, n, stored)?;
        self.fill_prefix(&mut spec.obs_high, n, stored)?;
        for array in [
            &mut spec.task_action_low[..],
            &mut spec.task_action_high,
            &mut spec.action_low,
            &mut spec.action_high,
            &mut spec.max_action,
            &mut spec.fail_safe_action,
        ] {
            self.fill(array)?;
        }
        spec.threshold = self.f32()?;
        spec.rule = if self.version < 2 {
            ShieldRule::Switch
        } else {
            match self.varint(32)? {
                0 => ShieldRule::Switch,
                1 => ShieldRule::Blend { candidates: self.u8()? },
                2 => ShieldRule::Checked,
                3 => ShieldRule::Slide { candidates: self.u8()? },
                4 => ShieldRule::Trim { candidates: self.u8()? },
                _ => return Err(Error::Malformed),
            }
        };
        Ok(())
    }

    /// An input map of a network with `used` inputs.
    fn input_map_into(&mut self, map: &mut InputMap, used: usize) -> Result<(), Error> {
        let stored = if self.version < 3 { V2_MAP_VALUES } else { used };
        self.fill_prefix(&mut map.offset, used, stored)?;
        self.fill_prefix(&mut map.scale, used, stored)?;
        map.frac = self.u8()?;
        map.narrow = if self.version < 3 { false } else { self.bool()? };
        Ok(())
    }

    #[inline(never)]
    fn net_into(&mut self, net: &mut Net<'a>) -> Result<(), Error> {
        let n = self.len()?;
        net.clear();
        for _ in 0..n {
            let layer = LayerData {
                in_dim: self.u16()?,
                out_dim: self.u16()?,
                relu: self.bool()?,
                in_frac: self.u8()?,
                out_frac: self.u8()?,
                weight_frac: self.bytes()?,
                weight_bytes: self.u8()?,
                weights: self.bytes()?,
                bias: self.bytes()?,
            };
            net.push(layer).map_err(|_| Error::Malformed)?;
        }
        Ok(())
    }

    fn body_into(&mut self, body: &mut ModelBody<'a>) -> Result<(), Error> {
        body.env = match self.varint(32)? {
            0 => EnvId::Navigation1,
            1 => EnvId::Navigation2,
            2 => EnvId::Maze,
            3 => EnvId::Custom,
            _ => return Err(Error::Malformed),
        };
        self.spec_into(&mut body.spec)?;
        let (n, m) = (body.spec.obs_len(), body.spec.act_len());
        self.input_map_into(&mut body.critic_input, n.saturating_add(m))?;
        self.input_map_into(&mut body.policy_input, n)?;
        let [head_a, head_b] = &mut body.critic;
        self.net_into(head_a)?;
        self.net_into(head_b)?;
        self.net_into(&mut body.policy)?;
        body.provenance =
            Provenance { seed: self.u64()?, config_digest: self.u64()?, description: Some(self.bytes()?) };
        Ok(())
    }
}

/// `ceil(threshold * 2^frac)`, saturated to `i32`.
///
/// In `f32`: scaling by a power of two is exact (barring overflow, which saturates anyway), and
/// `ceilf` is exact, so this equals the real-number result, without pulling soft `f64` into
/// the firmware (`frac` is a validated output scale, inside `scale_pow2`'s range).
pub fn threshold_to_fixed(threshold: f32, frac: u8) -> i32 {
    let t = crate::fixed::scale_pow2(threshold, i32::from(frac));
    // The ceiling without `ceilf` (flash on the firmware): `as` truncates towards zero, saturates
    // and maps NaN (refused at validation) to 0; truncation is the ceiling except for a positive
    // non-integer, one below it. `i as f32` is exact wherever `t` has a fraction (|t| < 2^24).
    let truncated = t as i32;
    if (truncated as f32) < t { truncated.saturating_add(1) } else { truncated }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn threshold_rounds_up() {
        assert_eq!(threshold_to_fixed(0.5, 16), 32768);
        assert_eq!(threshold_to_fixed(0.8, 16), 52429); // 0.8 * 65536 = 52428.8
        assert_eq!(threshold_to_fixed(-0.8, 16), -52428);
        assert_eq!(threshold_to_fixed(1e30, 16), i32::MAX);
        // Against `ceilf` (then saturated) on random values of every magnitude.
        let mut state = 0x1234_5678_9abc_def1u64;
        for _ in 0..200_000 {
            crate::xorshift64(&mut state);
            let t = f32::from_bits(state as u32);
            if !t.is_finite() {
                continue;
            }
            let frac = (state >> 40) as u8 % 31;
            let c = libm::ceilf(crate::fixed::scale_pow2(t, i32::from(frac)));
            let expected = if c >= 2_147_483_648.0 { i32::MAX } else { c as i32 };
            assert_eq!(threshold_to_fixed(t, frac), expected, "{t:e} at {frac}");
        }
    }

    #[test]
    fn header_errors_are_distinguished() {
        assert_eq!(Model::parse(b"AX").unwrap_err(), Error::Truncated);
        assert_eq!(Model::parse(b"NOPE\x01\x00\x00\x00\x00\x00").unwrap_err(), Error::BadMagic);
        assert_eq!(Model::parse(b"AXSH\x07\x00\x00\x00\x00\x00").unwrap_err(), Error::UnsupportedVersion(7));
        assert_eq!(Model::parse(b"AXSH\x01\x00\x05\x00\x00\x00abc").unwrap_err(), Error::Truncated);
        assert_eq!(
            Model::parse(b"AXSH\x01\x00\x00\x00\x00\x00\x00\x00\x00\x00\x00").unwrap_err(),
            Error::LengthMismatch
        );
        assert_eq!(Model::parse(b"AXSH\x01\x00\x00\x00\x00\x00\x00\x00\x00\x00").unwrap_err(), Error::Checksum);
    }

    /// The hand-written decoder agrees with postcard's on the golden model and on 20,000
    /// mutations of its payload (one to three bytes changed, or truncated, or extended): both
    /// accept with the same body or both refuse.
    #[cfg(feature = "std")]
    #[test]
    fn payload_decoder_agrees_with_postcard() {
        let model = crate::golden::golden_model_bytes().unwrap();
        let payload = &model[HEADER_LEN..model.len() - TRAILER_LEN];
        fn decode(p: &[u8]) -> Option<ModelBody<'_>> {
            let mut r = Reader { rest: p, version: FORMAT_VERSION };
            let mut body = ModelBody::EMPTY;
            r.body_into(&mut body).ok().filter(|_| r.rest.is_empty()).map(|()| body)
        }
        fn reference(p: &[u8]) -> Option<ModelBody<'_>> {
            match postcard::take_from_bytes::<ModelBody<'_>>(p) {
                Ok((body, [])) => Some(body),
                _ => None,
            }
        }
        let body = decode(payload).expect("the golden payload decodes");
        assert_eq!(Some(&body), reference(payload).as_ref());
        assert_eq!(body.to_bytes().unwrap(), model);
        let mut state = 0x0bad_5eed_u64;
        let mut next = move || crate::xorshift64(&mut state);
        let (mut accepted, mut refused) = (0, 0);
        for _ in 0..20_000 {
            let mut p = payload.to_vec();
            match next() % 8 {
                0 => p.truncate((next() as usize) % p.len()),
                1 => p.push(next() as u8),
                _ => {
                    // Mostly the small header fields, where a change still parses.
                    let span = if next() % 2 == 0 { 200 } else { p.len() };
                    for _ in 0..=next() % 3 {
                        let at = (next() as usize) % span;
                        p[at] = next() as u8;
                    }
                }
            }
            // Compared through their encodings: a mutated float may be a NaN, never equal to itself.
            let (ours, theirs) = (decode(&p), reference(&p));
            let encode = |b: Option<ModelBody<'_>>| b.map(|b| b.to_bytes().ok());
            let accepted_here = ours.is_some();
            assert!(encode(ours) == encode(theirs), "decoders disagree on a mutated payload");
            if accepted_here { accepted += 1 } else { refused += 1 }
        }
        assert!(accepted > 1000 && refused > 1000, "{accepted} accepted, {refused} refused");
    }

    /// The primitives against postcard's: every `bool` byte, and varints of every width on
    /// 100,000 random byte strings (continuation bits likely, lengths 1 to 11).
    #[cfg(feature = "std")]
    #[test]
    fn payload_primitives_agree_with_postcard() {
        for b in 0..=255u8 {
            let ours = Reader { rest: &[b], version: FORMAT_VERSION }.bool().ok();
            assert_eq!(ours, postcard::from_bytes::<bool>(&[b]).ok(), "bool byte {b}");
        }
        fn check<T: serde::de::DeserializeOwned + PartialEq + core::fmt::Debug>(
            bytes: &[u8],
            ours: impl FnOnce(&mut Reader<'_>) -> Result<T, Error>,
        ) {
            let mut r = Reader { rest: bytes, version: FORMAT_VERSION };
            let mine = ours(&mut r).ok().map(|v| (v, r.rest.len()));
            let theirs = postcard::take_from_bytes::<T>(bytes).ok().map(|(v, rest)| (v, rest.len()));
            assert_eq!(mine, theirs, "varint bytes {bytes:02x?}");
        }
        let mut state = 0x1234_5678_9abc_def1u64;
        for _ in 0..100_000 {
            crate::xorshift64(&mut state);
            let n = 1 + (state % 11) as usize;
            let bytes: Vec<u8> = (0..n)
                .map(|k| {
                    let b = (state >> (8 * (k % 8))) as u8 ^ (k as u8).wrapping_mul(37);
                    if k + 1 < n && !state.is_multiple_of(3) { b | 0x80 } else { b }
                })
                .collect();
            check::<u16>(&bytes, |r| r.u16());
            check::<u32>(&bytes, |r| r.varint(32).map(|v| v as u32));
            check::<u64>(&bytes, |r| r.u64());
            check::<usize>(&bytes, |r| r.len());
        }
    }

    #[test]
    fn fnv_matches_reference_vector() {
        assert_eq!(fnv1a64(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a64(b"a"), 0xaf63_dc4c_8601_ec8c);
    }
}
