//! Combining the motor biases of schemas that run at different periods into the one bias
//! the reactive layer obeys.
//!
//! The paper's schemas do not all run at every instant: wander runs once a second,
//! boredom every two. Its method was temporal interleaving, the last bias written wins
//! (5.2.2 calls it "primitive"); it proposes instead to "decay schema outputs over time,
//! as their relevance to the current situation decreases". Both are here:
//!
//! ```text
//!  weight
//!    1 ┤━━━━━━━━━━━━━━━━━━┓            Decay: a bias counts whole while its schema is
//!      │                  ┃╲           on time (age ≤ period), then fades linearly, and
//!      │                  ┃  ╲         is gone one more period past due (age ≥ 2·period):
//!      │                  ┃    ╲       a schema that stops running stops steering.
//!    0 ┼──────────────────┸──────━━━━━━▶ age
//!      0               period   2·period
//! ```

use mage_robot::{MotorBias, Stamp};
use std::time::Duration;

/// How the biases of the schemas that are on are combined.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Combination {
    /// Sum of weight · bias, the weight falling with the bias's age (see the module
    /// documentation).
    #[default]
    Decay,
    /// The paper's temporal interleaving: the most recently posted bias alone, whole,
    /// however old.
    Interleave,
}

/// One schema's latest bias, with what the combination needs to know of it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PostedBias {
    pub bias: MotorBias,
    /// The period of the schema that posted it.
    pub period_ms: u64,
    /// Grows with every post, so that of two biases posted at the same instant the later
    /// one is known.
    pub sequence: u64,
}

/// The weight of a bias of age `age` from a schema of period `period_ms`: 1 up to one
/// period, falling linearly to 0 at two periods.
#[must_use]
pub fn decay_weight(age: Duration, period_ms: u64) -> f64 {
    let period = Duration::from_millis(period_ms);
    if age <= period {
        1.0
    } else if age >= 2 * period {
        0.0
    } else {
        2.0 - age.as_secs_f64() / period.as_secs_f64()
    }
}

/// The combined bias at `now`, stamped `now`. With nothing posted it is the zero bias:
/// the middle layer asks for nothing, and the reactive layer only keeps the robot safe.
#[must_use]
pub fn combine(
    posted: impl IntoIterator<Item = PostedBias>,
    combination: Combination,
    now: Stamp,
) -> MotorBias {
    let mut combined = MotorBias {
        translate_m_per_s: 0.0,
        rotate_rad_per_s: 0.0,
        produced_at: now,
    };
    match combination {
        Combination::Decay => {
            for entry in posted {
                let weight =
                    decay_weight(now.saturating_sub(entry.bias.produced_at), entry.period_ms);
                combined.translate_m_per_s += weight * entry.bias.translate_m_per_s;
                combined.rotate_rad_per_s += weight * entry.bias.rotate_rad_per_s;
            }
        }
        Combination::Interleave => {
            let latest = posted
                .into_iter()
                .max_by_key(|entry| (entry.bias.produced_at, entry.sequence));
            if let Some(latest) = latest {
                combined.translate_m_per_s = latest.bias.translate_m_per_s;
                combined.rotate_rad_per_s = latest.bias.rotate_rad_per_s;
            }
        }
    }
    combined
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn posted(
        translate: f64,
        rotate: f64,
        at_ms: u64,
        period_ms: u64,
        sequence: u64,
    ) -> PostedBias {
        PostedBias {
            bias: MotorBias {
                translate_m_per_s: translate,
                rotate_rad_per_s: rotate,
                produced_at: Duration::from_millis(at_ms),
            },
            period_ms,
            sequence,
        }
    }

    fn ms(millis: u64) -> Duration {
        Duration::from_millis(millis)
    }

    #[test]
    fn a_fresh_bias_passes_whole() {
        for age_ms in [0, 500, 1000] {
            let combined = combine(
                [posted(0.25, 0.5, 10_000, 1000, 0)],
                Combination::Decay,
                ms(10_000 + age_ms),
            );
            assert_eq!(combined.translate_m_per_s, 0.25, "age {age_ms}");
            assert_eq!(combined.rotate_rad_per_s, 0.5, "age {age_ms}");
            assert_eq!(combined.produced_at, ms(10_000 + age_ms));
        }
    }

    #[test]
    fn a_stale_bias_fades_to_zero() {
        let at = |age_ms| {
            combine(
                [posted(0.4, -1.0, 0, 1000, 0)],
                Combination::Decay,
                ms(age_ms),
            )
        };
        assert!((at(1250).translate_m_per_s - 0.3).abs() < 1e-12);
        assert!((at(1500).translate_m_per_s - 0.2).abs() < 1e-12);
        assert!((at(1500).rotate_rad_per_s + 0.5).abs() < 1e-12);
        assert!((at(1750).translate_m_per_s - 0.1).abs() < 1e-12);
        assert_eq!(at(2000).translate_m_per_s, 0.0);
        assert_eq!(at(60_000).rotate_rad_per_s, 0.0);
    }

    #[test]
    fn decay_sums_the_weighted_biases() {
        let combined = combine(
            [
                posted(0.25, 0.0, 1000, 1000, 0),
                posted(0.0, 1.0, 0, 2000, 1),
                posted(0.5, 0.5, 0, 500, 2),
            ],
            Combination::Decay,
            ms(1800),
        );
        // Wander (fresh) whole, boredom (age 1.8 s of period 2 s) whole, the third (age
        // 1.8 s of period 0.5 s) gone.
        assert!((combined.translate_m_per_s - 0.25).abs() < 1e-12);
        assert!((combined.rotate_rad_per_s - 1.0).abs() < 1e-12);
    }

    #[test]
    fn interleave_takes_the_latest_bias_whole() {
        let combined = combine(
            [
                posted(0.25, 0.0, 1000, 1000, 5),
                posted(0.0, 1.0, 3000, 2000, 2),
                posted(0.1, 0.1, 3000, 500, 3),
            ],
            Combination::Interleave,
            ms(100_000),
        );
        // Two posted at 3 s; the one posted later (sequence 3) wins, whole despite its age.
        assert_eq!(
            (combined.translate_m_per_s, combined.rotate_rad_per_s),
            (0.1, 0.1)
        );
        assert_eq!(combined.produced_at, ms(100_000));
    }

    #[test]
    fn nothing_posted_is_the_zero_bias() {
        for combination in [Combination::Decay, Combination::Interleave] {
            let combined = combine([], combination, ms(7));
            assert_eq!(
                (combined.translate_m_per_s, combined.rotate_rad_per_s),
                (0.0, 0.0)
            );
            assert_eq!(combined.produced_at, ms(7));
        }
    }

    proptest! {
        #[test]
        fn the_weight_never_grows_with_age(period_ms in 1u64..10_000, a in 0u64..30_000, b in 0u64..30_000) {
            let (young, old) = (a.min(b), a.max(b));
            let young_weight = decay_weight(ms(young), period_ms);
            let old_weight = decay_weight(ms(old), period_ms);
            prop_assert!((0.0..=1.0).contains(&young_weight));
            prop_assert!(old_weight <= young_weight);
        }
    }
}
