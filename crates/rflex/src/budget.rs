//! What the streams a profile asks for cost on its serial line, and how the driver fits
//! them into a slow one.
//!
//! A line of `baud` carries `baud / 10` bytes a second (8N1). At 115200 baud every stream
//! of every built-in profile fits many times over; at 9600 (the plain Magellan) the sonar
//! ring alone takes two thirds of the line, and with odometry and DIO reports at the
//! drivers' 10 Hz the controller is asked for 1.7 times what the line carries: it can
//! only drop reports, and the driver would see streams late for no visible reason.
//!
//! So the driver negotiates before it asks: the two streams whose period the host sets
//! (odometry and DIO reports) are slowed, by one factor, until the whole fits in
//! [`USABLE_SHARE`] of the line, but no slower than [`SLOWEST_PERIOD`]. If that is not
//! enough the sonar ring is slowed next, by lengthening the pause between pings: the
//! sonar is the reactive layer's safety sensor, so it gives up the least, and last. The
//! IR, the status requests and the joystick polls (`RflexBase::with_joystick`) keep
//! their pace: each of the driver's requests is answered by one reply, whose bytes the
//! budget counts (the requests themselves go the other way, on a line that carries
//! little else but the velocity pairs). If nothing fits (a line too slow for the
//! sonar alone) the driver still runs and says so: the link's health carries the demand
//! beside the capacity. Every value chosen is free of 0x1B bytes (§7: the host's frames
//! are not stuffed).

use crate::message::escape_free_above;
use crate::profile::{BumperStyle, RflexProfile};
use std::time::Duration;

/// The share of the line the streams may take: the rest is for bursts (a status reply,
/// a report stuffed with `1B 00` pairs) and for the jitter of the controller's own
/// scheduling.
pub const USABLE_SHARE: f64 = 0.8;

/// The slowest odometry and DIO periods negotiation will choose. Slower odometry makes
/// the reactive layer's unfollowed-motion check and the map's poses too coarse to be
/// worth the line.
pub const SLOWEST_PERIOD: Duration = Duration::from_millis(500);

/// Frame overhead: `1B 02`, port, id, opcode, length, checksum, `1B 03` (rflex.md §2.1).
const FRAME_OVERHEAD_BYTES: f64 = 9.0;
/// MOT_SYSTEM_REPORT: a 34-byte frame per axis (§6.6).
const MOTOR_REPORT_BYTES: f64 = 34.0;
/// A sonar report of one record (§6.5: 8 bytes of header, 3 per record); the controller
/// may pack several, which only helps.
const SONAR_REPORT_BYTES: f64 = FRAME_OVERHEAD_BYTES + 8.0 + 3.0;
/// A DIO report (§6.7's bumper event): 16 bytes a board.
const DIO_REPORT_BYTES: f64 = 16.0;
/// The SYS_STATUS reply (§6.7): 18 bytes.
const STATUS_REPLY_BYTES: f64 = 18.0;
/// The JSTK_GET_STATE reply (§3.3): 13 bytes of payload, 22 a frame. Its request,
/// `1B 02 03 00 00 00 03 1B 03` (§6.4), is 9 bytes host to controller.
pub const JOYSTICK_REPLY_BYTES: f64 = FRAME_OVERHEAD_BYTES + 13.0;
/// [design] No source gives the IR report's rate (§8); the emulator's ring reads at
/// about 10 Hz, and a real ring is assumed to be no faster.
const IR_REPORTS_PER_S: f64 = 10.0;

/// Bytes a second each stream of a profile takes, and what the line carries.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LineBudget {
    pub capacity_bytes_per_s: f64,
    pub odometry_bytes_per_s: f64,
    pub sonar_bytes_per_s: f64,
    pub ir_bytes_per_s: f64,
    pub dio_bytes_per_s: f64,
    pub status_bytes_per_s: f64,
    /// The replies to the joystick polls; 0 when the stick is not polled.
    pub joystick_bytes_per_s: f64,
}

impl LineBudget {
    /// The budget of `profile` as it stands, with the joystick polled every
    /// `joystick_period` (`None`: not polled).
    #[must_use]
    pub fn with_joystick(profile: &RflexProfile, joystick_period: Option<Duration>) -> Self {
        let joystick_bytes_per_s = match joystick_period {
            Some(period) if !period.is_zero() => JOYSTICK_REPLY_BYTES / period.as_secs_f64(),
            _ => 0.0,
        };
        Self {
            joystick_bytes_per_s,
            ..Self::of(profile)
        }
    }

    /// The budget of `profile` as it stands, with no joystick polled.
    #[must_use]
    pub fn of(profile: &RflexProfile) -> Self {
        let per_s = |period_us: u32| {
            if period_us == 0 {
                0.0
            } else {
                1e6 / f64::from(period_us)
            }
        };
        let transducers = f64::from(profile.sonar.transducer_count());
        let ring_s = profile.sonar.ring_period().as_secs_f64();
        let sonar_bytes_per_s = if profile.sonar.enabled && ring_s > 0.0 {
            transducers * SONAR_REPORT_BYTES / ring_s
        } else {
            0.0
        };
        let ir_banks = profile.ir.banks.len() as f64;
        let ir_payload = 1.0 + 13.0 * ir_banks;
        // A payload of 0x1B bytes gets its length byte stuffed (§6.7's ghost byte).
        let ir_frame = FRAME_OVERHEAD_BYTES + ir_payload + f64::from(u8::from(ir_payload == 27.0));
        let ir_bytes_per_s = if profile.ir_in_use() {
            ir_frame * IR_REPORTS_PER_S
        } else {
            0.0
        };
        let boards = match profile.bumpers.style {
            BumperStyle::Bit => profile.bumpers.count.div_ceil(8),
            BumperStyle::Addr => profile.bumpers.count,
        } as f64;
        Self {
            capacity_bytes_per_s: f64::from(profile.link.baud) / 10.0,
            odometry_bytes_per_s: 2.0
                * MOTOR_REPORT_BYTES
                * per_s(profile.odometry.report_period_us),
            sonar_bytes_per_s,
            ir_bytes_per_s,
            dio_bytes_per_s: boards * DIO_REPORT_BYTES * per_s(profile.dio.report_period_us),
            status_bytes_per_s: STATUS_REPLY_BYTES
                / (profile.battery.status_period_ms.max(1) as f64 / 1e3),
            joystick_bytes_per_s: 0.0,
        }
    }

    /// Every stream together.
    #[must_use]
    pub fn demand_bytes_per_s(&self) -> f64 {
        self.odometry_bytes_per_s
            + self.sonar_bytes_per_s
            + self.ir_bytes_per_s
            + self.dio_bytes_per_s
            + self.status_bytes_per_s
            + self.joystick_bytes_per_s
    }

    /// True if the streams fit the usable share of the line.
    #[must_use]
    pub fn fits(&self) -> bool {
        self.demand_bytes_per_s() <= USABLE_SHARE * self.capacity_bytes_per_s
    }
}

/// What negotiation did to a profile.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Negotiated {
    /// Before and after.
    pub asked: LineBudget,
    pub chosen: LineBudget,
    pub odometry_period: Duration,
    pub dio_period: Duration,
    /// The sonar's pause between pings, µs (the profile's unless the ring was slowed).
    pub sonar_ping_delay_us: u32,
}

impl Negotiated {
    /// True if even the slowed streams overload the line.
    #[must_use]
    pub fn still_overloaded(&self) -> bool {
        !self.chosen.fits()
    }
}

/// Slows the odometry and DIO periods of `profile` so its streams fit the line; `None`
/// when they already fit (the profile is left as it is). No joystick is polled.
pub fn negotiate(profile: &mut RflexProfile) -> Option<Negotiated> {
    negotiate_with_joystick(profile, None)
}

/// [`negotiate`], with the joystick polled every `joystick_period` (`None`: not
/// polled): its replies keep their pace, and the streams make room for them.
pub fn negotiate_with_joystick(
    profile: &mut RflexProfile,
    joystick_period: Option<Duration>,
) -> Option<Negotiated> {
    let budget = |profile: &RflexProfile| LineBudget::with_joystick(profile, joystick_period);
    let asked = budget(profile);
    if asked.fits() {
        return None;
    }
    let fixed = asked.sonar_bytes_per_s
        + asked.ir_bytes_per_s
        + asked.status_bytes_per_s
        + asked.joystick_bytes_per_s;
    let adjustable = asked.odometry_bytes_per_s + asked.dio_bytes_per_s;
    let room = USABLE_SHARE * asked.capacity_bytes_per_s - fixed;
    // The factor by which both periods grow; with no room at all, as far as allowed.
    let factor = if room > 0.0 && adjustable > 0.0 {
        adjustable / room
    } else {
        f64::INFINITY
    };
    let slowest_us = u32::try_from(SLOWEST_PERIOD.as_micros()).unwrap_or(u32::MAX);
    let stretch = |period_us: u32| -> u32 {
        if period_us == 0 {
            return 0;
        }
        let wanted = (f64::from(period_us) * factor).ceil();
        // Whole milliseconds, for a log a user can read.
        let wanted_ms = (wanted / 1e3).ceil() * 1e3;
        let chosen = if wanted_ms.is_finite() && wanted_ms < f64::from(slowest_us) {
            (wanted_ms as u32).max(period_us)
        } else {
            slowest_us.max(period_us)
        };
        escape_free_above(chosen)
    };
    profile.odometry.report_period_us = stretch(profile.odometry.report_period_us);
    profile.dio.report_period_us = stretch(profile.dio.report_period_us);
    let slowed = budget(profile);
    if !slowed.fits() && profile.sonar.enabled {
        let others = slowed.demand_bytes_per_s() - slowed.sonar_bytes_per_s;
        let room = USABLE_SHARE * slowed.capacity_bytes_per_s - others;
        let transducers = f64::from(profile.sonar.transducer_count());
        if room > 0.0 && transducers > 0.0 {
            let ring_us = transducers * SONAR_REPORT_BYTES * 1e6 / room;
            let ping_us = (ring_us - f64::from(profile.sonar.set_delay_us)) / transducers
                - f64::from(profile.sonar.echo_delay_us);
            let ping_us = ping_us.ceil().clamp(0.0, f64::from(u32::MAX / 64));
            profile.sonar.ping_delay_us =
                escape_free_above((ping_us as u32).max(profile.sonar.ping_delay_us));
        }
    }
    Some(Negotiated {
        asked,
        chosen: budget(profile),
        odometry_period: Duration::from_micros(u64::from(profile.odometry.report_period_us)),
        dio_period: Duration::from_micros(u64::from(profile.dio.report_period_us)),
        sonar_ping_delay_us: profile.sonar.ping_delay_us,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fast_built_in_robots_fit_their_lines_as_they_are() {
        for name in ["magellan-pro", "b21r"] {
            let mut profile = RflexProfile::load(name).unwrap();
            let before = profile.clone();
            assert!(LineBudget::of(&profile).fits(), "{name}");
            assert_eq!(negotiate(&mut profile), None);
            assert_eq!(profile, before);
        }
    }

    #[test]
    fn a_9600_baud_magellan_is_slowed_to_fit_its_line() {
        let mut profile = RflexProfile::load("magellan").unwrap();
        let asked = LineBudget::of(&profile);
        assert_eq!(asked.capacity_bytes_per_s, 960.0);
        assert!(
            asked.demand_bytes_per_s() > asked.capacity_bytes_per_s,
            "{asked:?}"
        );
        let negotiated = negotiate(&mut profile).expect("it must be slowed");
        assert!(!negotiated.still_overloaded(), "{negotiated:?}");
        assert!(negotiated.chosen.fits());
        assert!(negotiated.odometry_period > Duration::from_millis(100));
        assert!(negotiated.odometry_period <= SLOWEST_PERIOD);
        assert_eq!(
            negotiated.odometry_period,
            Duration::from_micros(u64::from(profile.odometry.report_period_us))
        );
        // The sonar gives up the least: its ring slowed by under a fifth.
        let sonar_share = negotiated.chosen.sonar_bytes_per_s / asked.sonar_bytes_per_s;
        assert!((0.8..=1.0).contains(&sonar_share), "{sonar_share}");
        // What goes on the wire has no 0x1B byte, and the profile still validates.
        for value in [
            profile.odometry.report_period_us,
            profile.dio.report_period_us,
            profile.sonar.ping_delay_us,
        ] {
            assert!(!value.to_be_bytes().contains(&0x1B), "{value:#x}");
        }
        profile.validate().unwrap();
    }

    #[test]
    fn negotiation_keeps_every_value_free_of_escape_bytes() {
        for baud in [1200, 2400, 4800, 9600, 14_400, 19_200] {
            for odometry_us in [10_000, 50_000, 100_000, 0x1B_00] {
                let mut profile = RflexProfile::load("magellan").unwrap();
                profile.link.baud = baud;
                profile.odometry.report_period_us = odometry_us;
                if let Some(negotiated) = negotiate(&mut profile) {
                    for value in [
                        profile.odometry.report_period_us,
                        profile.dio.report_period_us,
                        negotiated.sonar_ping_delay_us,
                    ] {
                        assert!(!value.to_be_bytes().contains(&0x1B), "{baud} {value:#x}");
                    }
                }
            }
        }
    }

    #[test]
    fn joystick_polls_are_counted_and_the_streams_make_room_for_them() {
        let profile = RflexProfile::load("magellan-pro").unwrap();
        let plain = LineBudget::of(&profile);
        assert_eq!(plain.joystick_bytes_per_s, 0.0);
        assert_eq!(LineBudget::with_joystick(&profile, None), plain);
        assert_eq!(
            LineBudget::with_joystick(&profile, Some(Duration::ZERO)),
            plain
        );
        // 22 bytes a reply, ten replies a second.
        let polled = LineBudget::with_joystick(&profile, Some(Duration::from_millis(100)));
        assert!((polled.joystick_bytes_per_s - 220.0).abs() < 1e-9);
        assert!((polled.demand_bytes_per_s() - plain.demand_bytes_per_s() - 220.0).abs() < 1e-9);
        // At 115200 baud it fits as it is.
        let mut fast = profile.clone();
        assert_eq!(
            negotiate_with_joystick(&mut fast, Some(Duration::from_millis(100))),
            None
        );
        // On the 9600-baud Magellan the odometry and DIO reports are as slow as allowed
        // either way, so the sonar ring gives up more for the stick than without it.
        let mut without = RflexProfile::load("magellan").unwrap();
        let mut with = without.clone();
        let slowed = negotiate(&mut without).unwrap();
        let polled = negotiate_with_joystick(&mut with, Some(Duration::from_millis(100))).unwrap();
        assert_eq!(polled.odometry_period, SLOWEST_PERIOD);
        assert!(
            polled.sonar_ping_delay_us > slowed.sonar_ping_delay_us,
            "{polled:?} {slowed:?}"
        );
        assert!(polled.chosen.sonar_bytes_per_s < slowed.chosen.sonar_bytes_per_s);
        assert!((polled.chosen.joystick_bytes_per_s - 220.0).abs() < 1e-9);
        assert!(!polled.still_overloaded(), "{polled:?}");
    }

    #[test]
    fn a_line_too_slow_for_anything_is_slowed_as_far_as_allowed_and_says_so() {
        let mut profile = RflexProfile::load("magellan").unwrap();
        profile.link.baud = 2400;
        let negotiated = negotiate(&mut profile).unwrap();
        assert!(negotiated.still_overloaded());
        assert!(negotiated.chosen.demand_bytes_per_s() > negotiated.chosen.capacity_bytes_per_s);
        assert_eq!(negotiated.odometry_period, SLOWEST_PERIOD);
        assert_eq!(negotiated.dio_period, SLOWEST_PERIOD);
    }
}
