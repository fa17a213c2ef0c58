//! A pseudo-terminal for an emulator: the host opens the terminal's path as it would a
//! serial port, the emulator gets an in-memory stream to the other side.
//!
//! The pty is made by `serialport::TTYPort::pair`, which leaves the terminal side in raw
//! mode. Two named threads pump bytes between the blocking master and an in-memory
//! duplex pipe, as the drivers' own serial wrappers do. The emulator keeps the terminal
//! side open itself, so the path stays valid and raw while no host has it open, and a
//! host can close and reopen it (the rFlex driver does, after a lost link).

use serialport::{SerialPort, TTYPort};
use std::io::{Read, Write};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt, DuplexStream};

/// How long a blocking read or write on the master waits before looking around.
const POLL: Duration = Duration::from_millis(50);
const PIPE_BYTES: usize = 64 * 1024;

/// Why a pseudo-terminal could not be made.
#[derive(Debug, thiserror::Error)]
pub enum PtyError {
    #[error("cannot create a pseudo-terminal: {0}")]
    Open(#[from] serialport::Error),
    #[error("the pseudo-terminal has no path")]
    NoPath,
    #[error("cannot start the pseudo-terminal's threads: {0}")]
    Thread(#[from] std::io::Error),
    #[error("a pseudo-terminal needs a tokio runtime: {0}")]
    Runtime(#[from] tokio::runtime::TryCurrentError),
}

/// A pseudo-terminal served by an emulator.
#[derive(Debug)]
pub struct Pty {
    /// Where a host opens it, e.g. `/dev/pts/7`.
    pub path: String,
    /// The emulator's end: what the host writes comes out here, and what goes in here the
    /// host reads.
    pub stream: DuplexStream,
}

impl Pty {
    /// Opens a pseudo-terminal; `label` names its threads.
    ///
    /// # Errors
    /// If the system has no free pty, or the threads cannot start.
    pub fn open(label: &str) -> Result<Self, PtyError> {
        let (mut master, terminal) = TTYPort::pair()?;
        let path = terminal.name().ok_or(PtyError::NoPath)?;
        master.set_timeout(POLL)?;
        let mut writer_master = master.try_clone_native()?;
        let mut reader_master = master;
        let runtime = tokio::runtime::Handle::try_current()?;
        let (emulator_end, pump_end) = tokio::io::duplex(PIPE_BYTES);
        let (mut from_emulator, mut to_emulator) = tokio::io::split(pump_end);
        let emulator_gone = Arc::new(AtomicBool::new(false));
        let reader_sees_gone = Arc::clone(&emulator_gone);

        let reader_runtime = runtime.clone();
        std::thread::Builder::new()
            .name(format!("{label}-pty-read"))
            .spawn(move || {
                // Held here so that the terminal side outlives every host that opens it.
                let _terminal = terminal;
                let mut buffer = [0_u8; 1024];
                while !reader_sees_gone.load(Ordering::Relaxed) {
                    match reader_master.read(&mut buffer) {
                        Ok(0) => {}
                        Ok(count) => {
                            let sent =
                                reader_runtime.block_on(to_emulator.write_all(&buffer[..count]));
                            if sent.is_err() {
                                break;
                            }
                        }
                        Err(error) if error.kind() == std::io::ErrorKind::TimedOut => {}
                        Err(error) => {
                            tracing::warn!(%error, "pty read failed");
                            break;
                        }
                    }
                }
            })?;

        std::thread::Builder::new()
            .name(format!("{label}-pty-write"))
            .spawn(move || {
                let mut buffer = [0_u8; 1024];
                loop {
                    let count = match runtime.block_on(from_emulator.read(&mut buffer)) {
                        Ok(0) | Err(_) => break,
                        Ok(count) => count,
                    };
                    // With no host reading, the terminal's queue fills and the write
                    // times out: those bytes are lost, as on a line nobody listens to.
                    match writer_master.write_all(&buffer[..count]) {
                        Ok(()) => {}
                        Err(error) if error.kind() == std::io::ErrorKind::TimedOut => {}
                        Err(error) => {
                            tracing::warn!(%error, "pty write failed");
                            break;
                        }
                    }
                }
                emulator_gone.store(true, Ordering::Relaxed);
            })?;
        Ok(Self {
            path,
            stream: emulator_end,
        })
    }
}
