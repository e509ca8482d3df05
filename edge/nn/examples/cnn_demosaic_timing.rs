//! Full-frame CNN demosaicing time per call, after the warm-up the pipeline does: both
//! models on a VIS 2048x1088 and a NIR 2045x1085 mosaic, one after the other with N
//! intra-op threads each, or side by side (`par`) as the pipeline runs them.
//!
//! `cargo run --release -p specfuse-nn --example cnn_demosaic_timing -- 2` (sequential, 2
//! threads each) and `-- 1 par` (side by side, 1 thread each). Needs ONNX Runtime
//! (`cargo xtask setup`).

use specfuse_core::image::Cube;
use specfuse_nn::demosaic::CnnDemosaicer;
use specfuse_nn::runtime::{NnConfig, Runtime};
use std::time::Instant;

fn main() {
    let threads: usize = std::env::args().nth(1).map(|s| s.parse().unwrap()).unwrap_or(2);
    let parallel = std::env::args().nth(2).is_some();
    let rt = Runtime::start(&NnConfig {
        intra_threads: threads,
        ..NnConfig::default()
    })
    .unwrap();
    let dir = rt.models_dir().unwrap();
    let mut jobs = vec![];
    for (name, n, w, h) in [("demosaic_vis16", 4, 2048, 1088), ("demosaic_nir25", 5, 2045, 1085)] {
        let mut d = CnnDemosaicer::load(&rt, name, &dir.join(name).join("model.onnx"), n).unwrap();
        d.warm_up(w, h).unwrap();
        let src: Vec<f32> = (0..w * h).map(|i| ((i * 7919) % 1000) as f32 / 1000.0).collect();
        // The guide's share of a call: the edge-sensitive PPI on one core.
        let mut ppi = vec![0f32; w * h];
        let t = Instant::now();
        specfuse_core::demosaic::Demosaicer::default().ppi(&src, w, h, n, n, true, &mut ppi);
        println!("{name}: edge-sensitive PPI {:.0} ms", t.elapsed().as_secs_f64() * 1e3);
        jobs.push((name, d, src, Cube::new(w, h, n * n), w, h));
    }
    for _ in 0..4 {
        let t0 = Instant::now();
        if parallel {
            std::thread::scope(|s| {
                for (name, d, src, cube, w, h) in jobs.iter_mut() {
                    s.spawn(move || {
                        let t = Instant::now();
                        d.run(src, *w, *h, cube).unwrap();
                        print!("{name} {:.0} ms  ", t.elapsed().as_secs_f64() * 1e3);
                    });
                }
            });
        } else {
            for (name, d, src, cube, w, h) in jobs.iter_mut() {
                let t = Instant::now();
                d.run(src, *w, *h, cube).unwrap();
                print!("{name} {:.0} ms  ", t.elapsed().as_secs_f64() * 1e3);
            }
        }
        println!(
            "pair {:.0} ms (threads {threads}, parallel {parallel})",
            t0.elapsed().as_secs_f64() * 1e3
        );
    }
}
