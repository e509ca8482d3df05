//! Standard USB descriptors (USB 2.0 ch. 9, USB 3.x for the SuperSpeed endpoint companion) as a U3V
//! device presents them, and the standard requests the transports use. No I/O.
//!
//! [`u3v_configuration`] builds the one configuration an emulated camera offers: an Interface
//! Association Descriptor over the control and streaming interfaces, the control interface (bulk out +
//! bulk in) followed by the U3V Device Info Descriptor, the streaming interface (bulk in). The IAD's
//! function class triple is not verified against a public source (see the crate README); it repeats
//! the first interface's class codes, the usual IAD convention. [`U3vEndpoints::parse`] walks any
//! configuration descriptor and finds the U3V interfaces by class codes, as a host does.

use alloc::string::String;
use alloc::vec::Vec;

use crate::usb::{
    DeviceInfoDescriptor, U3vInterface, DEVICE_CLASS_MISCELLANEOUS, DEVICE_PROTOCOL_IAD, DEVICE_SUBCLASS_COMMON,
    INTERFACE_CLASS_MISCELLANEOUS, INTERFACE_PROTOCOL_CONTROL, INTERFACE_PROTOCOL_STREAMING, INTERFACE_SUBCLASS_U3V,
};
use crate::Error;

/// `bDescriptorType` values.
pub mod descriptor_type {
    pub const DEVICE: u8 = 0x01;
    pub const CONFIGURATION: u8 = 0x02;
    pub const STRING: u8 = 0x03;
    pub const INTERFACE: u8 = 0x04;
    pub const ENDPOINT: u8 = 0x05;
    pub const INTERFACE_ASSOCIATION: u8 = 0x0B;
    pub const BOS: u8 = 0x0F;
    pub const SS_ENDPOINT_COMPANION: u8 = 0x30;
}

/// Standard `bRequest` values.
pub mod request {
    pub const GET_STATUS: u8 = 0x00;
    pub const CLEAR_FEATURE: u8 = 0x01;
    pub const SET_FEATURE: u8 = 0x03;
    pub const SET_ADDRESS: u8 = 0x05;
    pub const GET_DESCRIPTOR: u8 = 0x06;
    pub const GET_CONFIGURATION: u8 = 0x08;
    pub const SET_CONFIGURATION: u8 = 0x09;
    pub const GET_INTERFACE: u8 = 0x0A;
    pub const SET_INTERFACE: u8 = 0x0B;
}

/// `bmRequestType` values of the standard requests used here.
pub mod request_type {
    /// Device to host, standard, device.
    pub const IN_DEVICE: u8 = 0x80;
    /// Host to device, standard, device.
    pub const OUT_DEVICE: u8 = 0x00;
    /// Host to device, standard, interface.
    pub const OUT_INTERFACE: u8 = 0x01;
    /// Host to device, standard, endpoint.
    pub const OUT_ENDPOINT: u8 = 0x02;
}

/// Feature selector ENDPOINT_HALT (CLEAR_FEATURE on an endpoint clears a stall).
pub const FEATURE_ENDPOINT_HALT: u16 = 0;
/// The LANGID of US English, the one language the emulated devices offer.
pub const LANGID_EN_US: u16 = 0x0409;
/// Device descriptor length.
pub const DEVICE_DESCRIPTOR_LEN: usize = 18;

/// The standard device descriptor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DeviceDescriptor {
    pub bcd_usb: u16,
    pub device_class: u8,
    pub device_subclass: u8,
    pub device_protocol: u8,
    pub max_packet_size0: u8,
    pub id_vendor: u16,
    pub id_product: u16,
    pub bcd_device: u16,
    pub i_manufacturer: u8,
    pub i_product: u8,
    pub i_serial_number: u8,
    pub num_configurations: u8,
}

impl DeviceDescriptor {
    /// A USB 3.0 device with the U3V (IAD) class triple.
    pub const fn u3v(id_vendor: u16, id_product: u16, bcd_device: u16) -> Self {
        Self {
            bcd_usb: 0x0300,
            device_class: DEVICE_CLASS_MISCELLANEOUS,
            device_subclass: DEVICE_SUBCLASS_COMMON,
            device_protocol: DEVICE_PROTOCOL_IAD,
            // SuperSpeed: 2^9 = 512 bytes.
            max_packet_size0: 9,
            id_vendor,
            id_product,
            bcd_device,
            i_manufacturer: 1,
            i_product: 2,
            i_serial_number: 3,
            num_configurations: 1,
        }
    }

    pub fn encode(&self) -> [u8; DEVICE_DESCRIPTOR_LEN] {
        let u = self.bcd_usb.to_le_bytes();
        let v = self.id_vendor.to_le_bytes();
        let p = self.id_product.to_le_bytes();
        let d = self.bcd_device.to_le_bytes();
        [
            DEVICE_DESCRIPTOR_LEN as u8,
            descriptor_type::DEVICE,
            u[0],
            u[1],
            self.device_class,
            self.device_subclass,
            self.device_protocol,
            self.max_packet_size0,
            v[0],
            v[1],
            p[0],
            p[1],
            d[0],
            d[1],
            self.i_manufacturer,
            self.i_product,
            self.i_serial_number,
            self.num_configurations,
        ]
    }

    pub fn decode(b: &[u8]) -> Result<Self, Error> {
        if b.len() < DEVICE_DESCRIPTOR_LEN {
            return Err(Error::Truncated {
                what: "device descriptor",
                need: DEVICE_DESCRIPTOR_LEN,
                got: b.len(),
            });
        }
        if b[1] != descriptor_type::DEVICE {
            return Err(Error::UnknownValue {
                what: "device descriptor",
                field: "bDescriptorType",
                value: b[1].into(),
            });
        }
        let le = |i: usize| u16::from_le_bytes([b[i], b[i + 1]]);
        Ok(Self {
            bcd_usb: le(2),
            device_class: b[4],
            device_subclass: b[5],
            device_protocol: b[6],
            max_packet_size0: b[7],
            id_vendor: le(8),
            id_product: le(10),
            bcd_device: le(12),
            i_manufacturer: b[14],
            i_product: b[15],
            i_serial_number: b[16],
            num_configurations: b[17],
        })
    }
}

/// Endpoint addresses of the emulated U3V device.
pub mod endpoint {
    /// Control interface bulk-out (GenCP commands).
    pub const CONTROL_OUT: u8 = 0x01;
    /// Control interface bulk-in (GenCP acknowledges).
    pub const CONTROL_IN: u8 = 0x81;
    /// Streaming interface bulk-in.
    pub const STREAM_IN: u8 = 0x82;
}

/// The configuration of an emulated U3V camera (see the module docs). `max_packet` is the bulk
/// `wMaxPacketSize` (1024 at SuperSpeed).
pub fn u3v_configuration(did: &DeviceInfoDescriptor, max_packet: u16) -> Vec<u8> {
    let mut c = Vec::new();
    c.extend_from_slice(&[9, descriptor_type::CONFIGURATION, 0, 0, 2, 1, 0, 0x80, 0x64]);
    c.extend_from_slice(&[
        8,
        descriptor_type::INTERFACE_ASSOCIATION,
        0,
        2,
        INTERFACE_CLASS_MISCELLANEOUS,
        INTERFACE_SUBCLASS_U3V,
        INTERFACE_PROTOCOL_CONTROL,
        0,
    ]);
    let interface = |c: &mut Vec<u8>, number: u8, endpoints: u8, protocol: u8| {
        c.extend_from_slice(&[
            9,
            descriptor_type::INTERFACE,
            number,
            0,
            endpoints,
            INTERFACE_CLASS_MISCELLANEOUS,
            INTERFACE_SUBCLASS_U3V,
            protocol,
            0,
        ])
    };
    let bulk = |c: &mut Vec<u8>, address: u8, burst: u8| {
        let m = max_packet.to_le_bytes();
        c.extend_from_slice(&[7, descriptor_type::ENDPOINT, address, 0x02, m[0], m[1], 0]);
        c.extend_from_slice(&[6, descriptor_type::SS_ENDPOINT_COMPANION, burst, 0, 0, 0]);
    };
    interface(&mut c, 0, 2, INTERFACE_PROTOCOL_CONTROL);
    c.extend_from_slice(&did.encode());
    bulk(&mut c, endpoint::CONTROL_OUT, 0);
    bulk(&mut c, endpoint::CONTROL_IN, 0);
    interface(&mut c, 1, 1, INTERFACE_PROTOCOL_STREAMING);
    bulk(&mut c, endpoint::STREAM_IN, 15);
    let total = (c.len() as u16).to_le_bytes();
    c[2] = total[0];
    c[3] = total[1];
    c
}

/// String descriptor 0: the supported LANGIDs (US English only).
pub fn string_descriptor_zero() -> [u8; 4] {
    let l = LANGID_EN_US.to_le_bytes();
    [4, descriptor_type::STRING, l[0], l[1]]
}

/// A string descriptor: UTF-16LE, truncated to the 126 code units that fit `bLength`.
pub fn string_descriptor(s: &str) -> Vec<u8> {
    let mut v = alloc::vec![0u8, descriptor_type::STRING];
    for u in s.encode_utf16().take(126) {
        v.extend_from_slice(&u.to_le_bytes());
    }
    v[0] = v.len() as u8;
    v
}

/// Decodes a string descriptor (not descriptor 0).
pub fn decode_string_descriptor(b: &[u8]) -> Result<String, Error> {
    const WHAT: &str = "string descriptor";
    if b.len() < 2 || (b[0] as usize) > b.len() || b[0] < 2 {
        return Err(Error::Truncated {
            what: WHAT,
            need: b.first().map_or(2, |&l| l.max(2) as usize),
            got: b.len(),
        });
    }
    if b[1] != descriptor_type::STRING {
        return Err(Error::UnknownValue {
            what: WHAT,
            field: "bDescriptorType",
            value: b[1].into(),
        });
    }
    let units: Vec<u16> = b[2..b[0] as usize]
        .chunks_exact(2)
        .map(|c| u16::from_le_bytes([c[0], c[1]]))
        .collect();
    String::from_utf16(&units).map_err(|_| Error::BadString {
        what: WHAT,
        field: "bString",
    })
}

/// What a host needs from a U3V configuration descriptor.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct U3vEndpoints {
    pub configuration_value: u8,
    pub control_interface: u8,
    pub control_out: u8,
    pub control_in: u8,
    pub stream_interface: Option<u8>,
    pub stream_in: Option<u8>,
    pub device_info: Option<DeviceInfoDescriptor>,
}

impl U3vEndpoints {
    /// Walks a full configuration descriptor (`wTotalLength` bytes). Fails when the chain is malformed
    /// or holds no U3V control interface with a bulk-out and a bulk-in endpoint.
    pub fn parse(config: &[u8]) -> Result<Self, Error> {
        const WHAT: &str = "configuration descriptor";
        if config.len() < 9 || config[1] != descriptor_type::CONFIGURATION {
            return Err(Error::Truncated {
                what: WHAT,
                need: 9,
                got: config.len(),
            });
        }
        let configuration_value = config[5];
        let mut current: Option<(u8, U3vInterface)> = None;
        let (mut control_interface, mut control_out, mut control_in) = (None, None, None);
        let (mut stream_interface, mut stream_in, mut device_info) = (None, None, None);
        let mut rest = config;
        while !rest.is_empty() {
            let len = rest[0] as usize;
            if len < 2 || len > rest.len() {
                return Err(Error::Inconsistent {
                    what: WHAT,
                    field: "bLength",
                    value: len as u64,
                    why: "a descriptor is at least 2 bytes and lies inside wTotalLength",
                });
            }
            let d = &rest[..len];
            match d[1] {
                descriptor_type::INTERFACE if len >= 9 => {
                    current = U3vInterface::classify(d[5], d[6], d[7]).map(|k| (d[2], k));
                    match current {
                        Some((n, U3vInterface::Control)) => control_interface = Some(n),
                        Some((n, U3vInterface::Streaming)) => stream_interface = Some(n),
                        _ => {}
                    }
                }
                descriptor_type::ENDPOINT if len >= 7 && d[3] & 0x03 == 0x02 => {
                    let addr = d[2];
                    match current {
                        Some((_, U3vInterface::Control)) if addr & 0x80 == 0 => control_out = Some(addr),
                        Some((_, U3vInterface::Control)) => control_in = Some(addr),
                        Some((_, U3vInterface::Streaming)) if addr & 0x80 != 0 => stream_in = Some(addr),
                        _ => {}
                    }
                }
                crate::usb::DESCRIPTOR_TYPE_U3V_INTERFACE
                    if matches!(current, Some((_, U3vInterface::Control)))
                        && len >= 3
                        && d[2] == crate::usb::DESCRIPTOR_SUBTYPE_DEVICE_INFO =>
                {
                    device_info = Some(DeviceInfoDescriptor::decode(d)?);
                }
                _ => {}
            }
            rest = &rest[len..];
        }
        match (control_interface, control_out, control_in) {
            (Some(control_interface), Some(control_out), Some(control_in)) => Ok(Self {
                configuration_value,
                control_interface,
                control_out,
                control_in,
                stream_interface,
                stream_in,
                device_info,
            }),
            _ => Err(Error::Inconsistent {
                what: WHAT,
                field: "bInterfaceProtocol",
                value: INTERFACE_PROTOCOL_CONTROL.into(),
                why: "no U3V control interface with a bulk-out and a bulk-in endpoint",
            }),
        }
    }
}
