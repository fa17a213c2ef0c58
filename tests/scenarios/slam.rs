//! `--localize slam` where the paper's method breaks: the built-in `loop`, a corridor
//! loop of 64 m, twenty simulated minutes, against odometry alone and the paper's gain in
//! the same test.

use crate::support::{options, run_with};
use mage_app::Localize;

/// Measured 2026-12-25 (rms pose error over the run, seeds 3–6): odometry alone 5.42,
/// 5.08, 2.43, 3.89 m; `const:0.3,0.1` 6.21, 7.01, 2.37, 7.85 m (worse than odometry
/// alone in three seeds: rings laid while drifting pull the estimate toward their error);
/// `slam` 1.35, 2.39, 0.50, 0.52 m (1.32, 3.12, 0.51, 0.52 m with only the largest blob
/// of a frame as its sighting).
#[test]
fn round_a_corridor_loop_slam_beats_odometry_alone_and_the_papers_gain() {
    let rms = |localize: &str, seed: u64| -> f64 {
        let mut run = options("loop", 20 * 60, seed);
        run.localize = Localize::parse(localize).expect("a known mode");
        let summary = run_with(&run).summary;
        if localize == "slam" {
            let landmarks = summary.landmarks.expect("lm ran");
            assert!(landmarks.corrections > 50, "seed {seed}: {landmarks:?}");
        }
        summary.pose_error_m.expect("the truth is known").rms
    };
    let seeds = [3_u64, 4, 5, 6];
    let mean = |values: &[f64]| values.iter().sum::<f64>() / values.len() as f64;
    let off: Vec<f64> = seeds.iter().map(|seed| rms("off", *seed)).collect();
    let paper: Vec<f64> = seeds
        .iter()
        .map(|seed| rms("const:0.3,0.1", *seed))
        .collect();
    let slam: Vec<f64> = seeds.iter().map(|seed| rms("slam", *seed)).collect();
    for (index, seed) in seeds.iter().enumerate() {
        assert!(
            slam[index] < off[index] && slam[index] < paper[index],
            "seed {seed}: slam {} against off {} and const {}",
            slam[index],
            off[index],
            paper[index]
        );
    }
    assert!(
        mean(&slam) < 0.5 * mean(&off) && mean(&slam) < 0.5 * mean(&paper),
        "slam {slam:?}, off {off:?}, const {paper:?}"
    );
}
