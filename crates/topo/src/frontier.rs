//! Frontier exploration (Yamauchi 1997; the paper's section 2.5: "moving to the
//! boundaries between mapped open space and unknown grey areas"): the `frontier` schema
//! chooses a frontier of the evidence grid, makes it the goal's destination for the path
//! schema to route over the topological map and the goalpoint schema to drive to, and
//! chooses again when the robot arrives, when the frontier is seen away, or when it
//! cannot be reached in time (then it is blacklisted). Only frontiers the robot can reach
//! through free cells are considered ([`EvidenceGrid::frontiers`]). With no frontier left, the goal is
//! [`GoalStatus::Explored`] and the planner's phase ends.
//!
//! The choice is the frontier of least *cost*, in metres a user can read:
//!
//! ```text
//! cost = route_m + turn_m_per_rad · |turn| − length_m_per_m · min(length, length_cap_m)
//! ```
//!
//! where `route_m` is the length of the way to the frontier's approach through free cells
//! with room for the robot (the wavefront's distance, which the topological map cannot
//! give: the string runs only where the robot has been, and a frontier is where it has
//! not), `turn` the heading change from the robot's heading to the frontier, and `length`
//! the frontier's length (a long frontier opens more space than a short one).
//!
//! The way is the wavefront's path pulled taut: from each waypoint, the farthest cell of
//! the path that a straight corridor through free cells reaches is the next.

use mage_grid::{EvidenceGrid, Frontier, FrontierRule};
use mage_robot::{Pose2D, Stamp};
use mage_schema::{GoalStatus, RouteRequest, Schema, SchemaContext, Waypoint, names};
use serde::{Deserialize, Serialize};
use std::time::Duration;

/// How frontiers are chosen and given up on.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FrontierConfig {
    pub rule: FrontierRule,
    /// Metres of route a radian of turning is worth (default 0.5).
    pub turn_m_per_rad: f64,
    /// Metres of route a metre of frontier is worth (default 1).
    pub length_m_per_m: f64,
    /// Frontier length counted at most (default 3 m: longer is no more promising).
    pub length_cap_m: f64,
    /// A frontier not reached this long after it was chosen is blacklisted (default
    /// 30 s, plus `seconds_per_m` for each metre of its route).
    pub timeout: Duration,
    pub seconds_per_m: f64,
    /// Frontiers whose target lies this close to a blacklisted one are not chosen
    /// (default 1 m).
    pub blacklist_radius_m: f64,
    /// A chosen frontier counts as seen away when no frontier cell is left this close to
    /// its target (default 0.5 m).
    pub still_there_m: f64,
    /// How far the robot's centre keeps from any cell that is not free on its way
    /// (default 0.3 m: the Magellan Pro's radius and 5 cm).
    pub clearance_m: f64,
    /// The goal is explored only when no frontier has been in reach for this long
    /// (default 10 s): at the start the grid holds nothing yet, and a frontier can be out
    /// of reach for a moment while the robot turns.
    pub explored_after: Duration,
}

impl Default for FrontierConfig {
    fn default() -> Self {
        Self {
            rule: FrontierRule::default(),
            turn_m_per_rad: 0.5,
            length_m_per_m: 1.0,
            length_cap_m: 3.0,
            timeout: Duration::from_secs(30),
            seconds_per_m: 5.0,
            blacklist_radius_m: 1.0,
            still_there_m: 0.5,
            clearance_m: 0.3,
            explored_after: Duration::from_secs(10),
        }
    }
}

/// What the frontier schema has done, kept in the blackboard's products
/// (`products.get::<FrontierState>()`).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FrontierState {
    /// The frontier being driven to: its target, and when it was chosen.
    pub target: Option<(f64, f64)>,
    pub chosen_at: Stamp,
    /// Targets given up on.
    pub blacklist: Vec<(f64, f64)>,
    /// Frontiers chosen, arrived at, seen away before arrival, and given up on.
    pub chosen: u64,
    pub reached: u64,
    pub seen_away: u64,
    pub given_up: u64,
    /// When no frontier was left (the goal explored).
    pub explored_at: Option<Stamp>,
    /// Since when no frontier has been in reach.
    none_since: Option<Stamp>,
    goal_id: u64,
    deadline: Stamp,
}

/// The `frontier` schema (see the module's page). It never drives: it writes the goal's
/// destination, as the planner's request for a frontier goal allows.
#[derive(Debug, Clone, Copy, Default)]
pub struct FrontierSchema {
    config: FrontierConfig,
}

impl FrontierSchema {
    /// # Errors
    /// A frontier rule that cannot work (see [`FrontierRule::validate`]).
    pub fn new(config: FrontierConfig) -> Result<Self, mage_grid::GridError> {
        config.rule.validate()?;
        Ok(Self { config })
    }

    #[must_use]
    pub fn config(&self) -> &FrontierConfig {
        &self.config
    }
}

/// The cost of driving to `frontier` from `robot` (see the module's page), in metres;
/// the straight distance stands in for the way when the search gave none.
#[must_use]
pub fn frontier_cost(
    config: &FrontierConfig,
    frontier: &Frontier,
    resolution_m: f64,
    robot: &Pose2D,
) -> f64 {
    let target = frontier.target;
    let route_m = frontier
        .path_m
        .unwrap_or_else(|| (target.0 - robot.x_m).hypot(target.1 - robot.y_m));
    let bearing = (target.1 - robot.y_m).atan2(target.0 - robot.x_m);
    let turn_rad = mage_robot::normalize_angle(bearing - robot.theta_rad).abs();
    let length_m = frontier.length_m(resolution_m).min(config.length_cap_m);
    route_m + config.turn_m_per_rad * turn_rad - config.length_m_per_m * length_m
}

/// The wavefront's path pulled taut into waypoints (see the module's page).
fn taut_waypoints(
    grid: &EvidenceGrid,
    path: &[(f64, f64)],
    config: &FrontierConfig,
) -> Vec<Waypoint> {
    let resolution_m = grid.geometry().resolution_m;
    // Every cell that is not free blocks; the corridor's capsule stays inside the room
    // the path's cells have.
    let rule = mage_grid::CorridorRule {
        blocked_above_probability: config.rule.free_below_probability,
        unknown: mage_grid::UnknownCells::Blocked,
    };
    let width_m = 2.0 * (config.clearance_m - resolution_m).max(0.0);
    let mut waypoints = Vec::new();
    let mut at = 0;
    while at + 1 < path.len() {
        let mut next = at + 1;
        while next + 1 < path.len()
            && grid.is_clear_corridor_with(path[at], path[next + 1], width_m, &rule)
        {
            next += 1;
        }
        waypoints.push(Waypoint::new(path[next].0, path[next].1));
        at = next;
    }
    waypoints
}

fn near(a: (f64, f64), b: (f64, f64), radius_m: f64) -> bool {
    (a.0 - b.0).hypot(a.1 - b.1) <= radius_m
}

impl Schema for FrontierSchema {
    fn name(&self) -> &'static str {
        names::FRONTIER
    }

    fn run(&mut self, context: &mut SchemaContext<'_>) {
        let now = context.now;
        let Some(pose) = context.blackboard.pose_estimate(context.state) else {
            return;
        };
        let blackboard = &mut *context.blackboard;
        let goal = &mut blackboard.goal;
        if goal.route != RouteRequest::Frontier || goal.status == GoalStatus::Explored {
            return;
        }
        let products = &mut blackboard.products;
        let mut state = products.remove::<FrontierState>().unwrap_or_default();
        let Some(grid) = products.get::<EvidenceGrid>() else {
            products.insert(state);
            return;
        };
        if state.goal_id != goal.id {
            // A new frontier phase: a new choice, but what was given up stays given up.
            state.goal_id = goal.id;
            state.target = None;
            state.explored_at = None;
            state.none_since = None;
        }
        let config = &self.config;
        let mut choose = state.target.is_none();
        if let Some(target) = state.target {
            let given_up = goal.status == GoalStatus::Unreachable || now >= state.deadline;
            if goal.status == GoalStatus::Reached {
                state.reached += 1;
                choose = true;
            } else if given_up {
                tracing::warn!(
                    target = ?target,
                    chosen_s = state.chosen_at.as_secs_f64(),
                    "frontier not reached in time: blacklisted"
                );
                state.blacklist.push(target);
                state.given_up += 1;
                choose = true;
            } else if !grid.has_frontier_near(target, config.still_there_m, &config.rule) {
                state.seen_away += 1;
                choose = true;
            }
        }
        if choose {
            let resolution_m = grid.geometry().resolution_m;
            let search =
                grid.search_frontiers(&config.rule, (pose.x_m, pose.y_m), config.clearance_m);
            let best = search
                .frontiers
                .iter()
                .filter(|frontier| {
                    frontier.approach.is_some()
                        && !state
                            .blacklist
                            .iter()
                            .any(|bad| near(*bad, frontier.target, config.blacklist_radius_m))
                })
                .map(|frontier| {
                    (
                        frontier_cost(config, frontier, resolution_m, &pose),
                        frontier,
                    )
                })
                .min_by(|a, b| a.0.total_cmp(&b.0));
            let way = best.and_then(|(_, frontier)| search.path_to(frontier.approach?));
            match (best, way) {
                (Some((cost, frontier)), Some(way)) => {
                    let target = frontier.target;
                    let route_m = frontier.path_m.unwrap_or_default();
                    state.target = Some(target);
                    state.none_since = None;
                    state.chosen_at = now;
                    state.deadline = now
                        + config.timeout
                        + Duration::from_secs_f64((config.seconds_per_m * route_m).max(0.0));
                    state.chosen += 1;
                    goal.waypoints = taut_waypoints(grid, &way, config).into();
                    // On from the approach to the frontier itself: a sonar clears only
                    // up to an echo, so the robot must go to the edge to see past it.
                    // The reactive layer keeps it off whatever is there.
                    goal.waypoints.push_back(Waypoint::new(target.0, target.1));
                    goal.status = GoalStatus::Active;
                    goal.planned = true;
                    tracing::info!(
                        target = ?target,
                        cost_m = cost,
                        cells = frontier.cells,
                        route_m,
                        waypoints = goal.waypoints.len(),
                        frontiers = search.frontiers.len(),
                        "frontier chosen"
                    );
                }
                _ if now.saturating_sub(*state.none_since.get_or_insert(now))
                    < config.explored_after =>
                {
                    // Nothing in reach yet: stand and look a while longer.
                    state.target = None;
                    goal.waypoints.clear();
                    goal.waypoints.push_back(Waypoint::new(pose.x_m, pose.y_m));
                    goal.status = GoalStatus::Active;
                    goal.planned = true;
                }
                _ => {
                    state.target = None;
                    state.explored_at = Some(now);
                    goal.waypoints.clear();
                    goal.status = GoalStatus::Explored;
                    tracing::info!(
                        frontiers = search.frontiers.len(),
                        blacklisted = state.blacklist.len(),
                        "no frontier in reach left: explored"
                    );
                }
            }
        }
        products.insert(state);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mage_grid::GridConfig;
    use mage_robot::{Odometry, RobotState, Velocity2D};
    use mage_schema::{Blackboard, Goal, GoalRequest};

    fn run_at(
        schema: &mut FrontierSchema,
        now_s: u64,
        state: &RobotState,
        blackboard: &mut Blackboard,
    ) {
        let mut bias = None;
        let mut context = SchemaContext::new(
            Duration::from_secs(now_s),
            1000,
            state,
            blackboard,
            &mut bias,
        );
        schema.run(&mut context);
        assert_eq!(bias, None, "the frontier schema never drives");
    }

    fn at(x_m: f64, y_m: f64, theta_rad: f64) -> RobotState {
        RobotState {
            odometry: Some(Odometry {
                pose_in_odom: Pose2D::new(x_m, y_m, theta_rad),
                velocity: Velocity2D::zero(),
                distance_travelled_m: 0.0,
                stamp: Duration::ZERO,
            }),
            ..RobotState::default()
        }
    }

    /// A corridor along x from 0 to 6 m, 2 m wide, walled north and south; open (never
    /// seen) beyond both ends.
    fn corridor() -> EvidenceGrid {
        let mut grid =
            EvidenceGrid::new(&GridConfig::default(), &Pose2D::identity()).expect("valid");
        grid.fill_rectangle((0.0, -1.0), (6.0, 1.0), 0.1);
        grid.fill_rectangle((0.0, 1.0), (6.0, 1.1), 0.9);
        grid.fill_rectangle((0.0, -1.1), (6.0, -1.0), 0.9);
        grid
    }

    fn chosen(blackboard: &Blackboard) -> u64 {
        blackboard
            .products
            .get::<FrontierState>()
            .map_or(0, |state| state.chosen)
    }

    fn frontier_goal(blackboard: &mut Blackboard, id: u64) {
        blackboard.goal = Goal::from_request(&GoalRequest {
            id,
            waypoints: Vec::new(),
            route: RouteRequest::Frontier,
        });
    }

    #[test]
    fn the_nearer_end_is_chosen_then_the_other_then_explored() {
        let mut schema = FrontierSchema::default();
        let mut blackboard = Blackboard::new(Pose2D::identity());
        blackboard.products.insert(corridor());
        frontier_goal(&mut blackboard, 1);
        // Near the east end, facing west: distance beats heading.
        let state = at(4.5, 0.0, std::f64::consts::PI);
        run_at(&mut schema, 0, &state, &mut blackboard);
        let waypoints: Vec<Waypoint> = blackboard.goal.waypoints.iter().copied().collect();
        // Through the approach, with room to spare before the end (the clearance,
        // 0.3 m), to the frontier itself.
        assert!(waypoints.len() >= 2, "{waypoints:?}");
        let approach = waypoints[waypoints.len() - 2];
        assert!(approach.x_m > 5.6 && approach.x_m < 5.75, "{approach:?}");
        let east = waypoints[waypoints.len() - 1];
        assert!((east.x_m - 5.975).abs() < 0.06, "{east:?}");
        let target = blackboard
            .products
            .get::<FrontierState>()
            .and_then(|s| s.target);
        assert!(
            target.is_some_and(|(x, _)| (x - 5.975).abs() < 0.06),
            "{target:?}"
        );
        assert_eq!(blackboard.goal.status, GoalStatus::Active);
        assert!(blackboard.goal.planned, "routed through free space already");
        assert_eq!(chosen(&blackboard), 1);
        // Still there, not reached: no new choice.
        run_at(&mut schema, 1, &state, &mut blackboard);
        assert_eq!(chosen(&blackboard), 1);
        // Arrived (the goalpoint schema's word), and the east end walled off meanwhile:
        // the west end is next.
        blackboard.goal.status = GoalStatus::Reached;
        if let Some(grid) = blackboard.products.get_mut::<EvidenceGrid>() {
            grid.fill_rectangle((6.0, -1.1), (6.1, 1.1), 0.9);
        }
        run_at(&mut schema, 2, &at(5.9, 0.0, 0.0), &mut blackboard);
        let west = blackboard
            .goal
            .waypoints
            .back()
            .copied()
            .expect("the other end");
        assert!(west.x_m < 0.06, "{west:?}");
        assert_eq!(chosen(&blackboard), 2);
        // Seen away before arrival: the west end closed, nothing left.
        if let Some(grid) = blackboard.products.get_mut::<EvidenceGrid>() {
            grid.fill_rectangle((-0.1, -1.1), (0.0, 1.1), 0.9);
        }
        run_at(&mut schema, 3, &at(3.0, 0.0, 0.0), &mut blackboard);
        assert_eq!(
            blackboard.goal.status,
            GoalStatus::Active,
            "not explored at the first look"
        );
        run_at(&mut schema, 13, &at(3.0, 0.0, 0.0), &mut blackboard);
        assert_eq!(blackboard.goal.status, GoalStatus::Explored);
        assert!(blackboard.goal.waypoints.is_empty());
        let frontiers = blackboard.products.get::<FrontierState>().expect("kept");
        assert_eq!(
            (frontiers.chosen, frontiers.reached, frontiers.seen_away),
            (2, 1, 1)
        );
        assert_eq!(frontiers.explored_at, Some(Duration::from_secs(13)));
    }

    #[test]
    fn a_frontier_not_reached_in_time_is_blacklisted() {
        let config = FrontierConfig {
            timeout: Duration::from_secs(10),
            seconds_per_m: 0.0,
            ..FrontierConfig::default()
        };
        let mut schema = FrontierSchema::new(config).expect("valid");
        let mut blackboard = Blackboard::new(Pose2D::identity());
        blackboard.products.insert(corridor());
        frontier_goal(&mut blackboard, 7);
        let state = at(1.0, 0.0, std::f64::consts::PI);
        run_at(&mut schema, 0, &state, &mut blackboard);
        let first = blackboard.goal.waypoints.back().copied().expect("chosen");
        assert!(first.x_m < 0.06, "the west end, nearer: {first:?}");
        run_at(&mut schema, 9, &state, &mut blackboard);
        assert_eq!(blackboard.goal.waypoints.back().copied(), Some(first));
        run_at(&mut schema, 10, &state, &mut blackboard);
        let second = blackboard.goal.waypoints.back().copied().expect("another");
        assert!(second.x_m > 5.9, "the east end: {second:?}");
        // An unreachable route gives up at once; with both blacklisted, nothing is left.
        blackboard.goal.status = GoalStatus::Unreachable;
        run_at(&mut schema, 11, &state, &mut blackboard);
        run_at(&mut schema, 21, &state, &mut blackboard);
        assert_eq!(blackboard.goal.status, GoalStatus::Explored);
        let frontiers = blackboard.products.get::<FrontierState>().expect("kept");
        assert_eq!(frontiers.given_up, 2);
        assert_eq!(frontiers.blacklist.len(), 2);
    }

    #[test]
    fn other_goals_are_left_alone() {
        let mut schema = FrontierSchema::default();
        let mut blackboard = Blackboard::new(Pose2D::identity());
        blackboard.products.insert(corridor());
        blackboard.goal = Goal::from_request(&GoalRequest {
            id: 3,
            waypoints: vec![Waypoint::new(2.0, 0.0)],
            route: RouteRequest::OverMap,
        });
        let before = blackboard.goal.clone();
        run_at(&mut schema, 0, &at(1.0, 0.0, 0.0), &mut blackboard);
        assert_eq!(blackboard.goal, before);
    }

    #[test]
    fn the_cost_reads_as_metres() {
        let config = FrontierConfig::default();
        let mut frontier = Frontier {
            cells: 20,
            centroid: (4.0, 0.0),
            target: (4.0, 0.0),
            approach: None,
            path_m: None,
        };
        let robot = Pose2D::identity();
        // 4 m straight ahead, a 1 m frontier, no map: 4 − 1 = 3 m.
        let cost = frontier_cost(&config, &frontier, 0.05, &robot);
        assert!((cost - 3.0).abs() < 1e-9, "{cost}");
        // Behind the robot: half a metre a radian more.
        let behind = Pose2D::new(0.0, 0.0, std::f64::consts::PI);
        let cost = frontier_cost(&config, &frontier, 0.05, &behind);
        assert!(
            (cost - (3.0 + 0.5 * std::f64::consts::PI)).abs() < 1e-9,
            "{cost}"
        );
        // The way through free space counts, not the straight line.
        frontier.path_m = Some(6.5);
        let cost = frontier_cost(&config, &frontier, 0.05, &robot);
        assert!((cost - 5.5).abs() < 1e-9, "{cost}");
    }
}
