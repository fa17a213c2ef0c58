//! The JSON Schemas of the recording's JSON channels (`jsonschema` in MCAP's terms).
//!
//! The `mage.*` schemas document the channels Foxglove has no well-known schema for; the
//! `foxglove.*` channels are protobuf, with the `foxglove` crate's descriptors.

use serde_json::{Value, json};

/// The JSON Schema of each JSON schema name in [`super::TOPICS`]; none for a name it
/// does not know.
#[must_use]
pub fn schema_definition(name: &str) -> Option<Value> {
    let number = json!({ "type": "number" });
    let integer = json!({ "type": "integer" });
    let string = json!({ "type": "string" });
    let boolean = json!({ "type": "boolean" });
    let stamp = json!({
        "type": "object",
        "description": "run time since start",
        "properties": { "secs": integer, "nanos": integer },
    });
    let pose2d = json!({
        "type": "object",
        "properties": { "x_m": number, "y_m": number, "theta_rad": number },
    });
    let velocity = json!({
        "type": "object",
        "properties": { "translate_m_per_s": number, "rotate_rad_per_s": number },
    });
    let link = json!({
        "type": "object",
        "properties": {
            "connected": boolean, "stale": boolean, "frames_ok": integer,
            "frames_bad_checksum": integer, "frames_truncated": integer,
            "garbage_bytes": integer, "implausible_jumps": integer, "reconnects": integer,
        },
    });
    let range_reading = json!({
        "index": integer, "range_m": { "type": ["number", "null"] }, "stamp": stamp,
    });
    let bumper_reading = json!({ "index": integer, "pressed": boolean, "stamp": stamp });
    let readings = |reading: &Value| json!({ "readings": { "type": "array", "items": { "type": "object", "properties": reading } } });
    let object = |title: &str, properties: Value| {
        json!({
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": title,
            "type": "object",
            "properties": properties,
        })
    };
    Some(match name {
        "mage.RunInfo" => object(
            name,
            json!({
                "source": string, "world": string, "start": { "type": "array", "items": number },
                "seed": integer, "duration_s": number, "mission": string, "periods": string,
                "localize": string, "realtime": boolean, "grid": { "type": "object" },
                "version": string, "profile": { "type": ["object", "null"] },
                "capabilities": { "type": ["object", "null"] },
                "started_at": { "type": "string", "format": "date-time" },
                "time_origin_ns": { "type": "integer", "description": "the log time of run time zero, ns since the Unix epoch" },
                "command_line": { "type": "array", "items": string },
            }),
        ),
        "mage.RangeReadings" => object(name, readings(&range_reading)),
        "mage.BumperReadings" => object(name, readings(&bumper_reading)),
        "mage.RangeReading" => object(name, range_reading),
        "mage.Odometry" => object(
            name,
            json!({
                "pose_in_odom": pose2d, "velocity": velocity,
                "distance_travelled_m": number, "stamp": stamp,
            }),
        ),
        "mage.Battery" => object(name, json!({ "voltage_v": number, "stamp": stamp })),
        "mage.HeadState" => object(
            name,
            json!({
                "pan_rad": number, "tilt_rad": number, "zoom_ratio": number,
                "horizontal_fov_rad": number, "vertical_fov_rad": number,
                "moving": boolean, "stamp": stamp,
            }),
        ),
        "mage.Links" => object(
            name,
            json!({
                "base": link, "head": link,
                "streams": {
                    "type": "object",
                    "description": "each of the base's streams: state (unknown, fresh, late, silent), last_at, gaps, longest_gap_s, rerequests, reports",
                },
                "brake_engaged": { "type": ["boolean", "null"] },
            }),
        ),
        "mage.DispenserReport" => object(
            name,
            json!({
                "laid": integer, "cancelled": integer, "stamp": stamp,
                "last_laid": {
                    "type": ["object", "null"],
                    "properties": { "pose_in_odom": { "type": ["object", "null"] }, "stamp": stamp },
                },
            }),
        ),
        "mage.GroundTruth" => object(
            name,
            json!({
                "pose": pose2d, "velocity": velocity, "distance_m": number,
                "contacts": integer, "in_contact": boolean, "stamp": stamp,
            }),
        ),
        "mage.TruthSample" => object(name, json!({ "sim_seconds": number, "truth": pose2d })),
        "mage.MotionCommand" => object(
            name,
            json!({ "translate_m_per_s": number, "rotate_rad_per_s": number, "issued_at": stamp }),
        ),
        "mage.MotorBias" => object(
            name,
            json!({ "translate_m_per_s": number, "rotate_rad_per_s": number, "produced_at": stamp }),
        ),
        "mage.PeriodTable" => object(
            name,
            json!({ "periods_ms": { "type": "object", "additionalProperties": integer } }),
        ),
        "mage.OperatorCommand" => object(
            name,
            json!({ "line": { "type": "string", "description": "as the control socket takes it" } }),
        ),
        "mage.TeleopDemand" => object(
            name,
            json!({
                "translate_m_per_s": number, "rotate_rad_per_s": number,
                "confirmed_at": { "type": ["object", "null"], "properties": { "secs": integer, "nanos": integer } },
            }),
        ),
        "mage.PoseCovariance" => object(
            name,
            json!({
                "frame_id": { "type": "string" },
                "covariance": {
                    "type": "array",
                    "description": "3 x 3, rows of (x, y, theta) in the map frame: m^2, m rad, rad^2",
                    "items": { "type": "array", "items": number },
                },
                "std_x_m": number, "std_y_m": number, "std_theta_rad": number,
            }),
        ),
        "mage.PlannerMode" => object(
            name,
            json!({ "phase_number": { "type": ["integer", "null"] }, "mode": string, "since": stamp }),
        ),
        "mage.TopoMap" => object(
            name,
            json!({
                "nodes": { "type": "array", "items": { "type": "array", "items": number } },
                "edges": { "type": "array", "items": { "type": "array" } },
                "route": { "type": "array", "items": { "type": "array", "items": number } },
            }),
        ),
        "mage.Sighting" => object(
            name,
            json!({
                "frame_stamp": stamp, "pixel_count": integer,
                "centroid_px": { "type": "array", "items": number },
                "range_m": number, "bearing_rad": number, "estimate": pose2d,
                "perceived_m": { "type": "array", "items": number },
                "matched_ring": { "type": ["integer", "null"] },
                "match_distance_m": { "type": ["number", "null"] },
            }),
        ),
        "mage.Correction" => object(
            name,
            json!({
                "stamp": stamp, "ring": integer, "ring_use": integer,
                "old_estimate": pose2d, "new_estimate": pose2d, "ring_distance_m": number,
                "position_gain": { "type": ["number", "null"] },
                "heading_gain": { "type": ["number", "null"] },
                "since_last_correction_s": { "type": ["number", "null"] },
            }),
        ),
        "mage.KnownRings" => object(
            name,
            json!({ "rings_m": { "type": "array", "items": { "type": "array", "items": number } } }),
        ),
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record::{Encoding, TOPICS};

    #[test]
    fn every_json_topic_has_a_schema_with_its_name() {
        for &(_, schema, encoding) in TOPICS {
            if encoding == Encoding::Json {
                let definition = schema_definition(schema).expect("a schema of its own");
                assert_eq!(definition["title"], schema);
                assert!(definition["properties"].is_object());
            }
        }
    }
}
