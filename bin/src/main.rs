//! `mage`: run the three-layer robot in the simulator (or, later, on an rFlex base) and
//! watch it in Rerun. `mage` alone runs ten simulated minutes in the built-in `hicks`.

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use mage_app::{Localize, SimRunOptions, VizTarget, WorldChoice, output, run_sim};
use mage_robot::Pose2D;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

/// mimalloc rather than the system's allocator: a recording run frees its camera frames
/// and message batches on the writer thread, and mimalloc hands memory back across
/// threads without the system allocator's arena locks.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Turns transparent huge pages off for the process (Linux). A recording run hands its
/// frames, batches and Rerun's chunks from thread to thread, so each thread keeps taking
/// fresh memory, and with huge pages every first touch of a fresh 2 MiB region makes the
/// kernel zero all of it: profiled, that zeroing was the largest single cost of `--rrd`
/// on every thread of the view. With 4 KiB pages only what is touched is zeroed.
/// Measured on 2 cores, ten minutes of `hicks`, median of ten runs: `--rrd` 374 → 307 ms,
/// `--mcap` 334 → 312 ms, a plain run unchanged (255 → 251 ms). The setting is the
/// process's and passes to what it starts: a viewer started by `--spawn` runs without
/// huge pages too.
fn small_pages_only() {
    #[cfg(target_os = "linux")]
    if let Err(error) = rustix::thread::disable_transparent_huge_pages(true) {
        tracing::debug!("transparent huge pages stay on: {error}");
    }
}

#[derive(Debug, Parser)]
#[command(
    name = "mage",
    version,
    about = "A three-layer mobile robot: wander, map, localize. Runs `mage sim` when no command is given.",
    args_conflicts_with_subcommands = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    sim: SimArgs,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the robot in a simulated world (the default).
    Sim(Box<SimArgs>),
    /// Run the layers on the real robot: the rFlex base, optionally the VC-C4 head.
    Robot(Box<mage_app::robot::RobotArgs>),
    /// Serve a virtual rFlex controller and VC-C4 on pseudo-terminals, until Ctrl-C.
    Emulate(Box<mage_app::emulate::EmulateArgs>),
    /// Feed a `--mcap` recording back through the middle and top layers and summarise it.
    Replay(Box<mage_app::replay::ReplayArgs>),
    /// Reproduce one of the paper's experiments in the simulator (`kalman`: section 4).
    Experiment(Box<mage_app::experiment::ExperimentArgs>),
    /// List the worlds built into the binary.
    Worlds,
    /// Measure the hot paths and print the figures.
    Bench {
        /// Print one JSON object of named figures.
        #[arg(long)]
        json: bool,
        /// Only this group of figures (`sim`, `schema`, `grid`, `rflex`, ...).
        #[arg(long, value_name = "GROUP")]
        only: Option<String>,
    },
}

#[derive(Debug, Args, Clone)]
struct SimArgs {
    /// A built-in world (see `mage worlds`) or a ROS map_server YAML file.
    #[arg(long, default_value = "hicks", value_name = "NAME|PATH.yaml")]
    world: String,
    /// Start pose in the map frame, metres and radians (default: the world's start).
    #[arg(long, value_name = "X,Y,THETA", value_parser = parse_pose, allow_hyphen_values = true)]
    start: Option<Pose2D>,
    /// Simulated minutes to run.
    #[arg(long, default_value_t = 10.0, value_parser = parse_minutes, allow_hyphen_values = true)]
    minutes: f64,
    /// The seed of every random number of the run.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Pace the run at wall-clock speed instead of as fast as possible.
    #[arg(long)]
    realtime: bool,
    /// Directory for the run's files (default: a new folder in runs/ named by the UTC time).
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Also write summary.json here.
    #[arg(long, value_name = "PATH")]
    summary_json: Option<PathBuf>,
    /// Save a Rerun recording to this .rrd file.
    #[arg(long, value_name = "PATH", conflicts_with = "connect")]
    rrd: Option<PathBuf>,
    /// Stream to a running Rerun viewer (default rerun+http://127.0.0.1:9876/proxy).
    #[arg(long, value_name = "URL", num_args = 0..=1, default_missing_value = "")]
    connect: Option<String>,
    /// Start the `rerun` viewer found on PATH and stream to it.
    #[arg(long, conflicts_with_all = ["rrd", "connect"])]
    spawn: bool,
    /// The planner's mission: phases with lengths (s, m) or end conditions, e.g.
    /// `explore:10m,survey:1m,explore:4m`, `goto:X,Y`, `return-home`.
    #[arg(long, default_value = "explore", value_name = "SPEC")]
    mission: String,
    /// Override schema periods in milliseconds (0 turns a schema off), e.g. `stalled=0`.
    #[arg(long, value_name = "NAME=MS,...", allow_hyphen_values = true)]
    periods: Option<String>,
    /// How the robot knows where it is: `off` (odometry alone), `truth` (the
    /// simulator's true pose, an oracle for measuring the mapping on its own), or a
    /// landmark gain: `jump`, `const:KXY,KTHETA` (the default, the paper's 0.3/0.1),
    /// `distance:NEAR..FAR`, `peraxis`, `growing`, `ekf`.
    #[arg(long, default_value = "const:0.3,0.1", value_name = "MODE", value_parser = parse_localize)]
    localize: Localize,
    /// Record every reading and decision to this MCAP file (opens in Foxglove; `mage replay`).
    #[arg(long, value_name = "PATH")]
    mcap: Option<PathBuf>,
}

fn parse_localize(text: &str) -> Result<Localize, String> {
    Localize::parse(text).map_err(|error| error.to_string())
}

fn parse_pose(text: &str) -> Result<Pose2D, String> {
    let parts: Vec<&str> = text.split(',').map(str::trim).collect();
    let [x, y, theta] = parts.as_slice() else {
        return Err(format!("expected X,Y,THETA (three numbers), got `{text}`"));
    };
    let number = |name: &str, value: &str| -> Result<f64, String> {
        value
            .parse::<f64>()
            .ok()
            .filter(|number| number.is_finite())
            .ok_or_else(|| format!("{name} must be a finite number, got `{value}`"))
    };
    Ok(Pose2D::new(
        number("X", x)?,
        number("Y", y)?,
        number("THETA", theta)?,
    ))
}

fn parse_minutes(text: &str) -> Result<f64, String> {
    let minutes: f64 = text
        .parse()
        .map_err(|_| format!("expected a number of minutes, got `{text}`"))?;
    if !minutes.is_finite() || minutes < 0.0 {
        return Err(format!(
            "the duration must be zero or more minutes, got `{text}`"
        ));
    }
    Ok(minutes)
}

/// An error that ends the program, with its exit code.
struct Failure {
    code: u8,
    error: anyhow::Error,
}

impl From<anyhow::Error> for Failure {
    fn from(error: anyhow::Error) -> Self {
        Self { code: 1, error }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    small_pages_only();
    let result = match cli.command {
        Some(Command::Sim(args)) => sim(&args),
        None => sim(&cli.sim),
        Some(Command::Robot(args)) => {
            mage_app::robot::main(&args).map_err(|(code, error)| Failure { code, error })
        }
        Some(Command::Emulate(args)) => {
            mage_app::emulate::main(&args).map_err(|(code, error)| Failure { code, error })
        }
        Some(Command::Replay(args)) => {
            mage_app::replay::main(&args).map_err(|(code, error)| Failure { code, error })
        }
        Some(Command::Experiment(args)) => {
            mage_app::experiment::main(&args).map_err(|(code, error)| Failure { code, error })
        }
        Some(Command::Worlds) => {
            for (name, description) in mage_sim::World::builtin_names() {
                println!("{name:8} {description}");
            }
            Ok(())
        }
        Some(Command::Bench { json, only }) => bench(json, only.as_deref()),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(failure) => {
            eprintln!("error: {:#}", failure.error);
            ExitCode::from(failure.code)
        }
    }
}

fn sim(args: &SimArgs) -> Result<(), Failure> {
    let mut options = SimRunOptions::new(WorldChoice::parse(&args.world));
    options.start = args.start;
    options.duration = Duration::from_secs_f64(args.minutes * 60.0);
    options.seed = args.seed;
    options.realtime = args.realtime;
    options.progress = true;
    options.mission = args.mission.clone();
    options.periods = args.periods.clone();
    options.localize = args.localize;
    options.mcap.clone_from(&args.mcap);
    options.viz = VizTarget::from_flags(args.rrd.as_ref(), args.connect.as_ref(), args.spawn);
    let out_dir = match &args.out {
        Some(dir) => dir.clone(),
        None => output::timestamped_run_dir(&PathBuf::from("runs"), unix_seconds_now()),
    };
    let result = run_sim(&options).map_err(|error| Failure {
        code: if error.is_bad_input() { 2 } else { 1 },
        // The run error's message already names its cause; no chain to repeat.
        error: anyhow::anyhow!("{error}"),
    })?;
    output::write_run_dir(&out_dir, &result).context("writing the run directory")?;
    if let Some(path) = &args.summary_json {
        output::write_summary(path, &result.summary).context("writing --summary-json")?;
    }
    let summary = &result.summary;
    println!(
        "mage sim: {} for {:.0} simulated s (seed {}) in {:.2} wall s, {:.0}x real time",
        summary.world,
        summary.sim_seconds,
        summary.seed,
        summary.wall_seconds,
        summary.real_time_factor
    );
    println!(
        "  travelled {:.1} m with {} contact(s); pose error final {:.2} m (rms {:.2}, max {:.2}), heading error final {:.3} rad",
        summary.distance_m,
        summary.contacts,
        summary.pose_error_m.final_value,
        summary.pose_error_m.rms,
        summary.pose_error_m.max,
        summary.heading_error_rad.final_value
    );
    if summary.mission.len() > 1 {
        for phase in &summary.mission {
            println!(
                "  phase {:12} {:7.1} s .. {:7.1} s  {}",
                phase.mode, phase.started_s, phase.ended_s, phase.outcome
            );
        }
    }
    summary.print_maps();
    if let Some(home) = &summary.return_home {
        println!(
            "  return home: {} after {:.0} s, {:.2} m from the start",
            if home.reached {
                "reached"
            } else {
                "not reached"
            },
            home.seconds,
            home.final_distance_m
        );
    }
    if summary.stuck_escapes > 0 {
        println!(
            "  the boredom schema escaped {} time(s)",
            summary.stuck_escapes
        );
    }
    println!("  files in {}", out_dir.display());
    Ok(())
}

fn bench(json: bool, only: Option<&str>) -> Result<(), Failure> {
    if cfg!(debug_assertions) {
        eprintln!(
            "warning: this is a debug build; run `cargo run --release -- bench` for real figures"
        );
    }
    let figures = mage_app::bench::all_figures(only)?;
    if figures.is_empty() {
        return Err(Failure {
            code: 2,
            error: anyhow::anyhow!(
                "--only {}: no such group or figure",
                only.unwrap_or_default()
            ),
        });
    }
    if json {
        println!(
            "{}",
            serde_json::to_string(&figures).context("encoding the figures")?
        );
    } else {
        for (name, value) in &figures {
            println!("{name:28} {value:>16.1}");
        }
    }
    Ok(())
}

#[allow(
    clippy::disallowed_methods,
    reason = "the run directory is named by the wall clock; no layer sees it"
)]
fn unix_seconds_now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |elapsed| elapsed.as_secs())
}
