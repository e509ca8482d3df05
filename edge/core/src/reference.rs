//! Radiometric references with their metadata: the sidecar format, exposure-time scaling,
//! per-pixel validity flags and the stale-reference check.
//!
//! **Sidecar** (written once here, [`FrameMeta::to_toml`] / [`FrameMeta::from_toml`]):
//! beside every reference or raw frame `X.pgm`, a `X.toml` ([`sidecar_path`]):
//!
//! ```toml
//! sensor_id = "CMV2K-SSM4x4-460_600-15.7.20.6"
//! exposure_us = 10000.0
//! gain_db = 0.0
//! sensor_temperature_c = 35.0
//! frames_averaged = 16
//! timestamp = "2026-01-01T00:00:00Z"
//! ```
//!
//! **Scaling.** The dark signal is `dark(t) = offset + dark_current x t` per pixel
//! ([`DarkModel`]: from two dark frames at different exposures, or from one, then taken
//! as exposure-independent). The white signal above dark scales linearly with exposure:
//! `reflectance = (raw - dark(t)) / ((white - dark(t_w)) x t / t_w)`.
//!
//! **Flags** ([`flags`]): [`SATURATED`] raw at or above the saturation level,
//! [`UNDERFLOW`] raw at the ADC floor (0) or more than [`UNDERFLOW_MARGIN_DN`] below
//! `dark(t)`, [`WEAK_WHITE`] scaled white minus dark under [`MIN_WHITE_SIGNAL_DN`],
//! [`WHITE_SATURATED`] the white reference itself saturated. A pixel is valid when its
//! flags are 0; the reflectance is NaN otherwise ([`reflectance_scaled`]). Images whose
//! geometry rather than radiometry is measured (checkerboard corner detection) keep
//! underflowing pixels at reflectance 0 instead
//! ([`reflectance_scaled_underflow_clamped`]).

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// Minimum white-minus-dark signal (in DN, at the frame's exposure) for a pixel to count
/// as referenced.
pub const MIN_WHITE_SIGNAL_DN: f32 = 4.0;
/// Raw at or above the saturation level.
pub const SATURATED: u8 = 1;
/// Raw at 0 or clearly below the dark level.
pub const UNDERFLOW: u8 = 2;
/// Too little white signal above dark (after exposure scaling).
pub const WEAK_WHITE: u8 = 4;
/// The white reference pixel is saturated.
pub const WHITE_SATURATED: u8 = 8;
/// How far below `dark(t)` a raw value may read (noise) before it counts as underflow.
pub const UNDERFLOW_MARGIN_DN: f32 = 8.0;

/// Acquisition metadata of a frame or reference (the sidecar's contents).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrameMeta {
    pub sensor_id: String,
    pub exposure_us: f64,
    pub gain_db: f64,
    pub sensor_temperature_c: f64,
    /// Frames averaged into this one (1 for a single frame).
    #[serde(default = "one")]
    pub frames_averaged: u32,
    /// ISO 8601 / RFC 3339.
    #[serde(default)]
    pub timestamp: String,
}

fn one() -> u32 {
    1
}

/// A sidecar that cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum MetaError {
    #[error("reference metadata: {0}")]
    Parse(String),
    #[error("reference metadata: {field} = {value} is not valid ({why})")]
    Invalid {
        field: &'static str,
        value: String,
        why: &'static str,
    },
}

impl FrameMeta {
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("FrameMeta serialises")
    }

    pub fn from_toml(text: &str) -> Result<Self, MetaError> {
        let m: FrameMeta = toml::from_str(text).map_err(|e| MetaError::Parse(e.to_string()))?;
        if !(m.exposure_us.is_finite() && m.exposure_us > 0.0) {
            return Err(MetaError::Invalid {
                field: "exposure_us",
                value: m.exposure_us.to_string(),
                why: "must be > 0",
            });
        }
        if !m.gain_db.is_finite() {
            return Err(MetaError::Invalid {
                field: "gain_db",
                value: m.gain_db.to_string(),
                why: "must be finite",
            });
        }
        if !m.sensor_temperature_c.is_finite() {
            return Err(MetaError::Invalid {
                field: "sensor_temperature_c",
                value: m.sensor_temperature_c.to_string(),
                why: "must be finite",
            });
        }
        if m.frames_averaged == 0 {
            return Err(MetaError::Invalid {
                field: "frames_averaged",
                value: "0".into(),
                why: "must be >= 1",
            });
        }
        Ok(m)
    }
}

/// The sidecar of an image file: same stem, extension `toml`.
pub fn sidecar_path(image: &Path) -> PathBuf {
    image.with_extension("toml")
}

/// Per-pixel dark signal as a function of exposure: `offset + rate_per_us x t`.
#[derive(Clone, Debug, PartialEq)]
pub struct DarkModel {
    pub offset: Vec<f32>,
    pub rate_per_us: Vec<f32>,
}

impl DarkModel {
    /// One dark frame: taken as independent of exposure (`rate = 0`).
    pub fn from_one(dark: &[u16]) -> Self {
        DarkModel {
            offset: dark.iter().map(|&d| d as f32).collect(),
            rate_per_us: vec![0.0; dark.len()],
        }
    }

    /// Two dark frames at exposures `t1 != t2` (microseconds): offset and dark current.
    pub fn from_two(d1: &[u16], t1_us: f64, d2: &[u16], t2_us: f64) -> Self {
        assert_eq!(d1.len(), d2.len(), "dark frame sizes");
        assert!((t2_us - t1_us).abs() > 0.0, "dark frames need different exposures");
        let inv = 1.0 / (t2_us - t1_us);
        let rate: Vec<f32> = d1
            .iter()
            .zip(d2)
            .map(|(&a, &b)| ((b as f64 - a as f64) * inv) as f32)
            .collect();
        let offset = d1
            .iter()
            .zip(&rate)
            .map(|(&a, &r)| (a as f64 - r as f64 * t1_us) as f32)
            .collect();
        DarkModel {
            offset,
            rate_per_us: rate,
        }
    }

    pub fn len(&self) -> usize {
        self.offset.len()
    }

    pub fn is_empty(&self) -> bool {
        self.offset.is_empty()
    }

    /// Dark level of pixel `i` at exposure `t_us`.
    #[inline]
    pub fn at(&self, i: usize, t_us: f64) -> f32 {
        self.offset[i] + self.rate_per_us[i] * t_us as f32
    }
}

/// Flags of one pixel (see the module docs). `dark_dn` is `dark(t)` at the frame's
/// exposure, `white_signal_dn` the white signal above dark scaled to the frame's exposure.
#[inline]
pub fn flags(raw: u16, dark_dn: f32, white: u16, white_signal_dn: f32, saturation: u16) -> u8 {
    let mut f = 0;
    if raw >= saturation {
        f |= SATURATED;
    }
    if raw == 0 || (raw as f32) < dark_dn - UNDERFLOW_MARGIN_DN {
        f |= UNDERFLOW;
    }
    if white >= saturation {
        f |= WHITE_SATURATED;
    }
    if white_signal_dn.is_nan() || white_signal_dn < MIN_WHITE_SIGNAL_DN {
        f |= WEAK_WHITE;
    }
    f
}

/// The exposures `(t_us, t_white_us)` to scale with: the frame's and the white reference's
/// where both are known (from their sidecars); otherwise `(1, 1)`, i.e. the frame is taken
/// to be at the white reference's exposure (no scaling).
pub fn scaling_exposures(frame_us: Option<f64>, white_us: Option<f64>) -> (f64, f64) {
    match (frame_us, white_us) {
        (Some(t), Some(tw)) => (t, tw),
        _ => (1.0, 1.0),
    }
}

/// Exposure-scaled reflectance and flags (see the module docs): `raw` taken at `t_us`,
/// `white` at `t_white_us`; NaN where the flags are not 0. All slices the same length.
#[allow(clippy::too_many_arguments)]
pub fn reflectance_scaled(
    raw: &[u16],
    t_us: f64,
    dark: &DarkModel,
    white: &[u16],
    t_white_us: f64,
    saturation: u16,
    dst: &mut [f32],
    flags_out: &mut [u8],
) {
    reflectance_impl(raw, t_us, dark, white, t_white_us, saturation, dst, flags_out, 0);
}

/// [`reflectance_scaled`] for images whose geometry is measured (checkerboard corner
/// detection), not their radiometry: a pixel flagged [`UNDERFLOW`] and nothing else keeps
/// its value clamped at 0 (in practice 0: it reads below the dark level) instead of NaN.
/// Its flag is still reported in `flags_out`.
///
/// Why: underflow happens in the darkest parts of the image (black checkerboard squares
/// with read noise, a dark frame taken warmer than the frame); as NaN such pixels would
/// spread through demosaicing and punch holes into black squares that corner detection
/// needs intact, while "black" is the right value there for geometry. Clamped rather than
/// the raw negative value: a reading below dark (or at the ADC floor, where the sensor has
/// already clipped) carries no more information than "no signal". Saturated and
/// unreferenced pixels stay NaN: their value is unknown, not just dark.
#[allow(clippy::too_many_arguments)]
pub fn reflectance_scaled_underflow_clamped(
    raw: &[u16],
    t_us: f64,
    dark: &DarkModel,
    white: &[u16],
    t_white_us: f64,
    saturation: u16,
    dst: &mut [f32],
    flags_out: &mut [u8],
) {
    reflectance_impl(
        raw, t_us, dark, white, t_white_us, saturation, dst, flags_out, UNDERFLOW,
    );
}

/// Both of the above: pixels whose flags are all within `clamped` keep their value clamped
/// at 0; any other flag gives NaN.
#[allow(clippy::too_many_arguments)]
#[inline]
fn reflectance_impl(
    raw: &[u16],
    t_us: f64,
    dark: &DarkModel,
    white: &[u16],
    t_white_us: f64,
    saturation: u16,
    dst: &mut [f32],
    flags_out: &mut [u8],
    clamped: u8,
) {
    let n = raw.len();
    assert!(dark.len() == n && white.len() == n && dst.len() == n && flags_out.len() == n);
    let k = (t_us / t_white_us) as f32;
    for i in 0..n {
        let d = dark.at(i, t_us);
        let ws = (white[i] as f32 - dark.at(i, t_white_us)) * k;
        let f = flags(raw[i], d, white[i], ws, saturation);
        flags_out[i] = f;
        dst[i] = if f == 0 {
            (raw[i] as f32 - d) / ws
        } else if f & !clamped == 0 {
            ((raw[i] as f32 - d) / ws).max(0.0)
        } else {
            f32::NAN
        };
    }
}

/// 255 where valid (flags 0), else 0: the validity-mask convention of the pipeline.
pub fn mask_from_flags(flags: &[u8], mask: &mut [u8]) {
    assert_eq!(flags.len(), mask.len());
    for (m, &f) in mask.iter_mut().zip(flags) {
        *m = if f == 0 { 255 } else { 0 };
    }
}

/// When a reference no longer matches the frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StaleTolerance {
    /// Relative exposure difference.
    pub exposure_rel: f64,
    pub gain_db: f64,
    pub temperature_c: f64,
}

impl Default for StaleTolerance {
    fn default() -> Self {
        StaleTolerance {
            exposure_rel: 0.01,
            gain_db: 0.1,
            temperature_c: 2.0,
        }
    }
}

/// What differs between a frame and a reference (empty: the reference is current).
pub fn stale_differences(frame: &FrameMeta, reference: &FrameMeta, tol: &StaleTolerance) -> Vec<String> {
    let mut out = Vec::new();
    if !frame.sensor_id.is_empty() && !reference.sensor_id.is_empty() && frame.sensor_id != reference.sensor_id {
        out.push(format!(
            "sensor {} vs the reference's {}",
            frame.sensor_id, reference.sensor_id
        ));
    }
    let rel = (frame.exposure_us - reference.exposure_us).abs() / reference.exposure_us;
    if rel > tol.exposure_rel {
        out.push(format!(
            "exposure {} us vs {} us (scaled linearly)",
            frame.exposure_us, reference.exposure_us
        ));
    }
    if (frame.gain_db - reference.gain_db).abs() > tol.gain_db {
        out.push(format!("gain {} dB vs {} dB", frame.gain_db, reference.gain_db));
    }
    let dt = frame.sensor_temperature_c - reference.sensor_temperature_c;
    if dt.abs() > tol.temperature_c {
        out.push(format!(
            "sensor temperature {:.1} C vs {:.1} C ({dt:+.1} C)",
            frame.sensor_temperature_c, reference.sensor_temperature_c
        ));
    }
    out
}

/// The stale-reference warning for reference `name` (e.g. `"vis white"`), or None.
pub fn stale_warning(name: &str, frame: &FrameMeta, reference: &FrameMeta, tol: &StaleTolerance) -> Option<String> {
    let d = stale_differences(frame, reference, tol);
    if d.is_empty() {
        None
    } else {
        Some(format!(
            "stale {name} reference (taken {}): frame has {}; take a new reference at the frame's settings",
            if reference.timestamp.is_empty() {
                "at an unknown time"
            } else {
                reference.timestamp.as_str()
            },
            d.join(", ")
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn meta(exposure_us: f64, gain_db: f64, t: f64) -> FrameMeta {
        FrameMeta {
            sensor_id: "S1".into(),
            exposure_us,
            gain_db,
            sensor_temperature_c: t,
            frames_averaged: 16,
            timestamp: "2026-01-01T00:00:00Z".into(),
        }
    }

    #[test]
    fn sidecar_roundtrip_and_errors() {
        let m = meta(10000.0, 0.0, 35.0);
        assert_eq!(FrameMeta::from_toml(&m.to_toml()).unwrap(), m);
        let t = "sensor_id = \"S1\"\nexposure_us = 500\ngain_db = 6.0\nsensor_temperature_c = 40.0\n";
        let m2 = FrameMeta::from_toml(t).unwrap();
        assert_eq!(
            (m2.exposure_us, m2.frames_averaged, m2.timestamp.as_str()),
            (500.0, 1, "")
        );
        let e = FrameMeta::from_toml(&t.replace("500", "0")).unwrap_err();
        assert!(e.to_string().contains("exposure_us"), "{e}");
        assert!(FrameMeta::from_toml("exposure_us = 1.0").is_err());
        assert_eq!(
            sidecar_path(Path::new("/r/vis_white.pgm")),
            Path::new("/r/vis_white.toml")
        );
    }

    #[test]
    fn exposure_scaling_hand_computed() {
        // Dark: 40 DN at 1000 us, 60 DN at 3000 us -> offset 30 DN, 0.01 DN/us.
        let dark = DarkModel::from_two(&[40, 40, 40, 40, 40], 1000.0, &[60, 60, 60, 60, 60], 3000.0);
        assert!((dark.offset[0] - 30.0).abs() < 1e-5 && (dark.rate_per_us[0] - 0.01).abs() < 1e-7);
        // White at t_w = 1000 us: 840 DN (800 above dark(1000) = 40). Frame at 2000 us:
        // dark(2000) = 50; white scaled = 800 x 2 = 1600.
        // raw 450 -> (450 - 50) / 1600 = 0.25.
        let white = [840, 840, 840, 1023, 44];
        let raw = [450, 1023, 0, 450, 450];
        let (mut r, mut f) = ([0f32; 5], [0u8; 5]);
        reflectance_scaled(&raw, 2000.0, &dark, &white, 1000.0, 1023, &mut r, &mut f);
        assert!((r[0] - 0.25).abs() < 1e-6, "{r:?}");
        assert_eq!(f, [0, SATURATED, UNDERFLOW, WHITE_SATURATED, 0]);
        // Pixel 4: white 44 - 40 = 4 DN, x2 = 8 DN >= 4: valid, (450 - 50) / 8 = 50.
        assert!((r[4] - 50.0).abs() < 1e-4);
        assert!(r[1].is_nan() && r[2].is_nan() && r[3].is_nan());
        // Weak white: 41 - 40 = 1 DN at the same exposure.
        assert_eq!(flags(100, 40.0, 41, 1.0, 1023), WEAK_WHITE);
        // Underflow: 31 is more than 8 DN below dark 40; 33 is within noise.
        assert_eq!(flags(31, 40.0, 800, 760.0, 1023), UNDERFLOW);
        assert_eq!(flags(33, 40.0, 800, 760.0, 1023), 0);
        let mut m = [0u8; 5];
        mask_from_flags(&f, &mut m);
        assert_eq!(m, [255, 0, 0, 0, 255]);
        // For geometry: the underflowing pixel 2 is black (0), flagged; the others as above.
        let (mut rc, mut fc) = ([0f32; 5], [0u8; 5]);
        reflectance_scaled_underflow_clamped(&raw, 2000.0, &dark, &white, 1000.0, 1023, &mut rc, &mut fc);
        assert_eq!(fc, f);
        assert_eq!(rc[2], 0.0);
        assert!(rc[1].is_nan() && rc[3].is_nan());
        assert_eq!((rc[0], rc[4]), (r[0], r[4]));
        assert_eq!(scaling_exposures(Some(2000.0), Some(1000.0)), (2000.0, 1000.0));
        assert_eq!(scaling_exposures(Some(2000.0), None), (1.0, 1.0));
        assert_eq!(scaling_exposures(None, Some(1000.0)), (1.0, 1.0));
        // One dark frame: exposure-independent.
        let d1 = DarkModel::from_one(&[32]);
        assert_eq!(d1.at(0, 1e6), 32.0);
    }

    #[test]
    fn stale_reference_check() {
        let r = meta(10000.0, 0.0, 35.0);
        let tol = StaleTolerance::default();
        assert!(stale_warning("vis white", &meta(10050.0, 0.05, 36.5), &r, &tol).is_none());
        let w = stale_warning("vis white", &meta(20000.0, 6.0, 41.0), &r, &tol).unwrap();
        assert!(
            w.starts_with("stale vis white reference (taken 2026-01-01T00:00:00Z)"),
            "{w}"
        );
        assert!(
            w.contains("exposure 20000 us vs 10000 us") && w.contains("gain 6 dB vs 0 dB") && w.contains("+6.0 C"),
            "{w}"
        );
        let mut other = meta(10000.0, 0.0, 35.0);
        other.sensor_id = "S2".into();
        assert_eq!(stale_differences(&other, &r, &tol).len(), 1);
    }
}
