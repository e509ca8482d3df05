//! Cross-spectral disparity on rectified grey images, coarse to fine.
//!
//! The VIS and NIR grey images do not obey brightness constancy (different bands see
//! different reflectance), so the similarity is the absolute zero-mean normalised
//! cross-correlation |ZNCC| of local windows on high-passed images: invariant to local
//! gain and offset and to contrast inversion, and blind to the smooth variations
//! (shading of chromophores, oxygenation) that differ between the two ranges.
//!
//! The search is coarse to fine over a 2x2-mean pyramid: the coarsest level searches the
//! whole disparity range of the configured working distances; every finer level warps the
//! VIS image by the upsampled estimate and searches a small residual range. A match
//! counts only if
//! - both windows vary well above the image's noise floor (texture gate),
//! - every candidate in the range was scored and the best is unique and not at the end
//!   (the pipeline's refinement keeps the matches not all of whose candidates were scored
//!   in its last pass, at a fraction of their weight: `last_pass_partial_weight`).
//!
//! Its weight is the product of similarity, of how much of the window's gradient
//! energy sits at its centre (pixels beside an edge are biased), and of peak sharpness.
//!
//! Each level's matches are regularised by a weighted local affine fit computed from
//! integral images at growing radii: the first radius whose matches surround the pixel
//! (enough weight, spread in both directions) gives an affine fit (exact for planes);
//! where matches lie on one side only, the offset comes from them and the slope from the
//! coarser level (extrapolation, flagged by a negative support). A second pass drops
//! matches more than a pixel from the first fit.
//!
//! Disparity is `x_vis - x_nir` in rectified pixels; the reference grid is the rectified
//! NIR (right) image. Swapping the images (and negating the range) gives the reverse
//! field for a left-right check.

use crate::image::{sample_bilinear, Plane};

/// Tuning of [`disparity_coarse_to_fine`].
#[derive(Clone, Debug, PartialEq)]
pub struct DisparityParams {
    /// Disparity search interval at full resolution, in pixels.
    pub min_disparity: f64,
    pub max_disparity: f64,
    /// Coarsest pyramid level (image size divided by 2^coarsest_level).
    pub coarsest_level: usize,
    /// Finest level at which matching runs (the result is at this resolution).
    pub finest_level: usize,
    /// ZNCC window radius at every level.
    pub window_radius: usize,
    /// Residual search radius (pixels of the level) around the upsampled estimate.
    pub search_radius: i32,
    /// Radii of the weighted affine fit, tried in order until one has enough support.
    pub fit_radii: [usize; 3],
    /// |ZNCC| at which a match starts to count.
    pub min_similarity: f32,
    /// A match counts only if no rival candidate (two or more away) comes within this of
    /// its |ZNCC|.
    pub uniqueness_margin: f32,
    /// Total match confidence a fit window needs before its fit is used (else the next
    /// larger radius is tried).
    pub min_support: f64,
    /// A window must vary by this many times the image's noise floor to be matched.
    pub texture_factor: f32,
    /// Radius of the box whose mean is removed from both images before matching (0: none).
    pub highpass_radius: usize,
    /// |ZNCC| curvature at which a peak counts half (sharper peaks count more).
    pub peak_curvature: f32,
    /// Matching passes at the finest level (each re-warps by the previous estimate).
    pub finest_passes: usize,
    /// A match's disparity takes the prior where the warp sampled it for the matched
    /// offset (`o + prior(x + o)`, `o` sub-pixel) instead of at the reference pixel
    /// (`o + prior(x)`). The two agree where the prior is flat or the offset 0; where the
    /// prior's slope is not the surface's (a network's field between its cells) only the
    /// first is the shift the window measured.
    pub prior_at_match: bool,
    /// The search radius of the last pass at the finest level, where it differs from
    /// `search_radius` (`None`: the same). Every candidate of a match must have been scored
    /// (its shifted window inside the image and textured), so a wider last pass keeps only
    /// the matches whose surroundings are textured over that span.
    pub last_pass_radius: Option<i32>,
    /// In that last pass, the weight of a match some of whose candidates could not be
    /// scored (a shifted window outside the image, or untextured: the match lies beside a
    /// flat area); 0 drops it, as every other pass does. Between the two, a wide last
    /// pass keeps such matches but lets the ones with textured surroundings lead the fit.
    pub last_pass_partial_weight: f32,
    /// [`refine_disparity`] of a prior coarser than `finest_level` starts at the prior's
    /// level: one pass at each level from there down to `finest_level + 1`, each from the
    /// previous one's fit upsampled (the prior kept where that fit had no support), as the
    /// classic search descends its pyramid; then the `finest_passes` at `finest_level`.
    /// Where those confirm nothing (support 0) the result is the coarser passes' value.
    /// A prior at `finest_level` or finer: no coarser pass.
    pub refine_from_prior_level: bool,
    /// Threads that match offsets and fit rows side by side (1: the calling thread only;
    /// the pipeline runs its two directions side by side, one thread each). The result does
    /// not depend on it.
    pub threads: usize,
}

impl Default for DisparityParams {
    fn default() -> Self {
        DisparityParams {
            min_disparity: -700.0,
            max_disparity: 1000.0,
            coarsest_level: 5,
            finest_level: 1,
            window_radius: 4,
            search_radius: 4,
            fit_radii: [8, 32, 128],
            min_similarity: 0.5,
            uniqueness_margin: 0.05,
            texture_factor: 3.0,
            min_support: 1.0,
            highpass_radius: 4,
            peak_curvature: 0.1,
            finest_passes: 2,
            prior_at_match: false,
            last_pass_radius: None,
            last_pass_partial_weight: 0.0,
            refine_from_prior_level: false,
            threads: 1,
        }
    }
}

impl DisparityParams {
    /// These settings for [`refine_disparity`] of a network's estimate: the residual search
    /// +-2 level pixels around it (the classic search's +-4 covers the error of the coarser
    /// level it upsamples) and one pass, where the classic search runs two (the second
    /// from the first's fit).
    /// Chosen on 24 simulated validation pairs (seed 5, full resolution), with a 1 px
    /// left-right check: EPE 0.54 px at 75.7 % density for +-4 and one pass, 0.54 px at
    /// 75.8 % for two passes, 0.53 / 0.52 / 0.57 px at 76.3 / 76.8 / 73.6 % for +-3 / +-2 /
    /// +-1 and one pass (README, Networks).
    pub fn refinement(&self) -> DisparityParams {
        DisparityParams {
            search_radius: 2,
            finest_passes: 1,
            ..self.clone()
        }
    }

    /// [`Self::refinement`] as the pipeline runs it on video. Where the network runs at a
    /// coarser level than the refinement (the fast setting: 512x272 refined at 1024x544),
    /// one pass at the network's level comes first ([`Self::refine_from_prior_level`]), as
    /// the classic search descends its pyramid;
    /// then two at the finest level, the second from the first's fit (sub-pixel peaks
    /// measured at a large offset from the network's field are biased). The second
    /// searches +-4, the classic search's radius ([`Self::last_pass_radius`]), and a match
    /// there whose shifted windows were not all scored counts a tenth
    /// ([`Self::last_pass_partial_weight`]): beside the ColorChecker's black gaps such
    /// matches are biased, on tissue they still help. A match takes the prior where the warp
    /// sampled it ([`Self::prior_at_match`]), and a fit needs a support of 10 (weak matches
    /// in untextured gaps no longer make a small window's fit).
    ///
    /// Chosen on pipeline renders that are not the README's scenes
    /// (`models/tools/pipeline_validation/`: the tissue and ColorChecker scenes at seeds 12
    /// and 11, other tilts, a 4500 K illuminant; 3 frames, the network at 512x272), by the
    /// smallest margin over the classic default on the pixels both trust across the six
    /// frames (README, Networks). On the 24 validation pairs of [`Self::refinement`] (single
    /// pairs, cold, at full resolution) two passes were slightly worse, so the single-pair
    /// route keeps that.
    pub fn video_refinement(&self) -> DisparityParams {
        DisparityParams {
            finest_passes: 2,
            last_pass_radius: Some(4),
            last_pass_partial_weight: 0.1,
            refine_from_prior_level: true,
            prior_at_match: true,
            min_support: 10.0,
            ..self.refinement()
        }
    }
}

/// The result: disparity at `level` resolution, in full-resolution pixels.
#[derive(Clone, Debug)]
pub struct DisparityField {
    pub level: usize,
    /// Disparity in full-resolution pixels on the level grid; NaN where unknown.
    pub disparity: Plane,
    /// Total match confidence that supported each pixel's fit at the finest level:
    /// positive where the matches surround the pixel (interpolation), negative where they
    /// lie on one side only (extrapolation), 0 where the estimate is only inherited from a
    /// coarser level.
    pub support: Plane,
    /// The raw matches at the finest level (full-resolution pixels, NaN where none) and
    /// their confidence, for diagnostics.
    pub matches: Plane,
    pub confidence: Plane,
}

impl DisparityField {
    /// Disparity at full-resolution rectified coordinates `(x, y)`; bilinear on the level
    /// grid, with coordinates clamped to it. NaN where unknown.
    pub fn at(&self, x: f64, y: f64) -> f32 {
        let s = (1usize << self.level) as f64;
        let (w, h) = (self.disparity.width, self.disparity.height);
        let xl = ((x + 0.5) / s - 0.5).clamp(0.0, (w - 1) as f64);
        let yl = ((y + 0.5) / s - 0.5).clamp(0.0, (h - 1) as f64);
        sample_bilinear(&self.disparity.data, w, h, xl, yl).unwrap_or(f32::NAN)
    }

    /// Support (see the field) at full-resolution coordinates, nearest level pixel.
    pub fn support_at(&self, x: f64, y: f64) -> f32 {
        let s = (1usize << self.level) as f64;
        let (w, h) = (self.support.width, self.support.height);
        let xl = (((x + 0.5) / s - 0.5).round().max(0.0) as usize).min(w - 1);
        let yl = (((y + 0.5) / s - 0.5).round().max(0.0) as usize).min(h - 1);
        self.support.at(xl, yl)
    }
}

/// `src` minus its local mean over a `(2r+1)^2` box (NaN-aware; NaN stays NaN).
pub fn highpass(src: &Plane, r: usize) -> Plane {
    highpass_rows(src, r, 1)
}

/// [`highpass`], its rows on `threads` threads.
fn highpass_rows(src: &Plane, r: usize, threads: usize) -> Plane {
    let (w, h) = (src.width, src.height);
    let fin = |i: usize| {
        if src.data[i].is_finite() {
            src.data[i] as f64
        } else {
            0.0
        }
    };
    // Sum and count of the finite samples.
    let sums = Integral::of(w, h, |x, y| {
        let i = y * w + x;
        [fin(i), if src.data[i].is_finite() { 1.0 } else { 0.0 }]
    });
    let mut out = Plane::filled(w, h, f32::NAN);
    par_rows1(threads, w, &mut out.data, |y, row| {
        for (x, out) in row.iter_mut().enumerate() {
            let v = src.data[y * w + x];
            if v.is_finite() {
                let [sum, c] = sums.sums(x, y, r);
                if c > 0.0 {
                    *out = v - (sum / c) as f32;
                }
            }
        }
    });
    out
}

/// Halves an image with a 2x2 mean of the finite samples (NaN where none is finite).
pub fn downsample2(src: &Plane) -> Plane {
    let (sw, sh) = (src.width, src.height);
    let (w, h) = (sw.div_ceil(2), sh.div_ceil(2));
    let mut out = Plane::new(w, h);
    for (y, row) in out.data.chunks_exact_mut(w).enumerate() {
        let top = &src.data[2 * y * sw..(2 * y + 1) * sw];
        let bottom = (2 * y + 1 < sh).then(|| &src.data[(2 * y + 1) * sw..(2 * y + 2) * sw]);
        for (x, out) in row.iter_mut().enumerate() {
            // The four samples in row-major order (the sum's order fixes its rounding).
            let (mut s, mut n) = (0.0f32, 0u32);
            let mut add = |v: f32| {
                if v.is_finite() {
                    s += v;
                    n += 1;
                }
            };
            let right = 2 * x + 1 < sw;
            add(top[2 * x]);
            if right {
                add(top[2 * x + 1]);
            }
            if let Some(bottom) = bottom {
                add(bottom[2 * x]);
                if right {
                    add(bottom[2 * x + 1]);
                }
            }
            *out = if n > 0 { s / n as f32 } else { f32::NAN };
        }
    }
    out
}

/// An image with its 2x reductions ([`downsample2`]) down to a coarsest level, built once
/// per image and frame for everything that matches it at reduced sizes (a search, a
/// refinement, a network's input and its coarse anchor).
pub struct Reductions<'a> {
    image: &'a Plane,
    /// Levels `1..=coarsest`.
    reduced: Vec<Plane>,
}

impl<'a> Reductions<'a> {
    /// `image` reduced `coarsest` times.
    pub fn new(image: &'a Plane, coarsest: usize) -> Self {
        let mut reduced: Vec<Plane> = Vec::with_capacity(coarsest);
        for _ in 0..coarsest {
            let next = downsample2(reduced.last().unwrap_or(image));
            reduced.push(next);
        }
        Reductions { image, reduced }
    }

    /// Level `k` (0: the image itself, `k` at most [`Self::coarsest`]).
    pub fn level(&self, k: usize) -> &Plane {
        match k {
            0 => self.image,
            k => &self.reduced[k - 1],
        }
    }

    /// The coarsest level built.
    pub fn coarsest(&self) -> usize {
        self.reduced.len()
    }
}

/// The images one search matches: levels `finest..=coarsest` of `img`, each high-passed by
/// `p.highpass_radius`; `[0]` is level `finest`.
fn matching_pyramid(img: &Reductions, finest: usize, coarsest: usize, p: &DisparityParams) -> Vec<Plane> {
    (finest..=coarsest)
        .map(|level| {
            let src = img.level(level);
            if p.highpass_radius > 0 {
                highpass_rows(src, p.highpass_radius, p.threads)
            } else {
                src.clone()
            }
        })
        .collect()
}

/// Calls `f` on `threads` groups of `items` side by side (group `g` holds items `g`,
/// `g + threads`, ..., so that neighbouring items, which cost alike, spread over the
/// threads); the calling thread runs the first group.
fn in_parallel<T: Send>(threads: usize, items: impl IntoIterator<Item = T>, f: impl Fn(Vec<T>) + Sync) {
    let threads = threads.max(1);
    let mut groups: Vec<Vec<T>> = (0..threads).map(|_| Vec::new()).collect();
    for (i, item) in items.into_iter().enumerate() {
        groups[i % threads].push(item);
    }
    let mut groups = groups.into_iter().filter(|g| !g.is_empty());
    let Some(first) = groups.next() else {
        return;
    };
    let f = &f;
    std::thread::scope(|s| {
        for group in groups {
            s.spawn(move || f(group));
        }
        f(first);
    });
}

/// Rows of an image in bands of this many, for [`par_rows`].
const BAND: usize = 8;

/// Fills the rows (`w` wide) of `a` and `b` by `f(y, row_a, row_b)`, bands of rows side
/// by side on `threads` threads.
fn par_rows<A: Send, B: Send>(
    threads: usize,
    w: usize,
    a: &mut [A],
    b: &mut [B],
    f: impl Fn(usize, &mut [A], &mut [B]) + Sync,
) {
    let bands = a.chunks_mut(BAND * w).zip(b.chunks_mut(BAND * w)).enumerate();
    in_parallel(threads, bands, |bands| {
        for (band, (a, b)) in bands {
            for (row, (a, b)) in a.chunks_mut(w).zip(b.chunks_mut(w)).enumerate() {
                f(band * BAND + row, a, b);
            }
        }
    });
}

/// [`par_rows`] for one output.
fn par_rows1<A: Send>(threads: usize, w: usize, a: &mut [A], f: impl Fn(usize, &mut [A]) + Sync) {
    let mut none = vec![(); a.len()];
    par_rows(threads, w, a, &mut none, |y, a, _| f(y, a));
}

/// Summed-area table of `K` quantities at once, with a zero row and column in front:
/// `(w + 1) * (h + 1)` cells of `K` sums each, interleaved so that a window's `K` sums are
/// four reads.
struct Integral<const K: usize = 1> {
    w: usize,
    h: usize,
    /// Cell `c`'s sums at `s[c * K..(c + 1) * K]`.
    s: Vec<f64>,
}

impl<const K: usize> Integral<K> {
    /// The table of `f(x, y)`.
    fn of(w: usize, h: usize, f: impl Fn(usize, usize) -> [f64; K]) -> Self {
        let mut table = Self::zeros(w, h);
        table.fill(f);
        table
    }

    /// The table of zeros, to [`Self::fill`].
    fn zeros(w: usize, h: usize) -> Self {
        Integral {
            w,
            h,
            s: recycled::zeroed((w + 1) * (h + 1) * K),
        }
    }

    /// Recomputes the table in place from new values `f(x, y)`.
    fn fill(&mut self, f: impl Fn(usize, usize) -> [f64; K]) {
        let (w, h, w1) = (self.w, self.h, self.w + 1);
        for y in 0..h {
            let mut row = [0.0; K];
            for x in 0..w {
                let v = f(x, y);
                let (above, cell) = ((y * w1 + x + 1) * K, ((y + 1) * w1 + x + 1) * K);
                for k in 0..K {
                    row[k] += v[k];
                    self.s[cell + k] = self.s[above + k] + row[k];
                }
            }
        }
    }

    /// Sums over the window of radius `r` centred at `(x, y)`, clipped to the image.
    #[inline]
    fn sums(&self, x: usize, y: usize, r: usize) -> [f64; K] {
        let (x0, y0) = (x.saturating_sub(r), y.saturating_sub(r));
        let (x1, y1) = ((x + r + 1).min(self.w), (y + r + 1).min(self.h));
        let w1 = self.w + 1;
        let cell = |c: usize| -> &[f64; K] { self.s[c * K..(c + 1) * K].try_into().expect("K sums per cell") };
        let (a, b, c, d) = (
            cell(y1 * w1 + x1),
            cell(y0 * w1 + x1),
            cell(y1 * w1 + x0),
            cell(y0 * w1 + x0),
        );
        std::array::from_fn(|k| a[k] - b[k] - c[k] + d[k])
    }
}

impl<const K: usize> Drop for Integral<K> {
    fn drop(&mut self) {
        recycled::give_back(std::mem::take(&mut self.s));
    }
}

/// Large `f64` buffers kept for reuse. The tables above take tens of megabytes per level
/// and frame; allocated afresh, each page is faulted in and zeroed by the kernel again
/// (about 40 ms per frame for the fit's table on the 2-core development VM), so dropped
/// tables come back here and the next one of at most the same size reuses one.
mod recycled {
    use std::sync::Mutex;

    /// At most this many buffers and this many values (512 MiB) are kept; the smallest go
    /// first. (A search or refinement at 544x1024 holds a few tables at once, the
    /// largest 40 MB.)
    const KEPT: usize = 24;
    const KEPT_LEN: usize = 1 << 26;
    /// Smaller buffers are not worth keeping.
    const MIN_LEN: usize = 1 << 16;

    static POOL: Mutex<Vec<Vec<f64>>> = Mutex::new(Vec::new());

    /// A buffer of `len` zeros: the smallest kept one that holds it, else a new one.
    pub(super) fn zeroed(len: usize) -> Vec<f64> {
        let mut v = {
            let mut pool = POOL.lock().unwrap_or_else(|e| e.into_inner());
            let best = (0..pool.len())
                .filter(|&i| pool[i].capacity() >= len)
                .min_by_key(|&i| pool[i].capacity());
            best.map(|i| pool.swap_remove(i)).unwrap_or_default()
        };
        v.clear();
        v.resize(len, 0.0);
        v
    }

    pub(super) fn give_back(v: Vec<f64>) {
        if v.capacity() < MIN_LEN {
            return;
        }
        let mut pool = POOL.lock().unwrap_or_else(|e| e.into_inner());
        pool.push(v);
        while pool.len() > KEPT || pool.iter().map(Vec::capacity).sum::<usize>() > KEPT_LEN {
            let smallest = (0..pool.len()).min_by_key(|&i| pool[i].capacity()).expect("not empty");
            pool.swap_remove(smallest);
        }
    }

    #[cfg(test)]
    mod tests {
        #[test]
        fn a_reused_buffer_comes_back_zeroed_and_the_pool_stays_bounded() {
            let mut v = super::zeroed(super::MIN_LEN * 2);
            v.iter_mut().for_each(|x| *x = 7.0);
            super::give_back(v);
            // Other tests share the pool: whichever buffer comes back, it holds zeros only.
            let w = super::zeroed(super::MIN_LEN);
            assert_eq!(w.len(), super::MIN_LEN);
            assert!(w.iter().all(|&x| x == 0.0));
            for _ in 0..2 * super::KEPT {
                super::give_back(vec![1.0; super::MIN_LEN]);
            }
            let pool = super::POOL.lock().unwrap();
            assert!(pool.len() <= super::KEPT);
            assert!(pool.iter().map(Vec::capacity).sum::<usize>() <= super::KEPT_LEN);
        }
    }
}

impl Integral<1> {
    fn new(w: usize, h: usize, f: impl Fn(usize) -> f64) -> Self {
        Integral::of(w, h, |x, y| [f(y * w + x)])
    }

    /// Sum over the window of radius `r` centred at `(x, y)`, clipped to the image.
    #[inline]
    fn window(&self, x: usize, y: usize, r: usize) -> f64 {
        self.sums(x, y, r)[0]
    }
}

/// Raw matches at one level: disparity (level pixels) and confidence weight.
fn match_level(
    nir: &Plane,
    vis: &Plane,
    prior: &Plane,
    offsets: (i32, i32),
    partial_weight: f32,
    p: &DisparityParams,
) -> (Plane, Plane) {
    let (w, h) = (nir.width, nir.height);
    let n = w * h;
    // VIS warped by the prior.
    let mut warped = vec![f32::NAN; n];
    par_rows1(p.threads, w, &mut warped, |y, row| {
        for (x, v) in row.iter_mut().enumerate() {
            let d = prior.data[y * w + x];
            if d.is_finite() {
                *v = sample_bilinear(&vis.data, w, h, x as f64 + d as f64, y as f64).unwrap_or(f32::NAN);
            }
        }
    });
    let r = p.window_radius;
    let full = ((2 * r + 1) * (2 * r + 1)) as f64;
    let fin = |v: f32| if v.is_finite() { v as f64 } else { 0.0 };
    let bad = |v: f32| if v.is_finite() { 0.0 } else { 1.0 };
    // Texture gate: a window counts only if both images vary well above the noise floor
    // there. Demosaicked noise is spatially correlated, so noise alone can reach a high
    // |ZNCC|; the floor is the 10th percentile of the local standard deviation (uniform
    // areas), capped at the median so at least half of a well-textured image passes.
    let gate = |sd: &[f32]| -> f32 {
        let mut v: Vec<f32> = sd.iter().cloned().filter(|v| v.is_finite()).collect();
        if v.is_empty() {
            return f32::INFINITY;
        }
        // Two order statistics: selections, not a sort (the values are those of a sort).
        let (k10, k50) = (v.len() / 10, v.len() / 2);
        let median = *v.select_nth_unstable_by(k50, f32::total_cmp).1;
        let p10 = *v[..=k50].select_nth_unstable_by(k10, f32::total_cmp).1;
        (p.texture_factor * p10).min(median)
    };
    // One image's windows: their sum and the ZNCC's normalisation, 1 / sqrt of their sum of
    // squared deviations, once per window for every offset below (0 where the window is
    // flat: not matched); where a window is complete, its standard deviation, and the
    // image's texture gate.
    let side = |img: &[f32], threads: usize| -> (Vec<(f64, f64)>, Vec<f32>, f32) {
        // Each window's sum, sum of squares and count of unknown samples.
        let stats = Integral::of(w, h, |x, y| {
            let v = img[y * w + x];
            [fin(v), fin(v).powi(2), bad(v)]
        });
        let mut m = vec![(0.0, 0.0); n];
        let mut sd = vec![f32::NAN; n];
        par_rows(threads, w, &mut m, &mut sd, |y, m, sd| {
            if y < r || y + r >= h {
                return;
            }
            for x in r..w.saturating_sub(r) {
                let [s, sq, unknown] = stats.sums(x, y, r);
                let dev = sq - s * s / full;
                m[x] = (s, if dev > 1e-12 * full { 1.0 / dev.sqrt() } else { 0.0 });
                if unknown == 0.0 {
                    sd[x] = (dev.max(0.0) / full).sqrt() as f32;
                }
            }
        });
        let g = gate(&sd);
        (m, sd, g)
    };
    // The two images side by side (the same values on any number of threads).
    let ((n_mom, n_sd, n_gate), (w_mom, w_sd, w_gate)) = if p.threads > 1 {
        let half = p.threads / 2;
        std::thread::scope(|s| {
            let other = s.spawn(|| side(&warped, half));
            let reference = side(&nir.data, p.threads - half);
            (reference, other.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
        })
    } else {
        (side(&nir.data, 1), side(&warped, 1))
    };
    let (o_min, o_max) = offsets;
    let count = (o_max - o_min + 1) as usize;
    // zncc[o][pixel]
    let mut zncc = vec![f32::NAN; count * n];
    // The offsets side by side, each thread with one table of products, refilled for each
    // of its offsets.
    in_parallel(p.threads, (o_min..=o_max).zip(zncc.chunks_mut(n)), |offsets| {
        let mut prod = Integral::<1>::zeros(w, h);
        for (o, zncc) in offsets {
            prod.fill(|x, y| {
                let xs = x as i64 + o as i64;
                if xs < 0 || xs >= w as i64 {
                    [0.0]
                } else {
                    [fin(nir.data[y * w + x]) * fin(warped[y * w + xs as usize])]
                }
            });
            for y in r..h.saturating_sub(r) {
                for x in r..w.saturating_sub(r) {
                    let xs = x as i64 + o as i64;
                    if xs < r as i64 || xs + r as i64 >= w as i64 {
                        continue;
                    }
                    let xs = xs as usize;
                    if !(n_sd[y * w + x] >= n_gate && w_sd[y * w + xs] >= w_gate) {
                        continue;
                    }
                    let ((sn, n_inv), (sw, w_inv)) = (n_mom[y * w + x], w_mom[y * w + xs]);
                    if n_inv == 0.0 || w_inv == 0.0 {
                        continue;
                    }
                    let cov = prod.window(x, y, r) - sn * sw / full;
                    zncc[y * w + x] = (cov * (n_inv * w_inv)) as f32;
                }
            }
        }
    });
    // Horizontal-gradient energy of the reference image: a window's x-shift information
    // sits where its gradients are, so a match counts in proportion to how much of its
    // window's gradient energy lies at its centre (pixels beside an edge, whose window
    // only touches the edge at its border, are biased and get little weight).
    let gx2 = |i: usize| -> f64 {
        let x = i % w;
        if x == 0 || x + 1 >= w {
            return 0.0;
        }
        let g = fin(nir.data[i + 1]) - fin(nir.data[i - 1]);
        g * g
    };
    let g_int = Integral::new(w, h, gx2);
    let mut disp = Plane::filled(w, h, f32::NAN);
    let mut conf = Plane::new(w, h);
    par_rows(p.threads, w, &mut disp.data, &mut conf.data, |y, disp, conf| {
        for x in 0..w {
            let i = y * w + x;
            let prior_d = prior.data[i];
            if !prior_d.is_finite() {
                continue;
            }
            // Every candidate must have been scored: near the borders the true match may be
            // among the unscored ones, and the best of the rest would be a false match. With
            // `partial_weight` such a match counts that much instead, its peak among the
            // scored candidates.
            let partial = (0..count).any(|k| !zncc[k * n + i].is_finite());
            if partial && (partial_weight.is_nan() || partial_weight <= 0.0) {
                continue;
            }
            let Some(k) = (0..count).filter(|&j| zncc[j * n + i].is_finite()).reduce(|k, j| {
                if zncc[j * n + i].abs() > zncc[k * n + i].abs() {
                    j
                } else {
                    k
                }
            }) else {
                continue;
            };
            let s = zncc[k * n + i].abs();
            if s < p.min_similarity || k == 0 || k == count - 1 {
                continue; // weak, or the optimum may lie outside the searched range
            }
            // Unique: no other local peak (two or more candidates away) nearly as good.
            let rival = (0..count)
                .filter(|&j| j + 1 < k || j > k + 1)
                .map(|j| zncc[j * n + i].abs())
                .fold(0.0f32, f32::max); // f32::max skips the unscored (NaN) ones
            if rival > s - p.uniqueness_margin {
                continue;
            }
            let sign = zncc[k * n + i].signum();
            let (a, b, c) = (zncc[(k - 1) * n + i] * sign, s, zncc[(k + 1) * n + i] * sign);
            if !(a.is_finite() && c.is_finite()) {
                continue;
            }
            let curv = a - 2.0 * b + c;
            if curv >= -1e-6 {
                continue;
            }
            let delta = (0.5 * (a - c) / curv).clamp(-0.5, 0.5);
            let offset = (o_min + k as i32) as f32 + delta;
            let base = if p.prior_at_match {
                // The warp sampled the prior at the candidates' columns, all of them inside
                // the row (the peak and its neighbours were scored): interpolate around the
                // offset.
                let at = x as f32 + offset;
                let x0 = (at.floor().max(0.0) as usize).min(w - 2);
                let t = at - x0 as f32;
                let row = &prior.data[y * w..(y + 1) * w];
                row[x0] * (1.0 - t) + row[x0 + 1] * t
            } else {
                prior_d
            };
            if !base.is_finite() {
                continue;
            }
            disp[x] = base + offset;
            let q = ((s - p.min_similarity) / (1.0 - p.min_similarity)).clamp(0.0, 1.0);
            let total = g_int.window(x, y, r);
            let centre = g_int.window(x, y, 1) * full / 9.0;
            let centred = if total > 0.0 {
                (centre / total).min(1.0) as f32
            } else {
                0.0
            };
            // Peak sharpness: a smooth ramp correlates well at every shift, so only a curved
            // peak localises the match.
            let sharp = -curv / (-curv + p.peak_curvature);
            let weight = if partial { partial_weight.min(1.0) } else { 1.0 };
            conf[x] = q * q * centred * centred * sharp * weight;
        }
    });
    (disp, conf)
}

/// Confidence-weighted local affine fit of `disp` (two passes, the second without
/// outliers); falls back to `prior` where no radius has support. Returns the fit and the
/// support (sum of weights used; 0 where the prior was kept).
fn fit_level(disp: &Plane, conf: &Plane, prior: &Plane, range: (f32, f32), p: &DisparityParams) -> (Plane, Plane) {
    let (w, h) = (disp.width, disp.height);
    let mut weights: Vec<f64> = (0..w * h)
        .map(|i| {
            if disp.data[i].is_finite() {
                conf.data[i] as f64
            } else {
                0.0
            }
        })
        .collect();
    let mut fit = Plane::filled(w, h, f32::NAN);
    let mut support = Plane::new(w, h);
    // Weighted moments of position and disparity: w, wx, wy, wxx, wxy, wyy, wd, wxd, wyd.
    let moments = |weights: &[f64], x: usize, y: usize| {
        let i = y * w + x;
        let d = if disp.data[i].is_finite() {
            disp.data[i] as f64
        } else {
            0.0
        };
        let (wi, x, y) = (weights[i], x as f64, y as f64);
        [
            wi,
            wi * x,
            wi * y,
            wi * x * x,
            wi * x * y,
            wi * y * y,
            wi * d,
            wi * x * d,
            wi * y * d,
        ]
    };
    let mut sums = Integral::of(w, h, |x, y| moments(&weights, x, y));
    for pass in 0..2 {
        if pass > 0 {
            sums.fill(|x, y| moments(&weights, x, y));
        }
        // Rows side by side.
        let (sums, wt) = (&sums, &weights);
        par_rows(
            p.threads,
            w,
            &mut fit.data,
            &mut support.data,
            |y, fit_row, support_row| {
                for x in 0..w {
                    let i = y * w + x;
                    fit_row[x] = prior.data[i];
                    support_row[x] = 0.0;
                    // The first pass's fit only serves to reject the matches far from it.
                    if pass == 0 && wt[i] <= 0.0 {
                        continue;
                    }
                    let mut fallback: Option<f64> = None;
                    for &r in &p.fit_radii {
                        let [sw, s_x, s_y, s_xx, s_xy, s_yy, sd, s_xd, s_yd] = sums.sums(x, y, r);
                        if sw < p.min_support {
                            continue;
                        }
                        let (cx, cy) = (x as f64, y as f64);
                        // Weighted sums with coordinates relative to the window centre.
                        let sx = s_x - cx * sw;
                        let sy = s_y - cy * sw;
                        let sxx = s_xx - 2.0 * cx * s_x + cx * cx * sw;
                        let syy = s_yy - 2.0 * cy * s_y + cy * cy * sw;
                        let sxy = s_xy - cx * s_y - cy * s_x + cx * cy * sw;
                        let sxd = s_xd - cx * sd;
                        let syd = s_yd - cy * sd;
                        // Spread of the matches: the smaller eigenvalue of their position covariance.
                        let (mx, my) = (sx / sw, sy / sw);
                        let (vxx, vyy, vxy) = (sxx / sw - mx * mx, syy / sw - my * my, sxy / sw - mx * my);
                        let half_tr = 0.5 * (vxx + vyy);
                        let lmin = half_tr - (0.25 * (vxx - vyy).powi(2) + vxy * vxy).sqrt();
                        if lmin >= (r * r) as f64 / 16.0 {
                            // The affine least-squares fit d = a + b x + c y about the matches'
                            // centroid: (b, c) from their covariances (a 2x2 system whose
                            // determinant is at least lmin^2 > 0), a at the window centre.
                            let md = sd / sw;
                            let (vxd, vyd) = (sxd / sw - mx * md, syd / sw - my * md);
                            let det = vxx * vyy - vxy * vxy;
                            let b = (vxd * vyy - vxy * vyd) / det;
                            let c = (vxx * vyd - vxy * vxd) / det;
                            let a = md - b * mx - c * my;
                            if a.is_finite() {
                                fit_row[x] = a as f32;
                                support_row[x] = sw as f32;
                                fallback = None;
                                break;
                            }
                        }
                        if fallback.is_none() {
                            // Matches only on one side or in a strip: keep the prior's slant and
                            // take the offset from the matches.
                            let (bp, cp) = prior_slope(prior, x, y);
                            let a = (sd - bp * sx - cp * sy) / sw;
                            if a.is_finite() {
                                fallback = Some(a);
                                // Negative: extrapolated from matches on one side only.
                                support_row[x] = -(sw as f32);
                            }
                        }
                    }
                    if let Some(a) = fallback {
                        fit_row[x] = a as f32;
                    }
                }
            },
        );
        // No estimate may leave the searched disparity interval (extrapolation at borders).
        for v in &mut fit.data {
            if v.is_finite() {
                *v = v.clamp(range.0, range.1);
            }
        }
        if pass == 0 {
            // Reject matches far from the first fit (gross mismatches), then refit.
            for i in 0..w * h {
                if weights[i] > 0.0 && (disp.data[i] - fit.data[i]).abs() > 1.0 {
                    weights[i] = 0.0;
                }
            }
        }
    }
    (fit, support)
}

/// Local slope (d/dx, d/dy) of the prior by central differences 4 pixels apart (0 where
/// unknown).
fn prior_slope(prior: &Plane, x: usize, y: usize) -> (f64, f64) {
    let k = 4;
    let (w, h) = (prior.width, prior.height);
    let diff = |a: (usize, usize), b: (usize, usize)| {
        let (va, vb) = (prior.at(a.0, a.1), prior.at(b.0, b.1));
        let dist = (b.0 as f64 - a.0 as f64) + (b.1 as f64 - a.1 as f64);
        if va.is_finite() && vb.is_finite() && dist > 0.0 {
            (vb - va) as f64 / dist
        } else {
            0.0
        }
    };
    // Real surfaces change disparity by far less than half a pixel per pixel; a larger
    // slope is an artefact of extrapolation and must not be propagated.
    let bx = diff((x.saturating_sub(k), y), ((x + k).min(w - 1), y)).clamp(-0.5, 0.5);
    let by = diff((x, y.saturating_sub(k)), (x, (y + k).min(h - 1))).clamp(-0.5, 0.5);
    (bx, by)
}

/// Upsamples a level's disparity (level pixels) to the next finer level (its pixels).
fn upsample_disparity(src: &Plane, w: usize, h: usize) -> Plane {
    let mut out = Plane::new(w, h);
    for y in 0..h {
        for x in 0..w {
            let sx = ((x as f64 + 0.5) / 2.0 - 0.5).clamp(0.0, (src.width - 1) as f64);
            let sy = ((y as f64 + 0.5) / 2.0 - 0.5).clamp(0.0, (src.height - 1) as f64);
            out.data[y * w + x] = 2.0 * sample_bilinear(&src.data, src.width, src.height, sx, sy).unwrap_or(f32::NAN);
        }
    }
    out
}

/// A dense disparity method the pipeline can run: the classic coarse-to-fine search
/// ([`ClassicDisparity`]) or a network through ONNX Runtime (the edge application's
/// `specfuse-nn` crate). The pipeline keeps one instance per direction, so a method may
/// keep state between frames (a warm start from the previous frame's field).
pub trait DisparityMethod: Send {
    /// The method's command-line name (`classic`, `stereonet`, `raft`).
    fn name(&self) -> &str;
    /// The field of the rectified pair with `reference` as the reference grid:
    /// `x_other = x_reference + d` (full-resolution pixels). `params` carries the search
    /// interval of the configured working distances. An `Err` names what failed (a network
    /// run); the pipeline turns it into [`crate::pipeline::PipelineError::Disparity`].
    fn estimate(
        &mut self,
        reference: &Plane,
        other: &Plane,
        params: &DisparityParams,
    ) -> Result<DisparityField, String>;
    /// Forgets any state carried between frames (a new scene, a reconnect).
    fn reset(&mut self) {}
}

/// [`disparity_coarse_to_fine`] as a [`DisparityMethod`] (stateless).
#[derive(Clone, Copy, Debug, Default)]
pub struct ClassicDisparity;

impl DisparityMethod for ClassicDisparity {
    fn name(&self) -> &str {
        "classic"
    }

    fn estimate(
        &mut self,
        reference: &Plane,
        other: &Plane,
        params: &DisparityParams,
    ) -> Result<DisparityField, String> {
        Ok(disparity_coarse_to_fine(reference, other, params))
    }
}

impl DisparityField {
    /// A field from a dense estimate on the grid of level `level` (full-resolution size
    /// divided by `2^level`), in full-resolution pixels, NaN where unknown: every finite
    /// value counts as interpolated (support 1), as a dense method's output is.
    pub fn dense(level: usize, disparity: Plane) -> Self {
        let support = Plane {
            width: disparity.width,
            height: disparity.height,
            data: disparity
                .data
                .iter()
                .map(|d| if d.is_finite() { 1.0 } else { 0.0 })
                .collect(),
        };
        DisparityField {
            level,
            matches: disparity.clone(),
            confidence: support.clone(),
            disparity,
            support,
        }
    }
}

/// The largest disparity a rectified pair `width` pixels wide can show (at least 1): a
/// match lies inside the other image. A search bound beyond it only moves the search
/// outside the image.
pub fn widest_disparity(width: usize) -> f64 {
    width.saturating_sub(1).max(1) as f64
}

/// Left-right consistency check of two dense maps in the Middlebury convention: `left`
/// holds the left view's disparity (`x_right = x - d`), `right` the right view's
/// (`x_left = x + d`), both positive. A left pixel keeps its value only if the right
/// view's disparity at the nearest pixel it maps to agrees within `max_diff` pixels;
/// pixels that map outside the right image, disagree (occlusions, mismatches) or are
/// not finite become NaN.
pub fn left_right_consistent(left: &Plane, right: &Plane, max_diff: f32) -> Plane {
    assert_eq!((left.width, left.height), (right.width, right.height));
    let w = left.width;
    let mut out = left.clone();
    for y in 0..left.height {
        for x in 0..w {
            let d = left.data[y * w + x];
            let xr = (x as f32 - d).round();
            let ok = d.is_finite() && xr >= 0.0 && xr <= (w - 1) as f32 && {
                let dr = right.data[y * w + xr as usize];
                dr.is_finite() && (d - dr).abs() <= max_diff
            };
            if !ok {
                out.data[y * w + x] = f32::NAN;
            }
        }
    }
    out
}

/// Computes the disparity field of a rectified pair (`nir` is the reference view).
pub fn disparity_coarse_to_fine(nir: &Plane, vis: &Plane, p: &DisparityParams) -> DisparityField {
    let top = p.coarsest_level;
    disparity_coarse_to_fine_reduced(&Reductions::new(nir, top), &Reductions::new(vis, top), p)
}

/// [`disparity_coarse_to_fine`] of images already reduced to at least `p.coarsest_level`.
pub fn disparity_coarse_to_fine_reduced(nir: &Reductions, vis: &Reductions, p: &DisparityParams) -> DisparityField {
    let (n0, v0) = (nir.level(0), vis.level(0));
    assert_eq!((n0.width, n0.height), (v0.width, v0.height));
    let top = p.coarsest_level;
    assert!(nir.coarsest() >= top && vis.coarsest() >= top, "reduced to level {top}");
    // Match local structure, not brightness: the two spectral ranges see different smooth
    // variations (shading of chromophores, oxygenation) but share edges and vessels.
    let finest = p.finest_level.min(top);
    let pyr_n = matching_pyramid(nir, finest, top, p);
    let pyr_v = matching_pyramid(vis, finest, top, p);
    let s = (1usize << top) as f64;
    let (w, h) = (pyr_n[top - finest].width, pyr_n[top - finest].height);
    let prior = Plane::new(w, h);
    let offsets = (
        (p.min_disparity / s).floor() as i32 - 1,
        (p.max_disparity / s).ceil() as i32 + 1,
    );
    let (d, c) = match_level(&pyr_n[top - finest], &pyr_v[top - finest], &prior, offsets, 0.0, p);
    let range_at = |level: usize| {
        let s = (1usize << level) as f64;
        ((p.min_disparity / s) as f32 - 2.0, (p.max_disparity / s) as f32 + 2.0)
    };
    let (mut est, mut support) = fit_level(&d, &c, &prior, range_at(top), p);
    let (mut last_d, mut last_c) = (d, c);
    for level in (finest..top).rev() {
        let (n, v) = (&pyr_n[level - finest], &pyr_v[level - finest]);
        let (passes, last) = if level == finest {
            (p.finest_passes.max(1), Round::last(p))
        } else {
            (1, Round::plain(p))
        };
        let upsampled = upsample_disparity(&est, n.width, n.height);
        (est, support, last_d, last_c) = search_residual(n, v, upsampled, passes, last, range_at(level), p);
    }
    scaled_field(finest, est, support, last_d, last_c)
}

/// How a round of [`search_residual`] matches: its search radius (level pixels) and the
/// weight of its matches not every candidate of which was scored (0: dropped).
#[derive(Clone, Copy)]
struct Round {
    radius: i32,
    partial_weight: f32,
}

impl Round {
    /// Every round but the finest level's last: `+-search_radius`, every candidate scored.
    fn plain(p: &DisparityParams) -> Round {
        Round {
            radius: p.search_radius,
            partial_weight: 0.0,
        }
    }

    /// The last round at the finest level: [`DisparityParams::last_pass_radius`] and
    /// [`DisparityParams::last_pass_partial_weight`].
    fn last(p: &DisparityParams) -> Round {
        Round {
            radius: p.last_pass_radius.unwrap_or(p.search_radius),
            partial_weight: p.last_pass_partial_weight,
        }
    }
}

/// `passes` rounds of the residual search (around `prior`, level pixels; the last round as
/// `last`, the others [`Round::plain`]) and its local affine fit at one level, each round
/// from the previous fit. Returns the fit, its support and the last round's raw matches
/// and confidence.
fn search_residual(
    nir: &Plane,
    vis: &Plane,
    mut prior: Plane,
    passes: usize,
    last: Round,
    range: (f32, f32),
    p: &DisparityParams,
) -> (Plane, Plane, Plane, Plane) {
    let passes = passes.max(1);
    let mut out = None;
    for pass in 0..passes {
        let round = if pass + 1 == passes { last } else { Round::plain(p) };
        let r = round.radius;
        assert!(
            r >= 1,
            "a residual search radius of {r} level pixels: it must be at least 1"
        );
        let (d, c) = match_level(nir, vis, &prior, (-r, r), round.partial_weight, p);
        let (est, support) = fit_level(&d, &c, &prior, range, p);
        prior = est.clone();
        out = Some((est, support, d, c));
    }
    out.expect("at least one pass")
}

/// A field from level-pixel estimates: disparity and matches scaled to full-resolution
/// pixels.
fn scaled_field(level: usize, mut est: Plane, support: Plane, mut matches: Plane, confidence: Plane) -> DisparityField {
    let scale = (1usize << level) as f32;
    for v in est.data.iter_mut().chain(matches.data.iter_mut()) {
        *v *= scale;
    }
    DisparityField {
        level,
        disparity: est,
        support,
        matches,
        confidence,
    }
}

/// Refines a dense estimate (a disparity network's, which resolves about one of its
/// coarse cells) with the finest level of the search above: at `p.finest_level`,
/// `p.finest_passes` rounds match the high-passed images within `p.search_radius` level
/// pixels of the estimate (the last round `p.last_pass_radius`) and fit the matches locally
/// (`p.fit_radii`); with `p.refine_from_prior_level` one round at each coarser level down
/// from the estimate's own comes first. Where matches
/// surround a pixel their fit replaces the estimate (sub-pixel exact on smooth surfaces,
/// as the classic search is); elsewhere (no texture, occlusions, an estimate further off
/// than the search radius, matches on one side only) the estimate stays. The support says
/// which: positive where the matches' fit replaced it, negative where matches lie on one
/// side only (the estimate kept, unconfirmed), 0 where there were none. A pixel has a
/// value exactly where `prior`, sampled on the level grid, has one. `prior` is in the convention of
/// [`disparity_coarse_to_fine`] (`x_other = x_reference + d`, full-resolution pixels),
/// `p.min_disparity..p.max_disparity` bounds the result.
pub fn refine_disparity(
    reference: &Plane,
    other: &Plane,
    prior: &DisparityField,
    p: &DisparityParams,
) -> DisparityField {
    let level = if p.refine_from_prior_level {
        p.finest_level.max(prior.level)
    } else {
        p.finest_level
    };
    refine_disparity_reduced(
        &Reductions::new(reference, level),
        &Reductions::new(other, level),
        prior,
        p,
    )
}

/// [`refine_disparity`] of images already reduced to at least `p.finest_level` (with
/// `p.refine_from_prior_level`, to the prior's level for its coarser passes: the levels
/// not reduced to are skipped).
pub fn refine_disparity_reduced(
    reference: &Reductions,
    other: &Reductions,
    prior: &DisparityField,
    p: &DisparityParams,
) -> DisparityField {
    let (r0, o0) = (reference.level(0), other.level(0));
    assert_eq!((r0.width, r0.height), (o0.width, o0.height));
    let level = p.finest_level;
    assert!(
        reference.coarsest() >= level && other.coarsest() >= level,
        "reduced to level {level}"
    );
    // The levels it passes through: from the prior's (reduced that far) or the finest alone.
    let from = if p.refine_from_prior_level {
        prior.level.max(level).min(reference.coarsest()).min(other.coarsest())
    } else {
        level
    };
    let mut pyr_n = matching_pyramid(reference, level, from, p);
    let mut pyr_v = matching_pyramid(other, level, from, p);
    let range_at = |lv: usize| {
        let s = (1usize << lv) as f64;
        ((p.min_disparity / s) as f32, (p.max_disparity / s) as f32)
    };
    // Writes the prior, on the grid of level `lv` in its pixels, into `dst`: everywhere,
    // or (`unknown_only`) where `dst` or the prior has no value.
    let put_prior = |lv: usize, dst: &mut Plane, unknown_only: bool| {
        let s = (1usize << lv) as f64;
        par_rows1(p.threads, dst.width, &mut dst.data, |y, row| {
            for (x, v) in row.iter_mut().enumerate() {
                let (xf, yf) = ((x as f64 + 0.5) * s - 0.5, (y as f64 + 0.5) * s - 0.5);
                let q = prior.at(xf, yf) / s as f32;
                if !unknown_only || !q.is_finite() || !v.is_finite() {
                    *v = q;
                }
            }
        });
    };
    let mut start = Plane::new(pyr_n[from - level].width, pyr_n[from - level].height);
    put_prior(from, &mut start, false);
    for lv in (level + 1..=from).rev() {
        let (n, v) = (&pyr_n[lv - level], &pyr_v[lv - level]);
        let (mut est, support, _, _) = search_residual(n, v, start.clone(), 1, Round::plain(p), range_at(lv), p);
        for ((e, s0), sup) in est.data.iter_mut().zip(&start.data).zip(&support.data) {
            if !s0.is_finite() || !e.is_finite() || *sup <= 0.0 {
                *e = *s0;
            }
        }
        let finer = &pyr_n[lv - 1 - level];
        start = upsample_disparity(&est, finer.width, finer.height);
    }
    if from > level {
        // Known exactly where the prior is (each bilinear upsampling widens an unknown area
        // by a pixel); where the passes left no value, the prior's.
        put_prior(level, &mut start, true);
    }
    let (n, v) = (pyr_n.swap_remove(0), pyr_v.swap_remove(0));
    let (mut est, mut support, d, c) = search_residual(
        &n,
        &v,
        start.clone(),
        p.finest_passes,
        Round::last(p),
        range_at(level),
        p,
    );
    // Extrapolation from matches on one side (negative support) carries the slope's error
    // over up to the largest fit radius: there the dense estimate is the better one, but
    // its matches did not confirm it, so the support stays negative (a caller that trusts
    // only interpolated values, as the pipeline does, drops it). Where the estimate is
    // unknown (no data in the reference view) it stays unknown, support 0.
    for ((e, s0), sup) in est.data.iter_mut().zip(&start.data).zip(support.data.iter_mut()) {
        if !s0.is_finite() || !e.is_finite() {
            *e = *s0;
            *sup = 0.0;
        } else if *sup < 0.0 {
            *e = *s0;
        }
    }
    scaled_field(p.finest_level, est, support, d, c)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn left_right_check_keeps_consistent_pixels_and_drops_occlusions() {
        // A background at d = 2 with a foreground strip at d = 6 over the left view's
        // columns 10..16 (the right view's 4..10). The left view's background columns
        // 6..10 map into the strip (hidden from the right camera: occluded) and its first
        // two columns fall outside the right image; every other pixel is consistent.
        let (w, h) = (32, 3);
        let mut left = Plane::new(w, h);
        let mut right = Plane::new(w, h);
        for y in 0..h {
            for x in 0..w {
                left.data[y * w + x] = if (10..16).contains(&x) { 6.0 } else { 2.0 };
                right.data[y * w + x] = if (4..10).contains(&x) { 6.0 } else { 2.0 };
            }
        }
        // A mismatch: one left pixel off by 1.5 px fails a 1 px check.
        left.data[w + 25] = 3.5;
        let c = left_right_consistent(&left, &right, 1.0);
        for y in 0..h {
            for x in 0..w {
                let v = c.data[y * w + x];
                let valid = x >= 2 && !(6..10).contains(&x) && (y, x) != (1, 25);
                assert_eq!(v.is_finite(), valid, "({x}, {y}): {v}");
                if valid {
                    assert_eq!(v, left.data[y * w + x]);
                }
            }
        }
    }

    /// A smooth random-looking texture (sum of sines), sampled at continuous coordinates.
    fn texture(x: f64, y: f64) -> f32 {
        let v = (x * 0.071).sin() * (y * 0.053).cos()
            + 0.6 * (x * 0.23 + y * 0.11).sin()
            + 0.4 * (x * 0.017 - y * 0.19).cos()
            + 0.3 * ((x * 0.41).sin() * (y * 0.37).sin());
        (0.5 + 0.2 * v) as f32
    }

    /// A `w x h` pair of [`texture`] seen with disparity `truth` (a slanted plane): NIR the
    /// texture, VIS at `x_vis = x_nir + d` the same point with a different gain, offset and
    /// inverted contrast (brightness constancy does not hold).
    fn slanted_pair(w: usize, h: usize, truth: impl Fn(f64, f64) -> f64) -> (Plane, Plane) {
        let mut nir = Plane::new(w, h);
        let mut vis = Plane::new(w, h);
        for y in 0..h {
            for x in 0..w {
                let (xf, yf) = (x as f64, y as f64);
                nir.data[y * w + x] = texture(xf, yf);
                // Solve x_nir from x_vis iteratively for the slanted plane.
                let mut xn = xf;
                for _ in 0..20 {
                    xn = xf - truth(xn, yf);
                }
                vis.data[y * w + x] = 0.9 - 1.7 * texture(xn, yf);
            }
        }
        (nir, vis)
    }

    #[test]
    fn recovers_a_slanted_plane_across_a_contrast_change() {
        let (w, h) = (640, 320);
        // True disparity: a slanted plane, tens of pixels at the coarsest level.
        let truth = |x: f64, y: f64| 83.0 + 0.05 * x - 0.03 * y;
        let (nir, vis) = slanted_pair(w, h, truth);
        let p = DisparityParams {
            min_disparity: -50.0,
            max_disparity: 200.0,
            coarsest_level: 4,
            ..Default::default()
        };
        let f = disparity_coarse_to_fine(&nir, &vis, &p);
        assert_same_field(
            &f,
            &disparity_coarse_to_fine(
                &nir,
                &vis,
                &DisparityParams {
                    threads: 2,
                    ..p.clone()
                },
            ),
        );
        let mut err = Vec::new();
        for y in (20..h - 20).step_by(7) {
            for x in (20..w - 140).step_by(7) {
                let d = f.at(x as f64, y as f64) as f64;
                err.push((d - truth(x as f64, y as f64)).abs());
            }
        }
        err.sort_by(f64::total_cmp);
        let median = err[err.len() / 2];
        let p95 = err[err.len() * 95 / 100];
        assert!(median < 0.15 && p95 < 0.5, "median {median:.3} px, p95 {p95:.3} px");
    }

    #[test]
    fn a_match_takes_the_prior_where_the_warp_sampled_it() {
        // VIS is NIR shifted by a constant 3 px; the prior is a ramp through 3 px (slope
        // 0.05), so the matched offset o is about 3 - prior(x + o): o + prior(x + o) is the
        // shift the window measured, o + prior(x) is off by the ramp's rise over o.
        let (w, h) = (96, 60);
        let mut nir = Plane::new(w, h);
        let mut vis = Plane::new(w, h);
        let mut prior = Plane::new(w, h);
        for y in 0..h {
            for x in 0..w {
                let (xf, yf) = (x as f64, y as f64);
                // The texture at 1/2.5 of its scale: fine enough that the matches are
                // unique within +-2 px.
                nir.data[y * w + x] = texture(2.5 * xf, 2.5 * yf);
                vis.data[y * w + x] = texture(2.5 * (xf - 3.0), 2.5 * yf);
                prior.data[y * w + x] = 3.0 + 0.05 * (xf as f32 - 48.0);
            }
        }
        let err = |prior_at_match: bool| {
            let p = DisparityParams {
                highpass_radius: 0,
                prior_at_match,
                ..Default::default()
            };
            let (d, _) = match_level(&nir, &vis, &prior, (-2, 2), 0.0, &p);
            let e: Vec<f64> = d
                .data
                .iter()
                .filter(|d| d.is_finite())
                .map(|d| (*d as f64 - 3.0).abs())
                .collect();
            assert!(e.len() > w * h / 10, "{} matches", e.len());
            e.iter().sum::<f64>() / e.len() as f64
        };
        let (at_pixel, at_match) = (err(false), err(true));
        // The rest (0.034 px here) is the sub-pixel peak's own bias, the same both ways.
        assert!(
            at_match < 0.8 * at_pixel,
            "mean error {at_match:.3} px at the match, {at_pixel:.3} at the pixel"
        );
    }

    #[test]
    fn a_partial_weight_keeps_the_matches_beside_a_flat_area_at_that_weight() {
        // Texture left of column 60, flat to its right, VIS shifted by 3 px; the prior is
        // right. Searching +-4, a window within a few pixels of the flat area has shifted
        // windows there (untextured, not scored), as a window near the image's border has
        // shifted windows outside it.
        let (w, h) = (120, 40);
        let mut nir = Plane::new(w, h);
        let mut vis = Plane::new(w, h);
        let flat = |x: f64| x >= 60.0;
        for y in 0..h {
            for x in 0..w {
                let (xf, yf) = (x as f64, y as f64);
                nir.data[y * w + x] = if flat(xf) { 0.4 } else { texture(2.5 * xf, 2.5 * yf) };
                let xn = xf - 3.0;
                vis.data[y * w + x] = if flat(xn) { 0.4 } else { texture(2.5 * xn, 2.5 * yf) };
            }
        }
        let prior = Plane::filled(w, h, 3.0);
        let p = DisparityParams {
            highpass_radius: 0,
            ..Default::default()
        };
        let (d0, c0) = match_level(&nir, &vis, &prior, (-4, 4), 0.0, &p);
        let (d1, c1) = match_level(&nir, &vis, &prior, (-4, 4), 0.1, &p);
        let (d_full, c_full) = match_level(&nir, &vis, &prior, (-4, 4), 1.0, &p);
        let (mut beside_flat, mut beside_border) = (0, 0);
        for i in 0..w * h {
            if d0.data[i].is_finite() {
                // Every candidate scored: the same match either way.
                assert_eq!((d0.data[i], c0.data[i]), (d1.data[i], c1.data[i]), "pixel {i}");
            } else if d1.data[i].is_finite() {
                let x = i % w;
                // Beside the flat area, or where shifted windows leave the image.
                if (52..64).contains(&x) {
                    beside_flat += 1;
                } else {
                    assert!(x < 8, "column {x}: neither beside the flat area nor the border");
                    beside_border += 1;
                }
                assert!((d1.data[i] - 3.0).abs() < 0.5, "pixel {i}: {}", d1.data[i]);
                // The same match at a tenth of its full weight.
                assert_eq!(d1.data[i], d_full.data[i], "pixel {i}");
                let want = 0.1 * c_full.data[i];
                assert!(
                    (c1.data[i] - want).abs() <= 1e-6 * want.max(1e-6),
                    "pixel {i}: {} vs {want}",
                    c1.data[i]
                );
            }
        }
        assert!(
            beside_flat >= h && beside_border >= h,
            "partly scored matches kept: {beside_flat} beside the flat area, {beside_border} beside the border"
        );
    }

    #[test]
    fn refinement_from_the_prior_level_brings_in_an_estimate_beyond_the_finest_search() {
        // A slanted plane; the estimate, on a grid `2^prior_level` coarser than the image, is
        // off everywhere by 1.6 px of the finest level refined at: beyond the +-2 level
        // pixels it searches around it (the peak must lie inside the range), but within
        // reach of the estimate's own level. One corner of the estimate is unknown.
        for (w, h, prior_level, finest_level) in [(480, 240, 2, 0), (960, 480, 3, 1)] {
            let truth = |x: f64, y: f64| 41.0 + 0.04 * x - 0.02 * y;
            let (nir, vis) = slanted_pair(w, h, truth);
            let cell = 1usize << prior_level;
            let off = 3.2 * (1usize << finest_level) as f64;
            let (lw, lh) = (w / cell, h / cell);
            let mut coarse = Plane::new(lw, lh);
            for j in 0..lh {
                for i in 0..lw {
                    let (x, y) = (
                        (cell * i) as f64 + 0.5 * (cell - 1) as f64,
                        (cell * j) as f64 + 0.5 * (cell - 1) as f64,
                    );
                    coarse.data[j * lw + i] = if i < 3 && j < 3 {
                        f32::NAN
                    } else {
                        (truth(x, y) + off) as f32
                    };
                }
            }
            let prior = DisparityField::dense(prior_level, coarse);
            let refined = |from_prior_level: bool| {
                let p = DisparityParams {
                    min_disparity: 0.0,
                    max_disparity: 100.0,
                    finest_level,
                    refine_from_prior_level: from_prior_level,
                    ..Default::default()
                }
                .refinement();
                refine_disparity(&nir, &vis, &prior, &p)
            };
            let median_error = |f: &DisparityField| {
                let mut e: Vec<f64> = (32..h - 32)
                    .step_by(5)
                    .flat_map(|y| (32..w - 64).step_by(5).map(move |x| (x, y)))
                    .map(|(x, y)| (f.at(x as f64, y as f64) as f64 - truth(x as f64, y as f64)).abs())
                    .collect();
                e.sort_by(f64::total_cmp);
                e[e.len() / 2]
            };
            let (finest_only, from_prior) = (refined(false), refined(true));
            let (e0, e1) = (median_error(&finest_only), median_error(&from_prior));
            let scale = (1usize << finest_level) as f64;
            assert!(
                e0 > 0.8 * off && e1 < 0.15 * scale,
                "prior at level {prior_level}, refined at {finest_level}: median error {e0:.3} px at \
                 the finest level alone, {e1:.3} px from the prior's level"
            );
            // A value exactly where the estimate, sampled on the result's grid, has one.
            let d = &from_prior.disparity;
            for y in 0..d.height {
                for x in 0..d.width {
                    let (xf, yf) = ((x as f64 + 0.5) * scale - 0.5, (y as f64 + 0.5) * scale - 0.5);
                    let known = prior.at(xf, yf).is_finite();
                    assert_eq!(
                        d.data[y * d.width + x].is_finite(),
                        known,
                        "({x}, {y}) at level {finest_level}"
                    );
                }
            }
        }
    }

    /// Every plane of the two fields equal bit for bit (NaN where NaN).
    fn assert_same_field(a: &DisparityField, b: &DisparityField) {
        assert_eq!(a.level, b.level);
        for (name, pa, pb) in [
            ("disparity", &a.disparity, &b.disparity),
            ("support", &a.support, &b.support),
            ("matches", &a.matches, &b.matches),
            ("confidence", &a.confidence, &b.confidence),
        ] {
            let differ = pa
                .data
                .iter()
                .zip(&pb.data)
                .filter(|(x, y)| x.to_bits() != y.to_bits())
                .count();
            assert_eq!(differ, 0, "{name}: {differ} values differ");
        }
    }

    #[test]
    fn refinement_makes_a_coarse_estimate_sub_pixel_and_keeps_it_where_flat() {
        let (w, h) = (480, 240);
        let truth = |x: f64, y: f64| 41.0 + 0.04 * x - 0.02 * y;
        // Texture on the left two thirds, a flat band on the right: nothing to match there.
        let flat = |x: f64| x >= 330.0;
        let mut nir = Plane::new(w, h);
        let mut vis = Plane::new(w, h);
        for y in 0..h {
            for x in 0..w {
                let (xf, yf) = (x as f64, y as f64);
                nir.data[y * w + x] = if flat(xf) { 0.4 } else { texture(xf, yf) };
                let mut xn = xf;
                for _ in 0..20 {
                    xn = xf - truth(xn, yf);
                }
                vis.data[y * w + x] = if flat(xn) { 0.2 } else { 0.9 - 1.7 * texture(xn, yf) };
            }
        }
        // A network-like estimate on a 1/4 grid: right on average but off by up to 3 px
        // in a smooth wave (a coarse cell's resolution), dense everywhere.
        let (lw, lh) = (w / 4, h / 4);
        let mut coarse = Plane::new(lw, lh);
        for j in 0..lh {
            for i in 0..lw {
                let (x, y) = (4.0 * i as f64 + 1.5, 4.0 * j as f64 + 1.5);
                coarse.data[j * lw + i] = (truth(x, y) + 3.0 * (x * 0.03).sin() * (y * 0.05).cos()) as f32;
            }
        }
        // Unknown in one corner (no data there, as at a rectified image's border).
        for j in 0..4 {
            for i in 0..4 {
                coarse.data[j * lw + i] = f32::NAN;
            }
        }
        let prior = DisparityField::dense(2, coarse);
        let p = DisparityParams {
            min_disparity: 0.0,
            max_disparity: 100.0,
            finest_level: 0,
            ..Default::default()
        }
        .refinement();
        let f = refine_disparity(&nir, &vis, &prior, &p);
        // Threads share out offsets and rows; the result is the same to the bit.
        let f3 = refine_disparity(
            &nir,
            &vis,
            &prior,
            &DisparityParams {
                threads: 3,
                ..p.clone()
            },
        );
        assert_same_field(&f, &f3);
        let (mut before, mut after) = (Vec::new(), Vec::new());
        for y in (16..h - 16).step_by(5) {
            for x in (16..280).step_by(5) {
                let t = truth(x as f64, y as f64);
                before.push((prior.at(x as f64, y as f64) as f64 - t).abs());
                after.push((f.at(x as f64, y as f64) as f64 - t).abs());
            }
        }
        let median = |v: &mut Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        let (mb, ma) = (median(&mut before), median(&mut after));
        assert!(
            mb > 1.0 && ma < 0.15,
            "median error {mb:.3} px before, {ma:.3} px after"
        );
        // Inside the flat band the estimate is the prior's (nothing to refine with): beside
        // the texture, within the largest fit radius, with its matches on one side only
        // (negative support); far inside, with none (support 0).
        let largest = *p.fit_radii.iter().max().unwrap();
        for y in (16..h - 16).step_by(9) {
            for x in (390..w).step_by(3) {
                let (a, b) = (f.at(x as f64, y as f64), prior.at(x as f64, y as f64));
                assert!((a - b).abs() < 1e-4, "({x}, {y}): {a} vs prior {b}");
                let s = f.support_at(x as f64, y as f64);
                if x + 8 < 330 + largest {
                    assert!(s < 0.0, "({x}, {y}): support {s} beside the texture");
                } else if x > 330 + largest + 8 {
                    assert_eq!(s, 0.0, "({x}, {y})");
                }
            }
        }
        // A value exactly where the prior has one: none in the unknown corner, even with
        // matches beside it.
        for y in 0..h {
            for x in 0..w {
                let (v, q) = (f.disparity.data[y * w + x], prior.at(x as f64, y as f64));
                assert_eq!(v.is_finite(), q.is_finite(), "({x}, {y}): {v} vs prior {q}");
            }
        }
        assert!(f.disparity.data[5 * w + 5].is_nan() && f.disparity.data[30 * w + 30].is_finite());
    }

    #[test]
    fn integral_window_sums() {
        let it = Integral::new(4, 3, |i| i as f64);
        assert_eq!(it.window(1, 1, 1), (0..12).filter(|i| i % 4 < 3).sum::<usize>() as f64);
        assert_eq!(it.window(0, 0, 0), 0.0);
        assert_eq!(it.window(3, 2, 0), 11.0);
    }
}

#[cfg(test)]
mod patch_tests {
    use super::*;

    /// A chart of uniform patches with dark gaps; the two views see different patch
    /// intensities (as VIS and NIR do). Interiors carry no texture at all.
    fn chart(x: f64, y: f64, nir: bool) -> f32 {
        let (pitch, gap) = (110.0, 16.0);
        let (cx, cy) = ((x / pitch).floor(), (y / pitch).floor());
        let (fx, fy) = (x - cx * pitch, y - cy * pitch);
        if fx < gap || fy < gap {
            return 0.05;
        }
        let k = ((cx * 7.0 + cy * 13.0) as i64).rem_euclid(17) as f32;
        if nir {
            0.3 + 0.04 * k
        } else {
            0.9 - 0.045 * ((k * 5.0) % 17.0)
        }
    }

    #[test]
    fn textureless_patch_interiors_follow_the_plane() {
        let (w, h) = (1024, 544);
        let truth = |x: f64, y: f64| 20.0 - 0.035 * x + 0.01 * y;
        let mut nir = Plane::new(w, h);
        let mut vis = Plane::new(w, h);
        for y in 0..h {
            for x in 0..w {
                let (xf, yf) = (x as f64, y as f64);
                // Pixels integrate over their area (8 x 8 samples), as real ones do.
                let (mut a, mut b) = (0.0, 0.0);
                for sy in 0..8 {
                    for sx in 0..8 {
                        let (px, py) = (xf - 0.5 + (sx as f64 + 0.5) / 8.0, yf - 0.5 + (sy as f64 + 0.5) / 8.0);
                        a += chart(px, py, true);
                        let mut xn = px;
                        for _ in 0..30 {
                            xn = px - truth(xn, py);
                        }
                        b += chart(xn, py, false);
                    }
                }
                nir.data[y * w + x] = a / 64.0;
                vis.data[y * w + x] = b / 64.0;
            }
        }
        let p = DisparityParams {
            min_disparity: -60.0,
            max_disparity: 60.0,
            coarsest_level: 4,
            finest_level: 0,
            ..Default::default()
        };
        let f = disparity_coarse_to_fine(&nir, &vis, &p);
        // Scored where the field claims support (the pipeline masks the rest).
        let (mut err, mut total) = (Vec::new(), 0usize);
        for y in (30..h - 30).step_by(5) {
            for x in (60..w - 60).step_by(5) {
                total += 1;
                if f.support_at(x as f64, y as f64) > 0.0 {
                    err.push((f.at(x as f64, y as f64) as f64 - truth(x as f64, y as f64)).abs());
                }
            }
        }
        let covered = err.len() as f64 / total as f64;
        assert!(covered > 0.85, "only {:.0} % supported", 100.0 * covered);
        let mean = err.iter().sum::<f64>() / err.len() as f64;
        err.sort_by(f64::total_cmp);
        let (median, p95) = (err[err.len() / 2], err[err.len() * 95 / 100]);
        eprintln!("chart: mean {mean:.3} median {median:.3} p95 {p95:.3}");
        assert!(
            mean < 0.3 && p95 < 0.8,
            "mean {mean:.3} median {median:.3} p95 {p95:.3}"
        );
    }
}
