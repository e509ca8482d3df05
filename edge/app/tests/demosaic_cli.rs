//! `specfuse-edge demosaic --dark D.pgm --white W.pgm` with metadata sidecars: the white
//! reference is scaled to the frame's exposure (as `process` scales it), stale references
//! are reported on stderr, a missing sidecar is reported once and taken as equal exposure,
//! a malformed one is an error naming the file and the field.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use specfuse_core::reference::FrameMeta;
use specfuse_proto::files::{read_envi, write_pgm};

/// Frame size: a multiple of the VIS sensor's 4x4 mosaic, taken as the active area.
const W: usize = 24;
const H: usize = 16;

fn scratch(name: &str) -> specfuse_e2e::WorkDir {
    specfuse_e2e::WorkDir::new(std::env::temp_dir().join(format!("specfuse-{name}-{}", std::process::id())))
}

fn sensor() -> PathBuf {
    hil_sim::data::locate(None)
        .expect("shared/data")
        .join(hil_sim::units::VIS_SENSOR_FILE)
}

fn meta(exposure_us: f64, temperature_c: f64) -> FrameMeta {
    FrameMeta {
        sensor_id: "CMV2K-SSM4x4-460_600-15.7.20.6".into(),
        exposure_us,
        gain_db: 0.0,
        sensor_temperature_c: temperature_c,
        frames_averaged: 1,
        timestamp: "2026-01-01T00:00:00Z".into(),
    }
}

/// Left half `a`, right half `b`.
fn halves(a: u16, b: u16) -> Vec<u16> {
    (0..W * H).map(|i| if i % W < W / 2 { a } else { b }).collect()
}

/// Writes `raw.pgm`, `dark.pgm`, `white.pgm` (10-bit), with sidecars where given.
/// Dark 40 DN (left) / 60 DN (right), white 800 DN above dark, raw 410 DN above dark;
/// one saturated raw pixel (1023) at (1, 1) and one at the ADC floor (0) at (22, 14).
fn write_set(dir: &Path, frame: Option<&FrameMeta>, dark: Option<&FrameMeta>, white: Option<&FrameMeta>) {
    let mut raw = halves(450, 470);
    raw[W + 1] = 1023;
    raw[14 * W + 22] = 0;
    for (name, data, m) in [
        ("raw", raw, frame),
        ("dark", halves(40, 60), dark),
        ("white", halves(840, 860), white),
    ] {
        let p = dir.join(format!("{name}.pgm"));
        write_pgm(&p, W, H, 1023, &data).unwrap();
        let side = dir.join(format!("{name}.toml"));
        let _ = std::fs::remove_file(&side);
        if let Some(m) = m {
            std::fs::write(&side, m.to_toml()).unwrap();
        }
    }
}

fn demosaic(dir: &Path) -> Output {
    let s = |n: &str| dir.join(n).to_string_lossy().into_owned();
    Command::new(env!("CARGO_BIN_EXE_specfuse-edge"))
        .args(["demosaic", "--sensor"])
        .arg(sensor())
        .args([
            "--method",
            "bilinear",
            "--input",
            &s("raw.pgm"),
            "--dark",
            &s("dark.pgm"),
        ])
        .args(["--white", &s("white.pgm"), "--out", &s("cube.hdr")])
        .output()
        .unwrap()
}

/// Runs the command (it must succeed); returns stderr and the cube's samples.
fn run_ok(dir: &Path) -> (String, String, Vec<f32>) {
    let out = demosaic(dir);
    let (so, se) = (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    );
    assert!(out.status.success(), "demosaic failed:\n{so}\n{se}");
    let (h, data) = read_envi(&dir.join("cube.hdr")).unwrap();
    assert_eq!((h.samples, h.lines, h.bands), (W, H, 16));
    (so, se, data)
}

/// Every finite sample equals `want`; the two flagged pixels' NaN is in the cube, and most
/// samples are finite.
fn assert_uniform(data: &[f32], want: f32) {
    let finite: Vec<f32> = data.iter().copied().filter(|v| v.is_finite()).collect();
    assert!(
        finite.len() > data.len() / 2,
        "{} of {} finite",
        finite.len(),
        data.len()
    );
    assert!(
        finite.len() < data.len(),
        "the saturated and underflowing pixels must be NaN"
    );
    for v in finite {
        assert!((v - want).abs() < 1e-5, "sample {v}, want {want}");
    }
}

#[test]
fn references_at_another_exposure_are_scaled_and_reported_stale() {
    let dir = scratch("demosaic-cli-scaled");
    // Frame at 2000 us and 41 C; both references at 1000 us and 35 C.
    write_set(
        &dir,
        Some(&meta(2000.0, 41.0)),
        Some(&meta(1000.0, 35.0)),
        Some(&meta(1000.0, 35.0)),
    );
    let (so, se, data) = run_ok(&dir);
    // Computed from the raw numbers: (raw - dark) / ((white - dark) x 2000 / 1000)
    // = (450 - 40) / ((840 - 40) x 2) = (470 - 60) / ((860 - 60) x 2) = 410 / 1600.
    let want = 410.0 / 1600.0;
    assert_uniform(&data, want);
    assert!(so.contains("2 saturated/underflowing/unreferenced pixels NaN"), "{so}");
    for name in ["dark", "white"] {
        let line = se
            .lines()
            .find(|l| l.contains(&format!("stale {name} reference")))
            .unwrap_or_else(|| panic!("no stale {name} warning in:\n{se}"));
        assert!(
            line.contains("exposure 2000 us vs 1000 us") && line.contains("+6.0 C"),
            "{line}"
        );
    }
    assert!(!se.contains("no metadata sidecar"), "{se}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn matching_references_give_no_warning_and_missing_sidecars_are_reported_once() {
    let dir = scratch("demosaic-cli-missing");
    let unscaled = 410.0 / 800.0;
    // All at the same settings: no warning, no scaling.
    let m = meta(10000.0, 35.0);
    write_set(&dir, Some(&m), Some(&m), Some(&m));
    let (_, se, data) = run_ok(&dir);
    assert_uniform(&data, unscaled);
    assert!(se.trim().is_empty(), "{se}");
    // The frame's sidecar missing: one note naming it, then as equal exposure.
    write_set(&dir, None, Some(&meta(1000.0, 35.0)), Some(&meta(1000.0, 35.0)));
    let (_, se, data) = run_ok(&dir);
    assert_uniform(&data, unscaled);
    assert_eq!(se.matches("no metadata sidecar").count(), 1, "{se}");
    assert!(se.contains(&dir.join("raw.toml").display().to_string()), "{se}");
    assert!(
        !se.contains("reference (taken"),
        "no stale-reference warning without the frame's sidecar: {se}"
    );
    // No sidecars at all: still one note, naming all three.
    write_set(&dir, None, None, None);
    let (_, se, data) = run_ok(&dir);
    assert_uniform(&data, unscaled);
    assert_eq!(se.lines().count(), 1, "{se}");
    for n in ["raw.toml", "dark.toml", "white.toml"] {
        assert!(se.contains(n), "{se}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_malformed_sidecar_is_an_error_naming_the_file_and_the_field() {
    let dir = scratch("demosaic-cli-malformed");
    let m = meta(10000.0, 35.0);
    for (bad, field) in [
        ("exposure_us = \"fast\"", "exposure_us"),
        ("exposure_us = 0.0", "exposure_us"),
        ("", "missing field `exposure_us`"),
    ] {
        write_set(&dir, Some(&m), Some(&m), Some(&m));
        let text = m
            .to_toml()
            .lines()
            .map(|l| if l.starts_with("exposure_us") { bad } else { l })
            .collect::<Vec<_>>()
            .join("\n");
        std::fs::write(dir.join("white.toml"), text).unwrap();
        let out = demosaic(&dir);
        let se = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{bad}: must fail");
        assert!(
            se.contains(&dir.join("white.toml").display().to_string()) && se.contains(field),
            "{bad}: {se}"
        );
        assert!(!dir.join("cube.hdr").exists(), "{bad}: no cube on error");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
