//! The driver against a scripted controller on the other end of an in-memory pipe, under
//! paused time: the bytes it sends and what it publishes from the bytes it receives.

// The helpers below are test code too: a failed expectation should fail the test loudly.
#![allow(clippy::unwrap_used)]

use mage_rflex::{
    Axis, Command, Decoder, DioError, DioKind, DioOutput, DioPulse, DioReport, IrBank, IrReport,
    MotorReport, Report, RflexBase, RflexProfile, SonarEcho, SonarReport, Stuffing,
};
use mage_robot::{
    BaseDriver, BaseLink, DriverError, MotionCommand, RobotState, RunClock, StreamState,
};
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt, DuplexStream};
use tokio::sync::{mpsc, watch};
use tokio::task::JoinHandle;
use tokio::time::{Instant, timeout};
use tokio_util::sync::CancellationToken;

/// Longer than anything the driver should take to answer, in virtual time.
const PATIENCE: Duration = Duration::from_secs(5);

fn hex(text: &str) -> Vec<u8> {
    text.split_whitespace()
        .map(|token| u8::from_str_radix(token, 16).unwrap())
        .collect()
}

/// The driver under test and the controller's end of its line.
struct Rig {
    controller: DuplexStream,
    /// Parses what the driver sends.
    host_frames: Decoder,
    state: watch::Receiver<RobotState>,
    commands: watch::Sender<Option<MotionCommand>>,
    clock: RunClock,
    shutdown: CancellationToken,
    driver: JoinHandle<Result<(), DriverError>>,
    next_id: u8,
    /// Frames of the init sequence: five, and IR on for a calibrated ring.
    init_frames: usize,
}

impl Rig {
    fn start(profile: &str) -> Self {
        Self::start_with(profile, None)
    }

    /// A rig whose driver takes digital output pulses from the returned sender.
    fn with_outputs(profile: &str) -> (Self, mpsc::Sender<DioPulse>) {
        let (pulses, receiver) = mpsc::channel(4);
        (Self::start_with(profile, Some(receiver)), pulses)
    }

    fn start_with(profile: &str, pulses: Option<mpsc::Receiver<DioPulse>>) -> Self {
        Self::start_profile(RflexProfile::load(profile).unwrap(), pulses)
    }

    fn start_profile(profile: RflexProfile, pulses: Option<mpsc::Receiver<DioPulse>>) -> Self {
        Self::start_base(profile, pulses, None)
    }

    /// A rig whose driver polls the joystick every `period`.
    fn with_joystick(profile: &str, period: Duration) -> Self {
        Self::start_base(RflexProfile::load(profile).unwrap(), None, Some(period))
    }

    fn start_base(
        profile: RflexProfile,
        pulses: Option<mpsc::Receiver<DioPulse>>,
        joystick: Option<Duration>,
    ) -> Self {
        let init_frames = 5 + usize::from(profile.ir_in_use());
        let (driver_end, controller) = tokio::io::duplex(1 << 16);
        let (state_sender, state) = watch::channel(RobotState::for_profile(&profile.robot));
        let (commands, command_receiver) = watch::channel(None);
        let clock = RunClock::start();
        let shutdown = CancellationToken::new();
        let link = BaseLink {
            state: state_sender,
            commands: command_receiver,
            clock,
            shutdown: shutdown.clone(),
        };
        let mut base = RflexBase::over_stream(profile, driver_end);
        if let Some(pulses) = pulses {
            base = base.with_digital_outputs(pulses);
        }
        if let Some(period) = joystick {
            base = base.with_joystick(period);
        }
        let driver = tokio::spawn(base.run(link));
        Self {
            init_frames,
            controller,
            host_frames: Decoder::new(Stuffing::Verbatim),
            state,
            commands,
            clock,
            shutdown,
            driver,
            next_id: 0,
        }
    }

    /// Reads until `count` whole frames have arrived; returns their exact bytes.
    async fn read_frame_bytes(&mut self, count: usize) -> Vec<u8> {
        let mut bytes = Vec::new();
        let mut frames = 0;
        let mut buffer = [0_u8; 256];
        while frames < count {
            // Frames are read one byte at a time so that the bytes of exactly `count`
            // frames are returned, and no more.
            let read = timeout(PATIENCE, self.controller.read(&mut buffer[..1]))
                .await
                .expect("the driver keeps sending")
                .unwrap();
            assert_eq!(read, 1, "the driver closed its end");
            bytes.push(buffer[0]);
            self.host_frames.push(&buffer[..1]);
            while let Some(frame) = self.host_frames.next_frame() {
                frame.expect("the driver sends only well-formed frames");
                frames += 1;
            }
        }
        bytes
    }

    async fn next_command(&mut self) -> Command {
        self.next_command_and_bytes().await.0
    }

    async fn next_command_and_bytes(&mut self) -> (Command, Vec<u8>) {
        let bytes = self.read_frame_bytes(1).await;
        let mut decoder = Decoder::new(Stuffing::Verbatim);
        decoder.push(&bytes);
        let command = Command::from_frame(&decoder.next_frame().unwrap().unwrap()).unwrap();
        (command, bytes)
    }

    /// Every command the driver sends within `window`.
    async fn commands_for(&mut self, window: Duration) -> Vec<Command> {
        let mut seen = Vec::new();
        // A frame cut off by the end of the window is simply not counted.
        let _ = timeout(window, async {
            loop {
                seen.push(self.next_command().await);
            }
        })
        .await;
        seen
    }

    /// A frame from the controller, so that the driver counts the link as up.
    async fn link_up(&mut self) {
        self.send(&motor(Axis::Translation, 0)).await;
        self.wait_for(|state| state.base_link.connected).await;
    }

    /// Reads commands until one matches, returning it and everything before it.
    async fn command_matching(
        &mut self,
        wanted: impl Fn(&Command) -> bool,
    ) -> (Command, Vec<Command>) {
        let mut before = Vec::new();
        loop {
            let command = self.next_command().await;
            if wanted(&command) {
                return (command, before);
            }
            before.push(command);
        }
    }

    async fn skip_init(&mut self) {
        // The init frames, a stop pair and a status request.
        self.read_frame_bytes(self.init_frames + 3).await;
    }

    async fn send(&mut self, report: &Report) {
        self.next_id = self.next_id.wrapping_add(1);
        let mut bytes = Vec::new();
        report.to_frame(self.next_id).write_to(&mut bytes, true);
        self.controller.write_all(&bytes).await.unwrap();
    }

    async fn send_raw(&mut self, bytes: &[u8]) {
        self.controller.write_all(bytes).await.unwrap();
    }

    async fn wait_for(&mut self, condition: impl FnMut(&RobotState) -> bool) -> RobotState {
        timeout(PATIENCE, self.state.wait_for(condition))
            .await
            .expect("the state gets there")
            .unwrap()
            .clone()
    }

    fn command(&self, translate_m_per_s: f64, rotate_rad_per_s: f64) {
        self.commands.send_replace(Some(MotionCommand {
            translate_m_per_s,
            rotate_rad_per_s,
            issued_at: self.clock.now(),
        }));
    }
}

fn motor(axis: Axis, position_raw: i32) -> Report {
    Report::Motor(MotorReport {
        rv: 0,
        timestamp: 0,
        axis,
        position_raw,
        velocity_raw: 0,
        acceleration_raw: 0,
        torque: 0,
    })
}

fn velocity_pair(commands: &[Command]) -> Option<(u32, u32)> {
    match commands {
        [
            Command::SetVelocity(translation),
            Command::SetVelocity(rotation),
        ] if translation.axis == Axis::Translation && rotation.axis == Axis::Rotation => {
            Some((translation.speed_raw, rotation.speed_raw))
        }
        _ => None,
    }
}

#[tokio::test(start_paused = true)]
async fn a_calibrated_ir_ring_is_turned_on_and_an_uncalibrated_one_is_not() {
    let mut rig = Rig::start_profile(calibrated_magellan_pro(), None);
    let init = rig.read_frame_bytes(6).await;
    // IR on (§6.4), last of the init sequence.
    let ir_on = hex(
        "1B 02 06 00 00 15 00 00 00 00 00 00 00 46 00 00 00 0A 00 00 00 14 00 00 00 96 02 DF 1B 03",
    );
    assert!(init.ends_with(&ir_on));
    let mut uncalibrated = Rig::start("magellan-pro");
    let init = uncalibrated.read_frame_bytes(5).await;
    assert!(!init.windows(3).any(|window| window == [0x1B, 0x02, 0x06]));
}

#[tokio::test(start_paused = true)]
async fn the_init_sequence_is_sent_byte_for_byte() {
    let mut rig = Rig::start("magellan-pro");
    let expected = [
        // Odometry stream on, 100000 µs, both axes (rflex.md §6.3).
        "1B 02 02 00 22 08 00 01 86 A0 00 00 00 03 0C 1B 03",
        // Bumper reports on (§6.4).
        "1B 02 05 00 00 04 00 01 86 A0 26 1B 03",
        // Motion defaults, brake release (§6.4).
        "1B 02 02 00 0A 00 08 1B 03",
        "1B 02 02 00 0C 00 0E 1B 03",
        // Sonar on with the Magellan timing (§6.2).
        "1B 02 04 04 00 0D 00 00 75 30 00 00 04 E2 00 00 00 00 02 AC 1B 03",
        // No IR: the Magellan's ring is not calibrated (§5.3).
    ]
    .join(" ");
    assert_eq!(rig.read_frame_bytes(5).await, hex(&expected));
    // No command yet: the first velocity pair is a stop, then the first status request.
    let stop_then_status = [
        "1B 02 02 00 07 0E 00 00 00 00 00 00 00 3D 13 00 00 75 30 01 61 1B 03",
        "1B 02 02 00 07 0E 01 00 00 00 00 00 01 86 A0 00 00 88 B8 01 1C 1B 03",
        "1B 02 01 00 01 00 00 1B 03",
    ]
    .join(" ");
    assert_eq!(rig.read_frame_bytes(3).await, hex(&stop_then_status));
    let state = rig.state.borrow().clone();
    assert!(!state.base_link.connected && state.base_link.stale);
}

#[tokio::test(start_paused = true)]
async fn odometry_integrates_across_the_encoder_wrap() {
    let mut rig = Rig::start("magellan-pro");
    rig.skip_init().await;
    rig.send(&motor(Axis::Translation, i32::MAX - 1000)).await;
    rig.send(&motor(Axis::Rotation, 0)).await;
    let first = rig.wait_for(|state| state.odometry.is_some()).await;
    assert_eq!(first.odometry.unwrap().pose_in_odom.x_m, 0.0);
    assert!(first.base_link.connected && !first.base_link.stale);

    // 3128 raw forward across the wrap: 0.1 m on a Magellan Pro (31271.8 raw/m).
    rig.send(&motor(Axis::Translation, i32::MIN + 2127)).await;
    rig.send(&motor(Axis::Rotation, 0)).await;
    let moved = rig
        .wait_for(|state| {
            state
                .odometry
                .is_some_and(|odometry| odometry.pose_in_odom.x_m > 0.0)
        })
        .await;
    let odometry = moved.odometry.unwrap();
    assert!((odometry.pose_in_odom.x_m - 3128.0 / 31271.8).abs() < 1e-9);
    assert!(odometry.pose_in_odom.y_m.abs() < 1e-12);

    // A 100 m jump is a glitch: counted, not integrated.
    rig.send(&motor(Axis::Translation, i32::MIN + 2127 + 3_127_180))
        .await;
    rig.send(&motor(Axis::Rotation, 0)).await;
    let glitched = rig
        .wait_for(|state| state.base_link.implausible_jumps == 1)
        .await;
    assert_eq!(
        glitched.odometry.unwrap().pose_in_odom,
        odometry.pose_in_odom
    );
    rig.shutdown.cancel();
    assert_eq!(rig.driver.await.unwrap(), Ok(()));
}

#[tokio::test(start_paused = true)]
async fn rotation_speeds_with_an_escape_byte_are_nudged() {
    let mut rig = Rig::start("magellan-pro");
    rig.skip_init().await;
    // 1.47 rad/s · 4752.6 = 6986 = 0x1B4A: its high byte is the escape.
    rig.command(0.0, 1.47);
    let (_, _) = rig
        .command_matching(|command| {
            matches!(command, Command::SetVelocity(axis) if axis.axis == Axis::Translation)
        })
        .await;
    let Command::SetVelocity(rotation) = rig.next_command().await else {
        panic!("the rotation half of the pair");
    };
    assert_eq!(rotation.axis, Axis::Rotation);
    assert_eq!(rotation.speed_raw, 0x1AFF);
    assert!(rotation.forward);
}

#[tokio::test(start_paused = true)]
async fn a_stale_command_stream_turns_into_stop_frames() {
    let mut rig = Rig::start("magellan-pro");
    rig.skip_init().await;
    rig.command(0.2, -0.3);
    let issued_at = rig.clock.now();
    let mut pairs = Vec::new();
    // 0.2 m/s is 6254 raw, 0.3 rad/s is 1425 raw (rflex.md §6.1).
    while pairs.len() < 12 {
        let (first, _) = rig
            .command_matching(|command| matches!(command, Command::SetVelocity(_)))
            .await;
        let second = rig.next_command().await;
        let at = rig.clock.now() - issued_at;
        pairs.push((at, velocity_pair(&[first, second]).unwrap()));
    }
    let moving: Vec<_> = pairs
        .iter()
        .filter(|(_, speeds)| *speeds == (6254, 1425))
        .collect();
    let stopped: Vec<_> = pairs
        .iter()
        .filter(|(_, speeds)| *speeds == (0, 0))
        .collect();
    assert_eq!(moving.len() + stopped.len(), pairs.len());
    assert!(!moving.is_empty() && !stopped.is_empty());
    // Every pair while the command was fresh moves; every later pair stops.
    assert!(
        moving
            .iter()
            .all(|(at, _)| *at <= mage_robot::COMMAND_TIMEOUT)
    );
    assert!(
        stopped
            .iter()
            .all(|(at, _)| *at > mage_robot::COMMAND_TIMEOUT)
    );
    // Resent at the profile's steady 100 ms, until the silent controller makes the
    // driver resend its init sequence after a second (which delays one pair by 12 ms).
    let gaps: Vec<_> = pairs.windows(2).map(|pair| pair[1].0 - pair[0].0).collect();
    assert!(
        gaps[..8]
            .iter()
            .all(|gap| *gap == Duration::from_millis(100)),
        "{gaps:?}"
    );
}

#[tokio::test(start_paused = true)]
async fn sonar_ids_land_in_their_ring_slots_on_every_profile() {
    let cases: [(&str, &[(u8, usize)]); 3] = [
        ("magellan-pro", &[(0x03, 3), (0x13, 11), (0x17, 15)]),
        ("magellan", &[(0x00, 0), (0x10, 8)]),
        ("b21r", &[(0x03, 3), (0x62, 26), (0xD2, 47)]),
    ];
    for (profile, ids) in cases {
        let mut rig = Rig::start(profile);
        rig.skip_init().await;
        let echoes = ids
            .iter()
            .enumerate()
            .map(|(k, &(id, _))| SonarEcho {
                id,
                range_raw: 700 + 100 * k as u16,
            })
            .chain(std::iter::once(SonarEcho {
                // No transducer carries this id on any of the profiles.
                id: 0xEF,
                range_raw: 1000,
            }))
            .collect();
        rig.send(&Report::Sonar(SonarReport {
            retval: 0,
            timestamp: 0,
            echoes,
        }))
        .await;
        let last_index = ids.last().unwrap().1;
        let state = rig
            .wait_for(|state| state.sonar[last_index].is_some())
            .await;
        let raw_per_m = if profile == "b21r" { 1476.0 } else { 1474.0 };
        for (k, &(_, index)) in ids.iter().enumerate() {
            let range_m = state.sonar[index].unwrap().range_m.unwrap();
            let expected = f64::from(700 + 100 * k as u16) / raw_per_m;
            assert!((range_m - expected).abs() < 1e-12, "{profile} slot {index}");
        }
        let filled = state.sonar.iter().flatten().count();
        assert_eq!(
            filled,
            ids.len(),
            "{profile}: only the reported slots are filled"
        );
        assert_eq!(state.sonar.len(), rig_ring_size(profile));
    }
}

fn rig_ring_size(profile: &str) -> usize {
    RflexProfile::load(profile).unwrap().robot.sonar.len()
}

#[tokio::test(start_paused = true)]
async fn bumpers_decode_in_the_bit_and_the_address_style() {
    let mut magellan = Rig::start("magellan-pro");
    magellan.skip_init().await;
    // rflex.md §6.7: address 0x40, bits 0 and 2.
    magellan
        .send_raw(&hex("1B 02 05 3B 01 07 00 01 23 45 40 00 05 1A 1B 03"))
        .await;
    let state = magellan.wait_for(|state| state.bumpers[0].is_some()).await;
    let pressed: Vec<usize> = state.pressed_bumpers().collect();
    assert_eq!(pressed, [0, 2]);
    assert_eq!(state.bumpers.iter().flatten().count(), 8);

    let mut b21r = Rig::start("b21r");
    b21r.skip_init().await;
    for (address, data) in [(0x45, 0x0002), (0x31, 0x0001), (0x46, 0x0000)] {
        b21r.send(&Report::Dio(DioReport {
            kind: DioKind::Report,
            timestamp: 0,
            address,
            data,
        }))
        .await;
    }
    let state = b21r.wait_for(|state| state.bumpers[6].is_some()).await;
    assert!(state.bumpers[5].unwrap().pressed);
    assert!(!state.bumpers[6].unwrap().pressed);
    // The heading-home switch (0x31) is not a bumper.
    assert_eq!(state.bumpers.iter().flatten().count(), 2);
    assert_eq!(state.bumpers.len(), 14);
}

fn calibrated_magellan_pro() -> RflexProfile {
    let text = mage_rflex::BUILTIN_PROFILES[0]
        .1
        .replace("calibrated = false", "calibrated = true");
    RflexProfile::from_toml_str(&text, "calibrated").unwrap()
}

#[tokio::test(start_paused = true)]
async fn ir_and_battery_are_published() {
    let mut rig = Rig::start_profile(calibrated_magellan_pro(), None);
    rig.skip_init().await;
    let bank = |first: u8| IrBank {
        timestamp: 0,
        values: std::array::from_fn(|j| first + j as u8),
        reserved: 0x80,
    };
    rig.send(&Report::Ir(IrReport {
        declared_banks: 2,
        banks: vec![bank(100), bank(108)],
    }))
    .await;
    rig.send(&Report::SystemStatus {
        timestamp: 0,
        battery_raw: 2350,
        brake_engaged: false,
    })
    .await;
    let state = rig.wait_for(|state| state.battery.is_some()).await;
    assert!((state.battery.unwrap().voltage_v - 23.5).abs() < 1e-9);
    let ir_m = |index: usize| state.ir[index].unwrap().range_m.unwrap();
    assert!((ir_m(0) - 4000.0 / 100.0_f64.powi(2)).abs() < 1e-12);
    assert!((ir_m(8) - 4000.0 / 108.0_f64.powi(2)).abs() < 1e-12);
    assert_eq!(state.ir.iter().flatten().count(), 16);
}

/// Stop pair, sonar off, IR off, odometry off, bumper reports off, brake on.
fn magellan_pro_shutdown_bytes() -> Vec<u8> {
    let mut sonar_off = hex("1B 02 04 04 00 0D");
    sonar_off.extend([0; 13]);
    sonar_off.extend(hex("0D 1B 03"));
    let mut ir_off = hex("1B 02 06 00 00 15");
    ir_off.extend([0; 21]);
    ir_off.extend(hex("13 1B 03"));
    [
        hex("1B 02 02 00 07 0E 00 00 00 00 00 00 00 3D 13 00 00 75 30 01 61 1B 03"),
        hex("1B 02 02 00 07 0E 01 00 00 00 00 00 01 86 A0 00 00 88 B8 01 1C 1B 03"),
        sonar_off,
        ir_off,
        hex("1B 02 02 00 22 08 00 00 00 00 00 00 00 00 28 1B 03"),
        hex("1B 02 05 00 00 04 00 00 00 00 01 1B 03"),
        hex("1B 02 02 00 0B 00 09 1B 03"),
    ]
    .concat()
}

#[tokio::test(start_paused = true)]
async fn the_shutdown_sequence_is_sent_byte_for_byte() {
    let mut rig = Rig::start("magellan-pro");
    rig.skip_init().await;
    rig.shutdown.cancel();
    let expected = magellan_pro_shutdown_bytes();
    let mut sent = Vec::new();
    timeout(PATIENCE, rig.controller.read_to_end(&mut sent))
        .await
        .expect("the driver ends")
        .unwrap();
    assert!(sent.ends_with(&expected), "{sent:02X?}");
    assert_eq!(rig.driver.await.unwrap(), Ok(()));
    assert!(rig.state.borrow().base_link.stale);
}

#[tokio::test(start_paused = true)]
async fn silence_marks_the_link_stale_and_init_is_resent_until_it_answers() {
    let mut rig = Rig::start("magellan-pro");
    rig.skip_init().await;
    rig.send(&motor(Axis::Translation, 0)).await;
    rig.wait_for(|state| state.base_link.connected).await;
    let silent_from = rig.clock.now();
    let stale = rig.wait_for(|state| state.base_link.stale).await;
    assert!(!stale.base_link.connected);
    assert!(rig.clock.now() - silent_from >= Duration::from_secs(1));
    // The driver asks for the streams again.
    let (init, _) = rig
        .command_matching(|command| matches!(command, Command::SystemReportRequest { .. }))
        .await;
    assert_eq!(
        init,
        Command::SystemReportRequest {
            period_us: 100_000,
            axis_mask: 3
        }
    );
    rig.send(&motor(Axis::Translation, 0)).await;
    let back = rig.wait_for(|state| state.base_link.connected).await;
    assert!(!back.base_link.stale);
    assert_eq!(back.base_link.reconnects, 1);
}

#[tokio::test(start_paused = true)]
async fn bad_frames_are_counted_and_good_ones_still_arrive() {
    let mut rig = Rig::start("magellan-pro");
    rig.skip_init().await;
    // Three bytes of noise, a status reply with a broken checksum, a cut-off frame, then
    // the §6.7 bumper event.
    rig.send_raw(&hex("00 FF 42")).await;
    rig.send_raw(&hex(
        "1B 02 01 3A 01 09 00 01 23 45 00 00 09 2E 00 74 1B 03",
    ))
    .await;
    rig.send_raw(&hex("1B 02 02 38 21 19 00 00")).await;
    rig.send_raw(&hex("1B 02 05 3B 01 07 00 01 23 45 40 00 05 1A 1B 03"))
        .await;
    let state = rig.wait_for(|state| state.bumpers[0].is_some()).await;
    let health = state.base_link;
    assert_eq!(health.frames_ok, 1);
    assert_eq!(health.frames_bad_checksum, 1);
    assert_eq!(health.frames_truncated, 1);
    assert_eq!(health.garbage_bytes, 3);
    assert!(state.battery.is_none());
}

#[tokio::test(start_paused = true)]
async fn a_closed_stream_marks_the_link_lost_and_shutdown_still_returns() {
    let mut rig = Rig::start("magellan-pro");
    rig.skip_init().await;
    rig.send(&motor(Axis::Translation, 0)).await;
    rig.wait_for(|state| state.base_link.connected).await;
    let Rig {
        controller,
        mut state,
        shutdown,
        driver,
        ..
    } = rig;
    drop(controller);
    let lost = timeout(PATIENCE, state.wait_for(|state| !state.base_link.connected))
        .await
        .unwrap()
        .unwrap()
        .clone();
    assert!(lost.base_link.stale);
    shutdown.cancel();
    assert_eq!(driver.await.unwrap(), Ok(()));
}

#[tokio::test(start_paused = true)]
async fn a_state_channel_nobody_reads_ends_the_driver_safely() {
    let mut rig = Rig::start("magellan-pro");
    rig.skip_init().await;
    let Rig {
        mut controller,
        state,
        driver,
        ..
    } = rig;
    drop(state);
    let result = timeout(PATIENCE, driver).await.unwrap().unwrap();
    assert_eq!(result, Err(DriverError::StateClosed));
    // It still left the base braked.
    let mut sent = Vec::new();
    controller.read_to_end(&mut sent).await.unwrap();
    assert!(sent.ends_with(&hex("1B 02 02 00 0B 00 09 1B 03")));
}

#[tokio::test(start_paused = true)]
async fn a_serial_port_that_cannot_be_opened_at_start_is_an_error() {
    let profile = RflexProfile::load("magellan-pro").unwrap();
    let (state, _state_receiver) = watch::channel(RobotState::for_profile(&profile.robot));
    let (_commands, command_receiver) = watch::channel(None);
    let link = BaseLink {
        state,
        commands: command_receiver,
        clock: RunClock::start(),
        shutdown: CancellationToken::new(),
    };
    let driver = RflexBase::serial(profile, "/dev/mage-no-such-port");
    let result = driver.run(link).await;
    assert!(
        matches!(&result, Err(DriverError::Open { device, .. }) if device == "/dev/mage-no-such-port"),
        "{result:?}"
    );
}

/// DIO_SET, bit 0 of address 0x50 on and off (message.rs derives the checksums by hand).
const DISPENSER_ON: &str = "1B 02 05 00 04 04 50 00 01 01 55 1B 03";
const DISPENSER_OFF: &str = "1B 02 05 00 04 04 50 00 00 01 54 1B 03";

fn dispenser() -> DioOutput {
    DioOutput::parse("dio:0x50:0").unwrap()
}

fn is_dio_set(command: &Command) -> bool {
    matches!(command, Command::DioSet { .. })
}

#[tokio::test(start_paused = true)]
async fn a_pulse_is_on_then_off_after_its_width_while_the_velocity_pairs_go_on() {
    let (mut rig, pulses) = Rig::with_outputs("magellan-pro");
    rig.skip_init().await;
    rig.link_up().await;
    // Ask right after a velocity pair went out: the pulse waits the command gap (2 ms).
    let (_, _) = rig
        .command_matching(
            |command| matches!(command, Command::SetVelocity(axis) if axis.axis == Axis::Rotation),
        )
        .await;
    let pair_at = rig.clock.now();
    let width = Duration::from_millis(300);
    let (pulse, answer) = DioPulse::of(dispenser(), width);
    pulses.send(pulse).await.unwrap();

    let (on, on_bytes) = rig.next_command_and_bytes().await;
    let on_at = rig.clock.now();
    assert_eq!(on_bytes, hex(DISPENSER_ON), "{on:?}");
    assert_eq!(on_at - pair_at, Duration::from_millis(2));
    let stamp = timeout(PATIENCE, answer).await.unwrap().unwrap();
    assert_eq!(
        stamp,
        Ok(on_at),
        "answered with the instant the on-frame went out"
    );

    // The controller's answer is a known report: it counts as a good frame and keeps
    // the link up.
    let frames_before = rig.state.borrow().base_link.frames_ok;
    rig.send(&Report::DioSetAck {
        retval: 0,
        timestamp: 0x1B2A,
    })
    .await;
    rig.wait_for(|state| state.base_link.frames_ok == frames_before + 1)
        .await;

    // The watchdog's pairs keep their 100 ms pace through the width; then the off.
    let mut between = Vec::new();
    let off_bytes = loop {
        let (command, bytes) = rig.next_command_and_bytes().await;
        if is_dio_set(&command) {
            break bytes;
        }
        between.push(command);
    };
    let off_at = rig.clock.now();
    assert_eq!(off_bytes, hex(DISPENSER_OFF));
    assert!(
        off_at - on_at >= width && off_at - on_at <= width + Duration::from_millis(4),
        "off {:?} after on",
        off_at - on_at
    );
    let pairs = between
        .chunks(2)
        .filter(|pair| velocity_pair(pair).is_some())
        .count();
    assert!(pairs >= 2, "{between:?}");
    assert!(between.iter().all(|command| !is_dio_set(command)));
    rig.shutdown.cancel();
    assert_eq!(rig.driver.await.unwrap(), Ok(()));
}

#[tokio::test(start_paused = true)]
async fn a_pulse_while_the_link_is_down_is_refused_and_never_sent_later() {
    let (mut rig, pulses) = Rig::with_outputs("magellan-pro");
    rig.skip_init().await;
    // Nothing has come from the controller yet.
    let (pulse, answer) = DioPulse::of(dispenser(), Duration::from_millis(200));
    pulses.send(pulse).await.unwrap();
    assert_eq!(
        timeout(PATIENCE, answer).await.unwrap().unwrap(),
        Err(DioError::LinkDown)
    );
    rig.link_up().await;
    let sent = rig.commands_for(Duration::from_millis(500)).await;
    assert!(sent.len() >= 8, "{sent:?}");
    assert!(
        !sent.iter().any(is_dio_set),
        "a refused pulse stays refused"
    );

    // A silent controller makes the link stale: refused again.
    rig.wait_for(|state| state.base_link.stale).await;
    let (pulse, answer) = DioPulse::of(dispenser(), Duration::from_millis(200));
    pulses.send(pulse).await.unwrap();
    assert_eq!(
        timeout(PATIENCE, answer).await.unwrap().unwrap(),
        Err(DioError::LinkDown)
    );

    // A stream that ended cannot be reopened: pulses are refused until shutdown.
    let Rig {
        controller,
        shutdown,
        driver,
        ..
    } = rig;
    drop(controller);
    // Long enough for the driver to find the line gone (its next write fails).
    tokio::time::sleep(Duration::from_millis(200)).await;
    let (pulse, answer) = DioPulse::of(dispenser(), Duration::from_millis(200));
    pulses.send(pulse).await.unwrap();
    assert_eq!(
        timeout(PATIENCE, answer).await.unwrap().unwrap(),
        Err(DioError::LinkDown)
    );
    shutdown.cancel();
    assert_eq!(driver.await.unwrap(), Ok(()));
    let (pulse, _answer) = DioPulse::of(dispenser(), Duration::from_millis(200));
    assert!(pulses.try_send(pulse).is_err(), "the driver is gone");
}

#[tokio::test(start_paused = true)]
async fn a_bit_still_on_is_busy_and_other_bits_pulse_on_their_own() {
    let (mut rig, pulses) = Rig::with_outputs("magellan-pro");
    rig.skip_init().await;
    rig.link_up().await;
    let ask = |output: DioOutput| {
        let pulses = pulses.clone();
        async move {
            let (pulse, answer) = DioPulse::of(output, Duration::from_millis(500));
            pulses.send(pulse).await.unwrap();
            timeout(PATIENCE, answer).await.unwrap().unwrap()
        }
    };
    assert!(ask(dispenser()).await.is_ok());
    assert_eq!(
        ask(dispenser()).await,
        Err(DioError::Busy {
            address: 0x50,
            mask: 0x01
        })
    );
    assert!(ask(DioOutput::new(0x50, 1).unwrap()).await.is_ok());
    let (empty, answer) = DioPulse::of(dispenser(), Duration::ZERO);
    pulses.send(DioPulse { mask: 0, ..empty }).await.unwrap();
    assert_eq!(
        timeout(PATIENCE, answer).await.unwrap().unwrap(),
        Err(DioError::EmptyMask)
    );
    let (command, _) = rig.command_matching(is_dio_set).await;
    assert_eq!(
        command,
        Command::DioSet {
            address: 0x50,
            offset: 0,
            state: 0x01,
            mask: 0x01
        }
    );
    let (command, _) = rig.command_matching(is_dio_set).await;
    assert_eq!(
        command,
        Command::DioSet {
            address: 0x50,
            offset: 0,
            state: 0x02,
            mask: 0x02
        }
    );
    // Each bit goes off by its own mask, leaving the other alone.
    for mask in [0x01, 0x02] {
        let (command, _) = rig.command_matching(is_dio_set).await;
        assert_eq!(
            command,
            Command::DioSet {
                address: 0x50,
                offset: 0,
                state: 0,
                mask
            }
        );
    }
}

#[tokio::test(start_paused = true)]
async fn a_pending_off_goes_out_before_the_shutdown_sequence() {
    let (mut rig, pulses) = Rig::with_outputs("magellan-pro");
    rig.skip_init().await;
    rig.link_up().await;
    let (pulse, answer) = DioPulse::of(dispenser(), Duration::from_secs(10));
    pulses.send(pulse).await.unwrap();
    assert!(timeout(PATIENCE, answer).await.unwrap().unwrap().is_ok());
    rig.shutdown.cancel();
    // Asked after shutdown: refused, not fired.
    let (late, late_answer) = DioPulse::of(DioOutput::new(0x50, 3).unwrap(), Duration::ZERO);
    pulses.send(late).await.unwrap();
    let mut sent = Vec::new();
    timeout(PATIENCE, rig.controller.read_to_end(&mut sent))
        .await
        .expect("the driver ends")
        .unwrap();
    let expected = [hex(DISPENSER_OFF), magellan_pro_shutdown_bytes()].concat();
    assert!(sent.ends_with(&expected), "{sent:02X?}");
    let on = hex(DISPENSER_ON);
    assert_eq!(
        sent.windows(on.len())
            .filter(|window| *window == on)
            .count(),
        1
    );
    assert_eq!(rig.driver.await.unwrap(), Ok(()));
    assert_eq!(late_answer.await.unwrap(), Err(DioError::ShutDown));
}

#[tokio::test(start_paused = true)]
async fn an_uncalibrated_rings_ir_reports_are_not_published() {
    let mut rig = Rig::start("magellan-pro");
    rig.skip_init().await;
    let bank = IrBank {
        timestamp: 0,
        values: [100; 8],
        reserved: 0x80,
    };
    rig.send(&Report::Ir(IrReport {
        declared_banks: 2,
        banks: vec![bank, bank],
    }))
    .await;
    rig.link_up().await;
    assert!(rig.state.borrow().ir.iter().all(Option::is_none));
}

/// The velocity pair's speeds among `commands`.
fn speeds_in(commands: &[Command]) -> Vec<(u32, u32)> {
    commands
        .windows(2)
        .filter_map(velocity_pair)
        .collect::<Vec<_>>()
}

#[tokio::test(start_paused = true)]
async fn a_command_inside_the_rate_limit_goes_out_when_it_ends_and_a_stop_at_once() {
    let mut rig = Rig::start("magellan-pro");
    rig.skip_init().await;
    rig.link_up().await;
    // The stop pair at start went out just now: a command 10 ms later waits the rest of
    // the 50 ms limit, not the 100 ms tick.
    tokio::time::sleep(Duration::from_millis(10)).await;
    let asked = Instant::now();
    rig.command(0.2, 0.0);
    let (first, _) = rig
        .command_matching(
            |command| matches!(command, Command::SetVelocity(v) if v.speed_raw == 6254),
        )
        .await;
    assert!(matches!(first, Command::SetVelocity(_)));
    let waited = asked.elapsed();
    // Not at once (the limit holds it), and not at the next tick either.
    assert!(waited >= Duration::from_millis(35), "{waited:?}");
    assert!(waited <= Duration::from_millis(45), "{waited:?}");
    // A stop right after: at once, inside the limit.
    rig.next_command().await;
    let asked = Instant::now();
    rig.command(0.0, 0.0);
    let (stop, _) = rig
        .command_matching(|command| matches!(command, Command::SetVelocity(v) if v.speed_raw == 0))
        .await;
    assert!(matches!(stop, Command::SetVelocity(_)));
    assert!(
        asked.elapsed() < Duration::from_millis(5),
        "{:?}",
        asked.elapsed()
    );
}

/// Feeds odometry (the link stays up) for `window`, commanding `speeds` afresh every
/// 100 ms as the reactive layer does, and returns what the driver sent.
async fn feed_odometry_commanding(
    rig: &mut Rig,
    window: Duration,
    speeds: Option<(f64, f64)>,
) -> Vec<Command> {
    let feeding = Instant::now();
    let mut seen = Vec::new();
    while feeding.elapsed() < window {
        if let Some((translate, rotate)) = speeds {
            rig.command(translate, rotate);
        }
        rig.send(&motor(Axis::Translation, 0)).await;
        rig.send(&motor(Axis::Rotation, 0)).await;
        seen.extend(rig.commands_for(Duration::from_millis(100)).await);
    }
    seen
}

async fn feed_odometry(rig: &mut Rig, window: Duration) -> Vec<Command> {
    feed_odometry_commanding(rig, window, None).await
}

#[tokio::test(start_paused = true)]
async fn a_brake_set_while_moving_is_released_and_not_hammered() {
    let mut rig = Rig::start("magellan-pro");
    rig.skip_init().await;
    rig.link_up().await;
    rig.send(&Report::SystemStatus {
        timestamp: 0,
        battery_raw: 2350,
        brake_engaged: true,
    })
    .await;
    rig.wait_for(|state| state.brake_engaged == Some(true))
        .await;
    let seen =
        feed_odometry_commanding(&mut rig, Duration::from_millis(1500), Some((0.2, 0.0))).await;
    let releases = seen
        .iter()
        .filter(|command| matches!(command, Command::BrakeRelease))
        .count();
    assert_eq!(releases, 2, "at once, then a second later: {seen:?}");
    assert!(
        !seen.contains(&Command::SetDefaults),
        "no new init: {seen:?}"
    );
    // Stopped: a set brake is no matter.
    let seen =
        feed_odometry_commanding(&mut rig, Duration::from_millis(1500), Some((0.0, 0.0))).await;
    assert!(!seen.contains(&Command::BrakeRelease), "{seen:?}");
    assert!(!speeds_in(&seen).is_empty());
}

#[tokio::test(start_paused = true)]
async fn a_silent_sonar_is_marked_and_asked_for_again_while_odometry_flows() {
    let mut rig = Rig::start("magellan-pro");
    rig.skip_init().await;
    rig.link_up().await;
    // Odometry every 100 ms, sonar never: a ring is 0.5 s, so silent after 1.5 s.
    let seen = feed_odometry(&mut rig, Duration::from_millis(2400)).await;
    let requests = seen
        .iter()
        .filter(|command| matches!(command, Command::SonarRun { mode: 2, .. }))
        .count();
    let state = rig.state.borrow().clone();
    assert_eq!(state.streams.sonar.state, StreamState::Silent);
    assert_eq!(state.streams.odometry.state, StreamState::Fresh);
    assert_eq!(state.streams.sonar.gaps, 1);
    assert_eq!(
        requests, 1,
        "asked again once by 2.5 s (and again after a second)"
    );
    assert!(!state.base_link.stale, "the link itself is healthy");
    // The sonar comes back: fresh again.
    rig.send(&Report::Sonar(SonarReport {
        retval: 0,
        timestamp: 0,
        echoes: vec![SonarEcho {
            id: 0,
            range_raw: 1474,
        }],
    }))
    .await;
    let state = rig
        .wait_for(|state| state.streams.sonar.state == StreamState::Fresh)
        .await;
    assert!(state.streams.sonar.longest_gap_s > 1.5);
}

#[tokio::test(start_paused = true)]
async fn dropped_frames_are_counted_by_cause_and_a_longer_dio_report_is_read() {
    let mut rig = Rig::start("magellan-pro");
    rig.skip_init().await;
    rig.link_up().await;
    let frame = |port: u8, opcode: u8, payload: &[u8]| {
        let mut bytes = Vec::new();
        mage_rflex::Frame::new(port, 1, opcode, payload)
            .unwrap()
            .write_to(&mut bytes, true);
        bytes
    };
    // A status report two bytes short, an opcode nobody knows, and a DIO report of nine
    // bytes whose first seven press bumper 1.
    rig.send_raw(&frame(1, 1, &[0; 7])).await;
    rig.send_raw(&frame(2, 0x55, &[])).await;
    rig.send_raw(&frame(5, 1, &[0, 0, 0, 0, 0x40, 0x00, 0x02, 0xAA, 0xBB]))
        .await;
    let state = rig
        .wait_for(|state| state.bumpers.get(1).copied().flatten().is_some())
        .await;
    assert!(state.bumpers[1].unwrap().pressed);
    assert_eq!(state.base_link.frames_bad_length, 1);
    assert_eq!(state.base_link.frames_unknown, 1);
}

#[test]
fn every_speed_a_profile_allows_goes_out_without_an_escape_byte() {
    for (name, _) in mage_rflex::BUILTIN_PROFILES {
        let profile = RflexProfile::load(name).unwrap();
        let limits = profile.robot.limits;
        let translation_steps =
            (limits.max_translate_m_per_s * profile.odometry.distance_raw_per_m) as u32;
        let rotation_steps =
            (limits.max_rotate_rad_per_s * profile.odometry.angle_raw_per_rad) as u32;
        let check = |translate: f64, rotate: f64| {
            for velocity in profile.velocity_commands(translate, rotate) {
                let command = Command::SetVelocity(velocity);
                assert!(
                    command.is_escape_free(),
                    "{name}: {translate} m/s {rotate} rad/s: {command:?}"
                );
            }
        };
        for raw in 0..=translation_steps {
            let speed = f64::from(raw) / profile.odometry.distance_raw_per_m;
            check(speed, 0.0);
            check(-speed, 0.0);
        }
        for raw in 0..=rotation_steps {
            let speed = f64::from(raw) / profile.odometry.angle_raw_per_rad;
            check(0.0, speed);
            check(0.0, -speed);
        }
    }
}

fn joystick(x: i32, y: i32, buttons: u8) -> Report {
    Report::Joystick {
        timestamp: 0x0001_2345,
        x,
        y,
        buttons,
    }
}

#[tokio::test(start_paused = true)]
async fn a_polled_joystick_is_asked_every_period_and_its_reply_lands_in_the_state() {
    let mut rig = Rig::with_joystick("magellan-pro", Duration::from_millis(100));
    rig.skip_init().await;
    // The first poll follows the first status request, byte for byte as in §6.4.
    let (request, bytes) = rig.next_command_and_bytes().await;
    assert_eq!(request, Command::JoystickStateRequest);
    assert_eq!(bytes, hex("1B 02 03 00 00 00 03 1B 03"));
    assert_eq!(rig.state.borrow().joystick, None, "nothing before a reply");

    let sent_at = rig.clock.now();
    rig.send(&joystick(-40, 75, 0b0000_0001)).await;
    let state = rig.wait_for(|state| state.joystick.is_some()).await;
    let reading = state.joystick.unwrap();
    assert_eq!(
        (reading.x_raw, reading.y_raw, reading.buttons),
        (-40, 75, 1)
    );
    assert!(reading.trigger_held());
    assert!(reading.at >= sent_at && reading.at <= rig.clock.now());
    assert!(state.updated_at >= reading.at);
    // A later reply replaces it: the trigger let go, the stick centred.
    rig.send(&joystick(0, 0, 0b0000_0010)).await;
    let state = rig
        .wait_for(|state| state.joystick.is_some_and(|stick| !stick.trigger_held()))
        .await;
    let reading = state.joystick.unwrap();
    assert_eq!((reading.x_raw, reading.y_raw, reading.buttons), (0, 0, 2));

    // Ten polls a second, among the velocity pairs and whatever else goes out.
    let seen = feed_odometry(&mut rig, Duration::from_millis(1000)).await;
    let polls = seen
        .iter()
        .filter(|command| **command == Command::JoystickStateRequest)
        .count();
    assert!((9..=11).contains(&polls), "{polls} polls: {seen:?}");
    assert!(!speeds_in(&seen).is_empty(), "the velocity pairs go on");

    // A reply one byte short is a frame of the wrong length: counted, never published.
    let before = rig.state.borrow().base_link.frames_bad_length;
    let mut short = Vec::new();
    mage_rflex::Frame::new(3, 9, 0, &[0x7F; 12])
        .unwrap()
        .write_to(&mut short, true);
    rig.send_raw(&short).await;
    let state = rig
        .wait_for(|state| state.base_link.frames_bad_length > before)
        .await;
    assert_eq!(state.base_link.frames_bad_length, before + 1);
    assert_eq!(
        state.joystick.unwrap().buttons,
        2,
        "the last good reply stays"
    );
    // The replies are part of the line's budget: 22 bytes, ten times a second.
    let profile = RflexProfile::load("magellan-pro").unwrap();
    let plain = mage_rflex::budget::LineBudget::of(&profile).demand_bytes_per_s();
    assert_eq!(
        f64::from(state.base_link.line_demand_bytes_per_s),
        (plain + 220.0).round(),
        "{:?}",
        state.base_link
    );
}

#[tokio::test(start_paused = true)]
async fn without_a_polled_joystick_no_request_goes_out_and_no_reply_is_published() {
    let mut rig = Rig::start("magellan-pro");
    rig.skip_init().await;
    rig.link_up().await;
    let seen = feed_odometry(&mut rig, Duration::from_millis(1500)).await;
    assert!(!speeds_in(&seen).is_empty());
    // Then silence, past the timeout: the streams are asked for again, still no poll.
    let silent = rig.commands_for(Duration::from_millis(2500)).await;
    assert!(
        silent
            .iter()
            .any(|command| matches!(command, Command::SystemReportRequest { .. })),
        "{silent:?}"
    );
    for command in seen.iter().chain(&silent) {
        assert_ne!(*command, Command::JoystickStateRequest);
    }
    // A reply nobody asked for is not a joystick this driver polls.
    rig.send(&joystick(10, 20, 1)).await;
    rig.send(&Report::SystemStatus {
        timestamp: 0,
        battery_raw: 2400,
        brake_engaged: false,
    })
    .await;
    let state = rig.wait_for(|state| state.battery.is_some()).await;
    assert_eq!(state.joystick, None);
}
