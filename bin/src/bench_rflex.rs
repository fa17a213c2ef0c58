//! The rFlex figures of `mage bench`: how fast the driver's decoder eats controller
//! bytes, and how long a sonar report takes to turn into a velocity command through the
//! driver and the reactive layer, on the in-memory emulator in real time.
//!
//! Measured 2026-12-14 (release build, the shared 2-core machine under other builds):
//! `rflex.decode_mb_per_s` 102 (frames decoded and typed into reports; target ≥ 100),
//! `rflex.sonar_to_command_us_p99` 54 µs (target < 1 ms). `rflex.bias_to_wire_us_p99`
//! (target ≤ 1000 µs) is quoted in the README.

use mage_reactive::{ReactiveLayer, ReactiveParameters};
use mage_rflex::{Command, Decoder, RflexBase, RflexProfile};
use mage_robot::{BaseDriver, BaseLink, RobotState, RunClock};
use mage_sim::emulator::{ControllerOptions, TimingMark};
use mage_sim::{RflexEmulator, SimConfig, World};
use std::sync::Arc;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::watch;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

/// The driver sends a new command at once only if its last pair left at least half its
/// resend period ago (50 ms); a report closer to the last pair than this waits for the
/// rate limit, not for software, and is not counted.
const RATE_LIMIT_CLEARANCE: Duration = Duration::from_millis(55);

/// A minute of what a Magellan Pro's controller sends once the driver has run its init
/// sequence (odometry pairs, sonar, IR with its stuffed length byte, bumpers, status),
/// recorded from the emulator under paused time.
///
/// # Errors
/// The built-in world or profile failed to load, or the runtime did not start.
pub fn recorded_controller_stream() -> anyhow::Result<Vec<u8>> {
    let world = Arc::new(World::builtin("hicks")?);
    let profile = RflexProfile::magellan_pro()?;
    let start = world.default_start();
    let (emulator, _handle) = RflexEmulator::new(
        world,
        profile.clone(),
        SimConfig::new(1, start),
        ControllerOptions::default(),
    )?;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .start_paused(true)
        .build()?;
    runtime.block_on(async move {
        let (mut host, emulator_end) = tokio::io::duplex(1 << 20);
        let shutdown = CancellationToken::new();
        let served = tokio::spawn(emulator.serve(emulator_end, shutdown.clone()));
        let [translation, rotation] = profile.velocity_commands(0.0, 0.0);
        let init = [
            Command::SystemReportRequest {
                period_us: profile.odometry.report_period_us,
                axis_mask: 0b11,
            },
            Command::DioReportsRequest {
                period_us: profile.dio.report_period_us,
            },
            Command::BrakeRelease,
            Command::SonarRun {
                echo_delay_us: profile.sonar.echo_delay_us,
                ping_delay_us: profile.sonar.ping_delay_us,
                set_delay_us: profile.sonar.set_delay_us,
                mode: mage_rflex::RUN_MODE_ON,
            },
            Command::IrRun {
                parameters: profile.ir.run_parameters,
                mode: mage_rflex::RUN_MODE_ON,
            },
            Command::SystemStatusRequest,
        ];
        for command in init {
            host.write_all(&command.to_frame().to_bytes()).await?;
        }
        let mut stream = Vec::new();
        let mut buffer = [0_u8; 4096];
        let end = Instant::now() + Duration::from_secs(60);
        let mut keep_alive = tokio::time::interval(Duration::from_millis(100));
        loop {
            tokio::select! {
                biased;
                () = tokio::time::sleep_until(end) => break,
                _ = keep_alive.tick() => {
                    for axis in [translation, rotation] {
                        host.write_all(&Command::SetVelocity(axis).to_frame().to_bytes()).await?;
                    }
                }
                read = host.read(&mut buffer) => {
                    let count = read?;
                    if count == 0 {
                        break;
                    }
                    stream.extend_from_slice(&buffer[..count]);
                }
            }
        }
        shutdown.cancel();
        served.await??;
        Ok(stream)
    })
}

/// Decoder throughput in MB/s (10⁶ bytes) over the recorded stream, best of five passes
/// of about 20 MB each; every frame is also typed into its report, as the driver does.
///
/// # Errors
/// As [`recorded_controller_stream`].
pub fn decode_mb_per_s() -> anyhow::Result<f64> {
    let stream = recorded_controller_stream()?;
    let repeats = (20_000_000 / stream.len().max(1)).max(1);
    let mut best: f64 = 0.0;
    for _ in 0..5 {
        let mut decoder = Decoder::default();
        let mut frames = 0_u64;
        #[allow(clippy::disallowed_methods, reason = "a benchmark measures wall time")]
        let started = std::time::Instant::now();
        for _ in 0..repeats {
            decoder.push(&stream);
            for frame in decoder.frames().flatten() {
                if mage_rflex::Report::from_frame(&frame).is_ok() {
                    frames += 1;
                }
            }
        }
        let seconds = started.elapsed().as_secs_f64();
        std::hint::black_box(frames);
        best = best.max((stream.len() * repeats) as f64 / seconds / 1e6);
    }
    Ok(best)
}

/// The 99th percentile, in microseconds, of the time from the last byte of a sonar report
/// leaving the emulated controller to the first byte of the velocity pair it causes
/// arriving there, through the rFlex driver, the state vector and the reactive layer, in
/// real time for `seconds`.
///
/// # Errors
/// As [`recorded_controller_stream`], or no report could be measured.
pub fn sonar_to_command_us_p99(seconds: u64) -> anyhow::Result<f64> {
    let latencies = sonar_to_command_latencies(Duration::from_secs(seconds))?;
    anyhow::ensure!(!latencies.is_empty(), "no sonar report was measured");
    Ok(percentile(&latencies, 0.99) * 1e6)
}

/// The latencies in seconds, sorted.
fn sonar_to_command_latencies(duration: Duration) -> anyhow::Result<Vec<f64>> {
    let marks = on_the_emulator(async |_, handle| {
        // The init sequence and the first second are not measured.
        tokio::time::sleep(Duration::from_secs(1)).await;
        let _warm_up = handle.take_timings();
        tokio::time::sleep(duration).await;
        handle.take_timings()
    })?;
    Ok(latencies_of(&marks))
}

/// The 99th percentile, in microseconds, of the time from a new bias handed to the
/// reactive layer to the last byte of the velocity pair that obeys it arriving at the
/// emulated controller, through the reactive layer, the command channel and the rFlex
/// driver, in real time for `seconds`. Biases that come inside the driver's rate limit
/// (under 55 ms after the last pair) wait for the limit by design and are not counted.
///
/// # Errors
/// The built-in world or profile failed to load, or no bias could be measured.
pub fn bias_to_wire_us_p99(seconds: u64) -> anyhow::Result<f64> {
    let duration = Duration::from_secs(seconds);
    let (biases, marks) = on_the_emulator(async |bias_tx, handle| {
        tokio::time::sleep(Duration::from_secs(1)).await;
        let _warm_up = handle.take_timings();
        let clock = RunClock::start();
        let end = Instant::now() + duration;
        let mut biases = Vec::new();
        let mut step = 0_u64;
        while Instant::now() < end {
            // 120–179 ms apart, so the biases fall at every phase of the 100 ms resend.
            tokio::time::sleep(Duration::from_millis(120 + (step * 37) % 60)).await;
            // Turning on the spot at 1.2 rad/s, one way then the other: a rotation no
            // obstacle near the start can cancel, and the robot stays where it is.
            let left = step.is_multiple_of(2);
            let at = Instant::now();
            bias_tx.send_replace(Some(mage_robot::MotorBias {
                translate_m_per_s: 0.0,
                rotate_rad_per_s: if left { 1.2 } else { -1.2 },
                produced_at: clock.now(),
            }));
            biases.push((at, left));
            step += 1;
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
        (biases, handle.take_timings())
    })?;
    let mut latencies = bias_latencies_of(&biases, &marks);
    anyhow::ensure!(!latencies.is_empty(), "no bias was measured");
    latencies.sort_by(f64::total_cmp);
    Ok(percentile(&latencies, 0.99) * 1e6)
}

/// For each bias sent while the rate limit was open, the time to the first rotation
/// command turning its way.
fn bias_latencies_of(biases: &[(Instant, bool)], marks: &[TimingMark]) -> Vec<f64> {
    let rotations: Vec<(Instant, bool)> = marks
        .iter()
        .filter_map(|mark| match *mark {
            TimingMark::RotationCommandReceived {
                at,
                speed_raw,
                non_negative,
            } => Some((at, non_negative && speed_raw > 0)),
            _ => None,
        })
        .collect();
    biases
        .iter()
        .filter_map(|&(at, left)| {
            let previous = rotations.iter().rev().find(|(arrived, _)| *arrived <= at);
            let open = previous.is_none_or(|(arrived, _)| at >= *arrived + RATE_LIMIT_CLEARANCE);
            if !open {
                return None;
            }
            rotations
                .iter()
                .find(|(arrived, turns_left)| *arrived > at && *turns_left == left)
                .map(|(arrived, _)| arrived.saturating_duration_since(at).as_secs_f64())
        })
        .collect()
}

/// Runs the rFlex driver and the reactive layer against the in-memory emulator, in real
/// time, with the other streams quieted so that most events find the driver's rate limit
/// open: odometry and bumpers once a second, no IR, one sonar every 60 ms. `measure` gets
/// the bias channel and the emulator's handle and returns what it measured.
fn on_the_emulator<T>(
    measure: impl AsyncFnOnce(
        &watch::Sender<Option<mage_robot::MotorBias>>,
        &mage_sim::RflexHandle,
    ) -> T,
) -> anyhow::Result<T> {
    let world = Arc::new(World::builtin("hicks")?);
    let mut profile = RflexProfile::magellan_pro()?;
    profile.odometry.report_period_us = 1_000_000;
    profile.dio.report_period_us = 1_000_000;
    profile.ir.enabled = false;
    let start = world.default_start();
    let mut sim = SimConfig::new(1, start);
    // One transducer every 60 ms: past the driver's 50 ms rate limit.
    sim.sonar_ring_period = Duration::from_millis(60 * 16);
    let (emulator, handle) = RflexEmulator::new(
        world,
        profile.clone(),
        sim,
        ControllerOptions {
            record_timings: true,
            ..ControllerOptions::default()
        },
    )?;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .build()?;
    runtime.block_on(async move {
        let (driver_end, emulator_end) = tokio::io::duplex(1 << 16);
        let emulator_shutdown = CancellationToken::new();
        let served = tokio::spawn(emulator.serve(emulator_end, emulator_shutdown.clone()));
        let clock = RunClock::start();
        let shutdown = CancellationToken::new();
        let robot = profile.robot.clone();
        let (state_tx, state_rx) = watch::channel(RobotState::for_profile(&robot));
        let (command_tx, command_rx) = watch::channel(None);
        let (bias_tx, bias_rx) = watch::channel(None);
        let reactive = tokio::spawn(mage_reactive::run(
            state_rx,
            bias_rx,
            command_tx,
            clock,
            ReactiveLayer::new(&robot, ReactiveParameters::default()),
            shutdown.clone(),
        ));
        let driver = tokio::spawn(RflexBase::over_stream(profile, driver_end).run(BaseLink {
            state: state_tx,
            commands: command_rx,
            clock,
            shutdown: shutdown.clone(),
        }));
        let measured = measure(&bias_tx, &handle).await;
        shutdown.cancel();
        driver.await??;
        reactive.await?;
        emulator_shutdown.cancel();
        served.await??;
        Ok(measured)
    })
}

/// For each sonar report sent while the rate limit was open, the time to the next
/// velocity frame's arrival.
fn latencies_of(marks: &[TimingMark]) -> Vec<f64> {
    let mut latencies = Vec::new();
    let mut last_velocity: Option<Instant> = None;
    let mut waiting: Option<Instant> = None;
    for mark in marks {
        match *mark {
            TimingMark::SonarReportSent(at) => {
                let open = last_velocity.is_none_or(|last| at >= last + RATE_LIMIT_CLEARANCE);
                if open && waiting.is_none() {
                    waiting = Some(at);
                }
            }
            TimingMark::VelocityFrameArrived(at) => {
                if let Some(sent) = waiting.take() {
                    latencies.push(at.saturating_duration_since(sent).as_secs_f64());
                }
                last_velocity = Some(at);
            }
            TimingMark::RotationCommandReceived { .. } => {}
        }
    }
    latencies.sort_by(f64::total_cmp);
    latencies
}

fn percentile(sorted: &[f64], fraction: f64) -> f64 {
    let rank = ((sorted.len() as f64 * fraction).ceil() as usize).clamp(1, sorted.len());
    sorted[rank - 1]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_reports_past_the_rate_limit_are_counted() {
        let base = Instant::now();
        let at = |ms: u64| base + Duration::from_millis(ms);
        let marks = [
            TimingMark::VelocityFrameArrived(at(0)),
            // 20 ms after a pair: the driver must wait, so it is not a software latency.
            TimingMark::SonarReportSent(at(20)),
            TimingMark::VelocityFrameArrived(at(100)),
            TimingMark::SonarReportSent(at(160)),
            TimingMark::VelocityFrameArrived(at(161)),
        ];
        let latencies = latencies_of(&marks);
        assert_eq!(latencies.len(), 1);
        assert!((latencies[0] - 0.001).abs() < 1e-9);
        assert!((percentile(&[1.0, 2.0, 3.0, 4.0], 0.99) - 4.0).abs() < 1e-12);
    }

    #[test]
    fn only_biases_past_the_rate_limit_are_counted_to_the_command_that_obeys_them() {
        let base = Instant::now();
        let at = |ms: u64| base + Duration::from_millis(ms);
        let rotation = |ms: u64, left: bool| TimingMark::RotationCommandReceived {
            at: at(ms),
            speed_raw: 1000,
            non_negative: left,
        };
        let marks = [
            rotation(0, false),
            rotation(100, false),
            // Obeys the bias at 130 ms after a resend still turning right.
            rotation(131, false),
            rotation(132, true),
            rotation(232, true),
        ];
        // 130 ms is 30 ms after a pair, inside the limit; at 300 ms the limit is open but
        // no command turns right afterwards.
        let latencies = bias_latencies_of(&[(at(130), true), (at(300), false)], &marks);
        assert!(latencies.is_empty(), "{latencies:?}");
        // 60 ms after a pair: counted, to the first command turning its way.
        let marks_open = [rotation(0, false), rotation(65, false), rotation(70, true)];
        let latencies = bias_latencies_of(&[(at(60), true)], &marks_open);
        assert_eq!(latencies.len(), 1);
        assert!((latencies[0] - 0.010).abs() < 1e-9, "{latencies:?}");
    }

    #[test]
    fn the_recorded_stream_holds_every_kind_of_report() {
        let stream = recorded_controller_stream().unwrap();
        let mut decoder = Decoder::default();
        decoder.push(&stream);
        let reports: Vec<_> = decoder
            .frames()
            .map(|frame| mage_rflex::Report::from_frame(&frame.unwrap()).unwrap())
            .collect();
        let has = |wanted: fn(&mage_rflex::Report) -> bool| reports.iter().any(wanted);
        assert!(has(|r| matches!(r, mage_rflex::Report::Motor(_))));
        assert!(has(|r| matches!(r, mage_rflex::Report::Sonar(_))));
        assert!(has(|r| matches!(r, mage_rflex::Report::Ir(_))));
        assert!(has(|r| matches!(r, mage_rflex::Report::Dio(_))));
        assert!(has(|r| matches!(
            r,
            mage_rflex::Report::SystemStatus { .. }
        )));
        assert!(stream.len() > 60_000, "{} bytes", stream.len());
    }
}
