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

/// What the ring dispenser has done (paper 3.6.2): `droplm` asks for a ring, the dispenser
/// (the simulator's, an operator at a prompt, a pulse on a digital output) lays it and
/// says so here, and `droplm` records the ring where the robot believed it was when it
/// was laid. Counters only grow, so a reader that missed a publish still sees every ring.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct DispenserReport {
    /// Rings laid since the run started.
    pub laid: u64,
    /// Requests given up: an operator who did not confirm in time, an output that could
    /// not be pulsed.
    pub cancelled: u64,
    /// The last ring laid.
    pub last_laid: Option<LaidRing>,
    pub stamp: Stamp,
}

/// When a ring was laid, and the odometry pose of that moment (`None` before the base
/// first reported): the ring lies under the robot's centre there.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LaidRing {
    pub pose_in_odom: Option<Pose2D>,
    pub stamp: Stamp,
}
