//! A real serial port as an async byte stream, so the driver core stays generic.
//!
//! `serialport` is blocking, so two named threads pump bytes between the port and one
//! end of an in-memory `tokio` pipe; the driver owns the other end. When the driver
//! drops its end, both threads end.

use crate::driver::{Vcc4Config, Vcc4Head};
use mage_robot::DriverError;
use serialport::{ClearBuffer, DataBits, FlowControl, Parity, SerialPort, StopBits};
use std::io::{Read, Write};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt, DuplexStream};
use tokio::runtime::Handle;
use tracing::warn;

/// The factory-default link speed (PM §3.1, §13.26).
pub const SERIAL_BAUD_RATE: u32 = 9600;

/// The speeds the camera's on-screen menu offers (PM §3.1).
pub const SUPPORTED_BAUD_RATES: [u32; 4] = [4800, 9600, 14400, 19200];

/// How long the reading thread blocks before checking whether the driver is gone.
const READ_POLL: Duration = Duration::from_millis(50);
const PIPE_CAPACITY: usize = 256;

/// Opens `path` at `baud_rate`, 8N1, no hardware flow control, **RTS asserted** (the
/// camera holds every answer while the host's RTS is off), and returns the driver's end
/// of the pipe. Must be called inside a tokio runtime.
pub fn open_serial_stream(path: &str, baud_rate: u32) -> Result<DuplexStream, DriverError> {
    let open_error = |reason: String| DriverError::Open {
        device: path.to_owned(),
        reason,
    };
    let mut port = serialport::new(path, baud_rate)
        .data_bits(DataBits::Eight)
        .parity(Parity::None)
        .stop_bits(StopBits::One)
        .flow_control(FlowControl::None)
        .timeout(READ_POLL)
        .open()
        .map_err(|error| open_error(error.to_string()))?;
    // A pseudo-terminal (an emulated camera) has no modem lines to set. A real port that
    // refuses is no worse: the camera stays silent and the driver reports the link stale.
    if let Err(error) = port.write_request_to_send(true) {
        warn!(%error, path, "could not assert RTS; a real VC-C4 will not answer without it");
    }
    if let Err(error) = port.clear(ClearBuffer::Input) {
        warn!(%error, "could not flush the serial input");
    }
    stream_of_port(port).map_err(|error| open_error(error.to_string()))
}

/// Pumps an already configured port through an in-memory pipe and returns the driver's
/// end. The port's read timeout sets how soon the reading thread notices the driver has
/// gone. Must be called inside a tokio runtime.
pub fn stream_of_port(port: Box<dyn SerialPort>) -> std::io::Result<DuplexStream> {
    let runtime = Handle::try_current().map_err(std::io::Error::other)?;
    let reader = port.try_clone().map_err(std::io::Error::other)?;
    let (driver_end, adapter_end) = tokio::io::duplex(PIPE_CAPACITY);
    let (from_driver, to_driver) = tokio::io::split(adapter_end);
    let driver_gone = Arc::new(AtomicBool::new(false));

    let spawn = |name: &str, body: Box<dyn FnOnce() + Send>| {
        std::thread::Builder::new()
            .name(name.to_owned())
            .spawn(body)
            .map(drop)
    };
    let gone = Arc::clone(&driver_gone);
    let handle = runtime.clone();
    spawn(
        "vcc4-serial-rx",
        Box::new(move || pump_port_to_driver(reader, to_driver, &handle, &gone)),
    )?;
    spawn(
        "vcc4-serial-tx",
        Box::new(move || pump_driver_to_port(from_driver, port, &runtime, &driver_gone)),
    )?;
    Ok(driver_end)
}

fn pump_port_to_driver(
    mut port: Box<dyn SerialPort>,
    mut to_driver: tokio::io::WriteHalf<DuplexStream>,
    runtime: &Handle,
    driver_gone: &AtomicBool,
) {
    let mut buffer = [0_u8; 64];
    while !driver_gone.load(Ordering::Relaxed) {
        match port.read(&mut buffer) {
            Ok(0) => {}
            Ok(len) => {
                if runtime
                    .block_on(to_driver.write_all(&buffer[..len]))
                    .is_err()
                {
                    return;
                }
            }
            Err(error) if error.kind() == std::io::ErrorKind::TimedOut => {}
            Err(error) => {
                warn!(%error, "serial read failed; closing the link");
                // The driver reads end-of-stream now, not only at its next write, and
                // reopens the port.
                let _ = runtime.block_on(to_driver.shutdown());
                return;
            }
        }
    }
}

fn pump_driver_to_port(
    mut from_driver: tokio::io::ReadHalf<DuplexStream>,
    mut port: Box<dyn SerialPort>,
    runtime: &Handle,
    driver_gone: &AtomicBool,
) {
    let mut buffer = [0_u8; 64];
    loop {
        match runtime.block_on(from_driver.read(&mut buffer)) {
            Ok(0) | Err(_) => break,
            Ok(len) => {
                if let Err(error) = port.write_all(&buffer[..len]).and_then(|()| port.flush()) {
                    warn!(%error, "serial write failed; closing the link");
                    break;
                }
            }
        }
    }
    driver_gone.store(true, Ordering::Relaxed);
}

impl Vcc4Head<DuplexStream> {
    /// The head on a real serial port (e.g. `/dev/ttyS1`) at `config.baud`. The port is
    /// opened now, so a bad path is an error at start; when the link fails later (a read
    /// error, a USB adapter pulled out) the driver reopens it with backoff. Must be called
    /// inside a tokio runtime.
    ///
    /// # Errors
    /// [`DriverError::Config`] for a configuration the camera cannot use (a baud rate its
    /// menu does not offer), [`DriverError::Open`] naming the port if it cannot be opened.
    pub fn open_serial(path: &str, config: Vcc4Config) -> Result<Self, DriverError> {
        config
            .validate()
            .map_err(|error| DriverError::Config(error.to_string()))?;
        let stream = open_serial_stream(path, config.baud)?;
        Ok(Self::reopenable(
            stream,
            path.to_owned(),
            open_serial_stream,
            config,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::emulator::Emulator;
    use mage_robot::{HeadDriver, HeadLink, LinkHealth, RobotState, RunClock};
    use serialport::TTYPort;
    use std::path::Path;
    use tokio::sync::watch;
    use tokio_util::sync::CancellationToken;

    /// A virtual VC-C4 behind a pseudo-terminal whose terminal side `link` points at.
    struct PtyCamera {
        emulator: Emulator,
        /// Held so the terminal stays usable while no driver has it open.
        _terminal: TTYPort,
        bridge: tokio::task::JoinHandle<()>,
    }

    impl PtyCamera {
        fn serve(link: &Path) -> Self {
            let (mut master, terminal) = TTYPort::pair().expect("a pty pair");
            let path = terminal.name().expect("the terminal has a path");
            master.set_timeout(READ_POLL).expect("timeout settable");
            let mut master_end = stream_of_port(Box::new(master)).expect("adapter starts");
            let (camera_end, mut bridge_end) = tokio::io::duplex(256);
            let emulator = Emulator::spawn(camera_end);
            {
                // Already in host mode and initialised: the test is about the link.
                let mut camera = emulator.camera();
                camera.host_mode = true;
                camera.initialised = true;
            }
            let bridge = tokio::spawn(async move {
                let _ = tokio::io::copy_bidirectional(&mut master_end, &mut bridge_end).await;
            });
            let _ = std::fs::remove_file(link);
            std::os::unix::fs::symlink(&path, link).expect("link placed");
            Self {
                emulator,
                _terminal: terminal,
                bridge,
            }
        }

        /// Closes the pseudo-terminal's master: the line hangs up under the driver.
        fn pull_the_cable(self) {
            self.bridge.abort();
        }
    }

    async fn wait_for(
        state: &mut watch::Receiver<RobotState>,
        what: &str,
        wanted: impl Fn(&LinkHealth) -> bool,
    ) {
        let waited = tokio::time::timeout(
            Duration::from_secs(10),
            state.wait_for(|state| wanted(&state.head_link) && state.head.is_some()),
        )
        .await
        .map(|found| found.is_ok());
        assert_eq!(waited, Ok(true), "{what}: {:?}", state.borrow().head_link);
    }

    /// Real threads and a real pseudo-terminal, so real (bounded) waits.
    #[tokio::test]
    async fn a_port_that_hangs_up_is_reopened_and_the_head_comes_back() {
        let dir = tempfile::tempdir().expect("a temporary directory");
        let link = dir.path().join("vcc4");
        let first = PtyCamera::serve(&link);
        let config = Vcc4Config {
            initialise_at_start: false,
            idle_poll_period: Duration::from_millis(200),
            ..Vcc4Config::default()
        };
        let path = link.to_str().expect("a UTF-8 path");
        let head = Vcc4Head::open_serial(path, config).expect("the port opens");
        let (state_sender, mut state) = watch::channel(RobotState::default());
        let (_commands, command_receiver) = watch::channel(None);
        let shutdown = CancellationToken::new();
        let driver = tokio::spawn(head.run(HeadLink {
            state: state_sender,
            commands: command_receiver,
            clock: RunClock::start(),
            shutdown: shutdown.clone(),
        }));
        wait_for(&mut state, "first camera answers", |link| link.connected).await;
        assert!(
            first
                .emulator
                .camera()
                .commands()
                .contains(&crate::Command::PanTiltPositionRequest)
        );
        let first_head = state.borrow().head.map(|head| head.stamp);

        first.pull_the_cable();
        wait_for(&mut state, "the hang-up is noticed", |link| {
            !link.connected && link.stale
        })
        .await;
        // The camera is plugged in again (a new terminal behind the same path).
        let second = PtyCamera::serve(&link);
        wait_for(&mut state, "the head comes back", |link| {
            link.connected && !link.stale && link.reconnects == 1
        })
        .await;
        assert!(state.borrow().head.map(|head| head.stamp) > first_head);
        assert!(
            second
                .emulator
                .camera()
                .commands()
                .contains(&crate::Command::HostControlMode),
            "the start-up ran again on the new line"
        );
        assert!(!driver.is_finished());
        shutdown.cancel();
        let ended = tokio::time::timeout(Duration::from_secs(5), driver)
            .await
            .expect("the driver ends at shutdown")
            .expect("not panicked");
        assert_eq!(ended, Ok(()));
    }

    /// Through a pseudo-terminal pair: what the driver writes reaches the port, and what
    /// the camera side writes reaches the driver. Real threads, so real (bounded) waits.
    #[tokio::test]
    async fn the_adapter_carries_bytes_both_ways() {
        let (mut camera_side, mut host_side) = TTYPort::pair().expect("a pty pair");
        host_side.set_timeout(READ_POLL).expect("timeout settable");
        let mut stream = stream_of_port(Box::new(host_side)).expect("adapter starts");
        let host_mode = [0xFF, 0x30, 0x30, 0x00, 0x90, 0x30, 0xEF];
        stream.write_all(&host_mode).await.expect("pipe open");
        camera_side
            .set_timeout(Duration::from_secs(5))
            .expect("timeout settable");
        let received = tokio::task::spawn_blocking(move || {
            let mut received = [0_u8; 7];
            camera_side
                .read_exact(&mut received)
                .map(|()| (received, camera_side))
        })
        .await
        .expect("reader thread ran");
        let (received, mut camera_side) = received.expect("bytes reached the port");
        assert_eq!(received, host_mode);

        let ack = [0xFE, 0x30, 0x30, 0x30, 0x30, 0xEF];
        camera_side.write_all(&ack).expect("pty writable");
        let mut answer = [0_u8; 6];
        tokio::time::timeout(Duration::from_secs(5), stream.read_exact(&mut answer))
            .await
            .expect("the answer arrives")
            .expect("pipe open");
        assert_eq!(answer, ack);
    }

    #[test]
    fn a_baud_rate_the_menu_does_not_offer_is_a_config_error() {
        let runtime = tokio::runtime::Builder::new_current_thread()
            .build()
            .expect("runtime");
        let _guard = runtime.enter();
        let config = Vcc4Config {
            baud: 115_200,
            ..Vcc4Config::default()
        };
        let error = Vcc4Head::open_serial("/dev/no-such-vcc4", config).expect_err("bad baud");
        assert_eq!(
            error,
            DriverError::Config(
                "VC-C4 baud rate 115200 is not one of 4800, 9600, 14400, 19200 (the camera's menu)"
                    .to_owned()
            )
        );
        for baud in SUPPORTED_BAUD_RATES {
            let config = Vcc4Config {
                baud,
                ..Vcc4Config::default()
            };
            assert_eq!(config.validate(), Ok(()));
        }
    }

    #[test]
    fn a_missing_port_is_an_open_error() {
        let runtime = tokio::runtime::Builder::new_current_thread()
            .build()
            .expect("runtime");
        let _guard = runtime.enter();
        let error =
            open_serial_stream("/dev/no-such-vcc4", SERIAL_BAUD_RATE).expect_err("no such device");
        assert!(
            matches!(error, DriverError::Open { ref device, .. } if device == "/dev/no-such-vcc4")
        );
    }
}
