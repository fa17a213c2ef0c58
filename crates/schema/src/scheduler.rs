//! The scheduler: one tokio task that runs every schema at the period the table gives it.

use crate::blackboard::{Blackboard, Goal, GoalRequest, MiddleSymbols};
use crate::combine::{Combination, PostedBias, combine};
use crate::period::{PeriodError, PeriodTable};
use crate::schema::{Schema, SchemaContext};
use hdrhistogram::Histogram;
use mage_robot::{MotorBias, Pose2D, RobotState, RunClock, Stamp};
use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll, Waker};
use std::time::Duration;
use tokio::sync::watch;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

/// A run that starts more than this after it was due is late: its next run is due one
/// period after it started. Within the grace the run keeps to its grid, so that the
/// few microseconds a task takes to wake do not make a schema drift (tokio's `Interval`
/// uses the same 5 ms).
pub const LATE_GRACE: Duration = Duration::from_millis(5);

/// The largest lateness the statistics tell apart; anything later counts as this.
const LATENESS_CEILING_US: u64 = 60_000_000;

/// When a schema that was due at `due` and started at `started` is next due.
///
/// The missed-tick policy: a late schema runs once and is rescheduled from when it ran,
/// never in a burst to catch up (tokio's `MissedTickBehavior::Delay`).
///
/// ```text
///  period 100 ms; something holds the task from 120 to 330 ms
///
///  due       0     100    200    300    400    500    600
///            │      │      :      :      │      │      │
///  runs      ●      ●             ●──────────●──────●──────●
///            0     100           330        430    530    630
///
///  The runs due at 200 and 300 were missed: one run at 330 (130 ms late) stands for
///  both, and the grid restarts from it. A run within LATE_GRACE of its due time keeps
///  the old grid (100, 200, 300, ...).
/// ```
#[must_use]
pub fn next_due(due: Instant, started: Instant, period: Duration) -> Instant {
    if started.saturating_duration_since(due) > LATE_GRACE {
        started + period
    } else {
        due + period
    }
}

/// Settings of the scheduler.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SchedulerConfig {
    pub combination: Combination,
    /// Besides after every wake that runs schemas, the combined bias (whose weights change
    /// as biases age) and the live statistics are republished this often; 0 turns the
    /// refresh off. It keeps the reactive layer's bias fresh while only slow schemas, or
    /// none, run. The refresh rides on the runs' wakes and wakes the task by itself only
    /// when no run comes within one refresh period after it is due, so the bias is never
    /// older than two refresh periods.
    pub refresh_period_ms: u64,
    /// The robot's pose in the map frame when the run starts.
    pub start_in_map: Pose2D,
    /// In real time, wake this long before a run is due and yield until it is: tokio's
    /// timer has millisecond granularity, so a plain sleep starts runs up to a millisecond
    /// late. Zero sleeps plainly. Must be zero under paused time, where the run's clock
    /// does not move while a task keeps yielding.
    pub precise_wake: Duration,
}

impl Default for SchedulerConfig {
    fn default() -> Self {
        Self {
            combination: Combination::Decay,
            refresh_period_ms: 250,
            start_in_map: Pose2D::identity(),
            precise_wake: Duration::ZERO,
        }
    }
}

/// The channels the scheduler reads and writes.
#[derive(Debug)]
pub struct SchedulerLinks {
    /// The drivers' state vector.
    pub state: watch::Receiver<RobotState>,
    /// The planner's period table.
    pub periods: watch::Receiver<PeriodTable>,
    /// The planner's goals, copied into the blackboard as they change.
    pub goals: watch::Receiver<GoalRequest>,
    /// The combined motor bias, for the reactive layer.
    pub bias: watch::Sender<Option<MotorBias>>,
    pub clock: RunClock,
}

/// A scheduler that cannot be built.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SchedulerError {
    /// Two schemas answer to the same name, so the period table could not tell them apart.
    #[error("two schemas are named `{name}`")]
    DuplicateSchema { name: &'static str },
}

/// One schema's record.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SchemaStats {
    pub name: &'static str,
    /// The period in force (at the end of the run, for a report).
    pub period_ms: u64,
    pub run_count: u64,
    /// CPU time spent in the schema's `run`, measured by the wall clock (under paused
    /// time the run's clock does not move while a schema runs).
    pub busy_total: Duration,
    pub busy_max: Duration,
    /// How long after it was due each run started.
    pub lateness_p50: Duration,
    pub lateness_p99: Duration,
    pub lateness_max: Duration,
}

/// The scheduler's statistics, live on a `watch` channel and at the end in the report.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SchedulerStats {
    pub schemas: Vec<SchemaStats>,
    /// Period-table entries the scheduler refused (names of schemas it does not have).
    pub config_errors: Vec<PeriodError>,
    /// Escapes the boredom schema began.
    pub stuck_escapes: u64,
    /// The 99th percentile of lateness over the runs of all schemas together: the
    /// figure for the table as a whole, where a slow schema's few runs would make its
    /// own p99 little more than its maximum.
    pub lateness_p99_all: Duration,
    /// When these statistics were taken.
    pub at: Stamp,
}

impl SchedulerStats {
    /// The record of the schema called `name`.
    #[must_use]
    pub fn schema(&self, name: &str) -> Option<&SchemaStats> {
        self.schemas.iter().find(|stats| stats.name == name)
    }

    /// How many times the schema called `name` ran (0 if there is none).
    #[must_use]
    pub fn run_count(&self, name: &str) -> u64 {
        self.schema(name).map_or(0, |stats| stats.run_count)
    }
}

/// What a finished scheduler hands back: its statistics and the blackboard with all the
/// middle layer's products (the grid, the maps) for saving.
#[derive(Debug)]
pub struct SchedulerReport {
    pub stats: SchedulerStats,
    pub blackboard: Blackboard,
}

struct Slot {
    schema: Box<dyn Schema>,
    name: &'static str,
    period_ms: u64,
    /// Bumped whenever the schedule of this schema changes; heap entries of an older
    /// generation are skipped.
    generation: u64,
    last_started: Option<Instant>,
    bias: Option<MotorBias>,
    bias_sequence: u64,
    run_count: u64,
    busy_total: Duration,
    busy_max: Duration,
    lateness_us: Option<Histogram<u64>>,
}

impl Slot {
    fn stats(&self) -> SchemaStats {
        let quantile = |q: f64| {
            self.lateness_us.as_ref().map_or(Duration::ZERO, |h| {
                Duration::from_micros(h.value_at_quantile(q))
            })
        };
        SchemaStats {
            name: self.name,
            period_ms: self.period_ms,
            run_count: self.run_count,
            busy_total: self.busy_total,
            busy_max: self.busy_max,
            lateness_p50: quantile(0.5),
            lateness_p99: quantile(0.99),
            lateness_max: self
                .lateness_us
                .as_ref()
                .map_or(Duration::ZERO, |h| Duration::from_micros(h.max())),
        }
    }
}

/// Why the scheduler's wait ended.
enum Wake {
    Shutdown,
    /// The table changed (`true`) or its sender is gone; with the receiver, to wait again.
    Periods(bool, watch::Receiver<PeriodTable>),
    Goals(bool, watch::Receiver<GoalRequest>),
    Due,
}

/// A wait for the next change on a `watch` channel that owns its receiver and hands it
/// back, so that it can live across many wakes of the scheduler's loop.
type NextChange<T> = Pin<Box<dyn Future<Output = (bool, watch::Receiver<T>)> + Send>>;

fn next_change<T: Send + Sync + 'static>(mut receiver: watch::Receiver<T>) -> NextChange<T> {
    Box::pin(async move {
        let open = receiver.changed().await.is_ok();
        (open, receiver)
    })
}

/// `tokio::task::yield_now`, but deaf to other wakes of the task while it yields.
///
/// `yield_now` hands the task's waker to the runtime, which wakes it once every task
/// already woken, and every task those wake in turn, has run: that is what lets the
/// writers of this instant go first. But any other wake of the task in the meantime
/// (the watches above, registered across the loop, fire when the planner writes) would
/// end the yield early, before the writer's chain has finished. This yield hands the
/// runtime a waker of its own and ends only when that one fires.
struct YieldOnce {
    signal: Arc<YieldSignal>,
}

#[derive(Default)]
struct YieldSignal {
    fired: AtomicBool,
    task: Mutex<Option<Waker>>,
}

impl std::task::Wake for YieldSignal {
    fn wake(self: Arc<Self>) {
        self.wake_by_ref();
    }

    fn wake_by_ref(self: &Arc<Self>) {
        self.fired.store(true, Ordering::Release);
        let task = self
            .task
            .lock()
            .map(|mut task| task.take())
            .unwrap_or_default();
        if let Some(task) = task {
            task.wake();
        }
    }
}

impl YieldOnce {
    fn new() -> Self {
        Self {
            signal: Arc::new(YieldSignal::default()),
        }
    }

    async fn yield_now(&self) {
        self.signal.fired.store(false, Ordering::Release);
        let waker = Waker::from(Arc::clone(&self.signal));
        let mut inner = std::pin::pin!(tokio::task::yield_now());
        let mut handed_over = false;
        std::future::poll_fn(|context| {
            if handed_over && !self.signal.fired.load(Ordering::Acquire) {
                // Woken by something else: keep waiting, but wake the task's newest waker.
                if let Ok(mut task) = self.signal.task.lock()
                    && !task
                        .as_ref()
                        .is_some_and(|task| task.will_wake(context.waker()))
                {
                    *task = Some(context.waker().clone());
                }
                return Poll::Pending;
            }
            if !handed_over {
                if let Ok(mut task) = self.signal.task.lock() {
                    *task = Some(context.waker().clone());
                }
                handed_over = true;
            }
            // The first poll hands the runtime our waker; the poll after it fired ends.
            inner.as_mut().poll(&mut Context::from_waker(&waker))
        })
        .await;
    }
}

/// Runs the middle layer's schemas, each at its period from the [`PeriodTable`], all in
/// one task, deterministically under paused time.
///
/// # Timing conventions
///
/// - A schema's first run is at the instant it is turned on (t = 0 for a schema the
///   initial table turns on), then every period: over a span of `D` from its start it
///   runs `⌈D / period⌉` times, at `0, period, 2·period, ...` (a run due exactly at the
///   end of the span does not happen if the run ends then).
/// - A table or goal written at instant `t` applies to the runs due at `t` and after:
///   the scheduler yields once when it wakes, so writers woken at the same instant go
///   first. A shutdown at `t` likewise ends the run before the runs due at `t`.
/// - A new period takes effect at once: the next run is due one new period after the
///   last one started (or now, if that is past). A period of 0 stops the schema at once:
///   its stop hook runs and its bias is withdrawn.
/// - Missed ticks: see [`next_due`].
///
/// After every run the posted biases are combined ([`Combination`]) and sent to the
/// reactive layer; the blackboard's symbols go to the planner when they change.
pub struct Scheduler {
    slots: Vec<Slot>,
    heap: BinaryHeap<Reverse<(Instant, usize, u64)>>,
    blackboard: Blackboard,
    config: SchedulerConfig,
    links: SchedulerLinks,
    epoch: Instant,
    bias_sequence: u64,
    config_errors: Vec<PeriodError>,
    stats_sender: watch::Sender<SchedulerStats>,
    symbols_sender: watch::Sender<MiddleSymbols>,
    /// Lateness of every run of every schema, in microseconds.
    lateness_all_us: Option<Histogram<u64>>,
    observers: Vec<Observer>,
}

/// A read-only tap on the blackboard for the measuring and viewing side (see
/// [`Scheduler::add_observer`]).
pub type Observer = Box<dyn FnMut(Stamp, &Blackboard) + Send>;

impl std::fmt::Debug for Scheduler {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        formatter
            .debug_struct("Scheduler")
            .field("schemas", &self.schema_names())
            .field("config", &self.config)
            .finish_non_exhaustive()
    }
}

impl Scheduler {
    /// A scheduler for `schemas`.
    ///
    /// # Errors
    /// Two schemas with the same name.
    pub fn new(
        schemas: Vec<Box<dyn Schema>>,
        config: SchedulerConfig,
        links: SchedulerLinks,
    ) -> Result<Self, SchedulerError> {
        let mut slots: Vec<Slot> = Vec::with_capacity(schemas.len());
        for schema in schemas {
            let name = schema.name();
            if slots.iter().any(|slot| slot.name == name) {
                return Err(SchedulerError::DuplicateSchema { name });
            }
            let lateness_us = Histogram::new_with_max(LATENESS_CEILING_US, 2)
                .inspect_err(|error| tracing::warn!(schema = name, ?error, "no lateness histogram"))
                .ok();
            slots.push(Slot {
                schema,
                name,
                period_ms: 0,
                generation: 0,
                last_started: None,
                bias: None,
                bias_sequence: 0,
                run_count: 0,
                busy_total: Duration::ZERO,
                busy_max: Duration::ZERO,
                lateness_us,
            });
        }
        let (stats_sender, _) = watch::channel(SchedulerStats::default());
        let blackboard = Blackboard::new(config.start_in_map);
        // The first symbols already carry the start pose, so a reader never sees the
        // identity correction of an empty default.
        let first_symbols = blackboard.symbols(&links.state.borrow(), Stamp::ZERO);
        let (symbols_sender, _) = watch::channel(first_symbols);
        Ok(Self {
            slots,
            heap: BinaryHeap::new(),
            blackboard,
            epoch: links.clock.instant_of(Stamp::ZERO),
            config,
            links,
            bias_sequence: 0,
            config_errors: Vec::new(),
            stats_sender,
            symbols_sender,
            lateness_all_us: Histogram::new_with_max(LATENESS_CEILING_US, 2).ok(),
            observers: Vec::new(),
        })
    }

    /// The names of the schemas, in the order they were given.
    #[must_use]
    pub fn schema_names(&self) -> Vec<&'static str> {
        self.slots.iter().map(|slot| slot.name).collect()
    }

    /// Live statistics, refreshed every `refresh_period_ms` and at the end.
    #[must_use]
    pub fn stats(&self) -> watch::Receiver<SchedulerStats> {
        self.stats_sender.subscribe()
    }

    /// The middle layer's symbols for the planner.
    #[must_use]
    pub fn symbols(&self) -> watch::Receiver<MiddleSymbols> {
        self.symbols_sender.subscribe()
    }

    /// Adds a read-only observer of the blackboard, called with the time at every refresh
    /// (see [`SchedulerConfig::refresh_period_ms`]) and once at the end: the way the
    /// viewer and the recorder see the middle layer's products (the grid, the graph)
    /// while it runs, without being schemas in the period table. An observer that wants
    /// a slower pace skips calls itself; it must be quick, since it runs in the
    /// scheduler's task.
    pub fn add_observer(&mut self, observer: impl FnMut(Stamp, &Blackboard) + Send + 'static) {
        self.observers.push(Box::new(observer));
    }

    /// The blackboard, to seed products (a prior map) before the run.
    pub fn blackboard_mut(&mut self) -> &mut Blackboard {
        &mut self.blackboard
    }

    /// Runs the schemas until `shutdown` is cancelled, then runs the stop hooks of the
    /// schemas that are on, sends a zero bias, and reports.
    pub async fn run(mut self, shutdown: CancellationToken) -> SchedulerReport {
        let started = Instant::now();
        let table = self.links.periods.borrow_and_update().clone();
        self.apply_table(&table, started);
        let request = self.links.goals.borrow_and_update().clone();
        self.apply_goal(&request);
        self.publish_bias(started);
        let refresh_period = Duration::from_millis(self.config.refresh_period_ms);
        let mut next_refresh = (!refresh_period.is_zero()).then(|| started + refresh_period);
        let (mut periods_open, mut goals_open) = (true, true);
        // The shutdown future and the timer live across the loop: registering a new
        // waiter and a new timer entry at every wake is most of a wake's cost.
        let cancelled = shutdown.cancelled();
        tokio::pin!(cancelled);
        let timer = tokio::time::sleep_until(started);
        tokio::pin!(timer);
        // Likewise the waits for a new table or goal: each watches a clone of the
        // receiver and is made anew only when it fires, not at every wake.
        let mut periods_change = next_change(self.links.periods.clone());
        let mut goals_change = next_change(self.links.goals.clone());
        let same_instant_yield = YieldOnce::new();

        loop {
            let next_run = self.heap.peek().map(|Reverse((due, _, _))| *due);
            // The refresh rides on the runs' wakes: it gets a wake of its own only when
            // no run comes within a refresh period after it is due, so it never adds a
            // timer wake (or lateness) while schemas run often.
            let wake_at = match (next_run, next_refresh) {
                (Some(run), Some(refresh)) if run <= refresh + refresh_period => Some(run),
                (Some(_), Some(refresh)) => Some(refresh),
                (run, refresh) => run.or(refresh),
            };
            if wake_at.is_none_or(|at| at > Instant::now()) {
                if let Some(at) = wake_at {
                    // In real time, wake early and yield up to the due instant (see
                    // `SchedulerConfig::precise_wake`).
                    let early = at.checked_sub(self.config.precise_wake).unwrap_or(at);
                    if timer.deadline() != early {
                        timer.as_mut().reset(early);
                    }
                }
                let wake = tokio::select! {
                    biased;
                    () = &mut cancelled => Wake::Shutdown,
                    (open, receiver) = &mut periods_change, if periods_open => {
                        Wake::Periods(open, receiver)
                    }
                    (open, receiver) = &mut goals_change, if goals_open => {
                        Wake::Goals(open, receiver)
                    }
                    () = &mut timer, if wake_at.is_some() => Wake::Due,
                };
                if let (Wake::Due, Some(at)) = (&wake, wake_at)
                    && !self.config.precise_wake.is_zero()
                {
                    while Instant::now() < at {
                        tokio::task::yield_now().await;
                    }
                }
                match wake {
                    Wake::Shutdown => break,
                    Wake::Periods(open, receiver) => {
                        periods_open = open;
                        periods_change = next_change(receiver);
                        // The watch sees every write, also those already taken on a
                        // run's wake; only a new one is taken.
                        if open {
                            self.take_table(Instant::now());
                        }
                        continue;
                    }
                    Wake::Goals(open, receiver) => {
                        goals_open = open;
                        goals_change = next_change(receiver);
                        if open {
                            self.take_goal(Instant::now());
                        }
                        continue;
                    }
                    // Writers woken at this same instant (the planner at a phase
                    // boundary) go first, so that what they write applies now.
                    Wake::Due => same_instant_yield.yield_now().await,
                }
            }
            if shutdown.is_cancelled() {
                break;
            }
            let now = Instant::now();
            if periods_open {
                match self.links.periods.has_changed() {
                    Ok(true) => self.take_table(now),
                    Ok(false) => {}
                    Err(_) => {
                        self.take_table(now);
                        periods_open = false;
                    }
                }
            }
            if goals_open {
                match self.links.goals.has_changed() {
                    Ok(true) => self.take_goal(now),
                    Ok(false) => {}
                    Err(_) => {
                        self.take_goal(now);
                        goals_open = false;
                    }
                }
            }
            let ran = self.run_due(now);
            if let Some(refresh) = next_refresh
                && refresh <= now
            {
                if !ran {
                    self.publish_bias(now);
                }
                self.publish_stats(now);
                self.notify_observers(now);
                // The refresh keeps its own grid (250, 500, ...), however late it rode.
                let mut next = refresh + refresh_period;
                while next <= now {
                    next += refresh_period;
                }
                next_refresh = Some(next);
            }
        }
        self.finish()
    }

    /// Applies the table if it is one this scheduler has not seen. A writer that writes
    /// and then drops its sender (the planner at the end of a mission) leaves a last
    /// table that must still be taken, which `has_changed` (an error once the channel is
    /// closed) would not tell.
    fn take_table(&mut self, now: Instant) {
        let table = {
            let latest = self.links.periods.borrow_and_update();
            latest.has_changed().then(|| latest.clone())
        };
        if let Some(table) = table {
            self.apply_table(&table, now);
        }
    }

    /// Applies the goal if it is one this scheduler has not seen (see [`Self::take_table`]).
    fn take_goal(&mut self, now: Instant) {
        let request = {
            let latest = self.links.goals.borrow_and_update();
            latest.has_changed().then(|| latest.clone())
        };
        if let Some(request) = request {
            self.apply_goal(&request);
            self.publish_symbols(now);
        }
    }

    fn stamp_of(&self, instant: Instant) -> Stamp {
        instant.saturating_duration_since(self.epoch)
    }

    fn apply_goal(&mut self, request: &GoalRequest) {
        tracing::debug!(
            id = request.id,
            waypoints = request.waypoints.len(),
            "new goal"
        );
        self.blackboard.goal = Goal::from_request(request);
    }

    fn apply_table(&mut self, table: &PeriodTable, now: Instant) {
        let known = self.schema_names();
        for error in table.unknown_names(&known) {
            if !self.config_errors.contains(&error) {
                tracing::error!(%error, "period table entry ignored: no such schema");
                self.config_errors.push(error);
            }
        }
        let stamp = self.stamp_of(now);
        for index in 0..self.slots.len() {
            let slot = &mut self.slots[index];
            let old_period_ms = slot.period_ms;
            let new_period_ms = table.period_ms(slot.name);
            if old_period_ms == new_period_ms {
                continue;
            }
            slot.period_ms = new_period_ms;
            slot.generation += 1;
            let state = self.links.state.borrow();
            let mut context = SchemaContext::new(
                stamp,
                new_period_ms,
                &state,
                &mut self.blackboard,
                &mut slot.bias,
            );
            if new_period_ms == 0 {
                tracing::debug!(schema = slot.name, "stopping");
                slot.schema.stop(&mut context);
                slot.bias = None;
                continue;
            }
            let due = if old_period_ms == 0 {
                tracing::debug!(schema = slot.name, period_ms = new_period_ms, "starting");
                slot.schema.start(&mut context);
                now
            } else {
                slot.last_started.map_or(now, |last| {
                    (last + Duration::from_millis(new_period_ms)).max(now)
                })
            };
            drop(state);
            if slot.bias.is_some() {
                self.bias_sequence += 1;
                slot.bias_sequence = self.bias_sequence;
            }
            self.heap.push(Reverse((due, index, slot.generation)));
        }
        self.publish_bias(now);
        self.publish_symbols(now);
    }

    /// Runs every schema that is due by `now`, then publishes the combined bias and the
    /// symbols once for the lot (the reactive layer and the planner see them at the same
    /// instant either way). Returns whether anything ran.
    fn run_due(&mut self, now: Instant) -> bool {
        let mut last_started = None;
        // One reading of the wall clock per run: the end of one run is the start of the
        // next (`busy` then includes the few nanoseconds of the heap between them).
        let mut busy_clock = BusyClock::start();
        while let Some(&Reverse((due, index, generation))) = self.heap.peek() {
            if due > now {
                break;
            }
            self.heap.pop();
            let Some(slot) = self.slots.get(index) else {
                continue;
            };
            if slot.generation != generation || slot.period_ms == 0 {
                continue;
            }
            // Under paused time the clock stands still while schemas run, so the first
            // run of a wake starts at `now` without asking the clock again; in real time
            // each run starts when the one before it ends.
            let started = if self.config.precise_wake.is_zero() && last_started.is_none() {
                now
            } else {
                Instant::now()
            };
            self.run_one(index, due, started, &mut busy_clock);
            let slot = &self.slots[index];
            let next = next_due(due, started, Duration::from_millis(slot.period_ms));
            self.heap.push(Reverse((next, index, generation)));
            last_started = Some(started);
        }
        if let Some(started) = last_started {
            self.publish_bias(started);
            self.publish_symbols(started);
        }
        last_started.is_some()
    }

    fn run_one(
        &mut self,
        index: usize,
        due: Instant,
        started: Instant,
        busy_clock: &mut BusyClock,
    ) {
        let stamp = self.stamp_of(started);
        let slot = &mut self.slots[index];
        let bias_before = slot.bias;
        let state = self.links.state.borrow();
        let mut context = SchemaContext::new(
            stamp,
            slot.period_ms,
            &state,
            &mut self.blackboard,
            &mut slot.bias,
        );
        slot.schema.run(&mut context);
        let busy = busy_clock.lap();
        drop(state);
        if slot.bias.is_some() && slot.bias != bias_before {
            self.bias_sequence += 1;
            slot.bias_sequence = self.bias_sequence;
        }
        slot.last_started = Some(started);
        slot.run_count += 1;
        slot.busy_total += busy;
        slot.busy_max = slot.busy_max.max(busy);
        let lateness_us =
            u64::try_from(started.saturating_duration_since(due).as_micros()).unwrap_or(u64::MAX);
        if let Some(histogram) = slot.lateness_us.as_mut() {
            histogram.saturating_record(lateness_us);
        }
        if let Some(histogram) = self.lateness_all_us.as_mut() {
            histogram.saturating_record(lateness_us);
        }
    }

    fn publish_bias(&self, now: Instant) {
        let posted = self.slots.iter().filter_map(|slot| {
            slot.bias.map(|bias| PostedBias {
                bias,
                period_ms: slot.period_ms,
                sequence: slot.bias_sequence,
            })
        });
        let combined = combine(posted, self.config.combination, self.stamp_of(now));
        self.links.bias.send_replace(Some(combined));
    }

    fn publish_symbols(&self, now: Instant) {
        let symbols = {
            let state = self.links.state.borrow();
            self.blackboard.symbols(&state, self.stamp_of(now))
        };
        self.symbols_sender.send_if_modified(|current| {
            let unchanged = MiddleSymbols {
                updated_at: current.updated_at,
                ..symbols
            } == *current;
            if !unchanged {
                *current = symbols;
            }
            !unchanged
        });
    }

    fn current_stats(&self, now: Instant) -> SchedulerStats {
        SchedulerStats {
            schemas: self.slots.iter().map(Slot::stats).collect(),
            config_errors: self.config_errors.clone(),
            stuck_escapes: self.blackboard.stuck_escapes,
            lateness_p99_all: self.lateness_all_us.as_ref().map_or(Duration::ZERO, |h| {
                Duration::from_micros(h.value_at_quantile(0.99))
            }),
            at: self.stamp_of(now),
        }
    }

    fn notify_observers(&mut self, now: Instant) {
        let stamp = self.stamp_of(now);
        for observer in &mut self.observers {
            observer(stamp, &self.blackboard);
        }
    }

    fn publish_stats(&self, now: Instant) {
        // Percentiles cost a walk over each histogram: skip them when nobody watches.
        if self.stats_sender.receiver_count() == 0 {
            return;
        }
        self.stats_sender.send_replace(self.current_stats(now));
    }

    fn finish(mut self) -> SchedulerReport {
        let now = Instant::now();
        let stamp = self.stamp_of(now);
        for slot in self.slots.iter_mut().filter(|slot| slot.period_ms > 0) {
            let state = self.links.state.borrow();
            let mut context = SchemaContext::new(
                stamp,
                slot.period_ms,
                &state,
                &mut self.blackboard,
                &mut slot.bias,
            );
            slot.schema.stop(&mut context);
            drop(state);
            slot.bias = None;
        }
        self.publish_bias(now);
        self.publish_symbols(now);
        self.notify_observers(now);
        let stats = self.current_stats(now);
        self.stats_sender.send_replace(stats.clone());
        tracing::info!(
            runs = stats
                .schemas
                .iter()
                .map(|schema| schema.run_count)
                .sum::<u64>(),
            escapes = stats.stuck_escapes,
            "scheduler ended"
        );
        SchedulerReport {
            stats,
            blackboard: self.blackboard,
        }
    }
}

/// Measures the CPU cost of schema runs. This is the one place in the library that reads
/// the wall clock: under paused time the run's clock stands still while a schema computes.
struct BusyClock(std::time::Instant);

#[allow(
    clippy::disallowed_methods,
    reason = "measures the CPU cost of a schema run, not the run's time"
)]
impl BusyClock {
    fn start() -> Self {
        Self(std::time::Instant::now())
    }

    /// The time since the last lap (or the start).
    fn lap(&mut self) -> Duration {
        let now = std::time::Instant::now();
        let lap = now.saturating_duration_since(self.0);
        self.0 = now;
        lap
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(base: Instant, millis: u64) -> Instant {
        base + Duration::from_millis(millis)
    }

    #[tokio::test(start_paused = true)]
    async fn a_run_on_time_keeps_to_its_grid() {
        let base = Instant::now();
        let period = Duration::from_millis(100);
        assert_eq!(
            next_due(at(base, 200), at(base, 200), period),
            at(base, 300)
        );
        // Within the grace: still on the grid, no drift.
        assert_eq!(
            next_due(at(base, 200), at(base, 204), period),
            at(base, 300)
        );
    }

    #[tokio::test(start_paused = true)]
    async fn a_late_run_is_rescheduled_from_when_it_ran_never_in_a_burst() {
        let base = Instant::now();
        let period = Duration::from_millis(100);
        // Due at 200, ran at 330 (the ticks of 200 and 300 missed): next at 430, not 300.
        assert_eq!(
            next_due(at(base, 200), at(base, 330), period),
            at(base, 430)
        );
        assert_eq!(
            next_due(at(base, 200), at(base, 206), period),
            at(base, 306)
        );
    }
}
