//! Demosaicing of n x m multispectral filter arrays (see `sensor` for the mosaic
//! convention: band `row * m + col` sits at `(y % n, x % m) == (row, col)`).

use crate::image::Cube;

/// Per-axis interpolation table of one band: for each output coordinate, the two sample
/// indices along that axis and the weight of the second.
fn axis_table(len: usize, phase: usize, period: usize) -> Vec<(usize, usize, f32)> {
    // Samples of this band along the axis are at phase + period * i, i in 0..count.
    let count = if phase < len { (len - phase).div_ceil(period) } else { 0 };
    (0..len)
        .map(|p| {
            if count == 0 {
                return (0, 0, 0.0);
            }
            let f = (p as f64 - phase as f64) / period as f64;
            if f <= 0.0 {
                (0, 0, 0.0)
            } else if f >= (count - 1) as f64 {
                (count - 1, count - 1, 0.0)
            } else {
                let i0 = f.floor() as usize;
                (i0, i0 + 1, (f - i0 as f64) as f32)
            }
        })
        .map(|(i0, i1, w)| (phase + period * i0, phase + period * i1, w))
        .collect()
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
    assert_eq!(src.len(), width * height);
    assert!(dst.width == width && dst.height == height && dst.bands == pattern_w * pattern_h);
    for row in 0..pattern_h {
        let ty = axis_table(height, row, pattern_h);
        for col in 0..pattern_w {
            let tx = axis_table(width, col, pattern_w);
            let band = dst.band_mut(row * pattern_w + col);
            for (y, &(y0, y1, wy)) in ty.iter().enumerate() {
                let r0 = &src[y0 * width..(y0 + 1) * width];
                let r1 = &src[y1 * width..(y1 + 1) * width];
                let out = &mut band[y * width..(y + 1) * width];
                for (o, &(x0, x1, wx)) in out.iter_mut().zip(&tx) {
                    let a = r0[x0] + (r0[x1] - r0[x0]) * wx;
                    let b = r1[x0] + (r1[x1] - r1[x0]) * wx;
                    *o = a + (b - a) * wy;
                }
            }
        }
    }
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

    #[test]
    fn flat_mosaic_gives_flat_cube_and_matches_reference() {
        for &(pw, ph, w, h) in &[(4usize, 4usize, 37usize, 23usize), (5, 5, 41, 27), (3, 2, 10, 9)] {
            let flat = vec![0.25f32; w * h];
            let mut cube = Cube::new(w, h, pw * ph);
            cube_from_mosaic_bilinear(&flat, w, h, pw, ph, &mut cube);
            assert!(cube.data.iter().all(|&v| (v - 0.25).abs() < 1e-6));
            let src: Vec<f32> = (0..w * h).map(|i| ((i * 7919) % 113) as f32 / 113.0).collect();
            cube_from_mosaic_bilinear(&src, w, h, pw, ph, &mut cube);
            for b in 0..pw * ph {
                for y in 0..h {
                    for x in 0..w {
                        let r = reference(&src, w, h, pw, ph, b, x, y);
                        let got = cube.band(b)[y * w + x];
                        assert!((got - r).abs() < 1e-5, "band {b} at ({x},{y}): {got} vs {r}");
                    }
                }
            }
        }
    }

    #[test]
    fn samples_are_kept_and_linear_ramps_are_exact_inside() {
        let (w, h, p) = (40, 30, 4);
        // Every band sees the same linear ramp: interior values must be exact.
        let src: Vec<f32> = (0..w * h)
            .map(|i| 0.01 * (i % w) as f32 + 0.02 * (i / w) as f32)
            .collect();
        let mut cube = Cube::new(w, h, p * p);
        cube_from_mosaic_bilinear(&src, w, h, p, p, &mut cube);
        for b in 0..16 {
            for y in 4..h - 4 {
                for x in 4..w - 4 {
                    let want = 0.01 * x as f32 + 0.02 * y as f32;
                    assert!((cube.band(b)[y * w + x] - want).abs() < 1e-5);
                }
            }
        }
        // A band's own samples are reproduced exactly.
        assert_eq!(cube.band(5)[(1 + 4) * w + 1 + 8], src[(1 + 4) * w + 1 + 8]);
    }
}

/// Box filter of odd size `2 * r + 1` (clipped at the borders), separable.
fn box_filter(src: &[f32], width: usize, height: usize, rx: usize, ry: usize, dst: &mut [f32]) {
    let mut tmp = vec![0f32; src.len()];
    for y in 0..height {
        let row = &src[y * width..(y + 1) * width];
        let mut prefix = vec![0f64; width + 1];
        for x in 0..width {
            prefix[x + 1] = prefix[x] + row[x] as f64;
        }
        for x in 0..width {
            let (a, b) = (x.saturating_sub(rx), (x + rx + 1).min(width));
            tmp[y * width + x] = ((prefix[b] - prefix[a]) / (b - a) as f64) as f32;
        }
    }
    let mut prefix = vec![0f64; height + 1];
    for x in 0..width {
        for y in 0..height {
            prefix[y + 1] = prefix[y] + tmp[y * width + x] as f64;
        }
        for y in 0..height {
            let (a, b) = (y.saturating_sub(ry), (y + ry + 1).min(height));
            dst[y * width + x] = ((prefix[b] - prefix[a]) / (b - a) as f64) as f32;
        }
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
/// at full resolution; across colour edges it degrades towards bilinear.
pub fn cube_from_mosaic_ppi_ratio(
    src: &[f32],
    width: usize,
    height: usize,
    pattern_w: usize,
    pattern_h: usize,
    dst: &mut Cube,
) {
    cube_from_mosaic_bilinear(src, width, height, pattern_w, pattern_h, dst);
    let n = width * height;
    let bands = dst.bands;
    let mut ppi = vec![0f32; n];
    for b in 0..bands {
        for (p, v) in ppi.iter_mut().zip(dst.band(b)) {
            *p += v / bands as f32;
        }
    }
    let (rx, ry) = (pattern_w * 3, pattern_h * 3);
    let mut s_ppi = vec![0f32; n];
    box_filter(&ppi, width, height, rx, ry, &mut s_ppi);
    let mut smooth = vec![0f32; n];
    // rho_k for every band, stored in dst.
    for b in 0..bands {
        box_filter(dst.band(b), width, height, rx, ry, &mut smooth);
        for ((o, s), sp) in dst.band_mut(b).iter_mut().zip(&smooth).zip(&s_ppi) {
            *o = (s + RATIO_EPS) / (sp + RATIO_EPS);
        }
    }
    // Full-resolution PPI from each raw pixel and its own band's ratio.
    for y in 0..height {
        for x in 0..width {
            let i = y * width + x;
            let own = (y % pattern_h) * pattern_w + (x % pattern_w);
            let rho = dst.data[own * n + i];
            ppi[i] = (src[i] + RATIO_EPS) / rho - RATIO_EPS;
        }
    }
    for b in 0..bands {
        for (o, p) in dst.band_mut(b).iter_mut().zip(&ppi) {
            *o = (p + RATIO_EPS) * *o - RATIO_EPS;
        }
    }
}

#[cfg(test)]
mod ppi_tests {
    use super::*;

    #[test]
    fn ratio_method_keeps_samples_flat_fields_and_sharpens_grey_edges() {
        let (w, h, p) = (60, 40, 5);
        // Spectrally constant shape (band k has gain g_k), brightness step at x = 31.
        let gain = |k: usize| 0.6 + 0.03 * k as f32;
        let scene = |x: usize, k: usize| if x < 31 { 0.8 * gain(k) } else { 0.05 * gain(k) };
        let src: Vec<f32> = (0..w * h)
            .map(|i| scene(i % w, ((i / w) % p) * p + (i % w) % p))
            .collect();
        let mut a = Cube::new(w, h, p * p);
        let mut b = Cube::new(w, h, p * p);
        cube_from_mosaic_bilinear(&src, w, h, p, p, &mut a);
        cube_from_mosaic_ppi_ratio(&src, w, h, p, p, &mut b);
        let err = |c: &Cube| {
            let mut s = 0.0;
            for k in 0..p * p {
                for y in 5..h - 5 {
                    for x in 5..w - 5 {
                        s += (c.band(k)[y * w + x] - scene(x, k)).powi(2);
                    }
                }
            }
            (s / (p * p * (h - 10) * (w - 10)) as f32).sqrt()
        };
        let (e_bil, e_ppi) = (err(&a), err(&b));
        assert!(e_ppi < 0.5 * e_bil, "bilinear {e_bil:.4}, ppi-ratio {e_ppi:.4}");
        for i in 0..w * h {
            let own = ((i / w) % p) * p + (i % w) % p;
            assert!((b.band(own)[i] - src[i]).abs() < 1e-5, "raw samples are kept");
        }
        let flat = vec![0.3f32; w * h];
        cube_from_mosaic_ppi_ratio(&flat, w, h, p, p, &mut b);
        assert!(b.data.iter().all(|v| (v - 0.3).abs() < 1e-5));
    }
}
