//! How good is a map? Scores against a ground-truth occupancy.

use crate::error::GridError;
use crate::grid::EvidenceGrid;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// A map cell more likely occupied than this counts as occupied in the scores.
pub const OCCUPIED_ABOVE: f64 = 0.65;
/// A map cell less likely occupied than this counts as free in the scores.
pub const FREE_BELOW: f64 = 0.35;
/// A wall found within this distance of where it truly is counts as found.
pub const WALL_TOLERANCE_M: f64 = 0.10;

/// The raster on which ground truth is sampled: cell centres from the minimum corner,
/// `resolution_m` apart, up to the maximum corner.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TruthRaster {
    pub min_x_m: f64,
    pub min_y_m: f64,
    pub max_x_m: f64,
    pub max_y_m: f64,
    pub resolution_m: f64,
}

/// Scores of a map against ground truth. Each share is in `[0, 1]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MapQuality {
    /// Share of the truly free cells reachable from the start (4-connected) that the map
    /// calls free (below [`FREE_BELOW`]).
    pub coverage: f64,
    /// Share of map-occupied cells (above [`OCCUPIED_ABOVE`]) that lie within
    /// [`WALL_TOLERANCE_M`] of a truly occupied cell; 1 when the map has none.
    pub wall_precision: f64,
    /// Share of the true wall cells facing reachable free space that have a
    /// map-occupied cell within [`WALL_TOLERANCE_M`].
    pub wall_recall: f64,
    /// Mean of `−log₂ p(true state)` over the observed cells (map log-odds not zero):
    /// 0 is perfect, 1 is what an unknown cell would score, more is confidently wrong.
    /// 1 when nothing has been observed.
    pub log_loss_bits: f64,
    /// Cells of the truth raster scored.
    pub cells: usize,
    /// Of which the map had observed.
    pub observed_cells: usize,
    pub resolution_m: f64,
}

/// Scores `grid` against the ground truth `occupied(x_m, y_m)` sampled on `raster`, with
/// reachability counted from `start` (map frame). The map is read at each raster cell's
/// centre; points off the map read as unknown.
///
/// # Errors
/// An empty or non-finite raster, or a start outside it or inside a wall.
pub fn map_quality(
    grid: &EvidenceGrid,
    occupied: impl Fn(f64, f64) -> bool,
    raster: &TruthRaster,
    start: (f64, f64),
) -> Result<MapQuality, GridError> {
    let res = raster.resolution_m;
    let columns = ((raster.max_x_m - raster.min_x_m) / res).round();
    let rows = ((raster.max_y_m - raster.min_y_m) / res).round();
    if !(res > 0.0 && columns >= 1.0 && rows >= 1.0 && columns * rows < 1.0e9) {
        return Err(GridError::BadGroundTruth(format!(
            "the raster {raster:?} is empty or too large"
        )));
    }
    let (columns, rows) = (columns as usize, rows as usize);
    let centre = |column: usize, row: usize| {
        (
            raster.min_x_m + (column as f64 + 0.5) * res,
            raster.min_y_m + (row as f64 + 0.5) * res,
        )
    };
    let mut truth = Vec::with_capacity(columns * rows);
    let mut map = Vec::with_capacity(columns * rows);
    for row in 0..rows {
        for column in 0..columns {
            let (x, y) = centre(column, row);
            truth.push(occupied(x, y));
            map.push(grid.geometry().cell_of(x, y).and_then(|cell| {
                let units = grid.units(cell)?;
                (units != 0).then(|| grid.probability(cell)).flatten()
            }));
        }
    }
    let start_column = ((start.0 - raster.min_x_m) / res).floor();
    let start_row = ((start.1 - raster.min_y_m) / res).floor();
    if !(start_column >= 0.0
        && start_row >= 0.0
        && start_column < columns as f64
        && start_row < rows as f64)
    {
        return Err(GridError::BadGroundTruth(format!(
            "start {start:?} lies outside the raster"
        )));
    }
    let start_index = start_row as usize * columns + start_column as usize;
    if truth[start_index] {
        return Err(GridError::BadGroundTruth(format!(
            "start {start:?} lies inside a wall"
        )));
    }

    let neighbours = |index: usize| {
        let (column, row) = (index % columns, index / columns);
        let mut out = [None; 4];
        if column > 0 {
            out[0] = Some(index - 1);
        }
        if column + 1 < columns {
            out[1] = Some(index + 1);
        }
        if row > 0 {
            out[2] = Some(index - columns);
        }
        if row + 1 < rows {
            out[3] = Some(index + columns);
        }
        out.into_iter().flatten()
    };
    let mut reachable = vec![false; truth.len()];
    reachable[start_index] = true;
    let mut queue = VecDeque::from([start_index]);
    while let Some(index) = queue.pop_front() {
        for next in neighbours(index) {
            if !truth[next] && !reachable[next] {
                reachable[next] = true;
                queue.push_back(next);
            }
        }
    }

    let reach = (WALL_TOLERANCE_M / res).floor() as i64;
    let offsets: Vec<(i64, i64)> = (-reach..=reach)
        .flat_map(|dy| (-reach..=reach).map(move |dx| (dx, dy)))
        .filter(|(dx, dy)| (*dx as f64).hypot(*dy as f64) * res <= WALL_TOLERANCE_M + 1.0e-9)
        .collect();
    let any_within = |index: usize, wanted: &dyn Fn(usize) -> bool| {
        let (column, row) = ((index % columns) as i64, (index / columns) as i64);
        offsets.iter().any(|(dx, dy)| {
            let (c, r) = (column + dx, row + dy);
            c >= 0
                && r >= 0
                && (c as usize) < columns
                && (r as usize) < rows
                && wanted(r as usize * columns + c as usize)
        })
    };
    let map_occupied = |index: usize| map[index].is_some_and(|p| p > OCCUPIED_ABOVE);

    let (mut free_total, mut free_found) = (0usize, 0usize);
    let (mut claimed, mut claimed_right) = (0usize, 0usize);
    let (mut walls, mut walls_found) = (0usize, 0usize);
    let (mut observed, mut loss_bits) = (0usize, 0.0);
    for index in 0..truth.len() {
        if reachable[index] {
            free_total += 1;
            if map[index].is_some_and(|p| p < FREE_BELOW) {
                free_found += 1;
            }
        }
        if map_occupied(index) {
            claimed += 1;
            if any_within(index, &|other| truth[other]) {
                claimed_right += 1;
            }
        }
        if truth[index] && neighbours(index).any(|next| reachable[next]) {
            walls += 1;
            if any_within(index, &map_occupied) {
                walls_found += 1;
            }
        }
        if let Some(p) = map[index] {
            observed += 1;
            let p_true = if truth[index] { p } else { 1.0 - p };
            loss_bits -= p_true.max(1.0e-12).log2();
        }
    }
    let share = |part: usize, whole: usize, empty: f64| {
        if whole == 0 {
            empty
        } else {
            part as f64 / whole as f64
        }
    };
    Ok(MapQuality {
        coverage: share(free_found, free_total, 0.0),
        wall_precision: share(claimed_right, claimed, 1.0),
        wall_recall: share(walls_found, walls, 0.0),
        log_loss_bits: if observed == 0 {
            1.0
        } else {
            loss_bits / observed as f64
        },
        cells: truth.len(),
        observed_cells: observed,
        resolution_m: res,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::GridConfig;
    use mage_robot::Pose2D;

    /// A 2 m square room; everything outside it is solid.
    fn room(x: f64, y: f64) -> bool {
        x.abs() > 1.0 || y.abs() > 1.0
    }

    fn raster() -> TruthRaster {
        TruthRaster {
            min_x_m: -1.5,
            min_y_m: -1.5,
            max_x_m: 1.5,
            max_y_m: 1.5,
            resolution_m: 0.05,
        }
    }

    #[test]
    fn a_hand_made_map_scores_what_was_drawn() {
        let config = GridConfig {
            max_width_m: 4.0,
            max_height_m: 4.0,
            ..GridConfig::default()
        };
        let mut grid = EvidenceGrid::new(&config, &Pose2D::identity()).expect("valid");
        // The western half of the room free, the east wall found, one false wall cell.
        assert_eq!(grid.fill_rectangle((-1.0, -1.0), (0.0, 1.0), 0.1), 800);
        assert_eq!(grid.fill_rectangle((1.0, -1.0), (1.05, 1.0), 0.9), 40);
        let spurious = grid.geometry().cell_of(0.01, 0.01).expect("inside");
        grid.set_probability(spurious, 0.9);

        let quality = map_quality(&grid, room, &raster(), (-0.5, 0.0)).expect("scorable");
        assert_eq!(quality.cells, 3600);
        assert_eq!(quality.observed_cells, 841);
        assert!((quality.coverage - 0.5).abs() < 1e-12, "{quality:?}");
        assert!(
            (quality.wall_precision - 40.0 / 41.0).abs() < 1e-12,
            "{quality:?}"
        );
        // 160 wall cells face the room; the east column (40) and the two cells of the
        // north and south walls nearest it (diagonal, 7 cm away) are found.
        assert!(
            (quality.wall_recall - 42.0 / 160.0).abs() < 1e-12,
            "{quality:?}"
        );
        let p_free = grid.probability_at(-0.5, 0.0).expect("inside");
        let p_wall = grid.probability_at(1.02, 0.0).expect("inside");
        let expected_bits =
            (800.0 * -(1.0 - p_free).log2() + 40.0 * -p_wall.log2() + -(1.0 - p_wall).log2())
                / 841.0;
        assert!(
            (quality.log_loss_bits - expected_bits).abs() < 1e-9,
            "{quality:?}"
        );
    }

    #[test]
    fn an_unknown_map_scores_nothing_and_one_bit() {
        let grid = EvidenceGrid::new(&GridConfig::default(), &Pose2D::identity()).expect("valid");
        let quality = map_quality(&grid, room, &raster(), (0.0, 0.0)).expect("scorable");
        assert_eq!(quality.coverage, 0.0);
        assert_eq!(quality.wall_recall, 0.0);
        assert_eq!(quality.wall_precision, 1.0);
        assert_eq!(quality.log_loss_bits, 1.0);
        assert_eq!(quality.observed_cells, 0);
    }

    #[test]
    fn a_start_in_a_wall_or_an_empty_raster_is_an_error() {
        let grid = EvidenceGrid::new(&GridConfig::default(), &Pose2D::identity()).expect("valid");
        assert!(map_quality(&grid, room, &raster(), (1.2, 0.0)).is_err());
        assert!(map_quality(&grid, room, &raster(), (9.0, 0.0)).is_err());
        let empty = TruthRaster {
            max_x_m: -1.5,
            ..raster()
        };
        assert!(map_quality(&grid, room, &empty, (0.0, 0.0)).is_err());
    }
}
