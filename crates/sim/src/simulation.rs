//! The simulated robot, stepped one sonar firing at a time: differential-drive physics
//! with collisions, the sonar, IR and bumper models, drifting odometry and the battery.
//! [`crate::SimBase`] drives it from a tokio interval; tests and benches step it directly.

use crate::actors::{Actors, Crowd, Obstacles};
use crate::world::World;
use mage_robot::{
    Battery, BumperReading, MotionCommand, Odometry, Pose2D, ProfileError, RangeReading,
    RobotProfile, RobotState, Stamp, Velocity2D, command_is_fresh, normalize_angle,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use std::time::Duration;

/// The sonar model (notes §1: Stage's cone sampling, Webots' specular rule).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SonarModel {
    /// Rays spread evenly over the cone, the outer two on its edges; the reading is the
    /// nearest echo. Default 7.
    pub rays_per_cone: usize,
    /// Range noise σ = `noise_base_m` + `noise_fraction` · range. Defaults 1 cm and 1 %.
    pub noise_base_m: f64,
    pub noise_fraction: f64,
    /// A ray meeting a surface farther than this off its normal is reflected away and
    /// heard by no one (Webots: π/8, 22.5°).
    pub specular_limit_rad: f64,
    /// Chance that a reading is a false echo at a uniformly random range. Default 0.03.
    pub false_echo_probability: f64,
    /// Chance that a ping with a ray reflected away by a mirror-like wall hears it come
    /// back off a second wall (met within the specular limit): a "long" reading, the
    /// length of the whole path. Default 0 (off).
    pub multipath_probability: f64,
    /// Chance that a transducer hears the ping of the one fired just before it, and reads
    /// that echo's range if it is shorter than its own. Default 0 (off: the rFlex fires
    /// the ring one transducer at a time).
    pub crosstalk_probability: f64,
}

impl Default for SonarModel {
    fn default() -> Self {
        Self {
            rays_per_cone: 7,
            noise_base_m: 0.01,
            noise_fraction: 0.01,
            specular_limit_rad: 22.5_f64.to_radians(),
            false_echo_probability: 0.03,
            multipath_probability: 0.0,
            crosstalk_probability: 0.0,
        }
    }
}

/// The IR model: a narrow beam, small noise, and no specular loss.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct InfraredModel {
    /// Rays over the profile's IR cone. Default 3.
    pub rays_per_beam: usize,
    /// σ = `noise_base_m` + `noise_fraction` · range. Defaults 5 mm and 2 %.
    pub noise_base_m: f64,
    pub noise_fraction: f64,
}

impl Default for InfraredModel {
    fn default() -> Self {
        Self {
            rays_per_beam: 3,
            noise_base_m: 0.005,
            noise_fraction: 0.02,
        }
    }
}

/// How the odometry errs: a systematic part drawn once per run (UMBmark's E_d and E_b),
/// a random part that grows with the distance and the angle travelled (Probabilistic
/// Robotics' odometry motion model, with variances per metre and per radian so that the
/// accumulated error does not depend on how often the odometry is integrated), and the
/// wheels slipping while the body pushes against a wall (the paper's section 4 names
/// slip as a main source of its odometry error).
///
/// The defaults leave five minutes of wander (~70 m) about a metre off, with the heading
/// creeping counter-clockwise, as in the paper's figures 11, 20 and 28.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OdometryErrorModel {
    /// Typical E_d − 1: how much farther the odometry believes the right wheel travels
    /// than the left for the same true travel. Positive makes the heading drift
    /// counter-clockwise. Default 0.0007.
    pub wheel_diameter_error: f64,
    /// This run's E_d − 1 is drawn uniformly from `wheel_diameter_error` · (1 ± spread),
    /// so the drift keeps its sign. Default 0.5.
    pub wheel_diameter_spread: f64,
    /// This run's E_b − 1 (the wheelbase the odometry believes, relative to the true one)
    /// is drawn uniformly from ±this. Default 0.005.
    pub wheelbase_error_max: f64,
    /// α1 (rotation from rotation, rad²/rad), α2 (rotation from translation, rad²/m),
    /// α3 (translation from translation, m²/m), α4 (translation from rotation, m²/rad):
    /// the random error's variance per radian turned and per metre driven. Defaults
    /// 1e-4, 3e-5, 1.5e-4, 1e-5: over 70 m and 100 rad of wander about 0.1 m and 0.1 rad
    /// (1σ) on top of the systematic drift, what the per-step model this replaced gave at
    /// the Magellan Pro's default sonar period.
    pub alpha: [f64; 4],
    /// While the body is blocked by a wall, this fraction of the travel the wheels were
    /// driven to make but the body did not is still counted by the encoders (the wheels
    /// spin on the floor). 0 is a perfect stall. Default 0.5.
    pub contact_slip_fraction: f64,
}

impl Default for OdometryErrorModel {
    fn default() -> Self {
        Self {
            wheel_diameter_error: 0.0007,
            wheel_diameter_spread: 0.5,
            wheelbase_error_max: 0.005,
            alpha: [1e-4, 3e-5, 1.5e-4, 1e-5],
            contact_slip_fraction: 0.5,
        }
    }
}

/// A slowly draining battery.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BatteryModel {
    /// Default 24 V.
    pub full_voltage_v: f64,
    /// Default 1 V per hour.
    pub drain_v_per_hour: f64,
    /// Default one second.
    #[serde(rename = "publish_period_s", with = "crate::seconds")]
    pub publish_period: Duration,
}

impl Default for BatteryModel {
    fn default() -> Self {
        Self {
            full_voltage_v: 24.0,
            drain_v_per_hour: 1.0,
            publish_period: Duration::from_secs(1),
        }
    }
}

/// When the body counts as touching, and which bumpers a touch presses.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ContactModel {
    /// Closer to a wall than the body radius plus this is a contact. Default 5 mm.
    pub margin_m: f64,
    /// A touch presses every panel within this arc either side of the contact point, so
    /// a flat wall met head-on presses the three front panels. Default 15°.
    pub half_arc_rad: f64,
}

impl Default for ContactModel {
    fn default() -> Self {
        Self {
            margin_m: 0.005,
            half_arc_rad: 15.0_f64.to_radians(),
        }
    }
}

/// Everything that fixes a simulated run. Same configuration and world, same run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimConfig {
    /// Seeds the one generator every random number of the run comes from.
    pub seed: u64,
    /// The robot's true pose at start, in the map frame; the odom frame's origin.
    pub start: Pose2D,
    pub profile: RobotProfile,
    /// A full sonar ring takes this long; one transducer fires per tick. Default 0.5 s.
    pub sonar_ring_period: Duration,
    pub sonar: SonarModel,
    pub infrared: InfraredModel,
    pub odometry: OdometryErrorModel,
    pub battery: BatteryModel,
    pub contact: ContactModel,
    /// The oracle of `--localize truth`: the odometry reports the true pose (relative to
    /// the start), with no error at all, so that the mapping can be measured on its own.
    pub perfect_odometry: bool,
    /// Moments the robot is picked up and set down elsewhere (`--kidnap-at`).
    #[serde(default)]
    pub kidnaps: Vec<Kidnap>,
}

/// The robot picked up and set down elsewhere, the localization's hardest test: at `at`
/// (simulated time since the start) the body is moved to `pose` in the map frame and
/// stands still there. The wheels turn through none of it, so the odometry does not see
/// it; the sensors and the camera see the new place at once.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Kidnap {
    pub at: Duration,
    pub pose: Pose2D,
}

impl SimConfig {
    /// The Magellan Pro with every model at its default.
    #[must_use]
    pub fn new(seed: u64, start: Pose2D) -> Self {
        Self {
            seed,
            start,
            profile: RobotProfile::magellan_pro(),
            sonar_ring_period: Duration::from_millis(500),
            sonar: SonarModel::default(),
            infrared: InfraredModel::default(),
            odometry: OdometryErrorModel::default(),
            battery: BatteryModel::default(),
            contact: ContactModel::default(),
            perfect_odometry: false,
            kidnaps: Vec::new(),
        }
    }

    /// One sonar firing: the ring period over the number of transducers.
    #[must_use]
    pub fn tick_period(&self) -> Duration {
        let transducers = u32::try_from(self.profile.sonar.len().max(1)).unwrap_or(u32::MAX);
        self.sonar_ring_period / transducers
    }
}

/// The truth about the simulated robot, for measuring the layers above. It never enters
/// [`RobotState`].
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct GroundTruth {
    /// The true pose in the map frame.
    pub pose: Pose2D,
    /// The true body velocity.
    pub velocity: Velocity2D,
    /// The true path length since start.
    pub distance_m: f64,
    /// Bumper contact events: each change from no contact to contact.
    pub contacts: u64,
    pub in_contact: bool,
    /// The nearest the body has come to a person, a closed door or another robot
    /// (surface to surface) so far; `None` in a world where nothing moves.
    #[serde(default)]
    pub closest_actor_m: Option<f64>,
    pub stamp: Stamp,
}

/// The run's systematic odometry error, drawn at start from the seed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OdometryBias {
    /// Measured over true travel, per wheel.
    pub right_wheel_scale: f64,
    pub left_wheel_scale: f64,
    /// The wheelbase the odometry computes with.
    pub believed_wheel_base_m: f64,
}

/// A configuration that cannot run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimError {
    #[error(transparent)]
    Profile(#[from] ProfileError),
    #[error("simulator parameter {name} = {value} is out of range")]
    InvalidParameter { name: &'static str, value: f64 },
    #[error(
        "start pose ({x_m}, {y_m}) in world {world} is {clearance_m:.3} m from a wall; the body needs {needed_m} m"
    )]
    StartInWall {
        world: String,
        x_m: f64,
        y_m: f64,
        clearance_m: f64,
        needed_m: f64,
    },
    #[error(
        "kidnap at {at_s} s to ({x_m}, {y_m}) in world {world}: the place is {clearance_m:.3} m from a wall; the body needs {needed_m} m"
    )]
    KidnapInWall {
        world: String,
        at_s: f64,
        x_m: f64,
        y_m: f64,
        clearance_m: f64,
        needed_m: f64,
    },
}

/// What the latest tick measured, waiting to be published.
#[derive(Debug, Clone, Default)]
struct Readings {
    stamp: Stamp,
    sonar: Option<RangeReading>,
    infrared: Vec<RangeReading>,
    bumpers_changed: bool,
    bumpers_due: bool,
    odometry: Option<Odometry>,
    battery: Option<Battery>,
}

/// The simulated robot.
#[derive(Debug, Clone)]
pub struct Simulation {
    world: Arc<World>,
    config: SimConfig,
    rng: ChaCha8Rng,
    tick_period: Duration,
    /// Per transducer, the unit directions of its rays in the robot frame.
    sonar_rays: Vec<Vec<(f64, f64)>>,
    infrared_rays: Vec<Vec<(f64, f64)>>,
    /// How far from the robot's centre an IR beam can see, with a raster's margin.
    infrared_reach_m: f64,
    bias: OdometryBias,

    ticks: u64,
    last_stamp: Option<Stamp>,
    next_battery_at: Stamp,

    pose: Pose2D,
    velocity: Velocity2D,
    distance_m: f64,
    contacts: u64,
    in_contact: bool,
    bumpers: Vec<bool>,

    odometry: Odometry,
    /// The echo the previous ping heard, for crosstalk.
    previous_echo_m: Option<f64>,
    /// The people and doors of the world, and where they are at this tick.
    crowd: Option<Crowd>,
    obstacles: Obstacles,
    /// The nearest the body has come to a person, a closed door or another robot.
    closest_actor_m: Option<f64>,
    /// The other robots in the world, where they were at the last tick.
    peers: Vec<crate::actors::Disc>,
    /// Odometry travel and turn over the current tick, for the measured velocity.
    measured_motion: (f64, f64),
    readings: Readings,
    /// The next of `config.kidnaps` (in time order) still to come.
    next_kidnap: usize,
}

impl Simulation {
    /// A robot standing still at `config.start`.
    ///
    /// # Errors
    /// An invalid profile or model parameter, or a start pose inside a wall.
    pub fn new(world: Arc<World>, mut config: SimConfig) -> Result<Self, SimError> {
        validate(&world, &config)?;
        config.kidnaps.sort_by_key(|kidnap| kidnap.at);
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
        let model = config.odometry;
        let wheel_error = model.wheel_diameter_error
            * (1.0 + model.wheel_diameter_spread * rng.random_range(-1.0..=1.0));
        let wheelbase_error = model.wheelbase_error_max * rng.random_range(-1.0..=1.0);
        let bias = OdometryBias {
            right_wheel_scale: 1.0 + wheel_error / 2.0,
            left_wheel_scale: 1.0 - wheel_error / 2.0,
            believed_wheel_base_m: config.profile.wheel_base_m * (1.0 + wheelbase_error),
        };
        tracing::info!(
            world = world.name(),
            seed = config.seed,
            right_wheel_scale = bias.right_wheel_scale,
            left_wheel_scale = bias.left_wheel_scale,
            believed_wheel_base_m = bias.believed_wheel_base_m,
            "simulated base ready"
        );
        let profile = &config.profile;
        Ok(Self {
            tick_period: config.tick_period(),
            sonar_rays: beam_directions(
                &profile.sonar,
                profile.sonar_spec.cone_rad,
                config.sonar.rays_per_cone,
            ),
            infrared_rays: beam_directions(
                &profile.ir,
                profile.ir_spec.cone_rad,
                config.infrared.rays_per_beam,
            ),
            infrared_reach_m: profile
                .ir
                .iter()
                .map(|transducer| transducer.x_m.hypot(transducer.y_m))
                .fold(0.0, f64::max)
                + profile.ir_spec.max_range_m
                + 2.0 * world.resolution_m(),
            bias,
            ticks: 0,
            last_stamp: None,
            next_battery_at: Stamp::ZERO,
            pose: config.start,
            velocity: Velocity2D::zero(),
            distance_m: 0.0,
            contacts: 0,
            in_contact: false,
            bumpers: vec![false; profile.bumpers.len()],
            odometry: Odometry {
                pose_in_odom: Pose2D::identity(),
                velocity: Velocity2D::zero(),
                distance_travelled_m: 0.0,
                stamp: Stamp::ZERO,
            },
            previous_echo_m: None,
            crowd: None,
            obstacles: Obstacles::default(),
            closest_actor_m: None,
            peers: Vec::new(),
            measured_motion: (0.0, 0.0),
            readings: Readings::default(),
            next_kidnap: 0,
            world,
            config,
            rng,
        })
    }

    /// The same robot in a world where people walk and doors open and close: every
    /// sensor, the body and its bumpers meet them as they meet walls.
    #[must_use]
    pub fn with_actors(mut self, actors: Arc<Actors>) -> Self {
        self.obstacles = actors.at(0.0);
        self.crowd = (!actors.is_empty()).then(|| Crowd::new(actors));
        self
    }

    /// Where the other robots of the world are (round bodies), for this tick on: the
    /// sensors, the body and the bumpers meet them as they meet people.
    pub fn set_peers(&mut self, peers: &[crate::actors::Disc]) {
        self.peers.clear();
        self.peers.extend_from_slice(peers);
    }

    /// Where the people and the closed doors are now.
    #[must_use]
    pub fn obstacles(&self) -> &Obstacles {
        &self.obstacles
    }

    #[must_use]
    pub fn config(&self) -> &SimConfig {
        &self.config
    }

    /// The distance from a point to the nearest wall, person or closed door.
    fn clearance_at(&self, x_m: f64, y_m: f64) -> f64 {
        self.world
            .clearance_at(x_m, y_m)
            .min(self.obstacles.clearance(x_m, y_m))
    }

    /// The direction away from the nearest wall, person or closed door.
    fn away_from_obstacles(&self, x_m: f64, y_m: f64) -> Option<(f64, f64)> {
        if self.obstacles.clearance(x_m, y_m) < self.world.clearance_at(x_m, y_m) {
            self.obstacles.away(x_m, y_m)
        } else {
            self.world.away_from_walls(x_m, y_m)
        }
    }

    #[must_use]
    pub fn world(&self) -> &Arc<World> {
        &self.world
    }

    /// The time between ticks: one sonar firing.
    #[must_use]
    pub fn tick_period(&self) -> Duration {
        self.tick_period
    }

    /// This run's systematic odometry error.
    #[must_use]
    pub fn odometry_bias(&self) -> OdometryBias {
        self.bias
    }

    #[must_use]
    pub fn ground_truth(&self) -> GroundTruth {
        GroundTruth {
            pose: self.pose,
            velocity: self.velocity,
            distance_m: self.distance_m,
            contacts: self.contacts,
            in_contact: self.in_contact,
            closest_actor_m: self.closest_actor_m,
            stamp: self.last_stamp.unwrap_or_default(),
        }
    }

    /// The latest dead-reckoning estimate (published every third tick).
    #[must_use]
    pub fn odometry(&self) -> Odometry {
        self.odometry
    }

    /// One tick at `now`: moves the robot by the time since the last tick under
    /// `command` (none, or a stale one, means stop), then fires the next sonar
    /// transducer and, every third tick, reads the IR ring, bumpers and odometry.
    pub fn step(&mut self, command: Option<&MotionCommand>, now: Stamp) {
        let elapsed = self
            .last_stamp
            .map_or(Duration::ZERO, |last| now.saturating_sub(last));
        self.last_stamp = Some(now);
        while let Some(kidnap) = self.config.kidnaps.get(self.next_kidnap).copied()
            && now >= kidnap.at
        {
            self.next_kidnap += 1;
            tracing::info!(
                at_s = kidnap.at.as_secs_f64(),
                from = ?self.pose,
                to = ?kidnap.pose,
                "the robot is kidnapped"
            );
            self.pose = kidnap.pose;
            self.velocity = Velocity2D::zero();
        }
        if let Some(crowd) = &mut self.crowd {
            let robot = (self.pose.x_m, self.pose.y_m);
            let now_s = now.as_secs_f64();
            crowd.advance(
                now_s,
                elapsed.as_secs_f64().min(1.0),
                robot,
                self.config.profile.body_radius_m,
            );
            self.obstacles = crowd.obstacles(now_s);
            self.obstacles.discs.extend_from_slice(&self.peers);
        } else if !self.peers.is_empty() || !self.obstacles.is_empty() {
            self.obstacles.discs.clone_from(&self.peers);
        }
        let target = command
            .filter(|command| command_is_fresh(command, now))
            .map_or(Velocity2D::zero(), |command| self.clamp_command(command));
        // A late tick (a starved runtime) is integrated in steps no longer than a tick,
        // and over at most the last second: a base left that long without its driver
        // would have tripped its own watchdog.
        let nominal_s = self.tick_period.as_secs_f64();
        let mut elapsed_s = elapsed.as_secs_f64();
        if elapsed_s > 1.0 {
            tracing::warn!(
                elapsed_s,
                "simulated base ticked late; integrating the last second"
            );
            elapsed_s = 1.0;
        }
        let substeps = (elapsed_s / nominal_s).ceil().max(1.0);
        let dt = elapsed_s / substeps;
        for _ in 0..substeps as u64 {
            self.integrate(target, dt);
        }
        if elapsed_s > 0.0 {
            let (travelled_m, turned_rad) = self.measured_motion;
            self.odometry.velocity =
                Velocity2D::new(travelled_m / elapsed_s, turned_rad / elapsed_s);
        }
        self.measured_motion = (0.0, 0.0);
        self.sense(now);
        self.ticks += 1;
    }

    /// Stops the motors at once (the shutdown sequence).
    pub fn stop_motors(&mut self) {
        self.velocity = Velocity2D::zero();
        self.odometry.velocity = Velocity2D::zero();
    }

    /// Writes the latest tick's readings into the state vector, sensor by sensor, leaving
    /// other drivers' readings alone.
    pub fn publish(&self, state: &mut RobotState) {
        let readings = &self.readings;
        if let Some(sonar) = readings.sonar {
            state.set_sonar(sonar);
        }
        for infrared in &readings.infrared {
            state.set_ir(*infrared);
        }
        if readings.bumpers_changed || readings.bumpers_due {
            for (index, pressed) in self.bumpers.iter().enumerate() {
                state.set_bumper(BumperReading {
                    index,
                    pressed: *pressed,
                    stamp: readings.stamp,
                });
            }
        }
        if let Some(odometry) = readings.odometry {
            state.odometry = Some(odometry);
        }
        if let Some(battery) = readings.battery {
            state.battery = Some(battery);
        }
        state.base_link.connected = true;
        state.base_link.stale = false;
        state.base_link.frames_ok += 1;
        state.updated_at = state.updated_at.max(readings.stamp);
    }

    fn clamp_command(&self, command: &MotionCommand) -> Velocity2D {
        let limits = &self.config.profile.limits;
        let finite_or_zero = |value: f64| if value.is_finite() { value } else { 0.0 };
        Velocity2D::new(
            finite_or_zero(command.translate_m_per_s)
                .clamp(-limits.max_translate_m_per_s, limits.max_translate_m_per_s),
            finite_or_zero(command.rotate_rad_per_s)
                .clamp(-limits.max_rotate_rad_per_s, limits.max_rotate_rad_per_s),
        )
    }

    /// Ramps the wheels toward `target`, moves the body as far as the walls allow, and
    /// runs the odometry over the motion that really happened.
    fn integrate(&mut self, target: Velocity2D, dt: f64) {
        if dt <= 0.0 {
            return;
        }
        let limits = self.config.profile.limits;
        let approach =
            |current: f64, target: f64, step: f64| current + (target - current).clamp(-step, step);
        let translate = approach(
            self.velocity.translate_m_per_s,
            target.translate_m_per_s,
            limits.max_translate_accel_m_per_s2 * dt,
        );
        let rotate = approach(
            self.velocity.rotate_rad_per_s,
            target.rotate_rad_per_s,
            limits.max_rotate_accel_rad_per_s2 * dt,
        );
        let turn_rad = rotate * dt;
        let mid_heading = self.pose.theta_rad + turn_rad / 2.0;
        let (sin, cos) = mid_heading.sin_cos();
        let travel_m = translate * dt;
        let wanted = (
            self.pose.x_m + travel_m * cos,
            self.pose.y_m + travel_m * sin,
        );
        let (x_m, y_m) = self.move_body(wanted);
        let (moved_x, moved_y) = (x_m - self.pose.x_m, y_m - self.pose.y_m);
        // The wheels turn as far as the body rolls forward, and, while a wall holds the
        // body back, part of the way the motors drive them on: they spin on the floor.
        // Sliding sideways along a wall is lost to the encoders.
        let forward_m = moved_x * cos + moved_y * sin;
        // Only where a wall held the body back: speeding up in open floor is no slip.
        let held = (forward_m - travel_m).abs() > 1e-12;
        let driven_m = target.translate_m_per_s * dt;
        let blocked_m = if held && driven_m.abs() > forward_m.abs() && driven_m * forward_m >= 0.0 {
            driven_m - forward_m
        } else {
            0.0
        };
        let encoder_forward_m = forward_m + self.config.odometry.contact_slip_fraction * blocked_m;
        self.pose = Pose2D::new(x_m, y_m, self.pose.theta_rad + turn_rad);
        self.distance_m += moved_x.hypot(moved_y);
        // A blocked base stalls: its speed restarts from what it achieved.
        self.velocity = Velocity2D::new(
            if (forward_m - travel_m).abs() > 1e-12 {
                forward_m / dt
            } else {
                translate
            },
            rotate,
        );
        self.update_odometry(forward_m, encoder_forward_m, turn_rad);
    }

    /// The farthest the body gets toward `wanted`: all the way if free; else up to the
    /// wall, then sliding along it.
    fn move_body(&self, wanted: (f64, f64)) -> (f64, f64) {
        let radius_m = self.config.profile.body_radius_m;
        let start = (self.pose.x_m, self.pose.y_m);
        // A body already touching may move anywhere that does not push it deeper.
        let needed_m = radius_m.min(self.clearance_at(start.0, start.1));
        let allowed = |(x, y): (f64, f64)| self.clearance_at(x, y) >= needed_m;
        if allowed(wanted) {
            return wanted;
        }
        let towards = |from: (f64, f64), to: (f64, f64)| {
            let mut free = 0.0;
            let mut blocked = 1.0;
            for _ in 0..10 {
                let middle = f64::midpoint(free, blocked);
                let point = (
                    from.0 + (to.0 - from.0) * middle,
                    from.1 + (to.1 - from.1) * middle,
                );
                if allowed(point) {
                    free = middle;
                } else {
                    blocked = middle;
                }
            }
            (
                (
                    from.0 + (to.0 - from.0) * free,
                    from.1 + (to.1 - from.1) * free,
                ),
                1.0 - free,
            )
        };
        let (at_wall, remaining) = towards(start, wanted);
        let Some((normal_x, normal_y)) = self.away_from_obstacles(wanted.0, wanted.1) else {
            return at_wall;
        };
        let rest = (
            (wanted.0 - start.0) * remaining,
            (wanted.1 - start.1) * remaining,
        );
        let into_wall = rest.0 * normal_x + rest.1 * normal_y;
        if into_wall >= 0.0 {
            return at_wall;
        }
        let slide = (
            at_wall.0 + rest.0 - into_wall * normal_x,
            at_wall.1 + rest.1 - into_wall * normal_y,
        );
        if allowed(slide) {
            slide
        } else {
            towards(at_wall, slide).0
        }
    }

    /// Dead reckoning over one step of wheel motion (`encoder_forward_m`, which slip may
    /// make longer than the body's true `forward_m`): through this run's wheel and
    /// wheelbase errors, then the odometry motion model's noise (rot1, trans, rot2 with
    /// each rotation half the step's turn, exact for an arc), its variance proportional
    /// to the step's length and turn.
    fn update_odometry(&mut self, forward_m: f64, encoder_forward_m: f64, turn_rad: f64) {
        if self.config.perfect_odometry {
            self.odometry.pose_in_odom = self.config.start.relative(&self.pose);
            self.odometry.distance_travelled_m += forward_m.abs();
            self.measured_motion.0 += forward_m;
            self.measured_motion.1 += turn_rad;
            return;
        }
        let half_base_m = self.config.profile.wheel_base_m / 2.0;
        let right_m = (encoder_forward_m + turn_rad * half_base_m) * self.bias.right_wheel_scale;
        let left_m = (encoder_forward_m - turn_rad * half_base_m) * self.bias.left_wheel_scale;
        let translation_m = (right_m + left_m) / 2.0;
        let rotation_rad = (right_m - left_m) / self.bias.believed_wheel_base_m;
        let [alpha1, alpha2, alpha3, alpha4] = self.config.odometry.alpha;
        let half_turn = rotation_rad / 2.0;
        // Each half turn carries half the step's rotational variance.
        let rotation_sigma =
            ((alpha1 * rotation_rad.abs() + alpha2 * translation_m.abs()) / 2.0).sqrt();
        let translation_sigma = (alpha3 * translation_m.abs() + alpha4 * rotation_rad.abs()).sqrt();
        let first_turn = half_turn + rotation_sigma * self.gaussian();
        let travelled = translation_m + translation_sigma * self.gaussian();
        let second_turn = half_turn + rotation_sigma * self.gaussian();
        let pose = &mut self.odometry.pose_in_odom;
        let heading = pose.theta_rad + first_turn;
        *pose = Pose2D::new(
            pose.x_m + travelled * heading.cos(),
            pose.y_m + travelled * heading.sin(),
            heading + second_turn,
        );
        self.odometry.distance_travelled_m += travelled.abs();
        self.measured_motion.0 += travelled;
        self.measured_motion.1 += first_turn + second_turn;
    }

    fn gaussian(&mut self) -> f64 {
        self.rng.sample(StandardNormal)
    }

    fn sense(&mut self, now: Stamp) {
        self.readings.stamp = now;
        self.readings.sonar = None;
        self.readings.infrared.clear();
        self.readings.odometry = None;
        self.readings.battery = None;
        let transducers = self.config.profile.sonar.len();
        if transducers > 0 {
            let index = (self.ticks % transducers as u64) as usize;
            let range_m = self.fire_sonar(index);
            self.readings.sonar = Some(RangeReading {
                index,
                range_m,
                stamp: now,
            });
        }
        self.readings.bumpers_changed = self.update_contact();
        let ring_due = self.ticks.is_multiple_of(3);
        self.readings.bumpers_due = ring_due;
        if ring_due {
            // Far from every wall no IR beam can reach one: skip the casting (a beam that
            // sees nothing draws no noise, so the run is the same either way).
            let clearance_m = self.clearance_at(self.pose.x_m, self.pose.y_m);
            let ring_blind = clearance_m > self.infrared_reach_m;
            for index in 0..self.config.profile.ir.len() {
                let range_m = if ring_blind {
                    None
                } else {
                    self.read_infrared(index)
                };
                self.readings.infrared.push(RangeReading {
                    index,
                    range_m,
                    stamp: now,
                });
            }
            self.odometry.stamp = now;
            self.readings.odometry = Some(self.odometry);
        }
        if now >= self.next_battery_at {
            let battery = self.config.battery;
            let hours = now.as_secs_f64() / 3600.0;
            self.readings.battery = Some(Battery {
                voltage_v: battery.full_voltage_v - battery.drain_v_per_hour * hours,
                stamp: now,
            });
            self.next_battery_at = now + battery.publish_period;
        }
    }

    /// One sonar transducer: the nearest echo over its cone that comes back.
    fn fire_sonar(&mut self, index: usize) -> Option<f64> {
        let transducer = self.config.profile.sonar[index];
        let spec = self.config.profile.sonar_spec;
        let model = self.config.sonar;
        let min_cosine = model.specular_limit_rad.cos();
        let mut nearest = nearest_echo(
            &self.world,
            &self.obstacles,
            &self.pose,
            (transducer.x_m, transducer.y_m),
            &self.sonar_rays[index],
            spec.max_range_m,
            min_cosine,
        );
        // Draws only for the effects that are on, so a model without them runs as before.
        let chance = |rng: &mut ChaCha8Rng, probability: f64| {
            probability > 0.0 && rng.random::<f64>() < probability
        };
        if chance(&mut self.rng, model.multipath_probability)
            && let Some(long_m) = long_return(
                &self.world,
                &self.pose,
                (transducer.x_m, transducer.y_m),
                &self.sonar_rays[index],
                spec.max_range_m,
                min_cosine,
            )
        {
            nearest = Some(nearest.map_or(long_m, |direct_m| direct_m.min(long_m)));
        }
        let own_echo_m = nearest;
        if chance(&mut self.rng, model.crosstalk_probability)
            && let Some(heard_m) = self.previous_echo_m
        {
            nearest = Some(nearest.map_or(heard_m, |own_m| own_m.min(heard_m)));
        }
        self.previous_echo_m = own_echo_m;
        let false_echo = self.rng.random::<f64>() < model.false_echo_probability;
        let range_m = if false_echo {
            Some(
                spec.min_range_m + (spec.max_range_m - spec.min_range_m) * self.rng.random::<f64>(),
            )
        } else {
            nearest.map(|range_m| {
                range_m + (model.noise_base_m + model.noise_fraction * range_m) * self.gaussian()
            })
        };
        range_m.filter(|range_m| (spec.min_range_m..=spec.max_range_m).contains(range_m))
    }

    fn read_infrared(&mut self, index: usize) -> Option<f64> {
        let transducer = self.config.profile.ir[index];
        let spec = self.config.profile.ir_spec;
        let model = self.config.infrared;
        let nearest = nearest_echo(
            &self.world,
            &self.obstacles,
            &self.pose,
            (transducer.x_m, transducer.y_m),
            &self.infrared_rays[index],
            spec.max_range_m,
            -1.0,
        )?;
        let range_m =
            nearest + (model.noise_base_m + model.noise_fraction * nearest) * self.gaussian();
        (spec.min_range_m..=spec.max_range_m)
            .contains(&range_m)
            .then_some(range_m)
    }

    /// Updates contact and bumpers from where the body now is; true if a bumper changed.
    fn update_contact(&mut self) -> bool {
        let profile = &self.config.profile;
        let contact = self.config.contact;
        let (x_m, y_m) = (self.pose.x_m, self.pose.y_m);
        if self.crowd.is_some() || !self.peers.is_empty() {
            let gap_m = self.obstacles.clearance(x_m, y_m) - profile.body_radius_m;
            if gap_m.is_finite() {
                self.closest_actor_m = Some(
                    self.closest_actor_m
                        .map_or(gap_m, |closest| closest.min(gap_m)),
                );
            }
        }
        let touching = self.clearance_at(x_m, y_m) < profile.body_radius_m + contact.margin_m;
        let touch_bearing = touching
            .then(|| self.away_from_obstacles(x_m, y_m))
            .flatten()
            .map(|(away_x, away_y)| {
                normalize_angle((-away_y).atan2(-away_x) - self.pose.theta_rad)
            });
        let mut changed = false;
        for (pressed, panel) in self.bumpers.iter_mut().zip(&profile.bumpers) {
            let now_pressed = touch_bearing.is_some_and(|bearing| {
                normalize_angle(bearing - panel.heading_rad).abs()
                    <= panel.half_width_rad + contact.half_arc_rad
            });
            changed |= now_pressed != *pressed;
            *pressed = now_pressed;
        }
        if touching && !self.in_contact {
            self.contacts += 1;
            tracing::debug!(x_m, y_m, contacts = self.contacts, "bumper contact");
        }
        self.in_contact = touching;
        changed
    }
}

/// The nearest surface over a beam's rays that sends the echo back (met with the cosine
/// of its incidence at least `min_cosine`). Each ray is cast only as far as the nearest
/// echo so far: nothing beyond it can change the answer.
fn nearest_echo(
    world: &World,
    obstacles: &Obstacles,
    robot: &Pose2D,
    transducer_in_robot: (f64, f64),
    rays_in_robot: &[(f64, f64)],
    max_range_m: f64,
    min_cosine: f64,
) -> Option<f64> {
    let (sin, cos) = robot.theta_rad.sin_cos();
    let (sensor_x, sensor_y) = robot.transform_point(transducer_in_robot.0, transducer_in_robot.1);
    let mut nearest: Option<f64> = None;
    for &(ray_x, ray_y) in rays_in_robot {
        let reach_m = nearest.unwrap_or(max_range_m);
        let direction = (cos * ray_x - sin * ray_y, sin * ray_x + cos * ray_y);
        let wall = world.cast_ray_along(sensor_x, sensor_y, direction.0, direction.1, reach_m);
        // Only the first surface along the ray can send the echo back.
        let first = if obstacles.is_empty() {
            wall
        } else {
            match (
                wall,
                obstacles.cast(sensor_x, sensor_y, direction.0, direction.1, reach_m),
            ) {
                (Some(wall), Some(moving)) => Some(if moving.0 < wall.0 { moving } else { wall }),
                (wall, moving) => wall.or(moving),
            }
        };
        if let Some((distance_m, cosine)) = first
            && cosine >= min_cosine
            && distance_m < reach_m
        {
            nearest = Some(distance_m);
        }
    }
    nearest
}

/// The shortest path over a beam's rays that a mirror-like wall turns away and a second
/// wall sends back (met within the specular limit): the reading a multipath echo gives.
fn long_return(
    world: &World,
    robot: &Pose2D,
    transducer_in_robot: (f64, f64),
    rays_in_robot: &[(f64, f64)],
    max_range_m: f64,
    min_cosine: f64,
) -> Option<f64> {
    let (sin, cos) = robot.theta_rad.sin_cos();
    let (sensor_x, sensor_y) = robot.transform_point(transducer_in_robot.0, transducer_in_robot.1);
    let back_off_m = world.resolution_m();
    let mut shortest: Option<f64> = None;
    for &(ray_x, ray_y) in rays_in_robot {
        let (dx, dy) = (cos * ray_x - sin * ray_y, sin * ray_x + cos * ray_y);
        let Some((first_m, cosine)) = world.cast_ray_along(sensor_x, sensor_y, dx, dy, max_range_m)
        else {
            continue;
        };
        if cosine >= min_cosine || first_m <= back_off_m {
            continue;
        }
        // The bounce leaves from just in front of the mirror, along the mirror image of
        // the ray about the wall's normal.
        let (bounce_x, bounce_y) = (
            sensor_x + dx * (first_m - back_off_m),
            sensor_y + dy * (first_m - back_off_m),
        );
        let Some((normal_x, normal_y)) = world.away_from_walls(bounce_x, bounce_y) else {
            continue;
        };
        let along_normal = dx * normal_x + dy * normal_y;
        let (out_x, out_y) = (
            dx - 2.0 * along_normal * normal_x,
            dy - 2.0 * along_normal * normal_y,
        );
        let reach_m = shortest.unwrap_or(max_range_m) - first_m;
        if reach_m <= 0.0 {
            continue;
        }
        if let Some((second_m, second_cosine)) =
            world.cast_ray_along(bounce_x, bounce_y, out_x, out_y, reach_m)
            && second_cosine >= min_cosine
        {
            shortest = Some(first_m + second_m);
        }
    }
    shortest
}

/// Each transducer's ray directions in the robot frame: `count` rays over `cone_rad`,
/// the outer two on its edges, listed from the axis outwards (the axis ray usually
/// finds the nearest echo, which shortens the rest).
fn beam_directions(
    transducers: &[mage_robot::TransducerPose],
    cone_rad: f64,
    count: usize,
) -> Vec<Vec<(f64, f64)>> {
    let mut offsets: Vec<f64> = if count <= 1 {
        vec![0.0; count]
    } else {
        let last = (count - 1) as f64;
        (0..count)
            .map(|k| -cone_rad / 2.0 + cone_rad * k as f64 / last)
            .collect()
    };
    offsets.sort_by(|a, b| a.abs().total_cmp(&b.abs()));
    transducers
        .iter()
        .map(|transducer| {
            offsets
                .iter()
                .map(|offset| {
                    let (sin, cos) = (transducer.heading_rad + offset).sin_cos();
                    (cos, sin)
                })
                .collect()
        })
        .collect()
}

fn validate(world: &World, config: &SimConfig) -> Result<(), SimError> {
    config.validate_models()?;
    let start = config.start;
    let clearance_m = world.clearance_at(start.x_m, start.y_m);
    let needed_m = config.profile.body_radius_m;
    if !(start.x_m.is_finite() && start.y_m.is_finite() && start.theta_rad.is_finite())
        || clearance_m.is_nan()
        || clearance_m < needed_m
    {
        return Err(SimError::StartInWall {
            world: world.name().to_owned(),
            x_m: start.x_m,
            y_m: start.y_m,
            clearance_m,
            needed_m,
        });
    }
    for kidnap in &config.kidnaps {
        let pose = kidnap.pose;
        let clearance_m = world.clearance_at(pose.x_m, pose.y_m);
        if !(pose.x_m.is_finite() && pose.y_m.is_finite() && pose.theta_rad.is_finite())
            || clearance_m.is_nan()
            || clearance_m < needed_m
        {
            return Err(SimError::KidnapInWall {
                world: world.name().to_owned(),
                at_s: kidnap.at.as_secs_f64(),
                x_m: pose.x_m,
                y_m: pose.y_m,
                clearance_m,
                needed_m,
            });
        }
    }
    Ok(())
}

impl SimConfig {
    /// Checks the profile and every model parameter (not the start, which needs the
    /// world).
    ///
    /// # Errors
    /// [`SimError::InvalidParameter`] naming the first bad one, or the profile's error.
    pub fn validate_models(&self) -> Result<(), SimError> {
        validate_models(self)
    }
}

fn validate_models(config: &SimConfig) -> Result<(), SimError> {
    config.profile.validate()?;
    let check = |name: &'static str, value: f64, ok: bool| {
        if ok && value.is_finite() {
            Ok(())
        } else {
            Err(SimError::InvalidParameter { name, value })
        }
    };
    let non_negative = |name, value: f64| check(name, value, value >= 0.0);
    let probability = |name, value: f64| check(name, value, (0.0..=1.0).contains(&value));
    check(
        "sonar.rays_per_cone",
        config.sonar.rays_per_cone as f64,
        (1..=1000).contains(&config.sonar.rays_per_cone),
    )?;
    check(
        "infrared.rays_per_beam",
        config.infrared.rays_per_beam as f64,
        (1..=1000).contains(&config.infrared.rays_per_beam),
    )?;
    // A tick shorter than a millisecond would be a simulator that never catches up.
    check(
        "sonar_ring_period_s",
        config.sonar_ring_period.as_secs_f64(),
        config.tick_period() >= Duration::from_millis(1),
    )?;
    non_negative("sonar.noise_base_m", config.sonar.noise_base_m)?;
    non_negative("sonar.noise_fraction", config.sonar.noise_fraction)?;
    non_negative("sonar.specular_limit_rad", config.sonar.specular_limit_rad)?;
    probability(
        "sonar.false_echo_probability",
        config.sonar.false_echo_probability,
    )?;
    probability(
        "sonar.multipath_probability",
        config.sonar.multipath_probability,
    )?;
    probability(
        "sonar.crosstalk_probability",
        config.sonar.crosstalk_probability,
    )?;
    non_negative("infrared.noise_base_m", config.infrared.noise_base_m)?;
    non_negative("infrared.noise_fraction", config.infrared.noise_fraction)?;
    non_negative(
        "odometry.wheel_diameter_error",
        config.odometry.wheel_diameter_error.abs(),
    )?;
    probability(
        "odometry.wheel_diameter_spread",
        config.odometry.wheel_diameter_spread,
    )?;
    probability(
        "odometry.wheelbase_error_max",
        config.odometry.wheelbase_error_max,
    )?;
    probability(
        "odometry.contact_slip_fraction",
        config.odometry.contact_slip_fraction,
    )?;
    for (name, alpha) in [
        "odometry.alpha1",
        "odometry.alpha2",
        "odometry.alpha3",
        "odometry.alpha4",
    ]
    .into_iter()
    .zip(config.odometry.alpha)
    {
        non_negative(name, alpha)?;
    }
    non_negative("battery.full_voltage_v", config.battery.full_voltage_v)?;
    non_negative("battery.drain_v_per_hour", config.battery.drain_v_per_hour)?;
    check(
        "battery.publish_period",
        config.battery.publish_period.as_secs_f64(),
        !config.battery.publish_period.is_zero(),
    )?;
    check(
        "sonar_ring_period",
        config.sonar_ring_period.as_secs_f64(),
        !config.sonar_ring_period.is_zero(),
    )?;
    non_negative("contact.margin_m", config.contact.margin_m)?;
    non_negative("contact.half_arc_rad", config.contact.half_arc_rad)?;
    Ok(())
}

#[cfg(test)]
#[path = "simulation_tests.rs"]
mod tests;
