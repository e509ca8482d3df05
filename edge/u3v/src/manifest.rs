//! The manifest table: where the device's GenICam XML files are, at `ABRM.Manifest_Table_Address`.
//!
//! ```text
//! table:  entry_count u64 | entry[entry_count]
//! entry (64 bytes):
//!   0x00 file version u32: subminor u16 (bits 15..0), minor u8 (23..16), major u8 (31..24)
//!   0x04 file format info u32: bits 15..10 file type (0 = uncompressed XML, 1 = ZIP)
//!   0x08 register address u64 (where the file's bytes are)
//!   0x10 file size u64
//!   0x18 SHA1 of the file, 20 bytes
//!   0x2C reserved, 20 bytes
//! ```
//!
//! Sources: GenCP manifest (U3V 1.0 sec. 5.5.1) as reflected in Aravis `src/arvuvcpprivate.h`
//! (`ArvUvcpManifestEntry`, `arv_uvcp_manifest_entry_get_schema_type`: `(schema >> 10) & 0x1f`, 0 raw,
//! 1 zip; the table starts with the u64 count, entries at +8) and cameleon `register_map.rs`
//! (`manifest_entry`: offsets 0x00/0x04/0x08/0x10/0x18, SHA1 20 bytes).

use alloc::vec;
use alloc::vec::Vec;

use crate::bytes::{Reader, Writer};
use crate::Error;

/// Size of one manifest entry.
pub const ENTRY_LEN: usize = 64;
/// Offset of the first entry from the table address (after the u64 entry count).
pub const FIRST_ENTRY_OFFSET: u64 = 8;
/// Shift of the file-type field in the file format info word.
pub const FILE_TYPE_SHIFT: u32 = 10;
/// Mask of the file-type field after shifting. Aravis masks 5 bits (`0x1f`) though its comment says
/// bits 10..15; 6 bits are kept here so that nothing is dropped.
pub const FILE_TYPE_MASK: u32 = 0x3F;

/// How the file's bytes are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FileType {
    /// Plain GenICam XML (Aravis `ARV_UVCP_SCHEMA_RAW` = 0).
    UncompressedXml,
    /// A ZIP archive holding the XML (Aravis `ARV_UVCP_SCHEMA_ZIP` = 1).
    Zip,
}

impl FileType {
    pub const fn code(self) -> u32 {
        match self {
            Self::UncompressedXml => 0,
            Self::Zip => 1,
        }
    }
}

/// The GenICam file version of an entry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct FileVersion {
    pub major: u8,
    pub minor: u8,
    pub subminor: u16,
}

impl FileVersion {
    pub const fn from_u32(v: u32) -> Self {
        Self {
            major: (v >> 24) as u8,
            minor: (v >> 16) as u8,
            subminor: v as u16,
        }
    }

    pub const fn to_u32(self) -> u32 {
        ((self.major as u32) << 24) | ((self.minor as u32) << 16) | self.subminor as u32
    }
}

/// One manifest entry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ManifestEntry {
    pub file_version: FileVersion,
    /// The whole file format info word as read: bits 15..10 are the file type. The other bits (the
    /// GenICam schema version in the upper half, by GenCP's description) are kept but not interpreted,
    /// since no public source here pins their layout.
    pub file_format_info: u32,
    pub address: u64,
    pub size: u64,
    /// SHA1 of the file's bytes as stored (all zero when the device gives none).
    pub sha1: [u8; 20],
}

const WHAT_ENTRY: &str = "manifest entry";
const WHAT_TABLE: &str = "manifest table";

impl ManifestEntry {
    /// The file type, or an error naming the unknown code.
    pub fn file_type(&self) -> Result<FileType, Error> {
        match (self.file_format_info >> FILE_TYPE_SHIFT) & FILE_TYPE_MASK {
            0 => Ok(FileType::UncompressedXml),
            1 => Ok(FileType::Zip),
            other => Err(Error::UnknownValue {
                what: WHAT_ENTRY,
                field: "file type",
                value: other.into(),
            }),
        }
    }

    /// `file_format_info` with the file-type field replaced by `ty` (other bits kept).
    pub const fn format_info_with_type(info: u32, ty: FileType) -> u32 {
        (info & !(FILE_TYPE_MASK << FILE_TYPE_SHIFT)) | (ty.code() << FILE_TYPE_SHIFT)
    }

    pub fn decode(buf: &[u8]) -> Result<Self, Error> {
        let mut r = Reader::new(buf, WHAT_ENTRY);
        let e = Self {
            file_version: FileVersion::from_u32(r.u32()?),
            file_format_info: r.u32()?,
            address: r.u64()?,
            size: r.u64()?,
            sha1: r.array()?,
        };
        let _reserved = r.take(ENTRY_LEN - 0x2C)?;
        Ok(e)
    }

    pub fn encode(&self) -> [u8; ENTRY_LEN] {
        let mut out = [0u8; ENTRY_LEN];
        let mut w = Writer::new(&mut out, ENTRY_LEN, WHAT_ENTRY).expect("fixed size");
        w.u32(self.file_version.to_u32());
        w.u32(self.file_format_info);
        w.u64(self.address);
        w.u64(self.size);
        w.bytes(&self.sha1);
        out
    }
}

/// Decodes the entry count at the start of a table; the host reads it first to know how much to read.
pub fn decode_entry_count(buf: &[u8]) -> Result<u64, Error> {
    Reader::new(buf, WHAT_TABLE).u64()
}

/// Bytes a table of `count` entries takes, or an error when that does not fit in memory.
pub fn table_len(count: u64) -> Result<usize, Error> {
    (count as u128 * ENTRY_LEN as u128 + 8)
        .try_into()
        .ok()
        .filter(|&n: &usize| n <= isize::MAX as usize)
        .ok_or(Error::TooLarge {
            what: WHAT_TABLE,
            field: "entry count",
            value: count,
            max: u32::MAX as u64,
        })
}

/// Decodes a whole table (count, then that many entries). Bytes after the last entry are ignored.
pub fn decode_table(buf: &[u8]) -> Result<Vec<ManifestEntry>, Error> {
    let count = decode_entry_count(buf)?;
    let need = table_len(count)?;
    if buf.len() < need {
        return Err(Error::Truncated {
            what: WHAT_TABLE,
            need,
            got: buf.len(),
        });
    }
    buf[8..need]
        .chunks_exact(ENTRY_LEN)
        .map(ManifestEntry::decode)
        .collect()
}

/// Encodes a table.
pub fn encode_table(entries: &[ManifestEntry]) -> Vec<u8> {
    let mut out = vec![0u8; 8 + entries.len() * ENTRY_LEN];
    out[..8].copy_from_slice(&(entries.len() as u64).to_le_bytes());
    for (e, dst) in entries.iter().zip(out[8..].chunks_exact_mut(ENTRY_LEN)) {
        dst.copy_from_slice(&e.encode());
    }
    out
}
