//! `specfuse-edge`: the edge process.

mod live;
mod recording;

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use specfuse_core::pipeline::{Pipeline, PipelineConfig};

/// The specfuse edge: fuses two multispectral snapshot cameras into 3D hyperspectral video.
#[derive(Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Reprocess a recording folder offline (hil-sim render / acquire layout).
    Process {
        #[arg(long)]
        input: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Calibration to use instead of the recording's calibration.toml.
        #[arg(long)]
        calibration: Option<PathBuf>,
    },
    /// Live mode: acquire from the cameras, fuse, and stream to a host.
    Run {
        /// Address to serve the stream on (port 0 picks a free port; the address is printed).
        #[arg(long, default_value = "127.0.0.1:7878")]
        listen: String,
        /// Camera source: `sim:SCENE` for the in-process simulated cameras (SCENE a
        /// built-in name or a scene TOML file).
        #[arg(long, default_value = "sim:tissue")]
        source: String,
        /// Frame pairs to acquire before ending the stream.
        #[arg(long, default_value_t = 10)]
        frames: u64,
        /// Pace the simulated cameras at this rate (default: as fast as they render).
        #[arg(long)]
        fps: Option<f64>,
        /// Reference data folder for the simulator (default: shared/data beside the repository).
        #[arg(long)]
        data: Option<PathBuf>,
    },
}

fn main() -> Result<()> {
    match Cli::parse().cmd {
        Cmd::Process {
            input,
            out,
            calibration,
        } => process(&input, &out, calibration.as_deref()),
        Cmd::Run {
            listen,
            source,
            frames,
            fps,
            data,
        } => {
            let Some(scene) = source.strip_prefix("sim:") else {
                anyhow::bail!(
                    "--source {source:?}: only the in-process simulator (sim:SCENE) is available in this build; \
                     USB3 Vision cameras come with the camera I/O layer"
                );
            };
            let data = hil_sim::data::locate(data.as_deref())?;
            let scene = hil_sim::scene::Scene::resolve(scene)?;
            let sim = hil_sim::render::Simulator::new(&scene, &data)?;
            live::run(sim, &live::RunOptions { listen, frames, fps })
        }
    }
}

fn process(input: &std::path::Path, out: &std::path::Path, calibration: Option<&std::path::Path>) -> Result<()> {
    let mut run = recording::RunFiles::read(input)?;
    if let Some(c) = calibration {
        run.rig = recording::read_calibration(c)?;
    }
    let frames = recording::frame_dirs(input)?;
    if frames.is_empty() {
        anyhow::bail!("{}: no frame_NNNNNN folders", input.display());
    }
    let calib_id = run.rig.id.clone();
    let (vis, nir) = (run.vis.clone(), run.nir.clone());
    let mut pipeline = Pipeline::new(run.vis, run.nir, run.rig, run.refs, PipelineConfig::default())
        .with_context(|| format!("setting up the pipeline for {}", input.display()))?;
    for (k, dir) in frames {
        let vis_raw = recording::read_raw(&dir.join("vis_raw.pgm"), &vis)?;
        let nir_raw = recording::read_raw(&dir.join("nir_raw.pgm"), &nir)?;
        let frame = pipeline
            .process(&vis_raw, &nir_raw)
            .with_context(|| format!("processing {}", dir.display()))?;
        let desc =
            format!("specfuse fused cube, frame {k}, calibration {calib_id}, reflectance on the NIR sensor grid");
        recording::write_fused(out, k, &frame, &desc)?;
        let stages: Vec<String> = frame
            .timings
            .stages
            .iter()
            .map(|(n, ms)| format!("{n} {ms:.0} ms"))
            .collect();
        println!(
            "frame {k:06}: valid {:.1} %, {} bands, {}",
            100.0 * frame.valid_fraction(),
            frame.bands.len(),
            stages.join(", ")
        );
    }
    println!("specfuse-edge: results in {}", out.display());
    Ok(())
}
