//! End to end through the rFlex byte protocol: the real `RflexBase` driver, the reactive
//! layer and the wander schemas, against the virtual controller in `hicks`, joined by an
//! in-memory pipe, under paused tokio time.
#![allow(
    clippy::unwrap_used,
    reason = "the helpers are test code: a failed unwrap is a failed test"
)]

use mage_reactive::{ReactiveLayer, ReactiveParameters};
use mage_rflex::{Command, Decoder, DioOutput, DioPulse, Report, RflexBase, RflexProfile};
use mage_robot::{BaseDriver, BaseLink, DriverError, RobotState, RunClock};
use mage_schema::{GoalRequest, PeriodTable, Scheduler, SchedulerConfig, SchedulerLinks};
use mage_sim::emulator::{
    ControllerOptions, ControllerStatus, DispenserOutput, FaultRates, RflexHandle,
};
use mage_sim::{GroundTruth, RflexEmulator, SimConfig, World};
use std::sync::Arc;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::{mpsc, watch};
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;

/// The robot, its layers and the emulator, running.
struct Rig {
    handle: RflexHandle,
    state: watch::Receiver<RobotState>,
    layers_shutdown: CancellationToken,
    emulator_shutdown: CancellationToken,
    driver: JoinHandle<Result<(), DriverError>>,
    emulator: JoinHandle<std::io::Result<()>>,
}

impl Rig {
    async fn start(profile_name: &str, seed: u64, options: ControllerOptions) -> Self {
        Self::start_with(profile_name, seed, options, None).await
    }

    /// A rig whose driver pulses digital outputs on request.
    async fn with_outputs(
        profile_name: &str,
        seed: u64,
        options: ControllerOptions,
    ) -> (Self, mpsc::Sender<DioPulse>) {
        let (pulses, receiver) = mpsc::channel(4);
        let rig = Self::start_with(profile_name, seed, options, Some(receiver)).await;
        (rig, pulses)
    }

    async fn start_with(
        profile_name: &str,
        seed: u64,
        options: ControllerOptions,
        pulses: Option<mpsc::Receiver<DioPulse>>,
    ) -> Self {
        let world = Arc::new(World::builtin("hicks").unwrap());
        let profile = RflexProfile::load(profile_name).unwrap();
        let start = world.default_start();
        let (emulator, handle) = RflexEmulator::new(
            Arc::clone(&world),
            profile.clone(),
            SimConfig::new(seed, start),
            options,
        )
        .unwrap();
        let (driver_end, emulator_end) = tokio::io::duplex(64 * 1024);
        let emulator_shutdown = CancellationToken::new();
        let emulator = tokio::spawn(emulator.serve(emulator_end, emulator_shutdown.clone()));

        let clock = RunClock::start();
        let layers_shutdown = CancellationToken::new();
        let robot = profile.robot.clone();
        let (state_tx, state_rx) = watch::channel(RobotState::for_profile(&robot));
        let (command_tx, command_rx) = watch::channel(None);
        let (bias_tx, bias_rx) = watch::channel(None);
        let (periods_tx, periods_rx) = watch::channel(PeriodTable::new());
        let (_goals_tx, goals_rx) = watch::channel(GoalRequest::default());
        let scheduler = Scheduler::new(
            mage_schema::standard_schemas(),
            SchedulerConfig {
                start_in_map: start,
                ..SchedulerConfig::default()
            },
            SchedulerLinks {
                state: state_rx.clone(),
                periods: periods_rx,
                goals: goals_rx,
                bias: bias_tx,
                clock,
            },
        )
        .unwrap();
        // No planner here: the paper's table (wander, boredom) is what `explore` runs.
        periods_tx
            .send(PeriodTable::paper_default().restricted_to(&scheduler.schema_names()))
            .unwrap();
        tokio::spawn(async move {
            // Keeps the table's sender alive for the run.
            let _periods = periods_tx;
            let _goals = _goals_tx;
            std::future::pending::<()>().await;
        });
        tokio::spawn(scheduler.run(layers_shutdown.clone()));
        tokio::spawn(mage_reactive::run(
            state_rx.clone(),
            bias_rx,
            command_tx,
            clock,
            ReactiveLayer::new(&robot, ReactiveParameters::default()),
            layers_shutdown.clone(),
        ));
        let mut base = RflexBase::over_stream(profile, driver_end);
        if let Some(pulses) = pulses {
            base = base.with_digital_outputs(pulses);
        }
        let driver = tokio::spawn(base.run(BaseLink {
            state: state_tx,
            commands: command_rx,
            clock,
            shutdown: layers_shutdown.clone(),
        }));
        Self {
            handle,
            state: state_rx,
            layers_shutdown,
            emulator_shutdown,
            driver,
            emulator,
        }
    }

    fn truth(&self) -> GroundTruth {
        *self.handle.truth.borrow()
    }

    fn status(&self) -> ControllerStatus {
        *self.handle.status.borrow()
    }

    fn link(&self) -> mage_robot::LinkHealth {
        self.state.borrow().base_link
    }

    async fn run_for(&self, duration: Duration) {
        tokio::time::sleep(duration).await;
    }

    /// Stops the layers and the driver (which runs its shutdown sequence through the
    /// emulator), then the emulator.
    async fn stop(self) -> ControllerStatus {
        self.layers_shutdown.cancel();
        self.driver.await.unwrap().unwrap();
        // Let the last frames of the shutdown sequence reach the controller.
        tokio::time::sleep(Duration::from_millis(50)).await;
        let status = *self.handle.status.borrow();
        self.emulator_shutdown.cancel();
        self.emulator.await.unwrap().unwrap();
        status
    }
}

#[tokio::test(start_paused = true)]
async fn ten_minutes_of_wander_through_the_byte_protocol_without_a_contact() {
    let rig = Rig::start("magellan-pro", 1, ControllerOptions::default()).await;
    rig.run_for(Duration::from_secs(600)).await;
    let truth = rig.truth();
    let link = rig.link();
    let status = rig.status();
    eprintln!("{truth:?}\n{link:?}\n{status:?}");
    assert_eq!(truth.contacts, 0, "{truth:?}");
    assert!(
        truth.distance_m > 30.0,
        "wandered only {} m",
        truth.distance_m
    );
    assert!(link.connected && !link.stale, "{link:?}");
    assert_eq!(link.reconnects, 0);
    // A clean line: every report the controller sent arrived whole.
    assert_eq!(
        link.frames_bad_checksum + link.frames_truncated,
        0,
        "{link:?}"
    );
    assert!(link.frames_ok > 20_000, "{link:?}");
    assert_eq!(link.implausible_jumps, 0);
    assert_eq!(status.frames_rejected, 0);
    assert_eq!(status.watchdog_trips, 0, "the driver kept the watchdog fed");
    assert!(status.velocity_commands > 2 * 600 * 10 - 100);
    // The odometry integrated by the driver from the encoder frames follows the truth
    // about as well as the simulator's own dead reckoning does.
    let state = rig.state.borrow().clone();
    let odometry = state.odometry.unwrap();
    assert!(odometry.distance_travelled_m > 0.9 * truth.distance_m);
    assert!(state.sonar.iter().all(Option::is_some));
    assert!(state.ir.iter().all(Option::is_some));
    assert!(state.bumpers.iter().all(Option::is_some));
    let battery = state.battery.unwrap();
    assert!((battery.voltage_v - 23.83).abs() < 0.05, "{battery:?}");

    let status = rig.stop().await;
    // The shutdown sequence: streams off, sonar and IR off, brake on.
    assert!(status.brake_engaged);
    assert!(!status.odometry_streaming && !status.sonar_on && !status.ir_on && !status.dio_on);
}

#[tokio::test(start_paused = true)]
async fn a_faulty_line_is_survived_the_robot_still_moves_and_never_hits_a_wall() {
    let rig = Rig::start("magellan-pro", 2, ControllerOptions::default()).await;
    rig.handle.faults.set_rates(FaultRates {
        garbage: 0.03,
        bad_checksum: 0.03,
        truncation: 0.03,
    });
    rig.run_for(Duration::from_secs(60)).await;
    // A stalled controller for a moment: shorter than the driver's silence timeout.
    rig.handle.faults.stall_output(Duration::from_millis(400));
    rig.run_for(Duration::from_secs(120)).await;
    rig.handle.faults.inject_garbage(300);
    rig.run_for(Duration::from_secs(60)).await;

    let truth = rig.truth();
    let link = rig.link();
    let injected = rig.handle.faults.counters();
    assert_eq!(truth.contacts, 0, "{truth:?}");
    assert!(truth.distance_m > 15.0, "moved only {} m", truth.distance_m);
    assert!(
        injected.bad_checksums > 100 && injected.truncations > 100,
        "{injected:?}"
    );
    assert_eq!(injected.stalls, 1);
    assert!(link.frames_bad_checksum > 50, "{link:?}");
    assert!(link.frames_truncated > 50, "{link:?}");
    assert!(link.garbage_bytes > 300, "{link:?}");
    assert!(link.connected, "{link:?}");
    rig.stop().await;
}

#[tokio::test(start_paused = true)]
async fn a_dropped_link_stops_the_robot_and_is_recovered_when_restored() {
    let rig = Rig::start("magellan-pro", 3, ControllerOptions::default()).await;
    rig.run_for(Duration::from_secs(30)).await;
    assert!(rig.truth().distance_m > 2.0);
    assert!(rig.link().connected);

    rig.handle.faults.drop_link();
    rig.run_for(Duration::from_secs(5)).await;
    let link = rig.link();
    assert!(!link.connected && link.stale, "{link:?}");
    // The controller's watchdog stopped the base when the commands stopped coming.
    let truth = rig.truth();
    assert!(truth.velocity.translate_m_per_s.abs() < 1e-6, "{truth:?}");
    assert!(rig.status().watchdog_trips >= 1);
    let parked_at = truth.distance_m;
    rig.run_for(Duration::from_secs(5)).await;
    assert!((rig.truth().distance_m - parked_at).abs() < 1e-9);

    rig.handle.faults.restore_link();
    rig.run_for(Duration::from_secs(30)).await;
    let link = rig.link();
    assert!(link.connected && !link.stale, "{link:?}");
    assert_eq!(link.reconnects, 1);
    assert!(rig.truth().distance_m > parked_at + 2.0, "moves again");
    assert_eq!(rig.truth().contacts, 0);
    rig.stop().await;
}

#[tokio::test(start_paused = true)]
async fn encoders_that_wrap_past_32_bits_are_integrated_without_a_jump() {
    let options = ControllerOptions {
        // About 3 cm of travel and 0.2 mrad of turn before either counter wraps.
        encoder_origin_raw: [i32::MAX - 1000, i32::MIN + 1],
        ..ControllerOptions::default()
    };
    let rig = Rig::start("magellan-pro", 4, options).await;
    rig.run_for(Duration::from_secs(60)).await;
    let link = rig.link();
    assert_eq!(link.implausible_jumps, 0, "{link:?}");
    let odometry = rig.state.borrow().odometry.unwrap();
    let truth = rig.truth();
    assert!(odometry.distance_travelled_m > 0.9 * truth.distance_m);
    assert!(truth.distance_m > 3.0);
    rig.stop().await;
}

#[tokio::test(start_paused = true)]
async fn a_b21r_speaks_its_own_ids_and_bumper_addresses() {
    let rig = Rig::start("b21r", 5, ControllerOptions::default()).await;
    rig.run_for(Duration::from_secs(20)).await;
    let state = rig.state.borrow().clone();
    assert_eq!(state.sonar.len(), 48);
    assert!(
        state.sonar.iter().all(Option::is_some),
        "every b21r id maps"
    );
    assert_eq!(state.bumpers.len(), 14);
    assert!(state.bumpers.iter().all(Option::is_some));
    assert_eq!(rig.link().frames_bad_checksum, 0);
    assert_eq!(rig.truth().contacts, 0);
    rig.stop().await;
}

/// A host that speaks raw frames to the controller, for what the driver never does.
async fn raw_controller() -> (
    tokio::io::DuplexStream,
    RflexHandle,
    CancellationToken,
    RflexProfile,
) {
    let world = Arc::new(World::builtin("hicks").unwrap());
    let profile = RflexProfile::load("magellan-pro").unwrap();
    let start = world.default_start();
    let (emulator, handle) = RflexEmulator::new(
        world,
        profile.clone(),
        SimConfig::new(9, start),
        ControllerOptions::default(),
    )
    .unwrap();
    let (host, emulator_end) = tokio::io::duplex(64 * 1024);
    let shutdown = CancellationToken::new();
    tokio::spawn(emulator.serve(emulator_end, shutdown.clone()));
    (host, handle, shutdown, profile)
}

async fn send(host: &mut tokio::io::DuplexStream, command: Command) {
    host.write_all(&command.to_frame().to_bytes())
        .await
        .unwrap();
}

/// Every report the controller sends within `window`.
async fn reports(host: &mut tokio::io::DuplexStream, window: Duration) -> Vec<Report> {
    let mut decoder = Decoder::default();
    let mut buffer = [0_u8; 4096];
    let deadline = tokio::time::Instant::now() + window;
    let mut reports = Vec::new();
    while let Ok(Ok(count)) = tokio::time::timeout_at(deadline, host.read(&mut buffer)).await {
        decoder.push(&buffer[..count]);
        for frame in decoder.frames() {
            reports.push(Report::from_frame(&frame.unwrap()).unwrap());
        }
    }
    reports
}

#[tokio::test(start_paused = true)]
async fn the_watchdog_stops_the_motors_when_commands_stop() {
    let (mut host, handle, shutdown, profile) = raw_controller().await;
    // Braked at power-on: a velocity command alone does not move the base.
    let [translation, rotation] = profile.velocity_commands(0.3, 0.0);
    send(&mut host, Command::SetVelocity(translation)).await;
    send(&mut host, Command::SetVelocity(rotation)).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_eq!(handle.truth.borrow().distance_m, 0.0);

    send(&mut host, Command::BrakeRelease).await;
    for _ in 0..10 {
        send(&mut host, Command::SetVelocity(translation)).await;
        send(&mut host, Command::SetVelocity(rotation)).await;
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let moving = *handle.truth.borrow();
    assert!(moving.velocity.translate_m_per_s > 0.25, "{moving:?}");
    assert_eq!(handle.status.borrow().watchdog_trips, 0);
    // No more commands: within the watchdog's 500 ms and the ramp down, it stops.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let stopped = *handle.truth.borrow();
    assert!(
        stopped.velocity.translate_m_per_s.abs() < 1e-9,
        "{stopped:?}"
    );
    let status = *handle.status.borrow();
    assert_eq!(status.watchdog_trips, 1);
    assert!(status.watchdog_tripped);
    shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn the_controller_answers_and_streams_in_the_real_format() {
    let (mut host, _handle, shutdown, profile) = raw_controller().await;
    send(&mut host, Command::SystemStatusRequest).await;
    send(
        &mut host,
        Command::SystemReportRequest {
            period_us: 100_000,
            axis_mask: 0b11,
        },
    )
    .await;
    send(&mut host, Command::DioReportsRequest { period_us: 100_000 }).await;
    send(
        &mut host,
        Command::SonarRun {
            echo_delay_us: 30_000,
            ping_delay_us: 1250,
            set_delay_us: 0,
            mode: 2,
        },
    )
    .await;
    send(
        &mut host,
        Command::IrRun {
            parameters: [0, 70, 10, 20, 150],
            mode: 2,
        },
    )
    .await;
    let seen = reports(&mut host, Duration::from_secs(1)).await;
    let count = |wanted: fn(&Report) -> bool| seen.iter().filter(|r| wanted(r)).count();
    let Some(Report::SystemStatus {
        battery_raw,
        brake_engaged,
        ..
    }) = seen.first()
    else {
        panic!("the status reply comes first: {seen:?}");
    };
    assert_eq!(*battery_raw, 2400, "24 V full battery, 0.01 V per raw");
    assert!(*brake_engaged);
    // Ten odometry pairs a second, axis 0 then axis 1.
    let motors: Vec<_> = seen
        .iter()
        .filter_map(|report| match report {
            Report::Motor(motor) => Some(motor.axis.number()),
            _ => None,
        })
        .collect();
    assert!((18..=20).contains(&motors.len()), "{motors:?}");
    assert!(motors.chunks(2).all(|pair| pair == [0, 1]));
    // One transducer per 31.25 ms, with ids of both boards.
    let sonar_ids: Vec<u8> = seen
        .iter()
        .filter_map(|report| match report {
            Report::Sonar(sonar) => Some(sonar.echoes[0].id),
            _ => None,
        })
        .collect();
    assert!(sonar_ids.len() >= 30, "{}", sonar_ids.len());
    assert!(
        sonar_ids
            .iter()
            .all(|&id| profile.sonar_index(id).is_some())
    );
    assert!(sonar_ids.contains(&0x10) && sonar_ids.contains(&0x07));
    // The Magellan's two IR banks make a 27-byte (0x1B) payload: stuffed on the wire,
    // decoded whole.
    assert!(count(|r| matches!(r, Report::Ir(ir) if ir.banks.len() == 2)) >= 9);
    assert!(count(|r| matches!(r, Report::DioReportsAck { .. })) == 1);
    // Bit-style bumpers at 0x40 and 0x41, at once and then ten times a second.
    assert!(count(|r| matches!(r, Report::Dio(dio) if dio.address == 0x41 && dio.data == 0)) >= 10);
    shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn the_same_seed_gives_the_same_run_through_the_bytes() {
    let mut outcomes = Vec::new();
    for _ in 0..2 {
        let rig = Rig::start("magellan-pro", 11, ControllerOptions::default()).await;
        rig.handle.faults.set_rates(FaultRates {
            garbage: 0.01,
            bad_checksum: 0.01,
            truncation: 0.01,
        });
        rig.run_for(Duration::from_secs(60)).await;
        let truth = rig.truth();
        let link = rig.link();
        rig.stop().await;
        outcomes.push((truth.pose, truth.distance_m, link));
    }
    assert_eq!(outcomes[0], outcomes[1]);
    assert!(outcomes[0].1 > 3.0);
}

#[tokio::test(start_paused = true)]
async fn a_pulse_on_the_dispenser_output_lays_one_ring_where_the_robot_truly_is() {
    let (rig, pulses) = Rig::with_outputs("magellan-pro", 12, ControllerOptions::default()).await;
    let mut rings = rig.handle.rings.clone();
    // Wander a while, so that the true pose is far from the start and from the
    // odometry's own frame.
    rig.run_for(Duration::from_secs(20)).await;
    assert!(rig.truth().distance_m > 1.0, "{:?}", rig.truth());
    assert!(rings.borrow().is_empty());

    // The host pulses the output the emulator's dispenser listens on, by its spec.
    let dispenser = DispenserOutput::default();
    let output = DioOutput::parse(&dispenser.spec_string()).unwrap();
    let (pulse, answer) = DioPulse::of(output, Duration::from_millis(200));
    pulses.send(pulse).await.unwrap();
    assert!(answer.await.unwrap().is_ok());
    let laid = tokio::time::timeout(Duration::from_secs(1), rings.wait_for(|r| !r.is_empty()))
        .await
        .unwrap()
        .unwrap()
        .clone();
    let truth = rig.truth();
    let odometry = rig.state.borrow().odometry.unwrap().pose_in_odom;
    assert_eq!(laid.len(), 1);
    let ring = laid[0];
    assert!(ring.estimated_in_map.is_none());
    let off_truth_m = (ring.x_m - truth.pose.x_m).hypot(ring.y_m - truth.pose.y_m);
    let off_odometry_m = (ring.x_m - odometry.x_m).hypot(ring.y_m - odometry.y_m);
    eprintln!("{ring:?}\n{truth:?}\nodometry {odometry:?}");
    assert!(off_truth_m < 0.01, "{off_truth_m} m from the true pose");
    assert!(off_odometry_m > 1.0, "the truth, not the odometry");

    // Through the "off" and beyond: still one ring.
    rig.run_for(Duration::from_secs(1)).await;
    // Another address, or another bit of the dispenser's address, lays nothing.
    for other in ["dio:0x51:0", "dio:0x50:1"] {
        let (pulse, answer) =
            DioPulse::of(DioOutput::parse(other).unwrap(), Duration::from_millis(200));
        pulses.send(pulse).await.unwrap();
        assert!(answer.await.unwrap().is_ok(), "{other}");
    }
    rig.run_for(Duration::from_secs(1)).await;
    assert_eq!(rings.borrow().len(), 1);
    let link = rig.link();
    assert!(link.connected && link.frames_bad_checksum == 0, "{link:?}");

    let status = rig.stop().await;
    // Three pulses, on and off each, every one acknowledged.
    assert_eq!(status.dio_sets, 6, "{status:?}");
    assert_eq!(status.rings_laid, 1);
    assert_eq!(status.frames_rejected, 0);
    assert_eq!(rings.borrow().len(), 1);
}

#[tokio::test(start_paused = true)]
async fn every_dio_set_is_acknowledged_and_only_a_rising_edge_lays_a_ring() {
    let (mut host, handle, shutdown, _profile) = raw_controller().await;
    let set = |state: u8, mask: u8| Command::DioSet {
        address: 0x50,
        offset: 0,
        state,
        mask,
    };
    // On, on again (no edge), off, on through another bit's set (bit 0 untouched), on.
    for command in [
        set(0x01, 0x01),
        set(0x01, 0x01),
        set(0x00, 0x01),
        set(0x02, 0x03),
        set(0xFF, 0x01),
    ] {
        send(&mut host, command).await;
    }
    let seen = reports(&mut host, Duration::from_millis(50)).await;
    let acks = seen
        .iter()
        .filter(|report| matches!(report, Report::DioSetAck { .. }))
        .count();
    assert_eq!(acks, 5, "{seen:?}");
    let status = *handle.status.borrow();
    assert_eq!((status.dio_sets, status.rings_laid), (5, 2));
    let truth = *handle.truth.borrow();
    let rings = handle.rings.borrow().clone();
    assert_eq!(rings.len(), 2);
    assert!(
        rings
            .iter()
            .all(|ring| (ring.x_m, ring.y_m) == (truth.pose.x_m, truth.pose.y_m))
    );
    shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn a_controller_without_a_dispenser_only_acknowledges() {
    let world = Arc::new(World::builtin("hicks").unwrap());
    let profile = RflexProfile::load("magellan-pro").unwrap();
    let start = world.default_start();
    let (emulator, handle) = RflexEmulator::new(
        world,
        profile,
        SimConfig::new(9, start),
        ControllerOptions {
            dispenser: None,
            ..ControllerOptions::default()
        },
    )
    .unwrap();
    let (mut host, emulator_end) = tokio::io::duplex(64 * 1024);
    let shutdown = CancellationToken::new();
    tokio::spawn(emulator.serve(emulator_end, shutdown.clone()));
    send(
        &mut host,
        Command::DioSet {
            address: 0x50,
            offset: 0,
            state: 0x01,
            mask: 0x01,
        },
    )
    .await;
    let seen = reports(&mut host, Duration::from_millis(50)).await;
    assert!(
        matches!(seen.as_slice(), [Report::DioSetAck { .. }]),
        "{seen:?}"
    );
    assert!(handle.rings.borrow().is_empty());
    assert_eq!(handle.status.borrow().dio_sets, 1);
    shutdown.cancel();
}
