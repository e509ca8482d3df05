//! The GenICam file a manifest entry points at: plain XML (file type 0) or a ZIP archive holding it
//! (file type 1). No I/O; `no_std` + `alloc`. Inflating uses `miniz_oxide`; CRC-32 is computed here.
//!
//! ZIP as PKWARE's APPNOTE.TXT describes it (all fields little endian), only what a GenICam file needs:
//!
//! ```text
//! local file header (30 + n + m):  sig 0x04034B50 | version needed u16 | flags u16 | method u16
//!                                  | time u16 | date u16 | crc32 u32 | compressed size u32
//!                                  | uncompressed size u32 | name length n u16 | extra length m u16
//!                                  | name | extra | data (compressed size bytes)
//! central directory entry (46 + n + m + k):  sig 0x02014B50 | version made by u16 | version needed u16
//!                                  | flags u16 | method u16 | time u16 | date u16 | crc32 u32
//!                                  | compressed size u32 | uncompressed size u32 | n u16 | m u16 | k u16
//!                                  | disk u16 | internal attributes u16 | external attributes u32
//!                                  | local header offset u32 | name | extra | comment
//! end of central directory (22 + k):  sig 0x06054B50 | disk u16 | directory disk u16
//!                                  | entries on this disk u16 | entries u16 | directory size u32
//!                                  | directory offset u32 | comment length k u16 | comment
//! ```
//!
//! [`unzip_genicam`] finds the end record by scanning back from the end (over at most the 64 KiB a
//! comment can take), walks the central directory, and extracts the one `*.xml` entry (case-insensitive;
//! directories and macOS `__MACOSX/` resource forks are skipped; other files are allowed). The central
//! directory is authoritative; the local header must agree with it on name and method, and on CRC and
//! sizes unless flag bit 3 (data descriptor) says they are written after the data. Methods 0 (stored)
//! and 8 (deflate); the CRC-32 and the uncompressed size are verified. Not read: encryption, ZIP64,
//! split archives. Bytes before the archive (a self-extractor stub) are tolerated as Info-ZIP and
//! Python's `zipfile` do: offsets are taken relative to where the central directory actually is.

use alloc::string::String;
use alloc::vec::Vec;

use crate::bytes::Reader;
use crate::manifest::FileType;
use crate::Error;

/// Largest XML [`unzip_genicam`] inflates (GenICam files are a few MiB at most); larger entries are
/// refused before anything is allocated.
pub const MAX_XML_LEN: usize = 64 << 20;

/// Compression methods.
pub mod method {
    /// The data is stored as is.
    pub const STORED: u16 = 0;
    /// Raw deflate (RFC 1951).
    pub const DEFLATE: u16 = 8;
}

/// General-purpose flag bits.
pub mod flag {
    /// Bit 0: the entry is encrypted.
    pub const ENCRYPTED: u16 = 1 << 0;
    /// Bit 3: CRC and sizes follow the data in a data descriptor (zero in the local header).
    pub const DATA_DESCRIPTOR: u16 = 1 << 3;
    /// Bit 11: the name is UTF-8 (else CP437).
    pub const UTF8: u16 = 1 << 11;
}

/// Local file header signature `"PK\x03\x04"`.
pub const SIG_LOCAL: u32 = 0x0403_4B50;
/// Central directory entry signature `"PK\x01\x02"`.
pub const SIG_CENTRAL: u32 = 0x0201_4B50;
/// End of central directory signature `"PK\x05\x06"`.
pub const SIG_END: u32 = 0x0605_4B50;
/// ZIP64 end of central directory locator signature `"PK\x06\x07"` (only recognised, to refuse it).
const SIG_ZIP64_LOCATOR: u32 = 0x0706_4B50;

const LOCAL_LEN: usize = 30;
const CENTRAL_LEN: usize = 46;
const END_LEN: usize = 22;
const ZIP64_LOCATOR_LEN: usize = 20;
/// "Version needed to extract" 2.0: deflate.
const VERSION_20: u16 = 20;
/// DOS date 1980-01-01 (day 1, month 1, year 0), time 00:00:00: the writer's fixed timestamp.
const DOS_DATE_1980_01_01: u16 = (1 << 5) | 1;

const WHAT_END: &str = "GenICam ZIP end of central directory";
const WHAT_CENTRAL: &str = "GenICam ZIP central directory entry";
const WHAT_LOCAL: &str = "GenICam ZIP local file header";
const WHAT_DATA: &str = "GenICam ZIP entry data";

const CRC_TABLE: [u32; 256] = {
    let mut t = [0u32; 256];
    let mut i = 0;
    while i < 256 {
        let mut c = i as u32;
        let mut k = 0;
        while k < 8 {
            c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
            k += 1;
        }
        t[i] = c;
        i += 1;
    }
    t
};

/// CRC-32 as ZIP (and Ethernet, PNG, zlib's `crc32`) uses it: reflected polynomial 0xEDB88320, initial
/// value and final XOR 0xFFFFFFFF. `crc32(b"123456789") == 0xCBF43926`.
pub fn crc32(data: &[u8]) -> u32 {
    !data
        .iter()
        .fold(!0u32, |c, &b| CRC_TABLE[((c ^ b as u32) & 0xFF) as usize] ^ (c >> 8))
}

/// The GenICam XML of a manifest entry's file: the bytes themselves for [`FileType::UncompressedXml`],
/// the archive's one `*.xml` entry for [`FileType::Zip`].
pub fn genicam_xml(file_type: FileType, bytes: &[u8]) -> Result<Vec<u8>, Error> {
    match file_type {
        FileType::UncompressedXml => Ok(bytes.to_vec()),
        FileType::Zip => unzip_genicam(bytes),
    }
}

fn le16(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}

fn le32(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

/// Position of the end of central directory record: scanning back from the end, the first signature
/// whose record and comment end exactly at the end of `zip`, else the first whose record fits (an
/// archive padded after its end, e.g. to a register block's size).
fn find_end(zip: &[u8]) -> Result<usize, Error> {
    let none = Error::Zip {
        why: "no end of central directory record",
    };
    if zip.len() < END_LEN {
        return Err(none);
    }
    let lowest = zip.len().saturating_sub(END_LEN + u16::MAX as usize);
    let mut fitting = None;
    for pos in (lowest..=zip.len() - END_LEN).rev() {
        if le32(zip, pos) != SIG_END {
            continue;
        }
        let end = pos + END_LEN + le16(zip, pos + 20) as usize;
        if end == zip.len() {
            return Ok(pos);
        }
        if end < zip.len() && fitting.is_none() {
            fitting = Some(pos);
        }
    }
    fitting.ok_or(none)
}

/// What the central directory says about one entry.
struct Entry<'a> {
    flags: u16,
    method: u16,
    crc: u32,
    compressed: u32,
    uncompressed: u32,
    name: &'a [u8],
    local_offset: u32,
}

impl Entry<'_> {
    fn name(&self) -> String {
        String::from_utf8_lossy(self.name).into_owned()
    }

    fn is_xml(&self) -> bool {
        let n = self.name;
        n.len() > 4
            && n[n.len() - 4..].eq_ignore_ascii_case(b".xml")
            && !n.starts_with(b"__MACOSX/")
            && !n.ends_with(b"/")
    }

    fn err(&self, why: &'static str) -> Error {
        Error::ZipEntry {
            entry: self.name(),
            why,
        }
    }
}

/// The fields a central directory entry and a local file header share, from "version needed to
/// extract" to "extra field length" (the central entry has "version made by" before them).
struct HeaderFields {
    flags: u16,
    method: u16,
    crc: u32,
    compressed: u32,
    uncompressed: u32,
    name_len: usize,
    extra_len: usize,
}

/// Reads a header's signature, which must be `sig`.
fn signature(r: &mut Reader<'_>, sig: u32, what: &'static str) -> Result<(), Error> {
    let found = r.u32()?;
    if found != sig {
        return Err(Error::BadPrefix {
            what,
            expected: sig,
            found,
        });
    }
    Ok(())
}

fn header_fields(r: &mut Reader<'_>) -> Result<HeaderFields, Error> {
    let _needed = r.u16()?;
    let flags = r.u16()?;
    let method = r.u16()?;
    let _time = r.u16()?;
    let _date = r.u16()?;
    Ok(HeaderFields {
        flags,
        method,
        crc: r.u32()?,
        compressed: r.u32()?,
        uncompressed: r.u32()?,
        name_len: r.u16()? as usize,
        extra_len: r.u16()? as usize,
    })
}

fn central_entry<'a>(r: &mut Reader<'a>) -> Result<Entry<'a>, Error> {
    signature(r, SIG_CENTRAL, WHAT_CENTRAL)?;
    let _made_by = r.u16()?;
    let HeaderFields {
        flags,
        method,
        crc,
        compressed,
        uncompressed,
        name_len,
        extra_len,
    } = header_fields(r)?;
    let comment_len = r.u16()? as usize;
    let _disk = r.u16()?;
    let _internal = r.u16()?;
    let _external = r.u32()?;
    let local_offset = r.u32()?;
    let name = r.take(name_len)?;
    let _extra = r.take(extra_len)?;
    let _comment = r.take(comment_len)?;
    Ok(Entry {
        flags,
        method,
        crc,
        compressed,
        uncompressed,
        name,
        local_offset,
    })
}

/// The GenICam XML inside a ZIP archive: the one `*.xml` entry, inflated and checked (see the module
/// docs). Every malformed input is an [`Error`] naming what is wrong; nothing panics.
pub fn unzip_genicam(zip: &[u8]) -> Result<Vec<u8>, Error> {
    let end = find_end(zip)?;
    let mut r = Reader::new(&zip[end + 4..], WHAT_END);
    let disk = r.u16()?;
    let directory_disk = r.u16()?;
    let entries_here = r.u16()?;
    let entries = r.u16()?;
    let directory_size = r.u32()?;
    let directory_offset = r.u32()?;
    let zip64_locator = end >= ZIP64_LOCATOR_LEN && le32(zip, end - ZIP64_LOCATOR_LEN) == SIG_ZIP64_LOCATOR;
    if zip64_locator || entries == u16::MAX || directory_size == u32::MAX || directory_offset == u32::MAX {
        return Err(Error::Zip {
            why: "ZIP64 archives are not supported",
        });
    }
    if disk != 0 || directory_disk != 0 || entries_here != entries {
        return Err(Error::Zip {
            why: "split (multi-disk) archives are not supported",
        });
    }
    let directory_span = u64::from(directory_offset) + u64::from(directory_size);
    if directory_span > end as u64 {
        return Err(Error::Zip {
            why: "the central directory does not lie before the end record",
        });
    }
    // Bytes prepended to the archive shift every offset by the same amount.
    let base = end - directory_span as usize;
    let directory = &zip[end - directory_size as usize..end];
    let mut r = Reader::new(directory, WHAT_CENTRAL);
    let mut xml: Option<Entry<'_>> = None;
    for _ in 0..entries {
        let e = central_entry(&mut r)?;
        if !e.is_xml() {
            continue;
        }
        if let Some(first) = &xml {
            return Err(Error::ZipSeveralXml {
                first: first.name(),
                second: e.name(),
            });
        }
        xml = Some(e);
    }
    let e = xml.ok_or(Error::Zip {
        why: "no *.xml entry in the archive",
    })?;
    extract(zip, base, &e)
}

fn extract(zip: &[u8], base: usize, e: &Entry<'_>) -> Result<Vec<u8>, Error> {
    if e.flags & flag::ENCRYPTED != 0 {
        return Err(e.err("encrypted entries are not supported"));
    }
    if e.method != method::STORED && e.method != method::DEFLATE {
        return Err(Error::ZipMethod {
            entry: e.name(),
            method: e.method,
        });
    }
    if e.uncompressed as usize > MAX_XML_LEN {
        return Err(Error::TooLarge {
            what: WHAT_CENTRAL,
            field: "uncompressed size",
            value: e.uncompressed.into(),
            max: MAX_XML_LEN as u64,
        });
    }
    let local = base.checked_add(e.local_offset as usize).and_then(|at| zip.get(at..));
    let mut r = Reader::new(local.unwrap_or(&[]), WHAT_LOCAL);
    signature(&mut r, SIG_LOCAL, WHAT_LOCAL)?;
    let HeaderFields {
        flags,
        method: local_method,
        crc,
        compressed,
        uncompressed,
        name_len,
        extra_len,
    } = header_fields(&mut r)?;
    let name = r.take(name_len)?;
    let _extra = r.take(extra_len)?;
    if name != e.name {
        return Err(e.err("the local header names another file than the central directory"));
    }
    if local_method != e.method {
        return Err(e.err("the local header and the central directory disagree on the method"));
    }
    if flags & flag::DATA_DESCRIPTOR == 0 && (crc, compressed, uncompressed) != (e.crc, e.compressed, e.uncompressed) {
        return Err(e.err("the local header and the central directory disagree on CRC or sizes"));
    }
    let data = Reader::new(r.rest(), WHAT_DATA).take(e.compressed as usize)?;
    let out = match e.method {
        method::STORED => {
            if e.compressed != e.uncompressed {
                return Err(e.err("a stored entry's compressed and uncompressed sizes differ"));
            }
            data.to_vec()
        }
        _ => {
            // One byte more than announced, so that a longer stream is told from an exact one.
            let limit = e.uncompressed as usize + 1;
            match miniz_oxide::inflate::decompress_to_vec_with_limit(data, limit) {
                Ok(v) if v.len() == e.uncompressed as usize => v,
                Err(err) if err.status != miniz_oxide::inflate::TINFLStatus::HasMoreOutput => {
                    return Err(e.err("the deflate stream is invalid or truncated"))
                }
                _ => return Err(e.err("inflates to another size than the central directory says")),
            }
        }
    };
    let found = crc32(&out);
    if found != e.crc {
        return Err(Error::ZipCrc {
            entry: e.name(),
            expected: e.crc,
            found,
        });
    }
    Ok(out)
}

/// A ZIP archive with one deflated entry `name` holding `xml`, as an emulated device serves a
/// [`FileType::Zip`] GenICam file: local header, data, central directory, end record; CRC-32 and sizes
/// set, no data descriptor, timestamp 1980-01-01 00:00, flag bit 11 when `name` is not ASCII.
///
/// # Panics
///
/// When `name` is longer than 65 535 bytes or the archive would reach 4 GiB (ZIP64 is not written).
pub fn zip_genicam(name: &str, xml: &[u8]) -> Vec<u8> {
    let data = miniz_oxide::deflate::compress_to_vec(xml, 6);
    let name_len = u16::try_from(name.len()).expect("a ZIP entry name is at most 65535 bytes");
    let total = LOCAL_LEN + CENTRAL_LEN + 2 * name.len() + data.len() + END_LEN;
    let fits = |n: usize| u32::try_from(n).ok().filter(|&v| v != u32::MAX);
    let (size, compressed) = match (fits(xml.len()), fits(data.len()), fits(total)) {
        (Some(s), Some(c), Some(_)) => (s, c),
        _ => panic!("a GenICam ZIP of 4 GiB or more needs ZIP64, which is not written"),
    };
    let crc = crc32(xml);
    let flags = if name.is_ascii() { 0 } else { flag::UTF8 };
    let mut out = Vec::with_capacity(total);
    let p16 = |out: &mut Vec<u8>, v: u16| out.extend_from_slice(&v.to_le_bytes());
    let p32 = |out: &mut Vec<u8>, v: u32| out.extend_from_slice(&v.to_le_bytes());
    // Fields shared by the local header (after the version needed) and the central entry.
    let common = |out: &mut Vec<u8>| {
        p16(out, flags);
        p16(out, method::DEFLATE);
        p16(out, 0); // time 00:00:00
        p16(out, DOS_DATE_1980_01_01);
        p32(out, crc);
        p32(out, compressed);
        p32(out, size);
        p16(out, name_len);
        p16(out, 0); // extra length
    };
    p32(&mut out, SIG_LOCAL);
    p16(&mut out, VERSION_20);
    common(&mut out);
    out.extend_from_slice(name.as_bytes());
    out.extend_from_slice(&data);
    let directory_offset = out.len() as u32;
    p32(&mut out, SIG_CENTRAL);
    p16(&mut out, VERSION_20); // made by: MS-DOS attributes, spec 2.0
    p16(&mut out, VERSION_20);
    common(&mut out);
    p16(&mut out, 0); // comment length
    p16(&mut out, 0); // disk
    p16(&mut out, 0); // internal attributes
    p32(&mut out, 0); // external attributes
    p32(&mut out, 0); // local header offset
    out.extend_from_slice(name.as_bytes());
    let directory_size = out.len() as u32 - directory_offset;
    p32(&mut out, SIG_END);
    p16(&mut out, 0); // disk
    p16(&mut out, 0); // directory disk
    p16(&mut out, 1); // entries on this disk
    p16(&mut out, 1); // entries
    p32(&mut out, directory_size);
    p32(&mut out, directory_offset);
    p16(&mut out, 0); // comment length
    debug_assert_eq!(out.len(), total);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32_check_value() {
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
        assert_eq!(crc32(b""), 0);
    }

    #[test]
    fn empty_xml_round_trips() {
        let z = zip_genicam("empty.xml", b"");
        assert_eq!(unzip_genicam(&z).unwrap(), b"");
    }
}
