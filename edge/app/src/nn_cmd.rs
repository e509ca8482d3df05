//! The network methods in the edge's commands: `--method cnn` for demosaicing,
//! `--disparity classic|stereonet|raft` for the pipeline, and `specfuse-edge disparity` on
//! an already rectified pair (Middlebury convention, PFM out).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use specfuse_core::demosaic::{DemosaicMethod, Demosaicer};
use specfuse_core::disparity::{ClassicDisparity, DisparityMethod, DisparityParams};
use specfuse_core::image::{Cube, Plane};
use specfuse_core::sensor::SensorCalibration;
use specfuse_nn::demosaic::CnnDemosaicer;
use specfuse_nn::stereo::{DisparityNet, NetDisparity, NetKind};
use specfuse_nn::{NnConfig, Provider, Runtime};

/// How the networks run (ONNX Runtime location, execution provider, threads, models).
#[derive(clap::Args, Clone, Debug, Default)]
pub struct NnArgs {
    /// libonnxruntime.so to load (default: ORT_DYLIB_PATH, then the setup cache
    /// .cache/venv from `cargo xtask setup`).
    #[arg(long)]
    pub ort_dylib: Option<PathBuf>,
    /// Execution provider for the networks: cpu, cuda or tensorrt.
    #[arg(long, default_value = "cpu")]
    pub provider: Provider,
    /// GPU of the cuda or tensorrt provider (its CUDA device index).
    #[arg(long, default_value_t = 0)]
    pub device_id: i32,
    /// Intra-op threads per network run (0: all cores).
    #[arg(long, default_value_t = 0)]
    pub nn_threads: usize,
    /// Folder with <model>/model.onnx (default: SPECFUSE_MODELS, then models/ of the repository).
    #[arg(long)]
    pub models_dir: Option<PathBuf>,
}

impl NnArgs {
    pub fn config(&self) -> NnConfig {
        NnConfig {
            ort_dylib: self.ort_dylib.clone(),
            provider: self.provider,
            device_id: self.device_id,
            intra_threads: self.nn_threads,
            models_dir: self.models_dir.clone(),
        }
    }

    /// Starts ONNX Runtime and logs what was loaded (stderr, once per command).
    pub fn start(&self) -> Result<Runtime> {
        if self.device_id != 0 && self.provider == Provider::Cpu {
            bail!(
                "--device-id {} selects a GPU: it applies to --provider cuda or tensorrt",
                self.device_id
            );
        }
        if self.device_id < 0 {
            bail!("--device-id {} must be a CUDA device index (0, 1, ...)", self.device_id);
        }
        let rt = Runtime::start(&self.config())?;
        eprintln!("specfuse-edge: {}", rt.describe());
        Ok(rt)
    }
}

/// A demosaicing method of the edge: a classic one of specfuse-core or the CNN.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DemosaicChoice {
    Classic(DemosaicMethod),
    Cnn,
}

impl std::str::FromStr for DemosaicChoice {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if s.trim().eq_ignore_ascii_case("cnn") {
            return Ok(DemosaicChoice::Cnn);
        }
        s.parse::<DemosaicMethod>()
            .map(DemosaicChoice::Classic)
            .map_err(|_| format!("unknown demosaicing method {s:?} (known: bilinear, wb, ppid, ppi-ratio, cnn)"))
    }
}

impl std::fmt::Display for DemosaicChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DemosaicChoice::Classic(m) => m.fmt(f),
            DemosaicChoice::Cnn => f.write_str("cnn"),
        }
    }
}

/// Runs any [`DemosaicChoice`] for one sensor; the CNN session is built on first use.
pub struct DemosaicRunner {
    classic: Demosaicer,
    cnn: Option<CnnDemosaicer>,
    nn: NnArgs,
}

impl DemosaicRunner {
    pub fn new(nn: &NnArgs) -> Self {
        DemosaicRunner {
            classic: Demosaicer::default(),
            cnn: None,
            nn: nn.clone(),
        }
    }

    /// Loads the CNN for `cal` now (so that timing excludes session set-up).
    pub fn prepare(&mut self, choice: DemosaicChoice, cal: &SensorCalibration) -> Result<()> {
        if choice == DemosaicChoice::Cnn && self.cnn.is_none() {
            let rt = self.nn.start()?;
            let cnn = CnnDemosaicer::for_sensor(&rt, cal)?;
            eprintln!("specfuse-edge: demosaicing CNN {}", cnn.model().path().display());
            self.cnn = Some(cnn);
        }
        Ok(())
    }

    pub fn run(
        &mut self,
        choice: DemosaicChoice,
        src: &[f32],
        w: usize,
        h: usize,
        cal: &SensorCalibration,
        dst: &mut Cube,
    ) -> Result<()> {
        match choice {
            DemosaicChoice::Classic(m) => {
                self.classic
                    .run(m, src, w, h, cal.pattern_width, cal.pattern_height, dst);
                Ok(())
            }
            DemosaicChoice::Cnn => {
                self.prepare(choice, cal)?;
                let cnn = self.cnn.as_mut().expect("prepared");
                cnn.run(src, w, h, dst)?;
                Ok(())
            }
        }
    }
}

/// A disparity method of the pipeline and of `specfuse-edge disparity`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum DisparityChoice {
    /// Coarse-to-fine |ZNCC| search (specfuse-core).
    Classic,
    /// The compact rectified stereo network (models/stereonet), its map refined by the
    /// classic search's finest level: sub-pixel matches where the views have texture, the
    /// network's value elsewhere (`stereonet-refined` is the same method).
    #[value(alias = "stereonet-refined")]
    Stereonet,
    /// The compact rectified stereo network's map as it comes, without the refinement.
    StereonetRaw,
    /// RAFT-small on grey images, 2 iterations (models/raft_gray).
    Raft,
}

impl DisparityChoice {
    /// The command-line name.
    pub fn name(self) -> &'static str {
        match self {
            DisparityChoice::Classic => "classic",
            DisparityChoice::Stereonet => "stereonet",
            DisparityChoice::StereonetRaw => "stereonet-raw",
            DisparityChoice::Raft => "raft",
        }
    }

    fn net(self) -> Option<NetKind> {
        match self {
            DisparityChoice::Classic => None,
            DisparityChoice::Stereonet | DisparityChoice::StereonetRaw => Some(NetKind::StereoNet),
            DisparityChoice::Raft => Some(NetKind::Raft),
        }
    }

    /// The network of this method, loaded from the runtime's models folder, refined if
    /// the method is (None for the classic search).
    pub fn load_net(self, rt: &Runtime) -> Result<Option<DisparityNet>> {
        let Some(kind) = self.net() else {
            return Ok(None);
        };
        let net = DisparityNet::new(rt, kind)?.with_refinement(self == DisparityChoice::Stereonet);
        if kind == NetKind::Raft && rt.uses_repository_models() {
            eprintln!(
                "specfuse-edge: note: the repository's raft_gray weights are undertrained (an hour on a 2-core CPU, not \
                 RAFT's GPU schedule; models/raft_gray/card.md): on the simulated cross-spectral pairs stereonet gives \
                 better maps (README, Networks). A model with the same contract in another --models-dir (or \
                 SPECFUSE_MODELS) replaces them."
            );
        }
        Ok(Some(net))
    }
}

/// Method options of `process`, `run` and `bench`.
#[derive(clap::Args, Clone, Debug)]
pub struct PipelineArgs {
    /// Demosaicing of both views: bilinear, wb, ppid, ppi-ratio or cnn.
    #[arg(long, default_value = "ppid")]
    pub demosaic: DemosaicChoice,
    /// Disparity method: classic, stereonet (the network, refined), stereonet-raw or raft.
    #[arg(long, value_enum, default_value = "classic")]
    pub disparity: DisparityChoice,
    /// The networks run at 1/N of the rectified size (a power of two; 2: 1024x544).
    /// `stereonet` refines at 1/2 where N is larger (4: the network at 512x272,
    /// its field refined at 1024x544, about half the time).
    #[arg(long, default_value_t = 2)]
    pub disparity_scale: usize,
    /// Start every frame's network afresh instead of from the previous frame's field.
    #[arg(long)]
    pub no_warm_start: bool,
    #[command(flatten)]
    pub nn: NnArgs,
}

impl PipelineArgs {
    /// The pipeline settings of these options (the classic demosaicing method).
    pub fn config(&self) -> specfuse_core::pipeline::PipelineConfig {
        let mut c = specfuse_core::pipeline::PipelineConfig::default();
        if let DemosaicChoice::Classic(m) = self.demosaic {
            c.demosaic = m;
        }
        if self.disparity.net().is_some() {
            // A field at 1/N size resolves about one of its own pixels: N full-size pixels
            // is the left-right agreement to ask of it.
            let n = specfuse_nn::stereo::field_scale(
                self.disparity_scale,
                self.disparity == DisparityChoice::Stereonet,
                c.disparity.finest_level,
            );
            c.lr_tolerance_px = c.lr_tolerance_px.max(n as f32);
        }
        c
    }

    /// Installs the networks these options ask for (CNN demosaicing, a disparity
    /// network) into a pipeline built with [`Self::config`].
    pub fn apply(
        &self,
        p: specfuse_core::pipeline::Pipeline,
        vis: &SensorCalibration,
        nir: &SensorCalibration,
    ) -> Result<specfuse_core::pipeline::Pipeline> {
        let (forward, reverse) = self.disparity_methods()?;
        let mut p = p.with_disparity(forward, reverse);
        if self.demosaic == DemosaicChoice::Cnn {
            let rt = self.nn.start()?;
            // The two views run side by side: split the cores between their sessions.
            let rt = if self.nn.nn_threads == 0 {
                rt.with_intra_threads((rt.intra_threads() / 2).max(1))
            } else {
                rt
            };
            let mut v = CnnDemosaicer::for_sensor(&rt, vis)?;
            let mut n = CnnDemosaicer::for_sensor(&rt, nir)?;
            // Video: ONNX Runtime plans and allocates for the frame size on the first calls,
            // which take 1.5-2x the steady-state time; do that now, both views side by side
            // as the pipeline runs them, rather than on the first frames.
            let t = std::time::Instant::now();
            let (a, b) = std::thread::scope(|s| {
                let a = s.spawn(|| v.warm_up(vis.filter_area.width, vis.filter_area.height));
                let b = n.warm_up(nir.filter_area.width, nir.filter_area.height);
                (a.join(), b)
            });
            a.map_err(|_| anyhow::anyhow!("the VIS demosaicing CNN's warm-up thread panicked"))??;
            b?;
            eprintln!(
                "specfuse-edge: demosaicing CNNs warmed up for {}x{} and {}x{} in {:.1} s",
                vis.filter_area.width,
                vis.filter_area.height,
                nir.filter_area.width,
                nir.filter_area.height,
                t.elapsed().as_secs_f64()
            );
            eprintln!(
                "specfuse-edge: demosaicing CNNs {} and {}",
                v.model().path().display(),
                n.model().path().display()
            );
            p = p.with_demosaic(Box::new(v), Box::new(n));
        }
        Ok(p)
    }

    /// The forward and reverse methods for [`specfuse_core::pipeline::Pipeline::with_disparity`].
    pub fn disparity_methods(&self) -> Result<(Box<dyn DisparityMethod>, Box<dyn DisparityMethod>)> {
        if self.disparity.net().is_none() {
            return Ok((Box::new(ClassicDisparity), Box::new(ClassicDisparity)));
        }
        let rt = self.nn.start()?;
        // The two directions run side by side (the pipeline's join): split the cores.
        let rt = if self.nn.nn_threads == 0 {
            rt.with_intra_threads((rt.intra_threads() / 2).max(1))
        } else {
            rt
        };
        let make = || -> Result<Box<dyn DisparityMethod>> {
            let net = self.disparity.load_net(&rt)?.expect("a network method");
            Ok(Box::new(
                NetDisparity::new(net, self.disparity_scale)?.with_warm_start(!self.no_warm_start),
            ))
        };
        let (f, r) = (make()?, make()?);
        eprintln!(
            "specfuse-edge: disparity {} at 1/{} size{}",
            self.disparity.name(),
            self.disparity_scale,
            if self.no_warm_start { "" } else { ", warm-started" }
        );
        Ok((f, r))
    }
}

/// The left-right tolerance `specfuse-edge disparity` applies to a network's map unless
/// `--dense` or `--lr-check` says otherwise. A network's map has a value at every pixel,
/// including those with no match in the other view (occlusions, the strip whose match lies
/// outside the right image), where it can only guess. On the README's held-out simulated
/// pairs the refined network's EPE is 2.51 px over all of them; with a 1 px check it is
/// 0.35 px over 79.9 % (the classic search: 0.41 px over 72.0 %).
pub const NET_LR_CHECK_PX: f32 = 1.0;

/// `specfuse-edge disparity` arguments.
#[derive(clap::Args, Debug)]
pub struct DisparityCmd {
    /// classic, stereonet (the network, refined), stereonet-raw or raft.
    #[arg(long, value_enum, default_value = "classic")]
    pub method: DisparityChoice,
    /// Left (reference) image of a rectified pair: PNG, PGM or JPEG, grey or RGB.
    #[arg(long)]
    pub left: PathBuf,
    #[arg(long)]
    pub right: PathBuf,
    /// Largest disparity to search, pixels (default: a quarter of the width; at most the
    /// width - 1, with a note).
    #[arg(long)]
    pub max_disp: Option<f64>,
    /// Disparity map to write: PFM as Middlebury writes it (left view, positive,
    /// `x_right = x_left - d`, +inf where invalid).
    #[arg(long)]
    pub out: PathBuf,
    /// Left-right consistency check: also estimate the right view's disparity and mark
    /// left pixels whose match disagrees by more than PX pixels invalid (occlusions,
    /// mismatches, pixels whose match lies outside the right image). Default for the
    /// networks: 1 px (their maps have a value everywhere and no validity of their own);
    /// none for `classic`, whose search marks what it cannot match itself.
    #[arg(long, value_name = "PX", conflicts_with = "dense")]
    pub lr_check: Option<f32>,
    /// Networks: write their value at every pixel, without the default left-right check.
    #[arg(long)]
    pub dense: bool,
    /// The networks (and the refinement) run at 1/N of the pair's size (a power of two)
    /// and their map is upsampled to it. Default: the smallest N that leaves at most
    /// 544x1024 pixels (1 up to that size).
    #[arg(long, value_name = "N")]
    pub net_scale: Option<usize>,
    #[command(flatten)]
    pub nn: NnArgs,
}

/// Grey image as the pipeline makes it: each channel divided by its mean, then averaged.
pub fn read_pipeline_grey(path: &Path) -> Result<Plane> {
    let c = crate::calibrate_cmd::read_channels(path)?;
    let mut g = Plane::new(c.width, c.height);
    specfuse_core::pipeline::grey_from_cube(&c, &mut g);
    Ok(g)
}

impl DisparityCmd {
    pub fn run(&self) -> Result<()> {
        let left = read_pipeline_grey(&self.left)?;
        let right = read_pipeline_grey(&self.right)?;
        if (left.width, left.height) != (right.width, right.height) {
            bail!(
                "{} is {}x{} but {} is {}x{}: a rectified pair has one size",
                self.left.display(),
                left.width,
                left.height,
                self.right.display(),
                right.width,
                right.height
            );
        }
        // Before the work: a missing output folder would only show at the write.
        let folder = match self.out.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => Path::new("."),
        };
        if !folder.is_dir() {
            bail!(
                "--out {}: the folder {} does not exist (create it first)",
                self.out.display(),
                folder.display()
            );
        }
        let mut max_disp = self.max_disp.unwrap_or(default_max_disp(left.width));
        if !(max_disp > 0.0 && max_disp.is_finite()) {
            bail!("--max-disp {max_disp} must be positive");
        }
        // The search functions clamp the bound too; here the user hears of it.
        let widest = specfuse_core::disparity::widest_disparity(left.width);
        if max_disp > widest {
            eprintln!(
                "specfuse-edge: note: --max-disp {max_disp} exceeds the width of {} (a match lies inside the right image): searching 0..{widest}",
                self.left.display()
            );
            max_disp = widest;
        }
        if let Some(px) = self.lr_check {
            if !(px >= 0.0 && px.is_finite()) {
                bail!("--lr-check {px} must be a non-negative number of pixels");
            }
        }
        let is_net = self.method.net().is_some();
        if self.dense && !is_net {
            bail!(
                "--dense applies to the network methods: the classic search leaves the pixels it cannot match invalid (use --method stereonet for a value everywhere)"
            );
        }
        let lr_check = self.lr_check.or((is_net && !self.dense).then_some(NET_LR_CHECK_PX));
        let t = Instant::now();
        let d = match self.method.net() {
            None => match lr_check {
                None => classic_middlebury(&left, &right, max_disp, 1),
                Some(px) => classic_middlebury_checked(&left, &right, max_disp, px, 1),
            },
            Some(_) => {
                let scale = self
                    .net_scale
                    .unwrap_or_else(|| specfuse_nn::stereo::net_scale_for(left.width, left.height));
                let rt = self.nn.start()?;
                let mut net = self.method.load_net(&rt)?.expect("a network method");
                let t = Instant::now();
                let d = match lr_check {
                    None => net.disparity_middlebury(&left, &right, max_disp, scale),
                    Some(px) => net.disparity_middlebury_checked(&left, &right, max_disp, px, scale),
                }
                .with_context(|| format!("--net-scale {scale} on {}x{}", left.width, left.height))?;
                eprintln!(
                    "specfuse-edge: {} at {}x{} (1/{scale}), inference {:.0} ms (session set-up excluded)",
                    net.method_name(),
                    left.width / scale,
                    left.height / scale,
                    t.elapsed().as_secs_f64() * 1e3
                );
                d
            }
        };
        let ms = t.elapsed().as_secs_f64() * 1e3;
        let data: Vec<f32> = d
            .data
            .iter()
            .map(|&v| if v.is_finite() { v } else { f32::INFINITY })
            .collect();
        specfuse_proto::files::write_pfm(&self.out, d.width, d.height, 1, &data)
            .with_context(|| format!("writing {}", self.out.display()))?;
        let valid = data.iter().filter(|v| v.is_finite()).count();
        if valid == 0 && !is_net {
            // The coarsest level scores a pixel only if its whole range lies in the image.
            let side = 2 * DisparityParams::default().window_radius + 1;
            eprintln!(
                "specfuse-edge: warning: the classic search matched no pixel. It matches {side}x{side} windows of high-passed images, and at its coarsest level only pixels whose whole range 0..{max_disp} lies inside the right image: a pair this small ({}x{}), a --max-disp close to the width or a pair without texture leaves none. Try a smaller --max-disp or a network method",
                left.width, left.height
            );
        }
        let check = match lr_check {
            Some(px) => format!(", left-right check {px} px"),
            None => String::new(),
        };
        println!(
            "specfuse-edge: {} ({}x{}, {}{check}, {:.1} % valid, {ms:.0} ms)",
            self.out.display(),
            d.width,
            d.height,
            self.method.name(),
            100.0 * valid as f64 / data.len().max(1) as f64
        );
        Ok(())
    }
}

/// The search bound of `specfuse-edge disparity` without `--max-disp`: a quarter of the
/// width.
pub fn default_max_disp(width: usize) -> f64 {
    (width / 4) as f64
}

/// The classic search on a Middlebury-convention pair: the pipeline's convention is
/// `x_other = x_ref + d`, so the interval is `-max_disp..0` (`max_disp` at most
/// [`widest_disparity`](specfuse_core::disparity::widest_disparity)) and `D = -d`. The pyramid
/// depth follows the image size (the coarsest level at least ~48 pixels wide), the search
/// runs down to `1/scale` (a power of two: finest level log2(scale), 1 in the disparity
/// command) and the result is sampled at full resolution.
pub fn classic_middlebury(left: &Plane, right: &Plane, max_disp: f64, scale: usize) -> Plane {
    let max_disp = max_disp.min(specfuse_core::disparity::widest_disparity(left.width));
    let mut levels = 0;
    while levels < 5 && (left.width >> (levels + 1)) >= 48 && (left.height >> (levels + 1)) >= 32 {
        levels += 1;
    }
    let p = DisparityParams {
        min_disparity: -max_disp,
        max_disparity: 0.0,
        coarsest_level: levels,
        finest_level: (scale.trailing_zeros() as usize).min(levels),
        // One direction at a time here: all the cores.
        threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
        ..DisparityParams::default()
    };
    let field = specfuse_core::disparity::disparity_coarse_to_fine(left, right, &p);
    let mut out = Plane::new(left.width, left.height);
    for y in 0..left.height {
        for x in 0..left.width {
            let d = field.at(x as f64, y as f64);
            let ok = d.is_finite() && field.support_at(x as f64, y as f64) > 0.0;
            out.data[y * left.width + x] = if ok { -d } else { f32::NAN };
        }
    }
    out
}

/// [`classic_middlebury`] with a left-right consistency check: the right view's
/// disparity is the same search on the mirrored pair with the right view as reference.
pub fn classic_middlebury_checked(left: &Plane, right: &Plane, max_disp: f64, max_diff: f32, scale: usize) -> Plane {
    let dl = classic_middlebury(left, right, max_disp, scale);
    let dr = mirrored(&classic_middlebury(&mirrored(right), &mirrored(left), max_disp, scale));
    specfuse_core::disparity::left_right_consistent(&dl, &dr, max_diff)
}

/// The plane mirrored left to right.
fn mirrored(p: &Plane) -> Plane {
    let mut m = p.clone();
    for (dst, src) in m.data.chunks_mut(p.width).zip(p.data.chunks(p.width)) {
        dst.iter_mut().zip(src.iter().rev()).for_each(|(d, s)| *d = *s);
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn demosaic_choices_parse() {
        assert_eq!("cnn".parse::<DemosaicChoice>(), Ok(DemosaicChoice::Cnn));
        assert_eq!(
            "ppid".parse::<DemosaicChoice>(),
            Ok(DemosaicChoice::Classic(DemosaicMethod::Ppid))
        );
        assert!("foo".parse::<DemosaicChoice>().unwrap_err().contains("cnn"));
    }
}
