//! The sensor, collision, odometry and driver behaviour of the simulated base.

use super::*;
use crate::SimBase;
use crate::world::Cell;
use mage_robot::{BaseDriver, BaseLink, RunClock};
use std::f64::consts::{FRAC_PI_2, PI};
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

/// An empty square room `size_m` across with walls one cell thick.
fn open_room(size_m: f64, resolution_m: f64) -> Arc<World> {
    let cells_across = (size_m / resolution_m).round() as usize;
    let last = cells_across - 1;
    let cells = (0..cells_across * cells_across)
        .map(|index| {
            let (column, row) = (index % cells_across, index / cells_across);
            if column == 0 || row == 0 || column == last || row == last {
                Cell::Occupied
            } else {
                Cell::Free
            }
        })
        .collect();
    Arc::new(
        World::from_cells(
            "open",
            resolution_m,
            Pose2D::identity(),
            cells_across,
            cells_across,
            cells,
            None,
        )
        .unwrap(),
    )
}

fn quiet_sonar(mut config: SimConfig) -> SimConfig {
    config.sonar.false_echo_probability = 0.0;
    config
}

fn command(translate_m_per_s: f64, rotate_rad_per_s: f64, issued_at: Stamp) -> MotionCommand {
    MotionCommand {
        translate_m_per_s,
        rotate_rad_per_s,
        issued_at,
    }
}

/// Steps a simulation for `seconds` under a constant command, publishing into `state`.
fn drive(
    simulation: &mut Simulation,
    state: &mut RobotState,
    tick: &mut u32,
    seconds: f64,
    translate_m_per_s: f64,
    rotate_rad_per_s: f64,
) {
    let period = simulation.tick_period();
    let ticks = (seconds / period.as_secs_f64()).round() as u32;
    for _ in 0..ticks {
        let now = period * *tick;
        simulation.step(
            Some(&command(translate_m_per_s, rotate_rad_per_s, now)),
            now,
        );
        simulation.publish(state);
        *tick += 1;
    }
}

// The front transducer (index 11) sits 0.2 m ahead of the centre, facing forward.
const FRONT: usize = 11;

#[test]
fn a_wall_straight_ahead_returns_its_distance() {
    let world = open_room(10.0, 0.05);
    // The east wall's inner face is at 9.95 m; the transducer at 6.2 m sees 3.75 m.
    let config = quiet_sonar(SimConfig::new(3, Pose2D::new(6.0, 5.0, 0.0)));
    let mut simulation = Simulation::new(world, config).unwrap();
    let readings: Vec<f64> = (0..200)
        .map(|_| simulation.fire_sonar(FRONT).expect("an echo"))
        .collect();
    let mean = readings.iter().sum::<f64>() / readings.len() as f64;
    assert!((mean - 3.75).abs() < 0.01, "mean {mean}");
    let sigma = 0.01 + 0.01 * 3.75;
    assert!(
        readings
            .iter()
            .all(|range| (range - 3.75).abs() < 5.0 * sigma)
    );
    assert!(
        readings
            .iter()
            .any(|range| (range - 3.75).abs() > 0.1 * sigma)
    );
}

#[test]
fn a_wall_met_at_a_grazing_angle_returns_no_echo() {
    // A 30 m room: only the east wall, 2.8 m from the transducer, is within range, met
    // 60° off its normal; every ray of the cone is more than 22.5° off.
    let world = open_room(30.0, 0.05);
    let config = quiet_sonar(SimConfig::new(4, Pose2D::new(27.0, 5.0, PI / 3.0)));
    let mut simulation = Simulation::new(world, config).unwrap();
    assert!((0..100).all(|_| simulation.fire_sonar(FRONT).is_none()));
    // Turned to face the wall, the same transducer hears it.
    simulation.pose = Pose2D::new(27.0, 5.0, 0.0);
    assert!(simulation.fire_sonar(FRONT).is_some());
}

#[test]
fn a_reading_inside_the_minimum_range_is_dropped() {
    let world = open_room(10.0, 0.05);
    // 0.45 m from the wall: the transducer is 0.25 m from it, inside the 0.3 m minimum.
    let config = quiet_sonar(SimConfig::new(5, Pose2D::new(9.5, 5.0, 0.0)));
    let mut simulation = Simulation::new(world, config).unwrap();
    assert!((0..100).all(|_| simulation.fire_sonar(FRONT).is_none()));
    // The IR ring sees it: IR 15 faces forward.
    let infrared = simulation.read_infrared(15).expect("IR within 5..50 cm");
    assert!((infrared - 0.25).abs() < 0.03, "{infrared}");
}

#[test]
fn the_ir_ring_is_skipped_only_where_no_beam_can_reach_a_wall() {
    let world = open_room(10.0, 0.05);
    let config = SimConfig::new(5, Pose2D::new(5.0, 5.0, 0.0));
    let mut simulation = Simulation::new(world.clone(), config).unwrap();
    for x_m in [1.5, 1.2, 0.95, 0.9, 0.8, 0.7] {
        simulation.pose = Pose2D::new(x_m, 5.0, 0.3);
        let blind = world.clearance_at(x_m, 5.0) > simulation.infrared_reach_m;
        let seen = (0..16).any(|index| simulation.read_infrared(index).is_some());
        assert!(
            !(blind && seen),
            "skipped a ring that sees a wall at x = {x_m}"
        );
    }
    // Close enough, the ring does see the wall.
    simulation.pose = Pose2D::new(0.6, 5.0, 0.0);
    assert!((0..16).any(|index| simulation.read_infrared(index).is_some()));
}

#[test]
fn the_sonar_barely_sees_a_chair_leg() {
    // A 2.5 cm leg 2 m ahead in an open 30 m room: across the headings that put it in
    // the front cone, only the few that line a ray up with it hear it.
    let resolution_m = 0.02;
    let cells_across = 1500;
    let mut cells = vec![Cell::Free; cells_across * cells_across];
    let leg = (15.2 / resolution_m) as usize;
    cells[leg * cells_across + leg] = Cell::Occupied;
    cells[leg * cells_across + leg + 1] = Cell::Occupied;
    let world = Arc::new(
        World::from_cells(
            "leg",
            resolution_m,
            Pose2D::identity(),
            cells_across,
            cells_across,
            cells,
            None,
        )
        .unwrap(),
    );
    let config = quiet_sonar(SimConfig::new(12, Pose2D::new(13.0, 15.21, 0.0)));
    let mut simulation = Simulation::new(world, config).unwrap();
    let headings = 55_u32;
    let heard = (0..headings)
        .filter(|k| {
            let heading = (f64::from(*k) - 27.0).to_radians();
            simulation.pose = Pose2D::new(13.0, 15.21, heading);
            simulation.fire_sonar(FRONT).is_some()
        })
        .count();
    assert!(heard >= 1, "never heard");
    assert!(
        heard * 3 < headings as usize,
        "heard at {heard} of {headings} headings"
    );
}

#[test]
fn false_echoes_are_a_few_per_hundred() {
    let world = open_room(30.0, 0.05);
    // Facing an open 25 m of room: every echo heard is a false one.
    let config = SimConfig::new(6, Pose2D::new(15.0, 5.0, FRAC_PI_2));
    let mut simulation = Simulation::new(world, config).unwrap();
    let heard = (0..2000)
        .filter(|_| simulation.fire_sonar(FRONT).is_some())
        .count();
    assert!((20..=120).contains(&heard), "{heard} false echoes in 2000");
}

#[test]
fn driving_into_a_wall_stops_at_contact_and_presses_the_front_bumpers() {
    let world = open_room(10.0, 0.05);
    let config = SimConfig::new(8, Pose2D::new(8.5, 5.0, 0.0));
    let profile = config.profile.clone();
    let mut simulation = Simulation::new(world, config).unwrap();
    let mut state = RobotState::for_profile(&profile);
    let mut tick = 0;
    drive(&mut simulation, &mut state, &mut tick, 8.0, 0.3, 0.0);
    let truth = simulation.ground_truth();
    // The wall face is at 9.95 m: the body stops touching it, not in it.
    let stop_x = 9.95 - profile.body_radius_m;
    assert!(truth.pose.x_m <= stop_x + 1e-3, "{truth:?}");
    assert!(truth.pose.x_m > stop_x - 0.01, "{truth:?}");
    assert!(truth.in_contact);
    assert_eq!(truth.contacts, 1);
    assert!(truth.velocity.translate_m_per_s.abs() < 1e-6);
    let pressed: Vec<usize> = state.pressed_bumpers().collect();
    assert_eq!(pressed, vec![10, 11, 12]);

    // Turning in place at the wall is allowed and does not push into it.
    drive(&mut simulation, &mut state, &mut tick, 1.0, 0.0, 1.0);
    let turned = simulation.ground_truth();
    assert!(turned.pose.theta_rad > 0.5, "{turned:?}");
    assert!((turned.pose.x_m - truth.pose.x_m).abs() < 1e-3);
    // The touch is now to the robot's right: the front-right panels are pressed instead.
    assert!(state.bumpers[11].is_some_and(|bumper| !bumper.pressed));
    assert!(state.any_bumper_pressed());

    // Backing away releases the bumpers; driving back in counts a second contact.
    drive(&mut simulation, &mut state, &mut tick, 2.0, -0.3, 0.0);
    assert!(!simulation.ground_truth().in_contact);
    assert!(!state.any_bumper_pressed());
    drive(&mut simulation, &mut state, &mut tick, 6.0, 0.3, 0.0);
    assert_eq!(simulation.ground_truth().contacts, 2);
}

#[test]
fn a_body_meeting_a_wall_at_an_angle_slides_along_it() {
    let world = open_room(10.0, 0.05);
    let config = SimConfig::new(9, Pose2D::new(9.0, 3.0, PI / 4.0));
    let mut simulation = Simulation::new(world.clone(), config.clone()).unwrap();
    let mut state = RobotState::for_profile(&config.profile);
    let mut tick = 0;
    drive(&mut simulation, &mut state, &mut tick, 6.0, 0.3, 0.0);
    let truth = simulation.ground_truth();
    assert!(truth.in_contact);
    assert!(truth.pose.y_m > 3.0 + 0.5, "did not slide: {truth:?}");
    let radius_m = config.profile.body_radius_m;
    assert!(world.clearance_at(truth.pose.x_m, truth.pose.y_m) > radius_m - 2e-3);
}

#[test]
fn commands_are_clamped_to_the_profile_limits() {
    let world = open_room(30.0, 0.05);
    let config = SimConfig::new(10, Pose2D::new(5.0, 15.0, 0.0));
    let limits = config.profile.limits;
    let mut simulation = Simulation::new(world, config.clone()).unwrap();
    let mut state = RobotState::for_profile(&config.profile);
    // After one tick the speed is limited by the acceleration...
    simulation.step(Some(&command(5.0, 9.0, Stamp::ZERO)), Stamp::ZERO);
    simulation.step(Some(&command(5.0, 9.0, Stamp::ZERO)), config.tick_period());
    let first = simulation.ground_truth().velocity;
    let dt = config.tick_period().as_secs_f64();
    assert!((first.translate_m_per_s - limits.max_translate_accel_m_per_s2 * dt).abs() < 1e-9);
    // ...and after a while by the top speed; a NaN command means stop.
    let mut tick = 1;
    drive(&mut simulation, &mut state, &mut tick, 5.0, 5.0, 9.0);
    let top = simulation.ground_truth().velocity;
    assert!((top.translate_m_per_s - limits.max_translate_m_per_s).abs() < 1e-9);
    assert!((top.rotate_rad_per_s - limits.max_rotate_rad_per_s).abs() < 1e-9);
    drive(
        &mut simulation,
        &mut state,
        &mut tick,
        3.0,
        f64::NAN,
        f64::NAN,
    );
    assert_eq!(simulation.ground_truth().velocity, Velocity2D::zero());
}

#[test]
fn a_bad_configuration_is_an_error_not_a_panic() {
    let world = open_room(10.0, 0.05);
    let mut config = SimConfig::new(1, Pose2D::new(0.1, 5.0, 0.0));
    assert!(matches!(
        Simulation::new(world.clone(), config.clone()),
        Err(SimError::StartInWall { .. })
    ));
    config.start = Pose2D::new(5.0, 5.0, 0.0);
    config.sonar.rays_per_cone = 0;
    assert!(matches!(
        Simulation::new(world.clone(), config.clone()),
        Err(SimError::InvalidParameter {
            name: "sonar.rays_per_cone",
            ..
        })
    ));
    config.sonar.rays_per_cone = 7;
    config.profile.body_radius_m = -1.0;
    assert!(matches!(
        Simulation::new(world, config),
        Err(SimError::Profile(_))
    ));
}

/// A wander-like open-loop script: mostly forward at 0.2–0.3 m/s on gentle arcs, with a
/// turn in place every few seconds. Returns (translate, rotate) at `time_s`.
struct WanderScript {
    segments: Vec<(f64, f64, f64)>,
}

impl WanderScript {
    fn new(seed: u64, total_s: f64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
        let mut segments = Vec::new();
        let mut time_s = 0.0;
        while time_s < total_s {
            let forward_s = rng.random_range(4.0..10.0);
            segments.push((
                forward_s,
                rng.random_range(0.2..0.3),
                rng.random_range(-0.15..0.15),
            ));
            let turn_s = rng.random_range(0.5..2.0);
            let direction = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            segments.push((turn_s, 0.0, direction * 1.0));
            time_s += forward_s + turn_s;
        }
        Self { segments }
    }

    fn at(&self, time_s: f64) -> (f64, f64) {
        let mut start_s = 0.0;
        for &(length_s, translate, rotate) in &self.segments {
            if time_s < start_s + length_s {
                return (translate, rotate);
            }
            start_s += length_s;
        }
        (0.0, 0.0)
    }
}

/// Five minutes of open-loop wander in an empty 80 m room: (position error, heading
/// error odometry − truth, true distance).
fn five_minute_wander(seed: u64) -> (f64, f64, f64) {
    let world = open_room(80.0, 0.1);
    let start = Pose2D::new(40.0, 40.0, 0.3);
    let config = SimConfig::new(seed, start);
    let mut simulation = Simulation::new(world, config.clone()).unwrap();
    let script = WanderScript::new(seed, 300.0);
    let period = config.tick_period();
    let ticks = (300.0 / period.as_secs_f64()) as u32;
    for tick in 0..=ticks {
        let now = period * tick;
        let (translate, rotate) = script.at(now.as_secs_f64());
        simulation.step(Some(&command(translate, rotate, now)), now);
    }
    let truth = simulation.ground_truth();
    assert_eq!(truth.contacts, 0, "the wander must stay clear of walls");
    let believed = start.compose(&simulation.odometry().pose_in_odom);
    (
        believed.distance_to(&truth.pose),
        truth.pose.heading_difference(&believed),
        truth.distance_m,
    )
}

#[test]
fn five_minutes_of_wander_leave_the_odometry_about_a_metre_off_drifting_counter_clockwise() {
    let seeds: Vec<u64> = (1..=8).collect();
    let runs: Vec<(f64, f64, f64)> = seeds.iter().map(|&seed| five_minute_wander(seed)).collect();
    for (seed, (error_m, heading_rad, distance_m)) in seeds.iter().zip(&runs) {
        println!(
            "seed {seed}: {distance_m:.1} m travelled, {error_m:.2} m off, heading {heading_rad:+.3} rad"
        );
    }
    for (seed, (error_m, _, distance_m)) in seeds.iter().zip(&runs) {
        assert!(
            (55.0..=85.0).contains(distance_m),
            "seed {seed}: {distance_m} m"
        );
        assert!(
            (0.2..=3.5).contains(error_m),
            "seed {seed}: {error_m} m off"
        );
    }
    let mean_error_m = runs.iter().map(|run| run.0).sum::<f64>() / runs.len() as f64;
    assert!(
        (0.5..=2.0).contains(&mean_error_m),
        "mean error {mean_error_m} m"
    );
    // The heading creeps counter-clockwise in most runs, and on average.
    let counter_clockwise = runs.iter().filter(|run| run.1 > 0.0).count();
    assert!(
        counter_clockwise + 1 >= seeds.len(),
        "{counter_clockwise} of {} drift counter-clockwise",
        seeds.len()
    );
    let mean_heading_rad = runs.iter().map(|run| run.1).sum::<f64>() / runs.len() as f64;
    assert!(
        (0.02..0.5).contains(&mean_heading_rad),
        "mean drift {mean_heading_rad} rad"
    );
}

#[test]
fn the_battery_drains_about_a_volt_an_hour_reported_once_a_second() {
    let world = open_room(10.0, 0.05);
    let config = SimConfig::new(11, Pose2D::new(5.0, 5.0, 0.0));
    let mut simulation = Simulation::new(world, config.clone()).unwrap();
    let mut reports = Vec::new();
    let period = config.tick_period();
    for tick in 0..(4 * 32) {
        simulation.step(None, period * tick);
        if let Some(battery) = simulation.readings.battery {
            reports.push(battery);
        }
    }
    assert_eq!(reports.len(), 4);
    assert_eq!(reports[0].voltage_v, 24.0);
    simulation.step(None, Duration::from_secs(3600));
    let later = simulation.readings.battery.expect("a report after an hour");
    assert!((later.voltage_v - 23.0).abs() < 1e-9);
}

/// One run of the driver under paused time with a scripted command stream: the ground
/// truth and odometry every 100 ms.
async fn scripted_run(seed: u64, seconds: u32) -> Vec<(GroundTruth, Option<Odometry>)> {
    let world = Arc::new(World::builtin("hicks").unwrap());
    let config = SimConfig::new(seed, world.default_start());
    let profile = config.profile.clone();
    let (base, truth) = SimBase::new(world, config);
    let (state_sender, state) = watch::channel(RobotState::for_profile(&profile));
    let (command_sender, commands) = watch::channel(None);
    let clock = RunClock::start();
    let shutdown = CancellationToken::new();
    let driver = tokio::spawn(base.run(BaseLink {
        state: state_sender,
        commands,
        clock,
        shutdown: shutdown.clone(),
    }));
    let mut samples = Vec::new();
    for step in 0..seconds * 10 {
        let now = clock.now();
        // West down the hallway with a weave, then a turn.
        let rotate = if step % 100 < 80 {
            0.2 * (f64::from(step) * 0.05).sin()
        } else {
            0.8
        };
        command_sender.send_replace(Some(command(0.3, rotate, now)));
        tokio::time::sleep(Duration::from_millis(100)).await;
        samples.push((*truth.borrow(), state.borrow().odometry));
    }
    shutdown.cancel();
    driver.await.unwrap().unwrap();
    samples
}

#[tokio::test(start_paused = true)]
async fn the_same_seed_gives_the_same_run_bit_for_bit() {
    let first = scripted_run(42, 20).await;
    let second = scripted_run(42, 20).await;
    assert_eq!(first, second);
    let moved = first.last().unwrap().0.distance_m;
    assert!(moved > 3.0, "moved only {moved} m");
    let other = scripted_run(43, 20).await;
    assert_ne!(first, other);
}

#[tokio::test(start_paused = true)]
async fn the_driver_publishes_every_sensor_and_stops_on_a_stale_command_stream() {
    let world = Arc::new(World::builtin("hicks").unwrap());
    let config = SimConfig::new(7, world.default_start());
    let profile = config.profile.clone();
    let (base, truth) = SimBase::new(world, config);
    assert_eq!(base.profile(), &profile);
    let (state_sender, state) = watch::channel(RobotState::for_profile(&profile));
    let (command_sender, commands) = watch::channel(None);
    let clock = RunClock::start();
    let shutdown = CancellationToken::new();
    let driver = tokio::spawn(base.run(BaseLink {
        state: state_sender,
        commands,
        clock,
        shutdown: shutdown.clone(),
    }));
    // One command, never renewed.
    command_sender.send_replace(Some(command(0.3, 0.0, clock.now())));
    tokio::time::sleep(Duration::from_millis(400)).await;
    assert!(truth.borrow().velocity.translate_m_per_s > 0.1);
    tokio::time::sleep(Duration::from_millis(1600)).await;
    assert_eq!(truth.borrow().velocity, Velocity2D::zero());
    {
        let state = state.borrow();
        assert!(state.sonar.iter().all(Option::is_some));
        assert!(state.ir.iter().all(Option::is_some));
        assert!(state.bumpers.iter().all(Option::is_some));
        assert!(state.battery.is_some());
        let odometry = state.odometry.expect("odometry");
        assert!(clock.now().saturating_sub(odometry.stamp) <= Duration::from_millis(100));
        assert!(odometry.distance_travelled_m > 0.05);
        assert!(state.base_link.connected && !state.base_link.stale);
        // A full ring in half a second: the oldest sonar reading is that recent.
        let oldest = state
            .sonar
            .iter()
            .flatten()
            .map(|reading| reading.stamp)
            .min()
            .unwrap();
        assert!(clock.now().saturating_sub(oldest) <= Duration::from_millis(500));
    }
    shutdown.cancel();
    assert_eq!(driver.await.unwrap(), Ok(()));
}

#[tokio::test(start_paused = true)]
async fn a_start_inside_a_wall_is_a_configuration_error() {
    let world = Arc::new(World::builtin("hicks").unwrap());
    let config = SimConfig::new(7, Pose2D::new(0.05, 0.05, 0.0));
    let (base, _truth) = SimBase::new(world, config);
    let (state_sender, _state) = watch::channel(RobotState::default());
    let (_command_sender, commands) = watch::channel(None);
    let result = base
        .run(BaseLink {
            state: state_sender,
            commands,
            clock: RunClock::start(),
            shutdown: CancellationToken::new(),
        })
        .await;
    assert!(
        matches!(result, Err(mage_robot::DriverError::Config(_))),
        "{result:?}"
    );
}

#[test]
fn perfect_odometry_reports_the_true_pose_relative_to_the_start() {
    let world = open_room(80.0, 0.1);
    let start = Pose2D::new(40.0, 40.0, 0.3);
    let mut config = SimConfig::new(3, start);
    config.perfect_odometry = true;
    let mut simulation = Simulation::new(world, config.clone()).unwrap();
    let script = WanderScript::new(3, 120.0);
    let period = config.tick_period();
    let ticks = (120.0 / period.as_secs_f64()) as u32;
    for tick in 0..=ticks {
        let now = period * tick;
        let (translate, rotate) = script.at(now.as_secs_f64());
        simulation.step(Some(&command(translate, rotate, now)), now);
    }
    let truth = simulation.ground_truth();
    assert!(truth.distance_m > 10.0, "the script must move the robot");
    let believed = start.compose(&simulation.odometry().pose_in_odom);
    assert!(believed.distance_to(&truth.pose) < 1e-9);
    assert!(truth.pose.heading_difference(&believed).abs() < 1e-9);
}

/// The random part of the odometry alone (no systematic error): rms position and heading
/// error over `seeds` five-minute wanders at a sonar ring period.
fn random_drift(ring_period: Duration, seeds: u64) -> (f64, f64) {
    let (mut position_sq, mut heading_sq) = (0.0, 0.0);
    for seed in 1..=seeds {
        let world = open_room(80.0, 0.1);
        let start = Pose2D::new(40.0, 40.0, 0.3);
        let mut config = SimConfig::new(seed, start);
        config.sonar_ring_period = ring_period;
        config.odometry.wheel_diameter_error = 0.0;
        config.odometry.wheelbase_error_max = 0.0;
        let mut simulation = Simulation::new(world, config.clone()).unwrap();
        let script = WanderScript::new(seed, 300.0);
        let period = config.tick_period();
        let ticks = (300.0 / period.as_secs_f64()) as u32;
        for tick in 0..=ticks {
            let now = period * tick;
            let (translate, rotate) = script.at(now.as_secs_f64());
            simulation.step(Some(&command(translate, rotate, now)), now);
        }
        let truth = simulation.ground_truth();
        let believed = start.compose(&simulation.odometry().pose_in_odom);
        position_sq += believed.distance_to(&truth.pose).powi(2);
        heading_sq += truth.pose.heading_difference(&believed).powi(2);
    }
    let runs = seeds as f64;
    ((position_sq / runs).sqrt(), (heading_sq / runs).sqrt())
}

#[test]
fn the_random_odometry_error_does_not_depend_on_the_sonar_period() {
    // Four times as many integration steps: with a variance per step in the step's
    // square the error would halve; per metre and per radian it stays.
    let seeds = 24;
    let slow = random_drift(Duration::from_millis(500), seeds);
    let fast = random_drift(Duration::from_millis(125), seeds);
    println!("rms at 0.5 s: {slow:?}; at 0.125 s: {fast:?}");
    for (name, a, b) in [("position", slow.0, fast.0), ("heading", slow.1, fast.1)] {
        assert!(a > 0.0 && b > 0.0, "{name}: no random error at all");
        let ratio = a / b;
        assert!(
            (0.7..=1.43).contains(&ratio),
            "{name}: rms {a:.4} at 0.5 s against {b:.4} at 0.125 s"
        );
    }
}

/// Drives the robot into the east wall of a 6 m room, then pushes on for `push_s`: the
/// odometry's and the truth's distance over the pushing alone.
fn push_into_wall(slip_fraction: f64, push_s: f64) -> (f64, f64) {
    let world = open_room(6.0, 0.05);
    let mut config = quiet_sonar(SimConfig::new(3, Pose2D::new(4.5, 3.0, 0.0)));
    config.odometry = OdometryErrorModel {
        wheel_diameter_error: 0.0,
        wheelbase_error_max: 0.0,
        alpha: [0.0; 4],
        contact_slip_fraction: slip_fraction,
        ..OdometryErrorModel::default()
    };
    let mut simulation = Simulation::new(world, config.clone()).unwrap();
    let mut state = RobotState::for_profile(&config.profile);
    let mut tick = 0;
    drive(&mut simulation, &mut state, &mut tick, 6.0, 0.3, 0.0);
    assert!(
        simulation.ground_truth().in_contact,
        "the robot reached the wall"
    );
    let before = (
        simulation.odometry().distance_travelled_m,
        simulation.ground_truth().distance_m,
    );
    drive(&mut simulation, &mut state, &mut tick, push_s, 0.3, 0.0);
    (
        simulation.odometry().distance_travelled_m - before.0,
        simulation.ground_truth().distance_m - before.1,
    )
}

#[test]
fn wheels_pushing_against_a_wall_slip_and_the_odometry_counts_it() {
    let (stalled_odometry_m, stalled_truth_m) = push_into_wall(0.0, 5.0);
    let (slipping_odometry_m, slipping_truth_m) = push_into_wall(0.5, 5.0);
    // The body goes nowhere either way.
    assert!(stalled_truth_m < 0.01 && slipping_truth_m < 0.01);
    assert!(
        stalled_odometry_m < 0.01,
        "a perfect stall counts nothing: {stalled_odometry_m} m"
    );
    // Five seconds of pushing at 0.3 m/s with half of it slipping: 0.75 m.
    assert!(
        (0.7..=0.8).contains(&slipping_odometry_m),
        "the encoders counted {slipping_odometry_m} m the body never went"
    );
}

fn actors(yaml: &str) -> Arc<Actors> {
    Arc::new(Actors::from_yaml_str(yaml, std::path::Path::new("people.yaml")).unwrap())
}

#[test]
fn a_person_ahead_is_heard_by_the_sonar_and_stops_the_body() {
    let world = open_room(10.0, 0.05);
    // Standing still 2 m ahead of the front transducer (the person's near side at 8.2 m).
    let person = actors("people:\n  - path: [[8.45, 5.0]]\n");
    let config = quiet_sonar(SimConfig::new(3, Pose2D::new(6.0, 5.0, 0.0)));
    let mut alone = Simulation::new(Arc::clone(&world), config.clone()).unwrap();
    let mut with_person = Simulation::new(world, config.clone())
        .unwrap()
        .with_actors(person);
    let mean = |simulation: &mut Simulation| {
        (0..50)
            .map(|_| simulation.fire_sonar(FRONT).expect("an echo"))
            .sum::<f64>()
            / 50.0
    };
    assert!((mean(&mut alone) - 3.75).abs() < 0.02, "the wall");
    assert!((mean(&mut with_person) - 2.0).abs() < 0.02, "the person");
    // Driving on: the body stops at the person and the front bumpers press.
    let mut state = RobotState::for_profile(&config.profile);
    let mut tick = 0;
    drive(&mut with_person, &mut state, &mut tick, 12.0, 0.4, 0.0);
    let truth = with_person.ground_truth();
    assert!(truth.in_contact && truth.contacts == 1, "{truth:?}");
    assert!(
        (truth.pose.x_m - (8.45 - 0.25 - 0.2)).abs() < 0.02,
        "stopped at the person: {truth:?}"
    );
    let front_pressed = state
        .bumpers
        .iter()
        .flatten()
        .filter(|bumper| bumper.pressed)
        .count();
    assert!(front_pressed > 0);
}

#[test]
fn a_closed_door_blocks_the_way_until_it_opens() {
    let world = open_room(10.0, 0.05);
    // Across the whole room at x = 7 m, closed for the first 20 s.
    let door = actors("doors:\n  - from: [7.0, 0.0]\n    to: [7.0, 10.0]\n    closed: [[0, 20]]\n");
    let config = quiet_sonar(SimConfig::new(3, Pose2D::new(5.0, 5.0, 0.0)));
    let mut simulation = Simulation::new(world, config.clone())
        .unwrap()
        .with_actors(door);
    let mut state = RobotState::for_profile(&config.profile);
    let mut tick = 0;
    drive(&mut simulation, &mut state, &mut tick, 15.0, 0.4, 0.0);
    let held = simulation.ground_truth();
    assert!(held.in_contact, "{held:?}");
    assert!(held.pose.x_m < 7.0 - 0.2, "held at the door: {held:?}");
    drive(&mut simulation, &mut state, &mut tick, 8.0, 0.4, 0.0);
    let through = simulation.ground_truth();
    assert!(
        through.pose.x_m > 7.5,
        "through once it opened: {through:?}"
    );
}

#[test]
fn a_kidnapped_robot_is_elsewhere_and_its_odometry_does_not_know() {
    let world = open_room(10.0, 0.05);
    let mut config = quiet_sonar(SimConfig::new(3, Pose2D::new(2.0, 2.0, 0.0)));
    let far = Pose2D::new(7.0, 6.0, FRAC_PI_2);
    config.kidnaps = vec![Kidnap {
        at: Duration::from_secs(2),
        pose: far,
    }];
    let mut simulation = Simulation::new(world, config).unwrap();
    let mut state = RobotState::for_profile(&RobotProfile::magellan_pro());
    let mut tick = 0;
    drive(&mut simulation, &mut state, &mut tick, 1.4, 0.2, 0.0);
    drive(&mut simulation, &mut state, &mut tick, 0.5, 0.0, 0.0);
    let before = simulation.ground_truth().pose;
    let odometry_before = simulation.odometry().pose_in_odom;
    assert!(
        before.distance_to(&Pose2D::new(2.0, 2.0, 0.0)) < 0.5,
        "{before:?}"
    );
    drive(&mut simulation, &mut state, &mut tick, 0.2, 0.0, 0.0);
    let after = simulation.ground_truth().pose;
    assert!(after.distance_to(&far) < 1e-9, "{after:?}");
    assert!((after.theta_rad - far.theta_rad).abs() < 1e-9);
    // Standing still through the move: the odometry has not moved a centimetre.
    let odometry_after = simulation.odometry().pose_in_odom;
    assert!(odometry_after.distance_to(&odometry_before) < 0.01);
    // The sonar hears the new place: the front transducer, at (7, 6.2) facing north,
    // is 3.75 m from the north wall's inner face (the noise's σ there is 5 cm).
    let echo = simulation.fire_sonar(FRONT).expect("an echo");
    assert!((echo - 3.75).abs() < 0.2, "{echo}");
}

#[test]
fn a_kidnap_into_a_wall_is_refused_before_the_run() {
    let world = open_room(10.0, 0.05);
    let mut config = SimConfig::new(3, Pose2D::new(2.0, 2.0, 0.0));
    config.kidnaps = vec![Kidnap {
        at: Duration::from_secs(60),
        pose: Pose2D::new(0.05, 5.0, 0.0),
    }];
    let error = Simulation::new(world, config).unwrap_err();
    assert!(matches!(error, SimError::KidnapInWall { .. }), "{error}");
    assert!(error.to_string().contains("kidnap at 60 s"), "{error}");
}
