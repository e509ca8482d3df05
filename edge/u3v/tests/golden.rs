//! Golden byte vectors written by hand from the standard's constants (prefixes, ids, status codes,
//! field order, little endian), NOT produced by this crate's encoders. Each test checks both that the
//! encoder produces exactly these bytes and that the decoder reads them back to the intended values.

use specfuse_u3v::gencp::{command_id, Ack, AckPacket, Command, CommandPacket, Status, FLAG_REQUEST_ACK};
use specfuse_u3v::manifest::{self, FileType, FileVersion, ManifestEntry};
use specfuse_u3v::pfnc::{self, PixelFormat};
use specfuse_u3v::stream::{payload_type, ImageInfo, Leader, LeaderPayload, Trailer};
use specfuse_u3v::usb::{DeviceInfoDescriptor, SpeedSupport, Version};

/// READMEM of 4 bytes at ABRM Serial_Number (0x0144), request id 7.
const READMEM_SERIAL: [u8; 24] = [
    0x55, 0x33, 0x56, 0x43, // prefix "U3VC"
    0x00, 0x40, // flags: request ack (bit 14)
    0x00, 0x08, // command id READMEM_CMD 0x0800
    0x0C, 0x00, // SCD length 12
    0x07, 0x00, // request id 7
    0x44, 0x01, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, // address 0x0144
    0x00, 0x00, // reserved
    0x04, 0x00, // count 4
];

/// Its acknowledge: SUCCESS, READMEM_ACK, 4 bytes "SF01".
const READMEM_SERIAL_ACK: [u8; 16] = [
    0x55, 0x33, 0x56, 0x43, // prefix
    0x00, 0x00, // status SUCCESS
    0x01, 0x08, // READMEM_ACK 0x0801
    0x04, 0x00, // SCD length 4
    0x07, 0x00, // request id 7
    b'S', b'F', b'0', b'1',
];

/// PENDING_ACK for request 7: the device needs 700 ms (0x02BC).
const PENDING_ACK_700MS: [u8; 16] = [
    0x55, 0x33, 0x56, 0x43, // prefix
    0x00, 0x00, // status SUCCESS
    0x05, 0x08, // PENDING_ACK 0x0805
    0x04, 0x00, // SCD length 4
    0x07, 0x00, // request id 7
    0x00, 0x00, // reserved
    0xBC, 0x02, // time to completion 700 ms
];

/// WRITEMEM_ACK with status BUSY (0x8007) for request 8, 0 bytes written.
const WRITEMEM_ACK_BUSY: [u8; 16] = [
    0x55, 0x33, 0x56, 0x43, // prefix
    0x07, 0x80, // status BUSY 0x8007
    0x03, 0x08, // WRITEMEM_ACK 0x0803
    0x04, 0x00, // SCD length 4
    0x08, 0x00, // request id 8
    0x00, 0x00, // reserved
    0x00, 0x00, // length written 0
];

/// WRITEMEM of "ab" at User_Defined_Name (0x0184), request id 9.
const WRITEMEM_USER_NAME: [u8; 22] = [
    0x55, 0x33, 0x56, 0x43, // prefix
    0x00, 0x40, // flags: request ack
    0x02, 0x08, // WRITEMEM_CMD 0x0802
    0x0A, 0x00, // SCD length 8 + 2
    0x09, 0x00, // request id 9
    0x84, 0x01, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, // address 0x0184
    b'a', b'b',
];

/// Image leader: block 1, 2048 x 1088 Mono10p (0x010A0046), timestamp 0x0102030405060708.
const LEADER_2048X1088_MONO10P: [u8; 52] = [
    0x55, 0x33, 0x56, 0x4C, // prefix "U3VL"
    0x00, 0x00, // reserved
    0x34, 0x00, // leader size 52
    0x01, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, // block id 1
    0x00, 0x00, // reserved
    0x01, 0x00, // payload type image 0x0001
    0x08, 0x07, 0x06, 0x05, 0x04, 0x03, 0x02, 0x01, // timestamp
    0x46, 0x00, 0x0A, 0x01, // pixel format Mono10p
    0x00, 0x08, 0x00, 0x00, // size x 2048
    0x40, 0x04, 0x00, 0x00, // size y 1088
    0x00, 0x00, 0x00, 0x00, // offset x
    0x00, 0x00, 0x00, 0x00, // offset y
    0x00, 0x00, // padding x
    0x00, 0x00, // reserved
];

/// Image trailer: block 1, status DATA_DISCARDED (0xA100), valid payload 2 785 280 (= 2048*1088*10/8,
/// 0x2A8000), size y 1088.
const TRAILER_DATA_DISCARDED: [u8; 32] = [
    0x55, 0x33, 0x56, 0x54, // prefix "U3VT"
    0x00, 0x00, // reserved
    0x20, 0x00, // trailer size 32
    0x01, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, // block id 1
    0x00, 0xA1, // status DATA_DISCARDED
    0x00, 0x00, // reserved
    0x00, 0x80, 0x2A, 0x00, 0x00, 0x00, 0x00, 0x00, // valid payload size
    0x40, 0x04, 0x00, 0x00, // size y 1088
];

/// Manifest table with one ZIP entry: version 1.2.3, at 0x0010_0000, 0x1234 bytes, SHA1 00..13.
fn manifest_one_zip() -> Vec<u8> {
    let mut v = vec![
        0x01, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, // entry count 1
        0x03, 0x00, 0x02, 0x01, // file version: subminor 3, minor 2, major 1
        0x00, 0x04, 0x00, 0x00, // file format info: type 1 (ZIP) in bits 15..10
        0x00, 0x00, 0x10, 0x00, 0x00, 0x00, 0x00, 0x00, // register address 0x100000
        0x34, 0x12, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, // file size 0x1234
    ];
    v.extend(0x00..0x14u8); // SHA1
    v.extend([0u8; 20]); // reserved to 64 bytes
    v
}

/// Device Info Descriptor: GenCP 1.0, U3V 1.0, string indices 1..8, High- and SuperSpeed.
const DEVICE_INFO: [u8; 20] = [
    0x14, // bLength 20
    0x24, // bDescriptorType: class-specific interface
    0x01, // bDescriptorSubtype: device info
    0x00, 0x00, 0x01, 0x00, // bGenCPVersion 1.0 (major in the high half)
    0x00, 0x00, 0x01, 0x00, // bU3VVersion 1.0
    0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x07, 0x08, // iDeviceGUID .. iUserDefinedName
    0x0C, // bmSpeedSupport: high (0x04) | super (0x08)
];

#[test]
fn readmem_command() {
    let cmd = CommandPacket::read_mem(7, 0x0144, 4);
    assert_eq!(cmd.to_vec().unwrap(), READMEM_SERIAL);
    let d = CommandPacket::decode(&READMEM_SERIAL).unwrap();
    assert_eq!(d.flags, FLAG_REQUEST_ACK);
    assert_eq!(d.request_id, 7);
    assert_eq!(
        d.command,
        Command::ReadMem {
            address: 0x0144,
            count: 4
        }
    );
    assert_eq!(d.max_ack_len(), 16);
}

#[test]
fn readmem_ack() {
    let ack = AckPacket {
        status: Status::SUCCESS,
        request_id: 7,
        ack: Ack::ReadMem { data: b"SF01" },
    };
    assert_eq!(ack.to_vec().unwrap(), READMEM_SERIAL_ACK);
    let d = AckPacket::decode(&READMEM_SERIAL_ACK).unwrap();
    assert_eq!(d, ack);
    assert_eq!(d.command_id(), command_id::READMEM_ACK);
}

#[test]
fn pending_ack() {
    let ack = AckPacket {
        status: Status::SUCCESS,
        request_id: 7,
        ack: Ack::Pending { timeout_ms: 700 },
    };
    assert_eq!(ack.to_vec().unwrap(), PENDING_ACK_700MS);
    assert_eq!(AckPacket::decode(&PENDING_ACK_700MS).unwrap(), ack);
}

#[test]
fn writemem_ack_busy() {
    let ack = AckPacket {
        status: Status::BUSY,
        request_id: 8,
        ack: Ack::WriteMem { bytes_written: Some(0) },
    };
    assert_eq!(ack.to_vec().unwrap(), WRITEMEM_ACK_BUSY);
    let d = AckPacket::decode(&WRITEMEM_ACK_BUSY).unwrap();
    assert_eq!(d, ack);
    assert!(d.status.is_error());
    assert_eq!(d.status.namespace(), 0);
    assert_eq!(d.status.name(), Some("BUSY"));
}

#[test]
fn writemem_command() {
    let cmd = CommandPacket::write_mem(9, 0x0184, b"ab");
    assert_eq!(cmd.to_vec().unwrap(), WRITEMEM_USER_NAME);
    assert_eq!(CommandPacket::decode(&WRITEMEM_USER_NAME).unwrap(), cmd);
}

#[test]
fn image_leader_2048x1088_mono10p() {
    let leader = Leader {
        block_id: 1,
        payload: LeaderPayload::Image(ImageInfo {
            timestamp: 0x0102_0304_0506_0708,
            pixel_format: PixelFormat::MONO10P,
            size_x: 2048,
            size_y: 1088,
            offset_x: 0,
            offset_y: 0,
            padding_x: 0,
        }),
    };
    let mut buf = [0u8; 64];
    let n = leader.encode_into(&mut buf).unwrap();
    assert_eq!(&buf[..n], &LEADER_2048X1088_MONO10P);
    assert_eq!(Leader::decode(&LEADER_2048X1088_MONO10P).unwrap(), leader);
    let info = leader.payload.image().unwrap();
    assert_eq!(
        pfnc::image_size_bytes(info.pixel_format, info.size_x, info.size_y, 0).unwrap(),
        2_785_280
    );
}

#[test]
fn trailer_data_discarded() {
    let t = Trailer {
        block_id: 1,
        status: Status::DATA_DISCARDED,
        valid_payload_size: 2_785_280,
        size_y: Some(1088),
        chunk_layout_id: None,
    };
    let mut buf = [0u8; 40];
    let n = t.encode_into(&mut buf).unwrap();
    assert_eq!(&buf[..n], &TRAILER_DATA_DISCARDED);
    assert_eq!(
        Trailer::decode(&TRAILER_DATA_DISCARDED, payload_type::IMAGE).unwrap(),
        t
    );
    assert_eq!(t.status.0, 0xA100);
}

#[test]
fn manifest_table_one_zip_entry() {
    let entry = ManifestEntry {
        file_version: FileVersion {
            major: 1,
            minor: 2,
            subminor: 3,
        },
        file_format_info: ManifestEntry::format_info_with_type(0, FileType::Zip),
        address: 0x0010_0000,
        size: 0x1234,
        sha1: core::array::from_fn(|i| i as u8),
    };
    let golden = manifest_one_zip();
    assert_eq!(golden.len(), 8 + 64);
    assert_eq!(manifest::encode_table(&[entry]), golden);
    let d = manifest::decode_table(&golden).unwrap();
    assert_eq!(d, vec![entry]);
    assert_eq!(d[0].file_type().unwrap(), FileType::Zip);
}

#[test]
fn device_info_descriptor() {
    let d = DeviceInfoDescriptor::decode(&DEVICE_INFO).unwrap();
    assert_eq!(d.gencp_version, Version { major: 1, minor: 0 });
    assert_eq!(d.u3v_version, Version { major: 1, minor: 0 });
    assert_eq!(d.i_device_guid, 1);
    assert_eq!(d.i_serial_number, 7);
    assert_eq!(d.i_user_defined_name, 8);
    assert!(d.speed_support.supports(SpeedSupport::SUPER_SPEED));
    assert!(!d.speed_support.supports(SpeedSupport::FULL_SPEED));
    assert_eq!(d.encode(), DEVICE_INFO);
    // Found after another class-specific descriptor in the interface's extra bytes.
    let mut extra = vec![0x05, 0x24, 0x02, 0xAA, 0xBB];
    extra.extend_from_slice(&DEVICE_INFO);
    assert_eq!(DeviceInfoDescriptor::find_in(&extra).unwrap(), Some(d));
    assert_eq!(DeviceInfoDescriptor::find_in(&[0x03, 0x24, 0x02]).unwrap(), None);
}

#[test]
fn mono10p_lsb_first() {
    // Pixels 0x3FF, 0x000, 0x155, 0x2AA packed LSB first, worked out by hand bit by bit:
    // byte0 = p0[7:0]; byte1 = p0[9:8] | p1[5:0]<<2; byte2 = p1[9:6] | p2[3:0]<<4;
    // byte3 = p2[9:4] | p3[1:0]<<6; byte4 = p3[9:2].
    let packed = [0xFF, 0x03, 0x50, 0x95, 0xAA];
    let mut out = [0u16; 4];
    pfnc::u16_from_mono(&packed, PixelFormat::MONO10P, 4, 1, 0, &mut out).unwrap();
    assert_eq!(out, [0x3FF, 0x000, 0x155, 0x2AA]);
    let mut back = [0u8; 5];
    assert_eq!(
        pfnc::mono_from_u16(&out, PixelFormat::MONO10P, 4, 1, 0, &mut back).unwrap(),
        5
    );
    assert_eq!(back, packed);
}

#[test]
fn mono12p_lsb_first() {
    // 0xABC, 0x123: byte0 = 0xBC; byte1 = 0xA | 0x3<<4 = 0x3A; byte2 = 0x12.
    let packed = [0xBC, 0x3A, 0x12];
    let mut out = [0u16; 2];
    pfnc::u16_from_mono(&packed, PixelFormat::MONO12P, 2, 1, 0, &mut out).unwrap();
    assert_eq!(out, [0xABC, 0x123]);
}

#[test]
fn pfnc_codes() {
    assert_eq!(PixelFormat::MONO8.0, 0x0108_0001);
    assert_eq!(PixelFormat::MONO10.0, 0x0110_0003);
    assert_eq!(PixelFormat::MONO10P.0, 0x010A_0046);
    assert_eq!(PixelFormat::MONO12.0, 0x0110_0005);
    assert_eq!(PixelFormat::MONO16.0, 0x0110_0007);
    assert_eq!(PixelFormat::MONO10P.bits_per_pixel(), 10);
    assert_eq!(PixelFormat::MONO10.bits_per_pixel(), 16);
    assert_eq!(PixelFormat::from_name("Mono10p"), Some(PixelFormat::MONO10P));
}
