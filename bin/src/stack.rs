//! The three layers over whatever drivers feed the state: the middle layer's scheduler
//! with every schema, the planner that drives it through the period table, and the
//! reactive layer that alone commands the motors. `mage sim` puts them over the
//! simulated base, `mage robot` over the rFlex and VC-C4 drivers; the layers cannot tell.

use mage_grid::{GridConfig, GridError, MapSchema};
use mage_planner::{
    CommandRequest, CurrentMode, Mission, PhaseRecord, Planner, PlannerConfig, PlannerError,
    PlannerLinks,
};
use mage_reactive::{ReactiveLayer, ReactiveParameters, ReactiveReport};
use mage_robot::Stamp;
use mage_robot::{MotionCommand, Pose2D, RobotProfile, RobotState, RunClock};
use mage_schema::{
    Blackboard, GoalRequest, MiddleSymbols, PeriodError, PeriodTable, Scheduler, SchedulerConfig,
    SchedulerError, SchedulerLinks, SchedulerReport, SchedulerStats, Schema, Teleop, TeleopDemand,
    Waypoint,
};
use mage_topo::{FrontierConfig, FrontierSchema, PathSchema, TopoConfig, TopoError};
use std::time::Duration;
use tokio::sync::{mpsc, watch};
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;

/// How the layers are set up for one run.
pub struct StackOptions {
    pub mission: Mission,
    /// Overrides of the period table (`--periods name=ms,...`).
    pub periods: Option<String>,
    pub reactive: ReactiveParameters,
    /// The robot's pose in the map frame when the run starts (the odom frame's origin).
    pub start_in_map: Pose2D,
    /// Paced by the wall clock: the scheduler wakes precisely (see [`crate::PRECISE_WAKE`]).
    pub realtime: bool,
    pub grid: GridConfig,
    pub topo: TopoConfig,
    /// Schemas beyond the standard, map and path schemas (the landmark schemas that the
    /// run's sources allow: see [`crate::run::schema_names`]).
    pub extra_schemas: Vec<Box<dyn Schema>>,
    /// Read-only taps on the blackboard for the viewer and the recorder.
    pub observers: Vec<mage_schema::Observer>,
    /// Maps of an earlier run the blackboard starts with (`--map-in`).
    pub prior: Option<crate::prior::PriorMap>,
    /// Someone reads the schemas' statistics as the run goes (the view, the console):
    /// without one the scheduler skips their percentiles (`mage bench`: 9 % of a
    /// thirty-robot run's time was spent on them).
    pub watch_schema_stats: bool,
}

impl std::fmt::Debug for StackOptions {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        formatter
            .debug_struct("StackOptions")
            .field("mission", &self.mission)
            .field("periods", &self.periods)
            .field("start_in_map", &self.start_in_map)
            .field("realtime", &self.realtime)
            .finish_non_exhaustive()
    }
}

impl StackOptions {
    /// The paper's layers with default maps, for `mission`, starting at `start_in_map`;
    /// the topological map's corridors as wide as `profile`'s robot needs ([`corridor_width_m`]).
    #[must_use]
    pub fn new(profile: &RobotProfile, mission: Mission, start_in_map: Pose2D) -> Self {
        Self {
            mission,
            periods: None,
            reactive: ReactiveParameters::default(),
            start_in_map,
            realtime: false,
            grid: GridConfig::default(),
            topo: TopoConfig {
                corridor_width_m: corridor_width_m(profile),
                ..TopoConfig::default()
            },
            extra_schemas: Vec::new(),
            observers: Vec::new(),
            prior: None,
            watch_schema_stats: true,
        }
    }
}

/// The channels between the layers and the drivers.
#[derive(Debug)]
pub struct StackLinks {
    /// The state the drivers publish.
    pub state: watch::Receiver<RobotState>,
    /// Where the reactive layer's motor commands go (the base driver reads them).
    pub commands: watch::Sender<Option<MotionCommand>>,
    pub clock: RunClock,
    pub shutdown: CancellationToken,
}

/// Why the layers could not be set up, or failed.
#[derive(Debug, thiserror::Error)]
pub enum StackError {
    #[error("--periods: {0}")]
    Periods(#[from] PeriodError),
    #[error("--mission: {0}")]
    Planner(#[from] PlannerError),
    #[error("the middle layer: {0}")]
    Scheduler(#[from] SchedulerError),
    #[error("the evidence grid: {0}")]
    Grid(#[from] GridError),
    #[error("the topological map: {0}")]
    Topo(#[from] TopoError),
    #[error("a layer's task panicked: {0}")]
    TaskPanicked(String),
}

impl StackError {
    /// True for errors caused by the user's input (exit code 2).
    #[must_use]
    pub fn is_bad_input(&self) -> bool {
        matches!(self, Self::Periods(_) | Self::Planner(_))
    }
}

/// The running layers and what can be watched of them.
#[derive(Debug)]
pub struct Stack {
    pub symbols: watch::Receiver<MiddleSymbols>,
    pub mode: watch::Receiver<CurrentMode>,
    /// The period table as the planner writes it.
    pub periods: watch::Receiver<PeriodTable>,
    pub schema_stats: watch::Receiver<SchedulerStats>,
    /// The combined bias the middle layer hands the reactive layer.
    pub bias: watch::Receiver<Option<mage_robot::MotorBias>>,
    /// The operator's commands to the planner ([`crate::control`]).
    pub commands: mpsc::Sender<CommandRequest>,
    /// What the operator asks of the teleop schema (keys, a joystick).
    pub teleop: watch::Sender<TeleopDemand>,
    /// Each command the planner took, as its line ([`crate::control::line_of`]), with
    /// when: for the recording.
    pub operator_log: tokio::sync::broadcast::Sender<(Stamp, String)>,
    middle: JoinHandle<SchedulerReport>,
    top: JoinHandle<Vec<PhaseRecord>>,
    reactive: JoinHandle<ReactiveReport>,
}

/// What the layers hand back at the end.
#[derive(Debug)]
pub struct StackReport {
    pub middle: SchedulerReport,
    pub phases: Vec<PhaseRecord>,
    pub reactive: ReactiveReport,
}

/// Every schema the layers run: the motor schemas and `teleop` (over `teleop`), then
/// `map`, `path` and `frontier`, then `extra`.
///
/// # Errors
/// A grid or topological-map configuration that cannot work.
pub fn all_schemas(
    profile: &RobotProfile,
    grid: GridConfig,
    topo: TopoConfig,
    teleop: watch::Receiver<TeleopDemand>,
    extra: Vec<Box<dyn Schema>>,
) -> Result<Vec<Box<dyn Schema>>, StackError> {
    let mut schemas = mage_schema::standard_schemas();
    schemas.push(Box::new(Teleop::new(teleop)));
    schemas.push(Box::new(MapSchema::new(profile.clone(), grid)?));
    schemas.push(Box::new(PathSchema::new(topo)?));
    schemas.push(Box::new(FrontierSchema::new(FrontierConfig {
        clearance_m: profile.body_radius_m + FRONTIER_MARGIN_M,
        ..FrontierConfig::default()
    })?));
    schemas.extend(extra);
    Ok(schemas)
}

impl Stack {
    /// Starts the three layers as tasks on the current runtime.
    ///
    /// # Errors
    /// A bad `--periods` or a mission the schemas cannot carry out, or a bad map
    /// configuration.
    pub fn spawn(
        profile: &RobotProfile,
        options: StackOptions,
        links: StackLinks,
    ) -> Result<Self, StackError> {
        let StackOptions {
            mission,
            periods,
            reactive,
            start_in_map,
            realtime,
            grid,
            topo,
            extra_schemas,
            observers,
            prior,
            watch_schema_stats,
        } = options;
        let (bias_tx, bias_rx) = watch::channel(None);
        let bias_seen = bias_rx.clone();
        let (periods_tx, periods_rx) = watch::channel(PeriodTable::new());
        let (goals_tx, goals_rx) = watch::channel(GoalRequest::default());
        let (teleop_tx, teleop_rx) = watch::channel(TeleopDemand::default());
        let mut scheduler = Scheduler::new(
            all_schemas(profile, grid, topo, teleop_rx, extra_schemas)?,
            SchedulerConfig {
                start_in_map,
                precise_wake: if realtime {
                    crate::PRECISE_WAKE
                } else {
                    Duration::ZERO
                },
                ..SchedulerConfig::default()
            },
            SchedulerLinks {
                state: links.state.clone(),
                periods: periods_rx,
                goals: goals_rx,
                bias: bias_tx,
                clock: links.clock,
            },
        )?;
        for observer in observers {
            scheduler.add_observer(observer);
        }
        if let Some(prior) = prior {
            // The map, path and landmark schemas find these and carry on from them.
            let products = &mut scheduler.blackboard_mut().products;
            products.insert(prior.grid);
            if let Some(topo) = prior.topo {
                products.insert(topo);
            }
            if !prior.rings.is_empty() {
                let mut rings = mage_landmark::KnownRings::default();
                for (x_m, y_m) in prior.rings {
                    rings.add(x_m, y_m, Stamp::ZERO);
                }
                products.insert(rings);
            }
        }
        let mut base_periods =
            PeriodTable::paper_default().restricted_to(&scheduler.schema_names());
        if let Some(spec) = &periods {
            base_periods.apply_overrides(spec)?;
        }
        let symbols = scheduler.symbols();
        let schema_stats = if watch_schema_stats {
            scheduler.stats()
        } else {
            watch::channel(mage_schema::SchedulerStats::default()).1
        };
        let periods_seen = periods_tx.subscribe();
        let mut planner_config = PlannerConfig::new(base_periods, Waypoint::of_pose(&start_in_map));
        planner_config.battery = profile.battery;
        let planner = Planner::new(
            mission,
            planner_config,
            PlannerLinks {
                periods: periods_tx,
                goals: goals_tx,
                symbols: symbols.clone(),
                clock: links.clock,
            },
        )?;
        let (commands_tx, commands_rx) = mpsc::channel(OPERATOR_QUEUE);
        let (planner_tx, planner_rx) = mpsc::channel(OPERATOR_QUEUE);
        let (operator_log, _) = tokio::sync::broadcast::channel(OPERATOR_LOG);
        tokio::spawn(log_commands(
            commands_rx,
            planner_tx,
            operator_log.clone(),
            links.clock,
        ));
        let planner = planner.with_commands(planner_rx);
        let mode = planner.mode();
        let reactive = tokio::spawn(mage_reactive::run(
            links.state,
            bias_rx,
            links.commands,
            links.clock,
            ReactiveLayer::new(profile, reactive),
            links.shutdown.clone(),
        ));
        let middle = tokio::spawn(scheduler.run(links.shutdown.clone()));
        let top = tokio::spawn(planner.run(links.shutdown));
        Ok(Self {
            symbols,
            mode,
            periods: periods_seen,
            schema_stats,
            bias: bias_seen,
            commands: commands_tx,
            teleop: teleop_tx,
            operator_log,
            middle,
            top,
            reactive,
        })
    }

    /// Waits for the layers to end (after the shutdown token is cancelled).
    ///
    /// # Errors
    /// A layer's task panicked.
    pub async fn join(self) -> Result<StackReport, StackError> {
        let reactive = joined(self.reactive.await)?;
        let middle = joined(self.middle.await)?;
        let phases = joined(self.top.await)?;
        Ok(StackReport {
            middle,
            phases,
            reactive,
        })
    }
}

fn joined<T>(result: Result<T, tokio::task::JoinError>) -> Result<T, StackError> {
    result.map_err(|error| StackError::TaskPanicked(error.to_string()))
}

/// How many operator commands wait for the planner at once.
const OPERATOR_QUEUE: usize = 8;

/// How many taken commands the log holds for a reader that falls behind.
const OPERATOR_LOG: usize = 64;

/// Hands each operator command to the planner and its answer back, and logs the commands
/// the planner took, with the instant it took them.
async fn log_commands(
    mut commands: mpsc::Receiver<CommandRequest>,
    planner: mpsc::Sender<CommandRequest>,
    log: tokio::sync::broadcast::Sender<(Stamp, String)>,
    clock: RunClock,
) {
    while let Some(CommandRequest { command, reply }) = commands.recv().await {
        let line = crate::control::line_of(&command);
        let (planner_reply, answer) = tokio::sync::oneshot::channel();
        if planner
            .send(CommandRequest {
                command,
                reply: planner_reply,
            })
            .await
            .is_err()
        {
            return;
        }
        let Ok(answer) = answer.await else {
            continue;
        };
        if answer.is_ok()
            && let Some(line) = line
        {
            let _ = log.send((clock.now(), line));
        }
        let _ = reply.send(answer);
    }
}

/// `droplm` drops a ring when the nearest known one is farther than this (paper 3.6.2).
pub const RING_SPACING_M: f64 = 3.0;

/// The width of the topological map's corridors: the robot's diameter plus the margin
/// the reactive layer keeps on each side. A string laid only as wide as the robot hugs
/// every corner, and the reactive layer, which keeps its distance from walls, cannot then
/// drive the legs it draws.
#[must_use]
pub fn corridor_width_m(profile: &RobotProfile) -> f64 {
    2.0 * (profile.body_radius_m + CORRIDOR_MARGIN_M)
}

/// See [`corridor_width_m`].
pub const CORRIDOR_MARGIN_M: f64 = 0.15;

/// How much farther than its radius the robot's centre keeps from any cell not known
/// free on a way to a frontier.
pub const FRONTIER_MARGIN_M: f64 = 0.05;

/// An observer that hands out the blackboard's map products at most once per `every`
/// of run time, for the viewer: clones of the grid and the graph, shared by `Arc`.
#[must_use]
pub fn map_snapshots(
    every: Duration,
) -> (mage_schema::Observer, watch::Receiver<Option<MapSnapshot>>) {
    let (sender, receiver) = watch::channel(None);
    let mut last: Option<Stamp> = None;
    let observer = move |now: Stamp, blackboard: &Blackboard| {
        if last.is_some_and(|last| now < last + every) {
            return;
        }
        last = Some(now);
        let grid = blackboard
            .products
            .get::<mage_grid::EvidenceGrid>()
            .cloned()
            .map(std::sync::Arc::new);
        let topo = blackboard
            .products
            .get::<mage_topo::TopoMap>()
            .cloned()
            .map(std::sync::Arc::new);
        sender.send_replace(Some(MapSnapshot {
            at: now,
            grid,
            topo,
            route: blackboard.goal.waypoints.iter().copied().collect(),
        }));
    };
    (Box::new(observer), receiver)
}

/// The maps as the middle layer held them at one instant.
#[derive(Debug, Clone)]
pub struct MapSnapshot {
    pub at: Stamp,
    pub grid: Option<std::sync::Arc<mage_grid::EvidenceGrid>>,
    pub topo: Option<std::sync::Arc<mage_topo::TopoMap>>,
    /// The waypoints the goal still has to pass (the planned path).
    pub route: Vec<Waypoint>,
}

/// What the landmark schemas did since the last look, for the viewer.
#[derive(Debug, Clone, Default)]
pub struct LandmarkEvents {
    /// Where the robot believes its rings are (sent whole when it changes).
    pub known: Option<Vec<(f64, f64)>>,
    pub sightings: Vec<mage_landmark::SightingRecord>,
    pub corrections: Vec<mage_landmark::CorrectionEvent>,
}

/// An observer that hands the viewer each new sighting and correction of the landmark
/// schemas, at every refresh, through a bounded channel of `capacity` batches (a batch
/// the viewer has no room for is dropped and counted, never waited for).
#[must_use]
pub fn landmark_events(
    capacity: usize,
) -> (
    mage_schema::Observer,
    tokio::sync::mpsc::Receiver<LandmarkEvents>,
) {
    let (sender, receiver) = tokio::sync::mpsc::channel(capacity.max(1));
    let (mut sightings_seen, mut corrections_seen, mut known_seen) = (0usize, 0usize, 0usize);
    let mut batches_dropped = 0u64;
    let observer = move |_now: Stamp, blackboard: &Blackboard| {
        let Some(stats) = blackboard.products.get::<mage_landmark::LandmarkStats>() else {
            return;
        };
        let known = blackboard
            .products
            .get::<mage_landmark::KnownRings>()
            .map_or(&[][..], |known| known.rings.as_slice());
        let events = LandmarkEvents {
            known: (known.len() != known_seen)
                .then(|| known.iter().map(|ring| (ring.x_m, ring.y_m)).collect()),
            sightings: stats
                .sighting_log
                .get(sightings_seen..)
                .unwrap_or_default()
                .to_vec(),
            corrections: stats
                .correction_log
                .get(corrections_seen..)
                .unwrap_or_default()
                .to_vec(),
        };
        if events.known.is_none() && events.sightings.is_empty() && events.corrections.is_empty() {
            return;
        }
        known_seen = known.len();
        sightings_seen = stats.sighting_log.len();
        corrections_seen = stats.correction_log.len();
        if sender.try_send(events).is_err() {
            batches_dropped += 1;
            if batches_dropped.is_power_of_two() {
                tracing::warn!(
                    batches_dropped,
                    "the viewer falls behind the landmark events"
                );
            }
        }
    };
    (Box::new(observer), receiver)
}
