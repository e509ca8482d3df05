//! The spectral scene renderer: two toed-in pinhole cameras with lens distortion, a
//! halogen point light beside the lenses, Lambertian surfaces, band integration with each
//! unit's full responses, and a sensor model (shot and read noise, dark offset, fixed
//! pattern noise, 10-bit quantisation).
//!
//! Frames: rig frame with its origin midway between the camera centres, x towards the NIR
//! (right) camera, y down, z forward. Ground truth is on the NIR sensor grid.

use std::path::Path;

use anyhow::Result;
use nalgebra::{Matrix3, Vector3};
use specfuse_core::calib::{rotation_axis_angle, rows, CameraModel, RigCalibration, StereoExtrinsics};
use specfuse_core::pipeline::{fused_bands, Camera, FusedBand};
use specfuse_core::sensor::SensorCalibration;

use crate::rng::Rng;
use crate::scene::{Scene, SceneKind};
use crate::spectra::{self, Chromophores, Spectrum, Tissue, GRID_LEN};
use crate::units;

/// Geometry of one camera in the rig.
#[derive(Clone, Debug)]
pub struct RigCamera {
    pub model: CameraModel,
    pub centre: Vector3<f64>,
    pub rig_from_camera: Matrix3<f64>,
}

impl RigCamera {
    pub fn camera_from_rig(&self, p: Vector3<f64>) -> Vector3<f64> {
        self.rig_from_camera.transpose() * (p - self.centre)
    }
    /// Ray (origin, unit direction) of pixel `(u, v)` in the rig frame.
    pub fn ray(&self, u: f64, v: f64) -> (Vector3<f64>, Vector3<f64>) {
        (self.centre, (self.rig_from_camera * self.model.ray(u, v)).normalize())
    }
}

/// The paper's rig: 75 mm lenses, 5.5 um pixels, 6 cm baseline, toed in to converge at
/// 30 cm, with small assembly tolerances (roll, pitch, focal length, principal point).
pub fn paper_rig() -> (RigCamera, RigCamera) {
    let f = 75e-3 / 5.5e-6;
    let vis = CameraModel {
        width: 2048,
        height: 1088,
        fx: f * 1.0021,
        fy: f * 1.0019,
        cx: 1023.5 + 4.2,
        cy: 543.5 - 2.7,
        dist: [0.21, -1.3, 0.0, 0.0, 0.0],
    };
    let nir = CameraModel {
        width: 2045,
        height: 1085,
        fx: f * 0.9987,
        fy: f * 0.9989,
        cx: 1022.0 - 3.1,
        cy: 542.0 + 1.9,
        dist: [-0.17, 0.9, 0.0, 0.0, 0.0],
    };
    let theta = (0.03f64 / 0.30).atan();
    let vis_r = rotation_axis_angle(Vector3::y(), theta)
        * rotation_axis_angle(Vector3::z(), 0.15f64.to_radians())
        * rotation_axis_angle(Vector3::x(), 0.05f64.to_radians());
    let nir_r = rotation_axis_angle(Vector3::y(), -theta) * rotation_axis_angle(Vector3::x(), -0.08f64.to_radians());
    (
        RigCamera {
            model: vis,
            centre: Vector3::new(-0.03, 0.0, 0.0),
            rig_from_camera: vis_r,
        },
        RigCamera {
            model: nir,
            centre: Vector3::new(0.03, 0.0, 0.0),
            rig_from_camera: nir_r,
        },
    )
}

/// The true calibration of a rig, as `calibration.toml` holds it.
pub fn calibration_of(vis: &RigCamera, nir: &RigCamera, id: &str) -> RigCalibration {
    let r = nir.rig_from_camera.transpose() * vis.rig_from_camera;
    let t = nir.rig_from_camera.transpose() * (vis.centre - nir.centre);
    RigCalibration {
        id: id.to_string(),
        vis: vis.model.clone(),
        nir: nir.model.clone(),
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

/// Where a ray meets the surface.
#[derive(Clone, Copy, Debug)]
pub struct Hit {
    pub point: Vector3<f64>,
    /// Unit normal facing the cameras.
    pub normal: Vector3<f64>,
    /// Surface (material) coordinates, metres.
    pub uv: [f64; 2],
}

/// A material sample: up to four weighted entries of the scene's spectrum table.
#[derive(Clone, Copy, Debug, Default)]
pub struct Mix {
    pub idx: [u32; 4],
    pub w: [f32; 4],
}

/// One vessel of the tissue texture: a sinuous line with a Gaussian profile.
#[derive(Clone, Debug)]
struct Vessel {
    vertical: bool,
    offset: f64,
    amp: f64,
    freq: f64,
    phase: f64,
    width: f64,
    strength: f64,
    sto2: f64,
}

const BLOOD_STEPS: usize = 41;
const BLOOD_MAX: f64 = 0.30;
const STO2_STEPS: usize = 7;
const STO2_MIN: f64 = 0.4;

/// Geometry, materials and spectra of a scene at one frame.
pub struct SceneModel {
    pub scene: Scene,
    spectra: Vec<Spectrum>,
    vessels: Vec<Vessel>,
    mottle: Vec<[f64; 4]>,
    /// Checkerboard scenes: the board, its pixel footprint and its first poses.
    board: Option<crate::checkerboard::Prepared>,
}

impl SceneModel {
    pub fn new(scene: &Scene, data: &Path) -> Result<Self> {
        let mut rng = Rng::new(&[scene.seed, 0x5eed]);
        let (spectra, vessels, mottle) = match scene.kind {
            SceneKind::Colorchecker => {
                let mut s = spectra::colorchecker(data)?;
                // The chart's black surround.
                let frame = s[23].iter().map(|v| v * 0.8).collect();
                s.push(frame);
                (s, vec![], vec![])
            }
            SceneKind::Tissue => {
                let c = Chromophores::load(data)?;
                let mut s = Vec::new();
                for bi in 0..BLOOD_STEPS {
                    for si in 0..STO2_STEPS {
                        s.push(spectra::tissue_reflectance(
                            &c,
                            &Tissue {
                                blood: BLOOD_MAX * bi as f64 / (BLOOD_STEPS - 1) as f64,
                                sto2: STO2_MIN + (1.0 - STO2_MIN) * si as f64 / (STO2_STEPS - 1) as f64,
                                water: 0.7,
                                fat: 0.12,
                                melanin: 0.003,
                                mus500: 22.0,
                                mus_power: 1.25,
                            },
                        ));
                    }
                }
                // Larger vessels, then a capillary network: at 22 um per pixel (5.5 um pixels,
                // 75 mm lens, 30 cm) tissue shows fine vascular texture.
                let mut vessels: Vec<Vessel> = (0..14)
                    .map(|k| Vessel {
                        vertical: k % 3 == 0,
                        offset: (rng.uniform() - 0.5) * 0.045,
                        amp: 0.001 + 0.003 * rng.uniform(),
                        freq: 2.0 * std::f64::consts::PI / (0.01 + 0.03 * rng.uniform()),
                        phase: rng.uniform() * std::f64::consts::TAU,
                        width: 0.00008 + 0.00035 * rng.uniform(),
                        strength: 0.08 + 0.17 * rng.uniform(),
                        sto2: if k % 2 == 0 { 0.95 } else { 0.55 },
                    })
                    .collect();
                vessels.extend((0..40).map(|k| Vessel {
                    vertical: k % 2 == 0,
                    offset: (rng.uniform() - 0.5) * 0.05,
                    amp: 0.0005 + 0.002 * rng.uniform(),
                    freq: 2.0 * std::f64::consts::PI / (0.003 + 0.01 * rng.uniform()),
                    phase: rng.uniform() * std::f64::consts::TAU,
                    width: 0.00002 + 0.00005 * rng.uniform(),
                    strength: 0.05 + 0.15 * rng.uniform(),
                    sto2: 0.6 + 0.35 * rng.uniform(),
                }));
                let mottle = (0..24)
                    .map(|k| {
                        // Half broad mottling (1.5-9.5 mm), half fine (0.15-0.6 mm).
                        let period = if k < 12 {
                            0.0015 + 0.008 * rng.uniform()
                        } else {
                            0.00015 + 0.00045 * rng.uniform()
                        };
                        [
                            2.0 * std::f64::consts::PI / period,
                            rng.uniform() * std::f64::consts::TAU,
                            rng.uniform() * std::f64::consts::TAU,
                            rng.uniform(),
                        ]
                    })
                    .collect();
                (s, vessels, mottle)
            }
            SceneKind::Checkerboard => (crate::checkerboard::spectra(data)?, vec![], vec![]),
        };
        Ok(SceneModel {
            scene: scene.clone(),
            spectra,
            vessels,
            mottle,
            board: (scene.kind == SceneKind::Checkerboard).then(|| crate::checkerboard::Prepared::new(scene)),
        })
    }

    pub fn spectra(&self) -> &[Spectrum] {
        &self.spectra
    }

    /// The board of a checkerboard scene.
    pub fn board(&self) -> Option<&crate::checkerboard::Prepared> {
        self.board.as_ref()
    }

    fn board_pose(&self, frame: u64) -> (Vector3<f64>, Matrix3<f64>) {
        if let Some(b) = &self.board {
            return b.pose(&self.scene, frame);
        }
        let s = &self.scene;
        let k = frame as f64;
        let m = &s.motion.translate_mm_per_frame;
        let centre = Vector3::new(m[0], m[1], m[2]) * 1e-3 * k + Vector3::new(0.0, 0.0, s.distance_m);
        let r = rotation_axis_angle(Vector3::x(), s.tilt_x_deg.to_radians())
            * rotation_axis_angle(Vector3::y(), s.tilt_y_deg.to_radians())
            * rotation_axis_angle(Vector3::z(), (s.motion.rotate_deg_per_frame * k).to_radians());
        (centre, r)
    }

    /// Tissue height (metres, towards the rig is negative z) at surface coordinates.
    fn tissue_height(&self, u: f64, v: f64, frame: u64) -> (f64, f64, f64) {
        let tau = 2.0 * std::f64::consts::PI;
        let breathe = 1.0 + self.scene.motion.rotate_deg_per_frame * frame as f64;
        let (a1, l1x, l1y) = (0.0006 * breathe, 0.022, 0.017);
        let (a2, l2) = (0.0004, 0.035);
        let (s1x, c1y) = ((tau * u / l1x + 0.3).sin(), (tau * v / l1y).cos());
        let s2 = (tau * (u + v) / l2).sin();
        let h = a1 * s1x * c1y + a2 * s2;
        let hu = a1 * (tau / l1x) * (tau * u / l1x + 0.3).cos() * c1y + a2 * (tau / l2) * (tau * (u + v) / l2).cos();
        let hv = -a1 * s1x * (tau / l1y) * (tau * v / l1y).sin() + a2 * (tau / l2) * (tau * (u + v) / l2).cos();
        (h, hu, hv)
    }

    /// Intersects a ray (rig frame, unit direction) with the surface at `frame`.
    pub fn intersect(&self, o: Vector3<f64>, d: Vector3<f64>, frame: u64) -> Option<Hit> {
        match self.scene.kind {
            SceneKind::Colorchecker | SceneKind::Checkerboard => {
                let (c, r) = self.board_pose(frame);
                let n = r * Vector3::z();
                let denom = n.dot(&d);
                if denom.abs() < 1e-9 {
                    return None;
                }
                let t = n.dot(&(c - o)) / denom;
                if t <= 0.0 {
                    return None;
                }
                let p = o + d * t;
                let local = r.transpose() * (p - c);
                let normal = if denom > 0.0 { -n } else { n };
                Some(Hit {
                    point: p,
                    normal,
                    uv: [local.x, local.y],
                })
            }
            SceneKind::Tissue => {
                // z = z0 + tilt + h(u, v): surface coordinates move with the tissue.
                let (c, _) = self.board_pose(frame);
                let (tx, ty) = (
                    self.scene.tilt_y_deg.to_radians().tan(),
                    self.scene.tilt_x_deg.to_radians().tan(),
                );
                let surf = |x: f64, y: f64| {
                    let (u, v) = (x - c.x, y - c.y);
                    let (h, hu, hv) = self.tissue_height(u, v, frame);
                    (c.z + tx * u + ty * v + h, tx + hu, ty + hv)
                };
                let mut t = (c.z - o.z) / d.z;
                for _ in 0..40 {
                    let p = o + d * t;
                    let (z, _, _) = surf(p.x, p.y);
                    let (_, gx, gy) = surf(p.x, p.y);
                    // Newton step on g(t) = o.z + t d.z - z(x(t), y(t)).
                    let g = p.z - z;
                    let dg = d.z - gx * d.x - gy * d.y;
                    let step = g / dg;
                    t -= step;
                    if step.abs() < 1e-12 {
                        break;
                    }
                }
                let p = o + d * t;
                let (z, gx, gy) = surf(p.x, p.y);
                if (p.z - z).abs() > 1e-9 || t <= 0.0 {
                    return None;
                }
                let normal = Vector3::new(gx, gy, -1.0).normalize();
                Some(Hit {
                    point: p,
                    normal,
                    uv: [p.x - c.x, p.y - c.y],
                })
            }
        }
    }

    /// The material at surface coordinates.
    pub fn material(&self, uv: [f64; 2]) -> Mix {
        match self.scene.kind {
            SceneKind::Colorchecker => {
                let (pitch, size) = (0.0066, 0.0056);
                let (gx, gy) = (uv[0] / pitch + 3.0, uv[1] / pitch + 2.0);
                let (ix, iy) = (gx.floor(), gy.floor());
                let inside = (0.0..6.0).contains(&ix) && (0.0..4.0).contains(&iy);
                let margin = (pitch - size) / 2.0 / pitch;
                let (fx, fy) = (gx - ix, gy - iy);
                let on_patch = inside && fx >= margin && fx < 1.0 - margin && fy >= margin && fy < 1.0 - margin;
                let idx = if on_patch { (iy as u32) * 6 + ix as u32 } else { 24 };
                Mix {
                    idx: [idx, 0, 0, 0],
                    w: [1.0, 0.0, 0.0, 0.0],
                }
            }
            SceneKind::Checkerboard => {
                let b = self.board.as_ref().expect("checkerboard scenes have a board");
                crate::checkerboard::material(&b.spec, uv, b.footprint_m)
            }
            SceneKind::Tissue => {
                let (u, v) = (uv[0], uv[1]);
                let mut mottle = 0.0;
                for m in &self.mottle {
                    mottle += m[3] * (m[0] * (u * m[1].cos() + v * m[1].sin()) + m[2]).sin();
                }
                let mut blood = 0.02 + 0.004 * mottle;
                let mut sto2 = 0.78 + 0.02 * mottle;
                for ves in &self.vessels {
                    let (a, b) = if ves.vertical { (v, u) } else { (u, v) };
                    let centre = ves.offset + ves.amp * (ves.freq * a + ves.phase).sin();
                    let slope = ves.amp * ves.freq * (ves.freq * a + ves.phase).cos();
                    let dist = (b - centre) / (1.0 + slope * slope).sqrt();
                    let g = (-(dist / ves.width).powi(2)).exp();
                    blood += ves.strength * g;
                    sto2 += (ves.sto2 - sto2) * g;
                }
                let bf = (blood.clamp(0.0, BLOOD_MAX) / BLOOD_MAX) * (BLOOD_STEPS - 1) as f64;
                let sf = ((sto2.clamp(STO2_MIN, 1.0) - STO2_MIN) / (1.0 - STO2_MIN)) * (STO2_STEPS - 1) as f64;
                let (b0, s0) = (
                    (bf.floor() as usize).min(BLOOD_STEPS - 2),
                    (sf.floor() as usize).min(STO2_STEPS - 2),
                );
                let (wb, ws) = ((bf - b0 as f64) as f32, (sf - s0 as f64) as f32);
                let id = |b: usize, s: usize| (b * STO2_STEPS + s) as u32;
                Mix {
                    idx: [id(b0, s0), id(b0 + 1, s0), id(b0, s0 + 1), id(b0 + 1, s0 + 1)],
                    w: [(1.0 - wb) * (1.0 - ws), wb * (1.0 - ws), (1.0 - wb) * ws, wb * ws],
                }
            }
        }
    }
}

/// Band-integrated values of every scene spectrum for one camera unit.
pub struct UnitBands {
    pub cal: SensorCalibration,
    /// `value[spectrum * bands + band]` = integral(R L S_b) / integral(L S_b).
    pub value: Vec<f32>,
    /// integral(L S_b) per band (relative units).
    pub white_integral: Vec<f64>,
}

impl UnitBands {
    pub fn new(cal: SensorCalibration, illuminant: &Spectrum, spectra: &[Spectrum]) -> Self {
        let resp = units::band_responses(&cal);
        let nb = resp.len();
        let white_integral: Vec<f64> = resp
            .iter()
            .map(|s| (0..GRID_LEN).map(|i| illuminant[i] * s[i]).sum::<f64>())
            .collect();
        let mut value = Vec::with_capacity(spectra.len() * nb);
        for r in spectra {
            for b in 0..nb {
                let num: f64 = (0..GRID_LEN).map(|i| r[i] * illuminant[i] * resp[b][i]).sum();
                value.push((num / white_integral[b].max(1e-300)) as f32);
            }
        }
        UnitBands {
            cal,
            value,
            white_integral,
        }
    }

    #[inline]
    pub fn band_value(&self, mix: &Mix, band: usize) -> f32 {
        let nb = self.white_integral.len();
        let mut v = 0.0;
        for k in 0..4 {
            if mix.w[k] != 0.0 {
                v += mix.w[k] * self.value[mix.idx[k] as usize * nb + band];
            }
        }
        v
    }
}

/// A complete simulated rig looking at one scene.
pub struct Simulator {
    pub model: SceneModel,
    pub vis_cam: RigCamera,
    pub nir_cam: RigCamera,
    pub vis: UnitBands,
    pub nir: UnitBands,
    pub light: Vector3<f64>,
    /// Electrons per unit (irradiance x white integral) for each camera.
    vis_gain_e: f64,
    nir_gain_e: f64,
    fused: Vec<FusedBand>,
}

/// Raw frames of one camera, active area, DN.
pub struct RawFrame {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u16>,
}

/// Ground truth of one frame on the NIR sensor grid.
pub struct GroundTruth {
    pub width: usize,
    pub height: usize,
    pub bands: Vec<FusedBand>,
    /// BSQ, bands sorted by wavelength.
    pub fused: Vec<f32>,
    pub depth_m: Vec<f32>,
    /// x, y on the VIS sensor grid and visibility (1/0), interleaved.
    pub flow: Vec<f32>,
}

/// Splits `rows` rows of `row_len` items across the machine's cores.
fn par_rows<T: Send>(out: &mut [T], row_len: usize, f: impl Fn(usize, &mut [T]) + Sync) {
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
        .clamp(1, 8);
    let rows = out.len() / row_len;
    let per = rows.div_ceil(threads);
    std::thread::scope(|s| {
        for (c, chunk) in out.chunks_mut(per * row_len).enumerate() {
            let f = &f;
            s.spawn(move || {
                for (k, row) in chunk.chunks_mut(row_len).enumerate() {
                    f(c * per + k, row);
                }
            });
        }
    });
}

impl Simulator {
    pub fn new(scene: &Scene, data: &Path) -> Result<Self> {
        scene.validate()?;
        let model = SceneModel::new(scene, data)?;
        let illum = spectra::blackbody(scene.illuminant_kelvin);
        let vis = UnitBands::new(units::vis_unit(data)?, &illum, model.spectra());
        let nir = UnitBands::new(units::nir_unit(data)?, &illum, model.spectra());
        let (vis_cam, nir_cam) = paper_rig();
        let fused = fused_bands(&vis.cal, &nir.cal);
        let mut sim = Simulator {
            model,
            vis_cam,
            nir_cam,
            vis,
            nir,
            light: Vector3::new(0.0, -0.015, 0.0),
            vis_gain_e: 1.0,
            nir_gain_e: 1.0,
            fused,
        };
        // Exposure: the brightest band of the white reference at the image centre reaches
        // `white_level` of full well.
        for camera in [Camera::Vis, Camera::Nir] {
            let (cam, unit) = sim.camera(camera);
            let (u, v) = (
                (cam.model.width as f64 - 1.0) / 2.0,
                (cam.model.height as f64 - 1.0) / 2.0,
            );
            let e = sim.white_irradiance(cam, u, v);
            let wmax = unit.white_integral.iter().cloned().fold(0.0, f64::max);
            let g = scene.white_level * unit.cal.full_well_capacity_e / (e * wmax);
            match camera {
                Camera::Vis => sim.vis_gain_e = g,
                Camera::Nir => sim.nir_gain_e = g,
            }
        }
        Ok(sim)
    }

    fn camera(&self, c: Camera) -> (&RigCamera, &UnitBands) {
        match c {
            Camera::Vis => (&self.vis_cam, &self.vis),
            Camera::Nir => (&self.nir_cam, &self.nir),
        }
    }

    pub fn fused_bands(&self) -> &[FusedBand] {
        &self.fused
    }

    /// The true calibration, with the lenses' per-band focal scales where the scene has chromatic
    /// magnification (`Scene::chromatic_focal_per_nm`; not for checkerboard sets, whose per-band
    /// focal lengths are what `calibrate --per-band` is to find).
    pub fn calibration(&self) -> RigCalibration {
        let mut c = calibration_of(
            &self.vis_cam,
            &self.nir_cam,
            &format!("hil-sim-true-{}", self.model.scene.name),
        );
        if self.model.scene.chromatic_focal_per_nm != 0.0 {
            c.vis_band_focal_scales = crate::checkerboard::focal_scales(&self.model.scene, &self.vis.cal);
            c.nir_band_focal_scales = crate::checkerboard::focal_scales(&self.model.scene, &self.nir.cal);
        }
        c
    }

    /// Relative irradiance at a surface point from the point light (cosine / r^2).
    pub(crate) fn irradiance(&self, p: Vector3<f64>, n: Vector3<f64>) -> f64 {
        let l = self.light - p;
        let r2 = l.norm_squared();
        (n.dot(&l) / r2.sqrt()).max(0.0) / r2
    }

    /// Irradiance on the white reference tile (a plane facing the rig at the scene's
    /// distance) where pixel `(u, v)` of `cam` sees it.
    pub(crate) fn white_irradiance(&self, cam: &RigCamera, u: f64, v: f64) -> f64 {
        let (o, d) = cam.ray(u, v);
        let t = (self.model.scene.distance_m - o.z) / d.z;
        self.irradiance(o + d * t, Vector3::new(0.0, 0.0, -1.0))
    }

    fn fixed_pattern(&self, c: Camera, n: usize) -> (Vec<f32>, Vec<f32>) {
        let noise = &self.model.scene.noise;
        let mut rng = Rng::new(&[self.model.scene.seed, 0xF1ED, c as u64]);
        let dsnu = (0..n).map(|_| (noise.dsnu_dn * rng.normal()) as f32).collect();
        let prnu = (0..n).map(|_| (1.0 + noise.prnu * rng.normal()) as f32).collect();
        (dsnu, prnu)
    }

    /// Mean signal in electrons (before fixed-pattern and noise) of every pixel.
    fn signal_e(&self, c: Camera, what: Exposure) -> Vec<f32> {
        let (cam, unit) = self.camera(c);
        let (w, h) = (cam.model.width, cam.model.height);
        let gain = match c {
            Camera::Vis => self.vis_gain_e,
            Camera::Nir => self.nir_gain_e,
        };
        let mut out = vec![0f32; w * h];
        let scale = crate::checkerboard::focal_scales(&self.model.scene, &unit.cal);
        par_rows(&mut out, w, |y, row| {
            for (x, o) in row.iter_mut().enumerate() {
                let band = unit.cal.band_at(x, y);
                let wi = unit.white_integral[band] * gain;
                *o = match what {
                    Exposure::Dark => 0.0,
                    Exposure::White => (self.white_irradiance(cam, x as f64, y as f64) * wi) as f32,
                    Exposure::Scene(frame) => {
                        let (u, v) = crate::checkerboard::scaled_pixel(&cam.model, scale[band], x as f64, y as f64);
                        let (o, d) = cam.ray(u, v);
                        match self.model.intersect(o, d, frame) {
                            Some(hit) => {
                                let mix = self.model.material(hit.uv);
                                (self.irradiance(hit.point, hit.normal) * wi) as f32 * unit.band_value(&mix, band)
                            }
                            None => 0.0,
                        }
                    }
                };
            }
        });
        out
    }

    /// Converts mean signal to DN with noise; `averaged` frames are averaged (references).
    fn digitise(&self, c: Camera, signal: &[f32], stream: u64, averaged: u32) -> Vec<u16> {
        self.digitise_with_gain(c, signal, stream, averaged, 1.0)
    }

    /// [`Self::digitise`] with an analog gain (linear factor on DN per electron; 1.0 is the nominal).
    fn digitise_with_gain(&self, c: Camera, signal: &[f32], stream: u64, averaged: u32, gain: f64) -> Vec<u16> {
        let (cam, unit) = self.camera(c);
        let noise = &self.model.scene.noise;
        let n = signal.len();
        let (dsnu, prnu) = self.fixed_pattern(c, n);
        let maxdn = ((1u32 << unit.cal.bit_depth) - 1) as f64;
        let dn_per_e = maxdn / unit.cal.full_well_capacity_e * gain;
        let w = cam.model.width;
        let mut out = vec![0u16; n];
        let seed = self.model.scene.seed;
        let read2 = noise.read_noise_e * noise.read_noise_e;
        let avg = averaged.max(1) as f64;
        par_rows(&mut out, w, |y, row| {
            let mut rng = Rng::new(&[seed, stream, c as u64, y as u64]);
            for (x, o) in row.iter_mut().enumerate() {
                let i = y * w + x;
                let s = (signal[i] * prnu[i]) as f64;
                let e = s + ((s.max(0.0) + read2) / avg).sqrt() * rng.normal();
                let dn = noise.dark_offset_dn + dsnu[i] as f64 + e * dn_per_e;
                *o = dn.round().clamp(0.0, maxdn) as u16;
            }
        });
        out
    }

    /// Raw frame `frame` (0-based) of one camera at the nominal settings
    /// ([`crate::output::EXPOSURE_US`], [`crate::output::GAIN_DB`]).
    pub fn raw_frame(&self, c: Camera, frame: u64) -> RawFrame {
        self.raw_frame_at(c, frame, crate::output::EXPOSURE_US, crate::output::GAIN_DB)
    }

    /// Raw frame `frame` of one camera exposed for `exposure_us` at `gain_db`: the signal in electrons
    /// scales with the exposure (shot noise follows it), the gain scales DN per electron (offsets and
    /// fixed-pattern noise do not). At the nominal settings this is exactly [`Self::raw_frame`].
    pub fn raw_frame_at(&self, c: Camera, frame: u64, exposure_us: f64, gain_db: f64) -> RawFrame {
        let (cam, _) = self.camera(c);
        let mut s = self.signal_e(c, Exposure::Scene(frame));
        let t = exposure_us / crate::output::EXPOSURE_US;
        if t != 1.0 {
            s.iter_mut().for_each(|v| *v = (*v as f64 * t) as f32);
        }
        let g = 10f64.powf((gain_db - crate::output::GAIN_DB) / 20.0);
        RawFrame {
            width: cam.model.width,
            height: cam.model.height,
            data: self.digitise_with_gain(c, &s, 1000 + frame, 1, g),
        }
    }

    /// Dark and white references of one camera (averages of `reference_frames` frames).
    pub fn references(&self, c: Camera) -> (RawFrame, RawFrame) {
        let (cam, _) = self.camera(c);
        let k = self.model.scene.noise.reference_frames;
        let dark = self.digitise(c, &self.signal_e(c, Exposure::Dark), 1, k);
        let white = self.digitise(c, &self.signal_e(c, Exposure::White), 2, k);
        let (w, h) = (cam.model.width, cam.model.height);
        (
            RawFrame {
                width: w,
                height: h,
                data: dark,
            },
            RawFrame {
                width: w,
                height: h,
                data: white,
            },
        )
    }

    /// Both cameras' dark and white references in the form the pipeline takes.
    pub fn pipeline_references(&self) -> specfuse_core::pipeline::References {
        let (vis_dark, vis_white) = self.references(Camera::Vis);
        let (nir_dark, nir_white) = self.references(Camera::Nir);
        specfuse_core::pipeline::References {
            vis_dark: vis_dark.data,
            vis_white: vis_white.data,
            nir_dark: nir_dark.data,
            nir_white: nir_white.data,
            // Frames and references share one exposure in the simulator.
            vis_white_exposure_us: None,
            nir_white_exposure_us: None,
        }
    }

    /// Ground truth of frame `frame` on the NIR grid.
    pub fn ground_truth(&self, frame: u64) -> GroundTruth {
        let (w, h) = (self.nir_cam.model.width, self.nir_cam.model.height);
        let n = w * h;
        let nb = self.fused.len();
        // Per pixel: [bands..., depth, qx, qy, visible]
        let stride = nb + 4;
        let mut px = vec![f32::NAN; n * stride];
        par_rows(&mut px, w * stride, |y, row| {
            for x in 0..w {
                let cell = &mut row[x * stride..(x + 1) * stride];
                let (o, d) = self.nir_cam.ray(x as f64, y as f64);
                let Some(hit) = self.model.intersect(o, d, frame) else {
                    cell[nb + 3] = 0.0;
                    continue;
                };
                let mix = self.model.material(hit.uv);
                let e = self.irradiance(hit.point, hit.normal);
                let e_nir = self.white_irradiance(&self.nir_cam, x as f64, y as f64);
                let pv = self.vis_cam.camera_from_rig(hit.point);
                let q = self.vis_cam.model.project(pv);
                let e_vis = q.map(|q| self.white_irradiance(&self.vis_cam, q.x, q.y));
                for (k, band) in self.fused.iter().enumerate() {
                    cell[k] = match band.camera {
                        Camera::Nir => (e / e_nir) as f32 * self.nir.band_value(&mix, band.index),
                        Camera::Vis => match e_vis {
                            Some(ev) => (e / ev) as f32 * self.vis.band_value(&mix, band.index),
                            None => f32::NAN,
                        },
                    };
                }
                cell[nb] = self.nir_cam.camera_from_rig(hit.point).z as f32;
                let mut visible = 0.0;
                if let Some(q) = q {
                    cell[nb + 1] = q.x as f32;
                    cell[nb + 2] = q.y as f32;
                    if self.vis_cam.model.contains(q.x, q.y, 0.0) {
                        let (vo, vd) = self.vis_cam.ray(q.x, q.y);
                        if let Some(vh) = self.model.intersect(vo, vd, frame) {
                            if (vh.point - hit.point).norm() < 1e-6 {
                                visible = 1.0;
                            }
                        }
                    }
                }
                cell[nb + 3] = visible;
            }
        });
        let mut fused = vec![0f32; nb * n];
        let mut depth = vec![0f32; n];
        let mut flow = vec![0f32; 3 * n];
        for i in 0..n {
            let cell = &px[i * stride..(i + 1) * stride];
            for k in 0..nb {
                fused[k * n + i] = cell[k];
            }
            depth[i] = cell[nb];
            flow[3 * i] = cell[nb + 1];
            flow[3 * i + 1] = cell[nb + 2];
            flow[3 * i + 2] = cell[nb + 3];
        }
        GroundTruth {
            width: w,
            height: h,
            bands: self.fused.clone(),
            fused,
            depth_m: depth,
            flow,
        }
    }
}

#[derive(Clone, Copy)]
enum Exposure {
    Dark,
    White,
    Scene(u64),
}
