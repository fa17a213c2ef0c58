//! Benchmark figures for `mage bench` (plain functions returning numbers; no test
//! asserts on them): `landmark.detect_160x120_us` and `landmark.detect_640x480_us`.
//!
//! The frames are synthetic but shaped like the simulator's: a noisy dull floor, one
//! green ring seen obliquely (an elliptical annulus) and a few tiny green speckles, so the
//! detector does its real work: threshold every pixel, segment the green runs.

use crate::detect::RingDetector;
use image::{Rgb, RgbImage};

/// A deterministic test frame of `width` × `height` with one ring and speckles.
#[must_use]
pub fn synthetic_frame(width: u32, height: u32, seed: u64) -> RgbImage {
    let mut state = seed | 1;
    let mut next = move || {
        // xorshift64*: cheap, deterministic noise.
        state ^= state >> 12;
        state ^= state << 25;
        state ^= state >> 27;
        state.wrapping_mul(0x2545_F491_4F6C_DD1D)
    };
    let (centre_x, centre_y) = (f64::from(width) * 0.55, f64::from(height) * 0.7);
    let (radius_x, radius_y) = (f64::from(width) * 0.06, f64::from(height) * 0.03);
    RgbImage::from_fn(width, height, |x, y| {
        let noise = next();
        let jitter = |shift: u32| ((noise >> shift) & 15) as u8;
        let dx = (f64::from(x) - centre_x) / radius_x;
        let dy = (f64::from(y) - centre_y) / radius_y;
        let ring = (0.45..=1.0).contains(&(dx * dx + dy * dy));
        let speckle = (x % 37 == 5 && y % 29 == 7) && !ring;
        if ring || speckle {
            Rgb([45 + jitter(0), 200 + jitter(8), 60 + jitter(16)])
        } else if f64::from(y) < f64::from(height) * 0.25 {
            Rgb([160 + jitter(0), 152 + jitter(8), 140 + jitter(16)])
        } else {
            Rgb([110 + jitter(0), 98 + jitter(8), 84 + jitter(16)])
        }
    })
}

/// Mean microseconds per detection on a `width` × `height` frame, over `repeats` runs
/// (after one warm-up run).
#[must_use]
pub fn detect_us(width: u32, height: u32, repeats: usize) -> f64 {
    let frames: Vec<RgbImage> = (0..4)
        .map(|seed| synthetic_frame(width, height, seed + 1))
        .collect();
    let mut detector = RingDetector::default();
    std::hint::black_box(detector.detect(&frames[0]));
    let repeats = repeats.max(1);
    #[allow(clippy::disallowed_methods, reason = "a benchmark measures wall time")]
    let started = std::time::Instant::now();
    let mut found = 0usize;
    for index in 0..repeats {
        if detector
            .detect(std::hint::black_box(&frames[index % frames.len()]))
            .is_some()
        {
            found += 1;
        }
    }
    let elapsed_us = started.elapsed().as_secs_f64() * 1e6;
    std::hint::black_box(found);
    elapsed_us / repeats as f64
}

/// `landmark.detect_160x120_us`: the paper's frame size (target under 20 µs).
#[must_use]
pub fn detect_160x120_us() -> f64 {
    detect_us(160, 120, 20_000)
}

/// `landmark.detect_640x480_us`: a full VGA frame (target under 300 µs).
#[must_use]
pub fn detect_640x480_us() -> f64 {
    detect_us(640, 480, 1_000)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_synthetic_frame_holds_one_ring_and_only_specks_besides() {
        let frame = synthetic_frame(160, 120, 3);
        let mut detector = RingDetector::default();
        let blobs = detector.blobs(&frame).to_vec();
        assert_eq!(blobs.len(), 1, "{blobs:?}");
        assert!((blobs[0].centroid_x_px - 88.0).abs() < 1.5, "{blobs:?}");
        assert!((blobs[0].centroid_y_px - 84.0).abs() < 1.5, "{blobs:?}");
        assert!(detect_us(160, 120, 3) > 0.0);
    }
}
