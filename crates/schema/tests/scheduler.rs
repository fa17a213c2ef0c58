//! The scheduler under paused time: run counts and timing conventions, table rewrites,
//! the boredom and goalpoint schemas driving a fake base, and bias combination end to end.

use mage_robot::{MotorBias, Odometry, Pose2D, RobotState, RunClock, Stamp, Velocity2D};
use mage_schema::{
    Combination, GoalRequest, GoalStatus, MiddleSymbols, PeriodError, PeriodTable, Scheduler,
    SchedulerConfig, SchedulerLinks, SchedulerReport, Schema, SchemaContext, Waypoint,
    standard_schemas,
};
use std::f64::consts::FRAC_PI_2;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::watch;
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;

fn ms(millis: u64) -> Duration {
    Duration::from_millis(millis)
}

fn secs(seconds: u64) -> Duration {
    Duration::from_secs(seconds)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Event {
    Start(Stamp),
    Run(Stamp),
    Stop(Stamp),
}

type Events = Arc<Mutex<Vec<(&'static str, Event)>>>;

/// A schema that only records when it is called.
struct Probe {
    name: &'static str,
    events: Events,
}

impl Probe {
    fn boxed(name: &'static str, events: &Events) -> Box<dyn Schema> {
        Box::new(Self {
            name,
            events: Arc::clone(events),
        })
    }

    fn log(&self, event: Event) {
        self.events
            .lock()
            .expect("not poisoned")
            .push((self.name, event));
    }
}

impl Schema for Probe {
    fn name(&self) -> &'static str {
        self.name
    }
    fn run(&mut self, context: &mut SchemaContext<'_>) {
        self.log(Event::Run(context.now));
    }
    fn start(&mut self, context: &mut SchemaContext<'_>) {
        self.log(Event::Start(context.now));
    }
    fn stop(&mut self, context: &mut SchemaContext<'_>) {
        self.log(Event::Stop(context.now));
    }
}

fn events_of(events: &Events, name: &str) -> Vec<Event> {
    events
        .lock()
        .expect("not poisoned")
        .iter()
        .filter(|(schema, _)| *schema == name)
        .map(|(_, event)| *event)
        .collect()
}

fn runs_of(events: &Events, name: &str) -> Vec<Stamp> {
    events_of(events, name)
        .into_iter()
        .filter_map(|event| match event {
            Event::Run(at) => Some(at),
            _ => None,
        })
        .collect()
}

/// A base in open space that moves exactly as the combined bias asks (or not at all),
/// publishing odometry every 50 ms, the way a driver would.
async fn fake_base(
    state: watch::Sender<RobotState>,
    bias: watch::Receiver<Option<MotorBias>>,
    clock: RunClock,
    moves: bool,
    shutdown: CancellationToken,
) {
    const STEP: Duration = Duration::from_millis(50);
    let mut ticks = tokio::time::interval(STEP);
    let mut pose = Pose2D::identity();
    let mut distance_m = 0.0;
    loop {
        tokio::select! {
            biased;
            () = shutdown.cancelled() => return,
            _ = ticks.tick() => {}
        }
        let now = clock.now();
        let velocity = match *bias.borrow() {
            Some(bias) if moves && now.saturating_sub(bias.produced_at) <= secs(1) => {
                Velocity2D::new(bias.translate_m_per_s, bias.rotate_rad_per_s)
            }
            _ => Velocity2D::zero(),
        };
        let dt = STEP.as_secs_f64();
        pose = pose.compose(&Pose2D::new(
            velocity.translate_m_per_s * dt,
            0.0,
            velocity.rotate_rad_per_s * dt,
        ));
        distance_m += velocity.translate_m_per_s.abs() * dt;
        state.send_modify(|state| {
            state.odometry = Some(Odometry {
                pose_in_odom: pose,
                velocity,
                distance_travelled_m: distance_m,
                stamp: now,
            });
            state.updated_at = now;
        });
    }
}

/// A running middle layer with its channels.
struct Rig {
    periods: watch::Sender<PeriodTable>,
    goals: watch::Sender<GoalRequest>,
    bias: watch::Receiver<Option<MotorBias>>,
    symbols: watch::Receiver<MiddleSymbols>,
    shutdown: CancellationToken,
    scheduler: JoinHandle<SchedulerReport>,
    base: Option<JoinHandle<()>>,
}

impl Rig {
    fn start(
        schemas: Vec<Box<dyn Schema>>,
        table: PeriodTable,
        config: SchedulerConfig,
        base_moves: Option<bool>,
    ) -> Self {
        let clock = RunClock::start();
        // A base reports where it stands from the first instant.
        let initial = RobotState {
            odometry: base_moves.map(|_| Odometry {
                pose_in_odom: Pose2D::identity(),
                velocity: Velocity2D::zero(),
                distance_travelled_m: 0.0,
                stamp: Stamp::ZERO,
            }),
            ..RobotState::default()
        };
        let (state_sender, state) = watch::channel(initial);
        let (periods, periods_receiver) = watch::channel(table);
        let (goals, goals_receiver) = watch::channel(GoalRequest::default());
        let (bias_sender, bias) = watch::channel(None);
        let links = SchedulerLinks {
            state,
            periods: periods_receiver,
            goals: goals_receiver,
            bias: bias_sender,
            clock,
        };
        let scheduler = Scheduler::new(schemas, config, links).expect("distinct names");
        let symbols = scheduler.symbols();
        let shutdown = CancellationToken::new();
        let base = base_moves.map(|moves| {
            tokio::spawn(fake_base(
                state_sender,
                bias.clone(),
                clock,
                moves,
                shutdown.clone(),
            ))
        });
        let scheduler = tokio::spawn(scheduler.run(shutdown.clone()));
        Self {
            periods,
            goals,
            bias,
            symbols,
            shutdown,
            scheduler,
            base,
        }
    }

    async fn finish(self) -> SchedulerReport {
        self.shutdown.cancel();
        if let Some(base) = self.base {
            base.await.expect("the fake base ends");
        }
        self.scheduler.await.expect("the scheduler never panics")
    }

    fn bias_now(&self) -> (f64, f64) {
        let bias = self.bias.borrow().expect("a bias was sent");
        (bias.translate_m_per_s, bias.rotate_rad_per_s)
    }
}

fn table(entries: &[(&str, u64)]) -> PeriodTable {
    entries
        .iter()
        .map(|(name, period)| (*name, *period))
        .collect()
}

fn probes(names: &[&'static str], events: &Events) -> Vec<Box<dyn Schema>> {
    names
        .iter()
        .map(|name| Probe::boxed(name, events))
        .collect()
}

/// Over a span `D` a schema of period `P` turned on at its start runs `D / P` times
/// (`D` a multiple of `P`): first at the instant it is turned on, then every period, and
/// not at the instant the run ends.
///
/// ```text
///  alpha (1000 ms)  ●────●────●── ... ──●────┤ shutdown at 600 s
///                   0    1    2        599  600      → 600 runs
/// ```
#[tokio::test(start_paused = true)]
async fn over_ten_minutes_each_schema_runs_duration_over_period_times() {
    let events = Events::default();
    let rig = Rig::start(
        probes(&["alpha", "beta", "gamma", "off"], &events),
        table(&[("alpha", 1000), ("beta", 2000), ("gamma", 300), ("off", 0)]),
        SchedulerConfig::default(),
        None,
    );
    tokio::time::sleep(secs(600)).await;
    let report = rig.finish().await;

    assert_eq!(report.stats.run_count("alpha"), 600);
    assert_eq!(report.stats.run_count("beta"), 300);
    assert_eq!(report.stats.run_count("gamma"), 2000);
    assert_eq!(report.stats.run_count("off"), 0);
    let alpha = runs_of(&events, "alpha");
    assert_eq!(alpha[0], Duration::ZERO);
    assert_eq!(alpha[599], secs(599));
    assert!(alpha.windows(2).all(|pair| pair[1] - pair[0] == secs(1)));
    assert_eq!(events_of(&events, "alpha")[0], Event::Start(Duration::ZERO));
    assert_eq!(
        events_of(&events, "alpha").last(),
        Some(&Event::Stop(secs(600)))
    );
    assert!(events_of(&events, "off").is_empty());
    // Under paused time nothing is ever late.
    let alpha_stats = report.stats.schema("alpha").expect("alpha");
    assert_eq!(alpha_stats.lateness_max, Duration::ZERO);
    assert!(report.stats.config_errors.is_empty());
}

/// The table is rewritten at minute five (while alpha and beta are due) and again at
/// 450.1 s (between two runs of gamma).
///
/// ```text
///  alpha  1000 → 500 ms at 300 s:  ●···● 299 │● 300 ●300.5 ··· ●599.5   300 + 600 runs
///  beta   2000 → 0    at 300 s:    ●···● 298 │■ stop at 300             150 runs
///  gamma  300 ms, → 0 at 450.1 s:  ●···●450.0 ■ stop at 450.1           1501 runs
///  delta  0 → 250 ms  at 300 s:              │▲ start, ● 300 ··· ●599.75 1200 runs
/// ```
#[tokio::test(start_paused = true)]
async fn a_rewritten_table_changes_the_counts_from_then_on() {
    let events = Events::default();
    let rig = Rig::start(
        probes(&["alpha", "beta", "gamma", "delta"], &events),
        table(&[
            ("alpha", 1000),
            ("beta", 2000),
            ("gamma", 300),
            ("delta", 0),
        ]),
        SchedulerConfig::default(),
        None,
    );
    tokio::time::sleep(secs(300)).await;
    rig.periods.send_modify(|table| {
        table.set("alpha", 500);
        table.set("beta", 0);
        table.set("delta", 250);
    });
    tokio::time::sleep(ms(150_100)).await;
    rig.periods.send_modify(|table| table.set("gamma", 0));
    tokio::time::sleep(ms(149_900)).await;
    let report = rig.finish().await;

    assert_eq!(report.stats.run_count("alpha"), 900);
    assert_eq!(report.stats.run_count("beta"), 150);
    assert_eq!(report.stats.run_count("gamma"), 1501);
    assert_eq!(report.stats.run_count("delta"), 1200);

    let alpha = runs_of(&events, "alpha");
    assert_eq!(&alpha[299..302], &[secs(299), secs(300), ms(300_500)]);
    let beta = events_of(&events, "beta");
    assert_eq!(
        &beta[beta.len() - 2..],
        &[Event::Run(secs(298)), Event::Stop(secs(300))]
    );
    let gamma = events_of(&events, "gamma");
    assert_eq!(
        &gamma[gamma.len() - 2..],
        &[Event::Run(secs(450)), Event::Stop(ms(450_100))]
    );
    let delta = events_of(&events, "delta");
    assert_eq!(
        &delta[..2],
        &[Event::Start(secs(300)), Event::Run(secs(300))]
    );
    assert_eq!(
        report.stats.schema("alpha").map(|stats| stats.period_ms),
        Some(500)
    );
}

#[tokio::test(start_paused = true)]
async fn an_unknown_name_is_refused_and_reported() {
    let events = Events::default();
    let rig = Rig::start(
        probes(&["alpha"], &events),
        table(&[("alpha", 1000), ("map", 300)]),
        SchedulerConfig::default(),
        None,
    );
    tokio::time::sleep(secs(10)).await;
    rig.periods.send_modify(|table| table.set("dance", 5));
    tokio::time::sleep(secs(10)).await;
    let report = rig.finish().await;
    assert_eq!(report.stats.run_count("alpha"), 20);
    assert_eq!(
        report.stats.config_errors,
        vec![
            PeriodError::UnknownSchema { name: "map".into() },
            PeriodError::UnknownSchema {
                name: "dance".into()
            },
        ]
    );
}

#[tokio::test(start_paused = true)]
async fn live_stats_are_published() {
    let events = Events::default();
    let clock = RunClock::start();
    let (_state_sender, state) = watch::channel(RobotState::default());
    let (_periods, periods) = watch::channel(table(&[("alpha", 100)]));
    let (_goals, goals) = watch::channel(GoalRequest::default());
    let (bias, _bias) = watch::channel(None);
    let links = SchedulerLinks {
        state,
        periods,
        goals,
        bias,
        clock,
    };
    let scheduler = Scheduler::new(
        probes(&["alpha"], &events),
        SchedulerConfig::default(),
        links,
    )
    .expect("distinct");
    let stats = scheduler.stats();
    let shutdown = CancellationToken::new();
    let task = tokio::spawn(scheduler.run(shutdown.clone()));
    tokio::time::sleep(ms(1010)).await;
    // Refreshed every 250 ms: the last refresh at 1000 ms had seen 11 runs.
    assert_eq!(stats.borrow().run_count("alpha"), 11);
    assert_eq!(stats.borrow().at, ms(1000));
    shutdown.cancel();
    task.await.expect("ends");
}

#[test]
fn duplicate_names_are_refused() {
    let events = Events::default();
    let (_state_sender, state) = watch::channel(RobotState::default());
    let (_periods, periods) = watch::channel(PeriodTable::new());
    let (_goals, goals) = watch::channel(GoalRequest::default());
    let (bias, _bias) = watch::channel(None);
    let links = SchedulerLinks {
        state,
        periods,
        goals,
        bias,
        clock: RunClock::start(),
    };
    let error = Scheduler::new(
        probes(&["alpha", "alpha"], &events),
        SchedulerConfig::default(),
        links,
    )
    .expect_err("duplicate");
    assert_eq!(error.to_string(), "two schemas are named `alpha`");
}

fn explore(stalled_ms: u64) -> PeriodTable {
    table(&[("wander", 1000), ("stalled", stalled_ms), ("goalpoint", 0)])
}

#[tokio::test(start_paused = true)]
async fn boredom_fires_after_ten_seconds_on_a_base_that_does_not_move() {
    let rig = Rig::start(
        standard_schemas(),
        explore(2000),
        SchedulerConfig::default(),
        Some(false),
    );
    tokio::time::sleep(ms(9_900)).await;
    assert_eq!(
        rig.bias_now(),
        (0.25, 0.0),
        "wander alone before ten seconds"
    );
    assert!(!rig.symbols.borrow().escaping);
    tokio::time::sleep(ms(600)).await; // 10.5 s
    assert!(rig.symbols.borrow().escaping);
    assert_eq!(rig.symbols.borrow().stuck_escapes, 1);
    assert_eq!(
        rig.bias_now(),
        (0.25, 1.0),
        "wander plus a strong left turn"
    );
    tokio::time::sleep(ms(24_500)).await; // 35 s: escapes begun at 10, 20 and 30 s
    let report = rig.finish().await;
    assert_eq!(report.stats.stuck_escapes, 3);
    assert_eq!(report.blackboard.stuck_escapes, 3);
}

#[tokio::test(start_paused = true)]
async fn with_boredom_off_a_stuck_robot_stays_stuck() {
    let rig = Rig::start(
        standard_schemas(),
        explore(0),
        SchedulerConfig::default(),
        Some(false),
    );
    tokio::time::sleep(secs(60)).await;
    assert_eq!(rig.bias_now(), (0.25, 0.0));
    let report = rig.finish().await;
    assert_eq!(report.stats.stuck_escapes, 0);
    assert_eq!(report.stats.run_count("stalled"), 0);
}

#[tokio::test(start_paused = true)]
async fn a_wandering_robot_is_never_bored() {
    let rig = Rig::start(
        standard_schemas(),
        explore(2000),
        SchedulerConfig::default(),
        Some(true),
    );
    tokio::time::sleep(secs(60)).await;
    let pose = rig.symbols.borrow().pose_estimate.expect("odometry");
    assert!(pose.x_m > 14.0, "{pose:?}");
    let report = rig.finish().await;
    assert_eq!(report.stats.stuck_escapes, 0);
    assert_eq!(report.stats.run_count("stalled"), 30);
}

#[tokio::test(start_paused = true)]
async fn interleaving_obeys_the_latest_bias_alone() {
    let config = SchedulerConfig {
        combination: Combination::Interleave,
        ..SchedulerConfig::default()
    };
    let rig = Rig::start(standard_schemas(), explore(2000), config, Some(false));
    // At 10 s wander posts, then boredom (later in the list) starts its escape.
    tokio::time::sleep(ms(10_500)).await;
    assert_eq!(rig.bias_now(), (0.0, 1.0));
    // At 11 s wander posts again and has the robot alone.
    tokio::time::sleep(secs(1)).await;
    assert_eq!(rig.bias_now(), (0.25, 0.0));
    rig.finish().await;
}

#[tokio::test(start_paused = true)]
async fn a_stopped_schema_stops_steering_at_once() {
    let rig = Rig::start(
        standard_schemas(),
        explore(2000),
        SchedulerConfig::default(),
        None,
    );
    tokio::time::sleep(ms(500)).await;
    assert_eq!(rig.bias_now(), (0.25, 0.0));
    rig.periods.send_modify(|table| table.set("wander", 0));
    tokio::time::sleep(ms(1)).await;
    assert_eq!(rig.bias_now(), (0.0, 0.0));
    rig.periods.send_modify(|table| table.set("wander", 1000));
    tokio::time::sleep(ms(1)).await;
    assert_eq!(rig.bias_now(), (0.25, 0.0));
    let bias = rig.bias.clone();
    let report = rig.finish().await;
    assert_eq!(report.stats.run_count("wander"), 2);
    let last = bias.borrow().expect("sent");
    assert_eq!(
        (last.translate_m_per_s, last.rotate_rad_per_s),
        (0.0, 0.0),
        "zero at the end"
    );
}

async fn drive_to(start_in_map: Pose2D, waypoints: Vec<Waypoint>) -> (MiddleSymbols, Stamp) {
    let config = SchedulerConfig {
        start_in_map,
        ..SchedulerConfig::default()
    };
    let table = table(&[("wander", 0), ("stalled", 2000), ("goalpoint", 500)]);
    let mut rig = Rig::start(standard_schemas(), table, config, Some(true));
    rig.goals.send_replace(GoalRequest {
        id: 1,
        waypoints,
        ..GoalRequest::default()
    });
    let clock = RunClock::start();
    let arrived = tokio::time::timeout(
        secs(120),
        rig.symbols.wait_for(|symbols| symbols.reached(1)),
    )
    .await
    .expect("the goal is reached within two minutes")
    .map(|symbols| *symbols)
    .expect("the scheduler is alive");
    let at = clock.now();
    tokio::time::sleep(secs(5)).await;
    assert_eq!(rig.bias_now(), (0.0, 0.0), "no push once there");
    let report = rig.finish().await;
    assert_eq!(report.stats.stuck_escapes, 0);
    (arrived, at)
}

#[tokio::test(start_paused = true)]
async fn goalpoint_reaches_a_goal_point_in_open_space() {
    let (arrived, at) = drive_to(Pose2D::identity(), vec![Waypoint::new(3.0, 1.5)]).await;
    let pose = arrived.pose_estimate.expect("odometry");
    assert!(
        pose.distance_to(&Pose2D::new(3.0, 1.5, 0.0)) <= 0.3,
        "{pose:?}"
    );
    assert_eq!(arrived.goal_status, GoalStatus::Reached);
    // 3.35 m at no more than 0.2 m/s.
    assert!(at >= secs(15), "{at:?}");
}

#[tokio::test(start_paused = true)]
async fn goalpoint_follows_waypoints_in_the_map_frame() {
    // The robot starts at (1, -1) facing +y; the waypoints are behind it, in the map.
    let start = Pose2D::new(1.0, -1.0, FRAC_PI_2);
    let (arrived, _) = drive_to(
        start,
        vec![Waypoint::new(0.0, -2.0), Waypoint::new(-1.0, 0.0)],
    )
    .await;
    let pose = arrived.pose_estimate.expect("odometry");
    assert!(
        pose.distance_to(&Pose2D::new(-1.0, 0.0, 0.0)) <= 0.3,
        "{pose:?}"
    );
    assert_eq!(arrived.waypoints_remaining, 0);
}
