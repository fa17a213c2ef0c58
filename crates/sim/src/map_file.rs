//! ROS map_server maps: a YAML description beside a PGM or PNG image.
//!
//! The pixel rules are map_server's (ROS 1 `image_loader.cpp`): the mean of the colour
//! channels (alpha averaged in too in trinary mode), inverted if `negate`, gives
//! p = (255 − mean)/255; p > occupied_thresh is a wall, p < free_thresh is free, anything
//! between is unknown in trinary mode and a partial occupancy in scale mode. In raw mode
//! the (negated) mean is the cell's occupancy in percent, and values above 100 are
//! unknown. Image row 0 is the top of the map.
//!
//! The simulator keeps three states per cell, so a partial occupancy (scale mode) or a
//! raw percentage between the two thresholds becomes [`Cell::Unknown`]: a wall to a body
//! and a ray, and grey on a display, as map_server's trinary mode would show the pixel.

use crate::error::WorldError;
use crate::world::{Cell, Distractor, World};
use mage_robot::Pose2D;
use serde_norway::Value;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// map_saver's pixel values and thresholds, which load back to the same cells.
const SAVED_FREE: u8 = 254;
const SAVED_OCCUPIED: u8 = 0;
const SAVED_UNKNOWN: u8 = 205;
const SAVED_OCCUPIED_THRESH: f64 = 0.65;
const SAVED_FREE_THRESH: f64 = 0.196;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Mode {
    Trinary,
    Scale,
    Raw,
}

impl World {
    /// Loads a map_server map from its YAML file; the image path in it is taken relative
    /// to the YAML file's folder unless absolute. `negate`, the thresholds and `mode` may
    /// be left out (0, map_saver's 0.65 and 0.196, trinary); `image`, `resolution` and
    /// `origin` may not. The default start is the free point farthest from any wall.
    ///
    /// # Errors
    /// A [`WorldError`] naming the file and what is wrong with it.
    pub fn load(path: &Path) -> Result<World, WorldError> {
        let text = std::fs::read_to_string(path).map_err(|source| {
            if source.kind() == std::io::ErrorKind::NotFound {
                WorldError::MissingFile {
                    path: path.to_owned(),
                }
            } else {
                WorldError::Read {
                    path: path.to_owned(),
                    source,
                }
            }
        })?;
        let document: Value =
            serde_norway::from_str(&text).map_err(|source| WorldError::MalformedYaml {
                path: path.to_owned(),
                source,
            })?;
        let keys = Keys { path, document };

        let image_name = keys.string("image")?;
        let resolution_m = keys.number("resolution")?;
        if !(resolution_m.is_finite() && resolution_m > 0.0) {
            return Err(WorldError::NonPositiveResolution {
                path: path.to_owned(),
                resolution_m,
            });
        }
        let origin = keys.origin()?;
        let negate = keys.flag_or("negate", false)?;
        let occupied_thresh = keys.number_or("occupied_thresh", SAVED_OCCUPIED_THRESH)?;
        let free_thresh = keys.number_or("free_thresh", SAVED_FREE_THRESH)?;
        if !(0.0..=1.0).contains(&free_thresh)
            || !(0.0..=1.0).contains(&occupied_thresh)
            || free_thresh > occupied_thresh
        {
            return Err(WorldError::ThresholdsOutOfOrder {
                path: path.to_owned(),
                free_thresh,
                occupied_thresh,
            });
        }
        let mode = match keys.document.get("mode") {
            None | Some(Value::Null) => Mode::Trinary,
            Some(value) => match value.as_str() {
                Some("trinary") => Mode::Trinary,
                Some("scale") => Mode::Scale,
                Some("raw") => Mode::Raw,
                _ => {
                    return Err(WorldError::BadMode {
                        path: path.to_owned(),
                        mode: describe(value),
                    });
                }
            },
        };

        let image_path = {
            let named = PathBuf::from(&image_name);
            if named.is_absolute() {
                named
            } else {
                path.parent().unwrap_or(Path::new("")).join(named)
            }
        };
        if !image_path.is_file() {
            return Err(WorldError::ImageMissing {
                path: path.to_owned(),
                image: image_path,
            });
        }
        let decode_error = |source| WorldError::ImageDecode {
            path: path.to_owned(),
            image: image_path.clone(),
            source,
        };
        let image = image::ImageReader::open(&image_path)
            .map_err(|source| decode_error(image::ImageError::IoError(source)))?
            .with_guessed_format()
            .map_err(|source| decode_error(image::ImageError::IoError(source)))?
            .decode()
            .map_err(decode_error)?;

        let color = image.color();
        let is_gray = color.channel_count() <= 2;
        let has_alpha = color.has_alpha();
        let rgba = image.to_rgba8();
        let (width, height) = (rgba.width() as usize, rgba.height() as usize);
        let mut cells = vec![Cell::Unknown; width * height];
        for (image_x, image_y, pixel) in rgba.enumerate_pixels() {
            let [red, green, blue, alpha] = pixel.0;
            let mut sum = if is_gray {
                f64::from(red)
            } else {
                f64::from(red) + f64::from(green) + f64::from(blue)
            };
            let mut count = if is_gray { 1.0 } else { 3.0 };
            if mode == Mode::Trinary && has_alpha {
                sum += f64::from(alpha);
                count += 1.0;
            }
            let mut mean = sum / count;
            if negate {
                mean = 255.0 - mean;
            }
            let cell = match mode {
                Mode::Raw => {
                    // map_server stores the truncated mean as the cell's value.
                    let percent = mean as i64;
                    if (0..=100).contains(&percent) {
                        classify(percent as f64 / 100.0, free_thresh, occupied_thresh)
                    } else {
                        Cell::Unknown
                    }
                }
                Mode::Trinary | Mode::Scale => {
                    classify((255.0 - mean) / 255.0, free_thresh, occupied_thresh)
                }
            };
            let row = height - 1 - image_y as usize;
            cells[row * width + image_x as usize] = cell;
        }
        let name = path.file_stem().map_or_else(
            || "map".to_owned(),
            |stem| stem.to_string_lossy().into_owned(),
        );
        let distractors = keys.distractors()?;
        World::from_cells(name, resolution_m, origin, width, height, cells, None)
            .map(|world| world.with_distractors(distractors))
    }
}

fn classify(occupancy: f64, free_thresh: f64, occupied_thresh: f64) -> Cell {
    if occupancy > occupied_thresh {
        Cell::Occupied
    } else if occupancy < free_thresh {
        Cell::Free
    } else {
        Cell::Unknown
    }
}

fn describe(value: &Value) -> String {
    serde_norway::to_string(value)
        .map(|text| text.trim().to_owned())
        .unwrap_or_else(|_| format!("{value:?}"))
}

/// Typed access to the YAML keys, each failure naming the file and the key.
struct Keys<'a> {
    path: &'a Path,
    document: Value,
}

impl Keys<'_> {
    fn required(&self, key: &'static str) -> Result<&Value, WorldError> {
        match self.document.get(key) {
            None | Some(Value::Null) => Err(WorldError::MissingKey {
                path: self.path.to_owned(),
                key,
            }),
            Some(value) => Ok(value),
        }
    }

    fn invalid(&self, key: &'static str, reason: String) -> WorldError {
        WorldError::InvalidKey {
            path: self.path.to_owned(),
            key,
            reason,
        }
    }

    fn string(&self, key: &'static str) -> Result<String, WorldError> {
        let value = self.required(key)?;
        match value.as_str() {
            Some(text) if !text.is_empty() => Ok(text.to_owned()),
            _ => Err(self.invalid(key, format!("must be a file name, got {}", describe(value)))),
        }
    }

    fn number(&self, key: &'static str) -> Result<f64, WorldError> {
        let value = self.required(key)?;
        value
            .as_f64()
            .ok_or_else(|| self.invalid(key, format!("must be a number, got {}", describe(value))))
    }

    fn number_or(&self, key: &'static str, default: f64) -> Result<f64, WorldError> {
        match self.document.get(key) {
            None | Some(Value::Null) => Ok(default),
            Some(_) => self.number(key),
        }
    }

    fn flag_or(&self, key: &'static str, default: bool) -> Result<bool, WorldError> {
        match self.document.get(key) {
            None | Some(Value::Null) => Ok(default),
            Some(Value::Bool(flag)) => Ok(*flag),
            Some(value) => match value.as_i64() {
                Some(0) => Ok(false),
                Some(1) => Ok(true),
                _ => Err(self.invalid(
                    key,
                    format!("must be 0, 1, true or false, got {}", describe(value)),
                )),
            },
        }
    }

    /// The optional `distractors: [[x1, y1, x2, y2], ...]`: green cables on the floor.
    fn distractors(&self) -> Result<Vec<Distractor>, WorldError> {
        const KEY: &str = "distractors";
        let items = match self.document.get(KEY) {
            None | Some(Value::Null) => return Ok(Vec::new()),
            Some(Value::Sequence(items)) => items,
            Some(value) => {
                return Err(self.invalid(
                    KEY,
                    format!(
                        "must be a list of [x1, y1, x2, y2], got {}",
                        describe(value)
                    ),
                ));
            }
        };
        items
            .iter()
            .map(|item| {
                let numbers: Option<Vec<f64>> = item
                    .as_sequence()
                    .and_then(|values| values.iter().map(Value::as_f64).collect());
                match numbers.as_deref() {
                    Some(&[start_x_m, start_y_m, end_x_m, end_y_m])
                        if [start_x_m, start_y_m, end_x_m, end_y_m]
                            .iter()
                            .all(|value| value.is_finite()) =>
                    {
                        Ok(Distractor {
                            start_x_m,
                            start_y_m,
                            end_x_m,
                            end_y_m,
                        })
                    }
                    _ => Err(self.invalid(
                        KEY,
                        format!(
                            "each entry must be four finite numbers [x1, y1, x2, y2], got {}",
                            describe(item)
                        ),
                    )),
                }
            })
            .collect()
    }

    fn origin(&self) -> Result<Pose2D, WorldError> {
        const KEY: &str = "origin";
        let value = self.required(KEY)?;
        let numbers: Option<Vec<f64>> = value
            .as_sequence()
            .map(|items| {
                items
                    .iter()
                    .map(Value::as_f64)
                    .collect::<Option<Vec<f64>>>()
            })
            .unwrap_or(None);
        match numbers.as_deref() {
            Some(&[x_m, y_m, yaw_rad])
                if x_m.is_finite() && y_m.is_finite() && yaw_rad.is_finite() =>
            {
                Ok(Pose2D::new(x_m, y_m, yaw_rad))
            }
            _ => Err(self.invalid(
                KEY,
                format!(
                    "must be three finite numbers [x, y, yaw], got {}",
                    describe(value)
                ),
            )),
        }
    }
}

/// Writes `world` as map_saver would: a trinary PGM beside the YAML file.
pub(crate) fn write(world: &World, yaml_path: &Path) -> Result<(), WorldError> {
    let write_error = |path: &Path, source| WorldError::Write {
        path: path.to_owned(),
        source,
    };
    let stem = yaml_path.file_stem().map_or_else(
        || "map".to_owned(),
        |stem| stem.to_string_lossy().into_owned(),
    );
    let image_name = format!("{stem}.pgm");
    let image_path = yaml_path.with_file_name(&image_name);

    let (width, height) = (world.width_cells(), world.height_cells());
    let mut pgm = format!("P5\n{width} {height}\n255\n").into_bytes();
    pgm.reserve(width * height);
    // The image's first row is the map's top row.
    let rows: Vec<&[Cell]> = world.occupancy_rows().collect();
    for row in rows.iter().rev() {
        pgm.extend(row.iter().map(|cell| match cell {
            Cell::Free => SAVED_FREE,
            Cell::Occupied => SAVED_OCCUPIED,
            Cell::Unknown => SAVED_UNKNOWN,
        }));
    }
    std::fs::write(&image_path, pgm).map_err(|source| write_error(&image_path, source))?;

    let origin = world.origin();
    let mut yaml = String::new();
    // `{}` prints the shortest decimal that reads back to the same f64.
    let _ = writeln!(yaml, "image: {image_name}");
    let _ = writeln!(yaml, "resolution: {}", world.resolution_m());
    let _ = writeln!(
        yaml,
        "origin: [{}, {}, {}]",
        origin.x_m, origin.y_m, origin.theta_rad
    );
    let _ = writeln!(yaml, "negate: 0");
    let _ = writeln!(yaml, "occupied_thresh: {SAVED_OCCUPIED_THRESH}");
    let _ = writeln!(yaml, "free_thresh: {SAVED_FREE_THRESH}");
    let _ = writeln!(yaml, "mode: trinary");
    if !world.distractors().is_empty() {
        let entries: Vec<String> = world
            .distractors()
            .iter()
            .map(|cable| {
                format!(
                    "[{}, {}, {}, {}]",
                    cable.start_x_m, cable.start_y_m, cable.end_x_m, cable.end_y_m
                )
            })
            .collect();
        let _ = writeln!(yaml, "distractors: [{}]", entries.join(", "));
    }
    std::fs::write(yaml_path, yaml).map_err(|source| write_error(yaml_path, source))
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{GrayImage, Luma, Rgba, RgbaImage};
    use tempfile::TempDir;

    /// A 4 × 3 gray fixture, image rows top first: wall, free, grey, and a dark top row.
    const GRAY_ROWS: [[u8; 4]; 3] = [[0, 0, 0, 0], [254, 254, 205, 0], [254, 254, 254, 0]];

    fn write_yaml(dir: &TempDir, name: &str, body: &str) -> PathBuf {
        let path = dir.path().join(name);
        std::fs::write(&path, body).unwrap();
        path
    }

    fn gray_image() -> GrayImage {
        GrayImage::from_fn(4, 3, |x, y| Luma([GRAY_ROWS[y as usize][x as usize]]))
    }

    fn yaml(image: &str, extra: &str) -> String {
        format!("image: {image}\nresolution: 0.1\norigin: [-1.0, 2.0, 0.0]\n{extra}")
    }

    fn cells_top_first(world: &World) -> Vec<Vec<Cell>> {
        let mut rows: Vec<Vec<Cell>> = world.occupancy_rows().map(<[Cell]>::to_vec).collect();
        rows.reverse();
        rows
    }

    use Cell::{Free as F, Occupied as O, Unknown as U};

    #[test]
    fn trinary_pgm_follows_map_server() {
        let dir = TempDir::new().unwrap();
        gray_image().save(dir.path().join("m.pgm")).unwrap();
        let path = write_yaml(&dir, "m.yaml", &yaml("m.pgm", "negate: 0\nmode: trinary\n"));
        let world = World::load(&path).unwrap();
        assert_eq!(world.name(), "m");
        assert_eq!((world.width_cells(), world.height_cells()), (4, 3));
        assert_eq!(
            cells_top_first(&world),
            vec![vec![O, O, O, O], vec![F, F, U, O], vec![F, F, F, O]]
        );
        // The origin is the lower-left corner: the bottom-left cell is free.
        assert!(!world.is_occupied_at(-0.95, 2.05));
        assert!(world.is_occupied_at(-0.95, 2.25));
    }

    #[test]
    fn negate_swaps_black_and_white() {
        let dir = TempDir::new().unwrap();
        gray_image().save(dir.path().join("m.pgm")).unwrap();
        let path = write_yaml(&dir, "n.yaml", &yaml("m.pgm", "negate: 1\n"));
        let world = World::load(&path).unwrap();
        // 254 becomes 1 (p ≈ 0.996, wall); 0 becomes 255 (free); 205 becomes 50 (p ≈ 0.8).
        assert_eq!(
            cells_top_first(&world),
            vec![vec![F, F, F, F], vec![O, O, O, F], vec![O, O, O, F]]
        );
    }

    #[test]
    fn ascii_pgm_loads() {
        let dir = TempDir::new().unwrap();
        let mut text = String::from("P2\n# a comment\n4 3\n255\n");
        for row in GRAY_ROWS {
            text.push_str(&format!("{} {} {} {}\n", row[0], row[1], row[2], row[3]));
        }
        std::fs::write(dir.path().join("a.pgm"), text).unwrap();
        let path = write_yaml(&dir, "a.yaml", &yaml("a.pgm", ""));
        let world = World::load(&path).unwrap();
        assert_eq!(cells_top_first(&world)[1], vec![F, F, U, O]);
    }

    #[test]
    fn scale_mode_png_with_alpha() {
        let dir = TempDir::new().unwrap();
        // Left to right: free, partial (p = 0.5), wall, and a transparent white pixel.
        let image = RgbaImage::from_fn(4, 1, |x, _| match x {
            0 => Rgba([255, 255, 255, 255]),
            1 => Rgba([127, 128, 128, 255]),
            2 => Rgba([0, 0, 0, 255]),
            _ => Rgba([255, 255, 255, 0]),
        });
        image.save(dir.path().join("s.png")).unwrap();
        let scale = write_yaml(&dir, "s.yaml", &yaml("s.png", "mode: scale\n"));
        assert_eq!(
            cells_top_first(&World::load(&scale).unwrap()),
            vec![vec![F, U, O, F]]
        );
        // Trinary mode averages alpha in: the transparent white pixel becomes p = 0.25.
        let trinary = write_yaml(&dir, "t.yaml", &yaml("s.png", "mode: trinary\n"));
        assert_eq!(
            cells_top_first(&World::load(&trinary).unwrap()),
            vec![vec![F, U, O, U]]
        );
    }

    #[test]
    fn raw_mode_reads_percentages() {
        let dir = TempDir::new().unwrap();
        let image = GrayImage::from_fn(4, 1, |x, _| Luma([[0, 10, 100, 255][x as usize]]));
        image.save(dir.path().join("r.png")).unwrap();
        let path = write_yaml(&dir, "r.yaml", &yaml("r.png", "mode: raw\n"));
        assert_eq!(
            cells_top_first(&World::load(&path).unwrap()),
            vec![vec![F, F, O, U]]
        );
        let negated = write_yaml(&dir, "rn.yaml", &yaml("r.png", "mode: raw\nnegate: true\n"));
        // Negated: 255, 245, 155 are above 100 (unknown); 0 is free.
        assert_eq!(
            cells_top_first(&World::load(&negated).unwrap()),
            vec![vec![U, U, U, F]]
        );
    }

    #[test]
    fn distractors_load_when_listed_and_old_files_have_none() {
        let dir = TempDir::new().unwrap();
        gray_image().save(dir.path().join("d.pgm")).unwrap();
        let plain = write_yaml(&dir, "plain.yaml", &yaml("d.pgm", ""));
        assert!(World::load(&plain).unwrap().distractors().is_empty());
        let listed = write_yaml(
            &dir,
            "listed.yaml",
            &yaml(
                "d.pgm",
                "distractors: [[0.1, 0.2, 1.5, 0.2], [1, 1, 1, 2]]\n",
            ),
        );
        let world = World::load(&listed).unwrap();
        assert_eq!(
            world.distractors(),
            &[
                Distractor {
                    start_x_m: 0.1,
                    start_y_m: 0.2,
                    end_x_m: 1.5,
                    end_y_m: 0.2
                },
                Distractor {
                    start_x_m: 1.0,
                    start_y_m: 1.0,
                    end_x_m: 1.0,
                    end_y_m: 2.0
                },
            ]
        );
        let copy = dir.path().join("copy.yaml");
        world.write_map_server(&copy).unwrap();
        assert_eq!(
            World::load(&copy).unwrap().distractors(),
            world.distractors()
        );
        let bad = write_yaml(
            &dir,
            "bad.yaml",
            &yaml("d.pgm", "distractors: [[1, 2, 3]]\n"),
        );
        let message = World::load(&bad).unwrap_err().to_string();
        assert!(
            message.contains("distractors") && message.contains("four"),
            "{message}"
        );
    }

    #[test]
    fn export_round_trip_gives_the_same_cells() {
        let dir = TempDir::new().unwrap();
        for name in ["hicks", "lab"] {
            let world = World::builtin(name).unwrap();
            let path = dir.path().join(format!("{name}.yaml"));
            world.write_map_server(&path).unwrap();
            let loaded = World::load(&path).unwrap();
            assert_eq!(loaded.width_cells(), world.width_cells());
            assert_eq!(loaded.height_cells(), world.height_cells());
            assert_eq!(loaded.resolution_m(), world.resolution_m());
            assert_eq!(loaded.origin(), world.origin());
            assert!(loaded.occupancy_rows().eq(world.occupancy_rows()));
        }
    }

    proptest::proptest! {
        #[test]
        fn any_world_survives_the_map_server_round_trip(
            width in 1..40usize,
            height in 1..30usize,
            seed in proptest::collection::vec(0..3u8, 1200),
            resolution_m in 0.001..1.0f64,
            x_m in -100.0..100.0f64,
            y_m in -100.0..100.0f64,
            yaw_rad in -3.0..3.0f64,
        ) {
            let cells: Vec<Cell> = seed[..width * height]
                .iter()
                .map(|value| [Cell::Free, Cell::Occupied, Cell::Unknown][usize::from(*value)])
                .collect();
            let origin = Pose2D::new(x_m, y_m, yaw_rad);
            let world = World::from_cells("p", resolution_m, origin, width, height, cells, None).unwrap();
            let dir = TempDir::new().unwrap();
            let path = dir.path().join("p.yaml");
            world.write_map_server(&path).unwrap();
            let loaded = World::load(&path).unwrap();
            proptest::prop_assert_eq!(loaded.resolution_m(), resolution_m);
            proptest::prop_assert_eq!(loaded.origin(), origin);
            proptest::prop_assert!(loaded.occupancy_rows().eq(world.occupancy_rows()));
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]
        #[test]
        fn garbage_files_give_errors_not_panics(
            yaml_bytes in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..200),
            image in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..200),
            header in 0..3usize,
        ) {
            let dir = TempDir::new().unwrap();
            // Garbage behind a real PGM or PNG signature reaches the decoders themselves.
            let mut bytes = [&b""[..], b"P5\n4 3\n255\n", b"\x89PNG\r\n\x1a\n"][header].to_vec();
            bytes.extend(&image);
            std::fs::write(dir.path().join("g.pgm"), bytes).unwrap();
            let garbage = write_yaml(&dir, "garbage.yaml", &String::from_utf8_lossy(&yaml_bytes));
            let _ = World::load(&garbage);
            let valid = write_yaml(&dir, "valid.yaml", &yaml("g.pgm", ""));
            let _ = World::load(&valid);
        }
    }

    #[test]
    fn each_bad_input_names_the_file_and_the_problem() {
        let dir = TempDir::new().unwrap();
        gray_image().save(dir.path().join("m.pgm")).unwrap();
        std::fs::write(dir.path().join("junk.png"), b"not an image at all").unwrap();
        let check = |name: &str, body: &str, expected: fn(&WorldError) -> bool| {
            let path = write_yaml(&dir, name, body);
            let error = World::load(&path).unwrap_err();
            assert!(expected(&error), "{name}: {error:?}");
            assert!(error.to_string().contains(name), "{name}: {error}");
        };
        let missing = dir.path().join("absent.yaml");
        let error = World::load(&missing).unwrap_err();
        assert!(matches!(error, WorldError::MissingFile { .. }));
        assert!(error.to_string().contains("absent.yaml"));

        check("bad-yaml.yaml", "image: [unclosed\n", |e| {
            matches!(e, WorldError::MalformedYaml { .. })
        });
        check("no-res.yaml", "image: m.pgm\norigin: [0, 0, 0]\n", |e| {
            matches!(
                e,
                WorldError::MissingKey {
                    key: "resolution",
                    ..
                }
            )
        });
        check(
            "bad-origin.yaml",
            "image: m.pgm\nresolution: 0.1\norigin: [0, 0]\n",
            |e| matches!(e, WorldError::InvalidKey { key: "origin", .. }),
        );
        check("bad-negate.yaml", &yaml("m.pgm", "negate: maybe\n"), |e| {
            matches!(e, WorldError::InvalidKey { key: "negate", .. })
        });
        check("no-image.yaml", &yaml("gone.pgm", ""), |e| {
            matches!(e, WorldError::ImageMissing { .. })
        });
        check("junk.yaml", &yaml("junk.png", ""), |e| {
            matches!(e, WorldError::ImageDecode { .. })
        });
        check(
            "zero-res.yaml",
            "image: m.pgm\nresolution: 0\norigin: [0, 0, 0]\n",
            |e| matches!(e, WorldError::NonPositiveResolution { .. }),
        );
        check(
            "thresholds.yaml",
            &yaml("m.pgm", "occupied_thresh: 0.2\nfree_thresh: 0.6\n"),
            |e| matches!(e, WorldError::ThresholdsOutOfOrder { .. }),
        );
        check("mode.yaml", &yaml("m.pgm", "mode: fancy\n"), |e| {
            matches!(e, WorldError::BadMode { .. })
        });
    }
}
