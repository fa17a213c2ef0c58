//! # mage-schema: the middle layer
//!
//! The middle layer is a set of small behaviours, *schemas* (paper section 3.6), each run
//! at its own period in milliseconds. Some gather data (map, path, landmarks); the motor
//! schemas post *biases* that the reactive layer below obeys as far as the obstacles
//! allow. The planner above never drives: it only rewrites the [`PeriodTable`] and the
//! goal, and the equilibrium of the schemas that are on makes the robot's behaviour.
//!
//! - [`Schema`]: the lifecycle, one required [`Schema::run`] with optional
//!   [`Schema::start`] / [`Schema::stop`] hooks, each given a [`SchemaContext`] (the
//!   time, the latest [`mage_robot::RobotState`], the [`Blackboard`], and a way to post a
//!   bias);
//! - [`Blackboard`]: the middle layer's shared products: the `map_from_odom` correction
//!   and pose estimate, the [`Goal`], the boredom counters, and [`Products`] for the
//!   products of schemas in other crates;
//! - [`PeriodTable`]: schema name → period, with the paper's defaults and `--periods`
//!   overrides;
//! - [`Scheduler`]: the task that runs them, with its statistics ([`SchedulerStats`]);
//! - [`Combination`]: how the biases of schemas that run at different rates are merged;
//! - the motor schemas [`Wander`], [`Stalled`] (boredom) and [`Goalpoint`], and
//!   [`standard_schemas`]; [`Teleop`], an operator's [`TeleopDemand`] with a dead-man.
//!
//! ## Where it sits
//!
//! ```text
//!  planner ──PeriodTable, GoalRequest (watch)──▶ Scheduler ──Option<MotorBias> (watch)──▶ reactive
//!     ▲                                           │  ▲
//!     └──────────── MiddleSymbols (watch) ────────┘  └──── RobotState (watch) ◀── drivers
//! ```
//!
//! ## The key decision: one task, a heap of deadlines
//!
//! All schemas run in one task, from a min-heap of `(due, index)`, sleeping with
//! `tokio::time::sleep_until` in between. Nothing runs concurrently, so schemas share the
//! blackboard without locks, and under paused time a run is exactly reproducible: the
//! same table gives the same runs at the same virtual instants. The cost is that a slow
//! schema delays the others; the scheduler measures each schema's CPU time and lateness
//! so that this shows.
//!
//! ```
//! use mage_robot::{RobotState, RunClock};
//! use mage_schema::{GoalRequest, PeriodTable, Scheduler, SchedulerConfig, SchedulerLinks,
//!                   names, standard_schemas};
//! use tokio::sync::watch;
//! use tokio_util::sync::CancellationToken;
//!
//! # #[tokio::main(flavor = "current_thread", start_paused = true)]
//! # async fn main() {
//! let existing = [names::WANDER, names::STALLED, names::GOALPOINT];
//! let (_state_tx, state) = watch::channel(RobotState::default());
//! let (_periods_tx, periods) =
//!     watch::channel(PeriodTable::paper_default().restricted_to(&existing));
//! let (_goals_tx, goals) = watch::channel(GoalRequest::default());
//! let (bias, bias_rx) = watch::channel(None);
//! let links = SchedulerLinks { state, periods, goals, bias, clock: RunClock::start() };
//! let scheduler = Scheduler::new(standard_schemas(), SchedulerConfig::default(), links)
//!     .expect("distinct names");
//! let shutdown = CancellationToken::new();
//! let task = tokio::spawn(scheduler.run(shutdown.clone()));
//! tokio::time::sleep(std::time::Duration::from_millis(10_500)).await;
//! assert_eq!(bias_rx.borrow().map(|bias| bias.translate_m_per_s), Some(0.25));
//! shutdown.cancel();
//! let report = task.await.expect("the scheduler never panics");
//! assert_eq!(report.stats.run_count("wander"), 11); // at 0, 1, ..., 10 s
//! # }
//! ```

mod blackboard;
mod combine;
mod period;
mod scheduler;
mod schema;
mod schemas;

pub use blackboard::{
    Blackboard, Goal, GoalRequest, GoalStatus, MiddleSymbols, Products, RouteRequest, Waypoint,
};
pub use combine::{Combination, PostedBias, combine, decay_weight};
pub use period::{PeriodError, PeriodTable, names};
pub use scheduler::{
    LATE_GRACE, Observer, Scheduler, SchedulerConfig, SchedulerError, SchedulerLinks,
    SchedulerReport, SchedulerStats, SchemaStats, next_due,
};
pub use schema::{Schema, SchemaContext};
pub use schemas::{
    Goalpoint, Stalled, TELEOP_DEADMAN, TELEOP_PERIOD_MS, Teleop, TeleopDemand, TurnDirection,
    Wander, standard_schemas,
};
