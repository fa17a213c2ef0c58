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
    actors: Option<Arc<crate::Actors>>,
    obstacles: watch::Sender<crate::Obstacles>,
    /// The other robots' truth, and their bodies' radii.
    peers: Vec<(watch::Receiver<GroundTruth>, f64)>,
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
                actors: None,
                obstacles: watch::Sender::new(crate::Obstacles::default()),
                peers: Vec::new(),
            },
            truth_receiver,
        )
    }
}

impl SimBase {
    /// The base in a world where people walk and doors open and close.
    #[must_use]
    pub fn with_actors(mut self, actors: Arc<crate::Actors>) -> Self {
        self.obstacles.send_replace(actors.at(0.0));
        self.actors = Some(actors);
        self
    }

    /// The base in a world shared with other robots: each tick it reads where they truly
    /// are (their [`GroundTruth`] channels, with their bodies' radii) and meets them as
    /// obstacles.
    #[must_use]
    pub fn with_peers(mut self, peers: Vec<(watch::Receiver<GroundTruth>, f64)>) -> Self {
        self.peers = peers;
        self
    }

    /// True when people, doors or other robots share the world.
    #[must_use]
    pub fn meets_obstacles(&self) -> bool {
        !self.peers.is_empty()
            || self
                .actors
                .as_ref()
                .is_some_and(|actors| !actors.is_empty())
    }

    /// Where the people and closed doors are, as the base moves them: what
    /// [`crate::SimHead::with_obstacles`] renders.
    #[must_use]
    pub fn obstacles(&self) -> watch::Receiver<crate::Obstacles> {
        self.obstacles.subscribe()
    }
}

impl BaseDriver for SimBase {
    fn profile(&self) -> &RobotProfile {
        &self.config.profile
    }

    async fn run(self, link: BaseLink) -> Result<(), DriverError> {
        let mut simulation = Simulation::new(self.world, self.config)
            .map_err(|error| DriverError::Config(error.to_string()))?;
        if let Some(actors) = self.actors {
            simulation = simulation.with_actors(actors);
        }
        let mut peer_discs = Vec::with_capacity(self.peers.len());
        let sensing_reach_m = {
            let profile = &simulation.config().profile;
            profile
                .sonar_spec
                .max_range_m
                .max(profile.ir_spec.max_range_m)
                + profile.body_radius_m
        };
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
            if !self.peers.is_empty() {
                // Only the robots a sensor or the body could meet before the next tick:
                // every ray is tested against each, so a hundred far away would cost.
                // The camera sees only these too: a robot farther than the sonar's reach
                // is not drawn (a known limit).
                let here = simulation.ground_truth().pose;
                let reach_m = sensing_reach_m + 1.0;
                peer_discs.clear();
                peer_discs.extend(self.peers.iter().filter_map(|(truth, radius_m)| {
                    let pose = truth.borrow().pose;
                    (pose.distance_to(&here) <= reach_m + radius_m).then_some(crate::Disc {
                        x_m: pose.x_m,
                        y_m: pose.y_m,
                        radius_m: *radius_m,
                    })
                }));
                simulation.set_peers(&peer_discs);
            }
            simulation.step(command.as_ref(), now);
            link.state.send_modify(|state| simulation.publish(state));
            if self.obstacles.receiver_count() > 0
                && (!simulation.obstacles().is_empty() || !self.obstacles.borrow().is_empty())
            {
                self.obstacles.send_replace(simulation.obstacles().clone());
            }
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
