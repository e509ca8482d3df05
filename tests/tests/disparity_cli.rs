//! `specfuse-edge disparity` on a real rectified pair with ground truth (Middlebury 2001
//! venus, `../shared/data/stereo/middlebury`: im2/im6, disp2.pgm = 8 x disparity, 0 =
//! unknown), with and without the left-right check, for the classic search and the
//! compact network (ONNX Runtime from the setup cache, as CI installs it).
//!
//! The check must only remove pixels (the kept ones keep their values bit for bit) and
//! what it removes must be worse than what it keeps: on the kept pixels the error is
//! lower than over the unchecked map, and the removed pixels' error is at least twice the
//! kept pixels'.

use std::path::{Path, PathBuf};
use std::process::Command;

use specfuse_e2e::{bin, bin_dir};
use specfuse_proto::files::{read_pfm, read_pgm};

fn venus() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/stereo/middlebury/venus")
}

/// The disparity map the CLI writes (+inf where invalid).
fn disparity(method: &str, lr_check: Option<&str>, out: &Path) -> Vec<f32> {
    let d = venus();
    let mut c = Command::new(bin("specfuse-edge"));
    c.args(["disparity", "--method", method, "--max-disp", "24", "--left"])
        .arg(d.join("im2.png"))
        .arg("--right")
        .arg(d.join("im6.png"))
        .arg("--out")
        .arg(out);
    if let Some(px) = lr_check {
        c.args(["--lr-check", px]);
    }
    let o = c.output().expect("run specfuse-edge disparity");
    assert!(
        o.status.success(),
        "specfuse-edge disparity --method {method} failed:\n{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    let pfm = read_pfm(out).expect("read the PFM");
    assert_eq!((pfm.width, pfm.height, pfm.channels), (434, 383, 1));
    pfm.data
}

fn check_method(method: &str) {
    let gt_pgm = read_pgm(&venus().join("disp2.pgm")).expect("venus ground truth");
    let gt: Vec<Option<f32>> = gt_pgm.data.iter().map(|&v| (v > 0).then_some(v as f32 / 8.0)).collect();
    let work = bin_dir().join("disparity-cli");
    std::fs::create_dir_all(&work).unwrap();
    let raw = disparity(method, None, &work.join(format!("{method}.pfm")));
    let checked = disparity(method, Some("1"), &work.join(format!("{method}_lr.pfm")));
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let (mut all, mut kept, mut removed) = (Vec::new(), Vec::new(), Vec::new());
    for ((&r, &c), g) in raw.iter().zip(&checked).zip(&gt) {
        if c.is_finite() {
            assert_eq!(c, r, "{method}: the check changed a kept value");
        }
        let Some(g) = g else { continue };
        if !r.is_finite() {
            continue;
        }
        let e = (r - g).abs() as f64;
        all.push(e);
        if c.is_finite() {
            kept.push(e)
        } else {
            removed.push(e)
        }
    }
    let density = kept.len() as f64 / all.len() as f64;
    println!(
        "{method} venus: EPE {:.3} px over {} pixels; with the 1 px check {:.3} px over {:.1} %, the removed pixels {:.3} px",
        mean(&all),
        all.len(),
        mean(&kept),
        100.0 * density,
        mean(&removed)
    );
    assert!((0.5..0.995).contains(&density), "{method}: the check kept {density}");
    assert!(
        mean(&kept) < 0.95 * mean(&all),
        "{method}: the check did not lower the error"
    );
    assert!(
        mean(&removed) > 2.0 * mean(&kept),
        "{method}: the check removed good pixels"
    );
}

#[test]
fn left_right_check_removes_the_wrong_pixels_of_the_classic_search() {
    check_method("classic");
}

#[test]
fn left_right_check_removes_the_wrong_pixels_of_stereonet() {
    check_method("stereonet");
}
