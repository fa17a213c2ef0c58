//! Faults a test (or `mage emulate`) injects into the virtual rFlex controller's line,
//! on demand, while it runs; a [`FaultPlan`](super::FaultPlan) injects the same faults
//! at planned moments.
//!
//! The handle is shared between the emulator task and whoever injects: a plain mutex, held
//! only to read or set a few fields, never across an await.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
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
    /// Chunks of output (up to a UART FIFO's 16 bytes each) that went nowhere because
    /// the cable was out.
    pub frames_lost_to_drop: u64,
    /// Their bytes.
    pub bytes_lost_to_drop: u64,
    /// Bytes corrupted by line noise on their way to the host.
    pub bytes_corrupted: u64,
    /// Bytes corrupted by line noise on their way from the host to the controller.
    pub host_bytes_corrupted: u64,
    /// Times the controller forgot its sonar run (`drop-sonar`).
    pub sonar_drops: u64,
    /// Times the brake engaged by itself (`brake-on`).
    pub brake_engagements: u64,
    /// Times a plan pulled the cable (`unplug`).
    pub unplugs: u64,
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
    /// The probability that a byte on the line, either way, is corrupted.
    pub(crate) noise_per_byte: f64,
    /// The controller forgets its sonar run at its next step.
    pub(crate) drop_sonar_once: bool,
    /// The brake engages at the controller's next step.
    pub(crate) brake_once: bool,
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
        let clamp = clamp_probability;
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

    /// Stops the controller's output for `duration` from the next frame on (a stalled
    /// controller). What it produces meanwhile waits in its bounded backlog (the oldest
    /// reports shed as on an overloaded line) and then goes at the line's pace.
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

    /// Corrupts each byte on the line, in both directions, with this probability (0–1;
    /// others are clamped, NaN is 0).
    pub fn set_noise(&self, per_byte: f64) {
        self.lock().noise_per_byte = clamp_probability(per_byte);
    }

    /// The controller forgets the host's SONAR_RUN: no sonar reports until the host sends
    /// another.
    pub fn drop_sonar(&self) {
        self.lock().drop_sonar_once = true;
    }

    /// The brake engages by itself; the host must send BRAKE_RELEASE to drive again.
    pub fn engage_brake(&self) {
        self.lock().brake_once = true;
    }

    #[must_use]
    pub fn counters(&self) -> FaultCounters {
        self.lock().counters
    }
}

fn clamp_probability(p: f64) -> f64 {
    if p.is_finite() {
        p.clamp(0.0, 1.0)
    } else {
        0.0
    }
}

/// Line noise in one direction: which bytes are hit is drawn from its own seeded
/// generator, as the gap to the next hit (geometric), so that a low rate costs one draw
/// per hit rather than one per byte, and noise on one side does not change the other's.
#[derive(Debug)]
pub(crate) struct LineNoise {
    rng: ChaCha8Rng,
    per_byte: f64,
    /// Clean bytes before the next corrupted one; `None` while there is no noise.
    clean_left: Option<u64>,
}

impl LineNoise {
    pub(crate) fn new(seed: u64) -> Self {
        Self {
            rng: ChaCha8Rng::seed_from_u64(seed),
            per_byte: 0.0,
            clean_left: None,
        }
    }

    /// Corrupts some of `bytes` at `per_byte`; how many.
    pub(crate) fn corrupt(&mut self, per_byte: f64, bytes: &mut [u8]) -> u64 {
        if per_byte != self.per_byte {
            self.per_byte = per_byte;
            self.clean_left = self.draw_gap();
        }
        let mut hits = 0;
        let mut at = 0_usize;
        while let Some(gap) = self.clean_left {
            let remaining = (bytes.len() - at) as u64;
            if gap >= remaining {
                self.clean_left = Some(gap - remaining);
                break;
            }
            at += usize::try_from(gap).unwrap_or(usize::MAX);
            // XOR with a non-zero byte: the byte always changes.
            bytes[at] ^= self.rng.random_range(1..=u8::MAX);
            hits += 1;
            at += 1;
            self.clean_left = self.draw_gap();
        }
        hits
    }

    fn draw_gap(&mut self) -> Option<u64> {
        let p = self.per_byte;
        if p <= 0.0 {
            return None;
        }
        if p >= 1.0 {
            return Some(0);
        }
        let uniform: f64 = self.rng.random();
        // P(gap = k) = (1 − p)^k · p; `as` saturates a huge gap.
        Some(((1.0 - uniform).ln() / (1.0 - p).ln()).floor() as u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_hits_about_its_rate_and_always_changes_the_byte() {
        let mut noise = LineNoise::new(7);
        let mut bytes = vec![0_u8; 200_000];
        let hits = noise.corrupt(0.01, &mut bytes);
        assert_eq!(hits, bytes.iter().filter(|&&b| b != 0).count() as u64);
        assert!((1800..2200).contains(&hits), "{hits}");
        // Chunk by chunk it is the same stream of hits.
        let mut again = LineNoise::new(7);
        let mut chunked = vec![0_u8; 200_000];
        let total: u64 = chunked
            .chunks_mut(16)
            .map(|chunk| again.corrupt(0.01, chunk))
            .sum();
        assert_eq!((total, chunked), (hits, bytes));
        assert_eq!(noise.corrupt(0.0, &mut [0; 100]), 0);
        assert_eq!(noise.corrupt(1.0, &mut [0; 100]), 100);
    }
}
