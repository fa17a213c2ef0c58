//! Bench figures of recording and replay: what `--mcap` and `--rrd` cost a ten-minute
//! `hicks` run and a minute at the robot's pace, how fast the writer gets a recording to
//! disk against a plain write loop, and how fast and in how much memory `mage replay` goes
//! through a recording.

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
    figures.extend(writer_figures(&mcap_path, mcap)?);
    figures.extend(realtime_cpu_figures(&dir)?);
    figures.extend(replay_peak_rss_mb(&dir)?);
    if let Err(error) = std::fs::remove_dir_all(&dir) {
        tracing::warn!(%error, "bench: the temporary recordings were not removed");
    }
    Ok(figures)
}

/// `record.writer_mb_per_s`: what the writer thread alone reaches, the ten-minute
/// recording's messages handed to it as ready bytes and written again, compressed and
/// chunked (`crate::record::writer_throughput`), next to `record.raw_write_mb_per_s`, the
/// bytes of the same file written to the same disk by a plain loop of 1 MiB writes, and
/// their ratio, `record.writer_efficiency`. `record.run_to_disk_mb_per_s` is the rate a
/// recorded run reached: its file over its wall time (the run waits for the writer).
fn writer_figures(
    mcap_path: &std::path::Path,
    mcap_real_time_factor: f64,
) -> anyhow::Result<Vec<(String, f64)>> {
    use std::io::Write as _;
    let bytes = std::fs::read(mcap_path)?;
    let megabytes = bytes.len() as f64 / 1e6;
    let run_wall_s = 600.0 / mcap_real_time_factor;
    let (written, writer_time) =
        crate::record::writer_throughput(mcap_path, &mcap_path.with_extension("again"))?;
    std::fs::remove_file(mcap_path.with_extension("again"))?;
    let copy = mcap_path.with_extension("copy");
    let started = wall_now();
    {
        let mut file = std::io::BufWriter::with_capacity(1 << 20, std::fs::File::create(&copy)?);
        for piece in bytes.chunks(1 << 20) {
            file.write_all(piece)?;
        }
        file.flush()?;
    }
    let raw_s = started.elapsed().as_secs_f64();
    std::fs::remove_file(&copy)?;
    let writer = written as f64 / 1e6 / writer_time.as_secs_f64().max(1e-9);
    let raw = megabytes / raw_s.max(1e-9);
    Ok(vec![
        (
            "record.run_to_disk_mb_per_s".to_owned(),
            megabytes / run_wall_s,
        ),
        ("record.writer_mb_per_s".to_owned(), writer),
        ("record.raw_write_mb_per_s".to_owned(), raw),
        ("record.writer_efficiency".to_owned(), writer / raw),
    ])
}

/// `record.realtime_cpu_pct` (and `record.realtime_rrd_cpu_pct`): what recording costs a
/// run at the robot's pace, the process's CPU time during a 60 s `--realtime` run with
/// `--mcap` (`--rrd`) less that of the same run recording nothing, as a percentage of one
/// core over the minute.
fn realtime_cpu_figures(dir: &std::path::Path) -> anyhow::Result<Vec<(String, f64)>> {
    const SECONDS: u64 = 60;
    let cpu_of = |mcap: Option<PathBuf>, viz: VizTarget| -> anyhow::Result<Option<f64>> {
        let mut options = SimRunOptions::new(WorldChoice::Builtin("hicks".into()));
        options.duration = Duration::from_secs(SECONDS);
        options.realtime = true;
        options.mcap = mcap;
        options.viz = viz;
        let before = process_cpu_s();
        run_sim(&options)?;
        Ok(process_cpu_s()
            .zip(before)
            .map(|(after, before)| after - before))
    };
    let plain = cpu_of(None, VizTarget::None)?;
    let mcap = cpu_of(Some(dir.join("realtime.mcap")), VizTarget::None)?;
    let pct = |with: Option<f64>| {
        with.zip(plain)
            .map(|(with, plain)| (with - plain) / SECONDS as f64 * 100.0)
    };
    let mut figures = Vec::new();
    figures.extend(pct(mcap).map(|pct| ("record.realtime_cpu_pct".to_owned(), pct)));
    if cfg!(feature = "rerun") {
        let rrd = cpu_of(None, VizTarget::Save(dir.join("realtime.rrd")))?;
        figures.extend(pct(rrd).map(|pct| ("record.realtime_rrd_cpu_pct".to_owned(), pct)));
    }
    Ok(figures)
}

/// `replay.peak_rss_mb`: the peak resident memory of `mage replay` on a recording of more
/// than 500 MB (25 simulated minutes), in a process of its own.
fn replay_peak_rss_mb(dir: &std::path::Path) -> anyhow::Result<Vec<(String, f64)>> {
    let path = dir.join("long.mcap");
    let mut options = SimRunOptions::new(WorldChoice::Builtin("hicks".into()));
    options.duration = Duration::from_secs(25 * 60);
    options.mcap = Some(path.clone());
    run_sim(&options)?;
    let file_mb = std::fs::metadata(&path)?.len() as f64 / 1e6;
    let mut child = std::process::Command::new(std::env::current_exe()?)
        .arg("replay")
        .arg(&path)
        .arg("--out")
        .arg(dir.join("long-replay"))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()?;
    // The high-water mark only grows: its last reading before the child exits is the peak.
    let status = format!("/proc/{}/status", child.id());
    let mut peak_kb = None;
    while child.try_wait()?.is_none() {
        if let Some(kb) = std::fs::read_to_string(&status)
            .ok()
            .as_deref()
            .and_then(vm_hwm_kb)
        {
            peak_kb = Some(kb);
        }
        wall_sleep(Duration::from_millis(20));
    }
    Ok(peak_kb
        .map(|kb| {
            vec![
                ("replay.peak_rss_mb".to_owned(), kb as f64 / 1e3),
                ("replay.recording_mb".to_owned(), file_mb),
            ]
        })
        .unwrap_or_default())
}

/// `VmHWM` of a `/proc/PID/status`, in kB.
fn vm_hwm_kb(status: &str) -> Option<u64> {
    status
        .lines()
        .find_map(|line| line.strip_prefix("VmHWM:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()
}

/// The process's user and system CPU time so far, in seconds (`/proc/self/stat`, Linux);
/// threads that have ended are counted.
fn process_cpu_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // The fields after the command's closing parenthesis; utime and stime are the 14th and
    // 15th of the line, the 12th and 13th after it.
    let after = stat.rsplit_once(')')?.1;
    let mut fields = after.split_whitespace().skip(11);
    let utime: f64 = fields.next()?.parse().ok()?;
    let stime: f64 = fields.next()?.parse().ok()?;
    // The kernel's clock tick: 100 Hz on every Linux this runs on.
    Some((utime + stime) / 100.0)
}

#[allow(
    clippy::disallowed_methods,
    reason = "the bench times a plain write loop and waits for a child on the wall clock"
)]
fn wall_now() -> std::time::Instant {
    std::time::Instant::now()
}

#[allow(
    clippy::disallowed_methods,
    reason = "the bench polls a child process on the wall clock, outside any runtime"
)]
fn wall_sleep(duration: Duration) {
    std::thread::sleep(duration);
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
    fn the_peak_memory_is_read_from_proc_status() {
        let status = "Name:\tmage\nVmPeak:\t  900 kB\nVmHWM:\t   123456 kB\nVmRSS:\t 1000 kB\n";
        assert_eq!(vm_hwm_kb(status), Some(123_456));
        assert_eq!(vm_hwm_kb("Name:\tmage\n"), None);
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn the_process_cpu_time_grows_as_it_works() {
        let before = process_cpu_s().expect("readable");
        let mut sum = 0u64;
        for round in 0..300_000_000u64 {
            sum = sum.wrapping_add(std::hint::black_box(round).rotate_left(7));
        }
        std::hint::black_box(sum);
        assert!(process_cpu_s().expect("readable") > before);
    }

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
