//! `specfuse-edge`: the edge process.

mod calibrate_cmd;
mod correction_cmd;
mod demosaic_cmd;
mod disparity_eval;
mod live;
mod nn_cmd;
mod par;

/// Prints a line to stdout, ignoring a closed pipe (`specfuse-edge process ... | head`
/// must not abort a run whose files are still being written).
macro_rules! say {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stdout().lock(), $($arg)*);
    }};
}
mod acquire_bench;
mod acquire_cmd;
mod recording;

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use specfuse_core::pipeline::Pipeline;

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
        #[command(flatten)]
        methods: nn_cmd::PipelineArgs,
    },
    /// Live mode: acquire from the cameras, fuse, and stream to a host.
    Run {
        /// Address to serve the stream on (port 0 picks a free port; the address is printed).
        #[arg(long, default_value = "127.0.0.1:7878")]
        listen: String,
        /// Camera source: `sim:SCENE` (the in-process simulated cameras; SCENE a built-in
        /// name or a scene TOML file), `usbip://HOST:PORT` (USB3 Vision cameras on a USB/IP
        /// server, e.g. `hil-sim serve`) or `usb[:SERIAL[,SERIAL]]` (the USB3 Vision cameras
        /// on this machine's USB bus); the cameras need --rig.
        #[arg(long, default_value = "sim:tissue")]
        source: String,
        /// For `usbip://` and `usb` sources: the rig's run files (vis_sensor.xml,
        /// nir_sensor.xml, calibration.toml, {vis,nir}_{dark,white}.pgm with their .toml
        /// sidecars), e.g. from `hil-sim render --frames 0`.
        #[arg(long)]
        rig: Option<PathBuf>,
        /// Frame pairs to acquire before ending the stream (default: until the host leaves).
        #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
        frames: Option<u64>,
        /// Pace the simulated cameras at this rate (default: as fast as they render).
        #[arg(long)]
        fps: Option<f64>,
        /// Reference data folder for the simulator (default: shared/data beside the repository).
        #[arg(long)]
        data: Option<PathBuf>,
        #[command(flatten)]
        stream: acquire_cmd::StreamArgs,
        #[command(flatten)]
        methods: nn_cmd::PipelineArgs,
    },
    /// USB3 Vision cameras (`cameras list --source usbip://HOST:PORT` or `--source usb`).
    Cameras {
        #[command(subcommand)]
        what: acquire_cmd::CamerasCmd,
    },
    /// Acquire N frame pairs from the cameras into `frame_NNNNNN/{vis,nir}_raw.pgm` and `stats.json`.
    Acquire(acquire_cmd::AcquireArgs),
    /// Stereo calibration of the rig from checkerboard image pairs (writes calibration TOML and a JSON report).
    Calibrate(Box<calibrate_cmd::CalibrateArgs>),
    /// Per-stage timings at full sensor size on simulated frames (a table on stdout).
    Bench {
        /// Frame pairs per scene.
        #[arg(long, default_value_t = 3)]
        frames: u64,
        /// Reference data folder for the simulator.
        #[arg(long)]
        data: Option<PathBuf>,
        #[command(flatten)]
        methods: nn_cmd::PipelineArgs,
    },
    /// Acquisition throughput (pairs/s, MB/s, CPU per pair) of full-size pairs from the emulated
    /// cameras over the in-process and USB/IP transports (a table on stdout).
    BenchAcquire(acquire_bench::BenchAcquireArgs),
    /// Demosaic one raw mosaic (PGM) into an ENVI cube, bands sorted by wavelength.
    Demosaic {
        /// XIMEA sensor calibration file.
        #[arg(long)]
        sensor: PathBuf,
        /// bilinear, wb, ppid, ppi-ratio or cnn (ONNX Runtime).
        #[arg(long, default_value = "ppid")]
        method: nn_cmd::DemosaicChoice,
        #[arg(long)]
        input: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Dark reference (PGM); with --dark or --white the cube is reflectance.
        #[arg(long)]
        dark: Option<PathBuf>,
        /// White reference (PGM).
        #[arg(long)]
        white: Option<PathBuf>,
        /// Apply the unit's correction matrix (e.g. hsi_reflectance); the cube's bands
        /// are then the matrix's virtual bands.
        #[arg(long, num_args = 0..=1, default_missing_value = "hsi_reflectance")]
        correct: Option<String>,
        #[command(flatten)]
        nn: nn_cmd::NnArgs,
    },
    /// Disparity of an already rectified pair (Middlebury convention) into a PFM.
    Disparity(nn_cmd::DisparityCmd),
    /// Evaluation protocols (`eval demosaic`, `eval correction`).
    Eval {
        #[command(subcommand)]
        what: demosaic_cmd::EvalCmd,
    },
}

fn main() -> Result<()> {
    match Cli::parse().cmd {
        Cmd::Process {
            input,
            out,
            calibration,
            methods,
        } => process(&input, &out, calibration.as_deref(), &methods),
        Cmd::Run {
            listen,
            source,
            rig,
            frames,
            fps,
            data,
            stream,
            methods,
        } => {
            let live_source = match source.strip_prefix("sim:") {
                Some(scene) => {
                    if rig.is_some() {
                        anyhow::bail!("--rig is for camera sources; sim:SCENE renders its own run files");
                    }
                    let data = hil_sim::data::locate(data.as_deref())?;
                    let scene = hil_sim::scene::Scene::resolve(scene)?;
                    live::LiveSource::Sim(Box::new(hil_sim::render::Simulator::new(&scene, &data)?))
                }
                None => camera_source(&source, rig, fps, &stream)?,
            };
            live::run(
                live_source,
                &live::RunOptions {
                    listen,
                    frames,
                    fps,
                    methods,
                },
            )
        }
        Cmd::Bench { frames, data, methods } => bench(frames, data.as_deref(), &methods),
        Cmd::BenchAcquire(a) => acquire_bench::run(&a),
        Cmd::Calibrate(a) => calibrate_cmd::run(&a),
        Cmd::Cameras { what } => what.run(),
        Cmd::Acquire(a) => a.run(),
        Cmd::Demosaic {
            sensor,
            method,
            input,
            out,
            dark,
            white,
            correct,
            nn,
        } => demosaic_cmd::demosaic_file(
            &sensor,
            method,
            &nn,
            &input,
            &out,
            dark.as_deref(),
            white.as_deref(),
            correct.as_deref(),
        ),
        Cmd::Eval { what } => what.run(),
        Cmd::Disparity(d) => d.run(),
    }
}

/// What a `--rig` folder must hold, and how to make one.
const RIG_HELP: &str = "a camera source needs --rig DIR, a folder with the rig's run files: vis_sensor.xml and \
     nir_sensor.xml (the cameras' XIMEA calibration files), calibration.toml (the stereo calibration, e.g. from \
     `specfuse-edge calibrate`), and the references vis_dark.pgm, vis_white.pgm, nir_dark.pgm, nir_white.pgm with \
     their .toml sidecars. For `hil-sim serve --scene S --seed N`, `hil-sim render --frames 0 --scene S --seed N \
     --out DIR` writes one; a recording folder (hil-sim render, specfuse-edge acquire --run-files) is one too";

/// `run --source usbip://... | usb[:SERIALS] --rig DIR`.
fn camera_source(
    source: &str,
    rig: Option<PathBuf>,
    fps: Option<f64>,
    stream: &acquire_cmd::StreamArgs,
) -> Result<live::LiveSource> {
    acquire_cmd::Source::parse(source).map_err(|e| e.context("expected sim:SCENE or a camera source"))?;
    if fps.is_some() {
        anyhow::bail!("--fps paces the simulated cameras (sim:SCENE); cameras set their own frame rate");
    }
    let Some(rig_dir) = rig else {
        anyhow::bail!("--source {source}: {RIG_HELP}");
    };
    let files = recording::RunFiles::read(&rig_dir)
        .with_context(|| format!("reading the rig folder {} ({RIG_HELP})", rig_dir.display()))?;
    Ok(live::LiveSource::Cameras {
        acquire: stream.options(source, None),
        rig: Box::new(files),
        rig_dir,
    })
}

/// Median of a list of milliseconds.
fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

fn bench(frames: u64, data: Option<&std::path::Path>, methods: &nn_cmd::PipelineArgs) -> Result<()> {
    use specfuse_core::pipeline::Camera;
    let data = hil_sim::data::locate(data)?;
    let threads = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    println!("specfuse-edge bench: full sensor size (VIS 2048x1088 4x4, NIR 2045x1085 5x5), {frames} frame pair(s) per scene, {threads} hardware thread(s), demosaic {}, disparity {}; median per stage", methods.demosaic, methods.disparity.name());
    /// Per scene: median ms per stage, median total ms.
    type Row = (String, Vec<(&'static str, f64)>, f64);
    let mut rows: Vec<Row> = Vec::new();
    for scene in hil_sim::scene::Scene::BUILTIN {
        let sim = hil_sim::render::Simulator::new(&hil_sim::scene::Scene::resolve(scene)?, &data)?;
        let refs = sim.pipeline_references();
        let p = Pipeline::new(
            sim.vis.cal.clone(),
            sim.nir.cal.clone(),
            sim.calibration(),
            refs,
            methods.config(),
        )?
        .with_join(par::threads);
        let mut p = methods.apply(p, &sim.vis.cal, &sim.nir.cal)?;
        let pairs: Vec<_> = (0..frames)
            .map(|k| (sim.raw_frame(Camera::Vis, k).data, sim.raw_frame(Camera::Nir, k).data))
            .collect();
        let mut per_stage: Vec<(&'static str, Vec<f64>)> = Vec::new();
        let mut totals = Vec::new();
        for (v, n) in &pairs {
            let t = std::time::Instant::now();
            let f = p.process(v, n)?;
            totals.push(t.elapsed().as_secs_f64() * 1e3);
            for (k, (name, ms)) in f.timings.stages.iter().enumerate() {
                if per_stage.len() <= k {
                    per_stage.push((name, Vec::new()));
                }
                per_stage[k].1.push(*ms);
            }
        }
        rows.push((
            scene.to_string(),
            per_stage.into_iter().map(|(n, v)| (n, median(v))).collect(),
            median(totals),
        ));
    }
    let names: Vec<&str> = rows[0].1.iter().map(|s| s.0).collect();
    print!("| scene |");
    for n in &names {
        print!(" {n} ms |");
    }
    println!(" total ms | frames/s |");
    print!("|---|");
    for _ in &names {
        print!("---:|");
    }
    println!("---:|---:|");
    for (scene, stages, total) in &rows {
        print!("| {scene} |");
        for (_, ms) in stages {
            print!(" {ms:.0} |");
        }
        println!(" {total:.0} | {:.2} |", 1e3 / total);
    }
    Ok(())
}

fn process(
    input: &std::path::Path,
    out: &std::path::Path,
    calibration: Option<&std::path::Path>,
    methods: &nn_cmd::PipelineArgs,
) -> Result<()> {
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
    let ref_meta = run.meta.clone();
    let mut warned = std::collections::HashSet::new();
    let pipeline = Pipeline::new(run.vis, run.nir, run.rig, run.refs, methods.config())
        .with_context(|| format!("setting up the pipeline for {}", input.display()))?
        .with_join(par::threads);
    let mut pipeline = methods.apply(pipeline, &vis, &nir)?;
    for (k, dir) in frames {
        for w in recording::stale_warnings(&ref_meta, &dir)? {
            if warned.insert(w.clone()) {
                eprintln!("specfuse-edge: warning: frame {k:06}: {w}");
            }
        }
        let vis_raw = recording::read_raw(&dir.join("vis_raw.pgm"), &vis)?;
        let nir_raw = recording::read_raw(&dir.join("nir_raw.pgm"), &nir)?;
        let exposure = recording::frame_exposure(&dir)?;
        let frame = pipeline
            .process_exposed(&vis_raw, &nir_raw, exposure)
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
        say!(
            "frame {k:06}: valid {:.1} %, {} bands, {}",
            100.0 * frame.valid_fraction(),
            frame.bands.len(),
            stages.join(", ")
        );
    }
    say!("specfuse-edge: results in {}", out.display());
    Ok(())
}
