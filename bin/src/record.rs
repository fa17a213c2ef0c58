//! `--mcap PATH`: an MCAP recording of every raw input and every decision of a run.
//!
//! The recorder is one task on the run's runtime that watches the channels between the
//! layers and turns each change into a JSON message, and one writer thread that owns the
//! file: the run never waits on the disk. The writer closes a chunk at least once a
//! second of wall time, so a run killed without warning keeps all but its last second;
//! the end of the run (and Ctrl-C in `mage sim`) finishes the file with its summary.
//!
//! Log time is the run's clock (simulated time under `mage sim`), in nanoseconds. The
//! readings are recorded once each, by stamp, so that [`crate::replay`] can publish the
//! same state vector at the same instants. Channels with a Foxglove well-known schema
//! (`foxglove.*`, JSON) open in Foxglove without plugins; the rest carry `mage.*` JSON
//! schemas of their own. [`TOPICS`] lists them all.

use crate::stack::MapSnapshot;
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
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::Duration;
use tokio::sync::{mpsc, watch};
use tokio_util::sync::CancellationToken;

/// How often grid and topological-map snapshots are recorded, in run time.
pub const MAP_RECORD_PERIOD: Duration = Duration::from_secs(5);

/// The writer closes the open chunk at least this often (wall time).
const FLUSH_PERIOD: Duration = Duration::from_millis(500);

/// The recorder hands messages to the writer once this many bytes or this much wall time
/// have gathered. Wall time, not run time: in a real-time run the two agree, and a batch
/// is well inside the writer's flush period; under paused time a batch of run time passes
/// in microseconds, and handing over that often (each hand-over wakes the writer thread)
/// cost the run more than the encoding.
const BATCH_BYTES: usize = 1 << 20;
const BATCH_PERIOD: Duration = Duration::from_millis(100);
/// The wall clock is read once per this many messages.
const BATCH_CLOCK_EVERY: usize = 32;

/// A chunk is also closed when it grows this large.
const CHUNK_SIZE_BYTES: u64 = 1 << 20;

/// The recorded channels: topic, schema name, and whether replay needs it.
pub mod topics {
    pub const RUN: &str = "/mage/run";
    pub const SONAR: &str = "/robot/sonar";
    pub const IR: &str = "/robot/ir";
    pub const BUMPER: &str = "/robot/bumper";
    pub const ODOMETRY: &str = "/robot/odometry";
    pub const BATTERY: &str = "/robot/battery";
    pub const HEAD: &str = "/robot/head";
    pub const LINK: &str = "/robot/link";
    pub const CAMERA_IMAGE: &str = "/camera/image";
    pub const CAMERA_HEAD: &str = "/camera/head";
    pub const SONAR_SCAN: &str = "/robot/sonar_scan";
    pub const ODOMETRY_POSE: &str = "/pose/odometry";
    pub const ESTIMATE_POSE: &str = "/pose/estimate";
    pub const MAP_FROM_ODOM: &str = "/tf";
    pub const TRUTH: &str = "/sim/truth";
    pub const TRUTH_POSE: &str = "/pose/truth";
    pub const SAMPLE: &str = "/sim/sample";
    pub const COMMAND: &str = "/motion/command";
    pub const BIAS: &str = "/schema/bias";
    pub const PERIODS: &str = "/planner/periods";
    pub const MODE: &str = "/planner/mode";
    pub const LOG: &str = "/planner/log";
    pub const GRID: &str = "/map/grid";
    pub const TOPO: &str = "/map/topo";
    pub const SIGHTINGS: &str = "/landmark/sightings";
    pub const CORRECTIONS: &str = "/landmark/corrections";
    pub const KNOWN_RINGS: &str = "/landmark/known";
}

/// Every channel of a recording: (topic, schema name).
pub const TOPICS: &[(&str, &str)] = &[
    (topics::RUN, "mage.RunInfo"),
    (topics::SONAR, "mage.RangeReading"),
    (topics::IR, "mage.RangeReadings"),
    (topics::BUMPER, "mage.BumperReadings"),
    (topics::ODOMETRY, "mage.Odometry"),
    (topics::BATTERY, "mage.Battery"),
    (topics::HEAD, "mage.HeadState"),
    (topics::LINK, "mage.Links"),
    (topics::CAMERA_IMAGE, "foxglove.RawImage"),
    (topics::CAMERA_HEAD, "mage.HeadState"),
    (topics::SONAR_SCAN, "foxglove.LaserScan"),
    (topics::ODOMETRY_POSE, "foxglove.PoseInFrame"),
    (topics::ESTIMATE_POSE, "foxglove.PoseInFrame"),
    (topics::MAP_FROM_ODOM, "foxglove.FrameTransform"),
    (topics::TRUTH, "mage.GroundTruth"),
    (topics::TRUTH_POSE, "foxglove.PoseInFrame"),
    (topics::SAMPLE, "mage.TruthSample"),
    (topics::COMMAND, "mage.MotionCommand"),
    (topics::BIAS, "mage.MotorBias"),
    (topics::PERIODS, "mage.PeriodTable"),
    (topics::MODE, "mage.PlannerMode"),
    (topics::LOG, "foxglove.Log"),
    (topics::GRID, "foxglove.Grid"),
    (topics::TOPO, "mage.TopoMap"),
    (topics::SIGHTINGS, "mage.Sighting"),
    (topics::CORRECTIONS, "mage.Correction"),
    (topics::KNOWN_RINGS, "mage.KnownRings"),
];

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
    /// `off` or `truth`.
    pub localize: String,
    pub realtime: bool,
    pub grid: GridConfig,
    pub mage_version: String,
}

/// The true pose the original run's measuring side read at one sample instant (written
/// at the end of a simulated run). Replay compares it with the recorded truth stream to
/// tell whether the sample was taken before or after the driver published at that instant.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TruthSample {
    pub sim_seconds: f64,
    pub truth: Pose2D,
}

/// The samples of a finished simulated run, for [`SimRecording::samples`].
#[must_use]
pub fn truth_samples(trajectory: &[crate::TrajectorySample]) -> Vec<TruthSample> {
    trajectory
        .iter()
        .map(|sample| TruthSample {
            sim_seconds: sample.sim_seconds,
            truth: sample.truth,
        })
        .collect()
}

/// The readings of a ring that reported together (`/robot/ir`, `/robot/bumper`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Readings<T> {
    pub readings: Vec<T>,
}

/// The links of the drivers (`/robot/link`), recorded when anything but the frame counter
/// changes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Links {
    pub base: LinkHealth,
    pub head: LinkHealth,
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

/// One message for the writer thread.
#[derive(Debug)]
struct ToWriter {
    channel: u16,
    log_time_ns: u64,
    /// Where the message lies in its batch's bytes.
    start: usize,
    end: usize,
    /// The binary `data` field, encoded by the writer thread in front of the rest of the
    /// object: base64 of a camera frame costs more than the rest of a run's recording,
    /// so the run's own thread only hands over a reference.
    data: Option<Payload>,
}

/// A binary field, as the run made it, to be turned into base64 by the writer thread.
#[derive(Debug)]
enum Payload {
    /// A camera frame's pixels, `rgb8`.
    Image(std::sync::Arc<image::RgbImage>),
    /// The evidence grid's log-odds, one signed byte per cell (`INT8`).
    Grid(std::sync::Arc<mage_grid::EvidenceGrid>),
}

impl Payload {
    /// Writes `{"data":"<base64>",` and then `rest`, a JSON object, without its brace.
    fn write_object(&self, rest: &[u8], out: &mut Vec<u8>) {
        use base64::Engine as _;
        let engine = &base64::engine::general_purpose::STANDARD;
        out.clear();
        out.extend_from_slice(br#"{"data":""#);
        let mut encode = |bytes: &[u8]| {
            let start = out.len();
            out.resize(
                start + base64::encoded_len(bytes.len(), true).unwrap_or(0),
                0,
            );
            let written = engine
                .encode_slice(bytes, &mut out[start..])
                .unwrap_or_default();
            out.truncate(start + written);
        };
        match self {
            Self::Image(image) => encode(image.as_raw()),
            Self::Grid(grid) => {
                let cells: Vec<u8> = grid
                    .log_odds_units()
                    .iter()
                    .map(|&units| units.to_le_bytes()[0])
                    .collect();
                encode(&cells);
            }
        }
        out.push(b'"');
        match rest.split_first() {
            Some((b'{', fields)) if fields != b"}" => {
                out.push(b',');
                out.extend_from_slice(fields);
            }
            _ => out.push(b'}'),
        }
    }
}

/// Messages handed to the writer together, their JSON in one buffer (one allocation
/// per batch, not per message).
#[derive(Debug, Default)]
struct Batch {
    bytes: Vec<u8>,
    messages: Vec<ToWriter>,
}

/// An open recording: the writer thread and the way to it.
#[derive(Debug)]
pub struct Recorder {
    #[allow(
        clippy::disallowed_types,
        reason = "the recorder must neither make the run wait (the layers' timing would change) nor drop a reading (replay needs them all); the writer keeps up, so the queue stays short"
    )]
    sender: mpsc::UnboundedSender<Batch>,
    /// Messages not yet handed to the writer: they go in batches, since every hand-over
    /// wakes the writer thread.
    batch: Batch,
    batch_since: Option<std::time::Instant>,
    channels: BTreeMap<&'static str, u16>,
    counts: MessageCounts,
    writer: std::thread::JoinHandle<Result<(), String>>,
    profile: RobotProfile,
}

impl Recorder {
    /// Creates `path`, writes the schemas, the channels and the run's [`RunInfo`], and
    /// starts the writer thread. With `exit_on_interrupt` (a simulated run, which has no
    /// shutdown sequence of its own), Ctrl-C finishes the file and ends the process with
    /// code 130.
    ///
    /// # Errors
    /// The file cannot be created.
    pub fn create(
        path: &Path,
        info: &RunInfo,
        profile: &RobotProfile,
        exit_on_interrupt: bool,
    ) -> Result<Self, RecordError> {
        let create_error = |reason: String| RecordError::Create {
            path: path.to_owned(),
            reason,
        };
        let file = std::fs::File::create(path).map_err(|error| create_error(error.to_string()))?;
        let mut writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(1)
            .chunk_size(Some(CHUNK_SIZE_BYTES))
            .profile("")
            .library(concat!("mage ", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::new(file))
            .map_err(|error| create_error(error.to_string()))?;
        let mut channels = BTreeMap::new();
        let mut schema_ids: BTreeMap<&str, u16> = BTreeMap::new();
        for &(topic, schema_name) in TOPICS {
            let schema_id = match schema_ids.get(schema_name) {
                Some(&id) => id,
                None => {
                    let definition = schema_definition(schema_name).to_string();
                    let id = writer
                        .add_schema(schema_name, "jsonschema", definition.as_bytes())
                        .map_err(|error| create_error(error.to_string()))?;
                    schema_ids.insert(schema_name, id);
                    id
                }
            };
            let channel = writer
                .add_channel(schema_id, topic, "json", &BTreeMap::new())
                .map_err(|error| create_error(error.to_string()))?;
            channels.insert(topic, channel);
        }
        let (sender, receiver) = mpsc::unbounded_channel();
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|error| create_error(error.to_string()))?;
        let writer = std::thread::Builder::new()
            .name("mcap-writer".to_owned())
            .spawn(move || runtime.block_on(write_loop(writer, receiver, exit_on_interrupt)))
            .map_err(|error| create_error(error.to_string()))?;
        let mut recorder = Self {
            sender,
            batch: Batch::default(),
            batch_since: None,
            channels,
            counts: MessageCounts::new(),
            writer,
            profile: profile.clone(),
        };
        recorder.send(topics::RUN, Duration::ZERO, info);
        Ok(recorder)
    }

    fn send(&mut self, topic: &'static str, at: Stamp, message: &impl Serialize) {
        self.send_with_data(topic, at, message, None);
    }

    /// Sends `message`, with `data` (if any) as its base64 `data` field, which the writer
    /// thread encodes (see [`Payload`]).
    fn send_with_data(
        &mut self,
        topic: &'static str,
        at: Stamp,
        message: &impl Serialize,
        data: Option<Payload>,
    ) {
        let Some(&channel) = self.channels.get(topic) else {
            return;
        };
        let bytes = &mut self.batch.bytes;
        let start = bytes.len();
        if let Err(error) = serde_json::to_writer(&mut *bytes, message) {
            tracing::warn!(topic, %error, "mcap: a message could not be encoded");
            bytes.truncate(start);
            return;
        }
        let end = bytes.len();
        *self.counts.entry(topic.to_owned()).or_insert(0) += 1;
        self.batch.messages.push(ToWriter {
            channel,
            log_time_ns: u64::try_from(at.as_nanos()).unwrap_or(u64::MAX),
            start,
            end,
            data,
        });
        let count = self.batch.messages.len();
        if end >= BATCH_BYTES || (count % BATCH_CLOCK_EVERY == 1 && self.batch_is_old()) {
            self.hand_over();
        }
    }

    /// Whether the open batch has gathered for longer than [`BATCH_PERIOD`] of wall time
    /// (the clock starts with the batch's first look at it).
    #[allow(
        clippy::disallowed_methods,
        reason = "batching is a matter of wall time: how long a killed run's last messages wait"
    )]
    fn batch_is_old(&mut self) -> bool {
        let now = std::time::Instant::now();
        let since = *self.batch_since.get_or_insert(now);
        now.saturating_duration_since(since) >= BATCH_PERIOD
    }

    fn hand_over(&mut self) {
        if self.batch.messages.is_empty() {
            return;
        }
        self.batch_since = None;
        // A closed writer has already reported its error; the run goes on without it.
        let _ = self.sender.send(std::mem::take(&mut self.batch));
    }

    /// Records the original run's samples of the truth (see [`TruthSample`]).
    pub fn record_samples(&mut self, samples: &[TruthSample]) {
        for sample in samples {
            self.send(
                topics::SAMPLE,
                Duration::from_secs_f64(sample.sim_seconds),
                sample,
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
        loop {
            // `changed()` marks the version it reports as seen; the change is put back so
            // that `take_changes`, which asks every channel, takes it with the others.
            let cancelled = tokio::select! {
                biased;
                () = shutdown.cancelled() => true,
                changed = sources.state.changed() => {
                    sources.state.mark_changed();
                    changed.is_err()
                }
                Ok(()) = sources.commands.changed() => {
                    sources.commands.mark_changed();
                    false
                }
                Ok(()) = changed_or_pending(sources.bias.as_mut()) => {
                    mark(sources.bias.as_mut());
                    false
                }
                Ok(()) = sources.symbols.changed() => {
                    sources.symbols.mark_changed();
                    false
                }
                Ok(()) = sources.mode.changed() => {
                    sources.mode.mark_changed();
                    false
                }
                Ok(()) = sources.periods.changed() => {
                    sources.periods.mark_changed();
                    false
                }
                Ok(()) = changed_or_pending(sources.maps.as_mut()) => {
                    mark(sources.maps.as_mut());
                    false
                }
                Ok(()) = changed_or_pending(sources.truth.as_mut()) => {
                    mark(sources.truth.as_mut());
                    false
                }
                Ok(()) = changed_or_pending(sources.samples.as_mut()) => {
                    mark(sources.samples.as_mut());
                    false
                }
                Some(events) = recv_or_pending(sources.landmarks.as_mut()) => {
                    self.record_landmarks(&events, clock.now());
                    false
                }
            };
            self.take_changes(&mut sources, &mut seen, clock.now());
            if cancelled {
                break;
            }
        }
        if let Some(landmarks) = sources.landmarks.as_mut() {
            while let Ok(events) = landmarks.try_recv() {
                self.record_landmarks(&events, clock.now());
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
        let Self {
            sender,
            writer,
            counts,
            ..
        } = self;
        drop(sender);
        match writer.join() {
            Ok(Ok(())) => Ok(counts),
            Ok(Err(error)) => Err(RecordError::Write(error)),
            Err(_) => Err(RecordError::Write("the writer thread panicked".to_owned())),
        }
    }

    fn take_changes(&mut self, sources: &mut Sources, seen: &mut Seen, now: Stamp) {
        if sources.state.has_changed().unwrap_or(false) || seen.first {
            let state = sources.state.borrow_and_update().clone();
            self.record_state(&state, seen, now);
            seen.first = false;
        }
        if let Some(truth) = sources.truth.as_mut()
            && truth.has_changed().unwrap_or(false)
        {
            let truth = *truth.borrow_and_update();
            self.send(topics::TRUTH, now, &truth);
            self.send(
                topics::TRUTH_POSE,
                now,
                &pose_in_frame(now, "map", &truth.pose),
            );
        }
        if sources.commands.has_changed().unwrap_or(false) {
            let command = *sources.commands.borrow_and_update();
            if let Some(command) = command {
                self.send(topics::COMMAND, now, &command);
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
                self.send(topics::BIAS, now, &bias);
            }
        }
        if sources.symbols.has_changed().unwrap_or(false) {
            let symbols = *sources.symbols.borrow_and_update();
            if let Some(estimate) = symbols.pose_estimate
                && seen.estimate != Some(estimate)
            {
                seen.estimate = Some(estimate);
                self.send(
                    topics::ESTIMATE_POSE,
                    now,
                    &pose_in_frame(now, "map", &estimate),
                );
            }
            if seen.map_from_odom != Some(symbols.map_from_odom) {
                seen.map_from_odom = Some(symbols.map_from_odom);
                self.send(
                    topics::MAP_FROM_ODOM,
                    now,
                    &frame_transform(now, "map", "odom", &symbols.map_from_odom),
                );
            }
        }
        if sources.mode.has_changed().unwrap_or(false) {
            let mode = sources.mode.borrow_and_update().clone();
            let message = PlannerMode {
                phase_number: mode.phase_number,
                mode: mode.mode.clone(),
                since: mode.since,
            };
            self.send(topics::MODE, now, &message);
            let text = match mode.phase_number {
                Some(number) => format!("phase {number}: {}", mode.mode),
                None => format!("planner {}", mode.mode),
            };
            self.send(topics::LOG, now, &log_message(now, &text));
        }
        if sources.periods.has_changed().unwrap_or(false) {
            let table = sources.periods.borrow_and_update().clone();
            let periods: BTreeMap<&str, u64> = table.iter().collect();
            self.send(topics::PERIODS, now, &json!({ "periods_ms": periods }));
            let text = periods
                .iter()
                .map(|(name, period_ms)| format!("{name}={period_ms}"))
                .collect::<Vec<_>>()
                .join(",");
            self.send(
                topics::LOG,
                now,
                &log_message(now, &format!("periods {text}")),
            );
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

    fn record_landmarks(&mut self, events: &crate::stack::LandmarkEvents, now: Stamp) {
        if let Some(known) = &events.known {
            self.send(topics::KNOWN_RINGS, now, &json!({ "rings_m": known }));
        }
        for sighting in &events.sightings {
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
            self.send(topics::SIGHTINGS, now, &message);
        }
        for correction in &events.corrections {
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
            self.send(topics::CORRECTIONS, now, &message);
        }
    }

    fn record_state(&mut self, state: &RobotState, seen: &mut Seen, now: Stamp) {
        let mut sonar_fired = false;
        for reading in fresh_readings(&state.sonar, &mut seen.sonar, |reading| reading.stamp) {
            self.send(topics::SONAR, now, &reading);
            sonar_fired = true;
        }
        if sonar_fired {
            let scan = self.sonar_scan(state, now);
            self.send(topics::SONAR_SCAN, now, &scan);
        }
        // The IR ring and the bumpers report together: one message per publish.
        let ir: Vec<_> = fresh_readings(&state.ir, &mut seen.ir, |reading| reading.stamp).collect();
        if !ir.is_empty() {
            self.send(topics::IR, now, &Readings { readings: ir });
        }
        let bumpers: Vec<_> =
            fresh_readings(&state.bumpers, &mut seen.bumpers, |reading| reading.stamp).collect();
        if !bumpers.is_empty() {
            self.send(topics::BUMPER, now, &Readings { readings: bumpers });
        }
        if let Some(odometry) = state.odometry
            && seen.odometry != Some(odometry.stamp)
        {
            seen.odometry = Some(odometry.stamp);
            self.send(topics::ODOMETRY, now, &odometry);
            self.send(
                topics::ODOMETRY_POSE,
                now,
                &pose_in_frame(now, "odom", &odometry.pose_in_odom),
            );
        }
        if let Some(battery) = state.battery
            && seen.battery != Some(battery.stamp)
        {
            seen.battery = Some(battery.stamp);
            self.send(topics::BATTERY, now, &battery);
        }
        if let Some(head) = state.head
            && seen.head != Some(head.stamp)
        {
            seen.head = Some(head.stamp);
            self.send(topics::HEAD, now, &head);
        }
        if let Some(frame) = &state.camera
            && seen.camera != Some(frame.stamp)
        {
            seen.camera = Some(frame.stamp);
            let image = &frame.image;
            let message = json!({
                "timestamp": timestamp(frame.stamp),
                "frame_id": "camera",
                "width": image.width(),
                "height": image.height(),
                "encoding": "rgb8",
                "step": image.width() * 3,
            });
            self.send(topics::CAMERA_HEAD, now, &frame.head);
            self.send_with_data(
                topics::CAMERA_IMAGE,
                now,
                &message,
                Some(Payload::Image(std::sync::Arc::clone(image))),
            );
        }
        let links = Links {
            base: LinkHealth {
                frames_ok: 0,
                ..state.base_link
            },
            head: LinkHealth {
                frames_ok: 0,
                ..state.head_link
            },
        };
        if seen.links != Some(links) {
            seen.links = Some(links);
            self.send(
                topics::LINK,
                now,
                &Links {
                    base: state.base_link,
                    head: state.head_link,
                },
            );
        }
    }

    /// The ring as a Foxglove laser scan from the body's centre: the transducers sit on a
    /// ring facing outwards, evenly spaced.
    fn sonar_scan(&self, state: &RobotState, now: Stamp) -> LaserScan<'static> {
        let transducers = &self.profile.sonar;
        let ranges: Vec<f64> = state
            .sonar
            .iter()
            .enumerate()
            .map(|(index, reading)| {
                let offset_m = transducers
                    .get(index)
                    .map_or(0.0, |pose| pose.x_m.hypot(pose.y_m));
                reading
                    .and_then(|reading| reading.range_m)
                    .map_or(0.0, |range_m| range_m + offset_m)
            })
            .collect();
        let start_angle = transducers.first().map_or(0.0, |pose| pose.heading_rad);
        let end_angle = transducers.last().map_or(0.0, |pose| pose.heading_rad);
        let end_angle = if end_angle < start_angle {
            end_angle + std::f64::consts::TAU
        } else {
            end_angle
        };
        LaserScan {
            timestamp: foxglove_time(now),
            frame_id: "base_link",
            pose: foxglove_pose(&Pose2D::identity()),
            start_angle,
            end_angle,
            ranges,
            intensities: [],
        }
    }

    fn record_maps(&mut self, snapshot: &MapSnapshot) {
        let at = snapshot.at;
        if let Some(grid) = &snapshot.grid {
            let geometry = grid.geometry();
            let message = json!({
                "timestamp": timestamp(at),
                "frame_id": "map",
                "pose": pose_json(&Pose2D::new(geometry.origin_x_m, geometry.origin_y_m, 0.0)),
                "column_count": geometry.width_cells,
                "cell_size": { "x": geometry.resolution_m, "y": geometry.resolution_m },
                "row_stride": geometry.width_cells,
                "cell_stride": 1,
                // INT8 (2): log-odds in the grid's own units (see mage_grid).
                "fields": [{ "name": "log_odds", "offset": 0, "type": 2 }],
            });
            self.send_with_data(
                topics::GRID,
                at,
                &message,
                Some(Payload::Grid(std::sync::Arc::clone(grid))),
            );
        }
        if let Some(topo) = &snapshot.topo {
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
                route: snapshot
                    .route
                    .iter()
                    .map(|waypoint| [waypoint.x_m, waypoint.y_m])
                    .collect(),
            };
            self.send(topics::TOPO, at, &message);
        }
    }
}

/// What the recorder taps of the middle layer's blackboard (see [`SimRecording::observe_maps`]).
#[derive(Debug)]
pub struct Observed {
    pub maps: watch::Receiver<Option<MapSnapshot>>,
    pub landmarks: mpsc::Receiver<crate::stack::LandmarkEvents>,
}

/// Batches of landmark events the recorder's queue holds (one per scheduler refresh).
const LANDMARK_BATCHES: usize = 4096;

/// The recording of a simulated run, as `mage sim --mcap` wires it: see
/// [`SimRecording::observe_maps`], [`SimRecording::start`], [`SimRecording::samples`]
/// and [`SimRecording::join`], in that order.
#[derive(Debug)]
pub struct SimRecording {
    task: tokio::task::JoinHandle<Result<MessageCounts, RecordError>>,
    samples: watch::Sender<Vec<TruthSample>>,
}

impl SimRecording {
    /// Before the stack is spawned: the observer of the maps, when the run records.
    pub fn observe_maps(
        options: &crate::SimRunOptions,
        stack_options: &mut crate::stack::StackOptions,
    ) -> Option<Observed> {
        options.mcap.as_ref()?;
        Some(Self::observe(stack_options))
    }

    /// The taps on the blackboard a recording needs, added to `stack_options`.
    pub fn observe(stack_options: &mut crate::stack::StackOptions) -> Observed {
        let (observer, maps) = crate::stack::map_snapshots(MAP_RECORD_PERIOD);
        stack_options.observers.push(observer);
        let (observer, landmarks) = crate::stack::landmark_events(LANDMARK_BATCHES);
        stack_options.observers.push(observer);
        Observed { maps, landmarks }
    }

    /// `mage robot --mcap`: records the real drivers' readings (no truth). Ctrl-C is the
    /// robot's own shutdown sequence, which ends the recording through `shutdown`.
    ///
    /// # Errors
    /// The file cannot be created.
    #[allow(
        clippy::too_many_arguments,
        reason = "one call in the run's wiring hands over every channel it watches"
    )]
    pub fn start_robot(
        path: &Path,
        options: &crate::robot::RobotOptions,
        profile: &RobotProfile,
        stack: &crate::stack::Stack,
        state: &watch::Receiver<RobotState>,
        commands: watch::Receiver<Option<MotionCommand>>,
        observed: Observed,
        clock: RunClock,
        shutdown: &CancellationToken,
    ) -> Result<Self, RecordError> {
        let info = RunInfo {
            source: "robot".to_owned(),
            world: None,
            start: [0.0, 0.0, 0.0],
            seed: 0,
            duration_s: options.duration.map(|duration| duration.as_secs_f64()),
            mission: options.mission.clone(),
            periods: options.periods.clone(),
            localize: "off".to_owned(),
            realtime: true,
            grid: mage_grid::GridConfig::default(),
            mage_version: env!("CARGO_PKG_VERSION").to_owned(),
        };
        let recorder = Recorder::create(path, &info, profile, false)?;
        let (samples, _) = watch::channel(Vec::new());
        let sources = Sources {
            state: state.clone(),
            commands,
            bias: Some(stack.bias.clone()),
            symbols: stack.symbols.clone(),
            mode: stack.mode.clone(),
            periods: stack.periods.clone(),
            maps: Some(observed.maps),
            truth: None,
            landmarks: Some(observed.landmarks),
            samples: None,
        };
        let task = tokio::spawn(recorder.run(sources, clock, shutdown.clone()));
        Ok(Self { task, samples })
    }

    /// Opens the file and starts recording (nothing when the run does not record).
    ///
    /// # Errors
    /// The file cannot be created.
    #[allow(
        clippy::too_many_arguments,
        reason = "one call in the run's wiring hands over every channel it watches"
    )]
    pub fn start(
        options: &crate::SimRunOptions,
        profile: &RobotProfile,
        start: Pose2D,
        stack: &crate::stack::Stack,
        state: &watch::Receiver<RobotState>,
        commands: watch::Receiver<Option<MotionCommand>>,
        truth: &watch::Receiver<GroundTruth>,
        observed: Option<Observed>,
        clock: RunClock,
        shutdown: &CancellationToken,
    ) -> Result<Option<Self>, RecordError> {
        let Some(path) = &options.mcap else {
            return Ok(None);
        };
        let info = RunInfo {
            source: "sim".to_owned(),
            world: Some(options.world.label()),
            start: [start.x_m, start.y_m, start.theta_rad],
            seed: options.seed,
            duration_s: Some(options.duration.as_secs_f64()),
            mission: options.mission.clone(),
            periods: options.periods.clone(),
            localize: localize_name(options.localize),
            realtime: options.realtime,
            grid: options.grid,
            mage_version: env!("CARGO_PKG_VERSION").to_owned(),
        };
        let recorder = Recorder::create(path, &info, profile, true)?;
        let (samples, samples_rx) = watch::channel(Vec::new());
        let sources = Sources {
            state: state.clone(),
            commands,
            bias: Some(stack.bias.clone()),
            symbols: stack.symbols.clone(),
            mode: stack.mode.clone(),
            periods: stack.periods.clone(),
            maps: observed.as_ref().map(|observed| observed.maps.clone()),
            truth: Some(truth.clone()),
            landmarks: observed.map(|observed| observed.landmarks),
            samples: Some(samples_rx),
        };
        let task = tokio::spawn(recorder.run(sources, clock, shutdown.clone()));
        Ok(Some(Self { task, samples }))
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
            links: None,
            bias: None,
            estimate: None,
            map_from_odom: None,
        }
    }
}

/// The readings of `slots` with a stamp other than the one last seen at their index, which
/// becomes theirs: each reading is recorded once.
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

fn mark<T>(receiver: Option<&mut watch::Receiver<T>>) {
    if let Some(receiver) = receiver {
        receiver.mark_changed();
    }
}

async fn recv_or_pending<T>(receiver: Option<&mut mpsc::Receiver<T>>) -> Option<T> {
    match receiver {
        Some(receiver) => receiver.recv().await,
        None => std::future::pending().await,
    }
}

async fn changed_or_pending<T>(
    receiver: Option<&mut watch::Receiver<T>>,
) -> Result<(), watch::error::RecvError> {
    match receiver {
        Some(receiver) => receiver.changed().await,
        None => std::future::pending().await,
    }
}

/// The writer thread's loop, on a small runtime of its own (wall time, and a signal
/// driver the run's runtime may lack): messages in, a chunk closed at least every
/// [`FLUSH_PERIOD`], the summary written when the channel closes.
async fn write_loop(
    mut writer: mcap::Writer<BufWriter<std::fs::File>>,
    mut receiver: mpsc::UnboundedReceiver<Batch>,
    exit_on_interrupt: bool,
) -> Result<(), String> {
    let mut sequences: BTreeMap<u16, u32> = BTreeMap::new();
    let mut with_data = Vec::new();
    let mut write = |writer: &mut mcap::Writer<_>, batch: Batch| -> Result<(), String> {
        for message in &batch.messages {
            let sequence = sequences.entry(message.channel).or_insert(0);
            *sequence += 1;
            let header = mcap::records::MessageHeader {
                channel_id: message.channel,
                sequence: *sequence,
                log_time: message.log_time_ns,
                publish_time: message.log_time_ns,
            };
            let json = batch
                .bytes
                .get(message.start..message.end)
                .unwrap_or_default();
            let data = match &message.data {
                None => json,
                Some(payload) => {
                    payload.write_object(json, &mut with_data);
                    &with_data
                }
            };
            writer
                .write_to_known_channel(&header, data)
                .map_err(|error| error.to_string())?;
        }
        Ok(())
    };
    let mut flush = tokio::time::interval(FLUSH_PERIOD);
    flush.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let interrupt = async {
        if exit_on_interrupt && tokio::signal::ctrl_c().await.is_ok() {
            return;
        }
        std::future::pending::<()>().await;
    };
    tokio::pin!(interrupt);
    let mut unflushed = false;
    loop {
        tokio::select! {
            biased;
            () = &mut interrupt => {
                // Take what the run already handed over, then close the file.
                while let Ok(batch) = receiver.try_recv() {
                    write(&mut writer, batch)?;
                }
                let code = match writer.finish() {
                    Ok(_) => 130,
                    Err(error) => {
                        eprintln!("error: --mcap: finishing the recording failed: {error}");
                        1
                    }
                };
                eprintln!("interrupted: the recording is closed");
                std::process::exit(code);
            }
            _ = flush.tick() => {
                if unflushed {
                    writer.flush().map_err(|error| error.to_string())?;
                    unflushed = false;
                }
            }
            batch = receiver.recv() => match batch {
                Some(batch) => {
                    write(&mut writer, batch)?;
                    unflushed = true;
                }
                None => break,
            },
        }
    }
    writer.finish().map_err(|error| error.to_string())?;
    Ok(())
}

/// A Foxglove `Time`.
fn timestamp(at: Stamp) -> Value {
    json!({ "sec": at.as_secs(), "nsec": at.subsec_nanos() })
}

/// Foxglove's `Time`, `Vector3`, `Quaternion`, `Pose` and `PoseInFrame`, typed: the
/// per-tick messages are encoded without building a JSON tree.
#[derive(Serialize)]
struct FoxgloveTime {
    sec: u64,
    nsec: u32,
}

#[derive(Serialize)]
struct Vector3 {
    x: f64,
    y: f64,
    z: f64,
}

#[derive(Serialize)]
struct Quaternion {
    x: f64,
    y: f64,
    z: f64,
    w: f64,
}

#[derive(Serialize)]
struct FoxglovePose {
    position: Vector3,
    orientation: Quaternion,
}

#[derive(Serialize)]
struct PoseInFrame<'a> {
    timestamp: FoxgloveTime,
    frame_id: &'a str,
    pose: FoxglovePose,
}

#[derive(Serialize)]
struct LaserScan<'a> {
    timestamp: FoxgloveTime,
    frame_id: &'a str,
    pose: FoxglovePose,
    start_angle: f64,
    end_angle: f64,
    ranges: Vec<f64>,
    intensities: [f64; 0],
}

fn foxglove_time(at: Stamp) -> FoxgloveTime {
    FoxgloveTime {
        sec: at.as_secs(),
        nsec: at.subsec_nanos(),
    }
}

fn foxglove_pose(pose: &Pose2D) -> FoxglovePose {
    let half = pose.theta_rad / 2.0;
    FoxglovePose {
        position: Vector3 {
            x: pose.x_m,
            y: pose.y_m,
            z: 0.0,
        },
        orientation: Quaternion {
            x: 0.0,
            y: 0.0,
            z: half.sin(),
            w: half.cos(),
        },
    }
}

fn pose_json(pose: &Pose2D) -> Value {
    serde_json::to_value(foxglove_pose(pose)).unwrap_or_default()
}

fn pose_in_frame<'a>(at: Stamp, frame: &'a str, pose: &Pose2D) -> PoseInFrame<'a> {
    PoseInFrame {
        timestamp: foxglove_time(at),
        frame_id: frame,
        pose: foxglove_pose(pose),
    }
}

fn frame_transform(at: Stamp, parent: &str, child: &str, pose: &Pose2D) -> Value {
    let half = pose.theta_rad / 2.0;
    json!({
        "timestamp": timestamp(at),
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": { "x": pose.x_m, "y": pose.y_m, "z": 0.0 },
        "rotation": { "x": 0.0, "y": 0.0, "z": half.sin(), "w": half.cos() },
    })
}

fn log_message(at: Stamp, text: &str) -> Value {
    // Level 2: INFO.
    json!({
        "timestamp": timestamp(at),
        "level": 2,
        "message": text,
        "name": "planner",
        "file": "",
        "line": 0,
    })
}

/// The JSON Schema of each schema name in [`TOPICS`].
#[must_use]
pub fn schema_definition(name: &str) -> Value {
    let number = json!({ "type": "number" });
    let integer = json!({ "type": "integer" });
    let string = json!({ "type": "string" });
    let boolean = json!({ "type": "boolean" });
    let stamp = json!({
        "type": "object",
        "description": "run time since start",
        "properties": { "secs": integer, "nanos": integer },
    });
    let time = json!({
        "type": "object", "title": "time",
        "properties": { "sec": integer, "nsec": integer },
    });
    let vector3 = json!({
        "type": "object",
        "properties": { "x": number, "y": number, "z": number },
    });
    let quaternion = json!({
        "type": "object",
        "properties": { "x": number, "y": number, "z": number, "w": number },
    });
    let pose = json!({
        "type": "object",
        "properties": { "position": vector3, "orientation": quaternion },
    });
    let pose2d = json!({
        "type": "object",
        "properties": { "x_m": number, "y_m": number, "theta_rad": number },
    });
    let velocity = json!({
        "type": "object",
        "properties": { "translate_m_per_s": number, "rotate_rad_per_s": number },
    });
    let link = json!({
        "type": "object",
        "properties": {
            "connected": boolean, "stale": boolean, "frames_ok": integer,
            "frames_bad_checksum": integer, "frames_truncated": integer,
            "garbage_bytes": integer, "implausible_jumps": integer, "reconnects": integer,
        },
    });
    let base64 = json!({ "type": "string", "contentEncoding": "base64" });
    let object = |title: &str, properties: Value| {
        json!({
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": title,
            "type": "object",
            "properties": properties,
        })
    };
    match name {
        "mage.RunInfo" => object(
            name,
            json!({
                "source": string, "world": string, "start": { "type": "array", "items": number },
                "seed": integer, "duration_s": number, "mission": string, "periods": string,
                "localize": string, "realtime": boolean, "grid": { "type": "object" },
                "mage_version": string,
            }),
        ),
        "mage.RangeReadings" => object(
            name,
            json!({ "readings": { "type": "array", "items": {
                "type": "object",
                "properties": { "index": integer, "range_m": { "type": ["number", "null"] }, "stamp": stamp },
            } } }),
        ),
        "mage.BumperReadings" => object(
            name,
            json!({ "readings": { "type": "array", "items": {
                "type": "object",
                "properties": { "index": integer, "pressed": boolean, "stamp": stamp },
            } } }),
        ),
        "mage.RangeReading" => object(
            name,
            json!({ "index": integer, "range_m": { "type": ["number", "null"] }, "stamp": stamp }),
        ),
        "mage.BumperReading" => object(
            name,
            json!({ "index": integer, "pressed": boolean, "stamp": stamp }),
        ),
        "mage.Odometry" => object(
            name,
            json!({
                "pose_in_odom": pose2d, "velocity": velocity,
                "distance_travelled_m": number, "stamp": stamp,
            }),
        ),
        "mage.Battery" => object(name, json!({ "voltage_v": number, "stamp": stamp })),
        "mage.HeadState" => object(
            name,
            json!({
                "pan_rad": number, "tilt_rad": number, "zoom_ratio": number,
                "horizontal_fov_rad": number, "vertical_fov_rad": number,
                "moving": boolean, "stamp": stamp,
            }),
        ),
        "mage.Links" => object(name, json!({ "base": link, "head": link })),
        "mage.GroundTruth" => object(
            name,
            json!({
                "pose": pose2d, "velocity": velocity, "distance_m": number,
                "contacts": integer, "in_contact": boolean, "stamp": stamp,
            }),
        ),
        "mage.TruthSample" => object(name, json!({ "sim_seconds": number, "truth": pose2d })),
        "mage.MotionCommand" => object(
            name,
            json!({ "translate_m_per_s": number, "rotate_rad_per_s": number, "issued_at": stamp }),
        ),
        "mage.MotorBias" => object(
            name,
            json!({ "translate_m_per_s": number, "rotate_rad_per_s": number, "produced_at": stamp }),
        ),
        "mage.PeriodTable" => object(
            name,
            json!({ "periods_ms": { "type": "object", "additionalProperties": integer } }),
        ),
        "mage.PlannerMode" => object(
            name,
            json!({ "phase_number": { "type": ["integer", "null"] }, "mode": string, "since": stamp }),
        ),
        "mage.TopoMap" => object(
            name,
            json!({
                "nodes": { "type": "array", "items": { "type": "array", "items": number } },
                "edges": { "type": "array", "items": { "type": "array" } },
                "route": { "type": "array", "items": { "type": "array", "items": number } },
            }),
        ),
        "mage.Sighting" => object(
            name,
            json!({
                "frame_stamp": stamp, "pixel_count": integer,
                "centroid_px": { "type": "array", "items": number },
                "range_m": number, "bearing_rad": number, "estimate": pose2d,
                "perceived_m": { "type": "array", "items": number },
                "matched_ring": { "type": ["integer", "null"] },
                "match_distance_m": { "type": ["number", "null"] },
            }),
        ),
        "mage.Correction" => object(
            name,
            json!({
                "stamp": stamp, "ring": integer, "ring_use": integer,
                "old_estimate": pose2d, "new_estimate": pose2d, "ring_distance_m": number,
                "position_gain": { "type": ["number", "null"] },
                "heading_gain": { "type": ["number", "null"] },
                "since_last_correction_s": { "type": ["number", "null"] },
            }),
        ),
        "mage.KnownRings" => object(
            name,
            json!({ "rings_m": { "type": "array", "items": { "type": "array", "items": number } } }),
        ),
        "foxglove.PoseInFrame" => object(
            name,
            json!({ "timestamp": time, "frame_id": string, "pose": pose }),
        ),
        "foxglove.FrameTransform" => object(
            name,
            json!({
                "timestamp": time, "parent_frame_id": string, "child_frame_id": string,
                "translation": vector3, "rotation": quaternion,
            }),
        ),
        "foxglove.LaserScan" => object(
            name,
            json!({
                "timestamp": time, "frame_id": string, "pose": pose,
                "start_angle": number, "end_angle": number,
                "ranges": { "type": "array", "items": number },
                "intensities": { "type": "array", "items": number },
            }),
        ),
        "foxglove.RawImage" => object(
            name,
            json!({
                "timestamp": time, "frame_id": string, "width": integer, "height": integer,
                "encoding": string, "step": integer, "data": base64,
            }),
        ),
        "foxglove.Grid" => object(
            name,
            json!({
                "timestamp": time, "frame_id": string, "pose": pose,
                "column_count": integer,
                "cell_size": { "type": "object", "properties": { "x": number, "y": number } },
                "row_stride": integer, "cell_stride": integer,
                "fields": { "type": "array", "items": {
                    "type": "object",
                    "properties": { "name": string, "offset": integer, "type": integer },
                } },
                "data": base64,
            }),
        ),
        "foxglove.Log" => object(
            name,
            json!({
                "timestamp": time, "level": integer, "message": string, "name": string,
                "file": string, "line": integer,
            }),
        ),
        _ => object(name, json!({})),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_payload_goes_in_front_of_the_rest_of_its_object() {
        use base64::Engine as _;
        let pixels: Vec<u8> = (0..2 * 3 * 3).map(|i| (i * 37 + 11) as u8).collect();
        let image = image::RgbImage::from_raw(2, 3, pixels.clone()).expect("2×3 rgb");
        let payload = Payload::Image(std::sync::Arc::new(image));
        let mut out = Vec::new();
        payload.write_object(br#"{"width":2,"height":3}"#, &mut out);
        let message: Value = serde_json::from_slice(&out).expect("JSON");
        assert_eq!(message["width"], 2);
        assert_eq!(message["height"], 3);
        let data = base64::engine::general_purpose::STANDARD
            .decode(message["data"].as_str().expect("a string"))
            .expect("base64");
        assert_eq!(data, pixels);
        // An object with no other field.
        payload.write_object(b"{}", &mut out);
        let alone: Value = serde_json::from_slice(&out).expect("JSON");
        assert_eq!(alone.as_object().map(serde_json::Map::len), Some(1));
    }

    #[test]
    fn every_topic_has_a_schema_with_its_name() {
        for (_, schema) in TOPICS {
            assert_eq!(schema_definition(schema)["title"], *schema);
            assert!(schema_definition(schema)["properties"].is_object());
        }
    }
}
