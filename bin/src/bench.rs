//! `mage bench`: the figures of the hot paths, measured on this machine, in release builds.
//! Benchmarks report numbers; no test asserts on them.

use crate::sim_run::{SimRunOptions, WorldChoice, run_sim};
use mage_sim::World;
use rand::{Rng, SeedableRng};
use std::collections::BTreeMap;
use std::time::Duration;

/// Named figures, printed as one JSON object by `mage bench --json`.
pub type Figures = BTreeMap<String, f64>;

/// Ray casts per second in `hicks`: random origins in free space, random headings, the
/// sonar's 5 m maximum range.
///
/// # Errors
/// The built-in world failed to load (a bug, reported rather than panicked on).
pub fn rays_per_second(rays: usize) -> Result<f64, mage_sim::WorldError> {
    let world = World::builtin("hicks")?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let origin = world.origin();
    let width_m = world.width_cells() as f64 * world.resolution_m();
    let height_m = world.height_cells() as f64 * world.resolution_m();
    let mut origins = Vec::with_capacity(rays);
    while origins.len() < rays {
        let x_m = origin.x_m + rng.random::<f64>() * width_m;
        let y_m = origin.y_m + rng.random::<f64>() * height_m;
        if !world.is_occupied_at(x_m, y_m) {
            origins.push((x_m, y_m, rng.random::<f64>() * std::f64::consts::TAU));
        }
    }
    #[allow(clippy::disallowed_methods, reason = "a benchmark measures wall time")]
    let started = std::time::Instant::now();
    let mut hits = 0usize;
    for &(x_m, y_m, angle_rad) in &origins {
        if world.cast_ray(x_m, y_m, angle_rad, 5.0).is_some() {
            hits += 1;
        }
    }
    let seconds = started.elapsed().as_secs_f64();
    std::hint::black_box(hits);
    Ok(rays as f64 / seconds)
}

/// The whole loop's real-time factor: simulator, reactive layer and bookkeeping, ten
/// simulated minutes in `hicks`, best of `repeats` runs.
///
/// # Errors
/// The run failed.
pub fn sim_real_time_factor(repeats: usize) -> Result<f64, crate::RunError> {
    let mut best: f64 = 0.0;
    for repeat in 0..repeats.max(1) {
        let mut options = SimRunOptions::new(WorldChoice::Builtin("hicks".into()));
        options.duration = Duration::from_secs(600);
        options.seed = 1 + repeat as u64;
        best = best.max(run_sim(&options)?.summary.real_time_factor);
    }
    Ok(best)
}

/// Every figure of `mage bench`.
///
/// # Errors
/// A benchmark could not run.
pub fn all_figures() -> anyhow::Result<Figures> {
    let mut figures = Figures::new();
    figures.insert("sim.rays_per_s".into(), rays_per_second(2_000_000)?);
    figures.insert("sim.real_time_factor".into(), sim_real_time_factor(3)?);
    Ok(figures)
}
