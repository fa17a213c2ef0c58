//! `summary.json`: the stable contract of a run. Fields are only ever added.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Final, root-mean-square and maximum of an error sampled over a run.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ErrorStats {
    #[serde(rename = "final")]
    pub final_value: f64,
    pub rms: f64,
    pub max: f64,
}

impl ErrorStats {
    /// The statistics of a series; all zero for an empty one.
    #[must_use]
    pub fn of(samples: &[f64]) -> Self {
        let Some(&final_value) = samples.last() else {
            return Self::default();
        };
        let mean_square =
            samples.iter().map(|value| value * value).sum::<f64>() / samples.len() as f64;
        Self {
            final_value,
            rms: mean_square.sqrt(),
            max: samples.iter().copied().fold(0.0, f64::max),
        }
    }
}

/// One schema's record over the run (`schemas` in `summary.json`).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct SchemaSummary {
    pub runs: u64,
    /// The period in force when the run ended (0: off).
    pub period_ms: u64,
    /// How long after its due time each run started.
    pub late_ms_p50: f64,
    pub late_ms_p99: f64,
    pub late_ms_max: f64,
    /// CPU time spent in the schema, measured by the wall clock.
    pub busy_ms: f64,
}

/// One phase of the planner's mission (`mission` in `summary.json`).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct PhaseSummary {
    pub mode: String,
    pub started_s: f64,
    pub ended_s: f64,
    /// How it ended: "duration elapsed", "goal reached", "timed out", "run ended".
    pub outcome: String,
}

impl From<mage_planner::PhaseRecord> for PhaseSummary {
    fn from(phase: mage_planner::PhaseRecord) -> Self {
        Self {
            mode: phase.mode,
            started_s: phase.started_s,
            ended_s: phase.ended_s,
            outcome: phase.outcome,
        }
    }
}

/// The evidence grid against the world's ground truth (`map` in `summary.json`).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct MapSummary {
    /// Share of the truly free cells reachable from the start that the map calls free.
    pub coverage: f64,
    /// Share of map-occupied cells within 10 cm of a true wall.
    pub wall_precision: f64,
    /// Share of true wall cells facing free space with a map-occupied cell within 10 cm.
    pub wall_recall: f64,
    /// Mean `−log₂ p(true state)` over the observed cells (1 = unknown, 0 = perfect).
    pub log_loss_bits: f64,
    /// Cells of the ground truth scored.
    pub cells: usize,
    pub resolution_m: f64,
}

/// The evidence grid at the end (`grid` in `summary.json`): how far it grew and what
/// its cells cost.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct GridSummary {
    /// Tiles holding cells (each `TILE_SIDE_CELLS` square).
    pub tiles: usize,
    /// Bytes of cells.
    pub cell_bytes: usize,
    /// Area of the cells that received evidence.
    pub seen_m2: f64,
    /// `cell_bytes / seen_m2`: what a square metre of map costs.
    pub bytes_per_m2_seen: f64,
    /// Width and height of the rectangle the tiles span.
    pub extent_m: [f64; 2],
    /// Cells of beams that fell beyond the grid's largest extent (dropped).
    pub cells_off_lattice: u64,
}

impl GridSummary {
    #[must_use]
    pub fn of(grid: &mage_grid::EvidenceGrid) -> Self {
        let geometry = grid.geometry();
        let seen_m2 = grid.observed_cells() as f64 * geometry.resolution_m * geometry.resolution_m;
        Self {
            tiles: grid.tile_count(),
            cell_bytes: grid.cell_bytes(),
            seen_m2,
            bytes_per_m2_seen: if seen_m2 > 0.0 {
                grid.cell_bytes() as f64 / seen_m2
            } else {
                0.0
            },
            extent_m: [geometry.width_m(), geometry.height_m()],
            cells_off_lattice: grid.cells_off_lattice(),
        }
    }
}

/// The topological map at the end (`topo` in `summary.json`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct TopoSummary {
    pub nodes: usize,
    pub edges: usize,
    /// Every node can reach every other.
    pub connected: bool,
}

/// How a return-home phase went (`return_home` in `summary.json`).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ReturnHomeSummary {
    /// The planner saw the goal reached.
    pub reached: bool,
    /// The true distance from the start pose when the phase ended (absent without a
    /// truth: on the robot).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub final_distance_m: Option<f64>,
    /// How long the phase took.
    pub seconds: f64,
}

/// What the landmark schemas did (`landmarks` in `summary.json`).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct LandmarkSummary {
    /// Rings dropped by `droplm`.
    pub dropped: u64,
    /// Ring sightings the camera made (one per frame with a ring in it; with `slam`, one
    /// per green blob).
    pub sightings: u64,
    /// Sightings within 1 m of a known ring (or through the EKF's gate).
    pub accepted: u64,
    /// Sightings too far from every known ring: false (a green cable), or the robot lost.
    pub rejected: u64,
    /// Corrections made to the pose estimate.
    pub corrections: u64,
    /// Mean size of a correction, in position and in heading.
    pub mean_correction_m: f64,
    pub mean_correction_rad: f64,
    /// Accepted sightings in frames taken while the head still moved (no correction).
    #[serde(default)]
    pub head_moving: u64,
    /// Drop requests the dispenser gave up (an operator who did not confirm in time).
    #[serde(default)]
    pub drops_cancelled: u64,
    /// Times the consistency monitor found the robot lost (its rings seen no longer
    /// matching the rings it remembers), the seconds spent lost (an episode still on at
    /// the end counted to the end), and when the first episode began.
    #[serde(default)]
    pub lost_episodes: u64,
    #[serde(default)]
    pub lost_seconds: f64,
    #[serde(default)]
    pub first_lost_s: Option<f64>,
    /// `slam`: sightings with two or more rings inside the gate, which corrected nothing.
    #[serde(default)]
    pub ambiguous: u64,
}

/// What a run did, for people and for scripts. `wall_seconds`, `real_time_factor` and the
/// schemas' `busy_ms` are the only fields that differ between two runs with the same flags
/// and seed: they measure this machine, not the run. The fields that need the truth
/// (`distance_m`, `contacts`, `pose_error_m`, `heading_error_rad`, `map`, and
/// `return_home.final_distance_m`) are absent where there is none: on the robot, and in
/// the replay of a robot's recording.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// The world's name (a built-in name, or the YAML file's path); `robot` on the robot.
    pub world: String,
    /// What ran: `sim`, `robot` or `replay`.
    #[serde(default)]
    pub source: String,
    /// The robot's profile by name (`magellan-pro`, `b21r`, or a profile file's own).
    #[serde(default)]
    pub robot: String,
    pub seed: u64,
    /// The start pose in the map frame: [x_m, y_m, theta_rad].
    pub start: [f64; 3],
    /// The run's length on its clock (simulated seconds under `mage sim`).
    pub sim_seconds: f64,
    pub wall_seconds: f64,
    /// Simulated seconds per wall second.
    pub real_time_factor: f64,
    /// The true path length.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distance_m: Option<f64>,
    /// The path length the odometry reports.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub odometry_distance_m: Option<f64>,
    /// Bumper contact events (a contact begins).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub contacts: Option<u64>,
    /// The nearest the body came to a person or a closed door, surface to surface
    /// (absent where nothing moves).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub closest_actor_m: Option<f64>,
    /// The robot's own pose estimate against the truth, sampled every simulated second.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pose_error_m: Option<ErrorStats>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub heading_error_rad: Option<ErrorStats>,
    /// With `ekf` or `slam` and the truth: the mean normalized estimation error squared
    /// of the pose (3 for an honest filter; far above, over-confident).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub nees_mean: Option<f64>,
    /// The middle layer's schemas, by name.
    pub schemas: BTreeMap<String, SchemaSummary>,
    /// How many times the boredom schema began an escape.
    pub stuck_escapes: u64,
    /// What the bottom layer decided: its stops for a stale link, a silent stream, a
    /// bumper, and the commanded motions the base did not follow.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reactive: Option<mage_reactive::ReactiveReport>,
    /// The planner's phases, in order.
    pub mission: Vec<PhaseSummary>,
    /// The evidence grid's quality (absent when the map schema never ran).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub map: Option<MapSummary>,
    /// The evidence grid's extent and memory (absent when the map schema never ran).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grid: Option<GridSummary>,
    /// The topological map (absent when the path schema never ran).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub topo: Option<TopoSummary>,
    /// The last return-home phase of the mission, if it had one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub return_home: Option<ReturnHomeSummary>,
    /// The landmark schemas (absent when they never ran).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub landmarks: Option<LandmarkSummary>,
    /// The base driver's link at the end: frames, bad frames, reconnects.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub base_link: Option<mage_robot::LinkHealth>,
    /// Each of the base's streams over the run: its gaps (absent where no driver judged
    /// them: the simulator's base never falls silent).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub streams: Option<BTreeMap<String, StreamSummary>>,
    /// The battery's last voltage.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub battery_v: Option<f64>,
    /// With `--robots N` (N > 1): every robot's summary, robot 0 (this one) first.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub robots: Vec<Summary>,
}

/// One of the base's streams over a run (`streams` in `summary.json`).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct StreamSummary {
    /// At the end: `unknown`, `fresh`, `late` or `silent`.
    pub state: mage_robot::StreamState,
    /// Times it fell silent, and the longest time without a report.
    pub gaps: u64,
    pub longest_gap_s: f64,
    /// Times the driver asked for it again.
    pub rerequests: u64,
}

impl StreamSummary {
    /// The summaries of a run's streams; `None` if none was ever judged.
    #[must_use]
    pub fn of(streams: &mage_robot::StreamsHealth) -> Option<BTreeMap<String, Self>> {
        let judged = streams
            .named()
            .iter()
            .any(|(_, health)| health.state != mage_robot::StreamState::Unknown || health.gaps > 0);
        judged.then(|| {
            streams
                .named()
                .iter()
                .map(|(name, health)| {
                    (
                        (*name).to_owned(),
                        Self {
                            state: health.state,
                            gaps: health.gaps,
                            longest_gap_s: health.longest_gap_s,
                            rerequests: health.rerequests,
                        },
                    )
                })
                .collect()
        })
    }
}

impl Summary {
    /// Prints the maps' lines of a run's report (`mage sim` and `mage replay` alike): the
    /// grid's scores against the world and the topological map's size.
    pub fn print_maps(&self) {
        if let Some(map) = &self.map {
            println!(
                "  map: coverage {:.2}, wall precision {:.2}, recall {:.2}, log loss {:.2} bits",
                map.coverage, map.wall_precision, map.wall_recall, map.log_loss_bits
            );
        }
        if let Some(topo) = &self.topo {
            println!(
                "  topological map: {} nodes, {} edges{}",
                topo.nodes,
                topo.edges,
                if topo.connected {
                    ", connected"
                } else {
                    ", NOT connected"
                }
            );
        }
    }

    /// The same summary with the machine-measured fields zeroed, for comparing two runs.
    #[must_use]
    pub fn without_wall_time(&self) -> Self {
        Self {
            wall_seconds: 0.0,
            real_time_factor: 0.0,
            schemas: self
                .schemas
                .iter()
                .map(|(name, schema)| {
                    (
                        name.clone(),
                        SchemaSummary {
                            busy_ms: 0.0,
                            ..*schema
                        },
                    )
                })
                .collect(),
            ..self.clone()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn error_stats_of_a_series() {
        let stats = ErrorStats::of(&[3.0, 4.0, 0.0]);
        assert_eq!(stats.final_value, 0.0);
        assert_eq!(stats.max, 4.0);
        assert!((stats.rms - (25.0_f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!(ErrorStats::of(&[]), ErrorStats::default());
    }

    #[test]
    fn final_is_spelled_final_in_json() {
        let json = serde_json::to_value(ErrorStats::of(&[1.0])).unwrap();
        assert_eq!(json["final"], 1.0);
    }
}
