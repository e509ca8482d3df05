//! The file side of `hil-sim mosaic` and `hil-sim cube` (the pure parts are
//! [`crate::mosaic`] and [`crate::refcube`]).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use specfuse_core::sensor::SensorCalibration;
use specfuse_proto::files::{read_envi, write_envi, write_pgm, EnviHeader};

use crate::mosaic::{percentile_99, to_dn, BandIntegrator};

/// Reads a sensor calibration file.
pub fn read_sensor(path: &Path) -> Result<SensorCalibration> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    SensorCalibration::from_xml(&text).with_context(|| path.display().to_string())
}

/// A hyperspectral ENVI cube with its band wavelengths.
pub struct HsCube {
    pub width: usize,
    pub height: usize,
    pub wavelengths: Vec<f64>,
    pub data: Vec<f32>,
}

/// Reads an ENVI cube (any layout [`read_envi`] reads); it must carry `wavelength`.
pub fn read_cube(path: &Path) -> Result<HsCube> {
    let (h, data) = read_envi(path).with_context(|| format!("reading cube {}", path.display()))?;
    if h.wavelength.len() != h.bands {
        anyhow::bail!(
            "{}: {} bands but {} wavelengths in the header (the evaluation needs `wavelength = {{...}}` in nm)",
            path.display(),
            h.bands,
            h.wavelength.len()
        );
    }
    Ok(HsCube {
        width: h.samples,
        height: h.lines,
        wavelengths: h.wavelength,
        data,
    })
}

/// The integrator of `sensor` for `cube`, with an error naming both files.
pub fn integrator(
    cal: &SensorCalibration,
    sensor_path: &Path,
    cube: &HsCube,
    cube_path: &Path,
    allow_partial: bool,
) -> Result<BandIntegrator> {
    BandIntegrator::new(cal, &cube.wavelengths, allow_partial)
        .with_context(|| format!("cube {} against sensor {}", cube_path.display(), sensor_path.display()))
}

/// Pattern band order sorted by nominal centre wavelength.
pub fn wavelength_order(cal: &SensorCalibration) -> Vec<usize> {
    let c = cal.band_centres();
    let mut order: Vec<usize> = (0..c.len()).collect();
    order.sort_by(|&a, &b| c[a].0.total_cmp(&c[b].0));
    order
}

/// Writes a BSQ cube in pattern order as ENVI with its bands sorted by wavelength.
pub fn write_sorted_cube(
    path: &Path,
    cal: &SensorCalibration,
    width: usize,
    height: usize,
    pattern_order: &[f32],
    description: String,
) -> Result<()> {
    let n = width * height;
    let order = wavelength_order(cal);
    let centres = cal.band_centres();
    let mut data = Vec::with_capacity(pattern_order.len());
    for &b in &order {
        data.extend_from_slice(&pattern_order[b * n..(b + 1) * n]);
    }
    let header = EnviHeader {
        samples: width,
        lines: height,
        bands: order.len(),
        wavelength: order.iter().map(|&b| centres[b].0).collect(),
        fwhm: order.iter().map(|&b| centres[b].1).collect(),
        description,
        band_names: order
            .iter()
            .map(|&b| format!("band {b} ({:.1} nm)", centres[b].0))
            .collect(),
    };
    write_envi(path, &header, &data).with_context(|| format!("writing {}", path.display()))
}

/// What `hil-sim mosaic` wrote.
pub struct MosaicSummary {
    pub raw: PathBuf,
    pub white: PathBuf,
    pub reference: PathBuf,
    pub scale: f64,
    pub maxval: u16,
    pub required_nm: (f64, f64),
}

/// `hil-sim mosaic`: `out` the raw PGM; writes `<stem>_white.pgm` (a flat unit spectrum,
/// `scale` DN everywhere: the white reference that turns the raw back into the cube's
/// units) and `ref_bands.hdr` (the band-integrated reference, bands sorted by
/// wavelength) beside it. `maxval = 2^bit_depth - 1` of the sensor; `scale` is lowered
/// if the 99th percentile of the mosaic would exceed it.
pub fn write_mosaic(
    cube_path: &Path,
    sensor_path: &Path,
    out: &Path,
    scale: f64,
    allow_partial: bool,
) -> Result<MosaicSummary> {
    let cal = read_sensor(sensor_path)?;
    let cube = read_cube(cube_path)?;
    let bi = integrator(&cal, sensor_path, &cube, cube_path, allow_partial)?;
    let (w, h) = (cube.width, cube.height);
    if w < cal.pattern_width || h < cal.pattern_height {
        anyhow::bail!(
            "{}: {w}x{h} is smaller than the sensor's mosaic pattern",
            cube_path.display()
        );
    }
    let mut m = vec![0f32; w * h];
    bi.mosaic(&cube.data, w, h, &mut m);
    let maxval = ((1u32 << cal.bit_depth.clamp(1, 16)) - 1) as u16;
    let p99 = percentile_99(&m) as f64;
    let scale = if p99 * scale > maxval as f64 {
        maxval as f64 / p99
    } else {
        scale
    };
    let dir = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    write_pgm(out, w, h, maxval, &to_dn(&m, scale, maxval)).with_context(|| format!("writing {}", out.display()))?;
    let stem = out.file_stem().and_then(|s| s.to_str()).unwrap_or("raw");
    let white = dir.join(format!("{stem}_white.pgm"));
    let wdn = (scale.round() as u16).min(maxval);
    write_pgm(&white, w, h, maxval, &vec![wdn; w * h]).with_context(|| format!("writing {}", white.display()))?;
    let mut r = vec![0f32; bi.bands * w * h];
    bi.reference(&cube.data, w, h, &mut r);
    let reference = dir.join("ref_bands.hdr");
    write_sorted_cube(
        &reference,
        &cal,
        w,
        h,
        &r,
        format!(
            "band-integrated reference of {} for sensor {} (hil-sim mosaic)",
            cube_path.display(),
            cal.sensor_id
        ),
    )?;
    Ok(MosaicSummary {
        raw: out.to_path_buf(),
        white,
        reference,
        scale,
        maxval,
        required_nm: bi.required_nm,
    })
}

/// `hil-sim cube`: writes a reference cube (see [`crate::refcube`]).
pub fn write_reference_cube(cube: &crate::refcube::RefCube, out: &Path, description: String) -> Result<()> {
    if let Some(dir) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let step = cube.wavelengths.get(1).map(|w| w - cube.wavelengths[0]).unwrap_or(1.0);
    let header = EnviHeader {
        samples: cube.width,
        lines: cube.height,
        bands: cube.wavelengths.len(),
        wavelength: cube.wavelengths.clone(),
        fwhm: vec![step; cube.wavelengths.len()],
        description,
        band_names: vec![],
    };
    write_envi(out, &header, &cube.data).with_context(|| format!("writing {}", out.display()))
}
