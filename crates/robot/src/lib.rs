//! # mage-robot: the vocabulary every layer shares
//!
//! This small crate is the one thing every other mage crate depends on. It holds no
//! behaviour of its own, only the words the layers use to talk to each other:
//!
//! - **units and frames**: [`Pose2D`] and [`Velocity2D`] in metres, radians and seconds, in
//!   the frames of ROS REP-103/105 (x forward, y left, angles counter-clockwise; `map`,
//!   `odom`, `base_link`), with conversions to and from nalgebra's [`nalgebra::Isometry2`];
//! - **time**: [`RunClock`] and [`Stamp`], a run's time as a duration since its start,
//!   read from `tokio::time` so a whole run can execute under paused virtual time;
//! - **sensor readings**: [`RangeReading`] (sonar and IR), [`BumperReading`], [`Odometry`],
//!   [`Battery`], [`HeadState`], [`CameraFrame`] and the base's on-board
//!   [`JoystickReading`], each carrying its own timestamp;
//! - **the state vector**: [`RobotState`], the latest of every reading (paper section 3.2:
//!   "new readings simply overwrote old information"), published by the drivers into one
//!   `tokio::sync::watch` channel;
//! - **commands**: [`MotionCommand`] from the reactive layer to a base, [`HeadCommand`] to
//!   a camera head, and [`MotorBias`] from the middle layer to the reactive layer;
//! - **the robot's geometry**: [`RobotProfile`], with the Magellan Pro layout as default;
//! - **the driver seams**: [`BaseDriver`] (rFlex and the simulator implement it),
//!   [`HeadDriver`] (the VC-C4 and the simulated head) and [`RingDispenser`] (the
//!   simulator's, an operator's prompt, a digital output), whose documentation lists what
//!   every implementation MUST guarantee; the dispenser reports in [`DispenserReport`].
//!
//! ## Where it sits
//!
//! ```text
//!   planner ──periods/goals──▶ schemas ──MotorBias──▶ reactive ──MotionCommand──▶ driver
//!      ▲                          ▲                       ▲                         │
//!      └──────────── symbols ─────┴──── RobotState (watch) ┴─────────────────────────┘
//! ```
//!
//! Information flows up through [`RobotState`]; control flows down through
//! [`MotorBias`] and [`MotionCommand`]. Nothing here knows about serial ports.
//!
//! ```
//! use mage_robot::{Pose2D, RobotProfile, RobotState};
//! let profile = RobotProfile::magellan_pro();
//! let state = RobotState::for_profile(&profile);
//! assert_eq!(state.sonar.len(), 16);
//! let start = Pose2D::new(1.0, 2.0, std::f64::consts::FRAC_PI_2);
//! let ahead = start.compose(&Pose2D::new(1.0, 0.0, 0.0));
//! assert!((ahead.x_m - 1.0).abs() < 1e-12 && (ahead.y_m - 3.0).abs() < 1e-12);
//! ```

mod command;
mod driver;
mod geometry;
mod profile;
mod readings;
mod state;
mod time;

pub use command::{HeadCommand, MotionCommand, MotorBias, RingDrop};
pub use driver::{
    BaseDriver, BaseLink, COMMAND_TIMEOUT, DispenserLink, DriverError, HeadDriver, HeadLink,
    RingDispenser, command_is_fresh,
};
pub use geometry::{Pose2D, Velocity2D, normalize_angle};
pub use profile::{
    BatteryThresholds, BumperPanel, CameraAngleModel, CameraMount, JoystickScale, MotionLimits,
    ProfileError, RangeSensorSpec, RobotProfile, TransducerPose,
};
pub use readings::{
    Battery, BumperReading, CameraFrame, DispenserReport, HeadState, LaidRing, Odometry,
    RangeReading,
};
pub use state::{
    JoystickReading, LinkHealth, RobotState, StreamHealth, StreamState, StreamsHealth,
};
pub use time::{RunClock, Stamp};
