//! The wander schema: "Wandering was accomplished by giving a weak forward bias to the
//! reactive layer" (paper 3.6.2); obstacle avoidance below turns it into a Braitenberg
//! vehicle's wandering.

use crate::names;
use crate::schema::{Schema, SchemaContext};

/// Posts a weak, constant forward bias.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Wander {
    pub translate_m_per_s: f64,
}

impl Default for Wander {
    fn default() -> Self {
        Self {
            translate_m_per_s: 0.25,
        }
    }
}

impl Schema for Wander {
    fn name(&self) -> &'static str {
        names::WANDER
    }

    fn run(&mut self, context: &mut SchemaContext<'_>) {
        context.post_bias(self.translate_m_per_s, 0.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Blackboard;
    use mage_robot::{Pose2D, RobotState};
    use std::time::Duration;

    #[test]
    fn wander_pushes_forward_only() {
        let state = RobotState::default();
        let mut blackboard = Blackboard::new(Pose2D::identity());
        let mut slot = None;
        let mut context = SchemaContext::new(
            Duration::from_secs(3),
            1000,
            &state,
            &mut blackboard,
            &mut slot,
        );
        Wander::default().run(&mut context);
        let bias = slot.expect("wander posts");
        assert_eq!((bias.translate_m_per_s, bias.rotate_rad_per_s), (0.25, 0.0));
        assert_eq!(bias.produced_at, Duration::from_secs(3));
    }
}
