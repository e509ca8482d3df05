#![doc = include_str!("../README.md")]

pub mod calib;
pub mod calibrate;
pub mod correction;
pub mod demosaic;
pub mod disparity;
pub mod image;
pub mod metrics;
pub mod pipeline;
pub mod rectify;
pub mod reference;
pub mod sensor;
