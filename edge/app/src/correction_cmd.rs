//! Spectral correction on the command line: `specfuse-edge demosaic --correct` (write the
//! virtual bands) and `specfuse-edge eval correction` (spectral error against the
//! Gaussian-smoothed truth, with and without the unit's correction matrix).

use std::path::Path;

use anyhow::{bail, Context, Result};
use hil_sim::mosaic_io::{integrator, read_cube, read_sensor};
use specfuse_core::correction::{find_matrix, rmse, Correction, GaussianBands};
use specfuse_core::demosaic::{DemosaicMethod, Demosaicer};
use specfuse_core::image::Cube;
use specfuse_core::metrics;
use specfuse_core::sensor::SensorCalibration;
use specfuse_proto::files::{write_envi, EnviHeader};

/// The named matrix of `cal`, checked against its mosaic.
pub fn correction_of(cal: &SensorCalibration, sensor: &Path, matrix: &str) -> Result<Correction> {
    let m =
        find_matrix(&cal.correction_matrices, matrix).with_context(|| format!("sensor file {}", sensor.display()))?;
    Correction::new(m, cal.pattern_len()).with_context(|| format!("sensor file {}", sensor.display()))
}

/// Applies `c` to a demosaicked cube (pattern order) and writes the virtual bands
/// (ascending wavelength) as ENVI float32 BSQ.
pub fn write_corrected(
    out: &Path,
    c: &Correction,
    width: usize,
    height: usize,
    pattern_order: &[f32],
    description: String,
) -> Result<()> {
    let n = width * height;
    let mut data = vec![0f32; c.len() * n];
    c.apply(pattern_order, n, &mut data);
    let header = EnviHeader {
        samples: width,
        lines: height,
        bands: c.len(),
        wavelength: c.virtual_bands.iter().map(|v| v.0).collect(),
        fwhm: c.virtual_bands.iter().map(|v| v.1).collect(),
        description,
        band_names: c
            .virtual_bands
            .iter()
            .map(|v| format!("virtual band {:.1} nm", v.0))
            .collect(),
    };
    write_envi(out, &header, &data).with_context(|| format!("writing {}", out.display()))
}

/// Spectral angle and RMSE of one cube against one truth.
struct Score {
    sam: f64,
    rmse: f64,
}

fn score(test: &[f32], truth: &[f32], w: usize, h: usize, bands: usize) -> Score {
    let mk = |d: &[f32]| Cube {
        width: w,
        height: h,
        bands,
        data: d.to_vec(),
    };
    Score {
        sam: metrics::sam_deg(&mk(test), &mk(truth)),
        rmse: rmse(test, truth),
    }
}

/// `specfuse-edge eval correction`.
pub fn eval_correction(
    cube_path: &Path,
    sensor: &Path,
    matrix: &str,
    methods: &[DemosaicMethod],
    allow_partial: bool,
) -> Result<()> {
    let cal = read_sensor(sensor)?;
    let corr = correction_of(&cal, sensor, matrix)?;
    let cube = read_cube(cube_path)?;
    let bi = integrator(&cal, sensor, &cube, cube_path, allow_partial)?;
    let (w, h, pw, ph) = (cube.width, cube.height, cal.pattern_width, cal.pattern_height);
    if w < pw || h < ph {
        bail!("{}: {w}x{h} is smaller than the mosaic pattern", cube_path.display());
    }
    let n = w * h;
    let bands = cal.pattern_len();
    // Truth without correction: each band's nominal (main peak) centre and FWHM, pattern
    // order; with: each virtual band's.
    let plain_truth_bands = GaussianBands::new(&cal.band_centres(), &cube.wavelengths);
    let virt_truth_bands = GaussianBands::new(&corr.virtual_bands, &cube.wavelengths);
    let mut plain_truth = vec![0f32; bands * n];
    plain_truth_bands.apply(&cube.data, n, &mut plain_truth);
    let mut virt_truth = vec![0f32; corr.len() * n];
    virt_truth_bands.apply(&cube.data, n, &mut virt_truth);
    let mut mosaic = vec![0f32; n];
    bi.mosaic(&cube.data, w, h, &mut mosaic);
    let mut ideal = vec![0f32; bands * n];
    bi.reference(&cube.data, w, h, &mut ideal);
    let mut inputs: Vec<(String, Vec<f32>)> = vec![("band-integrated (no demosaicing error)".into(), ideal)];
    let mut d = Demosaicer::default();
    for &m in methods {
        let mut out = Cube::new(w, h, bands);
        d.run(m, &mosaic, w, h, pw, ph, &mut out);
        inputs.push((m.to_string(), out.data));
    }
    println!(
        "specfuse-edge eval correction: {} ({w}x{h}) on sensor {} ({pw}x{ph}), matrix {matrix} ({} virtual bands {:.0}-{:.0} nm); \
         truth = cube smoothed by a Gaussian of each band's FWHM at its wavelength (uncorrected: the bands' main peaks; \
         corrected: the virtual bands)",
        cube_path.display(),
        cal.sensor_id,
        corr.len(),
        corr.virtual_bands[0].0,
        corr.virtual_bands[corr.len() - 1].0
    );
    println!("| input | SAM deg uncorrected | SAM deg corrected | RMSE uncorrected | RMSE corrected |");
    println!("|---|---:|---:|---:|---:|");
    let mut corrected = vec![0f32; corr.len() * n];
    for (name, cube) in &inputs {
        let plain = score(cube, &plain_truth, w, h, bands);
        corr.apply(cube, n, &mut corrected);
        let with = score(&corrected, &virt_truth, w, h, corr.len());
        println!(
            "| {name} | {:.3} | {:.3} | {:.4} | {:.4} |",
            plain.sam, with.sam, plain.rmse, with.rmse
        );
    }
    Ok(())
}
