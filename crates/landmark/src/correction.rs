//! The correction of section 3.9.1 (figure 15) and the gains of section 3.9.2.

use mage_robot::{Pose2D, normalize_angle};

/// The minimum correction (figure 15): the point on the circle of radius `range_m`
/// around the known ring that lies on the line from the robot's estimate to the ring,
/// with the heading that makes the ring appear at `bearing_rad` (from the robot's
/// heading, counter-clockwise positive).
///
/// With the estimate exactly on the ring (no line to speak of), the position is put back
/// along the estimate's own line of sight.
#[must_use]
pub fn minimum_correction(
    estimate: &Pose2D,
    ring: (f64, f64),
    range_m: f64,
    bearing_rad: f64,
) -> Pose2D {
    let (dx, dy) = (estimate.x_m - ring.0, estimate.y_m - ring.1);
    let length = dx.hypot(dy);
    let (unit_x, unit_y) = if length > 1e-9 {
        (dx / length, dy / length)
    } else {
        let look = estimate.theta_rad + bearing_rad;
        (-look.cos(), -look.sin())
    };
    let x_m = ring.0 + range_m * unit_x;
    let y_m = ring.1 + range_m * unit_y;
    let to_ring = (ring.1 - y_m).atan2(ring.0 - x_m);
    Pose2D::new(x_m, y_m, to_ring - bearing_rad)
}

/// Moves `estimate` a fraction of the way to `target`: `x_t = x_{t−1} + K·z`, with
/// `z = target − estimate` (the heading difference the short way round).
#[must_use]
pub fn blend(estimate: &Pose2D, target: &Pose2D, position_gain: f64, heading_gain: f64) -> Pose2D {
    Pose2D::new(
        estimate.x_m + position_gain * (target.x_m - estimate.x_m),
        estimate.y_m + position_gain * (target.y_m - estimate.y_m),
        estimate.theta_rad + heading_gain * estimate.heading_difference(target),
    )
}

/// A gain that varies linearly with the ring's distance between two distances, and is
/// held at its end values beyond them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DistanceBand {
    /// The nearest and farthest distances at which rings are seen (the camera's floor
    /// coverage: about 0.5 to 3.3 m with the default head).
    pub near_m: f64,
    pub far_m: f64,
}

impl Default for DistanceBand {
    fn default() -> Self {
        Self {
            near_m: 0.5,
            far_m: 3.3,
        }
    }
}

impl DistanceBand {
    /// `at_near` at `near_m` and nearer, `at_far` at `far_m` and farther, linear between.
    #[must_use]
    pub fn interpolate(&self, distance_m: f64, at_near: f64, at_far: f64) -> f64 {
        let span = self.far_m - self.near_m;
        let fraction = if span > 1e-9 {
            ((distance_m - self.near_m) / span).clamp(0.0, 1.0)
        } else {
            0.0
        };
        at_near + (at_far - at_near) * fraction
    }
}

/// The paper's untested proposal: K for x, y falling with distance (near rings place the
/// robot better), K for θ rising with it (far rings orient it better).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PerAxisGains {
    pub position_near: f64,
    pub position_far: f64,
    pub heading_near: f64,
    pub heading_far: f64,
}

impl Default for PerAxisGains {
    fn default() -> Self {
        Self {
            position_near: 0.4,
            position_far: 0.1,
            // The paper saw heading gains past 0.2 over-correct.
            heading_near: 0.05,
            heading_far: 0.2,
        }
    }
}

/// The "more true to the Kalman filter" variant: the odometry's variance P grows with the
/// distance and turn travelled since the last correction, K = P / (P + R), and a
/// correction shrinks P by (1 − K).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GrowingGain {
    /// P at start and its floor.
    pub initial_position_m2: f64,
    pub initial_heading_rad2: f64,
    /// Growth of P per metre travelled and per radian turned.
    pub position_m2_per_m: f64,
    pub heading_rad2_per_m: f64,
    pub heading_rad2_per_rad: f64,
    /// R, the sensor's variance: `(base + per_m · distance)²` for position, and for the
    /// heading a fixed part plus the position's error seen across the distance.
    pub sensor_position_base_m: f64,
    pub sensor_position_per_m: f64,
    pub sensor_heading_rad: f64,
}

impl Default for GrowingGain {
    fn default() -> Self {
        Self {
            initial_position_m2: 0.0004,
            initial_heading_rad2: 0.0001,
            position_m2_per_m: 0.0004,
            heading_rad2_per_m: 0.0002,
            heading_rad2_per_rad: 0.0003,
            sensor_position_base_m: 0.03,
            sensor_position_per_m: 0.03,
            sensor_heading_rad: 0.02,
        }
    }
}

/// The accumulated odometry variance of [`GrowingGain`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GrowingState {
    pub position_m2: f64,
    pub heading_rad2: f64,
}

impl GrowingGain {
    #[must_use]
    pub fn initial(&self) -> GrowingState {
        GrowingState {
            position_m2: self.initial_position_m2,
            heading_rad2: self.initial_heading_rad2,
        }
    }

    /// P after travelling `travelled_m` and turning `turned_rad` more.
    #[must_use]
    pub fn grow(&self, state: GrowingState, travelled_m: f64, turned_rad: f64) -> GrowingState {
        GrowingState {
            position_m2: state.position_m2 + self.position_m2_per_m * travelled_m.abs(),
            heading_rad2: state.heading_rad2
                + self.heading_rad2_per_m * travelled_m.abs()
                + self.heading_rad2_per_rad * turned_rad.abs(),
        }
    }

    /// The gains K = P / (P + R) for a ring at `distance_m`, and P after the correction.
    #[must_use]
    pub fn gains(&self, state: GrowingState, distance_m: f64) -> (f64, f64, GrowingState) {
        let sensor_position = self.sensor_position_base_m + self.sensor_position_per_m * distance_m;
        let sensor_position_m2 = sensor_position.powi(2);
        let sensor_heading_rad2 =
            self.sensor_heading_rad.powi(2) + sensor_position_m2 / distance_m.max(0.3).powi(2);
        let position_gain = state.position_m2 / (state.position_m2 + sensor_position_m2);
        let heading_gain = state.heading_rad2 / (state.heading_rad2 + sensor_heading_rad2);
        let after = GrowingState {
            position_m2: ((1.0 - position_gain) * state.position_m2).max(self.initial_position_m2),
            heading_rad2: ((1.0 - heading_gain) * state.heading_rad2)
                .max(self.initial_heading_rad2),
        };
        (position_gain, heading_gain, after)
    }
}

/// The heading change from `old` to `new`, and the position change.
#[must_use]
pub fn correction_size(old: &Pose2D, new: &Pose2D) -> (f64, f64) {
    (
        old.distance_to(new),
        normalize_angle(new.theta_rad - old.theta_rad),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::range_bearing;
    use std::f64::consts::{FRAC_PI_2, PI};

    #[test]
    fn the_minimum_correction_moves_along_the_line_to_the_ring() {
        // The robot thinks it is at (0, 0) facing +x; the ring is known at (2, 0) and
        // was seen 1.5 m away, 10° to the left.
        let estimate = Pose2D::new(0.0, 0.0, 0.0);
        let bearing = 10.0_f64.to_radians();
        let corrected = minimum_correction(&estimate, (2.0, 0.0), 1.5, bearing);
        assert!((corrected.x_m - 0.5).abs() < 1e-12 && corrected.y_m.abs() < 1e-12);
        // The ring is straight ahead of the new position's line, so the robot must be
        // turned 10° clockwise for the ring to appear 10° to its left.
        assert!(
            (corrected.theta_rad + bearing).abs() < 1e-12,
            "{corrected:?}"
        );
        let (range, seen_bearing) = range_bearing(&corrected, 2.0, 0.0);
        assert!((range - 1.5).abs() < 1e-12 && (seen_bearing - bearing).abs() < 1e-12);
    }

    #[test]
    fn the_correction_lands_on_the_circle_from_any_side() {
        let estimate = Pose2D::new(3.0, 4.0, 2.0);
        let ring = (1.0, 1.0);
        let corrected = minimum_correction(&estimate, ring, 2.0, -0.4);
        // On the circle, on the segment from the ring toward the estimate.
        assert!(((corrected.x_m - 1.0).hypot(corrected.y_m - 1.0) - 2.0).abs() < 1e-12);
        let along = ((corrected.x_m - 1.0) * 2.0 + (corrected.y_m - 1.0) * 3.0) / 13.0_f64.sqrt();
        assert!((along - 2.0).abs() < 1e-12);
        let (_, bearing) = range_bearing(&corrected, ring.0, ring.1);
        assert!((bearing + 0.4).abs() < 1e-12);
        // An estimate sitting on the ring is pushed back along its line of sight.
        let on_ring = minimum_correction(&Pose2D::new(1.0, 1.0, FRAC_PI_2), ring, 1.0, 0.0);
        assert!((on_ring.x_m - 1.0).abs() < 1e-12 && (on_ring.y_m - 0.0).abs() < 1e-12);
        assert!((on_ring.theta_rad - FRAC_PI_2).abs() < 1e-12);
    }

    #[test]
    fn blending_moves_a_fraction_the_short_way_round() {
        let estimate = Pose2D::new(0.0, 0.0, PI - 0.1);
        let target = Pose2D::new(1.0, -2.0, -PI + 0.1);
        let halfway = blend(&estimate, &target, 0.3, 0.5);
        assert!((halfway.x_m - 0.3).abs() < 1e-12 && (halfway.y_m + 0.6).abs() < 1e-12);
        assert!((halfway.theta_rad - PI).abs() < 1e-12, "{halfway:?}");
        let jumped = blend(&estimate, &target, 1.0, 1.0);
        assert!(jumped.distance_to(&target) < 1e-12);
        assert!(jumped.heading_difference(&target).abs() < 1e-12);
    }

    #[test]
    fn distance_bands_interpolate_and_hold_their_ends() {
        let band = DistanceBand {
            near_m: 1.0,
            far_m: 3.0,
        };
        assert!((band.interpolate(0.2, 0.3, 0.7) - 0.3).abs() < 1e-12);
        assert!((band.interpolate(2.0, 0.3, 0.7) - 0.5).abs() < 1e-12);
        assert!((band.interpolate(9.0, 0.4, 0.1) - 0.1).abs() < 1e-12);
    }

    #[test]
    fn growing_gain_rises_with_travel_and_falls_after_a_correction() {
        let model = GrowingGain::default();
        let fresh = model.initial();
        let (k_fresh, _, _) = model.gains(fresh, 1.0);
        let travelled = model.grow(fresh, 20.0, 3.0);
        assert!(travelled.position_m2 > fresh.position_m2);
        let (k_travelled, k_heading, after) = model.gains(travelled, 1.0);
        assert!(k_travelled > k_fresh);
        // K = P / (P + R) with R = (0.03 + 0.03)² at 1 m.
        let expected = travelled.position_m2 / (travelled.position_m2 + 0.06_f64.powi(2));
        assert!((k_travelled - expected).abs() < 1e-12);
        assert!(k_heading > 0.0 && k_heading < 1.0);
        assert!(after.position_m2 < travelled.position_m2);
        assert!((after.position_m2 - (1.0 - k_travelled) * travelled.position_m2).abs() < 1e-12);
        // A farther ring is trusted less.
        let (k_far, _, _) = model.gains(travelled, 3.0);
        assert!(k_far < k_travelled);
    }
}
