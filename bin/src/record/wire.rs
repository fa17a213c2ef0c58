//! What the recorder hands its writer thread, and how the writer turns it into MCAP
//! messages.
//!
//! The run's own thread only moves values: a reading, a pose, an `Arc` of a camera frame
//! or of the grid. Everything that costs, serializing, compressing and writing, happens on
//! the writer thread, so that a run that records goes nearly as fast as one that does not.
//! Most channels are JSON; the camera and the grid are protobuf (Foxglove's own
//! `foxglove.RawImage` and `foxglove.Grid`, from the `foxglove` crate), since JSON would
//! carry their bytes as base64: a third larger, and slower to write than everything else
//! in a run together.

use super::{Links, Readings, TOPICS, Topic, TruthSample};
use foxglove::Encode as _;
use foxglove::messages as fox;
use image::RgbImage;
use mage_grid::EvidenceGrid;
use mage_robot::{
    Battery, BumperReading, HeadState, MotionCommand, MotorBias, Odometry, Pose2D, RangeReading,
    RobotProfile, Stamp,
};
use mage_sim::GroundTruth;
use serde::Serialize;
use std::io::{BufWriter, Seek, Write};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::mpsc;

/// The writer closes the open chunk at least this often (wall time).
const FLUSH_PERIOD: Duration = Duration::from_millis(500);

/// One message for the writer thread.
pub(super) struct Outgoing {
    pub topic: Topic,
    pub log_time_ns: u64,
    pub body: Body,
}

/// A message as the run made it, not yet encoded. The run's thread sends only what it
/// read; what follows from it (a reading's pose, the sonar scan, the camera's head) the
/// writer derives and writes next to it, in the order the recording always had.
pub(super) enum Body {
    /// The messages that come every tick, serialized by the writer.
    Json(JsonBody),
    /// A rare message whose JSON the writer builds, from values the closure owns.
    Later(WriteJson),
    /// One sonar reading; with `then_scan`, the last of its change, after which the
    /// writer writes the ring as a `foxglove.LaserScan`.
    Sonar {
        reading: RangeReading,
        then_scan: bool,
    },
    /// Odometry, followed by its pose in `odom` on `/pose/odometry`.
    Odometry(Odometry),
    /// The simulator's truth, followed by its pose in `map` on `/pose/truth`.
    Truth(GroundTruth),
    /// A camera frame: its head on `/camera/head`, then the frame as a
    /// `foxglove.RawImage`, `rgb8`, stamped when it was taken.
    Image {
        stamp: Stamp,
        head: HeadState,
        image: Arc<RgbImage>,
    },
    /// The evidence grid: `foxglove.Grid`, one `INT8` field of log-odds in the grid's
    /// own units (see `mage_grid`).
    Grid { at: Stamp, grid: Arc<EvidenceGrid> },
}

/// Writes one message's JSON.
pub(super) type WriteJson = Box<dyn FnOnce(&mut Vec<u8>) -> serde_json::Result<()> + Send>;

/// The per-tick JSON messages, each serialized as its inner value.
#[derive(Serialize)]
#[serde(untagged)]
pub(super) enum JsonBody {
    Ranges(Readings<RangeReading>),
    Bumpers(Readings<BumperReading>),
    Battery(Battery),
    Head(HeadState),
    Links(Box<Links>),
    Pose(PoseInFrame),
    Command(MotionCommand),
    Bias(MotorBias),
    Sample(TruthSample),
}

/// Messages handed to the writer together: each hand-over wakes the writer thread.
pub(super) type Batch = Vec<Outgoing>;

/// How a channel's messages are encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    /// JSON, with a JSON Schema (see [`super::schema_definition`]).
    Json,
    /// Protobuf, with the `foxglove` crate's descriptor of a well-known schema.
    Protobuf,
}

impl Encoding {
    /// The MCAP channel's `message_encoding`.
    #[must_use]
    pub fn message_encoding(self) -> &'static str {
        match self {
            Self::Json => "json",
            Self::Protobuf => "protobuf",
        }
    }
}

/// The schema record of a channel: (encoding, data).
pub(super) fn schema_record(name: &str, encoding: Encoding) -> (String, Vec<u8>) {
    let protobuf = match name {
        "foxglove.RawImage" => fox::RawImage::get_schema(),
        "foxglove.Grid" => fox::Grid::get_schema(),
        _ => None,
    };
    match (encoding, protobuf) {
        (Encoding::Protobuf, Some(schema)) => (schema.encoding, schema.data.into_owned()),
        // A JSON channel whose schema is not written down yet still opens, untyped.
        _ => (
            "jsonschema".to_owned(),
            super::schemas::schema_definition(name)
                .unwrap_or_else(|| serde_json::json!({ "title": name, "type": "object" }))
                .to_string()
                .into_bytes(),
        ),
    }
}

/// A camera frame's pixels, lent to the protobuf message without a copy.
struct Pixels(Arc<RgbImage>);

impl AsRef<[u8]> for Pixels {
    fn as_ref(&self) -> &[u8] {
        self.0.as_raw()
    }
}

/// Turns bodies into message bytes, in buffers it keeps between messages.
#[derive(Default)]
struct Encoder {
    buffer: Vec<u8>,
}

impl Encoder {
    /// The bytes `write` leaves in the buffer.
    fn written(
        &mut self,
        write: impl FnOnce(&mut Vec<u8>) -> Result<(), String>,
    ) -> Result<&[u8], String> {
        self.buffer.clear();
        write(&mut self.buffer)?;
        Ok(&self.buffer)
    }

    /// The JSON of `value`.
    fn json(&mut self, value: &impl Serialize) -> Result<&[u8], String> {
        self.written(|out| serde_json::to_writer(out, value).map_err(|error| json_error(&error)))
    }

    /// The bytes of a body's own message: JSON, or the camera's or the grid's protobuf.
    /// What the writer derives from a body (see [`WireWriter`]) it writes apart.
    fn encode(&mut self, body: Body) -> Result<&[u8], String> {
        match body {
            Body::Json(json) => self.json(&json),
            Body::Sonar { reading, .. } => self.json(&reading),
            Body::Odometry(odometry) => self.json(&odometry),
            Body::Truth(truth) => self.json(&truth),
            Body::Later(write) => {
                self.written(|out| write(out).map_err(|error| json_error(&error)))
            }
            Body::Image { stamp, image, .. } => self.written(|out| {
                let (width, height) = image.dimensions();
                fox::RawImage {
                    timestamp: protobuf_time(stamp),
                    frame_id: "camera".to_owned(),
                    width,
                    height,
                    encoding: "rgb8".to_owned(),
                    step: width * 3,
                    data: foxglove::bytes::Bytes::from_owner(Pixels(image)),
                }
                .encode(out)
                .map_err(|error| format!("a camera frame could not be encoded: {error}"))
            }),
            Body::Grid { at, grid } => self.written(|out| {
                let geometry = grid.geometry();
                let cells: Vec<u8> = grid
                    .log_odds_units()
                    .iter()
                    .map(|&units| units.to_le_bytes()[0])
                    .collect();
                let columns = u32::try_from(geometry.width_cells).unwrap_or(u32::MAX);
                let origin = Pose2D::new(geometry.origin_x_m, geometry.origin_y_m, 0.0);
                fox::Grid {
                    timestamp: protobuf_time(at),
                    frame_id: "map".to_owned(),
                    pose: Some(protobuf_pose(&origin)),
                    column_count: columns,
                    cell_size: Some(fox::Vector2 {
                        x: geometry.resolution_m,
                        y: geometry.resolution_m,
                    }),
                    row_stride: columns,
                    cell_stride: 1,
                    fields: vec![fox::PackedElementField {
                        name: "log_odds".to_owned(),
                        offset: 0,
                        r#type: fox::packed_element_field::NumericType::Int8.into(),
                    }],
                    data: cells.into(),
                }
                .encode(out)
                .map_err(|error| format!("a grid could not be encoded: {error}"))
            }),
        }
    }
}

fn json_error(error: &serde_json::Error) -> String {
    format!("a message could not be encoded: {error}")
}

fn protobuf_time(at: Stamp) -> Option<fox::Timestamp> {
    fox::Timestamp::new_checked(u32::try_from(at.as_secs()).ok()?, at.subsec_nanos())
}

fn protobuf_pose(pose: &Pose2D) -> fox::Pose {
    let FoxglovePose {
        position,
        orientation,
    } = foxglove_pose(pose);
    fox::Pose {
        position: Some(fox::Vector3 {
            x: position.x,
            y: position.y,
            z: position.z,
        }),
        orientation: Some(fox::Quaternion {
            x: orientation.x,
            y: orientation.y,
            z: orientation.z,
            w: orientation.w,
        }),
    }
}

/// Where the sonar ring's transducers sit, for the scan the writer derives from the
/// readings: each range is measured from the transducer, the scan from the body's centre.
pub(super) struct ScanLayout {
    offsets_m: Vec<f64>,
    start_angle: f64,
    end_angle: f64,
}

impl ScanLayout {
    /// The ring of `profile`: evenly spaced transducers facing outwards.
    pub fn of(profile: &RobotProfile) -> Self {
        let transducers = &profile.sonar;
        let start_angle = transducers.first().map_or(0.0, |pose| pose.heading_rad);
        let end_angle = transducers.last().map_or(0.0, |pose| pose.heading_rad);
        let end_angle = if end_angle < start_angle {
            end_angle + std::f64::consts::TAU
        } else {
            end_angle
        };
        Self {
            offsets_m: transducers
                .iter()
                .map(|pose| pose.x_m.hypot(pose.y_m))
                .collect(),
            start_angle,
            end_angle,
        }
    }
}

/// The MCAP writer with what the writer thread keeps between messages: the channel of
/// each [`Topic`] with its sequence numbers, the encoder's buffer, and the sonar
/// ring's latest ranges.
pub(super) struct WireWriter<W: Write + Seek> {
    sink: Sink<W>,
    encoder: Encoder,
    layout: ScanLayout,
    /// The latest range of each transducer (none: not fired yet, or no echo).
    ring: Vec<Option<f64>>,
}

impl<W: Write + Seek> WireWriter<W> {
    /// `channels` holds the MCAP channel of each [`Topic`], in [`TOPICS`] order.
    pub fn new(mcap: mcap::Writer<W>, channels: Vec<u16>, layout: ScanLayout) -> Self {
        Self {
            sink: Sink {
                mcap,
                channels,
                sequences: vec![0; TOPICS.len()],
            },
            encoder: Encoder::default(),
            ring: vec![None; layout.offsets_m.len()],
            layout,
        }
    }

    fn write(&mut self, message: Outgoing) -> Result<(), String> {
        let Outgoing {
            topic,
            log_time_ns,
            body,
        } = message;
        let at = Duration::from_nanos(log_time_ns);
        match &body {
            &Body::Sonar { reading, then_scan } => {
                if self.ring.len() <= reading.index {
                    self.ring.resize(reading.index + 1, None);
                }
                self.ring[reading.index] = reading.range_m;
                self.sink
                    .put(topic, log_time_ns, self.encoder.encode(body))?;
                if then_scan {
                    let scan = self.scan(at);
                    let bytes = self.encoder.json(&scan);
                    self.sink.put(Topic::SonarScan, log_time_ns, bytes)?;
                }
            }
            Body::Odometry(odometry) => {
                let pose = odometry.pose_in_odom;
                self.sink
                    .put(topic, log_time_ns, self.encoder.encode(body))?;
                self.put_pose(Topic::OdometryPose, log_time_ns, "odom", &pose)?;
            }
            Body::Truth(truth) => {
                let pose = truth.pose;
                self.sink
                    .put(topic, log_time_ns, self.encoder.encode(body))?;
                self.put_pose(Topic::TruthPose, log_time_ns, "map", &pose)?;
            }
            Body::Image { head, .. } => {
                let bytes = self.encoder.json(head);
                self.sink.put(Topic::CameraHead, log_time_ns, bytes)?;
                self.sink
                    .put(topic, log_time_ns, self.encoder.encode(body))?;
            }
            _ => self
                .sink
                .put(topic, log_time_ns, self.encoder.encode(body))?,
        }
        Ok(())
    }

    /// A pose derived from a reading, as a `foxglove.PoseInFrame` in `frame`.
    fn put_pose(
        &mut self,
        topic: Topic,
        log_time_ns: u64,
        frame: &'static str,
        pose: &Pose2D,
    ) -> Result<(), String> {
        let pose = pose_in_frame(Duration::from_nanos(log_time_ns), frame, pose);
        let bytes = self.encoder.json(&pose);
        self.sink.put(topic, log_time_ns, bytes)
    }

    /// The ring as a Foxglove laser scan from the body's centre.
    fn scan(&self, at: Stamp) -> LaserScan {
        let offsets = self
            .layout
            .offsets_m
            .iter()
            .copied()
            .chain(std::iter::repeat(0.0));
        LaserScan {
            timestamp: foxglove_time(at),
            frame_id: "base_link",
            pose: foxglove_pose(&Pose2D::identity()),
            start_angle: self.layout.start_angle,
            end_angle: self.layout.end_angle,
            ranges: self
                .ring
                .iter()
                .zip(offsets)
                .map(|(range_m, offset_m)| range_m.map_or(0.0, |range_m| range_m + offset_m))
                .collect(),
            intensities: [],
        }
    }
}

/// The MCAP file with the channel and the last sequence number of each [`Topic`]:
/// sequences count from 1, so the last is also the topic's count of messages.
struct Sink<W: Write + Seek> {
    mcap: mcap::Writer<W>,
    channels: Vec<u16>,
    sequences: Vec<u32>,
}

impl<W: Write + Seek> Sink<W> {
    /// Writes one message's `bytes` on `topic`'s channel. A message the encoder refused
    /// costs that message, not the recording.
    fn put(
        &mut self,
        topic: Topic,
        log_time_ns: u64,
        bytes: Result<&[u8], String>,
    ) -> Result<(), String> {
        let data = match bytes {
            Ok(data) => data,
            Err(error) => {
                tracing::warn!(topic = topic.name(), "mcap: {error}");
                return Ok(());
            }
        };
        let index = topic as usize;
        let (Some(&channel_id), Some(sequence)) =
            (self.channels.get(index), self.sequences.get_mut(index))
        else {
            return Ok(());
        };
        *sequence += 1;
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: *sequence,
            log_time: log_time_ns,
            publish_time: log_time_ns,
        };
        self.mcap
            .write_to_known_channel(&header, data)
            .map_err(|error| error.to_string())
    }
}

/// The writer thread's loop, on a small runtime of its own (wall time): batches in, each message encoded and written, a
/// chunk closed at least every [`FLUSH_PERIOD`], the summary written when the channel
/// closes, and the count of messages by [`Topic`] returned. Emptied batches go back
/// through `spare`, so that their memory is reused.
pub(super) async fn write_loop(
    mut wire: WireWriter<BufWriter<std::fs::File>>,
    mut receiver: mpsc::UnboundedReceiver<Batch>,
    spare: mpsc::Sender<Batch>,
) -> Result<Vec<u64>, String> {
    let write = |wire: &mut WireWriter<_>, mut batch: Batch| -> Result<(), String> {
        for message in batch.drain(..) {
            wire.write(message)?;
        }
        // With enough spares waiting (or the recorder gone), the batch is dropped.
        let _ = spare.try_send(batch);
        Ok(())
    };
    let mut flush = tokio::time::interval(FLUSH_PERIOD);
    flush.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut unflushed = false;
    loop {
        tokio::select! {
            biased;
            _ = flush.tick() => {
                if unflushed {
                    wire.sink.mcap.flush().map_err(|error| error.to_string())?;
                    unflushed = false;
                }
            }
            batch = receiver.recv() => match batch {
                Some(batch) => {
                    write(&mut wire, batch)?;
                    unflushed = true;
                }
                None => break,
            },
        }
    }
    wire.sink.mcap.finish().map_err(|error| error.to_string())?;
    Ok(wire.sink.sequences.into_iter().map(u64::from).collect())
}

/// Foxglove's `Time`, `Vector3`, `Quaternion`, `Pose`, `PoseInFrame` and `LaserScan` in
/// JSON, typed: the per-tick messages are encoded without building a JSON tree.
#[derive(Serialize)]
pub(super) struct FoxgloveTime {
    sec: u64,
    nsec: u32,
}

#[derive(Serialize)]
pub(super) struct Vector3 {
    x: f64,
    y: f64,
    z: f64,
}

#[derive(Serialize)]
pub(super) struct Quaternion {
    x: f64,
    y: f64,
    z: f64,
    w: f64,
}

#[derive(Serialize)]
pub(super) struct FoxglovePose {
    pub position: Vector3,
    pub orientation: Quaternion,
}

#[derive(Serialize)]
pub(super) struct PoseInFrame {
    timestamp: FoxgloveTime,
    frame_id: &'static str,
    pose: FoxglovePose,
}

#[derive(Serialize)]
pub(super) struct LaserScan {
    pub timestamp: FoxgloveTime,
    pub frame_id: &'static str,
    pub pose: FoxglovePose,
    pub start_angle: f64,
    pub end_angle: f64,
    pub ranges: Vec<f64>,
    pub intensities: [f64; 0],
}

pub(super) fn foxglove_time(at: Stamp) -> FoxgloveTime {
    FoxgloveTime {
        sec: at.as_secs(),
        nsec: at.subsec_nanos(),
    }
}

pub(super) fn foxglove_pose(pose: &Pose2D) -> FoxglovePose {
    let half = pose.theta_rad / 2.0;
    FoxglovePose {
        position: Vector3 {
            x: pose.x_m,
            y: pose.y_m,
            z: 0.0,
        },
        orientation: Quaternion {
            x: 0.0,
            y: 0.0,
            z: half.sin(),
            w: half.cos(),
        },
    }
}

pub(super) fn pose_in_frame(at: Stamp, frame: &'static str, pose: &Pose2D) -> PoseInFrame {
    PoseInFrame {
        timestamp: foxglove_time(at),
        frame_id: frame,
        pose: foxglove_pose(pose),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use foxglove::Decode as _;

    #[test]
    fn a_camera_frame_is_a_protobuf_raw_image_with_its_pixels() {
        let pixels: Vec<u8> = (0..2 * 3 * 3).map(|i| (i * 37 + 11) as u8).collect();
        let image = RgbImage::from_raw(2, 3, pixels.clone()).expect("2×3 rgb");
        let mut encoder = Encoder::default();
        let bytes = encoder
            .encode(Body::Image {
                stamp: Duration::from_millis(1500),
                head: head_at(Duration::from_millis(1500)),
                image: Arc::new(image),
            })
            .expect("encoded")
            .to_vec();
        let message = fox::RawImage::decode(bytes.as_slice()).expect("a RawImage");
        assert_eq!((message.width, message.height, message.step), (2, 3, 6));
        assert_eq!(message.encoding, "rgb8");
        assert_eq!(message.data.as_ref(), pixels.as_slice());
        let stamp = message.timestamp.expect("stamped");
        assert_eq!((stamp.sec(), stamp.nsec()), (1, 500_000_000));
    }

    fn head_at(stamp: Stamp) -> HeadState {
        HeadState {
            pan_rad: 0.25,
            tilt_rad: -0.4,
            zoom_ratio: 1.0,
            horizontal_fov_rad: 0.8,
            vertical_fov_rad: 0.6,
            moving: false,
            stamp,
        }
    }

    #[test]
    fn the_writer_derives_the_scan_the_poses_and_the_head_next_to_their_readings() {
        let profile = RobotProfile::magellan_pro();
        let layout = ScanLayout::of(&profile);
        let offset_m = |index: usize| profile.sonar[index].x_m.hypot(profile.sonar[index].y_m);
        let mut mcap = mcap::WriteOptions::new()
            .create(std::io::Cursor::new(Vec::new()))
            .expect("a writer");
        let channels = TOPICS
            .iter()
            .map(|&(topic, _, encoding)| {
                mcap.add_channel(
                    0,
                    topic,
                    encoding.message_encoding(),
                    &std::collections::BTreeMap::new(),
                )
            })
            .collect::<Result<Vec<_>, _>>()
            .expect("channels");
        let mut wire = WireWriter::new(mcap, channels, layout);
        let at = Duration::from_millis(250);
        let reading = |index, range_m| RangeReading {
            index,
            range_m,
            stamp: at,
        };
        let sent = [
            (
                Topic::Sonar,
                Body::Sonar {
                    reading: reading(0, Some(1.5)),
                    then_scan: false,
                },
            ),
            (
                Topic::Sonar,
                Body::Sonar {
                    reading: reading(2, None),
                    then_scan: true,
                },
            ),
            (
                Topic::Sonar,
                Body::Sonar {
                    reading: reading(2, Some(0.5)),
                    then_scan: true,
                },
            ),
            (
                Topic::Odometry,
                Body::Odometry(Odometry {
                    pose_in_odom: Pose2D::new(1.0, 2.0, 0.5),
                    velocity: mage_robot::Velocity2D::default(),
                    distance_travelled_m: 3.0,
                    stamp: at,
                }),
            ),
            (
                Topic::Truth,
                Body::Truth(GroundTruth {
                    pose: Pose2D::new(4.0, 5.0, -0.5),
                    ..GroundTruth::default()
                }),
            ),
            (
                Topic::CameraImage,
                Body::Image {
                    stamp: at,
                    head: head_at(at),
                    image: Arc::new(RgbImage::new(2, 2)),
                },
            ),
        ];
        for (topic, body) in sent {
            wire.write(Outgoing {
                topic,
                log_time_ns: 250_000_000,
                body,
            })
            .expect("written");
        }
        assert_eq!(wire.sink.sequences[Topic::SonarScan as usize], 2);
        wire.sink.mcap.finish().expect("finished");
        let WireWriter { sink, .. } = wire;
        let bytes = sink.mcap.into_inner().into_inner();
        let messages: Vec<(String, Vec<u8>)> = mcap::MessageStream::new(&bytes)
            .expect("a recording")
            .map(|message| {
                let message = message.expect("a message");
                (message.channel.topic.clone(), message.data.into_owned())
            })
            .collect();
        let topics: Vec<&str> = messages.iter().map(|(topic, _)| topic.as_str()).collect();
        assert_eq!(
            topics,
            [
                "/robot/sonar",
                "/robot/sonar",
                "/robot/sonar_scan",
                "/robot/sonar",
                "/robot/sonar_scan",
                "/robot/odometry",
                "/pose/odometry",
                "/sim/truth",
                "/pose/truth",
                "/camera/head",
                "/camera/image",
            ]
        );
        let json = |index: usize| -> serde_json::Value {
            serde_json::from_slice(&messages[index].1).expect("JSON")
        };
        let ranges = |index: usize| -> Vec<f64> {
            json(index)["ranges"]
                .as_array()
                .expect("ranges")
                .iter()
                .map(|range| range.as_f64().expect("a number"))
                .collect()
        };
        // A transducer with no echo (or none yet) is 0; the others from the body's centre.
        let first = ranges(2);
        assert_eq!(first.len(), profile.sonar.len());
        assert!((first[0] - (1.5 + offset_m(0))).abs() < 1e-12);
        assert_eq!((first[1], first[2]), (0.0, 0.0));
        let second = ranges(4);
        assert!(
            (second[0] - first[0]).abs() < 1e-12,
            "the ring keeps its ranges"
        );
        assert!((second[2] - (0.5 + offset_m(2))).abs() < 1e-12);
        assert_eq!(json(4)["timestamp"]["nsec"], 250_000_000);
        assert_eq!(json(6)["frame_id"], "odom");
        assert_eq!(json(6)["pose"]["position"]["y"], 2.0);
        assert_eq!(json(8)["frame_id"], "map");
        assert_eq!(json(8)["pose"]["position"]["x"], 4.0);
        assert_eq!(json(9)["pan_rad"], 0.25);
    }

    #[test]
    fn a_per_tick_message_is_its_inner_value_in_json() {
        let mut encoder = Encoder::default();
        let pose = pose_in_frame(Duration::from_secs(2), "odom", &Pose2D::new(1.0, 2.0, 0.0));
        let bytes = encoder
            .encode(Body::Json(JsonBody::Pose(pose)))
            .expect("encoded");
        let json: serde_json::Value = serde_json::from_slice(bytes).expect("JSON");
        assert_eq!(json["frame_id"], "odom");
        assert_eq!(json["pose"]["position"]["y"], 2.0);
        assert_eq!(json["timestamp"]["sec"], 2);
    }

    #[test]
    fn every_channel_has_a_schema_record_in_its_encoding() {
        for &(_, name, encoding) in super::super::TOPICS {
            let (schema_encoding, data) = schema_record(name, encoding);
            match encoding {
                Encoding::Json => {
                    assert_eq!(schema_encoding, "jsonschema", "{name}");
                    let schema: serde_json::Value =
                        serde_json::from_slice(&data).expect("a JSON schema");
                    assert_eq!(schema["title"], name);
                }
                Encoding::Protobuf => {
                    assert_eq!(schema_encoding, "protobuf", "{name}");
                    assert!(!data.is_empty(), "{name} has a descriptor");
                }
            }
        }
    }
}
