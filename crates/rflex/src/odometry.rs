//! Dead reckoning from the controller's two accumulated axis positions (rflex.md §4.4).
//!
//! Positions are 32-bit counters that wrap; steps are taken as wrapping differences, so a
//! wrap between two reports is an ordinary small step. A step too large to be motion is a
//! glitch (§7.9): it is counted and skipped, keeping the old baseline, unless several
//! follow in a row, which means the counters really jumped (a controller reset).

use crate::message::{Axis, MotorReport};
use crate::profile::OdometryConfig;
use mage_robot::{Odometry, Pose2D, Stamp, Velocity2D, normalize_angle};

/// Implausible steps in a row after which the integrator accepts the new counters as its
/// baseline instead of waiting for the old one to come back.
const REBASELINE_AFTER: u32 = 3;

/// Integrates axis reports into a pose in the `odom` frame.
#[derive(Debug, Clone)]
pub struct OdometryIntegrator {
    config: OdometryConfig,
    /// The latest (position, velocity) of each axis since the last reset.
    latest: [Option<(i32, i32)>; 2],
    /// Which axes have reported since the pose was last integrated: a step is taken once
    /// per pair, so one glitch is counted once.
    fresh: [bool; 2],
    /// The positions the pose was last integrated at.
    baseline: Option<[i32; 2]>,
    pose_in_odom: Pose2D,
    distance_travelled_m: f64,
    implausible_jumps: u64,
    implausible_in_a_row: u32,
}

impl OdometryIntegrator {
    #[must_use]
    pub fn new(config: OdometryConfig) -> Self {
        Self {
            config,
            latest: [None; 2],
            fresh: [false; 2],
            baseline: None,
            pose_in_odom: Pose2D::identity(),
            distance_travelled_m: 0.0,
            implausible_jumps: 0,
            implausible_in_a_row: 0,
        }
    }

    /// Forgets the counters (not the pose) after the link was lost: the controller may
    /// have restarted, so both axes must report again before integrating.
    pub fn forget_counters(&mut self) {
        self.latest = [None; 2];
        self.fresh = [false; 2];
        self.baseline = None;
        self.implausible_in_a_row = 0;
    }

    #[must_use]
    pub fn implausible_jumps(&self) -> u64 {
        self.implausible_jumps
    }

    /// Takes one axis report; returns the odometry each time both axes have reported, and
    /// `None` in between or when the step was rejected.
    pub fn update(&mut self, report: &MotorReport, stamp: Stamp) -> Option<Odometry> {
        let slot = match report.axis {
            Axis::Translation => 0,
            Axis::Rotation => 1,
        };
        self.latest[slot] = Some((report.position_raw, report.velocity_raw));
        self.fresh[slot] = true;
        let [
            Some((distance_raw, distance_speed)),
            Some((angle_raw, angle_speed)),
        ] = self.latest
        else {
            return None;
        };
        if self.fresh != [true, true] {
            return None;
        }
        self.fresh = [false; 2];
        let now = [distance_raw, angle_raw];
        let Some(baseline) = self.baseline else {
            self.baseline = Some(now);
            return Some(self.odometry(distance_speed, angle_speed, stamp));
        };
        let step_m =
            f64::from(distance_raw.wrapping_sub(baseline[0])) / self.config.distance_raw_per_m;
        let turn_rad =
            f64::from(angle_raw.wrapping_sub(baseline[1])) / self.config.angle_raw_per_rad;
        if step_m.abs() > self.config.max_step_m || turn_rad.abs() > self.config.max_turn_rad {
            self.implausible_jumps += 1;
            self.implausible_in_a_row += 1;
            if self.implausible_in_a_row >= REBASELINE_AFTER {
                self.baseline = Some(now);
                self.implausible_in_a_row = 0;
            }
            return None;
        }
        self.implausible_in_a_row = 0;
        self.baseline = Some(now);
        // Move along the mean heading of the step: exact for a constant-curvature arc to
        // first order, where the heading at either end would bias the position.
        let mean_heading = self.pose_in_odom.theta_rad + turn_rad / 2.0;
        self.pose_in_odom = Pose2D::new(
            self.pose_in_odom.x_m + step_m * mean_heading.cos(),
            self.pose_in_odom.y_m + step_m * mean_heading.sin(),
            normalize_angle(self.pose_in_odom.theta_rad + turn_rad),
        );
        self.distance_travelled_m += step_m.abs();
        Some(self.odometry(distance_speed, angle_speed, stamp))
    }

    fn odometry(&self, distance_speed_raw: i32, angle_speed_raw: i32, stamp: Stamp) -> Odometry {
        Odometry {
            pose_in_odom: self.pose_in_odom,
            velocity: Velocity2D::new(
                f64::from(distance_speed_raw) / self.config.distance_raw_per_m,
                f64::from(angle_speed_raw) / self.config.angle_raw_per_rad,
            ),
            distance_travelled_m: self.distance_travelled_m,
            stamp,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;
    use std::time::Duration;

    fn config() -> OdometryConfig {
        OdometryConfig {
            distance_raw_per_m: 1000.0,
            angle_raw_per_rad: 1000.0,
            report_period_us: 100_000,
            max_step_m: 2.0,
            max_turn_rad: 1.0,
        }
    }

    fn report(axis: Axis, position_raw: i32) -> MotorReport {
        MotorReport {
            rv: 0,
            timestamp: 0,
            axis,
            position_raw,
            velocity_raw: 0,
            acceleration_raw: 0,
            torque: 0,
        }
    }

    fn feed(integrator: &mut OdometryIntegrator, distance: i32, angle: i32) -> Option<Odometry> {
        integrator.update(&report(Axis::Translation, distance), Duration::ZERO);
        integrator.update(&report(Axis::Rotation, angle), Duration::ZERO)
    }

    #[test]
    fn nothing_is_published_until_both_axes_report() {
        let mut integrator = OdometryIntegrator::new(config());
        assert!(
            integrator
                .update(&report(Axis::Translation, 5), Duration::ZERO)
                .is_none()
        );
        let first = integrator
            .update(&report(Axis::Rotation, 9), Duration::ZERO)
            .unwrap();
        assert_eq!(first.pose_in_odom, Pose2D::identity());
    }

    #[test]
    fn steps_across_the_32_bit_wrap_are_small() {
        let mut integrator = OdometryIntegrator::new(config());
        feed(&mut integrator, i32::MAX - 499, 0);
        let odometry = feed(&mut integrator, i32::MIN + 500, 0).unwrap();
        assert!((odometry.pose_in_odom.x_m - 1.0).abs() < 1e-9);
        assert!((odometry.distance_travelled_m - 1.0).abs() < 1e-9);
        assert_eq!(integrator.implausible_jumps(), 0);
    }

    #[test]
    fn a_quarter_turn_then_forward_moves_along_y() {
        let mut integrator = OdometryIntegrator::new(config());
        feed(&mut integrator, 0, 0);
        for step in 1..=4 {
            feed(
                &mut integrator,
                0,
                (FRAC_PI_2 * 1000.0 * f64::from(step) / 4.0) as i32,
            );
        }
        let odometry = feed(&mut integrator, 1000, 1571).unwrap();
        assert!(odometry.pose_in_odom.x_m.abs() < 1e-3);
        assert!((odometry.pose_in_odom.y_m - 1.0).abs() < 1e-3);
        assert!((odometry.pose_in_odom.theta_rad - FRAC_PI_2).abs() < 1e-3);
    }

    #[test]
    fn a_glitch_is_counted_and_skipped_but_a_lasting_jump_is_accepted() {
        let mut integrator = OdometryIntegrator::new(config());
        feed(&mut integrator, 0, 0);
        assert!(feed(&mut integrator, 50_000, 0).is_none());
        assert_eq!(integrator.implausible_jumps(), 1);
        let back = feed(&mut integrator, 100, 0).unwrap();
        assert!((back.pose_in_odom.x_m - 0.1).abs() < 1e-9);
        // The counters restarted elsewhere: after a few rejections, the new baseline holds.
        for _ in 0..REBASELINE_AFTER {
            feed(&mut integrator, 900_000, 0);
        }
        let moved = feed(&mut integrator, 900_500, 0).unwrap();
        assert!((moved.pose_in_odom.x_m - 0.6).abs() < 1e-9);
        assert_eq!(
            integrator.implausible_jumps(),
            1 + u64::from(REBASELINE_AFTER)
        );
    }
}
