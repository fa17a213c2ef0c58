//! The Rerun view of a run, on two sides. On the run's thread, one task wakes at each
//! new state and each batch of landmark events (through [`crate::wakes`]) and gathers
//! what it read, as it read it, into batches ([`Draw`]); a thread of the view's own
//! (`rerun-view`) takes each batch and does everything else: the geometry of cones and
//! bumpers, the grid's conversion to ROS values, the trails, and every call into Rerun,
//! which serialises, and wakes Rerun's own threads at each call. The run's thread so pays
//! for its reads, not for the view. Everything on the timeline is logged from that one
//! thread, so the per-thread current time of the Rerun SDK is set and used there, with
//! nothing in between (the floor plan and the poses' styles are static, logged once as
//! the stream opens).
//!
//! Entity tree (in the `map` frame, z up, metres):
//! - `world/floorplan`: the simulator's floor plan, a `GridMap` (static);
//! - `world/robot/truth`, `world/robot/odometry`: the true and the odometry pose (the
//!   body as a point of its radius, the heading as an arrow `…/heading`), every
//!   [`POSE_LOG_PERIOD`], with their trails as line strips `…/trail/<k>`, one for each
//!   [`TRAIL_SEGMENT_POINTS`] points (a minute), so that each log carries only the
//!   newest stretch and an hour's recording grows with the hour, not its square;
//! - `world/robot/sonar/<k>`: each sonar cone as it fires (the cone's edges and its arc
//!   at the echo range, or at the maximum range, dimmed, for no echo), each at its firing
//!   time;
//! - `world/robot/bumpers`: the pressed bumper panels, when they change;
//! - `planner/mode`: the planner's mode as coloured lanes over time (`StateChange`), and
//!   `planner/log` a line at each change;
//! - `planner/periods/<schema>`: each schema's period as lanes ("1000 ms", "off");
//! - `robot/streams/<stream>`: each of the base's streams as lanes (fresh, late, silent,
//!   unknown), odometry, sonar, IR, bumpers and status;
//! - `plots/schema_runs/<schema>`: each schema's run count over time;
//! - `plots/pose_error`: the distance between the robot's estimate and the truth;
//! - `world/robot/estimate`: the middle layer's pose estimate (odometry corrected);
//! - `world/grid`: the evidence grid as the robot builds it, a `GridMap` with ROS values
//!   (0 free … 100 occupied, 255 unknown), every [`MAP_LOG_PERIOD`];
//! - `world/topo/nodes`, `world/topo/edges` (blocked edges red), `world/topo/base`: the
//!   topological map over the floor plan; `world/topo/path`: the goal's planned route;
//! - `world/rings/true` (where the rings lie), `world/rings/known` (where the robot
//!   believes it dropped them), `world/rings/sightings` (each sighting's perceived
//!   position: green accepted, red rejected);
//! - `world/corrections`: each correction as an arrow from the old estimate to the new;
//! - `camera/image` (every [`CAMERA_LOG_PERIOD`]) with `camera/image/blob`, the detected
//!   ring's centroid;
//! - `plots/heading_error`, `plots/correction_m`, `plots/schema_lateness/<schema>` (each
//!   schema's p99 lateness, ms).
//!
//! A default blueprint lays out the map in 3D beside the camera, the plots and the
//! planner's log, so a first look needs no arranging.
//!
//! The timeline is `sim_time`, in seconds of the run's clock. The values that come
//! often (cones, poses, plots) go in columns every [`COLUMN_SEND_PERIOD`] of wall time,
//! each at its own time on that timeline.

use crate::VizTarget;
use crate::batch_age::{BatchAge, HAND_OVER_ITEMS, HAND_OVER_PERIOD};
use crate::run::RunError;
use crate::stack::MapSnapshot;
use crate::wakes::{Wakes, Woke, fresh_readings};
use mage_planner::CurrentMode;
use mage_robot::{Pose2D, RobotProfile, RobotState, RunClock, Stamp};
use mage_schema::{MiddleSymbols, PeriodTable, SchedulerStats};
use mage_sim::{GroundTruth, World};
use std::time::Duration;
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

const TIMELINE: &str = "sim_time";
/// A trail gets a point this often: its newest stretch is re-logged whole, so not at
/// every tick.
const TRAIL_PERIOD: Duration = Duration::from_secs(1);
/// Points in each stretch of a trail before the next begins (a minute of them).
pub const TRAIL_SEGMENT_POINTS: usize = 60;
/// The robot's poses are drawn this often rather than at each of the base's 32 ticks a
/// second.
pub const POSE_LOG_PERIOD: Duration = Duration::from_millis(200);
/// What comes every tick or every second (sonar cones, poses, plotted values) is gathered
/// and sent this often, each value at its own time, as columns (`send_columns`) instead
/// of one log call each. Wall time, not run time: a viewer watching live sees each value
/// within this, and a run under paused time sends a few long columns. Every log call and
/// every column becomes a chunk of its own in Rerun: one call per value, or one column
/// per simulated second, cost a ten-minute run tens of thousands of chunks, more than
/// the rest of the view together.
pub const COLUMN_SEND_PERIOD: Duration = Duration::from_millis(250);
/// The gathered values are sent at the latest when there are this many.
const COLUMN_SEND_VALUES: usize = 4096;
/// The poses drawn, with their colours.
const POSES: [(&str, [u8; 3]); 3] = [
    ("world/robot/truth", [0, 160, 0]),
    ("world/robot/odometry", [200, 40, 40]),
    ("world/robot/estimate", [40, 90, 220]),
];
/// The grid and the graph are logged whole (a 30 m grid is 360 000 cells), so seldom:
/// at the pace the MCAP recording keeps them ([`crate::record::MAP_RECORD_PERIOD`]).
pub const MAP_LOG_PERIOD: Duration = crate::record::MAP_RECORD_PERIOD;
/// A camera frame is 57 kB at 160 × 120; the camera takes five a second, the view
/// shows one.
pub const CAMERA_LOG_PERIOD: Duration = Duration::from_secs(1);

/// The channels the view reads.
pub struct Sources {
    pub state: watch::Receiver<RobotState>,
    /// The true pose, where there is one (the simulator, or a recording of it).
    pub truth: Option<watch::Receiver<GroundTruth>>,
    pub symbols: watch::Receiver<MiddleSymbols>,
    pub mode: watch::Receiver<CurrentMode>,
    pub periods: watch::Receiver<PeriodTable>,
    pub schema_stats: watch::Receiver<SchedulerStats>,
    /// The middle layer's maps, when a run logs them.
    pub maps: Option<watch::Receiver<Option<MapSnapshot>>>,
    /// The rings where they truly lie (the simulator's dispenser).
    pub rings: Option<watch::Receiver<Vec<mage_sim::PlacedRing>>>,
    /// The landmark schemas' sightings and corrections.
    pub landmarks: Option<tokio::sync::mpsc::Receiver<crate::stack::LandmarkEvents>>,
}

/// The view of a run: the Rerun stream lives on a thread of its own, which builds and
/// logs everything; the run's thread only gathers what it read into batches for it.
pub struct Viz {
    /// Batches of what to draw, to the view's thread; `None` once that thread has ended.
    inbox: Option<tokio::sync::mpsc::Sender<Vec<Drawn>>>,
    /// The view's thread; it flushes the stream as it ends.
    painter: Option<std::thread::JoinHandle<()>>,
    /// Things not drawn because the view's thread was [`VIEW_BACKLOG`] batches behind.
    dropped: usize,
}

/// Batches the view's thread may fall behind by: 25 s of a real-time run, and 256 × 1024
/// things to draw under paused time, ten times what a ten-minute run draws, which a view
/// that keeps up on average (as it does on two cores) never nears. Beyond, the view drops
/// what it cannot draw, with a warning, and draws the lost changes again at its next look,
/// rather than hold memory without bound or make the run wait: a slow viewer (whose Rerun
/// stream pushes back) must not stall the robot, and the MCAP recording, not the view, is
/// the record of a run.
const VIEW_BACKLOG: usize = 256;

/// One thing to draw, at its time on the run's clock.
struct Drawn {
    at: Stamp,
    what: Draw,
}

/// What the run's thread read, as it read it: the view's thread does the geometry, the
/// conversions and the logging.
enum Draw {
    /// Each of [`POSES`], in its order, every [`POSE_LOG_PERIOD`] (no truth on a robot).
    Poses([Option<Pose2D>; 3]),
    /// A sonar reading that fired since the last look, with the pose to draw its cone at:
    /// the true pose (the sensors sit on the real robot), or without a truth the robot's
    /// own estimate.
    Sonar {
        reading: mage_robot::RangeReading,
        pose: Pose2D,
    },
    /// The pressed bumpers (the profile's panel indices), at the true pose.
    Bumpers {
        pressed: Vec<usize>,
        pose: Pose2D,
    },
    TrueRings(Vec<mage_sim::PlacedRing>),
    Landmarks(crate::stack::LandmarkEvents),
    Camera(mage_robot::CameraFrame),
    Maps(MapSnapshot),
    Mode(String),
    Periods(PeriodTable),
    /// The base's streams' states, when one changes.
    Streams([mage_robot::StreamState; 5]),
    /// Every [`TRAIL_PERIOD`]: the trails' next points, and the plotted values.
    Second {
        poses: [Option<Pose2D>; 3],
        /// Each schema's name, run count and p99 lateness.
        schemas: Vec<(&'static str, u64, Duration)>,
    },
}

/// The stream and what the view's thread needs to draw.
struct Painter {
    stream: Stream,
    profile: RobotProfile,
}

fn warn_on_error(result: Result<(), rerun::RecordingStreamError>) {
    if let Err(error) = result {
        tracing::warn!("rerun: {error}");
    }
}

/// The Rerun stream, created, flushed and dropped on a thread of its own. Rerun 0.36's
/// gRPC client (`--connect`, `--spawn`) blocks on a tokio channel when it is handed a
/// message on the calling thread, which it does as the stream opens, flushes and closes;
/// inside a current-thread runtime, as every run's is, that block panics
/// (re_grpc_client, write.rs:191). Logging itself goes through Rerun's own threads.
struct Stream(rerun::RecordingStream);

impl std::ops::Deref for Stream {
    type Target = rerun::RecordingStream;

    fn deref(&self) -> &rerun::RecordingStream {
        &self.0
    }
}

impl Drop for Stream {
    fn drop(&mut self) {
        let stream = std::mem::replace(&mut self.0, rerun::RecordingStream::disabled());
        off_runtime(move || {
            if let Err(error) = stream.flush_with_timeout(Duration::from_secs(5)) {
                tracing::warn!("rerun: could not flush the recording: {error}");
            }
            drop(stream);
        });
    }
}

/// How long a viewer has to take the stream before the view gives up on it.
const VIEWER_GRACE: Duration = Duration::from_secs(5);

/// Messages held for a viewer that has not answered yet, at most.
const VIEWER_HELD_MESSAGES: usize = 10_000;

/// The gRPC sink of `--connect` and `--spawn`, which gives up on a viewer that never
/// answers. Rerun's own sink keeps trying to connect and takes a hundred messages meanwhile;
/// then every send blocks, and with it, through Rerun's back-pressure, the run. Here
/// messages wait (up to [`VIEWER_HELD_MESSAGES`]) until the viewer is connected, and if it
/// is not within [`VIEWER_GRACE`], a warning says so and the view is dropped: the run goes
/// on. A viewer that goes away mid-run closes the sink's channel, which Rerun handles.
struct ViewerSink {
    grpc: rerun::sink::GrpcSink,
    link: std::sync::Mutex<ViewerLink>,
}

enum ViewerLink {
    /// Not connected yet: the messages so far, and since when (wall time).
    Waiting {
        held: Vec<rerun::log::LogMsg>,
        since: std::time::Instant,
    },
    Connected,
    GaveUp,
}

impl ViewerSink {
    #[allow(
        clippy::disallowed_methods,
        reason = "how long a viewer has to answer is a matter of wall time"
    )]
    fn boxed(url: &str) -> Result<Box<dyn rerun::sink::LogSink>, RunError> {
        let uri = url
            .parse::<rerun::external::re_uri::ProxyUri>()
            .map_err(|error| RunError::Viz(format!("--connect {url}: {error}")))?;
        Ok(Box::new(Self {
            grpc: rerun::sink::GrpcSink::new(uri),
            link: std::sync::Mutex::new(ViewerLink::Waiting {
                held: Vec::new(),
                since: std::time::Instant::now(),
            }),
        }))
    }

    /// Leaves `Waiting` once the viewer is connected (sending what was held) or its grace
    /// is over (with a warning); true while still waiting.
    fn settle(&self, link: &mut ViewerLink) -> bool {
        use rerun::sink::LogSink as _;
        let ViewerLink::Waiting { held, since } = link else {
            return false;
        };
        if self.grpc.status() == rerun::sink::GrpcSinkConnectionState::Connected {
            let held = std::mem::take(held);
            *link = ViewerLink::Connected;
            self.grpc.send_all(held);
            false
        } else if since.elapsed() >= VIEWER_GRACE {
            tracing::warn!(
                "rerun: no viewer took the stream within {} s; the run goes on without the \
                 view (start `rerun` first, or save with --rrd PATH)",
                VIEWER_GRACE.as_secs()
            );
            *link = ViewerLink::GaveUp;
            false
        } else {
            true
        }
    }
}

impl rerun::sink::LogSink for ViewerSink {
    fn send(&self, message: rerun::log::LogMsg) {
        let Ok(mut link) = self.link.lock() else {
            return;
        };
        if self.settle(&mut link) {
            if let ViewerLink::Waiting { held, .. } = &mut *link
                && held.len() < VIEWER_HELD_MESSAGES
            {
                held.push(message);
            }
        } else if matches!(*link, ViewerLink::Connected) {
            self.grpc.send(message);
        }
    }

    /// A viewer still starting (`--spawn`, or a run shorter than the grace) gets the rest
    /// of its grace to connect and take what was held before the flush gives up. This
    /// runs on Rerun's threads or on the stream's own, never on the run's.
    #[allow(
        clippy::disallowed_methods,
        reason = "waiting for a viewer, off the runtime, is a matter of wall time"
    )]
    fn flush_blocking(&self, timeout: Duration) -> Result<(), rerun::sink::SinkFlushError> {
        let connected = loop {
            let Ok(mut link) = self.link.lock() else {
                break false;
            };
            if !self.settle(&mut link) {
                break matches!(*link, ViewerLink::Connected);
            }
            drop(link);
            std::thread::sleep(Duration::from_millis(50));
        };
        if connected {
            self.grpc.flush_blocking(timeout)
        } else {
            Err(rerun::sink::SinkFlushError::failed(
                "no viewer took the stream",
            ))
        }
    }

    fn default_batcher_config(&self) -> rerun::log::ChunkBatcherConfig {
        self.grpc.default_batcher_config()
    }
}

/// Runs `work` on a thread outside any tokio runtime and waits for it; `None` if that
/// thread could not start or `work` panicked there (Rerun's panic, already reported).
fn off_runtime<T: Send>(work: impl FnOnce() -> T + Send) -> Option<T> {
    std::thread::scope(|scope| {
        let thread = std::thread::Builder::new()
            .name("rerun-sink".to_owned())
            .spawn_scoped(scope, work);
        match thread {
            Ok(thread) => thread.join().ok(),
            Err(error) => {
                tracing::warn!("rerun: no thread for the stream: {error}");
                None
            }
        }
    })
}

impl Viz {
    /// Opens the sink and starts the view's thread; `None` when the run is not visualised.
    pub fn open(
        target: &VizTarget,
        world: &World,
        profile: &RobotProfile,
    ) -> Result<Option<Self>, RunError> {
        let builder = || {
            rerun::RecordingStreamBuilder::new("mage").with_default_blueprint(default_blueprint())
        };
        let viz_error = |error: rerun::RecordingStreamError| RunError::Viz(error.to_string());
        let to_viewer = |url: &str| {
            let sink = ViewerSink::boxed(url)?;
            builder().set_sinks(vec![sink]).map_err(viz_error)
        };
        let opened = match target {
            VizTarget::None => return Ok(None),
            VizTarget::Save(path) => off_runtime(|| builder().save(path).map_err(viz_error)),
            VizTarget::Connect(url) => {
                off_runtime(|| to_viewer(url.as_deref().unwrap_or(rerun::DEFAULT_CONNECT_URL)))
            }
            VizTarget::Spawn => off_runtime(|| {
                let options = rerun::SpawnOptions::default();
                rerun::spawn(&options).map_err(|error| {
                    RunError::Viz(format!(
                        "--spawn: could not start the `rerun` viewer ({error}); install it \
                         with `pip install rerun-sdk==0.36.3`, or save with --rrd PATH instead"
                    ))
                })?;
                to_viewer(&format!("rerun+http://{}/proxy", options.connect_addr()))
            }),
        };
        let stream = opened.unwrap_or_else(|| {
            Err(RunError::Viz(
                "the Rerun stream could not be opened".to_owned(),
            ))
        })?;
        let painter = Painter {
            stream: Stream(stream),
            profile: profile.clone(),
        };
        painter.log_world(world);
        painter.log_pose_styles();
        let (inbox, mut batches) = tokio::sync::mpsc::channel(VIEW_BACKLOG);
        let thread = std::thread::Builder::new()
            .name("rerun-view".to_owned())
            .spawn(move || painter.paint(&mut batches))
            .map_err(|error| RunError::Viz(format!("no thread for the view: {error}")))?;
        Ok(Some(Self {
            inbox: Some(inbox),
            painter: Some(thread),
            dropped: 0,
        }))
    }

    /// Gathers until shutdown, at every new state and every batch of landmark events,
    /// and hands the view's thread what it gathered; then waits for that thread to log
    /// the rest and flush the stream.
    pub async fn run(mut self, mut sources: Sources, clock: RunClock, shutdown: CancellationToken) {
        let start = sources.symbols.borrow().map_from_odom;
        let mut gather = Gather::new();
        if let Some(rings) = sources.rings.as_mut() {
            rings.mark_changed();
        }
        sources.mode.mark_changed();
        sources.periods.mark_changed();
        let mut wakes = Wakes::new(
            &shutdown,
            &sources.state,
            Vec::new(),
            sources.landmarks.take(),
        );
        loop {
            let woke = std::future::poll_fn(|context| wakes.poll(context)).await;
            let now = clock.now();
            for events in wakes.landmarks() {
                gather.push(now, Draw::Landmarks(events));
            }
            if woke == Woke::Shutdown {
                break;
            }
            gather.look(&mut sources, start, now);
            if gather.batch.len() >= HAND_OVER_ITEMS || gather.age.is_old() {
                self.hand_over(&mut gather);
            }
        }
        // The last batch waits for room: the run is over, and nothing of it is dropped.
        if let Some(inbox) = self.inbox.take()
            && !gather.batch.is_empty()
            && inbox.send(std::mem::take(&mut gather.batch)).await.is_err()
        {
            tracing::warn!("rerun: the view's thread had ended before the run did");
        }
        if self.dropped > 0 {
            tracing::warn!(
                "rerun: the view fell behind and left {} things undrawn; the MCAP recording \
                 (--mcap) keeps everything",
                self.dropped
            );
        }
        // The inbox is closed: the view's thread draws what it holds and flushes the stream.
        // Waited for off the runtime, so that the other tasks' own ends (a driver stopping
        // the motors) go on meanwhile.
        if let Some(painter) = self.painter.take() {
            let joined = tokio::task::spawn_blocking(move || painter.join()).await;
            if !matches!(joined, Ok(Ok(()))) {
                tracing::warn!("rerun: the view's thread panicked; the recording may be short");
            }
        }
    }

    fn hand_over(&mut self, gather: &mut Gather) {
        gather.age.restart();
        if gather.batch.is_empty() {
            return;
        }
        let batch = std::mem::replace(&mut gather.batch, Vec::with_capacity(HAND_OVER_ITEMS));
        let Some(inbox) = &self.inbox else {
            return;
        };
        match inbox.try_send(batch) {
            Ok(()) => {}
            Err(tokio::sync::mpsc::error::TrySendError::Full(batch)) => {
                if self.dropped == 0 {
                    tracing::warn!(
                        "rerun: the view is behind the run; it drops what it cannot draw"
                    );
                }
                self.dropped += batch.len();
                // What the lost batch changed is drawn again at the next look.
                gather.redraw = true;
            }
            Err(tokio::sync::mpsc::error::TrySendError::Closed(_)) => {
                tracing::warn!("rerun: the view's thread has ended; the run goes on without it");
                self.inbox = None;
            }
        }
    }
}

impl Drop for Viz {
    /// A view dropped before [`Viz::run`] ended (its run failed): the view's thread logs
    /// what it was handed and flushes the stream before the view is gone, so a saved
    /// recording is complete.
    fn drop(&mut self) {
        drop(self.inbox.take());
        if let Some(painter) = self.painter.take()
            && painter.join().is_err()
        {
            tracing::warn!("rerun: the view's thread panicked; the recording may be short");
        }
    }
}

/// What the run's thread keeps between looks, and the batch it is filling.
struct Gather {
    batch: Vec<Drawn>,
    age: BatchAge,
    /// The stamp of each sonar slot's last drawn reading.
    last_sonar: Vec<Option<Stamp>>,
    /// Whether no bumper was pressed at the last look (`None` before the first).
    none_pressed: Option<bool>,
    /// The streams' states at the last look.
    streams: Option<[mage_robot::StreamState; 5]>,
    /// A batch was dropped: the next look draws again what only changes now and then (the
    /// bumpers, the mode, the periods, the maps and the rings), so that the view does not
    /// keep a lost change's stale picture.
    redraw: bool,
    next_pose: Stamp,
    next_camera: Stamp,
    next_trail: Stamp,
}

impl Gather {
    fn new() -> Self {
        Self {
            batch: Vec::with_capacity(HAND_OVER_ITEMS),
            age: BatchAge::new(HAND_OVER_PERIOD),
            // `fresh_readings` grows it to the state's sonar slots.
            last_sonar: Vec::new(),
            none_pressed: None,
            streams: None,
            redraw: false,
            next_pose: Duration::ZERO,
            next_camera: Duration::ZERO,
            next_trail: Duration::ZERO,
        }
    }

    fn push(&mut self, at: Stamp, what: Draw) {
        self.batch.push(Drawn { at, what });
    }

    /// Takes what is new since the last look.
    fn look(&mut self, sources: &mut Sources, start: Pose2D, now: Stamp) {
        if std::mem::take(&mut self.redraw) {
            self.none_pressed = None;
            self.streams = None;
            sources.mode.mark_changed();
            sources.periods.mark_changed();
            if let Some(maps) = sources.maps.as_mut() {
                maps.mark_changed();
            }
            if let Some(rings) = sources.rings.as_mut() {
                rings.mark_changed();
            }
        }
        // Read in place: no await until the next change, and a copy of the state per
        // change would cost the run more than the view.
        let state = sources.state.borrow_and_update();
        let truth = sources.truth.as_ref().map(|truth| truth.borrow().pose);
        let map_from_odom = sources.symbols.borrow().map_from_odom;
        let (odometry, estimate) = state.odometry.map_or((start, map_from_odom), |odometry| {
            (
                start.compose(&odometry.pose_in_odom),
                map_from_odom.compose(&odometry.pose_in_odom),
            )
        });
        let poses = [truth, Some(odometry), Some(estimate)];
        let at_robot = truth.unwrap_or(estimate);
        if now >= self.next_pose {
            self.next_pose = now + POSE_LOG_PERIOD;
            self.push(now, Draw::Poses(poses));
        }
        if let Some(rings) = sources.rings.as_mut()
            && rings.has_changed().unwrap_or(false)
        {
            let rings = rings.borrow_and_update().clone();
            self.push(now, Draw::TrueRings(rings));
        }
        if now >= self.next_camera
            && let Some(frame) = &state.camera
        {
            self.next_camera = now + CAMERA_LOG_PERIOD;
            self.push(now, Draw::Camera(frame.clone()));
        }
        if let Some(maps) = sources.maps.as_mut()
            && maps.has_changed().unwrap_or(false)
        {
            let maps = maps.borrow_and_update().clone();
            if let Some(maps) = maps {
                self.push(now, Draw::Maps(maps));
            }
        }
        // Each reading is drawn once, when its stamp is new (the recorder's rule too).
        for reading in fresh_readings(&state.sonar, &mut self.last_sonar, |reading| reading.stamp) {
            self.batch.push(Drawn {
                at: now,
                what: Draw::Sonar {
                    reading,
                    pose: at_robot,
                },
            });
        }
        let pressed: Vec<usize> = state.pressed_bumpers().collect();
        // Positions move with the robot; what changes the picture is which are pressed.
        if !(self.none_pressed == Some(true) && pressed.is_empty()) {
            self.none_pressed = Some(pressed.is_empty());
            self.push(
                now,
                Draw::Bumpers {
                    pressed,
                    pose: at_robot,
                },
            );
        }
        let streams = state.streams.named().map(|(_, health)| health.state);
        if self.streams != Some(streams) {
            self.streams = Some(streams);
            self.push(now, Draw::Streams(streams));
        }
        drop(state);
        if sources.mode.has_changed().unwrap_or(false) {
            let mode = sources.mode.borrow_and_update().mode.clone();
            self.push(now, Draw::Mode(mode));
        }
        if sources.periods.has_changed().unwrap_or(false) {
            let table = sources.periods.borrow_and_update().clone();
            self.push(now, Draw::Periods(table));
        }
        if now >= self.next_trail {
            self.next_trail = now + TRAIL_PERIOD;
            let schemas = sources
                .schema_stats
                .borrow()
                .schemas
                .iter()
                .map(|schema| (schema.name, schema.run_count, schema.lateness_p99))
                .collect();
            self.push(now, Draw::Second { poses, schemas });
        }
    }
}

impl Painter {
    /// Draws every batch the run's thread hands over, in order, until it closes the
    /// inbox; then sends the last columns. The stream flushes as it drops.
    fn paint(self, batches: &mut tokio::sync::mpsc::Receiver<Vec<Drawn>>) {
        let [truth_pose, odometry_pose, _] = POSES;
        let mut trails = [Trail::of(truth_pose), Trail::of(odometry_pose)];
        let mut columns = Columns::new(self.profile.sonar.len());
        let mut grid_view = GridView::default();
        let mut last_sighting: Option<mage_landmark::SightingRecord> = None;
        let mut time: Option<Stamp> = None;
        while let Some(batch) = batches.blocking_recv() {
            for Drawn { at, what } in batch {
                if time != Some(at) {
                    time = Some(at);
                    self.stream.set_duration_secs(TIMELINE, at.as_secs_f64());
                }
                match what {
                    Draw::Poses(poses) => {
                        for (index, pose) in poses.iter().enumerate() {
                            if let Some(pose) = pose {
                                self.gather_pose(&mut columns, index, at, pose);
                            }
                        }
                    }
                    Draw::Sonar { reading, pose } => {
                        self.gather_cone(&reading, &pose, &mut columns);
                    }
                    Draw::Bumpers { pressed, pose } => self.log_bumpers(&pressed, &pose),
                    Draw::TrueRings(rings) => self.log_true_rings(&rings),
                    Draw::Landmarks(events) => {
                        if let Some(sighting) = events.sightings.last() {
                            last_sighting = Some(*sighting);
                        }
                        self.log_landmarks(&events);
                    }
                    Draw::Camera(frame) => self.log_camera(&frame, last_sighting.as_ref()),
                    Draw::Maps(maps) => self.log_maps(&maps, &mut grid_view),
                    Draw::Mode(mode) => {
                        warn_on_error(
                            self.stream
                                .log("planner/mode", &rerun::StateChange::single(mode.clone())),
                        );
                        warn_on_error(
                            self.stream
                                .log("planner/log", &rerun::TextLog::new(format!("mode: {mode}"))),
                        );
                    }
                    Draw::Streams(states) => {
                        let names = mage_robot::StreamsHealth::default()
                            .named()
                            .map(|(name, _)| name);
                        for (name, state) in names.iter().zip(states) {
                            let text = match state {
                                mage_robot::StreamState::Unknown => "unknown",
                                mage_robot::StreamState::Fresh => "fresh",
                                mage_robot::StreamState::Late => "late",
                                mage_robot::StreamState::Silent => "silent",
                            };
                            warn_on_error(self.stream.log(
                                format!("robot/streams/{name}"),
                                &rerun::StateChange::single(text),
                            ));
                        }
                    }
                    Draw::Periods(table) => {
                        for (name, period_ms) in table.iter() {
                            let text = if period_ms == 0 {
                                "off".to_owned()
                            } else {
                                format!("{period_ms} ms")
                            };
                            warn_on_error(self.stream.log(
                                format!("planner/periods/{name}"),
                                &rerun::StateChange::single(text),
                            ));
                        }
                    }
                    Draw::Second {
                        poses: [truth, odometry, estimate],
                        schemas,
                    } => {
                        let [truth_trail, odometry_trail] = &mut trails;
                        if let Some(odometry) = odometry {
                            odometry_trail.extend(&self.stream, point(&odometry));
                        }
                        // Without a truth there is no error to plot, rather than zeros.
                        if let (Some(truth), Some(estimate)) = (truth, estimate) {
                            truth_trail.extend(&self.stream, point(&truth));
                            columns.scalar("plots/pose_error", at, estimate.distance_to(&truth));
                            let heading_error = truth.heading_difference(&estimate).abs();
                            columns.scalar("plots/heading_error", at, heading_error);
                        }
                        for (name, run_count, lateness_p99) in schemas {
                            let runs = run_count as f64;
                            columns.scalar(&format!("plots/schema_runs/{name}"), at, runs);
                            let lateness_ms = lateness_p99.as_secs_f64() * 1000.0;
                            let path = format!("plots/schema_lateness/{name}");
                            columns.scalar(&path, at, lateness_ms);
                        }
                    }
                }
            }
            if columns.send_is_due() {
                self.send_columns(&mut columns);
            }
        }
        self.send_columns(&mut columns);
    }

    fn log_world(&self, world: &World) {
        warn_on_error(
            self.stream
                .log_static("world", &rerun::ViewCoordinates::RIGHT_HAND_Z_UP()),
        );
        let width = world.width_cells();
        let height = world.height_cells();
        let resolution = world.resolution_m();
        let origin = world.origin();
        // ROS OccupancyGrid values; `occupancy_rows` starts at the bottom row, as GridMap does.
        let cells: Vec<u8> = world
            .occupancy_rows()
            .flatten()
            .map(|cell| if cell.blocks() { 100 } else { 0 })
            .collect();
        let grid = ros_grid_map(
            cells,
            [width, height],
            resolution,
            [origin.x_m, origin.y_m, -0.01],
        );
        warn_on_error(self.stream.log_static("world/floorplan", &grid));
    }

    fn log_true_rings(&self, rings: &[mage_sim::PlacedRing]) {
        let points: Vec<[f32; 3]> = rings
            .iter()
            .map(|ring| [ring.x_m as f32, ring.y_m as f32, 0.01])
            .collect();
        warn_on_error(
            self.stream.log(
                "world/rings/true",
                &rerun::Points3D::new(points)
                    .with_radii([0.08])
                    .with_colors([rerun::Color::from_rgb(0, 200, 60)]),
            ),
        );
    }

    fn log_landmarks(&self, events: &crate::stack::LandmarkEvents) {
        if let Some(known) = &events.known {
            let points: Vec<[f32; 3]> = known
                .iter()
                .map(|(x_m, y_m)| [*x_m as f32, *y_m as f32, 0.02])
                .collect();
            warn_on_error(
                self.stream.log(
                    "world/rings/known",
                    &rerun::Points3D::new(points)
                        .with_radii([0.06])
                        .with_colors([rerun::Color::from_rgb(120, 255, 160)]),
                ),
            );
        }
        if !events.sightings.is_empty() {
            let (points, colours): (Vec<[f32; 3]>, Vec<rerun::Color>) = events
                .sightings
                .iter()
                .map(|sighting| {
                    let colour = if sighting.outcome == mage_landmark::SightingOutcome::Rejected {
                        rerun::Color::from_rgb(230, 30, 30)
                    } else {
                        rerun::Color::from_rgb(30, 200, 30)
                    };
                    (
                        [
                            sighting.perceived_x_m as f32,
                            sighting.perceived_y_m as f32,
                            0.03,
                        ],
                        colour,
                    )
                })
                .unzip();
            warn_on_error(
                self.stream.log(
                    "world/rings/sightings",
                    &rerun::Points3D::new(points)
                        .with_radii([0.03])
                        .with_colors(colours),
                ),
            );
        }
        if !events.corrections.is_empty() {
            let origins: Vec<[f32; 3]> = events
                .corrections
                .iter()
                .map(|correction| point(&correction.old_estimate))
                .collect();
            let vectors: Vec<[f32; 3]> = events
                .corrections
                .iter()
                .map(|correction| {
                    [
                        (correction.new_estimate.x_m - correction.old_estimate.x_m) as f32,
                        (correction.new_estimate.y_m - correction.old_estimate.y_m) as f32,
                        0.0,
                    ]
                })
                .collect();
            warn_on_error(
                self.stream.log(
                    "world/corrections",
                    &rerun::Arrows3D::from_vectors(vectors)
                        .with_origins(origins)
                        .with_colors([rerun::Color::from_rgb(255, 0, 255)]),
                ),
            );
            for correction in &events.corrections {
                warn_on_error(self.stream.log(
                    "plots/correction_m",
                    &rerun::Scalars::single(correction.size().0),
                ));
            }
        }
    }

    fn log_camera(
        &self,
        frame: &mage_robot::CameraFrame,
        last_sighting: Option<&mage_landmark::SightingRecord>,
    ) {
        let (width, height) = frame.image.dimensions();
        warn_on_error(self.stream.log(
            "camera/image",
            &rerun::Image::from_rgb24(frame.image.as_raw().clone(), [width, height]),
        ));
        // The blob of this very frame, if the landmark schema saw a ring in it.
        let blob: Vec<[f32; 2]> = last_sighting
            .filter(|sighting| sighting.frame_stamp == frame.stamp)
            .map(|sighting| [sighting.centroid_x_px as f32, sighting.centroid_y_px as f32])
            .into_iter()
            .collect();
        let radius = last_sighting.map_or(1.0, |sighting| (sighting.pixel_count as f32).sqrt());
        warn_on_error(
            self.stream.log(
                "camera/image/blob",
                &rerun::Points2D::new(blob)
                    .with_radii([radius])
                    .with_colors([rerun::Color::from_rgb(255, 0, 255)]),
            ),
        );
    }

    fn log_maps(&self, maps: &MapSnapshot, grid_view: &mut GridView) {
        if let Some(grid) = &maps.grid {
            let geometry = grid.geometry();
            // Row 0 of the grid is its bottom row, as GridMap wants.
            let cells = grid_view.ros_values(grid.log_odds_units()).to_vec();
            let map = ros_grid_map(
                cells,
                [geometry.width_cells, geometry.height_cells],
                geometry.resolution_m,
                [geometry.origin_x_m, geometry.origin_y_m, 0.0],
            );
            warn_on_error(self.stream.log("world/grid", &map));
        }
        if let Some(topo) = &maps.topo {
            let graph = topo.graph();
            let nodes: Vec<[f32; 3]> = graph
                .node_weights()
                .map(|node| [node.x_m as f32, node.y_m as f32, 0.02])
                .collect();
            warn_on_error(
                self.stream.log(
                    "world/topo/nodes",
                    &rerun::Points3D::new(nodes)
                        .with_radii([0.08])
                        .with_colors([rerun::Color::from_rgb(230, 120, 0)]),
                ),
            );
            let (mut open, mut blocked) = (Vec::new(), Vec::new());
            for edge in graph.edge_indices() {
                let (Some((a, b)), Some(weight)) =
                    (graph.edge_endpoints(edge), graph.edge_weight(edge))
                else {
                    continue;
                };
                let strip = vec![
                    [graph[a].x_m as f32, graph[a].y_m as f32, 0.02],
                    [graph[b].x_m as f32, graph[b].y_m as f32, 0.02],
                ];
                if weight.blocked {
                    blocked.push(strip);
                } else {
                    open.push(strip);
                }
            }
            warn_on_error(self.stream.log(
                "world/topo/edges",
                &rerun::LineStrips3D::new(open).with_colors([rerun::Color::from_rgb(230, 120, 0)]),
            ));
            warn_on_error(self.stream.log(
                "world/topo/blocked_edges",
                &rerun::LineStrips3D::new(blocked).with_colors([rerun::Color::from_rgb(220, 0, 0)]),
            ));
            if let Some(base) = topo.node(topo.base()) {
                warn_on_error(
                    self.stream.log(
                        "world/topo/base",
                        &rerun::Points3D::new([[base.x_m as f32, base.y_m as f32, 0.03]])
                            .with_radii([0.14])
                            .with_colors([rerun::Color::from_rgb(255, 60, 160)]),
                    ),
                );
            }
        }
        let route: Vec<[f32; 3]> = maps
            .route
            .iter()
            .map(|waypoint| [waypoint.x_m as f32, waypoint.y_m as f32, 0.04])
            .collect();
        warn_on_error(self.stream.log(
            "world/topo/path",
            &rerun::LineStrips3D::new([route]).with_colors([rerun::Color::from_rgb(40, 90, 220)]),
        ));
    }

    /// The poses' radius and colours, once: their columns carry only where they are.
    fn log_pose_styles(&self) {
        for (path, colour) in POSES {
            let colour = rerun::Color::from_rgb(colour[0], colour[1], colour[2]);
            warn_on_error(
                self.stream.log_static(
                    path,
                    &rerun::Points3D::update_fields()
                        .with_radii([self.profile.body_radius_m as f32])
                        .with_colors([colour]),
                ),
            );
            warn_on_error(self.stream.log_static(
                format!("{path}/heading"),
                &rerun::Arrows3D::update_fields().with_colors([colour]),
            ));
        }
    }

    /// Gathers one of [`POSES`]: the body's centre and its heading, an arrow of one and a
    /// half body radii.
    fn gather_pose(&self, columns: &mut Columns, index: usize, now: Stamp, pose: &Pose2D) {
        let Some(column) = columns.poses.get_mut(index) else {
            return;
        };
        let (sin, cos) = pose.theta_rad.sin_cos();
        let length = self.profile.body_radius_m * 1.5;
        column.times_s.push(now.as_secs_f64());
        column.positions.push(point(pose));
        column
            .headings
            .push([(cos * length) as f32, (sin * length) as f32, 0.0]);
        columns.gathered += 1;
    }

    /// Sends what was gathered: per entity one column, each value at its own time.
    fn send_columns(&self, columns: &mut Columns) {
        use std::mem::take;
        columns.gathered = 0;
        columns.age.restart();
        let times = |times_s: Vec<f64>| rerun::TimeColumn::new_duration_secs(TIMELINE, times_s);
        let send = |path: String,
                    times: rerun::TimeColumn,
                    data: Result<_, rerun::SerializationError>| match data {
            Ok(data) => warn_on_error(self.stream.send_columns(path, [times], data)),
            Err(error) => tracing::warn!("rerun: {path} not sent: {error}"),
        };
        for (index, column) in columns.cones.iter_mut().enumerate() {
            if column.times_s.is_empty() {
                continue;
            }
            let data = rerun::LineStrips3D::update_fields()
                .with_strips(take(&mut column.outlines))
                .with_colors(take(&mut column.colours))
                .columns_of_unit_batches();
            let path = format!("world/robot/sonar/{index}");
            send(
                path,
                times(take(&mut column.times_s)),
                data.map(Iterator::collect::<Vec<_>>),
            );
        }
        for (column, (path, _)) in columns.poses.iter_mut().zip(POSES) {
            if column.times_s.is_empty() {
                continue;
            }
            let positions = take(&mut column.positions);
            let arrows = rerun::Arrows3D::update_fields()
                .with_vectors(take(&mut column.headings))
                .with_origins(positions.clone())
                .columns_of_unit_batches();
            let points = rerun::Points3D::update_fields()
                .with_positions(positions)
                .columns_of_unit_batches();
            let times_s = take(&mut column.times_s);
            send(
                format!("{path}/heading"),
                times(times_s.clone()),
                arrows.map(Iterator::collect::<Vec<_>>),
            );
            send(
                path.to_owned(),
                times(times_s),
                points.map(Iterator::collect::<Vec<_>>),
            );
        }
        for (path, column) in &mut columns.scalars {
            if column.times_s.is_empty() {
                continue;
            }
            let data = rerun::Scalars::new(take(&mut column.values)).columns_of_unit_batches();
            send(
                path.clone(),
                times(take(&mut column.times_s)),
                data.map(Iterator::collect::<Vec<_>>),
            );
        }
    }

    /// Gathers the cone of one sonar reading, drawn at `pose` at the reading's own time
    /// (when it fired), to be sent by [`Self::send_columns`].
    fn gather_cone(
        &self,
        reading: &mage_robot::RangeReading,
        pose: &Pose2D,
        columns: &mut Columns,
    ) {
        let (Some(transducer), Some(column)) = (
            self.profile.sonar.get(reading.index),
            columns.cones.get_mut(reading.index),
        ) else {
            return;
        };
        let half_cone = self.profile.sonar_spec.cone_rad / 2.0;
        let sensor = pose.compose(&transducer.as_pose());
        let (range_m, colour) = match reading.range_m {
            Some(range_m) => (
                range_m,
                rerun::Color::from_unmultiplied_rgba(255, 200, 0, 200),
            ),
            None => (
                self.profile.sonar_spec.max_range_m,
                rerun::Color::from_unmultiplied_rgba(120, 120, 120, 60),
            ),
        };
        let mut outline = vec![point(&sensor)];
        for step in 0..=8 {
            let angle = sensor.theta_rad - half_cone + half_cone * f64::from(step) / 4.0;
            outline.push([
                (sensor.x_m + angle.cos() * range_m) as f32,
                (sensor.y_m + angle.sin() * range_m) as f32,
                0.0,
            ]);
        }
        outline.push(point(&sensor));
        column.times_s.push(reading.stamp.as_secs_f64());
        column.outlines.push(outline);
        column.colours.push(colour);
        columns.gathered += 1;
    }

    /// The pressed bumper panels (indices into the profile's), at `pose`.
    fn log_bumpers(&self, pressed: &[usize], pose: &Pose2D) {
        let points: Vec<[f32; 3]> = pressed
            .iter()
            .filter_map(|&index| self.profile.bumpers.get(index))
            .map(|panel| {
                let (x_m, y_m) = pose.transform_point(
                    panel.heading_rad.cos() * self.profile.body_radius_m,
                    panel.heading_rad.sin() * self.profile.body_radius_m,
                );
                [x_m as f32, y_m as f32, 0.0]
            })
            .collect();
        warn_on_error(
            self.stream.log(
                "world/robot/bumpers",
                &rerun::Points3D::new(points)
                    .with_radii([0.05])
                    .with_colors([rerun::Color::from_rgb(255, 0, 0)]),
            ),
        );
    }
}

/// The layout a first-time user sees: the map in 3D on the left; the camera, the plots
/// and the planner's log on the right.
fn default_blueprint() -> rerun::blueprint::Blueprint {
    use rerun::blueprint::{
        Blueprint, Horizontal, Spatial2DView, Spatial3DView, TextLogView, TimeSeriesView, Vertical,
    };
    Blueprint::new(
        Horizontal::new([
            Spatial3DView::new("map").with_origin("world").into(),
            Vertical::new([
                Spatial2DView::new("camera").with_origin("camera").into(),
                TimeSeriesView::new("pose error")
                    .with_origin("plots")
                    .with_contents([
                        "plots/pose_error",
                        "plots/heading_error",
                        "plots/correction_m",
                    ])
                    .into(),
                TimeSeriesView::new("schema lateness (ms)")
                    .with_origin("plots/schema_lateness")
                    .into(),
                TextLogView::new("planner").with_origin("planner").into(),
            ])
            .with_row_shares([3.0, 2.0, 2.0, 1.0])
            .into(),
        ])
        .with_column_shares([3.0, 2.0]),
    )
}

/// Batches of landmark events the viewer's queue holds (one per scheduler refresh).
const LANDMARK_BATCHES: usize = 1024;

/// The taps on the middle layer a view needs, added to `stack_options` before the stack
/// is spawned: the map snapshots (unless `recorded`, the MCAP recording's, are there to
/// share: one clone of the grid every [`MAP_LOG_PERIOD`] serves both) and the landmark
/// events, for [`Sources`]. None when nothing is viewed.
pub fn observe(
    target: &VizTarget,
    stack_options: &mut crate::stack::StackOptions,
    recorded: Option<&watch::Receiver<Option<MapSnapshot>>>,
) -> (
    Option<watch::Receiver<Option<MapSnapshot>>>,
    Option<tokio::sync::mpsc::Receiver<crate::stack::LandmarkEvents>>,
) {
    if *target == VizTarget::None {
        return (None, None);
    }
    let maps = recorded.cloned().unwrap_or_else(|| {
        let (observer, maps) = crate::stack::map_snapshots(MAP_LOG_PERIOD);
        stack_options.observers.push(observer);
        maps
    });
    let (observer, landmarks) = crate::stack::landmark_events(LANDMARK_BATCHES);
    stack_options.observers.push(observer);
    (Some(maps), Some(landmarks))
}

/// A 40 m square of free floor around the origin: the floor plan of a view without one
/// (the robot's own runs, and replays of them).
///
/// # Errors
/// None in practice; the world's own checks, for a size that is a constant.
pub fn blank_floor() -> Result<World, mage_sim::WorldError> {
    const CELLS: usize = 400;
    World::from_cells(
        "blank",
        0.1,
        Pose2D::new(-20.0, -20.0, 0.0),
        CELLS,
        CELLS,
        vec![mage_sim::Cell::Free; CELLS * CELLS],
        Some(Pose2D::identity()),
    )
}

/// A `GridMap` of ROS occupancy values (bottom row first), drawn as RViz draws maps, its
/// bottom-left corner at `origin` ([x_m, y_m, z_m]).
fn ros_grid_map(
    cells: Vec<u8>,
    [width, height]: [usize; 2],
    resolution_m: f64,
    origin: [f64; 3],
) -> rerun::GridMap {
    rerun::GridMap::new(
        cells,
        rerun::components::ImageFormat::from_color_model(
            [width as u32, height as u32],
            rerun::ColorModel::L,
            rerun::ChannelDatatype::U8,
        ),
        resolution_m as f32,
    )
    .with_translation(origin.map(|coordinate| coordinate as f32))
    .with_colormap(rerun::components::Colormap::RvizMap)
}

/// A pose's trail, in stretches of [`TRAIL_SEGMENT_POINTS`] points, each its own entity
/// `<pose>/trail/<k>`. A stretch starts at the last point of the one before, so the line
/// is unbroken.
struct Trail {
    path: String,
    colour: rerun::Color,
    stretch: usize,
    points: Vec<[f32; 3]>,
}

impl Trail {
    /// The trail of one of [`POSES`], in its colour.
    fn of((pose, colour): (&str, [u8; 3])) -> Self {
        Self {
            path: format!("{pose}/trail"),
            colour: rerun::Color::from_rgb(colour[0], colour[1], colour[2]),
            stretch: 0,
            points: Vec::with_capacity(TRAIL_SEGMENT_POINTS + 1),
        }
    }

    /// Adds `point` and logs the stretch it belongs to.
    fn extend(&mut self, stream: &rerun::RecordingStream, point: [f32; 3]) {
        // The first stretch has no point carried over from a previous one.
        let carried = usize::from(self.stretch > 0);
        if self.points.len() >= TRAIL_SEGMENT_POINTS + carried {
            let last = self.points.last().copied();
            self.points.clear();
            self.points.extend(last);
            self.stretch += 1;
        }
        self.points.push(point);
        warn_on_error(stream.log(
            format!("{}/{}", self.path, self.stretch),
            &rerun::LineStrips3D::new([self.points.as_slice()]).with_colors([self.colour]),
        ));
    }
}

/// The grid as ROS occupancy values (0 to 100, 255 unknown), kept between snapshots:
/// a snapshot converts only the blocks of cells that changed since the last one, since
/// in five seconds a run touches a small part of its map.
struct GridView {
    units: Vec<i8>,
    ros: Vec<u8>,
    /// The ROS value of each log-odds, by the cell's byte.
    table: [u8; 256],
}

impl Default for GridView {
    fn default() -> Self {
        let mut table = [0u8; 256];
        for units in i8::MIN..=i8::MAX {
            table[usize::from(units.to_le_bytes()[0])] = if units == 0 {
                255
            } else {
                (mage_grid::units_to_probability(units) * 100.0).round() as u8
            };
        }
        Self {
            units: Vec::new(),
            ros: Vec::new(),
            table,
        }
    }
}

impl GridView {
    /// Cells compared and converted together.
    const BLOCK_CELLS: usize = 64;

    fn ros_values(&mut self, units: &[i8]) -> &[u8] {
        let table = self.table;
        let convert = |source: &[i8], out: &mut [u8]| {
            for (out, &units) in out.iter_mut().zip(source) {
                *out = table[usize::from(units.to_le_bytes()[0])];
            }
        };
        if self.units.len() == units.len() {
            for ((known, ros), source) in self
                .units
                .chunks_mut(Self::BLOCK_CELLS)
                .zip(self.ros.chunks_mut(Self::BLOCK_CELLS))
                .zip(units.chunks(Self::BLOCK_CELLS))
            {
                if known != source {
                    known.copy_from_slice(source);
                    convert(source, ros);
                }
            }
        } else {
            // A first snapshot, or a grid of another size.
            self.units = units.to_vec();
            self.ros = vec![0; units.len()];
            convert(units, &mut self.ros);
        }
        &self.ros
    }
}

/// The values gathered for [`Painter::send_columns`], by entity.
struct Columns {
    /// One column per sonar transducer.
    cones: Vec<ConeColumn>,
    /// One column per entry of [`POSES`].
    poses: Vec<PoseColumn>,
    /// Plotted values, by entity path.
    scalars: std::collections::BTreeMap<String, ScalarColumn>,
    /// Values gathered since the last send, and for how long (wall time).
    gathered: usize,
    age: BatchAge,
}

#[derive(Default)]
struct ConeColumn {
    times_s: Vec<f64>,
    outlines: Vec<Vec<[f32; 3]>>,
    colours: Vec<rerun::Color>,
}

#[derive(Default)]
struct PoseColumn {
    times_s: Vec<f64>,
    positions: Vec<[f32; 3]>,
    /// The heading arrow, from the position.
    headings: Vec<[f32; 3]>,
}

#[derive(Default)]
struct ScalarColumn {
    times_s: Vec<f64>,
    values: Vec<f64>,
}

impl Columns {
    fn new(transducers: usize) -> Self {
        Self {
            cones: (0..transducers).map(|_| ConeColumn::default()).collect(),
            poses: POSES.iter().map(|_| PoseColumn::default()).collect(),
            scalars: std::collections::BTreeMap::new(),
            gathered: 0,
            age: BatchAge::new(COLUMN_SEND_PERIOD),
        }
    }

    fn scalar(&mut self, path: &str, now: Stamp, value: f64) {
        let column = match self.scalars.get_mut(path) {
            Some(column) => column,
            None => self.scalars.entry(path.to_owned()).or_default(),
        };
        column.times_s.push(now.as_secs_f64());
        column.values.push(value);
        self.gathered += 1;
    }

    /// Whether the gathered values are due: [`COLUMN_SEND_VALUES`] of them, or the first
    /// gathered [`COLUMN_SEND_PERIOD`] ago.
    fn send_is_due(&mut self) -> bool {
        self.gathered > 0 && (self.gathered >= COLUMN_SEND_VALUES || self.age.is_old())
    }
}

fn point(pose: &Pose2D) -> [f32; 3] {
    [pose.x_m as f32, pose.y_m as f32, 0.0]
}

#[cfg(test)]
mod tests {
    use super::{Draw, Gather, GridView, Viz};
    use std::time::Duration;

    fn gathered(gather: &mut Gather, count: usize) {
        for _ in 0..count {
            gather.push(Duration::ZERO, Draw::Mode("wander".to_owned()));
        }
    }

    #[test]
    fn the_gatherer_takes_each_sonar_reading_once_and_the_bumpers_when_they_matter() {
        use mage_robot::{BumperReading, RangeReading, RobotState};
        use tokio::sync::watch;
        let (state_sender, state) = watch::channel(RobotState::default());
        // Held, so that the mode's channel stays open.
        let (_mode_sender, mode) = watch::channel(mage_planner::CurrentMode::default());
        let mut sources = super::Sources {
            state,
            truth: Some(watch::channel(mage_sim::GroundTruth::default()).1),
            symbols: watch::channel(mage_schema::MiddleSymbols::default()).1,
            mode,
            periods: watch::channel(mage_schema::PeriodTable::default()).1,
            schema_stats: watch::channel(mage_schema::SchedulerStats::default()).1,
            maps: None,
            rings: None,
            landmarks: None,
        };
        let sonar = |index, stamp_ms| RangeReading {
            index,
            range_m: Some(1.0),
            stamp: Duration::from_millis(stamp_ms),
        };
        let sonar_count = |gather: &Gather| {
            let sonar = |drawn: &&super::Drawn| matches!(drawn.what, Draw::Sonar { .. });
            gather.batch.iter().filter(sonar).count()
        };
        let bumper_count = |gather: &Gather| {
            let bumpers = |drawn: &&super::Drawn| matches!(drawn.what, Draw::Bumpers { .. });
            gather.batch.iter().filter(bumpers).count()
        };
        let mut gather = Gather::new();
        let start = mage_robot::Pose2D::identity();
        state_sender.send_modify(|state| {
            state.set_sonar(sonar(0, 10));
            state.set_sonar(sonar(1, 20));
        });
        gather.look(&mut sources, start, Duration::from_millis(20));
        assert_eq!(sonar_count(&gather), 2);
        assert_eq!(
            bumper_count(&gather),
            1,
            "the first look draws the bumpers, pressed or not"
        );
        gather.look(&mut sources, start, Duration::from_millis(30));
        assert_eq!(sonar_count(&gather), 2, "no reading is drawn twice");
        assert_eq!(
            bumper_count(&gather),
            1,
            "none pressed, as before: nothing to draw"
        );
        state_sender.send_modify(|state| {
            state.set_sonar(sonar(1, 40));
            state.set_bumper(BumperReading {
                index: 2,
                pressed: true,
                stamp: Duration::from_millis(40),
            });
        });
        gather.look(&mut sources, start, Duration::from_millis(40));
        assert_eq!(sonar_count(&gather), 3);
        assert_eq!(bumper_count(&gather), 2);
        let last_bumpers = gather
            .batch
            .iter()
            .rev()
            .find_map(|drawn| match &drawn.what {
                Draw::Bumpers { pressed, .. } => Some(pressed.clone()),
                _ => None,
            });
        assert_eq!(last_bumpers, Some(vec![2]));
        // After a lost batch the next look draws the bumpers and the mode again.
        let modes = |gather: &Gather| {
            let mode = |drawn: &&super::Drawn| matches!(drawn.what, Draw::Mode(_));
            gather.batch.iter().filter(mode).count()
        };
        state_sender.send_modify(|state| {
            state.set_bumper(BumperReading {
                index: 2,
                pressed: false,
                stamp: Duration::from_millis(50),
            });
        });
        gather.look(&mut sources, start, Duration::from_millis(50));
        gather.look(&mut sources, start, Duration::from_millis(60));
        let (bumpers_before, modes_before) = (bumper_count(&gather), modes(&gather));
        gather.redraw = true;
        gather.look(&mut sources, start, Duration::from_millis(70));
        assert_eq!(bumper_count(&gather), bumpers_before + 1);
        assert_eq!(modes(&gather), modes_before + 1);
        assert!(!gather.redraw);
    }

    #[test]
    fn a_view_that_is_behind_drops_and_counts_and_one_that_ended_is_let_go() {
        let (inbox, mut batches) = tokio::sync::mpsc::channel(1);
        let mut viz = Viz {
            inbox: Some(inbox),
            painter: None,
            dropped: 0,
        };
        let mut gather = Gather::new();
        gathered(&mut gather, 3);
        viz.hand_over(&mut gather);
        assert!(gather.batch.is_empty());
        gathered(&mut gather, 2);
        viz.hand_over(&mut gather);
        assert_eq!(viz.dropped, 2, "the inbox was full");
        assert!(gather.redraw, "what the lost batch changed is drawn again");
        assert_eq!(batches.try_recv().map(|batch| batch.len()).ok(), Some(3));
        drop(batches);
        gathered(&mut gather, 1);
        viz.hand_over(&mut gather);
        assert!(viz.inbox.is_none(), "the view's thread has ended");
        assert_eq!(viz.dropped, 2);
    }

    #[test]
    fn the_grid_view_updates_changed_blocks_to_what_a_full_conversion_gives() {
        let mut units: Vec<i8> = (0..1000)
            .map(|cell| ((cell * 37) % 256) as u8 as i8)
            .collect();
        let mut view = GridView::default();
        let first = view.ros_values(&units).to_vec();
        assert_eq!(first[0], 255, "zero log-odds is unknown");
        assert!(first.iter().all(|&value| value <= 100 || value == 255));
        // Occupied evidence reads above 50, free evidence below.
        let occupied = units
            .iter()
            .position(|&cell| cell > 40)
            .expect("an occupied cell");
        let free = units
            .iter()
            .position(|&cell| cell < -40)
            .expect("a free cell");
        assert!(first[occupied] > 50 && first[free] < 50);
        units[5] = 90;
        units[700] = -90;
        units[999] = 0;
        let updated = view.ros_values(&units).to_vec();
        let full = GridView::default().ros_values(&units).to_vec();
        assert_eq!(updated, full);
        assert_ne!(updated, first);
        // A grid of another size starts over.
        assert_eq!(view.ros_values(&units[..10]), &full[..10]);
    }
}
