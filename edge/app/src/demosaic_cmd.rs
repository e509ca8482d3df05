//! `specfuse-edge demosaic` (one raw frame to a cube) and `specfuse-edge eval demosaic`
//! (the standard evaluation protocol against a hyperspectral cube).

use std::path::Path;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use hil_sim::mosaic_io::{integrator, read_cube, read_sensor, write_sorted_cube};
use specfuse_core::demosaic::DemosaicMethod;

use crate::nn_cmd::{DemosaicChoice, DemosaicRunner, NnArgs};
use specfuse_core::image::Cube;
use specfuse_core::metrics;
use specfuse_core::reference::{reflectance_scaled, scaling_exposures, sidecar_path, DarkModel, WHITE_SATURATED};
use specfuse_core::sensor::SensorCalibration;
use specfuse_proto::files::{read_pgm, write_envi, EnviHeader, Pgm};

use crate::recording::{self, read_sidecar};

/// Reads a PGM; a full-sensor frame is cut to the filter area, any other size is taken
/// as the active area itself.
fn read_active(path: &Path, cal: &SensorCalibration) -> Result<Pgm> {
    let pgm = read_pgm(path).with_context(|| format!("reading {}", path.display()))?;
    let fa = cal.filter_area;
    if (pgm.width, pgm.height) == (cal.width_px, cal.height_px)
        && (fa.width, fa.height) != (cal.width_px, cal.height_px)
    {
        let mut data = Vec::with_capacity(fa.width * fa.height);
        for y in fa.offset_y..fa.offset_y + fa.height {
            data.extend_from_slice(&pgm.data[y * pgm.width + fa.offset_x..][..fa.width]);
        }
        return Ok(Pgm {
            width: fa.width,
            height: fa.height,
            maxval: pgm.maxval,
            data,
        });
    }
    if pgm.width < cal.pattern_width || pgm.height < cal.pattern_height {
        bail!(
            "{}: {}x{} is smaller than the mosaic pattern",
            path.display(),
            pgm.width,
            pgm.height
        );
    }
    Ok(pgm)
}

/// `specfuse-edge demosaic`.
pub fn demosaic_file(
    sensor: &Path,
    method: DemosaicChoice,
    nn: &NnArgs,
    input: &Path,
    out: &Path,
    dark: Option<&Path>,
    white: Option<&Path>,
    correct: Option<&str>,
) -> Result<()> {
    let cal = read_sensor(sensor)?;
    let correction = correct
        .map(|m| crate::correction_cmd::correction_of(&cal, sensor, m))
        .transpose()?;
    let raw = read_active(input, &cal)?;
    let (w, h) = (raw.width, raw.height);
    let n = w * h;
    let reference = |p: &Path, what: &str| -> Result<Vec<u16>> {
        let r = read_active(p, &cal)?;
        if (r.width, r.height) != (w, h) {
            bail!(
                "{what} {}: {}x{}, the raw frame is {w}x{h}",
                p.display(),
                r.width,
                r.height
            );
        }
        Ok(r.data)
    };
    let dark = dark
        .map(|p| Ok::<_, anyhow::Error>((p, reference(p, "dark reference")?)))
        .transpose()?;
    let white = white
        .map(|p| Ok::<_, anyhow::Error>((p, reference(p, "white reference")?)))
        .transpose()?;
    let mut src = vec![0f32; n];
    let (radiometry, unit, flagged) = if dark.is_none() && white.is_none() {
        let inv = 1.0 / raw.maxval.max(1) as f32;
        for (s, &v) in src.iter_mut().zip(&raw.data) {
            *s = v as f32 * inv;
        }
        (format!("raw DN / {}", raw.maxval), "raw", None)
    } else {
        let (radiometry, flagged) = referenced(input, &raw, dark, white, &mut src)?;
        (radiometry, "reflectance", Some(flagged))
    };
    let mut cube = Cube::new(w, h, cal.pattern_len());
    let mut runner = DemosaicRunner::new(nn);
    runner.prepare(method, &cal)?;
    let t = Instant::now();
    runner.run(method, &src, w, h, &cal, &mut cube)?;
    let ms = t.elapsed().as_secs_f64() * 1e3;
    let description = format!(
        "specfuse-edge demosaic {method} of {} ({unit}: {radiometry}), sensor {}",
        input.display(),
        cal.sensor_id
    );
    let bands = match (&correction, correct) {
        (Some(c), Some(name)) => {
            let d = format!("{description}, corrected by {name} to its virtual bands");
            crate::correction_cmd::write_corrected(out, c, w, h, &cube.data, d)?;
            c.len()
        }
        _ => {
            write_sorted_cube(out, &cal, w, h, &cube.data, description)?;
            cal.pattern_len()
        }
    };
    println!(
        "specfuse-edge: {} ({w}x{h}x{bands}, {method}, {ms:.0} ms, {unit}{}{})",
        out.display(),
        flagged.map_or(String::new(), |k| format!(
            ", {k} saturated/underflowing/unreferenced pixels NaN"
        )),
        if correction.is_some() {
            ", spectrally corrected"
        } else {
            ""
        }
    );
    Ok(())
}

/// Reflectance of `raw` (the frame at `input`) with its dark and/or white references
/// (path, data) into `dst`, as the pipeline computes it
/// ([`specfuse_core::reference::reflectance_scaled`]): the dark (one frame) taken as
/// exposure-independent, the white scaled by the frame's exposure over the white's, both
/// read from the metadata sidecars (`X.toml` beside `X.pgm`, read as `process` reads a
/// recording's); flagged (saturated, underflowing, unreferenced) pixels NaN. A missing
/// sidecar is reported once on stderr and the exposures are then taken as equal; the
/// stale-reference warnings go to stderr. No dark: 0; no white: full scale (`maxval`).
/// Returns the description of the radiometry and the number of flagged pixels.
fn referenced(
    input: &Path,
    raw: &Pgm,
    dark: Option<(&Path, Vec<u16>)>,
    white: Option<(&Path, Vec<u16>)>,
    dst: &mut [f32],
) -> Result<(String, usize)> {
    let n = raw.data.len();
    let frame_meta = read_sidecar(input)?;
    let meta_of = |r: &Option<(&Path, Vec<u16>)>| r.as_ref().map(|(p, _)| read_sidecar(p)).transpose();
    let (dark_meta, white_meta) = (meta_of(&dark)?.flatten(), meta_of(&white)?.flatten());
    let missing: Vec<String> = [
        (Some(input), frame_meta.is_some()),
        (dark.as_ref().map(|d| d.0), dark_meta.is_some()),
        (white.as_ref().map(|w| w.0), white_meta.is_some()),
    ]
    .into_iter()
    .filter_map(|(p, has)| p.filter(|_| !has))
    .map(|p| sidecar_path(p).display().to_string())
    .collect();
    if !missing.is_empty() {
        let mut lost = Vec::new();
        if white.is_some() && (frame_meta.is_none() || white_meta.is_none()) {
            lost.push("no exposure scaling (the frame is taken to be at the white reference's exposure)".to_string());
        }
        if frame_meta.is_none() {
            lost.push("no stale-reference check".to_string());
        } else {
            for (what, r, m) in [
                ("dark", dark.is_some(), &dark_meta),
                ("white", white.is_some(), &white_meta),
            ] {
                if r && m.is_none() {
                    lost.push(format!("no stale-reference check of the {what} reference"));
                }
            }
        }
        eprintln!(
            "specfuse-edge demosaic: no metadata sidecar {}: {}",
            missing.join(", "),
            lost.join("; ")
        );
    }
    if let Some(frame) = &frame_meta {
        let refs = [
            ("dark".to_string(), dark_meta.as_ref()),
            ("white".to_string(), white_meta.as_ref()),
        ];
        for w in recording::stale_warnings_of(frame, &refs) {
            eprintln!("specfuse-edge demosaic: warning: {w}");
        }
    }
    let dark_model = match &dark {
        Some((_, d)) => DarkModel::from_one(d),
        None => DarkModel::from_one(&vec![0; n]),
    };
    let mut flags = vec![0u8; n];
    let description = match &white {
        Some((_, white)) => {
            let (t_us, t_white_us) = scaling_exposures(
                frame_meta.as_ref().map(|m| m.exposure_us),
                white_meta.as_ref().map(|m| m.exposure_us),
            );
            reflectance_scaled(
                &raw.data,
                t_us,
                &dark_model,
                white,
                t_white_us,
                raw.maxval,
                dst,
                &mut flags,
            );
            if t_us == t_white_us {
                "(raw - dark) / (white - dark)".to_string()
            } else {
                format!("(raw - dark) / ((white - dark) x {t_us} us / {t_white_us} us)")
            }
        }
        None => {
            // Full scale stands in for the white: it is no measured reference, so it cannot
            // be saturated itself (WHITE_SATURATED does not apply); exposure is irrelevant.
            let full = vec![raw.maxval; n];
            reflectance_scaled(&raw.data, 1.0, &dark_model, &full, 1.0, raw.maxval, dst, &mut flags);
            for i in 0..n {
                flags[i] &= !WHITE_SATURATED;
                if flags[i] == 0 {
                    let d = dark_model.at(i, 1.0);
                    dst[i] = (raw.data[i] as f32 - d) / (raw.maxval as f32 - d);
                }
            }
            format!("(raw - dark) / ({} - dark)", raw.maxval)
        }
    };
    let flagged = flags.iter().filter(|&&f| f != 0).count();
    Ok((
        format!("{description}, saturated, underflowing and unreferenced pixels NaN"),
        flagged,
    ))
}

/// One row of the evaluation table.
struct Row {
    method: DemosaicChoice,
    psnr: f64,
    ssim: f64,
    sam: f64,
    mpix_s: f64,
    full_ms: f64,
}

/// Fastest of `runs` timed calls, seconds.
fn best_of(runs: usize, mut f: impl FnMut()) -> f64 {
    (0..runs)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

/// The factor that brings a mosaic whose 99.9th percentile lies above white-referenced
/// reflectance (1.5) down to 1 at that percentile; `None` for a mosaic already in that range
/// (or without finite samples).
fn reflectance_scale(mosaic: &[f32]) -> Option<f32> {
    let p = hil_sim::mosaic::quantile(mosaic, 0.999);
    (p > 1.5).then(|| 1.0 / p)
}

/// `specfuse-edge eval demosaic`.
pub fn eval_demosaic(
    cube_path: &Path,
    sensor: &Path,
    methods: &[DemosaicChoice],
    allow_partial: bool,
    noise_scale: f64,
    nn: &NnArgs,
    save: Option<&Path>,
) -> Result<()> {
    if !(noise_scale >= 0.0 && noise_scale.is_finite()) {
        bail!("--noise-scale {noise_scale} must be a non-negative number");
    }
    let cal = read_sensor(sensor)?;
    let mut cube = read_cube(cube_path)?;
    let bi = integrator(&cal, sensor, &cube, cube_path, allow_partial)?;
    let (w, h, pw, ph) = (cube.width, cube.height, cal.pattern_width, cal.pattern_height);
    if w < 11 || h < 11 || w < pw || h < ph {
        bail!(
            "{}: {w}x{h} is too small to score (SSIM needs 11x11)",
            cube_path.display()
        );
    }
    let mut mosaic = vec![0f32; w * h];
    bi.mosaic(&cube.data, w, h, &mut mosaic);
    // The networks (and the noise model) take white-referenced reflectance, about 0..1.3. A
    // cube in other units (camera counts, radiance, 8-bit) is scaled into that range; the
    // scores do not change for the linear methods (PSNR is relative to the reference's peak).
    if let Some(s) = reflectance_scale(&mosaic) {
        eprintln!(
            "specfuse-edge: {}: the mosaic reaches {:.4} (99.9th percentile), beyond white-referenced reflectance; cube scaled by {s:.4e} so that it is 1 (the networks' input range)",
            cube_path.display(),
            1.0 / s
        );
        cube.data.iter_mut().for_each(|v| *v *= s);
        mosaic.iter_mut().for_each(|v| *v *= s);
    }
    if noise_scale > 0.0 {
        // The sensor noise of the networks' training sets (hil_sim::dataset): shot + read
        // noise in white-referenced units, seeded, on the mosaic only.
        let mut rng = hil_sim::rng::Rng::new(&[0x6e6f_6973, w as u64, h as u64]);
        for v in &mut mosaic {
            *v = (*v as f64 + hil_sim::dataset::noise_sigma(*v, noise_scale) * rng.normal()) as f32;
        }
    }
    let mut reference = Cube::new(w, h, bi.bands);
    bi.reference(&cube.data, w, h, &mut reference.data);
    let peak = metrics::peak(&reference);
    if let Some(dir) = save {
        std::fs::create_dir_all(dir).with_context(|| format!("--save {}: creating the folder", dir.display()))?;
        let what = format!("{} on sensor {}", cube_path.display(), cal.sensor_id);
        write_sorted_cube(
            &dir.join("reference.hdr"),
            &cal,
            w,
            h,
            &reference.data,
            format!("eval demosaic reference: band-integrated {what}"),
        )?;
        let header = EnviHeader {
            samples: w,
            lines: h,
            bands: 1,
            wavelength: Vec::new(),
            fwhm: Vec::new(),
            description: format!(
                "eval demosaic mosaic of {what} (white-referenced, noise x{noise_scale}); band row*{pw}+col at (y%{ph}, x%{pw})"
            ),
            band_names: vec!["mosaic".into()],
        };
        let path = dir.join("mosaic.hdr");
        write_envi(&path, &header, &mosaic).with_context(|| format!("writing {}", path.display()))?;
    }
    // A full-sensor mosaic for timing: the evaluation mosaic tiled.
    let (fw, fh) = (cal.filter_area.width, cal.filter_area.height);
    let full: Vec<f32> = (0..fw * fh)
        .map(|i| mosaic[((i / fw) % h) * w + (i % fw) % w])
        .collect();
    let mut d = DemosaicRunner::new(nn);
    let mut out = Cube::new(w, h, bi.bands);
    let mut full_out = Cube::new(fw, fh, bi.bands);
    let mut rows = Vec::new();
    for &m in methods {
        d.prepare(m, &cal)?;
        let mut failed = None;
        let secs = best_of(3, || {
            if let Err(e) = d.run(m, &mosaic, w, h, &cal, &mut out) {
                failed = Some(e);
            }
        });
        let full_secs = best_of(2, || {
            if let Err(e) = d.run(m, &full, fw, fh, &cal, &mut full_out) {
                failed = Some(e);
            }
        });
        if let Some(e) = failed {
            return Err(e.context(format!("demosaicing with {m}")));
        }
        if let Some(dir) = save {
            write_sorted_cube(
                &dir.join(format!("{m}.hdr")),
                &cal,
                w,
                h,
                &out.data,
                format!("eval demosaic: {m} on {}", cube_path.display()),
            )?;
        }
        rows.push(Row {
            method: m,
            psnr: metrics::psnr(&out, &reference, peak),
            ssim: metrics::ssim(&out, &reference, peak),
            sam: metrics::sam_deg(&out, &reference),
            mpix_s: (w * h) as f64 / secs / 1e6,
            full_ms: full_secs * 1e3,
        });
    }
    let base = rows
        .iter()
        .find(|r| r.method == DemosaicChoice::Classic(DemosaicMethod::Bilinear))
        .map(|r| r.psnr);
    println!(
        "specfuse-edge eval demosaic: {} ({w}x{h}, {} bands {:.0}-{:.0} nm) on sensor {} ({pw}x{ph}, responses need {:.0}-{:.0} nm); {}\
         reference = band-integrated cube, PSNR peak {peak:.4}, SSIM Gaussian 11x11 sigma 1.5 (mean over bands); classic methods on one thread, cnn with ONNX Runtime's threads",
        cube_path.display(),
        cube.wavelengths.len(),
        cube.wavelengths.iter().copied().fold(f64::INFINITY, f64::min),
        cube.wavelengths.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        cal.sensor_id,
        bi.required_nm.0,
        bi.required_nm.1,
        if noise_scale > 0.0 {
            format!("mosaic with sensor noise x{noise_scale} (shot + read, hil_sim::dataset::noise_sigma); ")
        } else {
            "noise-free mosaic; ".to_string()
        }
    );
    println!("| method | PSNR dB | vs bilinear dB | SSIM | SAM deg | Mpixel/s | ms per {fw}x{fh} frame |");
    println!("|---|---:|---:|---:|---:|---:|---:|");
    for r in &rows {
        let delta = base
            .map(|b| format!("{:+.2}", r.psnr - b))
            .unwrap_or_else(|| "-".into());
        println!(
            "| {} | {:.2} | {delta} | {:.4} | {:.3} | {:.1} | {:.0} |",
            r.method, r.psnr, r.ssim, r.sam, r.mpix_s, r.full_ms
        );
    }
    Ok(())
}

/// Parses `a,b,c` method lists (default: all).
pub fn parse_methods(list: Option<&str>) -> Result<Vec<DemosaicMethod>> {
    match list {
        None => Ok(DemosaicMethod::ALL.to_vec()),
        Some(s) => s
            .split(',')
            .filter(|p| !p.trim().is_empty())
            .map(|p| p.parse::<DemosaicMethod>().map_err(anyhow::Error::from))
            .collect(),
    }
}

/// Parses `a,b,c` lists of any demosaicing method, `cnn` included (default: the classic ones).
pub fn parse_choices(list: Option<&str>) -> Result<Vec<DemosaicChoice>> {
    match list {
        None => Ok(DemosaicMethod::ALL
            .iter()
            .map(|&m| DemosaicChoice::Classic(m))
            .collect()),
        Some(s) => s
            .split(',')
            .filter(|p| !p.trim().is_empty())
            .map(|p| p.trim().parse::<DemosaicChoice>().map_err(anyhow::Error::msg))
            .collect(),
    }
}

/// `specfuse-edge eval ...`: evaluation protocols.
#[derive(clap::Subcommand)]
pub enum EvalCmd {
    /// Mosaic a hyperspectral cube with a sensor's responses (as `hil-sim mosaic`),
    /// demosaic with each method and score against the band-integrated reference.
    Demosaic {
        /// ENVI cube (float32 BSQ as written here, or a camera's or ENVI's u8/i16/u16/i32/u32/f64, BSQ/BIL/BIP) with `wavelength` (nm or micrometres) covering the sensor's responses.
        #[arg(long)]
        cube: std::path::PathBuf,
        /// XIMEA sensor calibration file.
        #[arg(long)]
        sensor: std::path::PathBuf,
        /// Comma-separated methods, `cnn` included (default: all classic methods).
        #[arg(long)]
        methods: Option<String>,
        /// Accept a cube that does not cover the responses (spectrum held at its ends).
        #[arg(long)]
        allow_partial_coverage: bool,
        /// Add the sensor noise of the networks' training sets to the mosaic, times this
        /// (0: the noise-free protocol of the MSFA literature).
        #[arg(long, default_value_t = 0.0)]
        noise_scale: f64,
        /// Also write the reference (`reference.hdr`), the mosaic (`mosaic.hdr`) and each
        /// method's cube (`METHOD.hdr`, ascending wavelength) into this folder, as ENVI float32.
        #[arg(long)]
        save: Option<std::path::PathBuf>,
        #[command(flatten)]
        nn: NnArgs,
    },
    /// Disparity methods side by side on pairs with ground truth (Middlebury, with
    /// cross-spectral tone curves; hil-sim stereo datasets).
    Disparity(Box<crate::disparity_eval::EvalDisparityArgs>),
    /// Mosaic a cube, demosaic, and score the bands with and without the unit's
    /// correction matrix against the cube smoothed by each band's Gaussian.
    Correction {
        /// ENVI cube (float32 BSQ as written here, or a camera's or ENVI's u8/i16/u16/i32/u32/f64, BSQ/BIL/BIP) with `wavelength` (nm or micrometres) covering the sensor's responses.
        #[arg(long)]
        cube: std::path::PathBuf,
        /// XIMEA sensor calibration file with a correction matrix.
        #[arg(long)]
        sensor: std::path::PathBuf,
        /// The matrix's name.
        #[arg(long, default_value = "hsi_reflectance")]
        matrix: String,
        /// Comma-separated demosaicing methods (default: bilinear,ppid).
        #[arg(long, default_value = "bilinear,ppid")]
        methods: String,
        /// Accept a cube that does not cover the responses (spectrum held at its ends).
        #[arg(long)]
        allow_partial_coverage: bool,
    },
}

impl EvalCmd {
    pub fn run(self) -> Result<()> {
        match self {
            EvalCmd::Demosaic {
                cube,
                sensor,
                methods,
                allow_partial_coverage,
                noise_scale,
                save,
                nn,
            } => eval_demosaic(
                &cube,
                &sensor,
                &parse_choices(methods.as_deref())?,
                allow_partial_coverage,
                noise_scale,
                &nn,
                save.as_deref(),
            ),
            EvalCmd::Disparity(a) => crate::disparity_eval::run(&a),
            EvalCmd::Correction {
                cube,
                sensor,
                matrix,
                methods,
                allow_partial_coverage,
            } => crate::correction_cmd::eval_correction(
                &cube,
                &sensor,
                &matrix,
                &parse_methods(Some(&methods))?,
                allow_partial_coverage,
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::reflectance_scale;

    #[test]
    fn only_mosaics_beyond_reflectance_are_scaled_and_to_one_at_the_99_9th_percentile() {
        // 10,000 samples 0..0.9999: reflectance, left as it is.
        let refl: Vec<f32> = (0..10_000).map(|i| i as f32 / 10_000.0).collect();
        assert_eq!(reflectance_scale(&refl), None);
        // The same in 12-bit counts, with unknown samples: scaled so that the 99.9th
        // percentile (9990 of 10,000 samples) becomes 1.
        let mut counts: Vec<f32> = refl.iter().map(|v| v * 4095.0).collect();
        counts.extend([f32::NAN; 10]);
        let s = reflectance_scale(&counts).expect("counts are scaled");
        let p = 0.999 * 4095.0;
        assert!((s * p - 1.0).abs() < 1e-3, "scale {s}: percentile maps to {}", s * p);
        assert_eq!(reflectance_scale(&[f32::NAN; 4]), None);
        assert_eq!(reflectance_scale(&[]), None);
    }
}
