#![doc = include_str!("../README.md")]

pub mod data;
pub mod output;
pub mod render;
pub mod rng;
pub mod scene;
pub mod spectra;
pub mod units;
