//! Stereo rectification of the toed-in rig.
//!
//! Both views are rotated to a common orientation whose x axis runs along the baseline
//! from the VIS (left) to the NIR (right) camera centre and whose z axis is the mean of the
//! two optical axes. Both rectified views share the focal length and `cy`; each keeps its
//! own `cx`, chosen so that its raw image centre stays at the rectified image centre. That
//! removes most of the convergence offset: a point at depth `z_rect` has rectified
//! disparity `d = x_vis - x_nir = f * B / z_rect + (cx_vis - cx_nir)`, close to 0 near the
//! convergence distance.

use crate::calib::{CameraModel, RigCalibration};
use nalgebra::{Matrix3, Vector2, Vector3};

/// The rectifying rotations and rectified intrinsics of the rig.
#[derive(Clone, Debug)]
pub struct Rectification {
    pub rect_from_vis: Matrix3<f64>,
    pub rect_from_nir: Matrix3<f64>,
    pub f: f64,
    pub cx_vis: f64,
    pub cx_nir: f64,
    pub cy: f64,
    /// Size of both rectified images (the NIR image size).
    pub width: usize,
    pub height: usize,
    /// Baseline in metres.
    pub baseline_m: f64,
}

impl Rectification {
    pub fn new(rig: &RigCalibration) -> Self {
        let r = rig.stereo.rotation();
        let t = rig.stereo.translation();
        // In NIR coordinates the VIS centre is at t; the baseline VIS -> NIR is -t.
        let e1 = (-t).normalize();
        let axis_nir = Vector3::z();
        let axis_vis = r * Vector3::z();
        let mean = (axis_nir + axis_vis).normalize();
        let e3 = (mean - e1 * mean.dot(&e1)).normalize();
        let e2 = e3.cross(&e1);
        let rect_from_nir = Matrix3::from_rows(&[e1.transpose(), e2.transpose(), e3.transpose()]);
        let rect_from_vis = rect_from_nir * r;
        let f = 0.5 * (rig.nir.fx + rig.nir.fy);
        let centre = |cam: &CameraModel, rect_from_cam: &Matrix3<f64>| {
            let ray = rect_from_cam * cam.ray((cam.width as f64 - 1.0) / 2.0, (cam.height as f64 - 1.0) / 2.0);
            Vector2::new(ray.x / ray.z, ray.y / ray.z)
        };
        let (w, h) = (rig.nir.width, rig.nir.height);
        let c_nir = centre(&rig.nir, &rect_from_nir);
        let c_vis = centre(&rig.vis, &rect_from_vis);
        let half_w = (w as f64 - 1.0) / 2.0;
        let half_h = (h as f64 - 1.0) / 2.0;
        Rectification {
            rect_from_vis,
            rect_from_nir,
            f,
            cx_vis: half_w - f * c_vis.x,
            cx_nir: half_w - f * c_nir.x,
            cy: half_h - f * 0.5 * (c_vis.y + c_nir.y),
            width: w,
            height: h,
            baseline_m: t.norm(),
        }
    }

    /// Rectified NIR coordinates of raw NIR pixel `(u, v)`.
    pub fn nir_rect_from_nir_raw(&self, nir: &CameraModel, u: f64, v: f64) -> Vector2<f64> {
        let r = self.rect_from_nir * nir.ray(u, v);
        Vector2::new(self.f * r.x / r.z + self.cx_nir, self.f * r.y / r.z + self.cy)
    }

    /// Raw VIS pixel coordinates of rectified VIS point `(u, v)`.
    pub fn vis_raw_from_vis_rect(&self, vis: &CameraModel, u: f64, v: f64) -> Option<Vector2<f64>> {
        let dir = Vector3::new((u - self.cx_vis) / self.f, (v - self.cy) / self.f, 1.0);
        vis.project(self.rect_from_vis.transpose() * dir)
    }

    /// Raw NIR pixel coordinates of rectified NIR point `(u, v)`.
    pub fn nir_raw_from_nir_rect(&self, nir: &CameraModel, u: f64, v: f64) -> Option<Vector2<f64>> {
        let dir = Vector3::new((u - self.cx_nir) / self.f, (v - self.cy) / self.f, 1.0);
        nir.project(self.rect_from_nir.transpose() * dir)
    }

    /// Disparity `x_vis - x_nir` of a point at rectified depth `z_rect`.
    pub fn disparity_at_depth(&self, z_rect: f64) -> f64 {
        self.f * self.baseline_m / z_rect + (self.cx_vis - self.cx_nir)
    }

    /// The point (NIR camera frame, metres) seen at rectified NIR `(u, v)` with disparity `d`.
    pub fn nir_point_from_disparity(&self, u: f64, v: f64, d: f64) -> Option<Vector3<f64>> {
        let denom = d - (self.cx_vis - self.cx_nir);
        if denom <= 1e-9 {
            return None;
        }
        let z = self.f * self.baseline_m / denom;
        let p_rect = Vector3::new((u - self.cx_nir) * z / self.f, (v - self.cy) * z / self.f, z);
        Some(self.rect_from_nir.transpose() * p_rect)
    }

    /// Look-up table of raw coordinates for every rectified pixel of one view: `(x, y)`
    /// pairs, NaN where the ray does not project.
    pub fn remap_table(&self, cam: &CameraModel, vis: bool) -> Vec<[f32; 2]> {
        let mut out = Vec::with_capacity(self.width * self.height);
        for v in 0..self.height {
            for u in 0..self.width {
                let p = if vis {
                    self.vis_raw_from_vis_rect(cam, u as f64, v as f64)
                } else {
                    self.nir_raw_from_nir_rect(cam, u as f64, v as f64)
                };
                out.push(p.map(|p| [p.x as f32, p.y as f32]).unwrap_or([f32::NAN; 2]));
            }
        }
        out
    }
}

/// How each band of a camera's mosaic is registered to the camera's broadband model
/// (per-band calibration, `calibrate --per-band`): band `b`'s lens has a focal length
/// `scales[b]` times the camera's (chromatic magnification) and, optionally, its own radial
/// distortion `dists[b]` (`[k1, k2, p1, p2, k3]`; the principal point and the tangential
/// terms are the camera's, as the per-band fit holds them).
///
/// The map from a broadband pixel to where band `b` sees the same scene point is radial
/// about the principal point `c`: `band(c + (p - c) q_b(r))`, `r` the broadband pixel's
/// normalised distorted radius. With scales only, `q_b = s_b`. With distortion, `q_b(r) =
/// s_b r_u R_b(r_u) / r` where `r_u` undistorts `r` through the camera's radial model `R`
/// (`r_u R(r_u) = r`) and `R_b` is the band's; it is tabulated per band over the image's
/// radii (1024 samples, linear interpolation). The tangential terms, shared by both
/// models, are left out of `q` (their difference is `(q - 1)` times a displacement of a
/// tenth of a pixel at most for measurement lenses).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BandRegistration {
    cx: f64,
    cy: f64,
    fx: f64,
    fy: f64,
    bands: Vec<BandMap>,
}

#[derive(Clone, Debug, PartialEq)]
enum BandMap {
    /// Left as it is.
    Identity,
    /// `q = s`.
    Scale(f64),
    /// `q(r)` at `r = k * step`, `k = 0..table.len()`.
    Radial { step: f64, table: Vec<f64> },
}

const RADIAL_SAMPLES: usize = 1024;

impl BandRegistration {
    /// For `camera`'s bands: `scales` (empty: none) and `dists` (band `b`'s distortion;
    /// a band without an entry has the camera's).
    pub fn new(camera: &CameraModel, scales: &[f64], dists: &[[f64; 5]]) -> BandRegistration {
        let (w, h) = (camera.width as f64, camera.height as f64);
        // The largest normalised distorted radius of the image (its farthest corner), with
        // a margin for samples that land just outside.
        let r_max = [(0.0, 0.0), (w, 0.0), (0.0, h), (w, h)]
            .iter()
            .map(|&(x, y)| ((x - camera.cx) / camera.fx).hypot((y - camera.cy) / camera.fy))
            .fold(0.0f64, f64::max)
            * 1.05
            + 1e-9;
        let radial = |d: &[f64; 5], r: f64| {
            let r2 = r * r;
            r * (1.0 + r2 * (d[0] + r2 * (d[1] + r2 * d[4])))
        };
        let bands = scales
            .iter()
            .enumerate()
            .map(|(b, &s)| {
                let own = dists
                    .get(b)
                    .filter(|d| (d[0], d[1], d[4]) != (camera.dist[0], camera.dist[1], camera.dist[4]));
                match own {
                    None if s == 1.0 => BandMap::Identity,
                    None => BandMap::Scale(s),
                    Some(db) => {
                        let step = r_max / (RADIAL_SAMPLES - 1) as f64;
                        let table = (0..RADIAL_SAMPLES)
                            .map(|k| {
                                let r = k as f64 * step;
                                if k == 0 {
                                    return s;
                                }
                                // Newton on r_u R(r_u) = r from r_u = r.
                                let mut ru = r;
                                for _ in 0..30 {
                                    let [k1, k2, _, _, k3] = camera.dist;
                                    let u2 = ru * ru;
                                    let slope = 1.0 + u2 * (3.0 * k1 + u2 * (5.0 * k2 + u2 * 7.0 * k3));
                                    let dru = (radial(&camera.dist, ru) - r) / slope;
                                    ru -= dru;
                                    if dru.abs() < 1e-15 {
                                        break;
                                    }
                                }
                                s * radial(db, ru) / r
                            })
                            .collect();
                        BandMap::Radial { step, table }
                    }
                }
            })
            .collect();
        BandRegistration {
            cx: camera.cx,
            cy: camera.cy,
            fx: camera.fx,
            fy: camera.fy,
            bands,
        }
    }

    /// True when no band needs resampling.
    pub fn is_identity(&self) -> bool {
        self.bands.iter().all(|b| *b == BandMap::Identity)
    }

    /// Band `b`'s radial factor at broadband pixel offset `(dx, dy)` from the principal point.
    fn factor(&self, b: usize, dx: f64, dy: f64) -> f64 {
        match &self.bands[b] {
            BandMap::Identity => 1.0,
            BandMap::Scale(s) => *s,
            BandMap::Radial { step, table } => {
                let t = (dx / self.fx).hypot(dy / self.fy) / step;
                let k = (t as usize).min(table.len() - 2);
                let f = (t - k as f64).min(1.0);
                table[k] + f * (table[k + 1] - table[k])
            }
        }
    }

    /// Where band `b` sees what the broadband camera sees at pixel `(x, y)`.
    pub fn band_point(&self, b: usize, x: f64, y: f64) -> (f64, f64) {
        if b >= self.bands.len() {
            return (x, y);
        }
        let (dx, dy) = (x - self.cx, y - self.cy);
        let q = self.factor(b, dx, dy);
        (self.cx + dx * q, self.cy + dy * q)
    }

    /// Registers every band of `cube`: after it, pixel `p` of every band shows what the
    /// broadband camera sees at `p` (bilinear; NaN where the band's point falls outside
    /// the sensor). `scratch` holds one band while it is resampled.
    pub fn apply(&self, cube: &mut crate::image::Cube, scratch: &mut Vec<f32>) {
        let (w, h) = (cube.width, cube.height);
        let (cx, cy) = (self.cx, self.cy);
        for b in 0..self.bands.len().min(cube.bands) {
            if self.bands[b] == BandMap::Identity {
                continue;
            }
            let band = cube.band_mut(b);
            scratch.clear();
            scratch.extend_from_slice(band);
            for (y, row) in band.chunks_exact_mut(w).enumerate() {
                let dy = y as f64 - cy;
                for (x, o) in row.iter_mut().enumerate() {
                    let dx = x as f64 - cx;
                    let q = self.factor(b, dx, dy);
                    *o = crate::image::sample_bilinear(scratch, w, h, cx + dx * q, cy + dy * q).unwrap_or(f32::NAN);
                }
            }
        }
    }
}

/// Resamples `src` (raw view) into the rectified view with a table from
/// [`Rectification::remap_table`]; NaN outside the source.
pub fn remap_bilinear(src: &[f32], src_w: usize, src_h: usize, table: &[[f32; 2]], dst: &mut [f32]) {
    assert_eq!(table.len(), dst.len());
    for (o, &[x, y]) in dst.iter_mut().zip(table) {
        *o = crate::image::sample_bilinear(src, src_w, src_h, x as f64, y as f64).unwrap_or(f32::NAN);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calib::{rotation_axis_angle, rows, StereoExtrinsics};

    pub(crate) fn toed_in_rig() -> RigCalibration {
        let cam = |dist| CameraModel {
            width: 2045,
            height: 1085,
            fx: 13636.0,
            fy: 13636.0,
            cx: 1024.0,
            cy: 540.0,
            dist,
        };
        let theta = (0.03f64 / 0.3).atan();
        // Rig frame: VIS at x = -3 cm, NIR at +3 cm, both looking at (0, 0, 0.3).
        let rig_from_vis = rotation_axis_angle(Vector3::y(), theta) * rotation_axis_angle(Vector3::z(), 0.002);
        let rig_from_nir = rotation_axis_angle(Vector3::y(), -theta) * rotation_axis_angle(Vector3::x(), 0.001);
        let (c_vis, c_nir) = (Vector3::new(-0.03, 0.0, 0.0), Vector3::new(0.03, 0.0, 0.0));
        let r = rig_from_nir.transpose() * rig_from_vis;
        let t = rig_from_nir.transpose() * (c_vis - c_nir);
        RigCalibration {
            id: "test".into(),
            vis: cam([0.1, 0.0, 0.0, 0.0, 0.0]),
            nir: cam([-0.05, 0.0, 0.0, 0.0, 0.0]),
            stereo: StereoExtrinsics {
                rotation_nir_from_vis: rows(&r),
                translation_nir_from_vis_m: [t.x, t.y, t.z],
            },
            vis_band_focal_scales: Vec::new(),
            nir_band_focal_scales: Vec::new(),
            vis_band_dist: Vec::new(),
            nir_band_dist: Vec::new(),
        }
    }

    #[test]
    fn band_registration_undoes_a_magnification() {
        // A band imaged through a lens 1 % longer: the scene point the broadband camera sees at p
        // lands at c + (p - c) * 1.01. A smooth scene: f(p) = p.x + 2 p.y (in broadband pixels).
        let (w, h, cx, cy, s) = (64usize, 48usize, 30.5, 22.0, 1.01);
        let mut cube = crate::image::Cube::new(w, h, 2);
        for y in 0..h {
            for x in 0..w {
                // Band 0 unscaled; band 1 at pixel x shows the broadband point c + (x - c) / s.
                cube.band_mut(0)[y * w + x] = x as f32 + 2.0 * y as f32;
                let (px, py) = (cx + (x as f64 - cx) / s, cy + (y as f64 - cy) / s);
                cube.band_mut(1)[y * w + x] = (px + 2.0 * py) as f32;
            }
        }
        let before = cube.band(0).to_vec();
        let mut scratch = Vec::new();
        let cam = CameraModel {
            width: w,
            height: h,
            fx: 100.0,
            fy: 100.0,
            cx,
            cy,
            dist: [0.0; 5],
        };
        BandRegistration::new(&cam, &[1.0, s], &[]).apply(&mut cube, &mut scratch);
        assert_eq!(cube.band(0), &before[..]);
        let mut inside = 0;
        for y in 0..h {
            for x in 0..w {
                let v = cube.band(1)[y * w + x];
                if v.is_nan() {
                    // Only where c + (p - c) s leaves the sensor.
                    let (sx, sy) = (cx + (x as f64 - cx) * s, cy + (y as f64 - cy) * s);
                    assert!(sx < 0.0 || sy < 0.0 || sx > (w - 1) as f64 || sy > (h - 1) as f64);
                } else {
                    inside += 1;
                    assert!((v - (x as f32 + 2.0 * y as f32)).abs() < 1e-3, "{x},{y}: {v}");
                }
            }
        }
        assert!(inside > w * h * 9 / 10);
    }

    /// A wide lens whose distortion changes with wavelength: band 1 has its own focal
    /// length and k1, k2. The scene is a smooth function of the viewing ray, so the truth of
    /// every band after registration is that function through the broadband model.
    #[test]
    fn band_registration_undoes_a_per_band_distortion() {
        let (w, h) = (320usize, 240usize);
        let cam = CameraModel {
            width: w,
            height: h,
            fx: 260.0,
            fy: 262.0,
            cx: 161.3,
            cy: 118.7,
            dist: [-0.28, 0.09, 0.0, 0.0, -0.01],
        };
        let s = 1.012;
        let band_dist = [-0.24, 0.05, 0.0, 0.0, -0.01];
        let band_cam = CameraModel {
            fx: cam.fx * s,
            fy: cam.fy * s,
            dist: band_dist,
            ..cam.clone()
        };
        let scene = |u: Vector2<f64>| (0.5 + 0.4 * (9.0 * u.x).sin() * (7.0 * u.y).cos()) as f32;
        let ray = |c: &CameraModel, x: usize, y: usize| {
            c.undistort(Vector2::new((x as f64 - c.cx) / c.fx, (y as f64 - c.cy) / c.fy))
        };
        let mut cube = crate::image::Cube::new(w, h, 2);
        for y in 0..h {
            for x in 0..w {
                cube.band_mut(0)[y * w + x] = scene(ray(&cam, x, y));
                cube.band_mut(1)[y * w + x] = scene(ray(&band_cam, x, y));
            }
        }
        let truth = cube.band(0).to_vec();
        let err = |reg: &BandRegistration| {
            let mut c = cube.clone();
            reg.apply(&mut c, &mut Vec::new());
            assert_eq!(c.band(0), &truth[..], "band 0 has the camera's model: untouched");
            let (mut se, mut n, mut worst) = (0.0f64, 0, 0.0f64);
            for (v, t) in c.band(1).iter().zip(&truth) {
                if v.is_finite() {
                    let e = (v - t) as f64;
                    (se, n, worst) = (se + e * e, n + 1, worst.max(e.abs()));
                }
            }
            assert!(n > w * h * 8 / 10, "{n} of {} pixels registered", w * h);
            ((se / n as f64).sqrt(), worst)
        };
        let (rms_scale, _) = err(&BandRegistration::new(&cam, &[1.0, s], &[]));
        let (rms, worst) = err(&BandRegistration::new(&cam, &[1.0, s], &[cam.dist, band_dist]));
        // Bilinear resampling of the smooth scene is the only error left with the band's
        // distortion; the magnification alone leaves the distortion's misregistration.
        eprintln!("per-band distortion: rms {rms:.2e} worst {worst:.2e}; scale only rms {rms_scale:.2e}");
        assert!(rms < 2e-4 && worst < 1e-3, "rms {rms} worst {worst}");
        assert!(
            rms_scale > 20.0 * rms,
            "scale only {rms_scale} vs with distortion {rms}"
        );
        // A band whose distortion is the camera's is a pure scale, to the bit.
        let a = BandRegistration::new(&cam, &[1.0, s], &[cam.dist, cam.dist]);
        assert_eq!(a, BandRegistration::new(&cam, &[1.0, s], &[]));
        assert!(BandRegistration::new(&cam, &[1.0, 1.0], &[cam.dist, cam.dist]).is_identity());
    }

    #[test]
    fn rectified_rows_align_and_disparity_gives_depth() {
        let rig = toed_in_rig();
        let rect = Rectification::new(&rig);
        let r = rig.stereo.rotation();
        let t = rig.stereo.translation();
        for &(u, v, z) in &[(100.0, 100.0, 0.28), (1800.0, 900.0, 0.31), (1022.0, 542.0, 0.3)] {
            // A point seen by NIR pixel (u, v) at NIR depth z.
            let p_nir = rig.nir.ray(u, v) * z;
            let p_vis = r.transpose() * (p_nir - t);
            let q = rig.vis.project(p_vis).unwrap();
            let n_rect = rect.nir_rect_from_nir_raw(&rig.nir, u, v);
            let vr = rect.rect_from_vis * rig.vis.ray(q.x, q.y);
            let (ul, vl) = (rect.f * vr.x / vr.z + rect.cx_vis, rect.f * vr.y / vr.z + rect.cy);
            assert!((vl - n_rect.y).abs() < 1e-6, "rows differ: {vl} vs {}", n_rect.y);
            let d = ul - n_rect.x;
            let back = rect.nir_point_from_disparity(n_rect.x, n_rect.y, d).unwrap();
            assert!((back - p_nir).norm() < 1e-9, "{back:?} vs {p_nir:?}");
            let q2 = rect.vis_raw_from_vis_rect(&rig.vis, ul, vl).unwrap();
            assert!((q2 - q).norm() < 1e-6);
        }
        // The convergence offset is removed: disparity near 0 at the convergence distance.
        let d30 = rect.disparity_at_depth(0.3);
        assert!(d30.abs() < 60.0, "disparity at 30 cm = {d30}");
    }
}
