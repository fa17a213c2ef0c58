//! The control socket: goals, missions and period changes sent to a running robot.
//!
//! Every run that has a run directory listens on `control.sock` in it, a Unix socket
//! with owner-only permissions (no network listener). It takes one command a line and
//! answers each with one line of JSON, `{"ok":true,"answer":…}` or
//! `{"ok":false,"error":…}`; a malformed command is refused and changes nothing. `mage
//! ctl RUN_DIR COMMAND…` is its client, and the console's command line takes the same
//! commands ([`execute`]).
//!
//! | command | what it does |
//! |---|---|
//! | `goto X,Y` | drive to a point of the map frame, then carry on with the mission |
//! | `goto place:NAME`, `goto node:N` | the same, to a named place (`--map-in`) or a node |
//! | `return-home` | drive to where the run started, then carry on |
//! | `mission SPEC` | this mission (as `--mission`) in place of the rest |
//! | `periods NAME=MS,…` | period overrides for the rest of the run |
//! | `teleop`, `pause` | drive by hand, or stand still, until `resume` |
//! | `resume` | back to the mission where it was |
//! | `stop` | end the mission and the run (the files are written) |
//! | `status` | the mode in force and the pose estimate |
//! | `help` | this list |
//!
//! Only the planner acts on these: the socket hands it a [`Command`] and relays its
//! answer, so a command is carried out by the same means as the mission's own phases.

use crate::prior::PriorMap;
use mage_planner::{Command, CommandRequest, CurrentMode, Mission, Mode};
use mage_robot::RobotState;
use mage_schema::{MiddleSymbols, Waypoint};
use std::path::{Path, PathBuf};
use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader};
use tokio::net::{UnixListener, UnixStream};
use tokio::sync::{mpsc, oneshot, watch};
use tokio_util::sync::CancellationToken;

/// The socket's name in the run directory.
pub const SOCKET_NAME: &str = "control.sock";

/// The longest line a command may be; a longer one is refused whole.
pub const MAX_LINE_BYTES: usize = 1024;

/// How many connections are served at once; more wait to be accepted.
const MAX_CONNECTIONS: usize = 8;

const HELP: &str = "goto X,Y | goto place:NAME | goto node:N | return-home | mission SPEC | \
periods NAME=MS,... | teleop | pause | resume | stop | status | help";

/// The operator's ways into a run.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct OperatorOptions {
    /// Where the control socket listens; `None`: nowhere (a test's run).
    pub control: Option<PathBuf>,
    /// `--teleop`: the keys of the terminal, or the rFlex joystick.
    pub teleop: Option<crate::teleop::TeleopInput>,
    /// `--console`: the live console on the terminal.
    pub console: bool,
}

/// A line taken apart.
#[derive(Debug, Clone, PartialEq)]
pub enum Request {
    /// For the planner.
    Planner(Command),
    Status,
    Help,
}

/// Parses one command line; `prior` resolves `place:` names.
///
/// # Errors
/// What is wrong with the line, in one sentence.
pub fn parse(line: &str, prior: Option<&PriorMap>) -> Result<Request, String> {
    let line = line.trim();
    let (verb, argument) = match line.split_once(char::is_whitespace) {
        Some((verb, argument)) => (verb, argument.trim()),
        None => (line, ""),
    };
    let bare = |request: Request| {
        if argument.is_empty() {
            Ok(request)
        } else {
            Err(format!("`{verb}` takes nothing after it, got `{argument}`"))
        }
    };
    match verb {
        "" => Err(format!("an empty line (commands: {HELP})")),
        "goto" => parse_goto(argument, prior),
        "return-home" => bare(Request::Planner(Command::Interrupt(Mode::ReturnHome))),
        "teleop" => bare(Request::Planner(Command::Interrupt(Mode::Teleop))),
        "pause" => bare(Request::Planner(Command::Interrupt(Mode::Pause))),
        "resume" => bare(Request::Planner(Command::Resume)),
        "stop" => bare(Request::Planner(Command::Stop)),
        "status" => bare(Request::Status),
        "help" => bare(Request::Help),
        "mission" if argument.is_empty() => {
            Err("`mission` needs a mission, as in `mission explore:5m,return-home`".to_owned())
        }
        "mission" => {
            let resolved = crate::prior::resolve_places(argument, prior)
                .map_err(|error| place_error(&error))?;
            let mission = Mission::parse(&resolved).map_err(|error| format!("mission: {error}"))?;
            Ok(Request::Planner(Command::Mission(mission)))
        }
        "periods" if argument.is_empty() => {
            Err("`periods` needs NAME=MS,..., as in `periods wander=500`".to_owned())
        }
        "periods" => Ok(Request::Planner(Command::Periods(argument.to_owned()))),
        _ => Err(format!("unknown command `{verb}` (commands: {HELP})")),
    }
}

/// A place's error without the command-line flag it names (the socket has none).
fn place_error(error: &crate::prior::PriorError) -> String {
    error
        .to_string()
        .trim_start_matches("--mission: ")
        .to_owned()
}

fn parse_goto(argument: &str, prior: Option<&PriorMap>) -> Result<Request, String> {
    let goto = |mode| Ok(Request::Planner(Command::Interrupt(mode)));
    if let Some(name) = argument.strip_prefix("place:") {
        let node =
            crate::prior::place_node(name.trim(), prior).map_err(|error| place_error(&error))?;
        return goto(Mode::GotoNode(node));
    }
    if let Some(node) = argument.strip_prefix("node:") {
        return node.trim().parse().map_or_else(
            |_| Err(format!("`goto node:{node}`: a node is a number")),
            |node| goto(Mode::GotoNode(node)),
        );
    }
    let coordinates: Vec<&str> = argument.split(',').map(str::trim).collect();
    let number = |text: &str| text.parse::<f64>().ok().filter(|value| value.is_finite());
    match coordinates.as_slice() {
        [x, y] => match (number(x), number(y)) {
            (Some(x_m), Some(y_m)) => goto(Mode::Goto(Waypoint::new(x_m, y_m))),
            _ => Err(format!(
                "`goto {argument}`: X and Y must be finite numbers of metres"
            )),
        },
        _ => Err(format!(
            "`goto {argument}`: goto takes X,Y (metres, map frame), place:NAME or node:N"
        )),
    }
}

/// The line that asks for `command`, as [`parse`] reads it: what a recording keeps of
/// the operator's commands. `None` for an interrupt no input can ask for (explore, survey
/// or frontier as an interrupt).
#[must_use]
pub fn line_of(command: &Command) -> Option<String> {
    Some(match command {
        Command::Interrupt(Mode::Goto(point)) => format!("goto {},{}", point.x_m, point.y_m),
        Command::Interrupt(Mode::GotoNode(node)) => format!("goto node:{node}"),
        Command::Interrupt(Mode::ReturnHome) => "return-home".to_owned(),
        Command::Interrupt(Mode::Teleop) => "teleop".to_owned(),
        Command::Interrupt(Mode::Pause) => "pause".to_owned(),
        Command::Interrupt(Mode::Explore | Mode::Survey | Mode::Frontier) => return None,
        Command::Mission(mission) => format!("mission {mission}"),
        Command::Periods(spec) => format!("periods {spec}"),
        Command::Resume => "resume".to_owned(),
        Command::Stop => "stop".to_owned(),
    })
}

/// What the operator did, as a recording keeps it and a replay gives it again.
#[derive(Debug, Clone, PartialEq)]
pub enum OperatorInput {
    /// A command the planner took, as its line.
    Command(String),
    /// The teleop demand, whenever it changed.
    Teleop(mage_schema::TeleopDemand),
}

/// The operator's inputs of a recorded run, at their instants.
pub type OperatorScript = Vec<(mage_robot::Stamp, OperatorInput)>;

/// Gives `script` again at its instants: each command to the planner (a refusal is
/// logged), each teleop demand to the teleop schema; until `shutdown`.
pub async fn play_operator_script(
    script: OperatorScript,
    commands: mpsc::Sender<CommandRequest>,
    teleop: watch::Sender<mage_schema::TeleopDemand>,
    clock: mage_robot::RunClock,
    shutdown: CancellationToken,
) {
    for (at, input) in script {
        tokio::select! {
            biased;
            () = shutdown.cancelled() => return,
            () = tokio::time::sleep_until(clock.instant_of(at)) => {}
        }
        match input {
            OperatorInput::Teleop(demand) => {
                teleop.send_replace(demand);
            }
            OperatorInput::Command(line) => {
                let command = match parse(&line, None) {
                    Ok(Request::Planner(command)) => command,
                    Ok(_) => continue,
                    Err(error) => {
                        tracing::warn!(%line, %error, "replay: a recorded command does not parse");
                        continue;
                    }
                };
                if let Err(refusal) = ask(&commands, command).await {
                    tracing::warn!(%line, %refusal, "replay: the planner refused a recorded command");
                }
            }
        }
    }
}

/// What the socket and the console need of the run.
#[derive(Debug, Clone)]
pub struct ControlLinks {
    pub commands: mpsc::Sender<CommandRequest>,
    pub mode: watch::Receiver<CurrentMode>,
    pub state: watch::Receiver<RobotState>,
    pub symbols: watch::Receiver<MiddleSymbols>,
    /// Cancelled once a `stop` is taken: the run ends.
    pub end_run: CancellationToken,
    /// Resolves `place:` names.
    pub prior: Option<std::sync::Arc<PriorMap>>,
}

/// Carries out one command line and returns its answer, a line of JSON.
pub async fn execute(line: &str, links: &ControlLinks) -> String {
    let request = match parse(line, links.prior.as_deref()) {
        Ok(request) => request,
        Err(error) => return refusal(&error),
    };
    match request {
        Request::Help => taken(HELP),
        Request::Status => status(links),
        Request::Planner(command) => {
            let stopping = command == Command::Stop;
            match ask(&links.commands, command).await {
                Ok(answer) => {
                    if stopping {
                        links.end_run.cancel();
                    }
                    taken(&answer)
                }
                Err(error) => refusal(&error),
            }
        }
    }
}

/// Hands `command` to the planner and waits for its answer: `Ok` with what it did, `Err`
/// with why it did nothing (or that it has ended).
pub async fn ask(
    commands: &mpsc::Sender<CommandRequest>,
    command: Command,
) -> Result<String, String> {
    let ended = || "the planner has ended".to_owned();
    let (reply, answer) = oneshot::channel();
    commands
        .send(CommandRequest { command, reply })
        .await
        .map_err(|_| ended())?;
    answer.await.map_err(|_| ended())?
}

fn taken(answer: &str) -> String {
    serde_json::json!({ "ok": true, "answer": answer }).to_string()
}

fn refusal(error: &str) -> String {
    serde_json::json!({ "ok": false, "error": error }).to_string()
}

fn status(links: &ControlLinks) -> String {
    let mode = links.mode.borrow().clone();
    let pose = crate::run::estimate_now(&links.state, &links.symbols);
    let battery_v = links
        .state
        .borrow()
        .battery
        .map(|battery| battery.voltage_v);
    serde_json::json!({
        "ok": true,
        "answer": format!("{} since {:.1} s", mode.mode, mode.since.as_secs_f64()),
        "mode": mode.mode,
        "phase": mode.phase_number,
        "since_s": mode.since.as_secs_f64(),
        "pose": { "x_m": pose.x_m, "y_m": pose.y_m, "theta_rad": pose.theta_rad },
        "battery_v": battery_v,
    })
    .to_string()
}

/// The socket, bound and owner-only, served on a thread of its own
/// ([`ControlSocket::spawn`]): the run's runtime keeps no I/O driver (which would cost a
/// system call at every step of paused time) and never waits on a client.
#[derive(Debug)]
pub struct ControlSocket {
    listener: std::os::unix::net::UnixListener,
    path: PathBuf,
}

impl ControlSocket {
    /// Binds `path` (an old socket left by a run that died is replaced) and makes it
    /// owner-only.
    ///
    /// # Errors
    /// The socket cannot be made there (the directory, the path's length).
    pub fn bind(path: &Path) -> std::io::Result<Self> {
        use std::os::unix::fs::{FileTypeExt, PermissionsExt};
        if std::fs::symlink_metadata(path).is_ok_and(|meta| meta.file_type().is_socket()) {
            std::fs::remove_file(path)?;
        }
        let listener = std::os::unix::net::UnixListener::bind(path)?;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600))?;
        listener.set_nonblocking(true)?;
        Ok(Self {
            listener,
            path: path.to_owned(),
        })
    }

    /// Serves connections on a thread named `control` until `shutdown`; the socket is
    /// removed when it ends.
    ///
    /// # Errors
    /// The thread or its runtime cannot be made.
    pub fn spawn(
        self,
        links: ControlLinks,
        shutdown: CancellationToken,
    ) -> std::io::Result<std::thread::JoinHandle<()>> {
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_io()
            .build()?;
        std::thread::Builder::new()
            .name("control".to_owned())
            .spawn(move || runtime.block_on(self.serve(links, shutdown)))
    }

    async fn serve(self, links: ControlLinks, shutdown: CancellationToken) {
        let listener = match self.listener.try_clone().and_then(UnixListener::from_std) {
            Ok(listener) => listener,
            Err(error) => {
                tracing::error!(%error, "the control socket cannot be served");
                return;
            }
        };
        let slots = std::sync::Arc::new(tokio::sync::Semaphore::new(MAX_CONNECTIONS));
        loop {
            let permit = tokio::select! {
                biased;
                () = shutdown.cancelled() => break,
                permit = std::sync::Arc::clone(&slots).acquire_owned() => permit,
            };
            let Ok(permit) = permit else {
                break;
            };
            let stream = tokio::select! {
                biased;
                () = shutdown.cancelled() => break,
                accepted = listener.accept() => match accepted {
                    Ok((stream, _)) => stream,
                    Err(error) => {
                        tracing::warn!(%error, "control socket: a connection could not be accepted");
                        continue;
                    }
                },
            };
            let links = links.clone();
            let shutdown = shutdown.clone();
            tokio::spawn(async move {
                let _permit = permit;
                tokio::select! {
                    biased;
                    () = shutdown.cancelled() => {}
                    () = converse(stream, &links) => {}
                }
            });
        }
    }
}

impl Drop for ControlSocket {
    /// The socket goes with the run, however the run ends.
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

/// One client: a line in, an answer out, until it hangs up. A line without its newline
/// when the client hangs up is not a command.
async fn converse(stream: UnixStream, links: &ControlLinks) {
    let (reader, mut writer) = stream.into_split();
    let mut reader = BufReader::new(reader);
    loop {
        let answer = match read_line(&mut reader).await {
            Line::Text(line) => execute(&line, links).await,
            Line::TooLong => refusal(&format!(
                "a line longer than {MAX_LINE_BYTES} bytes, refused whole"
            )),
            Line::NotText => refusal("a line that is not UTF-8 text"),
            Line::Closed => return,
        };
        if writer
            .write_all(format!("{answer}\n").as_bytes())
            .await
            .is_err()
        {
            return;
        }
    }
}

enum Line {
    Text(String),
    TooLong,
    NotText,
    Closed,
}

/// The next line of at most [`MAX_LINE_BYTES`]; the rest of a longer one is read and
/// thrown away, never held.
async fn read_line(reader: &mut BufReader<tokio::net::unix::OwnedReadHalf>) -> Line {
    let mut line = Vec::new();
    let mut too_long = false;
    loop {
        let Ok(buffer) = reader.fill_buf().await else {
            return Line::Closed;
        };
        if buffer.is_empty() {
            return Line::Closed;
        }
        let (taken, ended) = match buffer.iter().position(|&byte| byte == b'\n') {
            Some(end) => (end + 1, true),
            None => (buffer.len(), false),
        };
        if !too_long {
            let body = &buffer[..if ended { taken - 1 } else { taken }];
            if line.len() + body.len() > MAX_LINE_BYTES {
                too_long = true;
                line = Vec::new();
            } else {
                line.extend_from_slice(body);
            }
        }
        reader.consume(taken);
        if ended {
            return if too_long {
                Line::TooLong
            } else {
                String::from_utf8(line).map_or(Line::NotText, Line::Text)
            };
        }
    }
}

/// `mage ctl RUN_DIR COMMAND…`: sends the command to the run's socket and returns its
/// answer and whether the command was taken.
///
/// # Errors
/// No run listens there.
pub fn client(run_dir: &Path, command: &str) -> Result<(String, bool), String> {
    use std::io::{BufRead, Write};
    let path = run_dir.join(SOCKET_NAME);
    let mut stream = std::os::unix::net::UnixStream::connect(&path).map_err(|error| {
        format!(
            "{}: no run listens there ({error}); is the run still going?",
            path.display()
        )
    })?;
    let line = command.replace('\n', " ");
    stream
        .write_all(format!("{line}\n").as_bytes())
        .map_err(|error| format!("{}: {error}", path.display()))?;
    let mut answer = String::new();
    std::io::BufReader::new(&stream)
        .read_line(&mut answer)
        .map_err(|error| format!("{}: {error}", path.display()))?;
    let answer = answer.trim_end().to_owned();
    if answer.is_empty() {
        return Err(format!(
            "{}: the run hung up without an answer",
            path.display()
        ));
    }
    let taken = serde_json::from_str::<serde_json::Value>(&answer)
        .ok()
        .and_then(|value| value.get("ok").and_then(serde_json::Value::as_bool))
        .unwrap_or(false);
    Ok((answer, taken))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_commands_line_parses_back_to_it() {
        for command in [
            Command::Interrupt(Mode::Goto(Waypoint::new(0.1, -2.5e-3))),
            Command::Interrupt(Mode::GotoNode(7)),
            Command::Interrupt(Mode::ReturnHome),
            Command::Interrupt(Mode::Teleop),
            Command::Interrupt(Mode::Pause),
            Command::Mission(
                Mission::parse("survey:12.5s,goto:1,2:1m,explore,on-fail:stop").expect("valid"),
            ),
            Command::Periods("wander=500".to_owned()),
            Command::Resume,
            Command::Stop,
        ] {
            let line = line_of(&command).expect("a line");
            assert_eq!(
                parse(&line, None),
                Ok(Request::Planner(command)),
                "`{line}`"
            );
        }
        assert_eq!(line_of(&Command::Interrupt(Mode::Explore)), None);
    }

    #[test]
    fn commands_parse_and_bad_ones_are_named() {
        assert_eq!(
            parse("goto 3, -1.5", None),
            Ok(Request::Planner(Command::Interrupt(Mode::Goto(
                Waypoint::new(3.0, -1.5)
            ))))
        );
        assert_eq!(
            parse("goto node:4", None),
            Ok(Request::Planner(Command::Interrupt(Mode::GotoNode(4))))
        );
        assert_eq!(
            parse("  pause ", None),
            Ok(Request::Planner(Command::Interrupt(Mode::Pause)))
        );
        assert_eq!(
            parse("periods wander=500,map=200", None),
            Ok(Request::Planner(Command::Periods(
                "wander=500,map=200".to_owned()
            )))
        );
        assert!(matches!(
            parse("mission explore:1m,return-home", None),
            Ok(Request::Planner(Command::Mission(mission))) if mission.phases.len() == 2
        ));
        for (line, named) in [
            ("", "empty"),
            ("fly 1,2", "unknown command `fly`"),
            ("goto 1", "goto takes X,Y"),
            ("goto 1,inf", "finite"),
            ("goto node:x", "a node is a number"),
            ("goto place:kitchen", "needs --map-in"),
            ("mission explore:10", "a duration needs a unit"),
            ("mission", "needs a mission"),
            ("periods", "needs NAME=MS"),
            ("stop now", "takes nothing after it"),
        ] {
            let error = parse(line, None).expect_err(line);
            assert!(error.contains(named), "`{line}`: {error}");
        }
    }
}
