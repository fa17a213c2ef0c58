//! The driver seams. A driver is a tokio task: it owns one device (a serial line, or the
//! simulator's physics), publishes what the device reports into the one `watch` channel of
//! [`RobotState`], and carries out the commands the layers above send it.

use crate::command::{HeadCommand, MotionCommand, RingDrop};
use crate::profile::RobotProfile;
use crate::state::RobotState;
use crate::time::{RunClock, Stamp};
use std::future::Future;
use std::time::Duration;
use tokio::sync::{mpsc, watch};
use tokio_util::sync::CancellationToken;

/// A motion command older than this is a stale command stream: the base stops.
///
/// The reactive layer decides anew at every sensor reading (the sonar ring alone reports
/// 32 times a second), so half a second without a command means the layer above the
/// driver has stalled.
pub const COMMAND_TIMEOUT: Duration = Duration::from_millis(500);

/// True if `command` is recent enough to act on at `now`.
#[must_use]
pub fn command_is_fresh(command: &MotionCommand, now: Stamp) -> bool {
    now.saturating_sub(command.issued_at) <= COMMAND_TIMEOUT
}

/// What a base driver is handed when it starts.
#[derive(Debug)]
pub struct BaseLink {
    /// The state vector. Publish with `send_modify`, so that readings from other drivers
    /// (the head) sharing the channel are kept.
    pub state: watch::Sender<RobotState>,
    /// The reactive layer's latest command; `None` until it has decided once.
    pub commands: watch::Receiver<Option<MotionCommand>>,
    pub clock: RunClock,
    /// Cancelled when the run ends: stop the motors, run the shutdown sequence, return.
    pub shutdown: CancellationToken,
}

/// What a camera-head driver is handed when it starts.
#[derive(Debug)]
pub struct HeadLink {
    pub state: watch::Sender<RobotState>,
    /// The latest head target; `None` until the layers above ask for one.
    pub commands: watch::Receiver<Option<HeadCommand>>,
    pub clock: RunClock,
    pub shutdown: CancellationToken,
}

/// What a ring dispenser is handed when it starts.
#[derive(Debug)]
pub struct DispenserLink {
    /// The state vector, for the dispenser's [`crate::DispenserReport`].
    pub state: watch::Sender<RobotState>,
    /// `droplm`'s requests, one at a time (it waits for each to be laid or cancelled).
    pub requests: mpsc::Receiver<RingDrop>,
    pub clock: RunClock,
    pub shutdown: CancellationToken,
}

impl DispenserLink {
    /// The next request, or `None` once the run ends. A request channel that closes (no
    /// `droplm` any more) waits for the end of the run.
    pub async fn next_request(&mut self) -> Option<RingDrop> {
        tokio::select! {
            biased;
            () = self.shutdown.cancelled() => None,
            request = self.requests.recv() => match request {
                Some(request) => Some(request),
                None => {
                    self.shutdown.cancelled().await;
                    None
                }
            },
        }
    }
}

/// Why a driver ended before it was asked to.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DriverError {
    /// The device could not be opened at start (a bad path, no permission).
    #[error("cannot open {device}: {reason}")]
    Open { device: String, reason: String },
    /// The driver's configuration cannot work (an unknown profile, a bad baud rate).
    #[error("driver configuration: {0}")]
    Config(String),
    /// The state channel has no receivers left: nobody is listening, so the run is over.
    #[error("the state channel was closed")]
    StateClosed,
}

/// A mobile base: the rFlex controller, or the simulator.
///
/// # Every implementation MUST
///
/// 1. **Publish** each reading into `link.state` as soon as it is decoded, overwriting the
///    previous reading of the same sensor, with the reading's own [`Stamp`] from
///    `link.clock`: sonar readings one transducer at a time as they fire (a whole ring
///    about every half second), IR and odometry at least 10 times a second, bumper
///    changes when they happen, the battery at a modest rate. It must never replace the
///    whole state with one of its own making: other drivers share the channel.
/// 2. **Stop the motors** when the command stream goes stale: when the latest command is
///    older than [`COMMAND_TIMEOUT`] (see [`command_is_fresh`]), or there has been none.
/// 3. **Report its link** in `RobotState::base_link`: `connected` and `stale` as they
///    change, and counters of bad frames. A lost link sets `stale`, so the reactive
///    layer stops commanding motion; the driver keeps trying to get the link back.
/// 4. **Never panic** on bad data from the device: a garbled frame is counted and skipped.
/// 5. **Take all time from `tokio::time`** (through `link.clock`), and every random
///    number from a seeded generator, so that a run under paused time is reproducible.
/// 6. **On `link.shutdown`**, stop the motors, leave the device in a safe state, and
///    return `Ok(())`.
///
/// It returns an error only for what it cannot recover from by itself: a device that
/// cannot be opened at start, or a configuration that cannot work.
pub trait BaseDriver: Send + 'static {
    /// The geometry of the robot this driver moves.
    fn profile(&self) -> &RobotProfile;

    /// Runs the driver until `link.shutdown` is cancelled.
    fn run(self, link: BaseLink) -> impl Future<Output = Result<(), DriverError>> + Send;
}

/// A pan-tilt-zoom camera head with its camera: the Canon VC-C4, or the simulated head.
///
/// # Every implementation MUST
///
/// 1. **Publish** the head's pan, tilt and zoom into `RobotState::head` as they are
///    learned (polled from the device, or integrated in simulation), at least 5 times a
///    second while moving, and each camera frame into `RobotState::camera` with the head
///    state at the moment it was taken.
/// 2. **Move at the device's own speed** toward the latest [`HeadCommand`], clamping it to
///    the head's range; a newer command replaces an older one not yet reached.
/// 3. **Report its link** in `RobotState::head_link`, and never panic on bad data.
/// 4. **Take all time from `tokio::time`**, and every random number from a seeded generator.
/// 5. **On `link.shutdown`**, stop moving and return `Ok(())`.
pub trait HeadDriver: Send + 'static {
    /// Runs the driver until `link.shutdown` is cancelled.
    fn run(self, link: HeadLink) -> impl Future<Output = Result<(), DriverError>> + Send;
}

/// A ring dispenser: the simulator's, an operator at a prompt, or a mechanism on a
/// digital output.
///
/// # Every implementation MUST
///
/// 1. **Announce itself** at start with [`RobotState::dispenser_ready`], so the layers
///    know rings can come.
/// 2. **Report each ring** the moment it lies on the floor, with
///    [`RobotState::ring_laid`] (which takes the odometry pose of that moment): a ring
///    not reported is a ring the robot does not know.
/// 3. **Report each request it gives up** with [`RobotState::ring_cancelled`], and never
///    lay a ring for a request it has given up (a ring laid late lies somewhere else).
/// 4. **Take all time from `tokio::time`**; on `link.shutdown`, give up any request in
///    progress and return `Ok(())`.
pub trait RingDispenser: Send + 'static {
    /// Runs the dispenser until `link.shutdown` is cancelled.
    fn run(self, link: DispenserLink) -> impl Future<Output = Result<(), DriverError>> + Send;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn commands_go_stale_after_the_timeout() {
        let command = MotionCommand {
            translate_m_per_s: 0.2,
            rotate_rad_per_s: 0.0,
            issued_at: Duration::from_secs(10),
        };
        assert!(command_is_fresh(&command, Duration::from_secs(10)));
        assert!(command_is_fresh(&command, Duration::from_millis(10_500)));
        assert!(!command_is_fresh(&command, Duration::from_millis(10_501)));
    }
}
