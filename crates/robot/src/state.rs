//! The state vector: the latest of every reading.

use crate::profile::{JoystickScale, RobotProfile};
use crate::readings::{
    Battery, BumperReading, CameraFrame, DispenserReport, HeadState, LaidRing, Odometry,
    RangeReading,
};
use crate::time::Stamp;
use serde::{Deserialize, Serialize};

/// The base controller's on-board joystick, as its last JSTK_GET_STATE reply said
/// (rflex.md §3.3): the raw axes and buttons, stamped when the reply arrived. The axes'
/// range is not documented; the profile's [`JoystickScale`] says how to read them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct JoystickReading {
    /// Left–right, raw (Player turns it into rotation).
    pub x_raw: i32,
    /// Forward–back, raw (Player turns it into translation, positive forward).
    pub y_raw: i32,
    /// One bit a button; bit 0 is the trigger.
    pub buttons: u8,
    /// When the reply arrived.
    pub at: Stamp,
}

impl JoystickReading {
    /// The trigger (button bit 0) is held: Player acts on the stick only then, as a
    /// dead-man switch (rflex.md §3.3).
    #[must_use]
    pub fn trigger_held(&self) -> bool {
        self.buttons & 0x01 != 0
    }

    /// The stick's deflection as (forward, counter-clockwise), each in −1 ..= 1 of full
    /// scale: y forward, and x turned by the scale's rotation sign into REP-103's
    /// counter-clockwise positive. Whether the trigger is held is the caller's to check.
    #[must_use]
    pub fn deflection(&self, scale: &JoystickScale) -> (f64, f64) {
        let fraction = |raw: i32| {
            let value = f64::from(raw) / scale.full_scale_raw;
            if value.is_finite() {
                value.clamp(-1.0, 1.0)
            } else {
                0.0
            }
        };
        let right = fraction(self.x_raw);
        let counter_clockwise = if scale.rotation_sign < 0.0 {
            -right
        } else {
            right
        };
        (fraction(self.y_raw), counter_clockwise)
    }
}

/// Whether a stream of readings keeps its pace.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StreamState {
    /// Not judged: the stream has not begun, or its source does not say (the simulator,
    /// event-driven bumpers).
    #[default]
    Unknown,
    /// Within its expected period.
    Fresh,
    /// Past 1.5 expected periods without a report.
    Late,
    /// Past three expected periods: the driver asks for the stream again, and the layers
    /// must not trust what it last said.
    Silent,
}

/// One stream's health: its state, when it last reported, and the gaps it had.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct StreamHealth {
    pub state: StreamState,
    pub last_at: Option<Stamp>,
    /// Times the stream went silent.
    pub gaps: u64,
    /// The longest time without a report, seconds.
    pub longest_gap_s: f64,
    /// Times the driver asked for the stream again.
    pub rerequests: u64,
    /// Reports that arrived (a rate is the change over a time; recordings made before
    /// it read as 0).
    #[serde(default)]
    pub reports: u64,
}

/// The health of each of a base's streams (rflex.md §4: each is asked for on its own).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct StreamsHealth {
    pub odometry: StreamHealth,
    pub sonar: StreamHealth,
    pub ir: StreamHealth,
    pub bumpers: StreamHealth,
    /// The controller's status replies (battery, brake).
    pub status: StreamHealth,
}

impl StreamsHealth {
    /// The streams with their names, for reports.
    #[must_use]
    pub fn named(&self) -> [(&'static str, &StreamHealth); 5] {
        [
            ("odometry", &self.odometry),
            ("sonar", &self.sonar),
            ("ir", &self.ir),
            ("bumpers", &self.bumpers),
            ("status", &self.status),
        ]
    }
}

/// The health of a driver's link, with the counters a user wants to see when a serial
/// line misbehaves. A stale link makes the reactive layer stop the motors.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct LinkHealth {
    /// False while the driver has no working link (the port vanished, nothing answers).
    pub connected: bool,
    /// True when readings can no longer be trusted to be current.
    pub stale: bool,
    pub frames_ok: u64,
    pub frames_bad_checksum: u64,
    pub frames_truncated: u64,
    pub garbage_bytes: u64,
    pub implausible_jumps: u64,
    pub reconnects: u64,
    /// Good frames whose length does not fit what they claim to be (a firmware's report
    /// of another size), dropped.
    #[serde(default)]
    pub frames_bad_length: u64,
    /// Good frames of a port and opcode the driver does not know, dropped.
    #[serde(default)]
    pub frames_unknown: u64,
    /// What the line carries, bytes a second (0: not a serial line's driver).
    #[serde(default)]
    pub line_capacity_bytes_per_s: u32,
    /// What the streams the driver asked for take, bytes a second, after it slowed them
    /// to fit a slow line; above the capacity the controller must drop reports.
    #[serde(default)]
    pub line_demand_bytes_per_s: u32,
}

/// The latest of every reading (paper section 3.2: "new readings simply overwrote old
/// information so that the state vector always contained the closest approximation
/// possible to the current state of the robot").
///
/// Ring sensors are indexed by transducer, in the order of the robot profile. A slot is
/// `None` until its sensor first reports. Every reading carries its own stamp, so a reader
/// that polls the state can tell which readings are new since it last looked.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RobotState {
    pub sonar: Vec<Option<RangeReading>>,
    pub ir: Vec<Option<RangeReading>>,
    pub bumpers: Vec<Option<BumperReading>>,
    pub odometry: Option<Odometry>,
    pub battery: Option<Battery>,
    pub head: Option<HeadState>,
    pub camera: Option<CameraFrame>,
    /// Whether the base's brake is engaged, as its controller last said (`None`: unknown).
    pub brake_engaged: Option<bool>,
    /// Whether each of the base's streams keeps its pace.
    pub streams: StreamsHealth,
    /// The ring dispenser's report; `None` where the robot has no dispenser.
    pub dispenser: Option<DispenserReport>,
    /// The base controller's on-board joystick, as last polled; `None` where no joystick
    /// is polled (and until the first reply). A reader acting on its trigger checks the
    /// reading's `at` and the link's health: a lost link leaves the last reading here.
    pub joystick: Option<JoystickReading>,
    /// The base driver's link.
    pub base_link: LinkHealth,
    /// The camera head's link (stays default where there is no head).
    pub head_link: LinkHealth,
    /// When any driver last published.
    pub updated_at: Stamp,
}

impl RobotState {
    /// An empty state with one slot per transducer of the profile.
    #[must_use]
    pub fn for_profile(profile: &RobotProfile) -> Self {
        Self {
            sonar: vec![None; profile.sonar.len()],
            ir: vec![None; profile.ir.len()],
            bumpers: vec![None; profile.bumpers.len()],
            ..Self::default()
        }
    }

    /// True if any bumper is pressed.
    #[must_use]
    pub fn any_bumper_pressed(&self) -> bool {
        self.pressed_bumpers().next().is_some()
    }

    /// The indices of the pressed bumpers, in the profile's order.
    pub fn pressed_bumpers(&self) -> impl Iterator<Item = usize> + '_ {
        self.bumpers
            .iter()
            .flatten()
            .filter(|bumper| bumper.pressed)
            .map(|bumper| bumper.index)
    }

    /// Stores a sonar reading in its slot, growing the ring if a driver reports an index
    /// the profile did not announce (never panics on a surprising index).
    pub fn set_sonar(&mut self, reading: RangeReading) {
        put(&mut self.sonar, reading.index, reading);
        self.updated_at = self.updated_at.max(reading.stamp);
    }

    pub fn set_ir(&mut self, reading: RangeReading) {
        put(&mut self.ir, reading.index, reading);
        self.updated_at = self.updated_at.max(reading.stamp);
    }

    pub fn set_bumper(&mut self, reading: BumperReading) {
        put(&mut self.bumpers, reading.index, reading);
        self.updated_at = self.updated_at.max(reading.stamp);
    }

    /// A dispenser announces itself: an empty report, so that readers know rings can come.
    pub fn dispenser_ready(&mut self, stamp: Stamp) {
        if self.dispenser.is_none() {
            self.dispenser = Some(DispenserReport {
                stamp,
                ..DispenserReport::default()
            });
        }
    }

    /// The dispenser laid a ring now, under the robot's centre: counted, with the latest
    /// odometry pose, which is where the ring lies in the `odom` frame.
    pub fn ring_laid(&mut self, stamp: Stamp) {
        let pose_in_odom = self.odometry.map(|odometry| odometry.pose_in_odom);
        let report = self.dispenser.get_or_insert_with(DispenserReport::default);
        report.laid += 1;
        report.last_laid = Some(LaidRing {
            pose_in_odom,
            stamp,
        });
        report.stamp = stamp;
        self.updated_at = self.updated_at.max(stamp);
    }

    /// The dispenser gave up a request (nobody confirmed it, the output failed).
    pub fn ring_cancelled(&mut self, stamp: Stamp) {
        let report = self.dispenser.get_or_insert_with(DispenserReport::default);
        report.cancelled += 1;
        report.stamp = stamp;
        self.updated_at = self.updated_at.max(stamp);
    }
}

fn put<T: Copy>(slots: &mut Vec<Option<T>>, index: usize, value: T) {
    if index >= slots.len() {
        slots.resize(index + 1, None);
    }
    slots[index] = Some(value);
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn new_readings_overwrite_old_ones() {
        let mut state = RobotState::for_profile(&RobotProfile::magellan_pro());
        state.set_sonar(RangeReading {
            index: 3,
            range_m: Some(2.0),
            stamp: Duration::from_millis(10),
        });
        state.set_sonar(RangeReading {
            index: 3,
            range_m: None,
            stamp: Duration::from_millis(40),
        });
        let slot = state.sonar[3].expect("slot 3 was written");
        assert_eq!(slot.range_m, None);
        assert_eq!(slot.stamp, Duration::from_millis(40));
        assert_eq!(state.updated_at, Duration::from_millis(40));
    }

    #[test]
    fn a_laid_ring_carries_the_odometry_of_its_moment() {
        let mut state = RobotState::for_profile(&RobotProfile::magellan_pro());
        state.ring_laid(Duration::from_secs(1));
        state.odometry = Some(Odometry {
            pose_in_odom: crate::Pose2D::new(2.0, 1.0, 0.5),
            velocity: crate::Velocity2D::default(),
            distance_travelled_m: 2.0,
            stamp: Duration::from_secs(2),
        });
        state.ring_laid(Duration::from_secs(3));
        state.ring_cancelled(Duration::from_secs(4));
        let report = state.dispenser.expect("a report");
        assert_eq!((report.laid, report.cancelled), (2, 1));
        let last = report.last_laid.expect("a ring");
        assert_eq!(last.stamp, Duration::from_secs(3));
        assert_eq!(last.pose_in_odom, Some(crate::Pose2D::new(2.0, 1.0, 0.5)));
    }

    #[test]
    fn the_trigger_is_bit_0_and_the_stick_turns_by_the_scale() {
        let reading = JoystickReading {
            x_raw: 50,
            y_raw: -250,
            buttons: 0b1000_0001,
            at: Duration::from_millis(5),
        };
        assert!(reading.trigger_held());
        assert!(
            !JoystickReading {
                buttons: 0b1111_1110,
                ..reading
            }
            .trigger_held()
        );
        // Stick right, pulled back past full scale: backwards at full, clockwise at half.
        let (forward, counter_clockwise) = reading.deflection(&JoystickScale::default());
        assert_eq!((forward, counter_clockwise), (-1.0, -0.5));
        let ccw = JoystickScale {
            rotation_sign: 1.0,
            ..JoystickScale::default()
        };
        assert_eq!(reading.deflection(&ccw), (-1.0, 0.5));
        // A scale validation would refuse moves nothing rather than everything.
        let broken = JoystickScale {
            full_scale_raw: 0.0,
            ..JoystickScale::default()
        };
        assert_eq!(reading.deflection(&broken), (0.0, 0.0));
        assert_eq!(RobotState::default().joystick, None);
    }

    #[test]
    fn an_unannounced_index_grows_the_ring_instead_of_panicking() {
        let mut state = RobotState::for_profile(&RobotProfile::magellan_pro());
        state.set_bumper(BumperReading {
            index: 40,
            pressed: true,
            stamp: Duration::ZERO,
        });
        assert_eq!(state.bumpers.len(), 41);
        assert!(state.any_bumper_pressed());
    }
}
