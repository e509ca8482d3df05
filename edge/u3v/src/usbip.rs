//! The USB/IP wire format (Linux `Documentation/usb/usbip_protocol.rst`, protocol version 1.1.1), no I/O.
//!
//! Two phases on one TCP connection. First the *operations*: an 8-byte common header (version, code,
//! status) followed by OP_REQ_DEVLIST / OP_REP_DEVLIST (the exported devices, each a 312-byte
//! `usbip_usb_device` record followed by 4-byte `usbip_usb_interface` records) or OP_REQ_IMPORT (a
//! 32-byte bus id) / OP_REP_IMPORT (status, then on success the device record without interfaces).
//! After a successful import the connection carries *URBs*: 48-byte headers (a 20-byte
//! `usbip_header_basic` plus a command-specific part padded to 28 bytes) for USBIP_CMD_SUBMIT,
//! USBIP_RET_SUBMIT, USBIP_CMD_UNLINK and USBIP_RET_UNLINK, each optionally followed by the transfer
//! buffer and ISO packet descriptors.
//!
//! Every multi-byte field is big endian (network order), except the 8-byte USB setup packet, which is
//! carried as on the USB wire (little-endian `wValue`, `wIndex`, `wLength`).
//!
//! | URB header off | size | CMD_SUBMIT | RET_SUBMIT | CMD_UNLINK | RET_UNLINK |
//! |---|---|---|---|---|---|
//! | 0x00 | 4 | command 1 | command 3 | command 2 | command 4 |
//! | 0x04 | 4 | seqnum | seqnum | seqnum | seqnum |
//! | 0x08 | 4 | devid (busnum << 16 \| devnum) | 0 | devid | 0 |
//! | 0x0C | 4 | direction (0 out, 1 in) | 0 | direction | 0 |
//! | 0x10 | 4 | ep (0..15) | 0 | 0 | 0 |
//! | 0x14 | 4 | transfer_flags | status (0 or -errno) | unlink_seqnum | status (-ECONNRESET or 0) |
//! | 0x18 | 4 | transfer_buffer_length | actual_length | padding | padding |
//! | 0x1C | 4 | start_frame (0 if not ISO) | start_frame | padding | padding |
//! | 0x20 | 4 | number_of_packets (0xffffffff if not ISO) | number_of_packets | padding | padding |
//! | 0x24 | 4 | interval | error_count | padding | padding |
//! | 0x28 | 8 | setup packet | padding | padding | padding |
//!
//! CMD_SUBMIT carries `transfer_buffer_length` bytes for an OUT transfer; RET_SUBMIT carries
//! `actual_length` bytes for an IN transfer (the direction is the one of the submit it answers, since
//! the server writes 0 there). ISO descriptors (16 bytes each: offset, length, actual_length, status)
//! follow the buffer when `number_of_packets` is neither 0 nor 0xffffffff (the document says 0xffffffff
//! for non-ISO; implementations also write 0, so both are read as "not ISO").

use alloc::string::String;
use alloc::vec::Vec;

use crate::Error;

/// Protocol version 1.1.1, binary-coded decimal.
pub const VERSION: u16 = 0x0111;

/// Operation codes of the common header.
pub mod op {
    pub const REQ_DEVLIST: u16 = 0x8005;
    pub const REP_DEVLIST: u16 = 0x0005;
    pub const REQ_IMPORT: u16 = 0x8003;
    pub const REP_IMPORT: u16 = 0x0003;
}

/// Operation status: 0 OK; the user-space tools answer 1 (`ST_NA`) for an unknown or busy device.
pub mod op_status {
    pub const OK: u32 = 0;
    pub const NA: u32 = 1;
    pub const DEV_BUSY: u32 = 2;
    pub const DEV_ERR: u32 = 3;
    pub const NODEV: u32 = 4;
    pub const ERROR: u32 = 5;
}

/// URB command codes.
pub mod command {
    pub const CMD_SUBMIT: u32 = 0x0000_0001;
    pub const CMD_UNLINK: u32 = 0x0000_0002;
    pub const RET_SUBMIT: u32 = 0x0000_0003;
    pub const RET_UNLINK: u32 = 0x0000_0004;
}

/// `transfer_flags` of CMD_SUBMIT (`USBIP_URB_*`, include/uapi/linux/usbip.h).
pub mod urb_flags {
    pub const SHORT_NOT_OK: u32 = 0x0001;
    pub const ISO_ASAP: u32 = 0x0002;
    pub const ZERO_PACKET: u32 = 0x0040;
    pub const NO_INTERRUPT: u32 = 0x0080;
    pub const DIR_IN: u32 = 0x0200;
}

/// `speed` of a device record: the kernel's `enum usb_device_speed`.
pub mod speed {
    pub const UNKNOWN: u32 = 0;
    pub const LOW: u32 = 1;
    pub const FULL: u32 = 2;
    pub const HIGH: u32 = 3;
    pub const WIRELESS: u32 = 4;
    pub const SUPER: u32 = 5;
    pub const SUPER_PLUS: u32 = 6;
}

/// Linux errno values as URB statuses carry them (negated on the wire).
pub mod errno {
    pub const ENOENT: i32 = 2;
    pub const ENODEV: i32 = 19;
    pub const EPIPE: i32 = 32;
    pub const ETIME: i32 = 62;
    pub const EPROTO: i32 = 71;
    pub const EOVERFLOW: i32 = 75;
    pub const ECONNRESET: i32 = 104;
    pub const ESHUTDOWN: i32 = 108;
    pub const ETIMEDOUT: i32 = 110;
}

/// Length of the operation common header.
pub const OP_HEADER_LEN: usize = 8;
/// `SYSFS_PATH_MAX`.
pub const PATH_LEN: usize = 256;
/// `SYSFS_BUS_ID_SIZE`.
pub const BUSID_LEN: usize = 32;
/// `usbip_usb_device`: path, busid, busnum, devnum, speed, ids, six u8 fields.
pub const USB_DEVICE_LEN: usize = PATH_LEN + BUSID_LEN + 3 * 4 + 3 * 2 + 6;
/// `usbip_usb_interface`: class, subclass, protocol, padding.
pub const USB_INTERFACE_LEN: usize = 4;
/// OP_REQ_IMPORT: header and bus id.
pub const REQ_IMPORT_LEN: usize = OP_HEADER_LEN + BUSID_LEN;
/// Every URB header.
pub const HEADER_LEN: usize = 48;
/// One ISO packet descriptor.
pub const ISO_DESCRIPTOR_LEN: usize = 16;
/// `number_of_packets` of a non-ISO transfer, as the protocol document asks.
pub const NON_ISO_PACKETS: u32 = 0xFFFF_FFFF;

fn be_u16(b: &[u8], at: usize) -> u16 {
    u16::from_be_bytes([b[at], b[at + 1]])
}

fn be_u32(b: &[u8], at: usize) -> u32 {
    u32::from_be_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

fn need(buf: &[u8], n: usize, what: &'static str) -> Result<(), Error> {
    if buf.len() < n {
        Err(Error::Truncated {
            what,
            need: n,
            got: buf.len(),
        })
    } else {
        Ok(())
    }
}

/// A NUL-padded fixed-size string field: the bytes before the first NUL, as UTF-8.
fn fixed_str(b: &[u8], what: &'static str, field: &'static str) -> Result<String, Error> {
    let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
    core::str::from_utf8(&b[..end])
        .map(String::from)
        .map_err(|_| Error::BadString { what, field })
}

fn put_fixed_str(
    out: &mut Vec<u8>,
    s: &str,
    size: usize,
    what: &'static str,
    field: &'static str,
) -> Result<(), Error> {
    // One byte stays for the terminating NUL, as the C side expects.
    if s.len() >= size || s.as_bytes().contains(&0) {
        return Err(Error::TooLarge {
            what,
            field,
            value: s.len() as u64,
            max: size as u64 - 1,
        });
    }
    out.extend_from_slice(s.as_bytes());
    out.resize(out.len() + size - s.len(), 0);
    Ok(())
}

/// The common header of every operation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OpHeader {
    pub version: u16,
    pub code: u16,
    pub status: u32,
}

impl OpHeader {
    pub const fn new(code: u16, status: u32) -> Self {
        Self {
            version: VERSION,
            code,
            status,
        }
    }

    pub fn encode(&self) -> [u8; OP_HEADER_LEN] {
        let mut b = [0u8; OP_HEADER_LEN];
        b[0..2].copy_from_slice(&self.version.to_be_bytes());
        b[2..4].copy_from_slice(&self.code.to_be_bytes());
        b[4..8].copy_from_slice(&self.status.to_be_bytes());
        b
    }

    /// Decodes the 8 bytes; the version is returned as read (the caller decides whether it talks it).
    pub fn decode(buf: &[u8]) -> Result<Self, Error> {
        need(buf, OP_HEADER_LEN, "USB/IP operation header")?;
        let h = Self {
            version: be_u16(buf, 0),
            code: be_u16(buf, 2),
            status: be_u32(buf, 4),
        };
        match h.code {
            op::REQ_DEVLIST | op::REP_DEVLIST | op::REQ_IMPORT | op::REP_IMPORT => Ok(h),
            c => Err(Error::UnknownValue {
                what: "USB/IP operation header",
                field: "code",
                value: c.into(),
            }),
        }
    }
}

/// `usbip_usb_device`: one exported device as DEVLIST and IMPORT describe it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UsbDevice {
    /// sysfs path on the server (informative).
    pub path: String,
    /// Bus id the client imports by, e.g. `"1-1"`.
    pub busid: String,
    pub busnum: u32,
    pub devnum: u32,
    /// [`speed`] value.
    pub speed: u32,
    pub id_vendor: u16,
    pub id_product: u16,
    pub bcd_device: u16,
    pub device_class: u8,
    pub device_subclass: u8,
    pub device_protocol: u8,
    pub configuration_value: u8,
    pub num_configurations: u8,
    pub num_interfaces: u8,
}

const WHAT_DEV: &str = "USB/IP device record";

impl UsbDevice {
    /// `devid` of the URB headers for this device: `busnum << 16 | devnum`.
    pub const fn devid(&self) -> u32 {
        (self.busnum << 16) | (self.devnum & 0xFFFF)
    }

    /// Appends the 312-byte record. Fails when `path` or `busid` does not fit its field.
    pub fn encode_into(&self, out: &mut Vec<u8>) -> Result<(), Error> {
        put_fixed_str(out, &self.path, PATH_LEN, WHAT_DEV, "path")?;
        put_fixed_str(out, &self.busid, BUSID_LEN, WHAT_DEV, "busid")?;
        for v in [self.busnum, self.devnum, self.speed] {
            out.extend_from_slice(&v.to_be_bytes());
        }
        for v in [self.id_vendor, self.id_product, self.bcd_device] {
            out.extend_from_slice(&v.to_be_bytes());
        }
        out.extend_from_slice(&[
            self.device_class,
            self.device_subclass,
            self.device_protocol,
            self.configuration_value,
            self.num_configurations,
            self.num_interfaces,
        ]);
        Ok(())
    }

    pub fn decode(buf: &[u8]) -> Result<Self, Error> {
        need(buf, USB_DEVICE_LEN, WHAT_DEV)?;
        let o = PATH_LEN + BUSID_LEN;
        Ok(Self {
            path: fixed_str(&buf[..PATH_LEN], WHAT_DEV, "path")?,
            busid: fixed_str(&buf[PATH_LEN..o], WHAT_DEV, "busid")?,
            busnum: be_u32(buf, o),
            devnum: be_u32(buf, o + 4),
            speed: be_u32(buf, o + 8),
            id_vendor: be_u16(buf, o + 12),
            id_product: be_u16(buf, o + 14),
            bcd_device: be_u16(buf, o + 16),
            device_class: buf[o + 18],
            device_subclass: buf[o + 19],
            device_protocol: buf[o + 20],
            configuration_value: buf[o + 21],
            num_configurations: buf[o + 22],
            num_interfaces: buf[o + 23],
        })
    }
}

/// `usbip_usb_interface`: the class triple of one interface (DEVLIST only).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UsbInterface {
    pub class: u8,
    pub subclass: u8,
    pub protocol: u8,
}

impl UsbInterface {
    pub const fn encode(&self) -> [u8; USB_INTERFACE_LEN] {
        [self.class, self.subclass, self.protocol, 0]
    }

    pub fn decode(buf: &[u8]) -> Result<Self, Error> {
        need(buf, USB_INTERFACE_LEN, "USB/IP interface record")?;
        Ok(Self {
            class: buf[0],
            subclass: buf[1],
            protocol: buf[2],
        })
    }
}

/// One entry of OP_REP_DEVLIST.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ExportedDevice {
    pub device: UsbDevice,
    /// As many as `device.num_interfaces`.
    pub interfaces: Vec<UsbInterface>,
}

/// OP_REQ_DEVLIST.
pub fn encode_req_devlist() -> [u8; OP_HEADER_LEN] {
    OpHeader::new(op::REQ_DEVLIST, 0).encode()
}

/// OP_REP_DEVLIST with status OK. Fails when a device's interface count disagrees with its record.
pub fn encode_rep_devlist(devices: &[ExportedDevice]) -> Result<Vec<u8>, Error> {
    let mut out = Vec::new();
    out.extend_from_slice(&OpHeader::new(op::REP_DEVLIST, op_status::OK).encode());
    out.extend_from_slice(&(devices.len() as u32).to_be_bytes());
    for d in devices {
        if d.interfaces.len() != d.device.num_interfaces as usize {
            return Err(Error::Inconsistent {
                what: "OP_REP_DEVLIST",
                field: "bNumInterfaces",
                value: d.device.num_interfaces.into(),
                why: "differs from the number of interface records",
            });
        }
        d.device.encode_into(&mut out)?;
        for i in &d.interfaces {
            out.extend_from_slice(&i.encode());
        }
    }
    Ok(out)
}

/// Decodes a whole OP_REP_DEVLIST from `buf`; returns the devices and the bytes used. A reply with a
/// non-OK status carries no list (the status is returned as [`Error::UnknownValue`] on `status`).
pub fn decode_rep_devlist(buf: &[u8]) -> Result<(Vec<ExportedDevice>, usize), Error> {
    let h = OpHeader::decode(buf)?;
    expect_code(h, op::REP_DEVLIST, "OP_REP_DEVLIST")?;
    need(buf, OP_HEADER_LEN + 4, "OP_REP_DEVLIST")?;
    let n = be_u32(buf, OP_HEADER_LEN);
    let mut at = OP_HEADER_LEN + 4;
    let mut devices = Vec::new();
    for _ in 0..n {
        // Each device needs at least its record, so a huge count fails on the bytes, not on memory.
        let device = UsbDevice::decode(buf.get(at..).unwrap_or(&[]))?;
        at += USB_DEVICE_LEN;
        let mut interfaces = Vec::new();
        for _ in 0..device.num_interfaces {
            interfaces.push(UsbInterface::decode(buf.get(at..).unwrap_or(&[]))?);
            at += USB_INTERFACE_LEN;
        }
        devices.push(ExportedDevice { device, interfaces });
    }
    Ok((devices, at))
}

fn expect_code(h: OpHeader, code: u16, what: &'static str) -> Result<(), Error> {
    if h.code != code {
        return Err(Error::UnknownValue {
            what,
            field: "code",
            value: h.code.into(),
        });
    }
    if h.status != op_status::OK && code != op::REQ_IMPORT && code != op::REQ_DEVLIST {
        return Err(Error::UnknownValue {
            what,
            field: "status",
            value: h.status.into(),
        });
    }
    Ok(())
}

/// OP_REQ_IMPORT for `busid`.
pub fn encode_req_import(busid: &str) -> Result<[u8; REQ_IMPORT_LEN], Error> {
    let mut v = Vec::with_capacity(REQ_IMPORT_LEN);
    v.extend_from_slice(&OpHeader::new(op::REQ_IMPORT, 0).encode());
    put_fixed_str(&mut v, busid, BUSID_LEN, "OP_REQ_IMPORT", "busid")?;
    let mut out = [0u8; REQ_IMPORT_LEN];
    out.copy_from_slice(&v);
    Ok(out)
}

/// The bus id of an OP_REQ_IMPORT.
pub fn decode_req_import(buf: &[u8]) -> Result<String, Error> {
    let h = OpHeader::decode(buf)?;
    expect_code(h, op::REQ_IMPORT, "OP_REQ_IMPORT")?;
    need(buf, REQ_IMPORT_LEN, "OP_REQ_IMPORT")?;
    fixed_str(&buf[OP_HEADER_LEN..REQ_IMPORT_LEN], "OP_REQ_IMPORT", "busid")
}

/// OP_REP_IMPORT: with `Some(device)` status OK and the record; with `None` the header alone with
/// `status` (non-zero), as the user-space server answers a refused import.
pub fn encode_rep_import(device: Option<&UsbDevice>, status: u32) -> Result<Vec<u8>, Error> {
    let mut out = Vec::with_capacity(OP_HEADER_LEN + USB_DEVICE_LEN);
    match device {
        Some(d) => {
            out.extend_from_slice(&OpHeader::new(op::REP_IMPORT, op_status::OK).encode());
            d.encode_into(&mut out)?;
        }
        None => out.extend_from_slice(&OpHeader::new(op::REP_IMPORT, status.max(1)).encode()),
    }
    Ok(out)
}

/// Decodes OP_REP_IMPORT: `Ok(Err(status))` for a refused import (8 bytes), `Ok(Ok(device))` otherwise.
pub fn decode_rep_import(buf: &[u8]) -> Result<Result<UsbDevice, u32>, Error> {
    let h = OpHeader::decode(buf)?;
    if h.code != op::REP_IMPORT {
        return Err(Error::UnknownValue {
            what: "OP_REP_IMPORT",
            field: "code",
            value: h.code.into(),
        });
    }
    if h.status != op_status::OK {
        return Ok(Err(h.status));
    }
    UsbDevice::decode(&buf[OP_HEADER_LEN..]).map(Ok)
}

/// The 8-byte USB setup packet of a control transfer (USB 2.0 sec. 9.3), little endian inside.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SetupPacket {
    pub request_type: u8,
    pub request: u8,
    pub value: u16,
    pub index: u16,
    pub length: u16,
}

impl SetupPacket {
    pub fn to_bytes(&self) -> [u8; 8] {
        let v = self.value.to_le_bytes();
        let i = self.index.to_le_bytes();
        let l = self.length.to_le_bytes();
        [self.request_type, self.request, v[0], v[1], i[0], i[1], l[0], l[1]]
    }

    pub const fn from_bytes(b: [u8; 8]) -> Self {
        Self {
            request_type: b[0],
            request: b[1],
            value: u16::from_le_bytes([b[2], b[3]]),
            index: u16::from_le_bytes([b[4], b[5]]),
            length: u16::from_le_bytes([b[6], b[7]]),
        }
    }

    /// Data stage direction: bit 7 of bmRequestType.
    pub const fn is_in(&self) -> bool {
        self.request_type & 0x80 != 0
    }
}

/// URB direction of `usbip_header_basic`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Direction {
    Out,
    In,
}

impl Direction {
    pub const fn to_u32(self) -> u32 {
        match self {
            Self::Out => 0,
            Self::In => 1,
        }
    }
}

/// The command-specific part of a URB header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Body {
    CmdSubmit {
        transfer_flags: u32,
        transfer_buffer_length: u32,
        start_frame: i32,
        number_of_packets: u32,
        interval: i32,
        setup: [u8; 8],
    },
    RetSubmit {
        /// 0 or a negative errno.
        status: i32,
        actual_length: u32,
        start_frame: i32,
        number_of_packets: u32,
        error_count: i32,
    },
    CmdUnlink {
        unlink_seqnum: u32,
    },
    RetUnlink {
        /// `-ECONNRESET` when the URB was unlinked, 0 when it had completed already.
        status: i32,
    },
}

/// A 48-byte URB header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    pub seqnum: u32,
    pub devid: u32,
    pub direction: Direction,
    pub ep: u32,
    pub body: Body,
}

const WHAT_HDR: &str = "USB/IP URB header";

/// Whether `number_of_packets` announces ISO descriptors, and how many.
pub const fn iso_packet_count(number_of_packets: u32) -> usize {
    if number_of_packets == NON_ISO_PACKETS {
        0
    } else {
        number_of_packets as usize
    }
}

impl Header {
    /// A non-ISO CMD_SUBMIT.
    pub fn submit(seqnum: u32, devid: u32, direction: Direction, ep: u32, length: u32, setup: [u8; 8]) -> Self {
        Self {
            seqnum,
            devid,
            direction,
            ep,
            body: Body::CmdSubmit {
                transfer_flags: if direction == Direction::In {
                    urb_flags::DIR_IN
                } else {
                    0
                },
                transfer_buffer_length: length,
                start_frame: 0,
                number_of_packets: NON_ISO_PACKETS,
                interval: 0,
                setup,
            },
        }
    }

    /// A non-ISO RET_SUBMIT answering `seqnum` (devid, direction and ep zero, as a server writes them).
    pub fn ret_submit(seqnum: u32, status: i32, actual_length: u32) -> Self {
        Self {
            seqnum,
            devid: 0,
            direction: Direction::Out,
            ep: 0,
            body: Body::RetSubmit {
                status,
                actual_length,
                start_frame: 0,
                number_of_packets: NON_ISO_PACKETS,
                error_count: 0,
            },
        }
    }

    pub fn command(&self) -> u32 {
        match self.body {
            Body::CmdSubmit { .. } => command::CMD_SUBMIT,
            Body::RetSubmit { .. } => command::RET_SUBMIT,
            Body::CmdUnlink { .. } => command::CMD_UNLINK,
            Body::RetUnlink { .. } => command::RET_UNLINK,
        }
    }

    pub fn encode(&self) -> [u8; HEADER_LEN] {
        let mut b = [0u8; HEADER_LEN];
        let mut put = |at: usize, v: u32| b[at..at + 4].copy_from_slice(&v.to_be_bytes());
        put(0, self.command());
        put(4, self.seqnum);
        put(8, self.devid);
        put(12, self.direction.to_u32());
        put(16, self.ep);
        match self.body {
            Body::CmdSubmit {
                transfer_flags,
                transfer_buffer_length,
                start_frame,
                number_of_packets,
                interval,
                setup,
            } => {
                put(20, transfer_flags);
                put(24, transfer_buffer_length);
                put(28, start_frame as u32);
                put(32, number_of_packets);
                put(36, interval as u32);
                b[40..48].copy_from_slice(&setup);
            }
            Body::RetSubmit {
                status,
                actual_length,
                start_frame,
                number_of_packets,
                error_count,
            } => {
                put(20, status as u32);
                put(24, actual_length);
                put(28, start_frame as u32);
                put(32, number_of_packets);
                put(36, error_count as u32);
            }
            Body::CmdUnlink { unlink_seqnum } => put(20, unlink_seqnum),
            Body::RetUnlink { status } => put(20, status as u32),
        }
        b
    }

    /// Decodes a URB header. Padding is ignored; the direction must be 0 or 1 and `ep` at most 15.
    pub fn decode(buf: &[u8]) -> Result<Self, Error> {
        need(buf, HEADER_LEN, WHAT_HDR)?;
        let w = |at: usize| be_u32(buf, at);
        let direction = match w(12) {
            0 => Direction::Out,
            1 => Direction::In,
            v => {
                return Err(Error::UnknownValue {
                    what: WHAT_HDR,
                    field: "direction",
                    value: v.into(),
                })
            }
        };
        let ep = w(16);
        if ep > 15 {
            return Err(Error::TooLarge {
                what: WHAT_HDR,
                field: "ep",
                value: ep.into(),
                max: 15,
            });
        }
        let body = match w(0) {
            command::CMD_SUBMIT => {
                let mut setup = [0u8; 8];
                setup.copy_from_slice(&buf[40..48]);
                Body::CmdSubmit {
                    transfer_flags: w(20),
                    transfer_buffer_length: w(24),
                    start_frame: w(28) as i32,
                    number_of_packets: w(32),
                    interval: w(36) as i32,
                    setup,
                }
            }
            command::RET_SUBMIT => Body::RetSubmit {
                status: w(20) as i32,
                actual_length: w(24),
                start_frame: w(28) as i32,
                number_of_packets: w(32),
                error_count: w(36) as i32,
            },
            command::CMD_UNLINK => Body::CmdUnlink { unlink_seqnum: w(20) },
            command::RET_UNLINK => Body::RetUnlink { status: w(20) as i32 },
            c => {
                return Err(Error::UnknownValue {
                    what: WHAT_HDR,
                    field: "command",
                    value: c.into(),
                })
            }
        };
        Ok(Self {
            seqnum: w(4),
            devid: w(8),
            direction,
            ep,
            body,
        })
    }

    /// Bytes that follow this header: `(transfer buffer, ISO descriptors)`. For a RET_SUBMIT the
    /// direction is the one of the submit it answers (`submit_direction`). Lengths above `max_buffer`
    /// are refused, so a garbage header cannot make the reader allocate gigabytes.
    pub fn payload_len(&self, submit_direction: Direction, max_buffer: usize) -> Result<(usize, usize), Error> {
        let (buffer, packets) = match self.body {
            Body::CmdSubmit {
                transfer_buffer_length,
                number_of_packets,
                ..
            } => (
                if self.direction == Direction::Out {
                    transfer_buffer_length as usize
                } else {
                    0
                },
                number_of_packets,
            ),
            Body::RetSubmit {
                actual_length,
                number_of_packets,
                ..
            } => (
                if submit_direction == Direction::In {
                    actual_length as usize
                } else {
                    0
                },
                number_of_packets,
            ),
            Body::CmdUnlink { .. } | Body::RetUnlink { .. } => (0, NON_ISO_PACKETS),
        };
        if buffer > max_buffer {
            return Err(Error::TooLarge {
                what: WHAT_HDR,
                field: "transfer length",
                value: buffer as u64,
                max: max_buffer as u64,
            });
        }
        let iso = iso_packet_count(packets);
        // An ISO packet is at least one byte of the buffer, so more packets than bytes is garbage.
        if iso > max_buffer / ISO_DESCRIPTOR_LEN.max(1) {
            return Err(Error::TooLarge {
                what: WHAT_HDR,
                field: "number_of_packets",
                value: packets.into(),
                max: (max_buffer / ISO_DESCRIPTOR_LEN) as u64,
            });
        }
        Ok((buffer, iso * ISO_DESCRIPTOR_LEN))
    }
}

/// One ISO packet descriptor (`usbip_iso_packet_descriptor`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct IsoPacketDescriptor {
    pub offset: u32,
    pub length: u32,
    pub actual_length: u32,
    pub status: i32,
}

impl IsoPacketDescriptor {
    pub fn encode(&self) -> [u8; ISO_DESCRIPTOR_LEN] {
        let mut b = [0u8; ISO_DESCRIPTOR_LEN];
        b[0..4].copy_from_slice(&self.offset.to_be_bytes());
        b[4..8].copy_from_slice(&self.length.to_be_bytes());
        b[8..12].copy_from_slice(&self.actual_length.to_be_bytes());
        b[12..16].copy_from_slice(&self.status.to_be_bytes());
        b
    }

    pub fn decode(buf: &[u8]) -> Result<Self, Error> {
        need(buf, ISO_DESCRIPTOR_LEN, "USB/IP ISO packet descriptor")?;
        Ok(Self {
            offset: be_u32(buf, 0),
            length: be_u32(buf, 4),
            actual_length: be_u32(buf, 8),
            status: be_u32(buf, 12) as i32,
        })
    }
}

/// A whole URB message: header, transfer buffer, ISO descriptors.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Message {
    pub header: Header,
    pub data: Vec<u8>,
    pub iso: Vec<IsoPacketDescriptor>,
}

impl Message {
    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(HEADER_LEN + self.data.len() + self.iso.len() * ISO_DESCRIPTOR_LEN);
        out.extend_from_slice(&self.header.encode());
        out.extend_from_slice(&self.data);
        for d in &self.iso {
            out.extend_from_slice(&d.encode());
        }
        out
    }

    /// Decodes one message from the front of `buf`; returns it and the bytes used. See
    /// [`Header::payload_len`] for `submit_direction` and `max_buffer`.
    pub fn decode(buf: &[u8], submit_direction: Direction, max_buffer: usize) -> Result<(Self, usize), Error> {
        let header = Header::decode(buf)?;
        let (n, m) = header.payload_len(submit_direction, max_buffer)?;
        need(buf, HEADER_LEN + n + m, "USB/IP URB message")?;
        let data = buf[HEADER_LEN..HEADER_LEN + n].to_vec();
        let iso = buf[HEADER_LEN + n..HEADER_LEN + n + m]
            .chunks_exact(ISO_DESCRIPTOR_LEN)
            .map(IsoPacketDescriptor::decode)
            .collect::<Result<Vec<_>, _>>()?;
        Ok((Self { header, data, iso }, HEADER_LEN + n + m))
    }
}
