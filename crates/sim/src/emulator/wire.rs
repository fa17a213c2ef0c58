//! The virtual rFlex controller's own codec, written from the byte tables of
//! shared/protocols/rflex.md (§2 framing, §3 payloads) and nothing else: it shares no
//! code with `mage-rflex`, so that a bug in the driver's codec shows up as a disagreement
//! between the two instead of passing every end-to-end test both ways.
//!
//! A frame is `1B 02 | port id opcode N | N payload bytes | checksum | 1B 03`, with the
//! checksum the XOR of port … last payload byte, and every multi-byte field big-endian
//! (§2.1). The two directions are not read alike:
//!
//! - **Host frames are read strictly.** No driver stuffs its output, and a 0x1B inside a
//!   host frame makes the real controller misbehave (§2.2, §7.1: the rotation-speed
//!   workaround of every driver exists for it). So a raw 0x1B between the STX and the
//!   trailer is a [`ProtocolError::UnstuffedEscape`] and the frame is not acted on.
//!   Whether the controller takes a stuffed `1B 00` from a host no source has tried
//!   (§2.2); this controller reads it as one literal 0x1B, the convention of its own
//!   output [design]. The length byte and the XOR must match (§2.1) and the payload must
//!   have its opcode's layout (§3.3).
//! - **Reports are written** with every 0x1B after the STX stuffed as `1B 00`, length and
//!   checksum over the logical bytes (§2.2's conclusion, §8), or verbatim for a
//!   Player-style controller.

pub(crate) const ESCAPE: u8 = 0x1B;
pub(crate) const START: u8 = 0x02;
pub(crate) const END: u8 = 0x03;
/// The byte after an escape that makes it a literal 0x1B (§2.2).
pub(crate) const STUFFED: u8 = 0x00;

/// The module numbers of §3.1.
pub(crate) mod port {
    pub(crate) const SYS: u8 = 1;
    pub(crate) const MOT: u8 = 2;
    pub(crate) const JSTK: u8 = 3;
    pub(crate) const SONAR: u8 = 4;
    pub(crate) const DIO: u8 = 5;
    pub(crate) const IR: u8 = 6;
}

/// The opcodes of §3.2 this controller speaks, by port.
pub(crate) mod op {
    pub(crate) const SYS_STATUS: u8 = 0x01;
    pub(crate) const MOT_AXIS_SET_DIR: u8 = 0x07;
    pub(crate) const MOT_AXIS_SET_POS: u8 = 0x08;
    pub(crate) const MOT_SET_DEFAULTS: u8 = 0x0A;
    pub(crate) const MOT_BRAKE_SET: u8 = 0x0B;
    pub(crate) const MOT_BRAKE_RELEASE: u8 = 0x0C;
    pub(crate) const MOT_SYSTEM_REPORT: u8 = 0x21;
    pub(crate) const MOT_SYSTEM_REPORT_REQ: u8 = 0x22;
    pub(crate) const JSTK_GET_STATE: u8 = 0x00;
    pub(crate) const SONAR_RUN: u8 = 0x00;
    pub(crate) const SONAR_REPORT: u8 = 0x02;
    pub(crate) const DIO_REPORTS_REQ: u8 = 0x00;
    pub(crate) const DIO_REPORT: u8 = 0x01;
    pub(crate) const DIO_SET: u8 = 0x04;
    pub(crate) const IR_RUN: u8 = 0x00;
    pub(crate) const IR_REPORT: u8 = 0x01;
}

/// SONAR_RUN and IR_RUN's mode byte (§3.3): 2 on, 0 off; nothing else is sent.
pub(crate) const RUN_ON: u8 = 2;
pub(crate) const RUN_OFF: u8 = 0;

/// Port, id, opcode and length: the logical bytes before the payload.
const HEADER_BYTES: usize = 4;
/// The longest logical body: header, a 255-byte payload, the checksum (§2.1).
const MAX_BODY_BYTES: usize = HEADER_BYTES + 255 + 1;

/// Why a host frame was not acted on. Each is counted in
/// [`ProtocolErrorCounts`](super::ProtocolErrorCounts).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ProtocolError {
    /// The XOR of port … payload is not the checksum byte (§2.1).
    #[error("bad checksum: frame says {got:#04x}, bytes give {computed:#04x}")]
    BadChecksum { computed: u8, got: u8 },
    /// The frame's logical length is not its length byte + 9 (§2.1), or the payload is
    /// not as long as its opcode's layout (§3.3).
    #[error("bad length: {got} payload bytes where {expected} belong")]
    BadLength { expected: usize, got: usize },
    /// No command of §3.2 on this port with this opcode, or one only a controller sends.
    #[error("unknown opcode {opcode:#04x} on port {port}")]
    UnknownOpcode { port: u8, opcode: u8 },
    /// A raw 0x1B inside the frame, at this frame offset (0 is the first `1B` of the
    /// header), followed by `next`: the controller takes it for an escape (§2.2, §7.1).
    #[error("unstuffed 0x1B at frame offset {offset} (followed by {next:#04x})")]
    UnstuffedEscape { offset: usize, next: u8 },
    /// A new `1B 02` began before this frame's trailer, or the frame outgrew any payload
    /// the length byte can announce.
    #[error("frame cut short after {got} bytes")]
    Truncated { got: usize },
    /// A field outside what §3.3 says drivers send (an axis other than 0 or 1, a
    /// direction other than 0 or 1, a run mode other than 0 or 2).
    #[error(
        "port {port} opcode {opcode:#04x}: {field} = {value} is not a value the controller takes"
    )]
    BadValue {
        port: u8,
        opcode: u8,
        field: &'static str,
        value: u32,
    },
}

/// One host frame as the controller's receiver read it: logical bytes, checksum checked.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct HostFrame {
    pub(crate) port: u8,
    pub(crate) id: u8,
    pub(crate) opcode: u8,
    pub(crate) payload: Vec<u8>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ReadState {
    /// Between frames: waiting for `1B`.
    Hunting,
    /// Between frames, after a `1B`: `02` starts a frame.
    HuntingEscape,
    Body,
    /// Inside a frame, after a `1B`.
    BodyEscape,
}

/// The controller's receiver: bytes in, host frames (or why not) out, partial frames
/// kept across reads.
#[derive(Debug)]
pub(crate) struct HostDecoder {
    state: ReadState,
    /// Logical bytes from the port byte on, checksum included.
    body: Vec<u8>,
    /// `1B 00` pairs read as one literal 0x1B, and where the first began (frame offset).
    stuffed_pairs: usize,
    first_stuffed_at: Option<usize>,
    /// The first raw escape of this frame.
    raw_escape: Option<(usize, u8)>,
    /// Bytes outside any frame.
    stray_bytes: u64,
}

impl Default for HostDecoder {
    fn default() -> Self {
        Self {
            state: ReadState::Hunting,
            body: Vec::with_capacity(64),
            stuffed_pairs: 0,
            first_stuffed_at: None,
            raw_escape: None,
            stray_bytes: 0,
        }
    }
}

impl HostDecoder {
    /// Bytes seen outside any frame so far.
    pub(crate) fn stray_bytes(&self) -> u64 {
        self.stray_bytes
    }

    fn start_body(&mut self) {
        self.body.clear();
        self.stuffed_pairs = 0;
        self.first_stuffed_at = None;
        self.raw_escape = None;
    }

    /// The frame offset the next logical byte lands at, counting the wire's bytes: the
    /// two header bytes, the body so far, one extra byte per stuffed pair.
    fn wire_offset(&self) -> usize {
        2 + self.body.len() + self.stuffed_pairs
    }

    /// Takes one byte; a frame (or why one failed) when it completes one.
    pub(crate) fn push(&mut self, byte: u8) -> Option<Result<HostFrame, ProtocolError>> {
        match self.state {
            ReadState::Hunting => {
                if byte == ESCAPE {
                    self.state = ReadState::HuntingEscape;
                } else {
                    self.stray_bytes += 1;
                }
                None
            }
            ReadState::HuntingEscape => {
                match byte {
                    START => {
                        self.start_body();
                        self.state = ReadState::Body;
                    }
                    // `1B 1B 02` is a frame start after a stray escape (§2.3, step 1).
                    ESCAPE => self.stray_bytes += 1,
                    _ => {
                        self.stray_bytes += 2;
                        self.state = ReadState::Hunting;
                    }
                }
                None
            }
            ReadState::Body => {
                if byte == ESCAPE {
                    self.state = ReadState::BodyEscape;
                    None
                } else {
                    self.take(byte)
                }
            }
            ReadState::BodyEscape => match byte {
                STUFFED => {
                    if self.first_stuffed_at.is_none() {
                        self.first_stuffed_at = Some(self.wire_offset());
                    }
                    self.stuffed_pairs += 1;
                    self.state = ReadState::Body;
                    self.take(ESCAPE)
                }
                END => {
                    self.state = ReadState::Hunting;
                    Some(self.finish())
                }
                START => {
                    // A frame that never saw its trailer; the new one starts here.
                    let got = self.wire_offset();
                    self.start_body();
                    self.state = ReadState::Body;
                    Some(Err(ProtocolError::Truncated { got }))
                }
                ESCAPE => {
                    // The first escape was a raw data byte; the second may be an escape.
                    self.note_raw_escape(ESCAPE);
                    self.take(ESCAPE)
                }
                other => {
                    self.note_raw_escape(other);
                    self.state = ReadState::Body;
                    self.take(ESCAPE).or_else(|| self.take(other))
                }
            },
        }
    }

    fn note_raw_escape(&mut self, next: u8) {
        if self.raw_escape.is_none() {
            self.raw_escape = Some((self.wire_offset(), next));
        }
    }

    /// One logical body byte; an error if the frame outgrew every possible length.
    fn take(&mut self, byte: u8) -> Option<Result<HostFrame, ProtocolError>> {
        if self.body.len() >= MAX_BODY_BYTES {
            let got = self.wire_offset();
            self.start_body();
            self.state = ReadState::Hunting;
            return Some(Err(ProtocolError::Truncated { got }));
        }
        self.body.push(byte);
        None
    }

    /// The trailer came: check the frame (§2.1) and hand it over.
    fn finish(&mut self) -> Result<HostFrame, ProtocolError> {
        let result = self.check(&self.body);
        self.start_body();
        result
    }

    fn check(&self, body: &[u8]) -> Result<HostFrame, ProtocolError> {
        if let Some((offset, next)) = self.raw_escape {
            return Err(ProtocolError::UnstuffedEscape { offset, next });
        }
        let Some(&[port, id, opcode, length]) = body.first_chunk::<HEADER_BYTES>() else {
            return Err(ProtocolError::BadLength {
                expected: 0,
                got: body.len().saturating_sub(HEADER_BYTES),
            });
        };
        let expected = usize::from(length);
        let wanted_body = HEADER_BYTES + expected + 1;
        if body.len() != wanted_body {
            // A host that sent a raw 0x1B followed by 0x00 lost one byte to the
            // un-stuffing: counting each pair as the two raw bytes it was would make the
            // length right. That is the escape's fault, not the length's.
            let raw_would_fit =
                body.len() < wanted_body && body.len() + self.stuffed_pairs >= wanted_body;
            if let (true, Some(offset)) = (raw_would_fit, self.first_stuffed_at) {
                return Err(ProtocolError::UnstuffedEscape {
                    offset,
                    next: STUFFED,
                });
            }
            return Err(ProtocolError::BadLength {
                expected,
                got: body.len().saturating_sub(HEADER_BYTES + 1),
            });
        }
        let (covered, checksum) = body.split_at(wanted_body - 1);
        let computed = xor(covered);
        if computed != checksum[0] {
            return Err(ProtocolError::BadChecksum {
                computed,
                got: checksum[0],
            });
        }
        Ok(HostFrame {
            port,
            id,
            opcode,
            payload: covered[HEADER_BYTES..].to_vec(),
        })
    }
}

/// The frame checksum: XOR of every covered byte (§2.1).
pub(crate) fn xor(bytes: &[u8]) -> u8 {
    bytes.iter().fold(0, |sum, byte| sum ^ byte)
}

/// What a host asks of the controller (§3.2, H→C), raw units as on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum HostCommand {
    /// SYS_STATUS request (port 1, op 1, N 0).
    SystemStatus,
    /// MOT_AXIS_SET_DIR (port 2, op 7, N 14).
    SetDirection {
        axis: u8,
        speed_raw: u32,
        acceleration_raw: u32,
        torque: u32,
        /// The direction byte: 1 for a commanded value ≥ 0.
        non_negative: bool,
    },
    /// MOT_AXIS_SET_POS (port 2, op 8, N 17); its effect is undocumented.
    SetPosition {
        axis: u8,
        velocity_raw: u32,
        acceleration_raw: u32,
        torque: u32,
        position_raw: u32,
    },
    /// MOT_SET_DEFAULTS (port 2, op 10, N 0).
    SetDefaults,
    /// MOT_BRAKE_SET (port 2, op 11, N 0).
    BrakeSet,
    /// MOT_BRAKE_RELEASE (port 2, op 12, N 0).
    BrakeRelease,
    /// MOT_SYSTEM_REPORT_REQ (port 2, op 34, N 8).
    SystemReportRequest { period_us: u32, axis_mask: u32 },
    /// JSTK_GET_STATE request (port 3, op 0, N 0).
    JoystickState,
    /// SONAR_RUN (port 4, op 0, N 13).
    SonarRun {
        echo_delay_us: u32,
        ping_delay_us: u32,
        set_delay_us: u32,
        on: bool,
    },
    /// DIO_REPORTS_REQ (port 5, op 0, N 4).
    DioReportsRequest { period_us: u32 },
    /// DIO_SET (port 5, op 4, N 4). §3.2 gives only its length (from P-txt); the field
    /// order (address, offset, state, mask) is mage's, the one thing of a payload this
    /// controller takes from the host software's design rather than from the notes.
    DioSet {
        address: u8,
        offset: u8,
        state: u8,
        mask: u8,
    },
    /// IR_RUN (port 6, op 0, N 21): five undocumented u32 and a mode.
    IrRun { parameters: [u32; 5], on: bool },
}

/// Big-endian fields of a payload whose length was checked.
struct Fields<'a>(&'a [u8]);

impl Fields<'_> {
    fn u8(&self, at: usize) -> u8 {
        self.0.get(at).copied().unwrap_or(0)
    }

    fn u32(&self, at: usize) -> u32 {
        self.0
            .get(at..at + 4)
            .and_then(|bytes| bytes.first_chunk::<4>())
            .map_or(0, |bytes| u32::from_be_bytes(*bytes))
    }
}

impl HostCommand {
    /// The command a checked host frame carries.
    ///
    /// # Errors
    /// An opcode no host sends on that port, a payload not of its layout's length, or a
    /// field the controller does not take.
    pub(crate) fn parse(frame: &HostFrame) -> Result<Self, ProtocolError> {
        let HostFrame {
            port,
            opcode,
            payload,
            ..
        } = frame;
        let (port, opcode) = (*port, *opcode);
        let fields = Fields(payload);
        let length = |expected: usize| {
            if payload.len() == expected {
                Ok(())
            } else {
                Err(ProtocolError::BadLength {
                    expected,
                    got: payload.len(),
                })
            }
        };
        let bad = |field: &'static str, value: u32| ProtocolError::BadValue {
            port,
            opcode,
            field,
            value,
        };
        let axis = |value: u8| {
            if value <= 1 {
                Ok(value)
            } else {
                Err(bad("axis", u32::from(value)))
            }
        };
        let run_mode = |value: u8| match value {
            RUN_ON => Ok(true),
            RUN_OFF => Ok(false),
            other => Err(bad("mode", u32::from(other))),
        };
        match (port, opcode) {
            (port::SYS, op::SYS_STATUS) => length(0).map(|()| Self::SystemStatus),
            (port::MOT, op::MOT_AXIS_SET_DIR) => {
                length(14)?;
                let non_negative = match fields.u8(13) {
                    1 => true,
                    0 => false,
                    other => return Err(bad("direction", u32::from(other))),
                };
                Ok(Self::SetDirection {
                    axis: axis(fields.u8(0))?,
                    speed_raw: fields.u32(1),
                    acceleration_raw: fields.u32(5),
                    torque: fields.u32(9),
                    non_negative,
                })
            }
            (port::MOT, op::MOT_AXIS_SET_POS) => {
                length(17)?;
                Ok(Self::SetPosition {
                    axis: axis(fields.u8(0))?,
                    velocity_raw: fields.u32(1),
                    acceleration_raw: fields.u32(5),
                    torque: fields.u32(9),
                    position_raw: fields.u32(13),
                })
            }
            (port::MOT, op::MOT_SET_DEFAULTS) => length(0).map(|()| Self::SetDefaults),
            (port::MOT, op::MOT_BRAKE_SET) => length(0).map(|()| Self::BrakeSet),
            (port::MOT, op::MOT_BRAKE_RELEASE) => length(0).map(|()| Self::BrakeRelease),
            (port::MOT, op::MOT_SYSTEM_REPORT_REQ) => {
                length(8)?;
                Ok(Self::SystemReportRequest {
                    period_us: fields.u32(0),
                    axis_mask: fields.u32(4),
                })
            }
            (port::JSTK, op::JSTK_GET_STATE) => length(0).map(|()| Self::JoystickState),
            (port::SONAR, op::SONAR_RUN) => {
                length(13)?;
                Ok(Self::SonarRun {
                    echo_delay_us: fields.u32(0),
                    ping_delay_us: fields.u32(4),
                    set_delay_us: fields.u32(8),
                    on: run_mode(fields.u8(12))?,
                })
            }
            (port::DIO, op::DIO_REPORTS_REQ) => {
                length(4)?;
                Ok(Self::DioReportsRequest {
                    period_us: fields.u32(0),
                })
            }
            (port::DIO, op::DIO_SET) => {
                length(4)?;
                Ok(Self::DioSet {
                    address: fields.u8(0),
                    offset: fields.u8(1),
                    state: fields.u8(2),
                    mask: fields.u8(3),
                })
            }
            (port::IR, op::IR_RUN) => {
                length(21)?;
                Ok(Self::IrRun {
                    parameters: [0, 4, 8, 12, 16].map(|at| fields.u32(at)),
                    on: run_mode(fields.u8(20))?,
                })
            }
            (port, opcode) => Err(ProtocolError::UnknownOpcode { port, opcode }),
        }
    }
}

/// One sonar record of a SONAR_REPORT: an id (16 per board, §5.2) and a raw range.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Echo {
    pub(crate) id: u8,
    pub(crate) range_raw: u16,
}

/// One IR bank of an IR_REPORT: its timestamp, eight values, the reserved byte.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct IrBankValues {
    pub(crate) timestamp: u32,
    pub(crate) values: [u8; 8],
    pub(crate) reserved: u8,
}

/// What the controller sends (§3.2, C→H), raw units as on the wire.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum ControllerReport {
    /// SYS_STATUS reply (port 1, op 1, N 9).
    SystemStatus {
        timestamp: u32,
        battery_raw: i32,
        brake_engaged: bool,
    },
    /// MOT_SYSTEM_REPORT (port 2, op 33, N 25), one per axis.
    Motor {
        rv: u32,
        timestamp: u32,
        axis: u8,
        position_raw: i32,
        velocity_raw: i32,
        acceleration_raw: u32,
        torque: u32,
    },
    /// JSTK_GET_STATE reply (port 3, op 0, N 13).
    Joystick {
        timestamp: u32,
        x: i32,
        y: i32,
        buttons: u8,
    },
    /// SONAR_REPORT (port 4, op 2, N 8 + 3k).
    Sonar {
        retval: u32,
        timestamp: u32,
        echoes: Vec<Echo>,
    },
    /// DIO_REPORTS_REQ reply (port 5, op 0, N 8): an unknown u32 and a timestamp.
    DioReportsAck { value: u32, timestamp: u32 },
    /// DIO_REPORT (port 5, op 1, N 7).
    Dio {
        timestamp: u32,
        address: u8,
        data: u16,
    },
    /// DIO_SET reply (port 5, op 4, N 8).
    DioSetAck { retval: u32, timestamp: u32 },
    /// IR_REPORT (port 6, op 1, N 1 + 13b).
    Ir {
        declared_banks: u8,
        banks: Vec<IrBankValues>,
    },
}

impl ControllerReport {
    /// Port, opcode and the logical payload.
    pub(crate) fn parts(&self) -> (u8, u8, Vec<u8>) {
        let mut payload = Vec::with_capacity(32);
        let (port, opcode) = match self {
            Self::SystemStatus {
                timestamp,
                battery_raw,
                brake_engaged,
            } => {
                payload.extend_from_slice(&timestamp.to_be_bytes());
                payload.extend_from_slice(&battery_raw.to_be_bytes());
                payload.push(u8::from(*brake_engaged));
                (port::SYS, op::SYS_STATUS)
            }
            Self::Motor {
                rv,
                timestamp,
                axis,
                position_raw,
                velocity_raw,
                acceleration_raw,
                torque,
            } => {
                payload.extend_from_slice(&rv.to_be_bytes());
                payload.extend_from_slice(&timestamp.to_be_bytes());
                payload.push(*axis);
                payload.extend_from_slice(&position_raw.to_be_bytes());
                payload.extend_from_slice(&velocity_raw.to_be_bytes());
                payload.extend_from_slice(&acceleration_raw.to_be_bytes());
                payload.extend_from_slice(&torque.to_be_bytes());
                (port::MOT, op::MOT_SYSTEM_REPORT)
            }
            Self::Joystick {
                timestamp,
                x,
                y,
                buttons,
            } => {
                payload.extend_from_slice(&timestamp.to_be_bytes());
                payload.extend_from_slice(&x.to_be_bytes());
                payload.extend_from_slice(&y.to_be_bytes());
                payload.push(*buttons);
                (port::JSTK, op::JSTK_GET_STATE)
            }
            Self::Sonar {
                retval,
                timestamp,
                echoes,
            } => {
                payload.extend_from_slice(&retval.to_be_bytes());
                payload.extend_from_slice(&timestamp.to_be_bytes());
                for echo in echoes {
                    payload.push(echo.id);
                    payload.extend_from_slice(&echo.range_raw.to_be_bytes());
                }
                (port::SONAR, op::SONAR_REPORT)
            }
            Self::DioReportsAck { value, timestamp } => {
                payload.extend_from_slice(&value.to_be_bytes());
                payload.extend_from_slice(&timestamp.to_be_bytes());
                (port::DIO, op::DIO_REPORTS_REQ)
            }
            Self::Dio {
                timestamp,
                address,
                data,
            } => {
                payload.extend_from_slice(&timestamp.to_be_bytes());
                payload.push(*address);
                payload.extend_from_slice(&data.to_be_bytes());
                (port::DIO, op::DIO_REPORT)
            }
            Self::DioSetAck { retval, timestamp } => {
                payload.extend_from_slice(&retval.to_be_bytes());
                payload.extend_from_slice(&timestamp.to_be_bytes());
                (port::DIO, op::DIO_SET)
            }
            Self::Ir {
                declared_banks,
                banks,
            } => {
                payload.push(*declared_banks);
                for bank in banks {
                    payload.extend_from_slice(&bank.timestamp.to_be_bytes());
                    payload.extend_from_slice(&bank.values);
                    payload.push(bank.reserved);
                }
                (port::IR, op::IR_REPORT)
            }
        };
        (port, opcode, payload)
    }

    /// Appends the report's frame with this id, stuffed (`1B 00`) or verbatim.
    pub(crate) fn write(&self, id: u8, stuff: bool, out: &mut Vec<u8>) {
        let (port, opcode, payload) = self.parts();
        write_frame(port, id, opcode, &payload, stuff, out);
    }
}

/// Appends one frame. A payload longer than the length byte can say is cut at 255
/// bytes: no report of this controller comes near it (the largest, a B21r's IR, is 79).
pub(crate) fn write_frame(
    port: u8,
    id: u8,
    opcode: u8,
    payload: &[u8],
    stuff: bool,
    out: &mut Vec<u8>,
) {
    let payload = &payload[..payload.len().min(255)];
    let length = u8::try_from(payload.len()).unwrap_or(u8::MAX);
    let mut body = Vec::with_capacity(payload.len() + HEADER_BYTES + 1);
    body.extend_from_slice(&[port, id, opcode, length]);
    body.extend_from_slice(payload);
    body.push(xor(&body));
    out.extend_from_slice(&[ESCAPE, START]);
    for byte in body {
        out.push(byte);
        if stuff && byte == ESCAPE {
            out.push(STUFFED);
        }
    }
    out.extend_from_slice(&[ESCAPE, END]);
}

#[cfg(test)]
mod tests {
    //! Golden vectors: every worked example of rflex.md §6, both ways through this codec
    //! (a host-side encoder and a report decoder exist here, for the tests only).

    use super::*;

    /// Hex bytes from the notes' spelling: `"1B 02 | 02 00"`, bars and spaces ignored.
    fn hex(text: &str) -> Vec<u8> {
        text.split(|c: char| c.is_whitespace() || c == '|')
            .filter(|word| !word.is_empty())
            .map(|word| u8::from_str_radix(word, 16).expect("a hex byte"))
            .collect()
    }

    /// A host's frame for a command, verbatim as every driver sends (§2.2).
    fn host_frame(command: &HostCommand, id: u8) -> Vec<u8> {
        let mut payload = Vec::new();
        let u32s = |values: &[u32], payload: &mut Vec<u8>| {
            for value in values {
                payload.extend_from_slice(&value.to_be_bytes());
            }
        };
        let (port, opcode) = match *command {
            HostCommand::SystemStatus => (port::SYS, op::SYS_STATUS),
            HostCommand::SetDirection {
                axis,
                speed_raw,
                acceleration_raw,
                torque,
                non_negative,
            } => {
                payload.push(axis);
                u32s(&[speed_raw, acceleration_raw, torque], &mut payload);
                payload.push(u8::from(non_negative));
                (port::MOT, op::MOT_AXIS_SET_DIR)
            }
            HostCommand::SetPosition {
                axis,
                velocity_raw,
                acceleration_raw,
                torque,
                position_raw,
            } => {
                payload.push(axis);
                u32s(
                    &[velocity_raw, acceleration_raw, torque, position_raw],
                    &mut payload,
                );
                (port::MOT, op::MOT_AXIS_SET_POS)
            }
            HostCommand::SetDefaults => (port::MOT, op::MOT_SET_DEFAULTS),
            HostCommand::BrakeSet => (port::MOT, op::MOT_BRAKE_SET),
            HostCommand::BrakeRelease => (port::MOT, op::MOT_BRAKE_RELEASE),
            HostCommand::SystemReportRequest {
                period_us,
                axis_mask,
            } => {
                u32s(&[period_us, axis_mask], &mut payload);
                (port::MOT, op::MOT_SYSTEM_REPORT_REQ)
            }
            HostCommand::JoystickState => (port::JSTK, op::JSTK_GET_STATE),
            HostCommand::SonarRun {
                echo_delay_us,
                ping_delay_us,
                set_delay_us,
                on,
            } => {
                u32s(&[echo_delay_us, ping_delay_us, set_delay_us], &mut payload);
                payload.push(if on { RUN_ON } else { RUN_OFF });
                (port::SONAR, op::SONAR_RUN)
            }
            HostCommand::DioReportsRequest { period_us } => {
                u32s(&[period_us], &mut payload);
                (port::DIO, op::DIO_REPORTS_REQ)
            }
            HostCommand::DioSet {
                address,
                offset,
                state,
                mask,
            } => {
                payload.extend_from_slice(&[address, offset, state, mask]);
                (port::DIO, op::DIO_SET)
            }
            HostCommand::IrRun { parameters, on } => {
                u32s(&parameters, &mut payload);
                payload.push(if on { RUN_ON } else { RUN_OFF });
                (port::IR, op::IR_RUN)
            }
        };
        let mut out = Vec::new();
        write_frame(port, id, opcode, &payload, false, &mut out);
        out
    }

    /// Everything the controller's receiver makes of the bytes.
    fn decode(bytes: &[u8]) -> Vec<Result<HostCommand, ProtocolError>> {
        let mut decoder = HostDecoder::default();
        bytes
            .iter()
            .filter_map(|&byte| decoder.push(byte))
            .map(|frame| frame.and_then(|frame| HostCommand::parse(&frame)))
            .collect()
    }

    /// A host's reading of a report frame: tolerant un-stuffing (`1B 00` → `1B`), the
    /// length and XOR checked. Returns the id and the report.
    fn read_report(bytes: &[u8]) -> (u8, ControllerReport) {
        assert_eq!(bytes[..2], [ESCAPE, START]);
        assert_eq!(bytes[bytes.len() - 2..], [ESCAPE, END]);
        let mut body = Vec::new();
        let mut wire = bytes[2..bytes.len() - 2].iter();
        while let Some(&byte) = wire.next() {
            body.push(byte);
            if byte == ESCAPE {
                assert_eq!(wire.next(), Some(&STUFFED), "a stuffed escape");
            }
        }
        let length = usize::from(body[3]);
        assert_eq!(body.len(), length + 5, "length byte");
        assert_eq!(xor(&body[..length + 4]), body[length + 4], "checksum");
        let payload = &body[4..4 + length];
        let fields = Fields(payload);
        let i32_at = |at: usize| fields.u32(at).cast_signed();
        let report = match (body[0], body[2]) {
            (port::SYS, op::SYS_STATUS) => ControllerReport::SystemStatus {
                timestamp: fields.u32(0),
                battery_raw: i32_at(4),
                brake_engaged: fields.u8(8) != 0,
            },
            (port::MOT, op::MOT_SYSTEM_REPORT) => ControllerReport::Motor {
                rv: fields.u32(0),
                timestamp: fields.u32(4),
                axis: fields.u8(8),
                position_raw: i32_at(9),
                velocity_raw: i32_at(13),
                acceleration_raw: fields.u32(17),
                torque: fields.u32(21),
            },
            (port::SONAR, op::SONAR_REPORT) => ControllerReport::Sonar {
                retval: fields.u32(0),
                timestamp: fields.u32(4),
                echoes: payload[8..]
                    .chunks_exact(3)
                    .map(|record| Echo {
                        id: record[0],
                        range_raw: u16::from_be_bytes([record[1], record[2]]),
                    })
                    .collect(),
            },
            (port::DIO, op::DIO_REPORT) => ControllerReport::Dio {
                timestamp: fields.u32(0),
                address: fields.u8(4),
                data: u16::from_be_bytes([payload[5], payload[6]]),
            },
            (port::IR, op::IR_REPORT) => ControllerReport::Ir {
                declared_banks: payload[0],
                banks: payload[1..]
                    .chunks_exact(13)
                    .map(|bank| IrBankValues {
                        timestamp: Fields(bank).u32(0),
                        values: bank[4..12].try_into().expect("eight values"),
                        reserved: bank[12],
                    })
                    .collect(),
            },
            (port, opcode) => panic!("no report reader for port {port} opcode {opcode}"),
        };
        (body[1], report)
    }

    /// The driver's own encoding (`mage-rflex`, as `RflexBase` writes it) of every speed
    /// a built-in profile allows, both ways on both axes: the strict decoder must take each
    /// frame, with the speed the driver meant.
    #[test]
    fn every_speed_the_driver_sends_is_a_frame_the_strict_controller_accepts() {
        for (name, _) in mage_rflex::BUILTIN_PROFILES {
            let profile = mage_rflex::RflexProfile::load(name).unwrap();
            let limits = profile.robot.limits;
            let odometry = &profile.odometry;
            let mut checked = 0_u32;
            let mut check = |translate: f64, rotate: f64| {
                for velocity in profile.velocity_commands(translate, rotate) {
                    let mut bytes = Vec::new();
                    mage_rflex::Command::SetVelocity(velocity)
                        .to_frame()
                        .write_to(&mut bytes, false);
                    let decoded = decode(&bytes);
                    let [Ok(HostCommand::SetDirection { speed_raw, .. })] = decoded[..] else {
                        panic!(
                            "{name}: {translate} m/s {rotate} rad/s: {decoded:?} from {bytes:02X?}"
                        );
                    };
                    assert_eq!(speed_raw, velocity.speed_raw, "{name}");
                    checked += 1;
                }
            };
            let translation_steps =
                (limits.max_translate_m_per_s * odometry.distance_raw_per_m) as u32;
            for raw in 0..=translation_steps {
                let speed = f64::from(raw) / odometry.distance_raw_per_m;
                check(speed, 0.0);
                check(-speed, 0.0);
            }
            let rotation_steps = (limits.max_rotate_rad_per_s * odometry.angle_raw_per_rad) as u32;
            for raw in 0..=rotation_steps {
                let speed = f64::from(raw) / odometry.angle_raw_per_rad;
                check(0.0, speed);
                check(0.0, -speed);
            }
            assert_eq!(
                checked,
                4 * (translation_steps + rotation_steps + 2),
                "{name}"
            );
        }
    }

    /// A host command's example: the bytes it encodes to, and back.
    fn golden_command(command: HostCommand, id: u8, notes: &str) {
        let bytes = hex(notes);
        assert_eq!(
            host_frame(&command, id),
            bytes,
            "{command:?} encodes as §6 says"
        );
        assert_eq!(
            decode(&bytes),
            [Ok(command)],
            "§6's bytes decode to {command:?}"
        );
    }

    /// A report's example: encoded stuffed (the controller's way), and read back.
    fn golden_report(report: ControllerReport, id: u8, notes: &str) {
        let bytes = hex(notes);
        let mut out = Vec::new();
        report.write(id, true, &mut out);
        assert_eq!(out, bytes, "{report:?} encodes as §6 says");
        assert_eq!(read_report(&bytes), (id, report));
    }

    #[test]
    fn the_velocity_pair_of_6_1() {
        let translation = HostCommand::SetDirection {
            axis: 0,
            speed_raw: 6254,
            acceleration_raw: 3127,
            torque: 30000,
            non_negative: true,
        };
        golden_command(
            translation,
            0,
            "1B 02 | 02 00 07 0E | 00 | 00 00 18 6E | 00 00 0C 37 | 00 00 75 30 | 01 | 02 | 1B 03",
        );
        let rotation = HostCommand::SetDirection {
            axis: 1,
            speed_raw: 1425,
            acceleration_raw: 100_000,
            torque: 35000,
            non_negative: true,
        };
        golden_command(
            rotation,
            0,
            "1B 02 02 00 07 0E 01 00 00 05 91 00 01 86 A0 00 00 88 B8 01 88 1B 03",
        );
        // −0.3 rad/s: only the direction byte and the checksum change.
        let reverse = HostCommand::SetDirection {
            axis: 1,
            speed_raw: 1425,
            acceleration_raw: 100_000,
            torque: 35000,
            non_negative: false,
        };
        golden_command(
            reverse,
            0,
            "1B 02 02 00 07 0E 01 00 00 05 91 00 01 86 A0 00 00 88 B8 00 89 1B 03",
        );
    }

    #[test]
    fn sonar_on_and_off_of_6_2() {
        golden_command(
            HostCommand::SonarRun {
                echo_delay_us: 30000,
                ping_delay_us: 1250,
                set_delay_us: 0,
                on: true,
            },
            4,
            "1B 02 04 04 00 0D 00 00 75 30 00 00 04 E2 00 00 00 00 02 AC 1B 03",
        );
        golden_command(
            HostCommand::SonarRun {
                echo_delay_us: 0,
                ping_delay_us: 0,
                set_delay_us: 0,
                on: false,
            },
            4,
            &format!("1B 02 04 04 00 0D {} 0D 1B 03", "00 ".repeat(13)),
        );
    }

    #[test]
    fn the_odometry_request_of_6_3() {
        golden_command(
            HostCommand::SystemReportRequest {
                period_us: 100_000,
                axis_mask: 3,
            },
            0,
            "1B 02 02 00 22 08 00 01 86 A0 00 00 00 03 0C 1B 03",
        );
        golden_command(
            HostCommand::SystemReportRequest {
                period_us: 0,
                axis_mask: 0,
            },
            0,
            "1B 02 02 00 22 08 00 00 00 00 00 00 00 00 28 1B 03",
        );
    }

    #[test]
    fn the_short_commands_of_6_4() {
        for (command, notes) in [
            (HostCommand::BrakeSet, "1B 02 02 00 0B 00 09 1B 03"),
            (HostCommand::BrakeRelease, "1B 02 02 00 0C 00 0E 1B 03"),
            (HostCommand::SetDefaults, "1B 02 02 00 0A 00 08 1B 03"),
            (HostCommand::SystemStatus, "1B 02 01 00 01 00 00 1B 03"),
            (HostCommand::JoystickState, "1B 02 03 00 00 00 03 1B 03"),
            (
                HostCommand::DioReportsRequest { period_us: 100_000 },
                "1B 02 05 00 00 04 00 01 86 A0 26 1B 03",
            ),
            (
                HostCommand::IrRun {
                    parameters: [0, 70, 10, 20, 150],
                    on: true,
                },
                "1B 02 06 00 00 15 00 00 00 00 00 00 00 46 00 00 00 0A 00 00 00 14 00 00 00 96 02 DF 1B 03",
            ),
        ] {
            golden_command(command, 0, notes);
        }
    }

    #[test]
    fn the_sonar_report_of_6_5() {
        golden_report(
            ControllerReport::Sonar {
                retval: 0,
                timestamp: 0x0001_2345,
                echoes: vec![
                    Echo {
                        id: 0x03,
                        range_raw: 1474,
                    },
                    Echo {
                        id: 0x13,
                        range_raw: 738,
                    },
                ],
            },
            0x37,
            "1B 02 04 37 02 0E 00 00 00 00 00 01 23 45 03 05 C2 13 02 E2 6F 1B 03",
        );
    }

    #[test]
    fn the_odometry_pair_of_6_6() {
        golden_report(
            ControllerReport::Motor {
                rv: 0,
                timestamp: 0x0001_2345,
                axis: 0,
                position_raw: 156_359,
                velocity_raw: 6254,
                acceleration_raw: 3127,
                torque: 30000,
            },
            0x38,
            "1B 02 02 38 21 19 00 00 00 00 00 01 23 45 00 00 02 62 C7 00 00 18 6E 00 00 0C 37 00 00 75 30 CA 1B 03",
        );
        golden_report(
            ControllerReport::Motor {
                rv: 0,
                timestamp: 0x0001_2345,
                axis: 1,
                position_raw: -7466,
                velocity_raw: -1425,
                acceleration_raw: 100_000,
                torque: 35000,
            },
            0x39,
            "1B 02 02 39 21 19 00 00 00 00 00 01 23 45 01 FF FF E2 D6 FF FF FA 6F 00 01 86 A0 00 00 88 B8 D3 1B 03",
        );
    }

    #[test]
    fn the_stuffed_ir_report_and_the_small_examples_of_6_7() {
        let ir = ControllerReport::Ir {
            declared_banks: 2,
            banks: vec![
                IrBankValues {
                    timestamp: 0x0001_2345,
                    values: [0x64, 0x65, 0x66, 0x67, 0x68, 0x69, 0x6A, 0x6B],
                    reserved: 0x80,
                },
                IrBankValues {
                    timestamp: 0x0001_2345,
                    values: [0x6C, 0x6D, 0x6E, 0x6F, 0x70, 0x71, 0x72, 0x73],
                    reserved: 0x80,
                },
            ],
        };
        let logical = "1B 02 06 3C 01 1B 02 00 01 23 45 64 65 66 67 68 69 6A 6B 80 00 01 23 45 6C 6D 6E 6F 70 71 72 73 80 22 1B 03";
        // On the wire the length byte 0x1B is followed by the stuffed 00 (the "ghost byte").
        let wire = logical.replacen("3C 01 1B", "3C 01 1B 00", 1);
        golden_report(ir.clone(), 0x3C, &wire);
        let mut verbatim = Vec::new();
        ir.write(0x3C, false, &mut verbatim);
        assert_eq!(
            verbatim,
            hex(logical),
            "a verbatim controller sends the logical bytes"
        );

        golden_report(
            ControllerReport::SystemStatus {
                timestamp: 0x0001_2345,
                battery_raw: 2350,
                brake_engaged: false,
            },
            0x3A,
            "1B 02 01 3A 01 09 00 01 23 45 00 00 09 2E 00 73 1B 03",
        );
        golden_report(
            ControllerReport::Dio {
                timestamp: 0x0001_2345,
                address: 0x40,
                data: 0x0005,
            },
            0x3B,
            "1B 02 05 3B 01 07 00 01 23 45 40 00 05 1A 1B 03",
        );
    }

    #[test]
    fn an_unstuffed_escape_in_a_host_frame_is_refused_wherever_it_sits() {
        // A translation of 0x1B00 raw (≈0.22 m/s on a Magellan Pro, §7.1), verbatim: the
        // 1B is followed by 00, which a stuffing reader takes for a literal, so the frame
        // comes out a byte short; the cause is still the escape.
        let translation = HostCommand::SetDirection {
            axis: 0,
            speed_raw: 0x1B00,
            acceleration_raw: 3127,
            torque: 30000,
            non_negative: true,
        };
        let bytes = host_frame(&translation, 0);
        assert_eq!(
            decode(&bytes),
            [Err(ProtocolError::UnstuffedEscape {
                offset: 9,
                next: 0x00
            })]
        );
        // The rotation case the drivers patch: 0x1B58 (7000 raw, §4.3).
        let rotation = HostCommand::SetDirection {
            axis: 1,
            speed_raw: 0x1B58,
            acceleration_raw: 3127,
            torque: 30000,
            non_negative: true,
        };
        assert_eq!(
            decode(&host_frame(&rotation, 0)),
            [Err(ProtocolError::UnstuffedEscape {
                offset: 9,
                next: 0x58
            })]
        );
        // A checksum of 0x1B before the trailer: `1B 1B 03`.
        let sonar = HostCommand::SonarRun {
            echo_delay_us: 0,
            ping_delay_us: 0,
            set_delay_us: 0x16,
            on: false,
        };
        let bytes = host_frame(&sonar, 4);
        assert_eq!(bytes[bytes.len() - 3..], [0x1B, 0x1B, 0x03]);
        assert_eq!(
            decode(&bytes),
            [Err(ProtocolError::UnstuffedEscape {
                offset: 19,
                next: 0x1B
            })]
        );
        // The next frame is read whole: the receiver found the right trailer.
        let mut both = bytes.clone();
        both.extend(host_frame(&HostCommand::BrakeRelease, 0));
        assert_eq!(decode(&both)[1], Ok(HostCommand::BrakeRelease));
    }

    #[test]
    fn a_stuffed_escape_from_a_host_is_one_literal_byte() {
        let translation = HostCommand::SetDirection {
            axis: 0,
            speed_raw: 0x1B00,
            acceleration_raw: 0,
            torque: 0,
            non_negative: true,
        };
        let mut payload = vec![0];
        payload.extend_from_slice(&0x1B00_u32.to_be_bytes());
        payload.extend_from_slice(&[0; 8]);
        payload.push(1);
        let mut stuffed = Vec::new();
        write_frame(
            port::MOT,
            0,
            op::MOT_AXIS_SET_DIR,
            &payload,
            true,
            &mut stuffed,
        );
        assert_eq!(decode(&stuffed), [Ok(translation)]);
    }

    #[test]
    fn checksum_length_opcode_and_value_errors_are_told_apart() {
        let mut bad_checksum = hex("1B 02 02 00 0B 00 09 1B 03");
        bad_checksum[6] = 0x08;
        assert_eq!(
            decode(&bad_checksum),
            [Err(ProtocolError::BadChecksum {
                computed: 0x09,
                got: 0x08
            })]
        );
        // Length byte 1 on a zero-length body.
        assert_eq!(
            decode(&hex("1B 02 02 00 0B 01 08 1B 03")),
            [Err(ProtocolError::BadLength {
                expected: 1,
                got: 0
            })]
        );
        // A well-framed BRAKE_SET carrying a payload byte: not its layout.
        let mut out = Vec::new();
        write_frame(port::MOT, 0, op::MOT_BRAKE_SET, &[7], false, &mut out);
        assert_eq!(
            decode(&out),
            [Err(ProtocolError::BadLength {
                expected: 0,
                got: 1
            })]
        );
        // MOT_SYSTEM_REPORT is the controller's; no host sends it.
        let mut out = Vec::new();
        write_frame(port::MOT, 0, op::MOT_SYSTEM_REPORT, &[], false, &mut out);
        assert_eq!(
            decode(&out),
            [Err(ProtocolError::UnknownOpcode {
                port: 2,
                opcode: 0x21
            })]
        );
        let mut out = Vec::new();
        write_frame(9, 0, 0, &[], false, &mut out);
        assert_eq!(
            decode(&out),
            [Err(ProtocolError::UnknownOpcode { port: 9, opcode: 0 })]
        );
        let axis_two = HostCommand::SetDirection {
            axis: 2,
            speed_raw: 0,
            acceleration_raw: 0,
            torque: 0,
            non_negative: true,
        };
        assert!(matches!(
            decode(&host_frame(&axis_two, 0))[..],
            [Err(ProtocolError::BadValue {
                field: "axis",
                value: 2,
                ..
            })]
        ));
        let mut sonar_mode_one =
            hex("1B 02 04 04 00 0D 00 00 75 30 00 00 04 E2 00 00 00 00 01 AF 1B 03");
        assert!(matches!(
            decode(&sonar_mode_one)[..],
            [Err(ProtocolError::BadValue {
                field: "mode",
                value: 1,
                ..
            })]
        ));
        // A new frame start before the trailer: the first is cut short, the second read.
        sonar_mode_one.truncate(10);
        sonar_mode_one.extend(hex("1B 02 02 00 0C 00 0E 1B 03"));
        assert_eq!(
            decode(&sonar_mode_one),
            [
                Err(ProtocolError::Truncated { got: 10 }),
                Ok(HostCommand::BrakeRelease)
            ]
        );
    }

    #[test]
    fn bytes_between_frames_are_counted_and_partial_frames_wait_for_their_tail() {
        let mut decoder = HostDecoder::default();
        let frame = hex("1B 02 02 00 0C 00 0E 1B 03");
        let mut line = vec![0x55, 0x1B, 0x1B];
        line.extend_from_slice(&frame[1..]);
        let (head, tail) = line.split_at(6);
        assert!(head.iter().all(|&byte| decoder.push(byte).is_none()));
        let frames: Vec<_> = tail.iter().filter_map(|&byte| decoder.push(byte)).collect();
        assert_eq!(frames.len(), 1);
        assert_eq!(
            HostCommand::parse(frames[0].as_ref().unwrap()),
            Ok(HostCommand::BrakeRelease)
        );
        assert_eq!(decoder.stray_bytes(), 2, "0x55 and the first escape");
        // An endless body is cut at the longest possible frame.
        let mut long = hex("1B 02 02 00 07 FF");
        long.extend(std::iter::repeat_n(0x11, 300));
        let errors: Vec<_> = long.iter().filter_map(|&byte| decoder.push(byte)).collect();
        assert!(
            matches!(errors[..], [Err(ProtocolError::Truncated { .. })]),
            "{errors:?}"
        );
    }
}
