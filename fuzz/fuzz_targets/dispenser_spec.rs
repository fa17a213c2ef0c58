//! Arbitrary text as `--dispenser` and as a digital output `dio:ADDR[:BIT]`: parsing gives
//! a choice or a typed error, never a panic; an output that parses names bit 0–7 (a
//! non-empty mask) and prints back to a spelling that parses to the same output.
#![no_main]

use libfuzzer_sys::fuzz_target;
use mage_app::dispenser::DispenserChoice;
use mage_rflex::DioOutput;

fn check(output: DioOutput) {
    assert!(output.bit < DioOutput::BITS);
    assert_eq!(output.mask().count_ones(), 1);
    let written = output.to_string();
    assert_eq!(DioOutput::parse(&written), Ok(output), "`{written}`");
    assert_eq!(
        DispenserChoice::parse(&written),
        Ok(DispenserChoice::Dio(output)),
        "`{written}`"
    );
}

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(output) = DioOutput::parse(text) {
        check(output);
    }
    match DispenserChoice::parse(text) {
        Ok(DispenserChoice::Dio(output)) => check(output),
        Ok(choice) => {
            let name = text.trim().to_ascii_lowercase();
            let expected = match name.as_str() {
                "sim" => DispenserChoice::Sim,
                "prompt" => DispenserChoice::Prompt,
                "none" => DispenserChoice::None,
                _ => panic!("`{text}` parsed to {choice:?}"),
            };
            assert_eq!(choice, expected);
        }
        Err(_) => {}
    }
});
