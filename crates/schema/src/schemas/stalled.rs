//! The boredom schema (paper 3.6.2): "If the total translation over the past ten seconds
//! fell below ten centimeters, the boredom schema would begin to exert strong turning
//! biases, either to the left or to the right. Since the Magellan is round, this is a
//! simple and effective way to get out of a corner."

use crate::names;
use crate::schema::{Schema, SchemaContext};
use mage_robot::{Pose2D, Stamp};
use std::collections::VecDeque;
use std::time::Duration;

/// Which way the boredom schema turns to escape.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TurnDirection {
    /// Counter-clockwise (positive rotate, REP-103).
    #[default]
    Left,
    Right,
}

impl TurnDirection {
    fn sign(self) -> f64 {
        match self {
            Self::Left => 1.0,
            Self::Right => -1.0,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Escape {
    /// When the escape began, or was last renewed.
    renewed_at: Stamp,
    /// Where the robot was when it began: it is moving again once it is this far away.
    from_in_odom: Pose2D,
}

/// Watches how far odometry says the robot got over the past `window`, and turns hard
/// while it is stuck.
///
/// "Translation" is the straight-line displacement between the pose `window` ago and
/// now, so a robot dithering back and forth in a corner counts as stuck too ("stuck in
/// repetitive actions or stalled"). A verdict needs a full window of history, so after
/// the schema starts the first escape can come `window` later at the earliest.
///
/// An escape turns in the one configured direction, so that successive escapes never
/// undo each other. It lasts until the robot is `min_translation_m` from where the
/// escape began; if after a further `window` the robot has still not moved, the escape
/// is renewed and counted again. Every escape is counted in
/// [`crate::Blackboard::stuck_escapes`].
#[derive(Debug, Clone, PartialEq)]
pub struct Stalled {
    pub window: Duration,
    pub min_translation_m: f64,
    pub escape_rotate_rad_per_s: f64,
    pub direction: TurnDirection,
    history: VecDeque<(Stamp, Pose2D)>,
    escape: Option<Escape>,
}

impl Default for Stalled {
    fn default() -> Self {
        Self::new(TurnDirection::Left)
    }
}

impl Stalled {
    /// The paper's schema: ten seconds, ten centimetres, a strong 1 rad/s turn.
    #[must_use]
    pub fn new(direction: TurnDirection) -> Self {
        Self {
            window: Duration::from_secs(10),
            min_translation_m: 0.1,
            escape_rotate_rad_per_s: 1.0,
            direction,
            history: VecDeque::new(),
            escape: None,
        }
    }

    fn forget(&mut self, context: &mut SchemaContext<'_>) {
        self.history.clear();
        self.escape = None;
        context.blackboard.escaping = false;
    }

    fn begin_escape(&mut self, context: &mut SchemaContext<'_>, pose: Pose2D) {
        context.blackboard.stuck_escapes += 1;
        context.blackboard.escaping = true;
        tracing::info!(
            escapes = context.blackboard.stuck_escapes,
            at_s = context.now.as_secs_f64(),
            "stuck: escaping"
        );
        self.escape = Some(Escape {
            renewed_at: context.now,
            from_in_odom: self.escape.map_or(pose, |escape| escape.from_in_odom),
        });
    }
}

impl Schema for Stalled {
    fn name(&self) -> &'static str {
        names::STALLED
    }

    fn start(&mut self, context: &mut SchemaContext<'_>) {
        self.forget(context);
    }

    fn stop(&mut self, context: &mut SchemaContext<'_>) {
        self.forget(context);
    }

    fn run(&mut self, context: &mut SchemaContext<'_>) {
        let Some(odometry) = context.state.odometry else {
            // Without odometry there is no telling whether the robot moves.
            context.withdraw_bias();
            return;
        };
        let pose = odometry.pose_in_odom;
        let now = context.now;

        if let Some(escape) = self.escape {
            if pose.distance_to(&escape.from_in_odom) >= self.min_translation_m {
                tracing::debug!(at_s = now.as_secs_f64(), "moving again");
                self.forget(context);
                self.history.push_back((now, pose));
                context.withdraw_bias();
                return;
            }
            if now.saturating_sub(escape.renewed_at) >= self.window {
                self.begin_escape(context, pose);
            }
            context.post_bias(0.0, self.direction.sign() * self.escape_rotate_rad_per_s);
            return;
        }

        self.history.push_back((now, pose));
        // Keep the newest sample at least a window old: it is the reference.
        while self.history.len() >= 2
            && self
                .history
                .get(1)
                .is_some_and(|(stamp, _)| now.saturating_sub(*stamp) >= self.window)
        {
            self.history.pop_front();
        }
        let stuck = self.history.front().is_some_and(|(stamp, reference)| {
            now.saturating_sub(*stamp) >= self.window
                && pose.distance_to(reference) < self.min_translation_m
        });
        if stuck {
            self.begin_escape(context, pose);
            context.post_bias(0.0, self.direction.sign() * self.escape_rotate_rad_per_s);
        } else {
            context.withdraw_bias();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Blackboard;
    use mage_robot::{MotorBias, Odometry, RobotState, Velocity2D};

    fn state_at(x_m: f64) -> RobotState {
        RobotState {
            odometry: Some(Odometry {
                pose_in_odom: Pose2D::new(x_m, 0.0, 0.0),
                velocity: Velocity2D::zero(),
                distance_travelled_m: x_m,
                stamp: Stamp::ZERO,
            }),
            ..RobotState::default()
        }
    }

    /// Runs the schema every two seconds over `positions` (one per run), returning the
    /// bias after each run.
    fn drive(
        schema: &mut Stalled,
        blackboard: &mut Blackboard,
        positions: &[f64],
    ) -> Vec<Option<MotorBias>> {
        let mut slot = None;
        positions
            .iter()
            .enumerate()
            .map(|(k, x_m)| {
                let state = state_at(*x_m);
                let now = Duration::from_secs(2 * k as u64);
                let mut context = SchemaContext::new(now, 2000, &state, blackboard, &mut slot);
                if k == 0 {
                    schema.start(&mut context);
                }
                schema.run(&mut context);
                slot
            })
            .collect()
    }

    #[test]
    fn a_robot_that_keeps_moving_is_left_alone() {
        let mut schema = Stalled::default();
        let mut blackboard = Blackboard::new(Pose2D::identity());
        let positions: Vec<f64> = (0..20).map(|k| 0.05 * f64::from(k)).collect();
        let biases = drive(&mut schema, &mut blackboard, &positions);
        assert!(biases.iter().all(Option::is_none));
        assert_eq!(blackboard.stuck_escapes, 0);
    }

    #[test]
    fn a_still_robot_turns_after_ten_seconds_until_it_moves() {
        let mut schema = Stalled::new(TurnDirection::Right);
        let mut blackboard = Blackboard::new(Pose2D::identity());
        // Still for 12 s (runs at 0..=12 s), then it gets going.
        let positions = [0.0, 0.0, 0.01, 0.0, 0.02, 0.03, 0.03, 0.2, 0.4];
        let biases = drive(&mut schema, &mut blackboard, &positions);
        // Runs at 0, 2, 4, 6, 8: no full window yet.
        assert!(biases[..5].iter().all(Option::is_none), "{biases:?}");
        // At 10 s the robot is 3 cm from where it was at 0 s: escape, turning right.
        let escape = biases[5].expect("escaping at 10 s");
        assert_eq!(
            (escape.translate_m_per_s, escape.rotate_rad_per_s),
            (0.0, -1.0)
        );
        assert!(biases[6].is_some());
        // At 14 s it is 17 cm from where the escape began: moving again.
        assert_eq!(biases[7], None);
        assert_eq!(biases[8], None);
        assert_eq!(blackboard.stuck_escapes, 1);
        assert!(!blackboard.escaping);
    }

    #[test]
    fn a_robot_that_never_moves_renews_its_escape_every_window() {
        let mut schema = Stalled::default();
        let mut blackboard = Blackboard::new(Pose2D::identity());
        // Runs at 0, 2, ..., 34 s.
        let biases = drive(&mut schema, &mut blackboard, &[0.0; 18]);
        // Escapes begin at 10, 20 and 30 s, always to the left.
        assert_eq!(blackboard.stuck_escapes, 3);
        assert!(blackboard.escaping);
        assert!(
            biases[5..]
                .iter()
                .all(|bias| bias.is_some_and(|b| b.rotate_rad_per_s == 1.0))
        );
    }

    #[test]
    fn without_odometry_there_is_no_verdict() {
        let mut schema = Stalled::default();
        let mut blackboard = Blackboard::new(Pose2D::identity());
        let state = RobotState::default();
        let mut slot = None;
        for k in 0..10u64 {
            let mut context = SchemaContext::new(
                Duration::from_secs(2 * k),
                2000,
                &state,
                &mut blackboard,
                &mut slot,
            );
            schema.run(&mut context);
        }
        assert_eq!(slot, None);
        assert_eq!(blackboard.stuck_escapes, 0);
    }
}
