//! `summary.json`: the stable contract of a run. Fields are only ever added.

use serde::{Deserialize, Serialize};

/// Final, root-mean-square and maximum of an error sampled over a run.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ErrorStats {
    #[serde(rename = "final")]
    pub final_value: f64,
    pub rms: f64,
    pub max: f64,
}

impl ErrorStats {
    /// The statistics of a series; all zero for an empty one.
    #[must_use]
    pub fn of(samples: &[f64]) -> Self {
        let Some(&final_value) = samples.last() else {
            return Self::default();
        };
        let mean_square =
            samples.iter().map(|value| value * value).sum::<f64>() / samples.len() as f64;
        Self {
            final_value,
            rms: mean_square.sqrt(),
            max: samples.iter().copied().fold(0.0, f64::max),
        }
    }
}

/// What a run did, for people and for scripts. `wall_seconds` and `real_time_factor` are
/// the only fields that differ between two runs with the same flags and seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// The world's name (a built-in name, or the YAML file's path).
    pub world: String,
    pub seed: u64,
    /// The start pose in the map frame: [x_m, y_m, theta_rad].
    pub start: [f64; 3],
    pub sim_seconds: f64,
    pub wall_seconds: f64,
    /// Simulated seconds per wall second.
    pub real_time_factor: f64,
    /// The true path length.
    pub distance_m: f64,
    /// Bumper contact events (a contact begins).
    pub contacts: u64,
    /// The robot's own pose estimate against the truth, sampled every simulated second.
    pub pose_error_m: ErrorStats,
    pub heading_error_rad: ErrorStats,
}

impl Summary {
    /// The same summary with the wall-clock fields zeroed, for comparing two runs.
    #[must_use]
    pub fn without_wall_time(&self) -> Self {
        Self {
            wall_seconds: 0.0,
            real_time_factor: 0.0,
            ..self.clone()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn error_stats_of_a_series() {
        let stats = ErrorStats::of(&[3.0, 4.0, 0.0]);
        assert_eq!(stats.final_value, 0.0);
        assert_eq!(stats.max, 4.0);
        assert!((stats.rms - (25.0_f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!(ErrorStats::of(&[]), ErrorStats::default());
    }

    #[test]
    fn final_is_spelled_final_in_json() {
        let json = serde_json::to_value(ErrorStats::of(&[1.0])).unwrap();
        assert_eq!(json["final"], 1.0);
    }
}
