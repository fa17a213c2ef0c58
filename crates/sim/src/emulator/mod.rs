//! Emulators that speak the real bytes: a virtual rFlex controller and a virtual VC-C4,
//! so that the real drivers can be run, unmodified, against the simulated robot.
//!
//! - [`RflexEmulator`]: the controller of shared/protocols/rflex.md §8 on a
//!   [`Simulation`](crate::Simulation): it decodes the host's command frames, drives the
//!   simulated base with them (and stops it when they stop: the watchdog), and streams
//!   odometry, sonar, IR, bumper and status reports in the byte format of the chosen
//!   [`mage_rflex::RflexProfile`]. It speaks through a codec of its own (`wire`, from
//!   the notes' byte tables, sharing nothing with `mage-rflex`'s), reads host frames
//!   strictly (a raw 0x1B inside one is refused, as the real controller cannot take it)
//!   and counts every refusal by cause ([`ProtocolErrorCounts`]). Its output is paced at
//!   the line's baud rate, with a bounded backlog that sheds stale reports stream by
//!   stream when the line cannot carry them all ([`ControllerStatus`] counts it). A
//!   ring dispenser sits on one of its digital outputs ([`DispenserOutput`],
//!   `dio:0x50:0` by default): a DIO set pulse lays a ring at the robot's true centre,
//!   published on [`RflexHandle::rings`]. Its on-board joystick answers JSTK_GET_STATE
//!   with the state [`RflexHandle::set_joystick`] last set ([`JoystickState`]; centred
//!   by default). [`RflexFaults`] injects line faults on demand:
//!   garbage, bad checksums, truncated frames, noise both ways, a stalled output, a
//!   forgotten sonar run, a brake that engages, a pulled and replugged cable; a
//!   [`FaultPlan`] (`mage emulate --faults`) injects them at planned moments.
//! - [`Vcc4Emulator`]: the camera head of vcc4.md §8, which lives with its driver in
//!   `mage-ptz` and is re-exported here.
//! - [`EmulatedCamera`]: the simulated camera, rendered from the robot's true pose and the
//!   virtual VC-C4's angles ([`Vcc4Angles`]) with the rings the dispenser laid, its
//!   frames served on a Unix socket in `mage_ptz::socket`'s format (`mage robot --camera
//!   unix:PATH`).
//! - [`Pty`]: a pseudo-terminal to serve either on, for `mage emulate` and `mage robot`.
//!   Tests join driver and emulator with a `tokio::io::duplex` pipe instead.
//!
//! ```text
//!   RflexBase ──command frames──▶ RflexEmulator ──MotionCommand──▶ Simulation ──▶ World
//!             ◀──report frames───       │  ◀──── readings, odometry, truth ──────┘
//!                                       └── GroundTruth (watch), ControllerStatus (watch)
//! ```
//!
//! Time comes from `tokio::time`: under a paused runtime minutes of protocol run in
//! seconds, and the seed fixes the world's noise and the faults alike.

mod camera;
mod faults;
mod line;
mod plan;
mod pty;
mod rflex;
mod wire;

pub use camera::{CameraServeStats, EmulatedCamera, HeadAngleSource, HeadAngles, Vcc4Angles};
pub use faults::{FaultCounters, FaultRates, RflexFaults};
pub use line::{BITS_PER_BYTE, CHUNK_BYTES, StreamCounts};
pub use mage_ptz::emulator::{Camera as Vcc4Camera, Emulator as Vcc4Emulator};
pub use plan::{FaultKind, FaultPlan, FaultPlanError, FaultSpecProblem, PlannedFault};
pub use pty::{Pty, PtyError};
pub use rflex::{
    ControllerOptions, ControllerStatus, DispenserOutput, JoystickState, ProtocolErrorCounts,
    RflexEmulator, RflexHandle, TimingMark,
};
pub use wire::ProtocolError;
