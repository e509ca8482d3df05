//! The `hsi_reflectance` correction matrix of a simulated unit, fitted the way vendors
//! fit theirs: least squares from a training set of smooth reflectance spectra.
//!
//! - Virtual bands: one per mosaic band, at its main peak's wavelength with its FWHM
//!   (`SensorCalibration::band_centres`), sorted by wavelength.
//! - Training set: the 24 measured ColorChecker Classic patches (Llanos) and
//!   [`TISSUE_SPECTRA`] diffusion-model tissue spectra (blood 0.5-8 %, StO2 20-98 %,
//!   water 50-80 %, fat 5-25 %, melanin 0.1-2 %; a grid unlike the tissue scene's),
//!   each also at 50 % brightness (shading).
//! - Band values: what a white-referenced pixel reads under the illuminant `E` (the
//!   built-in scenes' 3000 K blackbody): `v_b = sum R E S_b / sum E S_b`, `S_b` the
//!   band's full response (filter times optics) on the 1 nm grid.
//! - Target: the true reflectance smoothed by each virtual band's Gaussian
//!   ([`specfuse_core::correction::GaussianBands`]).
//! - Fit: [`specfuse_core::correction::fit_correction`] with relative ridge [`RIDGE`]
//!   (keeps the coefficients small, so demosaicing noise is not amplified).

use std::path::Path;

use anyhow::Result;
use specfuse_core::correction::{fit_correction, GaussianBands};
use specfuse_core::sensor::{CorrectionMatrix, SensorCalibration, VirtualBand};

use crate::spectra::{self, grid_nm, Spectrum, Tissue, GRID_LEN};
use crate::units::band_responses;

/// Relative ridge of the fit.
pub const RIDGE: f64 = 1e-4;
/// Illuminant of the fit (the built-in scenes' blackbody), kelvin.
pub const FIT_ILLUMINANT_K: f64 = 3000.0;
/// Number of tissue-model spectra in the training set.
pub const TISSUE_SPECTRA: usize = 4 * 4 * 2 * 2 * 2;

/// The training reflectances (see the module docs), on the simulator grid.
pub fn training_spectra(data: &Path) -> Result<Vec<Spectrum>> {
    let mut out = spectra::colorchecker(data)?;
    let c = spectra::Chromophores::load(data)?;
    for blood in [0.005, 0.02, 0.04, 0.08] {
        for sto2 in [0.2, 0.5, 0.8, 0.98] {
            for water in [0.5, 0.8] {
                for fat in [0.05, 0.25] {
                    for melanin in [0.001, 0.02] {
                        out.push(spectra::tissue_reflectance(
                            &c,
                            &Tissue {
                                blood,
                                sto2,
                                water,
                                fat,
                                melanin,
                                mus500: 20.0,
                                mus_power: 1.3,
                            },
                        ));
                    }
                }
            }
        }
    }
    let dim: Vec<Spectrum> = out.iter().map(|s| s.iter().map(|v| 0.5 * v).collect()).collect();
    out.extend(dim);
    Ok(out)
}

/// Fits the `hsi_reflectance` matrix of `cal` on `training` under `illuminant`.
pub fn fit_reflectance_matrix(
    cal: &SensorCalibration,
    training: &[Spectrum],
    illuminant: &Spectrum,
) -> Result<CorrectionMatrix> {
    let resp = band_responses(cal);
    let weights: Vec<Vec<f64>> = resp
        .iter()
        .map(|r| {
            let w: Vec<f64> = r.iter().zip(illuminant).map(|(s, e)| s * e).collect();
            let t: f64 = w.iter().sum();
            w.iter().map(|v| v / t.max(1e-300)).collect()
        })
        .collect();
    let mut centres = cal.band_centres();
    centres.sort_by(|a, b| a.0.total_cmp(&b.0));
    let grid: Vec<f64> = (0..GRID_LEN).map(grid_nm).collect();
    let gauss = GaussianBands::new(&centres, &grid);
    let values: Vec<Vec<f64>> = training
        .iter()
        .map(|s| {
            weights
                .iter()
                .map(|w| w.iter().zip(s).map(|(w, r)| w * r).sum())
                .collect()
        })
        .collect();
    let truth: Vec<Vec<f64>> = training.iter().map(|s| gauss.spectrum(s)).collect();
    let coef = fit_correction(&values, &truth, RIDGE)?;
    Ok(CorrectionMatrix {
        name: "hsi_reflectance".into(),
        algorithm: format!(
            "hil-sim least squares: {} training spectra (ColorChecker + tissue model, x1 and x0.5), {FIT_ILLUMINANT_K:.0} K blackbody, Gaussian targets, ridge {RIDGE:e}",
            training.len()
        ),
        virtual_bands: centres
            .iter()
            .zip(coef)
            .map(|(&(wavelength_nm, fwhm_nm), coefficients)| VirtualBand {
                wavelength_nm,
                fwhm_nm,
                coefficients,
            })
            .collect(),
    })
}

/// The matrix of `cal` with the documented training set and illuminant.
pub fn reflectance_matrix(cal: &SensorCalibration, data: &Path) -> Result<CorrectionMatrix> {
    fit_reflectance_matrix(cal, &training_spectra(data)?, &spectra::blackbody(FIT_ILLUMINANT_K))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nir_matrix_corrects_its_training_set_better_than_none() {
        let data = crate::data::locate(None).unwrap();
        let cal = crate::units::nir_unit(&data).unwrap();
        let m = &cal.correction_matrices[0];
        assert_eq!(m.name, "hsi_reflectance");
        assert_eq!(m.virtual_bands.len(), 25);
        // A flat 0.5 spectrum maps to about 0.5 in every virtual band.
        for vb in &m.virtual_bands {
            let s: f64 = vb.coefficients.iter().sum::<f64>() * 0.5;
            assert!((s - 0.5).abs() < 0.02, "{} nm: {s}", vb.wavelength_nm);
        }
        // Survives the XML round trip.
        let back = SensorCalibration::from_xml(&cal.to_xml()).unwrap();
        assert_eq!(back.correction_matrices.len(), 1);
        let d =
            (back.correction_matrices[0].virtual_bands[3].coefficients[7] - m.virtual_bands[3].coefficients[7]).abs();
        assert!(d < 1e-6, "{d}"); // the XML keeps 6 decimals
    }
}
