//! The disparity search at the pipeline's working size (1024x544, the level the pipeline's
//! search ends at and the networks run at), one thread: the whole classic coarse-to-fine
//! search over a working range, and the refinement of a dense estimate
//! (`refine_disparity` with `DisparityParams::refinement`, as the `stereonet` method runs it
//! after the network), side by side in one run; the refinement also on two threads
//! (`DisparityParams::threads`, as a network with two intra-op threads runs it).
//!
//! `cargo bench -p specfuse-core --bench disparity -- --warm-up-time 1 --measurement-time 5`

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion, SamplingMode};
use specfuse_core::disparity::{disparity_coarse_to_fine, refine_disparity, DisparityField, DisparityParams};
use specfuse_core::image::{noise_texture, value_noise, Plane};

fn bench(c: &mut Criterion) {
    let (w, h) = (1024usize, 544usize);
    // A slanted plane d = a + b x_nir + c y, so x_nir = (x_vis - a - c y) / (1 + b); the VIS
    // view sees the texture with another gain and offset, inverted.
    let (a, b, cy) = (60.0, 0.03, -0.02);
    let truth = |x: f64, y: f64| a + b * x + cy * y;
    let mut nir = Plane::new(w, h);
    let mut vis = Plane::new(w, h);
    for (i, (n, v)) in nir.data.iter_mut().zip(vis.data.iter_mut()).enumerate() {
        let (xf, yf) = ((i % w) as f64, (i / w) as f64);
        *n = noise_texture(xf, yf);
        *v = 0.9 - 1.7 * noise_texture((xf - a - cy * yf) / (1.0 + b), yf);
    }
    let p = DisparityParams {
        min_disparity: -20.0,
        max_disparity: 200.0,
        coarsest_level: 4,
        finest_level: 0,
        ..Default::default()
    };
    // A network-like estimate on a quarter-resolution grid: the plane plus up to +-1.5 px of
    // value noise (an error that varies over tens of pixels).
    let (lw, lh) = (w / 4, h / 4);
    let coarse = Plane {
        width: lw,
        height: lh,
        data: (0..lw * lh)
            .map(|k| {
                let (x, y) = (4.0 * (k % lw) as f64 + 1.5, 4.0 * (k / lw) as f64 + 1.5);
                (truth(x, y) + 3.0 * (value_noise(x, y, 40.0, 4) - 0.5)) as f32
            })
            .collect(),
    };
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
    let r2 = DisparityParams { threads: 2, ..r };
    g.bench_function("refine a dense estimate, 2 threads", |b| {
        b.iter(|| black_box(refine_disparity(black_box(&nir), black_box(&vis), &prior, &r2)))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
