//! Where the head pointed when a frame was taken: the head states a driver publishes,
//! kept for a couple of seconds, interpolated to a frame's stamp, and the one loop that
//! every camera source (a V4L2 grabber, the frame socket) publishes its frames through.
//!
//! A head driver learns the head's angles by polling (the VC-C4 every 100 ms while it
//! moves, every second while it rests), and a frame arrives between two polls. Pairing
//! the frame with the latest head state would place it up to a poll period late along a
//! sweep; [`HeadHistory::head_at`] interpolates between the states on either side
//! instead, and says the head was moving whenever it could have been.
//!
//! ```text
//!   head driver ──RobotState::head──▶ HeadHistory ──head_at(stamp)──┐
//!   camera source ──CapturedFrame (mpsc)──▶ publish_frames ─────────┴──▶ RobotState::camera
//! ```

use image::RgbImage;
use mage_robot::{CameraFrame, HeadState, RobotState, Stamp};
use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{mpsc, watch};
use tokio_util::sync::CancellationToken;
use tracing::{info, warn};

/// The head states a driver published, oldest first, for pairing frames with the head
/// state of their moment.
#[derive(Debug, Clone)]
pub struct HeadHistory {
    states: VecDeque<HeadState>,
    span: Duration,
    capacity: usize,
}

impl Default for HeadHistory {
    fn default() -> Self {
        Self::new()
    }
}

impl HeadHistory {
    /// How far back the history reaches by default: a frame is never older than this by
    /// the time it is published.
    pub const DEFAULT_SPAN: Duration = Duration::from_secs(2);
    /// States kept at most by default: 2 s of a 10 Hz poll, with room to spare.
    pub const DEFAULT_CAPACITY: usize = 48;

    #[must_use]
    pub fn new() -> Self {
        Self::with_limits(Self::DEFAULT_SPAN, Self::DEFAULT_CAPACITY)
    }

    /// A history that covers `span` back from its newest state, holding at most
    /// `capacity` states (at least two, so there is always a pair to interpolate).
    #[must_use]
    pub fn with_limits(span: Duration, capacity: usize) -> Self {
        let capacity = capacity.max(2);
        Self {
            states: VecDeque::with_capacity(capacity + 1),
            span,
            capacity,
        }
    }

    #[must_use]
    pub fn len(&self) -> usize {
        self.states.len()
    }

    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.states.is_empty()
    }

    #[must_use]
    pub fn latest(&self) -> Option<&HeadState> {
        self.states.back()
    }

    /// Records a published head state. The same state seen twice (the state vector also
    /// changes for other readings) is kept once; a state with the stamp of one already
    /// held replaces it; a late one goes in its place by stamp.
    pub fn record(&mut self, head: HeadState) {
        let at = self.states.partition_point(|held| held.stamp < head.stamp);
        match self.states.get_mut(at) {
            Some(held) if held.stamp == head.stamp => *held = head,
            _ => self.states.insert(at, head),
        }
        let Some(newest) = self.states.back().map(|state| state.stamp) else {
            return;
        };
        // Drop the oldest state only once the next one is itself older than the span:
        // a frame from anywhere in the span still has a state before it.
        while self.states.len() > self.capacity
            || self
                .states
                .get(1)
                .is_some_and(|second| newest.saturating_sub(second.stamp) >= self.span)
        {
            self.states.pop_front();
        }
    }

    /// The head state at `stamp`, stamped `stamp`: linear between the states on either
    /// side (pan, tilt, zoom and both fields of view), the newest one for a stamp after
    /// it, `None` for a stamp before the oldest (or an empty history). Between two
    /// states the head counts as moving if either was, or if it is not where it was.
    #[must_use]
    pub fn head_at(&self, stamp: Stamp) -> Option<HeadState> {
        let after = self.states.partition_point(|held| held.stamp <= stamp);
        if after == self.states.len() {
            let newest = self.states.back()?;
            return Some(HeadState { stamp, ..*newest });
        }
        let before = self.states.get(after.checked_sub(1)?)?;
        let next = self.states.get(after)?;
        if before.stamp == stamp {
            return Some(*before);
        }
        let interval = next.stamp.saturating_sub(before.stamp).as_secs_f64();
        let fraction = if interval > 0.0 {
            (stamp.saturating_sub(before.stamp).as_secs_f64() / interval).clamp(0.0, 1.0)
        } else {
            1.0
        };
        let mix = |from: f64, to: f64| from + (to - from) * fraction;
        let moved = before.pan_rad != next.pan_rad
            || before.tilt_rad != next.tilt_rad
            || before.zoom_ratio != next.zoom_ratio;
        Some(HeadState {
            pan_rad: mix(before.pan_rad, next.pan_rad),
            tilt_rad: mix(before.tilt_rad, next.tilt_rad),
            zoom_ratio: mix(before.zoom_ratio, next.zoom_ratio),
            horizontal_fov_rad: mix(before.horizontal_fov_rad, next.horizontal_fov_rad),
            vertical_fov_rad: mix(before.vertical_fov_rad, next.vertical_fov_rad),
            moving: before.moving || next.moving || moved,
            stamp,
        })
    }
}

/// A frame as a camera source captured it, stamped on the run's clock, before the head
/// state of its moment is known.
#[derive(Debug, Clone, PartialEq)]
pub struct CapturedFrame {
    pub image: RgbImage,
    pub stamp: Stamp,
}

/// What a publishing loop did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PublishStats {
    pub published: u64,
    /// Frames from before any head state was known: a frame the head cannot place in
    /// the world is worth nothing to the layers.
    pub dropped_without_head: u64,
}

/// Publishes each frame from `frames` into `RobotState::camera` with the head state
/// interpolated to its stamp, following `state.head` into a [`HeadHistory`] meanwhile.
/// Ends when `frames` closes or at `shutdown`; `label` names the source in the logs.
pub async fn publish_frames(
    state: watch::Sender<RobotState>,
    mut frames: mpsc::Receiver<CapturedFrame>,
    shutdown: CancellationToken,
    label: &str,
) -> PublishStats {
    let mut follow = state.subscribe();
    let mut history = HeadHistory::new();
    let mut stats = PublishStats::default();
    absorb(&mut history, &mut follow);
    loop {
        tokio::select! {
            biased;
            () = shutdown.cancelled() => break,
            // Never an error: this loop holds the sender.
            Ok(()) = follow.changed() => absorb(&mut history, &mut follow),
            frame = frames.recv() => {
                let Some(frame) = frame else { break };
                // A head state published since the last wake is the nearest one.
                if follow.has_changed().unwrap_or(false) {
                    absorb(&mut history, &mut follow);
                }
                let Some(head) = history.head_at(frame.stamp) else {
                    stats.dropped_without_head += 1;
                    if stats.dropped_without_head == 1 {
                        warn!(label, "camera frames before any head state are dropped");
                    }
                    continue;
                };
                let camera = CameraFrame {
                    image: Arc::new(frame.image),
                    head,
                    stamp: frame.stamp,
                };
                state.send_modify(|state| {
                    state.camera = Some(camera);
                    state.updated_at = state.updated_at.max(frame.stamp);
                });
                stats.published += 1;
            }
        }
    }
    info!(
        label,
        published = stats.published,
        dropped_without_head = stats.dropped_without_head,
        "camera frames end"
    );
    stats
}

/// Takes the latest head state from the state vector into the history.
fn absorb(history: &mut HeadHistory, follow: &mut watch::Receiver<RobotState>) {
    if let Some(head) = follow.borrow_and_update().head {
        history.record(head);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn head(at_ms: u64, pan_rad: f64, moving: bool) -> HeadState {
        HeadState {
            pan_rad,
            tilt_rad: -pan_rad / 2.0,
            zoom_ratio: 1.0 + pan_rad,
            horizontal_fov_rad: 0.8 - pan_rad / 10.0,
            vertical_fov_rad: 0.6 - pan_rad / 10.0,
            moving,
            stamp: Duration::from_millis(at_ms),
        }
    }

    fn ms(value: u64) -> Stamp {
        Duration::from_millis(value)
    }

    fn history(states: &[HeadState]) -> HeadHistory {
        let mut history = HeadHistory::new();
        for &state in states {
            history.record(state);
        }
        history
    }

    #[test]
    fn at_a_sample_the_sample_is_returned() {
        let history = history(&[head(100, 0.0, false), head(200, 1.0, true)]);
        assert_eq!(history.head_at(ms(100)), Some(head(100, 0.0, false)));
        assert_eq!(history.head_at(ms(200)), Some(head(200, 1.0, true)));
    }

    #[test]
    fn between_samples_every_angle_is_linear_and_the_head_moved() {
        let history = history(&[head(100, 0.0, false), head(200, 1.0, false)]);
        let between = history.head_at(ms(125)).expect("inside the history");
        assert_eq!(between.stamp, ms(125));
        assert!((between.pan_rad - 0.25).abs() < 1e-12);
        assert!((between.tilt_rad + 0.125).abs() < 1e-12);
        assert!((between.zoom_ratio - 1.25).abs() < 1e-12);
        assert!((between.horizontal_fov_rad - 0.775).abs() < 1e-12);
        assert!((between.vertical_fov_rad - 0.575).abs() < 1e-12);
        // Neither state says moving, but the head is not where it was.
        assert!(between.moving);
    }

    #[test]
    fn between_two_equal_resting_states_the_head_rests() {
        let history = history(&[head(100, 0.5, false), head(1100, 0.5, false)]);
        let between = history.head_at(ms(600)).expect("inside");
        assert!(!between.moving);
        assert_eq!(between.pan_rad, 0.5);
        // Either neighbour moving is enough.
        let history = self::history(&[head(100, 0.5, true), head(1100, 0.5, false)]);
        assert!(history.head_at(ms(600)).expect("inside").moving);
    }

    #[test]
    fn after_the_newest_it_is_the_newest_at_the_frames_stamp() {
        let history = history(&[head(100, 0.0, false), head(200, 1.0, false)]);
        assert_eq!(
            history.head_at(ms(900)),
            Some(HeadState {
                stamp: ms(900),
                ..head(200, 1.0, false)
            })
        );
        assert_eq!(HeadHistory::new().head_at(ms(900)), None);
        assert_eq!(history.head_at(ms(50)), None, "before the oldest");
    }

    #[test]
    fn late_and_repeated_states_keep_the_order() {
        let mut history = history(&[head(100, 0.0, false), head(300, 2.0, false)]);
        history.record(head(200, 1.0, false));
        history.record(head(200, 1.0, false));
        history.record(head(300, 2.0, true));
        assert_eq!(history.len(), 3);
        assert!((history.head_at(ms(150)).expect("inside").pan_rad - 0.5).abs() < 1e-12);
        assert!(history.latest().expect("newest").moving, "replaced");
    }

    #[test]
    fn the_history_keeps_its_span_and_capacity() {
        let mut history = HeadHistory::with_limits(Duration::from_secs(2), 48);
        for step in 0..100 {
            history.record(head(step * 100, 0.0, false));
        }
        // Newest 9.9 s: the span reaches back to 7.9 s, and the state there stays.
        assert_eq!(history.head_at(ms(7900)).map(|h| h.stamp), Some(ms(7900)));
        assert_eq!(history.head_at(ms(7950)).map(|h| h.stamp), Some(ms(7950)));
        assert_eq!(history.head_at(ms(7850)), None);
        assert_eq!(history.len(), 21);
        let mut small = HeadHistory::with_limits(Duration::from_secs(60), 5);
        for step in 0..10 {
            small.record(head(step, 0.0, false));
        }
        assert_eq!(small.len(), 5);
    }

    #[tokio::test(start_paused = true)]
    async fn frames_are_published_with_the_head_at_their_stamp() {
        let (state, mut reader) = watch::channel(RobotState::default());
        let (frames, arrivals) = mpsc::channel(4);
        let shutdown = CancellationToken::new();
        let publisher = tokio::spawn(publish_frames(
            state.clone(),
            arrivals,
            shutdown.clone(),
            "test",
        ));
        let frame = |at_ms| CapturedFrame {
            image: RgbImage::new(4, 3),
            stamp: ms(at_ms),
        };
        // Before any head state: dropped.
        frames.send(frame(50)).await.expect("open");
        tokio::task::yield_now().await;
        for state_now in [head(100, 0.0, false), head(300, 1.0, false)] {
            state.send_modify(|state| state.head = Some(state_now));
            tokio::task::yield_now().await;
        }
        frames.send(frame(200)).await.expect("open");
        reader
            .wait_for(|state| state.camera.is_some())
            .await
            .expect("published");
        let camera = reader.borrow().camera.clone().expect("a frame");
        assert_eq!(camera.stamp, ms(200));
        assert_eq!(camera.head.stamp, ms(200));
        assert!((camera.head.pan_rad - 0.5).abs() < 1e-12);
        assert!(camera.head.moving);
        assert_eq!(reader.borrow().updated_at, ms(200));
        drop(frames);
        let stats = publisher.await.expect("not panicked");
        assert_eq!(
            stats,
            PublishStats {
                published: 1,
                dropped_without_head: 1
            }
        );
    }
}
