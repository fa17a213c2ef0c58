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
pub use driver::{ByteStream, DioError, DioPulse, RflexBase};
pub use frame::{Frame, MAX_PAYLOAD_BYTES, PayloadTooLong, port};
pub use message::{
    Axis, AxisVelocity, Command, DioKind, DioOutput, DioReport, DioSpecError, IrBank, IrReport,
    MessageError, MotorReport, RUN_MODE_OFF, RUN_MODE_ON, Report, SonarEcho, SonarReport,
    escape_free_below, escape_free_nearest, opcode,
};
pub use odometry::OdometryIntegrator;
pub use profile::{
    BUILTIN_PROFILES, BatteryConfig, BodyConfig, BumperConfig, BumperRingConfig, BumperStyle,
    DioConfig, IrConfig, LinkConfig, MotionConfig, OdometryConfig, ProfileError, RflexProfile,
    RingConfig, SonarConfig,
};
pub use serial::open_serial;
