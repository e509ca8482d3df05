//! The per-frame-pair pipeline: raw VIS + NIR mosaics in, fused cube, mask, depth and
//! correspondence out, all on the NIR camera's sensor grid (its active area).
//!
//! Stages: reflectance (dark/white references) -> bilinear demosaicing -> grey images ->
//! rectification of the grey images -> coarse-to-fine cross-spectral disparity ->
//! NIR-to-VIS correspondence -> warp of the VIS cube into the NIR view -> occlusion test ->
//! fused cube (bands sorted by wavelength), validity mask, depth.

use std::time::Instant;

use crate::calib::RigCalibration;
use crate::disparity::{disparity_coarse_to_fine, DisparityField, DisparityParams};
use crate::image::{sample_bilinear, Cube, Plane};
use crate::radiometry::reflectance_from_raw;
use crate::rectify::{remap_bilinear, Rectification};
use crate::sensor::SensorCalibration;

/// Errors that stop a frame or a pipeline from being built; each names what to fix.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PipelineError {
    #[error("{what}: image is {got_w}x{got_h}, expected {want_w}x{want_h} ({hint})")]
    Size {
        what: String,
        got_w: usize,
        got_h: usize,
        want_w: usize,
        want_h: usize,
        hint: &'static str,
    },
    #[error("{0}")]
    Config(String),
}

/// Which camera a fused band comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Camera {
    Vis,
    Nir,
}

/// One band of the fused cube.
#[derive(Clone, Debug, PartialEq)]
pub struct FusedBand {
    pub camera: Camera,
    /// Band index in that camera's mosaic pattern.
    pub index: usize,
    pub wavelength_nm: f64,
    pub fwhm_nm: f64,
}

/// The fused bands of a VIS + NIR unit pair: the selected bands of both, sorted by
/// wavelength (ties keep VIS before NIR and pattern order). The simulator's ground truth
/// and the edge use this one definition.
pub fn fused_bands(vis: &SensorCalibration, nir: &SensorCalibration) -> Vec<FusedBand> {
    let mut out = Vec::new();
    for (camera, cal) in [(Camera::Vis, vis), (Camera::Nir, nir)] {
        for (b, (wl, fwhm)) in cal.band_centres().into_iter().enumerate() {
            if cal.bands[b].selected {
                out.push(FusedBand {
                    camera,
                    index: b,
                    wavelength_nm: wl,
                    fwhm_nm: fwhm,
                });
            }
        }
    }
    out.sort_by(|a, b| a.wavelength_nm.total_cmp(&b.wavelength_nm));
    out
}

/// Dark and white reference frames of both cameras (active-area size, raw DN).
#[derive(Clone, Debug)]
pub struct References {
    pub vis_dark: Vec<u16>,
    pub vis_white: Vec<u16>,
    pub nir_dark: Vec<u16>,
    pub nir_white: Vec<u16>,
}

/// Pipeline settings.
#[derive(Clone, Debug)]
pub struct PipelineConfig {
    /// Working-distance range in metres; sets the disparity search range.
    pub depth_range_m: (f64, f64),
    pub disparity: DisparityParams,
    /// A NIR pixel counts as occluded in the VIS view when another surface point that
    /// lands on the same VIS pixel is nearer by more than this.
    pub occlusion_tolerance_m: f64,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        PipelineConfig {
            depth_range_m: (0.22, 0.40),
            disparity: DisparityParams::default(),
            occlusion_tolerance_m: 0.002,
        }
    }
}

/// Milliseconds spent in each stage for one frame pair.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StageTimings {
    pub stages: Vec<(&'static str, f64)>,
}

impl StageTimings {
    fn lap(&mut self, name: &'static str, t: &mut Instant) {
        let now = Instant::now();
        self.stages.push((name, (now - *t).as_secs_f64() * 1e3));
        *t = now;
    }
    pub fn total_ms(&self) -> f64 {
        self.stages.iter().map(|s| s.1).sum()
    }
}

/// One fused frame on the NIR sensor grid.
#[derive(Clone, Debug)]
pub struct FusedFrame {
    pub width: usize,
    pub height: usize,
    pub bands: Vec<FusedBand>,
    /// Reflectance, BSQ, bands as in `bands`.
    pub cube: Cube,
    /// 255 valid, 0 not.
    pub mask: Vec<u8>,
    /// Depth (z in the NIR camera frame) in metres, NaN where unknown.
    pub depth_m: Vec<f32>,
    /// Per pixel: x, y of the same surface point on the VIS sensor grid, and 1 where it
    /// is estimated visible to the VIS camera, else 0.
    pub correspondence: Vec<f32>,
    /// The rectified disparity field behind `correspondence` and `depth_m`.
    pub disparity: DisparityField,
    pub timings: StageTimings,
}

impl FusedFrame {
    pub fn valid_fraction(&self) -> f64 {
        self.mask.iter().filter(|&&m| m > 0).count() as f64 / self.mask.len().max(1) as f64
    }
}

/// The pipeline for one rig: built once (tables, buffers), then run per frame pair.
pub struct Pipeline {
    vis: SensorCalibration,
    nir: SensorCalibration,
    rig: RigCalibration,
    rect: Rectification,
    refs: References,
    config: PipelineConfig,
    bands: Vec<FusedBand>,
    /// Rectified NIR coordinates of every raw NIR pixel.
    nir_rect_of_raw: Vec<[f32; 2]>,
    vis_remap: Vec<[f32; 2]>,
    nir_remap: Vec<[f32; 2]>,
    vis_refl: Vec<f32>,
    nir_refl: Vec<f32>,
    vis_cube: Cube,
    nir_cube: Cube,
}

fn check_size(what: &str, got: (usize, usize), want: (usize, usize), hint: &'static str) -> Result<(), PipelineError> {
    if got != want {
        return Err(PipelineError::Size {
            what: what.to_string(),
            got_w: got.0,
            got_h: got.1,
            want_w: want.0,
            want_h: want.1,
            hint,
        });
    }
    Ok(())
}

/// Grey image of a cube: the mean of its bands, each first divided by its own mean over
/// the finite pixels (so every band weighs the same). NaN where any band is NaN.
pub fn grey_from_cube(cube: &Cube, dst: &mut Plane) {
    let n = cube.width * cube.height;
    dst.data.iter_mut().for_each(|v| *v = 0.0);
    for b in 0..cube.bands {
        let band = cube.band(b);
        let (s, c) = band
            .iter()
            .filter(|v| v.is_finite())
            .fold((0.0f64, 0usize), |(s, c), &v| (s + v as f64, c + 1));
        let mean = if c > 0 && s > 0.0 { s / c as f64 } else { 1.0 };
        let k = (1.0 / (mean * cube.bands as f64)) as f32;
        for i in 0..n {
            dst.data[i] += band[i] * k;
        }
    }
}

impl Pipeline {
    pub fn new(
        vis: SensorCalibration,
        nir: SensorCalibration,
        rig: RigCalibration,
        refs: References,
        config: PipelineConfig,
    ) -> Result<Self, PipelineError> {
        let vis_size = (vis.filter_area.width, vis.filter_area.height);
        let nir_size = (nir.filter_area.width, nir.filter_area.height);
        check_size(
            "calibration vis",
            (rig.vis.width, rig.vis.height),
            vis_size,
            "calibration and vis sensor file disagree",
        )?;
        check_size(
            "calibration nir",
            (rig.nir.width, rig.nir.height),
            nir_size,
            "calibration and nir sensor file disagree",
        )?;
        for (name, r, size) in [
            ("vis dark reference", &refs.vis_dark, vis_size),
            ("vis white reference", &refs.vis_white, vis_size),
            ("nir dark reference", &refs.nir_dark, nir_size),
            ("nir white reference", &refs.nir_white, nir_size),
        ] {
            if r.len() != size.0 * size.1 {
                return Err(PipelineError::Config(format!(
                    "{name} has {} pixels, the sensor's active area {}x{} needs {}",
                    r.len(),
                    size.0,
                    size.1,
                    size.0 * size.1
                )));
            }
        }
        let (z0, z1) = config.depth_range_m;
        if !(z0 > 0.0 && z1 > z0) {
            return Err(PipelineError::Config(format!(
                "depth range {z0}..{z1} m must be increasing and positive"
            )));
        }
        let rect = Rectification::new(&rig);
        let mut config = config;
        config.disparity.min_disparity = rect.disparity_at_depth(z1);
        config.disparity.max_disparity = rect.disparity_at_depth(z0);
        let mut nir_rect_of_raw = Vec::with_capacity(nir_size.0 * nir_size.1);
        for y in 0..nir_size.1 {
            for x in 0..nir_size.0 {
                let r = rect.nir_rect_from_nir_raw(&rig.nir, x as f64, y as f64);
                nir_rect_of_raw.push([r.x as f32, r.y as f32]);
            }
        }
        let vis_remap = rect.remap_table(&rig.vis, true);
        let nir_remap = rect.remap_table(&rig.nir, false);
        let bands = fused_bands(&vis, &nir);
        Ok(Pipeline {
            vis_cube: Cube::new(vis_size.0, vis_size.1, vis.pattern_len()),
            nir_cube: Cube::new(nir_size.0, nir_size.1, nir.pattern_len()),
            vis_refl: vec![0.0; vis_size.0 * vis_size.1],
            nir_refl: vec![0.0; nir_size.0 * nir_size.1],
            vis,
            nir,
            rig,
            rect,
            refs,
            config,
            bands,
            nir_rect_of_raw,
            vis_remap,
            nir_remap,
        })
    }

    pub fn bands(&self) -> &[FusedBand] {
        &self.bands
    }

    pub fn rectification(&self) -> &Rectification {
        &self.rect
    }

    pub fn calibration(&self) -> &RigCalibration {
        &self.rig
    }

    /// Output size (the NIR active area).
    pub fn size(&self) -> (usize, usize) {
        (self.nir.filter_area.width, self.nir.filter_area.height)
    }

    /// Processes one synchronised frame pair (raw active-area images, DN).
    pub fn process(&mut self, vis_raw: &[u16], nir_raw: &[u16]) -> Result<FusedFrame, PipelineError> {
        let (vw, vh) = (self.vis.filter_area.width, self.vis.filter_area.height);
        let (nw, nh) = (self.nir.filter_area.width, self.nir.filter_area.height);
        if vis_raw.len() != vw * vh || nir_raw.len() != nw * nh {
            return Err(PipelineError::Config(format!(
                "raw frames have {} (vis) and {} (nir) pixels; the sensors' active areas need {} and {}",
                vis_raw.len(),
                nir_raw.len(),
                vw * vh,
                nw * nh
            )));
        }
        let mut timings = StageTimings::default();
        let mut t = Instant::now();
        let vsat = ((1u32 << self.vis.bit_depth) - 1) as u16;
        let nsat = ((1u32 << self.nir.bit_depth) - 1) as u16;
        reflectance_from_raw(
            vis_raw,
            &self.refs.vis_dark,
            &self.refs.vis_white,
            vsat,
            &mut self.vis_refl,
        );
        reflectance_from_raw(
            nir_raw,
            &self.refs.nir_dark,
            &self.refs.nir_white,
            nsat,
            &mut self.nir_refl,
        );
        timings.lap("reflectance", &mut t);
        let (pw, ph) = (self.vis.pattern_width, self.vis.pattern_height);
        crate::demosaic::cube_from_mosaic_ppi_ratio(&self.vis_refl, vw, vh, pw, ph, &mut self.vis_cube);
        let (pw, ph) = (self.nir.pattern_width, self.nir.pattern_height);
        crate::demosaic::cube_from_mosaic_ppi_ratio(&self.nir_refl, nw, nh, pw, ph, &mut self.nir_cube);
        timings.lap("demosaic", &mut t);
        let mut vis_grey = Plane::new(vw, vh);
        let mut nir_grey = Plane::new(nw, nh);
        grey_from_cube(&self.vis_cube, &mut vis_grey);
        grey_from_cube(&self.nir_cube, &mut nir_grey);
        let (rw, rh) = (self.rect.width, self.rect.height);
        let mut vis_rect = Plane::new(rw, rh);
        let mut nir_rect = Plane::new(rw, rh);
        remap_bilinear(&vis_grey.data, vw, vh, &self.vis_remap, &mut vis_rect.data);
        remap_bilinear(&nir_grey.data, nw, nh, &self.nir_remap, &mut nir_rect.data);
        timings.lap("grey+rectify", &mut t);
        let field = disparity_coarse_to_fine(&nir_rect, &vis_rect, &self.config.disparity);
        timings.lap("disparity", &mut t);
        Ok(self.fuse(field, timings, t))
    }

    fn fuse(&self, field: DisparityField, mut timings: StageTimings, mut t: Instant) -> FusedFrame {
        let (nw, nh) = (self.nir.filter_area.width, self.nir.filter_area.height);
        let (vw, vh) = (self.vis.filter_area.width, self.vis.filter_area.height);
        let n = nw * nh;
        let r = self.rig.stereo.rotation();
        let tr = self.rig.stereo.translation();
        let mut depth = vec![f32::NAN; n];
        let mut corr = vec![f32::NAN; 3 * n];
        let mut z_vis = vec![f32::NAN; n];
        for i in 0..n {
            let [ur, v] = self.nir_rect_of_raw[i];
            corr[3 * i + 2] = 0.0;
            let d = field.at(ur as f64, v as f64);
            // Only disparities interpolated between surrounding matches are trusted.
            if !d.is_finite() || field.support_at(ur as f64, v as f64) <= 0.0 {
                continue;
            }
            let (ur, v, d) = (ur as f64, v as f64, d as f64);
            let Some(p) = self.rect.nir_point_from_disparity(ur, v, d) else {
                continue;
            };
            let Some(q) = self.rect.vis_raw_from_vis_rect(&self.rig.vis, ur + d, v) else {
                continue;
            };
            depth[i] = p.z as f32;
            corr[3 * i] = q.x as f32;
            corr[3 * i + 1] = q.y as f32;
            z_vis[i] = (r.transpose() * (p - tr)).z as f32;
        }
        // Occlusion: nearest surface per VIS pixel.
        let mut zbuf = vec![f32::INFINITY; vw * vh];
        let vis_pixel = |qx: f32, qy: f32| -> Option<usize> {
            let (x, y) = (qx.round(), qy.round());
            (x >= 0.0 && y >= 0.0 && (x as usize) < vw && (y as usize) < vh).then(|| y as usize * vw + x as usize)
        };
        for i in 0..n {
            if let Some(j) = vis_pixel(corr[3 * i], corr[3 * i + 1]) {
                zbuf[j] = zbuf[j].min(z_vis[i]);
            }
        }
        let tol = self.config.occlusion_tolerance_m as f32;
        let mut mask = vec![0u8; n];
        for i in 0..n {
            let (qx, qy) = (corr[3 * i], corr[3 * i + 1]);
            let visible = match vis_pixel(qx, qy) {
                Some(j) => {
                    self.rig.vis.contains(qx as f64, qy as f64, 0.0)
                        && z_vis[i] <= zbuf[j] + tol
                        && depth[i].is_finite()
                }
                None => false,
            };
            corr[3 * i + 2] = if visible { 1.0 } else { 0.0 };
            if visible {
                mask[i] = 255;
            }
        }
        timings.lap("correspondence", &mut t);
        // Fused cube.
        let mut cube = Cube::new(nw, nh, self.bands.len());
        for (k, band) in self.bands.iter().enumerate() {
            let out = cube.band_mut(k);
            match band.camera {
                Camera::Nir => out.copy_from_slice(self.nir_cube.band(band.index)),
                Camera::Vis => {
                    let src = self.vis_cube.band(band.index);
                    for i in 0..n {
                        let (qx, qy) = (corr[3 * i], corr[3 * i + 1]);
                        out[i] = if qx.is_finite() {
                            sample_bilinear(src, vw, vh, qx as f64, qy as f64).unwrap_or(f32::NAN)
                        } else {
                            f32::NAN
                        };
                    }
                }
            }
        }
        for i in 0..n {
            if mask[i] != 0 && (0..cube.bands).any(|b| !cube.data[b * n + i].is_finite()) {
                mask[i] = 0;
            }
        }
        timings.lap("warp+fuse", &mut t);
        FusedFrame {
            width: nw,
            height: nh,
            bands: self.bands.clone(),
            cube,
            mask,
            depth_m: depth,
            correspondence: corr,
            disparity: field,
            timings,
        }
    }
}
