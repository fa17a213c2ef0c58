//! The controller's side of the serial line: its output goes out at the line's baud rate,
//! as a UART sends it, and what the controller wants to send beyond what the line carries
//! waits in a bounded backlog that sheds stale reports: a stream's newer report takes
//! the place of its older one still waiting. A real controller has a finite buffer too; without the bound an emulated
//! 9600-baud Magellan with every stream on would fall further behind for ever, its
//! reports ever older, and nothing would say so.

use std::collections::VecDeque;
use std::time::Duration;
use tokio::time::Instant;

/// Bits on the line per byte at 8N1 (rflex.md §1): a start bit, eight data bits, a stop
/// bit.
pub const BITS_PER_BYTE: u32 = 10;
/// Bytes handed to the host at a time: the receive FIFO of a 16550 UART. Smaller chunks
/// would cost a wake-up each under paused time for no gain; larger ones would deliver
/// the start of a frame long before its bytes could have crossed the line.
pub const CHUNK_BYTES: usize = 16;

/// Which report stream a queued report belongs to, for the backlog's shedding.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ReportStream {
    Odometry,
    Sonar,
    Ir,
    /// Bumper and switch reports.
    Dio,
    /// Answers to the host's requests (status, joystick, DIO acks): never shed, since a
    /// host waits for them.
    Reply,
}

impl ReportStream {
    /// The streams the backlog may shed, in a fixed order.
    const SHEDDABLE: [Self; 4] = [Self::Odometry, Self::Sonar, Self::Ir, Self::Dio];
}

/// Reports shed from the backlog, by stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StreamCounts {
    /// Odometry pairs (both axes of one period are one report).
    pub odometry: u64,
    pub sonar: u64,
    pub ir: u64,
    /// Bumper reports (all addresses of one moment are one report).
    pub dio: u64,
}

impl StreamCounts {
    fn count(&mut self, stream: ReportStream) {
        match stream {
            ReportStream::Odometry => self.odometry += 1,
            ReportStream::Sonar => self.sonar += 1,
            ReportStream::Ir => self.ir += 1,
            ReportStream::Dio => self.dio += 1,
            ReportStream::Reply => {}
        }
    }

    #[must_use]
    pub fn total(&self) -> u64 {
        self.odometry + self.sonar + self.ir + self.dio
    }
}

/// What the line has carried and shed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LineCounters {
    /// Bytes that crossed the line (or would have, with the cable out).
    pub bytes_sent: u64,
    /// Bytes of reports shed because the line could not carry them in time.
    pub bytes_dropped_overload: u64,
    pub reports_dropped_overload: u64,
    pub dropped_by_stream: StreamCounts,
    /// The most bytes that ever waited in the backlog.
    pub backlog_peak_bytes: u64,
}

#[derive(Debug)]
struct Queued {
    stream: ReportStream,
    bytes: Vec<u8>,
    /// Whoever queued it wants to know when its last byte has crossed.
    marked: bool,
}

/// The chunk now crossing the line: its bytes in the report being sent, and when its
/// last byte lands.
#[derive(Debug, Clone, Copy)]
struct OnWire {
    from: usize,
    to: usize,
    lands_at: Instant,
}

/// A chunk that has crossed.
#[derive(Debug, Default)]
pub(crate) struct Landed {
    pub(crate) bytes: Vec<u8>,
    /// The last byte of a marked report was in it.
    pub(crate) marked_report_done: bool,
}

/// The controller's transmitter: a paced UART and its bounded backlog.
#[derive(Debug)]
pub(crate) struct OutputLine {
    byte_time: Duration,
    capacity_bytes: usize,
    backlog: VecDeque<Queued>,
    backlog_bytes: usize,
    /// The report being sent, and how many of its bytes have landed.
    sending: Option<(Queued, usize)>,
    on_wire: Option<OnWire>,
    /// When the last byte scheduled so far finishes crossing.
    free_at: Option<Instant>,
    /// No new byte starts before this (a stalled controller).
    held_until: Option<Instant>,
    counters: LineCounters,
}

impl OutputLine {
    /// A line at `baud` (8N1) whose backlog holds at most `backlog` of line time (and
    /// always at least one report).
    pub(crate) fn new(baud: u32, backlog: Duration) -> Self {
        let baud = u64::from(baud.max(1));
        let byte_time = Duration::from_nanos(1_000_000_000 * u64::from(BITS_PER_BYTE) / baud);
        let bytes_per_s = baud / u64::from(BITS_PER_BYTE);
        let capacity = backlog.as_micros() * u128::from(bytes_per_s) / 1_000_000;
        Self {
            byte_time,
            capacity_bytes: usize::try_from(capacity).unwrap_or(usize::MAX).max(1),
            backlog: VecDeque::new(),
            backlog_bytes: 0,
            sending: None,
            on_wire: None,
            free_at: None,
            held_until: None,
            counters: LineCounters::default(),
        }
    }

    /// How long one byte takes to cross.
    #[cfg(test)]
    pub(crate) fn byte_time(&self) -> Duration {
        self.byte_time
    }

    #[cfg(test)]
    pub(crate) fn capacity_bytes(&self) -> usize {
        self.capacity_bytes
    }

    pub(crate) fn counters(&self) -> LineCounters {
        self.counters
    }

    /// Queues one report's bytes (one or more frames, with any injected garbage), sheds
    /// what no longer fits, and starts sending if the line is idle.
    ///
    /// When the backlog would go over its bound and a report of the same stream is still
    /// waiting, the new one takes that report's place in the queue and the stale one is
    /// shed: the host gets the newest reading at the old one's turn. Queued at the back
    /// instead, a stream whose period is shorter than the backlog's wait would be
    /// superseded for ever and never reach the host. What is still over the bound is
    /// shed from the stream with the most reports waiting (ties: the one whose oldest
    /// report is older), oldest first. An overloaded line is so shared by report rate;
    /// by bytes, the 68-byte odometry pair would lose to every 23-byte sonar report and
    /// the host's odometry would starve. Replies are never shed.
    pub(crate) fn push(
        &mut self,
        stream: ReportStream,
        bytes: Vec<u8>,
        marked: bool,
        now: Instant,
    ) {
        if bytes.is_empty() {
            return;
        }
        let report = Queued {
            stream,
            bytes,
            marked,
        };
        let over = self.backlog_bytes + report.bytes.len() > self.capacity_bytes;
        let stale = (over && stream != ReportStream::Reply)
            .then(|| {
                self.backlog
                    .iter()
                    .position(|queued| queued.stream == stream)
            })
            .flatten();
        self.backlog_bytes += report.bytes.len();
        match stale.and_then(|index| self.backlog.get_mut(index)) {
            Some(slot) => {
                let shed = std::mem::replace(slot, report);
                self.count_shed(&shed);
            }
            None => self.backlog.push_back(report),
        }
        self.shed_busiest();
        let backlog = u64::try_from(self.backlog_bytes).unwrap_or(u64::MAX);
        self.counters.backlog_peak_bytes = self.counters.backlog_peak_bytes.max(backlog);
        self.schedule(now);
    }

    fn count_shed(&mut self, shed: &Queued) {
        self.backlog_bytes -= shed.bytes.len();
        self.counters.bytes_dropped_overload += shed.bytes.len() as u64;
        self.counters.reports_dropped_overload += 1;
        self.counters.dropped_by_stream.count(shed.stream);
    }

    /// While the backlog is over its bound: the oldest report of the stream with the
    /// most waiting goes.
    fn shed_busiest(&mut self) {
        while self.backlog_bytes > self.capacity_bytes {
            let waiting = |stream: ReportStream| {
                let mut of_stream = self
                    .backlog
                    .iter()
                    .enumerate()
                    .filter(move |(_, queued)| queued.stream == stream)
                    .map(|(index, _)| index);
                of_stream
                    .next()
                    .map(|oldest| (1 + of_stream.count(), oldest))
            };
            let busiest = ReportStream::SHEDDABLE
                .into_iter()
                .filter_map(waiting)
                .reduce(|best, candidate| {
                    let ((most, their_oldest), (reports, oldest)) = (best, candidate);
                    if reports > most || (reports == most && oldest < their_oldest) {
                        candidate
                    } else {
                        best
                    }
                });
            let Some(shed) = busiest.and_then(|(_, oldest)| self.backlog.remove(oldest)) else {
                return;
            };
            self.count_shed(&shed);
        }
    }

    /// Puts the next chunk on the wire if the line is free and not held.
    fn schedule(&mut self, now: Instant) {
        if self.on_wire.is_some() {
            return;
        }
        if let Some(until) = self.held_until {
            if now < until {
                return;
            }
            self.held_until = None;
        }
        if self.sending.is_none() {
            self.sending = self.backlog.pop_front().map(|queued| {
                self.backlog_bytes -= queued.bytes.len();
                (queued, 0)
            });
        }
        let Some((queued, landed)) = &self.sending else {
            return;
        };
        let count = CHUNK_BYTES.min(queued.bytes.len() - landed);
        let starts_at = self.free_at.map_or(now, |free| free.max(now));
        let lands_at = starts_at + self.byte_time * u32::try_from(count).unwrap_or(u32::MAX);
        self.on_wire = Some(OnWire {
            from: *landed,
            to: landed + count,
            lands_at,
        });
        self.free_at = Some(lands_at);
    }

    /// When [`Self::take_landed`] has something to do: a chunk lands, or a hold ends
    /// with output waiting.
    pub(crate) fn due(&self) -> Option<Instant> {
        if let Some(wire) = self.on_wire {
            return Some(wire.lands_at);
        }
        let waiting = self.sending.is_some() || !self.backlog.is_empty();
        self.held_until.filter(|_| waiting)
    }

    /// The chunk that has crossed by `now`, if any, and the next one put on the wire.
    pub(crate) fn take_landed(&mut self, now: Instant) -> Landed {
        let mut landed = Landed::default();
        // The next chunk follows this one back to back, from when it truly landed: the
        // timer that woke us rounds up to the millisecond, and starting from the wake-up
        // would slow a 115200-baud line to 16 bytes per 2 ms.
        let mut next_from = now;
        if let Some(wire) = self.on_wire.filter(|wire| wire.lands_at <= now) {
            next_from = wire.lands_at;
            self.on_wire = None;
            if let Some((queued, sent)) = &mut self.sending {
                landed
                    .bytes
                    .extend_from_slice(&queued.bytes[wire.from..wire.to]);
                *sent = wire.to;
                self.counters.bytes_sent += (wire.to - wire.from) as u64;
                if *sent >= queued.bytes.len() {
                    landed.marked_report_done = queued.marked;
                    self.sending = None;
                }
            }
        }
        self.schedule(next_from);
        landed
    }

    /// Stops starting new bytes until `until` (a chunk already on the wire still lands).
    pub(crate) fn hold(&mut self, until: Instant) {
        self.held_until = Some(self.held_until.map_or(until, |held| held.max(until)));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn drain(line: &mut OutputLine) -> Vec<(Duration, usize)> {
        let start = Instant::now();
        let mut landings = Vec::new();
        while let Some(due) = line.due() {
            let landed = line.take_landed(due);
            if !landed.bytes.is_empty() {
                landings.push((due - start, landed.bytes.len()));
            }
        }
        landings
    }

    #[tokio::test(start_paused = true)]
    async fn a_34_byte_report_pair_takes_about_35_ms_at_9600_baud() {
        let mut line = OutputLine::new(9600, Duration::from_secs(1));
        assert_eq!(line.byte_time(), Duration::from_nanos(1_041_666));
        line.push(ReportStream::Odometry, vec![0; 68], false, Instant::now());
        let landings = drain(&mut line);
        let chunks: Vec<usize> = landings.iter().map(|(_, count)| *count).collect();
        assert_eq!(chunks, [16, 16, 16, 16, 4]);
        let (last, _) = landings[landings.len() - 1];
        // 68 bytes × 10 bits at 9600 baud = 70.8 ms; the first frame's 34 bytes, 35.4 ms.
        assert!((last.as_secs_f64() - 0.0708).abs() < 1e-4, "{last:?}");
        assert_eq!(line.counters().bytes_sent, 68);
        assert_eq!(line.counters().bytes_dropped_overload, 0);
    }

    #[tokio::test(start_paused = true)]
    async fn an_overfull_backlog_sheds_the_oldest_report_of_the_busiest_stream() {
        // 120 ms at 9600 baud: 115 bytes.
        let mut line = OutputLine::new(9600, Duration::from_millis(120));
        assert_eq!(line.capacity_bytes(), 115);
        let now = Instant::now();
        // The first report goes straight onto the wire; the rest wait.
        line.push(ReportStream::Sonar, vec![1; 23], false, now);
        for _ in 0..3 {
            line.push(ReportStream::Odometry, vec![2; 68], false, now);
        }
        line.push(ReportStream::Reply, vec![3; 18], false, now);
        line.push(ReportStream::Sonar, vec![4; 23], true, now);
        let counters = line.counters();
        assert_eq!(counters.dropped_by_stream.odometry, 2, "{counters:?}");
        assert_eq!(counters.dropped_by_stream.total(), 2);
        assert_eq!(counters.bytes_dropped_overload, 136);
        let mut bytes = Vec::new();
        let mut marked = 0;
        while let Some(due) = line.due() {
            let landed = line.take_landed(due);
            marked += usize::from(landed.marked_report_done);
            bytes.extend(landed.bytes);
        }
        // What was on the wire, the newest odometry pair, the reply, the second sonar.
        let firsts: Vec<u8> = bytes.chunk_by(|a, b| a == b).map(|run| run[0]).collect();
        assert_eq!(firsts, [1, 2, 3, 4]);
        assert_eq!(bytes.len(), 23 + 68 + 18 + 23);
        assert_eq!(marked, 1);

        // Over the bound with one report per stream: the oldest goes, never the reply.
        line.push(ReportStream::Odometry, vec![5; 68], false, now);
        line.push(ReportStream::Odometry, vec![6; 68], false, now);
        line.push(ReportStream::Reply, vec![7; 120], false, now);
        let counters = line.counters();
        assert_eq!(counters.dropped_by_stream.odometry, 3, "{counters:?}");
    }

    #[tokio::test(start_paused = true)]
    async fn late_wake_ups_do_not_slow_the_line() {
        let mut line = OutputLine::new(115_200, Duration::from_secs(1));
        let start = Instant::now();
        line.push(ReportStream::Odometry, vec![0; 1152], false, start);
        let mut sent = 0;
        // Woken a millisecond late every time, as a millisecond timer wheel does.
        while let Some(due) = line.due() {
            sent += line.take_landed(due + Duration::from_millis(1)).bytes.len();
            if sent == 1152 {
                let took = due - start;
                // 1152 bytes at 11520 bytes/s.
                assert!((took.as_secs_f64() - 0.1).abs() < 1e-6, "{took:?}");
            }
        }
        assert_eq!(sent, 1152);
    }

    #[tokio::test(start_paused = true)]
    async fn a_hold_stops_the_line_and_it_resumes_at_its_pace() {
        let mut line = OutputLine::new(115_200, Duration::from_secs(1));
        let start = Instant::now();
        line.hold(start + Duration::from_secs(3));
        line.push(ReportStream::Ir, vec![0; 20], false, start);
        assert_eq!(line.due(), Some(start + Duration::from_secs(3)));
        let landings = drain(&mut line);
        assert_eq!(landings.len(), 2);
        assert!(landings[0].0 > Duration::from_secs(3));
        assert!(landings[1].0 - Duration::from_secs(3) < Duration::from_millis(2));
    }
}
