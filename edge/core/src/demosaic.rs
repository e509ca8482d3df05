//! Demosaicing of n x m multispectral filter arrays (see `sensor` for the mosaic
//! convention: band `row * m + col` sits at `(y % n, x % m) == (row, col)`).
//!
//! Every method writes a BSQ [`Cube`] with one band per pattern position (pattern order)
//! into a caller-allocated destination. The kernels are f32, allocate nothing per row
//! and run row-major inner loops over contiguous slices (so the compiler vectorises
//! them); they use no threads. Callers split one demosaic across threads by rows:
//! [`split_rows`] cuts the destination into disjoint [`CubeRows`] pieces and
//! [`Demosaicer::run_rows`] fills one (one `Demosaicer` per thread), bit-identical to the
//! whole call; [`Demosaicer::run_joined`] does this through a [`crate::pipeline::Join`].
//! [`Demosaicer`] keeps the scratch planes between calls; [`demosaic`] is the one-shot
//! form.
//!
//! | name | method |
//! |---|---|
//! | `bilinear` | per band, bilinear between its own samples; nearest sample held beyond the outermost ones |
//! | `wb` | weighted bilinear (Brauers & Aach 2006): normalised convolution of each band's samples with the separable kernel `F = tri(d / m)`, support `2m - 1` (two periods); missing (non-finite) samples are left out of numerator and denominator |
//! | `ppid` | pseudo-panchromatic image difference (Mihoubi et al. 2017): PPI by the averaging kernel M, edge-sensitive refinement, then per band `PPI + interp(band - PPI)` |
//! | `ppi-ratio` | edge-aware spectral-ratio method (see [`cube_from_mosaic_ppi_ratio`]) |
//!
//! On a complete regular mosaic `wb`'s kernel is the bilinear one (for the IMEC 4x4
//! Mihoubi et al. write `F = [1 2 3 4 3 2 1] / 4`), so `bilinear` and `wb` agree wherever
//! every sample is finite; `wb` differs where samples are missing (saturation, dead
//! pixels: radiometry marks them NaN), which bilinear propagates and `wb` fills from the
//! remaining neighbours.
//!
//! The paper's CNN is not here: it runs through ONNX Runtime (a session, model weights,
//! a dynamically loaded library), which this pure crate must not hold. The edge's
//! `specfuse-nn` implements it behind [`MosaicDemosaic`]; `"cnn".parse::<DemosaicMethod>()`
//! fails with [`MethodError::Unavailable`], which points there.

use std::ops::Range;

use crate::image::Cube;

/// A classic (pure, CPU) demosaicing method.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DemosaicMethod {
    Bilinear,
    Wb,
    Ppid,
    PpiRatio,
    // Cnn: see the module docs (ONNX Runtime, its own issue; lives in the edge app).
}

impl DemosaicMethod {
    /// All methods, in the order tables list them.
    pub const ALL: [DemosaicMethod; 4] = [
        DemosaicMethod::Bilinear,
        DemosaicMethod::Wb,
        DemosaicMethod::Ppid,
        DemosaicMethod::PpiRatio,
    ];

    /// The method's command-line name.
    pub fn name(self) -> &'static str {
        match self {
            DemosaicMethod::Bilinear => "bilinear",
            DemosaicMethod::Wb => "wb",
            DemosaicMethod::Ppid => "ppid",
            DemosaicMethod::PpiRatio => "ppi-ratio",
        }
    }
}

impl std::fmt::Display for DemosaicMethod {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A demosaicing method outside this crate (the CNN through ONNX Runtime in the edge's
/// `specfuse-nn`), for [`crate::pipeline::Pipeline::with_demosaic`]: same contract as the
/// classic methods (reflectance mosaic in, one band per pattern position out, into the
/// caller's cube); an `Err` names what failed.
pub trait MosaicDemosaic: Send {
    fn name(&self) -> &str;
    fn demosaic(&mut self, src: &[f32], width: usize, height: usize, dst: &mut Cube) -> Result<(), String>;
}

/// A method name that does not parse.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum MethodError {
    #[error("unknown demosaicing method {0:?} (known: bilinear, wb, ppid, ppi-ratio)")]
    Unknown(String),
    #[error("demosaicing method {0:?} is not a classic method: the CNN runs through ONNX Runtime in the edge application (specfuse-nn, `--method cnn`); classic methods: bilinear, wb, ppid, ppi-ratio")]
    Unavailable(String),
}

impl std::str::FromStr for DemosaicMethod {
    type Err = MethodError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let s = s.trim();
        DemosaicMethod::ALL
            .into_iter()
            .find(|m| m.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| {
                if s.eq_ignore_ascii_case("cnn") {
                    MethodError::Unavailable(s.to_string())
                } else {
                    MethodError::Unknown(s.to_string())
                }
            })
    }
}

/// Demosaics `src` (`width x height`, a `pattern_h x pattern_w` mosaic) into `dst`
/// (`pattern_w * pattern_h` bands) with `method`. Allocates scratch for this call; use a
/// [`Demosaicer`] to reuse it across frames.
pub fn demosaic(
    method: DemosaicMethod,
    src: &[f32],
    width: usize,
    height: usize,
    pattern_w: usize,
    pattern_h: usize,
    dst: &mut Cube,
) {
    Demosaicer::default().run(method, src, width, height, pattern_w, pattern_h, dst);
}

/// Scratch planes of the demosaicing kernels, kept between calls.
#[derive(Default, Debug, Clone)]
pub struct Demosaicer {
    h_num: Vec<f32>,
    h_den: Vec<f32>,
    plane_a: Vec<f32>,
    plane_b: Vec<f32>,
    plane_c: Vec<f32>,
}

/// Per-axis interpolation table of one band: for each output coordinate, the two sample
/// coordinates along that axis and the weight of the second.
fn axis_table(len: usize, phase: usize, period: usize) -> Vec<(u32, u32, f32)> {
    // Samples of this band along the axis are at phase + period * i, i in 0..count.
    let count = (len - phase).div_ceil(period);
    (0..len)
        .map(|p| {
            let f = (p as f64 - phase as f64) / period as f64;
            let (i0, i1, w) = if f <= 0.0 {
                (0, 0, 0.0)
            } else if f >= (count - 1) as f64 {
                (count - 1, count - 1, 0.0)
            } else {
                let i0 = f.floor() as usize;
                (i0, i0 + 1, (f - i0 as f64) as f32)
            };
            ((phase + period * i0) as u32, (phase + period * i1) as u32, w)
        })
        .collect()
}

/// The per-axis tables of every pattern column and row.
struct Tables {
    /// Per column phase: absolute x of the two samples and the weight of the second.
    tx: Vec<Vec<(u32, u32, f32)>>,
    /// Per row phase: sample-row ordinals `(y - row) / n` of the two samples and weight.
    ty: Vec<Vec<(usize, usize, f32)>>,
}

impl Tables {
    fn new(width: usize, height: usize, pattern_w: usize, pattern_h: usize) -> Self {
        let tx = (0..pattern_w).map(|c| axis_table(width, c, pattern_w)).collect();
        let ty = (0..pattern_h)
            .map(|r| {
                axis_table(height, r, pattern_h)
                    .into_iter()
                    .map(|(a, b, w)| ((a as usize - r) / pattern_h, (b as usize - r) / pattern_h, w))
                    .collect()
            })
            .collect();
        Tables { tx, ty }
    }
}

fn check(src: &[f32], width: usize, height: usize, pattern_w: usize, pattern_h: usize, dst: &Cube) {
    assert!(pattern_w >= 1 && pattern_h >= 1, "empty mosaic pattern");
    assert!(
        width >= pattern_w && height >= pattern_h,
        "image {width}x{height} smaller than its {pattern_w}x{pattern_h} pattern"
    );
    assert_eq!(src.len(), width * height, "mosaic size");
    assert!(
        dst.width == width && dst.height == height && dst.bands == pattern_w * pattern_h,
        "destination cube {}x{}x{} for a {width}x{height} {pattern_w}x{pattern_h} mosaic",
        dst.width,
        dst.height,
        dst.bands
    );
}

/// Bilinear interpolation of the samples of one band (rows `row + n i`, columns given by
/// `tx`) of `src` into rows `rows` of the output (`out`: `rows.len()` rows), plus `add`
/// (the same rows of a plane) where given. `src` holds image rows `src_y0..`; only the
/// band's sample rows that `rows` reads are touched, so the rows of one image can be
/// computed in pieces with the same result.
fn interp_band(
    src: &[f32],
    src_y0: usize,
    width: usize,
    row: usize,
    pattern_h: usize,
    tx: &[(u32, u32, f32)],
    ty: &[(usize, usize, f32)],
    rows: Range<usize>,
    add: Option<&[f32]>,
    hbuf: &mut Vec<f32>,
    out: &mut [f32],
) {
    // ty is monotonic: the first and last sample-row ordinals this range reads.
    let (i_lo, i_hi) = (ty[rows.start].0, ty[rows.end - 1].1);
    hbuf.resize((i_hi - i_lo + 1) * width, 0.0);
    // Horizontal pass on the band's own sample rows only.
    for (k, o) in hbuf.chunks_exact_mut(width).enumerate() {
        let s = &src[(row + pattern_h * (i_lo + k) - src_y0) * width..][..width];
        for (o, &(x0, x1, wx)) in o.iter_mut().zip(tx) {
            let (a, b) = (s[x0 as usize], s[x1 as usize]);
            *o = a + (b - a) * wx;
        }
    }
    // Vertical pass: contiguous rows.
    for (k, o) in out.chunks_exact_mut(width).enumerate() {
        let (i0, i1, wy) = ty[rows.start + k];
        let a = &hbuf[(i0 - i_lo) * width..][..width];
        let b = &hbuf[(i1 - i_lo) * width..][..width];
        match add {
            None => {
                for ((o, &a), &b) in o.iter_mut().zip(a).zip(b) {
                    *o = a + (b - a) * wy;
                }
            }
            Some(p) => {
                let p = &p[k * width..][..width];
                for (((o, &a), &b), &p) in o.iter_mut().zip(a).zip(b).zip(p) {
                    *o = a + (b - a) * wy + p;
                }
            }
        }
    }
}

/// Normalised-convolution form of [`interp_band`] (on the whole mosaic `src`, into rows
/// `rows`): samples that are not finite carry no weight; where no finite sample is in
/// reach the output is NaN.
fn interp_band_nc(
    src: &[f32],
    width: usize,
    row: usize,
    pattern_h: usize,
    tx: &[(u32, u32, f32)],
    ty: &[(usize, usize, f32)],
    rows: Range<usize>,
    h_num: &mut Vec<f32>,
    h_den: &mut Vec<f32>,
    out: &mut [f32],
) {
    let (i_lo, i_hi) = (ty[rows.start].0, ty[rows.end - 1].1);
    let n = (i_hi - i_lo + 1) * width;
    h_num.resize(n, 0.0);
    h_den.resize(n, 0.0);
    for (k, (n, d)) in h_num
        .chunks_exact_mut(width)
        .zip(h_den.chunks_exact_mut(width))
        .enumerate()
    {
        let s = &src[(row + pattern_h * (i_lo + k)) * width..][..width];
        for ((n, d), &(x0, x1, wx)) in n.iter_mut().zip(d.iter_mut()).zip(tx) {
            let (a, b) = (s[x0 as usize], s[x1 as usize]);
            let (wa, va) = if a.is_finite() { (1.0 - wx, a) } else { (0.0, 0.0) };
            let (wb, vb) = if b.is_finite() { (wx, b) } else { (0.0, 0.0) };
            *n = wa * va + wb * vb;
            *d = wa + wb;
        }
    }
    for (k, o) in out.chunks_exact_mut(width).enumerate() {
        let (i0, i1, wy) = ty[rows.start + k];
        let (i0, i1) = (i0 - i_lo, i1 - i_lo);
        let (n0, n1) = (&h_num[i0 * width..][..width], &h_num[i1 * width..][..width]);
        let (d0, d1) = (&h_den[i0 * width..][..width], &h_den[i1 * width..][..width]);
        let (w0, w1) = (1.0 - wy, wy);
        for ((((o, &n0), &n1), &d0), &d1) in o.iter_mut().zip(n0).zip(n1).zip(d0).zip(d1) {
            let den = w0 * d0 + w1 * d1;
            *o = if den > 0.0 { (w0 * n0 + w1 * n1) / den } else { f32::NAN };
        }
    }
}

/// 1-D weights of the PPI averaging kernel M for a period `p`: a box of `p` taps for odd
/// `p`, `p + 1` taps with half weights at both ends for even `p` (each covers exactly one
/// sample of every band along the axis). Sums to 1.
fn ppi_kernel(p: usize) -> Vec<f32> {
    if p % 2 == 1 {
        vec![1.0 / p as f32; p]
    } else {
        let mut k = vec![1.0 / p as f32; p + 1];
        k[0] *= 0.5;
        k[p] *= 0.5;
        k
    }
}

/// Separable normalised convolution with odd-length kernels `kx`, `ky` (zero outside the
/// image, renormalised by the in-bounds weight) of the whole image `src`, rows `rows`
/// into `dst` (`rows.len()` rows); `tmp` a scratch plane (the horizontal pass of the rows
/// in reach). Each output row depends only on its own index, so pieces agree exactly
/// with the whole.
fn conv_sep(
    src: &[f32],
    width: usize,
    height: usize,
    kx: &[f32],
    ky: &[f32],
    rows: Range<usize>,
    tmp: &mut Vec<f32>,
    dst: &mut [f32],
) {
    let (rx, ry) = (kx.len() / 2, ky.len() / 2);
    let (t0, t1) = (rows.start.saturating_sub(ry), (rows.end + ry).min(height));
    tmp.resize((t1 - t0) * width, 0.0);
    for (s, o) in src[t0 * width..t1 * width]
        .chunks_exact(width)
        .zip(tmp.chunks_exact_mut(width))
    {
        if width > 2 * rx {
            let n = width - 2 * rx;
            let inner = &mut o[rx..rx + n];
            inner.fill(0.0);
            for (t, &k) in kx.iter().enumerate() {
                for (o, &v) in inner.iter_mut().zip(&s[t..t + n]) {
                    *o += k * v;
                }
            }
        }
        for x in (0..rx.min(width)).chain(width.saturating_sub(rx).max(rx.min(width))..width) {
            let (mut acc, mut wsum) = (0.0, 0.0);
            for (t, &k) in kx.iter().enumerate() {
                let xx = x as isize + t as isize - rx as isize;
                if xx >= 0 && (xx as usize) < width {
                    acc += k * s[xx as usize];
                    wsum += k;
                }
            }
            o[x] = acc / wsum;
        }
    }
    for (y, o) in rows.zip(dst.chunks_exact_mut(width)) {
        o.fill(0.0);
        let mut wsum = 0.0;
        for (t, &k) in ky.iter().enumerate() {
            let yy = y as isize + t as isize - ry as isize;
            if yy < 0 || yy as usize >= height {
                continue;
            }
            wsum += k;
            for (o, &v) in o.iter_mut().zip(&tmp[(yy as usize - t0) * width..][..width]) {
                *o += k * v;
            }
        }
        if (wsum - 1.0f32).abs() > 1e-6 {
            let inv = 1.0 / wsum;
            o.iter_mut().for_each(|v| *v *= inv);
        }
    }
}

/// Gradient scale of the edge-sensitive PPI weights: differences of a [0, 1] input are
/// measured on the 8-bit scale of the MSFA literature's test images.
const EDGE_SCALE: f32 = 255.0;

/// Offsets `(dy, dx, weight)` of the same-band differences that weigh neighbour direction
/// `(i, j)` in the edge-sensitive PPI (after Mihoubi et al. 2017, eq. 25: the pixel and its
/// neighbours towards `q`, weights `(2 - u)(2 - |v|)`).
fn edge_taps(i: isize, j: isize) -> Vec<(isize, isize, f32)> {
    let mut taps = Vec::with_capacity(6);
    for u in 0..2isize {
        for v in -1..=1isize {
            let (dy, dx) = if i * j == 0 {
                (i * u + j * v, j * u + i * v)
            } else {
                ((u + v.abs() * (1 - v) / 2) * i, (u + v.abs() * (1 + v) / 2) * j)
            };
            taps.push((dy, dx, ((2 - u) * (2 - v.abs())) as f32 * EDGE_SCALE));
        }
    }
    taps
}

/// The 8 same-band neighbour directions `(i, j)`.
const DIRECTIONS: [(isize, isize); 8] = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)];

/// Edge-sensitive PPI at one pixel (scalar, bounds-checked; the border path and the
/// reference of the row kernel):
/// `PPI(p) = raw(p) + sum_q g_q (M(q) - raw(q)) / sum_q g_q` over the 8 same-band
/// neighbours `q = p + (i n, j m)`, `g_q = 1 / (1 + sum_t w_t |raw(p + t) - raw(p + t + (i n, j m))|)`.
/// Terms that reach outside the image are left out; with none left, `M(p)`. `mbar`
/// holds M from image row `m_y0` on (rows `y - n ..= y + n` are read).
fn refine_pixel(
    src: &[f32],
    mbar: &[f32],
    m_y0: usize,
    width: usize,
    height: usize,
    pattern_w: usize,
    pattern_h: usize,
    taps: &[Vec<(isize, isize, f32)>],
    x: usize,
    y: usize,
) -> f32 {
    let at = |yy: isize, xx: isize| -> Option<usize> {
        (yy >= 0 && xx >= 0 && (yy as usize) < height && (xx as usize) < width)
            .then(|| yy as usize * width + xx as usize)
    };
    let moff = m_y0 * width;
    let (xi, yi) = (x as isize, y as isize);
    let (mut num, mut den) = (0.0f32, 0.0f32);
    'dir: for (d, &(i, j)) in DIRECTIONS.iter().enumerate() {
        let (dy, dx) = (i * pattern_h as isize, j * pattern_w as isize);
        let Some(q) = at(yi + dy, xi + dx) else { continue };
        let mut g = 1.0f32;
        for &(ty, tx, w) in &taps[d] {
            let (Some(a), Some(b)) = (at(yi + ty, xi + tx), at(yi + ty + dy, xi + tx + dx)) else {
                continue 'dir;
            };
            g += w * (src[a] - src[b]).abs();
        }
        let gamma = 1.0 / g;
        num += gamma * (mbar[q - moff] - src[q]);
        den += gamma;
    }
    let p = y * width + x;
    if den > 0.0 {
        src[p] + num / den
    } else {
        mbar[p - moff]
    }
}

/// Edge-sensitive PPI of rows `rows` of the image into `dst` (`rows.len()` rows; `mbar`
/// the averaged PPI from image row `m_y0` on, covering `rows` widened by `n` each side
/// within the image). Row-local: pieces agree exactly with the whole.
fn refine_ppi(
    src: &[f32],
    mbar: &[f32],
    m_y0: usize,
    width: usize,
    height: usize,
    pattern_w: usize,
    pattern_h: usize,
    rows: Range<usize>,
    row_num: &mut Vec<f32>,
    row_den: &mut Vec<f32>,
    dst: &mut [f32],
) {
    let taps: Vec<Vec<(isize, isize, f32)>> = DIRECTIONS.iter().map(|&(i, j)| edge_taps(i, j)).collect();
    let (mx, my) = (pattern_w + 2, pattern_h + 2);
    let interior = width > 2 * mx && height > 2 * my;
    let (x_lo, x_hi) = if interior { (mx, width - mx) } else { (0, 0) };
    let len = x_hi - x_lo;
    let moff = m_y0 * width;
    row_num.resize(2 * len, 0.0);
    row_den.resize(len, 0.0);
    let pixel = |x: usize, y: usize| refine_pixel(src, mbar, m_y0, width, height, pattern_w, pattern_h, &taps, x, y);
    for (y, o_row) in rows.zip(dst.chunks_exact_mut(width)) {
        if !interior || y < my || y >= height - my {
            for (x, o) in o_row.iter_mut().enumerate() {
                *o = pixel(x, y);
            }
            continue;
        }
        for x in (0..x_lo).chain(x_hi..width) {
            o_row[x] = pixel(x, y);
        }
        let (num, g) = row_num.split_at_mut(len);
        let den = &mut row_den[..];
        num.fill(0.0);
        den.fill(0.0);
        let start = |dy: isize, dx: isize| ((y as isize + dy) as usize) * width + (x_lo as isize + dx) as usize;
        for (d, &(i, j)) in DIRECTIONS.iter().enumerate() {
            let (dy, dx) = (i * pattern_h as isize, j * pattern_w as isize);
            g.fill(1.0);
            for &(ty, tx, w) in &taps[d] {
                let a = &src[start(ty, tx)..][..len];
                let b = &src[start(ty + dy, tx + dx)..][..len];
                for ((g, &a), &b) in g.iter_mut().zip(a).zip(b) {
                    *g += w * (a - b).abs();
                }
            }
            let mq = &mbar[start(dy, dx) - moff..][..len];
            let rq = &src[start(dy, dx)..][..len];
            for ((((n, dn), &g), &m), &r) in num.iter_mut().zip(den.iter_mut()).zip(g.iter()).zip(mq).zip(rq) {
                let gamma = 1.0 / g;
                *n += gamma * (m - r);
                *dn += gamma;
            }
        }
        let s = &src[y * width + x_lo..][..len];
        let o = &mut o_row[x_lo..][..len];
        for (((o, &s), &n), &d) in o.iter_mut().zip(s).zip(num.iter()).zip(den.iter()) {
            *o = s + n / d;
        }
    }
}

/// Rows `rows` of every band of a BSQ [`Cube`], borrowed mutably: `bands[b]` holds band
/// b's rows `rows` (`rows.len() * width` samples). The pieces [`split_rows`] cuts from one
/// cube are disjoint, so threads can fill them side by side with
/// [`Demosaicer::run_rows`].
#[derive(Debug)]
pub struct CubeRows<'a> {
    /// Width of the cube.
    pub width: usize,
    /// Height of the whole cube (not of this piece).
    pub height: usize,
    /// The image rows this piece holds.
    pub rows: Range<usize>,
    /// One slice per band, in band order.
    pub bands: Vec<&'a mut [f32]>,
}

/// Cuts `cube` into row pieces at the row indices `cuts` (increasing, each within
/// `0..=height`): `cuts.len() + 1` pieces, `[0, cuts[0])`, `[cuts[0], cuts[1])`, ...
pub fn split_rows_at<'a>(cube: &'a mut Cube, cuts: &[usize]) -> Vec<CubeRows<'a>> {
    let (w, h) = (cube.width, cube.height);
    let mut bounds = Vec::with_capacity(cuts.len() + 2);
    bounds.push(0);
    bounds.extend_from_slice(cuts);
    bounds.push(h);
    assert!(
        bounds.windows(2).all(|p| p[0] <= p[1]),
        "row cuts {cuts:?} not increasing within 0..={h}"
    );
    let mut pieces: Vec<CubeRows<'a>> = bounds
        .windows(2)
        .map(|p| CubeRows {
            width: w,
            height: h,
            rows: p[0]..p[1],
            bands: Vec::with_capacity(cube.bands),
        })
        .collect();
    if w * h == 0 {
        return pieces;
    }
    for mut band in cube.data.chunks_exact_mut(w * h) {
        for piece in pieces.iter_mut() {
            let (head, tail) = std::mem::take(&mut band).split_at_mut(piece.rows.len() * w);
            piece.bands.push(head);
            band = tail;
        }
    }
    pieces
}

/// Cuts `cube` into `parts` row pieces of (nearly) equal height.
pub fn split_rows(cube: &mut Cube, parts: usize) -> Vec<CubeRows<'_>> {
    let (h, parts) = (cube.height, parts.max(1));
    let cuts: Vec<usize> = (1..parts).map(|k| k * h / parts).collect();
    split_rows_at(cube, &cuts)
}

fn check_rows(src: &[f32], width: usize, height: usize, pattern_w: usize, pattern_h: usize, dst: &CubeRows<'_>) {
    assert!(pattern_w >= 1 && pattern_h >= 1, "empty mosaic pattern");
    assert!(
        width >= pattern_w && height >= pattern_h,
        "image {width}x{height} smaller than its {pattern_w}x{pattern_h} pattern"
    );
    assert_eq!(src.len(), width * height, "mosaic size");
    assert!(
        dst.width == width && dst.height == height && dst.bands.len() == pattern_w * pattern_h,
        "destination rows of a {}x{}x{} cube for a {width}x{height} {pattern_w}x{pattern_h} mosaic",
        dst.width,
        dst.height,
        dst.bands.len()
    );
    assert!(
        dst.rows.start <= dst.rows.end && dst.rows.end <= height,
        "rows {:?}",
        dst.rows
    );
    let n = dst.rows.len() * width;
    assert!(dst.bands.iter().all(|b| b.len() == n), "band slices of {n} samples");
}

/// The whole cube as one row piece.
fn whole(dst: &mut Cube) -> CubeRows<'_> {
    split_rows_at(dst, &[]).pop().expect("one piece")
}

impl DemosaicMethod {
    /// Whether [`Demosaicer::run_rows`] computes row pieces of this method (bit-identical
    /// to the whole-image call). `ppi-ratio`'s box filters run as running sums down whole
    /// columns, so it only runs on the whole image (rows `0..height`).
    pub fn splits_rows(self) -> bool {
        !matches!(self, DemosaicMethod::PpiRatio)
    }
}

impl Demosaicer {
    /// Demosaics with `method` (see [`demosaic`]).
    pub fn run(
        &mut self,
        method: DemosaicMethod,
        src: &[f32],
        width: usize,
        height: usize,
        pattern_w: usize,
        pattern_h: usize,
        dst: &mut Cube,
    ) {
        match method {
            DemosaicMethod::PpiRatio => self.ppi_ratio(src, width, height, pattern_w, pattern_h, dst),
            _ => {
                check(src, width, height, pattern_w, pattern_h, dst);
                self.run_rows(method, src, width, height, pattern_w, pattern_h, &mut whole(dst));
            }
        }
    }

    /// Demosaics rows `dst.rows` of the whole mosaic `src` into the row piece `dst` (from
    /// [`split_rows`]): exactly the values [`Demosaicer::run`] gives those rows, whatever the
    /// cut. Each piece reads the mosaic rows in its reach (for `ppid` the PPI's halo,
    /// `2 n + n/2` rows each side, is recomputed per piece). Give each thread its own
    /// `Demosaicer`. Panics for methods that do not split ([`DemosaicMethod::splits_rows`])
    /// unless `dst` is the whole image.
    pub fn run_rows(
        &mut self,
        method: DemosaicMethod,
        src: &[f32],
        width: usize,
        height: usize,
        pattern_w: usize,
        pattern_h: usize,
        dst: &mut CubeRows<'_>,
    ) {
        check_rows(src, width, height, pattern_w, pattern_h, dst);
        if dst.rows.is_empty() {
            return;
        }
        let t = Tables::new(width, height, pattern_w, pattern_h);
        match method {
            DemosaicMethod::Bilinear => self.bilinear_rows(src, width, pattern_w, pattern_h, &t, dst),
            DemosaicMethod::Wb => {
                // The same decision for every piece: the whole mosaic's (a non-vectorising
                // early exit would save little; this folds at memory speed).
                if src.iter().fold(true, |ok, v| ok & v.is_finite()) {
                    // No sample is missing: the normalised convolution's denominator is 1
                    // everywhere and WB is the bilinear kernel (same values up to rounding).
                    return self.bilinear_rows(src, width, pattern_w, pattern_h, &t, dst);
                }
                for row in 0..pattern_h {
                    for col in 0..pattern_w {
                        interp_band_nc(
                            src,
                            width,
                            row,
                            pattern_h,
                            &t.tx[col],
                            &t.ty[row],
                            dst.rows.clone(),
                            &mut self.h_num,
                            &mut self.h_den,
                            dst.bands[row * pattern_w + col],
                        );
                    }
                }
            }
            DemosaicMethod::Ppid => self.ppid_rows(src, width, height, pattern_w, pattern_h, true, &t, dst),
            DemosaicMethod::PpiRatio => {
                assert!(
                    dst.rows == (0..height),
                    "ppi-ratio does not split into row pieces (rows {:?} of {height})",
                    dst.rows
                );
                let mut cube = Cube::new(width, height, pattern_w * pattern_h);
                self.ppi_ratio(src, width, height, pattern_w, pattern_h, &mut cube);
                for (o, b) in dst.bands.iter_mut().zip(cube.data.chunks_exact(width * height)) {
                    o.copy_from_slice(b);
                }
            }
        }
    }

    /// [`Demosaicer::run`] on two threads through `join` (e.g. the edge's
    /// `par::threads`; [`crate::pipeline`]'s `Join`): the top half of the rows here, the
    /// bottom half with `second`'s scratch. Bit-identical to `run`. Methods that do not
    /// split run whole on this thread.
    pub fn run_joined(
        &mut self,
        second: &mut Demosaicer,
        join: crate::pipeline::Join,
        method: DemosaicMethod,
        src: &[f32],
        width: usize,
        height: usize,
        pattern_w: usize,
        pattern_h: usize,
        dst: &mut Cube,
    ) {
        if !method.splits_rows() {
            return self.run(method, src, width, height, pattern_w, pattern_h, dst);
        }
        check(src, width, height, pattern_w, pattern_h, dst);
        let mut pieces = split_rows(dst, 2);
        let (top, bottom) = pieces.split_at_mut(1);
        let (top, bottom) = (&mut top[0], &mut bottom[0]);
        join(
            &mut || self.run_rows(method, src, width, height, pattern_w, pattern_h, top),
            &mut || second.run_rows(method, src, width, height, pattern_w, pattern_h, bottom),
        );
    }

    fn bilinear_rows(
        &mut self,
        src: &[f32],
        width: usize,
        pattern_w: usize,
        pattern_h: usize,
        t: &Tables,
        dst: &mut CubeRows<'_>,
    ) {
        for row in 0..pattern_h {
            for col in 0..pattern_w {
                interp_band(
                    src,
                    0,
                    width,
                    row,
                    pattern_h,
                    &t.tx[col],
                    &t.ty[row],
                    dst.rows.clone(),
                    None,
                    &mut self.h_num,
                    dst.bands[row * pattern_w + col],
                );
            }
        }
    }

    /// Bilinear: see [`cube_from_mosaic_bilinear`].
    pub fn bilinear(
        &mut self,
        src: &[f32],
        width: usize,
        height: usize,
        pattern_w: usize,
        pattern_h: usize,
        dst: &mut Cube,
    ) {
        self.run(DemosaicMethod::Bilinear, src, width, height, pattern_w, pattern_h, dst);
    }

    /// Weighted bilinear (normalised convolution, missing samples left out).
    pub fn wb(&mut self, src: &[f32], width: usize, height: usize, pattern_w: usize, pattern_h: usize, dst: &mut Cube) {
        self.run(DemosaicMethod::Wb, src, width, height, pattern_w, pattern_h, dst);
    }

    /// The pseudo-panchromatic image of a mosaic into `ppi` (`width * height`): the mosaic
    /// averaged with the kernel M (one sample of every band in its support), and with
    /// `refine` the edge-sensitive estimate that takes the high frequencies from the raw
    /// samples (Mihoubi et al. 2017, eq. 23-28).
    pub fn ppi(
        &mut self,
        src: &[f32],
        width: usize,
        height: usize,
        pattern_w: usize,
        pattern_h: usize,
        refine: bool,
        ppi: &mut [f32],
    ) {
        assert_eq!(src.len(), width * height);
        assert_eq!(ppi.len(), width * height);
        self.ppi_rows(src, width, height, pattern_w, pattern_h, refine, 0..height, ppi);
    }

    /// Rows `rows` of [`Demosaicer::ppi`] into `ppi` (`rows.len()` rows).
    fn ppi_rows(
        &mut self,
        src: &[f32],
        width: usize,
        height: usize,
        pattern_w: usize,
        pattern_h: usize,
        refine: bool,
        rows: Range<usize>,
        ppi: &mut [f32],
    ) {
        let (kx, ky) = (ppi_kernel(pattern_w), ppi_kernel(pattern_h));
        if !refine {
            conv_sep(src, width, height, &kx, &ky, rows, &mut self.plane_c, ppi);
            return;
        }
        // The refinement reads M one pattern period above and below.
        let m_rows = rows.start.saturating_sub(pattern_h)..(rows.end + pattern_h).min(height);
        let mut mbar = std::mem::take(&mut self.plane_b);
        mbar.resize(m_rows.len() * width, 0.0);
        let m_y0 = m_rows.start;
        conv_sep(src, width, height, &kx, &ky, m_rows, &mut self.plane_c, &mut mbar);
        refine_ppi(
            src,
            &mbar,
            m_y0,
            width,
            height,
            pattern_w,
            pattern_h,
            rows,
            &mut self.h_num,
            &mut self.h_den,
            ppi,
        );
        self.plane_b = mbar;
    }

    /// PPID: `band_k = PPI + interp_k(raw - PPI)`, the difference interpolated bilinearly
    /// (WB's kernel) from band k's samples. Keeps every raw sample.
    pub fn ppid(
        &mut self,
        src: &[f32],
        width: usize,
        height: usize,
        pattern_w: usize,
        pattern_h: usize,
        refine: bool,
        dst: &mut Cube,
    ) {
        check(src, width, height, pattern_w, pattern_h, dst);
        let t = Tables::new(width, height, pattern_w, pattern_h);
        self.ppid_rows(src, width, height, pattern_w, pattern_h, refine, &t, &mut whole(dst));
    }

    fn ppid_rows(
        &mut self,
        src: &[f32],
        width: usize,
        height: usize,
        pattern_w: usize,
        pattern_h: usize,
        refine: bool,
        t: &Tables,
        dst: &mut CubeRows<'_>,
    ) {
        let rows = dst.rows.clone();
        // The PPI (and difference) rows the interpolation of `rows` reads: every band's
        // sample rows bracketing them (they include `rows`).
        let d0 = (0..pattern_h)
            .map(|r| r + pattern_h * t.ty[r][rows.start].0)
            .min()
            .unwrap();
        let d1 = 1
            + (0..pattern_h)
                .map(|r| r + pattern_h * t.ty[r][rows.end - 1].1)
                .max()
                .unwrap();
        let (d0, d1) = (d0.min(rows.start), d1.max(rows.end));
        let n = (d1 - d0) * width;
        let mut ppi = std::mem::take(&mut self.plane_a);
        ppi.resize(n, 0.0);
        self.ppi_rows(src, width, height, pattern_w, pattern_h, refine, d0..d1, &mut ppi);
        let mut diff = std::mem::take(&mut self.plane_b);
        diff.resize(n, 0.0);
        for ((d, &s), &p) in diff.iter_mut().zip(&src[d0 * width..d1 * width]).zip(&ppi) {
            *d = s - p;
        }
        let add = &ppi[(rows.start - d0) * width..(rows.end - d0) * width];
        for row in 0..pattern_h {
            for col in 0..pattern_w {
                interp_band(
                    &diff,
                    d0,
                    width,
                    row,
                    pattern_h,
                    &t.tx[col],
                    &t.ty[row],
                    rows.clone(),
                    Some(add),
                    &mut self.h_num,
                    dst.bands[row * pattern_w + col],
                );
            }
        }
        self.plane_a = ppi;
        self.plane_b = diff;
    }

    /// Weighted bilinear plus the PPI's gated detail, the fixed part of the committed
    /// demosaicing CNNs (their parts contract, models/demosaic_vis16/card.md):
    /// `band_k = WB_k(raw) + g_k * (ppi - WB_k(ppi)) + add_k`, where `g_k` is constant over
    /// each pattern cell (`gate`: one `(width / pattern_w) x (height / pattern_h)` plane per
    /// band) and `add` is band-planar like `dst`. With `g = 0` this is `wb` (every sample
    /// finite), with `g = 1` PPID on this PPI. The image must be whole pattern periods and
    /// every sample finite. Runs in blocks of rows so that a block's planes stay in cache
    /// across the bands: one pass over the frame.
    #[allow(clippy::too_many_arguments)]
    pub fn gated_detail(
        &mut self,
        src: &[f32],
        ppi: &[f32],
        width: usize,
        height: usize,
        pattern_w: usize,
        pattern_h: usize,
        gate: &[f32],
        add: &[f32],
        dst: &mut Cube,
    ) {
        check(src, width, height, pattern_w, pattern_h, dst);
        assert!(
            width % pattern_w == 0 && height % pattern_h == 0,
            "gated detail needs whole pattern periods, got {width}x{height} for {pattern_w}x{pattern_h}"
        );
        let (cw, ch) = (width / pattern_w, height / pattern_h);
        let bands = pattern_w * pattern_h;
        let plane = width * height;
        assert_eq!(ppi.len(), plane, "ppi size");
        assert_eq!(gate.len(), bands * cw * ch, "gate size");
        assert_eq!(add.len(), bands * plane, "residual size");
        let t = Tables::new(width, height, pattern_w, pattern_h);
        let mut wb_ppi = std::mem::take(&mut self.plane_a);
        let mut gate_row = std::mem::take(&mut self.plane_b);
        gate_row.resize(width, 0.0);
        // 8 pattern rows per block: about 8 * pattern_h * width * 4 bytes per plane.
        let block = 8 * pattern_h;
        for r0 in (0..height).step_by(block) {
            let r1 = (r0 + block).min(height);
            let rows = r0..r1;
            let span = rows.start * width..rows.end * width;
            wb_ppi.resize(span.len(), 0.0);
            for row in 0..pattern_h {
                for col in 0..pattern_w {
                    let k = row * pattern_w + col;
                    let out = &mut dst.band_mut(k)[span.clone()];
                    let add_k = &add[k * plane..(k + 1) * plane][span.clone()];
                    let (tx, ty, h_num) = (&t.tx[col], &t.ty[row], &mut self.h_num);
                    let mut wb = |img: &[f32], add: Option<&[f32]>, out: &mut [f32]| {
                        interp_band(img, 0, width, row, pattern_h, tx, ty, rows.clone(), add, h_num, out)
                    };
                    wb(src, Some(add_k), out);
                    wb(ppi, None, &mut wb_ppi);
                    let gate_k = &gate[k * cw * ch..(k + 1) * cw * ch];
                    for (dy, ((o, w), p)) in out
                        .chunks_exact_mut(width)
                        .zip(wb_ppi.chunks_exact(width))
                        .zip(ppi[span.clone()].chunks_exact(width))
                        .enumerate()
                    {
                        let y = r0 + dy;
                        if dy == 0 || y % pattern_h == 0 {
                            let g = &gate_k[(y / pattern_h) * cw..][..cw];
                            for (cell, &gv) in gate_row.chunks_exact_mut(pattern_w).zip(g) {
                                cell.fill(gv);
                            }
                        }
                        for (((o, &w), &p), &g) in o.iter_mut().zip(w).zip(p).zip(&gate_row) {
                            *o += g * (p - w);
                        }
                    }
                }
            }
        }
        self.plane_a = wb_ppi;
        self.plane_b = gate_row;
    }

    /// Spectral-ratio method: see [`cube_from_mosaic_ppi_ratio`].
    pub fn ppi_ratio(
        &mut self,
        src: &[f32],
        width: usize,
        height: usize,
        pattern_w: usize,
        pattern_h: usize,
        dst: &mut Cube,
    ) {
        self.bilinear(src, width, height, pattern_w, pattern_h, dst);
        let n = width * height;
        let bands = dst.bands;
        let mut ppi = std::mem::take(&mut self.plane_a);
        let mut s_ppi = std::mem::take(&mut self.plane_b);
        let mut smooth = std::mem::take(&mut self.plane_c);
        ppi.clear();
        ppi.resize(n, 0.0);
        s_ppi.resize(n, 0.0);
        smooth.resize(n, 0.0);
        let inv = 1.0 / bands as f32;
        for b in 0..bands {
            for (p, &v) in ppi.iter_mut().zip(dst.band(b)) {
                *p += v * inv;
            }
        }
        let (rx, ry) = (pattern_w * 3, pattern_h * 3);
        box_filter(&ppi, width, height, rx, ry, &mut self.h_num, &mut s_ppi);
        // rho_k for every band, stored in dst.
        for b in 0..bands {
            box_filter(dst.band(b), width, height, rx, ry, &mut self.h_num, &mut smooth);
            for ((o, &s), &sp) in dst.band_mut(b).iter_mut().zip(&smooth).zip(&s_ppi) {
                *o = (s + RATIO_EPS) / (sp + RATIO_EPS);
            }
        }
        // Full-resolution PPI from each raw pixel and its own band's ratio.
        for y in 0..height {
            let r = (y % pattern_h) * pattern_w;
            for x in 0..width {
                let i = y * width + x;
                let rho = dst.data[(r + x % pattern_w) * n + i];
                ppi[i] = (src[i] + RATIO_EPS) / rho - RATIO_EPS;
            }
        }
        for b in 0..bands {
            for (o, &p) in dst.band_mut(b).iter_mut().zip(&ppi) {
                *o = (p + RATIO_EPS) * *o - RATIO_EPS;
            }
        }
        self.plane_a = ppi;
        self.plane_b = s_ppi;
        self.plane_c = smooth;
    }
}

/// Bilinear demosaicing of a `pattern_h x pattern_w` mosaic into a BSQ cube with one band
/// per pattern position (in pattern order). Each band is interpolated from its own
/// samples only, at their true positions; beyond the outermost samples the nearest is held.
/// Non-finite inputs propagate to the outputs they touch.
pub fn cube_from_mosaic_bilinear(
    src: &[f32],
    width: usize,
    height: usize,
    pattern_w: usize,
    pattern_h: usize,
    dst: &mut Cube,
) {
    Demosaicer::default().bilinear(src, width, height, pattern_w, pattern_h, dst);
}

/// Weighted bilinear (Brauers & Aach 2006) as a normalised convolution: see the module docs.
pub fn cube_from_mosaic_wb(
    src: &[f32],
    width: usize,
    height: usize,
    pattern_w: usize,
    pattern_h: usize,
    dst: &mut Cube,
) {
    Demosaicer::default().wb(src, width, height, pattern_w, pattern_h, dst);
}

/// PPID (Mihoubi et al. 2017) with the edge-sensitive PPI: see [`Demosaicer::ppid`].
pub fn cube_from_mosaic_ppid(
    src: &[f32],
    width: usize,
    height: usize,
    pattern_w: usize,
    pattern_h: usize,
    dst: &mut Cube,
) {
    Demosaicer::default().ppid(src, width, height, pattern_w, pattern_h, true, dst);
}

/// Normalised box filter of size `(2 rx + 1) x (2 ry + 1)` (clipped at the borders),
/// separable, as running sums: vertical over whole rows (vectorised), then horizontal
/// with four rows interleaved so their add chains overlap. `tmp` a scratch plane.
fn box_filter(src: &[f32], width: usize, height: usize, rx: usize, ry: usize, tmp: &mut Vec<f32>, dst: &mut [f32]) {
    tmp.resize(width * height, 0.0);
    // Vertical: tmp = mean over rows [y - ry, y + ry] (acc: the running row sum).
    let mut acc = vec![0f32; width];
    for yy in 0..(ry + 1).min(height) {
        for (a, &v) in acc.iter_mut().zip(&src[yy * width..][..width]) {
            *a += v;
        }
    }
    for (y, o) in tmp.chunks_exact_mut(width).enumerate() {
        let count = ((y + ry + 1).min(height) - y.saturating_sub(ry)) as f32;
        let inv = 1.0 / count;
        for (o, &a) in o.iter_mut().zip(acc.iter()) {
            *o = a * inv;
        }
        if y + ry + 1 < height {
            for (a, &v) in acc.iter_mut().zip(&src[(y + ry + 1) * width..][..width]) {
                *a += v;
            }
        }
        if y >= ry {
            for (a, &v) in acc.iter_mut().zip(&src[(y - ry) * width..][..width]) {
                *a -= v;
            }
        }
    }
    // Horizontal running sums, 4 rows at a time.
    let inv: Vec<f32> = (0..width)
        .map(|x| 1.0 / ((x + rx + 1).min(width) - x.saturating_sub(rx)) as f32)
        .collect();
    let mut y = 0;
    while y < height {
        let k = (height - y).min(4);
        let mut acc = [0f32; 4];
        for (j, a) in acc.iter_mut().enumerate().take(k) {
            let row = &tmp[(y + j) * width..][..width];
            *a = row[..(rx + 1).min(width)].iter().sum();
        }
        for x in 0..width {
            for j in 0..k {
                let row = &tmp[(y + j) * width..][..width];
                dst[(y + j) * width + x] = acc[j] * inv[x];
                let mut a = acc[j];
                if x + rx + 1 < width {
                    a += row[x + rx + 1];
                }
                if x >= rx {
                    a -= row[x - rx];
                }
                acc[j] = a;
            }
        }
        y += k;
    }
}

/// Regularisation of the spectral ratios (reflectance units).
const RATIO_EPS: f32 = 0.01;

/// Pseudo-panchromatic spectral-ratio demosaicing.
///
/// Bilinear interpolation smears every band's edges over twice the pattern period. Yet
/// most edges in real scenes change brightness in all bands together, and the raw mosaic
/// itself records such an edge at full resolution. This method:
/// 1. demosaics bilinearly (`dst` as scratch) and takes the mean of the bands as a
///    low-pass pseudo-panchromatic image (PPI);
/// 2. smooths every band and the PPI with the same box of one pattern period, so their
///    ratio `rho_k = S(band_k) / S(PPI)` (each pixel's spectral shape) no longer depends
///    on where each band's samples sit;
/// 3. estimates a full-resolution PPI from each raw pixel, `PPI(j) = raw(j) / rho_b(j)`
///    for the pixel's own band `b`;
/// 4. returns `band_k(j) = PPI(j) * rho_k(j)`, which reproduces every raw sample exactly.
///
/// Where spectral shape is locally constant (shading, brightness edges) edges come out
/// at full resolution; across colour edges it degrades towards bilinear. Expects finite
/// input: a non-finite sample spoils the running sums of its row and column.
pub fn cube_from_mosaic_ppi_ratio(
    src: &[f32],
    width: usize,
    height: usize,
    pattern_w: usize,
    pattern_h: usize,
    dst: &mut Cube,
) {
    Demosaicer::default().ppi_ratio(src, width, height, pattern_w, pattern_h, dst);
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Plain scalar reference: find the band's samples around (x, y) by search.
    fn reference(src: &[f32], w: usize, h: usize, pw: usize, ph: usize, band: usize, x: usize, y: usize) -> f32 {
        let (row, col) = (band / pw, band % pw);
        let ys: Vec<usize> = (row..h).step_by(ph).collect();
        let xs: Vec<usize> = (col..w).step_by(pw).collect();
        let lerp_axis = |pos: usize, s: &[usize]| -> (usize, usize, f32) {
            if pos <= s[0] {
                return (s[0], s[0], 0.0);
            }
            if pos >= *s.last().unwrap() {
                let l = *s.last().unwrap();
                return (l, l, 0.0);
            }
            let i = s.iter().rposition(|&v| v <= pos).unwrap();
            (s[i], s[i + 1], (pos - s[i]) as f32 / (s[i + 1] - s[i]) as f32)
        };
        let (y0, y1, wy) = lerp_axis(y, &ys);
        let (x0, x1, wx) = lerp_axis(x, &xs);
        let v = |x: usize, y: usize| src[y * w + x];
        let a = v(x0, y0) * (1.0 - wx) + v(x1, y0) * wx;
        let b = v(x0, y1) * (1.0 - wx) + v(x1, y1) * wx;
        a * (1.0 - wy) + b * wy
    }

    /// Scalar reference of WB: direct 2-D normalised convolution with
    /// `(1 - |dx| / m)(1 - |dy| / n)` over the band's finite samples.
    fn wb_reference(src: &[f32], w: usize, h: usize, pw: usize, ph: usize, band: usize, x: usize, y: usize) -> f32 {
        let (row, col) = (band / pw, band % pw);
        let (mut num, mut den) = (0.0f64, 0.0f64);
        for qy in (row..h).step_by(ph) {
            for qx in (col..w).step_by(pw) {
                let (dx, dy) = ((qx as f64 - x as f64).abs(), (qy as f64 - y as f64).abs());
                let k = (1.0 - dx / pw as f64).max(0.0) * (1.0 - dy / ph as f64).max(0.0);
                let v = src[qy * w + qx];
                if k > 0.0 && v.is_finite() {
                    num += k * v as f64;
                    den += k;
                }
            }
        }
        if den > 0.0 {
            (num / den) as f32
        } else {
            f32::NAN
        }
    }

    fn noise(w: usize, h: usize) -> Vec<f32> {
        (0..w * h).map(|i| ((i * 7919) % 113) as f32 / 113.0).collect()
    }

    const SHAPES: [(usize, usize, usize, usize); 5] = [
        (4, 4, 37, 23),
        (5, 5, 41, 27),
        (3, 2, 10, 9),
        (2, 3, 31, 29),
        (4, 4, 8, 4),
    ];

    /// The CNNs' fixed part against the scalar WB reference, term by term: rows in blocks,
    /// the gate per pattern cell, the residual added; and its two ends are WB and PPID.
    #[test]
    fn gated_detail_is_wb_plus_the_gated_ppi_detail() {
        // 5x5 over more than one row block (8 periods), 4x4 in a single block.
        for (pw, ph, w, h) in [(5, 5, 45, 55), (4, 4, 32, 24), (3, 2, 12, 10)] {
            let nb = pw * ph;
            let src = noise(w, h);
            let ppi: Vec<f32> = (0..w * h).map(|i| 0.3 + ((i * 104_729) % 97) as f32 / 150.0).collect();
            let (cw, ch) = (w / pw, h / ph);
            let gate: Vec<f32> = (0..nb * cw * ch).map(|i| ((i * 31) % 17) as f32 / 8.0 - 0.5).collect();
            let add: Vec<f32> = (0..nb * w * h).map(|i| ((i * 13) % 29) as f32 / 290.0).collect();
            let mut dst = Cube::new(w, h, nb);
            Demosaicer::default().gated_detail(&src, &ppi, w, h, pw, ph, &gate, &add, &mut dst);
            for k in 0..nb {
                for y in 0..h {
                    for x in 0..w {
                        let g = gate[k * cw * ch + (y / ph) * cw + x / pw];
                        let want = wb_reference(&src, w, h, pw, ph, k, x, y)
                            + g * (ppi[y * w + x] - wb_reference(&ppi, w, h, pw, ph, k, x, y))
                            + add[k * w * h + y * w + x];
                        let got = dst.band(k)[y * w + x];
                        assert!(
                            (got - want).abs() < 1e-5,
                            "{pw}x{ph} band {k} ({x}, {y}): {got} vs {want}"
                        );
                    }
                }
            }
            // g = 0 and no residual: WB; g = 1: PPID on the same (edge-sensitive) PPI.
            let mut d = Demosaicer::default();
            let mut want = Cube::new(w, h, nb);
            let zeros = vec![0.0; nb * w * h];
            d.gated_detail(&src, &ppi, w, h, pw, ph, &vec![0.0; nb * cw * ch], &zeros, &mut dst);
            d.wb(&src, w, h, pw, ph, &mut want);
            assert!(dst.data.iter().zip(&want.data).all(|(a, b)| (a - b).abs() < 1e-6));
            let mut edge_ppi = vec![0.0; w * h];
            d.ppi(&src, w, h, pw, ph, true, &mut edge_ppi);
            d.gated_detail(
                &src,
                &edge_ppi,
                w,
                h,
                pw,
                ph,
                &vec![1.0; nb * cw * ch],
                &zeros,
                &mut dst,
            );
            d.ppid(&src, w, h, pw, ph, true, &mut want);
            let gap = dst
                .data
                .iter()
                .zip(&want.data)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            assert!(gap < 1e-5, "{pw}x{ph}: gate 1 vs ppid {gap}");
        }
    }

    #[test]
    fn method_names_roundtrip_and_cnn_is_a_clear_error() {
        for m in DemosaicMethod::ALL {
            assert_eq!(m.to_string().parse::<DemosaicMethod>(), Ok(m));
        }
        assert_eq!("PPI-Ratio".parse::<DemosaicMethod>(), Ok(DemosaicMethod::PpiRatio));
        assert!(matches!(
            "cnn".parse::<DemosaicMethod>(),
            Err(MethodError::Unavailable(_))
        ));
        let e = "bicubic".parse::<DemosaicMethod>().unwrap_err();
        assert!(
            e.to_string().contains("bicubic") && e.to_string().contains("ppid"),
            "{e}"
        );
    }

    #[test]
    fn flat_mosaic_gives_flat_cube_for_every_method() {
        let mut d = Demosaicer::default();
        for &(pw, ph, w, h) in &SHAPES {
            let flat = vec![0.25f32; w * h];
            let mut cube = Cube::new(w, h, pw * ph);
            for m in DemosaicMethod::ALL {
                d.run(m, &flat, w, h, pw, ph, &mut cube);
                let bad = cube.data.iter().position(|&v| (v - 0.25).abs() > 1e-5);
                assert!(
                    bad.is_none(),
                    "{m} {pw}x{ph} on {w}x{h}: {:?}",
                    bad.map(|i| cube.data[i])
                );
            }
            d.ppid(&flat, w, h, pw, ph, false, &mut cube);
            assert!(
                cube.data.iter().all(|&v| (v - 0.25).abs() < 1e-5),
                "ppid without refinement"
            );
        }
    }

    #[test]
    fn every_method_keeps_the_raw_samples() {
        let mut d = Demosaicer::default();
        for &(pw, ph, w, h) in &SHAPES {
            let src = noise(w, h);
            let mut cube = Cube::new(w, h, pw * ph);
            for m in DemosaicMethod::ALL {
                d.run(m, &src, w, h, pw, ph, &mut cube);
                for i in 0..w * h {
                    let own = ((i / w) % ph) * pw + (i % w) % pw;
                    let got = cube.band(own)[i];
                    assert!(
                        (got - src[i]).abs() < 2e-5,
                        "{m} {pw}x{ph}: pixel {i}: {got} vs {}",
                        src[i]
                    );
                }
            }
        }
    }

    #[test]
    fn bilinear_and_wb_match_their_scalar_references() {
        let mut d = Demosaicer::default();
        for &(pw, ph, w, h) in &SHAPES {
            let mut src = noise(w, h);
            let mut cube = Cube::new(w, h, pw * ph);
            d.bilinear(&src, w, h, pw, ph, &mut cube);
            for b in 0..pw * ph {
                for y in 0..h {
                    for x in 0..w {
                        let r = reference(&src, w, h, pw, ph, b, x, y);
                        let got = cube.band(b)[y * w + x];
                        assert!((got - r).abs() < 1e-5, "bilinear band {b} at ({x},{y}): {got} vs {r}");
                    }
                }
            }
            // WB with missing samples: every 7th pixel NaN, one saturated run.
            for i in (0..w * h).step_by(7) {
                src[i] = f32::NAN;
            }
            src[w + 1..w + 1 + pw].fill(f32::INFINITY);
            d.wb(&src, w, h, pw, ph, &mut cube);
            for b in 0..pw * ph {
                for y in 0..h {
                    for x in 0..w {
                        let r = wb_reference(&src, w, h, pw, ph, b, x, y);
                        let got = cube.band(b)[y * w + x];
                        let same = (r.is_nan() && got.is_nan()) || (got - r).abs() < 1e-5;
                        assert!(same, "wb {pw}x{ph} band {b} at ({x},{y}): {got} vs {r}");
                    }
                }
            }
        }
    }

    #[test]
    fn linear_ramps_are_exact_inside_for_bilinear_wb_and_ppid() {
        let mut d = Demosaicer::default();
        for &(p, q) in &[(4usize, 4usize), (5, 5), (3, 2)] {
            let (w, h) = (48, 36);
            // Every band sees the same linear ramp: interior values must be exact.
            let ramp = |x: usize, y: usize| 0.01 * x as f32 + 0.02 * y as f32;
            let src: Vec<f32> = (0..w * h).map(|i| ramp(i % w, i / w)).collect();
            let mut cube = Cube::new(w, h, p * q);
            for m in [DemosaicMethod::Bilinear, DemosaicMethod::Wb, DemosaicMethod::Ppid] {
                d.run(m, &src, w, h, p, q, &mut cube);
                let (mx, my) = (2 * p + 2, 2 * q + 2);
                for b in 0..p * q {
                    for y in my..h - my {
                        for x in mx..w - mx {
                            let got = cube.band(b)[y * w + x];
                            assert!((got - ramp(x, y)).abs() < 2e-5, "{m} {p}x{q} band {b} ({x},{y}): {got}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn refined_ppi_row_kernel_matches_the_scalar_definition() {
        let mut d = Demosaicer::default();
        for &(pw, ph, w, h) in &SHAPES {
            let src = noise(w, h);
            let mut mbar = vec![0f32; w * h];
            d.ppi(&src, w, h, pw, ph, false, &mut mbar);
            let mut ppi = vec![0f32; w * h];
            d.ppi(&src, w, h, pw, ph, true, &mut ppi);
            let taps: Vec<_> = DIRECTIONS.iter().map(|&(i, j)| edge_taps(i, j)).collect();
            for y in 0..h {
                for x in 0..w {
                    let r = refine_pixel(&src, &mbar, 0, w, h, pw, ph, &taps, x, y);
                    assert!((ppi[y * w + x] - r).abs() < 1e-5, "{pw}x{ph} ({x},{y})");
                }
            }
            // M on the mosaic of a flat spectrum with per-band gains is the mean gain.
            let gain = |k: usize| 0.2 + 0.05 * k as f32;
            let g: Vec<f32> = (0..w * h).map(|i| gain(((i / w) % ph) * pw + (i % w) % pw)).collect();
            d.ppi(&g, w, h, pw, ph, false, &mut mbar);
            let mean = (0..pw * ph).map(gain).sum::<f32>() / (pw * ph) as f32;
            let (r, c) = (pw / 2 + 1, ph / 2 + 1);
            for y in c..h - c {
                for x in r..w - r {
                    assert!((mbar[y * w + x] - mean).abs() < 1e-5, "{pw}x{ph}: M at ({x},{y})");
                }
            }
        }
    }

    /// A grey scene with a brightness step (spectrally constant shape, gain per band).
    fn step_scene(w: usize, h: usize, p: usize) -> (Vec<f32>, impl Fn(usize, usize) -> f32) {
        let gain = |k: usize| 0.6 + 0.03 * k as f32;
        let scene = move |x: usize, k: usize| if x < 31 { 0.8 * gain(k) } else { 0.05 * gain(k) };
        let src = (0..w * h)
            .map(|i| scene(i % w, ((i / w) % p) * p + (i % w) % p))
            .collect();
        (src, scene)
    }

    fn step_rmse(c: &Cube, scene: &impl Fn(usize, usize) -> f32, p: usize) -> f32 {
        let (w, h) = (c.width, c.height);
        let mut s = 0.0;
        for k in 0..p * p {
            for y in 5..h - 5 {
                for x in 5..w - 5 {
                    s += (c.band(k)[y * w + x] - scene(x, k)).powi(2);
                }
            }
        }
        (s / (p * p * (h - 10) * (w - 10)) as f32).sqrt()
    }

    #[test]
    fn ppid_and_ratio_sharpen_grey_edges_against_bilinear() {
        let (w, h, p) = (60, 40, 5);
        let (src, scene) = step_scene(w, h, p);
        let mut d = Demosaicer::default();
        let mut c = Cube::new(w, h, p * p);
        let mut err = |m| {
            d.run(m, &src, w, h, p, p, &mut c);
            step_rmse(&c, &scene, p)
        };
        let e_bil = err(DemosaicMethod::Bilinear);
        let e_ppid = err(DemosaicMethod::Ppid);
        let e_ratio = err(DemosaicMethod::PpiRatio);
        assert!(e_ppid < 0.7 * e_bil, "bilinear {e_bil:.4}, ppid {e_ppid:.4}");
        assert!(e_ratio < 0.5 * e_bil, "bilinear {e_bil:.4}, ppi-ratio {e_ratio:.4}");
    }

    /// The f64 prefix-sum box filter the ratio method had first: the reference.
    fn box_reference(src: &[f32], width: usize, height: usize, rx: usize, ry: usize) -> Vec<f64> {
        let mut out = vec![0f64; src.len()];
        for y in 0..height {
            for x in 0..width {
                let (x0, x1) = (x.saturating_sub(rx), (x + rx + 1).min(width));
                let (y0, y1) = (y.saturating_sub(ry), (y + ry + 1).min(height));
                let mut s = 0f64;
                for yy in y0..y1 {
                    for xx in x0..x1 {
                        s += src[yy * width + xx] as f64;
                    }
                }
                out[y * width + x] = s / ((x1 - x0) * (y1 - y0)) as f64;
            }
        }
        out
    }

    #[test]
    fn running_box_filter_matches_the_direct_sum() {
        for &(w, h, rx, ry) in &[(50usize, 31usize, 12usize, 9usize), (7, 5, 12, 12), (64, 3, 1, 0)] {
            let src = noise(w, h);
            let mut tmp = Vec::new();
            let mut dst = vec![0f32; w * h];
            box_filter(&src, w, h, rx, ry, &mut tmp, &mut dst);
            for (i, (&a, &b)) in dst.iter().zip(&box_reference(&src, w, h, rx, ry)).enumerate() {
                assert!((a as f64 - b).abs() < 1e-5, "({w}x{h}, {rx}, {ry}) at {i}: {a} vs {b}");
            }
        }
    }

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|v| v.to_bits()).collect()
    }

    #[test]
    fn row_pieces_are_bit_identical_to_the_whole_call() {
        let mut whole_d = Demosaicer::default();
        let mut piece_d = Demosaicer::default();
        for &(pw, ph, w, h) in SHAPES.iter().chain(&[(4, 4, 70, 61), (5, 5, 67, 58)]) {
            let clean = noise(w, h);
            let mut holes = clean.clone();
            for i in (3..w * h).step_by(11) {
                holes[i] = f32::NAN;
            }
            let mid = h / 2;
            let all: Vec<usize> = (1..h).collect();
            let mut near_borders: Vec<usize> = [ph, ph + 1, mid, h - ph].into_iter().filter(|&c| c < h).collect();
            near_borders.sort();
            let cut_sets: [&[usize]; 5] = [&[mid], &[1], &[h - 1], &near_borders, &all];
            for (m, src) in [
                (DemosaicMethod::Bilinear, &clean),
                (DemosaicMethod::Wb, &clean),
                (DemosaicMethod::Wb, &holes),
                (DemosaicMethod::Ppid, &clean),
                (DemosaicMethod::Ppid, &holes),
            ] {
                assert!(m.splits_rows());
                let mut want = Cube::new(w, h, pw * ph);
                whole_d.run(m, src, w, h, pw, ph, &mut want);
                for cuts in cut_sets {
                    let mut got = Cube::new(w, h, pw * ph);
                    got.data.fill(-1.0);
                    // Pieces in reverse order: no piece may rely on another's output.
                    for mut piece in split_rows_at(&mut got, cuts).into_iter().rev() {
                        piece_d.run_rows(m, src, w, h, pw, ph, &mut piece);
                    }
                    assert!(
                        bits(&got.data) == bits(&want.data),
                        "{m} {pw}x{ph} {w}x{h} cuts {cuts:?}"
                    );
                }
                let mut got = Cube::new(w, h, pw * ph);
                let reversed: crate::pipeline::Join = |a, b| {
                    b();
                    a();
                };
                let mut second = Demosaicer::default();
                piece_d.run_joined(&mut second, reversed, m, src, w, h, pw, ph, &mut got);
                assert!(bits(&got.data) == bits(&want.data), "{m} {pw}x{ph} joined");
            }
        }
        // ppi-ratio runs whole through either entry point.
        let (w, h) = (41, 27);
        let src = noise(w, h);
        let mut want = Cube::new(w, h, 25);
        whole_d.run(DemosaicMethod::PpiRatio, &src, w, h, 5, 5, &mut want);
        let mut got = Cube::new(w, h, 25);
        let seq: crate::pipeline::Join = crate::pipeline::sequential_join;
        piece_d.run_joined(
            &mut Demosaicer::default(),
            seq,
            DemosaicMethod::PpiRatio,
            &src,
            w,
            h,
            5,
            5,
            &mut got,
        );
        assert_eq!(bits(&got.data), bits(&want.data));
        got.data.fill(0.0);
        piece_d.run_rows(
            DemosaicMethod::PpiRatio,
            &src,
            w,
            h,
            5,
            5,
            &mut split_rows(&mut got, 1).remove(0),
        );
        assert_eq!(bits(&got.data), bits(&want.data));
    }

    #[test]
    fn split_rows_cuts_every_band_at_the_same_rows() {
        let mut c = Cube::new(3, 5, 2);
        for (i, v) in c.data.iter_mut().enumerate() {
            *v = i as f32;
        }
        let pieces = split_rows(&mut c, 2);
        assert_eq!(
            pieces.iter().map(|p| p.rows.clone()).collect::<Vec<_>>(),
            vec![0..2, 2..5]
        );
        assert_eq!(
            pieces[1].bands[1],
            &[21.0, 22.0, 23.0, 24.0, 25.0, 26.0, 27.0, 28.0, 29.0][..]
        );
        assert_eq!(pieces[0].bands[0], &[0.0, 1.0, 2.0, 3.0, 4.0, 5.0][..]);
        assert!(split_rows_at(&mut c, &[0, 0, 5])
            .iter()
            .map(|p| p.rows.len())
            .eq([0, 0, 5, 0]));
    }

    #[test]
    fn scratch_reuse_across_sizes_gives_the_same_result() {
        let mut d = Demosaicer::default();
        let (w, h) = (41, 27);
        let src = noise(w, h);
        let mut a = Cube::new(w, h, 25);
        let mut b = Cube::new(w, h, 25);
        for m in DemosaicMethod::ALL {
            demosaic(m, &src, w, h, 5, 5, &mut a);
            let mut other = Cube::new(20, 16, 16);
            d.run(m, &noise(20, 16), 20, 16, 4, 4, &mut other);
            d.run(m, &src, w, h, 5, 5, &mut b);
            assert_eq!(a, b, "{m}");
        }
    }
}
