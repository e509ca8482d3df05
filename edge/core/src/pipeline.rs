//! The per-frame-pair pipeline: raw VIS + NIR mosaics in, fused cube, mask, depth and
//! correspondence out, all on the NIR camera's sensor grid (its active area).
//!
//! Stages: reflectance (dark/white references) -> demosaicing -> per-band registration (when the
//! calibration has band focal scales, [`crate::rectify::BandRegistration`]) -> grey images ->
//! rectification of the grey images -> coarse-to-fine cross-spectral disparity in both
//! directions (left-right check) ->
//! NIR-to-VIS correspondence -> warp of the VIS cube into the NIR view -> occlusion test ->
//! fused cube (bands sorted by wavelength), validity mask, depth.

use std::time::Instant;

use crate::calib::RigCalibration;
use crate::disparity::{ClassicDisparity, DisparityField, DisparityMethod, DisparityParams};
use crate::image::{Cube, Plane};
use crate::rectify::{remap_bilinear, BandRegistration, Rectification};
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
    #[error("disparity method {method}: {message}")]
    Disparity { method: String, message: String },
    #[error("{0}")]
    Demosaic(String),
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

/// Dark and white reference frames of both cameras (active-area size, raw DN), with the
/// white references' exposure times where known (frames of another exposure are then
/// scaled, see [`crate::reference::reflectance_scaled`]).
#[derive(Clone, Debug)]
pub struct References {
    pub vis_dark: Vec<u16>,
    pub vis_white: Vec<u16>,
    pub nir_dark: Vec<u16>,
    pub nir_white: Vec<u16>,
    pub vis_white_exposure_us: Option<f64>,
    pub nir_white_exposure_us: Option<f64>,
}

/// Exposure times of one frame pair, microseconds; `None`: the white reference's.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FrameExposure {
    pub vis_us: Option<f64>,
    pub nir_us: Option<f64>,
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
    /// Largest |d_nir + d_vis| (rectified pixels) for a match to pass the left-right check.
    pub lr_tolerance_px: f32,
    /// Demosaicing method of both views.
    pub demosaic: crate::demosaic::DemosaicMethod,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        PipelineConfig {
            depth_range_m: (0.22, 0.40),
            disparity: DisparityParams::default(),
            occlusion_tolerance_m: 0.002,
            lr_tolerance_px: 1.0,
            demosaic: crate::demosaic::DemosaicMethod::Ppid,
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

/// Runs two pieces of work, possibly at the same time. The pipeline never starts threads
/// itself; the caller passes a join that may (see [`sequential_join`]).
pub type Join = fn(&mut (dyn FnMut() + Send), &mut (dyn FnMut() + Send));

/// A [`Join`] that runs `a` then `b` on the calling thread.
pub fn sequential_join(a: &mut (dyn FnMut() + Send), b: &mut (dyn FnMut() + Send)) {
    a();
    b();
}

/// Per-camera state: sensor, references, buffers and the rectification table.
struct View {
    sensor: SensorCalibration,
    dark: crate::reference::DarkModel,
    white: Vec<u16>,
    /// Exposure of the white reference, if known.
    white_exposure_us: Option<f64>,
    /// Radiometric flags of the last frame (`crate::reference` bits).
    flags: Vec<u8>,
    refl: Vec<f32>,
    cube: Cube,
    grey: Plane,
    /// Raw coordinates of every rectified pixel.
    remap: Vec<[f32; 2]>,
    rect: Plane,
    /// Milliseconds of this view's stages in the last frame.
    timings: StageTimings,
    demosaicer: crate::demosaic::Demosaicer,
    method: crate::demosaic::DemosaicMethod,
    /// Replaces `method` when set (`Pipeline::with_demosaic`).
    external: Option<Box<dyn crate::demosaic::MosaicDemosaic>>,
    /// Per-band registration to the camera's broadband model (per-band calibration).
    bands: crate::rectify::BandRegistration,
    scratch: Vec<f32>,
}

impl View {
    fn new(
        sensor: SensorCalibration,
        dark: Vec<u16>,
        white: Vec<u16>,
        remap: Vec<[f32; 2]>,
        rect_size: (usize, usize),
        method: crate::demosaic::DemosaicMethod,
        white_exposure_us: Option<f64>,
    ) -> Self {
        let (w, h) = (sensor.filter_area.width, sensor.filter_area.height);
        View {
            dark: crate::reference::DarkModel::from_one(&dark),
            white_exposure_us,
            flags: vec![0; w * h],
            refl: vec![0.0; w * h],
            cube: Cube::new(w, h, sensor.pattern_len()),
            grey: Plane::new(w, h),
            rect: Plane::new(rect_size.0, rect_size.1),
            sensor,
            white,
            remap,
            timings: StageTimings::default(),
            demosaicer: Default::default(),
            method,
            external: None,
            bands: Default::default(),
            scratch: Vec::new(),
        }
    }

    /// Reflectance (exposure-scaled; saturated, underflowing or unreferenced pixels
    /// flagged and NaN), demosaicing, grey image and its rectification for one raw frame.
    fn prepare(&mut self, raw: &[u16], exposure_us: Option<f64>) -> Result<(), String> {
        let (w, h) = (self.sensor.filter_area.width, self.sensor.filter_area.height);
        let mut timings = StageTimings::default();
        let mut t = Instant::now();
        let saturation = ((1u32 << self.sensor.bit_depth) - 1) as u16;
        // Scale only when both exposures are known; otherwise the frame is taken to be at
        // the reference's exposure (a stale-reference check warns where metadata differ).
        let (t_us, t_white_us) = crate::reference::scaling_exposures(exposure_us, self.white_exposure_us);
        crate::reference::reflectance_scaled(
            raw,
            t_us,
            &self.dark,
            &self.white,
            t_white_us,
            saturation,
            &mut self.refl,
            &mut self.flags,
        );
        timings.lap("reflectance", &mut t);
        let (pw, ph) = (self.sensor.pattern_width, self.sensor.pattern_height);
        match &mut self.external {
            Some(d) => d
                .demosaic(&self.refl, w, h, &mut self.cube)
                .map_err(|e| format!("demosaicing {} with {}: {e}", self.sensor.sensor_id, d.name()))?,
            None => self
                .demosaicer
                .run(self.method, &self.refl, w, h, pw, ph, &mut self.cube),
        }
        timings.lap("demosaic", &mut t);
        if !self.bands.is_identity() {
            self.bands.apply(&mut self.cube, &mut self.scratch);
            timings.lap("band registration", &mut t);
        }
        grey_from_cube(&self.cube, &mut self.grey);
        remap_bilinear(&self.grey.data, w, h, &self.remap, &mut self.rect.data);
        timings.lap("grey+rectify", &mut t);
        self.timings = timings;
        Ok(())
    }
}

/// The pipeline for one rig: built once (tables, buffers), then run per frame pair.
pub struct Pipeline {
    vis: View,
    nir: View,
    rig: RigCalibration,
    rect: Rectification,
    config: PipelineConfig,
    bands: Vec<FusedBand>,
    /// Rectified NIR coordinates of every raw NIR pixel.
    nir_rect_of_raw: Vec<[f32; 2]>,
    join: Join,
    /// Disparity with the NIR view as reference, and the reverse direction.
    forward: Box<dyn DisparityMethod>,
    reverse: Box<dyn DisparityMethod>,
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
        for (name, n, sensor) in [
            ("vis_band_focal_scales", rig.vis_band_focal_scales.len(), &vis),
            ("nir_band_focal_scales", rig.nir_band_focal_scales.len(), &nir),
            ("vis_band_dist", rig.vis_band_dist.len(), &vis),
            ("nir_band_dist", rig.nir_band_dist.len(), &nir),
        ] {
            if n != 0 && n != sensor.pattern_len() {
                return Err(PipelineError::Config(format!(
                    "calibration {name} has {} bands, sensor {} has {}: was it calibrated with this sensor file?",
                    n,
                    sensor.sensor_id,
                    sensor.pattern_len()
                )));
            }
        }
        let vis_remap = rect.remap_table(&rig.vis, true);
        let nir_remap = rect.remap_table(&rig.nir, false);
        let bands = fused_bands(&vis, &nir);
        let rect_size = (rect.width, rect.height);
        let References {
            vis_dark,
            vis_white,
            nir_dark,
            nir_white,
            vis_white_exposure_us,
            nir_white_exposure_us,
        } = refs;
        let mut vis_view = View::new(
            vis,
            vis_dark,
            vis_white,
            vis_remap,
            rect_size,
            config.demosaic,
            vis_white_exposure_us,
        );
        let mut nir_view = View::new(
            nir,
            nir_dark,
            nir_white,
            nir_remap,
            rect_size,
            config.demosaic,
            nir_white_exposure_us,
        );
        vis_view.bands = BandRegistration::new(&rig.vis, &rig.vis_band_focal_scales, &rig.vis_band_dist);
        nir_view.bands = BandRegistration::new(&rig.nir, &rig.nir_band_focal_scales, &rig.nir_band_dist);
        Ok(Pipeline {
            vis: vis_view,
            nir: nir_view,
            rig,
            rect,
            config,
            bands,
            nir_rect_of_raw,
            join: sequential_join,
            forward: Box::new(ClassicDisparity),
            reverse: Box::new(ClassicDisparity),
        })
    }

    /// Lets the pipeline run independent work (the two views, halves of the warp) through
    /// `join`, e.g. on two threads.
    pub fn with_join(mut self, join: Join) -> Self {
        self.join = join;
        self
    }

    /// Replaces the classic disparity search: `forward` runs with the NIR view as
    /// reference, `reverse` with the VIS view (the left-right check); two instances so
    /// that each may carry its own warm start.
    pub fn with_disparity(mut self, forward: Box<dyn DisparityMethod>, reverse: Box<dyn DisparityMethod>) -> Self {
        self.forward = forward;
        self.reverse = reverse;
        self
    }

    /// Replaces the configured classic demosaicing of the two views (e.g. by the CNN).
    pub fn with_demosaic(
        mut self,
        vis: Box<dyn crate::demosaic::MosaicDemosaic>,
        nir: Box<dyn crate::demosaic::MosaicDemosaic>,
    ) -> Self {
        self.vis.external = Some(vis);
        self.nir.external = Some(nir);
        self
    }

    /// The disparity method's name.
    pub fn disparity_method(&self) -> &str {
        self.forward.name()
    }

    /// The disparity search interval (full-resolution rectified pixels) of the
    /// configured working distances.
    pub fn disparity_range(&self) -> (f64, f64) {
        (self.config.disparity.min_disparity, self.config.disparity.max_disparity)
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
        (self.nir.sensor.filter_area.width, self.nir.sensor.filter_area.height)
    }

    /// Processes one synchronised frame pair (raw active-area images, DN) taken at the
    /// white references' exposure.
    pub fn process(&mut self, vis_raw: &[u16], nir_raw: &[u16]) -> Result<FusedFrame, PipelineError> {
        self.process_exposed(vis_raw, nir_raw, FrameExposure::default())
    }

    /// Processes one frame pair taken at the given exposures.
    pub fn process_exposed(
        &mut self,
        vis_raw: &[u16],
        nir_raw: &[u16],
        exposure: FrameExposure,
    ) -> Result<FusedFrame, PipelineError> {
        for (name, t) in [("vis", exposure.vis_us), ("nir", exposure.nir_us)] {
            if t.is_some_and(|t| !(t > 0.0 && t.is_finite())) {
                return Err(PipelineError::Config(format!(
                    "{name} exposure {t:?} us must be positive"
                )));
            }
        }
        let (vw, vh) = (self.vis.sensor.filter_area.width, self.vis.sensor.filter_area.height);
        let (nw, nh) = (self.nir.sensor.filter_area.width, self.nir.sensor.filter_area.height);
        if vis_raw.len() != vw * vh || nir_raw.len() != nw * nh {
            return Err(PipelineError::Config(format!(
                "raw frames have {} (vis) and {} (nir) pixels; the sensors' active areas need {} and {}",
                vis_raw.len(),
                nir_raw.len(),
                vw * vh,
                nw * nh
            )));
        }
        let t0 = Instant::now();
        {
            let (vis, nir) = (&mut self.vis, &mut self.nir);
            let (mut rv, mut rn) = (Ok(()), Ok(()));
            (self.join)(&mut || rv = vis.prepare(vis_raw, exposure.vis_us), &mut || {
                rn = nir.prepare(nir_raw, exposure.nir_us)
            });
            rv.and(rn).map_err(PipelineError::Demosaic)?;
        }
        // The two views run side by side: report the slower view's time per stage.
        let mut timings = StageTimings::default();
        for (a, b) in self.vis.timings.stages.iter().zip(&self.nir.timings.stages) {
            timings.stages.push((a.0, a.1.max(b.1)));
        }
        let views_ms = (Instant::now() - t0).as_secs_f64() * 1e3;
        let sum: f64 = timings.stages.iter().map(|s| s.1).sum();
        if sum > 0.0 {
            // Scale to the wall time of the joint section so the stages add up.
            for s in &mut timings.stages {
                s.1 *= views_ms / sum;
            }
        }
        let mut t = Instant::now();
        // Disparity with the NIR view as reference, and the reverse (VIS as reference) for
        // the left-right consistency check; the two run through the join.
        let forward = &self.config.disparity;
        let reverse = DisparityParams {
            min_disparity: -forward.max_disparity,
            max_disparity: -forward.min_disparity,
            ..forward.clone()
        };
        let (nir_rect, vis_rect) = (&self.nir.rect, &self.vis.rect);
        let (fwd, rev) = (&mut self.forward, &mut self.reverse);
        let (mut field, mut field_rev) = (None, None);
        (self.join)(
            &mut || field = Some(fwd.estimate(nir_rect, vis_rect, forward)),
            &mut || field_rev = Some(rev.estimate(vis_rect, nir_rect, &reverse)),
        );
        let method = self.forward.name().to_string();
        let failed = |e: String| PipelineError::Disparity {
            method: method.clone(),
            message: e,
        };
        let field = field.expect("join ran a").map_err(failed)?;
        let field_rev = field_rev.expect("join ran b").map_err(failed)?;
        timings.lap("disparity", &mut t);
        Ok(self.fuse(field, &field_rev, timings, t))
    }

    fn fuse(
        &self,
        field: DisparityField,
        reverse: &DisparityField,
        mut timings: StageTimings,
        mut t: Instant,
    ) -> FusedFrame {
        let (nw, nh) = (self.nir.sensor.filter_area.width, self.nir.sensor.filter_area.height);
        let (vw, vh) = (self.vis.sensor.filter_area.width, self.vis.sensor.filter_area.height);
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
            // Left-right consistency: the VIS-referenced field must lead back here.
            let back = reverse.at((ur + d) as f64, v as f64);
            // (NaN fails: an unknown reverse disparity is no confirmation.)
            let consistent = (d + back).abs() <= self.config.lr_tolerance_px;
            if !consistent {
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
        // Bilinear taps into the VIS grid, shared by all VIS bands: top-left index and weights.
        let mut taps = vec![(u32::MAX, 0f32, 0f32); n];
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
                let x0 = (qx.floor() as usize).min(vw - 2);
                let y0 = (qy.floor() as usize).min(vh - 2);
                taps[i] = ((y0 * vw + x0) as u32, qx - x0 as f32, qy - y0 as f32);
            }
        }
        timings.lap("correspondence", &mut t);
        // Fused cube: NIR bands copied, VIS bands warped; the two halves of the band list
        // go through the join.
        let mut cube = Cube::new(nw, nh, self.bands.len());
        let half = self.bands.len() / 2;
        {
            let (lo, hi) = cube.data.split_at_mut(half * n);
            let (bands_lo, bands_hi) = self.bands.split_at(half);
            let (vis_cube, nir_cube, taps) = (&self.vis.cube, &self.nir.cube, &taps);
            (self.join)(&mut || fill_bands(lo, bands_lo, vis_cube, nir_cube, taps), &mut || {
                fill_bands(hi, bands_hi, vis_cube, nir_cube, taps)
            });
        }
        // A pixel is valid only if every band has a value there.
        for b in 0..cube.bands {
            for (m, v) in mask.iter_mut().zip(cube.band(b)) {
                if !v.is_finite() {
                    *m = 0;
                }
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

/// Fills consecutive fused bands: NIR bands copied from the NIR cube, VIS bands sampled
/// from the VIS cube through the precomputed bilinear taps (NaN where there is no tap).
fn fill_bands(out: &mut [f32], bands: &[FusedBand], vis: &Cube, nir: &Cube, taps: &[(u32, f32, f32)]) {
    let n = taps.len();
    let vw = vis.width;
    for (k, band) in bands.iter().enumerate() {
        let dst = &mut out[k * n..(k + 1) * n];
        match band.camera {
            Camera::Nir => dst.copy_from_slice(nir.band(band.index)),
            Camera::Vis => {
                let src = vis.band(band.index);
                for (o, &(j, fx, fy)) in dst.iter_mut().zip(taps) {
                    *o = if j == u32::MAX {
                        f32::NAN
                    } else {
                        let j = j as usize;
                        let (a, b, c, d) = (src[j], src[j + 1], src[j + vw], src[j + vw + 1]);
                        let top = a + (b - a) * fx;
                        let bottom = c + (d - c) * fx;
                        top + (bottom - top) * fy
                    };
                }
            }
        }
    }
}
