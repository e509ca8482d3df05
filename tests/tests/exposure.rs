//! Exposure through the whole camera path: `specfuse-edge acquire --exposure-us 5000` sets the
//! emulated cameras' ExposureTime (hil-sim renders half the signal), writes it into every frame's
//! sidecar, and `specfuse-edge process` scales the 10 ms white reference by it, so the fused
//! reflectance still matches the ground truth, as at the nominal exposure.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use specfuse_e2e::{bin, run_ok as ok, score_frame, TOLERANCES};

struct Kill(Child);

impl Drop for Kill {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// `hil-sim serve` on a free port; its address.
fn serve(scene: &str) -> (Kill, String) {
    let mut child = Command::new(bin("hil-sim"))
        .args(["serve", "--listen", "127.0.0.1:0", "--scene", scene])
        .stdout(Stdio::piped())
        .spawn()
        .expect("start hil-sim serve");
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let addr = loop {
        let line = lines.next().expect("hil-sim serve exited").unwrap();
        if let Some(rest) = line.strip_prefix("hil-sim serve: listening on ") {
            break rest.split_whitespace().next().unwrap().to_string();
        }
    };
    (Kill(child), addr)
}

fn acquire_and_process(w: &Path, addr: &str, run_files: &Path, exposure_us: &str) -> (PathBuf, String) {
    let acq = w.join(format!("acq_{exposure_us}"));
    ok(
        Command::new(bin("specfuse-edge"))
            .args([
                "acquire",
                "--source",
                &format!("usbip://{addr}"),
                "--frames",
                "1",
                "--exposure-us",
                exposure_us,
                // A tissue frame takes the emulator 10-45 s to render on a loaded 2-core
                // host: the default 30 s stall timeout is for live cameras, not this.
                "--timeout-s",
                "300",
            ])
            .arg("--run-files")
            .arg(run_files)
            .arg("--out")
            .arg(&acq),
        "specfuse-edge acquire",
    );
    let fused = w.join(format!("fused_{exposure_us}"));
    let log = ok(
        Command::new(bin("specfuse-edge"))
            .arg("process")
            .arg("--input")
            .arg(&acq)
            .arg("--out")
            .arg(&fused),
        "specfuse-edge process",
    );
    (fused, log)
}

#[test]
fn a_shorter_exposure_is_scaled_out_of_the_reflectance() {
    let w = specfuse_e2e::WorkDir::new(Path::new(env!("CARGO_TARGET_TMPDIR")).join("exposure"));
    let truth = w.join("truth");
    ok(
        Command::new(bin("hil-sim"))
            .args(["render", "--scene", "tissue", "--frames", "1", "--out"])
            .arg(&truth),
        "hil-sim render",
    );
    let (_server, addr) = serve("tissue");
    let (nominal, _) = acquire_and_process(&w, &addr, &truth, "10000");
    let (short, log) = acquire_and_process(&w, &addr, &truth, "5000");
    let meta = std::fs::read_to_string(w.join("acq_5000/frame_000000/vis_raw.toml")).unwrap();
    assert!(meta.contains("exposure_us = 5000.0"), "{meta}");
    // The references were taken at 10 ms: process says so.
    assert!(log.contains("exposure 5000 us vs 10000 us"), "{log}");
    let a = score_frame(&truth, &nominal, 0).unwrap();
    let b = score_frame(&truth, &short, 0).unwrap();
    println!("tissue at 10 ms: {a}");
    println!("tissue at 5 ms:  {b}");
    assert!(b.misses(&TOLERANCES).is_empty(), "{b}: {:?}", b.misses(&TOLERANCES));
    // Half the signal: more shot noise relative to it, but no bias.
    assert!(b.rmse < 1.5 * a.rmse + 0.005, "{b} vs {a}");
}
