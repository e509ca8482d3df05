//! Demosaicing of n x m multispectral filter arrays (see `sensor` for the mosaic
//! convention: band `row * m + col` sits at `(y % n, x % m) == (row, col)`).

use crate::image::Cube;

/// Per-axis interpolation table of one band: for each output coordinate, the two sample
/// indices along that axis and the weight of the second.
fn axis_table(len: usize, phase: usize, period: usize) -> Vec<(usize, usize, f32)> {
    // Samples of this band along the axis are at phase + period * i, i in 0..count.
    let count = if phase < len { (len - phase).div_ceil(period) } else { 0 };
    (0..len)
        .map(|p| {
            if count == 0 {
                return (0, 0, 0.0);
            }
            let f = (p as f64 - phase as f64) / period as f64;
            if f <= 0.0 {
                (0, 0, 0.0)
            } else if f >= (count - 1) as f64 {
                (count - 1, count - 1, 0.0)
            } else {
                let i0 = f.floor() as usize;
                (i0, i0 + 1, (f - i0 as f64) as f32)
            }
        })
        .map(|(i0, i1, w)| (phase + period * i0, phase + period * i1, w))
        .collect()
}

/// Bilinear demosaicing of a `pattern_h x pattern_w` mosaic into a BSQ cube with one band
/// per pattern position (in pattern order). Each band is interpolated from its own
/// samples only, at their true positions; beyond the outermost samples the nearest is held.
/// Non-finite inputs propagate to the outputs they touch.
pub fn cube_from_mosaic_bilinear(
    src: &[f32],
    width: usize,
    height: usize,
    pattern_w: usize,
    pattern_h: usize,
    dst: &mut Cube,
) {
    assert_eq!(src.len(), width * height);
    assert!(dst.width == width && dst.height == height && dst.bands == pattern_w * pattern_h);
    for row in 0..pattern_h {
        let ty = axis_table(height, row, pattern_h);
        for col in 0..pattern_w {
            let tx = axis_table(width, col, pattern_w);
            let band = dst.band_mut(row * pattern_w + col);
            for (y, &(y0, y1, wy)) in ty.iter().enumerate() {
                let r0 = &src[y0 * width..(y0 + 1) * width];
                let r1 = &src[y1 * width..(y1 + 1) * width];
                let out = &mut band[y * width..(y + 1) * width];
                for (o, &(x0, x1, wx)) in out.iter_mut().zip(&tx) {
                    let a = r0[x0] + (r0[x1] - r0[x0]) * wx;
                    let b = r1[x0] + (r1[x1] - r1[x0]) * wx;
                    *o = a + (b - a) * wy;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Plain scalar reference: find the band's samples around (x, y) by search.
    fn reference(src: &[f32], w: usize, h: usize, pw: usize, ph: usize, band: usize, x: usize, y: usize) -> f32 {
        let (row, col) = (band / pw, band % pw);
        let ys: Vec<usize> = (row..h).step_by(ph).collect();
        let xs: Vec<usize> = (col..w).step_by(pw).collect();
        let lerp_axis = |pos: usize, s: &[usize]| -> (usize, usize, f32) {
            if pos <= s[0] {
                return (s[0], s[0], 0.0);
            }
            if pos >= *s.last().unwrap() {
                let l = *s.last().unwrap();
                return (l, l, 0.0);
            }
            let i = s.iter().rposition(|&v| v <= pos).unwrap();
            (s[i], s[i + 1], (pos - s[i]) as f32 / (s[i + 1] - s[i]) as f32)
        };
        let (y0, y1, wy) = lerp_axis(y, &ys);
        let (x0, x1, wx) = lerp_axis(x, &xs);
        let v = |x: usize, y: usize| src[y * w + x];
        let a = v(x0, y0) * (1.0 - wx) + v(x1, y0) * wx;
        let b = v(x0, y1) * (1.0 - wx) + v(x1, y1) * wx;
        a * (1.0 - wy) + b * wy
    }

    #[test]
    fn flat_mosaic_gives_flat_cube_and_matches_reference() {
        for &(pw, ph, w, h) in &[(4usize, 4usize, 37usize, 23usize), (5, 5, 41, 27), (3, 2, 10, 9)] {
            let flat = vec![0.25f32; w * h];
            let mut cube = Cube::new(w, h, pw * ph);
            cube_from_mosaic_bilinear(&flat, w, h, pw, ph, &mut cube);
            assert!(cube.data.iter().all(|&v| (v - 0.25).abs() < 1e-6));
            let src: Vec<f32> = (0..w * h).map(|i| ((i * 7919) % 113) as f32 / 113.0).collect();
            cube_from_mosaic_bilinear(&src, w, h, pw, ph, &mut cube);
            for b in 0..pw * ph {
                for y in 0..h {
                    for x in 0..w {
                        let r = reference(&src, w, h, pw, ph, b, x, y);
                        let got = cube.band(b)[y * w + x];
                        assert!((got - r).abs() < 1e-5, "band {b} at ({x},{y}): {got} vs {r}");
                    }
                }
            }
        }
    }

    #[test]
    fn samples_are_kept_and_linear_ramps_are_exact_inside() {
        let (w, h, p) = (40, 30, 4);
        // Every band sees the same linear ramp: interior values must be exact.
        let src: Vec<f32> = (0..w * h)
            .map(|i| 0.01 * (i % w) as f32 + 0.02 * (i / w) as f32)
            .collect();
        let mut cube = Cube::new(w, h, p * p);
        cube_from_mosaic_bilinear(&src, w, h, p, p, &mut cube);
        for b in 0..16 {
            for y in 4..h - 4 {
                for x in 4..w - 4 {
                    let want = 0.01 * x as f32 + 0.02 * y as f32;
                    assert!((cube.band(b)[y * w + x] - want).abs() < 1e-5);
                }
            }
        }
        // A band's own samples are reproduced exactly.
        assert_eq!(cube.band(5)[(1 + 4) * w + 1 + 8], src[(1 + 4) * w + 1 + 8]);
    }
}
