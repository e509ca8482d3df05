//! The pipeline with its networks (`specfuse-edge process --demosaic cnn --disparity
//! stereonet`, ONNX Runtime from the setup cache) on `hil-sim render` frames, scored
//! against the simulator's ground truth with the same tolerances as the classic path.
//! Frame 0 starts the disparity network from the classic coarse levels, frame 1 from
//! frame 0's field (warm start). (The ColorChecker scene, whose large flat patches the
//! network was not trained to bridge, is not within these tolerances with stereonet yet:
//! README, Networks.)

use std::process::Command;

use specfuse_e2e::{bin, bin_dir, score_frame, TOLERANCES};

const FRAMES: u64 = 2;

fn run_scene(scene: &str, methods: &[&str]) {
    let work = bin_dir().join("e2e-nn").join(format!("{scene}-{}", methods.join("-")));
    let _ = std::fs::remove_dir_all(&work);
    let truth = work.join("truth");
    let st = Command::new(bin("hil-sim"))
        .args(["render", "--scene", scene, "--frames", &FRAMES.to_string(), "--out"])
        .arg(&truth)
        .status()
        .expect("run hil-sim");
    assert!(st.success(), "hil-sim render failed");
    let out = work.join("out");
    let o = Command::new(bin("specfuse-edge"))
        .arg("process")
        .arg("--input")
        .arg(&truth)
        .arg("--out")
        .arg(&out)
        .args(methods)
        .output()
        .expect("run specfuse-edge process");
    let log = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.success(), "specfuse-edge process {methods:?} failed:\n{log}");
    // The start-up log names the runtime and its execution provider.
    assert!(
        log.contains("ONNX Runtime 1.") && log.contains("execution provider CPU"),
        "{log}"
    );
    let mut failures = Vec::new();
    for k in 0..FRAMES {
        let s = score_frame(&truth, &out, k).expect("read results and ground truth");
        println!("networks {scene} {methods:?} frame {k}: {s}");
        for m in s.misses(&TOLERANCES) {
            failures.push(format!("{scene} frame {k}: {m}"));
        }
    }
    assert!(failures.is_empty(), "tolerances missed:\n{}", failures.join("\n"));
}

#[test]
fn tissue_with_cnn_demosaicing_and_stereonet_matches_ground_truth() {
    run_scene("tissue", &["--demosaic", "cnn", "--disparity", "stereonet"]);
}
