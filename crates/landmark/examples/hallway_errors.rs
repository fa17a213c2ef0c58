//! Prints the final pose error of every `--localize` mode after ten minutes of passes
//! along the Hicks hallway, for three seeds: a report to compare the gains by, not a test
//! (`cargo run --release -p mage-landmark --example hallway_errors`).
//!
//! The loop is the `closed_loop` tests' (`tests/hallway`), under paused time.

#[path = "../tests/hallway/mod.rs"]
mod hallway;

use mage_landmark::LocalizeMode;

const MODES: [&str; 8] = [
    "off",
    "jump",
    "const:0.3,0.1",
    "const:0.5,0.5",
    "distance:0.4..0.1",
    "peraxis",
    "growing",
    "ekf",
];

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .start_paused(true)
        .build()?;
    runtime.block_on(async {
        for text in MODES {
            let mode = LocalizeMode::parse(text)?;
            let mut errors = Vec::new();
            for seed in 1..=3 {
                let outcome = hallway::drive_the_hallway(mode, seed, 600).await;
                errors.push(format!(
                    "{:.3} m ({} rings, {} corrections, {} rejected)",
                    outcome.final_error_m,
                    outcome.rings.len(),
                    outcome.stats.corrections,
                    outcome.stats.rejected
                ));
            }
            println!("{text}: {}", errors.join(", "));
        }
        Ok(())
    })
}
