//! Per-band registration against chromatic magnification: hil-sim renders the tissue scene
//! through lenses whose focal length changes with wavelength (`chromatic_focal_per_nm`), so each
//! band of a mosaic is magnified differently about the principal point; the true calibration
//! carries each band's focal scale. `specfuse-edge process` with that calibration registers the
//! bands before fusing; with the same rig calibration minus the per-band scales it cannot. Both
//! are scored against the ground truth (which is independent of the lens).

use std::path::Path;
use std::process::Command;

use specfuse_e2e::{bin, run_ok as ok, score_frame, WorkDir, TOLERANCES};

fn work(name: &str) -> WorkDir {
    WorkDir::new(Path::new(env!("CARGO_TARGET_TMPDIR")).join(name))
}

#[test]
fn per_band_focal_scales_register_a_chromatic_lens() {
    let w = work("per_band");
    let plain = w.join("plain");
    ok(
        Command::new(bin("hil-sim"))
            .args(["render", "--scene", "tissue", "--frames", "0", "--out"])
            .arg(&plain),
        "hil-sim render tissue",
    );
    // The same scene through a chromatic lens (5e-5 per nm: NIR bands up to 2 % longer focal
    // length than at 550 nm, ~20 px at the image corners).
    let scene = w.join("chromatic.toml");
    let text = std::fs::read_to_string(plain.join("scene.toml")).unwrap();
    std::fs::write(&scene, format!("chromatic_focal_per_nm = 5e-5\n{text}")).unwrap();
    let truth = w.join("truth");
    ok(
        Command::new(bin("hil-sim"))
            .arg("render")
            .arg("--scene")
            .arg(&scene)
            .args(["--frames", "1", "--out"])
            .arg(&truth),
        "hil-sim render chromatic tissue",
    );
    let cal = std::fs::read_to_string(truth.join("calibration.toml")).unwrap();
    assert!(cal.contains("nir_band_focal_scales"), "{cal}");

    let registered = w.join("registered");
    ok(
        Command::new(bin("specfuse-edge"))
            .arg("process")
            .arg("--input")
            .arg(&truth)
            .arg("--out")
            .arg(&registered),
        "process with per-band scales",
    );
    // The rig without per-band scales: the plain scene's true calibration (same cameras).
    let unregistered = w.join("unregistered");
    ok(
        Command::new(bin("specfuse-edge"))
            .arg("process")
            .arg("--input")
            .arg(&truth)
            .arg("--calibration")
            .arg(plain.join("calibration.toml"))
            .arg("--out")
            .arg(&unregistered),
        "process without per-band scales",
    );
    let with = score_frame(&truth, &registered, 0).unwrap();
    let without = score_frame(&truth, &unregistered, 0).unwrap();
    println!("chromatic tissue, per-band registration: {with}");
    println!("chromatic tissue, no registration:       {without}");
    assert!(
        with.misses(&TOLERANCES).is_empty(),
        "{with}: {:?}",
        with.misses(&TOLERANCES)
    );
    assert!(
        with.rmse < 0.8 * without.rmse && with.sam_deg < without.sam_deg,
        "registration should help: {with} vs {without}"
    );
}
