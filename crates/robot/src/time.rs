//! A run's clock. All time in mage comes from `tokio::time`, so a run can execute under
//! paused virtual time as fast as the CPU allows, and still read the same stamps.

use std::time::Duration;

/// A moment of a run: the time since the run's clock started. Durations, not instants,
/// so that stamps can be written to a recording and read back.
pub type Stamp = Duration;

/// The run's clock: `tokio::time::Instant` at the start of the run, and the time since.
#[derive(Debug, Clone, Copy)]
pub struct RunClock {
    epoch: tokio::time::Instant,
}

impl RunClock {
    /// Starts a clock now (tokio time: virtual under a paused runtime).
    #[must_use]
    pub fn start() -> Self {
        Self {
            epoch: tokio::time::Instant::now(),
        }
    }

    /// The time since the clock started.
    #[must_use]
    pub fn now(&self) -> Stamp {
        tokio::time::Instant::now().saturating_duration_since(self.epoch)
    }

    /// The tokio instant of a stamp, for `sleep_until` and intervals.
    #[must_use]
    pub fn instant_of(&self, stamp: Stamp) -> tokio::time::Instant {
        self.epoch + stamp
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test(start_paused = true)]
    async fn clock_follows_paused_time() {
        let clock = RunClock::start();
        assert_eq!(clock.now(), Duration::ZERO);
        tokio::time::sleep(Duration::from_millis(1500)).await;
        assert_eq!(clock.now(), Duration::from_millis(1500));
        assert_eq!(
            clock.instant_of(Duration::from_secs(2)) - clock.instant_of(Duration::ZERO),
            Duration::from_secs(2)
        );
    }
}
