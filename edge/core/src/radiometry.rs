//! Reflectance from raw mosaic frames with dark and white references.

/// Minimum white-minus-dark signal (in DN) for a pixel to count as referenced.
pub const MIN_WHITE_SIGNAL_DN: f32 = 4.0;

/// `dst = (raw - dark) / (white - dark)` per pixel; NaN where the raw pixel is saturated
/// (`>= saturation`), or where the white reference has too little signal. All slices
/// have the same length.
pub fn reflectance_from_raw(raw: &[u16], dark: &[u16], white: &[u16], saturation: u16, dst: &mut [f32]) {
    assert!(raw.len() == dark.len() && raw.len() == white.len() && raw.len() == dst.len());
    for i in 0..raw.len() {
        let r = raw[i];
        let d = dark[i] as f32;
        let w = white[i] as f32 - d;
        dst[i] = if r >= saturation || w < MIN_WHITE_SIGNAL_DN {
            f32::NAN
        } else {
            (r as f32 - d) / w
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_pixels() {
        let mut out = [0f32; 4];
        reflectance_from_raw(&[532, 1023, 40, 100], &[32; 4], &[1032, 1000, 34, 532], 1023, &mut out);
        assert_eq!(out[0], 0.5);
        assert!(out[1].is_nan(), "saturated pixel must be invalid");
        assert!(out[2].is_nan(), "white with 2 DN over dark must be invalid");
        assert!((out[3] - 68.0 / 500.0).abs() < 1e-7);
    }
}
