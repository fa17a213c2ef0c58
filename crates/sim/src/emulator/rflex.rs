//! The virtual rFlex controller: a [`Simulation`] behind the controller's byte protocol
//! (rflex.md §3, §8). It decodes the host's command frames with its own codec
//! ([`super::wire`], from the notes' byte tables, not `mage-rflex`'s), drives the
//! simulated base with them, and streams odometry, sonar, IR, bumper and status reports
//! in the real format of the chosen [`RflexProfile`], paced at the line's baud rate. A
//! ring dispenser on one of its digital outputs lays rings in the world when the host
//! pulses it.

use super::faults::{FaultState, LineNoise, RflexFaults};
use super::line::{LineCounters, OutputLine, ReportStream, StreamCounts};
use super::plan::{FaultPlan, PlanStep};
use super::wire::{ControllerReport, Echo, HostCommand, HostDecoder, IrBankValues, ProtocolError};
use crate::camera::PlacedRing;
use crate::simulation::{GroundTruth, SimConfig, SimError, Simulation};
use crate::world::World;
use mage_rflex::{BumperStyle, DioOutput, RflexProfile};
use mage_robot::{MotionCommand, RobotState, Stamp, normalize_angle};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::sync::watch;
use tokio::time::{Instant, MissedTickBehavior, interval, sleep_until};
use tokio_util::sync::CancellationToken;

/// How the virtual controller behaves where the protocol leaves it open (rflex.md §9).
#[derive(Debug, Clone, PartialEq)]
pub struct ControllerOptions {
    /// Send a literal 0x1B inside a frame as `1B 00`, as the real controller appears to
    /// (§2.2). Off models a verbatim controller.
    pub stuff_output: bool,
    /// Without a velocity command for this long, both axes stop (§7.6; the real value is
    /// unknown). Default 500 ms.
    pub watchdog_timeout: Duration,
    /// Stream periods below this are raised to it (§8: the Magellan Pro ROS node asks
    /// for 100 µs). Default 10 ms.
    pub min_stream_period: Duration,
    /// The encoder counters at power-on, translation then rotation; start them near
    /// `i32::MAX` to exercise the host's wrap handling.
    pub encoder_origin_raw: [i32; 2],
    /// Record when each sonar report left and each velocity frame arrived, for the
    /// latency benchmark ([`RflexHandle::take_timings`]).
    pub record_timings: bool,
    /// The ring dispenser wired to a digital output; `None` for a robot without one.
    /// Default: bit 0 of DIO address 0x50 ([`DispenserOutput::default`]).
    pub dispenser: Option<DispenserOutput>,
    /// The line's baud rate (8N1, 10 bits a byte), which paces everything the controller
    /// sends; `None` (the default) takes the profile's `link.baud`.
    pub line_baud: Option<u32>,
    /// The most line time the controller's output backlog holds: beyond it, stale
    /// reports are shed (a stream's newer report replaces its older one waiting) and
    /// counted in [`ControllerStatus::bytes_dropped_overload`]. Default 250 ms.
    pub output_backlog: Duration,
    /// Faults at planned moments on the controller's clock (`mage emulate --faults`).
    /// Default: none.
    pub faults: FaultPlan,
}

impl Default for ControllerOptions {
    fn default() -> Self {
        Self {
            stuff_output: true,
            watchdog_timeout: Duration::from_millis(500),
            min_stream_period: Duration::from_millis(10),
            encoder_origin_raw: [0, 0],
            record_timings: false,
            dispenser: Some(DispenserOutput::default()),
            line_baud: None,
            output_backlog: Duration::from_millis(250),
            faults: FaultPlan::default(),
        }
    }
}

/// Where the virtual ring dispenser listens: it lays one ring, at the robot's true
/// centre, each time a host DIO_SET (port 5, opcode 4, offset 0) turns any bit of `mask`
/// at `address` from off to on. A set that leaves the bits on, or turns them off, lays
/// nothing; a `mask` of 0 never fires.
///
/// The default, bit 0 of address 0x50, is an address no built-in profile reads bumpers
/// from (Magellan 0x40–0x41, B21r 0x40–0x4D and the heading-home switch at 0x31). Which
/// output a real robot's dispenser is wired to, no source says (rflex.md §9).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DispenserOutput {
    pub address: u8,
    pub mask: u8,
}

impl Default for DispenserOutput {
    fn default() -> Self {
        Self {
            address: 0x50,
            mask: 0x01,
        }
    }
}

impl DispenserOutput {
    /// The `--dispenser` form a host passes to pulse this output: `dio:0x50:0`
    /// (address:bit), as [`DioOutput::parse`] reads it. A mask of several bits (or
    /// none) has no such form and prints as `dio:0x50 mask 0x03`.
    #[must_use]
    pub fn spec_string(&self) -> String {
        self.to_string()
    }

    /// The single output bit the mask names; `None` for a mask of several bits or none.
    #[must_use]
    pub fn dio_output(&self) -> Option<DioOutput> {
        if self.mask.is_power_of_two() {
            let bit = u8::try_from(self.mask.trailing_zeros()).ok()?;
            DioOutput::new(self.address, bit).ok()
        } else {
            None
        }
    }
}

impl From<DioOutput> for DispenserOutput {
    fn from(output: DioOutput) -> Self {
        Self {
            address: output.address,
            mask: output.mask(),
        }
    }
}

impl std::fmt::Display for DispenserOutput {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.dio_output() {
            Some(output) => write!(f, "{output}"),
            None => write!(f, "dio:{:#04x} mask {:#04x}", self.address, self.mask),
        }
    }
}

/// The controller's on-board joystick as the emulator's JSTK_GET_STATE replies give it
/// (rflex.md §3.3): the raw axes and the buttons (bit 0 the trigger). The default is the
/// stick centred with no button held. Set it at run time with
/// [`RflexHandle::set_joystick`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct JoystickState {
    /// Left–right, raw; positive is right.
    pub x_raw: i32,
    /// Forward–back, raw; positive is forward.
    pub y_raw: i32,
    pub buttons: u8,
}

/// Host frames the controller did not act on, by cause ([`ProtocolError`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ProtocolErrorCounts {
    pub bad_checksum: u64,
    /// The length byte, or the opcode's payload layout, does not match the frame.
    pub bad_length: u64,
    pub unknown_opcode: u64,
    /// A raw 0x1B inside a host frame (§2.2, §7.1).
    pub unstuffed_escape: u64,
    /// A frame cut short by the next frame's start, or longer than any frame can be.
    pub truncated: u64,
    /// A field the controller does not take (axis, direction, run mode).
    pub bad_value: u64,
}

impl ProtocolErrorCounts {
    #[must_use]
    pub fn total(&self) -> u64 {
        self.bad_checksum
            + self.bad_length
            + self.unknown_opcode
            + self.unstuffed_escape
            + self.truncated
            + self.bad_value
    }

    /// Counts one; true if it is the first of its cause.
    fn count(&mut self, error: &ProtocolError) -> bool {
        let slot = match error {
            ProtocolError::BadChecksum { .. } => &mut self.bad_checksum,
            ProtocolError::BadLength { .. } => &mut self.bad_length,
            ProtocolError::UnknownOpcode { .. } => &mut self.unknown_opcode,
            ProtocolError::UnstuffedEscape { .. } => &mut self.unstuffed_escape,
            ProtocolError::Truncated { .. } => &mut self.truncated,
            ProtocolError::BadValue { .. } => &mut self.bad_value,
        };
        *slot += 1;
        *slot == 1
    }
}

/// What the controller has seen and done, for tests and the `mage emulate` log.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ControllerStatus {
    /// Host frames acted on.
    pub frames_received: u64,
    /// Host frames not acted on: the sum of [`Self::protocol_errors`].
    pub frames_rejected: u64,
    /// Why host frames were not acted on.
    pub protocol_errors: ProtocolErrorCounts,
    /// Host bytes outside any frame.
    pub stray_bytes: u64,
    /// Report frames the controller produced (whether or not the line carried them).
    pub frames_sent: u64,
    /// Bytes that crossed the line to the host, at its baud rate.
    pub bytes_sent: u64,
    /// Bytes of reports shed because the line could not carry them in time: the output
    /// exceeded the line's capacity (or a stall held it) for longer than the backlog.
    pub bytes_dropped_overload: u64,
    pub reports_dropped_overload: u64,
    /// The shed reports by stream.
    pub dropped_by_stream: StreamCounts,
    /// The most bytes that ever waited to go out.
    pub backlog_peak_bytes: u64,
    pub velocity_commands: u64,
    /// Times the watchdog stopped the motors.
    pub watchdog_trips: u64,
    /// True while the motors are stopped by the watchdog.
    pub watchdog_tripped: bool,
    pub brake_engaged: bool,
    pub odometry_streaming: bool,
    pub sonar_on: bool,
    pub ir_on: bool,
    pub dio_on: bool,
    /// DIO_SET commands obeyed (each answered with its ack).
    pub dio_sets: u64,
    /// JSTK_GET_STATE requests answered (each with the joystick's state of the moment).
    pub joystick_requests: u64,
    /// Rings the dispenser laid.
    pub rings_laid: u64,
    /// The body velocity the host last commanded, m/s and rad/s.
    pub commanded_m_per_s: f64,
    pub commanded_rad_per_s: f64,
}

impl ControllerStatus {
    fn take_line(&mut self, line: LineCounters) {
        self.bytes_sent = line.bytes_sent;
        self.bytes_dropped_overload = line.bytes_dropped_overload;
        self.reports_dropped_overload = line.reports_dropped_overload;
        self.dropped_by_stream = line.dropped_by_stream;
        self.backlog_peak_bytes = line.backlog_peak_bytes;
    }
}

/// One timing mark of [`ControllerOptions::record_timings`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TimingMark {
    /// The last byte of a sonar report crossed the line to the host.
    SonarReportSent(Instant),
    /// Bytes that hold the start of a velocity frame were read from the line.
    VelocityFrameArrived(Instant),
    /// The last byte of a rotation-axis velocity frame (the second of the driver's pair)
    /// was read from the line, and what it asked.
    RotationCommandReceived {
        at: Instant,
        speed_raw: u32,
        non_negative: bool,
    },
}

/// Marks kept at most; older ones are dropped.
const MAX_TIMING_MARKS: usize = 1 << 20;

/// The caller's side of a running controller: faults, truth, status, the rings its
/// dispenser laid, and its on-board joystick.
#[derive(Debug, Clone)]
pub struct RflexHandle {
    pub faults: RflexFaults,
    pub truth: watch::Receiver<GroundTruth>,
    pub status: watch::Receiver<ControllerStatus>,
    /// Every ring laid so far, oldest first, where it truly lies (`estimated_in_map`
    /// is `None`: the controller cannot know what the host believed), stamped on the
    /// controller's clock, which starts when it starts serving. For the emulated camera
    /// to render, and for measuring; the layers never see it.
    pub rings: watch::Receiver<Vec<PlacedRing>>,
    timings: Arc<Mutex<Vec<TimingMark>>>,
    joystick: watch::Sender<JoystickState>,
}

impl RflexHandle {
    /// Moves the on-board joystick: the next JSTK_GET_STATE reply carries these raw axes
    /// and buttons (bit 0 the trigger), and every one after until it moves again.
    pub fn set_joystick(&self, x_raw: i32, y_raw: i32, buttons: u8) {
        self.joystick.send_replace(JoystickState {
            x_raw,
            y_raw,
            buttons,
        });
    }

    /// The joystick's state as the next reply will give it.
    #[must_use]
    pub fn joystick(&self) -> JoystickState {
        *self.joystick.borrow()
    }
    /// The timing marks recorded so far, emptied.
    #[must_use]
    pub fn take_timings(&self) -> Vec<TimingMark> {
        std::mem::take(
            &mut *self
                .timings
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner),
        )
    }
}

/// The virtual controller, ready to serve one byte stream ([`RflexEmulator::serve`]).
///
/// What it sends, and when:
/// - **odometry**: axis 0 then axis 1 every requested period (at least
///   [`ControllerOptions::min_stream_period`]), positions from the simulation's drifting
///   dead reckoning, as 32-bit counters that wrap;
/// - **sonar**: one echo per report, one transducer per simulation tick (the ring period
///   over the transducers: 31.25 ms on a Magellan Pro, which is its echo plus ping delay),
///   `no_echo_raw` when nothing answers;
/// - **IR**: every bank, at every reading of the simulated ring (every third tick, about
///   10 Hz), as the raw bytes the profile's `coefficient / raw²` curve reads back;
/// - **bumpers**: on every change and at the DIO period, in the profile's bit or address
///   style; **status** and **joystick** replies when asked (the joystick's state as
///   [`RflexHandle::set_joystick`] last set it; centred, no button, by default);
/// - **DIO_SET**: an 8-byte ack for each, and a ring laid in the world when it switches
///   the [`ControllerOptions::dispenser`] output on.
///
/// Everything goes out at the line's baud rate, 16 bytes (a UART FIFO) at a time. When
/// the backlog would hold more than [`ControllerOptions::output_backlog`] of line time, a
/// stream's new report takes the place of its own older one still waiting, and beyond
/// that the stream with the most reports waiting loses its oldest; every shed report is
/// counted ([`ControllerStatus::bytes_dropped_overload`]).
///
/// Host frames are read strictly (module `wire`): a frame with a bad checksum, a bad
/// length, an unknown opcode, a raw 0x1B inside it (§2.2, §7.1) or a field out of its
/// range is logged, counted in [`ControllerStatus::protocol_errors`] and not acted on.
///
/// The base starts braked; brake release lets velocity commands drive it, and the
/// watchdog stops it when they stop coming.
#[derive(Debug)]
pub struct RflexEmulator {
    profile: RflexProfile,
    options: ControllerOptions,
    simulation: Simulation,
    faults: RflexFaults,
    truth: watch::Sender<GroundTruth>,
    status_tx: watch::Sender<ControllerStatus>,
    rings: watch::Sender<Vec<PlacedRing>>,
    timings: Arc<Mutex<Vec<TimingMark>>>,
    /// The on-board joystick, as the handle sets it.
    joystick: watch::Receiver<JoystickState>,
    rng: ChaCha8Rng,
    seed: u64,
    /// Ring index → rFlex sonar id.
    sonar_ids: Vec<u8>,
}

/// One axis as the host last commanded it (MOT_AXIS_SET_DIR), raw units.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct AxisCommand {
    speed_raw: u32,
    acceleration_raw: u32,
    torque: u32,
    non_negative: bool,
}

impl AxisCommand {
    /// The signed speed in SI units, given the raw units per metre or radian.
    fn signed(self, raw_per_unit: f64) -> f64 {
        let magnitude = f64::from(self.speed_raw) / raw_per_unit;
        if self.non_negative {
            magnitude
        } else {
            -magnitude
        }
    }
}

/// Where a plan stands while serving.
#[derive(Debug)]
struct PlanCursor {
    plan: FaultPlan,
    steps: Vec<(Duration, PlanStep)>,
    next: usize,
    /// Unplug windows open now; the cable goes back when the last closes.
    unplugged: u32,
}

impl PlanCursor {
    fn new(plan: FaultPlan) -> Self {
        Self {
            steps: plan.steps(),
            plan,
            next: 0,
            unplugged: 0,
        }
    }

    fn next_at(&self, epoch: Instant) -> Option<Instant> {
        self.steps.get(self.next).map(|(at, _)| epoch + *at)
    }
}

/// The mutable controller state while serving.
struct Controller {
    status: ControllerStatus,
    decoder: HostDecoder,
    line: OutputLine,
    noise_to_host: LineNoise,
    noise_from_host: LineNoise,
    plan: PlanCursor,
    epoch: Instant,
    next_frame_id: u8,
    last_velocity_at: Option<Instant>,
    commanded: [Option<AxisCommand>; 2],
    odometry_period: Option<(Duration, u32)>,
    next_odometry_at: Option<Instant>,
    dio_period: Option<Duration>,
    next_dio_at: Option<Instant>,
    /// The pause between two pings the host asked for in SONAR_RUN (echo plus ping
    /// delay), and, when it is slower than the simulated ring, which transducer pings
    /// next and when.
    sonar_ping_gap: Duration,
    next_sonar: Option<(usize, Instant)>,
    /// The encoders, as the controller accumulates them from the wheels.
    travel_m: f64,
    heading_rad: f64,
    last_odometry_pose: mage_robot::Pose2D,
    last_odometry_distance_m: f64,
    bumpers: Vec<bool>,
    /// The digital outputs as the host last set them, one byte per DIO address.
    outputs: [u8; 256],
    scratch: RobotState,
}

impl RflexEmulator {
    /// A controller on a simulated base in `world`. `sim` gives the seed, the start pose
    /// and the models; its robot geometry is replaced by the profile's, so the host and
    /// the simulation agree on where each transducer sits.
    ///
    /// # Errors
    /// The simulation's, for a start pose in a wall or a bad model parameter.
    pub fn new(
        world: Arc<World>,
        profile: RflexProfile,
        mut sim: SimConfig,
        options: ControllerOptions,
    ) -> Result<(Self, RflexHandle), SimError> {
        sim.profile = profile.robot.clone();
        let seed = sim.seed;
        // The fault generator is seeded apart from the simulation, so that turning faults
        // on does not change the world's noise.
        let rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5EED_FA17_0000_0001);
        let simulation = Simulation::new(world, sim)?;
        let (truth, truth_rx) = watch::channel(simulation.ground_truth());
        let (status_tx, status_rx) = watch::channel(ControllerStatus {
            brake_engaged: true,
            ..ControllerStatus::default()
        });
        let (rings, rings_rx) = watch::channel(Vec::new());
        let faults = RflexFaults::default();
        let timings = Arc::new(Mutex::new(Vec::new()));
        let sonar_ids = sonar_ids_of(&profile);
        let (joystick_tx, joystick) = watch::channel(JoystickState::default());
        let handle = RflexHandle {
            faults: faults.clone(),
            truth: truth_rx,
            status: status_rx,
            rings: rings_rx,
            timings: Arc::clone(&timings),
            joystick: joystick_tx,
        };
        Ok((
            Self {
                profile,
                options,
                simulation,
                faults,
                truth,
                status_tx,
                rings,
                timings,
                joystick,
                rng,
                seed,
                sonar_ids,
            },
            handle,
        ))
    }

    /// Serves the host on `stream` until `shutdown`, or until the stream ends (a read
    /// of nothing, or a write the other end is no longer there for).
    ///
    /// # Errors
    /// Only a failed write or read of the stream ends it early.
    pub async fn serve(
        mut self,
        stream: impl AsyncRead + AsyncWrite + Unpin,
        shutdown: CancellationToken,
    ) -> std::io::Result<()> {
        let (mut reader, mut writer) = tokio::io::split(stream);
        let epoch = Instant::now();
        let odometry = self.simulation.odometry();
        let baud = self.options.line_baud.unwrap_or(self.profile.link.baud);
        let mut controller = Controller {
            status: *self.status_tx.borrow(),
            decoder: HostDecoder::default(),
            line: OutputLine::new(baud, self.options.output_backlog),
            // Each direction's noise from its own generator: noise one way does not move
            // the other's hits, nor the other faults' draws.
            noise_to_host: LineNoise::new(self.seed ^ 0x5EED_0015_E000_0002),
            noise_from_host: LineNoise::new(self.seed ^ 0x5EED_0015_E000_0003),
            plan: PlanCursor::new(self.options.faults.clone()),
            epoch,
            next_frame_id: 0,
            last_velocity_at: None,
            commanded: [None; 2],
            odometry_period: None,
            next_odometry_at: None,
            dio_period: None,
            next_dio_at: None,
            sonar_ping_gap: Duration::ZERO,
            next_sonar: None,
            travel_m: 0.0,
            heading_rad: 0.0,
            last_odometry_pose: odometry.pose_in_odom,
            last_odometry_distance_m: odometry.distance_travelled_m,
            bumpers: vec![false; self.profile.robot.bumpers.len()],
            outputs: [0; 256],
            scratch: RobotState::for_profile(&self.profile.robot),
        };
        let mut ticks = interval(self.simulation.tick_period());
        ticks.set_missed_tick_behavior(MissedTickBehavior::Delay);
        let mut buffer = [0_u8; 1024];
        let far = || Instant::now() + Duration::from_secs(3600);
        loop {
            let odometry_at = controller.next_odometry_at;
            let dio_at = controller.next_dio_at;
            let line_at = controller.line.due();
            let plan_at = controller.plan.next_at(epoch);
            tokio::select! {
                biased;
                () = shutdown.cancelled() => return Ok(()),
                // The plan first, so that a fault due now acts before anything else does.
                () = sleep_until(plan_at.unwrap_or_else(far)), if plan_at.is_some() => {
                    self.run_plan(&mut controller);
                }
                // Then the line: a UART shifts its bytes out whatever else is going on.
                () = sleep_until(line_at.unwrap_or_else(far)), if line_at.is_some() => {
                    match self.transmit(&mut controller, &mut writer).await {
                        Ok(()) => {}
                        // The host's end is gone: the stream has ended, as a read of
                        // nothing says on the other side.
                        Err(error) if host_hung_up(&error) => return Ok(()),
                        Err(error) => return Err(error),
                    }
                }
                _ = ticks.tick() => self.tick(&mut controller),
                () = sleep_until(odometry_at.unwrap_or_else(far)), if odometry_at.is_some() => {
                    self.send_odometry(&mut controller);
                }
                () = sleep_until(dio_at.unwrap_or_else(far)), if dio_at.is_some() => {
                    if let (Some(period), Some(at)) = (controller.dio_period, dio_at) {
                        controller.next_dio_at = Some(at + period);
                        self.send_bumpers(&mut controller);
                    }
                }
                read = reader.read(&mut buffer) => {
                    let count = read?;
                    if count == 0 {
                        return Ok(());
                    }
                    self.receive(&mut controller, &buffer[..count]);
                }
            }
            self.take_fault_requests(&mut controller);
            controller.status.take_line(controller.line.counters());
            controller.status.stray_bytes = controller.decoder.stray_bytes();
            self.status_tx.send_if_modified(|status| {
                let changed = *status != controller.status;
                *status = controller.status;
                changed
            });
        }
    }

    fn now(controller: &Controller) -> Stamp {
        Instant::now().saturating_duration_since(controller.epoch)
    }

    fn timestamp(controller: &Controller) -> u32 {
        // The controller's clock unit is unknown (§3.3): milliseconds, wrapping.
        (Self::now(controller).as_millis() & u128::from(u32::MAX)) as u32
    }

    /// Every step of the plan that is due.
    fn run_plan(&mut self, controller: &mut Controller) {
        let elapsed = Self::now(controller);
        while let Some(&(at, step)) = controller.plan.steps.get(controller.plan.next) {
            if at > elapsed {
                break;
            }
            controller.plan.next += 1;
            tracing::info!(?at, ?step, "rflex emulator: planned fault");
            match step {
                PlanStep::Rates => {
                    let rates = controller.plan.plan.rates_at(elapsed);
                    let sets_frame_rates = controller.plan.plan.sets_frame_rates();
                    self.faults.set_noise(rates.noise_per_byte);
                    if sets_frame_rates {
                        self.faults.set_rates(super::FaultRates {
                            garbage: rates.garbage,
                            bad_checksum: rates.bad_checksum,
                            truncation: rates.truncation,
                        });
                    }
                }
                PlanStep::DropSonar => self.faults.drop_sonar(),
                PlanStep::BrakeOn => self.faults.engage_brake(),
                PlanStep::Stall(lasting) => {
                    controller.line.hold(Instant::now() + lasting);
                    self.faults.lock().counters.stalls += 1;
                }
                PlanStep::Unplug => {
                    controller.plan.unplugged += 1;
                    let mut faults = self.faults.lock();
                    faults.dropped = true;
                    faults.counters.unplugs += 1;
                }
                PlanStep::Replug => {
                    controller.plan.unplugged = controller.plan.unplugged.saturating_sub(1);
                    if controller.plan.unplugged == 0 {
                        self.faults.restore_link();
                    }
                }
            }
        }
        self.take_fault_requests(controller);
    }

    /// Acts on the faults requested through the handle (or the plan) since last time.
    fn take_fault_requests(&self, controller: &mut Controller) {
        let mut faults = self.faults.lock();
        if std::mem::take(&mut faults.drop_sonar_once) {
            faults.counters.sonar_drops += 1;
            controller.status.sonar_on = false;
            tracing::info!("rflex emulator: the sonar run was forgotten");
        }
        if std::mem::take(&mut faults.brake_once) {
            faults.counters.brake_engagements += 1;
            controller.status.brake_engaged = true;
            tracing::info!("rflex emulator: the brake engaged");
        }
    }

    /// One step of the simulated base, then the reports it gives rise to.
    fn tick(&mut self, controller: &mut Controller) {
        let now = Self::now(controller);
        let command = self.motion_command(controller, now);
        self.simulation.step(command.as_ref(), now);
        self.simulation.publish(&mut controller.scratch);
        self.truth.send_replace(self.simulation.ground_truth());
        self.update_encoders(controller);

        if controller.status.sonar_on {
            let fired = self.sonar_to_report(controller, now);
            if let Some(reading) = fired
                && let Some(&id) = self.sonar_ids.get(reading.index)
            {
                let range_raw = reading.range_m.map_or(self.profile.sonar.no_echo_raw, |m| {
                    let raw = (m * self.profile.sonar.raw_per_m).round();
                    let raw = raw.clamp(0.0, f64::from(u16::MAX - 1)) as u16;
                    if raw == self.profile.sonar.no_echo_raw {
                        raw - 1
                    } else {
                        raw
                    }
                });
                let report = ControllerReport::Sonar {
                    retval: 0,
                    timestamp: Self::timestamp(controller),
                    echoes: vec![Echo { id, range_raw }],
                };
                let mut bytes = Vec::new();
                self.frame(controller, &report, &mut bytes);
                let marked = self.options.record_timings;
                self.enqueue(controller, ReportStream::Sonar, bytes, marked);
            }
        }
        // The rate of the real IR reports is unknown (§8): one per reading of the
        // simulated ring, every third tick (about 10 Hz).
        let ir_read = controller
            .scratch
            .ir
            .iter()
            .flatten()
            .any(|reading| reading.stamp == now);
        if controller.status.ir_on && ir_read {
            let report = self.ir_report(controller);
            let mut bytes = Vec::new();
            self.frame(controller, &report, &mut bytes);
            self.enqueue(controller, ReportStream::Ir, bytes, false);
        }
        let bumpers: Vec<bool> = controller
            .scratch
            .bumpers
            .iter()
            .map(|reading| reading.is_some_and(|reading| reading.pressed))
            .collect();
        if bumpers != controller.bumpers {
            controller.bumpers = bumpers;
            if controller.status.dio_on {
                self.send_bumpers(controller);
            }
        }
    }

    /// The velocity the motors run at now: none while braked or after the watchdog.
    fn motion_command(&self, controller: &mut Controller, now: Stamp) -> Option<MotionCommand> {
        let fresh = controller
            .last_velocity_at
            .is_some_and(|at| at.elapsed() <= self.options.watchdog_timeout);
        // A braked base has nothing to stop: the host's shutdown sequence ends that way.
        if !fresh
            && controller.last_velocity_at.is_some()
            && !controller.status.watchdog_tripped
            && !controller.status.brake_engaged
        {
            controller.status.watchdog_tripped = true;
            controller.status.watchdog_trips += 1;
            tracing::debug!("rflex emulator: watchdog stopped the motors");
        }
        if controller.status.brake_engaged || !fresh {
            return None;
        }
        let odometry = &self.profile.odometry;
        let signed = |axis: Option<AxisCommand>, raw_per_unit: f64| {
            axis.map_or(0.0, |axis| axis.signed(raw_per_unit))
        };
        Some(MotionCommand {
            translate_m_per_s: signed(controller.commanded[0], odometry.distance_raw_per_m),
            rotate_rad_per_s: signed(controller.commanded[1], odometry.angle_raw_per_rad),
            issued_at: now,
        })
    }

    /// The wheels' encoders follow the simulated odometry (its drift included): the
    /// signed travel along the heading, and the unwrapped heading.
    fn update_encoders(&self, controller: &mut Controller) {
        let odometry = self.simulation.odometry();
        let before = controller.last_odometry_pose;
        let after = odometry.pose_in_odom;
        let turn_rad = normalize_angle(after.theta_rad - before.theta_rad);
        let mid_heading = before.theta_rad + turn_rad / 2.0;
        let along_m = (after.x_m - before.x_m) * mid_heading.cos()
            + (after.y_m - before.y_m) * mid_heading.sin();
        let travelled_m = odometry.distance_travelled_m - controller.last_odometry_distance_m;
        controller.travel_m += if along_m < 0.0 {
            -travelled_m
        } else {
            travelled_m
        };
        controller.heading_rad += turn_rad;
        controller.last_odometry_pose = after;
        controller.last_odometry_distance_m = odometry.distance_travelled_m;
    }

    fn send_odometry(&mut self, controller: &mut Controller) {
        let Some((period, mask)) = controller.odometry_period else {
            controller.next_odometry_at = None;
            return;
        };
        controller.next_odometry_at = controller.next_odometry_at.map(|at| at + period);
        let velocity = self.simulation.odometry().velocity;
        let config = &self.profile.odometry;
        let raw = |value: f64, per_unit: f64| (value * per_unit).round() as i64;
        let axes = [
            (
                raw(controller.travel_m, config.distance_raw_per_m),
                raw(velocity.translate_m_per_s, config.distance_raw_per_m),
            ),
            (
                raw(controller.heading_rad, config.angle_raw_per_rad),
                raw(velocity.rotate_rad_per_s, config.angle_raw_per_rad),
            ),
        ];
        // Both axes of one period are one report for the line: shedding half a pair
        // would leave the host's odometry waiting for the other half (§7.14).
        let mut bytes = Vec::new();
        for (axis, (position, speed)) in (0_u8..).zip(axes) {
            if mask & (1 << axis) == 0 {
                continue;
            }
            let origin = i64::from(self.options.encoder_origin_raw[usize::from(axis)]);
            let commanded = controller.commanded[usize::from(axis)];
            let report = ControllerReport::Motor {
                rv: 0,
                timestamp: Self::timestamp(controller),
                axis,
                // A 32-bit counter: keep the low 32 bits, which wraps as the hardware does.
                position_raw: (origin + position) as i32,
                velocity_raw: speed as i32,
                acceleration_raw: commanded.map_or(0, |command| command.acceleration_raw),
                torque: commanded.map_or(0, |command| command.torque),
            };
            self.frame(controller, &report, &mut bytes);
        }
        self.enqueue(controller, ReportStream::Odometry, bytes, false);
    }

    fn ir_report(&self, controller: &Controller) -> ControllerReport {
        let ir = &self.profile.ir;
        let timestamp = Self::timestamp(controller);
        let boards = ir.banks.len().saturating_sub(ir.base_bank);
        let banks = (0..boards)
            .map(|report_bank| {
                let mut values = [0_u8; 8];
                for (sensor, value) in values.iter_mut().enumerate() {
                    let range_m = self
                        .profile
                        .ir_index(report_bank, sensor)
                        .and_then(|index| controller.scratch.ir.get(index).copied().flatten())
                        .and_then(|reading| reading.range_m);
                    *value = range_m.map_or(0, |range_m| {
                        // The host reads range = coefficient / raw² (§5.3).
                        let raw = (ir.coefficient_m / range_m.max(1e-3)).sqrt().round();
                        raw.clamp(1.0, 255.0) as u8
                    });
                }
                IrBankValues {
                    timestamp,
                    values,
                    reserved: 0x80,
                }
            })
            .collect();
        ControllerReport::Ir {
            declared_banks: u8::try_from(boards).unwrap_or(u8::MAX),
            banks,
        }
    }

    /// Every bumper address's state, as one report for the line.
    fn send_bumpers(&mut self, controller: &mut Controller) {
        let base_address = self.profile.bumpers.base_address;
        let timestamp = Self::timestamp(controller);
        let mut reports = Vec::new();
        match self.profile.bumpers.style {
            BumperStyle::Bit => {
                for (group, pressed) in controller.bumpers.chunks(8).enumerate() {
                    let data = pressed
                        .iter()
                        .enumerate()
                        .filter(|(_, pressed)| **pressed)
                        .fold(0_u16, |data, (bit, _)| data | (1 << bit));
                    reports.push((group, data));
                }
            }
            BumperStyle::Addr => {
                for (panel, pressed) in controller.bumpers.iter().enumerate() {
                    reports.push((panel, u16::from(*pressed)));
                }
            }
        }
        let mut bytes = Vec::new();
        for (offset, data) in reports {
            let Some(address) = u8::try_from(offset)
                .ok()
                .and_then(|offset| base_address.checked_add(offset))
            else {
                continue;
            };
            let report = ControllerReport::Dio {
                timestamp,
                address,
                data,
            };
            self.frame(controller, &report, &mut bytes);
        }
        self.enqueue(controller, ReportStream::Dio, bytes, false);
    }

    /// The sonar reading to report this tick. At the simulated ring's pace (the host's
    /// ping delays no slower than a tick), the one that just fired; when the host asked
    /// for slower pings (a driver fitting a slow line), the ring goes round at that pace
    /// instead, each transducer reporting its latest simulated reading in turn.
    fn sonar_to_report(
        &self,
        controller: &mut Controller,
        now: mage_robot::Stamp,
    ) -> Option<mage_robot::RangeReading> {
        let tick = self.simulation.tick_period();
        if controller.sonar_ping_gap <= tick + tick / 4 {
            return controller
                .scratch
                .sonar
                .iter()
                .flatten()
                .find(|reading| reading.stamp == now)
                .copied();
        }
        let at = Instant::now();
        let (index, due) = controller.next_sonar.unwrap_or((0, at));
        if at < due {
            return None;
        }
        let count = controller.scratch.sonar.len().max(1);
        controller.next_sonar = Some(((index + 1) % count, due + controller.sonar_ping_gap));
        controller.scratch.sonar.get(index).copied().flatten()
    }

    /// Takes bytes from the host and acts on every command they complete.
    fn receive(&mut self, controller: &mut Controller, bytes: &[u8]) {
        let mut bytes = bytes.to_vec();
        {
            let mut faults = self.faults.lock();
            if faults.dropped {
                return;
            }
            let hits = controller
                .noise_from_host
                .corrupt(faults.noise_per_byte, &mut bytes);
            faults.counters.host_bytes_corrupted += hits;
        }
        if self.options.record_timings && holds_velocity_start(&bytes) {
            self.mark(TimingMark::VelocityFrameArrived(Instant::now()));
        }
        for byte in bytes {
            let Some(decoded) = controller.decoder.push(byte) else {
                continue;
            };
            match decoded.and_then(|frame| HostCommand::parse(&frame)) {
                Ok(command) => {
                    controller.status.frames_received += 1;
                    if self.options.record_timings
                        && let HostCommand::SetDirection {
                            axis: 1,
                            speed_raw,
                            non_negative,
                            ..
                        } = command
                    {
                        self.mark(TimingMark::RotationCommandReceived {
                            at: Instant::now(),
                            speed_raw,
                            non_negative,
                        });
                    }
                    self.obey(controller, command);
                }
                Err(error) => Self::refuse(controller, &error),
            }
        }
    }

    /// A host frame the controller cannot take: logged (loudly the first time of each
    /// cause), counted, not acted on.
    fn refuse(controller: &mut Controller, error: &ProtocolError) {
        let status = &mut controller.status;
        status.frames_rejected += 1;
        if status.protocol_errors.count(error) {
            tracing::warn!(%error, "rflex emulator: host frame refused (first of its kind)");
        } else {
            tracing::debug!(%error, "rflex emulator: host frame refused");
        }
    }

    fn obey(&mut self, controller: &mut Controller, command: HostCommand) {
        let status = &mut controller.status;
        match command {
            HostCommand::SetDirection {
                axis,
                speed_raw,
                acceleration_raw,
                torque,
                non_negative,
            } => {
                status.velocity_commands += 1;
                let commanded = AxisCommand {
                    speed_raw,
                    acceleration_raw,
                    torque,
                    non_negative,
                };
                controller.commanded[usize::from(axis.min(1))] = Some(commanded);
                controller.last_velocity_at = Some(Instant::now());
                status.watchdog_tripped = false;
                let odometry = &self.profile.odometry;
                if axis == 0 {
                    status.commanded_m_per_s = commanded.signed(odometry.distance_raw_per_m);
                } else {
                    status.commanded_rad_per_s = commanded.signed(odometry.angle_raw_per_rad);
                }
            }
            HostCommand::SetDefaults => {
                controller.commanded = [None; 2];
                status.commanded_m_per_s = 0.0;
                status.commanded_rad_per_s = 0.0;
            }
            HostCommand::BrakeSet => status.brake_engaged = true,
            HostCommand::BrakeRelease => status.brake_engaged = false,
            HostCommand::SystemReportRequest {
                period_us,
                axis_mask,
            } => {
                if period_us == 0 || axis_mask & 0b11 == 0 {
                    controller.odometry_period = None;
                    controller.next_odometry_at = None;
                    status.odometry_streaming = false;
                } else {
                    let period = Duration::from_micros(u64::from(period_us))
                        .max(self.options.min_stream_period);
                    controller.odometry_period = Some((period, axis_mask));
                    controller.next_odometry_at = Some(Instant::now() + period);
                    status.odometry_streaming = true;
                }
            }
            HostCommand::DioReportsRequest { period_us } => {
                if period_us == 0 {
                    controller.dio_period = None;
                    controller.next_dio_at = None;
                    status.dio_on = false;
                } else {
                    let period = Duration::from_micros(u64::from(period_us))
                        .max(self.options.min_stream_period);
                    controller.dio_period = Some(period);
                    controller.next_dio_at = Some(Instant::now() + period);
                    status.dio_on = true;
                    let ack = ControllerReport::DioReportsAck {
                        value: 0,
                        timestamp: Self::timestamp(controller),
                    };
                    self.reply(controller, &ack);
                    self.send_bumpers(controller);
                }
            }
            HostCommand::SonarRun {
                on,
                echo_delay_us,
                ping_delay_us,
                ..
            } => {
                status.sonar_on = on;
                controller.sonar_ping_gap =
                    Duration::from_micros(u64::from(echo_delay_us) + u64::from(ping_delay_us));
                controller.next_sonar = None;
            }
            HostCommand::IrRun { on, .. } => status.ir_on = on,
            HostCommand::SystemStatus => {
                let battery = &self.profile.battery;
                let voltage_v = controller
                    .scratch
                    .battery
                    .map_or(self.simulation.config().battery.full_voltage_v, |battery| {
                        battery.voltage_v
                    });
                let battery_raw =
                    ((voltage_v - battery.offset_v) / battery.volts_per_raw).round() as i32;
                let report = ControllerReport::SystemStatus {
                    timestamp: Self::timestamp(controller),
                    battery_raw,
                    brake_engaged: controller.status.brake_engaged,
                };
                self.reply(controller, &report);
            }
            HostCommand::JoystickState => {
                status.joystick_requests += 1;
                let stick = *self.joystick.borrow();
                let report = ControllerReport::Joystick {
                    timestamp: Self::timestamp(controller),
                    x: stick.x_raw,
                    y: stick.y_raw,
                    buttons: stick.buttons,
                };
                self.reply(controller, &report);
            }
            // Its effect is undocumented (§3.3); the emulator leaves the encoders alone.
            HostCommand::SetPosition { .. } => {}
            HostCommand::DioSet {
                address,
                offset,
                state,
                mask,
            } => {
                status.dio_sets += 1;
                // The offset is undocumented (§3.2): only offset 0 is taken to be the
                // output byte itself; other offsets are acknowledged and change nothing.
                if offset == 0 {
                    let output = &mut controller.outputs[usize::from(address)];
                    let before = *output;
                    let after = (before & !mask) | (state & mask);
                    *output = after;
                    let fired = self.options.dispenser.is_some_and(|dispenser| {
                        dispenser.address == address && after & !before & dispenser.mask != 0
                    });
                    if fired {
                        self.lay_ring(controller);
                    }
                }
                let ack = ControllerReport::DioSetAck {
                    retval: 0,
                    timestamp: Self::timestamp(controller),
                };
                self.reply(controller, &ack);
            }
        }
    }

    /// The dispenser drops a ring under the robot's true centre, now.
    fn lay_ring(&mut self, controller: &mut Controller) {
        let truth = self.simulation.ground_truth();
        let ring = PlacedRing {
            x_m: truth.pose.x_m,
            y_m: truth.pose.y_m,
            dropped_at: Self::now(controller),
            estimated_in_map: None,
        };
        controller.status.rings_laid += 1;
        tracing::debug!(x_m = ring.x_m, y_m = ring.y_m, "rflex emulator: ring laid");
        self.rings.send_modify(|rings| rings.push(ring));
    }

    /// An answer to a request, queued on its own.
    fn reply(&mut self, controller: &mut Controller, report: &ControllerReport) {
        let mut bytes = Vec::new();
        self.frame(controller, report, &mut bytes);
        self.enqueue(controller, ReportStream::Reply, bytes, false);
    }

    /// Appends one report's frame, with whatever line faults are due.
    fn frame(&mut self, controller: &mut Controller, report: &ControllerReport, out: &mut Vec<u8>) {
        let id = controller.next_frame_id;
        controller.next_frame_id = id.wrapping_add(1);
        let mut faults = self.faults.lock();
        let FaultState {
            rates,
            garbage_once,
            counters,
            ..
        } = &mut *faults;
        let garbage = if *garbage_once > 0 {
            std::mem::take(garbage_once)
        } else if self.rng.random::<f64>() < rates.garbage {
            self.rng.random_range(1..=16)
        } else {
            0
        };
        if garbage > 0 {
            counters.garbage_bursts += 1;
            counters.garbage_bytes += garbage as u64;
            out.extend((0..garbage).map(|_| self.rng.random::<u8>()));
        }
        let start = out.len();
        report.write(id, self.options.stuff_output, out);
        if self.rng.random::<f64>() < rates.bad_checksum {
            counters.bad_checksums += 1;
            // The port byte (after `1B 02`) is 1–6, never an escape, so flipping its low
            // bit breaks only the checksum, not the framing.
            out[start + 2] ^= 0x01;
        } else if self.rng.random::<f64>() < rates.truncation {
            counters.truncations += 1;
            let length = out.len() - start;
            let kept = self.rng.random_range(3..length - 1);
            out.truncate(start + kept);
        }
        controller.status.frames_sent += 1;
    }

    /// Hands one report's bytes to the line (and starts a stall the handle asked for).
    fn enqueue(
        &mut self,
        controller: &mut Controller,
        stream: ReportStream,
        bytes: Vec<u8>,
        marked: bool,
    ) {
        let now = Instant::now();
        if let Some(stall) = {
            let mut faults = self.faults.lock();
            let stall = faults.stall_once.take();
            if stall.is_some() {
                faults.counters.stalls += 1;
            }
            stall
        } {
            controller.line.hold(now + stall);
        }
        controller.line.push(stream, bytes, marked, now);
    }

    fn mark(&self, mark: TimingMark) {
        let mut timings = self
            .timings
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if timings.len() < MAX_TIMING_MARKS {
            timings.push(mark);
        }
    }

    /// Delivers the chunk that has crossed the line: corrupted by noise, or lost with
    /// the cable out.
    async fn transmit(
        &mut self,
        controller: &mut Controller,
        writer: &mut (impl AsyncWrite + Unpin),
    ) -> std::io::Result<()> {
        let mut landed = controller.line.take_landed(Instant::now());
        if landed.bytes.is_empty() {
            return Ok(());
        }
        {
            let mut faults = self.faults.lock();
            if faults.dropped {
                faults.counters.frames_lost_to_drop += 1;
                faults.counters.bytes_lost_to_drop += landed.bytes.len() as u64;
                return Ok(());
            }
            let hits = controller
                .noise_to_host
                .corrupt(faults.noise_per_byte, &mut landed.bytes);
            faults.counters.bytes_corrupted += hits;
        }
        writer.write_all(&landed.bytes).await?;
        writer.flush().await?;
        if landed.marked_report_done && self.options.record_timings {
            self.mark(TimingMark::SonarReportSent(Instant::now()));
        }
        Ok(())
    }
}

/// A write failed because nobody reads the other end any more.
fn host_hung_up(error: &std::io::Error) -> bool {
    matches!(
        error.kind(),
        std::io::ErrorKind::BrokenPipe
            | std::io::ErrorKind::ConnectionReset
            | std::io::ErrorKind::ConnectionAborted
            | std::io::ErrorKind::UnexpectedEof
            | std::io::ErrorKind::WriteZero
    )
}

/// Ring index → sonar id: board b's k-th transducer is id `ids_per_bank·b + k` (§5.2).
fn sonar_ids_of(profile: &RflexProfile) -> Vec<u8> {
    let per_bank = usize::from(profile.sonar.ids_per_bank);
    profile
        .sonar
        .banks
        .iter()
        .enumerate()
        .flat_map(|(bank, &count)| {
            (0..usize::from(count)).filter_map(move |k| u8::try_from(bank * per_bank + k).ok())
        })
        .collect()
}

/// The start of a velocity frame (`1B 02 02 00 07`) somewhere in the bytes.
fn holds_velocity_start(bytes: &[u8]) -> bool {
    bytes
        .windows(5)
        .any(|w| w == [0x1B, 0x02, 0x02, 0x00, 0x07])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_dispenser_output_prints_the_form_a_host_parses() {
        let default = DispenserOutput::default();
        assert_eq!(default.spec_string(), "dio:0x50:0");
        let parsed = DioOutput::parse(&default.spec_string()).unwrap();
        assert_eq!(DispenserOutput::from(parsed), default);
        let high = DispenserOutput {
            address: 0x07,
            mask: 0x80,
        };
        assert_eq!(high.to_string(), "dio:0x07:7");
        assert_eq!(high.dio_output(), DioOutput::new(0x07, 7).ok());
        let wide = DispenserOutput {
            address: 0x50,
            mask: 0x03,
        };
        assert_eq!(wide.dio_output(), None);
        assert_eq!(wide.to_string(), "dio:0x50 mask 0x03");
        // Clear of every built-in profile's bumper and switch addresses.
        for (name, _) in mage_rflex::BUILTIN_PROFILES {
            let profile = RflexProfile::load(name).unwrap();
            for address in 0..=u8::MAX {
                if !profile.bumpers_of(address, 0xFFFF).is_empty() {
                    assert_ne!(address, default.address, "{name}");
                }
            }
        }
    }

    /// The JSTK_GET_STATE request of rflex.md §6.4, as a host sends it.
    const JOYSTICK_REQUEST: [u8; 9] = [0x1B, 0x02, 0x03, 0x00, 0x00, 0x00, 0x03, 0x1B, 0x03];

    /// A controller serving one end of a pipe; the other end, and its handle.
    fn serving() -> (
        tokio::io::DuplexStream,
        RflexHandle,
        CancellationToken,
        tokio::task::JoinHandle<std::io::Result<()>>,
    ) {
        let world = World::builtin_shared("hicks").unwrap();
        let profile = RflexProfile::load("magellan-pro").unwrap();
        let start = world.default_start();
        let (emulator, handle) = RflexEmulator::new(
            world,
            profile,
            SimConfig::new(3, start),
            ControllerOptions::default(),
        )
        .unwrap();
        let (host, device) = tokio::io::duplex(1 << 16);
        let shutdown = CancellationToken::new();
        let served = tokio::spawn(emulator.serve(device, shutdown.clone()));
        (host, handle, shutdown, served)
    }

    /// Sends one joystick request and reads frames until the reply; the reply is read
    /// with the driver's codec, not the emulator's own.
    async fn ask_joystick(host: &mut tokio::io::DuplexStream) -> mage_rflex::Report {
        host.write_all(&JOYSTICK_REQUEST).await.unwrap();
        let mut decoder = mage_rflex::Decoder::new(mage_rflex::Stuffing::Auto);
        let mut buffer = [0_u8; 256];
        loop {
            let read = tokio::time::timeout(Duration::from_secs(1), host.read(&mut buffer))
                .await
                .expect("the controller answers")
                .unwrap();
            assert!(read > 0, "the controller hung up");
            decoder.push(&buffer[..read]);
            while let Some(frame) = decoder.next_frame() {
                let frame = frame.expect("a well-formed frame");
                let report = mage_rflex::Report::from_frame(&frame).expect("a known report");
                if matches!(report, mage_rflex::Report::Joystick { .. }) {
                    assert_eq!(frame.payload().len(), 13);
                    return report;
                }
            }
        }
    }

    fn stick_of(report: &mage_rflex::Report) -> JoystickState {
        match *report {
            mage_rflex::Report::Joystick { x, y, buttons, .. } => JoystickState {
                x_raw: x,
                y_raw: y,
                buttons,
            },
            _ => panic!("not a joystick reply: {report:?}"),
        }
    }

    #[tokio::test(start_paused = true)]
    async fn a_joystick_request_is_answered_with_the_handles_state_of_the_moment() {
        let (mut host, handle, shutdown, served) = serving();
        // Centred, no button, until someone moves it.
        assert_eq!(handle.joystick(), JoystickState::default());
        let first = ask_joystick(&mut host).await;
        assert_eq!(stick_of(&first), JoystickState::default());

        handle.set_joystick(-40, 75, 0b0000_0001);
        assert_eq!(
            handle.joystick(),
            JoystickState {
                x_raw: -40,
                y_raw: 75,
                buttons: 1
            }
        );
        let moved = ask_joystick(&mut host).await;
        assert_eq!(stick_of(&moved), handle.joystick());
        // A value whose bytes hold 0x1B crosses stuffed and reads back whole.
        handle.set_joystick(i32::MIN, 0x1B1B, 0x1B);
        let extreme = ask_joystick(&mut host).await;
        assert_eq!(
            stick_of(&extreme),
            JoystickState {
                x_raw: i32::MIN,
                y_raw: 0x1B1B,
                buttons: 0x1B
            }
        );
        // And it stays where it was left.
        let again = ask_joystick(&mut host).await;
        assert_eq!(stick_of(&again), stick_of(&extreme));

        let status = *handle.status.borrow();
        assert_eq!(status.joystick_requests, 4);
        assert_eq!(status.frames_rejected, 0);
        shutdown.cancel();
        served.await.unwrap().unwrap();
    }

    /// The real driver against the controller; with `joystick`, it polls at that period.
    /// Returns the state it publishes, its shutdown and the task.
    fn driven(
        host: tokio::io::DuplexStream,
        joystick: Option<Duration>,
    ) -> (
        watch::Receiver<RobotState>,
        CancellationToken,
        tokio::task::JoinHandle<Result<(), mage_robot::DriverError>>,
    ) {
        use mage_robot::BaseDriver;
        let profile = RflexProfile::load("magellan-pro").unwrap();
        let (state, state_rx) = watch::channel(RobotState::for_profile(&profile.robot));
        let (_commands, commands) = watch::channel(None);
        let shutdown = CancellationToken::new();
        let mut base = mage_rflex::RflexBase::over_stream(profile, host);
        if let Some(period) = joystick {
            base = base.with_joystick(period);
        }
        let link = mage_robot::BaseLink {
            state,
            commands,
            clock: mage_robot::RunClock::start(),
            shutdown: shutdown.clone(),
        };
        let driver = tokio::spawn(async move {
            // The command sender lives as long as the driver.
            let _commands = _commands;
            base.run(link).await
        });
        (state_rx, shutdown, driver)
    }

    #[tokio::test(start_paused = true)]
    async fn the_driver_polling_the_joystick_publishes_what_the_handle_set() {
        let (host, handle, emulator_shutdown, served) = serving();
        let (mut state, driver_shutdown, driver) = driven(host, Some(Duration::from_millis(100)));
        let centred = tokio::time::timeout(
            Duration::from_secs(2),
            state.wait_for(|state| state.joystick.is_some()),
        )
        .await
        .unwrap()
        .unwrap()
        .joystick
        .unwrap();
        assert_eq!((centred.x_raw, centred.y_raw, centred.buttons), (0, 0, 0));
        handle.set_joystick(30, -60, 1);
        let held = tokio::time::timeout(
            Duration::from_secs(2),
            state.wait_for(|state| state.joystick.is_some_and(|stick| stick.trigger_held())),
        )
        .await
        .unwrap()
        .unwrap()
        .joystick
        .unwrap();
        assert_eq!((held.x_raw, held.y_raw), (30, -60));
        assert!(held.at > centred.at);
        tokio::time::sleep(Duration::from_secs(1)).await;
        let polls = handle.status.borrow().joystick_requests;
        assert!((10..=13).contains(&polls), "{polls} polls in about 1.2 s");
        driver_shutdown.cancel();
        assert_eq!(driver.await.unwrap(), Ok(()));
        emulator_shutdown.cancel();
        served.await.unwrap().unwrap();
    }

    #[tokio::test(start_paused = true)]
    async fn the_driver_without_a_joystick_never_asks_for_it() {
        let (host, handle, emulator_shutdown, served) = serving();
        let (state, driver_shutdown, driver) = driven(host, None);
        tokio::time::sleep(Duration::from_secs(3)).await;
        let status = *handle.status.borrow();
        assert!(status.frames_received > 20, "{status:?}");
        assert_eq!(status.frames_rejected, 0);
        assert_eq!(status.joystick_requests, 0);
        assert_eq!(state.borrow().joystick, None);
        assert!(state.borrow().odometry.is_some());
        driver_shutdown.cancel();
        assert_eq!(driver.await.unwrap(), Ok(()));
        emulator_shutdown.cancel();
        served.await.unwrap().unwrap();
    }

    #[test]
    fn sonar_ids_follow_the_boards() {
        let magellan = RflexProfile::load("magellan-pro").unwrap();
        let ids = sonar_ids_of(&magellan);
        assert_eq!(ids.len(), 16);
        for (index, &id) in ids.iter().enumerate() {
            assert_eq!(magellan.sonar_index(id), Some(index));
        }
        let b21r = RflexProfile::load("b21r").unwrap();
        let ids = sonar_ids_of(&b21r);
        assert_eq!(ids.len(), 48);
        for (index, &id) in ids.iter().enumerate() {
            assert_eq!(b21r.sonar_index(id), Some(index));
        }
    }
}
