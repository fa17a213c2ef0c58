//! Where the cells are: the mapping between map-frame metres and cell indices.

use serde::{Deserialize, Serialize};

/// A cell of the grid: `column` grows with map x, `row` with map y (row 0 is the
/// southernmost, unlike image rows).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct Cell {
    pub column: usize,
    pub row: usize,
}

/// The raster of a grid: its size, its cell size, and where its lower-left corner lies in
/// the map frame. The grid is axis-aligned with the map frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GridGeometry {
    pub width_cells: usize,
    pub height_cells: usize,
    pub resolution_m: f64,
    /// Map-frame x of the left edge of column 0.
    pub origin_x_m: f64,
    /// Map-frame y of the bottom edge of row 0.
    pub origin_y_m: f64,
}

impl GridGeometry {
    /// Number of cells.
    #[must_use]
    pub fn len(&self) -> usize {
        self.width_cells * self.height_cells
    }

    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Width of the grid in metres.
    #[must_use]
    pub fn width_m(&self) -> f64 {
        self.width_cells as f64 * self.resolution_m
    }

    /// Height of the grid in metres.
    #[must_use]
    pub fn height_m(&self) -> f64 {
        self.height_cells as f64 * self.resolution_m
    }

    /// The cell containing a map-frame point, or `None` outside the grid (or for NaN).
    #[must_use]
    pub fn cell_of(&self, x_m: f64, y_m: f64) -> Option<Cell> {
        let (column, row) = self.signed_cell_of(x_m, y_m)?;
        self.cell_at(column, row)
    }

    /// The cell at signed indices, or `None` outside the grid.
    #[must_use]
    pub fn cell_at(&self, column: i64, row: i64) -> Option<Cell> {
        let column = usize::try_from(column).ok()?;
        let row = usize::try_from(row).ok()?;
        (column < self.width_cells && row < self.height_cells).then_some(Cell { column, row })
    }

    /// Signed cell indices of a point, which may lie outside the grid; `None` for NaN or
    /// points so far away that the indices do not fit.
    #[must_use]
    pub fn signed_cell_of(&self, x_m: f64, y_m: f64) -> Option<(i64, i64)> {
        let column = ((x_m - self.origin_x_m) / self.resolution_m).floor();
        let row = ((y_m - self.origin_y_m) / self.resolution_m).floor();
        let limit = 1.0e15;
        (column.abs() < limit && row.abs() < limit).then_some((column as i64, row as i64))
    }

    /// Map-frame centre of a cell given by signed indices.
    #[must_use]
    pub fn centre_of_signed(&self, column: i64, row: i64) -> (f64, f64) {
        (
            self.origin_x_m + (column as f64 + 0.5) * self.resolution_m,
            self.origin_y_m + (row as f64 + 0.5) * self.resolution_m,
        )
    }

    /// Map-frame centre of a cell.
    #[must_use]
    pub fn centre_of(&self, cell: Cell) -> (f64, f64) {
        self.centre_of_signed(cell.column as i64, cell.row as i64)
    }

    /// Index of a cell in the row-major cell vector.
    #[must_use]
    pub fn index_of(&self, cell: Cell) -> usize {
        cell.row * self.width_cells + cell.column
    }

    /// The cell at a row-major index.
    #[must_use]
    pub fn cell_of_index(&self, index: usize) -> Cell {
        Cell {
            column: index % self.width_cells.max(1),
            row: index / self.width_cells.max(1),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn geometry() -> GridGeometry {
        GridGeometry {
            width_cells: 40,
            height_cells: 30,
            resolution_m: 0.05,
            origin_x_m: -1.0,
            origin_y_m: -0.75,
        }
    }

    #[test]
    fn corners_map_to_the_first_and_last_cells() {
        let g = geometry();
        assert_eq!(g.cell_of(-1.0, -0.75), Some(Cell { column: 0, row: 0 }));
        assert_eq!(
            g.cell_of(0.999, 0.749),
            Some(Cell {
                column: 39,
                row: 29
            })
        );
        assert_eq!(g.cell_of(1.0, 0.0), None);
        assert_eq!(g.cell_of(-1.001, 0.0), None);
        assert_eq!(g.cell_of(f64::NAN, 0.0), None);
    }

    proptest! {
        #[test]
        fn a_cell_centre_lies_in_its_own_cell(column in 0usize..40, row in 0usize..30) {
            let g = geometry();
            let cell = Cell { column, row };
            let (x, y) = g.centre_of(cell);
            prop_assert_eq!(g.cell_of(x, y), Some(cell));
            prop_assert_eq!(g.cell_of_index(g.index_of(cell)), cell);
        }
    }
}
