//! The simulated world: an occupancy raster with a precomputed distance field, so that a
//! ray is a handful of lookups and a collision check is one interpolation.

use crate::error::WorldError;
use mage_robot::Pose2D;
use std::f64::consts::SQRT_2;
use std::sync::Arc;

/// What a cell of the world holds, as the simulator sees it. Only `Free` cells can be
/// entered or seen through: unknown space counts as wall.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Cell {
    Free,
    Occupied,
    Unknown,
}

impl Cell {
    #[must_use]
    pub fn blocks(self) -> bool {
        self != Cell::Free
    }
}

/// Where a ray met a surface.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RayHit {
    /// Along the ray from its start to the surface.
    pub distance_m: f64,
    /// Angle between the reversed ray and the surface normal: 0 is head-on, π/2 grazing.
    pub incidence_rad: f64,
}

/// A static world: cells on a regular grid whose lower-left corner sits at `origin`
/// (the map_server convention), with every cell's clearance precomputed.
#[derive(Debug, Clone)]
pub struct World {
    name: String,
    resolution_m: f64,
    width_cells: usize,
    height_cells: usize,
    origin: Pose2D,
    origin_cos: f64,
    origin_sin: f64,
    /// Row-major, row 0 at the bottom (smallest y in the map's own frame).
    cells: Vec<Cell>,
    /// Approximate distance from a cell's centre to the nearest wall surface, negative
    /// inside walls (−resolution/2), for interpolated collision checks and normals.
    clearance_m: Vec<f32>,
    /// A step, in cells, that provably stays in free space from anywhere inside the cell;
    /// negative for cells that block, so the ray loop needs one load per step.
    safe_step_cells: Vec<f32>,
    default_start: Pose2D,
    /// Green things on the floor that are not rings (see [`Distractor`]).
    distractors: Vec<Distractor>,
}

/// A green object on the floor that a camera may mistake for a ring: the paper's green
/// ethernet cables in the robot lab (section 3.9.1). A straight cable from one map-frame
/// point to another; in a world file, `distractors: [[x1, y1, x2, y2], ...]` in metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Distractor {
    pub start_x_m: f64,
    pub start_y_m: f64,
    pub end_x_m: f64,
    pub end_y_m: f64,
}

impl World {
    /// Builds a world from cells given row-major with row 0 at the bottom. `default_start`
    /// of `None` picks the free point farthest from any wall.
    ///
    /// # Errors
    /// A non-positive resolution, or a cell count that does not match the size.
    pub fn from_cells(
        name: impl Into<String>,
        resolution_m: f64,
        origin: Pose2D,
        width_cells: usize,
        height_cells: usize,
        cells: Vec<Cell>,
        default_start: Option<Pose2D>,
    ) -> Result<World, WorldError> {
        let name = name.into();
        if !(resolution_m.is_finite() && resolution_m > 0.0) {
            return Err(WorldError::NonPositiveResolution {
                path: name.into(),
                resolution_m,
            });
        }
        if width_cells == 0 || height_cells == 0 || cells.len() != width_cells * height_cells {
            return Err(WorldError::BadSize {
                name,
                width_cells,
                height_cells,
                cells: cells.len(),
            });
        }
        let (origin_sin, origin_cos) = origin.theta_rad.sin_cos();
        let distance_cells = distance_to_walls(&cells, width_cells, height_cells);
        let half_cell_m = resolution_m / 2.0;
        let clearance_m = distance_cells
            .iter()
            .zip(&cells)
            .map(|(&distance, cell)| {
                if cell.blocks() {
                    -half_cell_m as f32
                } else {
                    (distance * resolution_m - half_cell_m) as f32
                }
            })
            .collect();
        // From any point of a free cell to any point of a wall cell is at least the
        // centre distance less half a diagonal at each end.
        let safe_step_cells = distance_cells
            .iter()
            .zip(&cells)
            .map(|(&distance, cell)| {
                if cell.blocks() {
                    -1.0
                } else {
                    (distance - SQRT_2).max(0.0) as f32
                }
            })
            .collect();
        let mut world = World {
            name,
            resolution_m,
            width_cells,
            height_cells,
            origin,
            origin_cos,
            origin_sin,
            cells,
            clearance_m,
            safe_step_cells,
            default_start: Pose2D::identity(),
            distractors: Vec::new(),
        };
        world.default_start = match default_start {
            Some(start) => start,
            None => world.most_open_point(),
        };
        Ok(world)
    }

    /// The built-in world of that name (see [`World::builtin_names`]).
    ///
    /// # Errors
    /// [`WorldError::UnknownBuiltin`], listing the known names.
    pub fn builtin(name: &str) -> Result<World, WorldError> {
        crate::builtin::build(name)
    }

    /// The built-in worlds: name and a one-line description.
    #[must_use]
    pub fn builtin_names() -> &'static [(&'static str, &'static str)] {
        crate::builtin::NAMES
    }

    /// The built-in world as a shared handle, as [`crate::SimBase::new`] wants it.
    ///
    /// # Errors
    /// As [`World::builtin`].
    pub fn builtin_shared(name: &str) -> Result<Arc<World>, WorldError> {
        Self::builtin(name).map(Arc::new)
    }

    /// The same world with these green distractors on its floor.
    #[must_use]
    pub fn with_distractors(mut self, distractors: Vec<Distractor>) -> World {
        self.distractors = distractors;
        self
    }

    /// The green distractors on the floor (none unless the world names some).
    #[must_use]
    pub fn distractors(&self) -> &[Distractor] {
        &self.distractors
    }

    #[must_use]
    pub fn name(&self) -> &str {
        &self.name
    }

    #[must_use]
    pub fn resolution_m(&self) -> f64 {
        self.resolution_m
    }

    #[must_use]
    pub fn width_cells(&self) -> usize {
        self.width_cells
    }

    #[must_use]
    pub fn height_cells(&self) -> usize {
        self.height_cells
    }

    /// The map-frame pose of the lower-left corner of the lower-left cell.
    #[must_use]
    pub fn origin(&self) -> Pose2D {
        self.origin
    }

    /// Where a robot is placed unless told otherwise: at least a body's width from walls.
    #[must_use]
    pub fn default_start(&self) -> Pose2D {
        self.default_start
    }

    /// The cells, one row at a time, **bottom row first** (row 0 holds the smallest y of
    /// the map's own frame; an image shows it last). Within a row, x grows.
    pub fn occupancy_rows(&self) -> std::slice::ChunksExact<'_, Cell> {
        self.cells.chunks_exact(self.width_cells)
    }

    /// The cell at column `column` (x) and row `row` (y, 0 at the bottom).
    #[must_use]
    pub fn cell(&self, column: usize, row: usize) -> Option<Cell> {
        (column < self.width_cells && row < self.height_cells)
            .then(|| self.cells[row * self.width_cells + column])
    }

    /// True where a body cannot be: walls, unknown cells and everything outside the map.
    #[must_use]
    pub fn is_occupied_at(&self, x_m: f64, y_m: f64) -> bool {
        let (grid_x, grid_y) = self.to_grid(x_m, y_m);
        self.index_of(grid_x, grid_y)
            .is_none_or(|index| self.cells[index].blocks())
    }

    /// Distance from a point to the nearest wall surface (negative inside walls), smooth
    /// between cell centres: the collision check of a round body is one call.
    #[must_use]
    pub fn clearance_at(&self, x_m: f64, y_m: f64) -> f64 {
        let (grid_x, grid_y) = self.to_grid(x_m, y_m);
        self.interpolated_clearance(grid_x, grid_y)
    }

    /// The direction, in the map frame, in which clearance grows fastest at a point: away
    /// from the nearest wall. `None` where the field is flat.
    #[must_use]
    pub fn away_from_walls(&self, x_m: f64, y_m: f64) -> Option<(f64, f64)> {
        let (grid_x, grid_y) = self.to_grid(x_m, y_m);
        let gradient_x = self.interpolated_clearance(grid_x + 0.5, grid_y)
            - self.interpolated_clearance(grid_x - 0.5, grid_y);
        let gradient_y = self.interpolated_clearance(grid_x, grid_y + 0.5)
            - self.interpolated_clearance(grid_x, grid_y - 0.5);
        let length = gradient_x.hypot(gradient_y);
        (length > 1e-12).then(|| {
            let (local_x, local_y) = (gradient_x / length, gradient_y / length);
            (
                self.origin_cos * local_x - self.origin_sin * local_y,
                self.origin_sin * local_x + self.origin_cos * local_y,
            )
        })
    }

    /// Casts a ray from a map-frame point. Returns the first wall (or the map's edge)
    /// within `max_range_m`, with the angle at which the ray meets it.
    ///
    /// Sphere-traces through the distance field far from walls and walks cell by cell
    /// near them, so the hit distance is the exact entry into the first wall cell.
    #[must_use]
    pub fn cast_ray(&self, x_m: f64, y_m: f64, angle_rad: f64, max_range_m: f64) -> Option<RayHit> {
        if !angle_rad.is_finite() {
            return None;
        }
        let (sin, cos) = angle_rad.sin_cos();
        self.cast_ray_along(x_m, y_m, cos, sin, max_range_m)
            .map(|(distance_m, cosine)| RayHit {
                distance_m,
                incidence_rad: cosine.clamp(-1.0, 1.0).acos(),
            })
    }

    /// [`World::cast_ray`] along a unit direction given in the map frame, returning the
    /// distance and the cosine of the incidence angle (1 head-on): the simulator's sensors
    /// rotate precomputed beam directions instead of taking a sine per ray.
    pub(crate) fn cast_ray_along(
        &self,
        x_m: f64,
        y_m: f64,
        direction_x: f64,
        direction_y: f64,
        max_range_m: f64,
    ) -> Option<(f64, f64)> {
        if !(x_m.is_finite()
            && y_m.is_finite()
            && direction_x.is_finite()
            && direction_y.is_finite())
            || max_range_m.is_nan()
        {
            return None;
        }
        let (start_x, start_y) = self.to_grid(x_m, y_m);
        let step_x = self.origin_cos * direction_x + self.origin_sin * direction_y;
        let step_y = -self.origin_sin * direction_x + self.origin_cos * direction_y;
        let max_cells = max_range_m / self.resolution_m;
        // Near walls the ray walks from cell boundary to cell boundary: which boundary it
        // meets next along each axis, and the ray length per cell along that axis.
        let (next_x, per_cell_x) = boundary_walk(step_x);
        let (next_y, per_cell_y) = boundary_walk(step_y);
        let mut travelled = 0.0_f64;
        let mut previous: Option<(usize, usize)> = None;
        // While walking, the cell is tracked exactly rather than recomputed from the
        // position, so a ray running along a boundary cannot stall on rounding.
        let mut walking: Option<(isize, isize)> = None;
        loop {
            let x = start_x + step_x * travelled;
            let y = start_y + step_y * travelled;
            let (column, row) = match walking {
                Some(cell) => cell,
                // Truncation is the floor for non-negative coordinates (without a libm
                // call per step); negative ones are outside either way.
                None if x >= 0.0 && y >= 0.0 => (x as isize, y as isize),
                None => (-1, -1),
            };
            let inside = column >= 0
                && row >= 0
                && (column as usize) < self.width_cells
                && (row as usize) < self.height_cells;
            if !inside {
                return Some(self.hit(travelled, previous, step_x, step_y));
            }
            let (column, row) = (column as usize, row as usize);
            let safe_step = f64::from(self.safe_step_cells[row * self.width_cells + column]);
            if safe_step < 0.0 {
                return Some(self.hit(travelled, previous, step_x, step_y));
            }
            if safe_step >= 1.0 {
                travelled += safe_step;
                walking = None;
            } else {
                // Near a wall: on to the next cell boundary, into the neighbouring cell.
                let to_x = per_cell_x.map_or(f64::INFINITY, |per_cell| {
                    (column as f64 + next_x - x) * per_cell
                });
                let to_y = per_cell_y.map_or(f64::INFINITY, |per_cell| {
                    (row as f64 + next_y - y) * per_cell
                });
                let (column, row) = (column as isize, row as isize);
                walking = Some(if to_x <= to_y {
                    travelled += to_x.max(0.0);
                    (column + if step_x > 0.0 { 1 } else { -1 }, row)
                } else {
                    travelled += to_y.max(0.0);
                    (column, row + if step_y > 0.0 { 1 } else { -1 })
                });
                previous = Some((column as usize, row as usize));
            }
            if travelled > max_cells {
                return None;
            }
        }
    }

    fn hit(
        &self,
        travelled_cells: f64,
        last_free: Option<(usize, usize)>,
        step_x: f64,
        step_y: f64,
    ) -> (f64, f64) {
        let cosine = last_free.map_or(1.0, |(column, row)| {
            self.incidence_cosine(column as isize, row as isize, step_x, step_y)
        });
        (travelled_cells * self.resolution_m, cosine)
    }

    /// Writes the world as a map_server map: `yaml_path` and a binary PGM beside it with
    /// the same stem, in trinary mode with map_saver's values (free 254, wall 0, unknown
    /// 205). Loading it back gives the same cells.
    ///
    /// # Errors
    /// [`WorldError::Write`] naming the file that could not be written.
    pub fn write_map_server(&self, yaml_path: &std::path::Path) -> Result<(), WorldError> {
        crate::map_file::write(self, yaml_path)
    }

    /// The map-frame point to grid coordinates in cells (cell (i, j) spans [i, i+1)).
    fn to_grid(&self, x_m: f64, y_m: f64) -> (f64, f64) {
        let dx = x_m - self.origin.x_m;
        let dy = y_m - self.origin.y_m;
        (
            (self.origin_cos * dx + self.origin_sin * dy) / self.resolution_m,
            (-self.origin_sin * dx + self.origin_cos * dy) / self.resolution_m,
        )
    }

    /// The map-frame centre of a cell.
    #[must_use]
    pub fn cell_centre(&self, column: usize, row: usize) -> (f64, f64) {
        let local_x = (column as f64 + 0.5) * self.resolution_m;
        let local_y = (row as f64 + 0.5) * self.resolution_m;
        (
            self.origin.x_m + self.origin_cos * local_x - self.origin_sin * local_y,
            self.origin.y_m + self.origin_sin * local_x + self.origin_cos * local_y,
        )
    }

    fn index_of(&self, grid_x: f64, grid_y: f64) -> Option<usize> {
        if !(grid_x >= 0.0 && grid_y >= 0.0) {
            return None;
        }
        let column = grid_x as usize;
        let row = grid_y as usize;
        (column < self.width_cells && row < self.height_cells)
            .then_some(row * self.width_cells + column)
    }

    fn clearance_of_cell(&self, column: isize, row: isize) -> f64 {
        if column < 0
            || row < 0
            || column >= self.width_cells as isize
            || row >= self.height_cells as isize
        {
            return -self.resolution_m / 2.0;
        }
        f64::from(self.clearance_m[row as usize * self.width_cells + column as usize])
    }

    fn interpolated_clearance(&self, grid_x: f64, grid_y: f64) -> f64 {
        if !(grid_x.is_finite() && grid_y.is_finite()) {
            return -self.resolution_m / 2.0;
        }
        // Cell centres sit at half-integers.
        let u = grid_x - 0.5;
        let v = grid_y - 0.5;
        let column = u.floor();
        let row = v.floor();
        let fraction_x = u - column;
        let fraction_y = v - row;
        let (column, row) = (column as isize, row as isize);
        let lower = self.clearance_of_cell(column, row) * (1.0 - fraction_x)
            + self.clearance_of_cell(column + 1, row) * fraction_x;
        let upper = self.clearance_of_cell(column, row + 1) * (1.0 - fraction_x)
            + self.clearance_of_cell(column + 1, row + 1) * fraction_x;
        lower * (1.0 - fraction_y) + upper * fraction_y
    }

    /// The cosine of the angle between the reversed ray and the wall normal, the normal
    /// taken as the clearance gradient (Sobel) at the last free cell the ray crossed: it
    /// points away from the wall on the ray's side even for walls one cell thick.
    fn incidence_cosine(&self, column: isize, row: isize, step_x: f64, step_y: f64) -> f64 {
        let c = |dc: isize, dr: isize| self.clearance_of_cell(column + dc, row + dr);
        let gradient_x =
            (c(1, -1) + 2.0 * c(1, 0) + c(1, 1)) - (c(-1, -1) + 2.0 * c(-1, 0) + c(-1, 1));
        let gradient_y =
            (c(-1, 1) + 2.0 * c(0, 1) + c(1, 1)) - (c(-1, -1) + 2.0 * c(0, -1) + c(1, -1));
        let length = gradient_x.hypot(gradient_y);
        if length < 1e-12 {
            return 1.0;
        }
        -(step_x * gradient_x + step_y * gradient_y) / length
    }

    /// The free cell centre farthest from any wall (the first one in row order on ties).
    fn most_open_point(&self) -> Pose2D {
        let best = self.clearance_m.iter().enumerate().fold(
            (0, f32::NEG_INFINITY),
            |best, (index, &clearance)| {
                if clearance > best.1 {
                    (index, clearance)
                } else {
                    best
                }
            },
        );
        let (x_m, y_m) = self.cell_centre(best.0 % self.width_cells, best.0 / self.width_cells);
        Pose2D::new(x_m, y_m, self.origin.theta_rad)
    }
}

/// For a ray's step along one axis: the offset, from a cell's lower corner, of the cell
/// boundary it meets next, and the ray length per cell moved along that axis (none for a
/// ray parallel to the axis's boundaries).
fn boundary_walk(step: f64) -> (f64, Option<f64>) {
    if step > 0.0 {
        (1.0, Some(1.0 / step))
    } else if step < 0.0 {
        (0.0, Some(1.0 / step))
    } else {
        (0.0, None)
    }
}

/// Euclidean distance, in cells, from every cell centre to the nearest blocking cell
/// centre, counting everything outside the grid as blocking (Felzenszwalb & Huttenlocher's
/// separable transform, run on the grid padded by one wall cell on each side).
fn distance_to_walls(cells: &[Cell], width: usize, height: usize) -> Vec<f64> {
    const FAR: f64 = 1e20;
    let padded_width = width + 2;
    let padded_height = height + 2;
    let mut squared = vec![0.0_f64; padded_width * padded_height];
    for row in 0..height {
        for column in 0..width {
            if !cells[row * width + column].blocks() {
                squared[(row + 1) * padded_width + column + 1] = FAR;
            }
        }
    }
    let longest = padded_width.max(padded_height);
    let mut scratch = Scratch::new(longest);
    let mut line = vec![0.0; longest];
    for column in 0..padded_width {
        for row in 0..padded_height {
            line[row] = squared[row * padded_width + column];
        }
        scratch.transform(&mut line[..padded_height]);
        for row in 0..padded_height {
            squared[row * padded_width + column] = line[row];
        }
    }
    for row in 0..padded_height {
        let span = row * padded_width..(row + 1) * padded_width;
        scratch.transform(&mut squared[span]);
    }
    let mut distance = Vec::with_capacity(width * height);
    for row in 0..height {
        for column in 0..width {
            distance.push(squared[(row + 1) * padded_width + column + 1].sqrt());
        }
    }
    distance
}

/// Buffers of the one-dimensional squared distance transform (lower envelope of parabolas).
struct Scratch {
    output: Vec<f64>,
    vertices: Vec<usize>,
    boundaries: Vec<f64>,
}

impl Scratch {
    fn new(length: usize) -> Self {
        Self {
            output: vec![0.0; length],
            vertices: vec![0; length],
            boundaries: vec![0.0; length + 1],
        }
    }

    fn transform(&mut self, values: &mut [f64]) {
        let n = values.len();
        if n == 0 {
            return;
        }
        let intersection = |values: &[f64], q: usize, p: usize| {
            let (qf, pf) = (q as f64, p as f64);
            ((values[q] + qf * qf) - (values[p] + pf * pf)) / (2.0 * qf - 2.0 * pf)
        };
        let mut k = 0;
        self.vertices[0] = 0;
        self.boundaries[0] = f64::NEG_INFINITY;
        self.boundaries[1] = f64::INFINITY;
        for q in 1..n {
            // The first boundary is −∞, so the walk back always stops at k = 0.
            let mut s = intersection(values, q, self.vertices[k]);
            while k > 0 && s <= self.boundaries[k] {
                k -= 1;
                s = intersection(values, q, self.vertices[k]);
            }
            k += 1;
            self.vertices[k] = q;
            self.boundaries[k] = s;
            self.boundaries[k + 1] = f64::INFINITY;
        }
        k = 0;
        for q in 0..n {
            while self.boundaries[k + 1] < q as f64 {
                k += 1;
            }
            let offset = q as f64 - self.vertices[k] as f64;
            self.output[q] = offset * offset + values[self.vertices[k]];
        }
        values.copy_from_slice(&self.output[..n]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::f64::consts::{FRAC_PI_2, PI};

    /// An open box `width` × `height` cells with a one-cell wall around it.
    pub(crate) fn boxed(width: usize, height: usize, resolution_m: f64) -> World {
        let mut cells = vec![Cell::Free; width * height];
        for row in 0..height {
            for column in 0..width {
                if row == 0 || column == 0 || row == height - 1 || column == width - 1 {
                    cells[row * width + column] = Cell::Occupied;
                }
            }
        }
        World::from_cells(
            "box",
            resolution_m,
            Pose2D::identity(),
            width,
            height,
            cells,
            None,
        )
        .unwrap()
    }

    #[test]
    fn distance_transform_matches_brute_force() {
        let width = 23;
        let height = 17;
        let cells: Vec<Cell> = (0..width * height)
            .map(|i| {
                if (i * 7919) % 31 == 0 {
                    Cell::Occupied
                } else {
                    Cell::Free
                }
            })
            .collect();
        let fast = distance_to_walls(&cells, width, height);
        for row in 0..height {
            for column in 0..width {
                let mut best = f64::INFINITY;
                for r in -1..=height as isize {
                    for c in -1..=width as isize {
                        let outside = r < 0 || c < 0 || r >= height as isize || c >= width as isize;
                        if outside || cells[r as usize * width + c as usize].blocks() {
                            let d =
                                ((r - row as isize).pow(2) + (c - column as isize).pow(2)) as f64;
                            best = best.min(d.sqrt());
                        }
                    }
                }
                assert!((fast[row * width + column] - best).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn a_ray_reports_the_wall_ahead_head_on() {
        let world = boxed(100, 60, 0.05);
        // Inner face of the east wall is at x = 99 cells = 4.95 m.
        let hit = world.cast_ray(1.0, 1.5, 0.0, 10.0).expect("wall ahead");
        assert!((hit.distance_m - 3.95).abs() < 1e-6, "{hit:?}");
        assert!(hit.incidence_rad.abs() < 1e-6);
        let oblique = world
            .cast_ray(1.0, 1.5, PI / 4.0, 10.0)
            .expect("wall ahead");
        assert!(
            (oblique.incidence_rad - PI / 4.0).abs() < 0.05,
            "{oblique:?}"
        );
        assert!(world.cast_ray(1.0, 1.5, 0.0, 3.0).is_none());
    }

    #[test]
    fn a_ray_along_a_cell_boundary_reaches_the_wall() {
        let world = boxed(100, 60, 0.05);
        // x = 1.0 m is a boundary between columns; cos(π/2) is not quite zero.
        let north = world
            .cast_ray(1.0, 0.06, FRAC_PI_2, 10.0)
            .expect("north wall");
        assert!((north.distance_m - 2.89).abs() < 1e-6, "{north:?}");
        let west = world.cast_ray(4.0, 1.0, PI, 10.0).expect("west wall");
        assert!((west.distance_m - 3.95).abs() < 1e-6, "{west:?}");
        let along_wall = world.cast_ray(0.06, 0.05, 0.0, 10.0).expect("east wall");
        assert!(
            (along_wall.distance_m - 4.89).abs() < 1e-6,
            "{along_wall:?}"
        );
    }

    #[test]
    fn a_diagonal_wall_has_a_diagonal_normal() {
        // Everything above the line y = x (in cells) is wall: a 45° staircase.
        let size = 200;
        let cells = (0..size * size)
            .map(|index| {
                if index / size > index % size {
                    Cell::Occupied
                } else {
                    Cell::Free
                }
            })
            .collect();
        let world =
            World::from_cells("d", 0.05, Pose2D::identity(), size, size, cells, None).unwrap();
        // From (6, 3) the wall's normal points to (1, −1): straight at it is 3π/4.
        let head_on = world
            .cast_ray(6.0, 3.0, 3.0 * PI / 4.0, 10.0)
            .expect("wall");
        assert!(
            (head_on.distance_m - 3.0 / SQRT_2).abs() < 0.05,
            "{head_on:?}"
        );
        assert!(head_on.incidence_rad < 10_f64.to_radians(), "{head_on:?}");
        let oblique = world.cast_ray(6.0, 3.0, FRAC_PI_2, 10.0).expect("wall");
        assert!(
            (oblique.incidence_rad - PI / 4.0).abs() < 10_f64.to_radians(),
            "{oblique:?}"
        );
    }

    #[test]
    fn outside_the_map_is_wall() {
        let world = boxed(10, 10, 0.1);
        assert!(world.is_occupied_at(-0.5, 0.5));
        assert!(world.is_occupied_at(0.5, 1.5));
        assert!(!world.is_occupied_at(0.5, 0.5));
        assert!(world.is_occupied_at(f64::NAN, 0.5));
        assert!(world.clearance_at(0.5, 0.5) > 0.3);
    }

    #[test]
    fn a_rotated_origin_rotates_the_map() {
        let mut cells = vec![Cell::Free; 40 * 20];
        for row in 0..20 {
            cells[row * 40 + 39] = Cell::Occupied;
        }
        let origin = Pose2D::new(1.0, 2.0, FRAC_PI_2);
        let world = World::from_cells("r", 0.1, origin, 40, 20, cells, None).unwrap();
        // The map's x axis points along map-frame +y: the wall column is at y = 2 + 3.9.
        let hit = world.cast_ray(0.0, 2.5, FRAC_PI_2, 10.0).expect("wall");
        assert!((hit.distance_m - 3.4).abs() < 1e-6, "{hit:?}");
        assert!(world.is_occupied_at(0.5, 2.0 + 3.95));
        assert!(!world.is_occupied_at(0.5, 2.0 + 3.85));
    }

    proptest! {
        #[test]
        fn sphere_tracing_agrees_with_fine_marching(x in 0.1..4.9f64, y in 0.1..2.9f64, angle in -PI..PI) {
            let mut world = boxed(100, 60, 0.05);
            // A pillar and a thin post to make the field uneven.
            let mut cells: Vec<Cell> = world.cells.clone();
            for row in 25..35 { for column in 40..50 { cells[row * 100 + column] = Cell::Occupied; } }
            cells[10 * 100 + 80] = Cell::Occupied;
            world = World::from_cells("p", 0.05, Pose2D::identity(), 100, 60, cells, None).unwrap();
            prop_assume!(!world.is_occupied_at(x, y));
            let hit = world.cast_ray(x, y, angle, 20.0).expect("closed box");
            let (dx, dy) = (angle.cos(), angle.sin());
            let mut t = 0.0;
            while !world.is_occupied_at(x + dx * t, y + dy * t) { t += 1e-4; }
            prop_assert!((hit.distance_m - t).abs() < 2e-3, "cast {} marched {}", hit.distance_m, t);
        }
    }
}
