//! The wire core: preface, framing, messages, codecs, CRC32C. `no_std` + `alloc`, no I/O.
//!
//! The layout tables are in the crate README (the interface control document) and on
//! each type.

mod codec;
mod crc;
mod error;
mod message;
mod preface;

pub use codec::{decode_u16, decode_u8, encode_u16, encode_u8, max_encoded_len, Codec, BLOCK};
pub use crc::{crc32c, Crc32c};
pub use error::ProtoError;
pub use message::{
    dequantize_reflectance, encode_message, quantize_reflectance, CubeFrame, Decoder, Encoder, FloatFrame, FrameHeader,
    MaskFrame, Message, MessageType, StreamDescriptor, StreamStats, DEFAULT_SCALE, FRAME_HEADER_LEN, FRAME_TRAILER_LEN,
    MAX_CALIBRATION_ID, MAX_PAYLOAD, NO_VALUE,
};
pub use preface::{Preface, Role, Version, MAGIC, PREFACE_LEN, PROTOCOL_MAJOR, PROTOCOL_MINOR};

#[cfg(test)]
pub(crate) mod test_rng {
    /// xorshift64*: a small seeded generator for tests (no `rand`).
    pub struct XorShift(u64);

    impl XorShift {
        pub fn new(seed: u64) -> Self {
            XorShift(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
        }
        pub fn next_u64(&mut self) -> u64 {
            let mut x = self.0;
            x ^= x >> 12;
            x ^= x << 25;
            x ^= x >> 27;
            self.0 = x;
            x.wrapping_mul(0x2545_F491_4F6C_DD1D)
        }
        pub fn next_u32(&mut self) -> u32 {
            (self.next_u64() >> 32) as u32
        }
        pub fn below(&mut self, n: u32) -> u32 {
            ((self.next_u32() as u64 * n as u64) >> 32) as u32
        }
    }
}

#[cfg(test)]
mod tests;
