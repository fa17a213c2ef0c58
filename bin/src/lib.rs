//! # mage-bin: the `mage` command, and the wiring of a run
//!
//! The library half of the `mage` binary. It wires the layers together for one run and
//! measures it; `main.rs` only parses flags and reports errors. The end-to-end tests in
//! `tests/` call the same functions as the command line, so what is tested is what runs.
//!
//! ## Main types
//!
//! - [`run`]: the one wiring of a run. `mage sim` ([`run_sim`]), `mage robot`
//!   ([`robot`]) and `mage replay` ([`replay`]) choose its sources and nothing else;
//!   [`RunResult`] is what any of them produced, and [`args`] the flags they share.
//! - [`SimRunOptions`] → [`run_sim`] → [`SimRunResult`]: one simulated run, under paused
//!   virtual time (as fast as the CPU allows) or paced at wall-clock speed.
//! - [`Summary`]: the stable `summary.json` contract (see its docs); later issues extend it.
//! - [`WorldChoice`]: a built-in world name or a ROS map_server YAML path.
//! - [`output`]: the run directory (`summary.json`, `trajectory.csv`, `trajectory.png`).
//! - [`mod@bench`]: the figures printed by `mage bench`.
//! - [`record`] and [`replay`]: `--mcap` recordings of a run, and `mage replay`, which
//!   feeds a recording back through the middle and top layers.
//!
//! ## Where it sits
//!
//! ```text
//!   planner ──PeriodTable, goals──▶ scheduler (schemas) ──MotorBias──▶ reactive
//!      ▲                              │  ▲                               │
//!      └──────── MiddleSymbols ───────┘  └──── RobotState ◀── SimBase ◀──┘ MotionCommand
//!                                                               └── GroundTruth ──▶ sampler ──▶ Summary
//! ```
//!
//! The ground truth flows only to the measuring side, never to a layer.

pub mod args;
pub mod bench;
mod bench_record;
mod bench_rflex;
pub mod calibrate;
pub mod console;
pub mod control;
pub mod dispenser;
pub mod emulate;
pub mod experiment;
pub mod experiment_findings;
pub mod experiment_maps;
pub mod output;
pub mod prior;
pub mod record;
pub mod replay;
pub mod robot;
pub mod run;
mod sim_run;
pub mod stack;
mod summary;
pub mod teleop;
pub mod terminal;
#[cfg(feature = "rerun")]
mod viz;

/// How early the scheduler wakes before a run is due in real time, to start it on the
/// microsecond rather than on tokio's millisecond timer tick.
pub const PRECISE_WAKE: std::time::Duration = std::time::Duration::from_micros(1500);

pub use run::{RunError, RunResult, TrajectorySample};
pub use sim_run::{
    Localize, LocalizeError, SimRunOptions, SimRunResult, VizTarget, WorldChoice, run_sim,
};

/// The time since the Unix epoch on the wall clock: bookkeeping (a run directory's name, a
/// recording's start), never a time the layers see.
#[allow(
    clippy::disallowed_methods,
    reason = "run directories and recordings are dated by the wall clock; no layer sees it"
)]
#[must_use]
pub fn unix_time_now() -> std::time::Duration {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default()
}

/// Seconds since the Unix epoch on the wall clock, for naming a run's directory.
#[must_use]
pub fn unix_seconds_now() -> u64 {
    unix_time_now().as_secs()
}
pub use summary::{
    ErrorStats, LandmarkSummary, MapSummary, PhaseSummary, ReturnHomeSummary, SchemaSummary,
    StreamSummary, Summary, TopoSummary,
};
