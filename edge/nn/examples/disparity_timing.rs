//! Steady-state time per frame of the pipeline's disparity methods for one direction at
//! 544x1024, as the pipeline runs them, with the EPE against the simulator's ground truth.
//!
//! The input is one pair of a `hil-sim dataset --kind stereo --size 544x1024 --scale 1`
//! folder (Middlebury convention: flipped back here to the rig's rectified grid). Each view
//! is doubled by pixel replication to 1088x2048, the size of the pipeline's rectified
//! images, and every method runs exactly as the pipeline's forward direction does: the
//! networks (`stereonet-raw` and `stereonet`) at 1/2 of that size (544x1024), warm-started from the previous frame and
//! re-anchored to the coarse classic search at 1/8, `stereonet` refined at
//! 544x1024 (also from the network at 1/4, 272x512, as `--disparity-scale 4` runs it);
//! `classic` searches down to 544x1024. The same pair is fed every frame (a
//! static scene): the networks' and the refinement's cost does not depend on the values.
//!
//! ```text
//! hil-sim dataset --kind stereo --count 2 --size 544x1024 --scale 1 --seed 77 \
//!     --tone-curves --right-offset min --out .cache/bench/stereo_544
//! cargo run --release -p specfuse-nn --example disparity_timing -- .cache/bench/stereo_544 [FRAMES] [PAIR] [METHOD]
//! ```
//!
//! Prints, per method and thread count (1: as the pipeline runs each of its two
//! directions side by side; 2: one direction on both cores), the first frame's time and
//! the median and range of the warm-started frames after it. Needs ONNX Runtime (`cargo
//! xtask setup`).

use specfuse_core::disparity::{ClassicDisparity, DisparityMethod, DisparityParams};
use specfuse_core::image::Plane;
use specfuse_nn::runtime::{NnConfig, Runtime};
use specfuse_nn::stereo::{DisparityNet, NetDisparity, NetKind};
use std::path::Path;
use std::time::Instant;

/// One `[i]` of an `(N, 1, H, W)` float32 `.npy` file (the dataset's layout).
fn read_npy(path: &Path, index: usize) -> Result<(usize, usize, Vec<f32>), String> {
    let npy = specfuse_proto::files::read_npy(path).map_err(|e| e.to_string())?;
    let data = npy.as_f32().ok_or(format!("{}: not float32", path.display()))?;
    let [n, 1, h, w] = npy.shape[..] else {
        return Err(format!("{}: shape {:?} is not (N, 1, H, W)", path.display(), npy.shape));
    };
    if index >= n {
        return Err(format!("{}: pair {index} of {n}", path.display()));
    }
    Ok((w, h, data[index * h * w..(index + 1) * h * w].to_vec()))
}

/// The Middlebury-convention view flipped back to the rig's grid and doubled.
fn rig_view(w: usize, h: usize, v: &[f32]) -> Plane {
    let mut p = Plane::new(2 * w, 2 * h);
    for y in 0..2 * h {
        for x in 0..2 * w {
            p.data[y * 2 * w + x] = v[(y / 2) * w + (w - 1 - x / 2)];
        }
    }
    p
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> Result<(), String> {
    let args: Vec<String> = std::env::args().collect();
    let dir = Path::new(
        args.get(1)
            .ok_or("usage: disparity_timing DATASET [FRAMES] [PAIR] [METHOD]")?,
    );
    let frames: usize = args
        .get(2)
        .map_or(Ok(6), |s| s.parse())
        .map_err(|e| format!("FRAMES: {e}"))?;
    let pair: usize = args
        .get(3)
        .map_or(Ok(0), |s| s.parse())
        .map_err(|e| format!("PAIR: {e}"))?;
    // Optional: only the rows whose method name is this (for profiling one method).
    let only = args.get(4);
    let (w, h, l) = read_npy(&dir.join("left.npy"), pair)?;
    let (_, _, r) = read_npy(&dir.join("right.npy"), pair)?;
    let (_, _, gt) = read_npy(&dir.join("disp.npy"), pair)?;
    let (left, right) = (rig_view(w, h, &l), rig_view(w, h, &r));
    // Ground truth on the 544x1024 grid, rig convention (x_vis = x_nir + d), in its pixels.
    let truth: Vec<f32> = (0..w * h).map(|i| gt[(i / w) * w + (w - 1 - i % w)]).collect();
    let dmax = truth.iter().copied().filter(|v| v.is_finite()).fold(0f32, f32::max) as f64;
    println!(
        "pair {pair} of {}: {w}x{h}, doubled to {}x{}; disparity 0..{dmax:.1} px at {w}x{h}; {frames} frames per row",
        dir.display(),
        2 * w,
        2 * h
    );
    println!("| method | threads | first frame ms | warm frames: median ms | range ms | EPE px | valid % |");
    println!("|---|---:|---:|---:|---:|---:|---:|");
    for threads in [1usize, 2] {
        let params = DisparityParams {
            // Full-size pixels: twice the 544x1024 range, with a margin.
            min_disparity: -16.0,
            max_disparity: 2.0 * (dmax + 16.0),
            threads,
            ..DisparityParams::default()
        };
        let rt = Runtime::start(&NnConfig {
            intra_threads: threads,
            ..NnConfig::default()
        })
        .map_err(|e| e.to_string())?;
        // Each method with its settings and its network's scale (1 for the classic search).
        let mut methods: Vec<(Box<dyn DisparityMethod>, DisparityParams, usize)> = vec![
            (Box::new(ClassicDisparity), params.clone(), 1),
            // The networks' per-frame anchor alone: the classic search stopped at 1/8.
            (
                Box::new(ClassicDisparity),
                DisparityParams {
                    finest_level: 3,
                    finest_passes: 1,
                    ..params.clone()
                },
                1,
            ),
        ];
        for (refine, scale) in [(false, 2), (true, 2), (true, 4)] {
            let net = DisparityNet::new(&rt, NetKind::StereoNet)
                .map_err(|e| e.to_string())?
                .with_refinement(refine);
            methods.push((
                Box::new(NetDisparity::new(net, scale).map_err(|e| e.to_string())?),
                params.clone(),
                scale,
            ));
        }
        for (m, params, scale) in &mut methods {
            let anchor = params.finest_level == 3;
            if only.is_some_and(|o| o != m.name() || anchor) {
                continue;
            }
            let mut times = Vec::new();
            let mut last = None;
            for _ in 0..frames {
                let t = Instant::now();
                let field = m.estimate(&left, &right, params)?;
                times.push(t.elapsed().as_secs_f64() * 1e3);
                last = Some(field);
            }
            let field = last.expect("frames >= 1");
            let d = &field.disparity;
            if anchor {
                let mut warm = times[1.min(times.len() - 1)..].to_vec();
                println!(
                    "| (the networks' anchor: classic to 1/8) | {threads} | {:.0} | {:.0} | | | |",
                    times[0],
                    median(&mut warm)
                );
                continue;
            }
            if (d.width, d.height) != (w, h) {
                return Err(format!("{} gave {}x{}, not {w}x{h}", m.name(), d.width, d.height));
            }
            let (mut sum, mut n, mut known) = (0.0, 0usize, 0usize);
            for (e, t) in d.data.iter().zip(&truth) {
                if t.is_finite() {
                    known += 1;
                    if e.is_finite() {
                        sum += (0.5 * e - t).abs() as f64;
                        n += 1;
                    }
                }
            }
            let first = times[0];
            let mut warm = times[1.min(times.len() - 1)..].to_vec();
            let (lo, hi) = (
                warm.iter().copied().fold(f64::INFINITY, f64::min),
                warm.iter().copied().fold(0.0, f64::max),
            );
            let label = match *scale {
                1 => m.name().to_string(),
                s => format!("{} (network at {}x{})", m.name(), 2 * w / s, 2 * h / s),
            };
            println!(
                "| {label} | {threads} | {first:.0} | {:.0} | {lo:.0}-{hi:.0} | {:.2} | {:.1} |",
                median(&mut warm),
                sum / n.max(1) as f64,
                100.0 * n as f64 / known.max(1) as f64
            );
        }
    }
    Ok(())
}
