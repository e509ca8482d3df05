//! Messages, their payload layouts, framing, and the stateful [`Encoder`] / [`Decoder`].

use alloc::format;
use alloc::string::String;
use alloc::vec::Vec;

use super::codec::{self, Codec};
use super::crc::{crc32c, Crc32c};
use super::error::TypeName;
use super::ProtoError;

/// Bytes in a frame header: type u8, flags u8, reserved u16, sequence u32, length u32.
pub const FRAME_HEADER_LEN: usize = 12;
/// Bytes after the payload: CRC32C u32 LE over header and payload.
pub const FRAME_TRAILER_LEN: usize = 4;
/// Largest payload a frame may announce (1 GiB); longer is refused before allocating.
pub const MAX_PAYLOAD: u32 = 1 << 30;
/// Longest calibration id, in bytes of UTF-8.
pub const MAX_CALIBRATION_ID: usize = 255;
/// The cube sample value reserved for "no value" (NaN reflectance).
pub const NO_VALUE: u16 = u16::MAX;
/// Default reflectance per count: 1.0 reflectance is 32768, leaving headroom up to ~2.0.
pub const DEFAULT_SCALE: f32 = 1.0 / 32768.0;

/// The message type byte of a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum MessageType {
    Descriptor = 1,
    Cube = 2,
    Mask = 3,
    Correspondence = 4,
    Depth = 5,
    Stats = 6,
    End = 7,
}

impl MessageType {
    pub fn from_u8(v: u8) -> Option<MessageType> {
        use MessageType::*;
        Some(match v {
            1 => Descriptor,
            2 => Cube,
            3 => Mask,
            4 => Correspondence,
            5 => Depth,
            6 => Stats,
            7 => End,
            _ => return None,
        })
    }
}

/// What a stream carries; sent first, and again whenever it changes.
///
/// Payload (little-endian), offsets in bytes, `B` = bands, `F` = fwhm count, `L` = id length:
///
/// | offset      | size | field |
/// |------------:|-----:|-------|
/// | 0           | 4    | width, u32 (> 0) |
/// | 4           | 4    | height, u32 (> 0) |
/// | 8           | 2    | bands `B`, u16 (> 0) |
/// | 10          | 2    | fwhm count `F`, u16 (0 or `B`) |
/// | 12          | 1    | codec for planes, u8 ([`Codec`]) |
/// | 13          | 1    | calibration id length `L`, u8 |
/// | 14          | 2    | reserved, 0 |
/// | 16          | 4    | scale, f32 (finite, > 0): reflectance = sample * scale |
/// | 20          | 4B   | wavelength_nm, f32 x B (band centres) |
/// | 20+4B       | 4F   | fwhm_nm, f32 x F |
/// | 20+4B+4F    | L    | calibration id, UTF-8 |
/// | 20+4B+4F+L  | 4    | description length `D`, u32 |
/// | 24+4B+4F+L  | D    | description, UTF-8 |
///
/// Bytes after the description are ignored (room for a later minor version).
#[derive(Clone, Debug, PartialEq, Default)]
pub struct StreamDescriptor {
    pub width: u32,
    pub height: u32,
    /// Band centres; `bands = wavelength_nm.len()`. Order is the cube's band order.
    pub wavelength_nm: Vec<f32>,
    /// Band widths (empty when unknown, else one per band).
    pub fwhm_nm: Vec<f32>,
    /// Reflectance per count.
    pub scale: f32,
    /// Which calibration produced the cube (<= 255 bytes).
    pub calibration_id: String,
    /// Codec of cube and mask planes.
    pub codec: Codec,
    /// Free text.
    pub description: String,
}

impl StreamDescriptor {
    pub fn bands(&self) -> usize {
        self.wavelength_nm.len()
    }

    /// `width * height` (pixels per plane).
    pub fn plane_len(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// Checks the invariants the wire needs; the message says which field is wrong.
    pub fn validate(&self) -> Result<(), String> {
        if self.width == 0 || self.height == 0 {
            return Err(format!("size {}x{} is empty", self.width, self.height));
        }
        let bands = self.bands();
        if bands == 0 || bands > u16::MAX as usize {
            return Err(format!("{bands} bands, must be 1..=65535"));
        }
        if !self.fwhm_nm.is_empty() && self.fwhm_nm.len() != bands {
            return Err(format!("{} fwhm values for {bands} bands", self.fwhm_nm.len()));
        }
        if !(self.scale.is_finite() && self.scale > 0.0) {
            return Err(format!("scale {} is not finite and positive", self.scale));
        }
        if self.calibration_id.len() > MAX_CALIBRATION_ID {
            return Err(format!(
                "calibration id is {} bytes, at most {MAX_CALIBRATION_ID}",
                self.calibration_id.len()
            ));
        }
        let raw = (self.width as u64) * (self.height as u64) * (bands as u64) * 2 + 64;
        if raw > MAX_PAYLOAD as u64 {
            return Err(format!(
                "a raw {}x{}x{bands} cube is {raw} bytes, more than the {MAX_PAYLOAD} a frame may carry",
                self.width, self.height
            ));
        }
        if self.description.len() as u64 + 4 * 2 * bands as u64 + 512 > MAX_PAYLOAD as u64 {
            return Err("description is too long for one frame".into());
        }
        Ok(())
    }
}

/// One fused cube.
///
/// Payload (little-endian):
///
/// | offset | size | field |
/// |-------:|-----:|-------|
/// | 0      | 8    | frame_index, u64 |
/// | 8      | 8    | vis_frame_id, u64 |
/// | 16     | 8    | nir_frame_id, u64 |
/// | 24     | 8    | vis_timestamp_ns, u64 |
/// | 32     | 8    | nir_timestamp_ns, u64 |
/// | 40     | 2    | bands, u16 (must equal the descriptor's) |
/// | 42     | 1    | codec, u8 ([`Codec`]) |
/// | 43     | 1    | reserved, 0 |
/// | 44     | ...  | planes: `Raw`: `bands*height*width` u16 LE, BSQ; `DeltaRice`: per band, a u32 byte count then that band's bitstream |
#[derive(Clone, Debug, PartialEq, Eq, Default)]
pub struct CubeFrame {
    pub frame_index: u64,
    pub vis_frame_id: u64,
    pub nir_frame_id: u64,
    pub vis_timestamp_ns: u64,
    pub nir_timestamp_ns: u64,
    /// BSQ: `samples[band * height * width + y * width + x]`; [`NO_VALUE`] is NaN.
    pub samples: Vec<u16>,
}

/// Which pixels of a frame are valid.
///
/// Payload: frame_index u64 (0), codec u8 (8), reserved 3 bytes (9), then the plane:
/// `Raw`: `height*width` bytes; `DeltaRice`: u32 byte count then the bitstream of the
/// plane widened to u16.
#[derive(Clone, Debug, PartialEq, Eq, Default)]
pub struct MaskFrame {
    pub frame_index: u64,
    /// `height * width`, row-major: 0 invalid, 255 valid.
    pub valid: Vec<u8>,
}

/// A float image with interleaved channels.
///
/// Payload: frame_index u64 (0), channels u8 (8), reserved 3 bytes (9), then
/// `height*width*channels` f32 LE, row-major, channels interleaved (12). NaN is "unknown".
#[derive(Clone, Debug, PartialEq, Default)]
pub struct FloatFrame {
    pub frame_index: u64,
    pub channels: u8,
    pub data: Vec<f32>,
}

/// Stream counters.
///
/// Payload: a sequence of u64 LE counters in this order: frames_sent, frames_dropped,
/// pairing_failures. A reader takes the counters it knows, reads missing ones as 0 and
/// ignores extra ones (a later minor version may append counters). Length is a multiple of 8.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct StreamStats {
    pub frames_sent: u64,
    pub frames_dropped: u64,
    pub pairing_failures: u64,
}

/// A message on the stream. One fused frame is sent as `Cube`, `Mask`, `Correspondence`,
/// `Depth`, all with the same `frame_index`.
#[derive(Clone, Debug, PartialEq)]
pub enum Message {
    Descriptor(StreamDescriptor),
    Cube(CubeFrame),
    Mask(MaskFrame),
    /// NIR-to-VIS correspondence: 2 channels (x, y in VIS pixels), NaN unknown.
    Correspondence(FloatFrame),
    /// Depth in metres, 1 channel, NaN unknown.
    Depth(FloatFrame),
    Stats(StreamStats),
    /// Clean end of stream; payload empty.
    End,
}

impl Message {
    pub fn kind(&self) -> MessageType {
        match self {
            Message::Descriptor(_) => MessageType::Descriptor,
            Message::Cube(_) => MessageType::Cube,
            Message::Mask(_) => MessageType::Mask,
            Message::Correspondence(_) => MessageType::Correspondence,
            Message::Depth(_) => MessageType::Depth,
            Message::Stats(_) => MessageType::Stats,
            Message::End => MessageType::End,
        }
    }

    /// The frame a per-frame message belongs to.
    pub fn frame_index(&self) -> Option<u64> {
        match self {
            Message::Cube(c) => Some(c.frame_index),
            Message::Mask(m) => Some(m.frame_index),
            Message::Correspondence(f) | Message::Depth(f) => Some(f.frame_index),
            _ => None,
        }
    }
}

/// Quantises reflectance to wire samples: `round(v / scale)` clamped to 0..=65534; NaN and
/// infinities become [`NO_VALUE`].
///
/// # Panics
/// If the slices differ in length.
pub fn quantize_reflectance(src: &[f32], scale: f32, dst: &mut [u16]) {
    assert_eq!(src.len(), dst.len(), "quantize_reflectance: slice lengths differ");
    let inv = 1.0 / scale as f64;
    for (d, &v) in dst.iter_mut().zip(src) {
        *d = if !v.is_finite() {
            NO_VALUE
        } else {
            let x = v as f64 * inv;
            if x >= 65534.0 {
                65534
            } else if x > 0.0 {
                (x + 0.5) as u16
            } else {
                0
            }
        };
    }
}

/// Reflectance from wire samples: `sample * scale`, [`NO_VALUE`] is NaN.
///
/// # Panics
/// If the slices differ in length.
pub fn dequantize_reflectance(src: &[u16], scale: f32, dst: &mut [f32]) {
    assert_eq!(src.len(), dst.len(), "dequantize_reflectance: slice lengths differ");
    for (d, &s) in dst.iter_mut().zip(src) {
        *d = if s == NO_VALUE { f32::NAN } else { s as f32 * scale };
    }
}

// ---------------------------------------------------------------------------------------
// Encoding
// ---------------------------------------------------------------------------------------

fn invalid(what: String) -> ProtoError {
    ProtoError::InvalidMessage { what }
}

fn put_plane_u16(codec: Codec, width: usize, height: usize, plane: &[u16], out: &mut Vec<u8>) {
    match codec {
        Codec::Raw => {
            out.reserve(plane.len() * 2);
            for &s in plane {
                out.extend_from_slice(&s.to_le_bytes());
            }
        }
        Codec::DeltaRice => {
            let at = out.len();
            out.extend_from_slice(&[0; 4]);
            codec::encode_u16(width, height, plane, out);
            let n = (out.len() - at - 4) as u32;
            out[at..at + 4].copy_from_slice(&n.to_le_bytes());
        }
    }
}

fn put_payload(msg: &Message, codec: Codec, width: usize, height: usize, out: &mut Vec<u8>) -> Result<(), ProtoError> {
    let n = width
        .checked_mul(height)
        .ok_or_else(|| invalid(format!("size {width}x{height} overflows")))?;
    match msg {
        Message::Descriptor(d) => {
            d.validate().map_err(|e| invalid(format!("descriptor: {e}")))?;
            out.extend_from_slice(&d.width.to_le_bytes());
            out.extend_from_slice(&d.height.to_le_bytes());
            out.extend_from_slice(&(d.bands() as u16).to_le_bytes());
            out.extend_from_slice(&(d.fwhm_nm.len() as u16).to_le_bytes());
            out.push(d.codec as u8);
            out.push(d.calibration_id.len() as u8);
            out.extend_from_slice(&[0, 0]);
            out.extend_from_slice(&d.scale.to_le_bytes());
            for v in d.wavelength_nm.iter().chain(&d.fwhm_nm) {
                out.extend_from_slice(&v.to_le_bytes());
            }
            out.extend_from_slice(d.calibration_id.as_bytes());
            out.extend_from_slice(&(d.description.len() as u32).to_le_bytes());
            out.extend_from_slice(d.description.as_bytes());
        }
        Message::Cube(c) => {
            if n == 0 || c.samples.is_empty() || c.samples.len() % n != 0 {
                return Err(invalid(format!(
                    "cube {} has {} samples, not a whole number of {width}x{height} bands",
                    c.frame_index,
                    c.samples.len()
                )));
            }
            let bands = c.samples.len() / n;
            if bands > u16::MAX as usize {
                return Err(invalid(format!("cube {} has {bands} bands", c.frame_index)));
            }
            for v in [
                c.frame_index,
                c.vis_frame_id,
                c.nir_frame_id,
                c.vis_timestamp_ns,
                c.nir_timestamp_ns,
            ] {
                out.extend_from_slice(&v.to_le_bytes());
            }
            out.extend_from_slice(&(bands as u16).to_le_bytes());
            out.push(codec as u8);
            out.push(0);
            for plane in c.samples.chunks_exact(n) {
                put_plane_u16(codec, width, height, plane, out);
            }
        }
        Message::Mask(m) => {
            if m.valid.len() != n {
                return Err(invalid(format!(
                    "mask {} has {} pixels, {width}x{height} expected",
                    m.frame_index,
                    m.valid.len()
                )));
            }
            out.extend_from_slice(&m.frame_index.to_le_bytes());
            out.extend_from_slice(&[codec as u8, 0, 0, 0]);
            match codec {
                Codec::Raw => out.extend_from_slice(&m.valid),
                Codec::DeltaRice => {
                    let at = out.len();
                    out.extend_from_slice(&[0; 4]);
                    codec::encode_u8(width, height, &m.valid, out);
                    let len = (out.len() - at - 4) as u32;
                    out[at..at + 4].copy_from_slice(&len.to_le_bytes());
                }
            }
        }
        Message::Correspondence(f) | Message::Depth(f) => {
            let want = if matches!(msg, Message::Depth(_)) { 1 } else { 2 };
            if f.channels != want || f.data.len() != n * want as usize {
                return Err(invalid(format!(
                    "{:?} {} has {} channel(s) and {} values; {want} channel(s) of {width}x{height} expected",
                    msg.kind(),
                    f.frame_index,
                    f.channels,
                    f.data.len()
                )));
            }
            out.extend_from_slice(&f.frame_index.to_le_bytes());
            out.extend_from_slice(&[f.channels, 0, 0, 0]);
            out.reserve(f.data.len() * 4);
            for v in &f.data {
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
        Message::Stats(s) => {
            for v in [s.frames_sent, s.frames_dropped, s.pairing_failures] {
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
        Message::End => {}
    }
    Ok(())
}

/// Appends one frame carrying `msg` to `out`: header, payload, CRC32C.
///
/// `width`/`height` are the descriptor's (they size the planes; a `Descriptor` message
/// uses its own), `codec_for_planes` compresses cube and mask planes, `seq` is the frame's
/// sequence number. On error `out` is left as it was.
pub fn encode_message(
    msg: &Message,
    codec_for_planes: Codec,
    width: usize,
    height: usize,
    seq: u32,
    out: &mut Vec<u8>,
) -> Result<(), ProtoError> {
    let start = out.len();
    out.extend_from_slice(&[msg.kind() as u8, 0, 0, 0]);
    out.extend_from_slice(&seq.to_le_bytes());
    out.extend_from_slice(&[0; 4]);
    if let Err(e) = put_payload(msg, codec_for_planes, width, height, out) {
        out.truncate(start);
        return Err(e);
    }
    let len = out.len() - start - FRAME_HEADER_LEN;
    if len > MAX_PAYLOAD as usize {
        out.truncate(start);
        return Err(invalid(format!(
            "{:?} payload is {len} bytes, more than {MAX_PAYLOAD}",
            msg.kind()
        )));
    }
    out[start + 8..start + 12].copy_from_slice(&(len as u32).to_le_bytes());
    let crc = crc32c(&out[start..]);
    out.extend_from_slice(&crc.to_le_bytes());
    Ok(())
}

/// Frames messages for one stream: holds the descriptor and the next sequence number.
#[derive(Clone, Debug)]
pub struct Encoder {
    descriptor: StreamDescriptor,
    seq: u32,
}

impl Encoder {
    /// An encoder for a stream described by `descriptor` (checked here). Nothing is
    /// written: send [`Encoder::encode_descriptor`] first.
    pub fn new(descriptor: StreamDescriptor) -> Result<Encoder, ProtoError> {
        descriptor.validate().map_err(|e| invalid(format!("descriptor: {e}")))?;
        Ok(Encoder { descriptor, seq: 0 })
    }

    pub fn descriptor(&self) -> &StreamDescriptor {
        &self.descriptor
    }

    /// The sequence number of the next frame.
    pub fn seq(&self) -> u32 {
        self.seq
    }

    /// Appends the Descriptor frame.
    pub fn encode_descriptor(&mut self, out: &mut Vec<u8>) -> Result<(), ProtoError> {
        let d = self.descriptor.clone();
        self.encode(&Message::Descriptor(d), out)
    }

    /// Appends one frame for `msg`. Planes are checked against the descriptor; a
    /// `Descriptor` message replaces it for the frames that follow.
    pub fn encode(&mut self, msg: &Message, out: &mut Vec<u8>) -> Result<(), ProtoError> {
        let d = match msg {
            Message::Descriptor(d) => {
                d.validate().map_err(|e| invalid(format!("descriptor: {e}")))?;
                d
            }
            _ => &self.descriptor,
        };
        if let Message::Cube(c) = msg {
            let want = d.plane_len() * d.bands();
            if c.samples.len() != want {
                return Err(invalid(format!(
                    "cube {} has {} samples, the descriptor's {}x{}x{} needs {want}",
                    c.frame_index,
                    c.samples.len(),
                    d.width,
                    d.height,
                    d.bands()
                )));
            }
        }
        encode_message(msg, d.codec, d.width as usize, d.height as usize, self.seq, out)?;
        if let Message::Descriptor(d) = msg {
            if *d != self.descriptor {
                self.descriptor = d.clone();
            }
        }
        self.seq = self.seq.wrapping_add(1);
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------
// Decoding
// ---------------------------------------------------------------------------------------

/// A frame header as it appears on the wire (fields not yet judged).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FrameHeader {
    pub msg_type: u8,
    pub flags: u8,
    pub reserved: u16,
    pub seq: u32,
    pub len: u32,
}

impl FrameHeader {
    pub fn parse(b: &[u8; FRAME_HEADER_LEN]) -> FrameHeader {
        FrameHeader {
            msg_type: b[0],
            flags: b[1],
            reserved: u16::from_le_bytes([b[2], b[3]]),
            seq: u32::from_le_bytes([b[4], b[5], b[6], b[7]]),
            len: u32::from_le_bytes([b[8], b[9], b[10], b[11]]),
        }
    }

    /// Whole frame length (header, payload, CRC).
    pub fn frame_len(&self) -> usize {
        FRAME_HEADER_LEN + self.len as usize + FRAME_TRAILER_LEN
    }
}

/// Little-endian payload reader; every read is bounds-checked.
struct Rd<'a> {
    b: &'a [u8],
    pos: usize,
}

impl<'a> Rd<'a> {
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], String> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.b.len()).ok_or_else(|| {
            format!(
                "payload ends in {what}: needs {n} bytes at offset {}, has {}",
                self.pos,
                self.b.len()
            )
        })?;
        let s = &self.b[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    fn u8(&mut self, what: &str) -> Result<u8, String> {
        Ok(self.take(1, what)?[0])
    }
    fn u16(&mut self, what: &str) -> Result<u16, String> {
        let s = self.take(2, what)?;
        Ok(u16::from_le_bytes([s[0], s[1]]))
    }
    fn u32(&mut self, what: &str) -> Result<u32, String> {
        let s = self.take(4, what)?;
        Ok(u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
    }
    fn u64(&mut self, what: &str) -> Result<u64, String> {
        let s = self.take(8, what)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(s);
        Ok(u64::from_le_bytes(a))
    }
    fn f32(&mut self, what: &str) -> Result<f32, String> {
        Ok(f32::from_bits(self.u32(what)?))
    }
    fn rest(&self) -> usize {
        self.b.len() - self.pos
    }
    fn done(&self, what: &str) -> Result<(), String> {
        if self.rest() != 0 {
            return Err(format!("{} bytes left over after the {what}", self.rest()));
        }
        Ok(())
    }
    fn zero(&mut self, n: usize) -> Result<(), String> {
        if self.take(n, "reserved bytes")?.iter().any(|&b| b != 0) {
            return Err(format!("reserved bytes at offset {} are not zero", self.pos - n));
        }
        Ok(())
    }
}

fn utf8(b: &[u8], what: &str) -> Result<String, String> {
    core::str::from_utf8(b)
        .map(String::from)
        .map_err(|e| format!("{what} is not UTF-8: {e}"))
}

fn read_descriptor(r: &mut Rd<'_>) -> Result<StreamDescriptor, String> {
    let width = r.u32("width")?;
    let height = r.u32("height")?;
    let bands = r.u16("bands")? as usize;
    let fwhm_n = r.u16("fwhm count")? as usize;
    let codec_b = r.u8("codec")?;
    let codec = Codec::from_u8(codec_b).ok_or_else(|| format!("unknown codec {codec_b}"))?;
    let id_len = r.u8("calibration id length")? as usize;
    r.zero(2)?;
    let scale = r.f32("scale")?;
    let mut wavelength_nm = Vec::with_capacity(bands.min(r.rest() / 4));
    for _ in 0..bands {
        wavelength_nm.push(r.f32("wavelengths")?);
    }
    let mut fwhm_nm = Vec::with_capacity(fwhm_n.min(r.rest() / 4));
    for _ in 0..fwhm_n {
        fwhm_nm.push(r.f32("fwhm")?);
    }
    let calibration_id = utf8(r.take(id_len, "calibration id")?, "calibration id")?;
    let d_len = r.u32("description length")? as usize;
    let description = utf8(r.take(d_len, "description")?, "description")?;
    // Bytes after the description are a later minor's additions: ignored.
    let d = StreamDescriptor {
        width,
        height,
        wavelength_nm,
        fwhm_nm,
        scale,
        calibration_id,
        codec,
        description,
    };
    d.validate()?;
    Ok(d)
}

fn read_codec(r: &mut Rd<'_>) -> Result<Codec, String> {
    let b = r.u8("codec")?;
    Codec::from_u8(b).ok_or_else(|| format!("unknown codec {b}"))
}

fn read_cube(r: &mut Rd<'_>, d: &StreamDescriptor, c: &mut CubeFrame) -> Result<(), String> {
    c.frame_index = r.u64("frame_index")?;
    c.vis_frame_id = r.u64("vis_frame_id")?;
    c.nir_frame_id = r.u64("nir_frame_id")?;
    c.vis_timestamp_ns = r.u64("vis_timestamp_ns")?;
    c.nir_timestamp_ns = r.u64("nir_timestamp_ns")?;
    let bands = r.u16("bands")? as usize;
    if bands != d.bands() {
        return Err(format!("cube has {bands} bands, the descriptor {}", d.bands()));
    }
    let codec = read_codec(r)?;
    r.zero(1)?;
    let (w, h) = (d.width as usize, d.height as usize);
    let n = w * h;
    let total = n * bands; // validated by the descriptor to fit MAX_PAYLOAD / 2
    match codec {
        Codec::Raw => {
            if r.rest() != total * 2 {
                return Err(format!(
                    "raw cube needs {} bytes of samples, has {}",
                    total * 2,
                    r.rest()
                ));
            }
            let b = r.take(total * 2, "samples")?;
            c.samples.clear();
            c.samples
                .extend(b.chunks_exact(2).map(|p| u16::from_le_bytes([p[0], p[1]])));
        }
        Codec::DeltaRice => {
            // Every sample costs at least one bit: bound the allocation by what arrived.
            if total.div_ceil(8) > r.rest() {
                return Err(format!("{} bytes cannot hold {total} compressed samples", r.rest()));
            }
            c.samples.clear();
            c.samples.resize(total, 0);
            for (band, plane) in c.samples.chunks_exact_mut(n).enumerate() {
                let len = r.u32("band byte count")? as usize;
                let bits = r.take(len, "band bitstream")?;
                codec::decode_u16(w, h, bits, plane).map_err(|e| format!("band {band}: {e}"))?;
            }
            r.done("last band")?;
        }
    }
    Ok(())
}

fn read_mask(r: &mut Rd<'_>, d: &StreamDescriptor, m: &mut MaskFrame) -> Result<(), String> {
    m.frame_index = r.u64("frame_index")?;
    let codec = read_codec(r)?;
    r.zero(3)?;
    let (w, h) = (d.width as usize, d.height as usize);
    let n = w * h;
    m.valid.clear();
    match codec {
        Codec::Raw => {
            if r.rest() != n {
                return Err(format!("raw mask needs {n} bytes, has {}", r.rest()));
            }
            m.valid.extend_from_slice(r.take(n, "mask")?);
        }
        Codec::DeltaRice => {
            let len = r.u32("mask byte count")? as usize;
            let bits = r.take(len, "mask bitstream")?;
            if n.div_ceil(8) > bits.len() {
                return Err(format!("{} bytes cannot hold {n} compressed samples", bits.len()));
            }
            m.valid.resize(n, 0);
            codec::decode_u8(w, h, bits, &mut m.valid).map_err(|e| format!("mask: {e}"))?;
            r.done("mask")?;
        }
    }
    Ok(())
}

fn read_float(r: &mut Rd<'_>, d: &StreamDescriptor, want: u8, f: &mut FloatFrame) -> Result<(), String> {
    f.frame_index = r.u64("frame_index")?;
    f.channels = r.u8("channels")?;
    if f.channels != want {
        return Err(format!("{} channel(s), expected {want}", f.channels));
    }
    r.zero(3)?;
    let count = d.plane_len() * want as usize;
    if r.rest() != count * 4 {
        return Err(format!("needs {} bytes of f32, has {}", count * 4, r.rest()));
    }
    let b = r.take(count * 4, "data")?;
    f.data.clear();
    f.data
        .extend(b.chunks_exact(4).map(|p| f32::from_le_bytes([p[0], p[1], p[2], p[3]])));
    Ok(())
}

/// Decodes frames of one stream: checks CRC, sequence and layout, and learns the
/// descriptor that sizes the planes. Pure: give it bytes, get messages.
#[derive(Clone, Debug, Default)]
pub struct Decoder {
    descriptor: Option<StreamDescriptor>,
    next_seq: u32,
    frames: u64,
}

impl Decoder {
    pub fn new() -> Decoder {
        Decoder::default()
    }

    /// The descriptor in force (from the latest Descriptor message).
    pub fn descriptor(&self) -> Option<&StreamDescriptor> {
        self.descriptor.as_ref()
    }

    /// The sequence number the next frame must carry.
    pub fn next_seq(&self) -> u32 {
        self.next_seq
    }

    /// Frames decoded so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Checks a frame header before the rest is read: refuses an oversize length, so a
    /// reader can allocate `header.frame_len()` safely after this.
    pub fn check_header(&self, header: &FrameHeader) -> Result<(), ProtoError> {
        if header.len > MAX_PAYLOAD {
            return Err(ProtoError::Oversize {
                seq: self.next_seq,
                msg_type: header.msg_type,
                len: header.len,
                max: MAX_PAYLOAD,
            });
        }
        Ok(())
    }

    /// Decodes the frame at the start of `bytes`; returns the message and the bytes it took.
    pub fn decode(&mut self, bytes: &[u8]) -> Result<(Message, usize), ProtoError> {
        let mut msg = Message::End;
        let n = self.decode_into(bytes, &mut msg)?;
        Ok((msg, n))
    }

    /// [`Decoder::decode`] into `msg`, reusing its buffers when it holds the same kind of
    /// message. On error the decoder's state is unchanged and `msg` is unspecified.
    pub fn decode_into(&mut self, bytes: &[u8], msg: &mut Message) -> Result<usize, ProtoError> {
        let seq = self.next_seq;
        let Some(hb) = bytes.first_chunk::<FRAME_HEADER_LEN>() else {
            return Err(ProtoError::Truncated {
                seq,
                part: "header",
                have: bytes.len(),
                need: FRAME_HEADER_LEN,
            });
        };
        let h = FrameHeader::parse(hb);
        self.check_header(&h)?;
        let total = h.frame_len();
        if bytes.len() < total {
            let body = bytes.len() - FRAME_HEADER_LEN;
            let part = if body < h.len as usize { "payload" } else { "CRC" };
            return Err(ProtoError::Truncated {
                seq,
                part,
                have: bytes.len(),
                need: total,
            });
        }
        let covered = &bytes[..total - FRAME_TRAILER_LEN];
        let t = &bytes[total - FRAME_TRAILER_LEN..total];
        let stored = u32::from_le_bytes([t[0], t[1], t[2], t[3]]);
        let mut crc = Crc32c::new();
        crc.update(covered);
        let computed = crc.finish();
        if stored != computed {
            return Err(ProtoError::BadCrc {
                seq,
                msg_type: h.msg_type,
                stored,
                computed,
            });
        }
        let bad_header = |what| ProtoError::BadHeader {
            seq,
            msg_type: h.msg_type,
            what,
        };
        if h.reserved != 0 {
            return Err(bad_header("reserved field is not zero"));
        }
        if h.flags != 0 {
            return Err(bad_header("unknown flags set"));
        }
        let kind = MessageType::from_u8(h.msg_type).ok_or(ProtoError::UnknownType {
            seq,
            msg_type: h.msg_type,
        })?;
        if h.seq != seq {
            return Err(ProtoError::SequenceGap {
                expected: seq,
                got: h.seq,
                msg_type: h.msg_type,
            });
        }
        let payload = &covered[FRAME_HEADER_LEN..];
        let mut r = Rd { b: payload, pos: 0 };
        let bad = |what: String| ProtoError::BadPayload {
            seq,
            msg_type: h.msg_type,
            what,
        };
        let need_desc = || {
            self.descriptor.as_ref().ok_or(ProtoError::NoDescriptor {
                seq,
                msg_type: h.msg_type,
            })
        };
        let old = core::mem::replace(msg, Message::End);
        let mut new_descriptor = None;
        *msg = match kind {
            MessageType::Descriptor => {
                let d = read_descriptor(&mut r).map_err(bad)?;
                new_descriptor = Some(d.clone());
                Message::Descriptor(d)
            }
            MessageType::Cube => {
                let d = need_desc()?;
                let mut c = match old {
                    Message::Cube(c) => c,
                    _ => CubeFrame::default(),
                };
                read_cube(&mut r, d, &mut c).map_err(bad)?;
                Message::Cube(c)
            }
            MessageType::Mask => {
                let d = need_desc()?;
                let mut m = match old {
                    Message::Mask(m) => m,
                    _ => MaskFrame::default(),
                };
                read_mask(&mut r, d, &mut m).map_err(bad)?;
                Message::Mask(m)
            }
            MessageType::Correspondence | MessageType::Depth => {
                let d = need_desc()?;
                let mut f = match old {
                    Message::Correspondence(f) | Message::Depth(f) => f,
                    _ => FloatFrame::default(),
                };
                if kind == MessageType::Depth {
                    read_float(&mut r, d, 1, &mut f).map_err(bad)?;
                    Message::Depth(f)
                } else {
                    read_float(&mut r, d, 2, &mut f).map_err(bad)?;
                    Message::Correspondence(f)
                }
            }
            MessageType::Stats => {
                if payload.len() % 8 != 0 {
                    return Err(bad(format!(
                        "{} bytes is not a whole number of u64 counters",
                        payload.len()
                    )));
                }
                let mut c = [0u64; 3];
                for v in c.iter_mut().take(payload.len() / 8) {
                    *v = r.u64("counter").map_err(bad)?;
                }
                Message::Stats(StreamStats {
                    frames_sent: c[0],
                    frames_dropped: c[1],
                    pairing_failures: c[2],
                })
            }
            MessageType::End => {
                r.done("End message (must be empty)").map_err(bad)?;
                Message::End
            }
        };
        if let Some(d) = new_descriptor {
            self.descriptor = Some(d);
        }
        self.next_seq = seq.wrapping_add(1);
        self.frames += 1;
        Ok(total)
    }
}

impl core::fmt::Display for MessageType {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        core::fmt::Display::fmt(&TypeName(*self as u8), f)
    }
}
