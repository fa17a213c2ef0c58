//! `--mcap PATH`: an MCAP recording of every raw input and every decision of a run.
//!
//! The recorder is one task on the run's runtime that watches the channels between the
//! layers and turns each change into a message, and one writer thread that owns the
//! file: the run never waits on the disk, and never pays for encoding or compression,
//! which the writer does (`record/wire.rs`). The writer closes a chunk at least once a
//! second of wall time, so a run killed without warning keeps all but its last second;
//! the end of the run (and Ctrl-C in `mage sim`) finishes the file with its summary.
//!
//! Log time is the run's clock (simulated time under `mage sim`), in nanoseconds. The
//! readings are recorded once each, by stamp, so that [`crate::replay`] can publish the
//! same state vector at the same instants. Channels with a Foxglove well-known schema
//! (`foxglove.*`: JSON, but protobuf for the camera and the grid, whose bytes JSON could
//! only carry as base64) open in Foxglove without plugins; the rest carry `mage.*` JSON
//! schemas of their own. [`TOPICS`] lists them all.

mod schemas;
mod wire;

pub use schemas::schema_definition;
pub use wire::Encoding;
use wire::{Batch, Body, JsonBody, Outgoing, foxglove_pose, foxglove_time, pose_in_frame};

use crate::batch_age::{BatchAge, HAND_OVER_ITEMS, HAND_OVER_PERIOD};
use crate::stack::MapSnapshot;
use crate::wakes::{ChangeWait, Wakes, Woke, fresh_readings};
use mage_grid::GridConfig;
use mage_planner::CurrentMode;
use mage_robot::{
    LinkHealth, MotionCommand, MotorBias, Pose2D, RobotProfile, RobotState, RunClock, Stamp,
};
use mage_schema::{MiddleSymbols, PeriodTable};
use mage_sim::GroundTruth;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;
use tokio::sync::{mpsc, watch};
use tokio_util::sync::CancellationToken;

/// How often grid and topological-map snapshots are recorded, in run time.
pub const MAP_RECORD_PERIOD: Duration = Duration::from_secs(5);

/// Emptied batches the writer hands back for reuse, at most.
const SPARE_BATCHES: usize = 4;
/// The wall clock is read once per this many messages.
const BATCH_CLOCK_EVERY: usize = 32;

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

/// Declares every channel once: the [`topics`] constants, [`Topic`] (which indexes
/// [`TOPICS`], so the run's thread finds a channel without a lookup by name) and
/// [`TOPICS`] itself, in one order.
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
    CameraHead CAMERA_HEAD = "/camera/head", "mage.HeadState", Json;
    SonarScan SONAR_SCAN = "/robot/sonar_scan", "foxglove.LaserScan", Json;
    OdometryPose ODOMETRY_POSE = "/pose/odometry", "foxglove.PoseInFrame", Json;
    EstimatePose ESTIMATE_POSE = "/pose/estimate", "foxglove.PoseInFrame", Json;
    MapFromOdom MAP_FROM_ODOM = "/tf", "foxglove.FrameTransform", Json;
    Truth TRUTH = "/sim/truth", "mage.GroundTruth", Json;
    TruthPose TRUTH_POSE = "/pose/truth", "foxglove.PoseInFrame", Json;
    Sample SAMPLE = "/sim/sample", "mage.TruthSample", Json;
    Command COMMAND = "/motion/command", "mage.MotionCommand", Json;
    Bias BIAS = "/schema/bias", "mage.MotorBias", Json;
    Periods PERIODS = "/planner/periods", "mage.PeriodTable", Json;
    Mode MODE = "/planner/mode", "mage.PlannerMode", Json;
    Log LOG = "/planner/log", "foxglove.Log", Json;
    Grid GRID = "/map/grid", "foxglove.Grid", Protobuf;
    Topo TOPO = "/map/topo", "mage.TopoMap", Json;
    Sightings SIGHTINGS = "/landmark/sightings", "mage.Sighting", Json;
    Corrections CORRECTIONS = "/landmark/corrections", "mage.Correction", Json;
    KnownRings KNOWN_RINGS = "/landmark/known", "mage.KnownRings", Json;
    Dispenser DISPENSER = "/robot/dispenser", "mage.DispenserReport", Json;
}

impl Topic {
    /// The topic's name (`/robot/sonar`).
    pub(crate) fn name(self) -> &'static str {
        TOPICS.get(self as usize).map_or("", |&(topic, _, _)| topic)
    }
}

/// What decides a run, recorded first (`/mage/run`) so that replay can rebuild the layers
/// as they were.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunInfo {
    /// `sim` or `robot`.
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
    pub mage_version: String,
    /// The robot the run drove (recordings before it was recorded: a Magellan Pro).
    #[serde(default)]
    pub profile: Option<RobotProfile>,
    /// What the run's sources could do, which decides the schemas a replay installs.
    #[serde(default)]
    pub capabilities: Option<crate::run::Capabilities>,
}

/// The true pose the original run's measuring side read at one sample instant (written
/// at the end of a simulated run). Replay compares it with the recorded truth stream to
/// tell whether the sample was taken before or after the driver published at that instant.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TruthSample {
    pub sim_seconds: f64,
    pub truth: Pose2D,
}

/// The samples of a finished simulated run, for [`Recording::samples`].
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
    /// What is worth a message: the links without what changes with every frame.
    fn of(state: &RobotState) -> Self {
        let mut streams = state.streams;
        for stream in [
            &mut streams.odometry,
            &mut streams.sonar,
            &mut streams.ir,
            &mut streams.bumpers,
            &mut streams.status,
        ] {
            stream.last_at = None;
            stream.longest_gap_s = 0.0;
        }
        Self {
            base: LinkHealth {
                frames_ok: 0,
                ..state.base_link
            },
            head: LinkHealth {
                frames_ok: 0,
                ..state.head_link
            },
            streams,
            brake_engaged: state.brake_engaged,
        }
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

/// What the run hands the recorder to watch.
#[derive(Debug)]
pub struct Sources {
    pub state: watch::Receiver<RobotState>,
    pub commands: watch::Receiver<Option<MotionCommand>>,
    pub bias: Option<watch::Receiver<Option<MotorBias>>>,
    pub symbols: watch::Receiver<MiddleSymbols>,
    pub mode: watch::Receiver<CurrentMode>,
    pub periods: watch::Receiver<PeriodTable>,
    pub maps: Option<watch::Receiver<Option<MapSnapshot>>>,
    pub truth: Option<watch::Receiver<GroundTruth>>,
    /// The landmark schemas' sightings and corrections (see [`crate::stack::landmark_events`]).
    pub landmarks: Option<mpsc::Receiver<crate::stack::LandmarkEvents>>,
    /// The measuring side's samples, sent once when a simulated run ends.
    pub samples: Option<watch::Receiver<Vec<TruthSample>>>,
}

/// An open recording: the writer thread and the way to it.
pub struct Recorder {
    #[allow(
        clippy::disallowed_types,
        reason = "the recorder must neither make the run wait (the layers' timing would change) nor drop a reading (replay needs them all); the writer keeps up, so the queue stays short"
    )]
    sender: mpsc::UnboundedSender<Batch>,
    /// Batches the writer has emptied, to fill again without allocating.
    spare: mpsc::Receiver<Batch>,
    /// Messages not yet handed to the writer: they go in batches, since every hand-over
    /// wakes the writer thread.
    batch: Batch,
    batch_age: BatchAge,
    /// The writer's count of messages, by [`Topic`], once it has finished the file.
    writer: std::thread::JoinHandle<Result<Vec<u64>, String>>,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        formatter
            .debug_struct("Recorder")
            .field("unsent", &self.batch.len())
            .finish_non_exhaustive()
    }
}

impl Recorder {
    /// Creates `path`, writes the schemas, the channels and the run's [`RunInfo`], and
    /// starts the writer thread.
    ///
    /// # Errors
    /// The file cannot be created.
    pub fn create(
        path: &Path,
        info: &RunInfo,
        profile: &RobotProfile,
    ) -> Result<Self, RecordError> {
        let create_error = |reason: String| RecordError::Create {
            path: path.to_owned(),
            reason,
        };
        let file = std::fs::File::create(path).map_err(|error| create_error(error.to_string()))?;
        let mut writer = write_options()
            .create(std::io::BufWriter::new(file))
            .map_err(|error| create_error(error.to_string()))?;
        let mut channels = Vec::with_capacity(TOPICS.len());
        let mut schema_ids: BTreeMap<&str, u16> = BTreeMap::new();
        for &(topic, schema_name, encoding) in TOPICS {
            let schema_id = match schema_ids.get(schema_name) {
                Some(&id) => id,
                None => {
                    let (schema_encoding, data) = wire::schema_record(schema_name, encoding);
                    let id = writer
                        .add_schema(schema_name, &schema_encoding, &data)
                        .map_err(|error| create_error(error.to_string()))?;
                    schema_ids.insert(schema_name, id);
                    id
                }
            };
            let channel = writer
                .add_channel(
                    schema_id,
                    topic,
                    encoding.message_encoding(),
                    &BTreeMap::new(),
                )
                .map_err(|error| create_error(error.to_string()))?;
            channels.push(channel);
        }
        let wire = wire::WireWriter::new(writer, channels, wire::ScanLayout::of(profile));
        let (sender, receiver) = mpsc::unbounded_channel();
        let (spare_sender, spare) = mpsc::channel(SPARE_BATCHES);
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_time()
            .build()
            .map_err(|error| create_error(error.to_string()))?;
        let writer = std::thread::Builder::new()
            .name("mcap-writer".to_owned())
            .spawn(move || runtime.block_on(wire::write_loop(wire, receiver, spare_sender)))
            .map_err(|error| create_error(error.to_string()))?;
        let mut recorder = Self {
            sender,
            spare,
            batch: Batch::with_capacity(HAND_OVER_ITEMS),
            batch_age: BatchAge::new(HAND_OVER_PERIOD),
            writer,
        };
        let info = info.clone();
        recorder.send_later(Topic::Run, Duration::ZERO, move |out| {
            serde_json::to_writer(out, &info)
        });
        Ok(recorder)
    }

    /// Sends one of the per-tick messages, which the writer serializes.
    fn send(&mut self, topic: Topic, at: Stamp, message: JsonBody) {
        self.send_body(topic, at, Body::Json(message));
    }

    /// Sends a rare message whose JSON `write` builds on the writer thread.
    fn send_later(
        &mut self,
        topic: Topic,
        at: Stamp,
        write: impl FnOnce(&mut Vec<u8>) -> serde_json::Result<()> + Send + 'static,
    ) {
        self.send_body(topic, at, Body::Later(Box::new(write)));
    }

    fn send_body(&mut self, topic: Topic, at: Stamp, body: Body) {
        self.batch.push(Outgoing {
            topic,
            log_time_ns: u64::try_from(at.as_nanos()).unwrap_or(u64::MAX),
            body,
        });
        let count = self.batch.len();
        if count >= HAND_OVER_ITEMS || (count % BATCH_CLOCK_EVERY == 1 && self.batch_age.is_old()) {
            self.hand_over();
        }
    }

    fn hand_over(&mut self) {
        if self.batch.is_empty() {
            return;
        }
        self.batch_age.restart();
        let next = self
            .spare
            .try_recv()
            .unwrap_or_else(|_| Batch::with_capacity(HAND_OVER_ITEMS));
        // A closed writer has already reported its error; the run goes on without it.
        let _ = self.sender.send(std::mem::replace(&mut self.batch, next));
    }

    /// Records the original run's samples of the truth (see [`TruthSample`]).
    pub fn record_samples(&mut self, samples: &[TruthSample]) {
        for sample in samples {
            self.send(
                Topic::Sample,
                Duration::from_secs_f64(sample.sim_seconds),
                JsonBody::Sample(*sample),
            );
        }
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
        let mut seen = Seen::new(&sources.state.borrow());
        let mut wakes = {
            let mut others = vec![
                ChangeWait::boxed(&sources.commands),
                ChangeWait::boxed(&sources.symbols),
                ChangeWait::boxed(&sources.mode),
                ChangeWait::boxed(&sources.periods),
            ];
            others.extend(sources.bias.as_ref().map(ChangeWait::boxed));
            others.extend(sources.maps.as_ref().map(ChangeWait::boxed));
            others.extend(sources.truth.as_ref().map(ChangeWait::boxed));
            others.extend(sources.samples.as_ref().map(ChangeWait::boxed));
            Wakes::new(&shutdown, &sources.state, others, sources.landmarks.take())
        };
        loop {
            let woke = std::future::poll_fn(|context| wakes.poll(context)).await;
            let now = clock.now();
            self.take_changes(&mut sources, &mut seen, now);
            for events in wakes.landmarks() {
                self.record_landmarks(&events, now);
            }
            if woke == Woke::Shutdown {
                break;
            }
        }
        // The scheduler's last snapshot of the maps comes as it stops, after the token.
        if let Some(maps) = sources.maps.as_mut() {
            while maps.changed().await.is_ok() {
                let snapshot = maps.borrow_and_update().clone();
                if let Some(snapshot) = snapshot {
                    self.record_maps(&snapshot);
                }
            }
        }
        self.finish()
    }

    /// Ends the recording: the writer finishes the file with its summary.
    ///
    /// # Errors
    /// Writing the file failed.
    pub fn finish(mut self) -> Result<MessageCounts, RecordError> {
        self.hand_over();
        let Self { sender, writer, .. } = self;
        drop(sender);
        match writer.join() {
            Ok(Ok(counts)) => Ok(TOPICS
                .iter()
                .zip(counts)
                .filter(|&(_, count)| count > 0)
                .map(|(&(topic, _, _), count)| (topic.to_owned(), count))
                .collect()),
            Ok(Err(error)) => Err(RecordError::Write(error)),
            Err(_) => Err(RecordError::Write("the writer thread panicked".to_owned())),
        }
    }

    fn take_changes(&mut self, sources: &mut Sources, seen: &mut Seen, now: Stamp) {
        if sources.state.has_changed().unwrap_or(false) || seen.first {
            // Read in place: the watch's lock is held only while the messages are made,
            // with no await, and a copy of the state per change would cost the run more.
            let state = sources.state.borrow_and_update();
            self.record_state(&state, seen, now);
            seen.first = false;
        }
        if let Some(truth) = sources.truth.as_mut()
            && truth.has_changed().unwrap_or(false)
        {
            let truth = *truth.borrow_and_update();
            // The writer adds its pose on `/pose/truth`.
            self.send_body(Topic::Truth, now, Body::Truth(truth));
        }
        if sources.commands.has_changed().unwrap_or(false) {
            let command = *sources.commands.borrow_and_update();
            if let Some(command) = command {
                self.send(Topic::Command, now, JsonBody::Command(command));
            }
        }
        if let Some(bias) = sources.bias.as_mut()
            && bias.has_changed().unwrap_or(false)
        {
            let bias = *bias.borrow_and_update();
            if let Some(bias) = bias
                && seen.bias != Some(bias)
            {
                seen.bias = Some(bias);
                self.send(Topic::Bias, now, JsonBody::Bias(bias));
            }
        }
        if sources.symbols.has_changed().unwrap_or(false) {
            let symbols = *sources.symbols.borrow_and_update();
            if let Some(estimate) = symbols.pose_estimate
                && seen.estimate != Some(estimate)
            {
                seen.estimate = Some(estimate);
                let pose = pose_in_frame(now, "map", &estimate);
                self.send(Topic::EstimatePose, now, JsonBody::Pose(pose));
            }
            if seen.map_from_odom != Some(symbols.map_from_odom) {
                seen.map_from_odom = Some(symbols.map_from_odom);
                let map_from_odom = symbols.map_from_odom;
                self.send_later(Topic::MapFromOdom, now, move |out| {
                    serde_json::to_writer(out, &frame_transform(now, "map", "odom", &map_from_odom))
                });
            }
        }
        if sources.mode.has_changed().unwrap_or(false) {
            let mode = sources.mode.borrow_and_update().clone();
            let text = match mode.phase_number {
                Some(number) => format!("phase {number}: {}", mode.mode),
                None => format!("planner {}", mode.mode),
            };
            let message = PlannerMode {
                phase_number: mode.phase_number,
                mode: mode.mode,
                since: mode.since,
            };
            self.send_later(Topic::Mode, now, move |out| {
                serde_json::to_writer(out, &message)
            });
            self.send_log(now, text);
        }
        if sources.periods.has_changed().unwrap_or(false) {
            let table = sources.periods.borrow_and_update().clone();
            let periods: BTreeMap<String, u64> = table
                .iter()
                .map(|(name, period_ms)| (name.to_owned(), period_ms))
                .collect();
            let text = periods
                .iter()
                .map(|(name, period_ms)| format!("{name}={period_ms}"))
                .collect::<Vec<_>>()
                .join(",");
            self.send_later(Topic::Periods, now, move |out| {
                serde_json::to_writer(out, &json!({ "periods_ms": periods }))
            });
            self.send_log(now, format!("periods {text}"));
        }
        if let Some(samples) = sources.samples.as_mut()
            && samples.has_changed().unwrap_or(false)
        {
            let samples = samples.borrow_and_update().clone();
            self.record_samples(&samples);
        }
        if let Some(maps) = sources.maps.as_mut()
            && maps.has_changed().unwrap_or(false)
        {
            let snapshot = maps.borrow_and_update().clone();
            if let Some(snapshot) = snapshot {
                self.record_maps(&snapshot);
            }
        }
    }

    /// A line of the planner's log (`foxglove.Log`).
    fn send_log(&mut self, at: Stamp, text: String) {
        self.send_later(Topic::Log, at, move |out| {
            serde_json::to_writer(out, &log_message(at, &text))
        });
    }

    fn record_landmarks(&mut self, events: &crate::stack::LandmarkEvents, now: Stamp) {
        if let Some(known) = &events.known {
            let known = known.clone();
            self.send_later(Topic::KnownRings, now, move |out| {
                serde_json::to_writer(out, &json!({ "rings_m": known }))
            });
        }
        for sighting in &events.sightings {
            let sighting = *sighting;
            self.send_later(Topic::Sightings, now, move |out| {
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
                serde_json::to_writer(out, &message)
            });
        }
        for correction in &events.corrections {
            let correction = *correction;
            self.send_later(Topic::Corrections, now, move |out| {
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
                serde_json::to_writer(out, &message)
            });
        }
    }

    fn record_state(&mut self, state: &RobotState, seen: &mut Seen, now: Stamp) {
        // The writer keeps the ring's ranges from these readings, and writes the scan
        // on `/robot/sonar_scan` after the last reading of a change.
        let mut fresh = fresh_readings(&state.sonar, &mut seen.sonar, |reading| reading.stamp);
        let mut next = fresh.next();
        while let Some(reading) = next {
            next = fresh.next();
            let then_scan = next.is_none();
            self.send_body(Topic::Sonar, now, Body::Sonar { reading, then_scan });
        }
        // The IR ring and the bumpers report together: one message per publish.
        let ir: Vec<_> = fresh_readings(&state.ir, &mut seen.ir, |reading| reading.stamp).collect();
        if !ir.is_empty() {
            self.send(Topic::Ir, now, JsonBody::Ranges(Readings { readings: ir }));
        }
        let bumpers: Vec<_> =
            fresh_readings(&state.bumpers, &mut seen.bumpers, |reading| reading.stamp).collect();
        if !bumpers.is_empty() {
            let readings = Readings { readings: bumpers };
            self.send(Topic::Bumper, now, JsonBody::Bumpers(readings));
        }
        if let Some(odometry) = state.odometry
            && seen.odometry != Some(odometry.stamp)
        {
            seen.odometry = Some(odometry.stamp);
            // The writer adds its pose on `/pose/odometry`.
            self.send_body(Topic::Odometry, now, Body::Odometry(odometry));
        }
        if let Some(battery) = state.battery
            && seen.battery != Some(battery.stamp)
        {
            seen.battery = Some(battery.stamp);
            self.send(Topic::Battery, now, JsonBody::Battery(battery));
        }
        if let Some(head) = state.head
            && seen.head != Some(head.stamp)
        {
            seen.head = Some(head.stamp);
            self.send(Topic::Head, now, JsonBody::Head(head));
        }
        if let Some(report) = state.dispenser
            && seen.dispenser != Some(report)
        {
            seen.dispenser = Some(report);
            self.send_later(Topic::Dispenser, now, move |out| {
                serde_json::to_writer(out, &report)
            });
        }
        if let Some(frame) = &state.camera
            && seen.camera != Some(frame.stamp)
        {
            seen.camera = Some(frame.stamp);
            // The writer writes the frame's head on `/camera/head` first.
            let image = Body::Image {
                stamp: frame.stamp,
                head: frame.head,
                image: std::sync::Arc::clone(&frame.image),
            };
            self.send_body(Topic::CameraImage, now, image);
        }
        let links = Links::of(state);
        if seen.links != Some(links) {
            seen.links = Some(links);
            let links = Links {
                base: state.base_link,
                head: state.head_link,
                streams: state.streams,
                brake_engaged: state.brake_engaged,
            };
            self.send(Topic::Link, now, JsonBody::Links(Box::new(links)));
        }
    }

    fn record_maps(&mut self, snapshot: &MapSnapshot) {
        let at = snapshot.at;
        if let Some(grid) = &snapshot.grid {
            let grid = Body::Grid {
                at,
                grid: std::sync::Arc::clone(grid),
            };
            self.send_body(Topic::Grid, at, grid);
        }
        if let Some(topo) = &snapshot.topo {
            // The writer walks the graph: the run's thread hands over the snapshot.
            let topo = std::sync::Arc::clone(topo);
            let route = snapshot.route.clone();
            self.send_later(Topic::Topo, at, move |out| {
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
                serde_json::to_writer(out, &message)
            });
        }
    }
}

/// What the recorder taps of the middle layer's blackboard (see [`Recording::observe`]).
#[derive(Debug)]
pub struct Observed {
    pub maps: watch::Receiver<Option<MapSnapshot>>,
    pub landmarks: mpsc::Receiver<crate::stack::LandmarkEvents>,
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
        let recorder = Recorder::create(&plan.path, &plan.info, profile)?;
        let (samples, samples_rx) = watch::channel(Vec::new());
        let sources = Sources {
            state: state.clone(),
            commands,
            bias: Some(stack.bias.clone()),
            symbols: stack.symbols.clone(),
            mode: stack.mode.clone(),
            periods: stack.periods.clone(),
            maps: Some(observed.maps),
            truth: truth.cloned(),
            landmarks: Some(observed.landmarks),
            samples: truth.is_some().then_some(samples_rx),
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

/// What the recorder has already written, to write each reading once.
struct Seen {
    first: bool,
    sonar: Vec<Option<Stamp>>,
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
    map_from_odom: Option<Pose2D>,
}

impl Seen {
    fn new(state: &RobotState) -> Self {
        Self {
            first: true,
            sonar: vec![None; state.sonar.len()],
            ir: vec![None; state.ir.len()],
            bumpers: vec![None; state.bumpers.len()],
            odometry: None,
            battery: None,
            head: None,
            camera: None,
            dispenser: None,
            links: None,
            bias: None,
            estimate: None,
            map_from_odom: None,
        }
    }
}

fn frame_transform(at: Stamp, parent: &str, child: &str, pose: &Pose2D) -> Value {
    let pose = foxglove_pose(pose);
    json!({
        "timestamp": foxglove_time(at),
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": pose.position,
        "rotation": pose.orientation,
    })
}

fn log_message(at: Stamp, text: &str) -> Value {
    // Level 2: INFO.
    json!({
        "timestamp": foxglove_time(at),
        "level": 2,
        "message": text,
        "name": "planner",
        "file": "",
        "line": 0,
    })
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
}
