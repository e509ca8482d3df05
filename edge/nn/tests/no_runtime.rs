//! Without a usable ONNX Runtime every network request fails with a message that names
//! what was tried and how to install it; nothing panics. (Its own test binary: a process
//! keeps the first library it loads.)

use specfuse_nn::{NnConfig, Runtime};

#[test]
fn a_missing_runtime_says_how_to_install_it() {
    let cfg = NnConfig {
        ort_dylib: Some("/nonexistent/libonnxruntime.so".into()),
        ..NnConfig::default()
    };
    let e = Runtime::start(&cfg).expect_err("a library that does not exist cannot load");
    let m = e.to_string();
    assert!(
        m.contains("cargo xtask setup") && m.contains("/nonexistent/libonnxruntime.so"),
        "{m}"
    );
    // A file that is not a shared library is refused with the loader's reason.
    let bogus = std::env::temp_dir().join("specfuse-not-a-library.so");
    std::fs::write(&bogus, b"not an ELF file").unwrap();
    let cfg = NnConfig {
        ort_dylib: Some(bogus.clone()),
        ..NnConfig::default()
    };
    let m = Runtime::start(&cfg).expect_err("not a library").to_string();
    assert!(m.contains("loading") && m.contains("specfuse-not-a-library.so"), "{m}");
}
