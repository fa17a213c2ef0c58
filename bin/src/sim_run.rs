//! One simulated run: the world, the simulated base, the reactive layer, the middle
//! layer's scheduler and the planner, and the measuring side, all on one current-thread
//! tokio runtime so that the same seed gives the same run, bit for bit.

use crate::stack::{Stack, StackError, StackLinks, StackOptions};
use crate::summary::{
    ErrorStats, LandmarkSummary, MapSummary, PhaseSummary, ReturnHomeSummary, SchemaSummary,
    Summary, TopoSummary,
};
use mage_grid::{EvidenceGrid, GridConfig, TruthRaster};
use mage_planner::{Mission, MissionError, PhaseRecord};
use mage_reactive::ReactiveParameters;
use mage_robot::{
    BaseDriver, BaseLink, DriverError, HeadDriver, HeadLink, Pose2D, RobotProfile, RobotState,
    RunClock,
};
use mage_schema::{MiddleSymbols, SchedulerReport};
use mage_sim::{CameraConfig, GroundTruth, SimBase, SimConfig, SimHead, World, WorldError};
use mage_topo::TopoMap;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

/// How often the measuring side samples the pose error.
const SAMPLE_PERIOD: Duration = Duration::from_secs(1);

/// Which world to run in.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum WorldChoice {
    /// A world built into the binary (`mage worlds` lists them).
    Builtin(String),
    /// A ROS map_server YAML file.
    File(PathBuf),
}

impl WorldChoice {
    /// `NAME` or `PATH.yaml`: anything ending in `.yaml`/`.yml` or containing a path
    /// separator is a file.
    #[must_use]
    pub fn parse(text: &str) -> Self {
        let looks_like_file = text.ends_with(".yaml")
            || text.ends_with(".yml")
            || text.contains(std::path::MAIN_SEPARATOR)
            || text.contains('/');
        if looks_like_file {
            Self::File(PathBuf::from(text))
        } else {
            Self::Builtin(text.to_owned())
        }
    }

    /// Loads the world.
    ///
    /// # Errors
    /// The simulator's error, naming the file or the unknown name.
    pub fn load(&self) -> Result<World, WorldError> {
        match self {
            Self::Builtin(name) => World::builtin(name),
            Self::File(path) => World::load(path),
        }
    }

    /// How the world is named in the summary.
    #[must_use]
    pub fn label(&self) -> String {
        match self {
            Self::Builtin(name) => name.clone(),
            Self::File(path) => path.display().to_string(),
        }
    }
}

/// Where a run's Rerun recording goes.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum VizTarget {
    #[default]
    None,
    /// Save to an `.rrd` file.
    Save(PathBuf),
    /// Stream to a running viewer (`None`: the default local address).
    Connect(Option<String>),
    /// Start the `rerun` viewer found on PATH and stream to it (`--spawn`).
    Spawn,
}

impl VizTarget {
    /// The target the `--rrd PATH`, `--connect [URL]` (an empty URL: the default address)
    /// and `--spawn` flags ask for; `--spawn` wins, then `--rrd`.
    #[must_use]
    pub fn from_flags(rrd: Option<&PathBuf>, connect: Option<&String>, spawn: bool) -> Self {
        match (rrd, connect) {
            _ if spawn => Self::Spawn,
            (Some(path), _) => Self::Save(path.clone()),
            (None, Some(url)) if url.is_empty() => Self::Connect(None),
            (None, Some(url)) => Self::Connect(Some(url.clone())),
            (None, None) => Self::None,
        }
    }
}

/// How the robot knows where it is (`--localize`): `off`, `truth` (the simulator's
/// true pose fed to the layers instead of odometry, an oracle for measuring the mapping
/// on its own), or one of the landmark gains of `mage-landmark`.
pub type Localize = mage_landmark::LocalizeMode;

/// A `--localize` value that cannot be read.
pub type LocalizeError = mage_landmark::LocalizeModeError;

/// Everything that decides a simulated run.
#[derive(Debug, Clone)]
pub struct SimRunOptions {
    pub world: WorldChoice,
    /// The start pose in the map frame; the world's default start if `None`.
    pub start: Option<Pose2D>,
    pub duration: Duration,
    pub seed: u64,
    /// Pace the run at wall-clock speed instead of running as fast as possible.
    pub realtime: bool,
    pub viz: VizTarget,
    /// The planner's mission (`--mission`), e.g. `explore:10m,survey:1m,explore:4m`.
    pub mission: String,
    /// Overrides of the period table (`--periods name=ms,...`).
    pub periods: Option<String>,
    /// The bottom layer's scale factors and repulsion.
    pub reactive: ReactiveParameters,
    /// Show a progress bar on the terminal (hidden anyway when stderr is not a terminal).
    pub progress: bool,
    pub localize: Localize,
    /// The evidence grid's size and resolution.
    pub grid: GridConfig,
    /// Record the run to this MCAP file (`--mcap`, see [`crate::record`]).
    pub mcap: Option<PathBuf>,
}

impl SimRunOptions {
    /// Ten minutes in `hicks` with seed 1, as `mage` alone runs.
    #[must_use]
    pub fn new(world: WorldChoice) -> Self {
        Self {
            world,
            start: None,
            duration: Duration::from_secs(600),
            seed: 1,
            realtime: false,
            viz: VizTarget::None,
            mission: "explore".to_owned(),
            periods: None,
            reactive: ReactiveParameters::default(),
            progress: false,
            localize: Localize::default(),
            grid: GridConfig::default(),
            mcap: None,
        }
    }
}

/// One sample of the measuring side.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajectorySample {
    pub sim_seconds: f64,
    pub truth: Pose2D,
    /// The robot's own estimate (odometry in the map frame until localization lands).
    pub estimate: Pose2D,
}

/// What a run produced.
#[derive(Debug, Clone)]
pub struct SimRunResult {
    pub summary: Summary,
    pub trajectory: Vec<TrajectorySample>,
    pub world: Arc<World>,
    /// The evidence grid the robot built (none if the map schema never ran).
    pub grid: Option<EvidenceGrid>,
    /// The topological map the robot laid (none if the path schema never ran).
    pub topo: Option<TopoMap>,
    /// The rings on the floor at the end, where they truly are.
    pub rings: Vec<mage_sim::PlacedRing>,
    /// What the landmark schemas did, with their logs of sightings and corrections.
    pub landmark_stats: Option<mage_landmark::LandmarkStats>,
    /// The rings where the robot believes it dropped them.
    pub known_rings: Option<mage_landmark::KnownRings>,
}

/// Why a run could not start or went wrong.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// Bad input: the program should exit with code 2.
    #[error(transparent)]
    World(#[from] WorldError),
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
    Mission(#[from] MissionError),
    #[error(transparent)]
    Stack(#[from] StackError),
    #[error("cannot start the runtime: {0}")]
    Runtime(#[source] std::io::Error),
    #[error("the simulated base failed: {0}")]
    Driver(#[from] DriverError),
    #[error("a task of the run panicked: {0}")]
    TaskPanicked(String),
    #[error(transparent)]
    Record(#[from] crate::record::RecordError),
    #[cfg(feature = "rerun")]
    #[error("rerun: {0}")]
    Viz(String),
}

impl RunError {
    /// True for errors caused by the user's input (exit code 2).
    #[must_use]
    pub fn is_bad_input(&self) -> bool {
        matches!(
            self,
            Self::World(_) | Self::StartBlocked { .. } | Self::Mission(_)
        ) || matches!(self, Self::Stack(error) if error.is_bad_input())
    }
}

/// Runs one simulated run to its end and measures it.
///
/// # Errors
/// A world that does not load, a start pose where the robot does not fit, or a failure of
/// a task of the run.
pub fn run_sim(options: &SimRunOptions) -> Result<SimRunResult, RunError> {
    let mission = Mission::parse(&options.mission)?;
    let world = Arc::new(options.world.load()?);
    let profile = RobotProfile::magellan_pro();
    let start = options.start.unwrap_or_else(|| world.default_start());
    // The simulator's own collision test: the distance field it moves the body through.
    if world.clearance_at(start.x_m, start.y_m) < profile.body_radius_m {
        return Err(RunError::StartBlocked {
            x_m: start.x_m,
            y_m: start.y_m,
            theta_rad: start.theta_rad,
            radius_m: profile.body_radius_m,
        });
    }
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .start_paused(!options.realtime)
        .build()
        .map_err(RunError::Runtime)?;
    #[allow(
        clippy::disallowed_methods,
        reason = "wall time is measured, not used: it feeds only wall_seconds"
    )]
    let wall_start = std::time::Instant::now();
    let outcome = runtime.block_on(drive(options, mission, &world, &profile, start))?;
    let Outcome {
        trajectory,
        truth,
        mut middle,
        phases,
        rings,
    } = outcome;
    let landmark_stats = middle
        .blackboard
        .products
        .remove::<mage_landmark::LandmarkStats>();
    let known_rings = middle
        .blackboard
        .products
        .remove::<mage_landmark::KnownRings>();
    let landmarks = landmark_stats.as_ref().map(|stats| LandmarkSummary {
        dropped: stats.dropped,
        sightings: stats.sightings,
        accepted: stats.accepted,
        rejected: stats.rejected,
        corrections: stats.corrections,
        mean_correction_m: stats.mean_correction_m(),
        mean_correction_rad: stats.mean_correction_rad(),
    });
    let grid = middle.blackboard.products.remove::<EvidenceGrid>();
    let topo_map = middle.blackboard.products.remove::<TopoMap>();
    let map = grid
        .as_ref()
        .and_then(|grid| map_summary(grid, &world, start));
    let topo = topo_map.as_ref().map(|topo| TopoSummary {
        nodes: topo.node_count(),
        edges: topo.edge_count(),
        connected: topo.is_connected(),
    });
    let return_home = return_home_summary(&phases, &trajectory, start);
    let wall_seconds = wall_start.elapsed().as_secs_f64();

    let sim_seconds = options.duration.as_secs_f64();
    let (pose_error_m, heading_error_rad) = pose_errors(&trajectory);
    let summary = Summary {
        world: options.world.label(),
        seed: options.seed,
        start: [start.x_m, start.y_m, start.theta_rad],
        sim_seconds,
        wall_seconds,
        real_time_factor: if wall_seconds > 0.0 {
            sim_seconds / wall_seconds
        } else {
            f64::INFINITY
        },
        distance_m: truth.distance_m,
        contacts: truth.contacts,
        pose_error_m,
        heading_error_rad,
        schemas: schema_summaries(&middle),
        stuck_escapes: middle.stats.stuck_escapes,
        mission: phases.into_iter().map(PhaseSummary::from).collect(),
        map,
        topo,
        return_home,
        landmarks,
    };
    Ok(SimRunResult {
        summary,
        trajectory,
        world,
        grid,
        topo: topo_map,
        rings,
        landmark_stats,
        known_rings,
    })
}

/// The estimate's position and heading errors against the truth over a trajectory.
pub(crate) fn pose_errors(trajectory: &[TrajectorySample]) -> (ErrorStats, ErrorStats) {
    let position: Vec<f64> = trajectory
        .iter()
        .map(|sample| sample.estimate.distance_to(&sample.truth))
        .collect();
    let heading: Vec<f64> = trajectory
        .iter()
        .map(|sample| sample.truth.heading_difference(&sample.estimate).abs())
        .collect();
    (ErrorStats::of(&position), ErrorStats::of(&heading))
}

/// What the tasks of a run hand back.
struct Outcome {
    trajectory: Vec<TrajectorySample>,
    truth: GroundTruth,
    middle: SchedulerReport,
    phases: Vec<PhaseRecord>,
    /// The rings on the floor at the end, where they truly are.
    rings: Vec<mage_sim::PlacedRing>,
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

fn joined<T>(result: Result<T, tokio::task::JoinError>) -> Result<T, RunError> {
    result.map_err(|error| RunError::TaskPanicked(error.to_string()))
}

/// The run itself, inside the runtime.
async fn drive(
    options: &SimRunOptions,
    mission: Mission,
    world: &Arc<World>,
    profile: &RobotProfile,
    start: Pose2D,
) -> Result<Outcome, RunError> {
    let clock = RunClock::start();
    let shutdown = CancellationToken::new();
    let (state_tx, state_rx) = watch::channel(RobotState::for_profile(profile));
    let (command_tx, command_rx) = watch::channel(None);

    let mut stack_options = StackOptions::new(profile, mission, start);
    stack_options.periods.clone_from(&options.periods);
    stack_options.reactive = options.reactive;
    stack_options.realtime = options.realtime;
    stack_options.grid = options.grid;
    let maps_recorded = crate::record::SimRecording::observe_maps(options, &mut stack_options);
    #[cfg(feature = "rerun")]
    let (maps_seen, landmarks_seen) = crate::viz::observe(
        &options.viz,
        &mut stack_options,
        maps_recorded.as_ref().map(|recorded| &recorded.maps),
    );
    let commands_seen = command_rx.clone();

    let mut config = SimConfig::new(options.seed, start);
    config.profile = profile.clone();
    config.perfect_odometry = options.localize == Localize::Truth;
    let (base, truth_rx) = SimBase::new(Arc::clone(world), config);
    // The camera head and the ring dispenser, and the landmark schemas that use them.
    let (head, head_channels) = SimHead::new(
        Arc::clone(world),
        CameraConfig {
            seed: options.seed,
            ..CameraConfig::default()
        },
        truth_rx.clone(),
    );
    let (head_command_tx, head_command_rx) = watch::channel(None);
    stack_options.extra_schemas = crate::stack::landmark_schemas(
        options.localize,
        Some(head_command_tx),
        Some(head_channels.drops.clone()),
    );
    let stack = Stack::spawn(
        profile,
        stack_options,
        StackLinks {
            state: state_rx.clone(),
            commands: command_tx,
            clock,
            shutdown: shutdown.clone(),
        },
    )?;

    let head_task = tokio::spawn(head.run(HeadLink {
        state: state_tx.clone(),
        commands: head_command_rx,
        clock,
        shutdown: shutdown.clone(),
    }));
    let driver = tokio::spawn(base.run(BaseLink {
        state: state_tx,
        commands: command_rx,
        clock,
        shutdown: shutdown.clone(),
    }));
    let recording = crate::record::SimRecording::start(
        options,
        profile,
        start,
        &stack,
        &state_rx,
        commands_seen,
        &truth_rx,
        maps_recorded,
        clock,
        &shutdown,
    )?;

    #[cfg(feature = "rerun")]
    let viz = crate::viz::Viz::open(&options.viz, world, profile)?.map(|viz| {
        tokio::spawn(viz.run(
            crate::viz::Sources {
                state: state_rx.clone(),
                truth: truth_rx.clone(),
                symbols: stack.symbols.clone(),
                mode: stack.mode.clone(),
                periods: stack.periods.clone(),
                schema_stats: stack.schema_stats.clone(),
                maps: maps_seen,
                rings: Some(head_channels.rings.clone()),
                landmarks: landmarks_seen,
            },
            clock,
            shutdown.clone(),
        ))
    });

    let sampler = tokio::spawn(sample(
        state_rx,
        truth_rx.clone(),
        stack.symbols.clone(),
        clock,
        options.duration,
        options.progress,
    ));
    let trajectory = joined(sampler.await)?;
    if let Some(recording) = &recording {
        recording.samples(&trajectory);
    }
    shutdown.cancel();

    let driver_result = joined(driver.await)?;
    let head_result = joined(head_task.await)?;
    let layers = stack.join().await?;
    if let Some(recording) = recording {
        recording.join().await?;
    }
    #[cfg(feature = "rerun")]
    if let Some(viz) = viz {
        joined(viz.await)?;
    }
    driver_result?;
    head_result?;
    let truth = *truth_rx.borrow();
    let rings = head_channels.rings.borrow().clone();
    Ok(Outcome {
        trajectory,
        truth,
        middle: layers.middle,
        phases: layers.phases,
        rings,
    })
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

/// The last return-home phase: whether the planner saw it arrive, and how far from the
/// start the robot truly was when it ended.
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
        .or_else(|| trajectory.first())?;
    Some(ReturnHomeSummary {
        // The planner's own words for an arrival (see `PhaseRecord::outcome`).
        reached: phase.outcome == "goal reached",
        final_distance_m: at_end.truth.distance_to(&start),
        seconds: phase.ended_s - phase.started_s,
    })
}

/// The measuring side: every simulated second, the robot's own estimate against the
/// truth. It ends the run when the duration has passed.
async fn sample(
    state: watch::Receiver<RobotState>,
    truth: watch::Receiver<GroundTruth>,
    symbols: watch::Receiver<MiddleSymbols>,
    clock: RunClock,
    duration: Duration,
    progress: bool,
) -> Vec<TrajectorySample> {
    let bar = if progress {
        let bar = indicatif::ProgressBar::new(duration.as_secs());
        if let Ok(style) = indicatif::ProgressStyle::with_template(
            "{spinner} simulated {pos}/{len} s [{bar:40}] {per_sec} eta {eta}",
        ) {
            bar.set_style(style.progress_chars("=> "));
        }
        bar
    } else {
        indicatif::ProgressBar::hidden()
    };
    let mut samples = Vec::with_capacity(duration.as_secs() as usize + 1);
    let mut ticks = tokio::time::interval_at(clock.instant_of(SAMPLE_PERIOD), SAMPLE_PERIOD);
    ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        ticks.tick().await;
        let now = clock.now();
        if now > duration {
            break;
        }
        let odometry = state.borrow().odometry;
        let truth_now = *truth.borrow();
        // The middle layer's estimate, with the latest odometry.
        let map_from_odom = symbols.borrow().map_from_odom;
        let estimate = odometry.map_or(map_from_odom, |odometry| {
            map_from_odom.compose(&odometry.pose_in_odom)
        });
        samples.push(TrajectorySample {
            sim_seconds: now.as_secs_f64(),
            truth: truth_now.pose,
            estimate,
        });
        bar.set_position(now.as_secs());
        if now >= duration {
            break;
        }
    }
    bar.finish_and_clear();
    samples
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn world_choice_tells_names_from_paths() {
        assert_eq!(
            WorldChoice::parse("hicks"),
            WorldChoice::Builtin("hicks".into())
        );
        assert_eq!(
            WorldChoice::parse("maps/office.yaml"),
            WorldChoice::File(PathBuf::from("maps/office.yaml"))
        );
        assert_eq!(
            WorldChoice::parse("office.yml"),
            WorldChoice::File(PathBuf::from("office.yml"))
        );
    }
}
