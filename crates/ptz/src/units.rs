//! Angles and zoom: the VC-C4's counts against mage's radians and zoom ratios.
//!
//! The camera counts pan and tilt in steps of 0.1125° around a 0x8000 offset, with pan
//! **positive to the right** (clockwise seen from above). mage's pan is counter-clockwise
//! positive (REP-103), so the sign of pan flips here and nowhere else: everything on the
//! wire side of this module speaks camera counts, everything above it speaks REP-103.

/// Degrees per pan or tilt count; the camera reports this ratio itself (`00 5B`).
pub const DEGREES_PER_COUNT: f64 = 0.1125;

/// The position code of the home position (pan 0, tilt 0).
pub const HOME_CODE: u16 = 0x8000;

/// The wire position code of a signed count: 0x8000 + counts. Every `i16` has exactly
/// one code, so this cannot fail.
#[must_use]
pub const fn position_code(counts: i16) -> u16 {
    // Two's complement with the top bit flipped is exactly 0x8000 + counts.
    counts.cast_unsigned() ^ HOME_CODE
}

/// The signed count of a wire position code (inverse of [`position_code`]).
#[must_use]
pub const fn counts_of_code(code: u16) -> i16 {
    (code ^ HOME_CODE).cast_signed()
}

/// Counts for an angle in the camera's own convention, rounded to the nearest count as
/// the programmer's manual's examples do (drivers that floor put +30° at 266, not 267).
/// Out-of-range angles saturate; NaN gives 0.
#[must_use]
pub fn counts_from_degrees(degrees: f64) -> i16 {
    // `as` saturates and maps NaN to 0, which is the behaviour documented above.
    (degrees / DEGREES_PER_COUNT).round() as i16
}

/// The camera-convention angle of a count.
#[must_use]
pub fn degrees_from_counts(counts: i16) -> f64 {
    f64::from(counts) * DEGREES_PER_COUNT
}

/// Camera pan counts (right positive) for a REP-103 pan (counter-clockwise positive).
#[must_use]
pub fn pan_counts_from_rep103(pan_rad: f64) -> i16 {
    counts_from_degrees(-pan_rad.to_degrees())
}

/// REP-103 pan (counter-clockwise positive) of camera pan counts (right positive).
#[must_use]
pub fn rep103_pan_rad_from_counts(counts: i16) -> f64 {
    -degrees_from_counts(counts).to_radians()
}

/// Camera tilt counts for a tilt in radians; both conventions are up-positive.
#[must_use]
pub fn tilt_counts_from_rad(tilt_rad: f64) -> i16 {
    counts_from_degrees(tilt_rad.to_degrees())
}

/// Tilt in radians (up positive) of camera tilt counts.
#[must_use]
pub fn tilt_rad_from_counts(counts: i16) -> f64 {
    degrees_from_counts(counts).to_radians()
}

/// How the head is mounted, for the one place where its signs meet REP-103.
///
/// A normal VC-C4 hung upside down turns the other way for the same counts, seen from
/// above, and tilts down for "up" counts: both signs flip, as ARIA's `inverted` flag does.
/// Its pedestal keeps its own ranges in its own counts (tilt −30° … +90° of the camera's
/// up, which is −90° … +30° of the robot's). An inverse-model pedestal (vcc4.md §7 item
/// 10: it answers `00 9A 30` with 1) is another thing: it reports in the world's senses
/// with ranges of its own ([`CountRange::PAN_INVERSE_MOUNT`],
/// [`CountRange::TILT_INVERSE_MOUNT`]), so it needs no flip.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct Mount {
    pub inverted: bool,
}

impl Mount {
    fn sign(self) -> f64 {
        if self.inverted { -1.0 } else { 1.0 }
    }

    /// Camera pan counts for a REP-103 pan.
    #[must_use]
    pub fn pan_counts(self, pan_rad: f64) -> i16 {
        pan_counts_from_rep103(self.sign() * pan_rad)
    }

    /// REP-103 pan of camera pan counts.
    #[must_use]
    pub fn pan_rad(self, counts: i16) -> f64 {
        self.sign() * rep103_pan_rad_from_counts(counts)
    }

    /// Camera tilt counts for a tilt (up positive, as the robot sees it).
    #[must_use]
    pub fn tilt_counts(self, tilt_rad: f64) -> i16 {
        tilt_counts_from_rad(self.sign() * tilt_rad)
    }

    /// Tilt (up positive, as the robot sees it) of camera tilt counts.
    #[must_use]
    pub fn tilt_rad(self, counts: i16) -> f64 {
        self.sign() * tilt_rad_from_counts(counts)
    }

    /// The pedestal's pan range in its own counts (the same, hung either way up).
    #[must_use]
    pub const fn pan_hardware(self) -> CountRange {
        CountRange::PAN_HARDWARE
    }

    /// The pedestal's tilt range in its own counts (the same, hung either way up).
    #[must_use]
    pub const fn tilt_hardware(self) -> CountRange {
        CountRange::TILT_HARDWARE
    }
}

/// An inclusive range of pan or tilt counts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct CountRange {
    pub min_counts: i16,
    pub max_counts: i16,
}

impl CountRange {
    /// Pan of a normal (not ceiling) mount: ±100°.
    pub const PAN_HARDWARE: Self = Self {
        min_counts: -889,
        max_counts: 889,
    };
    /// Tilt of a normal mount: −30° … +90°.
    pub const TILT_HARDWARE: Self = Self {
        min_counts: -267,
        max_counts: 800,
    };
    /// The tilt range the camera allows until it is widened with `00 64 31`: ±30°.
    pub const TILT_POWER_ON: Self = Self {
        min_counts: -267,
        max_counts: 267,
    };
    /// Pan of an inverse (ceiling) mount: ±170° (PM §11.19–11.20; 85E7h, not the
    /// misprinted 85F7h).
    pub const PAN_INVERSE_MOUNT: Self = Self {
        min_counts: -1511,
        max_counts: 1511,
    };
    /// Tilt of an inverse mount: −90° … +10° (PM §11.21–11.22: 7CE0h … 8059h).
    pub const TILT_INVERSE_MOUNT: Self = Self {
        min_counts: -800,
        max_counts: 89,
    };

    /// The pan range of the head's hardware for a normal or an inverse mount.
    #[must_use]
    pub const fn pan_hardware(inverted: bool) -> Self {
        if inverted {
            Self::PAN_INVERSE_MOUNT
        } else {
            Self::PAN_HARDWARE
        }
    }

    /// The tilt range of the head's hardware for a normal or an inverse mount.
    #[must_use]
    pub const fn tilt_hardware(inverted: bool) -> Self {
        if inverted {
            Self::TILT_INVERSE_MOUNT
        } else {
            Self::TILT_HARDWARE
        }
    }

    /// The counts in both ranges; an empty intersection collapses to `self`'s nearest end.
    #[must_use]
    pub fn intersect(&self, other: &Self) -> Self {
        let min_counts = self.min_counts.max(other.min_counts);
        let max_counts = self.max_counts.min(other.max_counts).max(min_counts);
        Self {
            min_counts,
            max_counts,
        }
    }

    #[must_use]
    pub fn clamp(&self, counts: i16) -> i16 {
        counts.clamp(self.min_counts, self.max_counts.max(self.min_counts))
    }

    #[must_use]
    pub fn contains(&self, counts: i16) -> bool {
        (self.min_counts..=self.max_counts).contains(&counts)
    }
}

/// How zoom counts map to focal length between the two ends of the lens.
///
/// No Canon source gives the real curve, so it is a choice, not a fact.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ZoomCurve {
    /// The zoom ratio grows geometrically with counts: equal count steps multiply the
    /// focal length by the same factor. Closer to how zoom lenses are usually encoded.
    #[default]
    Geometric,
    /// The field of view shrinks linearly with counts (Player's p2os model).
    LinearFieldOfView,
}

/// The lens model: zoom counts ↔ zoom ratio ↔ field of view.
///
/// The zoom ratio is a focal-length ratio, `tan(wide/2) / tan(fov/2)`, so ratio 1 is the
/// wide end. The default is 45° wide (ARIA's figure) and 16× optical, the camera's own
/// answer to the zoom ratio request (`00 AB` → `10`, PM §12.50), so about 2.9° at the
/// tele end; ARIA's 1.97° would be a 24× lens.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ZoomModel {
    /// The unit's tele end in counts (the driver replaces it with the camera's own
    /// answer to `00 B4 33` when it gets one).
    pub max_counts: u16,
    pub wide_horizontal_fov_rad: f64,
    /// Focal length at the tele end over the wide end; the tele field of view follows.
    pub max_ratio: f64,
    /// Image height over width, for the vertical field of view (4:3 analog video).
    pub aspect_height_over_width: f64,
    pub curve: ZoomCurve,
}

impl Default for ZoomModel {
    fn default() -> Self {
        Self {
            max_counts: 1960,
            wide_horizontal_fov_rad: 45.0_f64.to_radians(),
            max_ratio: 16.0,
            aspect_height_over_width: 0.75,
            curve: ZoomCurve::Geometric,
        }
    }
}

impl ZoomModel {
    /// The ratio at the tele end (never below 1: a lens cannot zoom out past its wide end).
    #[must_use]
    pub fn max_ratio(&self) -> f64 {
        if self.max_ratio.is_finite() {
            self.max_ratio.max(1.0)
        } else {
            1.0
        }
    }

    /// The horizontal field of view at the tele end.
    #[must_use]
    pub fn tele_horizontal_fov_rad(&self) -> f64 {
        2.0 * (half_tan(self.wide_horizontal_fov_rad) / self.max_ratio()).atan()
    }

    /// Zoom position as a fraction of the lens travel, 0 (wide) … 1 (tele).
    fn travel(&self, counts: u16) -> f64 {
        if self.max_counts == 0 {
            return 0.0;
        }
        (f64::from(counts) / f64::from(self.max_counts)).clamp(0.0, 1.0)
    }

    /// Horizontal field of view at a zoom position.
    #[must_use]
    pub fn horizontal_fov_rad(&self, counts: u16) -> f64 {
        let travel = self.travel(counts);
        match self.curve {
            ZoomCurve::Geometric => {
                2.0 * (half_tan(self.wide_horizontal_fov_rad) / self.max_ratio().powf(travel))
                    .atan()
            }
            ZoomCurve::LinearFieldOfView => {
                self.wide_horizontal_fov_rad
                    + (self.tele_horizontal_fov_rad() - self.wide_horizontal_fov_rad) * travel
            }
        }
    }

    /// Vertical field of view at a zoom position (same focal length, shorter sensor side).
    #[must_use]
    pub fn vertical_fov_rad(&self, counts: u16) -> f64 {
        2.0 * (half_tan(self.horizontal_fov_rad(counts)) * self.aspect_height_over_width).atan()
    }

    /// The zoom ratio (1 = wide end) at a zoom position.
    #[must_use]
    pub fn ratio_at(&self, counts: u16) -> f64 {
        half_tan(self.wide_horizontal_fov_rad) / half_tan(self.horizontal_fov_rad(counts))
    }

    /// The zoom position nearest to a ratio, clamped to the lens; NaN gives the wide end.
    #[must_use]
    pub fn counts_for_ratio(&self, ratio: f64) -> u16 {
        let max_ratio = self.max_ratio();
        if ratio.is_nan() || ratio <= 1.0 || max_ratio <= 1.0 {
            return 0;
        }
        let ratio = ratio.min(max_ratio);
        let travel = match self.curve {
            ZoomCurve::Geometric => ratio.ln() / max_ratio.ln(),
            ZoomCurve::LinearFieldOfView => {
                let fov = 2.0 * (half_tan(self.wide_horizontal_fov_rad) / ratio).atan();
                (self.wide_horizontal_fov_rad - fov)
                    / (self.wide_horizontal_fov_rad - self.tele_horizontal_fov_rad())
            }
        };
        (travel.clamp(0.0, 1.0) * f64::from(self.max_counts)).round() as u16
    }
}

fn half_tan(fov_rad: f64) -> f64 {
    (fov_rad / 2.0).tan()
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn manual_examples_round_to_nearest() {
        // PM §11.25: −30° → 7EF5h, +90° → 8320h; spec §5.1: +30° → 810Bh, −20° → 7F4Eh.
        assert_eq!(position_code(counts_from_degrees(-30.0)), 0x7EF5);
        assert_eq!(position_code(counts_from_degrees(90.0)), 0x8320);
        assert_eq!(position_code(counts_from_degrees(30.0)), 0x810B);
        assert_eq!(position_code(counts_from_degrees(-20.0)), 0x7F4E);
        assert_eq!(position_code(counts_from_degrees(100.0)), 0x8379);
        assert_eq!(position_code(counts_from_degrees(-100.0)), 0x7C87);
    }

    #[test]
    fn spec_position_reply_decodes_to_minus_45_and_10_125_degrees() {
        assert_eq!(counts_of_code(0x7E70), -400);
        assert!((degrees_from_counts(counts_of_code(0x7E70)) + 45.0).abs() < 1e-9);
        assert!((degrees_from_counts(counts_of_code(0x805A)) - 10.125).abs() < 1e-9);
    }

    #[test]
    fn pan_sign_flips_at_the_boundary() {
        // 45° to the camera's left is +45° counter-clockwise in REP-103.
        let pan_rad = rep103_pan_rad_from_counts(-400);
        assert!((pan_rad - 45.0_f64.to_radians()).abs() < 1e-12);
        assert_eq!(pan_counts_from_rep103(pan_rad), -400);
        assert_eq!(pan_counts_from_rep103(-30.0_f64.to_radians()), 267);
        assert_eq!(tilt_counts_from_rad(10.125_f64.to_radians()), 90);
    }

    #[test]
    fn nonsense_angles_saturate_instead_of_panicking() {
        assert_eq!(counts_from_degrees(f64::NAN), 0);
        assert_eq!(counts_from_degrees(1e12), i16::MAX);
        assert_eq!(counts_from_degrees(f64::NEG_INFINITY), i16::MIN);
    }

    #[test]
    fn default_zoom_model_is_45_degrees_wide_and_16x() {
        let model = ZoomModel::default();
        assert_eq!(model.max_ratio(), 16.0);
        assert!((model.horizontal_fov_rad(0).to_degrees() - 45.0).abs() < 1e-9);
        // tan(22.5°)/16 → 2.97° at the tele end.
        let tele_deg = model.horizontal_fov_rad(model.max_counts).to_degrees();
        assert!((tele_deg - 2.9658).abs() < 1e-3, "{tele_deg}");
        assert!((tele_deg - model.tele_horizontal_fov_rad().to_degrees()).abs() < 1e-9);
        assert!((model.ratio_at(model.max_counts) - 16.0).abs() < 1e-9);
        assert!((model.ratio_at(0) - 1.0).abs() < 1e-12);
        assert!(model.vertical_fov_rad(0) < model.horizontal_fov_rad(0));
        assert_eq!(model.counts_for_ratio(1.0), 0);
        assert_eq!(model.counts_for_ratio(1e9), model.max_counts);
        assert_eq!(model.counts_for_ratio(f64::NAN), 0);
        assert_eq!(model.counts_for_ratio(f64::INFINITY), model.max_counts);
    }

    #[test]
    fn a_nonsense_max_ratio_is_a_fixed_lens_not_a_panic() {
        for max_ratio in [0.5, f64::NAN, f64::NEG_INFINITY] {
            let model = ZoomModel {
                max_ratio,
                ..ZoomModel::default()
            };
            assert_eq!(model.max_ratio(), 1.0);
            assert_eq!(model.counts_for_ratio(4.0), 0);
            assert!((model.ratio_at(1000) - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn an_inverted_mount_flips_both_signs_and_keeps_the_pedestal_ranges() {
        let inverted = Mount { inverted: true };
        let normal = Mount::default();
        // 45° counter-clockwise: left on a normal head, right (positive counts) upside down.
        assert_eq!(normal.pan_counts(45.0_f64.to_radians()), -400);
        assert_eq!(inverted.pan_counts(45.0_f64.to_radians()), 400);
        assert_eq!(inverted.tilt_counts(20.0_f64.to_radians()), -178);
        assert!((inverted.pan_rad(400) - 45.0_f64.to_radians()).abs() < 1e-12);
        assert!((inverted.tilt_rad(-178) - 178.0 * DEGREES_PER_COUNT.to_radians()).abs() < 1e-12);
        // Hung upside down, the head looks down to −90° and up to +30° of the robot's.
        assert_eq!(inverted.tilt_hardware(), CountRange::TILT_HARDWARE);
        let lowest = inverted
            .tilt_rad(inverted.tilt_hardware().max_counts)
            .to_degrees();
        assert!((lowest + 90.0).abs() < 0.1, "{lowest}");
        assert_eq!(inverted.pan_hardware(), normal.pan_hardware());
        // The inverse-mount limits are the PM's codes.
        assert_eq!(
            position_code(CountRange::PAN_INVERSE_MOUNT.min_counts),
            0x7A19
        );
        assert_eq!(
            position_code(CountRange::PAN_INVERSE_MOUNT.max_counts),
            0x85E7
        );
        assert_eq!(
            position_code(CountRange::TILT_INVERSE_MOUNT.min_counts),
            0x7CE0
        );
        assert_eq!(
            position_code(CountRange::TILT_INVERSE_MOUNT.max_counts),
            0x8059
        );
    }

    #[test]
    fn count_range_clamps() {
        assert_eq!(CountRange::TILT_HARDWARE.clamp(900), 800);
        assert_eq!(CountRange::TILT_HARDWARE.clamp(-900), -267);
        assert!(CountRange::TILT_POWER_ON.contains(267));
        assert!(!CountRange::TILT_POWER_ON.contains(268));
        assert_eq!(
            CountRange::TILT_INVERSE_MOUNT.intersect(&CountRange::TILT_POWER_ON),
            CountRange {
                min_counts: -267,
                max_counts: 89
            }
        );
    }

    proptest! {
        #[test]
        fn position_codes_round_trip(counts in any::<i16>()) {
            prop_assert_eq!(counts_of_code(position_code(counts)), counts);
            prop_assert_eq!(
                u32::from(position_code(counts)),
                (0x8000_i32 + i32::from(counts)) as u32
            );
        }

        #[test]
        fn angles_round_trip_within_half_a_count(degrees in -170.0_f64..170.0) {
            let back = degrees_from_counts(counts_from_degrees(degrees));
            prop_assert!((back - degrees).abs() <= DEGREES_PER_COUNT / 2.0 + 1e-9);
        }

        #[test]
        fn counts_round_trip_through_rep103(counts in -1511_i16..=1511) {
            prop_assert_eq!(pan_counts_from_rep103(rep103_pan_rad_from_counts(counts)), counts);
            prop_assert_eq!(tilt_counts_from_rad(tilt_rad_from_counts(counts)), counts);
        }

        #[test]
        fn zoom_counts_round_trip_through_ratio(
            counts in 0_u16..=1960,
            linear in any::<bool>(),
        ) {
            let model = ZoomModel {
                curve: if linear { ZoomCurve::LinearFieldOfView } else { ZoomCurve::Geometric },
                ..ZoomModel::default()
            };
            let ratio = model.ratio_at(counts);
            prop_assert!((1.0 - 1e-9..=model.max_ratio() + 1e-9).contains(&ratio));
            prop_assert_eq!(model.counts_for_ratio(ratio), counts);
        }

        #[test]
        fn zoom_narrows_monotonically(a in 0_u16..=1960, b in 0_u16..=1960) {
            let model = ZoomModel::default();
            let (low, high) = (a.min(b), a.max(b));
            prop_assert!(model.horizontal_fov_rad(low) >= model.horizontal_fov_rad(high));
        }
    }
}
