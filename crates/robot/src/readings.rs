//! Sensor readings, each with its own timestamp and, for ring sensors, its transducer index.

use crate::geometry::{Pose2D, Velocity2D};
use crate::time::Stamp;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// One range reading of a sonar or IR transducer. `range_m` is `None` when the sensor
/// heard no echo (or saw nothing in its range): "no echo" is information, not an error.
/// The range is measured from the transducer, along its heading.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RangeReading {
    pub index: usize,
    pub range_m: Option<f64>,
    pub stamp: Stamp,
}

/// One bumper contact switch.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BumperReading {
    pub index: usize,
    pub pressed: bool,
    pub stamp: Stamp,
}

/// The base's dead reckoning: the pose of `base_link` in the `odom` frame (which starts at
/// the pose where the driver started), and the measured body velocity.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Odometry {
    pub pose_in_odom: Pose2D,
    pub velocity: Velocity2D,
    /// Total distance the wheels report travelled since start (always grows).
    pub distance_travelled_m: f64,
    pub stamp: Stamp,
}

/// The battery.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Battery {
    pub voltage_v: f64,
    pub stamp: Stamp,
}

/// Where the camera head points. Pan counter-clockwise positive (REP-103), tilt up positive.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HeadState {
    pub pan_rad: f64,
    pub tilt_rad: f64,
    pub zoom_ratio: f64,
    /// Horizontal and vertical fields of view at the current zoom.
    pub horizontal_fov_rad: f64,
    pub vertical_fov_rad: f64,
    /// True while the head is still moving towards its last commanded target.
    pub moving: bool,
    pub stamp: Stamp,
}

/// A camera image with when it was taken and where the head pointed then.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraFrame {
    /// Shared, because the state vector is cloned by readers and frames are large.
    pub image: Arc<image::RgbImage>,
    pub head: HeadState,
    pub stamp: Stamp,
}
