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
/// # Errors
/// A run or the replay failed, or the temporary directory cannot be made.
pub fn record_figures(repeats: usize) -> anyhow::Result<Vec<(String, f64)>> {
    let dir = std::env::temp_dir().join(format!("mage-bench-record-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let mcap_path = dir.join("run.mcap");
    let rrd_path = dir.join("run.rrd");
    let run = |mcap: Option<PathBuf>, viz: VizTarget| -> anyhow::Result<f64> {
        let mut options = SimRunOptions::new(WorldChoice::Builtin("hicks".into()));
        options.duration = Duration::from_secs(600);
        options.mcap = mcap;
        options.viz = viz;
        Ok(run_sim(&options)?.summary.real_time_factor)
    };
    let (mut plain, mut mcap, mut rrd, mut replay) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    for _ in 0..repeats.max(1) {
        plain = plain.max(run(None, VizTarget::None)?);
        // The last repeat's recording goes first: the kernel frees an overwritten file's
        // pages as it is truncated, which is no cost of recording.
        if mcap_path.exists() {
            std::fs::remove_file(&mcap_path)?;
        }
        mcap = mcap.max(run(Some(mcap_path.clone()), VizTarget::None)?);
        if cfg!(feature = "rerun") {
            rrd = rrd.max(run(None, VizTarget::Save(rrd_path.clone()))?);
        }
        let replayed = run_replay(&ReplayOptions {
            path: mcap_path.clone(),
            ..ReplayOptions::default()
        })?;
        replay = replay.max(replayed.summary.real_time_factor);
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
    if cfg!(feature = "rerun") {
        figures.push(("record.rrd_real_time_factor".to_owned(), rrd));
        figures.push(("record.rrd_overhead_pct".to_owned(), overhead_pct(rrd)));
    }
    if let Err(error) = std::fs::remove_dir_all(&dir) {
        tracing::warn!(%error, "bench: the temporary recordings were not removed");
    }
    Ok(figures)
}
