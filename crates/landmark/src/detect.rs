//! Ring detection as the paper does it (section 3.9.1): threshold the image for bright
//! green, a two-pass connected-component segmentation, blobs of at least five pixels,
//! the largest blob's centroid.
//!
//! The segmentation works on runs: the first pass finds each row's runs of green pixels
//! and joins (union-find) the runs that touch a run of the row above, 8-connected; the
//! second pass resolves each run's label and sums its pixels into its blob. The image is
//! read once and only green pixels cost more than a compare.

use image::RgbImage;

/// What counts as bright green: a green channel of at least `min_green`, exceeding both
/// red and blue by at least `min_margin`. Floors, walls and grey noise fail the margin;
/// the rings and the lab's green cables pass it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GreenThreshold {
    pub min_green: u8,
    pub min_margin: u8,
}

impl Default for GreenThreshold {
    fn default() -> Self {
        Self {
            min_green: 120,
            min_margin: 60,
        }
    }
}

impl GreenThreshold {
    #[must_use]
    #[inline]
    pub fn is_green(&self, red: u8, green: u8, blue: u8) -> bool {
        let green = u16::from(green);
        green >= u16::from(self.min_green)
            && green >= u16::from(red) + u16::from(self.min_margin)
            && green >= u16::from(blue) + u16::from(self.min_margin)
    }
}

/// A connected set of green pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Blob {
    pub pixel_count: usize,
    /// The centroid in pixel coordinates: column and row measured from the image's
    /// top-left corner, so the first pixel's centre is (0.5, 0.5).
    pub centroid_x_px: f64,
    pub centroid_y_px: f64,
    /// The bounding box, inclusive, in pixel indices.
    pub min_column: usize,
    pub max_column: usize,
    pub min_row: usize,
    pub max_row: usize,
}

/// One run of green pixels in a row.
#[derive(Debug, Clone, Copy)]
struct Run {
    row: u32,
    start: u32,
    /// Inclusive.
    end: u32,
}

#[derive(Debug, Clone, Copy, Default)]
struct Accumulator {
    pixels: u64,
    sum_x: u64,
    sum_y: u64,
    min_column: u32,
    max_column: u32,
    min_row: u32,
    max_row: u32,
}

/// The detector, with scratch buffers kept between frames so a frame allocates nothing.
#[derive(Debug, Clone)]
pub struct RingDetector {
    pub threshold: GreenThreshold,
    /// Blobs smaller than this are specularities (the paper's five pixels).
    pub min_pixels: usize,
    runs: Vec<Run>,
    parent: Vec<u32>,
    accumulators: Vec<Accumulator>,
    blobs: Vec<Blob>,
}

impl Default for RingDetector {
    fn default() -> Self {
        Self::new(GreenThreshold::default(), 5)
    }
}

impl RingDetector {
    #[must_use]
    pub fn new(threshold: GreenThreshold, min_pixels: usize) -> Self {
        Self {
            threshold,
            min_pixels,
            runs: Vec::new(),
            parent: Vec::new(),
            accumulators: Vec::new(),
            blobs: Vec::new(),
        }
    }

    /// The largest green blob of at least `min_pixels` pixels, if any: the paper assumes
    /// one ring in view at a time. Ties go to the blob found first (topmost).
    pub fn detect(&mut self, image: &RgbImage) -> Option<Blob> {
        self.blobs(image).iter().copied().reduce(|best, blob| {
            if blob.pixel_count > best.pixel_count {
                blob
            } else {
                best
            }
        })
    }

    /// Every green blob of at least `min_pixels` pixels, in the order of their first
    /// pixel (row by row).
    pub fn blobs(&mut self, image: &RgbImage) -> &[Blob] {
        self.find_runs(image);
        self.label_and_sum();
        &self.blobs
    }

    /// Pass one: the runs of each row, joined to the touching runs of the row above.
    fn find_runs(&mut self, image: &RgbImage) {
        self.runs.clear();
        self.parent.clear();
        let width = image.width() as usize;
        if width == 0 {
            return;
        }
        let threshold = self.threshold;
        let mut previous_row_runs = 0..0;
        for (row, line) in image.as_raw().chunks_exact(width * 3).enumerate() {
            let row_start = self.runs.len();
            let mut open: Option<u32> = None;
            for (column, pixel) in line.chunks_exact(3).enumerate() {
                let green = threshold.is_green(pixel[0], pixel[1], pixel[2]);
                match (green, open) {
                    (true, None) => open = Some(column as u32),
                    (false, Some(start)) => {
                        self.push_run(row as u32, start, column as u32 - 1);
                        open = None;
                    }
                    _ => {}
                }
            }
            if let Some(start) = open {
                self.push_run(row as u32, start, width as u32 - 1);
            }
            // Join with the runs above: both lists are sorted by start, so one merge
            // walk finds every 8-connected overlap.
            let current = row_start..self.runs.len();
            let mut above = previous_row_runs.start;
            for index in current.clone() {
                let run = self.runs[index];
                while above < previous_row_runs.end && self.runs[above].end + 1 < run.start {
                    above += 1;
                }
                let mut probe = above;
                while probe < previous_row_runs.end && self.runs[probe].start <= run.end + 1 {
                    self.union(index as u32, probe as u32);
                    probe += 1;
                }
            }
            previous_row_runs = current;
        }
    }

    fn push_run(&mut self, row: u32, start: u32, end: u32) {
        self.parent.push(self.runs.len() as u32);
        self.runs.push(Run { row, start, end });
    }

    fn find(&mut self, mut index: u32) -> u32 {
        while self.parent[index as usize] != index {
            let grandparent = self.parent[self.parent[index as usize] as usize];
            self.parent[index as usize] = grandparent;
            index = grandparent;
        }
        index
    }

    fn union(&mut self, a: u32, b: u32) {
        let (root_a, root_b) = (self.find(a), self.find(b));
        // The smaller index becomes the root, so labels follow the order of first pixels.
        if root_a < root_b {
            self.parent[root_b as usize] = root_a;
        } else if root_b < root_a {
            self.parent[root_a as usize] = root_b;
        }
    }

    /// Pass two: each run's label, and its pixels summed into its blob.
    fn label_and_sum(&mut self) {
        self.blobs.clear();
        self.accumulators.clear();
        self.accumulators
            .resize(self.runs.len(), Accumulator::default());
        for index in 0..self.runs.len() {
            let root = self.find(index as u32) as usize;
            let run = self.runs[index];
            let length = u64::from(run.end - run.start + 1);
            let accumulator = &mut self.accumulators[root];
            if accumulator.pixels == 0 {
                accumulator.min_column = run.start;
                accumulator.max_column = run.end;
                accumulator.min_row = run.row;
            }
            accumulator.pixels += length;
            // The sum of columns start..=end.
            accumulator.sum_x += (u64::from(run.start) + u64::from(run.end)) * length / 2;
            accumulator.sum_y += u64::from(run.row) * length;
            accumulator.min_column = accumulator.min_column.min(run.start);
            accumulator.max_column = accumulator.max_column.max(run.end);
            accumulator.max_row = run.row;
        }
        let min_pixels = self.min_pixels as u64;
        for accumulator in &self.accumulators {
            if accumulator.pixels >= min_pixels.max(1) {
                let count = accumulator.pixels as f64;
                self.blobs.push(Blob {
                    pixel_count: accumulator.pixels as usize,
                    centroid_x_px: accumulator.sum_x as f64 / count + 0.5,
                    centroid_y_px: accumulator.sum_y as f64 / count + 0.5,
                    min_column: accumulator.min_column as usize,
                    max_column: accumulator.max_column as usize,
                    min_row: accumulator.min_row as usize,
                    max_row: accumulator.max_row as usize,
                });
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgb;
    use proptest::prelude::*;

    const GREEN: Rgb<u8> = Rgb([40, 210, 60]);
    const GREY: Rgb<u8> = Rgb([120, 110, 100]);

    fn image_from(rows: &[&str]) -> RgbImage {
        let height = rows.len() as u32;
        let width = rows[0].len() as u32;
        RgbImage::from_fn(width, height, |x, y| {
            if rows[y as usize].as_bytes()[x as usize] == b'#' {
                GREEN
            } else {
                GREY
            }
        })
    }

    #[test]
    fn a_u_shape_is_one_blob_even_though_its_arms_start_apart() {
        let image = image_from(&["#...#.....", "#...#.....", "#####.....", ".........."]);
        let mut detector = RingDetector::default();
        let blobs = detector.blobs(&image).to_vec();
        assert_eq!(blobs.len(), 1);
        assert_eq!(blobs[0].pixel_count, 9);
        assert_eq!((blobs[0].min_column, blobs[0].max_column), (0, 4));
        assert_eq!((blobs[0].min_row, blobs[0].max_row), (0, 2));
    }

    #[test]
    fn diagonal_neighbours_join_and_small_blobs_are_dropped() {
        let image = image_from(&["#.........", ".#......##", "..#.......", "...##....."]);
        let mut detector = RingDetector::default();
        let blob = detector
            .detect(&image)
            .expect("the diagonal is five pixels");
        assert_eq!(blob.pixel_count, 5);
        // Columns 0,1,2,3,4 (+0.5) and rows 0,1,2,3,3 (+0.5).
        assert!((blob.centroid_x_px - 2.5).abs() < 1e-12);
        assert!((blob.centroid_y_px - 2.3).abs() < 1e-12);
        // The two-pixel run on the right is a specularity.
        assert_eq!(detector.blobs(&image).len(), 1);
    }

    #[test]
    fn the_largest_blob_wins_and_nothing_green_gives_nothing() {
        let image = image_from(&["######....", "..........", "...#######", ".........."]);
        let mut detector = RingDetector::default();
        assert_eq!(
            detector.detect(&image).map(|blob| blob.pixel_count),
            Some(7)
        );
        let empty = image_from(&["..........", ".........."]);
        assert_eq!(detector.detect(&empty), None);
    }

    proptest! {
        /// Against a plain flood fill: the same blob sizes, whatever the pattern.
        #[test]
        fn runs_agree_with_a_flood_fill(cells in proptest::collection::vec(any::<bool>(), 12 * 9)) {
            let (width, height) = (12usize, 9usize);
            let image = RgbImage::from_fn(width as u32, height as u32, |x, y| {
                if cells[y as usize * width + x as usize] { GREEN } else { GREY }
            });
            let mut detector = RingDetector::new(GreenThreshold::default(), 1);
            let mut ours: Vec<usize> = detector.blobs(&image).iter().map(|b| b.pixel_count).collect();
            let mut seen = vec![false; width * height];
            let mut theirs = Vec::new();
            for start in 0..width * height {
                if !cells[start] || seen[start] { continue; }
                let mut stack = vec![start];
                seen[start] = true;
                let mut count = 0;
                while let Some(index) = stack.pop() {
                    count += 1;
                    let (x, y) = ((index % width) as isize, (index / width) as isize);
                    for dy in -1..=1 {
                        for dx in -1..=1 {
                            let (nx, ny) = (x + dx, y + dy);
                            if nx < 0 || ny < 0 || nx >= width as isize || ny >= height as isize { continue; }
                            let next = ny as usize * width + nx as usize;
                            if cells[next] && !seen[next] { seen[next] = true; stack.push(next); }
                        }
                    }
                }
                theirs.push(count);
            }
            ours.sort_unstable();
            theirs.sort_unstable();
            prop_assert_eq!(ours, theirs);
        }
    }
}
