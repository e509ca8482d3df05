//! Helpers shared by the edge's integration tests.

use std::process::Command;

/// Runs the `specfuse-edge` binary with `args`; panics with its output unless it succeeds.
/// Returns its stdout.
pub fn edge(args: &[&str]) -> String {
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

// Helpers of the camera tests (not every test binary uses all of them).

/// hil-sim's colorchecker scene at `seed`: what the emulated cameras show.
#[allow(dead_code)]
pub fn simulator(seed: u64) -> hil_sim::render::Simulator {
    let data = hil_sim::data::locate(None).expect("shared/data");
    let mut scene = hil_sim::scene::Scene::resolve("colorchecker").unwrap();
    scene.seed = seed;
    hil_sim::render::Simulator::new(&scene, &data).unwrap()
}

/// Asserts that `out/frame_NNNNNN/{vis,nir}_raw.pgm` of frame `k` are, byte for byte, the PGMs
/// `hil-sim render` writes for `expected(camera)` (16-bit, maxval 1023).
#[allow(dead_code)]
pub fn assert_raw_frames(
    out: &std::path::Path,
    k: u64,
    expected: impl Fn(specfuse_core::pipeline::Camera) -> hil_sim::render::RawFrame,
) {
    use specfuse_core::pipeline::Camera;
    for (c, name) in [(Camera::Vis, "vis"), (Camera::Nir, "nir")] {
        let f = expected(c);
        let want = specfuse_proto::files::encode_pgm(f.width, f.height, 1023, &f.data);
        let path = hil_sim::output::frame_dir(out, k).join(format!("{name}_raw.pgm"));
        let got = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert!(got == want, "{} differs from the expected frame {k}", path.display());
    }
}

#[allow(unused_imports)]
pub use specfuse_e2e::bin_dir;

/// A child process (a `hil-sim serve`) killed however the test ends.
#[allow(dead_code)]
pub struct KillOnDrop(pub std::process::Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}
