//! The planner task: runs a mission phase by phase, acting only through the period table
//! and the goal.

use crate::mission::{Mission, Mode, OnFail, Phase, PhaseEnd};
use mage_robot::{RunClock, Stamp};
use mage_schema::{GoalRequest, MiddleSymbols, PeriodTable, RouteRequest, Waypoint, names};
use std::collections::VecDeque;
use std::time::Duration;
use tokio::sync::{mpsc, oneshot, watch};
use tokio_util::sync::CancellationToken;

/// How often the `survey` schema runs while the planner surveys: it only keeps the
/// head in its sweep, so once a second is plenty.
pub const SURVEY_HEAD_PERIOD_MS: u64 = 1000;

/// How the planner turns modes into period tables.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannerConfig {
    /// The periods of explore: the paper's table restricted to the schemas that exist,
    /// with the user's overrides. Its names are the schemas that exist; the planner never
    /// writes any other name.
    pub base_periods: PeriodTable,
    /// Where the run started, in the map frame: return-home's goal.
    pub home: Waypoint,
    /// The goalpoint period of goto and return-home when the base table has goalpoint
    /// off (the paper's table does: it only wandered).
    pub goalpoint_period_ms: u64,
    /// The landmark schema's period while surveying.
    pub survey_landmark_period_ms: u64,
    /// The frontier schema's period while exploring frontiers when the base table has it
    /// off (it does by default: the paper only wandered).
    pub frontier_period_ms: u64,
    /// A low battery inserts a return home, a critical one stops the robot; `None`: the
    /// battery is not watched.
    pub battery: Option<mage_robot::BatteryThresholds>,
    /// The teleop schema's period in teleop.
    pub teleop_period_ms: u64,
}

impl PlannerConfig {
    /// A configuration for the schemas in `base_periods`, starting at `home`.
    #[must_use]
    pub fn new(base_periods: PeriodTable, home: Waypoint) -> Self {
        Self {
            base_periods,
            home,
            goalpoint_period_ms: 500,
            survey_landmark_period_ms: 50,
            frontier_period_ms: 1000,
            battery: None,
            teleop_period_ms: mage_schema::TELEOP_PERIOD_MS,
        }
    }

    /// The period table of `mode`.
    ///
    /// - explore: the base table with goalpoint off;
    /// - survey: the motion schemas (wander, stalled, goalpoint) off, `lm` at
    ///   `survey_landmark_period_ms`, `survey` (the head's sweep) on, the rest as in the
    ///   base;
    /// - goto, return-home: wander off, goalpoint on, the rest (boredom escapes included)
    ///   as in the base;
    /// - frontier: as goto, with the `frontier` schema on to choose the goals;
    /// - teleop: the motion schemas off but `teleop`, at `teleop_period_ms`;
    /// - pause: every motion schema off.
    ///
    /// Every mode but teleop has `teleop` off.
    #[must_use]
    pub fn periods_for(&self, mode: &Mode) -> PeriodTable {
        let mut table = self.base_periods.clone();
        let mut set = |name: &str, period_ms: u64| {
            if table.contains(name) {
                table.set(name, period_ms);
            }
        };
        match mode {
            Mode::Explore => {
                set(names::GOALPOINT, 0);
                set(names::SURVEY, 0);
                set(names::FRONTIER, 0);
            }
            Mode::Survey => {
                for name in names::MOTION {
                    set(name, 0);
                }
                set(names::LANDMARK, self.survey_landmark_period_ms);
                set(names::SURVEY, SURVEY_HEAD_PERIOD_MS);
                set(names::FRONTIER, 0);
            }
            Mode::Goto(_) | Mode::GotoNode(_) | Mode::ReturnHome | Mode::Frontier => {
                let base_goalpoint_ms = self.base_periods.period_ms(names::GOALPOINT);
                let goalpoint_ms = if base_goalpoint_ms > 0 {
                    base_goalpoint_ms
                } else {
                    self.goalpoint_period_ms
                };
                set(names::WANDER, 0);
                set(names::SURVEY, 0);
                set(names::GOALPOINT, goalpoint_ms);
                let frontier_ms = match (mode, self.base_periods.period_ms(names::FRONTIER)) {
                    (Mode::Frontier, 0) => self.frontier_period_ms,
                    (Mode::Frontier, base_ms) => base_ms,
                    _ => 0,
                };
                set(names::FRONTIER, frontier_ms);
            }
            Mode::Teleop | Mode::Pause => {
                for name in names::MOTION {
                    set(name, 0);
                }
                set(names::SURVEY, 0);
                set(names::FRONTIER, 0);
                if *mode == Mode::Teleop {
                    set(names::TELEOP, self.teleop_period_ms);
                }
            }
        }
        if *mode != Mode::Teleop {
            set(names::TELEOP, 0);
        }
        table
    }

    fn goal_of(&self, mode: &Mode) -> Option<Waypoint> {
        match mode {
            Mode::Goto(point) => Some(*point),
            Mode::ReturnHome => Some(self.home),
            Mode::Explore
            | Mode::Survey
            | Mode::GotoNode(_)
            | Mode::Frontier
            | Mode::Teleop
            | Mode::Pause => None,
        }
    }

    /// Whether phase `number` in `mode` can be carried out by the schemas of the base
    /// table.
    fn check(&self, number: usize, mode: &Mode) -> Result<(), PlannerError> {
        let missing = |schema| PlannerError::MissingSchema {
            number,
            mode: mode.to_string(),
            schema,
        };
        if mode.has_goal() && !self.base_periods.contains(names::GOALPOINT) {
            return Err(missing(names::GOALPOINT));
        }
        let needs = match mode {
            Mode::GotoNode(_) => &[names::PATH][..],
            Mode::Frontier => &[names::PATH, names::MAP, names::FRONTIER][..],
            Mode::Teleop => &[names::TELEOP][..],
            _ => &[],
        };
        if let Some(schema) = needs
            .iter()
            .find(|schema| !self.base_periods.contains(schema))
        {
            return Err(missing(schema));
        }
        // A map that is there but switched off would leave the phase waiting for ever
        // for a route.
        if mode.needs_map() {
            for schema in [names::MAP, names::PATH] {
                if self.base_periods.contains(schema) && self.base_periods.period_ms(schema) == 0 {
                    return Err(PlannerError::SchemaOff {
                        number,
                        mode: mode.to_string(),
                        schema,
                    });
                }
            }
        }
        Ok(())
    }

    /// Goals go over the topological map when the path schema exists to plan them.
    fn route_of(&self, mode: &Mode) -> RouteRequest {
        let over_map = self.base_periods.contains(names::PATH);
        match mode {
            Mode::GotoNode(node) => RouteRequest::Node(*node),
            Mode::Frontier => RouteRequest::Frontier,
            Mode::Goto(_) | Mode::ReturnHome if over_map => RouteRequest::OverMap,
            _ => RouteRequest::Direct,
        }
    }
}

/// The channels the planner writes and reads. It holds no other handle on the robot.
#[derive(Debug)]
pub struct PlannerLinks {
    pub periods: watch::Sender<PeriodTable>,
    pub goals: watch::Sender<GoalRequest>,
    /// The middle layer's symbols (goal status).
    pub symbols: watch::Receiver<MiddleSymbols>,
    pub clock: RunClock,
}

/// A mission the schemas that exist cannot carry out.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PlannerError {
    #[error("phase {number} ({mode}) needs the `{schema}` schema, which this run does not have")]
    MissingSchema {
        number: usize,
        mode: String,
        schema: &'static str,
    },
    #[error(
        "phase {number} ({mode}) finds its way on the maps, but the period table turns `{schema}` off (--periods {schema}=0)"
    )]
    SchemaOff {
        number: usize,
        mode: String,
        schema: &'static str,
    },
}

/// What the operator asks of the running planner (`mage ctl`, the console).
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    /// Break into the mission: this mode now (a goal mode until it arrives or fails,
    /// any other until `Resume`), then the interrupted phase again for what was left
    /// of it. An interrupt of a teleop or pause phase replaces it.
    Interrupt(Mode),
    /// This mission in place of the current phase and the rest.
    Mission(Mission),
    /// Period overrides (`name=ms,...`) for the rest of the run, on top of every mode's
    /// table.
    Periods(String),
    /// End the teleop or pause phase in force.
    Resume,
    /// End the mission: every schema off.
    Stop,
}

/// A [`Command`] with where its answer goes: `Ok` with what was done, or `Err` with why
/// nothing was.
#[derive(Debug)]
pub struct CommandRequest {
    pub command: Command,
    pub reply: oneshot::Sender<Result<String, String>>,
}

/// What happened in one phase.
#[derive(Debug, Clone, PartialEq)]
pub struct PhaseRecord {
    pub mode: String,
    pub started_s: f64,
    pub ended_s: f64,
    /// "duration elapsed", "goal reached", "timed out", "run ended", "middle layer ended",
    /// or what the operator did: "interrupted", "replaced", "resumed", "stopped".
    pub outcome: String,
}

/// The mode in force, for the bin to log.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CurrentMode {
    /// The phase number, from 1; `None` before the mission and after it.
    pub phase_number: Option<usize>,
    /// The mode, as written in the mission; "idle" before it, "done" after it.
    pub mode: String,
    pub since: Stamp,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Outcome {
    DurationElapsed,
    GoalReached,
    /// Frontier exploration found nothing left to explore.
    Explored,
    TimedOut,
    Unreachable,
    RunEnded,
    MiddleLayerEnded,
    /// The battery fell under the return-home threshold.
    BatteryLow,
    /// The battery fell under the stop threshold.
    BatteryCritical,
    /// The operator broke into the phase; it goes on afterwards.
    Interrupted,
    /// The operator replaced the phase (a new mission, or an interrupt of a teleop or
    /// pause phase).
    Replaced,
    /// The operator resumed the mission.
    Resumed,
    /// The operator stopped the mission.
    Stopped,
}

impl Outcome {
    const fn describe(self) -> &'static str {
        match self {
            Self::DurationElapsed => "duration elapsed",
            Self::GoalReached => "goal reached",
            Self::Explored => "explored",
            Self::TimedOut => "timed out",
            Self::Unreachable => "unreachable",
            Self::RunEnded => "run ended",
            Self::MiddleLayerEnded => "middle layer ended",
            Self::BatteryLow => "battery low",
            Self::BatteryCritical => "battery critical",
            Self::Interrupted => "interrupted",
            Self::Replaced => "replaced",
            Self::Resumed => "resumed",
            Self::Stopped => "stopped",
        }
    }

    /// True if the mission cannot go on after this.
    const fn is_final(self) -> bool {
        matches!(
            self,
            Self::RunEnded | Self::MiddleLayerEnded | Self::BatteryCritical | Self::Stopped
        )
    }
}

/// The top layer: a purely symbolic state machine over the phases of a [`Mission`].
///
/// It never sends a motor command and never touches a driver: at each phase it writes the
/// mode's period table ([`PlannerConfig::periods_for`]) and goal, then waits for the
/// phase's end (its length, arrival, a timeout, or the run's end). After the last phase
/// it turns every schema off, withdraws the goal and returns, so that the bin can end
/// the run.
#[derive(Debug)]
pub struct Planner {
    mission: Mission,
    config: PlannerConfig,
    links: PlannerLinks,
    mode_sender: watch::Sender<CurrentMode>,
    commands: Option<mpsc::Receiver<CommandRequest>>,
    /// The operator's period overrides, in the order given.
    overrides: Vec<String>,
}

impl Planner {
    /// A planner for `mission`.
    ///
    /// # Errors
    /// A goto or return-home phase when the base table has no goalpoint schema.
    pub fn new(
        mission: Mission,
        config: PlannerConfig,
        links: PlannerLinks,
    ) -> Result<Self, PlannerError> {
        for (index, phase) in mission.phases.iter().enumerate() {
            config.check(index + 1, &phase.mode)?;
        }
        let (mode_sender, _) = watch::channel(CurrentMode {
            phase_number: None,
            mode: "idle".to_owned(),
            since: Stamp::ZERO,
        });
        Ok(Self {
            mission,
            config,
            links,
            mode_sender,
            commands: None,
            overrides: Vec::new(),
        })
    }

    /// Takes the operator's commands from `commands` while it runs, and, once the
    /// mission is done, waits for more of them rather than ending.
    #[must_use]
    pub fn with_commands(mut self, commands: mpsc::Receiver<CommandRequest>) -> Self {
        self.commands = Some(commands);
        self
    }

    /// The mode in force, as it changes.
    #[must_use]
    pub fn mode(&self) -> watch::Receiver<CurrentMode> {
        self.mode_sender.subscribe()
    }

    /// Runs the mission until its last phase ends or `shutdown` is cancelled, and returns
    /// what happened in each phase begun.
    ///
    /// With battery thresholds, the battery can end a phase: under `return_home_v` the
    /// phase ends ("battery low") and a return home is inserted in place of the rest of
    /// the mission (where the schemas for it exist); under `stop_v` the phase ends
    /// ("battery critical") and the mission with it: every schema off, so the robot
    /// stands still. Both are logged.
    ///
    /// With [`Planner::with_commands`], the operator's commands change the phases as
    /// they come (see [`Command`]), each answered on its own channel, and a planner whose
    /// mission is done waits for the next command (until `shutdown`, or `stop`) rather
    /// than returning.
    pub async fn run(mut self, shutdown: CancellationToken) -> Vec<PhaseRecord> {
        let mut records = Vec::with_capacity(self.mission.phases.len());
        let mut goal_id = self.links.goals.borrow().id;
        let mut phases: VecDeque<Phase> = std::mem::take(&mut self.mission.phases).into();
        let mut battery = BatteryWatch::default();
        let mut number = 0;
        'mission: loop {
            while let Some(phase) = phases.pop_front() {
                number += 1;
                let started = self.links.clock.now();
                let mode = phase.mode.to_string();
                goal_id += 1;
                let waypoints = self.config.goal_of(&phase.mode).into_iter().collect();
                self.links.goals.send_replace(GoalRequest {
                    id: goal_id,
                    waypoints,
                    route: self.config.route_of(&phase.mode),
                });
                self.links.periods.send_replace(self.table_for(&phase.mode));
                self.mode_sender.send_replace(CurrentMode {
                    phase_number: Some(number),
                    mode: mode.clone(),
                    since: started,
                });
                tracing::info!(phase = number, %mode, at_s = started.as_secs_f64(), "phase begins");

                let ended = self
                    .wait_for_end(&phase, started, goal_id, &mut battery, &shutdown)
                    .await;
                let ended_at = self.links.clock.now();
                let (outcome, operator) = match ended {
                    Ended::Outcome(outcome) => (outcome, None),
                    Ended::Operator(pending) => (pending.outcome(&phase), Some(pending)),
                };
                tracing::info!(
                    phase = number,
                    %mode,
                    at_s = ended_at.as_secs_f64(),
                    outcome = outcome.describe(),
                    "phase ends"
                );
                records.push(PhaseRecord {
                    mode,
                    started_s: started.as_secs_f64(),
                    ended_s: ended_at.as_secs_f64(),
                    outcome: outcome.describe().to_owned(),
                });
                if let Some(pending) = operator {
                    let rest = remainder(&phase, ended_at.saturating_sub(started));
                    pending.carry_out(&mut phases, rest);
                }
                self.follow(outcome, &phase, &mut phases);
                if outcome.is_final() && outcome != Outcome::BatteryCritical {
                    if outcome == Outcome::Stopped {
                        self.all_off(goal_id + 1);
                    }
                    return records;
                }
                if outcome == Outcome::BatteryCritical {
                    break 'mission;
                }
            }
            self.all_off(goal_id + 1);
            goal_id += 1;
            tracing::info!("mission complete");
            // The operator may still give the robot something to do.
            match self.wait_idle(&shutdown).await {
                Some(next) => phases = next,
                None => return records,
            }
        }
        self.all_off(goal_id + 1);
        records
    }

    /// Every schema off, the goal withdrawn, the mode "done".
    fn all_off(&self, goal_id: u64) {
        self.links.periods.send_modify(PeriodTable::turn_all_off);
        self.links.goals.send_replace(GoalRequest {
            id: goal_id,
            waypoints: Vec::new(),
            route: RouteRequest::Direct,
        });
        self.mode_sender.send_replace(CurrentMode {
            phase_number: None,
            mode: "done".to_owned(),
            since: self.links.clock.now(),
        });
    }

    /// What follows a phase that ended by itself: a return home on a low battery, the
    /// mission's on-fail policy after a failed goal.
    fn follow(&self, outcome: Outcome, phase: &Phase, phases: &mut VecDeque<Phase>) {
        match outcome {
            Outcome::BatteryLow => {
                phases.clear();
                if self.config.base_periods.contains(names::GOALPOINT) {
                    tracing::warn!(
                        "battery low: returning home, and the rest of the mission is dropped"
                    );
                    phases.push_back(Phase {
                        mode: Mode::ReturnHome,
                        end: PhaseEnd::Arrival { timeout: None },
                    });
                } else {
                    tracing::warn!(
                        "battery low, and no goalpoint schema to return home with: the mission ends"
                    );
                }
            }
            Outcome::BatteryCritical => {
                tracing::error!("battery critical: the robot stops for good");
            }
            Outcome::Unreachable | Outcome::TimedOut => match self.mission.on_fail {
                OnFail::Next => {}
                OnFail::ReturnHome => {
                    phases.clear();
                    if phase.mode != Mode::ReturnHome
                        && self.config.base_periods.contains(names::GOALPOINT)
                    {
                        tracing::warn!(mode = %phase.mode, "the goal failed: returning home (on-fail:return-home)");
                        phases.push_back(Phase {
                            mode: Mode::ReturnHome,
                            end: PhaseEnd::Arrival { timeout: None },
                        });
                    }
                }
                OnFail::Stop => {
                    tracing::warn!(mode = %phase.mode, "the goal failed: the mission ends (on-fail:stop)");
                    phases.clear();
                }
            },
            _ => {}
        }
    }

    /// The table of `mode` with the operator's overrides on top; pause and teleop keep
    /// the motion schemas they turn off off whatever the overrides say.
    fn table_for(&self, mode: &Mode) -> PeriodTable {
        let own = self.config.periods_for(mode);
        let mut table = own.clone();
        for spec in &self.overrides {
            // Checked against the base table when given; the names are all here.
            if let Err(error) = table.apply_overrides(spec) {
                tracing::warn!(%error, "an operator's period override no longer applies");
            }
        }
        // What pause and teleop turn off stays off, and teleop keeps the mode's own period
        // (the dead-man's 200 ms holds only at it; only teleop posts the operator's demand).
        let kept: &[&str] = if matches!(mode, Mode::Pause | Mode::Teleop) {
            &names::MOTION
        } else {
            &[names::TELEOP]
        };
        for name in kept {
            if own.contains(name) {
                table.set(name, own.period_ms(name));
            }
        }
        table
    }

    /// Waits for the operator after the mission: a new mission or an interrupt starts
    /// phases again; `None` at shutdown, on `stop`, or with no way for commands to come.
    async fn wait_idle(&mut self, shutdown: &CancellationToken) -> Option<VecDeque<Phase>> {
        self.commands.as_ref()?;
        loop {
            let request = tokio::select! {
                biased;
                () = shutdown.cancelled() => return None,
                request = next_command(self.commands.as_mut()) => request?,
            };
            let answer = match request.command {
                Command::Mission(mission) => self.checked_mission(mission).map(|mission| {
                    let answer = format!("mission of {} phase(s) begins", mission.phases.len());
                    (mission.phases.into(), answer)
                }),
                Command::Interrupt(mode) => self.checked(&mode).map(|()| {
                    let answer = format!("{mode} begins");
                    (VecDeque::from([interrupt_phase(mode)]), answer)
                }),
                Command::Periods(spec) => {
                    let answer = self.add_override(&spec);
                    let _ = request.reply.send(answer);
                    continue;
                }
                Command::Resume => Err("nothing to resume: the mission is done".to_owned()),
                Command::Stop => {
                    let _ = request.reply.send(Ok("stopped".to_owned()));
                    return None;
                }
            };
            match answer {
                Ok((phases, answer)) => {
                    let _ = request.reply.send(Ok(answer));
                    return Some(phases);
                }
                Err(error) => {
                    let _ = request.reply.send(Err(error));
                }
            }
        }
    }

    fn checked(&self, mode: &Mode) -> Result<(), String> {
        self.config
            .check(1, mode)
            .map_err(|error| error.to_string())
    }

    fn checked_mission(&self, mission: Mission) -> Result<Mission, String> {
        for (index, phase) in mission.phases.iter().enumerate() {
            self.config
                .check(index + 1, &phase.mode)
                .map_err(|error| error.to_string())?;
        }
        Ok(mission)
    }

    fn add_override(&mut self, spec: &str) -> Result<String, String> {
        let mut table = self.config.base_periods.clone();
        table
            .apply_overrides(spec)
            .map_err(|error| format!("periods: {error}"))?;
        self.overrides.push(spec.to_owned());
        Ok(format!("periods {spec} from now on"))
    }

    async fn wait_for_end(
        &mut self,
        phase: &Phase,
        started: Stamp,
        goal_id: u64,
        battery: &mut BatteryWatch,
        shutdown: &CancellationToken,
    ) -> Ended {
        let (deadline, on_deadline) = match phase.end {
            PhaseEnd::After(length) => (Some(started + length), Outcome::DurationElapsed),
            PhaseEnd::Arrival { timeout } => (timeout.map(|t| started + t), Outcome::TimedOut),
            PhaseEnd::RunEnd | PhaseEnd::UntilResumed => (None, Outcome::RunEnded),
        };
        let deadline = deadline.map(|stamp| self.links.clock.instant_of(stamp));
        let awaits_goal = phase.mode.has_goal() && phase.mode != Mode::Frontier;
        let awaits_explored = phase.mode == Mode::Frontier;
        let thresholds = self.config.battery;
        // Going home already, or driven by hand: only a critical battery ends the phase.
        let going_home = matches!(phase.mode, Mode::ReturnHome | Mode::Teleop);
        let mut battery_symbols = self.links.symbols.clone();
        let mut explored_symbols = self.links.symbols.clone();
        let mut symbols = self.links.symbols.clone();
        loop {
            let request = tokio::select! {
                biased;
                () = shutdown.cancelled() => return Ended::Outcome(Outcome::RunEnded),
                outcome = battery.next_crossing(&mut battery_symbols, thresholds, going_home), if thresholds.is_some() => return Ended::Outcome(outcome),
                finished = symbols.wait_for(|symbols| symbols.finished(goal_id)), if awaits_goal => {
                    return Ended::Outcome(match finished {
                        Ok(symbols) if symbols.reached(goal_id) => Outcome::GoalReached,
                        Ok(_) => Outcome::Unreachable,
                        Err(_) => Outcome::MiddleLayerEnded,
                    });
                }
                explored = explored_symbols.wait_for(|symbols| symbols.explored(goal_id)), if awaits_explored => {
                    return Ended::Outcome(match explored {
                        Ok(_) => Outcome::Explored,
                        Err(_) => Outcome::MiddleLayerEnded,
                    });
                }
                () = sleep_until_or_forever(deadline) => return Ended::Outcome(on_deadline),
                Some(request) = next_command(self.commands.as_mut()) => request,
            };
            let CommandRequest { command, reply } = request;
            let refusal = match command {
                Command::Periods(spec) => {
                    let answer = self.add_override(&spec);
                    if answer.is_ok() {
                        self.links.periods.send_replace(self.table_for(&phase.mode));
                    }
                    let _ = reply.send(answer);
                    continue;
                }
                Command::Resume if !matches!(phase.mode, Mode::Teleop | Mode::Pause) => {
                    format!("nothing to resume: the robot is in {}", phase.mode)
                }
                Command::Interrupt(mode) => match self.checked(&mode) {
                    Ok(()) => return Ended::Operator(Pending::Interrupt(mode, reply)),
                    Err(error) => error,
                },
                Command::Mission(mission) => match self.checked_mission(mission) {
                    Ok(mission) => return Ended::Operator(Pending::Mission(mission, reply)),
                    Err(error) => error,
                },
                Command::Resume => return Ended::Operator(Pending::Resume(reply)),
                Command::Stop => return Ended::Operator(Pending::Stop(reply)),
            };
            let _ = reply.send(Err(refusal));
        }
    }
}

/// How a phase ended.
enum Ended {
    Outcome(Outcome),
    /// An operator's command ended it; it is answered once the phase is recorded.
    Operator(Pending),
}

/// An operator's command that ends the phase in force.
enum Pending {
    Interrupt(Mode, oneshot::Sender<Result<String, String>>),
    Mission(Mission, oneshot::Sender<Result<String, String>>),
    Resume(oneshot::Sender<Result<String, String>>),
    Stop(oneshot::Sender<Result<String, String>>),
}

impl Pending {
    fn outcome(&self, phase: &Phase) -> Outcome {
        match self {
            Self::Interrupt(..) if phase.end == PhaseEnd::UntilResumed => Outcome::Replaced,
            Self::Interrupt(..) => Outcome::Interrupted,
            Self::Mission(..) => Outcome::Replaced,
            Self::Resume(_) => Outcome::Resumed,
            Self::Stop(_) => Outcome::Stopped,
        }
    }

    /// Changes the phases to come as the command says, `rest` being what is left of the
    /// phase it ended, and answers it.
    fn carry_out(self, phases: &mut VecDeque<Phase>, rest: Option<Phase>) {
        let (reply, answer) = match self {
            Self::Interrupt(mode, reply) => {
                let answer = match &rest {
                    Some(rest) => format!("{mode} begins, then {} again", rest.mode),
                    None => format!("{mode} begins"),
                };
                if let Some(rest) = rest {
                    phases.push_front(rest);
                }
                phases.push_front(interrupt_phase(mode));
                (reply, answer)
            }
            Self::Mission(mission, reply) => {
                phases.clear();
                let answer = format!("mission of {} phase(s) begins", mission.phases.len());
                phases.extend(mission.phases);
                (reply, answer)
            }
            Self::Resume(reply) => {
                let answer = phases.front().map_or_else(
                    || "resumed: the mission is done".to_owned(),
                    |next| format!("resumed: {}", next.mode),
                );
                (reply, answer)
            }
            Self::Stop(reply) => {
                phases.clear();
                (reply, "stopped".to_owned())
            }
        };
        let _ = reply.send(Ok(answer));
    }
}

/// A phase begun by the operator: a goal mode until it arrives or fails, any other
/// until resumed.
fn interrupt_phase(mode: Mode) -> Phase {
    Phase {
        mode,
        end: if mode.has_goal() && mode != Mode::Frontier {
            PhaseEnd::Arrival { timeout: None }
        } else {
            PhaseEnd::UntilResumed
        },
    }
}

/// What is left of `phase` after `elapsed`, to carry on with after an interrupt; `None`
/// if nothing is (its time is up, or it was itself the operator's).
fn remainder(phase: &Phase, elapsed: Duration) -> Option<Phase> {
    let end = match phase.end {
        PhaseEnd::After(length) => {
            PhaseEnd::After(Some(length.saturating_sub(elapsed)).filter(|left| !left.is_zero())?)
        }
        PhaseEnd::Arrival {
            timeout: Some(timeout),
        } => PhaseEnd::Arrival {
            timeout: Some(Some(timeout.saturating_sub(elapsed)).filter(|left| !left.is_zero())?),
        },
        PhaseEnd::Arrival { timeout: None } | PhaseEnd::RunEnd => phase.end,
        PhaseEnd::UntilResumed => return None,
    };
    Some(Phase {
        mode: phase.mode,
        end,
    })
}

/// The operator's next command; `None` (and pending for ever) with no channel or once
/// every sender is gone.
async fn next_command(
    commands: Option<&mut mpsc::Receiver<CommandRequest>>,
) -> Option<CommandRequest> {
    match commands {
        Some(commands) => commands.recv().await,
        None => std::future::pending().await,
    }
}

/// Which battery thresholds have been crossed.
#[derive(Debug, Default)]
struct BatteryWatch {
    warned: bool,
    low: bool,
}

impl BatteryWatch {
    /// Waits until the battery crosses the next threshold that ends a phase (warning on
    /// the way, once); pending for ever if the symbols close.
    async fn next_crossing(
        &mut self,
        symbols: &mut watch::Receiver<MiddleSymbols>,
        thresholds: Option<mage_robot::BatteryThresholds>,
        going_home: bool,
    ) -> Outcome {
        let Some(thresholds) = thresholds else {
            return std::future::pending().await;
        };
        loop {
            let voltage = {
                let Ok(symbols) = symbols
                    .wait_for(|symbols| symbols.battery_v.is_some())
                    .await
                else {
                    return std::future::pending().await;
                };
                symbols.battery_v.unwrap_or(f64::INFINITY)
            };
            if voltage <= thresholds.stop_v {
                return Outcome::BatteryCritical;
            }
            if voltage <= thresholds.return_home_v && !self.low && !going_home {
                self.low = true;
                self.warned = true;
                return Outcome::BatteryLow;
            }
            if voltage <= thresholds.warn_v && !self.warned {
                self.warned = true;
                tracing::warn!(voltage_v = voltage, "battery low");
            }
            symbols.borrow_and_update();
            if symbols.changed().await.is_err() {
                return std::future::pending().await;
            }
        }
    }
}

async fn sleep_until_or_forever(deadline: Option<tokio::time::Instant>) {
    match deadline {
        Some(deadline) => tokio::time::sleep_until(deadline).await,
        None => std::future::pending().await,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn existing() -> PlannerConfig {
        PlannerConfig::new(
            PeriodTable::paper_default().restricted_to(&[
                names::WANDER,
                names::STALLED,
                names::GOALPOINT,
            ]),
            Waypoint::new(0.0, 0.0),
        )
    }

    #[test]
    fn explore_runs_wander_and_boredom_at_the_papers_periods() {
        let table = existing().periods_for(&Mode::Explore);
        assert_eq!(
            table.iter().collect::<Vec<_>>(),
            [("goalpoint", 0), ("stalled", 2000), ("wander", 1000)]
        );
        let full = PlannerConfig::new(PeriodTable::paper_default(), Waypoint::default());
        assert_eq!(
            full.periods_for(&Mode::Explore),
            PeriodTable::paper_default()
        );
    }

    #[test]
    fn survey_stops_motion_and_looks_for_landmarks_when_it_can() {
        let table = existing().periods_for(&Mode::Survey);
        assert!(table.iter().all(|(_, period)| period == 0), "{table:?}");
        assert!(
            !table.contains(names::LANDMARK),
            "never names a schema that does not exist"
        );
        let full = PlannerConfig::new(PeriodTable::paper_default(), Waypoint::default());
        let table = full.periods_for(&Mode::Survey);
        assert_eq!(table.period_ms(names::LANDMARK), 50);
        assert_eq!(table.period_ms(names::MAP), 300);
        assert_eq!(table.period_ms(names::WANDER), 0);
    }

    #[test]
    fn goto_swaps_wander_for_goalpoint() {
        for mode in [Mode::Goto(Waypoint::new(1.0, 2.0)), Mode::ReturnHome] {
            let table = existing().periods_for(&mode);
            assert_eq!(table.period_ms(names::WANDER), 0);
            assert_eq!(table.period_ms(names::GOALPOINT), 500);
            assert_eq!(table.period_ms(names::STALLED), 2000);
        }
        let mut config = existing();
        config.base_periods.set(names::GOALPOINT, 200);
        assert_eq!(
            config
                .periods_for(&Mode::ReturnHome)
                .period_ms(names::GOALPOINT),
            200
        );
        assert_eq!(
            config
                .periods_for(&Mode::Explore)
                .period_ms(names::GOALPOINT),
            0
        );
    }

    /// A planner on the paper's table with the 24 V thresholds, and the sender of its
    /// symbols.
    fn battery_rig(
        mission: &str,
    ) -> (
        Planner,
        watch::Sender<MiddleSymbols>,
        watch::Receiver<PeriodTable>,
    ) {
        let (periods, periods_seen) = watch::channel(PeriodTable::new());
        let (goals, _) = watch::channel(GoalRequest::default());
        let (symbols_sender, symbols) = watch::channel(MiddleSymbols {
            battery_v: Some(24.0),
            ..MiddleSymbols::default()
        });
        let links = PlannerLinks {
            periods,
            goals,
            symbols,
            clock: RunClock::start(),
        };
        let mut config = PlannerConfig::new(PeriodTable::paper_default(), Waypoint::default());
        config.battery = Some(mage_robot::BatteryThresholds::for_24_v());
        let planner = Planner::new(Mission::parse(mission).expect("valid"), config, links)
            .expect("the schemas exist");
        (planner, symbols_sender, periods_seen)
    }

    fn battery(symbols: &watch::Sender<MiddleSymbols>, voltage_v: f64) {
        symbols.send_modify(|symbols| symbols.battery_v = Some(voltage_v));
    }

    #[tokio::test(start_paused = true)]
    async fn a_low_battery_ends_the_phase_and_inserts_a_return_home_in_place_of_the_rest() {
        let (planner, symbols, _) = battery_rig("explore:10m,survey:5m");
        let task = tokio::spawn(planner.run(CancellationToken::new()));
        tokio::time::sleep(std::time::Duration::from_secs(30)).await;
        battery(&symbols, 22.0);
        tokio::time::sleep(std::time::Duration::from_secs(30)).await;
        battery(&symbols, 21.4);
        tokio::time::sleep(std::time::Duration::from_secs(1)).await;
        // Home: the goal is reported reached.
        symbols.send_modify(|symbols| {
            symbols.goal_id = 2;
            symbols.goal_status = mage_schema::GoalStatus::Reached;
        });
        let records = task.await.expect("no panic");
        let summary: Vec<(&str, &str)> = records
            .iter()
            .map(|record| (record.mode.as_str(), record.outcome.as_str()))
            .collect();
        assert_eq!(
            summary,
            [("explore", "battery low"), ("return-home", "goal reached")]
        );
        assert!((records[0].ended_s - 60.0).abs() < 0.01, "{records:?}");
    }

    #[tokio::test(start_paused = true)]
    async fn a_critical_battery_stops_everything_even_on_the_way_home() {
        let (planner, symbols, periods) = battery_rig("explore");
        let task = tokio::spawn(planner.run(CancellationToken::new()));
        tokio::time::sleep(std::time::Duration::from_secs(5)).await;
        battery(&symbols, 21.0);
        tokio::time::sleep(std::time::Duration::from_secs(5)).await;
        battery(&symbols, 20.4);
        let records = task.await.expect("no panic");
        let outcomes: Vec<&str> = records
            .iter()
            .map(|record| record.outcome.as_str())
            .collect();
        assert_eq!(outcomes, ["battery low", "battery critical"]);
        assert_eq!(records[1].mode, "return-home");
        assert!(
            periods.borrow().iter().all(|(_, period_ms)| period_ms == 0),
            "every schema off"
        );
    }

    #[test]
    fn a_goal_mission_needs_the_goalpoint_schema() {
        let config = PlannerConfig::new(
            PeriodTable::paper_default().restricted_to(&[names::WANDER]),
            Waypoint::default(),
        );
        let mission = Mission::parse("explore:1m,return-home").expect("valid");
        let error = Planner::new(mission, config, links()).expect_err("no goalpoint");
        assert_eq!(
            error,
            PlannerError::MissingSchema {
                number: 2,
                mode: "return-home".into(),
                schema: "goalpoint"
            }
        );
    }

    fn links() -> PlannerLinks {
        let (periods, _) = watch::channel(PeriodTable::new());
        let (goals, _) = watch::channel(GoalRequest::default());
        let (_, symbols) = watch::channel(MiddleSymbols::default());
        PlannerLinks {
            periods,
            goals,
            symbols,
            clock: RunClock::start(),
        }
    }

    #[test]
    fn a_mission_that_finds_its_way_on_the_maps_is_refused_with_a_map_switched_off() {
        for (mission, off, number, mode) in [
            ("explore:1m,return-home", names::MAP, 2, "return-home"),
            ("goto:1,2", names::PATH, 1, "goto:1,2"),
            ("frontier:5m", names::MAP, 1, "frontier"),
        ] {
            let mut table = PeriodTable::paper_default();
            table.set(off, 0);
            let config = PlannerConfig::new(table, Waypoint::default());
            let error = Planner::new(Mission::parse(mission).expect("valid"), config, links())
                .expect_err("a map is off");
            assert_eq!(
                error,
                PlannerError::SchemaOff {
                    number,
                    mode: mode.into(),
                    schema: off
                },
                "{mission}"
            );
            assert!(error.to_string().contains(&format!("{off}=0")), "{error}");
        }
        // Explore and survey need no map, and the full table has everything frontier
        // exploration needs.
        let mut table = PeriodTable::paper_default();
        table.set(names::MAP, 0);
        let config = PlannerConfig::new(table, Waypoint::default());
        assert!(
            Planner::new(
                Mission::parse("explore:1m,survey:1m").expect("valid"),
                config,
                links()
            )
            .is_ok()
        );
        let config = PlannerConfig::new(PeriodTable::paper_default(), Waypoint::default());
        assert!(Planner::new(Mission::parse("frontier").expect("valid"), config, links()).is_ok());
        // Without the frontier schema, frontier exploration cannot be done at all.
        let table = PeriodTable::paper_default().restricted_to(&[
            names::WANDER,
            names::GOALPOINT,
            names::MAP,
            names::PATH,
        ]);
        let config = PlannerConfig::new(table, Waypoint::default());
        let error = Planner::new(Mission::parse("frontier").expect("valid"), config, links())
            .expect_err("no frontier schema");
        assert!(
            matches!(
                error,
                PlannerError::MissingSchema {
                    schema: "frontier",
                    ..
                }
            ),
            "{error}"
        );
    }

    #[test]
    fn frontier_exploration_turns_wander_off_and_the_frontier_schema_on() {
        let full = PlannerConfig::new(PeriodTable::paper_default(), Waypoint::default());
        let table = full.periods_for(&Mode::Frontier);
        assert_eq!(table.period_ms(names::WANDER), 0);
        assert_eq!(table.period_ms(names::FRONTIER), 1000);
        assert_eq!(table.period_ms(names::GOALPOINT), 500);
        assert_eq!(table.period_ms(names::MAP), 300);
        assert_eq!(
            full.periods_for(&Mode::Explore).period_ms(names::FRONTIER),
            0
        );
        assert_eq!(
            full.periods_for(&Mode::ReturnHome)
                .period_ms(names::FRONTIER),
            0
        );
        assert_eq!(full.route_of(&Mode::Frontier), RouteRequest::Frontier);
    }

    #[tokio::test(start_paused = true)]
    async fn a_frontier_phase_ends_explored_and_the_next_begins() {
        let (periods, _) = watch::channel(PeriodTable::new());
        let (goals, goal_requests) = watch::channel(GoalRequest::default());
        let (symbols_tx, symbols) = watch::channel(MiddleSymbols::default());
        let links = PlannerLinks {
            periods,
            goals,
            symbols,
            clock: RunClock::start(),
        };
        let config = PlannerConfig::new(PeriodTable::paper_default(), Waypoint::default());
        let mission = Mission::parse("frontier,survey:1s").expect("valid");
        let planner = Planner::new(mission, config, links).expect("valid");
        let run = tokio::spawn(planner.run(CancellationToken::new()));
        tokio::time::sleep(std::time::Duration::from_secs(5)).await;
        let id = goal_requests.borrow().id;
        assert_eq!(goal_requests.borrow().route, RouteRequest::Frontier);
        // A frontier reached is not the end of the phase.
        symbols_tx.send_replace(MiddleSymbols {
            goal_id: id,
            goal_status: mage_schema::GoalStatus::Reached,
            ..MiddleSymbols::default()
        });
        tokio::time::sleep(std::time::Duration::from_secs(5)).await;
        assert!(!run.is_finished());
        symbols_tx.send_replace(MiddleSymbols {
            goal_id: id,
            goal_status: mage_schema::GoalStatus::Explored,
            ..MiddleSymbols::default()
        });
        let records = run.await.expect("the planner ends");
        assert_eq!(records.len(), 2);
        assert_eq!(records[0].outcome, "explored");
        assert!((records[0].ended_s - 10.0).abs() < 0.01, "{records:?}");
        assert_eq!(records[1].outcome, "duration elapsed");
    }
}
