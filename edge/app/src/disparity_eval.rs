//! `specfuse-edge eval disparity`: disparity methods side by side on pairs with ground
//! truth, in one run.
//!
//! Data:
//! - `--middlebury DIR`: the Middlebury 2001/2003 pairs of `../shared/data/stereo/
//!   middlebury` (tsukuba im3/im4 disp3 x16, venus im2/im6 disp2 x8, teddy and cones
//!   im2/im6 disp2 x4; 0 = unknown). With `--tone-curves` each view gets its own random
//!   monotonic curve per colour channel before the grey conversion (the paper's
//!   cross-spectral simulation; seeded by `--seed`).
//! - `--dataset DIR`: a `hil-sim dataset --kind stereo` folder (`left/right/disp/valid.npy`,
//!   Middlebury convention), e.g. held-out simulated cross-spectral pairs.
//!
//! Metrics on the ground truth's known pixels: EPE (mean |d - gt| where the method gave a
//! value), bad-N (% of known pixels whose error exceeds N px, a missing value counting as
//! bad, so sparse and dense methods compare fairly), density (% with a value), and the
//! median time per pair. `--save DIR` writes each pair's grey inputs (8-bit PNG, as the
//! methods saw them) so external references (OpenCV SGBM, `models/tools/sgbm.py`) run on
//! the same images; `--score NAME=DIR` adds the PFMs `DIR/<pair>.pfm` of such a reference
//! to the table. `--lr-check PX` adds each method with a left-right consistency check; a
//! network's row with the 1 px check is what `specfuse-edge disparity --method M` writes by
//! default, its row without one what it writes with `--dense`.
//! A second table scores every row on the same pixels (the known pixels where every row
//! has a value), so sparse and dense methods' accuracy compare directly.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use hil_sim::rng::Rng;
use hil_sim::tone::ToneCurve;
use specfuse_core::image::{Cube, Plane};
use specfuse_proto::files::{read_npy, read_pfm};

use crate::nn_cmd::{classic_middlebury, classic_middlebury_checked, DisparityChoice, NnArgs};

#[derive(clap::Args, Debug)]
pub struct EvalDisparityArgs {
    /// Comma-separated methods: classic, stereonet (the network, refined), stereonet-raw, raft.
    #[arg(long, default_value = "classic,stereonet,raft")]
    pub methods: String,
    /// Folder with the Middlebury pairs (tsukuba, venus, teddy, cones).
    #[arg(long)]
    pub middlebury: Option<PathBuf>,
    /// A `hil-sim dataset --kind stereo` folder.
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    /// At most this many pairs of the dataset (from its end: the held-out part).
    #[arg(long, default_value_t = 20)]
    pub dataset_pairs: usize,
    /// Different random tone curves per view and channel (Middlebury pairs).
    #[arg(long)]
    pub tone_curves: bool,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Write each pair's grey inputs here (PNG) for external references.
    #[arg(long)]
    pub save: Option<PathBuf>,
    /// Score a reference's PFMs: NAME=DIR with DIR/<pair>.pfm.
    #[arg(long)]
    pub score: Vec<String>,
    /// Also score every method with a left-right consistency check of PX pixels (the
    /// right view's disparity from the mirrored pair; inconsistent pixels dropped).
    #[arg(long, value_name = "PX")]
    pub lr_check: Option<f32>,
    /// Comma-separated reductions to run every method at, each a row of its own (`stereonet
    /// 1/2`), the map upsampled to the pair: a network (and its refinement) at 1/N of the
    /// pair, as `specfuse-edge disparity --net-scale N`; the classic search down to 1/N
    /// (finest level log2 N). Default: the disparity command's (the classic search to full
    /// size, the networks at 1 up to 544x1024).
    #[arg(long, value_name = "N,...")]
    pub scales: Option<String>,
    /// The search bound given for every pair: PX, or `quarter-width` (what `specfuse-edge
    /// disparity` searches without `--max-disp`). Default: each pair's largest true
    /// disparity x 1.1, rounded up (the tight bound of a user who knows the scene).
    #[arg(long, value_name = "PX|quarter-width")]
    pub max_disp: Option<MaxDisp>,
    /// Also write the tables to this Markdown file, under the command that made them (the
    /// stereo model cards include `models/comparisons/disparity_*.md`, written so by
    /// `cargo xtask bench-nn`).
    #[arg(long, value_name = "FILE")]
    pub table_out: Option<PathBuf>,
    #[command(flatten)]
    pub nn: NnArgs,
}

/// `eval disparity --max-disp`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum MaxDisp {
    Pixels(f64),
    QuarterWidth,
}

impl std::str::FromStr for MaxDisp {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if s == "quarter-width" {
            return Ok(Self::QuarterWidth);
        }
        match s.parse::<f64>() {
            Ok(v) if v > 0.0 && v.is_finite() => Ok(Self::Pixels(v)),
            _ => Err(format!("'{s}': a positive number of pixels or quarter-width")),
        }
    }
}

impl MaxDisp {
    /// The bound for a pair `width` pixels wide, at most the widest disparity it can show
    /// (as the search functions clamp it; the `--save`d `.maxdisp` for SGBM is the same).
    fn for_width(self, width: usize) -> f64 {
        let bound = match self {
            Self::Pixels(v) => v,
            Self::QuarterWidth => crate::nn_cmd::default_max_disp(width),
        };
        bound.min(specfuse_core::disparity::widest_disparity(width))
    }
}

/// One pair with ground truth (Middlebury convention, NaN = unknown).
struct Pair {
    name: String,
    left: Plane,
    right: Plane,
    gt: Vec<f32>,
    max_disp: f64,
}

/// Middlebury pairs: (folder, left, right, ground truth, scale).
const MIDDLEBURY: [(&str, &str, &str, &str, f32); 4] = [
    ("tsukuba", "im3", "im4", "disp3", 16.0),
    ("venus", "im2", "im6", "disp2", 8.0),
    ("teddy", "im2", "im6", "disp2", 4.0),
    ("cones", "im2", "im6", "disp2", 4.0),
];

fn find(dir: &Path, stem: &str) -> Result<PathBuf> {
    for ext in ["png", "ppm", "pgm"] {
        let p = dir.join(format!("{stem}.{ext}"));
        if p.is_file() {
            return Ok(p);
        }
    }
    bail!("{}: no {stem}.png/.ppm/.pgm", dir.display())
}

/// Grey as the pipeline makes it, after optional per-channel tone curves (on [0, 1]).
fn toned_grey(path: &Path, curves: Option<&[ToneCurve]>) -> Result<Plane> {
    let mut c: Cube = crate::calibrate_cmd::read_channels(path)?;
    let maxv = c.data.iter().copied().fold(0.0f32, f32::max);
    let full = if maxv > 255.0 { 65535.0 } else { 255.0 };
    if let Some(curves) = curves {
        for b in 0..c.bands {
            let t = curves[b % curves.len()];
            for v in c.band_mut(b) {
                *v = t.apply(*v / full);
            }
        }
    }
    let mut g = Plane::new(c.width, c.height);
    specfuse_core::pipeline::grey_from_cube(&c, &mut g);
    Ok(g)
}

fn middlebury_pairs(dir: &Path, tone: bool, seed: u64) -> Result<Vec<Pair>> {
    let mut pairs = Vec::new();
    let mut rng = Rng::new(&[seed, 0x70_6e_65]);
    for (name, l, r, d, scale) in MIDDLEBURY {
        let sub = dir.join(name);
        if !sub.is_dir() {
            continue;
        }
        let curves: Vec<Vec<ToneCurve>> = (0..2)
            .map(|_| (0..3).map(|_| ToneCurve::random(&mut rng)).collect())
            .collect();
        let left = toned_grey(&find(&sub, l)?, tone.then_some(&curves[0][..]))?;
        let right = toned_grey(&find(&sub, r)?, tone.then_some(&curves[1][..]))?;
        let gt_img = crate::calibrate_cmd::read_channels(&find(&sub, d)?)?;
        if (gt_img.width, gt_img.height) != (left.width, left.height) {
            bail!("{}: ground truth size differs from the images", sub.display());
        }
        let gt: Vec<f32> = gt_img.data[..left.width * left.height]
            .iter()
            .map(|&v| if v > 0.0 { v / scale } else { f32::NAN })
            .collect();
        let max_disp = gt.iter().copied().filter(|v| v.is_finite()).fold(0.0f32, f32::max) as f64;
        let label = if tone {
            format!(
                "{name} (tone {} | {})",
                curves[0].iter().map(|c| c.name()).collect::<Vec<_>>().join(","),
                curves[1].iter().map(|c| c.name()).collect::<Vec<_>>().join(",")
            )
        } else {
            name.to_string()
        };
        pairs.push(Pair {
            name: label,
            left,
            right,
            gt,
            // The search interval a user would give: the scene's range rounded up.
            max_disp: (max_disp * 1.1).ceil(),
        });
    }
    if pairs.is_empty() {
        bail!("{}: none of tsukuba, venus, teddy, cones found", dir.display());
    }
    Ok(pairs)
}

fn dataset_pairs(dir: &Path, max: usize) -> Result<Vec<Pair>> {
    let load = |n: &str| -> Result<specfuse_proto::files::Npy> {
        let p = dir.join(format!("{n}.npy"));
        read_npy(&p).with_context(|| format!("reading {}", p.display()))
    };
    let (l, r, d) = (load("left")?, load("right")?, load("disp")?);
    let s = l.shape.clone();
    if s.len() != 4 || s[1] != 1 || r.shape != s || d.shape != s {
        bail!(
            "{}: left/right/disp.npy must share a shape [N,1,H,W] (got {:?})",
            dir.display(),
            s
        );
    }
    let (n, h, w) = (s[0], s[2], s[3]);
    let f = |a: &specfuse_proto::files::Npy| -> Result<Vec<f32>> {
        a.as_f32()
            .map(<[f32]>::to_vec)
            .with_context(|| format!("{}: arrays must be float32", dir.display()))
    };
    let (l, r, d) = (f(&l)?, f(&r)?, f(&d)?);
    let mut pairs = Vec::new();
    for k in n.saturating_sub(max)..n {
        let sl = k * w * h..(k + 1) * w * h;
        let plane = |v: &[f32]| Plane {
            width: w,
            height: h,
            data: v[sl.clone()].to_vec(),
        };
        let gt = d[sl.clone()].to_vec();
        let (lo, hi) = gt
            .iter()
            .filter(|v| v.is_finite())
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
        if !lo.is_finite() {
            continue;
        }
        pairs.push(Pair {
            name: format!(
                "{}#{k}",
                dir.file_name()
                    .map(|s| s.to_string_lossy().to_string())
                    .unwrap_or_default()
            ),
            left: plane(&l),
            right: plane(&r),
            gt,
            max_disp: (hi.max(1.0) as f64 * 1.1).ceil().max(lo.abs() as f64),
        });
    }
    Ok(pairs)
}

#[derive(Default)]
struct Score {
    err_sum: f64,
    err_n: usize,
    known: usize,
    bad: [usize; 3],
    ms: Vec<f64>,
}

impl Score {
    fn add(&mut self, est: &[f32], gt: &[f32]) {
        for (&e, &g) in est.iter().zip(gt) {
            if !g.is_finite() {
                continue;
            }
            self.known += 1;
            if e.is_finite() {
                let err = (e - g).abs() as f64;
                self.err_sum += err;
                self.err_n += 1;
                for (k, t) in [1.0, 2.0, 3.0].iter().enumerate() {
                    if err > *t {
                        self.bad[k] += 1;
                    }
                }
            } else {
                for b in &mut self.bad {
                    *b += 1;
                }
            }
        }
    }

    /// `EPE | bad-1 | bad-2 | bad-3` (table cells).
    fn errors(&self) -> String {
        let pct = |n: usize| 100.0 * n as f64 / self.known.max(1) as f64;
        format!(
            "{:.2} | {:.1} | {:.1} | {:.1}",
            self.err_sum / self.err_n.max(1) as f64,
            pct(self.bad[0]),
            pct(self.bad[1]),
            pct(self.bad[2])
        )
    }

    fn row(&self) -> String {
        format!(
            "{} | {:.1} | {}",
            self.errors(),
            100.0 * self.err_n as f64 / self.known.max(1) as f64,
            if self.ms.is_empty() {
                "-".to_string()
            } else {
                format!("{:.0}", crate::median(self.ms.clone()))
            }
        )
    }
}

fn save_grey(path: &Path, p: &Plane) -> Result<()> {
    let (lo, hi) = p
        .data
        .iter()
        .filter(|v| v.is_finite())
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
    let k = if hi > lo { 255.0 / (hi - lo) } else { 0.0 };
    let bytes: Vec<u8> = p
        .data
        .iter()
        .map(|&v| {
            if v.is_finite() {
                ((v - lo) * k).round().clamp(0.0, 255.0) as u8
            } else {
                0
            }
        })
        .collect();
    let file = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), p.width as u32, p.height as u32);
    enc.set_color(png::ColorType::Grayscale);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header()?.write_image_data(&bytes)?;
    Ok(())
}

fn file_stem(name: &str) -> String {
    name.split_whitespace().next().unwrap_or(name).replace(['#', '/'], "_")
}

pub fn run(a: &EvalDisparityArgs) -> Result<()> {
    let methods: Vec<DisparityChoice> = a
        .methods
        .split(',')
        .filter(|m| !m.trim().is_empty())
        .map(|m| <DisparityChoice as clap::ValueEnum>::from_str(m.trim(), true).map_err(anyhow::Error::msg))
        .collect::<Result<_>>()?;
    let mut sets: Vec<(String, Vec<Pair>)> = Vec::new();
    if let Some(d) = &a.middlebury {
        let label = if a.tone_curves {
            "middlebury + tone curves"
        } else {
            "middlebury"
        };
        sets.push((label.into(), middlebury_pairs(d, a.tone_curves, a.seed)?));
    }
    if let Some(d) = &a.dataset {
        sets.push((format!("{}", d.display()), dataset_pairs(d, a.dataset_pairs)?));
    }
    if sets.is_empty() {
        bail!("give --middlebury DIR and/or --dataset DIR");
    }
    if let Some(m) = a.max_disp {
        for p in sets.iter_mut().flat_map(|(_, pairs)| pairs.iter_mut()) {
            p.max_disp = m.for_width(p.left.width);
        }
    }
    let refs: Vec<(String, PathBuf)> = a
        .score
        .iter()
        .map(|s| {
            s.split_once('=')
                .map(|(n, d)| (n.to_string(), PathBuf::from(d)))
                .with_context(|| format!("--score {s:?}: expected NAME=DIR"))
        })
        .collect::<Result<_>>()?;
    let scales: Option<Vec<usize>> = a
        .scales
        .as_deref()
        .map(|list| {
            list.split(',')
                .map(|n| match n.trim().parse::<usize>() {
                    Ok(n) if n.is_power_of_two() => Ok(n),
                    _ => bail!("--scales {list:?}: {n:?} is not a power of two (1, 2, 4, ...)"),
                })
                .collect::<Result<_>>()
        })
        .transpose()?;
    if let Some(path) = &a.table_out {
        let folder = path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        if !folder.is_dir() {
            bail!(
                "--table-out {}: the folder {} does not exist",
                path.display(),
                folder.display()
            );
        }
    }
    let mut out = Report::default();
    let mut nets = Vec::new();
    for m in &methods {
        if *m != DisparityChoice::Classic {
            let rt = a.nn.start()?;
            nets.push((*m, m.load_net(&rt)?.expect("a network method")));
        }
    }
    out.line("specfuse-edge eval disparity: EPE over pixels with a value; bad-N over all known pixels (missing = bad); median ms per pair (session set-up excluded)".to_string());
    match a.max_disp {
        None => out.line("search bound: each pair's largest true disparity x 1.1, rounded up".to_string()),
        Some(MaxDisp::QuarterWidth) => {
            out.line("search bound: a quarter of each pair's width (--max-disp quarter-width)".to_string())
        }
        Some(MaxDisp::Pixels(v)) => out.line(format!("search bound: {v} px for every pair (at most its width - 1)")),
    }
    out.line("| data | method | EPE px | bad-1 % | bad-2 % | bad-3 % | density % | ms/pair |".to_string());
    out.line("|---|---|---:|---:|---:|---:|---:|---:|".to_string());
    let mut common = Vec::new();
    for (label, pairs) in &sets {
        if let Some(s) = &a.save {
            std::fs::create_dir_all(s).with_context(|| format!("creating {}", s.display()))?;
            for p in pairs {
                let stem = file_stem(&p.name);
                save_grey(&s.join(format!("{stem}_left.png")), &p.left)?;
                save_grey(&s.join(format!("{stem}_right.png")), &p.right)?;
                std::fs::write(s.join(format!("{stem}.maxdisp")), format!("{}\n", p.max_disp))?;
            }
        }
        // Every row's estimates, kept for the comparison on common pixels.
        let mut rows: Vec<(String, Vec<Vec<f32>>)> = Vec::new();
        let checks: Vec<Option<f32>> = std::iter::once(None).chain(a.lr_check.map(Some)).collect();
        // (method, its reduction: None for the default).
        let runs: Vec<(DisparityChoice, Option<usize>)> = methods
            .iter()
            .flat_map(|&m| match &scales {
                Some(list) => list.iter().map(|&n| (m, Some(n))).collect(),
                None => vec![(m, None)],
            })
            .collect();
        for &(m, scale) in &runs {
            let method = match scale {
                Some(n) => format!("{} 1/{n}", m.name()),
                None => m.name().to_string(),
            };
            for check in &checks {
                let name = match check {
                    None => method.clone(),
                    Some(px) => format!("{method} + left-right check {px} px"),
                };
                let mut score = Score::default();
                let mut ests = Vec::new();
                for p in pairs {
                    let t = Instant::now();
                    let est = match (m, check) {
                        (DisparityChoice::Classic, None) => {
                            classic_middlebury(&p.left, &p.right, p.max_disp, scale.unwrap_or(1))
                        }
                        (DisparityChoice::Classic, Some(px)) => {
                            classic_middlebury_checked(&p.left, &p.right, p.max_disp, *px, scale.unwrap_or(1))
                        }
                        (_, check) => {
                            let net = &mut nets.iter_mut().find(|(k, _)| *k == m).expect("loaded").1;
                            // As the disparity command does (by default 1 up to 544x1024).
                            let scale = scale
                                .unwrap_or_else(|| specfuse_nn::stereo::net_scale_for(p.left.width, p.left.height));
                            match check {
                                None => net.disparity_middlebury(&p.left, &p.right, p.max_disp, scale),
                                Some(px) => net.disparity_middlebury_checked(&p.left, &p.right, p.max_disp, *px, scale),
                            }
                            .with_context(|| format!("{}: {} at 1/{scale}", p.name, m.name()))?
                        }
                    };
                    score.ms.push(t.elapsed().as_secs_f64() * 1e3);
                    score.add(&est.data, &p.gt);
                    if sets.len() == 1 && pairs.len() <= 8 {
                        let mut one = Score::default();
                        one.add(&est.data, &p.gt);
                        eprintln!("  {} {name}: {}", p.name, one.row());
                    }
                    ests.push(est.data);
                }
                out.line(format!("| {label} | {name} | {} |", score.row()));
                rows.push((name, ests));
            }
        }
        for (name, dir) in &refs {
            let mut score = Score::default();
            let mut ests = Vec::new();
            for p in pairs {
                let path = dir.join(format!("{}.pfm", file_stem(&p.name)));
                let pfm = read_pfm(&path).with_context(|| format!("reading {}", path.display()))?;
                if (pfm.width, pfm.height) != (p.left.width, p.left.height) {
                    bail!(
                        "{}: {}x{}, the pair is {}x{}",
                        path.display(),
                        pfm.width,
                        pfm.height,
                        p.left.width,
                        p.left.height
                    );
                }
                score.add(&pfm.data, &p.gt);
                ests.push(pfm.data);
            }
            out.line(format!("| {label} | {name} | {} |", score.row()));
            rows.push((name.clone(), ests));
        }
        common.push((label.clone(), pairs, rows));
    }
    if common.iter().any(|(_, _, rows)| rows.len() > 1) {
        out.line(String::new());
        out.line(
            "On the same pixels: EPE and bad-N over the known pixels where every row above has a value".to_string(),
        );
        out.line("| data | method | EPE px | bad-1 % | bad-2 % | bad-3 % | share of known % |".to_string());
        out.line("|---|---|---:|---:|---:|---:|---:|".to_string());
        for (label, pairs, rows) in &common {
            let masks: Vec<Vec<bool>> = (0..pairs.len())
                .map(|k| {
                    (0..pairs[k].gt.len())
                        .map(|i| rows.iter().all(|(_, e)| e[k][i].is_finite()))
                        .collect()
                })
                .collect();
            let known: usize = pairs
                .iter()
                .map(|p| p.gt.iter().filter(|g| g.is_finite()).count())
                .sum();
            for (name, ests) in rows {
                let mut score = Score::default();
                for (k, p) in pairs.iter().enumerate() {
                    let gt: Vec<f32> =
                        p.gt.iter()
                            .zip(&masks[k])
                            .map(|(&g, &m)| if m { g } else { f32::NAN })
                            .collect();
                    score.add(&ests[k], &gt);
                }
                out.line(format!(
                    "| {label} | {name} | {} | {:.1} |",
                    score.errors(),
                    100.0 * score.known as f64 / known.max(1) as f64
                ));
            }
        }
    }
    if let Some(path) = &a.table_out {
        out.write(path)?;
        eprintln!("specfuse-edge eval disparity: tables written to {}", path.display());
    }
    Ok(())
}

/// What `eval disparity` prints, kept for `--table-out`.
#[derive(Default)]
struct Report {
    text: String,
}

impl Report {
    /// Prints `s` and keeps it.
    fn line(&mut self, s: String) {
        println!("{s}");
        self.text.push_str(&s);
        self.text.push('\n');
    }

    /// Writes the kept lines under the command line (paths relative to the working
    /// folder), atomically (a failed write leaves no partial table).
    fn write(&self, path: &Path) -> Result<()> {
        let cwd = std::env::current_dir()
            .map(|d| format!("{}/", d.display()))
            .unwrap_or_default();
        let relative = |s: &str| {
            if cwd.len() > 1 {
                s.replace(&cwd, "")
            } else {
                s.to_string()
            }
        };
        let args: Vec<String> = std::env::args().skip(1).map(|a| relative(&a)).collect();
        // Markdown: a blank line before each table, after the line that names it.
        let mut body = String::new();
        let mut last = "";
        for line in self.text.lines() {
            if line.starts_with("| data |") && !last.is_empty() {
                body.push('\n');
            }
            body.push_str(line);
            body.push('\n');
            last = line;
        }
        let text = format!(
            "Written by `specfuse-edge {}` (specfuse-edge {}).\n\n{}",
            args.join(" "),
            env!("CARGO_PKG_VERSION"),
            relative(&body)
        );
        specfuse_proto::files::write_atomic(path, text.as_bytes())
            .with_context(|| format!("writing {}", path.display()))
    }
}

#[cfg(test)]
mod tests {
    use super::MaxDisp;

    #[test]
    fn a_search_bound_is_pixels_or_a_quarter_of_the_width() {
        assert_eq!("64".parse::<MaxDisp>(), Ok(MaxDisp::Pixels(64.0)));
        assert_eq!("quarter-width".parse::<MaxDisp>(), Ok(MaxDisp::QuarterWidth));
        for bad in ["0", "-3", "inf", "NaN", "wide", ""] {
            let e = bad.parse::<MaxDisp>().expect_err(bad);
            assert!(e.contains("quarter-width"), "{bad}: {e}");
        }
        assert_eq!(MaxDisp::QuarterWidth.for_width(450), 112.0);
        assert_eq!(MaxDisp::Pixels(200.0).for_width(450), 200.0);
        assert_eq!(MaxDisp::Pixels(1000.0).for_width(450), 449.0);
    }
}
