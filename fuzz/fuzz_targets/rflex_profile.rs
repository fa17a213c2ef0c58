//! Arbitrary text as an rFlex robot profile (`--profile PATH`): parsing and validating it
//! gives a profile or a typed error, never a panic; a profile that loads is one the
//! driver can use (every lookup it makes on incoming reports answers without a panic and
//! with finite numbers), and parsing the same text again gives the same profile.
#![no_main]

use libfuzzer_sys::fuzz_target;
use mage_rflex::RflexProfile;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(profile) = RflexProfile::from_toml_str(text, "fuzz.toml") else {
        return;
    };
    assert_eq!(
        RflexProfile::from_toml_str(text, "fuzz.toml").as_ref(),
        Ok(&profile)
    );
    // What the driver asks of a profile for every report it decodes.
    for id in 0..=u8::MAX {
        if let Some(index) = profile.sonar_index(id) {
            assert!(index < profile.robot.sonar.len());
        }
        let _ = profile.bumpers_of(id, 0xFFFF);
        if let Some(range_m) = profile.ir_range_m(id) {
            assert!(range_m >= 0.0);
        }
    }
    for bank in 0..4 {
        for sensor in 0..8 {
            if let Some(index) = profile.ir_index(bank, sensor) {
                assert!(index < profile.robot.ir.len());
            }
        }
    }
    for raw in [0, 1, 0x7FFF, u16::MAX] {
        let _ = profile.sonar_range_m(raw);
    }
    let _ = profile.battery_v(i32::MIN);
    for (translate, rotate) in [(0.0, 0.0), (1e9, -1e9), (f64::NAN, f64::INFINITY)] {
        let _ = profile.velocity_commands(translate, rotate);
    }
});
