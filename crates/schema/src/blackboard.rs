//! The middle layer's shared products: what schemas leave for each other and for the
//! planner (paper section 3.3: "a large shared memory which stored only symbolic
//! information").

use mage_robot::{Pose2D, RobotState, Stamp};
use std::any::{Any, TypeId};
use std::collections::{HashMap, VecDeque};

/// A point to drive to, in the `map` frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Waypoint {
    pub x_m: f64,
    pub y_m: f64,
}

impl Waypoint {
    #[must_use]
    pub const fn new(x_m: f64, y_m: f64) -> Self {
        Self { x_m, y_m }
    }

    /// The position of a pose, dropping its heading.
    #[must_use]
    pub const fn of_pose(pose: &Pose2D) -> Self {
        Self::new(pose.x_m, pose.y_m)
    }
}

/// Where the middle layer stands with its goal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum GoalStatus {
    /// No goal was given (or the planner withdrew it).
    #[default]
    Idle,
    /// Waypoints remain to be reached.
    Active,
    /// The last waypoint was reached.
    Reached,
    /// No route to the goal exists on the topological map (an unknown node, or every
    /// way blocked).
    Unreachable,
    /// Frontier exploration found no frontier left to go to.
    Explored,
}

/// What the planner asks of the middle layer: drive through these waypoints in order.
///
/// Sent through a `watch` channel; the scheduler copies each new request into the
/// [`Blackboard`]. `id` tells one request from the next, so that the planner never
/// mistakes the arrival at an earlier goal for the arrival at a new one.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct GoalRequest {
    pub id: u64,
    pub waypoints: Vec<Waypoint>,
    /// How the route to the waypoints is found.
    pub route: RouteRequest,
}

/// How the middle layer finds its way to a goal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RouteRequest {
    /// Straight at the waypoints, one after the other.
    #[default]
    Direct,
    /// Over the topological map: the path schema plans with Dijkstra from the robot's
    /// base node to the node nearest the (single) waypoint, then on to the waypoint
    /// itself, and plans again when a leg turns out blocked.
    OverMap,
    /// Over the topological map to the node with this index.
    Node(usize),
    /// To one frontier after another: the frontier schema chooses each and writes the way
    /// there as the goal's waypoints, until none is left ([`GoalStatus::Explored`]).
    Frontier,
}

/// The goal as the middle layer tracks it.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Goal {
    /// The id of the [`GoalRequest`] this goal came from.
    pub id: u64,
    /// Waypoints not yet reached; the first is current.
    pub waypoints: VecDeque<Waypoint>,
    pub status: GoalStatus,
    /// How the route is found. While a map route is not yet planned (`planned` false),
    /// `waypoints` holds the destination and the goalpoint schema waits.
    pub route: RouteRequest,
    /// The route has been planned (always true for a direct route).
    pub planned: bool,
}

impl Goal {
    /// The goal a request asks for: active if it has waypoints, idle if not.
    #[must_use]
    pub fn from_request(request: &GoalRequest) -> Self {
        let has_target = !request.waypoints.is_empty()
            || matches!(
                request.route,
                RouteRequest::Node(_) | RouteRequest::Frontier
            );
        let status = if has_target {
            GoalStatus::Active
        } else {
            GoalStatus::Idle
        };
        Self {
            id: request.id,
            waypoints: request.waypoints.iter().copied().collect(),
            status,
            route: request.route,
            planned: request.route == RouteRequest::Direct,
        }
    }

    /// The waypoint to drive to now.
    #[must_use]
    pub fn current(&self) -> Option<&Waypoint> {
        self.waypoints.front()
    }
}

/// Products of schemas that live in other crates (the evidence grid, the topological
/// map, landmarks), stored by type so that this crate need not know them: a map schema
/// in `mage-grid` keeps its grid here with `products.insert(grid)` and a path planner
/// finds it with `products.get::<EvidenceGrid>()`.
#[derive(Debug, Default)]
pub struct Products {
    by_type: HashMap<TypeId, Box<dyn Any + Send>>,
}

impl Products {
    /// Stores `value`, returning the value of the same type it replaces.
    pub fn insert<T: Any + Send>(&mut self, value: T) -> Option<T> {
        self.by_type
            .insert(TypeId::of::<T>(), Box::new(value))
            .and_then(|old| old.downcast::<T>().ok())
            .map(|old| *old)
    }

    #[must_use]
    pub fn get<T: Any + Send>(&self) -> Option<&T> {
        self.by_type
            .get(&TypeId::of::<T>())
            .and_then(|value| value.downcast_ref::<T>())
    }

    pub fn get_mut<T: Any + Send>(&mut self) -> Option<&mut T> {
        self.by_type
            .get_mut(&TypeId::of::<T>())
            .and_then(|value| value.downcast_mut::<T>())
    }

    /// The product of type `T`, made by `make` if there is none yet.
    pub fn get_or_insert_with<T: Any + Send>(&mut self, make: impl FnOnce() -> T) -> &mut T {
        self.by_type
            .entry(TypeId::of::<T>())
            .or_insert_with(|| Box::new(make()))
            .downcast_mut::<T>()
            .expect("a product's slot is keyed by its own TypeId")
    }

    pub fn remove<T: Any + Send>(&mut self) -> Option<T> {
        self.by_type
            .remove(&TypeId::of::<T>())
            .and_then(|old| old.downcast::<T>().ok())
            .map(|old| *old)
    }
}

/// The middle layer's shared products. Every schema gets it mutably during its run; the
/// scheduler alone owns it, so no lock is needed. New products are plain pub fields, or,
/// for types from other crates, entries in [`Blackboard::products`].
#[derive(Debug)]
pub struct Blackboard {
    /// The correction from odometry to the map frame: the robot's pose estimate is
    /// `map_from_odom ∘ odometry.pose_in_odom`. Starts as the start pose (odometry starts
    /// at zero where the robot starts); the landmark schema corrects it.
    pub map_from_odom: Pose2D,
    /// The goal the planner gave, as far as the goalpoint schema has got with it.
    pub goal: Goal,
    /// How many times the boredom schema began an escape.
    pub stuck_escapes: u64,
    /// True while the boredom schema is escaping.
    pub escaping: bool,
    /// True while the localization says its estimate is inconsistent with what the robot
    /// sees (the landmark schema's consistency monitor): the robot is lost.
    pub lost: bool,
    /// The covariance of the pose estimate (x, y, θ in the map frame), from a
    /// localization that keeps one (`ekf`, `slam`).
    pub pose_covariance: Option<[[f64; 3]; 3]>,
    /// Products of schemas from other crates.
    pub products: Products,
}

impl Blackboard {
    /// A blackboard for a robot starting at `start_in_map`.
    #[must_use]
    pub fn new(start_in_map: Pose2D) -> Self {
        Self {
            map_from_odom: start_in_map,
            goal: Goal::default(),
            stuck_escapes: 0,
            escaping: false,
            lost: false,
            pose_covariance: None,
            products: Products::default(),
        }
    }

    /// The robot's pose in the map frame, once odometry has reported.
    #[must_use]
    pub fn pose_estimate(&self, state: &RobotState) -> Option<Pose2D> {
        state
            .odometry
            .as_ref()
            .map(|odometry| self.map_from_odom.compose(&odometry.pose_in_odom))
    }

    /// The symbols the planner reads.
    #[must_use]
    pub fn symbols(&self, state: &RobotState, now: Stamp) -> MiddleSymbols {
        MiddleSymbols {
            goal_id: self.goal.id,
            goal_status: self.goal.status,
            waypoints_remaining: self.goal.waypoints.len(),
            stuck_escapes: self.stuck_escapes,
            escaping: self.escaping,
            lost: self.lost,
            pose_covariance: self.pose_covariance,
            pose_estimate: self.pose_estimate(state),
            map_from_odom: self.map_from_odom,
            battery_v: state.battery.map(|battery| battery.voltage_v),
            updated_at: now,
        }
    }
}

/// What the middle layer tells the top layer, published on a `watch` channel after
/// every schema run that changed it.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MiddleSymbols {
    pub goal_id: u64,
    pub goal_status: GoalStatus,
    pub waypoints_remaining: usize,
    pub stuck_escapes: u64,
    pub escaping: bool,
    /// The localization says it is lost ([`Blackboard::lost`]).
    pub lost: bool,
    /// [`Blackboard::pose_covariance`].
    pub pose_covariance: Option<[[f64; 3]; 3]>,
    pub pose_estimate: Option<Pose2D>,
    /// The correction in force: with the latest odometry it gives the estimate at any
    /// moment, fresher than `pose_estimate`, which is as of `updated_at`.
    pub map_from_odom: Pose2D,
    /// The battery's voltage as the base last reported it (the planner's low-battery
    /// rules read it).
    pub battery_v: Option<f64>,
    pub updated_at: Stamp,
}

impl MiddleSymbols {
    /// True if these symbols say the goal of request `goal_id` was reached.
    #[must_use]
    pub fn reached(&self, goal_id: u64) -> bool {
        self.goal_id == goal_id && self.goal_status == GoalStatus::Reached
    }

    /// The goal `goal_id` is over: reached, or found unreachable.
    #[must_use]
    pub fn finished(&self, goal_id: u64) -> bool {
        self.goal_id == goal_id
            && matches!(
                self.goal_status,
                GoalStatus::Reached | GoalStatus::Unreachable
            )
    }

    /// True if frontier exploration under request `goal_id` has no frontier left.
    #[must_use]
    pub fn explored(&self, goal_id: u64) -> bool {
        self.goal_id == goal_id && self.goal_status == GoalStatus::Explored
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mage_robot::{Odometry, Velocity2D};
    use std::f64::consts::FRAC_PI_2;

    #[test]
    fn pose_estimate_composes_the_correction_with_odometry() {
        let blackboard = Blackboard::new(Pose2D::new(1.0, 2.0, FRAC_PI_2));
        let mut state = RobotState::default();
        assert_eq!(blackboard.pose_estimate(&state), None);
        state.odometry = Some(Odometry {
            pose_in_odom: Pose2D::new(1.0, 0.0, 0.0),
            velocity: Velocity2D::zero(),
            distance_travelled_m: 1.0,
            stamp: Stamp::ZERO,
        });
        let pose = blackboard.pose_estimate(&state).expect("odometry present");
        assert!((pose.x_m - 1.0).abs() < 1e-12, "{pose:?}");
        assert!((pose.y_m - 3.0).abs() < 1e-12, "{pose:?}");
        assert!((pose.theta_rad - FRAC_PI_2).abs() < 1e-12, "{pose:?}");
    }

    #[test]
    fn goals_from_requests() {
        let idle = Goal::from_request(&GoalRequest::default());
        assert_eq!(idle.status, GoalStatus::Idle);
        assert_eq!(idle.current(), None);
        let goal = Goal::from_request(&GoalRequest {
            id: 4,
            waypoints: vec![Waypoint::new(1.0, 0.0), Waypoint::new(2.0, 0.0)],
            ..GoalRequest::default()
        });
        assert_eq!(goal.status, GoalStatus::Active);
        assert_eq!(goal.current(), Some(&Waypoint::new(1.0, 0.0)));
        assert_eq!(goal.id, 4);
    }

    #[test]
    fn products_are_found_by_type() {
        #[derive(Debug, PartialEq)]
        struct Grid(u32);
        let mut products = Products::default();
        assert_eq!(products.get::<Grid>(), None);
        assert_eq!(products.insert(Grid(1)), None);
        assert_eq!(products.insert(Grid(2)), Some(Grid(1)));
        products.get_mut::<Grid>().expect("stored").0 += 1;
        assert_eq!(products.get::<Grid>(), Some(&Grid(3)));
        assert_eq!(products.get::<u32>(), None);
        assert_eq!(products.remove::<Grid>(), Some(Grid(3)));
        assert_eq!(products.get::<Grid>(), None);
    }

    #[test]
    fn symbols_tell_which_goal_was_reached() {
        let mut blackboard = Blackboard::new(Pose2D::identity());
        blackboard.goal = Goal {
            id: 7,
            waypoints: VecDeque::new(),
            status: GoalStatus::Reached,
            route: RouteRequest::Direct,
            planned: true,
        };
        let symbols = blackboard.symbols(&RobotState::default(), Stamp::ZERO);
        assert!(symbols.reached(7));
        assert!(!symbols.reached(8));
        assert!(symbols.finished(7));
        blackboard.goal.status = GoalStatus::Unreachable;
        let symbols = blackboard.symbols(&RobotState::default(), Stamp::ZERO);
        assert!(!symbols.reached(7), "an unreachable goal is not reached");
        assert!(symbols.finished(7), "but it is over");
    }
}
