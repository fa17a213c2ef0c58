//! Detection and ranging on frames the simulator renders, with rings at known places.

use mage_landmark::{AngleModel, CameraGeometry, RingDetector, range_bearing};
use mage_robot::{HeadState, Pose2D};
use mage_sim::{CameraConfig, CameraPose, Distractor, PlacedRing, World, render_frame};
use std::f64::consts::FRAC_PI_2;

fn ring_at(x_m: f64, y_m: f64) -> PlacedRing {
    PlacedRing {
        x_m,
        y_m,
        dropped_at: std::time::Duration::ZERO,
        estimated_in_map: None,
    }
}

fn head_state(config: &CameraConfig, pose: &CameraPose) -> HeadState {
    let (horizontal_fov_rad, vertical_fov_rad) = config.fields_of_view_rad(pose.zoom_ratio);
    HeadState {
        pan_rad: pose.pan_rad,
        tilt_rad: pose.tilt_rad,
        zoom_ratio: pose.zoom_ratio,
        horizontal_fov_rad,
        vertical_fov_rad,
        moving: false,
        stamp: std::time::Duration::ZERO,
    }
}

fn looking(robot: Pose2D, config: &CameraConfig) -> CameraPose {
    CameraPose {
        robot,
        pan_rad: 0.0,
        tilt_rad: config.initial_tilt_rad,
        zoom_ratio: 1.0,
    }
}

/// Range and bearing of the ring as the detector and the paper's equations see it, over
/// `frames` frames (each with its own noise, brightness and speckles).
fn measure(
    world: &World,
    config: &CameraConfig,
    pose: &CameraPose,
    ring: (f64, f64),
    model: AngleModel,
    frames: u64,
) -> Vec<(f64, f64)> {
    let geometry = CameraGeometry {
        height_m: config.height_m,
        angle_model: model,
        ..CameraGeometry::default()
    };
    let mut detector = RingDetector::default();
    let head = head_state(config, pose);
    (0..frames)
        .filter_map(|frame| {
            let (image, _) = render_frame(world, config, pose, &[ring_at(ring.0, ring.1)], frame);
            let blob = detector.detect(&image)?;
            let seen = geometry.observe(
                blob.centroid_x_px,
                blob.centroid_y_px,
                f64::from(image.width()),
                f64::from(image.height()),
                &head,
            )?;
            Some((seen.range_m, seen.bearing_rad))
        })
        .collect()
}

fn hallway() -> (World, Pose2D) {
    // The Hicks hallway runs west to east at y 3.5 … 5.4; stand in it facing east.
    (
        World::builtin("hicks").expect("built in"),
        Pose2D::new(5.0, 4.45, 0.0),
    )
}

#[test]
fn range_error_grows_with_distance_and_stays_within_ten_percent_to_two_metres() {
    let (world, robot) = hallway();
    let config = CameraConfig::default();
    let pose = looking(robot, &config);
    let mut mean_errors = Vec::new();
    for distance in [0.75, 1.0, 1.5, 2.0, 2.5, 3.0] {
        for side_rad in [0.0_f64, 0.25, -0.25] {
            let ring = (
                robot.x_m + distance * side_rad.cos(),
                robot.y_m + distance * side_rad.sin(),
            );
            let (true_range, true_bearing) = range_bearing(&robot, ring.0, ring.1);
            let seen = measure(&world, &config, &pose, ring, AngleModel::Paper, 12);
            assert_eq!(
                seen.len(),
                12,
                "ring at {distance} m, {side_rad} rad seen in every frame"
            );
            for (range, bearing) in &seen {
                let relative = (range - true_range).abs() / true_range;
                if distance <= 2.0 {
                    assert!(
                        relative < 0.10,
                        "ring at {distance} m, {side_rad} rad: range {range:.3} ({:.1} %)",
                        relative * 100.0
                    );
                }
                // The paper's α ignores the tilt's coupling of rows and columns: off
                // the axis and near, its bearing is up to 0.041 rad off (see the table
                // of `print_error_table`).
                assert!(
                    (bearing - true_bearing).abs() < 0.05,
                    "bearing {bearing:.3} against {true_bearing:.3}"
                );
            }
            if side_rad == 0.0 {
                let mean: f64 = seen
                    .iter()
                    .map(|(range, _)| (range - true_range).abs())
                    .sum::<f64>()
                    / seen.len() as f64;
                mean_errors.push((distance, mean));
            }
        }
    }
    // Figure 16: the farther the ring, the larger the error (in metres).
    let near = mean_errors[0].1.max(mean_errors[1].1);
    let far = mean_errors[4].1.max(mean_errors[5].1);
    assert!(far > near, "{mean_errors:?}");
}

#[test]
fn the_pinhole_model_ranges_better_off_axis_than_the_papers_linear_angles() {
    let (world, robot) = hallway();
    let config = CameraConfig::default();
    let pose = looking(robot, &config);
    let ring = (robot.x_m + 1.2, robot.y_m + 0.5);
    let (true_range, _) = range_bearing(&robot, ring.0, ring.1);
    let error = |model| {
        let seen = measure(&world, &config, &pose, ring, model, 8);
        seen.iter()
            .map(|(range, _)| (range - true_range).abs())
            .sum::<f64>()
            / seen.len() as f64
    };
    let (paper, pinhole) = (error(AngleModel::Paper), error(AngleModel::Pinhole));
    assert!(
        pinhole < paper,
        "pinhole {pinhole:.4} m, paper {paper:.4} m"
    );
    assert!(pinhole < 0.02, "pinhole {pinhole:.4} m");
}

#[test]
fn speckles_under_five_pixels_are_ignored_and_an_empty_floor_gives_nothing() {
    let (world, robot) = hallway();
    let config = CameraConfig {
        speckles_per_frame: 12.0,
        ..CameraConfig::default()
    };
    let pose = looking(robot, &config);
    let mut detector = RingDetector::default();
    let mut speckles = 0;
    for frame in 0..60 {
        let (image, contents) = render_frame(&world, &config, &pose, &[], frame);
        speckles += contents.speckles;
        assert!(contents.speckle_pixels <= 4 * contents.speckles);
        assert_eq!(detector.detect(&image), None, "frame {frame}");
    }
    assert!(speckles > 300, "{speckles} speckles drawn");
    // With speckles off the image holds no green at all.
    let quiet = CameraConfig {
        speckles_per_frame: 0.0,
        ..CameraConfig::default()
    };
    let (image, _) = render_frame(&world, &quiet, &pose, &[], 0);
    let mut any_size = RingDetector::new(Default::default(), 1);
    assert!(any_size.blobs(&image).is_empty());
}

#[test]
fn a_ring_behind_a_wall_is_hidden_and_one_through_a_door_is_seen() {
    let world = World::builtin("hicks").expect("built in");
    let config = CameraConfig::default();
    // Facing north across the hallway; the room beyond has a door at x 10.0 … 11.2.
    let blocked = looking(Pose2D::new(9.0, 4.6, FRAC_PI_2), &config);
    let (image, contents) = render_frame(&world, &config, &blocked, &[ring_at(9.0, 6.3)], 0);
    assert_eq!(contents.ring_pixels, vec![0]);
    assert_eq!(RingDetector::default().detect(&image), None);
    let open = looking(Pose2D::new(10.6, 4.6, FRAC_PI_2), &config);
    let (image, contents) = render_frame(&world, &config, &open, &[ring_at(10.6, 6.3)], 0);
    assert!(contents.ring_pixels[0] >= 5, "{contents:?}");
    assert!(RingDetector::default().detect(&image).is_some());
}

#[test]
fn frames_are_the_same_for_the_same_seed_and_differ_from_frame_to_frame() {
    let (world, robot) = hallway();
    let config = CameraConfig::default();
    let pose = looking(robot, &config);
    let rings = [ring_at(6.5, 4.45)];
    let (first, _) = render_frame(&world, &config, &pose, &rings, 3);
    let (again, _) = render_frame(&world, &config, &pose, &rings, 3);
    let (next, _) = render_frame(&world, &config, &pose, &rings, 4);
    assert_eq!(first, again);
    assert_ne!(first, next);
    let brightness =
        |image: &image::RgbImage| image.as_raw().iter().map(|&v| f64::from(v)).sum::<f64>();
    let spread: Vec<f64> = (0..20)
        .map(|frame| brightness(&render_frame(&world, &config, &pose, &rings, frame).0))
        .collect();
    let (low, high) = spread
        .iter()
        .fold((f64::INFINITY, 0.0_f64), |(low, high), &v| {
            (low.min(v), high.max(v))
        });
    assert!(
        high / low > 1.08,
        "brightness changes between frames: {low} … {high}"
    );
}

#[test]
fn a_named_distractor_is_drawn_green_and_long() {
    let (world, robot) = hallway();
    let world = world.with_distractors(vec![Distractor {
        start_x_m: 6.0,
        start_y_m: 4.0,
        end_x_m: 6.6,
        end_y_m: 4.9,
    }]);
    let config = CameraConfig::default();
    let (image, contents) = render_frame(&world, &config, &looking(robot, &config), &[], 0);
    assert!(contents.distractor_pixels >= 10, "{contents:?}");
    let blob = RingDetector::default()
        .detect(&image)
        .expect("the cable is green");
    // A cable is long and thin: taller in the image than a ring at that distance.
    assert!(blob.max_row - blob.min_row >= 4, "{blob:?}");
}

/// Prints the error table quoted in the crate's documentation (`--nocapture` shows it),
/// and holds both angle models to the bound: within 10 % out to 2 m.
#[test]
fn the_error_table_stays_within_ten_percent_to_two_metres() {
    let (world, robot) = hallway();
    let config = CameraConfig::default();
    let pose = looking(robot, &config);
    for model in [AngleModel::Paper, AngleModel::Pinhole] {
        for side_rad in [0.0_f64, 0.25] {
            for distance in [0.75, 1.0, 1.5, 2.0, 2.5, 3.0] {
                let ring = (
                    robot.x_m + distance * side_rad.cos(),
                    robot.y_m + distance * side_rad.sin(),
                );
                let (true_range, true_bearing) = range_bearing(&robot, ring.0, ring.1);
                let seen = measure(&world, &config, &pose, ring, model, 20);
                let n = seen.len().max(1) as f64;
                let range_error = seen.iter().map(|(r, _)| r - true_range).sum::<f64>() / n;
                let range_spread = (seen
                    .iter()
                    .map(|(r, _)| (r - true_range - range_error).powi(2))
                    .sum::<f64>()
                    / n)
                    .sqrt();
                let bearing_error = seen.iter().map(|(_, b)| b - true_bearing).sum::<f64>() / n;
                println!(
                    "{model:?} side {side_rad:.2} rad, {distance:.2} m: seen {}/20, range error {:+.3} m ({:+.1} %) ± {:.3}, bearing error {:+.4} rad",
                    seen.len(),
                    range_error,
                    100.0 * range_error / true_range,
                    range_spread,
                    bearing_error
                );
                if distance <= 2.0 {
                    assert!(
                        !seen.is_empty(),
                        "{model:?} {side_rad} {distance}: never seen"
                    );
                    assert!(
                        (range_error / true_range).abs() < 0.10,
                        "{model:?} side {side_rad} rad, {distance} m: {range_error:+.3} m"
                    );
                }
            }
        }
    }
}

#[test]
fn the_lab_names_its_green_cables_and_the_camera_sees_one() {
    let world = World::builtin("lab").expect("built in");
    assert_eq!(world.distractors().len(), 2);
    let config = CameraConfig::default();
    // In the central aisle, south of the cable to the pillar, looking north at it.
    let pose = looking(Pose2D::new(4.9, 2.6, FRAC_PI_2), &config);
    let (image, contents) = render_frame(&world, &config, &pose, &[], 0);
    assert!(contents.distractor_pixels >= 5, "{contents:?}");
    assert!(RingDetector::default().detect(&image).is_some());
}
