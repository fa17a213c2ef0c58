//! The middle and top layers in whole runs: each schema runs at its period, the planner's
//! mission switches them, the boredom schema gets the robot out of a dead end, and the
//! goalpoint schema drives to goals, in open space and through a doorway.

use crate::support::{dead_end, options, path_length_between, run_with, write_world};
use mage_app::WorldChoice;
use mage_robot::Pose2D;

#[test]
fn over_ten_minutes_each_schema_runs_duration_over_period_times() {
    let result = run_with(&options("hicks", 600, 1));
    let schemas = &result.summary.schemas;
    assert_eq!(schemas["wander"].runs, 600, "{schemas:?}");
    assert_eq!(schemas["stalled"].runs, 300, "{schemas:?}");
    assert_eq!(
        schemas["goalpoint"].runs, 0,
        "off until a goal is set: {schemas:?}"
    );
    assert_eq!(schemas["wander"].period_ms, 1000);
    assert_eq!(schemas["stalled"].period_ms, 2000);
}

#[test]
fn a_table_rewritten_at_minute_five_changes_the_counts_from_then_on() {
    let mut halved = options("hicks", 600, 1);
    halved.mission = "explore:5m,survey:5m".into();
    let result = run_with(&halved);
    // Survey turns the motion schemas off at minute five.
    assert_eq!(result.summary.schemas["wander"].runs, 300);
    assert_eq!(result.summary.schemas["stalled"].runs, 150);

    let mut faster = options("hicks", 600, 1);
    faster.periods = Some("wander=500,stalled=0".into());
    let result = run_with(&faster);
    assert_eq!(result.summary.schemas["wander"].runs, 1200);
    assert_eq!(
        result.summary.schemas["stalled"].runs, 0,
        "a period of 0 stops it"
    );
}

#[test]
fn a_three_phase_mission_wanders_only_while_exploring() {
    let mut three = options("hicks", 300, 2);
    three.mission = "explore:2m,survey:1m,explore:2m".into();
    let result = run_with(&three);
    let phases = &result.summary.mission;
    let modes: Vec<&str> = phases.iter().map(|phase| phase.mode.as_str()).collect();
    assert_eq!(modes, ["explore", "survey", "explore"], "{phases:?}");
    assert_eq!((phases[1].started_s, phases[1].ended_s), (120.0, 180.0));
    assert!(
        phases
            .iter()
            .all(|phase| phase.outcome == "duration elapsed"),
        "{phases:?}"
    );
    assert_eq!(result.summary.schemas["wander"].runs, 240);
    // The robot sits still while surveying (after a moment to brake), and moves otherwise.
    assert!(path_length_between(&result, 122.0, 180.0) < 0.05);
    assert!(path_length_between(&result, 0.0, 120.0) > 5.0);
    assert!(path_length_between(&result, 180.0, 300.0) > 5.0);
}

/// mage's reactive layer adds one term to the paper's two lines, which turns the robot
/// away from a wall met head-on and so gets it out of most dead ends by itself (see
/// `mage_reactive`). With the paper's plain two lines the robot balances in a dead end,
/// its wander bias against the walls' repulsion (paper section 3.6.2), and only the
/// boredom schema gets it out.
#[test]
fn the_boredom_schema_gets_the_robot_out_of_a_dead_end() {
    let dir = tempfile::tempdir().unwrap();
    let (world, start) = dead_end(dir.path());
    let mut bored = options("hicks", 240, 1);
    bored.world = WorldChoice::File(world.clone());
    bored.start = Some(start);
    bored.reactive.front_rotate_rad_per_s = 0.0;
    let result = run_with(&bored);
    assert!(result.summary.stuck_escapes >= 1, "{:?}", result.summary);
    let left_the_corridor = result
        .trajectory
        .iter()
        .any(|sample| sample.truth.unwrap().x_m < 4.0);
    assert!(left_the_corridor, "the robot got back into the room");

    let mut not_bored = bored.clone();
    not_bored.periods = Some("stalled=0".into());
    let result = run_with(&not_bored);
    assert_eq!(result.summary.stuck_escapes, 0);
    let farthest_west = result
        .trajectory
        .iter()
        .map(|sample| sample.truth.unwrap().x_m)
        .fold(f64::INFINITY, f64::min);
    assert!(
        farthest_west > 5.5,
        "without boredom it stays stuck near the end: {farthest_west:.2}"
    );
}

#[test]
fn goalpoint_reaches_a_goal_in_open_space() {
    let dir = tempfile::tempdir().unwrap();
    let world = write_world(dir.path(), "open", 12.0, 12.0, &[[0.2, 0.2, 11.8, 11.8]]);
    let mut goto = options("hicks", 180, 1);
    goto.world = WorldChoice::File(world);
    goto.start = Some(Pose2D::new(3.0, 3.0, 0.0));
    goto.mission = "goto:8,7:2m,explore".into();
    let result = run_with(&goto);
    let phase = &result.summary.mission[0];
    assert_eq!(
        phase.outcome, "goal reached",
        "{:?}",
        result.summary.mission
    );
    let at_arrival = result
        .trajectory
        .iter()
        .find(|sample| sample.sim_seconds >= phase.ended_s)
        .expect("a sample after arrival");
    assert!(
        at_arrival
            .truth
            .unwrap()
            .distance_to(&Pose2D::new(8.0, 7.0, 0.0))
            < 1.0
    );
}

#[test]
fn goalpoint_drives_through_a_doorway_of_hicks() {
    // From the hallway, facing the north room, to its middle through its door.
    let mut goto = options("hicks", 180, 1);
    goto.start = Some(Pose2D::new(10.6, 4.2, std::f64::consts::FRAC_PI_2));
    goto.mission = "goto:10.6,7.2:2m,explore".into();
    let result = run_with(&goto);
    let phase = &result.summary.mission[0];
    assert_eq!(
        phase.outcome, "goal reached",
        "{:?}",
        result.summary.mission
    );
    assert_eq!(result.summary.contacts.unwrap(), 0);
}
