//! Writes the seed corpora of the fuzz targets, one folder per target under `DIR`
//! (default: `fuzz/seeds`), from what mage really reads:
//!
//! - `rflex_decoder`: the bytes both ways between the real `RflexBase` driver and the
//!   virtual rFlex controller (`RflexEmulator`, as `mage emulate` runs it), for each
//!   built-in profile, under paused time, with a ring dispenser pulse;
//! - `vcc4_decoder`: the bytes both ways between the real `Vcc4Head` driver and the
//!   virtual VC-C4, aimed about;
//! - `camera_socket`: frames read from the emulated camera's Unix socket (one whole
//!   frame, and smaller frames cut out of it in the same format);
//! - `mcap_replay`: a one-second `mage sim --mcap` recording of the lab world, slimmed
//!   (without its camera frames and grids, or only its first messages, in zstd, lz4 and
//!   uncompressed, and cut short);
//! - `rflex_profile`: the built-in profile TOMLs;
//! - `sim_config`: the shipped example simulator file;
//! - `people_yaml`: a person and a door;
//! - `world_map`: built-in worlds written as map_server YAML and PGM (the target's input
//!   is the YAML, a NUL byte, then the image), in several modes and image formats;
//! - the command-line specs: the spellings their docs and tests use.
//!
//! Every decoder seed starts with the chunk-size byte those targets read first. The
//! output is deterministic (fixed seeds, paused time), so running it again rewrites the
//! same files.

use mage_ptz::{Vcc4Config, Vcc4Head};
use mage_rflex::{BUILTIN_PROFILES, DioOutput, DioPulse, RflexBase, RflexProfile};
use mage_robot::{
    BaseDriver, BaseLink, CameraMount, HeadCommand, HeadDriver, HeadLink, MotionCommand, Pose2D,
    RobotState, RunClock,
};
use mage_sim::emulator::{ControllerOptions, EmulatedCamera, Vcc4Angles, Vcc4Emulator};
use mage_sim::{CameraConfig, RflexEmulator, SimConfig, World};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt, DuplexStream};
use tokio::sync::{mpsc, watch};
use tokio_util::sync::CancellationToken;

/// The largest decoder seed: long enough for many frames, short enough to mutate fast.
const STREAM_SEED_BYTES: usize = 512;
/// Stream seeds per direction and profile.
const STREAM_SEEDS: usize = 6;

type Result<T> = std::result::Result<T, Box<dyn std::error::Error>>;

fn main() -> Result<()> {
    let out = std::env::args_os().nth(1).map_or_else(
        || Path::new(env!("CARGO_MANIFEST_DIR")).join("../seeds"),
        PathBuf::from,
    );
    let mut seeds = Seeds { out, count: 0 };
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .start_paused(true)
        .build()?;
    runtime.block_on(async {
        for (name, _) in BUILTIN_PROFILES {
            rflex_streams(&mut seeds, name).await?;
        }
        let frame = vcc4_and_camera_streams(&mut seeds).await?;
        camera_seeds(&mut seeds, &frame)?;
        Ok::<_, Box<dyn std::error::Error>>(())
    })?;
    drop(runtime);
    mcap_seeds(&mut seeds)?;
    profile_seeds(&mut seeds)?;
    world_seeds(&mut seeds)?;
    spec_seeds(&mut seeds)?;
    println!(
        "{} seeds written under {}",
        seeds.count,
        seeds.out.display()
    );
    Ok(())
}

struct Seeds {
    out: PathBuf,
    count: usize,
}

impl Seeds {
    fn write(&mut self, target: &str, name: &str, bytes: &[u8]) -> Result<()> {
        let folder = self.out.join(target);
        std::fs::create_dir_all(&folder)?;
        std::fs::write(folder.join(name), bytes)?;
        self.count += 1;
        Ok(())
    }

    /// Cuts of a captured stream, each behind a chunk-size byte.
    fn stream(&mut self, target: &str, label: &str, bytes: &[u8]) -> Result<()> {
        if bytes.is_empty() {
            return Err(format!("{target}: no bytes captured for {label}").into());
        }
        let chunk_sizes = [255_u8, 64, 7, 1];
        let step = (bytes.len() / STREAM_SEEDS).max(1);
        for (index, start) in (0..bytes.len())
            .step_by(step)
            .take(STREAM_SEEDS)
            .enumerate()
        {
            let end = (start + STREAM_SEED_BYTES).min(bytes.len());
            let mut seed = vec![chunk_sizes[index % chunk_sizes.len()]];
            seed.extend_from_slice(&bytes[start..end]);
            self.write(target, &format!("{label}-{index}"), &seed)?;
        }
        Ok(())
    }
}

/// What crossed a tapped link, each way.
#[derive(Default)]
struct Capture {
    host_to_device: Vec<u8>,
    device_to_host: Vec<u8>,
}

/// A pipe between a host and a device that keeps a copy of every byte each way.
fn tapped_link() -> (DuplexStream, DuplexStream, Arc<Mutex<Capture>>) {
    let (host, host_tap) = tokio::io::duplex(1 << 16);
    let (device, device_tap) = tokio::io::duplex(1 << 16);
    let capture = Arc::new(Mutex::new(Capture::default()));
    let (host_read, host_write) = tokio::io::split(host_tap);
    let (device_read, device_write) = tokio::io::split(device_tap);
    tokio::spawn(pump(host_read, device_write, Arc::clone(&capture), true));
    tokio::spawn(pump(device_read, host_write, Arc::clone(&capture), false));
    (host, device, capture)
}

async fn pump(
    mut from: impl tokio::io::AsyncRead + Unpin,
    mut to: impl tokio::io::AsyncWrite + Unpin,
    capture: Arc<Mutex<Capture>>,
    host_to_device: bool,
) {
    let mut buffer = [0_u8; 4096];
    while let Ok(read) = from.read(&mut buffer).await {
        if read == 0 {
            return;
        }
        {
            let mut capture = capture.lock().expect("not poisoned");
            let kept = if host_to_device {
                &mut capture.host_to_device
            } else {
                &mut capture.device_to_host
            };
            kept.extend_from_slice(&buffer[..read]);
        }
        if to.write_all(&buffer[..read]).await.is_err() {
            return;
        }
    }
}

/// Drives the simulated base through the real driver for a few seconds: brake off,
/// forward and turning, a ring dispenser pulse, then shutdown.
async fn rflex_streams(seeds: &mut Seeds, profile_name: &str) -> Result<()> {
    let world = Arc::new(World::builtin("lab")?);
    let profile = RflexProfile::load(profile_name)?;
    let options = ControllerOptions::default();
    let dispenser: Option<DioOutput> = options.dispenser.and_then(|output| output.dio_output());
    let (controller, handle) = RflexEmulator::new(
        Arc::clone(&world),
        profile.clone(),
        SimConfig::new(7, world.default_start()),
        options,
    )?;
    let (host, device, capture) = tapped_link();
    let shutdown = CancellationToken::new();
    let emulator = tokio::spawn(controller.serve(device, shutdown.clone()));

    let clock = RunClock::start();
    let (state, _state_rx) = watch::channel(RobotState::for_profile(&profile.robot));
    let (commands, command_rx) = watch::channel(None);
    let (pulses, pulse_rx) = mpsc::channel(4);
    let driver_shutdown = CancellationToken::new();
    let driver = tokio::spawn(
        RflexBase::over_stream(profile, host)
            .with_digital_outputs(pulse_rx)
            .with_joystick(Duration::from_millis(100))
            .run(BaseLink {
                state,
                commands: command_rx,
                clock,
                shutdown: driver_shutdown.clone(),
            }),
    );
    for step in 0..40_u32 {
        if step == 12 {
            // An operator's hand on the stick: the joystick replies carry it.
            handle.set_joystick(-40, 75, 1);
        }
        let (translate_m_per_s, rotate_rad_per_s) = match step / 10 {
            0 => (0.0, 0.0),
            1 => (0.3, 0.0),
            2 => (0.2, 0.6),
            _ => (-0.1, -0.4),
        };
        commands.send_replace(Some(MotionCommand {
            translate_m_per_s,
            rotate_rad_per_s,
            issued_at: clock.now(),
        }));
        if step == 15
            && let Some(output) = dispenser
        {
            let (pulse, _answer) = DioPulse::of(output, Duration::from_millis(250));
            let _ = pulses.send(pulse).await;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    driver_shutdown.cancel();
    let _ = driver.await;
    shutdown.cancel();
    let _ = emulator.await;
    let capture = std::mem::take(&mut *capture.lock().expect("not poisoned"));
    seeds.stream(
        "rflex_decoder",
        &format!("{profile_name}-host"),
        &capture.host_to_device,
    )?;
    seeds.stream(
        "rflex_decoder",
        &format!("{profile_name}-controller"),
        &capture.device_to_host,
    )?;
    Ok(())
}

/// The real VC-C4 driver against the virtual head, the emulated camera rendering from
/// that head's angles on a Unix socket; returns the bytes of the frames read there.
async fn vcc4_and_camera_streams(seeds: &mut Seeds) -> Result<Vec<u8>> {
    let world = Arc::new(World::builtin("lab")?);
    let (host, device, capture) = tapped_link();
    let head = Vcc4Emulator::spawn(device);
    let mount = CameraMount::vcc4_on_magellan();
    let (_, handle) = RflexEmulator::new(
        Arc::clone(&world),
        RflexProfile::magellan_pro()?,
        SimConfig::new(7, world.default_start()),
        ControllerOptions::default(),
    )?;
    let socket = std::env::temp_dir().join(format!("mage-seedgen-{}.camera", std::process::id()));
    let camera = EmulatedCamera::bind(
        &socket,
        Arc::clone(&world),
        CameraConfig {
            seed: 7,
            ..CameraConfig::for_mount(&mount)
        },
        handle.truth.clone(),
        handle.rings.clone(),
        Vcc4Angles::new(head, mount.wide_horizontal_fov_rad, mount.max_zoom_ratio),
    )?;
    let camera_shutdown = CancellationToken::new();
    let camera_task = tokio::spawn(camera.serve(camera_shutdown.clone()));

    let clock = RunClock::start();
    let (state, _state_rx) = watch::channel(RobotState::default());
    let (commands, command_rx) = watch::channel(None);
    let shutdown = CancellationToken::new();
    let driver = tokio::spawn(Vcc4Head::new(host, Vcc4Config::default()).run(HeadLink {
        state,
        commands: command_rx,
        clock,
        shutdown: shutdown.clone(),
    }));
    let aims = [
        (0.0, 0.0, 1.0),
        (40.0, -10.0, 2.0),
        (-60.0, 20.0, 8.0),
        (10.0, -25.0, 1.5),
    ];
    for (pan_deg, tilt_deg, zoom_ratio) in aims {
        commands.send_replace(Some(HeadCommand {
            pan_rad: f64::to_radians(pan_deg),
            tilt_rad: f64::to_radians(tilt_deg),
            zoom_ratio,
            issued_at: clock.now(),
        }));
        tokio::time::sleep(Duration::from_secs(3)).await;
    }
    // Two frames off the socket, header and pixels, as `--camera unix:PATH` reads them.
    let mut frames = Vec::new();
    let mut client = tokio::net::UnixStream::connect(&socket).await?;
    let mut buffer = [0_u8; 8192];
    let frame_bytes = mage_ptz::socket::HEADER_LEN + 160 * 120 * 3;
    while frames.len() < 2 * frame_bytes {
        let read = tokio::time::timeout(Duration::from_secs(10), client.read(&mut buffer))
            .await
            .map_err(|_| "the emulated camera sent no frame")??;
        if read == 0 {
            break;
        }
        frames.extend_from_slice(&buffer[..read]);
    }
    shutdown.cancel();
    let _ = driver.await;
    camera_shutdown.cancel();
    let _ = camera_task.await;
    let capture = std::mem::take(&mut *capture.lock().expect("not poisoned"));
    seeds.stream("vcc4_decoder", "host", &capture.host_to_device)?;
    seeds.stream("vcc4_decoder", "head", &capture.device_to_host)?;
    Ok(frames)
}

/// One whole frame as the socket sent it, and small frames cut out of it in the same
/// format (the fuzzer mutates a small frame much faster than a 57 KB one).
fn camera_seeds(seeds: &mut Seeds, captured: &[u8]) -> Result<()> {
    let mut decoder = mage_ptz::socket::FrameDecoder::new();
    decoder.push(captured);
    let frame = match decoder.next_frame() {
        Some(Ok(frame)) => frame,
        _ => return Err("the captured camera bytes hold no frame".into()),
    };
    let whole = mage_ptz::socket::HEADER_LEN + frame.image.as_raw().len();
    let mut seed = vec![255_u8];
    seed.extend_from_slice(&captured[..whole]);
    seeds.write("camera_socket", "frame-whole", &seed)?;
    let mut two_small = vec![16_u8];
    for (index, (x, y, width, height)) in [(40, 50, 8, 6), (0, 0, 3, 2), (100, 80, 1, 1)]
        .into_iter()
        .enumerate()
    {
        let crop = image::imageops::crop_imm(&frame.image, x, y, width, height).to_image();
        let mut bytes = Vec::new();
        mage_ptz::socket::write_frame(&mut bytes, &crop, frame.capture_ns + index as u64);
        let mut seed = vec![[255_u8, 5, 1][index]];
        seed.extend_from_slice(&bytes);
        seeds.write("camera_socket", &format!("frame-{width}x{height}"), &seed)?;
        two_small.extend_from_slice(&bytes);
    }
    // Frames behind garbage, as a client that joins mid-frame sees them.
    let mut joined = vec![32_u8];
    joined.extend_from_slice(b"\x00\x01MAG");
    joined.extend_from_slice(&two_small[1..]);
    seeds.write("camera_socket", "frames-small", &two_small)?;
    seeds.write("camera_socket", "frames-behind-garbage", &joined)?;
    Ok(())
}

/// A short simulated run of the lab, recorded as `mage sim --mcap` records it, then
/// slimmed, since the fuzzer mutates small files fast: without its bulky messages
/// (camera frames of 57 KB, grids), as recorded (zstd); its first messages uncompressed in
/// small chunks (so that the fuzzer reaches the messages themselves, and a cut file
/// keeps whole chunks), cut short, and in lz4; and its first messages with one frame and
/// one grid.
fn mcap_seeds(seeds: &mut Seeds) -> Result<()> {
    use mcap::Compression::{Lz4, Zstd};
    // A fixed path: the recording names its file, and the seeds are to be the same at
    // every run.
    let folder = std::env::temp_dir().join("mage-fuzz-seedgen");
    std::fs::create_dir_all(&folder)?;
    let path = folder.join("lab.mcap");
    let mut options =
        mage_app::SimRunOptions::new(mage_app::WorldChoice::Builtin("lab".to_owned()));
    options.duration = Duration::from_secs(1);
    options.seed = 7;
    options.mcap = Some(path.clone());
    mage_app::run_sim(&options)?;
    let recording = std::fs::read(&path)?;
    std::fs::remove_dir_all(&folder)?;
    let variants = [
        (
            "lab-1s-zstd",
            Slim {
                bulky: 0,
                messages: usize::MAX,
                read_only: true,
                compression: Some(Zstd),
                chunk: 64 * 1024,
            },
        ),
        (
            "lab-head-plain",
            Slim {
                bulky: 0,
                messages: 40,
                read_only: true,
                compression: None,
                chunk: 1024,
            },
        ),
        (
            "lab-head-lz4",
            Slim {
                bulky: 0,
                messages: 80,
                read_only: true,
                compression: Some(Lz4),
                chunk: 4096,
            },
        ),
        (
            "lab-head-frame",
            Slim {
                bulky: 1,
                messages: 30,
                read_only: true,
                compression: Some(Zstd),
                chunk: 1 << 20,
            },
        ),
    ];
    for (name, slim) in variants {
        let bytes = slim.apply(&recording)?;
        match mage_app::replay::Recording::decode(&path, &bytes) {
            Ok(decoded) => println!(
                "{name}: {} bytes, {} messages",
                bytes.len(),
                decoded.message_count
            ),
            Err(error) => {
                return Err(
                    format!("{name}: the slimmed recording does not replay: {error}").into(),
                );
            }
        }
        seeds.write("mcap_replay", name, &bytes)?;
        if slim.compression.is_none() {
            // A recording cut short, as a run killed mid-write leaves it.
            seeds.write(
                "mcap_replay",
                &format!("{name}-cut"),
                &bytes[..bytes.len() / 2],
            )?;
        }
    }
    Ok(())
}

/// How to slim a recording.
#[derive(Clone, Copy)]
struct Slim {
    /// Messages kept of each bulky topic (camera frames, grids).
    bulky: usize,
    /// Messages kept in all, the first ones.
    messages: usize,
    /// Keep only the topics `mage replay` reads (the others it skips).
    read_only: bool,
    compression: Option<mcap::Compression>,
    chunk: u64,
}

impl Slim {
    fn apply(self, recording: &[u8]) -> Result<Vec<u8>> {
        const BULKY: [&str; 2] = ["/camera/image", "/map/grid"];
        const READ_BY_REPLAY: [&str; 13] = [
            "/mage/run",
            "/robot/sonar",
            "/robot/ir",
            "/robot/bumper",
            "/robot/odometry",
            "/robot/battery",
            "/robot/head",
            "/robot/link",
            "/robot/dispenser",
            "/sim/truth",
            "/sim/sample",
            "/camera/head",
            "/camera/image",
        ];
        let mut kept = [0_usize; BULKY.len()];
        let mut out = std::io::Cursor::new(Vec::new());
        {
            let mut writer = mcap::WriteOptions::new()
                .compression(self.compression)
                .chunk_size(Some(self.chunk))
                .create(&mut out)?;
            let mut written = 0;
            for message in mcap::MessageStream::new(recording)? {
                let message = message?;
                if written >= self.messages {
                    break;
                }
                if self.read_only && !READ_BY_REPLAY.contains(&message.channel.topic.as_str()) {
                    continue;
                }
                if let Some(index) = BULKY
                    .iter()
                    .position(|topic| *topic == message.channel.topic)
                {
                    if kept[index] >= self.bulky {
                        continue;
                    }
                    kept[index] += 1;
                }
                writer.write(&message)?;
                written += 1;
            }
            writer.finish()?;
        }
        Ok(out.into_inner())
    }
}

fn profile_seeds(seeds: &mut Seeds) -> Result<()> {
    for (name, text) in BUILTIN_PROFILES {
        seeds.write("rflex_profile", name, text.as_bytes())?;
    }
    seeds.write(
        "people_yaml",
        "person-and-door",
        b"people:\n  - path: [[1.0, 4.5], [9.0, 4.5]]\n    speed_m_per_s: 0.8\ndoors:\n  - from: [3.0, 1.0]\n    to: [3.0, 2.0]\n    closed: [[10, 20]]\n",
    )?;
    seeds.write(
        "sim_config",
        "example",
        include_bytes!("../../../crates/sim/sim-config.example.toml"),
    )?;
    Ok(())
}

/// Worlds as map_server files: the YAML, a NUL byte, then the image (named `map.pgm`).
fn world_seeds(seeds: &mut Seeds) -> Result<()> {
    let folder = std::env::temp_dir().join(format!("mage-seedgen-world-{}", std::process::id()));
    std::fs::create_dir_all(&folder)?;
    // A small room with a pillar and a doorway, to keep the seeds small.
    let (width, height) = (24, 18);
    let cells = (0..width * height)
        .map(|index| {
            let (x, y) = (index % width, index / width);
            let edge = x == 0 || y == 0 || x == width - 1 || y == height - 1;
            let door = y == 0 && (10..13).contains(&x);
            let pillar = (8..11).contains(&x) && (7..10).contains(&y);
            if x == width - 2 && y == height - 2 {
                mage_sim::Cell::Unknown
            } else if (edge && !door) || pillar {
                mage_sim::Cell::Occupied
            } else {
                mage_sim::Cell::Free
            }
        })
        .collect();
    let room = World::from_cells(
        "room",
        0.1,
        Pose2D::new(-1.2, -0.9, 0.0),
        width,
        height,
        cells,
        None,
    )?;
    let saved = |world: &World| -> Result<(String, Vec<u8>)> {
        let yaml_path = folder.join("saved.yaml");
        world.write_map_server(&yaml_path)?;
        let yaml = std::fs::read_to_string(&yaml_path)?.replace("saved.pgm", "map.pgm");
        Ok((yaml, std::fs::read(folder.join("saved.pgm"))?))
    };
    let join = |yaml: &str, image: &[u8]| {
        let mut bytes = yaml.as_bytes().to_vec();
        bytes.push(0);
        bytes.extend_from_slice(image);
        bytes
    };
    let (yaml, pgm) = saved(&room)?;
    seeds.write("world_map", "room-trinary", &join(&yaml, &pgm))?;
    let with_cables = format!("{yaml}distractors: [[0.1, 0.2, 0.5, 0.2], [0, 0, 0.3, 0.4]]\n");
    seeds.write("world_map", "room-distractors", &join(&with_cables, &pgm))?;
    let negated = yaml.replace("negate: 0", "negate: 1");
    seeds.write("world_map", "room-negate", &join(&negated, &pgm))?;
    for mode in ["scale", "raw"] {
        let other = yaml.replace("mode: trinary", &format!("mode: {mode}"));
        seeds.write("world_map", &format!("room-{mode}"), &join(&other, &pgm))?;
    }
    // The same room as an ASCII PGM, and as a PNG with alpha (the loader guesses the
    // format from the bytes, whatever the name says).
    let gray = image::load_from_memory(&pgm)?.to_luma8();
    let mut ascii = format!("P2\n# the room\n{} {}\n255\n", gray.width(), gray.height());
    for row in gray.rows() {
        let values: Vec<String> = row.map(|pixel| pixel.0[0].to_string()).collect();
        ascii.push_str(&values.join(" "));
        ascii.push('\n');
    }
    seeds.write("world_map", "room-ascii", &join(&yaml, ascii.as_bytes()))?;
    let rgba = image::DynamicImage::ImageLuma8(gray).to_rgba8();
    let mut png = Vec::new();
    rgba.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
    seeds.write("world_map", "room-png", &join(&yaml, &png))?;
    // A built-in world, whole, if it is small enough to keep.
    let lab = World::builtin("lab")?;
    let (yaml, pgm) = saved(&lab)?;
    if pgm.len() <= 64 * 1024 {
        seeds.write("world_map", "lab", &join(&yaml, &pgm))?;
    }
    std::fs::remove_dir_all(&folder)?;
    Ok(())
}

/// The spellings of the command line's specs, from their docs and tests.
fn spec_seeds(seeds: &mut Seeds) -> Result<()> {
    let specs: [(&str, &[&str]); 6] = [
        (
            "operator_input",
            &[
                "status",
                "goto 3, -1.5",
                "goto place:kitchen",
                "goto node:4",
                "mission explore:5m,return-home,on-fail:stop",
                "periods wander=500,map=200",
                "teleop",
                "resume",
                "2s:0,80,1;8s:0,0,0",
            ],
        ),
        (
            "mission_spec",
            &[
                "explore",
                "explore:10m,survey:1m,explore:4m",
                "goto:3,1.5, goto:-2,0.5:90s,return-home:2m,return-home,explore",
                "goto:node:3:2m,survey:30s,return-home",
                "survey:1.5m,goto:-0.25,1e1:0.5s,explore,",
            ],
        ),
        (
            "period_spec",
            &[
                "map=300",
                "map=300,lm=100, wander = 0",
                "path=1000,wander=1000,stalled=2000,map=300,lm=200,droplm=2000,goalpoint=0,survey=0",
                "",
                "goalpoint=250,survey=18446744073709551615",
            ],
        ),
        (
            "localize_spec",
            &[
                "off",
                "truth",
                "jump",
                "const:0.3,0.1",
                " CONST: 0.5 , 0.5 ",
                "distance:0.4..0.1",
                "peraxis",
                "growing",
                "ekf",
            ],
        ),
        (
            "dispenser_spec",
            &[
                "sim",
                "prompt",
                "none",
                "dio:0x50:0",
                "dio:80",
                "DIO:0X7f:7",
                " dio:255:3 ",
            ],
        ),
        (
            "pose_spec",
            &[
                "0,0,0",
                "1.5, -2.25, 3.14159",
                "-1e3,2E-3,-0",
                "12.5",
                "0.1",
            ],
        ),
    ];
    for (target, texts) in specs {
        for (index, text) in texts.iter().enumerate() {
            seeds.write(target, &format!("spec-{index}"), text.as_bytes())?;
        }
    }
    Ok(())
}
