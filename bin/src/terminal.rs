//! The terminal, while a run owns it (`--teleop keys`, `--console`): raw mode, the keys
//! read on a thread of their own, the console drawn on the same thread, and the terminal
//! left as it was found however the run ends (a panic included).
//!
//! Raw mode takes Ctrl-C from the kernel, so the thread raises SIGINT itself: a Ctrl-C
//! stops the run exactly as it does without a terminal UI (a second one quits at once).
//! While the console is up, log lines would tear its screen: [`LogWriter`] drops them
//! (the console shows the warnings itself, [`crate::console::Warnings`]); in raw mode
//! without the console it ends each line with a carriage return as well.

use crate::console::{self, ConsoleView};
use crate::teleop::{Direction, KeyMeaning, KeyPhase, KeyPress};
use ratatui::crossterm::event::{
    self, Event, KeyCode, KeyEvent, KeyEventKind, KeyModifiers, KeyboardEnhancementFlags,
    PopKeyboardEnhancementFlags, PushKeyboardEnhancementFlags,
};
use ratatui::crossterm::{cursor, execute, terminal};
use std::io::Write;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU8, Ordering};
use std::time::Duration;
use tokio::sync::{mpsc, watch};

/// What the terminal is doing, for [`LogWriter`]: 0 cooked, 1 raw, 2 the console.
static TERMINAL_MODE: AtomicU8 = AtomicU8::new(0);
const COOKED: u8 = 0;
const RAW: u8 = 1;
const CONSOLE: u8 = 2;

/// How often the thread looks for keys, and for a new view to draw.
const POLL: Duration = Duration::from_millis(20);

/// The log's writer: stderr as usual, carriage returns added in raw mode, nothing while
/// the console is up.
#[derive(Debug, Clone, Copy, Default)]
pub struct LogWriter;

impl<'a> tracing_subscriber::fmt::MakeWriter<'a> for LogWriter {
    type Writer = LogLine;

    fn make_writer(&'a self) -> Self::Writer {
        LogLine
    }
}

/// One log line on its way to stderr.
#[derive(Debug)]
pub struct LogLine;

impl Write for LogLine {
    fn write(&mut self, bytes: &[u8]) -> std::io::Result<usize> {
        match TERMINAL_MODE.load(Ordering::Relaxed) {
            CONSOLE => Ok(bytes.len()),
            RAW => {
                let text = String::from_utf8_lossy(bytes).replace('\n', "\r\n");
                std::io::stderr().write_all(text.as_bytes())?;
                Ok(bytes.len())
            }
            _ => std::io::stderr().write(bytes),
        }
    }

    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}

/// What the terminal's thread is asked to do.
pub struct TerminalPlan {
    /// Where key events go (`--teleop keys`); `None`: keys are not for teleop.
    pub keys: Option<mpsc::Sender<KeyPress>>,
    /// The console's views to draw and where its command lines go.
    pub console: Option<(watch::Receiver<ConsoleView>, mpsc::Sender<String>)>,
}

/// The terminal's thread; dropping it (or [`TerminalThread::finish`]) gives the terminal
/// back.
#[derive(Debug)]
pub struct TerminalThread {
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl TerminalThread {
    /// Takes the terminal: raw mode (and the alternate screen for the console), key
    /// releases asked for where the terminal can report them.
    ///
    /// # Errors
    /// Standard input or output is not a terminal, or the thread cannot start.
    pub fn start(plan: TerminalPlan) -> std::io::Result<Self> {
        use std::io::IsTerminal;
        if !std::io::stdin().is_terminal() || !std::io::stdout().is_terminal() {
            return Err(std::io::Error::other(
                "standard input and output must be a terminal",
            ));
        }
        let with_console = plan.console.is_some();
        terminal::enable_raw_mode()?;
        let releases =
            plan.keys.is_some() && terminal::supports_keyboard_enhancement().unwrap_or(false);
        if releases {
            let _ = execute!(
                std::io::stdout(),
                PushKeyboardEnhancementFlags(KeyboardEnhancementFlags::REPORT_EVENT_TYPES)
            );
        }
        if with_console {
            let _ = execute!(
                std::io::stdout(),
                terminal::EnterAlternateScreen,
                cursor::Hide
            );
        }
        TERMINAL_MODE.store(if with_console { CONSOLE } else { RAW }, Ordering::Relaxed);
        RELEASES_ASKED.store(releases, Ordering::Relaxed);
        install_restoring_panic_hook();
        let stop = Arc::new(AtomicBool::new(false));
        let thread = std::thread::Builder::new()
            .name("terminal".to_owned())
            .spawn({
                let stop = Arc::clone(&stop);
                move || serve(plan, &stop)
            });
        match thread {
            Ok(thread) => Ok(Self {
                stop,
                thread: Some(thread),
            }),
            Err(error) => {
                restore();
                Err(error)
            }
        }
    }

    /// True if the terminal reports key releases (so held keys are known).
    #[must_use]
    pub fn releases_known() -> bool {
        RELEASES_ASKED.load(Ordering::Relaxed)
    }

    /// Stops the thread and gives the terminal back.
    pub fn finish(mut self) {
        self.stop_and_join();
    }

    fn stop_and_join(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
        restore();
    }
}

impl Drop for TerminalThread {
    fn drop(&mut self) {
        self.stop_and_join();
    }
}

static RELEASES_ASKED: AtomicBool = AtomicBool::new(false);

/// The terminal as it was: keyboard flags popped, the main screen, the cursor, cooked
/// mode. Safe to call twice, and from anywhere (a panic, an exit at once); the terminal's
/// thread sees it and ends, so keys stop reaching teleop.
pub fn restore() {
    let mode = TERMINAL_MODE.swap(COOKED, Ordering::Relaxed);
    if mode == COOKED {
        return;
    }
    let mut out = std::io::stdout();
    if RELEASES_ASKED.swap(false, Ordering::Relaxed) {
        let _ = execute!(out, PopKeyboardEnhancementFlags);
    }
    if mode == CONSOLE {
        let _ = execute!(out, terminal::LeaveAlternateScreen, cursor::Show);
    }
    let _ = terminal::disable_raw_mode();
}

fn install_restoring_panic_hook() {
    static INSTALLED: std::sync::Once = std::sync::Once::new();
    INSTALLED.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            restore();
            previous(info);
        }));
    });
}

/// The thread: keys in, views out, until `stop`.
fn serve(plan: TerminalPlan, stop: &AtomicBool) {
    let TerminalPlan { keys, console } = plan;
    let mut screen = match &console {
        Some(_) => {
            match ratatui::Terminal::new(ratatui::backend::CrosstermBackend::new(std::io::stdout()))
            {
                Ok(screen) => Some(screen),
                Err(error) => {
                    tracing::error!(%error, "the console cannot draw");
                    None
                }
            }
        }
        None => None,
    };
    let (mut views, lines) = match console {
        Some((views, lines)) => (Some(views), Some(lines)),
        None => (None, None),
    };
    let mut editor = console::LineEditor::default();
    let mut redraw = true;
    // Cooked again (a panic's hook, an exit at once): the terminal is no longer ours.
    while !stop.load(Ordering::Relaxed) && TERMINAL_MODE.load(Ordering::Relaxed) != COOKED {
        match event::poll(POLL) {
            Ok(true) => match event::read() {
                Ok(Event::Key(key)) => {
                    redraw |= take_key(key, keys.as_ref(), lines.as_ref(), &mut editor);
                }
                Ok(Event::Resize(..)) => redraw = true,
                Ok(_) => {}
                // The terminal is gone: the key stream ends, the dead-man stops the robot.
                Err(_) => break,
            },
            Ok(false) => {}
            Err(_) => break,
        }
        if let (Some(screen), Some(views)) = (screen.as_mut(), views.as_mut()) {
            redraw |= views.has_changed().unwrap_or(false);
            if redraw {
                let view = views.borrow_and_update().clone();
                let _ = screen.draw(|frame| console::draw(frame, &view, &editor));
                redraw = false;
            }
        }
    }
    // Given back at once, so that Ctrl-C works again even while the run goes on (the
    // terminal's read failed); the keys' sender goes with this thread, and teleop stops.
    restore();
}

/// One key: Ctrl-C raises SIGINT; with the console, `:` opens its command line and the
/// line takes the keys until Enter or Esc; the rest go to teleop. True if the console
/// should be drawn again.
fn take_key(
    key: KeyEvent,
    keys: Option<&mpsc::Sender<KeyPress>>,
    lines: Option<&mpsc::Sender<String>>,
    editor: &mut console::LineEditor,
) -> bool {
    if key.code == KeyCode::Char('c') && key.modifiers.contains(KeyModifiers::CONTROL) {
        if key.kind == KeyEventKind::Press {
            interrupt_self();
        }
        return false;
    }
    if let Some(lines) = lines {
        if editor.is_open() {
            if key.kind == KeyEventKind::Release {
                // A key let go while typing is let go for teleop too.
                if let (Some(keys), Some(press)) = (keys, key_press(key)) {
                    let _ = keys.try_send(press);
                }
            } else if let Some(line) = editor.take(key.code)
                && lines.try_send(line).is_err()
            {
                crate::console::WARNINGS.push(
                    "console: the run is still busy with the last commands; this one was not sent"
                        .to_owned(),
                );
            }
            return true;
        }
        if key.code == KeyCode::Char(':') && key.kind == KeyEventKind::Press {
            // Typing is not driving: whatever is held stops.
            if let Some(keys) = keys {
                let _ = keys.try_send(KeyPress {
                    meaning: KeyMeaning::Halt,
                    phase: KeyPhase::Press,
                });
            }
            editor.open();
            return true;
        }
    }
    if let Some(keys) = keys
        && let Some(press) = key_press(key)
    {
        // Never wait on the run: a key the run has no room for is one a repeat sends again.
        let _ = keys.try_send(press);
    }
    false
}

/// What a key event means for teleop.
#[must_use]
pub fn key_press(key: KeyEvent) -> Option<KeyPress> {
    let meaning = match key.code {
        KeyCode::Up | KeyCode::Char('w' | 'W') => KeyMeaning::Drive(Direction::Forward),
        KeyCode::Down | KeyCode::Char('s' | 'S') => KeyMeaning::Drive(Direction::Back),
        KeyCode::Left | KeyCode::Char('a' | 'A') => KeyMeaning::Drive(Direction::Left),
        KeyCode::Right | KeyCode::Char('d' | 'D') => KeyMeaning::Drive(Direction::Right),
        KeyCode::Char(' ') => KeyMeaning::Halt,
        KeyCode::Char('+' | '=') => KeyMeaning::Faster,
        KeyCode::Char('-' | '_') => KeyMeaning::Slower,
        KeyCode::Char('t' | 'T') => KeyMeaning::Toggle,
        _ => return None,
    };
    let phase = match key.kind {
        KeyEventKind::Press => KeyPhase::Press,
        KeyEventKind::Repeat => KeyPhase::Repeat,
        KeyEventKind::Release => KeyPhase::Release,
    };
    Some(KeyPress { meaning, phase })
}

/// Ctrl-C in raw mode: the same signal the kernel would have sent.
fn interrupt_self() {
    #[cfg(unix)]
    {
        let _ =
            rustix::process::kill_process(rustix::process::getpid(), rustix::process::Signal::INT);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arrows_and_wasd_drive_and_other_keys_do_not() {
        let press = |code| key_press(KeyEvent::new(code, KeyModifiers::NONE));
        assert_eq!(
            press(KeyCode::Up).map(|press| press.meaning),
            Some(KeyMeaning::Drive(Direction::Forward))
        );
        assert_eq!(
            press(KeyCode::Char('d')).map(|press| press.meaning),
            Some(KeyMeaning::Drive(Direction::Right))
        );
        assert_eq!(press(KeyCode::Char('x')), None);
        let mut released = KeyEvent::new(KeyCode::Left, KeyModifiers::NONE);
        released.kind = KeyEventKind::Release;
        assert_eq!(
            key_press(released).map(|press| press.phase),
            Some(KeyPhase::Release)
        );
    }
}
