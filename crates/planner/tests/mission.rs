//! Missions run end to end under paused time: the planner steering the real scheduler
//! and motor schemas, with a fake base that moves as the combined bias asks.

use mage_planner::{
    Command, CommandRequest, CurrentMode, Mission, Mode, PhaseRecord, Planner, PlannerConfig,
    PlannerLinks,
};
use mage_robot::{MotorBias, Odometry, Pose2D, RobotState, RunClock, Stamp, Velocity2D};
use mage_schema::{
    GoalRequest, Goalpoint, PeriodTable, Scheduler, SchedulerConfig, SchedulerLinks,
    SchedulerReport, Schema, SchemaContext, Stalled, Teleop, TeleopDemand, Wander, Waypoint, names,
};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::{mpsc, oneshot, watch};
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
    /// The answer to each of the operator's commands.
    answers: Vec<Result<String, String>>,
    /// The period table at each command's answer.
    tables: Vec<PeriodTable>,
    report: SchedulerReport,
    wander_runs: Vec<Stamp>,
    modes_seen: Vec<String>,
}

/// Runs `mission` from the map origin until it completes, or until `run_for` if given.
async fn fly(mission: &str, run_for: Option<Duration>) -> Outcome {
    fly_operated(mission, Vec::new(), run_for).await
}

/// As [`fly`], with an operator who gives each command of `script` at its instant (and
/// holds the teleop stick forward all along).
async fn fly_operated(
    mission: &str,
    script: Vec<(Duration, Command)>,
    run_for: Option<Duration>,
) -> Outcome {
    let clock = RunClock::start();
    let existing = [
        names::WANDER,
        names::STALLED,
        names::GOALPOINT,
        names::TELEOP,
    ];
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
    let (demand_sender, demand) = watch::channel(TeleopDemand::default());
    let mut schemas = schemas;
    schemas.push(Box::new(Teleop::new(demand)));
    let links = SchedulerLinks {
        state,
        periods,
        goals,
        bias: bias_sender,
        clock,
    };
    let scheduler = Scheduler::new(schemas, SchedulerConfig::default(), links).expect("distinct");
    let symbols = scheduler.symbols();
    let (command_sender, commands) = mpsc::channel(4);
    let periods_seen = periods_sender.subscribe();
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
    let planner = if script.is_empty() {
        planner
    } else {
        planner.with_commands(commands)
    };
    let operator = tokio::spawn(async move {
        let mut answers = Vec::new();
        let mut tables = Vec::new();
        for (at, command) in script {
            tokio::time::sleep_until(clock.instant_of(at)).await;
            let (reply, answer) = oneshot::channel();
            if command_sender
                .send(CommandRequest { command, reply })
                .await
                .is_err()
            {
                break;
            }
            answers.push(answer.await.expect("every command is answered"));
            tokio::task::yield_now().await;
            tables.push(periods_seen.borrow().clone());
        }
        (answers, tables)
    });
    let stick = tokio::spawn(async move {
        let mut ticks = tokio::time::interval(Duration::from_millis(40));
        loop {
            ticks.tick().await;
            if demand_sender
                .send(TeleopDemand::new(0.2, 0.0, clock.now()))
                .is_err()
            {
                return;
            }
        }
    });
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
    stick.abort();
    let (answers, tables) = operator.await.expect("the operator ends");
    Outcome {
        records,
        answers,
        tables,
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

#[tokio::test(start_paused = true)]
async fn teleop_breaks_into_the_mission_and_resume_carries_on_where_it_was() {
    let outcome = fly_operated(
        "explore:60s,survey:5s",
        vec![
            (secs(10), Command::Interrupt(Mode::Teleop)),
            (secs(15), Command::Periods("teleop=0".to_owned())),
            (secs(20), Command::Resume),
        ],
        None,
    )
    .await;
    assert_eq!(
        outcome.records,
        vec![
            record("explore", 0.0, 10.0, "interrupted"),
            record("teleop", 10.0, 20.0, "resumed"),
            record("explore", 20.0, 70.0, "duration elapsed"),
            record("survey", 70.0, 75.0, "duration elapsed"),
        ],
        "the explore phase gets the 50 s it had left"
    );
    assert_eq!(
        outcome.answers,
        [
            Ok("teleop begins, then explore again".to_owned()),
            Ok("periods teleop=0 from now on".to_owned()),
            Ok("resumed: explore".to_owned())
        ]
    );
    assert_eq!(
        outcome.tables[1].period_ms(names::TELEOP),
        50,
        "no override moves the dead-man's period"
    );
    let teleop = &outcome.tables[0];
    assert_eq!(teleop.period_ms(names::TELEOP), 50);
    assert_eq!(teleop.period_ms(names::WANDER), 0);
    assert_eq!(outcome.tables[2].period_ms(names::TELEOP), 0);
    assert_eq!(outcome.tables[2].period_ms(names::WANDER), 1000);
    let teleop_runs = outcome.report.stats.run_count(names::TELEOP);
    assert!(
        (195..=205).contains(&teleop_runs),
        "10 s at 50 ms: {teleop_runs}"
    );
}

#[tokio::test(start_paused = true)]
async fn a_bad_command_is_refused_and_changes_nothing() {
    let outcome = fly_operated(
        "explore:30s",
        vec![
            (secs(5), Command::Resume),
            (secs(6), Command::Periods("nosuch=5".to_owned())),
            (secs(7), Command::Periods("wander=500".to_owned())),
            (secs(8), Command::Interrupt(Mode::GotoNode(3))),
        ],
        None,
    )
    .await;
    let [resume, unknown, wander, node] = outcome.answers.as_slice() else {
        panic!("four answers: {:?}", outcome.answers);
    };
    assert!(
        resume
            .as_ref()
            .is_err_and(|error| error.contains("nothing to resume"))
    );
    assert!(
        unknown
            .as_ref()
            .is_err_and(|error| error.contains("nosuch"))
    );
    assert_eq!(wander, &Ok("periods wander=500 from now on".to_owned()));
    assert!(
        node.as_ref().is_err_and(|error| error.contains("`path`")),
        "no path schema here: {node:?}"
    );
    assert_eq!(outcome.tables[2].period_ms(names::WANDER), 500);
    assert_eq!(
        outcome.records,
        vec![record("explore", 0.0, 30.0, "duration elapsed")],
        "the refusals left the mission alone"
    );
}

#[tokio::test(start_paused = true)]
async fn a_goal_breaks_in_a_mission_replaces_and_an_idle_planner_takes_a_new_one() {
    let outcome = fly_operated(
        "explore:60s",
        vec![
            (
                secs(5),
                Command::Interrupt(Mode::Goto(Waypoint::new(1.5, 0.0))),
            ),
            (
                secs(40),
                Command::Mission(Mission::parse("survey:10s").expect("valid")),
            ),
            (
                secs(70),
                Command::Mission(Mission::parse("pause:5s").expect("valid")),
            ),
            (secs(80), Command::Stop),
        ],
        None,
    )
    .await;
    let modes: Vec<(&str, &str)> = outcome
        .records
        .iter()
        .map(|record| (record.mode.as_str(), record.outcome.as_str()))
        .collect();
    assert_eq!(
        modes,
        [
            ("explore", "interrupted"),
            ("goto:1.5,0", "goal reached"),
            ("explore", "replaced"),
            ("survey", "duration elapsed"),
            ("pause", "duration elapsed"),
        ]
    );
    assert_eq!(
        outcome.answers.last(),
        Some(&Ok("stopped".to_owned())),
        "an idle planner still answers"
    );
    assert_eq!(outcome.modes_seen.last().map(String::as_str), Some("done"));
}
