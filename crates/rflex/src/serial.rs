//! A real serial port as an async byte stream.
//!
//! `serialport` is blocking, so two named threads pump bytes between the port and one end
//! of an in-memory duplex pipe; the driver gets the other end and stays generic over
//! async streams. When either side fails, the threads end and drop their ends, so the
//! driver sees end-of-stream (or silence) and starts reconnecting; when the driver drops
//! its end, both threads end within a read timeout and release the port.

use std::io::{Read, Write};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt, DuplexStream};

/// How long a blocking read waits before checking whether the driver is still there.
const READ_TIMEOUT: Duration = Duration::from_millis(50);
/// Bytes buffered in the pipe each way: several seconds of traffic at 115200 baud.
const PIPE_BYTES: usize = 64 * 1024;

/// Opens `path` 8N1, raw, no flow control, and returns the driver's end of the pipe.
///
/// # Errors
/// If the port cannot be opened or configured, or the threads cannot start.
pub fn open_serial(path: &str, baud: u32) -> Result<DuplexStream, String> {
    let port = serialport::new(path, baud)
        .data_bits(serialport::DataBits::Eight)
        .parity(serialport::Parity::None)
        .stop_bits(serialport::StopBits::One)
        .flow_control(serialport::FlowControl::None)
        .timeout(READ_TIMEOUT)
        .open()
        .map_err(|error| error.to_string())?;
    let mut writer_port = port.try_clone().map_err(|error| error.to_string())?;
    let mut reader_port = port;
    let runtime = tokio::runtime::Handle::try_current().map_err(|error| error.to_string())?;
    let (driver_end, pump_end) = tokio::io::duplex(PIPE_BYTES);
    let (mut from_driver, mut to_driver) = tokio::io::split(pump_end);
    // Set when the driver has dropped its end, so the reader, which otherwise only waits
    // on the port, lets go of it.
    let driver_gone = Arc::new(AtomicBool::new(false));
    let reader_sees_driver_gone = Arc::clone(&driver_gone);

    let reader_runtime = runtime.clone();
    let reader_path = path.to_owned();
    std::thread::Builder::new()
        .name(format!("rflex-read {path}"))
        .spawn(move || {
            let mut buffer = [0_u8; 1024];
            while !reader_sees_driver_gone.load(Ordering::Relaxed) {
                match reader_port.read(&mut buffer) {
                    Ok(0) => {}
                    Ok(count) => {
                        let sent = reader_runtime.block_on(to_driver.write_all(&buffer[..count]));
                        if sent.is_err() {
                            break;
                        }
                    }
                    Err(error) if error.kind() == std::io::ErrorKind::TimedOut => {}
                    Err(error) => {
                        tracing::warn!(path = %reader_path, %error, "serial read failed");
                        break;
                    }
                }
            }
            // Dropping `to_driver` ends the driver's stream.
        })
        .map_err(|error| error.to_string())?;

    let writer_path = path.to_owned();
    std::thread::Builder::new()
        .name(format!("rflex-write {path}"))
        .spawn(move || {
            let mut buffer = [0_u8; 1024];
            loop {
                let count = match runtime.block_on(from_driver.read(&mut buffer)) {
                    Ok(0) | Err(_) => break,
                    Ok(count) => count,
                };
                if let Err(error) = writer_port.write_all(&buffer[..count]) {
                    tracing::warn!(path = %writer_path, %error, "serial write failed");
                    break;
                }
            }
            driver_gone.store(true, Ordering::Relaxed);
        })
        .map_err(|error| error.to_string())?;
    Ok(driver_end)
}
