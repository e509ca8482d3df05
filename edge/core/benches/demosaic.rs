//! Demosaicing at full sensor size (VIS 2048x1088 4x4, NIR 2045x1085 5x5), per method, on
//! one thread and on two (row pieces via `Demosaicer::run_rows`), next to the memory
//! bandwidth bound of the same bytes measured in the same run: `copy-bound` copies the
//! mosaic (f32) into every band of the cube (f32), i.e. it writes exactly the bytes a
//! method writes and reads the mosaic. Throughput is output samples (width x height x
//! bands) per second, so `copy-bound / method` is the ratio to the bound.
//!
//! `cargo bench -p specfuse-core --bench demosaic -- --warm-up-time 1 --measurement-time 3`
//! (criterion's results land in `target/criterion/demosaic-*/`).

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion, SamplingMode, Throughput};
use specfuse_core::demosaic::{split_rows, DemosaicMethod, Demosaicer};
use specfuse_core::image::Cube;

/// A full-size mosaic with texture at several scales (values in [0, 1]).
fn mosaic(w: usize, h: usize) -> Vec<f32> {
    (0..w * h)
        .map(|i| {
            let (x, y) = ((i % w) as f32, (i / w) as f32);
            let v = 0.5 + 0.3 * (x * 0.013).sin() * (y * 0.021).cos() + 0.1 * (x * 0.31 + y * 0.17).sin();
            v + 0.05 * ((i * 7919) % 101) as f32 / 101.0
        })
        .collect()
}

/// `f` on row pieces of `cube` (one per entry of `workers`), each on its own scoped thread.
fn two_threads(
    workers: &mut [Demosaicer; 2],
    cube: &mut Cube,
    f: impl Fn(&mut Demosaicer, &mut specfuse_core::demosaic::CubeRows<'_>) + Sync,
) {
    let pieces = split_rows(cube, 2);
    std::thread::scope(|s| {
        for (d, mut piece) in workers.iter_mut().zip(pieces) {
            let f = &f;
            s.spawn(move || f(d, &mut piece));
        }
    });
}

fn bench(c: &mut Criterion) {
    for (name, w, h, p) in [("vis-4x4", 2048usize, 1088usize, 4usize), ("nir-5x5", 2045, 1085, 5)] {
        let src = mosaic(w, h);
        let bands = p * p;
        let mut cube = Cube::new(w, h, bands);
        let mut one = Demosaicer::default();
        let mut two = [Demosaicer::default(), Demosaicer::default()];
        let mut g = c.benchmark_group(format!("demosaic-{name}"));
        // One call takes 10-300 ms: few, flat samples keep the whole run around two minutes.
        g.sample_size(10).sampling_mode(SamplingMode::Flat);
        g.throughput(Throughput::Elements((w * h * bands) as u64));

        g.bench_function("copy-bound/1t", |b| {
            b.iter(|| {
                for band in cube.data.chunks_exact_mut(w * h) {
                    band.copy_from_slice(black_box(&src));
                }
                black_box(&cube.data);
            })
        });
        g.bench_function("copy-bound/2t", |b| {
            b.iter(|| {
                let src = black_box(&src);
                two_threads(&mut two, &mut cube, |_, piece| {
                    let r = piece.rows.clone();
                    for band in piece.bands.iter_mut() {
                        band.copy_from_slice(&src[r.start * w..r.end * w]);
                    }
                });
                black_box(&cube.data);
            })
        });
        for m in DemosaicMethod::ALL {
            g.bench_function(format!("{m}/1t"), |b| {
                b.iter(|| {
                    one.run(m, black_box(&src), w, h, p, p, &mut cube);
                    black_box(&cube.data);
                })
            });
            if m.splits_rows() {
                g.bench_function(format!("{m}/2t"), |b| {
                    b.iter(|| {
                        let src = black_box(&src);
                        two_threads(&mut two, &mut cube, |d, piece| d.run_rows(m, src, w, h, p, p, piece));
                        black_box(&cube.data);
                    })
                });
            }
        }
        g.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
