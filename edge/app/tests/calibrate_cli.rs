//! `specfuse-edge calibrate` end to end on raw mosaics: a small hil-sim checkerboard set
//! (6 views, written as `hil-sim render --scene checkerboard` writes it) is calibrated by
//! the binary from the raw frames (white reference, PPID, grey from the cube inside the
//! calibrator), with per-band calibration of both cameras; report.json is compared with
//! the simulator's true calibration.toml.
//!
//! The simulated lens has no chromatic aberration by default, so the first test's per-band
//! check is one of consistency: every band's focal length within 0.5 % of the broadband
//! one (and of the truth). The second renders a lens whose focal length changes with
//! wavelength (`BoardSpec::chromatic_focal_per_nm`, a hook in the renderer) and checks
//! that per-band calibration measures that change.

mod common;
use common::edge;

use std::path::{Path, PathBuf};

use hil_sim::checkerboard::{focal_scales, BoardSpec, CHROMATIC_REFERENCE_NM};
use hil_sim::render::Simulator;
use hil_sim::scene::Scene;
use serde_json::Value;
use specfuse_core::calib::RigCalibration;
use specfuse_core::rectify::BandRegistration;

const FRAMES: u64 = 6;

/// Renders the set; `chromatic`: the lens's focal change per nm (see `BoardSpec`).
fn render(dir: &Path, chromatic: f64) -> Simulator {
    let data = hil_sim::data::locate(None).expect("shared/data");
    let mut scene = Scene::resolve("checkerboard").unwrap();
    scene.board = Some(BoardSpec {
        chromatic_focal_per_nm: chromatic,
        ..BoardSpec::default()
    });
    let sim = Simulator::new(&scene, &data).unwrap();
    hil_sim::output::write_run_files(&sim, dir).unwrap();
    for k in 0..FRAMES {
        hil_sim::output::write_frame(&sim, dir, k).unwrap();
    }
    sim
}

fn scratch(name: &str) -> specfuse_e2e::WorkDir {
    specfuse_e2e::WorkDir::new(std::env::temp_dir().join(format!("specfuse-{name}-{}", std::process::id())))
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

#[test]
fn calibrate_cli_on_raw_mosaics_with_per_band_matches_the_truth() {
    let t0 = std::time::Instant::now();
    let dir = scratch("calibrate-cli");
    render(&dir, 0.0);
    let t_render = t0.elapsed().as_secs_f64();
    let s = |p: PathBuf| p.to_string_lossy().into_owned();
    let (out, report) = (s(dir.join("est.toml")), s(dir.join("report.json")));
    let common = [
        "calibrate",
        "--board",
        "9x6",
        "--square-mm",
        "3",
        "--no-tangential",
        "--no-k3",
    ];
    let mut args: Vec<String> = common.iter().map(|a| a.to_string()).collect();
    let run = s(dir.to_path_buf());
    args.extend(
        [
            "--run",
            &run,
            "--per-band",
            "both",
            "--per-band-distortion",
            "--out",
            &out,
            "--report",
            &report,
        ]
        .map(String::from),
    );
    let stdout = edge(&args.iter().map(String::as_str).collect::<Vec<_>>());
    println!("{stdout}");
    assert!(stdout.contains("per-band (left") && stdout.contains("per-band (right"));

    let truth = RigCalibration::from_toml(&std::fs::read_to_string(dir.join("calibration.toml")).unwrap()).unwrap();
    let est = RigCalibration::from_toml(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let r: Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    let rel = |a: f64, b: f64| (a / b - 1.0) * 100.0;
    for (side, tr, e) in [("left", &truth.vis, &est.vis), ("right", &truth.nir, &est.nir)] {
        let j = &r[side];
        assert_eq!(j["views_used"], FRAMES, "{side}");
        // Every view's corners in report.json, in board order, against the simulator's true
        // corners of that frame (corners_true.csv, same pixel-centre convention).
        let col = if side == "left" { 1 } else { 3 };
        let (mut se, mut worst, mut n) = (0.0f64, 0.0f64, 0);
        for (k, v) in j["views"].as_array().unwrap().iter().enumerate() {
            assert_eq!(
                v["image"],
                format!("frame_{k:06}/{}_raw.pgm", if side == "left" { "vis" } else { "nir" })
            );
            let c = v["corners_px"].as_array().unwrap();
            let truth = std::fs::read_to_string(dir.join(format!("frame_{k:06}/corners_true.csv"))).unwrap();
            let truth: Vec<Vec<f64>> = truth
                .lines()
                .skip(1)
                .map(|l| l.split(',').map(|x| x.parse().unwrap()).collect())
                .collect();
            assert_eq!(c.len(), truth.len(), "{side} {}", v["image"]);
            for (p, t) in c.iter().zip(&truth) {
                let e = (f(&p[0]) - t[col]).hypot(f(&p[1]) - t[col + 1]);
                (se, worst, n) = (se + e * e, worst.max(e), n + 1);
            }
        }
        let rms = (se / n as f64).sqrt();
        println!("{side}: report corners vs truth: rms {rms:.3} px, worst {worst:.3} px");
        assert!(rms < 0.15 && worst < 0.5, "{side}: corners rms {rms} worst {worst}");
        assert!(f(&j["rms_px"]) < 0.2, "{side} rms {}", j["rms_px"]);
        for (k, t) in [("fx", tr.fx), ("fy", tr.fy)] {
            assert!(rel(f(&j[k]), t).abs() < 0.3, "{side} {k} {} vs true {t}", j[k]);
        }
        assert!(rel(e.fx, tr.fx).abs() < 0.3 && (e.cx - tr.cx).abs() < 10.0 && (e.cy - tr.cy).abs() < 10.0);
    }
    let true_baseline = nalgebra::Vector3::from(truth.stereo.translation_nir_from_vis_m).norm() * 1e3;
    assert!(rel(f(&r["stereo"]["baseline_mm"]), true_baseline).abs() < 0.5);

    // Per band: 16 VIS and 25 NIR bands, every one calibrated from every view, and (no
    // chromatic aberration in the simulator) all within 0.5 % of the broadband focal length.
    let bands = r["per_band"].as_array().unwrap();
    for (side, n, tr) in [("left", 16, &truth.vis), ("right", 25, &truth.nir)] {
        let bb = f(&r[side]["single_camera"]["fx"]);
        let mine: Vec<&Value> = bands.iter().filter(|b| b["side"] == side).collect();
        assert_eq!(mine.len(), n, "{side}");
        let mut worst: f64 = 0.0;
        for b in mine {
            assert_eq!(b["views_used"], FRAMES, "{side} band {}: {b}", b["band"]);
            let (fx, fy) = (f(&b["fx"]), f(&b["fy"]));
            assert!(f(&b["wavelength_nm"]) > 400.0 && f(&b["wavelength_nm"]) < 1000.0);
            assert!(f(&b["rms_px"]) < 3.0, "{side} band {}: {b}", b["band"]);
            for v in [fx, fy] {
                worst = worst.max(rel(v, bb).abs());
                assert!(
                    rel(v, bb).abs() < 0.5,
                    "{side} band {}: f {v} vs broadband {bb}",
                    b["band"]
                );
                assert!(
                    rel(v, tr.fx).abs() < 0.5,
                    "{side} band {}: f {v} vs true {}",
                    b["band"],
                    tr.fx
                );
            }
            assert!((f(&b["f_mm"]) / (0.5 * (fx + fy)) - f(&b["fx_mm"]) / fx).abs() < 1e-9);
        }
        println!("{side}: worst per-band focal length vs broadband {worst:.3} %");
    }
    // --per-band-distortion: every band's own distortion in calib.toml, tangential terms
    // held at the camera's. The simulated lens does not change with wavelength, so every
    // band's registration (focal scale and distortion together) should be the identity:
    // how far it moves the image corners is its estimation noise, here beside the focal
    // scales' alone.
    for (name, scales, dists, cam) in [
        ("vis", &est.vis_band_focal_scales, &est.vis_band_dist, &est.vis),
        ("nir", &est.nir_band_focal_scales, &est.nir_band_dist, &est.nir),
    ] {
        assert_eq!(dists.len(), if name == "vis" { 16 } else { 25 }, "{name}");
        for d in dists.iter() {
            assert_eq!(
                (d[2], d[3]),
                (cam.dist[2], cam.dist[3]),
                "{name}: tangential terms are the camera's"
            );
        }
        let corners = [(0.0, 0.0), (cam.width as f64 - 1.0, cam.height as f64 - 1.0)];
        let worst = |reg: &BandRegistration| {
            let mut w: f64 = 0.0;
            for b in 0..scales.len() {
                for &(x, y) in &corners {
                    let (bx, by) = reg.band_point(b, x, y);
                    w = w.max((bx - x).hypot(by - y));
                }
            }
            w
        };
        let with = worst(&BandRegistration::new(cam, scales, dists));
        let without = worst(&BandRegistration::new(cam, scales, &[]));
        println!(
            "{name}: band registration moves the image corners by at most {with:.3} px with per-band distortion, \
             {without:.3} px with focal scales alone (truth: 0)"
        );
        // Measured: VIS 3.5 / 1.2 px, NIR 5.5 / 0.9 px, i.e. on this 9.5 deg lens the per-band k1, k2 of six
        // views add noise rather than remove error (why the option is off by default).
        assert!(without < 1.5, "{name}: {without}");
        assert!(with < 8.0, "{name}: {with}");
    }

    // The same frames named file by file with explicit sensors and references give the
    // same broadband calibration.
    let mut args: Vec<String> = common.iter().map(|a| a.to_string()).collect();
    let (out2, glob_l, glob_r) = (
        s(dir.join("est2.toml")),
        s(dir.join("frame_*/vis_raw.pgm")),
        s(dir.join("frame_*/nir_raw.pgm")),
    );
    for (flag, v) in [
        ("--left", glob_l),
        ("--right", glob_r),
        ("--left-sensor", s(dir.join("vis_sensor.xml"))),
        ("--right-sensor", s(dir.join("nir_sensor.xml"))),
        ("--left-dark", s(dir.join("vis_dark.pgm"))),
        ("--left-white", s(dir.join("vis_white.pgm"))),
        ("--right-dark", s(dir.join("nir_dark.pgm"))),
        ("--right-white", s(dir.join("nir_white.pgm"))),
        ("--out", out2.clone()),
    ] {
        args.extend([flag.to_string(), v]);
    }
    edge(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let est2 = RigCalibration::from_toml(&std::fs::read_to_string(&out2).unwrap()).unwrap();
    assert_eq!((est2.vis.fx, est2.nir.fx), (est.vis.fx, est.nir.fx));
    println!("render {t_render:.1} s, total {:.1} s", t0.elapsed().as_secs_f64());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn per_band_calibration_measures_a_simulated_chromatic_focal_shift() {
    // 5e-5 per nm: VIS bands (460-595 nm) -0.45 % to +0.23 %, NIR (678-963 nm) +0.64 % to
    // +2.1 %. The principal point is held at the image centre (as the paper does; the true
    // one is 3-5 px off): a free one drifts on the broadband grey image, a mean over the
    // bands' different scales (NIR cy 180 px off at this aberration), and the per-band
    // fits, which hold the broadband principal point, inherit that.
    let k = 5e-5;
    let dir = scratch("calibrate-cli-chromatic");
    let sim = render(&dir, k);
    let s = |p: PathBuf| p.to_string_lossy().into_owned();
    let (run, out, report) = (
        s(dir.to_path_buf()),
        s(dir.join("est.toml")),
        s(dir.join("report.json")),
    );
    let stdout = edge(&[
        "calibrate",
        "--run",
        &run,
        "--board",
        "9x6",
        "--square-mm",
        "3",
        "--no-tangential",
        "--no-k3",
        "--fix-principal-point",
        "--per-band",
        "both",
        "--out",
        &out,
        "--report",
        &report,
    ]);
    println!("{stdout}");
    let r: Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    for (side, sensor) in [("left", &sim.vis.cal), ("right", &sim.nir.cal)] {
        let scales = focal_scales(&sim.model.scene, sensor);
        let bands: Vec<&Value> = r["per_band"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|b| b["side"] == side)
            .collect();
        assert_eq!(bands.len(), scales.len());
        // Measured f per band against the true scale: one common factor (the broadband
        // poses fix the overall scale only up to the mean), then every band within 0.2 %.
        let meas: Vec<f64> = bands.iter().map(|b| 0.5 * (f(&b["fx"]) + f(&b["fy"]))).collect();
        let c = meas.iter().zip(&scales).map(|(m, s)| m / s).sum::<f64>() / meas.len() as f64;
        let worst = meas
            .iter()
            .zip(&scales)
            .map(|(m, s)| (m / (c * s) - 1.0).abs() * 100.0)
            .fold(0.0, f64::max);
        // Slope of f against wavelength, relative to f at the reference wavelength.
        let nm: Vec<f64> = bands.iter().map(|b| f(&b["wavelength_nm"])).collect();
        let n = nm.len() as f64;
        let (mx, my) = (nm.iter().sum::<f64>() / n, meas.iter().sum::<f64>() / n);
        let sxy: f64 = nm.iter().zip(&meas).map(|(x, y)| (x - mx) * (y - my)).sum();
        let sxx: f64 = nm.iter().map(|x| (x - mx).powi(2)).sum();
        let slope = sxy / sxx;
        let f_ref = my + slope * (CHROMATIC_REFERENCE_NM - mx);
        let rel_slope = slope / f_ref;
        println!(
            "{side}: per-band f vs true chromatic scale: worst {worst:.3} %; slope {:.3e}/nm (true {k:.3e}/nm)",
            rel_slope
        );
        assert!(worst < 0.2, "{side}: worst {worst} %");
        assert!((rel_slope / k - 1.0).abs() < 0.1, "{side}: slope {rel_slope} vs {k}");
    }
    // calib.toml carries each band's focal length over its camera's, for the pipeline's per-band
    // registration: proportional to the true scales, the broadband fit near their mean.
    let est = specfuse_core::calib::RigCalibration::from_toml(&std::fs::read_to_string(&out).unwrap()).unwrap();
    for (name, got, sensor) in [
        ("vis", &est.vis_band_focal_scales, &sim.vis.cal),
        ("nir", &est.nir_band_focal_scales, &sim.nir.cal),
    ] {
        let truth = focal_scales(&sim.model.scene, sensor);
        assert_eq!(got.len(), truth.len(), "{name}");
        let c = got.iter().zip(&truth).map(|(g, t)| g / t).sum::<f64>() / got.len() as f64;
        let worst = got
            .iter()
            .zip(&truth)
            .map(|(g, t)| (g / (c * t) - 1.0).abs())
            .fold(0.0, f64::max);
        println!(
            "{name}: calib.toml band focal scales within {:.3} % of the truth (common factor {c:.5})",
            worst * 100.0
        );
        let mean = truth.iter().sum::<f64>() / truth.len() as f64;
        assert!(
            worst < 0.002 && (c * mean - 1.0).abs() < 0.003,
            "{name}: {got:?} vs {truth:?}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
