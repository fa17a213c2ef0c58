//! Ray casting in the built-in worlds, and one tick of the simulated base.
//!
//! `cast_ray` reports throughput in rays per second; `sim_tick` the time of one tick
//! (one sonar firing; 32 ticks make a simulated second).
//!
//! Measured 2026-12-13 on the shared 2-core machine while other builds ran (load ≈ 7),
//! so these are upper bounds on the time: hicks 5 m rays 4.2 M/s, 0.5 m rays 10.9 M/s;
//! lab 5 m 2.9 M/s, 0.5 m 11.4 M/s; one tick 1.66 µs (≈ 53 µs per simulated second;
//! 1.17 µs by CPU time over 200 000 ticks).

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use mage_robot::{MotionCommand, RobotState};
use mage_sim::{SimConfig, Simulation, World};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::hint::black_box;
use std::sync::Arc;

const RAYS: usize = 1024;

/// Random free points and headings, fixed by the seed.
fn random_rays(world: &World, seed: u64) -> Vec<(f64, f64, f64)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let width_m = world.width_cells() as f64 * world.resolution_m();
    let height_m = world.height_cells() as f64 * world.resolution_m();
    let mut rays = Vec::with_capacity(RAYS);
    while rays.len() < RAYS {
        let x = world.origin().x_m + rng.random_range(0.0..width_m);
        let y = world.origin().y_m + rng.random_range(0.0..height_m);
        if !world.is_occupied_at(x, y) {
            rays.push((
                x,
                y,
                rng.random_range(-std::f64::consts::PI..std::f64::consts::PI),
            ));
        }
    }
    rays
}

fn cast_ray(c: &mut Criterion) {
    let mut group = c.benchmark_group("cast_ray");
    group.throughput(Throughput::Elements(RAYS as u64));
    for name in ["hicks", "lab"] {
        let world = World::builtin(name).expect("built-in world");
        let rays = random_rays(&world, 1);
        for max_range_m in [0.5, 5.0] {
            group.bench_function(format!("{name}/{max_range_m}m"), |b| {
                b.iter(|| {
                    let mut hits = 0_usize;
                    for &(x, y, angle) in &rays {
                        if let Some(hit) = world.cast_ray(x, y, angle, black_box(max_range_m)) {
                            hits += usize::from(hit.distance_m > 0.0);
                        }
                    }
                    hits
                });
            });
        }
    }
    group.finish();
}

fn sim_tick(c: &mut Criterion) {
    let world = Arc::new(World::builtin("hicks").expect("built-in world"));
    let config = SimConfig::new(1, world.default_start());
    let period = config.tick_period();
    let mut state = RobotState::for_profile(&config.profile);
    let mut simulation = Simulation::new(world, config).expect("valid configuration");
    let mut tick = 0_u32;
    c.bench_function("sim_tick/hicks", |b| {
        b.iter(|| {
            let now = period * tick;
            // Forward unless the front sonar hears something close, then turn.
            let blocked = state.sonar[11]
                .and_then(|reading| reading.range_m)
                .is_some_and(|range_m| range_m < 0.8);
            let command = MotionCommand {
                translate_m_per_s: if blocked { 0.0 } else { 0.3 },
                rotate_rad_per_s: if blocked { 0.8 } else { 0.1 },
                issued_at: now,
            };
            simulation.step(Some(&command), now);
            simulation.publish(&mut state);
            tick = tick.wrapping_add(1);
        });
    });
}

criterion_group!(benches, cast_ray, sim_tick);
criterion_main!(benches);
