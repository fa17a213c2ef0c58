//! `mage bench`: the figures of the hot paths, measured on this machine, in release builds.
//! Benchmarks report numbers; no test asserts on them.

use crate::sim_run::{SimRunOptions, WorldChoice, run_sim};
use mage_sim::World;
use rand::{Rng, SeedableRng};
use std::collections::BTreeMap;
use std::time::Duration;

/// Named figures, printed as one JSON object by `mage bench --json`.
pub type Figures = BTreeMap<String, f64>;

/// Ray casts per second in `hicks`: random origins in free space, random headings, the
/// sonar's 5 m maximum range.
///
/// # Errors
/// The built-in world failed to load (a bug, reported rather than panicked on).
pub fn rays_per_second(rays: usize) -> Result<f64, mage_sim::WorldError> {
    let world = World::builtin("hicks")?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let origin = world.origin();
    let width_m = world.width_cells() as f64 * world.resolution_m();
    let height_m = world.height_cells() as f64 * world.resolution_m();
    let mut origins = Vec::with_capacity(rays);
    while origins.len() < rays {
        let x_m = origin.x_m + rng.random::<f64>() * width_m;
        let y_m = origin.y_m + rng.random::<f64>() * height_m;
        if !world.is_occupied_at(x_m, y_m) {
            origins.push((x_m, y_m, rng.random::<f64>() * std::f64::consts::TAU));
        }
    }
    #[allow(clippy::disallowed_methods, reason = "a benchmark measures wall time")]
    let started = std::time::Instant::now();
    let mut hits = 0usize;
    for &(x_m, y_m, angle_rad) in &origins {
        if world.cast_ray(x_m, y_m, angle_rad, 5.0).is_some() {
            hits += 1;
        }
    }
    let seconds = started.elapsed().as_secs_f64();
    std::hint::black_box(hits);
    Ok(rays as f64 / seconds)
}

/// The bare loop's real-time factor: simulator, reactive layer, wander and boredom, with
/// the map, path and landmark schemas off; ten simulated minutes in `hicks`, best of
/// `repeats` runs.
///
/// # Errors
/// The run failed.
pub fn sim_real_time_factor(repeats: usize) -> Result<f64, crate::RunError> {
    real_time_factor(
        repeats,
        Some("map=0,path=0,lm=0,droplm=0"),
        crate::Localize::default(),
    )
}

/// The full stack's real-time factor: the simulated base and camera, the mapping,
/// path-laying and landmark schemas, localization with the paper's gains, the planner;
/// ten simulated minutes in `hicks`, best of `repeats` runs.
///
/// # Errors
/// The run failed.
pub fn stack_real_time_factor(repeats: usize) -> Result<f64, crate::RunError> {
    real_time_factor(repeats, None, crate::Localize::default())
}

/// As [`stack_real_time_factor`], localizing with `slam` (the rings in the filter).
///
/// # Errors
/// The run failed.
pub fn stack_slam_real_time_factor(repeats: usize) -> Result<f64, crate::RunError> {
    real_time_factor(repeats, None, crate::Localize::Slam)
}

/// `robots` robots in one world (`--robots`), `minutes` simulated minutes, best of
/// `repeats`: the simulator and the reactive layer only (`bare`: wander and boredom, as
/// [`sim_real_time_factor`]) or every layer.
///
/// # Errors
/// The run failed.
pub fn fleet_real_time_factor(
    world: &str,
    robots: usize,
    minutes: u64,
    bare: bool,
    repeats: usize,
) -> Result<f64, crate::RunError> {
    let mut best: f64 = 0.0;
    for repeat in 0..repeats.max(1) {
        let mut options = SimRunOptions::new(WorldChoice::Builtin(world.into()));
        options.duration = Duration::from_secs(minutes * 60);
        options.seed = 1 + repeat as u64;
        options.robots = robots;
        if bare {
            options.periods = Some("map=0,path=0,lm=0,droplm=0".to_owned());
        }
        best = best.max(run_sim(&options)?.summary.real_time_factor);
    }
    Ok(best)
}

/// The whole stack over sixty simulated minutes on the built-in `offices` floor (80 m
/// long, started at its west end), against the same stack's first ten minutes there: the
/// sixty-minute real-time factor, the ratio of the two, and the topological map's node
/// count at the end.
///
/// # Errors
/// A run failed.
pub fn stack_long_run() -> Result<(f64, f64, f64), crate::RunError> {
    let run = |minutes: u64| {
        let mut options = SimRunOptions::new(WorldChoice::Builtin("offices".into()));
        options.duration = Duration::from_secs(minutes * 60);
        run_sim(&options).map(|result| result.summary)
    };
    let ten = run(10)?;
    let sixty = run(60)?;
    let nodes = sixty.topo.map_or(0.0, |topo| topo.nodes as f64);
    Ok((
        sixty.real_time_factor,
        sixty.real_time_factor / ten.real_time_factor,
        nodes,
    ))
}

fn real_time_factor(
    repeats: usize,
    periods: Option<&str>,
    localize: crate::Localize,
) -> Result<f64, crate::RunError> {
    let mut best: f64 = 0.0;
    for repeat in 0..repeats.max(1) {
        let mut options = SimRunOptions::new(WorldChoice::Builtin("hicks".into()));
        options.duration = Duration::from_secs(600);
        options.seed = 1 + repeat as u64;
        options.periods = periods.map(str::to_owned);
        options.localize = localize;
        best = best.max(run_sim(&options)?.summary.real_time_factor);
    }
    Ok(best)
}

/// A schema that does nothing, to measure the scheduler alone.
struct Idle(&'static str);

impl mage_schema::Schema for Idle {
    fn name(&self) -> &'static str {
        self.0
    }

    fn run(&mut self, context: &mut mage_schema::SchemaContext<'_>) {
        std::hint::black_box(context.now);
    }
}

/// The six schemas of the paper's table (section 3.6.3), as idle stand-ins.
const PAPER_TABLE: [&str; 6] = [
    mage_schema::names::PATH,
    mage_schema::names::WANDER,
    mage_schema::names::STALLED,
    mage_schema::names::MAP,
    mage_schema::names::LANDMARK,
    mage_schema::names::DROP_LANDMARK,
];

fn paper_table_schemas() -> Vec<Box<dyn mage_schema::Schema>> {
    PAPER_TABLE
        .into_iter()
        .map(|name| Box::new(Idle(name)) as Box<dyn mage_schema::Schema>)
        .collect()
}

/// Runs the scheduler over the paper's table for `duration` of its clock and returns its
/// report and the wall time it took.
fn run_paper_table(
    paused: bool,
    duration: Duration,
) -> anyhow::Result<(mage_schema::SchedulerReport, Duration)> {
    let config = SchedulerConfig {
        precise_wake: if paused {
            Duration::ZERO
        } else {
            crate::PRECISE_WAKE
        },
        ..SchedulerConfig::default()
    };
    use mage_robot::{RobotState, RunClock};
    use mage_schema::{GoalRequest, PeriodTable, Scheduler, SchedulerConfig, SchedulerLinks};
    use tokio::sync::watch;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .start_paused(paused)
        .build()?;
    runtime.block_on(async {
        let (_state_tx, state) = watch::channel(RobotState::default());
        let (_periods_tx, periods) =
            watch::channel(PeriodTable::paper_default().restricted_to(&PAPER_TABLE));
        let (_goals_tx, goals) = watch::channel(GoalRequest::default());
        let (bias, _bias_rx) = watch::channel(None);
        let links = SchedulerLinks {
            state,
            periods,
            goals,
            bias,
            clock: RunClock::start(),
        };
        let scheduler = Scheduler::new(paper_table_schemas(), config, links)?;
        let shutdown = tokio_util::sync::CancellationToken::new();
        #[allow(clippy::disallowed_methods, reason = "a benchmark measures wall time")]
        let started = std::time::Instant::now();
        let task = tokio::spawn(scheduler.run(shutdown.clone()));
        tokio::time::sleep(duration).await;
        shutdown.cancel();
        let report = task.await?;
        Ok((report, started.elapsed()))
    })
}

/// The scheduler's wall time per schema run under paused time: its own dispatch cost
/// (the idle schemas do nothing), over ten hours of the paper's table: the median of
/// five such runs.
///
/// # Errors
/// The runtime could not start.
pub fn schema_dispatch_overhead_us() -> anyhow::Result<f64> {
    let mut samples = Vec::with_capacity(DISPATCH_SAMPLES);
    for _ in 0..DISPATCH_SAMPLES {
        let (report, wall) = run_paper_table(true, Duration::from_secs(10 * 3600))?;
        let runs: u64 = report
            .stats
            .schemas
            .iter()
            .map(|stats| stats.run_count)
            .sum();
        samples.push(wall.as_secs_f64() * 1e6 / runs.max(1) as f64);
    }
    samples.sort_by(f64::total_cmp);
    Ok(samples[DISPATCH_SAMPLES / 2])
}

/// The dispatch figure is the median of this many ten-hour runs (each about a third of
/// a second), so that one run disturbed by the rest of the machine does not decide it.
const DISPATCH_SAMPLES: usize = 5;

/// The 99th percentile of lateness over all runs of the paper's six schemas at their
/// periods, in real time, with the other core kept busy by a spinning thread.
///
/// # Errors
/// The runtime or the load thread could not start.
pub fn schema_realtime_late_ms_p99(seconds: u64) -> anyhow::Result<f64> {
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let load = {
        let stop = std::sync::Arc::clone(&stop);
        std::thread::Builder::new()
            .name("bench-load".into())
            .spawn(move || {
                let mut counter = 0u64;
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    counter = std::hint::black_box(counter.wrapping_add(1));
                }
            })?
    };
    let result = run_paper_table(false, Duration::from_secs(seconds));
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    if load.join().is_err() {
        anyhow::bail!("the load thread panicked");
    }
    let (report, _) = result?;
    for schema in &report.stats.schemas {
        tracing::info!(
            schema = schema.name,
            runs = schema.run_count,
            late_p50_ms = schema.lateness_p50.as_secs_f64() * 1e3,
            late_p99_ms = schema.lateness_p99.as_secs_f64() * 1e3,
            late_max_ms = schema.lateness_max.as_secs_f64() * 1e3,
            "real-time lateness"
        );
    }
    Ok(report.stats.lateness_p99_all.as_secs_f64() * 1000.0)
}

/// Sonar readings the grid figures enter: whole rings of the Magellan Pro from poses
/// along a wandering path, ranges 0.3–3 m, as the map schema enters them.
fn sonar_rings(rings: usize) -> Vec<(mage_robot::Pose2D, f64)> {
    let profile = mage_robot::RobotProfile::magellan_pro();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let mut robot = mage_robot::Pose2D::new(0.0, 0.0, 0.0);
    let mut readings = Vec::with_capacity(rings * profile.sonar.len());
    for _ in 0..rings {
        robot = robot.compose(&mage_robot::Pose2D::new(
            0.1,
            0.0,
            rng.random_range(-0.2..0.2),
        ));
        if robot.x_m.abs() > 10.0 || robot.y_m.abs() > 10.0 {
            robot = mage_robot::Pose2D::new(0.0, 0.0, robot.theta_rad + 2.0);
        }
        for transducer in &profile.sonar {
            readings.push((
                robot.compose(&transducer.as_pose()),
                rng.random_range(0.3..3.0),
            ));
        }
    }
    readings
}

/// Cells updated per second by the sonar update, optimized and reference, on a default
/// (5 cm, 30 m) grid with the default beam model.
///
/// # Errors
/// The grid or a reading was refused (a bug).
pub fn grid_cell_updates_per_second() -> anyhow::Result<(f64, f64)> {
    use mage_grid::{BeamKind, EvidenceGrid, GridConfig};
    let readings = sonar_rings(2_000);
    let measure = |reference: bool, passes: usize| -> anyhow::Result<f64> {
        let mut grid = EvidenceGrid::new(&GridConfig::default(), &mage_robot::Pose2D::identity())?;
        #[allow(clippy::disallowed_methods, reason = "a benchmark measures wall time")]
        let started = std::time::Instant::now();
        let mut cells = 0usize;
        for _ in 0..passes {
            for (pose, range_m) in &readings {
                cells += if reference {
                    grid.enter_beam_reference(BeamKind::Sonar, pose, Some(*range_m))?
                } else {
                    grid.enter_beam(BeamKind::Sonar, pose, Some(*range_m))?
                };
            }
        }
        Ok(cells as f64 / started.elapsed().as_secs_f64())
    };
    Ok((measure(false, 10)?, measure(true, 1)?))
}

/// Corridor traces per second: robot-wide corridors of 0.5–8 m between random points
/// of a grid that has seen a few thousand sonar readings.
///
/// # Errors
/// The grid or a reading was refused (a bug).
pub fn grid_line_traces_per_second() -> anyhow::Result<f64> {
    use mage_grid::{BeamKind, EvidenceGrid, GridConfig};
    let mut grid = EvidenceGrid::new(&GridConfig::default(), &mage_robot::Pose2D::identity())?;
    for (pose, range_m) in sonar_rings(300) {
        grid.enter_beam(BeamKind::Sonar, &pose, Some(range_m))?;
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(12);
    let segments: Vec<((f64, f64), (f64, f64))> = (0..200_000)
        .map(|_| {
            let from = (rng.random_range(-10.0..10.0), rng.random_range(-10.0..10.0));
            let length = rng.random_range(0.5..8.0);
            let angle = rng.random_range(0.0..std::f64::consts::TAU);
            (
                from,
                (
                    from.0 + length * f64::cos(angle),
                    from.1 + length * f64::sin(angle),
                ),
            )
        })
        .collect();
    #[allow(clippy::disallowed_methods, reason = "a benchmark measures wall time")]
    let started = std::time::Instant::now();
    let clear = segments
        .iter()
        .filter(|(from, to)| grid.is_clear_corridor(*from, *to, 0.5))
        .count();
    std::hint::black_box(clear);
    Ok(segments.len() as f64 / started.elapsed().as_secs_f64())
}

/// What a square metre of the map costs after ten simulated minutes in `hicks`: the
/// grid's cell bytes (whole tiles) over the area of the cells that received evidence.
///
/// # Errors
/// The run failed, or its map schema never ran (a bug).
pub fn grid_bytes_per_m2_seen() -> anyhow::Result<f64> {
    let mut options = SimRunOptions::new(WorldChoice::Builtin("hicks".into()));
    options.duration = Duration::from_secs(600);
    let summary = run_sim(&options)?.summary;
    let grid = summary
        .grid
        .ok_or_else(|| anyhow::anyhow!("the run kept no evidence grid"))?;
    Ok(grid.bytes_per_m2_seen)
}

/// The figures of `mage bench`, every group or only the group `only` names (`sim`,
/// `schema`, `grid`, `rflex`, ...: the part of a figure's name before the dot). The
/// schema group's two figures can also be asked for one at a time by their full name
/// (`schema.dispatch_overhead_us`), since the second takes a minute of real time.
///
/// # Errors
/// A benchmark could not run.
pub fn all_figures(only: Option<&str>) -> anyhow::Result<Figures> {
    let wanted = |group: &str| {
        only.is_none_or(|only| {
            only == group || only.split_once('.').is_some_and(|(g, _)| g == group)
        })
    };
    let figure = |name: &str| only.is_none_or(|only| !only.contains('.') || only == name);
    let mut figures = Figures::new();
    if wanted("sim") {
        figures.insert("sim.rays_per_s".into(), rays_per_second(2_000_000)?);
        figures.insert("sim.real_time_factor".into(), sim_real_time_factor(3)?);
        figures.insert(
            "sim.robots10_real_time_factor".into(),
            fleet_real_time_factor("hicks", 10, 10, true, 2)?,
        );
        // A hundred robots need the room of the 80 m `offices` floor.
        figures.insert(
            "sim.robots100_real_time_factor".into(),
            fleet_real_time_factor("offices", 100, 2, true, 1)?,
        );
    }
    if wanted("schema") {
        if figure("schema.dispatch_overhead_us") {
            figures.insert(
                "schema.dispatch_overhead_us".into(),
                schema_dispatch_overhead_us()?,
            );
        }
        if figure("schema.realtime_late_ms_p99") {
            figures.insert(
                "schema.realtime_late_ms_p99".into(),
                schema_realtime_late_ms_p99(60)?,
            );
        }
    }
    if wanted("grid") {
        let (optimized, reference) = grid_cell_updates_per_second()?;
        figures.insert("grid.cell_updates_per_s".into(), optimized);
        figures.insert("grid.reference_cell_updates_per_s".into(), reference);
        figures.insert("grid.speedup".into(), optimized / reference);
        figures.insert(
            "grid.line_traces_per_s".into(),
            grid_line_traces_per_second()?,
        );
        figures.insert("grid.bytes_per_m2_seen".into(), grid_bytes_per_m2_seen()?);
    }
    if wanted("stack") {
        figures.insert("stack.real_time_factor".into(), stack_real_time_factor(3)?);
        figures.insert(
            "stack.slam_real_time_factor".into(),
            stack_slam_real_time_factor(3)?,
        );
        figures.insert(
            "stack.robots10_real_time_factor".into(),
            fleet_real_time_factor("hicks", 10, 10, false, 2)?,
        );
        let (long_run, ratio, nodes) = stack_long_run()?;
        figures.insert("stack.long_run_real_time_factor".into(), long_run);
        figures.insert("stack.long_run_over_ten_minutes".into(), ratio);
        figures.insert("stack.long_run_nodes".into(), nodes);
    }
    if wanted("landmark") {
        figures.insert(
            "landmark.detect_160x120_us".into(),
            mage_landmark::bench::detect_160x120_us(),
        );
        figures.insert(
            "landmark.detect_640x480_us".into(),
            mage_landmark::bench::detect_640x480_us(),
        );
    }
    if wanted("record") {
        // Best of five: on a shared virtual machine a recording run's time varies by a
        // tenth from one run to the next, and the best is the least disturbed.
        figures.extend(crate::bench_record::record_figures(5)?);
    }
    if wanted("rflex") {
        figures.insert(
            "rflex.decode_mb_per_s".into(),
            crate::bench_rflex::decode_mb_per_s()?,
        );
        figures.insert(
            "rflex.sonar_to_command_us_p99".into(),
            crate::bench_rflex::sonar_to_command_us_p99(20)?,
        );
        figures.insert(
            "rflex.bias_to_wire_us_p99".into(),
            crate::bench_rflex::bias_to_wire_us_p99(20)?,
        );
    }
    Ok(figures)
}
