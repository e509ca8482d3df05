//! Plain image containers: row-major, top row first, `index = y * width + x`.

/// A single-channel float image.
#[derive(Clone, Debug, PartialEq)]
pub struct Plane {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl Plane {
    pub fn new(width: usize, height: usize) -> Self {
        Plane {
            width,
            height,
            data: vec![0.0; width * height],
        }
    }

    pub fn filled(width: usize, height: usize, v: f32) -> Self {
        Plane {
            width,
            height,
            data: vec![v; width * height],
        }
    }

    #[inline]
    pub fn at(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x]
    }

    /// Bilinear sample at continuous `(x, y)`; `None` outside `[0, w-1] x [0, h-1]` or
    /// where a contributing sample is not finite.
    #[inline]
    pub fn sample(&self, x: f64, y: f64) -> Option<f32> {
        sample_bilinear(&self.data, self.width, self.height, x, y)
    }
}

/// Bilinear sample of a row-major plane at continuous `(x, y)` (pixel centres at integers).
#[inline]
pub fn sample_bilinear(data: &[f32], width: usize, height: usize, x: f64, y: f64) -> Option<f32> {
    if !(x >= 0.0 && y >= 0.0 && x <= (width - 1) as f64 && y <= (height - 1) as f64) {
        return None;
    }
    // x, y >= 0 here, so truncation is the floor (and, without SSE4.1, no libm call).
    let x0 = (x as usize).min(width.saturating_sub(2));
    let y0 = (y as usize).min(height.saturating_sub(2));
    let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
    let x1 = (x0 + 1).min(width - 1);
    let y1 = (y0 + 1).min(height - 1);
    let a = data[y0 * width + x0];
    let b = data[y0 * width + x1];
    let c = data[y1 * width + x0];
    let d = data[y1 * width + x1];
    let v = (a * (1.0 - fx) + b * fx) * (1.0 - fy) + (c * (1.0 - fx) + d * fx) * fy;
    v.is_finite().then_some(v)
}

/// Value noise in [0, 1): hashed lattice values every `cell` pixels (keyed by `seed`),
/// interpolated bilinearly, so it is continuous and can be sampled at any sub-pixel
/// position (a synthetic view shifted by a fractional disparity needs no resampling).
pub fn value_noise(x: f64, y: f64, cell: f64, seed: u64) -> f64 {
    let lattice = |i: i64, j: i64| {
        let mut z =
            (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (j as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F) ^ seed;
        z ^= z >> 29;
        z = z.wrapping_mul(0xBF58_476D_1CE4_E5B9);
        (z >> 11) as f64 / (1u64 << 53) as f64
    };
    let (fx, fy) = (x / cell, y / cell);
    let (i, j) = (fx.floor() as i64, fy.floor() as i64);
    let (tx, ty) = (fx - i as f64, fy - j as f64);
    let top = lattice(i, j) * (1.0 - tx) + lattice(i + 1, j) * tx;
    let bottom = lattice(i, j + 1) * (1.0 - tx) + lattice(i + 1, j + 1) * tx;
    top * (1.0 - ty) + bottom * ty
}

/// A texture for synthetic stereo pairs: [`value_noise`] at three scales (3, 9 and 31
/// pixels), values in [0.2, 1).
pub fn noise_texture(x: f64, y: f64) -> f32 {
    (0.2 + 0.4 * value_noise(x, y, 3.0, 1) + 0.25 * value_noise(x, y, 9.0, 2) + 0.15 * value_noise(x, y, 31.0, 3))
        as f32
}

/// A band-sequential cube: `data[band * height * width + y * width + x]`.
#[derive(Clone, Debug, PartialEq)]
pub struct Cube {
    pub width: usize,
    pub height: usize,
    pub bands: usize,
    pub data: Vec<f32>,
}

impl Cube {
    pub fn new(width: usize, height: usize, bands: usize) -> Self {
        Cube {
            width,
            height,
            bands,
            data: vec![0.0; width * height * bands],
        }
    }

    pub fn band(&self, b: usize) -> &[f32] {
        let n = self.width * self.height;
        &self.data[b * n..(b + 1) * n]
    }

    pub fn band_mut(&mut self, b: usize) -> &mut [f32] {
        let n = self.width * self.height;
        &mut self.data[b * n..(b + 1) * n]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn value_noise_is_continuous_in_range_and_varies_per_seed() {
        let (mut lo, mut hi, mut max_step) = (f64::INFINITY, f64::NEG_INFINITY, 0.0f64);
        let mut differs = 0;
        for k in 0..20_000 {
            let (x, y) = (k as f64 * 0.37 - 500.0, (k % 97) as f64 * 1.3 - 40.0);
            let v = value_noise(x, y, 3.0, 1);
            lo = lo.min(v);
            hi = hi.max(v);
            // Bilinear between lattice values in [0, 1): a step of 1e-3 px moves it by at
            // most 1e-3 / cell.
            max_step = max_step.max((value_noise(x + 1e-3, y, 3.0, 1) - v).abs());
            if (value_noise(x, y, 3.0, 2) - v).abs() > 1e-6 {
                differs += 1;
            }
        }
        assert!(lo >= 0.0 && hi < 1.0 && hi - lo > 0.8, "range {lo}..{hi}");
        assert!(max_step <= 1e-3 / 3.0 + 1e-12, "step {max_step}");
        assert!(differs > 19_000, "seeds 1 and 2 agree at {} samples", 20_000 - differs);
        let t = noise_texture(12.5, 7.25);
        assert!((0.2..1.0).contains(&t), "{t}");
    }
}
