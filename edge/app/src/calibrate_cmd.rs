//! `specfuse-edge calibrate`: stereo calibration of the rig from checkerboard image pairs.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde_json::json;
use specfuse_core::calib::CameraModel;
use specfuse_core::calibrate::band;
use specfuse_core::calibrate::detect::{detect, DetectOptions};
use specfuse_core::calibrate::mono::{MonoOptions, Pose};
use specfuse_core::calibrate::stereo::{self, CameraViews, StereoOptions};
use specfuse_core::calibrate::Board;
use specfuse_core::demosaic::{demosaic, DemosaicMethod};
use specfuse_core::image::{Cube, Plane};
use specfuse_core::pipeline::grey_from_cube;
use specfuse_core::reference::{reflectance_scaled_underflow_clamped, DarkModel};
use specfuse_core::sensor::SensorCalibration;

use crate::recording;

/// One view's detected corners.
type Corners = Vec<nalgebra::Vector2<f64>>;
/// Per image the corners (None: rejected), and the image size.
type Detected = (Vec<Option<Corners>>, (usize, usize));

#[derive(clap::Args)]
pub struct CalibrateArgs {
    /// Left (VIS) images: a glob such as 'calib/left*.png' (JPEG, PNG or PGM), sorted by name;
    /// with --left-sensor raw mosaic frames (PGM) instead.
    #[arg(long, required_unless_present = "run", conflicts_with = "run")]
    left: Option<String>,
    /// Right (NIR) images, same count and order as --left.
    #[arg(long, required_unless_present = "run", conflicts_with = "run")]
    right: Option<String>,
    /// The left camera's sensor file (XIMEA XML): --left are raw mosaics, white-referenced,
    /// demosaicked (PPID) and made grey (mean of channel-normalised bands) here.
    #[arg(long)]
    left_sensor: Option<PathBuf>,
    /// The right camera's sensor file (XIMEA XML): --right are raw mosaics.
    #[arg(long)]
    right_sensor: Option<PathBuf>,
    /// Dark and white references (raw PGM) of the left mosaic camera (without them the raw
    /// values are used as they are).
    #[arg(long)]
    left_dark: Option<PathBuf>,
    #[arg(long)]
    left_white: Option<PathBuf>,
    /// Dark and white references (raw PGM) of the right mosaic camera.
    #[arg(long)]
    right_dark: Option<PathBuf>,
    #[arg(long)]
    right_white: Option<PathBuf>,
    /// A recording folder (hil-sim render / acquire layout): raw frames
    /// `frame_*/{vis,nir}_raw.pgm`, sensors `{vis,nir}_sensor.xml`, references
    /// `{vis,nir}_{dark,white}.pgm`; left is VIS, right NIR.
    #[arg(long)]
    run: Option<PathBuf>,
    /// Per-band calibration of a mosaic camera: `left`, `right`, `both`, `left=SENSOR.xml`,
    /// `right=SENSOR.xml` or `SENSOR.xml` (the left camera's); repeatable. A sensor given
    /// here makes that side's frames raw mosaics of it. Each band's own sub-image is
    /// detected and calibrated with the principal point fixed at the broadband camera's and
    /// no tangential distortion; results in report.json `per_band`.
    #[arg(long)]
    per_band: Vec<String>,
    /// Per-band: estimate each band's board poses too (the paper's independent per-band
    /// calibration) instead of holding the broadband camera's poses of the same exposures.
    #[arg(long)]
    per_band_free_poses: bool,
    /// Per-band: also write each band's own radial distortion (k1, k2; k3 unless --no-k3)
    /// into calib.toml (`vis_band_dist` / `nir_band_dist`), so the pipeline registers
    /// every band through its own distortion as well as its focal length. For wide lenses
    /// whose distortion changes with wavelength; on long lenses the per-band k1, k2 are
    /// barely observable and applying them adds their estimation noise (report.json
    /// `per_band` lists them either way).
    #[arg(long, requires = "per_band")]
    per_band_distortion: bool,
    /// Inner corners, COLSxROWS (e.g. 9x6).
    #[arg(long)]
    board: String,
    /// Square edge length in millimetres.
    #[arg(long)]
    square_mm: f64,
    /// Keep the principal point at the image centre.
    #[arg(long)]
    fix_principal_point: bool,
    /// Keep fy = fx.
    #[arg(long)]
    fix_aspect: bool,
    /// Do not estimate tangential distortion (p1, p2), as the paper does.
    #[arg(long)]
    no_tangential: bool,
    /// Do not estimate k3 (k3 = 0): for narrow fields (long lenses), where r^6 is not observable.
    #[arg(long)]
    no_k3: bool,
    /// Calibration id written into the TOML.
    #[arg(long, default_value = "checkerboard")]
    id: String,
    /// Rig calibration to write (what the pipeline loads).
    #[arg(long)]
    out: PathBuf,
    /// JSON report to write.
    #[arg(long)]
    report: Option<PathBuf>,
}

fn expand(pattern: &str) -> Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = glob::glob(pattern)
        .with_context(|| format!("bad glob {pattern:?}"))?
        .collect::<Result<_, _>>()?;
    v.sort();
    if v.is_empty() {
        bail!("{pattern:?} matches no file");
    }
    Ok(v)
}

/// Reads an 8- or 16-bit grey (or colour, converted by Rec. 601 luma) JPEG, PNG or PGM
/// image.
pub fn read_grey(path: &Path) -> Result<Plane> {
    let c = read_channels(path)?;
    let n = c.width * c.height;
    let data = if c.bands >= 3 {
        (0..n)
            .map(|i| 0.299 * c.data[i] + 0.587 * c.data[n + i] + 0.114 * c.data[2 * n + i])
            .collect()
    } else {
        c.data[..n].to_vec()
    };
    Ok(Plane {
        width: c.width,
        height: c.height,
        data,
    })
}

/// Reads a JPEG, PNG or PGM image as a BSQ cube of its colour channels (1 or 3; alpha
/// dropped), in the file's sample values (8 or 16 bit).
pub fn read_channels(path: &Path) -> Result<specfuse_core::image::Cube> {
    use specfuse_core::image::Cube;
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    // Interleaved samples with `ch` channels per pixel -> BSQ with 1 or 3 bands.
    let planar = |w: usize, h: usize, ch: usize, px: &mut dyn Iterator<Item = f32>| -> Cube {
        let bands = if ch >= 3 { 3 } else { 1 };
        let mut c = Cube::new(w, h, bands);
        let n = w * h;
        for i in 0..n {
            for k in 0..ch {
                let v = px.next().unwrap_or(0.0);
                if k < bands {
                    c.data[k * n + i] = v;
                }
            }
        }
        c
    };
    match ext.as_str() {
        "jpg" | "jpeg" => {
            let mut dec = jpeg_decoder::Decoder::new(&bytes[..]);
            let px = dec.decode().with_context(|| format!("decoding {}", path.display()))?;
            let info = dec.info().context("JPEG info")?;
            let (w, h) = (info.width as usize, info.height as usize);
            Ok(match info.pixel_format {
                jpeg_decoder::PixelFormat::L8 => planar(w, h, 1, &mut px.iter().map(|&v| v as f32)),
                jpeg_decoder::PixelFormat::L16 => planar(
                    w,
                    h,
                    1,
                    &mut px.chunks_exact(2).map(|c| u16::from_be_bytes([c[0], c[1]]) as f32),
                ),
                jpeg_decoder::PixelFormat::RGB24 => planar(w, h, 3, &mut px.iter().map(|&v| v as f32)),
                f => bail!("{}: unsupported JPEG pixel format {f:?}", path.display()),
            })
        }
        "png" => {
            let mut dec = png::Decoder::new(&bytes[..]);
            dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
            let mut reader = dec
                .read_info()
                .with_context(|| format!("decoding {}", path.display()))?;
            let mut buf = vec![0; reader.output_buffer_size()];
            let frame = reader
                .next_frame(&mut buf)
                .with_context(|| format!("decoding {}", path.display()))?;
            let (w, h) = (frame.width as usize, frame.height as usize);
            let ch = frame.color_type.samples();
            Ok(planar(
                w,
                h,
                ch,
                &mut buf[..frame.buffer_size()].iter().map(|&v| v as f32),
            ))
        }
        "pgm" => {
            let p =
                specfuse_proto::files::decode_pgm(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
            Ok(planar(p.width, p.height, 1, &mut p.data.iter().map(|&v| v as f32)))
        }
        _ => bail!("{}: unsupported image type (JPEG, PNG or PGM)", path.display()),
    }
}

/// One camera's detections and image size.
type Side<'a> = (&'a [Option<Corners>], (usize, usize));
/// A detected corner, its residual (detected - projected) and its view.
type Residual = (nalgebra::Vector2<f64>, nalgebra::Vector2<f64>, usize);

/// `report.json` -> `report_residuals.png` beside it.
fn residuals_png_path(report: &Path) -> PathBuf {
    let stem = report
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    report.with_file_name(format!("{stem}_residuals.png"))
}

/// Draws both cameras' single-camera residuals side by side (each panel the sensor at
/// 1/2 scale, or smaller for large sensors): per detected corner a dot, and the residual
/// (detected - projected) as a line scaled so the largest is 30 panel pixels; one colour
/// per view. Returns the scale.
fn write_residuals_png(path: &Path, board: &Board, s: &stereo::StereoCalibration, sides: [Side<'_>; 2]) -> Result<f64> {
    let obj = board.points();
    // Residuals per side: (detected, residual, view).
    let mut res: Vec<Vec<Residual>> = Vec::new();
    for ((views, _), m) in sides.iter().zip([&s.left, &s.right]) {
        let mut r = Vec::new();
        for (j, (det, v)) in views.iter().flatten().zip(&m.views).enumerate() {
            for (p, d) in obj.iter().zip(det) {
                if let Some(q) = m.camera.project(v.pose.apply(p)) {
                    r.push((*d, d - q, j));
                }
            }
        }
        res.push(r);
    }
    let max_res = res.iter().flatten().map(|r| r.1.norm()).fold(1e-6, f64::max);
    let down = sides
        .iter()
        .map(|(_, (w, h))| (*w.max(h) as f64 / 1024.0).max(2.0))
        .fold(1.0, f64::max);
    let panel = |(w, h): (usize, usize)| ((w as f64 / down).ceil() as usize, (h as f64 / down).ceil() as usize);
    let (p0, p1) = (panel(sides[0].1), panel(sides[1].1));
    let (w, h) = (p0.0 + 8 + p1.0, p0.1.max(p1.1));
    let mut img = vec![255u8; w * h * 3];
    // Panel pixels per pixel of residual.
    let scale = 30.0 / max_res;
    let put = |img: &mut Vec<u8>, x: i64, y: i64, c: [u8; 3], x0: usize, pw: usize| {
        if x >= 0 && (x as usize) < pw && y >= 0 && (y as usize) < h {
            let i = (y as usize * w + x0 + x as usize) * 3;
            img[i..i + 3].copy_from_slice(&c);
        }
    };
    for y in 0..h {
        for x in p0.0..p0.0 + 8 {
            let i = (y * w + x) * 3;
            img[i..i + 3].copy_from_slice(&[128, 128, 128]);
        }
    }
    for (r, (x0, pw)) in res.iter().zip([(0, p0.0), (p0.0 + 8, p1.0)]) {
        for (d, e, j) in r {
            let hue = (*j as f64 * 0.618_034).fract() * 6.0;
            let c = {
                let f = (hue.fract() * 200.0) as u8;
                match hue as usize {
                    0 => [200, f, 0],
                    1 => [200 - f, 200, 0],
                    2 => [0, 200, f],
                    3 => [0, 200 - f, 200],
                    4 => [f, 0, 200],
                    _ => [200, 0, 200 - f],
                }
            };
            let (px, py) = (d.x / down, d.y / down);
            for dy in -1..=1 {
                for dx in -1..=1 {
                    put(
                        &mut img,
                        px.round() as i64 + dx,
                        py.round() as i64 + dy,
                        [0, 0, 0],
                        x0,
                        pw,
                    );
                }
            }
            let steps = (e.norm() * scale * 2.0).ceil().max(1.0) as usize;
            for t in 0..=steps {
                let f = t as f64 / steps as f64 * scale;
                put(
                    &mut img,
                    (px + e.x * f).round() as i64,
                    (py + e.y * f).round() as i64,
                    c,
                    x0,
                    pw,
                );
            }
        }
    }
    let file = std::fs::File::create(path).with_context(|| format!("writing {}", path.display()))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), w as u32, h as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header()?.write_image_data(&img)?;
    Ok(scale)
}

/// A raw mosaic camera: its sensor file and (optional) dark and white references.
struct Mosaic {
    sensor: SensorCalibration,
    dark: Option<Vec<u16>>,
    white: Option<Vec<u16>>,
}

impl Mosaic {
    fn new(sensor: &Path, dark: Option<&Path>, white: Option<&Path>) -> Result<Mosaic> {
        let sensor = recording::read_sensor(sensor)?;
        let read = |p: Option<&Path>| p.map(|p| recording::read_raw(p, &sensor)).transpose();
        let (dark, white) = (read(dark)?, read(white)?);
        Ok(Mosaic { sensor, dark, white })
    }

    /// Active-area size.
    fn size(&self) -> (usize, usize) {
        (self.sensor.filter_area.width, self.sensor.filter_area.height)
    }

    /// The frame as reflectance (white-referenced; saturated and unreferenced pixels NaN,
    /// underflowing ones 0), or as raw values over full scale without a white reference
    /// (minus the dark one if given).
    ///
    /// Underflow (raw at 0 or well below dark: black squares, noise) is kept as 0, not NaN
    /// as the pipeline has it: NaN would spread through demosaicing and break corner
    /// detection in dark squares (see [`reflectance_scaled_underflow_clamped`]). No
    /// exposure scaling: every band's sub-image and the grey image are normalised by their
    /// own level, so a global exposure factor cancels, and the frames of a calibration set
    /// share their settings.
    fn reflectance(&self, path: &Path) -> Result<Vec<f32>> {
        let raw = recording::read_raw(path, &self.sensor)?;
        let max = (1u32 << self.sensor.bit_depth) - 1;
        let mut refl = vec![0f32; raw.len()];
        match (&self.dark, &self.white) {
            (dark, Some(white)) => {
                let dark = match dark {
                    Some(d) => DarkModel::from_one(d),
                    None => DarkModel::from_one(&vec![0u16; raw.len()]),
                };
                let mut flags = vec![0u8; raw.len()];
                reflectance_scaled_underflow_clamped(&raw, 1.0, &dark, white, 1.0, max as u16, &mut refl, &mut flags);
            }
            (dark, None) => {
                for (i, (o, &r)) in refl.iter_mut().zip(&raw).enumerate() {
                    let d = dark.as_ref().map_or(0.0, |d| d[i] as f32);
                    *o = (r as f32 - d) / max as f32;
                }
            }
        }
        Ok(refl)
    }

    /// Grey image as the pipeline makes it: PPID demosaicing, mean of the channel-normalised
    /// bands ([`grey_from_cube`]); NaN (saturated) as 0.
    fn grey(&self, path: &Path) -> Result<Plane> {
        let refl = self.reflectance(path)?;
        let (w, h) = self.size();
        let s = &self.sensor;
        let mut cube = Cube::new(w, h, s.pattern_len());
        demosaic(
            DemosaicMethod::Ppid,
            &refl,
            w,
            h,
            s.pattern_width,
            s.pattern_height,
            &mut cube,
        );
        let mut grey = Plane::new(w, h);
        grey_from_cube(&cube, &mut grey);
        finite_or_zero(&mut grey);
        Ok(grey)
    }
}

fn finite_or_zero(p: &mut Plane) {
    p.data.iter_mut().filter(|v| !v.is_finite()).for_each(|v| *v = 0.0);
}

/// One side's frames: image files (grey or colour) or raw mosaics of a sensor.
struct Input {
    paths: Vec<PathBuf>,
    mosaic: Option<Mosaic>,
    per_band: bool,
}

impl Input {
    fn grey(&self, path: &Path) -> Result<Plane> {
        match &self.mosaic {
            Some(m) => m.grey(path),
            None => read_grey(path),
        }
    }
}

/// Both sides' inputs from the arguments (see [`CalibrateArgs`]).
fn inputs(a: &CalibrateArgs) -> Result<[Input; 2]> {
    // Per side: per-band requested, sensor given by --per-band.
    let mut pb: [(bool, Option<PathBuf>); 2] = [(false, None), (false, None)];
    for v in &a.per_band {
        let (sides, sensor): (&[usize], Option<&str>) = match v.split_once('=') {
            Some(("left", p)) => (&[0], Some(p)),
            Some(("right", p)) => (&[1], Some(p)),
            _ => match v.as_str() {
                "left" => (&[0], None),
                "right" => (&[1], None),
                "both" => (&[0, 1], None),
                p => (&[0], Some(p)),
            },
        };
        for &i in sides {
            pb[i].0 = true;
            if let Some(p) = sensor {
                pb[i].1 = Some(PathBuf::from(p));
            }
        }
    }
    let mut out = Vec::new();
    for (i, (side, cam)) in [("left", "vis"), ("right", "nir")].into_iter().enumerate() {
        let (glob, sensor, dark, white) = if i == 0 {
            (&a.left, &a.left_sensor, &a.left_dark, &a.left_white)
        } else {
            (&a.right, &a.right_sensor, &a.right_dark, &a.right_white)
        };
        let input = match &a.run {
            Some(dir) => {
                let paths: Vec<PathBuf> = recording::frame_dirs(dir)?
                    .into_iter()
                    .map(|(_, d)| d.join(format!("{cam}_raw.pgm")))
                    .collect();
                if paths.is_empty() {
                    bail!("{}: no frame_* folders", dir.display());
                }
                let f = |n: &str| dir.join(format!("{cam}_{n}"));
                let sensor = sensor.clone().or(pb[i].1.clone()).unwrap_or(f("sensor.xml"));
                let dark = dark.clone().unwrap_or(f("dark.pgm"));
                let white = white.clone().unwrap_or(f("white.pgm"));
                let opt = |p: PathBuf| p.is_file().then_some(p);
                let (dark, white) = (opt(dark), opt(white));
                Input {
                    paths,
                    mosaic: Some(Mosaic::new(&sensor, dark.as_deref(), white.as_deref())?),
                    per_band: pb[i].0,
                }
            }
            None => {
                let paths = expand(glob.as_deref().context("--left and --right (or --run) are required")?)?;
                let mosaic = match sensor.clone().or(pb[i].1.clone()) {
                    Some(s) => Some(Mosaic::new(&s, dark.as_deref(), white.as_deref())?),
                    None => {
                        if dark.is_some() || white.is_some() {
                            bail!("--{side}-dark/--{side}-white need --{side}-sensor (raw mosaic frames)");
                        }
                        None
                    }
                };
                if pb[i].0 && mosaic.is_none() {
                    bail!("--per-band {side} needs the {side} camera's sensor (--{side}-sensor or --per-band {side}=SENSOR.xml)");
                }
                Input {
                    paths,
                    mosaic,
                    per_band: pb[i].0,
                }
            }
        };
        out.push(input);
    }
    let right = out.pop().unwrap();
    let left = out.pop().unwrap();
    Ok([left, right])
}

/// One band's calibration (or why it failed).
struct BandResult {
    side: &'static str,
    band: usize,
    wavelength_nm: f64,
    fwhm_nm: f64,
    pixel_pitch_um: f64,
    broadband_fx: f64,
    views_detected: usize,
    frames: usize,
    fit: std::result::Result<specfuse_core::calibrate::mono::MonoCalibration, String>,
}

impl BandResult {
    fn to_json(&self) -> serde_json::Value {
        let base = json!({
            "side": self.side, "band": self.band, "wavelength_nm": self.wavelength_nm, "fwhm_nm": self.fwhm_nm,
            "views_detected": self.views_detected, "frames": self.frames,
        });
        let mut v = base.as_object().unwrap().clone();
        let extra = match &self.fit {
            Ok(m) => {
                let c = &m.camera;
                let mm = self.pixel_pitch_um * 1e-3;
                json!({
                    "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy,
                    "f_mm": 0.5 * (c.fx + c.fy) * mm, "fx_mm": c.fx * mm, "fy_mm": c.fy * mm,
                    "k1": c.dist[0], "k2": c.dist[1], "k3": c.dist[4],
                    "fx_vs_broadband_percent": (c.fx / self.broadband_fx - 1.0) * 100.0,
                    "rms_px": m.rms_px, "views_used": m.views.len(),
                    "std_dev": { "fx": m.std_dev[0], "fy": m.std_dev[1], "k1": m.std_dev[4] },
                })
            }
            Err(e) => json!({ "error": e, "views_used": 0 }),
        };
        v.extend(extra.as_object().unwrap().clone());
        serde_json::Value::Object(v)
    }
}

/// What the per-band calibration takes from the broadband one.
struct BandBase<'a> {
    /// The broadband single-camera calibration (principal point, start, comparison).
    camera: &'a CameraModel,
    /// Per frame the broadband board pose (None: not detected); None: free poses per band.
    poses: Option<&'a [Option<Pose>]>,
}

/// Per-band calibration of one mosaic side: every band's sub-image of every frame is
/// detected; each band is calibrated with the principal point fixed at the broadband
/// camera's, with the broadband board poses held (or, without them, free).
fn calibrate_bands(
    m: &Mosaic,
    paths: &[PathBuf],
    side: &'static str,
    board: &Board,
    opt: &DetectOptions,
    base: &BandBase<'_>,
    mono: &MonoOptions,
) -> Result<Vec<BandResult>> {
    let bbc = base.camera;
    let pp = nalgebra::Vector2::new(bbc.cx, bbc.cy);
    let broadband_fx = bbc.fx;
    let obj = board.points();
    let s = &m.sensor;
    let (w, h) = m.size();
    let (pw, ph) = (s.pattern_width, s.pattern_height);
    let nb = s.pattern_len();
    // Per band: detected views and the broadband pose of their frame.
    let mut views: Vec<Vec<Corners>> = vec![Vec::new(); nb];
    let mut poses: Vec<Vec<Pose>> = vec![Vec::new(); nb];
    let mut detected = vec![0usize; nb];
    for (j, p) in paths.iter().enumerate() {
        let pose = base.poses.map(|ps| ps[j]);
        if pose == Some(None) {
            // Held poses: a frame the broadband calibration did not use gives nothing.
            continue;
        }
        let refl = m.reflectance(p)?;
        for b in 0..nb {
            let mut sub = band::band_subimage(&refl, w, h, pw, ph, b);
            finite_or_zero(&mut sub);
            if let Ok(d) = detect(&sub, board, opt) {
                detected[b] += 1;
                let mut c = band::to_sensor(&d.corners, pw, ph, b);
                if let Some(Some(pose)) = pose {
                    // The corner order can come out turned by 180 degrees against the
                    // broadband detection (a symmetric board): match it to the broadband
                    // projection, and drop a view that matches neither way.
                    let proj: Vec<_> = obj.iter().filter_map(|x| bbc.project(pose.apply(x))).collect();
                    let dist = |c: &mut dyn Iterator<Item = &nalgebra::Vector2<f64>>| {
                        c.zip(&proj).map(|(a, q)| (a - q).norm()).sum::<f64>() / proj.len().max(1) as f64
                    };
                    let (fwd, rev) = (dist(&mut c.iter()), dist(&mut c.iter().rev()));
                    if rev < fwd {
                        c.reverse();
                    }
                    if proj.len() != c.len() || fwd.min(rev) > 0.05 * (w.max(h) as f64) {
                        continue;
                    }
                    poses[b].push(pose);
                }
                views[b].push(c);
            }
        }
    }
    let centres = s.band_centres();
    Ok(views
        .iter()
        .enumerate()
        .map(|(b, v)| BandResult {
            side,
            band: b,
            wavelength_nm: centres[b].0,
            fwhm_nm: centres[b].1,
            pixel_pitch_um: s.pixel_pitch_um,
            broadband_fx,
            views_detected: detected[b],
            frames: paths.len(),
            fit: match base.poses {
                Some(_) => band::calibrate_with_poses(board, v, &poses[b], bbc, mono),
                None => band::calibrate_fixed_pp(board, v, w, h, pp, mono),
            }
            .map_err(|e| e.to_string()),
        })
        .collect())
}

fn print_bands(bands: &[BandResult]) {
    let mut last = "";
    for b in bands {
        if b.side != last {
            last = b.side;
            println!("per-band ({last}; principal point and tangential terms fixed at the broadband camera's):");
            println!("  band      nm        fx        fy     f mm   vs bb %       k1   RMS px  views");
        }
        match &b.fit {
            Ok(m) => {
                let c = &m.camera;
                println!(
                    "  {:>4} {:>7.1} {:>9.2} {:>9.2} {:>8.3} {:>+9.3} {:>8.4} {:>8.3} {:>3}/{}",
                    b.band,
                    b.wavelength_nm,
                    c.fx,
                    c.fy,
                    0.5 * (c.fx + c.fy) * b.pixel_pitch_um * 1e-3,
                    (c.fx / b.broadband_fx - 1.0) * 100.0,
                    c.dist[0],
                    m.rms_px,
                    m.views.len(),
                    b.frames
                );
            }
            Err(e) => println!(
                "  {:>4} {:>7.1}  failed ({}/{} views detected): {e}",
                b.band, b.wavelength_nm, b.views_detected, b.frames
            ),
        }
    }
}

fn parse_board(s: &str, square_mm: f64) -> Result<Board> {
    let (a, b) = s
        .split_once(['x', 'X'])
        .with_context(|| format!("--board {s:?}: expected COLSxROWS, e.g. 9x6"))?;
    let (a, b): (usize, usize) = (a.trim().parse()?, b.trim().parse()?);
    if a < 2 || b < 2 || square_mm.is_nan() || square_mm <= 0.0 {
        bail!("--board needs at least 2x2 inner corners and --square-mm > 0");
    }
    Ok(Board::new(a, b, square_mm * 1e-3))
}

pub fn run(a: &CalibrateArgs) -> Result<()> {
    let board = parse_board(&a.board, a.square_mm)?;
    let [left, right] = inputs(a)?;
    let (lp, rp) = (&left.paths, &right.paths);
    if lp.len() != rp.len() {
        bail!(
            "--left matches {} images, --right {}; they must pair up",
            lp.len(),
            rp.len()
        );
    }
    let opt = DetectOptions::default();
    let det = |input: &Input, side: &str| -> Result<Detected> {
        let mut out = Vec::new();
        let mut size = None;
        for p in &input.paths {
            let img = input.grey(p)?;
            match size {
                None => size = Some((img.width, img.height)),
                Some(s) if s != (img.width, img.height) => {
                    bail!(
                        "{}: {}x{} differs from the first {side} image's {}x{}",
                        p.display(),
                        img.width,
                        img.height,
                        s.0,
                        s.1
                    )
                }
                _ => {}
            }
            match detect(&img, &board, &opt) {
                Ok(d) => out.push(Some(d.corners)),
                Err(e) => {
                    println!("  {side} {}: rejected: {e}", p.display());
                    out.push(None);
                }
            }
        }
        Ok((out, size.unwrap()))
    };
    let (lv, ls) = det(&left, "left")?;
    let (rv, rs) = det(&right, "right")?;
    let found = |v: &[Option<_>]| v.iter().filter(|x| x.is_some()).count();
    println!(
        "specfuse-edge calibrate: board {}x{} inner corners, {} mm squares; left {}x{}: {}/{} detected, right {}x{}: {}/{} detected",
        board.cols, board.rows, a.square_mm, ls.0, ls.1, found(&lv), lv.len(), rs.0, rs.1, found(&rv), rv.len()
    );
    let sopt = StereoOptions {
        mono: MonoOptions {
            fix_principal_point: a.fix_principal_point,
            fix_aspect: a.fix_aspect.then_some(1.0),
            tangential: !a.no_tangential,
            k3: !a.no_k3,
            ..MonoOptions::default()
        },
        ..StereoOptions::default()
    };
    let cv = |v, s: (usize, usize)| CameraViews {
        width: s.0,
        height: s.1,
        views: v,
    };
    let mut s = stereo::calibrate(&board, &cv(&lv, ls), &cv(&rv, rs), &a.id, &sopt)?;
    // A view's image by its file name, or by its folder and file name where file names
    // repeat (a run's frame_NNNNNN/vis_raw.pgm).
    let name = |paths: &[PathBuf], j: usize| {
        let file = |p: &Path| {
            p.file_name()
                .map(|f| f.to_string_lossy().into_owned())
                .unwrap_or_default()
        };
        let f = file(&paths[j]);
        if paths.iter().filter(|p| file(p) == f).count() > 1 {
            if let Some(parent) = paths[j].parent().map(file).filter(|d| !d.is_empty()) {
                return format!("{parent}/{f}");
            }
        }
        f
    };
    let cam = |c: &specfuse_core::calib::CameraModel,
               m: &specfuse_core::calibrate::mono::MonoCalibration,
               paths: &[PathBuf],
               views: &[Option<Corners>]| {
        let used: Vec<(String, &Corners)> = (0..views.len())
            .filter_map(|j| views[j].as_ref().map(|c| (name(paths, j), c)))
            .collect();
        json!({
            "rms_px": m.rms_px,
            "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy,
            "dist": c.dist,
            "views_used": m.views.len(),
            "single_camera": {
                "fx": m.camera.fx, "fy": m.camera.fy, "cx": m.camera.cx, "cy": m.camera.cy, "dist": m.camera.dist,
                "std_dev": { "fx": m.std_dev[0], "fy": m.std_dev[1], "cx": m.std_dev[2], "cy": m.std_dev[3],
                             "k1": m.std_dev[4], "k2": m.std_dev[5], "p1": m.std_dev[6], "p2": m.std_dev[7], "k3": m.std_dev[8] },
            },
            // Corners in board order (row-major from the origin corner), pixel centres at
            // integer coordinates as in OpenCV: other tools can calibrate on exactly these.
            "views": m.views.iter().zip(&used).map(|(v, (n, c))| json!({
                "image": n, "rms_px": v.rms_px, "max_px": v.max_px, "outlier": v.outlier,
                "corners_px": c.iter().map(|p| [p.x, p.y]).collect::<Vec<_>>(),
            })).collect::<Vec<_>>(),
        })
    };
    let mut per_band = Vec::new();
    for (input, side, mono, det) in [(&left, "left", &s.left, &lv), (&right, "right", &s.right, &rv)] {
        if let Some(m) = input.mosaic.as_ref().filter(|_| input.per_band) {
            // The broadband camera's board pose of every frame it detected.
            let mut it = mono.views.iter();
            let poses: Vec<Option<Pose>> = det.iter().map(|d| d.as_ref().and(it.next()).map(|v| v.pose)).collect();
            let bb = BandBase {
                camera: &mono.camera,
                poses: (!a.per_band_free_poses).then_some(&poses[..]),
            };
            per_band.extend(calibrate_bands(m, &input.paths, side, &board, &opt, &bb, &sopt.mono)?);
        }
    }
    // The pipeline registers each band with its focal length over the camera's (calib.toml
    // `vis_band_focal_scales` / `nir_band_focal_scales`), when every band of that side fitted.
    for (side, scales, dists) in [
        ("left", &mut s.rig.vis_band_focal_scales, &mut s.rig.vis_band_dist),
        ("right", &mut s.rig.nir_band_focal_scales, &mut s.rig.nir_band_dist),
    ] {
        let mut bands: Vec<&BandResult> = per_band.iter().filter(|b| b.side == side).collect();
        if bands.is_empty() {
            continue;
        }
        bands.sort_by_key(|b| b.band);
        let fitted: Option<Vec<(f64, [f64; 5])>> = bands
            .iter()
            .enumerate()
            .map(|(i, b)| {
                let m = b.fit.as_ref().ok().filter(|_| b.band == i)?;
                Some((m.camera.fx / b.broadband_fx, m.camera.dist))
            })
            .collect();
        match fitted {
            Some(v) => {
                *scales = v.iter().map(|b| b.0).collect();
                if a.per_band_distortion {
                    *dists = v.iter().map(|b| b.1).collect();
                }
            }
            None => eprintln!(
                "calibrate: not every {side} band calibrated: {} gets no per-band focal scales (the pipeline will not \
                 register that camera's bands)",
                a.out.display()
            ),
        }
    }
    s.rig
        .validate()
        .with_context(|| format!("the calibration for {}", a.out.display()))?;
    std::fs::write(&a.out, s.rig.to_toml()).with_context(|| format!("writing {}", a.out.display()))?;
    let v = &s.validation;
    let report = json!({
        "board": { "cols": board.cols, "rows": board.rows, "square_mm": a.square_mm },
        "left": cam(&s.rig.vis, &s.left, lp, &lv),
        "right": cam(&s.rig.nir, &s.right, rp, &rv),
        "stereo": {
            "rms_px": s.rms_px,
            "baseline_mm": s.baseline_mm(),
            "rotation_deg": s.rotation_deg(),
            "convergence_deg": s.convergence_deg(),
            "rotation_right_from_left": s.rig.stereo.rotation_nir_from_vis,
            "translation_right_from_left_mm": s.rig.stereo.translation_nir_from_vis_m.map(|x| x * 1e3),
            "pairs_used": s.pairs_used.iter().map(|&j| name(lp, j)).collect::<Vec<_>>(),
            "pairs_dropped": s.pairs_dropped.iter().map(|&j| name(lp, j)).collect::<Vec<_>>(),
            "pairs_flipped": s.pairs_flipped.iter().map(|&j| name(lp, j)).collect::<Vec<_>>(),
        },
        "validation": v,
        "per_band": per_band.iter().map(|b| b.to_json()).collect::<Vec<_>>(),
    });
    if let Some(r) = &a.report {
        std::fs::write(r, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", r.display()))?;
        let png = residuals_png_path(r);
        let scale = write_residuals_png(&png, &board, &s, [(&lv, ls), (&rv, rs)])?;
        println!(
            "residuals: {} (detected corners at 1/2 scale or less, residual vectors x{scale:.0})",
            png.display()
        );
    }
    for (side, c, m) in [
        ("left (VIS)", &s.rig.vis, &s.left),
        ("right (NIR)", &s.rig.nir, &s.right),
    ] {
        println!(
            "{side}: single-camera RMS {:.3} px over {} views; fx {:.2} fy {:.2} cx {:.2} cy {:.2}; k1 {:.4} k2 {:.4} p1 {:.5} p2 {:.5} k3 {:.4}",
            m.rms_px, m.views.len(), c.fx, c.fy, c.cx, c.cy, c.dist[0], c.dist[1], c.dist[2], c.dist[3], c.dist[4]
        );
        let out: Vec<usize> = m
            .views
            .iter()
            .enumerate()
            .filter(|(_, v)| v.outlier)
            .map(|(j, _)| j)
            .collect();
        if !out.is_empty() {
            println!("  outlier views (index among detected): {out:?}");
        }
    }
    println!(
        "stereo: RMS {:.3} px over {} pairs; baseline {:.2} mm; rotation {:.3} deg; convergence {:.3} deg",
        s.rms_px,
        s.pairs_used.len(),
        s.baseline_mm(),
        s.rotation_deg(),
        s.convergence_deg()
    );
    println!(
        "validation: neighbour distance RMS {:.3} mm (max {:.3}); diagonal RMS {:.3} mm (max {:.3}); planarity RMS {:.3} mm (max {:.3})",
        v.neighbour_distance_rms_mm,
        v.neighbour_distance_max_mm,
        v.diagonal_distance_rms_mm,
        v.diagonal_distance_max_mm,
        v.planarity_rms_mm,
        v.planarity_max_mm
    );
    print_bands(&per_band);
    println!(
        "wrote {}{}",
        a.out.display(),
        a.report
            .as_ref()
            .map(|r| format!(" and {}", r.display()))
            .unwrap_or_default()
    );
    Ok(())
}
