//! Arbitrary text as a simulator file (`mage sim --sim-config PATH`): parsing and checking
//! it gives a file or a typed, one-line error, never a panic; a file that loads starts a
//! simulated base that steps without a panic, and parsing the same text again gives the
//! same file.
#![no_main]

use libfuzzer_sys::fuzz_target;
use mage_robot::{MotionCommand, Pose2D};
use mage_sim::{CameraConfig, SimConfig, SimFile, Simulation, World};
use std::sync::{Arc, OnceLock};
use std::time::Duration;

fn world() -> Arc<World> {
    static WORLD: OnceLock<Arc<World>> = OnceLock::new();
    Arc::clone(WORLD.get_or_init(|| World::builtin_shared("hicks").expect("built in")))
}

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let file = match SimFile::from_toml_str(text, "fuzz.toml") {
        Ok(file) => file,
        Err(error) => {
            assert!(!error.to_string().contains('\n'), "{error}");
            return;
        }
    };
    assert_eq!(SimFile::from_toml_str(text, "fuzz.toml").as_ref(), Ok(&file));
    assert!(file.camera_for(&CameraConfig::default()).validate().is_ok());
    let world = world();
    let mut config = SimConfig::new(1, world.default_start());
    file.apply_to_base(&mut config);
    let mut simulation = Simulation::new(world, config.clone()).expect("a checked file runs");
    let forward = MotionCommand {
        translate_m_per_s: 0.3,
        rotate_rad_per_s: 0.2,
        issued_at: Duration::ZERO,
    };
    let period = config.tick_period();
    assert!(period >= Duration::from_millis(1), "a checked file ticks at most every millisecond");
    for tick in 0..16u32 {
        let now = period * tick;
        simulation.step(
            Some(&MotionCommand {
                issued_at: now,
                ..forward
            }),
            now,
        );
    }
    let pose: Pose2D = simulation.ground_truth().pose;
    assert!(pose.x_m.is_finite() && pose.y_m.is_finite());
});
