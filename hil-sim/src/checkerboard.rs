//! The checkerboard calibration scene (`kind = "checkerboard"`): a planar printed board
//! (Llanos et al.'s measured "Large chequerboard" white and black reflectances) in a
//! different pose every frame, seen by both cameras, for `specfuse-edge calibrate`.
//!
//! Board frame: the board's centre at the pose's origin, x along the `cols` inner
//! corners, y along the `rows`, z into the board. Squares are box-filtered over the pixel
//! footprint (analytic area coverage), so edges are anti-aliased without extra rays and
//! corner positions are unbiased. Outside the printed squares the board is white (its
//! margin), which covers the whole plane.
//!
//! Poses are drawn per frame from the scene seed: distance within `distance_range_m`,
//! tilt up to `max_tilt_deg` in a random direction, in-plane roll up to `max_roll_deg`
//! and a shift as large as keeps every inner corner (with a half-square margin)
//! `border_margin_px` inside both images, so the corners reach the image borders.

use std::path::Path;

use anyhow::{Context, Result};
use nalgebra::{Matrix3, Vector2, Vector3};
use serde::{Deserialize, Serialize};
use specfuse_core::calib::rotation_axis_angle;
use specfuse_core::image::{Cube, Plane};
use specfuse_core::pipeline::{grey_from_cube, Camera};
use specfuse_core::reference::{reflectance_scaled_underflow_clamped, DarkModel};
use specfuse_core::sensor::SensorCalibration;
use specfuse_proto::files::{write_atomic, write_pgm};

use crate::data::Table;
use crate::render::{paper_rig, Mix, RawFrame, RigCamera, Simulator};
use crate::rng::Rng;
use crate::scene::Scene;
use crate::spectra::{on_grid, Spectrum};

/// Geometry of the printed board and the range of its poses (the `[board]` table of a
/// scene file).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoardSpec {
    /// Inner corners along the board's longer axis and its shorter axis.
    pub cols: usize,
    pub rows: usize,
    /// Square edge length, millimetres.
    pub square_mm: f64,
    /// Distance of the board's centre from the rig, metres (uniform in this range).
    pub distance_range_m: [f64; 2],
    /// Largest tilt of the board's normal from the rig's axis, degrees.
    pub max_tilt_deg: f64,
    /// Largest in-plane rotation, degrees (kept small so the corner ordering is the same
    /// in both cameras).
    pub max_roll_deg: f64,
    /// Every inner corner stays at least this far (pixels) plus half a square inside
    /// both images.
    pub border_margin_px: f64,
    /// Longitudinal chromatic aberration of both lenses as seen in the image: each band's
    /// focal length is `f * (1 + chromatic_focal_per_nm * (centre_nm - 550))` (its nominal
    /// centre wavelength; `f` of `calibration.toml`). 0 (the default): no aberration.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub chromatic_focal_per_nm: f64,
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

/// Reference wavelength of [`BoardSpec::chromatic_focal_per_nm`], nm.
pub const CHROMATIC_REFERENCE_NM: f64 = 550.0;

/// Per band of `sensor` the focal-length scale of the scene's lens (all 1 without chromatic
/// aberration: `Scene::chromatic_focal_per_nm`, else the board's).
pub fn focal_scales(scene: &Scene, sensor: &SensorCalibration) -> Vec<f64> {
    let k = if scene.chromatic_focal_per_nm != 0.0 {
        scene.chromatic_focal_per_nm
    } else {
        scene.board.as_ref().map_or(0.0, |b| b.chromatic_focal_per_nm)
    };
    sensor
        .band_centres()
        .iter()
        .map(|&(nm, _)| {
            if k == 0.0 || !nm.is_finite() {
                1.0
            } else {
                1.0 + k * (nm - CHROMATIC_REFERENCE_NM)
            }
        })
        .collect()
}

/// The pixel of the unscaled camera `model` whose ray a band with focal scale `s` sees at
/// `(x, y)`: scaling fx, fy by `s` (principal point and distortion kept) is the same as
/// looking up the unscaled model at `c + (x - c) / s`.
pub fn scaled_pixel(model: &specfuse_core::calib::CameraModel, s: f64, x: f64, y: f64) -> (f64, f64) {
    if s == 1.0 {
        return (x, y);
    }
    (model.cx + (x - model.cx) / s, model.cy + (y - model.cy) / s)
}

impl Default for BoardSpec {
    /// 9x6 inner corners, 3 mm squares (a 30 x 21 mm board in the 4.5 x 2.4 cm field at 30 cm).
    fn default() -> Self {
        BoardSpec {
            cols: 9,
            rows: 6,
            square_mm: 3.0,
            distance_range_m: [0.25, 0.35],
            max_tilt_deg: 35.0,
            max_roll_deg: 12.0,
            border_margin_px: 16.0,
            chromatic_focal_per_nm: 0.0,
        }
    }
}

impl BoardSpec {
    pub fn validate(&self) -> Result<()> {
        let [d0, d1] = self.distance_range_m;
        if self.cols < 2 || self.rows < 2 || self.cols < self.rows {
            anyhow::bail!("board: need cols >= rows >= 2 inner corners");
        }
        if !(self.square_mm > 0.0 && self.square_mm < 50.0) {
            anyhow::bail!("board: square_mm = {} must be within 0-50", self.square_mm);
        }
        if !(0.15 <= d0 && d0 <= d1 && d1 <= 0.6) {
            anyhow::bail!("board: distance_range_m must be increasing within 0.15-0.6 m");
        }
        if self.chromatic_focal_per_nm.is_nan() || self.chromatic_focal_per_nm.abs() > 1e-3 {
            anyhow::bail!("board: chromatic_focal_per_nm must be within +-0.001");
        }
        if !(0.0..=60.0).contains(&self.max_tilt_deg) || !(0.0..=45.0).contains(&self.max_roll_deg) {
            anyhow::bail!("board: max_tilt_deg must be within 0-60 and max_roll_deg within 0-45");
        }
        Ok(())
    }

    fn square_m(&self) -> f64 {
        self.square_mm * 1e-3
    }

    /// Board-frame position (metres, centre at the origin) of inner corner `k` in
    /// `specfuse_core::calibrate::Board` order (row-major, `cols` per row).
    pub fn corner(&self, k: usize) -> Vector3<f64> {
        let s = self.square_m();
        Vector3::new(
            ((k % self.cols) as f64 - (self.cols as f64 - 1.0) / 2.0) * s,
            ((k / self.cols) as f64 - (self.rows as f64 - 1.0) / 2.0) * s,
            0.0,
        )
    }
}

/// The board of a scene (its `[board]` table or the default).
pub fn board_of(scene: &Scene) -> BoardSpec {
    scene.board.clone().unwrap_or_default()
}

/// White and black spectra of the printed board (Llanos et al.'s "Large chequerboard").
pub fn spectra(data: &Path) -> Result<Vec<Spectrum>> {
    let path = data.join("spectra/reflectance_colorchecker_llanos_350_2500nm.csv");
    let t = Table::read(&path)?;
    ["Large chequerboard (white)", "Large chequerboard (black)"]
        .iter()
        .map(|name| {
            let c = t.col(name).with_context(|| path.display().to_string())?;
            let (xs, ys) = t.xy(0, c);
            Ok(on_grid(&xs, &ys))
        })
        .collect()
}

/// Index of the white and black spectra in [`spectra`].
const WHITE: u32 = 0;
const BLACK: u32 = 1;

fn corners_inside(board: &BoardSpec, cams: &[&RigCamera], centre: Vector3<f64>, r: &Matrix3<f64>) -> bool {
    let h = board.square_m() / 2.0;
    for cam in cams {
        for k in 0..board.cols * board.rows {
            let c = board.corner(k);
            for d in [[-h, -h], [h, -h], [-h, h], [h, h]] {
                let p = centre + r * (c + Vector3::new(d[0], d[1], 0.0));
                match cam.model.project(cam.camera_from_rig(p)) {
                    Some(q) if cam.model.contains(q.x, q.y, board.border_margin_px) => {}
                    _ => return false,
                }
            }
        }
    }
    true
}

/// Pose of the board at `frame`: centre (rig frame, metres) and rotation (rig from board).
pub fn pose(scene: &Scene, frame: u64) -> (Vector3<f64>, Matrix3<f64>) {
    let board = board_of(scene);
    let (vis, nir) = paper_rig();
    let mut rng = Rng::new(&[scene.seed, 0xB0A2D, frame]);
    let [d0, d1] = board.distance_range_m;
    let mut fallback = None;
    for attempt in 0..4000 {
        let z = d0 + (d1 - d0) * rng.uniform();
        let tilt = board.max_tilt_deg.to_radians() * rng.uniform().sqrt();
        let dir = rng.uniform() * std::f64::consts::TAU;
        let roll = board.max_roll_deg.to_radians() * (2.0 * rng.uniform() - 1.0);
        let r = rotation_axis_angle(Vector3::new(dir.cos(), dir.sin(), 0.0), tilt)
            * rotation_axis_angle(Vector3::z(), roll);
        // Field of view at z: 4.5 x 2.4 cm at 30 cm; shifts up to the whole half field.
        let (hx, hy) = (0.075 * z, 0.04 * z);
        let shrink = if attempt < 2000 { 1.0 } else { 0.3 };
        let centre = Vector3::new(
            hx * shrink * (2.0 * rng.uniform() - 1.0),
            hy * shrink * (2.0 * rng.uniform() - 1.0),
            z,
        );
        if corners_inside(&board, &[&vis, &nir], centre, &r) {
            return (centre, r);
        }
        if fallback.is_none() && corners_inside(&board, &[&vis, &nir], Vector3::new(0.0, 0.0, z), &Matrix3::identity())
        {
            fallback = Some((Vector3::new(0.0, 0.0, z), Matrix3::identity()));
        }
    }
    fallback.unwrap_or((Vector3::new(0.0, 0.0, scene.distance_m), Matrix3::identity()))
}

/// Frames whose poses [`Prepared`] computes up front (later ones are drawn per call).
const PREPARED_FRAMES: u64 = 128;

/// What the renderer keeps of a checkerboard scene: the board, the pixel footprint and
/// the poses of the first frames (drawing a pose takes rejection sampling).
pub struct Prepared {
    pub spec: BoardSpec,
    pub footprint_m: f64,
    poses: Vec<(Vector3<f64>, Matrix3<f64>)>,
    /// Dark and white references of the VIS and NIR cameras, made on first use.
    references: std::sync::OnceLock<[(RawFrame, RawFrame); 2]>,
}

impl Prepared {
    pub fn new(scene: &Scene) -> Self {
        Prepared {
            spec: board_of(scene),
            footprint_m: footprint_m(scene),
            poses: (0..PREPARED_FRAMES).map(|f| pose(scene, f)).collect(),
            references: std::sync::OnceLock::new(),
        }
    }

    pub fn pose(&self, scene: &Scene, frame: u64) -> (Vector3<f64>, Matrix3<f64>) {
        match self.poses.get(frame as usize) {
            Some(p) => *p,
            None => pose(scene, frame),
        }
    }
}

/// Integral of the unit square wave (+1 on even squares, -1 on odd ones, squares of
/// size `s` starting at 0) from 0 to `x`: a triangle wave.
fn square_wave_integral(x: f64, s: f64) -> f64 {
    let p = x.rem_euclid(2.0 * s);
    if p < s {
        p
    } else {
        2.0 * s - p
    }
}

/// Box-filter averages over `[a, b]` (clamped to the printed extent `[lo, hi]`) of the
/// extent's indicator and of the square wave times the indicator.
fn filtered_axis(a: f64, b: f64, lo: f64, hi: f64, s: f64) -> (f64, f64) {
    let w = b - a;
    let (ca, cb) = (a.clamp(lo, hi), b.clamp(lo, hi));
    let inside = (cb - ca) / w;
    let wave = (square_wave_integral(cb - lo, s) - square_wave_integral(ca - lo, s)) / w;
    (inside, wave)
}

/// The board's material at board coordinates `uv` (metres, centre at the origin), box
/// filtered over a `footprint_m` square: the black fraction mixes the two spectra.
pub fn material(board: &BoardSpec, uv: [f64; 2], footprint_m: f64) -> Mix {
    let s = board.square_m();
    // Printed squares: cols + 1 by rows + 1, the first (black) one at the corner.
    let (x0, y0) = (
        -(board.cols as f64 + 1.0) / 2.0 * s,
        -(board.rows as f64 + 1.0) / 2.0 * s,
    );
    let (x1, y1) = (-x0, -y0);
    let h = footprint_m / 2.0;
    let (iu, su) = filtered_axis(uv[0] - h, uv[0] + h, x0, x1, s);
    let (iv, sv) = filtered_axis(uv[1] - h, uv[1] + h, y0, y1, s);
    // Black where inside and the two square waves agree: I_u I_v (1 + s_u s_v) / 2.
    let black = (0.5 * (iu * iv + su * sv)).clamp(0.0, 1.0) as f32;
    Mix {
        idx: [WHITE, BLACK, 0, 0],
        w: [1.0 - black, black, 0.0, 0.0],
    }
}

/// Pixel footprint on the board at the scene's nominal distance (metres).
pub fn footprint_m(scene: &Scene) -> f64 {
    let (vis, _) = paper_rig();
    scene.distance_m / vis.model.fx
}

/// True pixel positions of the inner corners (Board order) of frame `frame` in camera `c`.
pub fn true_corners(sim: &Simulator, c: Camera, frame: u64) -> Vec<Vector2<f64>> {
    let board = board_of(&sim.model.scene);
    let (centre, r) = pose(&sim.model.scene, frame);
    let cam = match c {
        Camera::Vis => &sim.vis_cam,
        Camera::Nir => &sim.nir_cam,
    };
    (0..board.cols * board.rows)
        .map(|k| {
            let p = centre + r * board.corner(k);
            cam.model
                .project(cam.camera_from_rig(p))
                .expect("corner in front of the camera")
        })
        .collect()
}

/// The grey image the calibrator reads, made as the edge pipeline makes its grey image:
/// white-referenced reflectance, PPID demosaicing, mean of the channel-normalised bands.
/// As `specfuse-edge calibrate` makes it from raw mosaics: saturated and unreferenced
/// pixels NaN, underflowing ones (dark squares) 0 rather than NaN, so corner detection
/// sees intact black squares ([`reflectance_scaled_underflow_clamped`]).
pub fn grey_image(sensor: &SensorCalibration, raw: &RawFrame, dark: &RawFrame, white: &RawFrame) -> Plane {
    let (w, h) = (raw.width, raw.height);
    let mut refl = vec![0f32; w * h];
    let mut flags = vec![0u8; w * h];
    let saturation = ((1u32 << sensor.bit_depth) - 1) as u16;
    // Frames and references are rendered at the same nominal settings (`output::EXPOSURE_US`):
    // no exposure scaling (1, 1).
    reflectance_scaled_underflow_clamped(
        &raw.data,
        1.0,
        &DarkModel::from_one(&dark.data),
        &white.data,
        1.0,
        saturation,
        &mut refl,
        &mut flags,
    );
    let mut cube = Cube::new(w, h, sensor.pattern_len());
    specfuse_core::demosaic::demosaic(
        specfuse_core::demosaic::DemosaicMethod::Ppid,
        &refl,
        w,
        h,
        sensor.pattern_width,
        sensor.pattern_height,
        &mut cube,
    );
    let mut grey = Plane::new(w, h);
    grey_from_cube(&cube, &mut grey);
    grey
}

/// A grey image as 16-bit PGM data (1.0 = 16384; NaN, saturated, as 0).
pub fn grey_to_u16(p: &Plane) -> Vec<u16> {
    p.data
        .iter()
        .map(|&v| {
            if v.is_finite() {
                (v * 16384.0).round().clamp(0.0, 65535.0) as u16
            } else {
                0
            }
        })
        .collect()
}

/// Renders frame `frame` of camera `c` and returns the raw frame and its grey image.
pub fn render_grey(sim: &Simulator, refs: &(RawFrame, RawFrame), c: Camera, frame: u64) -> (RawFrame, Plane) {
    let raw = sim.raw_frame(c, frame);
    let sensor = match c {
        Camera::Vis => &sim.vis.cal,
        Camera::Nir => &sim.nir.cal,
    };
    let grey = grey_image(sensor, &raw, &refs.0, &refs.1);
    (raw, grey)
}

/// Writes frame `index` of a checkerboard scene into `dir`: `vis_raw.pgm`, `nir_raw.pgm`
/// (10-bit mosaics), `vis_grey.pgm`, `nir_grey.pgm` (16-bit grey images, see
/// [`grey_image`]) and `corners_true.csv` (the true inner-corner positions in Board order).
pub fn write_frame(sim: &Simulator, dir: &Path, index: u64) -> Result<()> {
    let prepared = sim.model.board().context("not a checkerboard scene")?;
    let refs = prepared
        .references
        .get_or_init(|| [sim.references(Camera::Vis), sim.references(Camera::Nir)]);
    for (i, (c, name)) in [(Camera::Vis, "vis"), (Camera::Nir, "nir")].into_iter().enumerate() {
        let (raw, grey) = render_grey(sim, &refs[i], c, index);
        crate::output::pgm(&dir.join(format!("{name}_raw.pgm")), &raw)?;
        let path = dir.join(format!("{name}_grey.pgm"));
        write_pgm(&path, grey.width, grey.height, 65535, &grey_to_u16(&grey))
            .with_context(|| format!("writing {}", path.display()))?;
    }
    let (v, n) = (
        true_corners(sim, Camera::Vis, index),
        true_corners(sim, Camera::Nir, index),
    );
    let mut csv = String::from("corner,vis_x,vis_y,nir_x,nir_y\n");
    for (k, (a, b)) in v.iter().zip(&n).enumerate() {
        csv += &format!("{k},{:.4},{:.4},{:.4},{:.4}\n", a.x, a.y, b.x, b.y);
    }
    write_atomic(&dir.join("corners_true.csv"), csv.as_bytes())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_filtered_board_is_black_and_white_with_half_at_edges() {
        let b = BoardSpec::default();
        let s = b.square_m();
        let at = |u: f64, v: f64, w: f64| material(&b, [u, v], w).w[1];
        // The square at the first inner corner's upper left is black (printed corner square parity).
        let c0 = b.corner(0);
        assert_eq!(at(c0.x - s / 2.0, c0.y - s / 2.0, 1e-5), 1.0);
        assert_eq!(at(c0.x + s / 2.0, c0.y - s / 2.0, 1e-5), 0.0);
        assert_eq!(at(c0.x + s / 2.0, c0.y + s / 2.0, 1e-5), 1.0);
        // On an edge half, at a corner half; outside the print white.
        assert!((at(c0.x, c0.y - s / 2.0, 2e-5) - 0.5).abs() < 1e-6);
        assert!((at(c0.x, c0.y, 2e-5) - 0.5).abs() < 1e-6);
        assert_eq!(at(0.0, 10.0 * s, 2e-5), 0.0);
    }

    #[test]
    fn grey_image_keeps_underflowing_black_squares_black_not_nan() {
        let path = crate::data::locate(None).unwrap().join(crate::units::VIS_SENSOR_FILE);
        let sensor = SensorCalibration::from_xml(&std::fs::read_to_string(path).unwrap()).unwrap();
        // 16-px squares: white ones at 600 DN, black ones below the 32 DN dark level (20 DN,
        // underflow by more than the 8 DN margin) or at the ADC floor (0).
        let (w, h) = (64, 64);
        let frame = |data: Vec<u16>| RawFrame {
            width: w,
            height: h,
            data,
        };
        let raw: Vec<u16> = (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                match ((x / 16 + y / 16) % 2, x % 2) {
                    (0, _) => 600,
                    (_, 0) => 20,
                    _ => 0,
                }
            })
            .collect();
        let grey = grey_image(&sensor, &frame(raw), &frame(vec![32; w * h]), &frame(vec![800; w * h]));
        assert!(grey.data.iter().all(|v| v.is_finite()), "no NaN from underflow");
        // The centre of a black square is ~0 (PPID rings a little), of a white one ~2 (grey
        // over its mean, 0.5).
        let at = |x: usize, y: usize| grey.data[y * w + x];
        assert!(at(24, 8).abs() < 0.05, "{}", at(24, 8));
        assert!(at(8, 8) > 1.5, "{}", at(8, 8));
    }

    #[test]
    fn poses_keep_the_board_inside_both_images_and_vary() {
        let scene = Scene::builtin("checkerboard").unwrap();
        let (vis, nir) = paper_rig();
        let b = board_of(&scene);
        let mut zs = Vec::new();
        for f in 0..25 {
            let (c, r) = pose(&scene, f);
            assert!(corners_inside(&b, &[&vis, &nir], c, &r), "frame {f}");
            zs.push(c.z);
            let tilt = (r * Vector3::z()).z.acos().to_degrees();
            assert!(tilt <= b.max_tilt_deg + 1e-9);
        }
        let (lo, hi) = zs.iter().fold((1.0f64, 0.0f64), |(a, b), &z| (a.min(z), b.max(z)));
        assert!(lo < 0.28 && hi > 0.33, "{lo} {hi}");
    }
}
