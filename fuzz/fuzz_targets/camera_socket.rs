//! Arbitrary bytes, in arbitrary chunks, through the frame socket's decoder: nothing may
//! panic, every frame it hands out must be one the header bounds allow and must encode
//! back to the bytes it came from, and its counters must account for what it returned.
#![no_main]

use libfuzzer_sys::fuzz_target;
use mage_ptz::socket::{FrameDecoder, HEADER_LEN, MAX_SIDE_PX, SocketError, write_frame};

fuzz_target!(|data: &[u8]| {
    // The first byte chooses the chunk size, so the fuzzer explores split frames too.
    let Some((&chunk_byte, bytes)) = data.split_first() else {
        return;
    };
    let chunk_size = usize::from(chunk_byte).max(1);
    let mut decoder = FrameDecoder::new();
    let (mut frames_ok, mut frames_bad, mut garbage) = (0_u64, 0_u64, 0_u64);
    let mut encoded = Vec::new();
    for chunk in bytes.chunks(chunk_size) {
        decoder.push(chunk);
        while let Some(decoded) = decoder.next_frame() {
            match decoded {
                Ok(frame) => {
                    frames_ok += 1;
                    let (width, height) = frame.image.dimensions();
                    assert!((1..=u32::from(MAX_SIDE_PX)).contains(&width));
                    assert!((1..=u32::from(MAX_SIDE_PX)).contains(&height));
                    encoded.clear();
                    write_frame(&mut encoded, &frame.image, frame.capture_ns);
                    assert_eq!(encoded.len(), HEADER_LEN + frame.image.as_raw().len());
                    // The re-encoded frame must be somewhere in the input, byte for byte.
                    assert!(bytes.windows(encoded.len()).any(|window| window == encoded));
                }
                Err(SocketError::Garbage { bytes: skipped }) => {
                    assert!(skipped > 0);
                    garbage += skipped as u64;
                }
                Err(_) => frames_bad += 1,
            }
        }
    }
    let stats = decoder.stats();
    assert_eq!(stats.frames_ok, frames_ok);
    assert_eq!(stats.frames_bad, frames_bad);
    assert_eq!(stats.garbage_bytes, garbage);
    assert!(garbage <= bytes.len() as u64);
});
