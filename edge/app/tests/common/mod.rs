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
