//! The reactive formula on hand-made states.

use super::*;
use mage_robot::BumperReading;

fn profile() -> RobotProfile {
    RobotProfile::magellan_pro()
}

fn layer() -> ReactiveLayer {
    ReactiveLayer::new(&profile(), ReactiveParameters::default())
}

/// A state where every sonar heard nothing at `now`.
fn open_state(now: Stamp) -> RobotState {
    let mut state = RobotState::for_profile(&profile());
    for index in 0..16 {
        state.set_sonar(RangeReading {
            index,
            range_m: None,
            stamp: now,
        });
    }
    state
}

fn bias(translate: f64, rotate: f64, produced_at: Stamp) -> MotorBias {
    MotorBias {
        translate_m_per_s: translate,
        rotate_rad_per_s: rotate,
        produced_at,
    }
}

const NOW: Duration = Duration::from_secs(100);

#[test]
fn every_meta_sensor_of_the_magellan_sees_five_sonars() {
    let layout = MetaSensorLayout::for_profile(&profile());
    for direction in 0..4 {
        assert_eq!(
            layout.sonar_group(direction).len(),
            5,
            "direction {direction}"
        );
    }
    // Sonar 11 faces forward (rflex.md §5.2) and feeds the front only.
    assert!(layout.sonar_group(0).contains(&11));
    assert!(!layout.sonar_group(1).contains(&11));
}

#[test]
fn a_free_front_passes_the_bias_through() {
    let state = open_state(NOW);
    let (command, decision) = layer().decide(&state, Some(&bias(0.25, 0.1, NOW)), NOW);
    assert_eq!(decision, Decision::Avoid);
    assert!((command.translate_m_per_s - 0.25).abs() < 1e-12);
    assert!((command.rotate_rad_per_s - 0.1).abs() < 1e-12);
    assert_eq!(command.issued_at, NOW);
}

#[test]
fn an_obstacle_ahead_slows_and_turns() {
    let mut state = open_state(NOW);
    // A wall 0.5 m ahead of the forward transducer, seen a little nearer on the left.
    state.set_sonar(RangeReading {
        index: 11,
        range_m: Some(0.5),
        stamp: NOW,
    });
    state.set_sonar(RangeReading {
        index: 10,
        range_m: Some(0.55),
        stamp: NOW,
    });
    let (command, _) = layer().decide(&state, Some(&bias(0.25, 0.0, NOW)), NOW);
    assert!(command.translate_m_per_s < 0.25, "{command:?}");
    assert!(command.rotate_rad_per_s.abs() > 0.05, "{command:?}");
    // Nearer on the front-left (sonar 10 at 22.5° feeds only the front; sonar 9 at 45°
    // feeds front and left): put an echo on the left diagonal and the robot turns right.
    state.set_sonar(RangeReading {
        index: 9,
        range_m: Some(0.4),
        stamp: NOW,
    });
    let (command, _) = layer().decide(&state, Some(&bias(0.25, 0.0, NOW)), NOW);
    assert!(
        command.rotate_rad_per_s < 0.0,
        "turns away, to the right: {command:?}"
    );
}

#[test]
fn a_very_close_obstacle_ahead_reverses() {
    let mut state = open_state(NOW);
    state.set_ir(RangeReading {
        index: 15,
        range_m: Some(0.08),
        stamp: NOW,
    });
    let (command, _) = layer().decide(&state, Some(&bias(0.25, 0.0, NOW)), NOW);
    assert!(
        command.translate_m_per_s < 0.0,
        "the IR fills the sonar's blind zone: {command:?}"
    );
}

#[test]
fn a_bumper_stops_or_backs_off_whatever_the_bias() {
    let mut state = open_state(NOW);
    // Bumper 11 is the panel facing forward.
    state.set_bumper(BumperReading {
        index: 11,
        pressed: true,
        stamp: NOW,
    });
    let (command, decision) = layer().decide(&state, Some(&bias(0.8, 0.0, NOW)), NOW);
    assert_eq!(decision, Decision::BumperOverride);
    assert!(command.translate_m_per_s <= 0.0, "{command:?}");
}

#[test]
fn stale_biases_count_as_zero() {
    let state = open_state(NOW);
    let old = NOW - Duration::from_millis(1001);
    let (command, _) = layer().decide(&state, Some(&bias(0.25, 0.3, old)), NOW);
    assert!(command.is_stop(), "{command:?}");
    let just_fresh = NOW - Duration::from_millis(1000);
    let (command, _) = layer().decide(&state, Some(&bias(0.25, 0.3, just_fresh)), NOW);
    assert!(!command.is_stop());
}

#[test]
fn old_readings_are_ignored() {
    let mut state = open_state(NOW);
    state.set_sonar(RangeReading {
        index: 11,
        range_m: Some(0.4),
        stamp: NOW - Duration::from_secs(2),
    });
    let (command, _) = layer().decide(&state, Some(&bias(0.25, 0.0, NOW)), NOW);
    assert!((command.translate_m_per_s - 0.25).abs() < 1e-12);
}

#[test]
fn a_stale_link_or_no_readings_stops() {
    let mut state = open_state(NOW);
    state.base_link.stale = true;
    let (command, decision) = layer().decide(&state, Some(&bias(0.25, 0.0, NOW)), NOW);
    assert!(command.is_stop());
    assert_eq!(decision, Decision::Blind);
    let empty = RobotState::for_profile(&profile());
    let (command, decision) = layer().decide(&empty, Some(&bias(0.25, 0.0, NOW)), NOW);
    assert!(command.is_stop());
    assert_eq!(decision, Decision::Blind);
}

#[test]
fn outputs_are_clamped_to_the_limits() {
    let state = open_state(NOW);
    let (command, _) = layer().decide(&state, Some(&bias(9.0, -9.0, NOW)), NOW);
    let limits = profile().limits;
    assert!((command.translate_m_per_s - limits.max_translate_m_per_s).abs() < 1e-12);
    assert!((command.rotate_rad_per_s + limits.max_rotate_rad_per_s).abs() < 1e-12);
    let (command, _) = layer().decide(&state, Some(&bias(f64::NAN, 0.0, NOW)), NOW);
    assert!(command.is_stop());
}

#[test]
fn repulsion_grows_as_an_obstacle_nears() {
    let layer = layer();
    assert_eq!(layer.repulsion(f64::INFINITY), 0.0);
    assert_eq!(layer.repulsion(2.0), 0.0);
    assert!(layer.repulsion(0.6) < layer.repulsion(0.3));
    assert_eq!(layer.repulsion(0.0), 1.0);
}

/// The layer's task running on the Magellan Pro with the default parameters, and its
/// channels.
struct Task {
    state: watch::Sender<RobotState>,
    bias: watch::Sender<Option<MotorBias>>,
    commands: watch::Receiver<Option<MotionCommand>>,
    shutdown: CancellationToken,
    task: tokio::task::JoinHandle<ReactiveReport>,
}

impl Task {
    fn spawn(initial: RobotState, clock: RunClock) -> Self {
        let (state, state_rx) = watch::channel(initial);
        let (bias, bias_rx) = watch::channel(None);
        let (command_tx, commands) = watch::channel(None);
        let shutdown = CancellationToken::new();
        let task = tokio::spawn(run(
            state_rx,
            bias_rx,
            command_tx,
            clock,
            ReactiveLayer::new(&profile(), ReactiveParameters::default()),
            shutdown.clone(),
        ));
        Self {
            state,
            bias,
            commands,
            shutdown,
            task,
        }
    }
}

#[tokio::test(start_paused = true)]
async fn the_task_decides_at_every_reading_and_every_bias_and_stops_on_shutdown() {
    let clock = RunClock::start();
    let Task {
        state: state_tx,
        bias: bias_tx,
        mut commands,
        shutdown,
        task,
    } = Task::spawn(RobotState::for_profile(&profile()), clock);
    let command_rx = &mut commands;
    for step in 0..3 {
        state_tx.send_modify(|state| {
            state.set_sonar(RangeReading {
                index: step,
                range_m: None,
                stamp: clock.now(),
            });
        });
        command_rx.changed().await.unwrap();
        let command = command_rx.borrow_and_update().unwrap();
        assert!(command.is_stop(), "no bias yet: {command:?}");
    }
    // A new bias is obeyed at once, with no new reading to wake the layer.
    bias_tx.send_replace(Some(bias(0.2, 0.0, clock.now())));
    command_rx.changed().await.unwrap();
    let command = command_rx.borrow_and_update().unwrap();
    assert!(
        (command.translate_m_per_s - 0.2).abs() < 1e-12,
        "{command:?}"
    );
    assert_eq!(command.issued_at, clock.now());
    shutdown.cancel();
    let report = task.await.unwrap();
    assert_eq!(report.decisions, 4);
    assert!(command_rx.borrow().unwrap().is_stop());
}

#[test]
fn a_silent_sonar_or_odometry_stops_whatever_the_ir_says() {
    let mut state = open_state(NOW);
    for index in 0..16 {
        state.set_ir(RangeReading {
            index,
            range_m: None,
            stamp: NOW,
        });
    }
    let go = Some(bias(0.25, 0.0, NOW));
    let (_, decision) = layer().decide(&state, go.as_ref(), NOW);
    assert_eq!(decision, Decision::Avoid);
    // Late is not yet silent: the readings of a late ring are still young.
    state.streams.sonar.state = StreamState::Late;
    let (command, decision) = layer().decide(&state, go.as_ref(), NOW);
    assert_eq!(decision, Decision::Avoid);
    assert!(command.translate_m_per_s > 0.2);
    state.streams.sonar.state = StreamState::Silent;
    let (command, decision) = layer().decide(&state, go.as_ref(), NOW);
    assert_eq!(decision, Decision::StreamSilent);
    assert!(command.is_stop());
    state.streams.sonar.state = StreamState::Fresh;
    state.streams.odometry.state = StreamState::Silent;
    let (command, decision) = layer().decide(&state, go.as_ref(), NOW);
    assert_eq!(decision, Decision::StreamSilent);
    assert!(command.is_stop());
    // The IR and the bumpers falling silent leave the sonar to see: no stop.
    state.streams.odometry.state = StreamState::Fresh;
    state.streams.ir.state = StreamState::Silent;
    state.streams.bumpers.state = StreamState::Silent;
    let (_, decision) = layer().decide(&state, go.as_ref(), NOW);
    assert_eq!(decision, Decision::Avoid);
}

fn odometry_at(x_m: f64, theta_rad: f64, stamp: Stamp) -> Odometry {
    Odometry {
        pose_in_odom: mage_robot::Pose2D::new(x_m, 0.0, theta_rad),
        velocity: mage_robot::Velocity2D::default(),
        distance_travelled_m: x_m,
        stamp,
    }
}

fn forward(now: Stamp) -> MotionCommand {
    MotionCommand {
        translate_m_per_s: 0.3,
        rotate_rad_per_s: 0.0,
        issued_at: now,
    }
}

#[test]
fn a_base_that_does_not_follow_is_a_fault_then_a_pause_then_a_new_try() {
    let limits = profile().limits;
    let limit = Duration::from_secs_f64(limits.unfollowed_motion_s);
    let mut watch = FollowWatch::new(&limits);
    let still = odometry_at(1.0, 0.0, NOW);
    let tick = Duration::from_millis(100);
    let mut now = NOW;
    while now < NOW + limit {
        assert_eq!(
            watch.check(&forward(now), Some(&still), false, now),
            FollowVerdict::Follows,
            "at {now:?}"
        );
        now += tick;
    }
    assert_eq!(
        watch.check(&forward(now), Some(&still), false, now),
        FollowVerdict::Fault
    );
    let pause_ends = now + limit;
    now += tick;
    while now < pause_ends {
        assert_eq!(
            watch.check(&forward(now), Some(&still), false, now),
            FollowVerdict::Holding
        );
        now += tick;
    }
    // After the pause the layer tries again, and a base that now moves is followed.
    for step in 0..40_u32 {
        let moving = odometry_at(1.0 + 0.03 * f64::from(step), 0.0, now);
        assert_eq!(
            watch.check(&forward(now), Some(&moving), false, now),
            FollowVerdict::Follows
        );
        now += tick;
    }
}

#[test]
fn turning_on_the_spot_a_pressed_bumper_or_a_creep_is_no_fault() {
    let limits = profile().limits;
    let mut watch = FollowWatch::new(&limits);
    let tick = Duration::from_millis(100);
    let turn = MotionCommand {
        translate_m_per_s: 0.0,
        rotate_rad_per_s: 0.5,
        issued_at: NOW,
    };
    let creep = MotionCommand {
        translate_m_per_s: 0.02,
        rotate_rad_per_s: 0.05,
        issued_at: NOW,
    };
    let still = odometry_at(1.0, 0.0, NOW);
    for step in 0..100_u32 {
        let now = NOW + tick * step;
        let turning = odometry_at(1.0, 0.05 * f64::from(step), now);
        assert_eq!(
            watch.check(&turn, Some(&turning), false, now),
            FollowVerdict::Follows
        );
    }
    for step in 100..200_u32 {
        let now = NOW + tick * step;
        assert_eq!(
            watch.check(&forward(now), Some(&still), true, now),
            FollowVerdict::Follows
        );
    }
    for step in 200..300_u32 {
        let now = NOW + tick * step;
        assert_eq!(
            watch.check(&creep, Some(&still), false, now),
            FollowVerdict::Follows
        );
    }
}

#[tokio::test(start_paused = true)]
async fn the_task_reports_a_base_that_does_not_follow_and_stops_commanding() {
    let clock = RunClock::start();
    let Task {
        state: state_tx,
        bias: bias_tx,
        commands: command_rx,
        shutdown,
        task,
    } = Task::spawn(open_state(clock.now()), clock);
    let mut moving_commands = 0;
    let mut stops_after_fault = 0;
    // Three seconds of a still base told to drive: the fault falls at two.
    for _ in 0..30 {
        let now = clock.now();
        bias_tx.send_replace(Some(bias(0.3, 0.0, now)));
        state_tx.send_modify(|state| {
            for index in 0..16 {
                state.set_sonar(RangeReading {
                    index,
                    range_m: None,
                    stamp: now,
                });
            }
            state.odometry = Some(odometry_at(0.0, 0.0, now));
        });
        tokio::time::sleep(Duration::from_millis(100)).await;
        let command = command_rx.borrow().unwrap();
        if command.is_stop() {
            stops_after_fault += 1;
        } else {
            assert_eq!(stops_after_fault, 0, "motion resumed inside the pause");
            moving_commands += 1;
        }
    }
    shutdown.cancel();
    let report = task.await.unwrap();
    assert_eq!(report.unfollowed_faults, 1);
    assert!((19..=21).contains(&moving_commands), "{moving_commands}");
    assert!(stops_after_fault >= 9, "{stops_after_fault}");
}

#[test]
fn with_no_bias_the_robot_stands_still_unless_something_comes_too_near() {
    let mut state = open_state(NOW);
    state.set_sonar(RangeReading {
        index: 11,
        range_m: Some(0.5),
        stamp: NOW,
    });
    let (command, decision) = layer().decide(&state, None, NOW);
    assert!(command.is_stop());
    assert_eq!(decision, Decision::Idle);
    state.set_ir(RangeReading {
        index: 15,
        range_m: Some(0.1),
        stamp: NOW,
    });
    let (command, decision) = layer().decide(&state, None, NOW);
    assert_eq!(decision, Decision::Avoid);
    assert!(command.translate_m_per_s < 0.0, "backs away: {command:?}");
}

#[test]
fn a_door_frame_beside_the_path_does_not_block_the_way() {
    let mut state = open_state(NOW);
    // The diagonal sonars (9 at 45°, 13 at −45°) see the frames of a 1.2 m door 0.5 m
    // ahead: their echoes lie 0.6 m to each side, outside the body's path.
    for index in [9, 13] {
        state.set_sonar(RangeReading {
            index,
            range_m: Some(0.65),
            stamp: NOW,
        });
    }
    let sensors = layer().measure(&state, NOW);
    assert!(sensors.force[FRONT] < 0.05, "{sensors:?}");
    assert!(
        sensors.clearance_m[LEFT].is_finite() && sensors.clearance_m[RIGHT].is_finite(),
        "{sensors:?}"
    );
    let (command, _) = layer().decide(&state, Some(&bias(0.2, 0.0, NOW)), NOW);
    assert!(command.translate_m_per_s > 0.15, "{command:?}");
}

/// Readings of every sonar of the profile for obstacle points in the robot frame: each
/// sonar hears the nearest point inside its cone (and past its minimum range), the way
/// the simulator's beams do without noise.
fn hear(points: &[(f64, f64)], now: Stamp) -> RobotState {
    let profile = profile();
    let mut state = RobotState::for_profile(&profile);
    let half_cone = profile.sonar_spec.cone_rad / 2.0;
    for (index, pose) in profile.sonar.iter().enumerate() {
        let range_m = points
            .iter()
            .filter_map(|&(x, y)| {
                let (dx, dy) = (x - pose.x_m, y - pose.y_m);
                let bearing = normalize_angle(dy.atan2(dx) - pose.heading_rad);
                let range = dx.hypot(dy);
                (bearing.abs() <= half_cone
                    && range >= profile.sonar_spec.min_range_m
                    && range <= profile.sonar_spec.max_range_m)
                    .then_some(range)
            })
            .reduce(f64::min);
        state.set_sonar(RangeReading {
            index,
            range_m,
            stamp: now,
        });
    }
    state
}

/// Points every centimetre along a wall segment.
fn wall(from: (f64, f64), to: (f64, f64)) -> Vec<(f64, f64)> {
    let length = (to.0 - from.0).hypot(to.1 - from.1);
    let steps = (length / 0.01).ceil().max(1.0) as usize;
    (0..=steps)
        .map(|k| {
            let t = k as f64 / steps as f64;
            (from.0 + t * (to.0 - from.0), from.1 + t * (to.1 - from.1))
        })
        .collect()
}

/// The sonar facing `heading_deg` on the Magellan Pro ring.
fn sonar_facing(heading_deg: f64) -> usize {
    profile()
        .sonar
        .iter()
        .position(|pose| normalize_angle(pose.heading_rad - heading_deg.to_radians()).abs() < 1e-6)
        .expect("a sonar faces that way")
}

#[test]
fn an_echo_moving_into_the_path_raises_the_force_without_a_jump() {
    // The rule this replaced counted an echo of the 22.5° sonar in full once its point
    // on the sonar's axis fell inside the swept band (at 0.71 m), and not at all before:
    // the force jumped from 0 to about 0.26 there.
    let layer = layer();
    let sonar = sonar_facing(22.5);
    let mut previous: Option<f64> = None;
    let mut largest_step: f64 = 0.0;
    for step in 0..=2700 {
        let range_m = 3.0 - f64::from(step) * 0.001;
        let mut state = open_state(NOW);
        state.set_sonar(RangeReading {
            index: sonar,
            range_m: Some(range_m),
            stamp: NOW,
        });
        let front = layer.measure(&state, NOW).force[FRONT];
        if let Some(previous) = previous {
            assert!(
                front >= previous - 1e-12,
                "the nearer, the stronger: {range_m}"
            );
            largest_step = largest_step.max(front - previous);
        }
        previous = Some(front);
    }
    assert!(
        largest_step < 0.005,
        "largest step over a millimetre {largest_step}"
    );
    assert!(previous.unwrap_or(0.0) > 0.5, "at 0.3 m: {previous:?}");
}

#[test]
fn each_direction_feels_a_post_in_its_way_the_more_the_nearer() {
    let layer = layer();
    let radius_m = profile().body_radius_m;
    for (direction, heading_rad) in DIRECTIONS_RAD.iter().enumerate() {
        let opposite = (direction + 2) % 4;
        let mut previous = f64::INFINITY;
        for clearance_m in [0.35, 0.5, 0.65, 0.8] {
            let distance_m = radius_m + clearance_m;
            let post = (
                distance_m * heading_rad.cos(),
                distance_m * heading_rad.sin(),
            );
            let sensors = layer.measure(&hear(&[post], NOW), NOW);
            let force = sensors.force[direction];
            let expected = layer.repulsion(clearance_m);
            assert!(
                force <= expected + 1e-9 && force >= 0.9 * expected,
                "direction {direction} at {clearance_m} m: {force} vs f = {expected}"
            );
            assert!(force < previous, "direction {direction} at {clearance_m} m");
            assert!(
                (sensors.clearance_m[direction] - clearance_m).abs() < 1e-9,
                "{sensors:?}"
            );
            assert_eq!(sensors.force[opposite], 0.0, "direction {direction}");
            previous = force;
        }
    }
}

#[test]
fn a_post_beside_the_path_turns_the_robot_but_hardly_slows_it() {
    let layer = layer();
    let x_m = profile().body_radius_m + 0.3;
    for (side, along, lateral_m) in [
        (LEFT, FRONT, 0.7),
        (RIGHT, FRONT, -0.7),
        (LEFT, BEHIND, 0.7),
        (RIGHT, BEHIND, -0.7),
    ] {
        let ahead_m = if along == FRONT { x_m } else { -x_m };
        let beside = layer.measure(&hear(&[(ahead_m, lateral_m)], NOW), NOW);
        assert!(beside.force[along] < 0.02, "beside the path: {beside:?}");
        assert!(beside.force[side] > 0.2, "beside the path: {beside:?}");
        // The same post in the path, half off the axis, blocks it.
        let in_path = layer.measure(&hear(&[(ahead_m, lateral_m / 3.5)], NOW), NOW);
        assert!(
            in_path.force[along] > 0.9 * layer.repulsion(0.3),
            "in the path: {in_path:?}"
        );
    }
}

#[test]
fn the_robot_drives_through_a_doorway_of_0_9_m() {
    // A wall with a door (0.9 m: a common interior door's clear width), met square on
    // and centred, from 1.5 m away until the body is through: the rule this replaced (an
    // echo counts in full when the point on its sonar's axis lies in the band) reversed
    // in front of it. Narrower than that (0.8 m, 20 cm each side) the robot stalls.
    let layer = layer();
    for width_m in [0.9, 1.0, 1.2] {
        let mut slowest = f64::INFINITY;
        for step in 0..=160 {
            let x_m = 1.5 - f64::from(step) * 0.01;
            let mut points = wall((x_m, width_m / 2.0), (x_m, 3.0));
            points.extend(wall((x_m, -width_m / 2.0), (x_m, -3.0)));
            let (command, decision) =
                layer.decide(&hear(&points, NOW), Some(&bias(0.2, 0.0, NOW)), NOW);
            assert_eq!(decision, Decision::Avoid);
            slowest = slowest.min(command.translate_m_per_s);
        }
        assert!(slowest > 0.0, "{width_m} m door: slowest {slowest}");
        // A wide door slows the robot by less than half its bias.
        if width_m >= 1.2 {
            assert!(slowest > 0.1, "{width_m} m door: slowest {slowest}");
        }
    }
}
