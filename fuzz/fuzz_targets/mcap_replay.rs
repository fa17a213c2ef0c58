//! Arbitrary bytes as a recording for `mage replay`: whatever the file holds (not MCAP,
//! cut short, garbled chunks, messages that are not what their channel says), reading it
//! either gives a recording or a typed error, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use mage_app::replay::Recording;

fuzz_target!(|data: &[u8]| {
    if let Ok(recording) = Recording::decode(std::path::Path::new("fuzz.mcap"), data) {
        // A recording has at least its settings, a sonar reading and an odometry reading.
        assert!(recording.message_count >= 3);
        let _ = recording.localize();
    }
});
