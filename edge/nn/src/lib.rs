//! specfuse-nn: the project's networks through ONNX Runtime (`ort`, `load-dynamic`).
//!
//! - [`runtime`]: finding and starting ONNX Runtime (config, `ORT_DYLIB_PATH`, the setup
//!   cache), the execution provider, sessions; [`NnError::Unavailable`] says how to
//!   install it when it is missing.
//! - [`model`]: one model with a checked I/O contract, run on the caller's buffers.
//! - [`demosaic`]: the demosaicing CNNs (`--method cnn`).
//! - [`stereo`]: the disparity networks (`stereonet`, `raft`) as pipeline
//!   [`specfuse_core::disparity::DisparityMethod`]s and on plain rectified pairs.
//!
//! The models, their cards and training scripts live in `models/` at the repository root.

pub mod demosaic;
pub mod model;
pub mod runtime;
pub mod stereo;

pub use runtime::{NnConfig, NnError, Provider, Runtime};
