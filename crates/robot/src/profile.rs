//! The robot's geometry and limits. The default is the Magellan Pro of
//! `shared/protocols/rflex.md` §5: a 16-transducer sonar ring and a 16-sensor IR ring at
//! radius 0.2 m, 22.5° apart, transducer k heading 247.5° − 22.5°·k (counter-clockwise
//! from forward), and 16 bumper panels around a body about half a metre across.

use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Where a range transducer sits on the body and which way it faces (`base_link` frame).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TransducerPose {
    pub x_m: f64,
    pub y_m: f64,
    pub heading_rad: f64,
}

impl TransducerPose {
    /// A transducer on a ring of the given radius, facing outwards.
    #[must_use]
    pub fn on_ring(radius_m: f64, heading_rad: f64) -> Self {
        Self {
            x_m: radius_m * heading_rad.cos(),
            y_m: radius_m * heading_rad.sin(),
            heading_rad,
        }
    }

    /// As a pose in the robot frame, for composing with the robot's pose.
    #[must_use]
    pub fn as_pose(&self) -> crate::Pose2D {
        crate::Pose2D::new(self.x_m, self.y_m, self.heading_rad)
    }
}

/// What a kind of range sensor can measure.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RangeSensorSpec {
    /// Readings shorter than this are not reported (the sonar's ring-down time).
    pub min_range_m: f64,
    /// Nothing farther than this returns an echo.
    pub max_range_m: f64,
    /// Full opening angle of the beam.
    pub cone_rad: f64,
}

/// A bumper panel: the arc of the body it covers, centred on `heading_rad`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BumperPanel {
    pub heading_rad: f64,
    pub half_width_rad: f64,
}

/// Speed and acceleration limits of the base.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MotionLimits {
    pub max_translate_m_per_s: f64,
    pub max_rotate_rad_per_s: f64,
    pub max_translate_accel_m_per_s2: f64,
    pub max_rotate_accel_rad_per_s2: f64,
}

/// A robot's geometry and limits, shared by the drivers, the simulator and the layers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotProfile {
    pub name: String,
    /// The body is round: its radius.
    pub body_radius_m: f64,
    /// Distance between the two drive wheels (for the differential-drive model).
    pub wheel_base_m: f64,
    pub sonar: Vec<TransducerPose>,
    pub sonar_spec: RangeSensorSpec,
    pub ir: Vec<TransducerPose>,
    pub ir_spec: RangeSensorSpec,
    pub bumpers: Vec<BumperPanel>,
    pub limits: MotionLimits,
}

/// A profile that cannot describe a robot.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProfileError {
    #[error("robot profile `{profile}`: {field} must be positive and finite, got {value}")]
    NotPositive {
        profile: String,
        field: &'static str,
        value: f64,
    },
    #[error("robot profile `{profile}`: the sonar range {min_m} m .. {max_m} m is empty")]
    EmptyRange {
        profile: String,
        min_m: f64,
        max_m: f64,
    },
}

impl RobotProfile {
    /// The Magellan Pro (rflex.md §5.2, §5.3, §5.5).
    #[must_use]
    pub fn magellan_pro() -> Self {
        const RING_RADIUS_M: f64 = 0.2;
        let step = 22.5_f64.to_radians();
        let sonar_heading = |k: usize| 247.5_f64.to_radians() - step * k as f64;
        let sonar = (0..16)
            .map(|k| TransducerPose::on_ring(RING_RADIUS_M, sonar_heading(k)))
            .collect();
        // The IR ring's second bank is wired in a different order from the sonar's
        // (rflex.md §5.3): IR 8..11 face −22.5°..−90°, IR 12..15 face 67.5°..0°.
        let ir_headings_deg = [
            247.5, 225.0, 202.5, 180.0, 157.5, 135.0, 112.5, 90.0, -22.5, -45.0, -67.5, -90.0,
            67.5, 45.0, 22.5, 0.0,
        ];
        let ir = ir_headings_deg
            .iter()
            .map(|deg: &f64| TransducerPose::on_ring(RING_RADIUS_M, deg.to_radians()))
            .collect();
        let bumpers = (0..16)
            .map(|k| BumperPanel {
                heading_rad: sonar_heading(k),
                half_width_rad: step / 2.0,
            })
            .collect();
        Self {
            name: "magellan-pro".to_owned(),
            body_radius_m: 0.25,
            wheel_base_m: 0.32,
            sonar,
            sonar_spec: RangeSensorSpec {
                min_range_m: 0.3,
                max_range_m: 5.0,
                cone_rad: 55.0_f64.to_radians(),
            },
            ir,
            ir_spec: RangeSensorSpec {
                min_range_m: 0.05,
                max_range_m: 0.5,
                cone_rad: 10.0_f64.to_radians(),
            },
            bumpers,
            limits: MotionLimits {
                max_translate_m_per_s: 0.8,
                max_rotate_rad_per_s: PI / 2.0,
                max_translate_accel_m_per_s2: 0.6,
                max_rotate_accel_rad_per_s2: 2.0,
            },
        }
    }

    /// Checks that every length and limit is positive and finite.
    ///
    /// # Errors
    /// Names the first field that cannot describe a robot.
    pub fn validate(&self) -> Result<(), ProfileError> {
        let positive = [
            ("body_radius_m", self.body_radius_m),
            ("wheel_base_m", self.wheel_base_m),
            ("sonar_spec.max_range_m", self.sonar_spec.max_range_m),
            ("sonar_spec.cone_rad", self.sonar_spec.cone_rad),
            ("ir_spec.max_range_m", self.ir_spec.max_range_m),
            (
                "limits.max_translate_m_per_s",
                self.limits.max_translate_m_per_s,
            ),
            (
                "limits.max_rotate_rad_per_s",
                self.limits.max_rotate_rad_per_s,
            ),
            (
                "limits.max_translate_accel_m_per_s2",
                self.limits.max_translate_accel_m_per_s2,
            ),
            (
                "limits.max_rotate_accel_rad_per_s2",
                self.limits.max_rotate_accel_rad_per_s2,
            ),
        ];
        for (field, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(ProfileError::NotPositive {
                    profile: self.name.clone(),
                    field,
                    value,
                });
            }
        }
        if self.sonar_spec.min_range_m >= self.sonar_spec.max_range_m {
            return Err(ProfileError::EmptyRange {
                profile: self.name.clone(),
                min_m: self.sonar_spec.min_range_m,
                max_m: self.sonar_spec.max_range_m,
            });
        }
        Ok(())
    }
}

impl Default for RobotProfile {
    fn default() -> Self {
        Self::magellan_pro()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn magellan_pro_matches_the_spec_table() {
        let profile = RobotProfile::magellan_pro();
        profile.validate().expect("default profile is valid");
        // rflex.md §5.2: Player index 11 faces forward at (200, 0) mm.
        let front = profile.sonar[11];
        assert!(front.heading_rad.abs() < 1e-12);
        assert!((front.x_m - 0.2).abs() < 1e-12 && front.y_m.abs() < 1e-12);
        // Index 0 at 247.5°: (−76.5, −184.8) mm.
        let first = profile.sonar[0];
        assert!((first.x_m + 0.0765).abs() < 1e-4 && (first.y_m + 0.1848).abs() < 1e-4);
        // Index 7 faces left (+90°), index 15 right (−90°).
        assert!((profile.sonar[7].y_m - 0.2).abs() < 1e-12);
        assert!((profile.sonar[15].y_m + 0.2).abs() < 1e-12);
        // IR 15 faces forward, IR 12 at 67.5° (§5.3's reordered second bank).
        assert!(profile.ir[15].heading_rad.abs() < 1e-12);
        assert!((profile.ir[12].heading_rad - 67.5_f64.to_radians()).abs() < 1e-12);
    }

    #[test]
    fn validation_names_the_bad_field() {
        let mut profile = RobotProfile::magellan_pro();
        profile.body_radius_m = -1.0;
        let message = profile.validate().unwrap_err().to_string();
        assert!(message.contains("body_radius_m"), "{message}");
    }
}
