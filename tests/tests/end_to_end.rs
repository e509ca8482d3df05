//! The edge (`specfuse-edge run`, in-process simulated cameras) and the host
//! (`specfuse-host record`) as real processes on loopback; the host's recording is scored
//! against `hil-sim render` ground truth of the same scene and seed.

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use specfuse_e2e::{bin, bin_dir, score_frame, spawn_live_edge, WorkDir, TOLERANCES};

const FRAMES: u64 = 2;

/// Kept after the test: `cargo xtask ci` scores these recordings with the Python tools.
fn work_dir(name: &str) -> WorkDir {
    WorkDir::kept(bin_dir().join("e2e").join(name))
}

/// Waits for a child with a deadline; kills it when the deadline passes.
fn wait(child: &mut std::process::Child, what: &str, deadline: Instant) -> std::process::ExitStatus {
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("{what} did not finish in time");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn run_scene(scene: &str) {
    let work = work_dir(scene);
    let deadline = Instant::now() + Duration::from_secs(600);
    let (mut edge, addr) = spawn_live_edge(&bin("specfuse-edge"), scene, FRAMES, |_| {}).expect("start specfuse-edge");
    let host_out = work.join("host");
    let mut host = Command::new(bin("specfuse-host"))
        .args(["record", "--connect", &addr, "--out"])
        .arg(&host_out)
        .args(["--frames", &FRAMES.to_string(), "--timeout-s", "300"])
        .spawn()
        .expect("start specfuse-host");
    assert!(wait(&mut host, "specfuse-host", deadline).success(), "host failed");
    assert!(wait(&mut edge, "specfuse-edge", deadline).success(), "edge failed");
    let truth = work.join("truth");
    let st = Command::new(bin("hil-sim"))
        .args(["render", "--scene", scene, "--frames", &FRAMES.to_string(), "--out"])
        .arg(&truth)
        .status()
        .expect("run hil-sim");
    assert!(st.success(), "hil-sim render failed");
    let mut failures = Vec::new();
    for k in 0..FRAMES {
        let s = score_frame(&truth, &host_out, k).expect("read recording and ground truth");
        println!("e2e {scene} frame {k}: {s}");
        for m in s.misses(&TOLERANCES) {
            failures.push(format!("{scene} frame {k}: {m}"));
        }
        for f in ["_rgb.png", "_depth.png"] {
            let p = host_out.join(format!("frame_{k:06}{f}"));
            assert!(png_ok(&p), "{} is not a PNG", p.display());
        }
    }
    assert!(failures.is_empty(), "tolerances missed:\n{}", failures.join("\n"));
}

fn png_ok(p: &Path) -> bool {
    std::fs::read(p)
        .map(|b| b.starts_with(b"\x89PNG\r\n\x1a\n"))
        .unwrap_or(false)
}

#[test]
fn colorchecker_edge_to_host_matches_ground_truth() {
    run_scene("colorchecker");
}

#[test]
fn tissue_edge_to_host_matches_ground_truth() {
    run_scene("tissue");
}
