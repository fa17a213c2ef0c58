//! Decode throughput over a long stream of the reports a Magellan Pro sends, stuffed as
//! the controller sends them (target: at least 100 MB/s).
//!
//! Measured 2026-12-13 on the shared 2-core build machine, under load from other builds:
//! frames alone ~155 MiB/s, frames parsed on into typed reports ~91 MiB/s (the report
//! vectors of sonar and IR allocate).

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use mage_rflex::{
    Axis, Decoder, DioKind, DioReport, IrBank, IrReport, MotorReport, Report, SonarEcho,
    SonarReport, Stuffing,
};
use std::hint::black_box;

/// About a megabyte of reports in the proportions of a running robot: an odometry pair
/// and a sonar report every cycle, IR every other cycle, a status reply and a bumper
/// event now and then.
fn realistic_stream() -> Vec<u8> {
    let mut stream = Vec::new();
    let mut id = 0_u8;
    let mut emit = |report: Report, stream: &mut Vec<u8>| {
        id = id.wrapping_add(1);
        report.to_frame(id).write_to(stream, true);
    };
    let mut cycle = 0_i32;
    while stream.len() < 1 << 20 {
        cycle += 1;
        for (axis, position_raw) in [
            (Axis::Translation, cycle * 627),
            (Axis::Rotation, -cycle * 95),
        ] {
            let report = MotorReport {
                rv: 0,
                timestamp: cycle.unsigned_abs(),
                axis,
                position_raw,
                velocity_raw: 6254,
                acceleration_raw: 3127,
                torque: 30000,
            };
            emit(Report::Motor(report), &mut stream);
        }
        let echoes = (0..2)
            .map(|bank| SonarEcho {
                id: bank * 16 + (cycle % 8) as u8,
                range_raw: (cycle % 4000) as u16,
            })
            .collect();
        emit(
            Report::Sonar(SonarReport {
                retval: 0,
                timestamp: cycle.unsigned_abs(),
                echoes,
            }),
            &mut stream,
        );
        if cycle % 2 == 0 {
            let bank = IrBank {
                timestamp: cycle.unsigned_abs(),
                values: [0x64, 0x65, 0x66, 0x67, 0x68, 0x69, 0x6A, 0x6B],
                reserved: 0x80,
            };
            emit(
                Report::Ir(IrReport {
                    declared_banks: 2,
                    banks: vec![bank, bank],
                }),
                &mut stream,
            );
        }
        if cycle % 20 == 0 {
            emit(
                Report::SystemStatus {
                    timestamp: 0,
                    battery_raw: 2350,
                    brake_engaged: false,
                },
                &mut stream,
            );
            emit(
                Report::Dio(DioReport {
                    kind: DioKind::Report,
                    timestamp: 0,
                    address: 0x40,
                    data: 0x0005,
                }),
                &mut stream,
            );
        }
    }
    stream
}

fn decode(c: &mut Criterion) {
    let stream = realistic_stream();
    let mut group = c.benchmark_group("decode");
    group.throughput(Throughput::Bytes(stream.len() as u64));
    // Serial reads arrive in small chunks; 64 bytes is a generous USB-serial read.
    group.bench_function("frames_64_byte_chunks", |b| {
        b.iter(|| {
            let mut decoder = Decoder::new(Stuffing::Auto);
            let mut frames = 0_usize;
            for chunk in stream.chunks(64) {
                decoder.push(chunk);
                frames += decoder.frames().filter(Result::is_ok).count();
            }
            black_box(frames)
        });
    });
    group.bench_function("frames_and_reports_64_byte_chunks", |b| {
        b.iter(|| {
            let mut decoder = Decoder::new(Stuffing::Auto);
            let mut reports = 0_usize;
            for chunk in stream.chunks(64) {
                decoder.push(chunk);
                reports += decoder
                    .frames()
                    .filter_map(Result::ok)
                    .filter(|frame| Report::from_frame(frame).is_ok())
                    .count();
            }
            black_box(reports)
        });
    });
    group.finish();
}

criterion_group!(benches, decode);
criterion_main!(benches);
