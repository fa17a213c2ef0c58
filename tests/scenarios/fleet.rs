//! Many robots in one world (`--robots N`): each with its own drivers and three layers on
//! the one runtime, seeing the others with every sensor. No body passes through another,
//! and a fleet's run is as repeatable as one robot's.

use crate::support::{options, run_with};

fn fleet(robots: usize, seconds: u64, seed: u64) -> mage_app::SimRunResult {
    let mut run = options("hicks", seconds, seed);
    run.robots = robots;
    run_with(&run)
}

fn assert_no_robot_passed_through_another(result: &mage_app::SimRunResult, robots: usize) {
    let summaries = &result.summary.robots;
    assert_eq!(summaries.len(), robots, "one summary a robot");
    assert_eq!(result.others.len(), robots - 1);
    for (index, summary) in summaries.iter().enumerate() {
        let closest = summary
            .closest_actor_m
            .expect("the others were there to be measured");
        assert!(
            closest > 0.0,
            "robot {index} overlapped another: {closest} m"
        );
        assert_eq!(summary.contacts, Some(0), "robot {index} touched something");
        assert!(
            summary.distance_m.unwrap_or(0.0) > 10.0,
            "robot {index} moved: {summary:?}"
        );
    }
}

#[test]
fn two_robots_in_hicks_avoid_each_other_and_repeat_bit_for_bit() {
    let first = fleet(2, 10 * 60, 1);
    assert_no_robot_passed_through_another(&first, 2);
    // They met: each came within a metre of the other at some moment.
    let closest = first.summary.robots[0].closest_actor_m.unwrap();
    assert!(closest < 1.0, "the two never met: {closest} m");
    let again = fleet(2, 10 * 60, 1);
    assert_eq!(first.trajectory, again.trajectory);
    assert_eq!(first.others[0].trajectory, again.others[0].trajectory);
    // Robot 1 has a seed of its own: its run is not robot 0's.
    assert_ne!(first.trajectory, first.others[0].trajectory);
}

#[test]
fn ten_robots_in_hicks_avoid_each_other() {
    let result = fleet(10, 5 * 60, 2);
    assert_no_robot_passed_through_another(&result, 10);
    let starts: Vec<[f64; 3]> = result
        .summary
        .robots
        .iter()
        .map(|summary| summary.start)
        .collect();
    for (index, a) in starts.iter().enumerate() {
        for b in &starts[index + 1..] {
            assert!(
                (a[0] - b[0]).hypot(a[1] - b[1]) >= 1.0,
                "placed a metre apart: {starts:?}"
            );
        }
    }
}
