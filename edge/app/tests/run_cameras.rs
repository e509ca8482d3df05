//! `specfuse-edge run` on USB3 Vision cameras: a separate `hil-sim serve` process (tissue, 2 blocks
//! per acquisition), the edge acquiring over USB/IP with `--rig` from `hil-sim render --frames 0`,
//! and `specfuse-host record` on the stream. The acquisition is bit-exact with `hil-sim render`, so
//! the recorded frames equal `specfuse-edge process` of `hil-sim render --frames 2` of the same scene
//! and seed: masks and depth exactly, the cube after the stream's u16 quantisation exactly, and the
//! frame ids and timestamps are the cameras' block ids and leader timestamps.
//!
//! Needs the workspace's `hil-sim` and `specfuse-host` binaries (`$SPECFUSE_BIN_DIR` or the test's
//! profile folder): `cargo build -p hil-sim --bin hil-sim -p specfuse-host`.

mod common;
use common::edge;

use std::io::{BufRead as _, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use specfuse_proto::files::{read_envi, read_pfm, read_pgm};
use specfuse_proto::{dequantize_reflectance, quantize_reflectance, DEFAULT_SCALE};

const SCENE: &str = "tissue";
const SEED: u64 = 77;
const FRAMES: u64 = 2;

/// The workspace's binaries: `$SPECFUSE_BIN_DIR`, else the profile folder the tests run from.
fn bin(name: &str) -> PathBuf {
    let dir = match std::env::var_os("SPECFUSE_BIN_DIR") {
        Some(d) => PathBuf::from(d),
        None => {
            let exe = std::env::current_exe().unwrap();
            exe.parent().and_then(Path::parent).unwrap().to_path_buf()
        }
    };
    let p = dir.join(format!("{name}{}", std::env::consts::EXE_SUFFIX));
    assert!(
        p.exists(),
        "{} is missing: build it first with `cargo build -p hil-sim --bin hil-sim -p specfuse-host` \
         (`cargo xtask ci` builds every binary)",
        p.display()
    );
    p
}

/// A child process, killed however the test ends; its output collected on threads.
struct Child {
    child: std::process::Child,
    what: &'static str,
    out: Arc<Mutex<String>>,
}

impl Child {
    /// Starts `cmd` with stdout and stderr piped; returns once a stdout line starts with `prefix`
    /// (and the rest of that line), or at once for an empty prefix.
    fn spawn(what: &'static str, cmd: &mut Command, prefix: &str) -> (Self, String) {
        let mut child = cmd
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("starting {what}: {e}"));
        let out = Arc::new(Mutex::new(String::new()));
        let mut stdout = BufReader::new(child.stdout.take().unwrap());
        let mut stderr = child.stderr.take().unwrap();
        let o = Arc::clone(&out);
        std::thread::spawn(move || {
            let mut s = String::new();
            let _ = stderr.read_to_string(&mut s);
            o.lock().unwrap().push_str(&s);
        });
        let mut rest = String::new();
        if !prefix.is_empty() {
            loop {
                let mut line = String::new();
                if stdout.read_line(&mut line).unwrap_or(0) == 0 {
                    let _ = child.wait();
                    panic!("{what} ended before printing {prefix:?}:\n{}", out.lock().unwrap());
                }
                out.lock().unwrap().push_str(&line);
                if let Some(r) = line.strip_prefix(prefix) {
                    rest = r.trim().to_string();
                    break;
                }
            }
        }
        let o = Arc::clone(&out);
        std::thread::spawn(move || {
            for l in stdout.lines().map_while(Result::ok) {
                let mut o = o.lock().unwrap();
                o.push_str(&l);
                o.push('\n');
            }
        });
        (Self { child, what, out }, rest)
    }

    /// Waits until it exits (killing it after `deadline`); panics with its output unless it succeeded.
    /// Returns its output.
    fn wait_ok(mut self, deadline: Instant) -> String {
        let status = loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                break s;
            }
            if Instant::now() > deadline {
                let _ = self.child.kill();
                panic!("{} did not finish in time:\n{}", self.what, self.out.lock().unwrap());
            }
            std::thread::sleep(Duration::from_millis(50));
        };
        // The reader threads end with the pipes.
        std::thread::sleep(Duration::from_millis(100));
        let out = self.out.lock().unwrap().clone();
        assert!(status.success(), "{} failed ({status}):\n{out}", self.what);
        out
    }
}

impl Drop for Child {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn envi_cube(path: &Path) -> Vec<f32> {
    read_envi(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())).1
}

#[test]
fn run_over_usbip_streams_what_process_computes() {
    let t0 = Instant::now();
    let deadline = t0 + Duration::from_secs(300);
    let work = specfuse_e2e::WorkDir::new(Path::new(env!("CARGO_TARGET_TMPDIR")).join("run_cameras"));
    let (sim, host) = (bin("hil-sim"), bin("specfuse-host"));
    let seed = SEED.to_string();
    let render = |frames: u64, out: &Path| {
        let mut c = Command::new(&sim);
        c.args([
            "render",
            "--scene",
            SCENE,
            "--seed",
            &seed,
            "--frames",
            &frames.to_string(),
            "--out",
        ])
        .arg(out);
        c
    };

    // The rig's run files, then the reference render in the background (it overlaps the live run).
    let rig = work.join("rig");
    let st = render(0, &rig).status().unwrap();
    assert!(st.success(), "hil-sim render --frames 0 failed");
    let reference = work.join("render");
    let (render_child, _) = Child::spawn("hil-sim render", &mut render(FRAMES, &reference), "");

    let (serve, addr) = Child::spawn(
        "hil-sim serve",
        Command::new(&sim)
            .args(["serve", "--listen", "127.0.0.1:0", "--scene", SCENE, "--seed", &seed])
            .args(["--frames-per-acquisition", &FRAMES.to_string()]),
        "hil-sim serve: listening on ",
    );
    let addr = addr.split_whitespace().next().unwrap().to_string();
    let (live, listen) = Child::spawn(
        "specfuse-edge run",
        Command::new(env!("CARGO_BIN_EXE_specfuse-edge"))
            .args(["run", "--source", &format!("usbip://{addr}"), "--rig"])
            .arg(&rig)
            .args([
                "--frames",
                &FRAMES.to_string(),
                "--listen",
                "127.0.0.1:0",
                "--timeout-s",
                "120",
            ]),
        "specfuse-edge: listening on ",
    );
    let rec = work.join("rec");
    let (recorder, _) = Child::spawn(
        "specfuse-host record",
        Command::new(&host)
            .args(["record", "--connect", &listen, "--timeout-s", "240", "--out"])
            .arg(&rec),
        "",
    );
    let host_out = recorder.wait_ok(deadline);
    let edge_out = live.wait_ok(deadline);
    drop(serve);
    eprintln!("live run done after {:.1} s", t0.elapsed().as_secs_f64());
    assert!(
        host_out.contains(&format!(
            "edge stats: {FRAMES} frames sent, 0 dropped, 0 pairing failures"
        )),
        "{host_out}\n{edge_out}"
    );
    assert!(host_out.contains("stream ended"), "{host_out}");
    assert!(host_out.contains("USB3 Vision cameras at usbip://"), "{host_out}");
    assert!(edge_out.contains(&format!("cameras: {FRAMES} pair(s)")), "{edge_out}");

    render_child.wait_ok(deadline);
    let processed = work.join("process");
    edge(&[
        "process",
        "--input",
        reference.to_str().unwrap(),
        "--out",
        processed.to_str().unwrap(),
    ]);
    let mut last_vis_ts = None;
    for k in 0..FRAMES {
        let file = |dir: &Path, suffix: &str| dir.join(format!("frame_{k:06}{suffix}"));
        let mask = read_pgm(&file(&rec, "_mask.pgm")).unwrap();
        assert!(
            mask.data == read_pgm(&file(&processed, "_mask.pgm")).unwrap().data,
            "frame {k}: masks differ"
        );
        assert!(mask.data.iter().any(|&m| m != 0), "frame {k}: nothing valid");
        let depth = read_pfm(&file(&rec, "_depth.pfm")).unwrap();
        let want = read_pfm(&file(&processed, "_depth.pfm")).unwrap();
        assert!(
            depth
                .data
                .iter()
                .zip(&want.data)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "frame {k}: depth differs"
        );
        // The stream carries the cube as u16 at DEFAULT_SCALE; the host writes it back as f32.
        let got = envi_cube(&file(&rec, ".hdr"));
        let exact = envi_cube(&file(&processed, ".hdr"));
        assert_eq!(got.len(), exact.len(), "frame {k}: cube sizes");
        let mut q = vec![0u16; exact.len()];
        quantize_reflectance(&exact, DEFAULT_SCALE, &mut q);
        let mut want = vec![0f32; exact.len()];
        dequantize_reflectance(&q, DEFAULT_SCALE, &mut want);
        let differ = got
            .iter()
            .zip(&want)
            .filter(|(a, b)| a.to_bits() != b.to_bits() && !(a.is_nan() && b.is_nan()))
            .count();
        assert_eq!(differ, 0, "frame {k}: {differ} cube samples differ from process's");
        // Frame ids are the block ids (k + 1), timestamps the cameras': hil-sim's default clocks are
        // VIS 0 + 12 ppm and NIR 3600 s - 30 ppm of its world clock, and the NIR frame starts 15 us
        // (jitter 2 us) after the VIS strobe.
        let hdr = std::fs::read_to_string(file(&rec, ".hdr")).unwrap();
        let (vis_id, vis_ts, nir_id, nir_ts) = frame_ids(&hdr).unwrap_or_else(|| panic!("frame {k}: no ids in\n{hdr}"));
        assert_eq!((vis_id, nir_id), (k + 1, k + 1), "frame {k}: {hdr}");
        let world = vis_ts as f64 / (1.0 + 12e-6);
        let want_nir = 3_600e9 + (world + 15_000.0) * (1.0 - 30e-6);
        assert!(
            (nir_ts as f64 - want_nir).abs() < 12_000.0,
            "frame {k}: NIR at {nir_ts} ns, the trigger model says {want_nir:.0}"
        );
        if let Some(prev) = last_vis_ts.replace(vis_ts) {
            assert!(
                vis_ts >= prev + 33_000_000,
                "frame {k}: VIS {vis_ts} ns only {} ns after the last",
                vis_ts - prev
            );
        }
        let ids = format!("VIS frame {vis_id} at {vis_ts} ns");
        assert!(hdr.contains(&ids), "frame {k}: {ids:?} not in\n{hdr}");
    }
    assert!(!file_exists(&rec, FRAMES), "more frames than asked for");
    eprintln!("done after {:.1} s", t0.elapsed().as_secs_f64());
}

fn file_exists(dir: &Path, k: u64) -> bool {
    dir.join(format!("frame_{k:06}.hdr")).exists()
}

/// (VIS frame id, VIS ns, NIR frame id, NIR ns) from a recording header's
/// "VIS frame A at T ns; NIR frame B at U ns".
fn frame_ids(hdr: &str) -> Option<(u64, u64, u64, u64)> {
    let at = hdr.find("VIS frame ")?;
    let w: Vec<&str> = hdr[at..].split_whitespace().take(11).collect();
    let n = |i: usize| w.get(i)?.trim_end_matches(';').parse().ok();
    Some((n(2)?, n(4)?, n(8)?, n(10)?))
}
