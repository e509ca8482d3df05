//! The disparity networks (`models/stereonet`, `models/raft_gray`) as
//! [`DisparityMethod`]s for the pipeline, and a plain Middlebury-style entry point for
//! already rectified pairs.
//!
//! Network contract (Middlebury convention; see the model cards): the left image is the
//! reference and `x_right = x_left - D`. Inputs are grey images of any brightness mapping
//! (the networks normalise each view themselves); H, W multiples of 8.
//! - `stereonet`: `left`, `right` `[1,1,H,W]`, `disp_init` `[1,1,H/4,W/4]` (input pixels)
//!   -> `disparity` `[1,1,H,W]`, `disparity_low` `[1,1,H/4,W/4]` (input pixels).
//! - `raft_gray`: `left`, `right` `[1,1,H,W]`, `flow_init` `[1,2,H/8,W/8]` (input pixels)
//!   -> `flow` `[1,2,H,W]`, `flow_low` `[1,2,H/8,W/8]`; `flow_x = -D`.
//!
//! In the pipeline the reference grid is the rectified NIR image and `x_other = x_ref + d`.
//! Mirroring both images (`x' = W - 1 - x`) turns that into `x'_other = x'_ref - d`, the
//! networks' convention, so the pipeline runs them on mirrored images and `d = D`.
//!
//! The networks run at a reduced size (`scale`, default 2: 1088x2048 -> 544x1024) and
//! search +-64 input pixels around their initial disparity. In the pipeline the initial
//! disparity is the previous frame's low-resolution output when there is one (warm
//! start), re-anchored to the classic coarse-to-fine search over the working range
//! stopped at 1/8 resolution: a cell further than [`REANCHOR_PX`] from a coarse match
//! restarts from it (the network keeps what it is given where the views are flat, so
//! without the anchor errors accumulate from frame to frame); the first frame and
//! `--no-warm-start` start from the coarse search alone. On plain pairs
//! ([`DisparityNet::disparity_middlebury`], at `1/scale` of the pair: [`net_scale_for`]
//! keeps at most 544x1024 pixels, and the map is upsampled back) it is a network pass at a
//! further reduced size, initialised at the middle of the interval, where the interval is
//! wider than the search. The result is upsampled by the pipeline's bilinear lookup
//! ([`DisparityField::at`]).

use std::path::Path;

use specfuse_core::disparity::{
    disparity_coarse_to_fine_reduced, refine_disparity, refine_disparity_reduced, DisparityField, DisparityMethod,
    DisparityParams, Reductions,
};
use specfuse_core::image::Plane;

use crate::model::{Input, Model};
use crate::runtime::{NnError, Runtime};

/// Half-width of the networks' search around their initial disparity, input pixels (the
/// cost volume spans +-16 at quarter resolution); the coarse pass keeps the interval
/// within 75% of it.
pub const SEARCH_RADIUS_PX: f64 = 64.0;

/// A warm-started cell further than this (full-size pixels) from the coarse classic
/// search restarts from the latter ([`NetDisparity`]). Over 3 frames of `hil-sim render`
/// the warm start alone drifted (ColorChecker valid 0.59 -> 0.50 -> 0.46, EPE 0.71 -> 1.18
/// px); with 3 px it held valid 0.58-0.59 at EPE up to 0.85 px; with 1 px valid 0.59-0.60 and
/// EPE 0.71-0.77 px (tissue 0.91 and 0.49-0.52 px on every frame).
pub const REANCHOR_PX: f64 = 1.0;

/// The largest all-pairs correlation volume (with its pyramid) `raft_gray` is run with, GB
/// (about 6.5 at 1088x2048, 0.4 at 544x1024).
pub const RAFT_MAX_CORRELATION_GB: f64 = 8.0;

/// Which network.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NetKind {
    /// The compact rectified stereo network (cost volume around the initial disparity).
    StereoNet,
    /// RAFT-small adapted to grey input, 2 iterations from `flow_init`.
    Raft,
}

impl NetKind {
    /// The model folder under `models/`.
    pub fn model_name(self) -> &'static str {
        match self {
            NetKind::StereoNet => "stereonet",
            NetKind::Raft => "raft_gray",
        }
    }

    /// Grid reduction of the initial/low-resolution field.
    fn low_factor(self) -> usize {
        match self {
            NetKind::StereoNet => 4,
            NetKind::Raft => 8,
        }
    }
}

/// A grey image as the network sees it (padded, NaN filled). Its buffers are kept by
/// [`DisparityNet`] and refilled in place each call ([`prepare_into`]).
#[derive(Default)]
struct Prepared {
    w: usize,
    h: usize,
    data: Vec<f32>,
    /// The box-reduced image before padding (scratch).
    small: Vec<f32>,
}

/// One disparity network session and its buffers, reused from call to call: the two
/// views' network inputs, the initial field and the outputs.
pub struct DisparityNet {
    kind: NetKind,
    model: Model,
    views: [Prepared; 2],
    init: Vec<f32>,
    out_full: Vec<f32>,
    out_low: Vec<f32>,
    refine: bool,
    /// Threads of the refinement: the session's intra-op threads.
    threads: usize,
}

impl std::fmt::Debug for DisparityNet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DisparityNet")
            .field("kind", &self.kind)
            .field("model", &self.model)
            .field("refine", &self.refine)
            .field("threads", &self.threads)
            .finish()
    }
}

impl DisparityNet {
    /// Loads `kind`'s model from the runtime's models folder.
    pub fn new(rt: &Runtime, kind: NetKind) -> Result<DisparityNet, NnError> {
        let dir = rt
            .models_dir()
            .ok_or_else(|| NnError::Input("no models/ folder found (set models_dir or SPECFUSE_MODELS)".into()))?;
        Self::load(rt, kind, &dir.join(kind.model_name()).join("model.onnx"))
    }

    /// Loads the model at `path` and checks its contract.
    pub fn load(rt: &Runtime, kind: NetKind, path: &Path) -> Result<DisparityNet, NnError> {
        let model = match kind {
            NetKind::StereoNet => Model::load(
                rt,
                kind.model_name(),
                path,
                &["left", "right", "disp_init"],
                &["disparity", "disparity_low"],
            )?,
            NetKind::Raft => Model::load(
                rt,
                kind.model_name(),
                path,
                &["left", "right", "flow_init"],
                &["flow", "flow_low"],
            )?,
        };
        Ok(DisparityNet {
            kind,
            model,
            views: Default::default(),
            init: Vec::new(),
            out_full: Vec::new(),
            out_low: Vec::new(),
            refine: false,
            threads: rt.intra_threads(),
        })
    }

    pub fn kind(&self) -> NetKind {
        self.kind
    }

    /// Whether the network's output is refined by the classic search's finest level
    /// ([`specfuse_core::disparity::refine_disparity`], [`DisparityParams::refinement`]):
    /// sub-pixel matches replace the network's value where the views have texture. The
    /// refinement runs on as many threads as the network's session.
    pub fn with_refinement(mut self, on: bool) -> Self {
        self.refine = on;
        self
    }

    /// The method's command-line name: `stereonet` is the compact network refined
    /// (`stereonet-raw` without), `raft` RAFT as it comes (`raft-refined` with).
    pub fn method_name(&self) -> &'static str {
        match (self.kind, self.refine) {
            (NetKind::StereoNet, true) => "stereonet",
            (NetKind::StereoNet, false) => "stereonet-raw",
            (NetKind::Raft, true) => "raft-refined",
            (NetKind::Raft, false) => "raft",
        }
    }

    /// Runs the network on prepared `left`/`right` (same size, multiples of 8) from the
    /// initial disparity `init` (on the low grid, `w/f x h/f`, input pixels). Leaves the
    /// full-resolution and the low-resolution disparity (Middlebury convention) in
    /// `out_full[..w*h]` and `out_low[..w/f*h/f]` (buffers reused between frames).
    fn infer(&mut self, left: &Prepared, right: &Prepared, init: &[f32]) -> Result<(), NnError> {
        let (w, h) = (left.w, left.h);
        let f = self.kind.low_factor();
        let (lw, lh) = (w / f, h / f);
        debug_assert_eq!(init.len(), lw * lh);
        match self.kind {
            NetKind::StereoNet => {
                self.out_full.resize(w * h, 0.0);
                self.out_low.resize(lw * lh, 0.0);
                let inputs = [
                    img("left", left),
                    img("right", right),
                    Input {
                        name: "disp_init",
                        shape: [1, 1, lh, lw],
                        data: init,
                    },
                ];
                self.model.run(
                    &inputs,
                    &mut [([1, 1, h, w], &mut self.out_full), ([1, 1, lh, lw], &mut self.out_low)],
                )?;
                Ok(())
            }
            NetKind::Raft => {
                // The all-pairs correlation volume of the 1/8 grid with itself, float32,
                // and its pooled pyramid (1 + 1/4 + 1/16 + ...): refuse what would not fit
                // rather than be killed for memory (1736x1532 took 10 GB).
                let gb = (lw * lh) as f64 * (lw * lh) as f64 * 4.0 * (4.0 / 3.0) / 1e9;
                if gb > RAFT_MAX_CORRELATION_GB {
                    return Err(NnError::Input(format!(
                        "raft at {w}x{h} needs about {gb:.0} GB for its all-pairs correlation (at most \
                         {RAFT_MAX_CORRELATION_GB} GB): run it at a reduced size (--net-scale, \
                         --disparity-scale)"
                    )));
                }
                // flow = (-D, 0).
                self.init.clear();
                self.init.extend(init.iter().map(|d| -d));
                self.init.resize(2 * lw * lh, 0.0);
                self.out_full.resize(2 * w * h, 0.0);
                self.out_low.resize(2 * lw * lh, 0.0);
                let inputs = [
                    img("left", left),
                    img("right", right),
                    Input {
                        name: "flow_init",
                        shape: [1, 2, lh, lw],
                        data: &self.init,
                    },
                ];
                self.model.run(
                    &inputs,
                    &mut [([1, 2, h, w], &mut self.out_full), ([1, 2, lh, lw], &mut self.out_low)],
                )?;
                // D = -flow_x, in place in the reused buffers (flow_x is the first plane).
                self.out_full[..w * h].iter_mut().for_each(|v| *v = -*v);
                self.out_low[..lw * lh].iter_mut().for_each(|v| *v = -*v);
                Ok(())
            }
        }
    }

    /// Disparity of an already rectified pair in the Middlebury convention (left view,
    /// `x_right = x_left - D`, D in pixels of these images), searched around the middle of
    /// `0..=max_disp` with a coarse pass where that interval is wider than the network's
    /// search. The network (and the refinement) run at `1/scale` of the pair (a power of
    /// two; [`net_scale_for`] picks one) and the result is upsampled bilinearly to the
    /// pair's size. NaN where an input is not finite.
    pub fn disparity_middlebury(
        &mut self,
        left: &Plane,
        right: &Plane,
        max_disp: f64,
        scale: usize,
    ) -> Result<Plane, NnError> {
        check_pair(left, right)?;
        check_scale(left, scale)?;
        let range = middlebury_range(left, max_disp);
        let (d, _) = self.coarse_to_fine(left, right, scale, range, None, false)?;
        let d = self.refined_middlebury(left, right, d, scale, range, false);
        Ok(full_size(d, scale, left.width, left.height))
    }

    /// With refinement on, a Middlebury-convention map of `reference` (the left view
    /// unless `right_view`: then `x_left = x_right + D`) at `1/scale` refined against
    /// `other` at that size.
    fn refined_middlebury(
        &self,
        reference: &Plane,
        other: &Plane,
        d: Plane,
        scale: usize,
        range: (f64, f64),
        right_view: bool,
    ) -> Plane {
        if !self.refine {
            return d;
        }
        // The core's convention is x_other = x_reference + d: the left view's d is -D.
        let sign = if right_view { 1.0 } else { -1.0 };
        let prior = Plane {
            data: d.data.iter().map(|v| sign * v).collect(),
            ..d
        };
        let (lo, hi) = if right_view { range } else { (-range.1, -range.0) };
        let level = scale.trailing_zeros() as usize;
        let params = DisparityParams {
            min_disparity: lo,
            max_disparity: hi,
            finest_level: level,
            threads: self.threads,
            ..DisparityParams::default()
        }
        .refinement();
        let field = refine_disparity(reference, other, &DisparityField::dense(level, prior), &params);
        let mut out = field.disparity;
        out.data.iter_mut().for_each(|v| *v *= sign);
        out
    }

    /// [`Self::disparity_middlebury`] with a left-right consistency check: the right
    /// view's disparity comes from a second call on the mirrored pair (right as the
    /// reference), and left pixels whose match disagrees by more than `max_diff` pixels
    /// (occlusions, mismatches) become NaN
    /// ([`specfuse_core::disparity::left_right_consistent`], on the upsampled maps).
    pub fn disparity_middlebury_checked(
        &mut self,
        left: &Plane,
        right: &Plane,
        max_disp: f64,
        max_diff: f32,
        scale: usize,
    ) -> Result<Plane, NnError> {
        check_pair(left, right)?;
        check_scale(left, scale)?;
        let range = middlebury_range(left, max_disp);
        let (dl, _) = self.coarse_to_fine(left, right, scale, range, None, false)?;
        let (dr, _) = self.coarse_to_fine(right, left, scale, range, None, true)?;
        let dl = self.refined_middlebury(left, right, dl, scale, range, false);
        let dr = self.refined_middlebury(right, left, dr, scale, range, true);
        let (w, h) = (left.width, left.height);
        Ok(specfuse_core::disparity::left_right_consistent(
            &full_size(dl, scale, w, h),
            &full_size(dr, scale, w, h),
            max_diff,
        ))
    }

    /// Runs at reduction `scale` of `reference`/`other`, optionally mirrored, over the
    /// interval `range` (input pixels of the full-size images) from the warm start `warm`
    /// (a low-grid field of this size from the previous call) or a coarse pass. Returns the
    /// disparity at the reduced size in full-size pixels and the low-grid field to keep.
    fn coarse_to_fine(
        &mut self,
        reference: &Plane,
        other: &Plane,
        scale: usize,
        range: (f64, f64),
        warm: Option<&Plane>,
        mirror: bool,
    ) -> Result<(Plane, Plane), NnError> {
        let f = self.kind.low_factor();
        // The inputs' sizes, before any buffer is filled (a coarse pass reuses them first).
        let (pw, ph) = padded_size(reference, scale);
        let (lw, lh) = (pw / f, ph / f);
        let s = scale as f64;
        let cold;
        let init: &[f32] = match warm {
            Some(p) if (p.width, p.height) == (lw, lh) => &p.data,
            _ => {
                let mid = 0.5 * (range.0 + range.1);
                let half = 0.5 * (range.1 - range.0);
                // A coarse pass whose search covers the interval, if the fine one does not.
                let mut cs = scale;
                while half / cs as f64 > 0.75 * SEARCH_RADIUS_PX && reference.width / (2 * cs) >= 32 {
                    cs *= 2;
                }
                cold = if cs == scale {
                    vec![(mid / s) as f32; lw * lh]
                } else {
                    self.prepare_views(reference, other, cs, mirror);
                    let (cw, ch) = (self.views[0].w / f, self.views[0].h / f);
                    let cinit = vec![(mid / cs as f64) as f32; cw * ch];
                    self.infer_views(&cinit)?;
                    let k = (cs / scale) as f32;
                    resample(&self.out_low, cw, ch, lw, lh, scale as f64 / cs as f64)
                        .into_iter()
                        .map(|v| v * k)
                        .collect()
                };
                &cold
            }
        };
        self.prepare_views(reference, other, scale, mirror);
        self.infer_views(init)?;
        let full = &self.out_full;
        // Crop the padding, undo the mirror, convert to full-size pixels, NaN where the
        // reference had no data.
        let (vw, vh) = (valid_w(reference.width, scale), valid_w(reference.height, scale));
        let mut out = Plane::new(vw, vh);
        for y in 0..vh {
            for x in 0..vw {
                let sx = if mirror { vw - 1 - x } else { x };
                out.data[y * vw + x] = full[y * pw + sx] * scale as f32;
            }
        }
        mask_unknown(&mut out, reference, scale);
        let low_plane = Plane {
            width: lw,
            height: lh,
            data: self.out_low[..lw * lh].to_vec(),
        };
        Ok((out, low_plane))
    }

    /// Fills the two input buffers with `reference` and `other` at `1/scale`.
    fn prepare_views(&mut self, reference: &Plane, other: &Plane, scale: usize, mirror: bool) {
        let [l, r] = &mut self.views;
        prepare_into(l, reference, scale, mirror);
        prepare_into(r, other, scale, mirror);
    }

    /// [`Self::infer`] on the two input buffers.
    fn infer_views(&mut self, init: &[f32]) -> Result<(), NnError> {
        let views = std::mem::take(&mut self.views);
        let result = self.infer(&views[0], &views[1], init);
        self.views = views;
        result
    }
}

fn img<'a>(name: &'static str, p: &'a Prepared) -> Input<'a> {
    Input {
        name,
        shape: [1, 1, p.h, p.w],
        data: &p.data,
    }
}

fn check_pair(a: &Plane, b: &Plane) -> Result<(), NnError> {
    if (a.width, a.height) != (b.width, b.height) {
        return Err(NnError::Input(format!(
            "left is {}x{}, right is {}x{}: a rectified pair has one size",
            a.width, a.height, b.width, b.height
        )));
    }
    if a.width < 16 || a.height < 16 {
        return Err(NnError::Input(format!(
            "images of {}x{} are too small (16x16 at least)",
            a.width, a.height
        )));
    }
    Ok(())
}

/// The most pixels [`net_scale_for`] gives a network: 544x1024, the size the pipeline runs
/// them at. RAFT's all-pairs correlation grows with the square of the pixel count (see
/// [`RAFT_MAX_CORRELATION_GB`]), and the networks were trained at this size and below.
pub const MAX_NET_PIXELS: usize = 544 * 1024;

/// The smallest power-of-two reduction at which a `width x height` pair has at most
/// [`MAX_NET_PIXELS`] (1 for the Middlebury 2001/2003 pairs and the simulator's crops, 2
/// for a Middlebury 2014 pair at half size, 4 at full size).
pub fn net_scale_for(width: usize, height: usize) -> usize {
    let mut s = 1;
    while (width / s) * (height / s) > MAX_NET_PIXELS {
        s *= 2;
    }
    s
}

/// The Middlebury-convention search interval for `max_disp`: at least 1 px, at most
/// [`specfuse_core::disparity::widest_disparity`] (a larger bound would centre the first
/// search outside the image).
fn middlebury_range(left: &Plane, max_disp: f64) -> (f64, f64) {
    (
        0.0,
        max_disp
            .max(1.0)
            .min(specfuse_core::disparity::widest_disparity(left.width)),
    )
}

/// A reduction the plain-pair entry points accept: a power of two that leaves at least
/// 16x16 pixels.
fn check_scale(image: &Plane, scale: usize) -> Result<(), NnError> {
    if !scale.is_power_of_two() {
        return Err(NnError::Input(format!(
            "network scale {scale} must be a power of two (1, 2, 4, ...)"
        )));
    }
    if image.width / scale < 16 || image.height / scale < 16 {
        return Err(NnError::Input(format!(
            "images of {}x{} at 1/{scale} are smaller than 16x16: use a smaller network scale",
            image.width, image.height
        )));
    }
    Ok(())
}

/// A map at `1/scale` (the grid of [`DisparityField`] level log2(scale)), sampled
/// bilinearly at every pixel of the `w x h` images ([`DisparityField::at`]).
fn full_size(d: Plane, scale: usize, w: usize, h: usize) -> Plane {
    if scale == 1 && (d.width, d.height) == (w, h) {
        return d;
    }
    let field = DisparityField::dense(scale.trailing_zeros() as usize, d);
    let mut out = Plane::new(w, h);
    for y in 0..h {
        for x in 0..w {
            out.data[y * w + x] = field.at(x as f64, y as f64);
        }
    }
    out
}

/// Pixels of the reduced image that hold data: `len / scale` rounded down, at least 1.
fn valid_w(len: usize, scale: usize) -> usize {
    (len / scale).max(1)
}

/// The network's input size for `src` at `1/scale`: the reduced size padded to multiples
/// of 8.
fn padded_size(src: &Plane, scale: usize) -> (usize, usize) {
    let (vw, vh) = (valid_w(src.width, scale), valid_w(src.height, scale));
    (vw.div_ceil(8) * 8, vh.div_ceil(8) * 8)
}

/// Box-reduces by `scale` (NaN-aware), optionally mirrors, fills unknown pixels with the
/// mean, and pads right/bottom to multiples of 8 by repeating the edge, into `out`'s
/// buffers (they grow to the largest size seen and are then reused).
fn prepare_into(out: &mut Prepared, src: &Plane, scale: usize, mirror: bool) {
    let (vw, vh) = (valid_w(src.width, scale), valid_w(src.height, scale));
    let small = &mut out.small;
    small.clear();
    small.resize(vw * vh, f32::NAN);
    for y in 0..vh {
        for x in 0..vw {
            let (mut s, mut c) = (0.0f32, 0usize);
            for yy in y * scale..((y + 1) * scale).min(src.height) {
                for xx in x * scale..((x + 1) * scale).min(src.width) {
                    let v = src.data[yy * src.width + xx];
                    if v.is_finite() {
                        s += v;
                        c += 1;
                    }
                }
            }
            let xo = if mirror { vw - 1 - x } else { x };
            if c > 0 {
                small[y * vw + xo] = s / c as f32;
            }
        }
    }
    let (s, c) = small
        .iter()
        .filter(|v| v.is_finite())
        .fold((0.0f64, 0usize), |(s, c), &v| (s + v as f64, c + 1));
    let mean = if c > 0 { (s / c as f64) as f32 } else { 0.0 };
    let (w, h) = padded_size(src, scale);
    let data = &mut out.data;
    data.clear();
    data.resize(w * h, 0.0);
    for y in 0..h {
        let sy = y.min(vh - 1);
        for x in 0..w {
            let v = small[sy * vw + x.min(vw - 1)];
            data[y * w + x] = if v.is_finite() { v } else { mean };
        }
    }
    (out.w, out.h) = (w, h);
}

/// Bilinear resampling of a `sw x sh` grid to `dw x dh`, where one destination cell is
/// `ratio` source cells (grids anchored at the origin, pixel centres aligned); clamped at
/// the edges.
fn resample(src: &[f32], sw: usize, sh: usize, dw: usize, dh: usize, ratio: f64) -> Vec<f32> {
    let mut out = vec![0.0f32; dw * dh];
    for y in 0..dh {
        let fy = ((y as f64 + 0.5) * ratio - 0.5).clamp(0.0, (sh - 1) as f64);
        let y0 = fy.floor() as usize;
        let y1 = (y0 + 1).min(sh - 1);
        let ty = (fy - y0 as f64) as f32;
        for x in 0..dw {
            let fx = ((x as f64 + 0.5) * ratio - 0.5).clamp(0.0, (sw - 1) as f64);
            let x0 = fx.floor() as usize;
            let x1 = (x0 + 1).min(sw - 1);
            let tx = (fx - x0 as f64) as f32;
            let a = src[y0 * sw + x0] + (src[y0 * sw + x1] - src[y0 * sw + x0]) * tx;
            let b = src[y1 * sw + x0] + (src[y1 * sw + x1] - src[y1 * sw + x0]) * tx;
            out[y * dw + x] = a + (b - a) * ty;
        }
    }
    out
}

/// NaN where no pixel of the reference's `scale x scale` box is finite.
fn mask_unknown(out: &mut Plane, reference: &Plane, scale: usize) {
    for y in 0..out.height {
        for x in 0..out.width {
            let mut any = false;
            'b: for yy in y * scale..((y + 1) * scale).min(reference.height) {
                for xx in x * scale..((x + 1) * scale).min(reference.width) {
                    if reference.data[yy * reference.width + xx].is_finite() {
                        any = true;
                        break 'b;
                    }
                }
            }
            if !any {
                out.data[y * out.width + x] = f32::NAN;
            }
        }
    }
}

/// The reduction (a power of two) of the field [`NetDisparity`] returns for a network at
/// `1/net_scale` of the rectified size: the network's own, or with refinement on the finer
/// of it and the classic search's finest level `2^finest_level` (a network at 1/4 refined at
/// 1/2).
pub fn field_scale(net_scale: usize, refine: bool, finest_level: usize) -> usize {
    if refine {
        net_scale.min(1 << finest_level)
    } else {
        net_scale
    }
}

/// A network as the pipeline's [`DisparityMethod`]: runs at `1/scale` of the rectified
/// size (a power of two), warm-started from its own previous output re-anchored to the
/// coarse classic search ([`REANCHOR_PX`]); with refinement on, its field is refined at the
/// finer of its level and the classic search's finest level (`DisparityParams::finest_level`).
/// Each view is reduced once per frame ([`Reductions`]) for the anchor, the network's input
/// and the refinement.
pub struct NetDisparity {
    net: DisparityNet,
    scale: usize,
    warm: Option<Plane>,
    warm_start: bool,
}

impl NetDisparity {
    /// `scale` must be a power of two (1, 2, 4, ...): the field's level is its log2.
    pub fn new(net: DisparityNet, scale: usize) -> Result<NetDisparity, NnError> {
        if !scale.is_power_of_two() {
            return Err(NnError::Input(format!(
                "network scale {scale} must be a power of two (1, 2, 4)"
            )));
        }
        Ok(NetDisparity {
            net,
            scale,
            warm: None,
            warm_start: true,
        })
    }

    /// Whether each frame starts from the previous frame's field (default) or afresh.
    pub fn with_warm_start(mut self, on: bool) -> Self {
        self.warm_start = on;
        self
    }
}

impl DisparityMethod for NetDisparity {
    fn name(&self) -> &str {
        self.net.method_name()
    }

    fn estimate(
        &mut self,
        reference: &Plane,
        other: &Plane,
        params: &DisparityParams,
    ) -> Result<DisparityField, String> {
        check_pair(reference, other).map_err(|e| e.to_string())?;
        // Both views reduced once for the frame: the coarse anchor's levels, the network's
        // input (level log2(scale)) and the refinement's level all come from these.
        let net_level = self.net_level();
        let top = params.coarsest_level.max(net_level);
        let (reference, other) = (Reductions::new(reference, top), Reductions::new(other, top));
        let (reference, other) = (&reference, &other);
        let init = match (self.warm_start, self.warm.take()) {
            (true, Some(mut warm)) => {
                // Re-anchoring: cells the warm field has carried away from the coarse
                // classic search (textureless regions keep whatever they start from, so
                // errors would accumulate over a video) restart from it.
                let coarse = self.coarse_init(reference, other, params);
                if (warm.width, warm.height) == (coarse.width, coarse.height) {
                    let tol = (REANCHOR_PX / self.scale as f64) as f32;
                    for (w, c) in warm.data.iter_mut().zip(&coarse.data) {
                        if c.is_finite() && (*w - *c).abs() > tol {
                            *w = *c;
                        }
                    }
                }
                warm
            }
            _ => self.cold_start(reference, other, params),
        };
        // The network on the reduced views (its input pixels are theirs), its map in
        // full-size pixels on the level grid.
        let s = self.scale as f64;
        let (mut d, low) = self
            .net
            .coarse_to_fine(
                reference.level(net_level),
                other.level(net_level),
                1,
                (params.min_disparity / s, params.max_disparity / s),
                Some(&init),
                true,
            )
            .map_err(|e| e.to_string())?;
        d.data.iter_mut().for_each(|v| *v *= self.scale as f32);
        self.warm = Some(low);
        let field = DisparityField::dense(net_level, d);
        if !self.net.refine {
            return Ok(field);
        }
        let level = field_scale(self.scale, true, params.finest_level).trailing_zeros() as usize;
        let params = DisparityParams {
            finest_level: level,
            threads: self.net.threads,
            ..params.clone()
        }
        .video_refinement();
        let refined = refine_disparity_reduced(reference, other, &field, &params);
        // The network's value counts where the refinement confirmed it, replaced it or had
        // nothing to match; where its matches lie on one side only it stays unconfirmed
        // (negative support), as the classic search's extrapolations are: at a view's
        // borders and beside untextured surrounds the network only extrapolates too (on the
        // ColorChecker scene 5-6 % of the frame, off by 1.5-1.9 px).
        let mut out = DisparityField::dense(refined.level, refined.disparity);
        for (o, s) in out.support.data.iter_mut().zip(&refined.support.data) {
            if *s < 0.0 && *o > 0.0 {
                *o = -1.0;
            }
        }
        Ok(out)
    }

    fn reset(&mut self) {
        self.warm = None;
    }
}

impl NetDisparity {
    /// The pyramid level of the network's input and output grid: log2 of its scale.
    fn net_level(&self) -> usize {
        self.scale.trailing_zeros() as usize
    }

    /// The initial field of a frame without a warm start: the classic coarse-to-fine
    /// search over the whole working range, stopped at 1/8 resolution (cheap: the fine
    /// levels are what costs), sampled on the network's low grid in its (mirrored,
    /// reduced) pixels; unknown cells take the median of the known ones.
    fn cold_start(&self, reference: &Reductions, other: &Reductions, params: &DisparityParams) -> Plane {
        let mut init = self.coarse_init(reference, other, params);
        let mut known: Vec<f32> = init.data.iter().copied().filter(|v| v.is_finite()).collect();
        let fill = if known.is_empty() {
            (0.5 * (params.min_disparity + params.max_disparity) / self.scale as f64) as f32
        } else {
            let mid = known.len() / 2;
            *known.select_nth_unstable_by(mid, f32::total_cmp).1
        };
        for v in &mut init.data {
            if !v.is_finite() {
                *v = fill;
            }
        }
        init
    }

    /// The classic coarse-to-fine search over the whole working range stopped at 1/8
    /// resolution, on the network's low grid in its (mirrored, reduced) pixels; NaN where
    /// the search found nothing.
    fn coarse_init(&self, reference: &Reductions, other: &Reductions, params: &DisparityParams) -> Plane {
        let coarse = DisparityParams {
            finest_level: params.finest_level.max(3).min(params.coarsest_level),
            finest_passes: 1,
            ..params.clone()
        };
        let field = disparity_coarse_to_fine_reduced(reference, other, &coarse);
        let f = self.net.kind.low_factor();
        let s = self.scale as f64;
        // The network's input: the reduced view, padded to multiples of 8 ([`prepare`]).
        let input = reference.level(self.net_level());
        let vw = input.width;
        let (w, h) = (vw.div_ceil(8) * 8, input.height.div_ceil(8) * 8);
        let (lw, lh) = (w / f, h / f);
        let mut init = Plane::new(lw, lh);
        for j in 0..lh {
            for i in 0..lw {
                // Cell centre in mirrored reduced pixels, then unmirrored full-size pixels.
                let xm = (i * f) as f64 + 0.5 * (f as f64 - 1.0);
                let yr = (j * f) as f64 + 0.5 * (f as f64 - 1.0);
                let xr = (vw as f64 - 1.0 - xm).max(0.0);
                let (xf, yf) = ((xr + 0.5) * s - 0.5, (yr + 0.5) * s - 0.5);
                let d = field.at(xf, yf);
                init.data[j * lw + i] = if d.is_finite() { d / s as f32 } else { f32::NAN };
            }
        }
        init
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_network_scale_keeps_at_most_544x1024_pixels() {
        assert_eq!(net_scale_for(434, 383), 1); // Middlebury 2001 venus
        assert_eq!(net_scale_for(1024, 544), 1);
        assert_eq!(net_scale_for(1025, 544), 2);
        assert_eq!(net_scale_for(2048, 1088), 2); // the pipeline's rectified size
        assert_eq!(net_scale_for(1482, 994), 2); // Middlebury 2014, half size
        assert_eq!(net_scale_for(2964, 1988), 4); // Middlebury 2014, full size
        for (w, h) in [(3000, 2000), (640, 480), (5000, 100)] {
            let s = net_scale_for(w, h);
            assert!((w / s) * (h / s) <= MAX_NET_PIXELS, "{w}x{h} at 1/{s}");
            assert!(
                s == 1 || (w / (s / 2)) * (h / (s / 2)) > MAX_NET_PIXELS,
                "{w}x{h}: 1/{s} is not the least"
            );
        }
    }

    #[test]
    fn a_refined_field_is_at_most_at_the_classic_finest_level() {
        // The pipeline's default: the network at 1/2, the classic search down to level 1.
        assert_eq!(field_scale(2, true, 1), 2);
        assert_eq!(field_scale(2, false, 1), 2);
        // At 1/4 the network's field is refined at 1/2; unrefined it stays at 1/4.
        assert_eq!(field_scale(4, true, 1), 2);
        assert_eq!(field_scale(4, false, 1), 4);
        // Finer than the classic search's finest level is kept.
        assert_eq!(field_scale(1, true, 1), 1);
        assert_eq!(field_scale(8, true, 0), 1);
    }

    #[test]
    fn a_map_at_half_size_is_upsampled_to_the_pair() {
        // A linear ramp at 1/2 (pixel centres at full-size 2x + 0.5) comes back as the same
        // ramp at every full-size pixel inside the grid, clamped at its edges.
        let (w, h) = (9, 6);
        let mut d = Plane::new(w / 2, h / 2);
        for y in 0..h / 2 {
            for x in 0..w / 2 {
                d.data[y * (w / 2) + x] = 2.0 * x as f32 + 0.5 + 0.25 * y as f32;
            }
        }
        let full = full_size(d, 2, w, h);
        assert_eq!((full.width, full.height), (w, h));
        for y in 1..h - 1 {
            for x in 1..7 {
                let want = x as f32 + 0.25 * (y as f32 - 0.5) / 2.0;
                assert!(
                    (full.data[y * w + x] - want).abs() < 1e-5,
                    "({x}, {y}): {} vs {want}",
                    full.data[y * w + x]
                );
            }
        }
        // Beyond the last cell centre (x = 6.5 at full size) the value is clamped.
        assert_eq!(full.data[w + 8], full.data[w + 7]);
    }

    #[test]
    fn prepare_reduces_mirrors_and_pads() {
        let mut p = Plane::new(20, 10);
        for y in 0..10 {
            for x in 0..20 {
                p.data[y * 20 + x] = x as f32;
            }
        }
        p.data[0] = f32::NAN;
        // Into buffers that held a larger image before: nothing of it may remain.
        let mut q = Prepared::default();
        prepare_into(&mut q, &Plane::new(64, 48), 1, false);
        prepare_into(&mut q, &p, 2, false);
        assert_eq!(q.data.len(), 16 * 8);
        assert_eq!((q.w, q.h), (16, 8));
        // Box mean of x = 2, 3 is 2.5; the NaN at (0, 0) is skipped: (1 + 0 + 1) / 3.
        assert_eq!(q.data[1], 2.5);
        assert!((q.data[0] - 2.0 / 3.0).abs() < 1e-6);
        // Padding repeats the last valid column (x = 9: 18.5).
        assert_eq!(q.data[12], 18.5);
        let mut m = Prepared::default();
        prepare_into(&mut m, &p, 2, true);
        assert_eq!(m.data[9], q.data[0]);
        assert_eq!(m.data[0], 18.5);
    }

    #[test]
    fn resample_is_identity_on_the_same_grid_and_keeps_planes() {
        let src: Vec<f32> = (0..12).map(|i| (i % 4) as f32 * 2.0 + (i / 4) as f32).collect();
        assert_eq!(resample(&src, 4, 3, 4, 3, 1.0), src);
        let up = resample(&src, 4, 3, 8, 6, 0.5);
        // A plane stays a plane inside the hull: d(x, y) with x in low-grid units.
        let v = up[2 * 8 + 3];
        let (fx, fy) = ((3.0 + 0.5) / 2.0 - 0.5, (2.0 + 0.5) / 2.0 - 0.5);
        assert!((v - (fx * 2.0 + fy) as f32).abs() < 1e-5, "{v}");
    }
}
