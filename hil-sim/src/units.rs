//! The emulated camera units, described by XIMEA calibration files like real ones.
//!
//! - VIS: the real xiSpec VIS3 unit of `shared/data/sensors` (its band responses times its
//!   measured band-pass), full 2048x1088 active area.
//! - NIR: an IMEC 5x5 unit built from the Tsagkatakis responses in `shared/data/spectra`,
//!   with a 675-975 nm band-pass (logistic edges, 3 nm, 95 % peak), on a 2048x1088 sensor
//!   whose mosaic area is 2045x1085 at offset (0, 3). Each band's listed peak is the
//!   maximum of its effective response (filter times band-pass) and its FWHM the width
//!   of that peak at half maximum. Its `hsi_reflectance` correction matrix is fitted by
//!   least squares ([`crate::correction_fit`]); it does not change the raw frames.

use std::path::Path;

use anyhow::{Context, Result};
use specfuse_core::sensor::{Band, FilterArea, OpticalComponent, Peak, SensorCalibration};

use crate::data::Table;
use crate::spectra::{grid_nm, Spectrum, GRID_LEN};

pub const VIS_SENSOR_FILE: &str = "sensors/ximea-xispec-vis3-CMV2K-SSM4x4-460_600-15.7.20.6.xml";

/// The VIS unit: the real calibration file, unchanged.
pub fn vis_unit(data: &Path) -> Result<SensorCalibration> {
    let path = data.join(VIS_SENSOR_FILE);
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    SensorCalibration::from_xml(&text).with_context(|| path.display().to_string())
}

fn logistic(z: f64) -> f64 {
    1.0 / (1.0 + (-z).exp())
}

/// The NIR band-pass transmission at `nm`.
pub fn nir_bandpass(nm: f64) -> f64 {
    0.95 * logistic((nm - 675.0) / 3.0) * logistic((975.0 - nm) / 3.0)
}

/// The NIR 5x5 unit built from the IMEC responses.
pub fn nir_unit(data: &Path) -> Result<SensorCalibration> {
    let path = data.join("spectra/imec_5x5_filter_responses_tsagkatakis.csv");
    let t = Table::read(&path)?;
    if t.columns.len() != 26 {
        anyhow::bail!(
            "{}: expected wavelength + 25 band columns, found {}",
            path.display(),
            t.columns.len()
        );
    }
    let sample_points: Vec<f64> = (0..GRID_LEN).map(grid_nm).collect();
    let mut bands = Vec::new();
    for b in 0..25 {
        let (xs, ys) = t.xy(0, b + 1);
        // The table is in percent-like units; scale to a QE-like fraction.
        let response: Vec<f64> = sample_points
            .iter()
            .map(|&nm| specfuse_core::sensor::interp(&xs, &ys, nm) * 0.0025)
            .collect();
        let eff: Vec<f64> = sample_points
            .iter()
            .zip(&response)
            .map(|(&nm, r)| r * nir_bandpass(nm))
            .collect();
        let (imax, &emax) = eff.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).unwrap();
        let half = emax / 2.0;
        let mut lo = imax as f64;
        let mut i = imax;
        while i > 0 && eff[i] > half {
            i -= 1;
        }
        if i < imax {
            lo = i as f64 + (half - eff[i]) / (eff[i + 1] - eff[i]);
        }
        let mut hi = imax as f64;
        let mut j = imax;
        while j + 1 < GRID_LEN && eff[j] > half {
            j += 1;
        }
        if j > imax {
            hi = j as f64 - (half - eff[j]) / (eff[j - 1] - eff[j]);
        }
        let fwhm = (hi - lo).max(1.0);
        let total: f64 = eff.iter().sum();
        let near: f64 = eff
            .iter()
            .enumerate()
            .filter(|(k, _)| (*k as f64 - imax as f64).abs() <= fwhm)
            .map(|(_, v)| v)
            .sum();
        bands.push(Band {
            index: b,
            selected: true,
            peaks: vec![Peak {
                order: 1,
                wavelength_nm: grid_nm(imax),
                fwhm_nm: fwhm,
                qe: emax,
                contribution: near / total.max(1e-12),
            }],
            response,
        });
    }
    let bp_points: Vec<f64> = (0..1601).map(|i| 300.0 + 0.5 * i as f64).collect();
    let bp: Vec<f64> = bp_points.iter().map(|&nm| nir_bandpass(nm)).collect();
    let cal = SensorCalibration {
        sensor_id: "SIM-NIR5x5-0001".into(),
        sensor_type: "CMV2K".into(),
        width_px: 2048,
        height_px: 1088,
        pixel_pitch_um: 5.5,
        bit_depth: 10,
        full_well_capacity_e: 12823.0,
        sample_points_nm: sample_points,
        filter_area: FilterArea {
            offset_x: 0,
            offset_y: 3,
            width: 2045,
            height: 1085,
        },
        pattern_width: 5,
        pattern_height: 5,
        spectral_range_nm: (675.0, 975.0),
        bands,
        optical_components: vec![OpticalComponent {
            kind: "bandpass_filter".into(),
            tag: "filter_bp_675-975_sim".into(),
            description: "simulated band-pass 675-975 nm, logistic edges (3 nm), 95 % peak".into(),
            sample_points_nm: bp_points,
            response: bp,
        }],
        correction_matrices: vec![],
    };
    let m = crate::correction_fit::reflectance_matrix(&cal, data).context("fitting the NIR correction matrix")?;
    let mut cal = cal;
    cal.correction_matrices.push(m);
    cal.validate().context("built NIR unit")?;
    Ok(cal)
}

/// Every band's full response (filter times optics) on the simulator grid.
pub fn band_responses(cal: &SensorCalibration) -> Vec<Spectrum> {
    (0..cal.pattern_len())
        .map(|b| (0..GRID_LEN).map(|i| cal.full_response(b, grid_nm(i))).collect())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nir_unit_peaks_lie_in_the_passband_and_roundtrip_as_xml() {
        let data = crate::data::locate(None).unwrap();
        let nir = nir_unit(&data).unwrap();
        let centres: Vec<f64> = nir.band_centres().iter().map(|c| c.0).collect();
        assert!(centres.iter().all(|&c| (675.0..=975.0).contains(&c)), "{centres:?}");
        let mut sorted = centres.clone();
        sorted.sort_by(f64::total_cmp);
        assert!(sorted.windows(2).all(|w| w[1] > w[0]), "band centres must be distinct");
        let back = SensorCalibration::from_xml(&nir.to_xml()).unwrap();
        assert_eq!(back.filter_area, nir.filter_area);
        assert_eq!(back.band_centres().len(), 25);
        let vis = vis_unit(&data).unwrap();
        assert_eq!(vis.pattern_len(), 16);
    }
}
