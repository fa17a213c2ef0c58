//! People and doors in the simulator, end to end: a person crossing the floor the robot
//! wanders is avoided, and the run is the same without the sidecar file only where the
//! person never was.

use crate::support::{run_with, write_world};
use mage_app::{SimRunOptions, WorldChoice};
use mage_robot::Pose2D;
use std::time::Duration;

/// A 9 × 7 m hall, a person walking across its middle, north and south, at a slow walk.
const PERSON: &str = "people:\n  - path: [[4.5, 1.0], [4.5, 6.0]]\n    speed_m_per_s: 0.5\n";

fn hall(dir: &std::path::Path, with_person: bool) -> SimRunOptions {
    let world = write_world(dir, "hall", 9.0, 7.0, &[[0.3, 0.3, 8.7, 6.7]]);
    if with_person {
        std::fs::write(dir.join("hall.people.yaml"), PERSON).expect("the sidecar is written");
    }
    let mut options = SimRunOptions::new(WorldChoice::File(world));
    options.start = Some(Pose2D::new(2.0, 3.5, 0.0));
    options.duration = Duration::from_secs(10 * 60);
    options.seed = 4;
    options
}

#[test]
fn a_person_crossing_the_robots_floor_is_met_and_avoided() {
    let (with, without) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let crowded = run_with(&hall(with.path(), true));
    let empty = run_with(&hall(without.path(), false));
    let person = mage_sim::Actors::load(&with.path().join("hall.people.yaml")).unwrap();
    let body_radius_m = mage_robot::RobotProfile::magellan_pro().body_radius_m;
    // Where the person would have walked, had they been there: the robot alone runs
    // through them.
    let empty_gap = empty
        .trajectory
        .iter()
        .filter_map(|sample| {
            let truth = sample.truth?;
            let (x_m, y_m) = person.people[0].position_at(sample.sim_seconds);
            Some((truth.x_m - x_m).hypot(truth.y_m - y_m) - 0.25 - body_radius_m)
        })
        .fold(f64::INFINITY, f64::min);
    let crowded_gap = crowded.summary.closest_actor_m.expect("a person walked");
    println!(
        "closest: {crowded_gap:.2} m with the person, {empty_gap:.2} m through where they would be"
    );
    assert!(
        empty_gap < 0.0,
        "the robot crosses the person's line: {empty_gap}"
    );
    assert!(crowded_gap < 1.0, "the robot met the person: {crowded_gap}");
    assert!(crowded_gap > 0.0, "and never touched: {crowded_gap}");
    assert_eq!(empty.summary.closest_actor_m, None);
    assert_eq!(crowded.summary.contacts, Some(0), "{:?}", crowded.summary);
    assert_ne!(crowded.trajectory.len(), 0);
    assert_ne!(
        crowded.summary.distance_m, empty.summary.distance_m,
        "the person changed the run"
    );
}

#[test]
fn a_people_file_that_cannot_walk_is_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let mut options = hall(dir.path(), false);
    let bad = dir.path().join("bad.people.yaml");
    std::fs::write(&bad, "people:\n  - path: [[1, 1]]\n    speed_m_per_s: 0\n").unwrap();
    options.people = Some(bad);
    let error = mage_app::run_sim(&options).expect_err("a person who cannot walk");
    assert!(error.is_bad_input(), "{error}");
    assert!(error.to_string().contains("speed_m_per_s"), "{error}");
}
