//! XIMEA `sensor_calibration` files (xiSpec / IMEC snapshot mosaic units): read and write.
//!
//! The format is the one real units ship with (`sensor_calibration version="3"`, schema
//! `HSI_calibration_V2.0.1.xsd`). This module reads what the pipeline needs and writes
//! files that carry the same elements, so the simulator's emulated units are described
//! exactly like real ones.
//!
//! # Mosaic convention (written down once)
//! Band `index` of a `filter_zone` with `pattern_width = m` sits at
//! `(row, col) = (index / m, index % m)` within the pattern, counted from the filter
//! area's origin (`offset_x`, `offset_y` on the full sensor). A raw image that holds only
//! the filter area (the "active area") therefore has band `index` at every pixel with
//! `(y % n, x % m) == (index / m, index % m)`.

use std::fmt::Write as _;

/// Error in a sensor calibration file; names the element and what is wrong.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SensorError {
    #[error("sensor calibration XML is not well-formed: {0}")]
    Xml(String),
    #[error("sensor calibration: element <{element}>: {what}")]
    Element { element: String, what: String },
}

fn el(element: &str, what: impl Into<String>) -> SensorError {
    SensorError::Element {
        element: element.to_string(),
        what: what.into(),
    }
}

/// One Fabry-Perot (or other) peak of a band's response.
#[derive(Clone, Debug, PartialEq)]
pub struct Peak {
    pub order: i32,
    pub wavelength_nm: f64,
    pub fwhm_nm: f64,
    pub qe: f64,
    pub contribution: f64,
}

/// One band (one position of the mosaic pattern).
#[derive(Clone, Debug, PartialEq)]
pub struct Band {
    pub index: usize,
    pub selected: bool,
    pub peaks: Vec<Peak>,
    /// Response on [`SensorCalibration::sample_points_nm`] (the filter alone, before the
    /// optical components such as the external band-pass).
    pub response: Vec<f64>,
}

impl Band {
    /// The band's nominal peak: the first-order peak with the largest contribution (or
    /// the largest contribution of any order if there is no first-order peak).
    pub fn main_peak(&self) -> Option<&Peak> {
        let by_contribution = |a: &&Peak, b: &&Peak| a.contribution.total_cmp(&b.contribution);
        self.peaks
            .iter()
            .filter(|p| p.order == 1)
            .max_by(by_contribution)
            .or_else(|| self.peaks.iter().max_by(by_contribution))
    }
}

/// An optical component in front of the sensor (e.g. the band-pass filter).
#[derive(Clone, Debug, PartialEq)]
pub struct OpticalComponent {
    pub kind: String,
    pub tag: String,
    pub description: String,
    pub sample_points_nm: Vec<f64>,
    /// Transmission (0..1) on `sample_points_nm`.
    pub response: Vec<f64>,
}

/// A virtual band of a spectral-correction matrix.
#[derive(Clone, Debug, PartialEq)]
pub struct VirtualBand {
    pub wavelength_nm: f64,
    pub fwhm_nm: f64,
    pub coefficients: Vec<f64>,
}

/// A spectral-correction matrix (`hsi_reflectance`, `hsi_irradiance`).
#[derive(Clone, Debug, PartialEq)]
pub struct CorrectionMatrix {
    pub name: String,
    pub algorithm: String,
    pub virtual_bands: Vec<VirtualBand>,
}

/// Where the mosaic sits on the full sensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FilterArea {
    pub offset_x: usize,
    pub offset_y: usize,
    pub width: usize,
    pub height: usize,
}

/// A unit's calibration file, as far as the pipeline and simulator use it.
#[derive(Clone, Debug, PartialEq)]
pub struct SensorCalibration {
    pub sensor_id: String,
    pub sensor_type: String,
    pub width_px: usize,
    pub height_px: usize,
    pub pixel_pitch_um: f64,
    pub bit_depth: u32,
    pub full_well_capacity_e: f64,
    pub sample_points_nm: Vec<f64>,
    pub filter_area: FilterArea,
    pub pattern_width: usize,
    pub pattern_height: usize,
    pub spectral_range_nm: (f64, f64),
    pub bands: Vec<Band>,
    pub optical_components: Vec<OpticalComponent>,
    pub correction_matrices: Vec<CorrectionMatrix>,
}

/// Linear interpolation of `(xs, ys)` at `x`, holding the end values outside.
pub fn interp(xs: &[f64], ys: &[f64], x: f64) -> f64 {
    debug_assert_eq!(xs.len(), ys.len());
    if xs.is_empty() {
        return 0.0;
    }
    if x <= xs[0] {
        return ys[0];
    }
    if x >= xs[xs.len() - 1] {
        return ys[ys.len() - 1];
    }
    let i = xs.partition_point(|&v| v <= x).max(1) - 1;
    let t = (x - xs[i]) / (xs[i + 1] - xs[i]);
    ys[i] + t * (ys[i + 1] - ys[i])
}

impl SensorCalibration {
    /// Number of bands in the mosaic pattern.
    pub fn pattern_len(&self) -> usize {
        self.pattern_width * self.pattern_height
    }

    /// `(row, col)` of band `index` within the pattern (see the module docs).
    pub fn band_position(&self, index: usize) -> (usize, usize) {
        (index / self.pattern_width, index % self.pattern_width)
    }

    /// The band index at active-area pixel `(x, y)`.
    pub fn band_at(&self, x: usize, y: usize) -> usize {
        (y % self.pattern_height) * self.pattern_width + (x % self.pattern_width)
    }

    /// Product of all optical components' transmissions at `nm` (1 if there are none).
    pub fn optics_transmission(&self, nm: f64) -> f64 {
        self.optical_components
            .iter()
            .map(|c| interp(&c.sample_points_nm, &c.response, nm).max(0.0))
            .product()
    }

    /// The band's full response at `nm`: filter response times the optics' transmission.
    pub fn full_response(&self, band: usize, nm: f64) -> f64 {
        interp(&self.sample_points_nm, &self.bands[band].response, nm).max(0.0) * self.optics_transmission(nm)
    }

    /// Nominal (centre, FWHM) of every band in pattern order.
    pub fn band_centres(&self) -> Vec<(f64, f64)> {
        self.bands
            .iter()
            .map(|b| {
                b.main_peak()
                    .map(|p| (p.wavelength_nm, p.fwhm_nm))
                    .unwrap_or((f64::NAN, f64::NAN))
            })
            .collect()
    }

    /// Parses a calibration file and checks it for consistency.
    pub fn from_xml(text: &str) -> Result<Self, SensorError> {
        let doc = roxmltree::Document::parse(text).map_err(|e| SensorError::Xml(e.to_string()))?;
        let root = doc.root_element();
        if root.tag_name().name() != "sensor_calibration" {
            return Err(el(root.tag_name().name(), "root element must be <sensor_calibration>"));
        }
        let info = child(root, "sensor_info")?;
        let filter_info = child(root, "filter_info")?;
        let cal_info = child(filter_info, "calibration_info")?;
        let sample_points_nm = values(child(cal_info, "sample_points_nm")?)?;
        let zones = child(filter_info, "filter_zones")?;
        let zone = zones
            .children()
            .find(|n| n.has_tag_name("filter_zone"))
            .ok_or_else(|| el("filter_zones", "no <filter_zone>"))?;
        if let Some(layout) = zone.attribute("layout") {
            if layout != "MOSAIC" {
                return Err(el(
                    "filter_zone",
                    format!("layout {layout:?} is not supported (only MOSAIC)"),
                ));
            }
        }
        let area = child(zone, "filter_area")?;
        let filter_area = FilterArea {
            offset_x: num(area, "offset_x")?,
            offset_y: num(area, "offset_y")?,
            width: num(area, "width")?,
            height: num(area, "height")?,
        };
        let mut bands = Vec::new();
        for b in child(zone, "bands")?.children().filter(|n| n.has_tag_name("band")) {
            let index: usize = attr(b, "index")?;
            let selected = b.attribute("selected").map(|s| s == "true").unwrap_or(true);
            let mut peaks = Vec::new();
            if let Some(ps) = b.children().find(|n| n.has_tag_name("peaks")) {
                for p in ps.children().filter(|n| n.has_tag_name("peak")) {
                    peaks.push(Peak {
                        order: p.attribute("order").and_then(|o| o.parse().ok()).unwrap_or(1),
                        wavelength_nm: num(p, "wavelength_nm")?,
                        fwhm_nm: num(p, "fwhm_nm")?,
                        qe: opt_num(p, "QE")?.unwrap_or(f64::NAN),
                        contribution: opt_num(p, "contribution")?.unwrap_or(1.0),
                    });
                }
            }
            let response = values(child(b, "response")?)?;
            if response.len() != sample_points_nm.len() {
                return Err(el(
                    "response",
                    format!(
                        "band {index} has {} response values, sample_points_nm has {}",
                        response.len(),
                        sample_points_nm.len()
                    ),
                ));
            }
            bands.push(Band {
                index,
                selected,
                peaks,
                response,
            });
        }
        bands.sort_by_key(|b| b.index);
        let mut optical_components = Vec::new();
        let mut correction_matrices = Vec::new();
        if let Some(sys) = root.children().find(|n| n.has_tag_name("system_info")) {
            if let Some(ocs) = sys.children().find(|n| n.has_tag_name("optical_components")) {
                for oc in ocs.children().filter(|n| n.has_tag_name("optical_component")) {
                    let sp = values(child(oc, "sample_points_nm")?)?;
                    let resp = values(child(oc, "response")?)?;
                    if sp.len() != resp.len() || sp.is_empty() {
                        return Err(el(
                            "optical_component",
                            "sample_points_nm and response differ in length",
                        ));
                    }
                    let max = resp.iter().cloned().fold(0.0, f64::max);
                    // Measured transmissions come in percent in some files, fractions in others.
                    let resp = if max > 1.5 {
                        resp.iter().map(|v| v / 100.0).collect()
                    } else {
                        resp
                    };
                    optical_components.push(OpticalComponent {
                        kind: opt_text(oc, "type").unwrap_or_default(),
                        tag: opt_text(oc, "tag").unwrap_or_default(),
                        description: opt_text(oc, "description").unwrap_or_default(),
                        sample_points_nm: sp,
                        response: resp,
                    });
                }
            }
            if let Some(sci) = sys.children().find(|n| n.has_tag_name("spectral_correction_info")) {
                if let Some(cms) = sci.children().find(|n| n.has_tag_name("correction_matrices")) {
                    for cm in cms.children().filter(|n| n.has_tag_name("correction_matrix")) {
                        let mut vbs = Vec::new();
                        for vb in child(cm, "virtual_bands")?
                            .children()
                            .filter(|n| n.has_tag_name("virtual_band"))
                        {
                            vbs.push(VirtualBand {
                                wavelength_nm: num(vb, "wavelength_nm")?,
                                fwhm_nm: num(vb, "fwhm_nm")?,
                                coefficients: values(child(vb, "coefficients")?)?,
                            });
                        }
                        correction_matrices.push(CorrectionMatrix {
                            name: opt_text(cm, "name").unwrap_or_default(),
                            algorithm: opt_text(cm, "algorithm").unwrap_or_default(),
                            virtual_bands: vbs,
                        });
                    }
                }
            }
        }
        let cal = SensorCalibration {
            sensor_id: root.attribute("sensor_id").unwrap_or("").to_string(),
            sensor_type: info.attribute("sensor_type").unwrap_or("").to_string(),
            width_px: num(info, "width_px")?,
            height_px: num(info, "height_px")?,
            pixel_pitch_um: num(info, "pixel_pitch_um")?,
            bit_depth: num(info, "bit_depth")?,
            full_well_capacity_e: opt_num(info, "full_well_capacity_e")?.unwrap_or(f64::NAN),
            sample_points_nm,
            filter_area,
            pattern_width: num(zone, "pattern_width")?,
            pattern_height: num(zone, "pattern_height")?,
            spectral_range_nm: (
                opt_num(zone, "spectral_range_start_nm")?.unwrap_or(f64::NAN),
                opt_num(zone, "spectral_range_end_nm")?.unwrap_or(f64::NAN),
            ),
            bands,
            optical_components,
            correction_matrices,
        };
        cal.validate()?;
        Ok(cal)
    }

    /// Consistency checks shared by the reader and the writer.
    pub fn validate(&self) -> Result<(), SensorError> {
        if self.pattern_width == 0 || self.pattern_height == 0 || self.pattern_width > 16 || self.pattern_height > 16 {
            return Err(el(
                "pattern_width",
                format!(
                    "pattern {}x{} is not supported",
                    self.pattern_width, self.pattern_height
                ),
            ));
        }
        if self.bands.len() != self.pattern_len() {
            return Err(el(
                "bands",
                format!(
                    "{} bands for a {}x{} pattern (expected {})",
                    self.bands.len(),
                    self.pattern_width,
                    self.pattern_height,
                    self.pattern_len()
                ),
            ));
        }
        for (i, b) in self.bands.iter().enumerate() {
            if b.index != i {
                return Err(el(
                    "band",
                    format!(
                        "band indices must be 0..{} without gaps; found {}",
                        self.pattern_len(),
                        b.index
                    ),
                ));
            }
            if b.main_peak().is_none() {
                return Err(el("peaks", format!("band {i} has no <peak>")));
            }
        }
        let fa = self.filter_area;
        if fa.width == 0
            || fa.height == 0
            || fa.offset_x + fa.width > self.width_px
            || fa.offset_y + fa.height > self.height_px
        {
            return Err(el(
                "filter_area",
                format!(
                    "{}x{} at ({}, {}) does not fit the {}x{} sensor",
                    fa.width, fa.height, fa.offset_x, fa.offset_y, self.width_px, self.height_px
                ),
            ));
        }
        if self.bit_depth == 0 || self.bit_depth > 16 {
            return Err(el("bit_depth", format!("{} is outside 1..=16", self.bit_depth)));
        }
        if self.sample_points_nm.windows(2).any(|w| w[1] <= w[0]) {
            return Err(el("sample_points_nm", "values must increase"));
        }
        for cm in &self.correction_matrices {
            for vb in &cm.virtual_bands {
                if vb.coefficients.len() != self.pattern_len() {
                    return Err(el(
                        "coefficients",
                        format!(
                            "matrix {:?}: virtual band at {} nm has {} coefficients, pattern has {} bands",
                            cm.name,
                            vb.wavelength_nm,
                            vb.coefficients.len(),
                            self.pattern_len()
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    /// Writes the file in the XIMEA format (same elements and nesting as real units' files).
    pub fn to_xml(&self) -> String {
        let mut s = String::with_capacity(64 * 1024);
        let vals = |v: &[f64]| v.iter().map(|x| format!("{x:.6}")).collect::<Vec<_>>().join(" ");
        let _ = writeln!(s, r#"<?xml version="1.0" encoding="utf-8"?>"#);
        let _ = writeln!(
            s,
            r#"<sensor_calibration version="3" sensor_id="{}" created="2026-01-01T00:00:00" modified="2026-01-01T00:00:00Z" software="specfuse" software_version="{}">"#,
            xml_escape(&self.sensor_id),
            env!("CARGO_PKG_VERSION")
        );
        let _ = writeln!(
            s,
            r#"  <sensor_info version="2" sensor_type="{}">"#,
            xml_escape(&self.sensor_type)
        );
        let _ = writeln!(s, "    <width_px>{}</width_px>", self.width_px);
        let _ = writeln!(s, "    <height_px>{}</height_px>", self.height_px);
        let _ = writeln!(s, "    <pixel_pitch_um>{}</pixel_pitch_um>", self.pixel_pitch_um);
        let _ = writeln!(s, "    <bit_depth>{}</bit_depth>", self.bit_depth);
        let _ = writeln!(
            s,
            "    <full_well_capacity_e>{}</full_well_capacity_e>",
            self.full_well_capacity_e
        );
        let _ = writeln!(s, "  </sensor_info>");
        let _ = writeln!(s, r#"  <filter_info version="1">"#);
        let _ = writeln!(s, r#"    <calibration_info version="5">"#);
        let _ = writeln!(
            s,
            r#"      <sample_points_nm nr_elements="{}" values="{}" />"#,
            self.sample_points_nm.len(),
            vals(&self.sample_points_nm)
        );
        let _ = writeln!(s, "    </calibration_info>\n    <filter_zones>");
        let _ = writeln!(s, r#"      <filter_zone version="3" layout="MOSAIC" index="0">"#);
        let fa = self.filter_area;
        let _ = writeln!(
            s,
            "        <filter_area version=\"0\">\n          <offset_x>{}</offset_x>\n          <offset_y>{}</offset_y>\n          <width>{}</width>\n          <height>{}</height>\n        </filter_area>",
            fa.offset_x, fa.offset_y, fa.width, fa.height
        );
        let _ = writeln!(s, "        <pattern_width>{}</pattern_width>", self.pattern_width);
        let _ = writeln!(s, "        <pattern_height>{}</pattern_height>", self.pattern_height);
        let _ = writeln!(
            s,
            "        <filter_width>1</filter_width>\n        <filter_height>1</filter_height>"
        );
        let _ = writeln!(
            s,
            "        <spectral_range_start_nm>{}</spectral_range_start_nm>",
            self.spectral_range_nm.0
        );
        let _ = writeln!(
            s,
            "        <spectral_range_end_nm>{}</spectral_range_end_nm>",
            self.spectral_range_nm.1
        );
        let _ = writeln!(s, "        <bands>");
        for b in &self.bands {
            let _ = writeln!(
                s,
                r#"          <band version="4" index="{}" selected="{}">"#,
                b.index, b.selected
            );
            let _ = writeln!(s, "            <peaks>");
            for p in &b.peaks {
                let _ = writeln!(
                    s,
                    "              <peak version=\"2\" order=\"{}\" shape=\"Fabry-Perot\">\n                <wavelength_nm>{:.6}</wavelength_nm>\n                <fwhm_nm>{:.6}</fwhm_nm>\n                <QE>{:.6}</QE>\n                <contribution>{:.6}</contribution>\n              </peak>",
                    p.order, p.wavelength_nm, p.fwhm_nm, p.qe, p.contribution
                );
            }
            let _ = writeln!(s, "            </peaks>");
            let _ = writeln!(
                s,
                r#"            <response nr_elements="{}" values="{}" />"#,
                b.response.len(),
                vals(&b.response)
            );
            let _ = writeln!(s, "          </band>");
        }
        let _ = writeln!(
            s,
            "        </bands>\n      </filter_zone>\n    </filter_zones>\n  </filter_info>"
        );
        let _ = writeln!(s, r#"  <system_info version="0">"#);
        let _ = writeln!(s, "    <optical_components>");
        for oc in &self.optical_components {
            let _ = writeln!(
                s,
                "      <optical_component version=\"2\">\n        <type>{}</type>\n        <tag>{}</tag>\n        <description>{}</description>",
                xml_escape(&oc.kind),
                xml_escape(&oc.tag),
                xml_escape(&oc.description)
            );
            let _ = writeln!(
                s,
                r#"        <sample_points_nm nr_elements="{}" values="{}" />"#,
                oc.sample_points_nm.len(),
                vals(&oc.sample_points_nm)
            );
            let _ = writeln!(
                s,
                r#"        <response nr_elements="{}" values="{}" />"#,
                oc.response.len(),
                vals(&oc.response)
            );
            let _ = writeln!(s, "      </optical_component>");
        }
        let _ = writeln!(s, "    </optical_components>");
        let _ = writeln!(
            s,
            "    <spectral_correction_info version=\"0\">\n      <correction_matrices>"
        );
        for cm in &self.correction_matrices {
            let _ = writeln!(
                s,
                "        <correction_matrix version=\"6\">\n          <name>{}</name>\n          <algorithm>{}</algorithm>\n          <virtual_bands>",
                xml_escape(&cm.name),
                xml_escape(&cm.algorithm)
            );
            for vb in &cm.virtual_bands {
                let _ = writeln!(
                    s,
                    "            <virtual_band version=\"3\">\n              <wavelength_nm>{:.6}</wavelength_nm>\n              <fwhm_nm>{:.6}</fwhm_nm>\n              <coefficients nr_elements=\"{}\" values=\"{}\" />\n            </virtual_band>",
                    vb.wavelength_nm,
                    vb.fwhm_nm,
                    vb.coefficients.len(),
                    vals(&vb.coefficients)
                );
            }
            let _ = writeln!(s, "          </virtual_bands>\n        </correction_matrix>");
        }
        let _ = writeln!(
            s,
            "      </correction_matrices>\n    </spectral_correction_info>\n  </system_info>"
        );
        let _ = writeln!(s, "</sensor_calibration>");
        s
    }
}

fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

fn child<'a, 'i>(n: roxmltree::Node<'a, 'i>, name: &str) -> Result<roxmltree::Node<'a, 'i>, SensorError> {
    n.children()
        .find(|c| c.has_tag_name(name))
        .ok_or_else(|| el(n.tag_name().name(), format!("missing child <{name}>")))
}

fn opt_text(n: roxmltree::Node, name: &str) -> Option<String> {
    n.children()
        .find(|c| c.has_tag_name(name))
        .and_then(|c| c.text())
        .map(|t| t.trim().to_string())
}

fn num<T: std::str::FromStr>(n: roxmltree::Node, name: &str) -> Result<T, SensorError> {
    let c = child(n, name)?;
    let t = c.text().unwrap_or("").trim();
    t.parse().map_err(|_| el(name, format!("{t:?} is not a valid number")))
}

fn opt_num(n: roxmltree::Node, name: &str) -> Result<Option<f64>, SensorError> {
    match n.children().find(|c| c.has_tag_name(name)) {
        None => Ok(None),
        Some(_) => num(n, name).map(Some),
    }
}

fn attr<T: std::str::FromStr>(n: roxmltree::Node, name: &str) -> Result<T, SensorError> {
    let v = n
        .attribute(name)
        .ok_or_else(|| el(n.tag_name().name(), format!("missing attribute {name:?}")))?;
    v.parse()
        .map_err(|_| el(n.tag_name().name(), format!("attribute {name}={v:?} is not valid")))
}

/// Reads a `values="..."` list and checks it against `nr_elements`.
fn values(n: roxmltree::Node) -> Result<Vec<f64>, SensorError> {
    let name = n.tag_name().name();
    let text = n
        .attribute("values")
        .ok_or_else(|| el(name, "missing attribute \"values\""))?;
    let v: Vec<f64> = text
        .split_ascii_whitespace()
        .map(|t| {
            t.parse::<f64>()
                .map_err(|_| el(name, format!("{t:?} in values is not a number")))
        })
        .collect::<Result<_, _>>()?;
    if let Some(nr) = n.attribute("nr_elements") {
        let nr: usize = nr
            .parse()
            .map_err(|_| el(name, format!("nr_elements={nr:?} is not a number")))?;
        if nr != v.len() {
            return Err(el(name, format!("nr_elements={nr} but {} values", v.len())));
        }
    }
    if v.iter().any(|x| !x.is_finite()) {
        return Err(el(name, "values contain a non-finite number"));
    }
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn real_vis3() -> Option<String> {
        let p = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../../shared/data/sensors/ximea-xispec-vis3-CMV2K-SSM4x4-460_600-15.7.20.6.xml"
        );
        std::fs::read_to_string(p).ok()
    }

    #[test]
    fn reads_the_real_vis3_unit() {
        let Some(text) = real_vis3() else {
            panic!("../shared/data/sensors VIS3 file is missing; the tests need ../shared beside the repository");
        };
        let c = SensorCalibration::from_xml(&text).unwrap();
        assert_eq!((c.width_px, c.height_px, c.bit_depth), (2048, 1088, 10));
        assert_eq!((c.pattern_width, c.pattern_height, c.bands.len()), (4, 4, 16));
        assert_eq!(c.sample_points_nm.len(), 601);
        assert_eq!(c.bands[0].main_peak().unwrap().wavelength_nm, 570.491915);
        assert_eq!(c.bands[15].main_peak().unwrap().wavelength_nm, 484.507464);
        // The mosaic convention against the published unit: row 0 holds the ~570-595 nm
        // bands, row 3 the ~460-485 nm bands, increasing along each row.
        for row in 0..4 {
            let wl: Vec<f64> = (0..4).map(|col| c.band_centres()[row * 4 + col].0).collect();
            assert!(wl.windows(2).all(|w| w[1] > w[0]), "row {row}: {wl:?}");
        }
        assert_eq!(c.band_at(0, 0), 0);
        assert_eq!(c.band_at(3, 0), 3);
        assert_eq!(c.band_at(0, 3), 12);
        assert_eq!(c.band_at(5, 6), 9);
        assert_eq!(c.band_position(9), (2, 1));
        assert_eq!(c.optical_components.len(), 1);
        let t = c.optics_transmission(530.0);
        assert!(t > 0.8 && t <= 1.0, "band-pass at 530 nm: {t}");
        assert!(c.optics_transmission(700.0) < 0.05);
        assert_eq!(c.correction_matrices.len(), 2);
        assert_eq!(c.correction_matrices[0].name, "hsi_reflectance");
        assert_eq!(c.correction_matrices[0].virtual_bands.len(), 16);
    }

    #[test]
    fn write_then_read_is_identity_to_printed_precision() {
        let text = real_vis3().expect("shared data");
        let c = SensorCalibration::from_xml(&text).unwrap();
        let c2 = SensorCalibration::from_xml(&c.to_xml()).unwrap();
        assert_eq!(c2.bands.len(), 16);
        assert_eq!(c2.filter_area, c.filter_area);
        for (a, b) in c.bands.iter().zip(&c2.bands) {
            assert!((a.main_peak().unwrap().wavelength_nm - b.main_peak().unwrap().wavelength_nm).abs() < 1e-5);
            assert!(a.response.iter().zip(&b.response).all(|(x, y)| (x - y).abs() < 1e-6));
        }
        assert_eq!(c2.correction_matrices[1].name, c.correction_matrices[1].name);
    }

    #[test]
    fn inconsistent_files_name_the_element() {
        let text = real_vis3().expect("shared data");
        let bad = text.replacen(
            "<pattern_width>4</pattern_width>",
            "<pattern_width>5</pattern_width>",
            1,
        );
        let e = SensorCalibration::from_xml(&bad).unwrap_err().to_string();
        assert!(e.contains("bands") && e.contains("5x4"), "{e}");
        let bad = text.replacen("<width>2048</width>", "<width>2049</width>", 1);
        assert!(SensorCalibration::from_xml(&bad)
            .unwrap_err()
            .to_string()
            .contains("filter_area"));
        let bad = text.replacen("nr_elements=\"601\"", "nr_elements=\"600\"", 1);
        assert!(SensorCalibration::from_xml(&bad)
            .unwrap_err()
            .to_string()
            .contains("nr_elements=600"));
        assert!(matches!(SensorCalibration::from_xml("<a>"), Err(SensorError::Xml(_))));
        let bad = text.replacen("<bit_depth>10</bit_depth>", "<bit_depth>ten</bit_depth>", 1);
        assert!(SensorCalibration::from_xml(&bad)
            .unwrap_err()
            .to_string()
            .contains("<bit_depth>"));
    }
}
