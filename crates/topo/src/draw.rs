//! The paper's Figure 10: the topological map drawn over the evidence grid.

use crate::map::TopoMap;
use image::{Rgb, RgbImage};
use mage_grid::EvidenceGrid;
use petgraph::visit::EdgeRef;
use std::path::Path;

/// Edges that can be planned over.
pub const EDGE_COLOUR: Rgb<u8> = Rgb([40, 120, 255]);
/// Edges marked blocked.
pub const BLOCKED_EDGE_COLOUR: Rgb<u8> = Rgb([230, 40, 40]);
/// Nodes.
pub const NODE_COLOUR: Rgb<u8> = Rgb([40, 220, 60]);
/// The robot's base node, drawn larger.
pub const BASE_COLOUR: Rgb<u8> = Rgb([255, 200, 0]);

const NODE_RADIUS_PX: i64 = 3;
const BASE_RADIUS_PX: i64 = 5;

impl TopoMap {
    /// The grid in the paper's colours (dark empty, white occupied), with the edges drawn
    /// as lines, the nodes as dots, and the base node as a larger dot of its own colour.
    #[must_use]
    pub fn draw_over(&self, grid: &EvidenceGrid) -> RgbImage {
        let grey = grid.to_image();
        let mut image = RgbImage::from_fn(grey.width(), grey.height(), |x, y| {
            let shade = grey.get_pixel(x, y).0[0];
            Rgb([shade, shade, shade])
        });
        let geometry = *grid.geometry();
        let to_pixel = |(x_m, y_m): (f64, f64)| {
            let column = (x_m - geometry.origin_x_m) / geometry.resolution_m;
            let row_from_top =
                geometry.height_cells as f64 - (y_m - geometry.origin_y_m) / geometry.resolution_m;
            (column.floor() as i64, row_from_top.floor() as i64)
        };
        let graph = self.graph();
        for edge in graph.edge_references() {
            let colour = if edge.weight().blocked {
                BLOCKED_EDGE_COLOUR
            } else {
                EDGE_COLOUR
            };
            let a = to_pixel(graph[edge.source()].position());
            let b = to_pixel(graph[edge.target()].position());
            draw_line(&mut image, a, b, colour);
        }
        for node in graph.node_indices() {
            let centre = to_pixel(graph[node].position());
            let (radius, colour) = if node == self.base() {
                (BASE_RADIUS_PX, BASE_COLOUR)
            } else {
                (NODE_RADIUS_PX, NODE_COLOUR)
            };
            draw_disc(&mut image, centre, radius, colour);
        }
        image
    }

    /// Writes [`TopoMap::draw_over`] as a PNG.
    ///
    /// # Errors
    /// The file cannot be written.
    pub fn write_png(&self, grid: &EvidenceGrid, path: &Path) -> Result<(), crate::TopoError> {
        self.draw_over(grid)
            .save_with_format(path, image::ImageFormat::Png)
            .map_err(|error| crate::TopoError::Write {
                path: path.to_owned(),
                reason: error.to_string(),
            })
    }
}

fn put(image: &mut RgbImage, (x, y): (i64, i64), colour: Rgb<u8>) {
    if let (Ok(x), Ok(y)) = (u32::try_from(x), u32::try_from(y))
        && x < image.width()
        && y < image.height()
    {
        image.put_pixel(x, y, colour);
    }
}

fn draw_line(image: &mut RgbImage, (x0, y0): (i64, i64), (x1, y1): (i64, i64), colour: Rgb<u8>) {
    let steps = (x1 - x0).abs().max((y1 - y0).abs()).clamp(1, 1_000_000);
    for step in 0..=steps {
        let t = step as f64 / steps as f64;
        let x = x0 as f64 + t * (x1 - x0) as f64;
        let y = y0 as f64 + t * (y1 - y0) as f64;
        put(image, (x.round() as i64, y.round() as i64), colour);
    }
}

fn draw_disc(image: &mut RgbImage, (cx, cy): (i64, i64), radius: i64, colour: Rgb<u8>) {
    for dy in -radius..=radius {
        for dx in -radius..=radius {
            if dx * dx + dy * dy <= radius * radius {
                put(image, (cx + dx, cy + dy), colour);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mage_grid::GridConfig;
    use mage_robot::Pose2D;

    #[test]
    fn nodes_edges_and_the_base_are_drawn_where_they_are() {
        let config = GridConfig {
            max_width_m: 4.0,
            max_height_m: 4.0,
            ..GridConfig::default()
        };
        // Cells span −2 .. 2 m, all of them allocated; pixel (x, y) covers map
        // x = −2 + 0.05·x, y = 2 − 0.05·y.
        let mut grid = EvidenceGrid::new(&config, &Pose2D::identity()).expect("valid");
        grid.fill_rectangle((-2.0, -2.0), (2.0, 2.0), 0.5);
        let mut map = TopoMap::new((-1.0, 0.0), crate::TopoConfig::default()).expect("valid");
        let far = map.add_node((1.0, 0.0)).expect("finite");
        let up = map.add_node((-1.0, 1.5)).expect("finite");
        assert!(map.add_edge(map.base(), far));
        assert!(map.add_edge(map.base(), up));
        assert!(map.set_edge_blocked(map.base(), up, true));
        let image = map.draw_over(&grid);
        assert_eq!((image.width(), image.height()), (80, 80));
        let pixel = |x_m: f64, y_m: f64| {
            *image.get_pixel(((x_m + 2.0) / 0.05) as u32, ((2.0 - y_m) / 0.05) as u32)
        };
        assert_eq!(pixel(-1.0, 0.0), BASE_COLOUR);
        assert_eq!(pixel(1.0, 0.0), NODE_COLOUR);
        assert_eq!(pixel(0.0, 0.0), EDGE_COLOUR);
        assert_eq!(pixel(-1.0, 0.8), BLOCKED_EDGE_COLOUR);
        assert_eq!(
            pixel(0.5, 1.0),
            Rgb([128, 128, 128]),
            "unknown grey elsewhere"
        );
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("topo.png");
        map.write_png(&grid, &path).expect("written");
        let back = image::open(&path).expect("decodes").to_rgb8();
        assert_eq!(back, image);
    }
}
