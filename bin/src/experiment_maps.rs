//! `mage experiment maps`: how good the maps are, per world and way of exploring, with the
//! true pose (so the map, not the localization, is measured): the paper's wander against
//! frontier exploration, several seeds, against the building-scale maps issue's targets.

use crate::experiment::{ExperimentError, WorldList};
use crate::{Localize, SimRunOptions, run_sim};
use clap::Args;
use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::Duration;

/// The targets: coverage with frontier exploration, wall recall and precision,
/// log loss (bits).
pub const TARGETS: (f64, f64, f64, f64) = (0.9, 0.7, 0.8, 0.8);

/// The flags of `mage experiment maps`.
#[derive(Debug, Args, Clone)]
pub struct MapsArgs {
    /// Folder for the tables (default: `runs/maps-<UTC time>`).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Seeds per world and way of exploring (seeds 1..=N).
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u64).range(1..))]
    pub seeds: u64,
    /// Simulated minutes per run.
    #[arg(long, default_value_t = 20)]
    pub minutes: u64,
    /// The worlds, comma-separated (built-in names or map_server YAML files).
    #[arg(long, default_value = "hicks,lab", value_name = "A,B", value_parser = crate::experiment::parse_worlds)]
    pub worlds: WorldList,
}

/// One run's map.
#[derive(Debug, Clone, PartialEq)]
pub struct MapRun {
    pub world: String,
    pub exploring: &'static str,
    pub seed: u64,
    pub coverage: f64,
    pub wall_recall: f64,
    pub wall_precision: f64,
    pub log_loss_bits: f64,
    /// How the exploring phase ended, and when.
    pub outcome: String,
    pub ended_s: f64,
}

/// The ways of exploring compared, as missions.
pub const EXPLORING: [(&str, &str); 2] = [("wander", "explore"), ("frontier", "frontier")];

/// Runs every world × way × seed.
///
/// # Errors
/// A world that does not load, or a run that fails.
pub fn run_maps(args: &MapsArgs) -> Result<Vec<MapRun>, ExperimentError> {
    for world in &args.worlds.0 {
        world.load()?;
    }
    let mut runs = Vec::new();
    for world in &args.worlds.0 {
        for (exploring, mission) in EXPLORING {
            for seed in 1..=args.seeds {
                let mut options = SimRunOptions::new(world.clone());
                options.duration = Duration::from_secs(args.minutes * 60);
                options.seed = seed;
                options.localize = Localize::Truth;
                options.mission = mission.to_owned();
                let failed = |source| ExperimentError::Run {
                    world: world.label(),
                    seed,
                    setting: exploring.to_owned(),
                    source: Box::new(source),
                };
                let summary = run_sim(&options).map_err(failed)?.summary;
                let map = summary.map.unwrap_or_default();
                let phase = summary.mission.first();
                eprintln!(
                    "maps: {} {exploring} seed {seed}: coverage {:.2}",
                    world.label(),
                    map.coverage
                );
                runs.push(MapRun {
                    world: world.label(),
                    exploring,
                    seed,
                    coverage: map.coverage,
                    wall_recall: map.wall_recall,
                    wall_precision: map.wall_precision,
                    log_loss_bits: map.log_loss_bits,
                    outcome: phase.map(|p| p.outcome.clone()).unwrap_or_default(),
                    ended_s: phase.map_or(0.0, |p| p.ended_s),
                });
            }
        }
    }
    Ok(runs)
}

fn mean_and_sd(values: &[f64]) -> (f64, f64) {
    let count = values.len().max(1) as f64;
    let mean = values.iter().sum::<f64>() / count;
    // The sample standard deviation: three seeds are a sample, not the population.
    let spread = if values.len() > 1 {
        (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (count - 1.0)).sqrt()
    } else {
        0.0
    };
    (mean, spread)
}

/// The table: per world and way of exploring, mean ± sample sd over the seeds.
#[must_use]
pub fn table_markdown(runs: &[MapRun], minutes: u64) -> String {
    let (coverage, recall, precision, loss) = TARGETS;
    let mut text = format!(
        "# Maps with the true pose, {minutes} simulated minutes\n\n\
         | world | exploring | seeds | coverage | wall recall | wall precision | log loss (bits) | explored (of seeds) |\n\
         |---|---|---|---|---|---|---|---|\n"
    );
    let mut keys: Vec<(&str, &str)> = Vec::new();
    for run in runs {
        if !keys.contains(&(run.world.as_str(), run.exploring)) {
            keys.push((run.world.as_str(), run.exploring));
        }
    }
    for (world, exploring) in keys {
        let group: Vec<&MapRun> = runs
            .iter()
            .filter(|run| run.world == world && run.exploring == exploring)
            .collect();
        let cell = |pick: fn(&MapRun) -> f64| {
            let values: Vec<f64> = group.iter().map(|run| pick(run)).collect();
            let (mean, sd) = mean_and_sd(&values);
            format!("{mean:.2} ± {sd:.2}")
        };
        let explored = group.iter().filter(|run| run.outcome == "explored").count();
        let _ = writeln!(
            text,
            "| {world} | {exploring} | {} | {} | {} | {} | {} | {explored} |",
            group.len(),
            cell(|run| run.coverage),
            cell(|run| run.wall_recall),
            cell(|run| run.wall_precision),
            cell(|run| run.log_loss_bits),
        );
    }
    let _ = writeln!(
        text,
        "\nTargets (the building-scale maps issue): coverage ≥ {coverage} with frontier, wall recall ≥ {recall}, wall precision ≥ {precision}, log loss ≤ {loss} bits."
    );
    text
}

/// Every run, one line each.
#[must_use]
pub fn runs_csv(runs: &[MapRun]) -> String {
    let mut text = String::from(
        "world,exploring,seed,coverage,wall_recall,wall_precision,log_loss_bits,outcome,ended_s\n",
    );
    for run in runs {
        let _ = writeln!(
            text,
            "{},{},{},{:.4},{:.4},{:.4},{:.4},{},{:.1}",
            run.world,
            run.exploring,
            run.seed,
            run.coverage,
            run.wall_recall,
            run.wall_precision,
            run.log_loss_bits,
            run.outcome,
            run.ended_s
        );
    }
    text
}

/// `mage experiment maps`.
///
/// # Errors
/// The exit code and the error to print.
pub fn main(args: &MapsArgs) -> Result<(), (u8, anyhow::Error)> {
    let fail = |error: ExperimentError| {
        let code = if error.is_bad_input() { 2 } else { 1 };
        (code, anyhow::anyhow!("{error}"))
    };
    let runs = run_maps(args).map_err(fail)?;
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| crate::experiment::default_out_dir("maps"));
    std::fs::create_dir_all(&out)
        .map_err(|error| (1, anyhow::anyhow!("{}: {error}", out.display())))?;
    let table = table_markdown(&runs, args.minutes);
    for (name, text) in [("maps.md", table.clone()), ("runs.csv", runs_csv(&runs))] {
        let path = out.join(name);
        std::fs::write(&path, text)
            .map_err(|error| (1, anyhow::anyhow!("{}: {error}", path.display())))?;
    }
    println!("{table}");
    println!("files in {}", out.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(exploring: &'static str, seed: u64, coverage: f64, outcome: &str) -> MapRun {
        MapRun {
            world: "hicks".into(),
            exploring,
            seed,
            coverage,
            wall_recall: 0.5,
            wall_precision: 0.6,
            log_loss_bits: 1.2,
            outcome: outcome.into(),
            ended_s: 600.0,
        }
    }

    #[test]
    fn the_table_gives_each_way_its_mean_and_sample_spread() {
        let runs = [
            run("wander", 1, 0.5, "run ended"),
            run("wander", 2, 0.7, "run ended"),
            run("frontier", 1, 0.4, "explored"),
        ];
        let table = table_markdown(&runs, 20);
        assert!(
            table.contains("| hicks | wander | 2 | 0.60 ± 0.14 |"),
            "{table}"
        );
        assert!(
            table.contains("| hicks | frontier | 1 | 0.40 ± 0.00 |"),
            "{table}"
        );
        assert!(
            table
                .lines()
                .find(|line| line.contains("frontier |"))
                .is_some_and(|line| line.ends_with("| 1 |")),
            "{table}"
        );
        let csv = runs_csv(&runs);
        assert_eq!(csv.lines().count(), 4);
        assert!(csv.contains("hicks,frontier,1,0.4000"), "{csv}");
    }
}
