//! Geometric calibration from checkerboard views (the paper's six steps).
//!
//! - [`band`]: per-band sub-images of a mosaic and per-band calibration (fixed principal point).
//! - [`detect`]: checkerboard corners with sub-pixel refinement and a fixed ordering.
//! - [`mono`]: single-camera calibration (Zhang initialisation, Levenberg-Marquardt).
//! - [`stereo`]: stereo extrinsics with joint refinement, output as [`crate::calib::RigCalibration`],
//!   and the validation of step 6 (known distances, planarity of the triangulated board).
//!
//! Board convention: a board has `cols x rows` *inner* corners with `cols >= rows` (the
//! longer axis is always `cols`, whatever order the user gave them in). Corner `k` of a
//! detection is board point `(k % cols, k / cols)`, whose board coordinates are
//! `(col * square, row * square, 0)`. Ordering: row-major; the first corner is the grid
//! corner nearest the image origin and rows run along the board's longer axis (as
//! OpenCV's `findChessboardCorners` orders them). For square boards the first row is the
//! one whose direction is the more horizontal in the image.
//!
//! Pure: no I/O. Images come in as [`crate::image::Plane`] (any scale; only contrast matters).

pub mod band;
pub mod detect;
pub mod lm;
pub mod mono;
pub mod stereo;

use nalgebra::Vector3;

use crate::image::Plane;

/// A planar checkerboard target.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Board {
    /// Inner corners along the longer axis.
    pub cols: usize,
    /// Inner corners along the shorter axis.
    pub rows: usize,
    /// Square edge length in metres.
    pub square_m: f64,
}

impl Board {
    /// A board of `a x b` inner corners (either order) with squares of `square_m` metres.
    pub fn new(a: usize, b: usize, square_m: f64) -> Self {
        Board {
            cols: a.max(b),
            rows: a.min(b),
            square_m,
        }
    }

    /// Number of inner corners.
    pub fn len(&self) -> usize {
        self.cols * self.rows
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Board coordinates of corner `k` (metres, z = 0).
    pub fn point(&self, k: usize) -> Vector3<f64> {
        Vector3::new(
            (k % self.cols) as f64 * self.square_m,
            (k / self.cols) as f64 * self.square_m,
            0.0,
        )
    }

    /// All corners' board coordinates in detection order.
    pub fn points(&self) -> Vec<Vector3<f64>> {
        (0..self.len()).map(|k| self.point(k)).collect()
    }
}

/// An 8-bit grey image as a [`Plane`] (values 0..255).
pub fn plane_from_u8(width: usize, height: usize, data: &[u8]) -> Plane {
    assert_eq!(data.len(), width * height, "grey image size");
    Plane {
        width,
        height,
        data: data.iter().map(|&v| v as f32).collect(),
    }
}

#[cfg(test)]
pub(crate) mod testdata {
    //! The OpenCV stereo sample set in ../shared/data (decoded with jpeg-decoder, a dev-dependency).
    use super::*;
    use std::path::PathBuf;

    pub fn dir() -> PathBuf {
        let d = PathBuf::from(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../../shared/data/calibration/opencv-stereo-9x6"
        ));
        assert!(
            d.is_dir(),
            "{} is missing; the tests need ../shared beside the repository",
            d.display()
        );
        d
    }

    pub const VIEWS: [u32; 13] = [1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13, 14];

    pub fn load(side: &str, k: u32) -> Plane {
        let path = dir().join(format!("{side}{k:02}.jpg"));
        let file = std::fs::File::open(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let mut dec = jpeg_decoder::Decoder::new(std::io::BufReader::new(file));
        let pixels = dec.decode().expect("jpeg");
        let info = dec.info().expect("jpeg info");
        let (w, h) = (info.width as usize, info.height as usize);
        let grey: Vec<u8> = match info.pixel_format {
            jpeg_decoder::PixelFormat::L8 => pixels,
            jpeg_decoder::PixelFormat::RGB24 => pixels
                .chunks_exact(3)
                .map(|p| ((p[0] as u32 * 299 + p[1] as u32 * 587 + p[2] as u32 * 114) / 1000) as u8)
                .collect(),
            f => panic!("unexpected JPEG pixel format {f:?}"),
        };
        plane_from_u8(w, h, &grey)
    }

    pub fn board() -> Board {
        Board::new(9, 6, 0.025)
    }
}
