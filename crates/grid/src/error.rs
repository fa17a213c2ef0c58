//! Why a grid operation could not be carried out.

use std::path::PathBuf;

/// Errors of the evidence grid. Bad input is reported, never a panic.
#[derive(Debug, thiserror::Error)]
pub enum GridError {
    /// A configuration value that cannot describe a grid or a sensor.
    #[error("grid configuration: {field} must be {expected}, got {value}")]
    InvalidConfig {
        field: &'static str,
        expected: &'static str,
        value: f64,
    },
    /// A pose or range that is NaN or infinite.
    #[error("{what} must be finite, got {value}")]
    NonFinite { what: &'static str, value: f64 },
    /// A range the beam tables were not built for (negative, or beyond the accepted maximum).
    #[error("range {range_m} m is outside what the beam tables cover (0 ..= {max_m} m)")]
    RangeOutsideModel { range_m: f64, max_m: f64 },
    #[error("cannot access {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("image {path}: {source}")]
    Image {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
    #[error("map metadata {path}: {source}")]
    Yaml {
        path: PathBuf,
        #[source]
        source: serde_norway::Error,
    },
    /// Ground truth that cannot be scored against (empty bounds, a start in a wall).
    #[error("ground truth: {0}")]
    BadGroundTruth(String),
    /// A ROS map whose metadata or image cannot be used.
    #[error("map {path}: {reason}")]
    BadMap { path: PathBuf, reason: String },
}
