//! Line tracing: is there a clear straight corridor between two points? The tight-string
//! topological map asks this several times a second.

use crate::error::GridError;
use crate::geometry::GridGeometry;
use crate::grid::EvidenceGrid;
use crate::model::LOG_ODDS_UNITS_PER_NAT;
use serde::{Deserialize, Serialize};

/// How never-observed cells count in a corridor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum UnknownCells {
    /// Unknown cells do not block (the default). The string is dragged behind the robot
    /// through space it has just crossed, so its corridors run through mapped space; but
    /// a 55° sonar leaves gaps of unknown cells even there, and requiring known-free
    /// cells would break the string on every gap and litter the graph with nodes.
    Clear,
    /// Unknown cells block: only corridors through observed space are clear.
    Blocked,
}

/// When a corridor counts as clear.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CorridorRule {
    /// A cell more likely occupied than this blocks (default 0.65, the ROS
    /// `occupied_thresh`, the same line the PGM export draws walls at).
    pub blocked_above_probability: f64,
    pub unknown: UnknownCells,
}

impl Default for CorridorRule {
    fn default() -> Self {
        Self {
            blocked_above_probability: 0.65,
            unknown: UnknownCells::Clear,
        }
    }
}

impl CorridorRule {
    /// # Errors
    /// A threshold outside (0, 1).
    pub fn validate(&self) -> Result<(), GridError> {
        let p = self.blocked_above_probability;
        if p > 0.0 && p < 1.0 {
            Ok(())
        } else {
            Err(GridError::InvalidConfig {
                field: "blocked_above_probability",
                expected: "in (0, 1)",
                value: p,
            })
        }
    }
}

impl EvidenceGrid {
    /// True if a robot `width_m` wide could drive straight from `from` to `to` (map-frame
    /// metres) without meeting a blocked cell, under the grid's [`CorridorRule`].
    ///
    /// The corridor is the capsule a round robot sweeps: every cell whose centre lies
    /// within `width_m / 2` plus half a cell of the segment. The half-cell margin makes
    /// even a zero-width trace catch every cell the segment crosses. A corridor leaving
    /// the grid is not clear, and neither is one given a NaN.
    #[must_use]
    pub fn is_clear_corridor(&self, from: (f64, f64), to: (f64, f64), width_m: f64) -> bool {
        self.is_clear_corridor_with(from, to, width_m, &self.corridor)
    }

    /// [`EvidenceGrid::is_clear_corridor`] under another rule.
    #[must_use]
    pub fn is_clear_corridor_with(
        &self,
        from: (f64, f64),
        to: (f64, f64),
        width_m: f64,
        rule: &CorridorRule,
    ) -> bool {
        let p = rule.blocked_above_probability.clamp(1.0e-6, 1.0 - 1.0e-6);
        // For integer units, `units > t` is `units > floor(t)`.
        let threshold_units = ((p / (1.0 - p)).ln() * LOG_ODDS_UNITS_PER_NAT).floor() as i16;
        let unknown_blocks = rule.unknown == UnknownCells::Blocked;
        let lattice = self.lattice();
        let (width, height) = (lattice.width_cells as i64, lattice.height_cells as i64);
        let tiles = self.tiles();
        for_each_corridor_row(lattice, from, to, width_m, |row, first, last| {
            if row < 0 || row >= height || first < 0 || last >= width {
                return false;
            }
            tiles.visit_row(row, first, last, |stretch| match stretch {
                Some(span) => !span.iter().any(|units| {
                    i16::from(*units) > threshold_units || (unknown_blocks && *units == 0)
                }),
                None => !unknown_blocks,
            })
        })
    }
}

/// Calls `visit(row, first_column, last_column)` for every grid row the corridor crosses
/// (signed indices, possibly outside the grid; `first_column <= last_column`), until
/// `visit` returns false. The corridor is every cell whose centre lies within
/// `width_m / 2` plus half a cell of the segment. Returns false if it was stopped, or
/// if the input was not finite.
fn for_each_corridor_row(
    geometry: &GridGeometry,
    from: (f64, f64),
    to: (f64, f64),
    width_m: f64,
    mut visit: impl FnMut(i64, i64, i64) -> bool,
) -> bool {
    let finite = [from.0, from.1, to.0, to.1, width_m]
        .iter()
        .all(|v| v.is_finite());
    if !finite || width_m < 0.0 {
        return false;
    }
    let resolution_m = geometry.resolution_m;
    let radius_m = width_m / 2.0 + resolution_m / 2.0;
    let first_index = |low: f64, origin: f64| ((low - origin) / resolution_m - 0.5).ceil() as i64;
    let last_index = |high: f64, origin: f64| ((high - origin) / resolution_m - 0.5).floor() as i64;
    let first_row = first_index(from.1.min(to.1) - radius_m, geometry.origin_y_m);
    let last_row = last_index(from.1.max(to.1) + radius_m, geometry.origin_y_m);
    for row in first_row..=last_row {
        let (_, y_m) = geometry.centre_of_signed(0, row);
        let Some((min_x_m, max_x_m)) = capsule_row_span(from, to, radius_m, y_m) else {
            continue;
        };
        let first = first_index(min_x_m, geometry.origin_x_m);
        let last = last_index(max_x_m, geometry.origin_x_m);
        if first <= last && !visit(row, first, last) {
            return false;
        }
    }
    true
}

/// Every cell of the corridor, one at a time (`None` outside the grid): the row scan
/// unrolled, for the tests.
#[cfg(test)]
fn for_each_corridor_cell(
    geometry: &GridGeometry,
    from: (f64, f64),
    to: (f64, f64),
    width_m: f64,
    mut visit: impl FnMut(Option<crate::geometry::Cell>) -> bool,
) -> bool {
    for_each_corridor_row(geometry, from, to, width_m, |row, first, last| {
        (first..=last).all(|column| visit(geometry.cell_at(column, row)))
    })
}

/// The x-interval where the horizontal line at `y_m` meets the capsule of `radius_m`
/// around the segment `a`–`b`. The capsule is convex, so its section is one interval: the
/// hull of the sections of its two end discs and of its middle strip.
fn capsule_row_span(a: (f64, f64), b: (f64, f64), radius_m: f64, y_m: f64) -> Option<(f64, f64)> {
    let mut span: Option<(f64, f64)> = None;
    let mut include = |low: f64, high: f64| {
        if low <= high {
            span = Some(span.map_or((low, high), |(l, h)| (l.min(low), h.max(high))));
        }
    };
    for centre in [a, b] {
        let dy = y_m - centre.1;
        if dy.abs() <= radius_m {
            let half = (radius_m * radius_m - dy * dy).sqrt();
            include(centre.0 - half, centre.0 + half);
        }
    }
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let length = dx.hypot(dy);
    if length > 0.0 {
        let (ux, uy) = (dx / length, dy / length);
        // Along the segment: s = ux·(x − ax) + uy·(y − ay) ∈ [0, length];
        // across it:        t = −uy·(x − ax) + ux·(y − ay) ∈ [−radius, radius].
        let along = solve_linear(ux, uy * (y_m - a.1) - ux * a.0, 0.0, length);
        let across = solve_linear(-uy, ux * (y_m - a.1) + uy * a.0, -radius_m, radius_m);
        if let (Some((l1, h1)), Some((l2, h2))) = (along, across) {
            include(l1.max(l2), h1.min(h2));
        }
    }
    span
}

/// The x-interval where `slope·x + offset ∈ [low, high]`, `None` if empty; an unbounded
/// interval when the slope is zero and the offset lies inside.
fn solve_linear(slope: f64, offset: f64, low: f64, high: f64) -> Option<(f64, f64)> {
    if slope.abs() < 1.0e-12 {
        return (low..=high)
            .contains(&offset)
            .then_some((f64::NEG_INFINITY, f64::INFINITY));
    }
    let (x1, x2) = ((low - offset) / slope, (high - offset) / slope);
    Some((x1.min(x2), x1.max(x2)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Cell;
    use crate::grid::GridConfig;
    use mage_robot::Pose2D;
    use proptest::prelude::*;

    fn grid() -> EvidenceGrid {
        let config = GridConfig {
            max_width_m: 4.0,
            max_height_m: 4.0,
            ..GridConfig::default()
        };
        // Cells span −2 .. 2 m on both axes, every tile of them allocated, so that the
        // grid's geometry is its whole lattice.
        let mut grid = EvidenceGrid::new(&config, &Pose2D::identity()).expect("valid");
        grid.fill_rectangle((-2.0, -2.0), (2.0, 2.0), 0.5);
        assert_eq!(grid.geometry(), grid.lattice());
        grid
    }

    fn segment_distance(p: (f64, f64), a: (f64, f64), b: (f64, f64)) -> f64 {
        let (dx, dy) = (b.0 - a.0, b.1 - a.1);
        let length_sq = dx * dx + dy * dy;
        let t = if length_sq == 0.0 {
            0.0
        } else {
            (((p.0 - a.0) * dx + (p.1 - a.1) * dy) / length_sq).clamp(0.0, 1.0)
        };
        (p.0 - a.0 - t * dx).hypot(p.1 - a.1 - t * dy)
    }

    #[test]
    fn an_empty_map_is_clear_and_a_wall_across_blocks() {
        let mut grid = grid();
        assert!(grid.is_clear_corridor((-1.5, 0.0), (1.5, 0.3), 0.5));
        grid.fill_rectangle((0.0, -2.0), (0.05, 2.0), 0.95);
        assert!(!grid.is_clear_corridor((-1.5, 0.0), (1.5, 0.3), 0.5));
        assert!(!grid.is_clear_corridor((-1.5, 0.0), (1.5, 0.3), 0.0));
        // Parallel to the wall, far enough from it.
        assert!(grid.is_clear_corridor((-1.0, -1.5), (-1.0, 1.5), 0.5));
    }

    #[test]
    fn width_matters_next_to_a_pillar() {
        let mut grid = grid();
        grid.fill_rectangle((0.0, 0.3), (0.1, 0.4), 0.95);
        // A thin line passes 0.3 m below the pillar; a half-metre robot does not.
        assert!(grid.is_clear_corridor((-1.0, 0.0), (1.0, 0.0), 0.1));
        assert!(!grid.is_clear_corridor((-1.0, 0.0), (1.0, 0.0), 0.7));
    }

    #[test]
    fn leaving_the_grid_or_nan_is_not_clear() {
        let grid = grid();
        assert!(!grid.is_clear_corridor((0.0, 0.0), (2.5, 0.0), 0.1));
        assert!(!grid.is_clear_corridor((0.0, f64::NAN), (1.0, 0.0), 0.1));
        assert!(!grid.is_clear_corridor((0.0, 0.0), (1.0, 0.0), -1.0));
    }

    #[test]
    fn unknown_cells_block_only_when_the_rule_says_so() {
        let mut grid = grid();
        grid.fill_rectangle((-1.0, -0.5), (1.0, 0.5), 0.1);
        let strict = CorridorRule {
            unknown: UnknownCells::Blocked,
            ..CorridorRule::default()
        };
        assert!(grid.is_clear_corridor_with((-0.5, 0.0), (0.5, 0.0), 0.3, &strict));
        assert!(!grid.is_clear_corridor_with((-0.5, 0.0), (0.5, 0.8), 0.3, &strict));
        assert!(grid.is_clear_corridor((-0.5, 0.0), (0.5, 0.8), 0.3));
        // A cell just under the threshold does not block; just over, it does. (The cell
        // of (0, 0) has its centre at (0.025, 0.025), on the traced line.)
        let cell = grid.geometry().cell_of(0.0, 0.0).expect("inside");
        grid.set_probability(cell, 0.6);
        assert!(grid.is_clear_corridor((-0.5, 0.025), (0.5, 0.025), 0.0));
        grid.set_probability(cell, 0.7);
        assert!(!grid.is_clear_corridor((-0.5, 0.025), (0.5, 0.025), 0.0));
    }

    proptest! {
        #[test]
        fn a_corridor_is_clear_exactly_when_no_cell_within_reach_blocks(
            ax in -1.9..1.9f64, ay in -1.9..1.9f64, bx in -1.9..1.9f64, by in -1.9..1.9f64,
            width in 0.0..0.6f64,
            walls in proptest::collection::vec((0usize..80, 0usize..80, 0.0..1.0f64), 0..40),
        ) {
            let mut grid = grid();
            for (column, row, p) in &walls {
                grid.set_probability(Cell { column: *column, row: *row }, *p);
            }
            let g = *grid.geometry();
            let radius = width / 2.0 + g.resolution_m / 2.0;
            let mut knife_edge = false;
            let mut blocked = false;
            for row in -10i64..90 {
                for column in -10i64..90 {
                    let d = segment_distance(g.centre_of_signed(column, row), (ax, ay), (bx, by));
                    knife_edge |= (d - radius).abs() < 1e-9;
                    if d < radius {
                        let cell = g.cell_at(column, row);
                        blocked |= cell.and_then(|cell| grid.probability(cell)).is_none_or(|p| p > 0.65);
                    }
                }
            }
            prop_assume!(!knife_edge);
            prop_assert_eq!(grid.is_clear_corridor((ax, ay), (bx, by), width), !blocked);
        }

        #[test]
        fn the_row_scan_visits_exactly_the_capsule(
            ax in -2.5..2.5f64, ay in -2.5..2.5f64, bx in -2.5..2.5f64, by in -2.5..2.5f64,
            width in 0.0..1.0f64,
        ) {
            let g = *grid().geometry();
            let mut visited = Vec::new();
            let mut outside = 0usize;
            for_each_corridor_cell(&g, (ax, ay), (bx, by), width, |cell| {
                match cell { Some(cell) => visited.push(cell), None => outside += 1 }
                true
            });
            visited.sort();
            let radius = width / 2.0 + g.resolution_m / 2.0;
            let mut expected = Vec::new();
            let mut expected_outside = 0usize;
            for row in -70i64..150 {
                for column in -70i64..150 {
                    let centre = g.centre_of_signed(column, row);
                    let d = segment_distance(centre, (ax, ay), (bx, by));
                    // Skip knife-edge cells where rounding may go either way.
                    if (d - radius).abs() < 1e-9 { continue; }
                    if d < radius {
                        match g.cell_at(column, row) {
                            Some(cell) => expected.push(cell),
                            None => expected_outside += 1,
                        }
                    }
                }
            }
            expected.sort();
            let visited_set: std::collections::BTreeSet<_> = visited.iter().copied().collect();
            prop_assert_eq!(visited_set.len(), visited.len(), "a cell visited twice");
            for cell in &expected {
                prop_assert!(visited_set.contains(cell), "missed {:?}", cell);
            }
            prop_assert!(visited.len() <= expected.len() + 2 * (g.width_cells));
            for cell in &visited {
                let d = segment_distance(g.centre_of(*cell), (ax, ay), (bx, by));
                prop_assert!(d <= radius + 1e-9, "{:?} at {}", cell, d);
            }
            prop_assert!(outside >= expected_outside);
        }
    }
}
