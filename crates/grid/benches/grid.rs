//! Speed of the evidence grid's hot paths: beam updates (optimized and reference, with
//! and without the angular gradient), corridor traces, and the size of a 30 m map.
//!
//! Throughput is in grid cells covered (updates) or traces per second; the speedup of the
//! optimized update is the ratio of the two `sonar_update` figures.

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use mage_grid::{BeamKind, BeamModel, EvidenceGrid, GridConfig};
use mage_robot::Pose2D;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::hint::black_box;

const READINGS: usize = 256;

fn readings(seed: u64) -> Vec<(Pose2D, f64)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..READINGS)
        .map(|_| {
            let pose = Pose2D::new(
                rng.random_range(-10.0..10.0),
                rng.random_range(-10.0..10.0),
                rng.random_range(-3.2..3.2),
            );
            (pose, rng.random_range(0.3..3.0))
        })
        .collect()
}

fn grid(angular_gradient: bool) -> EvidenceGrid {
    let config = GridConfig {
        sonar: BeamModel {
            angular_gradient,
            ..BeamModel::sonar()
        },
        ..GridConfig::default()
    };
    EvidenceGrid::new(&config, &Pose2D::identity()).expect("the default config is valid")
}

fn sonar_update(c: &mut Criterion) {
    let readings = readings(1);
    let mut group = c.benchmark_group("sonar_update");
    for angular_gradient in [true, false] {
        let label = if angular_gradient { "gradient" } else { "flat" };
        let mut scratch = grid(angular_gradient);
        let cells: usize = readings
            .iter()
            .map(|(pose, range_m)| {
                scratch
                    .enter_beam(BeamKind::Sonar, pose, Some(*range_m))
                    .expect("valid reading")
            })
            .sum();
        group.throughput(Throughput::Elements(cells as u64));
        let mut optimized = grid(angular_gradient);
        group.bench_function(BenchmarkId::new("optimized", label), |b| {
            b.iter(|| {
                for (pose, range_m) in &readings {
                    black_box(
                        optimized
                            .enter_beam(BeamKind::Sonar, pose, Some(*range_m))
                            .ok(),
                    );
                }
            });
        });
        let mut reference = grid(angular_gradient);
        group.bench_function(BenchmarkId::new("reference", label), |b| {
            b.iter(|| {
                for (pose, range_m) in &readings {
                    black_box(
                        reference
                            .enter_beam_reference(BeamKind::Sonar, pose, Some(*range_m))
                            .ok(),
                    );
                }
            });
        });
    }
    group.finish();
}

/// The map schema's real workload: whole rings of 16 sonars entered from one robot pose
/// at a time, the robot moving along a path, so consecutive readings share cache lines.
fn sonar_ring(c: &mut Criterion) {
    let profile = mage_robot::RobotProfile::magellan_pro();
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let readings: Vec<(Pose2D, f64)> = (0..16)
        .flat_map(|step| {
            let robot = Pose2D::new(
                0.2 * f64::from(step),
                0.05 * f64::from(step),
                0.1 * f64::from(step),
            );
            let ranges: Vec<f64> = (0..profile.sonar.len())
                .map(|_| rng.random_range(0.3..3.0))
                .collect();
            profile
                .sonar
                .iter()
                .zip(ranges)
                .map(move |(transducer, range_m)| (robot.compose(&transducer.as_pose()), range_m))
                .collect::<Vec<_>>()
        })
        .collect();
    let mut group = c.benchmark_group("sonar_ring");
    let mut scratch = grid(true);
    let cells: usize = readings
        .iter()
        .map(|(pose, range_m)| {
            scratch
                .enter_beam(BeamKind::Sonar, pose, Some(*range_m))
                .expect("valid reading")
        })
        .sum();
    group.throughput(Throughput::Elements(cells as u64));
    let mut optimized = grid(true);
    group.bench_function("optimized/gradient", |b| {
        b.iter(|| {
            for (pose, range_m) in &readings {
                black_box(
                    optimized
                        .enter_beam(BeamKind::Sonar, pose, Some(*range_m))
                        .ok(),
                );
            }
        });
    });
    group.finish();
}

fn corridor(c: &mut Criterion) {
    let mut map = grid(true);
    // A mapped grid: free space and arcs around the middle, as after some exploring.
    for (pose, range_m) in readings(2) {
        let near = Pose2D::new(pose.x_m / 3.0, pose.y_m / 3.0, pose.theta_rad);
        map.enter_beam(BeamKind::Sonar, &near, Some(range_m))
            .expect("valid reading");
    }
    println!(
        "{} tiles, {} bytes of cells, {} with the beam tables",
        map.tile_count(),
        map.cell_bytes(),
        map.total_bytes()
    );
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let pairs: Vec<((f64, f64), (f64, f64))> = (0..READINGS)
        .map(|_| {
            let from = (rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0));
            let length = rng.random_range(1.0..6.0);
            let angle: f64 = rng.random_range(-3.2..3.2);
            (
                from,
                (from.0 + length * angle.cos(), from.1 + length * angle.sin()),
            )
        })
        .collect();
    let empty = grid(true);
    let mut group = c.benchmark_group("corridor");
    group.throughput(Throughput::Elements(READINGS as u64));
    group.bench_function("clear_0.5m_wide_1_to_6m_long", |b| {
        b.iter(|| {
            for (from, to) in &pairs {
                black_box(empty.is_clear_corridor(*from, *to, 0.5));
            }
        });
    });
    group.bench_function("mapped_0.5m_wide_1_to_6m_long", |b| {
        b.iter(|| {
            for (from, to) in &pairs {
                black_box(map.is_clear_corridor(*from, *to, 0.5));
            }
        });
    });
    group.finish();
}

criterion_group!(benches, sonar_update, sonar_ring, corridor);
criterion_main!(benches);
