//! The teleop schema: an operator's hand on the robot, as one more motor schema. It posts
//! the bias the operator asks for, so the reactive layer below still has the final say (it
//! still turns away from a wall and stops short of it), and it posts nothing but a stop
//! once the operator's input stops being confirmed: the dead-man.

use crate::names;
use crate::schema::{Schema, SchemaContext};
use mage_robot::Stamp;
use std::time::Duration;
use tokio::sync::watch;

/// How long an operator's demand holds without being confirmed (a key repeat or release
/// event, a joystick report with the trigger held). With the schema's period
/// ([`TELEOP_PERIOD_MS`]) on top, the motion command is zero within 200 ms of the last
/// confirmation.
pub const TELEOP_DEADMAN: Duration = Duration::from_millis(150);

/// The teleop schema's period while the planner is in teleop: fast enough that the
/// dead-man's 200 ms holds with [`TELEOP_DEADMAN`].
pub const TELEOP_PERIOD_MS: u64 = 50;

/// What the operator asks for, and when the input last confirmed it (recorded as it is,
/// `/operator/teleop`).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct TeleopDemand {
    pub translate_m_per_s: f64,
    pub rotate_rad_per_s: f64,
    /// When the input last said the operator still asks for this; `None`: nothing asked.
    pub confirmed_at: Option<Stamp>,
}

impl TeleopDemand {
    /// A demand confirmed at `at`.
    #[must_use]
    pub const fn new(translate_m_per_s: f64, rotate_rad_per_s: f64, at: Stamp) -> Self {
        Self {
            translate_m_per_s,
            rotate_rad_per_s,
            confirmed_at: Some(at),
        }
    }

    /// True if the demand still holds at `now` under `deadman`.
    #[must_use]
    pub fn holds_at(&self, now: Stamp, deadman: Duration) -> bool {
        self.confirmed_at
            .is_some_and(|at| now.saturating_sub(at) <= deadman)
    }
}

/// Posts the operator's demand while it holds, a stop otherwise.
#[derive(Debug)]
pub struct Teleop {
    demand: watch::Receiver<TeleopDemand>,
    deadman: Duration,
}

impl Teleop {
    /// A teleop schema over the operator's input; its dead-man is [`TELEOP_DEADMAN`].
    #[must_use]
    pub fn new(demand: watch::Receiver<TeleopDemand>) -> Self {
        Self {
            demand,
            deadman: TELEOP_DEADMAN,
        }
    }
}

impl Schema for Teleop {
    fn name(&self) -> &'static str {
        names::TELEOP
    }

    fn run(&mut self, context: &mut SchemaContext<'_>) {
        let demand = *self.demand.borrow();
        // A stop rather than a withdrawal: a withdrawn bias lets the reactive layer hold
        // the last one for up to a second.
        if demand.holds_at(context.now, self.deadman) {
            context.post_bias(demand.translate_m_per_s, demand.rotate_rad_per_s);
        } else {
            context.post_bias(0.0, 0.0);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Blackboard;
    use mage_robot::{Pose2D, RobotState};

    fn run_at(schema: &mut Teleop, now_ms: u64) -> (f64, f64) {
        let state = RobotState::default();
        let mut blackboard = Blackboard::new(Pose2D::identity());
        let mut slot = None;
        let mut context = SchemaContext::new(
            Duration::from_millis(now_ms),
            TELEOP_PERIOD_MS,
            &state,
            &mut blackboard,
            &mut slot,
        );
        schema.run(&mut context);
        let bias = slot.expect("teleop always posts");
        (bias.translate_m_per_s, bias.rotate_rad_per_s)
    }

    #[test]
    fn the_demand_holds_until_the_deadman_and_then_stops() {
        let (sender, receiver) = watch::channel(TeleopDemand::default());
        let mut schema = Teleop::new(receiver);
        assert_eq!(run_at(&mut schema, 0), (0.0, 0.0), "nothing asked yet");
        sender.send_replace(TeleopDemand::new(0.3, -0.5, Duration::from_millis(1000)));
        assert_eq!(run_at(&mut schema, 1000), (0.3, -0.5));
        assert_eq!(
            run_at(&mut schema, 1150),
            (0.3, -0.5),
            "at the dead-man's edge"
        );
        assert_eq!(run_at(&mut schema, 1151), (0.0, 0.0), "past it: a stop");
    }
}
