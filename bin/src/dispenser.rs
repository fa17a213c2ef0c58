//! The ring dispensers a robot can have (`--dispenser`): the simulator's, an operator at
//! the terminal (`prompt`), or a mechanism on an rFlex digital output (`dio:ADDR[:BIT]`).
//! Each is a [`RingDispenser`]: it lays a ring for a request of `droplm` and says so in
//! the state vector, where `droplm` records it at the estimate of that moment.

use mage_rflex::{DioError, DioOutput, DioPulse};
use mage_robot::{DispenserLink, DriverError, RingDispenser};
use std::io::Write;
use std::time::Duration;
use tokio::sync::mpsc;

/// How long an operator has to confirm a drop before the request is cancelled.
pub const PROMPT_TIMEOUT: Duration = Duration::from_secs(60);

/// How long the dispenser's output is held on for one ring.
pub const DIO_PULSE_WIDTH: Duration = Duration::from_millis(250);

/// A `--dispenser` value.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DispenserChoice {
    /// The simulator's, which lays the ring at the robot's true centre.
    Sim,
    /// An operator drops the ring and confirms on standard input.
    Prompt,
    /// A pulse on an rFlex digital output.
    Dio(DioOutput),
    /// No dispenser: no rings are dropped.
    None,
}

/// A `--dispenser` value that cannot be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DispenserChoiceError {
    #[error("--dispenser {given}: unknown kind; known: sim, prompt, dio:ADDR[:BIT], none")]
    Unknown { given: String },
    #[error("--dispenser {given}: {reason}")]
    BadOutput { given: String, reason: String },
}

impl DispenserChoice {
    /// `sim`, `prompt`, `dio:ADDR[:BIT]` (address 0–255, decimal or 0x hex; bit 0–7) or
    /// `none`.
    ///
    /// # Errors
    /// An unknown kind, or a digital output that cannot be one.
    pub fn parse(text: &str) -> Result<Self, DispenserChoiceError> {
        match text.trim().to_ascii_lowercase().as_str() {
            "sim" => Ok(Self::Sim),
            "prompt" => Ok(Self::Prompt),
            "none" => Ok(Self::None),
            spec if spec.starts_with("dio:") => {
                DioOutput::parse(spec).map(Self::Dio).map_err(|error| {
                    DispenserChoiceError::BadOutput {
                        given: text.to_owned(),
                        reason: error.to_string(),
                    }
                })
            }
            _ => Err(DispenserChoiceError::Unknown {
                given: text.to_owned(),
            }),
        }
    }
}

/// What an operator's answer means.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Answer {
    Laid,
    Skipped,
    Unclear,
}

fn answer_of(line: &str) -> Answer {
    match line.trim().to_ascii_lowercase().as_str() {
        "" | "y" | "yes" | "ok" | "done" => Answer::Laid,
        "n" | "no" | "skip" => Answer::Skipped,
        _ => Answer::Unclear,
    }
}

/// An operator drops each ring by hand, as the paper's experimenters did: the request is
/// logged, printed and rung on the terminal bell; a line on standard input (Enter, `y`)
/// confirms it and the ring is recorded where the robot believes it is then; `n` skips
/// it; no answer within the timeout cancels it, logged.
pub struct PromptDispenser {
    lines: mpsc::Receiver<String>,
    prompt: Box<dyn Write + Send>,
    timeout: Duration,
}

impl std::fmt::Debug for PromptDispenser {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        formatter
            .debug_struct("PromptDispenser")
            .field("timeout", &self.timeout)
            .finish_non_exhaustive()
    }
}

impl PromptDispenser {
    /// A prompt that reads the operator's answers from `lines` and writes its requests to
    /// `prompt`.
    #[must_use]
    pub fn new(
        lines: mpsc::Receiver<String>,
        prompt: Box<dyn Write + Send>,
        timeout: Duration,
    ) -> Self {
        Self {
            lines,
            prompt,
            timeout,
        }
    }

    /// The terminal's: standard input read by a thread of its own (reading blocks), the
    /// requests on standard error.
    ///
    /// # Errors
    /// No thread could be started.
    pub fn on_terminal(timeout: Duration) -> std::io::Result<Self> {
        let (sender, lines) = mpsc::channel(16);
        std::thread::Builder::new()
            .name("dispenser-prompt".to_owned())
            .spawn(move || {
                for line in std::io::stdin().lines() {
                    let Ok(line) = line else { return };
                    if sender.blocking_send(line).is_err() {
                        return;
                    }
                }
            })?;
        Ok(Self::new(lines, Box::new(std::io::stderr()), timeout))
    }

    fn say(&mut self, text: &str) {
        // The prompt is for a person; a terminal that is gone loses nothing recorded.
        let _ = writeln!(self.prompt, "{text}");
        let _ = self.prompt.flush();
    }
}

impl RingDispenser for PromptDispenser {
    async fn run(mut self, mut link: DispenserLink) -> Result<(), DriverError> {
        link.state
            .send_modify(|state| state.dispenser_ready(link.clock.now()));
        while link.next_request().await.is_some() {
            // Lines typed before the request answer nothing.
            while self.lines.try_recv().is_ok() {}
            let seconds = self.timeout.as_secs();
            tracing::warn!("ring dispenser: drop a ring under the robot now");
            self.say(&format!(
                "\x07ring: drop a ring under the robot's centre now, then press Enter (n skips; {seconds} s)"
            ));
            let deadline = tokio::time::sleep(self.timeout);
            tokio::pin!(deadline);
            let laid = loop {
                let line = tokio::select! {
                    biased;
                    () = link.shutdown.cancelled() => {
                        link.state.send_modify(|state| state.ring_cancelled(link.clock.now()));
                        return Ok(());
                    }
                    () = &mut deadline => Some(String::from("n")),
                    line = self.lines.recv() => line,
                };
                let Some(line) = line else {
                    // Standard input is closed: nobody can confirm a ring any more, so the
                    // dispenser is gone rather than asking for ever.
                    link.state
                        .send_modify(|state| state.ring_cancelled(link.clock.now()));
                    tracing::warn!(
                        "ring dispenser: standard input is closed, so no operator can confirm a ring; no more rings"
                    );
                    self.say("ring: standard input is closed; no more ring requests");
                    return Ok(());
                };
                match answer_of(&line) {
                    Answer::Laid => break true,
                    Answer::Skipped => break false,
                    Answer::Unclear => self.say("ring: press Enter once it lies, or type n"),
                }
            };
            let now = link.clock.now();
            if laid {
                link.state.send_modify(|state| state.ring_laid(now));
                tracing::info!("ring dispenser: the operator laid a ring");
                self.say("ring: recorded");
            } else {
                link.state.send_modify(|state| state.ring_cancelled(now));
                tracing::warn!("ring dispenser: the request was not confirmed; cancelled");
                self.say("ring: request cancelled");
            }
        }
        Ok(())
    }
}

/// A ring dispenser wired to an rFlex digital output: each ring is one pulse on it,
/// which the rFlex driver sends as the protocol's DIO set command.
#[derive(Debug)]
pub struct DioDispenser {
    output: DioOutput,
    pulses: mpsc::Sender<DioPulse>,
    width: Duration,
}

impl DioDispenser {
    /// A dispenser on `output`, pulsed through the rFlex driver's `pulses` receiver.
    #[must_use]
    pub fn new(output: DioOutput, pulses: mpsc::Sender<DioPulse>, width: Duration) -> Self {
        Self {
            output,
            pulses,
            width,
        }
    }
}

impl RingDispenser for DioDispenser {
    async fn run(self, mut link: DispenserLink) -> Result<(), DriverError> {
        link.state
            .send_modify(|state| state.dispenser_ready(link.clock.now()));
        while link.next_request().await.is_some() {
            let (pulse, written) = DioPulse::of(self.output, self.width);
            let outcome = match self.pulses.send(pulse).await {
                Ok(()) => written.await.unwrap_or(Err(DioError::LinkDown)),
                Err(_) => Err(DioError::LinkDown),
            };
            match outcome {
                // The ring falls when the output goes on: that moment's odometry.
                Ok(_) => link
                    .state
                    .send_modify(|state| state.ring_laid(link.clock.now())),
                Err(error) => {
                    tracing::warn!(%error, "ring dispenser: the pulse was not sent; cancelled");
                    link.state
                        .send_modify(|state| state.ring_cancelled(link.clock.now()));
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mage_robot::{Pose2D, RingDrop, RobotState, RunClock};
    use std::sync::{Arc, Mutex};
    use tokio::sync::watch;
    use tokio_util::sync::CancellationToken;

    #[test]
    fn dispenser_choices_are_read_and_bad_ones_named() {
        assert_eq!(
            DispenserChoice::parse("prompt"),
            Ok(DispenserChoice::Prompt)
        );
        assert_eq!(DispenserChoice::parse("sim"), Ok(DispenserChoice::Sim));
        assert!(matches!(
            DispenserChoice::parse("dio:0x50:2"),
            Ok(DispenserChoice::Dio(output)) if output.address == 0x50 && output.mask() == 0b100
        ));
        let unknown = DispenserChoice::parse("catapult").unwrap_err().to_string();
        assert!(unknown.contains("catapult"), "{unknown}");
        let bad = DispenserChoice::parse("dio:0x50:9")
            .unwrap_err()
            .to_string();
        assert!(bad.contains("dio:0x50:9"), "{bad}");
    }

    /// What a prompt wrote, shared with the test.
    #[derive(Clone, Default)]
    struct Written(Arc<Mutex<Vec<u8>>>);

    impl Write for Written {
        fn write(&mut self, bytes: &[u8]) -> std::io::Result<usize> {
            self.0
                .lock()
                .map_err(|_| std::io::Error::other("poisoned"))?
                .extend_from_slice(bytes);
            Ok(bytes.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    fn request() -> RingDrop {
        RingDrop {
            estimated_in_map: Pose2D::identity(),
            requested_at: Duration::ZERO,
        }
    }

    #[tokio::test(start_paused = true)]
    async fn the_prompt_records_a_confirmed_ring_and_cancels_an_unanswered_one() {
        let (lines_tx, lines) = mpsc::channel(4);
        let written = Written::default();
        let dispenser = PromptDispenser::new(lines, Box::new(written.clone()), PROMPT_TIMEOUT);
        let (state, state_rx) = watch::channel(RobotState::default());
        let (requests_tx, requests) = mpsc::channel(4);
        let shutdown = CancellationToken::new();
        let clock = RunClock::start();
        let task = tokio::spawn(dispenser.run(DispenserLink {
            state,
            requests,
            clock,
            shutdown: shutdown.clone(),
        }));
        // An Enter typed before any request confirms nothing.
        lines_tx.send(String::new()).await.unwrap();
        tokio::time::sleep(Duration::from_secs(1)).await;
        requests_tx.send(request()).await.unwrap();
        tokio::time::sleep(Duration::from_secs(5)).await;
        assert_eq!(
            state_rx.borrow().dispenser.unwrap().laid,
            0,
            "not yet confirmed"
        );
        lines_tx.send("what?".to_owned()).await.unwrap();
        tokio::time::sleep(Duration::from_secs(1)).await;
        lines_tx.send(String::new()).await.unwrap();
        tokio::time::sleep(Duration::from_millis(10)).await;
        let report = state_rx.borrow().dispenser.unwrap();
        assert_eq!((report.laid, report.cancelled), (1, 0));
        assert_eq!(report.last_laid.unwrap().stamp, Duration::from_secs(7));
        // Nobody answers the second: cancelled when its minute is up, not before.
        requests_tx.send(request()).await.unwrap();
        tokio::time::sleep(PROMPT_TIMEOUT - Duration::from_secs(1)).await;
        assert_eq!(state_rx.borrow().dispenser.unwrap().cancelled, 0);
        tokio::time::sleep(Duration::from_secs(2)).await;
        let report = state_rx.borrow().dispenser.unwrap();
        assert_eq!((report.laid, report.cancelled), (1, 1));
        let text = String::from_utf8(written.0.lock().unwrap().clone()).unwrap();
        assert_eq!(
            text.matches('\x07').count(),
            2,
            "the bell rings per request: {text}"
        );
        assert!(text.contains("cancelled"), "{text}");
        shutdown.cancel();
        assert_eq!(task.await.unwrap(), Ok(()));
    }

    #[tokio::test(start_paused = true)]
    async fn a_prompt_whose_input_closes_gives_up_instead_of_asking_for_ever() {
        let (lines_tx, lines) = mpsc::channel(4);
        let dispenser = PromptDispenser::new(lines, Box::new(Written::default()), PROMPT_TIMEOUT);
        let (state, state_rx) = watch::channel(RobotState::default());
        let (requests_tx, requests) = mpsc::channel(4);
        let task = tokio::spawn(dispenser.run(DispenserLink {
            state,
            requests,
            clock: RunClock::start(),
            shutdown: CancellationToken::new(),
        }));
        requests_tx.send(request()).await.unwrap();
        tokio::time::sleep(Duration::from_secs(1)).await;
        drop(lines_tx);
        assert_eq!(task.await.unwrap(), Ok(()), "it ends by itself");
        assert_eq!(state_rx.borrow().dispenser.unwrap().cancelled, 1);
        assert!(
            requests_tx.send(request()).await.is_err(),
            "nobody asks it again"
        );
    }

    #[tokio::test(start_paused = true)]
    async fn a_dio_dispenser_lays_a_ring_per_pulse_written_and_cancels_one_that_is_not() {
        let output = DioOutput::parse("dio:0x50:1").unwrap();
        let (pulses_tx, mut pulses) = mpsc::channel(4);
        let dispenser = DioDispenser::new(output, pulses_tx, DIO_PULSE_WIDTH);
        let (state, state_rx) = watch::channel(RobotState::default());
        let (requests_tx, requests) = mpsc::channel(4);
        let shutdown = CancellationToken::new();
        let task = tokio::spawn(dispenser.run(DispenserLink {
            state,
            requests,
            clock: RunClock::start(),
            shutdown: shutdown.clone(),
        }));
        requests_tx.send(request()).await.unwrap();
        let pulse = pulses.recv().await.unwrap();
        assert_eq!((pulse.address, pulse.mask), (0x50, 0b10));
        assert_eq!(pulse.width, DIO_PULSE_WIDTH);
        let _ = pulse.done.unwrap().send(Ok(Duration::ZERO));
        tokio::time::sleep(Duration::from_millis(1)).await;
        assert_eq!(state_rx.borrow().dispenser.unwrap().laid, 1);
        requests_tx.send(request()).await.unwrap();
        let pulse = pulses.recv().await.unwrap();
        let _ = pulse.done.unwrap().send(Err(DioError::LinkDown));
        tokio::time::sleep(Duration::from_millis(1)).await;
        let report = state_rx.borrow().dispenser.unwrap();
        assert_eq!((report.laid, report.cancelled), (1, 1));
        shutdown.cancel();
        assert_eq!(task.await.unwrap(), Ok(()));
    }
}
