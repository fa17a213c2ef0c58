//! End to end through the rFlex byte protocol: the real `RflexBase` driver, the reactive
//! layer and the wander schemas, against the virtual controller in `hicks`, joined by an
//! in-memory pipe, under paused tokio time.
#![allow(
    clippy::unwrap_used,
    reason = "the helpers are test code: a failed unwrap is a failed test"
)]

use mage_reactive::{ReactiveLayer, ReactiveParameters};
use mage_rflex::{
    Axis, AxisVelocity, Command, Decoder, DioOutput, DioPulse, Report, RflexBase, RflexProfile,
};
use mage_robot::{BaseDriver, BaseLink, DriverError, RobotState, RunClock};
use mage_schema::{GoalRequest, PeriodTable, Scheduler, SchedulerConfig, SchedulerLinks};
use mage_sim::emulator::{
    ControllerOptions, ControllerStatus, DispenserOutput, FaultPlan, FaultRates, RflexHandle,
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
        let mut profile = RflexProfile::load(profile_name).unwrap();
        // The emulator writes its IR bytes with the profile's own curve (coefficient /
        // raw²), so to the driver this robot's ring is calibrated by construction; left
        // uncalibrated, the driver keeps it off and the wander loses its near-range eyes.
        profile.ir.calibrated = true;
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
    send(&mut host, odometry_on()).await;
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
        // Noise both ways, from the emulator's own seeded generators.
        rig.handle.faults.set_noise(0.0005);
        rig.run_for(Duration::from_secs(60)).await;
        let truth = rig.truth();
        let link = rig.link();
        let status = rig.stop().await;
        outcomes.push((truth.pose, truth.distance_m, link, status.protocol_errors));
    }
    assert_eq!(outcomes[0], outcomes[1]);
    assert!(outcomes[0].1 > 3.0);
    assert!(
        outcomes[0].3.total() > 0,
        "the noise reached the controller"
    );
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

/// A raw host on a controller with these options and profile.
async fn raw_controller_with(
    profile_name: &str,
    options: ControllerOptions,
) -> (
    tokio::io::DuplexStream,
    RflexHandle,
    CancellationToken,
    RflexProfile,
) {
    let world = Arc::new(World::builtin("hicks").unwrap());
    let profile = RflexProfile::load(profile_name).unwrap();
    let start = world.default_start();
    let (emulator, handle) =
        RflexEmulator::new(world, profile.clone(), SimConfig::new(9, start), options).unwrap();
    let (host, emulator_end) = tokio::io::duplex(64 * 1024);
    let shutdown = CancellationToken::new();
    tokio::spawn(emulator.serve(emulator_end, shutdown.clone()));
    (host, handle, shutdown, profile)
}

fn planned(spec: &str) -> ControllerOptions {
    ControllerOptions {
        faults: spec.parse::<FaultPlan>().unwrap(),
        ..ControllerOptions::default()
    }
}

/// Every report within `window`, with when the read that completed it returned (from
/// the call), and every read's size and time.
async fn timed_reports(
    host: &mut tokio::io::DuplexStream,
    window: Duration,
) -> (Vec<(Duration, Report)>, Vec<(Duration, usize)>) {
    let mut decoder = Decoder::default();
    let mut buffer = [0_u8; 4096];
    let start = tokio::time::Instant::now();
    let deadline = start + window;
    let mut reports = Vec::new();
    let mut reads = Vec::new();
    while let Ok(Ok(count)) = tokio::time::timeout_at(deadline, host.read(&mut buffer)).await {
        let at = start.elapsed();
        reads.push((at, count));
        decoder.push(&buffer[..count]);
        for frame in decoder.frames() {
            reports.push((at, Report::from_frame(&frame.unwrap()).unwrap()));
        }
    }
    (reports, reads)
}

fn is_sonar(report: &Report) -> bool {
    matches!(report, Report::Sonar(_))
}

/// Odometry pairs every 100 ms, both axes.
fn odometry_on() -> Command {
    Command::SystemReportRequest {
        period_us: 100_000,
        axis_mask: 0b11,
    }
}

fn sonar_on() -> Command {
    Command::SonarRun {
        echo_delay_us: 30_000,
        ping_delay_us: 1250,
        set_delay_us: 0,
        mode: 2,
    }
}

#[tokio::test(start_paused = true)]
async fn the_controller_refuses_what_it_cannot_take_and_counts_each_cause() {
    let (mut host, handle, shutdown, profile) = raw_controller().await;
    send(&mut host, Command::BrakeRelease).await;
    // A translation of 0x1B00 raw, verbatim: the raw escape the notes say the real
    // controller misbehaves on (§2.2, §7.1).
    let escaping = AxisVelocity {
        axis: Axis::Translation,
        speed_raw: 0x1B00,
        acceleration_raw: 15_000,
        torque: 30_000,
        forward: true,
    };
    send(&mut host, Command::SetVelocity(escaping)).await;
    // A brake set with its checksum broken.
    let mut bad = Command::BrakeSet.to_frame().to_bytes();
    bad[6] ^= 0x40;
    host.write_all(&bad).await.unwrap();
    // MOT_SYSTEM_REPORT is the controller's opcode, not a host's.
    let report = Report::Motor(mage_rflex::MotorReport {
        rv: 0,
        timestamp: 0,
        axis: Axis::Translation,
        position_raw: 0,
        velocity_raw: 0,
        acceleration_raw: 0,
        torque: 0,
    });
    host.write_all(&report.to_frame(0).to_bytes())
        .await
        .unwrap();
    // A SYS_STATUS request whose length byte says 2.
    host.write_all(&[0x1B, 0x02, 0x01, 0x00, 0x01, 0x02, 0x02, 0x1B, 0x03])
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(100)).await;
    let status = *handle.status.borrow();
    let errors = status.protocol_errors;
    assert_eq!(
        (
            errors.unstuffed_escape,
            errors.bad_checksum,
            errors.unknown_opcode,
            errors.bad_length
        ),
        (1, 1, 1, 1),
        "{status:?}"
    );
    assert_eq!(status.frames_rejected, 4);
    assert_eq!(status.frames_received, 1, "only the brake release");
    assert_eq!(status.velocity_commands, 0);
    assert_eq!(status.commanded_m_per_s, 0.0);
    assert!(!status.brake_engaged, "the broken brake set was not obeyed");

    // The same command stuffed (`1B 00`) is one literal 0x1B to this controller.
    let mut stuffed = Vec::new();
    Command::SetVelocity(escaping)
        .to_frame()
        .write_to(&mut stuffed, true);
    host.write_all(&stuffed).await.unwrap();
    tokio::time::sleep(Duration::from_millis(50)).await;
    let status = *handle.status.borrow();
    assert_eq!(status.velocity_commands, 1);
    let expected = f64::from(0x1B00) / profile.odometry.distance_raw_per_m;
    assert!(
        (status.commanded_m_per_s - expected).abs() < 1e-12,
        "{status:?}"
    );
    shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn at_9600_baud_a_report_takes_its_time_on_the_line() {
    let (mut host, handle, shutdown, _profile) =
        raw_controller_with("magellan", ControllerOptions::default()).await;
    send(&mut host, odometry_on()).await;
    // Ten pairs, the last requested at 1 s and delivered 71 ms later.
    let (reports, reads) = timed_reports(&mut host, Duration::from_millis(1100)).await;
    // A 34-byte motor frame takes 35.4 ms at 9600 baud; a pair, 70.8 ms, delivered 16
    // bytes (a UART FIFO) at a time.
    assert!(reads.iter().all(|&(_, count)| count <= 16), "{reads:?}");
    let (first_read, _) = reads[0];
    let pair_done = reports
        .iter()
        .filter(|(_, report)| matches!(report, Report::Motor(_)))
        .nth(1)
        .map(|(at, _)| *at)
        .unwrap();
    let on_the_line = pair_done - (first_read - Duration::from_nanos(16 * 1_041_666));
    assert!(
        (on_the_line.as_secs_f64() - 0.0708).abs() < 0.002,
        "{on_the_line:?}"
    );
    let motors = reports
        .iter()
        .filter(|(_, report)| matches!(report, Report::Motor(_)))
        .count();
    assert_eq!(motors, 20, "ten pairs in a second: the line carries them");
    let bytes: usize = reads.iter().map(|(_, count)| count).sum();
    assert_eq!(bytes, 20 * 34);
    let status = *handle.status.borrow();
    assert_eq!(status.bytes_sent, 20 * 34);
    assert_eq!(status.bytes_dropped_overload, 0);
    shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn a_9600_baud_controller_asked_for_every_stream_at_10_hz_sheds_and_counts_the_rest() {
    let (mut host, handle, shutdown, _profile) =
        raw_controller_with("magellan", ControllerOptions::default()).await;
    for command in [
        odometry_on(),
        Command::DioReportsRequest { period_us: 100_000 },
        sonar_on(),
    ] {
        send(&mut host, command).await;
    }
    let (reports, reads) = timed_reports(&mut host, Duration::from_secs(30)).await;
    let bytes: usize = reads.iter().map(|(_, count)| count).sum();
    let status = *handle.status.borrow();
    // The line carried no more than 960 bytes a second, and was kept busy…
    assert!(bytes <= 960 * 30 + 16, "{bytes}");
    assert!(bytes > 900 * 30, "{bytes}");
    assert!(reports.iter().any(|(_, report)| is_sonar(report)));
    // …and what it could not carry was shed and counted, not queued for ever.
    assert!(status.bytes_dropped_overload > 5_000, "{status:?}");
    let dropped = status.dropped_by_stream;
    assert_eq!(status.reports_dropped_overload, dropped.total());
    assert!(dropped.odometry > 0 && dropped.sonar > 0, "{dropped:?}");
    assert!(
        status.backlog_peak_bytes <= 240 + 68 + 18 + 32,
        "{status:?}"
    );
    shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn a_9600_baud_magellan_driver_slows_its_streams_to_what_the_line_carries() {
    let rig = Rig::start("magellan", 13, ControllerOptions::default()).await;
    rig.run_for(Duration::from_secs(60)).await;
    let status = rig.status();
    let link = rig.link();
    let state = rig.state.borrow().clone();
    // The driver says what the line carries and what it asked of it.
    assert_eq!(link.line_capacity_bytes_per_s, 960, "{link:?}");
    assert!(
        link.line_demand_bytes_per_s > 0 && link.line_demand_bytes_per_s <= 960 * 8 / 10,
        "{link:?}"
    );
    assert!(link.connected && !link.stale, "{link:?}");
    assert_eq!(
        link.frames_bad_checksum + link.frames_truncated,
        0,
        "{link:?}"
    );
    // Every stream arrives, whole, and keeps the pace the driver expects of it.
    assert!(state.odometry.is_some());
    assert!(state.sonar.iter().all(Option::is_some), "{:?}", state.sonar);
    assert!(state.bumpers.iter().all(Option::is_some));
    assert!(state.battery.is_some());
    for (name, stream) in state.streams.named() {
        assert_eq!(stream.gaps, 0, "{name}: {stream:?}");
    }
    assert!(status.odometry_streaming && status.sonar_on && status.dio_on);
    // The controller sheds next to nothing.
    assert!(
        status.bytes_dropped_overload * 100 <= status.bytes_sent,
        "{status:?}"
    );
    // The velocity pairs kept coming, and the robot wandered.
    assert_eq!(status.watchdog_trips, 0);
    assert!(rig.truth().distance_m > 3.0, "{:?}", rig.truth());
    rig.stop().await;
}

#[tokio::test(start_paused = true)]
async fn a_dropped_sonar_run_stays_dropped_until_the_host_sends_it_again() {
    let (mut host, handle, shutdown, _profile) =
        raw_controller_with("magellan-pro", planned("drop-sonar@1s")).await;
    send(&mut host, sonar_on()).await;
    let (before, _) = timed_reports(&mut host, Duration::from_millis(1000)).await;
    assert!(before.iter().filter(|(_, r)| is_sonar(r)).count() >= 25);
    let (during, _) = timed_reports(&mut host, Duration::from_secs(2)).await;
    assert!(
        during
            .iter()
            .all(|(at, report)| !is_sonar(report) || *at < Duration::from_millis(5)),
        "{during:?}"
    );
    assert!(!handle.status.borrow().sonar_on);
    assert_eq!(handle.faults.counters().sonar_drops, 1);
    send(&mut host, sonar_on()).await;
    let (after, _) = timed_reports(&mut host, Duration::from_millis(500)).await;
    assert!(after.iter().filter(|(_, r)| is_sonar(r)).count() >= 12);
    shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn a_stall_stops_the_output_for_its_duration_then_it_drains_at_the_line_pace() {
    let (mut host, handle, shutdown, _profile) =
        raw_controller_with("magellan-pro", planned("stall@1s+3s")).await;
    send(&mut host, odometry_on()).await;
    let (_, reads) = timed_reports(&mut host, Duration::from_secs(5)).await;
    let silent = reads
        .iter()
        .filter(|(at, _)| *at > Duration::from_millis(1010) && *at < Duration::from_secs(4));
    assert_eq!(silent.count(), 0, "{reads:?}");
    let resumed: Vec<_> = reads
        .iter()
        .filter(|(at, _)| *at >= Duration::from_secs(4))
        .collect();
    // 3 s of odometry held back, then paced out: 30 pairs of 68 bytes at 11520 bytes/s.
    let held_bytes: usize = resumed
        .iter()
        .filter(|(at, _)| *at < Duration::from_millis(4200))
        .map(|(_, count)| count)
        .sum();
    assert!(held_bytes >= 28 * 68, "{resumed:?}");
    assert!(resumed[0].0 >= Duration::from_secs(4));
    assert_eq!(handle.faults.counters().stalls, 1);
    shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn an_engaged_brake_holds_the_base_until_the_host_releases_it() {
    let (mut host, handle, shutdown, profile) =
        raw_controller_with("magellan-pro", planned("brake-on@2s")).await;
    send(&mut host, Command::BrakeRelease).await;
    let [translation, rotation] = profile.velocity_commands(0.3, 0.0);
    let drive = |host: &mut tokio::io::DuplexStream, steps: u32| {
        let mut host = std::mem::replace(host, tokio::io::duplex(1).0);
        async move {
            for _ in 0..steps {
                send(&mut host, Command::SetVelocity(translation)).await;
                send(&mut host, Command::SetVelocity(rotation)).await;
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            host
        }
    };
    host = drive(&mut host, 19).await;
    assert!(handle.truth.borrow().velocity.translate_m_per_s > 0.25);
    host = drive(&mut host, 20).await;
    let truth = *handle.truth.borrow();
    assert!(truth.velocity.translate_m_per_s.abs() < 1e-9, "{truth:?}");
    let status = *handle.status.borrow();
    assert!(
        status.brake_engaged && status.watchdog_trips == 0,
        "{status:?}"
    );
    assert_eq!(handle.faults.counters().brake_engagements, 1);
    // SYS_STATUS says so.
    send(&mut host, Command::SystemStatusRequest).await;
    let (seen, _) = timed_reports(&mut host, Duration::from_millis(50)).await;
    assert!(
        seen.iter().any(|(_, report)| matches!(
            report,
            Report::SystemStatus {
                brake_engaged: true,
                ..
            }
        )),
        "{seen:?}"
    );
    send(&mut host, Command::BrakeRelease).await;
    host = drive(&mut host, 10).await;
    assert!(handle.truth.borrow().velocity.translate_m_per_s > 0.25);
    drop(host);
    shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn a_controller_planned_to_boot_braked_says_so() {
    let (mut host, handle, shutdown, _profile) =
        raw_controller_with("magellan-pro", planned("brake-on@0s")).await;
    send(&mut host, Command::SystemStatusRequest).await;
    let (seen, _) = timed_reports(&mut host, Duration::from_millis(50)).await;
    assert!(matches!(
        seen[..],
        [(
            _,
            Report::SystemStatus {
                brake_engaged: true,
                ..
            }
        )]
    ));
    assert_eq!(handle.faults.counters().brake_engagements, 1);
    shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn noise_corrupts_both_directions_and_the_robot_carries_on() {
    let rig = Rig::start("magellan-pro", 14, planned("noise@5s:0.001")).await;
    rig.run_for(Duration::from_secs(65)).await;
    let link = rig.link();
    let status = rig.status();
    let injected = rig.handle.faults.counters();
    eprintln!("{link:?}\n{status:?}\n{injected:?}");
    // About 1800 bytes a second go to the host, 800 come from it.
    assert!(injected.bytes_corrupted > 60, "{injected:?}");
    assert!(injected.host_bytes_corrupted > 20, "{injected:?}");
    // The driver saw broken reports; the controller refused broken commands.
    assert!(
        link.frames_bad_checksum + link.frames_truncated > 40,
        "{link:?}"
    );
    assert!(status.protocol_errors.total() > 5, "{status:?}");
    assert!(status.protocol_errors.bad_checksum > 0, "{status:?}");
    assert!(link.connected, "{link:?}");
    assert!(rig.truth().distance_m > 5.0);
    rig.stop().await;
}

#[tokio::test(start_paused = true)]
async fn a_planned_unplug_drops_the_link_and_it_comes_back() {
    let rig = Rig::start("magellan-pro", 15, planned("unplug@20s+5s")).await;
    rig.run_for(Duration::from_secs(23)).await;
    let link = rig.link();
    assert!(!link.connected && link.stale, "{link:?}");
    assert!(rig.handle.faults.link_dropped());
    assert!(rig.truth().velocity.translate_m_per_s.abs() < 1e-6);
    assert!(rig.status().watchdog_trips >= 1);
    rig.run_for(Duration::from_secs(20)).await;
    let link = rig.link();
    assert!(link.connected && !link.stale, "{link:?}");
    assert_eq!(link.reconnects, 1);
    assert!(!rig.handle.faults.link_dropped());
    let injected = rig.handle.faults.counters();
    assert_eq!(injected.unplugs, 1);
    assert!(injected.bytes_lost_to_drop > 0, "{injected:?}");
    rig.stop().await;
}

#[tokio::test(start_paused = true)]
async fn a_planned_window_of_bad_checksums_opens_and_closes_on_time() {
    let (mut host, handle, shutdown, _profile) =
        raw_controller_with("magellan-pro", planned("bad-checksum@1s+1s:1")).await;
    send(&mut host, odometry_on()).await;
    let mut decoder = Decoder::default();
    let mut buffer = [0_u8; 4096];
    let start = tokio::time::Instant::now();
    let deadline = start + Duration::from_secs(3);
    let mut verdicts = Vec::new();
    while let Ok(Ok(count)) = tokio::time::timeout_at(deadline, host.read(&mut buffer)).await {
        decoder.push(&buffer[..count]);
        for frame in decoder.frames() {
            verdicts.push((start.elapsed(), frame.is_ok()));
        }
    }
    let in_window = |at: Duration| at > Duration::from_millis(1010) && at < Duration::from_secs(2);
    assert!(
        verdicts
            .iter()
            .filter(|(at, _)| in_window(*at))
            .all(|(_, ok)| !ok)
    );
    assert!(verdicts.iter().filter(|(at, _)| in_window(*at)).count() >= 18);
    assert!(
        verdicts
            .iter()
            .filter(|(at, _)| *at < Duration::from_secs(1) || *at > Duration::from_millis(2010))
            .all(|(_, ok)| *ok),
        "{verdicts:?}"
    );
    assert_eq!(handle.faults.counters().bad_checksums, 20);
    shutdown.cancel();
}

/// Samples the run every 10 ms until `until` (on the rig's clock, from now), calling
/// `each` with the time since the start of the sampling, the state and the controller.
async fn sample(
    rig: &Rig,
    until: Duration,
    mut each: impl FnMut(Duration, &RobotState, &ControllerStatus),
) {
    let started = tokio::time::Instant::now();
    while started.elapsed() < until {
        tokio::time::sleep(Duration::from_millis(10)).await;
        let state = rig.state.borrow().clone();
        each(started.elapsed(), &state, &rig.status());
    }
}

#[tokio::test(start_paused = true)]
async fn a_lost_sonar_run_stops_the_robot_until_the_driver_asks_again_and_it_drives_on() {
    let rig = Rig::start("magellan-pro", 21, planned("drop-sonar@10s")).await;
    rig.run_for(Duration::from_secs(9)).await;
    let profile = RflexProfile::load("magellan-pro").unwrap();
    // The expected sonar period: a whole ring of pings.
    let ring = profile.sonar.ring_period();
    let mut last_sonar_at: Option<Duration> = None;
    let mut dropped_at: Option<Duration> = None;
    let mut stopped_at: Option<Duration> = None;
    let mut moving_again_at: Option<Duration> = None;
    let mut moving_while_silent = 0;
    sample(&rig, Duration::from_secs(6), |at, state, status| {
        let sonar = state.streams.sonar;
        if dropped_at.is_none() {
            if status.sonar_on {
                last_sonar_at = Some(at);
            } else {
                dropped_at = Some(at);
            }
        }
        let commanded = status.commanded_m_per_s != 0.0 || status.commanded_rad_per_s != 0.0;
        if dropped_at.is_some() && stopped_at.is_none() && !commanded {
            stopped_at = Some(at);
        }
        if sonar.state == mage_robot::StreamState::Silent && commanded && stopped_at.is_some() {
            moving_while_silent += 1;
        }
        if stopped_at.is_some() && moving_again_at.is_none() && commanded && status.sonar_on {
            moving_again_at = Some(at);
        }
    })
    .await;
    let last_sonar_at = last_sonar_at.unwrap();
    let stopped_at = stopped_at.expect("the motors were never stopped");
    // Stopped within 300 ms of the third missed period, and not before the second.
    let quiet = stopped_at - last_sonar_at;
    eprintln!("stopped {quiet:?} after the last sonar report");
    assert!(quiet <= ring * 3 + Duration::from_millis(300), "{quiet:?}");
    assert!(quiet >= ring * 2, "stopped for another reason: {quiet:?}");
    assert_eq!(moving_while_silent, 0);
    let state = rig.state.borrow().clone();
    assert_eq!(state.streams.sonar.gaps, 1, "{:?}", state.streams.sonar);
    assert!(state.streams.sonar.rerequests >= 1);
    assert_eq!(state.streams.sonar.state, mage_robot::StreamState::Fresh);
    // The driver's SONAR_RUN brought the ring back, and the robot drives on.
    assert!(rig.status().sonar_on);
    assert!(moving_again_at.is_some(), "never moved again");
    let before = rig.truth().distance_m;
    rig.run_for(Duration::from_secs(5)).await;
    assert!(rig.truth().distance_m > before + 0.5, "{:?}", rig.truth());
    assert_eq!(rig.truth().contacts, 0);
    rig.stop().await;
}

#[tokio::test(start_paused = true)]
async fn a_brake_that_engages_while_driving_is_released_and_the_robot_drives_on() {
    let rig = Rig::start("magellan-pro", 22, planned("brake-on@10s")).await;
    rig.run_for(Duration::from_secs(9)).await;
    let mut engaged: Option<(Duration, f64)> = None;
    let mut released_at: Option<Duration> = None;
    let mut driver_saw_it = false;
    sample(&rig, Duration::from_secs(12), |at, state, status| {
        driver_saw_it |= state.brake_engaged == Some(true);
        if engaged.is_none() && status.brake_engaged {
            engaged = Some((at, rig.truth().distance_m));
        }
        if engaged.is_some() && released_at.is_none() && !status.brake_engaged {
            released_at = Some(at);
        }
    })
    .await;
    assert_eq!(rig.handle.faults.counters().brake_engagements, 1);
    let (engaged_at, stuck_at_m) = engaged.expect("the plan set the brake");
    assert!(driver_saw_it, "SYS_STATUS's brake never reached the state");
    let released_at = released_at.expect("the brake was never released");
    // The status is asked every two seconds and the release sent at most once a second.
    let held = released_at - engaged_at;
    assert!(held <= Duration::from_secs(4), "{held:?}");
    assert_eq!(rig.state.borrow().brake_engaged, Some(false));
    assert!(
        rig.truth().distance_m > stuck_at_m + 0.5,
        "{:?}",
        rig.truth()
    );
    rig.stop().await;
}

/// A room 4 m by 2 m whose east wall begins at x = 3.5 m.
fn room_with_a_wall() -> World {
    const RESOLUTION_M: f64 = 0.05;
    let (width, height) = (80, 40);
    let cells = (0..width * height)
        .map(|index| {
            let x_m = ((index % width) as f64 + 0.5) * RESOLUTION_M;
            let y_m = ((index / width) as f64 + 0.5) * RESOLUTION_M;
            if (0.25..3.5).contains(&x_m) && (0.25..1.75).contains(&y_m) {
                mage_sim::Cell::Free
            } else {
                mage_sim::Cell::Occupied
            }
        })
        .collect();
    World::from_cells(
        "wall",
        RESOLUTION_M,
        mage_robot::Pose2D::identity(),
        width,
        height,
        cells,
        None,
    )
    .unwrap()
}

#[tokio::test(start_paused = true)]
async fn calibrating_the_ir_against_a_wall_recovers_the_curve_the_controller_follows() {
    let world = Arc::new(room_with_a_wall());
    let mut profile = RflexProfile::load("magellan-pro").unwrap();
    // The sensor facing straight ahead.
    let sensor = profile
        .robot
        .ir
        .iter()
        .position(|pose| pose.heading_rad.abs() < 1e-9)
        .unwrap();
    let ring_radius_m = profile.robot.ir[sensor].x_m;
    // The emulator writes its IR bytes with this curve: the calibration must find it.
    let truth_coefficient = 2500.0;
    profile.ir.coefficient_m = truth_coefficient;
    let mut points = Vec::new();
    for distance_m in [0.10, 0.15, 0.20, 0.30, 0.40] {
        let start = mage_robot::Pose2D::new(3.5 - ring_radius_m - distance_m, 1.0, 0.0);
        let (emulator, _handle) = RflexEmulator::new(
            Arc::clone(&world),
            profile.clone(),
            SimConfig::new(3, start),
            ControllerOptions::default(),
        )
        .unwrap();
        let (mut host, emulator_end) = tokio::io::duplex(64 * 1024);
        let shutdown = CancellationToken::new();
        let served = tokio::spawn(emulator.serve(emulator_end, shutdown.clone()));
        let (mean_raw, samples) =
            mage_rflex::calibrate::measure_raw(&mut host, &profile, sensor, Duration::from_secs(2))
                .await
                .unwrap();
        assert!(samples >= 5, "{samples} samples at {distance_m} m");
        points.push(mage_rflex::calibrate::IrPoint {
            distance_m,
            mean_raw,
            samples,
        });
        shutdown.cancel();
        served.await.unwrap().unwrap();
    }
    let (coefficient, near_m, far_m) = mage_rflex::calibrate::fit(&points).unwrap();
    assert!(
        (coefficient - truth_coefficient).abs() < 0.1 * truth_coefficient,
        "{coefficient} from {points:?}"
    );
    assert_eq!((near_m, far_m), (0.10, 0.40));
    // Nearer is brighter.
    assert!(
        points
            .windows(2)
            .all(|pair| pair[0].mean_raw > pair[1].mean_raw)
    );
}
