//! Camera frames from a V4L2 device (cargo feature `v4l`).
//!
//! The VC-C4's video is analog, so on a modern robot it reaches Linux through a USB
//! grabber with a V4L2 driver (`stk1160`, `em28xx`, …) or a UVC "EasyCap" that sends
//! MJPEG. This module uses `linuxvideo`, which speaks V4L2 through plain ioctls and so
//! needs neither libclang nor libv4l to build. A named thread opens the device, chooses
//! what it offers (YUYV, then UYVY, then MJPEG), dequeues frames (the ioctls block),
//! converts them to RGB, keeps one field to avoid interlace combing, scales to the
//! configured size, and hands each to [`publish_frames`], which pairs it with the head
//! state interpolated to the frame's stamp.
//!
//! ## What `linuxvideo` 0.3 cannot do, and what is done instead
//!
//! - It has no `VIDIOC_S_INPUT` or `VIDIOC_S_STD` (it enumerates inputs and the standards
//!   each supports, but cannot select them), and the workspace forbids unsafe code, so
//!   a configured input or standard is checked against the device's list and then set
//!   with `v4l2-ctl` (v4l-utils), as vcc4.md §10 suggests. Without `v4l2-ctl`, asking for
//!   one is an error; leaving both `None` keeps whatever the device is set to.
//! - Its dequeued buffer does not carry the driver's timestamp, so a frame is stamped
//!   the moment the capture thread dequeues it, on the run's clock: a frame period
//!   late at most for a grabber that hands over each frame as it completes.

use crate::frames::{CapturedFrame, publish_frames};
use crate::pixels::{PixelError, rgb_from_mjpeg, rgb_from_uyvy, rgb_from_yuyv, scale_frame};
use image::RgbImage;
use linuxvideo::format::{PixFormat, PixelFormat};
use linuxvideo::stream::ReadStream;
use linuxvideo::{AnalogStd, BufType, Device};
use mage_robot::{RobotState, RunClock};
use std::path::{Path, PathBuf};
use tokio::sync::{mpsc, oneshot, watch};
use tokio_util::sync::CancellationToken;
use tracing::{debug, info, warn};

/// Where frames come from and what size they are published at.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CaptureConfig {
    pub device_path: PathBuf,
    /// The size asked of the grabber; it may choose another (its native size).
    pub requested_width: u32,
    pub requested_height: u32,
    /// Keep only the even lines of an interlaced frame.
    pub first_field_only: bool,
    /// The published size; the original robot's grabber gave 160×120.
    pub width: u32,
    pub height: u32,
    /// The grabber's input (composite, S-Video, …) by its index in the device's list
    /// (`v4l2-ctl --list-inputs`); `None` keeps the device's current input.
    pub input: Option<u32>,
    /// The analog video standard: `NTSC`, `NTSC-M`, `NTSC-JP`, `NTSC-443`, `PAL`,
    /// `PAL-M`, `PAL-N`, `PAL-NC`, `PAL-60` or `SECAM` (any case; the VC-C4 answers
    /// which it sends to `00 9A 31`); `None` keeps the device's.
    pub standard: Option<String>,
}

impl Default for CaptureConfig {
    fn default() -> Self {
        Self {
            device_path: PathBuf::from("/dev/video0"),
            requested_width: 720,
            requested_height: 480,
            first_field_only: true,
            width: 160,
            height: 120,
            input: None,
            standard: None,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum CaptureError {
    #[error("cannot open {}: {source}", path.display())]
    Open {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{} offers none of YUYV, UYVY, MJPEG (it offers {offered})", path.display())]
    NoUsableFormat { path: PathBuf, offered: String },
    #[error("{} has no input {input} (it has {inputs})", path.display())]
    NoSuchInput {
        path: PathBuf,
        input: u32,
        inputs: usize,
    },
    #[error(
        "unknown video standard {0:?} (NTSC, NTSC-M, NTSC-JP, NTSC-443, PAL, PAL-M, PAL-N, PAL-NC, PAL-60, SECAM)"
    )]
    UnknownStandard(String),
    #[error("input {input} of {} does not take {standard}", path.display())]
    StandardNotSupported {
        path: PathBuf,
        input: u32,
        standard: String,
    },
    #[error("cannot select {what} on {}: {reason}", path.display())]
    Select {
        path: PathBuf,
        what: String,
        reason: String,
    },
    #[error("capture thread: {0}")]
    Thread(std::io::Error),
}

/// The formats taken, in order of preference: packed 4:2:2 costs nothing to decode.
const PREFERRED: [(PixelFormat, Encoding); 4] = [
    (PixelFormat::YUYV, Encoding::Yuyv),
    (PixelFormat::from_fourcc(*b"UYVY"), Encoding::Uyvy),
    (PixelFormat::MJPG, Encoding::Mjpeg),
    (PixelFormat::JPEG, Encoding::Mjpeg),
];

/// How a captured buffer's bytes are read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Encoding {
    Yuyv,
    Uyvy,
    Mjpeg,
}

/// Captures until `shutdown`, publishing each frame into `RobotState::camera` with the
/// head state interpolated to its stamp. Frames that arrive before any head state is
/// known are dropped: a frame without the head's pose cannot be placed in the world.
///
/// # Errors
/// A device that cannot be opened, offers no usable format, or cannot be set to the
/// configured input or standard.
pub async fn run_capture(
    config: CaptureConfig,
    state: watch::Sender<RobotState>,
    clock: RunClock,
    shutdown: CancellationToken,
) -> Result<(), CaptureError> {
    let label = config.device_path.display().to_string();
    // One frame in hand is enough: an old frame is worth nothing once a newer exists.
    let (frames, arrivals) = mpsc::channel::<CapturedFrame>(1);
    let (set_up, setup_result) = oneshot::channel();
    let stop = shutdown.clone();
    let runtime = tokio::runtime::Handle::current();
    std::thread::Builder::new()
        .name("vcc4-capture".to_owned())
        .spawn(move || {
            // Stamps read the run's tokio clock, as every other reading's do.
            let _runtime = runtime.enter();
            let opened = open(&config);
            let (stream, negotiated) = match opened {
                Ok(opened) => {
                    let _ = set_up.send(Ok(()));
                    opened
                }
                Err(error) => {
                    let _ = set_up.send(Err(error));
                    return;
                }
            };
            capture(&config, stream, negotiated, &frames, clock, &stop);
        })
        .map_err(CaptureError::Thread)?;
    setup_result.await.map_err(|_| {
        CaptureError::Thread(std::io::Error::other("the capture thread ended at start"))
    })??;
    publish_frames(state, arrivals, shutdown, &label).await;
    Ok(())
}

/// What the device agreed to deliver.
#[derive(Debug, Clone, Copy)]
struct Negotiated {
    encoding: Encoding,
    width: u32,
    height: u32,
    bytes_per_line: u32,
}

/// Opens the device, selects input and standard, negotiates a format, starts streaming.
fn open(config: &CaptureConfig) -> Result<(ReadStream, Negotiated), CaptureError> {
    let path = &config.device_path;
    let open_error = |source| CaptureError::Open {
        path: path.clone(),
        source,
    };
    let device = Device::open(path).map_err(open_error)?;
    let offered: Vec<PixelFormat> = device
        .formats(BufType::VIDEO_CAPTURE)
        .filter_map(Result::ok)
        .map(|format| format.pixel_format())
        .collect();
    let Some(&(pixel_format, _)) = PREFERRED
        .iter()
        .find(|(format, _)| offered.contains(format))
    else {
        return Err(CaptureError::NoUsableFormat {
            path: path.clone(),
            offered: fourccs(&offered),
        });
    };
    select_input_and_standard(&device, config)?;
    let capture = device
        .video_capture(PixFormat::new(
            config.requested_width,
            config.requested_height,
            pixel_format,
        ))
        .map_err(open_error)?;
    let format = capture.format();
    // The driver may answer with another format than the one asked for.
    let Some(&(_, encoding)) = PREFERRED
        .iter()
        .find(|(candidate, _)| *candidate == format.pixel_format())
    else {
        return Err(CaptureError::NoUsableFormat {
            path: path.clone(),
            offered: fourccs(&[format.pixel_format()]),
        });
    };
    let negotiated = Negotiated {
        encoding,
        width: format.width(),
        height: format.height(),
        bytes_per_line: format.bytes_per_line(),
    };
    let stream = capture.into_stream().map_err(open_error)?;
    info!(
        path = %path.display(),
        ?negotiated,
        "V4L2 capture negotiated"
    );
    Ok((stream, negotiated))
}

fn fourccs(formats: &[PixelFormat]) -> String {
    if formats.is_empty() {
        return "nothing".to_owned();
    }
    formats
        .iter()
        .map(|format| String::from_utf8_lossy(&format.as_fourcc()).into_owned())
        .collect::<Vec<_>>()
        .join(", ")
}

/// The V4L2 standard mask of a standard's name.
fn standard_mask(name: &str) -> Option<AnalogStd> {
    let mask = match name.to_ascii_uppercase().as_str() {
        "NTSC" => AnalogStd::NTSC_M | AnalogStd::NTSC_M_JP | AnalogStd::NTSC_M_KR,
        "NTSC-M" => AnalogStd::NTSC_M,
        "NTSC-JP" => AnalogStd::NTSC_M_JP,
        "NTSC-443" => AnalogStd::NTSC_443,
        "PAL" => {
            AnalogStd::PAL_B
                | AnalogStd::PAL_B1
                | AnalogStd::PAL_G
                | AnalogStd::PAL_H
                | AnalogStd::PAL_I
                | AnalogStd::PAL_D
                | AnalogStd::PAL_D1
                | AnalogStd::PAL_K
        }
        "PAL-M" => AnalogStd::PAL_M,
        "PAL-N" => AnalogStd::PAL_N,
        "PAL-NC" => AnalogStd::PAL_NC,
        "PAL-60" => AnalogStd::PAL_60,
        "SECAM" => {
            AnalogStd::SECAM_B
                | AnalogStd::SECAM_D
                | AnalogStd::SECAM_G
                | AnalogStd::SECAM_H
                | AnalogStd::SECAM_K
                | AnalogStd::SECAM_K1
                | AnalogStd::SECAM_L
                | AnalogStd::SECAM_LC
        }
        _ => return None,
    };
    Some(mask)
}

/// Checks the configured input and standard against what the device lists, then sets
/// them (see the module's notes on why through `v4l2-ctl`).
fn select_input_and_standard(device: &Device, config: &CaptureConfig) -> Result<(), CaptureError> {
    let path = &config.device_path;
    if config.input.is_none() && config.standard.is_none() {
        return Ok(());
    }
    let mask = match &config.standard {
        Some(name) => {
            Some(standard_mask(name).ok_or_else(|| CaptureError::UnknownStandard(name.clone()))?)
        }
        None => None,
    };
    // A device without inputs to list (`ENOTTY`) is taken as one input with any standard.
    let inputs: Vec<AnalogStd> = device
        .inputs()
        .map_while(Result::ok)
        .map(|input| input.std())
        .collect();
    let input = config.input.unwrap_or(0);
    let supported = match usize::try_from(input).ok().and_then(|at| inputs.get(at)) {
        Some(&supported) => Some(supported),
        None if inputs.is_empty() && input == 0 => None,
        None => {
            return Err(CaptureError::NoSuchInput {
                path: path.clone(),
                input,
                inputs: inputs.len(),
            });
        }
    };
    if let (Some(mask), Some(supported), Some(name)) = (mask, supported, &config.standard)
        && !supported.intersects(mask)
    {
        return Err(CaptureError::StandardNotSupported {
            path: path.clone(),
            input,
            standard: name.clone(),
        });
    }
    if let Some(input) = config.input {
        v4l2_ctl(
            path,
            &format!("input {input}"),
            &format!("--set-input={input}"),
        )?;
    }
    if let (Some(mask), Some(name)) = (mask, &config.standard) {
        // The numeric form: v4l2-ctl's names differ from the ones taken here.
        let bits = mask.bits();
        v4l2_ctl(
            path,
            &format!("standard {name}"),
            &format!("--set-standard={bits:#x}"),
        )?;
    }
    Ok(())
}

fn v4l2_ctl(path: &Path, what: &str, argument: &str) -> Result<(), CaptureError> {
    let fail = |reason: String| CaptureError::Select {
        path: path.to_path_buf(),
        what: what.to_owned(),
        reason,
    };
    let output = std::process::Command::new("v4l2-ctl")
        .arg("-d")
        .arg(path)
        .arg(argument)
        .output()
        .map_err(|error| {
            fail(if error.kind() == std::io::ErrorKind::NotFound {
                "linuxvideo 0.3 cannot set inputs or standards and v4l2-ctl (v4l-utils) is not installed".to_owned()
            } else {
                format!("running v4l2-ctl: {error}")
            })
        })?;
    if !output.status.success() {
        let stderr = String::from_utf8_lossy(&output.stderr);
        return Err(fail(format!("v4l2-ctl {argument}: {}", stderr.trim())));
    }
    debug!(path = %path.display(), argument, "v4l2-ctl set");
    Ok(())
}

/// The capture loop: dequeue, stamp, convert, hand on; until shutdown or a failed
/// dequeue. Blocks in the ioctl between frames (a grabber without signal stalls it).
fn capture(
    config: &CaptureConfig,
    mut stream: ReadStream,
    negotiated: Negotiated,
    frames: &mpsc::Sender<CapturedFrame>,
    clock: RunClock,
    stop: &CancellationToken,
) {
    let mut bytes = Vec::new();
    let mut skipped_busy = 0_u64;
    while !stop.is_cancelled() {
        let grabbed = stream.dequeue(|buffer| {
            let arrival = clock.now();
            if !buffer.is_error() {
                match negotiated.encoding {
                    Encoding::Mjpeg => {
                        bytes.clear();
                        bytes.extend_from_slice(&buffer);
                    }
                    Encoding::Yuyv | Encoding::Uyvy => compact_rows(
                        &buffer,
                        negotiated.width,
                        negotiated.height,
                        negotiated.bytes_per_line,
                        &mut bytes,
                    ),
                }
            }
            Ok((buffer.is_error(), arrival))
        });
        let arrival = match grabbed {
            Ok((true, _)) => {
                debug!("V4L2 buffer flagged as damaged; skipped");
                continue;
            }
            Ok((false, arrival)) => arrival,
            Err(error) => {
                warn!(%error, "V4L2 dequeue failed; capture ends");
                return;
            }
        };
        // linuxvideo's buffer view carries no driver timestamp (see the module notes).
        let stamp = arrival;
        let image = match convert(config, negotiated, &bytes) {
            Ok(image) => image,
            Err(error) => {
                warn!(%error, "V4L2 frame not convertible");
                continue;
            }
        };
        match frames.try_send(CapturedFrame { image, stamp }) {
            Ok(()) => {}
            Err(mpsc::error::TrySendError::Full(_)) => {
                skipped_busy += 1;
                debug!(skipped_busy, "publisher busy; frame dropped");
            }
            Err(mpsc::error::TrySendError::Closed(_)) => return,
        }
    }
}

/// Copies the image rows out of a buffer whose lines may be padded.
fn compact_rows(buffer: &[u8], width: u32, height: u32, bytes_per_line: u32, out: &mut Vec<u8>) {
    let row_len = width as usize * 2;
    let stride = (bytes_per_line as usize).max(row_len);
    out.clear();
    for row in buffer.chunks(stride).take(height as usize) {
        out.extend_from_slice(row.get(..row_len).unwrap_or(row));
    }
}

fn convert(
    config: &CaptureConfig,
    negotiated: Negotiated,
    bytes: &[u8],
) -> Result<RgbImage, PixelError> {
    let (width, height, field) = (negotiated.width, negotiated.height, config.first_field_only);
    let full = match negotiated.encoding {
        Encoding::Yuyv => rgb_from_yuyv(width, height, bytes, field)?,
        Encoding::Uyvy => rgb_from_uyvy(width, height, bytes, field)?,
        Encoding::Mjpeg => rgb_from_mjpeg(bytes, field)?,
    };
    Ok(scale_frame(&full, config.width, config.height))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn standards_are_known_by_name_in_any_case() {
        assert_eq!(
            standard_mask("ntsc"),
            Some(AnalogStd::NTSC_M | AnalogStd::NTSC_M_JP | AnalogStd::NTSC_M_KR)
        );
        assert!(standard_mask("PAL").is_some_and(|mask| mask.contains(AnalogStd::PAL_B)));
        assert_eq!(standard_mask("Pal-M"), Some(AnalogStd::PAL_M));
        assert_eq!(standard_mask("HDMI"), None);
    }

    #[test]
    fn formats_are_preferred_packed_first() {
        let order: Vec<Encoding> = PREFERRED.iter().map(|&(_, encoding)| encoding).collect();
        assert_eq!(
            order,
            [
                Encoding::Yuyv,
                Encoding::Uyvy,
                Encoding::Mjpeg,
                Encoding::Mjpeg
            ]
        );
        assert_eq!(
            fourccs(&[PixelFormat::MJPG, PixelFormat::RGB3]),
            "MJPG, RGB3"
        );
    }

    #[test]
    fn padded_rows_are_compacted_and_converted_at_the_configured_size() {
        let negotiated = Negotiated {
            encoding: Encoding::Uyvy,
            width: 4,
            height: 2,
            bytes_per_line: 12,
        };
        // Two rows of mid grey UYVY, each padded by 4 bytes of junk.
        let row = [128, 128, 128, 128, 128, 128, 128, 128, 9, 9, 9, 9];
        let buffer: Vec<u8> = row.iter().chain(row.iter()).copied().collect();
        let mut packed = Vec::new();
        compact_rows(&buffer, 4, 2, 12, &mut packed);
        assert_eq!(packed.len(), 16);
        let config = CaptureConfig {
            width: 2,
            height: 1,
            first_field_only: false,
            ..CaptureConfig::default()
        };
        let image = convert(&config, negotiated, &packed).expect("converts");
        assert_eq!(image.dimensions(), (2, 1));
        assert!(
            image
                .pixels()
                .all(|pixel| pixel.0.iter().all(|&c| (128..=131).contains(&c)))
        );
    }

    #[test]
    fn a_missing_device_is_an_open_error_naming_it() {
        let config = CaptureConfig {
            device_path: PathBuf::from("/dev/no-such-video"),
            ..CaptureConfig::default()
        };
        let error = open(&config).map(drop).expect_err("no device");
        assert!(
            matches!(&error, CaptureError::Open { path, .. } if path == Path::new("/dev/no-such-video")),
            "{error}"
        );
    }
}
