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
    /// How long the odometry may stay still while the robot is told to move before the
    /// reactive layer calls it a fault (a brake that stays set, a motor off, a wheel
    /// jammed) and stops commanding motion for as long again.
    #[serde(default = "MotionLimits::default_unfollowed_motion_s")]
    pub unfollowed_motion_s: f64,
}

impl MotionLimits {
    /// Long enough for the slowest built-in base to reach a creep from rest and for the
    /// driver's once-a-second brake release to act, short enough that a robot told to
    /// move says so before a user wonders why it does not.
    pub const DEFAULT_UNFOLLOWED_MOTION_S: f64 = 2.0;

    const fn default_unfollowed_motion_s() -> f64 {
        Self::DEFAULT_UNFOLLOWED_MOTION_S
    }
}

/// How the landmark geometry turns a pixel into angles (paper 3.9.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CameraAngleModel {
    /// The paper's equations: angles proportional to pixel offsets, α and β independent.
    #[default]
    Paper,
    /// An exact pinhole camera tilted by the head's tilt.
    Pinhole,
}

/// Where the camera sits on the robot and what its lens sees. The simulator renders with
/// these values and the landmark geometry reads them, so a mount that is not over the
/// robot's centre is modelled on both sides.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraMount {
    /// H: the lens's height above the floor.
    pub height_m: f64,
    /// The pan axis in `base_link` (x forward, y left).
    pub x_m: f64,
    pub y_m: f64,
    /// Where the head's zero pan points, counter-clockwise from the robot's forward, and
    /// how far its zero tilt is tilted up from level: the mount's own error.
    pub pan_offset_rad: f64,
    pub tilt_offset_rad: f64,
    /// The horizontal field of view at the zoom's wide end.
    pub wide_horizontal_fov_rad: f64,
    /// Focal length at the tele end over the wide end (the VC-C4's 16×).
    pub max_zoom_ratio: f64,
    /// Image height over width (4:3 video: 0.75), for the vertical field of view.
    pub aspect_height_over_width: f64,
    pub angle_model: CameraAngleModel,
}

impl CameraMount {
    /// A Canon VC-C4 on top of a Magellan Pro: the lens 0.45 m above the floor, 10 cm
    /// ahead of the centre (in front of the ring dispenser, which drops rings through the
    /// body's middle), 45° wide at the wide end (ARIA's figure), 16× optical zoom
    /// (vcc4.md §3.4).
    #[must_use]
    pub fn vcc4_on_magellan() -> Self {
        Self {
            height_m: 0.45,
            x_m: 0.1,
            y_m: 0.0,
            pan_offset_rad: 0.0,
            tilt_offset_rad: 0.0,
            wide_horizontal_fov_rad: 45.0_f64.to_radians(),
            max_zoom_ratio: 16.0,
            aspect_height_over_width: 0.75,
            angle_model: CameraAngleModel::Paper,
        }
    }

    /// The horizontal field of view at the zoom's tele end.
    #[must_use]
    pub fn tele_horizontal_fov_rad(&self) -> f64 {
        2.0 * ((self.wide_horizontal_fov_rad / 2.0).tan() / self.max_zoom_ratio).atan()
    }

    /// The pan axis's position in the `map` frame for a robot at `robot`.
    #[must_use]
    pub fn position_in(&self, robot: &crate::Pose2D) -> (f64, f64) {
        let (sin, cos) = robot.theta_rad.sin_cos();
        (
            robot.x_m + cos * self.x_m - sin * self.y_m,
            robot.y_m + sin * self.x_m + cos * self.y_m,
        )
    }

    fn validate(&self, profile: &str) -> Result<(), ProfileError> {
        let positive = [
            ("camera.height_m", self.height_m),
            (
                "camera.wide_horizontal_fov_rad",
                self.wide_horizontal_fov_rad,
            ),
            (
                "camera.aspect_height_over_width",
                self.aspect_height_over_width,
            ),
        ];
        for (field, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(ProfileError::NotPositive {
                    profile: profile.to_owned(),
                    field,
                    value,
                });
            }
        }
        let checks = [
            (
                "camera.wide_horizontal_fov_rad",
                self.wide_horizontal_fov_rad,
                self.wide_horizontal_fov_rad < std::f64::consts::PI,
                "must be under 180°",
            ),
            (
                "camera.max_zoom_ratio",
                self.max_zoom_ratio,
                self.max_zoom_ratio.is_finite() && self.max_zoom_ratio >= 1.0,
                "must be at least 1",
            ),
            (
                "camera.x_m",
                self.x_m,
                self.x_m.is_finite() && self.x_m.abs() < 5.0,
                "must be finite and on the robot",
            ),
            (
                "camera.y_m",
                self.y_m,
                self.y_m.is_finite() && self.y_m.abs() < 5.0,
                "must be finite and on the robot",
            ),
            (
                "camera.pan_offset_rad",
                self.pan_offset_rad,
                self.pan_offset_rad.is_finite()
                    && self.pan_offset_rad.abs() <= std::f64::consts::PI,
                "must be within ±180°",
            ),
            (
                "camera.tilt_offset_rad",
                self.tilt_offset_rad,
                self.tilt_offset_rad.is_finite()
                    && self.tilt_offset_rad.abs() < std::f64::consts::FRAC_PI_2,
                "must be within ±90°",
            ),
        ];
        for (field, value, ok, rule) in checks {
            if !ok {
                return Err(ProfileError::Invalid {
                    profile: profile.to_owned(),
                    field,
                    value,
                    rule,
                });
            }
        }
        Ok(())
    }
}

/// The battery voltages the planner acts on (rflex.md §5.5: a 24 V pack, which Player
/// calls empty at 20 V). Each must be below the one before.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BatteryThresholds {
    /// Below this a warning is logged.
    pub warn_v: f64,
    /// Below this the planner inserts a return home.
    pub return_home_v: f64,
    /// Below this the planner stops the robot for good.
    pub stop_v: f64,
}

impl BatteryThresholds {
    /// For the 24 V pack of the Magellan and the B21r.
    #[must_use]
    pub fn for_24_v() -> Self {
        Self {
            warn_v: 22.5,
            return_home_v: 21.5,
            stop_v: 20.5,
        }
    }
}

/// How the controller's on-board joystick reads (rflex.md §3.3, JSTK_GET_STATE): the raw
/// x and y of a [`crate::JoystickReading`] scaled to a deflection, and which way x turns.
///
/// No source documents the stick's range. Player, the only driver that reads it, scales
/// y to translation and x to rotation by per-robot ratios; for the B21r those are 6 and
/// −0.01 (rflex.md §3.3, §7 item 8). \[inferred\] A full scale of 100 raw is what makes
/// those ratios give speeds a B21r can drive (600 translation units, Player's mm/s, and
/// 1 rotation unit, rad/s, at full deflection); check it against a real stick.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct JoystickScale {
    /// The raw reading of either axis at full deflection. \[inferred\] Default 100.
    pub full_scale_raw: f64,
    /// Maps the stick's x axis to counter-clockwise (REP-103) rotation: +1 if pushing
    /// it right (x positive) turns counter-clockwise, −1 if clockwise. Default −1: the
    /// B21r's negative angular ratio turns the robot clockwise for a stick pushed right
    /// (rflex.md §7 item 8).
    pub rotation_sign: f64,
}

impl JoystickScale {
    /// \[inferred\] The stick's full scale, in raw units.
    pub const DEFAULT_FULL_SCALE_RAW: f64 = 100.0;
    /// Stick right turns clockwise (rflex.md §7 item 8, the B21r).
    pub const DEFAULT_ROTATION_SIGN: f64 = -1.0;

    fn validate(&self, profile: &str) -> Result<(), ProfileError> {
        if !(self.full_scale_raw.is_finite() && self.full_scale_raw > 0.0) {
            return Err(ProfileError::NotPositive {
                profile: profile.to_owned(),
                field: "joystick.full_scale_raw",
                value: self.full_scale_raw,
            });
        }
        if self.rotation_sign != 1.0 && self.rotation_sign != -1.0 {
            return Err(ProfileError::Invalid {
                profile: profile.to_owned(),
                field: "joystick.rotation_sign",
                value: self.rotation_sign,
                rule: "must be 1 or -1",
            });
        }
        Ok(())
    }
}

impl Default for JoystickScale {
    fn default() -> Self {
        Self {
            full_scale_raw: Self::DEFAULT_FULL_SCALE_RAW,
            rotation_sign: Self::DEFAULT_ROTATION_SIGN,
        }
    }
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
    /// The camera on its pan-tilt head; `None` for a base without one.
    #[serde(default)]
    pub camera: Option<CameraMount>,
    /// What a low battery makes the planner do; `None`: nothing.
    #[serde(default)]
    pub battery: Option<BatteryThresholds>,
    /// How the controller's on-board joystick reads (a profile recorded before it had
    /// one reads with the defaults).
    #[serde(default)]
    pub joystick: JoystickScale,
}

/// How far a transducer may sit from the hull (the body's radius) and still count as on it.
pub const HULL_TOLERANCE_M: f64 = 0.03;

/// A profile that cannot describe a robot.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProfileError {
    #[error("robot profile `{profile}`: {field} must be positive and finite, got {value}")]
    NotPositive {
        profile: String,
        field: &'static str,
        value: f64,
    },
    #[error("robot profile `{profile}`: {field} {rule}, got {value}")]
    Invalid {
        profile: String,
        field: &'static str,
        value: f64,
        rule: &'static str,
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
            // rflex.md §5.5: no source gives the body's size; the 0.2 m ring the sonars
            // sit on is the best figure for it (a Magellan Pro is about 40 cm across).
            body_radius_m: RING_RADIUS_M,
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
                unfollowed_motion_s: MotionLimits::DEFAULT_UNFOLLOWED_MOTION_S,
            },
            camera: Some(CameraMount::vcc4_on_magellan()),
            battery: Some(BatteryThresholds::for_24_v()),
            joystick: JoystickScale::default(),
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
            (
                "limits.unfollowed_motion_s",
                self.limits.unfollowed_motion_s,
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
        if let Some(camera) = &self.camera {
            camera.validate(&self.name)?;
        }
        if let Some(battery) = &self.battery {
            let ordered = battery.warn_v.is_finite()
                && battery.stop_v.is_finite()
                && battery.warn_v > battery.return_home_v
                && battery.return_home_v > battery.stop_v
                && battery.stop_v > 0.0;
            if !ordered {
                return Err(ProfileError::Invalid {
                    profile: self.name.clone(),
                    field: "battery.return_home_v",
                    value: battery.return_home_v,
                    rule: "must lie below battery.warn_v and above battery.stop_v, which is above 0",
                });
            }
        }
        self.joystick.validate(&self.name)?;
        // The transducers sit on the hull (rflex.md §5.5: the ring's radius is the best
        // figure for the body's): one inside the hull would see the robot's own shell, one
        // far outside would hang in the air.
        for (field, transducers) in [("sonar", &self.sonar), ("ir", &self.ir)] {
            for transducer in transducers.iter() {
                let radius_m = transducer.x_m.hypot(transducer.y_m);
                if (radius_m - self.body_radius_m).abs() > HULL_TOLERANCE_M {
                    return Err(ProfileError::Invalid {
                        profile: self.name.clone(),
                        field,
                        value: radius_m,
                        rule: "transducers must sit on the hull: their ring's radius within 3 cm of body_radius_m",
                    });
                }
            }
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
    fn the_vcc4_zooms_sixteen_times() {
        let mount = CameraMount::vcc4_on_magellan();
        let ratio = (mount.wide_horizontal_fov_rad / 2.0).tan()
            / (mount.tele_horizontal_fov_rad() / 2.0).tan();
        assert!((ratio - 16.0).abs() < 1e-9);
    }

    #[test]
    fn a_mount_ahead_of_the_centre_turns_with_the_robot() {
        let mount = CameraMount {
            x_m: 0.1,
            ..CameraMount::vcc4_on_magellan()
        };
        let (x, y) = mount.position_in(&crate::Pose2D::new(1.0, 2.0, PI / 2.0));
        assert!((x - 1.0).abs() < 1e-12 && (y - 2.1).abs() < 1e-12);
    }

    #[test]
    fn a_bad_camera_field_is_named() {
        let mut profile = RobotProfile::magellan_pro();
        if let Some(camera) = profile.camera.as_mut() {
            camera.max_zoom_ratio = 0.5;
        }
        let message = profile.validate().unwrap_err().to_string();
        assert!(message.contains("camera.max_zoom_ratio"), "{message}");
    }

    #[test]
    fn transducers_off_the_hull_are_refused() {
        let mut profile = RobotProfile::magellan_pro();
        profile.body_radius_m = 0.3;
        let message = profile.validate().unwrap_err().to_string();
        assert!(message.contains("hull"), "{message}");
    }

    #[test]
    fn battery_thresholds_must_fall_in_order() {
        let mut profile = RobotProfile::magellan_pro();
        profile.battery = Some(BatteryThresholds {
            warn_v: 21.0,
            return_home_v: 22.0,
            stop_v: 20.0,
        });
        let message = profile.validate().unwrap_err().to_string();
        assert!(message.contains("battery"), "{message}");
    }

    #[test]
    fn the_joystick_scale_must_be_positive_and_its_sign_one() {
        let defaults = RobotProfile::magellan_pro().joystick;
        assert_eq!(
            (defaults.full_scale_raw, defaults.rotation_sign),
            (100.0, -1.0)
        );
        for full_scale_raw in [0.0, -5.0, f64::NAN, f64::INFINITY] {
            let mut profile = RobotProfile::magellan_pro();
            profile.joystick.full_scale_raw = full_scale_raw;
            let message = profile.validate().unwrap_err().to_string();
            assert!(message.contains("joystick.full_scale_raw"), "{message}");
        }
        for rotation_sign in [0.0, 0.5, -2.0, f64::NAN] {
            let mut profile = RobotProfile::magellan_pro();
            profile.joystick.rotation_sign = rotation_sign;
            let message = profile.validate().unwrap_err().to_string();
            assert!(message.contains("joystick.rotation_sign"), "{message}");
        }
        let mut profile = RobotProfile::magellan_pro();
        profile.joystick = JoystickScale {
            full_scale_raw: 127.0,
            rotation_sign: 1.0,
        };
        profile
            .validate()
            .expect("a stick that turns counter-clockwise is fine");
    }

    #[test]
    fn validation_names_the_bad_field() {
        let mut profile = RobotProfile::magellan_pro();
        profile.body_radius_m = -1.0;
        let message = profile.validate().unwrap_err().to_string();
        assert!(message.contains("body_radius_m"), "{message}");
    }
}
