//! The operator's seat: teleop keys with their dead-man through the whole stack over the
//! simulated base (scripted keys under paused time), and the control socket against a
//! simulated run.

use crate::support;
use mage_app::stack::{Stack, StackLinks, StackOptions};
use mage_app::teleop::{Direction, KeyMeaning, KeyPhase, KeyPress, KeyTeleop};
use mage_planner::{Mission, PhaseRecord};
use mage_robot::{BaseDriver, BaseLink, MotionCommand, Pose2D, RobotProfile, RobotState, RunClock};
use mage_sim::{GroundTruth, SimBase, SimConfig, World};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{mpsc, watch};
use tokio_util::sync::CancellationToken;

/// A room 8 m by 4 m, the robot in its middle facing east.
fn room(dir: &std::path::Path) -> (std::path::PathBuf, Pose2D) {
    let path = support::write_world(dir, "room", 8.0, 4.0, &[[0.2, 0.2, 7.8, 3.8]]);
    (path, Pose2D::new(3.0, 2.0, 0.0))
}

/// What a driven run gives back.
struct Driven {
    commands: Vec<MotionCommand>,
    phases: Vec<PhaseRecord>,
    truth: GroundTruth,
    /// The farthest east the robot truly was.
    max_x_m: f64,
}

/// A corridor 1.2 m wide ending in a wall at x = 7.5 m; the robot starts 1.5 m from the
/// end, facing it.
fn corridor_end(dir: &std::path::Path) -> (std::path::PathBuf, Pose2D) {
    let path = support::write_world(
        dir,
        "corridor_end",
        9.0,
        5.0,
        &[[0.2, 0.2, 4.0, 4.8], [4.0, 1.9, 7.5, 3.1]],
    );
    (path, Pose2D::new(6.0, 2.5, 0.0))
}

/// The whole stack over the simulated base in the world `room` draws, the keys of
/// `script` played at their instants (the terminal reporting releases or not), for
/// `seconds`.
async fn drive(
    room: fn(&std::path::Path) -> (std::path::PathBuf, Pose2D),
    mission: &str,
    script: Vec<(f64, KeyMeaning, KeyPhase)>,
    releases_known: bool,
    seconds: f64,
) -> Driven {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let (path, start) = room(dir.path());
    let world = Arc::new(World::load(&path).expect("the world loads"));
    let profile = RobotProfile::magellan_pro();
    let (base, truth) = SimBase::new(Arc::clone(&world), SimConfig::new(1, start));
    let clock = RunClock::start();
    let shutdown = CancellationToken::new();
    let (state_tx, state_rx) = watch::channel(RobotState::for_profile(&profile));
    let (commands_tx, commands_rx) = watch::channel(None);
    let stack = Stack::spawn(
        &profile,
        StackOptions::new(
            &profile,
            Mission::parse(mission).expect("a valid mission"),
            start,
        ),
        StackLinks {
            state: state_rx,
            commands: commands_tx,
            clock,
            shutdown: shutdown.clone(),
        },
    )
    .expect("the stack starts");
    let mut seen = commands_rx.clone();
    let mut truth_seen = truth.clone();
    let farthest = tokio::spawn(async move {
        let mut max_x_m = f64::NEG_INFINITY;
        while truth_seen.changed().await.is_ok() {
            max_x_m = max_x_m.max(truth_seen.borrow_and_update().pose.x_m);
        }
        max_x_m
    });
    let base = tokio::spawn(base.run(BaseLink {
        state: state_tx,
        commands: commands_rx,
        clock,
        shutdown: shutdown.clone(),
    }));
    let recorder = tokio::spawn(async move {
        let mut commands = Vec::new();
        while seen.changed().await.is_ok() {
            if let Some(command) = *seen.borrow_and_update() {
                commands.push(command);
            }
        }
        commands
    });
    let (keys_tx, keys_rx) = mpsc::channel(64);
    let keys = tokio::spawn(mage_app::teleop::follow_keys(
        keys_rx,
        KeyTeleop::new(&profile, releases_known),
        stack.teleop.clone(),
        stack.commands.clone(),
        stack.mode.clone(),
        clock,
        shutdown.clone(),
    ));
    let player = tokio::spawn(async move {
        for (at_s, meaning, phase) in script {
            tokio::time::sleep_until(clock.instant_of(Duration::from_secs_f64(at_s))).await;
            if keys_tx.send(KeyPress { meaning, phase }).await.is_err() {
                return;
            }
        }
        // The sender stays: the terminal is still there, only no key comes.
        std::future::pending::<()>().await;
    });
    tokio::time::sleep_until(clock.instant_of(Duration::from_secs_f64(seconds))).await;
    shutdown.cancel();
    player.abort();
    let report = stack.join().await.expect("the layers end");
    base.await.expect("the base ends").expect("the base ran");
    keys.await.expect("the keys end");
    let commands = recorder.await.expect("the recorder ends");
    let truth_now = *truth.borrow();
    drop(truth);
    Driven {
        commands,
        phases: report.phases,
        truth: truth_now,
        max_x_m: farthest.await.expect("the truth watcher ends"),
    }
}

/// Up pressed at `from_s`, then repeated every 33 ms (a terminal's auto-repeat) to `to_s`.
fn held_up(from_s: f64, to_s: f64) -> Vec<(f64, KeyMeaning, KeyPhase)> {
    let up = KeyMeaning::Drive(Direction::Forward);
    let mut script = vec![(from_s, up, KeyPhase::Press)];
    let mut at_s = from_s + 0.033;
    while at_s <= to_s {
        script.push((at_s, up, KeyPhase::Repeat));
        at_s += 0.033;
    }
    script
}

fn moving(command: &MotionCommand) -> bool {
    command.translate_m_per_s != 0.0 || command.rotate_rad_per_s != 0.0
}

#[tokio::test(start_paused = true)]
async fn keys_drive_in_teleop_and_the_deadman_stops_within_200_ms() {
    let toggle = |at_s| (at_s, KeyMeaning::Toggle, KeyPhase::Press);
    let mut script = vec![toggle(1.0)];
    script.extend(held_up(1.5, 3.5));
    script.push(toggle(6.0));
    let driven = drive(room, "explore:20s", script.clone(), false, 8.0).await;
    let last_key_s = script
        .iter()
        .filter(|(_, meaning, _)| matches!(meaning, KeyMeaning::Drive(_)))
        .map(|(at_s, _, _)| *at_s)
        .fold(0.0, f64::max);
    let at = |command: &MotionCommand| command.issued_at.as_secs_f64();
    // Driving while the key repeats.
    assert!(
        driven.commands.iter().any(|command| at(command) > 2.0
            && at(command) < 3.5
            && command.translate_m_per_s > 0.2),
        "forward while the key is held"
    );
    // The first stop after the last repeat, and no motion after it until teleop ends.
    let stopped_s = driven
        .commands
        .iter()
        .filter(|command| at(command) > last_key_s && !moving(command))
        .map(at)
        .next()
        .expect("a stop after the last key");
    eprintln!(
        "the dead-man stopped the robot {:.3} s after the last key",
        stopped_s - last_key_s
    );
    assert!(
        stopped_s - last_key_s <= 0.2,
        "the dead-man stopped {:.3} s after the last key",
        stopped_s - last_key_s
    );
    assert!(
        driven
            .commands
            .iter()
            .filter(|command| at(command) > stopped_s && at(command) < 6.0)
            .all(|command| !moving(command)),
        "still until teleop ends"
    );
    let phases: Vec<(&str, &str)> = driven
        .phases
        .iter()
        .map(|phase| (phase.mode.as_str(), phase.outcome.as_str()))
        .collect();
    assert_eq!(
        phases,
        [
            ("explore", "interrupted"),
            ("teleop", "resumed"),
            ("explore", "run ended")
        ],
        "t enters teleop and leaves it back to the mission"
    );
    let teleop = &driven.phases[1];
    assert!((teleop.started_s - 1.0).abs() < 0.1 && (teleop.ended_s - 6.0).abs() < 0.1);
}

#[tokio::test(start_paused = true)]
async fn a_key_held_toward_the_end_of_a_corridor_is_stopped_short_of_the_wall() {
    let up = KeyMeaning::Drive(Direction::Forward);
    // Released never: the terminal reports releases, so the key is held to the end.
    let driven = drive(
        corridor_end,
        "teleop",
        vec![(0.5, up, KeyPhase::Press)],
        true,
        30.0,
    )
    .await;
    let (_, start) = corridor_end(tempfile::tempdir().expect("a directory").path());
    let end_wall_m = 7.5;
    let radius_m = RobotProfile::magellan_pro().body_radius_m;
    assert!(
        driven.max_x_m > start.x_m + 0.15,
        "the key drove the robot toward the wall: {:.2} m from {:.2} m",
        driven.max_x_m,
        start.x_m
    );
    assert_eq!(driven.truth.contacts, 0, "no contact with the wall");
    assert!(
        driven.max_x_m + radius_m < end_wall_m,
        "stopped short of the wall: at most x {:.2} m",
        driven.max_x_m
    );
}

/// A pause in wall time, between an operator's commands (the run goes on meanwhile, at
/// the speed of paused time).
#[allow(
    clippy::disallowed_methods,
    reason = "the operator's client waits in wall time, as a person at `mage ctl` does"
)]
fn wall_pause(pause: Duration) {
    std::thread::sleep(pause);
}

/// Sends each line of `lines` to the socket at `path` (waiting for it to appear), and
/// returns the answers; a line ending without a newline is sent last and the connection
/// closed.
#[allow(
    clippy::disallowed_methods,
    reason = "a client on a thread of its own, in wall time, as `mage ctl` is"
)]
fn converse(path: &std::path::Path, lines: &[&[u8]]) -> Vec<serde_json::Value> {
    use std::io::{BufRead, BufReader, Write};
    let mut stream = loop {
        match std::os::unix::net::UnixStream::connect(path) {
            Ok(stream) => break stream,
            Err(_) => std::thread::sleep(Duration::from_millis(5)),
        }
    };
    stream
        .set_read_timeout(Some(Duration::from_secs(20)))
        .expect("a timeout");
    let mut reader = BufReader::new(stream.try_clone().expect("a clone"));
    let mut answers = Vec::new();
    for line in lines {
        stream.write_all(line).expect("sent");
        if !line.ends_with(b"\n") {
            // Hang up mid-line.
            return answers;
        }
        let mut answer = String::new();
        reader.read_line(&mut answer).expect("an answer");
        answers.push(serde_json::from_str(&answer).expect("an answer is JSON"));
    }
    answers
}

#[test]
fn the_control_socket_takes_goals_refuses_garbage_and_stops_the_run() {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let socket = dir.path().join(mage_app::control::SOCKET_NAME);
    let mut options = support::options("hicks", 300 * 60, 1);
    options.operator.control = Some(socket.clone());
    let client = std::thread::Builder::new()
        .name("client".to_owned())
        .spawn({
            let socket = socket.clone();
            move || {
                let long = vec![b'x'; 5000];
                let long_line = [long.as_slice(), b"\n"].concat();
                let first = converse(
                    &socket,
                    &[
                        b"status\n",
                        b"goto 16.0,7.5\n",
                        b"fly away\n",
                        long_line.as_slice(),
                        b"\xff\xfe\n",
                        b"periods nosuch=5\n",
                        b"goto 1,2", // hung up mid-line: not a command
                    ],
                );
                let second = converse(
                    &socket,
                    &[
                        b"status\n",
                        b"help\n",
                        b"periods wander=800\n",
                        b"pause\n",
                        b"resume\n",
                        b"teleop\n",
                        b"resume\n",
                        b"return-home\n",
                        b"goto node:0\n",
                        b"mission survey:5s,explore\n",
                        b"stop\n",
                    ],
                );
                (first, second)
            }
        })
        .expect("the client starts");
    let result = support::run_with(&options);
    let (first, second) = client.join().expect("the client ends");
    let ok = |answer: &serde_json::Value| answer["ok"].as_bool() == Some(true);
    assert!(
        ok(&first[0]) && first[0]["mode"].is_string(),
        "{:?}",
        first[0]
    );
    assert!(ok(&first[1]), "the goal is taken: {:?}", first[1]);
    for (refused, named) in [
        (&first[2], "unknown command `fly`"),
        (&first[3], "longer than 1024 bytes"),
        (&first[4], "not UTF-8"),
        (&first[5], "nosuch"),
    ] {
        assert!(!ok(refused), "{refused:?}");
        let error = refused["error"].as_str().unwrap_or_default();
        assert!(error.contains(named), "`{named}` in {error}");
    }
    assert!(
        ok(&second[0]),
        "the run went on after the garbage: {:?}",
        second[0]
    );
    assert!(second.iter().all(ok), "every command taken: {second:?}");
    assert!(
        second[1]["answer"]
            .as_str()
            .is_some_and(|help| help.contains("return-home")),
        "{:?}",
        second[1]
    );
    let modes: Vec<&str> = result
        .summary
        .mission
        .iter()
        .map(|phase| phase.mode.as_str())
        .collect();
    assert_eq!(modes.first(), Some(&"explore"));
    assert!(
        modes.contains(&"goto:16,7.5"),
        "the goal is in the mission list: {modes:?}"
    );
    assert!(
        !modes.contains(&"goto:1,2"),
        "the half line did nothing: {modes:?}"
    );
    for mode in ["pause", "teleop", "return-home", "goto:node:0", "survey"] {
        assert!(
            modes.contains(&mode),
            "`{mode}` in the mission list: {modes:?}"
        );
    }
    let last = result.summary.mission.last().expect("phases");
    assert_eq!(last.outcome, "stopped", "{:?}", result.summary.mission);
    assert!(
        result.summary.sim_seconds < 300.0 * 60.0,
        "stop ended the run early"
    );
    assert!(!socket.exists(), "the socket goes with the run");
}

#[test]
fn a_replay_gives_the_operators_commands_again_at_their_instants() {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let socket = dir.path().join(mage_app::control::SOCKET_NAME);
    let recording = dir.path().join("run.mcap");
    let mut options = support::options("hicks", 120 * 60, 3);
    options.operator.control = Some(socket.clone());
    options.mcap = Some(recording.clone());
    let client = std::thread::Builder::new()
        .name("client".to_owned())
        .spawn({
            let socket = socket.clone();
            move || {
                let lines: [&[u8]; 5] = [
                    b"goto 16.0,7.5\n",
                    b"pause\n",
                    b"resume\n",
                    b"mission survey:20s,explore:1m\n",
                    b"stop\n",
                ];
                lines
                    .iter()
                    .flat_map(|line| {
                        wall_pause(Duration::from_millis(40));
                        converse(&socket, &[line])
                    })
                    .collect::<Vec<_>>()
            }
        })
        .expect("the client starts");
    let original = support::run_with(&options);
    let answers = client.join().expect("the client ends");
    assert!(
        answers.iter().all(|answer| answer["ok"] == true),
        "{answers:?}"
    );
    let replayed = mage_app::replay::run_replay(&mage_app::replay::ReplayOptions {
        path: recording,
        ..mage_app::replay::ReplayOptions::default()
    })
    .expect("the recording replays");
    let phases = |summary: &mage_app::Summary| -> Vec<(String, String, i64)> {
        summary
            .mission
            .iter()
            .map(|phase| {
                (
                    phase.mode.clone(),
                    phase.outcome.clone(),
                    (phase.started_s * 10.0).round() as i64,
                )
            })
            .collect()
    };
    let recorded = phases(&original.summary);
    assert!(recorded.len() >= 5, "the operator's phases: {recorded:?}");
    assert_eq!(
        phases(&replayed.result.summary),
        recorded,
        "the replay's planner went through the same phases at the same instants"
    );
}

#[test]
fn a_named_place_of_a_loaded_map_is_a_goal_over_the_socket() {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let saved = dir.path().join("saved");
    let built = support::run("hicks", 2, 1);
    mage_app::output::write_run_dir(&saved, &built).expect("the run directory is written");
    mage_app::prior::name_place(&saved, 0, "start").expect("named");
    let socket = dir.path().join(mage_app::control::SOCKET_NAME);
    let mut options = support::options("hicks", 120 * 60, 1);
    options.map_in = Some(saved);
    options.operator.control = Some(socket.clone());
    let client = std::thread::Builder::new()
        .name("client".to_owned())
        .spawn(move || {
            converse(
                &socket,
                &[b"goto place:nowhere\n", b"goto place:start\n", b"stop\n"],
            )
        })
        .expect("the client starts");
    let result = support::run_with(&options);
    let answers = client.join().expect("the client ends");
    let error = answers[0]["error"].as_str().unwrap_or_default();
    assert!(
        error.contains("nowhere") && error.contains("start"),
        "refused, naming the places there are: {error}"
    );
    assert_eq!(answers[1]["ok"], true, "{:?}", answers[1]);
    assert!(
        result
            .summary
            .mission
            .iter()
            .any(|phase| phase.mode == "goto:node:0"),
        "{:?}",
        result.summary.mission
    );
}
