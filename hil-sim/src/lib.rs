#![doc = include_str!("../README.md")]

pub mod checkerboard;
pub mod correction_fit;
pub mod data;
pub mod dataset;
pub mod mosaic;
pub mod mosaic_io;
pub mod output;
pub mod refcube;
pub mod render;
pub mod rng;
pub mod scene;
pub mod serve;
pub mod sfnc;
pub mod spectra;
pub mod tone;
pub mod units;
