//! The U3V stream protocol: every block is a leader transfer, the payload transfers, and a trailer
//! transfer, on the streaming interface's bulk-in endpoint. All fields little endian.
//!
//! ```text
//! leader:  prefix "U3VL" u32 | reserved u16 | leader_size u16 | block_id u64 | reserved u16 | payload_type u16
//!          image / image-extended-chunk: timestamp u64 | pixel_format u32 | size_x u32 | size_y u32
//!                                        | offset_x u32 | offset_y u32 | padding_x u16 | reserved u16
//!          chunk:                        timestamp u64
//! trailer: prefix "U3VT" u32 | reserved u16 | trailer_size u16 | block_id u64 | status u16 | reserved u16
//!          | valid_payload_size u64
//!          image:                        size_y u32
//!          image-extended-chunk:         size_y u32 | chunk_layout_id u32
//!          chunk:                        chunk_layout_id u32
//! ```
//!
//! Sources: USB3 Vision 1.0 sec. 5.9 (stream protocol) as reflected in the AIA-contributed Wireshark
//! dissector `packet-u3v.c` (`dissect_u3v_stream_leader/trailer`), Aravis `src/arvuvsp.h` and cameleon
//! `device/src/u3v/protocol/stream.rs`; all three agree on the layouts above.

use crate::bytes::{Reader, Writer};
use crate::gencp::Status;
use crate::pfnc::PixelFormat;
use crate::Error;

/// Leader prefix: the bytes `"U3VL"` as a little-endian u32. (Wireshark `U3V_STREAM_LEADER_PREFIX`.)
pub const LEADER_PREFIX: u32 = 0x4C56_3355;
/// Trailer prefix: `"U3VT"`. (Wireshark `U3V_STREAM_TRAILER_PREFIX`.)
pub const TRAILER_PREFIX: u32 = 0x5456_3355;

/// Generic leader part: prefix, reserved, size, block id, reserved, payload type.
pub const LEADER_GENERIC_LEN: usize = 20;
/// Leader of an image or image-extended-chunk payload: generic part + 32 bytes.
pub const IMAGE_LEADER_LEN: usize = 52;
/// Leader of a chunk payload: generic part + timestamp.
pub const CHUNK_LEADER_LEN: usize = 28;
/// Generic trailer part: prefix, reserved, size, block id, status, reserved, valid payload size.
pub const TRAILER_GENERIC_LEN: usize = 28;
/// Trailer of an image payload: generic part + size_y.
pub const IMAGE_TRAILER_LEN: usize = 32;
/// Trailer of an image-extended-chunk payload: generic part + size_y + chunk layout id.
pub const IMAGE_EXTENDED_CHUNK_TRAILER_LEN: usize = 36;
/// Trailer of a chunk payload: generic part + chunk layout id.
pub const CHUNK_TRAILER_LEN: usize = 32;

/// Payload type codes of the leader. (Wireshark `U3V_STREAM_PAYLOAD_*`, Aravis `ArvUvspPayloadType`.)
pub mod payload_type {
    /// Uncompressed image data.
    pub const IMAGE: u16 = 0x0001;
    /// Chunk data only.
    pub const CHUNK: u16 = 0x4000;
    /// Uncompressed image data followed by chunks.
    pub const IMAGE_EXTENDED_CHUNK: u16 = 0x4001;
}

/// The image fields of an image (or image-extended-chunk) leader.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ImageInfo {
    /// Device timestamp in ticks of `ABRM.Timestamp_Increment` ns (ns on most devices).
    pub timestamp: u64,
    pub pixel_format: PixelFormat,
    pub size_x: u32,
    pub size_y: u32,
    pub offset_x: u32,
    pub offset_y: u32,
    /// Bytes of padding at the end of each line.
    pub padding_x: u16,
}

/// The payload-type-specific part of a leader.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum LeaderPayload {
    Image(ImageInfo),
    ImageExtendedChunk(ImageInfo),
    Chunk {
        timestamp: u64,
    },
    /// A payload type this crate does not know; the generic part is still valid, so the block can be
    /// skipped by block id.
    Unknown {
        payload_type: u16,
    },
}

impl LeaderPayload {
    pub const fn payload_type(&self) -> u16 {
        match self {
            Self::Image(_) => payload_type::IMAGE,
            Self::ImageExtendedChunk(_) => payload_type::IMAGE_EXTENDED_CHUNK,
            Self::Chunk { .. } => payload_type::CHUNK,
            Self::Unknown { payload_type } => *payload_type,
        }
    }

    pub const fn image(&self) -> Option<&ImageInfo> {
        match self {
            Self::Image(i) | Self::ImageExtendedChunk(i) => Some(i),
            _ => None,
        }
    }
}

/// A stream leader.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Leader {
    pub block_id: u64,
    pub payload: LeaderPayload,
}

const WHAT_LEADER: &str = "U3V stream leader";
const WHAT_TRAILER: &str = "U3V stream trailer";

fn check_size(what: &'static str, field: &'static str, size: u16, min: usize, got: usize) -> Result<(), Error> {
    if (size as usize) < min {
        return Err(Error::Inconsistent {
            what,
            field,
            value: size.into(),
            why: "smaller than its fixed fields",
        });
    }
    if got < size as usize {
        return Err(Error::Truncated {
            what,
            need: size as usize,
            got,
        });
    }
    Ok(())
}

impl Leader {
    /// Size this leader encodes to.
    pub const fn encoded_len(&self) -> usize {
        match self.payload {
            LeaderPayload::Image(_) | LeaderPayload::ImageExtendedChunk(_) => IMAGE_LEADER_LEN,
            LeaderPayload::Chunk { .. } => CHUNK_LEADER_LEN,
            LeaderPayload::Unknown { .. } => LEADER_GENERIC_LEN,
        }
    }

    /// Decodes a leader transfer. `buf` holds at least `leader_size` bytes; bytes after it are ignored.
    pub fn decode(buf: &[u8]) -> Result<Self, Error> {
        let mut r = Reader::new(buf, WHAT_LEADER);
        let prefix = r.u32()?;
        if prefix != LEADER_PREFIX {
            return Err(Error::BadPrefix {
                what: WHAT_LEADER,
                expected: LEADER_PREFIX,
                found: prefix,
            });
        }
        let _reserved = r.u16()?;
        let size = r.u16()?;
        let block_id = r.u64()?;
        let _reserved = r.u16()?;
        let ty = r.u16()?;
        let min = match ty {
            payload_type::IMAGE | payload_type::IMAGE_EXTENDED_CHUNK => IMAGE_LEADER_LEN,
            payload_type::CHUNK => CHUNK_LEADER_LEN,
            _ => LEADER_GENERIC_LEN,
        };
        check_size(WHAT_LEADER, "leader_size", size, min, buf.len())?;
        let payload = match ty {
            payload_type::IMAGE | payload_type::IMAGE_EXTENDED_CHUNK => {
                let info = ImageInfo {
                    timestamp: r.u64()?,
                    pixel_format: PixelFormat(r.u32()?),
                    size_x: r.u32()?,
                    size_y: r.u32()?,
                    offset_x: r.u32()?,
                    offset_y: r.u32()?,
                    padding_x: r.u16()?,
                };
                let _reserved = r.u16()?;
                if ty == payload_type::IMAGE {
                    LeaderPayload::Image(info)
                } else {
                    LeaderPayload::ImageExtendedChunk(info)
                }
            }
            payload_type::CHUNK => LeaderPayload::Chunk { timestamp: r.u64()? },
            other => LeaderPayload::Unknown { payload_type: other },
        };
        Ok(Self { block_id, payload })
    }

    /// Writes the leader into `out`; returns the number of bytes written (`leader_size`).
    pub fn encode_into(&self, out: &mut [u8]) -> Result<usize, Error> {
        let len = self.encoded_len();
        let mut w = Writer::new(out, len, WHAT_LEADER)?;
        w.u32(LEADER_PREFIX);
        w.u16(0);
        w.u16(len as u16);
        w.u64(self.block_id);
        w.u16(0);
        w.u16(self.payload.payload_type());
        match self.payload {
            LeaderPayload::Image(i) | LeaderPayload::ImageExtendedChunk(i) => {
                w.u64(i.timestamp);
                w.u32(i.pixel_format.0);
                w.u32(i.size_x);
                w.u32(i.size_y);
                w.u32(i.offset_x);
                w.u32(i.offset_y);
                w.u16(i.padding_x);
                w.u16(0);
            }
            LeaderPayload::Chunk { timestamp } => w.u64(timestamp),
            LeaderPayload::Unknown { .. } => {}
        }
        Ok(w.written())
    }
}

/// A stream trailer.
///
/// Which specific fields follow the generic part depends on the leader's payload type, which the
/// trailer does not repeat; [`Trailer::decode`] therefore takes it. Specific fields the device did not
/// send (a `trailer_size` of 28) decode as `None`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Trailer {
    pub block_id: u64,
    /// [`Status::SUCCESS`], [`Status::DATA_DISCARDED`], [`Status::DATA_OVERRUN`], ...
    pub status: Status,
    /// Bytes of the payload that are valid; more may have been transferred (padding to alignment).
    pub valid_payload_size: u64,
    /// Image payloads: lines actually sent (may be less than the leader's size_y for variable-height frames).
    pub size_y: Option<u32>,
    /// Chunk payloads: changes when the chunk layout changes.
    pub chunk_layout_id: Option<u32>,
}

impl Trailer {
    pub const fn encoded_len(&self) -> usize {
        TRAILER_GENERIC_LEN
            + if self.size_y.is_some() { 4 } else { 0 }
            + if self.chunk_layout_id.is_some() { 4 } else { 0 }
    }

    /// Decodes a trailer transfer for a block of payload type `payload_type` (from its leader).
    pub fn decode(buf: &[u8], payload_type: u16) -> Result<Self, Error> {
        let mut r = Reader::new(buf, WHAT_TRAILER);
        let prefix = r.u32()?;
        if prefix != TRAILER_PREFIX {
            return Err(Error::BadPrefix {
                what: WHAT_TRAILER,
                expected: TRAILER_PREFIX,
                found: prefix,
            });
        }
        let _reserved = r.u16()?;
        let size = r.u16()?;
        check_size(WHAT_TRAILER, "trailer_size", size, TRAILER_GENERIC_LEN, buf.len())?;
        let block_id = r.u64()?;
        let status = Status(r.u16()?);
        let _reserved = r.u16()?;
        let valid_payload_size = r.u64()?;
        let extra = size as usize - TRAILER_GENERIC_LEN;
        let (has_size_y, has_layout) = match payload_type {
            payload_type::IMAGE => (extra >= 4, false),
            payload_type::IMAGE_EXTENDED_CHUNK => (extra >= 4, extra >= 8),
            payload_type::CHUNK => (false, extra >= 4),
            _ => (false, false),
        };
        let size_y = if has_size_y { Some(r.u32()?) } else { None };
        let chunk_layout_id = if has_layout { Some(r.u32()?) } else { None };
        Ok(Self {
            block_id,
            status,
            valid_payload_size,
            size_y,
            chunk_layout_id,
        })
    }

    /// Writes the trailer into `out` (size_y before chunk_layout_id); returns the bytes written.
    pub fn encode_into(&self, out: &mut [u8]) -> Result<usize, Error> {
        let len = self.encoded_len();
        let mut w = Writer::new(out, len, WHAT_TRAILER)?;
        w.u32(TRAILER_PREFIX);
        w.u16(0);
        w.u16(len as u16);
        w.u64(self.block_id);
        w.u16(self.status.0);
        w.u16(0);
        w.u64(self.valid_payload_size);
        if let Some(y) = self.size_y {
            w.u32(y);
        }
        if let Some(id) = self.chunk_layout_id {
            w.u32(id);
        }
        Ok(w.written())
    }
}

/// What a stream transfer's first four bytes say it is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TransferKind {
    Leader,
    Trailer,
    /// Anything else: payload bytes (which may, rarely, begin like a leader: decide by position first).
    Payload,
}

/// Classifies a transfer by its prefix, as Aravis `arv_uvsp_packet_get_packet_type` does.
pub fn classify(buf: &[u8]) -> TransferKind {
    match buf.get(..4).map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]])) {
        Some(LEADER_PREFIX) => TransferKind::Leader,
        Some(TRAILER_PREFIX) => TransferKind::Trailer,
        _ => TransferKind::Payload,
    }
}
