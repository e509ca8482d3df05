//! Spectra on the simulator's grid (400-1000 nm, 1 nm): illuminants, measured
//! ColorChecker reflectances and a physical tissue reflectance model.

use std::path::Path;

use anyhow::{Context, Result};
use specfuse_core::sensor::interp;

use crate::data::Table;

pub const GRID_START_NM: f64 = 400.0;
pub const GRID_LEN: usize = 601;

/// Wavelength of grid sample `i`.
#[inline]
pub fn grid_nm(i: usize) -> f64 {
    GRID_START_NM + i as f64
}

/// A spectrum sampled on the grid.
pub type Spectrum = Vec<f64>;

/// Resamples `(xs, ys)` onto the grid by linear interpolation.
pub fn on_grid(xs: &[f64], ys: &[f64]) -> Spectrum {
    (0..GRID_LEN).map(|i| interp(xs, ys, grid_nm(i))).collect()
}

/// Planck's law, relative spectral radiance of a blackbody at `kelvin` (normalised to 1
/// at 560 nm).
pub fn blackbody(kelvin: f64) -> Spectrum {
    let planck = |nm: f64| {
        let l = nm * 1e-9;
        let c2 = 1.438_776_877e-2; // h c / k, m K
        1.0 / (l.powi(5) * ((c2 / (l * kelvin)).exp() - 1.0))
    };
    let r = planck(560.0);
    (0..GRID_LEN).map(|i| planck(grid_nm(i)) / r).collect()
}

/// The ColorChecker Classic patch names in chart order (row by row, from "dark skin").
pub const COLORCHECKER_PATCHES: [&str; 24] = [
    "dark skin",
    "light skin",
    "blue sky",
    "foliage",
    "blue flower",
    "bluish green",
    "orange",
    "purplish blue",
    "moderate red",
    "purple",
    "yellow green",
    "orange yellow",
    "blue",
    "green",
    "red",
    "yellow",
    "magenta",
    "cyan",
    "white 9.5 (.05 D)",
    "neutral 8 (.23 D)",
    "neutral 6.5 (.44 D)",
    "neutral 5 (.70 D)",
    "neutral 3.5 (1.05 D)",
    "black 2 (1.5 D)",
];

/// The 24 measured patch reflectances (Llanos, ASD spectrometer) in chart order.
pub fn colorchecker(data: &Path) -> Result<Vec<Spectrum>> {
    let path = data.join("spectra/reflectance_colorchecker_llanos_350_2500nm.csv");
    let t = Table::read(&path)?;
    let x = 0;
    COLORCHECKER_PATCHES
        .iter()
        .map(|name| {
            let c = t.col(name).with_context(|| path.display().to_string())?;
            let (xs, ys) = t.xy(x, c);
            Ok(on_grid(&xs, &ys))
        })
        .collect()
}

/// Absorption and scattering spectra of tissue constituents, per cm.
pub struct Chromophores {
    /// mu_a of whole blood (150 g/L haemoglobin), fully oxygenated / deoxygenated.
    pub blood_hbo2: Spectrum,
    pub blood_hb: Spectrum,
    pub water: Spectrum,
    pub fat: Spectrum,
    /// mu_a of melanosomes (Jacques 2013: 519 (lambda / 500 nm)^-3 per cm).
    pub melanosome: Spectrum,
}

impl Chromophores {
    pub fn load(data: &Path) -> Result<Self> {
        let hb = Table::read(&data.join("spectra/hemoglobin_molar_extinction_prahl.csv"))?;
        // mu_a = ln(10) * epsilon [cm^-1 / M] * C [M]; whole blood 150 g/L / 64500 g/mol.
        let conc = 150.0 / 64_500.0;
        let k = std::f64::consts::LN_10 * conc;
        let (x, y) = hb.xy(0, 1);
        let blood_hbo2 = on_grid(&x, &y.iter().map(|v| v * k).collect::<Vec<_>>());
        let (x, y) = hb.xy(0, 2);
        let blood_hb = on_grid(&x, &y.iter().map(|v| v * k).collect::<Vec<_>>());
        let w = Table::read(&data.join("spectra/water_absorption_segelstein1981.csv"))?;
        let (x, y) = w.xy(0, 1);
        let water = on_grid(&x, &y);
        let f = Table::read(&data.join("spectra/fat_absorption_vanveen2004.csv"))?;
        let (x, y) = f.xy(0, 1);
        let fat = on_grid(&x, &y.iter().map(|v| v / 100.0).collect::<Vec<_>>());
        let melanosome = (0..GRID_LEN).map(|i| 519.0 * (grid_nm(i) / 500.0).powi(-3)).collect();
        Ok(Chromophores {
            blood_hbo2,
            blood_hb,
            water,
            fat,
            melanosome,
        })
    }
}

/// Composition of a tissue point.
#[derive(Clone, Copy, Debug)]
pub struct Tissue {
    /// Blood volume fraction.
    pub blood: f64,
    /// Oxygen saturation of the blood (0..1).
    pub sto2: f64,
    pub water: f64,
    pub fat: f64,
    pub melanin: f64,
    /// Reduced scattering at 500 nm (per cm) and its power-law exponent.
    pub mus500: f64,
    pub mus_power: f64,
}

/// Diffuse reflectance of a semi-infinite turbid medium (diffusion theory, Farrell et al.
/// 1992, total reflectance with an index-mismatch factor A for n = 1.4).
pub fn tissue_reflectance(c: &Chromophores, t: &Tissue) -> Spectrum {
    let a_mismatch = 2.95;
    (0..GRID_LEN)
        .map(|i| {
            let nm = grid_nm(i);
            let mua = t.blood * (t.sto2 * c.blood_hbo2[i] + (1.0 - t.sto2) * c.blood_hb[i])
                + t.water * c.water[i]
                + t.fat * c.fat[i]
                + t.melanin * c.melanosome[i];
            let mus = t.mus500 * (nm / 500.0).powf(-t.mus_power);
            let albedo = mus / (mus + mua.max(1e-9));
            let s = (3.0 * (1.0 - albedo)).sqrt();
            0.5 * albedo * (-s).exp() * (1.0 + (-(4.0 / 3.0) * a_mismatch * s).exp())
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data() -> std::path::PathBuf {
        crate::data::locate(None).expect("shared data")
    }

    #[test]
    fn blackbody_3000k_rises_into_the_nir() {
        let b = blackbody(3000.0);
        assert!((b[160] - 1.0).abs() < 1e-12);
        assert!(b[0] < b[300] && b[300] < b[560], "3000 K peaks near 966 nm");
    }

    #[test]
    fn colorchecker_spectra_match_known_shapes() {
        let cc = colorchecker(&data()).unwrap();
        assert_eq!(cc.len(), 24);
        // White patch ~0.9 flat, black ~0.03 in the visible; red patch high above 620 nm.
        assert!(cc[18][150] > 0.8 && cc[23][150] < 0.06);
        assert!(cc[14][250] > 3.0 * cc[14][100]);
    }

    #[test]
    fn tissue_model_shows_haemoglobin_and_oxygenation() {
        let c = Chromophores::load(&data()).unwrap();
        let base = Tissue {
            blood: 0.03,
            sto2: 0.8,
            water: 0.7,
            fat: 0.1,
            melanin: 0.002,
            mus500: 20.0,
            mus_power: 1.3,
        };
        let r = tissue_reflectance(&c, &base);
        // Haemoglobin's Q bands (542, 576 nm) make a dip against 650-700 nm.
        assert!(r[176] < 0.6 * r[300], "576 nm {} vs 700 nm {}", r[176], r[300]);
        // Deoxygenated blood absorbs more at 760 nm than oxygenated.
        let deox = tissue_reflectance(&c, &Tissue { sto2: 0.2, ..base });
        assert!(deox[360] < r[360]);
        assert!(r.iter().all(|&v| v > 0.0 && v < 1.0));
    }
}
