//! `mage sim`'s sources: the world, the simulated base, the simulated head with its
//! camera and its ring dispenser, and the truth for measuring, handed to the one wiring
//! of a run ([`crate::run`]) on a current-thread tokio runtime, so that the same seed
//! gives the same run, bit for bit.

use crate::run::{
    BaseSource, DispenserSource, HeadSource, Measure, Measuring, RecordPlan, RunError, RunResult,
    RunSettings, RunSources,
};
use mage_grid::GridConfig;
use mage_planner::Mission;
use mage_reactive::ReactiveParameters;
use mage_robot::{Pose2D, RobotProfile};
use mage_sim::{CameraConfig, SimBase, SimConfig, SimFile, SimHead, World, WorldError};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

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
    /// How `--mcap` records the camera (`--mcap-camera`).
    pub mcap_camera: crate::record::CameraRecording,
    /// The robot (`magellan-pro` unless a test or `--profile` says otherwise).
    pub profile: RobotProfile,
    /// Every model of the simulator (`--sim-config`; the documented defaults).
    pub model: SimFile,
    /// People and doors (`--people FILE.yaml`); without it, a map_server world's sidecar
    /// `STEM.people.yaml` if there is one.
    pub people: Option<PathBuf>,
    /// Robots in the world (`--robots N`), each with its own drivers and three layers on
    /// the one runtime, seeing the others with every sensor. Robot 0 starts at `start`;
    /// robot `i` at `more_starts[i - 1]`, or else at a free place near robot 0.
    pub robots: usize,
    pub more_starts: Vec<Pose2D>,
    /// Ctrl-C and SIGTERM end the run early, as on the robot (the command line's runs).
    pub stop_on_signal: bool,
    /// The simulator's ring dispenser (`--dispenser sim`, the default); without it
    /// (`--dispenser none`) no rings are dropped and `droplm` is not installed.
    pub dispenser: bool,
    /// Maps of an earlier run to start from (`--map-in`).
    pub map_in: Option<std::path::PathBuf>,
    /// Moments robot 0 is picked up and set down elsewhere (`--kidnap-at`), unseen by its
    /// odometry.
    pub kidnaps: Vec<mage_sim::Kidnap>,
    /// The operator's ways in (the control socket, teleop, the console).
    pub operator: crate::control::OperatorOptions,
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
            map_in: None,
            kidnaps: Vec::new(),
            operator: crate::control::OperatorOptions::default(),
            reactive: ReactiveParameters::default(),
            progress: false,
            localize: Localize::default(),
            grid: GridConfig::default(),
            mcap: None,
            mcap_camera: crate::record::CameraRecording::default(),
            profile: RobotProfile::magellan_pro(),
            model: SimFile::default(),
            people: None,
            robots: 1,
            more_starts: Vec::new(),
            stop_on_signal: false,
            dispenser: true,
        }
    }
}

/// A simulated run's result (the same for every source: see [`RunResult`]).
pub type SimRunResult = RunResult;

/// Runs one simulated run to its end and measures it.
///
/// # Errors
/// A world that does not load, a start pose where the robot does not fit, or a failure of
/// a task of the run.
pub fn run_sim(options: &SimRunOptions) -> Result<SimRunResult, RunError> {
    let world = Arc::new(options.world.load()?);
    let actors = Arc::new(match (&options.people, &options.world) {
        (Some(path), _) => mage_sim::Actors::load(path)?,
        (None, WorldChoice::File(path)) => mage_sim::Actors::sidecar_of(path)?.unwrap_or_default(),
        (None, WorldChoice::Builtin(_)) => mage_sim::Actors::default(),
    });
    let profile = options.profile.clone();
    let start = options.start.unwrap_or_else(|| world.default_start());
    let (mission, prior) = crate::prior::prepare(
        options.map_in.as_deref(),
        &options.mission,
        &options.grid,
        &start,
    )?;
    let mission = Mission::parse(&mission)?;
    // The simulator's own collision test: the distance field it moves the body through.
    if world.clearance_at(start.x_m, start.y_m) < profile.body_radius_m {
        return Err(RunError::StartBlocked {
            x_m: start.x_m,
            y_m: start.y_m,
            theta_rad: start.theta_rad,
            radius_m: profile.body_radius_m,
        });
    }
    for kidnap in &options.kidnaps {
        let pose = kidnap.pose;
        if world.clearance_at(pose.x_m, pose.y_m) < profile.body_radius_m {
            return Err(RunError::KidnapBlocked {
                at_s: kidnap.at.as_secs_f64(),
                x_m: pose.x_m,
                y_m: pose.y_m,
                radius_m: profile.body_radius_m,
            });
        }
    }
    let starts = fleet_starts(options, &world, start, profile.body_radius_m)?;
    // The simulator file against this robot's camera (its limits depend on the lens
    // height), before anything runs.
    let mount = profile
        .camera
        .as_ref()
        .map_or_else(CameraConfig::default, CameraConfig::for_mount);
    options
        .model
        .camera_for(&mount)
        .validate()
        .map_err(|error| RunError::SimConfig(error.to_string()))?;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .start_paused(!options.realtime)
        .build()
        .map_err(RunError::Runtime)?;
    runtime.block_on(async {
        // Every robot's devices first, so that each can be handed the others' truth and
        // rings.
        let robots: Vec<SimRobot> = starts
            .iter()
            .enumerate()
            .map(|(index, start)| {
                SimRobot::new(
                    &robot_options(options, index),
                    &world,
                    &actors,
                    &profile,
                    *start,
                )
            })
            .collect();
        let truths: Vec<_> = robots.iter().map(|robot| robot.truth.clone()).collect();
        let rings: Vec<_> = robots
            .iter()
            .map(|robot| robot.channels.rings.clone())
            .collect();
        // One Ctrl-C ends every robot's run.
        let (stop_sender, stop_receiver) = tokio::sync::watch::channel(false);
        if options.stop_on_signal {
            tokio::spawn(async move {
                crate::run::stop_on_signal().await;
                stop_sender.send_replace(true);
            });
        }
        let mut runs = Vec::new();
        for (index, (mut robot, start)) in robots.into_iter().zip(&starts).enumerate() {
            if starts.len() > 1 {
                let peers = all_but(&truths, index)
                    .into_iter()
                    .map(|truth| (truth, profile.body_radius_m))
                    .collect();
                robot.base = robot.base.with_peers(peers);
                robot.head = robot.head.with_obstacles(robot.base.obstacles());
                robot.head = robot.head.with_other_rings(all_but(&rings, index));
            }
            let (sources, mut settings) = sources(
                &robot_options(options, index),
                mission.clone(),
                &world,
                robot,
                &profile,
                *start,
            );
            settings.prior.clone_from(&prior);
            if options.stop_on_signal {
                let mut stop = stop_receiver.clone();
                settings.stop = Some(Box::pin(async move {
                    let _ = stop.wait_for(|stopped| *stopped).await;
                }));
            }
            runs.push(crate::run::run(sources, settings));
        }
        // Every robot's run on this one thread, side by side.
        let together = tokio::task::LocalSet::new();
        let handles: Vec<_> = runs
            .into_iter()
            .map(|run| together.spawn_local(run))
            .collect();
        let joined = together
            .run_until(async {
                let mut results = Vec::with_capacity(handles.len());
                for handle in handles {
                    results.push(
                        handle
                            .await
                            .map_err(|error| RunError::TaskPanicked(error.to_string()))
                            .and_then(|result| result),
                    );
                }
                results
            })
            .await;
        let mut results = joined.into_iter();
        let mut first = results
            .next()
            .unwrap_or(Err(RunError::TaskPanicked("no robot".into())))?;
        if starts.len() > 1 {
            let others = results.collect::<Result<Vec<_>, _>>()?;
            first.summary.robots = std::iter::once(first.summary.clone())
                .chain(others.iter().map(|other| other.summary.clone()))
                .collect();
            first.others = others;
        }
        Ok(first)
    })
}

/// Every item but the `index`th.
fn all_but<T: Clone>(all: &[T], index: usize) -> Vec<T> {
    all.iter()
        .enumerate()
        .filter(|(other, _)| *other != index)
        .map(|(_, item)| item.clone())
        .collect()
}

/// Robot `index`'s options: its own seed; only robot 0 has the operator, the progress
/// bar, the recording and the view.
fn robot_options(options: &SimRunOptions, index: usize) -> SimRunOptions {
    if index == 0 {
        return options.clone();
    }
    SimRunOptions {
        seed: options.seed.wrapping_add((index as u64) << 32),
        progress: false,
        viz: VizTarget::None,
        mcap: None,
        stop_on_signal: false,
        kidnaps: Vec::new(),
        operator: crate::control::OperatorOptions::default(),
        ..options.clone()
    }
}

/// Where each robot starts: robot 0 at `first`, the next at the starts given, the rest
/// at free places spiralling out from robot 0, each with room for its body and a metre
/// from every other.
///
/// # Errors
/// A start given where a robot does not fit, or a world with no room for them all.
fn fleet_starts(
    options: &SimRunOptions,
    world: &World,
    first: Pose2D,
    radius_m: f64,
) -> Result<Vec<Pose2D>, RunError> {
    let mut starts = vec![first];
    for start in options
        .more_starts
        .iter()
        .take(options.robots.saturating_sub(1))
    {
        if let Some(other) = starts
            .iter()
            .find(|other| other.distance_to(start) < 2.0 * radius_m + 0.05)
        {
            return Err(RunError::StartsOverlap {
                x_m: start.x_m,
                y_m: start.y_m,
                other_x_m: other.x_m,
                other_y_m: other.y_m,
            });
        }
        if world.clearance_at(start.x_m, start.y_m) < radius_m {
            return Err(RunError::StartBlocked {
                x_m: start.x_m,
                y_m: start.y_m,
                theta_rad: start.theta_rad,
                radius_m,
            });
        }
        starts.push(*start);
    }
    const SPACING_M: f64 = 1.0;
    let mut ring = 1_u32;
    while starts.len() < options.robots {
        if ring > 200 {
            return Err(RunError::FleetDoesNotFit {
                robots: options.robots,
                placed: starts.len(),
            });
        }
        let radius = f64::from(ring) * 0.5;
        let places = (std::f64::consts::TAU * radius / 0.5).ceil().max(6.0) as u32;
        for k in 0..places {
            if starts.len() >= options.robots {
                break;
            }
            let angle = std::f64::consts::TAU * f64::from(k) / f64::from(places);
            let candidate = Pose2D::new(
                first.x_m + radius * angle.cos(),
                first.y_m + radius * angle.sin(),
                first.theta_rad,
            );
            let roomy = world.clearance_at(candidate.x_m, candidate.y_m) >= radius_m + 0.2;
            let apart = starts
                .iter()
                .all(|other| other.distance_to(&candidate) >= SPACING_M);
            if roomy && apart {
                starts.push(candidate);
            }
        }
        ring += 1;
    }
    Ok(starts)
}

/// One simulated robot's devices: its base, its head with its dispenser, and its truth.
struct SimRobot {
    base: SimBase,
    truth: tokio::sync::watch::Receiver<mage_sim::GroundTruth>,
    head: SimHead,
    channels: mage_sim::SimHeadChannels,
}

impl SimRobot {
    fn new(
        options: &SimRunOptions,
        world: &Arc<World>,
        actors: &Arc<mage_sim::Actors>,
        profile: &RobotProfile,
        start: Pose2D,
    ) -> Self {
        let mut config = SimConfig::new(options.seed, start);
        config.profile = profile.clone();
        config.perfect_odometry = options.localize == Localize::Truth;
        config.kidnaps.clone_from(&options.kidnaps);
        options.model.apply_to_base(&mut config);
        let (base, truth) = SimBase::new(Arc::clone(world), config);
        let base = base.with_actors(Arc::clone(actors));
        let mount = profile
            .camera
            .as_ref()
            .map_or_else(CameraConfig::default, CameraConfig::for_mount);
        let (head, channels) = SimHead::new(
            Arc::clone(world),
            options.model.camera_for(&CameraConfig {
                seed: options.seed,
                ..mount
            }),
            truth.clone(),
        );
        let head = if base.meets_obstacles() {
            head.with_obstacles(base.obstacles())
        } else {
            head
        };
        Self {
            base,
            truth,
            head,
            channels,
        }
    }
}

/// The simulated robot's sources and the run's settings.
fn sources(
    options: &SimRunOptions,
    mission: Mission,
    world: &Arc<World>,
    robot: SimRobot,
    profile: &RobotProfile,
    start: Pose2D,
) -> (RunSources, RunSettings) {
    let SimRobot {
        base,
        truth,
        head,
        channels: head_channels,
    } = robot;
    let sources = RunSources {
        profile: profile.clone(),
        base: BaseSource::driver("the simulated base", base),
        head: Some(HeadSource::driver(head, true)),
        camera: None,
        dispenser: options
            .dispenser
            .then(|| DispenserSource::of(head_channels.dispenser)),
        measuring: Some(Measuring {
            truth,
            rings: Some(head_channels.rings),
        }),
        operator_script: None,
    };
    let record = options.mcap.as_ref().map(|path| RecordPlan {
        path: path.clone(),
        camera: options.mcap_camera,
        info: crate::record::RunInfo {
            source: "sim".to_owned(),
            world: Some(options.world.label()),
            start: [start.x_m, start.y_m, start.theta_rad],
            seed: options.seed,
            duration_s: Some(options.duration.as_secs_f64()),
            mission: options.mission.clone(),
            periods: options.periods.clone(),
            localize: options.localize.to_string(),
            realtime: options.realtime,
            grid: options.grid,
            version: env!("CARGO_PKG_VERSION").to_owned(),
            // Filled in as the recording opens.
            started_at: String::new(),
            time_origin_ns: 0,
            command_line: Vec::new(),
            profile: Some(profile.clone()),
            capabilities: Some(sources.capabilities()),
            sim_model: Some(options.model.clone()),
        },
    });
    let settings = RunSettings {
        source: "sim",
        label: options.world.label(),
        seed: options.seed,
        mission,
        periods: options.periods.clone(),
        localize: options.localize,
        reactive: options.reactive,
        grid: options.grid,
        start_in_map: start,
        realtime: options.realtime,
        measure: Measure::Every {
            duration: Some(options.duration),
            progress: options.progress,
        },
        stop: options.stop_on_signal.then(crate::run::stop_on_signal),
        record,
        viz: options.viz.clone(),
        floor: Some(Arc::clone(world)),
        prior: None,
        operator: options.operator.clone(),
    };
    (sources, settings)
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
