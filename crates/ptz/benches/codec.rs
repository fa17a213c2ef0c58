//! Codec hot paths: encoding a move and decoding a stream of position answers.

use criterion::{Criterion, criterion_group, criterion_main};
use mage_ptz::{Command, Decoder, DeviceNumber, Reply};
use std::hint::black_box;

fn encode_move(criterion: &mut Criterion) {
    let mut out = Vec::with_capacity(16);
    criterion.bench_function("encode_pan_tilt_absolute", |bench| {
        bench.iter(|| {
            out.clear();
            Command::PanTiltAbsolute {
                pan_counts: black_box(267),
                tilt_counts: black_box(-178),
            }
            .encode(DeviceNumber::SINGLE, &mut out)
        });
    });
}

fn decode_positions(criterion: &mut Criterion) {
    let request = Command::PanTiltPositionRequest;
    let mut stream = Vec::new();
    for counts in 0..100_i16 {
        let reply = Reply::PanTiltPosition {
            pan_counts: counts * 8 - 400,
            tilt_counts: counts - 50,
        };
        request
            .encode_reply(DeviceNumber::SINGLE, &reply, &mut stream)
            .expect("a position reply encodes");
    }
    criterion.bench_function("decode_100_position_answers", |bench| {
        bench.iter(|| {
            let mut decoder = Decoder::new();
            let mut pan_sum = 0_i32;
            for frame in decoder.feed(black_box(&stream)) {
                if let Ok(mage_ptz::Frame::Answer(answer)) = frame
                    && let Ok(Reply::PanTiltPosition { pan_counts, .. }) =
                        request.interpret(&answer)
                {
                    pan_sum += i32::from(pan_counts);
                }
            }
            pan_sum
        });
    });
}

criterion_group!(benches, encode_move, decode_positions);
criterion_main!(benches);
