//! Arbitrary text as a people-and-doors file (`mage sim --people PATH`, or a world's
//! `STEM.people.yaml`): parsing and checking it gives the actors or a one-line error,
//! never a panic; actors that load can be placed at any time and walked past a robot,
//! and every ray and distance against them is finite or absent.
#![no_main]

use libfuzzer_sys::fuzz_target;
use mage_sim::{Actors, Crowd};
use std::path::Path;
use std::sync::Arc;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let actors = match Actors::from_yaml_str(text, Path::new("fuzz.people.yaml")) {
        Ok(actors) => Arc::new(actors),
        Err(error) => {
            assert!(!error.to_string().contains('\n'), "{error}");
            return;
        }
    };
    let mut crowd = Crowd::new(Arc::clone(&actors));
    for step in 0..8u32 {
        let time_s = f64::from(step) * 0.5;
        crowd.advance(time_s, 0.5, (1.0, 1.0), 0.2);
        for obstacles in [crowd.obstacles(time_s), actors.at(time_s * 1e6)] {
            if let Some((distance_m, cosine)) = obstacles.cast(0.0, 0.0, 1.0, 0.0, 10.0) {
                assert!(distance_m.is_finite() && (0.0..=1.0).contains(&cosine));
            }
            let _ = obstacles.clearance(1.0, 1.0);
            let _ = obstacles.away(1.0, 1.0);
        }
    }
});
