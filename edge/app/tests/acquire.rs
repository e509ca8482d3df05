//! `hil-sim serve` (in-process, USB/IP on 127.0.0.1) read by the `specfuse-edge` binary: `cameras list`
//! finds both cameras, and `acquire` of N fault-free frames is bit-exact with `hil-sim render`'s N frames
//! of the same scene and seed (render writes `write_pgm(raw_frame(camera, k))`, maxval 1023).

use std::path::Path;
use std::process::Command;

use hil_sim::render::Simulator;
use hil_sim::scene::Scene;
use specfuse_core::pipeline::Camera;

fn simulator(seed: u64) -> Simulator {
    let data = hil_sim::data::locate(None).expect("shared/data");
    let mut scene = Scene::resolve("colorchecker").unwrap();
    scene.seed = seed;
    Simulator::new(&scene, &data).unwrap()
}

fn edge(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_specfuse-edge"))
        .args(args)
        .output()
        .unwrap();
    let (so, se) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(out.status.success(), "specfuse-edge {args:?} failed:\n{so}\n{se}");
    so.into_owned()
}

fn acquire_matches_render(pixel_format: &str, frames: u64) {
    let seed = 4242;
    let served = hil_sim::serve::start(
        simulator(seed),
        "127.0.0.1:0",
        &hil_sim::serve::ServeOptions {
            frames_per_acquisition: None,
        },
    )
    .unwrap();
    let source = format!("usbip://{}", served.addr());
    let out = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("acquire_{pixel_format}"));
    let _ = std::fs::remove_dir_all(&out);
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
        for (c, name) in [(Camera::Vis, "vis"), (Camera::Nir, "nir")] {
            let f = reference.raw_frame(c, k);
            let want = specfuse_proto::files::encode_pgm(f.width, f.height, 1023, &f.data);
            let path = hil_sim::output::frame_dir(&out, k).join(format!("{name}_raw.pgm"));
            let got = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            assert!(got == want, "{} differs from render's frame {k}", path.display());
        }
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
    let served = hil_sim::serve::start(
        simulator(1),
        "127.0.0.1:0",
        &hil_sim::serve::ServeOptions {
            frames_per_acquisition: None,
        },
    )
    .unwrap();
    let out = edge(&["cameras", "list", "--source", &format!("usbip://{}", served.addr())]);
    assert!(out.contains("Some(Vis)") && out.contains("Some(Nir)"), "{out}");
    assert!(out.contains(hil_sim::serve::model_name(Camera::Vis)), "{out}");
    served.stop();
}

#[test]
fn non_usbip_source_fails_clearly() {
    let out = Command::new(env!("CARGO_BIN_EXE_specfuse-edge"))
        .args(["cameras", "list", "--source", "usb"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(e.contains("rusb") && e.contains("/dev/bus/usb"), "{e}");
}
