//! Simulated mosaics from any hyperspectral cube (`hil-sim mosaic`, `specfuse-edge eval
//! demosaic`): the standard protocol of the MSFA literature.
//!
//! Each pixel's spectrum is taken as linear between the cube's band wavelengths (held at
//! the end values beyond them) and integrated against the full response `S_b` (filter
//! times optics, [`SensorCalibration::full_response`]) of the band the mosaic has there:
//! `v_b = integral(R S_b) / integral(S_b)`, so a flat unit spectrum gives 1 in every band.
//! Because the interpolation is linear in the samples, this is a fixed matrix
//! `v_b = sum_k W[b][k] R_k`, computed once per (sensor, cube wavelengths) on a 0.5 nm grid
//! over the sensor's `sample_points_nm`. The band-integrated reference cube (what a
//! perfect demosaicer returns) is the same matrix applied at every pixel and band.
//!
//! Coverage: every band's central [`ENERGY_FRACTION`] of response energy (the
//! wavelengths where its cumulative energy passes 0.5 % and 99.5 %) must lie within the
//! cube's wavelengths (1 nm tolerance), else [`CoverageError::Uncovered`].

use specfuse_core::sensor::SensorCalibration;

/// Fraction of each band's response energy the cube's wavelengths must cover.
pub const ENERGY_FRACTION: f64 = 0.99;
/// Integration step, nanometres.
pub const STEP_NM: f64 = 0.5;
/// Slack on the coverage check, nanometres.
const COVERAGE_TOLERANCE_NM: f64 = 1.0;

/// A cube that cannot be integrated against a sensor's responses.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum CoverageError {
    #[error(
        "the cube's wavelengths span {cube_lo:.1}-{cube_hi:.1} nm, but the band responses of sensor {sensor} carry \
         99 % of their energy over {need_lo:.1}-{need_hi:.1} nm (not covered: {bands}); use a cube that covers \
         that range (or allow partial coverage: the spectrum is then held at its end values)"
    )]
    Uncovered {
        sensor: String,
        cube_lo: f64,
        cube_hi: f64,
        need_lo: f64,
        need_hi: f64,
        bands: String,
    },
    #[error("cube wavelengths: {0}")]
    Wavelengths(String),
}

/// The integration grid over the sensor's sample points.
fn grid(cal: &SensorCalibration) -> Vec<f64> {
    let lo = cal.sample_points_nm.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = cal.sample_points_nm.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let n = ((hi - lo) / STEP_NM).floor() as usize + 1;
    (0..n).map(|i| lo + STEP_NM * i as f64).collect()
}

/// Wavelengths where band `band`'s cumulative response energy passes `(1 - fraction) / 2`
/// and `(1 + fraction) / 2` of its total.
pub fn energy_range(cal: &SensorCalibration, band: usize, fraction: f64) -> (f64, f64) {
    let g = grid(cal);
    let s: Vec<f64> = g.iter().map(|&nm| cal.full_response(band, nm)).collect();
    let total: f64 = s.iter().sum();
    let (a, b) = ((1.0 - fraction) / 2.0 * total, (1.0 + fraction) / 2.0 * total);
    let (mut lo, mut hi) = (g[0], g[g.len() - 1]);
    let mut cum = 0.0;
    let mut found_lo = false;
    for (&nm, &v) in g.iter().zip(&s) {
        cum += v;
        if !found_lo && cum >= a {
            lo = nm;
            found_lo = true;
        }
        if cum >= b {
            hi = nm;
            break;
        }
    }
    (lo, hi)
}

/// The band-integration matrix of one sensor for one cube's wavelengths.
#[derive(Clone, Debug)]
pub struct BandIntegrator {
    /// Pattern bands (rows of the matrix).
    pub bands: usize,
    /// Cube bands (columns), in the cube's order.
    pub cube_bands: usize,
    pub pattern_w: usize,
    pub pattern_h: usize,
    /// `weights[b * cube_bands + k]`; every row sums to 1.
    pub weights: Vec<f32>,
    /// The range the responses need (see the module docs).
    pub required_nm: (f64, f64),
}

impl BandIntegrator {
    /// Builds the matrix; checks the cube's wavelengths (finite, distinct) and, unless
    /// `allow_partial`, that they cover every band's responses.
    pub fn new(cal: &SensorCalibration, wavelengths: &[f64], allow_partial: bool) -> Result<Self, CoverageError> {
        if wavelengths.is_empty() {
            return Err(CoverageError::Wavelengths(
                "none given (the header needs `wavelength = {...}`)".into(),
            ));
        }
        if let Some(w) = wavelengths.iter().find(|w| !w.is_finite()) {
            return Err(CoverageError::Wavelengths(format!("{w} is not a wavelength")));
        }
        let mut order: Vec<usize> = (0..wavelengths.len()).collect();
        order.sort_by(|&a, &b| wavelengths[a].total_cmp(&wavelengths[b]));
        let sorted: Vec<f64> = order.iter().map(|&k| wavelengths[k]).collect();
        if let Some(w) = sorted.windows(2).find(|w| w[1] <= w[0]) {
            return Err(CoverageError::Wavelengths(format!("{} nm appears twice", w[0])));
        }
        let (cube_lo, cube_hi) = (sorted[0], sorted[sorted.len() - 1]);
        let bands = cal.pattern_len();
        let ranges: Vec<(f64, f64)> = (0..bands).map(|b| energy_range(cal, b, ENERGY_FRACTION)).collect();
        let need_lo = ranges.iter().map(|r| r.0).fold(f64::INFINITY, f64::min);
        let need_hi = ranges.iter().map(|r| r.1).fold(f64::NEG_INFINITY, f64::max);
        let uncovered: Vec<String> = ranges
            .iter()
            .enumerate()
            .filter(|(_, r)| r.0 < cube_lo - COVERAGE_TOLERANCE_NM || r.1 > cube_hi + COVERAGE_TOLERANCE_NM)
            .map(|(b, r)| format!("band {b} {:.0}-{:.0} nm", r.0, r.1))
            .collect();
        if !uncovered.is_empty() && !allow_partial {
            return Err(CoverageError::Uncovered {
                sensor: cal.sensor_id.clone(),
                cube_lo,
                cube_hi,
                need_lo,
                need_hi,
                bands: uncovered.join(", "),
            });
        }
        let g = grid(cal);
        let nk = wavelengths.len();
        let mut weights = vec![0f32; bands * nk];
        for b in 0..bands {
            let mut row = vec![0f64; nk];
            let mut total = 0.0;
            for &nm in &g {
                let s = cal.full_response(b, nm);
                if s <= 0.0 {
                    continue;
                }
                total += s;
                let i = sorted.partition_point(|&w| w <= nm);
                if i == 0 {
                    row[order[0]] += s;
                } else if i == sorted.len() {
                    row[order[sorted.len() - 1]] += s;
                } else {
                    let t = (nm - sorted[i - 1]) / (sorted[i] - sorted[i - 1]);
                    row[order[i - 1]] += s * (1.0 - t);
                    row[order[i]] += s * t;
                }
            }
            for (w, r) in weights[b * nk..(b + 1) * nk].iter_mut().zip(&row) {
                *w = (r / total.max(1e-300)) as f32;
            }
        }
        Ok(BandIntegrator {
            bands,
            cube_bands: nk,
            pattern_w: cal.pattern_width,
            pattern_h: cal.pattern_height,
            weights,
            required_nm: (need_lo, need_hi),
        })
    }

    /// The mosaic of a BSQ cube (`cube_bands x height x width`, the cube's band order)
    /// into `dst` (`width * height`): each pixel its own band's integrated value.
    pub fn mosaic(&self, cube: &[f32], width: usize, height: usize, dst: &mut [f32]) {
        let n = width * height;
        assert_eq!(cube.len(), n * self.cube_bands, "cube size");
        assert_eq!(dst.len(), n, "mosaic size");
        let (pw, ph, nk) = (self.pattern_w, self.pattern_h, self.cube_bands);
        // Per row phase and cube band, the weight of every column.
        let mut wrow = vec![0f32; ph * nk * width];
        for r in 0..ph {
            for k in 0..nk {
                for x in 0..width {
                    wrow[(r * nk + k) * width + x] = self.weights[(r * pw + x % pw) * nk + k];
                }
            }
        }
        for (y, o) in dst.chunks_exact_mut(width).enumerate() {
            o.fill(0.0);
            let r = y % ph;
            for k in 0..nk {
                let wr = &wrow[(r * nk + k) * width..][..width];
                let c = &cube[k * n + y * width..][..width];
                for ((o, &w), &c) in o.iter_mut().zip(wr).zip(c) {
                    *o += w * c;
                }
            }
        }
    }

    /// The band-integrated reference cube into `dst` (`bands x height x width`, pattern
    /// order).
    pub fn reference(&self, cube: &[f32], width: usize, height: usize, dst: &mut [f32]) {
        let n = width * height;
        let nk = self.cube_bands;
        assert_eq!(cube.len(), n * nk, "cube size");
        assert_eq!(dst.len(), n * self.bands, "reference size");
        for (b, o) in dst.chunks_exact_mut(n).enumerate() {
            o.fill(0.0);
            for k in 0..nk {
                let w = self.weights[b * nk + k];
                if w == 0.0 {
                    continue;
                }
                for (o, &c) in o.iter_mut().zip(&cube[k * n..][..n]) {
                    *o += w * c;
                }
            }
        }
    }
}

/// The `q`-quantile (0..1) of the finite values, the nearest rank by a selection (NaN if
/// none).
pub fn quantile(values: &[f32], q: f64) -> f32 {
    let mut v: Vec<f32> = values.iter().copied().filter(|v| v.is_finite()).collect();
    if v.is_empty() {
        return f32::NAN;
    }
    let k = ((v.len() - 1) as f64 * q).round() as usize;
    *v.select_nth_unstable_by(k, f32::total_cmp).1
}

/// The 99th percentile of the finite values (0 if none).
pub fn percentile_99(values: &[f32]) -> f32 {
    let p = quantile(values, 0.99);
    if p.is_nan() {
        0.0
    } else {
        p
    }
}

/// Digital numbers: `round(v * scale)` clipped to `0..=maxval` (non-finite to 0).
pub fn to_dn(values: &[f32], scale: f64, maxval: u16) -> Vec<u16> {
    values
        .iter()
        .map(|&v| {
            let d = (v as f64 * scale).round();
            if d.is_finite() {
                d.clamp(0.0, maxval as f64) as u16
            } else {
                0
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use specfuse_core::sensor::{Band, FilterArea, Peak};

    /// A 2x1 toy sensor on 400-700 nm: band 0 a box 450-500 nm, band 1 a triangle
    /// 550-650 nm peaking at 600 nm.
    fn toy() -> SensorCalibration {
        let pts: Vec<f64> = (400..=700).map(|v| v as f64).collect();
        let band = |index, f: &dyn Fn(f64) -> f64, c| Band {
            index,
            selected: true,
            peaks: vec![Peak {
                order: 1,
                wavelength_nm: c,
                fwhm_nm: 50.0,
                qe: 0.5,
                contribution: 1.0,
            }],
            response: pts.iter().map(|&nm| f(nm)).collect(),
        };
        SensorCalibration {
            sensor_id: "TOY".into(),
            sensor_type: "toy".into(),
            width_px: 4,
            height_px: 2,
            pixel_pitch_um: 5.5,
            bit_depth: 10,
            full_well_capacity_e: 1e4,
            sample_points_nm: pts.clone(),
            filter_area: FilterArea {
                offset_x: 0,
                offset_y: 0,
                width: 4,
                height: 2,
            },
            pattern_width: 2,
            pattern_height: 1,
            spectral_range_nm: (400.0, 700.0),
            bands: vec![
                band(0, &|nm| if (450.0..=500.0).contains(&nm) { 1.0 } else { 0.0 }, 475.0),
                band(1, &|nm| (1.0 - (nm - 600.0).abs() / 50.0).max(0.0), 600.0),
            ],
            optical_components: vec![],
            correction_matrices: vec![],
        }
    }

    #[test]
    fn flat_and_linear_spectra_integrate_to_hand_computed_values() {
        let cal = toy();
        let wl = [400.0, 500.0, 600.0, 700.0];
        let bi = BandIntegrator::new(&cal, &wl, false).unwrap();
        for b in 0..2 {
            let s: f32 = bi.weights[b * 4..(b + 1) * 4].iter().sum();
            assert!((s - 1.0).abs() < 1e-6);
        }
        // A 4x2 cube: flat 0.5 spectrum everywhere -> constant 0.5 in both bands.
        let (w, h) = (4, 2);
        let flat = vec![0.5f32; 4 * w * h];
        let mut m = vec![0f32; w * h];
        bi.mosaic(&flat, w, h, &mut m);
        assert!(m.iter().all(|&v| (v - 0.5).abs() < 1e-6), "{m:?}");
        // R(nm) = nm / 1000, linear so exactly represented: band 0 (box 450-500) gives
        // its mean 0.475, band 1 (symmetric triangle at 600) gives 0.6.
        let mut ramp = vec![0f32; 4 * w * h];
        for (k, &nm) in wl.iter().enumerate() {
            ramp[k * w * h..(k + 1) * w * h].fill((nm / 1000.0) as f32);
        }
        bi.mosaic(&ramp, w, h, &mut m);
        for (i, &v) in m.iter().enumerate() {
            let want = if i % 2 == 0 { 0.475 } else { 0.6 };
            assert!((v - want).abs() < 2e-3, "pixel {i}: {v} vs {want}");
        }
        let mut r = vec![0f32; 2 * w * h];
        bi.reference(&ramp, w, h, &mut r);
        assert!(r[..w * h].iter().all(|&v| (v - 0.475).abs() < 2e-3));
        assert!(r[w * h..].iter().all(|&v| (v - 0.6).abs() < 2e-3));
        // Unsorted wavelengths give the same matrix, permuted.
        let bi2 = BandIntegrator::new(&cal, &[700.0, 400.0, 600.0, 500.0], false).unwrap();
        assert!((bi2.weights[3] - bi.weights[1]).abs() < 1e-7 && (bi2.weights[1] - bi.weights[0]).abs() < 1e-7);
    }

    #[test]
    fn uncovered_responses_are_a_clear_error() {
        let cal = toy();
        let e = BandIntegrator::new(&cal, &[400.0, 500.0, 580.0], false).unwrap_err();
        let s = e.to_string();
        assert!(
            s.contains("400.0-580.0 nm") && s.contains("band 1") && !s.contains("band 0"),
            "{s}"
        );
        assert!(BandIntegrator::new(&cal, &[400.0, 500.0, 580.0], true).is_ok());
        assert!(BandIntegrator::new(&cal, &[], false).is_err());
        assert!(BandIntegrator::new(&cal, &[500.0, 500.0], true).is_err());
        let (lo, hi) = energy_range(&cal, 0, ENERGY_FRACTION);
        assert!(
            (449.0..=451.0).contains(&lo) && (499.0..=501.0).contains(&hi),
            "{lo} {hi}"
        );
    }

    #[test]
    fn dn_conversion_and_percentile() {
        assert_eq!(to_dn(&[0.5, -0.1, 2.0, f32::NAN], 1000.0, 1023), vec![500, 0, 1023, 0]);
        let v: Vec<f32> = (0..1000).map(|i| i as f32).collect();
        assert!((percentile_99(&v) - 989.0).abs() < 1.5);
    }
}
