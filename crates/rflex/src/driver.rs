//! The driver task: runs the init sequence, publishes every decoded report into the state
//! vector, keeps the controller's watchdog fed with velocity pairs, and survives a lost
//! link (rflex.md §4.10, §4.9, §7).

use crate::decoder::Decoder;
use crate::message::{Command, RUN_MODE_OFF, RUN_MODE_ON, Report};
use crate::odometry::OdometryIntegrator;
use crate::profile::RflexProfile;
use crate::serial::open_serial;
use mage_robot::{
    BaseDriver, BaseLink, Battery, BumperReading, DriverError, LinkHealth, MotionCommand,
    RangeReading, RobotProfile, Stamp, command_is_fresh,
};
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::time::{Instant, MissedTickBehavior, interval, sleep, sleep_until};

/// Both axes in the odometry stream request.
const BOTH_AXES: u32 = 0b11;
const READ_BUFFER_BYTES: usize = 1024;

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
        }
    }

    /// A driver on a serial port (8N1, raw, no flow control, the profile's baud), opened
    /// when the driver runs and reopened with backoff whenever the link is lost.
    pub fn serial(profile: RflexProfile, path: impl Into<String>) -> Self {
        Self {
            profile,
            source: Source::Serial { path: path.into() },
        }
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
        let Self { profile, source } = self;
        let reopen_path = match &source {
            Source::Serial { path } => Some(path.clone()),
            Source::Stream(_) => None,
        };
        let first_stream: Box<dyn ByteStream> = match source {
            Source::Stream(stream) => stream.ok_or_else(|| {
                DriverError::Config("the driver's stream was already used".to_owned())
            })?,
            Source::Serial { path } => {
                Box::new(open_serial(&path, profile.link.baud).map_err(|reason| {
                    DriverError::Open {
                        device: path.clone(),
                        reason,
                    }
                })?)
            }
        };
        let mut stream = Some(first_stream);
        let mut session = Session::new(profile, link);
        session.publish_health();
        while let Some(current) = stream.as_mut() {
            match session
                .run_connected(current.as_mut(), reopen_path.is_some())
                .await
            {
                Ended::Shutdown => return Ok(()),
                Ended::StateClosed => return Err(DriverError::StateClosed),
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
                session.link.shutdown.cancelled().await;
            }
        }
        // Shutdown came while the link was down: there is no device to leave safe.
        session.mark_shut_down();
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
}

impl Session {
    fn new(profile: RflexProfile, link: BaseLink) -> Self {
        Self {
            decoder: Decoder::new(profile.link.stuffing),
            odometry: OdometryIntegrator::new(profile.odometry.clone()),
            backoff: Duration::from_millis(profile.link.reconnect_backoff_min_ms),
            health: LinkHealth {
                connected: false,
                stale: true,
                ..LinkHealth::default()
            },
            ever_connected: false,
            last_motion_sent: None,
            commands_closed: false,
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
        if self
            .send_sequence(stream, &self.init_sequence())
            .await
            .is_err()
        {
            return Ended::Lost;
        }
        let resend = Duration::from_millis(self.profile.motion.resend_period_ms);
        let mut motion_tick = interval(resend);
        motion_tick.set_missed_tick_behavior(MissedTickBehavior::Delay);
        let mut status_tick =
            interval(Duration::from_millis(self.profile.battery.status_period_ms));
        status_tick.set_missed_tick_behavior(MissedTickBehavior::Delay);
        let silence = self.profile.silence_timeout();
        let mut silence_deadline = Instant::now() + silence;
        let mut buffer = [0_u8; READ_BUFFER_BYTES];
        let shutdown = self.link.shutdown.clone();
        loop {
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
                    } else if self
                        .last_motion_sent
                        .is_none_or(|sent| sent.elapsed() >= resend / 2)
                    {
                        // A new command goes out at once, but no faster than twice the
                        // resend rate: a 9600-baud line carries about 20 pairs a second.
                        if self.send_motion(stream).await.is_err() {
                            return Ended::Lost;
                        }
                        motion_tick.reset();
                    }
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
                _ = status_tick.tick() => {
                    if send(stream, &[Command::SystemStatusRequest]).await.is_err() {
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
                    if self.send_sequence(stream, &self.init_sequence()).await.is_err() {
                        return Ended::Lost;
                    }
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
        if profile.ir.enabled {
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
        // The device may already be gone; there is nothing more to do about it here.
        if let Err(error) = self.send_sequence(stream, &self.shutdown_sequence()).await {
            tracing::warn!(%error, "rflex shutdown sequence not delivered");
        }
        self.mark_shut_down();
    }

    /// Sends commands one at a time with the profile's gap between them: the controller
    /// loses commands sent back to back (rflex.md §7.5).
    async fn send_sequence(
        &self,
        stream: &mut dyn ByteStream,
        commands: &[Command],
    ) -> std::io::Result<()> {
        let gap = Duration::from_millis(self.profile.link.command_gap_ms);
        for command in commands {
            send(stream, std::slice::from_ref(command)).await?;
            if !gap.is_zero() {
                sleep(gap).await;
            }
        }
        Ok(())
    }

    /// The velocity pair for the latest command, or a stop when it is stale or missing.
    async fn send_motion(&mut self, stream: &mut dyn ByteStream) -> std::io::Result<()> {
        let now = self.now();
        let latest: Option<MotionCommand> = *self.link.commands.borrow();
        let (translate, rotate) = match latest {
            Some(command) if command_is_fresh(&command, now) => {
                (command.translate_m_per_s, command.rotate_rad_per_s)
            }
            _ => (0.0, 0.0),
        };
        let [translation, rotation] = self.profile.velocity_commands(translate, rotate);
        self.last_motion_sent = Some(Instant::now());
        send(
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
                        Err(error) => tracing::debug!(%error, "rflex frame not understood"),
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

    fn publish(&mut self, report: &Report) {
        let stamp = self.now();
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
                self.link.state.send_modify(|state| {
                    state.battery = Some(Battery { voltage_v, stamp });
                    state.updated_at = state.updated_at.max(stamp);
                });
            }
            Report::Joystick { .. } | Report::LcdDump { .. } | Report::DioReportsAck { .. } => {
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

    fn link_lost(&mut self) {
        if self.health.connected || !self.health.stale {
            tracing::warn!("rflex link lost");
        }
        self.health.connected = false;
        self.health.stale = true;
        self.odometry.forget_counters();
        self.publish_health();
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
    async fn reopen(&mut self, path: &str) -> Option<tokio::io::DuplexStream> {
        loop {
            let pause = self.next_backoff();
            tokio::select! {
                biased;
                () = self.link.shutdown.cancelled() => return None,
                () = sleep(pause) => {}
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

/// Writes commands as one burst of frames.
async fn send(stream: &mut dyn ByteStream, commands: &[Command]) -> std::io::Result<()> {
    let mut bytes = Vec::with_capacity(commands.len() * 32);
    for command in commands {
        command.to_frame().write_to(&mut bytes, false);
    }
    stream.write_all(&bytes).await?;
    stream.flush().await
}
