//! Arbitrary lines for the control socket (`mage ctl`, the console's command line) and
//! arbitrary `mage emulate --joystick` scripts: each gives a request or a one-line
//! refusal, never a panic; a goal that parses is finite; a script's moves come in time
//! order.
#![no_main]

use libfuzzer_sys::fuzz_target;
use mage_app::control::{Request, parse};
use mage_app::emulate::JoystickScript;
use mage_planner::{Command, Mode};

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    // `parse` takes one line: the control socket splits what it reads at '\n' and `mage
    // ctl` sends its words with their newlines made spaces, so a line never holds one.
    for line in text.split('\n') {
        match parse(line, None) {
            Ok(Request::Planner(Command::Interrupt(Mode::Goto(point)))) => {
                assert!(point.x_m.is_finite() && point.y_m.is_finite());
            }
            Ok(_) => {}
            Err(error) => assert!(!error.contains('\n'), "one line: {error}"),
        }
    }
    if let Ok(script) = text.parse::<JoystickScript>() {
        assert!(script.moves.windows(2).all(|pair| pair[0].0 <= pair[1].0));
    }
});
