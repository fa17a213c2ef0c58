//! The mapping schema's rules (paper 3.6.1): which readings are believed, and how a sonar
//! and the infrared sensor facing the same way make one continuous range sensor.

use crate::error::GridError;
use crate::grid::{BeamKind, EvidenceGrid};
use mage_robot::{Pose2D, RobotProfile, RobotState, Stamp, TransducerPose};
use serde::{Deserialize, Serialize};

/// What to do with a sonar reading that heard no echo.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum NoEchoPolicy {
    /// Enter nothing (the default). A missing echo is as often a specular reflection off
    /// a smooth wall met at a glancing angle as it is open space (Moravec and Blackwell's
    /// hallway run: more than half the readings too long or missing), and clearing the
    /// cone on it would erase walls the robot has seen.
    Skip,
    /// Enter the cone as empty out to `range_m` (at most the sonar's accepted maximum),
    /// with no occupied arc.
    Clear { range_m: f64 },
}

/// Which readings the grid believes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MappingRules {
    /// Sonar readings under this are discarded (paper: 30 cm).
    pub sonar_min_range_m: f64,
    /// Sonar readings over this are discarded (paper: 3 m).
    pub sonar_max_range_m: f64,
    /// Infrared readings are accepted from here (paper: 5 cm)...
    pub infrared_min_range_m: f64,
    /// ...to here (paper: 30 cm).
    pub infrared_max_range_m: f64,
    pub no_echo: NoEchoPolicy,
}

impl Default for MappingRules {
    fn default() -> Self {
        Self {
            sonar_min_range_m: 0.30,
            sonar_max_range_m: 3.0,
            infrared_min_range_m: 0.05,
            infrared_max_range_m: 0.30,
            no_echo: NoEchoPolicy::Skip,
        }
    }
}

impl MappingRules {
    /// # Errors
    /// Ranges that are empty, negative or not finite.
    pub fn validate(&self) -> Result<(), GridError> {
        let ordered = |field, low: f64, high: f64| {
            if low.is_finite() && high.is_finite() && low >= 0.0 && low < high {
                Ok(())
            } else {
                Err(GridError::InvalidConfig {
                    field,
                    expected: "0 ≤ min < max, finite",
                    value: low,
                })
            }
        };
        ordered(
            "sonar_min_range_m",
            self.sonar_min_range_m,
            self.sonar_max_range_m,
        )?;
        ordered(
            "infrared_min_range_m",
            self.infrared_min_range_m,
            self.infrared_max_range_m,
        )?;
        if let NoEchoPolicy::Clear { range_m } = self.no_echo
            && !(range_m > 0.0 && range_m <= self.sonar_max_range_m)
        {
            return Err(GridError::InvalidConfig {
                field: "no_echo.range_m",
                expected: "in (0, sonar_max_range_m]",
                value: range_m,
            });
        }
        Ok(())
    }

    /// How far a no-echo reading clears, were it entered.
    pub(crate) fn no_echo_clear_m(&self) -> f64 {
        match self.no_echo {
            NoEchoPolicy::Skip => self.sonar_max_range_m,
            NoEchoPolicy::Clear { range_m } => range_m,
        }
    }

    fn sonar_accepts(&self, range_m: f64) -> bool {
        (self.sonar_min_range_m..=self.sonar_max_range_m).contains(&range_m)
    }

    fn infrared_accepts(&self, range_m: f64) -> bool {
        (self.infrared_min_range_m..=self.infrared_max_range_m).contains(&range_m)
    }
}

/// What became of a reading (or of a sonar/infrared pair).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Entered {
    /// Entered as a sonar echo at this range, covering `cells`.
    Sonar { range_m: f64, cells: usize },
    /// Entered as an infrared echo at this range.
    Infrared { range_m: f64, cells: usize },
    /// A no-echo sonar reading cleared the cone (only under [`NoEchoPolicy::Clear`]).
    NoEchoCleared { cells: usize },
    /// Nothing entered: out of the accepted ranges, or no echo under
    /// [`NoEchoPolicy::Skip`].
    Discarded,
}

impl Entered {
    /// Cells the entry covered.
    #[must_use]
    pub fn cells(&self) -> usize {
        match self {
            Self::Sonar { cells, .. }
            | Self::Infrared { cells, .. }
            | Self::NoEchoCleared { cells } => *cells,
            Self::Discarded => 0,
        }
    }
}

/// What one pass over the state vector entered.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct EntrySummary {
    pub sonar: usize,
    pub infrared: usize,
    pub no_echo_cleared: usize,
    pub discarded: usize,
    pub cells: usize,
}

impl EvidenceGrid {
    /// Enters one sonar reading under the rules: discarded outside
    /// `sonar_min_range_m ..= sonar_max_range_m`; no echo as the [`NoEchoPolicy`] says.
    ///
    /// # Errors
    /// A non-finite robot pose.
    pub fn enter_sonar(
        &mut self,
        robot_in_map: &Pose2D,
        transducer: &TransducerPose,
        range_m: Option<f64>,
    ) -> Result<Entered, GridError> {
        let transducer_in_map = robot_in_map.compose(&transducer.as_pose());
        match range_m {
            Some(range_m) if self.rules.sonar_accepts(range_m) => {
                let cells = self.enter_beam(BeamKind::Sonar, &transducer_in_map, Some(range_m))?;
                Ok(Entered::Sonar { range_m, cells })
            }
            Some(_) => Ok(Entered::Discarded),
            None => match self.rules.no_echo {
                NoEchoPolicy::Skip => Ok(Entered::Discarded),
                NoEchoPolicy::Clear { .. } => {
                    let cells = self.enter_beam(BeamKind::Sonar, &transducer_in_map, None)?;
                    Ok(Entered::NoEchoCleared { cells })
                }
            },
        }
    }

    /// Enters one infrared reading: accepted only within
    /// `infrared_min_range_m ..= infrared_max_range_m`; no echo enters nothing.
    ///
    /// # Errors
    /// A non-finite robot pose.
    pub fn enter_infrared(
        &mut self,
        robot_in_map: &Pose2D,
        transducer: &TransducerPose,
        range_m: Option<f64>,
    ) -> Result<Entered, GridError> {
        match range_m {
            Some(range_m) if self.rules.infrared_accepts(range_m) => {
                let transducer_in_map = robot_in_map.compose(&transducer.as_pose());
                let cells =
                    self.enter_beam(BeamKind::Infrared, &transducer_in_map, Some(range_m))?;
                Ok(Entered::Infrared { range_m, cells })
            }
            _ => Ok(Entered::Discarded),
        }
    }

    /// Enters a sonar and the infrared sensor facing the same way as one continuous range
    /// sensor (paper 3.6.1): the infrared covers the near field the sonar cannot (its
    /// ring-down hides echoes under 30 cm), the sonar the rest. So:
    ///
    /// 1. an accepted infrared echo is the reading (an obstacle that near also hides
    ///    whatever the sonar claims beyond it);
    /// 2. otherwise an accepted sonar echo is the reading;
    /// 3. otherwise a sonar that heard nothing follows the [`NoEchoPolicy`];
    /// 4. otherwise (a sonar echo out of the accepted range) nothing is entered.
    ///
    /// # Errors
    /// A non-finite robot pose.
    pub fn enter_range_pair(
        &mut self,
        robot_in_map: &Pose2D,
        sonar: &TransducerPose,
        sonar_range_m: Option<f64>,
        infrared: &TransducerPose,
        infrared_range_m: Option<f64>,
    ) -> Result<Entered, GridError> {
        if infrared_range_m.is_some_and(|range_m| self.rules.infrared_accepts(range_m)) {
            return self.enter_infrared(robot_in_map, infrared, infrared_range_m);
        }
        self.enter_sonar(robot_in_map, sonar, sonar_range_m)
    }

    /// Enters every range reading of the state vector newer than `newer_than` (all of
    /// them for `None`), pairing each sonar with the infrared sensor that faces its way,
    /// then the robot's footprint. This is what the map schema does each period.
    ///
    /// # Errors
    /// A non-finite robot pose.
    pub fn enter_state(
        &mut self,
        robot_in_map: &Pose2D,
        profile: &RobotProfile,
        state: &RobotState,
        newer_than: Option<Stamp>,
    ) -> Result<EntrySummary, GridError> {
        self.enter_state_at(&|_| *robot_in_map, robot_in_map, profile, state, newer_than)
    }

    /// [`EvidenceGrid::enter_state`] with each reading entered at the robot's pose when
    /// it was taken, `pose_at(reading.stamp)`, and the footprint at `robot_in_map`.
    ///
    /// The map schema runs every 300 ms, so a reading can be that old; a robot turning
    /// at its top rate turns 27° in that time, which would smear every wall.
    ///
    /// # Errors
    /// A non-finite robot pose.
    pub fn enter_state_at(
        &mut self,
        pose_at: &dyn Fn(Stamp) -> Pose2D,
        robot_in_map: &Pose2D,
        profile: &RobotProfile,
        state: &RobotState,
        newer_than: Option<Stamp>,
    ) -> Result<EntrySummary, GridError> {
        let fresh = |stamp: Stamp| newer_than.is_none_or(|since| stamp > since);
        let mut summary = EntrySummary::default();
        let mut paired_infrared = vec![false; profile.ir.len()];
        for (sonar_index, infrared_index) in pair_by_heading(profile) {
            let Some(sonar_pose) = profile.sonar.get(sonar_index) else {
                continue;
            };
            let sonar_reading = state
                .sonar
                .get(sonar_index)
                .copied()
                .flatten()
                .filter(|r| fresh(r.stamp));
            let infrared = infrared_index.and_then(|index| {
                if let Some(paired) = paired_infrared.get_mut(index) {
                    *paired = true;
                }
                let reading = state
                    .ir
                    .get(index)
                    .copied()
                    .flatten()
                    .filter(|r| fresh(r.stamp));
                Some((profile.ir.get(index)?, reading))
            });
            // A sonar with no fresh reading is not a sonar that heard nothing: only a
            // fresh reading takes part.
            let entered = match (sonar_reading, infrared) {
                (Some(sonar_reading), Some((infrared_pose, Some(infrared_reading)))) => self
                    .enter_range_pair(
                        &pose_at(sonar_reading.stamp),
                        sonar_pose,
                        sonar_reading.range_m,
                        infrared_pose,
                        infrared_reading.range_m,
                    )?,
                (Some(sonar_reading), _) => self.enter_sonar(
                    &pose_at(sonar_reading.stamp),
                    sonar_pose,
                    sonar_reading.range_m,
                )?,
                (None, Some((infrared_pose, Some(infrared_reading)))) => self.enter_infrared(
                    &pose_at(infrared_reading.stamp),
                    infrared_pose,
                    infrared_reading.range_m,
                )?,
                (None, _) => continue,
            };
            summary.count(entered);
        }
        // Infrared sensors with no sonar facing their way stand alone.
        for (index, paired) in paired_infrared.iter().enumerate() {
            if *paired {
                continue;
            }
            let (Some(pose), Some(reading)) = (
                profile.ir.get(index),
                state.ir.get(index).copied().flatten(),
            ) else {
                continue;
            };
            if fresh(reading.stamp) {
                let entered =
                    self.enter_infrared(&pose_at(reading.stamp), pose, reading.range_m)?;
                summary.count(entered);
            }
        }
        summary.cells += self.enter_footprint(robot_in_map, profile.body_radius_m);
        Ok(summary)
    }
}

impl EntrySummary {
    fn count(&mut self, entered: Entered) {
        self.cells += entered.cells();
        match entered {
            Entered::Sonar { .. } => self.sonar += 1,
            Entered::Infrared { .. } => self.infrared += 1,
            Entered::NoEchoCleared { .. } => self.no_echo_cleared += 1,
            Entered::Discarded => self.discarded += 1,
        }
    }
}

/// For each sonar of the profile, the infrared sensor facing the same way (within half a
/// degree), if any. The Magellan Pro's IR ring is wired in a different order from its
/// sonar ring, so pairs are found by heading, not by index.
#[must_use]
pub fn pair_by_heading(profile: &RobotProfile) -> Vec<(usize, Option<usize>)> {
    let tolerance_rad = 0.5_f64.to_radians();
    profile
        .sonar
        .iter()
        .enumerate()
        .map(|(sonar_index, sonar)| {
            let infrared = profile.ir.iter().position(|infrared| {
                mage_robot::normalize_angle(infrared.heading_rad - sonar.heading_rad).abs()
                    < tolerance_rad
            });
            (sonar_index, infrared)
        })
        .collect()
}
