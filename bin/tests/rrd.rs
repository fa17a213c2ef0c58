//! The Rerun recording of `--rrd` read back with Rerun's own decoder: it decodes, its
//! entities are the documented ones (bin/src/viz.rs), and so is its default layout.
#![cfg(feature = "rerun")]

use re_log_types::{LogMsg, StoreKind};
use std::collections::{BTreeMap, BTreeSet};
use std::process::Command;
use std::sync::OnceLock;

/// The chunks of a one-minute simulated run's recording, decoded once for every test,
/// with whether each belongs to the blueprint.
fn recording() -> &'static [(StoreKind, re_chunk::Chunk)] {
    static CHUNKS: OnceLock<Vec<(StoreKind, re_chunk::Chunk)>> = OnceLock::new();
    CHUNKS.get_or_init(|| {
        let dir = tempfile::tempdir().expect("a temporary directory");
        let rrd = dir.path().join("run.rrd");
        let output = Command::new(env!("CARGO_BIN_EXE_mage"))
            .args(["--minutes", "1", "--out", "run", "--rrd"])
            .arg(&rrd)
            .current_dir(dir.path())
            .output()
            .expect("the mage binary runs");
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(output.status.success(), "{stderr}");
        assert!(
            !stderr.contains("undrawn"),
            "a saved recording drops nothing: {stderr}"
        );
        let file = std::io::BufReader::new(std::fs::File::open(&rrd).expect("the recording"));
        let mut chunks = Vec::new();
        for message in re_log_encoding::Decoder::<LogMsg>::decode_lazy(file) {
            if let LogMsg::ArrowMsg(store, arrow) = message.expect("every message decodes") {
                let chunk = re_chunk::Chunk::from_arrow_msg(&arrow).expect("a chunk");
                chunks.push((store.kind(), chunk));
            }
        }
        chunks
    })
}

fn of_kind(kind: StoreKind) -> impl Iterator<Item = &'static re_chunk::Chunk> {
    let chunks = recording().iter().filter(move |(of, _)| *of == kind);
    chunks.map(|(_, chunk)| chunk)
}

/// The strings of `component` logged at `entity` (any entity, if empty) in the blueprint.
fn blueprint_strings(entity: &str, component: &'static str) -> Vec<String> {
    let chunks = of_kind(StoreKind::Blueprint)
        .filter(|chunk| entity.is_empty() || chunk.entity_path().to_string() == entity);
    let slices = chunks.flat_map(|chunk| chunk.iter_slices::<String>(component.into()));
    slices.flatten().map(|text| text.to_string()).collect()
}

#[test]
fn a_saved_recording_decodes_and_holds_the_documented_entities() {
    let mut rows: BTreeMap<String, usize> = BTreeMap::new();
    let mut components: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for chunk in of_kind(StoreKind::Recording) {
        let path = chunk.entity_path().to_string();
        if !chunk.is_static() {
            *rows.entry(path.clone()).or_default() += chunk.num_rows();
        }
        let logged = chunk
            .component_descriptors()
            .map(|it| it.component.to_string());
        components.entry(path).or_default().extend(logged);
    }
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
        "/robot/streams/sonar",
        "/plots/schema_lateness/lm",
    ] {
        assert!(
            components.contains_key(documented),
            "`{documented}` is missing from {components:?}"
        );
    }
    // The map's entities are 2D ones, which the 2D view draws.
    for (path, component) in [
        ("/world/robot/truth", "Points2D:positions"),
        ("/world/robot/estimate/heading", "Arrows2D:vectors"),
        ("/world/robot/sonar/0", "LineStrips2D:strips"),
        ("/world/topo/edges", "LineStrips2D:strips"),
        ("/planner/mode", "StateChange:state"),
        ("/planner/periods/map", "StateChange:state"),
        ("/world/floorplan", "GridMap:draw_order"),
    ] {
        let logged = components.get(path);
        assert!(
            logged.is_some_and(|logged| logged.contains(component)),
            "{path}: {logged:?}"
        );
    }
    // A pose every 200 ms of the minute, a cone every 0.5 s per transducer, a plotted
    // value a second.
    let rows_of = |path: &str| rows.get(path).copied().unwrap_or(0);
    assert!(rows_of("/world/robot/truth") >= 295, "{rows:?}");
    assert!(rows_of("/world/robot/estimate/heading") >= 295, "{rows:?}");
    assert!(rows_of("/world/robot/sonar/0") >= 118, "{rows:?}");
    assert!(rows_of("/plots/pose_error") >= 59, "{rows:?}");
    assert!(rows_of("/planner/mode") >= 1, "{rows:?}");
    // A trail point a second, in stretches of a minute: the first holds 60 points (one
    // row per point), the next starts with the run's last second; the estimate's too.
    for pose in ["truth", "odometry", "estimate"] {
        assert_eq!(
            rows_of(&format!("/world/robot/{pose}/trail/0")),
            60,
            "{rows:?}"
        );
        assert!(
            rows_of(&format!("/world/robot/{pose}/trail/1")) >= 1,
            "{rows:?}"
        );
    }
}

#[test]
fn a_saved_recording_lays_out_a_top_down_map_beside_the_lanes_plots_and_log() {
    // Each view is an entity `/view/<id>` of the blueprint, its contents at
    // `/view/<id>/ViewContents`.
    let views: BTreeSet<String> = of_kind(StoreKind::Blueprint)
        .map(|chunk| chunk.entity_path().to_string())
        .filter(|path| path.starts_with("/view/") && path.matches('/').count() == 2)
        .collect();
    let described: Vec<(String, String, Vec<String>)> = views
        .iter()
        .map(|view| {
            let one = |component| blueprint_strings(view, component).concat();
            let contents = blueprint_strings(&format!("{view}/ViewContents"), "ViewContents:query");
            (
                one("ViewBlueprint:class_identifier"),
                one("ViewBlueprint:space_origin"),
                contents,
            )
        })
        .collect();
    let has = |class: &str, origin: &str, content: &str| {
        described.iter().any(|(of, at, contents)| {
            of == class && at == origin && contents.iter().any(|query| query.contains(content))
        })
    };
    assert!(
        has("2D", "/world", "$origin"),
        "a top-down map: {described:?}"
    );
    assert!(
        !described.iter().any(|(class, ..)| class == "3D"),
        "{described:?}"
    );
    assert!(has("2D", "/camera", "$origin"), "{described:?}");
    for lanes in ["/planner/mode", "/planner/periods", "/robot/streams"] {
        assert!(has("StateTimeline", "/", lanes), "{lanes}: {described:?}");
    }
    assert!(has("TimeSeries", "/", "/plots/pose_error"), "{described:?}");
    assert!(
        has("TimeSeries", "/plots/schema_lateness", "$origin"),
        "{described:?}"
    );
    assert!(has("TextLog", "/planner", "$origin"), "{described:?}");
    assert_eq!(
        blueprint_strings("/time_panel", "TimePanelBlueprint:timeline"),
        ["sim_time"],
        "the run's timeline is the one selected"
    );
}
