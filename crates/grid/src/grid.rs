//! The evidence grid itself: storage, configuration, and the raw beam and footprint
//! updates.

use crate::corridor::CorridorRule;
use crate::error::GridError;
use crate::geometry::{Cell, GridGeometry};
use crate::mapping::MappingRules;
use crate::model::{
    BeamModel, BeamTables, CellsMut, LOG_ODDS_UNITS_PER_NAT, probability_to_units,
    units_to_probability,
};
use mage_robot::Pose2D;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// How to build an [`EvidenceGrid`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GridConfig {
    /// Side of a square cell (paper: 5 cm).
    pub resolution_m: f64,
    /// Extent of the grid along map x (paper: maps up to 30 m square).
    pub width_m: f64,
    /// Extent of the grid along map y.
    pub height_m: f64,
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
            width_m: 30.0,
            height_m: 30.0,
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

/// A 2-D occupancy evidence grid (paper sections 2.3 and 3.8.1).
///
/// Every cell starts at probability 0.5 ("unknown", drawn grey). Cells hold clamped
/// log-odds in `i8` fixed point ([`LOG_ODDS_UNITS_PER_NAT`] units per nat). Cloning is
/// cheap apart from the cells: the beam tables are shared.
#[derive(Clone)]
pub struct EvidenceGrid {
    geometry: GridGeometry,
    cells: Vec<i8>,
    min_units: i16,
    max_units: i16,
    sonar: Arc<BeamTables>,
    infrared: Arc<BeamTables>,
    pub(crate) rules: MappingRules,
    pub(crate) corridor: CorridorRule,
}

impl std::fmt::Debug for EvidenceGrid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EvidenceGrid")
            .field("geometry", &self.geometry)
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

/// Grids larger than this many cells are refused (a 1 km square at 5 cm).
const MAX_CELLS: usize = 400_000_000;

impl EvidenceGrid {
    /// An all-unknown grid centred on the start position (the map frame's axes; the start
    /// heading does not turn the grid).
    ///
    /// # Errors
    /// A configuration that cannot describe a grid or its sensors.
    pub fn new(config: &GridConfig, start_in_map: &Pose2D) -> Result<Self, GridError> {
        let resolution_m = check_positive("resolution_m", config.resolution_m)?;
        let width_m = check_positive("width_m", config.width_m)?;
        let height_m = check_positive("height_m", config.height_m)?;
        for (what, value) in [("start x", start_in_map.x_m), ("start y", start_in_map.y_m)] {
            if !value.is_finite() {
                return Err(GridError::NonFinite { what, value });
            }
        }
        let width_cells = (width_m / resolution_m).round().max(1.0);
        let height_cells = (height_m / resolution_m).round().max(1.0);
        if width_cells * height_cells > MAX_CELLS as f64 {
            return Err(GridError::InvalidConfig {
                field: "width_m × height_m",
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
        let geometry = GridGeometry {
            width_cells,
            height_cells,
            resolution_m,
            origin_x_m: start_in_map.x_m - width_cells as f64 * resolution_m / 2.0,
            origin_y_m: start_in_map.y_m - height_cells as f64 * resolution_m / 2.0,
        };
        Ok(Self {
            geometry,
            cells: vec![0; width_cells * height_cells],
            min_units: probability_to_units(config.min_probability),
            max_units: probability_to_units(config.max_probability),
            sonar: Arc::new(sonar),
            infrared: Arc::new(infrared),
            rules: config.rules,
            corridor: config.corridor,
        })
    }

    #[must_use]
    pub fn geometry(&self) -> &GridGeometry {
        &self.geometry
    }

    #[must_use]
    pub fn rules(&self) -> &MappingRules {
        &self.rules
    }

    #[must_use]
    pub fn corridor_rule(&self) -> &CorridorRule {
        &self.corridor
    }

    /// The raw cells, row-major from the south-west corner, in log-odds units
    /// ([`LOG_ODDS_UNITS_PER_NAT`] per nat; 0 is unknown).
    #[must_use]
    pub fn log_odds_units(&self) -> &[i8] {
        &self.cells
    }

    /// Bytes of cell storage: for the default 30 m grid at 5 cm, 360 000.
    #[must_use]
    pub fn cell_bytes(&self) -> usize {
        self.cells.len() * std::mem::size_of::<i8>()
    }

    /// Bytes of the cells plus the shared beam tables once every heading has been used.
    #[must_use]
    pub fn total_bytes(&self) -> usize {
        self.cell_bytes() + self.sonar.full_size_bytes() + self.infrared.full_size_bytes()
    }

    /// Number of cells that have ever received evidence (log-odds not zero).
    #[must_use]
    pub fn observed_cells(&self) -> usize {
        self.cells.iter().filter(|units| **units != 0).count()
    }

    /// The log-odds of a cell, in nats.
    #[must_use]
    pub fn log_odds(&self, cell: Cell) -> Option<f64> {
        self.units(cell)
            .map(|units| f64::from(units) / LOG_ODDS_UNITS_PER_NAT)
    }

    pub(crate) fn units(&self, cell: Cell) -> Option<i8> {
        if cell.column >= self.geometry.width_cells {
            return None;
        }
        self.cells.get(self.geometry.index_of(cell)).copied()
    }

    /// The occupancy probability of a cell.
    #[must_use]
    pub fn probability(&self, cell: Cell) -> Option<f64> {
        self.units(cell).map(units_to_probability)
    }

    /// The occupancy probability at a map-frame point, `None` outside the grid.
    #[must_use]
    pub fn probability_at(&self, x_m: f64, y_m: f64) -> Option<f64> {
        self.probability(self.geometry.cell_of(x_m, y_m)?)
    }

    /// Sets a cell's probability outright (clamped to the grid's limits): for maps drawn
    /// by hand, and tests.
    pub fn set_probability(&mut self, cell: Cell, probability: f64) {
        let units = probability_to_units(probability).clamp(self.min_units, self.max_units);
        if cell.column < self.geometry.width_cells {
            let index = self.geometry.index_of(cell);
            if let Some(slot) = self.cells.get_mut(index) {
                *slot = units as i8;
            }
        }
    }

    /// Sets every cell whose centre lies in the map-frame rectangle to `probability`;
    /// returns how many cells it set.
    pub fn fill_rectangle(
        &mut self,
        (min_x_m, min_y_m): (f64, f64),
        (max_x_m, max_y_m): (f64, f64),
        probability: f64,
    ) -> usize {
        let g = self.geometry;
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
        for row in r0 as usize..=r1 as usize {
            for column in c0 as usize..=c1 as usize {
                self.set_probability(Cell { column, row }, probability);
                count += 1;
            }
        }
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
        let beam = tables.beam(&self.geometry, transducer_in_map, range_m)?;
        Ok(tables.apply_stencil(&mut self.cells_mut(), &beam))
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
        let beam = tables.beam(&self.geometry, transducer_in_map, range_m)?;
        Ok(tables.apply_reference(&mut self.cells_mut(), &beam))
    }

    fn cells_mut(&mut self) -> CellsMut<'_> {
        CellsMut {
            cells: &mut self.cells,
            geometry: &self.geometry,
            min_units: self.min_units,
            max_units: self.max_units,
        }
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
        let g = self.geometry;
        let Some((centre_column, centre_row)) =
            g.signed_cell_of(robot_in_map.x_m, robot_in_map.y_m)
        else {
            return 0;
        };
        let reach = (radius_m / g.resolution_m).ceil() as i64 + 1;
        let mut count = 0;
        for row in centre_row - reach..=centre_row + reach {
            for column in centre_column - reach..=centre_column + reach {
                let (x, y) = g.centre_of_signed(column, row);
                if (x - robot_in_map.x_m).hypot(y - robot_in_map.y_m) > radius_m {
                    continue;
                }
                if let Some(cell) = g.cell_at(column, row) {
                    let index = g.index_of(cell);
                    if let Some(slot) = self.cells.get_mut(index) {
                        *slot = self.min_units as i8;
                        count += 1;
                    }
                }
            }
        }
        count
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small_config() -> GridConfig {
        GridConfig {
            width_m: 10.0,
            height_m: 10.0,
            ..GridConfig::default()
        }
    }

    #[test]
    fn a_new_grid_is_unknown_and_centred_on_the_start() {
        let grid = EvidenceGrid::new(&GridConfig::default(), &Pose2D::new(2.0, -1.0, 0.7))
            .expect("default config");
        assert_eq!(grid.geometry().width_cells, 600);
        assert_eq!(grid.geometry().height_cells, 600);
        assert!((grid.geometry().origin_x_m - (2.0 - 15.0)).abs() < 1e-9);
        assert!((grid.probability_at(2.0, -1.0).expect("inside") - 0.5).abs() < 1e-12);
        assert!(grid.probability_at(17.01, -1.0).is_none());
        assert_eq!(grid.observed_cells(), 0);
    }

    #[test]
    fn a_30_m_grid_stays_under_4_mb() {
        let grid = EvidenceGrid::new(&GridConfig::default(), &Pose2D::identity()).expect("valid");
        assert_eq!(grid.cell_bytes(), 360_000);
        assert!(grid.total_bytes() < 4_000_000, "{}", grid.total_bytes());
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
                width_m: f64::NAN,
                ..small_config()
            },
            GridConfig {
                min_probability: 0.7,
                ..small_config()
            },
            GridConfig {
                width_m: 1.0e6,
                height_m: 1.0e6,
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
            width_m: 8.0,
            height_m: 8.0,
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
        let mut grid = grid_with(GridConfig {
            sonar: BeamModel {
                angular_gradient: true,
                ..BeamModel::sonar()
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
        let differing = fast
            .log_odds_units()
            .iter()
            .zip(plain.log_odds_units())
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
