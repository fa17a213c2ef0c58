//! Pixel work for camera capture: what grabbers deliver (packed YUYV or UYVY 4:2:2, or
//! MJPEG) to RGB, one field only, and scaling to the configured size.

use image::imageops::{FilterType, resize};
use image::{ImageFormat, ImageReader, Limits, RgbImage};
use std::io::Cursor;

/// The largest MJPEG frame side decoded; a grabber's frames are at most 720 × 576.
const MAX_JPEG_SIDE_PX: u32 = 4096;

/// Why a buffer is not the frame it claims to be.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PixelError {
    #[error("a {width}×{height} packed 4:2:2 frame needs {needed} bytes, got {got}")]
    ShortBuffer {
        width: u32,
        height: u32,
        needed: usize,
        got: usize,
    },
    #[error("packed 4:2:2 frame width {0} is odd or zero")]
    BadWidth(u32),
    #[error("MJPEG frame does not decode: {0}")]
    Jpeg(String),
}

/// Where the luma and chroma bytes sit in each four-byte group of two pixels.
#[derive(Debug, Clone, Copy)]
enum Packing {
    /// Y0 U Y1 V (V4L2 `YUYV`).
    Yuyv,
    /// U Y0 V Y1 (V4L2 `UYVY`, what `stk1160` delivers).
    Uyvy,
}

impl Packing {
    /// (Y0, Y1, U, V) of one group.
    fn split(self, group: &[u8]) -> (u8, u8, u8, u8) {
        match self {
            Self::Yuyv => (group[0], group[2], group[1], group[3]),
            Self::Uyvy => (group[1], group[3], group[0], group[2]),
        }
    }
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
    rgb_from_packed(Packing::Yuyv, width, height, yuyv, first_field_only)
}

/// Converts a packed UYVY 4:2:2 frame (BT.601, limited range) to RGB; otherwise as
/// [`rgb_from_yuyv`].
pub fn rgb_from_uyvy(
    width: u32,
    height: u32,
    uyvy: &[u8],
    first_field_only: bool,
) -> Result<RgbImage, PixelError> {
    rgb_from_packed(Packing::Uyvy, width, height, uyvy, first_field_only)
}

/// Decodes one MJPEG frame to RGB. UVC grabbers may leave out the Huffman tables
/// (V4L2 `MJPG`); such a frame gets the standard tables of the AVI MJPEG convention.
/// With `first_field_only`, only the even lines are kept, as for the packed formats.
pub fn rgb_from_mjpeg(jpeg: &[u8], first_field_only: bool) -> Result<RgbImage, PixelError> {
    let with_tables;
    let bytes = if needs_default_tables(jpeg) {
        with_tables = with_avi1_marker(jpeg);
        with_tables.as_slice()
    } else {
        jpeg
    };
    let mut reader = ImageReader::with_format(Cursor::new(bytes), ImageFormat::Jpeg);
    let mut limits = Limits::default();
    limits.max_image_width = Some(MAX_JPEG_SIDE_PX);
    limits.max_image_height = Some(MAX_JPEG_SIDE_PX);
    reader.limits(limits);
    let image = reader
        .decode()
        .map_err(|error| PixelError::Jpeg(error.to_string()))?
        .into_rgb8();
    Ok(if first_field_only {
        even_lines(&image)
    } else {
        image
    })
}

/// True for a JPEG whose scan starts before any Huffman table was defined.
fn needs_default_tables(jpeg: &[u8]) -> bool {
    let mut at = 2;
    // Walk the marker segments up to the start of scan; only their lengths are read.
    while let (Some(&0xFF), Some(&marker)) = (jpeg.get(at), jpeg.get(at + 1)) {
        match marker {
            0xC4 => return false,
            0xDA => return true,
            // Fill bytes, and markers without a length.
            0xFF => at += 1,
            0x01 | 0xD0..=0xD8 => at += 2,
            _ => {
                let (Some(&high), Some(&low)) = (jpeg.get(at + 2), jpeg.get(at + 3)) else {
                    return false;
                };
                at += 2 + usize::from(u16::from_be_bytes([high, low]));
            }
        }
    }
    false
}

/// The frame with an `APP0 "AVI1"` segment after its start marker: the decoder then
/// fills in the standard Huffman tables that Motion JPEG leaves out.
fn with_avi1_marker(jpeg: &[u8]) -> Vec<u8> {
    const AVI1_APP0: [u8; 9] = [0xFF, 0xE0, 0x00, 0x07, b'A', b'V', b'I', b'1', 0x00];
    let mut out = Vec::with_capacity(jpeg.len() + AVI1_APP0.len());
    let (start, rest) = jpeg.split_at(2.min(jpeg.len()));
    out.extend_from_slice(start);
    out.extend_from_slice(&AVI1_APP0);
    out.extend_from_slice(rest);
    out
}

fn even_lines(image: &RgbImage) -> RgbImage {
    let (width, height) = image.dimensions();
    let row_len = width as usize * 3;
    let rows = image
        .as_raw()
        .chunks_exact(row_len.max(1))
        .step_by(2)
        .flatten()
        .copied()
        .collect();
    RgbImage::from_raw(width, height.div_ceil(2), rows).unwrap_or_else(|| image.clone())
}

fn rgb_from_packed(
    packing: Packing,
    width: u32,
    height: u32,
    packed: &[u8],
    first_field_only: bool,
) -> Result<RgbImage, PixelError> {
    if width == 0 || !width.is_multiple_of(2) {
        return Err(PixelError::BadWidth(width));
    }
    let row_len = width as usize * 2;
    let needed = row_len * height as usize;
    if packed.len() < needed {
        return Err(PixelError::ShortBuffer {
            width,
            height,
            needed,
            got: packed.len(),
        });
    }
    let (step, out_height) = if first_field_only {
        (2, height.div_ceil(2))
    } else {
        (1, height)
    };
    let mut rgb = Vec::with_capacity(width as usize * out_height as usize * 3);
    for row in packed[..needed].chunks_exact(row_len).step_by(step) {
        for group in row.chunks_exact(4) {
            let (y0, y1, u, v) = packing.split(group);
            rgb.extend_from_slice(&rgb_of(y0, u, v));
            rgb.extend_from_slice(&rgb_of(y1, u, v));
        }
    }
    // The buffer has exactly width × out_height pixels by construction.
    RgbImage::from_raw(width, out_height, rgb).ok_or(PixelError::ShortBuffer {
        width,
        height,
        needed,
        got: packed.len(),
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
    fn uyvy_is_yuyv_with_the_bytes_swapped_in_pairs() {
        // Black, white; then BT.601 limited-range pure blue (Y 41, U 240, V 110) twice.
        let uyvy = [128, 16, 128, 235, 240, 41, 110, 41];
        let image = rgb_from_uyvy(2, 2, &uyvy, false).expect("valid frame");
        assert_eq!(image.get_pixel(0, 0).0, [0, 0, 0]);
        assert_eq!(image.get_pixel(1, 0).0, [255, 255, 255]);
        let blue = image.get_pixel(0, 1).0;
        assert!(blue[0] < 10 && blue[1] < 10 && blue[2] > 245, "{blue:?}");
        // The same pixels packed as YUYV convert the same.
        let yuyv: Vec<u8> = uyvy
            .chunks_exact(2)
            .flat_map(|pair| [pair[1], pair[0]])
            .collect();
        assert_eq!(rgb_from_yuyv(2, 2, &yuyv, false), Ok(image));
        assert_eq!(
            rgb_from_uyvy(2, 2, &uyvy[..6], false),
            Err(PixelError::ShortBuffer {
                width: 2,
                height: 2,
                needed: 8,
                got: 6
            })
        );
    }

    fn green_jpeg(width: u32, height: u32) -> Vec<u8> {
        let image = RgbImage::from_pixel(width, height, image::Rgb([40, 200, 60]));
        let mut jpeg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 90)
            .encode_image(&image)
            .expect("encodes");
        jpeg
    }

    fn assert_roughly_green(image: &RgbImage) {
        for pixel in image.pixels() {
            let [r, g, b] = pixel.0;
            assert!(
                r.abs_diff(40) < 12 && g.abs_diff(200) < 12 && b.abs_diff(60) < 12,
                "{r} {g} {b}"
            );
        }
    }

    #[test]
    fn a_jpeg_decodes_to_its_size_and_colour() {
        let jpeg = green_jpeg(32, 24);
        let image = rgb_from_mjpeg(&jpeg, false).expect("decodes");
        assert_eq!(image.dimensions(), (32, 24));
        assert_roughly_green(&image);
        let field = rgb_from_mjpeg(&jpeg, true).expect("decodes");
        assert_eq!(field.dimensions(), (32, 12));
    }

    #[test]
    fn mjpeg_without_huffman_tables_gets_the_standard_ones() {
        let jpeg = green_jpeg(16, 16);
        // Cut every DHT segment out, as UVC cameras send them.
        let mut stripped = jpeg[..2].to_vec();
        let mut at = 2;
        while jpeg[at] == 0xFF && jpeg[at + 1] != 0xDA {
            let len = 2 + usize::from(u16::from_be_bytes([jpeg[at + 2], jpeg[at + 3]]));
            if jpeg[at + 1] != 0xC4 {
                stripped.extend_from_slice(&jpeg[at..at + len]);
            }
            at += len;
        }
        stripped.extend_from_slice(&jpeg[at..]);
        assert!(stripped.len() < jpeg.len(), "the encoder wrote tables");
        assert!(needs_default_tables(&stripped) && !needs_default_tables(&jpeg));
        let image = rgb_from_mjpeg(&stripped, false).expect("decodes with default tables");
        assert_eq!(image.dimensions(), (16, 16));
        assert_roughly_green(&image);
    }

    #[test]
    fn broken_jpegs_are_errors_not_panics() {
        let jpeg = green_jpeg(16, 16);
        for broken in [
            &b""[..],
            &jpeg[..jpeg.len() / 2],
            &jpeg[..3],
            b"\xFF\xD8\xFF\xDA",
        ] {
            assert!(
                matches!(
                    rgb_from_mjpeg(broken, false),
                    Err(PixelError::Jpeg(_)) | Ok(_)
                ),
                "never a panic"
            );
        }
        assert!(matches!(
            rgb_from_mjpeg(b"not a jpeg", false),
            Err(PixelError::Jpeg(_))
        ));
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
