//! Spectral correction: a unit's correction matrix (`hsi_reflectance`, XIMEA
//! `sensor_calibration`) applied after demosaicing, giving reflectance at the matrix's
//! virtual bands, and the pieces to fit and score such matrices.
//!
//! - [`Correction`]: virtual band `v = sum_b c[v][b] x band_b`, `b` in pattern order (as
//!   the file lists the coefficients); virtual bands sorted by wavelength. NaN in any band
//!   a virtual band uses (non-zero coefficient) gives NaN.
//! - [`GaussianBands`]: the reference for corrected output, a spectrum smoothed by a unit
//!   area Gaussian of each virtual band's FWHM at its wavelength
//!   (`sigma = FWHM / (2 sqrt(2 ln 2))`), the spectrum taken as linear between its
//!   sample wavelengths and held at its end values, integrated on a 0.5 nm grid over
//!   `centre +- 4 sigma`. A fixed matrix per (bands, wavelengths), like
//!   `hil_sim::mosaic::BandIntegrator`.
//! - [`fit_correction`]: the least-squares fit by which such matrices are made: given the
//!   band values of a training set of spectra and their Gaussian-smoothed truth, each
//!   virtual band's coefficients minimise `sum_n (sum_b V[n][b] c[b] - T[n])^2 +
//!   ridge x ||c||^2` (normal equations, Cholesky).

use crate::sensor::{CorrectionMatrix, VirtualBand};

/// Integration step of [`GaussianBands`], nanometres.
pub const GAUSS_STEP_NM: f64 = 0.5;
/// Half-width of the Gaussian window, in sigmas.
pub const GAUSS_HALF_WIDTH_SIGMA: f64 = 4.0;

/// A correction matrix that cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum CorrectionError {
    #[error("correction matrix {name:?}: virtual band at {wavelength_nm} nm has {got} coefficients, the mosaic has {bands} bands")]
    Coefficients {
        name: String,
        wavelength_nm: f64,
        got: usize,
        bands: usize,
    },
    #[error("correction matrix {0:?} has no virtual bands")]
    Empty(String),
    #[error("no correction matrix named {wanted:?} (the file has: {have})")]
    Missing { wanted: String, have: String },
    #[error("least-squares fit: {0}")]
    Fit(String),
}

/// Finds a unit's matrix by name (`hsi_reflectance`, `hsi_irradiance`).
pub fn find_matrix<'a>(matrices: &'a [CorrectionMatrix], name: &str) -> Result<&'a CorrectionMatrix, CorrectionError> {
    matrices
        .iter()
        .find(|m| m.name == name)
        .ok_or_else(|| CorrectionError::Missing {
            wanted: name.to_string(),
            have: if matrices.is_empty() {
                "none".into()
            } else {
                matrices.iter().map(|m| m.name.as_str()).collect::<Vec<_>>().join(", ")
            },
        })
}

/// A correction matrix ready to apply: virtual bands sorted by wavelength.
#[derive(Clone, Debug)]
pub struct Correction {
    /// Mosaic (input) bands.
    pub bands: usize,
    /// `(wavelength_nm, fwhm_nm)` of each output band, ascending wavelength.
    pub virtual_bands: Vec<(f64, f64)>,
    /// `coefficients[v * bands + b]`.
    pub coefficients: Vec<f32>,
}

impl Correction {
    /// Checks the matrix against a mosaic of `bands` bands.
    pub fn new(m: &CorrectionMatrix, bands: usize) -> Result<Self, CorrectionError> {
        if m.virtual_bands.is_empty() {
            return Err(CorrectionError::Empty(m.name.clone()));
        }
        if let Some(vb) = m.virtual_bands.iter().find(|vb| vb.coefficients.len() != bands) {
            return Err(CorrectionError::Coefficients {
                name: m.name.clone(),
                wavelength_nm: vb.wavelength_nm,
                got: vb.coefficients.len(),
                bands,
            });
        }
        let mut order: Vec<&VirtualBand> = m.virtual_bands.iter().collect();
        order.sort_by(|a, b| a.wavelength_nm.total_cmp(&b.wavelength_nm));
        Ok(Correction {
            bands,
            virtual_bands: order.iter().map(|vb| (vb.wavelength_nm, vb.fwhm_nm)).collect(),
            coefficients: order
                .iter()
                .flat_map(|vb| vb.coefficients.iter().map(|&c| c as f32))
                .collect(),
        })
    }

    /// Output bands.
    pub fn len(&self) -> usize {
        self.virtual_bands.len()
    }

    pub fn is_empty(&self) -> bool {
        self.virtual_bands.is_empty()
    }

    /// `dst` (`len() x n`, BSQ, wavelength order) from `src` (`bands x n`, BSQ, pattern
    /// order), `n` pixels.
    pub fn apply(&self, src: &[f32], n: usize, dst: &mut [f32]) {
        assert_eq!(src.len(), self.bands * n, "input cube size");
        assert_eq!(dst.len(), self.len() * n, "output cube size");
        for (v, o) in dst.chunks_exact_mut(n.max(1)).enumerate().take(self.len()) {
            o.fill(0.0);
            for b in 0..self.bands {
                let c = self.coefficients[v * self.bands + b];
                if c == 0.0 {
                    continue;
                }
                for (o, &s) in o.iter_mut().zip(&src[b * n..(b + 1) * n]) {
                    *o += c * s;
                }
            }
        }
    }
}

/// `sigma` of a Gaussian of full width at half maximum `fwhm`.
pub fn fwhm_to_sigma(fwhm: f64) -> f64 {
    fwhm / (2.0 * (2.0 * std::f64::consts::LN_2).sqrt())
}

/// Gaussian smoothing of spectra sampled at fixed wavelengths (see the module docs).
#[derive(Clone, Debug)]
pub struct GaussianBands {
    /// Output bands (rows).
    pub bands: usize,
    /// Input samples (columns), in the given wavelength order.
    pub samples: usize,
    /// `weights[v * samples + k]`; every row sums to 1.
    pub weights: Vec<f32>,
}

impl GaussianBands {
    /// `centres`: `(wavelength_nm, fwhm_nm)`; `wavelengths`: the spectra's sample points
    /// (any order, distinct, finite; at least one).
    pub fn new(centres: &[(f64, f64)], wavelengths: &[f64]) -> Self {
        assert!(!wavelengths.is_empty(), "no wavelengths");
        let mut order: Vec<usize> = (0..wavelengths.len()).collect();
        order.sort_by(|&a, &b| wavelengths[a].total_cmp(&wavelengths[b]));
        let sorted: Vec<f64> = order.iter().map(|&k| wavelengths[k]).collect();
        let nk = wavelengths.len();
        let mut weights = vec![0f32; centres.len() * nk];
        for (v, &(c, fwhm)) in centres.iter().enumerate() {
            let sigma = fwhm_to_sigma(fwhm.max(1e-3));
            let half = GAUSS_HALF_WIDTH_SIGMA * sigma;
            let steps = (2.0 * half / GAUSS_STEP_NM).ceil().max(1.0) as usize;
            let mut row = vec![0f64; nk];
            let mut total = 0.0;
            for s in 0..=steps {
                let nm = c - half + 2.0 * half * s as f64 / steps as f64;
                let g = (-0.5 * ((nm - c) / sigma).powi(2)).exp();
                total += g;
                let i = sorted.partition_point(|&w| w <= nm);
                if i == 0 {
                    row[order[0]] += g;
                } else if i == sorted.len() {
                    row[order[nk - 1]] += g;
                } else {
                    let t = (nm - sorted[i - 1]) / (sorted[i] - sorted[i - 1]);
                    row[order[i - 1]] += g * (1.0 - t);
                    row[order[i]] += g * t;
                }
            }
            for (w, r) in weights[v * nk..(v + 1) * nk].iter_mut().zip(&row) {
                *w = (r / total) as f32;
            }
        }
        GaussianBands {
            bands: centres.len(),
            samples: nk,
            weights,
        }
    }

    /// One spectrum (`samples` values) to `bands` values.
    pub fn spectrum(&self, s: &[f64]) -> Vec<f64> {
        assert_eq!(s.len(), self.samples);
        self.weights
            .chunks_exact(self.samples)
            .map(|w| w.iter().zip(s).map(|(&w, &s)| w as f64 * s).sum())
            .collect()
    }

    /// A BSQ cube (`samples x n`) to `dst` (`bands x n`).
    pub fn apply(&self, cube: &[f32], n: usize, dst: &mut [f32]) {
        assert_eq!(cube.len(), self.samples * n, "cube size");
        assert_eq!(dst.len(), self.bands * n, "output size");
        for (v, o) in dst.chunks_exact_mut(n.max(1)).enumerate().take(self.bands) {
            o.fill(0.0);
            for k in 0..self.samples {
                let w = self.weights[v * self.samples + k];
                if w == 0.0 {
                    continue;
                }
                for (o, &c) in o.iter_mut().zip(&cube[k * n..(k + 1) * n]) {
                    *o += w * c;
                }
            }
        }
    }
}

/// Least-squares correction coefficients (see the module docs). `band_values[n]`: the
/// `B` band values of training spectrum `n` (pattern order); `truth[n]`: its `V` target
/// values (one per virtual band). Returns `V` rows of `B` coefficients. `ridge` is
/// relative to the mean diagonal of `V^T V`.
pub fn fit_correction(
    band_values: &[Vec<f64>],
    truth: &[Vec<f64>],
    ridge: f64,
) -> Result<Vec<Vec<f64>>, CorrectionError> {
    let n = band_values.len();
    if n == 0 || truth.len() != n {
        return Err(CorrectionError::Fit(format!(
            "{n} band-value rows against {} truth rows",
            truth.len()
        )));
    }
    let b = band_values[0].len();
    let v = truth[0].len();
    if band_values.iter().any(|r| r.len() != b) || truth.iter().any(|r| r.len() != v) {
        return Err(CorrectionError::Fit("ragged rows".into()));
    }
    let a = nalgebra::DMatrix::from_fn(n, b, |i, j| band_values[i][j]);
    let t = nalgebra::DMatrix::from_fn(n, v, |i, j| truth[i][j]);
    let mut ata = a.transpose() * &a;
    let mean_diag = (0..b).map(|i| ata[(i, i)]).sum::<f64>() / b as f64;
    for i in 0..b {
        ata[(i, i)] += ridge * mean_diag;
    }
    let atb = a.transpose() * t;
    let chol = nalgebra::Cholesky::new(ata)
        .ok_or_else(|| CorrectionError::Fit("normal equations are singular (too few or collinear spectra)".into()))?;
    let c = chol.solve(&atb); // b x v
    Ok((0..v).map(|vi| (0..b).map(|bi| c[(bi, vi)]).collect()).collect())
}

/// Root-mean-square difference over the pairs where both are finite (NaN if none).
pub fn rmse(test: &[f32], reference: &[f32]) -> f64 {
    assert_eq!(test.len(), reference.len());
    let (mut s, mut k) = (0.0f64, 0usize);
    for (&a, &r) in test.iter().zip(reference) {
        if a.is_finite() && r.is_finite() {
            s += (a as f64 - r as f64).powi(2);
            k += 1;
        }
    }
    if k == 0 {
        f64::NAN
    } else {
        (s / k as f64).sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn matrix(rows: &[(f64, &[f64])]) -> CorrectionMatrix {
        CorrectionMatrix {
            name: "hsi_reflectance".into(),
            algorithm: "test".into(),
            virtual_bands: rows
                .iter()
                .map(|(wl, c)| VirtualBand {
                    wavelength_nm: *wl,
                    fwhm_nm: 10.0,
                    coefficients: c.to_vec(),
                })
                .collect(),
        }
    }

    #[test]
    fn apply_hand_computed_and_sorted_by_wavelength() {
        // Virtual bands listed 600 nm first; output sorted: 500 nm = 2 b0 - b1, 600 nm = b1 + 0.5 b2.
        let m = matrix(&[(600.0, &[0.0, 1.0, 0.5]), (500.0, &[2.0, -1.0, 0.0])]);
        let c = Correction::new(&m, 3).unwrap();
        assert_eq!(c.virtual_bands[0].0, 500.0);
        // Two pixels: (1, 2, 4) and (0.5, 0.25, NaN).
        let src = [1.0, 0.5, 2.0, 0.25, 4.0, f32::NAN];
        let mut dst = [0f32; 4];
        c.apply(&src, 2, &mut dst);
        assert_eq!(dst[0], 0.0); // 2 - 2
        assert_eq!(dst[1], 0.75); // 1 - 0.25; band 2 has coefficient 0 there
        assert_eq!(dst[2], 4.0); // 2 + 2
        assert!(dst[3].is_nan());
        let bad = Correction::new(&m, 4).unwrap_err();
        assert!(bad.to_string().contains("has 3 coefficients"), "{bad}");
        assert!(find_matrix(&[m], "hsi_irradiance")
            .unwrap_err()
            .to_string()
            .contains("hsi_reflectance"));
    }

    #[test]
    fn gaussian_of_linear_and_flat_spectra() {
        // Symmetric Gaussian: a linear spectrum gives its value at the centre; rows sum to 1.
        let wl: Vec<f64> = (0..=60).map(|k| 400.0 + 10.0 * k as f64).collect();
        let g = GaussianBands::new(&[(555.0, 20.0), (800.0, 7.0)], &wl);
        for r in g.weights.chunks_exact(wl.len()) {
            assert!((r.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        }
        let lin: Vec<f64> = wl.iter().map(|w| w / 1000.0).collect();
        let v = g.spectrum(&lin);
        assert!((v[0] - 0.555).abs() < 1e-6 && (v[1] - 0.8).abs() < 1e-6, "{v:?}");
        // A narrow Gaussian at a sample point of a coarse grid weights mostly that point.
        let g = GaussianBands::new(&[(500.0, 2.0)], &wl);
        assert!(g.weights[10] > 0.85);
        assert!((fwhm_to_sigma(2.354_820_045) - 1.0).abs() < 1e-9);
    }

    #[test]
    fn fit_recovers_an_exact_linear_map() {
        // Truth = M x bands for a known M: the fit returns M (tiny ridge).
        let m = [[1.5, -0.5], [0.25, 1.0]];
        let vals: Vec<Vec<f64>> = (0..10)
            .map(|i| vec![i as f64 * 0.1, (i * i % 7) as f64 * 0.1])
            .collect();
        let truth: Vec<Vec<f64>> = vals
            .iter()
            .map(|v| m.iter().map(|r| r[0] * v[0] + r[1] * v[1]).collect())
            .collect();
        let c = fit_correction(&vals, &truth, 1e-12).unwrap();
        for (cr, mr) in c.iter().zip(&m) {
            for (a, b) in cr.iter().zip(mr) {
                assert!((a - b).abs() < 1e-6, "{c:?}");
            }
        }
        assert!(fit_correction(&[vec![1.0, 1.0]], &[vec![1.0]], 0.0).is_err());
        assert!((rmse(&[1.0, 2.0, f32::NAN], &[1.0, 4.0, 0.0]) - 2f64.sqrt()).abs() < 1e-12);
    }
}
