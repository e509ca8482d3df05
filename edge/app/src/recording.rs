//! Reading a recording folder (`hil-sim render` / `specfuse-edge acquire` layout) and
//! writing the pipeline's per-frame outputs.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use specfuse_core::calib::RigCalibration;
use specfuse_core::pipeline::{FusedFrame, References};
use specfuse_core::reference::{sidecar_path, stale_warning, FrameMeta, StaleTolerance};
use specfuse_core::sensor::SensorCalibration;
use specfuse_proto::files::{read_pgm, write_envi, write_pfm, write_pgm8, EnviHeader};

/// Everything a recording holds once per run.
pub struct RunFiles {
    pub vis: SensorCalibration,
    pub nir: SensorCalibration,
    pub rig: RigCalibration,
    pub refs: References,
    /// The references' metadata sidecars (`vis_dark.toml`, ...), where present.
    pub meta: RefMeta,
}

/// Metadata of the four references (`specfuse_core::reference`); None: no sidecar.
#[derive(Clone, Debug, Default)]
pub struct RefMeta {
    pub vis_dark: Option<FrameMeta>,
    pub vis_white: Option<FrameMeta>,
    pub nir_dark: Option<FrameMeta>,
    pub nir_white: Option<FrameMeta>,
}

/// Reads `image`'s sidecar (`X.toml` beside `X.pgm`); Ok(None) if there is none, an error
/// naming the file (and, from [`FrameMeta::from_toml`], the field) if it cannot be used.
pub fn read_sidecar(image: &Path) -> Result<Option<FrameMeta>> {
    let path = sidecar_path(image);
    if !path.exists() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    Ok(Some(FrameMeta::from_toml(&text).with_context(|| {
        format!("metadata sidecar {} of {}", path.display(), image.display())
    })?))
}

/// Exposures of the frame in `frame_dir` from its sidecars (`vis_raw.toml`, `nir_raw.toml`).
pub fn frame_exposure(frame_dir: &Path) -> Result<specfuse_core::pipeline::FrameExposure> {
    Ok(specfuse_core::pipeline::FrameExposure {
        vis_us: read_sidecar(&frame_dir.join("vis_raw.pgm"))?.map(|m| m.exposure_us),
        nir_us: read_sidecar(&frame_dir.join("nir_raw.pgm"))?.map(|m| m.exposure_us),
    })
}

/// Stale-reference warnings for the frame in `frame_dir` (its `vis_raw.toml`,
/// `nir_raw.toml` against the references' sidecars); none where either side has no sidecar.
pub fn stale_warnings(meta: &RefMeta, frame_dir: &Path) -> Result<Vec<String>> {
    let mut out = Vec::new();
    for (cam, refs) in [
        ("vis", [("dark", &meta.vis_dark), ("white", &meta.vis_white)]),
        ("nir", [("dark", &meta.nir_dark), ("white", &meta.nir_white)]),
    ] {
        let Some(frame) = read_sidecar(&frame_dir.join(format!("{cam}_raw.pgm")))? else {
            continue;
        };
        let named = refs.map(|(what, r)| (format!("{cam} {what}"), r.as_ref()));
        out.extend(stale_warnings_of(&frame, &named));
    }
    Ok(out)
}

/// Stale-reference warnings of one frame against its references (`(name, metadata)`, e.g.
/// `("vis white", ..)`; None: no sidecar, nothing to check), at the default tolerance.
pub fn stale_warnings_of(frame: &FrameMeta, refs: &[(String, Option<&FrameMeta>)]) -> Vec<String> {
    let tol = StaleTolerance::default();
    refs.iter()
        .filter_map(|(name, r)| r.and_then(|r| stale_warning(name, frame, r, &tol)))
        .collect()
}

pub fn read_sensor(path: &Path) -> Result<SensorCalibration> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading sensor file {}", path.display()))?;
    SensorCalibration::from_xml(&text).with_context(|| format!("sensor file {}", path.display()))
}

pub fn read_calibration(path: &Path) -> Result<RigCalibration> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading calibration {}", path.display()))?;
    RigCalibration::from_toml(&text).with_context(|| format!("calibration {}", path.display()))
}

/// Reads a raw mosaic frame; accepts either the sensor's active (filter) area or the full
/// sensor (then cropped to the filter area). Checks the bit depth.
pub fn read_raw(path: &Path, sensor: &SensorCalibration) -> Result<Vec<u16>> {
    let pgm = read_pgm(path).with_context(|| format!("reading raw frame {}", path.display()))?;
    let max = (1u32 << sensor.bit_depth) - 1;
    if pgm.maxval as u32 > max {
        bail!(
            "{}: maxval {} exceeds the {}-bit sensor {} ({}); is this the right camera's frame?",
            path.display(),
            pgm.maxval,
            sensor.bit_depth,
            sensor.sensor_id,
            max
        );
    }
    let fa = sensor.filter_area;
    if (pgm.width, pgm.height) == (fa.width, fa.height) {
        return Ok(pgm.data);
    }
    if (pgm.width, pgm.height) == (sensor.width_px, sensor.height_px) {
        let mut out = Vec::with_capacity(fa.width * fa.height);
        for y in fa.offset_y..fa.offset_y + fa.height {
            out.extend_from_slice(&pgm.data[y * pgm.width + fa.offset_x..y * pgm.width + fa.offset_x + fa.width]);
        }
        return Ok(out);
    }
    bail!(
        "{}: {}x{} image, but sensor {} has a {}x{} active area on a {}x{} sensor",
        path.display(),
        pgm.width,
        pgm.height,
        sensor.sensor_id,
        fa.width,
        fa.height,
        sensor.width_px,
        sensor.height_px
    )
}

impl RunFiles {
    pub fn read(dir: &Path) -> Result<RunFiles> {
        if !dir.is_dir() {
            bail!(
                "input {} is not a folder (expected a recording from hil-sim render or specfuse-edge acquire)",
                dir.display()
            );
        }
        let vis = read_sensor(&dir.join("vis_sensor.xml"))?;
        let nir = read_sensor(&dir.join("nir_sensor.xml"))?;
        let rig = read_calibration(&dir.join("calibration.toml"))?;
        let meta = RefMeta {
            vis_dark: read_sidecar(&dir.join("vis_dark.pgm"))?,
            vis_white: read_sidecar(&dir.join("vis_white.pgm"))?,
            nir_dark: read_sidecar(&dir.join("nir_dark.pgm"))?,
            nir_white: read_sidecar(&dir.join("nir_white.pgm"))?,
        };
        let refs = References {
            vis_dark: read_raw(&dir.join("vis_dark.pgm"), &vis)?,
            vis_white: read_raw(&dir.join("vis_white.pgm"), &vis)?,
            nir_dark: read_raw(&dir.join("nir_dark.pgm"), &nir)?,
            nir_white: read_raw(&dir.join("nir_white.pgm"), &nir)?,
            vis_white_exposure_us: meta.vis_white.as_ref().map(|m| m.exposure_us),
            nir_white_exposure_us: meta.nir_white.as_ref().map(|m| m.exposure_us),
        };
        Ok(RunFiles {
            vis,
            nir,
            rig,
            refs,
            meta,
        })
    }
}

/// The frame folders of a recording, sorted by index.
pub fn frame_dirs(dir: &Path) -> Result<Vec<(u64, PathBuf)>> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).with_context(|| format!("listing {}", dir.display()))? {
        let e = e?;
        let name = e.file_name().to_string_lossy().to_string();
        if let Some(num) = name.strip_prefix("frame_") {
            if let Ok(k) = num.parse::<u64>() {
                if e.path().is_dir() {
                    out.push((k, e.path()));
                }
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Writes one fused frame as `OUT/frame_NNNNNN{.hdr,.raw,_mask.pgm,_depth.pfm,_flow.pfm}`.
pub fn write_fused(out: &Path, index: u64, frame: &FusedFrame, description: &str) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let stem = out.join(format!("frame_{index:06}"));
    let with = |suffix: &str| PathBuf::from(format!("{}{suffix}", stem.display()));
    let header = EnviHeader {
        samples: frame.width,
        lines: frame.height,
        bands: frame.bands.len(),
        wavelength: frame.bands.iter().map(|b| b.wavelength_nm).collect(),
        fwhm: frame.bands.iter().map(|b| b.fwhm_nm).collect(),
        description: description.to_string(),
        band_names: frame
            .bands
            .iter()
            .map(|b| format!("{:?} band {} ({:.1} nm)", b.camera, b.index, b.wavelength_nm))
            .collect(),
    };
    write_envi(&with(".hdr"), &header, &frame.cube.data)?;
    write_pgm8(&with("_mask.pgm"), frame.width, frame.height, &frame.mask)?;
    write_pfm(&with("_depth.pfm"), frame.width, frame.height, 1, &frame.depth_m)?;
    write_pfm(&with("_flow.pfm"), frame.width, frame.height, 3, &frame.correspondence)?;
    Ok(())
}
