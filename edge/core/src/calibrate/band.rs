//! Per-band calibration of a mosaic camera (the paper's per-band focal lengths).
//!
//! Each band of a `pattern_w x pattern_h` mosaic is seen by every `pattern_w`-th pixel of
//! every `pattern_h`-th row, starting at the band's phase (`(row, col)` of
//! [`crate::sensor::SensorCalibration::band_position`]). The band's sub-image is that
//! pixel lattice; no demosaicing, so no interpolation couples the bands. Corners found on
//! a sub-image are mapped back to sensor pixels (`x = col + pattern_w * u`,
//! `y = row + pattern_h * v`), so every band is calibrated in the same pixel units as the
//! broadband camera and its focal lengths compare directly.
//!
//! The principal point is held fixed (the paper estimates only the focal lengths and the
//! radial coefficients per band) at a given point, normally the broadband camera's own
//! estimate: the points are shifted so that point sits at the image centre, calibrated
//! with [`MonoOptions::fix_principal_point`], and shifted back (a shift of the image is
//! exactly a change of principal point, so this is no approximation).

use nalgebra::Vector2;

use nalgebra::Vector3;

use super::lm::{self, Block, Problem};
use super::mono::{self, CalibrateError, MonoCalibration, MonoOptions, Pose, ViewResult};
use super::Board;
use crate::calib::CameraModel;
use crate::image::Plane;

/// The sub-image of `band` (pattern order: `band / pattern_w` the row, `band % pattern_w`
/// the column within the pattern) of a `width x height` mosaic.
pub fn band_subimage(
    mosaic: &[f32],
    width: usize,
    height: usize,
    pattern_w: usize,
    pattern_h: usize,
    band: usize,
) -> Plane {
    assert_eq!(mosaic.len(), width * height, "mosaic size");
    let (row, col) = (band / pattern_w, band % pattern_w);
    assert!(
        row < pattern_h,
        "band {band} outside the {pattern_w}x{pattern_h} pattern"
    );
    let w = (width.saturating_sub(col)).div_ceil(pattern_w);
    let h = (height.saturating_sub(row)).div_ceil(pattern_h);
    let mut data = Vec::with_capacity(w * h);
    for v in 0..h {
        let y = row + v * pattern_h;
        data.extend((0..w).map(|u| mosaic[y * width + col + u * pattern_w]));
    }
    Plane {
        width: w,
        height: h,
        data,
    }
}

/// Sub-image coordinates of `band` -> sensor pixel coordinates.
pub fn to_sensor(points: &[Vector2<f64>], pattern_w: usize, pattern_h: usize, band: usize) -> Vec<Vector2<f64>> {
    let (row, col) = ((band / pattern_w) as f64, (band % pattern_w) as f64);
    points
        .iter()
        .map(|p| Vector2::new(col + pattern_w as f64 * p.x, row + pattern_h as f64 * p.y))
        .collect()
}

/// Single-camera calibration with the principal point held at `principal_point` (sensor
/// pixels) and no tangential distortion; `opt` gives the rest (aspect, k3, outliers).
pub fn calibrate_fixed_pp(
    board: &Board,
    views: &[Vec<Vector2<f64>>],
    width: usize,
    height: usize,
    principal_point: Vector2<f64>,
    opt: &MonoOptions,
) -> Result<MonoCalibration, CalibrateError> {
    let centre = Vector2::new((width as f64 - 1.0) / 2.0, (height as f64 - 1.0) / 2.0);
    let shift = centre - principal_point;
    let shifted: Vec<Vec<Vector2<f64>>> = views.iter().map(|v| v.iter().map(|p| p + shift).collect()).collect();
    let o = MonoOptions {
        fix_principal_point: true,
        tangential: false,
        ..opt.clone()
    };
    let mut m = mono::calibrate(board, &shifted, width, height, &o)?;
    m.camera.cx -= shift.x;
    m.camera.cy -= shift.y;
    Ok(m)
}

/// Intrinsics-only refinement: every view's board pose is held (`poses[j]` for `views[j]`).
struct FixedPoseProblem<'a> {
    width: usize,
    height: usize,
    obj: &'a [Vector3<f64>],
    views: &'a [Vec<Vector2<f64>>],
    poses: &'a [Pose],
    blocks: Vec<Block>,
}

impl Problem for FixedPoseProblem<'_> {
    fn n_params(&self) -> usize {
        9
    }
    fn blocks(&self) -> &[Block] {
        &self.blocks
    }
    fn eval(&self, b: usize, p: &[f64], out: &mut [f64]) {
        let cam = mono::camera_from(p, self.width, self.height);
        mono::view_residuals(&cam, &self.poses[b], self.obj, &self.views[b], out);
    }
}

/// A band's intrinsics with the board poses held at the broadband camera's (`poses[j]`
/// the board pose of `views[j]`): one exposure shows the board in one pose to every band,
/// so only the band's imaging differs. This removes the focal length - distance
/// ambiguity of narrow fields (long lenses), where a free-pose fit per band moves f by
/// percents on a sub-image's corner noise. Starts from `broadband`; estimates fx, fy (or
/// fy/fx held at `opt.fix_aspect`), k1, k2 and k3 if `opt.k3`; the principal point and
/// the tangential coefficients stay at the broadband camera's.
pub fn calibrate_with_poses(
    board: &Board,
    views: &[Vec<Vector2<f64>>],
    poses: &[Pose],
    broadband: &CameraModel,
    opt: &MonoOptions,
) -> Result<MonoCalibration, CalibrateError> {
    assert_eq!(views.len(), poses.len(), "one pose per view");
    if views.is_empty() {
        return Err(CalibrateError::TooFewViews { need: 1, have: 0 });
    }
    let obj = board.points();
    let (width, height) = (broadband.width, broadband.height);
    let prob = FixedPoseProblem {
        width,
        height,
        obj: &obj,
        views,
        poses,
        blocks: (0..views.len())
            .map(|_| Block {
                params: (0..9).collect(),
                len: 2 * obj.len(),
            })
            .collect(),
    };
    let mut p = mono::intrinsics_vec(broadband).to_vec();
    if let Some(r) = opt.fix_aspect {
        p[1] = r;
    }
    let free = [
        true,
        opt.fix_aspect.is_none(),
        false,
        false,
        true,
        true,
        false,
        false,
        opt.k3,
    ];
    let rep = lm::solve(&prob, &mut p, &free, &opt.lm);
    let camera = mono::camera_from(&p, width, height);
    let mut views_out: Vec<ViewResult> = views
        .iter()
        .zip(poses)
        .map(|(v, pose)| {
            let (rms_px, max_px) = mono::view_error(&camera, pose, &obj, v);
            ViewResult {
                pose: *pose,
                rms_px,
                max_px,
                outlier: false,
            }
        })
        .collect();
    mono::flag_outliers(&mut views_out, opt.outlier_factor, opt.outlier_min_px);
    let n: usize = views.iter().map(|v| v.len()).sum();
    let sd = &rep.std_dev;
    let sfy = ((p[1] * sd[0]).powi(2) + (p[0] * sd[1]).powi(2)).sqrt();
    Ok(MonoCalibration {
        camera,
        rms_px: (rep.cost / n as f64).sqrt(),
        views: views_out,
        std_dev: [sd[0], sfy, 0.0, 0.0, sd[4], sd[5], 0.0, 0.0, sd[8]],
        iterations: rep.iterations,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn subimage_takes_the_band_phase_and_maps_back() {
        let (w, h) = (10, 7);
        let m: Vec<f32> = (0..w * h).map(|i| i as f32).collect();
        // Band 6 of a 4x4 pattern: row 1, column 2.
        let s = band_subimage(&m, w, h, 4, 4, 6);
        assert_eq!((s.width, s.height), (2, 2));
        assert_eq!(s.data, vec![12.0, 16.0, 52.0, 56.0]);
        let p = to_sensor(&[Vector2::new(1.0, 1.0)], 4, 4, 6);
        assert_eq!(p[0], Vector2::new(6.0, 5.0));
        assert_eq!(m[5 * w + 6], 56.0);
    }

    #[test]
    fn fixed_off_centre_principal_point_recovers_focal_length() {
        let (w, h) = (1000, 800);
        let truth = CameraModel {
            width: w,
            height: h,
            fx: 2000.0,
            fy: 2004.0,
            cx: 506.0,
            cy: 395.0,
            dist: [-0.2, 0.0, 0.0, 0.0, 0.0],
        };
        let board = Board::new(9, 6, 0.01);
        let obj = board.points();
        let views: Vec<Vec<Vector2<f64>>> = (0..6)
            .map(|j| {
                let a = 0.3 * (j as f64 - 2.5) / 2.5;
                let pose = Pose {
                    rvec: Vector3::new(a, -0.6 * a + 0.1, 0.05 * j as f64),
                    t: Vector3::new(-0.04, -0.025, 0.4 + 0.02 * j as f64),
                };
                obj.iter().map(|p| truth.project(pose.apply(p)).unwrap()).collect()
            })
            .collect();
        let opt = MonoOptions {
            k3: false,
            ..MonoOptions::default()
        };
        let m = calibrate_fixed_pp(&board, &views, w, h, Vector2::new(truth.cx, truth.cy), &opt).unwrap();
        assert!((m.camera.fx / truth.fx - 1.0).abs() < 1e-6, "{}", m.camera.fx);
        assert!((m.camera.fy / truth.fy - 1.0).abs() < 1e-6, "{}", m.camera.fy);
        assert!((m.camera.cx - truth.cx).abs() < 1e-9 && (m.camera.cy - truth.cy).abs() < 1e-9);
        assert!((m.camera.dist[0] - truth.dist[0]).abs() < 1e-5);
        assert!(m.rms_px < 1e-6);
        // The same views seen by a band with a 2 % longer focal length: held poses recover it.
        let band = CameraModel {
            fx: 1.02 * truth.fx,
            fy: 1.02 * truth.fy,
            ..truth
        };
        let poses: Vec<Pose> = m.views.iter().map(|v| v.pose).collect();
        let bviews: Vec<Vec<Vector2<f64>>> = poses
            .iter()
            .map(|pose| obj.iter().map(|p| band.project(pose.apply(p)).unwrap()).collect())
            .collect();
        let b = calibrate_with_poses(&board, &bviews, &poses, &m.camera, &opt).unwrap();
        assert!((b.camera.fx / band.fx - 1.0).abs() < 1e-6, "{}", b.camera.fx);
        assert!((b.camera.fy / band.fy - 1.0).abs() < 1e-6, "{}", b.camera.fy);
        assert!(b.rms_px < 1e-6);
    }
}
