//! The simulator file: the shipped example is the defaults, every field is read and
//! changes what the simulated robot senses, and bad files are one-line errors.

use mage_robot::{
    BaseDriver, BaseLink, DispenserLink, HeadCommand, HeadDriver, HeadLink, MotionCommand, Pose2D,
    RingDispenser, RingDrop, RobotState, RunClock,
};
use mage_sim::{
    CameraConfig, Cell, Distractor, SimBase, SimConfig, SimFile, SimFileError, SimHead, World,
};
use std::collections::BTreeSet;
use std::hash::{Hash, Hasher};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

const EXAMPLE: &str = include_str!("../sim-config.example.toml");

/// Every leaf of a TOML table, as dotted paths (arrays are leaves).
fn leaves(value: &toml::Value, prefix: &str, out: &mut BTreeSet<String>) {
    match value {
        toml::Value::Table(table) => {
            for (key, child) in table {
                let path = if prefix.is_empty() {
                    key.clone()
                } else {
                    format!("{prefix}.{key}")
                };
                leaves(child, &path, out);
            }
        }
        _ => {
            out.insert(prefix.to_owned());
        }
    }
}

/// Equal as TOML, with floats within a few ulps (the example spells the defaults in
/// decimal).
fn close(a: &toml::Value, b: &toml::Value) -> bool {
    match (a, b) {
        (toml::Value::Table(a), toml::Value::Table(b)) => {
            a.len() == b.len()
                && a.iter()
                    .all(|(key, value)| b.get(key).is_some_and(|other| close(value, other)))
        }
        (toml::Value::Array(a), toml::Value::Array(b)) => {
            a.len() == b.len() && a.iter().zip(b).all(|(a, b)| close(a, b))
        }
        (toml::Value::Float(a), toml::Value::Float(b)) => {
            (a - b).abs() <= 1e-12 * a.abs().max(b.abs()).max(1.0)
        }
        (toml::Value::Integer(a), toml::Value::Float(b))
        | (toml::Value::Float(b), toml::Value::Integer(a)) => (*a as f64 - b).abs() < 1e-12,
        _ => a == b,
    }
}

fn as_toml(file: &SimFile) -> toml::Value {
    toml::Value::try_from(file).expect("a simulator file serializes")
}

#[test]
fn the_shipped_example_lists_every_field_at_its_default() {
    let example = SimFile::from_toml_str(EXAMPLE, "example").expect("the example loads");
    let (read, defaults) = (as_toml(&example), as_toml(&SimFile::default()));
    assert!(
        close(&read, &defaults),
        "example:\n{read}\ndefaults:\n{defaults}"
    );
    let mut in_example = BTreeSet::new();
    leaves(&toml::from_str(EXAMPLE).unwrap(), "", &mut in_example);
    let mut in_defaults = BTreeSet::new();
    leaves(&defaults, "", &mut in_defaults);
    assert_eq!(
        in_example, in_defaults,
        "the example names every field once"
    );
}

#[test]
fn an_empty_file_is_the_defaults() {
    assert_eq!(SimFile::from_toml_str("", "empty"), Ok(SimFile::default()));
    let partial = SimFile::from_toml_str("[sonar]\nnoise_base_m = 0.05\n", "partial").unwrap();
    assert_eq!(partial.sonar.noise_base_m, 0.05);
    assert_eq!(
        partial.sonar.rays_per_cone,
        SimFile::default().sonar.rays_per_cone
    );
    assert_eq!(partial.odometry, SimFile::default().odometry);
}

#[test]
fn unknown_fields_and_bad_values_are_one_line_errors_naming_them() {
    let cases = [
        ("[sonar]\nnoise_base = 0.05\n", "noise_base"),
        ("[sonr]\nnoise_base_m = 0.05\n", "sonr"),
        (
            "[sonar]\nfalse_echo_probability = 1.5\n",
            "sonar.false_echo_probability",
        ),
        (
            "[odometry]\nalpha = [0.1, 0.1, -0.1, 0.1]\n",
            "odometry.alpha3",
        ),
        ("[odometry]\nalpha = [0.1, 0.1]\n", "alpha"),
        ("[camera]\nframe_period_s = -1.0\n", "seconds"),
        ("[camera]\nbrightness_spread = 2.0\n", "brightness_spread"),
        (
            "[camera.errors]\npan_bias_max_rad = 3.0\n",
            "errors.pan_bias_max_rad",
        ),
        (
            "[dispenser]\nscatter_sigma_m = -0.1\n",
            "dispenser.scatter_sigma_m",
        ),
        // What the profile says is not the simulator file's to change.
        ("[camera]\nheight_m = 0.6\n", "height_m"),
        ("[camera.dispenser]\nscatter_sigma_m = 0.1\n", "dispenser"),
        ("sonar_ring_period_s = \"fast\"\n", "sonar_ring_period_s"),
        // A tick under a millisecond, or rays by the hundred thousand, would never finish.
        ("sonar_ring_period_s = 1e-9\n", "sonar_ring_period_s"),
        ("[sonar]\nrays_per_cone = 100000\n", "sonar.rays_per_cone"),
        ("[sonar\n", "sonar"),
    ];
    for (text, named) in cases {
        let error = SimFile::from_toml_str(text, "lab.toml").expect_err(text);
        let message = error.to_string();
        assert!(
            !message.contains('\n'),
            "{text:?}: more than one line: {message}"
        );
        assert!(message.contains("lab.toml"), "{text:?}: {message}");
        assert!(
            message.contains(named),
            "{text:?} should name {named}: {message}"
        );
    }
    let missing = SimFile::load(std::path::Path::new("/nonexistent/sim.toml")).unwrap_err();
    assert!(matches!(missing, SimFileError::Read { .. }), "{missing}");
}

/// A 7 × 5 m room with a green cable on the floor, the robot in its west half facing
/// east at an angle (so that rays meet the walls at grazing angles).
fn room() -> Arc<World> {
    let (width, height) = (140, 100);
    let cells = (0..width * height)
        .map(|index| {
            let (column, row) = (index % width, index / width);
            if column == 0 || row == 0 || column == width - 1 || row == height - 1 {
                Cell::Occupied
            } else {
                Cell::Free
            }
        })
        .collect();
    Arc::new(
        World::from_cells(
            "room",
            0.05,
            Pose2D::identity(),
            width,
            height,
            cells,
            Some(Pose2D::new(2.0, 2.0, 0.3)),
        )
        .expect("the room is a world")
        .with_distractors(vec![Distractor {
            start_x_m: 3.0,
            start_y_m: 2.0,
            end_x_m: 3.5,
            end_y_m: 3.4,
        }]),
    )
}

/// Twenty simulated seconds of a scripted run with every driver of the simulator under
/// `file`: forward into the east wall and on pushing, the head panned, tilted and zoomed
/// past its limits, a ring dropped. Returns a digest of everything the robot sensed and
/// of where the rings lie.
async fn digest_of_run(file: &SimFile) -> u64 {
    let world = room();
    let start = world.default_start();
    let mut config = SimConfig::new(5, start);
    file.apply_to_base(&mut config);
    let mount = CameraConfig {
        seed: 5,
        initial_rings: vec![(3.2, 2.4)],
        ..CameraConfig::for_mount(config.profile.camera.as_ref().expect("a camera"))
    };
    let mut camera = file.camera_for(&mount);
    if camera.initial_rings.is_empty() {
        camera.initial_rings = mount.initial_rings;
    }
    let profile = config.profile.clone();
    let (base, truth) = SimBase::new(Arc::clone(&world), config);
    let (head, channels) = SimHead::new(world, camera, truth.clone());
    let (state_sender, state) = watch::channel(RobotState::for_profile(&profile));
    let (motion, motion_commands) = watch::channel(None);
    let (head_sender, head_commands) = watch::channel(None);
    let (drops, requests) = tokio::sync::mpsc::channel(4);
    let clock = RunClock::start();
    let shutdown = CancellationToken::new();
    let tasks = (
        tokio::spawn(base.run(BaseLink {
            state: state_sender.clone(),
            commands: motion_commands,
            clock,
            shutdown: shutdown.clone(),
        })),
        tokio::spawn(head.run(HeadLink {
            state: state_sender.clone(),
            commands: head_commands,
            clock,
            shutdown: shutdown.clone(),
        })),
        tokio::spawn(channels.dispenser.run(DispenserLink {
            state: state_sender,
            requests,
            clock,
            shutdown: shutdown.clone(),
        })),
    );
    let mut hasher = std::collections::hash_map::DefaultHasher::new();
    for step in 0..400u32 {
        let now = clock.now();
        let seconds = f64::from(step) * 0.05;
        let (translate, rotate) = if seconds < 19.0 {
            (0.3, 0.0)
        } else {
            (0.0, 0.8)
        };
        motion.send_replace(Some(MotionCommand {
            translate_m_per_s: translate,
            rotate_rad_per_s: rotate,
            issued_at: now,
        }));
        let head_target = match step {
            20 => Some((1.0, 0.3, 4.0)),
            60 => Some((-1.5, -0.4, 1.0)),
            120 => Some((0.0, -0.45, 2.0)),
            _ => None,
        };
        if let Some((pan_rad, tilt_rad, zoom_ratio)) = head_target {
            head_sender.send_replace(Some(HeadCommand {
                pan_rad,
                tilt_rad,
                zoom_ratio,
                issued_at: now,
            }));
        }
        if step == 30 {
            drops
                .send(RingDrop {
                    estimated_in_map: Pose2D::identity(),
                    requested_at: now,
                })
                .await
                .expect("the dispenser listens");
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
        let state = state.borrow();
        format!(
            "{:?}{:?}{:?}{:?}{:?}{:?}",
            state.sonar, state.ir, state.bumpers, state.odometry, state.battery, state.head
        )
        .hash(&mut hasher);
        if let Some(frame) = &state.camera {
            frame.stamp.hash(&mut hasher);
            frame.image.as_raw().hash(&mut hasher);
        }
    }
    format!("{:?}", *channels.rings.borrow()).hash(&mut hasher);
    shutdown.cancel();
    tasks
        .0
        .await
        .expect("joins")
        .expect("the base ends cleanly");
    tasks
        .1
        .await
        .expect("joins")
        .expect("the head ends cleanly");
    tasks
        .2
        .await
        .expect("joins")
        .expect("the dispenser ends cleanly");
    hasher.finish()
}

/// Each field at an extreme (in range).
const EXTREMES: &[(&str, &str)] = &[
    ("sonar_ring_period_s", "0.25"),
    ("sonar.rays_per_cone", "1"),
    ("sonar.noise_base_m", "0.2"),
    ("sonar.noise_fraction", "0.3"),
    ("sonar.specular_limit_rad", "1.5"),
    ("sonar.false_echo_probability", "0.9"),
    ("sonar.multipath_probability", "1.0"),
    ("sonar.crosstalk_probability", "1.0"),
    ("infrared.rays_per_beam", "1"),
    ("infrared.noise_base_m", "0.1"),
    ("infrared.noise_fraction", "0.5"),
    ("odometry.wheel_diameter_error", "0.05"),
    ("odometry.wheel_diameter_spread", "0.0"),
    ("odometry.wheelbase_error_max", "0.2"),
    ("odometry.alpha", "[0.1, 0.1, 0.1, 0.1]"),
    ("odometry.contact_slip_fraction", "1.0"),
    ("contact.margin_m", "0.3"),
    ("contact.half_arc_rad", "1.5"),
    ("battery.full_voltage_v", "12.0"),
    ("battery.drain_v_per_hour", "1000.0"),
    ("battery.publish_period_s", "0.1"),
    ("camera.width_px", "64"),
    ("camera.height_px", "48"),
    ("camera.frame_period_s", "0.05"),
    ("camera.head_period_s", "0.5"),
    ("camera.initial_pan_rad", "0.5"),
    ("camera.initial_tilt_rad", "-0.1"),
    ("camera.pan_min_rad", "-0.2"),
    ("camera.pan_max_rad", "0.3"),
    ("camera.tilt_min_rad", "-0.2"),
    ("camera.tilt_max_rad", "0.1"),
    ("camera.pan_speed_rad_per_s", "0.1"),
    ("camera.tilt_speed_rad_per_s", "0.1"),
    ("camera.zoom_full_travel_s", "20.0"),
    ("camera.max_view_m", "0.5"),
    ("camera.ring_outer_radius_m", "0.3"),
    ("camera.ring_inner_radius_m", "0.01"),
    ("camera.distractor_width_m", "0.3"),
    ("camera.pixel_noise", "60"),
    ("camera.brightness_spread", "0.9"),
    ("camera.speckles_per_frame", "20.0"),
    ("camera.initial_rings", "[[2.6, 2.3], [4.0, 3.0]]"),
    ("camera.errors.readback_step_rad", "0.05"),
    ("camera.errors.pan_bias_max_rad", "0.4"),
    ("camera.errors.tilt_bias_max_rad", "0.4"),
    ("camera.errors.angle_noise_rad", "0.1"),
    ("camera.errors.lens_height_error_max_m", "0.2"),
    ("camera.errors.floor_pitch_max_rad", "0.15"),
    ("camera.errors.floor_wavelength_m", "0.5"),
    ("dispenser.scatter_sigma_m", "0.5"),
];

/// A file setting one dotted field.
fn file_setting(path: &str, value: &str) -> String {
    match path.rsplit_once('.') {
        Some((section, key)) => format!("[{section}]\n{key} = {value}\n"),
        None => format!("{path} = {value}\n"),
    }
}

#[test]
fn the_extremes_cover_every_field() {
    let mut fields = BTreeSet::new();
    leaves(&as_toml(&SimFile::default()), "", &mut fields);
    let tested: BTreeSet<String> = EXTREMES
        .iter()
        .map(|(path, _)| (*path).to_owned())
        .collect();
    assert_eq!(
        fields, tested,
        "a field without an extreme, or an extreme of no field"
    );
}

#[tokio::test(start_paused = true)]
async fn every_field_set_to_an_extreme_changes_what_the_robot_senses() {
    let baseline = digest_of_run(&SimFile::default()).await;
    assert_eq!(
        baseline,
        digest_of_run(&SimFile::default()).await,
        "the run is repeatable"
    );
    let mut ignored = Vec::new();
    for (path, value) in EXTREMES {
        let text = file_setting(path, value);
        let file = SimFile::from_toml_str(&text, path).unwrap_or_else(|error| panic!("{error}"));
        assert_ne!(file, SimFile::default(), "{path} was not read");
        if digest_of_run(&file).await == baseline {
            ignored.push(*path);
        }
    }
    assert!(ignored.is_empty(), "no effect on the run: {ignored:?}");
}
