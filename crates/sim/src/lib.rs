//! # mage-sim: the raycast simulator behind the `BaseDriver` seam
//!
//! A simulated RWI base in a 2-D world, standing in for the rFlex driver: the layers
//! above cannot tell it from the robot except that it also reports the truth.
//!
//! - [`World`]: an occupancy raster, loaded from any ROS map_server map
//!   ([`World::load`]), or one of the built-in worlds drawn in code
//!   ([`World::builtin`]: `hicks`, the paper's Hicks Hall; `lab`, a cluttered lab), and
//!   written back with [`World::write_map_server`]. [`World::cast_ray`] gives the
//!   distance to the first wall and the angle at which the ray meets it.
//! - [`Simulation`]: the robot, stepped one sonar firing at a time: differential drive
//!   with acceleration limits and wall contact, the sonar (a 55° cone of rays, nearest
//!   echo, noise, specular loss past 22.5°, false echoes, optional multipath and
//!   crosstalk), IR, bumpers, odometry with a per-run systematic error, noise per metre
//!   and per radian and slip on contact, the battery.
//! - [`SimBase`]: the simulation as a [`mage_robot::BaseDriver`] on a tokio interval, and
//!   its [`GroundTruth`] channel for scoring the layers above.
//! - [`SimConfig`]: the seed, the start pose, the robot profile and every model's
//!   parameters, with documented defaults; [`SimFile`], the same models as a
//!   `--sim-config` TOML file, each field optional, checked before a run.
//! - [`Actors`]: people walking their paths (stopping for the robot, [`Crowd`]) and doors
//!   closing on a schedule, from a sidecar YAML; the sensors, the body and the camera
//!   meet them as they meet walls.
//! - [`SimHead`]: the camera head as a [`mage_robot::HeadDriver`]: VC-C4 pan, tilt and
//!   zoom at the device's speeds, 160 × 120 frames rendered from the true pose at 5 Hz
//!   ([`CameraRenderer`], about 25 µs a frame: floor, walls, the green rings hidden behind
//!   walls, noise, brightness changes, speckles, the world's green [`Distractor`]s) from
//!   the profile's camera mount, and [`SimDispenser`], the ring dispenser as a
//!   [`mage_robot::RingDispenser`], which lays a ring at the robot's true centre on a
//!   [`mage_robot::RingDrop`] and publishes where the rings truly are ([`PlacedRing`]).
//! - [`emulator`]: the same simulation behind the real bytes: a virtual rFlex controller
//!   ([`RflexEmulator`]) and a virtual VC-C4, over a pseudo-terminal or an in-memory pipe.
//!
//! ## The key decision: a distance field, computed once
//!
//! At load the world gets an exact Euclidean distance transform. A ray then jumps
//! through open space by the distance to the nearest wall (sphere tracing) and walks
//! cell by cell only near walls, so its hit is the exact entry into the first wall cell;
//! a round body's collision check is one interpolated lookup; and a surface's normal is
//! the field's gradient on the ray's side of the wall, which is what the specular rule
//! needs, even for walls one cell thick and for chair legs.
//!
//! ## Where it sits
//!
//! ```text
//!   reactive ──MotionCommand (watch)──▶ SimBase ──RobotState (send_modify)──▶ layers
//!                                          └──── GroundTruth (watch) ──▶ metrics only
//! ```
//!
//! Everything is deterministic: time comes from `tokio::time` through the run's clock,
//! and every random number from one `ChaCha8Rng` seeded by [`SimConfig::seed`].
//!
//! ```
//! use mage_robot::{MotionCommand, RobotState};
//! use mage_sim::{SimConfig, Simulation, World};
//! use std::{sync::Arc, time::Duration};
//!
//! let world = Arc::new(World::builtin("hicks").unwrap());
//! let config = SimConfig::new(7, world.default_start());
//! let mut simulation = Simulation::new(world, config.clone()).unwrap();
//! let mut state = RobotState::for_profile(&config.profile);
//! let forward = MotionCommand { translate_m_per_s: 0.3, rotate_rad_per_s: 0.0, issued_at: Duration::ZERO };
//! for tick in 0..32u32 {
//!     simulation.step(Some(&forward), config.tick_period() * tick);
//!     simulation.publish(&mut state);
//! }
//! assert!(state.sonar.iter().all(Option::is_some));
//! assert!(simulation.ground_truth().distance_m > 0.05);
//! ```

mod actors;
mod builtin;
mod camera;
mod driver;
pub mod emulator;
mod error;
mod map_file;
mod sim_file;
mod simulation;
mod world;

pub use actors::{Actors, ActorsError, Crowd, Disc, Door, Obstacles, Person, Slab, YIELD_GAP_M};
pub use camera::{
    CameraConfig, CameraError, CameraErrorModel, CameraPose, CameraRenderer, CameraTruth,
    DispenserModel, FrameContents, PlacedRing, SimDispenser, SimHead, SimHeadChannels,
    render_frame,
};
pub use driver::SimBase;
pub use emulator::{ControllerOptions, RflexEmulator, RflexFaults, RflexHandle};
pub use error::WorldError;
pub use sim_file::{SimFile, SimFileError};
pub use simulation::{
    BatteryModel, ContactModel, GroundTruth, InfraredModel, Kidnap, OdometryBias,
    OdometryErrorModel, SimConfig, SimError, Simulation, SonarModel,
};
pub use world::{Cell, Distractor, RayHit, World};

/// A `Duration` as seconds in a file (`publish_period_s = 1.0`): what people write in a
/// configuration, where serde's own form is a `{ secs, nanos }` table.
pub(crate) mod seconds {
    use serde::{Deserialize, Deserializer, Serializer, de::Error as _};
    use std::time::Duration;

    pub(crate) fn serialize<S: Serializer>(
        value: &Duration,
        serializer: S,
    ) -> Result<S::Ok, S::Error> {
        serializer.serialize_f64(value.as_secs_f64())
    }

    pub(crate) fn deserialize<'de, D: Deserializer<'de>>(
        deserializer: D,
    ) -> Result<Duration, D::Error> {
        let seconds = f64::deserialize(deserializer)?;
        Duration::try_from_secs_f64(seconds).map_err(|_| {
            D::Error::custom(format!(
                "expected a non-negative number of seconds, got {seconds}"
            ))
        })
    }
}
