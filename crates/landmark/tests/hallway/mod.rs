//! The whole landmark loop under paused time, shared by the `closed_loop` tests and the
//! `hallway_errors` example: the simulated base and head, the scheduler running `lm` and
//! `droplm`, and a test pilot driving the Hicks hallway back and forth from the truth (a
//! stand-in for the reactive layer, which this crate does not depend on).

use mage_landmark::{
    DropLandmarkSchema, LandmarkConfig, LandmarkSchema, LandmarkStats, LocalizeMode,
};
use mage_robot::{
    BaseDriver, BaseLink, DispenserLink, HeadDriver, HeadLink, MotionCommand, Pose2D,
    RingDispenser, RobotState, RunClock, normalize_angle,
};
use mage_schema::{
    GoalRequest, PeriodTable, Scheduler, SchedulerConfig, SchedulerLinks, Schema, names,
};
use mage_sim::{CameraConfig, PlacedRing, SimBase, SimConfig, SimHead, World};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

pub struct Outcome {
    pub stats: LandmarkStats,
    pub rings: Vec<PlacedRing>,
    pub final_error_m: f64,
}

pub async fn drive_the_hallway(mode: LocalizeMode, seed: u64, seconds: u64) -> Outcome {
    let world = Arc::new(World::builtin("hicks").expect("built in"));
    let start = Pose2D::new(12.5, 4.45, std::f64::consts::PI);
    let config = SimConfig::new(seed, start);
    let clock = RunClock::start();
    let shutdown = CancellationToken::new();
    let (state_sender, state) = watch::channel(RobotState::for_profile(&config.profile));
    let (commands_sender, commands) = watch::channel(None);
    let (base, truth) = SimBase::new(Arc::clone(&world), config);
    let (head, channels) = SimHead::new(
        Arc::clone(&world),
        CameraConfig {
            seed,
            ..CameraConfig::default()
        },
        truth.clone(),
    );
    let (head_sender, head_commands) = watch::channel(None);
    let base_task = tokio::spawn(base.run(BaseLink {
        state: state_sender.clone(),
        commands,
        clock,
        shutdown: shutdown.clone(),
    }));
    let (drops, requests) = tokio::sync::mpsc::channel(4);
    let dispenser_task = tokio::spawn(channels.dispenser.run(DispenserLink {
        state: state_sender.clone(),
        requests,
        clock,
        shutdown: shutdown.clone(),
    }));
    let head_task = tokio::spawn(head.run(HeadLink {
        state: state_sender.clone(),
        commands: head_commands,
        clock,
        shutdown: shutdown.clone(),
    }));
    let schemas: Vec<Box<dyn Schema>> = vec![
        Box::new(LandmarkSchema::new(LandmarkConfig::default(), mode).with_head(head_sender)),
        Box::new(DropLandmarkSchema::new(Some(drops), 3.0)),
    ];
    let mut periods = PeriodTable::new();
    periods.set(names::LANDMARK, 200);
    periods.set(names::DROP_LANDMARK, 2000);
    let (_periods_sender, periods) = watch::channel(periods);
    let (_goals_sender, goals) = watch::channel(GoalRequest::default());
    let (bias, _bias_receiver) = watch::channel(None);
    let scheduler = Scheduler::new(
        schemas,
        SchedulerConfig {
            start_in_map: start,
            ..SchedulerConfig::default()
        },
        SchedulerLinks {
            state,
            periods,
            goals,
            bias,
            clock,
        },
    )
    .expect("distinct names");
    let scheduler_task = tokio::spawn(scheduler.run(shutdown.clone()));

    // The pilot: west to x = 4.5, east to x = 12.5, again; steering on the truth.
    let mut heading_west = true;
    let mut ticks = tokio::time::interval(Duration::from_millis(100));
    for _ in 0..seconds * 10 {
        ticks.tick().await;
        let pose = truth.borrow().pose;
        if heading_west && pose.x_m < 4.5 {
            heading_west = false;
        } else if !heading_west && pose.x_m > 12.5 {
            heading_west = true;
        }
        let (direction, lateral) = if heading_west {
            (std::f64::consts::PI, pose.y_m - 4.45)
        } else {
            (0.0, 4.45 - pose.y_m)
        };
        let wanted = direction + (1.5 * lateral).clamp(-0.5, 0.5);
        let turn = normalize_angle(wanted - pose.theta_rad);
        commands_sender.send_replace(Some(MotionCommand {
            translate_m_per_s: if turn.abs() > 0.6 { 0.0 } else { 0.35 },
            rotate_rad_per_s: (1.5 * turn).clamp(-0.8, 0.8),
            issued_at: clock.now(),
        }));
    }
    shutdown.cancel();
    let report = scheduler_task.await.expect("no panic");
    base_task.await.expect("no panic").expect("base ran");
    head_task.await.expect("no panic").expect("head ran");
    dispenser_task
        .await
        .expect("no panic")
        .expect("dispenser ran");
    let truth_now = truth.borrow().pose;
    let odometry = state_sender.borrow().odometry.expect("odometry");
    let estimate = report
        .blackboard
        .map_from_odom
        .compose(&odometry.pose_in_odom);
    Outcome {
        stats: report
            .blackboard
            .products
            .get::<LandmarkStats>()
            .cloned()
            .unwrap_or_default(),
        rings: channels.rings.borrow().clone(),
        final_error_m: estimate.distance_to(&truth_now),
    }
}
