//! The emulated camera: the simulated camera rendered from the emulated robot's true pose
//! and the emulated VC-C4's current angles, served on a Unix socket in the frame socket's
//! format (`mage_ptz::socket`), for `mage robot --camera unix:PATH` to read as it would
//! a grabber.
//!
//! ```text
//!   GroundTruth (watch) ──┐
//!   rings (watch) ────────┼──▶ CameraRenderer ──MAGF frames──▶ each connected client
//!   VC-C4 emulator angles ┘        every frame_period
//! ```
//!
//! The renderer never waits for a client: each client has a queue of two frames, and a
//! frame that finds it full is dropped for that client only. Clients come and go.

use crate::camera::{CameraConfig, CameraPose, CameraRenderer, PlacedRing};
use crate::simulation::GroundTruth;
use crate::world::World;
use image::RgbImage;
use mage_ptz::emulator::{Emulator, ZOOM_MAX};
use mage_ptz::socket::write_frame;
use mage_ptz::{ZoomModel, rep103_pan_rad_from_counts, tilt_rad_from_counts};
use mage_robot::RunClock;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use tokio::io::AsyncWriteExt;
use tokio::net::{UnixListener, UnixStream};
use tokio::sync::{mpsc, watch};
use tokio::time::MissedTickBehavior;
use tokio_util::sync::CancellationToken;
use tracing::{debug, info, warn};

/// Frames queued per client before the next one is dropped for it.
const CLIENT_QUEUE_FRAMES: usize = 2;

/// Where the head points, in mage's conventions: pan counter-clockwise positive
/// (REP-103), tilt up positive, zoom ratio 1 at the wide end.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeadAngles {
    pub pan_rad: f64,
    pub tilt_rad: f64,
    pub zoom_ratio: f64,
}

/// Something that knows where the head points now: the VC-C4 emulator, or fixed angles
/// in a test.
pub trait HeadAngleSource: Send + 'static {
    fn head_angles(&self) -> HeadAngles;
}

impl HeadAngleSource for HeadAngles {
    fn head_angles(&self) -> HeadAngles {
        *self
    }
}

/// The emulated VC-C4's live angles, converted from its counts as the real driver
/// converts the real camera's (the pan sign flips), and its zoom counts through the
/// profile's lens with the emulator's zoom maximum: the field of view the robot's driver
/// is told is the one rendered.
#[derive(Debug, Clone)]
pub struct Vcc4Angles {
    emulator: Emulator,
    lens: ZoomModel,
}

impl Vcc4Angles {
    /// The angles of `emulator`, through a lens `wide_horizontal_fov_rad` wide at its
    /// wide end and `max_ratio` times narrower at its tele end.
    #[must_use]
    pub fn new(emulator: Emulator, wide_horizontal_fov_rad: f64, max_ratio: f64) -> Self {
        Self {
            emulator,
            lens: ZoomModel {
                max_counts: ZOOM_MAX,
                wide_horizontal_fov_rad,
                max_ratio,
                ..ZoomModel::default()
            },
        }
    }
}

impl HeadAngleSource for Vcc4Angles {
    fn head_angles(&self) -> HeadAngles {
        let (pan_counts, tilt_counts, zoom_counts) = {
            let camera = self.emulator.camera();
            let (pan, tilt) = camera.pan_tilt();
            (pan, tilt, camera.zoom())
        };
        // `as` saturates: the emulator's counts are within range anyway.
        HeadAngles {
            pan_rad: rep103_pan_rad_from_counts(pan_counts.round() as i16),
            tilt_rad: tilt_rad_from_counts(tilt_counts.round() as i16),
            zoom_ratio: self.lens.ratio_at(zoom_counts.round() as u16),
        }
    }
}

/// What a serving camera did, for `mage emulate`'s report.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CameraServeStats {
    pub frames_rendered: u64,
    /// Frames queued for a client, summed over clients.
    pub frames_sent: u64,
    /// Frames a client's full queue turned away, summed over clients.
    pub frames_dropped: u64,
    pub clients_accepted: u64,
}

/// The simulated camera served on a Unix socket.
pub struct EmulatedCamera<H> {
    listener: UnixListener,
    path: PathBuf,
    world: Arc<World>,
    renderer: CameraRenderer,
    truth: watch::Receiver<GroundTruth>,
    rings: watch::Receiver<Vec<PlacedRing>>,
    head: H,
}

impl<H> std::fmt::Debug for EmulatedCamera<H> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EmulatedCamera")
            .field("path", &self.path)
            .field("config", self.renderer.config())
            .finish_non_exhaustive()
    }
}

impl<H: HeadAngleSource> EmulatedCamera<H> {
    /// Binds the socket at `path` (a stale socket left by an earlier run is replaced; a
    /// live one, or any other file, is not). Must be called inside a tokio runtime.
    ///
    /// # Errors
    /// The path is taken (`AddrInUse` for a socket someone serves, `AlreadyExists` for
    /// another file), or cannot be bound.
    pub fn bind(
        path: impl AsRef<Path>,
        world: Arc<World>,
        config: CameraConfig,
        truth: watch::Receiver<GroundTruth>,
        rings: watch::Receiver<Vec<PlacedRing>>,
        head: H,
    ) -> std::io::Result<Self> {
        let path = path.as_ref().to_path_buf();
        clear_stale_socket(&path)?;
        let listener = UnixListener::bind(&path)?;
        Ok(Self {
            listener,
            path,
            world,
            renderer: CameraRenderer::new(config),
            truth,
            rings,
            head,
        })
    }

    /// Where clients connect.
    #[must_use]
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Renders a frame every `config.frame_period` and serves it to every client until
    /// `shutdown`; then removes the socket.
    pub async fn serve(self, shutdown: CancellationToken) -> CameraServeStats {
        let Self {
            listener,
            path,
            world,
            renderer,
            truth,
            rings,
            head,
        } = self;
        let clock = RunClock::start();
        let mut ticks = tokio::time::interval(renderer.config().frame_period);
        ticks.set_missed_tick_behavior(MissedTickBehavior::Skip);
        let mut clients: Vec<mpsc::Sender<Arc<[u8]>>> = Vec::new();
        let mut stats = CameraServeStats::default();
        let mut recycled = RgbImage::new(0, 0);
        let mut encoded = Vec::new();
        info!(path = %path.display(), "emulated camera serving");
        loop {
            tokio::select! {
                biased;
                () = shutdown.cancelled() => break,
                accepted = listener.accept() => match accepted {
                    Ok((stream, _)) => {
                        stats.clients_accepted += 1;
                        debug!(client = stats.clients_accepted, "camera client connected");
                        clients.push(spawn_client(stream, shutdown.clone()));
                    }
                    Err(error) => {
                        warn!(%error, "camera socket accept failed");
                        // A lasting failure (no file descriptors left) must not spin.
                        tokio::time::sleep(ACCEPT_RETRY).await;
                    }
                },
                _ = ticks.tick() => {
                    let angles = head.head_angles();
                    let pose = CameraPose {
                        robot: truth.borrow().pose,
                        pan_rad: angles.pan_rad,
                        tilt_rad: angles.tilt_rad,
                        zoom_ratio: angles.zoom_ratio,
                    };
                    let placed = rings.borrow().clone();
                    let (image, _) = renderer.render_into(
                        &world,
                        &pose,
                        &placed,
                        stats.frames_rendered,
                        std::mem::take(&mut recycled),
                    );
                    stats.frames_rendered += 1;
                    encoded.clear();
                    let capture_ns = u64::try_from(clock.now().as_nanos()).unwrap_or(u64::MAX);
                    write_frame(&mut encoded, &image, capture_ns);
                    recycled = image;
                    if clients.is_empty() {
                        continue;
                    }
                    let frame: Arc<[u8]> = Arc::from(encoded.as_slice());
                    clients.retain(|client| match client.try_send(Arc::clone(&frame)) {
                        Ok(()) => {
                            stats.frames_sent += 1;
                            true
                        }
                        Err(mpsc::error::TrySendError::Full(_)) => {
                            stats.frames_dropped += 1;
                            true
                        }
                        Err(mpsc::error::TrySendError::Closed(_)) => false,
                    });
                }
            }
        }
        // Best effort: the socket is ours, and a stale one would refuse the next bind.
        let _ = std::fs::remove_file(&path);
        info!(
            frames = stats.frames_rendered,
            clients = stats.clients_accepted,
            dropped = stats.frames_dropped,
            "emulated camera stopped"
        );
        stats
    }
}

/// The pause after a failed accept before the next.
const ACCEPT_RETRY: std::time::Duration = std::time::Duration::from_millis(100);

/// A client's writer: its own task, so a slow client only ever delays itself.
fn spawn_client(mut stream: UnixStream, shutdown: CancellationToken) -> mpsc::Sender<Arc<[u8]>> {
    let (frames, mut queued) = mpsc::channel::<Arc<[u8]>>(CLIENT_QUEUE_FRAMES);
    tokio::spawn(async move {
        loop {
            let frame = tokio::select! {
                biased;
                () = shutdown.cancelled() => return,
                frame = queued.recv() => match frame {
                    Some(frame) => frame,
                    None => return,
                },
            };
            let written = tokio::select! {
                biased;
                () = shutdown.cancelled() => return,
                written = stream.write_all(&frame) => written,
            };
            if let Err(error) = written {
                debug!(%error, "camera client gone");
                return;
            }
        }
    });
    frames
}

/// Removes a socket file nobody serves on any more; refuses anything else.
fn clear_stale_socket(path: &Path) -> std::io::Result<()> {
    use std::os::unix::fs::FileTypeExt;
    let Ok(metadata) = std::fs::symlink_metadata(path) else {
        return Ok(());
    };
    if !metadata.file_type().is_socket() {
        return Err(std::io::Error::new(
            std::io::ErrorKind::AlreadyExists,
            format!("{} exists and is not a socket", path.display()),
        ));
    }
    if std::os::unix::net::UnixStream::connect(path).is_ok() {
        return Err(std::io::Error::new(
            std::io::ErrorKind::AddrInUse,
            format!("{} is served by another process", path.display()),
        ));
    }
    std::fs::remove_file(path)
}

#[cfg(test)]
mod tests {
    //! A real socket in a temporary directory, so real (bounded) time.

    use super::*;
    use mage_ptz::socket::{FrameDecoder, SocketFrame};
    use mage_robot::Pose2D;
    use std::time::Duration;
    use tokio::io::AsyncReadExt;

    fn green_pixels(image: &RgbImage) -> usize {
        image
            .pixels()
            .filter(|pixel| {
                let [r, g, b] = pixel.0.map(i32::from);
                g > r + 60 && g > b + 60
            })
            .count()
    }

    async fn next_frame(stream: &mut UnixStream, decoder: &mut FrameDecoder) -> SocketFrame {
        let mut buffer = vec![0_u8; 16 * 1024];
        loop {
            if let Some(decoded) = decoder.next_frame() {
                return decoded.expect("a clean stream");
            }
            let len = tokio::time::timeout(Duration::from_secs(5), stream.read(&mut buffer))
                .await
                .expect("a frame within 5 s")
                .expect("readable");
            assert!(len > 0, "the server closed the connection");
            decoder.push(&buffer[..len]);
        }
    }

    #[tokio::test]
    async fn clients_get_frames_of_the_configured_size_showing_the_rings() {
        let dir = tempfile::tempdir().expect("a temporary directory");
        let path = dir.path().join("camera.sock");
        let world = Arc::new(World::builtin("hicks").expect("built in"));
        let config = CameraConfig {
            width_px: 80,
            height_px: 60,
            frame_period: Duration::from_millis(20),
            ..CameraConfig::default()
        };
        let truth = GroundTruth {
            pose: Pose2D::new(5.0, 4.45, 0.0),
            ..GroundTruth::default()
        };
        let (_truth_sender, truth) = watch::channel(truth);
        let (rings_sender, rings) = watch::channel(Vec::new());
        let head = HeadAngles {
            pan_rad: 0.0,
            tilt_rad: (-25.0_f64).to_radians(),
            zoom_ratio: 1.0,
        };
        let camera = EmulatedCamera::bind(&path, world, config, truth, rings, head)
            .expect("the socket binds");
        assert_eq!(camera.path(), path);
        let shutdown = CancellationToken::new();
        let server = tokio::spawn(camera.serve(shutdown.clone()));

        // A client that connects and leaves at once must not disturb the others.
        drop(UnixStream::connect(&path).await.expect("connects"));
        let mut client = UnixStream::connect(&path).await.expect("connects");
        let mut decoder = FrameDecoder::new();
        let bare = next_frame(&mut client, &mut decoder).await;
        assert_eq!(bare.image.dimensions(), (80, 60));
        assert!(green_pixels(&bare.image) < 5, "no ring yet");

        // A ring 1.2 m ahead of the robot, on the floor the camera looks down at.
        rings_sender.send_replace(vec![PlacedRing {
            x_m: 6.2,
            y_m: 4.45,
            dropped_at: Duration::ZERO,
            estimated_in_map: None,
        }]);
        let mut green = 0;
        for _ in 0..10 {
            let frame = next_frame(&mut client, &mut decoder).await;
            green = green_pixels(&frame.image);
            if green > 10 {
                break;
            }
        }
        assert!(green > 10, "the ring shows: {green} green pixels");

        // A client that never reads cannot stall the one that does.
        let _sluggard = UnixStream::connect(&path).await.expect("connects");
        let before = next_frame(&mut client, &mut decoder).await.capture_ns;
        for _ in 0..30 {
            let frame = next_frame(&mut client, &mut decoder).await;
            assert!(frame.capture_ns > before);
        }
        shutdown.cancel();
        let stats = server.await.expect("not panicked");
        assert_eq!(stats.clients_accepted, 3);
        assert!(stats.frames_dropped > 0, "{stats:?}");
        assert!(!path.exists(), "the socket is removed at the end");
    }

    #[tokio::test]
    async fn a_path_that_is_taken_is_refused_and_a_stale_socket_replaced() {
        let dir = tempfile::tempdir().expect("a temporary directory");
        let world = Arc::new(World::builtin("hicks").expect("built in"));
        let (_truth_sender, truth) = watch::channel(GroundTruth::default());
        let (_rings_sender, rings) = watch::channel(Vec::new());
        let head = HeadAngles {
            pan_rad: 0.0,
            tilt_rad: 0.0,
            zoom_ratio: 1.0,
        };
        let bind = |path: &Path| {
            EmulatedCamera::bind(
                path,
                Arc::clone(&world),
                CameraConfig::default(),
                truth.clone(),
                rings.clone(),
                head,
            )
        };
        let file = dir.path().join("file");
        std::fs::write(&file, b"x").expect("written");
        let error = bind(&file).expect_err("a plain file");
        assert_eq!(error.kind(), std::io::ErrorKind::AlreadyExists);

        let stale = dir.path().join("stale.sock");
        drop(std::os::unix::net::UnixListener::bind(&stale).expect("bound"));
        assert!(stale.exists(), "a socket left behind");
        let live = bind(&stale).expect("the stale socket is replaced");
        let error = bind(&stale).expect_err("served");
        assert_eq!(error.kind(), std::io::ErrorKind::AddrInUse);
        drop(live);
    }
}
