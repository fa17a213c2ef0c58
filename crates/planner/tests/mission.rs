//! Missions run end to end under paused time: the planner steering the real scheduler
//! and motor schemas, with a fake base that moves as the combined bias asks.

use mage_planner::{CurrentMode, Mission, PhaseRecord, Planner, PlannerConfig, PlannerLinks};
use mage_robot::{MotorBias, Odometry, Pose2D, RobotState, RunClock, Stamp, Velocity2D};
use mage_schema::{
    GoalRequest, Goalpoint, PeriodTable, Scheduler, SchedulerConfig, SchedulerLinks,
    SchedulerReport, Schema, SchemaContext, Stalled, Wander, Waypoint, names,
};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

fn secs(seconds: u64) -> Duration {
    Duration::from_secs(seconds)
}

type Runs = Arc<Mutex<Vec<Stamp>>>;

/// The real wander schema, noting when it runs.
struct RecordedWander {
    inner: Wander,
    runs: Runs,
}

impl Schema for RecordedWander {
    fn name(&self) -> &'static str {
        self.inner.name()
    }
    fn run(&mut self, context: &mut SchemaContext<'_>) {
        self.runs.lock().expect("not poisoned").push(context.now);
        self.inner.run(context);
    }
}

/// A base in open space that moves exactly as the combined bias asks.
async fn fake_base(
    state: watch::Sender<RobotState>,
    bias: watch::Receiver<Option<MotorBias>>,
    clock: RunClock,
    shutdown: CancellationToken,
) {
    const STEP: Duration = Duration::from_millis(50);
    let mut ticks = tokio::time::interval(STEP);
    let mut pose = Pose2D::identity();
    loop {
        tokio::select! {
            biased;
            () = shutdown.cancelled() => return,
            _ = ticks.tick() => {}
        }
        let now = clock.now();
        let velocity = match *bias.borrow() {
            Some(bias) if now.saturating_sub(bias.produced_at) <= secs(1) => {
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
        state.send_modify(|state| {
            state.odometry = Some(Odometry {
                pose_in_odom: pose,
                velocity,
                distance_travelled_m: 0.0,
                stamp: now,
            });
        });
    }
}

struct Outcome {
    records: Vec<PhaseRecord>,
    report: SchedulerReport,
    wander_runs: Vec<Stamp>,
    modes_seen: Vec<String>,
}

/// Runs `mission` from the map origin until it completes, or until `run_for` if given.
async fn fly(mission: &str, run_for: Option<Duration>) -> Outcome {
    let clock = RunClock::start();
    let existing = [names::WANDER, names::STALLED, names::GOALPOINT];
    let base_periods = PeriodTable::paper_default().restricted_to(&existing);
    let (state_sender, state) = watch::channel(RobotState::default());
    let (periods_sender, periods) = watch::channel(PeriodTable::new());
    let (goals_sender, goals) = watch::channel(GoalRequest::default());
    let (bias_sender, bias) = watch::channel(None);
    let wander_runs = Runs::default();
    let schemas: Vec<Box<dyn Schema>> = vec![
        Box::new(RecordedWander {
            inner: Wander::default(),
            runs: Arc::clone(&wander_runs),
        }),
        Box::new(Stalled::default()),
        Box::new(Goalpoint::default()),
    ];
    let links = SchedulerLinks {
        state,
        periods,
        goals,
        bias: bias_sender,
        clock,
    };
    let scheduler = Scheduler::new(schemas, SchedulerConfig::default(), links).expect("distinct");
    let symbols = scheduler.symbols();
    let planner = Planner::new(
        Mission::parse(mission).expect("a valid mission"),
        PlannerConfig::new(base_periods, Waypoint::new(0.0, 0.0)),
        PlannerLinks {
            periods: periods_sender,
            goals: goals_sender,
            symbols,
            clock,
        },
    )
    .expect("the schemas exist");
    let mut mode = planner.mode();
    let modes = tokio::spawn(async move {
        let mut seen = Vec::new();
        while mode.changed().await.is_ok() {
            let CurrentMode { mode, .. } = mode.borrow_and_update().clone();
            seen.push(mode);
        }
        seen
    });

    let shutdown = CancellationToken::new();
    let base = tokio::spawn(fake_base(state_sender, bias, clock, shutdown.clone()));
    let scheduler = tokio::spawn(scheduler.run(shutdown.clone()));
    let planner_shutdown = CancellationToken::new();
    let planner = tokio::spawn(planner.run(planner_shutdown.clone()));
    if let Some(span) = run_for {
        tokio::time::sleep(span).await;
        planner_shutdown.cancel();
    }
    let records = planner.await.expect("the planner never panics");
    shutdown.cancel();
    base.await.expect("the base ends");
    let report = scheduler.await.expect("the scheduler never panics");
    let modes_seen = modes.await.expect("the mode logger ends");
    let wander_runs = wander_runs.lock().expect("not poisoned").clone();
    Outcome {
        records,
        report,
        wander_runs,
        modes_seen,
    }
}

fn record(mode: &str, started_s: f64, ended_s: f64, outcome: &str) -> PhaseRecord {
    PhaseRecord {
        mode: mode.into(),
        started_s,
        ended_s,
        outcome: outcome.into(),
    }
}

#[tokio::test(start_paused = true)]
async fn wander_runs_only_while_exploring() {
    let outcome = fly("explore:2m,survey:1m,explore:2m", None).await;
    assert_eq!(
        outcome.records,
        vec![
            record("explore", 0.0, 120.0, "duration elapsed"),
            record("survey", 120.0, 180.0, "duration elapsed"),
            record("explore", 180.0, 300.0, "duration elapsed"),
        ]
    );
    // Wander at 1 s: at 0..=119 s and at 180..=299 s, never while surveying.
    let expected: Vec<Stamp> = (0..120).chain(180..300).map(secs).collect();
    assert_eq!(outcome.wander_runs, expected);
    assert_eq!(outcome.report.stats.run_count("wander"), 240);
    assert_eq!(outcome.report.stats.run_count("goalpoint"), 0);
    assert_eq!(outcome.modes_seen, ["explore", "survey", "explore", "done"]);
}

#[tokio::test(start_paused = true)]
async fn goto_and_return_home_end_on_arrival() {
    let outcome = fly("goto:2,1,return-home", None).await;
    let [there, back] = outcome.records.as_slice() else {
        panic!("two phases: {:?}", outcome.records);
    };
    assert_eq!(
        (there.mode.as_str(), there.outcome.as_str()),
        ("goto:2,1", "goal reached")
    );
    assert_eq!(
        (back.mode.as_str(), back.outcome.as_str()),
        ("return-home", "goal reached")
    );
    assert!(there.ended_s > 5.0 && there.ended_s < 60.0, "{there:?}");
    assert_eq!(back.started_s, there.ended_s);
    assert!(outcome.report.stats.run_count("goalpoint") > 10);
    assert!(outcome.wander_runs.is_empty(), "no wandering on the way");
}

#[tokio::test(start_paused = true)]
async fn a_goal_out_of_reach_times_out() {
    let outcome = fly("goto:100,0:30s,survey:10s", None).await;
    assert_eq!(
        outcome.records,
        vec![
            record("goto:100,0", 0.0, 30.0, "timed out"),
            record("survey", 30.0, 40.0, "duration elapsed")
        ]
    );
}

#[tokio::test(start_paused = true)]
async fn a_failed_goal_is_followed_as_on_fail_says() {
    let outcome = fly("goto:100,0:30s,survey:10s,on-fail:stop", None).await;
    assert_eq!(
        outcome.records,
        vec![record("goto:100,0", 0.0, 30.0, "timed out")],
        "the mission ends"
    );
    let outcome = fly(
        "on-fail:return-home,goto:100,0:30s,survey:10s",
        Some(secs(50)),
    )
    .await;
    assert_eq!(
        outcome.records,
        vec![
            record("goto:100,0", 0.0, 30.0, "timed out"),
            record("return-home", 30.0, 50.0, "run ended")
        ],
        "home in place of the rest"
    );
}

#[tokio::test(start_paused = true)]
async fn an_open_last_phase_lasts_until_the_run_ends() {
    let outcome = fly("survey:5s,explore", Some(secs(65))).await;
    assert_eq!(
        outcome.records,
        vec![
            record("survey", 0.0, 5.0, "duration elapsed"),
            record("explore", 5.0, 65.0, "run ended")
        ]
    );
    assert_eq!(outcome.report.stats.run_count("wander"), 60);
    assert_eq!(outcome.modes_seen, ["survey", "explore"]);
}
