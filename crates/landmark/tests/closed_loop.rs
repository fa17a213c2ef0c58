//! The whole landmark loop under paused time: the simulated base and head, the
//! scheduler running `lm` and `droplm`, and a test pilot driving the Hicks hallway back
//! and forth from the truth (a stand-in for the reactive layer, which this crate does
//! not depend on).

use mage_landmark::{
    DropLandmarkSchema, LandmarkConfig, LandmarkSchema, LandmarkStats, LocalizeMode,
};
use mage_robot::{
    BaseDriver, BaseLink, HeadDriver, HeadLink, MotionCommand, Pose2D, RobotState, RunClock,
    normalize_angle,
};
use mage_schema::{
    GoalRequest, PeriodTable, Scheduler, SchedulerConfig, SchedulerLinks, Schema, names,
};
use mage_sim::{CameraConfig, PlacedRing, SimBase, SimConfig, SimHead, World};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

struct Outcome {
    stats: LandmarkStats,
    rings: Vec<PlacedRing>,
    final_error_m: f64,
}

async fn drive_the_hallway(mode: LocalizeMode, seed: u64, seconds: u64) -> Outcome {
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
    let head_task = tokio::spawn(head.run(HeadLink {
        state: state_sender.clone(),
        commands: head_commands,
        clock,
        shutdown: shutdown.clone(),
    }));
    let schemas: Vec<Box<dyn Schema>> = vec![
        Box::new(LandmarkSchema::new(LandmarkConfig::default(), mode).with_head(head_sender)),
        Box::new(DropLandmarkSchema::new(Some(channels.drops.clone()), 3.0)),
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

#[tokio::test(flavor = "current_thread", start_paused = true)]
async fn rings_are_dropped_about_three_metres_apart_seen_again_and_used() {
    let outcome = drive_the_hallway(LocalizeMode::PAPER_DEFAULT, 3, 150).await;
    let stats = &outcome.stats;
    // 8 m of hallway: a ring at the start and every 3 m or so.
    assert!(stats.dropped >= 3, "{} dropped", stats.dropped);
    assert_eq!(outcome.rings.len() as u64, stats.dropped);
    for pair in outcome.rings.windows(2) {
        let spacing = (pair[1].x_m - pair[0].x_m).hypot(pair[1].y_m - pair[0].y_m);
        assert!(spacing > 2.5 && spacing < 4.5, "rings {spacing:.2} m apart");
    }
    // On the way back, each ring is seen again and corrects the estimate.
    assert!(stats.sightings > 20, "{} sightings", stats.sightings);
    assert!(stats.corrections >= 3, "{} corrections", stats.corrections);
    assert!(stats.accepted > stats.rejected, "{stats:?}");
    assert!(
        stats.mean_correction_m() < 0.3,
        "{}",
        stats.mean_correction_m()
    );
    assert!(
        outcome.final_error_m < 0.5,
        "{} m off",
        outcome.final_error_m
    );
}

#[tokio::test(flavor = "current_thread", start_paused = true)]
async fn the_same_seed_gives_the_same_run() {
    let first = drive_the_hallway(LocalizeMode::Ekf, 5, 60).await;
    let second = drive_the_hallway(LocalizeMode::Ekf, 5, 60).await;
    assert_eq!(first.stats, second.stats);
    assert_eq!(first.rings, second.rings);
}

#[tokio::test(flavor = "current_thread", start_paused = true)]
#[ignore = "prints the final pose error of each mode after ten minutes of hallway passes"]
async fn print_final_errors() {
    for text in [
        "off",
        "jump",
        "const:0.3,0.1",
        "const:0.5,0.5",
        "distance:0.4..0.1",
        "peraxis",
        "growing",
        "ekf",
    ] {
        let mode = LocalizeMode::parse(text).expect("valid");
        let mut errors = Vec::new();
        for seed in 1..=3 {
            let outcome = drive_the_hallway(mode, seed, 600).await;
            errors.push(format!(
                "{:.3} m ({} corrections, {} rejected)",
                outcome.final_error_m, outcome.stats.corrections, outcome.stats.rejected
            ));
        }
        println!("{text}: {}", errors.join(", "));
    }
}
