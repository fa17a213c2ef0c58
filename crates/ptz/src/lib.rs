//! # mage-ptz: the Canon VC-C4 pan-tilt-zoom head
//!
//! The robot's camera sits on a Canon VC-C4 head that talks a small ASCII-hex protocol
//! over RS-232 (`/work/shared/protocols/vcc4.md`). This crate is its driver and its
//! camera's frames:
//!
//! - **the codec** (no I/O): [`Command`] (typed command messages) with
//!   [`Command::encode`], the incremental [`Decoder`] that turns arbitrary byte chunks
//!   into [`Frame`]s and resynchronises after garbage, [`Answer`]s with their
//!   [`ErrorFlags`] typed into a [`Reply`] by [`Command::interpret`], and the unit
//!   conversions: 0.1125° per count around 0x8000, nearest rounding, a [`Mount`] that
//!   flips both signs for a head hung upside down, and a configurable [`ZoomModel`] from
//!   zoom counts to zoom ratio and field of view (45° wide, 16× optical);
//! - **the driver task** [`Vcc4Head`], a [`mage_robot::HeadDriver`] over any
//!   `AsyncRead + AsyncWrite` stream, with [`Vcc4Head::open_serial`] for a real port at
//!   the configured baud rate, reopened with backoff (250 ms doubling to 5 s) when the
//!   link fails;
//! - **a virtual VC-C4** ([`emulator::Emulator`]) that answers the driver as the camera
//!   would, for tests and for `mage emulate`;
//! - **frames and the head** ([`frames`]): a [`frames::HeadHistory`] of the head states
//!   the driver published, interpolated to a frame's stamp, and
//!   [`frames::publish_frames`], the one loop every camera source publishes its
//!   [`mage_robot::CameraFrame`]s through;
//! - **the frame socket** ([`socket`]): a small binary framing of RGB frames over a local
//!   Unix stream socket (`mage emulate` serves the simulated camera on one), and its
//!   client [`run_socket_camera`] (`mage robot --camera unix:PATH`), which reconnects
//!   with backoff;
//! - **frame capture** (module `capture`, cargo feature `v4l`, off by default): V4L2 frames
//!   (YUYV, UYVY or MJPEG) scaled and published. The pixel conversions it uses
//!   ([`rgb_from_yuyv`], [`rgb_from_uyvy`], [`rgb_from_mjpeg`], [`scale_frame`]) are
//!   always built.
//!
//! ## The one sign convention that changes here
//!
//! The VC-C4 counts pan **positive to the right**; mage (REP-103) counts pan
//! **counter-clockwise positive**, i.e. to the left. The codec speaks camera counts
//! ([`Command::PanTiltAbsolute`] takes them as the camera does); the flip happens in
//! [`pan_counts_from_rep103`] and [`rep103_pan_rad_from_counts`], which the driver uses
//! at the boundary through its [`Mount`]. Tilt is up-positive on both sides, unless the
//! head is mounted upside down (`Vcc4Config::inverted`), when both signs flip.
//!
//! ## Where it sits
//!
//! ```text
//!   schemas ──HeadCommand (watch)──▶ Vcc4Head ──FF … EF──▶ serial ──▶ VC-C4
//!                                       │   ◀──FE … EF──
//!   RobotState (watch) ◀── head, head_link
//! ```
//!
//! The driver keeps exactly one command in flight, waits up to 300 ms for each answer
//! (resending once), retries busy answers (stopping a running move first, since the
//! camera refuses to retarget mid-move), and answers a mode error by running its
//! start-up again: host mode, camera on, pedestal initialise if needed, speeds, the
//! tilt range widened from its ±30° power-on default, and the unit's zoom maximum.
//!
//! ```
//! use mage_ptz::{Command, Decoder, DeviceNumber, Frame, Reply, counts_from_degrees};
//! let mut bytes = Vec::new();
//! Command::PanTiltAbsolute {
//!     pan_counts: counts_from_degrees(30.0),
//!     tilt_counts: counts_from_degrees(-20.0),
//! }
//! .encode(DeviceNumber::SINGLE, &mut bytes)?;
//! assert_eq!(&bytes[5..13], b"810B7F4E");
//!
//! let mut decoder = Decoder::new();
//! let answer = b"\xFE00007E70805A\xEF";
//! for frame in decoder.feed(answer) {
//!     if let Ok(Frame::Answer(answer)) = frame {
//!         let reply = Command::PanTiltPositionRequest.interpret(&answer);
//!         assert_eq!(reply, Ok(Reply::PanTiltPosition { pan_counts: -400, tilt_counts: 90 }));
//!     }
//! }
//! # Ok::<(), mage_ptz::EncodeError>(())
//! ```

#[cfg(feature = "v4l")]
pub mod capture;
mod codec;
mod driver;
pub mod emulator;
pub mod frames;
mod pixels;
mod serial;
pub mod socket;
mod socket_camera;
mod units;

pub use codec::{
    Answer, AnswerError, Axis, Body, Command, CommandError, Decoder, DecoderStats, DeviceNumber,
    EncodeError, ErrorFlags, Frame, FrameError, Frames, InitialiseMode, MAX_FRAME_LEN,
    OperationStatus, Rejection, Reply, encode_answer,
};
pub use driver::{Vcc4Config, Vcc4ConfigError, Vcc4Head};
pub use pixels::{PixelError, rgb_from_mjpeg, rgb_from_uyvy, rgb_from_yuyv, scale_frame};
pub use serial::{SERIAL_BAUD_RATE, SUPPORTED_BAUD_RATES, open_serial_stream, stream_of_port};
pub use socket_camera::{
    CameraError, RECONNECT_BACKOFF_MAX, RECONNECT_BACKOFF_MIN, run_socket_camera,
};
pub use units::{
    CountRange, DEGREES_PER_COUNT, HOME_CODE, Mount, ZoomCurve, ZoomModel, counts_from_degrees,
    counts_of_code, degrees_from_counts, pan_counts_from_rep103, position_code,
    rep103_pan_rad_from_counts, tilt_counts_from_rad, tilt_rad_from_counts,
};
