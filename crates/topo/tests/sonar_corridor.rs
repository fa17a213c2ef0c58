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
            max_width_m: 12.0,
            max_height_m: 12.0,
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

/// The same L, mapped and laid by the map and path schemas as the scheduler runs them at
/// the paper's periods (300 ms and 1000 ms), under paused time, while a stand-in driver
/// publishes odometry and the sonar ring every 100 ms.
#[tokio::test(start_paused = true)]
async fn the_map_and_path_schemas_lay_the_corner_node_under_the_scheduler() {
    use mage_grid::{MapSchema, MapStats};
    use mage_robot::{Odometry, RangeReading, RobotState, RunClock, Velocity2D};
    use mage_schema::{
        GoalRequest, PeriodTable, Scheduler, SchedulerConfig, SchedulerLinks, Schema, names,
    };
    use mage_topo::{PathSchema, PathStats};
    use tokio::sync::watch;
    use tokio_util::sync::CancellationToken;

    let profile = RobotProfile::magellan_pro();
    let config = GridConfig {
        max_width_m: 12.0,
        max_height_m: 12.0,
        ..GridConfig::default()
    };
    let schemas: Vec<Box<dyn Schema>> = vec![
        Box::new(MapSchema::new(profile.clone(), config).expect("valid")),
        Box::new(PathSchema::new(TopoConfig::default()).expect("valid")),
    ];
    let clock = RunClock::start();
    let (state_tx, state) = watch::channel(RobotState::for_profile(&profile));
    let (_periods_tx, periods) =
        watch::channel(PeriodTable::paper_default().restricted_to(&[names::MAP, names::PATH]));
    let (_goals_tx, goals) = watch::channel(GoalRequest::default());
    let (bias, _bias_rx) = watch::channel(None);
    let links = SchedulerLinks {
        state,
        periods,
        goals,
        bias,
        clock,
    };
    let scheduler = Scheduler::new(schemas, SchedulerConfig::default(), links).expect("distinct");
    let shutdown = CancellationToken::new();
    let task = tokio::spawn(scheduler.run(shutdown.clone()));

    // 0.5 m/s east to the corner, then north: 5 cm every 100 ms.
    let mut poses: Vec<Pose2D> = (0..=80)
        .map(|k| Pose2D::new(0.05 * f64::from(k), 0.0, 0.0))
        .collect();
    poses.extend(
        (1..=80).map(|k| Pose2D::new(4.0, 0.05 * f64::from(k), std::f64::consts::FRAC_PI_2)),
    );
    for robot in &poses {
        let now = clock.now();
        state_tx.send_modify(|state| {
            state.odometry = Some(Odometry {
                pose_in_odom: *robot,
                velocity: Velocity2D::zero(),
                distance_travelled_m: 0.0,
                stamp: now,
            });
            for (index, transducer) in profile.sonar.iter().enumerate() {
                let sensor = robot.compose(&transducer.as_pose());
                state.set_sonar(RangeReading {
                    index,
                    range_m: sonar_range(&sensor, profile.sonar_spec.cone_rad),
                    stamp: now,
                });
            }
        });
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    }
    shutdown.cancel();
    let report = task.await.expect("the scheduler never panics");

    // 16.1 s of driving: map runs at 0, 0.3, ..., 15.9 s; path at 0, 1, ..., 16 s.
    assert!(
        report.stats.run_count(names::MAP) >= 53,
        "{:?}",
        report.stats
    );
    assert!(
        report.stats.run_count(names::PATH) >= 16,
        "{:?}",
        report.stats
    );
    let products = &report.blackboard.products;
    let map_stats = *products.get::<MapStats>().expect("map stats");
    // The state holds only the latest ring, and a new one comes between any two map
    // runs: each run enters exactly one ring of 16 readings (accepted or discarded).
    let map_runs = report.stats.run_count(names::MAP);
    assert_eq!(map_stats.runs, map_runs);
    assert_eq!(
        map_stats.readings_entered + map_stats.readings_discarded,
        16 * map_runs,
        "{map_stats:?}"
    );
    assert!(map_stats.readings_entered > 500, "{map_stats:?}");
    let path_stats = *products.get::<PathStats>().expect("path stats");
    assert!(path_stats.nodes_inserted >= 1, "{path_stats:?}");
    let map = products
        .get::<TopoMap>()
        .expect("the path schema keeps its map");
    let nodes: Vec<(f64, f64)> = map.graph().node_weights().map(|n| n.position()).collect();
    assert!(
        nodes.iter().any(|(x, y)| (x - 4.0).hypot(*y) < 0.8),
        "no node near the corner (4, 0): {nodes:?}"
    );
    let first = map.nearest_node((0.0, 0.0)).expect("finite");
    let last = map.nearest_node((4.0, 4.0)).expect("finite");
    assert!(map.plan(first, last).is_some(), "the two ends are linked");
    assert!(products.get::<EvidenceGrid>().is_some());
}
