//! Diagnostics: compares the edge's disparity field with the simulator's truth, per
//! level-grid pixel (`x y d_true d_fit d_raw confidence` lines) and as summary statistics.
//!
//! `cargo run -p hil-sim --example disp_debug -- SCENE [OUT.txt]`
use std::io::Write;

use hil_sim::{data, render::Simulator, scene::Scene};
use specfuse_core::pipeline::{Camera, Pipeline, PipelineConfig};

fn main() -> anyhow::Result<()> {
    let name = std::env::args().nth(1).unwrap_or("colorchecker".into());
    let data = data::locate(None)?;
    let sim = Simulator::new(&Scene::resolve(&name)?, &data)?;
    let refs = sim.pipeline_references();
    let rig = sim.calibration();
    let mut p = Pipeline::new(
        sim.vis.cal.clone(),
        sim.nir.cal.clone(),
        rig.clone(),
        refs,
        PipelineConfig::default(),
    )?;
    let f = p.process(&sim.raw_frame(Camera::Vis, 0).data, &sim.raw_frame(Camera::Nir, 0).data)?;
    let gt = sim.ground_truth(0);
    let rect = p.rectification().clone();
    let field = &f.disparity;
    let (lw, lh) = (field.disparity.width, field.disparity.height);
    let s = (1usize << field.level) as f64;
    // Truth on the level grid: rect NIR (u, v) -> raw NIR -> gt flow -> VIS rect.
    let out_path = std::env::args()
        .nth(2)
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| std::env::temp_dir().join("disp_debug.txt"));
    let mut out = std::fs::File::create(&out_path)?;
    let (w, _h) = (gt.width, gt.height);
    let mut errs_fit = vec![];
    let mut errs_raw = vec![];
    for ly in (0..lh).step_by(1) {
        for lx in (0..lw).step_by(1) {
            let (u, v) = ((lx as f64 + 0.5) * s - 0.5, (ly as f64 + 0.5) * s - 0.5);
            let Some(raw) = rect.nir_raw_from_nir_rect(&rig.nir, u, v) else {
                continue;
            };
            let (x, y) = (raw.x.round() as i64, raw.y.round() as i64);
            if x < 0 || y < 0 || x >= w as i64 || y >= gt.height as i64 {
                continue;
            }
            let i = y as usize * w + x as usize;
            if gt.flow[3 * i + 2] < 0.5 {
                continue;
            }
            // truth disparity via exact raw coords: use the gt depth along the ray of (u, v).
            let ray = rig.nir.ray(raw.x, raw.y);
            let pn = ray * gt.depth_m[i] as f64;
            let r = rig.stereo.rotation();
            let t = rig.stereo.translation();
            let pv = r.transpose() * (pn - t);
            let vr = rect.rect_from_vis * pv;
            let ul = rect.f * vr.x / vr.z + rect.cx_vis;
            let d_true = ul - u;
            let d_fit = field.disparity.data[ly * lw + lx] as f64;
            let d_raw = field.matches.data[ly * lw + lx] as f64;
            let c = field.confidence.data[ly * lw + lx];
            writeln!(out, "{lx} {ly} {d_true:.3} {d_fit:.3} {d_raw:.3} {c:.3}")?;
            errs_fit.push((d_fit - d_true).abs());
            if d_raw.is_finite() {
                errs_raw.push(((d_raw - d_true).abs(), c));
            }
        }
    }
    errs_fit.sort_by(f64::total_cmp);
    let med = |v: &Vec<f64>| v[v.len() / 2];
    println!(
        "fit: n {} median {:.3} mean {:.3}",
        errs_fit.len(),
        med(&errs_fit),
        errs_fit.iter().sum::<f64>() / errs_fit.len() as f64
    );
    for thr in [0.0f32, 0.25, 0.5, 0.75] {
        let mut e: Vec<f64> = errs_raw.iter().filter(|(_, c)| *c > thr).map(|(e, _)| *e).collect();
        e.sort_by(f64::total_cmp);
        if !e.is_empty() {
            println!(
                "raw conf>{thr}: n {} median {:.3} p90 {:.3}",
                e.len(),
                med(&e),
                e[e.len() * 9 / 10]
            );
        }
    }
    Ok(())
}
