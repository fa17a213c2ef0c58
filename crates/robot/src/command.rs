//! Commands flowing down: biases from the middle layer, motion from the reactive layer,
//! head moves from the middle layer to a camera head.

use crate::time::Stamp;
use serde::{Deserialize, Serialize};

/// What the reactive layer asks of a base: forward speed and turn rate, stamped with when
/// it was decided. Only the reactive layer sends these (ARCHITECTURE.md).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct MotionCommand {
    pub translate_m_per_s: f64,
    pub rotate_rad_per_s: f64,
    pub issued_at: Stamp,
}

impl MotionCommand {
    #[must_use]
    pub const fn stop(issued_at: Stamp) -> Self {
        Self {
            translate_m_per_s: 0.0,
            rotate_rad_per_s: 0.0,
            issued_at,
        }
    }

    #[must_use]
    pub fn is_stop(&self) -> bool {
        self.translate_m_per_s == 0.0 && self.rotate_rad_per_s == 0.0
    }
}

/// The middle layer's wish for the reactive layer (paper section 3.5: `Tin`, `Rin`):
/// a translate and a rotate bias and when they were produced. The reactive layer treats a
/// bias older than a second as zero.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct MotorBias {
    pub translate_m_per_s: f64,
    pub rotate_rad_per_s: f64,
    pub produced_at: Stamp,
}

/// An absolute head move: pan (counter-clockwise positive, REP-103, unlike the VC-C4's
/// own convention), tilt (up positive) and zoom ratio (1 = wide end).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HeadCommand {
    pub pan_rad: f64,
    pub tilt_rad: f64,
    pub zoom_ratio: f64,
    pub issued_at: Stamp,
}

/// A request to the ring dispenser to drop one landmark ring (paper 3.6.2, drop-landmark
/// schema). The robot only knows where it thinks it is: `estimated_in_map` is its pose
/// estimate at the request, which the dispenser ignores; the ring lands wherever the
/// robot truly is.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RingDrop {
    pub estimated_in_map: crate::Pose2D,
    pub requested_at: Stamp,
}
