use std::path::PathBuf;

use anyhow::Result;
use clap::{Parser, Subcommand};
use hil_sim::{data, output, render::Simulator, scene::Scene};

/// Hardware-in-the-loop simulator of the specfuse stereo rig.
#[derive(Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Render N frame pairs of a scene with ground truth.
    Render {
        /// Built-in scene (colorchecker, tissue, checkerboard) or a scene TOML file.
        #[arg(long)]
        scene: String,
        #[arg(long, default_value_t = 2)]
        frames: u64,
        #[arg(long)]
        out: PathBuf,
        /// Reference data folder (default: shared/data beside the repository).
        #[arg(long)]
        data: Option<PathBuf>,
        /// Override the scene's seed.
        #[arg(long)]
        seed: Option<u64>,
    },
    /// Simulate a raw mosaic from a hyperspectral ENVI cube (band-integrated with the
    /// sensor's responses); writes OUT, OUT's `<stem>_white.pgm` and `ref_bands.hdr` beside it.
    Mosaic {
        /// ENVI cube (float32 BSQ as written here, or a camera's or ENVI's u8/i16/u16/i32/u32/f64, BSQ/BIL/BIP) with `wavelength` (nm or micrometres) covering the sensor's responses.
        #[arg(long)]
        cube: PathBuf,
        /// XIMEA sensor calibration file.
        #[arg(long)]
        sensor: PathBuf,
        /// Raw PGM to write (maxval 2^bit_depth - 1 of the sensor).
        #[arg(long)]
        out: PathBuf,
        /// DN of a flat unit spectrum (lowered if the 99th percentile would not fit).
        #[arg(long, default_value_t = 1000.0)]
        scale: f64,
        /// Accept a cube that does not cover the responses (spectrum held at its ends).
        #[arg(long)]
        allow_partial_coverage: bool,
    },
    /// Serve both emulated cameras (VIS, NIR) as USB3 Vision devices over USB/IP (see `hil_sim::serve`).
    Serve {
        /// Address to listen on (port 0 picks a free port; the address is printed).
        #[arg(long, default_value = "127.0.0.1:3240")]
        listen: String,
        /// Built-in scene (colorchecker, tissue, checkerboard) or a scene TOML file.
        #[arg(long)]
        scene: String,
        /// Override the scene's seed.
        #[arg(long)]
        seed: Option<u64>,
        /// Blocks per acquisition before the cameras stop by themselves (default: until AcquisitionStop).
        #[arg(long)]
        frames_per_acquisition: Option<u64>,
        /// Reference data folder (default: shared/data beside the repository).
        #[arg(long)]
        data: Option<PathBuf>,
        /// Inject a fault, repeatable: e.g. drop-payload:p=0.05, trailer-status:discarded:p=0.02,
        /// stall:at=block5, disconnect:at=block8, lose-strobe:at=block3, pending-ack:p=0.1,
        /// busy:p=0.05, invalid-address:p=0.02 (seeded by --seed).
        #[arg(long = "fault", value_parser = parse_fault_arg)]
        faults: Vec<hil_sim::serve::FaultSpec>,
        /// Power-on frame rate of both cameras (AcquisitionFrameRate), frames/s (0.1 to 200).
        #[arg(long, default_value_t = 30.0)]
        fps: f64,
        /// Stream scene frames 0..M over and over (frame k shows scene frame k mod M), each rendered
        /// once per camera and cached: frames as cheap as a camera's, for throughput benchmarks
        /// (default: every frame rendered, bit-exact with `hil-sim render`).
        #[arg(long)]
        repeat_frames: Option<u64>,
        /// Delay from the VIS strobe (Line1) to the NIR exposure start (Line0 trigger), us.
        #[arg(long, default_value_t = 15.0)]
        trigger_latency_us: f64,
        /// Standard deviation of that delay, us (Gaussian, seeded by --seed).
        #[arg(long, default_value_t = 2.0)]
        trigger_jitter_us: f64,
        /// The VIS and NIR device clocks' offsets at start, ms.
        #[arg(long, value_delimiter = ',', num_args = 2, default_values_t = [0.0, 3_600_000.0])]
        clock_offset_ms: Vec<f64>,
        /// The VIS and NIR device clocks' drift, ppm.
        #[arg(long, value_delimiter = ',', num_args = 2, default_values_t = [12.0, -30.0])]
        clock_drift_ppm: Vec<f64>,
    },
    /// Write a dense reference cube of a scene (400-1000 nm) as the NIR camera sees it.
    Cube {
        /// Built-in scene (colorchecker, tissue) or a scene TOML file.
        #[arg(long)]
        scene: String,
        #[arg(long)]
        out: PathBuf,
        /// Wavelength step, nm.
        #[arg(long, default_value_t = 5)]
        step_nm: usize,
        /// Centred window of the NIR sensor, pixels.
        #[arg(long, default_value_t = 512)]
        width: usize,
        #[arg(long, default_value_t = 512)]
        height: usize,
        #[arg(long, default_value_t = 0)]
        frame: u64,
        /// Reference data folder (default: shared/data beside the repository).
        #[arg(long)]
        data: Option<PathBuf>,
    },
    /// Write a training/evaluation dataset for the project's networks as .npy arrays and
    /// meta.json (see `hil_sim::dataset`).
    Dataset {
        /// demosaic (mosaic/cube patches) or stereo (rectified NIR/VIS grey pairs with disparity).
        #[arg(long, value_enum)]
        kind: DatasetKind,
        /// Number of patches (demosaic) or crops (stereo).
        #[arg(long)]
        count: usize,
        /// Demosaic: vis, nir (the simulator's units) or a XIMEA sensor XML file.
        #[arg(long)]
        sensor: Option<String>,
        /// Demosaic: patch side, rounded down to a multiple of the pattern size.
        #[arg(long)]
        patch: Option<usize>,
        /// Demosaic: multiplies the mosaic noise's standard deviation.
        #[arg(long, default_value_t = 1.0)]
        noise_scale: f64,
        /// Demosaic: share of the renders whose cube is re-textured: fine, sharp-edged
        /// mixtures of its own spectra, with detail down to the pixel scale (0: none).
        #[arg(long, default_value_t = 0.0)]
        retexture: f64,
        /// Demosaic: in re-textured renders, the chance of each endmember spectrum to be
        /// re-shaped by a random smooth modulation (spectral variety; 0: none).
        #[arg(long, default_value_t = 0.0)]
        random_spectra: f64,
        /// Demosaic: the chance of a re-textured render to be one spectrum under a strong
        /// pixel-scale shading (spectrally uniform texture; 0: none).
        #[arg(long, default_value_t = 0.0)]
        single_spectrum: f64,
        /// Demosaic: the chance of a render to carry an illumination that the white
        /// reference did not remove: a random spectrum with the atmosphere's absorption
        /// bands, as in at-sensor radiance (0: none).
        #[arg(long, default_value_t = 0.0)]
        uncorrected_illumination: f64,
        /// Demosaic: cut the patches from this real hyperspectral ENVI cube (with
        /// `wavelength`) instead of simulator renders; repeatable (odds by area).
        #[arg(long)]
        from_cube: Vec<PathBuf>,
        /// Demosaic with --from-cube: accept cubes that do not cover the sensor's
        /// responses (spectrum held at its ends).
        #[arg(long)]
        allow_partial_coverage: bool,
        /// Stereo: crop size HxW at the output scale, e.g. 256x320.
        #[arg(long, value_parser = parse_size)]
        size: Option<(usize, usize)>,
        /// Stereo: downsampling of the rectified grid (1, 2, 4 or 8).
        #[arg(long, default_value_t = 1)]
        scale: usize,
        /// Stereo: an independent random tone curve on each view of each crop.
        #[arg(long)]
        tone_curves: bool,
        /// Stereo: crops per rendered pair (default: from the crop and grid areas).
        #[arg(long)]
        crops_per_render: Option<usize>,
        /// Stereo: cut the right (VIS) crop shifted by the crop's min (disp >= 0) or median
        /// disparity; the shift is in meta.json (default none: the same window).
        #[arg(long, value_enum, default_value_t = RightOffsetArg::None)]
        right_offset: RightOffsetArg,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
        /// Reference data folder (default: shared/data beside the repository).
        #[arg(long)]
        data: Option<PathBuf>,
    },
}

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
enum RightOffsetArg {
    None,
    Min,
    Median,
}

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
enum DatasetKind {
    Demosaic,
    Stereo,
}

fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let (h, w) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("size {s:?} is not HxW (e.g. 256x320)"))?;
    let num = |v: &str| {
        v.trim()
            .parse::<usize>()
            .ok()
            .filter(|&n| n > 0)
            .ok_or_else(|| format!("size {s:?}: {v:?} is not a positive integer"))
    };
    Ok((num(h)?, num(w)?))
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Render {
            scene,
            frames,
            out,
            data,
            seed,
        } => {
            let data = data::locate(data.as_deref())?;
            let mut scene = Scene::resolve(&scene)?;
            if let Some(s) = seed {
                scene.seed = s;
            }
            let t = std::time::Instant::now();
            let sim = Simulator::new(&scene, &data)?;
            output::write_run_files(&sim, &out)?;
            for k in 0..frames {
                output::write_frame(&sim, &out, k)?;
                eprintln!("hil-sim: frame {k} of scene {} written", scene.name);
            }
            println!(
                "hil-sim: {} frame(s) of scene {:?} in {} ({:.1} s)",
                frames,
                scene.name,
                out.display(),
                t.elapsed().as_secs_f64()
            );
            Ok(())
        }
        Cmd::Serve {
            listen,
            scene,
            seed,
            frames_per_acquisition,
            data,
            faults,
            fps,
            repeat_frames,
            trigger_latency_us,
            trigger_jitter_us,
            clock_offset_ms,
            clock_drift_ppm,
        } => {
            let (lo, hi) = hil_sim::sfnc::FRAME_RATE_HZ;
            if !(lo..=hi).contains(&fps) {
                anyhow::bail!("--fps {fps}: the emulated cameras run at {lo} to {hi} frames/s");
            }
            if repeat_frames == Some(0) {
                anyhow::bail!("--repeat-frames must be at least 1");
            }
            if trigger_latency_us < 0.0 || trigger_jitter_us < 0.0 || clock_offset_ms.iter().any(|&o| o < 0.0) {
                anyhow::bail!("--trigger-latency-us, --trigger-jitter-us and --clock-offset-ms must not be negative");
            }
            let sync = hil_sim::serve::SyncOptions {
                frame_rate_hz: fps,
                trigger_latency_ns: (trigger_latency_us * 1e3).round() as u64,
                trigger_jitter_ns: (trigger_jitter_us * 1e3).round() as u64,
                clock_offset_ns: [
                    (clock_offset_ms[0] * 1e6).round() as u64,
                    (clock_offset_ms[1] * 1e6).round() as u64,
                ],
                clock_drift_ppm: [clock_drift_ppm[0], clock_drift_ppm[1]],
            };
            let data = data::locate(data.as_deref())?;
            let mut scene = Scene::resolve(&scene)?;
            if let Some(s) = seed {
                scene.seed = s;
            }
            let sim = Simulator::new(&scene, &data)?;
            let opts = hil_sim::serve::ServeOptions {
                frames_per_acquisition,
                faults,
                seed: scene.seed,
                sync,
                repeat_frames,
            };
            hil_sim::serve::serve_forever(sim, &listen, &opts)
        }
        Cmd::Mosaic {
            cube,
            sensor,
            out,
            scale,
            allow_partial_coverage,
        } => {
            let s = hil_sim::mosaic_io::write_mosaic(&cube, &sensor, &out, scale, allow_partial_coverage)?;
            println!(
                "hil-sim: mosaic {} (maxval {}, flat unit spectrum = {:.1} DN), white {}, reference {} (responses need {:.0}-{:.0} nm)",
                s.raw.display(),
                s.maxval,
                s.scale,
                s.white.display(),
                s.reference.display(),
                s.required_nm.0,
                s.required_nm.1
            );
            Ok(())
        }
        Cmd::Cube {
            scene,
            out,
            step_nm,
            width,
            height,
            frame,
            data,
        } => {
            let data = data::locate(data.as_deref())?;
            let scene = Scene::resolve(&scene)?;
            let sim = Simulator::new(&scene, &data)?;
            let c = hil_sim::refcube::reference_cube(&sim, frame, step_nm.max(1), width, height);
            let desc = format!(
                "hil-sim reference cube, scene {}, frame {frame}: reflectance x shading (white-referenced), NIR camera centre window",
                scene.name
            );
            hil_sim::mosaic_io::write_reference_cube(&c, &out, desc)?;
            println!(
                "hil-sim: cube {} ({}x{}x{}, {:.0}-{:.0} nm)",
                out.display(),
                c.width,
                c.height,
                c.wavelengths.len(),
                c.wavelengths[0],
                c.wavelengths[c.wavelengths.len() - 1]
            );
            Ok(())
        }
        Cmd::Dataset {
            kind,
            count,
            sensor,
            patch,
            noise_scale,
            retexture,
            random_spectra,
            single_spectrum,
            uncorrected_illumination,
            from_cube,
            allow_partial_coverage,
            size,
            scale,
            tone_curves,
            crops_per_render,
            right_offset,
            seed,
            out,
            data,
        } => {
            use hil_sim::dataset;
            let data = data::locate(data.as_deref())?;
            let t = std::time::Instant::now();
            let progress = |line: &str| eprintln!("hil-sim dataset: {line}");
            let lines = match kind {
                DatasetKind::Demosaic => {
                    let (Some(sensor), Some(patch)) = (sensor, patch) else {
                        anyhow::bail!("--kind demosaic needs --sensor (vis, nir or FILE.xml) and --patch");
                    };
                    let mut opts = dataset::DemosaicOptions::new(count, patch, seed);
                    opts.noise_scale = noise_scale;
                    if !(0.0..=1.0).contains(&retexture) {
                        anyhow::bail!("--retexture {retexture} must be a share between 0 and 1");
                    }
                    opts.retexture = retexture;
                    for (name, v) in [
                        ("--random-spectra", random_spectra),
                        ("--single-spectrum", single_spectrum),
                    ] {
                        if !(0.0..=1.0).contains(&v) {
                            anyhow::bail!("{name} {v} must be a chance between 0 and 1");
                        }
                        if v > 0.0 && retexture == 0.0 {
                            anyhow::bail!("{name} changes re-textured renders: give --retexture too");
                        }
                    }
                    opts.random_spectra = random_spectra;
                    opts.single_spectrum = single_spectrum;
                    if !(0.0..=1.0).contains(&uncorrected_illumination) {
                        anyhow::bail!(
                            "--uncorrected-illumination {uncorrected_illumination} must be a chance between 0 and 1"
                        );
                    }
                    opts.uncorrected_illumination = uncorrected_illumination;
                    let choice = dataset::SensorChoice::parse(&sensor);
                    let set = if from_cube.is_empty() {
                        if allow_partial_coverage {
                            anyhow::bail!("--allow-partial-coverage applies to --from-cube cubes");
                        }
                        dataset::demosaic_set(&choice, &data, &opts, &progress)?
                    } else {
                        if retexture > 0.0 || uncorrected_illumination > 0.0 {
                            anyhow::bail!(
                                "--retexture and --uncorrected-illumination change simulator renders; --from-cube cuts real cubes as they are"
                            );
                        }
                        dataset::demosaic_set_from_cubes(
                            &choice,
                            &data,
                            &from_cube,
                            allow_partial_coverage,
                            &opts,
                            &progress,
                        )?
                    };
                    if set.patch != patch {
                        eprintln!(
                            "hil-sim dataset: --patch {patch} rounded down to {} (multiple of the {}x{} pattern)",
                            set.patch, set.pattern.0, set.pattern.1
                        );
                    }
                    dataset::write_demosaic(&set, &out)?
                }
                DatasetKind::Stereo => {
                    let Some((h, w)) = size else {
                        anyhow::bail!("--kind stereo needs --size HxW");
                    };
                    let mut opts = dataset::StereoOptions::new(count, h, w, scale, seed);
                    opts.tone_curves = tone_curves;
                    opts.crops_per_render = crops_per_render;
                    opts.right_offset = match right_offset {
                        RightOffsetArg::None => dataset::RightOffset::None,
                        RightOffsetArg::Min => dataset::RightOffset::Min,
                        RightOffsetArg::Median => dataset::RightOffset::Median,
                    };
                    let set = dataset::stereo_set(&data, &opts, &progress)?;
                    let (lo, hi, mean) = dataset::disparity_stats(&set.disp);
                    eprintln!(
                        "hil-sim dataset: {} renders, disparity {lo:.2}..{hi:.2} (mean {mean:.2}) px at scale {scale}",
                        set.renders.len()
                    );
                    dataset::write_stereo(&set, &out)?
                }
            };
            for l in &lines {
                println!("hil-sim: wrote {l}");
            }
            println!(
                "hil-sim: dataset in {} ({:.1} s)",
                out.display(),
                t.elapsed().as_secs_f64()
            );
            Ok(())
        }
    }
}

fn parse_fault_arg(s: &str) -> Result<hil_sim::serve::FaultSpec, String> {
    hil_sim::serve::parse_fault(s).map_err(|e| format!("{e:#}"))
}
