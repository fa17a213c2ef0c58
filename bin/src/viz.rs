//! The Rerun view of a run, on two sides. On the run's thread, one task wakes at each
//! change of what it watches (a `select!` over the channels) and hands what it read, as
//! it read it ([`Draw`]), to a thread of the view's own (`rerun-view`): at each wake for a
//! live viewer, in batches of [`FILE_BATCH`] things for a file. That thread does the rest:
//! the geometry of cones and bumpers, the grid's ROS values, the trails, and every call
//! into Rerun, the frequent values in columns ([`Columns`]). The run's thread so pays for
//! its reads, not for the view. Everything on the timeline is logged from that one
//! thread, so the per-thread current time of the Rerun SDK is set and used there, with
//! nothing in between.
//!
//! A saved recording (`--rrd`) is whole: when the view's thread is [`VIEW_BACKLOG`]
//! batches behind, the run's thread waits for it, which under paused time stands the run
//! still (time cannot advance while its only thread is blocked). A live viewer
//! (`--connect`, `--spawn`) must not stall the robot: what it has no room for is dropped,
//! counted, and warned of.
//!
//! Entity tree (metres, in the `map` frame; each child of `world` carries a static flip
//! of y, as Rerun's 2D view points y down):
//! - `world/floorplan`: the simulator's floor plan, a `GridMap` (static), drawn lowest;
//! - `world/grid`: the evidence grid, a `GridMap` of ROS values (0 free … 100 occupied,
//!   255 unknown), every [`MAP_LOG_PERIOD`], over the floor plan;
//! - `world/topo/nodes`, `…/edges`, `…/blocked_edges` (red), `…/base`: the topological
//!   map; `world/topo/path`: the goal's planned route;
//! - `world/rings/true` (where the rings lie), `…/known` (where the robot believes it
//!   dropped them), `…/sightings` (perceived positions: green accepted, red rejected);
//! - `world/corrections`: each correction as an arrow from the old estimate to the new;
//! - `world/robot/truth`, `…/odometry`, `…/estimate` (the middle layer's, odometry
//!   corrected): points of the body's radius, with the heading as an arrow `…/heading`,
//!   every [`POSE_LOG_PERIOD`], over everything else; their trails, a point a second, in
//!   line strips `…/trail/<k>` of [`TRAIL_SEGMENT_POINTS`] points, so that each log
//!   carries only the newest stretch and an hour's recording grows with the hour, not its
//!   square; `world/robot/estimate/covariance`: the 2σ ellipse of the estimate's position,
//!   with `ekf` and `slam`;
//! - `world/robot/sonar/<k>`: each sonar cone at its firing time (its edges and its arc at
//!   the echo range, or dimmed at the maximum range for no echo);
//! - `world/robot/bumpers`: the pressed bumper panels, when they change;
//! - `camera/image` (every [`CAMERA_LOG_PERIOD`]), `camera/image/blob` (the ring seen);
//! - `planner/mode` (`StateChange` lanes) and `planner/log` (a line at each change);
//!   `planner/periods/<schema>` ("1000 ms", "off") and `robot/streams/<stream>` (fresh,
//!   late, silent, unknown) as lanes too;
//! - `plots/pose_error`, `plots/heading_error` (the estimate against the truth),
//!   `plots/correction_m`, `plots/schema_lateness/<schema>` (p99, ms) and
//!   `plots/schema_runs/<schema>`.
//!
//! The default blueprint shows the map top-down (2D) on the left; on the right the
//! camera, the lanes, the error plots, the lateness plots and the planner's log; with the
//! timeline `sim_time` (seconds of the run's clock) selected.

use crate::VizTarget;
use crate::run::{RunError, watch_changed};
use crate::stack::{LandmarkEvents, MapSnapshot};
use mage_planner::CurrentMode;
use mage_robot::{Pose2D, RobotProfile, RobotState, RunClock, Stamp};
use mage_schema::{MiddleSymbols, PeriodTable, SchedulerStats};
use mage_sim::{GroundTruth, World};
use std::sync::mpsc::{SyncSender, TrySendError};
use std::time::Duration;
use tokio::sync::{mpsc, watch};
use tokio_util::sync::CancellationToken;

const TIMELINE: &str = "sim_time";
/// A trail gets a point this often: its newest stretch is re-logged whole.
const TRAIL_PERIOD: Duration = Duration::from_secs(1);
/// Points in each stretch of a trail before the next begins (a minute of them).
pub const TRAIL_SEGMENT_POINTS: usize = 60;
/// The poses are drawn this often rather than at each of the base's 32 ticks a second.
pub const POSE_LOG_PERIOD: Duration = Duration::from_millis(200);
/// The poses drawn, with their colours.
const POSES: [(&str, [u8; 3]); 3] = [
    ("world/robot/truth", [0, 160, 0]),
    ("world/robot/odometry", [200, 40, 40]),
    ("world/robot/estimate", [40, 90, 220]),
];
/// The children of `world`, each flipped in y (the front page).
const MAP_LAYERS: [&str; 6] = ["floorplan", "grid", "topo", "rings", "corrections", "robot"];
/// Draw orders, bottom up: the floor plan, the grid (see-through, so that the floor plan
/// shows), the lines (20) and points (30) of the graph, rings and cones, the robot.
const FLOOR_ORDER: f32 = -20.0;
const GRID_ORDER: f32 = -10.0;
const GRID_OPACITY: f32 = 0.7;
const ROBOT_ORDER: f32 = 40.0;
/// The grid and the graph are logged whole (a 30 m grid is 360 000 cells), so seldom:
/// at the pace the MCAP recording keeps them ([`crate::record::MAP_RECORD_PERIOD`]).
pub const MAP_LOG_PERIOD: Duration = crate::record::MAP_RECORD_PERIOD;
/// A camera frame is 57 kB at 160 × 120; the camera takes five a second, the view one.
pub const CAMERA_LOG_PERIOD: Duration = Duration::from_secs(1);
/// Batches the view's thread may fall behind by: for a live viewer, which hands over at
/// each wake (a few things each), about half a minute of a real-time run.
const VIEW_BACKLOG: usize = 1024;
/// Things in each batch of a saved recording.
const FILE_BATCH: usize = 1024;
/// Batches of landmark events the view's queue holds (one per scheduler refresh).
const LANDMARK_BATCHES: usize = 1024;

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
    pub landmarks: Option<mpsc::Receiver<LandmarkEvents>>,
}

/// The view of a run: the Rerun stream lives on a thread of its own, which builds and
/// logs everything; the run's thread only hands it what it read.
pub struct Viz {
    /// To the view's thread; `None` once that thread has ended. Std's bounded channel,
    /// whose blocking `send` is how a saved recording waits.
    inbox: Option<SyncSender<Batch>>,
    /// Whether a full inbox is waited for (a saved recording) rather than dropped.
    lossless: bool,
    /// What was read since the last hand-over, and how much makes one: a live viewer
    /// takes each wake's at once; a file, which nobody watches as it grows, in
    /// [`FILE_BATCH`]es, as each hand-over wakes the view's thread (at each wake, a
    /// saved ten-minute run took a fifth more wall time).
    batch: Batch,
    batch_len: usize,
    /// The view's thread; it flushes the stream as it ends.
    painter: Option<std::thread::JoinHandle<()>>,
    /// Things not drawn because a live viewer's thread was [`VIEW_BACKLOG`] batches behind.
    dropped: usize,
}

/// Things to draw, each at its time on the run's clock.
type Batch = Vec<(Stamp, Draw)>;

/// What the run's thread read: the view's thread does the geometry and the logging.
enum Draw {
    /// Each of [`POSES`], in its order, every [`POSE_LOG_PERIOD`] (no truth on a robot).
    Poses([Option<Pose2D>; 3]),
    /// The estimate and its covariance (x, y, θ), with the poses, where the localization
    /// keeps one (`ekf`, `slam`).
    Covariance(Pose2D, [[f64; 3]; 3]),
    /// A sonar reading that fired since the last look, with the pose to draw its cone at:
    /// the true pose (the sensors sit on the real robot), or else the robot's estimate.
    Sonar(mage_robot::RangeReading, Pose2D),
    /// The pressed bumpers (the profile's panel indices), at that pose too.
    Bumpers(Vec<usize>, Pose2D),
    TrueRings(Vec<mage_sim::PlacedRing>),
    Landmarks(LandmarkEvents),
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

/// The `sigmas`-σ ellipse of the position block of `covariance` around `estimate`, as a
/// closed line of 33 points.
fn covariance_ellipse(estimate: &Pose2D, covariance: &[[f64; 3]; 3], sigmas: f64) -> Vec<[f32; 2]> {
    let (a, b, c) = (covariance[0][0], covariance[0][1], covariance[1][1]);
    // The eigenvalues and the major axis's direction of [[a, b], [b, c]].
    let mean = (a + c) / 2.0;
    let spread = ((a - c) / 2.0).hypot(b);
    let major = (mean + spread).max(0.0).sqrt() * sigmas;
    let minor = (mean - spread).max(0.0).sqrt() * sigmas;
    let angle = 0.5 * (2.0 * b).atan2(a - c);
    let (sin, cos) = angle.sin_cos();
    (0..=32)
        .map(|k| {
            let t = std::f64::consts::TAU * f64::from(k) / 32.0;
            let (u, v) = (major * t.cos(), minor * t.sin());
            xy((
                estimate.x_m + cos * u - sin * v,
                estimate.y_m + sin * u + cos * v,
            ))
        })
        .collect()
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
/// then every send blocks, and with it the view's thread, and the stream's end. Here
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
        let failed = || Err(RunError::Viz("the Rerun stream could not be opened".into()));
        let stream = opened.unwrap_or_else(failed)?;
        let lossless = matches!(target, VizTarget::Save(_));
        Self::start(stream, world, profile, lossless, VIEW_BACKLOG).map(Some)
    }

    /// Logs the static world to `stream` and starts the view's thread on it.
    fn start(
        stream: rerun::RecordingStream,
        world: &World,
        profile: &RobotProfile,
        lossless: bool,
        backlog: usize,
    ) -> Result<Self, RunError> {
        let painter = Painter {
            stream: Stream(stream),
            profile: profile.clone(),
            trails: POSES.map(Trail::of),
            last_sighting: None,
            columns: Columns::default(),
        };
        painter.log_world(world);
        let (inbox, batches) = std::sync::mpsc::sync_channel(backlog);
        let thread = std::thread::Builder::new()
            .name("rerun-view".to_owned())
            .spawn(move || painter.paint(&batches))
            .map_err(|error| RunError::Viz(format!("no thread for the view: {error}")))?;
        Ok(Self {
            inbox: Some(inbox),
            lossless,
            batch: Vec::new(),
            batch_len: if lossless { FILE_BATCH } else { 1 },
            painter: Some(thread),
            dropped: 0,
        })
    }

    /// Hands the view's thread what changed, at each change, until shutdown; then waits
    /// for that thread to log the rest and flush the stream.
    pub async fn run(mut self, mut sources: Sources, clock: RunClock, shutdown: CancellationToken) {
        let mut gather = Gather {
            start: sources.symbols.borrow().map_from_odom,
            ..Gather::default()
        };
        sources.mode.mark_changed();
        sources.periods.mark_changed();
        if let Some(rings) = sources.rings.as_mut() {
            rings.mark_changed();
        }
        let mut landmarks = sources.landmarks.take();
        loop {
            // A closed channel's branch fails its pattern and sits out the round; the
            // shutdown's never does, so one is always left.
            let drawn = tokio::select! {
                biased;
                () = shutdown.cancelled() => break,
                Some(events) = recv(&mut landmarks) => vec![Draw::Landmarks(events)],
                Ok(()) = sources.state.changed() => gather.look(&sources, clock.now()),
                Ok(()) = sources.mode.changed() => {
                    vec![Draw::Mode(sources.mode.borrow_and_update().mode.clone())]
                }
                Ok(()) = sources.periods.changed() => {
                    vec![Draw::Periods(sources.periods.borrow_and_update().clone())]
                }
                Ok(()) = watch_changed(sources.maps.as_mut()) => {
                    latest(&mut sources.maps).flatten().map(Draw::Maps).into_iter().collect()
                }
                Ok(()) = watch_changed(sources.rings.as_mut()) => {
                    latest(&mut sources.rings).map(Draw::TrueRings).into_iter().collect()
                }
            };
            let now = clock.now();
            self.batch.extend(drawn.into_iter().map(|what| (now, what)));
            if self.batch.len() >= self.batch_len {
                self.hand_over();
            }
        }
        let now = clock.now();
        let rest = std::iter::from_fn(|| landmarks.as_mut()?.try_recv().ok());
        self.batch
            .extend(rest.map(|events| (now, Draw::Landmarks(events))));
        self.hand_over();
        if self.dropped > 0 {
            tracing::warn!(
                "rerun: the viewer fell behind and left {} things undrawn; a saved recording \
                 (--rrd) and the MCAP one (--mcap) keep everything",
                self.dropped
            );
        }
        // The inbox closed, the view's thread draws what it holds and flushes the stream,
        // waited for off the runtime so that the other tasks' ends (a driver stopping the
        // motors) go on meanwhile.
        drop(self.inbox.take());
        if let Some(painter) = self.painter.take() {
            let joined = tokio::task::spawn_blocking(move || painter.join()).await;
            if !matches!(joined, Ok(Ok(()))) {
                tracing::warn!("rerun: the view's thread panicked; the recording may be short");
            }
        }
    }

    /// Sends the batch to the view's thread: a saved recording waits for room (blocking
    /// the run's thread: the front page says why), a live viewer drops.
    fn hand_over(&mut self) {
        let batch = std::mem::take(&mut self.batch);
        let Some(inbox) = self.inbox.as_ref().filter(|_| !batch.is_empty()) else {
            return;
        };
        let sent = if self.lossless {
            inbox
                .send(batch)
                .map_err(|error| TrySendError::Disconnected(error.0))
        } else {
            inbox.try_send(batch)
        };
        match sent {
            Ok(()) => {}
            Err(TrySendError::Full(lost)) => {
                if self.dropped == 0 {
                    tracing::warn!(
                        "rerun: the viewer is behind the run; it drops what it cannot draw"
                    );
                }
                self.dropped += lost.len();
            }
            Err(TrySendError::Disconnected(_)) => {
                tracing::warn!("rerun: the view's thread has ended; the run goes on without it");
                self.inbox = None;
            }
        }
    }
}

impl Drop for Viz {
    /// A view dropped before [`Viz::run`] ended (its run failed): the view's thread logs
    /// what it was handed and flushes the stream first, so a saved recording is complete.
    fn drop(&mut self) {
        self.hand_over();
        drop(self.inbox.take());
        if let Some(painter) = self.painter.take()
            && painter.join().is_err()
        {
            tracing::warn!("rerun: the view's thread panicked; the recording may be short");
        }
    }
}

/// The next landmark events; pends for ever without a channel.
async fn recv(events: &mut Option<mpsc::Receiver<LandmarkEvents>>) -> Option<LandmarkEvents> {
    match events {
        Some(events) => events.recv().await,
        None => std::future::pending().await,
    }
}

fn latest<T: Clone>(receiver: &mut Option<watch::Receiver<T>>) -> Option<T> {
    Some(receiver.as_mut()?.borrow_and_update().clone())
}

/// What the run's thread keeps between looks at the state.
#[derive(Default)]
struct Gather {
    /// The map pose odometry started at.
    start: Pose2D,
    /// The stamp of each sonar slot's last drawn reading.
    last_sonar: Vec<Option<Stamp>>,
    /// Whether no bumper was pressed at the last look (`None` before the first).
    none_pressed: Option<bool>,
    streams: Option<[mage_robot::StreamState; 5]>,
    next_pose: Stamp,
    next_camera: Stamp,
    next_trail: Stamp,
}

impl Gather {
    /// What is new in the state since the last look.
    fn look(&mut self, sources: &Sources, now: Stamp) -> Vec<Draw> {
        let mut drawn = Vec::new();
        // Read in place: a copy of the state per change would cost the run more than the
        // view.
        let state = sources.state.borrow();
        let truth = sources.truth.as_ref().map(|truth| truth.borrow().pose);
        let map_from_odom = sources.symbols.borrow().map_from_odom;
        let odometry = state.odometry.map(|odometry| odometry.pose_in_odom);
        let odometry = odometry.unwrap_or_else(Pose2D::identity);
        let estimate = map_from_odom.compose(&odometry);
        let poses = [truth, Some(self.start.compose(&odometry)), Some(estimate)];
        let pose = truth.unwrap_or(estimate);
        if now >= self.next_pose {
            self.next_pose = now + POSE_LOG_PERIOD;
            drawn.push(Draw::Poses(poses));
            if let Some(covariance) = sources.symbols.borrow().pose_covariance {
                drawn.push(Draw::Covariance(estimate, covariance));
            }
        }
        if now >= self.next_camera
            && let Some(frame) = &state.camera
        {
            self.next_camera = now + CAMERA_LOG_PERIOD;
            drawn.push(Draw::Camera(frame.clone()));
        }
        // Each reading is drawn once, when its stamp is new (the recorder's rule too).
        self.last_sonar
            .resize(state.sonar.len().max(self.last_sonar.len()), None);
        for (reading, seen) in state.sonar.iter().zip(&mut self.last_sonar) {
            if let Some(reading) = reading
                && *seen != Some(reading.stamp)
            {
                *seen = Some(reading.stamp);
                drawn.push(Draw::Sonar(*reading, pose));
            }
        }
        let pressed: Vec<usize> = state.pressed_bumpers().collect();
        // Positions move with the robot; what changes the picture is which are pressed.
        if !(self.none_pressed == Some(true) && pressed.is_empty()) {
            self.none_pressed = Some(pressed.is_empty());
            drawn.push(Draw::Bumpers(pressed, pose));
        }
        let streams = state.streams.named().map(|(_, health)| health.state);
        if self.streams != Some(streams) {
            self.streams = Some(streams);
            drawn.push(Draw::Streams(streams));
        }
        if now >= self.next_trail {
            self.next_trail = now + TRAIL_PERIOD;
            let stats = sources.schema_stats.borrow();
            let schemas = stats.schemas.iter();
            let schemas =
                schemas.map(|schema| (schema.name, schema.run_count, schema.lateness_p99));
            let schemas = schemas.collect();
            drawn.push(Draw::Second { poses, schemas });
        }
        drawn
    }
}

/// The stream and what the view's thread keeps between batches.
struct Painter {
    stream: Stream,
    profile: RobotProfile,
    /// One for each of [`POSES`].
    trails: [Trail; 3],
    last_sighting: Option<mage_landmark::SightingRecord>,
    columns: Columns,
}

/// Values by entity, each a row at its own time, to go in one `send_columns`.
type Column<T> = std::collections::BTreeMap<String, (Vec<f64>, Vec<T>)>;

/// What comes every tick or every second (cones, poses, plotted values), gathered and sent
/// as columns every [`COLUMN_SEND_PERIOD`] of wall time or [`COLUMN_SEND_VALUES`] values:
/// a log call per value costs Rerun's batcher a row each, half as much CPU again for a
/// saved ten-minute run (1.4 s of it against 1.0 s).
#[derive(Default)]
struct Columns {
    /// When the first batch since the last send came (wall time), and its things since.
    since: Option<std::time::Instant>,
    gathered: usize,
    points: Column<[f32; 2]>,
    /// Each arrow's origin and vector.
    arrows: Column<([f32; 2], [f32; 2])>,
    strips: Column<(Vec<[f32; 2]>, rerun::Color)>,
    scalars: Column<f64>,
}

/// Wall time, not run time: a live viewer sees each value within it, and a run under
/// paused time sends a few long columns.
const COLUMN_SEND_PERIOD: Duration = Duration::from_millis(250);
const COLUMN_SEND_VALUES: usize = 4096;

fn push<T>(column: &mut Column<T>, path: &str, at: Stamp, value: T) {
    let (times_s, values) = match column.get_mut(path) {
        Some(column) => column,
        None => column.entry(path.to_owned()).or_default(),
    };
    times_s.push(at.as_secs_f64());
    values.push(value);
}

fn send<C>(
    stream: &rerun::RecordingStream,
    path: &str,
    times_s: Vec<f64>,
    columns: rerun::SerializationResult<C>,
) where
    C: IntoIterator<Item = rerun::SerializedComponentColumn>,
{
    let times = rerun::TimeColumn::new_duration_secs(TIMELINE, times_s);
    match columns {
        Ok(columns) => warn_on_error(stream.send_columns(path, [times], columns)),
        Err(error) => tracing::warn!("rerun: {path} not sent: {error}"),
    }
}

fn rgb([red, green, blue]: [u8; 3]) -> rerun::Color {
    rerun::Color::from_rgb(red, green, blue)
}

fn point(pose: &Pose2D) -> [f32; 2] {
    [pose.x_m as f32, pose.y_m as f32]
}

fn xy((x_m, y_m): (f64, f64)) -> [f32; 2] {
    [x_m as f32, y_m as f32]
}

impl Painter {
    /// Draws every batch the run's thread hands over, in order, until it closes the
    /// inbox. The stream flushes as it drops.
    #[allow(
        clippy::disallowed_methods,
        reason = "how long the view holds its values is a matter of wall time"
    )]
    fn paint(mut self, batches: &std::sync::mpsc::Receiver<Batch>) {
        let mut time = None;
        while let Ok(batch) = batches.recv() {
            let columns = &mut self.columns;
            let since = *columns.since.get_or_insert_with(std::time::Instant::now);
            columns.gathered += batch.len();
            for (at, what) in batch {
                if time.replace(at) != Some(at) {
                    self.stream.0.set_duration_secs(TIMELINE, at.as_secs_f64());
                }
                self.draw(at, what);
            }
            let full = self.columns.gathered >= COLUMN_SEND_VALUES;
            if full || since.elapsed() >= COLUMN_SEND_PERIOD {
                self.send_columns();
            }
        }
        self.send_columns();
    }

    fn send_columns(&mut self) {
        let columns = std::mem::take(&mut self.columns);
        let (points, arrows, strips) = (columns.points, columns.arrows, columns.strips);
        let stream = &self.stream.0;
        for (path, (times_s, points)) in points {
            let points = rerun::Points2D::update_fields().with_positions(points);
            send(stream, &path, times_s, points.columns_of_unit_batches());
        }
        for (path, (times_s, arrows)) in arrows {
            let (origins, vectors): (Vec<_>, Vec<_>) = arrows.into_iter().unzip();
            let arrows = rerun::Arrows2D::update_fields()
                .with_origins(origins)
                .with_vectors(vectors);
            send(stream, &path, times_s, arrows.columns_of_unit_batches());
        }
        for (path, (times_s, strips)) in strips {
            let (strips, colours): (Vec<_>, Vec<_>) = strips.into_iter().unzip();
            let strips = rerun::LineStrips2D::update_fields()
                .with_strips(strips)
                .with_colors(colours);
            send(stream, &path, times_s, strips.columns_of_unit_batches());
        }
        for (path, (times_s, values)) in columns.scalars {
            let values = rerun::Scalars::new(values);
            send(stream, &path, times_s, values.columns_of_unit_batches());
        }
    }

    fn log(&self, path: impl Into<rerun::EntityPath>, what: &impl rerun::AsComponents) {
        warn_on_error(self.stream.0.log(path, what));
    }

    /// Points of one size and colour.
    fn points(
        &self,
        path: &str,
        at: impl IntoIterator<Item = [f32; 2]>,
        radius: f32,
        colour: [u8; 3],
    ) {
        let points = rerun::Points2D::new(at).with_radii([radius]);
        self.log(path, &points.with_colors([rgb(colour)]));
    }

    /// Line strips of one colour.
    fn strips(&self, path: &str, strips: Vec<Vec<[f32; 2]>>, colour: [u8; 3]) {
        let strips = rerun::LineStrips2D::new(strips).with_colors([rgb(colour)]);
        self.log(path, &strips);
    }

    fn draw(&mut self, at: Stamp, what: Draw) {
        match what {
            Draw::Poses(poses) => {
                let length = self.profile.body_radius_m * 1.5;
                for (pose, (path, _)) in poses.iter().zip(POSES) {
                    let Some(pose) = pose else { continue };
                    let (sin, cos) = pose.theta_rad.sin_cos();
                    let heading = (point(pose), xy((cos * length, sin * length)));
                    push(&mut self.columns.points, path, at, point(pose));
                    let path = format!("{path}/heading");
                    push(&mut self.columns.arrows, &path, at, heading);
                }
            }
            Draw::Covariance(estimate, covariance) => {
                let ellipse = covariance_ellipse(&estimate, &covariance, 2.0);
                self.strips(
                    "world/robot/estimate/covariance",
                    vec![ellipse],
                    [40, 90, 220],
                );
            }
            Draw::Sonar(reading, pose) => self.gather_cone(&reading, &pose),
            Draw::Bumpers(pressed, pose) => {
                let radius = self.profile.body_radius_m;
                let panels = pressed
                    .iter()
                    .filter_map(|&index| self.profile.bumpers.get(index));
                let rim = panels.map(|panel| {
                    let (sin, cos) = panel.heading_rad.sin_cos();
                    xy(pose.transform_point(cos * radius, sin * radius))
                });
                let rim: Vec<_> = rim.collect();
                self.points("world/robot/bumpers", rim, 0.05, [255, 0, 0]);
            }
            Draw::TrueRings(rings) => {
                let at = rings.iter().map(|ring| xy((ring.x_m, ring.y_m)));
                self.points("world/rings/true", at, 0.08, [0, 200, 60]);
            }
            Draw::Landmarks(events) => self.log_landmarks(&events),
            Draw::Camera(frame) => self.log_camera(&frame),
            Draw::Maps(maps) => self.log_maps(&maps),
            Draw::Mode(mode) => {
                self.log("planner/log", &rerun::TextLog::new(format!("mode: {mode}")));
                self.log("planner/mode", &rerun::StateChange::single(mode));
            }
            Draw::Streams(states) => {
                let names = mage_robot::StreamsHealth::default()
                    .named()
                    .map(|(name, _)| name);
                for (name, state) in names.iter().zip(states) {
                    // The state's name, lower case: "fresh", "late", "silent", "unknown".
                    let lane = rerun::StateChange::single(format!("{state:?}").to_lowercase());
                    self.log(format!("robot/streams/{name}"), &lane);
                }
            }
            Draw::Periods(table) => {
                for (name, period_ms) in table.iter() {
                    let text = match period_ms {
                        0 => "off".to_owned(),
                        period_ms => format!("{period_ms} ms"),
                    };
                    let lane = rerun::StateChange::single(text);
                    self.log(format!("planner/periods/{name}"), &lane);
                }
            }
            Draw::Second { poses, schemas } => {
                for (trail, pose) in self.trails.iter_mut().zip(&poses) {
                    if let Some(pose) = pose {
                        trail.extend(&self.stream.0, point(pose));
                    }
                }
                // Without a truth there is no error to plot, rather than zeros.
                let mut plot = |path: &str, value| {
                    push(&mut self.columns.scalars, path, at, value);
                };
                if let [Some(truth), _, Some(estimate)] = poses {
                    plot("plots/pose_error", estimate.distance_to(&truth));
                    plot(
                        "plots/heading_error",
                        truth.heading_difference(&estimate).abs(),
                    );
                }
                for (name, run_count, lateness_p99) in schemas {
                    plot(&format!("plots/schema_runs/{name}"), run_count as f64);
                    let lateness_ms = lateness_p99.as_secs_f64() * 1000.0;
                    plot(&format!("plots/schema_lateness/{name}"), lateness_ms);
                }
            }
        }
    }

    /// The static world: the map's flip, the floor plan, the robot's styles.
    fn log_world(&self, world: &World) {
        let log_static = |path: &str, what: &dyn rerun::AsComponents| {
            warn_on_error(self.stream.0.log_static(path, what));
        };
        for layer in MAP_LAYERS {
            let flip = rerun::Transform3D::from_scale([1.0, -1.0, 1.0]);
            log_static(&format!("world/{layer}"), &flip);
        }
        // ROS OccupancyGrid values; `occupancy_rows` starts at the bottom row, as GridMap does.
        let cells = world.occupancy_rows().flatten();
        let cells = cells
            .map(|cell| if cell.blocks() { 100 } else { 0 })
            .collect();
        let size = [world.width_cells(), world.height_cells()];
        let origin = world.origin();
        let floor = ros_grid_map(cells, size, world.resolution_m(), point(&origin));
        log_static("world/floorplan", &floor.with_draw_order(FLOOR_ORDER));
        // What is logged at each time is then only where they are.
        for (path, colour) in POSES {
            let body = rerun::Points2D::update_fields()
                .with_radii([self.profile.body_radius_m as f32])
                .with_colors([rgb(colour)]);
            log_static(path, &body.with_draw_order(ROBOT_ORDER));
            let heading = rerun::Arrows2D::update_fields().with_colors([rgb(colour)]);
            log_static(
                &format!("{path}/heading"),
                &heading.with_draw_order(ROBOT_ORDER + 1.0),
            );
        }
        let bumpers = rerun::Points2D::update_fields().with_draw_order(ROBOT_ORDER + 2.0);
        log_static("world/robot/bumpers", &bumpers);
    }

    fn log_landmarks(&mut self, events: &LandmarkEvents) {
        if let Some(sighting) = events.sightings.last() {
            self.last_sighting = Some(*sighting);
        }
        if let Some(known) = &events.known {
            let at = known.iter().copied().map(xy);
            self.points("world/rings/known", at, 0.06, [120, 255, 160]);
        }
        if !events.sightings.is_empty() {
            let sightings = events.sightings.iter();
            let at = sightings
                .clone()
                .map(|seen| xy((seen.perceived_x_m, seen.perceived_y_m)));
            let colours = sightings.map(|seen| match seen.outcome {
                mage_landmark::SightingOutcome::Rejected => rgb([230, 30, 30]),
                _ => rgb([30, 200, 30]),
            });
            let points = rerun::Points2D::new(at)
                .with_radii([0.03])
                .with_colors(colours);
            self.log("world/rings/sightings", &points);
        }
        if !events.corrections.is_empty() {
            let corrections = events.corrections.iter();
            let origins = corrections
                .clone()
                .map(|correction| point(&correction.old_estimate));
            let vectors = corrections.clone().map(|correction| {
                let (new, old) = (&correction.new_estimate, &correction.old_estimate);
                xy((new.x_m - old.x_m, new.y_m - old.y_m))
            });
            let arrows = rerun::Arrows2D::from_vectors(vectors).with_origins(origins);
            self.log(
                "world/corrections",
                &arrows.with_colors([rgb([255, 0, 255])]),
            );
            for correction in corrections {
                self.log(
                    "plots/correction_m",
                    &rerun::Scalars::single(correction.size().0),
                );
            }
        }
    }

    fn log_camera(&self, frame: &mage_robot::CameraFrame) {
        let (width, height) = frame.image.dimensions();
        let image = rerun::Image::from_rgb24(frame.image.as_raw().clone(), [width, height]);
        self.log("camera/image", &image);
        // The blob of this very frame, if the landmark schema saw a ring in it.
        let seen = self
            .last_sighting
            .filter(|seen| seen.frame_stamp == frame.stamp);
        let blob = seen.map(|seen| xy((seen.centroid_x_px, seen.centroid_y_px)));
        let radius = self
            .last_sighting
            .map_or(1.0, |seen| (seen.pixel_count as f32).sqrt());
        self.points("camera/image/blob", blob, radius, [255, 0, 255]);
    }

    fn log_maps(&self, maps: &MapSnapshot) {
        if let Some(grid) = &maps.grid {
            let geometry = grid.geometry();
            let table = ros_table();
            // Row 0 of the grid is its bottom row, as GridMap wants.
            let cells = grid
                .log_odds_units()
                .into_iter()
                .map(|units| table[usize::from(units.to_le_bytes()[0])])
                .collect();
            let size = [geometry.width_cells, geometry.height_cells];
            let origin = xy((geometry.origin_x_m, geometry.origin_y_m));
            let map = ros_grid_map(cells, size, geometry.resolution_m, origin);
            let map = map.with_draw_order(GRID_ORDER).with_opacity(GRID_OPACITY);
            self.log("world/grid", &map);
        }
        if let Some(topo) = &maps.topo {
            let graph = topo.graph();
            let nodes = graph.node_weights().map(|node| xy((node.x_m, node.y_m)));
            self.points("world/topo/nodes", nodes, 0.08, [230, 120, 0]);
            let (mut open, mut blocked) = (Vec::new(), Vec::new());
            for edge in graph.edge_indices() {
                let (Some((a, b)), Some(weight)) =
                    (graph.edge_endpoints(edge), graph.edge_weight(edge))
                else {
                    continue;
                };
                let strip = [&graph[a], &graph[b]]
                    .map(|node| xy((node.x_m, node.y_m)))
                    .to_vec();
                if weight.blocked {
                    &mut blocked
                } else {
                    &mut open
                }
                .push(strip);
            }
            self.strips("world/topo/edges", open, [230, 120, 0]);
            self.strips("world/topo/blocked_edges", blocked, [220, 0, 0]);
            if let Some(base) = topo.node(topo.base()) {
                let at = [xy((base.x_m, base.y_m))];
                self.points("world/topo/base", at, 0.14, [255, 60, 160]);
            }
        }
        let route = maps
            .route
            .iter()
            .map(|waypoint| xy((waypoint.x_m, waypoint.y_m)));
        self.strips("world/topo/path", vec![route.collect()], [40, 90, 220]);
    }

    /// The cone of one sonar reading, drawn at `pose` at the reading's own time (when it
    /// fired).
    fn gather_cone(&mut self, reading: &mage_robot::RangeReading, pose: &Pose2D) {
        let Some(transducer) = self.profile.sonar.get(reading.index) else {
            return;
        };
        let spec = &self.profile.sonar_spec;
        let sensor = pose.compose(&transducer.as_pose());
        let (range_m, colour) = match reading.range_m {
            Some(range_m) => (
                range_m,
                rerun::Color::from_unmultiplied_rgba(255, 200, 0, 200),
            ),
            None => (
                spec.max_range_m,
                rerun::Color::from_unmultiplied_rgba(120, 120, 120, 60),
            ),
        };
        let half_cone = spec.cone_rad / 2.0;
        let arc = (0..=8).map(|step| {
            let angle = sensor.theta_rad - half_cone + half_cone * f64::from(step) / 4.0;
            let (sin, cos) = angle.sin_cos();
            xy((sensor.x_m + cos * range_m, sensor.y_m + sin * range_m))
        });
        let outline: Vec<[f32; 2]> = [point(&sensor)]
            .into_iter()
            .chain(arc)
            .chain([point(&sensor)])
            .collect();
        let path = format!("world/robot/sonar/{}", reading.index);
        push(
            &mut self.columns.strips,
            &path,
            reading.stamp,
            (outline, colour),
        );
    }
}

/// The layout a first-time user sees: the map, top-down, on the left; the camera, the
/// lanes, the plots and the planner's log on the right; the run's own timeline.
fn default_blueprint() -> rerun::blueprint::Blueprint {
    use rerun::blueprint::{
        Blueprint, Horizontal, Spatial2DView, StateTimelineView, TextLogView, TimePanel,
        TimeSeriesView, Vertical,
    };
    let errors = [
        "/plots/pose_error",
        "/plots/heading_error",
        "/plots/correction_m",
    ];
    let lanes = ["/planner/mode", "/planner/periods/**", "/robot/streams/**"];
    let right = Vertical::new([
        Spatial2DView::new("camera").with_origin("camera").into(),
        StateTimelineView::new("mode, periods, streams")
            .with_contents(lanes)
            .into(),
        TimeSeriesView::new("pose error")
            .with_contents(errors)
            .into(),
        TimeSeriesView::new("schema lateness (ms)")
            .with_origin("plots/schema_lateness")
            .into(),
        TextLogView::new("planner").with_origin("planner").into(),
    ]);
    let map = Spatial2DView::new("map").with_origin("world").into();
    let right = right.with_row_shares([3.0, 3.0, 2.0, 2.0, 1.0]).into();
    Blueprint::new(Horizontal::new([map, right]).with_column_shares([3.0, 2.0]))
        .with_time_panel(TimePanel::new().with_timeline(TIMELINE))
}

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
    Option<mpsc::Receiver<LandmarkEvents>>,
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
    let free = vec![mage_sim::Cell::Free; CELLS * CELLS];
    let corner = Pose2D::new(-20.0, -20.0, 0.0);
    World::from_cells(
        "blank",
        0.1,
        corner,
        CELLS,
        CELLS,
        free,
        Some(Pose2D::identity()),
    )
}

/// The ROS occupancy value (0 to 100, 255 unknown) of each log-odds, by the cell's byte:
/// a lookup per cell makes a whole grid's conversion a fraction of a millisecond.
fn ros_table() -> [u8; 256] {
    std::array::from_fn(|byte| match i8::from_le_bytes([byte as u8]) {
        0 => 255,
        units => (mage_grid::units_to_probability(units) * 100.0).round() as u8,
    })
}

/// A `GridMap` of ROS occupancy values (bottom row first), drawn as RViz draws maps, its
/// bottom-left corner at `corner`.
fn ros_grid_map(
    cells: Vec<u8>,
    [width, height]: [usize; 2],
    cell_m: f64,
    [x, y]: [f32; 2],
) -> rerun::GridMap {
    let size = [width as u32, height as u32];
    let format = rerun::components::ImageFormat::from_color_model(
        size,
        rerun::ColorModel::L,
        rerun::ChannelDatatype::U8,
    );
    rerun::GridMap::new(cells, format, cell_m as f32)
        .with_translation([x, y, 0.0])
        .with_colormap(rerun::components::Colormap::RvizMap)
}

/// A pose's trail, in stretches of [`TRAIL_SEGMENT_POINTS`] points, each its own entity
/// `<pose>/trail/<k>`. A stretch starts at the last point of the one before, so the line
/// is unbroken.
struct Trail {
    path: String,
    colour: rerun::Color,
    stretch: usize,
    points: Vec<[f32; 2]>,
}

impl Trail {
    /// The trail of one of [`POSES`], in its colour.
    fn of((pose, colour): (&str, [u8; 3])) -> Self {
        let (path, colour) = (format!("{pose}/trail"), rgb(colour));
        Self {
            path,
            colour,
            stretch: 0,
            points: Vec::new(),
        }
    }

    /// Adds `point` and logs the stretch it belongs to.
    fn extend(&mut self, stream: &rerun::RecordingStream, point: [f32; 2]) {
        // The first stretch has no point carried over from a previous one.
        let carried = usize::from(self.stretch > 0);
        if self.points.len() >= TRAIL_SEGMENT_POINTS + carried {
            let last = self.points.last().copied();
            self.points.clear();
            self.points.extend(last);
            self.stretch += 1;
        }
        self.points.push(point);
        let strip = rerun::LineStrips2D::new([self.points.as_slice()]).with_colors([self.colour]);
        warn_on_error(stream.log(format!("{}/{}", self.path, self.stretch), &strip));
    }
}

#[cfg(test)]
mod tests {
    use super::{Draw, Sources, Viz, covariance_ellipse};
    use mage_robot::{BumperReading, Pose2D, RangeReading, RobotState};
    use std::time::Duration;
    use tokio::sync::watch;

    #[test]
    fn the_covariance_ellipse_spans_two_sigmas_along_its_axes() {
        let estimate = Pose2D::new(1.0, 2.0, 0.3);
        // σx = 2, σy = 1, uncorrelated: 4 m and 2 m half-axes at 2σ.
        let covariance = [[4.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.01]];
        let ellipse = covariance_ellipse(&estimate, &covariance, 2.0);
        assert_eq!(ellipse.len(), 33);
        assert_eq!(ellipse.first(), ellipse.last(), "closed");
        let reach = |dx: f32, dy: f32| {
            ellipse
                .iter()
                .map(|[x, y]| (x - 1.0) * dx + (y - 2.0) * dy)
                .fold(f32::MIN, f32::max)
        };
        assert!((reach(1.0, 0.0) - 4.0).abs() < 1e-4);
        assert!((reach(0.0, 1.0) - 2.0).abs() < 0.05);
        // Correlated: the major axis turns to the diagonal (eigenvalues 4 and 1).
        let diagonal = [[2.5, 1.5, 0.0], [1.5, 2.5, 0.0], [0.0, 0.0, 0.01]];
        let ellipse = covariance_ellipse(&estimate, &diagonal, 1.0);
        let along = std::f32::consts::FRAC_1_SQRT_2;
        let reach = ellipse
            .iter()
            .map(|[x, y]| (x - 1.0) * along + (y - 2.0) * along)
            .fold(f32::MIN, f32::max);
        assert!((reach - 2.0).abs() < 1e-3, "{reach}");
    }

    fn viz(lossless: bool) -> (Viz, std::sync::mpsc::Receiver<super::Batch>) {
        let (inbox, batches) = std::sync::mpsc::sync_channel(1);
        let (inbox, painter, dropped, batch, batch_len) = (Some(inbox), None, 0, Vec::new(), 1);
        let viz = Viz {
            inbox,
            lossless,
            batch,
            batch_len,
            painter,
            dropped,
        };
        (viz, batches)
    }

    fn hand_over(viz: &mut Viz, things: usize) {
        viz.batch = (0..things)
            .map(|_| (Duration::ZERO, Draw::Mode("wander".to_owned())))
            .collect();
        viz.hand_over();
    }

    #[test]
    fn a_live_view_that_is_behind_drops_and_counts_and_one_that_ended_is_let_go() {
        let (mut viz, batches) = viz(false);
        hand_over(&mut viz, 3);
        hand_over(&mut viz, 2);
        assert_eq!(viz.dropped, 2, "the inbox was full");
        assert_eq!(batches.try_recv().map(|batch| batch.len()).ok(), Some(3));
        drop(batches);
        hand_over(&mut viz, 1);
        assert!(viz.inbox.is_none(), "the view's thread has ended");
        assert_eq!(viz.dropped, 2);
    }

    #[test]
    #[allow(
        clippy::disallowed_methods,
        reason = "a view's thread that is slow, in wall time"
    )]
    fn a_saved_recording_waits_for_a_view_that_is_behind() {
        let (mut viz, batches) = viz(true);
        let slow = std::thread::Builder::new().spawn(move || {
            std::thread::sleep(Duration::from_millis(100));
            batches.iter().map(|batch| batch.len()).sum::<usize>()
        });
        for _ in 0..3 {
            hand_over(&mut viz, 2);
        }
        drop(viz);
        assert_eq!(slow.unwrap().join().unwrap(), 6, "nothing was dropped");
    }

    /// Rows logged per entity, of the entities whose path starts with `prefix`.
    fn rows(messages: &[rerun::log::LogMsg], prefix: &str) -> usize {
        let chunks = messages.iter().filter_map(|message| match message {
            rerun::log::LogMsg::ArrowMsg(_, arrow) => re_chunk::Chunk::from_arrow_msg(arrow).ok(),
            _ => None,
        });
        let chunks = chunks.filter(|chunk| chunk.entity_path().to_string().starts_with(prefix));
        chunks
            .filter(|chunk| !chunk.is_static())
            .map(|chunk| chunk.num_rows())
            .sum()
    }

    #[tokio::test(start_paused = true)]
    async fn a_saved_recording_draws_every_sonar_reading_once_though_its_view_lags() {
        let profile = mage_robot::RobotProfile::magellan_pro();
        let (stream, storage) = rerun::RecordingStreamBuilder::new("test").memory().unwrap();
        let floor = super::blank_floor().unwrap();
        // A backlog of one batch, handed over at each wake: the run waits at nearly every
        // hand-over (a live viewer's `try_send` here drew a cone in 500).
        let mut viz = Viz::start(stream, &floor, &profile, true, 1).unwrap();
        viz.batch_len = 1;
        let (state_sender, state) = watch::channel(RobotState::default());
        let (_mode_sender, mode) = watch::channel(mage_planner::CurrentMode::default());
        let (_periods_sender, periods) = watch::channel(mage_schema::PeriodTable::default());
        let sources = Sources {
            state,
            truth: Some(watch::channel(mage_sim::GroundTruth::default()).1),
            symbols: watch::channel(mage_schema::MiddleSymbols::default()).1,
            mode,
            periods,
            schema_stats: watch::channel(mage_schema::SchedulerStats::default()).1,
            maps: None,
            rings: None,
            landmarks: None,
        };
        let shutdown = tokio_util::sync::CancellationToken::new();
        let clock = mage_robot::RunClock::start();
        let view = tokio::spawn(viz.run(sources, clock, shutdown.clone()));
        let fired = 500;
        for reading in 0..fired {
            let stamp = clock.now();
            let index = reading % profile.sonar.len();
            state_sender.send_modify(|state| {
                let range_m = Some(1.0);
                state.set_sonar(RangeReading {
                    index,
                    range_m,
                    stamp,
                });
                // Pressed for a hundred readings: the bumpers are drawn as the view
                // starts, at each look while pressed (they move with the robot) and as
                // they are let go.
                let pressed = (100..200).contains(&reading);
                state.set_bumper(BumperReading {
                    index: 2,
                    pressed,
                    stamp,
                });
            });
            // Every reading once more, which is no new reading.
            state_sender.send_modify(|_| ());
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        shutdown.cancel();
        view.await.unwrap();
        let messages = storage.take();
        assert_eq!(rows(&messages, "/world/robot/sonar/"), fired);
        assert_eq!(rows(&messages, "/world/robot/bumpers"), 1 + 100 + 1);
        assert_eq!(rows(&messages, "/planner/mode"), 1);
    }

    #[test]
    fn the_grid_reads_in_ros_values() {
        let table = super::ros_table();
        let ros = |units: i8| table[usize::from(units.to_le_bytes()[0])];
        assert_eq!(ros(0), 255, "zero log-odds is unknown");
        assert!(ros(40) > 50 && ros(i8::MAX) <= 100, "occupied evidence");
        assert!(ros(-40) < 50, "free evidence");
    }
}
