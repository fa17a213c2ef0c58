//! Property tests of the codec: every message survives encode → bytes → decode, in every
//! stuffing style and any chunking, and no input makes the decoder panic or let a damaged
//! frame through.

use crate::decoder::{Decoder, Stuffing};
use crate::frame::Frame;
use crate::message::{
    Axis, AxisVelocity, Command, DioKind, DioReport, IrBank, IrReport, MotorReport, Report,
    SonarEcho, SonarReport,
};
use proptest::collection::vec;
use proptest::prelude::*;

fn axis() -> impl Strategy<Value = Axis> {
    prop_oneof![Just(Axis::Translation), Just(Axis::Rotation)]
}

fn command() -> impl Strategy<Value = Command> {
    prop_oneof![
        Just(Command::SystemStatusRequest),
        (
            axis(),
            any::<u32>(),
            any::<u32>(),
            any::<u32>(),
            any::<bool>()
        )
            .prop_map(|(axis, speed_raw, acceleration_raw, torque, forward)| {
                Command::SetVelocity(AxisVelocity {
                    axis,
                    speed_raw,
                    acceleration_raw,
                    torque,
                    forward,
                })
            }),
        (
            axis(),
            any::<u32>(),
            any::<u32>(),
            any::<u32>(),
            any::<u32>()
        )
            .prop_map(
                |(axis, velocity_raw, acceleration_raw, torque, position_raw)| {
                    Command::SetPosition {
                        axis,
                        velocity_raw,
                        acceleration_raw,
                        torque,
                        position_raw,
                    }
                }
            ),
        Just(Command::SetDefaults),
        Just(Command::BrakeSet),
        Just(Command::BrakeRelease),
        (any::<u32>(), any::<u32>()).prop_map(|(period_us, axis_mask)| {
            Command::SystemReportRequest {
                period_us,
                axis_mask,
            }
        }),
        Just(Command::JoystickStateRequest),
        (any::<u32>(), any::<u32>(), any::<u32>(), any::<u8>()).prop_map(
            |(echo_delay_us, ping_delay_us, set_delay_us, mode)| Command::SonarRun {
                echo_delay_us,
                ping_delay_us,
                set_delay_us,
                mode,
            }
        ),
        any::<u32>().prop_map(|period_us| Command::DioReportsRequest { period_us }),
        (any::<[u32; 5]>(), any::<u8>())
            .prop_map(|(parameters, mode)| Command::IrRun { parameters, mode }),
    ]
}

fn report() -> impl Strategy<Value = Report> {
    let ir_bank =
        (any::<u32>(), any::<[u8; 8]>(), any::<u8>()).prop_map(|(timestamp, values, reserved)| {
            IrBank {
                timestamp,
                values,
                reserved,
            }
        });
    prop_oneof![
        (any::<u32>(), any::<i32>(), any::<bool>()).prop_map(
            |(timestamp, battery_raw, brake_engaged)| Report::SystemStatus {
                timestamp,
                battery_raw,
                brake_engaged,
            }
        ),
        (any::<u32>(), any::<u8>(), vec(any::<u8>(), 0..=249)).prop_map(
            |(timestamp, row, pixels)| Report::LcdDump {
                timestamp,
                row,
                pixels,
            }
        ),
        (
            any::<u32>(),
            any::<u32>(),
            axis(),
            any::<i32>(),
            any::<i32>(),
            any::<u32>(),
            any::<u32>()
        )
            .prop_map(
                |(rv, timestamp, axis, position_raw, velocity_raw, acceleration_raw, torque)| {
                    Report::Motor(MotorReport {
                        rv,
                        timestamp,
                        axis,
                        position_raw,
                        velocity_raw,
                        acceleration_raw,
                        torque,
                    })
                }
            ),
        (any::<u32>(), any::<i32>(), any::<i32>(), any::<u8>()).prop_map(
            |(timestamp, x, y, buttons)| Report::Joystick {
                timestamp,
                x,
                y,
                buttons,
            }
        ),
        (
            any::<u32>(),
            any::<u32>(),
            vec(
                (any::<u8>(), any::<u16>()).prop_map(|(id, range_raw)| SonarEcho { id, range_raw }),
                0..=82
            )
        )
            .prop_map(|(retval, timestamp, echoes)| Report::Sonar(SonarReport {
                retval,
                timestamp,
                echoes
            })),
        (any::<u32>(), any::<u32>())
            .prop_map(|(value, timestamp)| Report::DioReportsAck { value, timestamp }),
        (any::<bool>(), any::<u32>(), any::<u8>(), any::<u16>()).prop_map(
            |(update, timestamp, address, data)| Report::Dio(DioReport {
                kind: if update {
                    DioKind::Update
                } else {
                    DioKind::Report
                },
                timestamp,
                address,
                data,
            })
        ),
        (any::<u8>(), vec(ir_bank, 0..=19)).prop_map(|(declared_banks, banks)| {
            Report::Ir(IrReport {
                declared_banks,
                banks,
            })
        }),
    ]
}

/// Feeds `bytes` to a decoder in chunks of the given sizes (cycled), collecting frames.
fn decode_chunked(
    stuffing: Stuffing,
    bytes: &[u8],
    chunk_sizes: &[usize],
) -> (Vec<Frame>, Decoder) {
    let mut decoder = Decoder::new(stuffing);
    let mut frames = Vec::new();
    let mut rest = bytes;
    let mut sizes = chunk_sizes.iter().cycle();
    while !rest.is_empty() {
        let size = sizes
            .next()
            .copied()
            .unwrap_or(rest.len())
            .clamp(1, rest.len());
        let (chunk, tail) = rest.split_at(size);
        decoder.push(chunk);
        frames.extend(decoder.frames().filter_map(Result::ok));
        rest = tail;
    }
    (frames, decoder)
}

fn chunk_sizes() -> impl Strategy<Value = Vec<usize>> {
    vec(1_usize..80, 1..8)
}

proptest! {
    #[test]
    fn commands_round_trip(command in command(), stuffed in any::<bool>()) {
        let frame = command.to_frame();
        let mut wire = Vec::new();
        frame.write_to(&mut wire, stuffed);
        let styles = if stuffed {
            [Stuffing::Auto, Stuffing::Stuffed]
        } else {
            [Stuffing::Auto, Stuffing::Verbatim]
        };
        for stuffing in styles {
            let (frames, _) = decode_chunked(stuffing, &wire, &[wire.len()]);
            prop_assert_eq!(frames.len(), 1);
            prop_assert_eq!(Command::from_frame(&frames[0]), Ok(command));
        }
    }

    #[test]
    fn reports_round_trip(report in report(), id in any::<u8>(), stuffed in any::<bool>()) {
        let frame = report.to_frame(id);
        let mut wire = Vec::new();
        frame.write_to(&mut wire, stuffed);
        let styles = if stuffed {
            [Stuffing::Auto, Stuffing::Stuffed]
        } else {
            [Stuffing::Auto, Stuffing::Verbatim]
        };
        for stuffing in styles {
            let (frames, _) = decode_chunked(stuffing, &wire, &[wire.len()]);
            prop_assert_eq!(frames.len(), 1);
            prop_assert_eq!(frames[0].id, id);
            prop_assert_eq!(Report::from_frame(&frames[0]), Ok(report.clone()));
        }
    }

    #[test]
    fn random_bytes_never_panic_the_decoder(
        bytes in vec(any::<u8>(), 0..2000),
        sizes in chunk_sizes(),
        style in prop_oneof![Just(Stuffing::Auto), Just(Stuffing::Stuffed), Just(Stuffing::Verbatim)],
    ) {
        let (frames, decoder) = decode_chunked(style, &bytes, &sizes);
        let stats = decoder.stats();
        prop_assert_eq!(stats.frames_ok, frames.len() as u64);
        // Whatever is not held back was either a frame, a rejected frame, or garbage.
        prop_assert!(decoder.pending_bytes() <= bytes.len());
        prop_assert!(stats.garbage_bytes <= bytes.len() as u64);
    }

    #[test]
    fn frames_separated_by_garbage_are_all_recovered_in_any_chunking(
        reports in vec((report(), any::<u8>()), 1..12),
        // Garbage without the escape byte cannot start or end a frame of its own.
        garbage in vec(vec(any::<u8>().prop_filter("no escape", |b| *b != 0x1B), 0..20), 12),
        sizes in chunk_sizes(),
        stuffed in any::<bool>(),
    ) {
        let mut wire = Vec::new();
        let mut expected = Vec::new();
        let mut garbage_total = 0;
        for ((report, id), noise) in reports.iter().zip(&garbage) {
            wire.extend_from_slice(noise);
            garbage_total += noise.len();
            let frame = report.to_frame(*id);
            frame.write_to(&mut wire, stuffed);
            expected.push(frame);
        }
        let (frames, decoder) = decode_chunked(Stuffing::Auto, &wire, &sizes);
        prop_assert_eq!(&frames, &expected);
        prop_assert_eq!(decoder.stats().garbage_bytes, garbage_total as u64);
        prop_assert_eq!(decoder.pending_bytes(), 0);
    }

    #[test]
    fn a_damaged_frame_is_never_let_through(
        reports in vec((report(), any::<u8>()), 2..10),
        // One damaged byte: the XOR checksum cannot see two equal flips in one frame.
        damage in (any::<prop::sample::Index>(), 1_u8..=255),
        sizes in chunk_sizes(),
        stuffed in any::<bool>(),
    ) {
        let mut wire = Vec::new();
        let mut originals = Vec::new();
        for (report, id) in &reports {
            let frame = report.to_frame(*id);
            frame.write_to(&mut wire, stuffed);
            originals.push(frame);
        }
        let (index, flip) = damage;
        let at = index.index(wire.len());
        wire[at] ^= flip;
        // The stream goes on: a damaged length byte may hold the reading until as many
        // bytes as it announces have arrived.
        wire.extend([0; 300]);
        let (frames, _) = decode_chunked(Stuffing::Auto, &wire, &sizes);
        // Every frame that comes out is one that went in, in order; the damage costs at
        // most the frame it hit and the one after.
        let mut remaining = originals.iter();
        for frame in &frames {
            prop_assert!(remaining.any(|original| original == frame), "{frame:?} was never sent");
        }
        prop_assert!(frames.len() + 2 >= originals.len());
    }
}
