//! The landmark schemas: `lm` turns sightings into corrections of the pose estimate
//! (paper 3.6.1), `droplm` drops rings (paper 3.6.2), and `survey` makes `lm` pan the
//! head to look around.
//!
//! Their products live in the blackboard's [`mage_schema::Products`]: [`KnownRings`]
//! (where the robot believes its rings are), [`LandmarkStats`] (counters and the logs of
//! sightings, corrections and drops) and [`HeadMode`].

use crate::LandmarkConfig;
use crate::correction::{GrowingState, blend, correction_size, minimum_correction};
use crate::detect::{Blob, RingDetector};
use crate::ekf::PoseFilter;
use crate::geometry::RingObservation;
use crate::mode::LocalizeMode;
use mage_robot::{CameraFrame, HeadCommand, Odometry, Pose2D, RingDrop, Stamp};
use mage_schema::{Blackboard, Schema, SchemaContext, names};
use std::collections::VecDeque;
use std::time::Duration;
use tokio::sync::{mpsc, watch};

/// The name of the survey schema in the period table (not yet in `mage_schema::names`).
pub const SURVEY: &str = "survey";

/// A ring the robot dropped, where it believed it dropped it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KnownRing {
    /// The ring's number: its index in [`KnownRings::rings`].
    pub id: usize,
    pub x_m: f64,
    pub y_m: f64,
    pub dropped_at: Stamp,
}

/// The landmark list (paper 3.6.2: "every time a landmark was dropped, the robot stored
/// the location in a landmark list"), in the blackboard's products.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct KnownRings {
    pub rings: Vec<KnownRing>,
}

impl KnownRings {
    /// Adds a ring and returns its id.
    pub fn add(&mut self, x_m: f64, y_m: f64, dropped_at: Stamp) -> usize {
        let id = self.rings.len();
        self.rings.push(KnownRing {
            id,
            x_m,
            y_m,
            dropped_at,
        });
        id
    }

    /// The ring nearest a point, and its distance.
    #[must_use]
    pub fn nearest(&self, x_m: f64, y_m: f64) -> Option<(&KnownRing, f64)> {
        self.rings
            .iter()
            .map(|ring| (ring, (ring.x_m - x_m).hypot(ring.y_m - y_m)))
            .min_by(|a, b| a.1.total_cmp(&b.1))
    }
}

/// What became of a sighting.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SightingOutcome {
    /// Matched a known ring and corrected the estimate.
    Corrected,
    /// Matched a known ring; the mode does not correct (`off`, `truth`).
    Observed,
    /// Matched a ring already used less than a second ago.
    Throttled,
    /// Matched a known ring, but the head was still moving when the frame was taken: its
    /// angles are not the frame's, so it corrects nothing.
    HeadMoving,
    /// No known ring within the guard (or the EKF's gate): taken for a false sighting.
    Rejected,
}

/// One sighting: a frame with a green blob.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SightingRecord {
    /// When the frame was taken.
    pub frame_stamp: Stamp,
    pub pixel_count: usize,
    pub centroid_x_px: f64,
    pub centroid_y_px: f64,
    pub range_m: f64,
    pub bearing_rad: f64,
    /// The pose estimate at the frame's moment, and the ring's perceived position.
    pub estimate: Pose2D,
    pub perceived_x_m: f64,
    pub perceived_y_m: f64,
    /// The nearest known ring and how far the perceived position was from it.
    pub matched_ring: Option<usize>,
    pub match_distance_m: Option<f64>,
    pub outcome: SightingOutcome,
}

/// One correction of the pose estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CorrectionEvent {
    /// When the frame was taken (the correction applies to that moment's pose).
    pub stamp: Stamp,
    pub ring: usize,
    /// How many corrections this ring had given before (0: its first).
    pub ring_use: u32,
    pub old_estimate: Pose2D,
    pub new_estimate: Pose2D,
    pub ring_distance_m: f64,
    /// The gains used; `None` for the EKF, whose gain is a matrix.
    pub position_gain: Option<f64>,
    pub heading_gain: Option<f64>,
    /// Time since the previous correction by any ring (paper figure 27).
    pub since_last_correction: Option<Duration>,
}

impl CorrectionEvent {
    /// The size of the correction: metres moved and the signed heading change.
    #[must_use]
    pub fn size(&self) -> (f64, f64) {
        correction_size(&self.old_estimate, &self.new_estimate)
    }
}

/// One drop request that went out.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DropRecord {
    pub stamp: Stamp,
    pub ring: usize,
    pub estimate: Pose2D,
}

/// The landmark counters and logs, in the blackboard's products.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LandmarkStats {
    pub dropped: u64,
    pub sightings: u64,
    pub accepted: u64,
    pub rejected: u64,
    pub throttled: u64,
    /// Accepted sightings in frames taken while the head moved (no correction).
    pub head_moving: u64,
    pub corrections: u64,
    /// Drop requests the dispenser gave up (an operator who did not confirm in time).
    pub drops_cancelled: u64,
    /// Sums of |position change| and |heading change| over the corrections.
    pub correction_sum_m: f64,
    pub correction_sum_rad: f64,
    pub sighting_log: Vec<SightingRecord>,
    pub correction_log: Vec<CorrectionEvent>,
    pub drop_log: Vec<DropRecord>,
    /// Log entries left out once a log reached its cap.
    pub log_entries_dropped: u64,
    /// Times the consistency monitor found the robot lost, and every episode's start and
    /// end (the end `None` while it lasts).
    pub lost_episodes: u64,
    pub lost_log: Vec<(Stamp, Option<Stamp>)>,
    /// `slam`: sightings with two or more rings inside the gate (no update).
    pub ambiguous: u64,
}

impl LandmarkStats {
    #[must_use]
    pub fn mean_correction_m(&self) -> f64 {
        if self.corrections == 0 {
            0.0
        } else {
            self.correction_sum_m / self.corrections as f64
        }
    }

    #[must_use]
    pub fn mean_correction_rad(&self) -> f64 {
        if self.corrections == 0 {
            0.0
        } else {
            self.correction_sum_rad / self.corrections as f64
        }
    }
}

/// A 3 × 3 covariance as rows.
fn rows_of(covariance: &nalgebra::Matrix3<f64>) -> [[f64; 3]; 3] {
    std::array::from_fn(|row| std::array::from_fn(|column| covariance[(row, column)]))
}

/// Adds `slam`'s steps to the rings' means in [`KnownRings`].
fn move_rings(blackboard: &mut Blackboard, steps: &[(usize, f64, f64)]) {
    let Some(known) = blackboard.products.get_mut::<KnownRings>() else {
        return;
    };
    for &(id, dx, dy) in steps {
        if let Some(ring) = known.rings.get_mut(id) {
            ring.x_m += dx;
            ring.y_m += dy;
        }
    }
}

fn push_capped<T>(log: &mut Vec<T>, entry: T, cap: usize, dropped: &mut u64) {
    if log.len() < cap {
        log.push(entry);
    } else {
        *dropped += 1;
    }
}

/// Runs `change` on the blackboard's [`LandmarkStats`], creating them if absent. (Taken
/// out and put back: moving the struct moves no log entries.)
fn with_stats<T>(blackboard: &mut Blackboard, change: impl FnOnce(&mut LandmarkStats) -> T) -> T {
    let mut stats = blackboard
        .products
        .remove::<LandmarkStats>()
        .unwrap_or_default();
    let result = change(&mut stats);
    blackboard.products.insert(stats);
    result
}

/// What the head should do, in the blackboard's products (absent means `Ahead`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum HeadMode {
    /// Look ahead at the floor, at the configured tilt.
    #[default]
    Ahead,
    /// Pan from side to side, dwelling at each stop, to look for rings.
    Survey,
}

/// The `lm` schema: each run, the newest camera frame's largest green blob becomes a
/// sighting; matched to the nearest known ring within the guard (or the EKF's gate),
/// and at most once a second per ring, it corrects `blackboard.map_from_odom` by the
/// [`LocalizeMode`]'s gain.
///
/// The pose a frame was taken from is the estimate at the frame's stamp: the schema keeps
/// the odometry readings it has seen and interpolates between them.
///
/// With a head sender ([`LandmarkSchema::with_head`]) it also points the head: ahead and
/// down at `look_tilt_rad`, or sweeping through `survey_pans_rad` while the blackboard's
/// [`HeadMode`] is `Survey`.
#[derive(Debug)]
pub struct LandmarkSchema {
    config: LandmarkConfig,
    mode: LocalizeMode,
    detector: RingDetector,
    head: Option<watch::Sender<Option<HeadCommand>>>,
    last_head_target: Option<(f64, f64, f64)>,
    survey_index: usize,
    survey_arrived_at: Option<Stamp>,
    last_frame: Option<Stamp>,
    odometry_history: VecDeque<Odometry>,
    previous_odometry: Option<Odometry>,
    ring_last_used: Vec<Option<Stamp>>,
    ring_uses: Vec<u32>,
    last_correction_at: Option<Stamp>,
    growing: GrowingState,
    filter: PoseFilter,
    slam: crate::RingSlam,
    consistency: crate::ConsistencyMonitor,
}

impl LandmarkSchema {
    #[must_use]
    pub fn new(config: LandmarkConfig, mode: LocalizeMode) -> Self {
        Self {
            detector: RingDetector::new(config.threshold, config.min_blob_pixels),
            growing: config.growing.initial(),
            filter: PoseFilter::new(config.ekf),
            slam: crate::RingSlam::new(config.ekf, config.drop_scatter_m),
            consistency: crate::ConsistencyMonitor::new(config.consistency),
            config,
            mode,
            head: None,
            last_head_target: None,
            survey_index: 0,
            survey_arrived_at: None,
            last_frame: None,
            odometry_history: VecDeque::new(),
            previous_odometry: None,
            ring_last_used: Vec::new(),
            ring_uses: Vec::new(),
            last_correction_at: None,
        }
    }

    /// Lets the schema command the camera head through `head` (the `commands` channel
    /// of the head driver's [`mage_robot::HeadLink`]).
    #[must_use]
    pub fn with_head(mut self, head: watch::Sender<Option<HeadCommand>>) -> Self {
        self.head = Some(head);
        self
    }

    #[must_use]
    pub fn mode(&self) -> LocalizeMode {
        self.mode
    }

    /// The EKF's covariance (meaningful in `ekf` mode).
    #[must_use]
    pub fn filter(&self) -> &PoseFilter {
        &self.filter
    }

    fn remember_odometry(&mut self, odometry: Odometry, blackboard: &Blackboard) {
        if self
            .odometry_history
            .back()
            .is_some_and(|last| last.stamp >= odometry.stamp)
        {
            return;
        }
        if let Some(previous) = self.previous_odometry {
            let motion = previous.pose_in_odom.relative(&odometry.pose_in_odom);
            let before = blackboard.map_from_odom.compose(&previous.pose_in_odom);
            match self.mode {
                LocalizeMode::Ekf => self.filter.predict(&before, &motion),
                LocalizeMode::Slam => self.slam.predict(&before, &motion),
                _ => {}
            }
            self.growing = self.config.growing.grow(
                self.growing,
                odometry.distance_travelled_m - previous.distance_travelled_m,
                motion.theta_rad,
            );
        }
        self.previous_odometry = Some(odometry);
        self.odometry_history.push_back(odometry);
        while self.odometry_history.len() > 16 {
            self.odometry_history.pop_front();
        }
    }

    /// The odometry pose at `stamp`: interpolated between the readings seen, or carried
    /// forward by the latest velocity past the newest.
    fn odometry_at(&self, stamp: Stamp) -> Option<Pose2D> {
        let newest = self.odometry_history.back()?;
        if stamp >= newest.stamp {
            let dt = (stamp - newest.stamp).as_secs_f64();
            let turn = newest.velocity.rotate_rad_per_s * dt;
            let travel = newest.velocity.translate_m_per_s * dt;
            return Some(newest.pose_in_odom.compose(&Pose2D::new(
                travel * (turn / 2.0).cos(),
                travel * (turn / 2.0).sin(),
                turn,
            )));
        }
        let later_index = self
            .odometry_history
            .iter()
            .position(|odometry| odometry.stamp >= stamp)?;
        let later = self.odometry_history[later_index];
        if later_index == 0 {
            return Some(later.pose_in_odom);
        }
        let earlier = self.odometry_history[later_index - 1];
        let span = (later.stamp - earlier.stamp).as_secs_f64();
        let fraction = if span > 0.0 {
            (stamp - earlier.stamp).as_secs_f64() / span
        } else {
            1.0
        };
        let (a, b) = (earlier.pose_in_odom, later.pose_in_odom);
        Some(Pose2D::new(
            a.x_m + fraction * (b.x_m - a.x_m),
            a.y_m + fraction * (b.y_m - a.y_m),
            a.theta_rad + fraction * a.heading_difference(&b),
        ))
    }

    fn steer_head(&mut self, context: &SchemaContext<'_>) {
        let Some(head) = &self.head else {
            return;
        };
        let mode = context
            .blackboard
            .products
            .get::<HeadMode>()
            .copied()
            .unwrap_or_default();
        let tilt = self.config.look_tilt_rad;
        let target = match mode {
            HeadMode::Ahead => {
                self.survey_arrived_at = None;
                (0.0, tilt, 1.0)
            }
            HeadMode::Survey if self.config.survey_pans_rad.is_empty() => (0.0, tilt, 1.0),
            HeadMode::Survey => {
                let stops = &self.config.survey_pans_rad;
                let pan = stops[self.survey_index % stops.len()];
                let arrived = context
                    .state
                    .head
                    .is_some_and(|state| !state.moving && (state.pan_rad - pan).abs() < 0.02);
                if arrived {
                    let since = *self.survey_arrived_at.get_or_insert(context.now);
                    if context.now.saturating_sub(since) >= self.config.survey_dwell {
                        self.survey_index = (self.survey_index + 1) % stops.len();
                        self.survey_arrived_at = None;
                    }
                }
                (stops[self.survey_index % stops.len()], tilt, 1.0)
            }
        };
        if self.last_head_target != Some(target) {
            self.last_head_target = Some(target);
            head.send_replace(Some(HeadCommand {
                pan_rad: target.0,
                tilt_rad: target.1,
                zoom_ratio: target.2,
                issued_at: context.now,
            }));
        }
    }

    /// One frame: its sighting, if it has one, and what the consistency monitor makes of
    /// it.
    fn process_frame(&mut self, frame: &CameraFrame, blackboard: &mut Blackboard) {
        let expected = if frame.head.moving {
            Vec::new()
        } else {
            self.expected_rings(frame, blackboard)
        };
        // The paper's modes take the largest blob (the paper assumes one ring in view);
        // `slam` takes every blob, each associated on its own.
        let blobs: Vec<Blob> = if self.mode == LocalizeMode::Slam {
            self.detector.blobs(&frame.image).to_vec()
        } else {
            self.detector.detect(&frame.image).into_iter().collect()
        };
        let mut matched = false;
        for blob in &blobs {
            // Seen where expected: a match to one of the rings in view. A match to another
            // ring within the 1 m gate is luck, not evidence.
            matched |= self
                .sight(frame, blob, blackboard)
                .is_some_and(|(outcome, ring)| {
                    outcome != SightingOutcome::Rejected
                        && ring.is_some_and(|id| expected.contains(&id))
                });
        }
        if expected.is_empty() {
            return;
        }
        let cap = self.config.max_log_entries;
        match self.consistency.observe(frame.stamp, matched) {
            crate::Verdict::Unchanged => {}
            crate::Verdict::Lost => {
                blackboard.lost = true;
                tracing::warn!(
                    at_s = frame.stamp.as_secs_f64(),
                    "lost: the rings the robot expects to see are not where it looks"
                );
                with_stats(blackboard, |stats| {
                    stats.lost_episodes += 1;
                    push_capped(
                        &mut stats.lost_log,
                        (frame.stamp, None),
                        cap,
                        &mut stats.log_entries_dropped,
                    );
                });
            }
            crate::Verdict::Found => {
                blackboard.lost = false;
                tracing::info!(
                    at_s = frame.stamp.as_secs_f64(),
                    "found again: the rings are seen where they are expected"
                );
                with_stats(blackboard, |stats| {
                    if let Some(last) = stats.lost_log.last_mut() {
                        last.1 = Some(frame.stamp);
                    }
                });
            }
        }
    }

    /// The remembered rings that should be well inside `frame`, seen from the estimate of
    /// the frame's moment (none if that is not known yet).
    fn expected_rings(&self, frame: &CameraFrame, blackboard: &Blackboard) -> Vec<usize> {
        let Some(odometry_then) = self.odometry_at(frame.stamp) else {
            return Vec::new();
        };
        let estimate = blackboard.map_from_odom.compose(&odometry_then);
        blackboard
            .products
            .get::<KnownRings>()
            .map(|known| {
                known
                    .rings
                    .iter()
                    .filter(|ring| {
                        self.config.consistency.in_view(
                            &self.config.camera,
                            &estimate,
                            &frame.head,
                            (ring.x_m, ring.y_m),
                        )
                    })
                    .map(|ring| ring.id)
                    .collect()
            })
            .unwrap_or_default()
    }

    /// One green blob of `frame` as a sighting, matched and used as the mode says: what
    /// became of it and the ring it matched. `None` if it cannot be ranged (at or above
    /// the horizon) or the frame's odometry is not known yet.
    fn sight(
        &mut self,
        frame: &CameraFrame,
        blob: &Blob,
        blackboard: &mut Blackboard,
    ) -> Option<(SightingOutcome, Option<usize>)> {
        let observation = self.config.camera.observe(
            blob.centroid_x_px,
            blob.centroid_y_px,
            f64::from(frame.image.width()),
            f64::from(frame.image.height()),
            &frame.head,
        )?;
        let odometry_then = self.odometry_at(frame.stamp)?;
        let estimate = blackboard.map_from_odom.compose(&odometry_then);
        let (perceived_x_m, perceived_y_m) = observation.position_from(&estimate);
        let cap = self.config.max_log_entries;
        let known = blackboard
            .products
            .get::<KnownRings>()
            .cloned()
            .unwrap_or_default();
        let nearest = known
            .nearest(perceived_x_m, perceived_y_m)
            .map(|(ring, distance)| (*ring, distance));
        // The match: the EKF gates on the innovation over every known ring, SLAM too and
        // refuses an ambiguous sighting; the paper's variants take the nearest ring within
        // the guard.
        let mut ekf_update = None;
        let mut slam_update = None;
        let matched = if self.mode == LocalizeMode::Slam {
            let means: Vec<(usize, f64, f64)> = known
                .rings
                .iter()
                .map(|ring| (ring.id, ring.x_m, ring.y_m))
                .collect();
            match self.slam.associate(
                &estimate,
                &means,
                observation.range_m,
                observation.bearing_rad,
            ) {
                crate::Association::Unique(update) => {
                    let ring = known.rings.get(update.ring_id).copied();
                    slam_update = Some(update);
                    ring
                }
                crate::Association::Ambiguous => {
                    with_stats(blackboard, |stats| stats.ambiguous += 1);
                    None
                }
                crate::Association::None => None,
            }
        } else if self.mode == LocalizeMode::Ekf {
            known
                .rings
                .iter()
                .filter_map(|ring| {
                    self.filter
                        .update(
                            &estimate,
                            (ring.x_m, ring.y_m),
                            observation.range_m,
                            observation.bearing_rad,
                        )
                        .map(|update| (*ring, update))
                })
                .min_by(|a, b| a.1.mahalanobis2.total_cmp(&b.1.mahalanobis2))
                .map(|(ring, update)| {
                    ekf_update = Some(update);
                    ring
                })
        } else {
            nearest
                .filter(|(_, distance)| *distance <= self.config.match_radius_m)
                .map(|(ring, _)| ring)
        };
        let outcome = match matched {
            None => SightingOutcome::Rejected,
            Some(ring) => {
                if self.ring_last_used.len() <= ring.id {
                    self.ring_last_used.resize(ring.id + 1, None);
                    self.ring_uses.resize(ring.id + 1, 0);
                }
                let recently = self.ring_last_used[ring.id].is_some_and(|used| {
                    frame.stamp.saturating_sub(used) < self.config.reuse_interval
                });
                if frame.head.moving {
                    SightingOutcome::HeadMoving
                } else if recently {
                    SightingOutcome::Throttled
                } else if !self.mode.corrects() {
                    self.ring_last_used[ring.id] = Some(frame.stamp);
                    SightingOutcome::Observed
                } else {
                    self.ring_last_used[ring.id] = Some(frame.stamp);
                    let (new_estimate, position_gain, heading_gain) = match &slam_update {
                        Some(update) => {
                            self.slam.accept(update);
                            move_rings(blackboard, &update.ring_steps);
                            let (dx, dy, dtheta) = update.pose_step;
                            (
                                Pose2D::new(
                                    estimate.x_m + dx,
                                    estimate.y_m + dy,
                                    mage_robot::normalize_angle(estimate.theta_rad + dtheta),
                                ),
                                None,
                                None,
                            )
                        }
                        None => self.corrected(&estimate, &ring, &observation, ekf_update.as_ref()),
                    };
                    blackboard.map_from_odom = new_estimate.compose(&odometry_then.inverse());
                    let event = CorrectionEvent {
                        stamp: frame.stamp,
                        ring: ring.id,
                        ring_use: self.ring_uses[ring.id],
                        old_estimate: estimate,
                        new_estimate,
                        ring_distance_m: observation.range_m,
                        position_gain,
                        heading_gain,
                        since_last_correction: self
                            .last_correction_at
                            .map(|last| frame.stamp.saturating_sub(last)),
                    };
                    self.ring_uses[ring.id] += 1;
                    self.last_correction_at = Some(frame.stamp);
                    let (moved_m, turned_rad) = event.size();
                    with_stats(blackboard, |stats| {
                        stats.corrections += 1;
                        stats.correction_sum_m += moved_m;
                        stats.correction_sum_rad += turned_rad.abs();
                        push_capped(
                            &mut stats.correction_log,
                            event,
                            cap,
                            &mut stats.log_entries_dropped,
                        );
                    });
                    SightingOutcome::Corrected
                }
            }
        };
        with_stats(blackboard, |stats| {
            stats.sightings += 1;
            match outcome {
                SightingOutcome::Rejected => stats.rejected += 1,
                SightingOutcome::Throttled => {
                    stats.accepted += 1;
                    stats.throttled += 1;
                }
                SightingOutcome::HeadMoving => {
                    stats.accepted += 1;
                    stats.head_moving += 1;
                }
                SightingOutcome::Observed | SightingOutcome::Corrected => stats.accepted += 1,
            }
            let record = SightingRecord {
                frame_stamp: frame.stamp,
                pixel_count: blob.pixel_count,
                centroid_x_px: blob.centroid_x_px,
                centroid_y_px: blob.centroid_y_px,
                range_m: observation.range_m,
                bearing_rad: observation.bearing_rad,
                estimate,
                perceived_x_m,
                perceived_y_m,
                matched_ring: nearest.map(|(ring, _)| ring.id),
                match_distance_m: nearest.map(|(_, distance)| distance),
                outcome,
            };
            push_capped(
                &mut stats.sighting_log,
                record,
                cap,
                &mut stats.log_entries_dropped,
            );
        });
        Some((outcome, matched.map(|ring| ring.id)))
    }

    /// The corrected estimate and the gains used.
    fn corrected(
        &mut self,
        estimate: &Pose2D,
        ring: &KnownRing,
        observation: &RingObservation,
        ekf_update: Option<&crate::ekf::EkfUpdate>,
    ) -> (Pose2D, Option<f64>, Option<f64>) {
        let target = minimum_correction(
            estimate,
            (ring.x_m, ring.y_m),
            observation.range_m,
            observation.bearing_rad,
        );
        let distance = observation.range_m;
        let band = self.config.band;
        let (position_gain, heading_gain) = match self.mode {
            LocalizeMode::Off | LocalizeMode::Truth => (0.0, 0.0),
            LocalizeMode::Jump => (1.0, 1.0),
            LocalizeMode::Constant { position, heading } => (position, heading),
            LocalizeMode::Distance { near, far } => {
                let gain = band.interpolate(distance, near, far);
                (gain, gain)
            }
            LocalizeMode::PerAxis => {
                let gains = self.config.per_axis;
                (
                    band.interpolate(distance, gains.position_near, gains.position_far),
                    band.interpolate(distance, gains.heading_near, gains.heading_far),
                )
            }
            LocalizeMode::Growing => {
                let (position, heading, after) = self.config.growing.gains(self.growing, distance);
                self.growing = after;
                (position, heading)
            }
            LocalizeMode::Ekf => {
                if let Some(update) = ekf_update {
                    self.filter.accept(update);
                    return (update.corrected, None, None);
                }
                (0.0, 0.0)
            }
            // `slam` corrects through its own update, before this is reached.
            LocalizeMode::Slam => (0.0, 0.0),
        };
        (
            blend(estimate, &target, position_gain, heading_gain),
            Some(position_gain),
            Some(heading_gain),
        )
    }
}

impl Schema for LandmarkSchema {
    fn name(&self) -> &'static str {
        names::LANDMARK
    }

    fn run(&mut self, context: &mut SchemaContext<'_>) {
        if let Some(odometry) = context.state.odometry {
            self.remember_odometry(odometry, context.blackboard);
        }
        self.steer_head(context);
        if self.mode == LocalizeMode::Slam {
            let laid = context
                .blackboard
                .products
                .get::<KnownRings>()
                .map_or(0, |known| known.rings.len());
            // Rings enter the state in the order they were laid (their ids), before this
            // run's frame, which may see the newest.
            for id in self.slam.ring_count()..laid {
                self.slam.add_ring(id);
            }
        }
        if let Some(frame) = context.state.camera.as_ref()
            && self.last_frame != Some(frame.stamp)
        {
            self.last_frame = Some(frame.stamp);
            self.process_frame(frame, context.blackboard);
        }
        let covariance = match self.mode {
            LocalizeMode::Ekf => Some(self.filter.covariance),
            LocalizeMode::Slam => Some(self.slam.pose_covariance()),
            _ => None,
        };
        if let Some(covariance) = covariance {
            context.blackboard.pose_covariance = Some(rows_of(&covariance));
        }
    }

    fn start(&mut self, context: &mut SchemaContext<'_>) {
        // A fresh activation must not predict over the time it was off as one step.
        self.previous_odometry = None;
        self.odometry_history.clear();
        self.last_head_target = None;
        with_stats(context.blackboard, |_| ());
    }
}

/// The `droplm` schema: asks the dispenser for a ring when the nearest known ring is
/// more than `spacing_m` (3 m, the paper's) from the pose estimate, one request at a time,
/// and records each ring the dispenser reports laid ([`mage_robot::DispenserReport`]) in
/// [`KnownRings`], at the estimate of the moment it was laid: the odometry pose the
/// dispenser reported, carried into the map by the latest `map_from_odom`. The ring lands
/// under the robot's centre, so that is the estimate's position.
///
/// Rings are recorded from the report whatever asked for them, so a recording replayed
/// with another localization lays the same rings at the same moments.
#[derive(Debug)]
pub struct DropLandmarkSchema {
    dispenser: Option<mpsc::Sender<RingDrop>>,
    spacing_m: f64,
    /// The dispenser's counters as last seen.
    laid_seen: u64,
    cancelled_seen: u64,
    /// When the request not yet laid nor cancelled went out.
    pending_since: Option<Stamp>,
    warned: bool,
    /// Where a recorded run believed each ring it laid lay (see [`Self::with_believed_rings`]).
    believed_rings_m: Option<Vec<(f64, f64)>>,
}

/// A request the dispenser neither laid nor cancelled within this is forgotten (the
/// dispensers all answer sooner; this only keeps a lost answer from stopping the drops).
pub const DROP_REQUEST_TIMEOUT: Duration = Duration::from_secs(120);

impl DropLandmarkSchema {
    /// A schema that asks `dispenser` for rings (`None` where the robot has no
    /// dispenser: it only records the rings a recording's dispenser reports).
    #[must_use]
    pub fn new(dispenser: Option<mpsc::Sender<RingDrop>>, spacing_m: f64) -> Self {
        Self {
            dispenser,
            spacing_m,
            laid_seen: 0,
            cancelled_seen: 0,
            pending_since: None,
            warned: false,
            believed_rings_m: None,
        }
    }

    /// The `k`-th ring laid goes into [`KnownRings`] at `believed_rings_m[k]` instead of at
    /// the estimate of its moment: a replay keeps the recorded run's ring map, so that
    /// localizations compared on one recording correct against the same rings.
    #[must_use]
    pub fn with_believed_rings(mut self, believed_rings_m: Vec<(f64, f64)>) -> Self {
        self.believed_rings_m = Some(believed_rings_m);
        self
    }

    /// Records the rings laid since the last run.
    fn take_laid(&mut self, context: &mut SchemaContext<'_>) {
        let Some(report) = context.state.dispenser else {
            return;
        };
        if report.cancelled > self.cancelled_seen {
            let cancelled = report.cancelled - self.cancelled_seen;
            self.cancelled_seen = report.cancelled;
            self.pending_since = None;
            with_stats(context.blackboard, |stats| {
                stats.drops_cancelled += cancelled;
            });
        }
        if report.laid <= self.laid_seen {
            return;
        }
        let laid = report.laid - self.laid_seen;
        self.laid_seen = report.laid;
        self.pending_since = None;
        let at = report.last_laid.map_or(context.now, |ring| ring.stamp);
        let estimate = report
            .last_laid
            .and_then(|ring| ring.pose_in_odom)
            .map(|pose_in_odom| context.blackboard.map_from_odom.compose(&pose_in_odom))
            .or_else(|| context.blackboard.pose_estimate(context.state));
        let Some(estimate) = estimate else {
            return;
        };
        // Two rings laid between two runs (a replay under other settings) share the
        // last one's pose: the report keeps only the last.
        for _ in 0..laid {
            let known = context
                .blackboard
                .products
                .get_or_insert_with(KnownRings::default);
            let (x_m, y_m) = self
                .believed_rings_m
                .as_ref()
                .and_then(|believed| believed.get(known.rings.len()).copied())
                .unwrap_or((estimate.x_m, estimate.y_m));
            let ring = known.add(x_m, y_m, at);
            with_stats(context.blackboard, |stats| {
                stats.dropped += 1;
                stats.drop_log.push(DropRecord {
                    stamp: at,
                    ring,
                    estimate,
                });
            });
        }
    }
}

impl Schema for DropLandmarkSchema {
    fn name(&self) -> &'static str {
        names::DROP_LANDMARK
    }

    fn run(&mut self, context: &mut SchemaContext<'_>) {
        self.take_laid(context);
        let Some(dispenser) = &self.dispenser else {
            return;
        };
        if let Some(since) = self.pending_since {
            if context.now.saturating_sub(since) < DROP_REQUEST_TIMEOUT {
                return;
            }
            tracing::warn!("the ring dispenser never answered a request; asking again");
            self.pending_since = None;
        }
        let Some(estimate) = context.blackboard.pose_estimate(context.state) else {
            return;
        };
        let far_enough = context
            .blackboard
            .products
            .get::<KnownRings>()
            .and_then(|known| known.nearest(estimate.x_m, estimate.y_m))
            .is_none_or(|(_, distance)| distance > self.spacing_m);
        if !far_enough {
            return;
        }
        let request = RingDrop {
            estimated_in_map: estimate,
            requested_at: context.now,
        };
        match dispenser.try_send(request) {
            Ok(()) => self.pending_since = Some(context.now),
            // The dispenser is busy: try again next period.
            Err(mpsc::error::TrySendError::Full(_)) => {}
            Err(mpsc::error::TrySendError::Closed(_)) => {
                if !self.warned {
                    self.warned = true;
                    tracing::warn!("the ring dispenser is gone; no more rings will be dropped");
                }
            }
        }
    }
}

/// The `survey` schema: while it is on, the head sweeps (it sets [`HeadMode::Survey`]
/// in the blackboard, and [`HeadMode::Ahead`] again when turned off). The planner turns
/// it on, like any schema, through the period table.
#[derive(Debug, Default)]
pub struct SurveySchema;

impl Schema for SurveySchema {
    fn name(&self) -> &'static str {
        SURVEY
    }

    fn run(&mut self, context: &mut SchemaContext<'_>) {
        context.blackboard.products.insert(HeadMode::Survey);
    }

    fn start(&mut self, context: &mut SchemaContext<'_>) {
        context.blackboard.products.insert(HeadMode::Survey);
    }

    fn stop(&mut self, context: &mut SchemaContext<'_>) {
        context.blackboard.products.insert(HeadMode::Ahead);
    }
}
