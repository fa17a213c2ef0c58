//! `mage robot`: the same three layers as `mage sim`, on the real drivers: the rFlex base
//! on a serial port, and optionally the VC-C4 head and a V4L2 camera. Ctrl-C or SIGTERM
//! stop the motors and run the base's shutdown sequence before the program ends.

use crate::VizTarget;
use crate::stack::{Stack, StackError, StackLinks, StackOptions};
use mage_planner::{Mission, MissionError};
use mage_ptz::{Vcc4Config, Vcc4Head};
use mage_rflex::{ProfileError, RflexBase, RflexProfile};
use mage_robot::{
    BaseDriver, BaseLink, DriverError, HeadDriver, HeadLink, LinkHealth, Pose2D, RobotState,
    RunClock,
};
use std::time::Duration;
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

/// Everything `mage robot` takes.
#[derive(Debug, Clone)]
pub struct RobotOptions {
    /// The rFlex controller's serial port.
    pub port: String,
    /// Overrides the profile's baud rate.
    pub baud: Option<u32>,
    /// A built-in rFlex profile name or a TOML path.
    pub profile: String,
    pub ptz_port: Option<String>,
    /// A V4L2 device (needs the `v4l` feature).
    pub camera: Option<String>,
    pub viz: VizTarget,
    /// A floor plan for the viewer (a world name or a map_server YAML); blank if none.
    pub viz_world: Option<crate::WorldChoice>,
    pub mission: String,
    pub periods: Option<String>,
    /// Stop after this long; `None` runs until Ctrl-C or SIGTERM.
    pub duration: Option<Duration>,
    /// Record the run to this MCAP file (`--mcap`, see [`crate::record`]).
    pub mcap: Option<std::path::PathBuf>,
}

impl RobotOptions {
    #[must_use]
    pub fn new(port: impl Into<String>) -> Self {
        Self {
            port: port.into(),
            baud: None,
            profile: "magellan-pro".to_owned(),
            ptz_port: None,
            camera: None,
            viz: VizTarget::None,
            viz_world: None,
            mission: "explore".to_owned(),
            periods: None,
            duration: None,
            mcap: None,
        }
    }
}

/// Why `mage robot` could not start, or failed.
#[derive(Debug, thiserror::Error)]
pub enum RobotError {
    #[error("--profile: {0}")]
    Profile(#[from] ProfileError),
    #[error("--baud: must be more than 0")]
    Baud,
    #[error("--mission: {0}")]
    Mission(#[from] MissionError),
    #[error("{0}")]
    Stack(#[from] StackError),
    /// The base's port could not be opened at start.
    #[error("--port: {0}")]
    Port(DriverError),
    #[error("--ptz-port: {0}")]
    PtzPort(DriverError),
    #[error("--camera: {0}")]
    Camera(String),
    #[error("the rFlex driver failed: {0}")]
    Driver(DriverError),
    #[error("cannot start the runtime: {0}")]
    Runtime(#[source] std::io::Error),
    #[error(transparent)]
    Record(crate::record::RecordError),
    #[error("cannot watch for Ctrl-C: {0}")]
    Signal(#[source] std::io::Error),
    #[error("the viewer: {0}")]
    Viz(String),
    #[error("a task panicked: {0}")]
    TaskPanicked(String),
}

impl RobotError {
    /// True for errors caused by the user's input (exit code 2).
    #[must_use]
    pub fn is_bad_input(&self) -> bool {
        match self {
            Self::Stack(error) => error.is_bad_input(),
            Self::Profile(_)
            | Self::Baud
            | Self::Mission(_)
            | Self::Port(_)
            | Self::PtzPort(_)
            | Self::Camera(_)
            | Self::Viz(_) => true,
            _ => false,
        }
    }
}

/// What a session on the robot did.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotReport {
    pub seconds: f64,
    /// The odometry's path length.
    pub distance_m: f64,
    pub base_link: LinkHealth,
    pub head_link: Option<LinkHealth>,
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

/// Runs the layers on the real drivers until a stop signal or the options' duration.
///
/// # Errors
/// Bad input (profile, mission, periods, a port that cannot be opened at start), or a
/// failure of a driver or a layer.
pub fn run_robot(options: &RobotOptions) -> Result<RobotReport, RobotError> {
    let mut profile = RflexProfile::load(&options.profile)?;
    if let Some(baud) = options.baud {
        if baud == 0 {
            return Err(RobotError::Baud);
        }
        profile.link.baud = baud;
    }
    let mission = Mission::parse(&options.mission)?;
    if options.viz != VizTarget::None && !cfg!(feature = "rerun") {
        return Err(RobotError::Viz(
            "this build has no Rerun support; build mage with its default features".to_owned(),
        ));
    }
    if options.camera.is_some() && !cfg!(feature = "v4l") {
        return Err(RobotError::Camera(
            "this build has no camera capture; build mage with `--features v4l`".to_owned(),
        ));
    }
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(RobotError::Runtime)?;
    runtime.block_on(drive(options, profile, mission))
}

async fn drive(
    options: &RobotOptions,
    profile: RflexProfile,
    mission: Mission,
) -> Result<RobotReport, RobotError> {
    let clock = RunClock::start();
    let robot = profile.robot.clone();
    let shutdown = CancellationToken::new();
    let (state_tx, state_rx) = watch::channel(RobotState::for_profile(&robot));
    let (command_tx, command_rx) = watch::channel(None);
    let commands_seen = command_rx.clone();
    // Nothing aims the head until the landmark schemas do; the sender stays open so that
    // the head driver holds its position rather than ending.
    let (_head_tx, head_rx) = watch::channel(None);

    // The head's port is opened here, at once, so that a bad path is a start-up error.
    let head = match &options.ptz_port {
        Some(path) => {
            Some(Vcc4Head::open_serial(path, Vcc4Config::default()).map_err(RobotError::PtzPort)?)
        }
        None => None,
    };

    let mut driver = tokio::spawn(
        RflexBase::serial(profile, options.port.clone()).run(BaseLink {
            state: state_tx.clone(),
            commands: command_rx,
            clock,
            shutdown: shutdown.clone(),
        }),
    );
    // A port that cannot be opened ends the driver at once; wait for that before
    // starting the layers, so that the error is the only thing that happens.
    tokio::select! {
        biased;
        ended = &mut driver => {
            let result = ended.map_err(|error| RobotError::TaskPanicked(error.to_string()))?;
            return Err(match result {
                Err(error @ DriverError::Open { .. }) => RobotError::Port(error),
                Err(error) => RobotError::Driver(error),
                Ok(()) => RobotError::Driver(DriverError::StateClosed),
            });
        }
        () = tokio::time::sleep(Duration::from_millis(50)) => {}
    }

    let head_task = head.map(|head| {
        tokio::spawn(head.run(HeadLink {
            state: state_tx.clone(),
            commands: head_rx,
            clock,
            shutdown: shutdown.clone(),
        }))
    });
    #[cfg(feature = "v4l")]
    let camera_task = options.camera.as_ref().map(|device| {
        let config = mage_ptz::capture::CaptureConfig {
            device_path: std::path::PathBuf::from(device),
            ..mage_ptz::capture::CaptureConfig::default()
        };
        tokio::spawn(mage_ptz::capture::run_capture(
            config,
            state_tx.clone(),
            clock,
            shutdown.clone(),
        ))
    });

    let mut stack_options = StackOptions::new(&robot, mission, Pose2D::identity());
    stack_options.periods = options.periods.clone();
    stack_options.realtime = true;
    let observed = options
        .mcap
        .as_ref()
        .map(|_| crate::record::SimRecording::observe(&mut stack_options));
    let stack = Stack::spawn(
        &robot,
        stack_options,
        StackLinks {
            state: state_rx.clone(),
            commands: command_tx,
            clock,
            shutdown: shutdown.clone(),
        },
    );
    let stack = match stack {
        Ok(stack) => stack,
        Err(error) => {
            shutdown.cancel();
            let _ = driver.await;
            return Err(error.into());
        }
    };

    let recording = match (&options.mcap, observed) {
        (Some(path), Some(observed)) => {
            let started = crate::record::SimRecording::start_robot(
                path,
                options,
                &robot,
                &stack,
                &state_rx,
                commands_seen,
                observed,
                clock,
                &shutdown,
            );
            match started {
                Ok(recording) => Some(recording),
                Err(error) => {
                    shutdown.cancel();
                    let _ = driver.await;
                    let _ = stack.join().await;
                    return Err(RobotError::Record(error));
                }
            }
        }
        _ => None,
    };
    #[cfg(feature = "rerun")]
    let viz = open_viz(options, &robot, &stack, &state_rx, clock, &shutdown)?;

    tokio::select! {
        biased;
        () = stop_signal() => tracing::info!("stop requested"),
        () = sleep_or_forever(options.duration) => {}
        ended = &mut driver => {
            // The driver only ends by itself on a fault it cannot recover from.
            shutdown.cancel();
            let _ = stack.join().await;
            let result = ended.map_err(|error| RobotError::TaskPanicked(error.to_string()))?;
            return Err(RobotError::Driver(result.err().unwrap_or(DriverError::StateClosed)));
        }
    }
    // The driver sees the token, sends a stop and the shutdown sequence, and returns.
    shutdown.cancel();
    let driver_result = driver
        .await
        .map_err(|error| RobotError::TaskPanicked(error.to_string()))?;
    if let Some(head) = head_task {
        let _ = head.await;
    }
    #[cfg(feature = "v4l")]
    if let Some(camera) = camera_task
        && let Ok(Err(error)) = camera.await
    {
        tracing::warn!(%error, "camera capture ended");
    }
    stack.join().await?;
    if let Some(recording) = recording
        && let Err(error) = recording.join().await
    {
        tracing::error!(%error, "the recording could not be finished");
    }
    #[cfg(feature = "rerun")]
    if let Some(viz) = viz {
        let _ = viz.await;
    }
    driver_result.map_err(RobotError::Driver)?;
    let state = state_rx.borrow().clone();
    Ok(RobotReport {
        seconds: clock.now().as_secs_f64(),
        distance_m: state
            .odometry
            .map_or(0.0, |odometry| odometry.distance_travelled_m),
        base_link: state.base_link,
        head_link: options.ptz_port.as_ref().map(|_| state.head_link),
    })
}

async fn sleep_or_forever(duration: Option<Duration>) {
    match duration {
        Some(duration) => tokio::time::sleep(duration).await,
        None => std::future::pending().await,
    }
}

/// The viewer on the robot: there is no truth, so the pose it shows as the robot's is the
/// robot's own estimate, and the floor plan is the one given (or a blank square).
#[cfg(feature = "rerun")]
fn open_viz(
    options: &RobotOptions,
    robot: &mage_robot::RobotProfile,
    stack: &Stack,
    state: &watch::Receiver<RobotState>,
    clock: RunClock,
    shutdown: &CancellationToken,
) -> Result<Option<tokio::task::JoinHandle<()>>, RobotError> {
    if options.viz == VizTarget::None {
        return Ok(None);
    }
    let world = match &options.viz_world {
        Some(choice) => choice
            .load()
            .map_err(|error| RobotError::Viz(error.to_string()))?,
        None => crate::viz::blank_floor().map_err(|error| RobotError::Viz(error.to_string()))?,
    };
    let Some(viz) = crate::viz::Viz::open(&options.viz, &world, robot)
        .map_err(|error| RobotError::Viz(error.to_string()))?
    else {
        return Ok(None);
    };
    let (estimate_tx, estimate_rx) = watch::channel(mage_sim::GroundTruth::default());
    let mut estimate_state = state.clone();
    let estimate_symbols = stack.symbols.clone();
    let estimate_shutdown = shutdown.clone();
    tokio::spawn(async move {
        loop {
            tokio::select! {
                biased;
                () = estimate_shutdown.cancelled() => break,
                changed = estimate_state.changed() => if changed.is_err() { break },
            }
            let odometry = estimate_state.borrow_and_update().odometry;
            if let Some(odometry) = odometry {
                let pose = estimate_symbols
                    .borrow()
                    .map_from_odom
                    .compose(&odometry.pose_in_odom);
                estimate_tx.send_modify(|truth| {
                    truth.pose = pose;
                    truth.velocity = odometry.velocity;
                    truth.distance_m = odometry.distance_travelled_m;
                    truth.stamp = odometry.stamp;
                });
            }
        }
    });
    Ok(Some(tokio::spawn(viz.run(
        crate::viz::Sources {
            state: state.clone(),
            truth: estimate_rx,
            symbols: stack.symbols.clone(),
            mode: stack.mode.clone(),
            periods: stack.periods.clone(),
            schema_stats: stack.schema_stats.clone(),
            maps: None,
            rings: None,
            landmarks: None,
        },
        clock,
        shutdown.clone(),
    ))))
}

/// `mage robot`'s flags.
#[derive(Debug, Clone, clap::Args)]
pub struct RobotArgs {
    /// The rFlex controller's serial port (e.g. /dev/ttyS0, or a path `mage emulate` printed).
    #[arg(long, value_name = "DEV")]
    pub port: String,
    /// The line's baud rate (default: the profile's, 115200 for the Magellan Pro).
    #[arg(long, value_name = "N")]
    pub baud: Option<u32>,
    /// A built-in rFlex profile (magellan-pro, magellan, b21r) or a TOML file.
    #[arg(long, default_value = "magellan-pro", value_name = "NAME|PATH.toml")]
    pub profile: String,
    /// The Canon VC-C4 head's serial port.
    #[arg(long, value_name = "DEV")]
    pub ptz_port: Option<String>,
    /// A V4L2 camera device (needs a build with `--features v4l`).
    #[arg(long, value_name = "DEV")]
    pub camera: Option<String>,
    /// Save a Rerun recording to this .rrd file.
    #[arg(long, value_name = "PATH", conflicts_with = "connect")]
    pub rrd: Option<std::path::PathBuf>,
    /// Record every reading and decision to this MCAP file (`mage replay` reads it).
    #[arg(long, value_name = "PATH")]
    pub mcap: Option<std::path::PathBuf>,
    /// Stream to a running Rerun viewer (default rerun+http://127.0.0.1:9876/proxy).
    #[arg(long, value_name = "URL", num_args = 0..=1, default_missing_value = "")]
    pub connect: Option<String>,
    /// A floor plan to show in the viewer (a built-in world or a map_server YAML).
    #[arg(long, value_name = "NAME|PATH.yaml")]
    pub world: Option<String>,
    /// The planner's mission, as for `mage sim`.
    #[arg(long, default_value = "explore", value_name = "SPEC")]
    pub mission: String,
    /// Override schema periods in milliseconds (0 turns a schema off), e.g. `stalled=0`.
    #[arg(long, value_name = "NAME=MS,...", allow_hyphen_values = true)]
    pub periods: Option<String>,
    /// Stop after this many minutes (default: run until Ctrl-C or SIGTERM).
    #[arg(long, value_name = "M", allow_hyphen_values = true)]
    pub minutes: Option<f64>,
}

/// `mage robot`: runs, prints a short report, and gives the exit code of a failure.
///
/// # Errors
/// The exit code (2 for bad input) and the error to print.
pub fn main(args: &RobotArgs) -> Result<(), (u8, anyhow::Error)> {
    let bad_input = |message: String| (2, anyhow::anyhow!(message));
    let duration = match args.minutes {
        Some(minutes) if !minutes.is_finite() || minutes < 0.0 => {
            return Err(bad_input(format!(
                "--minutes: the duration must be zero or more minutes, got {minutes}"
            )));
        }
        Some(minutes) => Some(Duration::from_secs_f64(minutes * 60.0)),
        None => None,
    };
    let mut options = RobotOptions::new(args.port.clone());
    options.baud = args.baud;
    options.profile = args.profile.clone();
    options.ptz_port = args.ptz_port.clone();
    options.camera = args.camera.clone();
    options.mission = args.mission.clone();
    options.periods = args.periods.clone();
    options.duration = duration;
    options.mcap.clone_from(&args.mcap);
    options.viz_world = args.world.as_deref().map(crate::WorldChoice::parse);
    options.viz = VizTarget::from_flags(args.rrd.as_ref(), args.connect.as_ref(), false);
    let report = run_robot(&options).map_err(|error| {
        let code = if error.is_bad_input() { 2 } else { 1 };
        (code, anyhow::anyhow!("{error}"))
    })?;
    let link = report.base_link;
    println!(
        "mage robot: {:.0} s on {}, odometry travelled {:.1} m; frames ok {}, bad checksum {}, truncated {}, garbage bytes {}, reconnects {}",
        report.seconds,
        options.port,
        report.distance_m,
        link.frames_ok,
        link.frames_bad_checksum,
        link.frames_truncated,
        link.garbage_bytes,
        link.reconnects
    );
    Ok(())
}
