//! Beyond the paper: an extended Kalman filter over the robot's pose (x, y, θ) in the
//! map frame, with the odometry motion model's covariance and a range-bearing
//! measurement of a known ring, gated on the innovation instead of the paper's 1 m.
//!
//! The filter keeps only the covariance: the mean is the blackboard's pose estimate
//! (`map_from_odom ∘ odometry`), which odometry moves between corrections and each
//! accepted update corrects.

use mage_robot::{Pose2D, normalize_angle};
use nalgebra::{Matrix2, Matrix2x3, Matrix3, Matrix3x2, Vector2, Vector3};

/// The filter's noise models and gate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EkfConfig {
    /// The covariance at start: σ of x, y and of θ.
    pub initial_position_sigma_m: f64,
    pub initial_heading_sigma_rad: f64,
    /// Odometry noise as variance per metre travelled (along and across the motion) and
    /// heading variance per metre and per radian turned.
    pub along_m2_per_m: f64,
    pub across_m2_per_m: f64,
    pub heading_rad2_per_m: f64,
    pub heading_rad2_per_rad: f64,
    /// Range noise σ = base + per_m2 · range² (a pixel row spans more floor far away),
    /// bearing noise σ, and the known ring's own position error σ.
    pub range_base_m: f64,
    pub range_per_m2: f64,
    pub bearing_rad: f64,
    pub ring_position_m: f64,
    /// The gate on the innovation's squared Mahalanobis distance (χ² with 2 degrees of
    /// freedom: 9.21 keeps 99 % of true sightings).
    pub gate_mahalanobis2: f64,
}

impl Default for EkfConfig {
    fn default() -> Self {
        Self {
            initial_position_sigma_m: 0.02,
            initial_heading_sigma_rad: 0.01,
            along_m2_per_m: 0.0004,
            across_m2_per_m: 0.0004,
            heading_rad2_per_m: 0.0002,
            heading_rad2_per_rad: 0.0003,
            range_base_m: 0.03,
            range_per_m2: 0.01,
            bearing_rad: 0.02,
            ring_position_m: 0.05,
            gate_mahalanobis2: 9.21,
        }
    }
}

impl EkfConfig {
    /// The range noise σ for a ring seen at `range_m`.
    #[must_use]
    pub fn range_sigma_m(&self, range_m: f64) -> f64 {
        self.range_base_m + self.range_per_m2 * range_m * range_m
    }

    /// The odometry motion model linearized at `before` for the increment `motion` (in
    /// the robot's frame): the Jacobian `F` of the new pose on the old, and the motion's
    /// noise `V Q Vᵀ` in the map frame. A prediction is `P ← F P Fᵀ + V Q Vᵀ`.
    #[must_use]
    pub fn motion_model(&self, before: &Pose2D, motion: &Pose2D) -> (Matrix3<f64>, Matrix3<f64>) {
        let (sin, cos) = before.theta_rad.sin_cos();
        let jacobian = Matrix3::new(
            1.0,
            0.0,
            -sin * motion.x_m - cos * motion.y_m,
            0.0,
            1.0,
            cos * motion.x_m - sin * motion.y_m,
            0.0,
            0.0,
            1.0,
        );
        let travelled = motion.x_m.hypot(motion.y_m);
        let turned = motion.theta_rad.abs();
        let noise_in_robot = Matrix3::from_diagonal(&Vector3::new(
            self.along_m2_per_m * travelled,
            self.across_m2_per_m * travelled,
            self.heading_rad2_per_m * travelled + self.heading_rad2_per_rad * turned,
        ));
        let rotation = Matrix3::new(cos, -sin, 0.0, sin, cos, 0.0, 0.0, 0.0, 1.0);
        (jacobian, rotation * noise_in_robot * rotation.transpose())
    }
}

/// What an update would do, or why it was refused.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EkfUpdate {
    pub corrected: Pose2D,
    /// The innovation's squared Mahalanobis distance.
    pub mahalanobis2: f64,
    pub covariance_after: Matrix3<f64>,
}

/// The pose covariance and its models.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseFilter {
    pub config: EkfConfig,
    /// Covariance of (x, y, θ) in the map frame.
    pub covariance: Matrix3<f64>,
}

impl PoseFilter {
    #[must_use]
    pub fn new(config: EkfConfig) -> Self {
        let position = config.initial_position_sigma_m.powi(2);
        let heading = config.initial_heading_sigma_rad.powi(2);
        Self {
            config,
            covariance: Matrix3::from_diagonal(&Vector3::new(position, position, heading)),
        }
    }

    /// Prediction: the robot, at `before` in the map, moved by `motion` in its own frame
    /// (the odometry's increment). `P ← F P Fᵀ + V Q Vᵀ`.
    pub fn predict(&mut self, before: &Pose2D, motion: &Pose2D) {
        let (jacobian, noise) = self.config.motion_model(before, motion);
        self.covariance = jacobian * self.covariance * jacobian.transpose() + noise;
    }

    /// The measurement noise for a ring seen at `range_m`.
    fn measurement_noise(&self, range_m: f64) -> Matrix2<f64> {
        let config = &self.config;
        let range_sigma = config.range_sigma_m(range_m);
        // The known ring's error shows as range and bearing error.
        let ring_bearing = config.ring_position_m / range_m.max(0.3);
        Matrix2::new(
            range_sigma.powi(2) + config.ring_position_m.powi(2),
            0.0,
            0.0,
            config.bearing_rad.powi(2) + ring_bearing.powi(2),
        )
    }

    /// The update for a ring known at `ring` and seen at `range_m`, `bearing_rad` from
    /// the estimate `estimate`; `None` if the innovation falls outside the gate.
    #[must_use]
    pub fn update(
        &self,
        estimate: &Pose2D,
        ring: (f64, f64),
        range_m: f64,
        bearing_rad: f64,
    ) -> Option<EkfUpdate> {
        let update = self.evaluate(estimate, ring, range_m, bearing_rad)?;
        (update.mahalanobis2 <= self.config.gate_mahalanobis2).then_some(update)
    }

    /// As [`PoseFilter::update`], without the gate (`None` only for a degenerate case:
    /// the estimate on the ring itself).
    #[must_use]
    pub fn evaluate(
        &self,
        estimate: &Pose2D,
        ring: (f64, f64),
        range_m: f64,
        bearing_rad: f64,
    ) -> Option<EkfUpdate> {
        let (dx, dy) = (ring.0 - estimate.x_m, ring.1 - estimate.y_m);
        let q = dx * dx + dy * dy;
        if q < 1e-6 {
            return None;
        }
        let expected_range = q.sqrt();
        let expected_bearing = normalize_angle(dy.atan2(dx) - estimate.theta_rad);
        let innovation = Vector2::new(
            range_m - expected_range,
            normalize_angle(bearing_rad - expected_bearing),
        );
        let jacobian = Matrix2x3::new(
            -dx / expected_range,
            -dy / expected_range,
            0.0,
            dy / q,
            -dx / q,
            -1.0,
        );
        let innovation_covariance =
            jacobian * self.covariance * jacobian.transpose() + self.measurement_noise(range_m);
        let inverse = innovation_covariance.try_inverse()?;
        let mahalanobis2 = (innovation.transpose() * inverse * innovation)[(0, 0)];
        let gain: Matrix3x2<f64> = self.covariance * jacobian.transpose() * inverse;
        let step = gain * innovation;
        // Joseph form: stays symmetric and positive definite with rounding.
        let identity_minus = Matrix3::identity() - gain * jacobian;
        let covariance_after = identity_minus * self.covariance * identity_minus.transpose()
            + gain * self.measurement_noise(range_m) * gain.transpose();
        Some(EkfUpdate {
            corrected: Pose2D::new(
                estimate.x_m + step[0],
                estimate.y_m + step[1],
                estimate.theta_rad + step[2],
            ),
            mahalanobis2,
            covariance_after,
        })
    }

    /// Accepts an update's covariance.
    pub fn accept(&mut self, update: &EkfUpdate) {
        self.covariance = update.covariance_after;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::range_bearing;

    #[test]
    fn prediction_grows_the_covariance_across_the_motion() {
        let mut filter = PoseFilter::new(EkfConfig::default());
        let start = filter.covariance;
        filter.predict(&Pose2D::new(0.0, 0.0, 0.0), &Pose2D::new(1.0, 0.0, 0.0));
        assert!(filter.covariance[(0, 0)] > start[(0, 0)]);
        assert!(filter.covariance[(2, 2)] > start[(2, 2)]);
        // Heading uncertainty moved forward 1 m becomes sideways (y) uncertainty,
        // correlated with θ.
        assert!(filter.covariance[(1, 2)] > 0.0);
        assert!(filter.covariance[(1, 1)] > filter.covariance[(0, 0)]);
    }

    #[test]
    fn a_synthetic_sighting_pulls_the_estimate_toward_the_truth() {
        let truth = Pose2D::new(1.0, 2.0, 0.3);
        let ring = (3.0, 2.5);
        let (range, bearing) = range_bearing(&truth, ring.0, ring.1);
        let mut filter = PoseFilter::new(EkfConfig::default());
        // A lot of travel since the last correction: the estimate is uncertain.
        for _ in 0..30 {
            filter.predict(&truth, &Pose2D::new(1.0, 0.0, 0.1));
        }
        let estimate = Pose2D::new(1.15, 1.9, 0.25);
        let update = filter
            .update(&estimate, ring, range, bearing)
            .expect("inside the gate");
        // Along the line of sight the range fixes the position; the bearing the heading.
        let (range_after, bearing_after) = range_bearing(&update.corrected, ring.0, ring.1);
        assert!(
            (range_after - range).abs()
                < (estimate.distance_to(&Pose2D::new(ring.0, ring.1, 0.0)) - range).abs()
        );
        let (_, bearing_before) = range_bearing(&estimate, ring.0, ring.1);
        assert!(
            normalize_angle(bearing_after - bearing).abs()
                < normalize_angle(bearing_before - bearing).abs()
        );
        assert!(update.mahalanobis2 > 0.0);
        // The covariance shrinks.
        assert!(update.covariance_after.trace() < filter.covariance.trace());
        let mut accepted = filter.clone();
        accepted.accept(&update);
        assert_eq!(accepted.covariance, update.covariance_after);
    }

    #[test]
    fn a_sighting_far_from_the_prediction_is_gated_out() {
        let filter = PoseFilter::new(EkfConfig::default());
        let estimate = Pose2D::new(0.0, 0.0, 0.0);
        // The ring is known 2 m ahead but seen 1 m off to the side at 2.2 m.
        assert!(filter.update(&estimate, (2.0, 0.0), 2.2, 0.45).is_none());
        let ungated = filter.evaluate(&estimate, (2.0, 0.0), 2.2, 0.45).unwrap();
        assert!(ungated.mahalanobis2 > filter.config.gate_mahalanobis2);
        // A sighting that agrees is accepted and barely moves the estimate.
        let agreeing = filter.update(&estimate, (2.0, 0.0), 2.0, 0.0).unwrap();
        assert!(agreeing.corrected.distance_to(&estimate) < 1e-12);
    }
}
