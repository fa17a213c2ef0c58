//! Calibrating the IR ring on the robot (`mage calibrate ir`).
//!
//! No source gives the Magellan's IR curve (rflex.md §5.3: "treat raw byte as
//! uncalibrated"); the B21r's, from Player, is `range_m = coefficient / raw²`. The
//! procedure fits that curve on this robot: the robot stands facing a flat wall at a few
//! known distances, the driver's raw IR values of the sensor facing it are averaged at
//! each, and the least-squares coefficient of `d = c · raw⁻²` is written into a copy of
//! the profile with `calibrated = true`, so that the driver turns the ring on.
//!
//! The pieces are kept apart so that each can be tested: [`measure_raw`] talks to the
//! controller over any byte stream, [`fit`] is arithmetic, [`calibrated_profile`] edits
//! the profile's text.

use crate::decoder::Decoder;
use crate::message::{Command, RUN_MODE_OFF, RUN_MODE_ON, Report};
use crate::profile::RflexProfile;
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};

/// Why a calibration could not be made.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    #[error("the controller's line failed: {0}")]
    Line(#[from] std::io::Error),
    #[error(
        "IR sensor {sensor} reported nothing in {seconds:.1} s (is the IR ring wired and the wall within 0.5 m?)"
    )]
    NoReadings { sensor: usize, seconds: f64 },
    #[error("at least two distances are needed, got {0}")]
    TooFewPoints(usize),
    #[error("the readings do not fit range = coefficient / raw² (coefficient {0})")]
    BadFit(f64),
    #[error("the profile has no `{0}` line in its [ir] section to set")]
    MissingLine(&'static str),
}

/// One distance and the mean raw value the sensor gave there.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IrPoint {
    pub distance_m: f64,
    pub mean_raw: f64,
    pub samples: usize,
}

/// Turns the IR ring on, averages the raw values of ring sensor `sensor` (the profile's
/// index) over `window`, and turns the ring off again.
///
/// # Errors
/// The line failed, or the sensor reported nothing in the window.
pub async fn measure_raw(
    stream: &mut (impl AsyncRead + AsyncWrite + Unpin),
    profile: &RflexProfile,
    sensor: usize,
    window: Duration,
) -> Result<(f64, usize), CalibrationError> {
    let mut on = Vec::new();
    Command::IrRun {
        parameters: profile.ir.run_parameters,
        mode: RUN_MODE_ON,
    }
    .to_frame()
    .write_to(&mut on, false);
    stream.write_all(&on).await?;
    stream.flush().await?;
    let mut decoder = Decoder::new(profile.link.stuffing);
    let mut buffer = [0_u8; 1024];
    let (mut sum, mut count) = (0.0, 0_usize);
    let deadline = tokio::time::Instant::now() + window;
    loop {
        let read = tokio::select! {
            biased;
            () = tokio::time::sleep_until(deadline) => break,
            read = stream.read(&mut buffer) => read?,
        };
        if read == 0 {
            break;
        }
        decoder.push(&buffer[..read]);
        while let Some(frame) = decoder.next_frame() {
            let Ok(frame) = frame else { continue };
            let Ok(Report::Ir(ir)) = Report::from_frame(&frame) else {
                continue;
            };
            for (bank, values) in ir.banks.iter().enumerate() {
                for (index, &raw) in values.values.iter().enumerate() {
                    // Zero is "nothing in range": it says nothing of the curve.
                    if profile.ir_index(bank, index) == Some(sensor) && raw > 0 {
                        sum += f64::from(raw);
                        count += 1;
                    }
                }
            }
        }
    }
    let mut off = Vec::new();
    Command::IrRun {
        parameters: [0; 5],
        mode: RUN_MODE_OFF,
    }
    .to_frame()
    .write_to(&mut off, false);
    stream.write_all(&off).await?;
    stream.flush().await?;
    if count == 0 {
        return Err(CalibrationError::NoReadings {
            sensor,
            seconds: window.as_secs_f64(),
        });
    }
    Ok((sum / count as f64, count))
}

/// The coefficient `c` of `d = c · raw⁻²` that fits the points best (least squares), and
/// the near and far clips the points span.
///
/// # Errors
/// Fewer than two points, or a fit that is not a positive finite number.
pub fn fit(points: &[IrPoint]) -> Result<(f64, f64, f64), CalibrationError> {
    if points.len() < 2 {
        return Err(CalibrationError::TooFewPoints(points.len()));
    }
    let (mut xy, mut xx) = (0.0, 0.0);
    for point in points {
        let x = point.mean_raw.powi(-2);
        xy += x * point.distance_m;
        xx += x * x;
    }
    let coefficient = xy / xx;
    if !(coefficient.is_finite() && coefficient > 0.0) {
        return Err(CalibrationError::BadFit(coefficient));
    }
    let near = points
        .iter()
        .map(|point| point.distance_m)
        .fold(f64::INFINITY, f64::min);
    let far = points
        .iter()
        .map(|point| point.distance_m)
        .fold(0.0, f64::max);
    Ok((coefficient, near, far))
}

/// The profile's TOML text with the fitted curve: `coefficient_m`, `near_clip_m` and
/// `far_clip_m` of its `[ir]` section replaced, and `calibrated = true` and
/// `enabled = true`.
///
/// # Errors
/// The `[ir]` section lacks one of the lines to replace.
pub fn calibrated_profile(
    text: &str,
    coefficient_m: f64,
    near_clip_m: f64,
    far_clip_m: f64,
) -> Result<String, CalibrationError> {
    let mut out = String::with_capacity(text.len() + 64);
    let mut in_ir = false;
    let mut done = [false; 5];
    // `enabled` too: a ring just calibrated is meant to be used.
    let keys = [
        "coefficient_m",
        "near_clip_m",
        "far_clip_m",
        "calibrated",
        "enabled",
    ];
    let values = [
        format!("{coefficient_m:.3}"),
        format!("{near_clip_m:.3}"),
        format!("{far_clip_m:.3}"),
        "true".to_owned(),
        "true".to_owned(),
    ];
    for line in text.lines() {
        let trimmed = line.trim();
        if trimmed.starts_with('[') {
            if in_ir && !done[3] {
                out.push_str("calibrated = true\n");
                done[3] = true;
            }
            in_ir = trimmed == "[ir]";
        }
        let key = trimmed.split('=').next().map(str::trim);
        match keys.iter().position(|&wanted| in_ir && key == Some(wanted)) {
            Some(index) => {
                out.push_str(&format!("{} = {}\n", keys[index], values[index]));
                done[index] = true;
            }
            None => {
                out.push_str(line);
                out.push('\n');
            }
        }
    }
    if in_ir && !done[3] {
        out.push_str("calibrated = true\n");
        done[3] = true;
    }
    if let Some(missing) = keys.iter().zip(done).find(|(_, done)| !done) {
        return Err(CalibrationError::MissingLine(missing.0));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fit_recovers_the_curve_it_was_made_from() {
        let points: Vec<IrPoint> = [0.1, 0.15, 0.2, 0.3, 0.4]
            .iter()
            .map(|&distance_m: &f64| IrPoint {
                distance_m,
                mean_raw: (1234.0 / distance_m).sqrt(),
                samples: 10,
            })
            .collect();
        let (coefficient, near, far) = fit(&points).unwrap();
        assert!((coefficient - 1234.0).abs() < 1e-6, "{coefficient}");
        assert_eq!((near, far), (0.1, 0.4));
        assert!(matches!(
            fit(&points[..1]),
            Err(CalibrationError::TooFewPoints(1))
        ));
    }

    #[test]
    fn the_calibrated_profile_loads_with_the_curve_and_the_ring_in_use() {
        let (_, shipped) = crate::profile::BUILTIN_PROFILES[0];
        // A ring switched off as well as uncalibrated is switched on.
        let text = shipped.replacen("[ir]\nenabled = true", "[ir]\nenabled = false", 1);
        assert_ne!(text, shipped);
        let before = RflexProfile::from_toml_str(&text, "before").unwrap();
        assert!(!before.ir_in_use());
        let edited = calibrated_profile(&text, 1234.5, 0.08, 0.45).unwrap();
        let after = RflexProfile::from_toml_str(&edited, "after").unwrap();
        assert!(after.ir_in_use());
        assert!((after.ir.coefficient_m - 1234.5).abs() < 1e-9);
        assert!((after.ir.far_clip_m - 0.45).abs() < 1e-9);
        // Nothing else changed.
        assert_eq!(after.sonar, before.sonar);
        assert_eq!(after.odometry, before.odometry);
    }
}
