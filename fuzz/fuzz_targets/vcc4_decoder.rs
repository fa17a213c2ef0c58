//! Arbitrary bytes, in arbitrary chunks, through the VC-C4 decoder and on into the
//! command and answer parsers: nothing may panic, and the decoder's counters must account
//! for every frame it hands out.
#![no_main]

use libfuzzer_sys::fuzz_target;
use mage_ptz::{Command, Decoder, Frame};

const REQUESTS: [Command; 5] = [
    Command::PanTiltPositionRequest,
    Command::ZoomPositionRequest,
    Command::ZoomMaxRequest,
    Command::OperationStatusRequest,
    Command::ExtendedStatusRequest,
];

fuzz_target!(|data: &[u8]| {
    // The first byte chooses the chunk size, so the fuzzer explores split frames too.
    let Some((&chunk_byte, bytes)) = data.split_first() else {
        return;
    };
    let chunk_size = usize::from(chunk_byte).max(1);
    let mut decoder = Decoder::new();
    let (mut frames_ok, mut frames_bad) = (0_u64, 0_u64);
    for chunk in bytes.chunks(chunk_size) {
        for decoded in decoder.feed(chunk) {
            match decoded {
                Ok(frame) => {
                    frames_ok += 1;
                    match frame {
                        Frame::Answer(answer) => {
                            for request in REQUESTS {
                                let _ = request.interpret(&answer);
                            }
                        }
                        Frame::Command { code, parameters, .. }
                        | Frame::Notification { code, parameters, .. } => {
                            let _ = Command::from_wire(code, parameters.as_slice());
                        }
                        Frame::Unsolicited { .. } => {}
                    }
                }
                Err(_) => frames_bad += 1,
            }
        }
    }
    let stats = decoder.stats();
    assert_eq!(stats.frames_ok, frames_ok);
    assert_eq!(stats.frames_malformed + stats.frames_truncated, frames_bad);
    assert!(stats.garbage_bytes <= bytes.len() as u64);
});
