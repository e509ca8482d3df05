//! Stereo calibration (paper steps 5 and 6): extrinsics, joint refinement, validation.
//!
//! Left = VIS, right = NIR in [`RigCalibration`]. Extrinsics follow `crate::calib`:
//! `x_right = R x_left + t`. Each camera is first calibrated alone ([`super::mono`]); R, t
//! start from the per-pair relative poses (chordal mean of the rotations, median of the
//! translations); pairs that disagree are checked for a 180-degree ordering flip of the
//! right board; then intrinsics of both cameras, R, t and the left board poses are refined
//! together on the reprojection error in both images.

use nalgebra::{Matrix3, Vector2, Vector3};
use serde::Serialize;

use super::lm::{self, Block, LmOptions, Problem};
use super::mono::{self, CalibrateError, MonoCalibration, MonoOptions, Pose};
use super::Board;
use crate::calib::{rows, CameraModel, RigCalibration, StereoExtrinsics};

#[derive(Clone, Debug, Default)]
pub struct StereoOptions {
    pub mono: MonoOptions,
    /// Keep both cameras' intrinsics at their single-camera values (OpenCV's CALIB_FIX_INTRINSIC).
    pub fix_intrinsics: bool,
    pub lm: LmOptions,
}

/// One camera's board detections, by pair index (`None` where the board was not found).
pub struct CameraViews<'a> {
    pub width: usize,
    pub height: usize,
    pub views: &'a [Option<Vec<Vector2<f64>>>],
}

/// Validation of the triangulated boards (paper step 6), millimetres.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Validation {
    /// Neighbouring corners (one square apart): error of the reconstructed distance.
    pub neighbour_distance_rms_mm: f64,
    pub neighbour_distance_max_mm: f64,
    /// Board diagonals (first to last corner, and the other diagonal).
    pub diagonal_distance_rms_mm: f64,
    pub diagonal_distance_max_mm: f64,
    /// Distances of the reconstructed corners to each view's best-fit plane.
    pub planarity_rms_mm: f64,
    pub planarity_max_mm: f64,
    pub pairs: usize,
}

#[derive(Clone, Debug)]
pub struct StereoCalibration {
    pub rig: RigCalibration,
    pub left: MonoCalibration,
    pub right: MonoCalibration,
    /// Pair indices used in the joint refinement.
    pub pairs_used: Vec<usize>,
    /// Pair indices dropped (disagreeing relative pose even after an ordering flip).
    pub pairs_dropped: Vec<usize>,
    /// Pairs whose right-image ordering was reversed to agree with the left.
    pub pairs_flipped: Vec<usize>,
    /// RMS over both images of all used pairs after the joint refinement, pixels.
    pub rms_px: f64,
    /// Per used pair: (left RMS, right RMS) after the joint refinement.
    pub pair_rms_px: Vec<(f64, f64)>,
    pub validation: Validation,
}

impl StereoCalibration {
    pub fn baseline_mm(&self) -> f64 {
        self.rig.stereo.baseline_m() * 1e3
    }
    /// Total rotation between the cameras, degrees.
    pub fn rotation_deg(&self) -> f64 {
        rotation_angle(&self.rig.stereo.rotation()).to_degrees()
    }
    /// Angle between the optical axes, degrees.
    pub fn convergence_deg(&self) -> f64 {
        convergence_angle(&self.rig.stereo.rotation()).to_degrees()
    }
}

pub fn rotation_angle(r: &Matrix3<f64>) -> f64 {
    ((r.trace() - 1.0) / 2.0).clamp(-1.0, 1.0).acos()
}

/// Angle between the left optical axis (expressed in the right frame: `R z`) and the right one.
pub fn convergence_angle(r: &Matrix3<f64>) -> f64 {
    r[(2, 2)].clamp(-1.0, 1.0).acos()
}

/// Chordal mean of rotations (projection of the summed matrices onto SO(3)).
fn mean_rotation(rs: &[Matrix3<f64>]) -> Matrix3<f64> {
    let s: Matrix3<f64> = rs.iter().sum();
    let svd = s.svd(true, true);
    let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
    let mut d = Matrix3::identity();
    if (u * vt).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    u * d * vt
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return f64::NAN;
    }
    v[v.len() / 2]
}

fn relative(l: &Pose, r: &Pose) -> (Matrix3<f64>, Vector3<f64>) {
    let (rl, rr) = (l.rotation(), r.rotation());
    let rot = rr * rl.transpose();
    (rot, r.t - rot * l.t)
}

struct StereoProblem<'a> {
    wl: (usize, usize),
    wr: (usize, usize),
    obj: &'a [Vector3<f64>],
    left: Vec<&'a [Vector2<f64>]>,
    right: Vec<&'a [Vector2<f64>]>,
    blocks: Vec<Block>,
}

impl Problem for StereoProblem<'_> {
    fn n_params(&self) -> usize {
        24 + 6 * self.left.len()
    }
    fn blocks(&self) -> &[Block] {
        &self.blocks
    }
    fn eval(&self, b: usize, p: &[f64], out: &mut [f64]) {
        let j = b / 2;
        let pose_l = mono::pose_vec(&p[24 + 6 * j..]);
        if b % 2 == 0 {
            let cam = mono::camera_from(&p[..9], self.wl.0, self.wl.1);
            mono::view_residuals(&cam, &pose_l, self.obj, self.left[j], out);
        } else {
            let cam = mono::camera_from(&p[9..18], self.wr.0, self.wr.1);
            let rel = mono::pose_vec(&p[18..24]);
            let rr = rel.rotation();
            let pose_r = Pose::from_rt(&(rr * pose_l.rotation()), rr * pose_l.t + rel.t);
            mono::view_residuals(&cam, &pose_r, self.obj, self.right[j], out);
        }
    }
}

/// Triangulates the midpoint of two rays (left frame): left ray through the origin along
/// `dl`, right ray from `c` along `dr`.
fn midpoint(dl: Vector3<f64>, c: Vector3<f64>, dr: Vector3<f64>) -> Option<Vector3<f64>> {
    let (a, b, cc) = (dl.dot(&dl), dl.dot(&dr), dr.dot(&dr));
    let (d, e) = (dl.dot(&c), dr.dot(&c));
    let den = a * cc - b * b;
    if den.abs() < 1e-15 {
        return None;
    }
    let s = (d * cc - b * e) / den;
    let u = (b * d - a * e) / den;
    Some(0.5 * (dl * s + c + dr * u))
}

/// Triangulates a board seen in both cameras (left-camera frame, metres).
pub fn triangulate(rig: &RigCalibration, left: &[Vector2<f64>], right: &[Vector2<f64>]) -> Vec<Option<Vector3<f64>>> {
    let r = rig.stereo.rotation();
    let t = rig.stereo.translation();
    let c = -(r.transpose() * t);
    left.iter()
        .zip(right)
        .map(|(l, q)| {
            let dl = rig.vis.ray(l.x, l.y);
            let dr = r.transpose() * rig.nir.ray(q.x, q.y);
            midpoint(dl, c, dr)
        })
        .collect()
}

/// A board's corners in the left and the right image, same order.
pub type CornerPair<'a> = (&'a [Vector2<f64>], &'a [Vector2<f64>]);

/// The paper's step 6 on the given pairs.
pub fn validate(rig: &RigCalibration, board: &Board, pairs: &[CornerPair]) -> Validation {
    let (mut nd, mut dd, mut pl) = (Vec::new(), Vec::new(), Vec::new());
    for (l, r) in pairs {
        let pts = triangulate(rig, l, r);
        let Some(pts): Option<Vec<Vector3<f64>>> = pts.into_iter().collect() else {
            continue;
        };
        let at = |i: usize, j: usize| pts[j * board.cols + i];
        for j in 0..board.rows {
            for i in 0..board.cols {
                if i + 1 < board.cols {
                    nd.push(((at(i + 1, j) - at(i, j)).norm() - board.square_m) * 1e3);
                }
                if j + 1 < board.rows {
                    nd.push(((at(i, j + 1) - at(i, j)).norm() - board.square_m) * 1e3);
                }
            }
        }
        let diag = board.square_m * (((board.cols - 1).pow(2) + (board.rows - 1).pow(2)) as f64).sqrt();
        let (c1, r1) = (board.cols - 1, board.rows - 1);
        dd.push(((at(c1, r1) - at(0, 0)).norm() - diag) * 1e3);
        dd.push(((at(0, r1) - at(c1, 0)).norm() - diag) * 1e3);
        // Plane fit: centroid and the smallest principal direction.
        let cen = pts.iter().sum::<Vector3<f64>>() / pts.len() as f64;
        let cov: Matrix3<f64> = pts.iter().map(|p| (p - cen) * (p - cen).transpose()).sum();
        let e = cov.symmetric_eigen();
        let (k, _) = e
            .eigenvalues
            .iter()
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(b.1))
            .unwrap();
        let n = e.eigenvectors.column(k).into_owned();
        pl.extend(pts.iter().map(|p| (p - cen).dot(&n) * 1e3));
    }
    let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt();
    let max = |v: &[f64]| v.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    Validation {
        neighbour_distance_rms_mm: rms(&nd),
        neighbour_distance_max_mm: max(&nd),
        diagonal_distance_rms_mm: rms(&dd),
        diagonal_distance_max_mm: max(&dd),
        planarity_rms_mm: rms(&pl),
        planarity_max_mm: max(&pl),
        pairs: dd.len() / 2,
    }
}

/// Calibrates the rig. `left.views[j]` and `right.views[j]` are the same moment.
pub fn calibrate(
    board: &Board,
    left: &CameraViews,
    right: &CameraViews,
    id: &str,
    opt: &StereoOptions,
) -> Result<StereoCalibration, CalibrateError> {
    let obj = board.points();
    let lv: Vec<Vec<Vector2<f64>>> = left.views.iter().flatten().cloned().collect();
    let rv: Vec<Vec<Vector2<f64>>> = right.views.iter().flatten().cloned().collect();
    let lmono = mono::calibrate(board, &lv, left.width, left.height, &opt.mono)?;
    let rmono = mono::calibrate(board, &rv, right.width, right.height, &opt.mono)?;
    // Poses of each camera by pair index.
    let poses = |views: &[Option<Vec<Vector2<f64>>>], cal: &MonoCalibration| {
        let mut it = cal.views.iter();
        views
            .iter()
            .map(|v| v.as_ref().map(|_| it.next().unwrap().pose))
            .collect::<Vec<_>>()
    };
    let pl = poses(left.views, &lmono);
    let mut pr = poses(right.views, &rmono);
    let mut right_pts: Vec<Option<Vec<Vector2<f64>>>> = right.views.to_vec();
    let candidates: Vec<usize> = (0..left.views.len().min(right.views.len()))
        .filter(|&j| pl[j].is_some() && pr[j].is_some())
        .collect();
    if candidates.is_empty() {
        return Err(CalibrateError::TooFewViews { need: 1, have: 0 });
    }
    let rel: Vec<(Matrix3<f64>, Vector3<f64>)> = candidates
        .iter()
        .map(|&j| relative(pl[j].as_ref().unwrap(), pr[j].as_ref().unwrap()))
        .collect();
    let r0 = mean_rotation(&rel.iter().map(|r| r.0).collect::<Vec<_>>());
    let t0 = Vector3::new(
        median(rel.iter().map(|r| r.1.x).collect()),
        median(rel.iter().map(|r| r.1.y).collect()),
        median(rel.iter().map(|r| r.1.z).collect()),
    );
    let agrees = |(r, t): &(Matrix3<f64>, Vector3<f64>)| {
        rotation_angle(&(r * r0.transpose())) < 10f64.to_radians() && (t - t0).norm() < 0.25 * t0.norm().max(1e-9)
    };
    let (mut used, mut dropped, mut flipped) = (Vec::new(), Vec::new(), Vec::new());
    for (k, &j) in candidates.iter().enumerate() {
        if agrees(&rel[k]) {
            used.push(j);
            continue;
        }
        // The right board may be ordered from the opposite corner.
        let rev: Vec<Vector2<f64>> = right_pts[j].as_ref().unwrap().iter().rev().copied().collect();
        let pose = mono::estimate_pose(&rmono.camera, &obj, &rev);
        match pose.map(|p| (p, relative(pl[j].as_ref().unwrap(), &p))) {
            Some((p, rr)) if agrees(&rr) => {
                pr[j] = Some(p);
                right_pts[j] = Some(rev);
                flipped.push(j);
                used.push(j);
            }
            _ => dropped.push(j),
        }
    }
    if used.is_empty() {
        return Err(CalibrateError::Init("no pair agrees on the relative pose".into()));
    }
    let used_rel: Vec<(Matrix3<f64>, Vector3<f64>)> = used
        .iter()
        .map(|&j| relative(pl[j].as_ref().unwrap(), pr[j].as_ref().unwrap()))
        .collect();
    let r0 = mean_rotation(&used_rel.iter().map(|r| r.0).collect::<Vec<_>>());
    let t0 = used_rel.iter().map(|r| r.1).sum::<Vector3<f64>>() / used_rel.len() as f64;

    // Joint refinement.
    let mut p: Vec<f64> = mono::intrinsics_vec(&lmono.camera).to_vec();
    p.extend_from_slice(&mono::intrinsics_vec(&rmono.camera));
    p.extend_from_slice(&mono::pose_params(&Pose::from_rt(&r0, t0)));
    for &j in &used {
        p.extend_from_slice(&mono::pose_params(pl[j].as_ref().unwrap()));
    }
    let prob = StereoProblem {
        wl: (left.width, left.height),
        wr: (right.width, right.height),
        obj: &obj,
        left: used.iter().map(|&j| left.views[j].as_deref().unwrap()).collect(),
        right: used.iter().map(|&j| right_pts[j].as_deref().unwrap()).collect(),
        blocks: (0..used.len())
            .flat_map(|k| {
                let pose = 24 + 6 * k..30 + 6 * k;
                [
                    Block {
                        params: (0..9).chain(pose.clone()).collect(),
                        len: 2 * obj.len(),
                    },
                    Block {
                        params: (9..24).chain(pose).collect(),
                        len: 2 * obj.len(),
                    },
                ]
            })
            .collect(),
    };
    let fi = mono::intrinsics_free(&opt.mono).map(|f| f && !opt.fix_intrinsics);
    let mut free: Vec<bool> = fi.iter().chain(fi.iter()).copied().collect();
    free.resize(p.len(), true);
    let rep = lm::solve(&prob, &mut p, &free, &opt.lm);
    let n_pts = 2 * used.len() * obj.len();
    let rms_px = (rep.cost / n_pts as f64).sqrt();
    let mut buf = vec![0.0; 2 * obj.len()];
    let pair_rms_px = (0..used.len())
        .map(|k| {
            let mut e = [0.0; 2];
            for (s, v) in e.iter_mut().enumerate() {
                prob.eval(2 * k + s, &p, &mut buf);
                *v = (buf.iter().map(|x| x * x).sum::<f64>() / obj.len() as f64).sqrt();
            }
            (e[0], e[1])
        })
        .collect();
    let vis: CameraModel = mono::camera_from(&p[..9], left.width, left.height);
    let nir: CameraModel = mono::camera_from(&p[9..18], right.width, right.height);
    let rel = mono::pose_vec(&p[18..24]);
    let rig = RigCalibration {
        id: id.to_string(),
        vis,
        nir,
        stereo: StereoExtrinsics {
            rotation_nir_from_vis: rows(&rel.rotation()),
            translation_nir_from_vis_m: rel.t.into(),
        },
        vis_band_focal_scales: Vec::new(),
        nir_band_focal_scales: Vec::new(),
        vis_band_dist: Vec::new(),
        nir_band_dist: Vec::new(),
    };
    let pairs: Vec<CornerPair> = used
        .iter()
        .map(|&j| (left.views[j].as_deref().unwrap(), right_pts[j].as_deref().unwrap()))
        .collect();
    let validation = validate(&rig, board, &pairs);
    Ok(StereoCalibration {
        rig,
        left: lmono,
        right: rmono,
        pairs_used: used,
        pairs_dropped: dropped,
        pairs_flipped: flipped,
        rms_px,
        pair_rms_px,
        validation,
    })
}

#[cfg(test)]
mod tests {
    use super::super::detect::{detect, DetectOptions};
    use super::super::testdata;
    use super::*;
    use crate::calib::rotation_axis_angle;

    #[test]
    fn synthetic_rig_is_recovered() {
        let board = Board::new(9, 6, 0.02);
        let cam = CameraModel {
            width: 1024,
            height: 768,
            fx: 1500.0,
            fy: 1500.0,
            cx: 515.0,
            cy: 380.0,
            dist: [-0.1, 0.05, 0.0, 0.0, 0.0],
        };
        let r = rotation_axis_angle(Vector3::y(), -3.5f64.to_radians());
        let t = Vector3::new(-0.06, 0.0, 0.002);
        let obj = board.points();
        let (mut l, mut rv) = (Vec::new(), Vec::new());
        for j in 0..10 {
            let a = j as f64 * 0.9;
            let pose = Pose {
                rvec: Vector3::new(0.35 * a.cos(), 0.35 * a.sin(), 0.05 * j as f64),
                t: Vector3::new(-0.06 + 0.004 * j as f64, -0.05, 0.3 + 0.005 * j as f64),
            };
            l.push(Some(
                obj.iter()
                    .map(|x| cam.project(pose.apply(x)).unwrap())
                    .collect::<Vec<_>>(),
            ));
            let mut rp: Vec<_> = obj
                .iter()
                .map(|x| cam.project(r * pose.apply(x) + t).unwrap())
                .collect();
            if j == 3 {
                rp.reverse(); // an ordering flip must be caught
            }
            rv.push(Some(rp));
        }
        let lv = CameraViews {
            width: 1024,
            height: 768,
            views: &l,
        };
        let rvv = CameraViews {
            width: 1024,
            height: 768,
            views: &rv,
        };
        let s = calibrate(&board, &lv, &rvv, "synthetic", &StereoOptions::default()).unwrap();
        assert_eq!(s.pairs_flipped, vec![3]);
        assert!(s.rms_px < 1e-6, "rms {}", s.rms_px);
        assert!((s.baseline_mm() - t.norm() * 1e3).abs() < 1e-4, "{}", s.baseline_mm());
        assert!((s.convergence_deg() - convergence_angle(&r).to_degrees()).abs() < 1e-6);
        assert!(s.validation.planarity_max_mm < 1e-6 && s.validation.neighbour_distance_max_mm < 1e-6);
        RigCalibration::from_toml(&s.rig.to_toml()).unwrap();
    }

    /// OpenCV's stereo sample: baseline near 83.4 mm.
    #[test]
    fn opencv_stereo_set_baseline() {
        let board = testdata::board();
        let det = |side: &str| -> Vec<Option<Vec<Vector2<f64>>>> {
            testdata::VIEWS
                .iter()
                .map(|&k| {
                    detect(&testdata::load(side, k), &board, &DetectOptions::default())
                        .ok()
                        .map(|d| d.corners)
                })
                .collect()
        };
        let (l, r) = (det("left"), det("right"));
        let opt = StereoOptions {
            mono: MonoOptions {
                fix_aspect: Some(1.0),
                tangential: true,
                ..MonoOptions::default()
            },
            ..StereoOptions::default()
        };
        let cv = |v| CameraViews {
            width: 640,
            height: 480,
            views: v,
        };
        let s = calibrate(&board, &cv(&l), &cv(&r), "opencv-sample", &opt).unwrap();
        eprintln!(
            "stereo: rms {:.4} px, baseline {:.3} mm, rotation {:.3} deg, convergence {:.3} deg, t {:?}, used {:?} flipped {:?} dropped {:?}",
            s.rms_px,
            s.baseline_mm(),
            s.rotation_deg(),
            s.convergence_deg(),
            s.rig.stereo.translation_nir_from_vis_m,
            s.pairs_used,
            s.pairs_flipped,
            s.pairs_dropped
        );
        eprintln!(
            "left {:?}\nright {:?}\nvalidation {:?}",
            s.rig.vis, s.rig.nir, s.validation
        );
        assert_eq!(s.pairs_used.len(), 13);
        assert!(
            (s.baseline_mm() / 83.4 - 1.0).abs() < 0.01,
            "baseline {} mm",
            s.baseline_mm()
        );
        assert!(s.validation.planarity_rms_mm < 0.5, "{:?}", s.validation);
    }
}
