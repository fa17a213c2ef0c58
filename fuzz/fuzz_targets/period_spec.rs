//! Arbitrary text as `--periods name=ms,...` over the paper's period table: applying it
//! changes the table or gives a typed error, never a panic; a bad spec changes nothing
//! (all or none), a good one changes only names the table had, and the table written back
//! out as overrides applies to the same table.
#![no_main]

use libfuzzer_sys::fuzz_target;
use mage_schema::PeriodTable;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let before = PeriodTable::paper_default();
    let mut table = before.clone();
    if table.apply_overrides(text).is_err() {
        assert_eq!(table, before, "a rejected spec must change nothing");
        return;
    }
    assert!(table.names().eq(before.names()), "names must stay the same");
    let written: Vec<String> = table
        .iter()
        .map(|(name, period_ms)| format!("{name}={period_ms}"))
        .collect();
    let mut again = PeriodTable::paper_default();
    again
        .apply_overrides(&written.join(","))
        .expect("the table's own spec applies");
    assert_eq!(again, table);
});
