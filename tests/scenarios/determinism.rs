//! The same seed gives the same run, bit for bit; another seed gives another run.

use crate::support::run;

#[test]
fn the_same_seed_gives_the_same_run() {
    let first = run("hicks", 2, 42);
    let second = run("hicks", 2, 42);
    assert_eq!(
        first.summary.without_wall_time(),
        second.summary.without_wall_time()
    );
    assert_eq!(first.trajectory.len(), second.trajectory.len());
    for (a, b) in first.trajectory.iter().zip(&second.trajectory) {
        // Bit for bit: compare the floats' bits, not within a tolerance.
        for (x, y) in [
            (a.truth.unwrap().x_m, b.truth.unwrap().x_m),
            (a.truth.unwrap().y_m, b.truth.unwrap().y_m),
            (a.truth.unwrap().theta_rad, b.truth.unwrap().theta_rad),
            (a.estimate.x_m, b.estimate.x_m),
            (a.estimate.y_m, b.estimate.y_m),
            (a.estimate.theta_rad, b.estimate.theta_rad),
        ] {
            assert_eq!(x.to_bits(), y.to_bits(), "at {} s", a.sim_seconds);
        }
    }
    assert!(
        first.summary.distance_m.unwrap() > 1.0,
        "the robot moved: {:?}",
        first.summary
    );
}

#[test]
fn another_seed_gives_another_run() {
    let first = run("hicks", 1, 1);
    let second = run("hicks", 1, 2);
    assert_ne!(
        first.summary.without_wall_time(),
        second.summary.without_wall_time()
    );
}
