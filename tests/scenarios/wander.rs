//! Wandering with the reactive layer alone under the paper's wander bias: no contacts in
//! the hallways of `hicks`, never stuck for good in the cluttered `lab`, and odometry that
//! drifts as the paper's did.

use crate::support::{options, path_length_between, run, run_with};
use mage_app::Localize;
use mage_robot::normalize_angle;

#[test]
fn thirty_minutes_in_hicks_without_touching_a_wall() {
    let result = run("hicks", 30, 1);
    let summary = &result.summary;
    assert_eq!(summary.contacts.unwrap(), 0, "{summary:?}");
    assert!(
        summary.distance_m.unwrap() > 30.0,
        "keeps moving, tens of metres: {summary:?}"
    );
    // Still moving in the last five minutes.
    assert!(path_length_between(&result, 1500.0, 1800.0) > 5.0);
}

#[test]
fn twenty_minutes_in_the_lab_without_getting_stuck_for_good() {
    let result = run("lab", 20, 3);
    // Stuck for good would mean no progress from some moment to the end: every
    // five-minute stretch, including the last, must see the robot travel.
    for start_minute in [0.0, 5.0, 10.0, 15.0] {
        let travelled =
            path_length_between(&result, start_minute * 60.0, start_minute * 60.0 + 300.0);
        assert!(
            travelled > 2.0,
            "minutes {start_minute}..+5: {travelled:.2} m"
        );
    }
}

#[test]
fn odometry_drift_lies_in_the_papers_range() {
    let seeds = [1_u64, 2, 3, 4, 5, 6];
    let mut finals = Vec::new();
    let mut signed_heading_drift = Vec::new();
    for seed in seeds {
        // Odometry alone: the drift itself is measured, with no landmark correcting it.
        let mut odometry_only = options("hicks", 5 * 60, seed);
        odometry_only.localize = Localize::Off;
        let result = run_with(&odometry_only);
        let last = result.trajectory.last().expect("samples");
        finals.push(result.summary.pose_error_m.unwrap().final_value);
        signed_heading_drift.push(normalize_angle(
            last.estimate.theta_rad - last.truth.unwrap().theta_rad,
        ));
    }
    let mean = finals.iter().sum::<f64>() / finals.len() as f64;
    assert!(
        (0.3..=2.0).contains(&mean),
        "mean final position error {mean:.2} m: {finals:?}"
    );
    for error in &finals {
        assert!(
            (0.1..=4.0).contains(error),
            "each seed roughly in range: {finals:?}"
        );
    }
    // A faint counter-clockwise drift: the odometry's heading creeps positive.
    let mean_heading = signed_heading_drift.iter().sum::<f64>() / signed_heading_drift.len() as f64;
    assert!(mean_heading > 0.0, "{signed_heading_drift:?}");
}
