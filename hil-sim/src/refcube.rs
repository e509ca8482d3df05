//! Dense hyperspectral reference cubes of a scene (`hil-sim cube`): the input of the
//! demosaicing evaluation protocol, like a CAVE-style scene but with exact spectra.
//!
//! What the NIR camera's pixels see, white-referenced, on a regular wavelength grid over
//! the simulator's 400-1000 nm: `R(lambda) * E / E_white`, the surface reflectance of the
//! scene's material mix times the shading relative to the white reference tile (so
//! brightness edges from relief and lighting are in the cube, as they are in a real
//! scene's radiance). No sensor noise, no optics blur.

use crate::render::Simulator;
use crate::spectra::{grid_nm, GRID_LEN};

/// A reference cube: BSQ `wavelengths.len() x height x width`.
pub struct RefCube {
    pub width: usize,
    pub height: usize,
    pub wavelengths: Vec<f64>,
    pub data: Vec<f32>,
}

/// Renders the centred `width x height` window of the NIR camera at frame `frame`, bands
/// every `step_nm` nm from 400 nm to 1000 nm. Pixels whose ray misses the scene are 0.
pub fn reference_cube(sim: &Simulator, frame: u64, step_nm: usize, width: usize, height: usize) -> RefCube {
    assert!(step_nm >= 1);
    let cam = &sim.nir_cam;
    let (cw, ch) = (cam.model.width, cam.model.height);
    let (width, height) = (width.min(cw), height.min(ch));
    let (x0, y0) = ((cw - width) / 2, (ch - height) / 2);
    let idx: Vec<usize> = (0..GRID_LEN).step_by(step_nm).collect();
    let wavelengths: Vec<f64> = idx.iter().map(|&i| grid_nm(i)).collect();
    let n = width * height;
    let mut data = vec![0f32; idx.len() * n];
    let spectra = sim.model.spectra();
    for y in 0..height {
        for x in 0..width {
            let (u, v) = ((x0 + x) as f64, (y0 + y) as f64);
            let (o, d) = cam.ray(u, v);
            let Some(hit) = sim.model.intersect(o, d, frame) else {
                continue;
            };
            let mix = sim.model.material(hit.uv);
            let shade = sim.irradiance(hit.point, hit.normal) / sim.white_irradiance(cam, u, v);
            for (k, &g) in idx.iter().enumerate() {
                let mut r = 0.0;
                for m in 0..4 {
                    if mix.w[m] != 0.0 {
                        r += mix.w[m] as f64 * spectra[mix.idx[m] as usize][g];
                    }
                }
                data[k * n + y * width + x] = (r * shade) as f32;
            }
        }
    }
    RefCube {
        width,
        height,
        wavelengths,
        data,
    }
}
