//! The simulator process killed and started again mid-stream (same port, same scene and seed):
//! both cameras vanish from the USB/IP server and come back with the same serials; the edge
//! reconnects each, arms the NIR camera again, restarts the VIS camera, and the acquisition still
//! delivers frames 0..N bit-exact with `hil-sim render`.

mod common;
use common::{assert_raw_frames, bin_dir, edge, simulator, KillOnDrop};

use std::io::BufRead as _;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// `hil-sim serve` on `port`, once it listens.
fn serve(port: u16, seed: u64) -> KillOnDrop {
    let sim = bin_dir().join(format!("hil-sim{}", std::env::consts::EXE_SUFFIX));
    assert!(
        sim.exists(),
        "{} is missing: `cargo build -p hil-sim` first",
        sim.display()
    );
    let mut child = Command::new(&sim)
        .args([
            "serve",
            "--listen",
            &format!("127.0.0.1:{port}"),
            "--scene",
            "colorchecker",
            "--seed",
        ])
        .arg(seed.to_string())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    assert!(line.starts_with("hil-sim serve: listening on "), "{line:?}");
    KillOnDrop(child)
}

#[test]
fn simulator_killed_and_restarted_mid_stream() {
    let seed = 77;
    let frames = 4u64;
    // A free port: bind, read, release (the server binds it again at once).
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let first = serve(port, seed);
    let out = specfuse_e2e::WorkDir::new(Path::new(env!("CARGO_TARGET_TMPDIR")).join("acquire_sim_restart"));
    let restarted = std::thread::scope(|s| {
        let watcher = s.spawn(|| {
            // Kill the simulator once frame 0 is written, start a new one 0.5 s later.
            let f0 = out.join("frame_000000").join("nir_raw.pgm");
            let t0 = Instant::now();
            while !f0.exists() && t0.elapsed() < Duration::from_secs(60) {
                std::thread::sleep(Duration::from_millis(5));
            }
            drop(first);
            std::thread::sleep(Duration::from_millis(500));
            serve(port, seed)
        });
        edge(&[
            "acquire",
            "--source",
            &format!("usbip://127.0.0.1:{port}"),
            "--frames",
            &frames.to_string(),
            "--out",
            out.to_str().unwrap(),
            "--timeout-s",
            "30",
        ]);
        watcher.join().unwrap()
    });
    drop(restarted);
    let stats: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("stats.json")).unwrap()).unwrap();
    for cam in ["vis", "nir"] {
        assert_eq!(stats[cam]["counters"]["reconnects"], 1, "{cam}: {stats:#}");
    }
    let pairs = stats["pairs"].as_array().unwrap();
    assert_eq!(pairs.len() as u64, frames, "{stats:#}");
    let reference = simulator(seed);
    for k in 0..frames {
        assert_raw_frames(&out, k, |c| reference.raw_frame(c, k));
    }
}
