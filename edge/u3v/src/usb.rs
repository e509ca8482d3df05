//! USB class codes of a USB3 Vision device and the U3V Device Info Descriptor.
//!
//! Sources: USB3 Vision 1.0 section 3 (device/interface descriptors) as reflected in Aravis
//! `src/arvuvinterface.c` (`ARV_UV_INTERFACE_*`) and the AIA-contributed Wireshark dissector
//! `epan/dissectors/packet-u3v.c` (`dissect_u3v_descriptors`). The standard itself is not public; where
//! only one of these sources has a value, the constant says so.

use crate::bytes::{Reader, Writer};
use crate::Error;

/// `bDeviceClass` of a U3V device: Miscellaneous (0xEF), because the device groups its interfaces
/// with an Interface Association Descriptor. (U3V 1.0 sec. 3.1; Aravis `ARV_UV_INTERFACE_DEVICE_CLASS`.)
pub const DEVICE_CLASS_MISCELLANEOUS: u8 = 0xEF;
/// `bDeviceSubClass`: Common Class (0x02) of the USB-IF IAD class code triple. (Aravis.)
pub const DEVICE_SUBCLASS_COMMON: u8 = 0x02;
/// `bDeviceProtocol`: Interface Association Descriptor (0x01). (Aravis.)
pub const DEVICE_PROTOCOL_IAD: u8 = 0x01;

/// `bInterfaceClass` of every U3V interface: Miscellaneous (0xEF). (Aravis, Wireshark `IF_CLASS_MISCELLANEOUS`.)
pub const INTERFACE_CLASS_MISCELLANEOUS: u8 = 0xEF;
/// `bInterfaceSubClass` of every U3V interface: USB3 Vision (0x05). (Aravis, Wireshark `IF_SUBCLASS_MISC_U3V`.)
pub const INTERFACE_SUBCLASS_U3V: u8 = 0x05;
/// `bInterfaceProtocol` of the device control interface (one bulk-out, one bulk-in endpoint carrying GenCP).
/// The Device Info Descriptor is attached to this interface. (U3V 1.0 sec. 3.2; Aravis.)
pub const INTERFACE_PROTOCOL_CONTROL: u8 = 0x00;
/// `bInterfaceProtocol` of the optional device event interface (one bulk-in endpoint). (Aravis.)
pub const INTERFACE_PROTOCOL_EVENT: u8 = 0x01;
/// `bInterfaceProtocol` of the optional device streaming interface (one bulk-in endpoint). (Aravis.)
pub const INTERFACE_PROTOCOL_STREAMING: u8 = 0x02;

/// `bDescriptorType` of U3V class-specific descriptors (0x24, the USB "class-specific interface" type).
/// (Wireshark `DESCRIPTOR_TYPE_U3V_INTERFACE`.)
pub const DESCRIPTOR_TYPE_U3V_INTERFACE: u8 = 0x24;
/// `bDescriptorSubtype` of the Device Info Descriptor. (Wireshark `DESCRIPTOR_SUBTYPE_U3V_DEVICE_INFO`.)
pub const DESCRIPTOR_SUBTYPE_DEVICE_INFO: u8 = 0x01;
/// Length of the Device Info Descriptor as laid out by U3V 1.0 (3 header bytes, two 4-byte versions,
/// eight string indices, one speed bitmap). A longer `bLength` is accepted (fields added by later versions).
pub const DEVICE_INFO_DESCRIPTOR_LEN: usize = 20;

/// A `major.minor` version as U3V and GenCP encode it in 32 bits: major in bits 31..16, minor in 15..0.
/// Used by the Device Info Descriptor (`bGenCPVersion`, `bU3VVersion`; Wireshark masks `0xFFFF0000` /
/// `0x0000FFFF`) and by the ABRM `GenCP_Version` and SBRM `U3V_Version` registers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Version {
    pub major: u16,
    pub minor: u16,
}

impl Version {
    pub const fn from_u32(v: u32) -> Self {
        Self {
            major: (v >> 16) as u16,
            minor: v as u16,
        }
    }

    pub const fn to_u32(self) -> u32 {
        ((self.major as u32) << 16) | self.minor as u32
    }
}

impl core::fmt::Display for Version {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "{}.{}", self.major, self.minor)
    }
}

/// `bmSpeedSupport` of the Device Info Descriptor: one bit per USB speed the device can run at.
/// Bits 7..4 are reserved and kept as read. (Wireshark `hf_u3v_device_info_descriptor_bmSpeedSupport_*`.)
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct SpeedSupport(pub u8);

impl SpeedSupport {
    /// Low-Speed, 1.5 Mbit/s.
    pub const LOW_SPEED: u8 = 0x01;
    /// Full-Speed, 12 Mbit/s.
    pub const FULL_SPEED: u8 = 0x02;
    /// High-Speed, 480 Mbit/s.
    pub const HIGH_SPEED: u8 = 0x04;
    /// SuperSpeed, 5 Gbit/s.
    pub const SUPER_SPEED: u8 = 0x08;

    pub const fn supports(self, bit: u8) -> bool {
        self.0 & bit != 0
    }
}

/// The U3V Device Info Descriptor, a class-specific descriptor following the control interface's
/// interface descriptor. Its `i*` fields are string descriptor indices (0 = no string).
///
/// | offset | size | field |
/// |---|---|---|
/// | 0 | 1 | bLength (>= 20) |
/// | 1 | 1 | bDescriptorType = 0x24 |
/// | 2 | 1 | bDescriptorSubtype = 0x01 |
/// | 3 | 4 | bGenCPVersion (major << 16 \| minor) |
/// | 7 | 4 | bU3VVersion |
/// | 11 | 1 | iDeviceGUID (Aravis `ARV_UV_INTERFACE_GUID_INDEX_OFFSET` reads this byte) |
/// | 12 | 1 | iVendorName |
/// | 13 | 1 | iModelName |
/// | 14 | 1 | iFamilyName |
/// | 15 | 1 | iDeviceVersion |
/// | 16 | 1 | iManufacturerInfo |
/// | 17 | 1 | iSerialNumber |
/// | 18 | 1 | iUserDefinedName |
/// | 19 | 1 | bmSpeedSupport |
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct DeviceInfoDescriptor {
    pub gencp_version: Version,
    pub u3v_version: Version,
    pub i_device_guid: u8,
    pub i_vendor_name: u8,
    pub i_model_name: u8,
    pub i_family_name: u8,
    pub i_device_version: u8,
    pub i_manufacturer_info: u8,
    pub i_serial_number: u8,
    pub i_user_defined_name: u8,
    pub speed_support: SpeedSupport,
}

const WHAT_DID: &str = "U3V Device Info Descriptor";

impl DeviceInfoDescriptor {
    /// Decodes one descriptor starting at `buf[0]`. Bytes after `bLength` are not looked at.
    pub fn decode(buf: &[u8]) -> Result<Self, Error> {
        let mut r = Reader::new(buf, WHAT_DID);
        let len = r.u8()?;
        if (len as usize) < DEVICE_INFO_DESCRIPTOR_LEN {
            return Err(Error::Inconsistent {
                what: WHAT_DID,
                field: "bLength",
                value: len.into(),
                why: "shorter than the 20 bytes of U3V 1.0",
            });
        }
        if buf.len() < len as usize {
            return Err(Error::Truncated {
                what: WHAT_DID,
                need: len as usize,
                got: buf.len(),
            });
        }
        let ty = r.u8()?;
        if ty != DESCRIPTOR_TYPE_U3V_INTERFACE {
            return Err(Error::UnknownValue {
                what: WHAT_DID,
                field: "bDescriptorType",
                value: ty.into(),
            });
        }
        let sub = r.u8()?;
        if sub != DESCRIPTOR_SUBTYPE_DEVICE_INFO {
            return Err(Error::UnknownValue {
                what: WHAT_DID,
                field: "bDescriptorSubtype",
                value: sub.into(),
            });
        }
        Ok(Self {
            gencp_version: Version::from_u32(r.u32()?),
            u3v_version: Version::from_u32(r.u32()?),
            i_device_guid: r.u8()?,
            i_vendor_name: r.u8()?,
            i_model_name: r.u8()?,
            i_family_name: r.u8()?,
            i_device_version: r.u8()?,
            i_manufacturer_info: r.u8()?,
            i_serial_number: r.u8()?,
            i_user_defined_name: r.u8()?,
            speed_support: SpeedSupport(r.u8()?),
        })
    }

    /// Encodes the 20-byte U3V 1.0 layout.
    pub fn encode(&self) -> [u8; DEVICE_INFO_DESCRIPTOR_LEN] {
        let mut out = [0u8; DEVICE_INFO_DESCRIPTOR_LEN];
        let mut w = Writer::new(&mut out, DEVICE_INFO_DESCRIPTOR_LEN, WHAT_DID).expect("fixed size");
        w.u8(DEVICE_INFO_DESCRIPTOR_LEN as u8);
        w.u8(DESCRIPTOR_TYPE_U3V_INTERFACE);
        w.u8(DESCRIPTOR_SUBTYPE_DEVICE_INFO);
        w.u32(self.gencp_version.to_u32());
        w.u32(self.u3v_version.to_u32());
        for i in [
            self.i_device_guid,
            self.i_vendor_name,
            self.i_model_name,
            self.i_family_name,
            self.i_device_version,
            self.i_manufacturer_info,
            self.i_serial_number,
            self.i_user_defined_name,
            self.speed_support.0,
        ] {
            w.u8(i);
        }
        out
    }

    /// Finds the Device Info Descriptor among the class-specific descriptors that follow an interface
    /// descriptor (libusb's `extra` bytes): a chain of `bLength, bDescriptorType, ...` records.
    /// Returns `Ok(None)` when the chain holds none; a malformed chain (zero or overlong `bLength`) is an error.
    pub fn find_in(extra: &[u8]) -> Result<Option<Self>, Error> {
        let mut rest = extra;
        while !rest.is_empty() {
            let len = rest[0] as usize;
            if len < 2 {
                return Err(Error::Inconsistent {
                    what: "class-specific descriptor chain",
                    field: "bLength",
                    value: len as u64,
                    why: "a descriptor is at least 2 bytes",
                });
            }
            if len > rest.len() {
                return Err(Error::Truncated {
                    what: "class-specific descriptor chain",
                    need: len,
                    got: rest.len(),
                });
            }
            if rest[1] == DESCRIPTOR_TYPE_U3V_INTERFACE && len >= 3 && rest[2] == DESCRIPTOR_SUBTYPE_DEVICE_INFO {
                return Self::decode(&rest[..len]).map(Some);
            }
            rest = &rest[len..];
        }
        Ok(None)
    }
}

/// The class codes of a USB interface descriptor, to test whether it is a U3V interface.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum U3vInterface {
    Control,
    Event,
    Streaming,
}

impl U3vInterface {
    /// Classifies an interface by `bInterfaceClass`, `bInterfaceSubClass`, `bInterfaceProtocol`.
    pub const fn classify(class: u8, subclass: u8, protocol: u8) -> Option<Self> {
        if class != INTERFACE_CLASS_MISCELLANEOUS || subclass != INTERFACE_SUBCLASS_U3V {
            return None;
        }
        match protocol {
            INTERFACE_PROTOCOL_CONTROL => Some(Self::Control),
            INTERFACE_PROTOCOL_EVENT => Some(Self::Event),
            INTERFACE_PROTOCOL_STREAMING => Some(Self::Streaming),
            _ => None,
        }
    }

    pub const fn protocol(self) -> u8 {
        match self {
            Self::Control => INTERFACE_PROTOCOL_CONTROL,
            Self::Event => INTERFACE_PROTOCOL_EVENT,
            Self::Streaming => INTERFACE_PROTOCOL_STREAMING,
        }
    }
}

/// Whether a device descriptor's class triple is the one U3V devices use (EF/02/01).
pub const fn is_u3v_device_class(class: u8, subclass: u8, protocol: u8) -> bool {
    class == DEVICE_CLASS_MISCELLANEOUS && subclass == DEVICE_SUBCLASS_COMMON && protocol == DEVICE_PROTOCOL_IAD
}
