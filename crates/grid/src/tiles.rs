//! Where the cells live: square tiles allocated as readings reach them.
//!
//! The grid's cells lie on a fixed *lattice* (the largest extent the grid may cover,
//! centred on the start), but only the tiles of it that a reading, a footprint or a hand
//! has touched hold memory. A tile is 64 × 64 cells (3.2 m at 5 cm): small enough that a
//! corridor's map is mostly corridor, large enough that a 3 m sonar wedge touches at most
//! a few tiles, so a beam resolves its tiles once and then adds per cell with shifts and
//! masks. Tiles are shared by `Arc`: a clone of the grid (the viewer's snapshot, the
//! recorder's) copies only pointers, and the next update copies only the tiles it writes.

use std::sync::Arc;

/// Cells along a tile's side, as a power of two.
pub(crate) const TILE_SHIFT: u32 = 6;
/// Cells along a tile's side.
pub const TILE_SIDE_CELLS: usize = 1 << TILE_SHIFT;
const TILE_MASK: i64 = (TILE_SIDE_CELLS as i64) - 1;
pub(crate) const TILE_CELLS: usize = TILE_SIDE_CELLS * TILE_SIDE_CELLS;

pub(crate) type Tile = [i8; TILE_CELLS];

/// A rectangle of tiles, inclusive, in tile coordinates of the lattice.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct TileRect {
    pub first_column: i64,
    pub first_row: i64,
    pub last_column: i64,
    pub last_row: i64,
}

impl TileRect {
    /// The one tile holding a lattice cell.
    pub(crate) fn of_cell(column: i64, row: i64) -> Self {
        Self {
            first_column: tile_of(column),
            first_row: tile_of(row),
            last_column: tile_of(column),
            last_row: tile_of(row),
        }
    }

    fn columns(&self) -> i64 {
        self.last_column - self.first_column + 1
    }

    fn rows(&self) -> i64 {
        self.last_row - self.first_row + 1
    }

    fn union(&self, other: &Self) -> Self {
        Self {
            first_column: self.first_column.min(other.first_column),
            first_row: self.first_row.min(other.first_row),
            last_column: self.last_column.max(other.last_column),
            last_row: self.last_row.max(other.last_row),
        }
    }

    fn contains(&self, other: &Self) -> bool {
        other.first_column >= self.first_column
            && other.first_row >= self.first_row
            && other.last_column <= self.last_column
            && other.last_row <= self.last_row
    }
}

/// The tile containing a lattice cell.
#[inline]
pub(crate) fn tile_of(cell: i64) -> i64 {
    cell >> TILE_SHIFT
}

#[inline]
fn offset_in_tile(column: i64, row: i64) -> usize {
    (((row & TILE_MASK) << TILE_SHIFT) | (column & TILE_MASK)) as usize
}

/// The tile of a slot ready to write: allocated (and counted) if new, copied if a clone
/// of the grid still shares it.
fn writable<'a>(slot: &'a mut Option<Arc<Tile>>, allocated: &mut usize) -> &'a mut Tile {
    let tile = slot.get_or_insert_with(|| {
        *allocated += 1;
        Arc::new([0; TILE_CELLS])
    });
    Arc::make_mut(tile)
}

/// The allocated tiles of a lattice `columns × rows` cells: an index over the bounding
/// rectangle of the tiles allocated so far, grown when a tile outside it is needed.
#[derive(Debug, Clone)]
pub(crate) struct Tiles {
    columns: i64,
    rows: i64,
    /// The rectangle the index covers; `None` before the first tile.
    index_rect: Option<TileRect>,
    slots: Vec<Option<Arc<Tile>>>,
    allocated: usize,
}

impl Tiles {
    pub(crate) fn new(columns: usize, rows: usize) -> Self {
        Self {
            columns: columns as i64,
            rows: rows as i64,
            index_rect: None,
            slots: Vec::new(),
            allocated: 0,
        }
    }

    /// Tiles holding memory.
    pub(crate) fn allocated(&self) -> usize {
        self.allocated
    }

    /// The bounding rectangle of the allocated tiles.
    pub(crate) fn bounds(&self) -> Option<TileRect> {
        self.index_rect
    }

    /// True if the lattice cell lies on the lattice.
    #[inline]
    pub(crate) fn on_lattice(&self, column: i64, row: i64) -> bool {
        (0..self.columns).contains(&column) && (0..self.rows).contains(&row)
    }

    /// The lattice's tile rectangle that `rect` overlaps, `None` if none.
    pub(crate) fn clip(&self, rect: TileRect) -> Option<TileRect> {
        let clipped = TileRect {
            first_column: rect.first_column.max(0),
            first_row: rect.first_row.max(0),
            last_column: rect.last_column.min(tile_of(self.columns - 1)),
            last_row: rect.last_row.min(tile_of(self.rows - 1)),
        };
        (clipped.first_column <= clipped.last_column && clipped.first_row <= clipped.last_row)
            .then_some(clipped)
    }

    fn slot_index(&self, tile_column: i64, tile_row: i64) -> Option<usize> {
        let rect = self.index_rect?;
        if tile_column < rect.first_column
            || tile_column > rect.last_column
            || tile_row < rect.first_row
            || tile_row > rect.last_row
        {
            return None;
        }
        Some(
            ((tile_row - rect.first_row) * rect.columns() + (tile_column - rect.first_column))
                as usize,
        )
    }

    /// The tile at tile coordinates, `None` if it holds no memory.
    #[inline]
    pub(crate) fn tile(&self, tile_column: i64, tile_row: i64) -> Option<&Tile> {
        let index = self.slot_index(tile_column, tile_row)?;
        self.slots.get(index)?.as_deref()
    }

    /// The units of a lattice cell: 0 (unknown) where no tile holds it or off the lattice.
    #[inline]
    pub(crate) fn get(&self, column: i64, row: i64) -> i8 {
        if !self.on_lattice(column, row) {
            return 0;
        }
        self.tile(tile_of(column), tile_of(row))
            .map_or(0, |tile| tile[offset_in_tile(column, row)])
    }

    /// Sets a lattice cell, allocating its tile; nothing off the lattice.
    pub(crate) fn set(&mut self, column: i64, row: i64, units: i8) {
        if !self.on_lattice(column, row) {
            return;
        }
        self.cover(TileRect::of_cell(column, row));
        let Some(index) = self.slot_index(tile_of(column), tile_of(row)) else {
            return;
        };
        if let Some(slot) = self.slots.get_mut(index) {
            writable(slot, &mut self.allocated)[offset_in_tile(column, row)] = units;
        }
    }

    /// Grows the index to cover `rect` (already clipped to the lattice).
    fn cover(&mut self, rect: TileRect) {
        let grown = match self.index_rect {
            Some(current) if current.contains(&rect) => return,
            Some(current) => current.union(&rect),
            None => rect,
        };
        let mut slots: Vec<Option<Arc<Tile>>> =
            vec![None; (grown.columns() * grown.rows()) as usize];
        if let Some(current) = self.index_rect {
            let mut old = std::mem::take(&mut self.slots).into_iter();
            for row in current.first_row..=current.last_row {
                for column in current.first_column..=current.last_column {
                    let index =
                        (row - grown.first_row) * grown.columns() + (column - grown.first_column);
                    slots[index as usize] = old.next().flatten();
                }
            }
        }
        self.slots = slots;
        self.index_rect = Some(grown);
    }

    /// Every tile of `rect` (clipped to the lattice) ready to write: allocated if new,
    /// copied if a clone of the grid still shares it.
    pub(crate) fn window_mut(&mut self, rect: TileRect) -> TileWindow<'_> {
        let Some(rect) = self.clip(rect) else {
            return TileWindow::empty(self.columns, self.rows);
        };
        self.cover(rect);
        let Some(index_rect) = self.index_rect else {
            return TileWindow::empty(self.columns, self.rows);
        };
        let stride = index_rect.columns() as usize;
        let first = (rect.first_column - index_rect.first_column) as usize;
        let last = (rect.last_column - index_rect.first_column) as usize;
        let mut tiles = Vec::with_capacity((rect.columns() * rect.rows()) as usize);
        for row_slots in self
            .slots
            .chunks_mut(stride)
            .skip((rect.first_row - index_rect.first_row) as usize)
            .take(rect.rows() as usize)
        {
            for slot in &mut row_slots[first..=last] {
                tiles.push(writable(slot, &mut self.allocated));
            }
        }
        TileWindow {
            rect,
            tiles,
            lattice_columns: self.columns,
            lattice_rows: self.rows,
        }
    }

    /// Every allocated tile with its tile coordinates.
    pub(crate) fn iter(&self) -> impl Iterator<Item = ((i64, i64), &Tile)> {
        let rect = self.index_rect;
        self.slots
            .iter()
            .enumerate()
            .filter_map(move |(index, slot)| {
                let rect = rect?;
                let tile = slot.as_deref()?;
                let index = index as i64;
                Some((
                    (
                        rect.first_column + index % rect.columns(),
                        rect.first_row + index / rect.columns(),
                    ),
                    tile,
                ))
            })
    }

    /// Calls `visit` with the units of the cells `first..=last` of lattice row `row`, one
    /// slice per tile (`None` for a stretch no tile holds), in order, until it returns
    /// false. The span must lie on the lattice.
    pub(crate) fn visit_row(
        &self,
        row: i64,
        first: i64,
        last: i64,
        mut visit: impl FnMut(Option<&[i8]>) -> bool,
    ) -> bool {
        let tile_row = tile_of(row);
        let row_offset = ((row & TILE_MASK) << TILE_SHIFT) as usize;
        let mut column = first;
        while column <= last {
            let tile_column = tile_of(column);
            let stretch_last = last.min(((tile_column + 1) << TILE_SHIFT) - 1);
            let stretch = match self.tile(tile_column, tile_row) {
                Some(tile) => {
                    let from = row_offset + (column & TILE_MASK) as usize;
                    let to = row_offset + (stretch_last & TILE_MASK) as usize;
                    tile.get(from..=to)
                }
                None => None,
            };
            if !visit(stretch) {
                return false;
            }
            column = stretch_last + 1;
        }
        true
    }
}

/// The tiles of a rectangle, borrowed for writing: what one beam or footprint touches.
pub(crate) struct TileWindow<'a> {
    rect: TileRect,
    /// Row-major over `rect`.
    tiles: Vec<&'a mut Tile>,
    lattice_columns: i64,
    lattice_rows: i64,
}

impl TileWindow<'_> {
    fn empty(lattice_columns: i64, lattice_rows: i64) -> Self {
        Self {
            rect: TileRect {
                first_column: 0,
                first_row: 0,
                last_column: -1,
                last_row: -1,
            },
            tiles: Vec::new(),
            lattice_columns,
            lattice_rows,
        }
    }

    /// The cell at lattice coordinates, `None` off the lattice or outside the window.
    #[inline]
    pub(crate) fn cell_mut(&mut self, column: i64, row: i64) -> Option<&mut i8> {
        if column < 0 || row < 0 || column >= self.lattice_columns || row >= self.lattice_rows {
            return None;
        }
        let tile_column = tile_of(column) - self.rect.first_column;
        let tile_row = tile_of(row) - self.rect.first_row;
        if tile_column < 0 || tile_row < 0 || tile_column >= self.rect.columns() {
            return None;
        }
        let tile = self
            .tiles
            .get_mut((tile_row * self.rect.columns() + tile_column) as usize)?;
        tile.get_mut(offset_in_tile(column, row))
    }
}

impl TileWindow<'_> {
    /// True if every cell of the rectangle of lattice cells lies on the lattice and in
    /// the window, so that [`TileWindow::cell_in_window`] may be used for it.
    pub(crate) fn holds(
        &self,
        first_column: i64,
        first_row: i64,
        last_column: i64,
        last_row: i64,
    ) -> bool {
        first_column >= 0
            && first_row >= 0
            && last_column < self.lattice_columns
            && last_row < self.lattice_rows
            && tile_of(first_column) >= self.rect.first_column
            && tile_of(first_row) >= self.rect.first_row
            && tile_of(last_column) <= self.rect.last_column
            && tile_of(last_row) <= self.rect.last_row
    }

    /// The cell at lattice coordinates the caller knows the window holds (see
    /// [`TileWindow::holds`]): no lattice checks, for the beams' inner loop.
    #[inline]
    pub(crate) fn cell_in_window(&mut self, column: i64, row: i64) -> Option<&mut i8> {
        let tile_column = tile_of(column) - self.rect.first_column;
        let tile_row = tile_of(row) - self.rect.first_row;
        let index = (tile_row * self.rect.columns() + tile_column) as usize;
        self.tiles
            .get_mut(index)?
            .get_mut(offset_in_tile(column, row))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cells_read_unknown_until_set_and_tiles_come_on_demand() {
        let mut tiles = Tiles::new(1000, 300);
        assert_eq!(tiles.get(500, 100), 0);
        assert_eq!(tiles.allocated(), 0);
        tiles.set(500, 100, 7);
        tiles.set(10, 290, -3);
        assert_eq!(tiles.get(500, 100), 7);
        assert_eq!(tiles.get(10, 290), -3);
        assert_eq!(tiles.get(501, 100), 0);
        assert_eq!(tiles.allocated(), 2);
        // Growing the index keeps what the tiles held.
        tiles.set(999, 0, 5);
        assert_eq!((tiles.get(500, 100), tiles.get(10, 290)), (7, -3));
        assert_eq!(tiles.get(999, 0), 5);
        // Off the lattice: nothing is kept, nothing is allocated.
        tiles.set(1000, 0, 9);
        tiles.set(-1, 0, 9);
        assert_eq!(tiles.get(1000, 0), 0);
        assert_eq!(tiles.allocated(), 3);
    }

    #[test]
    fn a_clone_shares_tiles_until_one_side_writes() {
        let mut tiles = Tiles::new(256, 256);
        tiles.set(3, 3, 1);
        let snapshot = tiles.clone();
        tiles.set(3, 3, 2);
        assert_eq!(snapshot.get(3, 3), 1);
        assert_eq!(tiles.get(3, 3), 2);
    }

    #[test]
    fn a_row_is_visited_tile_by_tile() {
        let mut tiles = Tiles::new(512, 64);
        tiles.set(70, 5, 4);
        let mut stretches = Vec::new();
        tiles.visit_row(5, 10, 200, |stretch| {
            stretches.push(stretch.map(<[i8]>::to_vec));
            true
        });
        assert_eq!(stretches.len(), 4, "tiles 0, 1, 2, 3");
        assert!(stretches[0].is_none());
        let second = stretches[1].as_ref().expect("tile 1 is allocated");
        assert_eq!(second.len(), 64);
        assert_eq!(second[70 - 64], 4);
        assert!(stretches[3].is_none());
    }
}
