//! Training and evaluation datasets for the project's networks (`hil-sim dataset`):
//! demosaicing patches and rectified cross-spectral stereo pairs with ground truth, as
//! NumPy `.npy` arrays (`specfuse_proto::files`) and a `meta.json`.
//!
//! Every sample comes from a freshly drawn scene ([`SceneDraw`]): a built-in scene kind
//! (tissue or colorchecker) with its own seed, distance ([`DISTANCE_RANGE_M`]), tilts (up
//! to [`MAX_TILT_DEG`]), illuminant ([`KELVIN_RANGE`]), white level and frame index (the
//! scene's motion). All randomness is [`crate::rng::Rng`] keyed by the seed and the
//! render's index, so a seed gives the same bytes on every machine and thread count.
//!
//! **Demosaicing** ([`demosaic_set`]): a dense reference cube of the scene
//! ([`crate::refcube::reference_cube`], the NIR camera's centre window, white-referenced
//! reflectance times shading, every [`DEMOSAIC_STEP_NM`] nm) is band-integrated for the
//! chosen sensor ([`crate::mosaic::BandIntegrator::reference`]; a flat unit spectrum gives
//! 1). Patches are cut at origins that are multiples of the pattern size, so band
//! `row * m + col` sits at `(y % n, x % m) == (row, col)` from the patch origin
//! (`specfuse_core::sensor`). Each patch gets a random global gain ([`GAIN_RANGE`],
//! exposure) on both the mosaic and the truth; the mosaic alone gets shot and read noise
//! in white-referenced units, `sigma = k * sqrt(a x + b^2)` ([`NOISE_SHOT_A`],
//! [`NOISE_READ_B`], `k` = `--noise-scale`). Beside each mosaic patch goes its edge-sensitive
//! pseudo-panchromatic image (`ppi.npy`, the edge's `Demosaicer::ppi` of that patch),
//! the guide input of the demosaicing CNNs.
//!
//! **Stereo** ([`stereo_set`]): a frame pair from [`Simulator`] with sensor noise goes
//! through the edge pipeline's view preparation (`specfuse_core::pipeline`): reflectance
//! from the dark/white references, PPID demosaicing, `grey_from_cube`, bilinear remap into
//! the common rectified grid (`specfuse_core::rectify`; the grid is the pipeline's,
//! extended right and down to a multiple of the scale). Ground truth on the rectified NIR
//! grid: each rectified NIR pixel's ray is intersected with the scene, the point is
//! projected into the rectified VIS view (`x_vis_rect = x_nir_rect + d`), and the pixel is
//! valid where the NIR sensor sees it and the VIS camera sees the same point (inside its
//! image, not occluded). `occlusion.npy` says why a pixel is not valid ([`occlusion`]:
//! occluded in the VIS view, outside its image, or no surface). Then a box filter by
//! `scale` (grey: mean; disparity: mean / scale, valid only if the whole box is), random crops (finite images, at least
//! [`MIN_VALID_FRACTION`] valid), and the networks' Middlebury convention: both views and
//! all maps flipped horizontally (`x' = W - 1 - x`), `left` = NIR (the reference), `right`
//! = VIS, `x_right = x_left - disp`. Each grey crop is normalised to `[0, 1]` by its own
//! 1st / 99th percentiles (clamped); with tone curves each view of each crop then goes
//! through its own random [`ToneCurve`].
//!
//! Both crops cover the same window of the two rectified views by default, so `disp` is
//! the pipeline's disparity (at this scale) and spans the rig's whole range (the views
//! converge at 30 cm: about +-85 px at scale 8 over 0.24-0.38 m), and many matches fall
//! outside a narrow right crop. [`RightOffset::Min`] / [`RightOffset::Median`] cut the
//! right crop shifted by an integer `right_offset` per sample instead (in `meta.json`;
//! the convention holds for the written crops, and the pipeline's disparity is
//! `disp + right_offset`).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use anyhow::{bail, Context, Result};
use nalgebra::Vector3;
use serde::Serialize;
use serde_json::json;
use specfuse_core::demosaic::{DemosaicMethod, Demosaicer};
use specfuse_core::image::{Cube, Plane};
use specfuse_core::pipeline::grey_from_cube;
use specfuse_core::rectify::{remap_bilinear, Rectification};
use specfuse_core::reference::{reflectance_scaled, DarkModel};
use specfuse_core::sensor::SensorCalibration;
use specfuse_proto::files::{write_atomic, write_npy_f32, write_npy_u8};

use crate::mosaic::{quantile, BandIntegrator};
use crate::render::{RigCamera, Simulator};
use crate::rng::Rng;
use crate::scene::Scene;
use crate::spectra::{grid_nm, GRID_LEN};
use crate::tone::ToneCurve;

/// Range of the surface's distance from the rig, metres.
pub const DISTANCE_RANGE_M: (f64, f64) = (0.24, 0.38);
/// Largest tilt about either axis, degrees.
pub const MAX_TILT_DEG: f64 = 25.0;
/// Range of the halogen illuminant's colour temperature, kelvin.
pub const KELVIN_RANGE: (f64, f64) = (2700.0, 6500.0);
/// Range of the white reference's level (fraction of full well).
pub const WHITE_LEVEL_RANGE: (f64, f64) = (0.55, 0.85);
/// Frame indices are drawn from `0..MAX_FRAME` (the scene's motion between them).
pub const MAX_FRAME: u64 = 48;
/// The built-in scenes samples are drawn from.
pub const SCENES: [&str; 2] = ["tissue", "colorchecker"];

/// Global gain (exposure) range of the demosaicing patches.
pub const GAIN_RANGE: (f64, f64) = (0.5, 1.3);
/// Shot-noise variance per unit of white-referenced signal.
pub const NOISE_SHOT_A: f64 = 1.0 / 600.0;
/// Read-noise standard deviation, white-referenced units.
pub const NOISE_READ_B: f64 = 0.002;
/// Wavelength step of the demosaicing reference cubes, nm.
pub const DEMOSAIC_STEP_NM: usize = 5;
/// Side of the reference cube window, pixels.
pub const DEMOSAIC_WINDOW: usize = 512;
/// Patches cut from each reference cube.
pub const PATCHES_PER_RENDER: usize = 32;

/// Least fraction of valid ground-truth pixels in a stereo crop.
pub const MIN_VALID_FRACTION: f64 = 0.7;

/// The pair convention of the stereo files, as written into `meta.json`.
pub const STEREO_CONVENTION: &str = "Middlebury: both views and all maps flipped horizontally from the rig's \
    rectified grid (x' = W-1-x); left = NIR grey (the reference view), right = VIS grey; x_right = x_left - disp \
    (disp in pixels of this scale, NaN where valid = 0); before the flip the pipeline's x_vis_rect = x_nir_rect + disp + right_offset \
    (right_offset per sample: where the right crop starts relative to the left one, 0 unless --right-offset)";

/// The codes of `occlusion.npy`: what the other view (VIS) sees of each pixel of the
/// reference view (NIR), on the rectified grid before the crops.
pub mod occlusion {
    /// The VIS camera sees the same point: `valid` is 1 and `disp` is its disparity.
    pub const VISIBLE: u8 = 0;
    /// The point lies inside the VIS image, but a nearer surface hides it there.
    pub const OCCLUDED: u8 = 1;
    /// The point projects outside the VIS image (or behind the camera).
    pub const OUTSIDE_VIEW: u8 = 2;
    /// No ground truth: the NIR pixel sees no surface or lies outside its sensor's image.
    pub const UNKNOWN: u8 = 3;
    /// What `meta.json` says of the codes.
    pub const LEGEND: &str = "per pixel of left (NIR): 0 visible in right (valid = 1), 1 occluded in right (inside its \
        image, hidden by a nearer surface), 2 outside the right camera's image, 3 no ground truth (no surface); a box of \
        the scale is 0 if all its pixels are, else the first of 1, 2, 3 that any of them has. The match of a visible pixel \
        can still fall outside the right crop (samples' in_crop_fraction)";
}

/// What the VIS camera sees of the scene point behind a rectified NIR pixel.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum VisView {
    /// Seen, at these rectified VIS coordinates.
    Seen(f64, f64),
    /// Inside the VIS image but hidden by a nearer surface.
    Occluded,
    /// Outside the VIS image or behind the camera.
    OutsideView,
    /// The NIR pixel sees no surface (or its raw position lies outside the NIR image).
    NoSurface,
}

impl VisView {
    /// Its [`occlusion`] code.
    pub fn code(self) -> u8 {
        match self {
            VisView::Seen(..) => occlusion::VISIBLE,
            VisView::Occluded => occlusion::OCCLUDED,
            VisView::OutsideView => occlusion::OUTSIDE_VIEW,
            VisView::NoSurface => occlusion::UNKNOWN,
        }
    }
}

/// One drawn scene: the built-in kind and what was varied.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SceneDraw {
    pub scene: String,
    pub seed: u64,
    pub distance_m: f64,
    pub tilt_x_deg: f64,
    pub tilt_y_deg: f64,
    pub illuminant_kelvin: f64,
    pub white_level: f64,
    pub frame: u64,
}

fn uniform(rng: &mut Rng, (lo, hi): (f64, f64)) -> f64 {
    lo + (hi - lo) * rng.uniform()
}

fn below(rng: &mut Rng, n: usize) -> usize {
    (rng.next_u64() % n as u64) as usize
}

impl SceneDraw {
    pub fn random(rng: &mut Rng) -> Self {
        let scene = SCENES[below(rng, SCENES.len())].to_string();
        SceneDraw {
            scene,
            seed: rng.next_u64() >> 16,
            distance_m: uniform(rng, DISTANCE_RANGE_M),
            tilt_x_deg: uniform(rng, (-MAX_TILT_DEG, MAX_TILT_DEG)),
            tilt_y_deg: uniform(rng, (-MAX_TILT_DEG, MAX_TILT_DEG)),
            illuminant_kelvin: uniform(rng, KELVIN_RANGE),
            white_level: uniform(rng, WHITE_LEVEL_RANGE),
            frame: rng.next_u64() % MAX_FRAME,
        }
    }

    /// The built-in scene with the drawn values.
    pub fn scene(&self) -> Scene {
        let mut s = Scene::builtin(&self.scene).expect("SCENES are built-in");
        s.seed = self.seed;
        s.distance_m = self.distance_m;
        s.tilt_x_deg = self.tilt_x_deg;
        s.tilt_y_deg = self.tilt_y_deg;
        s.illuminant_kelvin = self.illuminant_kelvin;
        s.white_level = self.white_level;
        s
    }
}

/// Runs `jobs` jobs on up to `threads` threads; results in job order.
fn par_jobs<T: Send>(jobs: usize, threads: usize, f: impl Fn(usize) -> T + Sync) -> Vec<T> {
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<T>>> = Mutex::new((0..jobs).map(|_| None).collect());
    std::thread::scope(|s| {
        for _ in 0..threads.clamp(1, jobs.max(1)) {
            s.spawn(|| loop {
                let j = next.fetch_add(1, Ordering::Relaxed);
                if j >= jobs {
                    break;
                }
                let r = f(j);
                results.lock().expect("no job panicked")[j] = Some(r);
            });
        }
    });
    results
        .into_inner()
        .expect("no job panicked")
        .into_iter()
        .map(|r| r.expect("every job ran"))
        .collect()
}

fn threads() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
        .min(16)
}

/// Splits `out` (rows of `row_len`) across threads; `f(y, row)`.
fn par_rows<T: Send>(out: &mut [T], row_len: usize, f: impl Fn(usize, &mut [T]) + Sync) {
    let rows = out.len() / row_len.max(1);
    let per = rows.div_ceil(threads()).max(1);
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

// ---------------------------------------------------------------------------------------
// Demosaicing patches
// ---------------------------------------------------------------------------------------

/// Which sensor's mosaic the patches follow.
#[derive(Clone, Debug, PartialEq)]
pub enum SensorChoice {
    /// The simulator's VIS unit ([`crate::units::vis_unit`]).
    Vis,
    /// The simulator's NIR unit ([`crate::units::nir_unit`]).
    Nir,
    /// A XIMEA calibration file.
    File(PathBuf),
}

impl SensorChoice {
    pub fn parse(s: &str) -> SensorChoice {
        match s {
            "vis" => SensorChoice::Vis,
            "nir" => SensorChoice::Nir,
            f => SensorChoice::File(PathBuf::from(f)),
        }
    }

    /// The name written into `meta.json`.
    pub fn name(&self) -> String {
        match self {
            SensorChoice::Vis => "vis".into(),
            SensorChoice::Nir => "nir".into(),
            SensorChoice::File(p) => p.display().to_string(),
        }
    }

    pub fn load(&self, data: &Path) -> Result<SensorCalibration> {
        match self {
            SensorChoice::Vis => crate::units::vis_unit(data),
            SensorChoice::Nir => crate::units::nir_unit(data),
            SensorChoice::File(p) => {
                let text =
                    std::fs::read_to_string(p).with_context(|| format!("reading sensor file {}", p.display()))?;
                SensorCalibration::from_xml(&text).with_context(|| format!("sensor file {}", p.display()))
            }
        }
    }
}

/// What a demosaicing set is made of.
#[derive(Clone, Debug)]
pub struct DemosaicOptions {
    pub count: usize,
    /// Requested patch side; rounded down to a multiple of the pattern size.
    pub patch: usize,
    pub seed: u64,
    pub noise_scale: f64,
    /// Side of each rendered reference cube window.
    pub window: usize,
    pub step_nm: usize,
    pub patches_per_render: usize,
    /// Share of the renders whose reference cube is re-textured ([`retexture`]): fine,
    /// sharp-edged mixtures of its own spectra. 0 (the default) leaves every render as
    /// the simulator's scene.
    pub retexture: f64,
    /// In re-textured renders, the chance of each endmember spectrum to be re-shaped
    /// ([`reshape_spectrum`]) instead of taken as it is: spectral variety beyond the
    /// simulator's tissue and chart spectra. 0 (the default) keeps them as they are.
    pub random_spectra: f64,
    /// In re-textured renders, the chance of one endmember under a stronger shading
    /// ([`retexture`]). 0 (the default): always 2-5.
    pub single_spectrum: f64,
    /// The chance of a render to be seen under an illumination that the white reference
    /// does not remove ([`uncorrected_illumination`]): the whole cube times one random
    /// spectrum with the atmosphere's absorption bands, as in a cube of at-sensor radiance.
    /// 0 (the default): every render white-referenced.
    pub uncorrected_illumination: f64,
}

impl DemosaicOptions {
    pub fn new(count: usize, patch: usize, seed: u64) -> Self {
        DemosaicOptions {
            count,
            patch,
            seed,
            noise_scale: 1.0,
            window: DEMOSAIC_WINDOW,
            step_nm: DEMOSAIC_STEP_NM,
            patches_per_render: PATCHES_PER_RENDER,
            retexture: 0.0,
            random_spectra: 0.0,
            single_spectrum: 0.0,
            uncorrected_illumination: 0.0,
        }
    }
}

/// Absorption bands of the atmosphere that an uncorrected illumination may carry:
/// (centre nm, Gaussian sigma nm, largest depth). O2-B, H2O, O2-A, H2O, H2O.
const ABSORPTION_BANDS: [(f64, f64, f64); 5] = [
    (687.0, 3.0, 0.5),
    (725.0, 10.0, 0.3),
    (762.0, 4.0, 0.7),
    (820.0, 12.0, 0.4),
    (940.0, 20.0, 0.6),
];

/// One illumination spectrum at `wavelengths` (nm) that a white reference did not remove:
/// a smooth random modulation ([`reshape_spectrum`] of a flat spectrum: slopes, bumps, at
/// even odds an edge) times, each with chance 0.7, the atmosphere's absorption bands
/// ([`ABSORPTION_BANDS`], Gaussian dips of a random depth up to their largest), then
/// normalised to a mean of 1 (the patches' gain sets the level). Real cubes in at-sensor
/// radiance (airborne scenes, cameras without a white reference) carry the sun's spectrum
/// and these dips; the simulator's white-referenced renders never do, and a network that
/// learnt only those leans on their spectral shapes. Deterministic in `rng`.
pub fn uncorrected_illumination(wavelengths: &[f64], rng: &mut Rng) -> Vec<f32> {
    let mut e = vec![1f32; wavelengths.len()];
    reshape_spectrum(&mut e, f32::MAX, rng);
    for (centre, sigma, depth) in ABSORPTION_BANDS {
        if rng.uniform() < 0.7 {
            let d = depth * rng.uniform();
            for (v, &nm) in e.iter_mut().zip(wavelengths) {
                let z = (nm - centre) / sigma;
                *v *= (1.0 - d * (-0.5 * z * z).exp()) as f32;
            }
        }
    }
    let mean = e.iter().map(|&v| v as f64).sum::<f64>() / e.len().max(1) as f64;
    if mean > 0.0 {
        for v in e.iter_mut() {
            *v = (*v as f64 / mean) as f32;
        }
    }
    e
}

/// Re-textures a reference cube (BSQ, `bands x h x w`) in place: `2..=5` endmember spectra
/// taken from random pixels of the cube itself, mixed per pixel by a softmax of
/// multi-octave value noise (cells 1.5 to 24 pixels, a random sharpness from soft blends to
/// hard edges), times a shading common to all bands with detail down to the pixel scale.
/// The simulator's scenes are smooth at the sensor's pixel scale; natural and airborne
/// scenes are not, and a demosaicing network trained only on the former learns to smooth
/// the latter's real detail away. With `random_spectra > 0` each endmember is, with that
/// chance, re-shaped by [`reshape_spectrum`]; with `single_spectrum > 0` the render is, with
/// that chance, one endmember under a stronger two-octave shading (amplitude 0.3..0.9,
/// one octave at 1.5 pixels): spectrally uniform texture, as in fields seen from the air or
/// tissue under one spectrum. Deterministic in `rng`.
pub fn retexture(data: &mut [f32], bands: usize, w: usize, h: usize, opts: RetextureOptions, rng: &mut Rng) {
    let n = w * h;
    let hi = data.iter().copied().fold(0f32, f32::max);
    // No draws for the options at 0, so that sets written before them keep their bytes.
    let single = opts.single_spectrum > 0.0 && rng.uniform() < opts.single_spectrum;
    let k = 2 + below(rng, 4);
    let k = if single { 1 } else { k };
    let random_spectra = opts.random_spectra;
    let ends: Vec<Vec<f32>> = (0..k)
        .map(|_| {
            // A pixel with signal (the scene's background can be black).
            let mut best = (0usize, -1.0f32);
            for _ in 0..16 {
                let i = below(rng, n);
                let e: f32 = (0..bands).map(|b| data[b * n + i]).sum();
                if e > best.1 {
                    best = (i, e);
                }
            }
            let mut e: Vec<f32> = (0..bands).map(|b| data[b * n + best.0]).collect();
            if random_spectra > 0.0 && rng.uniform() < random_spectra {
                reshape_spectrum(&mut e, hi, rng);
            }
            e
        })
        .collect();
    const CELLS: [f64; 5] = [1.5, 3.0, 6.0, 12.0, 24.0];
    // Per endmember: a seed and a weight per octave.
    let octaves: Vec<(u64, [f64; 5])> = (0..k)
        .map(|_| {
            let seed = rng.next_u64();
            let mut wts = [0.0; 5];
            for v in &mut wts {
                *v = rng.uniform();
            }
            (seed, wts)
        })
        .collect();
    let sharpness = 2.0 * 15f64.powf(rng.uniform()); // 2 .. 30
    let shade_seed = rng.next_u64();
    let shade_amp = if single {
        0.3 + 0.6 * rng.uniform()
    } else {
        0.6 * rng.uniform()
    };
    let shade_cell = CELLS[below(rng, 3)];
    let mut a = vec![0f64; k];
    for y in 0..h {
        for x in 0..w {
            let (xf, yf) = (x as f64, y as f64);
            for (j, (seed, wts)) in octaves.iter().enumerate() {
                let mut l = 0.0;
                let mut total = 0.0;
                for (o, &c) in CELLS.iter().enumerate() {
                    l += wts[o] * specfuse_core::image::value_noise(xf, yf, c, seed.wrapping_add(o as u64));
                    total += wts[o];
                }
                a[j] = sharpness * l / total.max(1e-9);
            }
            let m = a.iter().copied().fold(f64::MIN, f64::max);
            let z: f64 = a
                .iter_mut()
                .map(|v| {
                    *v = (*v - m).exp();
                    *v
                })
                .sum();
            let noise = if single {
                0.5 * specfuse_core::image::value_noise(xf, yf, CELLS[0], shade_seed ^ 0x1E55)
                    + 0.5 * specfuse_core::image::value_noise(xf, yf, shade_cell, shade_seed)
            } else {
                specfuse_core::image::value_noise(xf, yf, shade_cell, shade_seed)
            };
            let shade = 1.0 - shade_amp * noise;
            let i = y * w + x;
            for b in 0..bands {
                let v: f64 = ends.iter().zip(&a).map(|(e, &wt)| e[b] as f64 * wt).sum();
                data[b * n + i] = (shade * v / z) as f32;
            }
        }
    }
}

/// The variations of [`retexture`] beyond its default (both 0: the behaviour before them).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RetextureOptions {
    /// The chance of each endmember to be re-shaped ([`reshape_spectrum`]).
    pub random_spectra: f64,
    /// The chance of a render to be one shaded endmember.
    pub single_spectrum: f64,
}

/// Re-shapes one spectrum (samples on a uniform wavelength grid) in place: times a smooth
/// positive modulation `exp(s * (2 * noise - 1))` (1-D value noise of two octaves, cells of
/// 1/2 to 1/8 of the range, `s` 0.3..1.2) and, with even odds, an edge `exp(a *
/// sigmoid((i - centre) / width))` (`a` -1.5..1.5, width 1-6 % of the range, like the red
/// edge of vegetation), clipped to `0..=hi`. Multiplying keeps the illuminant and the units
/// of the spectrum; what changes is its shape, so a network trained with them cannot rely
/// on the simulator's few reflectance spectra.
pub fn reshape_spectrum(e: &mut [f32], hi: f32, rng: &mut Rng) {
    let len = e.len().max(2) as f64;
    let (seed, s) = (rng.next_u64(), 0.3 + 0.9 * rng.uniform());
    let cells = [len / (2.0 + 2.0 * rng.uniform()), len / (4.0 + 4.0 * rng.uniform())];
    let edge = (rng.uniform() < 0.5).then(|| {
        let a = 3.0 * rng.uniform() - 1.5;
        let centre = len * rng.uniform();
        let width = len * (0.01 + 0.05 * rng.uniform());
        (a, centre, width)
    });
    for (i, v) in e.iter_mut().enumerate() {
        let x = i as f64;
        let noise = 0.65 * specfuse_core::image::value_noise(x, 0.0, cells[0], seed)
            + 0.35 * specfuse_core::image::value_noise(x, 0.0, cells[1], seed ^ 0x5EED);
        let mut m = (s * (2.0 * noise - 1.0)).exp();
        if let Some((a, c, wd)) = edge {
            m *= (a / (1.0 + (-(x - c) / wd).exp())).exp();
        }
        *v = ((*v as f64 * m) as f32).clamp(0.0, hi);
    }
}

/// Where one patch came from.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PatchRecord {
    /// Origin in the render's window (multiples of the pattern size).
    pub x: usize,
    pub y: usize,
    pub gain: f64,
}

/// One rendered reference cube and the patches cut from it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct DemosaicRender {
    #[serde(flatten)]
    pub draw: SceneDraw,
    /// Whether its reference cube was re-textured ([`retexture`]).
    pub retextured: bool,
    /// Whether its cube carries an illumination the white reference did not remove
    /// ([`uncorrected_illumination`]).
    pub uncorrected_illumination: bool,
    pub patches: Vec<PatchRecord>,
}

/// A demosaicing set in memory.
#[derive(Clone, Debug)]
pub struct DemosaicSet {
    pub sensor: String,
    pub sensor_id: String,
    /// `(n, m)`: pattern rows, columns.
    pub pattern: (usize, usize),
    pub bands: usize,
    /// Band centres in pattern order.
    pub wavelengths_nm: Vec<f64>,
    pub patch: usize,
    pub count: usize,
    pub seed: u64,
    pub noise_scale: f64,
    pub retexture: f64,
    pub random_spectra: f64,
    pub single_spectrum: f64,
    pub uncorrected_illumination: f64,
    pub window: usize,
    pub step_nm: usize,
    /// `[count, 1, patch, patch]`.
    pub mosaic: Vec<f32>,
    /// `[count, 1, patch, patch]`: the edge-sensitive pseudo-panchromatic image of each
    /// mosaic patch (`Demosaicer::ppi` with refinement, the edge's own code), the guide
    /// input of the demosaicing CNNs.
    pub ppi: Vec<f32>,
    /// `[count, bands, patch, patch]`, pattern order.
    pub cube: Vec<f32>,
    /// Simulator renders the patches were cut from (empty for a set of real cubes).
    pub renders: Vec<DemosaicRender>,
    /// Real cubes the patches were cut from ([`demosaic_set_from_cubes`]; else empty).
    pub sources: Vec<CubeSource>,
    /// One record per patch of a set of real cubes.
    pub cube_patches: Vec<CubePatch>,
}

/// A real hyperspectral cube a demosaicing set was cut from.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CubeSource {
    /// The ENVI header's file name.
    pub file: String,
    pub samples: usize,
    pub lines: usize,
    pub bands: usize,
    /// First and last band centre, nm.
    pub wavelength_nm: (f64, f64),
    /// Whether the sensor's responses reach beyond the cube's bands (spectrum held at its ends).
    pub partial_coverage: bool,
    /// Factor that brought the band-integrated cube's 99.9th percentile to 1.
    pub scale: f64,
}

/// Where a patch of a real cube came from.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CubePatch {
    /// Index into the set's sources.
    pub cube: usize,
    /// Origin of the source window (any pixel).
    pub x: usize,
    pub y: usize,
    /// Dihedral transform of the window before mosaicking: bit 0 mirrors x, bit 1
    /// mirrors y, bit 2 transposes (applied in that order to the patch coordinates).
    pub transform: u8,
    pub gain: f64,
}

/// Noise standard deviation of a white-referenced value `x`.
pub fn noise_sigma(x: f32, scale: f64) -> f64 {
    scale * (NOISE_SHOT_A * (x.max(0.0) as f64) + NOISE_READ_B * NOISE_READ_B).sqrt()
}

/// The patch side of a demosaicing set: `opts.patch` rounded down to whole periods of the
/// sensor's pattern (the least common multiple of its sides), after checking the options
/// both kinds of set share (count, noise scale).
fn patch_side(cal: &SensorCalibration, opts: &DemosaicOptions) -> Result<usize> {
    let (pw, ph) = (cal.pattern_width, cal.pattern_height);
    let period = (1..=pw * ph).find(|q| q % pw == 0 && q % ph == 0).unwrap_or(pw * ph);
    let p = opts.patch / period * period;
    if p == 0 {
        bail!("--patch {} is smaller than the {ph}x{pw} pattern", opts.patch);
    }
    if opts.count == 0 {
        bail!("--count must be at least 1");
    }
    if !(opts.noise_scale >= 0.0 && opts.noise_scale.is_finite()) {
        bail!("--noise-scale {} must be a non-negative number", opts.noise_scale);
    }
    Ok(p)
}

/// One render's record and its patches: mosaics, their PPIs, truth cubes.
type RenderPatches = (DemosaicRender, Vec<f32>, Vec<f32>, Vec<f32>);

/// Renders and cuts a demosaicing set (see the module docs); `progress` gets a line per
/// rendered cube.
pub fn demosaic_set(
    sensor: &SensorChoice,
    data: &Path,
    opts: &DemosaicOptions,
    progress: &(dyn Fn(&str) + Sync),
) -> Result<DemosaicSet> {
    let cal = sensor.load(data)?;
    let (pw, ph) = (cal.pattern_width, cal.pattern_height);
    let bands = cal.pattern_len();
    let p = patch_side(&cal, opts)?;
    let window = opts.window;
    if p > window {
        bail!("--patch {p} is larger than the rendered window ({window} pixels)");
    }
    let step = opts.step_nm.max(1);
    let wavelengths: Vec<f64> = (0..GRID_LEN).step_by(step).map(grid_nm).collect();
    let bi = BandIntegrator::new(&cal, &wavelengths, false)
        .with_context(|| format!("sensor {} against {step} nm reference cubes", sensor.name()))?;
    let per = opts.patches_per_render.max(1);
    let jobs = opts.count.div_ceil(per);
    let np = p * p;
    let done = AtomicUsize::new(0);
    let results = par_jobs(jobs, threads(), |j| -> Result<RenderPatches> {
        let mut rng = Rng::new(&[opts.seed, 0xDE05_A1C0, j as u64]);
        let draw = SceneDraw::random(&mut rng);
        let sim = Simulator::new(&draw.scene(), data)?;
        let mut rc = crate::refcube::reference_cube(&sim, draw.frame, step, window, window);
        let (w, h) = (rc.width, rc.height);
        // Its own stream, so that sets without re-texturing keep their bytes.
        let mut tex_rng = Rng::new(&[opts.seed, 0x7E57_0E5E, j as u64]);
        let retextured = opts.retexture > 0.0 && tex_rng.uniform() < opts.retexture;
        if retextured {
            let ro = RetextureOptions {
                random_spectra: opts.random_spectra,
                single_spectrum: opts.single_spectrum,
            };
            retexture(&mut rc.data, rc.wavelengths.len(), w, h, ro, &mut tex_rng);
        }
        // Its own stream too.
        let mut ill_rng = Rng::new(&[opts.seed, 0x111_0E5E, j as u64]);
        let uncorrected = opts.uncorrected_illumination > 0.0 && ill_rng.uniform() < opts.uncorrected_illumination;
        if uncorrected {
            let e = uncorrected_illumination(&rc.wavelengths, &mut ill_rng);
            for (band, &g) in rc.data.chunks_mut(w * h).zip(&e) {
                band.iter_mut().for_each(|v| *v *= g);
            }
        }
        let mut full = vec![0f32; bands * w * h];
        bi.reference(&rc.data, w, h, &mut full);
        let n = per.min(opts.count - j * per);
        let mut mosaic = vec![0f32; n * np];
        let mut ppi = vec![0f32; n * np];
        let mut demosaicer = Demosaicer::default();
        let mut cube = vec![0f32; n * bands * np];
        let mut patches = Vec::with_capacity(n);
        for k in 0..n {
            let x0 = pw * below(&mut rng, (w - p) / pw + 1);
            let y0 = ph * below(&mut rng, (h - p) / ph + 1);
            let gain = uniform(&mut rng, GAIN_RANGE);
            let g = gain as f32;
            let c = &mut cube[k * bands * np..(k + 1) * bands * np];
            for b in 0..bands {
                for y in 0..p {
                    let src = &full[b * w * h + (y0 + y) * w + x0..][..p];
                    for (o, &v) in c[b * np + y * p..][..p].iter_mut().zip(src) {
                        *o = g * v;
                    }
                }
            }
            let m = &mut mosaic[k * np..(k + 1) * np];
            for y in 0..p {
                for x in 0..p {
                    let v = c[cal.band_at(x, y) * np + y * p + x];
                    m[y * p + x] = (v as f64 + noise_sigma(v, opts.noise_scale) * rng.normal()) as f32;
                }
            }
            demosaicer.ppi(m, p, p, pw, ph, true, &mut ppi[k * np..(k + 1) * np]);
            patches.push(PatchRecord { x: x0, y: y0, gain });
        }
        let d = done.fetch_add(1, Ordering::Relaxed) + 1;
        progress(&format!(
            "render {d}/{jobs}: {} seed {} at {:.3} m, {} patches",
            draw.scene, draw.seed, draw.distance_m, n
        ));
        Ok((
            DemosaicRender {
                draw,
                retextured,
                uncorrected_illumination: uncorrected,
                patches,
            },
            mosaic,
            ppi,
            cube,
        ))
    });
    let mut mosaic = Vec::with_capacity(opts.count * np);
    let mut ppi = Vec::with_capacity(opts.count * np);
    let mut cube = Vec::with_capacity(opts.count * bands * np);
    let mut renders = Vec::with_capacity(jobs);
    for r in results {
        let (rec, m, g, c) = r?;
        mosaic.extend_from_slice(&m);
        ppi.extend_from_slice(&g);
        cube.extend_from_slice(&c);
        renders.push(rec);
    }
    Ok(DemosaicSet {
        sensor: sensor.name(),
        sensor_id: cal.sensor_id.clone(),
        pattern: (ph, pw),
        bands,
        wavelengths_nm: cal.band_centres().iter().map(|c| c.0).collect(),
        patch: p,
        count: opts.count,
        seed: opts.seed,
        noise_scale: opts.noise_scale,
        retexture: opts.retexture,
        random_spectra: opts.random_spectra,
        single_spectrum: opts.single_spectrum,
        uncorrected_illumination: opts.uncorrected_illumination,
        window,
        step_nm: step,
        mosaic,
        ppi,
        cube,
        renders,
        sources: Vec::new(),
        cube_patches: Vec::new(),
    })
}

/// A real cube band-integrated for a sensor: `bands x height x width`, pattern order,
/// scaled so that its 99.9th percentile is 1 and clamped at 0 (calibrated reflectance can
/// dip below it); non-finite pixels stay non-finite, and no patch covers them.
pub struct SensorCube {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
    pub scale: f64,
}

/// Band-integrates a real cube (`bands x height x width`, `wavelengths` nm) with `bi`
/// into a [`SensorCube`]; `None` when it holds no positive finite value.
pub fn sensor_cube(bi: &BandIntegrator, cube: &[f32], width: usize, height: usize) -> Option<SensorCube> {
    let mut data = vec![0f32; bi.bands * width * height];
    bi.reference(cube, width, height, &mut data);
    let q = quantile(&data, 0.999);
    if !(q.is_finite() && q > 0.0) {
        return None;
    }
    let scale = 1.0 / q as f64;
    for v in data.iter_mut() {
        if v.is_finite() {
            *v = (*v * scale as f32).max(0.0);
        }
    }
    Some(SensorCube {
        width,
        height,
        data,
        scale,
    })
}

/// The window coordinates of patch pixel `(x, y)` (patch side `p`) under dihedral
/// `transform` ([`CubePatch::transform`]).
fn transformed(x: usize, y: usize, p: usize, transform: u8) -> (usize, usize) {
    let (mut u, mut v) = (x, y);
    if transform & 1 != 0 {
        u = p - 1 - u;
    }
    if transform & 2 != 0 {
        v = p - 1 - v;
    }
    if transform & 4 != 0 {
        std::mem::swap(&mut u, &mut v);
    }
    (u, v)
}

/// One job's patch records and their mosaics, PPIs, truth cubes.
type CubePatches = (Vec<CubePatch>, Vec<f32>, Vec<f32>, Vec<f32>);

/// Draws trying a patch before giving up on a cube's valid area.
const MAX_PATCH_DRAWS: usize = 1000;

/// Cuts a demosaicing set from real hyperspectral cubes instead of simulator renders:
/// each cube is band-integrated for the sensor ([`sensor_cube`]), then every patch picks
/// a cube with odds by its area, a window anywhere inside it with only finite values, one
/// of the 8 dihedral transforms (real scenes have no preferred orientation; the mosaic is
/// sampled after the transform, so the pattern phase is the sensor's), a gain
/// ([`GAIN_RANGE`]) and the mosaic's noise as [`demosaic_set`]. `opts.retexture`,
/// `random_spectra`, `single_spectrum`, `window` and `step_nm` are not used.
pub fn demosaic_set_from_cubes(
    sensor: &SensorChoice,
    data: &Path,
    cubes: &[PathBuf],
    allow_partial: bool,
    opts: &DemosaicOptions,
    progress: &(dyn Fn(&str) + Sync),
) -> Result<DemosaicSet> {
    let cal = sensor.load(data)?;
    let (pw, ph) = (cal.pattern_width, cal.pattern_height);
    let bands = cal.pattern_len();
    let p = patch_side(&cal, opts)?;
    if cubes.is_empty() {
        bail!("no --from-cube given");
    }
    let mut sources = Vec::new();
    let mut integrated = Vec::new();
    for path in cubes {
        let hs = crate::mosaic_io::read_cube(path)?;
        let bi = crate::mosaic_io::integrator(&cal, Path::new(&sensor.name()), &hs, path, allow_partial)?;
        let strict = BandIntegrator::new(&cal, &hs.wavelengths, false).is_ok();
        if hs.width < p || hs.height < p {
            bail!(
                "cube {}: {}x{} pixels, smaller than one {p}x{p} patch",
                path.display(),
                hs.width,
                hs.height
            );
        }
        let sc = sensor_cube(&bi, &hs.data, hs.width, hs.height).with_context(|| {
            format!(
                "cube {}: no positive finite value after band integration",
                path.display()
            )
        })?;
        progress(&format!(
            "{}: {}x{}, {} bands {:.0}-{:.0} nm{}, scaled by {:.4e}",
            path.display(),
            hs.width,
            hs.height,
            hs.wavelengths.len(),
            hs.wavelengths[0],
            hs.wavelengths[hs.wavelengths.len() - 1],
            if strict { "" } else { " (partial coverage)" },
            sc.scale
        ));
        sources.push(CubeSource {
            file: path
                .file_name()
                .map(|f| f.to_string_lossy().into_owned())
                .unwrap_or_default(),
            samples: hs.width,
            lines: hs.height,
            bands: hs.wavelengths.len(),
            wavelength_nm: (hs.wavelengths[0], hs.wavelengths[hs.wavelengths.len() - 1]),
            partial_coverage: !strict,
            scale: sc.scale,
        });
        integrated.push(sc);
    }
    // Each pixel's window validity: a window is usable when all its pixels are finite in
    // every band, checked from a summed-area table of the non-finite pixels.
    let bad_tables: Vec<Vec<u32>> = integrated
        .iter()
        .map(|c| {
            let (w, h) = (c.width, c.height);
            let mut t = vec![0u32; (w + 1) * (h + 1)];
            for y in 0..h {
                for x in 0..w {
                    let bad = (0..bands).any(|b| !c.data[b * w * h + y * w + x].is_finite()) as u32;
                    t[(y + 1) * (w + 1) + x + 1] =
                        bad + t[y * (w + 1) + x + 1] + t[(y + 1) * (w + 1) + x] - t[y * (w + 1) + x];
                }
            }
            t
        })
        .collect();
    let areas: Vec<f64> = integrated
        .iter()
        .map(|c| ((c.width - p + 1) * (c.height - p + 1)) as f64)
        .collect();
    let total: f64 = areas.iter().sum();
    let per = opts.patches_per_render.max(1);
    let jobs = opts.count.div_ceil(per);
    let np = p * p;
    let results = par_jobs(jobs, threads(), |j| -> Result<CubePatches> {
        let n = per.min(opts.count - j * per);
        let mut mosaic = vec![0f32; n * np];
        let mut ppi = vec![0f32; n * np];
        let mut cube = vec![0f32; n * bands * np];
        let mut records = Vec::with_capacity(n);
        let mut demosaicer = Demosaicer::default();
        for k in 0..n {
            let mut rng = Rng::new(&[opts.seed, 0x2EA1_C0BE, (j * per + k) as u64]);
            let mut pick = rng.uniform() * total;
            let mut ci = 0;
            while ci + 1 < areas.len() && pick >= areas[ci] {
                pick -= areas[ci];
                ci += 1;
            }
            let c = &integrated[ci];
            let (w, h) = (c.width, c.height);
            let t = &bad_tables[ci];
            let mut origin = None;
            for _ in 0..MAX_PATCH_DRAWS {
                let (x0, y0) = (below(&mut rng, w - p + 1), below(&mut rng, h - p + 1));
                let (x1, y1) = (x0 + p, y0 + p);
                let bad = t[y1 * (w + 1) + x1] + t[y0 * (w + 1) + x0] - t[y0 * (w + 1) + x1] - t[y1 * (w + 1) + x0];
                if bad == 0 {
                    origin = Some((x0, y0));
                    break;
                }
            }
            let Some((x0, y0)) = origin else {
                bail!(
                    "cube {}: no {p}x{p} window without non-finite values found in {MAX_PATCH_DRAWS} draws",
                    cubes[ci].display()
                );
            };
            let transform = below(&mut rng, 8) as u8;
            let gain = uniform(&mut rng, GAIN_RANGE);
            let g = gain as f32;
            let dst = &mut cube[k * bands * np..(k + 1) * bands * np];
            for b in 0..bands {
                let src = &c.data[b * w * h..(b + 1) * w * h];
                for y in 0..p {
                    for x in 0..p {
                        let (u, v) = transformed(x, y, p, transform);
                        dst[b * np + y * p + x] = g * src[(y0 + v) * w + x0 + u];
                    }
                }
            }
            let m = &mut mosaic[k * np..(k + 1) * np];
            for y in 0..p {
                for x in 0..p {
                    let v = dst[cal.band_at(x, y) * np + y * p + x];
                    m[y * p + x] = (v as f64 + noise_sigma(v, opts.noise_scale) * rng.normal()) as f32;
                }
            }
            demosaicer.ppi(m, p, p, pw, ph, true, &mut ppi[k * np..(k + 1) * np]);
            records.push(CubePatch {
                cube: ci,
                x: x0,
                y: y0,
                transform,
                gain,
            });
        }
        Ok((records, mosaic, ppi, cube))
    });
    let mut mosaic = Vec::with_capacity(opts.count * np);
    let mut ppi = Vec::with_capacity(opts.count * np);
    let mut cube = Vec::with_capacity(opts.count * bands * np);
    let mut cube_patches = Vec::with_capacity(opts.count);
    for r in results {
        let (rec, m, g, c) = r?;
        mosaic.extend_from_slice(&m);
        ppi.extend_from_slice(&g);
        cube.extend_from_slice(&c);
        cube_patches.extend(rec);
    }
    progress(&format!("{} patches from {} cube(s)", opts.count, sources.len()));
    Ok(DemosaicSet {
        sensor: sensor.name(),
        sensor_id: cal.sensor_id.clone(),
        pattern: (ph, pw),
        bands,
        wavelengths_nm: cal.band_centres().iter().map(|c| c.0).collect(),
        patch: p,
        count: opts.count,
        seed: opts.seed,
        noise_scale: opts.noise_scale,
        retexture: 0.0,
        random_spectra: 0.0,
        single_spectrum: 0.0,
        uncorrected_illumination: 0.0,
        window: 0,
        step_nm: 0,
        mosaic,
        ppi,
        cube,
        renders: Vec::new(),
        sources,
        cube_patches,
    })
}

fn summary(path: &Path, dtype: &str, shape: &[usize]) -> String {
    let bytes = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
    format!("{} {dtype} {:?} ({:.1} MB)", path.display(), shape, bytes as f64 / 1e6)
}

fn write_json(path: &Path, value: &serde_json::Value) -> Result<String> {
    let text = serde_json::to_string_pretty(value)? + "\n";
    write_atomic(path, text.as_bytes())?;
    Ok(format!("{} ({:.1} kB)", path.display(), text.len() as f64 / 1e3))
}

/// Writes `mosaic.npy`, `ppi.npy`, `cube.npy` and `meta.json` into `out` (created); one summary
/// line per file.
pub fn write_demosaic(set: &DemosaicSet, out: &Path) -> Result<Vec<String>> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let (n, p, b) = (set.count, set.patch, set.bands);
    let mut lines = Vec::new();
    let path = out.join("mosaic.npy");
    write_npy_f32(&path, &[n, 1, p, p], &set.mosaic)?;
    lines.push(summary(&path, "f32", &[n, 1, p, p]));
    let path = out.join("ppi.npy");
    write_npy_f32(&path, &[n, 1, p, p], &set.ppi)?;
    lines.push(summary(&path, "f32", &[n, 1, p, p]));
    let path = out.join("cube.npy");
    write_npy_f32(&path, &[n, b, p, p], &set.cube)?;
    lines.push(summary(&path, "f32", &[n, b, p, p]));
    let meta = json!({
        "kind": "demosaic",
        "sensor": set.sensor,
        "sensor_id": set.sensor_id,
        "pattern": [set.pattern.0, set.pattern.1],
        "bands": b,
        "wavelengths_nm": set.wavelengths_nm,
        "patch": p,
        "count": n,
        "seed": set.seed,
        "ppi": "edge-sensitive pseudo-panchromatic image of each (noisy) mosaic patch, computed on the patch alone (Mihoubi et al. 2017 eq. 23-28; specfuse_core::demosaic::Demosaicer::ppi with refinement), the demosaicing CNNs' guide input",
        "mosaic_convention": "band row*m+col at (y % n, x % m) == (row, col) from the patch origin; cube bands in that (pattern) order",
        "truth": if set.sources.is_empty() {
            "band-integrated white-referenced reflectance x shading (v_b = integral(R S_b) / integral(S_b)) of the NIR camera's centre window, times the patch's gain"
        } else {
            "band-integrated real cube (v_b = integral(R S_b) / integral(S_b)), scaled so that the cube's 99.9th percentile is 1 (`sources[].scale`), clamped at 0, the window under the patch's dihedral transform, times the patch's gain"
        },
        "noise": {
            "model": "mosaic only: x + sigma * N(0,1), sigma = scale * sqrt(a * max(x, 0) + b^2)",
            "a": NOISE_SHOT_A,
            "b": NOISE_READ_B,
            "scale": set.noise_scale,
        },
        "retexture": set.retexture,
        "random_spectra": set.random_spectra,
        "single_spectrum": set.single_spectrum,
        "uncorrected_illumination": set.uncorrected_illumination,
        "absorption_bands_nm_sigma_depth": ABSORPTION_BANDS,
        "gain_range": [GAIN_RANGE.0, GAIN_RANGE.1],
        "window": set.window,
        "step_nm": set.step_nm,
        "scenes": set.renders,
    });
    let mut meta = meta;
    if !set.sources.is_empty() {
        meta["sources"] = json!(set.sources);
        meta["patches"] = json!(set.cube_patches);
        for k in [
            "scenes",
            "window",
            "step_nm",
            "retexture",
            "random_spectra",
            "single_spectrum",
            "uncorrected_illumination",
            "absorption_bands_nm_sigma_depth",
        ] {
            meta.as_object_mut().expect("object").remove(k);
        }
    }
    lines.push(write_json(&out.join("meta.json"), &meta)?);
    Ok(lines)
}

// ---------------------------------------------------------------------------------------
// Stereo pairs
// ---------------------------------------------------------------------------------------

/// What a stereo set is made of.
#[derive(Clone, Debug)]
pub struct StereoOptions {
    pub count: usize,
    pub height: usize,
    pub width: usize,
    /// 1, 2, 4 or 8.
    pub scale: usize,
    pub seed: u64,
    pub tone_curves: bool,
    /// Crops cut from each rendered pair (default: from the area ratio).
    pub crops_per_render: Option<usize>,
    pub right_offset: RightOffset,
}

/// Where the right (VIS) crop is cut relative to the left (NIR) one.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum RightOffset {
    /// The same window in both rectified views: `disp` is the pipeline's disparity.
    #[default]
    None,
    /// Shifted so that the crop's smallest disparity becomes a random 0 to W/8 pixels:
    /// every `disp` is at least 0, as most stereo networks expect.
    Min,
    /// Shifted by the crop's median disparity: `disp` centred on 0.
    Median,
}

impl StereoOptions {
    pub fn new(count: usize, height: usize, width: usize, scale: usize, seed: u64) -> Self {
        StereoOptions {
            count,
            height,
            width,
            scale,
            seed,
            tone_curves: false,
            crops_per_render: None,
            right_offset: RightOffset::None,
        }
    }
}

/// Where one stereo crop came from.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StereoSample {
    /// Index into the set's renders.
    pub render: usize,
    /// Crop origin on the (unflipped) rectified grid at this scale.
    pub crop_x: usize,
    pub crop_y: usize,
    /// The right crop starts this many pixels right of `crop_x` on the VIS rectified grid
    /// (0 unless `--right-offset`): the pipeline's disparity is `disp + right_offset`.
    pub right_offset: i64,
    pub left_curve: Option<String>,
    pub right_curve: Option<String>,
    /// 1st and 99th percentiles of the grey crop before normalisation.
    pub left_range: [f32; 2],
    pub right_range: [f32; 2],
    pub valid_fraction: f64,
    /// Fraction of the valid pixels whose match `x_left - disp` lies inside the right crop.
    pub in_crop_fraction: f64,
    /// Fraction of the crop's pixels occluded in the right view ([`occlusion::OCCLUDED`]).
    pub occluded_fraction: f64,
    pub disp_min: f32,
    pub disp_max: f32,
    pub disp_mean: f32,
}

/// A stereo set in memory; arrays `[count, 1, height, width]`.
#[derive(Clone, Debug)]
pub struct StereoSet {
    pub count: usize,
    pub height: usize,
    pub width: usize,
    pub scale: usize,
    pub seed: u64,
    pub tone_curves: bool,
    pub right_offset: RightOffset,
    pub left: Vec<f32>,
    pub right: Vec<f32>,
    pub disp: Vec<f32>,
    pub valid: Vec<u8>,
    /// [`occlusion`] codes, per pixel of `left`.
    pub occlusion: Vec<u8>,
    pub renders: Vec<SceneDraw>,
    pub samples: Vec<StereoSample>,
    /// Size of the rectified grid at this scale.
    pub grid: (usize, usize),
}

/// The rig's rectified grid and remap tables (the same for every scene).
pub struct StereoGeometry {
    pub rect: Rectification,
    pub vis_cam: RigCamera,
    pub nir_cam: RigCamera,
    pub vis_remap: Vec<[f32; 2]>,
    pub nir_remap: Vec<[f32; 2]>,
}

impl StereoGeometry {
    /// The pipeline's rectification of `sim`'s rig, its grid extended to multiples of `scale`.
    pub fn new(sim: &Simulator, scale: usize) -> Self {
        let rig = sim.calibration();
        let mut rect = Rectification::new(&rig);
        rect.width = rect.width.div_ceil(scale) * scale;
        rect.height = rect.height.div_ceil(scale) * scale;
        let (vis_remap, nir_remap) = std::thread::scope(|s| {
            let v = s.spawn(|| rect.remap_table(&rig.vis, true));
            let n = rect.remap_table(&rig.nir, false);
            (v.join().expect("remap thread"), n)
        });
        StereoGeometry {
            rect,
            vis_cam: sim.vis_cam.clone(),
            nir_cam: sim.nir_cam.clone(),
            vis_remap,
            nir_remap,
        }
    }

    fn same_rig(&self, sim: &Simulator) -> bool {
        let same = |a: &RigCamera, b: &RigCamera| {
            a.model == b.model && a.centre == b.centre && a.rig_from_camera == b.rig_from_camera
        };
        same(&self.vis_cam, &sim.vis_cam) && same(&self.nir_cam, &sim.nir_cam)
    }

    /// The VIS camera's view of the scene point seen by rectified NIR pixel `(u, v)` at
    /// `frame`: `Some((x_vis_rect, y_vis_rect))` where the NIR sensor sees a surface there
    /// (its raw position, from the remap table, inside the image) and the VIS camera sees
    /// the same point (inside its image, not occluded: the test of
    /// [`Simulator::ground_truth`]). The rays are exact: no distortion round trip.
    pub fn vis_rect_of_nir_rect(&self, sim: &Simulator, u: usize, v: usize, frame: u64) -> Option<(f64, f64)> {
        match self.vis_view_of_nir_rect(sim, u, v, frame) {
            VisView::Seen(x, y) => Some((x, y)),
            _ => None,
        }
    }

    /// [`Self::vis_rect_of_nir_rect`], with the reason where the VIS camera does not see
    /// the point.
    pub fn vis_view_of_nir_rect(&self, sim: &Simulator, u: usize, v: usize, frame: u64) -> VisView {
        let Some(dir) = self.nir_ray(u, v) else {
            return VisView::NoSurface;
        };
        match sim.model.intersect(self.nir_cam.centre, dir, frame) {
            Some(hit) => self.vis_view_of_point(sim, hit.point, frame),
            None => VisView::NoSurface,
        }
    }

    /// The rig-frame unit ray of rectified NIR pixel `(u, v)` from the NIR centre; `None`
    /// where its raw position (the remap table's) lies outside the NIR image.
    fn nir_ray(&self, u: usize, v: usize) -> Option<Vector3<f64>> {
        let [rx, ry] = self.nir_remap[v * self.rect.width + u];
        if !self.nir_cam.model.contains(rx as f64, ry as f64, 0.0) {
            return None;
        }
        let r = &self.rect;
        let (u, v) = (u as f64, v as f64);
        let dir_cam = r.rect_from_nir.transpose() * Vector3::new((u - r.cx_nir) / r.f, (v - r.cy) / r.f, 1.0);
        Some((self.nir_cam.rig_from_camera * dir_cam).normalize())
    }

    /// What the VIS camera sees of a rig-frame surface point.
    fn vis_view_of_point(&self, sim: &Simulator, p: Vector3<f64>, frame: u64) -> VisView {
        let pv = self.vis_cam.camera_from_rig(p);
        let Some(q) = self.vis_cam.model.project(pv) else {
            return VisView::OutsideView;
        };
        if !self.vis_cam.model.contains(q.x, q.y, 0.0) {
            return VisView::OutsideView;
        }
        let back = (p - self.vis_cam.centre).normalize();
        // The ray from the VIS centre must reach the point before any other surface (it
        // reaches the point itself unless rounding loses it: hidden either way).
        match sim.model.intersect(self.vis_cam.centre, back, frame) {
            Some(vh) if (vh.point - p).norm() < 1e-6 => {
                let r = &self.rect;
                let pr = r.rect_from_vis * pv;
                VisView::Seen(r.f * pr.x / pr.z + r.cx_vis, r.f * pr.y / pr.z + r.cy)
            }
            _ => VisView::Occluded,
        }
    }
}

/// The rectified grey image of one view, made as the pipeline makes it.
pub fn rectified_grey(
    raw: &[u16],
    dark: &[u16],
    white: &[u16],
    cal: &SensorCalibration,
    remap: &[[f32; 2]],
) -> Vec<f32> {
    let (w, h) = (cal.filter_area.width, cal.filter_area.height);
    let n = w * h;
    let saturation = ((1u32 << cal.bit_depth) - 1) as u16;
    let mut refl = vec![0f32; n];
    let mut flags = vec![0u8; n];
    reflectance_scaled(
        raw,
        1.0,
        &DarkModel::from_one(dark),
        white,
        1.0,
        saturation,
        &mut refl,
        &mut flags,
    );
    let mut cube = Cube::new(w, h, cal.pattern_len());
    Demosaicer::default().run(
        DemosaicMethod::Ppid,
        &refl,
        w,
        h,
        cal.pattern_width,
        cal.pattern_height,
        &mut cube,
    );
    let mut grey = Plane::new(w, h);
    grey_from_cube(&cube, &mut grey);
    let mut rect = vec![0f32; remap.len()];
    remap_bilinear(&grey.data, w, h, remap, &mut rect);
    rect
}

/// Ground-truth disparity `x_vis_rect - x_nir_rect` on the rectified NIR grid (NaN where
/// not valid) and each pixel's [`occlusion`] code.
pub fn rectified_disparity(geo: &StereoGeometry, sim: &Simulator, frame: u64) -> (Vec<f32>, Vec<u8>) {
    let (w, h) = (geo.rect.width, geo.rect.height);
    let mut views = vec![VisView::NoSurface; w * h];
    par_rows(&mut views, w, |v, row| {
        for (u, o) in row.iter_mut().enumerate() {
            *o = geo.vis_view_of_nir_rect(sim, u, v, frame);
        }
    });
    let disp = views
        .iter()
        .enumerate()
        .map(|(i, view)| match view {
            VisView::Seen(xv, _) => (xv - (i % w) as f64) as f32,
            _ => f32::NAN,
        })
        .collect();
    (disp, views.iter().map(|v| v.code()).collect())
}

/// [`occlusion`] codes at scale `k` (`w`, `h` multiples of `k`): visible where the whole
/// box is (as [`downsample_disparity`] keeps a disparity), else the first of occluded,
/// outside the view and unknown that a pixel of the box has.
pub fn downsample_occlusion(src: &[u8], w: usize, h: usize, k: usize) -> Vec<u8> {
    let (wd, hd) = (w / k, h / k);
    let mut out = vec![occlusion::UNKNOWN; wd * hd];
    for yd in 0..hd {
        for xd in 0..wd {
            let mut seen = [false; 4];
            for y in yd * k..(yd + 1) * k {
                for &c in &src[y * w + xd * k..][..k] {
                    seen[c as usize] = true;
                }
            }
            let code = if !seen[1] && !seen[2] && !seen[3] {
                occlusion::VISIBLE
            } else {
                (1..4).find(|&c| seen[c]).expect("a code other than visible") as u8
            };
            out[yd * wd + xd] = code;
        }
    }
    out
}

/// Box filter by `k` (`w`, `h` multiples of `k`): the mean of the finite samples where at
/// least half are finite, else NaN.
pub fn downsample_grey(src: &[f32], w: usize, h: usize, k: usize) -> Vec<f32> {
    let (wd, hd) = (w / k, h / k);
    let mut out = vec![f32::NAN; wd * hd];
    for yd in 0..hd {
        for xd in 0..wd {
            let (mut s, mut c) = (0f64, 0usize);
            for y in yd * k..(yd + 1) * k {
                for &v in &src[y * w + xd * k..][..k] {
                    if v.is_finite() {
                        s += v as f64;
                        c += 1;
                    }
                }
            }
            if 2 * c >= k * k {
                out[yd * wd + xd] = (s / c as f64) as f32;
            }
        }
    }
    out
}

/// Disparity at scale `k`: the box mean divided by `k`, NaN unless the whole box is valid.
pub fn downsample_disparity(src: &[f32], w: usize, h: usize, k: usize) -> Vec<f32> {
    let (wd, hd) = (w / k, h / k);
    let mut out = vec![f32::NAN; wd * hd];
    for yd in 0..hd {
        for xd in 0..wd {
            let mut s = 0f64;
            let mut all = true;
            for y in yd * k..(yd + 1) * k {
                for &v in &src[y * w + xd * k..][..k] {
                    all &= v.is_finite();
                    s += v as f64;
                }
            }
            if all {
                out[yd * wd + xd] = (s / (k * k) as f64 / k as f64) as f32;
            }
        }
    }
    out
}

/// Normalises to `[0, 1]` by the 1st / 99th percentiles (clamped); returns them.
fn normalise(v: &mut [f32]) -> [f32; 2] {
    let (lo, hi) = (quantile(v, 0.01), quantile(v, 0.99));
    let span = if hi > lo { hi - lo } else { 1.0 };
    for x in v.iter_mut() {
        *x = ((*x - lo) / span).clamp(0.0, 1.0);
    }
    [lo, hi]
}

/// One rendered pair at the set's scale: grey views and disparity on the rectified grid.
struct StereoRender {
    w: usize,
    h: usize,
    left: Vec<f32>,
    right: Vec<f32>,
    disp: Vec<f32>,
    occlusion: Vec<u8>,
}

fn render_pair(geo: &StereoGeometry, sim: &Simulator, draw: &SceneDraw, scale: usize) -> StereoRender {
    use specfuse_core::pipeline::Camera;
    let refs = sim.pipeline_references();
    let ((vis_grey, nir_grey), (disp, occ)) = std::thread::scope(|s| {
        let views = s.spawn(|| {
            std::thread::scope(|s2| {
                let vis = s2.spawn(|| {
                    let raw = sim.raw_frame(Camera::Vis, draw.frame);
                    rectified_grey(&raw.data, &refs.vis_dark, &refs.vis_white, &sim.vis.cal, &geo.vis_remap)
                });
                let raw = sim.raw_frame(Camera::Nir, draw.frame);
                let nir = rectified_grey(&raw.data, &refs.nir_dark, &refs.nir_white, &sim.nir.cal, &geo.nir_remap);
                (vis.join().expect("vis view"), nir)
            })
        });
        let disp = rectified_disparity(geo, sim, draw.frame);
        (views.join().expect("views"), disp)
    });
    let (w, h) = (geo.rect.width, geo.rect.height);
    StereoRender {
        w: w / scale,
        h: h / scale,
        left: downsample_grey(&nir_grey, w, h, scale),
        right: downsample_grey(&vis_grey, w, h, scale),
        disp: downsample_disparity(&disp, w, h, scale),
        occlusion: downsample_occlusion(&occ, w, h, scale),
    }
}

/// Renders and cuts a stereo set (see the module docs); `progress` gets a line per render.
pub fn stereo_set(data: &Path, opts: &StereoOptions, progress: &(dyn Fn(&str) + Sync)) -> Result<StereoSet> {
    let k = opts.scale;
    if ![1, 2, 4, 8].contains(&k) {
        bail!("--scale {k} must be 1, 2, 4 or 8");
    }
    if opts.count == 0 || opts.height == 0 || opts.width == 0 {
        bail!("--count and --size must be positive");
    }
    let (ch, cw) = (opts.height, opts.width);
    // The rectified grid is the NIR image's size (extended to a multiple of the scale).
    let nir = crate::render::paper_rig().1.model;
    let (gw, gh) = (nir.width.div_ceil(k), nir.height.div_ceil(k));
    if cw > gw || ch > gh {
        bail!("--size {ch}x{cw} does not fit the rectified grid at scale {k} ({gh}x{gw}, HxW)");
    }
    let mut geo: Option<StereoGeometry> = None;
    let mut out = StereoSet {
        count: opts.count,
        height: ch,
        width: cw,
        scale: k,
        seed: opts.seed,
        tone_curves: opts.tone_curves,
        right_offset: opts.right_offset,
        left: Vec::with_capacity(opts.count * ch * cw),
        right: Vec::with_capacity(opts.count * ch * cw),
        disp: Vec::with_capacity(opts.count * ch * cw),
        valid: Vec::with_capacity(opts.count * ch * cw),
        occlusion: Vec::with_capacity(opts.count * ch * cw),
        renders: Vec::new(),
        samples: Vec::new(),
        grid: (0, 0),
    };
    let mut barren = 0;
    let mut r = 0u64;
    while out.samples.len() < opts.count {
        let mut rng = Rng::new(&[opts.seed, 0x0057_E2E0, r]);
        let draw = SceneDraw::random(&mut rng);
        let t = std::time::Instant::now();
        let sim = Simulator::new(&draw.scene(), data)?;
        let g = match &geo {
            Some(g) => {
                assert!(g.same_rig(&sim), "every scene is rendered with the paper's rig");
                g
            }
            None => geo.insert(StereoGeometry::new(&sim, k)),
        };
        let rp = render_pair(g, &sim, &draw, k);
        let (w, h) = (rp.w, rp.h);
        out.grid = (w, h);
        assert!(cw <= w && ch <= h, "the grid is the NIR image's size");
        let per = opts.crops_per_render.unwrap_or_else(|| {
            let ratio = (w * h) as f64 / (cw * ch) as f64;
            (ratio.floor() as usize).max(1)
        });
        let want = per.min(opts.count - out.samples.len());
        let render_index = out.renders.len();
        let mut got = 0;
        let mut used: Vec<(usize, usize)> = Vec::new();
        for _attempt in 0..64 * want {
            if got == want {
                break;
            }
            let (x0, y0) = (below(&mut rng, w - cw + 1), below(&mut rng, h - ch + 1));
            if used.contains(&(x0, y0)) {
                continue;
            }
            let mut left = vec![0f32; ch * cw];
            let mut disp = vec![f32::NAN; ch * cw];
            let mut occ = vec![occlusion::UNKNOWN; ch * cw];
            let mut finite = true;
            for y in 0..ch {
                for x in 0..cw {
                    let src = (y0 + y) * w + x0 + x;
                    let dst = y * cw + (cw - 1 - x);
                    left[dst] = rp.left[src];
                    disp[dst] = rp.disp[src];
                    occ[dst] = rp.occlusion[src];
                    finite &= rp.left[src].is_finite();
                }
            }
            let nvalid = disp.iter().filter(|d| d.is_finite()).count();
            let valid_fraction = nvalid as f64 / (ch * cw) as f64;
            if !finite || valid_fraction < MIN_VALID_FRACTION {
                continue;
            }
            // Where the right crop starts on the VIS rectified grid, relative to the left's.
            let offset: i64 = match opts.right_offset {
                RightOffset::None => 0,
                RightOffset::Min => {
                    let lo = disp
                        .iter()
                        .copied()
                        .filter(|d| d.is_finite())
                        .fold(f32::INFINITY, f32::min);
                    lo.floor() as i64 - below(&mut rng, cw / 8 + 1) as i64
                }
                RightOffset::Median => quantile(&disp, 0.5).round() as i64,
            };
            let xr0 = x0 as i64 + offset;
            if xr0 < 0 || xr0 as usize + cw > w {
                continue;
            }
            let xr0 = xr0 as usize;
            let mut right = vec![0f32; ch * cw];
            for y in 0..ch {
                for x in 0..cw {
                    right[y * cw + (cw - 1 - x)] = rp.right[(y0 + y) * w + xr0 + x];
                }
            }
            if !right.iter().all(|v| v.is_finite()) {
                continue;
            }
            disp.iter_mut().for_each(|d| *d -= offset as f32);
            used.push((x0, y0));
            let left_range = normalise(&mut left);
            let right_range = normalise(&mut right);
            let (mut lc, mut rc) = (None, None);
            if opts.tone_curves {
                let (a, b) = (ToneCurve::random(&mut rng), ToneCurve::random(&mut rng));
                left.iter_mut().for_each(|v| *v = a.apply(*v));
                right.iter_mut().for_each(|v| *v = b.apply(*v));
                (lc, rc) = (Some(a.name()), Some(b.name()));
            }
            let dv: Vec<f32> = disp.iter().copied().filter(|d| d.is_finite()).collect();
            let in_crop = disp
                .iter()
                .enumerate()
                .filter(|(i, d)| d.is_finite() && (0.0..=(cw - 1) as f32).contains(&((i % cw) as f32 - **d)))
                .count();
            let mean = dv.iter().map(|&d| d as f64).sum::<f64>() / dv.len() as f64;
            out.samples.push(StereoSample {
                render: render_index,
                crop_x: x0,
                crop_y: y0,
                right_offset: offset,
                left_curve: lc,
                right_curve: rc,
                left_range,
                right_range,
                valid_fraction,
                in_crop_fraction: in_crop as f64 / dv.len() as f64,
                occluded_fraction: occ.iter().filter(|&&c| c == occlusion::OCCLUDED).count() as f64 / occ.len() as f64,
                disp_min: dv.iter().copied().fold(f32::INFINITY, f32::min),
                disp_max: dv.iter().copied().fold(f32::NEG_INFINITY, f32::max),
                disp_mean: mean as f32,
            });
            out.left.extend_from_slice(&left);
            out.right.extend_from_slice(&right);
            out.valid.extend(disp.iter().map(|d| d.is_finite() as u8));
            out.occlusion.extend_from_slice(&occ);
            out.disp.extend_from_slice(&disp);
            got += 1;
        }
        progress(&format!(
            "render {}: {} seed {} at {:.3} m, frame {}: {got} crop(s), {}/{} ({:.1} s)",
            r + 1,
            draw.scene,
            draw.seed,
            draw.distance_m,
            draw.frame,
            out.samples.len(),
            opts.count,
            t.elapsed().as_secs_f64()
        ));
        out.renders.push(draw);
        r += 1;
        barren = if got == 0 { barren + 1 } else { 0 };
        if barren >= 16 {
            bail!(
                "16 renders in a row gave no {ch}x{cw} crop with finite images and {:.0} % valid disparity; use a smaller --size",
                MIN_VALID_FRACTION * 100.0
            );
        }
    }
    Ok(out)
}

/// Disparity statistics over the valid pixels: (min, max, mean).
pub fn disparity_stats(disp: &[f32]) -> (f32, f32, f64) {
    let (mut lo, mut hi, mut s, mut n) = (f32::INFINITY, f32::NEG_INFINITY, 0f64, 0usize);
    for &d in disp.iter().filter(|d| d.is_finite()) {
        lo = lo.min(d);
        hi = hi.max(d);
        s += d as f64;
        n += 1;
    }
    (lo, hi, s / n.max(1) as f64)
}

/// Writes `left.npy`, `right.npy`, `disp.npy`, `valid.npy`, `occlusion.npy` and
/// `meta.json` into `out` (created); one summary line per file.
pub fn write_stereo(set: &StereoSet, out: &Path) -> Result<Vec<String>> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let shape = [set.count, 1, set.height, set.width];
    let mut lines = Vec::new();
    for (name, data) in [
        ("left.npy", &set.left),
        ("right.npy", &set.right),
        ("disp.npy", &set.disp),
    ] {
        let path = out.join(name);
        write_npy_f32(&path, &shape, data)?;
        lines.push(summary(&path, "f32", &shape));
    }
    for (name, data) in [("valid.npy", &set.valid), ("occlusion.npy", &set.occlusion)] {
        let path = out.join(name);
        write_npy_u8(&path, &shape, data)?;
        lines.push(summary(&path, "u8", &shape));
    }
    let mut codes = [0usize; 4];
    set.occlusion.iter().for_each(|&c| codes[c as usize] += 1);
    let share = |c: usize| codes[c] as f64 / set.occlusion.len().max(1) as f64;
    let (lo, hi, mean) = disparity_stats(&set.disp);
    let valid = set.valid.iter().map(|&v| v as f64).sum::<f64>() / set.valid.len().max(1) as f64;
    let meta = json!({
        "kind": "stereo",
        "size": [set.height, set.width],
        "scale": set.scale,
        "count": set.count,
        "seed": set.seed,
        "tone_curves": set.tone_curves,
        "right_offset": set.right_offset,
        "convention": STEREO_CONVENTION,
        "grey": "pipeline grey (reflectance, PPID demosaic, mean of mean-normalised bands), rectified, box-filtered by scale, each crop normalised to [0,1] by its own 1st/99th percentiles, then the tone curve if any",
        "rectified_grid": [set.grid.1, set.grid.0],
        "disparity": {"min": lo, "max": hi, "mean": mean, "valid_fraction": valid},
        "occlusion": {
            "legend": occlusion::LEGEND,
            "visible_fraction": share(0),
            "occluded_fraction": share(1),
            "outside_view_fraction": share(2),
            "unknown_fraction": share(3),
        },
        "renders": set.renders,
        "samples": set.samples,
    });
    lines.push(write_json(&out.join("meta.json"), &meta)?);
    Ok(lines)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data() -> PathBuf {
        crate::data::locate(None).unwrap()
    }

    fn quiet(_: &str) {}

    #[test]
    fn patches_of_a_real_cube_follow_their_records_and_avoid_invalid_pixels() {
        // A flat spectrum times a spatial pattern: every band integrates to the pattern.
        let (w, h) = (40usize, 36usize);
        let wl: Vec<f64> = (0..121).map(|k| 400.0 + 5.0 * k as f64).collect();
        let f = |x: usize, y: usize| 1.0 + ((x * 7 + y * 3) % 11) as f32;
        let nan = (25usize, 20usize);
        let mut values = vec![0f32; wl.len() * w * h];
        for b in 0..wl.len() {
            for y in 0..h {
                for x in 0..w {
                    values[b * w * h + y * w + x] = if (x, y) == nan && b == 60 {
                        f32::NAN
                    } else {
                        250.0 * f(x, y)
                    };
                }
            }
        }
        let dir = std::env::temp_dir().join(format!("specfuse-realcube-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let hdr = dir.join("pattern.hdr");
        let header = specfuse_proto::files::EnviHeader {
            samples: w,
            lines: h,
            bands: wl.len(),
            wavelength: wl,
            fwhm: vec![],
            description: "test".into(),
            band_names: vec![],
        };
        specfuse_proto::files::write_envi(&hdr, &header, &values).unwrap();
        let mut opts = DemosaicOptions::new(40, 8, 3);
        opts.noise_scale = 0.0;
        let set = demosaic_set_from_cubes(
            &SensorChoice::Vis,
            &data(),
            std::slice::from_ref(&hdr),
            false,
            &opts,
            &quiet,
        )
        .unwrap();
        std::fs::remove_dir_all(&dir).ok();
        let (p, b, np) = (set.patch, set.bands, 64);
        assert_eq!((p, b, set.cube_patches.len()), (8, 16, 40));
        let scale = set.sources[0].scale as f32;
        assert!(
            (scale * 250.0 * 11.0 - 1.0).abs() < 0.01,
            "99.9th percentile to 1: {scale}"
        );
        let cal = SensorChoice::Vis.load(&data()).unwrap();
        let mut transforms = std::collections::BTreeSet::new();
        for (k, r) in set.cube_patches.iter().enumerate() {
            transforms.insert(r.transform);
            let covers = |(u, v): (usize, usize)| (r.x..r.x + p).contains(&u) && (r.y..r.y + p).contains(&v);
            assert!(!covers(nan), "patch {k} covers the NaN pixel: {r:?}");
            for y in 0..p {
                for x in 0..p {
                    let (u, v) = transformed(x, y, p, r.transform);
                    let want = r.gain as f32 * scale * 250.0 * f(r.x + u, r.y + v);
                    for band in 0..b {
                        let got = set.cube[k * b * np + band * np + y * p + x];
                        assert!(
                            (got - want).abs() < 1e-4 * want,
                            "patch {k} band {band} ({x},{y}): {got} vs {want}"
                        );
                    }
                    let m = set.mosaic[k * np + y * p + x];
                    assert_eq!(
                        m,
                        set.cube[k * b * np + cal.band_at(x, y) * np + y * p + x],
                        "noise-free mosaic"
                    );
                }
            }
        }
        assert!(transforms.len() >= 6, "dihedral transforms drawn: {transforms:?}");
        // A cube smaller than a patch is refused by name.
        let mut big = DemosaicOptions::new(4, 64, 3);
        big.noise_scale = 0.0;
        std::fs::create_dir_all(&dir).unwrap();
        specfuse_proto::files::write_envi(&hdr, &header, &values).unwrap();
        let e = demosaic_set_from_cubes(
            &SensorChoice::Vis,
            &data(),
            std::slice::from_ref(&hdr),
            false,
            &big,
            &quiet,
        )
        .unwrap_err();
        std::fs::remove_dir_all(&dir).ok();
        assert!(
            format!("{e:#}").contains("pattern.hdr") && format!("{e:#}").contains("smaller than one 64x64 patch"),
            "{e:#}"
        );
    }

    #[test]
    fn downsampling_and_normalisation_hand_computed() {
        let src = [1.0, 3.0, 5.0, f32::NAN, 2.0, 2.0, 7.0, 9.0];
        assert_eq!(downsample_grey(&src, 4, 2, 2), vec![2.0, 7.0]);
        let d = downsample_disparity(&src, 4, 2, 2);
        assert_eq!(d[0], 1.0); // mean 2 at scale 2
        assert!(d[1].is_nan());
        let mut v: Vec<f32> = (0..101).map(|i| i as f32).collect();
        assert_eq!(normalise(&mut v), [1.0, 99.0]);
        assert_eq!((v[0], v[50], v[100]), (0.0, 0.5, 1.0));
    }

    #[test]
    fn retexturing_mixes_the_cubes_own_spectra_with_pixel_scale_detail() {
        // A smooth cube: two spectra blended by a slow ramp, no pixel-scale detail.
        let (w, h, bands) = (64, 48, 6);
        let (n, a, b) = (
            w * h,
            [0.2f32, 0.3, 0.5, 0.6, 0.4, 0.3],
            [0.7f32, 0.6, 0.2, 0.1, 0.3, 0.5],
        );
        let mut cube = vec![0f32; bands * n];
        for y in 0..h {
            for x in 0..w {
                let t = x as f32 / (w - 1) as f32;
                for k in 0..bands {
                    cube[k * n + y * w + x] = (1.0 - t) * a[k] + t * b[k];
                }
            }
        }
        // Pixel-scale detail, free of the image's contrast: the mean |difference| of
        // neighbours over that of pixels 8 apart (1/8 on a ramp, about 1 on noise).
        let detail = |c: &[f32]| {
            let mean_diff = |k: usize| {
                let d: f64 = (0..h)
                    .flat_map(|y| (k..w).map(move |x| (y, x)))
                    .map(|(y, x)| (c[y * w + x] - c[y * w + x - k]).abs() as f64)
                    .sum();
                d / (h * (w - k)) as f64
            };
            mean_diff(1) / mean_diff(8)
        };
        let before = detail(&cube[..n]);
        assert!((before - 0.125).abs() < 1e-3, "{before}");
        let (mut one, mut two) = (cube.clone(), cube.clone());
        for seed in 0..8 {
            retexture(&mut one, bands, w, h, Default::default(), &mut Rng::new(&[seed, 1]));
            retexture(&mut two, bands, w, h, Default::default(), &mut Rng::new(&[seed, 1]));
            assert_eq!(one, two, "seed {seed}: not deterministic");
            // Pixel-scale detail where there was none.
            // (0.22-0.68 over these eight draws: the soft blends carry the least.)
            let after = detail(&one[..n]);
            assert!(after > 0.2, "seed {seed}: detail {after}, {before} before");
            // Every spectrum is a shaded mixture of the cube's own: within its range.
            let hi = a.iter().chain(&b).fold(0f32, |m, &v| m.max(v));
            assert!(
                one.iter().all(|&v| (0.0..=hi + 1e-6).contains(&v)),
                "seed {seed}: out of range"
            );
            one.clone_from(&cube);
            two.clone_from(&cube);
        }
    }

    #[test]
    fn retexture_options_reshape_spectra_and_make_uniform_renders() {
        // Two flat spectra on a 40-sample grid, blended by a ramp.
        let (w, h, bands) = (32, 32, 40);
        let n = w * h;
        let mut cube = vec![0f32; bands * n];
        for i in 0..n {
            let t = (i % w) as f32 / (w - 1) as f32;
            for k in 0..bands {
                cube[k * n + i] = 0.3 + 0.4 * t;
            }
        }
        let hi = 0.7f32;
        let spectrum = |c: &[f32], i: usize| -> Vec<f32> { (0..bands).map(|k| c[k * n + i]).collect() };
        // Shape: the ratio of the largest to the smallest sample, 1 for a flat spectrum.
        let contrast = |s: &[f32]| {
            let (lo, top) = s.iter().fold((f32::MAX, 0f32), |(a, b), &v| (a.min(v), b.max(v)));
            top / lo.max(1e-6)
        };
        let (mut reshaped, mut uniform) = (0, 0);
        for seed in 0..16 {
            let mut one = cube.clone();
            let opts = RetextureOptions {
                random_spectra: 1.0,
                single_spectrum: 0.5,
            };
            retexture(&mut one, bands, w, h, opts, &mut Rng::new(&[seed, 2]));
            assert!(
                one.iter().all(|&v| (0.0..=hi).contains(&v)),
                "seed {seed}: out of 0..={hi}"
            );
            let spectra: Vec<Vec<f32>> = (0..n).step_by(37).map(|i| spectrum(&one, i)).collect();
            // The endmembers re-shaped: the flat spectra are flat no more.
            if spectra.iter().any(|s| contrast(s) > 1.1) {
                reshaped += 1;
            }
            // One endmember: every pixel is the same spectrum up to its shading.
            let r0 = spectra[0].iter().map(|v| v / spectra[0][0]).collect::<Vec<_>>();
            if spectra
                .iter()
                .all(|s| s.iter().zip(&r0).all(|(v, r)| (v / s[0] - r).abs() < 1e-4))
            {
                uniform += 1;
            }
        }
        assert_eq!(reshaped, 16, "every render's spectra re-shaped");
        // One spectrum alone: a flat one comes out with its shape changed (max / min over
        // the samples), within 0..=hi.
        for seed in 0..16 {
            let mut e = vec![0.4f32; bands];
            reshape_spectrum(&mut e, hi, &mut Rng::new(&[seed, 3]));
            assert!(
                e.iter().all(|&v| (0.0..=hi).contains(&v)),
                "seed {seed}: out of 0..={hi}"
            );
            assert!(contrast(&e) > 1.2, "seed {seed}: {e:?} hardly re-shaped");
        }
        assert!(
            (4..=12).contains(&uniform),
            "{uniform} of 16 renders spectrally uniform (chance 0.5)"
        );
    }

    /// Small demosaicing sets: deterministic, shaped as documented, and the mosaic is the
    /// truth sampled at the convention's positions plus noise of the documented size.
    #[test]
    fn demosaic_patches_follow_the_mosaic_convention() {
        let data = data();
        let mut opts = DemosaicOptions::new(6, 17, 7);
        opts.window = 96;
        opts.patches_per_render = 3;
        let set = demosaic_set(&SensorChoice::Nir, &data, &opts, &quiet).unwrap();
        assert_eq!((set.patch, set.bands, set.pattern), (15, 25, (5, 5)));
        assert_eq!(set.mosaic.len(), 6 * 15 * 15);
        assert_eq!(set.cube.len(), 6 * 25 * 15 * 15);
        assert_eq!(set.renders.len(), 2);
        assert_ne!(set.renders[0].draw, set.renders[1].draw);
        let cal = crate::units::nir_unit(&data).unwrap();
        let (p, np) = (set.patch, 15 * 15);
        let (mut sum_abs, mut sum_sigma) = (0f64, 0f64);
        for k in 0..6 {
            for y in 0..p {
                for x in 0..p {
                    let t = set.cube[k * 25 * np + cal.band_at(x, y) * np + y * p + x];
                    let m = set.mosaic[k * np + y * p + x];
                    sum_abs += (m - t).abs() as f64;
                    sum_sigma += noise_sigma(t, 1.0);
                }
            }
        }
        // E|N(0, s)| = s sqrt(2 / pi).
        let ratio = sum_abs / (sum_sigma * (2.0 / std::f64::consts::PI).sqrt());
        assert!(
            (0.85..1.15).contains(&ratio),
            "mean |mosaic - truth| / expected = {ratio}"
        );
        let truth_mean = set.cube.iter().map(|&v| v as f64).sum::<f64>() / set.cube.len() as f64;
        assert!((0.05..2.0).contains(&truth_mean), "{truth_mean}");
        for r in &set.renders {
            for pr in &r.patches {
                assert!(pr.x % 5 == 0 && pr.y % 5 == 0 && pr.x + p <= 96 && pr.y + p <= 96);
                assert!((GAIN_RANGE.0..=GAIN_RANGE.1).contains(&pr.gain));
            }
        }
        // Same seed, same bytes; other seed, other bytes.
        let dir = std::env::temp_dir().join(format!("hil-sim-dataset-dm-{}", std::process::id()));
        let lines = write_demosaic(&set, &dir.join("a")).unwrap();
        assert_eq!(lines.len(), 4);
        // Each patch's guide is the edge's PPI of that patch's mosaic.
        let np = p * p;
        let last = set.count - 1;
        let mut want = vec![0f32; np];
        Demosaicer::default().ppi(&set.mosaic[last * np..][..np], p, p, 5, 5, true, &mut want);
        assert_eq!(&set.ppi[last * np..][..np], &want[..]);
        let again = demosaic_set(&SensorChoice::Nir, &data, &opts, &quiet).unwrap();
        write_demosaic(&again, &dir.join("b")).unwrap();
        for f in ["mosaic.npy", "ppi.npy", "cube.npy", "meta.json"] {
            assert!(
                std::fs::read(dir.join("a").join(f)).unwrap() == std::fs::read(dir.join("b").join(f)).unwrap(),
                "{f} differs between two runs with one seed"
            );
        }
        let m = specfuse_proto::files::read_npy(&dir.join("a/cube.npy")).unwrap();
        assert_eq!(m.shape, vec![6, 25, 15, 15]);
        let meta: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("a/meta.json")).unwrap()).unwrap();
        assert_eq!(meta["pattern"], json!([5, 5]));
        assert_eq!(meta["wavelengths_nm"].as_array().unwrap().len(), 25);
        assert_eq!(meta["scenes"].as_array().unwrap().len(), 2);
        opts.seed = 8;
        opts.count = 3;
        let other = demosaic_set(&SensorChoice::Vis, &data, &opts, &quiet).unwrap();
        assert_eq!((other.patch, other.bands), (16, 16));
        assert_ne!(other.renders[0].draw, set.renders[0].draw);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn an_uncorrected_illumination_scales_each_band_of_a_render_alike() {
        // The spectrum: positive, mean 1, and a full-depth O2-A dip is deepest at 762 nm.
        let wl: Vec<f64> = (0..121).map(|i| 400.0 + 5.0 * i as f64).collect();
        for seed in 0..20 {
            let e = uncorrected_illumination(&wl, &mut Rng::new(&[seed, 9]));
            let mean = e.iter().map(|&v| v as f64).sum::<f64>() / e.len() as f64;
            assert!(
                (mean - 1.0).abs() < 1e-5 && e.iter().all(|&v| v > 0.0),
                "seed {seed}: mean {mean}"
            );
            assert!(e.iter().all(|v| v.is_finite()));
        }
        // Same seed with and without: the same draws, patches and gains; the cube of a
        // render under it is the white-referenced one times one factor per band, the same
        // at every pixel (within the band integration's rounding).
        let data = data();
        let mut opts = DemosaicOptions::new(6, 15, 11);
        opts.window = 64;
        opts.patches_per_render = 3;
        opts.noise_scale = 0.0;
        let plain = demosaic_set(&SensorChoice::Nir, &data, &opts, &quiet).unwrap();
        opts.uncorrected_illumination = 1.0;
        let lit = demosaic_set(&SensorChoice::Nir, &data, &opts, &quiet).unwrap();
        let np = plain.patch * plain.patch;
        let mut spread = 0f64;
        let mut factors = Vec::new();
        for (r, (a, b)) in plain.renders.iter().zip(&lit.renders).enumerate() {
            assert_eq!((&a.draw, &a.patches), (&b.draw, &b.patches));
            assert!(!a.uncorrected_illumination && b.uncorrected_illumination);
            for band in 0..25 {
                let mut ratios = Vec::new();
                for k in r * 3..r * 3 + 3 {
                    let off = k * 25 * np + band * np;
                    for (&x, &y) in plain.cube[off..][..np].iter().zip(&lit.cube[off..][..np]) {
                        if x > 0.02 {
                            ratios.push(y as f64 / x as f64);
                        }
                    }
                }
                let (lo, hi) = ratios.iter().fold((f64::MAX, 0f64), |(l, h), &q| (l.min(q), h.max(q)));
                spread = spread.max(hi / lo - 1.0);
                factors.push((lo + hi) / 2.0);
            }
        }
        assert!(
            spread < 0.02,
            "a band's factor varies by {spread} over a render's pixels"
        );
        let (lo, hi) = factors.iter().fold((f64::MAX, 0f64), |(l, h), &q| (l.min(q), h.max(q)));
        assert!(
            hi / lo > 1.2,
            "the illumination changes the spectrum's shape ({lo}..{hi})"
        );
        // The meta records it per render.
        let dir = std::env::temp_dir().join(format!("hil-sim-dataset-ui-{}", std::process::id()));
        write_demosaic(&lit, &dir).unwrap();
        let meta: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("meta.json")).unwrap()).unwrap();
        assert_eq!(meta["uncorrected_illumination"], json!(1.0));
        assert_eq!(meta["scenes"][0]["uncorrected_illumination"], json!(true));
        std::fs::remove_dir_all(&dir).ok();
    }

    fn zncc(a: &[f32], b: &[f32]) -> f64 {
        let n = a.len() as f64;
        let (ma, mb) = (
            a.iter().map(|&v| v as f64).sum::<f64>() / n,
            b.iter().map(|&v| v as f64).sum::<f64>() / n,
        );
        let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
        for (&x, &y) in a.iter().zip(b) {
            let (x, y) = (x as f64 - ma, y as f64 - mb);
            sab += x * y;
            saa += x * x;
            sbb += y * y;
        }
        sab / (saa * sbb).sqrt().max(1e-12)
    }

    /// ZNCC between `left` and `right` sampled at `x - (sign * disp + dx)` over valid pixels
    /// whose match lies inside the crop.
    fn warp_zncc(set: &StereoSet, k: usize, sign: f32, dx: f64, mask_from: &[f32]) -> f64 {
        let (h, w) = (set.height, set.width);
        let off = k * h * w;
        let (l, r, d) = (
            &set.left[off..][..h * w],
            &set.right[off..][..h * w],
            &mask_from[off..][..h * w],
        );
        let (mut a, mut b) = (Vec::new(), Vec::new());
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                if !d[i].is_finite() {
                    continue;
                }
                let xr = x as f64 - (sign * set.disp[off + i]) as f64 - dx;
                if let Some(v) = specfuse_core::image::sample_bilinear(r, w, h, xr, y as f64) {
                    a.push(l[i]);
                    b.push(v);
                }
            }
        }
        assert!(a.len() > h * w / 4, "too few in-crop matches: {}", a.len());
        zncc(&a, &b)
    }

    /// A small stereo set: one full-size render pair (seed 23 draws a tissue scene near
    /// the convergence distance, so most matches stay inside 64-pixel crops at scale 8).
    fn small_stereo(tone: bool) -> StereoSet {
        let mut opts = StereoOptions::new(4, 48, 64, 8, 23);
        opts.tone_curves = tone;
        stereo_set(&data(), &opts, &quiet).unwrap()
    }

    #[test]
    fn the_occlusion_codes_follow_the_scene_geometry() {
        let sim = Simulator::new(&Scene::builtin("tissue").unwrap(), &data()).unwrap();
        let geo = StereoGeometry::new(&sim, 8);
        let (w, h) = (geo.rect.width, geo.rect.height);
        let (u, v) = (w / 2, h / 2);
        let VisView::Seen(xv, _) = geo.vis_view_of_nir_rect(&sim, u, v, 0) else {
            panic!("the VIS camera sees the centre of the tissue")
        };
        let dir = geo.nir_ray(u, v).unwrap();
        let hit = sim.model.intersect(geo.nir_cam.centre, dir, 0).unwrap();
        assert!(matches!(geo.vis_view_of_point(&sim, hit.point, 0), VisView::Seen(x, _) if x == xv));
        // 2 cm behind the surface on the NIR ray: inside the VIS image, hidden by the tissue.
        assert_eq!(
            geo.vis_view_of_point(&sim, hit.point + 0.02 * dir, 0),
            VisView::Occluded
        );
        // 1 m to the side: outside the VIS image.
        let aside = hit.point + Vector3::new(1.0, 0.0, 0.0);
        assert_eq!(geo.vis_view_of_point(&sim, aside, 0), VisView::OutsideView);
        // Codes at scale: visible only where the whole box is; else occluded, outside, unknown.
        let src = [0, 0, 0, 2, 3, 3, 1, 2, 0, 0, 0, 0, 0, 3, 3, 3];
        assert_eq!(downsample_occlusion(&src, 8, 2, 2), [0, 2, 3, 1]);
    }

    #[test]
    fn stereo_pairs_warp_onto_each_other_and_follow_the_convention() {
        let set = small_stereo(false);
        // The occlusion codes and the disparity agree: visible exactly where valid.
        assert_eq!(set.occlusion.len(), set.valid.len());
        for (o, v) in set.occlusion.iter().zip(&set.valid) {
            assert_eq!(*o == occlusion::VISIBLE, *v == 1);
        }
        assert_eq!(set.renders.len(), 1);
        assert_eq!(set.grid, (256, 136));
        assert_eq!(set.left.len(), 4 * 48 * 64);
        assert_eq!(set.valid.len(), set.disp.len());
        for (v, d) in set.valid.iter().zip(&set.disp) {
            assert_eq!(*v == 1, d.is_finite());
        }
        assert!(set.left.iter().chain(&set.right).all(|v| (0.0..=1.0).contains(v)));
        let zero: Vec<f32> = set.disp.iter().map(|d| d * 0.0).collect();
        for k in 0..set.count {
            let s = &set.samples[k];
            assert!(s.valid_fraction >= MIN_VALID_FRACTION && s.left_curve.is_none());
            // Warping right by disp with the documented sign (x_right = x_left - disp)
            // beats no warp and the opposite sign, and a sub-pixel offset does not help.
            let with = warp_zncc(&set, k, 1.0, 0.0, &set.disp);
            let mut s0 = set.clone();
            s0.disp = zero.clone();
            let none = warp_zncc(&s0, k, 1.0, 0.0, &set.disp);
            let opposite = warp_zncc(&set, k, -1.0, 0.0, &set.disp);
            let shifted = [-1.0, -0.5, 0.5, 1.0].map(|dx| warp_zncc(&set, k, 1.0, dx, &set.disp));
            eprintln!(
                "crop {k}: ZNCC warped {with:.3}, unwarped {none:.3}, opposite {opposite:.3}, +-0.5/1 px {shifted:.3?}; disp {:.1}..{:.1}",
                s.disp_min, s.disp_max
            );
            assert!(
                s.disp_max - s.disp_min > 0.5 || s.disp_min.abs() > 2.0,
                "a flat zero disparity tests nothing"
            );
            assert!(with > 0.7, "crop {k}: warped ZNCC {with}");
            assert!(
                with > none + 0.1 && with > opposite + 0.1,
                "crop {k}: {with} vs {none} / {opposite}"
            );
            assert!(
                shifted.iter().all(|&z| z < with + 0.01),
                "crop {k}: a shifted warp fits better: {shifted:?}"
            );
        }
    }

    #[test]
    fn stereo_sets_are_deterministic_and_tone_curved_pairs_still_correlate() {
        let a = small_stereo(true);
        let dir = std::env::temp_dir().join(format!("hil-sim-dataset-st-{}", std::process::id()));
        let lines = write_stereo(&a, &dir.join("a")).unwrap();
        assert_eq!(lines.len(), 6);
        write_stereo(&small_stereo(true), &dir.join("b")).unwrap();
        for f in [
            "left.npy",
            "right.npy",
            "disp.npy",
            "valid.npy",
            "occlusion.npy",
            "meta.json",
        ] {
            assert!(
                std::fs::read(dir.join("a").join(f)).unwrap() == std::fs::read(dir.join("b").join(f)).unwrap(),
                "{f} differs between two runs with one seed"
            );
        }
        let left = specfuse_proto::files::read_npy(&dir.join("a/left.npy")).unwrap();
        assert_eq!(left.shape, vec![4, 1, 48, 64]);
        let valid = specfuse_proto::files::read_npy(&dir.join("a/valid.npy")).unwrap();
        assert_eq!(valid.as_u8().unwrap(), &a.valid[..]);
        let occ = specfuse_proto::files::read_npy(&dir.join("a/occlusion.npy")).unwrap();
        assert_eq!(
            (occ.shape.clone(), occ.as_u8().unwrap()),
            (left.shape.clone(), &a.occlusion[..])
        );
        let meta: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("a/meta.json")).unwrap()).unwrap();
        assert_eq!(meta["kind"], "stereo");
        assert_eq!(meta["size"], json!([48, 64]));
        assert_eq!(meta["samples"].as_array().unwrap().len(), 4);
        assert!(meta["disparity"]["min"].as_f64().unwrap() <= meta["disparity"]["max"].as_f64().unwrap());
        let shares: f64 = ["visible", "occluded", "outside_view", "unknown"]
            .iter()
            .map(|k| meta["occlusion"][format!("{k}_fraction")].as_f64().unwrap())
            .sum();
        assert!((shares - 1.0).abs() < 1e-9, "{shares}");
        std::fs::remove_dir_all(&dir).ok();
        let mut curves = std::collections::HashSet::new();
        for k in 0..a.count {
            let s = &a.samples[k];
            curves.insert(s.left_curve.clone().unwrap());
            curves.insert(s.right_curve.clone().unwrap());
            let with = warp_zncc(&a, k, 1.0, 0.0, &a.disp);
            let mut s0 = a.clone();
            s0.disp.iter_mut().for_each(|d| *d *= 0.0);
            let none = warp_zncc(&s0, k, 1.0, 0.0, &a.disp);
            eprintln!(
                "crop {k} ({:?} / {:?}): ZNCC warped {with:.3}, unwarped {none:.3}",
                s.left_curve, s.right_curve
            );
            assert!(with > 0.5 && with > none + 0.1, "crop {k}: {with} vs {none}");
        }
        assert!(curves.len() >= 3, "tone curves are drawn per view and crop: {curves:?}");
    }

    #[test]
    fn shifted_right_crops_keep_the_convention_with_non_negative_disparity() {
        let mut opts = StereoOptions::new(3, 48, 64, 8, 23);
        opts.right_offset = RightOffset::Min;
        let set = stereo_set(&data(), &opts, &quiet).unwrap();
        let (lo, hi, _) = disparity_stats(&set.disp);
        assert!(lo >= 0.0 && hi <= 64.0, "{lo}..{hi}");
        for k in 0..set.count {
            let s = &set.samples[k];
            assert!(s.disp_min >= 0.0 && s.disp_min < (64 / 8 + 1) as f32, "{s:?}");
            let with = warp_zncc(&set, k, 1.0, 0.0, &set.disp);
            let opposite = warp_zncc(&set, k, -1.0, 0.0, &set.disp);
            eprintln!(
                "crop {k}: offset {}, ZNCC warped {with:.3}, opposite {opposite:.3}",
                s.right_offset
            );
            assert!(with > 0.7 && with > opposite + 0.1, "crop {k}: {with} vs {opposite}");
        }
    }

    /// The truth against the rectification's own formulas: matches lie on the same
    /// rectified row, and `d = f B / z_rect + (cx_vis - cx_nir)`.
    #[test]
    fn disparity_truth_matches_the_rectified_geometry() {
        let mut rng = Rng::new(&[5]);
        let mut draw = SceneDraw::random(&mut rng);
        draw.scene = "colorchecker".into();
        let sim = Simulator::new(&draw.scene(), &data()).unwrap();
        let geo = StereoGeometry::new(&sim, 4);
        assert_eq!((geo.rect.width, geo.rect.height), (2048, 1088));
        let r = &geo.rect;
        let mut checked = 0;
        for v in (0..r.height).step_by(97) {
            for u in (0..r.width).step_by(89) {
                let Some((xv, yv)) = geo.vis_rect_of_nir_rect(&sim, u, v, draw.frame) else {
                    continue;
                };
                assert!((yv - v as f64).abs() < 1e-3, "({u}, {v}): VIS row {yv}");
                let dir_cam = r.rect_from_nir.transpose()
                    * Vector3::new((u as f64 - r.cx_nir) / r.f, (v as f64 - r.cy) / r.f, 1.0);
                let dir = (geo.nir_cam.rig_from_camera * dir_cam).normalize();
                let hit = sim.model.intersect(geo.nir_cam.centre, dir, draw.frame).unwrap();
                let z_rect = (r.rect_from_nir * geo.nir_cam.camera_from_rig(hit.point)).z;
                let d = xv - u as f64;
                assert!((d - r.disparity_at_depth(z_rect)).abs() < 1e-3, "({u}, {v}): {d}");
                // The VIS raw pixel the pipeline would sample is the point's projection.
                let q = r.vis_raw_from_vis_rect(&geo.vis_cam.model, xv, yv).unwrap();
                let p = geo
                    .vis_cam
                    .model
                    .project(geo.vis_cam.camera_from_rig(hit.point))
                    .unwrap();
                assert!((q - p).norm() < 1e-3, "({u}, {v}): {q} vs {p}");
                checked += 1;
            }
        }
        assert!(checked > 100, "{checked}");
    }
}
