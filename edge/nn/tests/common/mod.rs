//! What the integration tests that run the committed models share.

use std::path::{Path, PathBuf};

use specfuse_nn::{NnConfig, Runtime};

/// The repository's `models/` folder.
#[allow(dead_code)] // not every test file reads the model folder itself
pub fn models() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models")
}

/// ONNX Runtime (`cargo xtask setup` installs it; `cargo xtask ci` does so first). Without
/// it the calling test fails with the runtime's message, unless SPECFUSE_SKIP_ORT=1 is set
/// on purpose (then `None`: the test returns without checking anything).
pub fn runtime() -> Option<Runtime> {
    match Runtime::start(&NnConfig::default()) {
        Ok(rt) => Some(rt),
        Err(e) if std::env::var_os("SPECFUSE_SKIP_ORT").is_some() => {
            eprintln!("skipped (SPECFUSE_SKIP_ORT): {e}");
            None
        }
        Err(e) => panic!("{e}"),
    }
}
