//! The processor-in-the-loop link: framed, checksummed messages between the host's simulator and
//! the firmware over a serial line.
//!
//! A frame is the postcard encoding of one message followed by the CRC-32 of those bytes (little
//! endian, `shared-model`'s CRC), COBS-encoded so that it contains no zero byte, and then a zero
//! byte as its delimiter. A receiver that loses bytes or sees noise resynchronises at the next
//! zero; a frame that does not decode, fails its checksum or overflows the buffer is reported as
//! a [`LinkError`], never acted on. The same code frames both directions, on the host and on the
//! target, so the two ends cannot disagree about the format.
//!
//! The session: the host sends [`ToFirmware::Hello`], the firmware answers [`ToHost::Ready`] with
//! the checksum of the model it embeds (the host refuses to run against another model); then one
//! [`ToFirmware::Decide`] per control step, each answered by one [`ToHost::Decision`] with the
//! same sequence number; [`ToFirmware::Bye`] ends it with [`ToHost::Summary`]. A corrupt frame or
//! a gap in the sequence numbers is answered by a decision with status [`LINK_FAULT`] and the
//! fail-safe action, and counted.

use heapless::Vec;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::{MAX_ACT_DIM, MAX_OBS_DIM};

/// The longest frame on the wire, delimiter included.
pub const MAX_FRAME: usize = 512;
/// The longest message before framing.
const MAX_MESSAGE: usize = MAX_FRAME - 8;

/// [`LinkDecision::status`] of a decision the firmware could not make because the request was
/// lost or corrupt: the action is the fail-safe one.
pub const LINK_FAULT: u8 = b'L';

/// Why a frame was not accepted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkError {
    /// The frame is longer than [`MAX_FRAME`].
    Overflow,
    /// The bytes are not valid COBS.
    Framing,
    /// The checksum does not match.
    Checksum,
    /// The checksummed bytes are not a message.
    Decode,
    /// The message does not fit a frame.
    Encode,
}

/// Host to firmware.
// A request is decoded into one stack slot per step, whatever its kind; boxing the large
// variant would need the heap the firmware does not have.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum ToFirmware {
    /// Open the session.
    Hello,
    /// Decide one step.
    Decide {
        /// Step number, counting from 0 in the session.
        seq: u32,
        /// The observation.
        obs: Vec<f32, MAX_OBS_DIM>,
        /// The task policy's proposed action (after any perturbation).
        proposed: Vec<f32, MAX_ACT_DIM>,
    },
    /// Close the session.
    Bye,
}

/// One decision as the firmware made it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LinkDecision {
    /// The request's sequence number (for [`LINK_FAULT`], the one expected).
    pub seq: u32,
    /// [`crate::Status::code`], or [`LINK_FAULT`].
    pub status: u8,
    /// The critic's fixed-point value, when it ran.
    pub q_fixed: Option<i32>,
    /// The action to actuate.
    pub action: Vec<f32, MAX_ACT_DIM>,
    /// Clock ticks the decision took.
    pub ticks: u32,
}

impl LinkDecision {
    /// Which policy the action came from: [`crate::Status::code`] read back; every fail-safe
    /// outcome ([`LINK_FAULT`] included) is [`Source::FailSafe`](crate::Source::FailSafe).
    pub fn source(&self) -> crate::Source {
        match self.status {
            b'T' => crate::Source::Task,
            b'S' => crate::Source::Safety,
            b'B' => crate::Source::Blended,
            b'R' => crate::Source::Retreat,
            _ => crate::Source::FailSafe,
        }
    }
}

/// Firmware to host.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum ToHost {
    /// The answer to [`ToFirmware::Hello`].
    Ready {
        /// CRC-32 of the embedded model file without its trailer (the file's own checksum).
        model_crc: u32,
        /// Whether the model passed boot validation.
        model_valid: bool,
    },
    /// The answer to one [`ToFirmware::Decide`].
    Decision(LinkDecision),
    /// The answer to [`ToFirmware::Bye`].
    Summary {
        /// Decisions made.
        decisions: u32,
        /// Frames that were corrupt or lost.
        link_faults: u32,
        /// The worst decision's clock ticks.
        worst_ticks: u32,
    },
}

/// Frame `message` into `out`; returns the frame's length, delimiter included.
pub fn encode<T: Serialize>(message: &T, out: &mut [u8; MAX_FRAME]) -> Result<usize, LinkError> {
    let mut raw = [0u8; MAX_MESSAGE];
    let used = postcard::to_slice(message, &mut raw).map_err(|_| LinkError::Encode)?.len();
    let crc = shared_model::contract::crc32(raw.get(..used).ok_or(LinkError::Encode)?);
    let body = raw.get_mut(..used.checked_add(4).ok_or(LinkError::Encode)?).ok_or(LinkError::Encode)?;
    let (_, tail) = body.split_at_mut(used);
    tail.copy_from_slice(&crc.to_le_bytes());
    // One byte is kept for the delimiter.
    let (room, _) = out.split_at_mut(MAX_FRAME.saturating_sub(1));
    let n = cobs::try_encode(body, room).map_err(|_| LinkError::Encode)?;
    *out.get_mut(n).ok_or(LinkError::Encode)? = 0;
    n.checked_add(1).ok_or(LinkError::Encode)
}

/// Decode one frame (without its delimiter) in place.
pub fn decode<T: DeserializeOwned>(frame: &mut [u8]) -> Result<T, LinkError> {
    let n = cobs::decode_in_place(frame).map_err(|_| LinkError::Framing)?;
    let body = frame.get(..n).ok_or(LinkError::Framing)?;
    let split = n.checked_sub(4).ok_or(LinkError::Framing)?;
    let (message, crc) = body.split_at(split);
    let crc = u32::from_le_bytes(crc.try_into().map_err(|_| LinkError::Framing)?);
    if shared_model::contract::crc32(message) != crc {
        return Err(LinkError::Checksum);
    }
    postcard::from_bytes(message).map_err(|_| LinkError::Decode)
}

/// Collects bytes into frames at each zero delimiter.
pub struct FrameReader {
    buf: [u8; MAX_FRAME],
    len: usize,
    overflowed: bool,
}

impl Default for FrameReader {
    fn default() -> Self {
        Self::new()
    }
}

impl FrameReader {
    /// An empty reader.
    pub const fn new() -> Self {
        Self { buf: [0; MAX_FRAME], len: 0, overflowed: false }
    }

    /// Take one byte; at a delimiter, the message of the frame it ends (or why there is none).
    /// Empty frames (two delimiters in a row) are skipped.
    pub fn push<T: DeserializeOwned>(&mut self, byte: u8) -> Option<Result<T, LinkError>> {
        if byte != 0 {
            match self.buf.get_mut(self.len) {
                Some(slot) => {
                    *slot = byte;
                    self.len = self.len.saturating_add(1);
                }
                None => self.overflowed = true,
            }
            return None;
        }
        let (len, overflowed) = (self.len, self.overflowed);
        (self.len, self.overflowed) = (0, false);
        if overflowed {
            return Some(Err(LinkError::Overflow));
        }
        if len == 0 {
            return None;
        }
        Some(self.buf.get_mut(..len).map_or(Err(LinkError::Overflow), |frame| decode(frame)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(seq: u32) -> ToFirmware {
        ToFirmware::Decide {
            seq,
            obs: Vec::from_slice(&[-30.5, 1.25]).unwrap(),
            proposed: Vec::from_slice(&[0.5, -f32::MAX]).unwrap(),
        }
    }

    fn frame(message: &impl Serialize) -> std::vec::Vec<u8> {
        let mut out = [0u8; MAX_FRAME];
        let n = encode(message, &mut out).unwrap();
        out[..n].to_vec()
    }

    fn read_all<T: DeserializeOwned>(bytes: &[u8]) -> std::vec::Vec<Result<T, LinkError>> {
        let mut reader = FrameReader::new();
        bytes.iter().filter_map(|&b| reader.push(b)).collect()
    }

    #[test]
    fn messages_round_trip_and_frames_hold_no_zero_but_the_last() {
        let decision = ToHost::Decision(LinkDecision {
            seq: 7,
            status: b'S',
            q_fixed: Some(-123_456),
            action: Vec::from_slice(&[0.0, -1.0]).unwrap(),
            ticks: 518,
        });
        for bytes in
            [frame(&request(u32::MAX)), frame(&decision), frame(&ToHost::Ready { model_crc: 0, model_valid: true })]
        {
            assert_eq!(bytes.iter().filter(|&&b| b == 0).count(), 1);
            assert_eq!(bytes.last(), Some(&0));
        }
        let stream = [frame(&request(1)), vec![0, 0], frame(&request(2))].concat();
        assert_eq!(read_all::<ToFirmware>(&stream), vec![Ok(request(1)), Ok(request(2))]);
        assert_eq!(read_all::<ToHost>(&frame(&decision)), vec![Ok(decision)]);
    }

    /// Every single-bit flip of a frame is refused (or, flipping a byte to 0, splits it into
    /// pieces that are refused), and the reader finds the next frame.
    #[test]
    fn corrupt_frames_are_refused_and_the_next_one_is_read() {
        let good = frame(&request(3));
        for byte in 0..good.len() - 1 {
            for bit in 0..8 {
                let mut bad = good.clone();
                bad[byte] ^= 1 << bit;
                let got = read_all::<ToFirmware>(&[bad, frame(&request(4))].concat());
                assert_eq!(got.last(), Some(&Ok(request(4))), "byte {byte} bit {bit}");
                assert!(got[..got.len() - 1].iter().all(Result::is_err), "byte {byte} bit {bit}: {got:?}");
            }
        }
    }

    #[test]
    fn overlong_and_truncated_frames_are_errors() {
        let long = [vec![1u8; MAX_FRAME + 5], vec![0]].concat();
        assert_eq!(read_all::<ToFirmware>(&long), vec![Err(LinkError::Overflow)]);
        let good = frame(&request(5));
        let cut = [&good[..good.len() / 2], &[0]].concat();
        assert!(read_all::<ToFirmware>(&cut)[0].is_err());
    }
}
