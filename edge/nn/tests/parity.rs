//! ONNX Runtime reproduces each committed model's golden outputs (written by
//! `models/tools/export.py` from the same inputs through PyTorch and onnxruntime) within
//! 1e-4, through this crate's session and binding code.
//!
//! Needs ONNX Runtime (`cargo xtask setup` installs it; `cargo xtask ci` does so first).
//! Without it these tests fail with the runtime's message, unless SPECFUSE_SKIP_ORT=1 is
//! set on purpose.

mod common;

use std::path::Path;

use common::{models, runtime};
use specfuse_nn::model::{Input, Model};
use specfuse_proto::files::read_npy;

fn tensor(dir: &Path, name: &str) -> ([usize; 4], Vec<f32>) {
    let p = dir.join("golden").join(format!("{name}.npy"));
    let npy = read_npy(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    let s = &npy.shape;
    assert_eq!(s.len(), 4, "{}: rank {}", p.display(), s.len());
    let data = npy
        .as_f32()
        .unwrap_or_else(|| panic!("{}: not f32", p.display()))
        .to_vec();
    ([s[0], s[1], s[2], s[3]], data)
}

fn check(model: &str, inputs: &[&'static str], outputs: &[&'static str]) {
    let Some(rt) = runtime() else { return };
    let dir = models().join(model);
    let mut m = Model::load(&rt, model, &dir.join("model.onnx"), inputs, outputs).unwrap();
    let ins: Vec<([usize; 4], Vec<f32>)> = inputs.iter().map(|n| tensor(&dir, &format!("input_{n}"))).collect();
    let want: Vec<([usize; 4], Vec<f32>)> = outputs.iter().map(|n| tensor(&dir, &format!("output_{n}"))).collect();
    let bound: Vec<Input<'_>> = inputs
        .iter()
        .zip(&ins)
        .map(|(n, (shape, data))| Input {
            name: n,
            shape: *shape,
            data,
        })
        .collect();
    let mut got: Vec<Vec<f32>> = want.iter().map(|(_, d)| vec![f32::NAN; d.len()]).collect();
    {
        let mut outs: Vec<([usize; 4], &mut [f32])> = want
            .iter()
            .zip(got.iter_mut())
            .map(|((s, _), g)| (*s, g.as_mut_slice()))
            .collect();
        m.run(&bound, &mut outs).unwrap();
    }
    for ((name, (_, w)), g) in outputs.iter().zip(&want).zip(&got) {
        let max = w.iter().zip(g).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        let scale = w.iter().map(|v| v.abs()).fold(0.0f32, f32::max);
        assert!(scale > 0.0, "{model}/{name}: golden output is all zero");
        assert!(max <= 1e-4, "{model}/{name}: max |ort - golden| = {max:e} (> 1e-4)");
        eprintln!("{model}/{name}: max |ort - golden| = {max:e}, |golden| <= {scale:.3}");
    }
}

#[test]
fn demosaic_vis16_matches_its_golden_tensors() {
    check("demosaic_vis16", &["mosaic", "ppi"], &["residual", "detail_gate"]);
    cube_from_parts_matches_torch("demosaic_vis16", 4);
}

#[test]
fn demosaic_nir25_matches_its_golden_tensors() {
    check("demosaic_nir25", &["mosaic", "ppi"], &["residual", "detail_gate"]);
    cube_from_parts_matches_torch("demosaic_nir25", 5);
}

/// The committed models output their learned parts; the edge makes the cube from them
/// (`Demosaicer::gated_detail`). It must be PyTorch's cube of the whole network
/// (`golden/cube.npy`, the model's `forward`, which training scored), on the golden
/// inputs and their PPI (the tiled and padded windows: the test below).
fn cube_from_parts_matches_torch(model: &str, n: usize) {
    use specfuse_core::image::Cube;
    use specfuse_nn::demosaic::CnnDemosaicer;
    let Some(rt) = runtime() else { return };
    let dir = models().join(model);
    let (shape, mosaic) = tensor(&dir, "input_mosaic");
    let (_, ppi) = tensor(&dir, "input_ppi");
    let (cube_shape, want) = tensor(&dir, "cube");
    let (h, w) = (shape[2], shape[3]);
    assert_eq!(cube_shape, [1, n * n, h, w]);
    let mut d = CnnDemosaicer::load(&rt, model, &dir.join("model.onnx"), n).unwrap();
    assert!(d.parts() && d.guided(), "{model}: expected the parts contract");
    let mut got = Cube::new(w, h, n * n);
    d.run_with_ppi(&mosaic, &ppi, w, h, &mut got).unwrap();
    let max = want
        .iter()
        .zip(&got.data)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    eprintln!("{model}: max |edge cube - torch cube| = {max:e}");
    assert!(max <= 1e-4, "{model}: max |edge cube - torch cube| = {max:e} (> 1e-4)");
}

#[test]
fn stereonet_matches_its_golden_tensors() {
    check(
        "stereonet",
        &["left", "right", "disp_init"],
        &["disparity", "disparity_low"],
    );
}

#[test]
fn raft_gray_matches_its_golden_tensors() {
    check("raft_gray", &["left", "right", "flow_init"], &["flow", "flow_low"]);
}

#[test]
fn tiled_cnn_demosaicing_equals_whole_image_demosaicing() {
    use specfuse_core::image::Cube;
    use specfuse_nn::demosaic::CnnDemosaicer;
    let Some(rt) = runtime() else { return };
    for (name, n) in [("demosaic_vis16", 4usize), ("demosaic_nir25", 5)] {
        let path = models().join(name).join("model.onnx");
        // A textured mosaic whose size is not a multiple of the tile (nor, for 5x5, of 8),
        // padded to whole periods; and one of whole periods, which goes to ONNX Runtime
        // without a copy when every sample is finite.
        for (w, h) in [(23 * n + 3, 17 * n + 1), (24 * n, 16 * n)] {
            let src: Vec<f32> = (0..w * h)
                .map(|i| {
                    let (x, y) = ((i % w) as f32, (i / w) as f32);
                    0.4 + 0.3 * (0.21 * x).sin() * (0.17 * y).cos() + 0.05 * ((i * 7919) % 13) as f32 / 13.0
                })
                .collect();
            let mut whole = CnnDemosaicer::load(&rt, name, &path, n).unwrap();
            let mut a = Cube::new(w, h, n * n);
            whole.run(&src, w, h, &mut a).unwrap();
            let mut tiled = CnnDemosaicer::load(&rt, name, &path, n)
                .unwrap()
                .with_tiles(8 * n, 12 * n);
            let mut b = Cube::new(w, h, n * n);
            tiled.run(&src, w, h, &mut b).unwrap();
            let max = a
                .data
                .iter()
                .zip(&b.data)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0f32, f32::max);
            assert!(a.data.iter().all(|v| v.is_finite()));
            assert!(max < 1e-4, "{name}: tiled differs from whole by {max}");
            // A NaN sample (saturation) gives NaN in every band at its pixel only.
            let mut bad = src.clone();
            bad[5 * w + 7] = f32::NAN;
            whole.run(&bad, w, h, &mut b).unwrap();
            for k in 0..n * n {
                assert!(b.band(k)[5 * w + 7].is_nan());
                assert!(b.band(k)[5 * w + 8].is_finite());
            }
            // Away from the NaN's neighbourhood (it enters as 0) the output is unchanged.
            for k in 0..n * n {
                assert!((b.band(k)[(h - 1) * w + w - 1] - a.band(k)[(h - 1) * w + w - 1]).abs() < 1e-5);
            }
        }
    }
}

/// Every contract of the demosaicing models is a drop-in, with the edge's own classic
/// methods as the truth: the fixtures (`models/tools/fixtures.py`) are untrained 5x5 models
/// whose learned residual is zero, so a mosaic-only model must give the Rust `wb` cube, a
/// guided one (`mosaic`, `ppi`) the Rust `ppid` cube, and one with the parts contract
/// (`residual`, `detail_gate` at 1, the cube made here) the `ppid` cube too, whole and in
/// tiles.
#[test]
fn either_demosaicing_contract_reproduces_its_classic_base() {
    use specfuse_core::demosaic::{cube_from_mosaic_ppid, cube_from_mosaic_wb};
    use specfuse_core::image::Cube;
    use specfuse_nn::demosaic::CnnDemosaicer;
    let Some(rt) = runtime() else { return };
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let n = 5;
    let (w, h) = (26 * n, 18 * n);
    // Texture with edges (where PPID and WB differ) and a smooth part.
    let src: Vec<f32> = (0..w * h)
        .map(|i| {
            let (x, y) = ((i % w) as f32, (i / w) as f32);
            let edge = if (x - 0.6 * y) > 40.0 { 0.35 } else { 0.0 };
            let band = [0.9, 1.1, 0.8, 1.2, 1.0][i % w % n] * [1.0, 0.85, 1.15, 0.95, 1.05][i / w % n];
            band * (0.3 + edge + 0.2 * (0.13 * x).sin() * (0.11 * y).cos())
        })
        .collect();
    let classic = |f: fn(&[f32], usize, usize, usize, usize, &mut Cube)| {
        let mut c = Cube::new(w, h, n * n);
        f(&src, w, h, n, n, &mut c);
        c
    };
    let (wb, ppid) = (classic(cube_from_mosaic_wb), classic(cube_from_mosaic_ppid));
    let max_diff = |a: &Cube, b: &Cube| {
        a.data
            .iter()
            .zip(&b.data)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max)
    };
    // The two classic cubes differ, so each comparison below can tell the bases apart.
    assert!(max_diff(&wb, &ppid) > 1e-2, "test mosaic too smooth: wb and ppid agree");
    for (file, guided, parts, want) in [
        ("demosaic25_mosaic_only.onnx", false, false, &wb),
        ("demosaic25_guided.onnx", true, false, &ppid),
        ("demosaic25_parts.onnx", true, true, &ppid),
    ] {
        for tiles in [false, true] {
            let mut d = CnnDemosaicer::load(&rt, "fixture", &fixtures.join(file), n).unwrap();
            assert_eq!((d.guided(), d.parts()), (guided, parts), "{file}");
            if tiles {
                d = d.with_tiles(8 * n, 12 * n);
            }
            let mut got = Cube::new(w, h, n * n);
            d.run(&src, w, h, &mut got).unwrap();
            let max = max_diff(&got, want);
            assert!(max < 1e-5, "{file} (tiles: {tiles}): max |cnn - classic base| = {max}");
        }
    }
}
