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
//! - [`MetaSensors`] are the four forces (the `f` of the two lines) and the four nearest
//!   clearances (metres from the body's edge) at one moment.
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
//! - **What is in the way blocks the way, as far as it is in the way.** A sonar reports the
//!   nearest echo anywhere in its 55° cone, so an echo says only that something lies on
//!   the arc of that radius across the cone. The front and behind meta-sensors are the
//!   paper's five sonars a direction, each echo counting by the share of its arc that lies
//!   ahead (or behind) inside the band the body sweeps driving straight (the body's width
//!   plus [`PATH_MARGIN_M`] each side): `force = max over the five of share·f(d)`. The share
//!   is continuous in the range and the bearing, so the force grows smoothly as an obstacle
//!   moves into the path, with no jump when it crosses the band's edge; a wall met head-on
//!   fills the straight-ahead sonar's arc (share 1, the paper's minimum of five); the
//!   frames of a doorway, seen by the diagonal sonars at the far edge of their cones, fill
//!   a few per cent of it, so the robot drives through. An echo still pushes the robot
//!   sideways in full through the left or right meta-sensor (the paper's minimum of five:
//!   there is no swept band for a turn on the spot).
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
/// the walls 25 times with the wider body, 70 times on the ring with 10 cm, 19 with 15 cm
/// (all under the earlier rule that counted an echo in full when the point on its sonar's
/// axis lay in the band). With the arc's share, six 20-minute runs of seeds 1–6: 64 contacts
/// in the `lab` against 62 under the earlier rule, none in `hicks` with either, and the
/// mean coverage up from 0.81 to 0.88 (`lab`) and from 0.69 to 0.71 (`hicks`), the robot
/// now passing doorways it used to turn back from.
pub const PATH_MARGIN_M: f64 = 0.15;

/// The four directions of the meta-sensors, as body-frame headings.
const DIRECTIONS_RAD: [f64; 4] = [0.0, FRAC_PI_2, PI, -FRAC_PI_2];

/// What each meta-sensor sees at one moment, in the order front, left, behind, right.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MetaSensors {
    /// The force of each direction, in [0, 1]: the largest `share·f(d)` of its echoes
    /// (1 at contact or with a pressed bumper, 0 when nothing is in the way).
    pub force: [f64; 4],
    /// The nearest clearance, in metres from the body's edge, of the echoes counted for
    /// each direction (any share above zero); `f64::INFINITY` where nothing was counted.
    pub clearance_m: [f64; 4],
    /// Which meta-sensors have a pressed bumper.
    pub bumped: [bool; 4],
}

/// Indices into [`MetaSensors`]' arrays, and the `direction` of
/// [`MetaSensorLayout::sonar_group`].
pub const FRONT: usize = 0;
pub const LEFT: usize = 1;
pub const BEHIND: usize = 2;
pub const RIGHT: usize = 3;

impl MetaSensors {
    /// Nothing seen anywhere.
    #[must_use]
    pub const fn clear() -> Self {
        Self {
            force: [0.0; 4],
            clearance_m: [f64::INFINITY; 4],
            bumped: [false; 4],
        }
    }

    /// The nearest clearance of any direction.
    #[must_use]
    pub fn nearest_m(&self) -> f64 {
        self.clearance_m
            .iter()
            .copied()
            .fold(f64::INFINITY, f64::min)
    }
}

/// Which transducers feed which meta-sensor, and where each sits, precomputed from a
/// profile. A transducer facing a diagonal feeds both neighbouring meta-sensors, so each
/// meta-sensor of the 16-transducer Magellan ring sees five sonars, as in the paper.
#[derive(Debug, Clone, PartialEq)]
pub struct MetaSensorLayout {
    sonar: Vec<Transducer>,
    ir: Vec<Transducer>,
    /// Half the opening angle of each kind's beam: the arc an echo may have come from.
    sonar_half_cone_rad: f64,
    ir_half_cone_rad: f64,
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
            sonar_half_cone_rad: profile.sonar_spec.cone_rad / 2.0,
            ir_half_cone_rad: profile.ir_spec.cone_rad / 2.0,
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

    /// What the four meta-sensors see in the latest readings at `now`, with `repulsion`
    /// the `f` that turns a clearance into a force.
    #[must_use]
    pub fn measure(
        &self,
        state: &RobotState,
        now: Stamp,
        repulsion: impl Fn(f64) -> f64,
    ) -> MetaSensors {
        let mut sensors = MetaSensors::clear();
        let mut enter =
            |layout: &[Transducer], half_cone_rad: f64, readings: &[Option<RangeReading>]| {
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
                    let force = repulsion(clearance_m);
                    for &direction in &transducer.groups {
                        let share = if direction == FRONT || direction == BEHIND {
                            self.share_in_path(transducer, range_m, half_cone_rad, direction)
                        } else {
                            1.0
                        };
                        if share <= 0.0 {
                            continue;
                        }
                        sensors.force[direction] = sensors.force[direction].max(share * force);
                        sensors.clearance_m[direction] =
                            sensors.clearance_m[direction].min(clearance_m);
                    }
                }
            };
        enter(&self.sonar, self.sonar_half_cone_rad, &state.sonar);
        enter(&self.ir, self.ir_half_cone_rad, &state.ir);
        for bumper in state.bumpers.iter().flatten() {
            if !bumper.pressed {
                continue;
            }
            for &direction in self.bumper_groups.get(bumper.index).into_iter().flatten() {
                sensors.bumped[direction] = true;
                sensors.force[direction] = 1.0;
                sensors.clearance_m[direction] = 0.0;
            }
        }
        sensors
    }

    /// The share of an echo's arc (the points at `range_m` across the beam, each bearing
    /// taken as equally likely) that lies ahead of the body (`FRONT`) or behind it
    /// (`BEHIND`) inside the band the body sweeps driving straight, widened by
    /// [`PATH_MARGIN_M`] on each side.
    fn share_in_path(
        &self,
        transducer: &Transducer,
        range_m: f64,
        half_cone_rad: f64,
        direction: usize,
    ) -> f64 {
        // Behind is ahead for the robot turned half round.
        let (y_m, heading_rad) = if direction == BEHIND {
            (
                -transducer.y_m,
                normalize_angle(transducer.heading_rad + PI),
            )
        } else {
            (transducer.y_m, transducer.heading_rad)
        };
        let half_band_m = self.body_radius_m + PATH_MARGIN_M;
        let range_m = range_m.max(1e-6);
        // Only the forward half-plane of bearings is ahead; on it the lateral offset
        // `y + r·sin φ` grows with φ, so the band is one interval of bearings.
        let bearing_in_band =
            |lateral_m: f64| ((lateral_m - y_m) / range_m).clamp(-1.0, 1.0).asin();
        let low = (heading_rad - half_cone_rad)
            .max(-FRAC_PI_2)
            .max(bearing_in_band(-half_band_m));
        let high = (heading_rad + half_cone_rad)
            .min(FRAC_PI_2)
            .min(bearing_in_band(half_band_m));
        ((high - low) / (2.0 * half_cone_rad).max(f64::EPSILON)).clamp(0.0, 1.0)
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

    /// What the meta-sensors see at `now`, with this layer's repulsion.
    #[must_use]
    pub fn measure(&self, state: &RobotState, now: Stamp) -> MetaSensors {
        self.layout
            .measure(state, now, |clearance_m| self.repulsion(clearance_m))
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
        let sensors = self.measure(state, now);
        let parameters = &self.parameters;
        let [front, left, behind, right] = sensors.force;
        let open_side = if sensors.clearance_m[LEFT] >= sensors.clearance_m[RIGHT] {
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

        let nearest_m = sensors.nearest_m();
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
