//! Teleoperation's inputs: the keys of the terminal (`--teleop keys`) and the rFlex
//! joystick (`--teleop joystick`), each turned into the [`TeleopDemand`] the teleop schema
//! posts, and into the planner's teleop mode.
//!
//! Neither drives the motors: the demand goes to the teleop schema, a motor schema like
//! the others, and the reactive layer under it still turns away from walls and stops short
//! of them. Both have a dead-man: a demand holds only while the input keeps confirming it
//! ([`mage_schema::TELEOP_DEADMAN`]).
//!
//! - **Keys.** Arrows or WASD: forward, back, turn left, turn right; space: stop; `+` and
//!   `-`: faster and slower; `t`: teleop on and off (off carries on with the mission where
//!   it was). Where the terminal reports key releases (the kitty keyboard protocol:
//!   kitty, foot, WezTerm, Ghostty, recent Alacritty), a held key holds its demand until
//!   it is released, and two keys combine (forward and left). Elsewhere a terminal sends
//!   a held key's repeats, and the demand holds from one repeat to the next: it stops
//!   within 200 ms of the last, and once at the start, between the press and the first
//!   repeat (the terminal's repeat delay, often 250–600 ms).
//! - **Joystick.** The rFlex on-board stick (rflex.md §3.3): while the trigger (button
//!   bit 0) is held, y drives and x turns, scaled to the profile's limits; pressing the
//!   trigger outside teleop enters it, the second button (bit 1) leaves it.

use mage_planner::{Command, CommandRequest, CurrentMode, Mode};
use mage_robot::{JoystickReading, RobotProfile, RobotState, RunClock, Stamp};
use mage_schema::TeleopDemand;
use std::collections::BTreeSet;
use std::time::Duration;
use tokio::sync::{mpsc, watch};
use tokio_util::sync::CancellationToken;

/// `--teleop`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum TeleopInput {
    /// The terminal's keys.
    Keys,
    /// The rFlex controller's joystick port.
    Joystick,
}

/// How often the rFlex driver asks for the joystick's state with `--teleop joystick`:
/// twice within the dead-man, so one lost reply does not stop the robot.
pub const JOYSTICK_PERIOD: Duration = Duration::from_millis(60);

/// How often a key demand is confirmed while keys are known held (release events).
pub const KEY_REFRESH: Duration = Duration::from_millis(50);

/// A direction a key asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Direction {
    Forward,
    Back,
    Left,
    Right,
}

/// What one key means.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KeyMeaning {
    Drive(Direction),
    /// Space: stop now.
    Halt,
    Faster,
    Slower,
    /// `t`: teleop on or off.
    Toggle,
}

/// How a key event came.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KeyPhase {
    Press,
    Repeat,
    Release,
}

/// The keys' state: which directions are held, and how fast a key drives.
#[derive(Debug, Clone, PartialEq)]
pub struct KeyTeleop {
    held: BTreeSet<Direction>,
    /// The fraction of the profile's limits a key asks for.
    speed_fraction: f64,
    max_translate_m_per_s: f64,
    max_rotate_rad_per_s: f64,
    /// The terminal reports releases, so held keys are known.
    releases_known: bool,
}

/// What the keys' state asks for after an event.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum KeyOutcome {
    Demand(TeleopDemand),
    Toggle,
    Nothing,
}

impl KeyTeleop {
    /// Speeds start at 40 % of `profile`'s limits; `releases_known` where the terminal
    /// reports key releases.
    #[must_use]
    pub fn new(profile: &RobotProfile, releases_known: bool) -> Self {
        Self {
            held: BTreeSet::new(),
            speed_fraction: 0.4,
            max_translate_m_per_s: profile.limits.max_translate_m_per_s,
            max_rotate_rad_per_s: profile.limits.max_rotate_rad_per_s,
            releases_known,
        }
    }

    /// The demand of the directions held, confirmed at `now`; an empty demand when none
    /// is.
    fn demand(&self, now: Stamp) -> TeleopDemand {
        if self.held.is_empty() {
            return TeleopDemand::default();
        }
        let axis = |plus, minus| {
            f64::from(u8::from(self.held.contains(&plus)))
                - f64::from(u8::from(self.held.contains(&minus)))
        };
        TeleopDemand::new(
            axis(Direction::Forward, Direction::Back)
                * self.speed_fraction
                * self.max_translate_m_per_s,
            axis(Direction::Left, Direction::Right)
                * self.speed_fraction
                * self.max_rotate_rad_per_s,
            now,
        )
    }

    /// Takes one key event at `now`.
    pub fn on_key(&mut self, meaning: KeyMeaning, phase: KeyPhase, now: Stamp) -> KeyOutcome {
        match (meaning, phase) {
            (KeyMeaning::Drive(direction), KeyPhase::Release) => {
                self.held.remove(&direction);
            }
            (KeyMeaning::Drive(direction), _) => {
                if !self.releases_known {
                    // Without releases a key is held only until another comes.
                    self.held.clear();
                }
                self.held.insert(direction);
            }
            (_, KeyPhase::Release) => return KeyOutcome::Nothing,
            (KeyMeaning::Halt, _) => self.held.clear(),
            (KeyMeaning::Faster, _) => {
                self.speed_fraction = (self.speed_fraction + 0.1).min(1.0);
            }
            (KeyMeaning::Slower, _) => {
                self.speed_fraction = (self.speed_fraction - 0.1).max(0.1);
            }
            (KeyMeaning::Toggle, KeyPhase::Press) => return KeyOutcome::Toggle,
            (KeyMeaning::Toggle, _) => return KeyOutcome::Nothing,
        }
        KeyOutcome::Demand(self.demand(now))
    }

    /// The demand confirmed again at `now`, while keys are known held; `None` otherwise
    /// (without releases, only a key's own repeats confirm it).
    #[must_use]
    pub fn refresh(&self, now: Stamp) -> Option<TeleopDemand> {
        (self.releases_known && !self.held.is_empty()).then(|| self.demand(now))
    }

    /// Forgets every held key (the terminal is gone).
    pub fn release_all(&mut self) {
        self.held.clear();
    }
}

/// What the joystick asks for: while the trigger is held, y drives and x turns, scaled to
/// the profile's limits; otherwise nothing.
#[must_use]
pub fn joystick_demand(reading: &JoystickReading, profile: &RobotProfile) -> TeleopDemand {
    if !reading.trigger_held() {
        return TeleopDemand::default();
    }
    let (forward, counter_clockwise) = reading.deflection(&profile.joystick);
    TeleopDemand::new(
        forward * profile.limits.max_translate_m_per_s,
        counter_clockwise * profile.limits.max_rotate_rad_per_s,
        reading.at,
    )
}

/// The second button leaves teleop.
const JOYSTICK_LEAVE_BIT: u8 = 1 << 1;

/// Asks the planner for `command`, logging its answer.
async fn ask(commands: &mpsc::Sender<CommandRequest>, command: Command) {
    match crate::control::ask(commands, command).await {
        Ok(answer) => tracing::info!("teleop: {answer}"),
        Err(refusal) => tracing::warn!("teleop: {refusal}"),
    }
}

/// True while the planner is in teleop.
fn in_teleop(mode: &watch::Receiver<CurrentMode>) -> bool {
    mode.borrow().mode == Mode::Teleop.to_string()
}

/// Enters teleop, or leaves it (`resume`), as the mode in force says.
pub async fn toggle(commands: mpsc::Sender<CommandRequest>, mode: watch::Receiver<CurrentMode>) {
    let command = if in_teleop(&mode) {
        Command::Resume
    } else {
        Command::Interrupt(Mode::Teleop)
    };
    ask(&commands, command).await;
}

/// The joystick's task: every new joystick reading of the state becomes the demand, and
/// its buttons enter and leave teleop, until `shutdown`.
pub async fn follow_joystick(
    mut state: watch::Receiver<RobotState>,
    profile: RobotProfile,
    demand: watch::Sender<TeleopDemand>,
    commands: mpsc::Sender<CommandRequest>,
    mode: watch::Receiver<CurrentMode>,
    shutdown: CancellationToken,
) {
    let mut last: Option<JoystickReading> = None;
    loop {
        tokio::select! {
            biased;
            () = shutdown.cancelled() => return,
            changed = state.changed() => if changed.is_err() { return },
        }
        let Some(reading) = state.borrow_and_update().joystick else {
            continue;
        };
        if last.is_some_and(|last| last.at == reading.at) {
            continue;
        }
        let pressed = |bit: u8, reading: &JoystickReading| reading.buttons & bit != 0;
        let was = |bit: u8| last.is_some_and(|last| pressed(bit, &last));
        let in_teleop = in_teleop(&mode);
        if reading.trigger_held() && !was(1) && !in_teleop {
            ask(&commands, Command::Interrupt(Mode::Teleop)).await;
        } else if pressed(JOYSTICK_LEAVE_BIT, &reading) && !was(JOYSTICK_LEAVE_BIT) && in_teleop {
            ask(&commands, Command::Resume).await;
        }
        demand.send_replace(joystick_demand(&reading, &profile));
        last = Some(reading);
    }
}

/// A key event as the terminal gives it, stamped by the run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KeyPress {
    pub meaning: KeyMeaning,
    pub phase: KeyPhase,
}

/// The keys' task: each key event, and every [`KEY_REFRESH`] while keys are held, sets
/// the demand; `t` enters and leaves teleop. When the key stream ends (the terminal is
/// gone) every key counts as released, and the dead-man stops the robot.
#[allow(clippy::too_many_arguments)]
pub async fn follow_keys(
    mut keys: mpsc::Receiver<KeyPress>,
    mut teleop: KeyTeleop,
    demand: watch::Sender<TeleopDemand>,
    commands: mpsc::Sender<CommandRequest>,
    mode: watch::Receiver<CurrentMode>,
    clock: RunClock,
    shutdown: CancellationToken,
) {
    let mut refresh = tokio::time::interval(KEY_REFRESH);
    refresh.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            biased;
            () = shutdown.cancelled() => return,
            key = keys.recv() => {
                let Some(key) = key else {
                    teleop.release_all();
                    demand.send_replace(TeleopDemand::default());
                    tracing::warn!("teleop: the terminal is gone; the robot stops");
                    return;
                };
                match teleop.on_key(key.meaning, key.phase, clock.now()) {
                    KeyOutcome::Demand(asked) => {
                        demand.send_replace(asked);
                    }
                    // Not waited on: keys (a release above all) keep coming meanwhile.
                    KeyOutcome::Toggle => {
                        tokio::spawn(toggle(commands.clone(), mode.clone()));
                    }
                    KeyOutcome::Nothing => {}
                }
            }
            _ = refresh.tick() => {
                if let Some(asked) = teleop.refresh(clock.now()) {
                    demand.send_replace(asked);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(ms: u64) -> Stamp {
        Duration::from_millis(ms)
    }

    fn demand_of(outcome: KeyOutcome) -> (f64, f64) {
        match outcome {
            KeyOutcome::Demand(demand) => (demand.translate_m_per_s, demand.rotate_rad_per_s),
            other => panic!("a demand, got {other:?}"),
        }
    }

    #[test]
    fn keys_with_releases_combine_and_hold_until_released() {
        let profile = RobotProfile::magellan_pro();
        let (v, w) = (
            0.4 * profile.limits.max_translate_m_per_s,
            0.4 * profile.limits.max_rotate_rad_per_s,
        );
        let mut keys = KeyTeleop::new(&profile, true);
        let forward = KeyMeaning::Drive(Direction::Forward);
        let left = KeyMeaning::Drive(Direction::Left);
        assert_eq!(
            demand_of(keys.on_key(forward, KeyPhase::Press, at(0))),
            (v, 0.0)
        );
        assert_eq!(
            demand_of(keys.on_key(left, KeyPhase::Press, at(10))),
            (v, w)
        );
        assert_eq!(
            keys.refresh(at(500)).map(|demand| demand.confirmed_at),
            Some(Some(at(500))),
            "held keys are confirmed without repeats"
        );
        assert_eq!(
            demand_of(keys.on_key(forward, KeyPhase::Release, at(600))),
            (0.0, w)
        );
        let released = keys.on_key(left, KeyPhase::Release, at(700));
        assert_eq!(released, KeyOutcome::Demand(TeleopDemand::default()));
        assert_eq!(
            keys.refresh(at(750)),
            None,
            "nothing held, nothing confirmed"
        );
    }

    #[test]
    fn keys_without_releases_hold_only_from_repeat_to_repeat() {
        let profile = RobotProfile::magellan_pro();
        let mut keys = KeyTeleop::new(&profile, false);
        let forward = KeyMeaning::Drive(Direction::Forward);
        let right = KeyMeaning::Drive(Direction::Right);
        keys.on_key(forward, KeyPhase::Press, at(0));
        assert_eq!(keys.refresh(at(40)), None, "only repeats confirm");
        let (v, w) = demand_of(keys.on_key(right, KeyPhase::Press, at(50)));
        assert_eq!(v, 0.0, "the last key alone");
        assert!(w < 0.0, "right turns clockwise (REP-103)");
        assert_eq!(
            keys.on_key(KeyMeaning::Toggle, KeyPhase::Press, at(60)),
            KeyOutcome::Toggle
        );
        keys.on_key(KeyMeaning::Faster, KeyPhase::Press, at(70));
        let (_, faster) = demand_of(keys.on_key(right, KeyPhase::Repeat, at(80)));
        assert!(faster < w, "faster: {faster} against {w}");
        assert_eq!(
            keys.on_key(KeyMeaning::Halt, KeyPhase::Press, at(90)),
            KeyOutcome::Demand(TeleopDemand::default())
        );
    }

    #[test]
    fn the_joystick_drives_only_with_the_trigger_held() {
        let profile = RobotProfile::magellan_pro();
        let mut reading = JoystickReading {
            x_raw: 50,
            y_raw: 200,
            buttons: 0,
            at: at(100),
        };
        assert_eq!(joystick_demand(&reading, &profile), TeleopDemand::default());
        reading.buttons = 1;
        let demand = joystick_demand(&reading, &profile);
        assert_eq!(
            demand.translate_m_per_s, profile.limits.max_translate_m_per_s,
            "past full scale: the limit"
        );
        let expected_rotate =
            0.5 * profile.joystick.rotation_sign * profile.limits.max_rotate_rad_per_s;
        assert!((demand.rotate_rad_per_s - expected_rotate).abs() < 1e-12);
        assert_eq!(demand.confirmed_at, Some(at(100)));
    }
}
