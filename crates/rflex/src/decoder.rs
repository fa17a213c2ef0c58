//! The receive state machine: bytes in arbitrary chunks, frames out (rflex.md §2.2–§2.3).
//!
//! The controller appears to stuff every 0x1B inside a frame as `1B 00`, while older
//! readers assume it sends bytes verbatim; no source settles which, so the decoder can
//! insist on either or, by default, accept whichever reading of a frame checks out.

use crate::frame::{END, ESCAPE, Frame, MAX_PAYLOAD_BYTES, START, STUFFED};
use serde::Deserialize;

/// How the controller escapes a 0x1B inside a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stuffing {
    /// Accept a frame under either reading below, stuffed first.
    #[default]
    Auto,
    /// `1B 00` is a literal 0x1B, `1B 01` is dropped, `1B 03` ends the frame, `1B 02`
    /// starts a new one; any other `1B x` is kept as both bytes.
    Stuffed,
    /// Bytes are sent as they are; the length byte alone says where the frame ends.
    Verbatim,
}

/// Why bytes that started like a frame were not one.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    #[error(
        "bad checksum on a port {port} frame: computed {computed:#04x}, received {received:#04x}"
    )]
    BadChecksum {
        port: u8,
        computed: u8,
        received: u8,
    },
    /// A new start marker arrived before the frame ended: bytes were lost.
    #[error("frame cut short by a new start marker after {received_bytes} bytes")]
    Truncated { received_bytes: usize },
    /// The frame's end does not sit where its length byte says.
    #[error("frame does not end where its length byte ({announced} payload bytes) says")]
    LengthMismatch { announced: usize },
}

/// What the decoder has seen so far.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DecoderStats {
    pub frames_ok: u64,
    pub bad_checksum: u64,
    pub truncated: u64,
    pub length_mismatch: u64,
    /// Bytes outside any frame (not counting those of frames rejected above).
    pub garbage_bytes: u64,
}

/// Header bytes between the start marker and the payload: port, id, opcode, length.
const HEADER_BYTES: usize = 4;
/// The logical bytes of a frame between its markers: header, payload, checksum.
const MAX_BODY_BYTES: usize = HEADER_BYTES + MAX_PAYLOAD_BYTES + 1;

#[allow(
    clippy::large_enum_variant,
    reason = "lives on the stack for one call; boxing the frame would allocate per frame"
)]
enum Attempt {
    Frame {
        frame: Frame,
        wire_bytes: usize,
    },
    Pending,
    Dead {
        error: FrameError,
        wire_bytes: usize,
    },
}

/// Hunts frames in a byte stream fed in chunks of any size.
///
/// ```
/// use mage_rflex::{Decoder, Stuffing};
/// let mut decoder = Decoder::new(Stuffing::Auto);
/// decoder.push(&[0xFF, 0x1B, 0x02, 0x02, 0x00, 0x0B]); // garbage, then half a frame
/// assert!(decoder.next_frame().is_none());
/// decoder.push(&[0x00, 0x09, 0x1B, 0x03]);
/// let frame = decoder.next_frame().unwrap().unwrap();
/// assert_eq!((frame.port, frame.opcode), (2, 0x0B));
/// assert_eq!(decoder.stats().garbage_bytes, 1);
/// ```
#[derive(Debug, Clone)]
pub struct Decoder {
    stuffing: Stuffing,
    buffer: Vec<u8>,
    /// Bytes before this index are consumed.
    position: usize,
    /// Bytes before this index belong to a frame already counted as rejected, so the
    /// hunt that skips them does not count them as garbage too.
    rejected_until: usize,
    stats: DecoderStats,
}

impl Default for Decoder {
    fn default() -> Self {
        Self::new(Stuffing::Auto)
    }
}

impl Decoder {
    #[must_use]
    pub fn new(stuffing: Stuffing) -> Self {
        Self {
            stuffing,
            buffer: Vec::with_capacity(4096),
            position: 0,
            rejected_until: 0,
            stats: DecoderStats::default(),
        }
    }

    #[must_use]
    pub fn stats(&self) -> DecoderStats {
        self.stats
    }

    /// Bytes held back waiting for the rest of a frame (or a marker's second byte).
    #[must_use]
    pub fn pending_bytes(&self) -> usize {
        self.buffer.len() - self.position
    }

    /// Forgets any partial frame, for a fresh start after the link was lost.
    pub fn reset(&mut self) {
        self.buffer.clear();
        self.position = 0;
        self.rejected_until = 0;
    }

    /// Appends received bytes. Call [`Decoder::next_frame`] until it returns `None`.
    pub fn push(&mut self, bytes: &[u8]) {
        if self.position > 0 {
            self.buffer.drain(..self.position);
            self.rejected_until = self.rejected_until.saturating_sub(self.position);
            self.position = 0;
        }
        self.buffer.extend_from_slice(bytes);
    }

    /// The next complete frame, or an error for bytes that looked like one but were not;
    /// `None` when the buffered bytes hold no more complete frame.
    pub fn next_frame(&mut self) -> Option<Result<Frame, FrameError>> {
        let start = self.hunt()?;
        match self.attempt(start) {
            Attempt::Frame { frame, wire_bytes } => {
                self.position = start + wire_bytes;
                self.stats.frames_ok += 1;
                Some(Ok(frame))
            }
            Attempt::Pending => None,
            Attempt::Dead { error, wire_bytes } => {
                // Resume right after the start marker: a frame may begin inside the
                // rejected bytes.
                self.position = start + 1;
                self.rejected_until = self.rejected_until.max(start + wire_bytes);
                match error {
                    FrameError::BadChecksum { .. } => self.stats.bad_checksum += 1,
                    FrameError::Truncated { .. } => self.stats.truncated += 1,
                    FrameError::LengthMismatch { .. } => self.stats.length_mismatch += 1,
                }
                Some(Err(error))
            }
        }
    }

    /// Every frame and error the buffered bytes hold.
    pub fn frames(&mut self) -> impl Iterator<Item = Result<Frame, FrameError>> + '_ {
        std::iter::from_fn(|| self.next_frame())
    }

    /// Moves `position` to the next `1B 02`, counting skipped bytes as garbage.
    fn hunt(&mut self) -> Option<usize> {
        let mut index = self.position;
        let end = self.buffer.len();
        let found = loop {
            let Some(offset) = self.buffer[index..end].iter().position(|&b| b == ESCAPE) else {
                break None;
            };
            index += offset;
            match self.buffer.get(index + 1) {
                Some(&START) => break Some(index),
                Some(_) => index += 1,
                // A lone escape at the end may be the first half of a start marker.
                None => break None,
            }
        };
        let stop = match found {
            Some(start) => start,
            None if self.buffer.get(end.wrapping_sub(1)) == Some(&ESCAPE) => end - 1,
            None => end,
        };
        let counted_from = self.position.max(self.rejected_until);
        self.stats.garbage_bytes += stop.saturating_sub(counted_from) as u64;
        self.position = stop;
        found
    }

    fn attempt(&self, start: usize) -> Attempt {
        let stuffed = match self.stuffing {
            Stuffing::Verbatim => None,
            Stuffing::Auto | Stuffing::Stuffed => Some(self.attempt_stuffed(start)),
        };
        if let Some(frame @ Attempt::Frame { .. }) = stuffed {
            return frame;
        }
        let verbatim = match self.stuffing {
            Stuffing::Stuffed => None,
            Stuffing::Auto | Stuffing::Verbatim => Some(self.attempt_verbatim(start)),
        };
        if let Some(frame @ Attempt::Frame { .. }) = verbatim {
            return frame;
        }
        // The stuffed reading has failed while the verbatim one waits for more bytes (a
        // cut-off frame, or a damaged length byte that announces more than was sent): if a
        // whole frame already sits at the next start marker, waiting would only delay it.
        if let (Some(Attempt::Dead { error, .. }), Some(Attempt::Pending)) = (&stuffed, &verbatim)
            && let Some(inner) = self.next_start_after(start)
            && (matches!(self.attempt_stuffed(inner), Attempt::Frame { .. })
                || matches!(self.attempt_verbatim(inner), Attempt::Frame { .. }))
        {
            return Attempt::Dead {
                error: *error,
                wire_bytes: inner - start,
            };
        }
        match (stuffed, verbatim) {
            (Some(Attempt::Pending), _) | (_, Some(Attempt::Pending)) => Attempt::Pending,
            (Some(first), None) | (None, Some(first)) => first,
            (Some(first), Some(second)) => worse_of(first, second),
            (None, None) => Attempt::Pending,
        }
    }

    /// The next `1B 02` after the one at `start`.
    fn next_start_after(&self, start: usize) -> Option<usize> {
        let from = start + 2;
        self.buffer
            .get(from..)?
            .windows(2)
            .position(|pair| pair == [ESCAPE, START])
            .map(|offset| from + offset)
    }

    fn attempt_stuffed(&self, start: usize) -> Attempt {
        let bytes = &self.buffer;
        // Room for one two-byte escape past the longest body, which the check below rejects.
        let mut body = [0_u8; MAX_BODY_BYTES + 2];
        let mut filled = 0;
        let mut index = start + 2;
        let dead = |error, index: usize| Attempt::Dead {
            error,
            wire_bytes: index - start,
        };
        loop {
            let Some(&byte) = bytes.get(index) else {
                return Attempt::Pending;
            };
            if byte == ESCAPE {
                let Some(&next) = bytes.get(index + 1) else {
                    return Attempt::Pending;
                };
                index += 2;
                match next {
                    STUFFED => {
                        body[filled] = ESCAPE;
                        filled += 1;
                    }
                    0x01 => {}
                    END => return finish(&body[..filled], index - start),
                    START => {
                        return dead(
                            FrameError::Truncated {
                                received_bytes: index - 2 - start,
                            },
                            index - 2,
                        );
                    }
                    other => {
                        body[filled] = ESCAPE;
                        body[filled + 1] = other;
                        filled += 2;
                    }
                }
            } else {
                // Copy the run of ordinary bytes up to the next escape at once, but never
                // past one byte beyond the longest body the header allows, so that the
                // length check below fires where it would byte by byte.
                let most = if filled < HEADER_BYTES {
                    HEADER_BYTES - filled
                } else {
                    HEADER_BYTES + usize::from(body[HEADER_BYTES - 1]) + 2 - filled
                };
                let rest = &bytes[index..];
                let window = &rest[..rest.len().min(most)];
                let run = window
                    .iter()
                    .position(|&b| b == ESCAPE)
                    .unwrap_or(window.len());
                body[filled..filled + run].copy_from_slice(&window[..run]);
                filled += run;
                index += run;
                debug_assert!(byte != ESCAPE && run >= 1);
            }
            let announced = if filled > HEADER_BYTES - 1 {
                usize::from(body[HEADER_BYTES - 1])
            } else {
                MAX_PAYLOAD_BYTES
            };
            if filled > HEADER_BYTES + announced + 1 {
                return dead(FrameError::LengthMismatch { announced }, index);
            }
        }
    }

    fn attempt_verbatim(&self, start: usize) -> Attempt {
        let bytes = &self.buffer[start..];
        let Some(&length) = bytes.get(2 + HEADER_BYTES - 1) else {
            return Attempt::Pending;
        };
        let body_bytes = HEADER_BYTES + usize::from(length) + 1;
        let wire_bytes = body_bytes + 4;
        if bytes.len() < wire_bytes {
            return Attempt::Pending;
        }
        if bytes[wire_bytes - 2..wire_bytes] != [ESCAPE, END] {
            return Attempt::Dead {
                error: FrameError::LengthMismatch {
                    announced: usize::from(length),
                },
                wire_bytes,
            };
        }
        finish(&bytes[2..2 + body_bytes], wire_bytes)
    }
}

/// Checks a body's length and checksum and makes the frame.
fn finish(body: &[u8], wire_bytes: usize) -> Attempt {
    let dead = |error| Attempt::Dead { error, wire_bytes };
    let Some((&received, covered)) = body.split_last() else {
        return dead(FrameError::LengthMismatch { announced: 0 });
    };
    let Some(&[port, id, opcode, length]) = covered.first_chunk::<HEADER_BYTES>() else {
        return dead(FrameError::LengthMismatch { announced: 0 });
    };
    let payload = &covered[HEADER_BYTES..];
    if payload.len() != usize::from(length) {
        return dead(FrameError::LengthMismatch {
            announced: usize::from(length),
        });
    }
    let computed = covered.iter().fold(0, |sum, b| sum ^ b);
    if computed != received {
        return dead(FrameError::BadChecksum {
            port,
            computed,
            received,
        });
    }
    Attempt::Frame {
        frame: Frame::from_parts(port, id, opcode, payload),
        wire_bytes,
    }
}

/// Of two rejections, the one that tells more: a checksum failure means the frame was
/// whole but damaged; a truncation means bytes were lost.
fn worse_of(first: Attempt, second: Attempt) -> Attempt {
    let rank = |attempt: &Attempt| match attempt {
        Attempt::Dead {
            error: FrameError::BadChecksum { .. },
            ..
        } => 0,
        Attempt::Dead {
            error: FrameError::Truncated { .. },
            ..
        } => 1,
        _ => 2,
    };
    let extent = |attempt: &Attempt| match attempt {
        Attempt::Dead { wire_bytes, .. } => *wire_bytes,
        _ => 0,
    };
    let longest = extent(&first).max(extent(&second));
    let chosen = if rank(&first) <= rank(&second) {
        first
    } else {
        second
    };
    match chosen {
        Attempt::Dead { error, .. } => Attempt::Dead {
            error,
            wire_bytes: longest,
        },
        other => other,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::port;

    fn decode_all(decoder: &mut Decoder) -> Vec<Result<Frame, FrameError>> {
        decoder.frames().collect()
    }

    /// rflex.md §6.7: the Magellan two-bank IR report whose length byte is 0x1B.
    const IR_LOGICAL: [u8; 36] = [
        0x1B, 0x02, 0x06, 0x3C, 0x01, 0x1B, 0x02, 0x00, 0x01, 0x23, 0x45, 0x64, 0x65, 0x66, 0x67,
        0x68, 0x69, 0x6A, 0x6B, 0x80, 0x00, 0x01, 0x23, 0x45, 0x6C, 0x6D, 0x6E, 0x6F, 0x70, 0x71,
        0x72, 0x73, 0x80, 0x22, 0x1B, 0x03,
    ];

    fn ir_wire() -> Vec<u8> {
        let mut wire = IR_LOGICAL[..6].to_vec();
        wire.push(0x00);
        wire.extend_from_slice(&IR_LOGICAL[6..]);
        wire
    }

    #[test]
    fn the_stuffed_ir_report_of_the_spec_decodes_in_auto_and_stuffed_modes() {
        for stuffing in [Stuffing::Auto, Stuffing::Stuffed] {
            let mut decoder = Decoder::new(stuffing);
            decoder.push(&ir_wire());
            let frames = decode_all(&mut decoder);
            assert_eq!(frames.len(), 1, "{stuffing:?}");
            let frame = frames[0].as_ref().unwrap();
            assert_eq!((frame.port, frame.id, frame.opcode), (port::IR, 0x3C, 1));
            assert_eq!(frame.payload().len(), 27);
            assert_eq!(frame.payload()[0], 2);
        }
    }

    #[test]
    fn the_unstuffed_ir_report_decodes_in_auto_and_verbatim_modes() {
        for stuffing in [Stuffing::Auto, Stuffing::Verbatim] {
            let mut decoder = Decoder::new(stuffing);
            decoder.push(&IR_LOGICAL);
            let frames = decode_all(&mut decoder);
            assert_eq!(frames.len(), 1, "{stuffing:?}");
            assert_eq!(frames[0].as_ref().unwrap().payload().len(), 27);
        }
    }

    #[test]
    fn verbatim_mode_rejects_the_stuffed_report() {
        let mut decoder = Decoder::new(Stuffing::Verbatim);
        decoder.push(&ir_wire());
        let frames = decode_all(&mut decoder);
        assert!(frames.iter().all(Result::is_err));
        assert_eq!(decoder.stats().frames_ok, 0);
    }

    #[test]
    fn a_frame_split_byte_by_byte_is_kept_across_pushes() {
        let mut decoder = Decoder::default();
        let wire = ir_wire();
        let (last, head) = wire.split_last().unwrap();
        for byte in head {
            decoder.push(std::slice::from_ref(byte));
            assert!(decoder.next_frame().is_none());
        }
        decoder.push(std::slice::from_ref(last));
        assert!(decoder.next_frame().unwrap().is_ok());
        assert_eq!(decoder.stats().garbage_bytes, 0);
    }

    #[test]
    fn a_bad_checksum_is_counted_and_the_next_frame_still_decodes() {
        let mut wire = vec![0x1B, 0x02, 0x02, 0x00, 0x0B, 0x00, 0x0A, 0x1B, 0x03];
        wire.extend_from_slice(&[0x1B, 0x02, 0x02, 0x00, 0x0C, 0x00, 0x0E, 0x1B, 0x03]);
        let mut decoder = Decoder::default();
        decoder.push(&wire);
        let frames = decode_all(&mut decoder);
        assert!(matches!(
            frames[0],
            Err(FrameError::BadChecksum {
                port: 2,
                computed: 0x09,
                received: 0x0A
            })
        ));
        assert_eq!(frames[1].as_ref().unwrap().opcode, 0x0C);
        let stats = decoder.stats();
        assert_eq!((stats.bad_checksum, stats.frames_ok), (1, 1));
        assert_eq!(stats.garbage_bytes, 0);
    }

    #[test]
    fn a_frame_cut_by_a_new_start_is_counted_as_truncated() {
        let mut wire = vec![0xAA, 0x1B, 0x02, 0x02, 0x38, 0x21, 0x19, 0x00, 0x00];
        wire.extend_from_slice(&[0x1B, 0x02, 0x02, 0x00, 0x0C, 0x00, 0x0E, 0x1B, 0x03]);
        let mut decoder = Decoder::new(Stuffing::Stuffed);
        decoder.push(&wire);
        let frames = decode_all(&mut decoder);
        assert!(matches!(frames[0], Err(FrameError::Truncated { .. })));
        assert_eq!(frames[1].as_ref().unwrap().opcode, 0x0C);
        let stats = decoder.stats();
        assert_eq!(
            (stats.truncated, stats.frames_ok, stats.garbage_bytes),
            (1, 1, 1)
        );
    }

    #[test]
    fn auto_mode_does_not_hold_a_whole_frame_behind_a_cut_one() {
        // The cut-off frame announces 25 bytes; a verbatim reader would wait for them.
        let mut wire = vec![0x1B, 0x02, 0x02, 0x38, 0x21, 0x19, 0x00, 0x00];
        wire.extend_from_slice(&[0x1B, 0x02, 0x02, 0x00, 0x0C, 0x00, 0x0E, 0x1B, 0x03]);
        let mut decoder = Decoder::new(Stuffing::Auto);
        decoder.push(&wire);
        let frames = decode_all(&mut decoder);
        assert!(matches!(frames[0], Err(FrameError::Truncated { .. })));
        assert_eq!(frames[1].as_ref().unwrap().opcode, 0x0C);
        assert_eq!(decoder.pending_bytes(), 0);
    }

    #[test]
    fn garbage_alone_yields_nothing_and_is_counted() {
        let mut decoder = Decoder::default();
        decoder.push(&[0x00, 0x1B, 0x1B, 0x05, 0x03, 0x1B]);
        assert!(decoder.next_frame().is_none());
        // The trailing escape may start a frame: held back, not yet garbage.
        assert_eq!(decoder.stats().garbage_bytes, 5);
        assert_eq!(decoder.pending_bytes(), 1);
        decoder.push(&[0x02, 0x01, 0x00, 0x01, 0x00, 0x00, 0x1B, 0x03]);
        assert!(decoder.next_frame().unwrap().is_ok());
    }
}
