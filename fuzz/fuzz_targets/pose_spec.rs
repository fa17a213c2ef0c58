//! Arbitrary text as `--start X,Y,THETA` (and, sharing the input, `--minutes M` and
//! `--kidnap-at T:X,Y,THETA`): parsing gives a value or an error message, never a panic; a
//! pose that parses is finite and prints back to the same pose, a duration that parses
//! lies in [0, MAX_MINUTES], and a kidnap's moment within a year.
#![no_main]

use libfuzzer_sys::fuzz_target;
use mage_app::args::{MAX_MINUTES, parse_kidnap, parse_minutes, parse_pose};

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(pose) = parse_pose(text) {
        assert!(pose.x_m.is_finite() && pose.y_m.is_finite() && pose.theta_rad.is_finite());
        let written = format!("{},{},{}", pose.x_m, pose.y_m, pose.theta_rad);
        assert_eq!(parse_pose(&written), Ok(pose), "`{written}` from `{text}`");
    }
    if let Ok(kidnap) = parse_kidnap(text) {
        let pose = kidnap.pose;
        assert!(pose.x_m.is_finite() && pose.y_m.is_finite() && pose.theta_rad.is_finite());
        assert!(kidnap.at.as_secs_f64() <= MAX_MINUTES * 60.0, "`{text}`");
    }
    if let Ok(minutes) = parse_minutes(text) {
        assert!(
            (0.0..=MAX_MINUTES).contains(&minutes),
            "{minutes} from `{text}`"
        );
    }
});
