#![doc = include_str!("../README.md")]
#![cfg_attr(not(feature = "std"), no_std)]

extern crate alloc;
#[cfg(all(test, not(feature = "std")))]
extern crate std;

pub mod wire;
pub use wire::*;

#[cfg(feature = "std")]
pub mod files;
#[cfg(feature = "std")]
pub mod net;
