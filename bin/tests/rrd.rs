//! The Rerun recording of `--rrd` read back with Rerun's own decoder: it decodes, and its
//! entities are the documented ones (bin/src/viz.rs).
#![cfg(feature = "rerun")]

use std::collections::BTreeSet;
use std::process::Command;

#[test]
fn a_saved_recording_decodes_and_holds_the_documented_entities() {
    let dir = tempfile::tempdir().unwrap();
    let rrd = dir.path().join("run.rrd");
    let output = Command::new(env!("CARGO_BIN_EXE_mage"))
        .args(["--minutes", "1", "--out", "run", "--rrd"])
        .arg(&rrd)
        .current_dir(dir.path())
        .output()
        .expect("the mage binary runs");
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let file = std::io::BufReader::new(std::fs::File::open(&rrd).unwrap());
    let mut entities = BTreeSet::new();
    let mut rows: std::collections::BTreeMap<String, usize> = Default::default();
    let mut messages = 0;
    for message in re_log_encoding::Decoder::<re_log_types::LogMsg>::decode_lazy(file) {
        let message = message.expect("every message decodes");
        messages += 1;
        if let re_log_types::LogMsg::ArrowMsg(_, arrow) = &message {
            let chunk = re_chunk::Chunk::from_arrow_msg(arrow).expect("a chunk");
            entities.insert(chunk.entity_path().to_string());
            *rows.entry(chunk.entity_path().to_string()).or_default() += chunk.num_rows();
        }
    }
    assert!(messages > 10, "{messages} messages");
    for documented in [
        "/world/floorplan",
        "/world/grid",
        "/world/robot/truth",
        "/world/robot/truth/heading",
        "/world/robot/odometry",
        "/world/robot/estimate",
        "/world/robot/bumpers",
        "/world/topo/nodes",
        "/world/topo/edges",
        "/world/topo/base",
        "/world/rings/true",
        "/world/rings/known",
        "/world/rings/sightings",
        "/world/corrections",
        "/camera/image",
        "/plots/pose_error",
        "/plots/heading_error",
        "/planner/mode",
        "/planner/periods/map",
        "/plots/schema_lateness/lm",
    ] {
        assert!(
            entities.contains(documented),
            "`{documented}` is missing from {entities:?}"
        );
    }
    assert!(
        entities
            .iter()
            .any(|path| path.starts_with("/world/robot/sonar/")),
        "{entities:?}"
    );
    // The values sent in columns are all there, each its own row: a pose every 200 ms
    // of the minute, a cone every 0.5 s per transducer, a plotted value a second.
    let rows_of = |path: &str| rows.get(path).copied().unwrap_or(0);
    assert!(rows_of("/world/robot/truth") >= 295, "{rows:?}");
    assert!(rows_of("/world/robot/estimate/heading") >= 295, "{rows:?}");
    assert!(rows_of("/world/robot/sonar/0") >= 118, "{rows:?}");
    assert!(rows_of("/plots/pose_error") >= 59, "{rows:?}");
    // A trail point a second, in stretches of a minute: the first holds 60 points (one
    // row per point), the next starts with the run's last second.
    assert_eq!(rows_of("/world/robot/truth/trail/0"), 60, "{rows:?}");
    assert!(rows_of("/world/robot/truth/trail/1") >= 1, "{rows:?}");
    assert!(rows_of("/world/robot/odometry/trail/1") >= 1, "{rows:?}");
}
