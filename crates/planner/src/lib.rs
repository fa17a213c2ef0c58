//! # mage-planner: the top layer
//!
//! The planner is the paper's "state module" (sections 3.4, 3.7): purely symbolic. It
//! runs a [`Mission`], a list of [`Phase`]s each with a [`Mode`] (explore, survey,
//! goto, return-home) and an end ([`PhaseEnd`]), and it acts on the robot in exactly two
//! ways: it rewrites the middle layer's [`mage_schema::PeriodTable`], and it sets the
//! goal ([`mage_schema::GoalRequest`]). It never sends a motor command and knows nothing
//! of drivers; "the state module never directly controls the specific parameters of
//! robot's motion, but instead allows the active schemata to reach an equilibrium".
//!
//! - [`Mission::parse`] reads `explore:10m,survey:1m,goto:3,1.5,return-home`;
//! - [`PlannerConfig::periods_for`] is the table of each mode;
//! - [`Planner::run`] is the task; it returns a [`PhaseRecord`] per phase and publishes
//!   the [`CurrentMode`] on a `watch` channel.
//!
//! ## Where it sits
//!
//! ```text
//!   Planner ──PeriodTable, GoalRequest (watch)──▶ mage_schema::Scheduler
//!      ▲                                                 │
//!      └──────────── MiddleSymbols (watch): goal status ─┘
//! ```
//!
//! ```
//! use mage_planner::{Mission, Mode, PlannerConfig};
//! use mage_schema::{PeriodTable, Waypoint, names};
//!
//! let mission = Mission::parse("explore:10m,survey:1m,goto:3,1.5").expect("valid mission");
//! assert_eq!(mission.phases.len(), 3);
//! let existing = [names::WANDER, names::STALLED, names::GOALPOINT];
//! let config = PlannerConfig::new(PeriodTable::paper_default().restricted_to(&existing),
//!                                 Waypoint::new(0.0, 0.0));
//! let goto = config.periods_for(&mission.phases[2].mode);
//! assert_eq!((goto.period_ms("wander"), goto.period_ms("goalpoint")), (0, 500));
//! ```

mod mission;
mod planner;

pub use mission::{MAX_PHASE, Mission, MissionError, Mode, OnFail, Phase, PhaseEnd};
pub use planner::{
    Command, CommandRequest, CurrentMode, PhaseRecord, Planner, PlannerConfig, PlannerError,
    PlannerLinks,
};
