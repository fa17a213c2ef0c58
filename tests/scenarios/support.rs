//! Fixtures shared by the scenarios.

use mage_app::{SimRunOptions, SimRunResult, WorldChoice, run_sim};
use std::time::Duration;

/// Runs `minutes` simulated minutes in a built-in world with a seed.
pub fn run(world: &str, minutes: u64, seed: u64) -> SimRunResult {
    let mut options = SimRunOptions::new(WorldChoice::Builtin(world.into()));
    options.duration = Duration::from_secs(minutes * 60);
    options.seed = seed;
    run_sim(&options).unwrap_or_else(|error| panic!("{world} seed {seed}: {error}"))
}

/// The true path length between two sample times (seconds), summed over the samples.
pub fn path_length_between(result: &SimRunResult, from_s: f64, to_s: f64) -> f64 {
    result
        .trajectory
        .windows(2)
        .filter(|pair| pair[0].sim_seconds >= from_s && pair[1].sim_seconds <= to_s)
        .map(|pair| pair[0].truth.distance_to(&pair[1].truth))
        .sum()
}
