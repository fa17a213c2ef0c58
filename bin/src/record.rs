//! `--mcap PATH`: an MCAP recording of every raw input and every decision of a run.
//!
//! One task on the run's runtime watches the channels between the layers and turns each
//! change into a message: a topic, an instant and a closure that encodes it. A bounded
//! queue takes the messages to one writer thread, which encodes, compresses and writes
//! them, and closes a chunk every [`FLUSH_PERIOD`] of wall time whether or not messages
//! come (a run whose link died keeps all but its last half second after a SIGKILL). Under
//! paused time (`mage sim`, `mage replay`) a full queue blocks the run's thread, so nothing
//! is lost and simulated time stands still until the writer has caught up; in real time
//! (`mage robot`, `--realtime`) the layers must never wait on a disk, so a full queue drops
//! the message and counts it, with a warning.
//!
//! Log and publish times are nanoseconds since the Unix epoch: the run's wall-clock start
//! plus run time on the robot; [`SIM_EPOCH_NS`] plus simulated time in the simulator (and
//! a replay keeps its recording's origin). [`RunInfo`] says which, with the wall-clock
//! start, the whole robot profile and the command line. The readings are recorded once
//! each, by stamp, so that [`crate::replay`] can publish the same state vector at the same
//! instants. The `foxglove.*` channels are Foxglove's protobuf well-known schemas (from the
//! `foxglove` crate): the sonar ring as a `LaserScan` at the transducers' true angles with
//! `+∞` for no echo, the poses, the `map → odom → base_link → camera` transforms at the
//! odometry's rate (and the camera's), the planner's log, the camera and the grid. The
//! rest carry `mage.*` JSON schemas of their own ([`schema_definition`]). [`TOPICS`] lists
//! them all.

mod schemas;

pub use schemas::schema_definition;

use crate::run::watch_changed;
use crate::stack::{LandmarkEvents, MapSnapshot};
use foxglove::Encode as _;
use foxglove::messages as fox;
use mage_grid::GridConfig;
use mage_planner::CurrentMode;
use mage_robot::{
    CameraMount, HeadState, LinkHealth, MotionCommand, MotorBias, Pose2D, RobotProfile, RobotState,
    RunClock, Stamp, TransducerPose,
};
use mage_schema::{MiddleSymbols, PeriodTable};
use mage_sim::GroundTruth;
use serde::{Deserialize, Serialize};
use serde_json::json;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::time::Duration;
use tokio::sync::{mpsc, watch};
use tokio_util::sync::CancellationToken;

/// How often grid and topological-map snapshots are recorded, in run time.
pub const MAP_RECORD_PERIOD: Duration = Duration::from_secs(5);

/// The log time of a simulated run's start: 2000-01-01T00:00:00Z, in nanoseconds since
/// the Unix epoch. Fixed, so that the same seed gives the same file; far from 1970, so
/// that tools that take a log time for a date show a plausible one.
pub const SIM_EPOCH_NS: u64 = 946_684_800_000_000_000;

/// The writer closes the open chunk this often (wall time), whether or not messages come.
pub const FLUSH_PERIOD: Duration = Duration::from_millis(500);

/// Messages the queue to the writer holds: a few seconds of a real-time run (about 150
/// messages a second), a fraction of a second of a simulated one.
const QUEUE_MESSAGES: usize = 4096;

/// A chunk is also closed when it grows this large.
const CHUNK_SIZE_BYTES: u64 = 1 << 20;

/// The chunks' zstd level, far into zstd's fast levels (they reach −131072). The camera's
/// pixels are noisy, as a real camera's are, and most of what a run records (173 MB in
/// ten minutes): zstd hardly shrinks them at any level, and at MCAP's usual level 1 (or
/// the reference C++ writer's `Fast`, −3) compressing them cost a simulated run more
/// than everything else it records. This far out zstd passes them through at nearly the
/// speed of a copy and still halves the JSON channels. Measured on 2 cores, ten minutes
/// of `hicks`, interleaved runs, best of five: −3 cost the run 41 % and wrote 18.6 MB a
/// minute, −100 24 % and 21.4 MB, −1000 19 % and 23.3 MB, no compression 20 % and 26.6 MB.
const ZSTD_LEVEL: i32 = -1000;

/// How the recording is written: zstd chunks of [`CHUNK_SIZE_BYTES`] at [`ZSTD_LEVEL`].
fn write_options() -> mcap::WriteOptions {
    mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        // On the writer's own thread: zstd's worker threads would take the run's core.
        .compression_threads(0)
        // The mcap crate takes the level as a `u32` and hands it to zstd as an `i32`, so a
        // fast (negative) level is spelled by its bits; a test checks that it still reaches
        // zstd as one.
        .compression_level(ZSTD_LEVEL.cast_unsigned())
        .chunk_size(Some(CHUNK_SIZE_BYTES))
        .profile("")
        .library(concat!("mage ", env!("CARGO_PKG_VERSION")))
}

/// How a channel's messages are encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    /// JSON, with a JSON Schema (see [`schema_definition`]).
    Json,
    /// Protobuf, with the `foxglove` crate's descriptor of a well-known schema.
    Protobuf,
}

impl Encoding {
    /// The MCAP channel's `message_encoding`.
    #[must_use]
    pub fn message_encoding(self) -> &'static str {
        match self {
            Self::Json => "json",
            Self::Protobuf => "protobuf",
        }
    }
}

/// Declares every channel once: the [`topics`] constants, [`Topic`] (which indexes
/// [`TOPICS`]) and [`TOPICS`] itself, in one order.
macro_rules! channels {
    ($($variant:ident $constant:ident = $topic:literal, $schema:literal, $encoding:ident;)*) => {
        /// The recorded channels' topics.
        pub mod topics {
            $(pub const $constant: &str = $topic;)*
        }

        /// A recorded channel, by its place in [`TOPICS`].
        #[derive(Debug, Clone, Copy, PartialEq, Eq)]
        pub(crate) enum Topic {
            $($variant,)*
        }

        /// Every channel of a recording: (topic, schema name, encoding).
        pub const TOPICS: &[(&str, &str, Encoding)] = &[$(($topic, $schema, Encoding::$encoding),)*];

        impl Topic {
            /// Every topic, in [`TOPICS`] order.
            const ALL: &[Topic] = &[$(Topic::$variant,)*];
        }
    };
}

channels! {
    Run RUN = "/mage/run", "mage.RunInfo", Json;
    Sonar SONAR = "/robot/sonar", "mage.RangeReading", Json;
    Ir IR = "/robot/ir", "mage.RangeReadings", Json;
    Bumper BUMPER = "/robot/bumper", "mage.BumperReadings", Json;
    Odometry ODOMETRY = "/robot/odometry", "mage.Odometry", Json;
    Battery BATTERY = "/robot/battery", "mage.Battery", Json;
    Head HEAD = "/robot/head", "mage.HeadState", Json;
    Link LINK = "/robot/link", "mage.Links", Json;
    CameraImage CAMERA_IMAGE = "/camera/image", "foxglove.RawImage", Protobuf;
    CameraCompressed CAMERA_COMPRESSED = "/camera/compressed", "foxglove.CompressedImage", Protobuf;
    CameraHead CAMERA_HEAD = "/camera/head", "mage.HeadState", Json;
    SonarScan SONAR_SCAN = "/robot/sonar_scan", "foxglove.LaserScan", Protobuf;
    OdometryPose ODOMETRY_POSE = "/pose/odometry", "foxglove.PoseInFrame", Protobuf;
    EstimatePose ESTIMATE_POSE = "/pose/estimate", "foxglove.PoseInFrame", Protobuf;
    PoseCovariance POSE_COVARIANCE = "/pose/covariance", "mage.PoseCovariance", Json;
    Tf TF = "/tf", "foxglove.FrameTransforms", Protobuf;
    Truth TRUTH = "/sim/truth", "mage.GroundTruth", Json;
    TruthPose TRUTH_POSE = "/pose/truth", "foxglove.PoseInFrame", Protobuf;
    Sample SAMPLE = "/sim/sample", "mage.TruthSample", Json;
    Command COMMAND = "/motion/command", "mage.MotionCommand", Json;
    Bias BIAS = "/schema/bias", "mage.MotorBias", Json;
    Periods PERIODS = "/planner/periods", "mage.PeriodTable", Json;
    Mode MODE = "/planner/mode", "mage.PlannerMode", Json;
    Log LOG = "/planner/log", "foxglove.Log", Protobuf;
    Grid GRID = "/map/grid", "foxglove.Grid", Protobuf;
    Topo TOPO = "/map/topo", "mage.TopoMap", Json;
    Sightings SIGHTINGS = "/landmark/sightings", "mage.Sighting", Json;
    Corrections CORRECTIONS = "/landmark/corrections", "mage.Correction", Json;
    KnownRings KNOWN_RINGS = "/landmark/known", "mage.KnownRings", Json;
    Dispenser DISPENSER = "/robot/dispenser", "mage.DispenserReport", Json;
    OperatorCommand OPERATOR_COMMAND = "/operator/command", "mage.OperatorCommand", Json;
    OperatorTeleop OPERATOR_TELEOP = "/operator/teleop", "mage.TeleopDemand", Json;
}

/// How camera frames are recorded (`--mcap-camera`). Sizes per minute of the simulated
/// camera (160 × 120 at 5 frames a second, noisy pixels as a real camera's), measured on
/// `hicks`: see the README.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum CameraRecording {
    /// Every frame as it was taken (`foxglove.RawImage`, `rgb8`): a replay sees the very
    /// pixels the run saw.
    #[default]
    Raw,
    /// Every frame as a PNG (`foxglove.CompressedImage` on `/camera/compressed`):
    /// lossless, so a replay is still exact, at the writer's cost of encoding.
    Png,
    /// Every frame as a JPEG: the smallest, but lossy, so a replay's landmark detection
    /// sees other pixels and may differ from the run's.
    Jpeg,
    /// Every `N`th frame, raw: a replay's landmark schema sees only those.
    Every(u32),
    /// No frames: a replay sees no rings.
    Off,
}

impl std::str::FromStr for CameraRecording {
    type Err = String;

    fn from_str(text: &str) -> Result<Self, String> {
        match text {
            "raw" => Ok(Self::Raw),
            "png" => Ok(Self::Png),
            "jpeg" => Ok(Self::Jpeg),
            "off" => Ok(Self::Off),
            _ => match text.strip_prefix("every:").map(str::parse::<u32>) {
                Some(Ok(every)) if every >= 1 => Ok(Self::Every(every)),
                _ => Err(format!(
                    "{text:?}: expected raw, png, jpeg, every:N (N a whole number from 1) or off"
                )),
            },
        }
    }
}

impl std::fmt::Display for CameraRecording {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Raw => formatter.write_str("raw"),
            Self::Png => formatter.write_str("png"),
            Self::Jpeg => formatter.write_str("jpeg"),
            Self::Every(every) => write!(formatter, "every:{every}"),
            Self::Off => formatter.write_str("off"),
        }
    }
}

/// What decides a run, recorded first (`/mage/run`) so that replay can rebuild the layers
/// as they were.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunInfo {
    /// `sim`, `robot` or `replay`.
    pub source: String,
    /// The world's label (a built-in name or a YAML path); none on the robot.
    pub world: Option<String>,
    /// The start pose in the map frame: [x_m, y_m, theta_rad].
    pub start: [f64; 3],
    pub seed: u64,
    /// The run's planned length; none for a robot run until Ctrl-C.
    pub duration_s: Option<f64>,
    pub mission: String,
    pub periods: Option<String>,
    /// The `--localize` mode, as the flag spells it.
    pub localize: String,
    pub realtime: bool,
    pub grid: GridConfig,
    /// mage's version.
    #[serde(alias = "mage_version")]
    pub version: String,
    /// The robot the run drove (recordings before it was recorded: a Magellan Pro).
    #[serde(default)]
    pub profile: Option<RobotProfile>,
    /// What the run's sources could do, which decides the schemas a replay installs.
    #[serde(default)]
    pub capabilities: Option<crate::run::Capabilities>,
    /// The simulator's models, in the form of a `--sim-config` file (a simulated run's
    /// only), so that a recording says what world of errors it was made in.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sim_model: Option<mage_sim::SimFile>,
    /// The run's wall-clock start, RFC 3339 in UTC (set as the recording opens).
    #[serde(default)]
    pub started_at: String,
    /// The log time of run time zero, in nanoseconds since the Unix epoch (0 in
    /// recordings older than it): see the module's front page.
    #[serde(default)]
    pub time_origin_ns: u64,
    /// The command line that started the run.
    #[serde(default)]
    pub command_line: Vec<String>,
}

impl RunInfo {
    /// The log time of `at`, run time.
    #[must_use]
    pub fn log_time_ns(&self, at: Stamp) -> u64 {
        let at_ns = u64::try_from(at.as_nanos()).unwrap_or(u64::MAX);
        self.time_origin_ns.saturating_add(at_ns)
    }

    /// The run time of a message logged at `log_time_ns`.
    #[must_use]
    pub fn run_time(&self, log_time_ns: u64) -> Stamp {
        Duration::from_nanos(log_time_ns.saturating_sub(self.time_origin_ns))
    }
}

/// The true pose the original run's measuring side read at one sample instant (written
/// at the end of a simulated run). Replay compares it with the recorded truth stream to
/// tell whether the sample was taken before or after the driver published at that instant.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TruthSample {
    pub sim_seconds: f64,
    pub truth: Pose2D,
}

/// The samples of a finished simulated run.
#[must_use]
pub fn truth_samples(trajectory: &[crate::TrajectorySample]) -> Vec<TruthSample> {
    trajectory
        .iter()
        .filter_map(|sample| {
            Some(TruthSample {
                sim_seconds: sample.sim_seconds,
                truth: sample.truth?,
            })
        })
        .collect()
}

/// The readings of a ring that reported together (`/robot/ir`, `/robot/bumper`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Readings<T> {
    pub readings: Vec<T>,
}

/// The links of the drivers (`/robot/link`), with the base's streams and brake, recorded
/// when anything but the frame counter and the streams' last report changes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Links {
    pub base: LinkHealth,
    pub head: LinkHealth,
    #[serde(default)]
    pub streams: mage_robot::StreamsHealth,
    #[serde(default)]
    pub brake_engaged: Option<bool>,
}

impl Links {
    fn of(state: &RobotState) -> Self {
        Self {
            base: state.base_link,
            head: state.head_link,
            streams: state.streams,
            brake_engaged: state.brake_engaged,
        }
    }

    /// What is worth a message: the links without what changes with every frame.
    fn without_counters(mut self) -> Self {
        for stream in [
            &mut self.streams.odometry,
            &mut self.streams.sonar,
            &mut self.streams.ir,
            &mut self.streams.bumpers,
            &mut self.streams.status,
        ] {
            stream.last_at = None;
            stream.longest_gap_s = 0.0;
        }
        self.base.frames_ok = 0;
        self.head.frames_ok = 0;
        self
    }
}

/// The planner's mode (`/planner/mode`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlannerMode {
    pub phase_number: Option<usize>,
    pub mode: String,
    pub since: Stamp,
}

/// A node and edge list of the topological map (`/map/topo`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TopoSnapshot {
    pub nodes: Vec<[f64; 2]>,
    /// (a, b, length_m, blocked).
    pub edges: Vec<(usize, usize, f64, bool)>,
    pub route: Vec<[f64; 2]>,
}

/// The ring the robot believes it dropped (`/landmark/known`), in the map frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KnownRings {
    pub rings_m: Vec<(f64, f64)>,
}

/// Why a recording could not be made.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("--mcap {path}: {reason}")]
    Create { path: PathBuf, reason: String },
    #[error("--mcap: writing the recording failed: {0}")]
    Write(String),
}

/// How many messages went to each topic.
pub type MessageCounts = BTreeMap<String, u64>;

/// Encodes one message into the writer's buffer.
type Encode = Box<dyn FnOnce(&mut Vec<u8>) -> Result<(), String> + Send>;

/// One message for the writer thread: what to encode, on which channel, when.
struct Message {
    topic: Topic,
    log_time_ns: u64,
    encode: Encode,
}

fn json_of(value: impl Serialize + Send + 'static) -> Encode {
    Box::new(move |out| {
        serde_json::to_writer(out, &value)
            .map_err(|error| format!("a message could not be encoded: {error}"))
    })
}

fn protobuf_of(value: impl foxglove::Encode + Send + 'static) -> Encode {
    Box::new(move |out| {
        value
            .encode(out)
            .map_err(|error| format!("a message could not be encoded: {error}"))
    })
}

/// What the run hands the recorder to watch.
#[derive(Debug)]
pub struct Sources {
    pub state: watch::Receiver<RobotState>,
    pub commands: watch::Receiver<Option<MotionCommand>>,
    pub bias: watch::Receiver<Option<MotorBias>>,
    pub symbols: watch::Receiver<MiddleSymbols>,
    pub mode: watch::Receiver<CurrentMode>,
    pub periods: watch::Receiver<PeriodTable>,
    pub maps: watch::Receiver<Option<MapSnapshot>>,
    pub truth: Option<watch::Receiver<GroundTruth>>,
    /// The landmark schemas' sightings and corrections (see [`crate::stack::landmark_events`]).
    pub landmarks: mpsc::Receiver<LandmarkEvents>,
    /// The measuring side's samples, sent once when a simulated run ends.
    pub samples: watch::Receiver<Vec<TruthSample>>,
    /// The commands the planner took from the operator.
    pub operator: tokio::sync::broadcast::Receiver<(Stamp, String)>,
    /// The operator's teleop demand.
    pub teleop: watch::Receiver<mage_schema::TeleopDemand>,
}

/// `/operator/command`: a command the planner took, as the control socket spells it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, serde::Deserialize)]
pub struct OperatorCommandRecord {
    pub line: String,
}

/// An open recording: the queue to the writer thread, and what the recorder keeps
/// between changes to record each reading once.
pub struct Recorder {
    queue: SyncSender<Message>,
    /// Under paused time a full queue blocks (see the module's front page).
    block_when_full: bool,
    dropped: u64,
    writer: WriterThread,
    info: RunInfo,
    scan: ScanLayout,
    camera: Option<CameraMount>,
    camera_recording: CameraRecording,
    /// Camera frames seen, for [`CameraRecording::Every`].
    frames_seen: u64,
    seen: Seen,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        formatter
            .debug_struct("Recorder")
            .field("dropped", &self.dropped)
            .finish_non_exhaustive()
    }
}

impl Recorder {
    /// Creates `path`, writes the schemas, the channels and the run's [`RunInfo`] (with
    /// its start, time origin and command line filled in), and starts the writer thread.
    ///
    /// # Errors
    /// The file cannot be created.
    pub fn create(
        path: &Path,
        info: &RunInfo,
        profile: &RobotProfile,
        camera_recording: CameraRecording,
    ) -> Result<Self, RecordError> {
        let (queue, writer) = start_writer(path).map_err(|reason| RecordError::Create {
            path: path.to_owned(),
            reason,
        })?;
        let wall_start = crate::unix_time_now();
        let info = RunInfo {
            started_at: crate::output::rfc3339(wall_start.as_secs()),
            time_origin_ns: match info.source.as_str() {
                "robot" => u64::try_from(wall_start.as_nanos()).unwrap_or(u64::MAX),
                // A replay lines up with the recording it replays.
                "replay" if info.time_origin_ns > 0 => info.time_origin_ns,
                _ => SIM_EPOCH_NS,
            },
            command_line: std::env::args().collect(),
            version: env!("CARGO_PKG_VERSION").to_owned(),
            profile: Some(profile.clone()),
            ..info.clone()
        };
        let mut recorder = Self {
            queue,
            block_when_full: !info.realtime,
            dropped: 0,
            writer,
            scan: ScanLayout::of(&profile.sonar),
            camera: profile.camera,
            camera_recording,
            frames_seen: 0,
            seen: Seen::default(),
            info: info.clone(),
        };
        recorder.send(Topic::Run, Duration::ZERO, json_of(info));
        Ok(recorder)
    }

    fn send(&mut self, topic: Topic, at: Stamp, encode: Encode) {
        let message = Message {
            topic,
            log_time_ns: self.info.log_time_ns(at),
            encode,
        };
        let sent = if self.block_when_full {
            self.queue.send(message).map_err(|_| ())
        } else {
            match self.queue.try_send(message) {
                Ok(()) => Ok(()),
                Err(TrySendError::Full(_)) => {
                    if self.dropped == 0 {
                        tracing::warn!(
                            "mcap: the disk is behind the run; messages are dropped and counted"
                        );
                    }
                    self.dropped += 1;
                    Ok(())
                }
                Err(TrySendError::Disconnected(_)) => Err(()),
            }
        };
        // A writer that stopped has its error to tell at the end; the run goes on.
        let _ = sent;
    }

    /// The time of `at` as Foxglove's protobuf timestamp.
    fn stamp(&self, at: Stamp) -> Option<fox::Timestamp> {
        let ns = self.info.log_time_ns(at);
        fox::Timestamp::new_checked(
            u32::try_from(ns / 1_000_000_000).ok()?,
            u32::try_from(ns % 1_000_000_000).ok()?,
        )
    }

    /// Watches `sources` until `shutdown`, records every change, then finishes the file.
    ///
    /// # Errors
    /// Writing the file failed.
    pub async fn run(
        mut self,
        mut sources: Sources,
        clock: RunClock,
        shutdown: CancellationToken,
    ) -> Result<MessageCounts, RecordError> {
        sources.mode.mark_changed();
        sources.periods.mark_changed();
        sources.state.mark_changed();
        // The transform chain from the start, before the first odometry: a scan or a
        // pose logged before it is placed on the map all the same.
        let odometry_start = sources
            .state
            .borrow()
            .odometry
            .map(|odometry| odometry.pose_in_odom);
        let map_from_odom = sources.symbols.borrow().map_from_odom;
        self.seen.map_from_odom = map_from_odom;
        self.send_transforms(
            Duration::ZERO,
            odometry_start.unwrap_or_else(Pose2D::identity),
        );
        let mut operator_open = true;
        loop {
            // One change at a time, the first in this order when several are ready, so
            // that the file's order depends on the run alone.
            tokio::select! {
                biased;
                () = shutdown.cancelled() => break,
                Ok(()) = sources.state.changed() => {
                    // Read in place: the lock is held only while the messages are made,
                    // with no await, and a copy of the state per change would cost more.
                    let state = sources.state.borrow_and_update();
                    self.record_state(&state, clock.now());
                }
                Ok(()) = watch_changed(sources.truth.as_mut()) => {
                    let truth = sources.truth.as_mut().map(|truth| *truth.borrow_and_update());
                    if let Some(truth) = truth {
                        self.record_truth(&truth, clock.now());
                    }
                }
                Ok(()) = sources.commands.changed() => {
                    let command = *sources.commands.borrow_and_update();
                    if let Some(command) = command {
                        self.send(Topic::Command, clock.now(), json_of(command));
                    }
                }
                Ok(()) = sources.bias.changed() => {
                    let bias = *sources.bias.borrow_and_update();
                    self.record_bias(bias, clock.now());
                }
                Ok(()) = sources.symbols.changed() => {
                    let symbols = *sources.symbols.borrow_and_update();
                    self.record_symbols(&symbols, clock.now());
                }
                Ok(()) = sources.mode.changed() => {
                    let mode = sources.mode.borrow_and_update().clone();
                    self.record_mode(mode, clock.now());
                }
                Ok(()) = sources.periods.changed() => {
                    let table = sources.periods.borrow_and_update().clone();
                    self.record_periods(&table, clock.now());
                }
                Ok(()) = sources.maps.changed() => {
                    let snapshot = sources.maps.borrow_and_update().clone();
                    if let Some(snapshot) = snapshot {
                        self.record_maps(&snapshot);
                    }
                }
                Some(events) = sources.landmarks.recv() => self.record_landmarks(events, clock.now()),
                taken = sources.operator.recv(), if operator_open => match taken {
                    Ok((at, line)) => self.send(Topic::OperatorCommand, at, json_of(OperatorCommandRecord { line })),
                    Err(tokio::sync::broadcast::error::RecvError::Lagged(missed)) => {
                        tracing::warn!(missed, "mcap: operator commands were not recorded");
                    }
                    // The stack is gone: nothing more will come.
                    Err(tokio::sync::broadcast::error::RecvError::Closed) => operator_open = false,
                },
                Ok(()) = sources.teleop.changed() => {
                    let demand = *sources.teleop.borrow_and_update();
                    self.send(Topic::OperatorTeleop, clock.now(), json_of(demand));
                }
            }
        }
        let now = clock.now();
        while let Ok(events) = sources.landmarks.try_recv() {
            self.record_landmarks(events, now);
        }
        // The scheduler's last snapshot of the maps, and the measuring side's samples,
        // come as the run ends, after the token.
        while sources.maps.changed().await.is_ok() {
            let snapshot = sources.maps.borrow_and_update().clone();
            if let Some(snapshot) = snapshot {
                self.record_maps(&snapshot);
            }
        }
        if sources.truth.is_some() && sources.samples.changed().await.is_ok() {
            let samples = sources.samples.borrow_and_update().clone();
            for sample in samples {
                let at = Duration::from_secs_f64(sample.sim_seconds);
                self.send(Topic::Sample, at, json_of(sample));
            }
        }
        self.finish().await
    }

    /// Ends the recording: the writer finishes the file with its summary.
    async fn finish(self) -> Result<MessageCounts, RecordError> {
        let Self {
            queue,
            writer,
            dropped,
            ..
        } = self;
        drop(queue);
        if dropped > 0 {
            tracing::warn!("mcap: {dropped} messages were dropped: the disk fell behind the run");
        }
        // Waited for off the runtime, so that the other tasks' own ends (a driver stopping
        // the motors) go on meanwhile.
        let joined = tokio::task::spawn_blocking(move || writer.join()).await;
        match joined {
            Ok(Ok(Ok(counts))) => Ok(TOPICS
                .iter()
                .zip(counts)
                .filter(|&(_, count)| count > 0)
                .map(|(&(topic, _, _), count)| (topic.to_owned(), count))
                .collect()),
            Ok(Ok(Err(error))) => Err(RecordError::Write(error)),
            _ => Err(RecordError::Write("the writer thread panicked".to_owned())),
        }
    }

    fn record_state(&mut self, state: &RobotState, now: Stamp) {
        let fired: Vec<_> =
            fresh_readings(&state.sonar, &mut self.seen.sonar, |reading| reading.stamp).collect();
        for reading in &fired {
            if self.seen.ring.len() <= reading.index {
                self.seen.ring.resize(reading.index + 1, None);
            }
            self.seen.ring[reading.index] = reading.range_m;
            self.send(Topic::Sonar, now, json_of(*reading));
            let beam = match &self.scan {
                ScanLayout::PerBeam(transducers) => transducers.get(reading.index).copied(),
                ScanLayout::Ring(_) => None,
            };
            if let Some(beam) = beam {
                let scan = beam_scan(self.stamp(now), &beam, reading.range_m);
                self.send(Topic::SonarScan, now, protobuf_of(scan));
            }
        }
        let ring_scan = match &self.scan {
            ScanLayout::Ring(ring) if !fired.is_empty() => {
                Some(ring.scan(self.stamp(now), &self.seen.ring))
            }
            _ => None,
        };
        if let Some(scan) = ring_scan {
            self.send(Topic::SonarScan, now, protobuf_of(scan));
        }
        // The IR ring and the bumpers report together: one message per publish.
        let ir: Vec<_> =
            fresh_readings(&state.ir, &mut self.seen.ir, |reading| reading.stamp).collect();
        if !ir.is_empty() {
            self.send(Topic::Ir, now, json_of(Readings { readings: ir }));
        }
        let bumpers: Vec<_> = fresh_readings(&state.bumpers, &mut self.seen.bumpers, |reading| {
            reading.stamp
        })
        .collect();
        if !bumpers.is_empty() {
            self.send(Topic::Bumper, now, json_of(Readings { readings: bumpers }));
        }
        if let Some(odometry) = state.odometry
            && self.seen.odometry.replace(odometry.stamp) != Some(odometry.stamp)
        {
            self.send(Topic::Odometry, now, json_of(odometry));
            let pose = pose_in_frame(self.stamp(now), "odom", &odometry.pose_in_odom);
            self.send(Topic::OdometryPose, now, protobuf_of(pose));
            self.send_transforms(now, odometry.pose_in_odom);
        }
        if let Some(battery) = state.battery
            && self.seen.battery.replace(battery.stamp) != Some(battery.stamp)
        {
            self.send(Topic::Battery, now, json_of(battery));
        }
        if let Some(head) = state.head
            && self.seen.head.replace(head.stamp) != Some(head.stamp)
        {
            self.send(Topic::Head, now, json_of(head));
        }
        if let Some(report) = state.dispenser
            && self.seen.dispenser.replace(report) != Some(report)
        {
            self.send(Topic::Dispenser, now, json_of(report));
        }
        if let Some(frame) = &state.camera
            && self.seen.camera.replace(frame.stamp) != Some(frame.stamp)
        {
            self.record_camera(frame, now);
        }
        let links = Links::of(state);
        let worth_a_message = links.without_counters();
        if self.seen.links.replace(worth_a_message) != Some(worth_a_message) {
            self.send(Topic::Link, now, json_of(links));
        }
    }

    /// The transform chain at the odometry's rate: map → odom → base_link.
    fn send_transforms(&mut self, now: Stamp, pose_in_odom: Pose2D) {
        let transforms = fox::FrameTransforms {
            transforms: vec![
                frame_transform(self.stamp(now), "map", "odom", &self.seen.map_from_odom),
                frame_transform(self.stamp(now), "odom", "base_link", &pose_in_odom),
            ],
        };
        self.send(Topic::Tf, now, protobuf_of(transforms));
    }

    /// A camera frame: its head on `/camera/head`, where the camera looks (`base_link →
    /// camera`, x forward as `base_link`'s), then the frame as an `rgb8` `RawImage`,
    /// stamped when it was taken.
    fn record_camera(&mut self, frame: &mage_robot::CameraFrame, now: Stamp) {
        let index = self.frames_seen;
        self.frames_seen += 1;
        match self.camera_recording {
            CameraRecording::Off => return,
            CameraRecording::Every(every) if !index.is_multiple_of(u64::from(every)) => return,
            _ => {}
        }
        self.send(Topic::CameraHead, now, json_of(frame.head));
        if let Some(mount) = self.camera {
            let transforms = fox::FrameTransforms {
                transforms: vec![camera_transform(self.stamp(now), &mount, &frame.head)],
            };
            self.send(Topic::Tf, now, protobuf_of(transforms));
        }
        let format = match self.camera_recording {
            CameraRecording::Png => Some((image::ImageFormat::Png, "png")),
            CameraRecording::Jpeg => Some((image::ImageFormat::Jpeg, "jpeg")),
            _ => None,
        };
        if let Some((image_format, format)) = format {
            let (timestamp, image) = (self.stamp(frame.stamp), Arc::clone(&frame.image));
            // Compressed on the writer's thread.
            let encode: Encode = Box::new(move |out| {
                let mut bytes = std::io::Cursor::new(Vec::new());
                image
                    .write_to(&mut bytes, image_format)
                    .map_err(|error| format!("a camera frame could not be compressed: {error}"))?;
                let compressed = fox::CompressedImage {
                    timestamp,
                    frame_id: "camera".to_owned(),
                    data: bytes.into_inner().into(),
                    format: format.to_owned(),
                };
                compressed.encode(out).map_err(|error| error.to_string())
            });
            self.send(Topic::CameraCompressed, now, encode);
            return;
        }
        let (width, height) = frame.image.dimensions();
        let image = fox::RawImage {
            timestamp: self.stamp(frame.stamp),
            frame_id: "camera".to_owned(),
            width,
            height,
            encoding: "rgb8".to_owned(),
            step: width * 3,
            data: foxglove::bytes::Bytes::from_owner(Pixels(Arc::clone(&frame.image))),
        };
        self.send(Topic::CameraImage, now, protobuf_of(image));
    }

    fn record_truth(&mut self, truth: &GroundTruth, now: Stamp) {
        self.send(Topic::Truth, now, json_of(*truth));
        let pose = pose_in_frame(self.stamp(now), "map", &truth.pose);
        self.send(Topic::TruthPose, now, protobuf_of(pose));
    }

    fn record_bias(&mut self, bias: Option<MotorBias>, now: Stamp) {
        if let Some(bias) = bias
            && self.seen.bias.replace(bias) != Some(bias)
        {
            self.send(Topic::Bias, now, json_of(bias));
        }
    }

    fn record_symbols(&mut self, symbols: &MiddleSymbols, now: Stamp) {
        self.seen.map_from_odom = symbols.map_from_odom;
        if let Some(estimate) = symbols.pose_estimate
            && self.seen.estimate.replace(estimate) != Some(estimate)
        {
            let pose = pose_in_frame(self.stamp(now), "map", &estimate);
            self.send(Topic::EstimatePose, now, protobuf_of(pose));
        }
        if let Some(covariance) = symbols.pose_covariance
            && self.seen.covariance.replace(covariance) != Some(covariance)
        {
            let message = serde_json::json!({
                "frame_id": "map",
                "covariance": covariance,
                "std_x_m": covariance[0][0].max(0.0).sqrt(),
                "std_y_m": covariance[1][1].max(0.0).sqrt(),
                "std_theta_rad": covariance[2][2].max(0.0).sqrt(),
            });
            self.send(Topic::PoseCovariance, now, json_of(message));
        }
    }

    fn record_mode(&mut self, mode: CurrentMode, now: Stamp) {
        let text = match mode.phase_number {
            Some(number) => format!("phase {number}: {}", mode.mode),
            None => format!("planner {}", mode.mode),
        };
        let message = PlannerMode {
            phase_number: mode.phase_number,
            mode: mode.mode,
            since: mode.since,
        };
        self.send(Topic::Mode, now, json_of(message));
        self.log(now, text);
    }

    fn record_periods(&mut self, table: &PeriodTable, now: Stamp) {
        let periods: BTreeMap<String, u64> = table
            .iter()
            .map(|(name, period_ms)| (name.to_owned(), period_ms))
            .collect();
        let text = periods
            .iter()
            .map(|(name, period_ms)| format!("{name}={period_ms}"))
            .collect::<Vec<_>>()
            .join(",");
        self.send(
            Topic::Periods,
            now,
            json_of(json!({ "periods_ms": periods })),
        );
        self.log(now, format!("periods {text}"));
    }

    /// A line of the planner's log.
    fn log(&mut self, at: Stamp, message: String) {
        let line = fox::Log {
            timestamp: self.stamp(at),
            level: fox::log::Level::Info.into(),
            message,
            name: "planner".to_owned(),
            file: String::new(),
            line: 0,
        };
        self.send(Topic::Log, at, protobuf_of(line));
    }

    fn record_landmarks(&mut self, events: LandmarkEvents, now: Stamp) {
        if let Some(known) = events.known {
            self.send(
                Topic::KnownRings,
                now,
                json_of(KnownRings { rings_m: known }),
            );
        }
        for sighting in events.sightings {
            let message = json!({
                "frame_stamp": sighting.frame_stamp,
                "pixel_count": sighting.pixel_count,
                "centroid_px": [sighting.centroid_x_px, sighting.centroid_y_px],
                "range_m": sighting.range_m,
                "bearing_rad": sighting.bearing_rad,
                "estimate": sighting.estimate,
                "perceived_m": [sighting.perceived_x_m, sighting.perceived_y_m],
                "matched_ring": sighting.matched_ring,
                "match_distance_m": sighting.match_distance_m,
            });
            self.send(Topic::Sightings, now, json_of(message));
        }
        for correction in events.corrections {
            let message = json!({
                "stamp": correction.stamp,
                "ring": correction.ring,
                "ring_use": correction.ring_use,
                "old_estimate": correction.old_estimate,
                "new_estimate": correction.new_estimate,
                "ring_distance_m": correction.ring_distance_m,
                "position_gain": correction.position_gain,
                "heading_gain": correction.heading_gain,
                "since_last_correction_s": correction.since_last_correction.map(|since| since.as_secs_f64()),
            });
            self.send(Topic::Corrections, now, json_of(message));
        }
    }

    /// The grid as a `foxglove.Grid` of one `INT8` field of log-odds in the grid's own
    /// units (see `mage_grid`), and the topological map; both encoded by the writer.
    fn record_maps(&mut self, snapshot: &MapSnapshot) {
        let at = snapshot.at;
        if let Some(grid) = &snapshot.grid {
            let grid = Arc::clone(grid);
            let timestamp = self.stamp(at);
            self.send(
                Topic::Grid,
                at,
                Box::new(move |out| {
                    grid_message(timestamp, &grid)
                        .encode(out)
                        .map_err(|e| e.to_string())
                }),
            );
        }
        if let Some(topo) = &snapshot.topo {
            let topo = Arc::clone(topo);
            let route = snapshot.route.clone();
            self.send(
                Topic::Topo,
                at,
                Box::new(move |out| {
                    let graph = topo.graph();
                    let message = TopoSnapshot {
                        nodes: graph
                            .node_weights()
                            .map(|node| [node.x_m, node.y_m])
                            .collect(),
                        edges: graph
                            .edge_indices()
                            .filter_map(|edge| {
                                let (a, b) = graph.edge_endpoints(edge)?;
                                let weight = graph.edge_weight(edge)?;
                                Some((a.index(), b.index(), weight.length_m, weight.blocked))
                            })
                            .collect(),
                        route: route
                            .iter()
                            .map(|waypoint| [waypoint.x_m, waypoint.y_m])
                            .collect(),
                    };
                    serde_json::to_writer(out, &message).map_err(|error| error.to_string())
                }),
            );
        }
    }
}

/// What the writer thread alone reaches, for `mage bench`: every message of the recording at
/// `source` handed over as its encoded bytes (the cheapest message a recorder can make),
/// written to `target` as a recording is, with the writer's compression and chunks.
/// Returns the bytes written and the wall time from the first hand-over to the finished
/// file.
///
/// # Errors
/// `source` cannot be read, or `target` cannot be written.
#[allow(
    clippy::disallowed_methods,
    reason = "a bench of the writer thread, timed on the wall clock outside any runtime"
)]
pub fn writer_throughput(source: &Path, target: &Path) -> Result<(u64, Duration), RecordError> {
    let failed = |reason: String| RecordError::Write(reason);
    let bytes = std::fs::read(source).map_err(|error| failed(error.to_string()))?;
    let mut messages = Vec::new();
    for message in mcap::MessageStream::new(&bytes).map_err(|error| failed(error.to_string()))? {
        let message = message.map_err(|error| failed(error.to_string()))?;
        let topic = TOPICS
            .iter()
            .position(|&(name, _, _)| name == message.channel.topic)
            .and_then(|index| Topic::ALL.get(index).copied());
        if let Some(topic) = topic {
            messages.push((topic, message.log_time, message.data.into_owned()));
        }
    }
    let started = std::time::Instant::now();
    let (queue, thread) = start_writer(target).map_err(failed)?;
    for (topic, log_time_ns, data) in messages {
        let encode: Encode = Box::new(move |out| {
            out.extend_from_slice(&data);
            Ok(())
        });
        let message = Message {
            topic,
            log_time_ns,
            encode,
        };
        if queue.send(message).is_err() {
            break;
        }
    }
    drop(queue);
    match thread.join() {
        Ok(Ok(_)) => {}
        Ok(Err(error)) => return Err(failed(error)),
        Err(_) => return Err(failed("the writer thread panicked".to_owned())),
    }
    let elapsed = started.elapsed();
    let written = std::fs::metadata(target)
        .map_err(|error| failed(error.to_string()))?
        .len();
    Ok((written, elapsed))
}

/// The writer thread: the count of messages by [`Topic`] once the file is finished.
type WriterThread = std::thread::JoinHandle<Result<Vec<u64>, String>>;

/// Creates the recording at `path` with the schema and channel of every [`Topic`], and
/// starts the writer thread on it: the queue to the thread, and the thread, which returns
/// the count of messages by topic once the queue closes.
fn start_writer(path: &Path) -> Result<(SyncSender<Message>, WriterThread), String> {
    let file = std::fs::File::create(path).map_err(|error| error.to_string())?;
    let mut writer = write_options()
        .create(std::io::BufWriter::new(file))
        .map_err(|error| error.to_string())?;
    let mut channels = Vec::with_capacity(TOPICS.len());
    for &(topic, schema_name, encoding) in TOPICS {
        let (schema_encoding, data) = schema_record(schema_name, encoding);
        // The mcap crate gives a schema written before the same id again.
        let schema_id = writer
            .add_schema(schema_name, &schema_encoding, &data)
            .map_err(|error| error.to_string())?;
        let channel = writer
            .add_channel(
                schema_id,
                topic,
                encoding.message_encoding(),
                &BTreeMap::new(),
            )
            .map_err(|error| error.to_string())?;
        channels.push(channel);
    }
    let (queue, messages) = std::sync::mpsc::sync_channel(QUEUE_MESSAGES);
    let thread = std::thread::Builder::new()
        .name("mcap-writer".to_owned())
        .spawn(move || write_loop(writer, &channels, &messages))
        .map_err(|error| error.to_string())?;
    Ok((queue, thread))
}

/// The writer thread: each message encoded and written, a chunk closed every
/// [`FLUSH_PERIOD`] of wall time, the summary written when the queue closes, and the count
/// of messages by [`Topic`] returned.
#[allow(
    clippy::disallowed_methods,
    reason = "the writer's flush is paced by the wall clock on purpose: a killed run keeps all but its last moments"
)]
fn write_loop(
    mut mcap: mcap::Writer<std::io::BufWriter<std::fs::File>>,
    channels: &[u16],
    messages: &Receiver<Message>,
) -> Result<Vec<u64>, String> {
    let mut sequences = vec![0u32; TOPICS.len()];
    let mut buffer = Vec::new();
    let mut next_flush = std::time::Instant::now() + FLUSH_PERIOD;
    let mut unflushed = false;
    loop {
        let wait = next_flush.saturating_duration_since(std::time::Instant::now());
        match messages.recv_timeout(wait) {
            Ok(Message {
                topic,
                log_time_ns,
                encode,
            }) => {
                buffer.clear();
                if let Err(error) = encode(&mut buffer) {
                    // A message that cannot be encoded costs that message, not the file.
                    tracing::warn!(topic = topic_name(topic), "mcap: {error}");
                    continue;
                }
                let index = topic as usize;
                let (Some(&channel_id), Some(sequence)) =
                    (channels.get(index), sequences.get_mut(index))
                else {
                    continue;
                };
                *sequence += 1;
                let header = mcap::records::MessageHeader {
                    channel_id,
                    sequence: *sequence,
                    log_time: log_time_ns,
                    publish_time: log_time_ns,
                };
                mcap.write_to_known_channel(&header, &buffer)
                    .map_err(|error| error.to_string())?;
                unflushed = true;
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
        let now = std::time::Instant::now();
        if now >= next_flush {
            if unflushed {
                mcap.flush().map_err(|error| error.to_string())?;
                unflushed = false;
            }
            next_flush = now + FLUSH_PERIOD;
        }
    }
    mcap.finish().map_err(|error| error.to_string())?;
    Ok(sequences.into_iter().map(u64::from).collect())
}

fn topic_name(topic: Topic) -> &'static str {
    TOPICS.get(topic as usize).map_or("", |&(name, _, _)| name)
}

/// The schema record of a channel: (encoding, data).
fn schema_record(name: &str, encoding: Encoding) -> (String, Vec<u8>) {
    let protobuf = match name {
        "foxglove.RawImage" => fox::RawImage::get_schema(),
        "foxglove.CompressedImage" => fox::CompressedImage::get_schema(),
        "foxglove.Grid" => fox::Grid::get_schema(),
        "foxglove.LaserScan" => fox::LaserScan::get_schema(),
        "foxglove.PoseInFrame" => fox::PoseInFrame::get_schema(),
        "foxglove.FrameTransforms" => fox::FrameTransforms::get_schema(),
        "foxglove.Log" => fox::Log::get_schema(),
        _ => None,
    };
    match (encoding, protobuf) {
        (Encoding::Protobuf, Some(schema)) => (schema.encoding, schema.data.into_owned()),
        _ => (
            "jsonschema".to_owned(),
            schema_definition(name)
                .unwrap_or_else(|| json!({ "title": name, "type": "object" }))
                .to_string()
                .into_bytes(),
        ),
    }
}

/// A camera frame's pixels, lent to the protobuf message without a copy.
struct Pixels(Arc<image::RgbImage>);

impl AsRef<[u8]> for Pixels {
    fn as_ref(&self) -> &[u8] {
        self.0.as_raw()
    }
}

fn grid_message(timestamp: Option<fox::Timestamp>, grid: &mage_grid::EvidenceGrid) -> fox::Grid {
    let geometry = grid.geometry();
    let cells: Vec<u8> = grid
        .log_odds_units()
        .iter()
        .map(|&units| units.to_le_bytes()[0])
        .collect();
    let columns = u32::try_from(geometry.width_cells).unwrap_or(u32::MAX);
    let origin = Pose2D::new(geometry.origin_x_m, geometry.origin_y_m, 0.0);
    fox::Grid {
        timestamp,
        frame_id: "map".to_owned(),
        pose: Some(pose(&origin)),
        column_count: columns,
        cell_size: Some(fox::Vector2 {
            x: geometry.resolution_m,
            y: geometry.resolution_m,
        }),
        row_stride: columns,
        cell_stride: 1,
        fields: vec![fox::PackedElementField {
            name: "log_odds".to_owned(),
            offset: 0,
            r#type: fox::packed_element_field::NumericType::Int8.into(),
        }],
        data: cells.into(),
    }
}

/// A planar pose: a translation in the plane and a yaw.
fn pose(pose: &Pose2D) -> fox::Pose {
    let (translation, rotation) = translation_rotation(pose);
    fox::Pose {
        position: Some(translation),
        orientation: Some(rotation),
    }
}

fn translation_rotation(pose: &Pose2D) -> (fox::Vector3, fox::Quaternion) {
    let half = pose.theta_rad / 2.0;
    (
        fox::Vector3 {
            x: pose.x_m,
            y: pose.y_m,
            z: 0.0,
        },
        fox::Quaternion {
            x: 0.0,
            y: 0.0,
            z: half.sin(),
            w: half.cos(),
        },
    )
}

fn pose_in_frame(timestamp: Option<fox::Timestamp>, frame: &str, at: &Pose2D) -> fox::PoseInFrame {
    fox::PoseInFrame {
        timestamp,
        frame_id: frame.to_owned(),
        pose: Some(pose(at)),
    }
}

fn frame_transform(
    timestamp: Option<fox::Timestamp>,
    parent: &str,
    child: &str,
    child_in_parent: &Pose2D,
) -> fox::FrameTransform {
    let (translation, rotation) = translation_rotation(child_in_parent);
    fox::FrameTransform {
        timestamp,
        parent_frame_id: parent.to_owned(),
        child_frame_id: child.to_owned(),
        translation: Some(translation),
        rotation: Some(rotation),
    }
}

/// `base_link → camera`: the pan axis at the mount's place and height, turned by the
/// head's pan (yaw, counter-clockwise) and then its tilt (up is a negative pitch about y,
/// REP-103), each with the mount's own offset.
fn camera_transform(
    timestamp: Option<fox::Timestamp>,
    mount: &CameraMount,
    head: &HeadState,
) -> fox::FrameTransform {
    let yaw = mount.pan_offset_rad + head.pan_rad;
    let pitch = -(mount.tilt_offset_rad + head.tilt_rad);
    let (sin_yaw, cos_yaw) = (yaw / 2.0).sin_cos();
    let (sin_pitch, cos_pitch) = (pitch / 2.0).sin_cos();
    fox::FrameTransform {
        timestamp,
        parent_frame_id: "base_link".to_owned(),
        child_frame_id: "camera".to_owned(),
        translation: Some(fox::Vector3 {
            x: mount.x_m,
            y: mount.y_m,
            z: mount.height_m,
        }),
        // The yaw's quaternion times the pitch's.
        rotation: Some(fox::Quaternion {
            x: -sin_yaw * sin_pitch,
            y: cos_yaw * sin_pitch,
            z: sin_yaw * cos_pitch,
            w: cos_yaw * cos_pitch,
        }),
    }
}

/// How the sonar ring is drawn as `foxglove.LaserScan`, whose beams are evenly spaced
/// angles from one origin.
enum ScanLayout {
    /// Every ring mage ships: evenly spaced transducers facing out from the body's centre,
    /// one scan of the whole ring per firing, from `base_link`.
    Ring(RingScan),
    /// Any other layout: each firing a one-beam scan from its transducer's own pose.
    PerBeam(Vec<TransducerPose>),
}

struct RingScan {
    /// The transducers' indices in order of increasing angle.
    order: Vec<usize>,
    /// Each transducer's distance from the centre, by index.
    offsets_m: Vec<f64>,
    start_angle: f64,
    end_angle: f64,
}

/// Transducers closer in angle than this are taken as evenly spaced and facing out.
const ANGLE_TOLERANCE_RAD: f64 = 1e-6;

impl ScanLayout {
    fn of(transducers: &[TransducerPose]) -> Self {
        Self::ring(transducers).map_or_else(|| Self::PerBeam(transducers.to_vec()), Self::Ring)
    }

    fn ring(transducers: &[TransducerPose]) -> Option<RingScan> {
        use std::f64::consts::TAU;
        let faces_out = |pose: &TransducerPose| {
            let offset = pose.x_m.hypot(pose.y_m);
            let off_axis = (pose.y_m.atan2(pose.x_m) - pose.heading_rad).rem_euclid(TAU);
            offset < 1e-9 || off_axis.min(TAU - off_axis) < ANGLE_TOLERANCE_RAD
        };
        if transducers.len() < 2 || !transducers.iter().all(faces_out) {
            return None;
        }
        let angle = |index: usize| transducers[index].heading_rad.rem_euclid(TAU);
        let mut order: Vec<usize> = (0..transducers.len()).collect();
        order.sort_by(|&a, &b| angle(a).total_cmp(&angle(b)));
        // The scan starts after the widest gap between neighbours (around the back of a
        // full ring, or outside an arc), so that an arc across 0 stays one arc.
        let gap = |k: usize| {
            let next = order[(k + 1) % order.len()];
            (angle(next) - angle(order[k])).rem_euclid(TAU)
        };
        let widest = (0..order.len()).max_by(|&a, &b| gap(a).total_cmp(&gap(b)))?;
        let count = order.len();
        order.rotate_left((widest + 1) % count);
        let steps: Vec<f64> = order
            .windows(2)
            .map(|pair| (angle(pair[1]) - angle(pair[0])).rem_euclid(TAU))
            .collect();
        let step = steps.first().copied()?;
        if steps
            .iter()
            .any(|other| (other - step).abs() > ANGLE_TOLERANCE_RAD)
        {
            return None;
        }
        let start_angle = transducers[order[0]].heading_rad;
        Some(RingScan {
            offsets_m: transducers
                .iter()
                .map(|pose| pose.x_m.hypot(pose.y_m))
                .collect(),
            start_angle,
            end_angle: start_angle + step * (order.len() - 1) as f64,
            order,
        })
    }
}

impl RingScan {
    /// The ring's latest ranges, from the body's centre; `+∞` (no return, as REP-117
    /// spells it) for a transducer with no echo or none yet.
    fn scan(&self, timestamp: Option<fox::Timestamp>, ranges_m: &[Option<f64>]) -> fox::LaserScan {
        fox::LaserScan {
            timestamp,
            frame_id: "base_link".to_owned(),
            pose: Some(pose(&Pose2D::identity())),
            start_angle: self.start_angle,
            end_angle: self.end_angle,
            ranges: self
                .order
                .iter()
                .map(|&index| {
                    let range_m = ranges_m.get(index).copied().flatten();
                    range_m.map_or(f64::INFINITY, |range_m| range_m + self.offsets_m[index])
                })
                .collect(),
            intensities: Vec::new(),
        }
    }
}

fn beam_scan(
    timestamp: Option<fox::Timestamp>,
    transducer: &TransducerPose,
    range_m: Option<f64>,
) -> fox::LaserScan {
    fox::LaserScan {
        timestamp,
        frame_id: "base_link".to_owned(),
        pose: Some(pose(&transducer.as_pose())),
        start_angle: 0.0,
        end_angle: 0.0,
        ranges: vec![range_m.unwrap_or(f64::INFINITY)],
        intensities: Vec::new(),
    }
}

/// The readings of `slots` with a stamp other than the one last seen at their index, which
/// becomes theirs: what the recorder has not taken yet, so that it records each reading
/// once. `seen` grows to `slots`' length; `None` is a slot never seen.
fn fresh_readings<'a, T: Copy>(
    slots: &'a [Option<T>],
    seen: &'a mut Vec<Option<Stamp>>,
    stamp: impl Fn(&T) -> Stamp + 'a,
) -> impl Iterator<Item = T> + 'a {
    if seen.len() < slots.len() {
        seen.resize(slots.len(), None);
    }
    slots
        .iter()
        .zip(seen.iter_mut())
        .filter_map(move |(reading, seen)| {
            let reading = (*reading)?;
            let stamp = stamp(&reading);
            (*seen != Some(stamp)).then(|| {
                *seen = Some(stamp);
                reading
            })
        })
}

/// What the recorder has already written, to write each reading once.
#[derive(Default)]
struct Seen {
    sonar: Vec<Option<Stamp>>,
    /// The ring's latest range by transducer, for the scan.
    ring: Vec<Option<f64>>,
    ir: Vec<Option<Stamp>>,
    bumpers: Vec<Option<Stamp>>,
    odometry: Option<Stamp>,
    battery: Option<Stamp>,
    head: Option<Stamp>,
    camera: Option<Stamp>,
    dispenser: Option<mage_robot::DispenserReport>,
    links: Option<Links>,
    bias: Option<MotorBias>,
    estimate: Option<Pose2D>,
    covariance: Option<[[f64; 3]; 3]>,
    map_from_odom: Pose2D,
}

/// What the recorder taps of the middle layer's blackboard (see [`Recording::observe`]).
#[derive(Debug)]
pub struct Observed {
    pub maps: watch::Receiver<Option<MapSnapshot>>,
    pub landmarks: mpsc::Receiver<LandmarkEvents>,
}

/// Batches of landmark events the recorder's queue holds (one per scheduler refresh).
const LANDMARK_BATCHES: usize = 4096;

/// The recording of a run, as [`crate::run::run`] wires it: see [`Recording::observe`],
/// [`Recording::start`], [`Recording::samples`] and [`Recording::join`], in that order.
#[derive(Debug)]
pub struct Recording {
    task: tokio::task::JoinHandle<Result<MessageCounts, RecordError>>,
    samples: watch::Sender<Vec<TruthSample>>,
}

impl Recording {
    /// The taps on the blackboard a recording needs, added to `stack_options` before the
    /// stack is spawned.
    pub fn observe(stack_options: &mut crate::stack::StackOptions) -> Observed {
        let (observer, maps) = crate::stack::map_snapshots(MAP_RECORD_PERIOD);
        stack_options.observers.push(observer);
        let (observer, landmarks) = crate::stack::landmark_events(LANDMARK_BATCHES);
        stack_options.observers.push(observer);
        Observed { maps, landmarks }
    }

    /// Opens the file and starts recording every channel of the run (and the truth, where
    /// there is one).
    ///
    /// # Errors
    /// The file cannot be created.
    #[allow(
        clippy::too_many_arguments,
        reason = "one call in the run's wiring hands over every channel it watches"
    )]
    pub fn start(
        plan: &crate::run::RecordPlan,
        profile: &RobotProfile,
        stack: &crate::stack::Stack,
        state: &watch::Receiver<RobotState>,
        commands: watch::Receiver<Option<MotionCommand>>,
        truth: Option<&watch::Receiver<GroundTruth>>,
        observed: Observed,
        clock: RunClock,
        shutdown: &CancellationToken,
    ) -> Result<Self, RecordError> {
        let recorder = Recorder::create(&plan.path, &plan.info, profile, plan.camera)?;
        let (samples, samples_rx) = watch::channel(Vec::new());
        let sources = Sources {
            state: state.clone(),
            commands,
            bias: stack.bias.clone(),
            symbols: stack.symbols.clone(),
            mode: stack.mode.clone(),
            periods: stack.periods.clone(),
            maps: observed.maps,
            truth: truth.cloned(),
            landmarks: observed.landmarks,
            samples: samples_rx,
            operator: stack.operator_log.subscribe(),
            teleop: stack.teleop.subscribe(),
        };
        let task = tokio::spawn(recorder.run(sources, clock, shutdown.clone()));
        Ok(Self { task, samples })
    }

    /// When the measuring side has finished: its samples of the truth, for replay.
    pub fn samples(&self, trajectory: &[crate::TrajectorySample]) {
        self.samples.send_replace(truth_samples(trajectory));
    }

    /// After the run's token: waits for the file to be finished.
    ///
    /// # Errors
    /// Writing the file failed, or the recorder's task panicked.
    pub async fn join(self) -> Result<MessageCounts, RecordError> {
        drop(self.samples);
        let counts = self
            .task
            .await
            .map_err(|error| RecordError::Write(format!("the recorder panicked: {error}")))??;
        tracing::info!(
            messages = counts.values().sum::<u64>(),
            "mcap: recording closed"
        );
        Ok(counts)
    }
}

/// The mode as `--localize` spells it.
#[must_use]
pub fn localize_name(localize: crate::Localize) -> String {
    localize.to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Bytes like a camera's noisy pixels: few distinct values, in no repeating order. Any
    /// entropy coding shrinks them by half; a fast zstd level, which codes none, keeps
    /// them as they are.
    fn noisy_pixels(count: usize) -> Vec<u8> {
        let mut state = 0x2545_f491_u32;
        (0..count)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 17;
                state ^= state << 5;
                100 + (state % 16) as u8
            })
            .collect()
    }

    #[test]
    fn chunks_are_written_at_a_fast_zstd_level() {
        let mut file = std::io::Cursor::new(Vec::new());
        let mut writer = write_options().create(&mut file).expect("a writer");
        let channel = writer
            .add_channel(0, "/pixels", "", &BTreeMap::new())
            .expect("a channel");
        let pixels = noisy_pixels(1 << 19);
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: 1,
            log_time: 0,
            publish_time: 0,
        };
        writer
            .write_to_known_channel(&header, &pixels)
            .expect("written");
        writer.finish().expect("finished");
        drop(writer);
        let bytes = file.into_inner();
        let summary = mcap::Summary::read(&bytes)
            .expect("a summary")
            .expect("a finished file");
        let chunk = summary.chunk_indexes.first().expect("one chunk");
        assert_eq!(chunk.compression, "zstd");
        // At level 1 or above these pixels shrink to about half.
        let kept = chunk.compressed_size as f64 / chunk.uncompressed_size as f64;
        assert!(
            kept > 0.95,
            "the chunk kept {:.0} % of its size",
            kept * 100.0
        );
    }

    /// The angle of each beam of a ring scan, in the scan's order.
    fn beam_angles(ring: &RingScan) -> Vec<f64> {
        let step = (ring.end_angle - ring.start_angle) / (ring.order.len() - 1) as f64;
        (0..ring.order.len())
            .map(|k| ring.start_angle + step * k as f64)
            .collect()
    }

    fn same_angle(a: f64, b: f64) -> bool {
        let difference = (a - b).rem_euclid(std::f64::consts::TAU);
        difference.min(std::f64::consts::TAU - difference) < 1e-9
    }

    #[test]
    fn each_beam_of_the_scan_points_where_its_transducer_faces() {
        for (name, _) in mage_rflex::BUILTIN_PROFILES {
            let profile = mage_rflex::RflexProfile::load(name)
                .expect("a shipped profile")
                .robot;
            let ScanLayout::Ring(ring) = ScanLayout::of(&profile.sonar) else {
                panic!("{}: a ring of evenly spaced transducers", profile.name);
            };
            assert!(ring.end_angle > ring.start_angle, "angles increase");
            for (angle, &index) in beam_angles(&ring).iter().zip(&ring.order) {
                assert!(
                    same_angle(*angle, profile.sonar[index].heading_rad),
                    "{}: transducer {index}",
                    profile.name
                );
            }
            // A transducer with no echo is no return, not a point at the centre.
            let mut ranges = vec![None; profile.sonar.len()];
            ranges[3] = Some(1.0);
            let scan = ring.scan(None, &ranges);
            let beam = ring.order.iter().position(|&index| index == 3).unwrap();
            let offset_m = profile.sonar[3].x_m.hypot(profile.sonar[3].y_m);
            assert!((scan.ranges[beam] - (1.0 + offset_m)).abs() < 1e-12);
            let no_return = scan
                .ranges
                .iter()
                .filter(|range| range.is_infinite())
                .count();
            assert_eq!(no_return, profile.sonar.len() - 1);
        }
    }

    #[test]
    fn an_arc_across_the_front_is_one_scan_and_an_uneven_ring_one_scan_per_beam() {
        let arc: Vec<_> = [-45.0_f64, -15.0, 15.0, 45.0]
            .iter()
            .map(|degrees| TransducerPose::on_ring(0.2, degrees.to_radians()))
            .collect();
        let ScanLayout::Ring(ring) = ScanLayout::of(&arc) else {
            panic!("an even arc is a ring scan");
        };
        assert!(same_angle(ring.start_angle, (-45.0_f64).to_radians()));
        assert!((ring.end_angle - ring.start_angle - 90.0_f64.to_radians()).abs() < 1e-9);
        let uneven: Vec<_> = [0.0_f64, 30.0, 90.0]
            .iter()
            .map(|degrees| TransducerPose::on_ring(0.2, degrees.to_radians()))
            .collect();
        assert!(matches!(ScanLayout::of(&uneven), ScanLayout::PerBeam(_)));
        // A transducer that does not face away from the centre cannot share the centre's scan.
        let mut sideways = arc.clone();
        sideways[0].heading_rad += 0.3;
        assert!(matches!(ScanLayout::of(&sideways), ScanLayout::PerBeam(_)));
        let beam = beam_scan(None, &sideways[0], None);
        assert_eq!(beam.ranges, [f64::INFINITY]);
        let orientation = beam.pose.and_then(|pose| pose.orientation).unwrap();
        assert!((2.0 * orientation.z.atan2(orientation.w) - sideways[0].heading_rad).abs() < 1e-12);
    }

    /// Rotates `v` by the unit quaternion `q`.
    fn rotate(q: &fox::Quaternion, v: [f64; 3]) -> [f64; 3] {
        let (w, x, y, z) = (q.w, q.x, q.y, q.z);
        let r = [
            [
                1.0 - 2.0 * (y * y + z * z),
                2.0 * (x * y - w * z),
                2.0 * (x * z + w * y),
            ],
            [
                2.0 * (x * y + w * z),
                1.0 - 2.0 * (x * x + z * z),
                2.0 * (y * z - w * x),
            ],
            [
                2.0 * (x * z - w * y),
                2.0 * (y * z + w * x),
                1.0 - 2.0 * (x * x + y * y),
            ],
        ];
        [0, 1, 2].map(|row| (0..3).map(|col| r[row][col] * v[col]).sum())
    }

    #[test]
    fn the_camera_frame_turns_with_the_heads_pan_and_tilt() {
        let mount = CameraMount::vcc4_on_magellan();
        let head = |pan_rad: f64, tilt_rad: f64| HeadState {
            pan_rad,
            tilt_rad,
            zoom_ratio: 1.0,
            horizontal_fov_rad: 0.8,
            vertical_fov_rad: 0.6,
            moving: false,
            stamp: Duration::ZERO,
        };
        let looking = |pan_rad, tilt_rad| {
            let transform = camera_transform(None, &mount, &head(pan_rad, tilt_rad));
            rotate(&transform.rotation.unwrap(), [1.0, 0.0, 0.0])
        };
        let close = |a: [f64; 3], b: [f64; 3]| a.iter().zip(b).all(|(a, b)| (a - b).abs() < 1e-9);
        assert!(close(looking(0.0, 0.0), [1.0, 0.0, 0.0]));
        // Pan left: the camera looks along +y; tilt up: its axis rises.
        assert!(close(
            looking(std::f64::consts::FRAC_PI_2, 0.0),
            [0.0, 1.0, 0.0]
        ));
        let up = looking(0.0, 0.3);
        assert!(close(up, [0.3_f64.cos(), 0.0, 0.3_f64.sin()]));
        let both = looking(std::f64::consts::FRAC_PI_2, 0.3);
        assert!(close(both, [0.0, 0.3_f64.cos(), 0.3_f64.sin()]));
        let transform = camera_transform(None, &mount, &head(0.0, 0.0));
        assert_eq!(transform.translation.unwrap().z, mount.height_m);
        assert_eq!(
            (
                transform.parent_frame_id.as_str(),
                transform.child_frame_id.as_str()
            ),
            ("base_link", "camera")
        );
    }

    #[test]
    fn log_times_count_from_the_runs_origin() {
        let mut info: RunInfo = serde_json::from_value(json!({
            "source": "sim", "world": null, "start": [0.0, 0.0, 0.0], "seed": 1,
            "duration_s": null, "mission": "wander", "periods": null, "localize": "off",
            "realtime": false, "grid": GridConfig::default(), "mage_version": "0.0.1",
        }))
        .expect("a recording from before the origin was recorded");
        assert_eq!((info.version.as_str(), info.time_origin_ns), ("0.0.1", 0));
        info.time_origin_ns = SIM_EPOCH_NS;
        let at = Duration::from_millis(1500);
        assert_eq!(info.log_time_ns(at), SIM_EPOCH_NS + 1_500_000_000);
        assert_eq!(info.run_time(info.log_time_ns(at)), at);
        assert_eq!(
            crate::output::rfc3339(SIM_EPOCH_NS / 1_000_000_000),
            "2000-01-01T00:00:00Z"
        );
    }

    #[test]
    fn the_writers_bench_rewrites_every_message_of_a_recording() {
        let dir = tempfile::tempdir().expect("a temporary directory");
        let source = dir.path().join("source.mcap");
        {
            let file = std::fs::File::create(&source).expect("created");
            let mut writer = write_options()
                .create(std::io::BufWriter::new(file))
                .expect("a writer");
            let channel = writer
                .add_channel(0, topics::SONAR, "json", &BTreeMap::new())
                .expect("a channel");
            let stranger = writer
                .add_channel(0, "/not/ours", "json", &BTreeMap::new())
                .expect("a channel");
            for (sequence, channel_id) in [(1, channel), (2, channel), (1, stranger)] {
                let header = mcap::records::MessageHeader {
                    channel_id,
                    sequence,
                    log_time: u64::from(sequence),
                    publish_time: u64::from(sequence),
                };
                writer
                    .write_to_known_channel(&header, b"{}")
                    .expect("written");
            }
            writer.finish().expect("finished");
        }
        let target = dir.path().join("target.mcap");
        let (written, _) = writer_throughput(&source, &target).expect("rewritten");
        let bytes = std::fs::read(&target).expect("the copy");
        assert_eq!(written, bytes.len() as u64);
        let topics: Vec<String> = mcap::MessageStream::new(&bytes)
            .expect("a finished file")
            .map(|message| message.expect("readable").channel.topic.clone())
            .collect();
        // The recording's own channels, not a stranger's.
        assert_eq!(topics, [topics::SONAR, topics::SONAR]);
    }

    /// The writer closes a chunk by the clock while no message comes: what was sent before
    /// a link went quiet is on disk within [`FLUSH_PERIOD`], without the file being finished.
    #[test]
    #[allow(
        clippy::disallowed_methods,
        reason = "the writer's flush is paced by the wall clock; the test waits on it"
    )]
    fn a_quiet_queue_still_reaches_the_disk_within_the_flush_period() {
        let dir = tempfile::tempdir().expect("a temporary directory");
        let path = dir.path().join("quiet.mcap");
        let file = std::fs::File::create(&path).expect("created");
        let mut writer = write_options()
            .create(std::io::BufWriter::new(file))
            .expect("a writer");
        let channel = writer
            .add_channel(0, "/quiet", "json", &BTreeMap::new())
            .expect("a channel");
        let (queue, messages) = std::sync::mpsc::sync_channel(4);
        let thread = std::thread::Builder::new()
            .name("test-writer".to_owned())
            .spawn(move || write_loop(writer, &[channel], &messages))
            .expect("a thread");
        for k in 0..3u64 {
            let message = Message {
                topic: Topic::Run,
                log_time_ns: k,
                encode: json_of(json!({ "k": k })),
            };
            queue.send(message).expect("sent");
        }
        std::thread::sleep(FLUSH_PERIOD * 2 + Duration::from_millis(200));
        let bytes = std::fs::read(&path).expect("the file");
        let read = mcap::MessageStream::new_with_options(
            &bytes,
            mcap::read::Options::IgnoreEndMagic.into(),
        )
        .expect("an MCAP file")
        .map_while(Result::ok)
        .count();
        assert_eq!(
            read, 3,
            "the three messages are on disk while the queue is quiet"
        );
        drop(queue);
        let counts = thread.join().expect("the writer").expect("finished");
        assert_eq!(counts[Topic::Run as usize], 3);
        let message = mcap::MessageStream::new(&std::fs::read(&path).expect("the file"))
            .expect("a finished file")
            .next()
            .expect("a message")
            .expect("readable");
        assert_eq!(
            serde_json::from_slice::<serde_json::Value>(&message.data).unwrap()["k"],
            0
        );
    }
}
