//! Missions: the planner's script, a list of phases, each a mode with a length or an end
//! condition, as written on the command line: `explore:10m,survey:1m,goto:3,1.5,return-home`.

use mage_schema::Waypoint;
use std::fmt;
use std::str::FromStr;
use std::time::Duration;

/// What the robot does during a phase.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Mode {
    /// Wander with boredom escapes, mapping and landmark schemas on (paper 3.7: "to begin
    /// a random wander with mapping and localization, all the top level has to do is tell
    /// the middle level to turn on the wander, mapping, and localization schema").
    Explore,
    /// Stand still and look for landmarks (paper 3.4): motion schemas off, the landmark
    /// schema at a high rate.
    Survey,
    /// Drive to a point of the map frame.
    Goto(Waypoint),
    /// Drive to a node of the topological map, by its index.
    GotoNode(usize),
    /// Drive back to where the run started.
    ReturnHome,
    /// Frontier exploration (Yamauchi 1997; the paper's section 2.5): drive to one
    /// boundary of mapped open space and unknown after another, until none is left.
    Frontier,
    /// Drive as the operator asks (the `teleop` schema, with a dead-man), the reactive
    /// layer still having the final say.
    Teleop,
    /// Stand still: every motion schema off, the maps still kept.
    Pause,
}

impl fmt::Display for Mode {
    fn fmt(&self, formatter: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Explore => formatter.write_str("explore"),
            Self::Survey => formatter.write_str("survey"),
            Self::Goto(point) => write!(formatter, "goto:{},{}", point.x_m, point.y_m),
            Self::GotoNode(node) => write!(formatter, "goto:node:{node}"),
            Self::ReturnHome => formatter.write_str("return-home"),
            Self::Frontier => formatter.write_str("frontier"),
            Self::Teleop => formatter.write_str("teleop"),
            Self::Pause => formatter.write_str("pause"),
        }
    }
}

impl Mode {
    /// True for the modes that drive to goals (and may end on arriving, or, for
    /// frontier exploration, on finding nothing left to explore).
    #[must_use]
    pub const fn has_goal(&self) -> bool {
        matches!(
            self,
            Self::Goto(_) | Self::GotoNode(_) | Self::ReturnHome | Self::Frontier
        )
    }

    /// True for the modes that find their way on the maps: the evidence grid (`map`) and
    /// the topological map (`path`) must be on.
    #[must_use]
    pub const fn needs_map(&self) -> bool {
        self.has_goal()
    }
}

/// When a phase ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PhaseEnd {
    /// After this long.
    After(Duration),
    /// On arrival at the goal, or after the timeout if one is given.
    Arrival { timeout: Option<Duration> },
    /// Only when the run ends (the last phase only).
    RunEnd,
    /// When the operator says `resume` (a teleop or pause begun at run time).
    UntilResumed,
}

/// One phase of a mission.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Phase {
    pub mode: Mode,
    pub end: PhaseEnd,
}

/// A mission that cannot be parsed. Each variant names the part at fault.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum MissionError {
    #[error("the mission has no phases")]
    Empty,
    #[error("phase {number} is empty (two commas in a row?)")]
    EmptyPhase { number: usize },
    #[error(
        "`{part}`: unknown mode (explore, explore:frontier, frontier, survey, goto:X,Y, goto:node:N, return-home, teleop, pause)"
    )]
    UnknownMode { part: String },
    #[error("`{part}`: a duration needs a unit, s or m (as in 90s or 10m)")]
    MissingUnit { part: String },
    #[error("`{part}`: unknown unit (s or m)")]
    UnknownUnit { part: String },
    #[error("`{part}`: a duration cannot be negative")]
    NegativeDuration { part: String },
    #[error("`{part}`: not a duration (as in 90s or 10m)")]
    BadDuration { part: String },
    #[error("`{part}`: a node is a number, as in goto:node:3")]
    BadNode { part: String },
    #[error("`{part}`: bad coordinates, goto takes X,Y in metres (as in goto:3,1.5)")]
    BadCoordinates { part: String },
    #[error("`{part}`: only the last phase may run without a length")]
    UnboundedPhase { part: String },
    #[error("`{part}`: on-fail takes next, return-home or stop")]
    BadOnFail { part: String },
    #[error("`{part}`: a phase lasts at most ten years")]
    TooLong { part: String },
}

/// What the mission does after a goal phase fails (its goal found unreachable, or not
/// reached in its time).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum OnFail {
    /// Go on with the next phase (the default).
    #[default]
    Next,
    /// Drop the rest of the mission and drive home.
    ReturnHome,
    /// Drop the rest of the mission: every schema off, the robot stands still.
    Stop,
}

/// A list of phases, run in order.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Mission {
    pub phases: Vec<Phase>,
    /// `on-fail:next|return-home|stop` anywhere in the mission.
    pub on_fail: OnFail,
}

impl Mission {
    /// Parses `mode[:length],mode[:length],...`:
    ///
    /// - `explore:10m`, `survey:90s`: the mode for that long (units `s` and `m`); without
    ///   a length (`explore`) only as the last phase, which then lasts until the run ends;
    /// - `goto:X,Y` (metres, map frame) ends on arrival; `goto:X,Y:2m` gives up after two
    ///   minutes; `goto:node:N` (or `goto:node:N:2m`) drives to node N of the
    ///   topological map;
    /// - `return-home` ends on arrival at the start pose; `return-home:5m` gives up after
    ///   five minutes;
    /// - `teleop:5m`, `pause:30s`: driven by the operator, or standing still (without a
    ///   length, as the last phase, until the run ends);
    /// - `frontier` (or `explore:frontier`) explores frontiers until none is left;
    ///   `frontier:10m` (or `explore:frontier:10m`) for at most ten minutes;
    /// - `on-fail:next|return-home|stop`, anywhere, says what follows a goal phase that
    ///   fails (unreachable, or timed out): the next phase (the default), a return home
    ///   in place of the rest, or the end of the mission.
    ///
    /// # Errors
    /// The first bad part: an unknown mode, a duration without a unit, with an unknown
    /// unit, negative or unreadable, bad coordinates, or a phase without a length before
    /// the last.
    pub fn parse(spec: &str) -> Result<Self, MissionError> {
        // `on-fail:` is not a phase: taken out first, so that a phase before it may still
        // be the last.
        let mut on_fail = OnFail::default();
        let mut kept = Vec::new();
        for piece in spec.split(',') {
            let Some(policy) = piece.trim().strip_prefix("on-fail:") else {
                kept.push(piece);
                continue;
            };
            on_fail = match policy.trim() {
                "next" => OnFail::Next,
                "return-home" => OnFail::ReturnHome,
                "stop" => OnFail::Stop,
                _ => {
                    return Err(MissionError::BadOnFail {
                        part: piece.trim().to_owned(),
                    });
                }
            };
        }
        let rest = kept.join(",");
        let mut pieces = rest.split(',').map(str::trim).peekable();
        let mut phases = Vec::new();
        while let Some(piece) = pieces.next() {
            if piece.is_empty() {
                let last = pieces.peek().is_none();
                match (last, phases.is_empty()) {
                    (true, false) => break, // a trailing comma
                    (true, true) => return Err(MissionError::Empty),
                    (false, _) => {
                        return Err(MissionError::EmptyPhase {
                            number: phases.len() + 1,
                        });
                    }
                }
            }
            let (mode_name, argument) = match piece.split_once(':') {
                Some((mode, argument)) => (mode.trim(), Some(argument.trim())),
                None => (piece, None),
            };
            let frontier_argument = match (mode_name, argument) {
                ("frontier", argument) => Some(argument),
                ("explore", Some(argument))
                    if argument.split(':').next().map(str::trim) == Some("frontier") =>
                {
                    Some(argument.split_once(':').map(|(_, length)| length.trim()))
                }
                _ => None,
            };
            let phase =
                match mode_name {
                    _ if frontier_argument.is_some() => Phase {
                        mode: Mode::Frontier,
                        end: match frontier_argument.flatten() {
                            Some(length) => PhaseEnd::After(parse_duration(length, piece)?),
                            None => PhaseEnd::Arrival { timeout: None },
                        },
                    },
                    "explore" | "survey" | "teleop" | "pause" => {
                        let mode = match mode_name {
                            "explore" => Mode::Explore,
                            "survey" => Mode::Survey,
                            "teleop" => Mode::Teleop,
                            _ => Mode::Pause,
                        };
                        let end = match argument {
                            Some(length) => PhaseEnd::After(parse_duration(length, piece)?),
                            None if pieces.peek().is_none() => PhaseEnd::RunEnd,
                            None => {
                                return Err(MissionError::UnboundedPhase {
                                    part: piece.to_owned(),
                                });
                            }
                        };
                        Phase { mode, end }
                    }
                    "goto" if argument.is_some_and(|argument| argument.starts_with("node:")) => {
                        let rest = argument.unwrap_or_default().trim_start_matches("node:");
                        let (node_text, timeout) = match rest.split_once(':') {
                            Some((node_text, timeout)) => {
                                (node_text, Some(parse_duration(timeout.trim(), piece)?))
                            }
                            None => (rest, None),
                        };
                        let node = node_text.trim().parse::<usize>().map_err(|_| {
                            MissionError::BadNode {
                                part: piece.to_owned(),
                            }
                        })?;
                        Phase {
                            mode: Mode::GotoNode(node),
                            end: PhaseEnd::Arrival { timeout },
                        }
                    }
                    "goto" => {
                        let y_piece = pieces.next();
                        let part = match y_piece {
                            Some(y_piece) => format!("{piece},{y_piece}"),
                            None => piece.to_owned(),
                        };
                        let bad = || MissionError::BadCoordinates { part: part.clone() };
                        let x_m = argument.and_then(parse_coordinate).ok_or_else(bad)?;
                        let y_piece = y_piece.ok_or_else(bad)?;
                        let (y_text, timeout) = match y_piece.split_once(':') {
                            Some((y_text, timeout)) => {
                                (y_text, Some(parse_duration(timeout.trim(), &part)?))
                            }
                            None => (y_piece, None),
                        };
                        let y_m = parse_coordinate(y_text).ok_or_else(bad)?;
                        Phase {
                            mode: Mode::Goto(Waypoint::new(x_m, y_m)),
                            end: PhaseEnd::Arrival { timeout },
                        }
                    }
                    "return-home" => Phase {
                        mode: Mode::ReturnHome,
                        end: PhaseEnd::Arrival {
                            timeout: argument
                                .map(|length| parse_duration(length, piece))
                                .transpose()?,
                        },
                    },
                    _ => {
                        return Err(MissionError::UnknownMode {
                            part: piece.to_owned(),
                        });
                    }
                };
            phases.push(phase);
        }
        if phases.is_empty() {
            return Err(MissionError::Empty);
        }
        Ok(Self { phases, on_fail })
    }
}

/// The mission as `--mission` spells it: [`Mission::parse`] reads it back to the same
/// phases (durations to the nanosecond).
impl fmt::Display for Mission {
    fn fmt(&self, formatter: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (index, phase) in self.phases.iter().enumerate() {
            if index > 0 {
                formatter.write_str(",")?;
            }
            write!(formatter, "{}", phase.mode)?;
            match phase.end {
                PhaseEnd::After(length)
                | PhaseEnd::Arrival {
                    timeout: Some(length),
                } => write!(
                    formatter,
                    ":{}.{:09}s",
                    length.as_secs(),
                    length.subsec_nanos()
                )?,
                PhaseEnd::Arrival { timeout: None } | PhaseEnd::RunEnd | PhaseEnd::UntilResumed => {
                }
            }
        }
        match self.on_fail {
            OnFail::Next => Ok(()),
            OnFail::ReturnHome => formatter.write_str(",on-fail:return-home"),
            OnFail::Stop => formatter.write_str(",on-fail:stop"),
        }
    }
}

impl FromStr for Mission {
    type Err = MissionError;

    fn from_str(spec: &str) -> Result<Self, Self::Err> {
        Self::parse(spec)
    }
}

fn parse_coordinate(text: &str) -> Option<f64> {
    text.trim()
        .parse::<f64>()
        .ok()
        .filter(|value| value.is_finite())
}

/// `90s` or `10m`; `part` is the phase named in errors.
fn parse_duration(text: &str, part: &str) -> Result<Duration, MissionError> {
    let part = || part.to_owned();
    let (number, seconds_per_unit) = if let Some(number) = text.strip_suffix('s') {
        (number, 1.0)
    } else if let Some(number) = text.strip_suffix('m') {
        (number, 60.0)
    } else if text.parse::<f64>().is_ok() {
        return Err(MissionError::MissingUnit { part: part() });
    } else if text
        .trim_end_matches(|c: char| c.is_ascii_alphabetic())
        .parse::<f64>()
        .is_ok()
    {
        return Err(MissionError::UnknownUnit { part: part() });
    } else {
        return Err(MissionError::BadDuration { part: part() });
    };
    let value: f64 = number
        .trim()
        .parse()
        .map_err(|_| MissionError::BadDuration { part: part() })?;
    if value < 0.0 {
        return Err(MissionError::NegativeDuration { part: part() });
    }
    let length = Duration::try_from_secs_f64(value * seconds_per_unit)
        .map_err(|_| MissionError::BadDuration { part: part() })?;
    // Far past any battery, and a bound that keeps every deadline's arithmetic finite.
    if length > MAX_PHASE {
        return Err(MissionError::TooLong { part: part() });
    }
    Ok(length)
}

/// The longest a phase may be given.
pub const MAX_PHASE: Duration = Duration::from_secs(10 * 365 * 24 * 3600);

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn minutes(count: u64) -> Duration {
        Duration::from_secs(60 * count)
    }

    #[test]
    fn a_phase_longer_than_ten_years_is_refused() {
        for spec in ["explore:1e19s", "goto:1,2:1e9m", "teleop:6000000m"] {
            assert!(
                matches!(Mission::parse(spec), Err(MissionError::TooLong { .. })),
                "{spec}"
            );
        }
        assert!(
            Mission::parse("explore:5000000m").is_ok(),
            "under ten years"
        );
    }

    #[test]
    fn a_mission_written_out_parses_back_to_itself() {
        for spec in [
            "explore:10m,survey:1m,explore:4m",
            "goto:3,-1.5:90s,goto:node:4,return-home:2m,frontier:10m,teleop:5s,pause:1.5s,explore",
            "on-fail:return-home,goto:0.1,0.2,survey:30s",
            "frontier,pause",
        ] {
            let mission = Mission::parse(spec).expect(spec);
            let written = mission.to_string();
            assert_eq!(
                Mission::parse(&written),
                Ok(mission),
                "`{spec}` as `{written}`"
            );
        }
    }

    #[test]
    fn parses_the_example_mission() {
        let mission = Mission::parse("explore:10m,survey:1m,explore:4m").expect("valid");
        assert_eq!(
            mission.phases,
            vec![
                Phase {
                    mode: Mode::Explore,
                    end: PhaseEnd::After(minutes(10))
                },
                Phase {
                    mode: Mode::Survey,
                    end: PhaseEnd::After(minutes(1))
                },
                Phase {
                    mode: Mode::Explore,
                    end: PhaseEnd::After(minutes(4))
                },
            ]
        );
    }

    #[test]
    fn parses_goals_timeouts_and_an_open_last_phase() {
        let mission =
            Mission::parse("goto:3,1.5, goto:-2,0.5:90s,return-home:2m,return-home,explore")
                .expect("valid");
        assert_eq!(
            mission.phases,
            vec![
                Phase {
                    mode: Mode::Goto(Waypoint::new(3.0, 1.5)),
                    end: PhaseEnd::Arrival { timeout: None }
                },
                Phase {
                    mode: Mode::Goto(Waypoint::new(-2.0, 0.5)),
                    end: PhaseEnd::Arrival {
                        timeout: Some(Duration::from_secs(90))
                    }
                },
                Phase {
                    mode: Mode::ReturnHome,
                    end: PhaseEnd::Arrival {
                        timeout: Some(minutes(2))
                    }
                },
                Phase {
                    mode: Mode::ReturnHome,
                    end: PhaseEnd::Arrival { timeout: None }
                },
                Phase {
                    mode: Mode::Explore,
                    end: PhaseEnd::RunEnd
                },
            ]
        );
        assert_eq!(
            Mission::parse("survey:0.5m").expect("valid").phases[0].end,
            PhaseEnd::After(Duration::from_secs(30))
        );
    }

    #[test]
    fn errors_name_the_bad_part() {
        let cases = [
            ("", MissionError::Empty),
            (" ", MissionError::Empty),
            (
                "explore:1m,,survey:1m",
                MissionError::EmptyPhase { number: 2 },
            ),
            (
                "explore:1m,dance:2m",
                MissionError::UnknownMode {
                    part: "dance:2m".into(),
                },
            ),
            (
                "explore:10",
                MissionError::MissingUnit {
                    part: "explore:10".into(),
                },
            ),
            (
                "explore:10h",
                MissionError::UnknownUnit {
                    part: "explore:10h".into(),
                },
            ),
            (
                "survey:-1m",
                MissionError::NegativeDuration {
                    part: "survey:-1m".into(),
                },
            ),
            (
                "survey:soon",
                MissionError::BadDuration {
                    part: "survey:soon".into(),
                },
            ),
            (
                "survey:xm",
                MissionError::BadDuration {
                    part: "survey:xm".into(),
                },
            ),
            (
                "goto:3",
                MissionError::BadCoordinates {
                    part: "goto:3".into(),
                },
            ),
            (
                "goto:a,1",
                MissionError::BadCoordinates {
                    part: "goto:a,1".into(),
                },
            ),
            (
                "goto:1,b",
                MissionError::BadCoordinates {
                    part: "goto:1,b".into(),
                },
            ),
            (
                "goto:1,inf",
                MissionError::BadCoordinates {
                    part: "goto:1,inf".into(),
                },
            ),
            (
                "goto:1,2:-5s",
                MissionError::NegativeDuration {
                    part: "goto:1,2:-5s".into(),
                },
            ),
            (
                "explore,survey:1m",
                MissionError::UnboundedPhase {
                    part: "explore".into(),
                },
            ),
        ];
        for (spec, expected) in cases {
            assert_eq!(Mission::parse(spec), Err(expected), "{spec}");
        }
        let message = Mission::parse("explore:2m,survey:-3s")
            .expect_err("negative")
            .to_string();
        assert!(message.contains("survey:-3s"), "{message}");
    }

    #[test]
    fn on_fail_says_what_follows_a_failed_goal() {
        assert_eq!(
            Mission::parse("goto:1,2").expect("valid").on_fail,
            OnFail::Next
        );
        let mission = Mission::parse("goto:1,2:1m,on-fail:return-home,explore").expect("valid");
        assert_eq!(mission.on_fail, OnFail::ReturnHome);
        assert_eq!(mission.phases.len(), 2);
        assert_eq!(
            mission.phases[1].end,
            PhaseEnd::RunEnd,
            "still the last phase"
        );
        assert_eq!(
            Mission::parse("on-fail:stop,goto:node:3")
                .expect("valid")
                .on_fail,
            OnFail::Stop
        );
        assert_eq!(
            Mission::parse("goto:1,2,on-fail:later"),
            Err(MissionError::BadOnFail {
                part: "on-fail:later".into()
            })
        );
        assert_eq!(Mission::parse("on-fail:stop"), Err(MissionError::Empty));
    }

    #[test]
    fn frontier_exploration_parses_with_and_without_a_length() {
        let mission = Mission::parse("frontier:10m,explore:frontier:30s,explore:frontier,frontier")
            .expect("valid");
        let frontier = |end| Phase {
            mode: Mode::Frontier,
            end,
        };
        assert_eq!(
            mission.phases,
            vec![
                frontier(PhaseEnd::After(minutes(10))),
                frontier(PhaseEnd::After(Duration::from_secs(30))),
                // Without a length it ends when nothing is left to explore, so it may
                // come before other phases.
                frontier(PhaseEnd::Arrival { timeout: None }),
                frontier(PhaseEnd::Arrival { timeout: None }),
            ]
        );
        assert_eq!(mission.phases[0].mode.to_string(), "frontier");
        assert!(Mode::Frontier.needs_map() && !Mode::Explore.needs_map());
        assert_eq!(
            Mission::parse("frontier:soon"),
            Err(MissionError::BadDuration {
                part: "frontier:soon".into()
            })
        );
        assert_eq!(
            Mission::parse("explore:frontier:5"),
            Err(MissionError::MissingUnit {
                part: "explore:frontier:5".into()
            })
        );
    }

    #[test]
    fn modes_print_as_written() {
        let mission = Mission::parse("explore:1s,survey:1s,goto:3,1.5,return-home").expect("valid");
        let names: Vec<String> = mission
            .phases
            .iter()
            .map(|phase| phase.mode.to_string())
            .collect();
        assert_eq!(names, ["explore", "survey", "goto:3,1.5", "return-home"]);
    }

    proptest! {
        #[test]
        fn parsing_never_panics(spec in "\\PC{0,60}") {
            let _ = Mission::parse(&spec);
        }

        #[test]
        fn written_durations_read_back(seconds in 0u32..100_000, minutes in 0u32..1000) {
            let mission = Mission::parse(&format!("explore:{seconds}s,survey:{minutes}m")).expect("valid");
            prop_assert_eq!(mission.phases[0].end, PhaseEnd::After(Duration::from_secs(u64::from(seconds))));
            prop_assert_eq!(mission.phases[1].end, PhaseEnd::After(Duration::from_secs(60 * u64::from(minutes))));
        }
    }
}
