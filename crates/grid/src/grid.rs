//! The evidence grid itself: storage, configuration, and the raw beam and footprint
//! updates.

use crate::corridor::CorridorRule;
use crate::error::GridError;
use crate::geometry::{Cell, GridGeometry};
use crate::mapping::MappingRules;
use crate::model::{
    Applied, BeamModel, BeamTables, Clamp, LOG_ODDS_UNITS_PER_NAT, probability_to_units,
    units_to_probability,
};
use crate::tiles::{TILE_SIDE_CELLS, TileRect, Tiles, tile_of};
use mage_robot::Pose2D;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// How to build an [`EvidenceGrid`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GridConfig {
    /// Side of a square cell (paper: 5 cm).
    pub resolution_m: f64,
    /// The largest extent the grid may reach along map x, centred on the start. Memory
    /// is spent only on the tiles readings reach, so this is a bound, not a size: the
    /// default, 1 km, holds any building. Evidence beyond it is dropped and counted
    /// ([`EvidenceGrid::cells_off_lattice`]).
    pub max_width_m: f64,
    /// The same along map y.
    pub max_height_m: f64,
    /// The log-odds clamp, as probabilities: no cell gets more certain than this, so a
    /// door that opens can still be seen open after a while.
    pub min_probability: f64,
    pub max_probability: f64,
    pub sonar: BeamModel,
    pub infrared: BeamModel,
    pub rules: MappingRules,
    pub corridor: CorridorRule,
}

impl Default for GridConfig {
    fn default() -> Self {
        Self {
            resolution_m: 0.05,
            max_width_m: 1000.0,
            max_height_m: 1000.0,
            min_probability: 0.01,
            max_probability: 0.99,
            sonar: BeamModel::sonar(),
            infrared: BeamModel::infrared(),
            rules: MappingRules::default(),
            corridor: CorridorRule::default(),
        }
    }
}

/// Which kind of range sensor a reading comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum BeamKind {
    Sonar,
    Infrared,
}

/// A 2-D occupancy evidence grid (paper sections 2.3 and 3.8.1) that grows as the robot
/// sees more of the building.
///
/// Every cell starts at probability 0.5 ("unknown", drawn grey). Cells hold clamped
/// log-odds in `i8` fixed point ([`LOG_ODDS_UNITS_PER_NAT`] units per nat), in tiles of
/// [`TILE_SIDE_CELLS`] square allocated when a reading first reaches them, on a lattice
/// fixed at the start (see [`GridConfig::max_width_m`]). [`EvidenceGrid::geometry`] is the
/// rectangle the tiles span so far, which is what the exports and views draw. Cloning
/// copies pointers: the tiles and the beam tables are shared until written.
#[derive(Clone)]
pub struct EvidenceGrid {
    /// Every cell the grid may ever hold; the cells' coordinates are fixed by it.
    lattice: GridGeometry,
    /// The part of the lattice the allocated tiles span.
    view: GridGeometry,
    /// Columns and rows of the lattice before the view's first cell.
    view_offset: (i64, i64),
    tiles: Tiles,
    clamp: Clamp,
    cells_off_lattice: u64,
    sonar: Arc<BeamTables>,
    infrared: Arc<BeamTables>,
    pub(crate) rules: MappingRules,
    pub(crate) corridor: CorridorRule,
}

impl std::fmt::Debug for EvidenceGrid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EvidenceGrid")
            .field("geometry", &self.view)
            .field("tiles", &self.tiles.allocated())
            .field("observed_cells", &self.observed_cells())
            .field("rules", &self.rules)
            .field("corridor", &self.corridor)
            .finish_non_exhaustive()
    }
}

fn check_positive(field: &'static str, value: f64) -> Result<f64, GridError> {
    if value.is_finite() && value > 0.0 {
        Ok(value)
    } else {
        Err(GridError::InvalidConfig {
            field,
            expected: "positive and finite",
            value,
        })
    }
}

/// Lattices larger than this many cells are refused (a 1 km square at 5 cm).
const MAX_CELLS: usize = 400_000_000;

impl EvidenceGrid {
    /// An all-unknown grid whose lattice is centred on the start position (the map
    /// frame's axes; the start heading does not turn the grid). Only the start's tile
    /// holds memory.
    ///
    /// # Errors
    /// A configuration that cannot describe a grid or its sensors.
    pub fn new(config: &GridConfig, start_in_map: &Pose2D) -> Result<Self, GridError> {
        let resolution_m = check_positive("resolution_m", config.resolution_m)?;
        let width_m = check_positive("max_width_m", config.max_width_m)?;
        let height_m = check_positive("max_height_m", config.max_height_m)?;
        for (what, value) in [("start x", start_in_map.x_m), ("start y", start_in_map.y_m)] {
            if !value.is_finite() {
                return Err(GridError::NonFinite { what, value });
            }
        }
        let width_cells = (width_m / resolution_m).round().max(1.0);
        let height_cells = (height_m / resolution_m).round().max(1.0);
        if width_cells * height_cells > MAX_CELLS as f64 {
            return Err(GridError::InvalidConfig {
                field: "max_width_m × max_height_m",
                expected: "at most 4·10⁸ cells",
                value: width_cells * height_cells,
            });
        }
        let (width_cells, height_cells) = (width_cells as usize, height_cells as usize);
        if !(config.min_probability > 0.0
            && config.min_probability < 0.5
            && config.max_probability > 0.5
            && config.max_probability < 1.0)
        {
            return Err(GridError::InvalidConfig {
                field: "min_probability / max_probability",
                expected: "0 < min < 0.5 < max < 1",
                value: config.min_probability,
            });
        }
        config.rules.validate()?;
        config.corridor.validate()?;
        let sonar = BeamTables::new(
            config.sonar,
            resolution_m,
            config.rules.sonar_max_range_m,
            config.rules.no_echo_clear_m(),
        )?;
        let infrared = BeamTables::new(
            config.infrared,
            resolution_m,
            config.rules.infrared_max_range_m,
            config.rules.infrared_max_range_m,
        )?;
        let lattice = GridGeometry {
            width_cells,
            height_cells,
            resolution_m,
            origin_x_m: start_in_map.x_m - width_cells as f64 * resolution_m / 2.0,
            origin_y_m: start_in_map.y_m - height_cells as f64 * resolution_m / 2.0,
        };
        let mut grid = Self {
            lattice,
            view: lattice,
            view_offset: (0, 0),
            tiles: Tiles::new(width_cells, height_cells),
            clamp: Clamp {
                min_units: probability_to_units(config.min_probability),
                max_units: probability_to_units(config.max_probability),
            },
            cells_off_lattice: 0,
            sonar: Arc::new(sonar),
            infrared: Arc::new(infrared),
            rules: config.rules,
            corridor: config.corridor,
        };
        let (column, row) = grid
            .lattice_cell_of(start_in_map.x_m, start_in_map.y_m)
            .unwrap_or((0, 0));
        grid.tiles.window_mut(TileRect::of_cell(column, row));
        grid.refresh_view();
        Ok(grid)
    }

    /// The rectangle of the grid that holds cells so far: the bounding box of its tiles
    /// (clipped to the lattice). It grows, south and west as well as north and east, so a
    /// [`Cell`] names a cell only until the next update.
    #[must_use]
    pub fn geometry(&self) -> &GridGeometry {
        &self.view
    }

    /// Every cell the grid may ever hold (see [`GridConfig::max_width_m`]).
    #[must_use]
    pub fn lattice(&self) -> &GridGeometry {
        &self.lattice
    }

    #[must_use]
    pub fn rules(&self) -> &MappingRules {
        &self.rules
    }

    #[must_use]
    pub fn corridor_rule(&self) -> &CorridorRule {
        &self.corridor
    }

    fn refresh_view(&mut self) {
        let Some(bounds) = self.tiles.bounds() else {
            return;
        };
        let side = TILE_SIDE_CELLS as i64;
        let first_column = bounds.first_column * side;
        let first_row = bounds.first_row * side;
        let last_column = ((bounds.last_column + 1) * side).min(self.lattice.width_cells as i64);
        let last_row = ((bounds.last_row + 1) * side).min(self.lattice.height_cells as i64);
        let (origin_x_m, origin_y_m) = self.lattice.centre_of_signed(first_column, first_row);
        let half = self.lattice.resolution_m / 2.0;
        self.view = GridGeometry {
            width_cells: (last_column - first_column) as usize,
            height_cells: (last_row - first_row) as usize,
            resolution_m: self.lattice.resolution_m,
            origin_x_m: origin_x_m - half,
            origin_y_m: origin_y_m - half,
        };
        self.view_offset = (first_column, first_row);
    }

    /// Lattice coordinates of a point (possibly off the lattice), `None` for NaN.
    pub(crate) fn lattice_cell_of(&self, x_m: f64, y_m: f64) -> Option<(i64, i64)> {
        self.lattice.signed_cell_of(x_m, y_m)
    }

    fn lattice_of(&self, cell: Cell) -> Option<(i64, i64)> {
        (cell.column < self.view.width_cells && cell.row < self.view.height_cells).then(|| {
            (
                self.view_offset.0 + cell.column as i64,
                self.view_offset.1 + cell.row as i64,
            )
        })
    }

    pub(crate) fn tiles(&self) -> &Tiles {
        &self.tiles
    }

    /// The cells of [`EvidenceGrid::geometry`], row-major from its south-west corner, in
    /// log-odds units ([`LOG_ODDS_UNITS_PER_NAT`] per nat; 0 is unknown). Assembled from
    /// the tiles: for exports and views, not for loops.
    #[must_use]
    pub fn log_odds_units(&self) -> Vec<i8> {
        let (width, height) = (self.view.width_cells, self.view.height_cells);
        let mut cells = vec![0; width * height];
        let (first_column, first_row) = self.view_offset;
        let last_column = first_column + width as i64 - 1;
        for (row_index, row) in cells.chunks_mut(width.max(1)).enumerate() {
            let mut at = 0;
            self.tiles.visit_row(
                first_row + row_index as i64,
                first_column,
                last_column,
                |stretch| {
                    let stretch_len = match stretch {
                        Some(units) => {
                            row[at..at + units.len()].copy_from_slice(units);
                            units.len()
                        }
                        None => {
                            let column = first_column + at as i64;
                            let tile_end = (tile_of(column) + 1) * TILE_SIDE_CELLS as i64;
                            (tile_end.min(last_column + 1) - column) as usize
                        }
                    };
                    at += stretch_len;
                    true
                },
            );
        }
        cells
    }

    /// Bytes of cell storage: the allocated tiles.
    #[must_use]
    pub fn cell_bytes(&self) -> usize {
        self.tiles.allocated() * TILE_SIDE_CELLS * TILE_SIDE_CELLS * std::mem::size_of::<i8>()
    }

    /// Tiles holding memory.
    #[must_use]
    pub fn tile_count(&self) -> usize {
        self.tiles.allocated()
    }

    /// Bytes of the cells plus the shared beam tables once every heading has been used.
    #[must_use]
    pub fn total_bytes(&self) -> usize {
        self.cell_bytes() + self.sonar.full_size_bytes() + self.infrared.full_size_bytes()
    }

    /// Number of cells that have ever received evidence (log-odds not zero).
    #[must_use]
    pub fn observed_cells(&self) -> usize {
        self.tiles
            .iter()
            .map(|(_, tile)| tile.iter().filter(|units| **units != 0).count())
            .sum()
    }

    /// Cells of beams that fell off the lattice since the grid was made (see
    /// [`GridConfig::max_width_m`]): zero in any building the lattice holds.
    #[must_use]
    pub fn cells_off_lattice(&self) -> u64 {
        self.cells_off_lattice
    }

    /// The log-odds of a cell, in nats.
    #[must_use]
    pub fn log_odds(&self, cell: Cell) -> Option<f64> {
        self.units(cell)
            .map(|units| f64::from(units) / LOG_ODDS_UNITS_PER_NAT)
    }

    pub(crate) fn units(&self, cell: Cell) -> Option<i8> {
        let (column, row) = self.lattice_of(cell)?;
        Some(self.tiles.get(column, row))
    }

    /// The units at a map-frame point: unknown (0) where no reading has been, `None` off
    /// the lattice.
    pub(crate) fn units_at(&self, x_m: f64, y_m: f64) -> Option<i8> {
        let (column, row) = self.lattice_cell_of(x_m, y_m)?;
        self.tiles
            .on_lattice(column, row)
            .then(|| self.tiles.get(column, row))
    }

    /// The occupancy probability of a cell.
    #[must_use]
    pub fn probability(&self, cell: Cell) -> Option<f64> {
        self.units(cell).map(units_to_probability)
    }

    /// The occupancy probability at a map-frame point: 0.5 where nothing has been seen,
    /// `None` off the lattice.
    #[must_use]
    pub fn probability_at(&self, x_m: f64, y_m: f64) -> Option<f64> {
        self.units_at(x_m, y_m).map(units_to_probability)
    }

    /// Sets a cell's probability outright (clamped to the grid's limits): for maps drawn
    /// by hand, and tests.
    pub fn set_probability(&mut self, cell: Cell, probability: f64) {
        if let Some((column, row)) = self.lattice_of(cell) {
            self.set_lattice(column, row, probability);
            self.refresh_view();
        }
    }

    /// Sets the probability of the cell holding a map-frame point (clamped to the grid's
    /// limits), growing the grid to hold it; false off the lattice or for NaN. For maps
    /// loaded from a file.
    pub fn set_probability_at(&mut self, x_m: f64, y_m: f64, probability: f64) -> bool {
        let Some((column, row)) = self.lattice_cell_of(x_m, y_m) else {
            return false;
        };
        if !self.tiles.on_lattice(column, row) {
            return false;
        }
        self.set_lattice(column, row, probability);
        self.refresh_view();
        true
    }

    fn set_lattice(&mut self, column: i64, row: i64, probability: f64) {
        let units =
            probability_to_units(probability).clamp(self.clamp.min_units, self.clamp.max_units);
        self.tiles.set(column, row, units as i8);
    }

    /// Sets every cell whose centre lies in the map-frame rectangle to `probability`
    /// (growing the grid to hold them); returns how many cells it set.
    pub fn fill_rectangle(
        &mut self,
        (min_x_m, min_y_m): (f64, f64),
        (max_x_m, max_y_m): (f64, f64),
        probability: f64,
    ) -> usize {
        let g = self.lattice;
        let first = |low: f64, origin: f64| ((low - origin) / g.resolution_m - 0.5).ceil().max(0.0);
        let last = |high: f64, origin: f64, count: usize| {
            ((high - origin) / g.resolution_m - 0.5)
                .floor()
                .min(count as f64 - 1.0)
        };
        let (c0, c1) = (
            first(min_x_m, g.origin_x_m),
            last(max_x_m, g.origin_x_m, g.width_cells),
        );
        let (r0, r1) = (
            first(min_y_m, g.origin_y_m),
            last(max_y_m, g.origin_y_m, g.height_cells),
        );
        if !(c0 <= c1 && r0 <= r1) {
            return 0;
        }
        let mut count = 0;
        for row in r0 as i64..=r1 as i64 {
            for column in c0 as i64..=c1 as i64 {
                self.set_lattice(column, row, probability);
                count += 1;
            }
        }
        self.refresh_view();
        count
    }

    fn tables(&self, kind: BeamKind) -> &Arc<BeamTables> {
        match kind {
            BeamKind::Sonar => &self.sonar,
            BeamKind::Infrared => &self.infrared,
        }
    }

    /// The longest range the tables of a sensor kind cover.
    #[must_use]
    pub fn max_range_m(&self, kind: BeamKind) -> f64 {
        self.tables(kind).max_range_m()
    }

    /// Enters one beam with the optimized (stencil) update. `range_m` `None` is a no-echo
    /// reading, clearing the cone out to the rules' no-echo distance. No acceptance rules
    /// are applied here (see [`EvidenceGrid::enter_range_pair`]). Returns the number of
    /// grid cells the beam covered.
    ///
    /// # Errors
    /// A non-finite pose, or a range outside `0 ..= max_range_m(kind)`.
    pub fn enter_beam(
        &mut self,
        kind: BeamKind,
        transducer_in_map: &Pose2D,
        range_m: Option<f64>,
    ) -> Result<usize, GridError> {
        let tables = Arc::clone(self.tables(kind));
        let beam = tables.beam(&self.lattice, transducer_in_map, range_m)?;
        let applied = tables.apply_stencil(&mut self.tiles, self.clamp, &beam);
        Ok(self.account(applied))
    }

    /// The same as [`EvidenceGrid::enter_beam`], computed the plain way: every cell of the
    /// wedge's bounding box with `sqrt`, `atan2` and the model in floating point. Gives
    /// the same cells, many times slower; kept as the oracle of the tests and benches.
    ///
    /// # Errors
    /// As [`EvidenceGrid::enter_beam`].
    pub fn enter_beam_reference(
        &mut self,
        kind: BeamKind,
        transducer_in_map: &Pose2D,
        range_m: Option<f64>,
    ) -> Result<usize, GridError> {
        let tables = Arc::clone(self.tables(kind));
        let beam = tables.beam(&self.lattice, transducer_in_map, range_m)?;
        let applied = tables.apply_reference(&mut self.tiles, self.clamp, &beam);
        Ok(self.account(applied))
    }

    fn account(&mut self, applied: Applied) -> usize {
        if applied.off_lattice > 0 {
            if self.cells_off_lattice == 0 {
                tracing::warn!(
                    lattice = ?self.lattice,
                    "the evidence grid reached the edge of its largest extent: evidence beyond it is dropped (GridConfig::max_width_m)"
                );
            }
            self.cells_off_lattice += applied.off_lattice as u64;
        }
        self.refresh_view();
        applied.touched
    }

    /// Enters the robot's own body as certainly empty (paper 3.8.1: "a robot-shaped blob
    /// of certainty"): every cell whose centre lies within `radius_m` of the robot's
    /// position is set to the clamp's minimum. Returns the number of cells set.
    pub fn enter_footprint(&mut self, robot_in_map: &Pose2D, radius_m: f64) -> usize {
        if !(robot_in_map.x_m.is_finite()
            && robot_in_map.y_m.is_finite()
            && radius_m.is_finite()
            && radius_m >= 0.0)
        {
            return 0;
        }
        let g = self.lattice;
        let Some((centre_column, centre_row)) =
            g.signed_cell_of(robot_in_map.x_m, robot_in_map.y_m)
        else {
            return 0;
        };
        let reach = (radius_m / g.resolution_m).ceil() as i64 + 1;
        let rect = TileRect {
            first_column: tile_of(centre_column - reach),
            first_row: tile_of(centre_row - reach),
            last_column: tile_of(centre_column + reach),
            last_row: tile_of(centre_row + reach),
        };
        let empty = self.clamp.min_units as i8;
        let mut window = self.tiles.window_mut(rect);
        let mut count = 0;
        for row in centre_row - reach..=centre_row + reach {
            for column in centre_column - reach..=centre_column + reach {
                let (x, y) = g.centre_of_signed(column, row);
                if (x - robot_in_map.x_m).hypot(y - robot_in_map.y_m) > radius_m {
                    continue;
                }
                if let Some(cell) = window.cell_mut(column, row) {
                    *cell = empty;
                    count += 1;
                }
            }
        }
        self.refresh_view();
        count
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small_config() -> GridConfig {
        GridConfig {
            max_width_m: 10.0,
            max_height_m: 10.0,
            ..GridConfig::default()
        }
    }

    #[test]
    fn a_new_grid_is_unknown_and_its_lattice_centred_on_the_start() {
        let grid = EvidenceGrid::new(&GridConfig::default(), &Pose2D::new(2.0, -1.0, 0.7))
            .expect("default config");
        assert_eq!(grid.lattice().width_cells, 20_000);
        assert!((grid.lattice().origin_x_m - (2.0 - 500.0)).abs() < 1e-9);
        // Only the start's tile holds memory, and it is what the grid spans so far.
        assert_eq!(grid.tile_count(), 1);
        assert_eq!(grid.geometry().width_cells, TILE_SIDE_CELLS);
        assert!(grid.geometry().cell_of(2.0, -1.0).is_some());
        assert!((grid.probability_at(2.0, -1.0).expect("inside") - 0.5).abs() < 1e-12);
        // Unknown anywhere on the lattice, nothing off it.
        assert!((grid.probability_at(300.0, 200.0).expect("on the lattice") - 0.5).abs() < 1e-12);
        assert!(grid.probability_at(502.01, -1.0).is_none());
        assert_eq!(grid.observed_cells(), 0);
    }

    #[test]
    fn memory_follows_the_area_seen_not_the_extent() {
        let mut grid =
            EvidenceGrid::new(&GridConfig::default(), &Pose2D::identity()).expect("valid");
        assert_eq!(grid.cell_bytes(), 4096);
        // A corridor 80 m long and 2 m wide, seen end to end.
        grid.fill_rectangle((-1.0, -1.0), (79.0, 1.0), 0.2);
        let seen_m2 = grid.observed_cells() as f64 * 0.05 * 0.05;
        assert!((seen_m2 - 160.0).abs() < 2.0, "{seen_m2}");
        // 25 tiles along, 2 across (the corridor straddles a tile boundary): 4 kB each.
        let bytes_per_m2 = grid.cell_bytes() as f64 / seen_m2;
        assert!(bytes_per_m2 < 1400.0, "{bytes_per_m2} bytes per m² seen");
        assert!(grid.geometry().width_m() >= 80.0 && grid.geometry().height_m() < 10.0);
        assert!(grid.total_bytes() < 4_000_000, "{}", grid.total_bytes());
        assert!((grid.probability_at(78.0, 0.5).expect("inside") - 0.2).abs() < 0.01);
    }

    #[test]
    fn the_grid_grows_west_and_south_and_keeps_what_it_had() {
        let mut grid =
            EvidenceGrid::new(&GridConfig::default(), &Pose2D::identity()).expect("valid");
        let profile = mage_robot::RobotProfile::magellan_pro();
        let east = Pose2D::new(40.0, 0.0, 0.0);
        grid.enter_footprint(&east, profile.body_radius_m);
        let (before_x, before_y) = (grid.geometry().origin_x_m, grid.geometry().origin_y_m);
        grid.enter_footprint(&Pose2D::new(-40.0, -30.0, 0.0), profile.body_radius_m);
        assert!(grid.geometry().origin_x_m < before_x - 39.0);
        assert!(grid.geometry().origin_y_m < before_y - 29.0);
        assert!(grid.probability_at(40.0, 0.0).expect("inside") < 0.02);
        assert!(grid.probability_at(-40.0, -30.0).expect("inside") < 0.02);
        assert_eq!(grid.tile_count(), 3, "start, east, south-west");
        let dense = grid.log_odds_units();
        let cell = grid.geometry().cell_of(40.0, 0.0).expect("inside");
        assert!(dense[grid.geometry().index_of(cell)] < 0);
        assert_eq!(grid.cells_off_lattice(), 0);
    }

    #[test]
    fn evidence_off_the_lattice_is_counted() {
        let mut grid = EvidenceGrid::new(&small_config(), &Pose2D::identity()).expect("valid");
        // A sonar 20 cm inside the east edge, facing out: most of its wedge is off.
        let touched = grid
            .enter_beam(BeamKind::Sonar, &Pose2D::new(4.8, 0.0, 0.0), Some(2.0))
            .expect("valid");
        assert!(touched > 0 && grid.cells_off_lattice() > 5 * touched as u64);
    }

    #[test]
    fn bad_configurations_are_errors_not_panics() {
        let origin = Pose2D::identity();
        for config in [
            GridConfig {
                resolution_m: 0.0,
                ..small_config()
            },
            GridConfig {
                max_width_m: f64::NAN,
                ..small_config()
            },
            GridConfig {
                min_probability: 0.7,
                ..small_config()
            },
            GridConfig {
                max_width_m: 1.0e6,
                max_height_m: 1.0e6,
                ..small_config()
            },
        ] {
            assert!(EvidenceGrid::new(&config, &origin).is_err(), "{config:?}");
        }
        let far = Pose2D {
            x_m: f64::INFINITY,
            y_m: 0.0,
            theta_rad: 0.0,
        };
        assert!(EvidenceGrid::new(&small_config(), &far).is_err());
    }

    #[test]
    fn the_footprint_is_a_certainly_empty_disc() {
        let mut grid = EvidenceGrid::new(&small_config(), &Pose2D::identity()).expect("valid");
        let set = grid.enter_footprint(&Pose2D::new(1.0, 1.0, 0.0), 0.25);
        // π r² / cell area ≈ 78.5 cells.
        assert!((70..=90).contains(&set), "{set}");
        let centre = grid.probability_at(1.0, 1.0).expect("inside");
        assert!(centre < 0.02, "{centre}");
        assert!(grid.probability_at(1.2, 1.0).expect("inside") < 0.02);
        assert!((grid.probability_at(1.3, 1.0).expect("inside") - 0.5).abs() < 1e-12);
        assert!((grid.probability_at(1.0, 0.7).expect("inside") - 0.5).abs() < 1e-12);
        assert_eq!(grid.observed_cells(), set);
    }

    #[test]
    fn beams_with_bad_input_are_refused() {
        let mut grid = EvidenceGrid::new(&small_config(), &Pose2D::identity()).expect("valid");
        let pose = Pose2D::new(0.0, 0.0, 0.0);
        assert!(grid.enter_beam(BeamKind::Sonar, &pose, Some(3.5)).is_err());
        assert!(grid.enter_beam(BeamKind::Sonar, &pose, Some(-0.1)).is_err());
        assert!(
            grid.enter_beam(BeamKind::Sonar, &pose, Some(f64::NAN))
                .is_err()
        );
        let nan_pose = Pose2D {
            x_m: f64::NAN,
            y_m: 0.0,
            theta_rad: 0.0,
        };
        assert!(
            grid.enter_beam(BeamKind::Sonar, &nan_pose, Some(1.0))
                .is_err()
        );
        assert_eq!(grid.observed_cells(), 0);
    }

    #[test]
    fn fill_rectangle_sets_the_cells_whose_centres_are_inside() {
        let mut grid = EvidenceGrid::new(&small_config(), &Pose2D::identity()).expect("valid");
        let count = grid.fill_rectangle((0.0, 0.0), (0.5, 0.25), 0.9);
        assert_eq!(count, 10 * 5);
        assert!(grid.probability_at(0.26, 0.1).expect("inside") > 0.85);
        assert!((grid.probability_at(0.26, 0.3).expect("inside") - 0.5).abs() < 1e-12);
    }
}

/// The sonar model on synthetic readings, and the two update paths against each other.
#[cfg(test)]
mod beam_tests {
    use super::*;
    use crate::mapping::{Entered, NoEchoPolicy};
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn grid_with(config: GridConfig) -> EvidenceGrid {
        EvidenceGrid::new(&config, &Pose2D::identity()).expect("valid")
    }

    fn small() -> GridConfig {
        GridConfig {
            max_width_m: 8.0,
            max_height_m: 8.0,
            ..GridConfig::default()
        }
    }

    fn at_polar(grid: &EvidenceGrid, range_m: f64, bearing_deg: f64) -> f64 {
        let bearing = bearing_deg.to_radians();
        // The transducer sits at the centre of cell (0.025, 0.025).
        grid.probability_at(
            0.025 + range_m * bearing.cos(),
            0.025 + range_m * bearing.sin(),
        )
        .expect("inside")
    }

    #[test]
    fn a_reading_empties_the_wedge_and_marks_the_arc() {
        // Moravec's profile, which empties most near the transducer.
        let mut grid = grid_with(GridConfig {
            sonar: BeamModel {
                angular_gradient: true,
                ..BeamModel::sonar_moravec()
            },
            ..small()
        });
        let cells = grid
            .enter_beam(BeamKind::Sonar, &Pose2D::new(0.01, 0.01, 0.0), Some(2.0))
            .expect("valid");
        // A 55° sector out to about 2.1 m.
        let area_cells = 0.5 * 55.0_f64.to_radians() * 2.1 * 2.1 / 0.0025;
        assert!(
            (cells as f64 - area_cells).abs() < 0.1 * area_cells,
            "{cells} vs {area_cells}"
        );
        let axis_near = at_polar(&grid, 0.5, 0.0);
        let axis_mid = at_polar(&grid, 1.2, 0.0);
        let edge_near = at_polar(&grid, 0.5, 22.0);
        assert!(axis_near < 0.4, "{axis_near}");
        assert!(axis_near < axis_mid && axis_mid < 0.5, "{axis_mid}");
        assert!(
            axis_near < edge_near && edge_near < 0.5,
            "gradient: {edge_near}"
        );
        let arc_axis = at_polar(&grid, 2.0, 0.0);
        let arc_edge = at_polar(&grid, 2.0, 22.0);
        assert!(arc_axis > 0.54, "{arc_axis}");
        assert!(arc_edge > 0.5 && arc_edge < arc_axis, "{arc_edge}");
        for (range_m, bearing_deg) in [(2.3, 0.0), (1.0, 35.0), (1.0, -35.0), (1.0, 180.0)] {
            let p = at_polar(&grid, range_m, bearing_deg);
            assert!(
                (p - 0.5).abs() < 1e-12,
                "{range_m} m at {bearing_deg}°: {p}"
            );
        }
    }

    #[test]
    fn without_the_gradient_the_edges_change_as_much_as_the_axis() {
        let config = GridConfig {
            sonar: BeamModel {
                angular_gradient: false,
                ..BeamModel::sonar()
            },
            ..small()
        };
        let mut grid = grid_with(config);
        grid.enter_beam(BeamKind::Sonar, &Pose2D::new(0.01, 0.01, 0.0), Some(2.0))
            .expect("valid");
        let axis = at_polar(&grid, 2.0, 0.0);
        let edge = at_polar(&grid, 2.0, 22.0);
        assert!(axis > 0.54 && (axis - edge).abs() < 0.02, "{axis} {edge}");
    }

    #[test]
    fn readings_add_up_and_saturate_at_the_clamp() {
        let mut grid = grid_with(small());
        let pose = Pose2D::new(0.01, 0.01, 0.0);
        grid.enter_beam(BeamKind::Sonar, &pose, Some(2.0))
            .expect("valid");
        let once = at_polar(&grid, 2.0, 0.0);
        grid.enter_beam(BeamKind::Sonar, &pose, Some(2.0))
            .expect("valid");
        assert!(at_polar(&grid, 2.0, 0.0) > once);
        for _ in 0..100 {
            grid.enter_beam(BeamKind::Sonar, &pose, Some(2.0))
                .expect("valid");
        }
        let saturated = at_polar(&grid, 2.0, 0.0);
        assert!((saturated - 0.99).abs() < 0.002, "{saturated}");
        assert!((at_polar(&grid, 0.5, 0.0) - 0.01).abs() < 0.002);
    }

    #[test]
    fn out_of_range_readings_are_discarded() {
        let mut grid = grid_with(small());
        let robot = Pose2D::identity();
        let profile = mage_robot::RobotProfile::magellan_pro();
        let (sonar, infrared) = (profile.sonar[11], profile.ir[15]);
        for range_m in [3.01, 0.29, 4.9] {
            let entered = grid
                .enter_sonar(&robot, &sonar, Some(range_m))
                .expect("valid");
            assert_eq!(entered, Entered::Discarded, "{range_m}");
        }
        for range_m in [0.04, 0.31, 0.45] {
            let entered = grid
                .enter_infrared(&robot, &infrared, Some(range_m))
                .expect("valid");
            assert_eq!(entered, Entered::Discarded, "{range_m}");
        }
        assert_eq!(
            grid.enter_sonar(&robot, &sonar, None).expect("valid"),
            Entered::Discarded
        );
        assert_eq!(grid.observed_cells(), 0);
        assert!(matches!(
            grid.enter_sonar(&robot, &sonar, Some(3.0)).expect("valid"),
            Entered::Sonar { .. }
        ));
        assert!(matches!(
            grid.enter_infrared(&robot, &infrared, Some(0.2))
                .expect("valid"),
            Entered::Infrared { .. }
        ));
    }

    #[test]
    fn a_sonar_and_its_infrared_make_one_sensor() {
        let profile = mage_robot::RobotProfile::magellan_pro();
        let (sonar, infrared) = (profile.sonar[11], profile.ir[15]);
        let robot = Pose2D::identity();
        let mut grid = grid_with(small());
        // Something 20 cm ahead: the infrared sees it, the sonar's claim beyond is moot.
        let entered = grid
            .enter_range_pair(&robot, &sonar, Some(1.5), &infrared, Some(0.2))
            .expect("valid");
        assert!(matches!(entered, Entered::Infrared { range_m, .. } if range_m == 0.2));
        assert!(grid.probability_at(0.2 + 0.2, 0.0).expect("inside") > 0.65);
        assert!((grid.probability_at(1.7, 0.0).expect("inside") - 0.5).abs() < 1e-12);
        // Nothing near: the sonar is the reading.
        let mut grid = grid_with(small());
        let entered = grid
            .enter_range_pair(&robot, &sonar, Some(1.5), &infrared, None)
            .expect("valid");
        assert!(matches!(entered, Entered::Sonar { range_m, .. } if range_m == 1.5));
        assert!(grid.probability_at(1.7, 0.0).expect("inside") > 0.53);
        // Neither hears anything: skipped by default...
        let entered = grid
            .enter_range_pair(&robot, &sonar, None, &infrared, None)
            .expect("valid");
        assert_eq!(entered, Entered::Discarded);
        // ...or, by choice, cleared with no arc.
        let config = GridConfig {
            rules: MappingRules {
                no_echo: NoEchoPolicy::Clear { range_m: 3.0 },
                ..MappingRules::default()
            },
            ..small()
        };
        let mut grid = grid_with(config);
        let entered = grid
            .enter_range_pair(&robot, &sonar, None, &infrared, Some(0.45))
            .expect("valid");
        assert!(matches!(entered, Entered::NoEchoCleared { .. }));
        assert!(grid.probability_at(1.5, 0.0).expect("inside") < 0.5);
        let cells = grid.log_odds_units();
        assert!(
            cells.iter().all(|units| *units <= 0),
            "no echo never marks occupied"
        );
    }

    #[test]
    fn a_state_vector_enters_every_fresh_reading_and_the_footprint() {
        let profile = mage_robot::RobotProfile::magellan_pro();
        let mut state = mage_robot::RobotState::for_profile(&profile);
        let stamp = std::time::Duration::from_millis(100);
        for index in 0..16 {
            state.set_sonar(mage_robot::RangeReading {
                index,
                range_m: Some(1.0 + 0.1 * index as f64),
                stamp,
            });
        }
        state.set_ir(mage_robot::RangeReading {
            index: 15,
            range_m: Some(0.1),
            stamp,
        });
        let mut grid = grid_with(small());
        let robot = Pose2D::new(0.5, 0.5, 0.3);
        let summary = grid
            .enter_state(&robot, &profile, &state, None)
            .expect("valid");
        assert_eq!(summary.sonar, 15);
        assert_eq!(summary.infrared, 1);
        assert!(grid.probability_at(0.5, 0.5).expect("inside") < 0.02);
        let again = grid
            .enter_state(&robot, &profile, &state, Some(stamp))
            .expect("valid");
        assert_eq!(
            (again.sonar, again.infrared),
            (0, 0),
            "nothing newer than the stamp"
        );
    }

    fn assert_paths_agree(config: GridConfig, readings: &[(BeamKind, Pose2D, Option<f64>)]) {
        let mut fast = grid_with(config);
        let mut plain = grid_with(config);
        for (kind, pose, range_m) in readings {
            let a = fast.enter_beam(*kind, pose, *range_m);
            let b = plain.enter_beam_reference(*kind, pose, *range_m);
            assert_eq!(a.is_ok(), b.is_ok());
            if let (Ok(a), Ok(b)) = (a, b) {
                assert_eq!(a, b, "cells covered by {kind:?} at {pose:?}, {range_m:?}");
            }
        }
        assert_eq!(
            fast.geometry(),
            plain.geometry(),
            "both grew the same tiles"
        );
        let differing = fast
            .log_odds_units()
            .iter()
            .zip(plain.log_odds_units().iter())
            .filter(|(a, b)| a != b)
            .count();
        assert_eq!(differing, 0, "cells that differ");
    }

    fn random_readings(
        seed: u64,
        count: usize,
        extent_m: f64,
    ) -> Vec<(BeamKind, Pose2D, Option<f64>)> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..count)
            .map(|_| {
                let pose = Pose2D::new(
                    rng.random_range(-extent_m..extent_m),
                    rng.random_range(-extent_m..extent_m),
                    rng.random_range(-4.0..4.0),
                );
                if rng.random_bool(0.2) {
                    (BeamKind::Infrared, pose, Some(rng.random_range(0.0..0.3)))
                } else if rng.random_bool(0.1) {
                    (BeamKind::Sonar, pose, None)
                } else {
                    (BeamKind::Sonar, pose, Some(rng.random_range(0.0..3.0)))
                }
            })
            .collect()
    }

    #[test]
    fn stencil_and_reference_agree_on_many_random_readings() {
        let no_echo = MappingRules {
            no_echo: NoEchoPolicy::Clear { range_m: 2.5 },
            ..MappingRules::default()
        };
        let config = GridConfig {
            rules: no_echo,
            ..small()
        };
        // Readings near the middle, and readings hanging over the edges of the grid.
        assert_paths_agree(config, &random_readings(7, 400, 1.0));
        assert_paths_agree(config, &random_readings(8, 400, 5.0));
        let flat = GridConfig {
            sonar: BeamModel {
                angular_gradient: false,
                ..BeamModel::sonar()
            },
            resolution_m: 0.08,
            ..config
        };
        assert_paths_agree(flat, &random_readings(9, 200, 4.5));
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]
        #[test]
        fn stencil_and_reference_agree_on_any_reading(
            x in -4.5..4.5f64, y in -4.5..4.5f64, theta in -7.0..7.0f64,
            range in proptest::option::weighted(0.9, 0.0..3.0f64),
            infrared in proptest::bool::weighted(0.2),
            resolution in prop_oneof![Just(0.05), 0.03..0.12f64],
        ) {
            let config = GridConfig {
                resolution_m: resolution,
                rules: MappingRules { no_echo: NoEchoPolicy::Clear { range_m: 3.0 }, ..MappingRules::default() },
                ..small()
            };
            let (kind, range) = if infrared { (BeamKind::Infrared, range.map(|r| r / 10.0)) } else { (BeamKind::Sonar, range) };
            assert_paths_agree(config, &[(kind, Pose2D::new(x, y, theta), range)]);
        }
    }
}
