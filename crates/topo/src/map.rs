//! The graph and its path-laying update.

use mage_grid::EvidenceGrid;
use petgraph::algo::{astar, has_path_connecting};
use petgraph::graph::{NodeIndex, UnGraph};
use petgraph::visit::{EdgeFiltered, EdgeRef};
use serde::{Deserialize, Serialize};

/// What the tight-string update asks of a metric map.
pub trait CorridorQuery {
    /// True if a robot `width_m` wide could drive straight from `from` to `to`
    /// (map-frame metres) without meeting an obstacle.
    fn is_clear_corridor(&self, from: (f64, f64), to: (f64, f64), width_m: f64) -> bool;

    /// The same, and every cell of the corridor has been seen: for corridors the robot
    /// did not drive, which must not run through space nobody has looked at.
    fn is_seen_clear_corridor(&self, from: (f64, f64), to: (f64, f64), width_m: f64) -> bool {
        self.is_clear_corridor(from, to, width_m)
    }
}

impl CorridorQuery for EvidenceGrid {
    fn is_clear_corridor(&self, from: (f64, f64), to: (f64, f64), width_m: f64) -> bool {
        EvidenceGrid::is_clear_corridor(self, from, to, width_m)
    }

    fn is_seen_clear_corridor(&self, from: (f64, f64), to: (f64, f64), width_m: f64) -> bool {
        let rule = mage_grid::CorridorRule {
            unknown: mage_grid::UnknownCells::Blocked,
            ..*self.corridor_rule()
        };
        self.is_clear_corridor_with(from, to, width_m, &rule)
    }
}

/// How far the robot can drive between two path-laying updates (one second at the
/// Magellan Pro's 0.8 m/s, with a margin): a node inserted this close to the base is
/// linked to it, since the robot just drove between them.
pub const MAX_DRIVE_PER_UPDATE_M: f64 = 1.0;

/// A node: a map-frame position the robot has been at.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TopoNode {
    pub x_m: f64,
    pub y_m: f64,
}

impl TopoNode {
    #[must_use]
    pub fn position(&self) -> (f64, f64) {
        (self.x_m, self.y_m)
    }

    fn distance_to(&self, point: (f64, f64)) -> f64 {
        (self.x_m - point.0).hypot(self.y_m - point.1)
    }
}

/// An edge: a straight clear corridor between two nodes.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct TopoEdge {
    pub length_m: f64,
    /// Marked by the layers above when the robot found the corridor impassable (a door
    /// closed, a person in the way); blocked edges are left out of plans until
    /// [`TopoMap::review_blocked_edges`] opens them again.
    pub blocked: bool,
    /// How many times the edge was found impassable ([`TopoMap::block_edge`]): each
    /// time it waits twice as long before it is tried again.
    pub failures: u32,
    /// When it was last blocked (run time, seconds).
    pub blocked_at_s: f64,
    /// The grid has shown the corridor obstructed since it was blocked, so the map
    /// showing it clear again means the obstruction left.
    pub seen_obstructed: bool,
}

/// When a blocked edge is tried again: after `first_retry_s`, doubling with each
/// failure up to `max_retry_s`; sooner if the grid saw the corridor obstructed and then
/// clear again.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EdgeRetry {
    pub first_retry_s: f64,
    pub max_retry_s: f64,
}

impl Default for EdgeRetry {
    fn default() -> Self {
        Self {
            first_retry_s: 60.0,
            max_retry_s: 1800.0,
        }
    }
}

impl EdgeRetry {
    /// The wait after the `failures`-th failure.
    #[must_use]
    pub fn wait_s(&self, failures: u32) -> f64 {
        let doublings = failures.saturating_sub(1).min(30);
        (self.first_retry_s * f64::from(1_u32 << doublings)).min(self.max_retry_s)
    }
}

/// What [`TopoMap::review_blocked_edges`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Reopened {
    /// Edges opened because their wait was over.
    pub retried: usize,
    /// Edges opened because the grid showed them obstructed, then clear again.
    pub cleared: usize,
}

/// Settings of the path-laying update.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TopoConfig {
    /// Width of the corridors traced: the robot's diameter (Magellan Pro: 0.5 m).
    pub corridor_width_m: f64,
    /// A node is never inserted this close to the base: the string did not move.
    pub min_node_spacing_m: f64,
}

impl Default for TopoConfig {
    fn default() -> Self {
        Self {
            corridor_width_m: 0.5,
            min_node_spacing_m: 0.05,
        }
    }
}

/// What one [`TopoMap::update`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TopoUpdate {
    /// The string to the base is still clear.
    Clear,
    /// The base changed to another node with a clear corridor to the robot.
    Rebased { from: NodeIndex, to: NodeIndex },
    /// A node was inserted, linked to `links` nodes, and is the new base.
    Inserted { node: NodeIndex, links: usize },
    /// The robot's position was not finite; nothing changed.
    Ignored,
}

/// Why a topological map could not be made, loaded or saved.
#[derive(Debug, thiserror::Error)]
pub enum TopoError {
    #[error("topological map: {what} must be finite and non-negative, got {value}")]
    BadValue { what: &'static str, value: f64 },
    #[error("topological map JSON: {0}")]
    Json(#[from] serde_json::Error),
    #[error("topological map JSON refers to node {index}, but there are {count} nodes")]
    BadIndex { index: usize, count: usize },
    #[error("cannot write {path}: {reason}")]
    Write {
        path: std::path::PathBuf,
        reason: String,
    },
}

/// The tight-string topological map (paper 3.8.2).
///
/// One refinement from the paper over the plainest reading of the rule: a node in view
/// of the robot becomes the base only if the graph already connects it with the old base;
/// otherwise a corner node is inserted, which links them. While the graph is connected
/// (the usual case) this changes nothing; it repairs the graph after a robot moved too
/// far between two updates.
#[derive(Debug, Clone)]
pub struct TopoMap {
    graph: UnGraph<TopoNode, TopoEdge>,
    base: NodeIndex,
    last_clear: (f64, f64),
    config: TopoConfig,
    /// Names users gave nodes (`mage map name`), for `goto:place:NAME`.
    places: std::collections::BTreeMap<String, NodeIndex>,
}

fn finite(point: (f64, f64)) -> bool {
    point.0.is_finite() && point.1.is_finite()
}

impl TopoMap {
    /// A map with one node, the base, at the robot's start.
    ///
    /// # Errors
    /// A non-finite start or a negative width or spacing.
    pub fn new(start: (f64, f64), config: TopoConfig) -> Result<Self, TopoError> {
        for (what, value) in [
            ("start x", start.0),
            ("start y", start.1),
            ("corridor_width_m", config.corridor_width_m),
            ("min_node_spacing_m", config.min_node_spacing_m),
        ] {
            if !(value.is_finite() && (value >= 0.0 || what.starts_with("start"))) {
                return Err(TopoError::BadValue { what, value });
            }
        }
        let mut graph = UnGraph::default();
        let base = graph.add_node(TopoNode {
            x_m: start.0,
            y_m: start.1,
        });
        Ok(Self {
            graph,
            base,
            last_clear: start,
            config,
            places: std::collections::BTreeMap::new(),
        })
    }

    /// Names a node, for missions to drive to by name (`goto:place:NAME`); a name given
    /// before moves to this node. False if there is no such node or the name is empty or
    /// not one word of letters, digits, `-` and `_` (so that it reads back from a mission).
    pub fn name_node(&mut self, node: NodeIndex, name: &str) -> bool {
        let word = !name.is_empty()
            && name
                .chars()
                .all(|c| c.is_alphanumeric() || c == '-' || c == '_');
        if !word || self.graph.node_weight(node).is_none() {
            return false;
        }
        self.places.insert(name.to_owned(), node);
        true
    }

    /// The node a name was given to.
    #[must_use]
    pub fn place(&self, name: &str) -> Option<NodeIndex> {
        self.places.get(name).copied()
    }

    /// Every named node, by name.
    pub fn places(&self) -> impl Iterator<Item = (&str, NodeIndex)> {
        self.places
            .iter()
            .map(|(name, node)| (name.as_str(), *node))
    }

    /// One path-laying step with the robot at `robot` (map frame).
    pub fn update(&mut self, robot: (f64, f64), grid: &impl CorridorQuery) -> TopoUpdate {
        if !finite(robot) {
            tracing::warn!(
                ?robot,
                "topological map update with a non-finite position ignored"
            );
            return TopoUpdate::Ignored;
        }
        let width_m = self.config.corridor_width_m;
        let base_position = self.graph[self.base].position();
        // The string itself runs where the robot just drove, through unknown cells too:
        // a 55° sonar leaves gaps even there, and a string that broke on every gap would
        // litter the graph with nodes (on the 80 m `offices` floor, 226 nodes in thirty
        // minutes instead of 6).
        if grid.is_clear_corridor(robot, base_position, width_m) {
            self.last_clear = robot;
            return TopoUpdate::Clear;
        }
        // The string caught on something: is another node in view?
        let mut candidates: Vec<(f64, NodeIndex)> = self
            .graph
            .node_indices()
            .filter(|node| *node != self.base)
            .map(|node| (self.graph[node].distance_to(robot), node))
            .collect();
        candidates.sort_by(|a, b| a.0.total_cmp(&b.0));
        for (_, node) in candidates {
            // Paper 3.8.2: the new base must also connect with the old one, or the
            // graph would lose the way the robot came; a node at the corner links them.
            let connected = has_path_connecting(&self.graph, self.base, node, None);
            if connected && grid.is_seen_clear_corridor(robot, self.graph[node].position(), width_m)
            {
                let from = self.base;
                self.base = node;
                self.last_clear = robot;
                tracing::debug!(?from, to = ?node, "topological map: new base node");
                return TopoUpdate::Rebased { from, to: node };
            }
        }
        // None: put a node at the corner, where the string was last clear.
        let old_base = self.base;
        let corner_is_new =
            self.graph[old_base].distance_to(self.last_clear) >= self.config.min_node_spacing_m;
        let position = if corner_is_new {
            self.last_clear
        } else {
            robot
        };
        let node = self.graph.add_node(TopoNode {
            x_m: position.0,
            y_m: position.1,
        });
        // The string from the old base to the corner was clear when it was last traced.
        // When there is no corner (the string caught within a node spacing of the base,
        // as new evidence fills in a wall beside it) and the robot is within one update's
        // drive of the base, that short drive links them. Either way the graph keeps the
        // way the robot came. Only a jump (a robot moved far between two updates) leaves
        // the node unlinked, to be linked up when the robot comes back into view.
        let short_drive = self.graph[old_base].distance_to(robot) <= MAX_DRIVE_PER_UPDATE_M;
        let mut links = 0;
        if corner_is_new || short_drive {
            self.link(old_base, node);
            links += 1;
        }
        let others: Vec<NodeIndex> = self
            .graph
            .node_indices()
            .filter(|other| *other != node && *other != old_base)
            .collect();
        // Links to nodes the robot did not just drive from run only through seen space.
        for other in others {
            if grid.is_seen_clear_corridor(position, self.graph[other].position(), width_m) {
                self.link(other, node);
                links += 1;
            }
        }
        if links == 0 {
            tracing::warn!(
                ?position,
                "topological map: a node with no clear corridor to any other (the robot moved too far between updates)"
            );
        }
        self.base = node;
        self.last_clear = if grid.is_clear_corridor(robot, position, width_m) {
            robot
        } else {
            position
        };
        tracing::debug!(?node, ?position, links, "topological map: node inserted");
        TopoUpdate::Inserted { node, links }
    }

    fn link(&mut self, a: NodeIndex, b: NodeIndex) {
        if a == b || self.graph.find_edge(a, b).is_some() {
            return;
        }
        let length_m = self.graph[a].distance_to(self.graph[b].position());
        self.graph.add_edge(
            a,
            b,
            TopoEdge {
                length_m,
                ..TopoEdge::default()
            },
        );
    }

    /// Adds a node by hand (a map drawn for a test or a known building); it is linked to
    /// nothing. Returns `None` for a non-finite position.
    pub fn add_node(&mut self, position: (f64, f64)) -> Option<NodeIndex> {
        finite(position).then(|| {
            self.graph.add_node(TopoNode {
                x_m: position.0,
                y_m: position.1,
            })
        })
    }

    /// Links two nodes by hand with their straight-line length; false if either is
    /// unknown.
    pub fn add_edge(&mut self, a: NodeIndex, b: NodeIndex) -> bool {
        if self.graph.node_weight(a).is_none() || self.graph.node_weight(b).is_none() {
            return false;
        }
        self.link(a, b);
        true
    }

    /// The robot's current base node.
    #[must_use]
    pub fn base(&self) -> NodeIndex {
        self.base
    }

    /// The last robot position with a clear corridor to the base.
    #[must_use]
    pub fn last_clear(&self) -> (f64, f64) {
        self.last_clear
    }

    #[must_use]
    pub fn config(&self) -> &TopoConfig {
        &self.config
    }

    /// The graph itself, for the planner and for drawing.
    #[must_use]
    pub fn graph(&self) -> &UnGraph<TopoNode, TopoEdge> {
        &self.graph
    }

    #[must_use]
    pub fn node(&self, node: NodeIndex) -> Option<TopoNode> {
        self.graph.node_weight(node).copied()
    }

    /// Every node can reach every other (blocked edges count: they are still corridors).
    #[must_use]
    pub fn is_connected(&self) -> bool {
        petgraph::algo::connected_components(&self.graph) <= 1
    }

    #[must_use]
    pub fn node_count(&self) -> usize {
        self.graph.node_count()
    }

    #[must_use]
    pub fn edge_count(&self) -> usize {
        self.graph.edge_count()
    }

    /// The node nearest to a map-frame point (`None` only for a non-finite point).
    #[must_use]
    pub fn nearest_node(&self, point: (f64, f64)) -> Option<NodeIndex> {
        if !finite(point) {
            return None;
        }
        self.graph.node_indices().min_by(|a, b| {
            self.graph[*a]
                .distance_to(point)
                .total_cmp(&self.graph[*b].distance_to(point))
        })
    }

    /// Marks the edge between two nodes blocked (or clear again); false if there is none.
    pub fn set_edge_blocked(&mut self, a: NodeIndex, b: NodeIndex, blocked: bool) -> bool {
        match self.graph.find_edge(a, b) {
            Some(edge) => {
                self.graph[edge].blocked = blocked;
                true
            }
            None => false,
        }
    }

    /// Marks the edge between two nodes blocked at `now_s` (run time), one failure more;
    /// false if there is none.
    pub fn block_edge(&mut self, a: NodeIndex, b: NodeIndex, now_s: f64) -> bool {
        match self.graph.find_edge(a, b) {
            Some(edge) => {
                let edge = &mut self.graph[edge];
                edge.blocked = true;
                edge.failures = edge.failures.saturating_add(1);
                edge.blocked_at_s = now_s;
                edge.seen_obstructed = false;
                true
            }
            None => false,
        }
    }

    /// Opens the blocked edges whose wait is over (see [`EdgeRetry`]), and those the grid
    /// has shown obstructed since they were blocked and now shows clear: a person who
    /// stood in a doorway does not remove the door for ever. The path schema calls this
    /// every run.
    pub fn review_blocked_edges(
        &mut self,
        now_s: f64,
        grid: &impl CorridorQuery,
        retry: &EdgeRetry,
    ) -> Reopened {
        let width_m = self.config.corridor_width_m;
        let mut reopened = Reopened::default();
        let blocked: Vec<_> = self
            .graph
            .edge_indices()
            .filter(|edge| self.graph[*edge].blocked)
            .collect();
        for edge in blocked {
            let Some((a, b)) = self.graph.edge_endpoints(edge) else {
                continue;
            };
            let (from, to) = (self.graph[a].position(), self.graph[b].position());
            let clear = grid.is_clear_corridor(from, to, width_m);
            let weight = &mut self.graph[edge];
            if !clear {
                weight.seen_obstructed = true;
            }
            if clear && weight.seen_obstructed {
                weight.blocked = false;
                reopened.cleared += 1;
                tracing::info!(
                    from = a.index(),
                    to = b.index(),
                    "a blocked edge is clear on the map again: reopened"
                );
            } else if now_s - weight.blocked_at_s >= retry.wait_s(weight.failures) {
                weight.blocked = false;
                reopened.retried += 1;
                tracing::info!(
                    from = a.index(),
                    to = b.index(),
                    failures = weight.failures,
                    "a blocked edge is tried again"
                );
            }
        }
        reopened
    }

    /// The shortest path from `from` to `to` over edges not blocked, as the node sequence
    /// including both ends; `None` if there is none or a node is unknown.
    #[must_use]
    pub fn plan(&self, from: NodeIndex, to: NodeIndex) -> Option<Vec<NodeIndex>> {
        self.plan_with_length(from, to).map(|(_, path)| path)
    }

    /// [`TopoMap::plan`] with the path's length in metres.
    ///
    /// Dijkstra's algorithm: petgraph's A* with a zero heuristic, which is Dijkstra and,
    /// unlike petgraph's `dijkstra`, returns the path.
    #[must_use]
    pub fn plan_with_length(
        &self,
        from: NodeIndex,
        to: NodeIndex,
    ) -> Option<(f64, Vec<NodeIndex>)> {
        self.graph.node_weight(from)?;
        self.graph.node_weight(to)?;
        let open = EdgeFiltered::from_fn(&self.graph, |edge| !edge.weight().blocked);
        astar(
            &open,
            from,
            |node| node == to,
            |edge| edge.weight().length_m,
            |_| 0.0,
        )
    }

    /// The map as JSON: nodes (with their indices), edges, base, and settings.
    ///
    /// # Errors
    /// Never in practice (every value is serializable); typed for the caller's sake.
    pub fn to_json(&self) -> Result<String, TopoError> {
        Ok(serde_json::to_string_pretty(&self.to_file())?)
    }

    /// A map saved by [`TopoMap::to_json`].
    ///
    /// # Errors
    /// Malformed JSON, or edges and base naming nodes that do not exist.
    pub fn from_json(text: &str) -> Result<Self, TopoError> {
        let file: TopoMapFile = serde_json::from_str(text)?;
        let count = file.nodes.len();
        let check = |index: usize| {
            if index < count {
                Ok(NodeIndex::new(index))
            } else {
                Err(TopoError::BadIndex { index, count })
            }
        };
        let mut graph = UnGraph::default();
        for node in &file.nodes {
            graph.add_node(*node);
        }
        for edge in &file.edges {
            // Dijkstra is only right with non-negative weights.
            if !(edge.length_m.is_finite() && edge.length_m >= 0.0) {
                return Err(TopoError::BadValue {
                    what: "edge length_m",
                    value: edge.length_m,
                });
            }
            graph.add_edge(
                check(edge.from)?,
                check(edge.to)?,
                TopoEdge {
                    length_m: edge.length_m,
                    blocked: edge.blocked,
                    failures: edge.failures,
                    ..TopoEdge::default()
                },
            );
        }
        let places = file
            .places
            .iter()
            .map(|(name, index)| Ok((name.clone(), check(*index)?)))
            .collect::<Result<_, TopoError>>()?;
        Ok(Self {
            graph,
            base: check(file.base)?,
            last_clear: (file.last_clear[0], file.last_clear[1]),
            config: file.config,
            places,
        })
    }

    fn to_file(&self) -> TopoMapFile {
        TopoMapFile {
            nodes: self.graph.node_weights().copied().collect(),
            edges: self
                .graph
                .edge_references()
                .map(|edge| EdgeRecord {
                    from: edge.source().index(),
                    to: edge.target().index(),
                    length_m: edge.weight().length_m,
                    blocked: edge.weight().blocked,
                    failures: edge.weight().failures,
                })
                .collect(),
            base: self.base.index(),
            last_clear: [self.last_clear.0, self.last_clear.1],
            config: self.config,
            places: self
                .places
                .iter()
                .map(|(name, node)| (name.clone(), node.index()))
                .collect(),
        }
    }
}

/// The JSON layout: nodes in index order.
#[derive(Debug, Serialize, Deserialize)]
struct TopoMapFile {
    nodes: Vec<TopoNode>,
    edges: Vec<EdgeRecord>,
    base: usize,
    last_clear: [f64; 2],
    config: TopoConfig,
    /// Named nodes: name to node index.
    #[serde(default)]
    places: std::collections::BTreeMap<String, usize>,
}

#[derive(Debug, Serialize, Deserialize)]
struct EdgeRecord {
    from: usize,
    to: usize,
    length_m: f64,
    blocked: bool,
    #[serde(default)]
    failures: u32,
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use mage_grid::GridConfig;
    use mage_robot::Pose2D;

    /// An L-shaped corridor a metre wide, drawn by hand: east from (0, 0) to (4, 0), then
    /// north to (4, 4). Everything else is wall.
    pub(crate) fn l_corridor() -> EvidenceGrid {
        let config = GridConfig {
            max_width_m: 8.0,
            max_height_m: 8.0,
            ..GridConfig::default()
        };
        let mut grid = EvidenceGrid::new(&config, &Pose2D::new(2.0, 2.0, 0.0)).expect("valid");
        grid.fill_rectangle((-2.0, -2.0), (6.0, 6.0), 0.95);
        grid.fill_rectangle((-0.5, -0.5), (4.5, 0.5), 0.05);
        grid.fill_rectangle((3.5, -0.5), (4.5, 4.5), 0.05);
        grid
    }

    fn walk(
        map: &mut TopoMap,
        grid: &EvidenceGrid,
        from: (f64, f64),
        to: (f64, f64),
    ) -> Vec<TopoUpdate> {
        let steps = ((to.0 - from.0).hypot(to.1 - from.1) / 0.05).ceil() as usize;
        (1..=steps)
            .map(|k| {
                let t = k as f64 / steps as f64;
                map.update(
                    (from.0 + t * (to.0 - from.0), from.1 + t * (to.1 - from.1)),
                    grid,
                )
            })
            .collect()
    }

    #[test]
    fn walking_round_the_corner_lays_a_node_at_the_corner() {
        let grid = l_corridor();
        let mut map = TopoMap::new((0.0, 0.0), TopoConfig::default()).expect("valid");
        let updates = walk(&mut map, &grid, (0.0, 0.0), (4.0, 0.0));
        assert!(updates.iter().all(|u| *u == TopoUpdate::Clear));
        assert_eq!(map.node_count(), 1);
        walk(&mut map, &grid, (4.0, 0.0), (4.0, 3.8));
        assert_eq!(map.node_count(), 2, "{:?}", map.graph());
        assert_eq!(map.edge_count(), 1);
        let corner = map.node(map.base()).expect("base");
        assert!(
            (corner.x_m - 4.0).abs() < 0.3 && corner.y_m.abs() < 0.5,
            "node at {corner:?}, not at the corner"
        );
        // The string runs straight from the corner node up the second arm.
        assert!(grid.is_clear_corridor(corner.position(), (4.0, 3.8), 0.5));
        assert!(grid.is_clear_corridor(corner.position(), (0.0, 0.0), 0.5));
        // Walking back to the start rebases onto the first node instead of adding one.
        let back = walk(&mut map, &grid, (4.0, 3.8), (4.0, 0.0));
        walk(&mut map, &grid, (4.0, 0.0), (0.0, 0.0));
        assert!(
            back.iter()
                .all(|u| !matches!(u, TopoUpdate::Inserted { .. }))
        );
        assert_eq!(map.node_count(), 2);
        let first = map.nearest_node((0.0, 0.0)).expect("finite");
        let top = map.nearest_node((4.0, 4.0)).expect("finite");
        assert_eq!(map.plan(first, top), Some(vec![first, top]));
    }

    #[test]
    fn a_second_corner_gets_its_own_node_and_the_plan_follows_the_string() {
        let mut grid = l_corridor();
        // Continue the corridor west from (4, 4) to (0, 4): a U.
        grid.fill_rectangle((-0.5, 3.5), (4.5, 4.5), 0.05);
        let mut map = TopoMap::new((0.0, 0.0), TopoConfig::default()).expect("valid");
        walk(&mut map, &grid, (0.0, 0.0), (4.0, 0.0));
        walk(&mut map, &grid, (4.0, 0.0), (4.0, 4.0));
        walk(&mut map, &grid, (4.0, 4.0), (0.0, 4.0));
        assert_eq!(map.node_count(), 3, "{:?}", map.graph());
        let start = map.nearest_node((0.0, 0.0)).expect("finite");
        let end = map.nearest_node((0.0, 4.0)).expect("finite");
        let path = map.plan(start, end).expect("connected");
        assert_eq!(path.len(), 3);
        let middle = map.node(path[1]).expect("node");
        assert!(middle.x_m > 3.5, "the path goes round the wall: {middle:?}");
    }

    /// A world where every corridor is clear.
    struct Open;
    impl CorridorQuery for Open {
        fn is_clear_corridor(&self, _: (f64, f64), _: (f64, f64), _: f64) -> bool {
            true
        }
    }

    fn square_with_a_long_way_round() -> (TopoMap, [NodeIndex; 5]) {
        // a(0,0) — b(1,0) — c(2,0) in a line, and a detour a — d(0,2) — e(2,2) — c.
        let mut map = TopoMap::new((0.0, 0.0), TopoConfig::default()).expect("valid");
        let a = map.base();
        let b = map.add_node((1.0, 0.0)).expect("finite");
        let c = map.add_node((2.0, 0.0)).expect("finite");
        let d = map.add_node((0.0, 2.0)).expect("finite");
        let e = map.add_node((2.0, 2.0)).expect("finite");
        for (x, y) in [(a, b), (b, c), (a, d), (d, e), (e, c)] {
            assert!(map.add_edge(x, y));
        }
        (map, [a, b, c, d, e])
    }

    #[test]
    fn dijkstra_takes_the_shortest_path_and_routes_round_a_blocked_edge() {
        let (mut map, [a, b, c, d, e]) = square_with_a_long_way_round();
        let (length, path) = map.plan_with_length(a, c).expect("connected");
        assert_eq!(path, vec![a, b, c]);
        assert!((length - 2.0).abs() < 1e-12);
        assert!(map.set_edge_blocked(b, c, true));
        let (length, path) = map.plan_with_length(a, c).expect("still connected");
        assert_eq!(path, vec![a, d, e, c]);
        assert!((length - 6.0).abs() < 1e-12);
        assert!(map.set_edge_blocked(d, e, true));
        assert_eq!(map.plan(a, c), None);
        assert!(map.set_edge_blocked(b, c, false));
        assert_eq!(map.plan(a, c), Some(vec![a, b, c]));
        assert!(!map.set_edge_blocked(a, c, true), "there is no edge a–c");
        assert_eq!(map.plan(a, a), Some(vec![a]));
        assert_eq!(map.plan(a, NodeIndex::new(99)), None);
    }

    #[test]
    fn nearest_node_and_json_round_trip() {
        let (mut map, [a, b, c, _, e]) = square_with_a_long_way_round();
        assert_eq!(map.nearest_node((1.9, 1.7)), Some(e));
        assert_eq!(map.nearest_node((0.6, -0.2)), Some(b));
        assert_eq!(map.nearest_node((f64::NAN, 0.0)), None);
        map.set_edge_blocked(a, b, true);
        let json = map.to_json().expect("serializable");
        let back = TopoMap::from_json(&json).expect("loads");
        assert_eq!(back.node_count(), 5);
        assert_eq!(back.edge_count(), 5);
        assert_eq!(back.base(), map.base());
        assert_eq!(back.plan(a, c), map.plan(a, c));
        assert_eq!(back.to_json().expect("serializable"), json);
        assert!(TopoMap::from_json("{").is_err());
        let broken = json.replace("\"base\": 0", "\"base\": 17");
        assert!(matches!(
            TopoMap::from_json(&broken),
            Err(TopoError::BadIndex { index: 17, .. })
        ));
        let negative = json.replacen("\"length_m\": 1.0", "\"length_m\": -1.0", 1);
        assert_ne!(negative, json);
        assert!(matches!(
            TopoMap::from_json(&negative),
            Err(TopoError::BadValue { .. })
        ));
    }

    #[test]
    fn in_open_space_the_string_never_catches() {
        let mut map = TopoMap::new((0.0, 0.0), TopoConfig::default()).expect("valid");
        for k in 0..100 {
            let t = f64::from(k) * 0.3;
            assert_eq!(
                map.update((t.cos() * t, t.sin() * t), &Open),
                TopoUpdate::Clear
            );
        }
        assert_eq!(map.node_count(), 1);
        assert_eq!(map.update((f64::NAN, 0.0), &Open), TopoUpdate::Ignored);
        assert!(TopoMap::new((f64::NAN, 0.0), TopoConfig::default()).is_err());
    }

    #[test]
    fn a_jump_past_the_corner_is_linked_up_on_the_way_back() {
        let grid = l_corridor();
        let mut map = TopoMap::new((0.0, 0.0), TopoConfig::default()).expect("valid");
        // The first update already has the robot round the corner, out of sight.
        let update = map.update((4.0, 3.0), &grid);
        assert_eq!(
            update,
            TopoUpdate::Inserted {
                node: NodeIndex::new(1),
                links: 0
            }
        );
        assert_eq!(map.edge_count(), 0, "nothing in view of the robot");
        // Walking back: the start comes into view, but it is not connected to the base,
        // so a node goes in at the corner and links the two.
        walk(&mut map, &grid, (4.0, 3.0), (4.0, 0.0));
        walk(&mut map, &grid, (4.0, 0.0), (0.0, 0.0));
        assert_eq!(map.node_count(), 3, "{:?}", map.graph());
        let path = map
            .plan(NodeIndex::new(0), NodeIndex::new(1))
            .expect("linked");
        assert_eq!(path.len(), 3);
    }

    /// A floor for the tests of what is seen: an obstacle box, and a box of space
    /// nobody has looked at; corridors are clear unless they cross the obstacle, and seen
    /// unless they reach into the unlooked-at box.
    struct Floor {
        obstacle: [f64; 4],
        unseen: Option<[f64; 4]>,
        obstructed: bool,
    }

    fn crosses(box_: &[f64; 4], from: (f64, f64), to: (f64, f64)) -> bool {
        (0..=100).any(|step| {
            let t = f64::from(step) / 100.0;
            let (x, y) = (from.0 + t * (to.0 - from.0), from.1 + t * (to.1 - from.1));
            x >= box_[0] && x <= box_[2] && y >= box_[1] && y <= box_[3]
        })
    }

    impl CorridorQuery for Floor {
        fn is_clear_corridor(&self, from: (f64, f64), to: (f64, f64), _width_m: f64) -> bool {
            !self.obstructed && !crosses(&self.obstacle, from, to)
        }

        fn is_seen_clear_corridor(&self, from: (f64, f64), to: (f64, f64), width_m: f64) -> bool {
            self.is_clear_corridor(from, to, width_m)
                && self.unseen.is_none_or(|unseen| !crosses(&unseen, from, to))
        }
    }

    #[test]
    fn nodes_are_linked_and_rebased_onto_only_through_seen_space() {
        let drive = |floor: &Floor| {
            let mut map = TopoMap::new((0.0, 0.0), TopoConfig::default()).expect("valid");
            // A node over there, known from earlier and linked to the start.
            let over_there = map.add_node((4.0, 3.0)).expect("finite");
            assert!(map.add_edge(map.base(), over_there));
            // East along y = 0, then north: the obstacle catches the string at the corner.
            for (x, y) in [(1.0, 0.0), (2.0, 0.0), (3.0, 0.0), (3.0, 0.5), (3.0, 1.0)] {
                map.update((x, y), floor);
            }
            (map, over_there)
        };
        let obstacle = [1.5, 0.3, 2.5, 1.2];
        let unseen = Floor {
            obstacle,
            unseen: Some([3.5, 2.0, 4.5, 4.0]),
            obstructed: false,
        };
        let (map, over_there) = drive(&unseen);
        assert_ne!(
            map.base(),
            over_there,
            "no rebase onto a node in unseen space"
        );
        assert_eq!(map.node_count(), 3, "a corner node instead");
        assert!(
            map.graph().find_edge(map.base(), over_there).is_none(),
            "no edge through unseen space"
        );
        // The same floor with that space seen: the robot takes the known node for base.
        let seen = Floor {
            obstacle,
            unseen: None,
            obstructed: false,
        };
        let (map, over_there) = drive(&seen);
        assert_eq!(map.base(), over_there);
    }

    #[test]
    fn a_blocked_edge_is_tried_again_later_each_time_and_reopens_when_the_map_clears() {
        let retry = EdgeRetry::default();
        assert_eq!(
            [1, 2, 3, 10].map(|failures| retry.wait_s(failures)),
            [60.0, 120.0, 240.0, 1800.0]
        );
        let clear = Floor {
            obstacle: [10.0, 10.0, 11.0, 11.0],
            unseen: None,
            obstructed: false,
        };
        let mut map = TopoMap::new((0.0, 0.0), TopoConfig::default()).expect("valid");
        let (a, b) = (map.base(), map.add_node((2.0, 0.0)).expect("finite"));
        assert!(map.add_edge(a, b));
        let edge = map.graph().find_edge(a, b).expect("linked");
        assert!(map.block_edge(a, b, 0.0));
        assert_eq!(
            map.review_blocked_edges(59.0, &clear, &retry),
            Reopened::default()
        );
        assert!(map.plan(a, b).is_none(), "still blocked");
        let reopened = map.review_blocked_edges(60.0, &clear, &retry);
        assert_eq!(reopened.retried, 1);
        assert!(map.plan(a, b).is_some());
        // Blocked a second time: twice the wait.
        assert!(map.block_edge(a, b, 100.0));
        assert_eq!(map.graph()[edge].failures, 2);
        assert_eq!(map.review_blocked_edges(219.0, &clear, &retry).retried, 0);
        assert_eq!(map.review_blocked_edges(220.0, &clear, &retry).retried, 1);
        // A third time, and the grid shows something in the way, then nothing: open at
        // once, however long the wait would have been.
        assert!(map.block_edge(a, b, 300.0));
        let in_the_way = Floor {
            obstructed: true,
            ..clear
        };
        assert_eq!(
            map.review_blocked_edges(310.0, &in_the_way, &retry),
            Reopened::default()
        );
        assert_eq!(map.review_blocked_edges(320.0, &clear, &retry).cleared, 1);
        assert!(map.plan(a, b).is_some());
        // The failures survive a round trip through JSON; a file without them loads.
        let back = TopoMap::from_json(&map.to_json().expect("serializable")).expect("loads");
        let edge = back.graph().find_edge(a, b).expect("linked");
        assert_eq!(back.graph()[edge].failures, 3);
        let old = r#"{"nodes":[{"x_m":0.0,"y_m":0.0},{"x_m":1.0,"y_m":0.0}],"edges":[{"from":0,"to":1,"length_m":1.0,"blocked":true}],"base":0,"last_clear":[0.0,0.0],"config":{"corridor_width_m":0.5,"min_node_spacing_m":0.05}}"#;
        let old = TopoMap::from_json(old).expect("a file from before the failures were kept");
        assert_eq!(old.edge_count(), 1);
    }

    #[test]
    fn named_nodes_round_trip_through_json_and_bad_names_are_refused() {
        let mut map = TopoMap::new((0.0, 0.0), TopoConfig::default()).expect("valid");
        let door = map.add_node((3.0, 1.0)).expect("finite");
        assert!(map.name_node(door, "door-2"));
        assert!(!map.name_node(door, ""), "empty");
        assert!(
            !map.name_node(door, "a,b"),
            "would not read back from a mission"
        );
        assert!(!map.name_node(NodeIndex::new(9), "nowhere"), "no such node");
        let back = TopoMap::from_json(&map.to_json().expect("serializable")).expect("loads");
        assert_eq!(back.place("door-2"), Some(door));
        assert_eq!(back.places().count(), 1);
        let bad = map
            .to_json()
            .expect("serializable")
            .replace("\"door-2\": 1", "\"door-2\": 7");
        assert!(
            TopoMap::from_json(&bad).is_err(),
            "a name for a node that is not there"
        );
    }
}
