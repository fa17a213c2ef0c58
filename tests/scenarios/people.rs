//! People and doors in the simulator, end to end: a person crossing the floor the robot
//! wanders is met and avoided; a door closed mid-run across the only route to a goal holds
//! the robot back, without a contact, until it opens and the blocked edge is tried again.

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

/// Two 4 m rooms joined by a doorway a metre wide in the wall between them (x 4.0–4.2 m,
/// y 1.5–2.5 m), where a door may stand.
fn two_rooms(dir: &std::path::Path) -> std::path::PathBuf {
    write_world(
        dir,
        "rooms",
        8.4,
        4.4,
        &[
            [0.2, 0.2, 4.0, 4.2],
            [4.2, 0.2, 8.2, 4.2],
            [4.0, 1.5, 4.2, 2.5],
        ],
    )
}

#[test]
fn a_door_closed_mid_run_blocks_the_route_through_it_until_it_opens() {
    let dir = tempfile::tempdir().unwrap();
    let world = two_rooms(dir.path());
    // A map of both rooms, made with the door open.
    let mut first = SimRunOptions::new(WorldChoice::File(world.clone()));
    // Started in the doorway, so that the string runs through it.
    first.start = Some(Pose2D::new(4.1, 2.0, 0.0));
    first.duration = Duration::from_secs(12 * 60);
    first.seed = 2;
    first.localize = mage_app::Localize::Truth;
    let built = run_with(&first);
    let saved = dir.path().join("map");
    mage_app::output::write_run_dir(&saved, &built).expect("the run directory is written");
    let topo = built.topo.as_ref().expect("the path schema ran");
    let far = topo.nearest_node((6.5, 2.0)).expect("a node");
    let place = topo.node(far).expect("there").position();
    assert!(
        place.0 > 4.5,
        "the first run mapped the east room: {place:?}"
    );
    mage_app::prior::name_place(&saved, far.index(), "east").expect("named");

    let go_east = |door: Option<&str>| {
        let run_dir = tempfile::tempdir().unwrap();
        let mut run = SimRunOptions::new(WorldChoice::File(world.clone()));
        run.start = Some(Pose2D::new(2.0, 2.0, 0.0));
        run.duration = Duration::from_secs(10 * 60);
        run.seed = 3;
        run.localize = mage_app::Localize::Truth;
        run.map_in = Some(saved.clone());
        run.mission = "goto:place:east:8m".into();
        if let Some(door) = door {
            let path = run_dir.path().join("door.yaml");
            std::fs::write(&path, door).expect("the door is written");
            run.people = Some(path);
        }
        run_with(&run)
    };
    let open = go_east(None);
    // Closed three seconds in, as the robot sets off towards it, and open again at three
    // minutes.
    let closed = go_east(Some(
        "doors:\n  - from: [4.1, 1.5]\n    to: [4.1, 2.5]\n    thickness_m: 0.2\n    closed: [[3, 180]]\n",
    ));
    let (open_phase, closed_phase) = (&open.summary.mission[0], &closed.summary.mission[0]);
    println!("open: {open_phase:?}\nclosed: {closed_phase:?}");
    assert_eq!(open_phase.outcome, "goal reached", "{open_phase:?}");
    assert!(open_phase.ended_s < 180.0, "{open_phase:?}");
    assert_eq!(closed_phase.outcome, "goal reached", "{closed_phase:?}");
    assert!(
        closed_phase.ended_s > 180.0,
        "not through the door before it opened: {closed_phase:?}"
    );
    assert_eq!(closed.summary.contacts, Some(0), "{:?}", closed.summary);
}
