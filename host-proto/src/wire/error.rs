//! The one error type of the wire layer.

use alloc::string::String;
use core::fmt;

use super::message::MessageType;
use super::preface::{Role, Version};

/// Everything that can go wrong speaking the protocol. Every variant says where: the frame
/// sequence number and message type, or the preface.
#[derive(Debug)]
#[non_exhaustive]
pub enum ProtoError {
    /// The peer's first 8 bytes are not `SPECFUSE`: it is not a specfuse peer.
    BadMagic { found: [u8; 8] },
    /// The peer speaks another major version; nothing after the preface can be trusted.
    VersionMismatch {
        ours: Version,
        theirs: Version,
        our_role: Role,
    },
    /// The peer announced the wrong role (two hosts, or two edges, talking to each other).
    UnexpectedRole { expected: Role, found: u8 },
    /// The preface is malformed in some other way (reserved bytes set).
    BadPreface { what: &'static str },
    /// The bytes ended inside frame `seq` (in its header, payload or CRC).
    Truncated {
        seq: u32,
        part: &'static str,
        have: usize,
        need: usize,
    },
    /// The stream ended cleanly between frames but before an `End` message.
    Closed { frames: u64 },
    /// A frame announces a payload longer than [`MAX_PAYLOAD`](super::MAX_PAYLOAD); refused
    /// before anything is allocated.
    Oversize { seq: u32, msg_type: u8, len: u32, max: u32 },
    /// The CRC32C over header and payload does not match the one stored after the payload.
    BadCrc {
        seq: u32,
        msg_type: u8,
        stored: u32,
        computed: u32,
    },
    /// The frame's type byte names no message this version knows.
    UnknownType { seq: u32, msg_type: u8 },
    /// Frame header fields that must be zero (reserved, unknown flags) are not.
    BadHeader { seq: u32, msg_type: u8, what: &'static str },
    /// A frame's sequence number is not the one expected: frames were lost or reordered.
    SequenceGap { expected: u32, got: u32, msg_type: u8 },
    /// A plane message arrived before any `Descriptor`, so its size is unknown.
    NoDescriptor { seq: u32, msg_type: u8 },
    /// The payload of a frame (with a good CRC) does not follow its layout.
    BadPayload { seq: u32, msg_type: u8, what: String },
    /// A compressed plane does not decode (outside of a frame, see [`BadPayload`](Self::BadPayload)).
    Codec { what: &'static str },
    /// The message handed to the encoder is inconsistent (sizes, string lengths).
    InvalidMessage { what: String },
    /// Reading or writing the underlying stream failed.
    #[cfg(feature = "std")]
    Io { what: String, source: std::io::Error },
}

/// Formats a type byte as the message name, or in hex when unknown.
pub(crate) struct TypeName(pub u8);

impl fmt::Display for TypeName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match MessageType::from_u8(self.0) {
            Some(t) => write!(f, "{t:?}"),
            None => write!(f, "0x{:02x}", self.0),
        }
    }
}

impl fmt::Display for ProtoError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        use ProtoError::*;
        match self {
            BadMagic { found } => write!(
                f,
                "preface: the peer did not start with the magic \"SPECFUSE\" (got {:?}); \
                 it is not a specfuse peer, or speaks another protocol",
                String::from_utf8_lossy(found)
            ),
            VersionMismatch { ours, theirs, our_role } => {
                let peer = our_role.peer();
                let (older, newer) = if ours.major < theirs.major {
                    (*our_role, peer)
                } else {
                    (peer, *our_role)
                };
                write!(
                    f,
                    "preface: protocol major version mismatch: this {our_role} speaks specfuse protocol {ours}, \
                     the {peer} speaks {theirs}; major versions must match. Upgrade the older side (the {older}) \
                     to the {newer}'s version"
                )
            }
            UnexpectedRole { expected, found } => write!(
                f,
                "preface: the peer announces role {found}, expected {} ({expected}); \
                 connect a host to an edge",
                *expected as u8
            ),
            BadPreface { what } => write!(f, "preface: {what}"),
            Truncated { seq, part, have, need } => write!(
                f,
                "frame {seq}: truncated in the {part}: the stream ended after {have} of {need} bytes"
            ),
            Closed { frames } => write!(
                f,
                "the stream ended after {frames} frame(s) without an End message (the peer closed or crashed)"
            ),
            Oversize {
                seq,
                msg_type,
                len,
                max,
            } => write!(
                f,
                "frame {seq} (type {}): payload length {len} exceeds the maximum {max}; \
                 the stream is corrupted or not specfuse",
                TypeName(*msg_type)
            ),
            BadCrc {
                seq,
                msg_type,
                stored,
                computed,
            } => write!(
                f,
                "frame {seq} (type {}): CRC32C mismatch (stored 0x{stored:08x}, computed 0x{computed:08x}); \
                 the frame was corrupted in transit",
                TypeName(*msg_type)
            ),
            UnknownType { seq, msg_type } => write!(
                f,
                "frame {seq}: unknown message type 0x{msg_type:02x}; the peer is newer or buggy"
            ),
            BadHeader { seq, msg_type, what } => {
                write!(f, "frame {seq} (type {}): bad header: {what}", TypeName(*msg_type))
            }
            SequenceGap {
                expected,
                got,
                msg_type,
            } => write!(
                f,
                "frame {got} (type {}): sequence gap, expected frame {expected}; frames were lost or reordered",
                TypeName(*msg_type)
            ),
            NoDescriptor { seq, msg_type } => write!(
                f,
                "frame {seq} (type {}): arrived before any Descriptor, so its size is unknown",
                TypeName(*msg_type)
            ),
            BadPayload { seq, msg_type, what } => {
                write!(f, "frame {seq} (type {}): bad payload: {what}", TypeName(*msg_type))
            }
            Codec { what } => write!(f, "compressed plane: {what}"),
            InvalidMessage { what } => write!(f, "cannot encode message: {what}"),
            #[cfg(feature = "std")]
            Io { what, source } => write!(f, "{what}: {source}"),
        }
    }
}

impl core::error::Error for ProtoError {
    fn source(&self) -> Option<&(dyn core::error::Error + 'static)> {
        match self {
            #[cfg(feature = "std")]
            ProtoError::Io { source, .. } => Some(source),
            _ => None,
        }
    }
}
