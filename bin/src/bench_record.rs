//! Bench figures of recording and replay: what `--mcap` and `--rrd` cost a ten-minute
//! `hicks` run, and how fast `mage replay` goes through its recording.

use crate::replay::{ReplayOptions, run_replay};
use crate::{SimRunOptions, VizTarget, WorldChoice, run_sim};
use std::path::PathBuf;
use std::time::Duration;

/// The figures, by name: `record.mcap_overhead_pct`, `record.rrd_overhead_pct` (the wall
/// time a recording adds to the same run, in percent), `replay.real_time_factor`, and
/// the real-time factors and the file size behind them. Best of `repeats` per variant,
/// the variants interleaved so that a slow moment of the machine does not fall on one.
///
/// On Linux also the CPU time each variant cost the thread that ran it, the least over the
/// repeats: `record.{plain,mcap,rrd}_run_thread_cpu_ms`. A run's wall time also holds its
/// waits (for the MCAP writer or for Rerun at the end): the run's own thread's CPU time
/// tells the two apart.
///
/// # Errors
/// A run or the replay failed, or the temporary directory cannot be made.
pub fn record_figures(repeats: usize) -> anyhow::Result<Vec<(String, f64)>> {
    let dir = std::env::temp_dir().join(format!("mage-bench-record-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let mcap_path = dir.join("run.mcap");
    let rrd_path = dir.join("run.rrd");
    // `run_sim` runs its runtime on the calling thread, so this thread's costs are the run's.
    let run =
        |mcap: Option<PathBuf>, viz: VizTarget, thread: &mut LeastCpu| -> anyhow::Result<f64> {
            let mut options = SimRunOptions::new(WorldChoice::Builtin("hicks".into()));
            options.duration = Duration::from_secs(600);
            options.mcap = mcap;
            options.viz = viz;
            let before = thread_cpu_ns();
            let real_time_factor = run_sim(&options)?.summary.real_time_factor;
            thread.keep(before, thread_cpu_ns());
            Ok(real_time_factor)
        };
    let (mut plain, mut mcap, mut rrd, mut replay) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    let (mut plain_thread, mut mcap_thread, mut rrd_thread) = (
        LeastCpu::default(),
        LeastCpu::default(),
        LeastCpu::default(),
    );
    for _ in 0..repeats.max(1) {
        plain = plain.max(run(None, VizTarget::None, &mut plain_thread)?);
        // The last repeat's recording goes first: the kernel frees an overwritten file's
        // pages as it is truncated, which is no cost of recording.
        if mcap_path.exists() {
            std::fs::remove_file(&mcap_path)?;
        }
        mcap = mcap.max(run(
            Some(mcap_path.clone()),
            VizTarget::None,
            &mut mcap_thread,
        )?);
        if cfg!(feature = "rerun") {
            rrd = rrd.max(run(
                None,
                VizTarget::Save(rrd_path.clone()),
                &mut rrd_thread,
            )?);
        }
        let replayed = run_replay(&ReplayOptions {
            path: mcap_path.clone(),
            ..ReplayOptions::default()
        })?;
        replay = replay.max(replayed.result.summary.real_time_factor);
    }
    let mcap_bytes = std::fs::metadata(&mcap_path).map_or(0, |metadata| metadata.len());
    let overhead_pct = |with: f64| (plain / with - 1.0) * 100.0;
    let mut figures = vec![
        ("record.plain_real_time_factor".to_owned(), plain),
        ("record.mcap_real_time_factor".to_owned(), mcap),
        ("record.mcap_overhead_pct".to_owned(), overhead_pct(mcap)),
        (
            "record.mcap_mb_per_min".to_owned(),
            mcap_bytes as f64 / 1e6 / 10.0,
        ),
        ("replay.real_time_factor".to_owned(), replay),
    ];
    let cpu_figure = |variant: &str, least: LeastCpu| {
        let cpu_ms = least.cpu_ms?;
        Some((format!("record.{variant}_run_thread_cpu_ms"), cpu_ms))
    };
    figures.extend(cpu_figure("plain", plain_thread));
    figures.extend(cpu_figure("mcap", mcap_thread));
    if cfg!(feature = "rerun") {
        figures.push(("record.rrd_real_time_factor".to_owned(), rrd));
        figures.push(("record.rrd_overhead_pct".to_owned(), overhead_pct(rrd)));
        figures.extend(cpu_figure("rrd", rrd_thread));
    }
    if let Err(error) = std::fs::remove_dir_all(&dir) {
        tracing::warn!(%error, "bench: the temporary recordings were not removed");
    }
    Ok(figures)
}

/// The calling thread's time on the CPU so far, in nanoseconds, from the first of the three
/// numbers in `/proc/thread-self/schedstat` (Linux); `None` where it cannot be read.
fn thread_cpu_ns() -> Option<u64> {
    let schedstat = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    cpu_ns_of_schedstat(&schedstat)
}

fn cpu_ns_of_schedstat(schedstat: &str) -> Option<u64> {
    schedstat.split_whitespace().next()?.parse().ok()
}

/// The least CPU time, in milliseconds, of one variant's runs.
#[derive(Debug, Default, Clone, Copy)]
struct LeastCpu {
    cpu_ms: Option<f64>,
}

impl LeastCpu {
    fn keep(&mut self, before: Option<u64>, after: Option<u64>) {
        let Some(spent_ns) = after
            .zip(before)
            .and_then(|(after, before)| after.checked_sub(before))
        else {
            return;
        };
        let spent_ms = spent_ns as f64 / 1e6;
        self.cpu_ms = Some(self.cpu_ms.map_or(spent_ms, |kept| kept.min(spent_ms)));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cpu_time_is_the_first_number_of_schedstat() {
        assert_eq!(
            cpu_ns_of_schedstat("123456789 2000 17\n"),
            Some(123_456_789)
        );
        assert_eq!(cpu_ns_of_schedstat(""), None);
        assert_eq!(cpu_ns_of_schedstat("soon 2000 17"), None);
    }

    #[test]
    fn the_least_of_the_runs_is_kept_and_an_unreadable_run_is_left_out() {
        let mut least = LeastCpu::default();
        least.keep(None, Some(5_000_000));
        assert_eq!(least.cpu_ms, None);
        least.keep(Some(1_000_000), Some(31_000_000));
        least.keep(Some(40_000_000), Some(60_000_000));
        least.keep(Some(0), Some(90_000_000));
        assert_eq!(least.cpu_ms, Some(20.0));
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn this_threads_cpu_time_grows_as_it_works() {
        let before = thread_cpu_ns();
        let mut sum = 0u64;
        for round in 0..50_000_000u64 {
            sum = sum.wrapping_add(std::hint::black_box(round).rotate_left(7));
        }
        std::hint::black_box(sum);
        let after = thread_cpu_ns();
        assert!(before.is_some_and(|before| after.is_some_and(|after| after > before)));
    }
}
