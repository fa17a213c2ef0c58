//! `mage experiment kalman` and `maps` end to end: a tiny experiment leaves its tables and figures,
//! and bad flags end with exit code 2.

use std::path::Path;
use std::process::{Command, Output};

fn mage(arguments: &[&str], working_dir: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_mage"))
        .args(arguments)
        .current_dir(working_dir)
        .output()
        .expect("the mage binary runs")
}

const SETTINGS: [&str; 10] = [
    "off",
    "const:0.3;0.1",
    "const:0.3;0.3",
    "const:0.5;0.3",
    "const:0.5;0.5",
    "distance:0.3..0.7",
    "distance:0.4..0.1",
    "peraxis",
    "growing",
    "ekf",
];

fn assert_png(path: &Path) {
    let bytes = std::fs::read(path).unwrap_or_else(|error| panic!("{}: {error}", path.display()));
    assert!(
        bytes.starts_with(b"\x89PNG\r\n\x1a\n"),
        "{} is a PNG",
        path.display()
    );
    let picture = image::load_from_memory(&bytes).expect("the PNG decodes");
    assert!(picture.width() > 100 && picture.height() > 100);
    // Not a blank canvas: the figure has drawn something in more than one shade.
    let luma = picture.to_luma8();
    let first = luma.get_pixel(0, 0).0[0];
    let differing = luma.pixels().filter(|pixel| pixel.0[0] != first).count();
    assert!(
        differing > 1000,
        "{} has {differing} drawn pixels",
        path.display()
    );
}

#[test]
fn a_tiny_experiment_writes_one_row_per_setting_and_the_figures() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("kalman");
    let output = mage(
        &[
            "experiment",
            "kalman",
            "--out",
            out.to_str().unwrap(),
            "--seeds",
            "1",
            "--minutes",
            "2",
            "--worlds",
            "hicks",
        ],
        dir.path(),
    );
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "stderr: {stderr}");

    let csv = std::fs::read_to_string(out.join("table.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let column = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let rows: Vec<Vec<&str>> = lines.map(|line| line.split(',').collect()).collect();
    let localize: Vec<&str> = rows.iter().map(|row| row[column("localize")]).collect();
    assert_eq!(
        localize, SETTINGS,
        "one row per setting, in the paper's order"
    );
    for row in &rows {
        assert_eq!(row[column("world")], "hicks");
        assert_eq!(row[column("runs")], "1");
        let rms: f64 = row[column("pose_rms_m")].parse().unwrap();
        let max: f64 = row[column("pose_max_m")].parse().unwrap();
        assert!(rms > 0.0 && rms <= max, "{row:?}");
        let recall: f64 = row[column("wall_recall")].parse().unwrap();
        assert!(recall > 0.0 && recall <= 1.0, "{row:?}");
    }
    let corrections = |setting: &str| -> f64 {
        rows[SETTINGS.iter().position(|s| *s == setting).unwrap()][column("corrections")]
            .parse()
            .unwrap()
    };
    assert_eq!(corrections("off"), 0.0, "K = 0 never corrects");
    assert!(
        corrections("const:0.3;0.1") > 0.0,
        "the rings are seen and used"
    );

    let runs = std::fs::read_to_string(out.join("runs.csv")).unwrap();
    assert_eq!(
        runs.lines().count(),
        1 + SETTINGS.len(),
        "a header and one line per run"
    );

    let markdown = std::fs::read_to_string(out.join("table.md")).unwrap();
    for setting in ["`off`", "`const:0.3,0.1`", "`distance:0.4..0.1`", "`ekf`"] {
        assert!(markdown.contains(setting), "table.md names {setting}");
    }
    assert!(markdown.contains("Fig. 24"));

    for figure in [
        "fig11-odometry-error.png",
        "fig27-correction-vs-time.png",
        "fig28-heading-correction.png",
        "fig29-correction-per-sighting.png",
        "pose-error.png",
        "maps.png",
        "maps/fig20-off.png",
        "maps/fig21-const-0.3-0.1.png",
        "maps/fig24-const-0.5-0.5.png",
        "maps/fig26-distance-0.4-0.1.png",
        "maps/ours-ekf.png",
    ] {
        assert_png(&out.join(figure));
    }
    let maps = std::fs::read_dir(out.join("maps")).unwrap().count();
    assert_eq!(maps, SETTINGS.len(), "one map per setting");
}

#[test]
fn the_sweep_with_every_error_source_writes_its_findings_into_a_readme() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("sweep");
    let readme = dir.path().join("README.md");
    let outside = "# A readme\n\nbefore\n";
    std::fs::write(
        &readme,
        format!(
            "{outside}<!-- kalman-findings:begin -->\nold\n<!-- kalman-findings:end -->\nafter\n"
        ),
    )
    .unwrap();
    let output = mage(
        &[
            "experiment",
            "kalman",
            "--sweep",
            "--sources",
            "ablate",
            "--out",
            out.to_str().unwrap(),
            "--seeds",
            "2",
            "--minutes",
            "1",
            "--worlds",
            "hicks",
            "--jobs",
            "2",
            "--readme",
            readme.to_str().unwrap(),
        ],
        dir.path(),
    );
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "stderr: {stderr}");
    let csv = std::fs::read_to_string(out.join("table.csv")).unwrap();
    let rows_of = |condition: &str| {
        csv.lines()
            .filter(|line| line.starts_with(&format!("{condition},")))
            .count()
    };
    // The paper's ten, `jump`, and the 21 sweep cells the paper's four do not cover.
    assert_eq!(rows_of("sources on"), 32);
    assert_eq!(rows_of("sources off"), 32);
    // Odometry alone, Kxy 0.3 with five Kθ (0.1 and 0.3 among the paper's), and 0.5/0.5.
    for source in [
        "only camera ahead",
        "only read-back",
        "only lens height",
        "only floor pitch",
        "only slip",
        "only ring scatter",
    ] {
        assert_eq!(rows_of(source), 7, "{source}");
    }
    let findings = std::fs::read_to_string(out.join("findings.md")).unwrap();
    for claim in [
        "beats odometry alone",
        "K between 0.1 and 0.3 is best",
        "over-corrects",
        "0.5/0.5 is lost",
        "falling gain",
        "corrections shrink",
        "only floor pitch",
        "Kxy \\ Kθ",
    ] {
        assert!(
            findings.contains(claim),
            "findings.md has `{claim}`:\n{findings}"
        );
    }
    let written = std::fs::read_to_string(&readme).unwrap();
    assert!(written.starts_with(outside), "{written}");
    assert!(
        written.ends_with("<!-- kalman-findings:end -->\nafter\n"),
        "{written}"
    );
    assert!(!written.contains("\nold\n"), "the old block is replaced");
    assert!(
        written.contains(findings.trim_end()),
        "the block is findings.md"
    );
}

#[test]
fn an_experiment_gives_the_same_runs_at_any_number_of_jobs() {
    let dir = tempfile::tempdir().unwrap();
    let runs = |jobs: &str| {
        let out = dir.path().join(format!("jobs-{jobs}"));
        let output = mage(
            &[
                "experiment",
                "kalman",
                "--sources",
                "both",
                "--out",
                out.to_str().unwrap(),
                "--seeds",
                "1",
                "--minutes",
                "1",
                "--worlds",
                "hicks",
                "--jobs",
                jobs,
            ],
            dir.path(),
        );
        assert!(
            output.status.success(),
            "{}",
            String::from_utf8_lossy(&output.stderr)
        );
        std::fs::read_to_string(out.join("runs.csv")).unwrap()
    };
    let (one, two) = (runs("1"), runs("2"));
    assert_eq!(one.lines().count(), 1 + 2 * SETTINGS.len());
    assert_eq!(one, two);
}

#[test]
fn a_readme_without_the_markers_is_refused_before_the_runs() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("README.md"), "# no markers here\n").unwrap();
    let output = mage(
        &[
            "experiment",
            "kalman",
            "--readme",
            "README.md",
            "--out",
            "never",
        ],
        dir.path(),
    );
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("kalman-findings:begin"), "{stderr}");
    assert!(!dir.path().join("never").exists());
}

#[test]
fn bad_flags_exit_2_naming_the_flag() {
    let dir = tempfile::tempdir().unwrap();
    for (arguments, must_name) in [
        (vec!["experiment", "kalman", "--seeds", "0"], "--seeds"),
        (vec!["experiment", "kalman", "--minutes", "-3"], "--minutes"),
        (
            vec!["experiment", "kalman", "--worlds", "hicks,,lab"],
            "--worlds",
        ),
        (vec!["experiment", "kalman", "--bogus"], "--bogus"),
        (vec!["experiment", "pendulum"], "pendulum"),
        (
            vec![
                "experiment",
                "kalman",
                "--worlds",
                "atlantis",
                "--minutes",
                "0.1",
            ],
            "atlantis",
        ),
    ] {
        let output = mage(&arguments, dir.path());
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert_eq!(output.status.code(), Some(2), "{arguments:?}: {stderr}");
        assert!(
            stderr.contains(must_name),
            "{arguments:?} names {must_name}: {stderr}"
        );
        assert!(!stderr.contains("panicked"), "{stderr}");
    }
}

#[test]
fn a_tiny_maps_experiment_writes_its_table_and_a_world_not_there_is_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("maps");
    let output = mage(
        &[
            "experiment",
            "maps",
            "--out",
            out.to_str().unwrap(),
            "--seeds",
            "1",
            "--minutes",
            "1",
            "--worlds",
            "hicks",
        ],
        dir.path(),
    );
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let table = std::fs::read_to_string(out.join("maps.md")).expect("the table is written");
    assert!(table.contains("| hicks | wander | 1 |"), "{table}");
    assert!(table.contains("| hicks | frontier | 1 |"), "{table}");
    let runs = std::fs::read_to_string(out.join("runs.csv")).expect("the runs are written");
    assert_eq!(runs.lines().count(), 3, "{runs}");
    let output = mage(&["experiment", "maps", "--worlds", "atlantis"], dir.path());
    assert_eq!(output.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&output.stderr).contains("atlantis"));
}
