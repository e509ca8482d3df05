//! Scene descriptions (TOML) and the built-in scenes.

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

/// What the cameras look at.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SceneKind {
    /// A ColorChecker Classic (measured spectra) scaled to the field of view, on a plane.
    Colorchecker,
    /// A smooth tissue-like height field with a physical reflectance model.
    Tissue,
    /// A planar checkerboard in a different pose every frame (calibration sets; geometry
    /// and pose ranges in the scene's `[board]` table, see `crate::checkerboard`).
    Checkerboard,
}

/// Motion between consecutive frames.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Motion {
    /// Translation of the surface per frame, millimetres, rig frame (x right, y down, z away).
    pub translate_mm_per_frame: [f64; 3],
    /// In-plane rotation per frame, degrees (colorchecker) / breathing amplitude change
    /// per frame as a fraction (tissue).
    pub rotate_deg_per_frame: f64,
}

/// Sensor noise and reference acquisition.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Noise {
    pub read_noise_e: f64,
    pub dark_offset_dn: f64,
    /// Dark signal non-uniformity (fixed pattern), DN standard deviation.
    pub dsnu_dn: f64,
    /// Photo-response non-uniformity (fixed pattern), relative standard deviation.
    pub prnu: f64,
    /// Frames averaged into each dark / white reference.
    pub reference_frames: u32,
}

/// A scene file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scene {
    pub name: String,
    pub kind: SceneKind,
    /// Seed of the scene's texture and of the sensor noise.
    pub seed: u64,
    /// Distance of the surface's centre from the rig, metres.
    pub distance_m: f64,
    /// Surface tilt about the rig's x and y axes, degrees.
    pub tilt_x_deg: f64,
    pub tilt_y_deg: f64,
    /// Halogen illuminant as a blackbody, kelvin.
    pub illuminant_kelvin: f64,
    /// The white reference's brightest band at the image centre, as a fraction of full well.
    pub white_level: f64,
    pub motion: Motion,
    pub noise: Noise,
    /// Board geometry and pose ranges of `kind = "checkerboard"` (default when absent).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub board: Option<crate::checkerboard::BoardSpec>,
    /// Chromatic magnification of both lenses for any scene: a band centred at `nm` images with a
    /// focal length `f * (1 + chromatic_focal_per_nm * (nm - 550))` (0: none; a checkerboard scene's
    /// `board.chromatic_focal_per_nm` is used when this is 0). The true calibration then carries the
    /// per-band focal scales.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub chromatic_focal_per_nm: f64,
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

impl Scene {
    pub fn builtin(name: &str) -> Option<Scene> {
        let noise = Noise {
            read_noise_e: 8.0,
            dark_offset_dn: 32.0,
            dsnu_dn: 1.0,
            prnu: 0.005,
            reference_frames: 16,
        };
        match name {
            "colorchecker" => Some(Scene {
                name: name.into(),
                kind: SceneKind::Colorchecker,
                seed: 1,
                distance_m: 0.30,
                tilt_x_deg: 6.0,
                tilt_y_deg: -10.0,
                illuminant_kelvin: 3000.0,
                white_level: 0.75,
                motion: Motion {
                    translate_mm_per_frame: [0.12, 0.05, 0.4],
                    rotate_deg_per_frame: 0.15,
                },
                noise,
                board: None,
                chromatic_focal_per_nm: 0.0,
            }),
            "tissue" => Some(Scene {
                name: name.into(),
                kind: SceneKind::Tissue,
                seed: 2,
                distance_m: 0.30,
                tilt_x_deg: 4.0,
                tilt_y_deg: 8.0,
                illuminant_kelvin: 3000.0,
                white_level: 0.75,
                motion: Motion {
                    translate_mm_per_frame: [0.08, -0.04, 0.2],
                    rotate_deg_per_frame: 0.02,
                },
                noise: noise.clone(),
                board: None,
                chromatic_focal_per_nm: 0.0,
            }),
            "checkerboard" => Some(Scene {
                name: name.into(),
                kind: SceneKind::Checkerboard,
                seed: 3,
                distance_m: 0.30,
                tilt_x_deg: 0.0,
                tilt_y_deg: 0.0,
                illuminant_kelvin: 3000.0,
                // Boards at 25 cm facing the light are up to ~1.5x brighter than the white
                // reference at 30 cm: keep them below saturation.
                white_level: 0.5,
                motion: Motion {
                    translate_mm_per_frame: [0.0; 3],
                    rotate_deg_per_frame: 0.0,
                },
                noise,
                board: Some(crate::checkerboard::BoardSpec::default()),
                chromatic_focal_per_nm: 0.0,
            }),
            _ => None,
        }
    }

    pub const BUILTIN: [&'static str; 3] = ["colorchecker", "tissue", "checkerboard"];

    /// A built-in name, or a path to a TOML scene file.
    pub fn resolve(name_or_file: &str) -> Result<Scene> {
        if let Some(s) = Scene::builtin(name_or_file) {
            return Ok(s);
        }
        let path = std::path::Path::new(name_or_file);
        if !path.exists() {
            bail!(
                "scene {name_or_file:?} is neither a built-in scene ({}) nor an existing TOML file",
                Scene::BUILTIN.join(", ")
            );
        }
        let text = std::fs::read_to_string(path).with_context(|| format!("reading scene {}", path.display()))?;
        let s: Scene = toml::from_str(&text).with_context(|| format!("scene file {}", path.display()))?;
        s.validate().with_context(|| format!("scene file {}", path.display()))?;
        Ok(s)
    }

    pub fn validate(&self) -> Result<()> {
        if !(0.15..=0.6).contains(&self.distance_m) {
            bail!(
                "distance_m = {} is outside the rig's working range 0.15-0.6 m",
                self.distance_m
            );
        }
        if !(1000.0..=10000.0).contains(&self.illuminant_kelvin) {
            bail!("illuminant_kelvin = {} is outside 1000-10000 K", self.illuminant_kelvin);
        }
        if !(0.05..=0.95).contains(&self.white_level) {
            bail!(
                "white_level = {} must be within 0.05-0.95 of full well",
                self.white_level
            );
        }
        if self.tilt_x_deg.abs() > 45.0 || self.tilt_y_deg.abs() > 45.0 {
            bail!("tilts above 45 degrees are not supported");
        }
        if self.noise.read_noise_e < 0.0 || self.noise.prnu < 0.0 || self.noise.dsnu_dn < 0.0 {
            bail!("noise parameters must be non-negative");
        }
        if self.noise.reference_frames == 0 {
            bail!("noise.reference_frames must be at least 1");
        }
        if let Some(b) = &self.board {
            b.validate()?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtins_roundtrip_through_toml_and_bad_files_are_named() {
        for name in Scene::BUILTIN {
            let s = Scene::builtin(name).unwrap();
            s.validate().unwrap();
            let back: Scene = toml::from_str(&toml::to_string(&s).unwrap()).unwrap();
            assert_eq!(back, s);
        }
        let dir = std::env::temp_dir().join(format!("hil-sim-scene-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("bad.toml");
        let mut s = toml::to_string(&Scene::builtin("tissue").unwrap()).unwrap();
        s = s.replace("distance_m = 0.3", "distance_m = 3.0");
        std::fs::write(&f, s).unwrap();
        let e = format!("{:#}", Scene::resolve(f.to_str().unwrap()).unwrap_err());
        assert!(e.contains("bad.toml") && e.contains("distance_m"), "{e}");
        assert!(Scene::resolve("nope")
            .unwrap_err()
            .to_string()
            .contains("colorchecker, tissue, checkerboard"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
