//! The scheduler's dispatch overhead per schema run, under paused time: each run of a
//! schema that does nothing costs the heap, the timer, the state borrow, the bias
//! combination and the sends. Target: under 1 µs per run.
//!
//! Measured (2026-12-13, release, a 2-core machine shared with other builds, so noisy):
//!
//! | case                     | per virtual second | per run  |
//! |--------------------------|--------------------|----------|
//! | 8 schemas due together   | 3.94 ms, 8000 runs | 0.49 µs  |
//! | 1 schema at 1 ms         | 1.70 ms, 1000 runs | 1.70 µs  |
//! | 8 schemas staggered      | 1.61 ms, ~1000 runs| 1.6 µs   |
//!
//! Runs that share a wake meet the target; a run that needs its own timer wake costs
//! about 1.6 µs, most of it tokio's timer, the task wake-up and the deliberate
//! `yield_now` of the same-instant convention, not the dispatch itself.

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use mage_robot::{RobotState, RunClock};
use mage_schema::{
    GoalRequest, PeriodTable, Scheduler, SchedulerConfig, SchedulerLinks, Schema, SchemaContext,
};
use std::hint::black_box;
use std::time::Duration;
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

const NAMES: [&str; 8] = ["s0", "s1", "s2", "s3", "s4", "s5", "s6", "s7"];
const VIRTUAL_SPAN: Duration = Duration::from_secs(1);

/// A schema that does next to nothing, so that what is measured is the scheduler.
struct Idle(&'static str);

impl Schema for Idle {
    fn name(&self) -> &'static str {
        self.0
    }
    fn run(&mut self, context: &mut SchemaContext<'_>) {
        black_box(context.now);
    }
}

/// Runs `count` schemas at 1 ms for one virtual second; `staggered` offsets their phase
/// so that every run needs its own timer wake, instead of all of them sharing one.
async fn one_virtual_second(count: usize, staggered: bool) -> u64 {
    let table: PeriodTable = NAMES[..count].iter().map(|name| (*name, 1)).collect();
    let (_state_sender, state) = watch::channel(RobotState::default());
    let (periods_sender, periods) = watch::channel(if staggered {
        PeriodTable::new()
    } else {
        table.clone()
    });
    let (_goals, goals) = watch::channel(GoalRequest::default());
    let (bias, _bias) = watch::channel(None);
    let links = SchedulerLinks {
        state,
        periods,
        goals,
        bias,
        clock: RunClock::start(),
    };
    let schemas: Vec<Box<dyn Schema>> = NAMES[..count]
        .iter()
        .map(|name| Box::new(Idle(name)) as Box<dyn Schema>)
        .collect();
    let scheduler = Scheduler::new(schemas, SchedulerConfig::default(), links)
        .expect("the bench is well formed");
    let shutdown = CancellationToken::new();
    let task = tokio::spawn(scheduler.run(shutdown.clone()));
    if staggered {
        // Turned on 1 ms apart with a period of `count` ms: one run every millisecond,
        // each with its own timer wake.
        for name in &NAMES[..count] {
            periods_sender.send_modify(|table| table.set(name, count as u64));
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
    }
    tokio::time::sleep(VIRTUAL_SPAN).await;
    shutdown.cancel();
    let report = task.await.expect("the bench is well formed");
    report
        .stats
        .schemas
        .iter()
        .map(|schema| schema.run_count)
        .sum()
}

fn dispatch(criterion: &mut Criterion) {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .start_paused(true)
        .build()
        .expect("the bench is well formed");
    let mut group = criterion.benchmark_group("dispatch");
    for (label, count, staggered) in [
        ("8 schemas due together", 8, false),
        ("1 schema", 1, false),
        ("8 schemas staggered", 8, true),
    ] {
        let runs = runtime.block_on(one_virtual_second(count, staggered));
        group.throughput(Throughput::Elements(runs));
        group.bench_function(label, |bencher| {
            bencher.iter(|| runtime.block_on(one_virtual_second(count, staggered)));
        });
    }
    group.finish();
}

criterion_group!(benches, dispatch);
criterion_main!(benches);
