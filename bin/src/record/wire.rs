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

use super::{Links, Readings, TruthSample};
use foxglove::Encode as _;
use foxglove::messages as fox;
use image::RgbImage;
use mage_grid::EvidenceGrid;
use mage_robot::{
    Battery, BumperReading, HeadState, MotionCommand, MotorBias, Odometry, Pose2D, RangeReading,
    Stamp,
};
use mage_sim::GroundTruth;
use serde::Serialize;
use std::collections::BTreeMap;
use std::io::BufWriter;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::mpsc;

/// The writer closes the open chunk at least this often (wall time).
const FLUSH_PERIOD: Duration = Duration::from_millis(500);

/// One message for the writer thread.
pub(super) struct Outgoing {
    pub channel: u16,
    pub log_time_ns: u64,
    pub body: Body,
}

/// A message as the run made it, not yet encoded.
pub(super) enum Body {
    /// The messages that come every tick, serialized by the writer.
    Json(JsonBody),
    /// A rare message whose JSON the writer builds, from values the closure owns.
    Later(WriteJson),
    /// A camera frame: `foxglove.RawImage`, `rgb8`, stamped when it was taken.
    Image { stamp: Stamp, image: Arc<RgbImage> },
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
    Range(RangeReading),
    Scan(LaserScan),
    Ranges(Readings<RangeReading>),
    Bumpers(Readings<BumperReading>),
    Odometry(Odometry),
    Battery(Battery),
    Head(HeadState),
    Links(Links),
    Truth(GroundTruth),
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
        _ => (
            "jsonschema".to_owned(),
            super::schemas::schema_definition(name)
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
    fn encode(&mut self, body: Body) -> Result<&[u8], String> {
        self.buffer.clear();
        let out = &mut self.buffer;
        match body {
            Body::Json(json) => {
                serde_json::to_writer(&mut *out, &json).map_err(|error| json_error(&error))?;
            }
            Body::Later(write) => write(out).map_err(|error| json_error(&error))?,
            Body::Image { stamp, image } => {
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
                .map_err(|error| format!("a camera frame could not be encoded: {error}"))?;
            }
            Body::Grid { at, grid } => {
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
                .map_err(|error| format!("a grid could not be encoded: {error}"))?;
            }
        }
        Ok(&self.buffer)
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

/// The writer thread's loop, on a small runtime of its own (wall time, and a signal
/// driver the run's runtime may lack): batches in, each message encoded and written, a
/// chunk closed at least every [`FLUSH_PERIOD`], the summary written when the channel
/// closes. Emptied batches go back through `spare`, so that their memory is reused.
pub(super) async fn write_loop(
    mut writer: mcap::Writer<BufWriter<std::fs::File>>,
    mut receiver: mpsc::UnboundedReceiver<Batch>,
    spare: mpsc::Sender<Batch>,
    exit_on_interrupt: bool,
) -> Result<(), String> {
    let mut sequences: BTreeMap<u16, u32> = BTreeMap::new();
    let mut encoder = Encoder::default();
    let mut write = |writer: &mut mcap::Writer<_>, mut batch: Batch| -> Result<(), String> {
        for message in batch.drain(..) {
            let sequence = sequences.entry(message.channel).or_insert(0);
            *sequence += 1;
            let header = mcap::records::MessageHeader {
                channel_id: message.channel,
                sequence: *sequence,
                log_time: message.log_time_ns,
                publish_time: message.log_time_ns,
            };
            match encoder.encode(message.body) {
                Ok(data) => writer
                    .write_to_known_channel(&header, data)
                    .map_err(|error| error.to_string())?,
                // One message the encoder refuses costs that message, not the recording.
                Err(error) => tracing::warn!(channel = message.channel, "mcap: {error}"),
            }
        }
        // With enough spares waiting (or the recorder gone), the batch is dropped.
        let _ = spare.try_send(batch);
        Ok(())
    };
    let mut flush = tokio::time::interval(FLUSH_PERIOD);
    flush.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let interrupt = async {
        if exit_on_interrupt && tokio::signal::ctrl_c().await.is_ok() {
            return;
        }
        std::future::pending::<()>().await;
    };
    tokio::pin!(interrupt);
    let mut unflushed = false;
    loop {
        tokio::select! {
            biased;
            () = &mut interrupt => {
                // Take what the run already handed over, then close the file.
                while let Ok(batch) = receiver.try_recv() {
                    write(&mut writer, batch)?;
                }
                let code = match writer.finish() {
                    Ok(_) => 130,
                    Err(error) => {
                        eprintln!("error: --mcap: finishing the recording failed: {error}");
                        1
                    }
                };
                eprintln!("interrupted: the recording is closed");
                std::process::exit(code);
            }
            _ = flush.tick() => {
                if unflushed {
                    writer.flush().map_err(|error| error.to_string())?;
                    unflushed = false;
                }
            }
            batch = receiver.recv() => match batch {
                Some(batch) => {
                    write(&mut writer, batch)?;
                    unflushed = true;
                }
                None => break,
            },
        }
    }
    writer.finish().map_err(|error| error.to_string())?;
    Ok(())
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
