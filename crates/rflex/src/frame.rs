//! The logical rFlex frame (rflex.md §2.1) and its encoding to bytes.
//!
//! ```text
//! 1B 02 | port id opcode N | payload (N bytes) | XOR | 1B 03
//! ```
//!
//! The checksum is the XOR of port, id, opcode, N and every payload byte; it is computed
//! over the logical (un-stuffed) bytes.

/// Start-of-frame and end-of-frame markers, and the escape byte they share.
pub const ESCAPE: u8 = 0x1B;
pub const START: u8 = 0x02;
pub const END: u8 = 0x03;
/// The filler a stuffing controller sends after a literal 0x1B (rflex.md §2.2).
pub const STUFFED: u8 = 0x00;

/// Bytes of a frame that are not payload: marker pair, four header bytes, checksum,
/// marker pair.
pub const OVERHEAD_BYTES: usize = 9;
/// The length byte caps the payload.
pub const MAX_PAYLOAD_BYTES: usize = 255;

/// The controller's modules (rflex.md §3.1).
pub mod port {
    pub const SYSTEM: u8 = 1;
    pub const MOTION: u8 = 2;
    pub const JOYSTICK: u8 = 3;
    pub const SONAR: u8 = 4;
    pub const DIO: u8 = 5;
    pub const IR: u8 = 6;
}

/// One logical frame: header fields and payload, with no markers and no stuffing.
///
/// The payload lives inline (no allocation per frame), because the decoder produces
/// thousands of these a second.
#[derive(Clone, Copy)]
pub struct Frame {
    pub port: u8,
    pub id: u8,
    pub opcode: u8,
    length: u8,
    payload: [u8; MAX_PAYLOAD_BYTES],
}

/// A payload longer than the length byte can announce.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("a frame payload holds at most 255 bytes, got {0}")]
pub struct PayloadTooLong(pub usize);

impl Frame {
    /// A frame with the given header and payload.
    ///
    /// # Errors
    /// If the payload is longer than 255 bytes.
    pub fn new(port: u8, id: u8, opcode: u8, payload: &[u8]) -> Result<Self, PayloadTooLong> {
        let length = u8::try_from(payload.len()).map_err(|_| PayloadTooLong(payload.len()))?;
        let mut frame = Self {
            port,
            id,
            opcode,
            length,
            payload: [0; MAX_PAYLOAD_BYTES],
        };
        frame.payload[..payload.len()].copy_from_slice(payload);
        Ok(frame)
    }

    /// A frame whose payload is built from at most 255 bytes by construction (the codec's
    /// own commands); longer input is cut at 255 rather than panicking.
    pub(crate) fn from_parts(port: u8, id: u8, opcode: u8, payload: &[u8]) -> Self {
        let kept = &payload[..payload.len().min(MAX_PAYLOAD_BYTES)];
        match Self::new(port, id, opcode, kept) {
            Ok(frame) => frame,
            // Unreachable by the cut above; an empty frame is the harmless answer.
            Err(_) => Self {
                port,
                id,
                opcode,
                length: 0,
                payload: [0; MAX_PAYLOAD_BYTES],
            },
        }
    }

    #[must_use]
    pub fn payload(&self) -> &[u8] {
        &self.payload[..usize::from(self.length)]
    }

    /// The XOR of port, id, opcode, length and payload.
    #[must_use]
    pub fn checksum(&self) -> u8 {
        self.payload()
            .iter()
            .fold(self.port ^ self.id ^ self.opcode ^ self.length, |sum, b| {
                sum ^ b
            })
    }

    /// Bytes on the wire without stuffing, as every known host driver sends them.
    #[must_use]
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.payload().len() + OVERHEAD_BYTES);
        self.write_to(&mut out, false);
        out
    }

    /// Appends the frame's wire bytes to `out`. With `stuff`, every 0x1B between the
    /// start and end markers is followed by a 0x00, as the controller sends them.
    pub fn write_to(&self, out: &mut Vec<u8>, stuff: bool) {
        out.extend_from_slice(&[ESCAPE, START]);
        let header = [self.port, self.id, self.opcode, self.length];
        let checksum = [self.checksum()];
        for &byte in header.iter().chain(self.payload()).chain(&checksum) {
            out.push(byte);
            if stuff && byte == ESCAPE {
                out.push(STUFFED);
            }
        }
        out.extend_from_slice(&[ESCAPE, END]);
    }
}

impl PartialEq for Frame {
    fn eq(&self, other: &Self) -> bool {
        (self.port, self.id, self.opcode) == (other.port, other.id, other.opcode)
            && self.payload() == other.payload()
    }
}

impl Eq for Frame {}

impl std::fmt::Debug for Frame {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Frame")
            .field("port", &self.port)
            .field("id", &self.id)
            .field("opcode", &self.opcode)
            .field("payload", &self.payload())
            .finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_length_frames_match_the_spec_table() {
        // rflex.md §6.4.
        let brake_set = Frame::new(port::MOTION, 0, 0x0B, &[]).unwrap();
        assert_eq!(
            brake_set.to_bytes(),
            [0x1B, 0x02, 0x02, 0x00, 0x0B, 0x00, 0x09, 0x1B, 0x03]
        );
        let status = Frame::new(port::SYSTEM, 0, 0x01, &[]).unwrap();
        assert_eq!(
            status.to_bytes(),
            [0x1B, 0x02, 0x01, 0x00, 0x01, 0x00, 0x00, 0x1B, 0x03]
        );
    }

    #[test]
    fn stuffing_follows_every_escape_inside_the_frame() {
        let frame = Frame::new(port::IR, 0x1B, 0x01, &[0x1B, 0x05]).unwrap();
        let mut out = Vec::new();
        frame.write_to(&mut out, true);
        assert_eq!(
            out,
            [
                0x1B, 0x02, 0x06, 0x1B, 0x00, 0x01, 0x02, 0x1B, 0x00, 0x05, 0x00, 0x1B, 0x03
            ]
        );
    }

    #[test]
    fn an_overlong_payload_is_an_error() {
        assert_eq!(
            Frame::new(1, 0, 0, &[0; 256]).unwrap_err(),
            PayloadTooLong(256)
        );
    }
}
