//! `--localize`: which gain turns a sighting into a correction.

use std::fmt;

/// How landmark sightings correct the pose estimate (paper section 3.9.2 and beyond).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LocalizeMode {
    /// Odometry alone (K = 0). Rings are still dropped and seen, never used.
    Off,
    /// The simulator's truth (an oracle the bin provides); the landmark schemas treat it
    /// as `Off`.
    Truth,
    /// K = 1: jump to the corrected pose.
    Jump,
    /// Fixed gains for x, y and for θ (`const:KXY,KTHETA`).
    Constant { position: f64, heading: f64 },
    /// One gain for x, y and θ, linear in the ring's distance from `near` (at the near
    /// end of the camera's band) to `far` (`distance:NEAR..FAR`).
    Distance { near: f64, far: f64 },
    /// K for x, y falling with distance, K for θ rising with it.
    PerAxis,
    /// P grows with the odometry travelled since the last correction, K = P / (P + R).
    Growing,
    /// A full extended Kalman filter over (x, y, θ).
    Ekf,
    /// EKF-SLAM: the pose and every ring's position in one filter ([`crate::RingSlam`]).
    Slam,
}

/// A `--localize` value that cannot be read. Each variant names the part at fault.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LocalizeModeError {
    #[error(
        "unknown localization mode `{given}`; known: off, truth, jump, const:KXY,KTHETA, distance:NEAR..FAR, peraxis, growing, ekf, slam"
    )]
    Unknown { given: String },
    #[error("`{given}`: {mode} needs {expected}")]
    BadShape {
        given: String,
        mode: &'static str,
        expected: &'static str,
    },
    #[error("`{given}`: `{part}` is not a number")]
    NotANumber { given: String, part: String },
    #[error("`{given}`: gain `{part}` must lie in [0, 1]")]
    GainOutOfRange { given: String, part: String },
}

impl LocalizeMode {
    /// The paper's good setting, `const:0.3,0.1`.
    pub const PAPER_DEFAULT: LocalizeMode = LocalizeMode::Constant {
        position: 0.3,
        heading: 0.1,
    };

    /// Reads a `--localize` value: `off`, `truth`, `jump`, `const:KXY,KTHETA`,
    /// `distance:NEAR..FAR`, `peraxis`, `growing`, `ekf` or `slam` (case-insensitive names).
    ///
    /// # Errors
    /// A [`LocalizeModeError`] naming the bad part.
    pub fn parse(text: &str) -> Result<LocalizeMode, LocalizeModeError> {
        let given = text.trim();
        let (name, arguments) = match given.split_once(':') {
            Some((name, arguments)) => (name.trim(), Some(arguments.trim())),
            None => (given, None),
        };
        let number = |part: &str| -> Result<f64, LocalizeModeError> {
            let part = part.trim();
            let value: f64 = part.parse().map_err(|_| LocalizeModeError::NotANumber {
                given: given.to_owned(),
                part: part.to_owned(),
            })?;
            if (0.0..=1.0).contains(&value) {
                Ok(value)
            } else {
                Err(LocalizeModeError::GainOutOfRange {
                    given: given.to_owned(),
                    part: part.to_owned(),
                })
            }
        };
        let shape = |mode, expected| LocalizeModeError::BadShape {
            given: given.to_owned(),
            mode,
            expected,
        };
        let bare = |mode: LocalizeMode, label: &'static str| match arguments {
            None => Ok(mode),
            Some(_) => Err(shape(label, "no arguments")),
        };
        match name.to_ascii_lowercase().as_str() {
            "off" => bare(LocalizeMode::Off, "off"),
            "truth" => bare(LocalizeMode::Truth, "truth"),
            "jump" => bare(LocalizeMode::Jump, "jump"),
            "peraxis" => bare(LocalizeMode::PerAxis, "peraxis"),
            "growing" => bare(LocalizeMode::Growing, "growing"),
            "ekf" => bare(LocalizeMode::Ekf, "ekf"),
            "slam" => bare(LocalizeMode::Slam, "slam"),
            "const" => {
                let expected = "two gains, as in const:0.3,0.1";
                let arguments = arguments.ok_or_else(|| shape("const", expected))?;
                match arguments.split(',').collect::<Vec<_>>().as_slice() {
                    [position, heading] => Ok(LocalizeMode::Constant {
                        position: number(position)?,
                        heading: number(heading)?,
                    }),
                    _ => Err(shape("const", expected)),
                }
            }
            "distance" => {
                let expected = "a gain range, as in distance:0.4..0.1";
                let arguments = arguments.ok_or_else(|| shape("distance", expected))?;
                match arguments.split_once("..") {
                    Some((near, far)) => Ok(LocalizeMode::Distance {
                        near: number(near)?,
                        far: number(far)?,
                    }),
                    None => Err(shape("distance", expected)),
                }
            }
            _ => Err(LocalizeModeError::Unknown {
                given: given.to_owned(),
            }),
        }
    }

    /// True if sightings change the estimate in this mode (`off` and `truth` do not).
    #[must_use]
    pub fn corrects(&self) -> bool {
        !matches!(self, LocalizeMode::Off | LocalizeMode::Truth)
    }
}

impl Default for LocalizeMode {
    /// The paper's good setting, `const:0.3,0.1`.
    fn default() -> Self {
        LocalizeMode::PAPER_DEFAULT
    }
}

impl std::str::FromStr for LocalizeMode {
    type Err = LocalizeModeError;

    fn from_str(text: &str) -> Result<Self, Self::Err> {
        LocalizeMode::parse(text)
    }
}

impl fmt::Display for LocalizeMode {
    /// The `--localize` spelling, which [`LocalizeMode::parse`] reads back.
    fn fmt(&self, formatter: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LocalizeMode::Off => write!(formatter, "off"),
            LocalizeMode::Truth => write!(formatter, "truth"),
            LocalizeMode::Jump => write!(formatter, "jump"),
            LocalizeMode::Constant { position, heading } => {
                write!(formatter, "const:{position},{heading}")
            }
            LocalizeMode::Distance { near, far } => write!(formatter, "distance:{near}..{far}"),
            LocalizeMode::PerAxis => write!(formatter, "peraxis"),
            LocalizeMode::Growing => write!(formatter, "growing"),
            LocalizeMode::Ekf => write!(formatter, "ekf"),
            LocalizeMode::Slam => write!(formatter, "slam"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_cli_spelling_parses_and_prints_back() {
        for text in [
            "off",
            "truth",
            "jump",
            "const:0.3,0.1",
            "distance:0.3..0.7",
            "distance:0.4..0.1",
            "peraxis",
            "growing",
            "ekf",
            "slam",
        ] {
            let mode = LocalizeMode::parse(text).unwrap();
            assert_eq!(mode.to_string(), text);
        }
        assert_eq!(
            LocalizeMode::parse(" CONST: 0.5 , 0.5 ").unwrap(),
            LocalizeMode::Constant {
                position: 0.5,
                heading: 0.5
            }
        );
        assert_eq!(
            LocalizeMode::parse("const:0.3,0.1").unwrap(),
            LocalizeMode::PAPER_DEFAULT
        );
        assert!(!LocalizeMode::Truth.corrects() && LocalizeMode::Jump.corrects());
    }

    #[test]
    fn errors_name_the_bad_part() {
        let message = |text: &str| LocalizeMode::parse(text).unwrap_err().to_string();
        assert!(message("kalman").contains("unknown localization mode `kalman`"));
        assert!(message("const:0.3").contains("two gains"));
        assert!(message("const").contains("two gains"));
        assert!(message("const:0.3,x").contains("`x` is not a number"));
        assert!(message("const:0.3,1.5").contains("gain `1.5` must lie in [0, 1]"));
        assert!(message("distance:0.3-0.7").contains("gain range"));
        assert!(message("distance:..0.7").contains("`` is not a number"));
        assert!(message("ekf:3").contains("no arguments"));
        assert_eq!(
            LocalizeMode::parse("off:1"),
            Err(LocalizeModeError::BadShape {
                given: "off:1".into(),
                mode: "off",
                expected: "no arguments"
            })
        );
    }
}
