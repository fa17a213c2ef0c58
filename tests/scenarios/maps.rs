//! The maps issue end to end: the evidence grid and the tight-string graph built while
//! exploring `hicks` with the true pose, their export loading back as a world, and
//! return-home over the graph.

use crate::support::{options, run_with};
use mage_app::{Localize, WorldChoice, output};
use mage_robot::Pose2D;

#[test]
fn thirty_minutes_with_the_true_pose_map_hicks_well() {
    let mut explore = options("hicks", 30 * 60, 1);
    explore.localize = Localize::Truth;
    let result = run_with(&explore);
    let map = result.summary.map.expect("the map schema ran");
    let topo = result.summary.topo.expect("the path schema ran");
    // Measured (seed 1): coverage 0.62, wall precision 0.82, recall 0.53, log loss 1.19
    // bits. Coverage is bounded by where the wander goes: in thirty minutes it never
    // enters the west and north rooms. The log loss above one bit is the 55° cone's
    // doing: its occupied arc claims cells beside the echo that later readings do not
    // all clear. The bars sit a little under the measurement, to catch a regression.
    assert!(map.coverage > 0.5, "coverage {map:?}");
    assert!(map.wall_precision > 0.6, "wall precision {map:?}");
    assert!(map.wall_recall > 0.5, "wall recall {map:?}");
    assert!(map.log_loss_bits < 1.5, "log loss {map:?}");
    assert!(topo.connected, "{topo:?}");
    assert!(topo.nodes >= 5, "{topo:?}");
    assert!(topo.edges >= topo.nodes - 1, "{topo:?}");

    // The same run with the paper's sonar model (measured: coverage 0.58, precision
    // 0.68, recall 0.52, log loss 1.27): the default is the better map.
    let mut paper = explore.clone();
    paper.grid.sonar = mage_grid::BeamModel::sonar_moravec();
    let moravec = run_with(&paper).summary.map.expect("the map schema ran");
    assert!(
        map.wall_precision > moravec.wall_precision + 0.05,
        "{map:?} against {moravec:?}"
    );
    assert!(
        map.log_loss_bits < moravec.log_loss_bits,
        "{map:?} against {moravec:?}"
    );
    assert!(
        map.coverage >= moravec.coverage,
        "{map:?} against {moravec:?}"
    );
}

#[test]
fn an_exported_map_loads_back_as_a_world_and_the_robot_runs_in_it() {
    let dir = tempfile::tempdir().unwrap();
    let mut explore = options("hicks", 8 * 60, 2);
    explore.localize = Localize::Truth;
    let result = run_with(&explore);
    output::write_run_dir(dir.path(), &result).expect("the run directory is written");
    for file in ["map.png", "map.yaml", "map.pgm", "topo.json", "topo.png"] {
        let written = dir.path().join(file);
        assert!(
            std::fs::metadata(&written).is_ok_and(|meta| meta.len() > 0),
            "{file} is missing or empty"
        );
    }
    let topo_json = std::fs::read_to_string(dir.path().join("topo.json")).unwrap();
    let reloaded = mage_topo::TopoMap::from_json(&topo_json).expect("topo.json loads back");
    assert_eq!(
        Some(reloaded.node_count()),
        result.summary.topo.map(|t| t.nodes)
    );

    // The built map as a world: the robot starts where it started, and wanders in it.
    let mut again = options("hicks", 3 * 60, 3);
    again.world = WorldChoice::File(dir.path().join("map.yaml"));
    again.start = Some(Pose2D::new(14.7, 7.2, std::f64::consts::PI));
    let rerun = run_with(&again);
    assert!(
        rerun.summary.distance_m.unwrap() > 5.0,
        "{:?}",
        rerun.summary
    );
    assert_eq!(rerun.summary.contacts.unwrap(), 0, "{:?}", rerun.summary);
}

#[test]
fn return_home_from_the_far_end_of_hicks_over_the_graph() {
    let mut mission = options("hicks", 40 * 60, 4);
    mission.localize = Localize::Truth;
    mission.mission = "explore:20m,return-home:15m,explore".into();
    let result = run_with(&mission);
    let explore_end_s = result.summary.mission[0].ended_s;
    let start = Pose2D::new(14.7, 7.2, 0.0);
    let farthest = result
        .trajectory
        .iter()
        .filter(|sample| sample.sim_seconds <= explore_end_s)
        .map(|sample| sample.truth.unwrap().distance_to(&start))
        .fold(0.0, f64::max);
    let at_turn = result
        .trajectory
        .iter()
        .find(|sample| sample.sim_seconds >= explore_end_s)
        .expect("a sample when return-home begins");
    assert!(
        farthest > 8.0,
        "the robot explored only {farthest:.1} m out"
    );
    assert!(
        at_turn.truth.unwrap().distance_to(&start) > 4.0,
        "return-home must start away from home, at {:?}",
        at_turn.truth
    );
    let home = result.summary.return_home.expect("a return-home phase");
    assert!(home.reached, "{home:?} {:?}", result.summary.mission);
    assert!(home.final_distance_m.unwrap() < 0.5, "{home:?}");
}
