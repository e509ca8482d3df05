//! The wire layer's one error type.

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

    /// pixel format {0:#010x} is not one this crate can unpack
    #[error(
        "pixel format {0:#010x} is not one this crate can unpack (Mono8, Mono10, Mono10p, Mono12, Mono12p, Mono16)"
    )]
    UnsupportedPixelFormat(u32),
}
