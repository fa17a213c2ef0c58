//! The paper's whole system on the real drivers: `mage emulate` serves a virtual rFlex
//! (with a ring dispenser on a digital output), a virtual VC-C4 and the simulated camera's
//! frames on a Unix socket, and `mage robot` drives it through the real protocols. The
//! robot drops a ring through the emulator's dispenser, sees it again through the
//! emulated camera and head, and corrects its odometry; `mage sim` and `mage replay`
//! install the very same schemas for the same sources.

use mage_robot::Pose2D;
use mage_sim::{Cell, World};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::Duration;

/// A closed corridor 3.5 m long and 1.2 m wide: started near its west end facing east,
/// the robot drops a ring, reaches the east end, turns and drives back over it, so the
/// ring comes into view within half a minute whatever the seed.
fn corridor(dir: &Path) -> PathBuf {
    const RESOLUTION_M: f64 = 0.05;
    let (width, height) = (100, 60);
    let cells = (0..width * height)
        .map(|index| {
            let x_m = ((index % width) as f64 + 0.5) * RESOLUTION_M;
            let y_m = ((index / width) as f64 + 0.5) * RESOLUTION_M;
            if (0.5..4.0).contains(&x_m) && (0.9..2.1).contains(&y_m) {
                Cell::Free
            } else {
                Cell::Occupied
            }
        })
        .collect();
    let world = World::from_cells(
        "corridor",
        RESOLUTION_M,
        Pose2D::identity(),
        width,
        height,
        cells,
        None,
    )
    .expect("a valid world");
    let path = dir.join("corridor.yaml");
    world.write_map_server(&path).expect("written");
    path
}

const MISSION: &str = "explore:20s,survey:15s";
/// Near the corridor's west end, facing east.
const START: &str = "1.0,1.5,0";

fn mage() -> Command {
    Command::new(env!("CARGO_BIN_EXE_mage"))
}

fn succeeded(output: &Output) {
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
}

fn summary(run_dir: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(run_dir.join("summary.json")).expect("summary.json");
    serde_json::from_str(&text).expect("JSON")
}

fn schemas(summary: &serde_json::Value) -> Vec<String> {
    summary["schemas"]
        .as_object()
        .expect("schemas")
        .keys()
        .cloned()
        .collect()
}

/// `mage emulate` on `world`, with its devices at fixed paths in `dir`; killed on drop.
struct Emulator(Child);

impl Drop for Emulator {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[allow(
    clippy::disallowed_methods,
    reason = "the emulator runs in real time; the test waits on the wall clock"
)]
fn emulate(world: &Path, dir: &Path) -> Emulator {
    emulate_with(world, dir, &[])
}

#[allow(
    clippy::disallowed_methods,
    reason = "the emulator runs in real time; the test waits on the wall clock"
)]
fn emulate_with(world: &Path, dir: &Path, extra: &[&str]) -> Emulator {
    let child = mage()
        .args(["emulate", "--start", START, "--world"])
        .arg(world)
        .args(extra)
        .arg("--link-rflex")
        .arg(dir.join("rflex"))
        .arg("--link-ptz")
        .arg(dir.join("ptz"))
        .arg("--camera-socket")
        .arg(dir.join("camera.sock"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("mage emulate starts");
    for _ in 0..200 {
        if dir.join("camera.sock").exists() && dir.join("ptz").exists() {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    Emulator(child)
}

#[test]
fn the_robot_drops_a_ring_through_the_emulator_sees_it_again_and_corrects_and_every_command_installs_the_same_schemas()
 {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let world = corridor(dir.path());
    let emulator = emulate(&world, dir.path());
    let robot_dir = dir.path().join("robot");
    let output = mage()
        .args(["robot", "--port"])
        .arg(dir.path().join("rflex"))
        .arg("--ptz-port")
        .arg(dir.path().join("ptz"))
        .arg(format!(
            "--camera=unix:{}",
            dir.path().join("camera.sock").display()
        ))
        .args([
            "--dispenser",
            "dio:0x50:0",
            "--mission",
            MISSION,
            "--minutes",
            "0.6",
        ])
        .arg("--out")
        .arg(&robot_dir)
        .arg("--mcap")
        .arg(dir.path().join("robot.mcap"))
        .current_dir(dir.path())
        .output()
        .expect("mage robot runs");
    drop(emulator);
    succeeded(&output);
    let robot = summary(&robot_dir);
    assert_eq!(robot["source"], "robot");
    let landmarks = &robot["landmarks"];
    assert!(landmarks["dropped"].as_u64() >= Some(1), "{landmarks}");
    assert!(landmarks["sightings"].as_u64() >= Some(1), "{landmarks}");
    assert!(landmarks["corrections"].as_u64() >= Some(1), "{landmarks}");
    assert!(robot["topo"]["nodes"].as_u64() >= Some(1), "{robot}");
    // The map is there, but nothing true to score it against: no truth on a robot.
    assert!(robot_dir.join("map.yaml").exists());
    for truth_only in [
        "map",
        "pose_error_m",
        "heading_error_rad",
        "distance_m",
        "contacts",
    ] {
        assert!(robot.get(truth_only).is_none(), "{truth_only}: {robot}");
    }
    let phases: Vec<&str> = robot["mission"]
        .as_array()
        .expect("phases")
        .iter()
        .filter_map(|phase| phase["mode"].as_str())
        .collect();
    assert_eq!(phases, ["explore", "survey"]);

    // The same sources in the simulator, and the replays of both recordings.
    let sim_dir = dir.path().join("sim");
    let output = mage()
        .args(["sim", "--start", START, "--world"])
        .arg(&world)
        .args(["--mission", MISSION, "--minutes", "0.6"])
        .arg("--out")
        .arg(&sim_dir)
        .arg("--mcap")
        .arg(dir.path().join("sim.mcap"))
        .output()
        .expect("mage sim runs");
    succeeded(&output);
    let mut all = vec![schemas(&robot), schemas(&summary(&sim_dir))];
    for recording in ["robot", "sim"] {
        let replay_dir = dir.path().join(format!("replay-{recording}"));
        let output = mage()
            .arg("replay")
            .arg(dir.path().join(format!("{recording}.mcap")))
            .arg("--out")
            .arg(&replay_dir)
            .output()
            .expect("mage replay runs");
        succeeded(&output);
        let replayed = summary(&replay_dir);
        assert_eq!(replayed["source"], "replay");
        // The robot's rings, replayed from its recording: the same ones, at the same moments.
        if recording == "robot" {
            assert_eq!(
                replayed["landmarks"]["dropped"],
                robot["landmarks"]["dropped"]
            );
        }
        all.push(schemas(&replayed));
    }
    let expected = [
        "droplm",
        "frontier",
        "goalpoint",
        "lm",
        "map",
        "path",
        "stalled",
        "survey",
        "teleop",
        "wander",
    ];
    for listed in &all {
        assert_eq!(listed, &expected, "sim, robot and replay: {all:?}");
    }
}

/// Eighteen seconds of `mage robot` with `extra` flags on the emulator `emulate` serves
/// in `dir`; its output and its run directory.
fn robot_on_the_emulator(dir: &Path, extra: &[&str]) -> (Output, PathBuf) {
    let robot_dir = dir.join("robot");
    let output = mage()
        .args(["robot", "--minutes", "0.3"])
        .args(extra)
        .arg("--port")
        .arg(dir.join("rflex"))
        .arg("--out")
        .arg(&robot_dir)
        .current_dir(dir)
        .output()
        .expect("mage robot runs");
    (output, robot_dir)
}

fn assert_bad_input(output: &Output, must_name: &str) {
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(2), "stderr: {stderr}");
    assert!(stderr.contains(must_name), "names `{must_name}`: {stderr}");
    assert_eq!(stderr.trim().lines().count(), 1, "one line: {stderr}");
}

#[test]
fn over_the_pseudo_terminal_a_lost_sonar_and_a_set_brake_are_noticed_and_survived() {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let world = corridor(dir.path());
    let emulator = emulate_with(
        &world,
        dir.path(),
        &["--faults", "drop-sonar@4s,brake-on@10s"],
    );
    let (output, robot_dir) = robot_on_the_emulator(dir.path(), &[]);
    drop(emulator);
    succeeded(&output);
    let robot = summary(&robot_dir);
    let sonar = &robot["streams"]["sonar"];
    assert!(sonar["gaps"].as_u64() >= Some(1), "{robot}");
    assert!(sonar["rerequests"].as_u64() >= Some(1), "{robot}");
    let reactive = &robot["reactive"];
    assert!(reactive["silent_stops"].as_u64() >= Some(1), "{reactive}");
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(stdout.contains("streams fell silent: sonar"), "{stdout}");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("brake set while motion is commanded"),
        "the set brake is said: {stderr}"
    );
    // It drove before, between and after both faults.
    assert!(robot["odometry_distance_m"].as_f64() > Some(2.0), "{robot}");
}

#[test]
fn a_camera_socket_nobody_serves_an_unknown_dispenser_and_a_camera_section_missing_a_field_are_bad_input()
 {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let world = corridor(dir.path());
    let emulator = emulate(&world, dir.path());
    let robot = |extra: &[&str]| {
        mage()
            .args(["robot", "--minutes", "0.1", "--port"])
            .arg(dir.path().join("rflex"))
            .args(extra)
            .current_dir(dir.path())
            .output()
            .expect("mage robot runs")
    };
    assert_bad_input(
        &robot(&[
            "--camera",
            "unix:/nowhere/frames.sock",
            "--dispenser",
            "none",
        ]),
        "/nowhere/frames.sock",
    );
    assert_bad_input(&robot(&["--dispenser", "catapult"]), "catapult");
    assert_bad_input(&robot(&["--dispenser", "dio:0x50:9"]), "dio:0x50:9");
    drop(emulator);
    let profile = dir.path().join("no-height.toml");
    let shipped = include_str!("../../crates/rflex/profiles/magellan-pro.toml");
    std::fs::write(&profile, shipped.replace("height_m = 0.45\n", "")).expect("written");
    let output = mage()
        .args(["robot", "--port", "/dev/null", "--profile"])
        .arg(&profile)
        .output()
        .expect("mage robot runs");
    assert_bad_input(&output, "height_m");
    // And nothing was written for runs that never started.
    assert!(!dir.path().join("runs").exists());
}

#[test]
fn the_emulators_joystick_drives_the_robot_in_teleop_and_a_released_trigger_stops_it() {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let world = corridor(dir.path());
    // The stick forward with the trigger held from 3 s to 9 s, then let go.
    let emulator = emulate_with(&world, dir.path(), &["--joystick", "3s:0,60,1;9s:0,60,0"]);
    let (output, robot_dir) =
        robot_on_the_emulator(dir.path(), &["--mission", "pause", "--teleop", "joystick"]);
    drop(emulator);
    succeeded(&output);
    let robot = summary(&robot_dir);
    let modes: Vec<&str> = robot["mission"]
        .as_array()
        .expect("phases")
        .iter()
        .filter_map(|phase| phase["mode"].as_str())
        .collect();
    assert_eq!(modes.first(), Some(&"pause"), "{robot}");
    assert!(
        modes.contains(&"teleop"),
        "the trigger entered teleop: {modes:?}"
    );
    let driven_m = robot["odometry_distance_m"].as_f64().unwrap_or_default();
    assert!(driven_m > 0.5, "the stick drove the robot: {driven_m} m");
    // After the trigger is let go (and the robot has braked), it stands still.
    let trajectory = std::fs::read_to_string(robot_dir.join("trajectory.csv")).expect("trajectory");
    let late: Vec<(f64, f64)> = trajectory
        .lines()
        .skip(1)
        .filter_map(|line| {
            let fields: Vec<f64> = line
                .split(',')
                .filter_map(|field| field.parse().ok())
                .collect();
            (fields.first() > Some(&12.0)).then(|| (fields[1], fields[2]))
        })
        .collect();
    assert!(late.len() >= 3, "samples after the release: {trajectory}");
    let (first_x, first_y) = late[0];
    assert!(
        late.iter()
            .all(|(x, y)| (x - first_x).hypot(y - first_y) < 0.02),
        "still after the release: {late:?}"
    );
}
