//! Pictures and files of the grid: a PNG in the paper's colours, and a ROS `map_server`
//! map (YAML + PGM) that loads back, as a simulator world or in ROS tools.

use crate::error::GridError;
use crate::geometry::{Cell, GridGeometry};
use crate::grid::EvidenceGrid;
use image::{GrayImage, Luma};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// ROS `map_server`'s default occupied threshold.
pub const ROS_OCCUPIED_THRESHOLD: f64 = 0.65;
/// ROS `map_server`'s default free threshold.
pub const ROS_FREE_THRESHOLD: f64 = 0.196;
/// PGM shades of the trinary ROS convention (as written by `map_saver`).
const PGM_FREE: u8 = 254;
const PGM_OCCUPIED: u8 = 0;
const PGM_UNKNOWN: u8 = 205;

/// A cell of a trinary map.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Trinary {
    Free,
    Occupied,
    Unknown,
}

/// The YAML half of a ROS map (`map_server` format).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RosMapMetadata {
    /// The image file, relative to the YAML file.
    pub image: String,
    /// Metres per pixel.
    pub resolution: f64,
    /// Map-frame pose `[x, y, yaw]` of the lower-left corner of the lower-left pixel.
    pub origin: [f64; 3],
    /// 0: dark is occupied (the convention written here); 1: the reverse.
    pub negate: u8,
    pub occupied_thresh: f64,
    pub free_thresh: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mode: Option<String>,
}

/// A ROS map read back: trinary cells over a raster (row 0 is the southernmost, as in
/// the evidence grid).
#[derive(Debug, Clone, PartialEq)]
pub struct RosMap {
    pub metadata: RosMapMetadata,
    pub geometry: GridGeometry,
    pub cells: Vec<Trinary>,
}

impl RosMap {
    /// Reads a map: the YAML file, and the image it names.
    ///
    /// # Errors
    /// Unreadable files, malformed YAML, an image that does not decode, a non-positive
    /// resolution.
    pub fn read(yaml_path: &Path) -> Result<Self, GridError> {
        let text = std::fs::read_to_string(yaml_path).map_err(|source| GridError::Io {
            path: yaml_path.to_owned(),
            source,
        })?;
        let metadata: RosMapMetadata =
            serde_norway::from_str(&text).map_err(|source| GridError::Yaml {
                path: yaml_path.to_owned(),
                source,
            })?;
        if !(metadata.resolution.is_finite() && metadata.resolution > 0.0) {
            return Err(GridError::BadMap {
                path: yaml_path.to_owned(),
                reason: format!("resolution {} is not positive", metadata.resolution),
            });
        }
        let image_path = yaml_path
            .parent()
            .unwrap_or_else(|| Path::new("."))
            .join(&metadata.image);
        let image = image::open(&image_path)
            .map_err(|source| GridError::Image {
                path: image_path.clone(),
                source,
            })?
            .to_luma8();
        let (width, height) = (image.width() as usize, image.height() as usize);
        let mut cells = Vec::with_capacity(width * height);
        for row in 0..height {
            let image_row = (height - 1 - row) as u32;
            for column in 0..width {
                let shade = f64::from(image.get_pixel(column as u32, image_row).0[0]);
                let occupancy = if metadata.negate == 0 {
                    (255.0 - shade) / 255.0
                } else {
                    shade / 255.0
                };
                cells.push(if occupancy > metadata.occupied_thresh {
                    Trinary::Occupied
                } else if occupancy < metadata.free_thresh {
                    Trinary::Free
                } else {
                    Trinary::Unknown
                });
            }
        }
        let geometry = GridGeometry {
            width_cells: width,
            height_cells: height,
            resolution_m: metadata.resolution,
            origin_x_m: metadata.origin[0],
            origin_y_m: metadata.origin[1],
        };
        Ok(Self {
            metadata,
            geometry,
            cells,
        })
    }

    /// The cell at a map-frame point (`None` outside the map). The map's yaw is taken as
    /// zero, as `map_server` itself does for lookups.
    #[must_use]
    pub fn trinary_at(&self, x_m: f64, y_m: f64) -> Option<Trinary> {
        let cell = self.geometry.cell_of(x_m, y_m)?;
        self.cells.get(self.geometry.index_of(cell)).copied()
    }
}

impl EvidenceGrid {
    /// The ROS trinary class of a cell: occupied over 0.65, free under 0.196.
    #[must_use]
    pub fn trinary(&self, cell: Cell) -> Option<Trinary> {
        self.probability(cell).map(|p| {
            if p > ROS_OCCUPIED_THRESHOLD {
                Trinary::Occupied
            } else if p < ROS_FREE_THRESHOLD {
                Trinary::Free
            } else {
                Trinary::Unknown
            }
        })
    }

    /// The grid as a grey image in the paper's colours (section 2.3, Figure 8): black is
    /// certainly empty, white certainly occupied, mid-grey (128) unknown; shade = 255·p.
    /// North is up: image row 0 is the grid's top row.
    #[must_use]
    pub fn to_image(&self) -> GrayImage {
        self.render(|p| (255.0 * p).round() as u8)
    }

    /// The grid in the ROS trinary PGM convention (`negate: 0`): free white (254),
    /// occupied black (0), unknown grey (205). Note that this is the paper's convention
    /// inverted.
    #[must_use]
    pub fn to_ros_image(&self) -> GrayImage {
        self.render(|p| {
            if p > ROS_OCCUPIED_THRESHOLD {
                PGM_OCCUPIED
            } else if p < ROS_FREE_THRESHOLD {
                PGM_FREE
            } else {
                PGM_UNKNOWN
            }
        })
    }

    fn render(&self, shade: impl Fn(f64) -> u8) -> GrayImage {
        let g = self.geometry();
        let (width, height) = (g.width_cells as u32, g.height_cells as u32);
        GrayImage::from_fn(width, height, |x, y| {
            let cell = Cell {
                column: x as usize,
                row: (height - 1 - y) as usize,
            };
            Luma([self.probability(cell).map_or(128, &shade)])
        })
    }

    /// Writes [`EvidenceGrid::to_image`] as a PNG.
    ///
    /// # Errors
    /// The file cannot be written.
    pub fn write_png(&self, path: &Path) -> Result<(), GridError> {
        self.to_image()
            .save_with_format(path, image::ImageFormat::Png)
            .map_err(|source| GridError::Image {
                path: path.to_owned(),
                source,
            })
    }

    /// Writes a ROS map: `yaml_path`, and beside it a binary PGM of the same stem.
    /// Returns the PGM's path.
    ///
    /// # Errors
    /// The files cannot be written.
    pub fn write_ros_map(&self, yaml_path: &Path) -> Result<PathBuf, GridError> {
        let pgm_path = yaml_path.with_extension("pgm");
        let image_name = pgm_path
            .file_name()
            .map(|name| name.to_string_lossy().into_owned())
            .ok_or_else(|| GridError::BadMap {
                path: yaml_path.to_owned(),
                reason: "the path has no file name".to_owned(),
            })?;
        let image = self.to_ros_image();
        let file = std::fs::File::create(&pgm_path).map_err(|source| GridError::Io {
            path: pgm_path.clone(),
            source,
        })?;
        let encoder = image::codecs::pnm::PnmEncoder::new(std::io::BufWriter::new(file))
            .with_subtype(image::codecs::pnm::PnmSubtype::Graymap(
                image::codecs::pnm::SampleEncoding::Binary,
            ));
        image
            .write_with_encoder(encoder)
            .map_err(|source| GridError::Image {
                path: pgm_path.clone(),
                source,
            })?;
        let g = self.geometry();
        let metadata = RosMapMetadata {
            image: image_name,
            resolution: g.resolution_m,
            origin: [g.origin_x_m, g.origin_y_m, 0.0],
            negate: 0,
            occupied_thresh: ROS_OCCUPIED_THRESHOLD,
            free_thresh: ROS_FREE_THRESHOLD,
            mode: Some("trinary".to_owned()),
        };
        let yaml = serde_norway::to_string(&metadata).map_err(|source| GridError::Yaml {
            path: yaml_path.to_owned(),
            source,
        })?;
        std::fs::write(yaml_path, yaml).map_err(|source| GridError::Io {
            path: yaml_path.to_owned(),
            source,
        })?;
        Ok(pgm_path)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::GridConfig;
    use mage_robot::Pose2D;

    fn drawn_grid() -> EvidenceGrid {
        let config = GridConfig {
            max_width_m: 3.0,
            max_height_m: 2.0,
            ..GridConfig::default()
        };
        let mut grid = EvidenceGrid::new(&config, &Pose2D::new(1.0, 0.5, 0.0)).expect("valid");
        grid.fill_rectangle((-0.5, -0.5), (2.5, 1.5), 0.05);
        grid.fill_rectangle((-0.5, 1.2), (2.5, 1.5), 0.95);
        grid.fill_rectangle((1.0, -0.5), (1.3, 0.3), 0.5);
        grid.fill_rectangle((0.0, 0.0), (0.2, 0.2), 0.4);
        grid
    }

    #[test]
    fn a_ros_map_round_trips_cell_for_cell() {
        let grid = drawn_grid();
        let dir = tempfile::tempdir().expect("temp dir");
        let yaml_path = dir.path().join("built.yaml");
        let pgm_path = grid.write_ros_map(&yaml_path).expect("written");
        assert_eq!(pgm_path, dir.path().join("built.pgm"));
        let back = RosMap::read(&yaml_path).expect("read back");
        assert_eq!(back.geometry, *grid.geometry());
        assert_eq!(back.metadata.mode.as_deref(), Some("trinary"));
        let g = grid.geometry();
        let mut counts = [0usize; 3];
        for index in 0..g.len() {
            let cell = g.cell_of_index(index);
            let expected = grid.trinary(cell).expect("inside");
            assert_eq!(back.cells[index], expected, "{cell:?}");
            counts[expected as usize] += 1;
        }
        assert!(counts.iter().all(|count| *count > 0), "{counts:?}");
        let (x, y) = g.centre_of(Cell { column: 3, row: 37 });
        assert_eq!(back.trinary_at(x, y), Some(Trinary::Occupied));
    }

    #[test]
    fn the_png_follows_the_paper_dark_empty_white_occupied() {
        let grid = drawn_grid();
        let image = grid.to_image();
        let g = grid.geometry();
        let shade_at = |x: f64, y: f64| {
            let cell = g.cell_of(x, y).expect("inside");
            image
                .get_pixel(cell.column as u32, (g.height_cells - 1 - cell.row) as u32)
                .0[0]
        };
        assert!(shade_at(0.5, 0.5) < 20);
        assert!(shade_at(0.5, 1.4) > 235);
        assert_eq!(shade_at(1.1, -0.2), 128);
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("grid.png");
        grid.write_png(&path).expect("written");
        let back = image::open(&path).expect("decodes").to_luma8();
        assert_eq!(back, image);
    }

    #[test]
    fn unreadable_maps_are_errors() {
        let dir = tempfile::tempdir().expect("temp dir");
        let missing = dir.path().join("none.yaml");
        assert!(matches!(RosMap::read(&missing), Err(GridError::Io { .. })));
        let bad = dir.path().join("bad.yaml");
        std::fs::write(&bad, "image: [unclosed").expect("write");
        assert!(matches!(RosMap::read(&bad), Err(GridError::Yaml { .. })));
        let no_image = dir.path().join("no_image.yaml");
        std::fs::write(
            &no_image,
            "image: nothing.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n",
        )
        .expect("write");
        assert!(matches!(
            RosMap::read(&no_image),
            Err(GridError::Image { .. })
        ));
    }
}
