//! Image-quality metrics of a cube against a reference cube (same size, same band
//! order): PSNR, SSIM and the spectral angle. Pairs where either value is not finite are
//! left out.

use crate::image::Cube;

fn same_shape(a: &Cube, b: &Cube) {
    assert!(
        a.width == b.width && a.height == b.height && a.bands == b.bands,
        "cube {}x{}x{} against reference {}x{}x{}",
        a.width,
        a.height,
        a.bands,
        b.width,
        b.height,
        b.bands
    );
}

/// The largest finite value of a cube (the PSNR peak of a reference).
pub fn peak(reference: &Cube) -> f64 {
    reference
        .data
        .iter()
        .filter(|v| v.is_finite())
        .fold(f64::NEG_INFINITY, |m, &v| m.max(v as f64))
}

/// PSNR in dB over all bands, `10 log10(peak^2 / MSE)`; `inf` for identical cubes, NaN
/// when no pair is finite.
pub fn psnr(test: &Cube, reference: &Cube, peak: f64) -> f64 {
    same_shape(test, reference);
    let (mut se, mut n) = (0.0f64, 0usize);
    for (&a, &b) in test.data.iter().zip(&reference.data) {
        if a.is_finite() && b.is_finite() {
            se += (a as f64 - b as f64).powi(2);
            n += 1;
        }
    }
    if n == 0 {
        return f64::NAN;
    }
    10.0 * (peak * peak / (se / n as f64)).log10()
}

/// Gaussian window of SSIM (Wang et al. 2004): 11 x 11, sigma 1.5, normalised.
fn gaussian_11() -> [f64; 11] {
    let mut k = [0.0; 11];
    for (i, v) in k.iter_mut().enumerate() {
        let d = i as f64 - 5.0;
        *v = (-d * d / (2.0 * 1.5 * 1.5)).exp();
    }
    let s: f64 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= s);
    k
}

/// 'valid' separable filtering of a plane with an 11-tap kernel: output
/// `(w - 10) x (h - 10)`.
fn filter_valid(src: &[f64], w: usize, h: usize, k: &[f64; 11], tmp: &mut Vec<f64>, out: &mut Vec<f64>) {
    let (ow, oh) = (w - 10, h - 10);
    tmp.clear();
    tmp.resize(ow * h, 0.0);
    for y in 0..h {
        let s = &src[y * w..][..w];
        let o = &mut tmp[y * ow..][..ow];
        for (t, &kt) in k.iter().enumerate() {
            for (o, &v) in o.iter_mut().zip(&s[t..t + ow]) {
                *o += kt * v;
            }
        }
    }
    out.clear();
    out.resize(ow * oh, 0.0);
    for y in 0..oh {
        let o = &mut out[y * ow..][..ow];
        for (t, &kt) in k.iter().enumerate() {
            for (o, &v) in o.iter_mut().zip(&tmp[(y + t) * ow..][..ow]) {
                *o += kt * v;
            }
        }
    }
}

/// Mean SSIM of one band (Wang et al. 2004: Gaussian 11 x 11 window, sigma 1.5,
/// K1 = 0.01, K2 = 0.03, dynamic range `l`), over the window positions that lie inside
/// the image ('valid'). Non-finite values are replaced by the reference's (test) or 0.
pub fn ssim_plane(test: &[f32], reference: &[f32], w: usize, h: usize, l: f64) -> f64 {
    assert!(w > 10 && h > 10, "SSIM needs images larger than its 11 x 11 window");
    let k = gaussian_11();
    let (c1, c2) = ((0.01 * l).powi(2), (0.03 * l).powi(2));
    let y: Vec<f64> = reference
        .iter()
        .map(|&v| if v.is_finite() { v as f64 } else { 0.0 })
        .collect();
    let x: Vec<f64> = test
        .iter()
        .zip(&y)
        .map(|(&v, &r)| if v.is_finite() { v as f64 } else { r })
        .collect();
    let (mut tmp, mut mx, mut my, mut sxx, mut syy, mut sxy) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    filter_valid(&x, w, h, &k, &mut tmp, &mut mx);
    filter_valid(&y, w, h, &k, &mut tmp, &mut my);
    let prod = |a: &[f64], b: &[f64]| -> Vec<f64> { a.iter().zip(b).map(|(a, b)| a * b).collect() };
    filter_valid(&prod(&x, &x), w, h, &k, &mut tmp, &mut sxx);
    filter_valid(&prod(&y, &y), w, h, &k, &mut tmp, &mut syy);
    filter_valid(&prod(&x, &y), w, h, &k, &mut tmp, &mut sxy);
    let mut sum = 0.0;
    for i in 0..mx.len() {
        let (ux, uy) = (mx[i], my[i]);
        let vx = sxx[i] - ux * ux;
        let vy = syy[i] - uy * uy;
        let cxy = sxy[i] - ux * uy;
        sum += ((2.0 * ux * uy + c1) * (2.0 * cxy + c2)) / ((ux * ux + uy * uy + c1) * (vx + vy + c2));
    }
    sum / mx.len() as f64
}

/// Mean SSIM over the bands (see [`ssim_plane`]), dynamic range `l`.
pub fn ssim(test: &Cube, reference: &Cube, l: f64) -> f64 {
    same_shape(test, reference);
    let s: f64 = (0..reference.bands)
        .map(|b| ssim_plane(test.band(b), reference.band(b), test.width, test.height, l))
        .sum();
    s / reference.bands as f64
}

/// Mean spectral angle in degrees between each pixel's spectrum and the reference's,
/// over the pixels where both spectra are finite and non-zero.
pub fn sam_deg(test: &Cube, reference: &Cube) -> f64 {
    same_shape(test, reference);
    let n = test.width * test.height;
    let (mut dot, mut na, mut nb) = (vec![0f64; n], vec![0f64; n], vec![0f64; n]);
    let mut ok = vec![true; n];
    for b in 0..test.bands {
        for (i, (&a, &r)) in test.band(b).iter().zip(reference.band(b)).enumerate() {
            if !(a.is_finite() && r.is_finite()) {
                ok[i] = false;
            }
            let (a, r) = (a as f64, r as f64);
            dot[i] += a * r;
            na[i] += a * a;
            nb[i] += r * r;
        }
    }
    let (mut sum, mut count) = (0.0, 0usize);
    for i in 0..n {
        if ok[i] && na[i] > 0.0 && nb[i] > 0.0 {
            let c = (dot[i] / (na[i] * nb[i]).sqrt()).clamp(-1.0, 1.0);
            sum += c.acos().to_degrees();
            count += 1;
        }
    }
    if count == 0 {
        f64::NAN
    } else {
        sum / count as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cube(w: usize, h: usize, bands: usize, f: impl Fn(usize, usize, usize) -> f32) -> Cube {
        let mut c = Cube::new(w, h, bands);
        for b in 0..bands {
            for y in 0..h {
                for x in 0..w {
                    c.band_mut(b)[y * w + x] = f(x, y, b);
                }
            }
        }
        c
    }

    #[test]
    fn identical_cubes_are_perfect() {
        let r = cube(24, 20, 3, |x, y, b| 0.1 + 0.01 * ((x * 7 + y * 3 + b * 5) % 17) as f32);
        assert_eq!(psnr(&r, &r, peak(&r)), f64::INFINITY);
        assert!((ssim(&r, &r, peak(&r)) - 1.0).abs() < 1e-12);
        assert!(sam_deg(&r, &r).abs() < 1e-5);
    }

    #[test]
    fn hand_computed_cases() {
        // Reference all 0.5 (peak 0.5), test off by 0.05 everywhere: MSE 0.0025,
        // PSNR = 10 log10(0.25 / 0.0025) = 20 dB.
        let r = cube(16, 16, 2, |_, _, _| 0.5);
        let t = cube(16, 16, 2, |_, _, _| 0.55);
        assert!((psnr(&t, &r, peak(&r)) - 20.0).abs() < 1e-4);
        // Two bands: spectrum (1, 0) against (1, 1) is 45 degrees at every pixel.
        let a = cube(12, 12, 2, |_, _, b| if b == 0 { 1.0 } else { 0.0 });
        let o = cube(12, 12, 2, |_, _, _| 1.0);
        assert!((sam_deg(&a, &o) - 45.0).abs() < 1e-9);
        // A scaled spectrum has zero angle.
        let s = cube(12, 12, 2, |_, _, _| 3.0);
        assert!(sam_deg(&s, &o).abs() < 1e-6);
        // SSIM of flat images: only the luminance term, (2 ux uy + c1) / (ux^2 + uy^2 + c1).
        let l = 1.0;
        let c1 = (0.01f64 * l).powi(2);
        let want = (2.0 * 0.55 * 0.5 + c1) / (0.55f64 * 0.55 + 0.25 + c1);
        let got = ssim(&t, &r, l);
        assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        // SSIM of a textured image against its negative is negative.
        let tex = cube(20, 20, 1, |x, y, _| ((x + y) % 2) as f32);
        let neg = cube(20, 20, 1, |x, y, _| 1.0 - ((x + y) % 2) as f32);
        assert!(ssim(&neg, &tex, 1.0) < 0.0);
    }

    #[test]
    fn non_finite_pairs_are_left_out() {
        let r = cube(16, 16, 2, |_, _, _| 0.5);
        let mut t = cube(16, 16, 2, |_, _, _| 0.55);
        t.data[3] = f32::NAN;
        assert!((psnr(&t, &r, 0.5) - 20.0).abs() < 1e-4);
        assert!(sam_deg(&t, &r).is_finite());
    }
}
