//! The disparity search at the pipeline's working size (1024x544, the level the pipeline's
//! search ends at and the networks run at), one thread: the whole classic coarse-to-fine
//! search over a working range, and the refinement of a dense estimate
//! (`refine_disparity` with `DisparityParams::refinement`, as `stereonet-refined` runs it
//! after the network), side by side in one run.
//!
//! `cargo bench -p specfuse-core --bench disparity -- --warm-up-time 1 --measurement-time 5`

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion, SamplingMode};
use specfuse_core::disparity::{disparity_coarse_to_fine, refine_disparity, DisparityField, DisparityParams};
use specfuse_core::image::Plane;

/// Texture at several scales, sampled at continuous coordinates.
fn texture(x: f64, y: f64) -> f32 {
    let v = (x * 0.071).sin() * (y * 0.053).cos()
        + 0.6 * (x * 0.23 + y * 0.11).sin()
        + 0.4 * (x * 0.017 - y * 0.19).cos()
        + 0.3 * ((x * 0.41).sin() * (y * 0.37).sin());
    (0.5 + 0.2 * v) as f32
}

fn bench(c: &mut Criterion) {
    let (w, h) = (1024usize, 544usize);
    let truth = |x: f64, y: f64| 60.0 + 0.03 * x - 0.02 * y;
    let mut nir = Plane::new(w, h);
    let mut vis = Plane::new(w, h);
    for y in 0..h {
        for x in 0..w {
            let (xf, yf) = (x as f64, y as f64);
            nir.data[y * w + x] = texture(xf, yf);
            let mut xn = xf;
            for _ in 0..20 {
                xn = xf - truth(xn, yf);
            }
            vis.data[y * w + x] = 0.9 - 1.7 * texture(xn, yf);
        }
    }
    let p = DisparityParams {
        min_disparity: -20.0,
        max_disparity: 200.0,
        coarsest_level: 4,
        finest_level: 0,
        ..Default::default()
    };
    // A network-like estimate: a quarter-resolution grid off by up to 3 px.
    let (lw, lh) = (w / 4, h / 4);
    let mut coarse = Plane::new(lw, lh);
    for j in 0..lh {
        for i in 0..lw {
            let (x, y) = (4.0 * i as f64 + 1.5, 4.0 * j as f64 + 1.5);
            coarse.data[j * lw + i] = (truth(x, y) + 3.0 * (x * 0.03).sin() * (y * 0.05).cos()) as f32;
        }
    }
    let prior = DisparityField::dense(2, coarse);
    let mut g = c.benchmark_group("disparity-1024x544");
    g.sample_size(10).sampling_mode(SamplingMode::Flat);
    g.bench_function("classic coarse-to-fine", |b| {
        b.iter(|| black_box(disparity_coarse_to_fine(black_box(&nir), black_box(&vis), &p)))
    });
    let r = p.refinement();
    g.bench_function("refine a dense estimate", |b| {
        b.iter(|| black_box(refine_disparity(black_box(&nir), black_box(&vis), &prior, &r)))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
