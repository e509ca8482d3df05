//! Camera models and the stereo rig calibration (`calibration.toml`).
//!
//! Conventions:
//! - Pixel centres are at integer coordinates; `(0, 0)` is the centre of the top-left
//!   pixel of the camera's active area (the image the pipeline receives).
//! - Camera frame: x right, y down, z forward (optical axis).
//! - Distortion is OpenCV's model with coefficients `[k1, k2, p1, p2, k3]` applied to
//!   normalised coordinates.
//! - Stereo extrinsics map VIS (left) camera coordinates to NIR (right) camera coordinates:
//!   `x_nir = rotation_nir_from_vis * x_vis + translation_nir_from_vis_m`.

use nalgebra::{Matrix3, Vector2, Vector3};
use serde::{Deserialize, Serialize};

/// Pinhole camera with OpenCV radial-tangential distortion.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraModel {
    pub width: usize,
    pub height: usize,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// `[k1, k2, p1, p2, k3]`
    pub dist: [f64; 5],
}

impl CameraModel {
    /// Distorts normalised coordinates.
    pub fn distort(&self, p: Vector2<f64>) -> Vector2<f64> {
        let [k1, k2, p1, p2, k3] = self.dist;
        let (x, y) = (p.x, p.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        Vector2::new(
            x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
        )
    }

    /// Inverts [`Self::distort`] by fixed-point iteration (converges for the mild
    /// distortion of measurement lenses).
    pub fn undistort(&self, d: Vector2<f64>) -> Vector2<f64> {
        if self.dist.iter().all(|&c| c == 0.0) {
            return d;
        }
        let mut p = d;
        for _ in 0..20 {
            let e = self.distort(p) - d;
            p -= e;
            if e.norm_squared() < 1e-24 {
                break;
            }
        }
        p
    }

    /// Projects a point in camera coordinates to pixel coordinates (None behind the camera).
    pub fn project(&self, x: Vector3<f64>) -> Option<Vector2<f64>> {
        if x.z <= 1e-12 {
            return None;
        }
        let d = self.distort(Vector2::new(x.x / x.z, x.y / x.z));
        Some(Vector2::new(self.fx * d.x + self.cx, self.fy * d.y + self.cy))
    }

    /// The viewing ray of pixel `(u, v)` as a direction with z = 1.
    pub fn ray(&self, u: f64, v: f64) -> Vector3<f64> {
        let n = self.undistort(Vector2::new((u - self.cx) / self.fx, (v - self.cy) / self.fy));
        Vector3::new(n.x, n.y, 1.0)
    }

    /// True if `(u, v)` lies inside the image with `margin` pixels to spare.
    pub fn contains(&self, u: f64, v: f64, margin: f64) -> bool {
        u >= margin && v >= margin && u <= self.width as f64 - 1.0 - margin && v <= self.height as f64 - 1.0 - margin
    }
}

/// Stereo extrinsics, VIS (left) to NIR (right).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StereoExtrinsics {
    /// Row-major 3x3 rotation.
    pub rotation_nir_from_vis: [[f64; 3]; 3],
    pub translation_nir_from_vis_m: [f64; 3],
}

impl StereoExtrinsics {
    pub fn rotation(&self) -> Matrix3<f64> {
        let r = &self.rotation_nir_from_vis;
        Matrix3::new(
            r[0][0], r[0][1], r[0][2], r[1][0], r[1][1], r[1][2], r[2][0], r[2][1], r[2][2],
        )
    }
    pub fn translation(&self) -> Vector3<f64> {
        Vector3::from(self.translation_nir_from_vis_m)
    }
    pub fn baseline_m(&self) -> f64 {
        self.translation().norm()
    }
}

/// The rig calibration the pipeline loads (`calibration.toml`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RigCalibration {
    /// Identifies this calibration in streams and recordings.
    pub id: String,
    pub vis: CameraModel,
    pub nir: CameraModel,
    pub stereo: StereoExtrinsics,
    /// Per band of the VIS mosaic (sensor band index order), its focal length over the camera's:
    /// the lens's chromatic magnification from per-band calibration (`calibrate --per-band`). The
    /// pipeline registers each band to the camera's model with it
    /// ([`crate::rectify::BandRegistration`]). Empty: every band 1.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub vis_band_focal_scales: Vec<f64>,
    /// The same for the NIR mosaic.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub nir_band_focal_scales: Vec<f64>,
    /// Per band of the VIS mosaic, its own lens distortion `[k1, k2, p1, p2, k3]` (the
    /// principal point and tangential terms are the camera's), from `calibrate --per-band
    /// --per-band-distortion`; one entry per `vis_band_focal_scales` entry. Empty: every band
    /// has the camera's distortion.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub vis_band_dist: Vec<[f64; 5]>,
    /// The same for the NIR mosaic.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub nir_band_dist: Vec<[f64; 5]>,
}

/// Error loading a rig calibration.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CalibError {
    #[error("calibration TOML: {0}")]
    Toml(String),
    #[error("calibration field {field}: {what}")]
    Field { field: &'static str, what: String },
}

impl RigCalibration {
    pub fn from_toml(text: &str) -> Result<Self, CalibError> {
        let c: RigCalibration = toml::from_str(text).map_err(|e| CalibError::Toml(e.to_string()))?;
        c.validate()?;
        Ok(c)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("calibration serialises")
    }

    pub fn validate(&self) -> Result<(), CalibError> {
        for (field, cam) in [("vis", &self.vis), ("nir", &self.nir)] {
            let ok = cam.fx.is_finite()
                && cam.fy.is_finite()
                && cam.fx > 0.0
                && cam.fy > 0.0
                && cam.cx.is_finite()
                && cam.cy.is_finite()
                && cam.width > 0
                && cam.height > 0
                && cam.dist.iter().all(|d| d.is_finite());
            if !ok {
                return Err(CalibError::Field {
                    field,
                    what: "intrinsics must be finite with fx, fy > 0 and a non-empty image size".into(),
                });
            }
        }
        for (field, scales) in [
            ("vis_band_focal_scales", &self.vis_band_focal_scales),
            ("nir_band_focal_scales", &self.nir_band_focal_scales),
        ] {
            if let Some(bad) = scales.iter().find(|s| !(0.8..=1.25).contains(*s)) {
                return Err(CalibError::Field {
                    field,
                    what: format!(
                        "{bad} is not a plausible focal-length ratio (0.8..1.25); re-run `calibrate --per-band`"
                    ),
                });
            }
        }
        for (field, dists, scales) in [
            ("vis_band_dist", &self.vis_band_dist, &self.vis_band_focal_scales),
            ("nir_band_dist", &self.nir_band_dist, &self.nir_band_focal_scales),
        ] {
            if dists.is_empty() {
                continue;
            }
            if dists.len() != scales.len() {
                return Err(CalibError::Field {
                    field,
                    what: format!(
                        "{} bands, but the focal scales have {}: one distortion per band scale; re-run `calibrate --per-band`",
                        dists.len(),
                        scales.len()
                    ),
                });
            }
            if let Some(bad) = dists.iter().find(|d| !d.iter().all(|c| c.is_finite() && c.abs() < 1e3)) {
                return Err(CalibError::Field {
                    field,
                    what: format!("{bad:?} is not a usable distortion (finite, |c| < 1000)"),
                });
            }
        }
        let r = self.stereo.rotation();
        let orth = (r.transpose() * r - Matrix3::identity()).norm();
        if !orth.is_finite() || orth > 1e-6 || (r.determinant() - 1.0).abs() > 1e-6 {
            return Err(CalibError::Field {
                field: "stereo.rotation_nir_from_vis",
                what: format!("not a rotation matrix (|R^T R - I| = {orth:.2e}); re-run calibration"),
            });
        }
        let b = self.stereo.baseline_m();
        if !(1e-3..=10.0).contains(&b) {
            return Err(CalibError::Field {
                field: "stereo.translation_nir_from_vis_m",
                what: format!("baseline {b} m is implausible"),
            });
        }
        Ok(())
    }
}

/// Rotation about an axis by `angle` radians (Rodrigues).
pub fn rotation_axis_angle(axis: Vector3<f64>, angle: f64) -> Matrix3<f64> {
    *nalgebra::Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(axis), angle).matrix()
}

/// Converts a nalgebra matrix to the row-major array stored in TOML.
pub fn rows(m: &Matrix3<f64>) -> [[f64; 3]; 3] {
    [
        [m[(0, 0)], m[(0, 1)], m[(0, 2)]],
        [m[(1, 0)], m[(1, 1)], m[(1, 2)]],
        [m[(2, 0)], m[(2, 1)], m[(2, 2)]],
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam() -> CameraModel {
        CameraModel {
            width: 2045,
            height: 1085,
            fx: 13636.0,
            fy: 13640.0,
            cx: 1022.0,
            cy: 542.0,
            dist: [0.3, -2.0, 1e-3, -5e-4, 10.0],
        }
    }

    #[test]
    fn undistort_inverts_distort_over_the_image() {
        let c = cam();
        for &(u, v) in &[(0.0, 0.0), (2044.0, 1084.0), (1022.0, 542.0), (100.0, 900.0)] {
            let r = c.ray(u, v);
            let p = c.project(r * 0.3).unwrap();
            assert!((p.x - u).abs() < 1e-6 && (p.y - v).abs() < 1e-6, "{u},{v} -> {p:?}");
        }
    }

    #[test]
    fn toml_roundtrip_and_validation() {
        let rig = RigCalibration {
            id: "test".into(),
            vis: cam(),
            nir: cam(),
            stereo: StereoExtrinsics {
                rotation_nir_from_vis: rows(&rotation_axis_angle(Vector3::y(), 0.2)),
                translation_nir_from_vis_m: [-0.06, 0.0, 0.006],
            },
            vis_band_focal_scales: vec![0.99, 1.0, 1.01],
            nir_band_focal_scales: Vec::new(),
            vis_band_dist: Vec::new(),
            nir_band_dist: Vec::new(),
        };
        let back = RigCalibration::from_toml(&rig.to_toml()).unwrap();
        let mut bad = rig.clone();
        bad.vis_band_focal_scales[1] = f64::NAN;
        assert!(format!("{}", bad.validate().unwrap_err()).contains("vis_band_focal_scales"));
        assert_eq!(back, rig);
        // Per-band distortion: one per band scale, finite; it round-trips.
        let mut with_dist = rig.clone();
        with_dist.vis_band_dist = vec![[-0.1, 0.02, 0.0, 0.0, 0.0]; 3];
        assert_eq!(RigCalibration::from_toml(&with_dist.to_toml()).unwrap(), with_dist);
        let mut bad = with_dist.clone();
        bad.vis_band_dist.pop();
        assert!(format!("{}", bad.validate().unwrap_err()).contains("vis_band_dist"));
        bad.vis_band_dist = vec![[f64::INFINITY, 0.0, 0.0, 0.0, 0.0]; 3];
        assert!(format!("{}", bad.validate().unwrap_err()).contains("vis_band_dist"));
        let mut bad = rig.clone();
        bad.stereo.rotation_nir_from_vis[0][0] = 2.0;
        assert!(bad
            .validate()
            .unwrap_err()
            .to_string()
            .contains("rotation_nir_from_vis"));
        assert!(RigCalibration::from_toml("id = 3")
            .unwrap_err()
            .to_string()
            .contains("calibration TOML"));
    }
}
