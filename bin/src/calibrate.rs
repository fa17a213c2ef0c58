//! `mage calibrate ir`: fits the IR ring's curve on the robot, against a wall at known
//! distances, and writes a profile that turns the ring on (see
//! [`mage_rflex::calibrate`]).

use mage_rflex::RflexProfile;
use mage_rflex::calibrate::{IrPoint, calibrated_profile, fit, measure_raw};
use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// `mage calibrate`'s flags.
#[derive(Debug, Clone, clap::Args)]
pub struct CalibrateArgs {
    #[command(subcommand)]
    pub what: Calibration,
}

/// What to calibrate.
#[derive(Debug, Clone, clap::Subcommand)]
pub enum Calibration {
    /// The IR ring: the robot faces a flat wall at each distance in turn, and the curve
    /// `range = coefficient / raw²` is fitted to the readings of the sensor facing it.
    Ir(IrArgs),
}

#[derive(Debug, Clone, clap::Args)]
pub struct IrArgs {
    /// The rFlex controller's serial port.
    #[arg(long, value_name = "DEV")]
    pub port: String,
    /// The profile to calibrate (a built-in name or a TOML file).
    #[arg(long, default_value = "magellan-pro", value_name = "NAME|PATH.toml")]
    pub profile: String,
    /// The line's baud rate (default: the profile's).
    #[arg(long, value_name = "N")]
    pub baud: Option<u32>,
    /// The IR sensor facing the wall, by the profile's index (default: the one facing
    /// forward).
    #[arg(long, value_name = "INDEX")]
    pub sensor: Option<usize>,
    /// The distances from the sensor to the wall, metres.
    #[arg(long, default_value = "0.10,0.15,0.20,0.30,0.40", value_name = "M,M,...", value_parser = parse_distances)]
    pub distances: Distances,
    /// How long the readings are averaged at each distance, seconds.
    #[arg(long, default_value_t = 2.0, value_name = "S")]
    pub seconds: f64,
    /// Where the calibrated profile is written.
    #[arg(long, value_name = "PATH.toml")]
    pub out: PathBuf,
}

/// The distances of a calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct Distances(pub Vec<f64>);

fn parse_distances(text: &str) -> Result<Distances, String> {
    let distances = text
        .split(',')
        .map(|part| {
            part.trim()
                .parse::<f64>()
                .ok()
                .filter(|distance| distance.is_finite() && *distance > 0.0 && *distance < 2.0)
                .ok_or_else(|| format!("`{part}` is not a distance in metres between 0 and 2"))
        })
        .collect::<Result<Vec<_>, _>>()?;
    if distances.len() < 2 {
        return Err("at least two distances are needed".to_owned());
    }
    Ok(Distances(distances))
}

/// The profile's TOML text, as [`RflexProfile::load`] finds it.
fn profile_text(name_or_path: &str) -> anyhow::Result<String> {
    if let Some((_, text)) = mage_rflex::BUILTIN_PROFILES
        .iter()
        .find(|(name, _)| *name == name_or_path)
    {
        return Ok((*text).to_owned());
    }
    std::fs::read_to_string(name_or_path)
        .map_err(|error| anyhow::anyhow!("--profile {name_or_path}: {error}"))
}

/// The IR sensor whose heading is nearest straight ahead.
fn forward_sensor(profile: &RflexProfile) -> Option<usize> {
    profile
        .robot
        .ir
        .iter()
        .enumerate()
        .min_by(|(_, a), (_, b)| {
            mage_robot::normalize_angle(a.heading_rad)
                .abs()
                .total_cmp(&mage_robot::normalize_angle(b.heading_rad).abs())
        })
        .map(|(index, _)| index)
}

/// `mage calibrate …`.
///
/// # Errors
/// The exit code (2 for bad input) and the error to print.
pub fn main(args: &CalibrateArgs) -> Result<(), (u8, anyhow::Error)> {
    let Calibration::Ir(args) = &args.what;
    let bad = |error: anyhow::Error| (2, error);
    let mut profile = RflexProfile::load(&args.profile)
        .map_err(|error| bad(anyhow::anyhow!("--profile: {error}")))?;
    if let Some(baud) = args.baud {
        profile.link.baud = baud;
    }
    let text = profile_text(&args.profile).map_err(bad)?;
    let sensor = match args.sensor.or_else(|| forward_sensor(&profile)) {
        Some(sensor) if sensor < profile.robot.ir.len() => sensor,
        _ => {
            return Err(bad(anyhow::anyhow!(
                "--sensor: the profile `{}` has {} IR sensors",
                profile.name,
                profile.robot.ir.len()
            )));
        }
    };
    if !(args.seconds.is_finite() && args.seconds > 0.0 && args.seconds <= 60.0) {
        return Err(bad(anyhow::anyhow!(
            "--seconds: must be between 0 and 60, got {}",
            args.seconds
        )));
    }
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|error| (1, error.into()))?;
    let stdin = std::io::stdin();
    let mut lines = stdin.lock().lines();
    let heading_deg = profile
        .robot
        .ir
        .get(sensor)
        .map_or(0.0, |pose| pose.heading_rad.to_degrees());
    let points = runtime.block_on(async {
        let mut stream = mage_rflex::open_serial(&args.port, profile.link.baud)
            .map_err(|reason| bad(anyhow::anyhow!("--port: cannot open {}: {reason}", args.port)))?;
        let mut points = Vec::new();
        for &distance_m in &args.distances.0 {
            eprint!(
                "place the robot so that IR sensor {sensor} (facing {heading_deg:.1}°) is {distance_m:.2} m from a flat wall, then press Enter: "
            );
            let _ = std::io::stderr().flush();
            match lines.next() {
                Some(Ok(_)) => {}
                _ => return Err((1, anyhow::anyhow!("standard input closed; calibration abandoned"))),
            }
            let (mean_raw, samples) = measure_raw(
                &mut stream,
                &profile,
                sensor,
                Duration::from_secs_f64(args.seconds),
            )
            .await
            .map_err(|error| (1, error.into()))?;
            eprintln!("  {distance_m:.2} m: raw {mean_raw:.1} over {samples} readings");
            points.push(IrPoint {
                distance_m,
                mean_raw,
                samples,
            });
        }
        Ok(points)
    })?;
    let (coefficient_m, near_m, far_m) = fit(&points).map_err(|error| (1, error.into()))?;
    write_profile(&args.out, &text, coefficient_m, near_m, far_m).map_err(|error| (1, error))?;
    println!(
        "mage calibrate ir: range = {coefficient_m:.1} / raw², calibrated from {near_m:.2} to {far_m:.2} m; wrote {} (use it with --profile {})",
        args.out.display(),
        args.out.display()
    );
    Ok(())
}

fn write_profile(
    path: &Path,
    text: &str,
    coefficient_m: f64,
    near_m: f64,
    far_m: f64,
) -> anyhow::Result<()> {
    let calibrated = calibrated_profile(text, coefficient_m, near_m, far_m)?;
    // What is written must load: a profile the driver then refuses helps nobody.
    RflexProfile::from_toml_str(&calibrated, &path.display().to_string())?;
    std::fs::write(path, calibrated)
        .map_err(|error| anyhow::anyhow!("--out {}: {error}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distances_are_read_and_bad_ones_named() {
        assert_eq!(
            parse_distances("0.1, 0.2,0.4"),
            Ok(Distances(vec![0.1, 0.2, 0.4]))
        );
        assert!(parse_distances("0.1").unwrap_err().contains("two"));
        assert!(parse_distances("0.1,-3").unwrap_err().contains("-3"));
        assert!(parse_distances("0.1,x").unwrap_err().contains('x'));
    }

    #[test]
    fn the_forward_sensor_of_the_magellan_pro_is_ir_15() {
        let profile = RflexProfile::magellan_pro().unwrap();
        assert_eq!(forward_sensor(&profile), Some(15));
    }
}
