//! The flags every command that runs the layers shares (`mage sim`, `mage robot`,
//! `mage replay`), and what every such command does after its run: write the run
//! directory and `--summary-json`, and print the same report.

use crate::VizTarget;
use crate::run::RunResult;
use mage_robot::Pose2D;
use std::path::{Path, PathBuf};

/// The flags of a run: how the robot localizes, what its layers run, and where its
/// recordings and files go. `None` means the command's default (for `mage replay`: as
/// recorded).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct RunArgs {
    /// How the robot knows where it is: `off` (odometry alone), `truth` (the
    /// simulator's true pose, an oracle), or a landmark gain: `jump`, `const:KXY,KTHETA`
    /// (default: the paper's 0.3/0.1), `distance:NEAR..FAR`, `peraxis`, `growing`, `ekf`.
    #[arg(long, value_name = "MODE", value_parser = parse_localize)]
    pub localize: Option<crate::Localize>,
    /// The planner's mission: phases with lengths (s, m) or end conditions, e.g.
    /// `explore:10m,survey:1m,explore:4m`, `goto:X,Y`, `goto:node:N`, `goto:place:NAME`
    /// (with --map-in), `return-home`, `frontier[:10m]`; `on-fail:next|return-home|stop`
    /// says what follows a goal that fails (default `explore`).
    #[arg(long, value_name = "SPEC")]
    pub mission: Option<String>,
    /// Override schema periods in milliseconds (0 turns a schema off), e.g. `stalled=0`.
    #[arg(long, value_name = "NAME=MS,...", allow_hyphen_values = true)]
    pub periods: Option<String>,
    /// Record every reading and decision to this MCAP file (opens in Foxglove; `mage replay`).
    #[arg(long, value_name = "PATH")]
    pub mcap: Option<PathBuf>,
    /// How --mcap records the camera: `raw` (every frame as taken: replay is exact), `png`
    /// (lossless, smaller), `jpeg` (lossy, smallest), `every:N` (every Nth frame, raw) or
    /// `off`.
    #[arg(long, value_name = "HOW", default_value = "raw")]
    pub mcap_camera: crate::record::CameraRecording,
    /// Save a Rerun recording to this .rrd file.
    #[arg(long, value_name = "PATH", conflicts_with = "connect")]
    pub rrd: Option<PathBuf>,
    /// Stream to a running Rerun viewer (default rerun+http://127.0.0.1:9876/proxy).
    #[arg(long, value_name = "URL", num_args = 0..=1, default_missing_value = "")]
    pub connect: Option<String>,
    /// Start the `rerun` viewer found on PATH and stream to it.
    #[arg(long, conflicts_with_all = ["rrd", "connect"])]
    pub spawn: bool,
    /// Directory for the run's files (default: a new folder in runs/ named by the UTC time).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Also write summary.json here.
    #[arg(long, value_name = "PATH")]
    pub summary_json: Option<PathBuf>,
    /// The sonar's model in the evidence grid: `thrun` (constant empty evidence, the
    /// default) or `moravec` (the paper's). For `mage replay`: as recorded.
    #[arg(long, value_name = "MODEL", value_enum)]
    pub grid_model: Option<GridModel>,
    /// Start from the maps an earlier run left in this directory (its map.yaml, topo.json
    /// with named places, rings.json); `goto:place:NAME` then drives to a named node.
    #[arg(long, value_name = "DIR")]
    pub map_in: Option<PathBuf>,
    /// Drive by hand in the planner's teleop mode, with a dead-man: `keys` (arrows or
    /// WASD, space stops, `t` enters and leaves teleop) or `joystick` (the rFlex stick:
    /// the trigger drives and enters teleop, the second button leaves it). `mage sim`
    /// needs --realtime for it.
    #[arg(long, value_name = "INPUT", value_enum)]
    pub teleop: Option<crate::teleop::TeleopInput>,
    /// A live full-screen console: battery, brake, streams, mode, period table, pose,
    /// rings, warnings, and a command line (`:`) for the control socket's commands.
    #[arg(long)]
    pub console: bool,
}

/// `--grid-model`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum GridModel {
    /// Constant empty evidence before the echo (Thrun, Burgard and Fox 2005).
    Thrun,
    /// The paper's Moravec–Elfes profile.
    Moravec,
}

impl GridModel {
    /// The grid configuration `base` with this sonar model.
    #[must_use]
    pub fn apply(self, base: mage_grid::GridConfig) -> mage_grid::GridConfig {
        mage_grid::GridConfig {
            sonar: match self {
                Self::Thrun => mage_grid::BeamModel::sonar(),
                Self::Moravec => mage_grid::BeamModel::sonar_moravec(),
            },
            ..base
        }
    }
}

impl RunArgs {
    /// Where the view goes.
    #[must_use]
    pub fn viz(&self) -> VizTarget {
        VizTarget::from_flags(self.rrd.as_ref(), self.connect.as_ref(), self.spawn)
    }

    /// The mission, or `explore`.
    #[must_use]
    pub fn mission_or_explore(&self) -> String {
        self.mission.clone().unwrap_or_else(|| "explore".to_owned())
    }

    /// Makes the run directory before the run (`--out`, or a new folder in `runs/` named
    /// by the wall clock), so that a directory that cannot be made ends the program before
    /// the robot moves, and returns it with the operator's ways in: the control socket in
    /// it ([`crate::control`]).
    ///
    /// # Errors
    /// The directory cannot be made (exit code 2).
    pub fn start(&self) -> anyhow::Result<(PathBuf, crate::control::OperatorOptions)> {
        let runs = Path::new("runs");
        let made = match &self.out {
            Some(dir) => std::fs::create_dir_all(dir).map(|()| dir.clone()),
            None => crate::output::create_timestamped_run_dir(runs, crate::unix_seconds_now()),
        };
        let dir = made.map_err(|error| {
            let asked = self.out.as_deref().unwrap_or(runs);
            anyhow::anyhow!(
                "--out {}: cannot make the run directory: {error}",
                asked.display()
            )
        })?;
        if let Some(path) = &self.summary_json {
            // Opened, not truncated: a summary that cannot be written is found now, and
            // the one that is there stays until the run writes its own.
            let parent = path
                .parent()
                .filter(|parent| !parent.as_os_str().is_empty());
            let opened = parent
                .map_or(Ok(()), std::fs::create_dir_all)
                .and_then(|()| {
                    std::fs::OpenOptions::new()
                        .append(true)
                        .create(true)
                        .open(path)
                });
            if let Err(error) = opened {
                self.abandon(&dir);
                anyhow::bail!(
                    "--summary-json {}: cannot be written: {error}",
                    path.display()
                );
            }
        }
        let operator = crate::control::OperatorOptions {
            control: Some(dir.join(crate::control::SOCKET_NAME)),
            teleop: self.teleop,
            console: self.console,
        };
        Ok((dir, operator))
    }

    /// Takes back a run directory [`RunArgs::start`] made for a run that did not start
    /// (only if nothing was written in it), and the default `runs/` with it if it is
    /// empty then.
    pub fn abandon(&self, dir: &Path) {
        if let Some(path) = &self.summary_json
            && std::fs::metadata(path).is_ok_and(|meta| meta.len() == 0)
        {
            let _ = std::fs::remove_file(path);
        }
        if std::fs::remove_dir(dir).is_ok()
            && self.out.is_none()
            && let Some(parent) = dir.parent()
        {
            let _ = std::fs::remove_dir(parent);
        }
    }

    /// Writes the run directory `dir` and `--summary-json`, then prints the report.
    ///
    /// # Errors
    /// A file that could not be written, or the fault that ended the run early (exit code
    /// 1: the run itself is over, and what it did is written).
    pub fn finish(&self, command: &str, dir: &Path, result: &RunResult) -> anyhow::Result<()> {
        crate::output::write_run_dir(dir, result)
            .map_err(|error| anyhow::anyhow!("writing the run directory: {error}"))?;
        if let Some(path) = &self.summary_json {
            crate::output::write_summary(path, &result.summary)
                .map_err(|error| anyhow::anyhow!("writing --summary-json: {error}"))?;
        }
        report(command, result);
        println!("  files in {}", dir.display());
        if let Some(fault) = &result.fault {
            anyhow::bail!(
                "the run ended early: {fault} (what it did is in {})",
                dir.display()
            );
        }
        Ok(())
    }
}

/// The report every run prints: what ran and how fast, what it did, how it ended.
pub fn report(command: &str, result: &RunResult) {
    let summary = &result.summary;
    println!(
        "mage {command}: {} for {:.0} s (seed {}) in {:.2} wall s, {:.0}x real time",
        summary.world,
        summary.sim_seconds,
        summary.seed,
        summary.wall_seconds,
        summary.real_time_factor
    );
    let travelled = summary
        .distance_m
        .map(|distance_m| format!("travelled {distance_m:.1} m"))
        .or_else(|| {
            summary
                .odometry_distance_m
                .map(|distance_m| format!("odometry travelled {distance_m:.1} m"))
        })
        .unwrap_or_else(|| "did not move".to_owned());
    let contacts = summary
        .contacts
        .map(|contacts| format!(" with {contacts} contact(s)"))
        .unwrap_or_default();
    match (summary.pose_error_m, summary.heading_error_rad) {
        (Some(position), Some(heading)) => println!(
            "  {travelled}{contacts}; pose error final {:.2} m (rms {:.2}, max {:.2}), heading error final {:.3} rad",
            position.final_value, position.rms, position.max, heading.final_value
        ),
        _ => println!("  {travelled}; no truth to measure the estimate against"),
    }
    // A fleet: one line a robot (the rest of the report is robot 0's).
    for (index, robot) in summary.robots.iter().enumerate() {
        println!(
            "  robot {index}: travelled {:.1} m, {} contact(s), nearest another robot or person {}, pose error rms {}",
            robot.distance_m.unwrap_or(0.0),
            robot.contacts.unwrap_or(0),
            robot
                .closest_actor_m
                .map_or_else(|| "–".to_owned(), |gap| format!("{gap:.2} m")),
            robot
                .pose_error_m
                .map_or_else(|| "–".to_owned(), |error| format!("{:.2} m", error.rms)),
        );
    }
    if summary.mission.len() > 1 {
        for phase in &summary.mission {
            println!(
                "  phase {:12} {:7.1} s .. {:7.1} s  {}",
                phase.mode, phase.started_s, phase.ended_s, phase.outcome
            );
        }
    }
    summary.print_maps();
    if let Some(landmarks) = &summary.landmarks {
        println!(
            "  rings: {} dropped, {} sightings ({} accepted, {} rejected), {} corrections",
            landmarks.dropped,
            landmarks.sightings,
            landmarks.accepted,
            landmarks.rejected,
            landmarks.corrections
        );
    }
    if let Some(home) = &summary.return_home {
        let distance = home
            .final_distance_m
            .map(|distance_m| format!(", {distance_m:.2} m from the start"))
            .unwrap_or_default();
        println!(
            "  return home: {} after {:.0} s{distance}",
            if home.reached {
                "reached"
            } else {
                "not reached"
            },
            home.seconds,
        );
    }
    if summary.stuck_escapes > 0 {
        println!(
            "  the boredom schema escaped {} time(s)",
            summary.stuck_escapes
        );
    }
    if let Some(streams) = &summary.streams {
        let gaps: Vec<String> = streams
            .iter()
            .filter(|(_, stream)| stream.gaps > 0)
            .map(|(name, stream)| {
                format!(
                    "{name} {} time(s), longest {:.1} s",
                    stream.gaps, stream.longest_gap_s
                )
            })
            .collect();
        if !gaps.is_empty() {
            println!("  streams fell silent: {}", gaps.join("; "));
        }
    }
    if let Some(reactive) = &summary.reactive {
        let stops: Vec<String> = [
            (reactive.silent_stops, "a silent stream"),
            (reactive.blind_stops, "a stale link"),
        ]
        .iter()
        .filter(|(count, _)| *count > 0)
        .map(|(count, cause)| format!("{count} decision(s) for {cause}"))
        .collect();
        if !stops.is_empty() {
            println!(
                "  the reactive layer stopped the motors: {}",
                stops.join("; ")
            );
        }
        if reactive.unfollowed_faults > 0 {
            println!(
                "  the base did not follow the commanded motion {} time(s) (brake, motors?)",
                reactive.unfollowed_faults
            );
        }
    }
    if let Some(link) = &summary.base_link {
        println!(
            "  base link: frames ok {}, bad checksum {}, truncated {}, bad length {}, unknown {}, garbage bytes {}, reconnects {}",
            link.frames_ok,
            link.frames_bad_checksum,
            link.frames_truncated,
            link.frames_bad_length,
            link.frames_unknown,
            link.garbage_bytes,
            link.reconnects
        );
    }
}

/// `--localize`'s parser.
///
/// # Errors
/// The mode's own message.
pub fn parse_localize(text: &str) -> Result<crate::Localize, String> {
    crate::Localize::parse(text).map_err(|error| error.to_string())
}

/// `--start X,Y,THETA`.
///
/// # Errors
/// Names the part that is not a finite number.
pub fn parse_pose(text: &str) -> Result<Pose2D, String> {
    let parts: Vec<&str> = text.split(',').map(str::trim).collect();
    let [x, y, theta] = parts.as_slice() else {
        return Err(format!("expected X,Y,THETA (three numbers), got `{text}`"));
    };
    let number = |name: &str, value: &str| -> Result<f64, String> {
        value
            .parse::<f64>()
            .ok()
            .filter(|number| number.is_finite())
            .ok_or_else(|| format!("{name} must be a finite number, got `{value}`"))
    };
    Ok(Pose2D::new(
        number("X", x)?,
        number("Y", y)?,
        number("THETA", theta)?,
    ))
}

/// `--kidnap-at T:X,Y,THETA`: T in simulated seconds since the start (`120` or `120s`),
/// the pose in the map frame.
///
/// # Errors
/// Names the part that is missing or not a finite number.
pub fn parse_kidnap(text: &str) -> Result<mage_sim::Kidnap, String> {
    let Some((at, pose)) = text.split_once(':') else {
        return Err(format!(
            "expected T:X,Y,THETA (seconds, then the pose), got `{text}`"
        ));
    };
    let at_s = at
        .trim()
        .trim_end_matches('s')
        .parse::<f64>()
        .ok()
        .filter(|seconds| seconds.is_finite() && (0.0..=MAX_MINUTES * 60.0).contains(seconds))
        .ok_or_else(|| format!("T must be a number of seconds from 0 to a year, got `{at}`"))?;
    Ok(mage_sim::Kidnap {
        at: std::time::Duration::from_secs_f64(at_s),
        pose: parse_pose(pose)?,
    })
}

/// The longest run a command takes: a year of run time, far past any robot's battery,
/// and a bound that keeps every duration's arithmetic finite.
pub const MAX_MINUTES: f64 = 365.0 * 24.0 * 60.0;

/// `--minutes M`.
///
/// # Errors
/// Not a number, negative, or over [`MAX_MINUTES`].
pub fn parse_minutes(text: &str) -> Result<f64, String> {
    let minutes: f64 = text
        .parse()
        .map_err(|_| format!("expected a number of minutes, got `{text}`"))?;
    if !minutes.is_finite() || minutes < 0.0 {
        return Err(format!(
            "the duration must be zero or more minutes, got `{text}`"
        ));
    }
    if minutes > MAX_MINUTES {
        return Err(format!(
            "the duration must be at most {MAX_MINUTES} minutes (a year), got `{text}`"
        ));
    }
    Ok(minutes)
}
