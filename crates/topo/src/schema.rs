//! The path-laying schema of the middle layer (paper 3.6.1): at its period (1000 ms in
//! the paper's table) it drags the tight string of the [`TopoMap`] kept in the
//! blackboard's products to the pose estimate, over the evidence grid the map schema
//! keeps there.

use crate::map::{EdgeRetry, TopoConfig, TopoError, TopoMap, TopoUpdate};
use crate::route::{self, Route, RouteConfig, RouteEvent};
use mage_grid::EvidenceGrid;
use mage_schema::{Schema, SchemaContext, names};

/// What the path schema has done so far, kept next to the map in the blackboard's
/// products (`products.get::<PathStats>()`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct PathStats {
    pub runs: u64,
    /// Runs that did nothing: no odometry yet, or no evidence grid yet.
    pub runs_skipped: u64,
    pub nodes_inserted: u64,
    pub rebased: u64,
    /// Goals routed over the map, legs found blocked (and planned around), and goals
    /// found unreachable.
    pub routes_planned: u64,
    pub replans: u64,
    pub unreachable: u64,
    /// Blocked edges opened again: their wait over, or seen clear on the map again.
    pub edges_retried: u64,
    pub edges_cleared: u64,
}

/// Lays the topological map as the robot explores.
///
/// The map is created with one node at the start pose (the translation of the
/// blackboard's `map_from_odom`, where odometry began) on the first run that finds an
/// evidence grid, and kept in [`mage_schema::Products`] across a stop and a restart.
#[derive(Debug, Clone, Copy, Default)]
pub struct PathSchema {
    config: TopoConfig,
    route: RouteConfig,
    retry: EdgeRetry,
}

impl PathSchema {
    /// # Errors
    /// A configuration [`TopoMap::new`] refuses (checked now, so the schema never fails
    /// at run time for it).
    pub fn new(config: TopoConfig) -> Result<Self, TopoError> {
        TopoMap::new((0.0, 0.0), config)?;
        Ok(Self {
            config,
            route: RouteConfig::default(),
            retry: EdgeRetry::default(),
        })
    }

    #[must_use]
    pub fn config(&self) -> &TopoConfig {
        &self.config
    }

    /// The same schema with another rule for blocked legs.
    #[must_use]
    pub fn with_route_config(self, route: RouteConfig) -> Self {
        Self { route, ..self }
    }

    /// The same schema with another rule for trying blocked edges again.
    #[must_use]
    pub fn with_edge_retry(self, retry: EdgeRetry) -> Self {
        Self { retry, ..self }
    }
}

impl Schema for PathSchema {
    fn name(&self) -> &'static str {
        names::PATH
    }

    fn run(&mut self, context: &mut SchemaContext<'_>) {
        let pose = context.blackboard.pose_estimate(context.state);
        let start = context.blackboard.map_from_odom;
        let products = &mut context.blackboard.products;
        let mut stats = products.get::<PathStats>().copied().unwrap_or_default();
        stats.runs += 1;
        // The grid is taken out for the update, because the map and the grid are both
        // in the products and the update needs the one mutably and the other not.
        let grid = products.remove::<EvidenceGrid>();
        match (pose, grid) {
            (Some(pose), Some(grid)) => {
                if products.get::<TopoMap>().is_none() {
                    match TopoMap::new((start.x_m, start.y_m), self.config) {
                        Ok(map) => {
                            products.insert(map);
                        }
                        Err(error) => {
                            tracing::error!(%error, ?start,
                                "path schema: no topological map can start at the start pose");
                        }
                    }
                }
                let mut following = products.remove::<Route>().unwrap_or_default();
                if let Some(map) = products.get_mut::<TopoMap>() {
                    match map.update((pose.x_m, pose.y_m), &grid) {
                        TopoUpdate::Inserted { .. } => stats.nodes_inserted += 1,
                        TopoUpdate::Rebased { .. } => stats.rebased += 1,
                        TopoUpdate::Clear | TopoUpdate::Ignored => {}
                    }
                    let reopened =
                        map.review_blocked_edges(context.now.as_secs_f64(), &grid, &self.retry);
                    stats.edges_retried += reopened.retried as u64;
                    stats.edges_cleared += reopened.cleared as u64;
                    match route::step(
                        &mut context.blackboard.goal,
                        &mut following,
                        map,
                        &pose,
                        &grid,
                        &self.route,
                        context.now,
                    ) {
                        RouteEvent::Planned => stats.routes_planned += 1,
                        RouteEvent::Replanned => stats.replans += 1,
                        RouteEvent::Unreachable => stats.unreachable += 1,
                        RouteEvent::None => {}
                    }
                }
                products.insert(following);
                products.insert(grid);
            }
            (_, grid) => {
                stats.runs_skipped += 1;
                if let Some(grid) = grid {
                    products.insert(grid);
                }
            }
        }
        products.insert(stats);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::tests::l_corridor;
    use mage_robot::{Odometry, Pose2D, RobotState, Velocity2D};
    use mage_schema::Blackboard;
    use std::time::Duration;

    fn run_at(
        schema: &mut PathSchema,
        now_ms: u64,
        state: &RobotState,
        blackboard: &mut Blackboard,
    ) {
        let mut bias = None;
        let mut context = SchemaContext::new(
            Duration::from_millis(now_ms),
            1000,
            state,
            blackboard,
            &mut bias,
        );
        schema.run(&mut context);
        assert_eq!(bias, None, "the path schema never drives");
    }

    fn at(x_m: f64, y_m: f64) -> Option<Odometry> {
        Some(Odometry {
            pose_in_odom: Pose2D::new(x_m, y_m, 0.0),
            velocity: Velocity2D::zero(),
            distance_travelled_m: 0.0,
            stamp: Duration::ZERO,
        })
    }

    #[test]
    fn going_round_the_corner_of_an_l_inserts_a_node_at_the_corner() {
        let mut schema = PathSchema::default();
        assert_eq!(schema.name(), "path");
        let mut blackboard = Blackboard::new(Pose2D::identity());
        blackboard.products.insert(l_corridor());
        let mut state = RobotState::default();
        let mut now_ms = 0;
        // East along the first arm to the corner at (4, 0), then north up the second,
        // 0.2 m a run.
        let route = (0..=20)
            .map(|k| (0.2 * f64::from(k), 0.0))
            .chain((1..=19).map(|k| (4.0, 0.2 * f64::from(k))));
        for (x_m, y_m) in route {
            state.odometry = at(x_m, y_m);
            run_at(&mut schema, now_ms, &state, &mut blackboard);
            now_ms += 1000;
            let map = blackboard.products.get::<TopoMap>().expect("created");
            if y_m == 0.0 {
                assert_eq!(map.node_count(), 1, "no node on the straight at x = {x_m}");
            }
        }
        let map = blackboard.products.get::<TopoMap>().expect("created");
        assert_eq!(map.node_count(), 2, "{:?}", map.graph());
        let start = map.nearest_node((0.0, 0.0)).and_then(|node| map.node(node));
        assert_eq!(start.map(|node| node.position()), Some((0.0, 0.0)));
        let corner = map.node(map.base()).expect("base");
        assert!(
            (corner.x_m - 4.0).abs() < 0.3 && corner.y_m.abs() < 0.5,
            "node at {corner:?}, not at the corner"
        );
        let stats = *blackboard.products.get::<PathStats>().expect("kept");
        assert_eq!(stats.runs, 40);
        assert_eq!(stats.nodes_inserted, 1);
        assert_eq!(stats.runs_skipped, 0);
        assert!(
            blackboard.products.get::<EvidenceGrid>().is_some(),
            "the grid is put back"
        );
    }

    #[test]
    fn without_a_grid_or_odometry_the_schema_waits_quietly() {
        let mut schema = PathSchema::default();
        let mut blackboard = Blackboard::new(Pose2D::new(1.0, 0.0, 0.0));
        let mut state = RobotState {
            odometry: at(0.5, 0.0),
            ..RobotState::default()
        };
        run_at(&mut schema, 0, &state, &mut blackboard);
        assert!(blackboard.products.get::<TopoMap>().is_none());
        blackboard.products.insert(l_corridor());
        state.odometry = None;
        run_at(&mut schema, 1000, &state, &mut blackboard);
        assert!(blackboard.products.get::<TopoMap>().is_none());
        assert!(blackboard.products.get::<EvidenceGrid>().is_some());
        assert_eq!(
            blackboard
                .products
                .get::<PathStats>()
                .map(|s| s.runs_skipped),
            Some(2)
        );
        // Both there: the map starts at the start pose, not where the robot is now
        // (half a metre on, in view of it).
        state.odometry = at(0.5, 0.0);
        run_at(&mut schema, 2000, &state, &mut blackboard);
        let map = blackboard.products.get::<TopoMap>().expect("created");
        assert_eq!(
            map.node(map.base()).map(|node| node.position()),
            Some((1.0, 0.0))
        );
    }

    #[test]
    fn a_bad_configuration_is_refused_up_front() {
        let config = TopoConfig {
            corridor_width_m: -1.0,
            ..TopoConfig::default()
        };
        assert!(PathSchema::new(config).is_err());
        assert!(PathSchema::new(TopoConfig::default()).is_ok());
    }
}
