//! The driver task: runs the init sequence, publishes every decoded report into the state
//! vector, keeps the controller's watchdog fed with velocity pairs, pulses digital
//! outputs on request (a ring dispenser), and survives a lost link (rflex.md §4.10, §4.9,
//! §7).

use crate::decoder::Decoder;
use crate::liveness::{Liveness, Stream};
use crate::message::{Command, MessageError, RUN_MODE_OFF, RUN_MODE_ON, Report};
use crate::odometry::OdometryIntegrator;
use crate::profile::RflexProfile;
use crate::serial::open_serial;
use mage_robot::{
    BaseDriver, BaseLink, Battery, BumperReading, DriverError, JoystickReading, LinkHealth,
    MotionCommand, RangeReading, RobotProfile, Stamp, command_is_fresh,
};
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::sync::{mpsc, oneshot};
use tokio::time::{Instant, Interval, MissedTickBehavior, interval, sleep, sleep_until};

/// Both axes in the odometry stream request.
pub(crate) const BOTH_AXES: u32 = 0b11;
/// How often the streams' pace is judged: a silent stream stops the robot within this
/// of its third missed period.
const LIVENESS_PERIOD: Duration = Duration::from_millis(100);
/// A brake reported set while motion is commanded is released again at most this often.
const BRAKE_RELEASE_PERIOD: Duration = Duration::from_secs(1);
const READ_BUFFER_BYTES: usize = 1024;
/// The shortest joystick poll period [`RflexBase::with_joystick`] takes; a shorter one is
/// raised to it.
pub const MIN_JOYSTICK_PERIOD: Duration = Duration::from_millis(10);
/// DIO_SET's offset byte is undocumented (rflex.md §3.2); 0 addresses the output byte
/// itself, as far as anyone can tell.
const DIO_SET_OFFSET: u8 = 0;

/// A request to pulse digital outputs: the bits of `mask` at DIO `address` go on, and
/// `width` later off again. `done` hears when the "on" frame was written (its [`Stamp`]
/// on the run clock), or why the pulse was not sent.
///
/// A pulse that cannot go out at once is refused, never queued for later: a dispenser
/// that fired late would lay its ring somewhere else.
#[derive(Debug)]
pub struct DioPulse {
    pub address: u8,
    pub mask: u8,
    pub width: Duration,
    pub done: Option<oneshot::Sender<Result<Stamp, DioError>>>,
}

impl DioPulse {
    /// A pulse of one output bit, with the receiver of its answer.
    #[must_use]
    pub fn of(
        output: crate::message::DioOutput,
        width: Duration,
    ) -> (Self, oneshot::Receiver<Result<Stamp, DioError>>) {
        let (done, answer) = oneshot::channel();
        let pulse = Self {
            address: output.address,
            mask: output.mask(),
            width,
            done: Some(done),
        };
        (pulse, answer)
    }
}

/// Why a [`DioPulse`] was not sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum DioError {
    /// No frame from the controller lately (or the line is gone): nothing says the pulse
    /// would reach it.
    #[error("the rflex link is down; the digital output was not pulsed")]
    LinkDown,
    /// Some of the bits are still on from an earlier pulse; pulsing them again would
    /// make no edge.
    #[error("digital output {address:#04x} mask {mask:#04x} is still on from an earlier pulse")]
    Busy { address: u8, mask: u8 },
    #[error("a pulse with an empty mask sets no output")]
    EmptyMask,
    #[error("the rflex driver is shutting down")]
    ShutDown,
}

/// An "off" still to be written for a pulse whose "on" went out.
#[derive(Debug, Clone, Copy)]
struct PendingOff {
    address: u8,
    mask: u8,
    at: Instant,
}

/// Any byte stream the driver can talk to the controller over.
pub trait ByteStream: AsyncRead + AsyncWrite + Unpin + Send {}
impl<T: AsyncRead + AsyncWrite + Unpin + Send> ByteStream for T {}

enum Source {
    /// A stream handed in by the caller: it cannot be reopened.
    Stream(Option<Box<dyn ByteStream>>),
    Serial {
        path: String,
    },
}

/// The rFlex base as a [`BaseDriver`].
pub struct RflexBase {
    profile: RflexProfile,
    source: Source,
    pulses: Option<mpsc::Receiver<DioPulse>>,
    /// How often the on-board joystick is polled; `None`: never.
    joystick_period: Option<Duration>,
}

impl std::fmt::Debug for RflexBase {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let source = match &self.source {
            Source::Stream(_) => "stream".to_owned(),
            Source::Serial { path } => path.clone(),
        };
        f.debug_struct("RflexBase")
            .field("profile", &self.profile.name)
            .field("source", &source)
            .field("digital_outputs", &self.pulses.is_some())
            .field("joystick_period", &self.joystick_period)
            .finish()
    }
}

impl RflexBase {
    /// A driver over any async byte stream (a test's scripted peer, a TCP bridge).
    /// A stream that ends cannot be reopened: the driver then reports a lost link until
    /// shutdown.
    pub fn over_stream(
        profile: RflexProfile,
        stream: impl AsyncRead + AsyncWrite + Unpin + Send + 'static,
    ) -> Self {
        Self {
            profile,
            source: Source::Stream(Some(Box::new(stream))),
            pulses: None,
            joystick_period: None,
        }
    }

    /// A driver on a serial port (8N1, raw, no flow control, the profile's baud), opened
    /// when the driver runs and reopened with backoff whenever the link is lost.
    pub fn serial(profile: RflexProfile, path: impl Into<String>) -> Self {
        Self {
            profile,
            source: Source::Serial { path: path.into() },
            pulses: None,
            joystick_period: None,
        }
    }

    /// Takes pulse requests for the controller's digital outputs (DIO_SET, rflex.md
    /// §3.2): each writes the mask's bits on, and its width later off, between the
    /// velocity pairs, which keep their pace meanwhile. A pulse that arrives while the
    /// link is down is answered [`DioError::LinkDown`] and dropped. At shutdown an "off"
    /// still due goes out before the shutdown sequence.
    #[must_use]
    pub fn with_digital_outputs(mut self, pulses: mpsc::Receiver<DioPulse>) -> Self {
        self.pulses = Some(pulses);
        self
    }

    /// Polls the controller's on-board joystick (port 3, rflex.md §3.2): a
    /// JSTK_GET_STATE request every `period` (100 ms is a good pace for a dead-man
    /// switch; under [`MIN_JOYSTICK_PERIOD`] is raised to it), each written between the
    /// velocity pairs with the profile's command gap on both sides, as a DIO frame is.
    /// Every reply goes into `RobotState::joystick`, stamped when it arrived; the replies
    /// count in the line's budget (`budget`), so a slow line slows the other streams to
    /// make room for them. A controller that never answers leaves `RobotState::joystick`
    /// `None`; its silence is not judged (the stick is no safety stream, and its link's
    /// health is the other streams'). Without it no request is sent and
    /// `RobotState::joystick` stays `None`.
    #[must_use]
    pub fn with_joystick(mut self, period: Duration) -> Self {
        self.joystick_period = Some(period.max(MIN_JOYSTICK_PERIOD));
        self
    }

    /// The joystick poll period, if the driver polls it ([`Self::with_joystick`]).
    #[must_use]
    pub fn joystick_period(&self) -> Option<Duration> {
        self.joystick_period
    }

    #[must_use]
    pub fn rflex_profile(&self) -> &RflexProfile {
        &self.profile
    }
}

impl BaseDriver for RflexBase {
    fn profile(&self) -> &RobotProfile {
        &self.profile.robot
    }

    async fn run(self, link: BaseLink) -> Result<(), DriverError> {
        let Self {
            profile,
            source,
            mut pulses,
            joystick_period,
        } = self;
        let reopen_path = match &source {
            Source::Serial { path } => Some(path.clone()),
            Source::Stream(_) => None,
        };
        let opened: Result<Box<dyn ByteStream>, DriverError> = match source {
            Source::Stream(stream) => stream.ok_or_else(|| {
                DriverError::Config("the driver's stream was already used".to_owned())
            }),
            Source::Serial { path } => open_serial(&path, profile.link.baud)
                .map(|stream| Box::new(stream) as Box<dyn ByteStream>)
                .map_err(|reason| DriverError::Open {
                    device: path.clone(),
                    reason,
                }),
        };
        let first_stream = match opened {
            Ok(stream) => stream,
            Err(error) => {
                refuse_queued(pulses.as_mut(), DioError::ShutDown);
                return Err(error);
            }
        };
        let mut stream = Some(first_stream);
        let mut session = Session::new(profile, link, pulses, joystick_period);
        session.publish_health();
        while let Some(current) = stream.as_mut() {
            match session
                .run_connected(current.as_mut(), reopen_path.is_some())
                .await
            {
                Ended::Shutdown => {
                    session.close_pulses();
                    return Ok(());
                }
                Ended::StateClosed => {
                    session.close_pulses();
                    return Err(DriverError::StateClosed);
                }
                Ended::Lost => {}
            }
            session.link_lost();
            // Let go of the old port before opening it again: the port is opened
            // exclusively, and its pump threads end once the driver's end is gone.
            stream = None;
            if let Some(path) = &reopen_path {
                stream = session
                    .reopen(path)
                    .await
                    .map(|reopened| Box::new(reopened) as Box<dyn ByteStream>);
            } else {
                tracing::warn!("rflex stream ended; it cannot be reopened");
                session.refuse_pulses_until_shutdown().await;
            }
        }
        // Shutdown came while the link was down: there is no device to leave safe.
        session.mark_shut_down();
        session.close_pulses();
        Ok(())
    }
}

enum Ended {
    Shutdown,
    StateClosed,
    Lost,
}

/// The driver's state across connections.
struct Session {
    profile: RflexProfile,
    link: BaseLink,
    decoder: Decoder,
    odometry: OdometryIntegrator,
    health: LinkHealth,
    ever_connected: bool,
    backoff: Duration,
    last_motion_sent: Option<Instant>,
    commands_closed: bool,
    /// `None` without digital outputs, or once every sender is gone.
    pulses: Option<mpsc::Receiver<DioPulse>>,
    /// Kept across a lost link: the output is still on at the controller, and the "off"
    /// goes out when the line is back.
    pending_offs: Vec<PendingOff>,
    /// When the last frame went out, for the gap before a DIO frame.
    last_write_at: Option<Instant>,
    /// Each stream's pace.
    liveness: Liveness,
    /// A command that came inside the rate limit goes out then (never a stop: a stop goes
    /// at once).
    motion_due: Option<Instant>,
    /// What the controller last said of its brake, and when the driver last released it.
    brake_engaged: Option<bool>,
    last_brake_release: Option<Instant>,
    /// Frames dropped for a cause already said once.
    dropped_unknown_said: bool,
    dropped_length_said: bool,
    /// How often the joystick is polled; `None`: never.
    joystick_period: Option<Duration>,
}

impl Session {
    fn new(
        mut profile: RflexProfile,
        link: BaseLink,
        pulses: Option<mpsc::Receiver<DioPulse>>,
        joystick_period: Option<Duration>,
    ) -> Self {
        let negotiated = crate::budget::negotiate_with_joystick(&mut profile, joystick_period);
        if let Some(negotiated) = &negotiated {
            let level = if negotiated.still_overloaded() {
                "still more than the line carries"
            } else {
                "now within the line"
            };
            tracing::warn!(
                baud = profile.link.baud,
                capacity_bytes_per_s = negotiated.asked.capacity_bytes_per_s,
                asked_bytes_per_s = negotiated.asked.demand_bytes_per_s(),
                chosen_bytes_per_s = negotiated.chosen.demand_bytes_per_s(),
                odometry_period_ms = negotiated.odometry_period.as_millis(),
                dio_period_ms = negotiated.dio_period.as_millis(),
                sonar_ping_delay_us = negotiated.sonar_ping_delay_us,
                "rflex streams too many for the line: odometry and DIO reports (and the sonar ring if need be) slowed, {level}"
            );
        }
        let budget = crate::budget::LineBudget::with_joystick(&profile, joystick_period);
        Self {
            decoder: Decoder::new(profile.link.stuffing),
            odometry: OdometryIntegrator::new(profile.odometry.clone()),
            backoff: Duration::from_millis(profile.link.reconnect_backoff_min_ms),
            health: LinkHealth {
                connected: false,
                stale: true,
                line_capacity_bytes_per_s: budget.capacity_bytes_per_s.round() as u32,
                line_demand_bytes_per_s: budget.demand_bytes_per_s().round() as u32,
                ..LinkHealth::default()
            },
            ever_connected: false,
            last_motion_sent: None,
            commands_closed: false,
            pulses,
            pending_offs: Vec::new(),
            last_write_at: None,
            liveness: Liveness::for_profile(&profile),
            motion_due: None,
            brake_engaged: None,
            last_brake_release: None,
            dropped_unknown_said: false,
            dropped_length_said: false,
            joystick_period,
            profile,
            link,
        }
    }

    fn now(&self) -> Stamp {
        self.link.clock.now()
    }

    /// One connection: init, then serve until shutdown or the link is lost.
    async fn run_connected(&mut self, stream: &mut dyn ByteStream, reopenable: bool) -> Ended {
        self.decoder.reset();
        self.odometry.forget_counters();
        let init = self.init_sequence();
        if self.send_sequence(stream, &init).await.is_err() {
            return Ended::Lost;
        }
        self.liveness.start(Instant::now());
        self.motion_due = None;
        let mut liveness_tick = interval(LIVENESS_PERIOD);
        liveness_tick.set_missed_tick_behavior(MissedTickBehavior::Delay);
        let resend = Duration::from_millis(self.profile.motion.resend_period_ms);
        let mut motion_tick = interval(resend);
        motion_tick.set_missed_tick_behavior(MissedTickBehavior::Delay);
        let mut status_tick =
            interval(Duration::from_millis(self.profile.battery.status_period_ms));
        status_tick.set_missed_tick_behavior(MissedTickBehavior::Delay);
        // Polled like the status, at its own pace; `None` without a joystick.
        let mut joystick_tick = self.joystick_period.map(|period| {
            let mut tick = interval(period);
            tick.set_missed_tick_behavior(MissedTickBehavior::Delay);
            tick
        });
        let silence = self.profile.silence_timeout();
        let mut silence_deadline = Instant::now() + silence;
        let mut buffer = [0_u8; READ_BUFFER_BYTES];
        let shutdown = self.link.shutdown.clone();
        let far = || Instant::now() + Duration::from_secs(3600);
        loop {
            let next_off_at = self.pending_offs.iter().map(|off| off.at).min();
            let pulses_open = self.pulses.is_some();
            tokio::select! {
                biased;
                () = shutdown.cancelled() => {
                    self.run_shutdown_sequence(stream).await;
                    return Ended::Shutdown;
                }
                // Timers and commands come before reading, so that a line that is never
                // quiet cannot starve the watchdog of velocity pairs.
                changed = self.link.commands.changed(), if !self.commands_closed => {
                    if changed.is_err() {
                        self.commands_closed = true;
                        continue;
                    }
                    // A new command goes out at once, but no faster than twice the resend
                    // rate (a 9600-baud line carries about 20 pairs a second): one that
                    // comes sooner goes out when the limit allows, and a stop always at
                    // once.
                    let limit_ends = self.last_motion_sent.map(|sent| sent + resend / 2);
                    match limit_ends {
                        Some(at) if at > Instant::now() && !self.commanded_stop() => {
                            self.motion_due = Some(at);
                        }
                        _ => {
                            if self.send_motion(stream).await.is_err() {
                                return Ended::Lost;
                            }
                            motion_tick.reset();
                        }
                    }
                }
                () = sleep_until(self.motion_due.unwrap_or_else(far)), if self.motion_due.is_some() => {
                    if self.send_motion(stream).await.is_err() {
                        return Ended::Lost;
                    }
                    motion_tick.reset();
                }
                _ = motion_tick.tick() => {
                    if self.link.state.is_closed() {
                        self.run_shutdown_sequence(stream).await;
                        return Ended::StateClosed;
                    }
                    if self.send_motion(stream).await.is_err() {
                        return Ended::Lost;
                    }
                }
                () = sleep_until(next_off_at.unwrap_or_else(far)), if next_off_at.is_some() => {
                    if self.send_offs(stream, false).await.is_err() {
                        return Ended::Lost;
                    }
                }
                pulse = next_pulse(&mut self.pulses), if pulses_open => match pulse {
                    None => self.pulses = None,
                    Some(pulse) => {
                        if self.start_pulse(stream, pulse).await.is_err() {
                            return Ended::Lost;
                        }
                    }
                },
                _ = status_tick.tick() => {
                    if self.write(stream, &[Command::SystemStatusRequest]).await.is_err() {
                        return Ended::Lost;
                    }
                }
                () = next_tick(&mut joystick_tick) => {
                    // Spaced like a DIO frame: at the resend pace it would otherwise go
                    // right behind a velocity pair, and back-to-back frames get lost
                    // (rflex.md §7.5).
                    if self
                        .write_spaced(stream, Command::JoystickStateRequest, |_| {})
                        .await
                        .is_err()
                    {
                        return Ended::Lost;
                    }
                }
                _ = liveness_tick.tick() => {
                    let requests = self.liveness.judge(Instant::now(), &self.profile);
                    self.publish_streams();
                    if !requests.is_empty() && self.send_sequence(stream, &requests).await.is_err() {
                        return Ended::Lost;
                    }
                }
                read = stream.read(&mut buffer) => match read {
                    Ok(0) => {
                        tracing::warn!("rflex stream closed");
                        return Ended::Lost;
                    }
                    Err(error) => {
                        tracing::warn!(%error, "rflex read failed");
                        return Ended::Lost;
                    }
                    Ok(count) => {
                        if self.take_bytes(&buffer[..count]) {
                            silence_deadline = Instant::now() + silence;
                        }
                    }
                },
                () = sleep_until(silence_deadline) => {
                    tracing::warn!(?silence, "no frame from the rflex");
                    if reopenable {
                        return Ended::Lost;
                    }
                    // A caller's stream cannot be reopened, but the controller behind it
                    // may have restarted and forgotten its streams: ask again, less often
                    // each time.
                    self.link_lost();
                    let init = self.init_sequence();
                    if self.send_sequence(stream, &init).await.is_err() {
                        return Ended::Lost;
                    }
                    // Every stream was just asked for again: each is expected anew, so one
                    // whose request is lost this time is found silent like at start.
                    self.liveness.start(Instant::now());
                    silence_deadline = Instant::now() + self.next_backoff();
                }
            }
        }
    }

    fn init_sequence(&self) -> Vec<Command> {
        let profile = &self.profile;
        let mut commands = vec![
            Command::SystemReportRequest {
                period_us: profile.odometry.report_period_us,
                axis_mask: BOTH_AXES,
            },
            Command::DioReportsRequest {
                period_us: profile.dio.report_period_us,
            },
            Command::SetDefaults,
            Command::BrakeRelease,
        ];
        if profile.sonar.enabled {
            commands.push(Command::SonarRun {
                echo_delay_us: profile.sonar.echo_delay_us,
                ping_delay_us: profile.sonar.ping_delay_us,
                set_delay_us: profile.sonar.set_delay_us,
                mode: RUN_MODE_ON,
            });
        }
        if profile.ir_in_use() {
            commands.push(Command::IrRun {
                parameters: profile.ir.run_parameters,
                mode: RUN_MODE_ON,
            });
        }
        commands
    }

    fn shutdown_sequence(&self) -> Vec<Command> {
        let [translation, rotation] = self.profile.velocity_commands(0.0, 0.0);
        vec![
            Command::SetVelocity(translation),
            Command::SetVelocity(rotation),
            Command::SonarRun {
                echo_delay_us: 0,
                ping_delay_us: 0,
                set_delay_us: 0,
                mode: RUN_MODE_OFF,
            },
            Command::IrRun {
                parameters: [0; 5],
                mode: RUN_MODE_OFF,
            },
            Command::SystemReportRequest {
                period_us: 0,
                axis_mask: 0,
            },
            Command::DioReportsRequest { period_us: 0 },
            Command::BrakeSet,
        ]
    }

    async fn run_shutdown_sequence(&mut self, stream: &mut dyn ByteStream) {
        // An output left on could keep a device going after the robot is parked.
        if let Err(error) = self.send_offs(stream, true).await {
            tracing::warn!(%error, "rflex digital outputs not switched off");
        }
        // The device may already be gone; there is nothing more to do about it here.
        let sequence = self.shutdown_sequence();
        if let Err(error) = self.send_sequence(stream, &sequence).await {
            tracing::warn!(%error, "rflex shutdown sequence not delivered");
        }
        self.mark_shut_down();
    }

    fn command_gap(&self) -> Duration {
        Duration::from_millis(self.profile.link.command_gap_ms)
    }

    /// Writes commands as one burst, noting when.
    async fn write(
        &mut self,
        stream: &mut dyn ByteStream,
        commands: &[Command],
    ) -> std::io::Result<()> {
        let written = send(stream, commands).await;
        self.last_write_at = Some(Instant::now());
        written
    }

    /// Sends commands one at a time with the profile's gap between them: the controller
    /// loses commands sent back to back (rflex.md §7.5).
    async fn send_sequence(
        &mut self,
        stream: &mut dyn ByteStream,
        commands: &[Command],
    ) -> std::io::Result<()> {
        let gap = self.command_gap();
        for command in commands {
            self.write(stream, std::slice::from_ref(command)).await?;
            if !gap.is_zero() {
                sleep(gap).await;
            }
        }
        Ok(())
    }

    /// Writes one DIO frame with the command gap on both sides, as [`Self::send_sequence`]
    /// spaces its frames: a velocity pair may have gone out just before, and another may
    /// follow. `written` runs as soon as the frame is out, before the trailing gap.
    async fn write_spaced(
        &mut self,
        stream: &mut dyn ByteStream,
        command: Command,
        written: impl FnOnce(&mut Self),
    ) -> std::io::Result<()> {
        let gap = self.command_gap();
        if let Some(last) = self.last_write_at {
            sleep_until(last + gap).await;
        }
        self.write(stream, &[command]).await?;
        written(self);
        if !gap.is_zero() {
            sleep(gap).await;
        }
        Ok(())
    }

    /// Writes the "on" of a pulse and schedules its "off", or refuses it. An error is the
    /// line's: the link is lost.
    async fn start_pulse(
        &mut self,
        stream: &mut dyn ByteStream,
        pulse: DioPulse,
    ) -> std::io::Result<()> {
        let DioPulse {
            address,
            mask,
            width,
            done,
        } = pulse;
        let still_on = self
            .pending_offs
            .iter()
            .any(|off| off.address == address && off.mask & mask != 0);
        let refusal = if !self.health.connected {
            Some(DioError::LinkDown)
        } else if mask == 0 {
            Some(DioError::EmptyMask)
        } else if still_on {
            Some(DioError::Busy { address, mask })
        } else {
            None
        };
        if let Some(error) = refusal {
            tracing::debug!(address, mask, %error, "digital output pulse refused");
            answer(done, Err(error));
            return Ok(());
        }
        let on = Command::DioSet {
            address,
            offset: DIO_SET_OFFSET,
            state: mask,
            mask,
        };
        let mut done = done;
        let sent = self
            .write_spaced(stream, on, |session| {
                let stamp = session.now();
                session.pending_offs.push(PendingOff {
                    address,
                    mask,
                    at: Instant::now() + width,
                });
                tracing::debug!(address, mask, ?width, "digital output on");
                answer(done.take(), Ok(stamp));
            })
            .await;
        if sent.is_err() {
            // Part of the frame may have reached the controller: an "off" for an output
            // that never went on is harmless, one missed is not, so it goes as soon as
            // there is a line again.
            self.pending_offs.push(PendingOff {
                address,
                mask,
                at: Instant::now(),
            });
            answer(done, Err(DioError::LinkDown));
        }
        sent
    }

    /// Writes the "off" of every pulse whose width is over (or of all, at shutdown). An
    /// "off" that fails to go out stays pending.
    async fn send_offs(
        &mut self,
        stream: &mut dyn ByteStream,
        everything: bool,
    ) -> std::io::Result<()> {
        let now = Instant::now();
        while let Some(index) = self
            .pending_offs
            .iter()
            .position(|off| everything || off.at <= now)
        {
            let PendingOff { address, mask, .. } = self.pending_offs[index];
            let off = Command::DioSet {
                address,
                offset: DIO_SET_OFFSET,
                state: 0,
                mask,
            };
            self.write_spaced(stream, off, |session| {
                session.pending_offs.remove(index);
                tracing::debug!(address, mask, "digital output off");
            })
            .await?;
        }
        Ok(())
    }

    /// While there is no line, and until shutdown: every pulse is answered at once.
    async fn refuse_pulses_until_shutdown(&mut self) {
        loop {
            let pulses_open = self.pulses.is_some();
            tokio::select! {
                biased;
                () = self.link.shutdown.cancelled() => return,
                pulse = next_pulse(&mut self.pulses), if pulses_open => match pulse {
                    None => self.pulses = None,
                    Some(pulse) => answer(pulse.done, Err(DioError::LinkDown)),
                },
            }
        }
    }

    /// The driver is done: pulses still queued, or sent from now on, are refused.
    fn close_pulses(&mut self) {
        refuse_queued(self.pulses.as_mut(), DioError::ShutDown);
        self.pulses = None;
    }

    /// The latest command's speeds, or a stop when it is stale or missing.
    fn commanded(&self) -> (f64, f64) {
        let now = self.now();
        let latest: Option<MotionCommand> = *self.link.commands.borrow();
        match latest {
            Some(command) if command_is_fresh(&command, now) => {
                (command.translate_m_per_s, command.rotate_rad_per_s)
            }
            _ => (0.0, 0.0),
        }
    }

    fn commanded_stop(&self) -> bool {
        self.commanded() == (0.0, 0.0)
    }

    /// The velocity pair for the latest command, or a stop when it is stale or missing.
    /// A brake the controller says is set while motion is commanded (a controller that
    /// booted braked, a release that was lost) is released first, at most once a second.
    async fn send_motion(&mut self, stream: &mut dyn ByteStream) -> std::io::Result<()> {
        let (translate, rotate) = self.commanded();
        self.motion_due = None;
        let moving = (translate, rotate) != (0.0, 0.0);
        let release_due = self
            .last_brake_release
            .is_none_or(|released| released.elapsed() >= BRAKE_RELEASE_PERIOD);
        if moving && self.brake_engaged == Some(true) && release_due {
            tracing::warn!("the rflex reports its brake set while motion is commanded; releasing");
            self.last_brake_release = Some(Instant::now());
            self.send_sequence(stream, &[Command::BrakeRelease]).await?;
        }
        let [translation, rotation] = self.profile.velocity_commands(translate, rotate);
        self.last_motion_sent = Some(Instant::now());
        self.write(
            stream,
            &[
                Command::SetVelocity(translation),
                Command::SetVelocity(rotation),
            ],
        )
        .await
    }

    /// Decodes received bytes and publishes what they say; true if a good frame arrived.
    fn take_bytes(&mut self, bytes: &[u8]) -> bool {
        self.decoder.push(bytes);
        let mut any_frame = false;
        while let Some(decoded) = self.decoder.next_frame() {
            match decoded {
                Ok(frame) => {
                    any_frame = true;
                    match Report::from_frame(&frame) {
                        Ok(report) => self.publish(&report),
                        Err(error) => self.count_dropped(&error),
                    }
                }
                Err(error) => tracing::debug!(%error, "rflex frame rejected"),
            }
        }
        if any_frame && !self.health.connected {
            if self.ever_connected {
                self.health.reconnects += 1;
            }
            self.ever_connected = true;
            self.health.connected = true;
            self.health.stale = false;
            self.backoff = Duration::from_millis(self.profile.link.reconnect_backoff_min_ms);
            tracing::info!("rflex link up");
        }
        self.publish_health();
        any_frame
    }

    /// A good frame that says nothing this driver knows: counted by cause, and said once
    /// per cause at warning level (a firmware variant's report shows up this way).
    fn count_dropped(&mut self, error: &MessageError) {
        let said = match error {
            MessageError::WrongLength { .. } => {
                self.health.frames_bad_length += 1;
                std::mem::replace(&mut self.dropped_length_said, true)
            }
            MessageError::Unknown { .. } | MessageError::UnknownAxis(_) => {
                self.health.frames_unknown += 1;
                std::mem::replace(&mut self.dropped_unknown_said, true)
            }
        };
        if said {
            tracing::debug!(%error, "rflex frame dropped");
        } else {
            tracing::warn!(%error, "rflex frame dropped (such frames are counted in the link's health)");
        }
    }

    fn publish(&mut self, report: &Report) {
        let stamp = self.now();
        let arrived = Instant::now();
        let stream = match report {
            Report::Motor(_) => Some(Stream::Odometry),
            Report::Sonar(_) => Some(Stream::Sonar),
            Report::Ir(_) => Some(Stream::Ir),
            Report::Dio(_) => Some(Stream::Bumpers),
            Report::SystemStatus { .. } => Some(Stream::Status),
            _ => None,
        };
        if let Some(stream) = stream {
            self.liveness.arrived(stream, arrived, stamp);
        }
        let profile = &self.profile;
        match report {
            Report::Motor(motor) => {
                if let Some(odometry) = self.odometry.update(motor, stamp) {
                    self.link.state.send_modify(|state| {
                        state.odometry = Some(odometry);
                        state.updated_at = state.updated_at.max(stamp);
                    });
                }
            }
            Report::Sonar(sonar) => self.link.state.send_modify(|state| {
                for echo in &sonar.echoes {
                    match profile.sonar_index(echo.id) {
                        Some(index) => state.set_sonar(RangeReading {
                            index,
                            range_m: profile.sonar_range_m(echo.range_raw),
                            stamp,
                        }),
                        None => tracing::debug!(id = echo.id, "sonar id not on this robot"),
                    }
                }
            }),
            // An uncalibrated ring's values mean nothing (and it was not asked for).
            Report::Ir(_) if !profile.ir_in_use() => {
                tracing::debug!("an IR report from a ring not in use; ignored");
            }
            Report::Ir(ir) => self.link.state.send_modify(|state| {
                for (bank_index, bank) in ir.banks.iter().enumerate() {
                    for (sensor, &raw) in bank.values.iter().enumerate() {
                        if let Some(index) = profile.ir_index(bank_index, sensor) {
                            state.set_ir(RangeReading {
                                index,
                                range_m: profile.ir_range_m(raw),
                                stamp,
                            });
                        }
                    }
                }
            }),
            Report::Dio(dio) => {
                let bumpers = profile.bumpers_of(dio.address, dio.data);
                if bumpers.is_empty() {
                    tracing::debug!(address = dio.address, data = dio.data, "DIO event");
                } else {
                    self.link.state.send_modify(|state| {
                        for (index, pressed) in bumpers {
                            state.set_bumper(BumperReading {
                                index,
                                pressed,
                                stamp,
                            });
                        }
                    });
                }
            }
            Report::SystemStatus {
                battery_raw,
                brake_engaged,
                ..
            } => {
                let voltage_v = profile.battery_v(*battery_raw);
                tracing::trace!(voltage_v, brake_engaged, "rflex status");
                if *brake_engaged && self.brake_engaged != Some(true) {
                    tracing::info!("the rflex reports its brake set");
                }
                self.brake_engaged = Some(*brake_engaged);
                let brake_engaged = *brake_engaged;
                self.link.state.send_modify(|state| {
                    state.battery = Some(Battery { voltage_v, stamp });
                    state.brake_engaged = Some(brake_engaged);
                    state.updated_at = state.updated_at.max(stamp);
                });
            }
            Report::Joystick { x, y, buttons, .. } if self.joystick_period.is_some() => {
                let reading = JoystickReading {
                    x_raw: *x,
                    y_raw: *y,
                    buttons: *buttons,
                    at: stamp,
                };
                tracing::trace!(?reading, "rflex joystick");
                self.link.state.send_modify(|state| {
                    state.joystick = Some(reading);
                    state.updated_at = state.updated_at.max(stamp);
                });
            }
            // A reply nobody asked for (no joystick polled) says nothing to publish.
            Report::Joystick { .. }
            | Report::LcdDump { .. }
            | Report::DioReportsAck { .. }
            | Report::DioSetAck { .. } => {
                tracing::trace!(?report, "rflex report not used");
            }
        }
    }

    /// Copies the counters into the state vector.
    fn publish_health(&mut self) {
        let stats = self.decoder.stats();
        self.health.frames_ok = stats.frames_ok;
        self.health.frames_bad_checksum = stats.bad_checksum;
        self.health.frames_truncated = stats.truncated + stats.length_mismatch;
        self.health.garbage_bytes = stats.garbage_bytes;
        self.health.implausible_jumps = self.odometry.implausible_jumps();
        let health = self.health;
        self.link.state.send_if_modified(|state| {
            let changed = state.base_link != health;
            state.base_link = health;
            changed
        });
    }

    /// Copies the streams' health into the state vector, when it changed.
    fn publish_streams(&mut self) {
        let streams = self.liveness.health();
        self.link.state.send_if_modified(|state| {
            let changed = state.streams != streams;
            state.streams = streams;
            changed
        });
    }

    fn link_lost(&mut self) {
        if self.health.connected || !self.health.stale {
            tracing::warn!("rflex link lost");
        }
        self.health.connected = false;
        self.health.stale = true;
        self.odometry.forget_counters();
        self.liveness.stop();
        self.brake_engaged = None;
        self.publish_health();
        self.publish_streams();
    }

    fn mark_shut_down(&mut self) {
        self.health.connected = false;
        self.health.stale = true;
        self.publish_health();
    }

    fn next_backoff(&mut self) -> Duration {
        let current = self.backoff;
        let max = Duration::from_millis(self.profile.link.reconnect_backoff_max_ms);
        self.backoff = (current * 2).min(max);
        current
    }

    /// Reopens the serial port with growing pauses; `None` if shutdown came first.
    /// Pulses that come meanwhile are refused.
    async fn reopen(&mut self, path: &str) -> Option<tokio::io::DuplexStream> {
        loop {
            let retry_at = Instant::now() + self.next_backoff();
            loop {
                let pulses_open = self.pulses.is_some();
                tokio::select! {
                    biased;
                    () = self.link.shutdown.cancelled() => return None,
                    () = sleep_until(retry_at) => break,
                    pulse = next_pulse(&mut self.pulses), if pulses_open => match pulse {
                        None => self.pulses = None,
                        Some(pulse) => answer(pulse.done, Err(DioError::LinkDown)),
                    },
                }
            }
            match open_serial(path, self.profile.link.baud) {
                Ok(stream) => {
                    tracing::info!(path, "rflex port reopened");
                    return Some(stream);
                }
                Err(reason) => tracing::debug!(path, %reason, "rflex port still unavailable"),
            }
        }
    }
}

/// The next tick of an interval; never ready without one.
async fn next_tick(tick: &mut Option<Interval>) {
    match tick {
        Some(tick) => {
            tick.tick().await;
        }
        None => std::future::pending().await,
    }
}

/// The next pulse request; never ready without a receiver.
async fn next_pulse(pulses: &mut Option<mpsc::Receiver<DioPulse>>) -> Option<DioPulse> {
    match pulses {
        Some(pulses) => pulses.recv().await,
        None => std::future::pending().await,
    }
}

fn answer(done: Option<oneshot::Sender<Result<Stamp, DioError>>>, result: Result<Stamp, DioError>) {
    if let Some(done) = done {
        // The asker may have stopped waiting; the pulse happened (or not) all the same.
        let _ = done.send(result);
    }
}

/// Closes the queue and refuses what is in it.
fn refuse_queued(pulses: Option<&mut mpsc::Receiver<DioPulse>>, error: DioError) {
    if let Some(pulses) = pulses {
        pulses.close();
        while let Ok(pulse) = pulses.try_recv() {
            answer(pulse.done, Err(error));
        }
    }
}

/// Writes commands as one burst of frames.
async fn send(stream: &mut dyn ByteStream, commands: &[Command]) -> std::io::Result<()> {
    let mut bytes = Vec::with_capacity(commands.len() * 32);
    for command in commands {
        command.to_frame().write_to(&mut bytes, false);
    }
    stream.write_all(&bytes).await?;
    stream.flush().await
}
