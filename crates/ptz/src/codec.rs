//! The VC-C4 wire format, without I/O.
//!
//! Commands go out as `FF 30 3X CH CL <parameters> EF`, answers come back as
//! `FE 30 3X E0 E1 <status> EF`, and a finished type-2 command may be announced with
//! `FA 30 3X CH CL <parameters> EF`. Numbers inside frames are fixed-width upper-case
//! ASCII hex; no byte of `F8`…`FF` occurs inside a frame, so any such byte starts a
//! frame and `EF` ends it. There is no checksum, so a frame is checked by its shape.

use crate::units::{CountRange, counts_of_code, position_code};

/// The longest frame the decoder collects before it gives up on an end mark. The
/// longest VC-C4 frame a driver meets is 15 bytes (a movable-range assignment).
pub const MAX_FRAME_LEN: usize = 32;
/// Room for the bytes between a frame's fixed head and its end mark.
const MAX_BODY_LEN: usize = MAX_FRAME_LEN - 4;

const COMMAND_HEADER: u8 = 0xFF;
const ANSWER_HEADER: u8 = 0xFE;
const NOTIFICATION_HEADER: u8 = 0xFA;
const END_MARK: u8 = 0xEF;
/// Any byte at or above this starts a frame.
const FIRST_HEADER: u8 = 0xF8;
const ASCII_ZERO: u8 = b'0';

/// The camera's address on the line: `'0'` then one digit. Without cascading only
/// device 0 exists.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct DeviceNumber(u8);

impl DeviceNumber {
    /// The only address a camera answers to with cascade off.
    pub const SINGLE: Self = Self(0);

    /// A device number 0…9, or `None`.
    #[must_use]
    pub const fn new(number: u8) -> Option<Self> {
        if number <= 9 {
            Some(Self(number))
        } else {
            None
        }
    }

    #[must_use]
    pub const fn get(self) -> u8 {
        self.0
    }

    fn wire(self) -> [u8; 2] {
        [ASCII_ZERO, ASCII_ZERO + self.0]
    }

    fn from_wire(high: u8, low: u8) -> Option<Self> {
        if high == ASCII_ZERO && low.is_ascii_digit() {
            Some(Self(low - ASCII_ZERO))
        } else {
            None
        }
    }
}

/// Pan or tilt, for the commands that take an axis selector.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Axis {
    Pan,
    Tilt,
}

impl Axis {
    fn selector(self) -> u8 {
        match self {
            Self::Pan => b'0',
            Self::Tilt => b'1',
        }
    }

    fn from_selector(byte: u8) -> Option<Self> {
        match byte {
            b'0' => Some(Self::Pan),
            b'1' => Some(Self::Tilt),
            _ => None,
        }
    }
}

/// How a pedestal initialise ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum InitialiseMode {
    /// Initialise 1 (`00 58 30`): find the centre and stay at home.
    EndAtHome,
    /// Initialise 2 (`00 58 31`): find the centre, then go back to where it was.
    ReturnToPrevious,
}

/// The commands a driver (or an emulator answering one) needs, as typed messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Command {
    /// `00 90 30`: take control from the IR remote; needed before almost everything.
    HostControlMode,
    /// `00 90 31`: give control back to the IR remote.
    LocalControlMode,
    /// `00 A0 31` / `00 A0 30`: power the camera section (video) on or off.
    CameraPower { on: bool },
    /// `00 94 31` / `00 94 30`: send `FA` frames when a type-2 command finishes.
    TerminationNotification { on: bool },
    /// `00 58 3n`: search the mechanical centre.
    PedestalInitialise(InitialiseMode),
    /// `00 57`: go to pan 0, tilt 0 at top speed.
    Home,
    /// `00 50 sss`: pan speed, 8…800 pulses/s.
    PanSpeed { pulses_per_s: u16 },
    /// `00 51 sss`: tilt speed, 8…622 pulses/s.
    TiltSpeed { pulses_per_s: u16 },
    /// `00 62 PPPP TTTT`: move pan and tilt together to absolute counts (camera
    /// convention: pan right positive).
    PanTiltAbsolute { pan_counts: i16, tilt_counts: i16 },
    /// `00 63`: where pan and tilt are now, also while moving.
    PanTiltPositionRequest,
    /// `00 53 30`: stop pan and tilt.
    PanTiltStop,
    /// `00 64 3a mmmm MMMM`: the movable range of one axis.
    MovableRange { axis: Axis, range: CountRange },
    /// `00 65 3a`: the movable range of one axis.
    MovableRangeRequest { axis: Axis },
    /// `00 B3 zzzz`: zoom position 2 (fine), 0 = wide end.
    ZoomPosition { counts: u16 },
    /// `00 B4 30`: the zoom position.
    ZoomPositionRequest,
    /// `00 B4 31 s`: zoom speed level 0…7.
    ZoomSpeed { level: u8 },
    /// `00 B4 33`: this unit's tele end in counts.
    ZoomMaxRequest,
    /// `00 A2 30`: stop zooming.
    ZoomStop,
    /// `00 86`: the 12 operation status bits.
    OperationStatusRequest,
    /// `00 86 30`: the 20 extended operation status bits.
    ExtendedStatusRequest,
}

/// Why a command could not be put into a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    #[error("{what} = {value} does not fit in {digits} hex digits")]
    ValueTooWide {
        what: &'static str,
        value: u32,
        digits: u8,
    },
    #[error("the reply does not answer this command")]
    ReplyMismatch,
}

/// Why bytes between a header and an end mark are not a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    /// A new header arrived before the end mark: the earlier frame lost its tail.
    #[error("frame of {len} bytes cut short by a new header")]
    Truncated { len: usize },
    #[error("no end mark within {MAX_FRAME_LEN} bytes")]
    TooLong,
    #[error("frame with header {header:#04X} is {len} bytes, too short")]
    TooShort { header: u8, len: usize },
    #[error("device number bytes {high:#04X} {low:#04X} are not '0' and a digit")]
    BadDevice { high: u8, low: u8 },
    #[error("error flag bytes {high:#04X} {low:#04X} are not upper-case hex")]
    BadErrorFlags { high: u8, low: u8 },
    #[error("header {0:#04X} is no VC-C4 frame type")]
    UnknownHeader(u8),
}

/// Why a command frame's code and parameters are not a known command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum CommandError {
    #[error("unknown command code {0:#06X}")]
    Unknown(u16),
    #[error("bad parameters for command {0:#06X}")]
    BadParameters(u16),
}

/// The 8-bit error flag of an answer (PM §5.2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct ErrorFlags(pub u8);

impl ErrorFlags {
    pub const OK: Self = Self(0x00);
    pub const BUSY: Self = Self(0x10);
    pub const COMMAND_ERROR: Self = Self(0x30);
    pub const PARAMETER_ERROR: Self = Self(0x50);
    pub const MODE_ERROR: Self = Self(0x90);

    const SYSTEM: u8 = 0x01;
    const BUSY_BIT: u8 = 0x10;
    const COMMAND: u8 = 0x20;
    const PARAMETER: u8 = 0x40;
    const MODE: u8 = 0x80;

    #[must_use]
    pub const fn is_ok(self) -> bool {
        self.0 == 0
    }

    /// The one cause the camera reports. It sets busy together with every other
    /// error, so busy counts only when nothing else is set.
    #[must_use]
    pub const fn rejection(self) -> Option<Rejection> {
        let bits = self.0;
        if bits == 0 {
            None
        } else if bits & Self::SYSTEM != 0 {
            Some(Rejection::SystemError)
        } else if bits & Self::MODE != 0 {
            Some(Rejection::ModeError)
        } else if bits & Self::COMMAND != 0 {
            Some(Rejection::CommandError)
        } else if bits & Self::PARAMETER != 0 {
            Some(Rejection::ParameterError)
        } else if bits & Self::BUSY_BIT != 0 {
            Some(Rejection::Busy)
        } else {
            Some(Rejection::Reserved(bits))
        }
    }
}

/// Why the camera refused a command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, thiserror::Error)]
pub enum Rejection {
    /// It cannot execute now (a move or an initialise is running): try again.
    #[error("busy")]
    Busy,
    /// Not allowed in this state: local mode, camera off, or pedestal not initialised.
    #[error("mode error")]
    ModeError,
    /// A value out of range or of the wrong length.
    #[error("parameter error")]
    ParameterError,
    #[error("unknown command")]
    CommandError,
    /// The camera's fatal error bit.
    #[error("system error")]
    SystemError,
    /// Only reserved bits set; no documented meaning.
    #[error("reserved error bits {0:#04X}")]
    Reserved(u8),
}

/// The bytes between a frame's fixed head and its end mark (parameters or status).
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct Body {
    bytes: [u8; MAX_BODY_LEN],
    len: u8,
}

impl Body {
    /// `None` if `bytes` is longer than any VC-C4 frame can carry.
    #[must_use]
    pub fn new(bytes: &[u8]) -> Option<Self> {
        let mut body = Self {
            bytes: [0; MAX_BODY_LEN],
            len: u8::try_from(bytes.len()).ok()?,
        };
        body.bytes.get_mut(..bytes.len())?.copy_from_slice(bytes);
        Some(body)
    }

    #[must_use]
    pub fn as_slice(&self) -> &[u8] {
        &self.bytes[..usize::from(self.len)]
    }
}

impl std::fmt::Debug for Body {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(formatter, "{:02X?}", self.as_slice())
    }
}

/// An answer frame, before it is matched with the command it answers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Answer {
    pub device: DeviceNumber,
    pub flags: ErrorFlags,
    /// Status digits; present only when a request succeeded.
    pub status: Body,
}

/// One decoded frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Frame {
    /// `FF`: host to camera (what an emulator receives). Type it with [`Command::from_wire`].
    Command {
        device: DeviceNumber,
        code: u16,
        parameters: Body,
    },
    /// `FE`: the camera's answer to the command in flight.
    Answer(Answer),
    /// `FA`: a type-2 command finished; it echoes the command and its parameters.
    Notification {
        device: DeviceNumber,
        code: u16,
        parameters: Body,
    },
    /// `F8` (cascade), `FB` (event), `FC`/`FD` (remote-control keys): nothing a driver
    /// acts on, but they must not derail the decoder.
    Unsolicited {
        header: u8,
        device: DeviceNumber,
        body: Body,
    },
}

/// What a successful answer carries, typed by the command it answers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Reply {
    /// The command was accepted (for a type-2 command: motion has started).
    Ack,
    PanTiltPosition {
        pan_counts: i16,
        tilt_counts: i16,
    },
    ZoomPosition {
        counts: u16,
    },
    ZoomMax {
        counts: u16,
    },
    MovableRange {
        axis: Axis,
        range: CountRange,
    },
    OperationStatus(OperationStatus),
}

/// Why an answer does not answer the command in flight.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum AnswerError {
    #[error("camera refused: {0}")]
    Rejected(Rejection),
    #[error("expected {expected} status bytes, got {got}")]
    WrongStatusLength { expected: usize, got: usize },
    #[error("status digits are not upper-case hex")]
    BadStatusDigits,
}

/// The operation status bits of `00 86` (12 bits) or `00 86 30` (20 bits), PM §13.3–13.4.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct OperationStatus(pub u32);

impl OperationStatus {
    fn bit(self, index: u32) -> bool {
        self.0 & (1 << index) != 0
    }
    #[must_use]
    pub fn zooming(self) -> bool {
        self.bit(7)
    }
    #[must_use]
    pub fn panning(self) -> bool {
        self.bit(9)
    }
    #[must_use]
    pub fn tilting(self) -> bool {
        self.bit(11)
    }
    #[must_use]
    pub fn pan_at_limit(self) -> bool {
        self.bit(8)
    }
    #[must_use]
    pub fn tilt_at_limit(self) -> bool {
        self.bit(10)
    }
    #[must_use]
    pub fn camera_off(self) -> bool {
        self.bit(5)
    }
    #[must_use]
    pub fn pedestal_not_initialised(self) -> bool {
        self.bit(4)
    }
    /// Only in the extended status.
    #[must_use]
    pub fn local_mode(self) -> bool {
        self.bit(18)
    }
    /// Only in the extended status: the on-screen menu blocks host mode.
    #[must_use]
    pub fn menu_open(self) -> bool {
        self.bit(19)
    }
    #[must_use]
    pub fn moving(self) -> bool {
        self.panning() || self.tilting() || self.zooming()
    }
}

impl Command {
    /// The 16-bit command code (sent high byte first; the high byte is always 00).
    #[must_use]
    pub const fn code(&self) -> u16 {
        match self {
            Self::HostControlMode | Self::LocalControlMode => 0x0090,
            Self::CameraPower { .. } => 0x00A0,
            Self::TerminationNotification { .. } => 0x0094,
            Self::PedestalInitialise(_) => 0x0058,
            Self::Home => 0x0057,
            Self::PanSpeed { .. } => 0x0050,
            Self::TiltSpeed { .. } => 0x0051,
            Self::PanTiltAbsolute { .. } => 0x0062,
            Self::PanTiltPositionRequest => 0x0063,
            Self::PanTiltStop => 0x0053,
            Self::MovableRange { .. } => 0x0064,
            Self::MovableRangeRequest { .. } => 0x0065,
            Self::ZoomPosition { .. } => 0x00B3,
            Self::ZoomPositionRequest | Self::ZoomSpeed { .. } | Self::ZoomMaxRequest => 0x00B4,
            Self::ZoomStop => 0x00A2,
            Self::OperationStatusRequest | Self::ExtendedStatusRequest => 0x0086,
        }
    }

    /// Appends the parameter bytes.
    fn write_parameters(&self, out: &mut Vec<u8>) -> Result<(), EncodeError> {
        match *self {
            Self::HostControlMode => out.push(b'0'),
            Self::LocalControlMode => out.push(b'1'),
            Self::CameraPower { on } | Self::TerminationNotification { on } => {
                out.push(if on { b'1' } else { b'0' });
            }
            Self::PedestalInitialise(mode) => out.push(match mode {
                InitialiseMode::EndAtHome => b'0',
                InitialiseMode::ReturnToPrevious => b'1',
            }),
            Self::Home | Self::PanTiltPositionRequest | Self::OperationStatusRequest => {}
            Self::PanSpeed { pulses_per_s } => {
                push_hex(out, "pan speed", u32::from(pulses_per_s), 3)?;
            }
            Self::TiltSpeed { pulses_per_s } => {
                push_hex(out, "tilt speed", u32::from(pulses_per_s), 3)?;
            }
            Self::PanTiltAbsolute {
                pan_counts,
                tilt_counts,
            } => {
                push_hex(out, "pan", u32::from(position_code(pan_counts)), 4)?;
                push_hex(out, "tilt", u32::from(position_code(tilt_counts)), 4)?;
            }
            Self::PanTiltStop
            | Self::ZoomPositionRequest
            | Self::ZoomStop
            | Self::ExtendedStatusRequest => out.push(b'0'),
            Self::MovableRange { axis, range } => {
                out.push(axis.selector());
                push_hex(
                    out,
                    "range min",
                    u32::from(position_code(range.min_counts)),
                    4,
                )?;
                push_hex(
                    out,
                    "range max",
                    u32::from(position_code(range.max_counts)),
                    4,
                )?;
            }
            Self::MovableRangeRequest { axis } => out.push(axis.selector()),
            Self::ZoomPosition { counts } => push_hex(out, "zoom", u32::from(counts), 4)?,
            Self::ZoomSpeed { level } => {
                out.push(b'1');
                push_hex(out, "zoom speed", u32::from(level), 1)?;
            }
            Self::ZoomMaxRequest => out.push(b'3'),
        }
        Ok(())
    }

    /// The command a frame's code and parameters spell, checking every digit (upper
    /// case only, as every driver sends).
    pub fn from_wire(code: u16, parameters: &[u8]) -> Result<Self, CommandError> {
        let bad = CommandError::BadParameters(code);
        let on_off = |on: fn(bool) -> Self| match parameters {
            b"0" => Ok(on(false)),
            b"1" => Ok(on(true)),
            _ => Err(bad),
        };
        let hex = |digits: &[u8]| parse_hex(digits).ok_or(bad);
        let speed = |make: fn(u16) -> Self| match parameters {
            [_, _, _] => Ok(make(u16::try_from(hex(parameters)?).map_err(|_| bad)?)),
            _ => Err(bad),
        };
        let counts_pair = |digits: &[u8]| -> Result<(i16, i16), CommandError> {
            if digits.len() != 8 {
                return Err(bad);
            }
            let (first, second) = digits.split_at(4);
            Ok((
                hex_counts(first).ok_or(bad)?,
                hex_counts(second).ok_or(bad)?,
            ))
        };
        match code {
            0x0090 => match parameters {
                b"0" => Ok(Self::HostControlMode),
                b"1" => Ok(Self::LocalControlMode),
                _ => Err(bad),
            },
            0x00A0 => on_off(|on| Self::CameraPower { on }),
            0x0094 => on_off(|on| Self::TerminationNotification { on }),
            0x0058 => match parameters {
                b"0" => Ok(Self::PedestalInitialise(InitialiseMode::EndAtHome)),
                b"1" => Ok(Self::PedestalInitialise(InitialiseMode::ReturnToPrevious)),
                _ => Err(bad),
            },
            0x0057 if parameters.is_empty() => Ok(Self::Home),
            0x0050 => speed(|pulses_per_s| Self::PanSpeed { pulses_per_s }),
            0x0051 => speed(|pulses_per_s| Self::TiltSpeed { pulses_per_s }),
            0x0062 => {
                let (pan_counts, tilt_counts) = counts_pair(parameters)?;
                Ok(Self::PanTiltAbsolute {
                    pan_counts,
                    tilt_counts,
                })
            }
            0x0063 if parameters.is_empty() => Ok(Self::PanTiltPositionRequest),
            0x0053 if parameters == b"0" => Ok(Self::PanTiltStop),
            0x0064 => match parameters {
                [selector, rest @ ..] => {
                    let axis = Axis::from_selector(*selector).ok_or(bad)?;
                    let (min_counts, max_counts) = counts_pair(rest)?;
                    Ok(Self::MovableRange {
                        axis,
                        range: CountRange {
                            min_counts,
                            max_counts,
                        },
                    })
                }
                [] => Err(bad),
            },
            0x0065 => match parameters {
                [selector] => Ok(Self::MovableRangeRequest {
                    axis: Axis::from_selector(*selector).ok_or(bad)?,
                }),
                _ => Err(bad),
            },
            0x00B3 => match parameters {
                [_, _, _, _] => Ok(Self::ZoomPosition {
                    counts: u16::try_from(hex(parameters)?).map_err(|_| bad)?,
                }),
                _ => Err(bad),
            },
            0x00B4 => match parameters {
                b"0" => Ok(Self::ZoomPositionRequest),
                b"3" => Ok(Self::ZoomMaxRequest),
                [b'1', level] => Ok(Self::ZoomSpeed {
                    level: u8::try_from(hex(&[*level])?).map_err(|_| bad)?,
                }),
                _ => Err(bad),
            },
            0x00A2 if parameters == b"0" => Ok(Self::ZoomStop),
            0x0086 => match parameters {
                b"" => Ok(Self::OperationStatusRequest),
                b"0" => Ok(Self::ExtendedStatusRequest),
                _ => Err(bad),
            },
            0x0057 | 0x0063 | 0x0053 | 0x00A2 => Err(bad),
            _ => Err(CommandError::Unknown(code)),
        }
    }

    /// How many status digits a successful answer to this command carries.
    #[must_use]
    pub const fn status_len(&self) -> usize {
        match self {
            Self::PanTiltPositionRequest | Self::MovableRangeRequest { .. } => 8,
            Self::ZoomPositionRequest | Self::ZoomMaxRequest => 4,
            Self::OperationStatusRequest => 3,
            Self::ExtendedStatusRequest => 5,
            _ => 0,
        }
    }

    /// Types the answer to this command: the camera's refusal, or what it reported.
    pub fn interpret(&self, answer: &Answer) -> Result<Reply, AnswerError> {
        if let Some(rejection) = answer.flags.rejection() {
            return Err(AnswerError::Rejected(rejection));
        }
        let status = answer.status.as_slice();
        let expected = self.status_len();
        if status.len() != expected {
            return Err(AnswerError::WrongStatusLength {
                expected,
                got: status.len(),
            });
        }
        let digits = |range: std::ops::Range<usize>| {
            status
                .get(range)
                .and_then(parse_hex)
                .ok_or(AnswerError::BadStatusDigits)
        };
        let code = |range| digits(range).and_then(counts_from_u32);
        Ok(match *self {
            Self::PanTiltPositionRequest => Reply::PanTiltPosition {
                pan_counts: code(0..4)?,
                tilt_counts: code(4..8)?,
            },
            Self::MovableRangeRequest { axis } => Reply::MovableRange {
                axis,
                range: CountRange {
                    min_counts: code(0..4)?,
                    max_counts: code(4..8)?,
                },
            },
            Self::ZoomPositionRequest => Reply::ZoomPosition {
                counts: u16_from_u32(digits(0..4)?)?,
            },
            Self::ZoomMaxRequest => Reply::ZoomMax {
                counts: u16_from_u32(digits(0..4)?)?,
            },
            Self::OperationStatusRequest => Reply::OperationStatus(OperationStatus(digits(0..3)?)),
            Self::ExtendedStatusRequest => Reply::OperationStatus(OperationStatus(digits(0..5)?)),
            _ => Reply::Ack,
        })
    }

    /// The whole command frame for `device`, appended to `out`.
    pub fn encode(&self, device: DeviceNumber, out: &mut Vec<u8>) -> Result<(), EncodeError> {
        let start = out.len();
        out.push(COMMAND_HEADER);
        out.extend_from_slice(&device.wire());
        out.extend_from_slice(&self.code().to_be_bytes());
        if let Err(error) = self.write_parameters(out) {
            out.truncate(start);
            return Err(error);
        }
        out.push(END_MARK);
        Ok(())
    }

    /// The successful answer to this command carrying `reply` (what a camera or an
    /// emulator sends), appended to `out`.
    pub fn encode_reply(
        &self,
        device: DeviceNumber,
        reply: &Reply,
        out: &mut Vec<u8>,
    ) -> Result<(), EncodeError> {
        let mut status = Vec::with_capacity(8);
        let pair = |out: &mut Vec<u8>, first: i16, second: i16| {
            push_hex(out, "position", u32::from(position_code(first)), 4)?;
            push_hex(out, "position", u32::from(position_code(second)), 4)
        };
        match (*self, *reply) {
            (
                Self::PanTiltPositionRequest,
                Reply::PanTiltPosition {
                    pan_counts,
                    tilt_counts,
                },
            ) => {
                pair(&mut status, pan_counts, tilt_counts)?;
            }
            (
                Self::MovableRangeRequest { axis },
                Reply::MovableRange {
                    axis: reply_axis,
                    range,
                },
            ) if axis == reply_axis => {
                pair(&mut status, range.min_counts, range.max_counts)?;
            }
            (Self::ZoomPositionRequest, Reply::ZoomPosition { counts })
            | (Self::ZoomMaxRequest, Reply::ZoomMax { counts }) => {
                push_hex(&mut status, "zoom", u32::from(counts), 4)?;
            }
            (
                Self::OperationStatusRequest | Self::ExtendedStatusRequest,
                Reply::OperationStatus(OperationStatus(bits)),
            ) => {
                let digits = u8::try_from(self.status_len()).unwrap_or(u8::MAX);
                push_hex(&mut status, "status", bits, digits)?;
            }
            (command, Reply::Ack) if command.status_len() == 0 => {}
            _ => return Err(EncodeError::ReplyMismatch),
        }
        encode_answer(device, ErrorFlags::OK, &status, out);
        Ok(())
    }

    /// The termination notification the camera sends when this command finishes.
    pub fn encode_notification(
        &self,
        device: DeviceNumber,
        out: &mut Vec<u8>,
    ) -> Result<(), EncodeError> {
        let start = out.len();
        self.encode(device, out)?;
        if let Some(header) = out.get_mut(start) {
            *header = NOTIFICATION_HEADER;
        }
        Ok(())
    }
}

/// An answer frame with raw status bytes (what a camera or an emulator sends), appended
/// to `out`. `status` goes out only when `flags` is OK, as the camera does.
pub fn encode_answer(device: DeviceNumber, flags: ErrorFlags, status: &[u8], out: &mut Vec<u8>) {
    out.push(ANSWER_HEADER);
    out.extend_from_slice(&device.wire());
    let [high, low] = hex_pair(flags.0);
    out.extend_from_slice(&[high, low]);
    if flags.is_ok() {
        out.extend_from_slice(status);
    }
    out.push(END_MARK);
}

/// Counters of what the decoder has seen, for the link health.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DecoderStats {
    pub frames_ok: u64,
    /// Frames whose shape is wrong (the VC-C4 has no checksum; this is the nearest thing).
    pub frames_malformed: u64,
    pub frames_truncated: u64,
    /// Bytes outside any frame.
    pub garbage_bytes: u64,
}

/// An incremental frame decoder: feed it byte chunks as they arrive, in any split, and
/// it yields whole frames. Any header byte (`F8`…`FF`) starts a frame, even in the middle
/// of another, so the decoder resynchronises at the next header after garbage.
#[derive(Debug, Clone)]
pub struct Decoder {
    buffer: [u8; MAX_FRAME_LEN],
    len: usize,
    in_frame: bool,
    stats: DecoderStats,
}

impl Default for Decoder {
    fn default() -> Self {
        Self::new()
    }
}

impl Decoder {
    #[must_use]
    pub const fn new() -> Self {
        Self {
            buffer: [0; MAX_FRAME_LEN],
            len: 0,
            in_frame: false,
            stats: DecoderStats {
                frames_ok: 0,
                frames_malformed: 0,
                frames_truncated: 0,
                garbage_bytes: 0,
            },
        }
    }

    /// The frames completed by `bytes`, in order, each a frame or why it was not one.
    pub fn feed<'decoder, 'bytes>(
        &'decoder mut self,
        bytes: &'bytes [u8],
    ) -> Frames<'decoder, 'bytes> {
        Frames {
            decoder: self,
            bytes: bytes.iter(),
        }
    }

    /// Forgets a partly received frame (its bytes count as garbage), e.g. before a new
    /// command goes out, so that nothing of an old answer can complete a new one.
    pub fn reset(&mut self) {
        if self.in_frame {
            self.stats.garbage_bytes += self.len as u64;
        }
        self.in_frame = false;
        self.len = 0;
    }

    #[must_use]
    pub const fn stats(&self) -> DecoderStats {
        self.stats
    }

    /// Takes one byte; returns a result when it completes (or breaks) a frame.
    pub fn push(&mut self, byte: u8) -> Option<Result<Frame, FrameError>> {
        if byte >= FIRST_HEADER {
            let cut_short = self.in_frame.then(|| {
                self.stats.frames_truncated += 1;
                Err(FrameError::Truncated { len: self.len })
            });
            self.buffer[0] = byte;
            self.len = 1;
            self.in_frame = true;
            return cut_short;
        }
        if !self.in_frame {
            self.stats.garbage_bytes += 1;
            return None;
        }
        let Some(slot) = self.buffer.get_mut(self.len) else {
            self.stats.frames_malformed += 1;
            self.stats.garbage_bytes += 1;
            self.in_frame = false;
            self.len = 0;
            return Some(Err(FrameError::TooLong));
        };
        *slot = byte;
        self.len += 1;
        if byte != END_MARK {
            return None;
        }
        self.in_frame = false;
        let result = parse_frame(&self.buffer[..self.len]);
        self.len = 0;
        match result {
            Ok(_) => self.stats.frames_ok += 1,
            Err(_) => self.stats.frames_malformed += 1,
        }
        Some(result)
    }
}

/// The frames decoded from one chunk; see [`Decoder::feed`].
#[derive(Debug)]
pub struct Frames<'decoder, 'bytes> {
    decoder: &'decoder mut Decoder,
    bytes: std::slice::Iter<'bytes, u8>,
}

impl Iterator for Frames<'_, '_> {
    type Item = Result<Frame, FrameError>;

    fn next(&mut self) -> Option<Self::Item> {
        for &byte in self.bytes.by_ref() {
            if let Some(result) = self.decoder.push(byte) {
                return Some(result);
            }
        }
        None
    }
}

/// Checks and splits one whole frame, header through end mark.
fn parse_frame(frame: &[u8]) -> Result<Frame, FrameError> {
    let [header, device_high, device_low, rest @ ..] = frame else {
        return Err(FrameError::TooShort {
            header: frame.first().copied().unwrap_or_default(),
            len: frame.len(),
        });
    };
    let header = *header;
    let too_short = FrameError::TooShort {
        header,
        len: frame.len(),
    };
    let device =
        DeviceNumber::from_wire(*device_high, *device_low).ok_or(FrameError::BadDevice {
            high: *device_high,
            low: *device_low,
        })?;
    // `rest` ends with the end mark; the decoder only hands over frames that do.
    let inner = rest.split_last().map_or(&[][..], |(_, inner)| inner);
    let body = |bytes: &[u8]| Body::new(bytes).ok_or(FrameError::TooLong);
    match header {
        ANSWER_HEADER => {
            let [high, low, status @ ..] = inner else {
                return Err(too_short);
            };
            let flags = parse_hex(&[*high, *low])
                .and_then(|value| u8::try_from(value).ok())
                .ok_or(FrameError::BadErrorFlags {
                    high: *high,
                    low: *low,
                })?;
            Ok(Frame::Answer(Answer {
                device,
                flags: ErrorFlags(flags),
                status: body(status)?,
            }))
        }
        COMMAND_HEADER | NOTIFICATION_HEADER => {
            let [high, low, parameters @ ..] = inner else {
                return Err(too_short);
            };
            let code = u16::from_be_bytes([*high, *low]);
            let parameters = body(parameters)?;
            Ok(if header == COMMAND_HEADER {
                Frame::Command {
                    device,
                    code,
                    parameters,
                }
            } else {
                Frame::Notification {
                    device,
                    code,
                    parameters,
                }
            })
        }
        0xF8 | 0xFB | 0xFC | 0xFD => Ok(Frame::Unsolicited {
            header,
            device,
            body: body(inner)?,
        }),
        _ => Err(FrameError::UnknownHeader(header)),
    }
}

/// Appends `value` as exactly `digits` upper-case hex digits.
fn push_hex(
    out: &mut Vec<u8>,
    what: &'static str,
    value: u32,
    digits: u8,
) -> Result<(), EncodeError> {
    if u64::from(value) >= 1_u64 << (4 * u32::from(digits)) {
        return Err(EncodeError::ValueTooWide {
            what,
            value,
            digits,
        });
    }
    for shift in (0..digits).rev() {
        out.push(hex_digit(value >> (4 * u32::from(shift))));
    }
    Ok(())
}

/// The upper-case hex digit of the low nibble.
fn hex_digit(value: u32) -> u8 {
    b"0123456789ABCDEF"[(value & 0xF) as usize]
}

fn hex_pair(byte: u8) -> [u8; 2] {
    [hex_digit(u32::from(byte >> 4)), hex_digit(u32::from(byte))]
}

/// The value of upper-case hex digits (at most 8), or `None`.
fn parse_hex(digits: &[u8]) -> Option<u32> {
    if digits.is_empty() || digits.len() > 8 {
        return None;
    }
    digits.iter().try_fold(0_u32, |value, &digit| {
        let nibble = match digit {
            b'0'..=b'9' => digit - b'0',
            b'A'..=b'F' => digit - b'A' + 10,
            _ => return None,
        };
        Some((value << 4) | u32::from(nibble))
    })
}

fn hex_counts(digits: &[u8]) -> Option<i16> {
    parse_hex(digits)
        .and_then(|value| u16::try_from(value).ok())
        .map(counts_of_code)
}

fn u16_from_u32(value: u32) -> Result<u16, AnswerError> {
    u16::try_from(value).map_err(|_| AnswerError::BadStatusDigits)
}

fn counts_from_u32(value: u32) -> Result<i16, AnswerError> {
    u16_from_u32(value).map(counts_of_code)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn frame(command: Command) -> Vec<u8> {
        let mut out = Vec::new();
        command
            .encode(DeviceNumber::SINGLE, &mut out)
            .expect("encodable");
        out
    }

    fn decode_all(bytes: &[u8]) -> Vec<Result<Frame, FrameError>> {
        Decoder::new().feed(bytes).collect()
    }

    fn one_answer(bytes: &[u8]) -> Answer {
        match decode_all(bytes).as_slice() {
            [Ok(Frame::Answer(answer))] => *answer,
            other => panic!("expected one answer, got {other:?}"),
        }
    }

    #[test]
    fn worked_example_pan_30_tilt_minus_20_byte_for_byte() {
        // Spec §5.1.
        let command = Command::PanTiltAbsolute {
            pan_counts: crate::counts_from_degrees(30.0),
            tilt_counts: crate::counts_from_degrees(-20.0),
        };
        assert_eq!(
            frame(command),
            [
                0xFF, 0x30, 0x30, 0x00, 0x62, 0x38, 0x31, 0x30, 0x42, 0x37, 0x46, 0x34, 0x45, 0xEF
            ]
        );
    }

    #[test]
    fn reference_frames_of_section_5_3_and_start_up_byte_for_byte() {
        let cases: [(Command, &[u8]); 13] = [
            (
                Command::HostControlMode,
                &[0xFF, 0x30, 0x30, 0x00, 0x90, 0x30, 0xEF],
            ),
            (
                Command::PedestalInitialise(InitialiseMode::EndAtHome),
                &[0xFF, 0x30, 0x30, 0x00, 0x58, 0x30, 0xEF],
            ),
            (Command::Home, &[0xFF, 0x30, 0x30, 0x00, 0x57, 0xEF]),
            (
                Command::PanTiltStop,
                &[0xFF, 0x30, 0x30, 0x00, 0x53, 0x30, 0xEF],
            ),
            (
                Command::ZoomPosition { counts: 1000 },
                &[0xFF, 0x30, 0x30, 0x00, 0xB3, 0x30, 0x33, 0x45, 0x38, 0xEF],
            ),
            (
                Command::ZoomPositionRequest,
                &[0xFF, 0x30, 0x30, 0x00, 0xB4, 0x30, 0xEF],
            ),
            (
                Command::ZoomMaxRequest,
                &[0xFF, 0x30, 0x30, 0x00, 0xB4, 0x33, 0xEF],
            ),
            (
                Command::PanTiltPositionRequest,
                &[0xFF, 0x30, 0x30, 0x00, 0x63, 0xEF],
            ),
            (
                Command::CameraPower { on: true },
                &[0xFF, 0x30, 0x30, 0x00, 0xA0, 0x31, 0xEF],
            ),
            (
                Command::PanSpeed { pulses_per_s: 800 },
                &[0xFF, 0x30, 0x30, 0x00, 0x50, 0x33, 0x32, 0x30, 0xEF],
            ),
            (
                Command::TiltSpeed { pulses_per_s: 622 },
                &[0xFF, 0x30, 0x30, 0x00, 0x51, 0x32, 0x36, 0x45, 0xEF],
            ),
            (
                // −30° … +90° (§4.1 step 7).
                Command::MovableRange {
                    axis: Axis::Tilt,
                    range: CountRange::TILT_HARDWARE,
                },
                &[
                    0xFF, 0x30, 0x30, 0x00, 0x64, 0x31, 0x37, 0x45, 0x46, 0x35, 0x38, 0x33, 0x32,
                    0x30, 0xEF,
                ],
            ),
            (
                // −30° … +88° as Player and ARIA send it (§5.3).
                Command::MovableRange {
                    axis: Axis::Tilt,
                    range: CountRange {
                        min_counts: crate::counts_from_degrees(-30.0),
                        max_counts: crate::counts_from_degrees(88.0),
                    },
                },
                &[
                    0xFF, 0x30, 0x30, 0x00, 0x64, 0x31, 0x37, 0x45, 0x46, 0x35, 0x38, 0x33, 0x30,
                    0x45, 0xEF,
                ],
            ),
        ];
        for (command, bytes) in cases {
            assert_eq!(frame(command), bytes, "{command:?}");
            match decode_all(bytes).as_slice() {
                [
                    Ok(Frame::Command {
                        code, parameters, ..
                    }),
                ] => {
                    assert_eq!(
                        Command::from_wire(*code, parameters.as_slice()),
                        Ok(command)
                    );
                }
                other => panic!("{command:?} decoded as {other:?}"),
            }
        }
    }

    #[test]
    fn worked_example_position_reply_decodes() {
        // Spec §5.2: pan −45.0° (camera convention), tilt +10.125°.
        let answer = one_answer(&[
            0xFE, 0x30, 0x30, 0x30, 0x30, 0x37, 0x45, 0x37, 0x30, 0x38, 0x30, 0x35, 0x41, 0xEF,
        ]);
        assert_eq!(answer.flags, ErrorFlags::OK);
        assert_eq!(
            Command::PanTiltPositionRequest.interpret(&answer),
            Ok(Reply::PanTiltPosition {
                pan_counts: -400,
                tilt_counts: 90
            })
        );
    }

    #[test]
    fn short_error_answers_carry_their_rejection() {
        let cases = [
            ([0x30, 0x30], None),
            ([0x31, 0x30], Some(Rejection::Busy)),
            ([0x33, 0x30], Some(Rejection::CommandError)),
            ([0x35, 0x30], Some(Rejection::ParameterError)),
            ([0x39, 0x30], Some(Rejection::ModeError)),
            ([0x31, 0x31], Some(Rejection::SystemError)),
        ];
        for ([high, low], expected) in cases {
            let answer = one_answer(&[0xFE, 0x30, 0x30, high, low, 0xEF]);
            assert_eq!(answer.flags.rejection(), expected);
            let reply = Command::PanTiltPositionRequest.interpret(&answer);
            match expected {
                // An OK answer without its 8 status digits is not a position.
                None => assert_eq!(
                    reply,
                    Err(AnswerError::WrongStatusLength {
                        expected: 8,
                        got: 0
                    })
                ),
                Some(rejection) => assert_eq!(reply, Err(AnswerError::Rejected(rejection))),
            }
        }
    }

    #[test]
    fn zoom_and_notification_examples() {
        let answer = one_answer(&[0xFE, 0x30, 0x30, 0x30, 0x30, 0x30, 0x33, 0x45, 0x38, 0xEF]);
        assert_eq!(
            Command::ZoomPositionRequest.interpret(&answer),
            Ok(Reply::ZoomPosition { counts: 1000 })
        );
        // Spec §5.1: the termination notification after that pan/tilt move.
        let notification = [
            0xFA, 0x30, 0x30, 0x00, 0x62, 0x38, 0x31, 0x30, 0x42, 0x37, 0x46, 0x34, 0x45, 0xEF,
        ];
        let command = Command::PanTiltAbsolute {
            pan_counts: 267,
            tilt_counts: -178,
        };
        let mut encoded = Vec::new();
        command
            .encode_notification(DeviceNumber::SINGLE, &mut encoded)
            .expect("encodable");
        assert_eq!(encoded, notification);
        match decode_all(&notification).as_slice() {
            [
                Ok(Frame::Notification {
                    code, parameters, ..
                }),
            ] => {
                assert_eq!(
                    Command::from_wire(*code, parameters.as_slice()),
                    Ok(command)
                );
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn decoder_resynchronises_after_garbage_and_cut_frames() {
        let mut bytes = vec![0x00, 0x13, 0x37, 0xEF, 0x42];
        bytes.extend_from_slice(&[0xFE, 0x30, 0x30, 0x30]); // cut short by the next header
        bytes.extend_from_slice(&[0xFE, 0x30, 0x30, 0x31, 0x30, 0xEF]);
        let mut decoder = Decoder::new();
        let results: Vec<_> = decoder.feed(&bytes).collect();
        assert_eq!(results.len(), 2, "{results:?}");
        assert_eq!(results[0], Err(FrameError::Truncated { len: 4 }));
        let Ok(Frame::Answer(answer)) = results[1] else {
            panic!("{results:?}")
        };
        assert_eq!(answer.flags.rejection(), Some(Rejection::Busy));
        let stats = decoder.stats();
        assert_eq!(stats.garbage_bytes, 5);
        assert_eq!(stats.frames_truncated, 1);
        assert_eq!(stats.frames_ok, 1);
    }

    #[test]
    fn decoder_rejects_malformed_frames_by_shape() {
        assert_eq!(
            decode_all(&[0xFE, 0x31, 0x30, 0x30, 0x30, 0xEF]),
            [Err(FrameError::BadDevice {
                high: 0x31,
                low: 0x30
            })]
        );
        assert_eq!(
            decode_all(&[0xFE, 0x30, 0x30, 0x3A, 0x30, 0xEF]),
            [Err(FrameError::BadErrorFlags {
                high: 0x3A,
                low: 0x30
            })]
        );
        assert_eq!(
            decode_all(&[0xFE, 0x30, 0x30, 0x30, 0xEF]),
            [Err(FrameError::TooShort {
                header: 0xFE,
                len: 5
            })]
        );
        assert_eq!(
            decode_all(&[0xF9, 0x30, 0x30, 0xEF]),
            [Err(FrameError::UnknownHeader(0xF9))]
        );
        let mut endless = vec![0xFE, 0x30, 0x30];
        endless.extend(std::iter::repeat_n(0x30, 40));
        assert_eq!(decode_all(&endless), [Err(FrameError::TooLong)]);
    }

    #[test]
    fn commands_reject_lower_case_and_wrong_widths() {
        assert_eq!(
            Command::from_wire(0x00B3, b"03e8"),
            Err(CommandError::BadParameters(0x00B3))
        );
        assert_eq!(
            Command::from_wire(0x0062, b"8000800"),
            Err(CommandError::BadParameters(0x0062))
        );
        assert_eq!(
            Command::from_wire(0x00EE, b""),
            Err(CommandError::Unknown(0x00EE))
        );
        assert_eq!(
            Command::PanSpeed {
                pulses_per_s: 0x1000
            }
            .encode(DeviceNumber::SINGLE, &mut Vec::new()),
            Err(EncodeError::ValueTooWide {
                what: "pan speed",
                value: 0x1000,
                digits: 3
            })
        );
    }

    #[test]
    fn status_bits_name_the_camera_flags() {
        // PM §15.1: "70010" at power-on is local mode, time and date unset, not initialised.
        let answer = one_answer(b"\xFE000070010\xEF");
        let Ok(Reply::OperationStatus(status)) = Command::ExtendedStatusRequest.interpret(&answer)
        else {
            panic!("{answer:?}")
        };
        assert!(status.local_mode() && status.pedestal_not_initialised());
        assert!(!status.moving() && !status.camera_off() && !status.menu_open());
        assert!(OperationStatus(1 << 9).panning() && OperationStatus(1 << 11).tilting());
    }

    #[test]
    fn device_numbers_are_single_digits() {
        assert_eq!(DeviceNumber::new(9).map(DeviceNumber::get), Some(9));
        assert_eq!(DeviceNumber::new(10), None);
        let mut out = Vec::new();
        Command::Home
            .encode(DeviceNumber::new(3).expect("valid"), &mut out)
            .expect("encodable");
        assert_eq!(out, [0xFF, 0x30, 0x33, 0x00, 0x57, 0xEF]);
    }

    fn any_axis() -> impl Strategy<Value = Axis> {
        prop_oneof![Just(Axis::Pan), Just(Axis::Tilt)]
    }

    fn any_command() -> impl Strategy<Value = Command> {
        prop_oneof![
            Just(Command::HostControlMode),
            Just(Command::LocalControlMode),
            any::<bool>().prop_map(|on| Command::CameraPower { on }),
            any::<bool>().prop_map(|on| Command::TerminationNotification { on }),
            Just(Command::PedestalInitialise(InitialiseMode::EndAtHome)),
            Just(Command::PedestalInitialise(
                InitialiseMode::ReturnToPrevious
            )),
            Just(Command::Home),
            (0_u16..=0xFFF).prop_map(|pulses_per_s| Command::PanSpeed { pulses_per_s }),
            (0_u16..=0xFFF).prop_map(|pulses_per_s| Command::TiltSpeed { pulses_per_s }),
            (any::<i16>(), any::<i16>()).prop_map(|(pan_counts, tilt_counts)| {
                Command::PanTiltAbsolute {
                    pan_counts,
                    tilt_counts,
                }
            }),
            Just(Command::PanTiltPositionRequest),
            Just(Command::PanTiltStop),
            (any_axis(), any::<i16>(), any::<i16>()).prop_map(|(axis, min_counts, max_counts)| {
                Command::MovableRange {
                    axis,
                    range: CountRange {
                        min_counts,
                        max_counts,
                    },
                }
            }),
            any_axis().prop_map(|axis| Command::MovableRangeRequest { axis }),
            any::<u16>().prop_map(|counts| Command::ZoomPosition { counts }),
            Just(Command::ZoomPositionRequest),
            (0_u8..=0xF).prop_map(|level| Command::ZoomSpeed { level }),
            Just(Command::ZoomMaxRequest),
            Just(Command::ZoomStop),
            Just(Command::OperationStatusRequest),
            Just(Command::ExtendedStatusRequest),
        ]
    }

    fn any_request_and_reply() -> impl Strategy<Value = (Command, Reply)> {
        prop_oneof![
            (any::<i16>(), any::<i16>()).prop_map(|(pan_counts, tilt_counts)| (
                Command::PanTiltPositionRequest,
                Reply::PanTiltPosition {
                    pan_counts,
                    tilt_counts
                }
            )),
            (any_axis(), any::<i16>(), any::<i16>()).prop_map(|(axis, min_counts, max_counts)| (
                Command::MovableRangeRequest { axis },
                Reply::MovableRange {
                    axis,
                    range: CountRange {
                        min_counts,
                        max_counts
                    }
                }
            )),
            any::<u16>()
                .prop_map(|counts| (Command::ZoomPositionRequest, Reply::ZoomPosition { counts })),
            any::<u16>().prop_map(|counts| (Command::ZoomMaxRequest, Reply::ZoomMax { counts })),
            (0_u32..0x1000).prop_map(|bits| (
                Command::OperationStatusRequest,
                Reply::OperationStatus(OperationStatus(bits))
            )),
            (0_u32..0x10_0000).prop_map(|bits| (
                Command::ExtendedStatusRequest,
                Reply::OperationStatus(OperationStatus(bits))
            )),
            Just((Command::HostControlMode, Reply::Ack)),
        ]
    }

    proptest! {
        #[test]
        fn commands_round_trip_through_the_decoder(
            command in any_command(),
            device in 0_u8..=9,
            split in 0_usize..16,
        ) {
            let device = DeviceNumber::new(device).expect("0..=9");
            let mut bytes = Vec::new();
            command.encode(device, &mut bytes).expect("encodable");
            prop_assert!(bytes[1..bytes.len() - 1].iter().all(|&byte| byte < FIRST_HEADER));
            // Any split of the bytes into two chunks decodes the same.
            let split = split.min(bytes.len());
            let mut decoder = Decoder::new();
            let mut frames: Vec<_> = decoder.feed(&bytes[..split]).collect();
            frames.extend(decoder.feed(&bytes[split..]));
            let [Ok(Frame::Command { device: got_device, code, parameters })] = frames.as_slice()
            else {
                return Err(TestCaseError::fail(format!("{frames:?}")));
            };
            prop_assert_eq!(*got_device, device);
            prop_assert_eq!(Command::from_wire(*code, parameters.as_slice()), Ok(command));
        }

        #[test]
        fn replies_round_trip_through_the_decoder((command, reply) in any_request_and_reply()) {
            let mut bytes = Vec::new();
            command.encode_reply(DeviceNumber::SINGLE, &reply, &mut bytes).expect("matching");
            prop_assert_eq!(bytes.len(), 6 + command.status_len());
            let frames: Vec<_> = Decoder::new().feed(&bytes).collect();
            let [Ok(Frame::Answer(answer))] = frames.as_slice() else {
                return Err(TestCaseError::fail(format!("{frames:?}")));
            };
            prop_assert_eq!(command.interpret(answer), Ok(reply));
        }

        #[test]
        fn random_bytes_never_panic_and_every_byte_is_accounted_for(
            bytes in proptest::collection::vec(any::<u8>(), 0..512),
            chunk in 1_usize..64,
        ) {
            let mut decoder = Decoder::new();
            let (mut frames_ok, mut frames_bad) = (0_u64, 0_u64);
            for piece in bytes.chunks(chunk) {
                for frame in decoder.feed(piece) {
                    if frame.is_ok() {
                        frames_ok += 1;
                    } else {
                        frames_bad += 1;
                    }
                    // Typing whatever came through must not panic either.
                    match frame {
                        Ok(Frame::Answer(answer)) => {
                            let _ = Command::PanTiltPositionRequest.interpret(&answer);
                            let _ = Command::ExtendedStatusRequest.interpret(&answer);
                        }
                        Ok(Frame::Command { code, parameters, .. }) => {
                            let _ = Command::from_wire(code, parameters.as_slice());
                        }
                        _ => {}
                    }
                }
            }
            let stats = decoder.stats();
            prop_assert_eq!(stats.frames_ok, frames_ok);
            prop_assert_eq!(stats.frames_malformed + stats.frames_truncated, frames_bad);
            prop_assert!(stats.garbage_bytes <= bytes.len() as u64);
        }

        #[test]
        fn a_frame_after_garbage_is_found(
            garbage in proptest::collection::vec(0_u8..0xF8, 0..64),
            command in any_command(),
        ) {
            let mut bytes = garbage;
            command.encode(DeviceNumber::SINGLE, &mut bytes).expect("encodable");
            let frames: Vec<_> = Decoder::new().feed(&bytes).collect();
            let found = frames.iter().any(|frame| matches!(
                frame,
                Ok(Frame::Command { code, parameters, .. })
                    if Command::from_wire(*code, parameters.as_slice()) == Ok(command)
            ));
            prop_assert!(found, "{frames:?}");
        }
    }
}
