//! `mage experiment kalman`: the paper's section 4 reproduced in the simulator.
//!
//! Per world and seed it runs the paper's gain settings (K = 0; constant 0.3/0.1,
//! 0.3/0.3, 0.5/0.3, 0.5/0.5; K rising 0.3→0.7 and falling 0.4→0.1 with the ring's
//! distance) and ours (`peraxis`, `growing`, `ekf`), all on the same physical path: the
//! wander never reads the estimate, so with one seed the robot drives the same floor in
//! every setting and only the estimate (and the map built from it) differs.
//!
//! It writes, in the output folder:
//! - `table.csv`, `table.md`: per condition and setting (over all runs, and per world)
//!   the pose error rms and max, the heading error rms, the map's wall precision and
//!   recall and the number of corrections: `table.md` as mean ± the 95 % confidence
//!   interval, `table.csv` with the sample sd too; `findings.md`, the paper's findings
//!   judged (see `experiment_findings`); `table.md` also
//!   has the mean correction by sighting number (the paper's Figure 29 in numbers);
//! - `runs.csv`: the same measurements for each run;
//! - the paper's figures as PNG: `fig11-odometry-error.png`,
//!   `fig27-correction-vs-time.png`, `fig28-heading-correction.png`,
//!   `fig29-correction-per-sighting.png`, and the map of each setting in `maps/` (seed 1
//!   of `hicks`, or of the first world) with all of them side by side in `maps.png`
//!   (Figures 19–26); also `pose-error.png`, the mean pose error over time per setting.
//!
//! The figures are drawn with `plotters` on its bitmap backend, with a font embedded in
//! the binary: nothing on the machine is needed.

use crate::run::RunError;
use crate::sim_run::{Localize, SimRunOptions, WorldChoice, run_sim};
use crate::summary::Summary;
use clap::{Args, Subcommand};
use mage_grid::EvidenceGrid;
use mage_landmark::CorrectionEvent;
use plotters::coord::Shift;
use plotters::coord::ranged1d::ValueFormatter;
use plotters::prelude::*;
use std::fmt::Write as _;
use std::fs;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// `mage experiment`: reproductions of the paper's experiments.
#[derive(Debug, Args)]
pub struct ExperimentArgs {
    #[command(subcommand)]
    pub experiment: Experiment,
}

/// Which experiment.
#[derive(Debug, Subcommand)]
pub enum Experiment {
    /// The paper's section 4: the Kalman gain settings compared, with its figures.
    Kalman(KalmanArgs),
    /// The maps with the true pose: the paper's wander against frontier exploration.
    Maps(crate::experiment_maps::MapsArgs),
}

/// The flags of `mage experiment kalman`.
#[derive(Debug, Args, Clone)]
pub struct KalmanArgs {
    /// Folder for the tables and figures (default: `runs/experiment-<UTC time>`).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Seeds per world and setting (seeds 1..=N).
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..))]
    pub seeds: u64,
    /// Simulated minutes per run.
    #[arg(long, default_value_t = 20.0, value_parser = parse_positive_minutes, allow_hyphen_values = true)]
    pub minutes: f64,
    /// The worlds, comma-separated (built-in names or map_server YAML files).
    #[arg(long, default_value = "hicks,lab", value_name = "A,B", value_parser = parse_worlds)]
    pub worlds: WorldList,
    /// Also sweep the constant gains, Kxy × Kθ over 0.05, 0.1, 0.2, 0.3, 0.5, and `jump`.
    #[arg(long)]
    pub sweep: bool,
    /// The simulator's error sources: `on` (the defaults), `off`, `both`, or `ablate`
    /// (both, and each source alone on top of `off`, over the settings the findings
    /// need: odometry alone, Kxy 0.3 with every Kθ, and 0.5/0.5).
    #[arg(long, default_value = "on", value_name = "on|off|both|ablate")]
    pub sources: SourcesChoice,
    /// Runs at once (default: the machine's cores).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    pub jobs: Option<u64>,
    /// Write the findings' table into this README, between its
    /// `<!-- kalman-findings:begin -->` and `<!-- kalman-findings:end -->` lines.
    #[arg(long, value_name = "README.md")]
    pub readme: Option<PathBuf>,
}

/// `--sources`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SourcesChoice {
    On,
    Off,
    Both,
    Ablate,
}

/// The `--worlds` list.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WorldList(pub Vec<WorldChoice>);

pub(crate) fn parse_worlds(text: &str) -> Result<WorldList, String> {
    let names: Vec<&str> = text.split(',').map(str::trim).collect();
    if names.iter().any(|name| name.is_empty()) {
        return Err(format!(
            "expected world names separated by commas, got `{text}`"
        ));
    }
    Ok(WorldList(
        names.into_iter().map(WorldChoice::parse).collect(),
    ))
}

fn parse_positive_minutes(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(minutes) if minutes.is_finite() && minutes > 0.0 => Ok(minutes),
        _ => Err(format!(
            "expected a positive number of minutes, got `{text}`"
        )),
    }
}

/// One gain setting of the experiment.
#[derive(Debug, Clone, PartialEq)]
pub struct Setting {
    /// How the paper (or we) call it.
    pub label: &'static str,
    pub localize: Localize,
    /// The paper's figure of its map after three passes, if the paper ran it.
    pub paper_figure: Option<u32>,
    /// Only in the gain sweep (`--sweep`): no map figure of its own.
    pub sweep_only: bool,
}

impl Setting {
    /// The `--localize` spelling, e.g. `const:0.3,0.1`.
    #[must_use]
    pub fn name(&self) -> String {
        self.localize.to_string()
    }

    /// A file-name-safe form of the name, e.g. `const-0.3-0.1`.
    #[must_use]
    pub fn slug(&self) -> String {
        self.name().replace("..", "-").replace([':', ','], "-")
    }
}

/// The settings, in the paper's order (Figures 20–26), then ours.
#[must_use]
pub fn kalman_settings() -> Vec<Setting> {
    let constant = |position, heading| Localize::Constant { position, heading };
    vec![
        Setting {
            label: "K = 0 (odometry alone)",
            localize: Localize::Off,
            paper_figure: Some(20),
            sweep_only: false,
        },
        Setting {
            label: "Kxy 0.3, Kθ 0.1",
            localize: constant(0.3, 0.1),
            paper_figure: Some(21),
            sweep_only: false,
        },
        Setting {
            label: "Kxy 0.3, Kθ 0.3",
            localize: constant(0.3, 0.3),
            paper_figure: Some(22),
            sweep_only: false,
        },
        Setting {
            label: "Kxy 0.5, Kθ 0.3",
            localize: constant(0.5, 0.3),
            paper_figure: Some(23),
            sweep_only: false,
        },
        Setting {
            label: "Kxy 0.5, Kθ 0.5",
            localize: constant(0.5, 0.5),
            paper_figure: Some(24),
            sweep_only: false,
        },
        Setting {
            label: "K rising 0.3→0.7 with distance",
            localize: Localize::Distance {
                near: 0.3,
                far: 0.7,
            },
            paper_figure: Some(25),
            sweep_only: false,
        },
        Setting {
            label: "K falling 0.4→0.1 with distance",
            localize: Localize::Distance {
                near: 0.4,
                far: 0.1,
            },
            paper_figure: Some(26),
            sweep_only: false,
        },
        Setting {
            label: "ours: per-axis K",
            localize: Localize::PerAxis,
            paper_figure: None,
            sweep_only: false,
        },
        Setting {
            label: "ours: growing P, K = P/(P+R)",
            localize: Localize::Growing,
            paper_figure: None,
            sweep_only: false,
        },
        Setting {
            label: "ours: full EKF",
            localize: Localize::Ekf,
            paper_figure: None,
            sweep_only: false,
        },
    ]
}

/// The gains the sweep tries on each axis.
pub const SWEEP_GAINS: [f64; 5] = [0.05, 0.1, 0.2, 0.3, 0.5];

/// [`kalman_settings`], then `jump` and every Kxy × Kθ of [`SWEEP_GAINS`] not already
/// there.
#[must_use]
pub fn sweep_settings() -> Vec<Setting> {
    let mut settings = kalman_settings();
    settings.push(Setting {
        label: "K = 1 (jump)",
        localize: Localize::Jump,
        paper_figure: None,
        sweep_only: true,
    });
    for position in SWEEP_GAINS {
        for heading in SWEEP_GAINS {
            let localize = Localize::Constant { position, heading };
            if settings.iter().all(|setting| setting.localize != localize) {
                settings.push(Setting {
                    label: "sweep",
                    localize,
                    paper_figure: None,
                    sweep_only: true,
                });
            }
        }
    }
    settings
}

/// The simulator a set of runs is made in: its models and the robot.
#[derive(Debug, Clone)]
pub struct Condition {
    /// How tables name it: `sources on`, `sources off`, `only floor pitch`, ...
    pub name: String,
    pub model: mage_sim::SimFile,
    pub profile: mage_robot::RobotProfile,
}

/// The error sources one at a time, as `--sources ablate` adds them to `sources off`.
const SOURCES: [&str; 6] = [
    "camera ahead",
    "read-back",
    "lens height",
    "floor pitch",
    "slip",
    "ring scatter",
];

impl Condition {
    /// The simulator's defaults: every error source on.
    #[must_use]
    pub fn sources_on() -> Self {
        Self {
            name: "sources on".to_owned(),
            model: mage_sim::SimFile::default(),
            profile: mage_robot::RobotProfile::magellan_pro(),
        }
    }

    /// Every error source off, the camera over the robot's centre.
    #[must_use]
    pub fn sources_off() -> Self {
        let mut profile = mage_robot::RobotProfile::magellan_pro();
        if let Some(camera) = &mut profile.camera {
            camera.x_m = 0.0;
            camera.y_m = 0.0;
        }
        Self {
            name: "sources off".to_owned(),
            model: mage_sim::SimFile::without_error_sources(),
            profile,
        }
    }

    /// `sources off` with one of [`SOURCES`] on, as the defaults have it.
    fn only(source: &str) -> Self {
        let mut condition = Self::sources_off();
        let defaults = Self::sources_on();
        let errors = &mut condition.model.camera.errors;
        let on = defaults.model.camera.errors;
        match source {
            "camera ahead" => condition.profile = defaults.profile,
            "read-back" => {
                errors.readback_step_rad = on.readback_step_rad;
                errors.pan_bias_max_rad = on.pan_bias_max_rad;
                errors.tilt_bias_max_rad = on.tilt_bias_max_rad;
                errors.angle_noise_rad = on.angle_noise_rad;
            }
            "lens height" => errors.lens_height_error_max_m = on.lens_height_error_max_m,
            "floor pitch" => errors.floor_pitch_max_rad = on.floor_pitch_max_rad,
            "slip" => {
                condition.model.odometry.contact_slip_fraction =
                    defaults.model.odometry.contact_slip_fraction;
            }
            _ => condition.model.dispenser = defaults.model.dispenser,
        }
        condition.name = format!("only {source}");
        condition
    }
}

/// The conditions `--sources` asks for, and which settings (by index into `settings`)
/// run in each.
#[must_use]
pub fn conditions_for(
    choice: SourcesChoice,
    settings: &[Setting],
) -> (Vec<Condition>, Vec<(usize, usize)>) {
    let all: Vec<usize> = (0..settings.len()).collect();
    let every = |conditions: &[Condition]| -> Vec<(usize, usize)> {
        (0..conditions.len())
            .flat_map(|condition| all.iter().map(move |setting| (condition, *setting)))
            .collect()
    };
    match choice {
        SourcesChoice::On => {
            let conditions = vec![Condition::sources_on()];
            let cells = every(&conditions);
            (conditions, cells)
        }
        SourcesChoice::Off => {
            let conditions = vec![Condition::sources_off()];
            let cells = every(&conditions);
            (conditions, cells)
        }
        SourcesChoice::Both | SourcesChoice::Ablate => {
            let mut conditions = vec![Condition::sources_on(), Condition::sources_off()];
            let mut cells = every(&conditions);
            if choice == SourcesChoice::Ablate {
                let needed: Vec<usize> = settings
                    .iter()
                    .enumerate()
                    .filter(|(_, setting)| {
                        crate::experiment_findings::needed_for_attribution(setting.localize)
                    })
                    .map(|(index, _)| index)
                    .collect();
                for source in SOURCES {
                    let condition = conditions.len();
                    conditions.push(Condition::only(source));
                    cells.extend(needed.iter().map(|setting| (condition, *setting)));
                }
            }
            (conditions, cells)
        }
    }
}

/// The setting whose corrections Figures 27–29 show: the falling gain, as the paper's
/// Figure 28 says of its own data.
const FIGURE_SETTING: Localize = Localize::Distance {
    near: 0.4,
    far: 0.1,
};

/// The settings whose mean correction per sighting Figure 29 draws as lines.
const FIGURE_29_LINES: [Localize; 4] = [
    Localize::Constant {
        position: 0.3,
        heading: 0.1,
    },
    FIGURE_SETTING,
    Localize::Growing,
    Localize::Ekf,
];

/// How many sightings of a ring Figure 29 shows: the shrinking happens in the first few;
/// `table.md` has the rest in buckets.
const FIGURE_29_SIGHTINGS: u32 = 20;

/// What decides an experiment.
#[derive(Debug, Clone)]
pub struct KalmanPlan {
    pub worlds: Vec<WorldChoice>,
    /// Seeds 1..=seeds.
    pub seeds: u64,
    pub duration: Duration,
    pub settings: Vec<Setting>,
    /// The simulators the runs are made in; the first one's runs draw the figures.
    pub conditions: Vec<Condition>,
    /// Which (condition, setting) pairs run, for every world and seed.
    pub cells: Vec<(usize, usize)>,
    /// Runs at once.
    pub jobs: usize,
}

impl KalmanPlan {
    /// The paper's settings and ours, with the error sources on, one run at a time.
    #[must_use]
    pub fn papers(worlds: Vec<WorldChoice>, seeds: u64, duration: Duration) -> Self {
        let settings = kalman_settings();
        let (conditions, cells) = conditions_for(SourcesChoice::On, &settings);
        Self {
            worlds,
            seeds,
            duration,
            settings,
            conditions,
            cells,
            jobs: 1,
        }
    }
}

/// One run's measurements, kept for the tables and figures.
#[derive(Debug, Clone)]
pub struct RunRecord {
    pub world: String,
    pub seed: u64,
    /// Index into [`KalmanPlan::conditions`].
    pub condition: usize,
    /// Index into [`KalmanPlan::settings`].
    pub setting: usize,
    pub summary: Summary,
    /// Every simulated second: the time, the position error and the signed heading error
    /// (estimate − truth).
    pub errors: Vec<ErrorSample>,
    pub corrections: Vec<CorrectionEvent>,
}

/// The estimate's error at one moment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ErrorSample {
    pub sim_seconds: f64,
    pub position_m: f64,
    pub heading_rad: f64,
}

/// All runs of an experiment, and the maps of the first seed in the map world.
#[derive(Debug, Clone)]
pub struct KalmanResults {
    pub plan: KalmanPlan,
    pub runs: Vec<RunRecord>,
    /// The world whose maps are kept (`hicks` if it ran, else the first).
    pub map_world: String,
    /// Per setting index, the grid of seed 1 in the map world.
    pub maps: Vec<(usize, EvidenceGrid)>,
}

/// Why an experiment failed.
#[derive(Debug, thiserror::Error)]
pub enum ExperimentError {
    #[error("{world} seed {seed} {setting}: {source}")]
    Run {
        world: String,
        seed: u64,
        setting: String,
        #[source]
        source: Box<RunError>,
    },
    #[error(transparent)]
    World(#[from] mage_sim::WorldError),
    #[error("cannot write {path}: {reason}")]
    Write { path: PathBuf, reason: String },
    #[error("the embedded font does not load")]
    Font,
    #[error("a run of the experiment did not finish (its worker thread could not start)")]
    Unfinished,
}

impl ExperimentError {
    /// True for errors caused by the user's input (exit code 2).
    #[must_use]
    pub fn is_bad_input(&self) -> bool {
        match self {
            Self::World(_) => true,
            Self::Run { source, .. } => source.is_bad_input(),
            Self::Write { .. } | Self::Font | Self::Unfinished => false,
        }
    }
}

fn write_failed(path: &Path, reason: impl std::fmt::Display) -> ExperimentError {
    ExperimentError::Write {
        path: path.to_path_buf(),
        reason: reason.to_string(),
    }
}

/// Runs every world × seed × (condition, setting), `plan.jobs` at a time, each on a
/// thread of its own with its own current-thread runtime: a run depends only on its
/// inputs, so the results are the same at any number of jobs.
///
/// # Errors
/// A world that does not load (checked before anything runs), or a run that fails (the
/// first in the plan's order).
pub fn run_kalman(plan: &KalmanPlan, progress: bool) -> Result<KalmanResults, ExperimentError> {
    for world in &plan.worlds {
        world.load()?;
    }
    let map_world = plan
        .worlds
        .iter()
        .map(WorldChoice::label)
        .find(|label| label == "hicks")
        .or_else(|| plan.worlds.first().map(WorldChoice::label))
        .unwrap_or_default();
    let mut jobs = Vec::new();
    for world in &plan.worlds {
        for seed in 1..=plan.seeds {
            for &(condition, setting) in &plan.cells {
                jobs.push((world, seed, condition, setting));
            }
        }
    }
    let bar = if progress {
        let bar = indicatif::ProgressBar::new(jobs.len() as u64);
        if let Ok(style) = indicatif::ProgressStyle::with_template(
            "{spinner} run {pos}/{len} [{bar:40}] eta {eta}  {msg}",
        ) {
            bar.set_style(style.progress_chars("=> "));
        }
        bar
    } else {
        indicatif::ProgressBar::hidden()
    };
    let next = std::sync::atomic::AtomicUsize::new(0);
    let done: std::sync::Mutex<Vec<Option<RunOutcome>>> =
        std::sync::Mutex::new((0..jobs.len()).map(|_| None).collect());
    let work = || {
        loop {
            let index = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            let Some(&(world, seed, condition, setting)) = jobs.get(index) else {
                break;
            };
            let outcome = one_run(plan, world, seed, condition, setting, &map_world);
            bar.set_message(format!(
                "{} seed {seed} {} {}",
                world.label(),
                plan.conditions[condition].name,
                plan.settings[setting].name()
            ));
            bar.inc(1);
            if let Ok(mut done) = done.lock() {
                done[index] = Some(outcome);
            }
        }
    };
    std::thread::scope(|scope| {
        for worker in 0..plan.jobs.max(1) {
            // A worker that cannot start leaves its share to the others.
            let _ = std::thread::Builder::new()
                .name(format!("experiment-{worker}"))
                .spawn_scoped(scope, work);
        }
    });
    bar.finish_and_clear();
    let mut runs = Vec::new();
    let mut maps = Vec::new();
    let done = done.into_inner().unwrap_or_default();
    for outcome in done {
        let (record, grid) = outcome.ok_or(ExperimentError::Unfinished)??;
        if let Some(grid) = grid {
            maps.push((record.setting, grid));
        }
        runs.push(record);
    }
    Ok(KalmanResults {
        plan: plan.clone(),
        runs,
        map_world,
        maps,
    })
}

/// A run's record, and its grid when it is one the map figures show.
type RunOutcome = Result<(RunRecord, Option<EvidenceGrid>), ExperimentError>;

/// One run of the plan, and its grid when it is one the map figures show.
fn one_run(
    plan: &KalmanPlan,
    world: &WorldChoice,
    seed: u64,
    condition: usize,
    setting: usize,
    map_world: &str,
) -> RunOutcome {
    let simulator = &plan.conditions[condition];
    let chosen = &plan.settings[setting];
    let mut options = SimRunOptions::new(world.clone());
    options.seed = seed;
    options.duration = plan.duration;
    options.localize = chosen.localize;
    options.model = simulator.model.clone();
    options.profile = simulator.profile.clone();
    let result = run_sim(&options).map_err(|source| ExperimentError::Run {
        world: world.label(),
        seed,
        setting: format!("{} ({})", chosen.name(), simulator.name),
        source: Box::new(source),
    })?;
    let errors = result
        .trajectory
        .iter()
        .filter_map(|sample| {
            let truth = sample.truth?;
            Some(ErrorSample {
                sim_seconds: sample.sim_seconds,
                position_m: truth.distance_to(&sample.estimate),
                heading_rad: truth.heading_difference(&sample.estimate),
            })
        })
        .collect();
    let corrections = result
        .landmark_stats
        .map(|stats| stats.correction_log)
        .unwrap_or_default();
    let grid = (seed == 1 && condition == 0 && !chosen.sweep_only && world.label() == map_world)
        .then_some(result.grid)
        .flatten();
    Ok((
        RunRecord {
            world: world.label(),
            seed,
            condition,
            setting,
            summary: result.summary,
            errors,
            corrections,
        },
        grid,
    ))
}

/// Mean, sample standard deviation and the half-width of the 95 % confidence interval
/// of the mean (Student's t) over runs (NaN for no values; the spread NaN for one).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Spread {
    pub mean: f64,
    pub sd: f64,
    pub ci95: f64,
}

impl Spread {
    #[must_use]
    pub fn of(values: &[f64]) -> Self {
        if values.is_empty() {
            return Self {
                mean: f64::NAN,
                sd: f64::NAN,
                ci95: f64::NAN,
            };
        }
        let count = values.len() as f64;
        let mean = values.iter().sum::<f64>() / count;
        let variance = values
            .iter()
            .map(|value| (value - mean).powi(2))
            .sum::<f64>()
            / (count - 1.0);
        let sd = variance.sqrt();
        Self {
            mean,
            sd,
            ci95: crate::experiment_findings::student_t95(values.len() - 1) * sd / count.sqrt(),
        }
    }

    /// The interval's ends.
    #[must_use]
    pub fn interval(self) -> (f64, f64) {
        (self.mean - self.ci95, self.mean + self.ci95)
    }

    /// `mean ± half-width of the 95 % interval`.
    #[must_use]
    pub fn markdown(self, decimals: usize) -> String {
        if self.mean.is_nan() {
            "–".to_owned()
        } else if self.ci95.is_nan() {
            format!("{:.*}", decimals, self.mean)
        } else {
            format!("{:.*} ± {:.*}", decimals, self.mean, decimals, self.ci95)
        }
    }
}

/// One row of `table.csv`: a setting over the runs of one world, or of all (`all`).
#[derive(Debug, Clone, PartialEq)]
pub struct TableRow {
    pub condition: usize,
    pub setting: usize,
    pub world: String,
    pub runs: usize,
    pub pose_rms_m: Spread,
    pub pose_max_m: Spread,
    pub heading_rms_rad: Spread,
    pub wall_precision: Spread,
    pub wall_recall: Spread,
    pub corrections: Spread,
}

/// The rows, per condition: per setting over all worlds (only when there are several),
/// then per world; a setting that did not run under a condition has no row.
#[must_use]
pub fn table_rows(results: &KalmanResults) -> Vec<TableRow> {
    let worlds: Vec<String> = results.plan.worlds.iter().map(WorldChoice::label).collect();
    let mut groups: Vec<Option<&str>> = Vec::new();
    if worlds.len() > 1 {
        groups.push(None);
    }
    groups.extend(worlds.iter().map(|world| Some(world.as_str())));
    let mut rows = Vec::new();
    for condition in 0..results.plan.conditions.len() {
        for &group in &groups {
            for setting in 0..results.plan.settings.len() {
                let runs: Vec<&RunRecord> = results
                    .runs
                    .iter()
                    .filter(|run| {
                        run.condition == condition
                            && run.setting == setting
                            && group.is_none_or(|world| run.world == world)
                    })
                    .collect();
                if runs.is_empty() {
                    continue;
                }
                let spread = |value: &dyn Fn(&Summary) -> Option<f64>| {
                    Spread::of(
                        &runs
                            .iter()
                            .filter_map(|run| value(&run.summary))
                            .collect::<Vec<_>>(),
                    )
                };
                rows.push(TableRow {
                    condition,
                    setting,
                    world: group.unwrap_or("all").to_owned(),
                    runs: runs.len(),
                    pose_rms_m: spread(&|summary| summary.pose_error_m.map(|error| error.rms)),
                    pose_max_m: spread(&|summary| summary.pose_error_m.map(|error| error.max)),
                    heading_rms_rad: spread(&|summary| {
                        summary.heading_error_rad.map(|error| error.rms)
                    }),
                    wall_precision: spread(&|summary| summary.map.map(|map| map.wall_precision)),
                    wall_recall: spread(&|summary| summary.map.map(|map| map.wall_recall)),
                    corrections: spread(&|summary| {
                        Some(
                            summary
                                .landmarks
                                .map_or(0.0, |landmarks| landmarks.corrections as f64),
                        )
                    }),
                });
            }
        }
    }
    rows
}

/// `table.csv`: one line per row of [`table_rows`]. No field holds a comma (the label's
/// and the `--localize` spelling's become `;`), so a plain split reads it.
#[must_use]
pub fn table_csv(results: &KalmanResults, rows: &[TableRow]) -> String {
    let mut text = String::from(
        "condition,setting,localize,paper_figure,world,runs,pose_rms_m,pose_rms_sd_m,pose_rms_ci95_m,\
         pose_max_m,pose_max_sd_m,pose_max_ci95_m,heading_rms_rad,heading_rms_sd_rad,heading_rms_ci95_rad,\
         wall_precision,wall_precision_sd,wall_precision_ci95,wall_recall,wall_recall_sd,wall_recall_ci95,\
         corrections,corrections_sd,corrections_ci95\n",
    );
    for row in rows {
        let setting = &results.plan.settings[row.setting];
        let _ = write!(
            text,
            "{},{},{},{},{},{}",
            results.plan.conditions[row.condition].name,
            setting.label.replace(',', ";"),
            setting.name().replace(',', ";"),
            setting
                .paper_figure
                .map_or(String::new(), |figure| figure.to_string()),
            row.world,
            row.runs
        );
        for spread in [
            row.pose_rms_m,
            row.pose_max_m,
            row.heading_rms_rad,
            row.wall_precision,
            row.wall_recall,
            row.corrections,
        ] {
            let _ = write!(
                text,
                ",{:.4},{:.4},{:.4}",
                spread.mean, spread.sd, spread.ci95
            );
        }
        text.push('\n');
    }
    text
}

/// `runs.csv`: one line per run, to find the run behind a mean.
#[must_use]
pub fn runs_csv(results: &KalmanResults) -> String {
    let mut text = String::from(
        "condition,world,seed,localize,pose_rms_m,pose_max_m,pose_final_m,heading_rms_rad,wall_precision,\
         wall_recall,rings_dropped,sightings,rejected,corrections\n",
    );
    for run in &results.runs {
        let summary = &run.summary;
        let map = summary.map.unwrap_or_default();
        let landmarks = summary.landmarks.unwrap_or_default();
        let pose_error = summary.pose_error_m.unwrap_or_default();
        let heading_error = summary.heading_error_rad.unwrap_or_default();
        let _ = writeln!(
            text,
            "{},{},{},{},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{},{},{},{}",
            results.plan.conditions[run.condition].name,
            run.world,
            run.seed,
            results.plan.settings[run.setting].name().replace(',', ";"),
            pose_error.rms,
            pose_error.max,
            pose_error.final_value,
            heading_error.rms,
            map.wall_precision,
            map.wall_recall,
            landmarks.dropped,
            landmarks.sightings,
            landmarks.rejected,
            landmarks.corrections
        );
    }
    text
}

/// The sighting-number buckets of the correction table: first, second, ... sightings.
const SIGHTING_BUCKETS: [(u32, u32, &str); 6] = [
    (0, 0, "1st"),
    (1, 1, "2nd"),
    (2, 2, "3rd"),
    (3, 4, "4th–5th"),
    (5, 9, "6th–10th"),
    (10, u32::MAX, "11th+"),
];

/// `table.md`: the table for people, and the mean correction by sighting number.
#[must_use]
pub fn table_markdown(results: &KalmanResults, rows: &[TableRow]) -> String {
    let plan = &results.plan;
    let worlds: Vec<String> = plan.worlds.iter().map(WorldChoice::label).collect();
    let mut text = format!(
        "# The paper's experiment (section 4): Kalman gain settings\n\n\
         Worlds {}, seeds 1..={}, {:.0} simulated minutes per run, explore mission. \
         Each cell: mean ± the half-width of its 95 % confidence interval (Student's t) over \
         the runs. Pose error: the estimate's \
         distance from the truth, sampled every second; wall precision and recall: the \
         evidence grid against the true walls (10 cm tolerance); corrections: per run.\n",
        worlds.join(", "),
        plan.seeds,
        plan.duration.as_secs_f64() / 60.0
    );
    let mut current_group = None;
    for row in rows {
        let group = (row.condition, row.world.clone());
        if current_group.as_ref() != Some(&group) {
            current_group = Some(group);
            let condition = &plan.conditions[row.condition].name;
            let title = if row.world == "all" {
                format!("All worlds, {condition}")
            } else {
                format!("World `{}`, {condition}", row.world)
            };
            let _ = write!(
                text,
                "\n## {title}\n\n\
                 | setting | `--localize` | paper | runs | pose rms (m) | pose max (m) | heading rms (rad) | wall precision | wall recall | corrections |\n\
                 |---|---|---|---|---|---|---|---|---|---|\n"
            );
        }
        let setting = &plan.settings[row.setting];
        let _ = writeln!(
            text,
            "| {} | `{}` | {} | {} | {} | {} | {} | {} | {} | {} |",
            setting.label,
            setting.name(),
            setting
                .paper_figure
                .map_or("–".to_owned(), |figure| format!("Fig. {figure}")),
            row.runs,
            row.pose_rms_m.markdown(3),
            row.pose_max_m.markdown(3),
            row.heading_rms_rad.markdown(3),
            row.wall_precision.markdown(3),
            row.wall_recall.markdown(3),
            row.corrections.markdown(0),
        );
    }
    text.push_str(
        "\n## Correction size by sighting number (Figure 29)\n\n\
         Mean position correction in millimetres (count) by how many times the ring had \
         corrected the estimate before, over the runs of the first condition.\n\n| setting |",
    );
    for (_, _, name) in SIGHTING_BUCKETS {
        let _ = write!(text, " {name} |");
    }
    text.push_str("\n|---|");
    text.push_str(&"---|".repeat(SIGHTING_BUCKETS.len()));
    text.push('\n');
    for (index, setting) in plan.settings.iter().enumerate() {
        if !setting.localize.corrects() || setting.sweep_only {
            continue;
        }
        let _ = write!(text, "| `{}` |", setting.name());
        for (low, high, _) in SIGHTING_BUCKETS {
            let sizes: Vec<f64> = corrections_of(results, index)
                .filter(|event| (low..=high).contains(&event.ring_use))
                .map(|event| event.size().0 * 1000.0)
                .collect();
            if sizes.is_empty() {
                text.push_str(" – |");
            } else {
                let mean = sizes.iter().sum::<f64>() / sizes.len() as f64;
                let _ = write!(text, " {mean:.0} ({}) |", sizes.len());
            }
        }
        text.push('\n');
    }
    text
}

fn corrections_of(
    results: &KalmanResults,
    setting: usize,
) -> impl Iterator<Item = &CorrectionEvent> {
    results
        .runs
        .iter()
        .filter(move |run| run.setting == setting && run.condition == 0)
        .flat_map(|run| run.corrections.iter())
}

fn setting_index(results: &KalmanResults, localize: Localize) -> Option<usize> {
    results
        .plan
        .settings
        .iter()
        .position(|setting| setting.localize == localize)
}

/// Writes the tables and the figures into `dir`.
///
/// # Errors
/// The first file that could not be written.
pub fn write_kalman(dir: &Path, results: &KalmanResults) -> Result<(), ExperimentError> {
    fs::create_dir_all(dir).map_err(|error| write_failed(dir, error))?;
    let rows = table_rows(results);
    for (name, text) in [
        ("table.csv", table_csv(results, &rows)),
        ("table.md", table_markdown(results, &rows)),
        ("runs.csv", runs_csv(results)),
        (
            "findings.md",
            crate::experiment_findings::findings_markdown(results),
        ),
    ] {
        let path = dir.join(name);
        fs::write(&path, text).map_err(|error| write_failed(&path, error))?;
    }
    // The figures are the paper's, of the first condition's runs of its settings.
    let shown = KalmanResults {
        runs: results
            .runs
            .iter()
            .filter(|run| run.condition == 0 && !results.plan.settings[run.setting].sweep_only)
            .cloned()
            .collect(),
        ..results.clone()
    };
    register_font()?;
    plot_odometry_error(&dir.join("fig11-odometry-error.png"), &shown)?;
    plot_pose_error(&dir.join("pose-error.png"), &shown)?;
    plot_correction_against_time(&dir.join("fig27-correction-vs-time.png"), &shown)?;
    plot_heading_total(&dir.join("fig28-heading-correction.png"), &shown)?;
    plot_correction_per_sighting(&dir.join("fig29-correction-per-sighting.png"), &shown)?;
    write_maps(dir, &shown)
}

// ------------------------------------------------------------------------------------
// Figures

const FONT: &str = "sans-serif";
const FIGURE_SIZE: (u32, u32) = (1000, 600);

fn register_font() -> Result<(), ExperimentError> {
    static REGISTERED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular()).is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err(ExperimentError::Font)
    }
}

type DrawResult = Result<(), Box<dyn std::error::Error>>;

/// Draws on a white canvas of `size` and saves it as PNG at `path`.
fn draw_png(
    path: &Path,
    size: (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> DrawResult,
) -> Result<(), ExperimentError> {
    let mut pixels = vec![255_u8; size.0 as usize * size.1 as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut pixels, size).into_drawing_area();
        root.fill(&WHITE)
            .map_err(|error| write_failed(path, error))?;
        draw(&root).map_err(|error| write_failed(path, error))?;
        root.present().map_err(|error| write_failed(path, error))?;
    }
    let picture = image::RgbImage::from_raw(size.0, size.1, pixels)
        .ok_or_else(|| write_failed(path, "the canvas has the wrong size"))?;
    picture
        .save_with_format(path, image::ImageFormat::Png)
        .map_err(|error| write_failed(path, error))
}

fn colour(index: usize) -> RGBColor {
    // Ten well-separated hues (one per setting), then plotters' palette.
    const DISTINCT: [RGBColor; 10] = [
        RGBColor(31, 119, 180),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
        RGBColor(227, 119, 194),
        RGBColor(127, 127, 127),
        RGBColor(188, 189, 34),
        RGBColor(23, 190, 207),
    ];
    DISTINCT.get(index).copied().unwrap_or_else(|| {
        let RGBAColor(red, green, blue, _) = Palette99::pick(index).to_rgba();
        RGBColor(red, green, blue)
    })
}

/// The grid and the axis titles, in every figure's style.
fn draw_mesh<X, Y>(
    chart: &mut ChartContext<'_, BitMapBackend<'_>, Cartesian2d<X, Y>>,
    x_desc: &str,
    y_desc: &str,
) -> DrawResult
where
    X: Ranged + ValueFormatter<X::ValueType>,
    Y: Ranged + ValueFormatter<Y::ValueType>,
{
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        .label_style((FONT, 14))
        .draw()?;
    Ok(())
}

/// The series' legend at `position`, in every figure's style.
fn draw_legend<'a, X, Y>(
    chart: &mut ChartContext<'a, BitMapBackend<'a>, Cartesian2d<X, Y>>,
    position: SeriesLabelPosition,
) -> DrawResult
where
    X: Ranged,
    Y: Ranged,
{
    chart
        .configure_series_labels()
        .position(position)
        .label_font((FONT, 14))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()?;
    Ok(())
}

/// The top of an axis: a little above the largest value, never zero.
fn axis_top(values: impl Iterator<Item = f64>) -> f64 {
    let largest = values.filter(|value| value.is_finite()).fold(0.0, f64::max);
    if largest > 0.0 { largest * 1.08 } else { 1.0 }
}

/// Figure 11: the odometry error over time without localization, per world and seed.
fn plot_odometry_error(path: &Path, results: &KalmanResults) -> Result<(), ExperimentError> {
    let off_runs: Vec<&RunRecord> = results
        .runs
        .iter()
        .filter(|run| results.plan.settings[run.setting].localize == Localize::Off)
        .collect();
    let minutes = results.plan.duration.as_secs_f64() / 60.0;
    let top_m = axis_top(
        off_runs
            .iter()
            .flat_map(|run| run.errors.iter().map(|e| e.position_m)),
    );
    let top_deg = axis_top(
        off_runs
            .iter()
            .flat_map(|run| run.errors.iter().map(|e| e.heading_rad.to_degrees().abs())),
    );
    draw_png(path, (FIGURE_SIZE.0, 800), |root| {
        let (upper, lower) = root.split_vertically(400);
        let mut chart = ChartBuilder::on(&upper)
            .caption(
                "Figure 11: odometry error without localization (K = 0)",
                (FONT, 22),
            )
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..minutes, 0.0..top_m)?;
        draw_mesh(&mut chart, "simulated minutes", "position error (m)")?;
        for (index, run) in off_runs.iter().enumerate() {
            let style = ShapeStyle::from(&colour(index)).stroke_width(2);
            chart
                .draw_series(LineSeries::new(
                    run.errors
                        .iter()
                        .map(|e| (e.sim_seconds / 60.0, e.position_m)),
                    style,
                ))?
                .label(format!("{} seed {}", run.world, run.seed))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
        }
        draw_legend(&mut chart, SeriesLabelPosition::UpperLeft)?;
        let mut chart = ChartBuilder::on(&lower)
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..minutes, -top_deg..top_deg)?;
        draw_mesh(&mut chart, "simulated minutes", "heading error (degrees)")?;
        for (index, run) in off_runs.iter().enumerate() {
            chart.draw_series(LineSeries::new(
                run.errors
                    .iter()
                    .map(|e| (e.sim_seconds / 60.0, e.heading_rad.to_degrees())),
                ShapeStyle::from(&colour(index)).stroke_width(2),
            ))?;
        }
        Ok(())
    })
}

/// The mean position error over time of each setting, one panel per world.
fn plot_pose_error(path: &Path, results: &KalmanResults) -> Result<(), ExperimentError> {
    let minutes = results.plan.duration.as_secs_f64() / 60.0;
    let worlds: Vec<String> = results.plan.worlds.iter().map(WorldChoice::label).collect();
    let mut panels = Vec::new();
    for world in &worlds {
        let mut curves = Vec::new();
        for (index, setting) in results.plan.settings.iter().enumerate() {
            let runs: Vec<&RunRecord> = results
                .runs
                .iter()
                .filter(|run| run.setting == index && &run.world == world)
                .collect();
            if runs.is_empty() {
                continue;
            }
            let length = runs.iter().map(|run| run.errors.len()).min().unwrap_or(0);
            let curve: Vec<(f64, f64)> = (0..length)
                .map(|sample| {
                    let mean = runs
                        .iter()
                        .map(|run| run.errors[sample].position_m)
                        .sum::<f64>()
                        / runs.len() as f64;
                    (runs[0].errors[sample].sim_seconds / 60.0, mean)
                })
                .collect();
            curves.push((setting.name(), curve));
        }
        let top = axis_top(
            curves
                .iter()
                .flat_map(|(_, curve)| curve.iter().map(|p| p.1)),
        );
        panels.push((world.clone(), top, curves));
    }
    let panel_height = 500;
    let height = panel_height * panels.len().max(1) as u32;
    draw_png(path, (FIGURE_SIZE.0, height), |root| {
        let areas = root.split_evenly((panels.len().max(1), 1));
        for (area, (world, top, curves)) in areas.iter().zip(&panels) {
            let mut chart = ChartBuilder::on(area)
                .caption(
                    format!(
                        "Mean position error over time per setting, {world} ({} seeds)",
                        results.plan.seeds
                    ),
                    (FONT, 22),
                )
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(60)
                .build_cartesian_2d(0.0..minutes, 0.0..*top)?;
            draw_mesh(&mut chart, "simulated minutes", "position error (m)")?;
            for (index, (name, curve)) in curves.iter().enumerate() {
                let style = ShapeStyle::from(&colour(index)).stroke_width(2);
                chart
                    .draw_series(LineSeries::new(curve.iter().copied(), style))?
                    .label(name.clone())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
            }
            draw_legend(&mut chart, SeriesLabelPosition::UpperLeft)?;
        }
        Ok(())
    })
}

/// Pearson's correlation of two series (NaN for fewer than two points or no spread).
fn correlation(points: &[(f64, f64)]) -> f64 {
    let count = points.len() as f64;
    if points.len() < 2 {
        return f64::NAN;
    }
    let mean_x = points.iter().map(|p| p.0).sum::<f64>() / count;
    let mean_y = points.iter().map(|p| p.1).sum::<f64>() / count;
    let covariance: f64 = points.iter().map(|p| (p.0 - mean_x) * (p.1 - mean_y)).sum();
    let spread_x: f64 = points.iter().map(|p| (p.0 - mean_x).powi(2)).sum();
    let spread_y: f64 = points.iter().map(|p| (p.1 - mean_y).powi(2)).sum();
    covariance / (spread_x * spread_y).sqrt()
}

/// Figure 27: the correction's size against the time since the previous correction.
fn plot_correction_against_time(
    path: &Path,
    results: &KalmanResults,
) -> Result<(), ExperimentError> {
    let points: Vec<(f64, f64)> = setting_index(results, FIGURE_SETTING)
        .map(|index| {
            corrections_of(results, index)
                .filter_map(|event| {
                    event
                        .since_last_correction
                        .map(|since| (since.as_secs_f64(), event.size().0 * 1000.0))
                })
                .collect()
        })
        .unwrap_or_default();
    let right = axis_top(points.iter().map(|p| p.0)).max(2.0);
    let top = axis_top(points.iter().map(|p| p.1));
    let r = correlation(&points);
    draw_png(path, FIGURE_SIZE, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(
                format!(
                    "Figure 27: correction against time since the last ({FIGURE_SETTING}, {} corrections, r = {r:.2})",
                    points.len()
                ),
                (FONT, 20),
            )
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d((0.5..right).log_scale(), 0.0..top)?;
        draw_mesh(
            &mut chart,
            "seconds since the previous correction (log scale)",
            "position correction (mm)",
        )?;
        chart.draw_series(
            points
                .iter()
                .map(|&(x, y)| Circle::new((x.max(0.5), y), 3, colour(0).mix(0.6).filled())),
        )?;
        Ok(())
    })
}

/// Figure 28: the running total of the heading correction over one run, with the first
/// correction by each ring marked.
fn plot_heading_total(path: &Path, results: &KalmanResults) -> Result<(), ExperimentError> {
    let run = setting_index(results, FIGURE_SETTING).and_then(|index| {
        results
            .runs
            .iter()
            .find(|run| run.setting == index && run.world == results.map_world && run.seed == 1)
    });
    let mut total_deg = 0.0;
    let mut curve = vec![(0.0, 0.0)];
    let mut firsts = Vec::new();
    for event in run
        .map(|run| run.corrections.as_slice())
        .unwrap_or_default()
    {
        total_deg += event.size().1.to_degrees();
        let minute = event.stamp.as_secs_f64() / 60.0;
        curve.push((minute, total_deg));
        if event.ring_use == 0 {
            firsts.push((minute, total_deg, event.ring));
        }
    }
    let minutes = results.plan.duration.as_secs_f64() / 60.0;
    curve.push((minutes, total_deg));
    let extent = axis_top(curve.iter().map(|p| p.1.abs())).max(0.5);
    let title = run.map_or_else(
        || "Figure 28: no run of the falling gain".to_owned(),
        |run| {
            format!(
                "Figure 28: running total of heading correction ({FIGURE_SETTING}, {} seed {})",
                run.world, run.seed
            )
        },
    );
    draw_png(path, FIGURE_SIZE, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FONT, 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..minutes, -extent..extent)?;
        draw_mesh(
            &mut chart,
            "simulated minutes",
            "total heading correction (degrees)",
        )?;
        // A step curve: the total changes only at a correction.
        let mut steps = Vec::with_capacity(curve.len() * 2);
        for pair in curve.windows(2) {
            steps.push(pair[0]);
            steps.push((pair[1].0, pair[0].1));
        }
        steps.extend(curve.last());
        chart.draw_series(LineSeries::new(
            steps,
            ShapeStyle::from(&colour(0)).stroke_width(2),
        ))?;
        for &(minute, total, ring) in &firsts {
            chart.draw_series(std::iter::once(Circle::new(
                (minute, total),
                5,
                RED.filled(),
            )))?;
            chart.draw_series(std::iter::once(Text::new(
                format!("ring {ring}"),
                (minute, total + extent * 0.05),
                (FONT, 14),
            )))?;
        }
        Ok(())
    })
}

/// Figure 29: the correction's size by sighting number (how many corrections the ring
/// had given before, plus one): every correction of the figure setting as a dot, and the
/// mean per sighting number of several settings as lines.
fn plot_correction_per_sighting(
    path: &Path,
    results: &KalmanResults,
) -> Result<(), ExperimentError> {
    let dots: Vec<(u32, f64)> = setting_index(results, FIGURE_SETTING)
        .map(|index| {
            corrections_of(results, index)
                .map(|event| (event.ring_use + 1, event.size().0 * 1000.0))
                .collect()
        })
        .unwrap_or_default();
    let mut lines = Vec::new();
    for localize in FIGURE_29_LINES {
        let Some(index) = setting_index(results, localize) else {
            continue;
        };
        let mut sums: Vec<(f64, usize)> = Vec::new();
        for event in corrections_of(results, index) {
            let slot = event.ring_use as usize;
            if sums.len() <= slot {
                sums.resize(slot + 1, (0.0, 0));
            }
            sums[slot].0 += event.size().0 * 1000.0;
            sums[slot].1 += 1;
        }
        // Only sighting numbers seen often enough for a mean to say something.
        let means: Vec<(u32, f64)> = sums
            .iter()
            .enumerate()
            .take_while(|(_, (_, count))| *count >= 3)
            .map(|(slot, (sum, count))| (slot as u32 + 1, sum / *count as f64))
            .collect();
        lines.push((localize.to_string(), means));
    }
    let right = lines
        .iter()
        .flat_map(|(_, means)| means.iter().map(|p| p.0))
        .max()
        .unwrap_or(1)
        .clamp(2, FIGURE_29_SIGHTINGS);
    let visible = || dots.iter().filter(|dot| dot.0 <= right);
    let top = axis_top(
        visible().map(|dot| dot.1).chain(
            lines
                .iter()
                .flat_map(|(_, means)| means.iter().filter(|p| p.0 <= right).map(|p| p.1)),
        ),
    );
    draw_png(path, FIGURE_SIZE, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(
                format!(
                    "Figure 29: correction by sighting of a ring, first {right} (dots: {FIGURE_SETTING})"
                ),
                (FONT, 20),
            )
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0.5..f64::from(right) + 0.5, 0.0..top)?;
        draw_mesh(
            &mut chart,
            "sighting number (corrections by the same ring so far + 1)",
            "position correction (mm)",
        )?;
        chart
            .draw_series(visible().map(|&(x, y)| {
                Circle::new((f64::from(x), y), 2, RGBColor(150, 150, 150).filled())
            }))?;
        for (index, (name, means)) in lines.iter().enumerate() {
            let style = ShapeStyle::from(&colour(index)).stroke_width(3);
            chart
                .draw_series(LineSeries::new(
                    means
                        .iter()
                        .filter(|mean| mean.0 <= right)
                        .map(|&(x, y)| (f64::from(x), y)),
                    style,
                ))?
                .label(format!("mean, {name}"))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
        }
        draw_legend(&mut chart, SeriesLabelPosition::UpperRight)?;
        Ok(())
    })
}

/// Figures 19–26: each setting's map as the grid's own PNG in `maps/`, and all of them
/// side by side, captioned, in `maps.png`.
fn write_maps(dir: &Path, results: &KalmanResults) -> Result<(), ExperimentError> {
    let maps_dir = dir.join("maps");
    fs::create_dir_all(&maps_dir).map_err(|error| write_failed(&maps_dir, error))?;
    let mut tiles = Vec::new();
    for (index, grid) in &results.maps {
        let setting = &results.plan.settings[*index];
        let name = match setting.paper_figure {
            Some(figure) => format!("fig{figure}-{}.png", setting.slug()),
            None => format!("ours-{}.png", setting.slug()),
        };
        let path = maps_dir.join(name);
        grid.write_png(&path)
            .map_err(|error| write_failed(&path, error))?;
        tiles.push((setting, grid.to_image()));
    }
    let Some(bounds) = observed_bounds(tiles.iter().map(|(_, tile)| tile)) else {
        return Ok(());
    };
    // The side by side view shows only what some setting observed, with a margin.
    let tiles: Vec<(&Setting, image::RgbImage)> = tiles
        .iter()
        .map(|(setting, tile)| {
            let (left, top, width, height) = bounds;
            let cropped = image::imageops::crop_imm(tile, left, top, width, height).to_image();
            (*setting, image::DynamicImage::ImageLuma8(cropped).to_rgb8())
        })
        .collect();
    const COLUMNS: u32 = 5;
    const CAPTION_PX: u32 = 30;
    let tile_width = tiles
        .iter()
        .map(|(_, tile)| tile.width())
        .max()
        .unwrap_or(1);
    let tile_height = tiles
        .iter()
        .map(|(_, tile)| tile.height())
        .max()
        .unwrap_or(1);
    // Scale small grids up so that captions fit and walls show.
    let scale = (400 / tile_width.max(1)).clamp(1, 4);
    let (cell_width, cell_height) = (
        tile_width * scale + 10,
        tile_height * scale + CAPTION_PX + 10,
    );
    let rows = (tiles.len() as u32).div_ceil(COLUMNS);
    let size = (
        cell_width * COLUMNS.min(tiles.len() as u32),
        cell_height * rows + 40,
    );
    let path = dir.join("maps.png");
    draw_png(&path, size, |root| {
        root.draw(&Text::new(
            format!(
                "Figures 19–26: the map of each setting ({} seed 1, {:.0} minutes; black = free, white = occupied, grey = unknown)",
                results.map_world,
                results.plan.duration.as_secs_f64() / 60.0
            ),
            (10, 10),
            (FONT, 18),
        ))?;
        for (slot, (setting, tile)) in tiles.iter().enumerate() {
            let column = slot as u32 % COLUMNS;
            let row = slot as u32 / COLUMNS;
            let left = (column * cell_width + 5) as i32;
            let top = (row * cell_height + 40) as i32;
            let figure = setting
                .paper_figure
                .map_or_else(|| "ours".to_owned(), |figure| format!("Fig. {figure}"));
            root.draw(&Text::new(
                format!("{figure}: {}", setting.name()),
                (left, top + 4),
                (FONT, 16),
            ))?;
            let image_top = top + CAPTION_PX as i32;
            for (x, y, pixel) in tile.enumerate_pixels() {
                let [red, green, blue] = pixel.0;
                for dy in 0..scale {
                    for dx in 0..scale {
                        root.draw_pixel(
                            (
                                left + (x * scale + dx) as i32,
                                image_top + (y * scale + dy) as i32,
                            ),
                            &RGBColor(red, green, blue),
                        )?;
                    }
                }
            }
        }
        Ok(())
    })
}

/// The box (left, top, width, height) around every pixel that is not unknown (128) in
/// any of `tiles`, grown by a margin and kept inside the smallest tile; `None` if there
/// are no tiles.
fn observed_bounds<'a>(
    tiles: impl Iterator<Item = &'a image::GrayImage>,
) -> Option<(u32, u32, u32, u32)> {
    const MARGIN_PX: u32 = 10;
    let mut limits: Option<(u32, u32)> = None;
    let mut found: Option<(u32, u32, u32, u32)> = None;
    for tile in tiles {
        let (width, height) = tile.dimensions();
        limits = Some(limits.map_or((width, height), |(w, h)| (w.min(width), h.min(height))));
        for (x, y, pixel) in tile.enumerate_pixels() {
            if pixel.0[0] != 128 {
                found = Some(found.map_or((x, y, x, y), |(x0, y0, x1, y1)| {
                    (x0.min(x), y0.min(y), x1.max(x), y1.max(y))
                }));
            }
        }
    }
    let (width, height) = limits.filter(|&(width, height)| width > 0 && height > 0)?;
    let (x0, y0, x1, y1) = found.unwrap_or((0, 0, width - 1, height - 1));
    let left = x0.saturating_sub(MARGIN_PX);
    let top = y0.saturating_sub(MARGIN_PX);
    let right = (x1 + MARGIN_PX).min(width - 1);
    let bottom = (y1 + MARGIN_PX).min(height - 1);
    Some((left, top, right - left + 1, bottom - top + 1))
}

// ------------------------------------------------------------------------------------
// The command

/// `mage experiment ...`: returns the exit code and the error on failure.
///
/// # Errors
/// Bad input (code 2) or a failed run or write (code 1).
pub fn main(args: &ExperimentArgs) -> Result<(), (u8, anyhow::Error)> {
    match &args.experiment {
        Experiment::Kalman(kalman) => kalman_main(kalman),
        Experiment::Maps(maps) => crate::experiment_maps::main(maps),
    }
}

fn kalman_main(args: &KalmanArgs) -> Result<(), (u8, anyhow::Error)> {
    let fail = |error: ExperimentError| {
        let code = if error.is_bad_input() { 2 } else { 1 };
        (code, anyhow::anyhow!("{error}"))
    };
    let settings = if args.sweep {
        sweep_settings()
    } else {
        kalman_settings()
    };
    let (conditions, cells) = conditions_for(args.sources, &settings);
    let jobs = args.jobs.map_or_else(
        || std::thread::available_parallelism().map_or(1, std::num::NonZero::get),
        |jobs| usize::try_from(jobs).unwrap_or(1),
    );
    let plan = KalmanPlan {
        worlds: args.worlds.0.clone(),
        seeds: args.seeds,
        duration: Duration::from_secs_f64(args.minutes * 60.0),
        settings,
        conditions,
        cells,
        jobs,
    };
    if let Some(readme) = &args.readme {
        // Found wanting before the runs, not after them.
        crate::experiment_findings::check_readme(readme).map_err(|error| (2, error))?;
    }
    let out = match &args.out {
        Some(dir) => dir.clone(),
        None => default_out_dir("experiment"),
    };
    let results = run_kalman(&plan, true).map_err(fail)?;
    write_kalman(&out, &results).map_err(fail)?;
    if let Some(readme) = &args.readme {
        crate::experiment_findings::write_readme(readme, &results).map_err(|error| (1, error))?;
        println!("  findings written into {}", readme.display());
    }
    let rows = table_rows(&results);
    println!(
        "mage experiment kalman: {} runs ({} world(s) × {} seed(s) × {} condition/setting pairs, {:.0} simulated minutes each)",
        results.runs.len(),
        plan.worlds.len(),
        plan.seeds,
        plan.cells.len(),
        args.minutes
    );
    let first_group = rows.first().map(|row| row.world.clone());
    for row in rows
        .iter()
        .filter(|row| Some(&row.world) == first_group.as_ref())
    {
        println!(
            "  {:22} pose rms {:.3} m (max {:.3}), heading rms {:.3} rad, walls {:.2}/{:.2}, {:.0} corrections",
            plan.settings[row.setting].name(),
            row.pose_rms_m.mean,
            row.pose_max_m.mean,
            row.heading_rms_rad.mean,
            row.wall_precision.mean,
            row.wall_recall.mean,
            row.corrections.mean
        );
    }
    println!("  tables and figures in {}", out.display());
    Ok(())
}

/// `runs/experiment-<UTC time>`.
/// `runs/<prefix>-<UTC time>`.
pub(crate) fn default_out_dir(prefix: &str) -> PathBuf {
    let stamped = crate::output::timestamped_run_dir(Path::new("runs"), crate::unix_seconds_now());
    let stem = stamped
        .file_name()
        .map(|name| name.to_string_lossy().into_owned())
        .unwrap_or_default();
    Path::new("runs").join(format!("{prefix}-{stem}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn settings_are_the_papers_then_ours_and_print_as_localize_flags() {
        let settings = kalman_settings();
        let names: Vec<String> = settings.iter().map(Setting::name).collect();
        assert_eq!(
            names,
            [
                "off",
                "const:0.3,0.1",
                "const:0.3,0.3",
                "const:0.5,0.3",
                "const:0.5,0.5",
                "distance:0.3..0.7",
                "distance:0.4..0.1",
                "peraxis",
                "growing",
                "ekf"
            ]
        );
        for setting in &settings {
            assert_eq!(Localize::parse(&setting.name()), Ok(setting.localize));
        }
        assert_eq!(settings[5].slug(), "distance-0.3-0.7");
        assert!(setting_index_in(&settings, FIGURE_SETTING).is_some());
    }

    fn setting_index_in(settings: &[Setting], localize: Localize) -> Option<usize> {
        settings.iter().position(|s| s.localize == localize)
    }

    #[test]
    fn spread_and_correlation() {
        let spread = Spread::of(&[1.0, 3.0]);
        assert_eq!(spread.mean, 2.0);
        assert!((spread.sd - 2.0_f64.sqrt()).abs() < 1e-12, "the sample sd");
        // t(1) = 12.706: sd / √2 · 12.706.
        assert!((spread.ci95 - 12.706).abs() < 1e-3, "{spread:?}");
        assert!(Spread::of(&[]).mean.is_nan());
        assert_eq!(Spread::of(&[]).markdown(2), "–");
        assert!((correlation(&[(0.0, 1.0), (1.0, 3.0), (2.0, 5.0)]) - 1.0).abs() < 1e-12);
        assert!((correlation(&[(0.0, 5.0), (1.0, 3.0), (2.0, 1.0)]) + 1.0).abs() < 1e-12);
    }

    #[test]
    fn world_lists_and_minutes_are_checked() {
        assert_eq!(
            parse_worlds("hicks, lab").unwrap(),
            WorldList(vec![
                WorldChoice::Builtin("hicks".into()),
                WorldChoice::Builtin("lab".into())
            ])
        );
        assert!(parse_worlds("hicks,,lab").is_err());
        assert!(parse_positive_minutes("0").is_err());
        assert!(parse_positive_minutes("-1").is_err());
        assert!(parse_positive_minutes("nan").is_err());
        assert_eq!(parse_positive_minutes("2.5"), Ok(2.5));
    }
}
