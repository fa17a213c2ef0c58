//! End to end: a simulated robot maps an L-shaped corridor with its sonar ring, and the
//! tight string laid over that sonar map (not a hand-drawn one) bends at the corner.

use mage_grid::{EvidenceGrid, GridConfig};
use mage_robot::{Pose2D, RobotProfile};
use mage_topo::{TopoConfig, TopoMap};

/// Free space: an east arm from (−0.6, −0.6) to (4.6, 0.6) and a north arm from
/// (3.4, −0.6) to (4.6, 4.6); a 1.2 m wide L.
fn free(x: f64, y: f64) -> bool {
    let east = (-0.6..=4.6).contains(&x) && (-0.6..=0.6).contains(&y);
    let north = (3.4..=4.6).contains(&x) && (-0.6..=4.6).contains(&y);
    east || north
}

/// The nearest echo across the cone: rays marched in 1 cm steps until they leave free
/// space; `None` past the sonar's 5 m.
fn sonar_range(sensor: &Pose2D, cone_rad: f64) -> Option<f64> {
    let nearest = (0..9)
        .filter_map(|k| {
            let angle = sensor.theta_rad - cone_rad / 2.0 + cone_rad * f64::from(k) / 8.0;
            (1..=500)
                .map(|step| f64::from(step) * 0.01)
                .find(|distance| {
                    !free(
                        sensor.x_m + distance * angle.cos(),
                        sensor.y_m + distance * angle.sin(),
                    )
                })
        })
        .fold(f64::INFINITY, f64::min);
    nearest.is_finite().then_some(nearest)
}

#[test]
fn a_sonar_map_of_an_l_corridor_gets_a_node_at_the_corner() {
    let profile = RobotProfile::magellan_pro();
    let start = Pose2D::new(0.0, 0.0, 0.0);
    let mut grid = EvidenceGrid::new(
        &GridConfig {
            width_m: 12.0,
            height_m: 12.0,
            ..GridConfig::default()
        },
        &start,
    )
    .expect("valid");
    let mut map = TopoMap::new((0.0, 0.0), TopoConfig::default()).expect("valid");
    let mut poses: Vec<Pose2D> = (0..=40)
        .map(|k| Pose2D::new(0.1 * f64::from(k), 0.0, 0.0))
        .collect();
    poses.extend(
        (1..=40).map(|k| Pose2D::new(4.0, 0.1 * f64::from(k), std::f64::consts::FRAC_PI_2)),
    );
    for robot in &poses {
        for transducer in &profile.sonar {
            let sensor = robot.compose(&transducer.as_pose());
            let range = sonar_range(&sensor, profile.sonar_spec.cone_rad);
            grid.enter_sonar(robot, transducer, range)
                .expect("finite pose");
        }
        grid.enter_footprint(robot, profile.body_radius_m);
        map.update((robot.x_m, robot.y_m), &grid);
    }
    let nodes: Vec<(f64, f64)> = map.graph().node_weights().map(|n| n.position()).collect();
    eprintln!("nodes {nodes:?}, {} edges", map.edge_count());
    assert!(
        (2..=4).contains(&nodes.len()),
        "the string should bend once or twice, not {nodes:?}"
    );
    assert!(
        nodes.iter().any(|(x, y)| (x - 4.0).hypot(*y) < 0.8),
        "no node near the corner (4, 0): {nodes:?}"
    );
    let first = map.nearest_node((0.0, 0.0)).expect("finite");
    let last = map.nearest_node((4.0, 4.0)).expect("finite");
    assert!(map.plan(first, last).is_some(), "the two ends are linked");
}
