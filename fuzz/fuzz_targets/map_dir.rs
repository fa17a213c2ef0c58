//! Arbitrary files as a `--map-in` directory's `topo.json` and `rings.json`, and arbitrary
//! text as a mission naming places on it: loading gives a map or a typed error, never a
//! panic; a graph that loads writes back out to one with the same nodes, edges and places;
//! resolving places gives a mission or a typed error.
#![no_main]

use libfuzzer_sys::fuzz_target;
use mage_app::prior::{PriorMap, RingsFile, resolve_places};
use mage_grid::{EvidenceGrid, GridConfig};
use mage_robot::Pose2D;
use mage_topo::TopoMap;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    // Three files in one input, split on the first two NUL characters.
    let mut parts = text.splitn(3, '\0');
    let topo_text = parts.next().unwrap_or_default();
    let rings_text = parts.next().unwrap_or_default();
    let mission = parts.next().unwrap_or_default();
    let _ = serde_json::from_str::<RingsFile>(rings_text);
    let topo = TopoMap::from_json(topo_text).ok();
    if let Some(topo) = &topo {
        let json = topo.to_json().expect("a loaded graph writes out");
        let again = TopoMap::from_json(&json).expect("what was written loads");
        assert_eq!(again.node_count(), topo.node_count());
        assert_eq!(again.edge_count(), topo.edge_count());
        assert!(again.places().eq(topo.places()));
    }
    if !mission.contains("goto:place:") {
        // Nothing to resolve: the mission passes through unchanged.
        assert_eq!(resolve_places(mission, None).ok().as_deref(), Some(mission));
        return;
    }
    // A grid is only carried along; building its beam tables is the slow part.
    let Ok(grid) = EvidenceGrid::new(&GridConfig::default(), &Pose2D::identity()) else {
        return;
    };
    let prior = PriorMap {
        dir: "fuzz".into(),
        grid,
        topo,
        rings: Vec::new(),
    };
    if let Ok(resolved) = resolve_places(mission, Some(&prior)) {
        assert!(!resolved.contains("goto:place:"), "`{resolved}` from `{mission}`");
    }
});
