//! Poses and velocities in the plane, in SI units and REP-103 frames.

use nalgebra::{Isometry2, Vector2};
use serde::{Deserialize, Serialize};
use std::f64::consts::{PI, TAU};

/// Wraps an angle into `(-π, π]`.
#[must_use]
pub fn normalize_angle(angle_rad: f64) -> f64 {
    let wrapped = (angle_rad + PI).rem_euclid(TAU) - PI;
    if wrapped <= -PI {
        wrapped + TAU
    } else {
        wrapped
    }
}

/// A pose in the plane: position in metres and heading in radians, counter-clockwise from
/// the frame's x axis. Which frame (`map`, `odom`) is said by the name of the variable
/// holding it, as in `robot_in_map`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose2D {
    pub x_m: f64,
    pub y_m: f64,
    pub theta_rad: f64,
}

impl Pose2D {
    /// A pose; the heading is wrapped into `(-π, π]`.
    #[must_use]
    pub fn new(x_m: f64, y_m: f64, theta_rad: f64) -> Self {
        Self {
            x_m,
            y_m,
            theta_rad: normalize_angle(theta_rad),
        }
    }

    /// The origin of a frame.
    #[must_use]
    pub const fn identity() -> Self {
        Self {
            x_m: 0.0,
            y_m: 0.0,
            theta_rad: 0.0,
        }
    }

    #[must_use]
    pub fn to_isometry(&self) -> Isometry2<f64> {
        Isometry2::new(Vector2::new(self.x_m, self.y_m), self.theta_rad)
    }

    #[must_use]
    pub fn from_isometry(isometry: &Isometry2<f64>) -> Self {
        Self::new(
            isometry.translation.x,
            isometry.translation.y,
            isometry.rotation.angle(),
        )
    }

    /// `self ⊕ other`: `other` is expressed in the frame of `self`. With `self` the
    /// robot in the map and `other` a sensor in the robot, the result is the sensor in
    /// the map.
    #[must_use]
    pub fn compose(&self, other: &Pose2D) -> Pose2D {
        let (sin, cos) = self.theta_rad.sin_cos();
        Pose2D::new(
            self.x_m + cos * other.x_m - sin * other.y_m,
            self.y_m + sin * other.x_m + cos * other.y_m,
            self.theta_rad + other.theta_rad,
        )
    }

    /// The inverse transform: `p.compose(&p.inverse())` is the identity.
    #[must_use]
    pub fn inverse(&self) -> Pose2D {
        let (sin, cos) = self.theta_rad.sin_cos();
        Pose2D::new(
            -cos * self.x_m - sin * self.y_m,
            sin * self.x_m - cos * self.y_m,
            -self.theta_rad,
        )
    }

    /// `self⁻¹ ⊕ other`: `other` expressed in the frame of `self`.
    #[must_use]
    pub fn relative(&self, other: &Pose2D) -> Pose2D {
        self.inverse().compose(other)
    }

    /// A point given in this pose's frame, expressed in the parent frame.
    #[must_use]
    pub fn transform_point(&self, x_m: f64, y_m: f64) -> (f64, f64) {
        let (sin, cos) = self.theta_rad.sin_cos();
        (
            self.x_m + cos * x_m - sin * y_m,
            self.y_m + sin * x_m + cos * y_m,
        )
    }

    /// Straight-line distance between the positions of two poses.
    #[must_use]
    pub fn distance_to(&self, other: &Pose2D) -> f64 {
        (self.x_m - other.x_m).hypot(self.y_m - other.y_m)
    }

    /// The smallest signed heading difference `other − self`, in `(-π, π]`.
    #[must_use]
    pub fn heading_difference(&self, other: &Pose2D) -> f64 {
        normalize_angle(other.theta_rad - self.theta_rad)
    }
}

/// A body-frame velocity of a differential-drive base: forward speed and turn rate.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Velocity2D {
    pub translate_m_per_s: f64,
    pub rotate_rad_per_s: f64,
}

impl Velocity2D {
    #[must_use]
    pub const fn new(translate_m_per_s: f64, rotate_rad_per_s: f64) -> Self {
        Self {
            translate_m_per_s,
            rotate_rad_per_s,
        }
    }

    #[must_use]
    pub const fn zero() -> Self {
        Self::new(0.0, 0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn close(a: &Pose2D, b: &Pose2D) -> bool {
        (a.x_m - b.x_m).abs() < 1e-9
            && (a.y_m - b.y_m).abs() < 1e-9
            && normalize_angle(a.theta_rad - b.theta_rad).abs() < 1e-9
    }

    #[test]
    fn normalize_wraps_into_half_open_interval() {
        assert!((normalize_angle(3.0 * PI) - PI).abs() < 1e-12);
        assert!((normalize_angle(-PI) - PI).abs() < 1e-12);
        assert!((normalize_angle(0.5) - 0.5).abs() < 1e-12);
        assert!((normalize_angle(-0.5 - TAU) + 0.5).abs() < 1e-12);
    }

    #[test]
    fn compose_follows_rep103_counter_clockwise() {
        let facing_left = Pose2D::new(0.0, 0.0, PI / 2.0);
        let forward_one = Pose2D::new(1.0, 0.0, 0.0);
        let result = facing_left.compose(&forward_one);
        assert!(close(&result, &Pose2D::new(0.0, 1.0, PI / 2.0)));
    }

    proptest! {
        #[test]
        fn inverse_undoes_compose(x in -50.0..50.0f64, y in -50.0..50.0f64, t in -10.0..10.0f64,
                                  u in -50.0..50.0f64, v in -50.0..50.0f64, s in -10.0..10.0f64) {
            let a = Pose2D::new(x, y, t);
            let b = Pose2D::new(u, v, s);
            prop_assert!(close(&a.compose(&a.inverse()), &Pose2D::identity()));
            prop_assert!(close(&a.relative(&a.compose(&b)), &b));
        }

        #[test]
        fn isometry_round_trip(x in -50.0..50.0f64, y in -50.0..50.0f64, t in -10.0..10.0f64) {
            let a = Pose2D::new(x, y, t);
            prop_assert!(close(&Pose2D::from_isometry(&a.to_isometry()), &a));
        }

        #[test]
        fn normalized_angles_stay_in_range(a in -1000.0..1000.0f64) {
            let n = normalize_angle(a);
            prop_assert!(n > -PI - 1e-12 && n <= PI + 1e-12);
            prop_assert!(((a - n) / TAU - ((a - n) / TAU).round()).abs() < 1e-6);
        }
    }
}
