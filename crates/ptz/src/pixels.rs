//! Pixel work for camera capture: packed YUYV (what analog grabbers deliver) to RGB, one
//! field only, and scaling to the configured size.

use image::RgbImage;
use image::imageops::{FilterType, resize};

/// Why a buffer is not the frame it claims to be.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PixelError {
    #[error("a {width}×{height} YUYV frame needs {needed} bytes, got {got}")]
    ShortBuffer {
        width: u32,
        height: u32,
        needed: usize,
        got: usize,
    },
    #[error("YUYV frame width {0} is odd or zero")]
    BadWidth(u32),
}

/// Converts a packed YUYV 4:2:2 frame (BT.601, limited range) to RGB. With
/// `first_field_only`, only the even lines are kept, halving the height: one field of an
/// interlaced frame has no combing when the head moves.
pub fn rgb_from_yuyv(
    width: u32,
    height: u32,
    yuyv: &[u8],
    first_field_only: bool,
) -> Result<RgbImage, PixelError> {
    if width == 0 || !width.is_multiple_of(2) {
        return Err(PixelError::BadWidth(width));
    }
    let row_len = width as usize * 2;
    let needed = row_len * height as usize;
    if yuyv.len() < needed {
        return Err(PixelError::ShortBuffer {
            width,
            height,
            needed,
            got: yuyv.len(),
        });
    }
    let (step, out_height) = if first_field_only {
        (2, height.div_ceil(2))
    } else {
        (1, height)
    };
    let mut rgb = Vec::with_capacity(width as usize * out_height as usize * 3);
    for row in yuyv[..needed].chunks_exact(row_len).step_by(step) {
        for quad in row.chunks_exact(4) {
            let (u, v) = (quad[1], quad[3]);
            rgb.extend_from_slice(&rgb_of(quad[0], u, v));
            rgb.extend_from_slice(&rgb_of(quad[2], u, v));
        }
    }
    // The buffer has exactly width × out_height pixels by construction.
    RgbImage::from_raw(width, out_height, rgb).ok_or(PixelError::ShortBuffer {
        width,
        height,
        needed,
        got: yuyv.len(),
    })
}

fn rgb_of(y: u8, u: u8, v: u8) -> [u8; 3] {
    let luma = 1.164 * (f32::from(y) - 16.0);
    let blue_difference = f32::from(u) - 128.0;
    let red_difference = f32::from(v) - 128.0;
    let channel = |value: f32| value.round().clamp(0.0, 255.0) as u8;
    [
        channel(luma + 1.596 * red_difference),
        channel(luma - 0.392 * blue_difference - 0.813 * red_difference),
        channel(luma + 2.017 * blue_difference),
    ]
}

/// Scales to `width`×`height` by area-weighted filtering (no-op if already that size).
#[must_use]
pub fn scale_frame(image: &RgbImage, width: u32, height: u32) -> RgbImage {
    if image.dimensions() == (width, height) {
        return image.clone();
    }
    resize(image, width, height, FilterType::Triangle)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grey_and_saturated_yuyv_convert() {
        // Two pixels of mid grey, then two of pure red-ish chroma.
        let frame = [128, 128, 128, 128, 81, 90, 81, 240];
        let image = rgb_from_yuyv(2, 2, &frame, false).expect("valid frame");
        assert_eq!(image.dimensions(), (2, 2));
        let grey = image.get_pixel(0, 0).0;
        assert!(
            grey.iter().all(|&channel| (128..=131).contains(&channel)),
            "{grey:?}"
        );
        let red = image.get_pixel(1, 1).0;
        assert!(red[0] > 200 && red[1] < 40 && red[2] < 40, "{red:?}");
    }

    #[test]
    fn one_field_halves_the_height_and_keeps_even_lines() {
        let mut frame = vec![0_u8; 4 * 4 * 2];
        // Line 0 white, line 1 black, line 2 white, line 3 black.
        for (line, row) in frame.chunks_exact_mut(8).enumerate() {
            for pair in row.chunks_exact_mut(2) {
                pair[0] = if line % 2 == 0 { 235 } else { 16 };
                pair[1] = 128;
            }
        }
        let image = rgb_from_yuyv(4, 4, &frame, true).expect("valid frame");
        assert_eq!(image.dimensions(), (4, 2));
        assert!(
            image
                .pixels()
                .all(|pixel| pixel.0.iter().all(|&c| c >= 250))
        );
    }

    #[test]
    fn bad_buffers_are_errors_not_panics() {
        assert_eq!(
            rgb_from_yuyv(4, 4, &[0; 10], false),
            Err(PixelError::ShortBuffer {
                width: 4,
                height: 4,
                needed: 32,
                got: 10
            })
        );
        assert_eq!(
            rgb_from_yuyv(3, 1, &[0; 10], false),
            Err(PixelError::BadWidth(3))
        );
    }

    #[test]
    fn scaling_reaches_the_configured_size() {
        let image = RgbImage::from_pixel(720, 240, image::Rgb([10, 20, 30]));
        let small = scale_frame(&image, 160, 120);
        assert_eq!(small.dimensions(), (160, 120));
        assert_eq!(small.get_pixel(80, 60).0, [10, 20, 30]);
    }
}
