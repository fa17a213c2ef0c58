//! # mage-rflex: the RWI rFlex base
//!
//! The rFlex is the motion and sensor controller of RWI's Magellan Pro, Magellan II and
//! B21r. This crate speaks its serial protocol, as reverse-engineered in
//! `shared/protocols/rflex.md`, and is the only place in mage that knows it exists.
//!
//! - **Codec** (no I/O): [`Frame`] (`1B 02 | port id opcode N | payload | XOR | 1B 03`),
//!   typed host→controller [`Command`]s and controller→host [`Report`]s, and the receive
//!   state machine [`Decoder`], which takes bytes in chunks of any size, finds frames
//!   in garbage, copes with controllers that stuff `1B` as `1B 00` and with those that do
//!   not ([`Stuffing`]), and counts what it rejects ([`DecoderStats`]).
//! - **Profiles**: [`RflexProfile`], the per-robot constants (`magellan-pro`, `magellan`,
//!   `b21r`) as TOML files in `profiles/`, with the [`mage_robot::RobotProfile`] derived
//!   from them for the layers above.
//! - **Driver**: [`RflexBase`], a [`mage_robot::BaseDriver`] over any async byte stream,
//!   or over a serial port that it reopens when the link is lost.
//!
//! ## The streams
//!
//! The driver asks the controller for each stream on its own (rflex.md §4): odometry,
//! bumper (DIO) reports, the sonar ring, and the IR ring where it is calibrated, in its
//! init sequence; the status (battery, brake) by a SYS_STATUS request it repeats every
//! `battery.status_period_ms`. Each report lands in its slot of
//! [`mage_robot::RobotState`], and each stream's pace in `RobotState::streams`. On
//! request it also:
//!
//! - pulses digital outputs ([`RflexBase::with_digital_outputs`], DIO_SET), for a ring
//!   dispenser;
//! - polls the on-board joystick ([`RflexBase::with_joystick`]): a JSTK_GET_STATE
//!   request (port 3, opcode 0, no payload: `1B 02 03 00 00 00 03 1B 03`, §6.4) every
//!   period, written between the velocity pairs with the command gap, and each 13-byte
//!   reply (timestamp, x, y, buttons, §3.3) published as `RobotState::joystick`, stamped
//!   at its arrival. The replies count in the line's [`budget`]. How the raw axes read is
//!   the profile's `[joystick]` table ([`mage_robot::JoystickScale`]). Without it no
//!   request goes out and `RobotState::joystick` stays `None`.
//!
//! A reply or report whose payload does not have its layout's length (a short joystick
//! reply among them) is dropped and counted in the link's health
//! (`frames_bad_length`), never acted on.
//!
//! `mage robot` runs the driver on a real port; `mage-sim`'s `RflexEmulator` is a virtual
//! controller that answers it byte for byte from the simulator, for end-to-end tests and
//! `mage emulate`.
//!
//! ## Where it sits
//!
//! ```text
//!  serial port ──bytes──▶ Decoder ──Frame──▶ Report ──▶ RobotState (watch) ──▶ layers
//!  serial port ◀──bytes── Command ◀── velocity pair ◀── MotionCommand ◀── reactive
//! ```
//!
//! ## The one decision worth arguing
//!
//! The sources disagree on whether the controller stuffs a literal `0x1B` inside a frame
//! as `1B 00` (§2.2): the ROS reader un-stuffs, Player reads by the length byte and
//! drops what does not fit. Rather than choose, the decoder by default tries the stuffed
//! reading and then the verbatim one, and accepts whichever yields a frame of the
//! announced length with a good checksum. Where the sources disagree on other numbers
//! (stream periods, scale factors, IR calibration), the profile holds the choice.
//!
//! ```
//! use mage_rflex::{Command, Decoder, Report, RflexProfile};
//! let profile = RflexProfile::load("magellan-pro")?;
//! let [translation, rotation] = profile.velocity_commands(0.2, 0.3);
//! let mut wire = Vec::new();
//! for axis in [translation, rotation] {
//!     Command::SetVelocity(axis).to_frame().write_to(&mut wire, false);
//! }
//! assert_eq!(wire.len(), 2 * 23);
//! let mut decoder = Decoder::default();
//! decoder.push(&wire);
//! let echoed: Vec<_> = decoder.frames().map(|frame| Command::from_frame(&frame.unwrap())).collect();
//! assert_eq!(echoed, [Ok(Command::SetVelocity(translation)), Ok(Command::SetVelocity(rotation))]);
//! # let _ = Report::from_frame;
//! # Ok::<(), mage_rflex::ProfileError>(())
//! ```

pub mod budget;
pub mod calibrate;
mod decoder;
mod driver;
mod frame;
mod liveness;
mod message;
mod odometry;
mod profile;
#[cfg(test)]
mod properties;
mod serial;

pub use decoder::{Decoder, DecoderStats, FrameError, Stuffing};
pub use driver::{ByteStream, DioError, DioPulse, MIN_JOYSTICK_PERIOD, RflexBase};
pub use frame::{Frame, MAX_PAYLOAD_BYTES, PayloadTooLong, port};
pub use message::{
    Axis, AxisVelocity, Command, DioKind, DioOutput, DioReport, DioSpecError, IrBank, IrReport,
    MessageError, MotorReport, RUN_MODE_OFF, RUN_MODE_ON, Report, SonarEcho, SonarReport,
    escape_free_below, escape_free_nearest, opcode,
};
pub use odometry::OdometryIntegrator;
pub use profile::{
    BUILTIN_PROFILES, BatteryConfig, BodyConfig, BumperConfig, BumperRingConfig, BumperStyle,
    DioConfig, IrConfig, JoystickSection, LinkConfig, MotionConfig, OdometryConfig, ProfileError,
    RflexProfile, RingConfig, SonarConfig,
};
pub use serial::open_serial;
