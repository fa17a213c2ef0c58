//! # mage-topo: the tight-string topological map
//!
//! The robot's navigation graph (paper sections 3.6.1 "Path-laying schema" and 3.8.2):
//! nodes at map-frame positions, edges between nodes with a clear straight corridor
//! between them, laid as the robot explores by "dragging a tight string behind the robot,
//! and placing nodes at the points where the string changes directions at a corner".
//! Because every edge is a straight clear corridor, a path through the graph can be
//! driven with a trivial go-to-point behaviour.
//!
//! - [`TopoMap`] is the graph (a `petgraph` undirected graph of [`TopoNode`] and
//!   [`TopoEdge`]) with the robot's current *base node*; [`TopoMap::update`] is the
//!   path-laying step, run about once a second by the path schema.
//! - [`CorridorQuery`] is what the update needs of a metric map: "is there a clear
//!   corridor, as wide as the robot, between these two points?" It is implemented for
//!   [`mage_grid::EvidenceGrid`], and is easy to implement for a hand-made world in tests.
//! - [`TopoMap::plan`] finds the shortest node path (Dijkstra, edge weights the straight
//!   lengths), skipping edges marked blocked by [`TopoMap::set_edge_blocked`].
//! - [`TopoMap::to_json`] / [`TopoMap::from_json`] save and load it;
//!   [`TopoMap::draw_over`] draws it over the evidence grid as in the paper's Figure 10.
//! - [`PathSchema`] is the middle layer's path-laying schema (`mage_schema::names::PATH`):
//!   it keeps the map in the blackboard's products and updates it at the pose estimate
//!   over the grid the map schema of `mage-grid` keeps there; [`PathStats`] counts what
//!   it did.
//! - [`route`](Route): goals over the map. When the planner asks for a goal routed over
//!   the map (`RouteRequest::OverMap` for a point or home, `RouteRequest::Node` for a
//!   node), the path schema plans it with Dijkstra from the node nearest the robot with a
//!   clear corridor to it, and writes the node positions as the goal's waypoints for the
//!   goalpoint schema. A leg on which the robot makes no progress for 30 s is blocked
//!   (a door closed since, a person in the way): its edge is marked and the route
//!   planned again. A blocked edge is tried again after 60 s, twice as long after each
//!   further failure (up to 30 min, [`EdgeRetry`]), and at once when the grid has shown
//!   its corridor obstructed and then clear ([`TopoMap::review_blocked_edges`]).
//! - [`FrontierSchema`]: frontier exploration (the planner's `frontier` mode), which
//!   chooses the grid's reachable frontiers one after another and drives there through
//!   seen free space.
//!
//! ## Where it sits
//!
//! ```text
//!  EvidenceGrid ──is_clear_corridor──▶ TopoMap::update (path schema)
//!  planner ──goal over the map──▶ path schema ──plan──▶ waypoints ──▶ goalpoint schema
//! ```
//!
//! ## The update rule
//!
//! Each run traces a corridor from the robot to its base node. While it is clear nothing
//! changes, and the robot's position is remembered as the last one with a clear string.
//! When it is blocked, the robot looks for another node with a clear corridor to it (the
//! nearest such, and one the graph connects with the old base, as in the paper) and
//! makes it the base. If there is none, a node is inserted where the
//! string was last clear — at the corner the robot just went round — linked to the old
//! base and to every node it has a clear corridor to, and becomes the base. The string
//! itself may cross cells nobody has seen (it runs where the robot just drove, and a
//! 55° sonar leaves gaps there), but a rebase or a link to a node the robot did not just
//! come from needs every cell of its corridor seen
//! ([`CorridorQuery::is_seen_clear_corridor`]): unknown is not clear. The update
//! costs one trace while the string is clear and O(n) traces when it is not.
//!
//! ```
//! use mage_topo::{CorridorQuery, TopoConfig, TopoMap, TopoUpdate};
//!
//! /// A world with one solid block: x > 0.5 and y < 1.5.
//! struct Corner;
//! impl CorridorQuery for Corner {
//!     fn is_clear_corridor(&self, from: (f64, f64), to: (f64, f64), _width_m: f64) -> bool {
//!         // Clear unless the segment passes through the solid block.
//!         (0..=100).all(|k| {
//!             let t = f64::from(k) / 100.0;
//!             let (x, y) = (from.0 + t * (to.0 - from.0), from.1 + t * (to.1 - from.1));
//!             !(x > 0.5 && y < 1.5)
//!         })
//!     }
//! }
//!
//! let mut map = TopoMap::new((0.0, 0.0), TopoConfig::default())?;
//! for step in 0..=20 {
//!     map.update((0.0, 0.1 * f64::from(step)), &Corner); // north to (0, 2)
//! }
//! assert_eq!(map.node_count(), 1);
//! let mut inserted = false;
//! for step in 1..=20 {
//!     let update = map.update((0.1 * f64::from(step), 2.0), &Corner); // then east
//!     inserted |= matches!(update, TopoUpdate::Inserted { .. });
//! }
//! assert!(inserted);
//! assert_eq!(map.node_count(), 2);
//! let corner = map.node(map.base()).unwrap();
//! assert!(corner.x_m < 0.7 && corner.y_m == 2.0); // where the string bent
//! # Ok::<(), mage_topo::TopoError>(())
//! ```

mod draw;
mod frontier;
mod map;
mod route;
mod schema;

pub use draw::{BASE_COLOUR, BLOCKED_EDGE_COLOUR, EDGE_COLOUR, NODE_COLOUR};
pub use frontier::{FrontierConfig, FrontierSchema, FrontierState, frontier_cost};
pub use map::{
    CorridorQuery, EdgeRetry, Reopened, TopoConfig, TopoEdge, TopoError, TopoMap, TopoNode,
    TopoUpdate,
};
pub use petgraph::graph::{EdgeIndex, NodeIndex};
pub use route::{Route, RouteConfig, RouteEvent};
pub use schema::{PathSchema, PathStats};
