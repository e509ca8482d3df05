//! The wire layer's one error type.

use alloc::string::String;

/// Why bytes could not be decoded or a value could not be encoded.
///
/// `what` names the structure being read or written (for example `"GenCP command"`), `field` the field, so
/// that a log line says what was wrong without a hex dump.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// {what}: {need} bytes needed, {got} available
    #[error("{what}: {need} bytes needed, {got} available")]
    Truncated {
        what: &'static str,
        need: usize,
        got: usize,
    },

    /// {what}: prefix {found:#010x}, expected {expected:#010x}
    #[error("{what}: prefix {found:#010x}, expected {expected:#010x}")]
    BadPrefix {
        what: &'static str,
        expected: u32,
        found: u32,
    },

    /// {what}: {field} has the unknown value {value:#x}
    #[error("{what}: {field} has the unknown value {value:#x}")]
    UnknownValue {
        what: &'static str,
        field: &'static str,
        value: u64,
    },

    /// {what}: {field} = {value} is inconsistent: {why}
    #[error("{what}: {field} = {value} is inconsistent: {why}")]
    Inconsistent {
        what: &'static str,
        field: &'static str,
        value: u64,
        why: &'static str,
    },

    /// {what}: {field} = {value} does not fit (at most {max})
    #[error("{what}: {field} = {value} does not fit (at most {max})")]
    TooLarge {
        what: &'static str,
        field: &'static str,
        value: u64,
        max: u64,
    },

    /// {what}: destination holds {got} elements, {need} needed
    #[error("{what}: destination holds {got} elements, {need} needed")]
    DestinationTooSmall {
        what: &'static str,
        need: usize,
        got: usize,
    },

    /// {what}: {field} is not valid UTF-8
    #[error("{what}: {field} is not valid UTF-8")]
    BadString { what: &'static str, field: &'static str },

    /// GenICam ZIP: {why} (the archive as a whole: no end of central directory record, ZIP64, no XML entry, ...)
    #[error("GenICam ZIP: {why}")]
    Zip { why: &'static str },

    /// GenICam ZIP: entry {entry:?}: {why}
    #[error("GenICam ZIP: entry {entry:?}: {why}")]
    ZipEntry { entry: String, why: &'static str },

    /// GenICam ZIP: entry {entry:?} uses compression method {method}; only 0 (stored) and 8 (deflate) are read
    #[error("GenICam ZIP: entry {entry:?} uses compression method {method}; only 0 (stored) and 8 (deflate) are read")]
    ZipMethod { entry: String, method: u16 },

    /// GenICam ZIP: CRC mismatch in entry {entry:?}: the directory says {expected:#010x}, the data has {found:#010x}
    #[error(
        "GenICam ZIP: CRC mismatch in entry {entry:?}: the directory says {expected:#010x}, the data has {found:#010x}"
    )]
    ZipCrc { entry: String, expected: u32, found: u32 },

    /// GenICam ZIP: several *.xml entries ({first:?}, {second:?}, ...); expected exactly one
    #[error("GenICam ZIP: several *.xml entries ({first:?}, {second:?}); expected exactly one")]
    ZipSeveralXml { first: String, second: String },

    /// pixel format {0:#010x} is not one this crate can unpack
    #[error(
        "pixel format {0:#010x} is not one this crate can unpack (Mono8, Mono10, Mono10p, Mono12, Mono12p, Mono16)"
    )]
    UnsupportedPixelFormat(u32),
}
