//! Does the angular gradient make better maps? Drives a simulated Magellan Pro round a
//! box in a 6 × 4 m room, enters its sonar rings with and without the gradient, and
//! prints each map's scores against the true room.
//!
//! `cargo run --release -p mage-grid --example gradient_quality`

use mage_grid::{BeamModel, EvidenceGrid, GridConfig, TruthRaster, map_quality};
use mage_robot::{Pose2D, RobotProfile};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const ROOM_HALF_X_M: f64 = 3.0;
const ROOM_HALF_Y_M: f64 = 2.0;
const BOX_MIN: (f64, f64) = (0.5, -0.5);
const BOX_MAX: (f64, f64) = (1.5, 0.5);

fn occupied(x: f64, y: f64) -> bool {
    x.abs() > ROOM_HALF_X_M
        || y.abs() > ROOM_HALF_Y_M
        || (BOX_MIN.0..=BOX_MAX.0).contains(&x) && (BOX_MIN.1..=BOX_MAX.1).contains(&y)
}

/// Distance along a ray from inside the room to the first wall or the box.
fn cast(origin: (f64, f64), angle: f64) -> f64 {
    let (dx, dy) = (angle.cos(), angle.sin());
    let mut nearest = f64::INFINITY;
    for (d, o, half) in [(dx, origin.0, ROOM_HALF_X_M), (dy, origin.1, ROOM_HALF_Y_M)] {
        if d.abs() > 1e-12 {
            let t = (half.copysign(d) - o) / d;
            nearest = nearest.min(t);
        }
    }
    // Slab test against the box.
    let (mut t_in, mut t_out) = (0.0_f64, f64::INFINITY);
    for (d, o, low, high) in [
        (dx, origin.0, BOX_MIN.0, BOX_MAX.0),
        (dy, origin.1, BOX_MIN.1, BOX_MAX.1),
    ] {
        if d.abs() < 1e-12 {
            if o < low || o > high {
                t_out = -1.0;
            }
        } else {
            let (a, b) = ((low - o) / d, (high - o) / d);
            t_in = t_in.max(a.min(b));
            t_out = t_out.min(a.max(b));
        }
    }
    if t_in <= t_out && t_out > 0.0 {
        nearest = nearest.min(t_in);
    }
    nearest
}

fn path() -> Vec<Pose2D> {
    let corners: [(f64, f64); 5] = [
        (-2.0, -1.3),
        (2.3, -1.3),
        (2.3, 1.3),
        (-2.0, 1.3),
        (-2.0, -1.3),
    ];
    let mut poses = Vec::new();
    for pair in corners.windows(2) {
        let ((x0, y0), (x1, y1)) = (pair[0], pair[1]);
        let heading = (y1 - y0).atan2(x1 - x0);
        let steps = ((x1 - x0).hypot(y1 - y0) / 0.1).ceil() as usize;
        for k in 0..steps {
            let t = k as f64 / steps as f64;
            poses.push(Pose2D::new(x0 + t * (x1 - x0), y0 + t * (y1 - y0), heading));
        }
    }
    poses
}

/// A model parameter from the environment, to try others without editing.
fn env_or(name: &str, default: f64) -> f64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn main() -> Result<(), mage_grid::GridError> {
    let profile = RobotProfile::magellan_pro();
    let poses = path();
    let raster = TruthRaster {
        min_x_m: -3.5,
        min_y_m: -2.5,
        max_x_m: 3.5,
        max_y_m: 2.5,
        resolution_m: 0.05,
    };
    println!(
        "{} poses, {} sonar readings each pass",
        poses.len(),
        poses.len() * 16
    );
    for angular_gradient in [true, false] {
        let config = GridConfig {
            sonar: BeamModel {
                angular_gradient,
                empty_probability: env_or("EMPTY", BeamModel::sonar().empty_probability),
                occupied_probability: env_or("OCCUPIED", BeamModel::sonar().occupied_probability),
                ..BeamModel::sonar()
            },
            ..GridConfig::default()
        };
        let mut grid = EvidenceGrid::new(&config, &poses[0])?;
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let half_cone = profile.sonar_spec.cone_rad / 2.0;
        for _pass in 0..3 {
            for robot in &poses {
                for transducer in &profile.sonar {
                    let sensor = robot.compose(&transducer.as_pose());
                    // The nearest echo over nine rays across the cone, with ±2 cm noise.
                    let range = (0..9)
                        .map(|k| {
                            let off = -half_cone + 2.0 * half_cone * f64::from(k) / 8.0;
                            cast((sensor.x_m, sensor.y_m), sensor.theta_rad + off)
                        })
                        .fold(f64::INFINITY, f64::min)
                        + rng.random_range(-0.02..0.02);
                    let reading =
                        (range < profile.sonar_spec.max_range_m).then_some(range.max(0.0));
                    grid.enter_sonar(robot, transducer, reading)?;
                }
                grid.enter_footprint(robot, profile.body_radius_m);
            }
        }
        let quality = map_quality(&grid, occupied, &raster, (poses[0].x_m, poses[0].y_m))?;
        println!(
            "angular gradient {angular_gradient:5}: coverage {:.3}, wall precision {:.3}, wall recall {:.3}, log loss {:.3} bits over {} cells",
            quality.coverage,
            quality.wall_precision,
            quality.wall_recall,
            quality.log_loss_bits,
            quality.observed_cells
        );
        let name = if angular_gradient { "gradient" } else { "flat" };
        // The room only, four pixels a cell.
        let g = *grid.geometry();
        let image = grid.to_image();
        let left = ((raster.min_x_m - g.origin_x_m) / g.resolution_m) as u32;
        let top = ((g.origin_y_m + g.height_m() - raster.max_y_m) / g.resolution_m) as u32;
        let room = image::imageops::crop_imm(&image, left, top, 140, 100).to_image();
        let room = image::imageops::resize(&room, 560, 400, image::imageops::FilterType::Nearest);
        let path = std::env::temp_dir().join(format!("mage-grid-{name}.png"));
        if let Err(error) = room.save(&path) {
            eprintln!("cannot write {}: {error}", path.display());
        }
    }
    Ok(())
}
