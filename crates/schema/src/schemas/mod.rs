//! The motor schemas of paper section 3.6.2 that need no map: wander, boredom and
//! goalpoint; and teleop, an operator's hand (not in [`standard_schemas`]: it needs the
//! operator's input).

mod goalpoint;
mod stalled;
mod teleop;
mod wander;

pub use goalpoint::Goalpoint;
pub use stalled::{Stalled, TurnDirection};
pub use teleop::{TELEOP_DEADMAN, TELEOP_PERIOD_MS, Teleop, TeleopDemand};
pub use wander::Wander;

use crate::schema::Schema;

/// One of each motor schema this crate provides, with the default settings: what a bin
/// hands the scheduler.
#[must_use]
pub fn standard_schemas() -> Vec<Box<dyn Schema>> {
    vec![
        Box::new(Wander::default()),
        Box::new(Stalled::default()),
        Box::new(Goalpoint::default()),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::names;

    #[test]
    fn the_standard_set_is_named_as_in_the_period_table() {
        let names: Vec<_> = standard_schemas()
            .iter()
            .map(|schema| schema.name())
            .collect();
        assert_eq!(names, [names::WANDER, names::STALLED, names::GOALPOINT]);
    }
}
