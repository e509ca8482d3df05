//! The 16-byte connection preface each side sends first.

use core::fmt;

use super::ProtoError;

/// The first 8 bytes on every specfuse connection.
pub const MAGIC: [u8; 8] = *b"SPECFUSE";
/// Major version: a peer with another major is refused.
pub const PROTOCOL_MAJOR: u16 = 1;
/// Minor version: additions a reader of an older minor can ignore; a newer minor is accepted.
pub const PROTOCOL_MINOR: u16 = 0;
/// Bytes in the preface.
pub const PREFACE_LEN: usize = 16;

/// Which end of the connection a peer is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Role {
    /// The edge box: it listens and streams (the server).
    Edge = 1,
    /// A thin host: it connects and receives (the client).
    Host = 2,
}

impl Role {
    pub fn from_u8(v: u8) -> Option<Role> {
        match v {
            1 => Some(Role::Edge),
            2 => Some(Role::Host),
            _ => None,
        }
    }

    /// The role at the other end.
    pub fn peer(self) -> Role {
        match self {
            Role::Edge => Role::Host,
            Role::Host => Role::Edge,
        }
    }
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Role::Edge => "edge",
            Role::Host => "host",
        })
    }
}

/// A protocol version, shown as `major.minor`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Version {
    pub major: u16,
    pub minor: u16,
}

impl Version {
    /// The version this crate speaks.
    pub const CURRENT: Version = Version {
        major: PROTOCOL_MAJOR,
        minor: PROTOCOL_MINOR,
    };
}

impl fmt::Display for Version {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}.{}", self.major, self.minor)
    }
}

/// The connection preface: magic, version, role.
///
/// | offset | size | field                         |
/// |-------:|-----:|-------------------------------|
/// | 0      | 8    | magic `b"SPECFUSE"`           |
/// | 8      | 2    | major, u16 LE                 |
/// | 10     | 2    | minor, u16 LE                 |
/// | 12     | 1    | role: 1 edge/server, 2 host/client |
/// | 13     | 3    | reserved, zero                |
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Preface {
    pub major: u16,
    pub minor: u16,
    pub role: Role,
}

impl Preface {
    /// Our preface, speaking [`Version::CURRENT`] as `role`.
    pub fn ours(role: Role) -> Preface {
        Preface {
            major: PROTOCOL_MAJOR,
            minor: PROTOCOL_MINOR,
            role,
        }
    }

    pub fn version(&self) -> Version {
        Version {
            major: self.major,
            minor: self.minor,
        }
    }

    pub fn to_bytes(&self) -> [u8; PREFACE_LEN] {
        let mut b = [0u8; PREFACE_LEN];
        b[..8].copy_from_slice(&MAGIC);
        b[8..10].copy_from_slice(&self.major.to_le_bytes());
        b[10..12].copy_from_slice(&self.minor.to_le_bytes());
        b[12] = self.role as u8;
        b
    }

    /// Parses a preface without judging its version (see [`Preface::check_peer`]).
    pub fn parse(b: &[u8; PREFACE_LEN]) -> Result<Preface, ProtoError> {
        if b[..8] != MAGIC {
            let mut found = [0u8; 8];
            found.copy_from_slice(&b[..8]);
            return Err(ProtoError::BadMagic { found });
        }
        let major = u16::from_le_bytes([b[8], b[9]]);
        let minor = u16::from_le_bytes([b[10], b[11]]);
        let role = Role::from_u8(b[12]).ok_or(ProtoError::UnexpectedRole {
            expected: Role::Edge,
            found: b[12],
        });
        if b[13..] != [0, 0, 0] {
            return Err(ProtoError::BadPreface {
                what: "reserved bytes 13..16 are not zero",
            });
        }
        Ok(Preface {
            major,
            minor,
            role: role?,
        })
    }

    /// Parses the preface received by a peer playing `our_role` and checks it: magic, the
    /// opposite role, the same major version. A newer (or older) minor is accepted.
    pub fn check_peer(b: &[u8; PREFACE_LEN], our_role: Role) -> Result<Preface, ProtoError> {
        let expected = our_role.peer();
        // Check the version before the role: a peer of another major may have moved fields.
        if b[..8] == MAGIC {
            let theirs = Version {
                major: u16::from_le_bytes([b[8], b[9]]),
                minor: u16::from_le_bytes([b[10], b[11]]),
            };
            if theirs.major != PROTOCOL_MAJOR {
                return Err(ProtoError::VersionMismatch {
                    ours: Version::CURRENT,
                    theirs,
                    our_role,
                });
            }
        }
        let p = Preface::parse(b).map_err(|e| match e {
            ProtoError::UnexpectedRole { found, .. } => ProtoError::UnexpectedRole { expected, found },
            e => e,
        })?;
        if p.role != expected {
            return Err(ProtoError::UnexpectedRole {
                expected,
                found: p.role as u8,
            });
        }
        Ok(p)
    }
}
