//! One run, wired in one place.
//!
//! `mage sim`, `mage robot` and `mage replay` differ only in their sources. Each command
//! chooses a base, and perhaps a camera head, a camera and a ring dispenser
//! ([`RunSources`]), and hands them to [`run`], which installs every layer and every
//! schema whose inputs exist ([`Capabilities`], [`schema_names`]), the MCAP recorder and
//! the Rerun view, and the measuring side, and ends the run when its duration is over,
//! a stop is asked for, or its base fails. What the run did comes back as one
//! [`RunResult`], which [`crate::output::write_run_dir`] writes the same way for all
//! three.
//!
//! ```text
//!   sim:    SimBase, SimHead (renders frames), SimDispenser, the truth
//!   robot:  RflexBase, Vcc4Head, a camera (V4L2 or a socket), a dispenser (prompt, dio)
//!   replay: the recording's player (readings, frames, head, dispenser, and the truth
//!           when the recording has it), a head and a dispenser that only listen
//!                      │
//!                      ▼
//!   run(): state ─▶ Stack (reactive, scheduler with the schemas the sources allow,
//!          planner) ─▶ commands; recorder, view, sampler ─▶ RunOutcome ─▶ RunResult
//! ```

use crate::Localize;
use crate::stack::{Stack, StackError, StackLinks, StackOptions};
use crate::summary::{
    ErrorStats, LandmarkSummary, MapSummary, PhaseSummary, ReturnHomeSummary, SchemaSummary,
    Summary, TopoSummary,
};
use mage_grid::{EvidenceGrid, GridConfig, TruthRaster};
use mage_planner::{Mission, PhaseRecord};
use mage_reactive::ReactiveParameters;
use mage_robot::{
    BaseDriver, BaseLink, DispenserLink, DriverError, HeadDriver, HeadLink, Pose2D, RingDispenser,
    RobotProfile, RobotState, RunClock,
};
use mage_schema::{MiddleSymbols, SchedulerReport, Schema};
use mage_sim::{GroundTruth, PlacedRing, World};
use mage_topo::TopoMap;
use std::collections::BTreeMap;
use std::future::Future;
use std::path::PathBuf;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{mpsc, oneshot, watch};
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;

/// How often the measuring side samples the pose estimate (and the truth).
pub const SAMPLE_PERIOD: Duration = Duration::from_secs(1);

/// How long a run paced by the wall clock waits for its devices to fail at start (a V4L2
/// grabber is opened and negotiated on a thread of its own) before it counts them up.
const START_CHECK: Duration = Duration::from_millis(500);

/// Drop requests that may wait for a dispenser (`droplm` sends one at a time).
const DROP_QUEUE: usize = 4;

/// A driver task, type-erased so that a command chooses its sources at run time.
pub type DriverTask = Pin<Box<dyn Future<Output = Result<(), DriverError>> + Send>>;

/// The base: the one source every run has. Its start gets the middle layer's symbols
/// beside its [`BaseLink`]; only a replay's player reads them (to sample the estimate at
/// the recorded instants, as the recorded run's measuring side did).
pub struct BaseSource {
    name: &'static str,
    start: Box<dyn FnOnce(BaseLink, watch::Receiver<MiddleSymbols>) -> DriverTask + Send>,
}

impl BaseSource {
    /// A [`BaseDriver`], named in errors.
    pub fn driver<D: BaseDriver>(name: &'static str, driver: D) -> Self {
        Self {
            name,
            start: Box::new(move |link, _symbols| Box::pin(driver.run(link))),
        }
    }

    /// A base that also reads the symbols (a replay's player).
    pub fn with_symbols(
        name: &'static str,
        start: impl FnOnce(BaseLink, watch::Receiver<MiddleSymbols>) -> DriverTask + Send + 'static,
    ) -> Self {
        Self {
            name,
            start: Box::new(start),
        }
    }
}

/// A camera head; `renders_frames` when the head is also the camera (the simulated head,
/// or a replay's recorded frames).
pub struct HeadSource {
    start: Box<dyn FnOnce(HeadLink) -> DriverTask + Send>,
    renders_frames: bool,
}

impl HeadSource {
    pub fn driver<H: HeadDriver>(driver: H, renders_frames: bool) -> Self {
        Self {
            start: Box::new(move |link| Box::pin(driver.run(link))),
            renders_frames,
        }
    }
}

/// What a camera is handed: it publishes [`mage_robot::CameraFrame`]s into the state.
#[derive(Debug)]
pub struct CameraLink {
    pub state: watch::Sender<RobotState>,
    pub clock: RunClock,
    pub shutdown: CancellationToken,
}

/// A camera apart from the head (a V4L2 grabber, frames on a socket).
pub struct CameraSource {
    start: Box<dyn FnOnce(CameraLink) -> DriverTask + Send>,
}

impl CameraSource {
    pub fn new(start: impl FnOnce(CameraLink) -> DriverTask + Send + 'static) -> Self {
        Self {
            start: Box::new(start),
        }
    }
}

/// A ring dispenser.
pub struct DispenserSource {
    start: Box<dyn FnOnce(DispenserLink) -> DriverTask + Send>,
    /// Where a recorded run believed each ring it laid lay, in the order laid (a replay's
    /// dispenser): the replay's ring map is the recorded one, whatever its localization.
    believed_rings_m: Option<Vec<(f64, f64)>>,
}

impl DispenserSource {
    pub fn of<D: RingDispenser>(dispenser: D) -> Self {
        Self {
            start: Box::new(move |link| Box::pin(dispenser.run(link))),
            believed_rings_m: None,
        }
    }

    /// A dispenser whose rings were laid in a recording, with where the recorded run
    /// believed them.
    pub fn replaying<D: RingDispenser>(dispenser: D, believed_rings_m: Vec<(f64, f64)>) -> Self {
        Self {
            believed_rings_m: Some(believed_rings_m),
            ..Self::of(dispenser)
        }
    }
}

/// The truth of a simulated run (or a recording of one), for the measuring side only.
#[derive(Debug, Clone)]
pub struct Measuring {
    pub truth: watch::Receiver<GroundTruth>,
    /// Where the rings truly lie.
    pub rings: Option<watch::Receiver<Vec<PlacedRing>>>,
}

/// What a run reads and drives.
pub struct RunSources {
    /// The robot's geometry, as the layers see it.
    pub profile: RobotProfile,
    pub base: BaseSource,
    pub head: Option<HeadSource>,
    pub camera: Option<CameraSource>,
    pub dispenser: Option<DispenserSource>,
    pub measuring: Option<Measuring>,
    /// An operator's recorded inputs, given again at their instants (a replay's).
    pub operator_script: Option<crate::control::OperatorScript>,
}

/// What the sources make possible; the schemas installed follow from it alone.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct Capabilities {
    /// Camera frames reach the state (a camera, or a head that is one).
    pub frames: bool,
    /// A head the landmark schema can point.
    pub head: bool,
    pub dispenser: bool,
}

impl RunSources {
    #[must_use]
    pub fn capabilities(&self) -> Capabilities {
        Capabilities {
            frames: self.camera.is_some()
                || self.head.as_ref().is_some_and(|head| head.renders_frames),
            head: self.head.is_some(),
            dispenser: self.dispenser.is_some(),
        }
    }
}

/// The schemas a run with these capabilities installs, in the scheduler's order: the
/// motor schemas, `map` and `path` always; `lm` where frames come; `droplm` where a
/// dispenser lays rings; `survey` where a head can sweep for `lm`. Built as [`run`]
/// builds them.
///
/// # Errors
/// None for the default maps (the stack's own checks).
pub fn schema_names(capabilities: Capabilities) -> Result<Vec<&'static str>, StackError> {
    let profile = RobotProfile::magellan_pro();
    let options = StackOptions::new(&profile, Mission::default(), Pose2D::identity());
    let schemas = crate::stack::all_schemas(
        &profile,
        options.grid,
        options.topo,
        watch::channel(mage_schema::TeleopDemand::default()).1,
        landmark_schemas(
            &profile,
            capabilities,
            Localize::default(),
            None,
            None,
            None,
        ),
    )?;
    Ok(schemas.iter().map(|schema| schema.name()).collect())
}

/// `lm`, `droplm` and `survey`, as the capabilities allow, with the profile's camera.
fn landmark_schemas(
    profile: &RobotProfile,
    capabilities: Capabilities,
    localize: Localize,
    head: Option<watch::Sender<Option<mage_robot::HeadCommand>>>,
    dispenser: Option<mpsc::Sender<mage_robot::RingDrop>>,
    believed_rings_m: Option<Vec<(f64, f64)>>,
) -> Vec<Box<dyn Schema>> {
    let mut schemas: Vec<Box<dyn Schema>> = Vec::new();
    if capabilities.frames {
        let mut config = mage_landmark::LandmarkConfig::default();
        if let Some(mount) = &profile.camera {
            config.camera = mage_landmark::CameraGeometry::from_mount(mount);
        }
        let mut landmark = mage_landmark::LandmarkSchema::new(config, localize);
        if let Some(head) = head.filter(|_| capabilities.head) {
            landmark = landmark.with_head(head);
        }
        schemas.push(Box::new(landmark));
    }
    if capabilities.dispenser {
        let mut drop =
            mage_landmark::DropLandmarkSchema::new(dispenser, crate::stack::RING_SPACING_M);
        if let Some(believed_rings_m) = believed_rings_m {
            drop = drop.with_believed_rings(believed_rings_m);
        }
        schemas.push(Box::new(drop));
    }
    // The survey sweeps the head for `lm` to look through: with no frames, nothing looks.
    if capabilities.head && capabilities.frames {
        schemas.push(Box::new(mage_landmark::SurveySchema));
    }
    schemas
}

/// How the run is measured and when it ends by itself.
pub enum Measure {
    /// Every [`SAMPLE_PERIOD`] the estimate (and the truth, when there is one), until
    /// `duration` if one is given; with `progress`, a bar on the terminal.
    Every {
        duration: Option<Duration>,
        progress: bool,
    },
    /// The base samples and ends the run by sending its samples (a replay's player).
    ByBase(oneshot::Receiver<Vec<TrajectorySample>>),
}

/// An MCAP recording of the run (see [`crate::record`]).
#[derive(Debug, Clone)]
pub struct RecordPlan {
    pub path: PathBuf,
    pub info: crate::record::RunInfo,
    /// How the camera's frames are recorded (`--mcap-camera`).
    pub camera: crate::record::CameraRecording,
}

/// Everything about a run that is not a source.
pub struct RunSettings {
    /// `sim`, `robot` or `replay`.
    pub source: &'static str,
    /// The world's name, or what stands in for it (`robot`).
    pub label: String,
    pub seed: u64,
    pub mission: Mission,
    pub periods: Option<String>,
    pub localize: Localize,
    pub reactive: ReactiveParameters,
    pub grid: GridConfig,
    /// The robot's pose in the map frame when the run starts (the odom frame's origin).
    pub start_in_map: Pose2D,
    /// Paced by the wall clock (the scheduler then wakes precisely).
    pub realtime: bool,
    pub measure: Measure,
    /// Ends the run early when it resolves (Ctrl-C, SIGTERM).
    pub stop: Option<Pin<Box<dyn Future<Output = ()> + Send>>>,
    pub record: Option<RecordPlan>,
    pub viz: crate::VizTarget,
    /// The floor plan: the view's background; with a truth, what the map is scored on.
    pub floor: Option<Arc<World>>,
    /// Maps of an earlier run to start from (`--map-in`).
    pub prior: Option<crate::prior::PriorMap>,
    /// The operator's ways in: the control socket, teleop, the console.
    pub operator: crate::control::OperatorOptions,
}

/// One sample of the measuring side.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajectorySample {
    pub sim_seconds: f64,
    /// Where the robot truly was (`None` where nobody knows: on the robot).
    pub truth: Option<Pose2D>,
    /// The robot's own estimate: odometry corrected by the middle layer.
    pub estimate: Pose2D,
    /// The estimate's covariance, from a localization that keeps one.
    pub covariance: Option<[[f64; 3]; 3]>,
}

/// Why a run could not start or went wrong.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error(transparent)]
    World(#[from] mage_sim::WorldError),
    #[error("--people: {0}")]
    Actors(#[from] mage_sim::ActorsError),
    #[error("--robots {robots}: the world has room for only {placed} robots near the start")]
    FleetDoesNotFit { robots: usize, placed: usize },
    #[error(
        "--start {x_m},{y_m}: another robot starts at {other_x_m},{other_y_m}, within a body of it"
    )]
    StartsOverlap {
        x_m: f64,
        y_m: f64,
        other_x_m: f64,
        other_y_m: f64,
    },
    #[error("--sim-config: for this robot's camera, {0}")]
    SimConfig(String),
    #[error(
        "--kidnap-at {at_s}:{x_m},{y_m}: the robot does not fit there (a wall is within its body radius of {radius_m} m)"
    )]
    KidnapBlocked {
        at_s: f64,
        x_m: f64,
        y_m: f64,
        radius_m: f64,
    },
    #[error(
        "--start {x_m},{y_m},{theta_rad}: the robot does not fit there (a wall is within its body radius of {radius_m} m)"
    )]
    StartBlocked {
        x_m: f64,
        y_m: f64,
        theta_rad: f64,
        radius_m: f64,
    },
    #[error("--mission: {0}")]
    Mission(#[from] mage_planner::MissionError),
    #[error(transparent)]
    Stack(#[from] StackError),
    #[error("cannot start the runtime: {0}")]
    Runtime(#[source] std::io::Error),
    /// A source failed; `name` is its flag or its kind (`--port`, `the simulated base`).
    #[error("{name}: {error}")]
    Driver { name: String, error: DriverError },
    #[error("a task of the run panicked: {0}")]
    TaskPanicked(String),
    #[error(transparent)]
    Record(#[from] crate::record::RecordError),
    #[error("rerun: {0}")]
    Viz(String),
    #[error(transparent)]
    Prior(#[from] crate::prior::PriorError),
    #[error("the control socket {path}: {error}")]
    Control {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("{flag}: {error}")]
    Terminal {
        flag: &'static str,
        error: std::io::Error,
    },
}

impl RunError {
    /// True for errors caused by the user's input (exit code 2): a bad world, start,
    /// mission or period table, or a device that cannot be opened at start.
    #[must_use]
    pub fn is_bad_input(&self) -> bool {
        match self {
            Self::World(_)
            | Self::Actors(_)
            | Self::FleetDoesNotFit { .. }
            | Self::StartsOverlap { .. }
            | Self::SimConfig(_)
            | Self::KidnapBlocked { .. }
            | Self::StartBlocked { .. }
            | Self::Mission(_)
            | Self::Viz(_)
            | Self::Prior(_)
            | Self::Control { .. }
            | Self::Terminal { .. } => true,
            Self::Stack(error) => error.is_bad_input(),
            Self::Driver { error, .. } => {
                matches!(error, DriverError::Open { .. } | DriverError::Config(_))
            }
            Self::Record(crate::record::RecordError::Create { .. }) => true,
            _ => false,
        }
    }
}

/// What the tasks of a run hand back.
#[derive(Debug)]
struct RunOutcome {
    pub trajectory: Vec<TrajectorySample>,
    pub middle: SchedulerReport,
    pub phases: Vec<PhaseRecord>,
    pub reactive: mage_reactive::ReactiveReport,
    /// The state vector at the end (link health, the odometry's own distance).
    pub final_state: RobotState,
    pub truth: Option<GroundTruth>,
    /// The rings on the floor at the end, where they truly are.
    pub rings: Option<Vec<PlacedRing>>,
    pub sim_seconds: f64,
    pub wall_seconds: f64,
}

fn joined<T>(result: Result<T, tokio::task::JoinError>) -> Result<T, RunError> {
    result.map_err(|error| RunError::TaskPanicked(error.to_string()))
}

fn driver_result(
    name: &str,
    result: Result<Result<(), DriverError>, tokio::task::JoinError>,
) -> Result<(), RunError> {
    match joined(result)? {
        Ok(()) => Ok(()),
        Err(error) => Err(RunError::Driver {
            name: name.to_owned(),
            error,
        }),
    }
}

/// Runs the layers over `sources` until the run ends, inside the caller's runtime, and
/// summarizes it. A failure during the run (the base's fault, a recording that could not
/// be finished) still returns what was measured, with [`RunResult::fault`] set, so that
/// the run directory is written.
///
/// # Errors
/// A bad period table or mission for these sources, a source that fails at start (a
/// port that cannot be opened), a recording or a view that cannot be opened.
#[allow(clippy::too_many_lines)]
pub async fn run(sources: RunSources, settings: RunSettings) -> Result<RunResult, RunError> {
    #[allow(
        clippy::disallowed_methods,
        reason = "wall time is measured, not used: it feeds only wall_seconds"
    )]
    let wall_start = std::time::Instant::now();
    let capabilities = sources.capabilities();
    let RunSources {
        profile,
        base,
        head,
        camera,
        mut dispenser,
        measuring,
        operator_script,
    } = sources;
    let RunSettings {
        source,
        label,
        seed,
        mission,
        periods,
        localize,
        reactive,
        grid,
        start_in_map,
        realtime,
        measure,
        stop,
        record,
        viz,
        floor,
        prior,
        operator,
    } = settings;
    let crate::control::OperatorOptions {
        control,
        teleop,
        console,
    } = operator;
    let clock = RunClock::start();
    let shutdown = CancellationToken::new();
    let (state_tx, state_rx) = watch::channel(RobotState::for_profile(&profile));
    let (command_tx, command_rx) = watch::channel(None);
    let (head_command_tx, head_command_rx) = watch::channel(None);
    let (drops_tx, drops_rx) = mpsc::channel(DROP_QUEUE);

    let mut stack_options = StackOptions::new(&profile, mission, start_in_map);
    stack_options.periods = periods;
    stack_options.reactive = reactive;
    stack_options.realtime = realtime;
    stack_options.grid = grid;
    stack_options.watch_schema_stats = viz != crate::VizTarget::None || console;
    let control_prior = control.as_ref().and(prior.clone()).map(std::sync::Arc::new);
    stack_options.prior = prior;
    stack_options.extra_schemas = landmark_schemas(
        &profile,
        capabilities,
        localize,
        Some(head_command_tx),
        Some(drops_tx),
        dispenser
            .as_mut()
            .and_then(|dispenser| dispenser.believed_rings_m.take()),
    );
    let recorded = record
        .as_ref()
        .map(|_| crate::record::Recording::observe(&mut stack_options));
    #[cfg(feature = "rerun")]
    let (maps_seen, landmarks_seen) = crate::viz::observe(
        &viz,
        &mut stack_options,
        recorded.as_ref().map(|recorded| &recorded.maps),
    );
    let landmark_view = console.then(|| {
        let (observer, counts) = crate::console::landmark_view();
        stack_options.observers.push(observer);
        counts
    });
    let commands_seen = command_rx.clone();
    let stack = Stack::spawn(
        &profile,
        stack_options,
        StackLinks {
            state: state_rx.clone(),
            commands: command_tx,
            clock,
            shutdown: shutdown.clone(),
        },
    )?;

    // The operator's socket, the recording and the view open before any device does: one
    // that cannot be had ends the run before it drives anything.
    let end_run = CancellationToken::new();
    let control_links = crate::control::ControlLinks {
        commands: stack.commands.clone(),
        mode: stack.mode.clone(),
        state: state_rx.clone(),
        symbols: stack.symbols.clone(),
        end_run: end_run.clone(),
        prior: control_prior,
    };
    let control_task = match control {
        Some(path) => match crate::control::ControlSocket::bind(&path)
            .and_then(|socket| socket.spawn(control_links.clone(), shutdown.clone()))
        {
            Ok(thread) => Some(ControlThread {
                thread: Some(thread),
                shutdown: shutdown.clone(),
            }),
            Err(error) => {
                shutdown.cancel();
                let _ = stack.join().await;
                return Err(RunError::Control { path, error });
            }
        },
        None => None,
    };
    if let Some(script) = operator_script {
        tokio::spawn(crate::control::play_operator_script(
            script,
            stack.commands.clone(),
            stack.teleop.clone(),
            clock,
            shutdown.clone(),
        ));
    }
    let operator_seat = match OperatorSeat::take(
        teleop,
        landmark_view,
        &profile,
        &stack,
        &state_rx,
        &control_links,
        clock,
        &shutdown,
    ) {
        Ok(seat) => seat,
        Err(error) => {
            shutdown.cancel();
            let _ = stack.join().await;
            return Err(error);
        }
    };
    let recording = match (record, recorded) {
        (Some(plan), Some(recorded)) => Some(crate::record::Recording::start(
            &plan,
            &profile,
            &stack,
            &state_rx,
            commands_seen,
            measuring.as_ref().map(|measuring| &measuring.truth),
            recorded,
            clock,
            &shutdown,
        )?),
        _ => None,
    };
    #[cfg(feature = "rerun")]
    let viz_task = {
        let floor = match &floor {
            Some(floor) => Arc::clone(floor),
            None => Arc::new(
                crate::viz::blank_floor().map_err(|error| RunError::Viz(error.to_string()))?,
            ),
        };
        crate::viz::Viz::open(&viz, &floor, &profile)?.map(|view| {
            tokio::spawn(
                view.run(
                    crate::viz::Sources {
                        state: state_rx.clone(),
                        truth: measuring.as_ref().map(|measuring| measuring.truth.clone()),
                        symbols: stack.symbols.clone(),
                        mode: stack.mode.clone(),
                        periods: stack.periods.clone(),
                        schema_stats: stack.schema_stats.clone(),
                        maps: maps_seen,
                        rings: measuring
                            .as_ref()
                            .and_then(|measuring| measuring.rings.clone()),
                        landmarks: landmarks_seen,
                    },
                    clock,
                    shutdown.clone(),
                ),
            )
        })
    };
    #[cfg(not(feature = "rerun"))]
    let _ = &viz;

    let mut drivers = Drivers {
        head: head.map(|head| {
            tokio::spawn((head.start)(HeadLink {
                state: state_tx.clone(),
                commands: head_command_rx,
                clock,
                shutdown: shutdown.clone(),
            }))
        }),
        dispenser: dispenser.map(|dispenser| {
            tokio::spawn((dispenser.start)(DispenserLink {
                state: state_tx.clone(),
                requests: drops_rx,
                clock,
                shutdown: shutdown.clone(),
            }))
        }),
        camera: camera.map(|camera| {
            tokio::spawn((camera.start)(CameraLink {
                state: state_tx.clone(),
                clock,
                shutdown: shutdown.clone(),
            }))
        }),
        base: None,
    };
    let base_name = base.name;
    drivers.base = Some(tokio::spawn((base.start)(
        BaseLink {
            state: state_tx,
            commands: command_rx,
            clock,
            shutdown: shutdown.clone(),
        },
        stack.symbols.clone(),
    )));
    let by_base = matches!(measure, Measure::ByBase(_));
    // A device that cannot be opened fails at its first poll, or (a grabber opened on a
    // thread of its own) within moments: that is then the run's only outcome.
    if realtime {
        tokio::time::sleep(START_CHECK).await;
    } else {
        for _ in 0..4 {
            tokio::task::yield_now().await;
        }
    }
    let mut base_ended: Option<Result<(), RunError>> = None;
    let mut start_failure = None;
    for (name, slot) in drivers.named() {
        let Some(task) = slot.take_if(|task| task.is_finished()) else {
            continue;
        };
        let is_base = name == DriverName::BASE;
        let result = driver_result(if is_base { base_name } else { name }, task.await);
        match result {
            Err(error) => {
                start_failure.get_or_insert(error);
            }
            // A replay's player may be done at once (a recording with nothing in it).
            Ok(()) if is_base && by_base => base_ended = Some(Ok(())),
            Ok(()) if is_base => {
                start_failure.get_or_insert(ended_by_itself(base_name));
            }
            Ok(()) => tracing::warn!("{name} ended as the run started"),
        }
    }
    if let Some(error) = start_failure {
        shutdown.cancel();
        let _ = drivers.join(base_name).await;
        let _ = stack.join().await;
        if let Some(recording) = recording {
            let _ = recording.join().await;
        }
        #[cfg(feature = "rerun")]
        if let Some(view) = viz_task {
            let _ = view.await;
        }
        return Err(error);
    }

    let stop = async move {
        match stop {
            Some(stop) => stop.await,
            None => std::future::pending().await,
        }
    };
    tokio::pin!(stop);
    // The base ends by itself only on a fault it cannot recover from; the run then ends
    // with what was measured so far, which is still written, and the fault is its outcome.
    let mut sampler = match &measure {
        Measure::Every { duration, progress } => Some(tokio::spawn(sample(
            state_rx.clone(),
            measuring.as_ref().map(|measuring| measuring.truth.clone()),
            stack.symbols.clone(),
            clock,
            *duration,
            *progress,
            shutdown.clone(),
        ))),
        Measure::ByBase(_) => None,
    };
    let mut samples_by_base = match measure {
        Measure::ByBase(samples) => Some(samples),
        Measure::Every { .. } => None,
    };
    let mut faults: Vec<RunError> = Vec::new();
    let trajectory = loop {
        tokio::select! {
            biased;
            samples = optional(&mut sampler) => {
                sampler = None;
                match joined(samples) {
                    Ok(samples) => break samples,
                    Err(error) => {
                        faults.push(error);
                        break Vec::new();
                    }
                }
            }
            samples = optional(&mut samples_by_base) => {
                // Taken: a oneshot is not polled again once it has answered.
                samples_by_base = None;
                break samples.unwrap_or_default();
            }
            () = &mut stop => {
                tracing::info!("stop requested");
                break Vec::new();
            }
            () = end_run.cancelled() => {
                tracing::info!("stop requested over the control socket");
                break Vec::new();
            }
            ended = optional(&mut drivers.base), if base_ended.is_none() => {
                drivers.base = None;
                let ended = match driver_result(base_name, ended) {
                    Ok(()) if by_base => Ok(()),
                    Ok(()) => Err(ended_by_itself(base_name)),
                    Err(error) => Err(error),
                };
                if let Err(error) = &ended {
                    tracing::error!("{error}: the run ends");
                }
                let failed = ended.is_err();
                base_ended = Some(ended);
                if failed {
                    break Vec::new();
                }
            }
            ended = optional(&mut drivers.camera) => {
                drivers.camera = None;
                report_ended("--camera", ended);
            }
            ended = optional(&mut drivers.head) => {
                drivers.head = None;
                report_ended("--ptz-port", ended);
            }
        }
    };
    shutdown.cancel();
    // What the measuring side had when the run was stopped or failed.
    let trajectory = if trajectory.is_empty() {
        match (sampler.take(), samples_by_base.take()) {
            (Some(sampler), _) => joined(sampler.await).unwrap_or_default(),
            (None, Some(samples)) => samples.await.unwrap_or_default(),
            (None, None) => trajectory,
        }
    } else {
        trajectory
    };
    if let Some(recording) = &recording
        && measuring.is_some()
    {
        recording.samples(&trajectory);
    }
    let sim_seconds = clock.now().as_secs_f64();

    let mut results = drivers.join(base_name).await;
    if let Some(ended) = base_ended {
        results.insert(0, ended);
    }
    let layers = stack.join().await;
    drop(control_task);
    // The terminal back before the report is printed.
    operator_seat.finish();
    if let Some(recording) = recording
        && let Err(error) = recording.join().await
    {
        faults.push(error.into());
    }
    #[cfg(feature = "rerun")]
    if let Some(view) = viz_task
        && let Err(error) = joined(view.await)
    {
        faults.push(error);
    }
    faults.extend(results.into_iter().filter_map(Result::err));
    let layers = layers?;
    let final_state = state_rx.borrow().clone();
    let outcome = RunOutcome {
        trajectory,
        middle: layers.middle,
        phases: layers.phases,
        reactive: layers.reactive,
        final_state,
        truth: measuring
            .as_ref()
            .map(|measuring| *measuring.truth.borrow()),
        rings: measuring
            .as_ref()
            .and_then(|measuring| measuring.rings.as_ref())
            .map(|rings| rings.borrow().clone()),
        sim_seconds,
        wall_seconds: wall_start.elapsed().as_secs_f64(),
    };
    let mut result = summarize(outcome, source, label, seed, start_in_map, floor);
    result.summary.robot.clone_from(&profile.name);
    result.fault = faults.first().map(ToString::to_string);
    Ok(result)
}

/// The control socket's thread: however the run ends, even before it starts, the thread
/// is stopped and joined, and the socket is gone from the run directory.
struct ControlThread {
    thread: Option<std::thread::JoinHandle<()>>,
    shutdown: CancellationToken,
}

impl Drop for ControlThread {
    fn drop(&mut self) {
        self.shutdown.cancel();
        if let Some(thread) = self.thread.take() {
            // Quick: the thread only waits on the token and on clients.
            let _ = thread.join();
        }
    }
}

/// The operator's seat: the terminal (keys, the console) and the tasks that turn keys,
/// a joystick and command lines into the teleop demand and the planner's commands.
struct OperatorSeat {
    terminal: Option<crate::terminal::TerminalThread>,
}

impl OperatorSeat {
    /// Takes the terminal and starts the tasks `teleop` and the console (with its ring
    /// counts) need.
    #[allow(clippy::too_many_arguments)]
    fn take(
        teleop: Option<crate::teleop::TeleopInput>,
        landmark_view: Option<watch::Receiver<Option<crate::console::LandmarkView>>>,
        profile: &RobotProfile,
        stack: &Stack,
        state: &watch::Receiver<RobotState>,
        links: &crate::control::ControlLinks,
        clock: RunClock,
        shutdown: &CancellationToken,
    ) -> Result<Self, RunError> {
        use crate::teleop::TeleopInput;
        if teleop == Some(TeleopInput::Joystick) {
            tokio::spawn(crate::teleop::follow_joystick(
                state.clone(),
                profile.clone(),
                stack.teleop.clone(),
                stack.commands.clone(),
                stack.mode.clone(),
                shutdown.clone(),
            ));
        }
        let wants_keys = teleop == Some(TeleopInput::Keys);
        if !wants_keys && landmark_view.is_none() {
            return Ok(Self { terminal: None });
        }
        let flag = if landmark_view.is_some() {
            "--console"
        } else {
            "--teleop keys"
        };
        let (keys_tx, keys_rx) = mpsc::channel(KEY_QUEUE);
        let (views_tx, views_rx) = watch::channel(crate::console::ConsoleView::default());
        let (lines_tx, lines_rx) = mpsc::channel(KEY_QUEUE);
        let terminal = crate::terminal::TerminalThread::start(crate::terminal::TerminalPlan {
            keys: wants_keys.then_some(keys_tx),
            console: landmark_view.is_some().then_some((views_rx, lines_tx)),
        })
        .map_err(|error| RunError::Terminal { flag, error })?;
        if wants_keys {
            tokio::spawn(crate::teleop::follow_keys(
                keys_rx,
                crate::teleop::KeyTeleop::new(
                    profile,
                    crate::terminal::TerminalThread::releases_known(),
                ),
                stack.teleop.clone(),
                stack.commands.clone(),
                stack.mode.clone(),
                clock,
                shutdown.clone(),
            ));
        }
        if let Some(rings) = landmark_view {
            let sources = crate::console::ConsoleSources {
                robot: profile.name.clone(),
                thresholds: profile.battery,
                state: state.clone(),
                symbols: stack.symbols.clone(),
                mode: stack.mode.clone(),
                periods: stack.periods.clone(),
                schema_stats: stack.schema_stats.clone(),
                teleop: stack.teleop.subscribe(),
                rings,
            };
            tokio::spawn(crate::console::gather_views(
                sources,
                views_tx,
                clock,
                shutdown.clone(),
            ));
            tokio::spawn(crate::console::execute_lines(lines_rx, links.clone()));
        }
        Ok(Self {
            terminal: Some(terminal),
        })
    }

    fn finish(self) {
        if let Some(terminal) = self.terminal {
            terminal.finish();
        }
    }
}

/// How many keys or command lines wait for the run at once.
const KEY_QUEUE: usize = 64;

/// The names the drivers go by in errors.
struct DriverName;

impl DriverName {
    const BASE: &'static str = "the base";
}

/// A driver's task, once spawned; `None` once awaited.
type DriverSlot = Option<JoinHandle<Result<(), DriverError>>>;

/// The drivers' tasks.
struct Drivers {
    base: DriverSlot,
    head: DriverSlot,
    dispenser: DriverSlot,
    camera: DriverSlot,
}

impl Drivers {
    fn named(&mut self) -> [(&'static str, &mut DriverSlot); 4] {
        [
            (DriverName::BASE, &mut self.base),
            ("--camera", &mut self.camera),
            ("--ptz-port", &mut self.head),
            ("the dispenser", &mut self.dispenser),
        ]
    }

    /// Awaits every task not yet awaited (after the run's token): the base's result first.
    async fn join(&mut self, base_name: &str) -> Vec<Result<(), RunError>> {
        let mut results = Vec::new();
        for (name, slot) in self.named() {
            if let Some(task) = slot.take() {
                let name = if name == DriverName::BASE {
                    base_name
                } else {
                    name
                };
                results.push(driver_result(name, task.await));
            }
        }
        results
    }
}

/// A watch that may not exist changed: pending for ever if there is none (for a
/// `select!` branch over an optional channel).
pub(crate) async fn watch_changed<T>(
    receiver: Option<&mut watch::Receiver<T>>,
) -> Result<(), watch::error::RecvError> {
    match receiver {
        Some(receiver) => receiver.changed().await,
        None => std::future::pending().await,
    }
}

/// A task that may not exist: pending for ever if it does not.
async fn optional<T: Send>(task: &mut Option<impl Future<Output = T> + Unpin>) -> T {
    match task.as_mut() {
        Some(task) => task.await,
        None => std::future::pending().await,
    }
}

fn ended_by_itself(base_name: &str) -> RunError {
    RunError::Driver {
        name: base_name.to_owned(),
        error: DriverError::StateClosed,
    }
}

/// A camera or head that ends during the run: the robot goes on without it (no rings are
/// seen), and says so.
fn report_ended(name: &str, ended: Result<Result<(), DriverError>, tokio::task::JoinError>) {
    match driver_result(name, ended) {
        Ok(()) => tracing::warn!("{name} ended; the run goes on without it"),
        Err(error) => tracing::error!("{error}; the run goes on without it"),
    }
}

/// The measuring side: every [`SAMPLE_PERIOD`], the robot's own estimate (and the
/// truth). It ends when `duration` has passed, or at shutdown.
async fn sample(
    state: watch::Receiver<RobotState>,
    truth: Option<watch::Receiver<GroundTruth>>,
    symbols: watch::Receiver<MiddleSymbols>,
    clock: RunClock,
    duration: Option<Duration>,
    progress: bool,
    shutdown: CancellationToken,
) -> Vec<TrajectorySample> {
    let bar = match duration {
        Some(duration) if progress => {
            let bar = indicatif::ProgressBar::new(duration.as_secs());
            if let Ok(style) = indicatif::ProgressStyle::with_template(
                "{spinner} simulated {pos}/{len} s [{bar:40}] {per_sec} eta {eta}",
            ) {
                bar.set_style(style.progress_chars("=> "));
            }
            bar
        }
        _ => indicatif::ProgressBar::hidden(),
    };
    let expected = duration.map_or(0, |duration| duration.as_secs() as usize + 1);
    let mut samples = Vec::with_capacity(expected.min(1 << 20));
    let mut ticks = tokio::time::interval_at(clock.instant_of(SAMPLE_PERIOD), SAMPLE_PERIOD);
    ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            biased;
            () = shutdown.cancelled() => break,
            _ = ticks.tick() => {}
        }
        let now = clock.now();
        if duration.is_some_and(|duration| now > duration) {
            break;
        }
        samples.push(TrajectorySample {
            sim_seconds: now.as_secs_f64(),
            truth: truth.as_ref().map(|truth| truth.borrow().pose),
            estimate: estimate_now(&state, &symbols),
            covariance: symbols.borrow().pose_covariance,
        });
        bar.set_position(now.as_secs());
        if duration.is_some_and(|duration| now >= duration) {
            break;
        }
    }
    bar.finish_and_clear();
    samples
}

/// The middle layer's estimate, with the latest odometry.
pub(crate) fn estimate_now(
    state: &watch::Receiver<RobotState>,
    symbols: &watch::Receiver<MiddleSymbols>,
) -> Pose2D {
    estimate_of(state.borrow().odometry, symbols)
}

/// The middle layer's estimate with this odometry.
pub(crate) fn estimate_of(
    odometry: Option<mage_robot::Odometry>,
    symbols: &watch::Receiver<MiddleSymbols>,
) -> Pose2D {
    let map_from_odom = symbols.borrow().map_from_odom;
    odometry.map_or(map_from_odom, |odometry| {
        map_from_odom.compose(&odometry.pose_in_odom)
    })
}

/// What a run produced, whichever its sources.
#[derive(Debug, Clone)]
pub struct RunResult {
    pub summary: Summary,
    pub trajectory: Vec<TrajectorySample>,
    /// The floor plan the run was on (none on a robot not given one).
    pub floor: Option<Arc<World>>,
    /// The evidence grid the robot built (none if the map schema never ran).
    pub grid: Option<EvidenceGrid>,
    /// The topological map the robot laid (none if the path schema never ran).
    pub topo: Option<TopoMap>,
    /// The rings on the floor at the end, where they truly are (the simulator's).
    pub rings: Vec<PlacedRing>,
    /// What the landmark schemas did, with their logs of sightings and corrections.
    pub landmark_stats: Option<mage_landmark::LandmarkStats>,
    /// The rings where the robot believes it dropped them.
    pub known_rings: Option<mage_landmark::KnownRings>,
    /// The state vector at the end.
    pub final_state: RobotState,
    /// What ended the run early, when a fault did (the base's, the recorder's): the
    /// command reports it, after writing the run directory.
    pub fault: Option<String>,
    /// The other robots of a `--robots N` run, 1 to N − 1 (this result is robot 0's).
    pub others: Vec<RunResult>,
}

/// Turns what the run's tasks handed back into the run's result and its summary.
#[must_use]
fn summarize(
    mut outcome: RunOutcome,
    source: &str,
    label: String,
    seed: u64,
    start: Pose2D,
    floor: Option<Arc<World>>,
) -> RunResult {
    let products = &mut outcome.middle.blackboard.products;
    let landmark_stats = products.remove::<mage_landmark::LandmarkStats>();
    let known_rings = products.remove::<mage_landmark::KnownRings>();
    let grid = products.remove::<EvidenceGrid>();
    let topo_map = products.remove::<TopoMap>();
    let landmarks = landmark_stats.as_ref().map(|stats| LandmarkSummary {
        dropped: stats.dropped,
        sightings: stats.sightings,
        accepted: stats.accepted,
        rejected: stats.rejected,
        corrections: stats.corrections,
        mean_correction_m: stats.mean_correction_m(),
        mean_correction_rad: stats.mean_correction_rad(),
        head_moving: stats.head_moving,
        drops_cancelled: stats.drops_cancelled,
        lost_episodes: stats.lost_episodes,
        lost_seconds: stats
            .lost_log
            .iter()
            .map(|(since, until)| {
                let until_s = until.map_or(outcome.sim_seconds, |until| until.as_secs_f64());
                (until_s - since.as_secs_f64()).max(0.0)
            })
            .fold(0.0, |total, seconds| total + seconds),
        first_lost_s: stats.lost_log.first().map(|(since, _)| since.as_secs_f64()),
        ambiguous: stats.ambiguous,
    });
    let has_truth = outcome.truth.is_some();
    // The map is scored against the floor plan only where the truth says where the
    // robot was on it: a floor plan handed to the robot's view is not aligned.
    let map = match (&grid, &floor) {
        (Some(grid), Some(floor)) if has_truth => map_summary(grid, floor, start),
        _ => None,
    };
    let topo = topo_map.as_ref().map(|topo| TopoSummary {
        nodes: topo.node_count(),
        edges: topo.edge_count(),
        connected: topo.is_connected(),
    });
    let return_home = return_home_summary(&outcome.phases, &outcome.trajectory, start);
    let (pose_error_m, heading_error_rad) = if has_truth {
        let (position, heading) = pose_errors(&outcome.trajectory);
        (Some(position), Some(heading))
    } else {
        (None, None)
    };
    let nees_mean = mean_nees(&outcome.trajectory);
    let wall_seconds = outcome.wall_seconds;
    let sim_seconds = outcome.sim_seconds;
    let odometry_distance_m = outcome
        .final_state
        .odometry
        .map(|odometry| odometry.distance_travelled_m);
    let summary = Summary {
        world: label,
        source: source.to_owned(),
        robot: String::new(),
        seed,
        start: [start.x_m, start.y_m, start.theta_rad],
        sim_seconds,
        wall_seconds,
        real_time_factor: if wall_seconds > 0.0 {
            sim_seconds / wall_seconds
        } else {
            f64::INFINITY
        },
        distance_m: outcome.truth.map(|truth| truth.distance_m),
        odometry_distance_m,
        contacts: outcome.truth.map(|truth| truth.contacts),
        closest_actor_m: outcome.truth.and_then(|truth| truth.closest_actor_m),
        pose_error_m,
        heading_error_rad,
        nees_mean,
        schemas: schema_summaries(&outcome.middle),
        stuck_escapes: outcome.middle.stats.stuck_escapes,
        reactive: Some(outcome.reactive),
        mission: outcome.phases.into_iter().map(PhaseSummary::from).collect(),
        map,
        grid: grid.as_ref().map(crate::summary::GridSummary::of),
        topo,
        return_home,
        landmarks,
        // A simulated link says nothing; a robot's (or its recording's) is worth reading.
        base_link: (!has_truth).then_some(outcome.final_state.base_link),
        streams: crate::summary::StreamSummary::of(&outcome.final_state.streams),
        battery_v: outcome.final_state.battery.map(|battery| battery.voltage_v),
        robots: Vec::new(),
    };
    RunResult {
        summary,
        trajectory: outcome.trajectory,
        floor,
        grid,
        topo: topo_map,
        rings: outcome.rings.unwrap_or_default(),
        landmark_stats,
        known_rings,
        final_state: outcome.final_state,
        fault: None,
        others: Vec::new(),
    }
}

/// The estimate's position and heading errors against the truth over a trajectory
/// (its samples with a truth).
/// The mean normalized estimation error squared over the samples with a truth and a
/// covariance: `eᵀ P⁻¹ e` of the error (x, y, θ). An honest filter averages 3 (the state's
/// dimension); far above, it is over-confident; far below, too cautious.
pub(crate) fn mean_nees(trajectory: &[TrajectorySample]) -> Option<f64> {
    let values: Vec<f64> = trajectory
        .iter()
        .filter_map(|sample| {
            let truth = sample.truth?;
            let rows = sample.covariance?;
            let covariance = nalgebra::Matrix3::from_fn(|row, column| rows[row][column]);
            let error = nalgebra::Vector3::new(
                truth.x_m - sample.estimate.x_m,
                truth.y_m - sample.estimate.y_m,
                sample.estimate.heading_difference(&truth),
            );
            let nees = (error.transpose() * covariance.try_inverse()? * error)[(0, 0)];
            nees.is_finite().then_some(nees)
        })
        .collect();
    (!values.is_empty()).then(|| values.iter().sum::<f64>() / values.len() as f64)
}

pub(crate) fn pose_errors(trajectory: &[TrajectorySample]) -> (ErrorStats, ErrorStats) {
    let (position, heading): (Vec<f64>, Vec<f64>) = trajectory
        .iter()
        .filter_map(|sample| {
            let truth = sample.truth?;
            Some((
                sample.estimate.distance_to(&truth),
                truth.heading_difference(&sample.estimate).abs(),
            ))
        })
        .unzip();
    (ErrorStats::of(&position), ErrorStats::of(&heading))
}

fn milliseconds(duration: Duration) -> f64 {
    duration.as_secs_f64() * 1000.0
}

pub(crate) fn schema_summaries(report: &SchedulerReport) -> BTreeMap<String, SchemaSummary> {
    report
        .stats
        .schemas
        .iter()
        .map(|stats| {
            (
                stats.name.to_owned(),
                SchemaSummary {
                    runs: stats.run_count,
                    period_ms: stats.period_ms,
                    late_ms_p50: milliseconds(stats.lateness_p50),
                    late_ms_p99: milliseconds(stats.lateness_p99),
                    late_ms_max: milliseconds(stats.lateness_max),
                    busy_ms: milliseconds(stats.busy_total),
                },
            )
        })
        .collect()
}

/// Scores the grid against the world on the world's own raster.
pub(crate) fn map_summary(grid: &EvidenceGrid, world: &World, start: Pose2D) -> Option<MapSummary> {
    let origin = world.origin();
    let resolution_m = world.resolution_m();
    let raster = TruthRaster {
        min_x_m: origin.x_m,
        min_y_m: origin.y_m,
        max_x_m: origin.x_m + world.width_cells() as f64 * resolution_m,
        max_y_m: origin.y_m + world.height_cells() as f64 * resolution_m,
        resolution_m,
    };
    match mage_grid::map_quality(
        grid,
        |x_m, y_m| world.is_occupied_at(x_m, y_m),
        &raster,
        (start.x_m, start.y_m),
    ) {
        Ok(quality) => Some(MapSummary {
            coverage: quality.coverage,
            wall_precision: quality.wall_precision,
            wall_recall: quality.wall_recall,
            log_loss_bits: quality.log_loss_bits,
            cells: quality.cells,
            resolution_m: quality.resolution_m,
        }),
        Err(error) => {
            tracing::warn!(%error, "the map could not be scored against the world");
            None
        }
    }
}

/// The last return-home phase: whether the planner saw it arrive, and (with a truth) how
/// far from the start the robot truly was when it ended.
pub(crate) fn return_home_summary(
    phases: &[PhaseRecord],
    trajectory: &[TrajectorySample],
    start: Pose2D,
) -> Option<ReturnHomeSummary> {
    let phase = phases
        .iter()
        .rev()
        .find(|phase| phase.mode == "return-home")?;
    let at_end = trajectory
        .iter()
        .take_while(|sample| sample.sim_seconds <= phase.ended_s + 1e-9)
        .last()
        .or_else(|| trajectory.first());
    Some(ReturnHomeSummary {
        // The planner's own words for an arrival (see `PhaseRecord::outcome`).
        reached: phase.outcome == "goal reached",
        final_distance_m: at_end
            .and_then(|sample| sample.truth)
            .map(|truth| truth.distance_to(&start)),
        seconds: phase.ended_s - phase.started_s,
    })
}

/// How long a stop has before a second Ctrl-C or SIGTERM may end the process at once: the
/// time to stop the motors and send the base's shutdown sequence.
pub const SECOND_SIGNAL_GRACE: Duration = Duration::from_secs(2);

/// A stop asked for from outside the run, for [`RunSettings::stop`]: the first Ctrl-C or
/// SIGTERM resolves it; a second one, once the run has had [`SECOND_SIGNAL_GRACE`] to
/// stop, ends the process at once (exit code 130).
///
/// The signals are watched on a thread of their own, so that the run's runtime needs no
/// I/O driver: under paused time a runtime with one polls it at every step of the clock,
/// and that cost a simulated run a tenth of its speed.
#[must_use]
pub fn stop_on_signal() -> Pin<Box<dyn Future<Output = ()> + Send>> {
    let (sender, receiver) = oneshot::channel();
    let watcher = std::thread::Builder::new()
        .name("signals".to_owned())
        .spawn(move || {
            let runtime = match tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
            {
                Ok(runtime) => runtime,
                Err(error) => {
                    tracing::warn!(%error, "cannot watch for Ctrl-C; the run ends by itself");
                    return;
                }
            };
            runtime.block_on(async move {
                stop_signal().await;
                let _ = sender.send(());
                // The signals' own runtime keeps the wall clock, whatever the run's does.
                let first = tokio::time::Instant::now();
                loop {
                    stop_signal().await;
                    if first.elapsed() >= SECOND_SIGNAL_GRACE {
                        eprintln!("interrupted again: exiting at once");
                        // No destructor runs: the terminal is given back here.
                        crate::terminal::restore();
                        std::process::exit(130);
                    }
                    eprintln!(
                        "stopping: the motors stop and the files are finished; interrupt again to quit at once"
                    );
                }
            });
        });
    if let Err(error) = watcher {
        tracing::warn!(%error, "cannot watch for Ctrl-C; the run ends by itself");
    }
    Box::pin(async move {
        if receiver.await.is_err() {
            std::future::pending::<()>().await;
        }
    })
}

/// Resolves when the process is asked to stop: SIGINT (Ctrl-C) or SIGTERM.
pub async fn stop_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        match signal(SignalKind::terminate()) {
            Ok(mut terminate) => {
                tokio::select! {
                    biased;
                    _ = tokio::signal::ctrl_c() => {}
                    _ = terminate.recv() => {}
                }
            }
            Err(error) => {
                tracing::warn!(%error, "cannot watch for SIGTERM; Ctrl-C still stops");
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_schemas_follow_the_sources() {
        let all = Capabilities {
            frames: true,
            head: true,
            dispenser: true,
        };
        assert_eq!(
            schema_names(all).unwrap(),
            [
                "wander",
                "stalled",
                "goalpoint",
                "teleop",
                "map",
                "path",
                "frontier",
                "lm",
                "droplm",
                "survey"
            ]
        );
        assert_eq!(
            schema_names(Capabilities::default()).unwrap(),
            [
                "wander",
                "stalled",
                "goalpoint",
                "teleop",
                "map",
                "path",
                "frontier"
            ]
        );
        let camera_only = Capabilities {
            frames: true,
            ..Capabilities::default()
        };
        assert_eq!(schema_names(camera_only).unwrap().last(), Some(&"lm"));
        // A head with nothing to look through sweeps for nobody.
        let head_only = Capabilities {
            head: true,
            ..Capabilities::default()
        };
        assert_eq!(schema_names(head_only).unwrap().last(), Some(&"frontier"));
    }
}
