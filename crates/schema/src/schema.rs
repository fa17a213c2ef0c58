//! The schema lifecycle: one required per-tick method, optional start and stop hooks.

use crate::blackboard::Blackboard;
use mage_robot::{MotorBias, RobotState, Stamp};

/// What a schema sees and may change during one call.
///
/// The state is borrowed from the state `watch` channel for the duration of the call
/// only: schemas are synchronous, so no borrow is ever held across an await and the
/// drivers are never blocked for longer than one schema's run.
#[derive(Debug)]
pub struct SchemaContext<'a> {
    /// When this call began (the run's clock).
    pub now: Stamp,
    /// The schema's period at this call, in milliseconds.
    pub period_ms: u64,
    /// The latest state vector.
    pub state: &'a RobotState,
    /// The middle layer's shared products.
    pub blackboard: &'a mut Blackboard,
    posted_bias: &'a mut Option<MotorBias>,
}

impl<'a> SchemaContext<'a> {
    /// A context over `posted_bias`, the slot where this schema's bias is kept. The
    /// scheduler builds these; tests of a schema build them by hand.
    pub fn new(
        now: Stamp,
        period_ms: u64,
        state: &'a RobotState,
        blackboard: &'a mut Blackboard,
        posted_bias: &'a mut Option<MotorBias>,
    ) -> Self {
        Self {
            now,
            period_ms,
            state,
            blackboard,
            posted_bias,
        }
    }

    /// Posts this schema's motor bias, stamped now. It replaces the schema's previous
    /// bias and, until replaced or withdrawn, is combined with the other schemas' biases
    /// (see [`crate::Combination`]).
    pub fn post_bias(&mut self, translate_m_per_s: f64, rotate_rad_per_s: f64) {
        *self.posted_bias = Some(MotorBias {
            translate_m_per_s,
            rotate_rad_per_s,
            produced_at: self.now,
        });
    }

    /// Withdraws this schema's bias at once: the schema has nothing to ask for.
    pub fn withdraw_bias(&mut self) {
        *self.posted_bias = None;
    }

    /// The bias this schema has posted and not withdrawn.
    #[must_use]
    pub fn posted_bias(&self) -> Option<&MotorBias> {
        self.posted_bias.as_ref()
    }
}

/// A middle-layer behaviour, run by the [`crate::Scheduler`] at the period the planner
/// gives it in the [`crate::PeriodTable`].
///
/// Only [`Schema::run`] is required. A schema is synchronous and should be quick: the
/// scheduler runs all schemas in one task, so a slow schema delays the others (each
/// schema's CPU cost and lateness are in the scheduler's report).
pub trait Schema: Send {
    /// The schema's name in the period table, lower case (see [`crate::names`]).
    fn name(&self) -> &'static str;

    /// One tick: read the state and the blackboard, update the blackboard, and post or
    /// withdraw a motor bias.
    fn run(&mut self, context: &mut SchemaContext<'_>);

    /// Runs when the schema's period goes from 0 to non-zero (at the scheduler's start,
    /// for a schema the initial table turns on), just before its first run. Reset any
    /// memory of an earlier activation here.
    fn start(&mut self, context: &mut SchemaContext<'_>) {
        let _ = context;
    }

    /// Runs when the schema's period goes to 0, or when the scheduler ends while the
    /// schema is on. Its bias is withdrawn by the scheduler right after.
    fn stop(&mut self, context: &mut SchemaContext<'_>) {
        let _ = context;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mage_robot::Pose2D;
    use std::time::Duration;

    #[test]
    fn posting_stamps_the_bias_and_withdrawing_clears_it() {
        let state = RobotState::default();
        let mut blackboard = Blackboard::new(Pose2D::identity());
        let mut slot = None;
        let mut context = SchemaContext::new(
            Duration::from_millis(1500),
            1000,
            &state,
            &mut blackboard,
            &mut slot,
        );
        context.post_bias(0.25, -0.5);
        assert_eq!(
            context.posted_bias(),
            Some(&MotorBias {
                translate_m_per_s: 0.25,
                rotate_rad_per_s: -0.5,
                produced_at: Duration::from_millis(1500),
            })
        );
        context.withdraw_bias();
        assert_eq!(context.posted_bias(), None);
        context.post_bias(0.1, 0.0);
        assert!(slot.is_some());
    }
}
