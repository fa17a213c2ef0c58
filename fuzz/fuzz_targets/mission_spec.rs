//! Arbitrary text as a `--mission`: parsing gives a mission or a typed error, never a
//! panic; a mission that parses has finite goals, only its last phase runs until the run
//! ends, and its phases written back out parse to the same mission.
#![no_main]

use libfuzzer_sys::fuzz_target;
use mage_planner::{Mission, Mode, PhaseEnd};
use std::fmt::Write as _;
use std::time::Duration;

/// A duration in seconds, written exactly (whole seconds and nine decimals).
fn seconds(duration: Duration) -> String {
    format!("{}.{:09}s", duration.as_secs(), duration.subsec_nanos())
}

/// Equal to within the rounding of a duration read through an f64 number of seconds.
fn close(a: Duration, b: Duration) -> bool {
    let (a, b) = (a.as_secs_f64(), b.as_secs_f64());
    (a - b).abs() <= 1e-9 + a.abs().max(b.abs()) * 4.0 * f64::EPSILON
}

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(mission) = Mission::parse(text) else {
        return;
    };
    assert!(!mission.phases.is_empty());
    let last = mission.phases.len() - 1;
    let mut written = String::new();
    for (index, phase) in mission.phases.iter().enumerate() {
        if let Mode::Goto(point) = phase.mode {
            assert!(point.x_m.is_finite() && point.y_m.is_finite());
        }
        if phase.end == PhaseEnd::RunEnd {
            assert_eq!(index, last, "only the last phase may run to the run's end");
        }
        if index > 0 {
            written.push(',');
        }
        let _ = write!(written, "{}", phase.mode);
        match phase.end {
            PhaseEnd::After(length)
            | PhaseEnd::Arrival {
                timeout: Some(length),
            } => {
                let _ = write!(written, ":{}", seconds(length));
            }
            PhaseEnd::Arrival { timeout: None } | PhaseEnd::RunEnd => {}
            PhaseEnd::UntilResumed => panic!("a mission's phase waits for an operator: `{text}`"),
        }
    }
    let again = Mission::parse(&written)
        .unwrap_or_else(|error| panic!("`{written}` (from `{text}`) does not parse: {error}"));
    assert_eq!(again.phases.len(), mission.phases.len(), "`{written}`");
    for (a, b) in mission.phases.iter().zip(&again.phases) {
        assert_eq!(a.mode, b.mode, "`{written}`");
        match (a.end, b.end) {
            (PhaseEnd::After(x), PhaseEnd::After(y))
            | (PhaseEnd::Arrival { timeout: Some(x) }, PhaseEnd::Arrival { timeout: Some(y) }) => {
                assert!(close(x, y), "`{written}`: {x:?} vs {y:?}");
            }
            (x, y) => assert_eq!(x, y, "`{written}`"),
        }
    }
});
