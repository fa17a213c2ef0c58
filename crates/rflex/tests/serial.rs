//! The serial constructor over a pseudo-terminal pair, in real time (the port's pump
//! threads do real blocking I/O, which paused time cannot drive): the init sequence goes
//! out through the port, and after the controller falls silent the driver closes the port,
//! reopens the same path and runs init again. Skipped where pseudo-terminals are missing.

#![allow(clippy::unwrap_used)]

use mage_rflex::{Axis, Command, Decoder, MotorReport, Report, RflexBase, RflexProfile, Stuffing};
use mage_robot::{BaseDriver, BaseLink, RobotState, RunClock};
use serialport::SerialPort;
use std::io::{Read, Write};
use std::time::Duration;
use tokio::sync::{mpsc, watch};
use tokio::time::timeout;
use tokio_util::sync::CancellationToken;

#[tokio::test]
async fn the_driver_talks_over_a_pseudo_terminal_and_reopens_it_after_silence() {
    let Ok((master, slave)) = serialport::TTYPort::pair() else {
        eprintln!("no pseudo-terminals on this machine; nothing to test");
        return;
    };
    let path = slave.name().unwrap();
    let mut controller_writer = master.try_clone_native().unwrap();
    let mut controller_reader = master;
    controller_reader
        .set_timeout(Duration::from_millis(20))
        .unwrap();

    // The controller's ear: every frame the host sends, as a command.
    let (heard, mut commands_heard) = mpsc::channel(256);
    let listener = std::thread::Builder::new()
        .name("pty controller".to_owned())
        .spawn(move || {
            let mut decoder = Decoder::new(Stuffing::Verbatim);
            let mut buffer = [0_u8; 256];
            loop {
                match controller_reader.read(&mut buffer) {
                    Ok(count) => decoder.push(&buffer[..count]),
                    Err(error) if error.kind() == std::io::ErrorKind::TimedOut => {}
                    Err(_) => return,
                }
                for frame in decoder.frames().flatten() {
                    let command = Command::from_frame(&frame).unwrap();
                    if heard.blocking_send(command).is_err() {
                        return;
                    }
                }
            }
        })
        .unwrap();

    let profile = RflexProfile::load("magellan-pro").unwrap();
    let (state_sender, mut state) = watch::channel(RobotState::for_profile(&profile.robot));
    let (_commands, command_receiver) = watch::channel(None);
    let shutdown = CancellationToken::new();
    let link = BaseLink {
        state: state_sender,
        commands: command_receiver,
        clock: RunClock::start(),
        shutdown: shutdown.clone(),
    };
    let driver = tokio::spawn(RflexBase::serial(profile, path).run(link));

    let mut next = async || {
        timeout(Duration::from_secs(5), commands_heard.recv())
            .await
            .expect("the driver keeps talking")
            .unwrap()
    };
    let odometry_on = Command::SystemReportRequest {
        period_us: 100_000,
        axis_mask: 3,
    };
    assert_eq!(next().await, odometry_on);
    for _ in 0..5 {
        next().await;
    }
    // Silence: the driver drops the port, reopens it, and starts over.
    let mut heard_again = false;
    for _ in 0..200 {
        if next().await == odometry_on {
            heard_again = true;
            break;
        }
    }
    assert!(heard_again, "init was sent again after the silence");
    assert!(state.borrow().base_link.stale);

    // The controller answers on the reopened port: the link comes back.
    let mut bytes = Vec::new();
    for axis in [Axis::Translation, Axis::Rotation] {
        let report = Report::Motor(MotorReport {
            rv: 0,
            timestamp: 0,
            axis,
            position_raw: 0,
            velocity_raw: 0,
            acceleration_raw: 0,
            torque: 0,
        });
        report.to_frame(1).write_to(&mut bytes, true);
    }
    controller_writer.write_all(&bytes).unwrap();
    let back = timeout(
        Duration::from_secs(5),
        state.wait_for(|state| state.base_link.connected && state.odometry.is_some()),
    )
    .await
    .expect("the link comes back")
    .unwrap()
    .base_link;
    assert!(!back.stale);

    shutdown.cancel();
    assert_eq!(driver.await.unwrap(), Ok(()));
    drop(commands_heard);
    drop(slave);
    listener.join().unwrap();
}
