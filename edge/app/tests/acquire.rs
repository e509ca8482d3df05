//! `hil-sim serve` (in-process, USB/IP on 127.0.0.1) read by the `specfuse-edge` binary: `cameras list`
//! finds both cameras, and `acquire` of N fault-free frames is bit-exact with `hil-sim render`'s N frames
//! of the same scene and seed (render writes `write_pgm(raw_frame(camera, k))`, maxval 1023). Under
//! injected faults (`ServeOptions::faults`, seed overridable with `FAULT_SEED`) the edge's counters
//! match what the server injected and every frame written is still bit-exact; one camera unplugged
//! mid-stream makes both re-acquire in a new epoch; and a separate `hil-sim serve` process (the
//! workspace's `hil-sim` binary, `$SPECFUSE_BIN_DIR` or the test's profile folder) serves 2 frames.

mod common;
use common::{assert_raw_frames, bin_dir, edge, simulator, KillOnDrop};

use std::path::Path;
use std::process::Command;

use specfuse_core::pipeline::Camera;

fn acquire_matches_render(pixel_format: &str, frames: u64) {
    let seed = 4242;
    let served =
        hil_sim::serve::start(simulator(seed), "127.0.0.1:0", &hil_sim::serve::ServeOptions::default()).unwrap();
    let source = format!("usbip://{}", served.addr());
    let out =
        specfuse_e2e::WorkDir::new(Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("acquire_{pixel_format}")));
    edge(&[
        "acquire",
        "--source",
        &source,
        "--frames",
        &frames.to_string(),
        "--out",
        out.to_str().unwrap(),
        "--pixel-format",
        pixel_format,
        "--timeout-s",
        "20",
    ]);
    served.stop();

    let reference = simulator(seed);
    for k in 0..frames {
        assert_raw_frames(&out, k, |c| reference.raw_frame(c, k));
    }
    let stats: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("stats.json")).unwrap()).unwrap();
    assert_eq!(stats["pairs"].as_array().unwrap().len() as u64, frames, "{stats:#}");
    for cam in ["vis", "nir"] {
        let c = &stats[cam]["counters"];
        assert!(c["completed"].as_u64().unwrap() >= frames, "{stats:#}");
        for k in [
            "incomplete",
            "dropped",
            "duplicate_leaders",
            "missing_leaders",
            "short_payloads",
            "resyncs",
        ] {
            assert_eq!(c[k], 0, "{cam} {k}: {stats:#}");
        }
    }
    assert_eq!(stats["vis"]["width"], 2048);
    assert_eq!(stats["nir"]["width"], 2045);
    assert_eq!(stats["nir"]["height"], 1085);
    assert!(stats["unpaired_vis"].as_array().unwrap().is_empty());
}

/// The in-process source (`inproc:SCENE:SEED`: hil-sim's cameras in the edge process, no socket) runs
/// the same acquisition and is bit-exact with `hil-sim render` too.
#[test]
fn acquire_in_process_is_bit_exact_with_render() {
    let (seed, frames) = (4243, 2);
    let out = specfuse_e2e::WorkDir::new(Path::new(env!("CARGO_TARGET_TMPDIR")).join("acquire_inproc"));
    let source = format!("inproc:colorchecker:{seed}");
    edge(&[
        "acquire",
        "--source",
        &source,
        "--frames",
        &frames.to_string(),
        "--out",
        out.to_str().unwrap(),
        "--timeout-s",
        "20",
    ]);
    let reference = simulator(seed);
    for k in 0..frames {
        assert_raw_frames(&out, k, |c| reference.raw_frame(c, k));
    }
    let stats: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("stats.json")).unwrap()).unwrap();
    assert_eq!(stats["source"], source.as_str());
    assert_eq!(stats["pairs"].as_array().unwrap().len() as u64, frames, "{stats:#}");
    for cam in ["vis", "nir"] {
        for k in ["incomplete", "dropped", "resyncs", "reconnects"] {
            assert_eq!(stats[cam]["counters"][k], 0, "{cam} {k}: {stats:#}");
        }
    }
    assert!(stats["unpaired_vis"].as_array().unwrap().is_empty(), "{stats:#}");
}

#[test]
fn acquire_mono10p_is_bit_exact_with_render() {
    acquire_matches_render("Mono10p", 2);
}

#[test]
fn acquire_mono16_is_bit_exact_with_render() {
    acquire_matches_render("Mono16", 1);
}

#[test]
fn cameras_list_finds_vis_and_nir() {
    let served = hil_sim::serve::start(simulator(1), "127.0.0.1:0", &hil_sim::serve::ServeOptions::default()).unwrap();
    let out = edge(&["cameras", "list", "--source", &format!("usbip://{}", served.addr())]);
    assert!(out.contains("Some(Vis)") && out.contains("Some(Nir)"), "{out}");
    assert!(out.contains(hil_sim::serve::model_name(Camera::Vis)), "{out}");
    served.stop();
}

/// `cameras configure --save` flashes the settings into the cameras' UserSet1: after an unplug the
/// cameras come back with them (exposure, and the NIR camera's trigger mode), and frames acquired
/// without any settings given are the scene at that exposure.
#[test]
fn configured_settings_survive_a_power_cycle_in_the_user_set() {
    let seed = 31;
    let served =
        hil_sim::serve::start(simulator(seed), "127.0.0.1:0", &hil_sim::serve::ServeOptions::default()).unwrap();
    let source = format!("usbip://{}", served.addr());
    let out = edge(&[
        "cameras",
        "configure",
        "--source",
        &source,
        "--exposure-us",
        "4000",
        "--save",
    ]);
    assert_eq!(out.matches("saved to UserSet1").count(), 2, "{out}");
    for c in [Camera::Vis, Camera::Nir] {
        served.unplug(c, std::time::Duration::from_millis(100));
    }
    let list = edge(&["cameras", "list", "--source", &source]);
    let line = |role: &str| list.lines().find(|l| l.contains(role)).unwrap_or_default().to_string();
    assert!(
        line("Some(Vis)").contains("exposure 4000 us") && line("Some(Vis)").contains("trigger Off"),
        "{list}"
    );
    assert!(
        line("Some(Nir)").contains("exposure 4000 us") && line("Some(Nir)").contains("trigger On"),
        "{list}"
    );
    let dir = specfuse_e2e::WorkDir::new(Path::new(env!("CARGO_TARGET_TMPDIR")).join("acquire_user_set"));
    edge(&[
        "acquire",
        "--source",
        &source,
        "--frames",
        "1",
        "--out",
        dir.to_str().unwrap(),
    ]);
    served.stop();
    let reference = simulator(seed);
    // The scene at 4 ms.
    assert_raw_frames(&dir, 0, |c| reference.raw_frame_at(c, 0, 4000.0, 0.0));
}

#[test]
fn usb_source_without_usb_fails_clearly() {
    // The rusb path: where libusb cannot start (no /dev/bus/usb, as on CI containers) the edge fails with
    // a pointer to the simulator and does not panic; where USB exists it lists what it finds.
    let out = Command::new(env!("CARGO_BIN_EXE_specfuse-edge"))
        .args(["cameras", "list", "--source", "usb"])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(!e.contains("panicked"), "{e}");
    if !out.status.success() {
        assert!(e.contains("usbip://") && e.contains("hil-sim serve"), "{e}");
    }
    let out = Command::new(env!("CARGO_BIN_EXE_specfuse-edge"))
        .args(["cameras", "list", "--source", "gige"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(e.contains("usbip://") && e.contains("usb:SERIAL"), "{e}");
}

/// What the host must have counted for the faults the server injected into one camera's blocks, as
/// ranges. A fault counts where the host read that block: block ids up to the last leader it saw in
/// that connection epoch, and everything before a disconnect (the server unplugs between blocks).
/// Where the host itself ended an epoch (a restart, or the end of the acquisition) it may have left
/// the block of its last leader half read (a restart drops it uncounted, its duplicate leader
/// unseen) and may or may not have read the leaderless or stalled blocks after it, so those count
/// 0 or 1.
fn expected_counters(
    injections: &[hil_sim::serve::Injection],
    last_block_ids: &[Option<u64>],
) -> [(&'static str, u64, u64); 9] {
    use hil_sim::serve::FaultKind as K;
    #[derive(Default, Clone, Copy)]
    struct Range(u64, u64);
    impl Range {
        fn add(&mut self, certain: bool) {
            *self = Range(self.0 + u64::from(certain), self.1 + 1);
        }
    }
    let [mut short, mut incomplete, mut trailer, mut dup, mut missing, mut dropped, mut stalls, mut reconnects] =
        [Range::default(); 8];
    for i in injections {
        let e = i.generation - 1;
        let last = last_block_ids.get(e as usize).copied().flatten().unwrap_or(0);
        let unplugged = injections
            .iter()
            .any(|j| j.generation == i.generation && j.kind == K::Disconnect);
        let in_range = i.block_id <= last;
        // The host ended this epoch at its own time: its last block and what came after are uncertain.
        let cut = !unplugged && i.block_id == last;
        match i.kind {
            K::DropPayload | K::TruncatePayload if in_range => {
                short.add(!cut);
                incomplete.add(!cut);
            }
            K::TrailerStatus(_) if in_range => {
                trailer.add(!cut);
                incomplete.add(!cut);
            }
            K::DupLeader if in_range => dup.add(!cut),
            K::LoseLeader | K::Stall => {
                let n = if i.kind == K::Stall { &mut stalls } else { &mut missing };
                n.add(in_range || unplugged);
                if in_range {
                    dropped.add(true);
                }
            }
            K::Disconnect => reconnects.add(true),
            _ => {}
        }
    }
    [
        ("short_payloads", short),
        ("incomplete", incomplete),
        ("trailer_errors", trailer),
        ("duplicate_leaders", dup),
        ("missing_leaders", missing),
        ("resyncs", missing),
        ("dropped", dropped),
        ("stalls", stalls),
        ("reconnects", reconnects),
    ]
    .map(|(k, r)| (k, r.0, r.1))
}

#[test]
fn acquire_under_faults_counts_them_and_stays_bit_exact() {
    let seed = std::env::var("FAULT_SEED").map_or(1, |s| s.parse().unwrap());
    let frames = 10u64;
    let specs = [
        "drop-payload:p=0.1",
        "truncate-payload:p=0.08",
        "lose-leader:p=0.08",
        "dup-leader:p=0.08",
        "trailer-status:discarded:p=0.06",
        "trailer-status:overrun:p=0.04",
        "stall:at=block3",
        "disconnect:at=block6",
        "pending-ack:p=0.1",
        "busy:p=0.05",
        "invalid-address:p=0.03",
    ];
    let served = hil_sim::serve::start(
        simulator(seed),
        "127.0.0.1:0",
        &hil_sim::serve::ServeOptions {
            frames_per_acquisition: None,
            faults: specs.iter().map(|s| hil_sim::serve::parse_fault(s).unwrap()).collect(),
            seed,
            ..Default::default()
        },
    )
    .unwrap();
    let out = specfuse_e2e::WorkDir::new(Path::new(env!("CARGO_TARGET_TMPDIR")).join("acquire_faults"));
    edge(&[
        "acquire",
        "--source",
        &format!("usbip://{}", served.addr()),
        "--frames",
        &frames.to_string(),
        "--out",
        out.to_str().unwrap(),
        "--timeout-s",
        "30",
    ]);
    let stats: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("stats.json")).unwrap()).unwrap();
    let mut injected_total = 0;
    for (c, cam) in [(Camera::Vis, "vis"), (Camera::Nir, "nir")] {
        let inj = served.injections(c);
        injected_total += inj.len();
        let last: Vec<Option<u64>> = serde_json::from_value(stats[cam]["last_block_ids"].clone()).unwrap();
        let got = &stats[cam]["counters"];
        for (k, lo, hi) in expected_counters(&inj, &last) {
            let n = got[k]
                .as_u64()
                .unwrap_or_else(|| panic!("{cam} {k} missing\n{stats:#}"));
            assert!(
                (lo..=hi).contains(&n),
                "{cam} {k}: {n}, expected {lo}..={hi}: injected {inj:?}\n{stats:#}"
            );
        }
        let e = served.emulator_counters(c);
        let ctl = &stats[cam]["control"];
        assert_eq!(
            ctl["busy_retries"].as_u64(),
            Some(e.injected_busy),
            "{cam}: {e:?} {stats:#}"
        );
        assert_eq!(
            ctl["pending_acks"].as_u64(),
            Some(e.injected_pending_acks),
            "{cam}: {e:?} {stats:#}"
        );
        assert_eq!(
            ctl["invalid_address_retries"].as_u64(),
            Some(e.injected_invalid_address),
            "{cam}: {e:?} {stats:#}"
        );
        assert!(
            e.injected_busy > 0 && e.injected_pending_acks > 0 && e.injected_invalid_address > 0,
            "{cam}: {e:?}"
        );
        eprintln!("{cam}: counters {got} control {ctl} last_block_ids {last:?} injected {inj:?} emulator {e:?}");
    }
    served.stop();
    assert!(injected_total > 6, "the seed should inject several stream faults");

    // Every frame written is bit-exact; the pairs are exactly the frames written.
    let reference = simulator(seed);
    let pairs = stats["pairs"].as_array().unwrap();
    assert!(!pairs.is_empty(), "{stats:#}");
    let mut written = 0;
    for k in 0..frames {
        let dir = hil_sim::output::frame_dir(&out, k);
        if !dir.exists() {
            continue;
        }
        written += 1;
        assert_raw_frames(&out, k, |c| reference.raw_frame(c, k));
    }
    assert_eq!(written, pairs.len(), "{stats:#}");
}

#[test]
fn acquire_from_a_separate_hil_sim_process() {
    use std::io::BufRead as _;
    let sim = bin_dir().join(format!("hil-sim{}", std::env::consts::EXE_SUFFIX));
    assert!(
        sim.exists(),
        "{} is missing: build it first with `cargo build -p hil-sim --bin hil-sim` (`cargo xtask ci` builds every binary)",
        sim.display()
    );
    let seed = 4242;
    let mut child = KillOnDrop(
        Command::new(&sim)
            .args(["serve", "--listen", "127.0.0.1:0", "--scene", "colorchecker", "--seed"])
            .arg(seed.to_string())
            .args(["--fault", "pending-ack:p=0.2"])
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let mut line = String::new();
    std::io::BufReader::new(child.0.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let addr = line
        .strip_prefix("hil-sim serve: listening on ")
        .and_then(|r| r.split_whitespace().next())
        .unwrap_or_else(|| panic!("unexpected first line from hil-sim serve: {line:?}"))
        .to_string();
    let out = specfuse_e2e::WorkDir::new(Path::new(env!("CARGO_TARGET_TMPDIR")).join("acquire_process"));
    edge(&[
        "acquire",
        "--source",
        &format!("usbip://{addr}"),
        "--frames",
        "2",
        "--out",
        out.to_str().unwrap(),
        "--timeout-s",
        "20",
    ]);
    drop(child);
    let reference = simulator(seed);
    for k in 0..2 {
        assert_raw_frames(&out, k, |c| reference.raw_frame(c, k));
    }
    let stats: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("stats.json")).unwrap()).unwrap();
    assert_eq!(stats["pairs"].as_array().unwrap().len(), 2, "{stats:#}");
    assert!(
        stats["vis"]["control"]["pending_acks"].as_u64().unwrap() > 0,
        "{stats:#}"
    );
}

/// Unplugs `unplugged` once frame 0 is written; the acquisition still delivers frames 0..N of one
/// master acquisition, bit-exact.
fn unplugged_mid_stream(unplugged: Camera, seed: u64) {
    let frames = 4u64;
    let served =
        hil_sim::serve::start(simulator(seed), "127.0.0.1:0", &hil_sim::serve::ServeOptions::default()).unwrap();
    let out = specfuse_e2e::WorkDir::new(
        Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("acquire_unplug_{unplugged:?}")),
    );
    std::thread::scope(|s| {
        s.spawn(|| {
            // Unplug once frame 0 is written.
            let first = hil_sim::output::frame_dir(&out, 0).join("nir_raw.pgm");
            let t0 = std::time::Instant::now();
            while !first.exists() && t0.elapsed() < std::time::Duration::from_secs(30) {
                std::thread::sleep(std::time::Duration::from_millis(5));
            }
            served.unplug(unplugged, std::time::Duration::from_millis(500));
        });
        edge(&[
            "acquire",
            "--source",
            &format!("usbip://{}", served.addr()),
            "--frames",
            &frames.to_string(),
            "--out",
            out.to_str().unwrap(),
            "--timeout-s",
            "30",
        ]);
    });
    served.stop();
    let stats: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("stats.json")).unwrap()).unwrap();
    let (master, slave) = (&stats["vis"]["counters"], &stats["nir"]["counters"]);
    if unplugged == Camera::Vis {
        // The master came back and started again at frame 0; the slave stayed armed.
        assert_eq!(
            (master["reconnects"].as_u64(), master["restarts"].as_u64()),
            (Some(1), Some(0)),
            "{stats:#}"
        );
        assert_eq!(
            (slave["reconnects"].as_u64(), slave["restarts"].as_u64()),
            (Some(0), Some(0)),
            "{stats:#}"
        );
    } else {
        // The slave came back armed and had the master start again at frame 0.
        assert_eq!(
            (master["reconnects"].as_u64(), master["restarts"].as_u64()),
            (Some(0), Some(1)),
            "{stats:#}"
        );
        assert_eq!(
            (slave["reconnects"].as_u64(), slave["restarts"].as_u64()),
            (Some(1), Some(0)),
            "{stats:#}"
        );
    }
    let pairs = stats["pairs"].as_array().unwrap();
    assert_eq!(pairs.len() as u64, frames, "{stats:#}");
    assert!(pairs.iter().all(|p| p["epoch"] == 1), "{stats:#}");
    let reference = simulator(seed);
    for k in 0..frames {
        assert_raw_frames(&out, k, |c| reference.raw_frame(c, k));
    }
}

#[test]
fn master_unplugged_mid_stream_reacquires_and_pairs() {
    unplugged_mid_stream(Camera::Vis, 9);
}

#[test]
fn slave_unplugged_mid_stream_reacquires_and_pairs() {
    unplugged_mid_stream(Camera::Nir, 10);
}

/// A strobe lost on the cable: the NIR camera misses that frame, its block ids fall one behind the
/// VIS camera's, and pairing by time (not block id) still gives bit-exact pairs; the measured skew is
/// the simulator's trigger latency.
#[test]
fn lost_strobe_shifts_block_ids_and_pairing_follows_time() {
    let seed = 21;
    let frames = 5u64;
    let sync = hil_sim::serve::SyncOptions {
        trigger_latency_ns: 3_000_000,
        trigger_jitter_ns: 300_000,
        ..Default::default()
    };
    let served = hil_sim::serve::start(
        simulator(seed),
        "127.0.0.1:0",
        &hil_sim::serve::ServeOptions {
            faults: vec![hil_sim::serve::parse_fault("lose-strobe:at=block2").unwrap()],
            seed,
            sync,
            ..Default::default()
        },
    )
    .unwrap();
    let out = specfuse_e2e::WorkDir::new(Path::new(env!("CARGO_TARGET_TMPDIR")).join("acquire_lost_strobe"));
    edge(&[
        "acquire",
        "--source",
        &format!("usbip://{}", served.addr()),
        "--frames",
        &frames.to_string(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let vis_lines = served.trigger_counters(Camera::Vis);
    let nir_lines = served.trigger_counters(Camera::Nir);
    served.stop();
    let stats: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("stats.json")).unwrap()).unwrap();
    assert_eq!(vis_lines.strobes_lost, 1, "{vis_lines:?}");
    assert!(nir_lines.accepted >= frames - 1, "{nir_lines:?}");
    let pairs = stats["pairs"].as_array().unwrap();
    let frames_paired: Vec<u64> = pairs.iter().map(|p| p["frame"].as_u64().unwrap()).collect();
    assert_eq!(frames_paired, vec![0, 2, 3, 4], "{stats:#}");
    assert_eq!(stats["unpaired_vis"], serde_json::json!([2]), "{stats:#}");
    for p in pairs {
        let (v, n) = (p["block_id"].as_u64().unwrap(), p["nir_block_id"].as_u64().unwrap());
        assert_eq!(n, if v >= 3 { v - 1 } else { v }, "{p}");
    }
    let reference = simulator(seed);
    for &k in &frames_paired {
        assert_raw_frames(&out, k, |c| reference.raw_frame(c, k));
        // The frame's sidecar carries the camera's settings.
        let meta = specfuse_core::reference::FrameMeta::from_toml(
            &std::fs::read_to_string(hil_sim::output::frame_dir(&out, k).join("nir_raw.toml")).unwrap(),
        )
        .unwrap();
        assert_eq!((meta.exposure_us, meta.gain_db), (10_000.0, 0.0));
        assert!((35.0..36.0).contains(&meta.sensor_temperature_c), "{meta:?}");
    }
    // Skew = latency + jitter + the latches' errors (each at most half its round trip).
    let s = &stats["sync"];
    let rtt = stats["vis"]["clock"]["max_latch_round_trip_us"].as_f64().unwrap()
        + stats["nir"]["clock"]["max_latch_round_trip_us"].as_f64().unwrap();
    let mean = s["skew_mean_us"].as_f64().unwrap();
    assert!(
        (mean - 3000.0).abs() < rtt / 2.0 + 4.0 * 300.0,
        "{s} (latch round trips {rtt} us)"
    );
}
