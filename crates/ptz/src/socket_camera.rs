//! The frame socket's client: `mage robot --camera unix:PATH` reads frames that
//! `mage emulate` renders, stamps each at arrival on the run's clock, and publishes it
//! with the head state of that moment, as a grabber's frames would be.

use crate::frames::{CapturedFrame, publish_frames};
use crate::socket::FrameDecoder;
use mage_robot::{RobotState, RunClock};
use std::path::{Path, PathBuf};
use std::time::Duration;
use tokio::io::AsyncReadExt;
use tokio::net::UnixStream;
use tokio::sync::{mpsc, watch};
use tokio::time::sleep;
use tokio_util::sync::CancellationToken;
use tracing::{debug, info, warn};

/// The first pause before reconnecting to a server that went away; doubled after each
/// failed attempt up to [`RECONNECT_BACKOFF_MAX`].
pub const RECONNECT_BACKOFF_MIN: Duration = Duration::from_millis(250);
pub const RECONNECT_BACKOFF_MAX: Duration = Duration::from_secs(5);
/// One read's worth: a 160 × 120 frame is 57.6 kB.
const READ_BYTES: usize = 64 * 1024;

/// Why a camera source could not start.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    #[error("cannot connect to the frame socket {}: {source}", path.display())]
    Connect {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// Reads frames from the frame socket at `path` until `shutdown`, publishing each into
/// `RobotState::camera` (through [`publish_frames`], so with the head state interpolated
/// to its arrival). The socket must accept at start; a connection lost later is retried
/// with backoff (250 ms doubling to 5 s) until shutdown.
///
/// # Errors
/// [`CameraError::Connect`] naming the path if nothing accepts there at start.
pub async fn run_socket_camera(
    path: PathBuf,
    state: watch::Sender<RobotState>,
    clock: RunClock,
    shutdown: CancellationToken,
) -> Result<(), CameraError> {
    let stream = UnixStream::connect(&path)
        .await
        .map_err(|source| CameraError::Connect {
            path: path.clone(),
            source,
        })?;
    info!(path = %path.display(), "frame socket connected");
    let label = format!("unix:{}", path.display());
    // One frame in hand: when the publisher lags, the socket fills and the server drops
    // frames for this client, so what arrives is always recent.
    let (frames, arrivals) = mpsc::channel(1);
    let publisher = publish_frames(state, arrivals, shutdown.clone(), &label);
    let reading = async {
        read_frames(&path, stream, &frames, clock, &shutdown).await;
        // The publisher ends once no sender is left.
        drop(frames);
    };
    tokio::join!(reading, publisher);
    Ok(())
}

/// Reads, decodes and hands on frames, reconnecting whenever the server goes away.
async fn read_frames(
    path: &Path,
    first: UnixStream,
    frames: &mpsc::Sender<CapturedFrame>,
    clock: RunClock,
    shutdown: &CancellationToken,
) {
    let mut connection = Some(first);
    let mut decoder = FrameDecoder::new();
    let mut buffer = vec![0_u8; READ_BYTES];
    let mut backoff = RECONNECT_BACKOFF_MIN;
    let mut bad_frames_logged = false;
    loop {
        let Some(stream) = connection.as_mut() else {
            tokio::select! {
                biased;
                () = shutdown.cancelled() => return,
                () = sleep(backoff) => {}
            }
            match UnixStream::connect(path).await {
                Ok(stream) => {
                    info!(path = %path.display(), "frame socket reconnected");
                    connection = Some(stream);
                    decoder.reset();
                }
                Err(error) => {
                    debug!(path = %path.display(), %error, "frame socket still unavailable");
                    backoff = (backoff * 2).min(RECONNECT_BACKOFF_MAX);
                }
            }
            continue;
        };
        let read = tokio::select! {
            biased;
            () = shutdown.cancelled() => return,
            read = stream.read(&mut buffer) => read,
        };
        let len = match read {
            Ok(0) => {
                warn!(path = %path.display(), "frame socket closed by the server; reconnecting");
                connection = None;
                continue;
            }
            Err(error) => {
                warn!(path = %path.display(), %error, "frame socket failed; reconnecting");
                connection = None;
                continue;
            }
            Ok(len) => len,
        };
        // Stamped at arrival: the sender's capture time is on another clock.
        let stamp = clock.now();
        decoder.push(&buffer[..len]);
        while let Some(decoded) = decoder.next_frame() {
            let frame = match decoded {
                Ok(frame) => frame,
                Err(error) => {
                    if bad_frames_logged {
                        debug!(%error, "frame socket: bad bytes");
                    } else {
                        warn!(%error, "frame socket: bad bytes (further ones logged at debug)");
                        bad_frames_logged = true;
                    }
                    continue;
                }
            };
            backoff = RECONNECT_BACKOFF_MIN;
            let captured = CapturedFrame {
                image: frame.image,
                stamp,
            };
            tokio::select! {
                biased;
                () = shutdown.cancelled() => return,
                sent = frames.send(captured) => if sent.is_err() { return },
            }
        }
    }
}

#[cfg(test)]
mod tests {
    //! Real sockets in a temporary directory, so real (bounded) time.

    use super::*;
    use crate::socket::write_frame;
    use image::RgbImage;
    use mage_robot::HeadState;
    use std::sync::Arc;
    use tokio::io::AsyncWriteExt;
    use tokio::net::UnixListener;
    use tokio::sync::Notify;

    fn head(stamp: Duration, pan_rad: f64) -> HeadState {
        HeadState {
            pan_rad,
            tilt_rad: 0.0,
            zoom_ratio: 1.0,
            horizontal_fov_rad: 0.8,
            vertical_fov_rad: 0.6,
            moving: false,
            stamp,
        }
    }

    fn frame_bytes(shade: u8) -> Vec<u8> {
        let mut bytes = Vec::new();
        write_frame(
            &mut bytes,
            &RgbImage::from_pixel(16, 12, image::Rgb([shade, 2, 3])),
            u64::from(shade),
        );
        bytes
    }

    /// Serves `count` frames to each of `connections` clients in turn, after `go`.
    fn serve(
        listener: UnixListener,
        connections: usize,
        count: u8,
        go: Arc<Notify>,
    ) -> tokio::task::JoinHandle<()> {
        tokio::spawn(async move {
            go.notified().await;
            for connection in 0..connections {
                let (mut client, _) = listener.accept().await.expect("a client");
                for index in 0..count {
                    let shade = connection as u8 * 100 + index;
                    client
                        .write_all(&frame_bytes(shade))
                        .await
                        .expect("written");
                    sleep(Duration::from_millis(20)).await;
                }
                // Closing the connection: the client reconnects.
            }
        })
    }

    async fn wait_until(
        state: &mut watch::Receiver<RobotState>,
        what: &str,
        wanted: impl FnMut(&RobotState) -> bool,
    ) {
        let waited = tokio::time::timeout(Duration::from_secs(10), state.wait_for(wanted))
            .await
            .map(|found| found.is_ok());
        assert_eq!(waited, Ok(true), "{what}");
    }

    #[tokio::test]
    async fn frames_reach_the_state_with_interpolated_heads_across_a_reconnect() {
        let dir = tempfile::tempdir().expect("a temporary directory");
        let path = dir.path().join("camera.sock");
        let listener = UnixListener::bind(&path).expect("bound");
        let go = Arc::new(Notify::new());
        let server = serve(listener, 2, 3, Arc::clone(&go));
        let (state, mut reader) = watch::channel(RobotState::default());
        let clock = RunClock::start();
        let shutdown = CancellationToken::new();
        // The head swings 1 rad over 1000 s, so a frame's pan tells its stamp.
        state.send_modify(|state| state.head = Some(head(Duration::ZERO, 0.0)));
        let camera = tokio::spawn(run_socket_camera(
            path.clone(),
            state.clone(),
            clock,
            shutdown.clone(),
        ));
        // The publisher follows the state once it subscribed: then the next head state.
        tokio::time::timeout(Duration::from_secs(5), async {
            while state.receiver_count() < 2 {
                sleep(Duration::from_millis(5)).await;
            }
        })
        .await
        .expect("the publisher subscribes");
        state.send_modify(|state| state.head = Some(head(Duration::from_secs(1000), 1.0)));
        sleep(Duration::from_millis(20)).await;
        go.notify_one();

        wait_until(&mut reader, "the first frame", |state| {
            state.camera.is_some()
        })
        .await;
        let frame = reader.borrow().camera.clone().expect("a frame");
        assert_eq!(frame.image.dimensions(), (16, 12));
        assert_eq!(frame.head.stamp, frame.stamp);
        let expected_pan = frame.stamp.as_secs_f64() / 1000.0;
        assert!(
            (frame.head.pan_rad - expected_pan).abs() < 1e-9 && frame.head.pan_rad > 0.0,
            "{frame:?}"
        );
        assert!(frame.head.moving);
        // The server closes after three frames and serves the rest on a new connection.
        wait_until(&mut reader, "a frame after the reconnect", |state| {
            state
                .camera
                .as_ref()
                .is_some_and(|frame| frame.image.get_pixel(0, 0).0[0] == 102)
        })
        .await;
        server.await.expect("served");
        shutdown.cancel();
        let ended = tokio::time::timeout(Duration::from_secs(5), camera)
            .await
            .expect("ends at shutdown")
            .expect("not panicked");
        assert!(ended.is_ok());
    }

    #[tokio::test]
    async fn a_missing_or_unusable_socket_is_an_error_naming_the_path() {
        let dir = tempfile::tempdir().expect("a temporary directory");
        let not_a_socket = dir.path().join("plain-file");
        std::fs::write(&not_a_socket, b"frames?").expect("written");
        for path in [dir.path().join("nothing-here.sock"), not_a_socket] {
            let (state, _reader) = watch::channel(RobotState::default());
            let error = run_socket_camera(
                path.clone(),
                state,
                RunClock::start(),
                CancellationToken::new(),
            )
            .await
            .expect_err("nothing to connect to");
            let CameraError::Connect { path: named, .. } = &error;
            assert_eq!(named, &path);
            assert!(
                error.to_string().contains(&path.display().to_string()),
                "{error}"
            );
        }
    }
}
