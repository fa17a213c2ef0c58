//! The files a run leaves behind, whichever its sources: `summary.json`,
//! `trajectory.csv` and `trajectory.png`, and the maps the robot built.

use crate::run::{RunResult, TrajectorySample};
use crate::summary::Summary;
use image::{Rgb, RgbImage};
use mage_sim::World;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

/// A file of the run directory that could not be written.
#[derive(Debug, thiserror::Error)]
#[error("cannot write {path}: {reason}")]
pub struct OutputError {
    pub path: PathBuf,
    pub reason: String,
}

fn failed(path: &Path, reason: impl std::fmt::Display) -> OutputError {
    OutputError {
        path: path.to_path_buf(),
        reason: reason.to_string(),
    }
}

/// `runs/<UTC timestamp>` under `base`, e.g. `runs/20261213-193000`; a suffix keeps two
/// runs started in the same second apart.
#[must_use]
pub fn timestamped_run_dir(base: &Path, unix_seconds: u64) -> PathBuf {
    let ((year, month, day), (hour, minute, second)) = utc(unix_seconds);
    let stem = format!("{year:04}{month:02}{day:02}-{hour:02}{minute:02}{second:02}");
    let mut candidate = base.join(&stem);
    let mut suffix = 1;
    while candidate.exists() {
        suffix += 1;
        candidate = base.join(format!("{stem}-{suffix}"));
    }
    candidate
}

/// Makes a new run directory in `base` named by the UTC time ([`timestamped_run_dir`]),
/// taking the next suffix when another run made that name first (two runs started in the
/// same second, even in two processes).
///
/// # Errors
/// `base` or the directory cannot be made.
pub fn create_timestamped_run_dir(base: &Path, unix_seconds: u64) -> std::io::Result<PathBuf> {
    let mut last_error = None;
    for _ in 0..64 {
        fs::create_dir_all(base)?;
        let candidate = timestamped_run_dir(base, unix_seconds);
        match fs::create_dir(&candidate) {
            Ok(()) => return Ok(candidate),
            // Taken meanwhile, or `base` taken back by a run that did not start.
            Err(error)
                if matches!(
                    error.kind(),
                    std::io::ErrorKind::AlreadyExists | std::io::ErrorKind::NotFound
                ) =>
            {
                last_error = Some(error);
            }
            Err(error) => return Err(error),
        }
    }
    Err(last_error.unwrap_or_else(|| std::io::Error::other("no free run directory name")))
}

/// `unix_seconds` as an RFC 3339 date and time in UTC, e.g. `2026-12-13T19:30:00Z`.
#[must_use]
pub fn rfc3339(unix_seconds: u64) -> String {
    let ((year, month, day), (hour, minute, second)) = utc(unix_seconds);
    format!("{year:04}-{month:02}-{day:02}T{hour:02}:{minute:02}:{second:02}Z")
}

/// The UTC date and time of day of `unix_seconds`.
fn utc(unix_seconds: u64) -> ((i64, u32, u32), (u64, u64, u64)) {
    let seconds_of_day = unix_seconds % 86_400;
    (
        civil_from_days((unix_seconds / 86_400) as i64),
        (
            seconds_of_day / 3600,
            (seconds_of_day / 60) % 60,
            seconds_of_day % 60,
        ),
    )
}

/// Howard Hinnant's days-to-civil algorithm (proleptic Gregorian, UTC).
fn civil_from_days(days_since_epoch: i64) -> (i64, u32, u32) {
    let z = days_since_epoch + 719_468;
    let era = z.div_euclid(146_097);
    let day_of_era = z.rem_euclid(146_097);
    let year_of_era =
        (day_of_era - day_of_era / 1460 + day_of_era / 36_524 - day_of_era / 146_096) / 365;
    let day_of_year = day_of_era - (365 * year_of_era + year_of_era / 4 - year_of_era / 100);
    let month_index = (5 * day_of_year + 2) / 153;
    let day = (day_of_year - (153 * month_index + 2) / 5 + 1) as u32;
    let month = if month_index < 10 {
        month_index + 3
    } else {
        month_index - 9
    } as u32;
    let year = year_of_era + era * 400 + i64::from(month <= 2);
    (year, month, day)
}

/// Writes `summary` as pretty JSON.
///
/// # Errors
/// The path that could not be written.
pub fn write_summary(path: &Path, summary: &Summary) -> Result<(), OutputError> {
    if let Some(parent) = path
        .parent()
        .filter(|parent| !parent.as_os_str().is_empty())
    {
        fs::create_dir_all(parent).map_err(|error| failed(parent, error))?;
    }
    let json = serde_json::to_string_pretty(summary).map_err(|error| failed(path, error))?;
    fs::write(path, json + "\n").map_err(|error| failed(path, error))
}

/// Writes the run directory: summary, trajectory table and picture, and the maps the
/// robot built: `map.png` (grey = unknown, as in the paper's figures), `map.yaml` +
/// `map.pgm` (ROS map_server, loads back as a world), `topo.json` and `topo.png` (the
/// graph drawn over the map, as in the paper's Figure 10).
///
/// # Errors
/// The first file that could not be written.
pub fn write_run_dir(dir: &Path, result: &RunResult) -> Result<(), OutputError> {
    fs::create_dir_all(dir).map_err(|error| failed(dir, error))?;
    write_summary(&dir.join("summary.json"), &result.summary)?;
    // The other robots of a `--robots N` run, each in a folder of its own.
    for (index, other) in result.others.iter().enumerate() {
        write_run_dir(&dir.join(format!("robot-{}", index + 1)), other)?;
    }
    write_trajectory_csv(&dir.join("trajectory.csv"), &result.trajectory)?;
    if let Some(grid) = &result.grid {
        let png = dir.join("map.png");
        grid.write_png(&png).map_err(|error| failed(&png, error))?;
        let yaml = dir.join("map.yaml");
        grid.write_ros_map(&yaml)
            .map_err(|error| failed(&yaml, error))?;
        if let Some(topo) = &result.topo {
            let drawn = dir.join("topo.png");
            topo.write_png(grid, &drawn)
                .map_err(|error| failed(&drawn, error))?;
        }
    }
    if let Some(topo) = &result.topo {
        let json_path = dir.join("topo.json");
        let json = topo.to_json().map_err(|error| failed(&json_path, error))?;
        fs::write(&json_path, json + "\n").map_err(|error| failed(&json_path, error))?;
    }
    if let Some(known) = &result.known_rings {
        // Where the robot believed its rings were: what `--map-in` loads back.
        let rings = crate::prior::RingsFile {
            rings: known
                .rings
                .iter()
                .map(|ring| [ring.x_m, ring.y_m])
                .collect(),
        };
        let path = dir.join("rings.json");
        let json = serde_json::to_string_pretty(&rings).map_err(|error| failed(&path, error))?;
        fs::write(&path, json + "\n").map_err(|error| failed(&path, error))?;
    }
    let png = dir.join("trajectory.png");
    // Over the floor plan; on a robot without one, over the map it built.
    let floor = match (&result.floor, &result.grid) {
        (Some(floor), _) => Some(std::borrow::Cow::Borrowed(floor.as_ref())),
        (None, Some(grid)) => grid_as_floor(grid).map(std::borrow::Cow::Owned),
        (None, None) => None,
    };
    let Some(floor) = floor else {
        return Ok(());
    };
    let picture = plot_trajectory(&floor, &result.trajectory);
    // Three pixels a cell: a 5 cm map of a 16 m floor is then about a thousand pixels wide.
    let (width, height) = picture.dimensions();
    image::imageops::resize(
        &picture,
        width * 3,
        height * 3,
        image::imageops::FilterType::Nearest,
    )
    .save(&png)
    .map_err(|error| failed(&png, error))
}

/// One row per second of the run: the truth (where there is one) and the robot's
/// estimate. Without a truth the truth's columns are not written.
///
/// # Errors
/// The path that could not be written.
pub fn write_trajectory_csv(
    path: &Path,
    trajectory: &[TrajectorySample],
) -> Result<(), OutputError> {
    let with_truth = trajectory.iter().all(|sample| sample.truth.is_some());
    let mut text = String::from(if with_truth {
        "sim_s,true_x_m,true_y_m,true_theta_rad,est_x_m,est_y_m,est_theta_rad\n"
    } else {
        "sim_s,est_x_m,est_y_m,est_theta_rad\n"
    });
    for sample in trajectory {
        let estimate = sample.estimate;
        match sample.truth.filter(|_| with_truth) {
            Some(truth) => text.push_str(&format!(
                "{},{},{},{},{},{},{}\n",
                sample.sim_seconds,
                truth.x_m,
                truth.y_m,
                truth.theta_rad,
                estimate.x_m,
                estimate.y_m,
                estimate.theta_rad
            )),
            None => text.push_str(&format!(
                "{},{},{},{}\n",
                sample.sim_seconds, estimate.x_m, estimate.y_m, estimate.theta_rad
            )),
        }
    }
    let mut file = fs::File::create(path).map_err(|error| failed(path, error))?;
    file.write_all(text.as_bytes())
        .map_err(|error| failed(path, error))
}

/// The evidence grid as a floor plan to draw on: cells the grid calls occupied are
/// walls. `None` for a grid that cannot make a world (none that the map schema builds).
fn grid_as_floor(grid: &mage_grid::EvidenceGrid) -> Option<World> {
    let geometry = grid.geometry();
    let cells = grid
        .log_odds_units()
        .iter()
        .map(|&units| {
            if units > 0 {
                mage_sim::Cell::Occupied
            } else if units < 0 {
                mage_sim::Cell::Free
            } else {
                mage_sim::Cell::Unknown
            }
        })
        .collect();
    World::from_cells(
        "map",
        geometry.resolution_m,
        mage_robot::Pose2D::new(geometry.origin_x_m, geometry.origin_y_m, 0.0),
        geometry.width_cells,
        geometry.height_cells,
        cells,
        None,
    )
    .ok()
}

/// The floor plan with the true path (green, where there is a truth) and the robot's
/// estimate (red), north up.
#[must_use]
pub fn plot_trajectory(world: &World, trajectory: &[TrajectorySample]) -> RgbImage {
    const WALL: Rgb<u8> = Rgb([40, 40, 40]);
    const FLOOR: Rgb<u8> = Rgb([235, 235, 230]);
    let width = world.width_cells() as u32;
    let height = world.height_cells() as u32;
    let resolution = world.resolution_m();
    let origin = world.origin();
    let mut picture = RgbImage::from_pixel(width.max(1), height.max(1), FLOOR);
    for (row, cells) in (0..height).zip(world.occupancy_rows()) {
        for (column, cell) in (0..width).zip(cells) {
            if cell.blocks() {
                picture.put_pixel(column, height - 1 - row, WALL);
            }
        }
    }
    let mut mark = |x_m: f64, y_m: f64, colour: Rgb<u8>| {
        let column = ((x_m - origin.x_m) / resolution).floor();
        let row = ((y_m - origin.y_m) / resolution).floor();
        if column >= 0.0 && row >= 0.0 && column < f64::from(width) && row < f64::from(height) {
            picture.put_pixel(column as u32, height - 1 - row as u32, colour);
        }
    };
    for pair in trajectory.windows(2) {
        let truth = pair[0].truth.zip(pair[1].truth);
        let paths = truth
            .map(|(from, to)| (from, to, Rgb([0, 150, 0])))
            .into_iter()
            .chain([(pair[0].estimate, pair[1].estimate, Rgb([200, 0, 0]))]);
        for (from, to, colour) in paths {
            let steps = (from.distance_to(&to) / (resolution / 2.0)).ceil().max(1.0) as usize;
            for step in 0..=steps {
                let fraction = step as f64 / steps as f64;
                mark(
                    from.x_m + (to.x_m - from.x_m) * fraction,
                    from.y_m + (to.y_m - from.y_m) * fraction,
                    colour,
                );
            }
        }
    }
    picture
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_dirs_are_named_by_utc_time() {
        let base = tempfile::tempdir().unwrap();
        // 2026-12-13 19:30:00 UTC.
        let dir = timestamped_run_dir(base.path(), 1_797_190_200);
        assert_eq!(dir.file_name().unwrap(), "20261213-193000");
        fs::create_dir_all(&dir).unwrap();
        let second = timestamped_run_dir(base.path(), 1_797_190_200);
        assert_eq!(second.file_name().unwrap(), "20261213-193000-2");
    }

    #[test]
    fn rfc3339_dates_are_utc() {
        assert_eq!(rfc3339(0), "1970-01-01T00:00:00Z");
        assert_eq!(rfc3339(951_782_400 + 3_723), "2000-02-29T01:02:03Z");
    }

    #[test]
    fn civil_dates_around_leap_years() {
        assert_eq!(civil_from_days(0), (1970, 1, 1));
        assert_eq!(civil_from_days(11_016), (2000, 2, 29));
        assert_eq!(civil_from_days(-1), (1969, 12, 31));
    }
}
