#![doc = include_str!("../README.md")]
#![cfg_attr(not(feature = "std"), no_std)]

extern crate alloc;
#[cfg(all(test, not(feature = "std")))]
extern crate std;

mod bytes;
pub mod descriptors;
pub mod emulator;
mod error;
#[doc(hidden)]
pub mod fuzzing;
pub mod gencp;
pub mod genicam_file;
pub mod manifest;
pub mod pfnc;
pub mod registers;
#[cfg(feature = "rusb")]
pub mod rusb_transport;
pub mod stream;
pub mod transfer;
pub mod transport;
pub mod usb;
pub mod usbip;
#[cfg(feature = "std")]
pub mod usbip_client;
#[cfg(feature = "std")]
pub mod usbip_server;

pub use error::Error;
