//! The simulator file (`mage sim --sim-config FILE.toml`): every model parameter of a
//! simulated run, each optional, over the documented defaults. The shipped example,
//! `crates/sim/sim-config.example.toml`, lists every field at its default.

use crate::camera::{CameraConfig, DispenserModel};
use crate::simulation::{
    BatteryModel, ContactModel, InfraredModel, OdometryErrorModel, SimConfig, SonarModel,
};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// A simulator file's contents: the models of [`SimConfig`] and [`CameraConfig`], each
/// section and field optional. What the robot's profile says (its geometry, the camera's
/// mount and lens) is not here: that is `--profile`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimFile {
    /// A full sonar ring takes this long. Default 0.5 s.
    #[serde(rename = "sonar_ring_period_s", with = "crate::seconds")]
    pub sonar_ring_period: Duration,
    pub sonar: SonarModel,
    pub infrared: InfraredModel,
    pub odometry: OdometryErrorModel,
    pub contact: ContactModel,
    pub battery: BatteryModel,
    pub camera: CameraConfig,
    pub dispenser: DispenserModel,
}

impl Default for SimFile {
    fn default() -> Self {
        let base = SimConfig::new(0, mage_robot::Pose2D::identity());
        Self {
            sonar_ring_period: base.sonar_ring_period,
            sonar: base.sonar,
            infrared: base.infrared,
            odometry: base.odometry,
            contact: base.contact,
            battery: base.battery,
            camera: CameraConfig::default(),
            dispenser: DispenserModel::default(),
        }
    }
}

/// A simulator file that cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimFileError {
    #[error("cannot read simulator file {path}: {reason}")]
    Read { path: PathBuf, reason: String },
    /// TOML's own message names the line and the field (an unknown field lists the known
    /// ones); only its first line is kept, so the error stays on one line.
    #[error("simulator file {source_name}: {reason}")]
    Parse { source_name: String, reason: String },
    #[error("simulator file {source_name}: {reason}")]
    Invalid { source_name: String, reason: String },
}

impl SimFile {
    /// Reads and checks a simulator file.
    ///
    /// # Errors
    /// A file that cannot be read, is not TOML, names an unknown field, or sets a value
    /// out of its range.
    pub fn load(path: &Path) -> Result<Self, SimFileError> {
        let text = std::fs::read_to_string(path).map_err(|error| SimFileError::Read {
            path: path.to_path_buf(),
            reason: error.to_string(),
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Parses and checks a simulator file's text; `source_name` names it in errors.
    ///
    /// # Errors
    /// As [`SimFile::load`].
    pub fn from_toml_str(text: &str, source_name: &str) -> Result<Self, SimFileError> {
        let file: Self = toml::from_str(text).map_err(|error| SimFileError::Parse {
            source_name: source_name.to_owned(),
            reason: one_line(&error, text),
        })?;
        file.check().map_err(|reason| SimFileError::Invalid {
            source_name: source_name.to_owned(),
            reason,
        })?;
        Ok(file)
    }

    /// The defaults with every error source the paper's robot met switched off: a head
    /// that reports its true angles, the lens where the profile says, a flat floor, no
    /// slip, rings landing exactly at the centre. (The camera's place on the robot is the
    /// profile's; the odometry's systematic error and noise stay: they are what the
    /// corrections are for.)
    #[must_use]
    pub fn without_error_sources() -> Self {
        let mut file = Self::default();
        file.camera.errors = crate::CameraErrorModel::none();
        file.odometry.contact_slip_fraction = 0.0;
        file.dispenser.scatter_sigma_m = 0.0;
        file
    }

    /// The file's models on `config`, keeping its seed, start, profile and oracle.
    pub fn apply_to_base(&self, config: &mut SimConfig) {
        config.sonar_ring_period = self.sonar_ring_period;
        config.sonar = self.sonar;
        config.infrared = self.infrared;
        config.odometry = self.odometry;
        config.contact = self.contact;
        config.battery = self.battery;
    }

    /// The file's camera on a camera configured for the profile's mount and a seed.
    #[must_use]
    pub fn camera_for(&self, mount: &CameraConfig) -> CameraConfig {
        CameraConfig {
            seed: mount.seed,
            height_m: mount.height_m,
            mount_x_m: mount.mount_x_m,
            mount_y_m: mount.mount_y_m,
            pan_offset_rad: mount.pan_offset_rad,
            tilt_offset_rad: mount.tilt_offset_rad,
            wide_horizontal_fov_rad: mount.wide_horizontal_fov_rad,
            tele_horizontal_fov_rad: mount.tele_horizontal_fov_rad,
            dispenser: self.dispenser,
            ..self.camera.clone()
        }
    }

    /// The checks the simulator and the camera make when they start, made now so that a
    /// bad value is reported before anything runs.
    fn check(&self) -> Result<(), String> {
        let mut config = SimConfig::new(0, mage_robot::Pose2D::identity());
        self.apply_to_base(&mut config);
        config
            .validate_models()
            .map_err(|error| error.to_string())?;
        self.camera_for(&CameraConfig::default())
            .validate()
            .map_err(|error| error.to_string())
    }
}

/// TOML's message with the line it is about, on one line: its own rendering spans
/// several lines with a caret under the field.
fn one_line(error: &toml::de::Error, text: &str) -> String {
    let message = error.message().trim().replace('\n', " ");
    let Some(span) = error.span() else {
        return message;
    };
    let start = span.start.min(text.len());
    let line_number = text[..start].matches('\n').count() + 1;
    let line_start = text[..start].rfind('\n').map_or(0, |index| index + 1);
    let line = text[line_start..].lines().next().unwrap_or_default().trim();
    format!("line {line_number} (`{line}`): {message}")
}
