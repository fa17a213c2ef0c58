//! Knowing it is lost: the landmark schema's consistency monitor.
//!
//! The paper's correction holds while the odometry error stays under the 1 m match gate
//! and "cannot recover from large odometry error". Past that, the rings the robot
//! remembers are no longer where the camera looks for them. The monitor asks, of every
//! frame taken with the head still, whether a remembered ring should be in it, well inside
//! the view and within 3 m ([`ConsistencyConfig::in_view`]), and whether the frame matched
//! a ring; the robot is lost when the rings it expects stop being seen.
//!
//! Rejected sightings alone do not say it: the paper's green cables are rejected however
//! well the robot knows where it is (in the `lab`, a rule on rejections at several places
//! called a robot 5 cm from the truth lost at 24 s), and a robot set down where it never
//! dropped a ring sees no ring at all. What a lost robot always shows is the absence of
//! the rings it believes it is looking at.
//!
//! The rule, with its defaults ([`ConsistencyConfig`]), over the frames of the last 20 s
//! that expected a ring:
//! - **lost** when there are at least 15 and at most 20 % of them matched a ring;
//! - **found** again when at least 5 matched and they are at least 60 %: a hysteresis, so
//!   that a lucky match inside the 1 m gate (a third of the floor lies within 1 m of some
//!   ring laid 3 m apart) does not end an episode.
//!
//! A ring hidden behind a wall or a desk is expected and not seen; the share, the window
//! and the inner part of the view keep those from adding up to an episode in the runs
//! measured.
//!
//! ## Measured (2026-12-25, `mage sim`, 20 simulated minutes, seeds 1–6, `const:0.3,0.1`)
//!
//! - `hicks`: no episode in any seed (rms error 0.18–0.68 m).
//! - `lab`, where the paper's gain fails: episodes in four seeds, beginning when the error
//!   was 0.56, 0.83, 2.43 and 4.28 m; none in the two others (one of them 4.65 m rms:
//!   a heading far off points the camera where no ring is expected).
//! - Kidnapped (`tests/scenarios/kidnap.rs`): noticed in 1 of 9 wandering runs and 3 of
//!   15 runs kidnapped as a survey begins. This is the monitor's limit: right after a
//!   kidnap the robot rarely expects a ring well inside its view, and it soon drops new
//!   rings at its wrong estimate, which it then sees where it expects them. A rule on the
//!   sonar against the evidence grid (echoes through walls the grid is sure of) was
//!   measured and left out: the share of such echoes rose to 0.25–0.35 for a few seconds
//!   after a kidnap in `hicks`, against up to 0.22 in runs that were not kidnapped, and
//!   fell back within the 10 s window as the new echoes rewrote the grid.

use crate::CameraGeometry;
use mage_robot::{HeadState, Pose2D, Stamp, normalize_angle};
use std::collections::VecDeque;
use std::time::Duration;

/// The thresholds of the monitor; the defaults are those of the module's documentation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConsistencyConfig {
    pub window: Duration,
    /// A ring is expected only nearer than this to the point under the lens (the floor
    /// the head looks at is 0.5–3.3 m away), and farther than `nearest_m`.
    pub farthest_m: f64,
    pub nearest_m: f64,
    /// ... and only inside this share of each half field of view.
    pub inner_view: f64,
    pub lost_min_expected: usize,
    pub lost_max_matched_share: f64,
    pub found_min_matched: usize,
    pub found_min_matched_share: f64,
}

impl Default for ConsistencyConfig {
    fn default() -> Self {
        Self {
            window: Duration::from_secs(20),
            farthest_m: 3.0,
            nearest_m: 0.6,
            inner_view: 0.6,
            lost_min_expected: 15,
            lost_max_matched_share: 0.2,
            found_min_matched: 5,
            found_min_matched_share: 0.6,
        }
    }
}

impl ConsistencyConfig {
    /// True if a ring at `ring_m` should be well inside a frame taken from `estimate` with
    /// the head at `head`, by the camera `camera`.
    #[must_use]
    pub fn in_view(
        &self,
        camera: &CameraGeometry,
        estimate: &Pose2D,
        head: &HeadState,
        ring_m: (f64, f64),
    ) -> bool {
        let lens = estimate.compose(&Pose2D::new(camera.mount_x_m, camera.mount_y_m, 0.0));
        let (dx, dy) = (ring_m.0 - lens.x_m, ring_m.1 - lens.y_m);
        let distance_m = dx.hypot(dy);
        if !(self.nearest_m..=self.farthest_m).contains(&distance_m) {
            return false;
        }
        let heading = estimate.theta_rad + head.pan_rad + camera.pan_offset_rad;
        let bearing = normalize_angle(dy.atan2(dx) - heading);
        let depression = camera.height_m.atan2(distance_m);
        let axis_depression = -(head.tilt_rad + camera.tilt_offset_rad);
        bearing.abs() <= self.inner_view * head.horizontal_fov_rad / 2.0
            && (depression - axis_depression).abs() <= self.inner_view * head.vertical_fov_rad / 2.0
    }
}

/// What the monitor concluded after a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Nothing changed.
    Unchanged,
    /// The estimate has just been found inconsistent with the ring map.
    Lost,
    /// The rings are seen where they are expected again.
    Found,
}

/// The frames of the window that expected a ring, and whether they say the robot is lost.
#[derive(Debug, Clone, PartialEq)]
pub struct ConsistencyMonitor {
    config: ConsistencyConfig,
    /// When each frame was taken and whether it matched a ring.
    recent: VecDeque<(Stamp, bool)>,
    lost: bool,
}

impl ConsistencyMonitor {
    #[must_use]
    pub fn new(config: ConsistencyConfig) -> Self {
        Self {
            config,
            recent: VecDeque::new(),
            lost: false,
        }
    }

    /// True between a [`Verdict::Lost`] and the next [`Verdict::Found`].
    #[must_use]
    pub fn is_lost(&self) -> bool {
        self.lost
    }

    /// Enters one frame that expected a ring: `matched` if it matched one.
    pub fn observe(&mut self, stamp: Stamp, matched: bool) -> Verdict {
        self.recent.push_back((stamp, matched));
        while self
            .recent
            .front()
            .is_some_and(|(oldest, _)| stamp.saturating_sub(*oldest) > self.config.window)
        {
            self.recent.pop_front();
        }
        let expected = self.recent.len();
        let matched_count = self.recent.iter().filter(|(_, matched)| *matched).count();
        let share = matched_count as f64 / expected.max(1) as f64;
        if !self.lost
            && expected >= self.config.lost_min_expected
            && share <= self.config.lost_max_matched_share
        {
            self.lost = true;
            return Verdict::Lost;
        }
        if self.lost
            && matched_count >= self.config.found_min_matched
            && share >= self.config.found_min_matched_share
        {
            self.lost = false;
            return Verdict::Found;
        }
        Verdict::Unchanged
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(seconds: f64) -> Stamp {
        Duration::from_secs_f64(seconds)
    }

    #[test]
    fn expected_rings_unseen_are_lost_and_seen_again_found() {
        let mut monitor = ConsistencyMonitor::new(ConsistencyConfig::default());
        let verdicts: Vec<Verdict> = (0..20)
            .map(|k| monitor.observe(at(f64::from(k) * 0.2), false))
            .collect();
        assert_eq!(verdicts[14], Verdict::Lost, "{verdicts:?}");
        assert_eq!(
            verdicts
                .iter()
                .filter(|verdict| **verdict == Verdict::Lost)
                .count(),
            1
        );
        // A lucky match or two does not end it.
        assert_eq!(monitor.observe(at(4.0), true), Verdict::Unchanged);
        assert_eq!(monitor.observe(at(4.2), true), Verdict::Unchanged);
        assert!(monitor.is_lost());
        // Matches for most of a window do.
        let found = (0..100)
            .map(|k| monitor.observe(at(4.4 + f64::from(k) * 0.2), true))
            .position(|verdict| verdict == Verdict::Found);
        assert!(found.is_some());
        assert!(!monitor.is_lost());
    }

    #[test]
    fn a_ring_missed_now_and_then_is_not_lost() {
        let mut monitor = ConsistencyMonitor::new(ConsistencyConfig::default());
        for k in 0..1000 {
            // Two frames in three see the expected ring (a person in the way, a ring at
            // the edge of the view).
            monitor.observe(at(f64::from(k) * 0.2), k % 3 != 0);
            assert!(!monitor.is_lost(), "at frame {k}");
        }
    }

    #[test]
    fn too_few_expectations_say_nothing() {
        let mut monitor = ConsistencyMonitor::new(ConsistencyConfig::default());
        // One expected frame every two seconds: ten in a window.
        for k in 0..100 {
            assert_eq!(
                monitor.observe(at(f64::from(k) * 2.0), false),
                Verdict::Unchanged
            );
        }
    }

    #[test]
    fn a_ring_ahead_on_the_floor_is_in_view_and_one_behind_or_far_is_not() {
        let config = ConsistencyConfig::default();
        let camera = CameraGeometry::default();
        let head = HeadState {
            pan_rad: 0.0,
            tilt_rad: (-25.0_f64).to_radians(),
            zoom_ratio: 1.0,
            horizontal_fov_rad: 45.0_f64.to_radians(),
            vertical_fov_rad: 34.0_f64.to_radians(),
            moving: false,
            stamp: Stamp::ZERO,
        };
        let robot = Pose2D::new(1.0, 1.0, 0.0);
        // The optical axis meets the floor tan(65°)·0.45 = 0.97 m ahead.
        assert!(config.in_view(&camera, &robot, &head, (2.0, 1.0)));
        assert!(
            !config.in_view(&camera, &robot, &head, (0.0, 1.0)),
            "behind"
        );
        assert!(!config.in_view(&camera, &robot, &head, (5.0, 1.0)), "far");
        assert!(
            !config.in_view(&camera, &robot, &head, (2.0, 2.0)),
            "to the side"
        );
        // Panned left, the ring to the side is ahead of the lens.
        let panned = HeadState {
            pan_rad: 45.0_f64.to_radians(),
            ..head
        };
        assert!(config.in_view(&camera, &robot, &panned, (1.7, 1.7)));
    }
}
