//! Why a world could not be loaded, built or written. Every variant names the file (or
//! the world) and what is wrong with it.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum WorldError {
    #[error("map file {path} does not exist")]
    MissingFile { path: PathBuf },
    #[error("cannot read map file {path}: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("map file {path} is not valid YAML: {source}")]
    MalformedYaml {
        path: PathBuf,
        #[source]
        source: serde_norway::Error,
    },
    #[error("map file {path} has no `{key}` key")]
    MissingKey { path: PathBuf, key: &'static str },
    #[error("map file {path}: key `{key}` {reason}")]
    InvalidKey {
        path: PathBuf,
        key: &'static str,
        reason: String,
    },
    #[error("map file {path} names image {image}, which does not exist")]
    ImageMissing { path: PathBuf, image: PathBuf },
    #[error("map image {image} (named by {path}) cannot be decoded: {source}")]
    ImageDecode {
        path: PathBuf,
        image: PathBuf,
        #[source]
        source: image::ImageError,
    },
    #[error("map {path}: resolution must be positive and finite, got {resolution_m}")]
    NonPositiveResolution { path: PathBuf, resolution_m: f64 },
    #[error(
        "map file {path}: thresholds out of order: need 0 ≤ free_thresh ({free_thresh}) ≤ occupied_thresh ({occupied_thresh}) ≤ 1"
    )]
    ThresholdsOutOfOrder {
        path: PathBuf,
        free_thresh: f64,
        occupied_thresh: f64,
    },
    #[error("map file {path}: mode `{mode}` is not one of trinary, scale, raw")]
    BadMode { path: PathBuf, mode: String },
    #[error("world {name}: {width_cells} × {height_cells} cells cannot hold {cells} values")]
    BadSize {
        name: String,
        width_cells: usize,
        height_cells: usize,
        cells: usize,
    },
    #[error("no built-in world `{name}`; known: {known}")]
    UnknownBuiltin { name: String, known: String },
    #[error("cannot write map file {path}: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}
