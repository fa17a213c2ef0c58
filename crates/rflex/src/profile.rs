//! Robot profiles: the per-robot constants of rflex.md §5 and the judgement calls of the
//! spec, as TOML files in `profiles/`, embedded in the crate and loadable by name or path.
//!
//! A profile also yields the [`RobotProfile`] the layers above see, so the geometry a
//! driver publishes against and the geometry the reactive layer reasons with are one.

use crate::decoder::Stuffing;
use crate::message::{Axis, AxisVelocity};
use mage_robot::{
    BatteryThresholds, BumperPanel, CameraAngleModel, CameraMount, JoystickScale, MotionLimits,
    RangeSensorSpec, RobotProfile, TransducerPose,
};
use serde::Deserialize;
use std::path::Path;
use std::time::Duration;

/// The profiles shipped with the crate: name and TOML text.
pub const BUILTIN_PROFILES: [(&str, &str); 3] = [
    (
        "magellan-pro",
        include_str!("../profiles/magellan-pro.toml"),
    ),
    ("magellan", include_str!("../profiles/magellan.toml")),
    ("b21r", include_str!("../profiles/b21r.toml")),
];

/// A profile that cannot be loaded or cannot describe a robot.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProfileError {
    #[error("no built-in rFlex profile `{name}` and no such file (built in: {known})")]
    NotFound { name: String, known: String },
    #[error("cannot read rFlex profile {path}: {reason}")]
    Read { path: String, reason: String },
    #[error("rFlex profile {source_name}: {reason}")]
    Parse { source_name: String, reason: String },
    #[error("rFlex profile `{profile}`: {reason}")]
    Invalid { profile: String, reason: String },
    #[error(transparent)]
    Robot(#[from] mage_robot::ProfileError),
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkConfig {
    pub baud: u32,
    pub stuffing: Stuffing,
    pub silence_timeout_ms: u64,
    pub command_gap_ms: u64,
    pub reconnect_backoff_min_ms: u64,
    pub reconnect_backoff_max_ms: u64,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OdometryConfig {
    pub distance_raw_per_m: f64,
    pub angle_raw_per_rad: f64,
    pub report_period_us: u32,
    pub max_step_m: f64,
    pub max_turn_rad: f64,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MotionConfig {
    pub resend_period_ms: u64,
    pub translate_accel_m_per_s2: f64,
    pub translate_torque: u32,
    pub rotate_accel_raw: u32,
    pub rotate_torque: u32,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BatteryConfig {
    pub volts_per_raw: f64,
    pub offset_v: f64,
    pub status_period_ms: u64,
    /// The planner's thresholds (all three, or none: no battery reactions).
    #[serde(default)]
    pub warn_v: Option<f64>,
    #[serde(default)]
    pub return_home_v: Option<f64>,
    #[serde(default)]
    pub stop_v: Option<f64>,
}

/// Transducers evenly spaced on a ring, or at listed headings.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RingConfig {
    pub radius_m: f64,
    #[serde(default)]
    pub first_heading_deg: f64,
    #[serde(default)]
    pub step_deg: f64,
    #[serde(default)]
    pub count: usize,
    /// When given, these headings replace first/step/count.
    #[serde(default)]
    pub headings_deg: Option<Vec<f64>>,
}

impl RingConfig {
    fn headings_deg(&self) -> Vec<f64> {
        match &self.headings_deg {
            Some(headings) => headings.clone(),
            None => (0..self.count)
                .map(|k| self.first_heading_deg + self.step_deg * k as f64)
                .collect(),
        }
    }

    fn poses(&self) -> impl Iterator<Item = TransducerPose> + '_ {
        self.headings_deg()
            .into_iter()
            .map(|deg| TransducerPose::on_ring(self.radius_m, deg.to_radians()))
    }
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SonarConfig {
    pub enabled: bool,
    pub raw_per_m: f64,
    pub no_echo_raw: u16,
    pub echo_delay_us: u32,
    pub ping_delay_us: u32,
    pub set_delay_us: u32,
    pub ids_per_bank: u8,
    /// Transducers on each board, board 0 first.
    pub banks: Vec<u8>,
    pub min_range_m: f64,
    pub max_range_m: f64,
    pub cone_deg: f64,
    pub rings: Vec<RingConfig>,
}

impl SonarConfig {
    /// The transducers on every board.
    #[must_use]
    pub fn transducer_count(&self) -> u32 {
        self.banks.iter().map(|&n| u32::from(n)).sum()
    }

    /// A whole ring of pings at the delays SONAR_RUN asks for, every transducer one after
    /// another: the slowest the controller can take to report each one once.
    #[must_use]
    pub fn ring_period(&self) -> Duration {
        let ping_us = u64::from(self.echo_delay_us) + u64::from(self.ping_delay_us);
        Duration::from_micros(
            ping_us * u64::from(self.transducer_count()) + u64::from(self.set_delay_us),
        )
    }
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IrConfig {
    /// Whether the driver turns the IR ring on; it does so only for a calibrated ring.
    pub enabled: bool,
    /// The conversion below was measured on this robot (`mage calibrate ir`). An
    /// uncalibrated ring stays off: its readings would feed the reactive layer nonsense.
    #[serde(default)]
    pub calibrated: bool,
    pub run_parameters: [u32; 5],
    pub base_bank: usize,
    /// Sensors used on each board, board 0 first (at most 8).
    pub banks: Vec<u8>,
    pub coefficient_m: f64,
    pub near_clip_m: f64,
    pub far_clip_m: f64,
    pub cone_deg: f64,
    pub rings: Vec<RingConfig>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DioConfig {
    pub report_period_us: u32,
}

/// How DIO reports name bumpers (rflex.md §5.4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BumperStyle {
    /// Magellan: each address holds eight bumpers, one per data bit.
    Bit,
    /// B21r: one panel per address; any of the data's low four bits means pressed.
    Addr,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BumperRingConfig {
    pub first_heading_deg: f64,
    pub step_deg: f64,
    pub count: usize,
    pub half_width_deg: f64,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BumperConfig {
    pub style: BumperStyle,
    pub base_address: u8,
    pub count: usize,
    pub rings: Vec<BumperRingConfig>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BodyConfig {
    pub radius_m: f64,
    pub wheel_base_m: f64,
}

/// The camera on its pan-tilt head (`[camera]`): every field must be given, since a
/// guessed lens height or mount puts every ring in the wrong place.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSection {
    /// The lens's height above the floor.
    pub height_m: f64,
    /// The pan axis in `base_link`: forward and left of the robot's centre.
    pub x_m: f64,
    pub y_m: f64,
    /// The mount's own error: where zero pan points (counter-clockwise positive) and how
    /// far zero tilt is tilted up.
    pub pan_offset_deg: f64,
    pub tilt_offset_deg: f64,
    pub wide_horizontal_fov_deg: f64,
    pub max_zoom_ratio: f64,
    pub aspect_height_over_width: f64,
    /// `paper` (the paper's linear angle formulas) or `pinhole`.
    pub angle_model: CameraAngleModel,
}

impl CameraSection {
    fn mount(&self) -> CameraMount {
        CameraMount {
            height_m: self.height_m,
            x_m: self.x_m,
            y_m: self.y_m,
            pan_offset_rad: self.pan_offset_deg.to_radians(),
            tilt_offset_rad: self.tilt_offset_deg.to_radians(),
            wide_horizontal_fov_rad: self.wide_horizontal_fov_deg.to_radians(),
            max_zoom_ratio: self.max_zoom_ratio,
            aspect_height_over_width: self.aspect_height_over_width,
            angle_model: self.angle_model,
        }
    }
}

/// The controller's on-board joystick (`[joystick]`, optional, as is every field): how
/// its raw axes read ([`JoystickScale`]; a field left out takes its default, a full scale
/// of 100 raw \[inferred\] and stick right turning clockwise, rflex.md §7 item 8). Whether
/// the driver polls the stick is the caller's choice (`RflexBase::with_joystick`).
#[derive(Debug, Clone, Copy, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JoystickSection {
    /// The raw reading of either axis at full deflection; positive.
    #[serde(default)]
    pub full_scale_raw: Option<f64>,
    /// 1 if pushing the stick right (x positive) turns the robot counter-clockwise, −1
    /// if clockwise.
    #[serde(default)]
    pub rotation_sign: Option<f64>,
}

impl JoystickSection {
    fn scale(&self) -> JoystickScale {
        let defaults = JoystickScale::default();
        JoystickScale {
            full_scale_raw: self.full_scale_raw.unwrap_or(defaults.full_scale_raw),
            rotation_sign: self.rotation_sign.unwrap_or(defaults.rotation_sign),
        }
    }
}

/// Everything the driver needs to know about one robot.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RflexProfile {
    pub name: String,
    pub link: LinkConfig,
    pub odometry: OdometryConfig,
    pub motion: MotionConfig,
    pub battery: BatteryConfig,
    pub sonar: SonarConfig,
    pub ir: IrConfig,
    pub dio: DioConfig,
    pub bumpers: BumperConfig,
    pub body: BodyConfig,
    pub limits: MotionLimits,
    /// The camera, if the robot carries one.
    #[serde(default)]
    pub camera: Option<CameraSection>,
    /// The on-board joystick's scaling (defaults without the table).
    #[serde(default)]
    pub joystick: JoystickSection,
    /// The geometry for the layers, derived from the sections above.
    #[serde(skip)]
    pub robot: RobotProfile,
}

/// A TOML error on one line: its message and where it is (the crate's own text draws
/// the offending line underneath, over several).
fn one_line(error: &toml::de::Error, text: &str) -> String {
    let message = error.message().trim().replace('\n', "; ");
    match error.span() {
        Some(span) => {
            let line = text
                .get(..span.start)
                .map_or(1, |before| before.matches('\n').count() + 1);
            format!("line {line}: {message}")
        }
        None => message,
    }
}

/// Bumpers per address in the "bit" style.
const BUMPERS_PER_ADDRESS: usize = 8;
/// The B21r panel's four switches.
const ADDR_STYLE_SWITCH_MASK: u16 = 0x0F;

impl RflexProfile {
    /// A built-in profile by name (`magellan-pro`, `magellan`, `b21r`), or else a TOML
    /// file at that path.
    ///
    /// # Errors
    /// If neither exists, the file cannot be read, or the profile is not valid.
    pub fn load(name_or_path: &str) -> Result<Self, ProfileError> {
        if let Some((_, text)) = BUILTIN_PROFILES
            .iter()
            .find(|(name, _)| *name == name_or_path)
        {
            return Self::from_toml_str(text, name_or_path);
        }
        let path = Path::new(name_or_path);
        if !path.is_file() {
            return Err(ProfileError::NotFound {
                name: name_or_path.to_owned(),
                known: BUILTIN_PROFILES.map(|(name, _)| name).join(", "),
            });
        }
        let text = std::fs::read_to_string(path).map_err(|error| ProfileError::Read {
            path: path.display().to_string(),
            reason: error.to_string(),
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// The Magellan Pro, the default robot.
    ///
    /// # Errors
    /// Never for the shipped file (a test checks it); the signature keeps faults typed.
    pub fn magellan_pro() -> Result<Self, ProfileError> {
        Self::load("magellan-pro")
    }

    /// Parses and validates a profile; `source_name` names it in errors.
    ///
    /// # Errors
    /// If the TOML does not describe a profile, or the profile is not valid.
    pub fn from_toml_str(text: &str, source_name: &str) -> Result<Self, ProfileError> {
        let mut profile: Self = toml::from_str(text).map_err(|error| ProfileError::Parse {
            source_name: source_name.to_owned(),
            reason: one_line(&error, text),
        })?;
        profile.robot = profile.derive_robot();
        profile.validate()?;
        Ok(profile)
    }

    fn derive_robot(&self) -> RobotProfile {
        let sonar = self
            .sonar
            .rings
            .iter()
            .flat_map(RingConfig::poses)
            .collect();
        let ir = self.ir.rings.iter().flat_map(RingConfig::poses).collect();
        let bumpers = self
            .bumpers
            .rings
            .iter()
            .flat_map(|ring| {
                (0..ring.count).map(move |k| BumperPanel {
                    heading_rad: (ring.first_heading_deg + ring.step_deg * k as f64).to_radians(),
                    half_width_rad: ring.half_width_deg.to_radians(),
                })
            })
            .collect();
        RobotProfile {
            name: self.name.clone(),
            body_radius_m: self.body.radius_m,
            wheel_base_m: self.body.wheel_base_m,
            sonar,
            sonar_spec: RangeSensorSpec {
                min_range_m: self.sonar.min_range_m,
                max_range_m: self.sonar.max_range_m,
                cone_rad: self.sonar.cone_deg.to_radians(),
            },
            ir,
            ir_spec: RangeSensorSpec {
                min_range_m: self.ir.near_clip_m,
                max_range_m: self.ir.far_clip_m,
                cone_rad: self.ir.cone_deg.to_radians(),
            },
            bumpers,
            limits: self.limits,
            camera: self.camera.as_ref().map(CameraSection::mount),
            battery: match (
                self.battery.warn_v,
                self.battery.return_home_v,
                self.battery.stop_v,
            ) {
                (Some(warn_v), Some(return_home_v), Some(stop_v)) => Some(BatteryThresholds {
                    warn_v,
                    return_home_v,
                    stop_v,
                }),
                _ => None,
            },
            joystick: self.joystick.scale(),
        }
    }

    pub(crate) fn validate(&self) -> Result<(), ProfileError> {
        self.robot.validate()?;
        let invalid = |reason: String| {
            Err(ProfileError::Invalid {
                profile: self.name.clone(),
                reason,
            })
        };
        let positive = [
            (
                "odometry.distance_raw_per_m",
                self.odometry.distance_raw_per_m,
            ),
            (
                "odometry.angle_raw_per_rad",
                self.odometry.angle_raw_per_rad,
            ),
            ("odometry.max_step_m", self.odometry.max_step_m),
            ("odometry.max_turn_rad", self.odometry.max_turn_rad),
            ("sonar.raw_per_m", self.sonar.raw_per_m),
            ("ir.coefficient_m", self.ir.coefficient_m),
        ];
        for (field, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return invalid(format!("{field} must be positive and finite, got {value}"));
            }
        }
        let accel = self.motion.translate_accel_m_per_s2;
        if !(accel.is_finite() && accel >= 0.0) {
            return invalid(format!(
                "motion.translate_accel_m_per_s2 must be finite and not negative, got {accel}"
            ));
        }
        if self.link.baud == 0 {
            return invalid("link.baud must not be 0".to_owned());
        }
        let thresholds = [
            self.battery.warn_v,
            self.battery.return_home_v,
            self.battery.stop_v,
        ];
        if thresholds.iter().any(Option::is_some) && thresholds.iter().any(Option::is_none) {
            return invalid(
                "battery: give warn_v, return_home_v and stop_v together, or none".to_owned(),
            );
        }
        // No host driver stuffs its frames (rflex.md §2.2, §7.1): a 0x1B among the bytes
        // of a command the driver sends as configured would read as a frame marker.
        let ir = self.ir.run_parameters;
        let sent_as_configured = [
            ("odometry.report_period_us", self.odometry.report_period_us),
            ("dio.report_period_us", self.dio.report_period_us),
            ("sonar.echo_delay_us", self.sonar.echo_delay_us),
            ("sonar.ping_delay_us", self.sonar.ping_delay_us),
            ("sonar.set_delay_us", self.sonar.set_delay_us),
            ("ir.run_parameters[0]", ir[0]),
            ("ir.run_parameters[1]", ir[1]),
            ("ir.run_parameters[2]", ir[2]),
            ("ir.run_parameters[3]", ir[3]),
            ("ir.run_parameters[4]", ir[4]),
        ];
        for (field, value) in sent_as_configured {
            if value.to_be_bytes().contains(&crate::frame::ESCAPE) {
                return invalid(format!(
                    "{field} = {value} ({value:#010x}) holds a byte 0x1B, which the controller takes for a frame marker; change it by one"
                ));
            }
        }
        let periods_ms = [
            ("link.silence_timeout_ms", self.link.silence_timeout_ms),
            (
                "link.reconnect_backoff_min_ms",
                self.link.reconnect_backoff_min_ms,
            ),
            ("motion.resend_period_ms", self.motion.resend_period_ms),
            ("battery.status_period_ms", self.battery.status_period_ms),
        ];
        for (field, value) in periods_ms {
            if value == 0 {
                return invalid(format!("{field} must not be 0"));
            }
        }
        if self.link.reconnect_backoff_max_ms < self.link.reconnect_backoff_min_ms {
            return invalid("link.reconnect_backoff_max_ms is below the minimum".to_owned());
        }
        if self.sonar.ids_per_bank == 0 {
            return invalid("sonar.ids_per_bank must not be 0".to_owned());
        }
        if let Some(bank) = self
            .sonar
            .banks
            .iter()
            .find(|&&count| count > self.sonar.ids_per_bank)
        {
            return invalid(format!(
                "a sonar board of {bank} transducers exceeds its {} ids",
                self.sonar.ids_per_bank
            ));
        }
        let sonar_ids = self.sonar.banks.len() * usize::from(self.sonar.ids_per_bank);
        if sonar_ids > 256 {
            return invalid(format!("{sonar_ids} sonar ids do not fit in one byte"));
        }
        let sonar_count: usize = self.sonar.banks.iter().map(|&n| usize::from(n)).sum();
        if sonar_count != self.robot.sonar.len() {
            return invalid(format!(
                "the sonar boards hold {sonar_count} transducers but the rings place {}",
                self.robot.sonar.len()
            ));
        }
        if self.ir.banks.iter().any(|&count| count > 8) {
            return invalid("an IR board has at most 8 sensors".to_owned());
        }
        let ir_count: usize = self.ir.banks.iter().map(|&n| usize::from(n)).sum();
        if ir_count != self.robot.ir.len() {
            return invalid(format!(
                "the IR boards hold {ir_count} sensors but the rings place {}",
                self.robot.ir.len()
            ));
        }
        if self.bumpers.count != self.robot.bumpers.len() {
            return invalid(format!(
                "{} bumpers announced but the rings place {}",
                self.bumpers.count,
                self.robot.bumpers.len()
            ));
        }
        Ok(())
    }

    /// The ring index of a sonar id (`16·board + k`), or `None` for an id no transducer
    /// of this robot carries.
    #[must_use]
    pub fn sonar_index(&self, id: u8) -> Option<usize> {
        let per_bank = self.sonar.ids_per_bank;
        let bank = usize::from(id / per_bank);
        let within = id % per_bank;
        let count = *self.sonar.banks.get(bank)?;
        (within < count).then(|| {
            let before: usize = self.sonar.banks[..bank]
                .iter()
                .map(|&n| usize::from(n))
                .sum();
            before + usize::from(within)
        })
    }

    /// Metres for a raw echo time; `None` for no echo or beyond the sonar's range.
    #[must_use]
    pub fn sonar_range_m(&self, raw: u16) -> Option<f64> {
        if raw == self.sonar.no_echo_raw {
            return None;
        }
        let range_m = f64::from(raw) / self.sonar.raw_per_m;
        // Under the minimum range the transducer is still ringing from its own ping: what
        // it hears then is itself, not an echo (the simulator reports the same).
        (self.sonar.min_range_m..=self.sonar.max_range_m)
            .contains(&range_m)
            .then_some(range_m)
    }

    /// Whether the driver turns the IR ring on: only a calibrated ring's ranges mean
    /// anything.
    #[must_use]
    pub fn ir_in_use(&self) -> bool {
        self.ir.enabled && self.ir.calibrated
    }

    /// The ring index of sensor `sensor` in the IR report's bank `report_bank`.
    #[must_use]
    pub fn ir_index(&self, report_bank: usize, sensor: usize) -> Option<usize> {
        let board = self.ir.base_bank + report_bank;
        let count = usize::from(*self.ir.banks.get(board)?);
        (sensor < count).then(|| {
            let before: usize = self.ir.banks[..board].iter().map(|&n| usize::from(n)).sum();
            before + sensor
        })
    }

    /// Metres for a raw IR value (`coefficient / raw²`): `None` when nothing is in range,
    /// `Some(0.0)` when something is nearer than the sensor can tell.
    #[must_use]
    pub fn ir_range_m(&self, raw: u8) -> Option<f64> {
        if raw == 0 {
            return None;
        }
        let range_m = self.ir.coefficient_m / f64::from(raw).powi(2);
        if range_m > self.ir.far_clip_m {
            None
        } else if range_m < self.ir.near_clip_m {
            Some(0.0)
        } else {
            Some(range_m)
        }
    }

    /// The bumpers a DIO report speaks for, as (index, pressed); empty for an address
    /// that is not a bump panel (the B21r's heading-home switch, for one).
    #[must_use]
    pub fn bumpers_of(&self, address: u8, data: u16) -> Vec<(usize, bool)> {
        let Some(offset) = address.checked_sub(self.bumpers.base_address) else {
            return Vec::new();
        };
        let offset = usize::from(offset);
        match self.bumpers.style {
            BumperStyle::Bit => (0..BUMPERS_PER_ADDRESS)
                .map(|bit| (offset * BUMPERS_PER_ADDRESS + bit, data & (1 << bit) != 0))
                .filter(|(index, _)| *index < self.bumpers.count)
                .collect(),
            BumperStyle::Addr if offset < self.bumpers.count => {
                vec![(offset, data & ADDR_STYLE_SWITCH_MASK != 0)]
            }
            BumperStyle::Addr => Vec::new(),
        }
    }

    /// Volts for a raw battery reading.
    #[must_use]
    pub fn battery_v(&self, raw: i32) -> f64 {
        f64::from(raw) * self.battery.volts_per_raw + self.battery.offset_v
    }

    /// The axis pair for a body velocity, clamped to the robot's limits (a non-finite
    /// value means stop). Truncates toward zero, as every driver does (rflex.md §4.1).
    #[must_use]
    pub fn velocity_commands(
        &self,
        translate_m_per_s: f64,
        rotate_rad_per_s: f64,
    ) -> [AxisVelocity; 2] {
        let clamp = |value: f64, limit: f64| {
            if value.is_finite() {
                value.clamp(-limit, limit)
            } else {
                0.0
            }
        };
        let translate = clamp(translate_m_per_s, self.limits.max_translate_m_per_s);
        let rotate = clamp(rotate_rad_per_s, self.limits.max_rotate_rad_per_s);
        let pair = [
            AxisVelocity {
                axis: Axis::Translation,
                speed_raw: to_raw(translate.abs() * self.odometry.distance_raw_per_m),
                acceleration_raw: to_raw(
                    self.motion.translate_accel_m_per_s2 * self.odometry.distance_raw_per_m,
                ),
                torque: self.motion.translate_torque,
                forward: translate >= 0.0,
            },
            AxisVelocity {
                axis: Axis::Rotation,
                speed_raw: to_raw(rotate.abs() * self.odometry.angle_raw_per_rad),
                acceleration_raw: self.motion.rotate_accel_raw,
                torque: self.motion.rotate_torque,
                forward: rotate >= 0.0,
            },
        ];
        // No host driver stuffs its frames (§2.2): a 0x1B anywhere in a speed, an
        // acceleration or a torque would read as a frame marker, on every robot.
        pair.map(AxisVelocity::escape_free)
    }

    pub(crate) fn silence_timeout(&self) -> Duration {
        Duration::from_millis(self.link.silence_timeout_ms)
    }
}

/// A non-negative raw quantity, truncated toward zero and saturated at the field's range.
fn to_raw(value: f64) -> u32 {
    // `as` saturates and maps NaN to 0, which is the wanted behaviour for a speed.
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let raw = value as u32;
    raw
}

#[cfg(test)]
mod camera_section_tests {
    use super::*;

    #[test]
    fn a_camera_section_missing_a_field_is_one_line_naming_it() {
        let (_, text) = BUILTIN_PROFILES[0];
        let broken = text.replace("height_m = 0.45\n", "");
        let error = RflexProfile::from_toml_str(&broken, "mine.toml")
            .unwrap_err()
            .to_string();
        assert!(error.contains("height_m"), "{error}");
        assert!(error.contains("mine.toml"), "{error}");
        assert!(!error.contains('\n'), "one line: {error}");
    }

    #[test]
    fn every_built_in_profile_has_a_camera_and_a_robot_without_one_loads() {
        for (name, text) in BUILTIN_PROFILES {
            let profile = RflexProfile::from_toml_str(text, name).expect("loads");
            let mount = profile.robot.camera.expect("a camera");
            assert!((mount.max_zoom_ratio - 16.0).abs() < 1e-12, "{name}");
        }
        let (_, text) = BUILTIN_PROFILES[0];
        let start = text.find("[camera]").expect("a camera section");
        let without = RflexProfile::from_toml_str(&text[..start], "bare").expect("loads");
        assert_eq!(without.robot.camera, None);
    }
}

#[cfg(test)]
mod joystick_section_tests {
    use super::*;

    fn with_section(section: &str) -> Result<RflexProfile, ProfileError> {
        let (_, text) = BUILTIN_PROFILES[0];
        RflexProfile::from_toml_str(&format!("{text}\n{section}"), "stick.toml")
    }

    #[test]
    fn the_joystick_table_is_optional_and_so_is_each_field() {
        let defaults = JoystickScale::default();
        for (name, text) in BUILTIN_PROFILES {
            let profile = RflexProfile::from_toml_str(text, name).expect("loads");
            assert_eq!(profile.robot.joystick, defaults, "{name}");
        }
        let empty = with_section("[joystick]\n").unwrap();
        assert_eq!(empty.robot.joystick, defaults);
        let scaled = with_section("[joystick]\nfull_scale_raw = 127.0\n").unwrap();
        assert_eq!(
            scaled.robot.joystick,
            JoystickScale {
                full_scale_raw: 127.0,
                ..defaults
            }
        );
        let turned = with_section("[joystick]\nrotation_sign = 1.0\n").unwrap();
        assert_eq!(
            turned.robot.joystick,
            JoystickScale {
                rotation_sign: 1.0,
                ..defaults
            }
        );
    }

    #[test]
    fn a_bad_joystick_table_is_refused_naming_the_field() {
        for (section, named) in [
            ("[joystick]\nfull_scale = 100.0\n", "full_scale"),
            (
                "[joystick]\nfull_scale_raw = 0.0\n",
                "joystick.full_scale_raw",
            ),
            (
                "[joystick]\nfull_scale_raw = -3.0\n",
                "joystick.full_scale_raw",
            ),
            (
                "[joystick]\nfull_scale_raw = nan\n",
                "joystick.full_scale_raw",
            ),
            (
                "[joystick]\nfull_scale_raw = inf\n",
                "joystick.full_scale_raw",
            ),
            (
                "[joystick]\nrotation_sign = 0.5\n",
                "joystick.rotation_sign",
            ),
            (
                "[joystick]\nrotation_sign = 0.0\n",
                "joystick.rotation_sign",
            ),
            ("[joystick]\nrotation_sign = \"left\"\n", "expected f64"),
        ] {
            let error = with_section(section).unwrap_err().to_string();
            assert!(error.contains(named), "{section}: {error}");
            assert!(!error.contains('\n'), "one line: {error}");
        }
    }

    #[test]
    fn a_robot_profile_recorded_before_the_joystick_reads_with_the_defaults() {
        // Recordings carry the `RobotProfile` (serde); an old one has no `joystick`.
        let mut profile = RflexProfile::load("b21r").unwrap().robot;
        profile.joystick = JoystickScale {
            full_scale_raw: 64.0,
            rotation_sign: 1.0,
        };
        let text = toml::to_string(&profile).unwrap();
        let read: RobotProfile = toml::from_str(&text).unwrap();
        assert_eq!(read, profile);
        let start = text.find("[joystick]").expect("written as a table");
        let end = text[start + 1..]
            .find("\n[")
            .map_or(text.len(), |at| start + 1 + at + 1);
        let old = format!("{}{}", &text[..start], &text[end..]);
        assert!(!old.contains("joystick"), "{old}");
        let read: RobotProfile = toml::from_str(&old).unwrap();
        assert_eq!(read.joystick, JoystickScale::default());
        assert_eq!(read.sonar, profile.sonar);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn profile(name: &str) -> RflexProfile {
        RflexProfile::load(name).unwrap()
    }

    #[test]
    fn every_builtin_profile_loads_and_is_consistent() {
        for (name, _) in BUILTIN_PROFILES {
            let loaded = profile(name);
            assert_eq!(loaded.name, name);
            assert_eq!(loaded.robot.name, name);
        }
        assert_eq!(profile("magellan").link.baud, 9600);
        assert_eq!(profile("magellan-pro").link.baud, 115_200);
        assert_eq!(profile("b21r").robot.sonar.len(), 48);
        assert_eq!(profile("b21r").robot.bumpers.len(), 14);
    }

    #[test]
    fn the_magellan_pro_file_gives_the_shared_default_geometry() {
        let derived = profile("magellan-pro").robot;
        let shared = RobotProfile::magellan_pro();
        assert_eq!(derived.sonar.len(), shared.sonar.len());
        let close = |a: &TransducerPose, b: &TransducerPose| {
            (a.x_m - b.x_m).abs() < 1e-9
                && (a.y_m - b.y_m).abs() < 1e-9
                && (a.heading_rad - b.heading_rad).abs() < 1e-9
        };
        assert!(
            derived
                .sonar
                .iter()
                .zip(&shared.sonar)
                .all(|(a, b)| close(a, b))
        );
        assert!(derived.ir.iter().zip(&shared.ir).all(|(a, b)| close(a, b)));
        assert_eq!(derived.limits, shared.limits);
        assert_eq!(derived.sonar_spec, shared.sonar_spec);
        assert_eq!(derived.ir_spec, shared.ir_spec);
        assert_eq!(derived.bumpers.len(), shared.bumpers.len());
    }

    #[test]
    fn a_profile_loads_from_a_path_and_unknown_names_are_errors() {
        let directory = std::env::temp_dir().join(format!("mage-rflex-{}", std::process::id()));
        std::fs::create_dir_all(&directory).unwrap();
        let path = directory.join("custom.toml");
        let text = BUILTIN_PROFILES[0]
            .1
            .replace("baud = 115200", "baud = 57600");
        std::fs::write(&path, text).unwrap();
        let loaded = RflexProfile::load(path.to_str().unwrap()).unwrap();
        assert_eq!(loaded.link.baud, 57600);
        std::fs::remove_dir_all(&directory).unwrap();

        let error = RflexProfile::load("pioneer").unwrap_err();
        assert!(matches!(error, ProfileError::NotFound { .. }));
        assert!(error.to_string().contains("magellan-pro"));
    }

    #[test]
    fn inconsistent_profiles_are_rejected() {
        let text = BUILTIN_PROFILES[0]
            .1
            .replace("banks = [8, 8]\nmin", "banks = [8, 7]\nmin");
        let error = RflexProfile::from_toml_str(&text, "test").unwrap_err();
        assert!(error.to_string().contains("15 transducers"), "{error}");
        let text = BUILTIN_PROFILES[0]
            .1
            .replace("angle_raw_per_rad = 4752.6", "angle_raw_per_rad = -1");
        assert!(RflexProfile::from_toml_str(&text, "test").is_err());
        let error = RflexProfile::from_toml_str("name = 3", "broken").unwrap_err();
        assert!(matches!(error, ProfileError::Parse { .. }));
    }

    #[test]
    fn sonar_ids_map_to_ring_positions() {
        let magellan = profile("magellan-pro");
        // rflex.md §5.2: ids 0–7 are indices 0–7, ids 16–23 are 8–15.
        assert_eq!(magellan.sonar_index(0x00), Some(0));
        assert_eq!(magellan.sonar_index(0x07), Some(7));
        assert_eq!(magellan.sonar_index(0x08), None);
        assert_eq!(magellan.sonar_index(0x10), Some(8));
        assert_eq!(magellan.sonar_index(0x13), Some(11));
        assert_eq!(magellan.sonar_index(0x17), Some(15));
        assert_eq!(magellan.sonar_index(0x18), None);
        assert_eq!(magellan.sonar_index(0xFF), None);
        // Index 11 faces forward.
        assert!(magellan.robot.sonar[11].heading_rad.abs() < 1e-12);

        let b21r = profile("b21r");
        assert_eq!(b21r.sonar_index(0x03), Some(3));
        assert_eq!(b21r.sonar_index(0x04), None);
        assert_eq!(b21r.sonar_index(0x50), Some(20));
        assert_eq!(b21r.sonar_index(0x60), Some(24));
        assert_eq!(b21r.sonar_index(0x62), Some(26));
        assert_eq!(b21r.sonar_index(0x63), None);
        assert_eq!(b21r.sonar_index(0xD2), Some(47));
        assert_eq!(b21r.sonar_index(0xE0), None);
    }

    #[test]
    fn sonar_ranges_convert_and_no_echo_is_none() {
        let magellan = profile("magellan-pro");
        assert!((magellan.sonar_range_m(1474).unwrap() - 1.0).abs() < 1e-12);
        assert_eq!(magellan.sonar_range_m(32766), None);
        assert_eq!(magellan.sonar_range_m(8000), None);
    }

    #[test]
    fn bumpers_decode_in_both_styles() {
        let magellan = profile("magellan-pro");
        let pressed: Vec<usize> = magellan
            .bumpers_of(0x40, 0x0005)
            .into_iter()
            .filter_map(|(index, pressed)| pressed.then_some(index))
            .collect();
        assert_eq!(pressed, [0, 2]);
        assert_eq!(magellan.bumpers_of(0x41, 0x0080).len(), 8);
        assert_eq!(magellan.bumpers_of(0x41, 0x0080)[7], (15, true));
        assert!(magellan.bumpers_of(0x42, 0xFFFF).is_empty());
        assert!(magellan.bumpers_of(0x31, 1).is_empty());

        let b21r = profile("b21r");
        assert_eq!(b21r.bumpers_of(0x45, 0x0004), [(5, true)]);
        assert_eq!(b21r.bumpers_of(0x4D, 0x0000), [(13, false)]);
        assert_eq!(b21r.bumpers_of(0x4D, 0x00F0), [(13, false)]);
        assert!(b21r.bumpers_of(0x4E, 0x0001).is_empty());
        assert!(b21r.bumpers_of(0x31, 0x0001).is_empty());
    }

    #[test]
    fn ir_maps_banks_and_converts_ranges() {
        let b21r = profile("b21r");
        assert_eq!(b21r.ir_index(0, 3), Some(3));
        assert_eq!(b21r.ir_index(0, 4), None);
        assert_eq!(b21r.ir_index(5, 3), Some(23));
        assert_eq!(b21r.ir_index(6, 0), None);
        assert!((b21r.ir_range_m(100).unwrap() - 0.4).abs() < 1e-12);
        assert_eq!(b21r.ir_range_m(250), Some(0.0));
        assert_eq!(b21r.ir_range_m(50), None);
        assert_eq!(b21r.ir_range_m(0), None);
    }

    #[test]
    fn battery_uses_the_profile_offset() {
        assert!((profile("b21r").battery_v(2350) - 24.7).abs() < 1e-9);
        assert!((profile("magellan-pro").battery_v(2350) - 23.5).abs() < 1e-9);
    }

    #[test]
    fn velocities_convert_as_in_section_6_1() {
        let mut magellan = profile("magellan-pro");
        magellan.motion.translate_accel_m_per_s2 = 0.1;
        let [translation, rotation] = magellan.velocity_commands(0.2, -0.3);
        assert_eq!(
            (
                translation.speed_raw,
                translation.acceleration_raw,
                translation.forward
            ),
            (6254, 3127, true)
        );
        assert_eq!((rotation.speed_raw, rotation.forward), (1425, false));
        let [stop_translation, stop_rotation] = magellan.velocity_commands(f64::NAN, 0.0);
        assert_eq!(stop_translation.speed_raw, 0);
        assert!(stop_translation.forward && stop_rotation.forward);
        // Clamped to the limits: 0.8 m/s at most.
        let [fast, _] = magellan.velocity_commands(5.0, 0.0);
        assert_eq!(fast.speed_raw, 25017);
    }
}
