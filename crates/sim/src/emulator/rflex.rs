//! The virtual rFlex controller: a [`Simulation`] behind the controller's byte protocol
//! (rflex.md §3, §8). It decodes the host's command frames, drives the simulated base
//! with them, and streams odometry, sonar, IR, bumper and status reports in the real
//! format of the chosen [`RflexProfile`]. A ring dispenser on one of its digital outputs
//! lays rings in the world when the host pulses it.

use super::faults::{FaultState, RflexFaults};
use crate::camera::PlacedRing;
use crate::simulation::{GroundTruth, SimConfig, SimError, Simulation};
use crate::world::World;
use mage_rflex::{
    Axis, AxisVelocity, BumperStyle, Command, Decoder, DioKind, DioOutput, DioReport, IrBank,
    IrReport, MotorReport, Report, RflexProfile, SonarEcho, SonarReport, Stuffing,
};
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

/// What the controller has seen and done, for tests and the `mage emulate` log.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ControllerStatus {
    pub frames_received: u64,
    /// Host bytes that did not make a frame, or frames that named no command.
    pub frames_rejected: u64,
    pub frames_sent: u64,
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
    /// Rings the dispenser laid.
    pub rings_laid: u64,
    /// The body velocity the host last commanded, m/s and rad/s.
    pub commanded_m_per_s: f64,
    pub commanded_rad_per_s: f64,
}

/// One timing mark of [`ControllerOptions::record_timings`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TimingMark {
    /// The last byte of a sonar report was handed to the line.
    SonarReportSent(Instant),
    /// Bytes that hold the start of a velocity frame were read from the line.
    VelocityFrameArrived(Instant),
}

/// Marks kept at most; older ones are dropped.
const MAX_TIMING_MARKS: usize = 1 << 20;

/// The caller's side of a running controller: faults, truth, status, and the rings its
/// dispenser laid.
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
}

impl RflexHandle {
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
///   style; **status** and **joystick** replies when asked;
/// - **DIO_SET**: an 8-byte ack for each, and a ring laid in the world when it switches
///   the [`ControllerOptions::dispenser`] output on.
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
    rng: ChaCha8Rng,
    /// Ring index → rFlex sonar id.
    sonar_ids: Vec<u8>,
}

/// The mutable controller state while serving.
struct Controller {
    status: ControllerStatus,
    decoder: Decoder,
    epoch: Instant,
    next_frame_id: u8,
    last_velocity_at: Option<Instant>,
    commanded: [Option<AxisVelocity>; 2],
    odometry_period: Option<(Duration, u32)>,
    next_odometry_at: Option<Instant>,
    dio_period: Option<Duration>,
    next_dio_at: Option<Instant>,
    /// The encoders, as the controller accumulates them from the wheels.
    travel_m: f64,
    heading_rad: f64,
    last_odometry_pose: mage_robot::Pose2D,
    last_odometry_distance_m: f64,
    bumpers: Vec<bool>,
    /// The digital outputs as the host last set them, one byte per DIO address.
    outputs: [u8; 256],
    scratch: RobotState,
    /// Output held back by a stall, and when it goes.
    held: Vec<u8>,
    held_until: Option<Instant>,
    /// Where this tick's sonar report ends in the output, for the timing mark.
    sonar_end: Option<usize>,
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
        // The fault generator is seeded apart from the simulation, so that turning faults
        // on does not change the world's noise.
        let rng = ChaCha8Rng::seed_from_u64(sim.seed ^ 0x5EED_FA17_0000_0001);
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
        let handle = RflexHandle {
            faults: faults.clone(),
            truth: truth_rx,
            status: status_rx,
            rings: rings_rx,
            timings: Arc::clone(&timings),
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
                rng,
                sonar_ids,
            },
            handle,
        ))
    }

    /// Serves the host on `stream` until `shutdown`, or until the stream ends.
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
        let mut controller = Controller {
            status: *self.status_tx.borrow(),
            // Host drivers send verbatim; the decoder takes either reading anyway.
            decoder: Decoder::new(Stuffing::Auto),
            epoch,
            next_frame_id: 0,
            last_velocity_at: None,
            commanded: [None; 2],
            odometry_period: None,
            next_odometry_at: None,
            dio_period: None,
            next_dio_at: None,
            travel_m: 0.0,
            heading_rad: 0.0,
            last_odometry_pose: odometry.pose_in_odom,
            last_odometry_distance_m: odometry.distance_travelled_m,
            bumpers: vec![false; self.profile.robot.bumpers.len()],
            outputs: [0; 256],
            scratch: RobotState::for_profile(&self.profile.robot),
            held: Vec::new(),
            held_until: None,
            sonar_end: None,
        };
        let mut ticks = interval(self.simulation.tick_period());
        ticks.set_missed_tick_behavior(MissedTickBehavior::Delay);
        let mut buffer = [0_u8; 1024];
        let far = || Instant::now() + Duration::from_secs(3600);
        loop {
            let odometry_at = controller.next_odometry_at.unwrap_or_else(far);
            let dio_at = controller.next_dio_at.unwrap_or_else(far);
            let release_at = controller.held_until.unwrap_or_else(far);
            let mut out = Vec::new();
            tokio::select! {
                biased;
                () = shutdown.cancelled() => return Ok(()),
                () = sleep_until(release_at), if controller.held_until.is_some() => {
                    controller.held_until = None;
                    let held = std::mem::take(&mut controller.held);
                    write_raw(&mut writer, &held).await?;
                    continue;
                }
                _ = ticks.tick() => self.tick(&mut controller, &mut out),
                () = sleep_until(odometry_at), if controller.next_odometry_at.is_some() => {
                    self.send_odometry(&mut controller, &mut out);
                }
                () = sleep_until(dio_at), if controller.next_dio_at.is_some() => {
                    if let Some(period) = controller.dio_period {
                        controller.next_dio_at = Some(dio_at + period);
                        self.send_bumpers(&mut controller, &mut out);
                    }
                }
                read = reader.read(&mut buffer) => {
                    let count = read?;
                    if count == 0 {
                        return Ok(());
                    }
                    self.receive(&mut controller, &buffer[..count], &mut out);
                }
            }
            self.send(&mut controller, &mut writer, &out).await?;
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

    /// One step of the simulated base, then the reports it gives rise to.
    fn tick(&mut self, controller: &mut Controller, out: &mut Vec<u8>) {
        let now = Self::now(controller);
        let command = self.motion_command(controller, now);
        self.simulation.step(command.as_ref(), now);
        self.simulation.publish(&mut controller.scratch);
        self.truth.send_replace(self.simulation.ground_truth());
        self.update_encoders(controller);

        if controller.status.sonar_on {
            let fired = controller
                .scratch
                .sonar
                .iter()
                .flatten()
                .find(|reading| reading.stamp == now)
                .copied();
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
                let report = Report::Sonar(SonarReport {
                    retval: 0,
                    timestamp: Self::timestamp(controller),
                    echoes: vec![SonarEcho { id, range_raw }],
                });
                self.frame(controller, &report, out);
                controller.sonar_end = Some(out.len());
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
            self.frame(controller, &report, out);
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
                self.send_bumpers(controller, out);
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
        let signed = |velocity: Option<AxisVelocity>, raw_per_unit: f64| {
            velocity.map_or(0.0, |velocity| {
                let magnitude = f64::from(velocity.speed_raw) / raw_per_unit;
                if velocity.forward {
                    magnitude
                } else {
                    -magnitude
                }
            })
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

    fn send_odometry(&mut self, controller: &mut Controller, out: &mut Vec<u8>) {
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
                Axis::Translation,
                raw(controller.travel_m, config.distance_raw_per_m),
                raw(velocity.translate_m_per_s, config.distance_raw_per_m),
            ),
            (
                Axis::Rotation,
                raw(controller.heading_rad, config.angle_raw_per_rad),
                raw(velocity.rotate_rad_per_s, config.angle_raw_per_rad),
            ),
        ];
        for (slot, (axis, position, speed)) in axes.into_iter().enumerate() {
            if mask & (1 << slot) == 0 {
                continue;
            }
            let origin = i64::from(self.options.encoder_origin_raw[slot]);
            let commanded = controller.commanded[slot];
            let report = Report::Motor(MotorReport {
                rv: 0,
                timestamp: Self::timestamp(controller),
                axis,
                // A 32-bit counter: keep the low 32 bits, which wraps as the hardware does.
                position_raw: (origin + position) as i32,
                velocity_raw: speed as i32,
                acceleration_raw: commanded.map_or(0, |velocity| velocity.acceleration_raw),
                torque: commanded.map_or(0, |velocity| velocity.torque),
            });
            self.frame(controller, &report, out);
        }
    }

    fn ir_report(&self, controller: &Controller) -> Report {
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
                IrBank {
                    timestamp,
                    values,
                    reserved: 0x80,
                }
            })
            .collect();
        Report::Ir(IrReport {
            declared_banks: u8::try_from(boards).unwrap_or(u8::MAX),
            banks,
        })
    }

    fn send_bumpers(&mut self, controller: &mut Controller, out: &mut Vec<u8>) {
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
        for (offset, data) in reports {
            let Some(address) = u8::try_from(offset)
                .ok()
                .and_then(|offset| base_address.checked_add(offset))
            else {
                continue;
            };
            let report = Report::Dio(DioReport {
                kind: DioKind::Report,
                timestamp,
                address,
                data,
            });
            self.frame(controller, &report, out);
        }
    }

    /// Takes bytes from the host and acts on every command they complete.
    fn receive(&mut self, controller: &mut Controller, bytes: &[u8], out: &mut Vec<u8>) {
        if self.faults.lock().dropped {
            return;
        }
        if self.options.record_timings && holds_velocity_start(bytes) {
            self.mark(TimingMark::VelocityFrameArrived(Instant::now()));
        }
        controller.decoder.push(bytes);
        while let Some(decoded) = controller.decoder.next_frame() {
            let command = decoded
                .ok()
                .and_then(|frame| Command::from_frame(&frame).ok());
            match command {
                Some(command) => {
                    controller.status.frames_received += 1;
                    self.obey(controller, command, out);
                }
                None => controller.status.frames_rejected += 1,
            }
        }
    }

    fn obey(&mut self, controller: &mut Controller, command: Command, out: &mut Vec<u8>) {
        let status = &mut controller.status;
        match command {
            Command::SetVelocity(velocity) => {
                status.velocity_commands += 1;
                let slot = usize::from(velocity.axis.number());
                controller.commanded[slot] = Some(velocity);
                controller.last_velocity_at = Some(Instant::now());
                status.watchdog_tripped = false;
                let odometry = &self.profile.odometry;
                let signed = |raw: u32, per_unit: f64| {
                    let magnitude = f64::from(raw) / per_unit;
                    if velocity.forward {
                        magnitude
                    } else {
                        -magnitude
                    }
                };
                match velocity.axis {
                    Axis::Translation => {
                        status.commanded_m_per_s =
                            signed(velocity.speed_raw, odometry.distance_raw_per_m);
                    }
                    Axis::Rotation => {
                        status.commanded_rad_per_s =
                            signed(velocity.speed_raw, odometry.angle_raw_per_rad);
                    }
                }
            }
            Command::SetDefaults => {
                controller.commanded = [None; 2];
                status.commanded_m_per_s = 0.0;
                status.commanded_rad_per_s = 0.0;
            }
            Command::BrakeSet => status.brake_engaged = true,
            Command::BrakeRelease => status.brake_engaged = false,
            Command::SystemReportRequest {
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
            Command::DioReportsRequest { period_us } => {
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
                    let ack = Report::DioReportsAck {
                        value: 0,
                        timestamp: Self::timestamp(controller),
                    };
                    self.frame(controller, &ack, out);
                    self.send_bumpers(controller, out);
                }
            }
            Command::SonarRun { mode, .. } => status.sonar_on = mode != 0,
            Command::IrRun { mode, .. } => status.ir_on = mode != 0,
            Command::SystemStatusRequest => {
                let battery = &self.profile.battery;
                let voltage_v = controller
                    .scratch
                    .battery
                    .map_or(self.simulation.config().battery.full_voltage_v, |battery| {
                        battery.voltage_v
                    });
                let battery_raw =
                    ((voltage_v - battery.offset_v) / battery.volts_per_raw).round() as i32;
                let report = Report::SystemStatus {
                    timestamp: Self::timestamp(controller),
                    battery_raw,
                    brake_engaged: controller.status.brake_engaged,
                };
                self.frame(controller, &report, out);
            }
            Command::JoystickStateRequest => {
                let report = Report::Joystick {
                    timestamp: Self::timestamp(controller),
                    x: 0,
                    y: 0,
                    buttons: 0,
                };
                self.frame(controller, &report, out);
            }
            // Its effect is undocumented (§3.3); the emulator leaves the encoders alone.
            Command::SetPosition { .. } => {}
            Command::DioSet {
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
                let ack = Report::DioSetAck {
                    retval: 0,
                    timestamp: Self::timestamp(controller),
                };
                self.frame(controller, &ack, out);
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

    /// Appends one report's bytes, with whatever line faults are due.
    fn frame(&mut self, controller: &mut Controller, report: &Report, out: &mut Vec<u8>) {
        let id = controller.next_frame_id;
        controller.next_frame_id = id.wrapping_add(1);
        let frame = report.to_frame(id);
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
        frame.write_to(out, self.options.stuff_output);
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

    fn mark(&self, mark: TimingMark) {
        let mut timings = self
            .timings
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if timings.len() < MAX_TIMING_MARKS {
            timings.push(mark);
        }
    }

    /// Sends a batch of output, unless the link is down or a stall holds it.
    async fn send(
        &mut self,
        controller: &mut Controller,
        writer: &mut (impl AsyncWrite + Unpin),
        out: &[u8],
    ) -> std::io::Result<()> {
        let sonar_end = controller.sonar_end.take();
        if out.is_empty() {
            return Ok(());
        }
        {
            let mut faults = self.faults.lock();
            if faults.dropped {
                faults.counters.frames_lost_to_drop += 1;
                return Ok(());
            }
            if let Some(stall) = faults.stall_once.take() {
                faults.counters.stalls += 1;
                controller.held_until = Some(Instant::now() + stall);
            }
        }
        if controller.held_until.is_some() {
            controller.held.extend_from_slice(out);
            return Ok(());
        }
        match sonar_end.filter(|_| self.options.record_timings) {
            Some(end) if end <= out.len() => {
                // The sonar report goes first and alone, so that its mark is its last byte.
                write_raw(writer, &out[..end]).await?;
                self.mark(TimingMark::SonarReportSent(Instant::now()));
                write_raw(writer, &out[end..]).await
            }
            _ => write_raw(writer, out).await,
        }
    }
}

async fn write_raw(writer: &mut (impl AsyncWrite + Unpin), bytes: &[u8]) -> std::io::Result<()> {
    if bytes.is_empty() {
        return Ok(());
    }
    writer.write_all(bytes).await?;
    writer.flush().await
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
