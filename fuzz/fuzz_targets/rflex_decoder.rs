//! Arbitrary bytes, in arbitrary chunks, through the rFlex decoder in every stuffing mode
//! and on into the report parser: nothing may panic, and the decoder's counters must
//! account for every frame it hands out.
#![no_main]

use libfuzzer_sys::fuzz_target;
use mage_rflex::{Command, Decoder, Report, Stuffing};

fuzz_target!(|data: &[u8]| {
    // The first byte chooses the chunk size, so the fuzzer explores split frames too.
    let Some((&chunk_byte, bytes)) = data.split_first() else {
        return;
    };
    let chunk_size = usize::from(chunk_byte).max(1);
    for stuffing in [Stuffing::Auto, Stuffing::Stuffed, Stuffing::Verbatim] {
        let mut decoder = Decoder::new(stuffing);
        let mut frames_ok = 0_u64;
        for chunk in bytes.chunks(chunk_size) {
            decoder.push(chunk);
            while let Some(decoded) = decoder.next_frame() {
                if let Ok(frame) = decoded {
                    frames_ok += 1;
                    let _ = Report::from_frame(&frame);
                    let _ = Command::from_frame(&frame);
                }
            }
        }
        assert_eq!(decoder.stats().frames_ok, frames_ok);
        assert!(decoder.pending_bytes() <= bytes.len());
    }
});
