//! # mage-grid: the sonar evidence grid
//!
//! The robot's metric map (paper sections 2.3 and 3.8.1): a 2-D grid of occupancy
//! evidence, every cell starting at 0.5 ("unknown"), into which the map schema enters the
//! sonar and infrared readings of the state vector with a beam model (by default constant
//! empty evidence before the echo, after Thrun, Burgard and Fox; the paper's Moravec–Elfes
//! profile on request, [`BeamModel::sonar_moravec`]), and the robot's own body as
//! certainly empty.
//!
//! - [`EvidenceGrid`] holds the cells, in tiles of [`TILE_SIDE_CELLS`] square allocated as
//!   readings reach them, so the map grows with the building; [`GridConfig`] sets the cell
//!   size (5 cm) and the largest extent it may reach (1 km square, centred on the start).
//! - [`BeamModel`] is the sensor model; [`EvidenceGrid::enter_beam`] its fast update,
//!   [`EvidenceGrid::enter_beam_reference`] the plain per-cell one it is checked against.
//! - [`MappingRules`] say which readings are believed (paper 3.6.1);
//!   [`EvidenceGrid::enter_range_pair`] makes a sonar and the infrared facing its way one
//!   continuous range sensor; [`EvidenceGrid::enter_state`] does a whole state vector.
//! - [`EvidenceGrid::is_clear_corridor`] traces a robot-wide straight corridor, for the
//!   tight-string topological map of `mage-topo`.
//! - [`EvidenceGrid::frontiers`] finds the boundaries between free and never-seen space
//!   ([`Frontier`], [`FrontierRule`]), for frontier exploration.
//! - [`EvidenceGrid::write_png`] draws the paper's pictures, [`EvidenceGrid::write_ros_map`]
//!   writes a ROS `map_server` map that [`RosMap::read`] (or the simulator) loads back.
//! - [`map_quality`] scores a map against ground truth.
//! - [`MapSchema`] is the middle layer's mapping schema (`mage_schema::names::MAP`): it
//!   keeps the grid in the blackboard's products and enters each period's new readings
//!   at the pose estimate; [`MapStats`] counts what it entered.
//!
//! ## Where it sits
//!
//! ```text
//!  RobotState (watch) ──▶ map schema ──enter_state──▶ EvidenceGrid ──is_clear_corridor──▶ TopoMap
//!                                                          └──write_png / write_ros_map──▶ files
//! ```
//!
//! No tasks, no clocks: the scheduler of `mage-schema` runs [`MapSchema`] at its period,
//! and the grid lives in the blackboard, where the path schema of `mage-topo` reads it.
//!
//! ## The key decisions: `i8` log-odds in tiles, and precomputed stencils
//!
//! A cell is one `i8` of log-odds in fixed point (16 units per nat), clamped to
//! p ∈ \[0.01, 0.99\]. Log-odds make Bayesian evidence a plain addition, the clamp keeps
//! the map able to change its mind (a door that opens), and an `i8` makes the addition
//! a cheap saturating add; a 30 m map's worth of cells is 360 kB, which stays in the L2
//! cache the update is bound by. The beam tables, shared by all clones of a grid, add
//! about 1.3 MB.
//!
//! The cells live in 64 × 64 tiles (3.2 m, 4 kB) on a lattice fixed at the start, and
//! only the tiles a reading has reached hold memory: ten minutes in `hicks` cost about
//! 1 kB per square metre seen (`mage bench`'s `grid.bytes_per_m2_seen`: 998), an 80 m
//! corridor is 50 tiles, and a building of any size fits the 1 km lattice. A beam resolves
//! the few tiles its wedge covers once, then adds per cell through shifts and masks. That
//! costs the update about two fifths of its speed against one flat array (412 M cells/s
//! before, 215–270 M after, same bench and machine) and the whole stack little (ten
//! minutes in `hicks`: 2207 and 2305× real time before, 1961 and 2212× after). Tiles are
//! shared by `Arc` between clones, so the viewer's and the recorder's snapshots copy
//! pointers, and the next update copies only the tiles it writes.
//!
//! The update is bound by the number of cells a beam covers (≈ 1 800 for a 3 m sonar
//! reading with a 55° cone). The model is defined on a quantized domain (transducer at its
//! cell's centre, heading to a degree, ranges in half-cell bins; see `model.rs`), so each
//! heading's wedge is a precomputed *stencil*, its cells sorted by distance, and each
//! reading's effect a row of a precomputed table. An update walks the stencil up to the
//! reading's range adding table entries: no `sqrt`, `atan2` or `ln` per cell. (The
//! stencil is sorted in 20 cm distance bands, row by row within a band, so that
//! neighbouring cells share cache lines.) The
//! reference update evaluates the same model per cell in floating point; the two agree
//! cell for cell (a property test).
//!
//! Measured before the tiles (criterion, release, one core of the shared 2-core development
//! machine under a load average of 5–9, so ±20 %; 256 random 0.3–3 m readings over a 30 m
//! grid, about 660 cells each; the tiled update is about 0.6 of these):
//!
//! | update | cells/s | speedup |
//! |---|---|---|
//! | optimized, with angular gradient | 446 M | 59× |
//! | optimized, without (default) | 379 M | 38× |
//! | reference, with angular gradient | 7.6 M | |
//! | reference, without | 10.1 M | |
//! | optimized, whole rings of 16 from one pose | 419 M | |
//!
//! The paper found dropping the angular gradient halved the map schema's time; the
//! per-cell reference shows the same effect (a third faster without it), while the
//! tabulated update costs the same either way (the two figures swap places between runs).
//! The default is without the gradient because the maps were no worse
//! ([`BeamModel::sonar`] has the figures). A corridor trace 0.5 m wide and 1–6 m long
//! takes about 5 µs (≈ 200 000 traces/s, the same with tiles: a row of a corridor is read
//! a tile's stretch at a time, and a stretch no tile holds is all unknown).
//!
//! ## Conventions
//!
//! - Map frame per REP-103; the grid is axis-aligned with it, row 0 the southernmost.
//! - PNG: the paper's colours (black empty, white occupied, grey unknown). ROS PGM: the
//!   ROS trinary convention (white free, black occupied, 205 unknown; thresholds
//!   0.65 / 0.196, `negate: 0`).
//! - A no-echo sonar reading is skipped by default ([`NoEchoPolicy`] says why).
//!
//! ```
//! use mage_grid::{EvidenceGrid, GridConfig};
//! use mage_robot::{Pose2D, RobotProfile};
//!
//! let profile = RobotProfile::magellan_pro();
//! let start = Pose2D::new(0.0, 0.0, 0.0);
//! let mut grid = EvidenceGrid::new(&GridConfig::default(), &start)?;
//! // The front sonar (index 11) hears a wall 2 m ahead of the transducer, five times:
//! // one reading is weak evidence, several add up.
//! for _ in 0..5 {
//!     grid.enter_sonar(&start, &profile.sonar[11], Some(2.0))?;
//! }
//! grid.enter_footprint(&start, profile.body_radius_m);
//! assert!(grid.probability_at(2.2, 0.0).unwrap() > 0.65); // the wall
//! assert!(grid.probability_at(1.0, 0.0).unwrap() < 0.5); // free space before it
//! assert!(grid.is_clear_corridor((0.0, 0.0), (1.5, 0.0), 0.5));
//! # Ok::<(), mage_grid::GridError>(())
//! ```

mod corridor;
mod error;
mod export;
mod frontier;
mod geometry;
mod grid;
mod mapping;
mod model;
mod quality;
mod schema;
mod tiles;

pub use corridor::{CorridorRule, UnknownCells};
pub use error::GridError;
pub use export::{ROS_FREE_THRESHOLD, ROS_OCCUPIED_THRESHOLD, RosMap, RosMapMetadata, Trinary};
pub use frontier::{Frontier, FrontierRule, FrontierSearch};
pub use geometry::{Cell, GridGeometry};
pub use grid::{BeamKind, EvidenceGrid, GridConfig};
pub use mapping::{Entered, EntrySummary, MappingRules, NoEchoPolicy, pair_by_heading};
pub use model::{
    ANGLE_BINS, BeamModel, EmptyProfile, LOG_ODDS_UNITS_PER_NAT, units_to_probability,
};
pub use quality::{
    FREE_BELOW, MapQuality, OCCUPIED_ABOVE, TruthRaster, WALL_TOLERANCE_M, map_quality,
};
pub use schema::{MapSchema, MapStats};
pub use tiles::TILE_SIDE_CELLS;
