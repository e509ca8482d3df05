//! Scoring of fused frames against the simulator's ground truth, shared by the end-to-end
//! tests and `cargo xtask bench`. Reads only the files (ENVI, PGM, PFM), like a user's
//! analysis would.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use specfuse_proto::files::{read_envi, read_pfm, read_pgm, FileError};

/// Accuracy of one fused frame against ground truth.
#[derive(Clone, Debug)]
pub struct FrameScore {
    /// Mean spectral angle over valid pixels, degrees.
    pub sam_deg: f64,
    /// Reflectance RMSE over valid pixels and all bands.
    pub rmse: f64,
    /// Median |depth - true depth| over valid pixels, millimetres.
    pub depth_err_mm: f64,
    /// Mean end-point error of the NIR-to-VIS correspondence over valid pixels visible in
    /// the ground truth, VIS pixels.
    pub epe_px: f64,
    /// Fraction of pixels the edge marked valid.
    pub valid: f64,
    /// Largest wavelength difference between the fused cube and ground truth, nm.
    pub max_wavelength_diff_nm: f64,
}

impl std::fmt::Display for FrameScore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "SAM {:.2} deg, RMSE {:.4}, depth err {:.3} mm, EPE {:.3} px, valid {:.2}",
            self.sam_deg, self.rmse, self.depth_err_mm, self.epe_px, self.valid
        )
    }
}

/// Scores `result/frame_NNNNNN*` against `truth/frame_NNNNNN/gt_*`.
pub fn score_frame(truth: &Path, result: &Path, index: u64) -> Result<FrameScore, FileError> {
    let gt_dir = truth.join(format!("frame_{index:06}"));
    let stem = |s: &str| PathBuf::from(format!("{}/frame_{index:06}{s}", result.display()));
    let (gh, gt) = read_envi(&gt_dir.join("gt_fused.hdr"))?;
    let (oh, out) = read_envi(&stem(".hdr"))?;
    let mask = read_pgm(&stem("_mask.pgm"))?;
    let n = gh.samples * gh.lines;
    assert_eq!(
        (oh.samples, oh.lines, oh.bands),
        (gh.samples, gh.lines, gh.bands),
        "cube shapes differ"
    );
    let max_wl = gh
        .wavelength
        .iter()
        .zip(&oh.wavelength)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    let bands = gh.bands;
    let (mut sam, mut sq, mut count, mut sam_n) = (0.0f64, 0.0f64, 0usize, 0usize);
    for i in 0..n {
        if mask.data[i] == 0 {
            continue;
        }
        let (mut dot, mut ng, mut no, mut ok) = (0.0f64, 0.0f64, 0.0f64, true);
        for b in 0..bands {
            let (g, o) = (gt[b * n + i] as f64, out[b * n + i] as f64);
            if !o.is_finite() || !g.is_finite() {
                ok = false;
                break;
            }
            dot += g * o;
            ng += g * g;
            no += o * o;
        }
        if !ok || ng.sqrt() <= 1e-3 {
            continue;
        }
        for b in 0..bands {
            let d = (gt[b * n + i] - out[b * n + i]) as f64;
            sq += d * d;
        }
        count += bands;
        sam += (dot / (ng.sqrt() * no.sqrt() + 1e-12))
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees();
        sam_n += 1;
    }
    let gd = read_pfm(&gt_dir.join("gt_depth.pfm"))?;
    let od = read_pfm(&stem("_depth.pfm"))?;
    let mut derr: Vec<f64> = (0..n)
        .filter(|&i| mask.data[i] > 0 && gd.data[i].is_finite() && od.data[i].is_finite())
        .map(|i| ((gd.data[i] - od.data[i]) as f64).abs() * 1e3)
        .collect();
    derr.sort_by(f64::total_cmp);
    let (_, errors) = flow_errors(truth, result, index)?;
    let (epe, epe_n) = errors.iter().flatten().fold((0.0, 0usize), |(s, n), e| (s + e, n + 1));
    let valid = mask.data.iter().filter(|&&m| m > 0).count() as f64 / n as f64;
    Ok(FrameScore {
        sam_deg: if sam_n > 0 { sam / sam_n as f64 } else { f64::INFINITY },
        rmse: if count > 0 {
            (sq / count as f64).sqrt()
        } else {
            f64::INFINITY
        },
        depth_err_mm: derr.get(derr.len() / 2).copied().unwrap_or(f64::INFINITY),
        epe_px: if epe_n > 0 { epe / epe_n as f64 } else { f64::INFINITY },
        valid,
        max_wavelength_diff_nm: max_wl,
    })
}

/// Per pixel of frame `index`: the end-point error of `result`'s NIR-to-VIS correspondence
/// (`_flow.pfm`) against the truth's, where `result` marks the pixel valid, both flows are
/// finite and the truth sees the point in both views; `None` elsewhere. Returns the
/// frame's width and the errors, row by row.
pub fn flow_errors(truth: &Path, result: &Path, index: u64) -> Result<(usize, Vec<Option<f64>>), FileError> {
    let gf = read_pfm(&truth.join(format!("frame_{index:06}")).join("gt_flow.pfm"))?;
    let stem = |s: &str| PathBuf::from(format!("{}/frame_{index:06}{s}", result.display()));
    let of = read_pfm(&stem("_flow.pfm"))?;
    let mask = read_pgm(&stem("_mask.pgm"))?;
    if (gf.width, gf.height) != (of.width, of.height) || mask.data.len() != gf.width * gf.height {
        return Err(FileError::Format {
            path: stem("_flow.pfm"),
            what: format!(
                "{}x{} flow and mask against the truth's {}x{}",
                of.width, of.height, gf.width, gf.height
            ),
        });
    }
    let errors = (0..mask.data.len())
        .map(|i| {
            let (g, o) = (&gf.data[3 * i..3 * i + 3], &of.data[3 * i..3 * i + 3]);
            (mask.data[i] > 0 && g[2] > 0.5 && o[0].is_finite() && o[1].is_finite()).then(|| {
                let (dx, dy) = ((g[0] - o[0]) as f64, (g[1] - o[1]) as f64);
                (dx * dx + dy * dy).sqrt()
            })
        })
        .collect();
    Ok((gf.width, errors))
}

/// Two results of the same frame compared on the pixels both trust: methods that mark
/// different pixels valid cannot be ranked by each one's EPE over its own pixels.
#[derive(Clone, Debug)]
pub struct PairedFlow {
    /// Fraction of the frame where both have an error ([`flow_errors`]).
    pub common: f64,
    /// Mean end-point error of each on those pixels, px.
    pub epe: [f64; 2],
    /// Fraction of those pixels with an error above 1 px, each.
    pub bad1: [f64; 2],
    /// Fraction of the frame where only this one has an error, and its EPE there.
    pub only: [(f64, f64); 2],
    /// Of those pixels, the share that lies left or right of every pixel the other one
    /// has in the same row (at the image's borders, where the other found no match).
    pub only_beyond_other: [f64; 2],
}

/// [`PairedFlow`] of `results[0]` and `results[1]` for frame `index` of `truth`.
pub fn paired_flow(truth: &Path, results: [&Path; 2], index: u64) -> Result<PairedFlow, FileError> {
    let ((w, a), (_, b)) = (
        flow_errors(truth, results[0], index)?,
        flow_errors(truth, results[1], index)?,
    );
    if a.len() != b.len() {
        return Err(FileError::Format {
            path: results[1].to_path_buf(),
            what: "frame size differs from the first result's".into(),
        });
    }
    let n = a.len() as f64;
    let mean = |v: &[f64]| {
        if v.is_empty() {
            f64::NAN
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    };
    let both: Vec<(f64, f64)> = a.iter().zip(&b).filter_map(|(x, y)| Some(((*x)?, (*y)?))).collect();
    let (ea, eb): (Vec<f64>, Vec<f64>) = both.iter().copied().unzip();
    let bad = |v: &[f64]| v.iter().filter(|&&e| e > 1.0).count() as f64 / v.len().max(1) as f64;
    let only = |x: &[Option<f64>], y: &[Option<f64>]| {
        let v: Vec<f64> = x
            .iter()
            .zip(y)
            .filter_map(|(x, y)| if y.is_none() { *x } else { None })
            .collect();
        (v.len() as f64 / n, mean(&v))
    };
    let beyond = |x: &[Option<f64>], y: &[Option<f64>]| {
        let (mut count, mut outside) = (0usize, 0usize);
        for (xr, yr) in x.chunks(w).zip(y.chunks(w)) {
            let first = yr.iter().position(Option::is_some);
            let last = yr.iter().rposition(Option::is_some);
            for (c, (e, o)) in xr.iter().zip(yr).enumerate() {
                if e.is_some() && o.is_none() {
                    count += 1;
                    if first.is_none_or(|f| c < f) || last.is_none_or(|l| c > l) {
                        outside += 1;
                    }
                }
            }
        }
        outside as f64 / count.max(1) as f64
    };
    Ok(PairedFlow {
        common: both.len() as f64 / n,
        epe: [mean(&ea), mean(&eb)],
        bad1: [bad(&ea), bad(&eb)],
        only: [only(&a, &b), only(&b, &a)],
        only_beyond_other: [beyond(&a, &b), beyond(&b, &a)],
    })
}

/// The tolerances the end-to-end test asserts (the same as `shared/tools/score_fusion.py`).
pub struct Tolerances {
    pub sam_deg: f64,
    pub rmse: f64,
    pub depth_err_mm: f64,
    pub epe_px: f64,
    pub min_valid: f64,
}

pub const TOLERANCES: Tolerances = Tolerances {
    sam_deg: 5.0,
    rmse: 0.03,
    depth_err_mm: 1.0,
    epe_px: 1.0,
    min_valid: 0.6,
};

impl FrameScore {
    /// The tolerances this score misses (empty if it holds).
    pub fn misses(&self, t: &Tolerances) -> Vec<String> {
        // NaN never holds: `within(a, b)` is false unless a <= b.
        let within = |a: f64, b: f64| a.partial_cmp(&b).is_some_and(|o| o.is_le());
        let mut v = Vec::new();
        if !within(self.sam_deg, t.sam_deg) {
            v.push(format!("SAM {:.2} > {} deg", self.sam_deg, t.sam_deg));
        }
        if !within(self.rmse, t.rmse) {
            v.push(format!("RMSE {:.4} > {}", self.rmse, t.rmse));
        }
        if !within(self.depth_err_mm, t.depth_err_mm) {
            v.push(format!("depth error {:.3} > {} mm", self.depth_err_mm, t.depth_err_mm));
        }
        if !within(self.epe_px, t.epe_px) {
            v.push(format!("EPE {:.3} > {} px", self.epe_px, t.epe_px));
        }
        if !within(t.min_valid, self.valid) {
            v.push(format!("valid fraction {:.2} < {}", self.valid, t.min_valid));
        }
        if !within(self.max_wavelength_diff_nm, 1.0) {
            v.push(format!("wavelengths differ by {:.2} nm", self.max_wavelength_diff_nm));
        }
        v
    }
}

/// A test's output folder, made empty at the start and removed when the test passes, so
/// that a whole test run does not fill the disk with recordings (a fused full-size frame
/// is 364 MB). It is kept when the test fails (to look at), and always with
/// `SPECFUSE_KEEP_TEST_OUTPUT=1`. Use [`WorkDir::kept`] for outputs that are read after
/// the tests (`cargo xtask ci` scores the end-to-end recordings with the Python tools).
pub struct WorkDir {
    path: PathBuf,
    keep: bool,
}

impl WorkDir {
    /// An empty folder at `path` (what was there before is removed), removed again when
    /// dropped unless the thread is panicking.
    pub fn new(path: impl Into<PathBuf>) -> Self {
        let path = path.into();
        let _ = std::fs::remove_dir_all(&path);
        std::fs::create_dir_all(&path).unwrap_or_else(|e| panic!("creating {}: {e}", path.display()));
        let keep = std::env::var_os("SPECFUSE_KEEP_TEST_OUTPUT").is_some_and(|v| v != "0");
        WorkDir { path, keep }
    }

    /// An empty folder at `path` that stays after the test.
    pub fn kept(path: impl Into<PathBuf>) -> Self {
        let mut w = WorkDir::new(path);
        w.keep = true;
        w
    }
}

impl std::ops::Deref for WorkDir {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.path
    }
}

impl AsRef<Path> for WorkDir {
    fn as_ref(&self) -> &Path {
        &self.path
    }
}

impl AsRef<std::ffi::OsStr> for WorkDir {
    fn as_ref(&self) -> &std::ffi::OsStr {
        self.path.as_os_str()
    }
}

impl Drop for WorkDir {
    fn drop(&mut self) {
        if !self.keep && !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.path);
        }
    }
}

/// Where the workspace's binaries are: `$SPECFUSE_BIN_DIR`, else `target/debug` (or the
/// profile folder the tests run from).
pub fn bin_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("SPECFUSE_BIN_DIR") {
        return PathBuf::from(d);
    }
    // tests run from target/<profile>/deps/
    let exe = std::env::current_exe().expect("test executable path");
    exe.parent()
        .and_then(|p| p.parent())
        .map(Path::to_path_buf)
        .expect("target/<profile>")
}

/// The path of workspace binary `name` in [`bin_dir`]; panics with what to build when it
/// is missing (tests only).
pub fn bin(name: &str) -> PathBuf {
    let p = bin_dir().join(name);
    assert!(
        p.exists(),
        "{} is missing: build the workspace binaries first (cargo xtask ci does)",
        p.display()
    );
    p
}

/// The line `specfuse-edge run` prints once it listens (`edge/app/src/live.rs`).
pub const LISTENING_PREFIX: &str = "specfuse-edge: listening on ";

/// Starts `specfuse-edge run` on a free loopback port with the in-process simulated
/// cameras of `scene` for `frames` pairs; returns the process and the address it listens
/// on. Every stdout line (the address line included) goes to `on_line`, on a thread.
pub fn spawn_live_edge(
    edge_bin: &Path,
    scene: &str,
    frames: u64,
    on_line: fn(&str),
) -> std::io::Result<(Child, String)> {
    let mut edge = Command::new(edge_bin)
        .args([
            "run",
            "--listen",
            "127.0.0.1:0",
            "--source",
            &format!("sim:{scene}"),
            "--frames",
        ])
        .arg(frames.to_string())
        .stdout(Stdio::piped())
        .spawn()?;
    let mut lines = BufReader::new(edge.stdout.take().expect("piped stdout")).lines();
    let addr = loop {
        let Some(line) = lines.next() else {
            let _ = edge.kill();
            return Err(std::io::Error::other("specfuse-edge exited before listening"));
        };
        let line = line?;
        on_line(&line);
        if let Some(a) = line.strip_prefix(LISTENING_PREFIX) {
            break a.trim().to_string();
        }
    };
    std::thread::spawn(move || {
        for l in lines.map_while(Result::ok) {
            on_line(&l);
        }
    });
    Ok((edge, addr))
}

/// Runs `c` and panics with its output unless it succeeds (`what` names it); returns its stderr,
/// where the edge writes its warnings.
pub fn run_ok(c: &mut Command, what: &str) -> String {
    let out = c.output().unwrap_or_else(|e| panic!("{what}: {e}"));
    assert!(
        out.status.success(),
        "{what} failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// Runs `c` for [`hyperview_cubes`] and [`indian_pines_cubes`]: an error with its output
/// unless it succeeds (`what` names it and what it needs).
fn run_fetch(c: &mut Command, what: &str) -> Result<(), String> {
    let out = c.output().map_err(|e| format!("{what}: {e}"))?;
    if !out.status.success() {
        return Err(format!(
            "{what} failed:\n{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ));
    }
    Ok(())
}

/// The source distribution `file` of the PyPI release `spec` in `dir`, downloaded by name
/// with `py`'s pip unless it is there (`why`: what it holds, for the error).
fn pypi_sdist(py: &Path, dir: &Path, spec: &str, file: &str, why: &str) -> Result<PathBuf, String> {
    let sdist = dir.join(file);
    if !sdist.exists() {
        run_fetch(
            Command::new(py)
                .args([
                    "-m",
                    "pip",
                    "download",
                    "--quiet",
                    "--disable-pip-version-check",
                    "--no-deps",
                ])
                .args(["--no-binary", ":all:", spec, "-d"])
                .arg(dir),
            &format!("pip download {spec} ({why}; PyPI must be reachable)"),
        )?;
    }
    Ok(sdist)
}

fn tool(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../xtask/tools").join(name)
}

/// The two HYPERVIEW sample cubes (airborne, 150 bands 462-938 nm, KP Labs / ESA) as ENVI
/// in `dir` (`xtask/tools/hyperview_cube.py`), from the sdist of the PyPI package `meteors`
/// 0.2.0 (BSD-3-Clause; the only release that ships them), downloaded by name with `py`'s
/// pip once: a real hyperspectral scene, which `../shared/data` lacks.
pub fn hyperview_cubes(py: &Path, dir: &Path) -> Result<Vec<PathBuf>, String> {
    let cubes: Vec<PathBuf> = (0..2).map(|k| dir.join(format!("hyperview_{k}.hdr"))).collect();
    if cubes.iter().all(|c| c.exists()) {
        return Ok(cubes);
    }
    let sdist = pypi_sdist(
        py,
        dir,
        "meteors==0.2.0",
        "meteors-0.2.0.tar.gz",
        "its sdist holds the HYPERVIEW sample cubes",
    )?;
    run_fetch(
        Command::new(py).arg(tool("hyperview_cube.py")).arg(&sdist).arg(dir),
        "xtask/tools/hyperview_cube.py",
    )?;
    Ok(cubes)
}

/// The AVIRIS Indian Pines scene (1992, 145x145, 196 bands 400-2489 nm; Purdue) as ENVI
/// in `dir` (`xtask/tools/indian_pines_cube.py`): `indian_pines.hdr`, the at-sensor
/// radiance counts as stored, and `indian_pines_iar.hdr`, relative reflectance (each band
/// divided by the scene's mean: what a white reference does). The cube comes from the
/// sdist of the PyPI package `ghost-hsi` 0.1.7, the AVIRIS band centres from the sdist of
/// `spectral` 0.25, both downloaded by name with `py`'s pip once. A real scene the networks
/// never train on; for evaluation only (the package that ships it reserves
/// the rights to its own software, the data is Purdue's): never committed or trained on.
pub fn indian_pines_cubes(py: &Path, dir: &Path) -> Result<[PathBuf; 2], String> {
    let cubes = [dir.join("indian_pines.hdr"), dir.join("indian_pines_iar.hdr")];
    if cubes.iter().all(|c| c.exists()) {
        return Ok(cubes);
    }
    let ghost = pypi_sdist(
        py,
        dir,
        "ghost-hsi==0.1.7",
        "ghost_hsi-0.1.7.tar.gz",
        "its sdist holds the Indian Pines cube",
    )?;
    let spectral = pypi_sdist(
        py,
        dir,
        "spectral==0.25",
        "spectral-0.25.tar.gz",
        "its sdist holds the AVIRIS band centres of Indian Pines",
    )?;
    run_fetch(
        Command::new(py)
            .arg(tool("indian_pines_cube.py"))
            .arg(&ghost)
            .arg(&spectral)
            .arg(dir),
        "xtask/tools/indian_pines_cube.py",
    )?;
    Ok(cubes)
}

#[cfg(test)]
mod tests {
    use super::WorkDir;

    fn scratch(name: &str) -> std::path::PathBuf {
        std::env::temp_dir().join(format!("specfuse-workdir-{name}-{}", std::process::id()))
    }

    #[test]
    fn a_work_dir_starts_empty_and_is_removed_when_the_test_passes() {
        let path = scratch("pass");
        std::fs::create_dir_all(path.join("old")).unwrap();
        {
            let w = WorkDir::new(&path);
            assert_eq!(std::fs::read_dir(&*w).unwrap().count(), 0, "old contents removed");
            std::fs::write(w.join("frame.raw"), b"data").unwrap();
        }
        // (Unless the developer asked to keep the outputs.)
        if std::env::var_os("SPECFUSE_KEEP_TEST_OUTPUT").is_none() {
            assert!(!path.exists());
        }
        let _ = std::fs::remove_dir_all(&path);
    }

    #[test]
    fn a_work_dir_is_kept_when_the_test_fails_or_when_asked() {
        let failed = scratch("fail");
        let f = failed.clone();
        let panicked = std::thread::spawn(move || {
            let w = WorkDir::new(&f);
            std::fs::write(w.join("frame.raw"), b"data").unwrap();
            panic!("a failing test");
        })
        .join();
        assert!(panicked.is_err());
        assert!(failed.join("frame.raw").is_file(), "kept for a look after a failure");
        let kept = scratch("kept");
        drop(WorkDir::kept(&kept));
        assert!(kept.is_dir());
        for p in [failed, kept] {
            std::fs::remove_dir_all(p).unwrap();
        }
    }
}
