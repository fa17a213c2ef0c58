//! The robot picked up and set down elsewhere (`--kidnap-at`), and the landmark schema's
//! consistency monitor, which says when the rings the robot expects to see are gone.

use crate::support::{options, run_with};
use mage_robot::Pose2D;
use mage_sim::Kidnap;
use std::time::Duration;

/// Five minutes of the paper's wander in `hicks`, then a three-minute survey (the head
/// sweeping for rings, the robot still), kidnapped to the middle of the hallway just as
/// the survey begins, if `kidnap`.
fn explore_then_survey(seed: u64, kidnap: bool) -> mage_app::SimRunResult {
    let mut run = options("hicks", 8 * 60, seed);
    run.mission = "explore:5m,survey:3m".to_owned();
    if kidnap {
        run.kidnaps = vec![Kidnap {
            at: Duration::from_secs(301),
            pose: Pose2D::new(8.0, 4.45, 0.0),
        }];
    }
    run_with(&run)
}

/// The kidnap moves the true robot and not its estimate, so the error jumps; the robot
/// that was not kidnapped is never called lost, and the monitor notices at least one of
/// the kidnapped (measured 2026-12-25: seeds 1–5 kidnapped, one lost episode, in seed 2,
/// 13 s after the kidnap; over three kidnap places and the same seeds, 3 of 15 — the
/// rings the robot expects are rarely in the inner view when the head dwells still).
#[test]
fn a_kidnap_moves_the_robot_unseen_and_a_robot_left_alone_is_never_lost() {
    let mut noticed = 0;
    for seed in 1..=5 {
        let left_alone = explore_then_survey(seed, false).summary;
        let kidnapped = explore_then_survey(seed, true).summary;
        let error = |summary: &mage_app::Summary| {
            summary
                .pose_error_m
                .expect("the truth is known")
                .final_value
        };
        assert!(
            error(&kidnapped) > error(&left_alone) + 2.0,
            "seed {seed}: {} vs {}",
            error(&kidnapped),
            error(&left_alone)
        );
        let lost = |summary: &mage_app::Summary| summary.landmarks.expect("lm ran").lost_episodes;
        assert_eq!(lost(&left_alone), 0, "seed {seed} left alone");
        if lost(&kidnapped) > 0 {
            let first = kidnapped.landmarks.and_then(|l| l.first_lost_s).unwrap();
            assert!(
                first > 301.0,
                "seed {seed}: lost at {first} s, before the kidnap"
            );
            noticed += 1;
        }
    }
    assert!(noticed >= 1, "no kidnap of five noticed");
}
