//! `mage emulate`: the simulated robot behind the real bytes. A virtual rFlex controller
//! and a virtual VC-C4, each on a pseudo-terminal, until Ctrl-C; `mage robot` (or any
//! other rFlex or VC-C4 host) then drives the simulated robot through the real protocol.

use crate::WorldChoice;
use mage_rflex::{ProfileError, RflexProfile};
use mage_robot::Pose2D;
use mage_sim::emulator::{ControllerOptions, Pty, PtyError, Vcc4Emulator};
use mage_sim::{RflexEmulator, SimConfig, SimError, WorldError};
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
    /// Stop after this long (tests); `None` runs until Ctrl-C or SIGTERM.
    pub duration: Option<Duration>,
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
            duration: None,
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
}

impl EmulateError {
    /// True for errors caused by the user's input (exit code 2).
    #[must_use]
    pub fn is_bad_input(&self) -> bool {
        matches!(
            self,
            Self::World(_) | Self::Profile(_) | Self::Simulation(_) | Self::Link { .. }
        )
    }
}

/// Runs both emulators until Ctrl-C, SIGTERM or the options' duration. `on_ready` gets
/// the rFlex and VC-C4 terminal paths once a host can open them.
///
/// # Errors
/// Bad input (world, profile, start pose, a link path that is taken), or a system that
/// cannot make pseudo-terminals.
pub fn run_emulate(
    options: &EmulateOptions,
    on_ready: impl FnOnce(&str, &str),
) -> Result<(), EmulateError> {
    let world = Arc::new(options.world.load()?);
    let profile = RflexProfile::load(&options.profile)?;
    let start = options.start.unwrap_or_else(|| world.default_start());
    let (controller, handle) = RflexEmulator::new(
        Arc::clone(&world),
        profile,
        SimConfig::new(options.seed, start),
        ControllerOptions::default(),
    )?;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(EmulateError::Runtime)?;
    runtime.block_on(async move {
        let rflex = Pty::open("rflex")?;
        let ptz = Pty::open("vcc4")?;
        let mut links = Vec::new();
        for (link, target) in [
            (&options.link_rflex, &rflex.path),
            (&options.link_ptz, &ptz.path),
        ] {
            if let Some(link) = link {
                place_link(link, Path::new(target))?;
                links.push(link.clone());
            }
        }
        on_ready(&rflex.path, &ptz.path);
        let shutdown = CancellationToken::new();
        let served = tokio::spawn(controller.serve(rflex.stream, shutdown.clone()));
        let _camera = Vcc4Emulator::spawn(ptz.stream);
        let mut reports = tokio::time::interval(REPORT_PERIOD);
        reports.tick().await;
        let stop = async {
            match options.duration {
                Some(duration) => tokio::time::sleep(duration).await,
                None => crate::robot::stop_signal().await,
            }
        };
        tokio::pin!(stop);
        loop {
            tokio::select! {
                biased;
                () = &mut stop => break,
                _ = reports.tick() => {
                    let truth = *handle.truth.borrow();
                    let status = *handle.status.borrow();
                    println!(
                        "  {:6.0} s  at ({:.2}, {:.2}) m  travelled {:.1} m  contacts {}  frames in {} out {}  watchdog stops {}",
                        truth.stamp.as_secs_f64(),
                        truth.pose.x_m,
                        truth.pose.y_m,
                        truth.distance_m,
                        truth.contacts,
                        status.frames_received,
                        status.frames_sent,
                        status.watchdog_trips,
                    );
                }
            }
        }
        shutdown.cancel();
        let outcome = served.await;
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
    /// Also reach the virtual rFlex at this path (a symbolic link to its terminal).
    #[arg(long, value_name = "PATH")]
    pub link_rflex: Option<PathBuf>,
    /// Also reach the virtual VC-C4 at this path.
    #[arg(long, value_name = "PATH")]
    pub link_ptz: Option<PathBuf>,
    /// The seed of every random number of the simulation.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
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
    run_emulate(&options, |rflex, ptz| {
        let shown = |path: &str, link: &Option<PathBuf>| match link {
            Some(link) => format!("{path} (linked at {})", link.display()),
            None => path.to_owned(),
        };
        println!("rflex {}", shown(rflex, &options.link_rflex));
        println!("ptz   {}", shown(ptz, &options.link_ptz));
        println!(
            "mage emulate: {} with a {} (seed {}); drive it with `mage robot --port {rflex} --ptz-port {ptz}`; Ctrl-C ends",
            options.world.label(),
            options.profile,
            options.seed
        );
    })
    .map_err(|error| {
        let code = if error.is_bad_input() { 2 } else { 1 };
        (code, anyhow::anyhow!("{error}"))
    })
}
