//! Fixtures shared by the scenarios.

use mage_app::{SimRunOptions, SimRunResult, WorldChoice, run_sim};
use mage_robot::Pose2D;
use mage_sim::{Cell, World};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Options for `seconds` simulated seconds in a built-in world with a seed.
pub fn options(world: &str, seconds: u64, seed: u64) -> SimRunOptions {
    let mut options = SimRunOptions::new(WorldChoice::Builtin(world.into()));
    options.duration = Duration::from_secs(seconds);
    options.seed = seed;
    options
}

/// Runs a configured run, naming it if it fails.
pub fn run_with(options: &SimRunOptions) -> SimRunResult {
    run_sim(options).unwrap_or_else(|error| panic!("{options:?}: {error}"))
}

/// Runs `minutes` simulated minutes in a built-in world with a seed.
pub fn run(world: &str, minutes: u64, seed: u64) -> SimRunResult {
    run_with(&options(world, minutes * 60, seed))
}

/// Writes a map_server world drawn by `carve` (rectangles of free space, in metres, in a
/// solid block `width_m` × `height_m` at 5 cm) into `dir`, and returns its YAML path.
pub fn write_world(
    dir: &Path,
    name: &str,
    width_m: f64,
    height_m: f64,
    free: &[[f64; 4]],
) -> PathBuf {
    const RESOLUTION_M: f64 = 0.05;
    let width = (width_m / RESOLUTION_M).round() as usize;
    let height = (height_m / RESOLUTION_M).round() as usize;
    let mut cells = vec![Cell::Occupied; width * height];
    for row in 0..height {
        for column in 0..width {
            let x_m = (column as f64 + 0.5) * RESOLUTION_M;
            let y_m = (row as f64 + 0.5) * RESOLUTION_M;
            if free
                .iter()
                .any(|[x0, y0, x1, y1]| x_m >= *x0 && x_m < *x1 && y_m >= *y0 && y_m < *y1)
            {
                cells[row * width + column] = Cell::Free;
            }
        }
    }
    let world = World::from_cells(
        name,
        RESOLUTION_M,
        Pose2D::identity(),
        width,
        height,
        cells,
        None,
    )
    .expect("a valid hand-drawn world");
    let path = dir.join(format!("{name}.yaml"));
    world.write_map_server(&path).expect("the world is written");
    path
}

/// A dead end: a room to the west, and a corridor 0.6 m wide (a hand's width more than
/// the robot) and 3.5 m long running east from it to a wall. The robot starts near the
/// end, facing the end wall.
pub fn dead_end(dir: &Path) -> (PathBuf, Pose2D) {
    let path = write_world(
        dir,
        "dead_end",
        9.0,
        5.0,
        &[[0.2, 0.2, 4.0, 4.8], [4.0, 2.2, 7.5, 2.8]],
    );
    (path, Pose2D::new(6.9, 2.5, 0.0))
}

/// The true path length between two sample times (seconds), summed over the samples.
pub fn path_length_between(result: &SimRunResult, from_s: f64, to_s: f64) -> f64 {
    result
        .trajectory
        .windows(2)
        .filter(|pair| pair[0].sim_seconds >= from_s && pair[1].sim_seconds <= to_s)
        .filter_map(|pair| Some(pair[0].truth?.distance_to(&pair[1].truth?)))
        .sum()
}
