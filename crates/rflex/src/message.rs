//! Typed messages: host→controller [`Command`]s and controller→host [`Report`]s, each
//! converted to and from a [`Frame`] (rflex.md §3.2–§3.3). All integers are big-endian.

use crate::frame::{Frame, port};

/// Opcodes, named as in rflex.md §3.2.
pub mod opcode {
    pub const SYS_LCD_DUMP: u8 = 0x00;
    pub const SYS_STATUS: u8 = 0x01;
    pub const MOT_AXIS_SET_DIR: u8 = 0x07;
    pub const MOT_AXIS_SET_POS: u8 = 0x08;
    pub const MOT_SET_DEFAULTS: u8 = 0x0A;
    pub const MOT_BRAKE_SET: u8 = 0x0B;
    pub const MOT_BRAKE_RELEASE: u8 = 0x0C;
    pub const MOT_SYSTEM_REPORT: u8 = 0x21;
    pub const MOT_SYSTEM_REPORT_REQ: u8 = 0x22;
    pub const JSTK_GET_STATE: u8 = 0x00;
    pub const SONAR_RUN: u8 = 0x00;
    pub const SONAR_REPORT: u8 = 0x02;
    pub const DIO_REPORTS_REQ: u8 = 0x00;
    pub const DIO_REPORT: u8 = 0x01;
    pub const DIO_UPDATE: u8 = 0x03;
    pub const DIO_SET: u8 = 0x04;
    pub const IR_RUN: u8 = 0x00;
    pub const IR_REPORT: u8 = 0x01;
}

/// Every driver sends id 0, except sonar commands, which carry id 4 (rflex.md §2.1).
const HOST_ID: u8 = 0x00;
const SONAR_HOST_ID: u8 = 0x04;

/// Sonar and IR run modes (rflex.md §3.3).
pub const RUN_MODE_ON: u8 = 2;
pub const RUN_MODE_OFF: u8 = 0;

/// The two motion axes of the controller.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Axis {
    Translation,
    Rotation,
}

impl Axis {
    #[must_use]
    pub fn number(self) -> u8 {
        match self {
            Self::Translation => 0,
            Self::Rotation => 1,
        }
    }

    fn from_number(number: u8) -> Result<Self, MessageError> {
        match number {
            0 => Ok(Self::Translation),
            1 => Ok(Self::Rotation),
            other => Err(MessageError::UnknownAxis(other)),
        }
    }
}

/// A frame that does not hold the message its port and opcode promise.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum MessageError {
    #[error("no known message on port {port} with opcode {opcode:#04x}")]
    Unknown { port: u8, opcode: u8 },
    #[error("port {port} opcode {opcode:#04x}: payload of {got} bytes, expected {expected}")]
    WrongLength {
        port: u8,
        opcode: u8,
        expected: &'static str,
        got: usize,
    },
    #[error("unknown motion axis {0}")]
    UnknownAxis(u8),
}

/// One axis of a velocity command (`MOT_AXIS_SET_DIR`), in the controller's raw units.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AxisVelocity {
    pub axis: Axis,
    /// Magnitude; the sign travels in `forward`.
    pub speed_raw: u32,
    pub acceleration_raw: u32,
    pub torque: u32,
    /// True for a non-negative commanded value (translation forward, rotation CCW).
    pub forward: bool,
}

/// Host → controller.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command {
    SystemStatusRequest,
    SetVelocity(AxisVelocity),
    SetPosition {
        axis: Axis,
        velocity_raw: u32,
        acceleration_raw: u32,
        torque: u32,
        position_raw: u32,
    },
    SetDefaults,
    /// Brake on: the controller will not drive the wheels.
    BrakeSet,
    BrakeRelease,
    /// Starts (period > 0, axis mask bit n for axis n) or stops the odometry stream.
    SystemReportRequest {
        period_us: u32,
        axis_mask: u32,
    },
    JoystickStateRequest,
    SonarRun {
        echo_delay_us: u32,
        ping_delay_us: u32,
        set_delay_us: u32,
        mode: u8,
    },
    /// Starts (period > 0) or stops bumper and switch reports.
    DioReportsRequest {
        period_us: u32,
    },
    /// IR on or off; the five numbers are undocumented (rflex.md §3.3).
    IrRun {
        parameters: [u32; 5],
        mode: u8,
    },
    /// Sets the digital outputs at `address` (P-txt's "net id"): the bits of `mask` take
    /// their value from `state`, the others keep theirs. `offset` is undocumented
    /// (rflex.md §3.2 lists the opcode from P-txt only); it presumably picks a byte of a
    /// wider port, and mage sends 0. The controller answers with [`Report::DioSetAck`].
    DioSet {
        address: u8,
        offset: u8,
        state: u8,
        mask: u8,
    },
}

/// A payload under construction.
struct Payload(Vec<u8>);

impl Payload {
    fn new() -> Self {
        Self(Vec::with_capacity(32))
    }
    fn u8(mut self, value: u8) -> Self {
        self.0.push(value);
        self
    }
    fn u16(mut self, value: u16) -> Self {
        self.0.extend_from_slice(&value.to_be_bytes());
        self
    }
    fn u32(mut self, value: u32) -> Self {
        self.0.extend_from_slice(&value.to_be_bytes());
        self
    }
    fn i32(mut self, value: i32) -> Self {
        self.0.extend_from_slice(&value.to_be_bytes());
        self
    }
    fn bytes(mut self, values: &[u8]) -> Self {
        self.0.extend_from_slice(values);
        self
    }
}

/// Reads big-endian fields from a payload whose length was checked beforehand.
struct Reader<'a>(&'a [u8]);

impl Reader<'_> {
    fn u8(&self, offset: usize) -> u8 {
        self.0.get(offset).copied().unwrap_or(0)
    }
    fn u16(&self, offset: usize) -> u16 {
        u16::from_be_bytes(self.array(offset))
    }
    fn u32(&self, offset: usize) -> u32 {
        u32::from_be_bytes(self.array(offset))
    }
    fn i32(&self, offset: usize) -> i32 {
        i32::from_be_bytes(self.array(offset))
    }
    fn array<const N: usize>(&self, offset: usize) -> [u8; N] {
        self.0
            .get(offset..)
            .and_then(|rest| rest.first_chunk::<N>())
            .copied()
            .unwrap_or([0; N])
    }
}

fn expect_length<'frame>(
    frame: &'frame Frame,
    matches: bool,
    expected: &'static str,
) -> Result<Reader<'frame>, MessageError> {
    if matches {
        Ok(Reader(frame.payload()))
    } else {
        Err(MessageError::WrongLength {
            port: frame.port,
            opcode: frame.opcode,
            expected,
            got: frame.payload().len(),
        })
    }
}

impl Command {
    /// The frame to send.
    #[must_use]
    pub fn to_frame(&self) -> Frame {
        use opcode::*;
        let (port, id, opcode, payload) = match *self {
            Self::SystemStatusRequest => (port::SYSTEM, HOST_ID, SYS_STATUS, Payload::new()),
            Self::SetVelocity(velocity) => (
                port::MOTION,
                HOST_ID,
                MOT_AXIS_SET_DIR,
                Payload::new()
                    .u8(velocity.axis.number())
                    .u32(velocity.speed_raw)
                    .u32(velocity.acceleration_raw)
                    .u32(velocity.torque)
                    .u8(u8::from(velocity.forward)),
            ),
            Self::SetPosition {
                axis,
                velocity_raw,
                acceleration_raw,
                torque,
                position_raw,
            } => (
                port::MOTION,
                HOST_ID,
                MOT_AXIS_SET_POS,
                Payload::new()
                    .u8(axis.number())
                    .u32(velocity_raw)
                    .u32(acceleration_raw)
                    .u32(torque)
                    .u32(position_raw),
            ),
            Self::SetDefaults => (port::MOTION, HOST_ID, MOT_SET_DEFAULTS, Payload::new()),
            Self::BrakeSet => (port::MOTION, HOST_ID, MOT_BRAKE_SET, Payload::new()),
            Self::BrakeRelease => (port::MOTION, HOST_ID, MOT_BRAKE_RELEASE, Payload::new()),
            Self::SystemReportRequest {
                period_us,
                axis_mask,
            } => (
                port::MOTION,
                HOST_ID,
                MOT_SYSTEM_REPORT_REQ,
                Payload::new().u32(period_us).u32(axis_mask),
            ),
            Self::JoystickStateRequest => (port::JOYSTICK, HOST_ID, JSTK_GET_STATE, Payload::new()),
            Self::SonarRun {
                echo_delay_us,
                ping_delay_us,
                set_delay_us,
                mode,
            } => (
                port::SONAR,
                SONAR_HOST_ID,
                SONAR_RUN,
                Payload::new()
                    .u32(echo_delay_us)
                    .u32(ping_delay_us)
                    .u32(set_delay_us)
                    .u8(mode),
            ),
            Self::DioReportsRequest { period_us } => (
                port::DIO,
                HOST_ID,
                DIO_REPORTS_REQ,
                Payload::new().u32(period_us),
            ),
            Self::IrRun { parameters, mode } => {
                let payload = parameters
                    .iter()
                    .fold(Payload::new(), |payload, &value| payload.u32(value))
                    .u8(mode);
                (port::IR, HOST_ID, IR_RUN, payload)
            }
            Self::DioSet {
                address,
                offset,
                state,
                mask,
            } => (
                port::DIO,
                HOST_ID,
                DIO_SET,
                Payload::new().u8(address).u8(offset).u8(state).u8(mask),
            ),
        };
        let frame = Frame::from_parts(port, id, opcode, &payload.0);
        if frame.checksum() == crate::frame::ESCAPE {
            // No host stuffs its frames (rflex.md §2.2), so a checksum of 0x1B would read
            // as a frame marker. The controller checks no host id (§2.1: "not checked by
            // any driver"; Player sends 4 for sonar commands): the next id moves the
            // checksum off it without changing what the command says. [design]
            return Frame::from_parts(port, id ^ 1, opcode, &payload.0);
        }
        frame
    }

    /// True if the frame's bytes between its markers hold no 0x1B (rflex.md §2.2: the
    /// controller would read one as a marker): what every frame a host sends must be.
    #[must_use]
    pub fn is_escape_free(&self) -> bool {
        let frame = self.to_frame();
        let bytes = frame.to_bytes();
        bytes
            .get(2..bytes.len().saturating_sub(2))
            .is_some_and(|inner| !inner.contains(&crate::frame::ESCAPE))
    }

    /// The command a frame from a host carries (for controller emulators and tests).
    ///
    /// # Errors
    /// If the port and opcode name no command, or the payload has the wrong length.
    pub fn from_frame(frame: &Frame) -> Result<Self, MessageError> {
        use opcode::*;
        let length = frame.payload().len();
        match (frame.port, frame.opcode) {
            (port::SYSTEM, SYS_STATUS) => {
                expect_length(frame, length == 0, "0")?;
                Ok(Self::SystemStatusRequest)
            }
            (port::MOTION, MOT_AXIS_SET_DIR) => {
                let read = expect_length(frame, length == 14, "14")?;
                Ok(Self::SetVelocity(AxisVelocity {
                    axis: Axis::from_number(read.u8(0))?,
                    speed_raw: read.u32(1),
                    acceleration_raw: read.u32(5),
                    torque: read.u32(9),
                    forward: read.u8(13) != 0,
                }))
            }
            (port::MOTION, MOT_AXIS_SET_POS) => {
                let read = expect_length(frame, length == 17, "17")?;
                Ok(Self::SetPosition {
                    axis: Axis::from_number(read.u8(0))?,
                    velocity_raw: read.u32(1),
                    acceleration_raw: read.u32(5),
                    torque: read.u32(9),
                    position_raw: read.u32(13),
                })
            }
            (port::MOTION, MOT_SET_DEFAULTS) => {
                expect_length(frame, length == 0, "0")?;
                Ok(Self::SetDefaults)
            }
            (port::MOTION, MOT_BRAKE_SET) => {
                expect_length(frame, length == 0, "0")?;
                Ok(Self::BrakeSet)
            }
            (port::MOTION, MOT_BRAKE_RELEASE) => {
                expect_length(frame, length == 0, "0")?;
                Ok(Self::BrakeRelease)
            }
            (port::MOTION, MOT_SYSTEM_REPORT_REQ) => {
                let read = expect_length(frame, length == 8, "8")?;
                Ok(Self::SystemReportRequest {
                    period_us: read.u32(0),
                    axis_mask: read.u32(4),
                })
            }
            (port::JOYSTICK, JSTK_GET_STATE) => {
                expect_length(frame, length == 0, "0")?;
                Ok(Self::JoystickStateRequest)
            }
            (port::SONAR, SONAR_RUN) => {
                let read = expect_length(frame, length == 13, "13")?;
                Ok(Self::SonarRun {
                    echo_delay_us: read.u32(0),
                    ping_delay_us: read.u32(4),
                    set_delay_us: read.u32(8),
                    mode: read.u8(12),
                })
            }
            (port::DIO, DIO_REPORTS_REQ) => {
                let read = expect_length(frame, length == 4, "4")?;
                Ok(Self::DioReportsRequest {
                    period_us: read.u32(0),
                })
            }
            (port::IR, IR_RUN) => {
                let read = expect_length(frame, length == 21, "21")?;
                Ok(Self::IrRun {
                    parameters: [0, 4, 8, 12, 16].map(|offset| read.u32(offset)),
                    mode: read.u8(20),
                })
            }
            (port::DIO, DIO_SET) => {
                let read = expect_length(frame, length == 4, "4")?;
                Ok(Self::DioSet {
                    address: read.u8(0),
                    offset: read.u8(1),
                    state: read.u8(2),
                    mask: read.u8(3),
                })
            }
            (port, opcode) => Err(MessageError::Unknown { port, opcode }),
        }
    }
}

/// One odometry axis report (`MOT_SYSTEM_REPORT`), raw units.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MotorReport {
    /// Meaning unknown (rflex.md §3.3).
    pub rv: u32,
    pub timestamp: u32,
    pub axis: Axis,
    /// Accumulated travel (axis 0) or heading (axis 1); wraps at 32 bits.
    pub position_raw: i32,
    pub velocity_raw: i32,
    pub acceleration_raw: u32,
    pub torque: u32,
}

/// One transducer's echo in a sonar report.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SonarEcho {
    /// 16 ids per sonar board: id = 16·bank + transducer (rflex.md §5.2).
    pub id: u8,
    pub range_raw: u16,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SonarReport {
    pub retval: u32,
    pub timestamp: u32,
    pub echoes: Vec<SonarEcho>,
}

/// Which DIO opcode carried a report; both have the same layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DioKind {
    Report,
    Update,
}

/// A bump panel or switch event.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DioReport {
    pub kind: DioKind,
    pub timestamp: u32,
    pub address: u8,
    pub data: u16,
}

/// One IR bank: eight sensor values.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct IrBank {
    pub timestamp: u32,
    pub values: [u8; 8],
    /// Seen as 0x80.
    pub reserved: u8,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IrReport {
    /// The bank count byte as sent; readers use the banks actually present.
    pub declared_banks: u8,
    pub banks: Vec<IrBank>,
}

const IR_BANK_BYTES: usize = 13;
const SONAR_RECORD_BYTES: usize = 3;

/// Controller → host.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Report {
    SystemStatus {
        timestamp: u32,
        /// Hundredths of a volt before the robot's offset (rflex.md §5.5).
        battery_raw: i32,
        brake_engaged: bool,
    },
    LcdDump {
        timestamp: u32,
        row: u8,
        pixels: Vec<u8>,
    },
    Motor(MotorReport),
    Joystick {
        timestamp: u32,
        x: i32,
        y: i32,
        buttons: u8,
    },
    Sonar(SonarReport),
    /// The controller's answer to a DIO report request; its first field is undocumented.
    DioReportsAck {
        value: u32,
        timestamp: u32,
    },
    Dio(DioReport),
    /// The controller's answer to [`Command::DioSet`]; `retval`'s meaning is unknown.
    DioSetAck {
        retval: u32,
        timestamp: u32,
    },
    Ir(IrReport),
}

impl Report {
    /// The frame a controller would send, with the given frame id.
    #[must_use]
    pub fn to_frame(&self, id: u8) -> Frame {
        use opcode::*;
        let (port, opcode, payload) = match self {
            Self::SystemStatus {
                timestamp,
                battery_raw,
                brake_engaged,
            } => (
                port::SYSTEM,
                SYS_STATUS,
                Payload::new()
                    .u32(*timestamp)
                    .i32(*battery_raw)
                    .u8(u8::from(*brake_engaged)),
            ),
            Self::LcdDump {
                timestamp,
                row,
                pixels,
            } => {
                let count = u8::try_from(pixels.len()).unwrap_or(u8::MAX);
                let kept = &pixels[..usize::from(count)];
                (
                    port::SYSTEM,
                    SYS_LCD_DUMP,
                    Payload::new()
                        .u32(*timestamp)
                        .u8(*row)
                        .u8(count)
                        .bytes(kept),
                )
            }
            Self::Motor(report) => (
                port::MOTION,
                MOT_SYSTEM_REPORT,
                Payload::new()
                    .u32(report.rv)
                    .u32(report.timestamp)
                    .u8(report.axis.number())
                    .i32(report.position_raw)
                    .i32(report.velocity_raw)
                    .u32(report.acceleration_raw)
                    .u32(report.torque),
            ),
            Self::Joystick {
                timestamp,
                x,
                y,
                buttons,
            } => (
                port::JOYSTICK,
                JSTK_GET_STATE,
                Payload::new().u32(*timestamp).i32(*x).i32(*y).u8(*buttons),
            ),
            Self::Sonar(report) => (
                port::SONAR,
                SONAR_REPORT,
                report.echoes.iter().fold(
                    Payload::new().u32(report.retval).u32(report.timestamp),
                    |payload, echo| payload.u8(echo.id).u16(echo.range_raw),
                ),
            ),
            Self::DioReportsAck { value, timestamp } => (
                port::DIO,
                DIO_REPORTS_REQ,
                Payload::new().u32(*value).u32(*timestamp),
            ),
            Self::Dio(report) => (
                port::DIO,
                match report.kind {
                    DioKind::Report => DIO_REPORT,
                    DioKind::Update => DIO_UPDATE,
                },
                Payload::new()
                    .u32(report.timestamp)
                    .u8(report.address)
                    .u16(report.data),
            ),
            Self::DioSetAck { retval, timestamp } => (
                port::DIO,
                DIO_SET,
                Payload::new().u32(*retval).u32(*timestamp),
            ),
            Self::Ir(report) => (
                port::IR,
                IR_REPORT,
                report.banks.iter().fold(
                    Payload::new().u8(report.declared_banks),
                    |payload, bank| {
                        payload
                            .u32(bank.timestamp)
                            .bytes(&bank.values)
                            .u8(bank.reserved)
                    },
                ),
            ),
        };
        Frame::from_parts(port, id, opcode, &payload.0)
    }

    /// The report a frame from the controller carries.
    ///
    /// # Errors
    /// If the port and opcode name no report, or the payload cannot hold it.
    pub fn from_frame(frame: &Frame) -> Result<Self, MessageError> {
        use opcode::*;
        let length = frame.payload().len();
        match (frame.port, frame.opcode) {
            (port::SYSTEM, SYS_STATUS) => {
                let read = expect_length(frame, length == 9, "9")?;
                Ok(Self::SystemStatus {
                    timestamp: read.u32(0),
                    battery_raw: read.i32(4),
                    brake_engaged: read.u8(8) != 0,
                })
            }
            (port::SYSTEM, SYS_LCD_DUMP) => {
                let read = expect_length(frame, length >= 6, "at least 6")?;
                let count = usize::from(read.u8(5));
                let read = expect_length(frame, length == 6 + count, "6 + its byte count")?;
                Ok(Self::LcdDump {
                    timestamp: read.u32(0),
                    row: read.u8(4),
                    pixels: read.0[6..].to_vec(),
                })
            }
            (port::MOTION, MOT_SYSTEM_REPORT) => {
                let read = expect_length(frame, length == 25, "25")?;
                Ok(Self::Motor(MotorReport {
                    rv: read.u32(0),
                    timestamp: read.u32(4),
                    axis: Axis::from_number(read.u8(8))?,
                    position_raw: read.i32(9),
                    velocity_raw: read.i32(13),
                    acceleration_raw: read.u32(17),
                    torque: read.u32(21),
                }))
            }
            (port::JOYSTICK, JSTK_GET_STATE) => {
                let read = expect_length(frame, length == 13, "13")?;
                Ok(Self::Joystick {
                    timestamp: read.u32(0),
                    x: read.i32(4),
                    y: read.i32(8),
                    buttons: read.u8(12),
                })
            }
            (port::SONAR, SONAR_REPORT) => {
                let read = expect_length(
                    frame,
                    length >= 8 && (length - 8).is_multiple_of(SONAR_RECORD_BYTES),
                    "8 + 3 per echo",
                )?;
                let echoes = read.0[8..]
                    .chunks_exact(SONAR_RECORD_BYTES)
                    .map(|record| SonarEcho {
                        id: record[0],
                        range_raw: u16::from_be_bytes([record[1], record[2]]),
                    })
                    .collect();
                Ok(Self::Sonar(SonarReport {
                    retval: read.u32(0),
                    timestamp: read.u32(4),
                    echoes,
                }))
            }
            (port::DIO, DIO_REPORTS_REQ) => {
                let read = expect_length(frame, length == 8, "8")?;
                Ok(Self::DioReportsAck {
                    value: read.u32(0),
                    timestamp: read.u32(4),
                })
            }
            (port::DIO, DIO_REPORT | DIO_UPDATE) => {
                // The drivers reject only shorter reports (rflex.md §3.3: N < 6, or
                // N < 7): a firmware's longer one is read for its first seven bytes.
                let read = expect_length(frame, length >= 7, "at least 7")?;
                Ok(Self::Dio(DioReport {
                    kind: if frame.opcode == DIO_REPORT {
                        DioKind::Report
                    } else {
                        DioKind::Update
                    },
                    timestamp: read.u32(0),
                    address: read.u8(4),
                    data: read.u16(5),
                }))
            }
            (port::DIO, DIO_SET) => {
                let read = expect_length(frame, length == 8, "8")?;
                Ok(Self::DioSetAck {
                    retval: read.u32(0),
                    timestamp: read.u32(4),
                })
            }
            (port::IR, IR_REPORT) => {
                let read = expect_length(
                    frame,
                    length >= 1 && (length - 1).is_multiple_of(IR_BANK_BYTES),
                    "1 + 13 per bank",
                )?;
                let banks = read.0[1..]
                    .chunks_exact(IR_BANK_BYTES)
                    .map(|bank| {
                        let bank = Reader(bank);
                        IrBank {
                            timestamp: bank.u32(0),
                            values: bank.array(4),
                            reserved: bank.u8(12),
                        }
                    })
                    .collect();
                Ok(Self::Ir(IrReport {
                    declared_banks: read.u8(0),
                    banks,
                }))
            }
            (port, opcode) => Err(MessageError::Unknown { port, opcode }),
        }
    }
}

/// The value nearest `raw` (the lower on a tie) none of whose four bytes is 0x1B.
///
/// The rFlex misbehaves when a commanded value holds 0x1B (rflex.md §4.3, §7.1: the
/// drivers patched the rotation's speed only, when its 16-bit halves' upper byte was
/// 0x1B); no host stuffs its frames, so here no byte of a speed, an acceleration or a
/// torque may be 0x1B. The nearest such value is at most 2²⁴ away, for a value whose top
/// byte is 0x1B, and 1 for one whose lowest byte is: a speed moves by a hair's breadth.
#[must_use]
pub fn escape_free_nearest(raw: u32) -> u32 {
    let (below, above) = (escape_free_below(raw), escape_free_above(raw));
    if above - raw < raw - below {
        above
    } else {
        below
    }
}

/// The largest value at or under `raw` none of whose bytes is 0x1B (for an acceleration
/// or a torque: a little gentler, never harsher).
#[must_use]
pub fn escape_free_below(raw: u32) -> u32 {
    let mut bytes = raw.to_be_bytes();
    if let Some(first) = bytes.iter().position(|&byte| byte == ESCAPE_BYTE) {
        bytes[first] = ESCAPE_BYTE - 1;
        for byte in &mut bytes[first + 1..] {
            *byte = 0xFF;
        }
    }
    u32::from_be_bytes(bytes)
}

/// The smallest value at or over `raw` none of whose bytes is 0x1B (the top byte of a
/// value holding 0x1B is at most 0x1B, so there is always one).
pub(crate) fn escape_free_above(raw: u32) -> u32 {
    let mut bytes = raw.to_be_bytes();
    if let Some(first) = bytes.iter().position(|&byte| byte == ESCAPE_BYTE) {
        bytes[first] = ESCAPE_BYTE + 1;
        for byte in &mut bytes[first + 1..] {
            *byte = 0x00;
        }
    }
    u32::from_be_bytes(bytes)
}

const ESCAPE_BYTE: u8 = crate::frame::ESCAPE;

impl AxisVelocity {
    /// The same command with no 0x1B in its speed, acceleration or torque: the speed
    /// moved to the nearest value without one, the acceleration and the torque down.
    #[must_use]
    pub fn escape_free(self) -> Self {
        Self {
            speed_raw: escape_free_nearest(self.speed_raw),
            acceleration_raw: escape_free_below(self.acceleration_raw),
            torque: escape_free_below(self.torque),
            ..self
        }
    }
}

/// One bit of the controller's digital outputs, as `--dispenser dio:ADDRESS[:BIT]` names
/// it: `dio:0x50:0` is bit 0 at DIO address 0x50. The address is decimal or `0x` hex,
/// 0–255; the bit 0–7, bit 0 when left out. Which address a device is wired to is the
/// robot's business: no source documents the rFlex's output addresses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct DioOutput {
    pub address: u8,
    /// 0–7 from [`DioOutput::parse`] and [`DioOutput::new`]; a larger bit set by hand
    /// gives an empty [`DioOutput::mask`], which the driver refuses to pulse.
    pub bit: u8,
}

/// A digital output that [`DioOutput::parse`] cannot read; it names the bad part.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DioSpecError {
    #[error("digital output `{spec}`: expected dio:ADDRESS[:BIT], e.g. dio:0x50:0")]
    NotDio { spec: String },
    #[error("digital output `{spec}`: address `{part}` is not a number 0-255 (decimal or 0x hex)")]
    BadAddress { spec: String, part: String },
    #[error("digital output `{spec}`: bit `{part}` is not a number 0-7")]
    BadBit { spec: String, part: String },
    #[error("digital output `{spec}`: unexpected `{part}` after the bit")]
    TrailingPart { spec: String, part: String },
    #[error(
        "digital output `{spec}`: address 0x1b would go out as a byte 0x1B, which the controller takes for a frame marker; wire the output to another address"
    )]
    EscapeAddress { spec: String },
}

impl DioOutput {
    /// Bits per DIO address.
    pub const BITS: u8 = 8;

    /// Bit `bit` at `address`.
    ///
    /// # Errors
    /// [`DioSpecError::BadBit`] for a bit past 7.
    pub fn new(address: u8, bit: u8) -> Result<Self, DioSpecError> {
        if address == ESCAPE_BYTE {
            Err(DioSpecError::EscapeAddress {
                spec: format!("dio:{address:#04x}:{bit}"),
            })
        } else if bit < Self::BITS {
            Ok(Self { address, bit })
        } else {
            Err(DioSpecError::BadBit {
                spec: format!("dio:{address:#04x}:{bit}"),
                part: bit.to_string(),
            })
        }
    }

    /// Reads `dio:ADDRESS[:BIT]`.
    ///
    /// # Errors
    /// A [`DioSpecError`] naming the part that is wrong.
    pub fn parse(spec: &str) -> Result<Self, DioSpecError> {
        let owned = || spec.to_owned();
        let mut parts = spec.trim().split(':');
        let scheme = parts.next().unwrap_or_default();
        let address_text = match parts.next() {
            Some(text) if scheme.eq_ignore_ascii_case("dio") => text,
            _ => return Err(DioSpecError::NotDio { spec: owned() }),
        };
        let address = parse_small_number(address_text)
            .and_then(|value| u8::try_from(value).ok())
            .ok_or_else(|| DioSpecError::BadAddress {
                spec: owned(),
                part: address_text.to_owned(),
            })?;
        let bit = match parts.next() {
            None => 0,
            Some(bit_text) => parse_small_number(bit_text)
                .and_then(|value| u8::try_from(value).ok())
                .filter(|bit| *bit < Self::BITS)
                .ok_or_else(|| DioSpecError::BadBit {
                    spec: owned(),
                    part: bit_text.to_owned(),
                })?,
        };
        if let Some(extra) = parts.next() {
            return Err(DioSpecError::TrailingPart {
                spec: owned(),
                part: extra.to_owned(),
            });
        }
        if address == ESCAPE_BYTE {
            return Err(DioSpecError::EscapeAddress { spec: owned() });
        }
        Ok(Self { address, bit })
    }

    /// The mask of [`Command::DioSet`] that touches this bit alone (empty past bit 7).
    #[must_use]
    pub fn mask(self) -> u8 {
        1_u8.checked_shl(u32::from(self.bit)).unwrap_or(0)
    }
}

impl std::fmt::Display for DioOutput {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "dio:{:#04x}:{}", self.address, self.bit)
    }
}

impl std::str::FromStr for DioOutput {
    type Err = DioSpecError;
    fn from_str(spec: &str) -> Result<Self, Self::Err> {
        Self::parse(spec)
    }
}

/// A decimal or `0x`-hex number of a few digits; `None` for anything else. Signs and
/// blanks are refused, which `u32::from_str` would let through (`+5`).
fn parse_small_number(text: &str) -> Option<u32> {
    let (digits, radix) = match text.strip_prefix("0x").or_else(|| text.strip_prefix("0X")) {
        Some(hex) => (hex, 16),
        None => (text, 10),
    };
    if digits.is_empty() || digits.len() > 8 || !digits.chars().all(|c| c.is_digit(radix)) {
        return None;
    }
    u32::from_str_radix(digits, radix).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hex(text: &str) -> Vec<u8> {
        text.split_whitespace()
            .filter(|token| *token != "|")
            .map(|token| u8::from_str_radix(token, 16).unwrap())
            .collect()
    }

    fn decode_one(bytes: &[u8]) -> Frame {
        let mut decoder = crate::Decoder::default();
        decoder.push(bytes);
        let frame = decoder.next_frame().unwrap().unwrap();
        assert!(decoder.next_frame().is_none());
        frame
    }

    #[test]
    fn velocity_pair_of_section_6_1() {
        let translation = Command::SetVelocity(AxisVelocity {
            axis: Axis::Translation,
            speed_raw: 6254,
            acceleration_raw: 3127,
            torque: 30000,
            forward: true,
        });
        assert_eq!(
            translation.to_frame().to_bytes(),
            hex(
                "1B 02 | 02 00 07 0E | 00 | 00 00 18 6E | 00 00 0C 37 | 00 00 75 30 | 01 | 02 | 1B 03"
            )
        );
        let mut rotation = AxisVelocity {
            axis: Axis::Rotation,
            speed_raw: 1425,
            acceleration_raw: 100_000,
            torque: 35000,
            forward: true,
        };
        assert_eq!(
            Command::SetVelocity(rotation).to_frame().to_bytes(),
            hex("1B 02 02 00 07 0E 01 00 00 05 91 00 01 86 A0 00 00 88 B8 01 88 1B 03")
        );
        rotation.forward = false;
        let reverse = Command::SetVelocity(rotation).to_frame().to_bytes();
        assert_eq!((reverse[19], reverse[20]), (0x00, 0x89));
    }

    #[test]
    fn sonar_commands_of_section_6_2() {
        let on = Command::SonarRun {
            echo_delay_us: 30000,
            ping_delay_us: 1250,
            set_delay_us: 0,
            mode: RUN_MODE_ON,
        };
        assert_eq!(
            on.to_frame().to_bytes(),
            hex("1B 02 04 04 00 0D 00 00 75 30 00 00 04 E2 00 00 00 00 02 AC 1B 03")
        );
        let off = Command::SonarRun {
            echo_delay_us: 0,
            ping_delay_us: 0,
            set_delay_us: 0,
            mode: RUN_MODE_OFF,
        };
        let mut expected = hex("1B 02 04 04 00 0D");
        expected.extend([0; 13]);
        expected.extend(hex("0D 1B 03"));
        assert_eq!(off.to_frame().to_bytes(), expected);
    }

    #[test]
    fn stream_and_zero_length_commands_of_sections_6_3_and_6_4() {
        let cases = [
            (
                Command::SystemReportRequest {
                    period_us: 100_000,
                    axis_mask: 3,
                },
                "1B 02 02 00 22 08 00 01 86 A0 00 00 00 03 0C 1B 03",
            ),
            (
                Command::SystemReportRequest {
                    period_us: 0,
                    axis_mask: 0,
                },
                "1B 02 02 00 22 08 00 00 00 00 00 00 00 00 28 1B 03",
            ),
            (Command::BrakeSet, "1B 02 02 00 0B 00 09 1B 03"),
            (Command::BrakeRelease, "1B 02 02 00 0C 00 0E 1B 03"),
            (Command::SetDefaults, "1B 02 02 00 0A 00 08 1B 03"),
            (Command::SystemStatusRequest, "1B 02 01 00 01 00 00 1B 03"),
            (Command::JoystickStateRequest, "1B 02 03 00 00 00 03 1B 03"),
            (
                Command::DioReportsRequest { period_us: 100_000 },
                "1B 02 05 00 00 04 00 01 86 A0 26 1B 03",
            ),
            (
                Command::IrRun {
                    parameters: [0, 70, 10, 20, 150],
                    mode: RUN_MODE_ON,
                },
                "1B 02 06 00 00 15 00 00 00 00 00 00 00 46 00 00 00 0A 00 00 00 14 00 00 00 96 02 DF 1B 03",
            ),
        ];
        for (command, bytes) in cases {
            let expected = hex(bytes);
            assert_eq!(command.to_frame().to_bytes(), expected, "{command:?}");
            assert_eq!(Command::from_frame(&decode_one(&expected)), Ok(command));
        }
    }

    #[test]
    fn sonar_report_of_section_6_5() {
        let frame = decode_one(&hex(
            "1B 02 04 37 02 0E 00 00 00 00 00 01 23 45 03 05 C2 13 02 E2 6F 1B 03",
        ));
        assert_eq!(frame.id, 0x37);
        let expected = Report::Sonar(SonarReport {
            retval: 0,
            timestamp: 0x12345,
            echoes: vec![
                SonarEcho {
                    id: 0x03,
                    range_raw: 1474,
                },
                SonarEcho {
                    id: 0x13,
                    range_raw: 738,
                },
            ],
        });
        assert_eq!(Report::from_frame(&frame), Ok(expected.clone()));
        assert_eq!(expected.to_frame(0x37), frame);
    }

    #[test]
    fn odometry_pair_of_section_6_6() {
        let axis0 = decode_one(&hex(
            "1B 02 02 38 21 19 00 00 00 00 00 01 23 45 00 00 02 62 C7 00 00 18 6E 00 00 0C 37 00 00 75 30 CA 1B 03",
        ));
        let axis1 = decode_one(&hex(
            "1B 02 02 39 21 19 00 00 00 00 00 01 23 45 01 FF FF E2 D6 FF FF FA 6F 00 01 86 A0 00 00 88 B8 D3 1B 03",
        ));
        let Ok(Report::Motor(translation)) = Report::from_frame(&axis0) else {
            panic!("axis 0 is a motor report");
        };
        assert_eq!(translation.axis, Axis::Translation);
        assert_eq!(translation.position_raw, 156_359);
        assert_eq!(translation.velocity_raw, 6254);
        let Ok(Report::Motor(rotation)) = Report::from_frame(&axis1) else {
            panic!("axis 1 is a motor report");
        };
        assert_eq!(rotation.axis, Axis::Rotation);
        assert_eq!(rotation.position_raw, -7466);
        assert_eq!(rotation.velocity_raw, -1425);
        assert_eq!(rotation.torque, 35000);
    }

    #[test]
    fn small_reports_of_section_6_7() {
        let status = decode_one(&hex(
            "1B 02 01 3A 01 09 00 01 23 45 00 00 09 2E 00 73 1B 03",
        ));
        assert_eq!(
            Report::from_frame(&status),
            Ok(Report::SystemStatus {
                timestamp: 0x12345,
                battery_raw: 2350,
                brake_engaged: false
            })
        );
        let bumper = decode_one(&hex("1B 02 05 3B 01 07 00 01 23 45 40 00 05 1A 1B 03"));
        assert_eq!(
            Report::from_frame(&bumper),
            Ok(Report::Dio(DioReport {
                kind: DioKind::Report,
                timestamp: 0x12345,
                address: 0x40,
                data: 0x0005
            }))
        );
        let ir = decode_one(&hex(
            "1B 02 06 3C 01 1B 00 02 00 01 23 45 64 65 66 67 68 69 6A 6B 80 00 01 23 45 6C 6D 6E 6F 70 71 72 73 80 22 1B 03",
        ));
        let Ok(Report::Ir(report)) = Report::from_frame(&ir) else {
            panic!("an IR report");
        };
        assert_eq!(report.declared_banks, 2);
        assert_eq!(
            report.banks[0].values,
            [0x64, 0x65, 0x66, 0x67, 0x68, 0x69, 0x6A, 0x6B]
        );
        assert_eq!(report.banks[1].values[7], 0x73);
        assert_eq!(report.banks[1].reserved, 0x80);
    }

    #[test]
    fn the_joystick_reply_byte_for_byte_and_its_wrong_lengths() {
        // Computed by hand from §2.1 and §3.3 (no §6 example exists for the reply): frame
        // id 3D, timestamp 0x12345, x = −40, y = 75, trigger held. XOR: 03^3D = 3E, ^00 =
        // 3E, ^0D = 33; ^00^01^23^45 = 54; ^FF^FF^FF^D8 = 73; ^00^00^00^4B = 38; ^01 = 39.
        let bytes =
            hex("1B 02 | 03 3D 00 0D | 00 01 23 45 | FF FF FF D8 | 00 00 00 4B | 01 | 39 | 1B 03");
        let reply = Report::Joystick {
            timestamp: 0x12345,
            x: -40,
            y: 75,
            buttons: 0x01,
        };
        let frame = decode_one(&bytes);
        assert_eq!(Report::from_frame(&frame), Ok(reply.clone()));
        assert_eq!(reply.to_frame(0x3D).to_bytes(), bytes);
        // The request has no payload; the reply is 13 bytes, no more and no less.
        for length in [0, 12, 14] {
            let wrong =
                Frame::new(port::JOYSTICK, 0, opcode::JSTK_GET_STATE, &vec![0; length]).unwrap();
            assert!(
                matches!(
                    Report::from_frame(&wrong),
                    Err(MessageError::WrongLength { port: 3, got, .. }) if got == length
                ),
                "{length}"
            );
        }
        let request_with_payload =
            Frame::new(port::JOYSTICK, 0, opcode::JSTK_GET_STATE, &[0]).unwrap();
        assert!(matches!(
            Command::from_frame(&request_with_payload),
            Err(MessageError::WrongLength { got: 1, .. })
        ));
    }

    #[test]
    fn dio_set_and_its_answer_byte_for_byte() {
        // Computed by hand from §2.1 (no §6 example exists for DIO_SET). Bit 0 on at
        // address 0x50: port 05, id 00, opcode 04, N 04, payload 50 00 01 01 (address,
        // offset, state, mask). XOR: 05^00 = 05, ^04 = 01, ^04 = 05, ^50 = 55, ^00 = 55,
        // ^01 = 54, ^01 = 55.
        let on = Command::DioSet {
            address: 0x50,
            offset: 0,
            state: 0x01,
            mask: 0x01,
        };
        let on_bytes = hex("1B 02 | 05 00 04 04 | 50 00 01 01 | 55 | 1B 03");
        // The same bit off: state 00, so the last XOR step (^01) is gone: 54.
        let off = Command::DioSet {
            address: 0x50,
            offset: 0,
            state: 0x00,
            mask: 0x01,
        };
        let off_bytes = hex("1B 02 | 05 00 04 04 | 50 00 00 01 | 54 | 1B 03");
        // Address 0x1B, bit 7: the host sends it verbatim as every host driver does
        // (§2.2), so the controller sees `1B 00`, which a stuffing reader would take for
        // one byte; the decoder's second, verbatim reading keeps the length right.
        // XOR: 05^00^04^04 = 05, ^1B = 1E, ^00 = 1E, ^80 = 9E, ^80 = 1E.
        let escape = Command::DioSet {
            address: 0x1B,
            offset: 0,
            state: 0x80,
            mask: 0x80,
        };
        let escape_bytes = hex("1B 02 | 05 00 04 04 | 1B 00 80 80 | 1E | 1B 03");
        for (command, bytes) in [(on, on_bytes), (off, off_bytes), (escape, escape_bytes)] {
            assert_eq!(command.to_frame().to_bytes(), bytes, "{command:?}");
            assert_eq!(Command::from_frame(&decode_one(&bytes)), Ok(command));
        }

        // The controller's 8-byte answer, frame id 07, retval 0, timestamp 0x1B2A: the
        // timestamp's 1B is stuffed as `1B 00` on the wire, while N and the XOR cover
        // the logical bytes. XOR: 05^07 = 02, ^04 = 06, ^08 = 0E, six zeros, ^1B = 15,
        // ^2A = 3F.
        let ack = Report::DioSetAck {
            retval: 0,
            timestamp: 0x1B2A,
        };
        let wire = hex("1B 02 | 05 07 04 08 | 00 00 00 00 00 00 1B 00 2A | 3F | 1B 03");
        let mut stuffed = Vec::new();
        ack.to_frame(0x07).write_to(&mut stuffed, true);
        assert_eq!(stuffed, wire);
        let frame = decode_one(&wire);
        assert_eq!(frame.payload().len(), 8);
        assert_eq!(Report::from_frame(&frame), Ok(ack));

        let short = Frame::new(port::DIO, 0, opcode::DIO_SET, &[0x50, 0, 1]).unwrap();
        assert!(matches!(
            Command::from_frame(&short),
            Err(MessageError::WrongLength { got: 3, .. })
        ));
        assert!(matches!(
            Report::from_frame(&short),
            Err(MessageError::WrongLength { got: 3, .. })
        ));
    }

    #[test]
    fn digital_outputs_parse_from_their_spec() {
        let output = DioOutput::parse("dio:0x50:0").unwrap();
        assert_eq!((output.address, output.bit, output.mask()), (0x50, 0, 0x01));
        assert_eq!(output.to_string(), "dio:0x50:0");
        assert_eq!(DioOutput::parse("dio:0x50"), Ok(output));
        assert_eq!(DioOutput::parse("DIO:80:0"), Ok(output));
        assert_eq!("dio:0X50".parse::<DioOutput>(), Ok(output));
        let top = DioOutput::parse("dio:255:7").unwrap();
        assert_eq!((top.address, top.mask()), (0xFF, 0x80));
        assert_eq!(top.to_string(), "dio:0xff:7");
        assert_eq!(DioOutput::parse(&top.to_string()), Ok(top));
        assert_eq!(
            DioOutput::parse("dio:5:3").unwrap().to_string(),
            "dio:0x05:3"
        );

        let part = |spec: &str| match DioOutput::parse(spec) {
            Err(
                DioSpecError::BadAddress { part, .. }
                | DioSpecError::BadBit { part, .. }
                | DioSpecError::TrailingPart { part, .. },
            ) => format!("part {part}"),
            Err(DioSpecError::NotDio { .. }) => "not dio".to_owned(),
            Err(DioSpecError::EscapeAddress { .. }) => "escape".to_owned(),
            Ok(output) => format!("accepted {output}"),
        };
        assert_eq!(part("dio:0x1b:2"), "escape");
        assert_eq!(part("dio:27"), "escape");
        assert_eq!(part("dio:256"), "part 256");
        assert_eq!(part("dio:0x100:0"), "part 0x100");
        assert_eq!(part("dio:+5"), "part +5");
        assert_eq!(part("dio:"), "part ");
        assert_eq!(part("dio:0x"), "part 0x");
        assert_eq!(part("dio:-1"), "part -1");
        assert_eq!(part("dio:0x50:8"), "part 8");
        assert_eq!(part("dio:0x50:"), "part ");
        assert_eq!(part("dio:0x50:x"), "part x");
        assert_eq!(part("dio:0x50:0:1"), "part 1");
        assert_eq!(part("gpio:0x50"), "not dio");
        assert_eq!(part("0x50"), "not dio");
        assert_eq!(part(""), "not dio");
        let message = DioOutput::parse("dio:0x50:9").unwrap_err().to_string();
        assert!(message.contains("bit `9`"), "{message}");
        assert!(DioOutput::new(0x50, 8).is_err());
        let by_hand = DioOutput {
            address: 0x50,
            bit: 8,
        };
        assert_eq!(by_hand.mask(), 0);
        assert_eq!(DioOutput::new(0x50, 0), Ok(output));
    }

    #[test]
    fn commanded_values_never_carry_an_escape_byte() {
        // 7000 = 0x1B58: its upper byte; the nearest clean value below is 0x1AFF.
        assert_eq!(escape_free_nearest(7000), 0x1AFF);
        assert_eq!(escape_free_nearest(0x1B80), 0x1C00);
        assert_eq!(escape_free_nearest(1425), 1425);
        // The lowest byte: one raw unit away.
        assert_eq!(escape_free_nearest(0x0000_011B), 0x0000_011A);
        assert_eq!(escape_free_nearest(0x1B05_0000), 0x1AFF_FFFF);
        assert_eq!(escape_free_below(0x1B90_1B01), 0x1AFF_FFFF);
        assert_eq!(escape_free_below(0x0000_1B00), 0x0000_1AFF);
        for raw in (0..=0x3_0000_u32).chain([u32::MAX, 0x1B1B_1B1B, 0xFF1B_FFFF]) {
            for clean in [escape_free_nearest(raw), escape_free_below(raw)] {
                assert!(
                    !clean.to_be_bytes().contains(&0x1B),
                    "{raw:#x} → {clean:#x}"
                );
            }
            assert!(escape_free_below(raw) <= raw);
        }
    }

    #[test]
    fn a_checksum_of_0x1b_moves_to_the_next_host_id() {
        // A translation at speed 0x11 with accel 0 and torque 0 has the checksum
        // 02 ^ 00 ^ 07 ^ 0E ^ 00 ^ 11 ^ 01 = 0x1B: sent with id 1 its checksum is 0x1A.
        let command = Command::SetVelocity(AxisVelocity {
            axis: Axis::Translation,
            speed_raw: 0x11,
            acceleration_raw: 0,
            torque: 0,
            forward: true,
        });
        let frame = command.to_frame();
        assert_eq!(frame.id, 1);
        assert_eq!(frame.checksum(), 0x1A);
        assert!(command.is_escape_free());
        assert_eq!(Command::from_frame(&frame), Ok(command));
    }

    #[test]
    fn wrong_lengths_and_unknown_opcodes_are_errors() {
        let short = Frame::new(port::MOTION, 0, opcode::MOT_SYSTEM_REPORT, &[0; 24]).unwrap();
        assert!(matches!(
            Report::from_frame(&short),
            Err(MessageError::WrongLength { got: 24, .. })
        ));
        let unknown = Frame::new(port::MOTION, 0, 0x41, &[]).unwrap();
        assert_eq!(
            Report::from_frame(&unknown),
            Err(MessageError::Unknown {
                port: 2,
                opcode: 0x41
            })
        );
        let bad_axis = Frame::new(port::MOTION, 0, opcode::MOT_SYSTEM_REPORT, &{
            let mut payload = [0; 25];
            payload[8] = 2;
            payload
        })
        .unwrap();
        assert_eq!(
            Report::from_frame(&bad_axis),
            Err(MessageError::UnknownAxis(2))
        );
    }
}
