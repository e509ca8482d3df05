//! The demosaicing CNNs (`models/demosaic_vis16`, `models/demosaic_nir25`) as a method
//! beside the classic ones of `specfuse_core::demosaic`.
//!
//! Contract (models/<name>/card.md): input `mosaic` f32 `[1, 1, H, W]`, white-referenced
//! reflectance, H and W multiples of the pattern size n, pixel (0, 0) at the filter area's
//! origin (band `row * n + col` at `(y % n, x % n)`); output `cube` f32 `[1, n*n, H, W]` in
//! that pattern order, which is the order of every demosaicer's output here. A model may
//! take a second input `ppi` f32 `[1, 1, H, W]`, the mosaic's pseudo-panchromatic image.
//! It is computed here on the whole image with the classic PPID's own code (Mihoubi's
//! edge-sensitive estimate, [`Demosaicer::ppi`]), so tiles and padding crop it like the
//! mosaic.
//!
//! A guided model may instead output its learned parts (the committed models do): `residual`
//! f32 `[1, n*n, H, W]` and `detail_gate` f32 `[1, n*n, H/n, W/n]`, and the cube is
//! `WB(mosaic) + gate * (ppi - WB(ppi)) + residual` ([`Demosaicer::gated_detail`], on the
//! same window the network saw), one pass here in place of a dozen full-size tensors in
//! ONNX Runtime.
//!
//! Images whose size is not a multiple of n are padded on the right and bottom by
//! repeating their last row and column, and cropped after. (Repeating the last whole
//! pattern period instead keeps the phase but puts a copy of the image 1..n pixels back
//! beside its border, a false edge: on validation patches cropped by 1..4 pixels, the last
//! n rows and columns were 1.1-1.9 dB (NIR) and 2.1 dB (VIS) worse that way, and the border
//! of the ColorChecker's 512x512 NIR frame carried 72 % of its error; `models/tools/padding.py`,
//! README, Networks.)
//! Large images can run in tiles that overlap by a margin (a multiple of n) wider than the
//! network's receptive field, so tiled output equals untiled output away from numerical
//! noise. Non-finite samples (saturation, dead pixels: radiometry marks them NaN) enter as
//! 0 and their pixel is NaN in every band of the output, so the validity mask keeps them
//! out (the classic `wb` fills them instead).

use std::path::Path;

use specfuse_core::demosaic::Demosaicer;
use specfuse_core::image::Cube;
use specfuse_core::sensor::SensorCalibration;

use crate::model::{Input, Model};
use crate::runtime::{NnError, Runtime};

/// The model folder for a sensor's mosaic: `demosaic_vis16` for 4x4, `demosaic_nir25`
/// for 5x5.
pub fn model_name_for(n_rows: usize, n_cols: usize) -> Option<&'static str> {
    match (n_rows, n_cols) {
        (4, 4) => Some("demosaic_vis16"),
        (5, 5) => Some("demosaic_nir25"),
        _ => None,
    }
}

/// A demosaicing CNN session for one mosaic pattern, with its reusable buffers.
pub struct CnnDemosaicer {
    model: Model,
    n: usize,
    /// Tile side in pixels (a multiple of n); 0 runs whole images.
    tile: usize,
    /// Overlap on each side of a tile (a multiple of n); the default, 12 periods, is wider
    /// than the models' receptive field (about +-11 periods: the low-resolution head,
    /// four residual blocks and the interpolation base).
    margin: usize,
    input: Vec<f32>,
    /// For models with the `ppi` input: its computation and buffers.
    guide: Option<Guide>,
    /// Whether the model outputs its parts (`residual`, `detail_gate`) instead of `cube`.
    parts: bool,
    /// The parts' cube of a window (tiles, padded or incomplete images), cropped after.
    window_cube: Cube,
}

/// The pseudo-panchromatic guide of a guided model: the whole image's PPI, the finite
/// copy of a mosaic with missing samples it is computed from, and a tile's window of it.
#[derive(Default)]
struct Guide {
    demosaicer: Demosaicer,
    ppi: Vec<f32>,
    clean: Vec<f32>,
    window: Vec<f32>,
}

impl Guide {
    /// The edge-sensitive PPI of the whole `src` into `self.ppi`; missing samples count
    /// as 0, as they enter the network.
    fn compute(&mut self, src: &[f32], width: usize, height: usize, n: usize) {
        self.ppi.resize(width * height, 0.0);
        if src.iter().all(|v| v.is_finite()) {
            self.demosaicer.ppi(src, width, height, n, n, true, &mut self.ppi);
        } else {
            self.clean.clear();
            self.clean
                .extend(src.iter().map(|&v| if v.is_finite() { v } else { 0.0 }));
            self.demosaicer
                .ppi(&self.clean, width, height, n, n, true, &mut self.ppi);
        }
    }
}

impl std::fmt::Debug for CnnDemosaicer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CnnDemosaicer")
            .field("model", &self.model)
            .field("n", &self.n)
            .field("tile", &self.tile)
            .field("guided", &self.guide.is_some())
            .field("parts", &self.parts)
            .finish()
    }
}

impl CnnDemosaicer {
    /// Loads the model for `sensor`'s mosaic from the runtime's models folder.
    pub fn for_sensor(rt: &Runtime, sensor: &SensorCalibration) -> Result<CnnDemosaicer, NnError> {
        let (rows, cols) = (sensor.pattern_height, sensor.pattern_width);
        let name = model_name_for(rows, cols).ok_or_else(|| {
            NnError::Input(format!(
                "no demosaicing CNN for a {rows}x{cols} mosaic (models exist for 4x4 and 5x5)"
            ))
        })?;
        let dir = rt
            .models_dir()
            .ok_or_else(|| NnError::Input("no models/ folder found (set models_dir or SPECFUSE_MODELS)".into()))?;
        Self::load(rt, name, &dir.join(name).join("model.onnx"), rows)
    }

    /// Loads the model at `path` for an `n x n` mosaic and checks its contract on a small
    /// input.
    pub fn load(rt: &Runtime, name: &str, path: &Path, n: usize) -> Result<CnnDemosaicer, NnError> {
        let (model, (inputs, outputs)) = Model::load_any(
            rt,
            name,
            path,
            &[&["mosaic"], &["mosaic", "ppi"]],
            &[&["cube"], &["residual", "detail_gate"]],
        )?;
        if (inputs, outputs) == (0, 1) {
            return Err(NnError::Contract {
                path: path.to_path_buf(),
                message: "outputs residual and detail_gate need the ppi input (the detail is the PPI's)".into(),
            });
        }
        let mut d = CnnDemosaicer {
            model,
            n,
            tile: 0,
            margin: 12 * n,
            input: Vec::new(),
            guide: (inputs == 1).then(Guide::default),
            parts: outputs == 1,
            window_cube: Cube::new(0, 0, 0),
        };
        let probe = vec![0.5f32; 4 * n * n];
        let mut cube = Cube::new(2 * n, 2 * n, n * n);
        d.run(&probe, 2 * n, 2 * n, &mut cube).map_err(|e| NnError::Contract {
            path: path.to_path_buf(),
            message: format!("a {0}x{0} test mosaic did not give {1} bands: {e}", 2 * n, n * n),
        })?;
        Ok(d)
    }

    /// Runs in tiles of `tile` pixels (rounded to the pattern; 0 = whole images) with
    /// `margin` pixels of overlap (rounded up to the pattern).
    pub fn with_tiles(mut self, tile: usize, margin: usize) -> Self {
        let n = self.n;
        self.tile = if tile == 0 { 0 } else { tile.div_ceil(n).max(1) * n };
        self.margin = margin.div_ceil(n) * n;
        self
    }

    pub fn bands(&self) -> usize {
        self.n * self.n
    }

    pub fn model(&self) -> &Model {
        &self.model
    }

    /// Whether the model takes the pseudo-panchromatic image as its second input.
    pub fn guided(&self) -> bool {
        self.guide.is_some()
    }

    /// Whether the model outputs its learned parts, which the cube is made from here.
    pub fn parts(&self) -> bool {
        self.parts
    }

    /// Demosaics `src` (`width x height`, row-major reflectance) into `dst` (pattern order).
    pub fn run(&mut self, src: &[f32], width: usize, height: usize, dst: &mut Cube) -> Result<(), NnError> {
        self.check_sizes(src, width, height, dst)?;
        // The guide of the whole image, lent to the regions and given back after.
        let ppi = self.guide.as_mut().map(|g| {
            g.compute(src, width, height, self.n);
            std::mem::take(&mut g.ppi)
        });
        let result = self.run_guided(src, ppi.as_deref(), width, height, dst);
        if let (Some(g), Some(ppi)) = (self.guide.as_mut(), ppi) {
            g.ppi = ppi;
        }
        result
    }

    fn check_sizes(&self, src: &[f32], width: usize, height: usize, dst: &Cube) -> Result<(), NnError> {
        let nb = self.bands();
        if src.len() != width * height {
            return Err(NnError::Input(format!(
                "mosaic has {} samples, {width}x{height} needs {}",
                src.len(),
                width * height
            )));
        }
        if (dst.width, dst.height, dst.bands) != (width, height, nb) {
            return Err(NnError::Input(format!(
                "destination cube is {}x{}x{}, expected {width}x{height}x{nb}",
                dst.width, dst.height, dst.bands
            )));
        }
        if width < self.n || height < self.n {
            return Err(NnError::Input(format!(
                "mosaic {width}x{height} is smaller than one {0}x{0} pattern period",
                self.n
            )));
        }
        Ok(())
    }

    /// [`CnnDemosaicer::run`] of a guided model with the caller's PPI of the whole image
    /// (`width * height`), e.g. another estimate than the edge's; for a model without the
    /// `ppi` input it is ignored.
    pub fn run_with_ppi(
        &mut self,
        src: &[f32],
        ppi: &[f32],
        width: usize,
        height: usize,
        dst: &mut Cube,
    ) -> Result<(), NnError> {
        self.check_sizes(src, width, height, dst)?;
        if ppi.len() != width * height {
            return Err(NnError::Input(format!(
                "ppi has {} values, {width}x{height} needs {}",
                ppi.len(),
                width * height
            )));
        }
        let ppi = self.guide.is_some().then_some(ppi);
        self.run_guided(src, ppi, width, height, dst)
    }

    fn run_guided(
        &mut self,
        src: &[f32],
        ppi: Option<&[f32]>,
        width: usize,
        height: usize,
        dst: &mut Cube,
    ) -> Result<(), NnError> {
        let tile = if self.tile == 0 { usize::MAX } else { self.tile };
        let mut result = Ok(());
        let mut y0 = 0;
        'rows: while y0 < height {
            let y1 = y0.saturating_add(tile).min(height);
            let mut x0 = 0;
            while x0 < width {
                let x1 = x0.saturating_add(tile).min(width);
                result = self.run_region(src, ppi, width, height, (x0, y0, x1, y1), dst);
                if result.is_err() {
                    break 'rows;
                }
                x0 = x1;
            }
            y0 = y1;
        }
        result
    }

    /// Runs the network on `region` (output rectangle) plus the margin, padded to whole
    /// periods, and writes the region into `dst`.
    fn run_region(
        &mut self,
        src: &[f32],
        ppi: Option<&[f32]>,
        width: usize,
        height: usize,
        (x0, y0, x1, y1): (usize, usize, usize, usize),
        dst: &mut Cube,
    ) -> Result<(), NnError> {
        let n = self.n;
        let whole = self.tile == 0;
        let m = if whole { 0 } else { self.margin };
        // Input window: the region grown by the margin, clamped to the image, starting on
        // a period boundary (x0, y0 are multiples of n: tiles and margins are).
        let ix0 = x0.saturating_sub(m);
        let iy0 = y0.saturating_sub(m);
        let ix1 = (x1 + m).min(width);
        let iy1 = (y1 + m).min(height);
        let (iw, ih) = (ix1 - ix0, iy1 - iy0);
        let (pw, ph) = (iw.div_ceil(n) * n, ih.div_ceil(n) * n);
        let nb = n * n;
        let shapes = [[1, nb, ph, pw], [1, nb, ph / n, pw / n]];
        let shapes = &shapes[..1 + self.parts as usize];
        // A whole image of whole periods with every sample finite (the usual full frame)
        // goes to ONNX Runtime as it is, and the output goes straight into `dst`: the
        // cube's bands copied once, or the cube made from the parts in one pass.
        if (x0, y0, x1, y1) == (0, 0, width, height) && (pw, ph) == (width, height) && src.iter().all(|v| v.is_finite())
        {
            let inputs = [
                Input {
                    name: "mosaic",
                    shape: [1, 1, ph, pw],
                    data: src,
                },
                Input {
                    name: "ppi",
                    shape: [1, 1, ph, pw],
                    data: ppi.unwrap_or(&[]),
                },
            ];
            let plane = pw * ph;
            let (parts, guide) = (self.parts, &mut self.guide);
            return self
                .model
                .run_with(&inputs[..1 + ppi.is_some() as usize], shapes, |out| {
                    match (parts, guide, ppi) {
                        (true, Some(g), Some(ppi)) => {
                            g.demosaicer.gated_detail(src, ppi, pw, ph, n, n, out[1], out[0], dst);
                        }
                        _ => {
                            for b in 0..nb {
                                dst.band_mut(b).copy_from_slice(&out[0][b * plane..(b + 1) * plane]);
                            }
                        }
                    }
                });
        }
        let window = (ix0, iy0, pw, ph);
        copy_window(src, width, height, window, &mut self.input);
        let (guide, demosaicer) = match (ppi, self.guide.as_mut()) {
            (Some(ppi), Some(g)) => {
                copy_window(ppi, width, height, window, &mut g.window);
                (Some(&g.window[..]), Some(&mut g.demosaicer))
            }
            _ => (None, None),
        };
        // Both inputs on the stack, the second passed only to a guided model.
        let inputs = [
            Input {
                name: "mosaic",
                shape: [1, 1, ph, pw],
                data: &self.input,
            },
            Input {
                name: "ppi",
                shape: [1, 1, ph, pw],
                data: guide.unwrap_or(&[]),
            },
        ];
        let (parts, mosaic, cube) = (self.parts, &self.input, &mut self.window_cube);
        self.model
            .run_with(&inputs[..1 + guide.is_some() as usize], shapes, |out| {
                // The parts' cube of the whole window, on what the network saw, or the
                // network's cube as it comes; then the region, cropped.
                let output = match (parts, demosaicer, guide) {
                    (true, Some(d), Some(ppi)) => {
                        if (cube.width, cube.height, cube.bands) != (pw, ph, nb) {
                            *cube = Cube::new(pw, ph, nb);
                        }
                        d.gated_detail(mosaic, ppi, pw, ph, n, n, out[1], out[0], cube);
                        &cube.data[..]
                    }
                    _ => out[0],
                };
                for b in 0..nb {
                    let plane = &output[b * pw * ph..(b + 1) * pw * ph];
                    let out = dst.band_mut(b);
                    for y in y0..y1 {
                        let ry = (y - iy0) * pw;
                        let (src_row, out_row) = (
                            &src[y * width + x0..y * width + x1],
                            &mut out[y * width + x0..y * width + x1],
                        );
                        let net_row = &plane[ry + x0 - ix0..ry + x1 - ix0];
                        for ((o, &v), &s) in out_row.iter_mut().zip(net_row).zip(src_row) {
                            *o = if s.is_finite() { v } else { f32::NAN };
                        }
                    }
                }
            })
    }

    /// Runs the network twice on a `width x height` mosaic so that ONNX Runtime has
    /// planned and allocated its memory for that size before the first real frame (the
    /// first two full-size calls take 1.5-2x the steady-state time).
    pub fn warm_up(&mut self, width: usize, height: usize) -> Result<(), NnError> {
        let probe = vec![0.5f32; width * height];
        let mut cube = Cube::new(width, height, self.bands());
        for _ in 0..2 {
            self.run(&probe, width, height, &mut cube)?;
        }
        Ok(())
    }
}

impl specfuse_core::demosaic::MosaicDemosaic for CnnDemosaicer {
    fn name(&self) -> &str {
        "cnn"
    }

    fn demosaic(&mut self, src: &[f32], width: usize, height: usize, dst: &mut Cube) -> Result<(), String> {
        self.run(src, width, height, dst).map_err(|e| e.to_string())
    }
}

/// The `pw x ph` window at `(ix0, iy0)` of the `width x height` plane `src` into `out`,
/// non-finite values as 0; rows and columns past the image repeat its last row and column.
fn copy_window(
    src: &[f32],
    width: usize,
    height: usize,
    (ix0, iy0, pw, ph): (usize, usize, usize, usize),
    out: &mut Vec<f32>,
) {
    out.resize(pw * ph, 0.0);
    for (y, out_row) in out.chunks_exact_mut(pw).enumerate() {
        let sy = (iy0 + y).min(height - 1);
        let row = &src[sy * width..(sy + 1) * width];
        for (x, o) in out_row.iter_mut().enumerate() {
            let v = row[(ix0 + x).min(width - 1)];
            *o = if v.is_finite() { v } else { 0.0 };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pattern_names() {
        assert_eq!(model_name_for(4, 4), Some("demosaic_vis16"));
        assert_eq!(model_name_for(5, 5), Some("demosaic_nir25"));
        assert_eq!(model_name_for(3, 3), None);
    }
}
