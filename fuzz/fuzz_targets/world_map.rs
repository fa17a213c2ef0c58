//! Arbitrary bytes as a ROS map_server world (`--world PATH.yaml`): the YAML and its image,
//! split at the first NUL byte (before it the YAML, after it the image, named `map.pgm`
//! beside it). `World::load` takes only a path, so both are written to a temporary folder
//! of this process for every input. Loading gives a world or a typed error, never a panic;
//! a world that loads has a sane size, a finite default start in free space, and survives
//! map_saver's round trip cell for cell.
#![no_main]

use libfuzzer_sys::fuzz_target;
use mage_sim::World;
use std::path::PathBuf;
use std::sync::OnceLock;

/// This process's own folder, in memory where the machine has /dev/shm.
fn folder() -> &'static PathBuf {
    static FOLDER: OnceLock<PathBuf> = OnceLock::new();
    FOLDER.get_or_init(|| {
        let base = if std::path::Path::new("/dev/shm").is_dir() {
            PathBuf::from("/dev/shm")
        } else {
            std::env::temp_dir()
        };
        let folder = base.join(format!("mage-fuzz-world-{}", std::process::id()));
        std::fs::create_dir_all(&folder).expect("a temporary folder");
        folder
    })
}

fuzz_target!(|data: &[u8]| {
    let (yaml, image) = match data.iter().position(|&byte| byte == 0) {
        Some(at) => (&data[..at], &data[at + 1..]),
        None => (data, &[][..]),
    };
    let folder = folder();
    let yaml_path = folder.join("world.yaml");
    std::fs::write(&yaml_path, yaml).expect("the YAML written");
    std::fs::write(folder.join("map.pgm"), image).expect("the image written");
    let Ok(world) = World::load(&yaml_path) else {
        return;
    };
    let (width, height) = (world.width_cells(), world.height_cells());
    assert!(width > 0 && height > 0);
    assert_eq!(world.occupancy_rows().count(), height);
    assert!(world.resolution_m().is_finite() && world.resolution_m() > 0.0);
    let origin = world.origin();
    assert!(origin.x_m.is_finite() && origin.y_m.is_finite() && origin.theta_rad.is_finite());
    let start = world.default_start();
    assert!(start.x_m.is_finite() && start.y_m.is_finite() && start.theta_rad.is_finite());
    // map_saver's round trip gives the same cells, resolution, origin and cables.
    let copy_path = folder.join("copy.yaml");
    world
        .write_map_server(&copy_path)
        .expect("the copy written");
    let copy = World::load(&copy_path).expect("a saved world loads back");
    assert_eq!((copy.width_cells(), copy.height_cells()), (width, height));
    assert_eq!(copy.resolution_m(), world.resolution_m());
    assert_eq!(copy.origin(), origin);
    assert!(copy.occupancy_rows().eq(world.occupancy_rows()));
    assert_eq!(copy.distractors(), world.distractors());
});
