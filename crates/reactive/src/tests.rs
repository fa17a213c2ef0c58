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
    let sensors = layer().layout().measure(&state, NOW);
    assert!(sensors.front_m.is_infinite(), "{sensors:?}");
    assert!(
        sensors.left_m.is_finite() && sensors.right_m.is_finite(),
        "{sensors:?}"
    );
    let (command, _) = layer().decide(&state, Some(&bias(0.2, 0.0, NOW)), NOW);
    assert!(command.translate_m_per_s > 0.15, "{command:?}");
}
