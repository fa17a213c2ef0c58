//! # mage-landmark: localization by green rings (paper section 3.9)
//!
//! The robot drops identical green rings about 3 m apart and corrects its odometry each
//! time it sees one again. This crate is that loop's middle-layer half:
//!
//! - **detection** ([`RingDetector`]): threshold for bright green ([`GreenThreshold`]), a
//!   two-pass (run-based) connected-component segmentation, blobs of at least five
//!   pixels, the largest blob's centroid ([`Blob`]);
//! - **ranging** ([`CameraGeometry::observe`]): the paper's α, β from the pixel offsets
//!   and the fields of view, `distance = tan(β + δ)·H`, and the ring's position from the
//!   pose, the pan ρ and α ([`ring_position`]); the sign conventions are in
//!   [`geometry`]'s documentation;
//! - **correction** ([`minimum_correction`], figure 15) and the **gains**
//!   ([`LocalizeMode`], from `--localize`): `off`, `truth`, `jump`, `const:KXY,KTHETA`,
//!   `distance:NEAR..FAR`, `peraxis`, `growing`, and an [`PoseFilter`] EKF (`ekf`);
//! - **the schemas**: [`LandmarkSchema`] (`lm`), [`DropLandmarkSchema`] (`droplm`) and
//!   [`SurveySchema`] (`survey`), which keep [`KnownRings`], [`LandmarkStats`] and the
//!   [`HeadMode`] in the blackboard's products.
//!
//! ## Where it sits
//!
//! ```text
//!  head driver ──CameraFrame, HeadState (RobotState)──▶ lm ──map_from_odom──▶ Blackboard
//!       ▲  ▲                                             │
//!       │  └──────────── HeadCommand (watch) ────────────┘
//!       └──────────────── RingDrop (mpsc) ◀── droplm ──KnownRings──▶ lm
//! ```
//!
//! The schemas never see the truth: the dispenser (the simulator's, or a real one)
//! lays the ring where the robot really is, and `droplm` records where the robot thinks
//! it is. That difference is the landmark map's error, which no correction removes.
//!
//! ## The key decisions
//!
//! - **The estimate at the frame's moment.** A frame is up to a schema period old when
//!   `lm` sees it; the schema keeps the odometry it has seen and interpolates the pose at
//!   the frame's stamp, corrects that pose, and moves `map_from_odom` so that the
//!   correction carries forward with the odometry since.
//! - **The paper's angle formulas by default.** They treat pixel offsets as proportional
//!   to angles; [`AngleModel::Pinhole`] inverts the exact camera, for comparison.
//!
//! ## Measured
//!
//! Ranging on the simulator's frames (160 × 120, H = 0.45 m, tilt −25°, 45° wide;
//! `cargo test -p mage-landmark --test rendered -- --ignored --nocapture`): on the
//! optical axis the paper's equations range within 1.7 % out to 3 m; 14° off the axis
//! they read 3.6–4.9 % short and their bearing is up to 0.041 rad off for near rings
//! (the paper's α ignores how the tilt couples rows and columns), against under 1.1 %
//! and 0.003 rad for [`AngleModel::Pinhole`]. The error in metres grows with distance
//! (figure 16).
//!
//! The closed loop (`tests/closed_loop.rs`: simulated base and head, `lm` and `droplm`
//! under the scheduler, a pilot driving the Hicks hallway back and forth for ten
//! minutes, seeds 1–3; `-- --ignored print_final_errors`): final pose error with `off`
//! 0.7–2.3 m; with every correcting mode 0.01–0.09 m (`const:0.3,0.1` 0.01–0.09,
//! `growing` and `ekf` 0.01–0.04). This easy loop does not reproduce the paper's "0.5/0.5
//! gets lost"; that needs the wandering runs of `mage experiment kalman`.
//!
//! Speed (release, `cargo run --release -p mage-landmark --example figures`, one core of
//! the shared two-core machine under load, ±20 %):
//!
//! | figure | measured | target |
//! |---|---|---|
//! | `landmark.detect_160x120_us` | 11 µs | < 20 µs |
//! | `landmark.detect_640x480_us` | 167 µs | < 300 µs |
//! | simulated camera render, 160 × 120 | 18–25 µs | (5 frames per simulated second) |
//! | simulated camera render, 640 × 480 | 170 µs | |
//!
//! ```
//! use mage_landmark::{LocalizeMode, minimum_correction};
//! use mage_robot::Pose2D;
//! assert_eq!(LocalizeMode::parse("const:0.3,0.1").unwrap(), LocalizeMode::default());
//! // Known ring at (2, 0), seen 1.5 m away straight ahead by a robot that believes it
//! // is at the origin: it is really at (0.5, 0).
//! let corrected = minimum_correction(&Pose2D::identity(), (2.0, 0.0), 1.5, 0.0);
//! assert!((corrected.x_m - 0.5).abs() < 1e-12);
//! ```

pub mod bench;
mod consistency;
mod correction;
mod detect;
mod ekf;
pub mod geometry;
mod mode;
mod schema;
mod slam;

pub use consistency::{ConsistencyConfig, ConsistencyMonitor, Verdict};
pub use correction::{
    DistanceBand, GrowingGain, GrowingState, PerAxisGains, blend, correction_size,
    minimum_correction,
};
pub use detect::{Blob, GreenThreshold, RingDetector};
pub use ekf::{EkfConfig, EkfUpdate, PoseFilter};
pub use geometry::{
    AngleModel, CameraGeometry, RingObservation, ground_distance_m, paper_angles, range_bearing,
    ring_position,
};
pub use mode::{LocalizeMode, LocalizeModeError};
pub use schema::{
    CorrectionEvent, DropLandmarkSchema, DropRecord, HeadMode, KnownRing, KnownRings,
    LandmarkSchema, LandmarkStats, SURVEY, SightingOutcome, SightingRecord, SurveySchema,
};
pub use slam::{Association, RingSlam, SlamUpdate};

use std::time::Duration;

/// Everything the landmark schemas are tuned by, with the paper's values as defaults.
#[derive(Debug, Clone, PartialEq)]
pub struct LandmarkConfig {
    /// H and the angle model. H must match the camera (the simulator's default 0.45 m).
    pub camera: CameraGeometry,
    pub threshold: GreenThreshold,
    /// Blobs smaller than this are specularities. Default 5 (the paper's).
    pub min_blob_pixels: usize,
    /// A sighting farther than this from every known ring is false. Default 1 m.
    pub match_radius_m: f64,
    /// A ring is used at most once per this. Default 1 s.
    pub reuse_interval: Duration,
    /// The distances between which `distance:` and `peraxis` gains vary.
    pub band: DistanceBand,
    pub per_axis: PerAxisGains,
    pub growing: GrowingGain,
    pub ekf: EkfConfig,
    /// The tilt the head looks ahead at. Default −25° (floor from 0.5 to 3.3 m).
    pub look_tilt_rad: f64,
    /// The pans a survey sweeps through, and how long it dwells at each.
    pub survey_pans_rad: Vec<f64>,
    pub survey_dwell: Duration,
    /// The most entries each log of [`LandmarkStats`] keeps. Default 100 000.
    pub max_log_entries: usize,
    /// When the sightings say the robot is lost.
    pub consistency: ConsistencyConfig,
    /// How far from the drop point a ring lands (σ), for `slam`'s ring covariance.
    /// Default 3 cm (the simulator's dispenser scatter).
    pub drop_scatter_m: f64,
}

impl Default for LandmarkConfig {
    fn default() -> Self {
        Self {
            camera: CameraGeometry::default(),
            threshold: GreenThreshold::default(),
            min_blob_pixels: 5,
            match_radius_m: 1.0,
            reuse_interval: Duration::from_secs(1),
            band: DistanceBand::default(),
            per_axis: PerAxisGains::default(),
            growing: GrowingGain::default(),
            ekf: EkfConfig::default(),
            look_tilt_rad: (-25.0_f64).to_radians(),
            survey_pans_rad: [0.0, 45.0, 90.0, 45.0, 0.0, -45.0, -90.0, -45.0]
                .iter()
                .map(|degrees: &f64| degrees.to_radians())
                .collect(),
            survey_dwell: Duration::from_millis(600),
            max_log_entries: 100_000,
            consistency: ConsistencyConfig::default(),
            drop_scatter_m: 0.03,
        }
    }
}
