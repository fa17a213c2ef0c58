//! `mage emulate`: the simulated robot behind the real bytes. A virtual rFlex controller
//! and a virtual VC-C4, each on a pseudo-terminal, the simulated camera's frames on a Unix
//! socket (rendered from the robot's true pose and the virtual VC-C4's angles), and a ring
//! dispenser on one of the controller's digital outputs, until Ctrl-C; `mage robot` (or
//! any other rFlex or VC-C4 host) then drives the simulated robot through the real
//! protocol, and sees and drops rings as on a robot with a camera and a dispenser.

use crate::WorldChoice;
use mage_rflex::{ProfileError, RflexProfile};
use mage_robot::{CameraMount, Pose2D};
use mage_sim::emulator::{
    ControllerOptions, EmulatedCamera, FaultPlan, Pty, PtyError, Vcc4Angles, Vcc4Emulator,
};
use mage_sim::{CameraConfig, RflexEmulator, SimConfig, SimError, WorldError};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;
use tokio_util::sync::CancellationToken;

/// How often the running emulator prints a line about the robot.
const REPORT_PERIOD: Duration = Duration::from_secs(10);

/// Everything `mage emulate` takes.
#[derive(Debug, Clone)]
pub struct EmulateOptions {
    pub world: WorldChoice,
    pub start: Option<Pose2D>,
    pub seed: u64,
    /// The rFlex profile the controller speaks (`magellan-pro`, or a TOML path).
    pub profile: String,
    /// Also make the controller's terminal reachable at this path (a symbolic link).
    pub link_rflex: Option<PathBuf>,
    pub link_ptz: Option<PathBuf>,
    /// Where the camera's frames are served (default: a socket in the system's temporary
    /// directory, named by the process).
    pub camera_socket: Option<PathBuf>,
    /// Stop after this long (tests); `None` runs until Ctrl-C or SIGTERM.
    pub duration: Option<Duration>,
    /// Faults the virtual rFlex controller injects at planned moments (`--faults`).
    pub faults: FaultPlan,
    /// Where the on-board joystick is moved, and when (`--joystick`).
    pub joystick: JoystickScript,
    /// The simulator's models (`--sim-config`): the base's sensors and odometry, and the
    /// camera's image. The head is the VC-C4 emulator's, so `[camera.errors]` and the
    /// head's speeds and ranges do not apply.
    pub model: mage_sim::SimFile,
}

/// `--joystick AT:X,Y,BUTTONS;...`: the on-board joystick moved at planned moments (an
/// operator's hand, for tests and demonstrations), as the raw axes and the buttons byte
/// the controller reports (bit 0 the trigger).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct JoystickScript {
    pub moves: Vec<(Duration, i32, i32, u8)>,
}

impl std::str::FromStr for JoystickScript {
    type Err = String;

    fn from_str(spec: &str) -> Result<Self, Self::Err> {
        let mut moves = Vec::new();
        for part in spec
            .split(';')
            .map(str::trim)
            .filter(|part| !part.is_empty())
        {
            let bad = || format!("`{part}`: a move is AT:X,Y,BUTTONS, as in 2s:0,80,1");
            let (at, values) = part.split_once(':').ok_or_else(bad)?;
            let seconds: f64 = at
                .trim()
                .strip_suffix('s')
                .and_then(|number| number.trim().parse().ok())
                .filter(|seconds: &f64| seconds.is_finite() && *seconds >= 0.0 && *seconds <= 1e6)
                .ok_or_else(|| format!("`{part}`: the time is seconds, as in 2s or 0.5s"))?;
            let fields: Vec<&str> = values.split(',').map(str::trim).collect();
            let [x, y, buttons] = fields.as_slice() else {
                return Err(bad());
            };
            let (Ok(x), Ok(y), Ok(buttons)) = (x.parse(), y.parse(), buttons.parse()) else {
                return Err(bad());
            };
            moves.push((Duration::from_secs_f64(seconds), x, y, buttons));
        }
        moves.sort_by_key(|(at, ..)| *at);
        Ok(Self { moves })
    }
}

/// Where the emulator can be reached, for the host.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EmulatedDevices {
    pub rflex: String,
    pub ptz: String,
    /// `unix:PATH`, as `mage robot --camera` takes it.
    pub camera: String,
    /// `dio:ADDR:BIT`, as `mage robot --dispenser` takes it (none if the controller has
    /// no dispenser).
    pub dispenser: Option<String>,
}

impl EmulateOptions {
    #[must_use]
    pub fn new(world: WorldChoice) -> Self {
        Self {
            world,
            start: None,
            seed: 1,
            profile: "magellan-pro".to_owned(),
            link_rflex: None,
            link_ptz: None,
            camera_socket: None,
            duration: None,
            faults: FaultPlan::default(),
            joystick: JoystickScript::default(),
            model: mage_sim::SimFile::default(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum EmulateError {
    #[error(transparent)]
    World(#[from] WorldError),
    #[error("--profile: {0}")]
    Profile(#[from] ProfileError),
    #[error("{0}")]
    Simulation(#[from] SimError),
    #[error("{path}: {reason}")]
    Link { path: PathBuf, reason: String },
    #[error("{0}")]
    Pty(#[from] PtyError),
    #[error("cannot start the runtime: {0}")]
    Runtime(#[source] std::io::Error),
    #[error("the rFlex emulator failed: {0}")]
    Serve(#[source] std::io::Error),
    #[error("--camera-socket {path}: {reason}")]
    CameraSocket { path: PathBuf, reason: String },
}

impl EmulateError {
    /// True for errors caused by the user's input (exit code 2).
    #[must_use]
    pub fn is_bad_input(&self) -> bool {
        matches!(
            self,
            Self::World(_)
                | Self::Profile(_)
                | Self::Simulation(_)
                | Self::Link { .. }
                | Self::CameraSocket { .. }
        )
    }
}

/// Runs the emulators until Ctrl-C, SIGTERM or the options' duration. `on_ready` gets
/// the devices' paths once a host can open them.
///
/// # Errors
/// Bad input (world, profile, start pose, a link or socket path that is taken), or a
/// system that cannot make pseudo-terminals.
pub fn run_emulate(
    options: &EmulateOptions,
    on_ready: impl FnOnce(&EmulatedDevices),
) -> Result<(), EmulateError> {
    let world = Arc::new(options.world.load()?);
    let profile = RflexProfile::load(&options.profile)?;
    let start = options.start.unwrap_or_else(|| world.default_start());
    let mount = profile
        .robot
        .camera
        .unwrap_or_else(CameraMount::vcc4_on_magellan);
    let camera_config = CameraConfig::for_mount(&mount);
    let camera_config = options.model.camera_for(&CameraConfig {
        seed: options.seed,
        ..camera_config
    });
    let mut config = SimConfig::new(options.seed, start);
    options.model.apply_to_base(&mut config);
    let controller_options = ControllerOptions {
        faults: options.faults.clone(),
        ..ControllerOptions::default()
    };
    let dispenser = controller_options
        .dispenser
        .map(|output| output.to_string());
    let (controller, handle) =
        RflexEmulator::new(Arc::clone(&world), profile, config, controller_options)?;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(EmulateError::Runtime)?;
    runtime.block_on(async move {
        let rflex = Pty::open("rflex")?;
        let ptz = Pty::open("vcc4")?;
        let socket = options.camera_socket.clone().unwrap_or_else(|| {
            std::env::temp_dir().join(format!("mage-emulate-{}.camera", std::process::id()))
        });
        let head = Vcc4Emulator::spawn(ptz.stream);
        // The socket first: a path that is taken fails before any link is placed.
        let camera = EmulatedCamera::bind(
            &socket,
            Arc::clone(&world),
            camera_config,
            handle.truth.clone(),
            handle.rings.clone(),
            Vcc4Angles::new(head, mount.wide_horizontal_fov_rad, mount.max_zoom_ratio),
        )
        .map_err(|error| EmulateError::CameraSocket {
            path: socket.clone(),
            reason: error.to_string(),
        })?;
        let mut links = Vec::new();
        for (link, target) in [
            (&options.link_rflex, &rflex.path),
            (&options.link_ptz, &ptz.path),
        ] {
            if let Some(link) = link {
                if let Err(error) = place_link(link, Path::new(target)) {
                    // Best effort: nothing of a failed start is left behind.
                    for placed in links.iter().chain([&socket]) {
                        let _ = std::fs::remove_file(placed);
                    }
                    return Err(error);
                }
                links.push(link.clone());
            }
        }
        on_ready(&EmulatedDevices {
            rflex: rflex.path.clone(),
            ptz: ptz.path.clone(),
            camera: format!("unix:{}", socket.display()),
            dispenser: dispenser.clone(),
        });
        let shutdown = CancellationToken::new();
        let mut served = tokio::spawn(controller.serve(rflex.stream, shutdown.clone()));
        let frames = tokio::spawn(camera.serve(shutdown.clone()));
        let hand = handle.clone();
        let moves = options.joystick.moves.clone();
        let started = tokio::time::Instant::now();
        let joystick = tokio::spawn(async move {
            for (at, x_raw, y_raw, buttons) in moves {
                tokio::time::sleep_until(started + at).await;
                hand.set_joystick(x_raw, y_raw, buttons);
            }
        });
        let mut reports = tokio::time::interval(REPORT_PERIOD);
        reports.tick().await;
        let stop = async {
            match options.duration {
                Some(duration) => tokio::time::sleep(duration).await,
                None => crate::run::stop_signal().await,
            }
        };
        tokio::pin!(stop);
        let mut ended = None;
        loop {
            tokio::select! {
                biased;
                () = &mut stop => break,
                outcome = &mut served => {
                    // The controller ended by itself: nothing is left to emulate.
                    ended = Some(outcome);
                    break;
                }
                _ = reports.tick() => {
                    let truth = *handle.truth.borrow();
                    let status = *handle.status.borrow();
                    println!(
                        "  {:6.0} s  at ({:.2}, {:.2}) m  travelled {:.1} m  contacts {}  frames in {} out {}  watchdog stops {}  rings laid {}",
                        truth.stamp.as_secs_f64(),
                        truth.pose.x_m,
                        truth.pose.y_m,
                        truth.distance_m,
                        truth.contacts,
                        status.frames_received,
                        status.frames_sent,
                        status.watchdog_trips,
                        status.rings_laid,
                    );
                }
            }
        }
        shutdown.cancel();
        let outcome = match ended {
            Some(outcome) => outcome,
            None => served.await,
        };
        // The camera's server removes its socket as it ends.
        let _ = frames.await;
        joystick.abort();
        for link in links {
            // Best effort: the link is ours, and a stale one would mislead the next host.
            let _ = std::fs::remove_file(link);
        }
        match outcome {
            Ok(Err(error)) => Err(EmulateError::Serve(error)),
            _ => Ok(()),
        }
    })
}

/// A symbolic link at `link` to `target`, replacing an older symbolic link but never a
/// file or a device.
fn place_link(link: &Path, target: &Path) -> Result<(), EmulateError> {
    let fail = |reason: String| EmulateError::Link {
        path: link.to_path_buf(),
        reason,
    };
    match std::fs::symlink_metadata(link) {
        Ok(metadata) if metadata.file_type().is_symlink() => {
            std::fs::remove_file(link).map_err(|error| fail(error.to_string()))?;
        }
        Ok(_) => return Err(fail("exists and is not a symbolic link".to_owned())),
        Err(_) => {}
    }
    std::os::unix::fs::symlink(target, link).map_err(|error| fail(error.to_string()))
}

/// `mage emulate`'s flags.
#[derive(Debug, Clone, clap::Args)]
pub struct EmulateArgs {
    /// A built-in world (see `mage worlds`) or a ROS map_server YAML file.
    #[arg(long, default_value = "hicks", value_name = "NAME|PATH.yaml")]
    pub world: String,
    /// The rFlex profile the virtual controller speaks.
    #[arg(long, default_value = "magellan-pro", value_name = "NAME|PATH.toml")]
    pub profile: String,
    /// Where the emulated robot starts, metres and radians (default: the world's start).
    #[arg(long, value_name = "X,Y,THETA", value_parser = crate::args::parse_pose, allow_hyphen_values = true)]
    pub start: Option<Pose2D>,
    /// Also reach the virtual rFlex at this path (a symbolic link to its terminal).
    #[arg(long, value_name = "PATH")]
    pub link_rflex: Option<PathBuf>,
    /// Also reach the virtual VC-C4 at this path.
    #[arg(long, value_name = "PATH")]
    pub link_ptz: Option<PathBuf>,
    /// Serve the camera's frames on a Unix socket at this path (default: one in the
    /// system's temporary directory).
    #[arg(long, value_name = "PATH")]
    pub camera_socket: Option<PathBuf>,
    /// The seed of every random number of the simulation.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Faults the virtual rFlex controller injects, at times on its clock (from when it
    /// starts serving): comma-separated items `KIND[@AT[+FOR]][:P]`.
    ///
    /// AT and FOR are a number and a unit (ms, s, min); AT defaults to 0s. P is a
    /// probability from 0 to 1.
    ///
    ///   noise[@AT[+FOR]]:P   each byte, both ways, corrupted with probability P
    ///   garbage:P            random bytes before a report, P per report
    ///   bad-checksum:P       a report with a wrong checksum, P per report
    ///   truncate:P           a report cut short, P per report
    ///   drop-sonar@AT        sonar reports stop until the host sends SONAR_RUN again
    ///   stall@AT+FOR         the controller's output stops for FOR
    ///   brake-on@AT          the brake engages until the host sends BRAKE_RELEASE
    ///                        (brake-on@0s: a controller that boots braked)
    ///   unplug@AT+FOR        the line is cut for FOR
    ///
    /// Example: --faults noise:0.001,stall@20s+3s,drop-sonar@30s,brake-on@40s,unplug@60s+5s
    #[arg(long, value_name = "SPEC", verbatim_doc_comment)]
    pub faults: Option<FaultPlan>,
    /// Move the on-board joystick at planned moments: AT:X,Y,BUTTONS separated by `;`
    /// (raw axes; buttons bit 0 is the trigger), e.g. `2s:0,80,1;8s:0,0,0` (the stick
    /// pushed forward with the trigger held at 2 s, let go at 8 s). For `mage robot
    /// --teleop joystick`.
    #[arg(long, value_name = "SPEC")]
    pub joystick: Option<JoystickScript>,
    /// The simulator's models, as `mage sim --sim-config` takes them (the head is the
    /// VC-C4 emulator's: `[camera.errors]` does not apply).
    #[arg(long, value_name = "FILE.toml")]
    pub sim_config: Option<PathBuf>,
}

/// `mage emulate`: prints the two device paths and serves them until Ctrl-C.
///
/// # Errors
/// The exit code (2 for bad input) and the error to print.
pub fn main(args: &EmulateArgs) -> Result<(), (u8, anyhow::Error)> {
    let mut options = EmulateOptions::new(WorldChoice::parse(&args.world));
    options.profile = args.profile.clone();
    options.seed = args.seed;
    options.link_rflex = args.link_rflex.clone();
    options.link_ptz = args.link_ptz.clone();
    options.camera_socket = args.camera_socket.clone();
    options.start = args.start;
    options.faults = args.faults.clone().unwrap_or_default();
    options.joystick = args.joystick.clone().unwrap_or_default();
    if let Some(path) = &args.sim_config {
        options.model = mage_sim::SimFile::load(path)
            .map_err(|error| (2, anyhow::anyhow!("--sim-config: {error}")))?;
    }
    run_emulate(&options, |devices| {
        let shown = |path: &str, link: &Option<PathBuf>| match link {
            Some(link) => format!("{path} (linked at {})", link.display()),
            None => path.to_owned(),
        };
        let rflex = options
            .link_rflex
            .as_ref()
            .map_or_else(|| devices.rflex.clone(), |link| link.display().to_string());
        let ptz = options
            .link_ptz
            .as_ref()
            .map_or_else(|| devices.ptz.clone(), |link| link.display().to_string());
        println!("rflex {}", shown(&devices.rflex, &options.link_rflex));
        println!("ptz   {}", shown(&devices.ptz, &options.link_ptz));
        println!("camera {}", devices.camera);
        if !options.faults.is_empty() {
            println!("faults {}", options.faults);
        }
        let dispenser = match &devices.dispenser {
            Some(dispenser) => {
                println!("dispenser {dispenser}");
                format!(" --dispenser {dispenser}")
            }
            None => String::new(),
        };
        println!(
            "mage emulate: {} with a {} (seed {}); drive it with `mage robot --port {rflex} --ptz-port {ptz} --camera {}{dispenser}`; Ctrl-C ends",
            options.world.label(),
            options.profile,
            options.seed,
            devices.camera,
        );
    })
    .map_err(|error| {
        let code = if error.is_bad_input() { 2 } else { 1 };
        (code, anyhow::anyhow!("{error}"))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_joystick_script_reads_in_time_order_and_bad_moves_are_named() {
        let script: JoystickScript = "8s:0,0,0; 2s:-5,80,1".parse().expect("valid");
        assert_eq!(
            script.moves,
            [
                (Duration::from_secs(2), -5, 80, 1),
                (Duration::from_secs(8), 0, 0, 0)
            ]
        );
        for (spec, named) in [
            ("2:0,80,1", "seconds"),
            ("-1s:0,80,1", "seconds"),
            ("2s:0,80", "AT:X,Y,BUTTONS"),
            ("2s:0,80,256", "AT:X,Y,BUTTONS"),
            ("2s", "AT:X,Y,BUTTONS"),
        ] {
            let error = spec.parse::<JoystickScript>().expect_err(spec);
            assert!(error.contains(named), "{spec}: {error}");
        }
    }
}
