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
