//! What moves in a world: people walking their paths and doors that open and close on a
//! schedule, read from a sidecar YAML next to a map_server world (`office.people.yaml`
//! beside `office.yaml`) or named with `mage sim --people FILE.yaml`.
//!
//! People walk their paths at their speeds and stop for the robot: a person whose next
//! step would bring them within [`YIELD_GAP_M`] of the robot's body, closer than they
//! are, waits (they do not step aside; avoiding them is the robot's work). Doors follow
//! their schedule whatever is in the way. The simulated base moves them ([`Crowd`]) and
//! publishes where they are as [`Obstacles`], which the sensors, the body and the camera
//! test against on top of the static world. [`Actors::at`] is where everyone would be
//! with no robot in the way.
//!
//! ```yaml
//! people:
//!   - path: [[1.0, 4.5], [9.0, 4.5]]  # the map frame, metres
//!     speed_m_per_s: 1.0              # default 1.0
//!     radius_m: 0.25                  # default 0.25, a body at sonar height
//!     start_s: 0.0                    # waits at its first point until then (default 0)
//!     loop: false                     # false: back and forth; true: round (default false)
//! doors:
//!   - from: [3.0, 1.0]
//!     to: [3.0, 2.0]
//!     thickness_m: 0.05               # default 0.05
//!     closed: [[60, 120], [300, 1e9]] # closed from 60 s to 120 s and from 300 s on
//! ```

use serde::Deserialize;
use std::path::{Path, PathBuf};

/// Why a people-and-doors file cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ActorsError {
    #[error("cannot read people and doors file {path}: {reason}")]
    Read { path: PathBuf, reason: String },
    #[error("people and doors file {path}: {reason}")]
    Invalid { path: PathBuf, reason: String },
}

/// A person walking a path.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Person {
    pub path: Vec<[f64; 2]>,
    #[serde(default = "default_speed")]
    pub speed_m_per_s: f64,
    #[serde(default = "default_radius")]
    pub radius_m: f64,
    #[serde(default)]
    pub start_s: f64,
    #[serde(default, rename = "loop")]
    pub round: bool,
}

/// A door: a slab from `from` to `to`, closed during its intervals.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Door {
    pub from: [f64; 2],
    pub to: [f64; 2],
    #[serde(default = "default_thickness")]
    pub thickness_m: f64,
    /// `[from_s, until_s]` intervals during which the door is closed.
    #[serde(default)]
    pub closed: Vec<[f64; 2]>,
}

fn default_speed() -> f64 {
    1.0
}

fn default_radius() -> f64 {
    0.25
}

fn default_thickness() -> f64 {
    0.05
}

/// Everything that moves in a world.
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Actors {
    #[serde(default)]
    pub people: Vec<Person>,
    #[serde(default)]
    pub doors: Vec<Door>,
}

impl Actors {
    /// Reads and checks a people-and-doors file.
    ///
    /// # Errors
    /// A file that cannot be read, is not YAML of this shape, or holds a value that
    /// cannot move (a non-finite point, a speed or radius that is not positive, an
    /// interval that ends before it starts).
    pub fn load(path: &Path) -> Result<Self, ActorsError> {
        let text = std::fs::read_to_string(path).map_err(|error| ActorsError::Read {
            path: path.to_path_buf(),
            reason: error.to_string(),
        })?;
        Self::from_yaml_str(&text, path)
    }

    /// The sidecar of a map_server world, `STEM.people.yaml` beside `STEM.yaml`, if there
    /// is one.
    ///
    /// # Errors
    /// As [`Actors::load`], for a sidecar that is there.
    pub fn sidecar_of(world_yaml: &Path) -> Result<Option<Self>, ActorsError> {
        let Some(stem) = world_yaml.file_stem() else {
            return Ok(None);
        };
        let sidecar = world_yaml.with_file_name(format!("{}.people.yaml", stem.to_string_lossy()));
        if sidecar.is_file() {
            Self::load(&sidecar).map(Some)
        } else {
            Ok(None)
        }
    }

    /// Parses and checks the text of a file; `path` names it in errors.
    ///
    /// # Errors
    /// As [`Actors::load`].
    pub fn from_yaml_str(text: &str, path: &Path) -> Result<Self, ActorsError> {
        let invalid = |reason: String| ActorsError::Invalid {
            path: path.to_path_buf(),
            reason,
        };
        let actors: Self = if text.trim().is_empty() {
            Self::default()
        } else {
            serde_norway::from_str(text)
                .map_err(|error| invalid(error.to_string().replace('\n', " ")))?
        };
        for (index, person) in actors.people.iter().enumerate() {
            let name = format!("people[{index}]");
            if person.path.is_empty() {
                return Err(invalid(format!("{name}.path has no points")));
            }
            if person.path.iter().flatten().any(|value| !value.is_finite()) {
                return Err(invalid(format!(
                    "{name}.path has a point that is not finite"
                )));
            }
            for (field, value) in [
                ("speed_m_per_s", person.speed_m_per_s),
                ("radius_m", person.radius_m),
            ] {
                if !(value.is_finite() && value > 0.0) {
                    return Err(invalid(format!(
                        "{name}.{field} must be positive, got {value}"
                    )));
                }
            }
            if !(person.start_s.is_finite() && person.start_s >= 0.0) {
                return Err(invalid(format!(
                    "{name}.start_s must be a time from the start, got {}",
                    person.start_s
                )));
            }
        }
        for (index, door) in actors.doors.iter().enumerate() {
            let name = format!("doors[{index}]");
            if door
                .from
                .iter()
                .chain(&door.to)
                .any(|value| !value.is_finite())
            {
                return Err(invalid(format!("{name} has an end that is not finite")));
            }
            if !(door.thickness_m.is_finite() && door.thickness_m > 0.0) {
                return Err(invalid(format!(
                    "{name}.thickness_m must be positive, got {}",
                    door.thickness_m
                )));
            }
            for [from_s, until_s] in &door.closed {
                if from_s.is_nan() || until_s.is_nan() || until_s < from_s {
                    return Err(invalid(format!(
                        "{name}.closed has [{from_s}, {until_s}], which ends before it starts"
                    )));
                }
            }
        }
        Ok(actors)
    }

    /// True when nothing moves.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.people.is_empty() && self.doors.is_empty()
    }

    /// Where everything is at `time_s` seconds from the start with no robot in the way.
    #[must_use]
    pub fn at(&self, time_s: f64) -> Obstacles {
        let walked: Vec<f64> = self
            .people
            .iter()
            .map(|person| (time_s - person.start_s).max(0.0) * person.speed_m_per_s)
            .collect();
        self.placed(&walked, time_s)
    }

    /// The people after walking `walked_m` each, and the doors at `time_s`.
    fn placed(&self, walked_m: &[f64], time_s: f64) -> Obstacles {
        Obstacles {
            discs: self
                .people
                .iter()
                .zip(walked_m)
                .map(|(person, walked_m)| {
                    let (x_m, y_m) = person.position_along(*walked_m);
                    Disc {
                        x_m,
                        y_m,
                        radius_m: person.radius_m,
                    }
                })
                .collect(),
            slabs: self
                .doors
                .iter()
                .filter(|door| {
                    door.closed
                        .iter()
                        .any(|[from_s, until_s]| (*from_s..=*until_s).contains(&time_s))
                })
                .map(|door| Slab::new(door.from, door.to, door.thickness_m / 2.0))
                .collect(),
        }
    }
}

impl Person {
    /// Where the person is `time_s` seconds from the start with no robot in the way.
    #[must_use]
    pub fn position_at(&self, time_s: f64) -> (f64, f64) {
        self.position_along((time_s - self.start_s).max(0.0) * self.speed_m_per_s)
    }

    /// Where the person is after walking `walked_m` along their path.
    #[must_use]
    pub fn position_along(&self, walked_m: f64) -> (f64, f64) {
        let points = &self.path;
        let first = (points[0][0], points[0][1]);
        let mut legs: Vec<([f64; 2], [f64; 2], f64)> = points
            .windows(2)
            .map(|pair| (pair[0], pair[1], leg_length(pair[0], pair[1])))
            .collect();
        if self.round && points.len() >= 2 {
            let (last, start) = (points[points.len() - 1], points[0]);
            legs.push((last, start, leg_length(last, start)));
        }
        let one_way: f64 = legs.iter().map(|leg| leg.2).sum();
        if one_way <= 0.0 {
            return first;
        }
        let walked = walked_m.max(0.0);
        let round_trip = if self.round { one_way } else { 2.0 * one_way };
        let mut along = walked % round_trip;
        if !self.round && along > one_way {
            // On the way back.
            along = round_trip - along;
        }
        for (from, to, length) in &legs {
            if along <= *length {
                let fraction = if *length > 0.0 { along / length } else { 0.0 };
                return (
                    from[0] + (to[0] - from[0]) * fraction,
                    from[1] + (to[1] - from[1]) * fraction,
                );
            }
            along -= length;
        }
        let last = legs.last().map_or(points[0], |leg| leg.1);
        (last[0], last[1])
    }
}

/// How close to the robot's body a person walks before waiting for it to move.
pub const YIELD_GAP_M: f64 = 0.3;

/// The people as they walk, stopping for the robot.
#[derive(Debug, Clone)]
pub struct Crowd {
    actors: std::sync::Arc<Actors>,
    walked_m: Vec<f64>,
}

impl Crowd {
    #[must_use]
    pub fn new(actors: std::sync::Arc<Actors>) -> Self {
        let walked_m = vec![0.0; actors.people.len()];
        Self { actors, walked_m }
    }

    /// Walks everyone on over the `elapsed_s` before `time_s`, each waiting while their
    /// next step would bring them within [`YIELD_GAP_M`] of the robot's body, a circle of
    /// `robot_radius_m` at `robot`.
    pub fn advance(&mut self, time_s: f64, elapsed_s: f64, robot: (f64, f64), robot_radius_m: f64) {
        for (person, walked_m) in self.actors.people.iter().zip(&mut self.walked_m) {
            let walking_s = (time_s - person.start_s).clamp(0.0, elapsed_s);
            if walking_s <= 0.0 {
                continue;
            }
            let gap = |(x_m, y_m): (f64, f64)| {
                (x_m - robot.0).hypot(y_m - robot.1) - person.radius_m - robot_radius_m
            };
            let next_m = *walked_m + walking_s * person.speed_m_per_s;
            let (here, there) = (
                gap(person.position_along(*walked_m)),
                gap(person.position_along(next_m)),
            );
            if there >= YIELD_GAP_M || there >= here {
                *walked_m = next_m;
            }
        }
    }

    /// Where everyone is now, and the doors at `time_s`.
    #[must_use]
    pub fn obstacles(&self, time_s: f64) -> Obstacles {
        self.actors.placed(&self.walked_m, time_s)
    }
}

fn leg_length(from: [f64; 2], to: [f64; 2]) -> f64 {
    (to[0] - from[0]).hypot(to[1] - from[1])
}

/// A person at an instant: an upright cylinder.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Disc {
    pub x_m: f64,
    pub y_m: f64,
    pub radius_m: f64,
}

/// A closed door at an instant: a slab around a segment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Slab {
    from: [f64; 2],
    /// Unit vector along the door, its length and half its thickness.
    along: [f64; 2],
    length_m: f64,
    half_thickness_m: f64,
}

impl Slab {
    fn new(from: [f64; 2], to: [f64; 2], half_thickness_m: f64) -> Self {
        let length_m = leg_length(from, to);
        let along = if length_m > 0.0 {
            [(to[0] - from[0]) / length_m, (to[1] - from[1]) / length_m]
        } else {
            [1.0, 0.0]
        };
        Self {
            from,
            along,
            length_m,
            half_thickness_m,
        }
    }

    /// The point in the slab's frame: along the door from `from`, and across it.
    fn local(&self, x_m: f64, y_m: f64) -> (f64, f64) {
        let (dx, dy) = (x_m - self.from[0], y_m - self.from[1]);
        (
            dx * self.along[0] + dy * self.along[1],
            -dx * self.along[1] + dy * self.along[0],
        )
    }
}

/// Everything that moves, where it is at one instant.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Obstacles {
    pub discs: Vec<Disc>,
    pub slabs: Vec<Slab>,
}

impl Obstacles {
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.discs.is_empty() && self.slabs.is_empty()
    }

    /// The nearest obstacle along a ray from (`x_m`, `y_m`) in the unit direction
    /// (`dx`, `dy`) within `max_range_m`: its distance and the cosine of the incidence
    /// (1 head-on). A ray starting inside one hits it at 0.
    #[must_use]
    pub fn cast(
        &self,
        x_m: f64,
        y_m: f64,
        dx: f64,
        dy: f64,
        max_range_m: f64,
    ) -> Option<(f64, f64)> {
        let mut nearest: Option<(f64, f64)> = None;
        let mut keep = |distance_m: f64, cosine: f64| {
            if distance_m <= max_range_m && nearest.is_none_or(|(best, _)| distance_m < best) {
                nearest = Some((distance_m, cosine));
            }
        };
        for disc in &self.discs {
            let (ox, oy) = (x_m - disc.x_m, y_m - disc.y_m);
            let b = ox * dx + oy * dy;
            let c = ox * ox + oy * oy - disc.radius_m * disc.radius_m;
            if c <= 0.0 {
                keep(0.0, 1.0);
                continue;
            }
            let discriminant = b * b - c;
            if discriminant < 0.0 || b > 0.0 {
                continue;
            }
            let distance_m = -b - discriminant.sqrt();
            let (hit_x, hit_y) = (ox + dx * distance_m, oy + dy * distance_m);
            let cosine = -(hit_x * dx + hit_y * dy) / disc.radius_m;
            keep(distance_m, cosine.clamp(0.0, 1.0));
        }
        for slab in &self.slabs {
            let (u, v) = slab.local(x_m, y_m);
            let (du, dv) = (
                dx * slab.along[0] + dy * slab.along[1],
                -dx * slab.along[1] + dy * slab.along[0],
            );
            // Slabs: along the door [0, length], across it [-h, h].
            let mut enter = f64::NEG_INFINITY;
            let mut leave = f64::INFINITY;
            let mut normal_cosine = 1.0;
            let mut hit = true;
            for (position, direction, low, high) in [
                (u, du, 0.0, slab.length_m),
                (v, dv, -slab.half_thickness_m, slab.half_thickness_m),
            ] {
                if direction.abs() < 1e-12 {
                    if position < low || position > high {
                        hit = false;
                    }
                    continue;
                }
                let (mut near, mut far) =
                    ((low - position) / direction, (high - position) / direction);
                if near > far {
                    std::mem::swap(&mut near, &mut far);
                }
                if near > enter {
                    enter = near;
                    normal_cosine = direction.abs();
                }
                leave = leave.min(far);
            }
            if hit && enter <= leave && leave >= 0.0 {
                // A ray from inside the door meets it at once, head-on as with a person.
                let cosine = if enter < 0.0 { 1.0 } else { normal_cosine };
                keep(enter.max(0.0), cosine);
            }
        }
        nearest
    }

    /// The distance from a point to the nearest obstacle's surface (negative inside;
    /// infinite with none).
    #[must_use]
    pub fn clearance(&self, x_m: f64, y_m: f64) -> f64 {
        self.nearest(x_m, y_m)
            .map_or(f64::INFINITY, |(distance, _)| distance)
    }

    /// The unit direction away from the nearest obstacle at a point.
    #[must_use]
    pub fn away(&self, x_m: f64, y_m: f64) -> Option<(f64, f64)> {
        self.nearest(x_m, y_m).and_then(|(_, away)| away)
    }

    fn nearest(&self, x_m: f64, y_m: f64) -> Option<(f64, Option<(f64, f64)>)> {
        let unit = |dx: f64, dy: f64| {
            let length = dx.hypot(dy);
            (length > 1e-12).then(|| (dx / length, dy / length))
        };
        let discs = self.discs.iter().map(|disc| {
            let (dx, dy) = (x_m - disc.x_m, y_m - disc.y_m);
            (dx.hypot(dy) - disc.radius_m, unit(dx, dy))
        });
        let slabs = self.slabs.iter().map(|slab| {
            let (u, _) = slab.local(x_m, y_m);
            let t = u.clamp(0.0, slab.length_m);
            let closest = (
                slab.from[0] + slab.along[0] * t,
                slab.from[1] + slab.along[1] * t,
            );
            let (dx, dy) = (x_m - closest.0, y_m - closest.1);
            (dx.hypot(dy) - slab.half_thickness_m, unit(dx, dy))
        });
        discs.chain(slabs).min_by(|a, b| a.0.total_cmp(&b.0))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Actors, ActorsError> {
        Actors::from_yaml_str(text, Path::new("people.yaml"))
    }

    #[test]
    fn a_person_walks_back_and_forth_at_their_speed() {
        let actors = parse(
            "people:\n  - path: [[0, 0], [4, 0]]\n    speed_m_per_s: 2.0\n    start_s: 1.0\n",
        )
        .unwrap();
        let person = &actors.people[0];
        assert_eq!(person.position_at(0.0), (0.0, 0.0), "waits for its start");
        assert_eq!(person.position_at(2.0), (2.0, 0.0));
        assert_eq!(person.position_at(3.0), (4.0, 0.0));
        assert_eq!(person.position_at(4.0), (2.0, 0.0), "on the way back");
        assert_eq!(person.position_at(5.0), (0.0, 0.0));
        // Round a two-point path: there and straight back, no jump.
        let pair = parse("people:\n  - path: [[0, 0], [2, 0]]\n    loop: true\n").unwrap();
        assert_eq!(pair.people[0].position_at(3.0), (1.0, 0.0));
        let round = parse("people:\n  - path: [[0, 0], [2, 0], [2, 2]]\n    loop: true\n").unwrap();
        let corner = round.people[0].position_at(4.0 + 2.0 * 2f64.sqrt());
        assert!(corner.0.abs() < 1e-9 && corner.1.abs() < 1e-9, "{corner:?}");
    }

    #[test]
    fn a_person_waits_for_the_robot_in_their_way_and_walks_on_when_it_leaves() {
        let actors = std::sync::Arc::new(
            parse("people:\n  - path: [[0, 0], [10, 0]]\n    speed_m_per_s: 1.0\n").unwrap(),
        );
        let mut crowd = Crowd::new(actors);
        let robot_radius_m = 0.2;
        for tick in 1..=100 {
            crowd.advance(f64::from(tick) * 0.1, 0.1, (5.0, 0.0), robot_radius_m);
        }
        let waiting = crowd.obstacles(10.0).discs[0];
        let gap = (5.0 - waiting.x_m) - 0.25 - robot_radius_m;
        // The last step that kept the gap, of 0.1 m: the person waits within it.
        assert!(
            (YIELD_GAP_M..YIELD_GAP_M + 0.1 + 1e-9).contains(&gap),
            "{gap}"
        );
        assert!(
            waiting.x_m < 5.0 - 0.45,
            "never walks into the robot: {waiting:?}"
        );
        // The robot moves off the path: the person walks on.
        for tick in 101..=120 {
            crowd.advance(f64::from(tick) * 0.1, 0.1, (5.0, 3.0), robot_radius_m);
        }
        let walking = crowd.obstacles(12.0).discs[0];
        assert!(
            (walking.x_m - (waiting.x_m + 2.0)).abs() < 1e-9,
            "{walking:?}"
        );
    }

    #[test]
    fn doors_block_only_while_closed() {
        let actors =
            parse("doors:\n  - from: [0, -1]\n    to: [0, 1]\n    closed: [[10, 20]]\n").unwrap();
        assert!(actors.at(5.0).is_empty());
        let closed = actors.at(15.0);
        let (distance, cosine) = closed
            .cast(-2.0, 0.0, 1.0, 0.0, 5.0)
            .expect("hits the door");
        assert!((distance - 1.975).abs() < 1e-9 && (cosine - 1.0).abs() < 1e-9);
        assert!(
            closed.cast(-2.0, 2.0, 1.0, 0.0, 5.0).is_none(),
            "passes beside it"
        );
        assert!((closed.clearance(0.5, 0.0) - 0.475).abs() < 1e-9);
        assert!(actors.at(25.0).is_empty());
    }

    #[test]
    fn a_ray_meets_a_person_where_a_circle_is() {
        let obstacles = Obstacles {
            discs: vec![Disc {
                x_m: 3.0,
                y_m: 0.0,
                radius_m: 0.25,
            }],
            slabs: Vec::new(),
        };
        let (distance, cosine) = obstacles.cast(0.0, 0.0, 1.0, 0.0, 5.0).unwrap();
        assert!((distance - 2.75).abs() < 1e-12 && (cosine - 1.0).abs() < 1e-12);
        // A grazing ray meets the side at a steep angle.
        let (_, grazing) = obstacles.cast(0.0, 0.24, 1.0, 0.0, 5.0).unwrap();
        assert!(grazing < 0.3, "{grazing}");
        assert!(obstacles.cast(0.0, 0.0, -1.0, 0.0, 5.0).is_none(), "behind");
        assert!(
            obstacles.cast(0.0, 0.0, 1.0, 0.0, 2.0).is_none(),
            "out of reach"
        );
        assert!((obstacles.clearance(1.0, 0.0) - 1.75).abs() < 1e-12);
        assert_eq!(obstacles.away(1.0, 0.0), Some((-1.0, 0.0)));
    }

    #[test]
    fn bad_files_are_one_line_errors_naming_the_field() {
        for (text, named) in [
            ("people:\n  - path: []\n", "people[0].path"),
            (
                "people:\n  - path: [[0, 0]]\n    speed_m_per_s: -1\n",
                "speed_m_per_s",
            ),
            ("people:\n  - path: [[0, 0]]\n    sped: 1\n", "sped"),
            (
                "doors:\n  - from: [0, 0]\n    to: [1, 0]\n    closed: [[5, 1]]\n",
                "doors[0].closed",
            ),
            ("crowd: []\n", "crowd"),
        ] {
            let message = parse(text).expect_err(text).to_string();
            assert!(message.contains(named), "{text:?}: {message}");
            assert!(!message.contains('\n'), "{message}");
        }
        assert_eq!(parse(""), Ok(Actors::default()));
    }
}
