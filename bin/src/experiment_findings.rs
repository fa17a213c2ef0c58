//! The paper's findings of section 4, each checked against the runs of `mage experiment
//! kalman` per world and simulator condition, with a verdict a reader can trace to the
//! numbers: `findings.md`, and with `--readme` the README's findings table, generated
//! rather than written by hand.
//!
//! A finding is *reproduced* when the runs show it beyond their 95 % confidence intervals
//! where it compares two settings; *not reproduced* otherwise; *not measured* when the
//! settings it needs did not run under that condition, or one seed gave no interval. "K
//! between 0.1 and 0.3 is best" is judged on the best mean, with how many gains outside
//! the band lie within its interval. The interval of the correction sizes pools every
//! correction of the runs, which are not independent: it is narrower than it should be.

use crate::experiment::{KalmanResults, RunRecord, SWEEP_GAINS, Spread};
use crate::sim_run::{Localize, WorldChoice};
use std::fmt::Write as _;
use std::path::Path;

/// The two-sided 95 % critical value of Student's t with `degrees` degrees of freedom
/// (NaN for none: one run has no interval).
#[must_use]
pub fn student_t95(degrees: usize) -> f64 {
    const TABLE: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
        2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
        2.052, 2.048, 2.045, 2.042,
    ];
    match degrees {
        0 => f64::NAN,
        1..=30 => TABLE[degrees - 1],
        // Between the table's rows, the value at the band's low end: never too narrow.
        31..=40 => 2.042,
        41..=60 => 2.021,
        61..=120 => 2.000,
        _ => 1.980,
    }
}

/// The settings the findings on over-correction and on getting lost compare, which
/// `--sources ablate` runs under each single error source: odometry alone, Kxy 0.3 with
/// every Kθ of the sweep, and 0.5/0.5.
#[must_use]
pub fn needed_for_attribution(localize: Localize) -> bool {
    match localize {
        Localize::Off => true,
        Localize::Constant { position, heading } => {
            (position == 0.3 && SWEEP_GAINS.contains(&heading))
                || (position == 0.5 && heading == 0.5)
        }
        _ => false,
    }
}

/// What the runs say about a finding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    Reproduced,
    NotReproduced,
    NotMeasured,
}

impl Verdict {
    fn word(self) -> &'static str {
        match self {
            Self::Reproduced => "**yes**",
            Self::NotReproduced => "no",
            Self::NotMeasured => "–",
        }
    }
}

/// One of the paper's findings, judged on one world under one condition.
#[derive(Debug, Clone, PartialEq)]
pub struct Finding {
    /// The paper's claim, with where it makes it.
    pub claim: &'static str,
    pub verdict: Verdict,
    /// The numbers behind the verdict.
    pub evidence: String,
}

/// The claims, in the order [`judge`] returns them.
pub const CLAIMS: [&str; 6] = [
    "0.3/0.1 beats odometry alone (Figs. 20–21)",
    "K between 0.1 and 0.3 is best (5.1)",
    "Kθ past 0.2 over-corrects (Fig. 22)",
    "0.5/0.5 is lost: worse than no correction (Fig. 24)",
    "the falling gain beats the rising one (Figs. 25–26)",
    "corrections shrink with repeated sightings (Fig. 29)",
];

/// The runs of one condition, world and setting.
fn runs_of<'a>(
    results: &'a KalmanResults,
    condition: usize,
    world: &'a str,
    localize: Localize,
) -> Vec<&'a RunRecord> {
    results
        .runs
        .iter()
        .filter(|run| {
            run.condition == condition
                && run.world == world
                && results.plan.settings[run.setting].localize == localize
        })
        .collect()
}

fn pose_rms(runs: &[&RunRecord]) -> Vec<f64> {
    runs.iter()
        .filter_map(|run| run.summary.pose_error_m.map(|error| error.rms))
        .collect()
}

fn heading_rms(runs: &[&RunRecord]) -> Vec<f64> {
    runs.iter()
        .filter_map(|run| run.summary.heading_error_rad.map(|error| error.rms))
        .collect()
}

/// `a` is below `b` beyond both intervals (never with an interval unknown: one run).
fn clearly_below(a: Spread, b: Spread) -> bool {
    let (_, a_high) = a.interval();
    let (b_low, _) = b.interval();
    a_high < b_low
}

/// The finding of a claim that `below` beats `above`: reproduced when it lies below
/// beyond both intervals, not measured when either setting did not run.
fn comparison(
    claim: &'static str,
    below: Spread,
    above: Spread,
    evidence: impl FnOnce() -> String,
) -> Finding {
    if below.mean.is_nan() || above.mean.is_nan() {
        return unmeasured(claim);
    }
    Finding {
        claim,
        verdict: if clearly_below(below, above) {
            Verdict::Reproduced
        } else {
            Verdict::NotReproduced
        },
        evidence: evidence(),
    }
}

fn constant(position: f64, heading: f64) -> Localize {
    Localize::Constant { position, heading }
}

/// Every claim of [`CLAIMS`], judged on `world` under `condition`.
#[must_use]
#[allow(clippy::too_many_lines)]
pub fn judge(results: &KalmanResults, condition: usize, world: &str) -> Vec<Finding> {
    let spread_of = |localize| Spread::of(&pose_rms(&runs_of(results, condition, world, localize)));
    let off = spread_of(Localize::Off);
    let mut findings = Vec::new();

    let paper = spread_of(Localize::PAPER_DEFAULT);
    findings.push(comparison(CLAIMS[0], paper, off, || {
        format!("{} m against {} m", paper.markdown(2), off.markdown(2))
    }));

    let constants: Vec<(f64, f64, Spread)> = results
        .plan
        .settings
        .iter()
        .filter_map(|setting| match setting.localize {
            Localize::Constant { position, heading } => Some((position, heading)),
            Localize::Jump => Some((1.0, 1.0)),
            _ => None,
        })
        .map(|(position, heading)| {
            let localize = if position == 1.0 && heading == 1.0 {
                Localize::Jump
            } else {
                constant(position, heading)
            };
            (position, heading, spread_of(localize))
        })
        .filter(|(_, _, spread)| !spread.mean.is_nan())
        .collect();
    let in_band = |gain: f64| (0.1..=0.3).contains(&gain);
    findings.push(
        match constants
            .iter()
            .min_by(|a, b| a.2.mean.total_cmp(&b.2.mean))
        {
            Some(&(position, heading, best)) if constants.len() >= 2 => {
                let outside = constants
                    .iter()
                    .filter(|(p, h, _)| !(in_band(*p) && in_band(*h)))
                    .count();
                let indistinct = constants
                    .iter()
                    .filter(|(p, h, spread)| {
                        let inside = in_band(*p) && in_band(*h);
                        !inside && !clearly_below(best, *spread)
                    })
                    .count();
                Finding {
                    claim: CLAIMS[1],
                    verdict: if in_band(position) && in_band(heading) {
                        Verdict::Reproduced
                    } else {
                        Verdict::NotReproduced
                    },
                    evidence: format!(
                        "best of {} constant gains: {position}/{heading} at {} m; {indistinct} of {outside} outside the band within its interval",
                        constants.len(),
                        best.markdown(2)
                    ),
                }
            }
            _ => unmeasured(CLAIMS[1]),
        },
    );

    let column: Vec<(f64, Spread)> = SWEEP_GAINS
        .iter()
        .map(|&heading| {
            (
                heading,
                Spread::of(&heading_rms(&runs_of(
                    results,
                    condition,
                    world,
                    constant(0.3, heading),
                ))),
            )
        })
        .filter(|(_, spread)| !spread.mean.is_nan())
        .collect();
    let low = column
        .iter()
        .filter(|(heading, _)| *heading <= 0.2)
        .min_by(|a, b| a.1.mean.total_cmp(&b.1.mean));
    let high = column.iter().rfind(|(heading, _)| *heading > 0.2);
    findings.push(match (low, high) {
        (Some(&(low_gain, low)), Some(&(high_gain, high))) => {
            comparison(CLAIMS[2], low, high, || {
                format!(
                    "heading rms at Kxy 0.3: Kθ {high_gain} {} rad against Kθ {low_gain} {} rad",
                    high.markdown(3),
                    low.markdown(3)
                )
            })
        }
        _ => unmeasured(CLAIMS[2]),
    });

    let strong_runs = runs_of(results, condition, world, constant(0.5, 0.5));
    let off_runs = runs_of(results, condition, world, Localize::Off);
    let strong = Spread::of(&pose_rms(&strong_runs));
    findings.push(comparison(CLAIMS[3], off, strong, || {
        let worse = strong_runs
            .iter()
            .filter(|run| {
                off_runs.iter().any(|other| {
                    other.seed == run.seed
                        && match (run.summary.pose_error_m, other.summary.pose_error_m) {
                            (Some(strong), Some(off)) => strong.rms > off.rms,
                            _ => false,
                        }
                })
            })
            .count();
        format!(
            "{} m against {} m; worse than odometry alone in {worse} of {} seeds",
            strong.markdown(2),
            off.markdown(2),
            strong_runs.len()
        )
    }));

    let rising = spread_of(Localize::Distance {
        near: 0.3,
        far: 0.7,
    });
    let falling = spread_of(Localize::Distance {
        near: 0.4,
        far: 0.1,
    });
    findings.push(comparison(CLAIMS[4], falling, rising, || {
        format!(
            "falling {} m against rising {} m",
            falling.markdown(2),
            rising.markdown(2)
        )
    }));

    let sizes = |low: u32, high: u32| -> Vec<f64> {
        runs_of(results, condition, world, Localize::PAPER_DEFAULT)
            .iter()
            .flat_map(|run| run.corrections.iter())
            .filter(|event| (low..=high).contains(&event.ring_use))
            .map(|event| event.size().0 * 1000.0)
            .collect()
    };
    let (first, later) = (Spread::of(&sizes(0, 0)), Spread::of(&sizes(5, u32::MAX)));
    findings.push(comparison(CLAIMS[5], later, first, || {
        format!(
            "0.3/0.1: first correction {} mm, from the sixth on {} mm",
            first.markdown(0),
            later.markdown(0)
        )
    }));
    // One seed gives no interval: the comparisons are no verdict (the best gain still is).
    if results.plan.seeds < 2 {
        for (index, finding) in findings.iter_mut().enumerate() {
            if index != 1 && finding.verdict != Verdict::NotMeasured {
                finding.verdict = Verdict::NotMeasured;
                finding.evidence.push_str(" (one seed: no interval)");
            }
        }
    }
    findings
}

fn unmeasured(claim: &'static str) -> Finding {
    Finding {
        claim,
        verdict: Verdict::NotMeasured,
        evidence: "its settings did not run".to_owned(),
    }
}

/// The conditions that ran every setting (not the single-source ablations).
fn full_conditions(results: &KalmanResults) -> Vec<usize> {
    let settings = results.plan.settings.len();
    (0..results.plan.conditions.len())
        .filter(|condition| {
            results
                .plan
                .cells
                .iter()
                .filter(|(c, _)| c == condition)
                .count()
                == settings
        })
        .collect()
}

/// The findings' tables: the verdicts per world and condition, the attribution to single
/// error sources (with `--sources ablate`), the main settings' numbers, and the sweep's
/// matrix (with `--sweep`).
#[must_use]
pub fn findings_markdown(results: &KalmanResults) -> String {
    let plan = &results.plan;
    let worlds: Vec<String> = plan.worlds.iter().map(WorldChoice::label).collect();
    let full = full_conditions(results);
    let mut text = format!(
        "Generated by `mage experiment kalman` ({} seeds × {:.0} simulated minutes per run, worlds {}; \
         ± is the half-width of the 95 % confidence interval of the mean). A finding that compares \
         two settings counts as reproduced only when their intervals do not overlap.\n\n",
        plan.seeds,
        plan.duration.as_secs_f64() / 60.0,
        worlds
            .iter()
            .map(|world| format!("`{world}`"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    text.push_str("| the paper's finding |");
    for world in &worlds {
        for &condition in &full {
            let _ = write!(text, " `{world}`, {} |", plan.conditions[condition].name);
        }
    }
    text.push_str("\n|---|");
    text.push_str(&"---|".repeat(worlds.len() * full.len()));
    text.push('\n');
    let judged: Vec<Vec<Vec<Finding>>> = worlds
        .iter()
        .map(|world| {
            full.iter()
                .map(|&condition| judge(results, condition, world))
                .collect()
        })
        .collect();
    for (index, claim) in CLAIMS.iter().enumerate() {
        let _ = write!(text, "| {claim} |");
        for per_world in &judged {
            for findings in per_world {
                let finding = &findings[index];
                let _ = write!(text, " {}: {} |", finding.verdict.word(), finding.evidence);
            }
        }
        text.push('\n');
    }

    let ablations: Vec<usize> = (0..plan.conditions.len())
        .filter(|condition| !full.contains(condition))
        .collect();
    if !ablations.is_empty() {
        text.push_str(
            "\nWhich error source does it: the two findings a perfect simulator misses, with \
             the sources off, each source alone, and all on.\n\n| simulator |",
        );
        for world in &worlds {
            let _ = write!(
                text,
                " `{world}`: {} | `{world}`: {} |",
                CLAIMS[2], CLAIMS[3]
            );
        }
        text.push_str("\n|---|");
        text.push_str(&"---|---|".repeat(worlds.len()));
        text.push('\n');
        let order: Vec<usize> = full.iter().rev().chain(ablations.iter()).copied().collect();
        for condition in order {
            let _ = write!(text, "| {} |", plan.conditions[condition].name);
            for world in &worlds {
                let findings = judge(results, condition, world);
                for finding in &findings[2..4] {
                    let _ = write!(text, " {}: {} |", finding.verdict.word(), finding.evidence);
                }
            }
            text.push('\n');
        }
    }

    text.push_str("\nPose error rms / heading error rms per setting:\n\n| setting |");
    for world in &worlds {
        for &condition in &full {
            let _ = write!(text, " `{world}`, {} |", plan.conditions[condition].name);
        }
    }
    text.push_str("\n|---|");
    text.push_str(&"---|".repeat(worlds.len() * full.len()));
    text.push('\n');
    for setting in plan.settings.iter().filter(|setting| !setting.sweep_only) {
        let _ = write!(text, "| {} (`{}`) |", setting.label, setting.name());
        for world in &worlds {
            for &condition in &full {
                let runs = runs_of(results, condition, world, setting.localize);
                let _ = write!(
                    text,
                    " {} m / {} rad |",
                    Spread::of(&pose_rms(&runs)).markdown(2),
                    Spread::of(&heading_rms(&runs)).markdown(3)
                );
            }
        }
        text.push('\n');
    }

    if plan.settings.iter().any(|setting| setting.sweep_only) {
        for world in &worlds {
            for &condition in &full {
                let _ = write!(
                    text,
                    "\nThe sweep in `{world}`, {}: pose error rms (m), Kxy down, Kθ across.\n\n| Kxy \\ Kθ |",
                    plan.conditions[condition].name
                );
                for heading in SWEEP_GAINS {
                    let _ = write!(text, " {heading} |");
                }
                text.push_str("\n|---|");
                text.push_str(&"---|".repeat(SWEEP_GAINS.len()));
                text.push('\n');
                for position in SWEEP_GAINS {
                    let _ = write!(text, "| {position} |");
                    for heading in SWEEP_GAINS {
                        let runs = runs_of(results, condition, world, constant(position, heading));
                        let _ = write!(text, " {} |", Spread::of(&pose_rms(&runs)).markdown(2));
                    }
                    text.push('\n');
                }
            }
        }
    }
    text
}

const BEGIN: &str = "<!-- kalman-findings:begin -->";
const END: &str = "<!-- kalman-findings:end -->";

/// The README's text with the block between the markers replaced by `block`.
///
/// # Errors
/// A README without both markers, in order.
pub fn splice(readme: &str, block: &str) -> anyhow::Result<String> {
    let begin = readme
        .find(BEGIN)
        .ok_or_else(|| anyhow::anyhow!("no `{BEGIN}` line"))?;
    let end = readme[begin..]
        .find(END)
        .map(|offset| begin + offset)
        .ok_or_else(|| anyhow::anyhow!("no `{END}` line after `{BEGIN}`"))?;
    Ok(format!(
        "{}{BEGIN}\n{}\n{}",
        &readme[..begin],
        block.trim_end(),
        &readme[end..]
    ))
}

/// Checks that `path` can take the findings (before the experiment runs).
///
/// # Errors
/// A README that cannot be read or has no markers.
pub fn check_readme(path: &Path) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(path)
        .map_err(|error| anyhow::anyhow!("--readme {}: {error}", path.display()))?;
    splice(&text, "")
        .map(|_| ())
        .map_err(|error| anyhow::anyhow!("--readme {}: {error}", path.display()))
}

/// Writes the findings into the README at `path`.
///
/// # Errors
/// A README that cannot be read, has no markers, or cannot be written.
pub fn write_readme(path: &Path, results: &KalmanResults) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(path)
        .map_err(|error| anyhow::anyhow!("--readme {}: {error}", path.display()))?;
    let spliced = splice(&text, &findings_markdown(results))
        .map_err(|error| anyhow::anyhow!("--readme {}: {error}", path.display()))?;
    std::fs::write(path, spliced)
        .map_err(|error| anyhow::anyhow!("--readme {}: {error}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_t_values_are_students() {
        assert!(student_t95(0).is_nan());
        assert_eq!(student_t95(9), 2.262);
        // Between rows, the band's low end: 31 degrees take 2.042, never the narrower 2.000.
        assert_eq!(student_t95(31), 2.042);
        assert_eq!(student_t95(1000), 1.980);
    }

    #[test]
    fn the_readme_block_is_replaced_and_the_rest_kept() {
        let readme = format!("intro\n{BEGIN}\nold table\n{END}\noutro\n");
        let spliced = splice(&readme, "new table\n").unwrap();
        assert_eq!(
            spliced,
            format!("intro\n{BEGIN}\nnew table\n{END}\noutro\n")
        );
        assert_eq!(
            splice(&spliced, "new table").unwrap(),
            spliced,
            "idempotent"
        );
        assert!(splice("no markers", "x").is_err());
        assert!(splice(&format!("{END}\n{BEGIN}\n"), "x").is_err());
    }

    #[test]
    fn the_shipped_readme_has_the_markers() {
        let readme = include_str!("../../README.md");
        assert!(splice(readme, "").is_ok());
    }

    #[test]
    fn attribution_runs_the_settings_the_two_findings_compare() {
        assert!(needed_for_attribution(Localize::Off));
        assert!(needed_for_attribution(constant(0.3, 0.05)));
        assert!(needed_for_attribution(constant(0.5, 0.5)));
        assert!(!needed_for_attribution(constant(0.5, 0.3)));
        assert!(!needed_for_attribution(Localize::Ekf));
    }
}
