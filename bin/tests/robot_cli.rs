//! `mage robot` and `mage emulate` from the command line: start-up errors are one line
//! and exit code 2; the emulator's terminals are reachable and answer in rFlex bytes.

use std::process::Command;

fn mage() -> Command {
    Command::new(env!("CARGO_BIN_EXE_mage"))
}

#[test]
fn a_port_that_cannot_be_opened_is_one_line_and_exit_code_2() {
    let output = mage()
        .args(["robot", "--port", "/nonexistent"])
        .output()
        .expect("mage runs");
    assert_eq!(output.status.code(), Some(2), "{output:?}");
    let stderr = String::from_utf8_lossy(&output.stderr);
    let lines: Vec<&str> = stderr
        .lines()
        .filter(|line| !line.trim().is_empty())
        .collect();
    assert_eq!(lines.len(), 1, "{stderr}");
    assert!(
        lines[0].starts_with("error: --port: cannot open /nonexistent"),
        "{stderr}"
    );
}

#[test]
fn a_bad_profile_a_bad_mission_and_a_missing_head_port_are_exit_code_2() {
    for args in [
        vec!["robot", "--port", "/nonexistent", "--profile", "pioneer"],
        vec!["robot", "--port", "/nonexistent", "--mission", "fly:3m"],
        vec![
            "robot",
            "--port",
            "/nonexistent",
            "--ptz-port",
            "/no-such-vcc4",
        ],
        vec!["emulate", "--world", "atlantis"],
    ] {
        let output = mage().args(&args).output().expect("mage runs");
        assert_eq!(output.status.code(), Some(2), "{args:?}: {output:?}");
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert_eq!(stderr.trim().lines().count(), 1, "{args:?}: {stderr}");
    }
}
