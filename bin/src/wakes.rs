//! What wakes a watcher of the run (the MCAP recorder, the Rerun view): a change of the
//! drivers' state or of another watched channel, landmark events, or the end of the run.
//!
//! A simulated run changes some channel at every tick, so a watcher wakes tens of
//! thousands of times a run, and what a wake costs is most of what watching costs the
//! run's own thread. A `select!` over fresh `changed()` futures registered and dropped a
//! waiter on each channel per wake, under each channel's lock. Here every wait lives
//! across wakes, on a clone of its channel's receiver, with a waker of its own that sets
//! the wait's bit in one word the task shares: a wake reads that word once and polls only
//! the waits that fired. The watcher's own receivers still tell what changed, and
//! [`fresh_readings`] which readings it has not taken yet.

use atomic_waker::AtomicWaker;
use mage_robot::{RobotState, Stamp};
use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU32, Ordering};
use std::task::{Context, Poll, Wake, Waker};
use tokio::sync::{mpsc, watch};
use tokio_util::sync::{CancellationToken, ReusableBoxFuture};

/// Why the watcher woke.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Woke {
    /// The run ends: the token was cancelled, or the drivers' state closed.
    Shutdown,
    /// A watched channel changed, or landmark events came (see [`Wakes::landmarks`]).
    Changed,
}

type LandmarkEvents = crate::stack::LandmarkEvents;

/// A watcher's waits; see the module's front page.
pub(crate) struct Wakes {
    task: Arc<TaskWaker>,
    shutdown: Flagged<Pin<Box<tokio_util::sync::WaitForCancellationFutureOwned>>>,
    state: Flagged<ChangeWait<RobotState>>,
    others: Vec<Flagged<Box<dyn PollChange>>>,
    landmarks: Option<Flagged<mpsc::Receiver<LandmarkEvents>>>,
    /// Landmark events taken off their channel, for the watcher.
    landmark_events: Vec<LandmarkEvents>,
}

impl Wakes {
    /// The waits on `state` and `others` (clones of the watcher's receivers), on the
    /// landmark events (which the waits take over), and on `shutdown`.
    pub fn new(
        shutdown: &CancellationToken,
        state: &watch::Receiver<RobotState>,
        others: Vec<Box<dyn PollChange>>,
        landmarks: Option<mpsc::Receiver<LandmarkEvents>>,
    ) -> Self {
        let task = Arc::new(TaskWaker {
            waker: AtomicWaker::new(),
            // Every wait is polled once first, which registers it.
            fired: AtomicU32::new(u32::MAX),
        });
        Self {
            shutdown: Flagged::new(&task, 0, Box::pin(shutdown.clone().cancelled_owned())),
            state: Flagged::new(&task, 1, ChangeWait::new(state.clone())),
            landmarks: landmarks.map(|receiver| Flagged::new(&task, 2, receiver)),
            others: others
                .into_iter()
                .zip(3..)
                .map(|(wait, bit)| Flagged::new(&task, bit, wait))
                .collect(),
            landmark_events: Vec::new(),
            task,
        }
    }

    /// Ready when anything happened since the last wake.
    pub fn poll(&mut self, context: &mut Context<'_>) -> Poll<Woke> {
        self.task.waker.register(context.waker());
        let fired = self.task.fired.swap(0, Ordering::AcqRel);
        if self.shutdown.fired_in(fired)
            && self
                .shutdown
                .poll(|future, context| future.as_mut().poll(context))
                == Poll::Ready(())
        {
            return Poll::Ready(Woke::Shutdown);
        }
        let mut changed = false;
        if self.state.fired_in(fired) {
            match self.state.poll(|wait, context| wait.poll_change(context)) {
                Poll::Ready(Change::Closed) => return Poll::Ready(Woke::Shutdown),
                Poll::Ready(Change::New) => changed = true,
                Poll::Pending => {}
            }
        }
        for wait in &mut self.others {
            if wait.fired_in(fired) {
                changed |= wait.poll(|wait, context| wait.poll_change(context))
                    == Poll::Ready(Change::New);
            }
        }
        let mut closed = false;
        if let Some(landmarks) = &mut self.landmarks
            && landmarks.fired_in(fired)
        {
            let events = &mut self.landmark_events;
            let _ = landmarks.poll(|receiver, context| {
                loop {
                    match receiver.poll_recv(context) {
                        Poll::Ready(Some(batch)) => events.push(batch),
                        Poll::Ready(None) => {
                            closed = true;
                            return Poll::Ready(());
                        }
                        Poll::Pending => return Poll::Pending,
                    }
                }
            });
            changed |= !events.is_empty();
        }
        if closed {
            self.landmarks = None;
        }
        if changed {
            Poll::Ready(Woke::Changed)
        } else {
            Poll::Pending
        }
    }

    /// The landmark events taken since the last call, and any still queued.
    pub fn landmarks(&mut self) -> std::vec::Drain<'_, LandmarkEvents> {
        if let Some(landmarks) = &mut self.landmarks {
            while let Ok(batch) = landmarks.inner.try_recv() {
                self.landmark_events.push(batch);
            }
        }
        self.landmark_events.drain(..)
    }
}

/// The watcher's task waker, and which waits fired since the task last looked (one
/// bit each), shared by every wait's own waker.
struct TaskWaker {
    waker: AtomicWaker,
    fired: AtomicU32,
}

/// A wait's own waker: it sets the wait's bit, then wakes the task.
struct WaitFlag {
    bit: u32,
    task: Arc<TaskWaker>,
}

impl Wake for WaitFlag {
    fn wake(self: Arc<Self>) {
        self.wake_by_ref();
    }

    fn wake_by_ref(self: &Arc<Self>) {
        self.task.fired.fetch_or(self.bit, Ordering::AcqRel);
        self.task.waker.wake();
    }
}

/// A wait with its bit and its waker.
struct Flagged<T> {
    bit: u32,
    waker: Waker,
    inner: T,
}

impl<T> Flagged<T> {
    fn new(task: &Arc<TaskWaker>, index: u32, inner: T) -> Self {
        // Waits past the 32nd share the last bit: each is polled when any of them fires,
        // which costs a poll, never a change.
        let bit = 1 << index.min(31);
        Self {
            waker: Waker::from(Arc::new(WaitFlag {
                bit,
                task: Arc::clone(task),
            })),
            bit,
            inner,
        }
    }

    /// Whether the wait's waker fired, in the word of `fired` bits.
    fn fired_in(&self, fired: u32) -> bool {
        fired & self.bit != 0
    }

    /// Polls the wait with its own waker.
    fn poll<R>(&mut self, poll: impl FnOnce(&mut T, &mut Context<'_>) -> Poll<R>) -> Poll<R> {
        let mut context = Context::from_waker(&self.waker);
        poll(&mut self.inner, &mut context)
    }
}

/// What a wait saw.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Change {
    New,
    Closed,
}

pub(crate) trait PollChange: Send {
    /// `Ready(New)` once for any number of changes since the last call, `Ready(Closed)`
    /// once when the sender goes; then `Pending` for good.
    fn poll_change(&mut self, context: &mut Context<'_>) -> Poll<Change>;
}

/// A clone of a watch receiver waiting for its next change, in one allocation reused
/// for every wait.
pub(crate) struct ChangeWait<T> {
    next: Option<ReusableBoxFuture<'static, (bool, watch::Receiver<T>)>>,
}

impl<T: Send + Sync + 'static> ChangeWait<T> {
    pub fn new(receiver: watch::Receiver<T>) -> Self {
        Self {
            next: Some(ReusableBoxFuture::new(Self::wait(receiver))),
        }
    }

    /// A boxed wait on a clone of `receiver`.
    #[allow(
        dead_code,
        reason = "the recorder no longer uses it; the file goes with the view's rewrite"
    )]
    pub fn boxed(receiver: &watch::Receiver<T>) -> Box<dyn PollChange> {
        Box::new(Self::new(receiver.clone()))
    }

    async fn wait(mut receiver: watch::Receiver<T>) -> (bool, watch::Receiver<T>) {
        let open = receiver.changed().await.is_ok();
        (open, receiver)
    }
}

impl<T: Send + Sync + 'static> PollChange for ChangeWait<T> {
    fn poll_change(&mut self, context: &mut Context<'_>) -> Poll<Change> {
        let mut changed = false;
        while let Some(next) = &mut self.next {
            let Poll::Ready((open, receiver)) = next.poll(context) else {
                break;
            };
            if !open {
                self.next = None;
                return Poll::Ready(Change::Closed);
            }
            changed = true;
            // Wait again at once: the new wait registers with the channel.
            next.set(Self::wait(receiver));
        }
        if changed {
            Poll::Ready(Change::New)
        } else {
            Poll::Pending
        }
    }
}

/// The readings of `slots` with a stamp other than the one last seen at their index, which
/// becomes theirs: after a wake, what a watcher has not taken yet, so that it records or
/// draws each reading once. `seen` grows to `slots`' length; `None` is a slot never seen.
pub(crate) fn fresh_readings<'a, T: Copy>(
    slots: &'a [Option<T>],
    seen: &'a mut Vec<Option<Stamp>>,
    stamp: impl Fn(&T) -> Stamp + 'a,
) -> impl Iterator<Item = T> + 'a {
    if seen.len() < slots.len() {
        seen.resize(slots.len(), None);
    }
    slots
        .iter()
        .zip(seen.iter_mut())
        .filter_map(move |(reading, seen)| {
            let reading = (*reading)?;
            let stamp = stamp(&reading);
            (*seen != Some(stamp)).then(|| {
                *seen = Some(stamp);
                reading
            })
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fresh_readings_takes_each_reading_once_even_one_stamped_at_zero() {
        use std::time::Duration;
        let at = Duration::from_millis;
        let stamp = |&(_, stamp): &(u8, Stamp)| stamp;
        let mut seen = Vec::new();
        let slots = [Some((0, at(0))), None, Some((2, at(5)))];
        let taken: Vec<_> = fresh_readings(&slots, &mut seen, stamp).collect();
        assert_eq!(taken, vec![(0, at(0)), (2, at(5))]);
        assert_eq!(seen.len(), 3, "seen grows to the slots");
        assert_eq!(fresh_readings(&slots, &mut seen, stamp).count(), 0);
        let slots = [Some((0, at(0))), Some((1, at(7))), Some((2, at(9)))];
        let taken: Vec<_> = fresh_readings(&slots, &mut seen, stamp).collect();
        assert_eq!(taken, vec![(1, at(7)), (2, at(9))]);
    }

    #[test]
    fn a_wait_fires_once_for_many_changes_and_once_when_its_sender_goes() {
        let (sender, receiver) = watch::channel(0);
        let mut wait = ChangeWait::new(receiver);
        let mut context = Context::from_waker(Waker::noop());
        assert_eq!(wait.poll_change(&mut context), Poll::Pending);
        sender.send_replace(1);
        sender.send_replace(2);
        assert_eq!(wait.poll_change(&mut context), Poll::Ready(Change::New));
        assert_eq!(wait.poll_change(&mut context), Poll::Pending);
        sender.send_replace(3);
        assert_eq!(wait.poll_change(&mut context), Poll::Ready(Change::New));
        drop(sender);
        assert_eq!(wait.poll_change(&mut context), Poll::Ready(Change::Closed));
        assert_eq!(wait.poll_change(&mut context), Poll::Pending);
    }

    #[test]
    fn a_watcher_wakes_for_a_change_for_landmarks_and_for_the_end() {
        let (state_sender, state) = watch::channel(RobotState::default());
        let (command_sender, commands) = watch::channel(0u32);
        let (landmark_sender, landmarks) = mpsc::channel(4);
        let shutdown = CancellationToken::new();
        let mut wakes = Wakes::new(
            &shutdown,
            &state,
            vec![ChangeWait::boxed(&commands)],
            Some(landmarks),
        );
        let mut context = Context::from_waker(Waker::noop());
        assert_eq!(wakes.poll(&mut context), Poll::Pending);
        command_sender.send_replace(1);
        assert_eq!(wakes.poll(&mut context), Poll::Ready(Woke::Changed));
        assert_eq!(wakes.poll(&mut context), Poll::Pending);
        state_sender.send_modify(|state| state.updated_at = std::time::Duration::from_secs(1));
        assert_eq!(wakes.poll(&mut context), Poll::Ready(Woke::Changed));
        landmark_sender
            .try_send(LandmarkEvents::default())
            .expect("room");
        assert_eq!(wakes.poll(&mut context), Poll::Ready(Woke::Changed));
        assert_eq!(wakes.landmarks().count(), 1);
        assert_eq!(wakes.poll(&mut context), Poll::Pending);
        shutdown.cancel();
        assert_eq!(wakes.poll(&mut context), Poll::Ready(Woke::Shutdown));
    }

    #[test]
    fn waits_past_the_word_share_its_last_bit_and_still_wake_the_watcher() {
        let (_state_sender, state) = watch::channel(RobotState::default());
        let channels: Vec<_> = (0..40).map(|_| watch::channel(0u32)).collect();
        let waits = channels
            .iter()
            .map(|(_, receiver)| ChangeWait::boxed(receiver))
            .collect();
        let mut wakes = Wakes::new(&CancellationToken::new(), &state, waits, None);
        let mut context = Context::from_waker(Waker::noop());
        assert_eq!(wakes.poll(&mut context), Poll::Pending);
        for (sender, _) in [&channels[0], &channels[28], &channels[33], &channels[39]] {
            sender.send_replace(1);
            assert_eq!(wakes.poll(&mut context), Poll::Ready(Woke::Changed));
            assert_eq!(wakes.poll(&mut context), Poll::Pending);
        }
    }

    #[test]
    fn the_state_closing_ends_the_watch() {
        let (state_sender, state) = watch::channel(RobotState::default());
        let mut wakes = Wakes::new(&CancellationToken::new(), &state, Vec::new(), None);
        let mut context = Context::from_waker(Waker::noop());
        assert_eq!(wakes.poll(&mut context), Poll::Pending);
        drop(state_sender);
        assert_eq!(wakes.poll(&mut context), Poll::Ready(Woke::Shutdown));
    }
}
