//! Whether each of the controller's streams keeps its pace.
//!
//! The controller is asked for each stream on its own (rflex.md §4.4–4.8): odometry,
//! sonar, IR and DIO reports each by their own command, the status by a request the
//! driver repeats. A command lost at start (§7.5: back-to-back commands were lost) leaves
//! one stream silent while the others flow, and a link that looks healthy. So each
//! stream has an expected period from the profile; past 1.5 periods it is late, past
//! three silent, and the driver asks for it again, and again with a growing pause until it
//! returns. What each stream does goes into `RobotState::streams`, where the reactive layer
//! reads it.

use crate::message::{Command, RUN_MODE_ON};
use crate::profile::RflexProfile;
use mage_robot::{StreamHealth, StreamState, StreamsHealth};
use std::time::Duration;
use tokio::time::Instant;

/// A stream is late past this many periods without a report.
const LATE_PERIODS: f64 = 1.5;
/// A stream is silent past this many periods: it is asked for again.
pub const SILENT_PERIODS: u32 = 3;
/// The first pause between asking a silent stream again; doubled up to the next.
const REREQUEST_FIRST: Duration = Duration::from_secs(1);
const REREQUEST_MOST: Duration = Duration::from_secs(4);
/// IR reports have no period of their own in any source (the five numbers of IR_RUN are
/// unexplained, §3.3); a ring that reports less often than this is surely stuck.
const IR_PERIOD: Duration = Duration::from_millis(500);

/// The streams, in the order of [`StreamsHealth::named`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stream {
    Odometry,
    Sonar,
    Ir,
    Bumpers,
    Status,
}

impl Stream {
    const ALL: [Self; 5] = [
        Self::Odometry,
        Self::Sonar,
        Self::Ir,
        Self::Bumpers,
        Self::Status,
    ];

    fn name(self) -> &'static str {
        match self {
            Self::Odometry => "odometry",
            Self::Sonar => "sonar",
            Self::Ir => "ir",
            Self::Bumpers => "bumpers",
            Self::Status => "status",
        }
    }
}

/// One stream's watch.
#[derive(Debug, Clone, Copy)]
struct Watch {
    /// `None`: not judged (not asked for, or event-driven until proven otherwise).
    period: Option<Duration>,
    /// Judged only once a first report came: the DIO reports, which may be event-driven.
    after_first: bool,
    /// The last report, or the moment the stream was asked for.
    since: Option<Instant>,
    seen: bool,
    health: StreamHealth,
    next_request: Option<Instant>,
    pause: Duration,
}

impl Watch {
    fn new(period: Option<Duration>, after_first: bool) -> Self {
        Self {
            period,
            after_first,
            since: None,
            seen: false,
            health: StreamHealth::default(),
            next_request: None,
            pause: REREQUEST_FIRST,
        }
    }
}

/// The watches of every stream, and what must be asked for again.
#[derive(Debug, Clone)]
pub struct Liveness {
    watches: [Watch; 5],
}

impl Liveness {
    /// The expected periods of `profile`'s streams: odometry's and DIO's as requested,
    /// the sonar's a whole ring's worth of pings (every transducer fires once a ring, one
    /// after another in the slowest case), the status at the driver's own requests.
    #[must_use]
    pub fn for_profile(profile: &RflexProfile) -> Self {
        let micros = |us: u32| (us > 0).then(|| Duration::from_micros(u64::from(us)));
        let ring = Some(profile.sonar.ring_period()).filter(|ring| !ring.is_zero());
        Self {
            watches: [
                Watch::new(micros(profile.odometry.report_period_us), false),
                Watch::new(ring.filter(|_| profile.sonar.enabled), false),
                Watch::new(profile.ir_in_use().then_some(IR_PERIOD), false),
                Watch::new(micros(profile.dio.report_period_us), true),
                Watch::new(
                    Some(Duration::from_millis(profile.battery.status_period_ms)),
                    false,
                ),
            ],
        }
    }

    fn watch(&mut self, stream: Stream) -> &mut Watch {
        &mut self.watches[stream as usize]
    }

    /// The streams were just asked for (the init sequence ran): each is expected within
    /// its period from now.
    pub fn start(&mut self, now: Instant) {
        for watch in &mut self.watches {
            watch.since = Some(now);
            watch.seen = false;
            watch.health.state = StreamState::Unknown;
            watch.next_request = None;
            watch.pause = REREQUEST_FIRST;
        }
    }

    /// The link is gone: nothing is judged until it is back.
    pub fn stop(&mut self) {
        for watch in &mut self.watches {
            watch.since = None;
            watch.health.state = StreamState::Unknown;
        }
    }

    /// A report of `stream` came, at `now` (`stamp` on the run clock).
    pub fn arrived(&mut self, stream: Stream, now: Instant, stamp: mage_robot::Stamp) {
        let watch = self.watch(stream);
        if let Some(since) = watch.since {
            let gap = now.saturating_duration_since(since).as_secs_f64();
            // From the request to a stream's first report is a gap only if it was late.
            let late = matches!(watch.health.state, StreamState::Late | StreamState::Silent);
            if watch.seen || late {
                watch.health.longest_gap_s = watch.health.longest_gap_s.max(gap);
            }
            if watch.health.state == StreamState::Silent {
                tracing::info!(
                    stream = stream.name(),
                    gap_s = gap,
                    "rflex stream back after its silence"
                );
            }
        }
        watch.since = Some(now);
        watch.seen = true;
        watch.health.last_at = Some(stamp);
        watch.health.reports += 1;
        watch.health.state = if watch.period.is_some() {
            StreamState::Fresh
        } else {
            StreamState::Unknown
        };
        watch.next_request = None;
        watch.pause = REREQUEST_FIRST;
    }

    /// Judges every stream at `now`; returns the commands that ask the silent ones again.
    pub fn judge(&mut self, now: Instant, profile: &RflexProfile) -> Vec<Command> {
        let mut requests = Vec::new();
        for stream in Stream::ALL {
            let watch = self.watch(stream);
            let (Some(period), Some(since)) = (watch.period, watch.since) else {
                continue;
            };
            if watch.after_first && !watch.seen {
                continue;
            }
            let quiet = now.saturating_duration_since(since);
            let silent_after = period * SILENT_PERIODS;
            let state = if quiet > silent_after {
                StreamState::Silent
            } else if quiet.as_secs_f64() > period.as_secs_f64() * LATE_PERIODS {
                StreamState::Late
            } else if watch.seen {
                StreamState::Fresh
            } else {
                StreamState::Unknown
            };
            if state == StreamState::Silent && watch.health.state != StreamState::Silent {
                watch.health.gaps += 1;
                watch.next_request = Some(now);
                tracing::warn!(
                    stream = stream.name(),
                    quiet_s = quiet.as_secs_f64(),
                    "rflex stream silent; asking for it again"
                );
            }
            watch.health.state = state;
            if state == StreamState::Silent && watch.next_request.is_some_and(|at| now >= at) {
                watch.health.rerequests += 1;
                watch.next_request = Some(now + watch.pause);
                watch.pause = (watch.pause * 2).min(REREQUEST_MOST);
                requests.push(request_of(stream, profile));
            }
        }
        requests
    }

    /// Every stream's health, for the state vector.
    #[must_use]
    pub fn health(&self) -> StreamsHealth {
        let [odometry, sonar, ir, bumpers, status] = self.watches.map(|watch| watch.health);
        StreamsHealth {
            odometry,
            sonar,
            ir,
            bumpers,
            status,
        }
    }
}

/// The command that asks the controller for a stream (the init sequence's).
fn request_of(stream: Stream, profile: &RflexProfile) -> Command {
    match stream {
        Stream::Odometry => Command::SystemReportRequest {
            period_us: profile.odometry.report_period_us,
            axis_mask: crate::driver::BOTH_AXES,
        },
        Stream::Sonar => Command::SonarRun {
            echo_delay_us: profile.sonar.echo_delay_us,
            ping_delay_us: profile.sonar.ping_delay_us,
            set_delay_us: profile.sonar.set_delay_us,
            mode: RUN_MODE_ON,
        },
        Stream::Ir => Command::IrRun {
            parameters: profile.ir.run_parameters,
            mode: RUN_MODE_ON,
        },
        Stream::Bumpers => Command::DioReportsRequest {
            period_us: profile.dio.report_period_us,
        },
        Stream::Status => Command::SystemStatusRequest,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    fn stamp(ms: u64) -> mage_robot::Stamp {
        Duration::from_millis(ms)
    }

    #[tokio::test(start_paused = true)]
    async fn a_stream_goes_late_then_silent_is_asked_again_with_growing_pauses_and_returns() {
        let profile = RflexProfile::magellan_pro().expect("built in");
        let mut liveness = Liveness::for_profile(&profile);
        let start = Instant::now();
        liveness.start(start);
        // The Magellan Pro's ring: 16 pings of 31.25 ms.
        let ring = Duration::from_micros(16 * 31_250);
        let at = |after: Duration| start + after;
        liveness.arrived(Stream::Sonar, at(Duration::ZERO), stamp(0));
        assert!(
            liveness
                .judge(at(ring), &profile)
                .iter()
                .all(|command| !matches!(command, Command::SonarRun { .. }))
        );
        assert_eq!(liveness.health().sonar.state, StreamState::Fresh);
        liveness.judge(at(ring * 2), &profile);
        assert_eq!(liveness.health().sonar.state, StreamState::Late);
        let sonar_requests = |commands: Vec<Command>| {
            commands
                .iter()
                .filter(|command| matches!(command, Command::SonarRun { .. }))
                .count()
        };
        let asked =
            sonar_requests(liveness.judge(at(ring * 3 + Duration::from_millis(1)), &profile));
        assert_eq!(asked, 1, "asked again once silent");
        assert_eq!(liveness.health().sonar.state, StreamState::Silent);
        assert_eq!(liveness.health().sonar.gaps, 1);
        assert_eq!(liveness.health().sonar.reports, 1, "one report so far");
        assert_eq!(liveness.health().odometry.reports, 0);
        // Not again before the first pause of a second, then after it; then two seconds.
        let silent_at = ring * 3 + Duration::from_millis(1);
        assert_eq!(
            sonar_requests(liveness.judge(at(silent_at + Duration::from_millis(900)), &profile)),
            0
        );
        assert_eq!(
            sonar_requests(liveness.judge(at(silent_at + Duration::from_millis(1000)), &profile)),
            1
        );
        assert_eq!(
            sonar_requests(liveness.judge(at(silent_at + Duration::from_millis(2900)), &profile)),
            0
        );
        assert_eq!(
            sonar_requests(liveness.judge(at(silent_at + Duration::from_millis(3000)), &profile)),
            1
        );
        liveness.arrived(Stream::Sonar, at(Duration::from_secs(5)), stamp(5000));
        let health = liveness.health().sonar;
        assert_eq!(health.state, StreamState::Fresh);
        assert_eq!(health.rerequests, 3);
        assert!((health.longest_gap_s - 5.0).abs() < 1e-9, "{health:?}");
    }

    #[tokio::test(start_paused = true)]
    async fn bumpers_are_judged_only_once_they_have_reported_and_ir_only_when_in_use() {
        let profile = RflexProfile::magellan_pro().expect("built in");
        let mut liveness = Liveness::for_profile(&profile);
        let start = Instant::now();
        liveness.start(start);
        liveness.judge(start + Duration::from_secs(10), &profile);
        let health = liveness.health();
        assert_eq!(health.bumpers.state, StreamState::Unknown, "event-driven?");
        assert_eq!(health.ir.state, StreamState::Unknown, "the ring is off");
        assert_eq!(health.odometry.state, StreamState::Silent);
    }
}
