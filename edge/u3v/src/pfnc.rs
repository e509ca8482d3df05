//! PFNC (GenICam Pixel Format Naming Convention) codes for the monochrome formats the cameras send, and
//! unpacking into `u16` (and packing from it, for the simulator).
//!
//! A PFNC code is `0xCCBBIIII`: CC = 0x01 mono / 0x02 colour, BB = bits occupied per pixel, IIII = id.
//! Codes: the AIA-contributed Wireshark dissector `packet-u3v.c` (`PFNC_U3V_*`), which lists every one
//! below with these values.
//!
//! Packing: unpacked formats (Mono10, Mono12, Mono16) hold each pixel in a little-endian u16, value in the
//! low bits. The `p` formats (Mono10p, Mono12p) are one LSB-first bit stream: pixel `i` occupies bits
//! `[i*n, i*n+n)` counting from bit 0 of byte 0 (Mono10p: 4 pixels in 5 bytes; Mono12p: 2 in 3).
//!
//! Lines: with `padding_x == 0` the image is one continuous stream of `width * height` pixels (so a
//! packed line need not end on a byte boundary). With `padding_x > 0` every line is
//! `ceil(width * bits / 8) + padding_x` bytes and starts on a byte boundary.

use crate::Error;

/// A PFNC pixel format code.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct PixelFormat(pub u32);

impl PixelFormat {
    /// 8-bit monochrome.
    pub const MONO8: Self = Self(0x0108_0001);
    /// 10-bit monochrome, unpacked into 16 bits (LSB aligned).
    pub const MONO10: Self = Self(0x0110_0003);
    /// 10-bit monochrome, LSB-first packed (5 bytes per 4 pixels).
    pub const MONO10P: Self = Self(0x010A_0046);
    /// 12-bit monochrome, unpacked into 16 bits.
    pub const MONO12: Self = Self(0x0110_0005);
    /// 12-bit monochrome, LSB-first packed (3 bytes per 2 pixels).
    pub const MONO12P: Self = Self(0x010C_0047);
    /// 14-bit monochrome, unpacked into 16 bits (listed for recognition; unpacked like Mono16).
    pub const MONO14: Self = Self(0x0110_0025);
    /// 16-bit monochrome.
    pub const MONO16: Self = Self(0x0110_0007);
    /// GigE Vision style 10-bit packing (not LSB-first; listed so it is recognised, not unpacked).
    pub const MONO10_PACKED: Self = Self(0x010C_0004);
    /// GigE Vision style 12-bit packing (not unpacked).
    pub const MONO12_PACKED: Self = Self(0x010C_0006);

    /// Bits each pixel occupies in the stream (bits 23..16 of the code).
    pub const fn bits_per_pixel(self) -> u32 {
        (self.0 >> 16) & 0xFF
    }

    /// Significant bits of each pixel value (10 for Mono10 in its 16-bit container).
    pub const fn significant_bits(self) -> Option<u32> {
        Some(match self {
            Self::MONO8 => 8,
            Self::MONO10 | Self::MONO10P => 10,
            Self::MONO12 | Self::MONO12P => 12,
            Self::MONO14 => 14,
            Self::MONO16 => 16,
            _ => return None,
        })
    }

    pub const fn name(self) -> Option<&'static str> {
        Some(match self {
            Self::MONO8 => "Mono8",
            Self::MONO10 => "Mono10",
            Self::MONO10P => "Mono10p",
            Self::MONO12 => "Mono12",
            Self::MONO12P => "Mono12p",
            Self::MONO14 => "Mono14",
            Self::MONO16 => "Mono16",
            Self::MONO10_PACKED => "Mono10Packed",
            Self::MONO12_PACKED => "Mono12Packed",
            _ => return None,
        })
    }

    /// Looks a format up by its PFNC name (as GenICam `PixelFormat` enumeration entries spell it).
    pub fn from_name(name: &str) -> Option<Self> {
        [
            Self::MONO8,
            Self::MONO10,
            Self::MONO10P,
            Self::MONO12,
            Self::MONO12P,
            Self::MONO14,
            Self::MONO16,
            Self::MONO10_PACKED,
            Self::MONO12_PACKED,
        ]
        .into_iter()
        .find(|f| f.name() == Some(name))
    }

    const fn unpackable(self) -> bool {
        matches!(
            self,
            Self::MONO8 | Self::MONO10 | Self::MONO10P | Self::MONO12 | Self::MONO12P | Self::MONO14 | Self::MONO16
        )
    }
}

/// Bytes an image of this format and geometry takes in the payload.
pub fn image_size_bytes(format: PixelFormat, width: u32, height: u32, padding_x: u16) -> Result<usize, Error> {
    if !format.unpackable() {
        return Err(Error::UnsupportedPixelFormat(format.0));
    }
    let bits = format.bits_per_pixel() as u128;
    let (w, h) = (width as u128, height as u128);
    let total = if padding_x == 0 {
        (w * h * bits).div_ceil(8)
    } else {
        ((w * bits).div_ceil(8) + padding_x as u128) * h
    };
    usize::try_from(total).map_err(|_| Error::TooLarge {
        what: "image",
        field: "size",
        value: u64::try_from(total).unwrap_or(u64::MAX),
        max: usize::MAX as u64,
    })
}

/// Reads pixel `i` of a line/stream starting at bit 0 of `src`, for `bits` in 8, 10, 12, 16.
#[inline]
fn get(src: &[u8], bits: u32, i: usize) -> u16 {
    match bits {
        8 => src[i] as u16,
        16 => u16::from_le_bytes([src[2 * i], src[2 * i + 1]]),
        _ => {
            let bit = i * bits as usize;
            let byte = bit / 8;
            let shift = bit % 8;
            // 10- and 12-bit values span at most 2 bytes after the shift (shift + bits <= 7 + 12 < 24).
            let lo = src[byte] as u32;
            let hi = src.get(byte + 1).copied().unwrap_or(0) as u32;
            let v = ((hi << 8) | lo) >> shift;
            let v = if shift + bits as usize > 16 {
                v | ((src[byte + 2] as u32) << (16 - shift))
            } else {
                v
            };
            (v & ((1 << bits) - 1)) as u16
        }
    }
}

#[inline]
fn put(dst: &mut [u8], bits: u32, i: usize, v: u16) {
    match bits {
        8 => dst[i] = v as u8,
        16 => dst[2 * i..2 * i + 2].copy_from_slice(&v.to_le_bytes()),
        _ => {
            let mask = (1u32 << bits) - 1;
            let v = v as u32 & mask;
            let bit = i * bits as usize;
            let (byte, shift) = (bit / 8, bit % 8);
            let n = (shift + bits as usize).div_ceil(8);
            for k in 0..n {
                let m = ((mask << shift) >> (8 * k)) as u8;
                let b = ((v << shift) >> (8 * k)) as u8;
                dst[byte + k] = (dst[byte + k] & !m) | b;
            }
        }
    }
}

fn geometry(format: PixelFormat, width: u32, height: u32, padding_x: u16) -> Result<(u32, usize, usize), Error> {
    if !format.unpackable() {
        return Err(Error::UnsupportedPixelFormat(format.0));
    }
    let bits = format.bits_per_pixel();
    let n = (width as usize).checked_mul(height as usize).ok_or(Error::TooLarge {
        what: "image",
        field: "width * height",
        value: width as u64 * height as u64,
        max: usize::MAX as u64,
    })?;
    let line_bytes = if padding_x == 0 {
        0
    } else {
        (width as usize * bits as usize).div_ceil(8) + padding_x as usize
    };
    Ok((bits, n, line_bytes))
}

/// Unpacks a Mono8/10/10p/12/12p/14/16 image into `dst` (row-major, `width * height` values, raw
/// sensor values: a 10-bit pixel stays in 0..=1023). Extra bytes in `src` are ignored.
pub fn u16_from_mono(
    src: &[u8],
    format: PixelFormat,
    width: u32,
    height: u32,
    padding_x: u16,
    dst: &mut [u16],
) -> Result<(), Error> {
    let need = image_size_bytes(format, width, height, padding_x)?;
    let (bits, n, line_bytes) = geometry(format, width, height, padding_x)?;
    if src.len() < need {
        return Err(Error::Truncated {
            what: "image payload",
            need,
            got: src.len(),
        });
    }
    if dst.len() < n {
        return Err(Error::DestinationTooSmall {
            what: "unpacked image",
            need: n,
            got: dst.len(),
        });
    }
    if n == 0 {
        return Ok(());
    }
    if line_bytes == 0 {
        if bits == 10 {
            // Fast path: 4 pixels per 5 bytes.
            let full = n / 4;
            for (d, s) in dst[..full * 4].chunks_exact_mut(4).zip(src.chunks_exact(5)) {
                d[0] = s[0] as u16 | ((s[1] as u16 & 0x03) << 8);
                d[1] = (s[1] as u16 >> 2) | ((s[2] as u16 & 0x0F) << 6);
                d[2] = (s[2] as u16 >> 4) | ((s[3] as u16 & 0x3F) << 4);
                d[3] = (s[3] as u16 >> 6) | ((s[4] as u16) << 2);
            }
            for i in full * 4..n {
                dst[i] = get(src, bits, i);
            }
        } else {
            for (i, d) in dst[..n].iter_mut().enumerate() {
                *d = get(src, bits, i);
            }
        }
    } else {
        let w = width as usize;
        for (row, line) in dst[..n].chunks_exact_mut(w).enumerate() {
            let s = &src[row * line_bytes..(row + 1) * line_bytes];
            for (i, d) in line.iter_mut().enumerate() {
                *d = get(s, bits, i);
            }
        }
    }
    Ok(())
}

/// Packs `src` (`width * height` values; bits above the format's width are dropped) into `dst` in
/// `format`; padding bytes are zero. Returns the bytes written ([`image_size_bytes`]).
pub fn mono_from_u16(
    src: &[u16],
    format: PixelFormat,
    width: u32,
    height: u32,
    padding_x: u16,
    dst: &mut [u8],
) -> Result<usize, Error> {
    let need = image_size_bytes(format, width, height, padding_x)?;
    let (bits, n, line_bytes) = geometry(format, width, height, padding_x)?;
    if src.len() < n {
        return Err(Error::Truncated {
            what: "image values",
            need: n,
            got: src.len(),
        });
    }
    if dst.len() < need {
        return Err(Error::DestinationTooSmall {
            what: "packed image",
            need,
            got: dst.len(),
        });
    }
    dst[..need].fill(0);
    if n == 0 {
        return Ok(need);
    }
    if line_bytes == 0 && bits == 10 {
        // Fast path: 4 pixels into 5 bytes (LSB first), the rest one by one.
        let full = n / 4;
        for (d, s) in dst[..full * 5].chunks_exact_mut(5).zip(src[..full * 4].chunks_exact(4)) {
            let (a, b, c, e) = (s[0] & 0x3FF, s[1] & 0x3FF, s[2] & 0x3FF, s[3] & 0x3FF);
            d[0] = a as u8;
            d[1] = ((a >> 8) | (b << 2)) as u8;
            d[2] = ((b >> 6) | (c << 4)) as u8;
            d[3] = ((c >> 4) | (e << 6)) as u8;
            d[4] = (e >> 2) as u8;
        }
        for i in full * 4..n {
            put(dst, bits, i, src[i]);
        }
    } else if line_bytes == 0 && bits == 16 {
        for (d, &v) in dst[..2 * n].chunks_exact_mut(2).zip(&src[..n]) {
            d.copy_from_slice(&v.to_le_bytes());
        }
    } else if line_bytes == 0 {
        for (i, &v) in src[..n].iter().enumerate() {
            put(dst, bits, i, v);
        }
    } else {
        let w = width as usize;
        for (row, line) in src[..n].chunks_exact(w).enumerate() {
            let d = &mut dst[row * line_bytes..(row + 1) * line_bytes];
            for (i, &v) in line.iter().enumerate() {
                put(d, bits, i, v);
            }
        }
    }
    Ok(need)
}
