//! The frame socket: camera frames over a local stream socket, from `mage emulate` (the
//! server, rendering the simulated camera) to `mage robot --camera unix:PATH` (the
//! client, publishing them as if a grabber had captured them).
//!
//! Each frame is a fixed header and its pixels, all integers big-endian:
//!
//! ```text
//!   offset  size  field
//!        0     4  magic "MAGF"
//!        4     1  version = 1
//!        5     1  pixel format (0 = RGB8, row-major, no padding)
//!        6     2  width in pixels   (1 … 4096)
//!        8     2  height in pixels  (1 … 4096)
//!       10     8  capture time, ns on the sender's clock (informational: the receiver
//!                 stamps a frame on its own run clock when it arrives)
//!       18     4  payload length in bytes (= width × height × 3)
//!       22     …  payload
//! ```
//!
//! The stream has no checksum: it is a local socket, and a header that does not parse
//! is a peer that is not speaking this protocol, or a bug. The [`FrameDecoder`] rejects
//! it with a typed error naming the field, and then resynchronises on the next magic, so
//! one bad frame costs only itself.
//!
//! ```
//! use mage_ptz::socket::{FrameDecoder, write_frame};
//! let image = image::RgbImage::from_pixel(4, 3, image::Rgb([10, 200, 30]));
//! let mut bytes = Vec::new();
//! write_frame(&mut bytes, &image, 1_500_000_000);
//! let mut decoder = FrameDecoder::new();
//! decoder.push(&bytes);
//! let frame = decoder.next_frame().expect("a whole frame")?;
//! assert_eq!((frame.capture_ns, frame.image.dimensions()), (1_500_000_000, (4, 3)));
//! assert!(decoder.next_frame().is_none());
//! # Ok::<(), mage_ptz::socket::SocketError>(())
//! ```

use image::RgbImage;

/// The first four bytes of every frame.
pub const MAGIC: [u8; 4] = *b"MAGF";
/// The layout above.
pub const VERSION: u8 = 1;
/// Bytes before the payload.
pub const HEADER_LEN: usize = 22;
/// Largest width or height accepted, so a corrupt header cannot ask for gigabytes.
pub const MAX_SIDE_PX: u16 = 4096;
/// Bytes per pixel of [`PixelFormat::Rgb8`].
const RGB8_BYTES_PER_PIXEL: usize = 3;

/// How the payload's pixels are laid out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum PixelFormat {
    /// Red, green, blue, one byte each, rows top to bottom, no padding.
    Rgb8 = 0,
}

impl PixelFormat {
    fn from_wire(code: u8) -> Option<Self> {
        (code == Self::Rgb8 as u8).then_some(Self::Rgb8)
    }
}

/// One frame off the socket.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SocketFrame {
    pub image: RgbImage,
    /// The sender's capture time, in its own clock's nanoseconds.
    pub capture_ns: u64,
}

/// Why bytes off the socket are not a frame. Each names what was wrong.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SocketError {
    #[error("{bytes} bytes before a frame's magic were skipped")]
    Garbage { bytes: usize },
    #[error("frame version {found} is not {VERSION}")]
    UnknownVersion { found: u8 },
    #[error("pixel format {found} is not 0 (RGB8)")]
    UnknownPixelFormat { found: u8 },
    #[error("frame size {width} × {height} is outside 1 … {MAX_SIDE_PX} on a side")]
    BadSize { width: u16, height: u16 },
    #[error(
        "a {width} × {height} RGB8 frame has {expected} payload bytes, the header says {found}"
    )]
    LengthMismatch {
        width: u16,
        height: u16,
        expected: u64,
        found: u32,
    },
}

/// Appends one frame (header and pixels) to `out`. An image wider or taller than
/// [`MAX_SIDE_PX`] cannot be carried: its header then says a size every decoder rejects,
/// rather than one that would misread the pixels.
pub fn write_frame(out: &mut Vec<u8>, image: &RgbImage, capture_ns: u64) {
    let side = |pixels: u32| u16::try_from(pixels).unwrap_or(u16::MAX);
    let (width, height) = (side(image.width()), side(image.height()));
    let payload = image.as_raw();
    let length = u32::try_from(payload.len()).unwrap_or(u32::MAX);
    out.reserve(HEADER_LEN + payload.len());
    out.extend_from_slice(&MAGIC);
    out.push(VERSION);
    out.push(PixelFormat::Rgb8 as u8);
    out.extend_from_slice(&width.to_be_bytes());
    out.extend_from_slice(&height.to_be_bytes());
    out.extend_from_slice(&capture_ns.to_be_bytes());
    out.extend_from_slice(&length.to_be_bytes());
    out.extend_from_slice(payload);
}

/// A header that parsed and fits the bounds: the payload it announces.
#[derive(Debug, Clone, Copy)]
struct Header {
    width: u16,
    height: u16,
    capture_ns: u64,
    payload_len: usize,
}

/// What the decoder has seen, for a link's counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SocketStats {
    pub frames_ok: u64,
    pub frames_bad: u64,
    pub garbage_bytes: u64,
}

/// Turns arbitrary chunks of a byte stream into frames: [`FrameDecoder::push`] what
/// arrives, then take [`FrameDecoder::next_frame`] until it says `None` (more bytes
/// needed). Memory is bounded by one largest frame plus one read.
#[derive(Debug, Default)]
pub struct FrameDecoder {
    buffer: Vec<u8>,
    /// Bytes of `buffer` already consumed; dropped in one go, not one frame at a time.
    start: usize,
    /// The header of the frame whose payload is awaited.
    pending: Option<Header>,
    stats: SocketStats,
}

impl FrameDecoder {
    #[must_use]
    pub fn new() -> Self {
        Self::default()
    }

    /// Appends bytes read from the stream.
    pub fn push(&mut self, bytes: &[u8]) {
        if self.start > 0 && self.start >= self.buffer.len() / 2 {
            self.buffer.drain(..self.start);
            self.start = 0;
        }
        self.buffer.extend_from_slice(bytes);
    }

    #[must_use]
    pub fn stats(&self) -> SocketStats {
        self.stats
    }

    /// Bytes held that are not yet part of a returned frame.
    #[must_use]
    pub fn buffered(&self) -> usize {
        self.buffer.len() - self.start
    }

    /// Forgets everything buffered (a new connection starts a new stream).
    pub fn reset(&mut self) {
        self.buffer.clear();
        self.start = 0;
        self.pending = None;
    }

    /// The next frame, an error about the bytes that were skipped to find it, or `None`
    /// when the bytes so far end inside a frame.
    pub fn next_frame(&mut self) -> Option<Result<SocketFrame, SocketError>> {
        loop {
            if let Some(header) = self.pending {
                let available = &self.buffer[self.start..];
                let payload = available.get(..header.payload_len)?;
                let image = RgbImage::from_raw(
                    u32::from(header.width),
                    u32::from(header.height),
                    payload.to_vec(),
                );
                self.start += header.payload_len;
                self.pending = None;
                // The header's bounds make the size right; `from_raw` checks it again.
                if let Some(image) = image {
                    self.stats.frames_ok += 1;
                    return Some(Ok(SocketFrame {
                        image,
                        capture_ns: header.capture_ns,
                    }));
                }
                self.stats.frames_bad += 1;
                continue;
            }
            let available = &self.buffer[self.start..];
            let Some(offset) = find_magic(available) else {
                // Keep a tail that may be the start of a magic split across reads.
                let keep = magic_prefix_len(available);
                let skipped = available.len() - keep;
                self.start += skipped;
                return (skipped > 0).then(|| self.garbage(skipped));
            };
            if offset > 0 {
                self.start += offset;
                return Some(self.garbage(offset));
            }
            let header_bytes = available.get(..HEADER_LEN)?;
            match parse_header(header_bytes) {
                Ok(header) => {
                    self.start += HEADER_LEN;
                    self.pending = Some(header);
                }
                Err(error) => {
                    // Skip this magic only: the next frame may begin inside what this
                    // header claimed.
                    self.start += 1;
                    self.stats.frames_bad += 1;
                    return Some(Err(error));
                }
            }
        }
    }

    fn garbage(&mut self, bytes: usize) -> Result<SocketFrame, SocketError> {
        self.stats.garbage_bytes += bytes as u64;
        Err(SocketError::Garbage { bytes })
    }
}

fn find_magic(bytes: &[u8]) -> Option<usize> {
    bytes
        .windows(MAGIC.len())
        .position(|window| window == MAGIC)
}

/// How many of the last bytes could begin a magic (0 to 3).
fn magic_prefix_len(bytes: &[u8]) -> usize {
    (1..MAGIC.len())
        .rev()
        .find(|&len| bytes.ends_with(&MAGIC[..len]))
        .unwrap_or(0)
}

fn parse_header(bytes: &[u8]) -> Result<Header, SocketError> {
    let be16 = |at: usize| u16::from_be_bytes([bytes[at], bytes[at + 1]]);
    let mut long = [0_u8; 8];
    long.copy_from_slice(&bytes[10..18]);
    let mut word = [0_u8; 4];
    word.copy_from_slice(&bytes[18..22]);
    let (version, format) = (bytes[4], bytes[5]);
    if version != VERSION {
        return Err(SocketError::UnknownVersion { found: version });
    }
    if PixelFormat::from_wire(format).is_none() {
        return Err(SocketError::UnknownPixelFormat { found: format });
    }
    let (width, height) = (be16(6), be16(8));
    let side_ok = |side: u16| (1..=MAX_SIDE_PX).contains(&side);
    if !(side_ok(width) && side_ok(height)) {
        return Err(SocketError::BadSize { width, height });
    }
    let expected = usize::from(width) * usize::from(height) * RGB8_BYTES_PER_PIXEL;
    let found = u32::from_be_bytes(word);
    if usize::try_from(found).ok() != Some(expected) {
        return Err(SocketError::LengthMismatch {
            width,
            height,
            expected: expected as u64,
            found,
        });
    }
    Ok(Header {
        width,
        height,
        capture_ns: u64::from_be_bytes(long),
        payload_len: expected,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn image(width: u32, height: u32, seed: u8) -> RgbImage {
        RgbImage::from_fn(width, height, |x, y| {
            image::Rgb([seed, x as u8, (y as u8).wrapping_mul(7)])
        })
    }

    fn frame_bytes(width: u32, height: u32, seed: u8, capture_ns: u64) -> Vec<u8> {
        let mut bytes = Vec::new();
        write_frame(&mut bytes, &image(width, height, seed), capture_ns);
        bytes
    }

    fn drain(decoder: &mut FrameDecoder) -> Vec<Result<SocketFrame, SocketError>> {
        std::iter::from_fn(|| decoder.next_frame()).collect()
    }

    #[test]
    fn the_header_is_laid_out_as_documented() {
        let bytes = frame_bytes(2, 1, 9, 0x0102_0304_0506_0708);
        assert_eq!(
            bytes[..HEADER_LEN],
            [
                b'M', b'A', b'G', b'F', 1, 0, 0, 2, 0, 1, 1, 2, 3, 4, 5, 6, 7, 8, 0, 0, 0, 6
            ]
        );
        assert_eq!(bytes.len(), HEADER_LEN + 6);
        assert_eq!(bytes[HEADER_LEN..], [9, 0, 0, 9, 1, 0]);
    }

    #[test]
    fn frames_split_anywhere_decode_whole() {
        let mut stream = frame_bytes(5, 4, 1, 10);
        stream.extend(frame_bytes(3, 2, 2, 20));
        for chunk in [1, 2, 3, 7, 22, 23, 100] {
            let mut decoder = FrameDecoder::new();
            let mut frames = Vec::new();
            for piece in stream.chunks(chunk) {
                decoder.push(piece);
                frames.extend(drain(&mut decoder));
            }
            let frames: Vec<_> = frames.into_iter().map(|f| f.expect("clean")).collect();
            assert_eq!(frames.len(), 2, "chunk {chunk}");
            assert_eq!(frames[0].image, image(5, 4, 1));
            assert_eq!(
                (frames[1].capture_ns, frames[1].image.dimensions()),
                (20, (3, 2))
            );
            assert_eq!(decoder.buffered(), 0);
        }
    }

    #[test]
    fn garbage_before_a_frame_is_reported_and_skipped() {
        let mut decoder = FrameDecoder::new();
        decoder.push(b"hello MA");
        // "MA" may begin a magic: it is kept.
        assert_eq!(
            drain(&mut decoder),
            [Err(SocketError::Garbage { bytes: 6 })]
        );
        decoder.push(b"Xjunk");
        assert_eq!(
            drain(&mut decoder),
            [Err(SocketError::Garbage { bytes: 7 })]
        );
        decoder.push(&frame_bytes(2, 2, 3, 5));
        let frames = drain(&mut decoder);
        assert!(matches!(frames[..], [Ok(ref frame)] if frame.capture_ns == 5));
        assert_eq!(
            decoder.stats(),
            SocketStats {
                frames_ok: 1,
                frames_bad: 0,
                garbage_bytes: 13
            }
        );
    }

    #[test]
    fn a_bad_header_is_named_and_the_next_frame_still_decodes() {
        let good = frame_bytes(2, 2, 4, 7);
        let corrupt = |at: usize, value: u8| {
            let mut bytes = good.clone();
            bytes[at] = value;
            bytes
        };
        let cases = [
            (corrupt(4, 2), SocketError::UnknownVersion { found: 2 }),
            (corrupt(5, 1), SocketError::UnknownPixelFormat { found: 1 }),
            (
                corrupt(7, 0),
                SocketError::BadSize {
                    width: 0,
                    height: 2,
                },
            ),
            (
                corrupt(6, 0x20),
                SocketError::BadSize {
                    width: 0x2002,
                    height: 2,
                },
            ),
            (
                corrupt(21, 13),
                SocketError::LengthMismatch {
                    width: 2,
                    height: 2,
                    expected: 12,
                    found: 13,
                },
            ),
        ];
        for (bad, expected) in cases {
            let mut decoder = FrameDecoder::new();
            decoder.push(&bad);
            decoder.push(&good);
            let results = drain(&mut decoder);
            assert_eq!(results[0], Err(expected), "{expected}");
            // The rest of the bad frame is garbage up to the good frame's magic.
            assert!(
                results[1..results.len() - 1]
                    .iter()
                    .all(|r| matches!(r, Err(SocketError::Garbage { .. }))),
                "{results:?}"
            );
            let last = results.last().expect("a result").as_ref();
            assert_eq!(last.map(|f| f.capture_ns), Ok(7));
        }
    }

    #[test]
    fn a_truncated_frame_waits_and_a_reset_forgets_it() {
        let bytes = frame_bytes(4, 4, 1, 1);
        let mut decoder = FrameDecoder::new();
        decoder.push(&bytes[..bytes.len() - 1]);
        assert!(decoder.next_frame().is_none());
        decoder.push(&bytes[..HEADER_LEN - 1]);
        decoder.reset();
        assert_eq!(decoder.buffered(), 0);
        decoder.push(&bytes);
        assert!(matches!(decoder.next_frame(), Some(Ok(_))));
    }

    #[test]
    fn an_image_too_large_to_carry_is_written_as_a_header_decoders_reject() {
        let mut bytes = Vec::new();
        write_frame(&mut bytes, &RgbImage::new(4097, 1), 0);
        let mut decoder = FrameDecoder::new();
        decoder.push(&bytes);
        assert_eq!(
            decoder.next_frame(),
            Some(Err(SocketError::BadSize {
                width: 4097,
                height: 1
            }))
        );
    }

    proptest! {
        #[test]
        fn frames_round_trip_through_any_chunking(
            sizes in prop::collection::vec((1_u32..24, 1_u32..24, any::<u8>(), any::<u64>()), 1..5),
            chunk in 1_usize..300,
            garbage in prop::collection::vec(any::<u8>(), 0..40),
        ) {
            let mut stream = garbage.clone();
            for &(width, height, seed, capture_ns) in &sizes {
                write_frame(&mut stream, &image(width, height, seed), capture_ns);
            }
            let mut decoder = FrameDecoder::new();
            let mut frames = Vec::new();
            for piece in stream.chunks(chunk) {
                decoder.push(piece);
                frames.extend(drain(&mut decoder).into_iter().filter_map(Result::ok));
            }
            // Garbage can only cost frames if it happens to hold a valid-looking header,
            // which random bytes of this length cannot (a header needs 22 bytes and a
            // matching length); every frame comes through.
            prop_assert_eq!(frames.len(), sizes.len());
            for (frame, &(width, height, seed, capture_ns)) in frames.iter().zip(&sizes) {
                prop_assert_eq!(frame.capture_ns, capture_ns);
                prop_assert_eq!(&frame.image, &image(width, height, seed));
            }
        }

        #[test]
        fn arbitrary_bytes_never_panic_and_stay_bounded(
            bytes in prop::collection::vec(any::<u8>(), 0..2000),
            chunk in 1_usize..64,
        ) {
            let mut decoder = FrameDecoder::new();
            for piece in bytes.chunks(chunk) {
                decoder.push(piece);
                for frame in drain(&mut decoder).into_iter().flatten() {
                    prop_assert!(frame.image.width() <= u32::from(MAX_SIDE_PX));
                }
            }
            prop_assert!(decoder.stats().garbage_bytes <= bytes.len() as u64);
        }
    }
}
