//! Writes a rendered run in the layout the edge reads (`hil-sim render`).

use std::path::Path;

use anyhow::{Context, Result};
use specfuse_core::pipeline::Camera;
use specfuse_proto::files::{write_atomic, write_envi, write_pfm, write_pgm, EnviHeader};

use crate::render::{RawFrame, Simulator};

fn pgm(path: &Path, f: &RawFrame) -> Result<()> {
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
    pgm(&dir.join("vis_raw.pgm"), &sim.raw_frame(Camera::Vis, index))?;
    pgm(&dir.join("nir_raw.pgm"), &sim.raw_frame(Camera::Nir, index))?;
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
