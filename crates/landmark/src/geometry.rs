//! From a blob's centroid to the ring's place on the floor (paper section 3.9.1,
//! figures 13 and 14).
//!
//! ## Conventions (they differ from the paper's figures; this is what holds here)
//!
//! - **α**, the horizontal angle of the ring off the optical axis, is positive to the
//!   **left** (counter-clockwise, REP-103), so that the ring's bearing from the robot is
//!   `ρ + α` and its direction in the map `θ + ρ + α`, as in the paper's
//!   `ringX = x + cos(α + ρ + θ)·distance`. Image columns grow to the right, so
//!   `α = (τ/2 − x)·φ/τ`.
//! - **β**, the vertical angle off the optical axis, is positive **up** the image
//!   (toward the horizon): `β = (υ/2 − y)·χ/υ`, image rows growing downward.
//! - **δ** is the angle of the optical axis from the **downward vertical**, so a camera
//!   looking straight down has δ = 0 and one looking at the horizon δ = π/2. From the
//!   head's tilt (up positive), `δ = π/2 + tilt`. With these, the paper's
//!   `distance = tan(β + δ)·H` is the ground distance from the point under the lens.
//!   It needs `β + δ < π/2` (the pixel below the horizon).
//! - The paper takes the lens to be straight above the robot's centre. Here it is above
//!   the profile's mount point (`[camera]` `x_m`, `y_m`), which is the centre on the
//!   built-in profiles; ground distances are measured from the point under the pan axis,
//!   and [`RingObservation`] gives the ring's range and bearing from the robot's centre
//!   too. The mount's pan and tilt offsets are added to what the head reports.
//!
//! The paper's formulas treat pixel offsets as proportional to angles and ignore the
//! coupling of α and β through the tilt; [`AngleModel::Pinhole`] inverts an exact
//! pinhole instead, for comparison.

use mage_robot::{CameraMount, HeadState, Pose2D, normalize_angle};
use std::f64::consts::FRAC_PI_2;

/// How pixel offsets become angles: the paper's proportional angles, or an exact pinhole.
pub use mage_robot::CameraAngleModel as AngleModel;

/// Where the camera is on the robot and how its pixels are read: the profile's
/// [`CameraMount`] as the landmark geometry needs it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraGeometry {
    /// H: the lens's height above the floor.
    pub height_m: f64,
    pub angle_model: AngleModel,
    /// The pan axis in `base_link` (the point on the floor under it is where ground
    /// distances are measured from).
    pub mount_x_m: f64,
    pub mount_y_m: f64,
    /// Added to the head's reported pan and tilt: where its zero points on this mount.
    pub pan_offset_rad: f64,
    pub tilt_offset_rad: f64,
}

impl CameraGeometry {
    /// The geometry of a profile's camera.
    #[must_use]
    pub fn from_mount(mount: &CameraMount) -> Self {
        Self {
            height_m: mount.height_m,
            angle_model: mount.angle_model,
            mount_x_m: mount.x_m,
            mount_y_m: mount.y_m,
            pan_offset_rad: mount.pan_offset_rad,
            tilt_offset_rad: mount.tilt_offset_rad,
        }
    }
}

impl Default for CameraGeometry {
    /// A VC-C4 0.45 m up, over the robot's centre ([`CameraMount::vcc4_on_magellan`]).
    fn default() -> Self {
        Self::from_mount(&CameraMount::vcc4_on_magellan())
    }
}

/// A ring as one frame saw it, relative to the robot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RingObservation {
    /// α and β of the centroid (see the module's conventions).
    pub alpha_rad: f64,
    pub beta_rad: f64,
    /// The pan of the optical axis from the robot's heading: the head's pan plus the
    /// mount's offset (ρ).
    pub pan_rad: f64,
    /// The ground distance from the point under the pan axis to the ring.
    pub lens_distance_m: f64,
    /// The pan axis in `base_link`.
    pub mount_x_m: f64,
    pub mount_y_m: f64,
    /// The ring's direction from the robot's centre and heading, counter-clockwise
    /// positive: ρ + α for a camera over the centre.
    pub bearing_rad: f64,
    /// The ground distance from the robot's centre to the ring.
    pub range_m: f64,
}

impl RingObservation {
    /// Where the ring is in the frame `robot` is given in: the paper's
    /// `x + cos(α + ρ + θ)·distance`, from the point under the pan axis.
    #[must_use]
    pub fn position_from(&self, robot: &Pose2D) -> (f64, f64) {
        let (x_m, y_m) = ring_position(robot, self.pan_rad, self.alpha_rad, self.lens_distance_m);
        let (sin, cos) = robot.theta_rad.sin_cos();
        (
            x_m + (cos * self.mount_x_m - sin * self.mount_y_m),
            y_m + (sin * self.mount_x_m + cos * self.mount_y_m),
        )
    }
}

/// The paper's α and β of an image point (pixel coordinates from the top-left corner).
#[must_use]
pub fn paper_angles(
    x_px: f64,
    y_px: f64,
    width_px: f64,
    height_px: f64,
    horizontal_fov_rad: f64,
    vertical_fov_rad: f64,
) -> (f64, f64) {
    (
        (width_px / 2.0 - x_px) * horizontal_fov_rad / width_px,
        (height_px / 2.0 - y_px) * vertical_fov_rad / height_px,
    )
}

/// The paper's ground distance `tan(β + δ)·H`, with δ from the downward vertical;
/// `None` at or above the horizon.
#[must_use]
pub fn ground_distance_m(
    height_m: f64,
    declination_from_vertical_rad: f64,
    beta_rad: f64,
) -> Option<f64> {
    let angle = beta_rad + declination_from_vertical_rad;
    (angle > -FRAC_PI_2 && angle < FRAC_PI_2 - 1e-6).then(|| angle.tan().abs() * height_m)
}

/// The paper's ring position: `x + cos(α + ρ + θ)·distance`, `y + sin(α + ρ + θ)·distance`.
#[must_use]
pub fn ring_position(robot: &Pose2D, pan_rad: f64, alpha_rad: f64, distance_m: f64) -> (f64, f64) {
    let direction = alpha_rad + pan_rad + robot.theta_rad;
    (
        robot.x_m + direction.cos() * distance_m,
        robot.y_m + direction.sin() * distance_m,
    )
}

/// The inverse of [`ring_position`]: range and bearing (from the robot's heading,
/// counter-clockwise positive, in (−π, π]) of a point.
#[must_use]
pub fn range_bearing(robot: &Pose2D, x_m: f64, y_m: f64) -> (f64, f64) {
    let (dx, dy) = (x_m - robot.x_m, y_m - robot.y_m);
    (
        dx.hypot(dy),
        normalize_angle(dy.atan2(dx) - robot.theta_rad),
    )
}

impl CameraGeometry {
    /// The ring seen at pixel (`x_px`, `y_px`) of a `width_px` × `height_px` image taken
    /// with the head at `head`. `None` if that pixel looks at or above the horizon.
    #[must_use]
    pub fn observe(
        &self,
        x_px: f64,
        y_px: f64,
        width_px: f64,
        height_px: f64,
        head: &HeadState,
    ) -> Option<RingObservation> {
        let (alpha_rad, beta_rad) = paper_angles(
            x_px,
            y_px,
            width_px,
            height_px,
            head.horizontal_fov_rad,
            head.vertical_fov_rad,
        );
        let tilt_rad = head.tilt_rad + self.tilt_offset_rad;
        let (alpha_rad, lens_distance_m) = match self.angle_model {
            AngleModel::Paper => {
                let declination = FRAC_PI_2 + tilt_rad;
                (
                    alpha_rad,
                    ground_distance_m(self.height_m, declination, beta_rad)?,
                )
            }
            AngleModel::Pinhole => {
                let nx = (x_px - width_px / 2.0) / (width_px / 2.0);
                let ny = (height_px / 2.0 - y_px) / (height_px / 2.0);
                let side = -nx * (head.horizontal_fov_rad / 2.0).tan();
                let lift = ny * (head.vertical_fov_rad / 2.0).tan();
                let (sin_tilt, cos_tilt) = tilt_rad.sin_cos();
                let forward = cos_tilt - lift * sin_tilt;
                let down = -(sin_tilt + lift * cos_tilt);
                if down <= 1e-9 {
                    return None;
                }
                (
                    side.atan2(forward),
                    self.height_m / down * forward.hypot(side),
                )
            }
        };
        let pan_rad = head.pan_rad + self.pan_offset_rad;
        let over_the_centre = self.mount_x_m == 0.0 && self.mount_y_m == 0.0;
        let (range_m, bearing_rad) = if over_the_centre {
            (lens_distance_m, normalize_angle(pan_rad + alpha_rad))
        } else {
            let (sin, cos) = (pan_rad + alpha_rad).sin_cos();
            range_bearing(
                &Pose2D::identity(),
                self.mount_x_m + cos * lens_distance_m,
                self.mount_y_m + sin * lens_distance_m,
            )
        };
        Some(RingObservation {
            alpha_rad,
            beta_rad,
            pan_rad,
            lens_distance_m,
            mount_x_m: self.mount_x_m,
            mount_y_m: self.mount_y_m,
            bearing_rad,
            range_m,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::f64::consts::PI;

    fn head(pan_rad: f64, tilt_rad: f64) -> HeadState {
        HeadState {
            pan_rad,
            tilt_rad,
            zoom_ratio: 1.0,
            horizontal_fov_rad: 45.0_f64.to_radians(),
            vertical_fov_rad: 34.5_f64.to_radians(),
            moving: false,
            stamp: std::time::Duration::ZERO,
        }
    }

    /// The default camera moved over the robot's centre, where the formulas are simplest.
    fn over_the_centre() -> CameraGeometry {
        CameraGeometry {
            mount_x_m: 0.0,
            mount_y_m: 0.0,
            ..CameraGeometry::default()
        }
    }

    #[test]
    fn the_image_centre_is_on_the_optical_axis() {
        let geometry = over_the_centre();
        let tilt = (-30.0_f64).to_radians();
        let seen = geometry
            .observe(80.0, 60.0, 160.0, 120.0, &head(0.3, tilt))
            .expect("below the horizon");
        assert!(seen.alpha_rad.abs() < 1e-12 && seen.beta_rad.abs() < 1e-12);
        assert!((seen.bearing_rad - 0.3).abs() < 1e-12);
        // 30° below the horizon from 0.45 m: 0.45 / tan 30°.
        assert!((seen.range_m - 0.45 / 30.0_f64.to_radians().tan()).abs() < 1e-9);
    }

    #[test]
    fn left_of_centre_is_counter_clockwise_and_higher_is_farther() {
        let geometry = over_the_centre();
        let head = head(0.0, (-25.0_f64).to_radians());
        let centre = geometry.observe(80.0, 60.0, 160.0, 120.0, &head).unwrap();
        let left = geometry.observe(40.0, 60.0, 160.0, 120.0, &head).unwrap();
        let higher = geometry.observe(80.0, 30.0, 160.0, 120.0, &head).unwrap();
        assert!(left.bearing_rad > 0.0);
        assert!((left.alpha_rad - 45.0_f64.to_radians() / 4.0).abs() < 1e-12);
        assert!(higher.range_m > centre.range_m);
        // The top row of a level camera is above the horizon.
        assert!(
            geometry
                .observe(80.0, 10.0, 160.0, 120.0, &self::head(0.0, 0.0))
                .is_none()
        );
    }

    #[test]
    fn both_models_agree_on_the_axis_and_differ_off_it() {
        let paper = over_the_centre();
        let pinhole = CameraGeometry {
            angle_model: AngleModel::Pinhole,
            ..paper
        };
        let head = head(0.0, (-25.0_f64).to_radians());
        let on_axis = (
            paper.observe(80.0, 60.0, 160.0, 120.0, &head).unwrap(),
            pinhole.observe(80.0, 60.0, 160.0, 120.0, &head).unwrap(),
        );
        assert!((on_axis.0.range_m - on_axis.1.range_m).abs() < 1e-9);
        let corner = (
            paper.observe(10.0, 20.0, 160.0, 120.0, &head).unwrap(),
            pinhole.observe(10.0, 20.0, 160.0, 120.0, &head).unwrap(),
        );
        assert!(
            (corner.0.range_m - corner.1.range_m).abs() > 0.01,
            "{corner:?}"
        );
    }

    #[test]
    fn a_mount_ahead_of_the_centre_ranges_from_the_centre() {
        let over_centre = over_the_centre();
        let ahead = CameraGeometry {
            mount_x_m: 0.2,
            ..over_centre
        };
        let head = head(0.0, (-25.0_f64).to_radians());
        let centre_seen = over_centre
            .observe(80.0, 60.0, 160.0, 120.0, &head)
            .unwrap();
        let ahead_seen = ahead.observe(80.0, 60.0, 160.0, 120.0, &head).unwrap();
        // The same pixel on the axis: 0.2 m farther from the robot's centre.
        assert!((ahead_seen.range_m - centre_seen.range_m - 0.2).abs() < 1e-9);
        assert!(ahead_seen.bearing_rad.abs() < 1e-12);
        let robot = Pose2D::new(1.0, 1.0, std::f64::consts::FRAC_PI_2);
        let (x, y) = ahead_seen.position_from(&robot);
        assert!((x - 1.0).abs() < 1e-9 && (y - 1.0 - ahead_seen.range_m).abs() < 1e-9);
        // Off the axis, range and bearing from the centre point at the same spot.
        let off = ahead.observe(30.0, 40.0, 160.0, 120.0, &head).unwrap();
        let (x, y) = off.position_from(&robot);
        let (range, bearing) = range_bearing(&robot, x, y);
        assert!((range - off.range_m).abs() < 1e-9);
        assert!(normalize_angle(bearing - off.bearing_rad).abs() < 1e-9);
    }

    #[test]
    fn the_mount_offsets_add_to_the_head() {
        let geometry = CameraGeometry {
            pan_offset_rad: 0.1,
            tilt_offset_rad: -0.05,
            ..over_the_centre()
        };
        let seen = geometry
            .observe(
                80.0,
                60.0,
                160.0,
                120.0,
                &head(0.2, (-25.0_f64).to_radians()),
            )
            .unwrap();
        assert!((seen.bearing_rad - 0.3).abs() < 1e-12);
        let depression = (25.0_f64 + 0.05_f64.to_degrees()).to_radians();
        assert!((seen.range_m - 0.45 / depression.tan()).abs() < 1e-9);
    }

    proptest! {
        /// Range and bearing → position → range and bearing.
        #[test]
        fn ring_position_and_range_bearing_invert_each_other(
            x in -20.0..20.0f64, y in -20.0..20.0f64, theta in -PI..PI,
            pan in -1.7..1.7f64, alpha in -0.4..0.4f64, distance in 0.05..6.0f64,
        ) {
            let robot = Pose2D::new(x, y, theta);
            let (ring_x, ring_y) = ring_position(&robot, pan, alpha, distance);
            let (range, bearing) = range_bearing(&robot, ring_x, ring_y);
            prop_assert!((range - distance).abs() < 1e-9);
            prop_assert!(normalize_angle(bearing - pan - alpha).abs() < 1e-9);
        }

        /// The paper's ground distance inverts the depression angle of a floor point.
        #[test]
        fn ground_distance_inverts_the_depression(height in 0.2..1.5f64, distance in 0.1..10.0f64,
                                                  beta in -0.3..0.3f64) {
            let depression = (height / distance).atan();
            // The optical axis is β below that ray: δ from vertical = π/2 − depression − β.
            let declination = FRAC_PI_2 - depression - beta;
            let recovered = ground_distance_m(height, declination, beta).unwrap();
            prop_assert!((recovered - distance).abs() < 1e-6 * distance.max(1.0));
        }
    }
}
