//! Pure rendering: reflectance cubes to sRGB, depth to a false-colour image.
//!
//! Colour science, fixed here once:
//! - A pixel's reflectance spectrum is the band values linearly interpolated between band
//!   centres (sorted by wavelength), held constant below the first and above the last.
//! - Tristimulus values are the spectrum integrated against the CIE 1931 2-degree colour
//!   matching functions under illuminant D65, 380-780 nm in 1 nm steps, normalised so a
//!   perfect white reflector has Y = 1.
//! - XYZ to linear sRGB with the IEC 61966-2-1 matrix, then the sRGB transfer curve,
//!   clipped to [0, 1] and rounded to 8 bits.
//!
//! Because the interpolation is linear in the band values, the integral collapses to one
//! XYZ weight triple per band, computed once per band set: a pixel costs `3 * bands`
//! multiply-adds.

use std::sync::OnceLock;

// Provenance: CIE 1931 2-degree standard observer colour matching functions at 1 nm
// (CIE 018:2019 / CIE S 014-1, as tabulated by the CIE), and CIE standard illuminant D65
// relative spectral power at 5 nm (CIE S 014-2 / ISO 11664-2). Both are the shared project
// copies in shared/data/spectra/, embedded at compile time.
const CMF_CSV: &str = include_str!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../shared/data/spectra/cie1931_2deg_cmf.csv"
));
const D65_CSV: &str = include_str!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../shared/data/spectra/cie_illuminant_d65.csv"
));

/// Integration range, nm (inclusive), 1 nm steps.
const LAMBDA_MIN: u32 = 380;
const LAMBDA_MAX: u32 = 780;

/// IEC 61966-2-1 XYZ (D65) to linear sRGB.
const XYZ_TO_SRGB: [[f32; 3]; 3] = [
    [3.2406, -1.5372, -0.4986],
    [-0.9689, 1.8758, 0.0415],
    [0.0557, -0.2040, 1.0570],
];

/// What an invalid pixel (mask 0, or no value in a band that matters) is drawn as.
pub const INVALID_RGB: [u8; 3] = [48, 48, 48];

/// Parses `wavelength,values...` rows after a header line.
fn parse_csv(text: &str, columns: usize, name: &str) -> Vec<(f64, Vec<f64>)> {
    text.lines()
        .skip(1)
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let v: Vec<f64> = l
                .split(',')
                .map(|s| {
                    s.trim()
                        .parse::<f64>()
                        .unwrap_or_else(|_| panic!("embedded table {name}: bad number {s:?} in {l:?}"))
                })
                .collect();
            assert_eq!(v.len(), columns + 1, "embedded table {name}: row {l:?}");
            (v[0], v[1..].to_vec())
        })
        .collect()
}

/// Linear interpolation in a table sorted by wavelength (constant outside).
fn interp(table: &[(f64, Vec<f64>)], lambda: f64, col: usize) -> f64 {
    let i = table.partition_point(|(w, _)| *w < lambda);
    if i == 0 {
        return table[0].1[col];
    }
    if i >= table.len() {
        return table[table.len() - 1].1[col];
    }
    let (w0, v0) = (&table[i - 1].0, table[i - 1].1[col]);
    let (w1, v1) = (&table[i].0, table[i].1[col]);
    if w1 == w0 {
        return v1;
    }
    v0 + (v1 - v0) * (lambda - w0) / (w1 - w0)
}

/// `S(λ)·x̄(λ)`, `S(λ)·ȳ(λ)`, `S(λ)·z̄(λ)` at 380..=780 nm, divided by `Σ S·ȳ`.
fn illuminated_cmf() -> &'static [[f64; 3]] {
    static T: OnceLock<Vec<[f64; 3]>> = OnceLock::new();
    T.get_or_init(|| {
        // The tables are compiled in; a malformed one is a build defect, caught by the tests.
        let cmf = parse_csv(CMF_CSV, 3, "cie1931_2deg_cmf.csv");
        let d65 = parse_csv(D65_CSV, 1, "cie_illuminant_d65.csv");
        let mut t: Vec<[f64; 3]> = (LAMBDA_MIN..=LAMBDA_MAX)
            .map(|l| {
                let l = l as f64;
                let s = interp(&d65, l, 0);
                [s * interp(&cmf, l, 0), s * interp(&cmf, l, 1), s * interp(&cmf, l, 2)]
            })
            .collect();
        let n: f64 = t.iter().map(|v| v[1]).sum();
        for v in &mut t {
            for c in v.iter_mut() {
                *c /= n;
            }
        }
        t
    })
}

/// Turns band values into sRGB for one band set.
#[derive(Clone, Debug)]
pub struct SpectralRenderer {
    /// XYZ weight of each band, in the cube's band order.
    weights: Vec<[f32; 3]>,
    /// Bands with a non-zero weight (the others cannot change the colour).
    used: Vec<usize>,
}

impl SpectralRenderer {
    /// A renderer for bands centred at `wavelength_nm` (any order; must be non-empty).
    pub fn new(wavelength_nm: &[f32]) -> SpectralRenderer {
        let bands = wavelength_nm.len();
        let mut order: Vec<usize> = (0..bands).collect();
        order.sort_by(|&a, &b| wavelength_nm[a].total_cmp(&wavelength_nm[b]));
        let centres: Vec<f64> = order.iter().map(|&b| wavelength_nm[b] as f64).collect();
        let mut w = vec![[0f64; 3]; bands];
        if bands == 0 {
            return SpectralRenderer {
                weights: Vec::new(),
                used: Vec::new(),
            };
        }
        let cmf = illuminated_cmf();
        for (i, sc) in cmf.iter().enumerate() {
            let l = (LAMBDA_MIN + i as u32) as f64;
            // Hat-function weights of the sorted bands at λ (they sum to 1).
            let j = centres.partition_point(|&c| c <= l);
            let hats: [(usize, f64); 2] = if j == 0 {
                [(0, 1.0), (0, 0.0)]
            } else if j >= bands {
                [(bands - 1, 1.0), (0, 0.0)]
            } else {
                let (c0, c1) = (centres[j - 1], centres[j]);
                let t = if c1 > c0 { (l - c0) / (c1 - c0) } else { 0.0 };
                [(j - 1, 1.0 - t), (j, t)]
            };
            for (k, h) in hats {
                if h != 0.0 {
                    for c in 0..3 {
                        w[order[k]][c] += h * sc[c];
                    }
                }
            }
        }
        let used = (0..bands).filter(|&b| w[b] != [0.0; 3]).collect();
        SpectralRenderer {
            weights: w.iter().map(|v| [v[0] as f32, v[1] as f32, v[2] as f32]).collect(),
            used,
        }
    }

    pub fn bands(&self) -> usize {
        self.weights.len()
    }

    /// XYZ of one pixel given its band values (cube band order); `None` if a band that
    /// matters has no value.
    pub fn xyz(&self, band_value: impl Fn(usize) -> f32) -> Option<[f32; 3]> {
        let mut xyz = [0f32; 3];
        for &b in &self.used {
            let v = band_value(b);
            if !v.is_finite() {
                return None;
            }
            let w = &self.weights[b];
            xyz[0] += v * w[0];
            xyz[1] += v * w[1];
            xyz[2] += v * w[2];
        }
        Some(xyz)
    }

    /// Renders a BSQ reflectance cube (`bands * height * width`) to interleaved 8-bit
    /// sRGB in `dst` (`3 * width * height`). Pixels with `mask == 0` or no value are
    /// [`INVALID_RGB`].
    ///
    /// # Panics
    /// If the slice lengths do not match the sizes.
    pub fn srgb8_from_cube(&self, width: usize, height: usize, cube: &[f32], mask: Option<&[u8]>, dst: &mut [u8]) {
        let n = width * height;
        assert_eq!(cube.len(), n * self.bands(), "cube length");
        assert_eq!(dst.len(), 3 * n, "dst length");
        if let Some(m) = mask {
            assert_eq!(m.len(), n, "mask length");
        }
        for (p, px) in dst.chunks_exact_mut(3).enumerate() {
            let valid = mask.is_none_or(|m| m[p] != 0);
            let rgb = if valid {
                self.xyz(|b| cube[b * n + p]).map(srgb8_from_xyz)
            } else {
                None
            };
            px.copy_from_slice(&rgb.unwrap_or(INVALID_RGB));
        }
    }
}

/// XYZ (Y = 1 for white) to linear sRGB, unclipped.
pub fn linear_srgb_from_xyz(xyz: [f32; 3]) -> [f32; 3] {
    let m = &XYZ_TO_SRGB;
    [0, 1, 2].map(|r| m[r][0] * xyz[0] + m[r][1] * xyz[1] + m[r][2] * xyz[2])
}

/// The sRGB transfer curve (IEC 61966-2-1), input and output in [0, 1].
pub fn srgb_encode(v: f32) -> f32 {
    if v <= 0.003_130_8 {
        12.92 * v
    } else {
        1.055 * v.powf(1.0 / 2.4) - 0.055
    }
}

/// XYZ to 8-bit sRGB, clipped.
pub fn srgb8_from_xyz(xyz: [f32; 3]) -> [u8; 3] {
    linear_srgb_from_xyz(xyz).map(|v| (srgb_encode(v.clamp(0.0, 1.0)) * 255.0).round() as u8)
}

/// A turbo-like rainbow colormap: `t` in [0, 1] (clamped) to RGB in [0, 1].
///
/// Polynomial approximation of Google's Turbo colormap (Anton Mikhailov, 2019; the
/// approximation by Ruofei Du, both Apache-2.0).
pub fn turbo(t: f32) -> [f32; 3] {
    let x = t.clamp(0.0, 1.0);
    let v = [1.0, x, x * x, x * x * x, x * x * x * x, x * x * x * x * x];
    const R: [f32; 6] = [
        0.135_721_38,
        4.615_392_6,
        -42.660_324,
        132.131_08,
        -152.942_4,
        59.286_38,
    ];
    const G: [f32; 6] = [
        0.091_402_61,
        2.194_188_4,
        4.842_966_6,
        -14.185_033,
        4.277_298_5,
        2.829_566,
    ];
    const B: [f32; 6] = [0.106_673_3, 12.641_946, -60.582_05, 110.362_77, -89.903_11, 27.348_25];
    let dot = |c: &[f32; 6]| c.iter().zip(&v).map(|(a, b)| a * b).sum::<f32>().clamp(0.0, 1.0);
    [dot(&R), dot(&G), dot(&B)]
}

/// The `lo`-th and `hi`-th percentiles (0..=100, nearest rank) of the finite values;
/// `None` when there are none.
pub fn percentile_range(data: &[f32], lo: f32, hi: f32) -> Option<(f32, f32)> {
    let mut v: Vec<f32> = data.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    let rank = |p: f32| (((p / 100.0).clamp(0.0, 1.0) * (v.len() - 1) as f32).round() as usize).min(v.len() - 1);
    let (il, ih) = (rank(lo), rank(hi));
    let a = *v.select_nth_unstable_by(il, f32::total_cmp).1;
    let b = *v.select_nth_unstable_by(ih, f32::total_cmp).1;
    Some((a, b))
}

/// Colours a depth map: `range` maps to the ends of [`turbo`]; non-finite depth is black.
/// `dst` is interleaved RGB, `3 * depth.len()`.
pub fn depth_rgb8(depth: &[f32], range: Option<(f32, f32)>, dst: &mut [u8]) {
    assert_eq!(dst.len(), 3 * depth.len(), "dst length");
    for (px, &d) in dst.chunks_exact_mut(3).zip(depth) {
        let rgb = match range {
            Some((lo, hi)) if d.is_finite() => {
                let t = if hi > lo { (d - lo) / (hi - lo) } else { 0.5 };
                turbo(t).map(|c| (c * 255.0).round() as u8)
            }
            _ => [0, 0, 0],
        };
        px.copy_from_slice(&rgb);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A band set like the edge's: 16 VIS + 25 NIR bands, not sorted.
    fn bands() -> Vec<f32> {
        let mut b: Vec<f32> = (0..16).map(|i| 470.0 + 10.0 * ((i * 7) % 16) as f32).collect();
        b.extend((0..25).map(|i| 600.0 + 11.0 * i as f32));
        b
    }

    fn render_flat(r: &SpectralRenderer, f: impl Fn(f32) -> f32, wl: &[f32]) -> [u8; 3] {
        let cube: Vec<f32> = wl.iter().map(|&l| f(l)).collect();
        let mut dst = [0u8; 3];
        r.srgb8_from_cube(1, 1, &cube, None, &mut dst);
        dst
    }

    #[test]
    fn tables_are_complete_and_white_is_d65() {
        let t = illuminated_cmf();
        assert_eq!(t.len(), 401);
        let x: f64 = t.iter().map(|v| v[0]).sum();
        let y: f64 = t.iter().map(|v| v[1]).sum();
        let z: f64 = t.iter().map(|v| v[2]).sum();
        assert!((y - 1.0).abs() < 1e-12);
        // D65 white point, 2-degree observer: (0.95047, 1, 1.08883).
        assert!((x - 0.95047).abs() < 2e-3 && (z - 1.08883).abs() < 3e-3, "{x} {z}");
    }

    #[test]
    fn flat_white_is_white() {
        for wl in [bands(), vec![550.0], vec![400.0, 700.0]] {
            let r = SpectralRenderer::new(&wl);
            let px = render_flat(&r, |_| 1.0, &wl);
            println!("flat 1.0 reflectance over {} bands renders as {px:?}", wl.len());
            for c in px {
                assert!(c >= 254, "{px:?} for {wl:?}");
            }
        }
    }

    #[test]
    fn flat_18_percent_is_neutral_mid_grey() {
        let wl = bands();
        let r = SpectralRenderer::new(&wl);
        let px = render_flat(&r, |_| 0.18, &wl);
        println!("flat 0.18 reflectance renders as {px:?}");
        for c in px {
            assert!((c as i32 - 118).abs() <= 2, "{px:?}");
        }
        let spread = px.iter().max().unwrap() - px.iter().min().unwrap();
        assert!(spread <= 2, "{px:?}");
    }

    #[test]
    fn red_band_renders_reddish() {
        // 1 only in 600-700 nm, with bands every 5 nm over the visible.
        let wl: Vec<f32> = (0..=80).map(|i| 380.0 + 5.0 * i as f32).collect();
        let r = SpectralRenderer::new(&wl);
        let px = render_flat(&r, |l| if (600.0..=700.0).contains(&l) { 1.0 } else { 0.0 }, &wl);
        assert!(px[0] > px[1] && px[0] > px[2], "{px:?}");
        // And with the edge's coarse bands.
        let wl = bands();
        let r = SpectralRenderer::new(&wl);
        let px = render_flat(&r, |l| if (600.0..=700.0).contains(&l) { 1.0 } else { 0.0 }, &wl);
        assert!(px[0] > px[1] && px[0] > px[2], "{px:?}");
    }

    #[test]
    fn mask_and_nan_draw_invalid() {
        let wl = [500.0, 600.0];
        let r = SpectralRenderer::new(&wl);
        // 3 pixels: valid, masked, NaN in a band.
        let cube = [0.5, 0.5, 0.5, 0.5, 0.5, f32::NAN];
        let mut dst = [0u8; 9];
        r.srgb8_from_cube(3, 1, &cube, Some(&[255, 0, 255]), &mut dst);
        assert_ne!(dst[..3], INVALID_RGB);
        assert_eq!(dst[3..6], INVALID_RGB);
        assert_eq!(dst[6..9], INVALID_RGB);
    }

    #[test]
    fn bands_outside_the_visible_do_not_matter() {
        // A NaN in a band beyond 780 nm that is not the nearest one is ignored.
        let wl = [500.0, 600.0, 790.0, 900.0];
        let r = SpectralRenderer::new(&wl);
        assert!(r.xyz(|b| if b == 3 { f32::NAN } else { 1.0 }).is_some());
        assert!(r.xyz(|b| if b == 2 { f32::NAN } else { 1.0 }).is_none());
    }

    #[test]
    fn percentiles_and_depth_colours() {
        let mut d: Vec<f32> = (0..100).map(|i| i as f32).collect();
        d.push(f32::NAN);
        d.push(f32::INFINITY);
        let (lo, hi) = percentile_range(&d, 2.0, 98.0).unwrap();
        assert_eq!((lo, hi), (2.0, 97.0));
        assert_eq!(percentile_range(&[f32::NAN], 2.0, 98.0), None);
        let mut rgb = vec![0u8; 3 * d.len()];
        depth_rgb8(&d, Some((lo, hi)), &mut rgb);
        assert_eq!(rgb[300..303], [0, 0, 0]);
        assert_eq!(rgb[303..306], [0, 0, 0]);
        // Turbo: near is blue-ish/dark, middle green-ish, far red-ish.
        let mid = turbo(0.5);
        assert!(mid[1] > mid[0] && mid[1] > mid[2], "{mid:?}");
        let far = turbo(1.0);
        assert!(far[0] > far[1] && far[0] > far[2], "{far:?}");
        let near = turbo(0.1);
        assert!(near[2] > near[0], "{near:?}");
    }
}
