//! `mage`: run the three-layer robot in the simulator (or, later, on an rFlex base) and
//! watch it in Rerun. `mage` alone runs ten simulated minutes in the built-in `hicks`.

use anyhow::Context as _;
use clap::{Args, Parser, Subcommand};
use mage_app::{SimRunOptions, WorldChoice, args, run_sim};
use mage_robot::Pose2D;
use std::process::ExitCode;
use std::time::Duration;

/// mimalloc rather than the system's allocator: a recording run frees its camera frames
/// and messages on the writer thread, and mimalloc hands memory back across threads
/// without the system allocator's arena locks. Measured on 2 cores, ten minutes of
/// `hicks` with `--mcap`, median of eight interleaved runs: 0.835 s of wall time with the
/// system's allocator, 0.691 s with mimalloc.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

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
    /// Calibrate a sensor on the robot (`ir`: the IR ring's curve, against a wall).
    Calibrate(Box<mage_app::calibrate::CalibrateArgs>),
    /// Reproduce one of the paper's experiments in the simulator (`kalman`: section 4).
    Experiment(Box<mage_app::experiment::ExperimentArgs>),
    /// List the worlds built into the binary.
    Worlds,
    /// Send a command to a running run's control socket (RUN_DIR/control.sock) and print
    /// its answer: `goto X,Y`, `goto place:NAME`, `return-home`, `mission SPEC`,
    /// `periods NAME=MS,...`, `teleop`, `pause`, `resume`, `stop`, `status`, `help`.
    /// Exit code 0 when the command is taken, 2 when it is refused.
    Ctl {
        /// The run's directory (its --out).
        run_dir: std::path::PathBuf,
        /// The command and its argument.
        #[arg(required = true, num_args = 1.., allow_hyphen_values = true)]
        command: Vec<String>,
    },
    /// Work on a run directory's maps: `mage map name DIR NODE NAME` names node NODE of
    /// DIR/topo.json, for `--map-in DIR --mission goto:place:NAME`.
    Map {
        #[command(subcommand)]
        action: MapAction,
    },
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

#[derive(Debug, Subcommand, Clone)]
enum MapAction {
    /// Name a node of the topological map.
    Name {
        /// A run directory (with topo.json).
        dir: std::path::PathBuf,
        /// The node's index (topo.json lists them in order; topo.png draws them).
        node: usize,
        /// One word of letters, digits, `-` and `_`.
        name: String,
    },
}

#[derive(Debug, Args, Clone)]
struct SimArgs {
    /// A built-in world (see `mage worlds`) or a ROS map_server YAML file.
    #[arg(long, default_value = "hicks", value_name = "NAME|PATH.yaml")]
    world: String,
    /// Start pose in the map frame, metres and radians (default: the world's start);
    /// repeated with `--robots`, one for each robot in turn.
    #[arg(long, value_name = "X,Y,THETA", value_parser = args::parse_pose, allow_hyphen_values = true)]
    start: Vec<Pose2D>,
    /// Robots in the world, each with its own drivers and layers, seeing each other
    /// (those without a `--start` are placed near the first).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=1000))]
    robots: u64,
    /// Simulated minutes to run.
    #[arg(long, default_value_t = 10.0, value_parser = args::parse_minutes, allow_hyphen_values = true)]
    minutes: f64,
    /// The seed of every random number of the run.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Pace the run at wall-clock speed instead of as fast as possible.
    #[arg(long)]
    realtime: bool,
    /// The ring dispenser: `sim` (the simulator's, which lays each ring at the robot's
    /// true centre) or `none`.
    #[arg(long, default_value = "sim", value_name = "KIND")]
    dispenser: String,
    /// The simulated robot: a built-in profile (magellan-pro, magellan, b21r) or an rFlex
    /// profile TOML file, as `mage robot --profile` takes (default: the Magellan Pro).
    #[arg(long, value_name = "NAME|FILE.toml")]
    profile: Option<String>,
    /// Every model parameter of the simulator, each optional (see
    /// crates/sim/sim-config.example.toml for the fields and their defaults).
    #[arg(long, value_name = "FILE.toml")]
    sim_config: Option<std::path::PathBuf>,
    /// People walking and doors opening and closing (default: a map_server world's
    /// sidecar, STEM.people.yaml beside STEM.yaml, if there is one).
    #[arg(long, value_name = "FILE.yaml")]
    people: Option<std::path::PathBuf>,
    /// Pick the robot up at T simulated seconds and set it down at X,Y,THETA (map frame),
    /// unseen by its odometry; repeatable. With `--robots`, robot 0.
    #[arg(long = "kidnap-at", value_name = "T:X,Y,THETA", value_parser = args::parse_kidnap, allow_hyphen_values = true)]
    kidnap_at: Vec<mage_sim::Kidnap>,
    #[command(flatten)]
    run: args::RunArgs,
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
    {
        use tracing_subscriber::layer::SubscriberExt as _;
        use tracing_subscriber::util::SubscriberInitExt as _;
        // The console keeps the warnings it shows; the writer keeps log lines off its
        // screen (see `terminal::LogWriter`).
        tracing_subscriber::registry()
            .with(
                tracing_subscriber::EnvFilter::try_from_default_env()
                    .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
            )
            .with(tracing_subscriber::fmt::layer().with_writer(mage_app::terminal::LogWriter))
            .with(mage_app::console::WarningsLayer)
            .init();
    }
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
        Some(Command::Calibrate(args)) => {
            mage_app::calibrate::main(&args).map_err(|(code, error)| Failure { code, error })
        }
        Some(Command::Experiment(args)) => {
            mage_app::experiment::main(&args).map_err(|(code, error)| Failure { code, error })
        }
        Some(Command::Map {
            action: MapAction::Name { dir, node, name },
        }) => mage_app::prior::name_place(&dir, node, &name)
            .map(|()| {
                println!(
                    "node {node} of {} is `{name}`",
                    dir.join("topo.json").display()
                );
            })
            .map_err(|error| Failure {
                code: 2,
                error: error.into(),
            }),
        Some(Command::Ctl { run_dir, command }) => ctl(&run_dir, &command.join(" ")),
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

fn ctl(run_dir: &std::path::Path, command: &str) -> Result<(), Failure> {
    let (answer, taken) = mage_app::control::client(run_dir, command).map_err(|error| Failure {
        code: 2,
        error: anyhow::anyhow!(error),
    })?;
    println!("{answer}");
    if taken {
        Ok(())
    } else {
        Err(Failure {
            code: 2,
            error: anyhow::anyhow!("the run refused `{command}`"),
        })
    }
}

fn sim(args: &SimArgs) -> Result<(), Failure> {
    let refuse = |message: &str| Failure {
        code: 2,
        error: anyhow::anyhow!("{message}"),
    };
    match args.run.teleop {
        Some(mage_app::teleop::TeleopInput::Joystick) => {
            return Err(refuse(
                "--teleop joystick: the simulator has no joystick; `mage emulate` serves one to `mage robot --teleop joystick`",
            ));
        }
        Some(mage_app::teleop::TeleopInput::Keys) if !args.realtime => {
            return Err(refuse(
                "--teleop keys needs --realtime: without it the simulated run is over before a key is pressed",
            ));
        }
        _ => {}
    }
    let mut options = SimRunOptions::new(WorldChoice::parse(&args.world));
    if let Some(name) = &args.profile {
        options.profile = mage_rflex::RflexProfile::load(name)
            .map_err(|error| refuse(&format!("--profile: {error}")))?
            .robot;
    }
    if let Some(path) = &args.sim_config {
        options.model = mage_sim::SimFile::load(path)
            .map_err(|error| refuse(&format!("--sim-config: {error}")))?;
    }
    options.people.clone_from(&args.people);
    if let Some(path) = &args.people {
        mage_sim::Actors::load(path).map_err(|error| refuse(&format!("--people: {error}")))?;
    }
    if args.start.len() as u64 > args.robots {
        return Err(refuse(&format!(
            "--start is given {} times for --robots {}: one start a robot at most",
            args.start.len(),
            args.robots
        )));
    }
    options.start = args.start.first().copied();
    options.more_starts = args.start.iter().skip(1).copied().collect();
    options.robots = usize::try_from(args.robots).unwrap_or(1);
    options.kidnaps.clone_from(&args.kidnap_at);
    options.duration = Duration::from_secs_f64(args.minutes * 60.0);
    options.seed = args.seed;
    options.realtime = args.realtime;
    // The console shows the run's time itself; a bar would tear its screen.
    options.progress = !args.run.console;
    options.mission = args.run.mission_or_explore();
    options.periods.clone_from(&args.run.periods);
    options.map_in.clone_from(&args.run.map_in);
    if let Some(model) = args.run.grid_model {
        options.grid = model.apply(options.grid);
    }
    options.localize = args.run.localize.unwrap_or_default();
    options.mcap.clone_from(&args.run.mcap);
    options.mcap_camera = args.run.mcap_camera;
    options.viz = args.run.viz();
    options.stop_on_signal = true;
    options.dispenser = match mage_app::dispenser::DispenserChoice::parse(&args.dispenser) {
        Ok(mage_app::dispenser::DispenserChoice::Sim) => true,
        Ok(mage_app::dispenser::DispenserChoice::None) => false,
        Ok(_) => {
            return Err(Failure {
                code: 2,
                error: anyhow::anyhow!(
                    "--dispenser {}: the simulator lays its own rings (sim) or none; prompt and dio: are for `mage robot`",
                    args.dispenser
                ),
            });
        }
        Err(error) => {
            return Err(Failure {
                code: 2,
                error: error.into(),
            });
        }
    };
    let (dir, operator) = args
        .run
        .start()
        .map_err(|error| Failure { code: 2, error })?;
    options.operator = operator;
    let result = run_sim(&options).map_err(|error| {
        args.run.abandon(&dir);
        Failure {
            code: if error.is_bad_input() { 2 } else { 1 },
            // The run error's message already names its cause; no chain to repeat.
            error: anyhow::anyhow!("{error}"),
        }
    })?;
    args.run.finish("sim", &dir, &result)?;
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
