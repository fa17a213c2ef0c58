//! A virtual VC-C4 (vcc4.md §8): the power-on state, host mode, pedestal initialise,
//! pan and tilt at the set speeds (8–800 and 8–622 pulses/s, both axes together), zoom at
//! its speed level, home at top speed, all in tokio time; the check order mode → command
//! → parameter → busy; the device number (a frame for another device gets no answer,
//! §2.1); `FA` termination notifications when they are on (§2.4, `00 94 31`) and a
//! type-2 command ends, none for a move cut short by a stop; and faults a test switches
//! on (busy answers, silence, noise).
//!
//! It reads commands and writes answers with a codec of its own (module `wire`, from the
//! notes' framing and command tables), not the driver's `crate::codec`, so that a bug in
//! the driver's encoder or decoder shows up as a disagreement instead of passing both
//! ways. What it received is recorded in the driver's vocabulary ([`Command`]) for tests
//! to compare with what the driver meant to send.
//!
//! The driver's tests run it over an in-memory pipe; `mage-sim` serves it on a
//! pseudo-terminal for `mage emulate`. It answers any `AsyncRead + AsyncWrite` stream.

use crate::codec::{Axis, Command, CommandError};
use crate::units::CountRange;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::time::{Instant, sleep, sleep_until};

/// The camera answers about 10 ms after a command (§8).
pub const ANSWER_DELAY: Duration = Duration::from_millis(10);
pub const INITIALISE_DURATION: Duration = Duration::from_secs(3);
/// The programmer's manual's example unit.
pub const ZOOM_MAX: u16 = 2145;
/// [inferred] Wide to tele in 2.5 s at speed level 7; level n takes 8/(n+1) times longer.
const ZOOM_FULL_RANGE_AT_TOP_SPEED: Duration = Duration::from_millis(2500);
const PAN_SPEED_MAX: u16 = 800;
const TILT_SPEED_MAX: u16 = 622;
/// Commands kept in [`Camera::received`]; older ones are dropped.
const RECEIVED_KEPT: usize = 4096;
/// The camera's own device number: with cascade off the only one there is (§2.1).
const DEVICE: u8 = 0;

/// The answer's error flag byte (§2.2): busy is set with every other error.
mod flags {
    pub(super) const OK: u8 = 0x00;
    pub(super) const BUSY: u8 = 0x10;
    pub(super) const COMMAND_ERROR: u8 = 0x30;
    pub(super) const PARAMETER_ERROR: u8 = 0x50;
    pub(super) const MODE_ERROR: u8 = 0x90;
}

/// One axis moving at constant speed from `from` to `to`, starting at `start`.
#[derive(Debug, Clone, Copy)]
struct Motion {
    from: f64,
    to: f64,
    start: Instant,
    speed_per_s: f64,
}

impl Motion {
    fn still(at: f64) -> Self {
        Self {
            from: at,
            to: at,
            start: Instant::now(),
            speed_per_s: 1.0,
        }
    }

    fn position(&self, now: Instant) -> f64 {
        let travelled = self.speed_per_s * (now - self.start).as_secs_f64();
        let distance = self.to - self.from;
        if travelled >= distance.abs() {
            self.to
        } else {
            self.from + travelled * distance.signum()
        }
    }

    fn moving(&self, now: Instant) -> bool {
        self.position(now) != self.to
    }

    /// When the axis reaches its target.
    fn arrives_at(&self) -> Instant {
        let distance = (self.to - self.from).abs();
        self.start + Duration::from_secs_f64(distance / self.speed_per_s)
    }

    fn go(&mut self, to: f64, speed_per_s: f64, now: Instant) {
        *self = Self {
            from: self.position(now),
            to,
            start: now,
            speed_per_s,
        };
    }

    fn stop(&mut self, now: Instant) {
        *self = Self::still(self.position(now).round());
    }
}

/// A termination notification waiting for its command to finish (§2.4).
#[derive(Debug, Clone)]
struct PendingNotification {
    at: Instant,
    /// What a stop cancels: the pedestal's moves or the zoom's.
    pedestal: bool,
    frame: Vec<u8>,
}

/// What the camera believes, and what the test can see and change.
#[derive(Debug)]
pub struct Camera {
    pub host_mode: bool,
    pub initialised: bool,
    initialising_until: Option<Instant>,
    pan: Motion,
    tilt: Motion,
    zoom: Motion,
    pan_speed: f64,
    tilt_speed: f64,
    zoom_level: u8,
    pub tilt_range: CountRange,
    /// Termination notifications on (`00 94 31`); off at power-on (§3.1).
    pub notifications: bool,
    pending: Vec<PendingNotification>,
    /// Every command received, in order, typed when it parsed.
    pub received: Vec<Result<Command, CommandError>>,
    /// Frames dropped unanswered: addressed to another device number, or not a
    /// command frame at all.
    pub ignored_frames: u64,
    /// `FA` frames sent.
    pub notifications_sent: u64,
    /// Answer the next this-many commands busy, whatever they are.
    pub busy_answers: u32,
    /// Answer nothing (a cable without RTS, or a dead camera).
    pub mute: bool,
    /// Send garbage bytes before every answer.
    pub noisy: bool,
    /// The pedestal is the inverse (ceiling) model: its hardware ranges are ±170° pan and
    /// −90° … +10° tilt (PM §11.19–11.22).
    pub inverse_mount: bool,
}

impl Camera {
    fn power_on() -> Self {
        Self {
            host_mode: false,
            initialised: false,
            initialising_until: None,
            // Wherever the head was left.
            pan: Motion::still(120.0),
            tilt: Motion::still(-40.0),
            zoom: Motion::still(0.0),
            pan_speed: f64::from(PAN_SPEED_MAX),
            tilt_speed: f64::from(TILT_SPEED_MAX),
            zoom_level: 7,
            tilt_range: CountRange::TILT_POWER_ON,
            notifications: false,
            pending: Vec::new(),
            received: Vec::new(),
            ignored_frames: 0,
            notifications_sent: 0,
            busy_answers: 0,
            mute: false,
            noisy: false,
            inverse_mount: false,
        }
    }

    pub fn pan_tilt(&self) -> (f64, f64) {
        let now = Instant::now();
        (self.pan.position(now), self.tilt.position(now))
    }

    /// The zoom position now, in counts.
    pub fn zoom(&self) -> f64 {
        self.zoom.position(Instant::now())
    }

    fn zoom_counts_per_s(&self) -> f64 {
        let full_range_s =
            ZOOM_FULL_RANGE_AT_TOP_SPEED.as_secs_f64() * 8.0 / (f64::from(self.zoom_level) + 1.0);
        f64::from(ZOOM_MAX) / full_range_s
    }

    pub fn commands(&self) -> Vec<Command> {
        self.received.iter().filter_map(|c| c.ok()).collect()
    }

    fn initialising(&mut self, now: Instant) -> bool {
        match self.initialising_until {
            Some(until) if now >= until => {
                self.initialising_until = None;
                self.initialised = true;
                self.pan = Motion::still(0.0);
                self.tilt = Motion::still(0.0);
                false
            }
            Some(_) => true,
            None => false,
        }
    }

    fn start_initialise(&mut self, now: Instant) -> Instant {
        let until = now + INITIALISE_DURATION;
        self.initialising_until = Some(until);
        until
    }

    /// The operation status bits of §3.6.
    fn status_bits(&mut self, now: Instant) -> u32 {
        let initialising = self.initialising(now);
        let mut bits = 0;
        let mut set = |bit: u32, on: bool| {
            if on {
                bits |= 1 << bit;
            }
        };
        set(18, !self.host_mode);
        set(4, !self.initialised);
        set(9, initialising || self.pan.moving(now));
        set(11, initialising || self.tilt.moving(now));
        set(7, self.zoom.moving(now));
        bits
    }

    /// When the running pan/tilt move ends.
    fn pedestal_arrives_at(&self) -> Instant {
        self.pan.arrives_at().max(self.tilt.arrives_at())
    }

    /// A notification for this command at `at`, if notifications were on when it came.
    fn notify_at(&mut self, at: Instant, pedestal: bool, code: u16, parameters: &[u8]) {
        if self.notifications {
            let mut frame = Vec::with_capacity(parameters.len() + 6);
            wire::notification(DEVICE, code, parameters, &mut frame);
            self.pending.push(PendingNotification {
                at,
                pedestal,
                frame,
            });
        }
    }

    /// The notifications due by `now`, in order, taken out of the queue.
    fn due_notifications(&mut self, now: Instant) -> Vec<u8> {
        let mut due = Vec::new();
        self.pending.sort_by_key(|pending| pending.at);
        while self.pending.first().is_some_and(|first| first.at <= now) {
            let pending = self.pending.remove(0);
            // Notifications need host RTS like answers do (§2.4).
            if !self.mute {
                self.notifications_sent += 1;
                due.extend(pending.frame);
            }
        }
        due
    }

    fn next_notification_at(&self) -> Option<Instant> {
        self.pending.iter().map(|pending| pending.at).min()
    }

    /// The answer to one command frame (its code and raw parameters), appended to `out`.
    fn answer(&mut self, code: u16, parameters: &[u8], out: &mut Vec<u8>) {
        let parsed = wire::parse_command(code, parameters);
        if self.received.len() >= RECEIVED_KEPT {
            self.received.drain(..RECEIVED_KEPT / 2);
        }
        self.received.push(parsed);
        let reject = |flags, out: &mut Vec<u8>| wire::answer(DEVICE, flags, &[], out);
        let command = match parsed {
            Ok(command) => command,
            Err(CommandError::Unknown(_)) => return reject(flags::COMMAND_ERROR, out),
            Err(CommandError::BadParameters(_)) => {
                return reject(flags::PARAMETER_ERROR, out);
            }
        };
        if self.busy_answers > 0 {
            self.busy_answers -= 1;
            return reject(flags::BUSY, out);
        }
        let now = Instant::now();
        let initialising = self.initialising(now);
        let status_request = matches!(
            command,
            Command::OperationStatusRequest | Command::ExtendedStatusRequest
        );
        let host_command = matches!(
            command,
            Command::HostControlMode | Command::LocalControlMode
        );
        if !self.host_mode && !status_request && !host_command {
            return reject(flags::MODE_ERROR, out);
        }
        let needs_pedestal = matches!(
            command,
            Command::PanTiltAbsolute { .. } | Command::PanTiltPositionRequest | Command::Home
        );
        if needs_pedestal && !self.initialised && !initialising {
            self.start_initialise(now);
            return reject(flags::MODE_ERROR, out);
        }
        let pedestal_busy = matches!(
            command,
            Command::PanTiltAbsolute { .. }
                | Command::PanTiltPositionRequest
                | Command::PanTiltStop
                | Command::Home
                | Command::PedestalInitialise(_)
        );
        if initialising && pedestal_busy {
            return reject(flags::BUSY, out);
        }
        let mut status = Vec::new();
        match command {
            Command::HostControlMode => self.host_mode = true,
            Command::LocalControlMode => self.host_mode = false,
            Command::TerminationNotification { on } => self.notifications = on,
            Command::CameraPower { .. } => {
                // The camera section's power is not modelled: it is done at once.
                self.notify_at(now, false, code, parameters);
            }
            Command::PedestalInitialise(_) => {
                let until = self.start_initialise(now);
                self.notify_at(until, true, code, parameters);
            }
            Command::PanSpeed { pulses_per_s } | Command::TiltSpeed { pulses_per_s } => {
                let pan = matches!(command, Command::PanSpeed { .. });
                let max = if pan { PAN_SPEED_MAX } else { TILT_SPEED_MAX };
                if !(8..=max).contains(&pulses_per_s) {
                    return reject(flags::PARAMETER_ERROR, out);
                }
                if pan {
                    self.pan_speed = f64::from(pulses_per_s);
                } else {
                    self.tilt_speed = f64::from(pulses_per_s);
                }
            }
            Command::MovableRange {
                axis: Axis::Tilt,
                range,
            } => {
                let hardware = CountRange::tilt_hardware(self.inverse_mount);
                if range.min_counts > range.max_counts
                    || !hardware.contains(range.min_counts)
                    || !hardware.contains(range.max_counts)
                {
                    return reject(flags::PARAMETER_ERROR, out);
                }
                self.tilt_range = range;
            }
            Command::MovableRange {
                axis: Axis::Pan, ..
            } => {}
            Command::MovableRangeRequest { axis } => {
                let range = match axis {
                    Axis::Pan => CountRange::pan_hardware(self.inverse_mount),
                    Axis::Tilt => self.tilt_range,
                };
                wire::push_counts(&mut status, range.min_counts);
                wire::push_counts(&mut status, range.max_counts);
            }
            Command::PanTiltAbsolute {
                pan_counts,
                tilt_counts,
            } => {
                if self.pan.moving(now) || self.tilt.moving(now) {
                    return reject(flags::BUSY, out);
                }
                if !CountRange::pan_hardware(self.inverse_mount).contains(pan_counts)
                    || !self.tilt_range.contains(tilt_counts)
                {
                    return reject(flags::PARAMETER_ERROR, out);
                }
                self.pan.go(f64::from(pan_counts), self.pan_speed, now);
                self.tilt.go(f64::from(tilt_counts), self.tilt_speed, now);
                let at = self.pedestal_arrives_at();
                self.notify_at(at, true, code, parameters);
            }
            Command::PanTiltPositionRequest => {
                let (pan, tilt) = self.pan_tilt();
                wire::push_counts(&mut status, pan.round() as i16);
                wire::push_counts(&mut status, tilt.round() as i16);
            }
            Command::PanTiltStop => {
                self.pan.stop(now);
                self.tilt.stop(now);
                // A move cut short is not announced (§2.4).
                self.pending.retain(|pending| !pending.pedestal);
            }
            Command::ZoomPosition { counts } => {
                if self.zoom.moving(now) {
                    return reject(flags::BUSY, out);
                }
                if counts > ZOOM_MAX {
                    return reject(flags::PARAMETER_ERROR, out);
                }
                let speed = self.zoom_counts_per_s();
                self.zoom.go(f64::from(counts), speed, now);
                let at = self.zoom.arrives_at();
                self.notify_at(at, false, code, parameters);
            }
            Command::ZoomSpeed { level } => {
                if level > 7 {
                    return reject(flags::PARAMETER_ERROR, out);
                }
                self.zoom_level = level;
            }
            Command::Home => {
                if self.pan.moving(now) || self.tilt.moving(now) {
                    return reject(flags::BUSY, out);
                }
                // Home runs at the top speeds, whatever speeds are set (PM §11.10).
                self.pan.go(0.0, f64::from(PAN_SPEED_MAX), now);
                self.tilt.go(0.0, f64::from(TILT_SPEED_MAX), now);
                let at = self.pedestal_arrives_at();
                self.notify_at(at, true, code, parameters);
            }
            Command::ZoomPositionRequest => {
                let counts = self.zoom.position(now).round() as u16;
                wire::push_hex(&mut status, u32::from(counts), 4);
            }
            Command::ZoomMaxRequest => wire::push_hex(&mut status, u32::from(ZOOM_MAX), 4),
            Command::ZoomStop => {
                self.zoom.stop(now);
                self.pending.retain(|pending| pending.pedestal);
            }
            Command::OperationStatusRequest => {
                wire::push_hex(&mut status, self.status_bits(now) & 0xFFF, 3);
            }
            Command::ExtendedStatusRequest => {
                wire::push_hex(&mut status, self.status_bits(now), 5);
            }
        }
        wire::answer(DEVICE, flags::OK, &status, out);
    }
}

/// The camera's own reading and writing of the wire format (vcc4.md §2, §3): commands
/// `FF 30 3X CH CL <parameters> EF`, answers `FE 30 3X E0 E1 <status> EF`, notifications
/// `FA 30 3X CH CL <parameters> EF`; numbers in fixed-width upper-case ASCII hex.
mod wire {
    use crate::codec::{Axis, Command, CommandError, InitialiseMode};
    use crate::units::CountRange;

    const COMMAND_HEADER: u8 = 0xFF;
    const ANSWER_HEADER: u8 = 0xFE;
    const NOTIFICATION_HEADER: u8 = 0xFA;
    const END_MARK: u8 = 0xEF;
    /// Any byte from here up starts a frame; none occurs inside one (§2.1).
    const FIRST_HEADER: u8 = 0xF8;
    /// Longer than any VC-C4 frame (15 bytes at most); a frame past it is garbage.
    const MAX_FRAME: usize = 32;
    /// A position code is 0x8000 + the signed count (§3.4).
    const HOME_CODE: i32 = 0x8000;

    /// One command frame as the camera received it.
    #[derive(Debug, Clone, PartialEq, Eq)]
    pub struct Received {
        /// The device number, `'0'`–`'9'` after the `'0'`; `None` when the two device
        /// bytes are not a device number at all.
        pub device: Option<u8>,
        pub code: u16,
        pub parameters: Vec<u8>,
    }

    /// Collects frames from a byte stream: a header byte starts one (dropping any
    /// unfinished one), `EF` ends it.
    #[derive(Debug, Default)]
    pub struct Reader {
        frame: Option<Vec<u8>>,
    }

    impl Reader {
        /// One byte in; a whole frame out when it ends one.
        pub fn push(&mut self, byte: u8) -> Option<Vec<u8>> {
            if byte >= FIRST_HEADER {
                self.frame = Some(vec![byte]);
                return None;
            }
            let frame = self.frame.as_mut()?;
            frame.push(byte);
            if byte == END_MARK {
                return self.frame.take();
            }
            if frame.len() >= MAX_FRAME {
                self.frame = None;
            }
            None
        }
    }

    /// A command frame's parts; `None` for anything else (an answer or notification
    /// header, or a frame too short to hold a command code).
    #[must_use]
    pub fn parse_frame(frame: &[u8]) -> Option<Received> {
        let [COMMAND_HEADER, high, low, code_high, code_low, rest @ ..] = frame else {
            return None;
        };
        let (&END_MARK, parameters) = rest.split_last()? else {
            return None;
        };
        let device = (*high == b'0' && low.is_ascii_digit()).then(|| low - b'0');
        Some(Received {
            device,
            code: u16::from_be_bytes([*code_high, *code_low]),
            parameters: parameters.to_vec(),
        })
    }

    /// Upper-case hex digits only: lower case is a parameter error (§2.1 [I]).
    fn hex(digits: &[u8]) -> Option<u32> {
        if digits.is_empty() || digits.len() > 8 {
            return None;
        }
        digits.iter().try_fold(0_u32, |value, &digit| {
            let nibble = match digit {
                b'0'..=b'9' => digit - b'0',
                b'A'..=b'F' => digit - b'A' + 10,
                _ => return None,
            };
            Some(value << 4 | u32::from(nibble))
        })
    }

    /// A 4-digit position code as signed counts.
    fn counts(digits: &[u8]) -> Option<i16> {
        if digits.len() != 4 {
            return None;
        }
        i16::try_from(i32::try_from(hex(digits)?).ok()? - HOME_CODE).ok()
    }

    /// The command a code and its parameters spell (the subset of §3 the emulator
    /// models), in the driver's vocabulary, so that tests can compare what arrived with
    /// what the driver meant.
    ///
    /// # Errors
    /// [`CommandError::Unknown`] for a code it does not model; `BadParameters` for a
    /// known code with parameters of the wrong length, selector or digits.
    pub fn parse_command(code: u16, parameters: &[u8]) -> Result<Command, CommandError> {
        let bad = CommandError::BadParameters(code);
        let switch = |on: fn(bool) -> Command| match parameters {
            b"0" => Ok(on(false)),
            b"1" => Ok(on(true)),
            _ => Err(bad),
        };
        let speed = |digits: &[u8]| match digits.len() {
            3 => hex(digits)
                .and_then(|value| u16::try_from(value).ok())
                .ok_or(bad),
            _ => Err(bad),
        };
        let pair = |digits: &[u8]| match digits.len() {
            8 => Ok((
                counts(&digits[..4]).ok_or(bad)?,
                counts(&digits[4..]).ok_or(bad)?,
            )),
            _ => Err(bad),
        };
        let axis = |selector: u8| match selector {
            b'0' => Ok(Axis::Pan),
            b'1' => Ok(Axis::Tilt),
            _ => Err(bad),
        };
        match code {
            0x0090 => switch(|local| {
                if local {
                    Command::LocalControlMode
                } else {
                    Command::HostControlMode
                }
            }),
            0x00A0 => switch(|on| Command::CameraPower { on }),
            0x0094 => switch(|on| Command::TerminationNotification { on }),
            0x0058 => switch(|second| {
                Command::PedestalInitialise(if second {
                    InitialiseMode::ReturnToPrevious
                } else {
                    InitialiseMode::EndAtHome
                })
            }),
            0x0057 if parameters.is_empty() => Ok(Command::Home),
            0x0050 => Ok(Command::PanSpeed {
                pulses_per_s: speed(parameters)?,
            }),
            0x0051 => Ok(Command::TiltSpeed {
                pulses_per_s: speed(parameters)?,
            }),
            0x0062 => {
                let (pan_counts, tilt_counts) = pair(parameters)?;
                Ok(Command::PanTiltAbsolute {
                    pan_counts,
                    tilt_counts,
                })
            }
            0x0063 if parameters.is_empty() => Ok(Command::PanTiltPositionRequest),
            // Only the stop of `00 53`; continuous moves are not modelled.
            0x0053 if parameters == b"0" => Ok(Command::PanTiltStop),
            0x0064 => match parameters {
                [selector, digits @ ..] => {
                    let (min_counts, max_counts) = pair(digits)?;
                    Ok(Command::MovableRange {
                        axis: axis(*selector)?,
                        range: CountRange {
                            min_counts,
                            max_counts,
                        },
                    })
                }
                [] => Err(bad),
            },
            0x0065 => match parameters {
                [selector] => Ok(Command::MovableRangeRequest {
                    axis: axis(*selector)?,
                }),
                _ => Err(bad),
            },
            0x00B3 => match parameters.len() {
                4 => Ok(Command::ZoomPosition {
                    counts: hex(parameters)
                        .and_then(|value| u16::try_from(value).ok())
                        .ok_or(bad)?,
                }),
                _ => Err(bad),
            },
            0x00B4 => match parameters {
                b"0" => Ok(Command::ZoomPositionRequest),
                b"3" => Ok(Command::ZoomMaxRequest),
                [b'1', level] => Ok(Command::ZoomSpeed {
                    level: hex(&[*level])
                        .and_then(|value| u8::try_from(value).ok())
                        .ok_or(bad)?,
                }),
                _ => Err(bad),
            },
            0x00A2 if parameters == b"0" => Ok(Command::ZoomStop),
            0x0086 => match parameters {
                b"" => Ok(Command::OperationStatusRequest),
                b"0" => Ok(Command::ExtendedStatusRequest),
                _ => Err(bad),
            },
            0x0057 | 0x0063 | 0x0053 | 0x00A2 => Err(bad),
            _ => Err(CommandError::Unknown(code)),
        }
    }

    /// Appends `value` as `digits` upper-case hex digits (the low ones, if it is wider).
    pub fn push_hex(out: &mut Vec<u8>, value: u32, digits: u32) {
        for shift in (0..digits).rev() {
            let nibble = (value >> (4 * shift)) & 0xF;
            out.push(b"0123456789ABCDEF"[nibble as usize]);
        }
    }

    /// Appends a position code: 0x8000 + counts, 4 digits.
    pub fn push_counts(out: &mut Vec<u8>, counts: i16) {
        let code = HOME_CODE + i32::from(counts);
        push_hex(out, code.cast_unsigned(), 4);
    }

    fn push_device(out: &mut Vec<u8>, device: u8) {
        out.extend_from_slice(&[b'0', b'0' + device.min(9)]);
    }

    /// An answer: `FE`, the device, the error flag in two digits, the status digits
    /// (only when the flag is clear: an error answer is always 6 bytes, §2.2), `EF`.
    pub fn answer(device: u8, flags: u8, status: &[u8], out: &mut Vec<u8>) {
        out.push(ANSWER_HEADER);
        push_device(out, device);
        push_hex(out, u32::from(flags), 2);
        if flags == 0 {
            out.extend_from_slice(status);
        }
        out.push(END_MARK);
    }

    /// A termination notification: `FA`, the device, the command code and the
    /// parameters it was given, `EF` (§2.4).
    pub fn notification(device: u8, code: u16, parameters: &[u8], out: &mut Vec<u8>) {
        out.push(NOTIFICATION_HEADER);
        push_device(out, device);
        out.extend_from_slice(&code.to_be_bytes());
        out.extend_from_slice(parameters);
        out.push(END_MARK);
    }
}

/// The handle on a running emulator: its camera, to look at and to fault.
#[derive(Debug, Clone)]
pub struct Emulator {
    camera: Arc<Mutex<Camera>>,
}

impl Emulator {
    /// Starts an emulator answering on `stream`, in the power-on state, as a tokio task
    /// that ends when the stream does.
    pub fn spawn(mut stream: impl AsyncRead + AsyncWrite + Unpin + Send + 'static) -> Self {
        let camera = Arc::new(Mutex::new(Camera::power_on()));
        let shared = Arc::clone(&camera);
        tokio::spawn(async move {
            let mut reader = wire::Reader::default();
            let mut buffer = [0_u8; 64];
            let mut out = Vec::new();
            loop {
                let notify_at = lock(&shared).next_notification_at();
                let far = Instant::now() + Duration::from_secs(3600);
                let len = tokio::select! {
                    biased;
                    () = sleep_until(notify_at.unwrap_or(far)), if notify_at.is_some() => {
                        let due = lock(&shared).due_notifications(Instant::now());
                        if !due.is_empty() && stream.write_all(&due).await.is_err() {
                            return;
                        }
                        continue;
                    }
                    read = stream.read(&mut buffer) => match read {
                        Ok(0) | Err(_) => return,
                        Ok(len) => len,
                    },
                };
                let frames: Vec<_> = buffer[..len]
                    .iter()
                    .filter_map(|&byte| reader.push(byte))
                    .collect();
                for frame in frames {
                    let received = wire::parse_frame(&frame);
                    let Some(received) = received.filter(|r| r.device == Some(DEVICE)) else {
                        // Another device's command, or no command: silence (§2.1).
                        lock(&shared).ignored_frames += 1;
                        continue;
                    };
                    out.clear();
                    let (mute, noisy) = {
                        let mut camera = lock(&shared);
                        camera.answer(received.code, &received.parameters, &mut out);
                        (camera.mute, camera.noisy)
                    };
                    if mute {
                        continue;
                    }
                    sleep(ANSWER_DELAY).await;
                    if noisy {
                        // A stray header and junk, then the answer in two pieces.
                        let _ = stream.write_all(&[0x13, 0xFE, 0x30, 0x37]).await;
                    }
                    let (head, tail) = out.split_at(out.len() / 2);
                    if stream.write_all(head).await.is_err() {
                        return;
                    }
                    sleep(Duration::from_millis(2)).await;
                    if stream.write_all(tail).await.is_err() {
                        return;
                    }
                }
            }
        });
        Self { camera }
    }

    pub fn camera(&self) -> MutexGuard<'_, Camera> {
        lock(&self.camera)
    }
}

fn lock(camera: &Mutex<Camera>) -> MutexGuard<'_, Camera> {
    camera
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

#[cfg(test)]
mod tests {
    //! The camera's own codec and behaviour, byte for byte against vcc4.md's examples,
    //! from a raw host (no driver codec on either side).

    use super::*;
    use tokio::io::DuplexStream;

    /// A frame from its bytes as the notes spell them.
    fn hex(text: &str) -> Vec<u8> {
        text.split_whitespace()
            .map(|word| u8::from_str_radix(word, 16).expect("a hex byte"))
            .collect()
    }

    async fn send(host: &mut DuplexStream, frame: &str) {
        host.write_all(&hex(frame)).await.expect("written");
    }

    /// Everything the camera sends within `window`.
    async fn heard(host: &mut DuplexStream, window: Duration) -> Vec<u8> {
        let deadline = Instant::now() + window;
        let mut bytes = Vec::new();
        let mut buffer = [0_u8; 256];
        while let Ok(Ok(count)) = tokio::time::timeout_at(deadline, host.read(&mut buffer)).await {
            if count == 0 {
                break;
            }
            bytes.extend_from_slice(&buffer[..count]);
        }
        bytes
    }

    const ACK: &str = "FE 30 30 30 30 EF";

    /// A camera in host mode, initialised, with notifications as asked.
    async fn ready_camera(notifications: bool) -> (DuplexStream, Emulator) {
        let (mut host, camera_end) = tokio::io::duplex(1024);
        let emulator = Emulator::spawn(camera_end);
        send(&mut host, "FF 30 30 00 90 30 EF").await;
        assert_eq!(heard(&mut host, Duration::from_millis(50)).await, hex(ACK));
        if notifications {
            send(&mut host, "FF 30 30 00 94 31 EF").await;
            assert_eq!(heard(&mut host, Duration::from_millis(50)).await, hex(ACK));
        }
        send(&mut host, "FF 30 30 00 58 30 EF").await;
        let mut expected = hex(ACK);
        if notifications {
            expected.extend(hex("FA 30 30 00 58 30 EF"));
        }
        let seen = heard(&mut host, INITIALISE_DURATION + Duration::from_millis(100)).await;
        assert_eq!(seen, expected);
        (host, emulator)
    }

    #[tokio::test(start_paused = true)]
    async fn a_command_for_another_device_number_gets_no_answer() {
        let (mut host, camera_end) = tokio::io::duplex(1024);
        let emulator = Emulator::spawn(camera_end);
        for other in [
            "FF 30 31 00 90 30 EF",
            "FF 30 39 00 86 EF",
            "FF 31 30 00 86 EF",
        ] {
            send(&mut host, other).await;
            assert!(
                heard(&mut host, Duration::from_millis(100))
                    .await
                    .is_empty(),
                "{other}"
            );
        }
        assert!(!emulator.camera().host_mode, "nor is it obeyed");
        assert_eq!(emulator.camera().ignored_frames, 3);
        assert!(emulator.camera().received.is_empty());
        // Its own number, 0, answers: local mode (bit 18), pedestal not initialised
        // (bit 4); the emulator keeps no clock, so PM §15.1's time and date bits stay
        // clear.
        send(&mut host, "FF 30 30 00 86 30 EF").await;
        assert_eq!(
            heard(&mut host, Duration::from_millis(100)).await,
            hex("FE 30 30 30 30 34 30 30 31 30 EF")
        );
    }

    #[tokio::test(start_paused = true)]
    async fn answers_follow_the_notes_byte_tables() {
        let (mut host, _emulator) = ready_camera(false).await;
        // §5.1: pan +30°, tilt −20° (inside the power-on ±30° tilt range).
        send(&mut host, "FF 30 30 00 62 38 31 30 42 37 46 34 45 EF").await;
        assert_eq!(heard(&mut host, Duration::from_millis(50)).await, hex(ACK));
        tokio::time::sleep(Duration::from_secs(1)).await;
        send(&mut host, "FF 30 30 00 63 EF").await;
        assert_eq!(
            heard(&mut host, Duration::from_millis(50)).await,
            hex("FE 30 30 30 30 38 31 30 42 37 46 34 45 EF")
        );
        // §5.3: zoom to 1000 and read it back once there.
        send(&mut host, "FF 30 30 00 B3 30 33 45 38 EF").await;
        assert_eq!(heard(&mut host, Duration::from_millis(50)).await, hex(ACK));
        tokio::time::sleep(Duration::from_secs(3)).await;
        send(&mut host, "FF 30 30 00 B4 30 EF").await;
        assert_eq!(
            heard(&mut host, Duration::from_millis(50)).await,
            hex("FE 30 30 30 30 30 33 45 38 EF")
        );
        // The zoom maximum, 2145 = 0861h. (vcc4.md §3.3 and §7.2 pair 2145 with 085Eh,
        // which is 2142: one of the two is a typo, the manual's or the notes'.)
        send(&mut host, "FF 30 30 00 B4 33 EF").await;
        assert_eq!(
            heard(&mut host, Duration::from_millis(50)).await,
            hex("FE 30 30 30 30 30 38 36 31 EF")
        );
        // The tilt range: the power-on ±30° (7EF5–810B).
        send(&mut host, "FF 30 30 00 65 31 EF").await;
        assert_eq!(
            heard(&mut host, Duration::from_millis(50)).await,
            hex("FE 30 30 30 30 37 45 46 35 38 31 30 42 EF")
        );
        // Errors are 6 bytes: above the tilt range (+40° = 8190), lower-case digits,
        // an unknown code.
        for (frame, answer) in [
            (
                "FF 30 30 00 62 38 30 30 30 38 31 39 30 EF",
                "FE 30 30 35 30 EF",
            ),
            (
                "FF 30 30 00 62 38 31 30 62 37 46 34 65 EF",
                "FE 30 30 35 30 EF",
            ),
            ("FF 30 30 00 99 EF", "FE 30 30 33 30 EF"),
        ] {
            send(&mut host, frame).await;
            assert_eq!(
                heard(&mut host, Duration::from_millis(50)).await,
                hex(answer),
                "{frame}"
            );
        }
    }

    #[tokio::test(start_paused = true)]
    async fn a_finished_move_is_announced_when_notifications_are_on() {
        let (mut host, emulator) = ready_camera(true).await;
        send(&mut host, "FF 30 30 00 62 38 31 30 42 37 46 34 45 EF").await;
        let start = Instant::now();
        assert_eq!(heard(&mut host, Duration::from_millis(50)).await, hex(ACK));
        let mut buffer = [0_u8; 64];
        let count = host.read(&mut buffer).await.expect("the notification");
        // §5.1: max(267/800, 178/622) ≈ 0.33 s from home.
        let took = start.elapsed().as_secs_f64();
        assert!((0.333..0.34).contains(&took), "{took}");
        assert_eq!(
            buffer[..count],
            hex("FA 30 30 00 62 38 31 30 42 37 46 34 45 EF")
        );
        // Home and zoom too, each echoing its own command.
        send(&mut host, "FF 30 30 00 57 EF").await;
        let mut expected = hex(ACK);
        expected.extend(hex("FA 30 30 00 57 EF"));
        assert_eq!(heard(&mut host, Duration::from_secs(1)).await, expected);
        send(&mut host, "FF 30 30 00 B3 30 31 30 30 EF").await;
        let mut expected = hex(ACK);
        expected.extend(hex("FA 30 30 00 B3 30 31 30 30 EF"));
        assert_eq!(heard(&mut host, Duration::from_secs(1)).await, expected);
        assert_eq!(emulator.camera().notifications_sent, 4);
    }

    #[tokio::test(start_paused = true)]
    async fn a_stopped_move_and_a_camera_with_notifications_off_announce_nothing() {
        let (mut host, emulator) = ready_camera(true).await;
        // Pan to −90° (7CE0) takes over a second; stop it half-way.
        send(&mut host, "FF 30 30 00 62 37 43 45 30 38 30 30 30 EF").await;
        assert_eq!(heard(&mut host, Duration::from_millis(500)).await, hex(ACK));
        send(&mut host, "FF 30 30 00 53 30 EF").await;
        assert_eq!(heard(&mut host, Duration::from_secs(2)).await, hex(ACK));
        // Off again: a move ends unannounced.
        send(&mut host, "FF 30 30 00 94 30 EF").await;
        assert_eq!(heard(&mut host, Duration::from_millis(50)).await, hex(ACK));
        send(&mut host, "FF 30 30 00 57 EF").await;
        assert_eq!(heard(&mut host, Duration::from_secs(2)).await, hex(ACK));
        assert_eq!(
            emulator.camera().notifications_sent,
            1,
            "only the initialise"
        );
    }

    #[test]
    fn the_camera_reads_commands_into_the_drivers_vocabulary() {
        use crate::codec::InitialiseMode;
        let cases: [(u16, &[u8], Result<Command, CommandError>); 8] = [
            (0x0090, b"0", Ok(Command::HostControlMode)),
            (
                0x0058,
                b"1",
                Ok(Command::PedestalInitialise(
                    InitialiseMode::ReturnToPrevious,
                )),
            ),
            (0x0050, b"320", Ok(Command::PanSpeed { pulses_per_s: 800 })),
            (
                0x0062,
                b"7E708 05A".as_slice(),
                Err(CommandError::BadParameters(0x0062)),
            ),
            (
                0x0064,
                b"17EF5830E",
                Ok(Command::MovableRange {
                    axis: Axis::Tilt,
                    range: CountRange {
                        min_counts: -267,
                        max_counts: 782,
                    },
                }),
            ),
            (0x00B4, b"17", Ok(Command::ZoomSpeed { level: 7 })),
            (0x0053, b"1", Err(CommandError::BadParameters(0x0053))),
            (0x0087, b"", Err(CommandError::Unknown(0x0087))),
        ];
        for (code, parameters, expected) in cases {
            assert_eq!(
                wire::parse_command(code, parameters),
                expected,
                "{code:04X}"
            );
        }
        let mut reader = wire::Reader::default();
        let frames: Vec<_> = hex("13 FF 30 30 00 FE 30 FF 30 31 00 63 EF")
            .into_iter()
            .filter_map(|byte| reader.push(byte))
            .collect();
        assert_eq!(
            frames
                .iter()
                .filter_map(|f| wire::parse_frame(f))
                .collect::<Vec<_>>(),
            [wire::Received {
                device: Some(1),
                code: 0x0063,
                parameters: Vec::new()
            }]
        );
    }
}
