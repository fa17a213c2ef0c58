//! The live console (`--console`): a full-screen view of a running robot, drawn with
//! ratatui, and a command line that takes the control socket's commands.
//!
//! It shows the battery against its thresholds, the brake, each stream's health, the
//! link, the planner's mode and phase, the period table with each schema's runs and
//! lateness, the pose estimate, the teleop demand, the rings, and the last warnings and
//! answers. A task on the run's runtime gathers a [`ConsoleView`] from the layers' watch
//! channels four times a second (never more: the layers never wait on it), and the
//! terminal's thread draws it ([`crate::terminal`]). `:` opens the command line; Enter
//! sends the line (`goto 2,1`, `pause`, …, as `mage ctl` does), Esc closes it.

use crate::control::ControlLinks;
use mage_planner::CurrentMode;
use mage_robot::{BatteryThresholds, RobotState, RunClock, StreamState};
use mage_schema::{MiddleSymbols, PeriodTable, SchedulerStats, TeleopDemand};
use ratatui::Frame;
use ratatui::crossterm::event::KeyCode;
use ratatui::layout::{Constraint, Layout};
use ratatui::style::{Color, Modifier, Style};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Paragraph, Row, Table};
use std::collections::VecDeque;
use std::sync::Mutex;
use std::time::Duration;
use tokio::sync::{mpsc, watch};
use tokio_util::sync::CancellationToken;

/// How often the view is gathered.
pub const REFRESH: Duration = Duration::from_millis(250);

/// How many warnings and answers the console keeps.
const KEPT_LINES: usize = 8;

/// One stream's line.
#[derive(Debug, Clone, PartialEq)]
pub struct StreamLine {
    pub name: &'static str,
    pub state: StreamState,
    /// Seconds since its last report; `None`: none yet.
    pub age_s: Option<f64>,
    pub gaps: u64,
    /// Reports a second over the last refresh.
    pub per_s: Option<f64>,
}

/// One schema's line.
#[derive(Debug, Clone, PartialEq)]
pub struct SchemaLine {
    pub name: String,
    pub period_ms: u64,
    pub runs: u64,
    pub lateness_p99_ms: f64,
}

/// What the landmark schemas have done and how sure the estimate is, as an observer copies
/// it from the blackboard.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LandmarkView {
    pub known: usize,
    pub dropped: u64,
    pub sightings: u64,
    pub accepted: u64,
    pub corrections: u64,
    /// The pose estimate's standard deviations (x, y, θ), where the localization has them
    /// (`--localize ekf`).
    pub uncertainty: Option<(f64, f64, f64)>,
}

/// Everything the console shows at one instant.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ConsoleView {
    pub at_s: f64,
    pub robot: String,
    pub battery_v: Option<f64>,
    pub thresholds: Option<BatteryThresholds>,
    pub brake_engaged: Option<bool>,
    pub streams: Vec<StreamLine>,
    pub link_connected: bool,
    pub link_stale: bool,
    /// Good frames a second over the last refresh.
    pub link_frames_per_s: Option<f64>,
    /// Sonar readings a second over the last refresh.
    pub sonar_per_s: Option<f64>,
    pub mode: String,
    pub phase: Option<usize>,
    pub mode_since_s: f64,
    pub schemas: Vec<SchemaLine>,
    pub pose: (f64, f64, f64),
    pub teleop: Option<(f64, f64)>,
    pub rings: Option<LandmarkView>,
    /// The last warnings and answers, oldest first.
    pub lines: Vec<String>,
}

/// The warnings the console shows: a tracing layer keeps the last few.
#[derive(Debug, Default)]
pub struct Warnings {
    lines: Mutex<VecDeque<String>>,
}

/// The process's warnings ([`WarningsLayer`] fills it).
pub static WARNINGS: Warnings = Warnings {
    lines: Mutex::new(VecDeque::new()),
};

impl Warnings {
    /// Keeps `line`, forgetting the oldest once eight are kept.
    pub fn push(&self, line: String) {
        let Ok(mut lines) = self.lines.lock() else {
            return;
        };
        if lines.len() == KEPT_LINES {
            lines.pop_front();
        }
        lines.push_back(line);
    }

    /// The lines kept, oldest first.
    #[must_use]
    pub fn lines(&self) -> Vec<String> {
        self.lines
            .lock()
            .map(|lines| lines.iter().cloned().collect())
            .unwrap_or_default()
    }
}

/// A tracing layer that keeps each warning and error in [`WARNINGS`].
#[derive(Debug, Clone, Copy, Default)]
pub struct WarningsLayer;

impl<S: tracing::Subscriber> tracing_subscriber::Layer<S> for WarningsLayer {
    fn on_event(
        &self,
        event: &tracing::Event<'_>,
        _context: tracing_subscriber::layer::Context<'_, S>,
    ) {
        let level = *event.metadata().level();
        if level > tracing::Level::WARN {
            return;
        }
        let mut text = MessageText::default();
        event.record(&mut text);
        WARNINGS.push(format!("{level} {}", text.0));
    }
}

/// An event's message and fields, as one line.
#[derive(Debug, Default)]
struct MessageText(String);

impl tracing::field::Visit for MessageText {
    fn record_debug(&mut self, field: &tracing::field::Field, value: &dyn std::fmt::Debug) {
        if !self.0.is_empty() {
            self.0.push(' ');
        }
        if field.name() == "message" {
            self.0.push_str(&format!("{value:?}"));
        } else {
            self.0.push_str(&format!("{}={value:?}", field.name()));
        }
    }
}

/// The console's command line.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct LineEditor {
    line: Option<String>,
}

impl LineEditor {
    pub fn open(&mut self) {
        self.line = Some(String::new());
    }

    #[must_use]
    pub fn is_open(&self) -> bool {
        self.line.is_some()
    }

    /// Takes one key: a character, Backspace, Esc (closes), Enter (closes and returns
    /// the line, if it is not blank).
    pub fn take(&mut self, key: KeyCode) -> Option<String> {
        let line = self.line.as_mut()?;
        match key {
            KeyCode::Char(character) if line.len() < crate::control::MAX_LINE_BYTES => {
                line.push(character);
            }
            KeyCode::Backspace => {
                line.pop();
            }
            KeyCode::Esc => self.line = None,
            KeyCode::Enter => {
                return self.line.take().filter(|line| !line.trim().is_empty());
            }
            _ => {}
        }
        None
    }

    /// The line being written, if the command line is open.
    #[must_use]
    pub fn text(&self) -> Option<&str> {
        self.line.as_deref()
    }
}

/// What the view is gathered from.
#[derive(Debug, Clone)]
pub struct ConsoleSources {
    pub robot: String,
    pub thresholds: Option<BatteryThresholds>,
    pub state: watch::Receiver<RobotState>,
    pub symbols: watch::Receiver<MiddleSymbols>,
    pub mode: watch::Receiver<CurrentMode>,
    pub periods: watch::Receiver<PeriodTable>,
    pub schema_stats: watch::Receiver<SchedulerStats>,
    pub teleop: watch::Receiver<TeleopDemand>,
    pub rings: watch::Receiver<Option<LandmarkView>>,
}

/// The view of `sources` at `now_s`; `previous` gives the rates.
#[must_use]
pub fn gather(
    sources: &ConsoleSources,
    now_s: f64,
    previous: Option<&Sample>,
) -> (ConsoleView, Sample) {
    let state = sources.state.borrow();
    let now = Duration::from_secs_f64(now_s);
    let elapsed_s = previous
        .map(|previous| now_s - previous.at_s)
        .filter(|dt| *dt > 0.0);
    let streams = state
        .streams
        .named()
        .iter()
        .enumerate()
        .map(|(index, (name, health))| StreamLine {
            name,
            state: health.state,
            age_s: health
                .last_at
                .map(|at| now.saturating_sub(at).as_secs_f64()),
            gaps: health.gaps,
            // A source that counts no reports (the simulator) has no rate to show.
            per_s: previous
                .zip(elapsed_s)
                .filter(|_| health.reports > 0)
                .and_then(|(previous, dt)| {
                    let before = previous.stream_reports.get(index)?;
                    Some(health.reports.saturating_sub(*before) as f64 / dt)
                }),
        })
        .collect();
    let sample = Sample {
        at_s: now_s,
        stream_reports: state
            .streams
            .named()
            .iter()
            .map(|(_, health)| health.reports)
            .collect(),
        frames_ok: state.base_link.frames_ok,
        sonar_stamps: state
            .sonar
            .iter()
            .map(|reading| reading.map(|reading| reading.stamp))
            .collect(),
    };
    let link_frames_per_s = previous
        .zip(elapsed_s)
        .map(|(previous, dt)| sample.frames_ok.saturating_sub(previous.frames_ok) as f64 / dt);
    let sonar_per_s = previous.zip(elapsed_s).map(|(previous, dt)| {
        let changed = sample
            .sonar_stamps
            .iter()
            .zip(&previous.sonar_stamps)
            .filter(|(now, before)| now.is_some() && now != before)
            .count();
        changed as f64 / dt
    });
    let mode = sources.mode.borrow().clone();
    let periods = sources.periods.borrow().clone();
    let stats = sources.schema_stats.borrow();
    let schemas = periods
        .iter()
        .map(|(name, period_ms)| {
            let stats = stats.schema(name);
            SchemaLine {
                name: name.to_owned(),
                period_ms,
                runs: stats.map_or(0, |stats| stats.run_count),
                lateness_p99_ms: stats
                    .map_or(0.0, |stats| stats.lateness_p99.as_secs_f64() * 1000.0),
            }
        })
        .collect();
    let pose = crate::run::estimate_of(state.odometry, &sources.symbols);
    let teleop = sources.teleop.borrow();
    let view = ConsoleView {
        at_s: now_s,
        robot: sources.robot.clone(),
        battery_v: state.battery.map(|battery| battery.voltage_v),
        thresholds: sources.thresholds,
        brake_engaged: state.brake_engaged,
        streams,
        link_connected: state.base_link.connected,
        link_stale: state.base_link.stale,
        link_frames_per_s,
        sonar_per_s,
        mode: mode.mode,
        phase: mode.phase_number,
        mode_since_s: mode.since.as_secs_f64(),
        schemas,
        pose: (pose.x_m, pose.y_m, pose.theta_rad),
        teleop: teleop
            .holds_at(now, mage_schema::TELEOP_DEADMAN)
            .then_some((teleop.translate_m_per_s, teleop.rotate_rad_per_s)),
        rings: *sources.rings.borrow(),
        lines: WARNINGS.lines(),
    };
    (view, sample)
}

/// What the rates are measured against.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    at_s: f64,
    stream_reports: Vec<u64>,
    frames_ok: u64,
    sonar_stamps: Vec<Option<mage_robot::Stamp>>,
}

/// The task that gathers the view every [`REFRESH`] until `shutdown`.
pub async fn gather_views(
    sources: ConsoleSources,
    views: watch::Sender<ConsoleView>,
    clock: RunClock,
    shutdown: CancellationToken,
) {
    let mut ticks = tokio::time::interval(REFRESH);
    ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut previous = None;
    loop {
        tokio::select! {
            biased;
            () = shutdown.cancelled() => return,
            _ = ticks.tick() => {}
        }
        let (view, sample) = gather(&sources, clock.now().as_secs_f64(), previous.as_ref());
        previous = Some(sample);
        views.send_replace(view);
    }
}

/// The task that carries out the console's command lines, keeping each answer with the
/// warnings.
pub async fn execute_lines(mut lines: mpsc::Receiver<String>, links: ControlLinks) {
    while let Some(line) = lines.recv().await {
        let answer = crate::control::execute(&line, &links).await;
        WARNINGS.push(format!("> {line}  {answer}"));
    }
}

/// An observer that copies the landmark schemas' counts at most every [`REFRESH`].
#[must_use]
pub fn landmark_view() -> (mage_schema::Observer, watch::Receiver<Option<LandmarkView>>) {
    let (sender, receiver) = watch::channel(None);
    let mut last: Option<mage_robot::Stamp> = None;
    let observer = move |now: mage_robot::Stamp, blackboard: &mage_schema::Blackboard| {
        if last.is_some_and(|last| now < last + REFRESH) {
            return;
        }
        last = Some(now);
        let Some(stats) = blackboard.products.get::<mage_landmark::LandmarkStats>() else {
            return;
        };
        let known = blackboard
            .products
            .get::<mage_landmark::KnownRings>()
            .map_or(0, |known| known.rings.len());
        let uncertainty = blackboard.pose_covariance.map(|covariance| {
            let sigma = |axis: usize| covariance[axis][axis].max(0.0).sqrt();
            (sigma(0), sigma(1), sigma(2))
        });
        sender.send_replace(Some(LandmarkView {
            known,
            dropped: stats.dropped,
            sightings: stats.sightings,
            accepted: stats.accepted,
            corrections: stats.corrections,
            uncertainty,
        }));
    };
    (Box::new(observer), receiver)
}

fn stream_style(state: StreamState) -> Style {
    match state {
        StreamState::Unknown => Style::default().fg(Color::DarkGray),
        StreamState::Fresh => Style::default().fg(Color::Green),
        StreamState::Late => Style::default().fg(Color::Yellow),
        StreamState::Silent => Style::default().fg(Color::Red).add_modifier(Modifier::BOLD),
    }
}

fn battery_line(view: &ConsoleView) -> Line<'static> {
    let Some(voltage) = view.battery_v else {
        return Line::from("battery  no report yet");
    };
    let Some(thresholds) = view.thresholds else {
        return Line::from(format!("battery  {voltage:.2} V"));
    };
    let (word, color) = if voltage <= thresholds.stop_v {
        ("CRITICAL: stops", Color::Red)
    } else if voltage <= thresholds.return_home_v {
        ("LOW: returns home", Color::Red)
    } else if voltage <= thresholds.warn_v {
        ("low", Color::Yellow)
    } else {
        ("ok", Color::Green)
    };
    Line::from(vec![
        Span::raw(format!("battery  {voltage:.2} V ")),
        Span::styled(word, Style::default().fg(color)),
        Span::raw(format!(
            " (warn {:.1} home {:.1} stop {:.1})",
            thresholds.warn_v, thresholds.return_home_v, thresholds.stop_v
        )),
    ])
}

/// Draws `view`, and the command line as `editor` has it.
pub fn draw(frame: &mut Frame<'_>, view: &ConsoleView, editor: &LineEditor) {
    let [top, middle, bottom, command] = Layout::vertical([
        Constraint::Length(10),
        Constraint::Min(6),
        Constraint::Length(KEPT_LINES as u16 + 2),
        Constraint::Length(1),
    ])
    .areas(frame.area());
    let [robot_area, streams_area] =
        Layout::horizontal([Constraint::Percentage(58), Constraint::Percentage(42)]).areas(top);

    let brake = match view.brake_engaged {
        Some(true) => Span::styled("ENGAGED", Style::default().fg(Color::Red)),
        Some(false) => Span::styled("released", Style::default().fg(Color::Green)),
        None => Span::raw("unknown"),
    };
    let (x_m, y_m, theta_rad) = view.pose;
    let phase = view
        .phase
        .map_or_else(String::new, |phase| format!(" (phase {phase})"));
    let teleop = view.teleop.map_or_else(
        || "teleop   none".to_owned(),
        |(v, w)| format!("teleop   {v:+.2} m/s {w:+.2} rad/s"),
    );
    let rings = view.rings.map_or_else(
        || "rings    no camera".to_owned(),
        |rings| {
            format!(
                "rings    {} known, {} dropped, seen {}/{}, {} corrections",
                rings.known, rings.dropped, rings.accepted, rings.sightings, rings.corrections
            )
        },
    );
    let uncertainty = view.rings.and_then(|rings| rings.uncertainty).map_or_else(
        || "         (no uncertainty: only --localize ekf keeps one)".to_owned(),
        |(x, y, theta)| format!("         σ x {x:.2} m  y {y:.2} m  θ {theta:.3} rad"),
    );
    let robot_lines = vec![
        Line::from(format!("{}  at {:.1} s", view.robot, view.at_s)),
        battery_line(view),
        Line::from(vec![Span::raw("brake    "), brake]),
        Line::from(format!(
            "mode     {}{phase} since {:.1} s",
            view.mode, view.mode_since_s
        )),
        Line::from(format!(
            "pose     x {x_m:.2} m  y {y_m:.2} m  θ {theta_rad:.3} rad (map)"
        )),
        Line::from(uncertainty),
        Line::from(teleop),
        Line::from(rings),
    ];
    frame.render_widget(
        Paragraph::new(robot_lines).block(Block::bordered().title(" robot ")),
        robot_area,
    );

    let rate =
        |rate: Option<f64>| rate.map_or_else(|| "–".to_owned(), |rate| format!("{rate:.0}/s"));
    let mut stream_lines = vec![Line::from(format!(
        "link     {}{}  {} frames  sonar {}",
        if view.link_connected { "up" } else { "DOWN" },
        if view.link_stale { ", STALE" } else { "" },
        rate(view.link_frames_per_s),
        rate(view.sonar_per_s),
    ))];
    for stream in &view.streams {
        let age = stream
            .age_s
            .map_or_else(|| "never".to_owned(), |age| format!("{age:.2} s ago"));
        stream_lines.push(Line::from(vec![
            Span::raw(format!("{:9}", stream.name)),
            Span::styled(
                format!("{:7}", format!("{:?}", stream.state).to_lowercase()),
                stream_style(stream.state),
            ),
            Span::raw(format!(
                " {} {age}, {} gaps",
                rate(stream.per_s),
                stream.gaps
            )),
        ]));
    }
    frame.render_widget(
        Paragraph::new(stream_lines).block(Block::bordered().title(" streams ")),
        streams_area,
    );

    let rows = view.schemas.iter().map(|schema| {
        let style = if schema.period_ms == 0 {
            Style::default().fg(Color::DarkGray)
        } else {
            Style::default()
        };
        Row::new(vec![
            schema.name.clone(),
            if schema.period_ms == 0 {
                "off".to_owned()
            } else {
                format!("{} ms", schema.period_ms)
            },
            schema.runs.to_string(),
            format!("{:.1} ms", schema.lateness_p99_ms),
        ])
        .style(style)
    });
    let table = Table::new(
        rows,
        [
            Constraint::Length(10),
            Constraint::Length(9),
            Constraint::Length(9),
            Constraint::Length(12),
        ],
    )
    .header(
        Row::new(["schema", "period", "runs", "late p99"])
            .style(Style::default().add_modifier(Modifier::BOLD)),
    )
    .block(Block::bordered().title(" period table "));
    frame.render_widget(table, middle);

    let lines: Vec<Line<'_>> = view
        .lines
        .iter()
        .map(|line| Line::from(line.as_str()))
        .collect();
    frame.render_widget(
        Paragraph::new(lines).block(Block::bordered().title(" warnings and answers ")),
        bottom,
    );
    let prompt = match editor.text() {
        Some(text) => format!(":{text}_"),
        None => {
            "`:` a command (goto X,Y · pause · resume · teleop · stop · help) · Ctrl-C ends the run"
                .to_owned()
        }
    };
    frame.render_widget(Paragraph::new(prompt), command);
}

#[cfg(test)]
mod tests {
    use super::*;
    use ratatui::Terminal;
    use ratatui::backend::TestBackend;

    fn known_view() -> ConsoleView {
        ConsoleView {
            at_s: 42.5,
            robot: "magellan-pro".to_owned(),
            battery_v: Some(22.1),
            thresholds: Some(BatteryThresholds::for_24_v()),
            brake_engaged: Some(true),
            streams: vec![StreamLine {
                name: "sonar",
                state: StreamState::Silent,
                age_s: Some(3.25),
                gaps: 2,
                per_s: Some(0.0),
            }],
            link_connected: true,
            link_stale: false,
            link_frames_per_s: Some(31.0),
            sonar_per_s: Some(12.0),
            mode: "goto:2,1".to_owned(),
            phase: Some(3),
            mode_since_s: 40.0,
            schemas: vec![
                SchemaLine {
                    name: "goalpoint".to_owned(),
                    period_ms: 500,
                    runs: 77,
                    lateness_p99_ms: 1.5,
                },
                SchemaLine {
                    name: "wander".to_owned(),
                    period_ms: 0,
                    runs: 9,
                    lateness_p99_ms: 0.0,
                },
            ],
            pose: (1.25, -0.5, 0.125),
            teleop: None,
            rings: Some(LandmarkView {
                known: 4,
                dropped: 4,
                sightings: 30,
                accepted: 21,
                corrections: 7,
                uncertainty: Some((0.12, 0.08, 0.031)),
            }),
            lines: vec!["WARN the sonar stream is silent".to_owned()],
        }
    }

    fn rendered(view: &ConsoleView, editor: &LineEditor) -> String {
        let mut terminal = Terminal::new(TestBackend::new(110, 32)).expect("a test backend");
        terminal
            .draw(|frame| draw(frame, view, editor))
            .expect("drawn");
        let buffer = terminal.backend().buffer();
        let width = buffer.area.width as usize;
        buffer
            .content
            .chunks(width)
            .map(|row| {
                row.iter()
                    .map(ratatui::buffer::Cell::symbol)
                    .collect::<String>()
            })
            .collect::<Vec<_>>()
            .join("\n")
    }

    #[test]
    fn a_known_state_shows_every_field() {
        let screen = rendered(&known_view(), &LineEditor::default());
        for expected in [
            "magellan-pro  at 42.5 s",
            "22.10 V",
            "ENGAGED",
            "goto:2,1 (phase 3) since 40.0 s",
            "x 1.25 m  y -0.50 m",
            "4 known, 4 dropped, seen 21/30, 7 corrections",
            "silent",
            "0/s 3.25 s ago, 2 gaps",
            "31/s frames",
            "goalpoint",
            "500 ms",
            "77",
            "1.5 ms",
            "off",
            "the sonar stream is silent",
            "teleop   none",
            "σ x 0.12 m  y 0.08 m  θ 0.031 rad",
        ] {
            assert!(
                screen.contains(expected),
                "`{expected}` missing from\n{screen}"
            );
        }
        let thresholds = BatteryThresholds::for_24_v();
        let word = if 22.1 <= thresholds.stop_v {
            "CRITICAL"
        } else if 22.1 <= thresholds.return_home_v {
            "LOW"
        } else if 22.1 <= thresholds.warn_v {
            "low"
        } else {
            "ok"
        };
        assert!(
            screen.contains(word),
            "the battery's word `{word}`:\n{screen}"
        );
    }

    #[test]
    fn the_command_line_edits_and_sends_a_line() {
        let mut editor = LineEditor::default();
        assert_eq!(
            editor.take(KeyCode::Char('x')),
            None,
            "closed: keys are not its"
        );
        editor.open();
        for character in "gotp".chars() {
            editor.take(KeyCode::Char(character));
        }
        editor.take(KeyCode::Backspace);
        for character in "o 2,1".chars() {
            editor.take(KeyCode::Char(character));
        }
        assert!(rendered(&known_view(), &editor).contains(":goto 2,1_"));
        assert_eq!(editor.take(KeyCode::Enter), Some("goto 2,1".to_owned()));
        assert!(!editor.is_open());
        editor.open();
        editor.take(KeyCode::Char('p'));
        assert_eq!(editor.take(KeyCode::Esc), None);
        assert!(!editor.is_open(), "Esc closes without sending");
    }
}
