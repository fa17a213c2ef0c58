//! # mage-reactive: the bottom layer
//!
//! The paper's bottom level (section 3.5) is "determined that nothing bad is going to
//! happen to this robot". It is stateless: every time a sensor reading arrives it takes the
//! latest ranges and the biases handed down by the middle layer and decides a
//! [`MotionCommand`]. It is the only layer that commands the motors, and it has the final
//! say: a bumper contact stops or backs the robot off whatever the biases say.
//!
//! ## Main types
//!
//! - [`MetaSensorLayout`] groups the ring's transducers into the paper's four meta-sensors
//!   (Figure 7): front, behind, left and right, each the five sonars facing that way, with
//!   the IR sensors filling the sonar's blind zone and the bumpers as the last resort.
//! - [`MetaSensors`] are the four clearances (metres from the body's edge) at one moment.
//! - [`ReactiveLayer`] holds the scale factors and the repulsion; [`ReactiveLayer::decide`]
//!   is the paper's two lines.
//! - [`run`] is the small task that calls `decide` at every new sensor reading.
//!
//! ## The two lines, and their signs
//!
//! ```text
//!   Tout = Tin − sa·f(Dfront) + sb·f(Dbehind)
//!   Rout = Rin − sc·f(Dright) + sd·f(Dleft)        (paper: rotation positive clockwise)
//! ```
//!
//! mage follows REP-103, where a positive rotation is counter-clockwise (to the left). An
//! obstacle on the right must turn the robot left, so in our convention the rotation line
//! reads `Rout = Rin + sc·f(Dright) − sd·f(Dleft)`: the paper's line with its rotation axis
//! flipped. One more term breaks the symmetry the paper's lines have in front of a wall
//! met head-on (where left and right cancel and the robot would stall until the boredom
//! schema fires): `se·f(Dfront)` turns the robot toward the more open side, left on a tie.
//!
//! ## Two refinements of the paper's lines
//!
//! - **Only what is in the way blocks the way.** The front and behind meta-sensors count an
//!   echo only if it lies in the band the body sweeps driving straight (the body's width
//!   plus [`PATH_MARGIN_M`] each side); an echo beside the path still pushes the robot
//!   sideways through the left or right meta-sensor. Without this a door frame seen by the
//!   diagonal sonars stops the robot in front of every doorway.
//! - **No bias, no motion.** When the middle layer asks for nothing (the planner's survey
//!   mode: "sit still and look for landmarks"), the robot stands still unless something
//!   comes within `keep_out_m`; sonar noise alone must not make it drift.
//!
//! ## The repulsion `f`
//!
//! `f(d) = clamp((d_influence − d) / (d_influence − d_contact), 0, 1)`: nothing beyond the
//! influence distance, growing linearly to 1 at contact. Linear because the force then
//! balances a constant bias at a predictable clearance (`Tin = sa·f(d)`), which makes the
//! scale factors easy to tune: with the defaults a wander bias of 0.25 m/s settles half a
//! metre from a wall ahead while the front term turns the robot away.
//!
//! ## Where it sits
//!
//! ```text
//!   RobotState (watch) ──▶ run ──decide──▶ MotionCommand (watch) ──▶ base driver
//!   MotorBias  (watch) ──┘
//! ```

use mage_robot::{
    MotionCommand, MotionLimits, MotorBias, Odometry, RangeReading, RobotProfile, RobotState,
    RunClock, Stamp, StreamState, normalize_angle,
};
use serde::{Deserialize, Serialize};
use std::f64::consts::{FRAC_PI_2, PI};
use std::time::Duration;
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

/// A bias older than this counts as zero (the middle layer has stopped talking).
pub const BIAS_TIMEOUT: Duration = Duration::from_secs(1);

/// A range reading older than this is ignored: the sonar ring refreshes every half
/// second, so a reading twice that old belongs to a pose the robot has left.
pub const READING_MAX_AGE: Duration = Duration::from_secs(1);

/// How much wider than the body the band is in which an echo ahead (or behind) blocks the
/// way. Echoes outside it still push the robot sideways through the left and right
/// meta-sensors. 15 cm: when the Magellan Pro's body was (wrongly) 5 cm wider than its
/// sonar ring, 10 cm gave a band 0.35 m each side of the path; with the body on the ring
/// the same band needs 15 cm. In three 20-minute runs of the `lab` the simulated robot met
/// the walls 25 times with the wider body, 70 times on the ring with 10 cm, 19 with 15 cm.
pub const PATH_MARGIN_M: f64 = 0.15;

/// The four directions of the meta-sensors, as body-frame headings.
const DIRECTIONS_RAD: [f64; 4] = [0.0, FRAC_PI_2, PI, -FRAC_PI_2];

/// The clearance, in metres from the body's edge, seen by each meta-sensor. `f64::INFINITY`
/// where nothing was seen.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MetaSensors {
    pub front_m: f64,
    pub left_m: f64,
    pub behind_m: f64,
    pub right_m: f64,
    /// Which meta-sensors have a pressed bumper: front, left, behind, right.
    pub bumped: [bool; 4],
}

impl MetaSensors {
    /// Nothing seen anywhere.
    #[must_use]
    pub const fn clear() -> Self {
        Self {
            front_m: f64::INFINITY,
            left_m: f64::INFINITY,
            behind_m: f64::INFINITY,
            right_m: f64::INFINITY,
            bumped: [false; 4],
        }
    }

    fn by_direction_mut(&mut self, direction: usize) -> &mut f64 {
        match direction {
            0 => &mut self.front_m,
            1 => &mut self.left_m,
            2 => &mut self.behind_m,
            _ => &mut self.right_m,
        }
    }
}

/// Which transducers feed which meta-sensor, and where each sits, precomputed from a
/// profile. A transducer facing a diagonal feeds both neighbouring meta-sensors, so each
/// meta-sensor of the 16-transducer Magellan ring sees five sonars, as in the paper.
#[derive(Debug, Clone, PartialEq)]
pub struct MetaSensorLayout {
    sonar: Vec<Transducer>,
    ir: Vec<Transducer>,
    bumper_groups: Vec<Vec<usize>>,
    body_radius_m: f64,
}

#[derive(Debug, Clone, PartialEq)]
struct Transducer {
    x_m: f64,
    y_m: f64,
    heading_rad: f64,
    groups: Vec<usize>,
}

impl MetaSensorLayout {
    /// Groups the profile's transducers: a transducer feeds every direction within 46° of
    /// its heading (45° plus a little slack for rounding), a bumper panel the direction
    /// nearest its centre and any within 46°.
    #[must_use]
    pub fn for_profile(profile: &RobotProfile) -> Self {
        let half_window = 46.0_f64.to_radians();
        let groups_of = |heading_rad: f64| -> Vec<usize> {
            DIRECTIONS_RAD
                .iter()
                .enumerate()
                .filter(|(_, direction)| {
                    normalize_angle(heading_rad - **direction).abs() <= half_window
                })
                .map(|(index, _)| index)
                .collect()
        };
        let transducers = |poses: &[mage_robot::TransducerPose]| {
            poses
                .iter()
                .map(|pose| Transducer {
                    x_m: pose.x_m,
                    y_m: pose.y_m,
                    heading_rad: pose.heading_rad,
                    groups: groups_of(pose.heading_rad),
                })
                .collect::<Vec<_>>()
        };
        Self {
            sonar: transducers(&profile.sonar),
            ir: transducers(&profile.ir),
            bumper_groups: profile
                .bumpers
                .iter()
                .map(|panel| groups_of(panel.heading_rad))
                .collect(),
            body_radius_m: profile.body_radius_m,
        }
    }

    /// The sonar indices feeding a direction (0 front, 1 left, 2 behind, 3 right).
    #[must_use]
    pub fn sonar_group(&self, direction: usize) -> Vec<usize> {
        self.sonar
            .iter()
            .enumerate()
            .filter(|(_, transducer)| transducer.groups.contains(&direction))
            .map(|(index, _)| index)
            .collect()
    }

    /// The four clearances of the latest readings at `now`.
    #[must_use]
    pub fn measure(&self, state: &RobotState, now: Stamp) -> MetaSensors {
        let mut sensors = MetaSensors::clear();
        let mut enter = |layout: &[Transducer], readings: &[Option<RangeReading>]| {
            for reading in readings.iter().flatten() {
                let Some(transducer) = layout.get(reading.index) else {
                    continue;
                };
                let Some(range_m) = reading.range_m else {
                    continue;
                };
                if now.saturating_sub(reading.stamp) > READING_MAX_AGE || !range_m.is_finite() {
                    continue;
                }
                let clearance_m = self.clearance_m(transducer, range_m);
                let in_path = self.in_swept_path(transducer, range_m);
                for &direction in &transducer.groups {
                    // Ahead and behind, only what lies in the robot's path blocks it: a
                    // door frame beside the path must not stop it in the doorway.
                    let along_path = direction == 0 || direction == 2;
                    if along_path && !in_path {
                        continue;
                    }
                    let slot = sensors.by_direction_mut(direction);
                    *slot = slot.min(clearance_m);
                }
            }
        };
        enter(&self.sonar, &state.sonar);
        enter(&self.ir, &state.ir);
        for bumper in state.bumpers.iter().flatten() {
            if !bumper.pressed {
                continue;
            }
            for &direction in self.bumper_groups.get(bumper.index).into_iter().flatten() {
                sensors.bumped[direction] = true;
                *sensors.by_direction_mut(direction) = 0.0;
            }
        }
        sensors
    }

    /// True if the echo lies in the band the body sweeps when it drives straight, widened
    /// by [`PATH_MARGIN_M`] on each side.
    fn in_swept_path(&self, transducer: &Transducer, range_m: f64) -> bool {
        let echo_y = transducer.y_m + transducer.heading_rad.sin() * range_m;
        echo_y.abs() <= self.body_radius_m + PATH_MARGIN_M
    }

    /// How far the echo lies from the body's edge: the echo point is the transducer's
    /// position plus the range along its heading.
    fn clearance_m(&self, transducer: &Transducer, range_m: f64) -> f64 {
        let (sin, cos) = transducer.heading_rad.sin_cos();
        let echo_x = transducer.x_m + cos * range_m;
        let echo_y = transducer.y_m + sin * range_m;
        (echo_x.hypot(echo_y) - self.body_radius_m).max(0.0)
    }
}

/// The scale factors and the repulsion of the two lines.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ReactiveParameters {
    /// `sa`: how hard an obstacle ahead slows (and, close enough, reverses) the robot, m/s.
    pub front_translate_m_per_s: f64,
    /// `sb`: how hard an obstacle behind pushes the robot forward, m/s.
    pub behind_translate_m_per_s: f64,
    /// `sc`: how hard an obstacle on the right turns the robot left, rad/s.
    pub right_rotate_rad_per_s: f64,
    /// `sd`: how hard an obstacle on the left turns the robot right, rad/s.
    pub left_rotate_rad_per_s: f64,
    /// `se`: how hard an obstacle ahead turns the robot toward the more open side, rad/s.
    pub front_rotate_rad_per_s: f64,
    /// Clearance beyond which an obstacle exerts no force.
    pub influence_m: f64,
    /// Clearance at which the force is full.
    pub contact_m: f64,
    /// With no bias from above, the robot stands still unless something comes nearer
    /// than this (then the two lines push it away).
    pub keep_out_m: f64,
    /// Speed at which a bumper contact backs the robot off.
    pub bump_backoff_m_per_s: f64,
}

impl Default for ReactiveParameters {
    fn default() -> Self {
        Self {
            front_translate_m_per_s: 0.5,
            behind_translate_m_per_s: 0.3,
            right_rotate_rad_per_s: 0.9,
            left_rotate_rad_per_s: 0.9,
            front_rotate_rad_per_s: 1.0,
            influence_m: 0.9,
            contact_m: 0.0,
            keep_out_m: 0.15,
            bump_backoff_m_per_s: 0.1,
        }
    }
}

/// What the bottom layer decided, with the reason a user would want to see.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Decision {
    /// The two lines, obeying the biases as far as the obstacles allow.
    Avoid,
    /// No bias from above and nothing too near: standing still.
    Idle,
    /// A bumper is pressed: backing off, whatever the biases say.
    BumperOverride,
    /// The driver's link is stale or no sensor has reported: stop.
    Blind,
    /// The driver says the sonar or the odometry stream is silent: stop, whatever the IR
    /// says, until it is back. The sonar is the one sensor that sees every direction
    /// beyond the IR's half metre, and without odometry nothing can tell whether the base
    /// follows.
    StreamSilent,
}

/// The bottom layer: stateless, a function of the latest readings and biases.
#[derive(Debug, Clone, PartialEq)]
pub struct ReactiveLayer {
    layout: MetaSensorLayout,
    limits: MotionLimits,
    parameters: ReactiveParameters,
}

impl ReactiveLayer {
    #[must_use]
    pub fn new(profile: &RobotProfile, parameters: ReactiveParameters) -> Self {
        Self {
            layout: MetaSensorLayout::for_profile(profile),
            limits: profile.limits,
            parameters,
        }
    }

    #[must_use]
    pub fn layout(&self) -> &MetaSensorLayout {
        &self.layout
    }

    #[must_use]
    pub fn parameters(&self) -> &ReactiveParameters {
        &self.parameters
    }

    /// The repulsion `f(d)`: 0 beyond the influence distance, 1 at contact.
    #[must_use]
    pub fn repulsion(&self, clearance_m: f64) -> f64 {
        let span = (self.parameters.influence_m - self.parameters.contact_m).max(f64::EPSILON);
        ((self.parameters.influence_m - clearance_m) / span).clamp(0.0, 1.0)
    }

    /// The paper's two lines: the command for the latest state and bias at `now`.
    #[must_use]
    pub fn decide(
        &self,
        state: &RobotState,
        bias: Option<&MotorBias>,
        now: Stamp,
    ) -> (MotionCommand, Decision) {
        let any_sensor = state
            .sonar
            .iter()
            .chain(state.ir.iter())
            .any(Option::is_some);
        if state.base_link.stale || !any_sensor {
            return (MotionCommand::stop(now), Decision::Blind);
        }
        if state.streams.sonar.state == StreamState::Silent
            || state.streams.odometry.state == StreamState::Silent
        {
            return (MotionCommand::stop(now), Decision::StreamSilent);
        }
        let (translate_in, rotate_in) = match bias {
            Some(bias) if now.saturating_sub(bias.produced_at) <= BIAS_TIMEOUT => {
                (bias.translate_m_per_s, bias.rotate_rad_per_s)
            }
            _ => (0.0, 0.0),
        };
        let sensors = self.layout.measure(state, now);
        let parameters = &self.parameters;
        let front = self.repulsion(sensors.front_m);
        let behind = self.repulsion(sensors.behind_m);
        let left = self.repulsion(sensors.left_m);
        let right = self.repulsion(sensors.right_m);
        let open_side = if sensors.left_m >= sensors.right_m {
            1.0
        } else {
            -1.0
        };

        if sensors.bumped.iter().any(|&bumped| bumped) {
            let [front_bumped, left_bumped, behind_bumped, right_bumped] = sensors.bumped;
            let translate = match (front_bumped, behind_bumped) {
                (true, false) => -parameters.bump_backoff_m_per_s,
                (false, true) => parameters.bump_backoff_m_per_s,
                _ => 0.0,
            };
            let rotate = match (left_bumped, right_bumped) {
                (true, false) => -parameters.left_rotate_rad_per_s,
                (false, true) => parameters.right_rotate_rad_per_s,
                _ if front_bumped => open_side * parameters.front_rotate_rad_per_s,
                _ => 0.0,
            };
            return (
                self.clamped(translate, rotate, now),
                Decision::BumperOverride,
            );
        }

        let nearest_m = sensors
            .front_m
            .min(sensors.behind_m)
            .min(sensors.left_m)
            .min(sensors.right_m);
        if translate_in == 0.0 && rotate_in == 0.0 && nearest_m >= parameters.keep_out_m {
            return (MotionCommand::stop(now), Decision::Idle);
        }
        let translate = translate_in - parameters.front_translate_m_per_s * front
            + parameters.behind_translate_m_per_s * behind;
        let rotate = rotate_in + parameters.right_rotate_rad_per_s * right
            - parameters.left_rotate_rad_per_s * left
            + open_side * parameters.front_rotate_rad_per_s * front;
        (self.clamped(translate, rotate, now), Decision::Avoid)
    }

    fn clamped(&self, translate: f64, rotate: f64, now: Stamp) -> MotionCommand {
        let max_translate = self.limits.max_translate_m_per_s;
        let max_rotate = self.limits.max_rotate_rad_per_s;
        let finite_or_zero = |value: f64| if value.is_finite() { value } else { 0.0 };
        MotionCommand {
            translate_m_per_s: finite_or_zero(translate).clamp(-max_translate, max_translate),
            rotate_rad_per_s: finite_or_zero(rotate).clamp(-max_rotate, max_rotate),
            issued_at: now,
        }
    }
}

/// Counts of what the bottom layer decided over a run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ReactiveReport {
    pub decisions: u64,
    pub bumper_overrides: u64,
    pub blind_stops: u64,
    /// Decisions that stopped because the sonar or the odometry stream was silent.
    #[serde(default)]
    pub silent_stops: u64,
    /// Times the base did not follow a commanded motion (each a fault and a pause).
    #[serde(default)]
    pub unfollowed_faults: u64,
}

/// Smaller commands than these are not expected to show in the odometry: the reactive
/// layer's own balance of forces hovers there, and a base may not move for them at all.
const FOLLOW_MIN_TRANSLATE_M_PER_S: f64 = 0.05;
const FOLLOW_MIN_ROTATE_RAD_PER_S: f64 = 0.15;
/// The least odometry change that counts as following: well above the encoders'
/// resolution, well below what a creep covers in `unfollowed_motion_s`.
const FOLLOW_MOVED_M: f64 = 0.01;
const FOLLOW_TURNED_RAD: f64 = 0.02;

/// Watches that the base follows what the layer commands: the odometry must change while
/// motion is commanded. Bumper contacts do not count (the bumper override backs the
/// robot off anyway, and a pressed panel explains a still base).
#[derive(Debug, Clone, PartialEq)]
pub struct FollowWatch {
    limit: Duration,
    /// Since when motion has been commanded without the odometry moving, and the pose it
    /// had then.
    still_since: Option<(Stamp, mage_robot::Pose2D)>,
    /// A fault holds the motors until then.
    hold_until: Option<Stamp>,
}

/// What [`FollowWatch::check`] says of a command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FollowVerdict {
    /// Send it.
    Follows,
    /// The base has not followed for the profile's time: a new fault; stop.
    Fault,
    /// Inside the pause after a fault: stop.
    Holding,
}

impl FollowWatch {
    #[must_use]
    pub fn new(limits: &MotionLimits) -> Self {
        let limit_s = if limits.unfollowed_motion_s.is_finite() && limits.unfollowed_motion_s > 0.0
        {
            limits.unfollowed_motion_s
        } else {
            MotionLimits::DEFAULT_UNFOLLOWED_MOTION_S
        };
        Self {
            limit: Duration::from_secs_f64(limit_s),
            still_since: None,
            hold_until: None,
        }
    }

    /// Judges `command`, decided at `now` from a state with this odometry.
    pub fn check(
        &mut self,
        command: &MotionCommand,
        odometry: Option<&Odometry>,
        bumped: bool,
        now: Stamp,
    ) -> FollowVerdict {
        if let Some(until) = self.hold_until {
            if now < until {
                return FollowVerdict::Holding;
            }
            self.hold_until = None;
        }
        let commanding = command.translate_m_per_s.abs() >= FOLLOW_MIN_TRANSLATE_M_PER_S
            || command.rotate_rad_per_s.abs() >= FOLLOW_MIN_ROTATE_RAD_PER_S;
        let Some(odometry) = odometry.filter(|_| commanding && !bumped) else {
            self.still_since = None;
            return FollowVerdict::Follows;
        };
        let pose = odometry.pose_in_odom;
        match self.still_since {
            None => self.still_since = Some((now, pose)),
            Some((since, anchor)) => {
                let moved = (pose.x_m - anchor.x_m).hypot(pose.y_m - anchor.y_m) >= FOLLOW_MOVED_M
                    || normalize_angle(pose.theta_rad - anchor.theta_rad).abs()
                        >= FOLLOW_TURNED_RAD;
                if moved {
                    self.still_since = Some((now, pose));
                } else if now.saturating_sub(since) >= self.limit {
                    self.still_since = None;
                    self.hold_until = Some(now + self.limit);
                    return FollowVerdict::Fault;
                }
            }
        }
        FollowVerdict::Follows
    }
}

/// The bottom layer's task: at every new state and every new bias, decide and send a
/// command (a new bias is acted on at once, not at the next reading). On shutdown, or
/// when the state channel closes, it sends a stop and returns its counts.
pub async fn run(
    mut state: watch::Receiver<RobotState>,
    mut biases: watch::Receiver<Option<MotorBias>>,
    commands: watch::Sender<Option<MotionCommand>>,
    clock: RunClock,
    layer: ReactiveLayer,
    shutdown: CancellationToken,
) -> ReactiveReport {
    let mut report = ReactiveReport::default();
    let mut follow = FollowWatch::new(&layer.limits);
    let mut biases_open = true;
    loop {
        tokio::select! {
            biased;
            () = shutdown.cancelled() => break,
            changed = state.changed() => {
                if changed.is_err() {
                    break;
                }
            }
            changed = biases.changed(), if biases_open => {
                if changed.is_err() {
                    // The middle layer has gone: its last bias times out on its own.
                    biases_open = false;
                    continue;
                }
            }
        }
        let now = clock.now();
        let bias = *biases.borrow_and_update();
        let current = state.borrow_and_update();
        let (mut command, decision) = layer.decide(&current, bias.as_ref(), now);
        report.decisions += 1;
        match decision {
            Decision::Avoid | Decision::Idle => {}
            Decision::BumperOverride => report.bumper_overrides += 1,
            Decision::Blind => report.blind_stops += 1,
            Decision::StreamSilent => report.silent_stops += 1,
        }
        let bumped = current.any_bumper_pressed();
        match follow.check(&command, current.odometry.as_ref(), bumped, now) {
            FollowVerdict::Follows => {}
            FollowVerdict::Fault => {
                report.unfollowed_faults += 1;
                tracing::warn!(
                    translate_m_per_s = command.translate_m_per_s,
                    rotate_rad_per_s = command.rotate_rad_per_s,
                    brake_engaged = ?current.brake_engaged,
                    "the base does not follow the commanded motion: stopping for a while"
                );
                command = MotionCommand::stop(now);
            }
            FollowVerdict::Holding => command = MotionCommand::stop(now),
        }
        drop(current);
        commands.send_replace(Some(command));
    }
    commands.send_replace(Some(MotionCommand::stop(clock.now())));
    report
}

#[cfg(test)]
mod tests;
