//! Prints the landmark figures in release builds:
//! `cargo run --release -p mage-landmark --example figures`.
//!
//! `landmark.detect_*` are the functions `mage bench` reports; the render cost is the
//! simulated camera's, which bounds the real-time factor of a run with the camera on.

use mage_landmark::bench::{detect_160x120_us, detect_640x480_us};
use mage_robot::Pose2D;
use mage_sim::{CameraConfig, CameraPose, CameraRenderer, PlacedRing, World};

fn render_us(width_px: u32, height_px: u32, frames: u64) -> f64 {
    render_us_with(width_px, height_px, frames, true)
}

fn render_us_with(width_px: u32, height_px: u32, frames: u64, with_ring: bool) -> f64 {
    let world = World::builtin("hicks").expect("built in");
    let config = CameraConfig {
        width_px,
        height_px,
        ..CameraConfig::default()
    };
    let rings = [PlacedRing {
        x_m: 6.5,
        y_m: 4.45,
        dropped_at: std::time::Duration::ZERO,
        estimated_in_map: None,
    }];
    let poses: Vec<CameraPose> = (0..16)
        .map(|index| CameraPose {
            robot: Pose2D::new(4.5 + 0.3 * f64::from(index), 4.45, 0.2 * f64::from(index)),
            pan_rad: 0.0,
            tilt_rad: config.initial_tilt_rad,
            zoom_ratio: 1.0,
        })
        .collect();
    let renderer = CameraRenderer::new(config.clone());
    #[allow(clippy::disallowed_methods, reason = "a benchmark measures wall time")]
    let started = std::time::Instant::now();
    let mut bytes = 0usize;
    for frame in 0..frames {
        let pose = &poses[frame as usize % poses.len()];
        let shown: &[PlacedRing] = if with_ring { &rings } else { &[] };
        bytes += renderer.render(&world, pose, shown, frame).0.len();
    }
    std::hint::black_box(bytes);
    started.elapsed().as_secs_f64() * 1e6 / frames as f64
}

fn main() {
    println!("landmark.detect_160x120_us {:.2}", detect_160x120_us());
    println!("landmark.detect_640x480_us {:.1}", detect_640x480_us());
    println!(
        "sim.camera_render_160x120_us {:.1}",
        render_us(160, 120, 5_000)
    );
    println!(
        "sim.camera_render_640x480_us {:.1}",
        render_us(640, 480, 300)
    );
    println!("(160 ray casts alone: {:.1} us)", rays_us(160, 5_000));
    println!(
        "(160 x 120 without the ring: {:.1} us)",
        render_us_with(160, 120, 5_000, false)
    );
}

/// What the renderer's per-column ray casts alone cost per frame.
fn rays_us(columns: u32, frames: u64) -> f64 {
    let world = World::builtin("hicks").expect("built in");
    #[allow(clippy::disallowed_methods, reason = "a benchmark measures wall time")]
    let started = std::time::Instant::now();
    let mut total = 0.0;
    for frame in 0..frames {
        let x_m = 4.5 + 0.3 * (frame % 16) as f64;
        let heading = 0.2 * (frame % 16) as f64;
        for column in 0..columns {
            let angle = heading + 0.4 - 0.8 * f64::from(column) / f64::from(columns);
            total += world
                .cast_ray(x_m, 4.45, angle, 50.0)
                .map_or(0.0, |hit| hit.distance_m);
        }
    }
    std::hint::black_box(total);
    started.elapsed().as_secs_f64() * 1e6 / frames as f64
}
