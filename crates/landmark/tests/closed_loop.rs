//! The whole landmark loop under paused time (see `hallway`): rings dropped and used, and
//! the same seed giving the same run. The final error of every mode is a report, not a
//! test: `cargo run --release -p mage-landmark --example hallway_errors`.
mod hallway;

use hallway::drive_the_hallway;
use mage_landmark::LocalizeMode;

#[tokio::test(flavor = "current_thread", start_paused = true)]
async fn rings_are_dropped_about_three_metres_apart_seen_again_and_used() {
    let outcome = drive_the_hallway(LocalizeMode::PAPER_DEFAULT, 3, 150).await;
    let stats = &outcome.stats;
    // 8 m of hallway: a ring at the start and every 3 m or so.
    assert!(stats.dropped >= 3, "{} dropped", stats.dropped);
    assert_eq!(outcome.rings.len() as u64, stats.dropped);
    for pair in outcome.rings.windows(2) {
        let spacing = (pair[1].x_m - pair[0].x_m).hypot(pair[1].y_m - pair[0].y_m);
        assert!(spacing > 2.5 && spacing < 4.5, "rings {spacing:.2} m apart");
    }
    // On the way back, each ring is seen again and corrects the estimate.
    assert!(stats.sightings > 20, "{} sightings", stats.sightings);
    assert!(stats.corrections >= 3, "{} corrections", stats.corrections);
    assert!(stats.accepted > stats.rejected, "{stats:?}");
    assert!(
        stats.mean_correction_m() < 0.3,
        "{}",
        stats.mean_correction_m()
    );
    assert!(
        outcome.final_error_m < 0.5,
        "{} m off",
        outcome.final_error_m
    );
}

#[tokio::test(flavor = "current_thread", start_paused = true)]
async fn the_same_seed_gives_the_same_run() {
    let first = drive_the_hallway(LocalizeMode::Ekf, 5, 60).await;
    let second = drive_the_hallway(LocalizeMode::Ekf, 5, 60).await;
    assert_eq!(first.stats, second.stats);
    assert_eq!(first.rings, second.rings);
}
