//! A simulated calibration set: the checkerboard scene rendered through both cameras
//! (raw mosaics with sensor noise, grey images as the edge makes them), calibrated with
//! `specfuse_core::calibrate`, and compared with the simulator's true calibration.
//! `SPECFUSE_CALIB_VIEWS=25` runs the full set (default 12 views, about 20 s on 2 cores).

use std::time::Instant;

use hil_sim::checkerboard::{board_of, render_grey, true_corners};
use hil_sim::render::Simulator;
use hil_sim::scene::Scene;
use nalgebra::Vector2;
use specfuse_core::calibrate::detect::{detect, DetectOptions};
use specfuse_core::calibrate::mono::MonoOptions;
use specfuse_core::calibrate::stereo::{self, convergence_angle, CameraViews, StereoOptions};
use specfuse_core::calibrate::Board;
use specfuse_core::pipeline::Camera;

/// RMS distance (px) of detected corners from the true ones (nearest true corner each).
fn detection_rms(det: &[Vector2<f64>], truth: &[Vector2<f64>]) -> f64 {
    let s: f64 = det
        .iter()
        .map(|d| {
            truth
                .iter()
                .map(|t| (d - t).norm_squared())
                .fold(f64::INFINITY, f64::min)
        })
        .sum();
    (s / det.len() as f64).sqrt()
}

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

#[test]
fn simulated_checkerboard_set_recovers_the_true_calibration() {
    let data = hil_sim::data::locate(None).expect("../shared/data");
    let scene = Scene::builtin("checkerboard").unwrap();
    let t0 = Instant::now();
    let sim = Simulator::new(&scene, &data).unwrap();
    let frames = env_usize("SPECFUSE_CALIB_VIEWS", 12) as u64;
    let spec = board_of(&scene);
    let board = Board::new(spec.cols, spec.rows, spec.square_mm * 1e-3);
    let opt = DetectOptions::default();
    let (mut views, mut floor) = ([Vec::new(), Vec::new()], [Vec::new(), Vec::new()]);
    let (mut t_render, mut t_detect) = (0.0, 0.0);
    for (i, c) in [Camera::Vis, Camera::Nir].into_iter().enumerate() {
        let refs = sim.references(c);
        for f in 0..frames {
            let t = Instant::now();
            let (_, grey) = render_grey(&sim, &refs, c, f);
            t_render += t.elapsed().as_secs_f64();
            let t = Instant::now();
            let d = detect(&grey, &board, &opt).unwrap_or_else(|e| panic!("{c:?} frame {f}: {e}"));
            t_detect += t.elapsed().as_secs_f64();
            floor[i].push(detection_rms(&d.corners, &true_corners(&sim, c, f)));
            views[i].push(Some(d.corners));
        }
    }
    let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
    let floor_px = [rms(&floor[0]), rms(&floor[1])];
    let t = Instant::now();
    let truth = sim.calibration();
    let sopt = StereoOptions {
        mono: MonoOptions {
            // Free principal point: the true one is 3-5 px off the image centre, and
            // fixing it at the centre moves the convergence angle by 0.03 deg.
            fix_principal_point: false,
            tangential: false,
            k3: false,
            ..MonoOptions::default()
        },
        ..StereoOptions::default()
    };
    let left = CameraViews {
        width: truth.vis.width,
        height: truth.vis.height,
        views: &views[0],
    };
    let right = CameraViews {
        width: truth.nir.width,
        height: truth.nir.height,
        views: &views[1],
    };
    let s = stereo::calibrate(&board, &left, &right, "test", &sopt).unwrap();
    let t_cal = t.elapsed().as_secs_f64();
    let true_t = nalgebra::Vector3::from(truth.stereo.translation_nir_from_vis_m);
    let true_r = nalgebra::Matrix3::from_row_slice(&truth.stereo.rotation_nir_from_vis.concat());
    let true_conv = convergence_angle(&true_r).to_degrees();
    let rel = |a: f64, b: f64| (a / b - 1.0) * 100.0;
    println!(
        "{frames} views: render+grey {t_render:.1} s, detect {t_detect:.1} s, calibrate {t_cal:.2} s, total {:.1} s",
        t0.elapsed().as_secs_f64()
    );
    println!(
        "corner detection error vs truth (noise floor): VIS {:.3} px, NIR {:.3} px",
        floor_px[0], floor_px[1]
    );
    for (name, est, tr, m) in [
        ("VIS", &s.rig.vis, &truth.vis, &s.left),
        ("NIR", &s.rig.nir, &truth.nir, &s.right),
    ] {
        println!(
            "{name}: mono RMS {:.3} px; fx {:.1} ({:+.3} %), fy {:.1} ({:+.3} %), cx {:.1} ({:+.1}), cy {:.1} ({:+.1}), k1 {:.3} (true {:.3}), k2 {:.2} (true {:.2})",
            m.rms_px,
            est.fx,
            rel(est.fx, tr.fx),
            est.fy,
            rel(est.fy, tr.fy),
            est.cx,
            est.cx - tr.cx,
            est.cy,
            est.cy - tr.cy,
            est.dist[0],
            tr.dist[0],
            est.dist[1],
            tr.dist[1]
        );
    }
    println!(
        "stereo: RMS {:.3} px; baseline {:.3} mm (true {:.3}); convergence {:.4} deg (true {:.4}); validation planarity RMS {:.4} mm",
        s.rms_px,
        s.baseline_mm(),
        true_t.norm() * 1e3,
        s.convergence_deg(),
        true_conv,
        s.validation.planarity_rms_mm
    );
    assert_eq!(s.pairs_used.len(), frames as usize);
    for (est, tr) in [(&s.rig.vis, &truth.vis), (&s.rig.nir, &truth.nir)] {
        assert!(rel(est.fx, tr.fx).abs() < 0.3 && rel(est.fy, tr.fy).abs() < 0.3);
    }
    assert!(rel(s.baseline_mm(), 60.0).abs() < 0.5);
    assert!(rel(s.baseline_mm(), true_t.norm() * 1e3).abs() < 0.5);
    assert!((s.convergence_deg() - true_conv).abs() < 0.1);
    // The fit's residuals cannot be far above the detection error it started from.
    let floor_all = ((floor_px[0].powi(2) + floor_px[1].powi(2)) / 2.0).sqrt();
    assert!(
        s.rms_px < 1.1 * floor_all && s.rms_px > 0.5 * floor_all,
        "{} vs {floor_all}",
        s.rms_px
    );
}
