//! Goals over the map: the path schema turns a goal the planner asked to be routed over
//! the topological map (a point, a node, or home) into waypoints, the node positions of
//! the Dijkstra path, for the goalpoint schema to follow; and it plans again when a leg
//! turns out blocked (a door closed since the string was laid through it).

use crate::map::{CorridorQuery, TopoMap};
use mage_robot::{Pose2D, Stamp};
use mage_schema::{Goal, GoalStatus, RouteRequest, Waypoint};
use petgraph::graph::NodeIndex;
use std::collections::VecDeque;
use std::time::Duration;

/// When a leg counts as blocked.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RouteConfig {
    /// A leg on which the robot has not come this much closer to the leg's end ...
    pub progress_m: f64,
    /// ... for this long is blocked (the reactive layer cannot get through).
    pub stall_timeout: Duration,
}

impl Default for RouteConfig {
    fn default() -> Self {
        Self {
            progress_m: 0.25,
            stall_timeout: Duration::from_secs(30),
        }
    }
}

/// The route being followed, kept in the blackboard's products next to the map.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Route {
    /// The goal this route serves.
    pub goal_id: u64,
    /// The nodes of the path, in order; the goal's waypoints are their positions, then
    /// the destination for a point goal.
    pub nodes: Vec<NodeIndex>,
    /// The point goal's destination beyond the last node (`None` for a node goal).
    pub destination: Option<(f64, f64)>,
    /// How many times a blocked leg made the route be planned again.
    pub replans: u64,
    /// The closest the robot has come to the current leg's end, and since when.
    best_distance_m: f64,
    best_since: Stamp,
    /// The number of waypoints left when the leg began.
    leg_waypoints_left: usize,
}

/// What a routing step did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RouteEvent {
    /// Nothing to route (no goal over the map, or it is followed as planned).
    None,
    /// A route was planned for a new goal.
    Planned,
    /// A leg was blocked: the edge is marked and the route planned again.
    Replanned,
    /// No route exists: the goal is marked unreachable.
    Unreachable,
}

/// The node to start a plan from: the nearest node with a clear corridor to the robot
/// (the base node usually is one), else the nearest node at all.
fn start_node(map: &TopoMap, robot: (f64, f64), grid: &impl CorridorQuery) -> Option<NodeIndex> {
    let width_m = map.config().corridor_width_m;
    let mut nodes: Vec<NodeIndex> = map.graph().node_indices().collect();
    nodes.sort_by(|a, b| {
        distance(map.graph()[*a].position(), robot)
            .total_cmp(&distance(map.graph()[*b].position(), robot))
    });
    nodes
        .iter()
        .copied()
        .find(|node| grid.is_clear_corridor(robot, map.graph()[*node].position(), width_m))
        .or_else(|| nodes.first().copied())
}

fn distance(a: (f64, f64), b: (f64, f64)) -> f64 {
    (a.0 - b.0).hypot(a.1 - b.1)
}

/// Plans `goal` over `map` from `robot`, writing its waypoints. False if no path exists.
fn plan(
    goal: &mut Goal,
    route: &mut Route,
    map: &TopoMap,
    robot: (f64, f64),
    grid: &impl CorridorQuery,
) -> bool {
    let destination_node = match (goal.route, route.destination) {
        (RouteRequest::Node(node), _) => {
            let node = NodeIndex::new(node);
            if map.node(node).is_none() {
                return false;
            }
            Some(node)
        }
        (_, Some(destination)) => map.nearest_node(destination),
        _ => None,
    };
    let (Some(from), Some(to)) = (start_node(map, robot, grid), destination_node) else {
        return false;
    };
    let Some(nodes) = map.plan(from, to) else {
        return false;
    };
    let mut waypoints: VecDeque<Waypoint> = nodes
        .iter()
        .filter_map(|node| map.node(*node))
        .map(|node| Waypoint::new(node.x_m, node.y_m))
        .collect();
    if let Some((x_m, y_m)) = route.destination {
        waypoints.push_back(Waypoint::new(x_m, y_m));
    }
    route.nodes = nodes;
    goal.waypoints = waypoints;
    goal.planned = true;
    route.leg_waypoints_left = usize::MAX;
    true
}

/// One routing step at `now`, with the robot at `pose`: plans a new goal over the map,
/// watches the progress along the current leg, and on a blocked leg marks the edge and
/// plans again.
pub fn step(
    goal: &mut Goal,
    route: &mut Route,
    map: &mut TopoMap,
    pose: &Pose2D,
    grid: &impl CorridorQuery,
    config: &RouteConfig,
    now: Stamp,
) -> RouteEvent {
    if goal.route == RouteRequest::Direct || goal.status != GoalStatus::Active {
        return RouteEvent::None;
    }
    if goal.route == RouteRequest::Frontier {
        // The frontier schema routes its goals itself, through the free space it searched.
        return RouteEvent::None;
    }
    let robot = (pose.x_m, pose.y_m);
    if route.goal_id != goal.id {
        *route = Route {
            goal_id: goal.id,
            destination: match goal.route {
                RouteRequest::Node(_) => None,
                _ => goal.waypoints.back().map(|point| (point.x_m, point.y_m)),
            },
            ..Route::default()
        };
        if plan(goal, route, map, robot, grid) {
            tracing::info!(goal = goal.id, nodes = ?route.nodes, "route planned over the map");
            return RouteEvent::Planned;
        }
        if route.destination.is_some() {
            // No graph path (the graph is a single node, say): drive straight.
            goal.planned = true;
            return RouteEvent::Planned;
        }
        return unreachable(goal);
    }
    let Some(target) = goal.current().copied() else {
        return RouteEvent::None;
    };
    let to_target = distance(robot, (target.x_m, target.y_m));
    if goal.waypoints.len() != route.leg_waypoints_left {
        route.leg_waypoints_left = goal.waypoints.len();
        route.best_distance_m = to_target;
        route.best_since = now;
        return RouteEvent::None;
    }
    if to_target < route.best_distance_m - config.progress_m {
        route.best_distance_m = to_target;
        route.best_since = now;
        return RouteEvent::None;
    }
    if now.saturating_sub(route.best_since) < config.stall_timeout {
        return RouteEvent::None;
    }
    // The leg is blocked. Its end is node `index` of the route; its start the node
    // before (or, for the first leg, the node nearest the robot).
    let index = route
        .nodes
        .len()
        .saturating_sub(goal.waypoints.len() - usize::from(route.destination.is_some()));
    let leg_end = route.nodes.get(index).copied();
    let leg_start = index
        .checked_sub(1)
        .and_then(|before| route.nodes.get(before).copied())
        .or_else(|| map.nearest_node(robot));
    match (leg_start, leg_end) {
        (Some(a), Some(b)) if a != b && map.block_edge(a, b, now.as_secs_f64()) => {
            tracing::warn!(
                goal = goal.id,
                from = a.index(),
                to = b.index(),
                "a leg of the route is blocked: planning again without it"
            );
            route.replans += 1;
            if plan(goal, route, map, robot, grid) {
                RouteEvent::Replanned
            } else {
                unreachable(goal)
            }
        }
        _ => {
            // The last leg off the graph, or a leg with no edge to block: keep trying,
            // from where the robot is now.
            route.best_distance_m = to_target;
            route.best_since = now;
            RouteEvent::None
        }
    }
}

fn unreachable(goal: &mut Goal) -> RouteEvent {
    tracing::warn!(goal = goal.id, "no route over the map to the goal");
    goal.waypoints.clear();
    goal.planned = true;
    goal.status = GoalStatus::Unreachable;
    RouteEvent::Unreachable
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::TopoConfig;
    use mage_schema::GoalRequest;

    struct Open;
    impl CorridorQuery for Open {
        fn is_clear_corridor(&self, _from: (f64, f64), _to: (f64, f64), _width_m: f64) -> bool {
            true
        }
    }

    /// A square of four nodes, 0 (0,0), 1 (4,0), 2 (4,4), 3 (0,4), with its four sides,
    /// and a long detour node 4 (10, 2) linked to 1 and 2.
    fn square() -> TopoMap {
        let mut map = TopoMap::new((0.0, 0.0), TopoConfig::default()).expect("valid");
        let nodes: Vec<NodeIndex> = [(4.0, 0.0), (4.0, 4.0), (0.0, 4.0), (10.0, 2.0)]
            .into_iter()
            .map(|point| map.add_node(point).expect("finite"))
            .collect();
        let origin = NodeIndex::new(0);
        for (a, b) in [
            (origin, nodes[0]),
            (nodes[0], nodes[1]),
            (nodes[1], nodes[2]),
            (nodes[2], origin),
            (nodes[0], nodes[3]),
            (nodes[3], nodes[1]),
        ] {
            assert!(map.add_edge(a, b));
        }
        map
    }

    fn goal(route: RouteRequest, waypoints: Vec<Waypoint>) -> Goal {
        Goal::from_request(&GoalRequest {
            id: 7,
            waypoints,
            route,
        })
    }

    fn positions(goal: &Goal) -> Vec<(f64, f64)> {
        goal.waypoints.iter().map(|w| (w.x_m, w.y_m)).collect()
    }

    #[test]
    fn a_node_goal_is_planned_along_the_shortest_node_path() {
        let mut map = square();
        let mut goal = goal(RouteRequest::Node(2), Vec::new());
        assert!(!goal.planned);
        let mut route = Route::default();
        let pose = Pose2D::new(0.2, 0.1, 0.0);
        let event = step(
            &mut goal,
            &mut route,
            &mut map,
            &pose,
            &Open,
            &RouteConfig::default(),
            Stamp::ZERO,
        );
        assert_eq!(event, RouteEvent::Planned);
        assert!(goal.planned);
        // Two shortest ways of 8 m; either way it is three nodes, corner to corner.
        let points = positions(&goal);
        assert_eq!(points.len(), 3);
        assert_eq!(points[0], (0.0, 0.0));
        assert_eq!(points[2], (4.0, 4.0));
    }

    #[test]
    fn a_point_goal_ends_at_the_point_after_the_nearest_node() {
        let mut map = square();
        let mut goal = goal(RouteRequest::OverMap, vec![Waypoint::new(4.5, 0.5)]);
        let mut route = Route::default();
        let pose = Pose2D::new(0.0, 3.8, 0.0);
        step(
            &mut goal,
            &mut route,
            &mut map,
            &pose,
            &Open,
            &RouteConfig::default(),
            Stamp::ZERO,
        );
        let points = positions(&goal);
        assert_eq!(
            points.first(),
            Some(&(0.0, 4.0)),
            "from the node nearest the robot"
        );
        assert_eq!(points.last(), Some(&(4.5, 0.5)), "to the point itself");
        assert_eq!(
            points[points.len() - 2],
            (4.0, 0.0),
            "through its nearest node"
        );
        assert_eq!(points.len(), 4);
    }

    #[test]
    fn a_stalled_leg_is_blocked_and_routed_around() {
        let mut map = square();
        // From node 1 to node 2: the direct side is 4 m; every detour is longer.
        let mut goal = goal(RouteRequest::Node(2), Vec::new());
        let mut route = Route::default();
        let config = RouteConfig::default();
        let at_one = Pose2D::new(4.0, 0.0, 0.0);
        step(
            &mut goal,
            &mut route,
            &mut map,
            &at_one,
            &Open,
            &config,
            Stamp::ZERO,
        );
        assert_eq!(positions(&goal), vec![(4.0, 0.0), (4.0, 4.0)]);
        // The goalpoint schema reaches node 1 and heads for node 2, but gets nowhere.
        goal.waypoints.pop_front();
        let mut now = Stamp::ZERO;
        let mut event = RouteEvent::None;
        for _ in 0..40 {
            now += Duration::from_secs(1);
            event = step(
                &mut goal, &mut route, &mut map, &at_one, &Open, &config, now,
            );
            if event != RouteEvent::None {
                break;
            }
        }
        assert_eq!(event, RouteEvent::Replanned);
        assert!(now >= config.stall_timeout);
        assert_eq!(route.replans, 1);
        // Round by the other three sides (12 m) rather than by node 4 (12.6 m).
        assert_eq!(
            positions(&goal),
            vec![(4.0, 0.0), (0.0, 0.0), (0.0, 4.0), (4.0, 4.0)]
        );
    }

    #[test]
    fn progress_keeps_a_leg_open() {
        let mut map = square();
        let mut goal = goal(RouteRequest::Node(1), Vec::new());
        let mut route = Route::default();
        let config = RouteConfig::default();
        let mut pose = Pose2D::new(0.0, 0.0, 0.0);
        step(
            &mut goal,
            &mut route,
            &mut map,
            &pose,
            &Open,
            &config,
            Stamp::ZERO,
        );
        goal.waypoints.pop_front();
        for second in 1..=120u64 {
            // Slow but steady: 3 cm a second toward node 1.
            pose = Pose2D::new((0.03 * second as f64).min(3.9), 0.0, 0.0);
            let event = step(
                &mut goal,
                &mut route,
                &mut map,
                &pose,
                &Open,
                &config,
                Duration::from_secs(second),
            );
            assert_eq!(event, RouteEvent::None, "at {second} s");
        }
    }

    #[test]
    fn an_unknown_node_or_a_cut_off_one_is_unreachable() {
        let mut map = square();
        let mut unknown = goal(RouteRequest::Node(99), Vec::new());
        let mut route = Route::default();
        let pose = Pose2D::identity();
        let event = step(
            &mut unknown,
            &mut route,
            &mut map,
            &pose,
            &Open,
            &RouteConfig::default(),
            Stamp::ZERO,
        );
        assert_eq!(event, RouteEvent::Unreachable);
        assert_eq!(unknown.status, GoalStatus::Unreachable);
        assert!(unknown.waypoints.is_empty());

        let origin = NodeIndex::new(0);
        map.set_edge_blocked(origin, NodeIndex::new(1), true);
        map.set_edge_blocked(origin, NodeIndex::new(3), true);
        let mut cut_off = goal(RouteRequest::Node(2), Vec::new());
        let mut route = Route::default();
        let event = step(
            &mut cut_off,
            &mut route,
            &mut map,
            &pose,
            &Open,
            &RouteConfig::default(),
            Stamp::ZERO,
        );
        assert_eq!(event, RouteEvent::Unreachable);
    }

    #[test]
    fn direct_goals_are_left_alone() {
        let mut map = square();
        let mut direct = goal(RouteRequest::Direct, vec![Waypoint::new(1.0, 1.0)]);
        let before = direct.clone();
        let mut route = Route::default();
        let event = step(
            &mut direct,
            &mut route,
            &mut map,
            &Pose2D::identity(),
            &Open,
            &RouteConfig::default(),
            Stamp::ZERO,
        );
        assert_eq!(event, RouteEvent::None);
        assert_eq!(direct, before);
    }
}
