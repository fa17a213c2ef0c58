//! Faults a test (or `mage emulate`) injects into the virtual rFlex controller's line,
//! on demand, while it runs.
//!
//! The handle is shared between the emulator task and whoever injects: a plain mutex, held
//! only to read or set a few fields, never across an await.

use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

/// Per outgoing frame, the chance of each line fault. All zero by default.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FaultRates {
    /// A burst of 1–16 random bytes before the frame.
    pub garbage: f64,
    /// The frame with one header byte flipped, so that its checksum no longer matches.
    pub bad_checksum: f64,
    /// Only a leading part of the frame is sent; the rest is lost.
    pub truncation: f64,
}

/// What the emulator has injected so far.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FaultCounters {
    pub garbage_bursts: u64,
    pub garbage_bytes: u64,
    pub bad_checksums: u64,
    pub truncations: u64,
    pub stalls: u64,
    /// Batches of output (one or more frames each) never sent because the link was down.
    pub frames_lost_to_drop: u64,
}

#[derive(Debug, Default)]
pub(crate) struct FaultState {
    pub(crate) rates: FaultRates,
    /// Bytes of garbage to send before the next frame, once.
    pub(crate) garbage_once: usize,
    /// Hold every outgoing byte this long, starting at the next frame, then send them all.
    pub(crate) stall_once: Option<Duration>,
    /// The cable is out: nothing is sent, everything received is lost.
    pub(crate) dropped: bool,
    pub(crate) counters: FaultCounters,
}

/// The injector's handle on a running controller emulator. Cloning shares it.
#[derive(Debug, Clone, Default)]
pub struct RflexFaults {
    state: Arc<Mutex<FaultState>>,
}

impl RflexFaults {
    pub(crate) fn lock(&self) -> MutexGuard<'_, FaultState> {
        // A panic elsewhere while holding the lock leaves plain data behind; keep going.
        self.state
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Sets the per-frame fault chances (probabilities in 0–1; others are clamped).
    pub fn set_rates(&self, rates: FaultRates) {
        let clamp = |p: f64| {
            if p.is_finite() {
                p.clamp(0.0, 1.0)
            } else {
                0.0
            }
        };
        self.lock().rates = FaultRates {
            garbage: clamp(rates.garbage),
            bad_checksum: clamp(rates.bad_checksum),
            truncation: clamp(rates.truncation),
        };
    }

    /// Sends `bytes` random bytes before the next frame.
    pub fn inject_garbage(&self, bytes: usize) {
        self.lock().garbage_once += bytes;
    }

    /// Holds the controller's output for `duration` from the next frame on (a stalled
    /// controller or a congested USB adapter), then delivers it in one burst.
    pub fn stall_output(&self, duration: Duration) {
        self.lock().stall_once = Some(duration);
    }

    /// Pulls the cable: nothing goes out, everything that comes in is lost. The
    /// controller keeps running, so its watchdog stops the motors.
    pub fn drop_link(&self) {
        self.lock().dropped = true;
    }

    /// Plugs the cable back in.
    pub fn restore_link(&self) {
        self.lock().dropped = false;
    }

    #[must_use]
    pub fn link_dropped(&self) -> bool {
        self.lock().dropped
    }

    #[must_use]
    pub fn counters(&self) -> FaultCounters {
        self.lock().counters
    }
}
