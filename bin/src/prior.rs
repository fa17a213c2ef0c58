//! Maps a run left behind, loaded into a new run (`--map-in DIR`): the evidence grid from
//! `map.yaml` (map_server), the topological map with its named places from `topo.json`,
//! and the rings from `rings.json`. The new run starts with them in the blackboard, so
//! it maps on top of what it knew, routes over the old graph, lets the landmark schema
//! match the rings on the floor, and can drive to a place by name (`goto:place:NAME`).

use mage_grid::{EvidenceGrid, GridConfig, RosMap, Trinary};
use mage_robot::Pose2D;
use mage_topo::TopoMap;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// How sure a loaded map is of a cell: a cell the file calls free or occupied starts at
/// this probability, not the clamp's certainty, so the new run's readings can overrule
/// a map that is out of date (a door closed since).
pub const PRIOR_FREE_PROBABILITY: f64 = 0.2;
pub const PRIOR_OCCUPIED_PROBABILITY: f64 = 0.8;

/// A run directory's maps.
#[derive(Debug, Clone)]
pub struct PriorMap {
    pub dir: PathBuf,
    pub grid: EvidenceGrid,
    pub topo: Option<TopoMap>,
    /// Where the rings lie (map frame).
    pub rings: Vec<(f64, f64)>,
}

/// A map directory that cannot be loaded: which file, and what is wrong with it.
#[derive(Debug, thiserror::Error)]
pub enum PriorError {
    #[error("--map-in {path}: {error}")]
    Grid {
        path: PathBuf,
        error: mage_grid::GridError,
    },
    #[error("--map-in {path}: {error}")]
    Topo {
        path: PathBuf,
        error: mage_topo::TopoError,
    },
    #[error("--map-in {path}: {error}")]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("--map-in {path}: not a ring list ({error})")]
    Rings {
        path: PathBuf,
        error: serde_json::Error,
    },
    #[error("--mission: the place `{name}` is not named in {dir}/topo.json (named: {known})")]
    UnknownPlace {
        name: String,
        dir: String,
        known: String,
    },
    #[error("--mission: `goto:place:{name}` needs --map-in, a map with named places")]
    NoPlaces { name: String },
    #[error("map name: {0}")]
    Naming(String),
    #[error("--map-in {path}: cells of {file_m} m, but the grid's are {grid_m} m")]
    Resolution {
        path: PathBuf,
        file_m: f64,
        grid_m: f64,
    },
}

/// The prior map of `map_in` (if given) and the mission with its places resolved on it:
/// what `mage sim`, `mage robot` and `mage replay` all do before their run.
///
/// # Errors
/// As [`PriorMap::load`] and [`resolve_places`].
pub fn prepare(
    map_in: Option<&Path>,
    mission: &str,
    config: &GridConfig,
    start: &Pose2D,
) -> Result<(String, Option<PriorMap>), PriorError> {
    let prior = map_in
        .map(|dir| PriorMap::load(dir, config, start))
        .transpose()?;
    Ok((resolve_places(mission, prior.as_ref())?, prior))
}

/// `rings.json`: where the robot believed its rings were at the end of the run.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RingsFile {
    pub rings: Vec<[f64; 2]>,
}

impl PriorMap {
    /// Loads `dir`'s `map.yaml` (needed), `topo.json` and `rings.json` (if there), for a
    /// robot starting at `start` with grids of `config`.
    ///
    /// # Errors
    /// A file that is missing (the map) or malformed, naming it.
    pub fn load(dir: &Path, config: &GridConfig, start: &Pose2D) -> Result<Self, PriorError> {
        let yaml = dir.join("map.yaml");
        let grid_error = |error| PriorError::Grid {
            path: yaml.clone(),
            error,
        };
        let file = RosMap::read(&yaml).map_err(grid_error)?;
        let geometry = file.geometry;
        // The new grid's lattice near the start, on the file's cells: its centre moved by
        // whole cells so that its edge falls on the file's origin's cell boundaries.
        let resolution_m = config.resolution_m;
        let snap = |start_m: f64, origin_m: f64, extent_m: f64| {
            let cells = (extent_m / resolution_m).round();
            let edge_m = start_m - cells * resolution_m / 2.0;
            let shift = ((edge_m - origin_m) / resolution_m).round();
            origin_m + shift * resolution_m + cells * resolution_m / 2.0
        };
        let centre = Pose2D::new(
            snap(start.x_m, geometry.origin_x_m, config.max_width_m),
            snap(start.y_m, geometry.origin_y_m, config.max_height_m),
            0.0,
        );
        if (geometry.resolution_m - resolution_m).abs() > 1e-9 {
            return Err(PriorError::Resolution {
                path: yaml.clone(),
                file_m: geometry.resolution_m,
                grid_m: resolution_m,
            });
        }
        let mut grid = EvidenceGrid::new(config, &centre).map_err(grid_error)?;
        for (index, cell) in file.cells.iter().enumerate() {
            let probability = match cell {
                Trinary::Free => PRIOR_FREE_PROBABILITY,
                Trinary::Occupied => PRIOR_OCCUPIED_PROBABILITY,
                Trinary::Unknown => continue,
            };
            let (x_m, y_m) = geometry.centre_of(geometry.cell_of_index(index));
            grid.set_probability_at(x_m, y_m, probability);
        }
        let topo_path = dir.join("topo.json");
        let topo = match std::fs::read_to_string(&topo_path) {
            Ok(text) => Some(TopoMap::from_json(&text).map_err(|error| PriorError::Topo {
                path: topo_path.clone(),
                error,
            })?),
            Err(error) if error.kind() == std::io::ErrorKind::NotFound => None,
            Err(error) => {
                return Err(PriorError::Io {
                    path: topo_path,
                    error,
                });
            }
        };
        let rings_path = dir.join("rings.json");
        let rings = match std::fs::read_to_string(&rings_path) {
            Ok(text) => serde_json::from_str::<RingsFile>(&text)
                .map_err(|error| PriorError::Rings {
                    path: rings_path.clone(),
                    error,
                })?
                .rings
                .into_iter()
                .filter(|[x, y]| x.is_finite() && y.is_finite())
                .map(|[x, y]| (x, y))
                .collect(),
            Err(error) if error.kind() == std::io::ErrorKind::NotFound => Vec::new(),
            Err(error) => {
                return Err(PriorError::Io {
                    path: rings_path,
                    error,
                });
            }
        };
        Ok(Self {
            dir: dir.to_owned(),
            grid,
            topo,
            rings,
        })
    }
}

/// The mission with every `goto:place:NAME` turned into `goto:node:N` by the named places
/// of `prior`'s topological map (a timeout after the name is kept).
///
/// # Errors
/// A place the map does not name, or a `goto:place:` without a map.
pub fn resolve_places(mission: &str, prior: Option<&PriorMap>) -> Result<String, PriorError> {
    let mut phases = Vec::new();
    for phase in mission.split(',') {
        let trimmed = phase.trim();
        let Some(rest) = trimmed.strip_prefix("goto:place:") else {
            phases.push(phase.to_owned());
            continue;
        };
        let (name, timeout) = match rest.split_once(':') {
            Some((name, timeout)) => (name.trim(), Some(timeout)),
            None => (rest.trim(), None),
        };
        let node = place_node(name, prior)?;
        phases.push(match timeout {
            Some(timeout) => format!("goto:node:{node}:{timeout}"),
            None => format!("goto:node:{node}"),
        });
    }
    Ok(phases.join(","))
}

/// The index of the node `name` names on `prior`'s graph.
///
/// # Errors
/// No map, or a place the map does not name (the error lists those it does).
pub fn place_node(name: &str, prior: Option<&PriorMap>) -> Result<usize, PriorError> {
    let Some(prior) = prior else {
        return Err(PriorError::NoPlaces { name: name.into() });
    };
    let topo = prior.topo.as_ref();
    let node = topo.and_then(|topo| topo.place(name)).ok_or_else(|| {
        let known: Vec<&str> = topo
            .map(|topo| topo.places().map(|(name, _)| name).collect())
            .unwrap_or_default();
        PriorError::UnknownPlace {
            name: name.into(),
            dir: prior.dir.display().to_string(),
            known: if known.is_empty() {
                "none".into()
            } else {
                known.join(", ")
            },
        }
    })?;
    Ok(node.index())
}

/// `mage map name DIR NODE NAME`: names node `node` of `dir/topo.json`.
///
/// # Errors
/// No topo.json, a malformed one, no such node, or a name that is not one word.
pub fn name_place(dir: &Path, node: usize, name: &str) -> Result<(), PriorError> {
    let path = dir.join("topo.json");
    let text = std::fs::read_to_string(&path).map_err(|error| PriorError::Io {
        path: path.clone(),
        error,
    })?;
    let mut topo = TopoMap::from_json(&text).map_err(|error| PriorError::Topo {
        path: path.clone(),
        error,
    })?;
    if node >= topo.node_count() {
        return Err(PriorError::Naming(format!(
            "{} has nodes 0 to {}, not {node}",
            path.display(),
            topo.node_count().saturating_sub(1)
        )));
    }
    if !topo.name_node(mage_topo::NodeIndex::new(node), name) {
        return Err(PriorError::Naming(format!(
            "`{name}` is not a name: one word of letters, digits, - and _"
        )));
    }
    let json = topo.to_json().map_err(|error| PriorError::Topo {
        path: path.clone(),
        error,
    })?;
    std::fs::write(&path, json + "\n").map_err(|error| PriorError::Io { path, error })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map_dir() -> (tempfile::TempDir, PriorMap) {
        let dir = tempfile::tempdir().expect("temp dir");
        let mut grid =
            EvidenceGrid::new(&GridConfig::default(), &Pose2D::identity()).expect("valid");
        grid.fill_rectangle((-1.0, -1.0), (3.0, 1.0), 0.05);
        grid.fill_rectangle((-1.0, 1.0), (3.0, 1.2), 0.95);
        grid.write_ros_map(&dir.path().join("map.yaml"))
            .expect("written");
        let mut topo = TopoMap::new((0.0, 0.0), mage_topo::TopoConfig::default()).expect("valid");
        let door = topo.add_node((2.5, 0.0)).expect("finite");
        assert!(topo.add_edge(topo.base(), door));
        std::fs::write(
            dir.path().join("topo.json"),
            topo.to_json().expect("serializable"),
        )
        .expect("written");
        std::fs::write(dir.path().join("rings.json"), r#"{"rings": [[1.0, 0.5]]}"#)
            .expect("written");
        name_place(dir.path(), 1, "door").expect("named");
        let prior = PriorMap::load(
            dir.path(),
            &GridConfig::default(),
            &Pose2D::new(0.5, 0.0, 0.0),
        )
        .expect("loads");
        (dir, prior)
    }

    #[test]
    fn a_run_directory_loads_back_as_a_prior_map() {
        let (_dir, prior) = map_dir();
        let free = prior.grid.probability_at(1.0, 0.0).expect("on the lattice");
        let wall = prior.grid.probability_at(1.0, 1.1).expect("on the lattice");
        let unknown = prior.grid.probability_at(1.0, 5.0).expect("on the lattice");
        assert!((free - PRIOR_FREE_PROBABILITY).abs() < 0.01, "{free}");
        assert!((wall - PRIOR_OCCUPIED_PROBABILITY).abs() < 0.01, "{wall}");
        assert!((unknown - 0.5).abs() < 1e-9);
        assert_eq!(prior.topo.as_ref().map(TopoMap::node_count), Some(2));
        assert_eq!(prior.rings, [(1.0, 0.5)]);
    }

    #[test]
    fn places_resolve_to_nodes_and_unknown_ones_are_named() {
        let (_dir, prior) = map_dir();
        assert_eq!(
            resolve_places("explore:1m, goto:place:door:2m,return-home", Some(&prior))
                .expect("known"),
            "explore:1m,goto:node:1:2m,return-home"
        );
        let error = resolve_places("goto:place:kitchen", Some(&prior)).expect_err("unknown");
        let message = error.to_string();
        assert!(
            message.contains("kitchen") && message.contains("door"),
            "{message}"
        );
        assert!(matches!(
            resolve_places("goto:place:door", None),
            Err(PriorError::NoPlaces { .. })
        ));
        assert_eq!(
            resolve_places("explore:1m,goto:1,2", None).expect("no places asked"),
            "explore:1m,goto:1,2"
        );
    }

    #[test]
    fn naming_refuses_what_it_cannot_do() {
        let (dir, _prior) = map_dir();
        assert!(name_place(dir.path(), 9, "far").is_err());
        assert!(name_place(dir.path(), 0, "two words").is_err());
        assert!(name_place(&dir.path().join("nothing"), 0, "x").is_err());
        std::fs::write(dir.path().join("rings.json"), "not json").expect("written");
        let error = PriorMap::load(dir.path(), &GridConfig::default(), &Pose2D::identity())
            .expect_err("bad rings");
        assert!(error.to_string().contains("rings.json"), "{error}");
    }
}
