//! Writes a rendered run in the layout the edge reads (`hil-sim render`).

use std::path::Path;

use anyhow::{Context, Result};
use specfuse_core::pipeline::Camera;
use specfuse_proto::files::{write_atomic, write_envi, write_pfm, write_pgm, EnviHeader};

use crate::render::{RawFrame, Simulator};

/// The simulator's nominal acquisition settings, written to every image's sidecar
/// (`specfuse_core::reference`): references are taken at the frames' settings.
pub const EXPOSURE_US: f64 = 10_000.0;
pub const GAIN_DB: f64 = 0.0;
pub const SENSOR_TEMPERATURE_C: f64 = 35.0;

/// Writes `image`'s metadata sidecar (`X.toml` beside `X.pgm`).
/// `frame`: None for a reference (taken at 00:00:00), else the frame index (from 00:01:00, 30 per second).
fn sidecar(sim: &Simulator, c: Camera, image: &Path, frames_averaged: u32, frame: Option<u64>) -> Result<()> {
    let cal = match c {
        Camera::Vis => &sim.vis.cal,
        Camera::Nir => &sim.nir.cal,
    };
    let meta = specfuse_core::reference::FrameMeta {
        sensor_id: cal.sensor_id.clone(),
        exposure_us: EXPOSURE_US,
        gain_db: GAIN_DB,
        sensor_temperature_c: SENSOR_TEMPERATURE_C,
        frames_averaged,
        timestamp: match frame {
            None => "2026-01-01T00:00:00Z".into(),
            Some(k) => format!("2026-01-01T00:01:{:06.3}Z", (k % 1800) as f64 / 30.0),
        },
    };
    let path = specfuse_core::reference::sidecar_path(image);
    write_atomic(&path, meta.to_toml().as_bytes()).with_context(|| format!("writing {}", path.display()))
}

pub(crate) fn pgm(path: &Path, f: &RawFrame) -> Result<()> {
    write_pgm(path, f.width, f.height, 1023, &f.data).with_context(|| format!("writing {}", path.display()))
}

/// Writes the once-per-run files: calibration, references, sensor descriptions, scene.
pub fn write_run_files(sim: &Simulator, out: &Path) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    write_atomic(&out.join("calibration.toml"), sim.calibration().to_toml().as_bytes())?;
    write_atomic(&out.join("vis_sensor.xml"), sim.vis.cal.to_xml().as_bytes())?;
    write_atomic(&out.join("nir_sensor.xml"), sim.nir.cal.to_xml().as_bytes())?;
    let scene = toml::to_string(&sim.model.scene).context("serialising scene")?;
    write_atomic(&out.join("scene.toml"), scene.as_bytes())?;
    for (c, name) in [(Camera::Vis, "vis"), (Camera::Nir, "nir")] {
        let (dark, white) = sim.references(c);
        pgm(&out.join(format!("{name}_dark.pgm")), &dark)?;
        pgm(&out.join(format!("{name}_white.pgm")), &white)?;
        let k = sim.model.scene.noise.reference_frames.max(1);
        sidecar(sim, c, &out.join(format!("{name}_dark.pgm")), k, None)?;
        sidecar(sim, c, &out.join(format!("{name}_white.pgm")), k, None)?;
    }
    Ok(())
}

/// The folder of frame `index`.
pub fn frame_dir(out: &Path, index: u64) -> std::path::PathBuf {
    out.join(format!("frame_{index:06}"))
}

/// Renders and writes frame `index`: raw mosaics and ground truth.
pub fn write_frame(sim: &Simulator, out: &Path, index: u64) -> Result<()> {
    let dir = frame_dir(out, index);
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    if sim.model.scene.kind == crate::scene::SceneKind::Checkerboard {
        // Calibration sets: raw mosaics, grey images and the true corners (no dense
        // ground truth: the true calibration is `calibration.toml`).
        return crate::checkerboard::write_frame(sim, &dir, index);
    }
    pgm(&dir.join("vis_raw.pgm"), &sim.raw_frame(Camera::Vis, index))?;
    pgm(&dir.join("nir_raw.pgm"), &sim.raw_frame(Camera::Nir, index))?;
    sidecar(sim, Camera::Vis, &dir.join("vis_raw.pgm"), 1, Some(index))?;
    sidecar(sim, Camera::Nir, &dir.join("nir_raw.pgm"), 1, Some(index))?;
    let gt = sim.ground_truth(index);
    let header = EnviHeader {
        samples: gt.width,
        lines: gt.height,
        bands: gt.bands.len(),
        wavelength: gt.bands.iter().map(|b| b.wavelength_nm).collect(),
        fwhm: gt.bands.iter().map(|b| b.fwhm_nm).collect(),
        description: format!(
            "hil-sim ground truth, scene {}, frame {index}: white-referenced band values on the NIR sensor grid",
            sim.model.scene.name
        ),
        band_names: gt
            .bands
            .iter()
            .map(|b| format!("{:?} band {} ({:.1} nm)", b.camera, b.index, b.wavelength_nm))
            .collect(),
    };
    write_envi(&dir.join("gt_fused.hdr"), &header, &gt.fused)?;
    write_pfm(&dir.join("gt_depth.pfm"), gt.width, gt.height, 1, &gt.depth_m)?;
    write_pfm(&dir.join("gt_flow.pfm"), gt.width, gt.height, 3, &gt.flow)?;
    Ok(())
}
