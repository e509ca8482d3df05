//! Lossless plane codecs: [`Codec::Raw`] and [`Codec::DeltaRice`].
//!
//! DeltaRice bitstream for a `width` x `height` plane (see the crate README for the table):
//! - Samples are visited in raster order (rows top to bottom, columns left to right).
//! - Prediction: the left neighbour; for the first sample of a row the first sample of the
//!   row above; for the very first sample 0.
//! - Residual `d = (v - pred) mod 2^16` read as `i16`, zigzagged to `u = (d << 1) ^ (d >> 15)`
//!   (0, -1, 1, -2, ... map to 0, 1, 2, 3, ...). Arithmetic mod 2^16 makes every residual fit.
//! - Each row is cut into blocks of [`BLOCK`] samples (the last one shorter); a block never
//!   spans two rows. A block starts with a 5-bit mode `m`:
//!   - `m` in 0..=15: Golomb-Rice with parameter `k = m`. Per sample, `q = u >> k`; if
//!     `q < 16`: `q` one bits, a zero bit, then the `k` low bits of `u`; else the escape:
//!     16 one bits, then `u` in 16 bits.
//!   - `m = 16`: raw block, each `u` in 16 bits.
//!   - `m` in 17..=31: invalid.
//!
//!   The encoder picks the mode with the fewest bits for each block (exact, not estimated),
//!   so a block never costs more than `5 + 16 * n` bits: the worst case is raw size plus
//!   5 bits per 64 samples (< 0.5 %).
//! - Bits are packed most significant first; the last byte is padded with zero bits. A
//!   decoder requires the exact byte count and zero padding.

use alloc::vec::Vec;

use super::ProtoError;

/// Samples per Rice block.
pub const BLOCK: usize = 64;
const MODE_BITS: u32 = 5;
const MODE_RAW: u32 = 16;
/// Quotients at or above this are escaped.
const Q_ESCAPE: u32 = 16;

/// How sample planes (cube bands, masks) travel on the wire.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
#[repr(u8)]
pub enum Codec {
    /// Little-endian samples as they are.
    Raw = 0,
    /// Left-neighbour prediction, zigzag, block-adaptive Golomb-Rice; lossless.
    #[default]
    DeltaRice = 1,
}

impl Codec {
    pub fn from_u8(v: u8) -> Option<Codec> {
        match v {
            0 => Some(Codec::Raw),
            1 => Some(Codec::DeltaRice),
            _ => None,
        }
    }
}

/// The most bytes [`encode_u16`] can append for a plane of this size.
pub fn max_encoded_len(width: usize, height: usize) -> usize {
    let blocks = width.div_ceil(BLOCK);
    let bits = height * (blocks * MODE_BITS as usize + 16 * width);
    bits.div_ceil(8)
}

struct BitWriter<'a> {
    out: &'a mut Vec<u8>,
    acc: u64,
    n: u32,
}

impl<'a> BitWriter<'a> {
    fn new(out: &'a mut Vec<u8>) -> Self {
        BitWriter { out, acc: 0, n: 0 }
    }

    /// Appends the `bits` low bits of `v` (bits <= 32), most significant first.
    #[inline]
    fn put(&mut self, v: u32, bits: u32) {
        debug_assert!(bits <= 32);
        if bits == 0 {
            return;
        }
        let v = v as u64 & ((1u64 << bits) - 1);
        self.acc = (self.acc << bits) | v;
        self.n += bits;
        while self.n >= 8 {
            self.n -= 8;
            self.out.push((self.acc >> self.n) as u8);
        }
    }

    fn finish(self) {
        if self.n > 0 {
            self.out.push((self.acc << (8 - self.n)) as u8);
        }
    }
}

struct BitReader<'a> {
    src: &'a [u8],
    pos: usize,
    /// Valid bits, right-aligned: the next bit to read is bit `n - 1`.
    acc: u64,
    n: u32,
}

const TRUNCATED: ProtoError = ProtoError::Codec {
    what: "bitstream ends before the plane is complete",
};

impl<'a> BitReader<'a> {
    fn new(src: &'a [u8]) -> Self {
        BitReader {
            src,
            pos: 0,
            acc: 0,
            n: 0,
        }
    }

    #[inline]
    fn refill(&mut self) {
        while self.n <= 56 && self.pos < self.src.len() {
            self.acc = (self.acc << 8) | self.src[self.pos] as u64;
            self.pos += 1;
            self.n += 8;
        }
    }

    /// Reads `bits` (<= 32) bits.
    #[inline]
    fn get(&mut self, bits: u32) -> Result<u32, ProtoError> {
        if bits == 0 {
            return Ok(0);
        }
        if self.n < bits {
            self.refill();
            if self.n < bits {
                return Err(TRUNCATED);
            }
        }
        self.n -= bits;
        Ok(((self.acc >> self.n) & ((1u64 << bits) - 1)) as u32)
    }

    /// Counts one bits up to `cap` (<= 32); consumes them and the terminating zero when
    /// fewer than `cap`. Returns the count.
    #[inline]
    fn unary_capped(&mut self, cap: u32) -> Result<u32, ProtoError> {
        if self.n < cap + 1 {
            self.refill();
        }
        if self.n == 0 {
            return Err(TRUNCATED);
        }
        let window = self.acc << (64 - self.n);
        let ones = (!window).leading_zeros().min(self.n).min(cap);
        if ones == cap {
            self.n -= cap;
            return Ok(cap);
        }
        if ones >= self.n {
            return Err(TRUNCATED);
        }
        self.n -= ones + 1;
        Ok(ones)
    }

    /// Checks that only zero padding (< 8 bits) is left.
    fn finish(mut self) -> Result<(), ProtoError> {
        self.refill();
        if self.pos < self.src.len() || self.n >= 8 {
            return Err(ProtoError::Codec {
                what: "bytes left over after the plane is complete",
            });
        }
        if self.acc & ((1u64 << self.n) - 1) != 0 {
            return Err(ProtoError::Codec {
                what: "padding bits after the plane are not zero",
            });
        }
        Ok(())
    }
}

#[inline]
fn zigzag(d: u16) -> u16 {
    let d = d as i16;
    ((d << 1) ^ (d >> 15)) as u16
}

#[inline]
fn unzigzag(u: u16) -> u16 {
    (u >> 1) ^ (u & 1).wrapping_neg()
}

/// A sample type a plane can hold.
trait Sample: Copy {
    fn wide(self) -> u16;
    fn narrow(v: u16) -> Option<Self>;
}

impl Sample for u16 {
    #[inline]
    fn wide(self) -> u16 {
        self
    }
    #[inline]
    fn narrow(v: u16) -> Option<Self> {
        Some(v)
    }
}

impl Sample for u8 {
    #[inline]
    fn wide(self) -> u16 {
        self as u16
    }
    #[inline]
    fn narrow(v: u16) -> Option<Self> {
        u8::try_from(v).ok()
    }
}

fn plane_len(width: usize, height: usize, len: usize, what: &'static str) -> Result<(), ProtoError> {
    match width.checked_mul(height) {
        Some(n) if n == len => Ok(()),
        _ => Err(ProtoError::Codec { what }),
    }
}

fn encode_plane<T: Sample>(width: usize, height: usize, src: &[T], dst: &mut Vec<u8>) {
    assert_eq!(
        Some(src.len()),
        width.checked_mul(height),
        "plane has {} samples, {width}x{height} expected",
        src.len()
    );
    dst.reserve(max_encoded_len(width, height) / 2);
    let mut w = BitWriter::new(dst);
    let mut u = [0u16; BLOCK];
    for y in 0..height {
        let row = &src[y * width..(y + 1) * width];
        let mut pred = if y == 0 { 0 } else { src[(y - 1) * width].wide() };
        for block in row.chunks(BLOCK) {
            let n = block.len();
            for (ui, &v) in u.iter_mut().zip(block) {
                let v = v.wide();
                *ui = zigzag(v.wrapping_sub(pred));
                pred = v;
            }
            let us = &u[..n];
            let mut best_mode = MODE_RAW;
            let mut best_bits = 16 * n as u32;
            for k in 0..MODE_RAW {
                let bits: u32 = us
                    .iter()
                    .map(|&x| {
                        let q = (x as u32) >> k;
                        if q < Q_ESCAPE {
                            q + 1 + k
                        } else {
                            Q_ESCAPE + 16
                        }
                    })
                    .sum();
                if bits < best_bits {
                    best_bits = bits;
                    best_mode = k;
                }
            }
            w.put(best_mode, MODE_BITS);
            if best_mode == MODE_RAW {
                for &x in us {
                    w.put(x as u32, 16);
                }
            } else {
                let k = best_mode;
                for &x in us {
                    let x = x as u32;
                    let q = x >> k;
                    if q < Q_ESCAPE {
                        // q ones, a zero, then k low bits: at most 15 + 1 + 15 bits.
                        let ones = (1u32 << q) - 1;
                        w.put((ones << 1 << k) | (x & ((1 << k) - 1)), q + 1 + k);
                    } else {
                        w.put((((1u32 << Q_ESCAPE) - 1) << 16) | x, Q_ESCAPE + 16);
                    }
                }
            }
        }
    }
    w.finish();
}

fn decode_plane<T: Sample>(width: usize, height: usize, src: &[u8], dst: &mut [T]) -> Result<(), ProtoError> {
    plane_len(width, height, dst.len(), "destination length is not width*height")?;
    // Every sample costs at least one bit: refuse before doing any work on a short input.
    if dst.len().div_ceil(8) > src.len() {
        return Err(TRUNCATED);
    }
    let mut r = BitReader::new(src);
    let narrow = |v: u16| {
        T::narrow(v).ok_or(ProtoError::Codec {
            what: "decoded sample does not fit the plane's sample type",
        })
    };
    for y in 0..height {
        let mut pred = if y == 0 { 0 } else { dst[(y - 1) * width].wide() };
        let row = &mut dst[y * width..(y + 1) * width];
        for block in row.chunks_mut(BLOCK) {
            let mode = r.get(MODE_BITS)?;
            if mode > MODE_RAW {
                return Err(ProtoError::Codec {
                    what: "block mode is not 0..=16",
                });
            }
            for out in block.iter_mut() {
                let u = if mode == MODE_RAW {
                    r.get(16)? as u16
                } else {
                    let q = r.unary_capped(Q_ESCAPE)?;
                    if q == Q_ESCAPE {
                        r.get(16)? as u16
                    } else {
                        let v = (q << mode) | r.get(mode)?;
                        if v > u16::MAX as u32 {
                            return Err(ProtoError::Codec {
                                what: "Rice code exceeds 16 bits",
                            });
                        }
                        v as u16
                    }
                };
                let v = pred.wrapping_add(unzigzag(u));
                *out = narrow(v)?;
                pred = v;
            }
        }
    }
    r.finish()
}

/// Appends the DeltaRice bitstream of a `width` x `height` plane of `u16` to `dst`.
///
/// # Panics
/// If `src.len() != width * height` (a caller bug, not input).
pub fn encode_u16(width: usize, height: usize, src: &[u16], dst: &mut Vec<u8>) {
    encode_plane(width, height, src, dst)
}

/// Decodes a DeltaRice bitstream (exactly `src`, nothing after it) into `dst`
/// (`width * height` samples). Never panics; garbage yields [`ProtoError::Codec`].
pub fn decode_u16(width: usize, height: usize, src: &[u8], dst: &mut [u16]) -> Result<(), ProtoError> {
    decode_plane(width, height, src, dst)
}

/// [`encode_u16`] for 8-bit planes (masks): samples are widened to 16 bits.
pub fn encode_u8(width: usize, height: usize, src: &[u8], dst: &mut Vec<u8>) {
    encode_plane(width, height, src, dst)
}

/// [`decode_u16`] for 8-bit planes; a decoded sample above 255 is an error.
pub fn decode_u8(width: usize, height: usize, src: &[u8], dst: &mut [u8]) -> Result<(), ProtoError> {
    decode_plane(width, height, src, dst)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::test_rng::XorShift;
    use alloc::vec;

    fn roundtrip(w: usize, h: usize, img: &[u16]) -> usize {
        let mut enc = Vec::new();
        encode_u16(w, h, img, &mut enc);
        assert!(
            enc.len() <= max_encoded_len(w, h),
            "{} > {}",
            enc.len(),
            max_encoded_len(w, h)
        );
        let mut dec = vec![0u16; w * h];
        decode_u16(w, h, &enc, &mut dec).unwrap();
        assert_eq!(dec, img, "{w}x{h}");
        enc.len()
    }

    #[test]
    fn zigzag_is_a_bijection() {
        for v in 0..=u16::MAX {
            assert_eq!(unzigzag(zigzag(v)), v);
        }
        assert_eq!(zigzag(0), 0);
        assert_eq!(zigzag(0xffff), 1); // -1
        assert_eq!(zigzag(1), 2);
    }

    #[test]
    fn roundtrip_images() {
        let mut rng = XorShift::new(7);
        for &(w, h) in &[(1, 1), (1, 7), (7, 1), (63, 3), (64, 2), (65, 5), (130, 9), (200, 40)] {
            let n = w * h;
            let random: Vec<u16> = (0..n).map(|_| rng.next_u32() as u16).collect();
            let constant = vec![1234u16; n];
            let extremes: Vec<u16> = (0..n).map(|i| if i % 3 == 0 { 0 } else { 65535 }).collect();
            let ramp: Vec<u16> = (0..n).map(|i| (i % w * 37 + i / w * 11) as u16).collect();
            let smooth: Vec<u16> = (0..n)
                .map(|i| {
                    let (x, y) = ((i % w) as f64, (i / w) as f64);
                    let v = 500.0 + 300.0 * ((x * 0.05).sin() + (y * 0.07).cos()) + (rng.next_u32() % 9) as f64;
                    v as u16
                })
                .collect();
            let raw = 2 * n;
            let r = roundtrip(w, h, &random);
            assert!(r <= raw + raw / 50 + 8, "random {w}x{h}: {r} bytes for {raw} raw");
            let c = roundtrip(w, h, &constant);
            assert!(c <= raw / 8 + h * 2 + 8, "constant {w}x{h}: {c}");
            roundtrip(w, h, &extremes);
            roundtrip(w, h, &ramp);
            roundtrip(w, h, &smooth);
        }
    }

    #[test]
    fn roundtrip_u8_masks() {
        let (w, h) = (100, 50);
        let mask: Vec<u8> = (0..w * h)
            .map(|i| if (i % w) > 20 && (i / w) < 40 { 255 } else { 0 })
            .collect();
        let mut enc = Vec::new();
        encode_u8(w, h, &mask, &mut enc);
        let mut dec = vec![0u8; w * h];
        decode_u8(w, h, &enc, &mut dec).unwrap();
        assert_eq!(dec, mask);
        assert!(enc.len() < w * h / 5, "{} bytes", enc.len());
        // A u16 plane with a sample above 255 is refused as u8.
        let mut enc = Vec::new();
        encode_u16(2, 1, &[0, 256], &mut enc);
        assert!(decode_u8(2, 1, &enc, &mut [0u8; 2]).is_err());
    }

    #[test]
    fn compression_ratio_on_smooth_10_bit_image() {
        // 10-bit-like content: a smooth scene plus sensor noise of a few counts.
        let (w, h) = (409, 216);
        let mut rng = XorShift::new(42);
        let img: Vec<u16> = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f64, (i / w) as f64);
                let s = 512.0 + 300.0 * (x / 60.0).sin() * (y / 45.0).cos() + 100.0 * (x / w as f64);
                let noise = (rng.next_u32() % 7) as f64 - 3.0;
                (s + noise).clamp(0.0, 1023.0) as u16
            })
            .collect();
        let t = std::time::Instant::now();
        let bytes = roundtrip(w, h, &img);
        let secs = t.elapsed().as_secs_f64();
        let ratio = (2 * w * h) as f64 / bytes as f64;
        std::println!(
            "DeltaRice encode+decode+compare of {w}x{h}: {:.2} ms ({:.0} Msamples/s)",
            secs * 1e3,
            (w * h) as f64 / secs / 1e6
        );
        std::println!(
            "DeltaRice on a smooth 10-bit {w}x{h} plane: {} -> {bytes} bytes, ratio {ratio:.2}:1",
            2 * w * h
        );
        assert!(ratio > 3.0, "ratio {ratio}");
    }

    #[test]
    fn garbage_never_panics() {
        let mut rng = XorShift::new(99);
        let mut dst16 = vec![0u16; 64 * 4];
        let mut dst8 = vec![0u8; 64 * 4];
        let mut ok = 0;
        for i in 0..20_000 {
            let len = (rng.next_u32() % 600) as usize;
            let mut src: Vec<u8> = (0..len).map(|_| rng.next_u32() as u8).collect();
            if i % 2 == 0 {
                // Bias towards small modes so more of the decoder is reached.
                for b in src.iter_mut() {
                    *b &= 0x3f;
                }
            }
            let (w, h) = (1 + (rng.next_u32() % 64) as usize, 1 + (rng.next_u32() % 4) as usize);
            ok += decode_u16(w, h, &src, &mut dst16[..w * h]).is_ok() as u32;
            let _ = decode_u8(w, h, &src, &mut dst8[..w * h]);
        }
        // Wrong destination size is an error, not a panic.
        assert!(decode_u16(3, 3, &[0; 10], &mut dst16[..8]).is_err());
        assert!(decode_u16(usize::MAX, 2, &[0; 10], &mut dst16[..8]).is_err());
        std::println!("{ok} of 20000 garbage inputs happened to decode");
    }

    #[test]
    fn truncation_and_trailing_bytes_are_errors() {
        let img: Vec<u16> = (0..300).map(|i| (i * 7 % 1000) as u16).collect();
        let mut enc = Vec::new();
        encode_u16(30, 10, &img, &mut enc);
        let mut dst = vec![0u16; 300];
        for cut in 0..enc.len() {
            assert!(decode_u16(30, 10, &enc[..cut], &mut dst).is_err(), "cut {cut}");
        }
        enc.push(0);
        assert!(decode_u16(30, 10, &enc, &mut dst).is_err());
    }
}
