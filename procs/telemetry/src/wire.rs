//! MAVLink 2 framing on the wire: splitting a datagram into frames, checking the CRC and
//! the signature, and encoding (optionally signed) frames for the emulator and the tests.
//!
//! Only MAVLink 2 with the standard incompatibility flags is accepted (`0x01` signed);
//! MAVLink 1 frames and unknown flags (e.g. the `mavlink` crate's non-standard 32-bit
//! system id flag) are rejected, so every accepted frame has a 9-byte header.

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::{MAVLinkV2MessageRaw, MavHeader, Message};

/// Start byte of a MAVLink 2 frame.
pub const STX_V2: u8 = 0xFD;
/// Start byte of a MAVLink 1 frame.
pub const STX_V1: u8 = 0xFE;
/// Incompatibility flag: the frame is signed.
pub const IFLAG_SIGNED: u8 = 0x01;
/// Header bytes after the start byte.
pub const HEADER_LEN: usize = 9;
/// Signature bytes (link id, 48-bit timestamp, 48-bit value).
pub const SIGNATURE_LEN: usize = 13;
/// The smallest frame: start byte, header, empty payload, CRC.
pub const MIN_FRAME: usize = 1 + HEADER_LEN + 2;
/// The largest frame: 255 payload bytes and a signature.
pub const MAX_FRAME: usize = MIN_FRAME + 255 + SIGNATURE_LEN;

/// Why the start of a buffer is not a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameError {
    /// Does not start with a MAVLink start byte.
    Garbage,
    /// A MAVLink 1 frame.
    Mavlink1,
    /// Shorter than the frame its header announces.
    Truncated,
    /// Unsupported incompatibility flags.
    BadFlags,
}

/// One frame, borrowed from the datagram.
#[derive(Debug, Clone, Copy)]
pub struct Frame<'a> {
    /// The whole frame, start byte to signature.
    pub raw: &'a [u8],
    /// Packet sequence number.
    pub seq: u8,
    /// System id.
    pub sysid: u8,
    /// Component id.
    pub compid: u8,
    /// Message id (24 bits).
    pub msgid: u32,
    /// The (possibly zero-truncated) payload.
    pub payload: &'a [u8],
    /// The CRC field.
    pub crc: u16,
    /// The signature, if signed.
    pub signature: Option<Signature>,
}

/// The signature block of a signed frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Signature {
    /// Link id of the signing stream.
    pub link_id: u8,
    /// Timestamp, 10 µs units since 2015-01-01.
    pub timestamp: u64,
    /// The first 6 bytes of SHA-256(key ‖ frame ‖ link id ‖ timestamp).
    pub value: [u8; 6],
}

/// Splits the first frame off `buf`: the frame and the rest of the buffer.
pub fn split_frame(buf: &[u8]) -> Result<(Frame<'_>, &[u8]), FrameError> {
    match buf.first() {
        Some(&STX_V2) => {}
        Some(&STX_V1) => return Err(FrameError::Mavlink1),
        _ => return Err(FrameError::Garbage),
    }
    if buf.len() < MIN_FRAME {
        return Err(FrameError::Truncated);
    }
    let len = usize::from(buf[1]);
    let incompat = buf[2];
    if incompat & !IFLAG_SIGNED != 0 {
        return Err(FrameError::BadFlags);
    }
    let signed = incompat & IFLAG_SIGNED != 0;
    let total = MIN_FRAME + len + if signed { SIGNATURE_LEN } else { 0 };
    if buf.len() < total {
        return Err(FrameError::Truncated);
    }
    let (raw, rest) = buf.split_at(total);
    let body_end = 1 + HEADER_LEN + len;
    let crc = u16::from_le_bytes([raw[body_end], raw[body_end + 1]]);
    let signature = signed.then(|| {
        let s = &raw[body_end + 2..];
        let mut ts = [0u8; 8];
        ts[..6].copy_from_slice(&s[1..7]);
        let mut value = [0u8; 6];
        value.copy_from_slice(&s[7..13]);
        Signature {
            link_id: s[0],
            timestamp: u64::from_le_bytes(ts),
            value,
        }
    });
    Ok((
        Frame {
            raw,
            seq: raw[4],
            sysid: raw[5],
            compid: raw[6],
            msgid: u32::from_le_bytes([raw[7], raw[8], raw[9], 0]),
            payload: &raw[1 + HEADER_LEN..body_end],
            crc,
            signature,
        },
        rest,
    ))
}

impl Frame<'_> {
    /// Whether the CRC matches with the message's CRC extra byte.
    pub fn crc_ok(&self, extra_crc: u8) -> bool {
        let body_end = 1 + HEADER_LEN + self.payload.len();
        mavlink::calculate_crc(&self.raw[1..body_end], extra_crc) == self.crc
    }

    /// The signature value this frame should carry under `key`.
    pub fn expected_signature(&self, key: &[u8; 32]) -> [u8; 6] {
        let mut buf = [0u8; mavlink::consts::MAX_FRAME_SIZE];
        let n = self.raw.len().min(buf.len());
        buf[..n].copy_from_slice(&self.raw[..n]);
        let raw = MAVLinkV2MessageRaw::from_bytes_unparsed(buf);
        let mut out = [0u8; 6];
        raw.calculate_signature(key, &mut out);
        out
    }
}

/// The CRC extra byte of a message id of the `ardupilotmega` dialect, `None` if the id is
/// not in the dialect.
pub fn extra_crc(msgid: u32) -> Option<u8> {
    MavMessage::default_message_from_id(msgid).map(|_| MavMessage::extra_crc(msgid))
}

/// Signs outgoing frames: a key, a link id and a strictly increasing timestamp.
#[derive(Debug, Clone)]
pub struct Signer {
    key: [u8; 32],
    link_id: u8,
    timestamp: u64,
}

/// The MAVLink signing timestamp now: 10 µs units since 2015-01-01 00:00 UTC.
pub fn signing_timestamp_now() -> u64 {
    let us = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_micros());
    (us.saturating_sub(1_420_070_400_000_000) / 10) as u64
}

impl Signer {
    /// A signer for stream `link_id`.
    pub fn new(key: [u8; 32], link_id: u8) -> Self {
        Self {
            key,
            link_id,
            timestamp: 0,
        }
    }

    /// The next timestamp (wall clock, but always above the previous one).
    fn next_timestamp(&mut self) -> u64 {
        self.timestamp = signing_timestamp_now().max(self.timestamp + 1);
        self.timestamp
    }
}

/// Appends one MAVLink 2 frame of `msg` from (`sysid`, `compid`) with sequence `seq` to
/// `out`, signed if a signer is given.
pub fn encode(
    msg: &MavMessage,
    sysid: u8,
    compid: u8,
    seq: u8,
    signer: Option<&mut Signer>,
    out: &mut Vec<u8>,
) {
    let header = MavHeader {
        system_id: u32::from(sysid),
        component_id: compid,
        sequence: seq,
    };
    let mut raw = MAVLinkV2MessageRaw::new();
    match signer {
        None => raw.serialize_message(header, msg),
        Some(s) => {
            raw.serialize_message_for_signing(header, msg);
            *raw.signature_link_id_mut() = s.link_id;
            let ts = s.next_timestamp().to_le_bytes();
            raw.signature_timestamp_bytes_mut().copy_from_slice(&ts[..6]);
            let mut value = [0u8; 6];
            raw.calculate_signature(&s.key, &mut value);
            raw.signature_value_mut().copy_from_slice(&value);
        }
    }
    out.extend_from_slice(raw.raw_bytes());
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::ardupilotmega::HEARTBEAT_DATA;

    #[test]
    fn encoded_frames_split_back_with_valid_crc_and_signature() {
        let msg = MavMessage::HEARTBEAT(HEARTBEAT_DATA::default());
        let mut buf = Vec::new();
        encode(&msg, 7, 1, 42, None, &mut buf);
        let mut signer = Signer::new([9; 32], 3);
        encode(&msg, 8, 1, 43, Some(&mut signer), &mut buf);
        let (f, rest) = split_frame(&buf).unwrap();
        assert_eq!((f.sysid, f.compid, f.seq, f.msgid), (7, 1, 42, 0));
        assert!(f.crc_ok(extra_crc(0).unwrap()));
        assert!(f.signature.is_none());
        let (g, rest) = split_frame(rest).unwrap();
        assert!(rest.is_empty());
        let sig = g.signature.unwrap();
        assert_eq!(sig.link_id, 3);
        assert_eq!(g.expected_signature(&[9; 32]), sig.value);
        assert_ne!(g.expected_signature(&[8; 32]), sig.value);
        assert_eq!(split_frame(&buf[..5]).unwrap_err(), FrameError::Truncated);
        assert_eq!(split_frame(b"hello").unwrap_err(), FrameError::Garbage);
        assert_eq!(split_frame(&[]).unwrap_err(), FrameError::Garbage);
        assert!(extra_crc(0xFF_FFFF).is_none());
    }
}
