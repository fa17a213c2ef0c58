//! The `mage` command line: bad input ends with a one-line error naming what was wrong and
//! exit code 2, never a panic; a good run leaves its files.

use std::path::Path;
use std::process::{Command, Output};

fn mage(arguments: &[&str], working_dir: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_mage"))
        .args(arguments)
        .current_dir(working_dir)
        .output()
        .expect("the mage binary runs")
}

/// The run ended well; its stderr, for what it said on the way.
fn assert_success(output: &Output) -> String {
    let stderr = String::from_utf8_lossy(&output.stderr).into_owned();
    assert!(output.status.success(), "{stderr}");
    stderr
}

fn assert_bad_input(output: &Output, must_name: &str) {
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(2), "stderr: {stderr}");
    assert!(
        stderr.contains(must_name),
        "the error names `{must_name}`: {stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
}

#[test]
fn an_unknown_world_name_is_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let output = mage(&["--world", "atlantis", "--minutes", "0.1"], dir.path());
    assert_bad_input(&output, "atlantis");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("hicks"), "lists the known worlds: {stderr}");
}

#[test]
fn a_missing_world_file_is_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let output = mage(&["--world", "nowhere/office.yaml"], dir.path());
    assert_bad_input(&output, "office.yaml");
}

#[test]
fn a_malformed_world_file_is_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("broken.yaml"),
        "image: [unclosed\nresolution: -",
    )
    .unwrap();
    let output = mage(&["--world", "broken.yaml"], dir.path());
    assert_bad_input(&output, "broken.yaml");
}

#[test]
fn an_image_that_does_not_match_its_yaml_is_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("map.pgm"),
        b"P5\n2 2\n255\nnot enough bytes here?",
    )
    .unwrap();
    std::fs::write(
        dir.path().join("map.yaml"),
        "image: map.pgm\nresolution: 0.05\norigin: [0.0, 0.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n",
    )
    .unwrap();
    // A 2×2 image cannot hold the robot: either the image is rejected or the start is.
    let output = mage(&["--world", "map.yaml"], dir.path());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(2), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
}

#[test]
fn a_negative_duration_is_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let output = mage(&["--minutes", "-3"], dir.path());
    assert_bad_input(&output, "-3");
}

#[test]
fn a_malformed_start_pose_is_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let output = mage(&["--start", "1,2"], dir.path());
    assert_bad_input(&output, "X,Y,THETA");
}

#[test]
fn a_start_inside_a_wall_is_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let output = mage(
        &["--start", "-1000,-1000,0", "--minutes", "0.1"],
        dir.path(),
    );
    assert_bad_input(&output, "--start");
}

#[test]
fn a_kidnap_that_cannot_be_done_is_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let malformed = mage(&["--kidnap-at", "30:8,4"], dir.path());
    assert_bad_input(&malformed, "X,Y,THETA");
    let never = mage(&["--kidnap-at", "1e30:8,4.45,0"], dir.path());
    assert_bad_input(&never, "seconds");
    let into_a_wall = mage(
        &["--kidnap-at", "30:0.1,7,0", "--minutes", "0.1"],
        dir.path(),
    );
    assert_bad_input(&into_a_wall, "--kidnap-at 30:0.1,7");
}

#[test]
fn a_short_run_leaves_its_files() {
    let dir = tempfile::tempdir().unwrap();
    let output = mage(
        &[
            "sim",
            "--minutes",
            "0.5",
            "--out",
            "run",
            "--summary-json",
            "extra/summary.json",
        ],
        dir.path(),
    );
    assert_success(&output);
    for file in [
        "run/summary.json",
        "run/trajectory.csv",
        "run/trajectory.png",
        "run/map.png",
        "run/map.yaml",
        "run/map.pgm",
        "run/topo.json",
        "run/topo.png",
        "extra/summary.json",
    ] {
        assert!(dir.path().join(file).is_file(), "{file} exists");
    }
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("run/summary.json")).unwrap(),
    )
    .unwrap();
    for key in [
        "world",
        "seed",
        "start",
        "sim_seconds",
        "wall_seconds",
        "real_time_factor",
        "distance_m",
        "contacts",
        "pose_error_m",
        "heading_error_rad",
        "map",
        "topo",
    ] {
        assert!(
            summary.get(key).is_some(),
            "summary.json has `{key}`: {summary}"
        );
    }
    assert_eq!(summary["world"], "hicks");
    assert_eq!(summary["sim_seconds"], 30.0);
}

#[test]
fn worlds_lists_the_built_in_worlds() {
    let dir = tempfile::tempdir().unwrap();
    let output = mage(&["worlds"], dir.path());
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(output.status.success());
    assert!(
        stdout.contains("hicks") && stdout.contains("lab"),
        "{stdout}"
    );
}

#[test]
fn a_run_streaming_to_no_viewer_warns_and_finishes() {
    // Nothing listens on port 1. Rerun's own sink would block the run once its queue
    // filled, and on a current-thread runtime its first message panicked.
    let dir = tempfile::tempdir().unwrap();
    let output = mage(
        &[
            "--minutes",
            "2",
            "--out",
            "run",
            "--connect",
            "rerun+http://127.0.0.1:1/proxy",
        ],
        dir.path(),
    );
    let stderr = assert_success(&output);
    assert!(stderr.contains("no viewer took the stream"), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(dir.path().join("run/summary.json").exists());
}

#[test]
fn a_rerun_recording_is_saved() {
    let dir = tempfile::tempdir().unwrap();
    let output = mage(
        &["--minutes", "0.2", "--out", "run", "--rrd", "run.rrd"],
        dir.path(),
    );
    assert_success(&output);
    let bytes = std::fs::read(dir.path().join("run.rrd")).unwrap();
    // An .rrd file opens with Rerun's magic and holds the floor plan and the robot: far
    // more than an empty stream's header.
    assert!(
        bytes.starts_with(b"RRF2"),
        "{:?}",
        &bytes[..bytes.len().min(8)]
    );
    assert!(bytes.len() > 10_000, "{} bytes", bytes.len());
}

#[test]
fn a_mission_needing_a_map_that_is_switched_off_is_refused_at_the_start() {
    let dir = tempfile::tempdir().unwrap();
    for mission in ["return-home", "frontier:1m", "goto:15,7"] {
        let output = mage(
            &["--mission", mission, "--periods", "map=0", "--minutes", "1"],
            dir.path(),
        );
        assert_bad_input(&output, "map=0");
    }
}

#[test]
fn a_map_directory_that_is_not_there_or_a_place_it_does_not_name_is_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let output = mage(&["--minutes", "0.1", "--map-in", "nowhere"], dir.path());
    assert_bad_input(&output, "nowhere/map.yaml");
    let output = mage(
        &["--minutes", "0.1", "--mission", "goto:place:kitchen"],
        dir.path(),
    );
    assert_bad_input(&output, "--map-in");
    let output = mage(&["map", "name", "nowhere", "0", "door"], dir.path());
    assert_bad_input(&output, "topo.json");
}

#[test]
fn a_bad_mission_or_period_table_is_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    assert_bad_input(&mage(&["--mission", "explore:2x"], dir.path()), "2x");
    assert_bad_input(&mage(&["--mission", "dance:1m"], dir.path()), "dance");
    assert_bad_input(&mage(&["--periods", "wander=-5"], dir.path()), "-5");
    assert_bad_input(
        &mage(&["--periods", "teleport=100"], dir.path()),
        "teleport",
    );
    assert_bad_input(
        &mage(&["--mission", "goto:node:x"], dir.path()),
        "goto:node:x",
    );
    assert_bad_input(&mage(&["--localize", "guess"], dir.path()), "guess");
}

#[test]
fn a_run_directory_that_cannot_be_made_and_teleop_without_its_input_are_bad_input_before_the_run() {
    let dir = tempfile::tempdir().unwrap();
    // A file where the run directory's parent should be.
    std::fs::write(dir.path().join("taken"), "not a directory").unwrap();
    let output = mage(&["--minutes", "0.1", "--out", "taken/run"], dir.path());
    assert_bad_input(&output, "--out taken/run");
    for (flag, path) in [
        ("--summary-json", "taken/summary.json"),
        ("--mcap", "taken/run.mcap"),
        ("--rrd", "taken/run.rrd"),
    ] {
        let output = mage(&["--minutes", "0.1", flag, path], dir.path());
        assert_bad_input(&output, path);
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert_eq!(stderr.trim().lines().count(), 1, "one line: {stderr}");
    }
    let output = mage(&["sim", "--teleop", "keys", "--minutes", "0.1"], dir.path());
    assert_bad_input(&output, "--teleop keys needs --realtime");
    let output = mage(
        &["sim", "--teleop", "joystick", "--minutes", "0.1"],
        dir.path(),
    );
    assert_bad_input(&output, "no joystick");
    // Keys need a terminal; a test has none.
    let output = mage(
        &[
            "sim",
            "--realtime",
            "--console",
            "--minutes",
            "0.1",
            "--out",
            "console",
        ],
        dir.path(),
    );
    assert_bad_input(
        &output,
        "--console: standard input and output must be a terminal",
    );
    assert!(
        !dir.path().join("runs").exists() && !dir.path().join("console").exists(),
        "nothing is left of runs that did not start"
    );
}

#[test]
fn ctl_answers_for_a_run_that_is_not_there() {
    let dir = tempfile::tempdir().unwrap();
    let output = mage(&["ctl", ".", "status"], dir.path());
    assert_bad_input(&output, "no run listens there");
}

#[test]
fn a_bad_simulator_file_or_profile_is_bad_input_before_the_run() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("typo.toml"),
        "[sonar]\nnoise_bse_m = 0.05\n",
    )
    .unwrap();
    std::fs::write(
        dir.path().join("range.toml"),
        "[odometry]\ncontact_slip_fraction = 2.0\n",
    )
    .unwrap();
    std::fs::write(
        dir.path().join("still.yaml"),
        "people:\n  - path: [[1, 1]]\n    speed_m_per_s: 0\n",
    )
    .unwrap();
    for (arguments, named) in [
        (vec!["--sim-config", "typo.toml"], "noise_bse_m"),
        (vec!["--sim-config", "range.toml"], "contact_slip_fraction"),
        (vec!["--sim-config", "missing.toml"], "missing.toml"),
        (vec!["--profile", "roomba"], "roomba"),
        (vec!["--people", "still.yaml"], "speed_m_per_s"),
        (vec!["--people", "nobody.yaml"], "nobody.yaml"),
    ] {
        let mut full = vec!["sim", "--minutes", "0.1", "--out", "run"];
        full.extend(arguments);
        let output = mage(&full, dir.path());
        assert_bad_input(&output, named);
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert_eq!(stderr.trim().lines().count(), 1, "one line: {stderr}");
        assert!(
            !dir.path().join("run").exists(),
            "nothing was run: {stderr}"
        );
    }
}

#[test]
fn a_simulator_file_and_a_profile_change_the_run() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("noisy.toml"),
        "[odometry]\nwheel_diameter_error = 0.02\n",
    )
    .unwrap();
    let run = |name: &str, extra: &[&str]| -> serde_json::Value {
        let mut arguments = vec!["sim", "--minutes", "1", "--out", name];
        arguments.extend(extra);
        assert_success(&mage(&arguments, dir.path()));
        serde_json::from_str(
            &std::fs::read_to_string(dir.path().join(name).join("summary.json")).unwrap(),
        )
        .unwrap()
    };
    let plain = run("plain", &[]);
    let noisy = run(
        "noisy",
        &["--sim-config", "noisy.toml", "--localize", "off"],
    );
    let plain_off = run("plain-off", &["--localize", "off"]);
    let error = |summary: &serde_json::Value| summary["pose_error_m"]["final"].as_f64().unwrap();
    assert!(
        error(&noisy) > 2.0 * error(&plain_off),
        "a 2 % wheel error drifts farther: {} against {}",
        error(&noisy),
        error(&plain_off)
    );
    assert_eq!(plain["robot"], "magellan-pro");
    let big = run("b21r", &["--profile", "b21r"]);
    assert_eq!(big["robot"], "b21r");
}

#[test]
fn several_robots_leave_one_folder_each_and_more_starts_than_robots_is_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let output = mage(
        &[
            "sim",
            "--robots",
            "3",
            "--start",
            "3,4.45,0",
            "--start",
            "12,4.45,3.14",
            "--minutes",
            "0.5",
            "--out",
            "run",
        ],
        dir.path(),
    );
    assert_success(&output);
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("run/summary.json")).unwrap(),
    )
    .unwrap();
    let robots = summary["robots"].as_array().expect("robots[]");
    assert_eq!(robots.len(), 3);
    assert_eq!(robots[0]["start"][0], 3.0);
    assert_eq!(robots[1]["start"][0], 12.0);
    for robot in 1..3 {
        assert!(
            dir.path()
                .join(format!("run/robot-{robot}/summary.json"))
                .is_file(),
            "robot {robot} has its folder"
        );
    }
    let output = mage(
        &[
            "sim",
            "--robots",
            "1",
            "--start",
            "3,4.45,0",
            "--start",
            "12,4.45,0",
            "--out",
            "no",
        ],
        dir.path(),
    );
    assert_bad_input(&output, "--start");
    assert!(!dir.path().join("no").exists());
    assert_bad_input(&mage(&["sim", "--robots", "0"], dir.path()), "--robots");
}
