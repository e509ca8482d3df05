//! `specfuse-edge disparity` on a real rectified pair with ground truth (Middlebury 2001
//! venus, `../shared/data/stereo/middlebury`: im2/im6, disp2.pgm = 8 x disparity, 0 =
//! unknown), with and without the left-right check, for the classic search, the compact
//! network as it comes (`stereonet-raw`) and refined (`stereonet`; ONNX Runtime from the
//! setup cache, as CI installs it). A network's map is checked at 1 px unless `--dense`.
//!
//! On held-out simulated cross-spectral pairs (`hil-sim dataset --kind stereo`, seeds 77
//! and 78, never drawn by the training sets) `stereonet` must beat the classic search
//! (issue 6's disparity target), through `specfuse-edge eval disparity`: where both give a
//! value, and as the disparity command writes each by default (EPE where a value, bad-1
//! over all known pixels); at 256x320, and at 544x1024 with the network and its refinement
//! at 1/2 (the fast setting).
//!
//! The check must only remove pixels (the kept ones keep their values bit for bit) and
//! what it removes must be worse than what it keeps: on the kept pixels the error is
//! lower than over the unchecked map, and the removed pixels' error is at least twice the
//! kept pixels'.

use std::path::{Path, PathBuf};
use std::process::Command;

use specfuse_e2e::{bin, bin_dir, WorkDir};
use specfuse_proto::files::{read_pfm, read_pgm};

fn venus() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/stereo/middlebury/venus")
}

/// The disparity map the CLI writes (+inf where invalid).
fn disparity(method: &str, lr_check: Option<&str>, extra: &[&str], out: &Path) -> Vec<f32> {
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
    c.args(extra);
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

/// Venus's ground truth, None where unknown.
fn venus_truth() -> Vec<Option<f32>> {
    let gt_pgm = read_pgm(&venus().join("disp2.pgm")).expect("venus ground truth");
    gt_pgm.data.iter().map(|&v| (v > 0).then_some(v as f32 / 8.0)).collect()
}

/// The method's map without and with a 1 px check; for a network also its default map,
/// which must be the checked one to the bit.
fn check_method(method: &str) {
    let gt = venus_truth();
    let work = bin_dir().join("disparity-cli");
    std::fs::create_dir_all(&work).unwrap();
    let net = method != "classic";
    let unchecked: &[&str] = if net { &["--dense"] } else { &[] };
    let raw = disparity(method, None, unchecked, &work.join(format!("{method}.pfm")));
    let checked = disparity(method, Some("1"), &[], &work.join(format!("{method}_lr.pfm")));
    let default = disparity(method, None, &[], &work.join(format!("{method}_default.pfm")));
    let same = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
    if net {
        assert!(
            same(&default, &checked),
            "{method}: the default map is not the 1 px check's"
        );
    } else {
        assert!(
            same(&default, &raw),
            "classic: the default map is not the unchecked one"
        );
    }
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
fn left_right_check_removes_the_wrong_pixels_of_the_bare_network() {
    check_method("stereonet-raw");
}

#[test]
fn left_right_check_removes_the_wrong_pixels_of_the_refined_network() {
    check_method("stereonet");
}

/// `--net-scale 2`: the networks (and the refinement) at 217x191, their map upsampled to
/// the pair's 434x383 (the default, 1 up to 544x1024, keeps larger pairs within what the
/// networks were trained and sized for). Against the ground truth, over every known pixel
/// (`--dense`: all have a value): measured EPE 1.06 px for the bare network and 0.70 px
/// refined (0.73 and 0.65 px at full size).
#[test]
fn the_networks_at_half_size_still_follow_the_ground_truth() {
    let gt = venus_truth();
    let work = bin_dir().join("disparity-cli");
    std::fs::create_dir_all(&work).unwrap();
    let epe = |method: &str| {
        let d = disparity(
            method,
            None,
            &["--net-scale", "2", "--dense"],
            &work.join(format!("{method}_half.pfm")),
        );
        let (mut sum, mut n) = (0.0, 0usize);
        for (v, g) in d.iter().zip(&gt) {
            if let Some(g) = g {
                assert!(v.is_finite(), "{method} at 1/2: a known pixel without a value");
                sum += (v - g).abs() as f64;
                n += 1;
            }
        }
        sum / n as f64
    };
    let (net, refined) = (epe("stereonet-raw"), epe("stereonet"));
    println!("venus at 1/2: EPE stereonet-raw {net:.3} px, stereonet {refined:.3} px");
    assert!(net < 1.5, "stereonet-raw at 1/2: EPE {net}");
    assert!(refined < 0.9 * net, "the refinement at 1/2: EPE {refined} vs {net}");
}

/// A `--max-disp` beyond the width searches 0..width-1 (no match lies further), says so,
/// and gives that map to the bit; for the network it is still a map that follows the
/// ground truth. Before the bound was clamped, 5000 px on a 320-px pair put the network's
/// first search outside the image and left 0 % of the checked map.
#[test]
fn a_max_disp_beyond_the_width_searches_the_width() {
    let gt = venus_truth();
    let work = bin_dir().join("disparity-cli");
    std::fs::create_dir_all(&work).unwrap();
    for method in ["classic", "stereonet"] {
        let run = |max: &str| {
            let out = work.join(format!("{method}_max{max}.pfm"));
            let d = venus();
            let o = Command::new(bin("specfuse-edge"))
                .args(["disparity", "--method", method, "--max-disp", max, "--left"])
                .arg(d.join("im2.png"))
                .arg("--right")
                .arg(d.join("im6.png"))
                .arg("--out")
                .arg(&out)
                .env("RUST_BACKTRACE", "0")
                .output()
                .expect("run specfuse-edge disparity");
            let err = String::from_utf8_lossy(&o.stderr).to_string();
            assert!(o.status.success(), "{method} --max-disp {max}:\n{err}");
            (read_pfm(&out).expect("read the PFM").data, err)
        };
        let (wide, note) = run("5000");
        let (widest, quiet) = run("433");
        assert!(
            note.contains("--max-disp 5000 exceeds the width") && note.contains("searching 0..433"),
            "{method}: no note:\n{note}"
        );
        assert!(
            !quiet.contains("exceeds the width"),
            "{method}: a note at 433:\n{quiet}"
        );
        assert!(
            wide.iter().zip(&widest).all(|(a, b)| a.to_bits() == b.to_bits()),
            "{method}: --max-disp 5000 is not --max-disp 433"
        );
        if method == "stereonet" {
            let (mut sum, mut n, mut known) = (0.0, 0usize, 0usize);
            for (v, g) in wide.iter().zip(&gt) {
                let Some(g) = g else { continue };
                known += 1;
                if v.is_finite() {
                    sum += (v - g).abs() as f64;
                    n += 1;
                }
            }
            let (epe, density) = (sum / n.max(1) as f64, n as f64 / known as f64);
            println!(
                "stereonet venus --max-disp 5000: EPE {epe:.3} px over {:.1} %",
                100.0 * density
            );
            assert!(
                density > 0.6 && epe < 1.0,
                "stereonet --max-disp 5000: EPE {epe} over {density}"
            );
        }
    }
}

/// EPE and bad-1 % of row `method` in `table`.
fn row(table: &str, method: &str) -> (f64, f64) {
    let line = table
        .lines()
        .find(|l| l.split('|').nth(2).map(str::trim) == Some(method))
        .unwrap_or_else(|| panic!("no row {method} in:\n{table}"));
    let cells: Vec<f64> = line.split('|').skip(3).filter_map(|c| c.trim().parse().ok()).collect();
    (cells[0], cells[1])
}

/// One row of `eval disparity`'s same-pixel table: EPE and bad-1 % of `method`.
fn same_pixel_row(table: &str, method: &str) -> (f64, f64) {
    let same = table
        .split("On the same pixels")
        .nth(1)
        .unwrap_or_else(|| panic!("no same-pixel table in:\n{table}"));
    row(same, method)
}

/// Asserts that, as the disparity command writes them by default (the network checked at
/// 1 px, the classic search as it comes), the network's map has a lower EPE where it has a
/// value and a lower bad-1 rate over all known pixels (a missing value counting as bad)
/// than the classic search's: `eval disparity`'s first table, rows `net` and `classic`.
fn beats_as_written(table: &str, net: &str, classic: &str) {
    let first = table.split("On the same pixels").next().unwrap_or(table);
    let (a, b) = (row(first, net), row(first, classic));
    assert!(
        a.0 < b.0 && a.1 < b.1,
        "{net} {a:?} vs {classic} {b:?} (EPE px where a value, bad-1 % of known)"
    );
}

/// `hil-sim dataset --kind stereo` of `pairs` pairs with `dataset` (size, scale, seed) into a
/// fresh `name` folder, tone curves and `--right-offset min` as in training, then `eval
/// disparity` on all of them with `eval`; returns the printed tables.
fn held_out_table(name: &str, pairs: usize, dataset: &[&str], eval: &[&str]) -> String {
    let work = WorkDir::new(bin_dir().join(name));
    let set = work.join("stereo");
    let st = Command::new(bin("hil-sim"))
        .args(["dataset", "--kind", "stereo", "--count", &pairs.to_string()])
        .args(dataset)
        .args(["--tone-curves", "--right-offset", "min", "--out"])
        .arg(&set)
        .status()
        .expect("run hil-sim dataset");
    assert!(st.success(), "hil-sim dataset failed");
    let o = Command::new(bin("specfuse-edge"))
        .args(["eval", "disparity", "--dataset"])
        .arg(&set)
        .args(["--dataset-pairs", &pairs.to_string()])
        .args(eval)
        .output()
        .expect("run specfuse-edge eval disparity");
    let table = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        o.status.success(),
        "eval disparity failed:\n{table}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    println!("{table}");
    table
}

/// Asserts that row `better` of the same-pixel table has at least 10 % less EPE and a lower
/// bad-1 rate than row `than`; returns `better`'s (EPE px, bad-1 %).
fn more_accurate(table: &str, better: &str, than: &str) -> (f64, f64) {
    let (a, b) = (same_pixel_row(table, better), same_pixel_row(table, than));
    assert!(
        a.0 < 0.9 * b.0 && a.1 < b.1,
        "{better} {a:?} vs {than} {b:?} (EPE px, bad-1 % on the same pixels)"
    );
    a
}

/// Six held-out simulated pairs (seed 77 as the README's 24, but a set of 6 draws other
/// scenes). Measured: on the pixels where all six rows have a value EPE 0.22 (classic),
/// 0.40 (stereonet-raw) and 0.19 px (stereonet), bad-1 4.4, 6.6 and 3.6 %; as the command
/// writes them, `stereonet` 0.33 px at 80.7 % density, bad-1 26.5 %, against the classic
/// search's 0.59 px at 78.6 %, 35.0 %.
#[test]
fn refined_network_beats_the_classic_search_on_held_out_simulated_pairs() {
    let table = held_out_table(
        "disparity-heldout",
        6,
        &["--size", "256x320", "--scale", "2", "--seed", "77"],
        &["--methods", "classic,stereonet-raw,stereonet", "--lr-check", "1"],
    );
    let net = same_pixel_row(&table, "stereonet-raw");
    let refined = more_accurate(&table, "stereonet", "classic");
    beats_as_written(&table, "stereonet + left-right check 1 px", "classic");
    assert!(
        refined.0 < net.0,
        "the refinement did not improve the network: {refined:?} vs {net:?}"
    );
}

/// The fast setting at the target's size: four held-out 544x1024 pairs at full scale (seed
/// 78, as the README's 8), `stereonet` at `--net-scale 2` (network and refinement
/// at 272x512) against the classic search to full size (the disparity command's default)
/// and to 1/2, on the pixels where all have a value; and as the command writes them (the
/// network at 1/1, checked). Measured: same pixels 0.38 px (1/2) against 0.57 (classic
/// 1/1) and 0.44 (classic 1/2), bad-1 6.8 against 21.2 and 9.4 %; as written 0.55 px at
/// 83.8 %, bad-1 32.3 %, against 0.75 px at 74.8 %, 46.4 %.
#[test]
fn fast_refined_network_beats_the_classic_search_at_544x1024() {
    let table = held_out_table(
        "disparity-heldout-544",
        4,
        &["--size", "544x1024", "--scale", "1", "--seed", "78"],
        &["--methods", "classic,stereonet", "--scales", "1,2", "--lr-check", "1"],
    );
    beats_as_written(&table, "stereonet 1/1 + left-right check 1 px", "classic 1/1");
    let fast = more_accurate(&table, "stereonet 1/2", "classic 1/1");
    let classic_half = same_pixel_row(&table, "classic 1/2");
    assert!(
        fast.0 < classic_half.0,
        "stereonet 1/2 {fast:?} vs classic 1/2 {classic_half:?} (EPE px, bad-1 %)"
    );
}

/// Bad input is an error that names the file, the option or the folder, and no map is
/// written: a pair of two sizes (venus and tsukuba), a missing output folder (caught before
/// the work), a non-positive `--max-disp`, `--dense` for the classic search. A pair too
/// small for the classic search is not an
/// error: its map has no valid pixel, and a warning says why.
#[test]
fn bad_input_is_a_clear_error_and_writes_nothing() {
    let work = WorkDir::new(bin_dir().join("disparity-bad-input"));
    let mb = venus().join("..");
    let out = work.join("d.pfm");
    let missing = work.join("no-such-folder").join("d.pfm");
    // The missing folder's error names it.
    let folder = format!("the folder {} does not exist", missing.parent().unwrap().display());
    let cases: [(&str, PathBuf, &Path, &[&str]); 3] = [
        ("is 434x383 but", mb.join("tsukuba/im4.png"), &out, &[]),
        (&folder, venus().join("im6.png"), &missing, &[]),
        (
            "--max-disp 0 must be positive",
            venus().join("im6.png"),
            &out,
            &["--max-disp", "0"],
        ),
    ];
    for method in ["classic", "stereonet"] {
        for (expected, right, out, extra) in &cases {
            let o = Command::new(bin("specfuse-edge"))
                .args(["disparity", "--method", method, "--left"])
                .arg(venus().join("im2.png"))
                .arg("--right")
                .arg(right)
                .arg("--out")
                .arg(out)
                .args(*extra)
                .env("RUST_BACKTRACE", "0")
                .output()
                .expect("run specfuse-edge disparity");
            let err = String::from_utf8_lossy(&o.stderr);
            assert!(!o.status.success(), "{method} {expected}: accepted");
            assert!(err.contains(expected), "{method}: expected '{expected}' in:\n{err}");
            assert!(!err.contains("panicked"), "{method}: a panic:\n{err}");
            assert!(
                !out.exists() && !missing.exists(),
                "{method} {expected}: a map was written"
            );
        }
    }
    // `--dense` asks a network for a value everywhere; the classic search has no such map.
    let o = Command::new(bin("specfuse-edge"))
        .args(["disparity", "--method", "classic", "--dense", "--left"])
        .arg(venus().join("im2.png"))
        .arg("--right")
        .arg(venus().join("im6.png"))
        .arg("--out")
        .arg(&out)
        .env("RUST_BACKTRACE", "0")
        .output()
        .expect("run specfuse-edge disparity");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("--dense applies to the network methods") && !out.exists(),
        "classic --dense:\n{err}"
    );
    // A pair too small for the classic search: a map with no valid pixel, and a warning
    // that says why and what to try.
    let (w, h) = (24, 20);
    let tex = |x: usize, y: usize| (128.0 + 100.0 * ((x * 7 + y * 13) as f64 * 0.7).sin()) as u16;
    let (l, r) = (work.join("small_l.pgm"), work.join("small_r.pgm"));
    let left: Vec<u16> = (0..w * h).map(|i| tex(i % w, i / w)).collect();
    let right: Vec<u16> = (0..w * h).map(|i| tex(i % w + 3, i / w)).collect();
    specfuse_proto::files::write_pgm(&l, w, h, 255, &left).unwrap();
    specfuse_proto::files::write_pgm(&r, w, h, 255, &right).unwrap();
    let o = Command::new(bin("specfuse-edge"))
        .args(["disparity", "--left"])
        .arg(&l)
        .arg("--right")
        .arg(&r)
        .arg("--out")
        .arg(&out)
        .output()
        .expect("run specfuse-edge disparity");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(read_pfm(&out).unwrap().data.iter().all(|v| !v.is_finite()));
    assert!(err.contains("matched no pixel") && err.contains("24x20"), "{err}");
}
