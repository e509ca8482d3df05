//! The pipeline's network disparity method (`NetDisparity`, as `process --disparity
//! stereonet` builds it) on a pair with a known, constant disparity: a textured
//! plane whose other view is the reference shifted by a fractional number of pixels,
//! rendered analytically (no resampling), on views of odd size.
//!
//! Needs ONNX Runtime (see `common::runtime`).

mod common;

use common::runtime;

use specfuse_core::disparity::{ClassicDisparity, DisparityMethod, DisparityParams};
use specfuse_core::image::{noise_texture, Plane};
use specfuse_nn::stereo::{DisparityNet, NetDisparity, NetKind};

/// The rig's convention: `x_other = x_reference + d`, so `other(x) = reference(x - d)`.
/// The other view has another brightness mapping, `tone` of the reference's.
fn pair(w: usize, h: usize, d: f64, tone: impl Fn(f32) -> f32) -> (Plane, Plane) {
    let mut reference = Plane::new(w, h);
    let mut other = Plane::new(w, h);
    for y in 0..h {
        for x in 0..w {
            let (xf, yf) = (x as f64, y as f64);
            reference.data[y * w + x] = noise_texture(xf, yf);
            other.data[y * w + x] = tone(noise_texture(xf - d, yf));
        }
    }
    (reference, other)
}

/// The share of finite values and the median and 90th percentile of |d - truth| away from
/// the borders (the window and the shift's unmatched columns) of a level-1 map.
fn errors(d: &Plane, truth: f64) -> (f64, f64, f64) {
    let mut errors: Vec<f64> = Vec::new();
    for y in 8..d.height - 8 {
        for x in 16..d.width - 8 {
            errors.push((d.data[y * d.width + x] as f64 - truth).abs());
        }
    }
    let known = errors.iter().filter(|e| e.is_finite()).count() as f64 / errors.len() as f64;
    errors.retain(|e| e.is_finite());
    errors.sort_by(f64::total_cmp);
    (known, errors[errors.len() / 2], errors[errors.len() * 9 / 10])
}

const TRUTH: f64 = 13.3;

fn params() -> DisparityParams {
    DisparityParams {
        min_disparity: 0.0,
        max_disparity: 64.0,
        coarsest_level: 4,
        ..DisparityParams::default()
    }
}

/// With one of the paper's tone curves on the other view (`sqrt`, as in the networks'
/// training pairs), the network at 1/2 and at 1/4, refined at the classic search's finest
/// level (1/2) either way, over two frames (a cold start, then the warm start).
#[test]
fn the_refined_network_finds_a_constant_disparity_on_odd_sized_views() {
    let Some(rt) = runtime() else { return };
    let (w, h) = (517, 301);
    let (reference, other) = pair(w, h, TRUTH, f32::sqrt);
    for scale in [2, 4] {
        let net = DisparityNet::new(&rt, NetKind::StereoNet)
            .unwrap()
            .with_refinement(true);
        let mut method = NetDisparity::new(net, scale).unwrap();
        for frame in 0..2 {
            let field = method.estimate(&reference, &other, &params()).unwrap();
            let d = &field.disparity;
            assert_eq!(field.level, 1, "scale {scale} frame {frame}: refined at level 1");
            assert_eq!((d.width, d.height), (w.div_ceil(2), h.div_ceil(2)), "the level-1 grid");
            let (known, median, p90) = errors(d, TRUTH);
            eprintln!("scale {scale} frame {frame}: known {known:.3}, |d - {TRUTH}| median {median:.4}, 90th percentile {p90:.4} px");
            assert!(
                known > 0.99 && median < 0.1 && p90 < 0.3,
                "scale {scale} frame {frame}: known {known:.3}, |d - {TRUTH}| median {median:.3}, 90th percentile {p90:.3} px"
            );
        }
    }
}

/// The networks were trained on increasing tone curves only: with the other view's contrast
/// inverted the network alone is less accurate than with an increasing curve (the model
/// card's limitation), and the refinement, which matches |ZNCC| as the classic search does,
/// restores the sub-pixel result where the network lands within its reach. (The
/// 25-minute stereonet of commit f0079fc failed outright here: 6.1 px refined.)
#[test]
fn inverted_contrast_costs_the_network_accuracy_and_the_refinement_restores_it() {
    let Some(rt) = runtime() else { return };
    let (reference, inverted) = pair(517, 301, TRUTH, |v| 0.9 - 0.8 * v);
    let (_, increasing) = pair(517, 301, TRUTH, f32::sqrt);
    let estimate = |other: &Plane, refine: bool| {
        let net = DisparityNet::new(&rt, NetKind::StereoNet)
            .unwrap()
            .with_refinement(refine);
        let field = NetDisparity::new(net, 2)
            .unwrap()
            .estimate(&reference, other, &params())
            .unwrap();
        errors(&field.disparity, TRUTH)
    };
    let (_, raw_inverted, _) = estimate(&inverted, false);
    let (_, raw_increasing, _) = estimate(&increasing, false);
    let (known, refined, refined_p90) = estimate(&inverted, true);
    let field = ClassicDisparity.estimate(&reference, &inverted, &params()).unwrap();
    let (classic_known, classic_median, classic_p90) = errors(&field.disparity, TRUTH);
    eprintln!(
        "network alone: median {raw_inverted:.3} px inverted, {raw_increasing:.3} px with sqrt; refined, inverted: known {known:.3}, median {refined:.4}, 90th percentile {refined_p90:.4} px; classic, inverted: known {classic_known:.3}, median {classic_median:.4}, 90th percentile {classic_p90:.4} px"
    );
    assert!(
        raw_inverted > raw_increasing,
        "the network alone follows inverted contrast as well as an increasing curve ({raw_inverted:.3} against {raw_increasing:.3} px): update the model card"
    );
    assert!(
        known > 0.99 && refined < 0.1 && refined_p90 < 0.3,
        "refined, inverted: known {known:.3}, median {refined:.3}, 90th percentile {refined_p90:.3} px"
    );
    assert!(
        classic_known > 0.99 && classic_median < 0.1 && classic_p90 < 0.3,
        "classic: known {classic_known:.3}, median {classic_median:.3}, 90th percentile {classic_p90:.3} px"
    );
}
