//! The real drivers on the emulators' pseudo-terminals, opened by path as `mage robot`
//! opens a serial port: the rFlex base (including a lost and recovered link, reopened by
//! the driver) and the VC-C4 head. These run in real time, since the pty's pump threads
//! block; each waits a few seconds at most.
#![allow(
    clippy::unwrap_used,
    reason = "the helpers are test code: a failed unwrap is a failed test"
)]

use mage_ptz::{Vcc4Config, Vcc4Head};
use mage_rflex::{RflexBase, RflexProfile};
use mage_robot::{
    BaseDriver, BaseLink, HeadCommand, HeadDriver, HeadLink, MotionCommand, RobotState, RunClock,
};
use mage_sim::emulator::{ControllerOptions, Pty, Vcc4Emulator};
use mage_sim::{RflexEmulator, SimConfig, World};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

/// Waits until `ready` holds for the state, or `limit` passes.
async fn wait_for(
    state: &mut watch::Receiver<RobotState>,
    limit: Duration,
    ready: impl Fn(&RobotState) -> bool,
) -> bool {
    tokio::time::timeout(limit, state.wait_for(|state| ready(state)))
        .await
        .is_ok_and(|seen| seen.is_ok())
}

#[tokio::test]
async fn the_rflex_driver_opens_the_pty_drives_the_robot_and_reopens_after_a_loss() {
    let world = Arc::new(World::builtin("hicks").unwrap());
    let mut profile = RflexProfile::load("magellan-pro").unwrap();
    // Short waits, so that the loss is noticed and the port reopened within the test.
    profile.link.silence_timeout_ms = 300;
    profile.link.reconnect_backoff_min_ms = 100;
    profile.link.reconnect_backoff_max_ms = 200;
    let start = world.default_start();
    let (emulator, handle) = RflexEmulator::new(
        world,
        profile.clone(),
        SimConfig::new(1, start),
        ControllerOptions::default(),
    )
    .unwrap();
    let pty = Pty::open("rflex-test").unwrap();
    let emulator_shutdown = CancellationToken::new();
    let served = tokio::spawn(emulator.serve(pty.stream, emulator_shutdown.clone()));

    let clock = RunClock::start();
    let shutdown = CancellationToken::new();
    let (state_tx, mut state) = watch::channel(RobotState::for_profile(&profile.robot));
    let (command_tx, command_rx) = watch::channel(None);
    let driver = tokio::spawn(RflexBase::serial(profile, pty.path.clone()).run(BaseLink {
        state: state_tx,
        commands: command_rx,
        clock,
        shutdown: shutdown.clone(),
    }));
    // Forward, refreshed as the reactive layer would.
    let forward = tokio::spawn({
        let shutdown = shutdown.clone();
        async move {
            let mut ticks = tokio::time::interval(Duration::from_millis(50));
            while !shutdown.is_cancelled() {
                ticks.tick().await;
                command_tx.send_replace(Some(MotionCommand {
                    translate_m_per_s: 0.1,
                    rotate_rad_per_s: 0.0,
                    issued_at: clock.now(),
                }));
            }
        }
    });
    assert!(
        wait_for(&mut state, Duration::from_secs(5), |state| {
            state.base_link.connected
                && state.odometry.is_some()
                && state.sonar.iter().all(Option::is_some)
        })
        .await,
        "{:?}",
        state.borrow().base_link
    );
    assert!(
        wait_for(&mut state, Duration::from_secs(5), |state| state
            .odometry
            .is_some_and(|odometry| odometry.distance_travelled_m > 0.05))
        .await
    );

    handle.faults.drop_link();
    assert!(
        wait_for(&mut state, Duration::from_secs(5), |state| state
            .base_link
            .stale)
        .await
    );
    handle.faults.restore_link();
    assert!(
        wait_for(&mut state, Duration::from_secs(10), |state| {
            state.base_link.connected && state.base_link.reconnects >= 1
        })
        .await,
        "{:?}",
        state.borrow().base_link
    );
    shutdown.cancel();
    driver.await.unwrap().unwrap();
    forward.await.unwrap();
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert!(
        handle.status.borrow().brake_engaged,
        "the shutdown sequence arrived"
    );
    assert_eq!(handle.truth.borrow().contacts, 0);
    emulator_shutdown.cancel();
    served.await.unwrap().unwrap();
}

#[tokio::test]
async fn the_vcc4_driver_opens_the_pty_initialises_and_aims_the_head() {
    let pty = Pty::open("vcc4-test").unwrap();
    let camera = Vcc4Emulator::spawn(pty.stream);
    let head = Vcc4Head::open_serial(&pty.path, Vcc4Config::default()).unwrap();
    let clock = RunClock::start();
    let shutdown = CancellationToken::new();
    let (state_tx, mut state) = watch::channel(RobotState::default());
    let (head_tx, head_rx) = watch::channel(None);
    let driver = tokio::spawn(head.run(HeadLink {
        state: state_tx,
        commands: head_rx,
        clock,
        shutdown: shutdown.clone(),
    }));
    // The pedestal initialise takes the emulator 3 s.
    assert!(
        wait_for(&mut state, Duration::from_secs(8), |state| state
            .head
            .is_some()
            && state.head_link.connected)
        .await
    );
    assert!(camera.camera().host_mode && camera.camera().initialised);
    head_tx.send_replace(Some(HeadCommand {
        pan_rad: 30_f64.to_radians(),
        tilt_rad: -10_f64.to_radians(),
        zoom_ratio: 1.0,
        issued_at: clock.now(),
    }));
    assert!(
        wait_for(&mut state, Duration::from_secs(5), |state| state
            .head
            .is_some_and(|head| !head.moving
                && (head.pan_rad.to_degrees() - 30.0).abs() < 0.2
                && (head.tilt_rad.to_degrees() + 10.0).abs() < 0.2))
        .await,
        "{:?}",
        state.borrow().head
    );
    // REP-103 pan left is the camera's negative pan.
    let (pan_counts, _) = camera.camera().pan_tilt();
    assert!(pan_counts < 0.0);
    shutdown.cancel();
    driver.await.unwrap().unwrap();
}
