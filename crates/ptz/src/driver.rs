//! The VC-C4 driver task: one command in flight, answers awaited up to a deadline,
//! busy answers retried, mode errors recovered by running the start-up again, and a
//! serial port that failed reopened with backoff.

use crate::codec::{
    Answer, AnswerError, Axis, Command, Decoder, DeviceNumber, EncodeError, Frame, InitialiseMode,
    OperationStatus, Rejection, Reply,
};
use crate::units::{CountRange, Mount, ZoomModel};
use mage_robot::{DriverError, HeadCommand, HeadDriver, HeadLink, HeadState, LinkHealth};
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::time::{Instant, sleep, sleep_until};
use tracing::{debug, info, warn};

/// How the driver talks to the head. The defaults follow the programmer's manual where
/// it is explicit and the public drivers where it is not.
#[derive(Debug, Clone, PartialEq)]
pub struct Vcc4Config {
    pub device: DeviceNumber,
    /// The manual's limit for any answer (PM §3.2); ARIA allows 400 ms.
    pub answer_timeout: Duration,
    /// Resends of a command that got no answer before the link counts as lost.
    pub resends_on_timeout: u32,
    /// Pause between resends of a command the camera answered busy.
    pub busy_retry_delay: Duration,
    /// Busy answers are retried this long; an initialise or camera power-up takes
    /// several seconds, during which moves and position requests are busy.
    pub busy_give_up_after: Duration,
    /// Pause before trying again after the camera stopped answering or refused host mode.
    pub reconnect_delay: Duration,
    /// A serial port that failed is reopened after this pause, doubled after each failed
    /// attempt up to `reopen_backoff_max` (as the rFlex driver does for the base).
    pub reopen_backoff_min: Duration,
    pub reopen_backoff_max: Duration,
    /// The link speed chosen in the camera's menu: 4800, 9600 (the factory default),
    /// 14400 or 19200 (vcc4.md §1). Used by [`Vcc4Head::open_serial`].
    pub baud: u32,
    /// A normal head hangs upside down: pan and tilt signs flip at the boundary (as
    /// ARIA's `inverted` flag does); the pedestal keeps its ranges in its own counts, so
    /// the robot's tilt runs −90° … +30° (see [`crate::Mount`]).
    pub inverted: bool,
    /// Poll period while the head moves (the HeadDriver contract asks for ≥ 5 Hz).
    pub moving_poll_period: Duration,
    pub idle_poll_period: Duration,
    /// How long to wait for a pedestal initialise to end before carrying on.
    pub initialise_timeout: Duration,
    /// Power the camera section on at start. It is already on after a cold start, but
    /// every public driver sends it, and it is harmless.
    pub camera_on_at_start: bool,
    /// Initialise the pedestal at start even if the camera says it is initialised.
    pub initialise_at_start: bool,
    pub initialise_mode: InitialiseMode,
    /// Targets are clamped to this, in camera counts (pan right positive); `None` is the
    /// pedestal's hardware range (±100°). Always kept within it.
    pub pan_range: Option<CountRange>,
    /// Sent to the camera at start to widen its ±30° power-on tilt range; `None` is the
    /// pedestal's hardware range (−30° … +90° in its own counts).
    pub tilt_range: Option<CountRange>,
    /// Attempts at the tilt range assignment (ARIA reports it sometimes fails).
    pub tilt_range_attempts: u32,
    pub pan_speed_pulses_per_s: u16,
    pub tilt_speed_pulses_per_s: u16,
    pub zoom: ZoomModel,
    /// Ask the unit for its own tele end (`00 B4 33`) instead of trusting `zoom.max_counts`.
    pub query_zoom_max: bool,
}

impl Default for Vcc4Config {
    fn default() -> Self {
        Self {
            device: DeviceNumber::SINGLE,
            answer_timeout: Duration::from_millis(300),
            resends_on_timeout: 1,
            busy_retry_delay: Duration::from_millis(50),
            busy_give_up_after: Duration::from_secs(6),
            reconnect_delay: Duration::from_secs(1),
            reopen_backoff_min: Duration::from_millis(250),
            reopen_backoff_max: Duration::from_secs(5),
            baud: crate::serial::SERIAL_BAUD_RATE,
            inverted: false,
            moving_poll_period: Duration::from_millis(100),
            idle_poll_period: Duration::from_secs(1),
            initialise_timeout: Duration::from_secs(15),
            camera_on_at_start: true,
            initialise_at_start: true,
            initialise_mode: InitialiseMode::EndAtHome,
            pan_range: None,
            tilt_range: None,
            tilt_range_attempts: 3,
            pan_speed_pulses_per_s: 800,
            tilt_speed_pulses_per_s: 622,
            zoom: ZoomModel::default(),
            query_zoom_max: true,
        }
    }
}

/// A configuration the driver cannot work with.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Vcc4ConfigError {
    #[error("VC-C4 baud rate {0} is not one of 4800, 9600, 14400, 19200 (the camera's menu)")]
    UnsupportedBaud(u32),
    #[error(
        "VC-C4 {axis} range {min_counts} … {max_counts} counts is empty, or outside what the pedestal reaches"
    )]
    EmptyRange {
        axis: &'static str,
        min_counts: i16,
        max_counts: i16,
    },
}

impl Vcc4Config {
    /// Checks what the camera could not be told or could not do.
    ///
    /// # Errors
    /// [`Vcc4ConfigError`] naming the first bad field.
    pub fn validate(&self) -> Result<(), Vcc4ConfigError> {
        if !crate::serial::SUPPORTED_BAUD_RATES.contains(&self.baud) {
            return Err(Vcc4ConfigError::UnsupportedBaud(self.baud));
        }
        let hardware = [
            ("pan", self.pan_range, self.mount().pan_hardware()),
            ("tilt", self.tilt_range, self.mount().tilt_hardware()),
        ];
        for (axis, range, hardware) in hardware {
            // A range given, empty in itself or outside what the pedestal can reach.
            if let Some(range) = range
                && (range.min_counts > range.max_counts
                    || range.max_counts < hardware.min_counts
                    || range.min_counts > hardware.max_counts)
            {
                return Err(Vcc4ConfigError::EmptyRange {
                    axis,
                    min_counts: range.min_counts,
                    max_counts: range.max_counts,
                });
            }
        }
        Ok(())
    }

    /// How the head is mounted.
    #[must_use]
    pub fn mount(&self) -> Mount {
        Mount {
            inverted: self.inverted,
        }
    }

    /// The pan range targets are clamped to: the configured one within the hardware's.
    #[must_use]
    pub fn effective_pan_range(&self) -> CountRange {
        let hardware = self.mount().pan_hardware();
        self.pan_range
            .map_or(hardware, |range| range.intersect(&hardware))
    }

    /// The tilt range asked of the camera at start, within the hardware's.
    #[must_use]
    pub fn effective_tilt_range(&self) -> CountRange {
        let hardware = self.mount().tilt_hardware();
        self.tilt_range
            .map_or(hardware, |range| range.intersect(&hardware))
    }
}

/// Opens a serial port as the driver's byte stream: `(path, baud)`.
pub(crate) type Opener<S> = fn(&str, u32) -> Result<S, DriverError>;

/// Where the driver's byte stream comes from.
enum Source<S> {
    /// A stream handed in by the caller: when it ends, it cannot be reopened.
    Stream(S),
    /// A serial port, already open, that is reopened whenever the link fails.
    Serial {
        stream: S,
        path: String,
        baud: u32,
        open: Opener<S>,
    },
}

/// The Canon VC-C4 head over any byte stream: a serial port (see
/// [`Vcc4Head::open_serial`], reopened after a failure), or an in-memory pipe to an
/// emulator in tests (not reopened).
pub struct Vcc4Head<S> {
    source: Source<S>,
    config: Vcc4Config,
}

impl<S> std::fmt::Debug for Vcc4Head<S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let source = match &self.source {
            Source::Stream(_) => "stream".to_owned(),
            Source::Serial { path, baud, .. } => format!("{path} at {baud} Bd"),
        };
        f.debug_struct("Vcc4Head")
            .field("source", &source)
            .field("config", &self.config)
            .finish()
    }
}

impl<S> Vcc4Head<S>
where
    S: AsyncRead + AsyncWrite + Unpin + Send + 'static,
{
    /// The head over a stream that cannot be reopened: once it ends, the link stays
    /// down until shutdown.
    #[must_use]
    pub fn new(stream: S, config: Vcc4Config) -> Self {
        Self {
            source: Source::Stream(stream),
            config,
        }
    }

    /// The head on a port already opened by `open`, which the driver calls again (with
    /// backoff) to reopen `path` after the link failed.
    pub(crate) fn reopenable(stream: S, path: String, open: Opener<S>, config: Vcc4Config) -> Self {
        let baud = config.baud;
        Self {
            source: Source::Serial {
                stream,
                path,
                baud,
                open,
            },
            config,
        }
    }
}

impl<S> HeadDriver for Vcc4Head<S>
where
    S: AsyncRead + AsyncWrite + Unpin + Send + 'static,
{
    async fn run(self, link: HeadLink) -> Result<(), DriverError> {
        self.config
            .validate()
            .map_err(|error| DriverError::Config(error.to_string()))?;
        let (stream, reopen) = match self.source {
            Source::Stream(stream) => (stream, None),
            Source::Serial {
                stream,
                path,
                baud,
                open,
            } => (stream, Some(Reopen { path, baud, open })),
        };
        Session::new(stream, reopen, self.config, link).run().await
    }
}

/// How to reopen a serial port that failed.
struct Reopen<S> {
    path: String,
    baud: u32,
    open: Opener<S>,
}

/// Why a step of the conversation with the camera did not complete.
#[derive(Debug)]
enum Fault {
    Shutdown,
    /// Nothing answered, even after resending: the link is stale.
    NoAnswer,
    /// The stream ended or failed: there is no link left to retry on.
    LinkClosed,
    Rejected(Rejection),
    BadAnswer(AnswerError),
    Encode(EncodeError),
    StateClosed,
}

/// What to do when the camera answers busy.
#[derive(Debug, Clone, Copy)]
enum OnBusy {
    Wait,
    /// A running move makes a new target busy (the camera does not retarget): stop the
    /// move with this command, then resend.
    StopWith(Command),
}

/// Where the head is asked to go, in camera units.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Target {
    pan_counts: i16,
    tilt_counts: i16,
    zoom_counts: u16,
}

struct Session<S> {
    /// `None` while a failed port is being reopened.
    stream: Option<S>,
    reopen: Option<Reopen<S>>,
    reopen_backoff: Duration,
    config: Vcc4Config,
    mount: Mount,
    pan_range: CountRange,
    link: HeadLink,
    decoder: Decoder,
    outgoing: Vec<u8>,
    incoming: [u8; 64],
    health: LinkHealth,
    answered_once: bool,
    /// The tilt range the camera accepted (its ±30° power-on range until widened).
    tilt_range: CountRange,
    zoom: ZoomModel,
    position: Option<(i16, i16)>,
    zoom_counts: Option<u16>,
    zoom_unread: bool,
    moving: bool,
    /// The targets the camera has accepted (or refused for good); `None` forces a resend.
    sent_pan_tilt: Option<(i16, i16)>,
    sent_zoom: Option<u16>,
    next_poll: Instant,
    commands_closed: bool,
}

impl<S> Session<S>
where
    S: AsyncRead + AsyncWrite + Unpin + Send,
{
    fn new(stream: S, reopen: Option<Reopen<S>>, config: Vcc4Config, link: HeadLink) -> Self {
        let zoom = config.zoom;
        Self {
            stream: Some(stream),
            reopen,
            reopen_backoff: config.reopen_backoff_min,
            mount: config.mount(),
            pan_range: config.effective_pan_range(),
            config,
            link,
            decoder: Decoder::new(),
            outgoing: Vec::with_capacity(16),
            incoming: [0; 64],
            health: LinkHealth {
                stale: true,
                ..LinkHealth::default()
            },
            answered_once: false,
            tilt_range: CountRange::TILT_POWER_ON,
            zoom,
            position: None,
            zoom_counts: None,
            zoom_unread: true,
            moving: false,
            sent_pan_tilt: None,
            sent_zoom: None,
            next_poll: Instant::now(),
            commands_closed: false,
        }
    }

    async fn run(mut self) -> Result<(), DriverError> {
        self.publish_health()
            .map_err(|_| DriverError::StateClosed)?;
        let mut first_start = true;
        let mut needs_start_up = true;
        loop {
            let result = if needs_start_up {
                self.start_up(first_start).await
            } else {
                self.step().await
            };
            match result {
                Ok(()) => {
                    if needs_start_up {
                        info!("VC-C4 head ready");
                        needs_start_up = false;
                        first_start = false;
                    }
                }
                Err(Fault::Shutdown) => break,
                Err(Fault::NoAnswer) => {
                    needs_start_up = true;
                    if self.pause(self.config.reconnect_delay).await.is_err() {
                        break;
                    }
                }
                Err(Fault::Rejected(Rejection::ModeError)) => {
                    // Local mode after a power cycle or the IR remote, or a pedestal that
                    // lost its initialisation: host mode and the start-up mend both.
                    warn!("VC-C4 mode error: re-entering host mode");
                    needs_start_up = true;
                    // Should the mode error persist, do not hammer the line.
                    if self.pause(self.config.busy_retry_delay).await.is_err() {
                        break;
                    }
                }
                Err(Fault::Rejected(rejection)) => {
                    warn!(%rejection, "VC-C4 refused a command; pausing");
                    if self.pause(self.config.reconnect_delay).await.is_err() {
                        break;
                    }
                }
                Err(Fault::BadAnswer(error)) => {
                    warn!(%error, "VC-C4 answer unusable; pausing");
                    if self.pause(self.config.reconnect_delay).await.is_err() {
                        break;
                    }
                }
                Err(Fault::LinkClosed) => {
                    self.health.connected = false;
                    self.health.stale = true;
                    self.publish_health()
                        .map_err(|_| DriverError::StateClosed)?;
                    // Let go of the old port before opening it again: its pump threads
                    // end, and release the port, once the driver's end is gone.
                    self.stream = None;
                    if self.reopen.is_none() {
                        warn!(
                            "VC-C4 stream closed; it cannot be reopened, the head stays unavailable until shutdown"
                        );
                        self.link.shutdown.cancelled().await;
                        return Ok(());
                    }
                    match self.reopen_port().await {
                        Ok(()) => needs_start_up = true,
                        Err(Fault::StateClosed) => return Err(DriverError::StateClosed),
                        Err(_) => return Ok(()),
                    }
                }
                Err(Fault::StateClosed) => return Err(DriverError::StateClosed),
                Err(Fault::Encode(error)) => return Err(DriverError::Config(error.to_string())),
            }
        }
        self.park().await;
        Ok(())
    }

    /// Host mode, camera on, initialise, speeds, tilt range, zoom end: everything the
    /// camera needs before it moves. Also the recovery after a mode error or a lost link,
    /// where the camera's own status decides what must be done again.
    async fn start_up(&mut self, first_start: bool) -> Result<(), Fault> {
        loop {
            match self.transact(Command::HostControlMode, OnBusy::Wait).await {
                Ok(_) => break,
                // The camera refuses host mode while its on-screen menu is open.
                Err(Fault::Rejected(Rejection::ModeError)) => {
                    warn!("VC-C4 refuses host mode (on-screen menu open?); retrying");
                    self.pause(self.config.reconnect_delay).await?;
                }
                Err(fault) => return Err(fault),
            }
        }
        self.optional(Command::TerminationNotification { on: false })
            .await?;
        let status = match self
            .transact(Command::ExtendedStatusRequest, OnBusy::Wait)
            .await
        {
            Ok(Reply::OperationStatus(status)) => Some(status),
            Ok(_) => None,
            Err(fault) => {
                Self::tolerate(fault)?;
                None
            }
        };
        if (first_start && self.config.camera_on_at_start)
            || status.is_some_and(OperationStatus::camera_off)
        {
            self.optional(Command::CameraPower { on: true }).await?;
        }
        if (first_start && self.config.initialise_at_start)
            || status.is_none_or(OperationStatus::pedestal_not_initialised)
        {
            self.initialise().await?;
        }
        let speeds = [
            Command::PanSpeed {
                pulses_per_s: self.config.pan_speed_pulses_per_s,
            },
            Command::TiltSpeed {
                pulses_per_s: self.config.tilt_speed_pulses_per_s,
            },
        ];
        for speed in speeds {
            self.optional(speed).await?;
        }
        self.widen_tilt_range().await?;
        if self.config.query_zoom_max {
            match self.transact(Command::ZoomMaxRequest, OnBusy::Wait).await {
                Ok(Reply::ZoomMax { counts }) if counts > 0 => self.zoom.max_counts = counts,
                Ok(reply) => warn!(
                    ?reply,
                    "VC-C4 zoom maximum unusable; keeping the configured one"
                ),
                Err(fault) => {
                    Self::tolerate(fault)?;
                }
            }
        }
        // The camera may have moved on its own (initialise, power cycle): send the
        // latest target again and read everything afresh.
        self.sent_pan_tilt = None;
        self.sent_zoom = None;
        self.zoom_unread = true;
        self.poll().await
    }

    async fn initialise(&mut self) -> Result<(), Fault> {
        info!("VC-C4 pedestal initialise");
        self.transact(
            Command::PedestalInitialise(self.config.initialise_mode),
            OnBusy::Wait,
        )
        .await?;
        let give_up_at = Instant::now() + self.config.initialise_timeout;
        while Instant::now() < give_up_at {
            self.pause(self.config.moving_poll_period).await?;
            match self
                .transact(Command::OperationStatusRequest, OnBusy::Wait)
                .await
            {
                Ok(Reply::OperationStatus(status))
                    if !status.pedestal_not_initialised()
                        && !status.panning()
                        && !status.tilting() =>
                {
                    return Ok(());
                }
                Ok(_) => {}
                Err(fault) => {
                    Self::tolerate(fault)?;
                }
            }
        }
        warn!("VC-C4 pedestal initialise did not report its end; carrying on");
        Ok(())
    }

    async fn widen_tilt_range(&mut self) -> Result<(), Fault> {
        let wanted = self.config.effective_tilt_range();
        if wanted == CountRange::TILT_POWER_ON {
            self.tilt_range = wanted;
            return Ok(());
        }
        let command = Command::MovableRange {
            axis: Axis::Tilt,
            range: wanted,
        };
        for _ in 0..self.config.tilt_range_attempts.max(1) {
            match self.transact(command, OnBusy::Wait).await {
                Ok(_) => {
                    self.tilt_range = wanted;
                    return Ok(());
                }
                Err(fault) => {
                    Self::tolerate(fault)?;
                }
            }
        }
        // Targets the camera would refuse are clamped away instead.
        self.tilt_range = CountRange {
            min_counts: wanted.min_counts.max(CountRange::TILT_POWER_ON.min_counts),
            max_counts: wanted.max_counts.min(CountRange::TILT_POWER_ON.max_counts),
        };
        warn!(range = ?self.tilt_range, "VC-C4 refused the tilt range; keeping its default");
        Ok(())
    }

    /// One turn of the main loop: carry a new target to the camera, or poll, or wait.
    async fn step(&mut self) -> Result<(), Fault> {
        let latest = *self.link.commands.borrow_and_update();
        if let Some(target) = latest.and_then(|command| self.target_of(&command)) {
            let pan_tilt = (target.pan_counts, target.tilt_counts);
            if self.sent_pan_tilt != Some(pan_tilt) {
                let command = Command::PanTiltAbsolute {
                    pan_counts: target.pan_counts,
                    tilt_counts: target.tilt_counts,
                };
                let accepted = self
                    .send_move(command, OnBusy::StopWith(Command::PanTiltStop))
                    .await?;
                if accepted.is_some() {
                    self.sent_pan_tilt = Some(pan_tilt);
                }
                return Ok(());
            }
            if self.sent_zoom != Some(target.zoom_counts) {
                let command = Command::ZoomPosition {
                    counts: target.zoom_counts,
                };
                let accepted = self
                    .send_move(command, OnBusy::StopWith(Command::ZoomStop))
                    .await?;
                if accepted.is_some() {
                    self.sent_zoom = Some(target.zoom_counts);
                    self.zoom_unread = true;
                }
                return Ok(());
            }
        }
        if Instant::now() >= self.next_poll {
            return self.poll().await;
        }
        self.wait_for_work().await
    }

    /// Sends a move. `Some` once the camera is done with this target: accepted, or
    /// refused for good (a parameter error would repeat forever); `None` to try again.
    async fn send_move(&mut self, command: Command, on_busy: OnBusy) -> Result<Option<()>, Fault> {
        match self.transact(command, on_busy).await {
            Ok(_) => {
                self.moving = true;
                self.next_poll = Instant::now();
                Ok(Some(()))
            }
            Err(Fault::Rejected(Rejection::ParameterError | Rejection::CommandError)) => {
                warn!(?command, "VC-C4 refused the target");
                Ok(Some(()))
            }
            Err(Fault::Rejected(Rejection::Busy)) => {
                warn!(?command, "VC-C4 stayed busy; trying again later");
                self.pause(self.config.busy_retry_delay).await?;
                Ok(None)
            }
            Err(fault) => Err(fault),
        }
    }

    /// Reads status, position and (while it changes) zoom, and publishes the head state.
    async fn poll(&mut self) -> Result<(), Fault> {
        let status = match self
            .transact(Command::OperationStatusRequest, OnBusy::Wait)
            .await?
        {
            Reply::OperationStatus(status) => status,
            _ => OperationStatus::default(),
        };
        if let Reply::PanTiltPosition {
            pan_counts,
            tilt_counts,
        } = self
            .transact(Command::PanTiltPositionRequest, OnBusy::Wait)
            .await?
        {
            self.position = Some((pan_counts, tilt_counts));
        }
        if self.zoom_unread || status.zooming() {
            if let Reply::ZoomPosition { counts } = self
                .transact(Command::ZoomPositionRequest, OnBusy::Wait)
                .await?
            {
                self.zoom_counts = Some(counts);
            }
            self.zoom_unread = status.zooming();
        }
        self.moving = status.moving();
        let now = Instant::now();
        self.next_poll = now
            + if self.moving {
                self.config.moving_poll_period
            } else {
                self.config.idle_poll_period
            };
        self.publish_head()
    }

    async fn wait_for_work(&mut self) -> Result<(), Fault> {
        let Some(stream) = self.stream.as_mut() else {
            return Err(Fault::LinkClosed);
        };
        tokio::select! {
            biased;
            () = self.link.shutdown.cancelled() => Err(Fault::Shutdown),
            changed = self.link.commands.changed(), if !self.commands_closed => {
                if changed.is_err() {
                    debug!("head command channel closed; holding the last target");
                    self.commands_closed = true;
                }
                Ok(())
            }
            read = stream.read(&mut self.incoming) => match read {
                Ok(0) | Err(_) => Err(Fault::LinkClosed),
                Ok(len) => {
                    // Nothing is in flight, so whatever arrives is unsolicited.
                    for frame in self.decoder.feed(&self.incoming[..len]) {
                        debug!(?frame, "VC-C4 unsolicited frame");
                    }
                    Ok(())
                }
            },
            () = sleep_until(self.next_poll) => Ok(()),
        }
    }

    fn target_of(&self, command: &HeadCommand) -> Option<Target> {
        if !(command.pan_rad.is_finite() && command.tilt_rad.is_finite()) {
            debug!(?command, "ignoring a head command with a non-finite angle");
            return None;
        }
        Some(Target {
            pan_counts: self.pan_range.clamp(self.mount.pan_counts(command.pan_rad)),
            tilt_counts: self
                .tilt_range
                .clamp(self.mount.tilt_counts(command.tilt_rad)),
            zoom_counts: self.zoom.counts_for_ratio(command.zoom_ratio),
        })
    }

    /// A command whose refusal is not worth stopping for; link faults still count.
    async fn optional(&mut self, command: Command) -> Result<(), Fault> {
        match self.transact(command, OnBusy::Wait).await {
            Ok(_) => Ok(()),
            Err(fault) => Self::tolerate(fault),
        }
    }

    /// Lets refusals and odd answers pass (logged); passes link faults on.
    fn tolerate(fault: Fault) -> Result<(), Fault> {
        match fault {
            Fault::Rejected(Rejection::ModeError) => Err(fault),
            Fault::Rejected(_) | Fault::BadAnswer(_) => {
                warn!(?fault, "VC-C4 refused a start-up step; carrying on");
                Ok(())
            }
            other => Err(other),
        }
    }

    /// One command to its typed reply, with busy answers retried.
    async fn transact(&mut self, command: Command, on_busy: OnBusy) -> Result<Reply, Fault> {
        let give_up_at = Instant::now() + self.config.busy_give_up_after;
        loop {
            let answer = self.exchange(command).await?;
            match command.interpret(&answer) {
                Ok(reply) => return Ok(reply),
                Err(AnswerError::Rejected(Rejection::Busy)) if Instant::now() < give_up_at => {
                    debug!(?command, "VC-C4 busy; retrying");
                    if let OnBusy::StopWith(stop) = on_busy {
                        // Its answer does not matter: the move is resent either way.
                        self.exchange(stop).await?;
                    }
                    self.pause(self.config.busy_retry_delay).await?;
                }
                Err(AnswerError::Rejected(rejection)) => return Err(Fault::Rejected(rejection)),
                Err(error) => {
                    warn!(?command, %error, "VC-C4 answer does not fit the command");
                    return Err(Fault::BadAnswer(error));
                }
            }
        }
    }

    /// Sends one frame and waits for its answer; the only place that writes, so there is
    /// never more than one command in flight.
    async fn exchange(&mut self, command: Command) -> Result<Answer, Fault> {
        self.outgoing.clear();
        command
            .encode(self.config.device, &mut self.outgoing)
            .map_err(Fault::Encode)?;
        for attempt in 0..=self.config.resends_on_timeout {
            // A half frame left over from before must not complete with this answer.
            self.decoder.reset();
            let Some(stream) = self.stream.as_mut() else {
                return Err(Fault::LinkClosed);
            };
            let written = async {
                stream.write_all(&self.outgoing).await?;
                stream.flush().await
            };
            if written.await.is_err() {
                return Err(Fault::LinkClosed);
            }
            let deadline = Instant::now() + self.config.answer_timeout;
            if let Some(answer) = self.await_answer(deadline).await? {
                self.mark_answering()?;
                return Ok(answer);
            }
            debug!(?command, attempt, "VC-C4 answer timed out");
        }
        warn!(?command, "VC-C4 does not answer; link stale");
        self.health.connected = false;
        self.health.stale = true;
        self.publish_health()?;
        Err(Fault::NoAnswer)
    }

    /// The first answer from our device before `deadline`, or `None`.
    async fn await_answer(&mut self, deadline: Instant) -> Result<Option<Answer>, Fault> {
        loop {
            let Some(stream) = self.stream.as_mut() else {
                return Err(Fault::LinkClosed);
            };
            tokio::select! {
                biased;
                read = stream.read(&mut self.incoming) => {
                    let len = match read {
                        Ok(0) | Err(_) => return Err(Fault::LinkClosed),
                        Ok(len) => len,
                    };
                    let mut answer = None;
                    for frame in self.decoder.feed(&self.incoming[..len]) {
                        match frame {
                            Ok(Frame::Answer(found))
                                if found.device == self.config.device && answer.is_none() =>
                            {
                                answer = Some(found);
                            }
                            Ok(other) => debug!(?other, "VC-C4 frame while awaiting an answer"),
                            Err(error) => debug!(%error, "VC-C4 malformed frame"),
                        }
                    }
                    if answer.is_some() {
                        return Ok(answer);
                    }
                }
                () = sleep_until(deadline) => return Ok(None),
            }
        }
    }

    fn mark_answering(&mut self) -> Result<(), Fault> {
        if self.health.connected {
            return Ok(());
        }
        if self.answered_once {
            self.health.reconnects += 1;
            info!("VC-C4 answers again");
        }
        self.answered_once = true;
        self.reopen_backoff = self.config.reopen_backoff_min;
        self.health.connected = true;
        self.publish_health()
    }

    /// Reopens the failed serial port with growing pauses, until it opens or the run ends.
    async fn reopen_port(&mut self) -> Result<(), Fault> {
        let Some(reopen) = &self.reopen else {
            return Err(Fault::LinkClosed);
        };
        let (path, baud, open) = (reopen.path.clone(), reopen.baud, reopen.open);
        warn!(path, "VC-C4 link lost; reopening the port");
        loop {
            let pause = self.reopen_backoff;
            self.reopen_backoff = (pause * 2).min(self.config.reopen_backoff_max);
            self.pause(pause).await?;
            match open(&path, baud) {
                Ok(stream) => {
                    info!(path, "VC-C4 port reopened");
                    self.stream = Some(stream);
                    // A fresh line: no half frame from the old one may complete.
                    self.decoder.reset();
                    return Ok(());
                }
                Err(error) => debug!(path, %error, "VC-C4 port still unavailable"),
            }
        }
    }

    /// Waits, unless the run ends first.
    async fn pause(&mut self, duration: Duration) -> Result<(), Fault> {
        tokio::select! {
            biased;
            () = self.link.shutdown.cancelled() => Err(Fault::Shutdown),
            () = sleep(duration) => Ok(()),
        }
    }

    /// Leaves the head still at shutdown; a dead link has nothing to stop.
    async fn park(&mut self) {
        if self.stream.is_none() {
            return;
        }
        for stop in [Command::PanTiltStop, Command::ZoomStop] {
            if let Err(fault) = self.exchange(stop).await {
                debug!(?fault, "VC-C4 stop at shutdown not answered");
                return;
            }
        }
    }

    fn publish_head(&mut self) -> Result<(), Fault> {
        let Some((pan_counts, tilt_counts)) = self.position else {
            return self.publish_health();
        };
        let zoom_counts = self.zoom_counts.unwrap_or(0);
        let stamp = self.link.clock.now();
        let head = HeadState {
            pan_rad: self.mount.pan_rad(pan_counts),
            tilt_rad: self.mount.tilt_rad(tilt_counts),
            zoom_ratio: self.zoom.ratio_at(zoom_counts),
            horizontal_fov_rad: self.zoom.horizontal_fov_rad(zoom_counts),
            vertical_fov_rad: self.zoom.vertical_fov_rad(zoom_counts),
            moving: self.moving,
            stamp,
        };
        self.health.stale = false;
        let health = self.merged_health();
        if self.link.state.is_closed() {
            return Err(Fault::StateClosed);
        }
        self.link.state.send_modify(|state| {
            state.head = Some(head);
            state.head_link = health;
            state.updated_at = state.updated_at.max(stamp);
        });
        Ok(())
    }

    fn publish_health(&mut self) -> Result<(), Fault> {
        if self.link.state.is_closed() {
            return Err(Fault::StateClosed);
        }
        let health = self.merged_health();
        self.link.state.send_if_modified(|state| {
            let changed = state.head_link != health;
            state.head_link = health;
            changed
        });
        Ok(())
    }

    fn merged_health(&self) -> LinkHealth {
        let stats = self.decoder.stats();
        LinkHealth {
            frames_ok: stats.frames_ok,
            // The VC-C4 has no checksum; a frame of the wrong shape is the nearest thing.
            frames_bad_checksum: stats.frames_malformed,
            frames_truncated: stats.frames_truncated,
            garbage_bytes: stats.garbage_bytes,
            ..self.health
        }
    }
}

#[cfg(test)]
mod tests {
    //! The driver against the emulator in `crate::emulator`, under paused tokio time.

    use super::*;
    use crate::emulator::{Emulator, INITIALISE_DURATION, ZOOM_MAX};
    use mage_robot::{RobotState, RunClock};
    use std::sync::{Arc, Mutex};
    use tokio::sync::watch;
    use tokio::task::JoinHandle;
    use tokio_util::sync::CancellationToken;

    struct Rig {
        emulator: Emulator,
        state: watch::Receiver<RobotState>,
        commands: watch::Sender<Option<HeadCommand>>,
        shutdown: CancellationToken,
        clock: RunClock,
        driver: JoinHandle<Result<(), DriverError>>,
        history: Arc<Mutex<Vec<HeadState>>>,
    }

    fn rig_on(stream: tokio::io::DuplexStream, emulator: Emulator) -> Rig {
        rig_with(stream, emulator, Vcc4Config::default())
    }

    fn rig_with(stream: tokio::io::DuplexStream, emulator: Emulator, config: Vcc4Config) -> Rig {
        let (state_sender, state) = watch::channel(RobotState::default());
        let (commands, command_receiver) = watch::channel(None);
        let shutdown = CancellationToken::new();
        let clock = RunClock::start();
        let link = HeadLink {
            state: state_sender,
            commands: command_receiver,
            clock,
            shutdown: shutdown.clone(),
        };
        let driver = tokio::spawn(Vcc4Head::new(stream, config).run(link));
        // Every head state the driver publishes, in order.
        let history = Arc::new(Mutex::new(Vec::new()));
        let (mut watcher, record) = (state.clone(), Arc::clone(&history));
        tokio::spawn(async move {
            while watcher.changed().await.is_ok() {
                let head = watcher.borrow_and_update().head;
                if let Some(head) = head {
                    let mut record = record.lock().expect("not poisoned");
                    if record.last() != Some(&head) {
                        record.push(head);
                    }
                }
            }
        });
        Rig {
            emulator,
            state,
            commands,
            shutdown,
            clock,
            driver,
            history,
        }
    }

    fn rig() -> Rig {
        let (driver_end, camera_end) = tokio::io::duplex(256);
        let emulator = Emulator::spawn(camera_end);
        rig_on(driver_end, emulator)
    }

    impl Rig {
        async fn ready() -> Self {
            let rig = rig();
            tokio::time::sleep(INITIALISE_DURATION + Duration::from_secs(1)).await;
            rig
        }

        fn head(&self) -> HeadState {
            self.state
                .borrow()
                .head
                .expect("a head state was published")
        }

        fn link(&self) -> LinkHealth {
            self.state.borrow().head_link
        }

        fn aim(&self, pan_deg: f64, tilt_deg: f64, zoom_ratio: f64) {
            self.commands.send_replace(Some(HeadCommand {
                pan_rad: pan_deg.to_radians(),
                tilt_rad: tilt_deg.to_radians(),
                zoom_ratio,
                issued_at: self.clock.now(),
            }));
        }

        fn received(&self) -> Vec<Command> {
            self.emulator.camera().commands()
        }

        fn count(&self, wanted: Command) -> usize {
            self.received().iter().filter(|&&c| c == wanted).count()
        }
    }

    fn degrees(radians: f64) -> f64 {
        radians.to_degrees()
    }

    fn assert_near(actual_deg: f64, expected_deg: f64) {
        assert!(
            (actual_deg - expected_deg).abs() <= crate::DEGREES_PER_COUNT,
            "{actual_deg}° is not {expected_deg}°"
        );
    }

    #[tokio::test(start_paused = true)]
    async fn start_up_takes_control_initialises_and_widens_the_tilt_range() {
        let rig = Rig::ready().await;
        let received = rig.received();
        assert_eq!(
            received[..5],
            [
                Command::HostControlMode,
                Command::TerminationNotification { on: false },
                Command::ExtendedStatusRequest,
                Command::CameraPower { on: true },
                Command::PedestalInitialise(InitialiseMode::EndAtHome),
            ]
        );
        // The driver polls the status until the initialise ends, then configures.
        let after_initialise: Vec<_> = received[5..]
            .iter()
            .copied()
            .skip_while(|&c| c == Command::OperationStatusRequest)
            .take(7)
            .collect();
        assert_eq!(
            after_initialise,
            [
                Command::PanSpeed { pulses_per_s: 800 },
                Command::TiltSpeed { pulses_per_s: 622 },
                Command::MovableRange {
                    axis: Axis::Tilt,
                    range: CountRange::TILT_HARDWARE
                },
                Command::ZoomMaxRequest,
                Command::OperationStatusRequest,
                Command::PanTiltPositionRequest,
                Command::ZoomPositionRequest,
            ]
        );
        assert_eq!(rig.emulator.camera().tilt_range, CountRange::TILT_HARDWARE);
        let head = rig.head();
        assert_eq!(
            (head.pan_rad, head.tilt_rad, head.moving),
            (0.0, 0.0, false)
        );
        assert!((head.zoom_ratio - 1.0).abs() < 1e-12);
        assert!((degrees(head.horizontal_fov_rad) - 45.0).abs() < 1e-9);
        let link = rig.link();
        assert!(link.connected && !link.stale, "{link:?}");
        assert_eq!(link.garbage_bytes, 0);
    }

    #[tokio::test(start_paused = true)]
    async fn a_move_is_polled_while_moving_and_converted_to_rep103() {
        let rig = Rig::ready().await;
        let commanded_at = rig.clock.now();
        // 45° counter-clockwise is 45° to the camera's left: negative camera counts.
        rig.aim(45.0, 60.0, 1.0);
        tokio::time::sleep(Duration::from_secs(3)).await;
        assert!(rig.received().contains(&Command::PanTiltAbsolute {
            pan_counts: -400,
            tilt_counts: 533
        }));
        let head = rig.head();
        assert_near(degrees(head.pan_rad), 45.0);
        assert_near(degrees(head.tilt_rad), 60.0);
        assert!(!head.moving);

        let history = rig.history.lock().expect("not poisoned").clone();
        let moving: Vec<_> = history
            .iter()
            .filter(|head| head.moving && head.stamp >= commanded_at)
            .collect();
        assert!(
            moving
                .iter()
                .any(|head| degrees(head.pan_rad) > 1.0 && degrees(head.pan_rad) < 44.0),
            "no position between start and target: {moving:?}"
        );
        // At least five head states a second while moving (HeadDriver MUST 1).
        for pair in moving.windows(2) {
            assert!(pair[1].stamp - pair[0].stamp <= Duration::from_millis(200));
        }
        // Pan needs 0.5 s, tilt 533 counts at 622 pulses/s ≈ 0.86 s.
        let last_moving = moving.last().expect("seen moving").stamp - commanded_at;
        assert!(last_moving >= Duration::from_millis(700), "{last_moving:?}");
    }

    #[tokio::test(start_paused = true)]
    async fn zoom_follows_the_ratio_with_the_units_own_maximum() {
        let rig = Rig::ready().await;
        rig.aim(0.0, 0.0, 4.0);
        tokio::time::sleep(Duration::from_secs(4)).await;
        let model = ZoomModel {
            max_counts: ZOOM_MAX,
            ..ZoomModel::default()
        };
        let expected = model.counts_for_ratio(4.0);
        assert!(
            rig.received()
                .contains(&Command::ZoomPosition { counts: expected })
        );
        let head = rig.head();
        assert!((head.zoom_ratio - 4.0).abs() < 0.01, "{head:?}");
        assert!(head.horizontal_fov_rad < 45.0_f64.to_radians() / 3.0);
        assert!(!head.moving);
    }

    #[tokio::test(start_paused = true)]
    async fn busy_answers_are_retried_until_the_move_is_accepted() {
        let rig = Rig::ready().await;
        rig.emulator.camera().busy_answers = 3;
        rig.aim(-30.0, 10.0, 1.0);
        tokio::time::sleep(Duration::from_secs(2)).await;
        let target = Command::PanTiltAbsolute {
            pan_counts: 267,
            tilt_counts: 89,
        };
        assert!(rig.count(target) >= 2, "{:?}", rig.received());
        let head = rig.head();
        assert_near(degrees(head.pan_rad), -30.0);
        assert_near(degrees(head.tilt_rad), 10.0);
        assert!(rig.link().connected);
    }

    #[tokio::test(start_paused = true)]
    async fn a_new_target_mid_move_stops_the_old_move_and_wins() {
        let rig = Rig::ready().await;
        rig.aim(-90.0, 0.0, 1.0);
        tokio::time::sleep(Duration::from_millis(300)).await;
        rig.aim(90.0, 0.0, 1.0);
        tokio::time::sleep(Duration::from_secs(4)).await;
        let received = rig.received();
        let second = Command::PanTiltAbsolute {
            pan_counts: -800,
            tilt_counts: 0,
        };
        let first_try = received
            .iter()
            .position(|&c| c == second)
            .expect("new target sent");
        assert!(received[first_try..].contains(&Command::PanTiltStop));
        assert_near(degrees(rig.head().pan_rad), 90.0);
    }

    #[tokio::test(start_paused = true)]
    async fn targets_are_clamped_to_the_heads_range() {
        let rig = Rig::ready().await;
        rig.aim(170.0, -80.0, 1e6);
        tokio::time::sleep(Duration::from_secs(5)).await;
        assert!(rig.received().contains(&Command::PanTiltAbsolute {
            pan_counts: -889,
            tilt_counts: -267
        }));
        assert!(
            rig.received()
                .contains(&Command::ZoomPosition { counts: ZOOM_MAX })
        );
        let head = rig.head();
        assert_near(degrees(head.pan_rad), 100.0);
        assert_near(degrees(head.tilt_rad), -30.0);
    }

    #[tokio::test(start_paused = true)]
    async fn an_inverted_head_flips_both_signs_and_keeps_its_pedestal_ranges() {
        let (driver_end, camera_end) = tokio::io::duplex(256);
        let emulator = Emulator::spawn(camera_end);
        let config = Vcc4Config {
            inverted: true,
            ..Vcc4Config::default()
        };
        let rig = rig_with(driver_end, emulator, config);
        tokio::time::sleep(INITIALISE_DURATION + Duration::from_secs(1)).await;
        assert!(rig.received().contains(&Command::MovableRange {
            axis: Axis::Tilt,
            range: CountRange::TILT_HARDWARE
        }));
        // 45° counter-clockwise and 20° up, seen from the robot: right and down, seen
        // from the head hanging upside down.
        rig.aim(45.0, 20.0, 1.0);
        tokio::time::sleep(Duration::from_secs(2)).await;
        assert!(rig.received().contains(&Command::PanTiltAbsolute {
            pan_counts: 400,
            tilt_counts: -178
        }));
        let head = rig.head();
        assert_near(degrees(head.pan_rad), 45.0);
        assert_near(degrees(head.tilt_rad), 20.0);
        // Looking down at the floor, 80° below the robot's horizon, is the pedestal's
        // 80° up; 40° up is past its 30° down, and is clamped there.
        rig.aim(-120.0, -80.0, 1.0);
        tokio::time::sleep(Duration::from_secs(4)).await;
        assert!(rig.received().contains(&Command::PanTiltAbsolute {
            pan_counts: -889,
            tilt_counts: 711
        }));
        let head = rig.head();
        assert_near(degrees(head.pan_rad), -100.0);
        assert_near(degrees(head.tilt_rad), -80.0);
        rig.aim(0.0, 40.0, 1.0);
        tokio::time::sleep(Duration::from_secs(4)).await;
        let head = rig.head();
        assert_near(degrees(head.tilt_rad), 30.0375);
    }

    #[test]
    fn ranges_default_to_the_mounts_hardware_and_stay_within_it() {
        let normal = Vcc4Config::default();
        assert_eq!(normal.effective_pan_range(), CountRange::PAN_HARDWARE);
        assert_eq!(normal.effective_tilt_range(), CountRange::TILT_HARDWARE);
        let inverted = Vcc4Config {
            inverted: true,
            pan_range: Some(CountRange {
                min_counts: -2000,
                max_counts: 100,
            }),
            ..Vcc4Config::default()
        };
        assert_eq!(
            inverted.effective_pan_range(),
            CountRange {
                min_counts: -889,
                max_counts: 100
            }
        );
        assert_eq!(inverted.effective_tilt_range(), CountRange::TILT_HARDWARE);
        let empty = Vcc4Config {
            tilt_range: Some(CountRange {
                min_counts: 10,
                max_counts: -10,
            }),
            ..Vcc4Config::default()
        };
        assert_eq!(
            empty.validate(),
            Err(Vcc4ConfigError::EmptyRange {
                axis: "tilt",
                min_counts: 10,
                max_counts: -10
            })
        );
        // Beyond the pedestal's ±100°: nothing left to aim at.
        let beyond = Vcc4Config {
            pan_range: Some(CountRange {
                min_counts: 1000,
                max_counts: 1200,
            }),
            ..Vcc4Config::default()
        };
        assert!(matches!(
            beyond.validate(),
            Err(Vcc4ConfigError::EmptyRange { axis: "pan", .. })
        ));
    }

    #[tokio::test(start_paused = true)]
    async fn a_bad_config_ends_the_driver_with_a_config_error() {
        let (driver_end, camera_end) = tokio::io::duplex(256);
        let config = Vcc4Config {
            baud: 300,
            ..Vcc4Config::default()
        };
        let rig = rig_with(driver_end, Emulator::spawn(camera_end), config);
        let result = rig.driver.await.expect("not panicked");
        assert!(matches!(result, Err(DriverError::Config(ref message)) if message.contains("300")));
    }

    #[tokio::test(start_paused = true)]
    async fn a_mode_error_is_recovered_by_re_entering_host_mode() {
        let rig = Rig::ready().await;
        // Someone took local control with the IR remote.
        rig.emulator.camera().host_mode = false;
        tokio::time::sleep(Duration::from_secs(2)).await;
        assert_eq!(rig.count(Command::HostControlMode), 2);
        assert!(rig.emulator.camera().host_mode);
        // The pedestal kept its initialisation, so it is not searched again.
        assert_eq!(
            rig.count(Command::PedestalInitialise(InitialiseMode::EndAtHome)),
            1
        );
        rig.aim(20.0, 0.0, 1.0);
        tokio::time::sleep(Duration::from_secs(1)).await;
        assert_near(degrees(rig.head().pan_rad), 20.0);
    }

    #[tokio::test(start_paused = true)]
    async fn a_power_cycled_camera_is_initialised_again() {
        let rig = Rig::ready().await;
        rig.aim(20.0, 0.0, 1.0);
        tokio::time::sleep(Duration::from_secs(1)).await;
        {
            let mut camera = rig.emulator.camera();
            camera.host_mode = false;
            camera.initialised = false;
        }
        tokio::time::sleep(INITIALISE_DURATION + Duration::from_secs(3)).await;
        assert_eq!(
            rig.count(Command::PedestalInitialise(InitialiseMode::EndAtHome)),
            2
        );
        // The initialise ended at home; the latest target is sent again.
        assert_near(degrees(rig.head().pan_rad), 20.0);
    }

    #[tokio::test(start_paused = true)]
    async fn silence_marks_the_link_stale_and_it_recovers() {
        let rig = Rig::ready().await;
        let before = rig.received().len();
        rig.emulator.camera().mute = true;
        // The idle poll comes within a second; then 300 ms, a resend, 300 ms more.
        tokio::time::sleep(Duration::from_millis(1700)).await;
        let link = rig.link();
        assert!(link.stale && !link.connected, "{link:?}");
        let silent = rig.received()[before..].to_vec();
        assert!(
            silent.len() >= 2 && silent[0] == silent[1],
            "resent once: {silent:?}"
        );

        rig.emulator.camera().mute = false;
        tokio::time::sleep(Duration::from_secs(3)).await;
        let link = rig.link();
        assert!(link.connected && !link.stale, "{link:?}");
        assert_eq!(link.reconnects, 1);
        assert!(
            rig.count(Command::HostControlMode) >= 2,
            "start-up ran again"
        );
    }

    #[tokio::test(start_paused = true)]
    async fn a_noisy_line_is_counted_and_survived() {
        let rig = rig();
        rig.emulator.camera().noisy = true;
        tokio::time::sleep(INITIALISE_DURATION + Duration::from_secs(1)).await;
        rig.aim(10.0, 10.0, 1.0);
        tokio::time::sleep(Duration::from_secs(1)).await;
        assert_near(degrees(rig.head().pan_rad), 10.0);
        let link = rig.link();
        assert!(link.connected && !link.stale);
        assert!(
            link.garbage_bytes > 0 && link.frames_truncated > 0,
            "{link:?}"
        );
    }

    #[tokio::test(start_paused = true)]
    async fn shutdown_stops_the_head_and_returns_ok() {
        let rig = Rig::ready().await;
        rig.aim(-60.0, 0.0, 2.0);
        tokio::time::sleep(Duration::from_millis(200)).await;
        rig.shutdown.cancel();
        let result = rig.driver.await.expect("driver task not panicked");
        assert_eq!(result, Ok(()));
        let received = rig.emulator.camera().commands();
        assert_eq!(
            received[received.len() - 2..],
            [Command::PanTiltStop, Command::ZoomStop]
        );
        let (pan, _) = rig.emulator.camera().pan_tilt();
        assert!(pan < 533.0, "stopped short of the target, at {pan}");
    }

    #[tokio::test(start_paused = true)]
    async fn a_closed_stream_leaves_the_link_down_until_shutdown() {
        let (driver_end, camera_end) = tokio::io::duplex(256);
        let (spare_end, _unused) = tokio::io::duplex(1);
        let rig = rig_on(driver_end, Emulator::spawn(spare_end));
        drop(camera_end);
        tokio::time::sleep(Duration::from_millis(100)).await;
        let link = rig.link();
        assert!(!link.connected && link.stale);
        assert!(!rig.driver.is_finished());
        rig.shutdown.cancel();
        assert_eq!(rig.driver.await.expect("not panicked"), Ok(()));
    }
}
