//! `--localize slam`: the rings as uncertain landmarks, estimated jointly with the pose
//! by an extended Kalman filter over (x, y, θ, x₁, y₁, …, xₙ, yₙ) — EKF-SLAM.
//!
//! Why EKF-SLAM and not a pose graph: the ring map is small (a ring every 3 m: about a
//! hundred on a 100 m floor), an update costs O(n²) on a dense covariance of that size
//! (a 203 × 203 matrix is well under a millisecond), and the filter keeps the shape the
//! paper's Kalman layer has: a mean that is the blackboard's estimate and a covariance
//! next to it. A pose graph would also re-place the past poses (and with them the
//! evidence grid), which this filter does not do.
//!
//! A ring enters the state when the dispenser reports it laid, at the estimate of that
//! moment (the ring lands under the robot's centre), correlated with the pose: its
//! covariance is the pose's position covariance plus the dispenser's scatter. A ring
//! dropped while the estimate drifted is therefore uncertain by as much as the estimate
//! was, and seeing an early, well-known ring again after a loop moves the pose and, through
//! their correlations, every ring laid on the way: the loop closes.
//!
//! Association, for identical rings: every blob of a frame is a sighting (the paper's
//! modes take the largest); every ring's innovation is gated on its Mahalanobis distance
//! (χ² with two degrees of freedom, 9.21: 99 %); a sighting with two or more rings inside
//! the gate is ambiguous and corrects nothing (counted).
//!
//! The means live where the other modes keep them: the pose in `map_from_odom ∘
//! odometry`, the rings in [`crate::KnownRings`]; this filter holds the covariance and
//! hands back the steps to apply to both.

use crate::EkfConfig;
use mage_robot::{Pose2D, normalize_angle};
use nalgebra::{DMatrix, DVector, Matrix2, Matrix3};

/// The filter over the pose and the rings.
#[derive(Debug, Clone, PartialEq)]
pub struct RingSlam {
    config: EkfConfig,
    /// The scatter σ of where a ring lands around the drop point.
    drop_scatter_m: f64,
    /// Covariance of (x, y, θ, then two rows a ring, in the order they were added).
    covariance: DMatrix<f64>,
    /// The [`crate::KnownRing::id`] of each ring in the state, in state order.
    ring_ids: Vec<usize>,
}

/// What a sighting would do to the state.
#[derive(Debug, Clone, PartialEq)]
pub struct SlamUpdate {
    /// The ring it matched.
    pub ring_id: usize,
    pub mahalanobis2: f64,
    /// The step to add to the pose (x, y, θ).
    pub pose_step: (f64, f64, f64),
    /// The step to add to each ring's position, by ring id.
    pub ring_steps: Vec<(usize, f64, f64)>,
    covariance_after: DMatrix<f64>,
}

/// How a sighting was associated with the ring map.
#[derive(Debug, Clone, PartialEq)]
pub enum Association {
    /// Exactly one ring inside the gate.
    Unique(SlamUpdate),
    /// Two or more rings inside the gate: no update.
    Ambiguous,
    /// No ring inside the gate.
    None,
}

impl RingSlam {
    /// A filter with the pose's initial covariance and no ring.
    #[must_use]
    pub fn new(config: EkfConfig, drop_scatter_m: f64) -> Self {
        let position = config.initial_position_sigma_m.powi(2);
        let heading = config.initial_heading_sigma_rad.powi(2);
        let mut covariance = DMatrix::zeros(3, 3);
        covariance[(0, 0)] = position;
        covariance[(1, 1)] = position;
        covariance[(2, 2)] = heading;
        Self {
            config,
            drop_scatter_m,
            covariance,
            ring_ids: Vec::new(),
        }
    }

    /// How many rings are in the state.
    #[must_use]
    pub fn ring_count(&self) -> usize {
        self.ring_ids.len()
    }

    /// The pose's covariance block.
    #[must_use]
    pub fn pose_covariance(&self) -> Matrix3<f64> {
        self.covariance.fixed_view::<3, 3>(0, 0).into_owned()
    }

    /// A ring's position covariance, if it is in the state.
    #[must_use]
    pub fn ring_covariance(&self, ring_id: usize) -> Option<Matrix2<f64>> {
        let slot = self.ring_ids.iter().position(|id| *id == ring_id)?;
        let row = 3 + 2 * slot;
        Some(self.covariance.fixed_view::<2, 2>(row, row).into_owned())
    }

    /// Prediction: the robot at `before` moved by `motion` in its own frame. The pose
    /// block as in [`crate::PoseFilter::predict`]; the rings stay, their correlations with
    /// the pose carried through the motion's Jacobian.
    pub fn predict(&mut self, before: &Pose2D, motion: &Pose2D) {
        let (jacobian, noise) = self.config.motion_model(before, motion);
        let size = self.covariance.nrows();
        let pose = self.covariance.fixed_view::<3, 3>(0, 0).into_owned();
        let pose_after = jacobian * pose * jacobian.transpose() + noise;
        self.covariance
            .fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&pose_after);
        if size > 3 {
            let cross = self.covariance.view((0, 3), (3, size - 3)).into_owned();
            let cross_after = jacobian * cross;
            self.covariance
                .view_mut((0, 3), (3, size - 3))
                .copy_from(&cross_after);
            self.covariance
                .view_mut((3, 0), (size - 3, 3))
                .copy_from(&cross_after.transpose());
        }
    }

    /// Adds ring `ring_id`, laid under the robot's centre at the current estimate.
    pub fn add_ring(&mut self, ring_id: usize) {
        let size = self.covariance.nrows();
        let mut grown = DMatrix::zeros(size + 2, size + 2);
        grown
            .view_mut((0, 0), (size, size))
            .copy_from(&self.covariance);
        // The ring is the pose's (x, y): its rows copy the pose's position rows.
        for column in 0..size {
            for axis in 0..2 {
                let value = self.covariance[(axis, column)];
                grown[(size + axis, column)] = value;
                grown[(column, size + axis)] = value;
            }
        }
        let scatter = self.drop_scatter_m.powi(2);
        for axis in 0..2 {
            for other in 0..2 {
                grown[(size + axis, size + other)] = self.covariance[(axis, other)];
            }
            grown[(size + axis, size + axis)] += scatter;
        }
        self.covariance = grown;
        self.ring_ids.push(ring_id);
    }

    /// Associates a ring seen at `range_m`, `bearing_rad` from `estimate` with the rings
    /// at `rings` (id, x, y: the means, in any order; rings not in the state are skipped).
    #[must_use]
    pub fn associate(
        &self,
        estimate: &Pose2D,
        rings: &[(usize, f64, f64)],
        range_m: f64,
        bearing_rad: f64,
    ) -> Association {
        let mut inside: Vec<SlamUpdate> = rings
            .iter()
            .filter_map(|&(id, x_m, y_m)| {
                let slot = self.ring_ids.iter().position(|known| *known == id)?;
                self.evaluate(estimate, slot, (x_m, y_m), range_m, bearing_rad)
            })
            .filter(|update| update.mahalanobis2 <= self.config.gate_mahalanobis2)
            .collect();
        match inside.len() {
            0 => Association::None,
            1 => Association::Unique(inside.remove(0)),
            _ => Association::Ambiguous,
        }
    }

    /// Accepts an update's covariance (the caller applies its steps to the means).
    pub fn accept(&mut self, update: &SlamUpdate) {
        self.covariance.clone_from(&update.covariance_after);
    }

    fn evaluate(
        &self,
        estimate: &Pose2D,
        slot: usize,
        ring: (f64, f64),
        range_m: f64,
        bearing_rad: f64,
    ) -> Option<SlamUpdate> {
        let (dx, dy) = (ring.0 - estimate.x_m, ring.1 - estimate.y_m);
        let q = dx * dx + dy * dy;
        if q < 1e-6 {
            return None;
        }
        let expected_range = q.sqrt();
        let innovation = nalgebra::Vector2::new(
            range_m - expected_range,
            normalize_angle(bearing_rad - normalize_angle(dy.atan2(dx) - estimate.theta_rad)),
        );
        let size = self.covariance.nrows();
        let column = 3 + 2 * slot;
        let mut jacobian = DMatrix::zeros(2, size);
        jacobian[(0, 0)] = -dx / expected_range;
        jacobian[(0, 1)] = -dy / expected_range;
        jacobian[(1, 0)] = dy / q;
        jacobian[(1, 1)] = -dx / q;
        jacobian[(1, 2)] = -1.0;
        jacobian[(0, column)] = dx / expected_range;
        jacobian[(0, column + 1)] = dy / expected_range;
        jacobian[(1, column)] = -dy / q;
        jacobian[(1, column + 1)] = dx / q;
        let range_sigma = self.config.range_sigma_m(range_m);
        let noise = Matrix2::new(
            range_sigma.powi(2),
            0.0,
            0.0,
            self.config.bearing_rad.powi(2),
        );
        let covariance_times_transpose = &self.covariance * jacobian.transpose();
        let innovation_covariance: Matrix2<f64> =
            (&jacobian * &covariance_times_transpose).fixed_view::<2, 2>(0, 0) + noise;
        let inverse = innovation_covariance.try_inverse()?;
        let mahalanobis2 = (innovation.transpose() * inverse * innovation)[(0, 0)];
        let inverse = DMatrix::from_column_slice(2, 2, inverse.as_slice());
        let gain = &covariance_times_transpose * &inverse;
        let step: DVector<f64> = &gain * DVector::from_column_slice(innovation.as_slice());
        // P − K S Kᵀ, made symmetric against rounding.
        let innovation_covariance =
            DMatrix::from_column_slice(2, 2, innovation_covariance.as_slice());
        let mut covariance_after =
            &self.covariance - &gain * innovation_covariance * gain.transpose();
        let symmetric = (&covariance_after + covariance_after.transpose()) * 0.5;
        covariance_after = symmetric;
        let ring_steps = self
            .ring_ids
            .iter()
            .enumerate()
            .map(|(index, id)| (*id, step[3 + 2 * index], step[4 + 2 * index]))
            .collect();
        Some(SlamUpdate {
            ring_id: self.ring_ids[slot],
            mahalanobis2,
            pose_step: (step[0], step[1], step[2]),
            ring_steps,
            covariance_after,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::range_bearing;

    /// Drives a square loop of side 6 m with odometry that under-reads every turn by
    /// 2 %, dropping a ring 1.5 m along each side, then, back at the first corner,
    /// sees the first ring again.
    #[test]
    fn re_seeing_the_first_ring_closes_the_loop_and_moves_the_other_rings() {
        let config = EkfConfig::default();
        let mut slam = RingSlam::new(config, 0.03);
        let mut truth = Pose2D::identity();
        let mut estimate = Pose2D::identity();
        let mut rings_true = Vec::new();
        let mut rings_believed: Vec<(usize, f64, f64)> = Vec::new();
        let step = Pose2D::new(0.1, 0.0, 0.0);
        let drive = |slam: &mut RingSlam, truth: &mut Pose2D, estimate: &mut Pose2D, steps| {
            for _ in 0..steps {
                slam.predict(estimate, &step);
                *truth = truth.compose(&step);
                *estimate = estimate.compose(&step);
            }
        };
        for side in 0..4 {
            drive(&mut slam, &mut truth, &mut estimate, 15);
            rings_true.push((truth.x_m, truth.y_m));
            rings_believed.push((side, estimate.x_m, estimate.y_m));
            slam.add_ring(side);
            drive(&mut slam, &mut truth, &mut estimate, 45);
            let turn = Pose2D::new(0.0, 0.0, std::f64::consts::FRAC_PI_2);
            let believed_turn = Pose2D::new(0.0, 0.0, std::f64::consts::FRAC_PI_2 * 0.98);
            slam.predict(&estimate, &believed_turn);
            truth = truth.compose(&turn);
            estimate = estimate.compose(&believed_turn);
        }
        let error_before = estimate.distance_to(&truth);
        assert!(error_before > 0.2, "the loop must drift: {error_before}");
        let ring_error = |believed: &[(usize, f64, f64)]| -> f64 {
            believed
                .iter()
                .zip(&rings_true)
                .map(|((_, x, y), (tx, ty))| (x - tx).hypot(y - ty))
                .sum::<f64>()
        };
        let rings_error_before = ring_error(&rings_believed);
        // Back at the first corner, 1.5 m short of ring 0 and facing it.
        let (range, bearing) = range_bearing(&truth, rings_true[0].0, rings_true[0].1);
        let Association::Unique(update) =
            slam.associate(&estimate, &rings_believed, range, bearing)
        else {
            panic!("ring 0 must be found inside the gate");
        };
        assert_eq!(update.ring_id, 0);
        slam.accept(&update);
        estimate = Pose2D::new(
            estimate.x_m + update.pose_step.0,
            estimate.y_m + update.pose_step.1,
            estimate.theta_rad + update.pose_step.2,
        );
        for (id, dx, dy) in &update.ring_steps {
            let ring = &mut rings_believed[*id];
            ring.1 += dx;
            ring.2 += dy;
        }
        let error_after = estimate.distance_to(&truth);
        assert!(
            error_after < 0.5 * error_before,
            "{error_before} -> {error_after}"
        );
        // The early ring was well known; the later ones, laid while drifting, move.
        assert!(ring_error(&rings_believed) < rings_error_before);
        assert!(
            slam.ring_covariance(3).unwrap()[(0, 0)] > slam.ring_covariance(0).unwrap()[(0, 0)],
            "the last ring is less certain than the first"
        );
    }

    /// One robot driving a 4 m square twice with odometry noise drawn from the filter's
    /// own motion model, seeing the ring nearest ahead every 0.5 m with the filter's own
    /// measurement noise: the state's error against its covariance at the end.
    fn final_nees(seed: u64) -> f64 {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let config = EkfConfig::default();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let unit = Normal::new(0.0, 1.0).expect("a unit normal");
        let mut gauss = |sigma: f64| sigma * unit.sample(&mut rng);
        let mut slam = RingSlam::new(config, 0.0);
        let start_sigma = config.initial_position_sigma_m;
        let mut truth = Pose2D::identity();
        let mut estimate = Pose2D::new(
            gauss(start_sigma),
            gauss(start_sigma),
            gauss(config.initial_heading_sigma_rad),
        );
        let mut rings_true: Vec<(f64, f64)> = Vec::new();
        let mut rings_believed: Vec<(usize, f64, f64)> = Vec::new();
        let step_m = 0.1;
        for lap_step in 0..320 {
            let corner = lap_step % 40 == 39;
            let turn = if corner {
                std::f64::consts::FRAC_PI_2
            } else {
                0.0
            };
            let truly = Pose2D::new(step_m, 0.0, turn);
            let measured = Pose2D::new(
                step_m + gauss((config.along_m2_per_m * step_m).sqrt()),
                gauss((config.across_m2_per_m * step_m).sqrt()),
                turn + gauss(
                    (config.heading_rad2_per_m * step_m + config.heading_rad2_per_rad * turn)
                        .sqrt(),
                ),
            );
            slam.predict(&estimate, &measured);
            truth = truth.compose(&truly);
            estimate = estimate.compose(&measured);
            // A ring laid at every corner of the first lap, under the robot.
            if corner && lap_step < 160 {
                let id = rings_true.len();
                rings_true.push((truth.x_m, truth.y_m));
                rings_believed.push((id, estimate.x_m, estimate.y_m));
                slam.add_ring(id);
            }
            if lap_step % 5 != 0 {
                continue;
            }
            for (id, x_m, y_m) in rings_true.iter().enumerate().map(|(id, r)| (id, r.0, r.1)) {
                let (range, bearing) = range_bearing(&truth, x_m, y_m);
                if !(0.5..=3.0).contains(&range) || bearing.abs() > 0.4 {
                    continue;
                }
                let seen_range = range + gauss(config.range_sigma_m(range));
                let seen_bearing = bearing + gauss(config.bearing_rad);
                let only = [rings_believed[id]];
                if let Association::Unique(update) =
                    slam.associate(&estimate, &only, seen_range, seen_bearing)
                {
                    slam.accept(&update);
                    let (dx, dy, dtheta) = update.pose_step;
                    estimate = Pose2D::new(
                        estimate.x_m + dx,
                        estimate.y_m + dy,
                        normalize_angle(estimate.theta_rad + dtheta),
                    );
                    for (ring, dx, dy) in &update.ring_steps {
                        rings_believed[*ring].1 += dx;
                        rings_believed[*ring].2 += dy;
                    }
                }
            }
        }
        let error = nalgebra::Vector3::new(
            truth.x_m - estimate.x_m,
            truth.y_m - estimate.y_m,
            normalize_angle(truth.theta_rad - estimate.theta_rad),
        );
        let inverse = slam.pose_covariance().try_inverse().expect("a covariance");
        (error.transpose() * inverse * error)[(0, 0)]
    }

    #[test]
    fn fed_its_own_noise_the_filter_is_honest() {
        // 50 independent runs: the mean of their final NEES (3 degrees of freedom each)
        // lies in the two-sided 95 % band of χ²(150) / 50 = [2.34, 3.72] (measured 2.88;
        // with the bearing noise three times what the filter assumes, 6.2).
        let runs = 50;
        let mean = (0..runs).map(final_nees).sum::<f64>() / f64::from(runs as u32);
        assert!((2.34..=3.72).contains(&mean), "mean NEES {mean}");
    }

    #[test]
    fn two_rings_inside_the_gate_are_ambiguous() {
        let config = EkfConfig {
            across_m2_per_m: 0.01,
            ..EkfConfig::default()
        };
        let mut slam = RingSlam::new(config, 0.03);
        slam.add_ring(0);
        slam.add_ring(1);
        // A long way round since they were laid: the pose is now uncertain by half a
        // metre across, relative to them.
        slam.predict(&Pose2D::identity(), &Pose2D::new(30.0, 0.0, 0.0));
        let estimate = Pose2D::identity();
        // Two rings 0.4 m apart, both a metre ahead.
        let rings = [(0, 1.0, 0.2), (1, 1.0, -0.2)];
        let association = slam.associate(&estimate, &rings, 1.0, 0.0);
        assert_eq!(association, Association::Ambiguous);
        // Far apart, the sighting is one ring's.
        let rings = [(0, 1.0, 0.0), (1, -4.0, 0.0)];
        assert!(matches!(
            slam.associate(&estimate, &rings, 1.0, 0.0),
            Association::Unique(SlamUpdate { ring_id: 0, .. })
        ));
    }
}
