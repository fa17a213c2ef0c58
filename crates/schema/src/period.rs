//! The period table: how often each schema runs (paper section 3.6.3,
//! `robot->mid.schema[SCH_MAP] = 300`). The top layer steers the robot by rewriting it.

use std::collections::BTreeMap;

/// The schema names mage knows of, lower case, as they appear in the period table and on
/// the command line (`--periods map=300`).
pub mod names {
    /// Lays the topological map (paper 3.6.1, path-laying schema).
    pub const PATH: &str = "path";
    /// A weak forward bias (paper 3.6.2).
    pub const WANDER: &str = "wander";
    /// The boredom schema: escapes when the robot has not moved (paper 3.6.2).
    pub const STALLED: &str = "stalled";
    /// Enters range readings into the evidence grid (paper 3.6.1).
    pub const MAP: &str = "map";
    /// Corrects odometry from landmark sightings (paper 3.6.1).
    pub const LANDMARK: &str = "lm";
    /// Decides when to drop a landmark (paper 3.6.2).
    pub const DROP_LANDMARK: &str = "droplm";
    /// Pushes the robot toward the current goal point (paper 3.6.2).
    pub const GOALPOINT: &str = "goalpoint";
    /// Sweeps the camera head from side to side while the robot sits still (the
    /// planner's survey mode, paper 3.4: "sit still and look for landmarks").
    pub const SURVEY: &str = "survey";
    /// Chooses the next frontier to explore and makes it the goal (the planner's
    /// frontier mode; Yamauchi 1997, which the paper's section 2.5 names).
    pub const FRONTIER: &str = "frontier";
    /// Drives as an operator asks, with a dead-man (the planner's teleop mode).
    pub const TELEOP: &str = "teleop";

    /// The schemas that post motor biases; the others only gather data.
    pub const MOTION: [&str; 4] = [WANDER, STALLED, GOALPOINT, TELEOP];
}

/// A bad period table entry or a bad `--periods` override. Each variant names the part
/// of the input at fault.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PeriodError {
    /// The name is not a schema this table (or this scheduler) knows.
    #[error("unknown schema `{name}`")]
    UnknownSchema { name: String },
    /// An override without `name=ms`.
    #[error("`{part}` is not of the form name=ms")]
    MissingEquals { part: String },
    /// An override with nothing before the `=`.
    #[error("`{part}` names no schema")]
    EmptyName { part: String },
    #[error("schema `{name}`: period `{value}` is negative")]
    NegativePeriod { name: String, value: String },
    #[error("schema `{name}`: period `{value}` is not a whole number of milliseconds")]
    NotANumber { name: String, value: String },
}

/// Schema name → period in milliseconds; 0 means off. A name that is absent is off too.
///
/// The table lives in a `tokio::sync::watch` channel: whoever holds the sender (the
/// planner) may rewrite it at any moment, and the scheduler applies the change from its
/// next tick.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct PeriodTable {
    periods_ms: BTreeMap<String, u64>,
}

impl PeriodTable {
    /// An empty table: every schema off.
    #[must_use]
    pub fn new() -> Self {
        Self::default()
    }

    /// The periods the paper's runs used (section 3.6.3), with `goalpoint` present but off.
    #[must_use]
    pub fn paper_default() -> Self {
        [
            (names::PATH, 1000),
            (names::WANDER, 1000),
            (names::STALLED, 2000),
            (names::MAP, 300),
            (names::LANDMARK, 200),
            (names::DROP_LANDMARK, 2000),
            (names::GOALPOINT, 0),
            (names::SURVEY, 0),
            (names::FRONTIER, 0),
            (names::TELEOP, 0),
        ]
        .into_iter()
        .collect()
    }

    /// The entries of this table whose names are in `known`: the bin keeps only the
    /// schemas that exist, so that the table never names a schema the scheduler lacks.
    #[must_use]
    pub fn restricted_to(&self, known: &[&str]) -> Self {
        Self {
            periods_ms: self
                .periods_ms
                .iter()
                .filter(|(name, _)| known.contains(&name.as_str()))
                .map(|(name, period)| (name.clone(), *period))
                .collect(),
        }
    }

    /// The period of `name` in milliseconds; 0 (off) if the table does not name it.
    #[must_use]
    pub fn period_ms(&self, name: &str) -> u64 {
        self.periods_ms.get(name).copied().unwrap_or(0)
    }

    /// True if the table has an entry (possibly 0) for `name`.
    #[must_use]
    pub fn contains(&self, name: &str) -> bool {
        self.periods_ms.contains_key(name)
    }

    /// Sets the period of `name` (0 turns it off but keeps the entry).
    pub fn set(&mut self, name: &str, period_ms: u64) {
        self.periods_ms.insert(name.to_owned(), period_ms);
    }

    /// Turns every schema off, keeping the entries.
    pub fn turn_all_off(&mut self) {
        for period in self.periods_ms.values_mut() {
            *period = 0;
        }
    }

    /// The entries, in name order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, u64)> {
        self.periods_ms
            .iter()
            .map(|(name, period)| (name.as_str(), *period))
    }

    /// The names of the table, in order.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.periods_ms.keys().map(String::as_str)
    }

    /// One error for each name of the table that is not in `known`.
    #[must_use]
    pub fn unknown_names(&self, known: &[&str]) -> Vec<PeriodError> {
        self.names()
            .filter(|name| !known.contains(name))
            .map(|name| PeriodError::UnknownSchema {
                name: name.to_owned(),
            })
            .collect()
    }

    /// Applies command-line overrides `name=ms,name=ms,...` (spaces around parts are
    /// ignored, an empty spec changes nothing). A name must already be in the table: the
    /// table of a run names every schema that exists, so any other name is a mistake.
    ///
    /// Either every override applies or none does.
    ///
    /// # Errors
    /// The first bad part: a missing `=`, an empty or unknown name, a negative or
    /// non-numeric period.
    pub fn apply_overrides(&mut self, spec: &str) -> Result<(), PeriodError> {
        let mut parsed = Vec::new();
        for part in spec
            .split(',')
            .map(str::trim)
            .filter(|part| !part.is_empty())
        {
            let Some((name, value)) = part.split_once('=') else {
                return Err(PeriodError::MissingEquals {
                    part: part.to_owned(),
                });
            };
            let (name, value) = (name.trim(), value.trim());
            if name.is_empty() {
                return Err(PeriodError::EmptyName {
                    part: part.to_owned(),
                });
            }
            if !self.contains(name) {
                return Err(PeriodError::UnknownSchema {
                    name: name.to_owned(),
                });
            }
            let period_ms = parse_period_ms(name, value)?;
            parsed.push((name, period_ms));
        }
        for (name, period_ms) in parsed {
            self.set(name, period_ms);
        }
        Ok(())
    }
}

fn parse_period_ms(name: &str, value: &str) -> Result<u64, PeriodError> {
    if let Ok(period) = value.parse::<u64>() {
        return Ok(period);
    }
    let negative = value
        .strip_prefix('-')
        .is_some_and(|magnitude| magnitude.parse::<f64>().is_ok());
    let error = if negative {
        PeriodError::NegativePeriod {
            name: name.to_owned(),
            value: value.to_owned(),
        }
    } else {
        PeriodError::NotANumber {
            name: name.to_owned(),
            value: value.to_owned(),
        }
    };
    Err(error)
}

impl<Name: Into<String>> FromIterator<(Name, u64)> for PeriodTable {
    fn from_iter<T: IntoIterator<Item = (Name, u64)>>(iter: T) -> Self {
        Self {
            periods_ms: iter
                .into_iter()
                .map(|(name, period)| (name.into(), period))
                .collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn paper_default_matches_section_3_6_3() {
        let table = PeriodTable::paper_default();
        assert_eq!(table.period_ms("path"), 1000);
        assert_eq!(table.period_ms("wander"), 1000);
        assert_eq!(table.period_ms("stalled"), 2000);
        assert_eq!(table.period_ms("map"), 300);
        assert_eq!(table.period_ms("lm"), 200);
        assert_eq!(table.period_ms("droplm"), 2000);
        assert_eq!(table.period_ms("goalpoint"), 0);
        assert!(table.contains("goalpoint"));
        // The head's sweep of survey mode: off until the planner surveys.
        assert_eq!(table.period_ms("survey"), 0);
        assert!(table.contains("survey"));
        // Frontier exploration, which the paper did not do: off until the planner asks.
        assert_eq!(table.period_ms("frontier"), 0);
        // Teleop, the operator's: off until the planner is in teleop.
        assert_eq!(table.period_ms("teleop"), 0);
        assert_eq!(table.names().count(), 10);
    }

    #[test]
    fn restriction_keeps_only_existing_schemas() {
        let table = PeriodTable::paper_default().restricted_to(&["wander", "stalled", "goalpoint"]);
        assert_eq!(
            table.iter().collect::<Vec<_>>(),
            vec![("goalpoint", 0), ("stalled", 2000), ("wander", 1000)]
        );
        assert!(
            table
                .unknown_names(&["wander", "stalled", "goalpoint"])
                .is_empty()
        );
        assert_eq!(
            PeriodTable::paper_default().unknown_names(&["wander", "stalled", "goalpoint"]),
            [
                "droplm", "frontier", "lm", "map", "path", "survey", "teleop"
            ]
            .map(|name| PeriodError::UnknownSchema { name: name.into() })
            .to_vec()
        );
    }

    #[test]
    fn overrides_apply() {
        let mut table = PeriodTable::paper_default();
        table
            .apply_overrides(" wander=500 , goalpoint = 250,map=0")
            .expect("valid overrides");
        assert_eq!(table.period_ms("wander"), 500);
        assert_eq!(table.period_ms("goalpoint"), 250);
        assert_eq!(table.period_ms("map"), 0);
        assert_eq!(table.period_ms("stalled"), 2000);
        table
            .apply_overrides("")
            .expect("an empty spec is no change");
    }

    #[test]
    fn override_errors_name_the_bad_part() {
        let cases = [
            (
                "wander=500,dance=10",
                PeriodError::UnknownSchema {
                    name: "dance".into(),
                },
            ),
            (
                "wander",
                PeriodError::MissingEquals {
                    part: "wander".into(),
                },
            ),
            ("=5", PeriodError::EmptyName { part: "=5".into() }),
            (
                "map=-300",
                PeriodError::NegativePeriod {
                    name: "map".into(),
                    value: "-300".into(),
                },
            ),
            (
                "map=fast",
                PeriodError::NotANumber {
                    name: "map".into(),
                    value: "fast".into(),
                },
            ),
            (
                "map=2.5",
                PeriodError::NotANumber {
                    name: "map".into(),
                    value: "2.5".into(),
                },
            ),
        ];
        for (spec, expected) in cases {
            let mut table = PeriodTable::paper_default();
            let error = table.apply_overrides(spec).expect_err(spec);
            assert_eq!(error, expected, "{spec}");
            assert_eq!(
                table,
                PeriodTable::paper_default(),
                "{spec} changed the table"
            );
        }
        let message = PeriodTable::paper_default()
            .apply_overrides("map=-3")
            .expect_err("negative")
            .to_string();
        assert!(
            message.contains("map") && message.contains("-3"),
            "{message}"
        );
    }

    proptest! {
        #[test]
        fn overrides_never_panic(spec in "\\PC{0,40}") {
            let mut table = PeriodTable::paper_default();
            let _ = table.apply_overrides(&spec);
        }

        #[test]
        fn written_overrides_read_back(wander in 0u64..100_000, map in 0u64..100_000) {
            let mut table = PeriodTable::paper_default();
            table.apply_overrides(&format!("wander={wander},map={map}")).expect("valid");
            prop_assert_eq!(table.period_ms("wander"), wander);
            prop_assert_eq!(table.period_ms("map"), map);
        }
    }
}
