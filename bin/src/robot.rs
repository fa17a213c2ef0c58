//! `mage robot`'s sources: the rFlex base on a serial port, and optionally the VC-C4 head
//! on another, a camera (a V4L2 grabber, or the frames `mage emulate` serves on a Unix
//! socket) and a ring dispenser (an operator at the terminal, or a digital output of the
//! rFlex). They go to the same wiring as `mage sim`'s ([`crate::run`]): with a camera
//! and a head, `lm`, `droplm` and `survey` run here exactly as in the simulator. Ctrl-C
//! or SIGTERM stop the motors and run the base's shutdown sequence; the run directory
//! is written as for any run.

use crate::args::RunArgs;
use crate::dispenser::{DIO_PULSE_WIDTH, DioDispenser, DispenserChoice, PROMPT_TIMEOUT};
use crate::run::{
    BaseSource, CameraSource, DispenserSource, HeadSource, Measure, RecordPlan, RunError,
    RunResult, RunSettings, RunSources,
};
use crate::{Localize, VizTarget, WorldChoice};
use mage_planner::{Mission, MissionError};
use mage_ptz::{Vcc4Config, Vcc4Head};
use mage_rflex::{ProfileError, RflexBase, RflexProfile};
use mage_robot::{DriverError, Pose2D, RobotProfile};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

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
    /// The head's line speed (the VC-C4's factory setting, 9600, by default).
    pub ptz_baud: Option<u32>,
    /// The head hangs upside down (a ceiling mount).
    pub ptz_inverted: bool,
    /// `unix:PATH` (frames served by `mage emulate`) or a V4L2 device.
    pub camera: Option<String>,
    /// The ring dispenser; `None`: an operator's prompt when there is a camera.
    pub dispenser: Option<DispenserChoice>,
    pub viz: VizTarget,
    /// A floor plan for the viewer (a world name or a map_server YAML); blank if none.
    pub world: Option<WorldChoice>,
    /// Where the robot stands on that floor plan when it starts.
    pub start: Option<Pose2D>,
    pub mission: String,
    pub periods: Option<String>,
    pub localize: Localize,
    /// Stop after this long; `None` runs until Ctrl-C or SIGTERM.
    pub duration: Option<Duration>,
    /// Record the run to this MCAP file (`--mcap`, see [`crate::record`]).
    pub mcap: Option<PathBuf>,
    /// How `--mcap` records the camera (`--mcap-camera`).
    pub mcap_camera: crate::record::CameraRecording,
    /// Ctrl-C and SIGTERM end the run (off in tests, which end by the duration).
    pub stop_on_signal: bool,
    /// Maps of an earlier run to start from (`--map-in`).
    pub map_in: Option<PathBuf>,
    /// The evidence grid's configuration (`--grid-model`).
    pub grid: mage_grid::GridConfig,
    /// The operator's ways in (the control socket, teleop, the console).
    pub operator: crate::control::OperatorOptions,
}

impl RobotOptions {
    #[must_use]
    pub fn new(port: impl Into<String>) -> Self {
        Self {
            port: port.into(),
            baud: None,
            profile: "magellan-pro".to_owned(),
            ptz_port: None,
            ptz_baud: None,
            ptz_inverted: false,
            camera: None,
            dispenser: None,
            viz: VizTarget::None,
            world: None,
            start: None,
            mission: "explore".to_owned(),
            periods: None,
            localize: Localize::default(),
            duration: None,
            mcap: None,
            mcap_camera: crate::record::CameraRecording::default(),
            stop_on_signal: true,
            map_in: None,
            grid: mage_grid::GridConfig::default(),
            operator: crate::control::OperatorOptions::default(),
        }
    }

    /// The dispenser this run has: the one asked for, or an operator's prompt when a
    /// camera can see the rings.
    #[must_use]
    pub fn dispenser_choice(&self) -> DispenserChoice {
        self.dispenser.unwrap_or(if self.camera.is_some() {
            DispenserChoice::Prompt
        } else {
            DispenserChoice::None
        })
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
    #[error("--camera {given}: {reason}")]
    Camera { given: String, reason: String },
    #[error("--ptz-baud: {0}")]
    PtzBaud(String),
    #[error("--localize truth: there is no truth on a robot (it is the simulator's oracle)")]
    TruthOnRobot,
    #[error("--dispenser: {0}")]
    Dispenser(String),
    #[error("{0}")]
    Run(#[from] RunError),
    #[error("cannot start the runtime: {0}")]
    Runtime(#[source] std::io::Error),
}

impl RobotError {
    /// True for errors caused by the user's input (exit code 2).
    #[must_use]
    pub fn is_bad_input(&self) -> bool {
        match self {
            Self::Run(error) => error.is_bad_input(),
            Self::Runtime(_) => false,
            _ => true,
        }
    }
}

/// Runs the layers on the real drivers until a stop signal or the options' duration.
///
/// # Errors
/// Bad input (profile, mission, periods, a port or a camera that cannot be opened at
/// start), or a failure of a driver or a layer.
pub fn run_robot(options: &RobotOptions) -> Result<RunResult, RobotError> {
    let mut profile = RflexProfile::load(&options.profile)?;
    if let Some(baud) = options.baud {
        if baud == 0 {
            return Err(RobotError::Baud);
        }
        profile.link.baud = baud;
    }
    let start = options.start.unwrap_or_else(Pose2D::identity);
    let (mission, prior) = crate::prior::prepare(
        options.map_in.as_deref(),
        &options.mission,
        &options.grid,
        &start,
    )
    .map_err(|error| RobotError::Run(error.into()))?;
    let mission = Mission::parse(&mission)?;
    if options.localize == Localize::Truth {
        return Err(RobotError::TruthOnRobot);
    }
    if options.viz != VizTarget::None && !cfg!(feature = "rerun") {
        return Err(RobotError::Run(RunError::Viz(
            "this build has no Rerun support; build mage with its default features".to_owned(),
        )));
    }
    let floor = match &options.world {
        Some(choice) => Some(Arc::new(choice.load().map_err(RunError::World)?)),
        None => None,
    };
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(RobotError::Runtime)?;
    runtime.block_on(async {
        let (sources, mut settings) = sources(options, profile, mission, start, floor)?;
        settings.prior = prior;
        crate::run::run(sources, settings)
            .await
            .map_err(RobotError::from)
    })
}

/// The VC-C4's configuration for this robot: its line, its mount and its lens.
fn head_config(options: &RobotOptions, robot: &RobotProfile) -> Result<Vcc4Config, RobotError> {
    let mut config = Vcc4Config::default();
    if let Some(baud) = options.ptz_baud {
        config.baud = baud;
        config
            .validate()
            .map_err(|error| RobotError::PtzBaud(error.to_string()))?;
    }
    config.inverted = options.ptz_inverted;
    if let Some(mount) = &robot.camera {
        config.zoom.wide_horizontal_fov_rad = mount.wide_horizontal_fov_rad;
        config.zoom.max_ratio = mount.max_zoom_ratio;
        config.zoom.aspect_height_over_width = mount.aspect_height_over_width;
    }
    Ok(config)
}

/// The camera `--camera` names: frames on a Unix socket, or a V4L2 device.
fn camera_source(given: &str) -> Result<CameraSource, RobotError> {
    if let Some(path) = given.strip_prefix("unix:") {
        let path = PathBuf::from(path);
        let device = given.to_owned();
        return Ok(CameraSource::new(move |link| {
            Box::pin(async move {
                mage_ptz::run_socket_camera(path, link.state, link.clock, link.shutdown)
                    .await
                    .map_err(|error| {
                        let mage_ptz::CameraError::Connect { source, .. } = error;
                        DriverError::Open {
                            device,
                            reason: format!("nothing serves frames there ({source})"),
                        }
                    })
            })
        }));
    }
    v4l_camera(given)
}

#[cfg(feature = "v4l")]
fn v4l_camera(given: &str) -> Result<CameraSource, RobotError> {
    let config = mage_ptz::capture::CaptureConfig {
        device_path: PathBuf::from(given),
        ..mage_ptz::capture::CaptureConfig::default()
    };
    let device = given.to_owned();
    Ok(CameraSource::new(move |link| {
        Box::pin(async move {
            mage_ptz::capture::run_capture(config, link.state, link.clock, link.shutdown)
                .await
                .map_err(|error| DriverError::Open {
                    device,
                    reason: error.to_string(),
                })
        })
    }))
}

#[cfg(not(feature = "v4l"))]
fn v4l_camera(given: &str) -> Result<CameraSource, RobotError> {
    Err(RobotError::Camera {
        given: given.to_owned(),
        reason: "this build has no V4L2 capture; build mage with `--features v4l`, or use \
                 unix:PATH for frames served by `mage emulate`"
            .to_owned(),
    })
}

/// The robot's sources and the run's settings.
fn sources(
    options: &RobotOptions,
    profile: RflexProfile,
    mission: Mission,
    start: Pose2D,
    floor: Option<Arc<mage_sim::World>>,
) -> Result<(RunSources, RunSettings), RobotError> {
    let robot = profile.robot.clone();
    let camera = match &options.camera {
        Some(given) => {
            if options.ptz_port.is_none() {
                return Err(RobotError::Camera {
                    given: given.clone(),
                    reason: "a camera needs its head (--ptz-port): a ring's place follows from the head's pan and tilt at each frame".to_owned(),
                });
            }
            if robot.camera.is_none() {
                return Err(RobotError::Camera {
                    given: given.clone(),
                    reason: format!(
                        "the profile `{}` has no [camera] section: the landmark geometry needs the lens height and mount (see crates/rflex/profiles/)",
                        robot.name
                    ),
                });
            }
            Some(camera_source(given)?)
        }
        None => None,
    };
    // The head's port is opened here, at once, so that a bad path is a start-up error.
    let head = match &options.ptz_port {
        Some(path) => {
            let config = head_config(options, &robot)?;
            let head = Vcc4Head::open_serial(path, config).map_err(|error| RunError::Driver {
                name: "--ptz-port".to_owned(),
                error,
            })?;
            Some(HeadSource::driver(head, false))
        }
        None => None,
    };
    let mut base = RflexBase::serial(profile, options.port.clone());
    if options.operator.teleop == Some(crate::teleop::TeleopInput::Joystick) {
        base = base.with_joystick(crate::teleop::JOYSTICK_PERIOD);
    }
    let dispenser = match options.dispenser_choice() {
        DispenserChoice::None => None,
        DispenserChoice::Sim => {
            return Err(RobotError::Dispenser(
                "sim: only `mage sim` has the simulator's dispenser; on the robot use prompt or dio:ADDR"
                    .to_owned(),
            ));
        }
        DispenserChoice::Prompt => Some(DispenserSource::of(
            crate::dispenser::PromptDispenser::on_terminal(PROMPT_TIMEOUT)
                .map_err(|error| RobotError::Dispenser(format!("prompt: {error}")))?,
        )),
        DispenserChoice::Dio(output) => {
            let (pulses, receiver) = tokio::sync::mpsc::channel(4);
            base = base.with_digital_outputs(receiver);
            Some(DispenserSource::of(DioDispenser::new(
                output,
                pulses,
                DIO_PULSE_WIDTH,
            )))
        }
    };
    let sources = RunSources {
        profile: robot.clone(),
        base: BaseSource::driver("--port", base),
        head,
        camera,
        dispenser,
        measuring: None,
        operator_script: None,
    };
    let record = options.mcap.as_ref().map(|path| RecordPlan {
        path: path.clone(),
        camera: options.mcap_camera,
        info: crate::record::RunInfo {
            source: "robot".to_owned(),
            world: options.world.as_ref().map(WorldChoice::label),
            start: [start.x_m, start.y_m, start.theta_rad],
            seed: 0,
            duration_s: options.duration.map(|duration| duration.as_secs_f64()),
            mission: options.mission.clone(),
            periods: options.periods.clone(),
            localize: options.localize.to_string(),
            realtime: true,
            grid: options.grid,
            version: env!("CARGO_PKG_VERSION").to_owned(),
            // Filled in as the recording opens.
            started_at: String::new(),
            time_origin_ns: 0,
            command_line: Vec::new(),
            profile: Some(robot.clone()),
            capabilities: Some(sources.capabilities()),
            sim_model: None,
        },
    });
    let settings = RunSettings {
        source: "robot",
        label: options
            .world
            .as_ref()
            .map_or_else(|| "robot".to_owned(), WorldChoice::label),
        seed: 0,
        mission,
        periods: options.periods.clone(),
        localize: options.localize,
        reactive: mage_reactive::ReactiveParameters::default(),
        grid: options.grid,
        start_in_map: start,
        realtime: true,
        measure: Measure::Every {
            duration: options.duration,
            progress: false,
        },
        stop: options.stop_on_signal.then(crate::run::stop_on_signal),
        record,
        viz: options.viz.clone(),
        floor,
        prior: None,
        operator: options.operator.clone(),
    };
    Ok((sources, settings))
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
    /// The head's line speed: 4800, 9600 (the camera's factory setting), 14400 or 19200.
    #[arg(long, value_name = "N")]
    pub ptz_baud: Option<u32>,
    /// The head hangs upside down (a ceiling mount): pan and tilt change sign.
    #[arg(long)]
    pub ptz_inverted: bool,
    /// The camera: `unix:PATH` (the frames `mage emulate` serves) or a V4L2 device such as
    /// /dev/video0 (needs a build with `--features v4l`).
    #[arg(long, value_name = "unix:PATH|DEV")]
    pub camera: Option<String>,
    /// The ring dispenser: `prompt` (an operator drops each ring and presses Enter; the
    /// default with a camera), `dio:ADDR[:BIT]` (a pulse on an rFlex digital output), or
    /// `none`.
    #[arg(long, value_name = "KIND")]
    pub dispenser: Option<String>,
    /// A floor plan to show in the viewer (a built-in world or a map_server YAML).
    #[arg(long, value_name = "NAME|PATH.yaml")]
    pub world: Option<String>,
    /// Where the robot starts on that floor plan, metres and radians (default: its origin).
    #[arg(long, value_name = "X,Y,THETA", value_parser = crate::args::parse_pose, allow_hyphen_values = true)]
    pub start: Option<Pose2D>,
    /// Stop after this many minutes (default: run until Ctrl-C or SIGTERM).
    #[arg(long, value_name = "M", value_parser = crate::args::parse_minutes, allow_hyphen_values = true)]
    pub minutes: Option<f64>,
    #[command(flatten)]
    pub run: RunArgs,
}

/// `mage robot`: runs, writes the run directory, prints the report.
///
/// # Errors
/// The exit code (2 for bad input) and the error to print.
pub fn main(args: &RobotArgs) -> Result<(), (u8, anyhow::Error)> {
    let bad_input = |message: String| (2, anyhow::anyhow!(message));
    let mut options = RobotOptions::new(args.port.clone());
    options.baud = args.baud;
    options.profile = args.profile.clone();
    options.ptz_port = args.ptz_port.clone();
    options.ptz_baud = args.ptz_baud;
    options.ptz_inverted = args.ptz_inverted;
    options.camera = args.camera.clone();
    options.dispenser = args
        .dispenser
        .as_deref()
        .map(DispenserChoice::parse)
        .transpose()
        .map_err(|error| bad_input(error.to_string()))?;
    options.mission = args.run.mission_or_explore();
    options.periods = args.run.periods.clone();
    options.map_in = args.run.map_in.clone();
    if let Some(model) = args.run.grid_model {
        options.grid = model.apply(options.grid);
    }
    options.localize = args.run.localize.unwrap_or_default();
    options.duration = args
        .minutes
        .map(|minutes| Duration::from_secs_f64(minutes * 60.0));
    options.mcap.clone_from(&args.run.mcap);
    options.mcap_camera = args.run.mcap_camera;
    options.world = args.world.as_deref().map(WorldChoice::parse);
    options.start = args.start;
    options.viz = args.run.viz();
    let (dir, operator) = args.run.start().map_err(|error| (2, error))?;
    options.operator = operator;
    let result = run_robot(&options).map_err(|error| {
        args.run.abandon(&dir);
        let code = if error.is_bad_input() { 2 } else { 1 };
        (code, anyhow::anyhow!("{error}"))
    })?;
    args.run
        .finish("robot", &dir, &result)
        .map_err(|error| (1, error))?;
    Ok(())
}
