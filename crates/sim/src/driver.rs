//! [`SimBase`]: the simulation run as a [`BaseDriver`], ticking once per sonar firing.

use crate::simulation::{GroundTruth, SimConfig, Simulation};
use crate::world::World;
use mage_robot::{BaseDriver, BaseLink, DriverError, RobotProfile};
use std::sync::Arc;
use tokio::sync::watch;
use tokio::time::MissedTickBehavior;

/// The simulated base. Each tick (a sonar ring period over its transducers, 31.25 ms for
/// the Magellan Pro) it integrates the physics, fires one sonar transducer, every third
/// tick also reads IR, bumpers and odometry, and publishes it all with one `send_modify`.
///
/// The true pose goes to the [`GroundTruth`] channel returned by [`SimBase::new`], never
/// into the state vector.
///
/// [`BaseDriver::run`] returns `Ok(())` on `link.shutdown` after stopping the motors,
/// [`DriverError::Config`] at start for a configuration that cannot work (a start pose
/// in a wall, a bad parameter), and [`DriverError::StateClosed`] once nobody holds a
/// receiver of the state channel.
#[derive(Debug)]
pub struct SimBase {
    world: Arc<World>,
    config: SimConfig,
    truth: watch::Sender<GroundTruth>,
}

impl SimBase {
    /// A base in `world`, configured by `config`, and the channel of its ground truth.
    /// The configuration is checked when the driver starts: [`BaseDriver::run`] returns
    /// [`DriverError::Config`] for one that cannot work.
    #[must_use]
    pub fn new(world: Arc<World>, config: SimConfig) -> (SimBase, watch::Receiver<GroundTruth>) {
        let (truth, truth_receiver) = watch::channel(GroundTruth {
            pose: config.start,
            ..GroundTruth::default()
        });
        (
            SimBase {
                world,
                config,
                truth,
            },
            truth_receiver,
        )
    }
}

impl BaseDriver for SimBase {
    fn profile(&self) -> &RobotProfile {
        &self.config.profile
    }

    async fn run(self, link: BaseLink) -> Result<(), DriverError> {
        let mut simulation = Simulation::new(self.world, self.config)
            .map_err(|error| DriverError::Config(error.to_string()))?;
        let mut ticks = tokio::time::interval(simulation.tick_period());
        // A late tick is integrated over the time that really passed.
        ticks.set_missed_tick_behavior(MissedTickBehavior::Delay);
        loop {
            // Biased: the order of readiness must not depend on a random draw.
            tokio::select! {
                biased;
                () = link.shutdown.cancelled() => break,
                _ = ticks.tick() => {}
            }
            if link.state.is_closed() {
                return Err(DriverError::StateClosed);
            }
            let now = link.clock.now();
            let command = *link.commands.borrow();
            simulation.step(command.as_ref(), now);
            link.state.send_modify(|state| simulation.publish(state));
            self.truth.send_replace(simulation.ground_truth());
        }
        simulation.stop_motors();
        let stopped = simulation.odometry();
        link.state.send_modify(|state| {
            if let Some(odometry) = state.odometry.as_mut() {
                odometry.velocity = stopped.velocity;
            }
        });
        self.truth.send_replace(simulation.ground_truth());
        tracing::info!(
            distance_m = simulation.ground_truth().distance_m,
            "simulated base stopped"
        );
        Ok(())
    }
}
