//! `--mcap` recordings and `mage replay`: the file read back with the mcap crate, replay
//! to an equal summary, a run killed mid-way, and files that cannot be replayed.

use foxglove::Decode as _;
use mage_app::record::{Encoding, TOPICS, topics};
use mage_app::replay::{ReplayOptions, run_replay};
use mage_app::{Localize, SimRunOptions, WorldChoice, run_sim};
use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

/// The simulated base's tick: one sonar firing (0.5 s ring over 16 transducers).
const TICK_S: f64 = 0.031_25;

/// Every message of a recording up to where it can be read: topic, run time in ns (the
/// log time less the recording's time origin), and the message as JSON (a protobuf
/// message as a summary of its fields).
fn messages(path: &Path) -> Vec<(String, u64, serde_json::Value)> {
    let bytes = std::fs::read(path).expect("the recording exists");
    let mut origin_ns = 0;
    mcap::MessageStream::new_with_options(&bytes, mcap::read::Options::IgnoreEndMagic.into())
        .expect("an MCAP file")
        .map_while(Result::ok)
        .map(|message| {
            let topic = message.channel.topic.clone();
            let json = match message.channel.message_encoding.as_str() {
                "json" => serde_json::from_slice(&message.data)
                    .unwrap_or_else(|error| panic!("a {topic} message is not JSON: {error}")),
                "protobuf" => protobuf_summary(&topic, &message.data),
                other => panic!("{topic}: message encoding {other}"),
            };
            if topic == topics::RUN {
                origin_ns = json["time_origin_ns"].as_u64().unwrap_or(0);
            }
            assert!(
                message.log_time >= origin_ns,
                "{topic}: logged before the run's start"
            );
            (topic, message.log_time - origin_ns, json)
        })
        .collect()
}

fn stamp_ns(timestamp: Option<foxglove::messages::Timestamp>) -> u64 {
    let timestamp = timestamp.expect("stamped");
    u64::from(timestamp.sec()) * 1_000_000_000 + u64::from(timestamp.nsec())
}

/// A protobuf message decoded with the `foxglove` crate: its fields (`stamp_ns`, the
/// header's time since the Unix epoch), and its data's length.
fn protobuf_summary(topic: &str, data: &[u8]) -> serde_json::Value {
    use foxglove::messages as fox;
    match topic {
        topics::CAMERA_IMAGE => {
            let image = fox::RawImage::decode(data).expect("a foxglove.RawImage");
            serde_json::json!({
                "width": image.width, "height": image.height, "step": image.step,
                "encoding": image.encoding, "frame_id": image.frame_id,
                "data_len": image.data.len(), "stamp_ns": stamp_ns(image.timestamp),
            })
        }
        topics::GRID => {
            let grid = fox::Grid::decode(data).expect("a foxglove.Grid");
            serde_json::json!({
                "column_count": grid.column_count, "cell_stride": grid.cell_stride,
                "fields": grid.fields.iter().map(|field| field.name.clone()).collect::<Vec<_>>(),
                "frame_id": grid.frame_id, "data_len": grid.data.len(),
                "stamp_ns": stamp_ns(grid.timestamp),
            })
        }
        topics::SONAR_SCAN => {
            let scan = fox::LaserScan::decode(data).expect("a foxglove.LaserScan");
            serde_json::json!({
                "frame_id": scan.frame_id, "start_angle": scan.start_angle,
                "end_angle": scan.end_angle, "beams": scan.ranges.len(),
                "no_return": scan.ranges.iter().filter(|range| **range == f64::INFINITY).count(),
                "zero": scan.ranges.iter().filter(|range| **range == 0.0).count(),
                "stamp_ns": stamp_ns(scan.timestamp),
            })
        }
        topics::ODOMETRY_POSE | topics::ESTIMATE_POSE | topics::TRUTH_POSE => {
            let pose = fox::PoseInFrame::decode(data).expect("a foxglove.PoseInFrame");
            let position = pose
                .pose
                .and_then(|pose| pose.position)
                .expect("a position");
            serde_json::json!({
                "frame_id": pose.frame_id, "x": position.x, "y": position.y,
                "stamp_ns": stamp_ns(pose.timestamp),
            })
        }
        topics::TF => {
            let transforms = fox::FrameTransforms::decode(data).expect("foxglove.FrameTransforms");
            let edges: Vec<_> = transforms
                .transforms
                .iter()
                .map(|transform| {
                    serde_json::json!([transform.parent_frame_id, transform.child_frame_id])
                })
                .collect();
            let stamps: Vec<u64> = transforms
                .transforms
                .into_iter()
                .map(|transform| stamp_ns(transform.timestamp))
                .collect();
            serde_json::json!({ "edges": edges, "stamp_ns": stamps.iter().min() })
        }
        topics::LOG => {
            let line = fox::Log::decode(data).expect("a foxglove.Log");
            serde_json::json!({ "message": line.message, "stamp_ns": stamp_ns(line.timestamp) })
        }
        topics::CAMERA_COMPRESSED => {
            let image = fox::CompressedImage::decode(data).expect("a foxglove.CompressedImage");
            serde_json::json!({
                "format": image.format, "frame_id": image.frame_id,
                "data_len": image.data.len(), "stamp_ns": stamp_ns(image.timestamp),
            })
        }
        other => panic!("{other} is not a protobuf channel"),
    }
}

fn counts(messages: &[(String, u64, serde_json::Value)]) -> BTreeMap<String, usize> {
    let mut counts = BTreeMap::new();
    for (topic, _, _) in messages {
        *counts.entry(topic.clone()).or_insert(0) += 1;
    }
    counts
}

fn options(seed: u64, seconds: u64, localize: Localize, mcap: &Path) -> SimRunOptions {
    let mut options = SimRunOptions::new(WorldChoice::parse("hicks"));
    options.seed = seed;
    options.duration = Duration::from_secs(seconds);
    options.localize = localize;
    options.mcap = Some(mcap.to_owned());
    options
}

#[test]
fn a_recording_reads_back_with_its_channels_schemas_and_every_message() {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let path = dir.path().join("run.mcap");
    let seconds = 40;
    let run = run_sim(&options(2, seconds, Localize::Off, &path)).expect("the run");

    // A finished file: the summary lists every channel with its schema.
    let bytes = std::fs::read(&path).expect("the recording");
    let summary = mcap::Summary::read(&bytes)
        .expect("a readable summary")
        .expect("a finished file has a summary");
    for &(topic, schema_name, encoding) in TOPICS {
        let channel = summary
            .channels
            .values()
            .find(|channel| channel.topic == topic)
            .unwrap_or_else(|| panic!("no channel {topic}"));
        let schema = channel.schema.as_ref().expect("every channel has a schema");
        assert_eq!(schema.name, schema_name, "{topic}");
        match encoding {
            Encoding::Json => {
                assert_eq!(channel.message_encoding, "json", "{topic}");
                assert_eq!(schema.encoding, "jsonschema", "{topic}");
                let definition: serde_json::Value =
                    serde_json::from_slice(&schema.data).expect("the schema is JSON");
                assert_eq!(definition["title"], schema_name);
            }
            Encoding::Protobuf => {
                // Foxglove's own descriptors, which it needs to read the messages.
                assert_eq!(channel.message_encoding, "protobuf", "{topic}");
                assert_eq!(schema.encoding, "protobuf", "{topic}");
                assert!(!schema.data.is_empty(), "{topic}");
            }
        }
    }
    // The binary channels are Foxglove's well-known schemas.
    let encoding_of = |topic: &str| {
        TOPICS
            .iter()
            .find(|(name, _, _)| *name == topic)
            .map(|&(_, _, encoding)| encoding)
    };
    assert_eq!(encoding_of(topics::CAMERA_IMAGE), Some(Encoding::Protobuf));
    assert_eq!(encoding_of(topics::GRID), Some(Encoding::Protobuf));
    assert!(summary.chunk_indexes.len() > 1, "chunked");
    assert!(
        summary
            .chunk_indexes
            .iter()
            .all(|chunk| chunk.compression == "zstd"),
        "compressed"
    );

    let all = messages(&path);
    // Written as they happen, in log-time order; only the measuring side's samples come
    // at the end, stamped with their own instants.
    let live: Vec<u64> = all
        .iter()
        .filter(|(topic, _, _)| topic != topics::SAMPLE)
        .map(|(_, at, _)| *at)
        .collect();
    assert!(
        live.windows(2).all(|pair| pair[0] <= pair[1]),
        "messages in log-time order"
    );
    let counts = counts(&all);
    let count = |topic: &str| counts.get(topic).copied().unwrap_or(0);
    // One sonar firing per tick, each recorded once; the truth moves every tick too.
    let ticks = (seconds as f64 / TICK_S).round() as usize + 1;
    assert!(
        count(topics::SONAR).abs_diff(ticks) <= 1,
        "{} sonar readings for {ticks} ticks",
        count(topics::SONAR)
    );
    assert_eq!(count(topics::SONAR_SCAN), count(topics::SONAR));
    assert!(count(topics::TRUTH).abs_diff(ticks) <= 1);
    // Odometry, IR and bumpers come every third tick.
    assert!(count(topics::ODOMETRY).abs_diff(ticks.div_ceil(3)) <= 1);
    assert_eq!(count(topics::ODOMETRY_POSE), count(topics::ODOMETRY));
    // The IR ring and the bumpers in one message per publish (16 readings each).
    assert_eq!(count(topics::IR), count(topics::ODOMETRY));
    assert_eq!(count(topics::BUMPER), count(topics::ODOMETRY));
    for (topic, _, json) in &all {
        if topic == topics::IR || topic == topics::BUMPER {
            assert_eq!(
                json["readings"].as_array().map(Vec::len),
                Some(16),
                "{topic}"
            );
        }
    }
    // A camera frame every 200 ms, each with the head's state.
    assert!(count(topics::CAMERA_IMAGE).abs_diff(seconds as usize * 5) <= 2);
    assert_eq!(count(topics::CAMERA_HEAD), count(topics::CAMERA_IMAGE));
    // The measuring side's samples, one a second.
    assert_eq!(count(topics::SAMPLE), run.trajectory.len());
    // The landmark schemas' sightings and corrections, each once.
    let landmarks = run.summary.landmarks.expect("the landmark schemas ran");
    assert_eq!(count(topics::SIGHTINGS) as u64, landmarks.sightings);
    assert_eq!(count(topics::CORRECTIONS) as u64, landmarks.corrections);
    // The planner's first phase, the grid every 5 s (and as the run ends).
    assert!(count(topics::MODE) >= 1 && count(topics::PERIODS) >= 1);
    assert!(count(topics::LOG) >= count(topics::MODE) + count(topics::PERIODS));
    assert!((seconds as usize / 5..=seconds as usize / 5 + 2).contains(&count(topics::GRID)));
    assert_eq!(count(topics::TOPO), count(topics::GRID));
    assert!(count(topics::COMMAND) > ticks / 2);
    assert!(count(topics::BIAS) > 0);

    // The sonar readings: distinct stamps, each recorded at its own instant.
    for (topic, log_time, json) in &all {
        if topic == topics::SONAR {
            let stamp_ns = json["stamp"]["secs"].as_u64().expect("secs") * 1_000_000_000
                + json["stamp"]["nanos"].as_u64().expect("nanos");
            assert_eq!(stamp_ns, *log_time);
        }
    }
    // The grid decodes to one cell per byte.
    let (_, _, grid) = all
        .iter()
        .rev()
        .find(|(topic, _, _)| topic == topics::GRID)
        .expect("a grid");
    let columns = grid["column_count"].as_u64().expect("columns") as usize;
    assert!(columns > 0);
    assert_eq!(
        grid["data_len"].as_u64().expect("data") as usize % columns,
        0
    );
    assert_eq!(grid["fields"], serde_json::json!(["log_odds"]));
    // Every camera frame carries its whole rgb8 image.
    for (topic, _, image) in &all {
        if topic == topics::CAMERA_IMAGE {
            assert_eq!(image["encoding"], "rgb8");
            let (width, height) = (image["width"].as_u64(), image["height"].as_u64());
            let (width, height) = (width.expect("width"), height.expect("height"));
            assert_eq!(image["data_len"].as_u64(), Some(width * height * 3));
        }
    }
    let run_info = all
        .iter()
        .find(|(topic, _, _)| topic == topics::RUN)
        .expect("the run's settings");
    assert_eq!(run_info.2["seed"], 2);
    assert_eq!(run_info.2["world"], "hicks");
    let info: mage_app::record::RunInfo =
        serde_json::from_value(run_info.2.clone()).expect("a RunInfo");
    assert_eq!(
        info.profile.as_ref(),
        Some(&options(2, seconds, Localize::Off, &path).profile)
    );
    assert_eq!(info.time_origin_ns, mage_app::record::SIM_EPOCH_NS);
    assert!(
        info.started_at.ends_with('Z') && info.started_at.len() == 20,
        "{}",
        info.started_at
    );
    assert!(!info.command_line.is_empty(), "the command line");
    assert_eq!(info.version, env!("CARGO_PKG_VERSION"));
    let profile = info.profile.expect("the profile");

    // The sonar ring as Foxglove draws it: one beam per transducer at its true angle, no
    // echo as no return (never a point at the centre), in `base_link`.
    let headings: Vec<f64> = profile.sonar.iter().map(|pose| pose.heading_rad).collect();
    let mut saw_a_return = false;
    for (topic, _, scan) in &all {
        if topic != topics::SONAR_SCAN {
            continue;
        }
        assert_eq!(scan["frame_id"], "base_link");
        let beams = scan["beams"].as_u64().expect("beams") as usize;
        assert_eq!(beams, headings.len());
        assert_eq!(scan["zero"], 0, "no beam at the centre");
        saw_a_return |= scan["no_return"].as_u64() < Some(beams as u64);
        let (start, end) = (
            scan["start_angle"].as_f64().unwrap(),
            scan["end_angle"].as_f64().unwrap(),
        );
        let step = (end - start) / (beams - 1) as f64;
        for k in 0..beams {
            let angle = start + step * k as f64;
            assert!(
                headings.iter().any(|heading| {
                    let difference = (angle - heading).rem_euclid(std::f64::consts::TAU);
                    difference.min(std::f64::consts::TAU - difference) < 1e-9
                }),
                "beam {k} at {angle} rad faces no transducer"
            );
        }
    }
    assert!(saw_a_return);

    // Every frame a message is in reaches `map` through the transforms recorded by then,
    // and every header time is the run's, from the fixed epoch.
    let mut parents: BTreeMap<String, String> = BTreeMap::new();
    let mut frames_checked = BTreeMap::new();
    for (topic, at, json) in &all {
        if let Some(edges) = json["edges"].as_array() {
            for edge in edges {
                let (parent, child) = (edge[0].as_str().unwrap(), edge[1].as_str().unwrap());
                parents.insert(child.to_owned(), parent.to_owned());
            }
        }
        if let Some(stamp_ns) = json["stamp_ns"].as_u64() {
            assert!(
                stamp_ns >= info.time_origin_ns,
                "{topic}: stamped before the run"
            );
            assert!(
                stamp_ns <= info.time_origin_ns + at,
                "{topic}: stamped after it was logged"
            );
        }
        let Some(frame) = json["frame_id"].as_str() else {
            continue;
        };
        let mut chain = vec![frame.to_owned()];
        while let Some(parent) = parents.get(chain.last().unwrap()) {
            assert!(chain.len() < 8, "{topic}: a transform loop {chain:?}");
            chain.push(parent.clone());
        }
        assert_eq!(
            chain.last().map(String::as_str),
            Some("map"),
            "{topic} at {at} ns: {chain:?}"
        );
        *frames_checked.entry(frame.to_owned()).or_insert(0) += 1;
    }
    for frame in ["map", "odom", "base_link", "camera"] {
        assert!(
            frames_checked.contains_key(frame),
            "{frame}: {frames_checked:?}"
        );
    }
    assert_eq!(
        count(topics::TF),
        1 + count(topics::ODOMETRY) + count(topics::CAMERA_IMAGE),
        "map → odom → base_link at the start and with each odometry, base_link → camera with each frame"
    );
}

/// A recording changes nothing of the run it records: the same summary, but for the wall
/// time, with `--mcap`, with `--rrd`, and with neither.
#[test]
fn recording_leaves_the_runs_summary_unchanged() {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let summary_of = |mcap: Option<&Path>, viz: mage_app::VizTarget| {
        let mut options = options(
            5,
            30,
            Localize::Constant {
                position: 0.3,
                heading: 0.1,
            },
            dir.path(),
        );
        options.mcap = mcap.map(Path::to_owned);
        options.viz = viz;
        let mut summary =
            serde_json::to_value(run_sim(&options).expect("the run").summary).expect("a summary");
        for wall in ["wall_seconds", "real_time_factor"] {
            summary.as_object_mut().expect("an object").remove(wall);
        }
        // A schema's busy time is the CPU's, measured on the wall clock.
        for schema in summary["schemas"]
            .as_object_mut()
            .expect("schemas")
            .values_mut()
        {
            schema.as_object_mut().expect("a schema").remove("busy_ms");
        }
        summary
    };
    let plain = summary_of(None, mage_app::VizTarget::None);
    assert!(plain["landmarks"]["dropped"].as_u64() > Some(0), "{plain}");
    let recorded = summary_of(
        Some(&dir.path().join("run.mcap")),
        mage_app::VizTarget::None,
    );
    assert_eq!(recorded, plain, "--mcap");
    let viewed = summary_of(None, mage_app::VizTarget::Save(dir.path().join("run.rrd")));
    assert_eq!(viewed, plain, "--rrd");
}

#[test]
fn a_recorded_run_replays_to_the_same_maps_and_pose_errors() {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let gains = Localize::Constant {
        position: 0.3,
        heading: 0.1,
    };
    for seed in [1, 4] {
        for localize in [Localize::Off, gains, Localize::Ekf, Localize::Truth] {
            let path = dir.path().join(format!("run-{seed}-{localize}.mcap"));
            let run = run_sim(&options(seed, 60, localize, &path)).expect("the run");
            let replay = run_replay(&ReplayOptions {
                path: path.clone(),
                ..ReplayOptions::default()
            })
            .expect("the replay");
            let (original, replayed) = (&run.summary, &replay.result.summary);
            let case = format!("seed {seed}, --localize {localize}");
            assert!(!replay.truncated, "{case}");
            assert!(original.map.is_some(), "{case}");
            assert_eq!(replayed.map, original.map, "{case}");
            assert_eq!(replayed.topo, original.topo, "{case}");
            assert_eq!(replayed.landmarks, original.landmarks, "{case}");
            assert_eq!(replayed.pose_error_m, original.pose_error_m, "{case}");
            assert_eq!(
                replayed.heading_error_rad, original.heading_error_rad,
                "{case}"
            );
            assert_eq!(replayed.stuck_escapes, original.stuck_escapes, "{case}");
            assert_eq!(replayed.mission, original.mission, "{case}");
            assert!(
                replayed.schemas.keys().eq(original.schemas.keys()),
                "{case}: the same schemas"
            );
            for (name, schema) in &original.schemas {
                assert_eq!(replayed.schemas[name].runs, schema.runs, "{case}: {name}");
            }
            let cells = |grid: &Option<mage_grid::EvidenceGrid>| {
                grid.as_ref().map(|grid| grid.log_odds_units().to_vec())
            };
            assert_eq!(
                cells(&replay.result.grid),
                cells(&run.grid),
                "{case}: the very same grid"
            );
        }
    }
}

/// A recording replayed with another localization corrects against the recorded run's
/// ring map: the rings are laid when they were and believed where they were believed, so
/// that the localizations compared differ in their corrections alone.
#[test]
fn replay_with_another_localization_keeps_the_recorded_ring_map() {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let path = dir.path().join("run.mcap");
    let run = run_sim(&options(1, 180, Localize::Off, &path)).expect("the run");
    let believed = |known: &Option<mage_landmark::KnownRings>| -> Vec<(f64, f64)> {
        known
            .iter()
            .flat_map(|known| known.rings.iter().map(|ring| (ring.x_m, ring.y_m)))
            .collect()
    };
    let recorded = believed(&run.known_rings);
    assert!(recorded.len() >= 2, "rings were dropped: {recorded:?}");
    let replay = run_replay(&ReplayOptions {
        path,
        localize: Some(Localize::Ekf),
        ..ReplayOptions::default()
    })
    .expect("the replay");
    let landmarks = replay
        .result
        .summary
        .landmarks
        .expect("the landmark schemas ran");
    assert!(
        landmarks.corrections > 0,
        "the replay corrected: {landmarks:?}"
    );
    assert_ne!(
        replay.result.summary.pose_error_m, run.summary.pose_error_m,
        "another localization, other errors"
    );
    // A ring the dispenser laid after the recorded run's last look (its `droplm` runs every
    // 2 s) has no recorded belief; the replay believes it where its own estimate says.
    let replayed = believed(&replay.result.known_rings);
    assert!(replayed.len() <= recorded.len() + 1, "{replayed:?}");
    assert_eq!(replayed[..recorded.len()], recorded[..]);
}

#[test]
fn replay_with_other_settings_runs_them() {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let path = dir.path().join("run.mcap");
    let run = run_sim(&options(3, 30, Localize::Off, &path)).expect("the run");
    let replay = run_replay(&ReplayOptions {
        path,
        periods: Some("map=0".to_owned()),
        ..ReplayOptions::default()
    })
    .expect("the replay");
    assert!(run.summary.map.is_some());
    assert_eq!(replay.result.summary.schemas["map"].runs, 0);
    assert!(replay.result.summary.map.is_none(), "no map schema, no map");
}

/// `mage sim --realtime --mcap path` for a minute, its run directory in `dir`, quiet.
fn spawn_realtime_recording(path: &Path, dir: &Path) -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_mage"))
        .args(["sim", "--realtime", "--minutes", "1", "--mcap"])
        .arg(path)
        .arg("--out")
        .arg(dir.join("run"))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("mage starts")
}

/// A real-time run killed with SIGKILL keeps all but about its last second.
#[test]
#[allow(
    clippy::disallowed_methods,
    reason = "the child runs in real time; the test waits on the wall clock, outside any runtime"
)]
fn a_killed_run_leaves_a_readable_file_up_to_about_a_second_before_the_kill() {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let path = dir.path().join("killed.mcap");
    let mut child = spawn_realtime_recording(&path, dir.path());
    std::thread::sleep(Duration::from_secs(3));
    // Child::kill is SIGKILL on Unix: no chance to close the file.
    child.kill().expect("kill");
    child.wait().expect("reaped");

    let all = messages(&path);
    let last_s = all.iter().map(|(_, at, _)| *at).max().unwrap_or(0) as f64 * 1e-9;
    // The run started some way into the 3 s (the process's start-up); what it recorded
    // until a second before the kill is in the file.
    assert!(
        (1.0..=3.5).contains(&last_s),
        "the file reads back to {last_s:.2} s of a run killed after 3 s of wall time"
    );
    assert!(all.iter().any(|(topic, _, _)| topic == topics::RUN));

    let replay = run_replay(&ReplayOptions {
        path: path.clone(),
        ..ReplayOptions::default()
    })
    .expect("a truncated file replays");
    assert!(replay.truncated);
    assert!(replay.result.summary.sim_seconds <= last_s + 1e-9);
    assert!(replay.result.summary.sim_seconds >= last_s - 0.1);

    // The run directory goes beside the recording, not into the source tree.
    let output = Command::new(env!("CARGO_BIN_EXE_mage"))
        .arg("replay")
        .arg(&path)
        .arg("--out")
        .arg(path.with_extension("run"))
        .output()
        .expect("mage replay runs");
    assert!(output.status.success(), "{output:?}");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("ends early"), "{stderr}");
}

/// Ctrl-C (SIGINT) and SIGTERM in `mage sim --mcap` end the run as the robot's do: the
/// file is closed with its summary, the run directory written, and the exit is 0.
#[test]
#[allow(
    clippy::disallowed_methods,
    reason = "the child runs in real time; the test waits on the wall clock, outside any runtime"
)]
fn ctrl_c_closes_the_recording_properly() {
    for signal in ["-INT", "-TERM"] {
        ctrl_c_or_sigterm_closes_the_recording_properly(signal);
    }
}

#[allow(
    clippy::disallowed_methods,
    reason = "the child runs in real time; the test waits on the wall clock, outside any runtime"
)]
fn ctrl_c_or_sigterm_closes_the_recording_properly(signal: &str) {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let path = dir.path().join("interrupted.mcap");
    let mut child = spawn_realtime_recording(&path, dir.path());
    std::thread::sleep(Duration::from_secs(2));
    let status = Command::new("kill")
        .args([signal, &child.id().to_string()])
        .status()
        .expect("kill runs");
    assert!(status.success());
    let exit = child.wait().expect("reaped");
    assert_eq!(exit.code(), Some(0), "{signal}: {exit:?}");
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("run/summary.json")).expect("summary.json"),
    )
    .expect("JSON");
    let seconds = summary["sim_seconds"].as_f64().expect("sim_seconds");
    assert!(seconds > 1.0 && seconds < 10.0, "{signal}: {seconds} s");
    let bytes = std::fs::read(&path).expect("the recording");
    assert!(
        bytes.ends_with(mcap::MAGIC),
        "a finished file ends with the magic"
    );
    let summary = mcap::Summary::read(&bytes)
        .expect("a readable summary")
        .expect("a finished file has a summary");
    assert!(summary.stats.is_some_and(|stats| stats.message_count > 100));
    let replay = run_replay(&ReplayOptions {
        path,
        ..ReplayOptions::default()
    })
    .expect("the replay");
    assert!(!replay.truncated);
    assert!(
        replay.result.summary.sim_seconds < 10.0,
        "replayed up to where the interrupted run ended, not its planned minute"
    );
}

/// `mage robot --mcap` on the emulated rFlex controller: the real driver's readings are
/// recorded, with no truth, and the recording replays.
#[test]
#[allow(
    clippy::disallowed_methods,
    reason = "the emulator and the robot run in real time; the test waits on the wall clock"
)]
fn a_robot_run_is_recorded_and_replays() {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let port = dir.path().join("rflex");
    let path = dir.path().join("robot.mcap");
    let (mut emulator, _) = emulated_rflex(&port, &[]);
    let output = robot_recording(&port, "0.1", &path, &dir.path().join("run"))
        .output()
        .expect("mage robot runs");
    let _ = emulator.kill();
    let _ = emulator.wait();
    assert!(output.status.success(), "{output:?}");

    let all = messages(&path);
    let counts = counts(&all);
    let run = all
        .iter()
        .find(|(topic, _, _)| topic == topics::RUN)
        .expect("the run's settings");
    assert_eq!(run.2["source"], "robot");
    assert!(
        counts.get(topics::SONAR).copied().unwrap_or(0) > 20,
        "{counts:?}"
    );
    assert!(
        counts.get(topics::ODOMETRY).copied().unwrap_or(0) > 20,
        "{counts:?}"
    );
    assert!(!counts.contains_key(topics::TRUTH), "no truth on the robot");
    let replay = run_replay(&ReplayOptions {
        path,
        ..ReplayOptions::default()
    })
    .expect("a robot recording replays");
    assert!(replay.result.summary.sim_seconds > 3.0);
    assert!(
        replay.result.summary.map.is_none(),
        "no world to score the map against"
    );
    assert!(replay.result.summary.topo.is_some());
    // The robot wrote its run directory, with no truth in it.
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("run/summary.json")).expect("summary.json"),
    )
    .expect("JSON");
    assert_eq!(summary["source"], "robot");
    for truth_only in [
        "pose_error_m",
        "heading_error_rad",
        "distance_m",
        "contacts",
        "map",
    ] {
        assert!(summary.get(truth_only).is_none(), "{truth_only}: {summary}");
    }
    assert!(
        summary["topo"]["nodes"]
            .as_u64()
            .is_some_and(|nodes| nodes > 0)
    );
    assert!(dir.path().join("run/map.png").exists());
    assert!(dir.path().join("run/trajectory.png").exists());
}

#[test]
fn files_that_cannot_be_replayed_exit_2_with_one_line() {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let text = dir.path().join("notes.mcap");
    std::fs::write(&text, "not a recording\n").expect("write");
    let empty_mcap = dir.path().join("empty.mcap");
    {
        let file = std::fs::File::create(&empty_mcap).expect("create");
        let mut writer = mcap::Writer::new(std::io::BufWriter::new(file)).expect("writer");
        writer.finish().expect("finish");
    }
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &mcap::MAGIC[..5]).expect("write");
    let missing = dir.path().join("missing.mcap");
    for (path, says) in [
        (&text, "not an MCAP file"),
        (&empty_mcap, "/mage/run"),
        (&cut, "not an MCAP file"),
        (&missing, "missing.mcap"),
    ] {
        let output = Command::new(env!("CARGO_BIN_EXE_mage"))
            .arg("replay")
            .arg(path)
            .output()
            .expect("mage replay runs");
        assert_eq!(
            output.status.code(),
            Some(2),
            "{}: {output:?}",
            path.display()
        );
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
        assert!(stderr.contains(says), "{stderr}");
    }
}

/// The cable pulled out of a recorded robot run (`mage emulate --faults unplug`), and the
/// process killed with SIGKILL three seconds later: the readings up to the unplug, and the
/// link's report of the silence after it, are in the file, though no reading came to push
/// them out.
#[test]
#[allow(
    clippy::disallowed_methods,
    reason = "the emulator and the robot run in real time; the test waits on the wall clock"
)]
fn an_unplugged_run_killed_later_keeps_what_came_before_the_unplug() {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let port = dir.path().join("rflex");
    let path = dir.path().join("unplugged.mcap");
    let unplug_s = 5.0;
    let (mut emulator, emulator_started) = emulated_rflex(&port, &["--faults", "unplug@5s+60s"]);
    let mut robot = robot_recording(&port, "1", &path, &dir.path().join("run"))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("mage robot starts");
    let robot_started_s = emulator_started.elapsed().as_secs_f64();
    std::thread::sleep(Duration::from_secs_f64(unplug_s + 3.0) - emulator_started.elapsed());
    robot.kill().expect("SIGKILL");
    robot.wait().expect("reaped");
    let _ = emulator.kill();
    let _ = emulator.wait();

    let all = messages(&path);
    let last_sonar_s = all
        .iter()
        .filter(|(topic, _, _)| topic == topics::SONAR)
        .map(|(_, at, _)| *at as f64 * 1e-9)
        .fold(0.0, f64::max);
    // The robot's run began at most its start-up after it was spawned; the unplug came
    // at `unplug_s` on the emulator's clock.
    let unplug_in_run_s = unplug_s - robot_started_s;
    assert!(
        last_sonar_s > unplug_in_run_s - 1.5 && last_sonar_s < unplug_in_run_s + 0.5,
        "the last sonar reading at {last_sonar_s:.2} s of the run, the unplug near {unplug_in_run_s:.2} s"
    );
    // The driver reports the odometry silent within its three periods, then the link
    // lost after a second without a frame.
    let lost = |links: &serde_json::Value| {
        links["base"]["connected"] == false
            || links["base"]["stale"] == true
            || links["streams"]["odometry"]["state"] == "silent"
    };
    let silent = all.iter().any(|(topic, at, links)| {
        topic == topics::LINK && *at as f64 * 1e-9 > last_sonar_s && lost(links)
    });
    let after: Vec<_> = all
        .iter()
        .filter(|(_, at, _)| *at as f64 * 1e-9 > last_sonar_s)
        .filter(|(topic, _, _)| topic == topics::LINK)
        .map(|(topic, at, json)| format!("{topic} {:.2} {json}", *at as f64 * 1e-9))
        .collect();
    assert!(
        silent,
        "the link's loss after the unplug is on disk: {after:#?}"
    );
}

/// `--mcap-camera`: each way of recording the camera, its size, and what a replay of it
/// sees. PNG is lossless, so its replay is the raw one's; every Nth frame keeps a fifth.
#[test]
fn the_camera_is_recorded_as_the_user_chooses() {
    use mage_app::record::CameraRecording;
    let dir = tempfile::tempdir().expect("a temporary directory");
    let mut sizes = BTreeMap::new();
    let mut replayed = BTreeMap::new();
    for how in ["raw", "png", "jpeg", "every:5", "off"] {
        let camera: CameraRecording = how.parse().expect("a choice");
        assert_eq!(camera.to_string(), how);
        let path = dir.path().join(format!("{}.mcap", how.replace(':', "-")));
        let mut options = options(2, 40, Localize::Off, &path);
        options.mcap_camera = camera;
        run_sim(&options).expect("the run");
        sizes.insert(how, std::fs::metadata(&path).expect("the file").len());
        let all = messages(&path);
        let counts = counts(&all);
        let count = |topic: &str| counts.get(topic).copied().unwrap_or(0);
        let frames = count(topics::CAMERA_IMAGE) + count(topics::CAMERA_COMPRESSED);
        assert_eq!(count(topics::CAMERA_HEAD), frames, "{how}");
        match camera {
            CameraRecording::Raw => assert!(frames.abs_diff(200) <= 2, "{how}: {frames}"),
            CameraRecording::Png | CameraRecording::Jpeg => {
                assert_eq!(count(topics::CAMERA_IMAGE), 0, "{how}");
                assert!(frames.abs_diff(200) <= 2, "{how}: {frames}");
                for (topic, _, image) in &all {
                    if topic == topics::CAMERA_COMPRESSED {
                        assert_eq!(image["format"], how);
                    }
                }
            }
            CameraRecording::Every(5) => assert!(frames.abs_diff(40) <= 1, "{how}: {frames}"),
            _ => assert_eq!(frames, 0, "{how}"),
        }
        let replay = run_replay(&ReplayOptions {
            path,
            ..ReplayOptions::default()
        })
        .expect("the replay");
        replayed.insert(how, replay.result.summary);
    }
    assert!(sizes["png"] < sizes["raw"], "{sizes:?}");
    assert!(sizes["jpeg"] < sizes["png"], "{sizes:?}");
    assert!(
        sizes["off"] < sizes["every:5"] && sizes["every:5"] < sizes["raw"],
        "{sizes:?}"
    );
    let sightings = |how: &str| {
        replayed[how]
            .landmarks
            .as_ref()
            .map_or(0, |landmarks| landmarks.sightings)
    };
    assert!(sightings("raw") > 0, "the rings were seen");
    assert_eq!(
        replayed["png"].landmarks, replayed["raw"].landmarks,
        "PNG replays exactly"
    );
    assert_eq!(replayed["png"].pose_error_m, replayed["raw"].pose_error_m);
    assert_eq!(sightings("off"), 0);
    eprintln!("sizes of 40 s: {sizes:?}");
}

/// `mage emulate --world hicks` serving a virtual rFlex controller on `port`, with `extra`
/// flags, once the port exists; and when it was started.
#[allow(
    clippy::disallowed_methods,
    reason = "the emulator runs in real time; the test waits on the wall clock for its port"
)]
fn emulated_rflex(port: &Path, extra: &[&str]) -> (std::process::Child, std::time::Instant) {
    let emulator = Command::new(env!("CARGO_BIN_EXE_mage"))
        .args(["emulate", "--world", "hicks"])
        .args(extra)
        .arg("--link-rflex")
        .arg(port)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("mage emulate starts");
    let started = std::time::Instant::now();
    for _ in 0..100 {
        if port.exists() {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    (emulator, started)
}

/// `mage robot` on `port` for `minutes`, recording to `mcap`, its run directory `out`.
fn robot_recording(port: &Path, minutes: &str, mcap: &Path, out: &Path) -> Command {
    let mut robot = Command::new(env!("CARGO_BIN_EXE_mage"));
    robot
        .args(["robot", "--minutes", minutes, "--port"])
        .arg(port)
        .arg("--mcap")
        .arg(mcap)
        .arg("--out")
        .arg(out);
    robot
}

#[test]
fn a_filter_that_keeps_a_covariance_records_it_and_one_that_does_not_records_none() {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let with_ekf = dir.path().join("ekf.mcap");
    run_sim(&options(2, 60, Localize::Ekf, &with_ekf)).expect("the run");
    let covariances: Vec<serde_json::Value> = messages(&with_ekf)
        .into_iter()
        .filter(|(topic, _, _)| topic == topics::POSE_COVARIANCE)
        .map(|(_, _, message)| message)
        .collect();
    assert!(covariances.len() > 10, "{} messages", covariances.len());
    let last = covariances.last().expect("one at least");
    assert_eq!(last["frame_id"], "map");
    let std_x_m = last["std_x_m"].as_f64().expect("a number");
    assert!(std_x_m > 0.0 && std_x_m < 1.0, "{last}");
    let xx = last["covariance"][0][0].as_f64().expect("a 3 x 3 array");
    assert!((xx.sqrt() - std_x_m).abs() < 1e-9);

    let without = dir.path().join("off.mcap");
    run_sim(&options(2, 60, Localize::Off, &without)).expect("the run");
    assert!(
        messages(&without)
            .iter()
            .all(|(topic, _, _)| topic != topics::POSE_COVARIANCE)
    );
}
