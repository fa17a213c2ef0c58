//! The maps at building scale (the building-scale maps issue): a grid that grows along an
//! 80 m corridor, and frontier exploration of a room, in floor plans made for the purpose.

use crate::support::{options, run_with, write_world};
use mage_app::{Localize, WorldChoice, output};
use mage_grid::{RosMap, Trinary};
use mage_robot::Pose2D;

#[test]
fn along_an_80_m_corridor_the_grid_grows_and_its_export_covers_the_whole_path() {
    let dir = tempfile::tempdir().unwrap();
    // 80 m long and 2 m wide, started at the west end facing east: far past the 15 m a
    // grid of fixed 30 m extent reached.
    let world = write_world(
        dir.path(),
        "corridor80",
        80.0,
        3.0,
        &[[0.2, 0.5, 79.8, 2.5]],
    );
    let mut run = options("corridor80", 10 * 60, 1);
    run.world = WorldChoice::File(world);
    run.start = Some(Pose2D::new(1.0, 1.5, 0.0));
    run.localize = Localize::Truth;
    let result = run_with(&run);
    let farthest_x_m = result
        .trajectory
        .iter()
        .filter_map(|sample| sample.truth.map(|truth| truth.x_m))
        .fold(f64::MIN, f64::max);
    // Measured (seed 1): the wander reaches x = 79.1 m in ten minutes, the grid 86.4 m
    // wide in 77 tiles.
    assert!(farthest_x_m > 40.0, "the robot got to x = {farthest_x_m}");
    let grid = result.summary.grid.expect("the map schema ran");
    assert_eq!(grid.cells_off_lattice, 0, "nothing dropped: {grid:?}");
    assert!(grid.extent_m[0] > farthest_x_m, "{grid:?}");
    assert!(grid.bytes_per_m2_seen < 2000.0, "{grid:?}");

    let out = dir.path().join("run");
    output::write_run_dir(&out, &result).expect("the run directory is written");
    let map = RosMap::read(&out.join("map.yaml")).expect("the exported map loads");
    let (mut inside, mut free) = (0_usize, 0_usize);
    for truth in result.trajectory.iter().filter_map(|sample| sample.truth) {
        match map.trinary_at(truth.x_m, truth.y_m) {
            Some(cell) => {
                inside += 1;
                free += usize::from(cell == Trinary::Free);
            }
            None => panic!("the path at {truth:?} is off the exported map"),
        }
    }
    assert!(inside > 500, "{inside} samples");
    assert!(
        free as f64 >= 0.99 * inside as f64,
        "the robot's own path reads free: {free} of {inside}"
    );
}

#[test]
fn frontier_exploration_of_a_closed_room_ends_explored() {
    let dir = tempfile::tempdir().unwrap();
    let world = write_world(dir.path(), "box", 5.0, 4.0, &[[0.2, 0.2, 4.8, 3.8]]);
    let mut run = options("box", 12 * 60, 2);
    run.world = WorldChoice::File(world);
    run.start = Some(Pose2D::new(1.0, 1.0, 0.0));
    run.localize = Localize::Truth;
    run.mission = "frontier".into();
    let result = run_with(&run);
    let phase = &result.summary.mission[0];
    // Measured (seeds 1–3): explored after 500, 553 and 491 s, coverage 0.85, 0.88, 0.86.
    assert_eq!(phase.outcome, "explored", "{phase:?}");
    assert!(phase.ended_s < 11.0 * 60.0, "{phase:?}");
    let map = result.summary.map.expect("the map schema ran");
    assert!(map.coverage > 0.8, "{map:?}");
    assert_eq!(result.summary.contacts, Some(0));
}

#[test]
fn a_map_saved_loads_into_a_new_run_that_drives_to_a_named_place_on_it() {
    let dir = tempfile::tempdir().unwrap();
    let mut first = options("hicks", 8 * 60, 2);
    first.localize = Localize::Truth;
    let built = run_with(&first);
    let saved = dir.path().join("first");
    output::write_run_dir(&saved, &built).expect("the run directory is written");
    assert!(saved.join("rings.json").exists(), "the rings are saved too");
    // Name the node nearest the west door, as a user would after looking at topo.png.
    let topo = built.topo.as_ref().expect("the path schema ran");
    let door = (3.5, 4.45);
    let node = topo.nearest_node(door).expect("a node");
    let place = topo.node(node).expect("there").position();
    assert!(
        (place.0 - door.0).hypot(place.1 - door.1) < 2.0,
        "seed 2 wanders west: {place:?}"
    );
    mage_app::prior::name_place(&saved, node.index(), "west-door").expect("named");

    // A new run from the start, on the saved map: to the named place, 10 m away.
    let mut second = options("hicks", 6 * 60, 3);
    second.localize = Localize::Truth;
    second.map_in = Some(saved.clone());
    second.mission = "goto:place:west-door:5m".into();
    let result = run_with(&second);
    let phase = &result.summary.mission[0];
    assert_eq!(phase.outcome, "goal reached", "{phase:?}");
    let end = result
        .trajectory
        .iter()
        .rev()
        .filter(|sample| sample.sim_seconds <= phase.ended_s)
        .find_map(|sample| sample.truth)
        .expect("a true pose");
    assert!(
        (end.x_m - place.0).hypot(end.y_m - place.1) < 0.8,
        "arrived at {end:?}, the place is {place:?}"
    );
    // The same node without the saved map does not exist yet: the map is what got it
    // there.
    let mut without = options("hicks", 60, 3);
    without.localize = Localize::Truth;
    without.mission = format!("goto:node:{}:30s", node.index());
    let baseline = run_with(&without);
    assert_eq!(baseline.summary.mission[0].outcome, "unreachable");
}
