//! The `lm`, `droplm` and `survey` schemas on frames the simulator renders.

use mage_landmark::{
    DropLandmarkSchema, HeadMode, KnownRings, LandmarkConfig, LandmarkSchema, LandmarkStats,
    LocalizeMode, SightingOutcome,
};
use mage_robot::{CameraFrame, HeadState, Odometry, Pose2D, RobotState, Velocity2D};
use mage_schema::{Blackboard, Schema, SchemaContext};
use mage_sim::{CameraConfig, CameraPose, Distractor, PlacedRing, World, render_frame};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{mpsc, watch};

/// The robot standing in the Hicks hallway facing east, truly at `TRUTH`.
const TRUTH: Pose2D = Pose2D {
    x_m: 5.0,
    y_m: 4.45,
    theta_rad: 0.0,
};

struct Bench {
    world: World,
    config: CameraConfig,
    state: RobotState,
    blackboard: Blackboard,
    frame_index: u64,
}

impl Bench {
    /// The blackboard believes the robot is at `believed` (odometry reads zero).
    fn new(world: World, believed: Pose2D, known: &[(f64, f64)]) -> Self {
        let mut blackboard = Blackboard::new(believed);
        let mut rings = KnownRings::default();
        for &(x_m, y_m) in known {
            rings.add(x_m, y_m, Duration::ZERO);
        }
        blackboard.products.insert(rings);
        Self {
            world,
            config: CameraConfig::default(),
            state: RobotState::default(),
            blackboard,
            frame_index: 0,
        }
    }

    /// A frame at `at` seen from the truth with these true rings, then one schema run.
    fn see(&mut self, schema: &mut dyn Schema, true_rings: &[(f64, f64)], at: Duration) {
        let pose = CameraPose {
            robot: TRUTH,
            pan_rad: 0.0,
            tilt_rad: self.config.initial_tilt_rad,
            zoom_ratio: 1.0,
        };
        let rings: Vec<PlacedRing> = true_rings
            .iter()
            .map(|&(x_m, y_m)| PlacedRing {
                x_m,
                y_m,
                dropped_at: Duration::ZERO,
                estimated_in_map: None,
            })
            .collect();
        let (image, _) = render_frame(&self.world, &self.config, &pose, &rings, self.frame_index);
        self.frame_index += 1;
        let (horizontal_fov_rad, vertical_fov_rad) = self.config.fields_of_view_rad(1.0);
        let head = HeadState {
            pan_rad: 0.0,
            tilt_rad: self.config.initial_tilt_rad,
            zoom_ratio: 1.0,
            horizontal_fov_rad,
            vertical_fov_rad,
            moving: false,
            stamp: at,
        };
        self.state.head = Some(head);
        self.state.camera = Some(CameraFrame {
            image: Arc::new(image),
            head,
            stamp: at,
        });
        self.state.odometry = Some(Odometry {
            pose_in_odom: Pose2D::identity(),
            velocity: Velocity2D::zero(),
            distance_travelled_m: 0.0,
            stamp: at,
        });
        self.run(schema, at);
    }

    fn run(&mut self, schema: &mut dyn Schema, at: Duration) {
        let mut slot = None;
        let mut context = SchemaContext::new(at, 200, &self.state, &mut self.blackboard, &mut slot);
        if at == Duration::ZERO {
            schema.start(&mut context);
        }
        schema.run(&mut context);
    }

    fn stats(&self) -> LandmarkStats {
        self.blackboard
            .products
            .get::<LandmarkStats>()
            .cloned()
            .unwrap_or_default()
    }

    fn estimate(&self) -> Pose2D {
        self.blackboard.map_from_odom
    }
}

fn hicks() -> World {
    World::builtin("hicks").expect("built in")
}

fn error_of(pose: &Pose2D) -> (f64, f64) {
    (
        pose.distance_to(&TRUTH),
        pose.heading_difference(&TRUTH).abs(),
    )
}

#[test]
fn a_jump_corrects_a_wrong_estimate_toward_the_truth() {
    let ring = (6.5, 4.45);
    let believed = Pose2D::new(4.75, 4.55, 0.08);
    let mut bench = Bench::new(hicks(), believed, &[ring]);
    let mut schema = LandmarkSchema::new(LandmarkConfig::default(), LocalizeMode::Jump);
    bench.see(&mut schema, &[ring], Duration::ZERO);
    let stats = bench.stats();
    assert_eq!(
        (stats.sightings, stats.accepted, stats.corrections),
        (1, 1, 1)
    );
    let (before_m, before_rad) = error_of(&believed);
    let (after_m, after_rad) = error_of(&bench.estimate());
    assert!(
        after_m < before_m / 2.0,
        "{after_m} m after, {before_m} m before"
    );
    // The minimum correction cannot see the error across the line of sight (here
    // 9 cm); the heading it picks makes the ring appear where it was seen from the
    // corrected position, so it too is only partly right.
    assert!(
        after_rad < before_rad,
        "{after_rad} rad after, {before_rad} rad before"
    );
    let sighting = stats.sighting_log[0];
    let (range, bearing) = mage_landmark::range_bearing(&bench.estimate(), ring.0, ring.1);
    assert!((range - sighting.range_m).abs() < 1e-9);
    assert!((bearing - sighting.bearing_rad).abs() < 1e-9);
    let event = stats.correction_log[0];
    assert_eq!((event.ring, event.ring_use), (0, 0));
    assert_eq!(event.old_estimate, believed);
    assert!((stats.mean_correction_m() - event.size().0).abs() < 1e-12);
}

#[test]
fn a_ring_is_used_once_a_second_and_off_never_corrects() {
    let ring = (6.5, 4.45);
    let believed = Pose2D::new(4.8, 4.45, 0.0);
    let mut bench = Bench::new(hicks(), believed, &[ring]);
    let mut schema = LandmarkSchema::new(LandmarkConfig::default(), LocalizeMode::PAPER_DEFAULT);
    for step in 0..6u64 {
        bench.see(&mut schema, &[ring], Duration::from_millis(200 * step));
    }
    let stats = bench.stats();
    // At 0 and 1.0 s; the four between are throttled.
    assert_eq!(
        (stats.sightings, stats.corrections, stats.throttled),
        (6, 2, 4)
    );
    assert_eq!(stats.sighting_log[1].outcome, SightingOutcome::Throttled);
    // A constant gain of 0.3 moves the estimate part of the way.
    assert!(error_of(&bench.estimate()).0 < 0.2 && error_of(&bench.estimate()).0 > 0.02);

    let mut off = Bench::new(hicks(), believed, &[ring]);
    let mut schema = LandmarkSchema::new(LandmarkConfig::default(), LocalizeMode::Off);
    off.see(&mut schema, &[ring], Duration::ZERO);
    assert_eq!(off.estimate(), believed);
    assert_eq!(
        off.stats().sighting_log[0].outcome,
        SightingOutcome::Observed
    );
    assert_eq!((off.stats().accepted, off.stats().corrections), (1, 0));
}

#[test]
fn a_distractor_far_from_every_ring_is_rejected() {
    let world = hicks().with_distractors(vec![Distractor {
        start_x_m: 5.9,
        start_y_m: 4.2,
        end_x_m: 6.4,
        end_y_m: 4.2,
    }]);
    let mut bench = Bench::new(world, TRUTH, &[(8.5, 4.45)]);
    let mut schema = LandmarkSchema::new(LandmarkConfig::default(), LocalizeMode::Jump);
    bench.see(&mut schema, &[], Duration::ZERO);
    let stats = bench.stats();
    assert_eq!(
        (stats.sightings, stats.rejected, stats.corrections),
        (1, 1, 0)
    );
    assert!(stats.sighting_log[0].match_distance_m.unwrap() > 1.0);
    assert_eq!(bench.estimate(), TRUTH);
}

/// The paper's guard is naive (section 3.9.1): a green cable within a metre of a known
/// ring passes for that ring, and the robot "corrects" a pose that was right.
#[test]
fn a_distractor_near_a_ring_is_accepted_by_the_naive_guard() {
    let world = hicks().with_distractors(vec![Distractor {
        start_x_m: 5.9,
        start_y_m: 4.2,
        end_x_m: 6.4,
        end_y_m: 4.2,
    }]);
    let mut bench = Bench::new(world, TRUTH, &[(6.6, 4.5)]);
    let mut schema = LandmarkSchema::new(LandmarkConfig::default(), LocalizeMode::Jump);
    bench.see(&mut schema, &[], Duration::ZERO);
    let stats = bench.stats();
    assert_eq!(
        (stats.sightings, stats.accepted, stats.corrections),
        (1, 1, 1)
    );
    assert!(stats.sighting_log[0].match_distance_m.unwrap() < 1.0);
    assert!(
        error_of(&bench.estimate()).0 > 0.05,
        "the truth was spoiled"
    );
}

#[test]
fn the_ekf_corrects_toward_the_truth_and_gates_out_a_far_sighting() {
    let ring = (6.5, 4.45);
    let believed = Pose2D::new(4.9, 4.5, 0.03);
    let mut bench = Bench::new(hicks(), believed, &[ring]);
    let mut schema = LandmarkSchema::new(LandmarkConfig::default(), LocalizeMode::Ekf);
    bench.see(&mut schema, &[ring], Duration::ZERO);
    assert_eq!(bench.stats().corrections, 1);
    let (before_m, before_rad) = error_of(&believed);
    let (after_m, after_rad) = error_of(&bench.estimate());
    assert!(
        after_m < before_m && after_rad < before_rad,
        "{:?}",
        bench.estimate()
    );
    // A ring known 0.9 m to the side of where one is seen: within the paper's 1 m,
    // far outside the filter's gate.
    let mut gated = Bench::new(hicks(), TRUTH, &[(6.5, 5.35)]);
    let mut schema = LandmarkSchema::new(LandmarkConfig::default(), LocalizeMode::Ekf);
    gated.see(&mut schema, &[ring], Duration::ZERO);
    assert_eq!((gated.stats().rejected, gated.stats().corrections), (1, 0));
    assert_eq!(gated.estimate(), TRUTH);
}

#[test]
fn rings_are_asked_for_when_the_nearest_known_one_is_over_three_metres_away_and_known_once_laid() {
    let (sender, mut receiver) = mpsc::channel(4);
    let mut bench = Bench::new(hicks(), TRUTH, &[]);
    bench.blackboard.products.remove::<KnownRings>();
    let mut schema = DropLandmarkSchema::new(Some(sender), 3.0);
    let odometry_at = |bench: &mut Bench, x_m: f64, at: Duration| {
        bench.state.odometry = Some(Odometry {
            pose_in_odom: Pose2D::new(x_m, 0.0, 0.0),
            velocity: Velocity2D::zero(),
            distance_travelled_m: x_m,
            stamp: at,
        });
    };
    let known = |bench: &Bench| {
        bench
            .blackboard
            .products
            .get::<KnownRings>()
            .map_or(0, |known| known.rings.len())
    };
    bench.state.dispenser_ready(Duration::ZERO);
    odometry_at(&mut bench, 0.0, Duration::ZERO);
    bench.run(&mut schema, Duration::ZERO);
    let first = receiver.try_recv().expect("asked for at the start");
    assert_eq!(first.estimated_in_map, TRUTH);
    assert_eq!(known(&bench), 0, "not known before it is laid");
    // The dispenser lays it when the robot has gone 0.5 m; until then, nothing more is
    // asked, however far the robot goes.
    odometry_at(&mut bench, 3.5, Duration::from_secs(2));
    bench.run(&mut schema, Duration::from_secs(2));
    assert!(receiver.try_recv().is_err(), "one request at a time");
    odometry_at(&mut bench, 0.5, Duration::from_secs(3));
    bench.state.ring_laid(Duration::from_secs(3));
    odometry_at(&mut bench, 2.5, Duration::from_secs(4));
    bench.run(&mut schema, Duration::from_secs(4));
    assert_eq!(known(&bench), 1);
    let ring = bench.blackboard.products.get::<KnownRings>().unwrap().rings[0];
    assert!(
        (ring.x_m - 5.5).abs() < 1e-9,
        "at the estimate when laid: {ring:?}"
    );
    assert_eq!(ring.dropped_at, Duration::from_secs(3));
    assert!(receiver.try_recv().is_err(), "2 m from the ring: nothing");
    odometry_at(&mut bench, 3.6, Duration::from_secs(6));
    bench.run(&mut schema, Duration::from_secs(6));
    let second = receiver.try_recv().expect("asked for 3.1 m from the ring");
    assert!((second.estimated_in_map.x_m - 8.6).abs() < 1e-9);
    // The operator did not confirm: the request is given up, and asked again.
    bench.state.ring_cancelled(Duration::from_secs(7));
    bench.run(&mut schema, Duration::from_secs(8));
    assert!(receiver.try_recv().is_ok(), "asked again after the cancel");
    assert_eq!(bench.stats().drops_cancelled, 1);
    assert_eq!(bench.stats().dropped, 1);
    assert_eq!(bench.stats().drop_log[0].ring, 0);
}

#[test]
fn rings_a_dispenser_reports_are_known_even_unasked() {
    // A replay: the recorded dispenser's rings, with no dispenser to ask.
    let mut bench = Bench::new(hicks(), TRUTH, &[]);
    bench.blackboard.products.remove::<KnownRings>();
    let mut schema = DropLandmarkSchema::new(None, 3.0);
    bench.state.odometry = Some(Odometry {
        pose_in_odom: Pose2D::new(1.0, 0.0, 0.0),
        velocity: Velocity2D::zero(),
        distance_travelled_m: 1.0,
        stamp: Duration::from_secs(1),
    });
    bench.state.ring_laid(Duration::from_secs(1));
    bench.run(&mut schema, Duration::from_secs(2));
    assert_eq!(bench.stats().dropped, 1);
    let known = bench
        .blackboard
        .products
        .get::<KnownRings>()
        .expect("known");
    assert!((known.rings[0].x_m - 6.0).abs() < 1e-9);
}

#[test]
fn survey_mode_sweeps_the_head_and_ahead_mode_points_it_forward() {
    let (head_sender, head_receiver) = watch::channel(None);
    let config = LandmarkConfig::default();
    let stops = config.survey_pans_rad.clone();
    let mut schema = LandmarkSchema::new(config, LocalizeMode::Off).with_head(head_sender);
    let mut bench = Bench::new(hicks(), TRUTH, &[]);
    bench.run(&mut schema, Duration::ZERO);
    let ahead = head_receiver.borrow().expect("commanded at once");
    assert_eq!(ahead.pan_rad, 0.0);
    bench.blackboard.products.insert(HeadMode::Survey);
    let mut pans = Vec::new();
    for step in 1..40u64 {
        let at = Duration::from_millis(200 * step);
        let target = head_receiver.borrow().map(|command| command.pan_rad);
        // The head arrives wherever it was sent.
        bench.state.head = Some(HeadState {
            pan_rad: target.unwrap_or(0.0),
            tilt_rad: -0.4,
            zoom_ratio: 1.0,
            horizontal_fov_rad: 0.8,
            vertical_fov_rad: 0.6,
            moving: false,
            stamp: at,
        });
        bench.run(&mut schema, at);
        let pan = head_receiver.borrow().map(|command| command.pan_rad);
        if pans.last() != pan.as_ref() {
            pans.extend(pan);
        }
    }
    assert!(pans.len() >= 6, "{pans:?}");
    assert_eq!(&pans[..4], &[0.0, stops[1], stops[2], stops[3]]);
    bench.blackboard.products.insert(HeadMode::Ahead);
    bench.run(&mut schema, Duration::from_secs(9));
    assert_eq!(
        head_receiver.borrow().map(|command| command.pan_rad),
        Some(0.0)
    );
}

#[test]
fn slam_takes_every_blob_of_a_frame_and_the_papers_modes_the_largest() {
    // Two rings in view at once, 2 m and 2.6 m ahead, both known where they are.
    let rings = [(6.5, 4.45), (7.1, 4.1)];
    let mut paper = Bench::new(hicks(), TRUTH, &rings);
    let mut schema = LandmarkSchema::new(LandmarkConfig::default(), LocalizeMode::default());
    paper.see(&mut schema, &rings, Duration::ZERO);
    assert_eq!(paper.stats().sightings, 1);

    let mut slam = Bench::new(hicks(), TRUTH, &rings);
    let mut schema = LandmarkSchema::new(LandmarkConfig::default(), LocalizeMode::Slam);
    slam.see(&mut schema, &rings, Duration::ZERO);
    let stats = slam.stats();
    assert_eq!(stats.sightings, 2, "{stats:?}");
    // Each matched its own ring: neither was taken for the other.
    let matched: Vec<_> = stats
        .sighting_log
        .iter()
        .map(|sighting| (sighting.outcome, sighting.matched_ring))
        .collect();
    assert_eq!(stats.accepted, 2, "{matched:?}");
    assert_eq!(stats.ambiguous, 0);
}
