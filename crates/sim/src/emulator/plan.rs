//! A plan of faults on the virtual rFlex controller's clock, as `mage emulate --faults`
//! takes it: see [`FaultPlan::parse`] for the syntax.

use std::fmt;
use std::str::FromStr;
use std::time::Duration;

/// What one planned fault does.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FaultKind {
    /// Each byte on the line, in both directions, is corrupted (XORed with a random
    /// non-zero byte) with this probability.
    Noise { per_byte: f64 },
    /// Before each report, with this probability, a burst of 1–16 random bytes.
    Garbage { per_frame: f64 },
    /// Each report, with this probability, goes out with a checksum that does not match.
    BadChecksum { per_frame: f64 },
    /// Each report, with this probability, is cut short.
    Truncate { per_frame: f64 },
    /// The controller stops sending sonar reports, as if it had lost the host's
    /// SONAR_RUN, until the host sends SONAR_RUN again.
    DropSonar,
    /// The controller's output stops for the fault's duration; reports pile up in its
    /// bounded backlog, then go at the line's pace.
    Stall,
    /// The brake engages: SYS_STATUS reports it set, and velocity commands do not move
    /// the base until the host sends BRAKE_RELEASE.
    BrakeOn,
    /// The cable is out for the fault's duration: nothing arrives either way.
    Unplug,
}

impl FaultKind {
    /// The kind's name in a spec.
    #[must_use]
    pub const fn name(&self) -> &'static str {
        match self {
            Self::Noise { .. } => "noise",
            Self::Garbage { .. } => "garbage",
            Self::BadChecksum { .. } => "bad-checksum",
            Self::Truncate { .. } => "truncate",
            Self::DropSonar => "drop-sonar",
            Self::Stall => "stall",
            Self::BrakeOn => "brake-on",
            Self::Unplug => "unplug",
        }
    }

    /// The probability a rate kind carries.
    #[must_use]
    pub const fn rate(&self) -> Option<f64> {
        match *self {
            Self::Noise { per_byte } => Some(per_byte),
            Self::Garbage { per_frame }
            | Self::BadChecksum { per_frame }
            | Self::Truncate { per_frame } => Some(per_frame),
            Self::DropSonar | Self::Stall | Self::BrakeOn | Self::Unplug => None,
        }
    }
}

/// The names a spec may use, for the error that meets another.
const KNOWN_KINDS: &str =
    "noise, garbage, bad-checksum, truncate, drop-sonar, stall, brake-on, unplug";

/// One fault of a plan: what, from when (on the emulator's clock, from the moment it
/// starts serving), and for how long (`None`: to the end, or, for the faults that take
/// no duration, an instant).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlannedFault {
    pub kind: FaultKind,
    pub at: Duration,
    pub lasting: Option<Duration>,
}

impl PlannedFault {
    fn ends_at(&self) -> Option<Duration> {
        self.lasting.map(|lasting| self.at.saturating_add(lasting))
    }

    fn active_at(&self, t: Duration) -> bool {
        self.at <= t && self.ends_at().is_none_or(|end| t < end)
    }
}

/// A plan of faults for the virtual rFlex controller ([`ControllerOptions::faults`]).
/// Empty by default: a clean line.
///
/// [`ControllerOptions::faults`]: super::ControllerOptions::faults
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FaultPlan {
    faults: Vec<PlannedFault>,
}

/// Why a fault spec was refused: the item, as written, and what is wrong with it.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("fault `{item}`: {problem}")]
pub struct FaultPlanError {
    pub item: String,
    pub problem: FaultSpecProblem,
}

/// What is wrong with one item of a fault spec.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FaultSpecProblem {
    #[error("an empty item (two commas in a row, or one at an end)")]
    EmptyItem,
    #[error("no fault kind `{0}` (known: {KNOWN_KINDS})")]
    UnknownKind(String),
    #[error("`{0}` is not a time: a number and a unit, e.g. 30s, 500ms, 2min")]
    BadTime(String),
    #[error("`{0}` is not a probability from 0 to 1")]
    BadRate(String),
    #[error("{kind} needs a probability, e.g. {kind}:0.001")]
    MissingRate { kind: &'static str },
    #[error("{kind} takes no probability")]
    UnexpectedRate { kind: &'static str },
    #[error("{kind} needs a duration, e.g. {kind}@20s+3s")]
    MissingDuration { kind: &'static str },
    #[error("{kind} takes no duration: {why}")]
    UnexpectedDuration {
        kind: &'static str,
        why: &'static str,
    },
    #[error("`+` with no time before it: write {kind}@TIME+DURATION")]
    DurationWithoutTime { kind: &'static str },
}

impl FaultPlan {
    /// Parses a fault spec: comma-separated items, each `KIND[@AT[+FOR]][:P]`.
    ///
    /// - `AT` is when the fault starts on the emulator's clock (from the moment it
    ///   starts serving), `FOR` how long it lasts; both are a number and a unit, `ms`,
    ///   `s` or `min` (`1.5s`, `250ms`, `2min`). `AT` defaults to `0s`.
    /// - `P` is a probability from 0 to 1.
    ///
    /// | item | fault |
    /// |---|---|
    /// | `noise:P`, `noise@AT+FOR:P` | each byte, host→controller and controller→host, is corrupted with probability `P` (from `AT`, for `FOR` or to the end) |
    /// | `garbage:P` | a burst of 1–16 random bytes before a report, with probability `P` per report |
    /// | `bad-checksum:P` | a report with a wrong checksum, probability `P` per report |
    /// | `truncate:P` | a report cut short, probability `P` per report |
    /// | `drop-sonar@AT` | at `AT` the controller stops its sonar reports, as if SONAR_RUN had been lost, until the host sends SONAR_RUN again |
    /// | `stall@AT+FOR` | the controller's output stops for `FOR` (`FOR` required) |
    /// | `brake-on@AT` | the brake engages: SYS_STATUS says so and motion commands do not move the base until the host sends BRAKE_RELEASE (`brake-on@0s`: a controller that boots braked) |
    /// | `unplug@AT+FOR` | the line is cut for `FOR` (`FOR` required), as `RflexFaults::drop_link` |
    ///
    /// Example: `noise:0.001,stall@20s+3s,drop-sonar@30s,brake-on@40s,unplug@60s+5s`.
    /// Where windows of one rate kind overlap, the highest probability holds. An empty
    /// spec is an empty plan.
    ///
    /// # Errors
    /// A [`FaultPlanError`] naming the item and what is wrong with it.
    pub fn parse(spec: &str) -> Result<Self, FaultPlanError> {
        let spec = spec.trim();
        if spec.is_empty() {
            return Ok(Self::default());
        }
        let faults = spec
            .split(',')
            .map(|item| {
                parse_item(item.trim()).map_err(|problem| FaultPlanError {
                    item: item.trim().to_owned(),
                    problem,
                })
            })
            .collect::<Result<_, _>>()?;
        Ok(Self { faults })
    }

    /// A plan of these faults.
    #[must_use]
    pub fn of(faults: impl IntoIterator<Item = PlannedFault>) -> Self {
        Self {
            faults: faults.into_iter().collect(),
        }
    }

    #[must_use]
    pub fn faults(&self) -> &[PlannedFault] {
        &self.faults
    }

    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.faults.is_empty()
    }

    /// The per-frame and per-byte probabilities in force at `t`.
    pub(crate) fn rates_at(&self, t: Duration) -> PlanRates {
        let mut rates = PlanRates::default();
        for fault in self.faults.iter().filter(|fault| fault.active_at(t)) {
            let slot = match fault.kind {
                FaultKind::Noise { per_byte } => Some((&mut rates.noise_per_byte, per_byte)),
                FaultKind::Garbage { per_frame } => Some((&mut rates.garbage, per_frame)),
                FaultKind::BadChecksum { per_frame } => Some((&mut rates.bad_checksum, per_frame)),
                FaultKind::Truncate { per_frame } => Some((&mut rates.truncation, per_frame)),
                FaultKind::DropSonar
                | FaultKind::Stall
                | FaultKind::BrakeOn
                | FaultKind::Unplug => None,
            };
            if let Some((rate, planned)) = slot {
                *rate = rate.max(planned);
            }
        }
        rates
    }

    /// True if the plan sets any per-report probability; otherwise it leaves those to
    /// whoever set them on [`RflexFaults`](super::RflexFaults).
    pub(crate) fn sets_frame_rates(&self) -> bool {
        self.faults.iter().any(|fault| {
            matches!(
                fault.kind,
                FaultKind::Garbage { .. }
                    | FaultKind::BadChecksum { .. }
                    | FaultKind::Truncate { .. }
            )
        })
    }

    /// Every moment the plan changes something, in time order (ties in the plan's
    /// order).
    pub(crate) fn steps(&self) -> Vec<(Duration, PlanStep)> {
        let mut steps = Vec::new();
        for fault in &self.faults {
            match fault.kind {
                FaultKind::Noise { .. }
                | FaultKind::Garbage { .. }
                | FaultKind::BadChecksum { .. }
                | FaultKind::Truncate { .. } => {
                    steps.push((fault.at, PlanStep::Rates));
                    if let Some(end) = fault.ends_at() {
                        steps.push((end, PlanStep::Rates));
                    }
                }
                FaultKind::DropSonar => steps.push((fault.at, PlanStep::DropSonar)),
                FaultKind::Stall => {
                    steps.push((fault.at, PlanStep::Stall(fault.lasting.unwrap_or_default())));
                }
                FaultKind::BrakeOn => steps.push((fault.at, PlanStep::BrakeOn)),
                FaultKind::Unplug => {
                    steps.push((fault.at, PlanStep::Unplug));
                    if let Some(end) = fault.ends_at() {
                        steps.push((end, PlanStep::Replug));
                    }
                }
            }
        }
        steps.sort_by_key(|(at, _)| *at);
        steps
    }
}

/// The probabilities a plan sets at one moment.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub(crate) struct PlanRates {
    pub(crate) noise_per_byte: f64,
    pub(crate) garbage: f64,
    pub(crate) bad_checksum: f64,
    pub(crate) truncation: f64,
}

/// One change a plan makes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum PlanStep {
    /// A rate window opens or closes: take the plan's rates at this moment.
    Rates,
    DropSonar,
    Stall(Duration),
    BrakeOn,
    Unplug,
    Replug,
}

fn parse_item(item: &str) -> Result<PlannedFault, FaultSpecProblem> {
    if item.is_empty() {
        return Err(FaultSpecProblem::EmptyItem);
    }
    let (head, rate) = match item.split_once(':') {
        Some((head, rate)) => (head, Some(rate.trim())),
        None => (item, None),
    };
    let (name, timing) = match head.split_once('@') {
        Some((name, timing)) => (name.trim(), Some(timing.trim())),
        None => (head.trim(), None),
    };
    let (at, lasting) = match timing {
        None if name.contains('+') => {
            let kind = name.split('+').next().unwrap_or(name).trim();
            return Err(FaultSpecProblem::DurationWithoutTime {
                kind: known_name(kind)
                    .ok_or_else(|| FaultSpecProblem::UnknownKind(kind.to_owned()))?,
            });
        }
        None => (Duration::ZERO, None),
        Some(timing) => match timing.split_once('+') {
            Some((at, lasting)) => (parse_time(at)?, Some(parse_time(lasting)?)),
            None => (parse_time(timing)?, None),
        },
    };
    let rate = rate.map(parse_rate).transpose()?;
    let kind_name =
        known_name(name).ok_or_else(|| FaultSpecProblem::UnknownKind(name.to_owned()))?;
    let needs_rate = |make: fn(f64) -> FaultKind| {
        rate.map(make)
            .ok_or(FaultSpecProblem::MissingRate { kind: kind_name })
    };
    let kind = match kind_name {
        "noise" => needs_rate(|per_byte| FaultKind::Noise { per_byte })?,
        "garbage" => needs_rate(|per_frame| FaultKind::Garbage { per_frame })?,
        "bad-checksum" => needs_rate(|per_frame| FaultKind::BadChecksum { per_frame })?,
        "truncate" => needs_rate(|per_frame| FaultKind::Truncate { per_frame })?,
        other => {
            if rate.is_some() {
                return Err(FaultSpecProblem::UnexpectedRate { kind: kind_name });
            }
            match other {
                "drop-sonar" => FaultKind::DropSonar,
                "stall" => FaultKind::Stall,
                "brake-on" => FaultKind::BrakeOn,
                _ => FaultKind::Unplug,
            }
        }
    };
    match (kind, lasting) {
        (FaultKind::Stall | FaultKind::Unplug, None) => {
            return Err(FaultSpecProblem::MissingDuration { kind: kind_name });
        }
        (FaultKind::DropSonar, Some(_)) => {
            return Err(FaultSpecProblem::UnexpectedDuration {
                kind: kind_name,
                why: "it lasts until the host sends SONAR_RUN again",
            });
        }
        (FaultKind::BrakeOn, Some(_)) => {
            return Err(FaultSpecProblem::UnexpectedDuration {
                kind: kind_name,
                why: "it lasts until the host sends BRAKE_RELEASE",
            });
        }
        _ => {}
    }
    Ok(PlannedFault { kind, at, lasting })
}

fn known_name(name: &str) -> Option<&'static str> {
    [
        "noise",
        "garbage",
        "bad-checksum",
        "truncate",
        "drop-sonar",
        "stall",
        "brake-on",
        "unplug",
    ]
    .into_iter()
    .find(|known| *known == name)
}

/// `30s`, `500ms`, `1.5s`, `2min`.
fn parse_time(text: &str) -> Result<Duration, FaultSpecProblem> {
    let text = text.trim();
    let bad = || FaultSpecProblem::BadTime(text.to_owned());
    let (number, seconds_per_unit) = if let Some(number) = text.strip_suffix("ms") {
        (number, 1e-3)
    } else if let Some(number) = text.strip_suffix("min") {
        (number, 60.0)
    } else if let Some(number) = text.strip_suffix('s') {
        (number, 1.0)
    } else {
        return Err(bad());
    };
    let number = number.trim();
    // `f64::from_str` takes `inf`, `nan` and exponents; a time is plain digits.
    if number.is_empty() || !number.chars().all(|c| c.is_ascii_digit() || c == '.') {
        return Err(bad());
    }
    let value: f64 = number.parse().map_err(|_| bad())?;
    Duration::try_from_secs_f64(value * seconds_per_unit).map_err(|_| bad())
}

fn parse_rate(text: &str) -> Result<f64, FaultSpecProblem> {
    let bad = || FaultSpecProblem::BadRate(text.to_owned());
    let rate: f64 = text.parse().map_err(|_| bad())?;
    if rate.is_finite() && (0.0..=1.0).contains(&rate) {
        Ok(rate)
    } else {
        Err(bad())
    }
}

impl FromStr for FaultPlan {
    type Err = FaultPlanError;

    fn from_str(spec: &str) -> Result<Self, Self::Err> {
        Self::parse(spec)
    }
}

/// A time in the spec's syntax: whole seconds as `s`, else milliseconds.
fn write_time(f: &mut fmt::Formatter<'_>, time: Duration) -> fmt::Result {
    if time.subsec_nanos() == 0 {
        write!(f, "{}s", time.as_secs())
    } else {
        write!(f, "{}ms", time.as_secs_f64() * 1e3)
    }
}

impl fmt::Display for PlannedFault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.kind.name())?;
        if !self.at.is_zero() || self.lasting.is_some() || self.kind.rate().is_none() {
            f.write_str("@")?;
            write_time(f, self.at)?;
        }
        if let Some(lasting) = self.lasting {
            f.write_str("+")?;
            write_time(f, lasting)?;
        }
        if let Some(rate) = self.kind.rate() {
            write!(f, ":{rate}")?;
        }
        Ok(())
    }
}

/// The plan in the syntax [`FaultPlan::parse`] reads back.
impl fmt::Display for FaultPlan {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (index, fault) in self.faults.iter().enumerate() {
            if index > 0 {
                f.write_str(",")?;
            }
            write!(f, "{fault}")?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(seconds: u64) -> Duration {
        Duration::from_secs(seconds)
    }

    #[test]
    fn the_examples_of_the_syntax_parse() {
        let plan = FaultPlan::parse(
            "noise:0.001, drop-sonar@30s,stall@20s+3s,brake-on@40s,unplug@60s+5s,brake-on@0s",
        )
        .unwrap();
        assert_eq!(
            plan.faults(),
            [
                PlannedFault {
                    kind: FaultKind::Noise { per_byte: 0.001 },
                    at: Duration::ZERO,
                    lasting: None
                },
                PlannedFault {
                    kind: FaultKind::DropSonar,
                    at: s(30),
                    lasting: None
                },
                PlannedFault {
                    kind: FaultKind::Stall,
                    at: s(20),
                    lasting: Some(s(3))
                },
                PlannedFault {
                    kind: FaultKind::BrakeOn,
                    at: s(40),
                    lasting: None
                },
                PlannedFault {
                    kind: FaultKind::Unplug,
                    at: s(60),
                    lasting: Some(s(5))
                },
                PlannedFault {
                    kind: FaultKind::BrakeOn,
                    at: Duration::ZERO,
                    lasting: None
                },
            ]
        );
        let windowed =
            FaultPlan::parse("noise@1.5s+250ms:0.5,garbage:1,bad-checksum@2min:0,truncate:0.25")
                .unwrap();
        assert_eq!(
            windowed.faults()[0],
            PlannedFault {
                kind: FaultKind::Noise { per_byte: 0.5 },
                at: Duration::from_millis(1500),
                lasting: Some(Duration::from_millis(250))
            }
        );
        assert_eq!(windowed.faults()[2].at, s(120));
        assert!(FaultPlan::parse("").unwrap().is_empty());
        assert!(FaultPlan::parse("  ").unwrap().is_empty());
    }

    #[test]
    fn a_plan_prints_as_it_parses() {
        for spec in [
            "noise:0.001,drop-sonar@30s,stall@20s+3s,brake-on@40s,unplug@60s+5s",
            "noise@1500ms+250ms:0.5,garbage:1,brake-on@0s",
        ] {
            let plan = FaultPlan::parse(spec).unwrap();
            assert_eq!(plan.to_string(), spec);
            assert_eq!(plan.to_string().parse::<FaultPlan>().unwrap(), plan);
        }
    }

    #[test]
    fn bad_specs_name_the_bad_item_and_what_is_wrong() {
        let problem = |spec: &str| FaultPlan::parse(spec).unwrap_err();
        let cases: [(&str, &str, FaultSpecProblem); 14] = [
            ("noise:0.1,,stall@1s+1s", "", FaultSpecProblem::EmptyItem),
            ("noise:0.1,", "", FaultSpecProblem::EmptyItem),
            (
                "hiccup@3s",
                "hiccup@3s",
                FaultSpecProblem::UnknownKind("hiccup".into()),
            ),
            (
                "stall@20+3s",
                "stall@20+3s",
                FaultSpecProblem::BadTime("20".into()),
            ),
            (
                "stall@20s+-3s",
                "stall@20s+-3s",
                FaultSpecProblem::BadTime("-3s".into()),
            ),
            (
                "stall@infs+3s",
                "stall@infs+3s",
                FaultSpecProblem::BadTime("infs".into()),
            ),
            (
                "noise:1.5",
                "noise:1.5",
                FaultSpecProblem::BadRate("1.5".into()),
            ),
            (
                "noise:NaN",
                "noise:NaN",
                FaultSpecProblem::BadRate("NaN".into()),
            ),
            (
                "noise",
                "noise",
                FaultSpecProblem::MissingRate { kind: "noise" },
            ),
            (
                "brake-on@4s:0.5",
                "brake-on@4s:0.5",
                FaultSpecProblem::UnexpectedRate { kind: "brake-on" },
            ),
            (
                "stall@20s",
                "stall@20s",
                FaultSpecProblem::MissingDuration { kind: "stall" },
            ),
            (
                "unplug@60s",
                "unplug@60s",
                FaultSpecProblem::MissingDuration { kind: "unplug" },
            ),
            (
                "drop-sonar@30s+1s",
                "drop-sonar@30s+1s",
                FaultSpecProblem::UnexpectedDuration {
                    kind: "drop-sonar",
                    why: "it lasts until the host sends SONAR_RUN again",
                },
            ),
            (
                "stall+3s",
                "stall+3s",
                FaultSpecProblem::DurationWithoutTime { kind: "stall" },
            ),
        ];
        for (spec, item, expected) in cases {
            let error = problem(spec);
            assert_eq!(error.item, item, "{spec}");
            assert_eq!(error.problem, expected, "{spec}");
        }
        let message = problem("noise:0.1,stall@20s").to_string();
        assert_eq!(
            message,
            "fault `stall@20s`: stall needs a duration, e.g. stall@20s+3s"
        );
        assert!(
            problem("wobble")
                .to_string()
                .contains("known: noise, garbage")
        );
    }

    #[test]
    fn rates_hold_in_their_windows_and_the_highest_wins() {
        let plan = FaultPlan::parse("noise@10s+5s:0.01,noise@12s:0.2,truncate@1s+1s:0.5").unwrap();
        assert_eq!(plan.rates_at(s(0)), PlanRates::default());
        assert_eq!(plan.rates_at(s(1)).truncation, 0.5);
        assert_eq!(
            plan.rates_at(s(2)).truncation,
            0.0,
            "a window ends at its end"
        );
        assert_eq!(plan.rates_at(s(10)).noise_per_byte, 0.01);
        assert_eq!(plan.rates_at(s(13)).noise_per_byte, 0.2);
        assert_eq!(plan.rates_at(s(100)).noise_per_byte, 0.2);
        assert!(plan.sets_frame_rates());
        assert!(!FaultPlan::parse("noise:0.1").unwrap().sets_frame_rates());
        let steps = FaultPlan::parse("unplug@60s+5s,stall@20s+3s,noise:0.1")
            .unwrap()
            .steps();
        assert_eq!(
            steps,
            [
                (Duration::ZERO, PlanStep::Rates),
                (s(20), PlanStep::Stall(s(3))),
                (s(60), PlanStep::Unplug),
                (s(65), PlanStep::Replug),
            ]
        );
    }
}
