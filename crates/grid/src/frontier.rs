//! Frontiers: the boundaries between mapped open space and the unknown (Yamauchi 1997,
//! "A frontier-based approach for autonomous exploration"; the paper's section 2.5 names
//! it as the better way to explore it did not take).
//!
//! A frontier cell is an observed cell that is not a wall (less likely occupied than
//! [`FrontierRule::wall_above_probability`]) with a never-observed cell among its four
//! neighbours: the edge of what the sonar has seen. Not only free cells: a 55° cone's
//! occupied arc claims every cell across the cone at the echo's range, so the free space
//! a sonar sees is ringed by weak arcs, and a grid whose frontiers had to be free would
//! look explored from the first spot. Driving to a weak arc settles it: a wall there
//! grows certain, a phantom is cleared by the cones that pass through it. Frontier cells
//! that touch, also diagonally, make one frontier; frontiers of fewer than
//! [`FrontierRule::min_cells`] are the corners a sonar hardly reaches, not a way into new
//! space, and are ignored.
//!
//! Only the frontiers the robot can reach count ([`EvidenceGrid::search_frontiers`]): a
//! wavefront from the robot over the free cells with room for it (after Keidar and
//! Kaminka 2012, "Efficient frontier detection for robot exploration"). A sonar whose
//! echo was lost off a wall at a glancing angle clears cells beyond the wall, and their
//! edges would otherwise be frontiers outside the building.

use crate::error::GridError;
use crate::geometry::GridGeometry;
use crate::grid::EvidenceGrid;
use crate::model::log_odds_in_units;
use serde::{Deserialize, Serialize};

/// Which cells make frontiers.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FrontierRule {
    /// A cell counts as free below this occupancy probability (default 0.4): the robot
    /// drives only through free cells.
    pub free_below_probability: f64,
    /// A cell this likely occupied or more is a wall, never a frontier (default 0.65,
    /// the ROS `occupied_thresh`).
    pub wall_above_probability: f64,
    /// Frontiers with fewer cells are ignored (default 10: half a metre at 5 cm).
    pub min_cells: usize,
}

impl Default for FrontierRule {
    fn default() -> Self {
        Self {
            free_below_probability: 0.4,
            wall_above_probability: 0.65,
            min_cells: 10,
        }
    }
}

impl FrontierRule {
    /// # Errors
    /// A free threshold outside (0, 0.5) (a free cell must be more likely empty than
    /// not), or a wall threshold outside (0.5, 1).
    pub fn validate(&self) -> Result<(), GridError> {
        let p = self.free_below_probability;
        if !(p > 0.0 && p < 0.5) {
            return Err(GridError::InvalidConfig {
                field: "free_below_probability",
                expected: "in (0, 0.5)",
                value: p,
            });
        }
        let wall = self.wall_above_probability;
        if !(wall > 0.5 && wall < 1.0) {
            return Err(GridError::InvalidConfig {
                field: "wall_above_probability",
                expected: "in (0.5, 1)",
                value: wall,
            });
        }
        Ok(())
    }

    /// The rule in log-odds units: free below the first, a wall from the second on.
    fn units(&self) -> (i16, i16) {
        // For integer units, `units < t` is `units < ceil(t)`.
        let free = log_odds_in_units(self.free_below_probability).ceil() as i16;
        let wall = log_odds_in_units(self.wall_above_probability).ceil() as i16;
        (free, wall)
    }
}

/// One frontier: a connected run of frontier cells.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Frontier {
    /// Frontier cells in it.
    pub cells: usize,
    /// Their mean position (map frame); it may lie off the frontier, on a bend.
    pub centroid: (f64, f64),
    /// The frontier cell nearest the centroid: what to look past.
    pub target: (f64, f64),
    /// Where the robot can stand to look: the cell with room for the robot nearest the
    /// target that the search reached (`None` without a search, or out of reach).
    pub approach: Option<(f64, f64)>,
    /// The length of the way there through free space, in metres (`None` likewise).
    pub path_m: Option<f64>,
}

impl Frontier {
    /// The frontier's length, counting a cell's side per cell.
    #[must_use]
    pub fn length_m(&self, resolution_m: f64) -> f64 {
        self.cells as f64 * resolution_m
    }
}

/// Where the robot can go: a wavefront from the robot over the free cells with room for
/// it, and the frontiers it reaches. Made by [`EvidenceGrid::search_frontiers`]; gives
/// the way to each frontier ([`FrontierSearch::path_to`]).
#[derive(Debug, Clone)]
pub struct FrontierSearch {
    geometry: GridGeometry,
    /// Every frontier of at least the rule's size; those out of reach have no approach.
    pub frontiers: Vec<Frontier>,
    /// For each cell the wavefront reached, the cell it came from plus one (0: not
    /// reached; the seed points to itself).
    came_from: Vec<u32>,
}

impl FrontierSearch {
    /// The way from the robot to a point the search reached (a frontier's approach), as
    /// map-frame cell centres from the robot's cell on, `None` if the search did not
    /// reach it.
    #[must_use]
    pub fn path_to(&self, point: (f64, f64)) -> Option<Vec<(f64, f64)>> {
        let cell = self.geometry.cell_of(point.0, point.1)?;
        let mut index = self.geometry.index_of(cell);
        let mut cells = Vec::new();
        loop {
            let from = *self.came_from.get(index)?;
            if from == 0 {
                return None;
            }
            cells.push(self.geometry.centre_of(self.geometry.cell_of_index(index)));
            let previous = (from - 1) as usize;
            if previous == index || cells.len() > self.came_from.len() {
                break;
            }
            index = previous;
        }
        cells.reverse();
        Some(cells)
    }
}

impl EvidenceGrid {
    /// Every frontier of at least `rule.min_cells` cells, in the order their first cells
    /// come row by row from the south-west (so the same grid always gives the same
    /// list), without asking whether the robot can get there.
    #[must_use]
    pub fn frontiers(&self, rule: &FrontierRule) -> Vec<Frontier> {
        self.search(rule, None, 0.0).frontiers
    }

    /// The frontiers, and which of them the robot at `from` can reach: a wavefront from
    /// `from` over the free cells at least `clearance_m` from any cell that is not free
    /// (the robot's radius and a margin), side to side. A frontier is in reach when the
    /// wavefront came within a metre of its target; its approach is the nearest such
    /// cell. Reads the whole grid: for a choice made every few seconds, not for every
    /// period.
    #[must_use]
    pub fn search_frontiers(
        &self,
        rule: &FrontierRule,
        from: (f64, f64),
        clearance_m: f64,
    ) -> FrontierSearch {
        self.search(rule, Some(from), clearance_m)
    }

    fn search(
        &self,
        rule: &FrontierRule,
        from: Option<(f64, f64)>,
        clearance_m: f64,
    ) -> FrontierSearch {
        let geometry = *self.geometry();
        let (width, height) = (geometry.width_cells, geometry.height_cells);
        let units = self.log_odds_units();
        let (free_units, wall_units) = rule.units();
        let is_free = |index: usize| i16::from(units[index]) < free_units;
        // Off the grid's rectangle is never observed, so a cell on its edge borders the
        // unknown.
        let units_at = |column: i64, row: i64| {
            if column < 0 || row < 0 || column >= width as i64 || row >= height as i64 {
                return 0;
            }
            units[row as usize * width + column as usize]
        };
        let frontier: Vec<bool> = (0..width * height)
            .map(|index| {
                let (column, row) = ((index % width) as i64, (index / width) as i64);
                is_frontier_cell(&units_at, column, row, wall_units)
            })
            .collect();
        let (came_from, distance_cells) = match from {
            Some(point) => {
                let mut room = room_for(&units, free_units, &geometry, clearance_m);
                // Where the robot stands it has room, however tight the map says it is.
                if let Some((column, row)) = geometry.signed_cell_of(point.0, point.1) {
                    let reach = (clearance_m / geometry.resolution_m).ceil() as i64;
                    for r in row - reach..=row + reach {
                        for c in column - reach..=column + reach {
                            let Some(cell) = geometry.cell_at(c, r) else {
                                continue;
                            };
                            let index = geometry.index_of(cell);
                            let (x, y) = geometry.centre_of(cell);
                            if (x - point.0).hypot(y - point.1) <= clearance_m && is_free(index) {
                                room[index] = true;
                            }
                        }
                    }
                }
                wavefront(&room, &geometry, point)
            }
            None => (Vec::new(), Vec::new()),
        };
        let reached = |index: usize| came_from.get(index).is_some_and(|from| *from != 0);
        let mut seen = vec![false; width * height];
        let mut found = Vec::new();
        let mut stack = Vec::new();
        let mut members = Vec::new();
        let centre = |index: usize| geometry.centre_of(geometry.cell_of_index(index));
        for start in 0..width * height {
            if !frontier[start] || seen[start] {
                continue;
            }
            seen[start] = true;
            stack.push(start);
            members.clear();
            while let Some(index) = stack.pop() {
                members.push(index);
                for next in neighbours(index, width, height, Touching::AlsoCorners) {
                    if frontier[next] && !seen[next] {
                        seen[next] = true;
                        stack.push(next);
                    }
                }
            }
            if members.len() < rule.min_cells {
                continue;
            }
            let count = members.len() as f64;
            let (sum_x, sum_y) = members.iter().fold((0.0, 0.0), |(x, y), index| {
                let (cx, cy) = centre(*index);
                (x + cx, y + cy)
            });
            let centroid = (sum_x / count, sum_y / count);
            let distance = |index: &usize| {
                let (x, y) = centre(*index);
                (x - centroid.0).hypot(y - centroid.1)
            };
            // Ties go to the first in scan order, so the choice is the same every time.
            let nearest = members
                .iter()
                .copied()
                .min_by(|a, b| distance(a).total_cmp(&distance(b)).then(a.cmp(b)))
                .unwrap_or(start);
            let target = centre(nearest);
            let approach = (!came_from.is_empty())
                .then(|| nearest_reached(&geometry, target, APPROACH_WITHIN_M, &reached))
                .flatten();
            found.push(Frontier {
                cells: members.len(),
                centroid,
                target,
                approach: approach.map(centre),
                path_m: approach
                    .map(|index| f64::from(distance_cells[index]) * geometry.resolution_m),
            });
        }
        FrontierSearch {
            geometry,
            frontiers: found,
            came_from,
        }
    }

    /// True if a frontier cell lies within `radius_m` of the point: whether a frontier
    /// chosen earlier is still there, without reading the whole grid.
    #[must_use]
    pub fn has_frontier_near(&self, point: (f64, f64), radius_m: f64, rule: &FrontierRule) -> bool {
        let lattice = *self.lattice();
        let Some((column, row)) = lattice.signed_cell_of(point.0, point.1) else {
            return false;
        };
        let reach = (radius_m / lattice.resolution_m).ceil() as i64;
        let (_, wall_units) = rule.units();
        let tiles = self.tiles();
        let units_at = |c: i64, r: i64| tiles.get(c, r);
        for r in row - reach..=row + reach {
            for c in column - reach..=column + reach {
                let (x, y) = lattice.centre_of_signed(c, r);
                if (x - point.0).hypot(y - point.1) <= radius_m
                    && is_frontier_cell(&units_at, c, r, wall_units)
                {
                    return true;
                }
            }
        }
        false
    }
}

/// Which cells count as touching.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Touching {
    Sides,
    AlsoCorners,
}

/// The cells of a `width × height` raster (row-major) that touch cell `index`.
fn neighbours(
    index: usize,
    width: usize,
    height: usize,
    touching: Touching,
) -> impl Iterator<Item = usize> {
    let (column, row) = ((index % width) as i64, (index / width) as i64);
    let offsets: &[(i64, i64)] = match touching {
        Touching::Sides => &[(-1, 0), (1, 0), (0, -1), (0, 1)],
        Touching::AlsoCorners => &[
            (-1, -1),
            (0, -1),
            (1, -1),
            (-1, 0),
            (1, 0),
            (-1, 1),
            (0, 1),
            (1, 1),
        ],
    };
    offsets.iter().filter_map(move |(dx, dy)| {
        let (c, r) = (column + dx, row + dy);
        (c >= 0 && r >= 0 && c < width as i64 && r < height as i64)
            .then(|| r as usize * width + c as usize)
    })
}

/// The frontier cell of the module's page: observed, not a wall, and beside a cell never
/// observed. `units_at` gives a cell's log-odds units, 0 where nothing is known.
fn is_frontier_cell(
    units_at: &impl Fn(i64, i64) -> i8,
    column: i64,
    row: i64,
    wall_units: i16,
) -> bool {
    let units = i16::from(units_at(column, row));
    units != 0
        && units < wall_units
        && [(-1, 0), (1, 0), (0, -1), (0, 1)]
            .iter()
            .any(|(dx, dy)| units_at(column + dx, row + dy) == 0)
}

/// How far from a frontier's target the robot may stand to look past it.
const APPROACH_WITHIN_M: f64 = 1.0;

/// The cells of the dense `units` that are free and at least `clearance_m` from any cell
/// that is not (or from the grid's edge): where the robot's centre may go. A breadth-first
/// distance from the cells that are not free, 8-connected, which is within a few percent
/// of the Euclidean distance at these ranges.
fn room_for(units: &[i8], free_units: i16, geometry: &GridGeometry, clearance_m: f64) -> Vec<bool> {
    let (width, height) = (geometry.width_cells, geometry.height_cells);
    let needed = (clearance_m / geometry.resolution_m).ceil().max(0.0) as u32;
    let mut distance = vec![u32::MAX; units.len()];
    let mut queue = std::collections::VecDeque::new();
    for (index, unit) in units.iter().enumerate() {
        let (column, row) = (index % width, index / width);
        let edge = column == 0 || row == 0 || column + 1 == width || row + 1 == height;
        if i16::from(*unit) >= free_units || edge {
            distance[index] = 0;
            queue.push_back(index);
        }
    }
    while let Some(index) = queue.pop_front() {
        let next_distance = distance[index] + 1;
        if next_distance > needed {
            continue;
        }
        for next in neighbours(index, width, height, Touching::AlsoCorners) {
            if distance[next] > next_distance {
                distance[next] = next_distance;
                queue.push_back(next);
            }
        }
    }
    distance.into_iter().map(|d| d >= needed && d > 0).collect()
}

/// A breadth-first wavefront over `room`, side to side, from the room cell nearest
/// `point` (within a metre): for each cell, the cell it came from plus one (0: not
/// reached; the seed points to itself), and its distance in steps.
fn wavefront(room: &[bool], geometry: &GridGeometry, point: (f64, f64)) -> (Vec<u32>, Vec<u32>) {
    let (width, height) = (geometry.width_cells, geometry.height_cells);
    let mut came_from = vec![0_u32; room.len()];
    let mut steps = vec![u32::MAX; room.len()];
    let Some(seed) = nearest_reached(geometry, point, APPROACH_WITHIN_M, &|index| room[index])
    else {
        return (came_from, steps);
    };
    came_from[seed] = seed as u32 + 1;
    steps[seed] = 0;
    let mut queue = std::collections::VecDeque::from([seed]);
    while let Some(index) = queue.pop_front() {
        for next in neighbours(index, width, height, Touching::Sides) {
            if room[next] && came_from[next] == 0 {
                came_from[next] = index as u32 + 1;
                steps[next] = steps[index] + 1;
                queue.push_back(next);
            }
        }
    }
    (came_from, steps)
}

/// The cell nearest `point` within `radius_m` for which `wanted` holds.
fn nearest_reached(
    geometry: &GridGeometry,
    point: (f64, f64),
    radius_m: f64,
    wanted: &dyn Fn(usize) -> bool,
) -> Option<usize> {
    let (column, row) = geometry.signed_cell_of(point.0, point.1)?;
    let reach = (radius_m / geometry.resolution_m).ceil() as i64;
    let mut best: Option<(i64, usize)> = None;
    for r in row - reach..=row + reach {
        for c in column - reach..=column + reach {
            let Some(cell) = geometry.cell_at(c, r) else {
                continue;
            };
            let index = geometry.index_of(cell);
            let d2 = (c - column).pow(2) + (r - row).pow(2);
            if d2 > reach * reach || !wanted(index) {
                continue;
            }
            if best.is_none_or(|(best_d2, best_index)| (d2, index) < (best_d2, best_index)) {
                best = Some((d2, index));
            }
        }
    }
    best.map(|(_, index)| index)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::GridConfig;
    use mage_robot::Pose2D;

    fn grid() -> EvidenceGrid {
        EvidenceGrid::new(&GridConfig::default(), &Pose2D::identity()).expect("valid")
    }

    #[test]
    fn an_open_room_edge_is_a_frontier_and_walls_are_not() {
        let mut grid = grid();
        // A free room 4 × 2 m, walled north and south, open east and west.
        grid.fill_rectangle((0.0, 0.0), (4.0, 2.0), 0.1);
        grid.fill_rectangle((0.0, 2.0), (4.0, 2.1), 0.9);
        grid.fill_rectangle((0.0, -0.1), (4.0, 0.0), 0.9);
        let rule = FrontierRule::default();
        let mut found = grid.frontiers(&rule);
        found.sort_by(|a, b| a.centroid.0.total_cmp(&b.centroid.0));
        assert_eq!(found.len(), 2, "{found:?}");
        for (frontier, x_m) in found.iter().zip([0.025, 3.975]) {
            assert!((frontier.target.0 - x_m).abs() < 0.06, "{frontier:?}");
            assert!((frontier.target.1 - 1.0).abs() < 0.1, "{frontier:?}");
            assert_eq!(frontier.cells, 40, "{frontier:?}");
            assert!((frontier.length_m(0.05) - 2.0).abs() < 1e-9);
        }
        assert!(grid.has_frontier_near((4.0, 1.0), 0.2, &rule));
        assert!(!grid.has_frontier_near((2.0, 1.0), 0.5, &rule));
        // Close the east end: one frontier is left.
        grid.fill_rectangle((4.0, -0.1), (4.1, 2.1), 0.9);
        assert_eq!(grid.frontiers(&rule).len(), 1);
        grid.fill_rectangle((-0.1, -0.1), (0.0, 2.1), 0.9);
        assert!(grid.frontiers(&rule).is_empty(), "a closed room has none");
    }

    #[test]
    fn small_gaps_are_not_frontiers() {
        let mut grid = grid();
        grid.fill_rectangle((0.0, 0.0), (3.0, 3.0), 0.1);
        // A hole of 3 × 3 unknown cells inside the free space: 12 frontier cells round it.
        grid.fill_rectangle((1.0, 1.0), (1.15, 1.15), 0.5);
        let walls = [((0.0, 3.0), (3.0, 3.1)), ((0.0, -0.1), (3.0, 0.0))];
        for (from, to) in walls {
            grid.fill_rectangle(from, to, 0.9);
        }
        grid.fill_rectangle((-0.1, -0.1), (0.0, 3.1), 0.9);
        grid.fill_rectangle((3.0, -0.1), (3.1, 3.1), 0.9);
        let rule = FrontierRule {
            min_cells: 13,
            ..FrontierRule::default()
        };
        assert!(grid.frontiers(&rule).is_empty());
        let rule = FrontierRule {
            min_cells: 12,
            ..FrontierRule::default()
        };
        assert_eq!(grid.frontiers(&rule).len(), 1);
    }

    #[test]
    fn a_weak_arc_is_a_frontier_and_a_certain_wall_is_not() {
        let mut grid = grid();
        grid.fill_rectangle((0.0, 0.0), (2.0, 2.0), 0.1);
        // Ringed by certain walls but for a weak arc along the east side.
        grid.fill_rectangle((-0.1, -0.1), (2.1, 0.0), 0.9);
        grid.fill_rectangle((-0.1, 2.0), (2.1, 2.1), 0.9);
        grid.fill_rectangle((-0.1, -0.1), (0.0, 2.1), 0.9);
        grid.fill_rectangle((2.0, 0.0), (2.1, 2.0), 0.55);
        let rule = FrontierRule::default();
        let found = grid.frontiers(&rule);
        assert_eq!(found.len(), 1, "{found:?}");
        assert!(
            (found[0].target.0 - 2.075).abs() < 1e-9,
            "the arc's outer edge: {found:?}"
        );
        // Seen again and again, the arc becomes a wall.
        grid.fill_rectangle((2.0, 0.0), (2.1, 2.0), 0.8);
        assert!(grid.frontiers(&rule).is_empty());
    }

    #[test]
    fn a_frontier_beyond_a_wall_is_out_of_reach() {
        let mut grid = grid();
        // Two free rooms side by side, a certain wall between; each open to the north.
        grid.fill_rectangle((0.0, 0.0), (2.0, 2.0), 0.1);
        grid.fill_rectangle((2.1, 0.0), (4.0, 2.0), 0.1);
        grid.fill_rectangle((2.0, -0.1), (2.1, 2.0), 0.9);
        grid.fill_rectangle((-0.1, -0.1), (4.1, 0.0), 0.9);
        grid.fill_rectangle((-0.1, 0.0), (0.0, 2.0), 0.9);
        grid.fill_rectangle((4.0, 0.0), (4.1, 2.0), 0.9);
        let rule = FrontierRule::default();
        assert_eq!(grid.frontiers(&rule).len(), 2);
        let reachable = |search: &FrontierSearch| -> Vec<Frontier> {
            search
                .frontiers
                .iter()
                .filter(|frontier| frontier.approach.is_some())
                .copied()
                .collect()
        };
        let search = grid.search_frontiers(&rule, (1.0, 1.0), 0.3);
        let from_west = reachable(&search);
        assert_eq!(from_west.len(), 1, "{from_west:?}");
        assert!(from_west[0].target.0 < 2.0, "{from_west:?}");
        // The approach has room for the robot, and the way there runs through free space.
        let approach = from_west[0].approach.expect("in reach");
        assert!(approach.1 <= 1.75 && approach.0 >= 0.25, "{approach:?}");
        let path = search.path_to(approach).expect("a way there");
        let first = path.first().copied().expect("a cell");
        assert!(
            (first.0 - 1.0).abs() < 0.1 && (first.1 - 1.0).abs() < 0.1,
            "{first:?}"
        );
        assert!(path.iter().all(|(x, _)| *x < 2.0), "stays in the west room");
        let path_m = from_west[0].path_m.expect("in reach");
        assert!((path_m - 0.05 * (path.len() - 1) as f64).abs() < 1e-9);
        // From a spot inside the wall, the nearest cell with room starts the search.
        assert_eq!(
            reachable(&grid.search_frontiers(&rule, (2.05, 1.0), 0.3)).len(),
            1
        );
        // From far off in the unknown, nothing is reachable.
        assert!(reachable(&grid.search_frontiers(&rule, (10.0, 10.0), 0.3)).is_empty());
        // A door 20 cm wide in the wall: a robot that needs 30 cm of room on each side
        // does not fit through, one that needs 5 cm does.
        grid.fill_rectangle((2.0, 0.9), (2.1, 1.1), 0.1);
        assert_eq!(
            reachable(&grid.search_frontiers(&rule, (0.5, 1.0), 0.3)).len(),
            1
        );
        assert_eq!(
            reachable(&grid.search_frontiers(&rule, (0.5, 1.0), 0.05)).len(),
            2
        );
    }

    #[test]
    fn a_bad_rule_is_refused() {
        for p in [0.0, 0.5, 0.9, f64::NAN] {
            let rule = FrontierRule {
                free_below_probability: p,
                ..FrontierRule::default()
            };
            assert!(rule.validate().is_err(), "{p}");
        }
        for wall in [0.5, 1.0, 0.2, f64::NAN] {
            let rule = FrontierRule {
                wall_above_probability: wall,
                ..FrontierRule::default()
            };
            assert!(rule.validate().is_err(), "{wall}");
        }
        assert!(FrontierRule::default().validate().is_ok());
    }
}
