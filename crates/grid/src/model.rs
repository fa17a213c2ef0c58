//! The Moravec–Elfes beam model, quantized, and the tables that make it fast.
//!
//! The model is *defined* on a quantized domain, and both update paths evaluate exactly
//! that definition, which is why they agree cell for cell:
//!
//! - the transducer sits at the centre of the cell that contains it;
//! - its heading is rounded to a whole degree;
//! - a reading's range, and a cell's distance from the transducer, fall into bins half a
//!   cell wide and are taken at the bin's centre;
//! - a cell's off-axis angle falls into one of [`ANGLE_BINS`] bins across the half cone.
//!
//! None of these roundings is visible next to a sonar's 55° beam and centimetres of range
//! noise, and together they turn the model into a small table.

use crate::error::GridError;
use crate::geometry::GridGeometry;
use crate::tiles::{TileRect, TileWindow, Tiles, tile_of};
use mage_robot::Pose2D;
use serde::{Deserialize, Serialize};
use std::f64::consts::{FRAC_PI_2, PI, TAU};
use std::sync::OnceLock;

/// Log-odds are stored in fixed point: this many units make one nat.
pub const LOG_ODDS_UNITS_PER_NAT: f64 = 16.0;
/// Number of off-axis angle bins across the half cone.
pub const ANGLE_BINS: usize = 1 << ANGLE_BITS;
const ANGLE_BITS: u32 = 4;
const HEADING_BINS: usize = 360;
const QUARTER_BINS: usize = HEADING_BINS / 4;
/// Distance bins are packed with the angle bin into a `u16` table index.
const MAX_DISTANCE_BINS: usize = 1 << (16 - ANGLE_BITS);

/// One kind of range sensor as the evidence grid sees it.
///
/// A reading at range `R` makes the cells of the cone nearer than `R − ε` more likely
/// empty, and the cells on the arc `|r − R| ≤ ε` more likely occupied, most of all at `R`
/// (profile `1 − ((r − R) / ε)²`). How empty depends on the [`EmptyProfile`]: the same
/// everywhere in the cone (Thrun, Burgard and Fox 2005, *Probabilistic Robotics* §9.2,
/// `inverse_range_sensor_model`), or most near the transducer, profile
/// `1 − (r / (R − ε))²` (Moravec and Elfes 1985, the paper's model). With
/// `angular_gradient`, both are scaled by `1 − (2θ / ω)²`, so cells on the cone's axis
/// change more than those at its edges.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BeamModel {
    /// Full opening angle ω of the beam.
    pub cone_rad: f64,
    /// Half thickness ε of the occupied arc.
    pub range_tolerance_m: f64,
    /// Occupancy probability given to a cell on the axis right next to the transducer.
    pub empty_probability: f64,
    /// Occupancy probability given to a cell on the axis exactly at the sensed range.
    pub occupied_probability: f64,
    /// Scale the evidence by `1 − (2θ/ω)²` (θ the off-axis angle).
    pub angular_gradient: bool,
    /// How the empty evidence falls off with distance. Recordings made before there was
    /// a choice used Moravec's, which is what a missing field reads as.
    #[serde(default)]
    pub empty_profile: EmptyProfile,
}

/// How a reading's empty evidence varies along the cone (see [`BeamModel`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum EmptyProfile {
    /// `empty_probability` at the transducer, rising to 0.5 at the arc (Moravec and
    /// Elfes; the paper's model, `--grid-model moravec`).
    #[default]
    Moravec,
    /// `empty_probability` everywhere before the arc (Thrun, Burgard and Fox).
    Constant,
}

impl BeamModel {
    /// The Magellan Pro's Polaroid-type sonar, the default model (`--grid-model thrun`):
    /// a 55° cone, a 10 cm arc, the same arc as [`BeamModel::sonar_moravec`], and empty
    /// evidence of 0.4 everywhere before it ([`EmptyProfile::Constant`]).
    ///
    /// Chosen by `mage experiment maps` (the true pose, 20 simulated minutes, seeds 1–3,
    /// the wander; against Moravec's profile). `hicks`: coverage 0.69 against 0.65, wall
    /// recall 0.60 against 0.60, precision 0.88 against 0.75, log loss 1.16 against 1.20
    /// bits; `lab`: 0.86 / 0.83, 0.31 / 0.29, 0.63 / 0.52, 1.42 / 1.51. Better or the same
    /// on every figure in both worlds. Moravec's profile leaves the cells just before an
    /// echo nearly unknown (its weight goes to zero at the arc), so walls are seen with
    /// a thick grey fringe of weak arcs the free space never clears; a constant 0.4 clears
    /// it. Empty evidence of 0.45 (weaker) gave more recall in `hicks` (0.68) but less
    /// coverage (0.62); 0.3 (stronger, with the arc narrowed to 15°) erased walls (recall
    /// 0.26, seed 1).
    #[must_use]
    pub fn sonar() -> Self {
        Self {
            empty_probability: 0.4,
            empty_profile: EmptyProfile::Constant,
            ..Self::sonar_moravec()
        }
    }

    /// The paper's sonar model (`--grid-model moravec`): a 55° cone (the robot profile's
    /// `sonar_spec.cone_rad`), a 10 cm arc tolerance, *no* angular gradient, and
    /// Moravec's empty profile.
    ///
    /// Chosen by measurement (`examples/gradient_quality.rs`: a simulated robot driven
    /// three times round a box in a 6 × 4 m room, nearest echo over the cone, ±2 cm
    /// noise). Without the gradient the maps were as good or slightly better (coverage
    /// 0.82 vs 0.79, wall precision 0.70 vs 0.65, recall 0.98 vs 0.96, log loss 1.04 vs
    /// 1.11 bits), and the paper found the same (3.8.1). Speed does not decide it here: the
    /// table absorbs the gradient (see the crate's front page). The
    /// weak evidence per reading (0.25 empty, 0.55 occupied) is what the same experiment
    /// favoured: a 55° cone's arc claims far more cells than hold the echo, and stronger
    /// arcs thickened walls into the free space (precision 0.43 at 0.35 / 0.70).
    #[must_use]
    pub fn sonar_moravec() -> Self {
        Self {
            cone_rad: 55.0_f64.to_radians(),
            range_tolerance_m: 0.10,
            empty_probability: 0.25,
            occupied_probability: 0.55,
            angular_gradient: false,
            empty_profile: EmptyProfile::Moravec,
        }
    }

    /// The short-range infrared sensors: a narrow 10° beam and a tight arc.
    #[must_use]
    pub fn infrared() -> Self {
        Self {
            cone_rad: 10.0_f64.to_radians(),
            range_tolerance_m: 0.05,
            empty_probability: 0.25,
            occupied_probability: 0.80,
            angular_gradient: true,
            empty_profile: EmptyProfile::Moravec,
        }
    }

    /// Checks that the model can be tabulated.
    ///
    /// # Errors
    /// Names the first field out of its range.
    pub fn validate(&self) -> Result<(), GridError> {
        let checks: [(&'static str, &'static str, f64, bool); 4] = [
            (
                "cone_rad",
                "in (0, π)",
                self.cone_rad,
                self.cone_rad > 0.0 && self.cone_rad < PI,
            ),
            (
                "range_tolerance_m",
                "positive",
                self.range_tolerance_m,
                self.range_tolerance_m > 0.0 && self.range_tolerance_m.is_finite(),
            ),
            (
                "empty_probability",
                "in (0, 0.5)",
                self.empty_probability,
                self.empty_probability > 0.0 && self.empty_probability < 0.5,
            ),
            (
                "occupied_probability",
                "in (0.5, 1)",
                self.occupied_probability,
                self.occupied_probability > 0.5 && self.occupied_probability < 1.0,
            ),
        ];
        for (field, expected, value, ok) in checks {
            if !ok {
                return Err(GridError::InvalidConfig {
                    field,
                    expected,
                    value,
                });
            }
        }
        Ok(())
    }

    /// The occupancy probability the model gives a cell `distance_m` from the transducer
    /// and `off_axis_rad` off its axis, for an echo at `range_m`, or for no echo
    /// (`range_m` `None`) clearing the cone out to `clear_m`. 0.5 means "no information".
    #[must_use]
    pub fn cell_probability(
        &self,
        range_m: Option<f64>,
        clear_m: f64,
        distance_m: f64,
        off_axis_rad: f64,
    ) -> f64 {
        let half_cone = self.cone_rad / 2.0;
        if off_axis_rad.abs() > half_cone {
            return 0.5;
        }
        let angular = if self.angular_gradient {
            let share = off_axis_rad / half_cone;
            1.0 - share * share
        } else {
            1.0
        };
        let empty_weight = 0.5 - self.empty_probability;
        let occupied_weight = self.occupied_probability - 0.5;
        let empty_until_m = match range_m {
            Some(range_m) => range_m - self.range_tolerance_m,
            None => clear_m,
        };
        if distance_m < empty_until_m {
            let profile = match self.empty_profile {
                EmptyProfile::Moravec => {
                    let share = distance_m / empty_until_m;
                    1.0 - share * share
                }
                EmptyProfile::Constant => 1.0,
            };
            return 0.5 - empty_weight * profile * angular;
        }
        if let Some(range_m) = range_m {
            let off_range = (distance_m - range_m) / self.range_tolerance_m;
            if off_range.abs() <= 1.0 {
                return 0.5 + occupied_weight * (1.0 - off_range * off_range) * angular;
            }
        }
        0.5
    }
}

/// Log-odds of a probability in the grid's fixed-point units, not rounded: for
/// thresholds, which round up or down as their comparison needs.
pub(crate) fn log_odds_in_units(probability: f64) -> f64 {
    let clamped = probability.clamp(1.0e-6, 1.0 - 1.0e-6);
    (clamped / (1.0 - clamped)).ln() * LOG_ODDS_UNITS_PER_NAT
}

/// Log-odds of a probability in the grid's fixed-point units, rounded, within `i8`.
pub(crate) fn probability_to_units(probability: f64) -> i16 {
    log_odds_in_units(probability).round().clamp(-127.0, 127.0) as i16
}

/// The probability of a fixed-point log-odds value (see [`LOG_ODDS_UNITS_PER_NAT`]).
#[must_use]
pub fn units_to_probability(units: i8) -> f64 {
    let nats = f64::from(units) / LOG_ODDS_UNITS_PER_NAT;
    1.0 / (1.0 + (-nats).exp())
}

/// The cells of a beam at one heading, in bands of distance, nearest band first; within
/// a band, row by row. (Sorting strictly by distance would make consecutive cells hop
/// between grid rows; bands keep neighbouring cells on the same cache lines, and an update
/// filters the cells of its last band by distance.)
#[derive(Debug)]
struct Stencil {
    entries: Vec<StencilEntry>,
    /// `band_ends[b]`: how many entries lie in bands `0..=b`.
    band_ends: Vec<u32>,
}

/// Distance bins per stencil band.
const BAND_BINS: usize = 8;

/// One cell of a stencil: its offset from the transducer's cell, and its table index
/// (distance bin in the high bits, angle bin in the low ones).
#[derive(Debug, Clone, Copy)]
struct StencilEntry {
    dx: i16,
    dy: i16,
    index: u16,
}

/// A reading resolved against the tables: which cell and heading bin the transducer is
/// in, which table row applies, and how far out the reading reaches (in distance bins).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Beam {
    column: i64,
    row: i64,
    heading_bin: usize,
    table_row: usize,
    end_bin: usize,
}

/// The clamp of the grid's log-odds, in units.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Clamp {
    pub min_units: i16,
    pub max_units: i16,
}

impl Clamp {
    /// Adds `delta` to a cell, clamped. `max`/`min` rather than `clamp`, which would
    /// check `min <= max` on every call of the hot loop.
    #[inline]
    fn add(self, cell: &mut i8, delta: i8) {
        let sum = i16::from(*cell) + i16::from(delta);
        *cell = sum.max(self.min_units).min(self.max_units) as i8;
    }
}

/// What a beam did: cells it changed or confirmed, and cells of its wedge that fell off
/// the grid's lattice.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub(crate) struct Applied {
    pub touched: usize,
    pub off_lattice: usize,
}

/// The quantized model of one sensor kind for one grid resolution: the delta table (every
/// reading-range bin × distance bin × angle bin, plus a row for "no echo") and the
/// stencils (one per heading in the first quadrant; the other three are exact quarter
/// turns of the integer offsets).
#[derive(Debug)]
pub(crate) struct BeamTables {
    model: BeamModel,
    resolution_m: f64,
    bin_m: f64,
    max_range_m: f64,
    no_echo_clear_m: f64,
    reading_bins: usize,
    arc_bins: usize,
    distance_bins: usize,
    row_len: usize,
    deltas: Vec<i8>,
    stencils: Vec<OnceLock<Stencil>>,
}

impl BeamTables {
    /// Tabulates `model` for cells of `resolution_m`, for readings up to `max_range_m`;
    /// a no-echo reading clears out to `no_echo_clear_m`.
    pub(crate) fn new(
        model: BeamModel,
        resolution_m: f64,
        max_range_m: f64,
        no_echo_clear_m: f64,
    ) -> Result<Self, GridError> {
        model.validate()?;
        if !(max_range_m > 0.0 && max_range_m.is_finite()) {
            return Err(GridError::InvalidConfig {
                field: "max_range_m",
                expected: "positive",
                value: max_range_m,
            });
        }
        if !(0.0..=max_range_m).contains(&no_echo_clear_m) {
            return Err(GridError::InvalidConfig {
                field: "no_echo_clear_m",
                expected: "between 0 and the accepted maximum range",
                value: no_echo_clear_m,
            });
        }
        let bin_m = resolution_m / 2.0;
        let reading_bins = (max_range_m / bin_m).floor() as usize + 1;
        let arc_bins = (model.range_tolerance_m / bin_m).ceil() as usize + 1;
        let distance_bins = reading_bins + arc_bins;
        if distance_bins > MAX_DISTANCE_BINS {
            return Err(GridError::InvalidConfig {
                field: "resolution_m",
                expected: "coarse enough for the sensor's range to fit the tables (range / resolution below 2000)",
                value: resolution_m,
            });
        }
        let row_len = distance_bins * ANGLE_BINS;
        let mut tables = Self {
            model,
            resolution_m,
            bin_m,
            max_range_m,
            no_echo_clear_m,
            reading_bins,
            arc_bins,
            distance_bins,
            row_len,
            deltas: Vec::new(),
            stencils: (0..QUARTER_BINS).map(|_| OnceLock::new()).collect(),
        };
        let mut deltas = Vec::with_capacity((reading_bins + 1) * row_len);
        for table_row in 0..=reading_bins {
            for distance_bin in 0..distance_bins {
                for angle_bin in 0..ANGLE_BINS {
                    deltas.push(tables.evaluate(table_row, distance_bin, angle_bin));
                }
            }
        }
        tables.deltas = deltas;
        Ok(tables)
    }

    pub(crate) fn max_range_m(&self) -> f64 {
        self.max_range_m
    }

    /// Bytes held by the tables once every stencil has been built.
    pub(crate) fn full_size_bytes(&self) -> usize {
        let stencil_entries: usize = (0..QUARTER_BINS)
            .map(|b| self.stencil(b).entries.len())
            .sum();
        self.deltas.len()
            + stencil_entries * std::mem::size_of::<StencilEntry>()
            + QUARTER_BINS * self.distance_bins * std::mem::size_of::<u32>()
    }

    /// The model evaluated in floating point for one table cell: what the reference
    /// update computes per grid cell, and what the table stores.
    fn evaluate(&self, table_row: usize, distance_bin: usize, angle_bin: usize) -> i8 {
        let range_m =
            (table_row < self.reading_bins).then_some((table_row as f64 + 0.5) * self.bin_m);
        let distance_m = (distance_bin as f64 + 0.5) * self.bin_m;
        let off_axis_rad =
            (angle_bin as f64 + 0.5) / ANGLE_BINS as f64 * (self.model.cone_rad / 2.0);
        let probability =
            self.model
                .cell_probability(range_m, self.no_echo_clear_m, distance_m, off_axis_rad);
        probability_to_units(probability) as i8
    }

    /// Resolves a reading: `range_m` `None` is a no-echo reading.
    pub(crate) fn beam(
        &self,
        geometry: &GridGeometry,
        transducer_in_map: &Pose2D,
        range_m: Option<f64>,
    ) -> Result<Beam, GridError> {
        for (what, value) in [
            ("transducer x", transducer_in_map.x_m),
            ("transducer y", transducer_in_map.y_m),
            ("transducer heading", transducer_in_map.theta_rad),
        ] {
            if !value.is_finite() {
                return Err(GridError::NonFinite { what, value });
            }
        }
        let (table_row, end_bin) = match range_m {
            Some(range_m) => {
                if !(0.0..=self.max_range_m).contains(&range_m) {
                    return Err(GridError::RangeOutsideModel {
                        range_m,
                        max_m: self.max_range_m,
                    });
                }
                let bin = ((range_m / self.bin_m).floor() as usize).min(self.reading_bins - 1);
                (bin, (bin + self.arc_bins + 1).min(self.distance_bins))
            }
            None => {
                let end = (self.no_echo_clear_m / self.bin_m).floor() as usize + 1;
                (self.reading_bins, end.min(self.distance_bins))
            }
        };
        let (column, row) = geometry
            .signed_cell_of(transducer_in_map.x_m, transducer_in_map.y_m)
            .ok_or(GridError::NonFinite {
                what: "transducer position",
                value: transducer_in_map.x_m,
            })?;
        let degrees = transducer_in_map.theta_rad.to_degrees().round() as i64;
        let heading_bin = degrees.rem_euclid(HEADING_BINS as i64) as usize;
        Ok(Beam {
            column,
            row,
            heading_bin,
            table_row,
            end_bin,
        })
    }

    /// Distance bin and table index of the cell at offset `(dx, dy)` cells from the
    /// transducer, for a heading of `quarter_bin` degrees, or `None` outside the cone or
    /// beyond the tables. Shared by the stencil builder and the reference update.
    fn polar(&self, dx: i64, dy: i64, quarter_bin: usize) -> Option<(usize, u16)> {
        let x_m = dx as f64 * self.resolution_m;
        let y_m = dy as f64 * self.resolution_m;
        let distance_m = (x_m * x_m + y_m * y_m).sqrt();
        let distance_bin = (distance_m / self.bin_m) as usize;
        if distance_bin >= self.distance_bins {
            return None;
        }
        let heading_rad = (quarter_bin as f64).to_radians();
        let off_axis_rad = (y_m.atan2(x_m) - heading_rad + PI).rem_euclid(TAU) - PI;
        let half_cone = self.model.cone_rad / 2.0;
        if off_axis_rad.abs() > half_cone {
            return None;
        }
        let angle_bin =
            ((off_axis_rad.abs() / half_cone * ANGLE_BINS as f64) as usize).min(ANGLE_BINS - 1);
        let index = (distance_bin << ANGLE_BITS) | angle_bin;
        Some((distance_bin, u16::try_from(index).ok()?))
    }

    fn stencil(&self, quarter_bin: usize) -> &Stencil {
        self.stencils[quarter_bin % QUARTER_BINS]
            .get_or_init(|| self.build_stencil(quarter_bin % QUARTER_BINS))
    }

    fn build_stencil(&self, quarter_bin: usize) -> Stencil {
        let reach = self.reach_cells(self.distance_bins);
        let mut cells: Vec<(usize, StencilEntry)> = Vec::new();
        for dy in -reach..=reach {
            for dx in -reach..=reach {
                if let Some((distance_bin, index)) = self.polar(dx, dy, quarter_bin) {
                    // `new` caps the distance bins at 4096, so reach (≤ 2049 cells) fits an i16.
                    let entry = StencilEntry {
                        dx: dx as i16,
                        dy: dy as i16,
                        index,
                    };
                    cells.push((distance_bin, entry));
                }
            }
        }
        cells.sort_by_key(|(distance_bin, entry)| (*distance_bin / BAND_BINS, entry.dy, entry.dx));
        let mut band_ends = vec![0_u32; self.distance_bins.div_ceil(BAND_BINS)];
        for (distance_bin, _) in &cells {
            band_ends[*distance_bin / BAND_BINS] += 1;
        }
        let mut running = 0_u32;
        for end in &mut band_ends {
            running += *end;
            *end = running;
        }
        Stencil {
            entries: cells.into_iter().map(|(_, entry)| entry).collect(),
            band_ends,
        }
    }

    /// Cells from the transducer's cell to the farthest cell of the first `end_bin`
    /// distance bins, plus one for safety.
    fn reach_cells(&self, end_bin: usize) -> i64 {
        (end_bin as f64 * self.bin_m / self.resolution_m).ceil() as i64 + 1
    }

    fn row(&self, table_row: usize) -> &[i8] {
        let start = table_row * self.row_len;
        self.deltas.get(start..start + self.row_len).unwrap_or(&[])
    }

    /// The tiles a beam's wedge covers, in tile coordinates of the lattice, given the
    /// wedge's bounds.
    fn wedge_tiles(beam: &Beam, (min_x, max_x, min_y, max_y): (i64, i64, i64, i64)) -> TileRect {
        TileRect {
            first_column: tile_of(beam.column + min_x),
            first_row: tile_of(beam.row + min_y),
            last_column: tile_of(beam.column + max_x),
            last_row: tile_of(beam.row + max_y),
        }
    }

    /// The optimized update: walk the precomputed stencil of the beam's heading, nearest
    /// cell first, stopping at the reading's range; add each cell's tabulated delta.
    pub(crate) fn apply_stencil(&self, tiles: &mut Tiles, clamp: Clamp, beam: &Beam) -> Applied {
        let stencil = self.stencil(beam.heading_bin % QUARTER_BINS);
        let count = beam
            .end_bin
            .checked_sub(1)
            .and_then(|last| stencil.band_ends.get(last / BAND_BINS))
            .map_or(0, |end| *end as usize);
        let entries = &stencil.entries[..count.min(stencil.entries.len())];
        // Table indices carry the distance bin in their high bits.
        let limit = (beam.end_bin << ANGLE_BITS).min(usize::from(u16::MAX) + 1);
        let deltas = self.row(beam.table_row);
        let bounds = self.wedge_bounds_cells(beam);
        let mut window = tiles.window_mut(Self::wedge_tiles(beam, bounds));
        let (min_x, max_x, min_y, max_y) = bounds;
        let on_lattice = window.holds(
            beam.column + min_x,
            beam.row + min_y,
            beam.column + max_x,
            beam.row + max_y,
        );
        let walk = Walk {
            entries,
            limit,
            deltas,
            column: beam.column,
            row: beam.row,
            clamp,
        };
        // One loop per quarter turn, so that each turns its offsets without a branch, and
        // one without the lattice's checks for the wedges wholly on it (nearly all).
        match (beam.heading_bin / QUARTER_BINS, on_lattice) {
            (0, true) => walk.run::<0, false>(&mut window),
            (1, true) => walk.run::<1, false>(&mut window),
            (2, true) => walk.run::<2, false>(&mut window),
            (_, true) => walk.run::<3, false>(&mut window),
            (0, false) => walk.run::<0, true>(&mut window),
            (1, false) => walk.run::<1, true>(&mut window),
            (2, false) => walk.run::<2, true>(&mut window),
            (_, false) => walk.run::<3, true>(&mut window),
        }
    }

    /// The reference update: every cell of the wedge's bounding box, its distance and
    /// bearing by `sqrt` and `atan2`, the model evaluated in floating point. Slow and
    /// plain; the tests' oracle for [`Self::apply_stencil`].
    pub(crate) fn apply_reference(&self, tiles: &mut Tiles, clamp: Clamp, beam: &Beam) -> Applied {
        let quarter = beam.heading_bin / QUARTER_BINS;
        let quarter_bin = beam.heading_bin % QUARTER_BINS;
        let bounds = self.wedge_bounds_cells(beam);
        let mut window = tiles.window_mut(Self::wedge_tiles(beam, bounds));
        let (min_x, max_x, min_y, max_y) = bounds;
        let mut applied = Applied::default();
        for oy in min_y..=max_y {
            for ox in min_x..=max_x {
                let (dx, dy) = rotate_quarters(ox, oy, (4 - quarter) % 4);
                let Some((distance_bin, index)) = self.polar(dx, dy, quarter_bin) else {
                    continue;
                };
                if distance_bin >= beam.end_bin {
                    continue;
                }
                let angle_bin = usize::from(index) & (ANGLE_BINS - 1);
                let delta = self.evaluate(beam.table_row, distance_bin, angle_bin);
                match window.cell_mut(beam.column + ox, beam.row + oy) {
                    Some(cell) => {
                        clamp.add(cell, delta);
                        applied.touched += 1;
                    }
                    None => applied.off_lattice += 1,
                }
            }
        }
        applied
    }

    /// Bounding box, in cell offsets from the transducer, of the sector the beam covers:
    /// the hull of the apex, the two edges' ends and any axis direction inside the cone.
    fn wedge_bounds_cells(&self, beam: &Beam) -> (i64, i64, i64, i64) {
        let radius_m = beam.end_bin as f64 * self.bin_m;
        let heading_rad = (beam.heading_bin as f64).to_radians();
        let half_cone = self.model.cone_rad / 2.0;
        let (mut min_x, mut max_x, mut min_y, mut max_y) = (0.0_f64, 0.0_f64, 0.0_f64, 0.0_f64);
        let mut include = |direction: f64| {
            let (x, y) = (radius_m * direction.cos(), radius_m * direction.sin());
            min_x = min_x.min(x);
            max_x = max_x.max(x);
            min_y = min_y.min(y);
            max_y = max_y.max(y);
        };
        include(heading_rad - half_cone);
        include(heading_rad + half_cone);
        for axis in 0..4 {
            let axis_rad = f64::from(axis) * FRAC_PI_2;
            let off = (axis_rad - heading_rad + PI).rem_euclid(TAU) - PI;
            if off.abs() <= half_cone {
                include(axis_rad);
            }
        }
        let cells = |value: f64, round: fn(f64) -> f64| round(value / self.resolution_m) as i64;
        (
            cells(min_x, f64::floor) - 1,
            cells(max_x, f64::ceil) + 1,
            cells(min_y, f64::floor) - 1,
            cells(max_y, f64::ceil) + 1,
        )
    }
}

/// One beam's walk over its stencil.
struct Walk<'a> {
    entries: &'a [StencilEntry],
    limit: usize,
    deltas: &'a [i8],
    column: i64,
    row: i64,
    clamp: Clamp,
}

impl Walk<'_> {
    #[inline]
    fn run<const QUARTER: usize, const CHECKED: bool>(
        &self,
        window: &mut TileWindow<'_>,
    ) -> Applied {
        let mut applied = Applied::default();
        for entry in self.entries {
            if usize::from(entry.index) >= self.limit {
                continue;
            }
            let (ox, oy) = rotate_quarters(i64::from(entry.dx), i64::from(entry.dy), QUARTER);
            let (column, row) = (self.column + ox, self.row + oy);
            let cell = if CHECKED {
                window.cell_mut(column, row)
            } else {
                window.cell_in_window(column, row)
            };
            match cell {
                Some(cell) => {
                    let delta = self
                        .deltas
                        .get(usize::from(entry.index))
                        .copied()
                        .unwrap_or(0);
                    self.clamp.add(cell, delta);
                    applied.touched += 1;
                }
                None => applied.off_lattice += 1,
            }
        }
        applied
    }
}

/// `(dx, dy)` turned counter-clockwise by `quarters` quarter turns.
#[inline]
fn rotate_quarters(dx: i64, dy: i64, quarters: usize) -> (i64, i64) {
    match quarters % 4 {
        0 => (dx, dy),
        1 => (-dy, dx),
        2 => (-dx, -dy),
        _ => (dy, -dx),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_model_is_empty_before_the_range_occupied_at_it_and_silent_beyond() {
        for model in [BeamModel::sonar(), BeamModel::sonar_moravec()] {
            let near = model.cell_probability(Some(2.0), 3.0, 0.3, 0.0);
            let at = model.cell_probability(Some(2.0), 3.0, 2.0, 0.0);
            let beyond = model.cell_probability(Some(2.0), 3.0, 2.5, 0.0);
            assert!(near < 0.45, "{model:?}: {near}");
            assert!((at - model.occupied_probability).abs() < 1e-12, "{at}");
            assert!((beyond - 0.5).abs() < 1e-12);
            let outside_cone = model.cell_probability(Some(2.0), 3.0, 1.0, 0.6);
            assert!((outside_cone - 0.5).abs() < 1e-12);
        }
    }

    #[test]
    fn moravec_empties_most_near_the_transducer_thrun_the_same_throughout() {
        let (thrun, moravec) = (BeamModel::sonar(), BeamModel::sonar_moravec());
        let along = |model: &BeamModel| {
            [0.2, 1.0, 1.85]
                .map(|distance_m| model.cell_probability(Some(2.0), 3.0, distance_m, 0.0))
        };
        let [near, mid, late] = along(&moravec);
        assert!(
            near < mid && mid < late && late > 0.45,
            "{near} {mid} {late}"
        );
        for p in along(&thrun) {
            assert!((p - 0.4).abs() < 1e-12, "{p}");
        }
        // The arc is the same in both.
        assert_eq!(
            thrun.cell_probability(Some(2.0), 3.0, 2.05, 0.1),
            moravec.cell_probability(Some(2.0), 3.0, 2.05, 0.1)
        );
        // A recording from before the choice reads as Moravec's.
        let old = r#"{"cone_rad":0.96,"range_tolerance_m":0.1,"empty_probability":0.25,"occupied_probability":0.55,"angular_gradient":false}"#;
        let read: BeamModel = serde_json::from_str(old).expect("an old model reads");
        assert_eq!(read.empty_profile, EmptyProfile::Moravec);
    }

    #[test]
    fn the_gradient_weakens_the_edges_of_the_cone() {
        let with = BeamModel {
            angular_gradient: true,
            ..BeamModel::sonar()
        };
        let without = BeamModel {
            angular_gradient: false,
            ..with
        };
        let edge = with.cone_rad / 2.0 * 0.9;
        let axis_with = with.cell_probability(Some(2.0), 3.0, 2.0, 0.0);
        let edge_with = with.cell_probability(Some(2.0), 3.0, 2.0, edge);
        let edge_without = without.cell_probability(Some(2.0), 3.0, 2.0, edge);
        assert!(
            edge_with - 0.5 < 0.5 * (axis_with - 0.5),
            "{edge_with} vs {axis_with}"
        );
        assert!((edge_without - axis_with).abs() < 1e-12);
    }

    #[test]
    fn no_echo_clears_without_an_arc() {
        let model = BeamModel::sonar();
        assert!(model.cell_probability(None, 3.0, 1.0, 0.0) < 0.45);
        assert!((model.cell_probability(None, 3.0, 3.05, 0.0) - 0.5).abs() < 1e-12);
    }

    #[test]
    fn fixed_point_round_trips_within_half_a_unit() {
        for p in [0.02, 0.2, 0.5, 0.65, 0.9] {
            let units = probability_to_units(p);
            let back = units_to_probability(units as i8);
            let back_units = (back / (1.0 - back)).ln() * LOG_ODDS_UNITS_PER_NAT;
            let exact = (p / (1.0 - p)).ln() * LOG_ODDS_UNITS_PER_NAT;
            assert!((back_units - exact).abs() <= 0.5 + 1e-9, "{p}");
        }
    }

    #[test]
    fn bad_models_are_refused() {
        let model = BeamModel {
            cone_rad: 4.0,
            ..BeamModel::sonar()
        };
        assert!(model.validate().is_err());
        let model = BeamModel {
            occupied_probability: 0.4,
            ..BeamModel::sonar()
        };
        assert!(BeamTables::new(model, 0.05, 3.0, 3.0).is_err());
        assert!(BeamTables::new(BeamModel::sonar(), 0.05, f64::NAN, 3.0).is_err());
    }

    #[test]
    fn every_stencil_is_sorted_by_distance_band() {
        let tables = BeamTables::new(BeamModel::sonar(), 0.05, 3.0, 3.0).expect("valid");
        for quarter_bin in [0, 17, 45, 89] {
            let stencil = tables.stencil(quarter_bin);
            let mut last = 0;
            for entry in &stencil.entries {
                let band = (usize::from(entry.index) >> ANGLE_BITS) / BAND_BINS;
                assert!(band >= last);
                last = band;
            }
            assert_eq!(
                *stencil.band_ends.last().expect("bands") as usize,
                stencil.entries.len()
            );
        }
    }
}
