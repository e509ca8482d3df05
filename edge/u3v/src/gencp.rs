//! GenCP over USB bulk: the U3V control protocol (U3VCP) and its event channel.
//!
//! Every command and acknowledge is one bulk transfer: a 4-byte prefix, an 8-byte common command data
//! (CCD) header, then the specific command data (SCD) of `length` bytes. All fields little endian.
//!
//! ```text
//! command:      prefix u32 | flags u16  | command_id u16 | length u16 | request_id u16 | SCD
//! acknowledge:  prefix u32 | status u16 | command_id u16 | length u16 | request_id u16 | SCD
//! ```
//!
//! Sources: GenCP 1.x / USB3 Vision 1.0 sec. 5 as reflected in the AIA-contributed Wireshark dissector
//! `epan/dissectors/packet-u3v.c` (prefixes, command ids, status codes, CCD/SCD layouts), Aravis
//! `src/arvuvcp.h` and cameleon `device/src/u3v/protocol/{cmd,ack}.rs`.
//!
//! Reserved fields are written as zero and ignored on read.

use alloc::vec;
use alloc::vec::Vec;

use crate::bytes::{Reader, Writer};
use crate::Error;

/// Prefix of every control-channel command and acknowledge: the bytes `"U3VC"` read as a little-endian u32.
/// (Wireshark `U3V_CONTROL_PREFIX`, Aravis `ARV_UVCP_MAGIC`.)
pub const PREFIX_CONTROL: u32 = 0x4356_3355;
/// Prefix of event-channel commands: `"U3VE"`. (Wireshark `U3V_EVENT_PREFIX`.)
pub const PREFIX_EVENT: u32 = 0x4556_3355;

/// Prefix (4) + CCD (8): the bytes before the SCD in every command and acknowledge.
pub const HEADER_LEN: usize = 12;

/// CCD flags bit 14: the device must acknowledge this command. U3V hosts set it on every command.
/// (Wireshark `hf_u3v_acknowledge_required_flag` mask 0x4000; cameleon `CommandFlag::RequestAck`.)
pub const FLAG_REQUEST_ACK: u16 = 0x4000;
/// CCD flags bit 15: command resend. U3V devices answer it with [`Status::RESEND_NOT_SUPPORTED`].
/// (cameleon `CommandFlag::CommandResend`; not in the Wireshark dissector.)
pub const FLAG_COMMAND_RESEND: u16 = 0x8000;

/// GenCP command and acknowledge ids. A command id is even; its acknowledge is `id + 1`.
pub mod command_id {
    /// Read `count` bytes at `address`. (Wireshark `U3V_READMEM_CMD`.)
    pub const READMEM_CMD: u16 = 0x0800;
    /// Answer to READMEM: the bytes read.
    pub const READMEM_ACK: u16 = 0x0801;
    /// Write the SCD's data at `address`.
    pub const WRITEMEM_CMD: u16 = 0x0802;
    /// Answer to WRITEMEM: reserved u16 + number of bytes written.
    pub const WRITEMEM_ACK: u16 = 0x0803;
    /// Sent by the device instead of the real acknowledge when it needs more time than the maximum
    /// device response time; its SCD gives the new timeout. The real ack follows with the same request id.
    pub const PENDING_ACK: u16 = 0x0805;
    /// Several reads in one command (optional, ABRM capability bit 13). (cameleon only; not implemented here.)
    pub const READMEM_STACKED_CMD: u16 = 0x0806;
    /// Answer to READMEM_STACKED. (cameleon only.)
    pub const READMEM_STACKED_ACK: u16 = 0x0807;
    /// Several writes in one command (optional). (cameleon only; not implemented here.)
    pub const WRITEMEM_STACKED_CMD: u16 = 0x0808;
    /// Answer to WRITEMEM_STACKED. (cameleon only.)
    pub const WRITEMEM_STACKED_ACK: u16 = 0x0809;
    /// Event from the device on the event interface (prefix `"U3VE"`). (Wireshark `U3V_EVENT_CMD`.)
    pub const EVENT_CMD: u16 = 0x0C00;
    /// Host acknowledge of an event. (Wireshark `U3V_EVENT_ACK`.)
    pub const EVENT_ACK: u16 = 0x0C01;
}

/// A GenCP/U3V status code, carried by acknowledges and by the stream trailer.
///
/// Bit 15 set means error; bits 14..13 are the namespace: 0 = GenCP, 1 = technology specific (USB3 Vision),
/// 2 = device specific (cameleon `Status::parse`; Wireshark groups 0xA0xx/0xA1xx as U3V codes). Codes not
/// listed here decode fine and keep their value: callers match on the constants.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct Status(pub u16);

impl Status {
    /// Success.
    pub const SUCCESS: Self = Self(0x0000);
    /// The command is not implemented in the device.
    pub const NOT_IMPLEMENTED: Self = Self(0x8001);
    /// A CCD or SCD parameter of the command is invalid.
    pub const INVALID_PARAMETER: Self = Self(0x8002);
    /// The address does not exist.
    pub const INVALID_ADDRESS: Self = Self(0x8003);
    /// Write to a read-only address.
    pub const WRITE_PROTECT: Self = Self(0x8004);
    /// The address or length is not aligned as the register requires.
    pub const BAD_ALIGNMENT: Self = Self(0x8005);
    /// Read of an unreadable or write of an unwritable address (for example, in the current state).
    pub const ACCESS_DENIED: Self = Self(0x8006);
    /// The command receiver is busy; the host may retry.
    pub const BUSY: Self = Self(0x8007);
    /// Timeout waiting for an acknowledge (GenCP `MSG_TIMEOUT`). 0x8008..0x800A are GEV-only, not reused.
    pub const MSG_TIMEOUT: Self = Self(0x800B);
    /// The CCD is inconsistent with the data. 0x800C..0x800D are GEV-only.
    pub const INVALID_HEADER: Self = Self(0x800E);
    /// The receiver's configuration does not allow the command.
    pub const WRONG_CONFIG: Self = Self(0x800F);
    /// Generic error.
    pub const GENERIC_ERROR: Self = Self(0x8FFF);
    /// U3V: the resend flag is not supported.
    pub const RESEND_NOT_SUPPORTED: Self = Self(0xA001);
    /// U3V: the streaming endpoint is halted while the stream enable bit is set.
    pub const STREAM_ENDPOINT_HALTED: Self = Self(0xA002);
    /// U3V: an SIRM payload size write is not a multiple of the alignment.
    pub const PAYLOAD_SIZE_NOT_ALIGNED: Self = Self(0xA003);
    /// U3V: the SIRM registers are inconsistent, streaming cannot be enabled
    /// (Wireshark `U3V_STATUS_SI_REGISTERS_INCONSISTENT`; cameleon calls it `InvalidSiState`).
    pub const SI_REGISTERS_INCONSISTENT: Self = Self(0xA004);
    /// U3V: the event endpoint is halted while events are enabled. (cameleon only.)
    pub const EVENT_ENDPOINT_HALTED: Self = Self(0xA005);
    /// U3V stream trailer: part of the block's data was discarded by the device.
    /// (Wireshark `U3V_STATUS_DATA_DISCARDED`, cameleon `PayloadStatus::DataDiscarded`.)
    pub const DATA_DISCARDED: Self = Self(0xA100);
    /// U3V stream trailer: the device had more data than the SIRM transfer sizes allow; data was lost.
    /// (cameleon `PayloadStatus::DataOverrun`; not in the Wireshark dissector.)
    pub const DATA_OVERRUN: Self = Self(0xA101);

    pub const fn is_success(self) -> bool {
        self.0 == 0
    }

    /// Bit 15: the code reports an error.
    pub const fn is_error(self) -> bool {
        self.0 & 0x8000 != 0
    }

    /// Bits 14..13: 0 = GenCP, 1 = USB3 Vision, 2 = device specific, 3 = reserved.
    pub const fn namespace(self) -> u8 {
        ((self.0 >> 13) & 0b11) as u8
    }

    /// The constant's name, for the codes listed above.
    pub const fn name(self) -> Option<&'static str> {
        Some(match self.0 {
            0x0000 => "SUCCESS",
            0x8001 => "NOT_IMPLEMENTED",
            0x8002 => "INVALID_PARAMETER",
            0x8003 => "INVALID_ADDRESS",
            0x8004 => "WRITE_PROTECT",
            0x8005 => "BAD_ALIGNMENT",
            0x8006 => "ACCESS_DENIED",
            0x8007 => "BUSY",
            0x800B => "MSG_TIMEOUT",
            0x800E => "INVALID_HEADER",
            0x800F => "WRONG_CONFIG",
            0x8FFF => "GENERIC_ERROR",
            0xA001 => "RESEND_NOT_SUPPORTED",
            0xA002 => "STREAM_ENDPOINT_HALTED",
            0xA003 => "PAYLOAD_SIZE_NOT_ALIGNED",
            0xA004 => "SI_REGISTERS_INCONSISTENT",
            0xA005 => "EVENT_ENDPOINT_HALTED",
            0xA100 => "DATA_DISCARDED",
            0xA101 => "DATA_OVERRUN",
            _ => return None,
        })
    }
}

impl core::fmt::Debug for Status {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self.name() {
            Some(n) => write!(f, "{n}({:#06x})", self.0),
            None => write!(f, "Status({:#06x})", self.0),
        }
    }
}

impl core::fmt::Display for Status {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        core::fmt::Debug::fmt(self, f)
    }
}

/// Request ids for successive commands. The device echoes the id in its acknowledge (and in any
/// PENDING_ACK). Like Aravis `arv_uvcp_next_packet_id`, 0 is never used: after 0xFFFF comes 1.
#[derive(Debug, Clone, Default)]
pub struct RequestIdCounter {
    last: u16,
}

impl RequestIdCounter {
    pub const fn new() -> Self {
        Self { last: 0 }
    }

    /// The id for the next command.
    pub fn next_id(&mut self) -> u16 {
        self.last = if self.last == u16::MAX { 1 } else { self.last + 1 };
        self.last
    }
}

/// Largest READMEM count whose acknowledge fits `max_ack_transfer_length` (SBRM register).
pub fn max_read_count(max_ack_transfer_length: u32) -> u16 {
    (max_ack_transfer_length.saturating_sub(HEADER_LEN as u32)).min(u16::MAX as u32) as u16
}

/// Largest WRITEMEM data length whose command fits `max_command_transfer_length` (SBRM register):
/// the SCD is address (8) + data, and the SCD length field is a u16.
pub fn max_write_len(max_command_transfer_length: u32) -> u16 {
    (max_command_transfer_length.saturating_sub(HEADER_LEN as u32 + 8)).min(u16::MAX as u32 - 8) as u16
}

/// A command's specific part.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command<'a> {
    /// SCD: address u64, reserved u16, count u16 (12 bytes).
    ReadMem { address: u64, count: u16 },
    /// SCD: address u64, then the data (8 + n bytes).
    WriteMem { address: u64, data: &'a [u8] },
}

/// A control-channel command: what the host sends on the control interface's bulk-out endpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CommandPacket<'a> {
    /// CCD flags; [`FLAG_REQUEST_ACK`] for every command a U3V host sends.
    pub flags: u16,
    pub request_id: u16,
    pub command: Command<'a>,
}

const WHAT_CMD: &str = "GenCP command";
const WHAT_ACK: &str = "GenCP acknowledge";

impl<'a> CommandPacket<'a> {
    /// READMEM with the request-ack flag set.
    pub const fn read_mem(request_id: u16, address: u64, count: u16) -> Self {
        Self {
            flags: FLAG_REQUEST_ACK,
            request_id,
            command: Command::ReadMem { address, count },
        }
    }

    /// WRITEMEM with the request-ack flag set.
    pub const fn write_mem(request_id: u16, address: u64, data: &'a [u8]) -> Self {
        Self {
            flags: FLAG_REQUEST_ACK,
            request_id,
            command: Command::WriteMem { address, data },
        }
    }

    pub const fn command_id(&self) -> u16 {
        match self.command {
            Command::ReadMem { .. } => command_id::READMEM_CMD,
            Command::WriteMem { .. } => command_id::WRITEMEM_CMD,
        }
    }

    /// The id of the acknowledge that answers this command.
    pub const fn ack_id(&self) -> u16 {
        self.command_id() + 1
    }

    /// Length of the SCD (the CCD's `length` field).
    pub const fn scd_len(&self) -> usize {
        match self.command {
            Command::ReadMem { .. } => 12,
            Command::WriteMem { data, .. } => 8 + data.len(),
        }
    }

    pub const fn encoded_len(&self) -> usize {
        HEADER_LEN + self.scd_len()
    }

    /// Largest acknowledge this command can provoke (a PENDING_ACK is 16 bytes), to size the bulk-in buffer.
    pub const fn max_ack_len(&self) -> usize {
        let scd = match self.command {
            Command::ReadMem { count, .. } => count as usize,
            Command::WriteMem { .. } => 4,
        };
        HEADER_LEN + if scd < 4 { 4 } else { scd }
    }

    /// Writes the command into `out`; returns the number of bytes written.
    pub fn encode_into(&self, out: &mut [u8]) -> Result<usize, Error> {
        let scd_len = self.scd_len();
        if scd_len > u16::MAX as usize {
            return Err(Error::TooLarge {
                what: WHAT_CMD,
                field: "length",
                value: scd_len as u64,
                max: 0xFFFF,
            });
        }
        let mut w = Writer::new(out, HEADER_LEN + scd_len, WHAT_CMD)?;
        w.u32(PREFIX_CONTROL);
        w.u16(self.flags);
        w.u16(self.command_id());
        w.u16(scd_len as u16);
        w.u16(self.request_id);
        match self.command {
            Command::ReadMem { address, count } => {
                w.u64(address);
                w.u16(0);
                w.u16(count);
            }
            Command::WriteMem { address, data } => {
                w.u64(address);
                w.bytes(data);
            }
        }
        Ok(w.written())
    }

    pub fn to_vec(&self) -> Result<Vec<u8>, Error> {
        let mut v = vec![0u8; self.encoded_len()];
        self.encode_into(&mut v)?;
        Ok(v)
    }

    /// Decodes one command transfer; `buf` must be exactly the transferred bytes.
    pub fn decode(buf: &'a [u8]) -> Result<Self, Error> {
        let mut r = Reader::new(buf, WHAT_CMD);
        let prefix = r.u32()?;
        if prefix != PREFIX_CONTROL {
            return Err(Error::BadPrefix {
                what: WHAT_CMD,
                expected: PREFIX_CONTROL,
                found: prefix,
            });
        }
        let flags = r.u16()?;
        let id = r.u16()?;
        let len = r.u16()? as usize;
        let request_id = r.u16()?;
        let scd = scd_exact(&mut r, len, buf.len(), WHAT_CMD)?;
        let mut s = Reader::new(scd, WHAT_CMD);
        let command = match id {
            command_id::READMEM_CMD => {
                if len != 12 {
                    return Err(Error::Inconsistent {
                        what: WHAT_CMD,
                        field: "length",
                        value: len as u64,
                        why: "a READMEM SCD is 12 bytes",
                    });
                }
                let address = s.u64()?;
                let _reserved = s.u16()?;
                Command::ReadMem {
                    address,
                    count: s.u16()?,
                }
            }
            command_id::WRITEMEM_CMD => {
                let address = s.u64()?;
                Command::WriteMem {
                    address,
                    data: s.rest(),
                }
            }
            other => {
                return Err(Error::UnknownValue {
                    what: WHAT_CMD,
                    field: "command_id",
                    value: other.into(),
                })
            }
        };
        Ok(Self {
            flags,
            request_id,
            command,
        })
    }
}

/// Reads the SCD and checks that the CCD length matches the transfer exactly.
fn scd_exact<'a>(r: &mut Reader<'a>, len: usize, total: usize, what: &'static str) -> Result<&'a [u8], Error> {
    let scd = r.take(len)?;
    if total != HEADER_LEN + len {
        return Err(Error::Inconsistent {
            what,
            field: "length",
            value: len as u64,
            why: "the transfer holds bytes after the SCD",
        });
    }
    Ok(scd)
}

/// An acknowledge's specific part.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ack<'a> {
    /// READMEM_ACK: the bytes read (empty when the status is an error).
    ReadMem { data: &'a [u8] },
    /// WRITEMEM_ACK: SCD reserved u16 + length written u16; `None` when the SCD is empty (a device
    /// without the "written length field" capability, or an error status).
    WriteMem { bytes_written: Option<u16> },
    /// PENDING_ACK: SCD reserved u16 + time to completion in ms u16. The status is SUCCESS.
    Pending { timeout_ms: u16 },
}

/// A control-channel acknowledge: what the device returns on the control interface's bulk-in endpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AckPacket<'a> {
    pub status: Status,
    pub request_id: u16,
    pub ack: Ack<'a>,
}

impl<'a> AckPacket<'a> {
    pub const fn command_id(&self) -> u16 {
        match self.ack {
            Ack::ReadMem { .. } => command_id::READMEM_ACK,
            Ack::WriteMem { .. } => command_id::WRITEMEM_ACK,
            Ack::Pending { .. } => command_id::PENDING_ACK,
        }
    }

    pub const fn scd_len(&self) -> usize {
        match self.ack {
            Ack::ReadMem { data } => data.len(),
            Ack::WriteMem { bytes_written: Some(_) } | Ack::Pending { .. } => 4,
            Ack::WriteMem { bytes_written: None } => 0,
        }
    }

    pub const fn encoded_len(&self) -> usize {
        HEADER_LEN + self.scd_len()
    }

    /// Writes the acknowledge into `out`; returns the number of bytes written.
    pub fn encode_into(&self, out: &mut [u8]) -> Result<usize, Error> {
        let scd_len = self.scd_len();
        if scd_len > u16::MAX as usize {
            return Err(Error::TooLarge {
                what: WHAT_ACK,
                field: "length",
                value: scd_len as u64,
                max: 0xFFFF,
            });
        }
        let mut w = Writer::new(out, HEADER_LEN + scd_len, WHAT_ACK)?;
        w.u32(PREFIX_CONTROL);
        w.u16(self.status.0);
        w.u16(self.command_id());
        w.u16(scd_len as u16);
        w.u16(self.request_id);
        match self.ack {
            Ack::ReadMem { data } => w.bytes(data),
            Ack::WriteMem { bytes_written: Some(n) } => {
                w.u16(0);
                w.u16(n);
            }
            Ack::WriteMem { bytes_written: None } => {}
            Ack::Pending { timeout_ms } => {
                w.u16(0);
                w.u16(timeout_ms);
            }
        }
        Ok(w.written())
    }

    pub fn to_vec(&self) -> Result<Vec<u8>, Error> {
        let mut v = vec![0u8; self.encoded_len()];
        self.encode_into(&mut v)?;
        Ok(v)
    }

    /// Decodes one acknowledge transfer; `buf` must be exactly the transferred bytes.
    pub fn decode(buf: &'a [u8]) -> Result<Self, Error> {
        let mut r = Reader::new(buf, WHAT_ACK);
        let prefix = r.u32()?;
        if prefix != PREFIX_CONTROL {
            return Err(Error::BadPrefix {
                what: WHAT_ACK,
                expected: PREFIX_CONTROL,
                found: prefix,
            });
        }
        let status = Status(r.u16()?);
        let id = r.u16()?;
        let len = r.u16()? as usize;
        let request_id = r.u16()?;
        let scd = scd_exact(&mut r, len, buf.len(), WHAT_ACK)?;
        let mut s = Reader::new(scd, WHAT_ACK);
        let four = |len: usize, why| {
            if len == 4 {
                Ok(())
            } else {
                Err(Error::Inconsistent {
                    what: WHAT_ACK,
                    field: "length",
                    value: len as u64,
                    why,
                })
            }
        };
        let ack = match id {
            command_id::READMEM_ACK => Ack::ReadMem { data: scd },
            command_id::WRITEMEM_ACK if len == 0 => Ack::WriteMem { bytes_written: None },
            command_id::WRITEMEM_ACK => {
                four(len, "a WRITEMEM_ACK SCD is 0 or 4 bytes")?;
                let _reserved = s.u16()?;
                Ack::WriteMem {
                    bytes_written: Some(s.u16()?),
                }
            }
            command_id::PENDING_ACK => {
                four(len, "a PENDING_ACK SCD is 4 bytes")?;
                let _reserved = s.u16()?;
                Ack::Pending { timeout_ms: s.u16()? }
            }
            other => {
                return Err(Error::UnknownValue {
                    what: WHAT_ACK,
                    field: "command_id",
                    value: other.into(),
                })
            }
        };
        Ok(Self {
            status,
            request_id,
            ack,
        })
    }
}

/// One event on the event interface (prefix `"U3VE"`, command id EVENT_CMD).
///
/// SCD layout as the Wireshark dissector reads it: reserved u16, event id u16, timestamp u64, data.
/// Event ids 0x0000..=0x8000 are standard, 0x8001..=0x8FFF errors, 0x9000.. device specific;
/// 0x4FFF is the test event. (GenCP multi-event devices may use the first u16 as an event size: not
/// verified, so it is kept raw as `reserved`.)
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EventPacket<'a> {
    pub flags: u16,
    pub request_id: u16,
    pub reserved: u16,
    pub event_id: u16,
    pub timestamp: u64,
    pub data: &'a [u8],
}

/// The U3V test event id. (Wireshark `U3V_EVENT_TESTEVENT`.)
pub const EVENT_ID_TEST: u16 = 0x4FFF;

const WHAT_EVENT: &str = "GenCP event";

impl<'a> EventPacket<'a> {
    pub const fn encoded_len(&self) -> usize {
        HEADER_LEN + 12 + self.data.len()
    }

    pub fn encode_into(&self, out: &mut [u8]) -> Result<usize, Error> {
        let scd_len = 12 + self.data.len();
        if scd_len > u16::MAX as usize {
            return Err(Error::TooLarge {
                what: WHAT_EVENT,
                field: "length",
                value: scd_len as u64,
                max: 0xFFFF,
            });
        }
        let mut w = Writer::new(out, HEADER_LEN + scd_len, WHAT_EVENT)?;
        w.u32(PREFIX_EVENT);
        w.u16(self.flags);
        w.u16(command_id::EVENT_CMD);
        w.u16(scd_len as u16);
        w.u16(self.request_id);
        w.u16(self.reserved);
        w.u16(self.event_id);
        w.u64(self.timestamp);
        w.bytes(self.data);
        Ok(w.written())
    }

    pub fn decode(buf: &'a [u8]) -> Result<Self, Error> {
        let mut r = Reader::new(buf, WHAT_EVENT);
        let prefix = r.u32()?;
        if prefix != PREFIX_EVENT {
            return Err(Error::BadPrefix {
                what: WHAT_EVENT,
                expected: PREFIX_EVENT,
                found: prefix,
            });
        }
        let flags = r.u16()?;
        let id = r.u16()?;
        if id != command_id::EVENT_CMD {
            return Err(Error::UnknownValue {
                what: WHAT_EVENT,
                field: "command_id",
                value: id.into(),
            });
        }
        let len = r.u16()? as usize;
        let request_id = r.u16()?;
        let scd = scd_exact(&mut r, len, buf.len(), WHAT_EVENT)?;
        let mut s = Reader::new(scd, WHAT_EVENT);
        Ok(Self {
            flags,
            request_id,
            reserved: s.u16()?,
            event_id: s.u16()?,
            timestamp: s.u64()?,
            data: s.rest(),
        })
    }
}
