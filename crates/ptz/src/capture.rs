//! Camera frames from a V4L2 device (cargo feature `v4l`).
//!
//! The VC-C4's video is analog, so on a modern robot it reaches Linux through a USB
//! grabber with a V4L2 driver (`stk1160`, `em28xx`, …). This module uses `linuxvideo`,
//! which speaks V4L2 through plain ioctls and so needs neither libclang nor libv4l to
//! build. A named thread dequeues frames (the ioctls block), converts packed YUYV to RGB,
//! keeps one field to avoid interlace combing, scales to the configured size, and hands
//! the frame to an async task that publishes it as a [`CameraFrame`] together with the
//! head state of that moment.

use crate::pixels::{PixelError, rgb_from_yuyv, scale_frame};
use image::RgbImage;
use linuxvideo::format::{PixFormat, PixelFormat};
use linuxvideo::{BufType, Device};
use mage_robot::{CameraFrame, RobotState, RunClock};
use std::path::PathBuf;
use std::sync::Arc;
use tokio::sync::{mpsc, watch};
use tokio_util::sync::CancellationToken;
use tracing::{debug, warn};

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
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum CaptureError {
    #[error("cannot open {path}: {source}")]
    Open {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("the device offers no YUYV capture format")]
    NoYuyv,
    #[error("capture thread: {0}")]
    Thread(std::io::Error),
}

/// Captures until `shutdown`, publishing each frame into `RobotState::camera`. Frames that
/// arrive before any head state is known are dropped: a frame without the head's pose
/// cannot be placed in the world.
pub async fn run_capture(
    config: CaptureConfig,
    state: watch::Sender<RobotState>,
    clock: RunClock,
    shutdown: CancellationToken,
) -> Result<(), CaptureError> {
    let device = Device::open(&config.device_path).map_err(|source| CaptureError::Open {
        path: config.device_path.clone(),
        source,
    })?;
    let offers_yuyv = device
        .formats(BufType::VIDEO_CAPTURE)
        .filter_map(Result::ok)
        .any(|format| format.pixel_format() == PixelFormat::YUYV);
    if !offers_yuyv {
        return Err(CaptureError::NoYuyv);
    }
    let capture = device
        .video_capture(PixFormat::new(
            config.requested_width,
            config.requested_height,
            PixelFormat::YUYV,
        ))
        .map_err(|source| CaptureError::Open {
            path: config.device_path.clone(),
            source,
        })?;
    let negotiated = capture.format();
    let (width, height, bytes_per_line) = (
        negotiated.width(),
        negotiated.height(),
        negotiated.bytes_per_line(),
    );
    let mut stream = capture.into_stream().map_err(|source| CaptureError::Open {
        path: config.device_path.clone(),
        source,
    })?;
    debug!(width, height, bytes_per_line, "V4L2 capture negotiated");

    // One frame in hand is enough: an old frame is worth nothing once a newer exists.
    let (frames, mut arrivals) = mpsc::channel::<RgbImage>(1);
    let stop = shutdown.clone();
    let grab_config = config.clone();
    std::thread::Builder::new()
        .name("vcc4-capture".to_owned())
        .spawn(move || {
            let mut packed = Vec::new();
            while !stop.is_cancelled() {
                let grabbed = stream.dequeue(|buffer| {
                    compact_rows(&buffer, width, height, bytes_per_line, &mut packed);
                    Ok(buffer.is_error())
                });
                match grabbed {
                    Ok(true) => debug!("V4L2 buffer flagged as damaged; skipped"),
                    Ok(false) => match convert(&grab_config, width, height, &packed) {
                        Ok(image) => {
                            if frames.blocking_send(image).is_err() {
                                return;
                            }
                        }
                        Err(error) => warn!(%error, "V4L2 frame not convertible"),
                    },
                    Err(error) => {
                        warn!(%error, "V4L2 dequeue failed; capture ends");
                        return;
                    }
                }
            }
        })
        .map_err(CaptureError::Thread)?;

    loop {
        tokio::select! {
            biased;
            () = shutdown.cancelled() => return Ok(()),
            arrival = arrivals.recv() => {
                let Some(image) = arrival else { return Ok(()) };
                let stamp = clock.now();
                let image = Arc::new(image);
                state.send_if_modified(|state| {
                    let Some(head) = state.head else { return false };
                    state.camera = Some(CameraFrame { image, head, stamp });
                    state.updated_at = state.updated_at.max(stamp);
                    true
                });
            }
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
    width: u32,
    height: u32,
    packed: &[u8],
) -> Result<RgbImage, PixelError> {
    let full = rgb_from_yuyv(width, height, packed, config.first_field_only)?;
    Ok(scale_frame(&full, config.width, config.height))
}
