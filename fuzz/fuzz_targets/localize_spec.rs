//! Arbitrary text as `--localize`: parsing gives a mode or a typed error, never a panic;
//! every gain of a mode that parses lies in [0, 1], and the mode prints back to a spelling
//! that parses to the same mode.
#![no_main]

use libfuzzer_sys::fuzz_target;
use mage_landmark::LocalizeMode;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(mode) = LocalizeMode::parse(text) else {
        return;
    };
    match mode {
        LocalizeMode::Constant { position, heading } => {
            assert!((0.0..=1.0).contains(&position) && (0.0..=1.0).contains(&heading));
        }
        LocalizeMode::Distance { near, far } => {
            assert!((0.0..=1.0).contains(&near) && (0.0..=1.0).contains(&far));
        }
        _ => {}
    }
    let written = mode.to_string();
    assert_eq!(
        LocalizeMode::parse(&written),
        Ok(mode),
        "`{written}` from `{text}`"
    );
    // The bin's wrapper agrees with the crate's parser.
    assert!(mage_app::args::parse_localize(text).is_ok());
});
