//! `mage replay FILE.mcap`: a recording fed back through the middle and top layers.
//!
//! No simulator and no driver: the recording's player is the run's base, publishing the
//! recorded readings (and the head's states, the camera's frames and the dispenser's
//! reports) into the state vector at the instants they were recorded, under paused time,
//! and the same wiring as `mage sim` and `mage robot` ([`crate::run`]) runs over it, with
//! the schemas the recorded run had. Its head and dispenser only listen: what the real
//! ones did is in the recording, so the replay lays the recorded rings at the recorded
//! moments whatever its own settings, and believes them where the recorded run did (its
//! last `/landmark/known`), so that localizations compared on one recording correct
//! against one ring map. Within one instant the recorded readings go out
//! in one publish, as the driver's did, and the scheduler (which yields once before a
//! due run) sees them, as it saw the driver's. The measuring side samples the estimate
//! every second against the recorded truth; the original run's own samples of the
//! truth tell whether it read the state before or after that instant's publish, so the
//! replay reads it the same way. A simulator recording replayed with its own settings
//! gives the same map, topological map and pose errors as the run that made it.

use crate::record::{KnownRings, Links, Readings, RunInfo, TruthSample, topics};
use crate::run::{
    BaseSource, CameraSource, Capabilities, DispenserSource, HeadSource, Measure, Measuring,
    RecordPlan, RunError, RunResult, RunSettings, RunSources, SAMPLE_PERIOD,
};
use crate::{Localize, TrajectorySample, VizTarget, WorldChoice};
use foxglove::Decode as _;
use mage_planner::{Mission, MissionError};
use mage_robot::{
    BaseLink, Battery, BumperReading, CameraFrame, DispenserLink, DispenserReport, HeadDriver,
    HeadLink, HeadState, Odometry, Pose2D, RangeReading, RingDispenser, RobotProfile, RobotState,
    Stamp,
};
use mage_schema::MiddleSymbols;
use mage_sim::GroundTruth;
use std::io::Read;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

/// What `mage replay` takes.
#[derive(Debug, Clone, Default)]
pub struct ReplayOptions {
    pub path: PathBuf,
    /// Another localization than the recording's.
    pub localize: Option<Localize>,
    /// Other period overrides than the recording's.
    pub periods: Option<String>,
    /// Another mission than the recording's.
    pub mission: Option<String>,
    pub viz: VizTarget,
    /// Record the replay to this MCAP file.
    pub mcap: Option<PathBuf>,
    /// How that file records the camera.
    pub mcap_camera: crate::record::CameraRecording,
    /// Ctrl-C and SIGTERM end the replay early (the command line's).
    pub stop_on_signal: bool,
    /// Maps of an earlier run to start from (`--map-in`).
    pub map_in: Option<PathBuf>,
    /// Another sonar model than the recording's.
    pub grid_model: Option<crate::args::GridModel>,
    /// The operator's ways in (the control socket, the console).
    pub operator: crate::control::OperatorOptions,
}

/// What a replay produced.
#[derive(Debug)]
pub struct ReplayResult {
    /// What the run produced, as any run's.
    pub result: RunResult,
    /// The file ended early (a run that was killed): replayed up to where it ends.
    pub truncated: bool,
    pub info: RunInfo,
}

/// Why a recording cannot be replayed.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error("{path}: {reason}")]
    Read { path: PathBuf, reason: String },
    #[error("{path}: not an MCAP file")]
    NotMcap { path: PathBuf },
    #[error("{path}: not a mage recording: no {topic} channel")]
    Missing { path: PathBuf, topic: &'static str },
    #[error("{path}: a {topic} message does not decode: {reason}")]
    Decode {
        path: PathBuf,
        topic: String,
        reason: String,
    },
    #[error("--localize {wanted}: {reason}")]
    Localize { wanted: String, reason: String },
    #[error("--mission: {0}")]
    Mission(#[from] MissionError),
    #[error(transparent)]
    World(#[from] mage_sim::WorldError),
    #[error(transparent)]
    Run(#[from] RunError),
    #[error("cannot start the runtime: {0}")]
    Runtime(#[source] std::io::Error),
}

impl ReplayError {
    /// True for errors caused by the user's input (exit code 2).
    #[must_use]
    pub fn is_bad_input(&self) -> bool {
        match self {
            Self::Read { .. }
            | Self::NotMcap { .. }
            | Self::Missing { .. }
            | Self::Decode { .. }
            | Self::Localize { .. }
            | Self::Mission(_)
            | Self::World(_) => true,
            Self::Run(error) => error.is_bad_input(),
            Self::Runtime(_) => false,
        }
    }
}

/// One reading or fact to publish.
#[derive(Debug, Clone)]
enum Update {
    Sonar(RangeReading),
    Ir(RangeReading),
    Bumper(BumperReading),
    Odometry(Odometry),
    Battery(Battery),
    Head(HeadState),
    Camera(CameraFrame),
    Links(Box<Links>),
    Dispenser(DispenserReport),
    Truth(GroundTruth),
}

/// Everything published at one instant.
#[derive(Debug, Clone)]
struct Moment {
    at: Stamp,
    updates: Vec<Update>,
}

/// A recording, read through once: what a replay needs to know before it starts. The
/// readings themselves are read again as the replay goes (`Recording::moments`), so
/// that a replay holds one chunk of the file at a time, not the file.
#[derive(Debug)]
pub struct Recording {
    pub info: RunInfo,
    samples: Vec<TruthSample>,
    /// The last instant the file holds.
    pub last_at: Stamp,
    pub truncated: bool,
    pub message_count: usize,
    /// What the recorded channels show the sources could do (for recordings that do not
    /// say).
    seen: Capabilities,
    has_truth: bool,
    /// An odometry reading came before any truth (no `--localize truth` for it).
    odometry_before_truth: bool,
    /// Where the recorded run believed each ring it laid lay (its last `/landmark/known`).
    believed_rings_m: Vec<(f64, f64)>,
    /// What the recorded run's operator did (`/operator/*`), given again at its instants.
    operator: crate::control::OperatorScript,
    /// The file, for [`Self::moments`]; none for a recording decoded from bytes.
    path: Option<PathBuf>,
}

/// What a reading's message decodes to: the updates it publishes.
fn updates_of(
    topic: &str,
    data: &[u8],
    camera_head: &mut Option<HeadState>,
) -> Result<Vec<Update>, String> {
    fn parse<T: serde::de::DeserializeOwned>(data: &[u8]) -> Result<T, String> {
        serde_json::from_slice(data).map_err(|error| error.to_string())
    }
    Ok(match topic {
        topics::SONAR => vec![Update::Sonar(parse(data)?)],
        topics::IR => {
            let ir: Readings<RangeReading> = parse(data)?;
            ir.readings.into_iter().map(Update::Ir).collect()
        }
        topics::BUMPER => {
            let bumpers: Readings<BumperReading> = parse(data)?;
            bumpers.readings.into_iter().map(Update::Bumper).collect()
        }
        topics::ODOMETRY => vec![Update::Odometry(parse(data)?)],
        topics::BATTERY => vec![Update::Battery(parse(data)?)],
        topics::HEAD => vec![Update::Head(parse(data)?)],
        topics::LINK => vec![Update::Links(parse(data)?)],
        topics::DISPENSER => vec![Update::Dispenser(parse(data)?)],
        topics::TRUTH => vec![Update::Truth(parse(data)?)],
        topics::CAMERA_HEAD => {
            *camera_head = Some(parse(data)?);
            Vec::new()
        }
        topics::CAMERA_IMAGE => {
            let image =
                foxglove::messages::RawImage::decode(data).map_err(|error| error.to_string())?;
            let head = camera_head
                .take()
                .ok_or_else(|| "no /camera/head before it".to_owned())?;
            if image.encoding != "rgb8" || image.step != image.width * 3 {
                return Err(format!(
                    "{} with step {}, not rgb8",
                    image.encoding, image.step
                ));
            }
            let image = image::RgbImage::from_raw(image.width, image.height, image.data.into())
                .ok_or_else(|| "data does not fill the image".to_owned())?;
            vec![Update::Camera(CameraFrame {
                image: Arc::new(image),
                head,
                stamp: head.stamp,
            })]
        }
        topics::CAMERA_COMPRESSED => {
            let compressed = foxglove::messages::CompressedImage::decode(data)
                .map_err(|error| error.to_string())?;
            let format = match compressed.format.as_str() {
                "png" => image::ImageFormat::Png,
                "jpeg" => image::ImageFormat::Jpeg,
                other => return Err(format!("format {other:?}, not png or jpeg")),
            };
            let image = image::load_from_memory_with_format(&compressed.data, format)
                .map_err(|error| error.to_string())?
                .to_rgb8();
            let head = camera_head
                .take()
                .ok_or_else(|| "no /camera/head before it".to_owned())?;
            vec![Update::Camera(CameraFrame {
                image: Arc::new(image),
                head,
                stamp: head.stamp,
            })]
        }
        _ => Vec::new(),
    })
}

impl Recording {
    /// Reads `path` through once, checking every message.
    ///
    /// # Errors
    /// A file that cannot be read, is not MCAP, or is not a mage recording.
    pub fn read(path: &std::path::Path) -> Result<Self, ReplayError> {
        let read_error = |error: std::io::Error| ReplayError::Read {
            path: path.to_owned(),
            reason: error.to_string(),
        };
        let file = std::fs::File::open(path).map_err(read_error)?;
        let length = file.metadata().map_err(read_error)?.len();
        let mut reader = std::io::BufReader::new(file);
        let mut magic = [0u8; 8];
        let starts =
            std::io::Read::read_exact(&mut reader, &mut magic).is_ok() && magic == *mcap::MAGIC;
        if !starts {
            return Err(ReplayError::NotMcap {
                path: path.to_owned(),
            });
        }
        let ends = ends_with_footer(path, length).map_err(read_error)?;
        let mut recording = Self::scan(path, magic.as_slice().chain(reader), !ends)?;
        recording.path = Some(path.to_owned());
        Ok(recording)
    }

    /// Decodes the bytes of a recording; `path` names it in errors.
    ///
    /// # Errors
    /// The bytes are not MCAP, or not a mage recording (see [`ReplayError::is_bad_input`]).
    pub fn decode(path: &std::path::Path, bytes: &[u8]) -> Result<Self, ReplayError> {
        if !bytes.starts_with(mcap::MAGIC) {
            return Err(ReplayError::NotMcap {
                path: path.to_owned(),
            });
        }
        let truncated = !bytes.ends_with(mcap::MAGIC) || mcap::read::footer(bytes).is_err();
        Self::scan(path, bytes, truncated)
    }

    fn scan(
        path: &std::path::Path,
        file: impl Read,
        mut truncated: bool,
    ) -> Result<Self, ReplayError> {
        let decode_error = |topic: &str, reason: String| ReplayError::Decode {
            path: path.to_owned(),
            topic: topic.to_owned(),
            reason,
        };
        let mut info: Option<RunInfo> = None;
        let mut samples = Vec::new();
        let mut believed_rings_m = Vec::new();
        let mut operator = Vec::new();
        let mut camera_head: Option<HeadState> = None;
        let mut seen = Capabilities::default();
        let (mut seen_sonar, mut seen_truth, mut seen_odometry) = (false, false, false);
        let mut odometry_before_truth = false;
        let mut message_count = 0;
        let mut last_at = Duration::ZERO;
        for message in mcap_messages(file) {
            let message = match message {
                Ok(message) => message,
                Err(error) => {
                    tracing::debug!(%error, "the recording ends early");
                    truncated = true;
                    break;
                }
            };
            message_count += 1;
            let topic = message.channel.topic.as_str();
            let at = info
                .as_ref()
                .map_or(Duration::from_nanos(message.log_time), |info| {
                    info.run_time(message.log_time)
                });
            match topic {
                topics::RUN => {
                    info = Some(
                        parse_json(&message.data).map_err(|reason| decode_error(topic, reason))?,
                    );
                    continue;
                }
                topics::SAMPLE => {
                    samples.push(
                        parse_json(&message.data).map_err(|reason| decode_error(topic, reason))?,
                    );
                    continue;
                }
                topics::OPERATOR_COMMAND | topics::OPERATOR_TELEOP => {
                    let input = if topic == topics::OPERATOR_COMMAND {
                        let record: crate::record::OperatorCommandRecord =
                            parse_json(&message.data)
                                .map_err(|reason| decode_error(topic, reason))?;
                        crate::control::OperatorInput::Command(record.line)
                    } else {
                        crate::control::OperatorInput::Teleop(
                            parse_json(&message.data)
                                .map_err(|reason| decode_error(topic, reason))?,
                        )
                    };
                    operator.push((at, input));
                    continue;
                }
                topics::KNOWN_RINGS => {
                    let known: KnownRings =
                        parse_json(&message.data).map_err(|reason| decode_error(topic, reason))?;
                    believed_rings_m = known.rings_m;
                }
                topics::SONAR => seen_sonar = true,
                topics::ODOMETRY => {
                    seen_odometry = true;
                    odometry_before_truth |= !seen_truth;
                }
                topics::TRUTH => seen_truth = true,
                topics::HEAD => seen.head = true,
                topics::DISPENSER => seen.dispenser = true,
                topics::CAMERA_IMAGE | topics::CAMERA_COMPRESSED => seen.frames = true,
                _ => {}
            }
            updates_of(topic, &message.data, &mut camera_head)
                .map_err(|reason| decode_error(topic, reason))?;
            last_at = last_at.max(at);
        }
        let missing = |topic| ReplayError::Missing {
            path: path.to_owned(),
            topic,
        };
        let info = info.ok_or_else(|| missing(topics::RUN))?;
        if !seen_sonar {
            return Err(missing(topics::SONAR));
        }
        if !seen_odometry {
            return Err(missing(topics::ODOMETRY));
        }
        Ok(Self {
            info,
            samples,
            last_at,
            truncated,
            message_count,
            seen,
            has_truth: seen_truth,
            odometry_before_truth,
            believed_rings_m,
            operator,
            path: None,
        })
    }

    /// The recorded readings, instant by instant, read from the file as they are taken;
    /// with `truth_for_odometry`, the odometry becomes the true pose relative to the start
    /// (see [`run_replay`]).
    ///
    /// # Errors
    /// The file cannot be opened again, or the recording was decoded from bytes.
    fn moments(&self, truth_for_odometry: bool) -> Result<Moments, ReplayError> {
        let path = self.path.clone().unwrap_or_default();
        let file = std::fs::File::open(&path).map_err(|error| ReplayError::Read {
            path: path.clone(),
            reason: error.to_string(),
        })?;
        let [x_m, y_m, theta_rad] = self.info.start;
        Ok(Moments {
            messages: Box::new(mcap_messages(std::io::BufReader::new(file))),
            info: self.info.clone(),
            camera_head: None,
            pending: None,
            start: truth_for_odometry.then(|| Pose2D::new(x_m, y_m, theta_rad)),
            truth: None,
        })
    }

    /// What the recorded run's sources could do: as it recorded them, or as its channels
    /// show.
    #[must_use]
    pub fn capabilities(&self) -> Capabilities {
        self.info.capabilities.unwrap_or(self.seen)
    }

    /// The recording has the simulator's truth.
    #[must_use]
    pub fn has_truth(&self) -> bool {
        self.has_truth
    }

    /// The recording's localization (`off` if it names none this build knows).
    #[must_use]
    pub fn localize(&self) -> Localize {
        Localize::parse(&self.info.localize).unwrap_or(Localize::Off)
    }
}

fn parse_json<T: serde::de::DeserializeOwned>(data: &[u8]) -> Result<T, String> {
    serde_json::from_slice(data).map_err(|error| error.to_string())
}

/// Whether the file of `length` bytes at `path` ends with an MCAP footer and magic: the
/// last 37 bytes, a footer record (opcode 0x02, length 20) before the magic.
fn ends_with_footer(path: &std::path::Path, length: u64) -> std::io::Result<bool> {
    use std::io::{Seek, SeekFrom};
    const TAIL: u64 = 37;
    if length < TAIL + 8 {
        return Ok(false);
    }
    let mut file = std::fs::File::open(path)?;
    file.seek(SeekFrom::Start(length - TAIL))?;
    let mut tail = Vec::new();
    file.read_to_end(&mut tail)?;
    let footer_opcode = tail.first() == Some(&0x02);
    let footer_length = tail.get(1..9) == Some(&20u64.to_le_bytes()[..]);
    Ok(footer_opcode && footer_length && tail.ends_with(mcap::MAGIC))
}

/// The recorded readings, one instant at a time (see [`Recording::moments`]). Messages
/// are in log-time order in the file, as the recorder writes them.
struct Moments {
    messages: Box<dyn Iterator<Item = Result<mcap::Message<'static>, mcap::McapError>> + Send>,
    info: RunInfo,
    camera_head: Option<HeadState>,
    pending: Option<Moment>,
    /// The start pose, when the odometry is replaced by the truth.
    start: Option<Pose2D>,
    truth: Option<GroundTruth>,
}

impl Moments {
    /// `--localize truth` on a recording made without it: the odometry becomes the true
    /// pose relative to the start, as the simulator's perfect odometry is.
    fn finished(&mut self, mut moment: Moment) -> Moment {
        let Some(start) = self.start else {
            return moment;
        };
        if let Some(now) = moment.updates.iter().rev().find_map(|update| match update {
            Update::Truth(truth) => Some(*truth),
            _ => None,
        }) {
            self.truth = Some(now);
        }
        if let Some(truth) = self.truth {
            for update in &mut moment.updates {
                if let Update::Odometry(odometry) = update {
                    odometry.pose_in_odom = start.relative(&truth.pose);
                }
            }
        }
        moment
    }
}

impl Iterator for Moments {
    type Item = Moment;

    fn next(&mut self) -> Option<Moment> {
        loop {
            let Some(Ok(message)) = self.messages.next() else {
                let last = self.pending.take()?;
                return Some(self.finished(last));
            };
            let topic = message.channel.topic.as_str();
            let updates = match updates_of(topic, &message.data, &mut self.camera_head) {
                Ok(updates) => updates,
                Err(reason) => {
                    // Checked as the recording was first read: the file changed since.
                    tracing::warn!("{topic}: {reason}; the replay ends here");
                    let last = self.pending.take()?;
                    return Some(self.finished(last));
                }
            };
            if updates.is_empty() {
                continue;
            }
            let at = self.info.run_time(message.log_time);
            match &mut self.pending {
                Some(moment) if at <= moment.at => moment.updates.extend(updates),
                pending => {
                    let done = pending.replace(Moment { at, updates });
                    if let Some(done) = done {
                        return Some(self.finished(done));
                    }
                }
            }
        }
    }
}

/// The largest record replay reads, compressed or not: far above any message mage writes
/// (a camera frame is 58 kB, a 30 m grid 360 kB, a chunk 1 MiB), and a bound the mcap
/// crate's message stream lacks: it trusted a record's length field, and a garbled one
/// overflowed its arithmetic (found by the `mcap_replay` fuzz target).
const RECORD_LENGTH_LIMIT: usize = 1 << 30;

/// The most read from the file in one go.
const READ_BYTES: usize = 1 << 20;

/// The messages of an MCAP stream in file order, up to its data end or its first error;
/// `mcap::MessageStream`, but from a reader and with [`RECORD_LENGTH_LIMIT`].
fn mcap_messages(
    mut file: impl Read,
) -> impl Iterator<Item = Result<mcap::Message<'static>, mcap::McapError>> {
    let mut reader = mcap::sans_io::MessageReader::new_with_options(
        mcap::sans_io::LinearReaderOptions::default()
            .with_skip_end_magic(true)
            .with_record_length_limit(RECORD_LENGTH_LIMIT),
    );
    std::iter::from_fn(move || {
        loop {
            match reader.next_event()? {
                Ok(mcap::sans_io::MessageReadEvent::ReadRequest(wanted)) => {
                    let buffer = reader.insert(wanted.min(READ_BYTES));
                    let count = match file.read(buffer) {
                        Ok(count) => count,
                        Err(error) => return Some(Err(error.into())),
                    };
                    reader.notify_read(count);
                }
                Ok(mcap::sans_io::MessageReadEvent::Message(message)) => {
                    return Some(Ok(message));
                }
                Err(error) => return Some(Err(error)),
            }
        }
    })
}

/// Replays `options.path` and summarises it as `mage sim` would.
///
/// # Errors
/// A file that is not a mage recording (see [`ReplayError::is_bad_input`]), bad
/// overrides, or a failure of the layers.
pub fn run_replay(options: &ReplayOptions) -> Result<ReplayResult, ReplayError> {
    let recording = Recording::read(&options.path)?;
    if recording.truncated {
        tracing::warn!(
            "{}: the file ends early (the run was killed?); replaying up to {:.1} s",
            options.path.display(),
            recording.last_at.as_secs_f64()
        );
    }
    let recorded = recording.localize();
    let localize = options.localize.unwrap_or(recorded);
    if recorded == Localize::Truth && localize != Localize::Truth {
        return Err(ReplayError::Localize {
            wanted: localize.to_string(),
            reason: "this recording's odometry is the simulator's truth; the raw odometry was never recorded".to_owned(),
        });
    }
    let truth_for_odometry = recorded != Localize::Truth && localize == Localize::Truth;
    if truth_for_odometry && recording.odometry_before_truth {
        return Err(ReplayError::Localize {
            wanted: "truth".to_owned(),
            reason: format!(
                "the recording has no {} before its first odometry",
                topics::TRUTH
            ),
        });
    }
    let moments = recording.moments(truth_for_odometry)?;
    let mission_spec = options
        .mission
        .clone()
        .unwrap_or_else(|| recording.info.mission.clone());
    let [x_m, y_m, theta_rad] = recording.info.start;
    let start = Pose2D::new(x_m, y_m, theta_rad);
    let grid = options.grid_model.map_or(recording.info.grid, |model| {
        model.apply(recording.info.grid)
    });
    let (mission_spec, prior) =
        crate::prior::prepare(options.map_in.as_deref(), &mission_spec, &grid, &start)
            .map_err(RunError::from)?;
    let mission = Mission::parse(&mission_spec)?;
    let periods = options
        .periods
        .clone()
        .or_else(|| recording.info.periods.clone());
    let floor = match &recording.info.world {
        Some(label) => Some(Arc::new(WorldChoice::parse(label).load()?)),
        None => None,
    };
    let recorded_end = recording
        .info
        .duration_s
        .map_or(recording.last_at, Duration::from_secs_f64);
    // A run cut short (killed, or Ctrl-C) is replayed up to where its file ends; and
    // past the operator's last command (a `stop` ends the run at the instant it is taken:
    // the replay must take it before its readings run out at that same instant).
    let operator_end = recording
        .operator
        .last()
        .map_or(Duration::ZERO, |(at, _)| *at + Duration::from_millis(1));
    let duration = recorded_end.min(recording.last_at).max(operator_end);
    let profile = recording
        .info
        .profile
        .clone()
        .unwrap_or_else(RobotProfile::magellan_pro);
    let capabilities = recording.capabilities();
    let has_truth = recording.has_truth();
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .start_paused(true)
        .build()
        .map_err(ReplayError::Runtime)?;
    let info = recording.info.clone();
    let truncated = recording.truncated;
    let mut result = runtime.block_on(async {
        let (truth_tx, truth_rx) = watch::channel(GroundTruth {
            pose: start,
            ..GroundTruth::default()
        });
        let (samples_tx, samples_rx) = tokio::sync::oneshot::channel();
        let recorded_samples = recording.samples;
        let believed_rings_m = recording.believed_rings_m;
        let operator_script = recording.operator;
        let player = BaseSource::with_symbols("the recording", move |link, symbols| {
            Box::pin(async move {
                let trajectory = play(
                    moments,
                    recorded_samples,
                    &link,
                    &truth_tx,
                    has_truth,
                    &symbols,
                    duration,
                )
                .await;
                let _ = samples_tx.send(trajectory);
                Ok(())
            })
        });
        let sources = RunSources {
            profile: profile.clone(),
            base: player,
            // What the head saw and did, and what the dispenser laid, are in the
            // recording: the replay's head and dispenser only take the layers' requests.
            head: capabilities
                .head
                .then(|| HeadSource::driver(Listening, capabilities.frames)),
            camera: (capabilities.frames && !capabilities.head)
                .then(|| CameraSource::new(|link| Box::pin(listen(link.shutdown)))),
            dispenser: capabilities
                .dispenser
                .then(|| DispenserSource::replaying(Listening, believed_rings_m)),
            measuring: has_truth.then(|| Measuring {
                truth: truth_rx,
                rings: None,
            }),
            operator_script: Some(operator_script),
        };
        let record = options.mcap.as_ref().map(|path| RecordPlan {
            path: path.clone(),
            camera: options.mcap_camera,
            info: crate::record::RunInfo {
                source: "replay".to_owned(),
                localize: localize.to_string(),
                mission: mission_spec.clone(),
                periods: periods.clone(),
                grid,
                profile: Some(profile.clone()),
                capabilities: Some(capabilities),
                version: env!("CARGO_PKG_VERSION").to_owned(),
                ..info.clone()
            },
        });
        let settings = RunSettings {
            source: "replay",
            label: info.world.clone().unwrap_or_else(|| "robot".to_owned()),
            seed: info.seed,
            mission,
            periods,
            localize,
            reactive: mage_reactive::ReactiveParameters::default(),
            grid,
            start_in_map: start,
            realtime: false,
            measure: Measure::ByBase(samples_rx),
            stop: options.stop_on_signal.then(crate::run::stop_on_signal),
            record,
            viz: options.viz.clone(),
            floor: floor.clone(),
            prior: prior.clone(),
            operator: options.operator.clone(),
        };
        crate::run::run(sources, settings).await
    })?;
    // The replay's clock ran to the end of the recording's; its length is the recorded one.
    result.summary.sim_seconds = duration.as_secs_f64();
    result.summary.real_time_factor = if result.summary.wall_seconds > 0.0 {
        result.summary.sim_seconds / result.summary.wall_seconds
    } else {
        f64::INFINITY
    };
    Ok(ReplayResult {
        result,
        truncated,
        info,
    })
}

/// The replay's head and dispenser: they take what the layers ask and do nothing, for
/// what the real ones did is in the recording.
#[derive(Debug)]
struct Listening;

impl HeadDriver for Listening {
    async fn run(self, link: HeadLink) -> Result<(), mage_robot::DriverError> {
        listen(link.shutdown).await
    }
}

impl RingDispenser for Listening {
    async fn run(self, mut link: DispenserLink) -> Result<(), mage_robot::DriverError> {
        while link.next_request().await.is_some() {}
        Ok(())
    }
}

async fn listen(shutdown: CancellationToken) -> Result<(), mage_robot::DriverError> {
    shutdown.cancelled().await;
    Ok(())
}

/// The replay driver and the measuring side in one task: it publishes each moment at its
/// instant and takes a sample every second, before or after that instant's publish as
/// the original run's measuring side did.
async fn play(
    moments: Moments,
    samples: Vec<TruthSample>,
    link: &BaseLink,
    truth: &watch::Sender<GroundTruth>,
    has_truth: bool,
    symbols: &watch::Receiver<MiddleSymbols>,
    duration: Duration,
) -> Vec<TrajectorySample> {
    let (state, clock) = (&link.state, link.clock);
    let mut trajectory = Vec::with_capacity(duration.as_secs() as usize + 1);
    let mut moments = moments.peekable();
    let mut recorded_samples = samples.into_iter().peekable();
    let mut next_sample = SAMPLE_PERIOD;
    loop {
        let next_moment = moments.peek().map(|moment| moment.at);
        let at = next_moment.map_or(next_sample, |moment| moment.min(next_sample));
        if at > duration {
            break;
        }
        tokio::select! {
            biased;
            () = link.shutdown.cancelled() => break,
            () = tokio::time::sleep_until(clock.instant_of(at)) => {}
        }
        let sampling = at == next_sample;
        let publishing = next_moment == Some(at);
        // The original sample: its truth is the truth before or after this publish.
        let original = if sampling {
            while recorded_samples
                .peek()
                .is_some_and(|sample| Duration::from_secs_f64(sample.sim_seconds) < at)
            {
                recorded_samples.next();
            }
            recorded_samples.next_if(|sample| Duration::from_secs_f64(sample.sim_seconds) == at)
        } else {
            None
        };
        let truth_before = *truth.borrow();
        let moment = if publishing { moments.next() } else { None };
        let truth_after = moment
            .as_ref()
            .and_then(|moment| {
                moment.updates.iter().rev().find_map(|update| match update {
                    Update::Truth(truth) => Some(*truth),
                    _ => None,
                })
            })
            .unwrap_or(truth_before);
        let sample_first = original.is_some_and(|sample| {
            sample.truth == truth_before.pose && sample.truth != truth_after.pose
        });
        let take_sample = |trajectory: &mut Vec<TrajectorySample>| {
            let estimate = crate::run::estimate_of(state.borrow().odometry, symbols);
            trajectory.push(TrajectorySample {
                sim_seconds: at.as_secs_f64(),
                truth: has_truth
                    .then(|| original.map_or(truth.borrow().pose, |sample| sample.truth)),
                estimate,
                covariance: symbols.borrow().pose_covariance,
            });
        };
        if sampling && sample_first {
            take_sample(&mut trajectory);
        }
        if let Some(moment) = moment {
            publish(state, truth, &moment);
        }
        if sampling && !sample_first {
            take_sample(&mut trajectory);
        }
        if sampling {
            if at >= duration {
                break;
            }
            next_sample += SAMPLE_PERIOD;
        }
    }
    trajectory
}

/// One instant's readings in one publish, as a driver sends them.
fn publish(state: &watch::Sender<RobotState>, truth: &watch::Sender<GroundTruth>, moment: &Moment) {
    let mut new_truth = None;
    state.send_modify(|state| {
        let mut published = false;
        for update in &moment.updates {
            match update {
                Update::Sonar(reading) => state.set_sonar(*reading),
                Update::Ir(reading) => state.set_ir(*reading),
                Update::Bumper(reading) => state.set_bumper(*reading),
                Update::Odometry(odometry) => {
                    state.odometry = Some(*odometry);
                    state.updated_at = state.updated_at.max(odometry.stamp);
                }
                Update::Battery(battery) => state.battery = Some(*battery),
                Update::Head(head) => state.head = Some(*head),
                Update::Camera(frame) => state.camera = Some(frame.clone()),
                Update::Dispenser(report) => state.dispenser = Some(*report),
                Update::Links(links) => {
                    let frames_ok = state.base_link.frames_ok;
                    state.base_link = links.base;
                    state.base_link.frames_ok = frames_ok;
                    state.head_link = links.head;
                    state.streams = links.streams;
                    state.brake_engaged = links.brake_engaged;
                }
                Update::Truth(truth) => {
                    new_truth = Some(*truth);
                    continue;
                }
            }
            published = true;
        }
        if published {
            state.base_link.frames_ok += 1;
        }
    });
    if let Some(new_truth) = new_truth {
        truth.send_replace(new_truth);
    }
}

/// `mage replay`'s flags.
#[derive(Debug, Clone, clap::Args)]
pub struct ReplayArgs {
    /// A recording made with `mage sim --mcap`, `mage robot --mcap` or `mage replay --mcap`.
    #[arg(value_name = "FILE.mcap")]
    pub file: PathBuf,
    /// `--localize`, `--periods` and `--mission` default to the recorded run's.
    #[command(flatten)]
    pub run: crate::args::RunArgs,
}

/// `mage replay`: exit code 2 for a file that cannot be replayed or a bad override.
///
/// # Errors
/// The exit code and the error to print.
pub fn main(args: &ReplayArgs) -> Result<(), (u8, anyhow::Error)> {
    if args.run.teleop.is_some() {
        return Err((
            2,
            anyhow::anyhow!(
                "--teleop: a replay drives as the recorded robot drove; teleop is for `mage sim --realtime` and `mage robot`"
            ),
        ));
    }
    let (dir, operator) = args.run.start().map_err(|error| (2, error))?;
    let options = ReplayOptions {
        path: args.file.clone(),
        localize: args.run.localize,
        periods: args.run.periods.clone(),
        mission: args.run.mission.clone(),
        viz: args.run.viz(),
        mcap: args.run.mcap.clone(),
        mcap_camera: args.run.mcap_camera,
        stop_on_signal: true,
        map_in: args.run.map_in.clone(),
        grid_model: args.run.grid_model,
        operator,
    };
    let replayed = run_replay(&options).map_err(|error| {
        args.run.abandon(&dir);
        let code = if error.is_bad_input() { 2 } else { 1 };
        (code, anyhow::anyhow!("{error}"))
    })?;
    if replayed.truncated {
        eprintln!(
            "warning: {} ends early; replayed its first {:.1} s",
            args.file.display(),
            replayed.result.summary.sim_seconds
        );
    }
    println!(
        "  (a {} recording made by mage {})",
        replayed.info.source, replayed.info.version
    );
    args.run
        .finish("replay", &dir, &replayed.result)
        .map_err(|error| (1, error))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_record_longer_than_anything_is_an_error_not_a_panic() {
        // What the fuzz target found: the magic, then a record whose length field is all
        // ones, which the mcap crate's own message stream overflowed on.
        let mut bytes = mcap::MAGIC.to_vec();
        bytes.push(0x0a);
        bytes.extend([0xff; 40]);
        let error = Recording::decode(std::path::Path::new("garbled.mcap"), &bytes)
            .expect_err("not a recording");
        assert!(error.is_bad_input(), "{error}");
        // The same inside a chunk stored uncompressed.
        let mut inner = vec![0x05];
        inner.extend(u64::MAX.to_le_bytes());
        let mut chunk = Vec::new();
        chunk.extend(0u64.to_le_bytes()); // start time
        chunk.extend(0u64.to_le_bytes()); // end time
        chunk.extend((inner.len() as u64).to_le_bytes()); // uncompressed size
        chunk.extend(0u32.to_le_bytes()); // uncompressed CRC: none
        chunk.extend(0u32.to_le_bytes()); // compression: "" (stored)
        chunk.extend((inner.len() as u64).to_le_bytes()); // compressed size
        chunk.extend(&inner);
        let mut bytes = mcap::MAGIC.to_vec();
        bytes.push(0x06);
        bytes.extend((chunk.len() as u64).to_le_bytes());
        bytes.extend(&chunk);
        let error = Recording::decode(std::path::Path::new("garbled.mcap"), &bytes)
            .expect_err("not a recording");
        assert!(error.is_bad_input(), "{error}");
    }

    #[test]
    fn a_file_that_is_not_mcap_is_refused() {
        let error = Recording::decode(std::path::Path::new("x.mcap"), b"hello world")
            .expect_err("not MCAP");
        assert!(matches!(error, ReplayError::NotMcap { .. }));
        assert!(error.is_bad_input());
    }

    #[test]
    fn an_mcap_file_without_the_run_channel_is_refused() {
        let mut bytes = Vec::new();
        {
            let mut writer = mcap::Writer::new(std::io::Cursor::new(&mut bytes)).expect("writer");
            writer.finish().expect("finish");
        }
        let error =
            Recording::decode(std::path::Path::new("x.mcap"), &bytes).expect_err("no channels");
        assert!(
            matches!(error, ReplayError::Missing { topic, .. } if topic == topics::RUN),
            "{error}"
        );
    }
}
