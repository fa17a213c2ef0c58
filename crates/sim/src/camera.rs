//! The simulated camera head: a pan-tilt-zoom head with the Canon VC-C4's ranges and
//! speeds, a pinhole camera on it rendering cheap RGB frames of the floor, the walls and
//! the green rings, and the ring dispenser.
//!
//! ## The camera model
//!
//! The lens sits `height_m` above the floor, above the mount point (the profile's). The head
//! turns it by pan ρ (counter-clockwise positive, REP-103) and tilt (up positive; the
//! paper's declination δ is the angle below the horizon, `δ = −tilt`). A pixel (column
//! `c`, row `r`, row 0 at the top) looks along
//!
//! ```text
//!   ray = forward − nx·tan(φ/2)·left + ny·tan(χ/2)·up,
//!   nx = (c + ½ − τ/2)/(τ/2) (right positive),   ny = (υ/2 − r − ½)/(υ/2) (up positive),
//! ```
//!
//! with φ, χ the horizontal and vertical fields of view (from the zoom ratio), τ × υ the
//! image size, and forward/left/up the camera's axes after pan and tilt. This is an exact
//! pinhole: the paper's linear angle formulas are an approximation of it, which the
//! landmark crate uses and measures.
//!
//! ## Rendering cheaply
//!
//! A frame is rendered every `frame_period` (5 Hz by default), so it must cost tens of
//! microseconds. Per image column, one ray cast gives the distance to the wall along the
//! column's central direction; each row's floor distance is a closed form, so the
//! floor/wall boundary of a column is a short scan. Pixels get their base colour from a
//! per-row (floor) or per-column (wall) table, plus noise from a counter-based hash of
//! (seed, frame, row): the same seed renders the same frames, bit for bit, with no
//! generator state to carry. Rings and distractors are drawn by back-projecting only the
//! pixels of their bounding boxes onto the floor, and only where the column sees floor
//! (not wall) at that row, which hides them behind walls.

use crate::actors::Obstacles;
use crate::simulation::GroundTruth;
use crate::world::World;
use image::RgbImage;
use mage_robot::{
    CameraFrame, CameraMount, DispenserLink, DriverError, HeadCommand, HeadDriver, HeadLink,
    HeadState, LinkHealth, Pose2D, RingDispenser, Stamp,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;
use tokio::time::MissedTickBehavior;

/// Everything about the simulated head and camera, with documented defaults.
///
/// As the `[camera]` section of a simulator file (`--sim-config`) every field may be set
/// but those that come from the robot's profile (the lens height, the mount, the lens)
/// and the seed: a file naming one of those is refused.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraConfig {
    /// Seeds the pixel noise, brightness changes and speckles. Default 1.
    #[serde(skip)]
    pub seed: u64,
    /// Image size τ × υ. Default 160 × 120, the paper's frame grabber.
    pub width_px: u32,
    pub height_px: u32,
    /// Lens height H above the floor. Default 0.45 m (a VC-C4 on a Magellan Pro's top).
    #[serde(skip)]
    pub height_m: f64,
    /// The pan axis in `base_link` (x forward, y left). Default the Magellan Pro's: 10 cm
    /// ahead of the centre.
    #[serde(skip)]
    pub mount_x_m: f64,
    #[serde(skip)]
    pub mount_y_m: f64,
    /// Where the head's zero pan and zero tilt truly point on this mount, added to the
    /// head's angles. Default 0.
    #[serde(skip)]
    pub pan_offset_rad: f64,
    #[serde(skip)]
    pub tilt_offset_rad: f64,
    /// Time between frames. Default 200 ms (5 Hz).
    #[serde(rename = "frame_period_s", with = "crate::seconds")]
    pub frame_period: Duration,
    /// Time between head-state updates while the head moves. Default 100 ms.
    #[serde(rename = "head_period_s", with = "crate::seconds")]
    pub head_period: Duration,
    /// Where the head points before anyone commands it: ahead, looking down at the
    /// floor. Default pan 0, tilt −25° (then the floor from 0.5 to 3.3 m fills the image).
    pub initial_pan_rad: f64,
    pub initial_tilt_rad: f64,
    /// VC-C4 ranges (vcc4.md §3.4): pan ±100°, tilt −30° … +90° (widened range).
    pub pan_min_rad: f64,
    pub pan_max_rad: f64,
    pub tilt_min_rad: f64,
    pub tilt_max_rad: f64,
    /// VC-C4 top speeds: pan 90°/s, tilt 70°/s.
    pub pan_speed_rad_per_s: f64,
    pub tilt_speed_rad_per_s: f64,
    /// Wide end to tele end at zoom speed 7. No Canon figure exists; default 2.5 s.
    pub zoom_full_travel_s: f64,
    /// Horizontal field of view at the wide and tele ends (ARIA's 45°, and the VC-C4's
    /// 16× zoom: 2.97°); the vertical one follows from the image's aspect ratio, as for
    /// one focal length.
    #[serde(skip)]
    pub wide_horizontal_fov_rad: f64,
    #[serde(skip)]
    pub tele_horizontal_fov_rad: f64,
    /// Rings and distractors farther than this are not drawn. Default 6 m.
    pub max_view_m: f64,
    /// The rings: flat annuli on the floor. Default outer radius 8 cm, inner 4 cm (a
    /// flat ring, easier to see end-on than a thin one).
    pub ring_outer_radius_m: f64,
    pub ring_inner_radius_m: f64,
    /// Width of a green cable distractor. Default 2 cm.
    pub distractor_width_m: f64,
    /// Pixel noise: each channel gets a uniform offset in ±this. Default 8.
    pub pixel_noise: u8,
    /// Frame-to-frame brightness: each frame's gain is uniform in 1 ± this. Default 0.12.
    pub brightness_spread: f64,
    /// Mean number of tiny green specular speckles (1–4 pixels each, never touching)
    /// per frame. Default 1.5.
    pub speckles_per_frame: f64,
    /// Rings already on the floor at start, in the map frame (none by default).
    pub initial_rings: Vec<(f64, f64)>,
    /// What the real head and lens do that the profile and the head's reports do not say.
    pub errors: CameraErrorModel,
    /// Where a dropped ring lands (a simulator file's own `[dispenser]` section).
    #[serde(skip)]
    pub dispenser: DispenserModel,
}

/// The camera's error sources, each on by default: the bearing and range of a ring come
/// out of the head's reported angles and the profile's lens height through the
/// ground-plane geometry, so every one of these reaches the landmark fix as the paper's
/// robot met it. The magnitudes are judgements (no source measures a VC-C4 on a
/// Magellan); set any to 0 for a perfect camera.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraErrorModel {
    /// The head reports its angles in whole steps of this (the VC-C4's 0.1125° count,
    /// vcc4.md §3.2). Default 0.1125°.
    pub readback_step_rad: f64,
    /// This run's offsets between where the head says it points and where it points
    /// (gear backlash, the home switch's repeatability), drawn uniformly from ±these.
    /// Defaults 0.3° each.
    pub pan_bias_max_rad: f64,
    pub tilt_bias_max_rad: f64,
    /// Read-back noise σ on pan and tilt, drawn per frame. Default 0.05°.
    pub angle_noise_rad: f64,
    /// The lens's true height differs from the profile's by a uniform draw from ±this
    /// (a tape measure's error). Default 1 cm.
    pub lens_height_error_max_m: f64,
    /// The floor is not flat: the body pitches (tile joints, a caster on a seam) by up to
    /// this, varying smoothly over the floor; the camera's true tilt moves with it.
    /// Default 0.5°.
    pub floor_pitch_max_rad: f64,
    /// The floor's undulations repeat over this distance. Default 4 m.
    pub floor_wavelength_m: f64,
}

impl Default for CameraErrorModel {
    fn default() -> Self {
        Self {
            readback_step_rad: 0.1125_f64.to_radians(),
            pan_bias_max_rad: 0.3_f64.to_radians(),
            tilt_bias_max_rad: 0.3_f64.to_radians(),
            angle_noise_rad: 0.05_f64.to_radians(),
            lens_height_error_max_m: 0.01,
            floor_pitch_max_rad: 0.5_f64.to_radians(),
            floor_wavelength_m: 4.0,
        }
    }
}

impl CameraErrorModel {
    /// No error at all: the head reports its true angles, the lens is where the profile
    /// says, the floor is flat.
    #[must_use]
    pub fn none() -> Self {
        Self {
            readback_step_rad: 0.0,
            pan_bias_max_rad: 0.0,
            tilt_bias_max_rad: 0.0,
            angle_noise_rad: 0.0,
            lens_height_error_max_m: 0.0,
            floor_pitch_max_rad: 0.0,
            floor_wavelength_m: 4.0,
        }
    }

    /// This run's draws, from the camera's seed.
    #[must_use]
    pub fn draw(&self, seed: u64) -> CameraTruth {
        let mut rng = ChaCha8Rng::seed_from_u64(mix(seed ^ 0xCA3E_2A00));
        let mut symmetric = |max: f64| max * rng.random_range(-1.0..=1.0);
        CameraTruth {
            pan_bias_rad: symmetric(self.pan_bias_max_rad),
            tilt_bias_rad: symmetric(self.tilt_bias_max_rad),
            lens_height_error_m: symmetric(self.lens_height_error_max_m),
            floor_phase_rad: [
                symmetric(std::f64::consts::PI),
                symmetric(std::f64::consts::PI),
            ],
            model: *self,
            noise: rng,
        }
    }
}

/// One run's draws of the [`CameraErrorModel`]: the true offsets, the floor's shape, and
/// the generator of the per-frame read-back noise.
#[derive(Debug, Clone)]
pub struct CameraTruth {
    /// The true pan and tilt are the reported ones plus these.
    pub pan_bias_rad: f64,
    pub tilt_bias_rad: f64,
    /// The true lens height is the profile's plus this.
    pub lens_height_error_m: f64,
    floor_phase_rad: [f64; 2],
    model: CameraErrorModel,
    noise: ChaCha8Rng,
}

impl CameraTruth {
    /// How far the body is pitched nose-up when standing at (`x_m`, `y_m`) and looking
    /// along `heading_rad`: the floor's height is a sum of two cosines, so its slope
    /// along a heading is `A·(sin(kx + φx)·cos ψ + sin(ky + φy)·sin ψ)`.
    #[must_use]
    pub fn floor_pitch_rad(&self, x_m: f64, y_m: f64, heading_rad: f64) -> f64 {
        let amplitude = self.model.floor_pitch_max_rad / std::f64::consts::SQRT_2;
        if amplitude == 0.0 {
            return 0.0;
        }
        let k = std::f64::consts::TAU / self.model.floor_wavelength_m;
        let (sin, cos) = heading_rad.sin_cos();
        amplitude
            * ((k * x_m + self.floor_phase_rad[0]).sin() * cos
                + (k * y_m + self.floor_phase_rad[1]).sin() * sin)
    }

    /// What the head reports for a true angle: the offset removed, the frame's noise
    /// (`noisy`) added, rounded to the read-back step.
    fn report(&mut self, true_rad: f64, bias_rad: f64, noisy: bool) -> f64 {
        let noise = if noisy && self.model.angle_noise_rad > 0.0 {
            self.model.angle_noise_rad * self.noise.sample::<f64, _>(StandardNormal)
        } else {
            0.0
        };
        let reported = true_rad - bias_rad + noise;
        let step = self.model.readback_step_rad;
        if step > 0.0 {
            (reported / step).round() * step
        } else {
            reported
        }
    }
}

/// Where a dropped ring lands: the dispenser lets it fall through the body's middle and
/// it rolls or bounces a little. Default σ 3 cm per axis (a judgement; the paper's rings
/// were taped down where they fell).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DispenserModel {
    pub scatter_sigma_m: f64,
}

impl Default for DispenserModel {
    fn default() -> Self {
        Self {
            scatter_sigma_m: 0.03,
        }
    }
}

impl Default for CameraConfig {
    fn default() -> Self {
        let mount = CameraMount::vcc4_on_magellan();
        Self {
            seed: 1,
            width_px: 160,
            height_px: 120,
            height_m: mount.height_m,
            mount_x_m: mount.x_m,
            mount_y_m: mount.y_m,
            pan_offset_rad: mount.pan_offset_rad,
            tilt_offset_rad: mount.tilt_offset_rad,
            frame_period: Duration::from_millis(200),
            head_period: Duration::from_millis(100),
            initial_pan_rad: 0.0,
            initial_tilt_rad: (-25.0_f64).to_radians(),
            pan_min_rad: (-100.0_f64).to_radians(),
            pan_max_rad: 100.0_f64.to_radians(),
            tilt_min_rad: (-30.0_f64).to_radians(),
            tilt_max_rad: 90.0_f64.to_radians(),
            pan_speed_rad_per_s: 90.0_f64.to_radians(),
            tilt_speed_rad_per_s: 70.0_f64.to_radians(),
            zoom_full_travel_s: 2.5,
            wide_horizontal_fov_rad: mount.wide_horizontal_fov_rad,
            tele_horizontal_fov_rad: mount.tele_horizontal_fov_rad(),
            max_view_m: 6.0,
            ring_outer_radius_m: 0.08,
            ring_inner_radius_m: 0.04,
            distractor_width_m: 0.02,
            pixel_noise: 8,
            brightness_spread: 0.12,
            speckles_per_frame: 1.5,
            initial_rings: Vec::new(),
            errors: CameraErrorModel::default(),
            dispenser: DispenserModel::default(),
        }
    }
}

/// A camera configuration that cannot work.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CameraError {
    #[error("camera parameter {name} = {value} is out of range")]
    InvalidParameter { name: &'static str, value: f64 },
}

impl CameraConfig {
    /// The camera of a robot profile: its lens height, mount and lens, the rest default.
    #[must_use]
    pub fn for_mount(mount: &CameraMount) -> Self {
        Self {
            height_m: mount.height_m,
            mount_x_m: mount.x_m,
            mount_y_m: mount.y_m,
            pan_offset_rad: mount.pan_offset_rad,
            tilt_offset_rad: mount.tilt_offset_rad,
            wide_horizontal_fov_rad: mount.wide_horizontal_fov_rad,
            tele_horizontal_fov_rad: mount.tele_horizontal_fov_rad(),
            ..Self::default()
        }
    }

    /// The zoom ratio at the tele end.
    #[must_use]
    pub fn max_zoom_ratio(&self) -> f64 {
        (self.wide_horizontal_fov_rad / 2.0).tan() / (self.tele_horizontal_fov_rad / 2.0).tan()
    }

    /// Horizontal and vertical fields of view at a zoom ratio (1 = wide end).
    #[must_use]
    pub fn fields_of_view_rad(&self, zoom_ratio: f64) -> (f64, f64) {
        let ratio = zoom_ratio.clamp(1.0, self.max_zoom_ratio().max(1.0));
        let half_tan = (self.wide_horizontal_fov_rad / 2.0).tan() / ratio;
        let aspect = f64::from(self.height_px) / f64::from(self.width_px.max(1));
        (2.0 * half_tan.atan(), 2.0 * (half_tan * aspect).atan())
    }

    /// Checks every parameter.
    ///
    /// # Errors
    /// [`CameraError::InvalidParameter`] naming the first bad one.
    pub fn validate(&self) -> Result<(), CameraError> {
        let positive = |name, value: f64| {
            if value.is_finite() && value > 0.0 {
                Ok(())
            } else {
                Err(CameraError::InvalidParameter { name, value })
            }
        };
        if !(8..=4096).contains(&self.width_px) {
            return Err(CameraError::InvalidParameter {
                name: "width_px",
                value: f64::from(self.width_px),
            });
        }
        if !(8..=4096).contains(&self.height_px) {
            return Err(CameraError::InvalidParameter {
                name: "height_px",
                value: f64::from(self.height_px),
            });
        }
        positive("height_m", self.height_m)?;
        positive("frame_period_s", self.frame_period.as_secs_f64())?;
        positive("head_period_s", self.head_period.as_secs_f64())?;
        positive("pan_speed_rad_per_s", self.pan_speed_rad_per_s)?;
        positive("tilt_speed_rad_per_s", self.tilt_speed_rad_per_s)?;
        positive("zoom_full_travel_s", self.zoom_full_travel_s)?;
        positive("max_view_m", self.max_view_m)?;
        positive("ring_inner_radius_m", self.ring_inner_radius_m)?;
        positive("distractor_width_m", self.distractor_width_m)?;
        if !(self.ring_outer_radius_m.is_finite()
            && self.ring_outer_radius_m > self.ring_inner_radius_m)
        {
            return Err(CameraError::InvalidParameter {
                name: "ring_outer_radius_m",
                value: self.ring_outer_radius_m,
            });
        }
        if !(self.wide_horizontal_fov_rad > 0.0 && self.wide_horizontal_fov_rad < 3.0) {
            return Err(CameraError::InvalidParameter {
                name: "wide_horizontal_fov_rad",
                value: self.wide_horizontal_fov_rad,
            });
        }
        if !(self.tele_horizontal_fov_rad > 0.0
            && self.tele_horizontal_fov_rad <= self.wide_horizontal_fov_rad)
        {
            return Err(CameraError::InvalidParameter {
                name: "tele_horizontal_fov_rad",
                value: self.tele_horizontal_fov_rad,
            });
        }
        for (name, low, high) in [
            ("pan_min_rad", self.pan_min_rad, self.pan_max_rad),
            ("tilt_min_rad", self.tilt_min_rad, self.tilt_max_rad),
        ] {
            if !(low.is_finite() && high.is_finite() && low <= high) {
                return Err(CameraError::InvalidParameter { name, value: low });
            }
        }
        if !(0.0..1.0).contains(&self.brightness_spread) {
            return Err(CameraError::InvalidParameter {
                name: "brightness_spread",
                value: self.brightness_spread,
            });
        }
        if !(self.speckles_per_frame.is_finite() && self.speckles_per_frame >= 0.0) {
            return Err(CameraError::InvalidParameter {
                name: "speckles_per_frame",
                value: self.speckles_per_frame,
            });
        }
        let errors = &self.errors;
        for (name, value, limit) in [
            ("errors.readback_step_rad", errors.readback_step_rad, 0.1),
            ("errors.pan_bias_max_rad", errors.pan_bias_max_rad, 0.5),
            ("errors.tilt_bias_max_rad", errors.tilt_bias_max_rad, 0.5),
            ("errors.angle_noise_rad", errors.angle_noise_rad, 0.5),
            (
                "errors.lens_height_error_max_m",
                errors.lens_height_error_max_m,
                self.height_m / 2.0,
            ),
            (
                "errors.floor_pitch_max_rad",
                errors.floor_pitch_max_rad,
                0.2,
            ),
            (
                "dispenser.scatter_sigma_m",
                self.dispenser.scatter_sigma_m,
                1.0,
            ),
        ] {
            if !(value.is_finite() && (0.0..=limit).contains(&value)) {
                return Err(CameraError::InvalidParameter { name, value });
            }
        }
        positive("errors.floor_wavelength_m", errors.floor_wavelength_m)?;
        Ok(())
    }
}

/// A ring on the floor, where it truly lies.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PlacedRing {
    /// The true position of the ring's centre in the map frame.
    pub x_m: f64,
    pub y_m: f64,
    /// When it was dropped (zero for rings there from the start).
    pub dropped_at: Stamp,
    /// Where the robot believed it was when it asked for the drop (`None` for rings
    /// placed at start): the difference is the error the landmark map inherits.
    pub estimated_in_map: Option<Pose2D>,
}

/// Where the camera is and how it points, for rendering one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraPose {
    /// The robot's true pose in the map frame.
    pub robot: Pose2D,
    pub pan_rad: f64,
    pub tilt_rad: f64,
    pub zoom_ratio: f64,
}

/// What one rendered frame contains, for tests of the detector.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FrameContents {
    /// Pixels painted for each ring, in the order the rings were given.
    pub ring_pixels: Vec<usize>,
    /// Pixels painted for distractors.
    pub distractor_pixels: usize,
    /// Speckles drawn and their total pixels.
    pub speckles: usize,
    pub speckle_pixels: usize,
}

const FLOOR_RGB: [f64; 3] = [118.0, 104.0, 88.0];
const WALL_RGB: [f64; 3] = [168.0, 160.0, 146.0];
const RING_RGB: [f64; 3] = [52.0, 205.0, 70.0];
const CABLE_RGB: [f64; 3] = [48.0, 190.0, 64.0];
const SPECKLE_RGB: [f64; 3] = [150.0, 245.0, 150.0];

/// The camera geometry of one frame: axes and per-row/per-column constants.
struct View {
    eye_x_m: f64,
    eye_y_m: f64,
    height_m: f64,
    forward: [f64; 3],
    left: [f64; 3],
    up: [f64; 3],
    tan_half_h: f64,
    tan_half_v: f64,
    width: usize,
    height: usize,
}

impl View {
    fn new(config: &CameraConfig, pose: &CameraPose) -> Self {
        let (h_fov, v_fov) = config.fields_of_view_rad(pose.zoom_ratio);
        let yaw = pose.robot.theta_rad + (pose.pan_rad + config.pan_offset_rad);
        let (sin_yaw, cos_yaw) = yaw.sin_cos();
        let (sin_tilt, cos_tilt) = (pose.tilt_rad + config.tilt_offset_rad).sin_cos();
        let (eye_x_m, eye_y_m) = mount_position(config, &pose.robot);
        Self {
            eye_x_m,
            eye_y_m,
            height_m: config.height_m,
            forward: [cos_tilt * cos_yaw, cos_tilt * sin_yaw, sin_tilt],
            left: [-sin_yaw, cos_yaw, 0.0],
            up: [-sin_tilt * cos_yaw, -sin_tilt * sin_yaw, cos_tilt],
            tan_half_h: (h_fov / 2.0).tan(),
            tan_half_v: (v_fov / 2.0).tan(),
            width: config.width_px as usize,
            height: config.height_px as usize,
        }
    }

    /// Normalised image coordinates of a pixel centre: right and up positive, ±1 at edges.
    fn normalised(&self, column: usize, row: usize) -> (f64, f64) {
        let half_w = self.width as f64 / 2.0;
        let half_h = self.height as f64 / 2.0;
        (
            (column as f64 + 0.5 - half_w) / half_w,
            (half_h - row as f64 - 0.5) / half_h,
        )
    }

    fn ray(&self, nx: f64, ny: f64) -> [f64; 3] {
        let side = -nx * self.tan_half_h;
        let lift = ny * self.tan_half_v;
        [
            self.forward[0] + side * self.left[0] + lift * self.up[0],
            self.forward[1] + side * self.left[1] + lift * self.up[1],
            self.forward[2] + side * self.left[2] + lift * self.up[2],
        ]
    }

    /// Where the ray through an image point (pixel units from the top-left corner, so
    /// the first pixel's centre is (0.5, 0.5)) meets the floor, if it looks down.
    fn floor_point(&self, x_px: f64, y_px: f64) -> Option<(f64, f64)> {
        let half_w = self.width as f64 / 2.0;
        let half_h = self.height as f64 / 2.0;
        let ray = self.ray((x_px - half_w) / half_w, (half_h - y_px) / half_h);
        (ray[2] < -1e-9).then(|| {
            let t = self.height_m / -ray[2];
            (self.eye_x_m + t * ray[0], self.eye_y_m + t * ray[1])
        })
    }

    /// The fraction of a pixel's `samples` × `samples` sub-points whose floor point is
    /// `inside`: thin and distant things blend into the floor instead of aliasing away.
    fn coverage(
        &self,
        column: usize,
        row: usize,
        samples: usize,
        inside: impl Fn(f64, f64) -> bool,
    ) -> f64 {
        let step = 1.0 / samples as f64;
        let mut hits = 0usize;
        for sub_row in 0..samples {
            for sub_column in 0..samples {
                let x_px = column as f64 + (sub_column as f64 + 0.5) * step;
                let y_px = row as f64 + (sub_row as f64 + 0.5) * step;
                if let Some((x_m, y_m)) = self.floor_point(x_px, y_px)
                    && inside(x_m, y_m)
                {
                    hits += 1;
                }
            }
        }
        hits as f64 / (samples * samples) as f64
    }

    /// The (fractional) pixel coordinates of a floor point, if it is in front.
    fn project(&self, x_m: f64, y_m: f64) -> Option<(f64, f64)> {
        let v = [x_m - self.eye_x_m, y_m - self.eye_y_m, -self.height_m];
        let dot = |axis: &[f64; 3]| v[0] * axis[0] + v[1] * axis[1] + v[2] * axis[2];
        let ahead = dot(&self.forward);
        if ahead < 0.05 {
            return None;
        }
        let nx = -dot(&self.left) / (ahead * self.tan_half_h);
        let ny = dot(&self.up) / (ahead * self.tan_half_v);
        let half_w = self.width as f64 / 2.0;
        let half_h = self.height as f64 / 2.0;
        Some((half_w + nx * half_w, half_h - ny * half_h))
    }

    /// How far in front of the camera's image plane a floor point is.
    fn ahead_of(&self, x_m: f64, y_m: f64) -> f64 {
        (x_m - self.eye_x_m) * self.forward[0] + (y_m - self.eye_y_m) * self.forward[1]
            - self.height_m * self.forward[2]
    }

    /// The pixel box (inclusive) around projected points, clamped to the image.
    fn pixel_box(
        &self,
        points: &[(f64, f64)],
        margin: f64,
    ) -> Option<(usize, usize, usize, usize)> {
        let mut low = (f64::INFINITY, f64::INFINITY);
        let mut high = (f64::NEG_INFINITY, f64::NEG_INFINITY);
        for &(x, y) in points {
            low = (low.0.min(x), low.1.min(y));
            high = (high.0.max(x), high.1.max(y));
        }
        let max_x = self.width as f64 - 1.0;
        let max_y = self.height as f64 - 1.0;
        if !(low.0.is_finite() && high.0.is_finite())
            || high.0 + margin < 0.0
            || high.1 + margin < 0.0
            || low.0 - margin > max_x
            || low.1 - margin > max_y
        {
            return None;
        }
        Some((
            (low.0 - margin).clamp(0.0, max_x) as usize,
            (low.1 - margin).clamp(0.0, max_y) as usize,
            (high.0 + margin).clamp(0.0, max_x) as usize,
            (high.1 + margin).clamp(0.0, max_y) as usize,
        ))
    }
}

/// SplitMix64's finaliser: a good 64-bit hash of a counter.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn unit_interval(hash: u64) -> f64 {
    (hash >> 11) as f64 / (1u64 << 53) as f64
}

/// wyrand: one multiply per 64 random bits, for the per-pixel noise of a row.
struct RowNoise(u64);

impl RowNoise {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0xa076_1d64_78bd_642f);
        let product = u128::from(self.0) * u128::from(self.0 ^ 0xe703_7ed1_a0b4_28db);
        ((product >> 64) as u64) ^ (product as u64)
    }
}

fn to_rgb(colour: [f64; 3], gain: f64) -> [i32; 3] {
    colour.map(|channel| (channel * gain).round().clamp(0.0, 255.0) as i32)
}

/// Renders one frame (see [`CameraRenderer::render`]). Builds a renderer each call: for
/// tests; a driver keeps one [`CameraRenderer`].
#[must_use]
pub fn render_frame(
    world: &World,
    config: &CameraConfig,
    pose: &CameraPose,
    rings: &[PlacedRing],
    frame_index: u64,
) -> (RgbImage, FrameContents) {
    CameraRenderer::new(config.clone()).render(world, pose, rings, frame_index)
}

/// Bytes of pixel noise a renderer draws from; each row reads from its own random start.
const NOISE_TABLE_BYTES: usize = 1 << 16;

/// The camera's renderer: its configuration and a table of pixel noise drawn once from
/// the seed, so that a frame's noise costs one add per byte.
#[derive(Debug, Clone)]
pub struct CameraRenderer {
    config: CameraConfig,
    /// Offsets in ±`pixel_noise`, as two's-complement bytes for a wrapping add.
    noise: Vec<u8>,
}

impl CameraRenderer {
    #[must_use]
    pub fn new(config: CameraConfig) -> Self {
        let amplitude = i32::from(config.pixel_noise.min(100));
        let span = 2 * amplitude + 1;
        let mut random = RowNoise(mix(config.seed ^ 0x0A15E));
        let mut noise = Vec::with_capacity(NOISE_TABLE_BYTES + 8);
        while noise.len() < NOISE_TABLE_BYTES {
            let bits = random.next();
            for byte in bits.to_le_bytes() {
                let offset = ((i32::from(byte) * span) >> 8) - amplitude;
                noise.push(offset as i8 as u8);
            }
        }
        Self { config, noise }
    }

    #[must_use]
    pub fn config(&self) -> &CameraConfig {
        &self.config
    }

    /// Renders one frame: the floor and walls as seen from `pose`, the `rings`, the
    /// world's distractors, speckles, noise and this frame's brightness. `frame_index`
    /// selects the frame's random draws: the same seed and index give the same image.
    #[must_use]
    pub fn render(
        &self,
        world: &World,
        pose: &CameraPose,
        rings: &[PlacedRing],
        frame_index: u64,
    ) -> (RgbImage, FrameContents) {
        render_with(
            self,
            world,
            &Obstacles::default(),
            pose,
            rings,
            frame_index,
            Vec::new(),
        )
    }

    /// [`CameraRenderer::render`] into the pixels of a frame no one holds any more,
    /// which it overwrites: [`SimHead`] recycles its frames rather than allocating one
    /// each time. An empty image is sized as needed.
    #[must_use]
    pub fn render_into(
        &self,
        world: &World,
        pose: &CameraPose,
        rings: &[PlacedRing],
        frame_index: u64,
        recycled: RgbImage,
    ) -> (RgbImage, FrameContents) {
        self.render_among(
            world,
            &Obstacles::default(),
            pose,
            rings,
            frame_index,
            recycled,
        )
    }

    /// [`CameraRenderer::render_into`] in a world where people walk and doors close:
    /// they hide what is behind them as walls do (they stand taller than the lens).
    #[must_use]
    pub fn render_among(
        &self,
        world: &World,
        obstacles: &Obstacles,
        pose: &CameraPose,
        rings: &[PlacedRing],
        frame_index: u64,
        recycled: RgbImage,
    ) -> (RgbImage, FrameContents) {
        render_with(
            self,
            world,
            obstacles,
            pose,
            rings,
            frame_index,
            recycled.into_raw(),
        )
    }
}

/// The frames a camera driver has published, to render the next one into the pixels of
/// a frame every reader has let go of. Readers hold frames for a while (the recorder
/// until its writer has written them), and a fresh frame each time would cost the
/// driver's thread an allocation, zeroing and cold memory per frame.
#[derive(Debug, Default)]
pub(crate) struct FramePool {
    published: std::collections::VecDeque<Arc<RgbImage>>,
}

impl FramePool {
    /// The pixels held for reuse at most; beyond, the oldest frame is left to its readers.
    /// Under paused time an MCAP writer can be hundreds of frames behind the camera (each
    /// batch it is handed carries thirty), and with room for only 64 of them most of a
    /// recorded run's frames were fresh. 32 MiB is 580 frames of 160 × 120.
    const MOST_BYTES: usize = 32 << 20;
    /// Frames held, at most, whatever their size.
    const MOST_FRAMES: usize = 1024;
    /// How many of the oldest frames are tried. Readers let go of frames in the order they
    /// were published (the writer writes them in order, the view keeps one a second), and
    /// each try reads a count that the reader's core last wrote.
    const TRIED: usize = 8;

    /// A frame no reader holds any more, if one of the oldest is: its pixels are stale.
    pub(crate) fn take_free(&mut self) -> Option<RgbImage> {
        let index = self
            .published
            .iter()
            .take(Self::TRIED)
            .position(|frame| Arc::strong_count(frame) == 1 && Arc::weak_count(frame) == 0)?;
        let frame = self.published.remove(index)?;
        Arc::try_unwrap(frame).ok()
    }

    /// Publishes `image`: the returned `Arc` goes to the readers, the pool keeps a clone.
    pub(crate) fn publish(&mut self, image: RgbImage) -> Arc<RgbImage> {
        let most = (Self::MOST_BYTES / image.as_raw().len().max(1)).clamp(1, Self::MOST_FRAMES);
        let frame = Arc::new(image);
        while self.published.len() >= most {
            self.published.pop_front();
        }
        self.published.push_back(Arc::clone(&frame));
        frame
    }
}

fn render_with(
    renderer: &CameraRenderer,
    world: &World,
    obstacles: &Obstacles,
    pose: &CameraPose,
    rings: &[PlacedRing],
    frame_index: u64,
    mut pixels: Vec<u8>,
) -> (RgbImage, FrameContents) {
    let config = &renderer.config;
    let view = View::new(config, pose);
    let (width, height) = (view.width, view.height);
    let frame_hash = mix(config.seed ^ mix(frame_index));
    let gain = 1.0 + config.brightness_spread * (2.0 * unit_interval(frame_hash) - 1.0);
    let mut contents = FrameContents::default();

    // Per column: the wall distance along its central ray's horizontal direction, and
    // the sideways part of its rays per unit forward.
    let mut wall_distance = vec![50.0; width];
    let mut side_sq = vec![0.0; width];
    // Rays are cast every few columns and interpolated between: walls are smooth at
    // this resolution, and a cast is half the cost of a frame otherwise.
    const RAY_EVERY_COLUMNS: usize = 4;
    let cast = |column: usize| -> f64 {
        let (nx, _) = view.normalised(column, 0);
        let ray = view.ray(nx, 0.0);
        let length = (ray[0] * ray[0] + ray[1] * ray[1]).sqrt();
        if length <= 1e-12 {
            return 50.0;
        }
        world
            .cast_ray_along(
                view.eye_x_m,
                view.eye_y_m,
                ray[0] / length,
                ray[1] / length,
                50.0,
            )
            .map_or(50.0, |(distance, _)| distance)
    };
    let mut sampled = (0, cast(0));
    for column in 0..width {
        let (nx, _) = view.normalised(column, 0);
        side_sq[column] = (nx * view.tan_half_h).powi(2);
        if column == sampled.0 {
            wall_distance[column] = sampled.1;
            let next = (column + RAY_EVERY_COLUMNS).min(width - 1);
            if next > column {
                let (from, from_distance) = sampled;
                let to_distance = cast(next);
                for (offset, distance) in wall_distance[column + 1..next].iter_mut().enumerate() {
                    let fraction = (offset + 1) as f64 / (next - from) as f64;
                    *distance = from_distance + fraction * (to_distance - from_distance);
                }
                sampled = (next, to_distance);
            }
        }
    }
    // What moves is cast column by column (it is narrow: interpolating would smear it).
    if !obstacles.is_empty() {
        for (column, distance) in wall_distance.iter_mut().enumerate() {
            let (nx, _) = view.normalised(column, 0);
            let ray = view.ray(nx, 0.0);
            let length = (ray[0] * ray[0] + ray[1] * ray[1]).sqrt();
            if length > 1e-12
                && let Some((hit_m, _)) = obstacles.cast(
                    view.eye_x_m,
                    view.eye_y_m,
                    ray[0] / length,
                    ray[1] / length,
                    *distance,
                )
            {
                *distance = hit_m;
            }
        }
    }
    // Per row: the ray's length per unit drop to the floor (infinite at and above the
    // horizon) and its forward part; a floor pixel's distance is
    // `scale · √(forward² + side²)`.
    let sin_tilt = view.forward[2];
    let cos_tilt = view.up[2];
    let mut floor_scale = vec![f64::INFINITY; height];
    let mut forward_sq = vec![0.0; height];
    for row in 0..height {
        let (_, ny) = view.normalised(0, row);
        let lift = ny * view.tan_half_v;
        let down = -(sin_tilt + lift * cos_tilt);
        if down > 1e-9 {
            floor_scale[row] = view.height_m / down;
        }
        forward_sq[row] = (cos_tilt - lift * sin_tilt).powi(2);
    }
    // The first row (from the top) of each column whose floor is nearer than the wall:
    // floor distance falls row by row downward, so a binary search finds it.
    let floor_from_row: Vec<usize> = (0..width)
        .map(|column| {
            let wall_sq = wall_distance[column].powi(2);
            let nearer = |row: usize| {
                let scale = floor_scale[row];
                scale.is_finite() && scale * scale * (forward_sq[row] + side_sq[column]) < wall_sq
            };
            let (mut low, mut high) = (0, height);
            while low < high {
                let middle = (low + high) / 2;
                if nearer(middle) {
                    high = middle;
                } else {
                    low = middle + 1;
                }
            }
            low
        })
        .collect();

    // Base colours, kept within the noise's reach of 0 and 255 so a wrapping add of the
    // noise never overflows: the floor darkens with distance, walls with theirs.
    let margin = f64::from(config.pixel_noise.min(100));
    let to_base = |colour: [f64; 3], gain: f64| -> [u8; 3] {
        // Adding ½ and truncating rounds these non-negative values without a libm call.
        colour.map(|channel| (channel * gain + 0.5).clamp(margin, 255.0 - margin) as u8)
    };
    let floor_colour: Vec<[u8; 3]> = (0..height)
        .map(|row| {
            let distance = floor_scale[row] * forward_sq[row].sqrt();
            to_base(FLOOR_RGB, gain / (1.0 + 0.06 * distance.min(20.0)))
        })
        .collect();
    let wall_line: Vec<u8> = wall_distance
        .iter()
        .flat_map(|distance| to_base(WALL_RGB, gain / (1.0 + 0.05 * distance.min(20.0))))
        .collect();
    let all_floor_from = floor_from_row.iter().copied().max().unwrap_or(0);
    let any_floor_from = floor_from_row.iter().copied().min().unwrap_or(0);

    let row_bytes = width * 3;
    // Every row is written in full below, so recycled pixels need no clearing.
    pixels.resize(row_bytes * height, 0);
    let noise_span = (renderer.noise.len() - row_bytes) as u64;
    for (row, line) in pixels.chunks_exact_mut(row_bytes).enumerate() {
        if row < any_floor_from {
            line.copy_from_slice(&wall_line);
        } else if row >= all_floor_from {
            fill_with_pattern(line, &floor_colour[row]);
        } else {
            // Walls everywhere, then the floor over each run of floor columns.
            line.copy_from_slice(&wall_line);
            let mut column = 0;
            while column < width {
                if row >= floor_from_row[column] {
                    let run_start = column;
                    while column < width && row >= floor_from_row[column] {
                        column += 1;
                    }
                    fill_with_pattern(&mut line[run_start * 3..column * 3], &floor_colour[row]);
                } else {
                    column += 1;
                }
            }
        }
        let start = (mix(frame_hash ^ (row as u64 + 1)) % noise_span) as usize;
        for (value, offset) in line
            .iter_mut()
            .zip(&renderer.noise[start..start + row_bytes])
        {
            *value = value.wrapping_add(*offset);
        }
    }

    let noise = i32::from(config.pixel_noise);
    let span = 2 * noise + 1;
    let paint = |pixels: &mut [u8], column: usize, row: usize, colour: [i32; 3], salt: u64| {
        let bits = mix(frame_hash ^ salt ^ ((row * width + column) as u64));
        let index = (row * width + column) * 3;
        for channel in 0..3 {
            let byte = ((bits >> (8 * channel)) & 0xFF) as i32;
            let offset = ((byte * span) >> 8) - noise;
            pixels[index + channel] = (colour[channel] + offset).clamp(0, 255) as u8;
        }
    };
    // A partly covered pixel mixes the object's colour into what is already there.
    let blend = |pixels: &mut [u8], column: usize, row: usize, colour: [i32; 3], coverage: f64| {
        let index = (row * width + column) * 3;
        for channel in 0..3 {
            let old = f64::from(pixels[index + channel]);
            let mixed = old + coverage * (f64::from(colour[channel]) - old);
            pixels[index + channel] = mixed.round().clamp(0.0, 255.0) as u8;
        }
    };
    let visible = |column: usize, row: usize| row >= floor_from_row[column];

    // Rings, each hidden if a wall stands between the lens and its centre.
    let ring_colour = to_rgb(RING_RGB, gain);
    let outer_sq = config.ring_outer_radius_m.powi(2);
    let inner_sq = config.ring_inner_radius_m.powi(2);
    for ring in rings {
        let dx = ring.x_m - view.eye_x_m;
        let dy = ring.y_m - view.eye_y_m;
        let distance = dx.hypot(dy);
        let mut painted = 0;
        let in_range = distance <= config.max_view_m && distance > 1e-6;
        // The cheap tests first: in front of the lens and inside the image.
        let outline: Vec<(f64, f64)> = if in_range {
            (0..8)
                .filter_map(|step| {
                    let angle = f64::from(step) * std::f64::consts::FRAC_PI_4;
                    view.project(
                        ring.x_m + config.ring_outer_radius_m * angle.cos(),
                        ring.y_m + config.ring_outer_radius_m * angle.sin(),
                    )
                })
                .collect()
        } else {
            Vec::new()
        };
        let pixel_box = if outline.len() == 8 {
            view.pixel_box(&outline, 1.0)
        } else {
            None
        };
        let unoccluded = pixel_box.is_some()
            && world
                .cast_ray(view.eye_x_m, view.eye_y_m, dy.atan2(dx), distance)
                .is_none();
        if let (true, Some((x0, y0, x1, y1))) = (unoccluded, pixel_box) {
            // The floor a pixel spans near the ring: pixels whose centre is farther than
            // that from the annulus's edges are wholly in or out, and need no sampling.
            let centre = view.project(ring.x_m, ring.y_m).unwrap_or((0.0, 0.0));
            let footprint = [(1.0, 0.0), (0.0, 1.0)]
                .iter()
                .filter_map(|&(step_x, step_y)| {
                    let here = view.floor_point(centre.0, centre.1)?;
                    let there = view.floor_point(centre.0 + step_x, centre.1 + step_y)?;
                    Some((here.0 - there.0).hypot(here.1 - there.1))
                })
                .fold(0.0_f64, f64::max);
            let sure = footprint * 0.75;
            for row in y0..=y1 {
                for column in x0..=x1 {
                    if !visible(column, row) {
                        continue;
                    }
                    let Some((fx, fy)) = view.floor_point(column as f64 + 0.5, row as f64 + 0.5)
                    else {
                        continue;
                    };
                    let radius = (fx - ring.x_m).hypot(fy - ring.y_m);
                    let covered = if radius > config.ring_outer_radius_m + sure
                        || radius < config.ring_inner_radius_m - sure
                    {
                        0.0
                    } else if radius < config.ring_outer_radius_m - sure
                        && radius > config.ring_inner_radius_m + sure
                    {
                        1.0
                    } else {
                        view.coverage(column, row, 4, |fx, fy| {
                            let r_sq = (fx - ring.x_m).powi(2) + (fy - ring.y_m).powi(2);
                            (inner_sq..=outer_sq).contains(&r_sq)
                        })
                    };
                    if covered > 0.0 {
                        blend(&mut pixels, column, row, ring_colour, covered);
                    }
                    if covered >= 0.5 {
                        painted += 1;
                    }
                }
            }
        }
        contents.ring_pixels.push(painted);
    }

    // Green cables: each clipped to the floor in front of the lens and within view.
    let cable_colour = to_rgb(CABLE_RGB, gain);
    let half_width = config.distractor_width_m / 2.0;
    for cable in world.distractors() {
        let (mut ax, mut ay, mut bx, mut by) = (
            cable.start_x_m,
            cable.start_y_m,
            cable.end_x_m,
            cable.end_y_m,
        );
        let (front_a, front_b) = (view.ahead_of(ax, ay), view.ahead_of(bx, by));
        let near = 0.1;
        if front_a < near && front_b < near {
            continue;
        }
        if front_a < near || front_b < near {
            let t = (near - front_a) / (front_b - front_a);
            let (cx, cy) = (ax + t * (bx - ax), ay + t * (by - ay));
            if front_a < near {
                (ax, ay) = (cx, cy);
            } else {
                (bx, by) = (cx, cy);
            }
        }
        let ends: Vec<(f64, f64)> = [(ax, ay), (bx, by)]
            .iter()
            .filter_map(|&(x, y)| view.project(x, y))
            .collect();
        let Some((x0, y0, x1, y1)) = view.pixel_box(&ends, 2.0) else {
            continue;
        };
        let (sx, sy) = (bx - ax, by - ay);
        let length_sq = (sx * sx + sy * sy).max(1e-12);
        for row in y0..=y1 {
            for column in x0..=x1 {
                if !visible(column, row) {
                    continue;
                }
                let covered = view.coverage(column, row, 2, |fx, fy| {
                    let t = (((fx - ax) * sx + (fy - ay) * sy) / length_sq).clamp(0.0, 1.0);
                    let gap = (fx - ax - t * sx).hypot(fy - ay - t * sy);
                    gap <= half_width
                        && (fx - view.eye_x_m).hypot(fy - view.eye_y_m) <= config.max_view_m
                });
                if covered > 0.0 {
                    blend(&mut pixels, column, row, cable_colour, covered);
                }
                if covered >= 0.5 {
                    contents.distractor_pixels += 1;
                }
            }
        }
    }

    // Speckles: 1–4 pixels in a 2 × 2 block, one per 10-pixel cell, so none touch.
    const CELL: usize = 10;
    let (cells_x, cells_y) = (width / CELL, height / CELL);
    let cells = cells_x * cells_y;
    if cells > 0 && config.speckles_per_frame > 0.0 {
        let count_hash = mix(frame_hash ^ 0x5EC);
        let count = (unit_interval(count_hash) * (2.0 * config.speckles_per_frame + 1.0))
            .floor()
            .min(cells as f64) as usize;
        let first_cell = (mix(count_hash) % cells as u64) as usize;
        // A stride coprime with the cell count visits distinct cells.
        let stride = (cells / 3 + 1..cells)
            .find(|step| gcd(*step, cells) == 1)
            .unwrap_or(1);
        let speckle_colour = to_rgb(SPECKLE_RGB, gain);
        for index in 0..count {
            let cell = (first_cell + index * stride) % cells;
            let hash = mix(frame_hash ^ (0xABC0 + index as u64));
            let column = (cell % cells_x) * CELL + (hash % 8) as usize;
            let row = (cell / cells_x) * CELL + ((hash >> 8) % 8) as usize;
            let shape = (hash >> 16) & 0xF;
            let mut drawn = 0;
            for (bit, (dx, dy)) in [(0, 0), (1, 0), (0, 1), (1, 1)].into_iter().enumerate() {
                // The first pixel always, the others by the hash's bits.
                if bit == 0 || shape & (1 << bit) != 0 {
                    paint(&mut pixels, column + dx, row + dy, speckle_colour, 0x5B);
                    drawn += 1;
                }
            }
            contents.speckles += 1;
            contents.speckle_pixels += drawn;
        }
    }

    let image = RgbImage::from_raw(width as u32, height as u32, pixels)
        .unwrap_or_else(|| RgbImage::new(width as u32, height as u32));
    (image, contents)
}

/// Fills `line` with repeats of a pixel: a 16-pixel block built once, then copied in
/// fixed-size chunks the compiler turns into vector moves.
fn fill_with_pattern(line: &mut [u8], pixel: &[u8; 3]) {
    let mut block = [0u8; 48];
    for chunk in block.chunks_exact_mut(3) {
        chunk.copy_from_slice(pixel);
    }
    let mut chunks = line.chunks_exact_mut(48);
    for chunk in &mut chunks {
        chunk.copy_from_slice(&block);
    }
    let rest = chunks.into_remainder();
    let length = rest.len();
    rest.copy_from_slice(&block[..length]);
}

fn gcd(mut a: usize, mut b: usize) -> usize {
    while b != 0 {
        (a, b) = (b, a % b);
    }
    a
}

/// The head's mechanics: where it points, and where it was told to point.
#[derive(Debug, Clone, Copy, PartialEq)]
struct HeadMechanics {
    pan_rad: f64,
    tilt_rad: f64,
    /// Zoom as lens travel, 0 (wide) … 1 (tele): the zoom motor moves it linearly.
    zoom_travel: f64,
    target: (f64, f64, f64),
}

impl HeadMechanics {
    fn moving(&self) -> bool {
        (self.pan_rad - self.target.0).abs() > 1e-9
            || (self.tilt_rad - self.target.1).abs() > 1e-9
            || (self.zoom_travel - self.target.2).abs() > 1e-9
    }

    fn advance(&mut self, config: &CameraConfig, elapsed_s: f64) {
        let approach = |from: f64, to: f64, step: f64| {
            if (to - from).abs() <= step {
                to
            } else {
                from + step * (to - from).signum()
            }
        };
        self.pan_rad = approach(
            self.pan_rad,
            self.target.0,
            config.pan_speed_rad_per_s * elapsed_s,
        );
        self.tilt_rad = approach(
            self.tilt_rad,
            self.target.1,
            config.tilt_speed_rad_per_s * elapsed_s,
        );
        self.zoom_travel = approach(
            self.zoom_travel,
            self.target.2,
            elapsed_s / config.zoom_full_travel_s,
        );
    }

    fn zoom_ratio(&self, config: &CameraConfig) -> f64 {
        config.max_zoom_ratio().max(1.0).powf(self.zoom_travel)
    }
}

/// The simulated camera head: a [`HeadDriver`] that moves at the VC-C4's speeds and
/// renders a frame every `frame_period` from the robot's true pose, with the rings its
/// [`SimDispenser`] has laid.
///
/// Frames go into `RobotState::camera` with the head state at the moment they were
/// taken; the head state into `RobotState::head` at every head tick and frame.
#[derive(Debug)]
pub struct SimHead {
    world: Arc<World>,
    config: CameraConfig,
    truth: watch::Receiver<GroundTruth>,
    rings: watch::Receiver<Vec<PlacedRing>>,
    obstacles: Option<watch::Receiver<Obstacles>>,
    /// The rings other robots' dispensers laid on the same floor.
    other_rings: Vec<watch::Receiver<Vec<PlacedRing>>>,
}

/// What comes with a [`SimHead`]: the dispenser that lays the rings it sees.
#[derive(Debug)]
pub struct SimHeadChannels {
    pub dispenser: SimDispenser,
    /// The rings on the floor, where they truly are (for the measuring side only).
    pub rings: watch::Receiver<Vec<PlacedRing>>,
}

impl SimHead {
    /// A head in `world` that reads the robot's true pose from `truth` (the receiver
    /// [`crate::SimBase::new`] returns), with its ring dispenser. The configuration is
    /// checked when the driver starts.
    #[must_use]
    pub fn new(
        world: Arc<World>,
        config: CameraConfig,
        truth: watch::Receiver<GroundTruth>,
    ) -> (SimHead, SimHeadChannels) {
        let initial: Vec<PlacedRing> = config
            .initial_rings
            .iter()
            .map(|&(x_m, y_m)| PlacedRing {
                x_m,
                y_m,
                dropped_at: Stamp::ZERO,
                estimated_in_map: None,
            })
            .collect();
        let (rings, ring_receiver) = watch::channel(initial);
        let (config_seed, config_scatter_sigma_m) = (config.seed, config.dispenser.scatter_sigma_m);
        (
            SimHead {
                world,
                config,
                truth: truth.clone(),
                rings: ring_receiver.clone(),
                obstacles: None,
                other_rings: Vec::new(),
            },
            SimHeadChannels {
                dispenser: SimDispenser {
                    truth,
                    rings,
                    scatter_sigma_m: config_scatter_sigma_m,
                    rng: ChaCha8Rng::seed_from_u64(mix(config_seed ^ 0xD15_9E45)),
                },
                rings: ring_receiver,
            },
        )
    }
}

/// The simulated ring dispenser: a [`RingDispenser`] that lays each requested ring at
/// the robot's **true centre** (it drops the ring through the body's middle), whatever
/// the robot believes, at once, give or take the [`DispenserModel`]'s scatter.
#[derive(Debug)]
pub struct SimDispenser {
    truth: watch::Receiver<GroundTruth>,
    rings: watch::Sender<Vec<PlacedRing>>,
    scatter_sigma_m: f64,
    rng: ChaCha8Rng,
}

impl RingDispenser for SimDispenser {
    async fn run(mut self, mut link: DispenserLink) -> Result<(), DriverError> {
        link.state
            .send_modify(|state| state.dispenser_ready(link.clock.now()));
        while let Some(request) = link.next_request().await {
            if link.state.is_closed() {
                return Err(DriverError::StateClosed);
            }
            let now = link.clock.now();
            let truth = *self.truth.borrow();
            let mut scatter = || self.scatter_sigma_m * self.rng.sample::<f64, _>(StandardNormal);
            let (x_m, y_m) = (truth.pose.x_m + scatter(), truth.pose.y_m + scatter());
            self.rings.send_modify(|rings| {
                rings.push(PlacedRing {
                    x_m,
                    y_m,
                    dropped_at: now,
                    estimated_in_map: Some(request.estimated_in_map),
                });
            });
            tracing::debug!(
                true_x_m = x_m,
                true_y_m = y_m,
                believed_x_m = request.estimated_in_map.x_m,
                believed_y_m = request.estimated_in_map.y_m,
                "ring dropped"
            );
            link.state.send_modify(|state| state.ring_laid(now));
        }
        Ok(())
    }
}

/// The pan axis in the map frame for a robot at `robot`.
fn mount_position(config: &CameraConfig, robot: &Pose2D) -> (f64, f64) {
    let (sin, cos) = robot.theta_rad.sin_cos();
    (
        robot.x_m + cos * config.mount_x_m - sin * config.mount_y_m,
        robot.y_m + sin * config.mount_x_m + cos * config.mount_y_m,
    )
}

/// The head's report of itself: its angles as the head reads them back (with this run's
/// offsets, a frame's noise when `noisy`, and the read-back step).
fn head_state(
    config: &CameraConfig,
    head: &HeadMechanics,
    errors: &mut CameraTruth,
    noisy: bool,
    stamp: Stamp,
) -> HeadState {
    let zoom_ratio = head.zoom_ratio(config);
    let (horizontal_fov_rad, vertical_fov_rad) = config.fields_of_view_rad(zoom_ratio);
    let (pan_bias_rad, tilt_bias_rad) = (errors.pan_bias_rad, errors.tilt_bias_rad);
    HeadState {
        pan_rad: errors.report(head.pan_rad, pan_bias_rad, noisy),
        tilt_rad: errors.report(head.tilt_rad, tilt_bias_rad, noisy),
        zoom_ratio,
        horizontal_fov_rad,
        vertical_fov_rad,
        moving: head.moving(),
        stamp,
    }
}

impl SimHead {
    /// The camera in a world where people walk and doors open and close, where the
    /// base ([`crate::SimBase::obstacles`]) says they are.
    #[must_use]
    pub fn with_obstacles(mut self, obstacles: watch::Receiver<Obstacles>) -> Self {
        self.obstacles = Some(obstacles);
        self
    }

    /// The camera on a floor other robots lay rings on too: it sees theirs as its own
    /// (they are alike).
    #[must_use]
    pub fn with_other_rings(mut self, rings: Vec<watch::Receiver<Vec<PlacedRing>>>) -> Self {
        self.other_rings = rings;
        self
    }

    fn clamp_target(&self, command: &HeadCommand) -> (f64, f64, f64) {
        let config = &self.config;
        let finite_or =
            |value: f64, fallback: f64| if value.is_finite() { value } else { fallback };
        let max_ratio = config.max_zoom_ratio().max(1.0);
        let ratio = finite_or(command.zoom_ratio, 1.0).clamp(1.0, max_ratio);
        let travel = if max_ratio > 1.0 {
            ratio.ln() / max_ratio.ln()
        } else {
            0.0
        };
        (
            finite_or(command.pan_rad, 0.0).clamp(config.pan_min_rad, config.pan_max_rad),
            finite_or(command.tilt_rad, 0.0).clamp(config.tilt_min_rad, config.tilt_max_rad),
            travel,
        )
    }
}

impl HeadDriver for SimHead {
    async fn run(self, link: HeadLink) -> Result<(), DriverError> {
        self.config
            .validate()
            .map_err(|error| DriverError::Config(error.to_string()))?;
        let config = self.config.clone();
        let start_pan = config
            .initial_pan_rad
            .clamp(config.pan_min_rad, config.pan_max_rad);
        let start_tilt = config
            .initial_tilt_rad
            .clamp(config.tilt_min_rad, config.tilt_max_rad);
        let mut head = HeadMechanics {
            pan_rad: start_pan,
            tilt_rad: start_tilt,
            zoom_travel: 0.0,
            target: (start_pan, start_tilt, 0.0),
        };
        // The renderer sees the lens where it truly is; the reports and the profile say
        // where it should be.
        let mut truth_errors = config.errors.draw(config.seed);
        let renderer = CameraRenderer::new(CameraConfig {
            height_m: config.height_m + truth_errors.lens_height_error_m,
            ..config.clone()
        });
        let mut last_command: Option<HeadCommand> = None;
        let mut last_advance = link.clock.now();
        let mut frame_index = 0u64;
        let mut frames = FramePool::default();
        let mut floor_rings: Vec<PlacedRing> = Vec::new();
        let first_report = head_state(&config, &head, &mut truth_errors, false, last_advance);
        link.state.send_modify(|state| {
            state.head = Some(first_report);
            state.head_link = LinkHealth {
                connected: true,
                ..LinkHealth::default()
            };
        });
        let mut head_ticks = tokio::time::interval(config.head_period);
        head_ticks.set_missed_tick_behavior(MissedTickBehavior::Delay);
        let mut frame_ticks = tokio::time::interval(config.frame_period);
        frame_ticks.set_missed_tick_behavior(MissedTickBehavior::Delay);
        loop {
            enum Event {
                Head,
                Frame,
            }
            // Biased: the order of readiness must not depend on a random draw.
            let event = tokio::select! {
                biased;
                () = link.shutdown.cancelled() => break,
                _ = frame_ticks.tick() => Event::Frame,
                _ = head_ticks.tick() => Event::Head,
            };
            if link.state.is_closed() {
                return Err(DriverError::StateClosed);
            }
            let now = link.clock.now();
            let was_moving = head.moving();
            head.advance(&config, now.saturating_sub(last_advance).as_secs_f64());
            last_advance = now;
            let command = *link.commands.borrow();
            if let Some(command) = command
                && last_command != Some(command)
            {
                last_command = Some(command);
                head.target = self.clamp_target(&command);
            }
            match event {
                Event::Head => {
                    if was_moving || head.moving() {
                        let state_now = head_state(&config, &head, &mut truth_errors, false, now);
                        link.state.send_modify(|state| state.head = Some(state_now));
                    }
                }
                Event::Frame => {
                    let truth = *self.truth.borrow();
                    let (eye_x_m, eye_y_m) = mount_position(&config, &truth.pose);
                    let view_heading_rad =
                        truth.pose.theta_rad + head.pan_rad + config.pan_offset_rad;
                    let pose = CameraPose {
                        robot: truth.pose,
                        pan_rad: head.pan_rad,
                        tilt_rad: head.tilt_rad
                            + truth_errors.floor_pitch_rad(eye_x_m, eye_y_m, view_heading_rad),
                        zoom_ratio: head.zoom_ratio(&config),
                    };
                    // With no free frame, an empty one: the renderer sizes it.
                    let recycled = frames.take_free().unwrap_or_default();
                    floor_rings.clear();
                    floor_rings.extend_from_slice(&self.rings.borrow());
                    for other in &self.other_rings {
                        floor_rings.extend_from_slice(&other.borrow());
                    }
                    let obstacles = self
                        .obstacles
                        .as_ref()
                        .map(|obstacles| obstacles.borrow().clone())
                        .unwrap_or_default();
                    let (image, _) = renderer.render_among(
                        &self.world,
                        &obstacles,
                        &pose,
                        &floor_rings,
                        frame_index,
                        recycled,
                    );
                    frame_index += 1;
                    let state_now = head_state(&config, &head, &mut truth_errors, true, now);
                    let frame = CameraFrame {
                        image: frames.publish(image),
                        head: state_now,
                        stamp: now,
                    };
                    link.state.send_modify(|state| {
                        state.head = Some(state_now);
                        state.camera = Some(frame);
                        state.head_link.frames_ok += 1;
                    });
                }
            }
        }
        head.target = (head.pan_rad, head.tilt_rad, head.zoom_travel);
        let stopped = head_state(&config, &head, &mut truth_errors, false, link.clock.now());
        link.state.send_modify(|state| state.head = Some(stopped));
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mage_robot::{DispenserLink, RobotState, RunClock};
    use tokio_util::sync::CancellationToken;

    #[test]
    fn a_frame_rendered_into_stale_pixels_equals_a_fresh_one() {
        let world = World::builtin("hicks").expect("built in");
        let renderer = CameraRenderer::new(CameraConfig::default());
        let pose = |x_m: f64, pan_rad: f64| CameraPose {
            robot: Pose2D::new(x_m, 4.45, 0.0),
            pan_rad,
            tilt_rad: -0.4,
            zoom_ratio: 1.0,
        };
        let ring = PlacedRing {
            x_m: 6.5,
            y_m: 4.45,
            dropped_at: Duration::ZERO,
            estimated_in_map: None,
        };
        let (first, _) = renderer.render(&world, &pose(5.0, 0.0), &[ring], 0);
        let (fresh, contents) = renderer.render(&world, &pose(3.0, 0.5), &[], 1);
        let (recycled, recycled_contents) =
            renderer.render_into(&world, &pose(3.0, 0.5), &[], 1, first);
        assert_eq!(recycled, fresh);
        assert_eq!(recycled_contents, contents);
        let (width, height) = fresh.dimensions();
        let garbage = RgbImage::from_pixel(width, height, image::Rgb([0xAB, 0x00, 0xFF]));
        let (from_garbage, _) = renderer.render_into(&world, &pose(3.0, 0.5), &[], 1, garbage);
        assert_eq!(from_garbage, fresh);
    }

    #[test]
    fn the_pool_reuses_a_frame_only_once_no_reader_holds_it() {
        let mut pool = FramePool::default();
        let reader = pool.publish(RgbImage::new(4, 3));
        assert!(pool.take_free().is_none(), "a reader still holds the frame");
        drop(reader);
        let free = pool.take_free().expect("the frame is free again");
        assert_eq!(free.dimensions(), (4, 3));
        assert!(
            pool.take_free().is_none(),
            "the pool gave its one frame away"
        );
        let readers: Vec<_> = (0..FramePool::MOST_FRAMES + 5)
            .map(|_| pool.publish(RgbImage::new(1, 1)))
            .collect();
        assert_eq!(pool.published.len(), FramePool::MOST_FRAMES);
        drop(readers);
        assert!(pool.take_free().is_some());
    }

    #[test]
    fn the_pool_holds_its_bytes_worth_of_large_frames_and_tries_only_the_oldest() {
        let mut pool = FramePool::default();
        // 1 MiB frames: 1024 × 341 pixels of 3 bytes is just under.
        let mut readers: Vec<_> = (0..40)
            .map(|_| pool.publish(RgbImage::new(1024, 341)))
            .collect();
        assert_eq!(
            pool.published.len(),
            FramePool::MOST_BYTES / (1024 * 341 * 3)
        );
        // Only the newest frame is let go of: it is not among the oldest tried.
        readers.pop();
        assert!(pool.take_free().is_none());
        // The reader of the oldest frame the pool still holds lets go.
        let oldest_pooled = 40 - pool.published.len();
        drop(readers.remove(oldest_pooled));
        assert!(pool.take_free().is_some(), "the oldest frame is free");
    }

    #[tokio::test(start_paused = true)]
    async fn the_head_moves_at_its_speed_renders_frames_and_lays_rings_at_the_truth() {
        let world = Arc::new(World::builtin("hicks").expect("built in"));
        let truth_pose = Pose2D::new(5.0, 4.45, 0.0);
        let (_truth_sender, truth) = watch::channel(GroundTruth {
            pose: truth_pose,
            ..GroundTruth::default()
        });
        // A perfect head and dispenser, to see the mechanics exactly.
        let perfect = CameraConfig {
            errors: CameraErrorModel::none(),
            dispenser: DispenserModel {
                scatter_sigma_m: 0.0,
            },
            ..CameraConfig::default()
        };
        let (head, channels) = SimHead::new(world, perfect, truth);
        let (state_sender, state) = watch::channel(RobotState::default());
        let (commands_sender, commands) = watch::channel(None);
        let (drops, requests) = tokio::sync::mpsc::channel(4);
        let shutdown = CancellationToken::new();
        let clock = RunClock::start();
        let dispenser = tokio::spawn(channels.dispenser.run(DispenserLink {
            state: state_sender.clone(),
            requests,
            clock,
            shutdown: shutdown.clone(),
        }));
        let link = HeadLink {
            state: state_sender,
            commands,
            clock,
            shutdown: shutdown.clone(),
        };
        let task = tokio::spawn(head.run(link));
        tokio::time::sleep(Duration::from_millis(1)).await;
        assert_eq!(state.borrow().dispenser.map(|report| report.laid), Some(0));
        let parked = state.borrow().head.expect("published at start");
        assert!((parked.tilt_rad - (-25.0_f64).to_radians()).abs() < 1e-9);
        assert!(state.borrow().head_link.connected);

        // Beyond the range: clamped to +100°, reached at 90°/s.
        commands_sender.send_replace(Some(HeadCommand {
            pan_rad: 3.0,
            tilt_rad: -0.4,
            zoom_ratio: 1.0,
            issued_at: Duration::ZERO,
        }));
        tokio::time::sleep(Duration::from_millis(500)).await;
        let halfway = state.borrow().head.expect("head state");
        assert!(halfway.moving);
        let expected = 90.0_f64.to_radians() * 0.5;
        assert!((halfway.pan_rad - expected).abs() < 0.16, "{halfway:?}");
        tokio::time::sleep(Duration::from_millis(1000)).await;
        let there = state.borrow().head.expect("head state");
        assert!(!there.moving);
        assert!((there.pan_rad - 100.0_f64.to_radians()).abs() < 1e-9);
        assert!((there.tilt_rad + 0.4).abs() < 1e-9);
        let frames = state.borrow().head_link.frames_ok;
        assert!((7..=9).contains(&frames), "{frames} frames in 1.5 s");
        let frame = state.borrow().camera.clone().expect("a frame");
        assert_eq!((frame.image.width(), frame.image.height()), (160, 120));
        assert_eq!(frame.head.pan_rad, there.pan_rad);

        let believed = Pose2D::new(4.0, 4.0, 0.1);
        drops
            .send(mage_robot::RingDrop {
                estimated_in_map: believed,
                requested_at: Duration::ZERO,
            })
            .await
            .expect("the dispenser listens");
        tokio::time::sleep(Duration::from_millis(1)).await;
        let rings = channels.rings.borrow().clone();
        assert_eq!(rings.len(), 1);
        assert_eq!(
            (rings[0].x_m, rings[0].y_m),
            (truth_pose.x_m, truth_pose.y_m)
        );
        assert_eq!(rings[0].estimated_in_map, Some(believed));
        let report = state.borrow().dispenser.expect("the dispenser reports");
        assert_eq!(report.laid, 1);

        shutdown.cancel();
        assert_eq!(task.await.expect("no panic"), Ok(()));
        assert_eq!(dispenser.await.expect("no panic"), Ok(()));
    }

    /// The head under `config` pointed at pan 0.5, tilt −0.4 for two seconds, a ring
    /// dropped: the last frame, the head's reports at each frame, and the ring.
    async fn pointed_head(config: CameraConfig) -> (CameraFrame, Vec<HeadState>, PlacedRing) {
        let world = Arc::new(World::builtin("hicks").expect("built in"));
        let truth_pose = Pose2D::new(5.0, 4.45, 0.0);
        let (_truth_sender, truth) = watch::channel(GroundTruth {
            pose: truth_pose,
            ..GroundTruth::default()
        });
        let (head, channels) = SimHead::new(world, config, truth);
        let (state_sender, mut state) = watch::channel(RobotState::default());
        let (_commands_sender, commands) = watch::channel(Some(HeadCommand {
            pan_rad: 0.5,
            tilt_rad: -0.4,
            zoom_ratio: 1.0,
            issued_at: Duration::ZERO,
        }));
        let (drops, requests) = tokio::sync::mpsc::channel(4);
        let shutdown = CancellationToken::new();
        let clock = RunClock::start();
        let dispenser = tokio::spawn(channels.dispenser.run(DispenserLink {
            state: state_sender.clone(),
            requests,
            clock,
            shutdown: shutdown.clone(),
        }));
        let task = tokio::spawn(head.run(HeadLink {
            state: state_sender,
            commands,
            clock,
            shutdown: shutdown.clone(),
        }));
        let mut reports = Vec::new();
        let mut last_frame = None;
        while clock.now() < Duration::from_secs(4) {
            tokio::time::sleep(Duration::from_millis(200)).await;
            let frame = state.borrow_and_update().camera.clone();
            if let Some(frame) = frame
                && clock.now() > Duration::from_secs(2)
            {
                reports.push(frame.head);
                last_frame = Some(frame);
            }
        }
        drops
            .send(mage_robot::RingDrop {
                estimated_in_map: truth_pose,
                requested_at: clock.now(),
            })
            .await
            .expect("the dispenser listens");
        tokio::time::sleep(Duration::from_millis(1)).await;
        let ring = channels.rings.borrow()[0];
        shutdown.cancel();
        assert_eq!(task.await.expect("no panic"), Ok(()));
        assert_eq!(dispenser.await.expect("no panic"), Ok(()));
        (last_frame.expect("frames"), reports, ring)
    }

    #[tokio::test(start_paused = true)]
    async fn the_head_reports_its_angles_with_an_offset_noise_and_steps_and_rings_scatter() {
        let perfect = CameraConfig {
            errors: CameraErrorModel::none(),
            dispenser: DispenserModel {
                scatter_sigma_m: 0.0,
            },
            ..CameraConfig::default()
        };
        let (exact_frame, exact_reports, exact_ring) = pointed_head(perfect).await;
        assert!(
            exact_reports
                .iter()
                .all(|report| report.pan_rad == 0.5 && report.tilt_rad == -0.4)
        );
        assert_eq!((exact_ring.x_m, exact_ring.y_m), (5.0, 4.45));

        let config = CameraConfig::default();
        let model = config.errors;
        let (frame, reports, ring) = pointed_head(config).await;
        let bound =
            |bias_max: f64| bias_max + 4.0 * model.angle_noise_rad + model.readback_step_rad;
        let mut pan_errors = Vec::new();
        for report in &reports {
            for (reported, truth, bias_max) in [
                (report.pan_rad, 0.5, model.pan_bias_max_rad),
                (report.tilt_rad, -0.4, model.tilt_bias_max_rad),
            ] {
                assert!(
                    (reported - truth).abs() <= bound(bias_max),
                    "{reported} for {truth}"
                );
                let steps = reported / model.readback_step_rad;
                assert!(
                    (steps - steps.round()).abs() < 1e-6,
                    "{reported} is not a whole step"
                );
            }
            pan_errors.push(report.pan_rad - 0.5);
        }
        // One offset for the run, noise from frame to frame.
        assert!(
            pan_errors.iter().any(|error| *error != pan_errors[0]),
            "{pan_errors:?}"
        );
        let mean = pan_errors.iter().sum::<f64>() / pan_errors.len() as f64;
        assert!(mean.abs() > 0.0 && mean.abs() <= bound(model.pan_bias_max_rad));
        // The lens's true height and the floor's pitch change what the camera sees.
        assert_ne!(frame.image.as_raw(), exact_frame.image.as_raw());
        let scatter_m = (ring.x_m - 5.0).hypot(ring.y_m - 4.45);
        assert!(
            scatter_m > 0.0 && scatter_m < 0.15,
            "landed {scatter_m} m away"
        );
    }

    #[test]
    fn a_person_in_front_hides_a_ring_as_a_wall_would() {
        let world = World::builtin("hicks").expect("built in");
        let ring = PlacedRing {
            x_m: 7.0,
            y_m: 4.45,
            dropped_at: Duration::ZERO,
            estimated_in_map: None,
        };
        let pose = CameraPose {
            robot: Pose2D::new(5.0, 4.45, 0.0),
            pan_rad: 0.0,
            tilt_rad: -0.25,
            zoom_ratio: 1.0,
        };
        let renderer = CameraRenderer::new(CameraConfig::default());
        let render = |obstacles: &Obstacles| {
            renderer.render_among(&world, obstacles, &pose, &[ring], 0, RgbImage::new(0, 0))
        };
        let (open_view, seen) = render(&Obstacles::default());
        assert!(seen.ring_pixels[0] > 20, "{seen:?}");
        let person = Obstacles {
            discs: vec![crate::Disc {
                x_m: 6.0,
                y_m: 4.45,
                radius_m: 0.25,
            }],
            slabs: Vec::new(),
        };
        let (blocked_view, hidden) = render(&person);
        assert_eq!(hidden.ring_pixels[0], 0, "{hidden:?}");
        assert_ne!(open_view, blocked_view);
    }

    #[test]
    fn a_mount_ahead_of_the_centre_sees_what_a_camera_moved_ahead_sees() {
        let world = World::builtin("hicks").expect("built in");
        let ring = PlacedRing {
            x_m: 6.2,
            y_m: 4.6,
            dropped_at: Duration::ZERO,
            estimated_in_map: None,
        };
        let centre = CameraConfig {
            mount_x_m: 0.0,
            ..CameraConfig::default()
        };
        let ahead = CameraConfig {
            mount_x_m: 0.3,
            pan_offset_rad: 0.1,
            ..centre.clone()
        };
        let pose = |x_m: f64, pan_rad: f64| CameraPose {
            robot: Pose2D::new(x_m, 4.45, 0.0),
            pan_rad,
            tilt_rad: -0.4,
            zoom_ratio: 1.0,
        };
        let (mounted, _) = CameraRenderer::new(ahead).render(&world, &pose(5.0, 0.0), &[ring], 0);
        let (moved, _) =
            CameraRenderer::new(centre.clone()).render(&world, &pose(5.3, 0.1), &[ring], 0);
        assert_eq!(mounted, moved);
        let (centred, _) =
            CameraRenderer::new(centre.clone()).render(&world, &pose(5.0, 0.0), &[ring], 0);
        assert_ne!(mounted, centred);
    }

    #[tokio::test(start_paused = true)]
    async fn a_bad_configuration_is_refused_at_start() {
        let world = Arc::new(World::builtin("hicks").expect("built in"));
        let (_truth_sender, truth) = watch::channel(GroundTruth::default());
        let config = CameraConfig {
            ring_outer_radius_m: 0.01,
            ..CameraConfig::default()
        };
        let (head, _channels) = SimHead::new(world, config, truth);
        let (state_sender, _state) = watch::channel(RobotState::default());
        let (_commands_sender, commands) = watch::channel(None);
        let link = HeadLink {
            state: state_sender,
            commands,
            clock: RunClock::start(),
            shutdown: CancellationToken::new(),
        };
        let error = head.run(link).await.expect_err("refused");
        assert!(error.to_string().contains("ring_outer_radius_m"), "{error}");
    }

    #[test]
    fn fields_of_view_follow_the_zoom() {
        let config = CameraConfig::default();
        let (wide_h, wide_v) = config.fields_of_view_rad(1.0);
        assert!((wide_h - 45.0_f64.to_radians()).abs() < 1e-12);
        assert!(wide_v < wide_h);
        // The VC-C4's 16× optical zoom (vcc4.md §3.4).
        assert!((config.max_zoom_ratio() - 16.0).abs() < 1e-9);
        let (tele_h, _) = config.fields_of_view_rad(config.max_zoom_ratio());
        assert!(
            (tele_h - 2.966_f64.to_radians()).abs() < 1e-4,
            "{}",
            tele_h.to_degrees()
        );
    }
}
