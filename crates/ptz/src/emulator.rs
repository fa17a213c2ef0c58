//! A virtual VC-C4 (vcc4.md §8): the power-on state, host mode, pedestal initialise,
//! pan and tilt at the set speeds (8–800 and 8–622 pulses/s, both axes together), zoom at
//! its speed level, home at top speed, all in tokio time; the check order mode → command
//! → parameter → busy; and faults a test switches on (busy answers, silence, noise).
//!
//! The driver's tests run it over an in-memory pipe; `mage-sim` serves it on a
//! pseudo-terminal for `mage emulate`. It answers any `AsyncRead + AsyncWrite` stream.

use crate::codec::{
    Axis, Command, CommandError, Decoder, DeviceNumber, ErrorFlags, Frame, OperationStatus, Reply,
    encode_answer,
};
use crate::units::CountRange;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::time::{Instant, sleep};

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
    /// Every command received, in order, typed when it parsed.
    pub received: Vec<Result<Command, CommandError>>,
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
            received: Vec::new(),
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

    fn start_initialise(&mut self, now: Instant) {
        self.initialising_until = Some(now + INITIALISE_DURATION);
    }

    fn status(&mut self, now: Instant) -> OperationStatus {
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
        OperationStatus(bits)
    }

    /// The answer to one command frame, or `None` to stay silent.
    fn answer(&mut self, code: u16, parameters: &[u8], out: &mut Vec<u8>) {
        let parsed = Command::from_wire(code, parameters);
        if self.received.len() >= RECEIVED_KEPT {
            self.received.drain(..RECEIVED_KEPT / 2);
        }
        self.received.push(parsed);
        let device = DeviceNumber::SINGLE;
        let reject = |flags, out: &mut Vec<u8>| encode_answer(device, flags, &[], out);
        let command = match parsed {
            Ok(command) => command,
            Err(CommandError::Unknown(_)) => return reject(ErrorFlags::COMMAND_ERROR, out),
            Err(CommandError::BadParameters(_)) => {
                return reject(ErrorFlags::PARAMETER_ERROR, out);
            }
        };
        if self.busy_answers > 0 {
            self.busy_answers -= 1;
            return reject(ErrorFlags::BUSY, out);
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
            return reject(ErrorFlags::MODE_ERROR, out);
        }
        let needs_pedestal = matches!(
            command,
            Command::PanTiltAbsolute { .. } | Command::PanTiltPositionRequest | Command::Home
        );
        if needs_pedestal && !self.initialised && !initialising {
            self.start_initialise(now);
            return reject(ErrorFlags::MODE_ERROR, out);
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
            return reject(ErrorFlags::BUSY, out);
        }
        let reply = match command {
            Command::HostControlMode => {
                self.host_mode = true;
                Reply::Ack
            }
            Command::LocalControlMode => {
                self.host_mode = false;
                Reply::Ack
            }
            Command::PedestalInitialise(_) => {
                self.start_initialise(now);
                Reply::Ack
            }
            Command::PanSpeed { pulses_per_s } | Command::TiltSpeed { pulses_per_s } => {
                let pan = matches!(command, Command::PanSpeed { .. });
                let max = if pan { PAN_SPEED_MAX } else { TILT_SPEED_MAX };
                if !(8..=max).contains(&pulses_per_s) {
                    return reject(ErrorFlags::PARAMETER_ERROR, out);
                }
                if pan {
                    self.pan_speed = f64::from(pulses_per_s);
                } else {
                    self.tilt_speed = f64::from(pulses_per_s);
                }
                Reply::Ack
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
                    return reject(ErrorFlags::PARAMETER_ERROR, out);
                }
                self.tilt_range = range;
                Reply::Ack
            }
            Command::PanTiltAbsolute {
                pan_counts,
                tilt_counts,
            } => {
                if self.pan.moving(now) || self.tilt.moving(now) {
                    return reject(ErrorFlags::BUSY, out);
                }
                if !CountRange::pan_hardware(self.inverse_mount).contains(pan_counts)
                    || !self.tilt_range.contains(tilt_counts)
                {
                    return reject(ErrorFlags::PARAMETER_ERROR, out);
                }
                self.pan.go(f64::from(pan_counts), self.pan_speed, now);
                self.tilt.go(f64::from(tilt_counts), self.tilt_speed, now);
                Reply::Ack
            }
            Command::PanTiltPositionRequest => {
                let (pan, tilt) = self.pan_tilt();
                Reply::PanTiltPosition {
                    pan_counts: pan.round() as i16,
                    tilt_counts: tilt.round() as i16,
                }
            }
            Command::PanTiltStop => {
                self.pan.stop(now);
                self.tilt.stop(now);
                Reply::Ack
            }
            Command::ZoomPosition { counts } => {
                if self.zoom.moving(now) {
                    return reject(ErrorFlags::BUSY, out);
                }
                if counts > ZOOM_MAX {
                    return reject(ErrorFlags::PARAMETER_ERROR, out);
                }
                let speed = self.zoom_counts_per_s();
                self.zoom.go(f64::from(counts), speed, now);
                Reply::Ack
            }
            Command::ZoomSpeed { level } => {
                if level > 7 {
                    return reject(ErrorFlags::PARAMETER_ERROR, out);
                }
                self.zoom_level = level;
                Reply::Ack
            }
            Command::Home => {
                if self.pan.moving(now) || self.tilt.moving(now) {
                    return reject(ErrorFlags::BUSY, out);
                }
                // Home runs at the top speeds, whatever speeds are set (PM §11.10).
                self.pan.go(0.0, f64::from(PAN_SPEED_MAX), now);
                self.tilt.go(0.0, f64::from(TILT_SPEED_MAX), now);
                Reply::Ack
            }
            Command::ZoomPositionRequest => Reply::ZoomPosition {
                counts: self.zoom.position(now).round() as u16,
            },
            Command::ZoomMaxRequest => Reply::ZoomMax { counts: ZOOM_MAX },
            Command::ZoomStop => {
                self.zoom.stop(now);
                Reply::Ack
            }
            Command::OperationStatusRequest => {
                Reply::OperationStatus(OperationStatus(self.status(now).0 & 0xFFF))
            }
            Command::ExtendedStatusRequest => Reply::OperationStatus(self.status(now)),
            _ => Reply::Ack,
        };
        if command.encode_reply(device, &reply, out).is_err() {
            reject(ErrorFlags::PARAMETER_ERROR, out);
        }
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
            let mut decoder = Decoder::new();
            let mut buffer = [0_u8; 64];
            let mut out = Vec::new();
            loop {
                let len = match stream.read(&mut buffer).await {
                    Ok(0) | Err(_) => return,
                    Ok(len) => len,
                };
                let frames: Vec<_> = decoder.feed(&buffer[..len]).collect();
                for frame in frames {
                    let Ok(Frame::Command {
                        code, parameters, ..
                    }) = frame
                    else {
                        continue;
                    };
                    out.clear();
                    let (mute, noisy) = {
                        let mut camera = lock(&shared);
                        camera.answer(code, parameters.as_slice(), &mut out);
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
