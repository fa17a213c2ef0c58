//! The built-in worlds, drawn in code: rooms are carved out of solid rock and furniture
//! is filled back in, so walls are whatever is left between the carved spaces. x points
//! east and y north; both maps have their origin at (0, 0).

use crate::error::WorldError;
use crate::world::{Cell, Distractor, World};
use mage_robot::Pose2D;
use std::f64::consts::{FRAC_PI_2, PI};

pub(crate) const NAMES: &[(&str, &str)] = &[
    (
        "hicks",
        "Hicks Hall (paper fig. 18): a 10 m west-east hallway, three doors, two small rooms, the other room west, start in the north-east corner; 5 cm cells",
    ),
    (
        "lab",
        "a cluttered 10 x 8 m lab after Sproul: three rows of desks with chairs on thin legs, a pillar, two green cables on the floor; 2 cm cells",
    ),
    (
        "offices",
        "an office floor 80 m long: a 2 m corridor west to east with sixteen 4 x 4 m offices off it, eight each side, start at the west end; 5 cm cells",
    ),
    (
        "loop",
        "a 2 m corridor round a 20 x 8 m block, 64 m round (the loop closure test of --localize slam), start in the south-west corner facing east; 5 cm cells",
    ),
];

pub(crate) fn build(name: &str) -> Result<World, WorldError> {
    match name {
        "hicks" => hicks(),
        "lab" => lab(),
        "offices" => offices(),
        "loop" => corridor_loop(),
        _ => Err(WorldError::UnknownBuiltin {
            name: name.to_owned(),
            known: NAMES
                .iter()
                .map(|(known, _)| *known)
                .collect::<Vec<_>>()
                .join(", "),
        }),
    }
}

/// A raster being drawn, in metres. Rectangles are half-open and select cells by centre.
struct Canvas {
    resolution_m: f64,
    width: usize,
    height: usize,
    cells: Vec<Cell>,
}

impl Canvas {
    fn solid(width_m: f64, height_m: f64, resolution_m: f64) -> Self {
        let width = (width_m / resolution_m).round() as usize;
        let height = (height_m / resolution_m).round() as usize;
        Self {
            resolution_m,
            width,
            height,
            cells: vec![Cell::Occupied; width * height],
        }
    }

    fn centre(&self, index: usize) -> f64 {
        (index as f64 + 0.5) * self.resolution_m
    }

    fn set_rectangle(&mut self, x0_m: f64, y0_m: f64, x1_m: f64, y1_m: f64, cell: Cell) {
        for row in 0..self.height {
            let y = self.centre(row);
            if y < y0_m || y >= y1_m {
                continue;
            }
            for column in 0..self.width {
                let x = self.centre(column);
                if x >= x0_m && x < x1_m {
                    self.cells[row * self.width + column] = cell;
                }
            }
        }
    }

    fn carve(&mut self, x0_m: f64, y0_m: f64, x1_m: f64, y1_m: f64) {
        self.set_rectangle(x0_m, y0_m, x1_m, y1_m, Cell::Free);
    }

    fn fill(&mut self, x0_m: f64, y0_m: f64, x1_m: f64, y1_m: f64) {
        self.set_rectangle(x0_m, y0_m, x1_m, y1_m, Cell::Occupied);
    }

    /// A round post; always at least the cell under its centre, however thin.
    fn post(&mut self, x_m: f64, y_m: f64, radius_m: f64) {
        for row in 0..self.height {
            for column in 0..self.width {
                let dx = self.centre(column) - x_m;
                let dy = self.centre(row) - y_m;
                if dx.hypot(dy) <= radius_m {
                    self.cells[row * self.width + column] = Cell::Occupied;
                }
            }
        }
        let column = (x_m / self.resolution_m) as usize;
        let row = (y_m / self.resolution_m) as usize;
        if column < self.width && row < self.height {
            self.cells[row * self.width + column] = Cell::Occupied;
        }
    }

    fn finish(self, name: &str, start: Pose2D) -> Result<World, WorldError> {
        World::from_cells(
            name,
            self.resolution_m,
            Pose2D::identity(),
            self.width,
            self.height,
            self.cells,
            Some(start),
        )
    }
}

/// Hicks Hall, after the paper's figure 18: 16 × 9 m, 5 cm cells, 12 cm walls.
fn hicks() -> Result<World, WorldError> {
    let mut canvas = Canvas::solid(16.0, 9.0, 0.05);
    // The hallway, 10 m west to east and 1.9 m wide.
    canvas.carve(3.5, 3.5, 13.5, 5.4);
    // The north-east corner area where runs start; the hallway opens into it.
    canvas.carve(13.5, 3.5, 15.88, 8.88);
    // The other room, at the west end, through the first door.
    canvas.carve(0.12, 1.0, 3.38, 8.0);
    canvas.carve(3.38, 3.85, 3.5, 5.05);
    // A small room south of the hallway, through the second door.
    canvas.carve(3.5, 0.12, 7.0, 3.38);
    canvas.carve(5.0, 3.38, 6.2, 3.5);
    // A small room north of the hallway, through the third door.
    canvas.carve(8.0, 5.52, 13.38, 8.88);
    canvas.carve(10.0, 5.4, 11.2, 5.52);
    // Facing west, down the hallway (paper fig. 17).
    canvas.finish("hicks", Pose2D::new(14.7, 7.2, PI))
}

/// A lab after Sproul: a 10 × 8 m room, 2 cm cells, three rows of desks with chairs
/// whose 2.5 cm legs stand 0.4 m apart, and a pillar. Every aisle is at least 1 m clear.
fn lab() -> Result<World, WorldError> {
    const DESK_DEPTH_M: f64 = 0.75;
    const ROW_PITCH_M: f64 = 2.3;
    const LEG_RADIUS_M: f64 = 0.0125;
    let mut canvas = Canvas::solid(10.24, 8.24, 0.02);
    canvas.carve(0.12, 0.12, 10.12, 8.12);
    for row in 0..3 {
        let desk_south_m = 1.12 + ROW_PITCH_M * f64::from(row);
        let desk_north_m = desk_south_m + DESK_DEPTH_M;
        for (west_m, east_m) in [(1.2, 4.2), (5.8, 8.8)] {
            canvas.fill(west_m, desk_south_m, east_m, desk_north_m);
            // Two chairs per run of desks, pulled up on the north side.
            for chair_x_m in [west_m + 0.75, east_m - 0.75] {
                for leg_dx_m in [-0.2, 0.2] {
                    for leg_dy_m in [0.12, 0.52] {
                        canvas.post(chair_x_m + leg_dx_m, desk_north_m + leg_dy_m, LEG_RADIUS_M);
                    }
                }
            }
        }
    }
    canvas.post(5.0, 5.1, 0.2);
    // The paper's green ethernet cables (section 3.9.1): one from the middle desks to
    // the pillar across the central aisle, one along the west wall.
    let cables = vec![
        Distractor {
            start_x_m: 4.2,
            start_y_m: 3.8,
            end_x_m: 4.85,
            end_y_m: 4.95,
        },
        Distractor {
            start_x_m: 0.2,
            start_y_m: 2.0,
            end_x_m: 0.2,
            end_y_m: 6.0,
        },
    ];
    canvas
        .finish("lab", Pose2D::new(5.0, 1.5, FRAC_PI_2))
        .map(|world| world.with_distractors(cables))
}

/// A corridor loop, where odometry alone drifts past the 1 m match gate before the robot
/// is back at its first ring: 26 × 14 m, a 2 m corridor round a solid 20 × 8 m block, 64 m
/// along its middle.
fn corridor_loop() -> Result<World, WorldError> {
    let mut canvas = Canvas::solid(26.0, 14.0, 0.05);
    canvas.carve(1.0, 1.0, 25.0, 3.0);
    canvas.carve(1.0, 11.0, 25.0, 13.0);
    canvas.carve(1.0, 3.0, 3.0, 11.0);
    canvas.carve(23.0, 3.0, 25.0, 11.0);
    canvas.finish("loop", Pose2D::new(2.0, 2.0, 0.0))
}

/// An office floor longer than any grid of fixed extent holds: an 80 m corridor, 2 m
/// wide, with sixteen offices 4 m square off it (eight each side, 1 m doors, 5 m apart),
/// and a lobby at the west end where runs start, facing east down the corridor.
fn offices() -> Result<World, WorldError> {
    const WALL_M: f64 = 0.12;
    let mut canvas = Canvas::solid(80.0, 11.0, 0.05);
    let (corridor_south_m, corridor_north_m) = (4.5, 6.5);
    canvas.carve(WALL_M, corridor_south_m, 80.0 - WALL_M, corridor_north_m);
    // The lobby: 4 m of the west end, 6 m deep.
    canvas.carve(WALL_M, 2.5, 4.0, 8.5);
    for office in 0..8 {
        let west_m = 6.0 + 9.0 * f64::from(office);
        let east_m = west_m + 4.0;
        let door_m = west_m + 1.5;
        // North side: a room, and a door through the corridor's wall.
        canvas.carve(
            west_m,
            corridor_north_m + WALL_M,
            east_m,
            corridor_north_m + WALL_M + 4.0,
        );
        canvas.carve(
            door_m,
            corridor_north_m,
            door_m + 1.0,
            corridor_north_m + WALL_M,
        );
        // South side, staggered by half a pitch.
        let (west_m, east_m, door_m) = (west_m + 4.5, east_m + 4.5, door_m + 4.5);
        if east_m < 80.0 - WALL_M {
            canvas.carve(
                west_m,
                corridor_south_m - WALL_M - 4.0,
                east_m,
                corridor_south_m - WALL_M,
            );
            canvas.carve(
                door_m,
                corridor_south_m - WALL_M,
                door_m + 1.0,
                corridor_south_m,
            );
        }
    }
    canvas.finish("offices", Pose2D::new(2.0, 5.5, 0.0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::VecDeque;

    /// Cells reachable from `start` through cells where `passable` holds (4-connected).
    fn reachable(
        world: &World,
        start: (f64, f64),
        passable: impl Fn(usize, usize) -> bool,
    ) -> Vec<bool> {
        let (width, height) = (world.width_cells(), world.height_cells());
        let resolution = world.resolution_m();
        let mut seen = vec![false; width * height];
        let first = (
            (start.0 / resolution) as usize,
            (start.1 / resolution) as usize,
        );
        let mut queue = VecDeque::from([first]);
        seen[first.1 * width + first.0] = true;
        while let Some((column, row)) = queue.pop_front() {
            let neighbours = [
                (column.wrapping_sub(1), row),
                (column + 1, row),
                (column, row.wrapping_sub(1)),
                (column, row + 1),
            ];
            for (c, r) in neighbours {
                if c < width && r < height && !seen[r * width + c] && passable(c, r) {
                    seen[r * width + c] = true;
                    queue.push_back((c, r));
                }
            }
        }
        seen
    }

    #[test]
    fn every_builtin_has_connected_free_space_and_an_open_start() {
        for (name, description) in World::builtin_names() {
            assert!(!description.is_empty());
            let world = World::builtin(name).unwrap();
            assert_eq!(world.name(), *name);
            let start = world.default_start();
            assert!(
                world.clearance_at(start.x_m, start.y_m) >= 0.6,
                "{name}: start clearance {}",
                world.clearance_at(start.x_m, start.y_m)
            );
            let seen = reachable(&world, (start.x_m, start.y_m), |c, r| {
                world.cell(c, r) == Some(Cell::Free)
            });
            for (row, cells) in world.occupancy_rows().enumerate() {
                for (column, cell) in cells.iter().enumerate() {
                    if *cell == Cell::Free {
                        assert!(
                            seen[row * world.width_cells() + column],
                            "{name}: ({column}, {row}) cut off"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn a_robot_fits_through_every_hicks_door() {
        let world = World::builtin("hicks").unwrap();
        let start = world.default_start();
        let body_m = 0.26;
        let seen = reachable(&world, (start.x_m, start.y_m), |c, r| {
            let (x, y) = world.cell_centre(c, r);
            world.clearance_at(x, y) >= body_m
        });
        // The other room, the south room, the north room and the west end of the hall.
        for (x, y) in [(1.7, 4.5), (5.2, 1.7), (10.7, 7.2), (4.0, 4.45)] {
            let index = (y / 0.05) as usize * world.width_cells() + (x / 0.05) as usize;
            assert!(seen[index], "({x}, {y}) is out of a robot's reach");
        }
    }

    #[test]
    fn the_lab_aisles_are_a_metre_wide_and_all_reachable() {
        let world = World::builtin("lab").unwrap();
        let start = world.default_start();
        let seen = reachable(&world, (start.x_m, start.y_m), |c, r| {
            let (x, y) = world.cell_centre(c, r);
            world.clearance_at(x, y) >= 0.26
        });
        // Centres of the south, between-row and north aisles and the three columns.
        let aisles = [
            (2.5, 0.62),
            (2.5, 2.91),
            (7.3, 5.21),
            (2.5, 7.57),
            (0.66, 4.0),
            (5.0, 4.0),
            (9.46, 4.0),
        ];
        for (x, y) in aisles {
            // Half a metre each side, less a cell of raster error.
            assert!(
                world.clearance_at(x, y) >= 0.48,
                "({x}, {y}): {}",
                world.clearance_at(x, y)
            );
            let index = (y / 0.02) as usize * world.width_cells() + (x / 0.02) as usize;
            assert!(seen[index], "({x}, {y}) is out of a robot's reach");
        }
    }

    #[test]
    fn lab_chair_legs_are_thinner_than_five_centimetres_and_desks_are_solid() {
        let world = World::builtin("lab").unwrap();
        // A leg of the first chair: at most 3 cells (6 cm) across in any row or column.
        let (leg_x, leg_y) = (1.2 + 0.75 - 0.2, 1.87 + 0.12);
        assert!(world.is_occupied_at(leg_x, leg_y));
        let wide = (-3..=3)
            .filter(|k| world.is_occupied_at(leg_x + f64::from(*k) * 0.02, leg_y))
            .count();
        assert!(wide <= 2, "leg is {wide} cells wide");
        assert!(world.is_occupied_at(2.5, 1.5));
        assert!(!world.is_occupied_at(5.0, 3.0));
    }

    #[test]
    fn an_unknown_name_lists_the_known_ones() {
        let message = World::builtin("moon").unwrap_err().to_string();
        assert!(message.contains("moon") && message.contains("hicks") && message.contains("lab"));
    }
}
