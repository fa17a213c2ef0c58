//! How long an output has held its batch, in wall time: the MCAP recorder's batches for
//! its writer thread, and the Rerun view's columns.
//!
//! Both outputs hand data on in batches because every hand-over costs (a wake of another
//! thread, a chunk in Rerun). They close a batch by wall time, not run time: in a
//! real-time run the two agree, and under paused time a batch of run time passes in
//! microseconds. Nothing the layers see depends on it, so a seed still fixes the run.

use std::time::{Duration, Instant};

/// An output hands its batch over once this many items have gathered or
/// [`HAND_OVER_PERIOD`] of wall time has passed: the MCAP recorder's messages to its
/// writer thread, the Rerun view's things to draw to its own thread. In a real-time run a
/// batch is well inside the writer's flush period and the view's column period; under
/// paused time a batch of run time passes in microseconds, and handing over that often
/// (each hand-over wakes the other thread) would cost the run more than the output.
pub(crate) const HAND_OVER_ITEMS: usize = 1024;
pub(crate) const HAND_OVER_PERIOD: Duration = Duration::from_millis(100);

/// The wall-clock age of an open batch, from the first look at it.
#[derive(Debug, Clone, Copy)]
pub(crate) struct BatchAge {
    period: Duration,
    since: Option<Instant>,
}

impl BatchAge {
    pub(crate) const fn new(period: Duration) -> Self {
        Self {
            period,
            since: None,
        }
    }

    /// Whether the batch is at least `period` old; the first call after a restart starts
    /// its clock.
    #[allow(
        clippy::disallowed_methods,
        reason = "how long an output holds its data is a matter of wall time (module docs)"
    )]
    pub(crate) fn is_old(&mut self) -> bool {
        let now = Instant::now();
        let since = *self.since.get_or_insert(now);
        now.saturating_duration_since(since) >= self.period
    }

    /// A new batch begins; its clock starts at the next [`Self::is_old`].
    pub(crate) fn restart(&mut self) {
        self.since = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_batch_is_old_once_its_period_has_passed_since_the_first_look() {
        let mut age = BatchAge::new(Duration::ZERO);
        assert!(age.is_old());
        let mut age = BatchAge::new(Duration::from_secs(3600));
        assert!(!age.is_old());
        age.restart();
        assert!(!age.is_old());
    }
}
