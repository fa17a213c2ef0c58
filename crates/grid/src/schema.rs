//! The mapping schema of the middle layer (paper 3.6.1): at its period (300 ms in the
//! paper's table) it enters the range readings that arrived since its last run, and the
//! robot's footprint, into the [`EvidenceGrid`] kept in the blackboard's products.

use crate::error::GridError;
use crate::grid::{EvidenceGrid, GridConfig};
use mage_robot::{Pose2D, RobotProfile, RobotState, Stamp};
use mage_schema::{Schema, SchemaContext, names};

/// What the map schema has done so far, kept next to the grid in the blackboard's
/// products (`products.get::<MapStats>()`), so that it outlives the scheduler's boxed
/// schema and shows in a run's report.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct MapStats {
    pub runs: u64,
    /// Runs that entered nothing because odometry had not reported yet.
    pub runs_without_pose: u64,
    /// Sonar and infrared readings entered (a sonar/infrared pair entered as one counts
    /// once), no-echo clearings included.
    pub readings_entered: u64,
    /// Fresh readings the mapping rules refused (out of the accepted ranges, or no echo).
    pub readings_discarded: u64,
    /// Cell updates, footprint included.
    pub cells_updated: u64,
    /// Runs the grid refused (a non-finite pose estimate).
    pub errors: u64,
}

/// Enters the state vector's range readings into the evidence grid at the middle layer's
/// pose estimate.
///
/// The grid is created centred on the start pose (the blackboard's `map_from_odom` when
/// the schema first starts or runs) and stored in [`mage_schema::Products`]; it is kept
/// across a stop and a restart, since the map is the robot's memory, not the schema's.
#[derive(Debug, Clone)]
pub struct MapSchema {
    profile: RobotProfile,
    config: GridConfig,
    /// The newest reading stamp the grid has seen. Readings are compared against what
    /// the grid saw rather than against the clock of the last run: a driver that stamps a
    /// reading at the very instant the schema runs, but publishes it just after, would
    /// otherwise have the reading skipped.
    newest_entered: Option<Stamp>,
}

impl MapSchema {
    /// A map schema for a robot of this profile, building grids of this configuration.
    ///
    /// # Errors
    /// A configuration that cannot describe a grid (checked now, so that the schema never
    /// fails at run time for it).
    pub fn new(profile: RobotProfile, config: GridConfig) -> Result<Self, GridError> {
        EvidenceGrid::new(&config, &mage_robot::Pose2D::identity())?;
        Ok(Self {
            profile,
            config,
            newest_entered: None,
        })
    }

    #[must_use]
    pub fn profile(&self) -> &RobotProfile {
        &self.profile
    }

    #[must_use]
    pub fn config(&self) -> &GridConfig {
        &self.config
    }

    /// Puts a grid centred on the start pose into the products unless one is there.
    /// False if there is none afterwards (a non-finite start pose).
    fn ensure_grid(&self, context: &mut SchemaContext<'_>) -> bool {
        if context.blackboard.products.get::<EvidenceGrid>().is_some() {
            return true;
        }
        match EvidenceGrid::new(&self.config, &context.blackboard.map_from_odom) {
            Ok(grid) => {
                context.blackboard.products.insert(grid);
                true
            }
            Err(error) => {
                tracing::error!(%error, start = ?context.blackboard.map_from_odom,
                    "map schema: no evidence grid can be centred on the start pose");
                false
            }
        }
    }
}

/// The robot's pose at `stamp`, from its pose `now_in_map` at the odometry's stamp, run
/// back (or, for a reading newer than the odometry, on) along the odometry's measured
/// velocity, taken as constant over the gap, which is at most the schema's period.
fn pose_when(now_in_map: &Pose2D, state: &RobotState, stamp: Stamp) -> Pose2D {
    let Some(odometry) = state.odometry else {
        return *now_in_map;
    };
    let seconds = odometry.stamp.as_secs_f64() - stamp.as_secs_f64();
    let turn_rad = odometry.velocity.rotate_rad_per_s * seconds;
    let travel_m = odometry.velocity.translate_m_per_s * seconds;
    // Undo the arc: back along the chord at the mid heading, then turn back.
    let mid_rad = -turn_rad / 2.0;
    let undo = Pose2D::new(
        -travel_m * mid_rad.cos(),
        -travel_m * mid_rad.sin(),
        -turn_rad,
    );
    now_in_map.compose(&undo)
}

/// The newest stamp of any range reading in the state.
fn newest_range_stamp(state: &RobotState) -> Option<Stamp> {
    state
        .sonar
        .iter()
        .chain(&state.ir)
        .flatten()
        .map(|reading| reading.stamp)
        .max()
}

impl Schema for MapSchema {
    fn name(&self) -> &'static str {
        names::MAP
    }

    fn start(&mut self, context: &mut SchemaContext<'_>) {
        self.ensure_grid(context);
    }

    fn run(&mut self, context: &mut SchemaContext<'_>) {
        let pose = context.blackboard.pose_estimate(context.state);
        let has_grid = self.ensure_grid(context);
        let products = &mut context.blackboard.products;
        let mut stats = products.get::<MapStats>().copied().unwrap_or_default();
        stats.runs += 1;
        let outcome = match (pose, has_grid) {
            (None, _) => {
                // Without odometry there is nowhere to put the readings; they stay fresh
                // for the first run that has a pose.
                stats.runs_without_pose += 1;
                None
            }
            (Some(_), false) => None,
            (Some(pose), true) => products.get_mut::<EvidenceGrid>().map(|grid| {
                let pose_at = |stamp: Stamp| pose_when(&pose, context.state, stamp);
                grid.enter_state_at(
                    &pose_at,
                    &pose,
                    &self.profile,
                    context.state,
                    self.newest_entered,
                )
            }),
        };
        match outcome {
            Some(Ok(summary)) => {
                let entered = summary.sonar + summary.infrared + summary.no_echo_cleared;
                stats.readings_entered += entered as u64;
                stats.readings_discarded += summary.discarded as u64;
                stats.cells_updated += summary.cells as u64;
                self.newest_entered = self.newest_entered.max(newest_range_stamp(context.state));
            }
            Some(Err(error)) => {
                stats.errors += 1;
                tracing::warn!(%error, ?pose, "map schema: readings not entered");
            }
            None => {}
        }
        products.insert(stats);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mage_robot::{Odometry, RangeReading, Velocity2D};
    use mage_schema::Blackboard;
    use std::f64::consts::FRAC_PI_2;
    use std::time::Duration;

    /// The Magellan Pro's front sonar: transducer k faces 247.5° − 22.5°·k.
    const FRONT_SONAR: usize = 11;

    fn small_config() -> GridConfig {
        GridConfig {
            max_width_m: 12.0,
            max_height_m: 12.0,
            ..GridConfig::default()
        }
    }

    fn moving(translate_m_per_s: f64, rotate_rad_per_s: f64, stamp_ms: u64) -> RobotState {
        RobotState {
            odometry: Some(Odometry {
                pose_in_odom: Pose2D::identity(),
                velocity: Velocity2D::new(translate_m_per_s, rotate_rad_per_s),
                distance_travelled_m: 0.0,
                stamp: Duration::from_millis(stamp_ms),
            }),
            ..RobotState::default()
        }
    }

    #[test]
    fn a_reading_is_entered_where_the_robot_was_when_it_was_taken() {
        let now = Pose2D::new(2.0, 1.0, FRAC_PI_2);
        // Driving north at 0.5 m/s: 200 ms earlier it was 0.1 m further south.
        let state = moving(0.5, 0.0, 1000);
        let then = pose_when(&now, &state, Duration::from_millis(800));
        assert!((then.x_m - 2.0).abs() < 1e-12 && (then.y_m - 0.9).abs() < 1e-12);
        assert!((then.theta_rad - FRAC_PI_2).abs() < 1e-12);
        // Turning on the spot at 1 rad/s: 300 ms earlier it faced 0.3 rad clockwise.
        let state = moving(0.0, 1.0, 1000);
        let then = pose_when(&now, &state, Duration::from_millis(700));
        assert!((then.theta_rad - (FRAC_PI_2 - 0.3)).abs() < 1e-12);
        assert!(then.distance_to(&now) < 1e-12);
        // Driving an arc: running forward again from `then` lands back on `now`.
        let state = moving(0.4, 0.8, 1000);
        let then = pose_when(&now, &state, Duration::from_millis(500));
        let (travel, turn) = (0.4 * 0.5, 0.8 * 0.5);
        let forward = Pose2D::new(
            travel * (turn / 2.0_f64).cos(),
            travel * (turn / 2.0_f64).sin(),
            turn,
        );
        assert!(then.compose(&forward).distance_to(&now) < 1e-12);
        // A reading newer than the odometry: on along the same arc.
        let later = pose_when(&now, &state, Duration::from_millis(1500));
        assert!(now.compose(&forward).distance_to(&later) < 1e-12);
        // No odometry: the pose now.
        assert_eq!(pose_when(&now, &RobotState::default(), Duration::ZERO), now);
    }

    fn schema() -> MapSchema {
        MapSchema::new(RobotProfile::magellan_pro(), small_config()).expect("valid")
    }

    fn odometry(pose_in_odom: Pose2D) -> Odometry {
        Odometry {
            pose_in_odom,
            velocity: Velocity2D::zero(),
            distance_travelled_m: 0.0,
            stamp: Duration::ZERO,
        }
    }

    fn run_at(
        schema: &mut MapSchema,
        now_ms: u64,
        state: &RobotState,
        blackboard: &mut Blackboard,
    ) {
        let mut bias = None;
        let mut context = SchemaContext::new(
            Duration::from_millis(now_ms),
            300,
            state,
            blackboard,
            &mut bias,
        );
        schema.run(&mut context);
        assert_eq!(bias, None, "the map schema never drives");
    }

    fn echo_ahead(state: &mut RobotState, range_m: f64, stamp_ms: u64) {
        state.set_sonar(RangeReading {
            index: FRONT_SONAR,
            range_m: Some(range_m),
            stamp: Duration::from_millis(stamp_ms),
        });
    }

    fn grid(blackboard: &Blackboard) -> &EvidenceGrid {
        blackboard
            .products
            .get::<EvidenceGrid>()
            .expect("the map schema keeps its grid in the products")
    }

    fn stats(blackboard: &Blackboard) -> MapStats {
        *blackboard.products.get::<MapStats>().expect("stats kept")
    }

    #[test]
    fn an_echo_ahead_is_entered_ahead_of_the_estimated_pose() {
        let profile = RobotProfile::magellan_pro();
        let mut schema = schema();
        // Started at (1, 2) facing north; odometry says one metre forward: at (1, 3).
        let mut blackboard = Blackboard::new(Pose2D::new(1.0, 2.0, FRAC_PI_2));
        let mut state = RobotState::for_profile(&profile);
        state.odometry = Some(odometry(Pose2D::new(1.0, 0.0, 0.0)));
        echo_ahead(&mut state, 2.0, 100);
        run_at(&mut schema, 300, &state, &mut blackboard);

        let grid = grid(&blackboard);
        // The transducer sits 0.2 m ahead of the centre: the echo is at y ≈ 3 + 0.2 + 2.
        let wall = grid.probability_at(1.0, 5.2).expect("inside");
        let before_wall = grid.probability_at(1.0, 4.2).expect("inside");
        let behind = grid.probability_at(1.0, 1.0).expect("inside");
        assert!(wall > 0.5, "no occupied evidence at the echo: {wall}");
        assert!(
            before_wall < 0.5,
            "no free evidence before it: {before_wall}"
        );
        assert_eq!(behind, 0.5, "nothing behind the robot");
        // Not where odometry alone would put it (east of the origin).
        assert_eq!(grid.probability_at(2.2, 0.0), Some(0.5));
        // The footprint is certainly empty.
        let footprint = grid.probability_at(1.0, 3.0).expect("inside");
        assert!(footprint < 0.05, "footprint at {footprint}");
        assert_eq!(grid.probability_at(1.3, 3.0), Some(0.5), "radius 0.25 m");
        let stats = stats(&blackboard);
        assert_eq!(stats.runs, 1);
        assert_eq!(stats.readings_entered, 1);
        assert!(stats.cells_updated > 100, "{stats:?}");
    }

    #[test]
    fn the_grid_is_centred_on_the_start_pose() {
        let mut schema = schema();
        let mut blackboard = Blackboard::new(Pose2D::new(100.0, -50.0, 0.0));
        let state = RobotState::default();
        let mut bias = None;
        let mut context =
            SchemaContext::new(Duration::ZERO, 300, &state, &mut blackboard, &mut bias);
        schema.start(&mut context);
        let grid = grid(&blackboard);
        assert!(grid.probability_at(100.0, -50.0).is_some());
        assert!(grid.probability_at(105.9, -44.1).is_some());
        assert!(grid.probability_at(0.0, 0.0).is_none(), "12 m square");
    }

    #[test]
    fn only_readings_newer_than_the_last_run_are_entered_again() {
        let profile = RobotProfile::magellan_pro();
        let mut schema = schema();
        let mut blackboard = Blackboard::new(Pose2D::identity());
        let mut state = RobotState::for_profile(&profile);
        state.odometry = Some(odometry(Pose2D::identity()));
        echo_ahead(&mut state, 2.0, 100);
        run_at(&mut schema, 300, &state, &mut blackboard);
        let after_first = grid(&blackboard).log_odds_units().to_vec();
        let wall_first = grid(&blackboard).probability_at(2.2, 0.0).expect("inside");

        // Nothing new in the state: the same reading is not counted twice.
        run_at(&mut schema, 600, &state, &mut blackboard);
        assert_eq!(grid(&blackboard).log_odds_units(), &after_first[..]);
        assert_eq!(stats(&blackboard).readings_entered, 1);

        // A new reading of the same wall adds evidence.
        echo_ahead(&mut state, 2.0, 700);
        run_at(&mut schema, 900, &state, &mut blackboard);
        let wall_second = grid(&blackboard).probability_at(2.2, 0.0).expect("inside");
        assert!(wall_second > wall_first, "{wall_second} ≤ {wall_first}");
        assert_eq!(stats(&blackboard).readings_entered, 2);

        // A reading stamped at the instant of the last run, published only after it,
        // is still new to the grid.
        state.set_sonar(RangeReading {
            index: FRONT_SONAR - 1,
            range_m: Some(1.0),
            stamp: Duration::from_millis(900),
        });
        run_at(&mut schema, 1200, &state, &mut blackboard);
        assert_eq!(stats(&blackboard).readings_entered, 3);
        assert_eq!(stats(&blackboard).runs, 4);
    }

    #[test]
    fn without_odometry_nothing_is_entered() {
        let profile = RobotProfile::magellan_pro();
        let mut schema = schema();
        let mut blackboard = Blackboard::new(Pose2D::identity());
        let mut state = RobotState::for_profile(&profile);
        echo_ahead(&mut state, 2.0, 100);
        run_at(&mut schema, 300, &state, &mut blackboard);
        assert_eq!(grid(&blackboard).observed_cells(), 0);
        let stats_then = stats(&blackboard);
        assert_eq!(stats_then.readings_entered, 0);
        assert_eq!(stats_then.runs_without_pose, 1);
        // When odometry comes, the reading that waited is entered.
        state.odometry = Some(odometry(Pose2D::identity()));
        run_at(&mut schema, 600, &state, &mut blackboard);
        assert_eq!(stats(&blackboard).readings_entered, 1);
        assert!(grid(&blackboard).observed_cells() > 0);
    }

    #[test]
    fn a_non_finite_pose_is_counted_not_panicked_on() {
        let profile = RobotProfile::magellan_pro();
        let mut schema = schema();
        let mut blackboard = Blackboard::new(Pose2D::identity());
        let mut state = RobotState::for_profile(&profile);
        state.odometry = Some(odometry(Pose2D::new(f64::NAN, 0.0, 0.0)));
        echo_ahead(&mut state, 2.0, 100);
        run_at(&mut schema, 300, &state, &mut blackboard);
        assert_eq!(stats(&blackboard).errors, 1);
        assert_eq!(grid(&blackboard).observed_cells(), 0);
        // The reading was not entered, so it is entered once the pose is good again.
        state.odometry = Some(odometry(Pose2D::identity()));
        run_at(&mut schema, 600, &state, &mut blackboard);
        assert_eq!(stats(&blackboard).readings_entered, 1);
    }

    #[test]
    fn a_bad_configuration_is_refused_up_front() {
        let config = GridConfig {
            resolution_m: 0.0,
            ..GridConfig::default()
        };
        assert!(MapSchema::new(RobotProfile::magellan_pro(), config).is_err());
        assert_eq!(schema().name(), "map");
    }
}
