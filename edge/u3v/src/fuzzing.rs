//! Fuzzing entry points: one function per wire-format parser, each taking arbitrary bytes. Not API:
//! the cargo-fuzz crate in `fuzz/` (one target per function, same names) and `tests/fuzz_smoke.rs`
//! call them.
//!
//! Each function feeds the bytes to its parser and asserts what must hold for any input: nothing
//! panics, and whatever decodes re-encodes to something that decodes to the same value (where the type
//! has an encoder), with the fields that are not reserved kept byte for byte where the layout is
//! fixed. A failed assertion is a bug the fuzzer reports as a crash.
//!
//! [`TARGETS`] lists them; [`seeds`] gives valid encodings for each, built with this crate's encoders,
//! to start a corpus from.

use alloc::string::String;
use alloc::vec;
use alloc::vec::Vec;

use crate::descriptors::{self, DeviceDescriptor, U3vEndpoints};
use crate::gencp::{Ack, AckPacket, Command, CommandPacket, EventPacket, Status, HEADER_LEN};
use crate::genicam_file::{self, MAX_XML_LEN};
use crate::manifest::{self, FileType, FileVersion, ManifestEntry};
use crate::pfnc::{self, PixelFormat};
use crate::registers;
use crate::stream::{self, payload_type, ImageInfo, Leader, LeaderPayload, Trailer};
use crate::transfer::{self, StreamTransfers};
use crate::usb::{DeviceInfoDescriptor, SpeedSupport, Version};
use crate::usbip::{self, Body, Direction, ExportedDevice, Header, IsoPacketDescriptor, Message, OpHeader};
use crate::usbip::{UsbDevice, UsbInterface};

/// A fuzzing function: `true` when its parser accepted the input.
pub type Target = fn(&[u8]) -> bool;

/// Every fuzzing function by name (the cargo-fuzz target of the same name calls it). Each returns
/// whether its parser accepted the input (so that a smoke test can check the invariants were reached).
pub const TARGETS: &[(&str, Target)] = &[
    ("gencp_command", gencp_command),
    ("gencp_ack", gencp_ack),
    ("gencp_event", gencp_event),
    ("register_string", register_string),
    ("manifest_entry", manifest_entry),
    ("manifest_table", manifest_table),
    ("stream_leader", stream_leader),
    ("stream_trailer", stream_trailer),
    ("device_info_descriptor", device_info_descriptor),
    ("device_descriptor", device_descriptor),
    ("string_descriptor", string_descriptor),
    ("configuration_descriptor", configuration_descriptor),
    ("usbip_op", usbip_op),
    ("usbip_device", usbip_device),
    ("usbip_urb", usbip_urb),
    ("genicam_zip", genicam_zip),
    ("transfer_sizing", transfer_sizing),
    ("pfnc_unpack", pfnc_unpack),
];

/// `a` and `b` have the same length and agree outside the byte ranges `skip` (reserved fields).
fn same_except(a: &[u8], b: &[u8], skip: &[(usize, usize)]) -> bool {
    a.len() == b.len()
        && a.iter()
            .zip(b)
            .enumerate()
            .all(|(i, (x, y))| x == y || skip.iter().any(|&(s, e)| (s..e).contains(&i)))
}

/// GenCP command (`"U3VC"` prefix, CCD, READMEM / WRITEMEM SCD): [`CommandPacket::decode`].
pub fn gencp_command(data: &[u8]) -> bool {
    let Ok(c) = CommandPacket::decode(data) else {
        return false;
    };
    let v = c.to_vec().expect("a decoded command re-encodes");
    assert_eq!(CommandPacket::decode(&v), Ok(c));
    assert_eq!(c.ack_id(), c.command_id() + 1);
    // READMEM has a reserved u16 after the address; everything else is kept.
    let reserved: &[(usize, usize)] = match c.command {
        Command::ReadMem { .. } => &[(HEADER_LEN + 8, HEADER_LEN + 10)],
        Command::WriteMem { .. } => &[],
    };
    assert!(same_except(&v, data, reserved));
    true
}

/// GenCP acknowledge: READMEM_ACK, WRITEMEM_ACK, PENDING_ACK ([`AckPacket::decode`]).
pub fn gencp_ack(data: &[u8]) -> bool {
    let Ok(a) = AckPacket::decode(data) else {
        return false;
    };
    let v = a.to_vec().expect("a decoded acknowledge re-encodes");
    assert_eq!(AckPacket::decode(&v), Ok(a));
    let reserved: &[(usize, usize)] = match a.ack {
        Ack::WriteMem { bytes_written: Some(_) } | Ack::Pending { .. } => &[(HEADER_LEN, HEADER_LEN + 2)],
        _ => &[],
    };
    assert!(same_except(&v, data, reserved));
    let _ = (a.status.name(), a.status.is_error(), a.status.namespace());
    true
}

/// GenCP event (`"U3VE"`): [`EventPacket::decode`].
pub fn gencp_event(data: &[u8]) -> bool {
    let Ok(e) = EventPacket::decode(data) else {
        return false;
    };
    let mut v = vec![0u8; e.encoded_len()];
    let n = e.encode_into(&mut v).expect("a decoded event re-encodes");
    assert_eq!(n, data.len());
    assert_eq!(v, data, "an event has no ignored field");
    assert_eq!(EventPacket::decode(&v), Ok(e));
    true
}

/// ABRM / SBRM / SIRM string registers: [`registers::decode_string`].
pub fn register_string(data: &[u8]) -> bool {
    let Ok(s) = registers::decode_string(data, "fuzz") else {
        return false;
    };
    assert!(s.len() <= data.len() && !s.as_bytes().contains(&0));
    assert_eq!(s.as_bytes(), &data[..s.len()]);
    match registers::encode_string::<64>(s, "fuzz") {
        Ok(e) => assert_eq!(registers::decode_string(&e, "fuzz"), Ok(s)),
        Err(_) => assert!(s.len() >= 64),
    }
    true
}

/// One manifest entry: [`ManifestEntry::decode`], [`ManifestEntry::file_type`].
pub fn manifest_entry(data: &[u8]) -> bool {
    let Ok(e) = ManifestEntry::decode(data) else {
        return false;
    };
    let v = e.encode();
    assert_eq!(ManifestEntry::decode(&v), Ok(e));
    assert_eq!(v[..0x2C], data[..0x2C], "all but the reserved tail is kept");
    let code = (e.file_format_info >> manifest::FILE_TYPE_SHIFT) & manifest::FILE_TYPE_MASK;
    assert_eq!(e.file_type().is_ok(), code <= 1);
    for ty in [FileType::UncompressedXml, FileType::Zip] {
        let info = ManifestEntry::format_info_with_type(e.file_format_info, ty);
        let t = ManifestEntry {
            file_format_info: info,
            ..e
        };
        assert_eq!(t.file_type(), Ok(ty));
        assert_eq!(info & !(0x3F << 10), e.file_format_info & !(0x3F << 10));
    }
    assert_eq!(FileVersion::from_u32(e.file_version.to_u32()), e.file_version);
    true
}

/// The manifest table: [`manifest::decode_entry_count`], [`manifest::table_len`], [`manifest::decode_table`].
pub fn manifest_table(data: &[u8]) -> bool {
    if let Ok(count) = manifest::decode_entry_count(data) {
        if let Ok(len) = manifest::table_len(count) {
            assert_eq!(len as u128, 8 + 64 * count as u128);
        }
    }
    let Ok(entries) = manifest::decode_table(data) else {
        return false;
    };
    assert_eq!(manifest::decode_entry_count(data), Ok(entries.len() as u64));
    let v = manifest::encode_table(&entries);
    assert!(v.len() <= data.len());
    assert_eq!(manifest::decode_table(&v), Ok(entries));
    true
}

/// Stream leader: [`Leader::decode`] and [`stream::classify`].
pub fn stream_leader(data: &[u8]) -> bool {
    let _ = stream::classify(data);
    let Ok(l) = Leader::decode(data) else {
        return false;
    };
    assert_eq!(stream::classify(data), stream::TransferKind::Leader);
    let mut v = vec![0u8; l.encoded_len()];
    let n = l.encode_into(&mut v).expect("a decoded leader re-encodes");
    assert_eq!(n, l.encoded_len());
    assert!(n <= data.len());
    assert_eq!(Leader::decode(&v), Ok(l));
    // Reserved fields and the size (the input's may be larger) aside, every byte is kept.
    assert!(same_except(&v, &data[..n], &[(4, 8), (16, 18), (50, 52)]));
    true
}

/// Stream trailer for each payload type: [`Trailer::decode`]. The first two bytes choose an extra,
/// arbitrary payload type.
pub fn stream_trailer(data: &[u8]) -> bool {
    let other = data.get(..2).map_or(0, |b| u16::from_le_bytes([b[0], b[1]]));
    let mut accepted = false;
    for ty in [
        payload_type::IMAGE,
        payload_type::IMAGE_EXTENDED_CHUNK,
        payload_type::CHUNK,
        other,
    ] {
        let Ok(t) = Trailer::decode(data, ty) else {
            continue;
        };
        let mut v = vec![0u8; t.encoded_len()];
        let n = t.encode_into(&mut v).expect("a decoded trailer re-encodes");
        assert!(n <= data.len());
        assert_eq!(Trailer::decode(&v, ty), Ok(t));
        assert!(same_except(&v[8..n], &data[8..n], &[(10, 12)]));
        accepted = true;
    }
    accepted
}

/// U3V Device Info Descriptor: [`DeviceInfoDescriptor::decode`], [`DeviceInfoDescriptor::find_in`].
pub fn device_info_descriptor(data: &[u8]) -> bool {
    let found = DeviceInfoDescriptor::find_in(data);
    if let Ok(Some(d)) = found {
        assert_eq!(DeviceInfoDescriptor::decode(&d.encode()), Ok(d));
    }
    let Ok(d) = DeviceInfoDescriptor::decode(data) else {
        return matches!(found, Ok(Some(_)));
    };
    let v = d.encode();
    assert_eq!(DeviceInfoDescriptor::decode(&v), Ok(d));
    assert_eq!(v[1..], data[1..v.len()], "every field but bLength is kept");
    assert_eq!(Version::from_u32(d.gencp_version.to_u32()), d.gencp_version);
    true
}

/// Standard device descriptor: [`DeviceDescriptor::decode`].
pub fn device_descriptor(data: &[u8]) -> bool {
    let Ok(d) = DeviceDescriptor::decode(data) else {
        return false;
    };
    let v = d.encode();
    assert_eq!(DeviceDescriptor::decode(&v), Ok(d));
    assert_eq!(v[1..], data[1..v.len()]);
    true
}

/// String descriptor: [`descriptors::decode_string_descriptor`].
pub fn string_descriptor(data: &[u8]) -> bool {
    let Ok(s) = descriptors::decode_string_descriptor(data) else {
        return false;
    };
    if s.encode_utf16().count() <= 126 {
        let v = descriptors::string_descriptor(&s);
        assert_eq!(descriptors::decode_string_descriptor(&v), Ok(s));
    }
    true
}

/// Configuration descriptor walk: [`U3vEndpoints::parse`].
pub fn configuration_descriptor(data: &[u8]) -> bool {
    let Ok(e) = U3vEndpoints::parse(data) else {
        return false;
    };
    assert_eq!(e.control_out & 0x80, 0, "control out is an OUT endpoint");
    assert_ne!(e.control_in & 0x80, 0, "control in is an IN endpoint");
    if let Some(s) = e.stream_in {
        assert_ne!(s & 0x80, 0);
    }
    if let Some(did) = e.device_info {
        // The emulator's configuration for the same device info parses back to it.
        let c = descriptors::u3v_configuration(&did, 1024);
        let p = U3vEndpoints::parse(&c).expect("the emulator's configuration parses");
        assert_eq!(p.device_info, Some(did));
    }
    true
}

/// USB/IP operations: [`OpHeader::decode`], OP_REP_DEVLIST, OP_REQ_IMPORT, OP_REP_IMPORT.
pub fn usbip_op(data: &[u8]) -> bool {
    let mut accepted = false;
    if let Ok(h) = OpHeader::decode(data) {
        accepted = true;
        assert_eq!(h.encode()[..], data[..usbip::OP_HEADER_LEN]);
        assert_eq!(OpHeader::decode(&h.encode()), Ok(h));
    }
    if let Ok((devices, used)) = usbip::decode_rep_devlist(data) {
        accepted = true;
        assert!(used <= data.len());
        if let Ok(v) = usbip::encode_rep_devlist(&devices) {
            assert_eq!(v.len(), used);
            assert_eq!(usbip::decode_rep_devlist(&v), Ok((devices, used)));
        }
    }
    if let Ok(busid) = usbip::decode_req_import(data) {
        accepted = true;
        if let Ok(v) = usbip::encode_req_import(&busid) {
            assert_eq!(usbip::decode_req_import(&v), Ok(busid));
        }
    }
    match usbip::decode_rep_import(data) {
        Ok(Ok(d)) => {
            accepted = true;
            if let Ok(v) = usbip::encode_rep_import(Some(&d), 0) {
                assert_eq!(usbip::decode_rep_import(&v), Ok(Ok(d)));
            }
        }
        Ok(Err(status)) => {
            accepted = true;
            assert_ne!(status, 0);
            let v = usbip::encode_rep_import(None, status).expect("a refusal encodes");
            assert_eq!(usbip::decode_rep_import(&v), Ok(Err(status)));
        }
        Err(_) => {}
    }
    accepted
}

/// USB/IP records: [`UsbDevice::decode`], [`UsbInterface::decode`], [`IsoPacketDescriptor::decode`].
pub fn usbip_device(data: &[u8]) -> bool {
    if let Ok(i) = UsbInterface::decode(data) {
        assert_eq!(UsbInterface::decode(&i.encode()), Ok(i));
    }
    let iso = IsoPacketDescriptor::decode(data);
    if let Ok(iso) = iso {
        assert_eq!(iso.encode()[..], data[..usbip::ISO_DESCRIPTOR_LEN]);
    }
    let Ok(d) = UsbDevice::decode(data) else {
        return iso.is_ok();
    };
    let mut v = Vec::new();
    if d.encode_into(&mut v).is_ok() {
        assert_eq!(v.len(), usbip::USB_DEVICE_LEN);
        assert_eq!(UsbDevice::decode(&v), Ok(d));
    } else {
        // Only a name that fills its whole field (no NUL left) does not re-encode.
        assert!(d.path.len() >= usbip::PATH_LEN || d.busid.len() >= usbip::BUSID_LEN);
    }
    true
}

/// USB/IP URBs: [`Header::decode`], [`Header::payload_len`], [`Message::decode`].
pub fn usbip_urb(data: &[u8]) -> bool {
    const MAX: usize = 1 << 16;
    let mut accepted = false;
    if let Ok(h) = Header::decode(data) {
        accepted = true;
        assert_eq!(Header::decode(&h.encode()), Ok(h));
        assert_eq!(h.encode()[..20], data[..20], "usbip_header_basic is kept");
        for dir in [Direction::In, Direction::Out] {
            if let Ok((n, m)) = h.payload_len(dir, MAX) {
                assert!(n <= MAX && m % usbip::ISO_DESCRIPTOR_LEN == 0);
            }
        }
        if let Body::CmdUnlink { .. } | Body::RetUnlink { .. } = h.body {
            assert_eq!(h.payload_len(Direction::In, 0), Ok((0, 0)));
        }
    }
    for dir in [Direction::In, Direction::Out] {
        let Ok((m, used)) = Message::decode(data, dir, MAX) else {
            continue;
        };
        assert!(used <= data.len());
        assert_eq!(
            used,
            usbip::HEADER_LEN + m.data.len() + m.iso.len() * usbip::ISO_DESCRIPTOR_LEN
        );
        let v = m.encode();
        assert_eq!(v.len(), used);
        assert_eq!(
            v[usbip::HEADER_LEN..],
            data[usbip::HEADER_LEN..used],
            "buffer and ISO descriptors"
        );
        assert_eq!(Message::decode(&v, dir, MAX), Ok((m, used)));
        accepted = true;
    }
    accepted
}

/// ZIP GenICam files: [`genicam_file::unzip_genicam`]; what unzips is zipped again and unzips the same.
pub fn genicam_zip(data: &[u8]) -> bool {
    let Ok(xml) = genicam_file::unzip_genicam(data) else {
        return false;
    };
    assert!(xml.len() <= MAX_XML_LEN);
    let z = genicam_file::zip_genicam("fuzz.xml", &xml);
    assert_eq!(genicam_file::unzip_genicam(&z), Ok(xml));
    true
}

/// Little-endian fields from the front of fuzz input; missing bytes read as zero.
struct Fields<'a>(&'a [u8]);

impl Fields<'_> {
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let mut a = [0u8; N];
        let n = N.min(self.0.len());
        a[..n].copy_from_slice(&self.0[..n]);
        self.0 = &self.0[n..];
        a
    }
    fn u8(&mut self) -> u8 {
        self.take::<1>()[0]
    }
    fn u16(&mut self) -> u16 {
        u16::from_le_bytes(self.take())
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take())
    }
    fn u64(&mut self) -> u64 {
        u64::from_le_bytes(self.take())
    }
}

/// Payload transfer sizing, [`StreamTransfers::compute`], with the bytes as its parameters:
/// `required_payload_size u64 | required_leader_size u32 | required_trailer_size u32 |
/// max_transfer_size u32 | alignment u32 | mode u8`. Mode bit 0: the alignment word is an `SI_Info`
/// register value, passed through [`transfer::alignment_from_si_info`] first.
pub fn transfer_sizing(data: &[u8]) -> bool {
    let mut f = Fields(data);
    let (required, leader, trailer, max, word, mode) = (f.u64(), f.u32(), f.u32(), f.u32(), f.u32(), f.u8());
    let alignment = if mode & 1 == 0 {
        word
    } else {
        match transfer::alignment_from_si_info(word) {
            Ok(a) => {
                assert!(a.is_power_of_two());
                a
            }
            Err(_) => return false,
        }
    };
    let Ok(t) = StreamTransfers::compute(required, leader, trailer, max, alignment) else {
        return false;
    };
    let a = alignment;
    assert!(a.is_power_of_two());
    let ts = t.payload_transfer_size;
    assert!(ts > 0 && ts % a == 0 && ts <= max && max - ts < a, "{t:?}");
    assert_eq!(u64::from(t.payload_transfer_count), required / u64::from(ts));
    let f1 = t.payload_final_transfer1_size;
    assert!(f1 % a == 0 && f1 <= ts && t.payload_final_transfer2_size == 0, "{t:?}");
    let cap = t.payload_capacity();
    assert!(cap >= required && cap - required < u64::from(a), "{t:?}");
    for (got, req) in [(t.leader_size, leader), (t.trailer_size, trailer)] {
        if req == 0 {
            assert_eq!(got, ts);
        } else {
            assert!(got >= req && got % a == 0 && got - req < a, "{t:?}");
        }
    }
    assert_eq!(transfer::align_up(required % u64::from(ts), a), Some(u64::from(f1)));
    assert_eq!(transfer::align_up(required, 0), None);
    if t.payload_transfer_count <= 4096 {
        let sizes: Vec<u32> = t.payload_transfer_sizes().collect();
        assert_eq!(sizes.iter().map(|&s| u64::from(s)).sum::<u64>(), cap);
        assert_eq!(sizes.len(), t.payload_transfer_count as usize + usize::from(f1 != 0));
    }
    true
}

/// Formats [`pfnc_unpack`] picks from with its first byte (anything else: the byte as a raw code).
const FORMATS: [PixelFormat; 7] = [
    PixelFormat::MONO8,
    PixelFormat::MONO10,
    PixelFormat::MONO10P,
    PixelFormat::MONO12,
    PixelFormat::MONO12P,
    PixelFormat::MONO14,
    PixelFormat::MONO16,
];

/// Pixel unpacking, [`pfnc::u16_from_mono`]: `format index u8 | width u16 (10 bits used) | height u8
/// (6 bits used) | padding_x u8 (3 bits used) | pixel bytes`. What unpacks packs back
/// ([`pfnc::mono_from_u16`]) and unpacks to the same values.
pub fn pfnc_unpack(data: &[u8]) -> bool {
    let mut f = Fields(data);
    let k = f.u8();
    let format = FORMATS
        .get(k as usize)
        .copied()
        .unwrap_or(PixelFormat(0x0100_0000 | u32::from(k)));
    let (w, h, pad) = (
        u32::from(f.u16() & 0x3FF),
        u32::from(f.u8() & 0x3F),
        u16::from(f.u8() & 0x7),
    );
    let src = f.0;
    let mut values = vec![0u16; (w * h) as usize];
    if pfnc::u16_from_mono(src, format, w, h, pad, &mut values).is_err() {
        return false;
    }
    let need = pfnc::image_size_bytes(format, w, h, pad).expect("an unpacked format has a size");
    let bits = format.bits_per_pixel();
    if bits < 16 {
        assert!(values.iter().all(|&v| u32::from(v) < 1 << bits));
    }
    let mut packed = vec![0u8; need];
    assert_eq!(pfnc::mono_from_u16(&values, format, w, h, pad, &mut packed), Ok(need));
    let mut again = vec![0u16; values.len()];
    pfnc::u16_from_mono(&packed, format, w, h, pad, &mut again).expect("what packs unpacks");
    assert_eq!(again, values);
    if pad == 0 && (bits == 8 || bits == 16) {
        assert_eq!(packed[..], src[..need], "whole bytes per pixel are kept");
    }
    true
}

fn leader_bytes(l: &Leader) -> Vec<u8> {
    let mut v = vec![0u8; l.encoded_len()];
    l.encode_into(&mut v).expect("fits");
    v
}

fn trailer_bytes(t: &Trailer) -> Vec<u8> {
    let mut v = vec![0u8; t.encoded_len()];
    t.encode_into(&mut v).expect("fits");
    v
}

fn device_info() -> DeviceInfoDescriptor {
    DeviceInfoDescriptor {
        gencp_version: Version { major: 1, minor: 0 },
        u3v_version: Version { major: 1, minor: 0 },
        i_device_guid: 1,
        i_vendor_name: 2,
        i_model_name: 3,
        i_family_name: 4,
        i_device_version: 5,
        i_manufacturer_info: 6,
        i_serial_number: 7,
        i_user_defined_name: 8,
        speed_support: SpeedSupport(SpeedSupport::HIGH_SPEED | SpeedSupport::SUPER_SPEED),
    }
}

fn usb_device() -> UsbDevice {
    UsbDevice {
        path: String::from("/sys/devices/platform/vhci_hcd.0/usb1/1-1"),
        busid: String::from("1-1"),
        busnum: 1,
        devnum: 2,
        speed: usbip::speed::SUPER,
        id_vendor: 0x1209,
        id_product: 0x5533,
        bcd_device: 0x0100,
        device_class: 0xEF,
        device_subclass: 0x02,
        device_protocol: 0x01,
        configuration_value: 1,
        num_configurations: 1,
        num_interfaces: 2,
    }
}

fn transfer_params(required: u64, leader: u32, trailer: u32, max: u32, word: u32, mode: u8) -> Vec<u8> {
    let mut v = Vec::new();
    v.extend_from_slice(&required.to_le_bytes());
    for w in [leader, trailer, max, word] {
        v.extend_from_slice(&w.to_le_bytes());
    }
    v.push(mode);
    v
}

/// Valid inputs for the target `name` (empty for an unknown name), built with this crate's encoders.
pub fn seeds(name: &str) -> Vec<Vec<u8>> {
    let image = ImageInfo {
        timestamp: 0x0102_0304_0506_0708,
        pixel_format: PixelFormat::MONO10P,
        size_x: 2048,
        size_y: 1088,
        offset_x: 0,
        offset_y: 0,
        padding_x: 0,
    };
    let entry = ManifestEntry {
        file_version: FileVersion {
            major: 1,
            minor: 2,
            subminor: 3,
        },
        file_format_info: ManifestEntry::format_info_with_type(0, FileType::Zip),
        address: 0x0010_0000,
        size: 0x1234,
        sha1: [0xA5; 20],
    };
    let ack = |status, request_id, ack| AckPacket {
        status,
        request_id,
        ack,
    };
    match name {
        "gencp_command" => vec![
            CommandPacket::read_mem(7, 0x0144, 4).to_vec().expect("fits"),
            CommandPacket::write_mem(9, 0x0184, b"ab").to_vec().expect("fits"),
        ],
        "gencp_ack" => [
            ack(Status::SUCCESS, 7, Ack::ReadMem { data: b"SF01" }),
            ack(Status::SUCCESS, 7, Ack::Pending { timeout_ms: 700 }),
            ack(Status::BUSY, 8, Ack::WriteMem { bytes_written: Some(0) }),
            ack(Status::SUCCESS, 9, Ack::WriteMem { bytes_written: None }),
        ]
        .iter()
        .map(|a| a.to_vec().expect("fits"))
        .collect(),
        "gencp_event" => {
            let e = EventPacket {
                flags: 0x4000,
                request_id: 3,
                reserved: 0,
                event_id: crate::gencp::EVENT_ID_TEST,
                timestamp: 42,
                data: b"ev",
            };
            let mut v = vec![0u8; e.encoded_len()];
            e.encode_into(&mut v).expect("fits");
            vec![v]
        }
        "register_string" => vec![
            registers::encode_string::<64>("SF-VIS-0001", "seed")
                .expect("fits")
                .to_vec(),
            b"specfuse".to_vec(),
        ],
        "manifest_entry" => vec![entry.encode().to_vec()],
        "manifest_table" => vec![
            manifest::encode_table(&[entry]),
            manifest::encode_table(&[
                entry,
                ManifestEntry {
                    address: 0x20_0000,
                    ..entry
                },
            ]),
        ],
        "stream_leader" => vec![
            leader_bytes(&Leader {
                block_id: 1,
                payload: LeaderPayload::Image(image),
            }),
            leader_bytes(&Leader {
                block_id: 2,
                payload: LeaderPayload::ImageExtendedChunk(image),
            }),
            leader_bytes(&Leader {
                block_id: 3,
                payload: LeaderPayload::Chunk { timestamp: 5 },
            }),
        ],
        "stream_trailer" => vec![
            trailer_bytes(&Trailer {
                block_id: 1,
                status: Status::DATA_DISCARDED,
                valid_payload_size: 2_785_280,
                size_y: Some(1088),
                chunk_layout_id: None,
            }),
            trailer_bytes(&Trailer {
                block_id: 2,
                status: Status::SUCCESS,
                valid_payload_size: 64,
                size_y: Some(1),
                chunk_layout_id: Some(2),
            }),
        ],
        "device_info_descriptor" => {
            let mut extra = vec![0x05, 0x24, 0x02, 0xAA, 0xBB];
            extra.extend_from_slice(&device_info().encode());
            vec![device_info().encode().to_vec(), extra]
        }
        "device_descriptor" => vec![DeviceDescriptor::u3v(0x1209, 0x5533, 0x0100).encode().to_vec()],
        "string_descriptor" => vec![
            descriptors::string_descriptor("SF-VIS-0001"),
            descriptors::string_descriptor("Kamera \u{e4}\u{1F4F7}"),
        ],
        "configuration_descriptor" => vec![descriptors::u3v_configuration(&device_info(), 1024)],
        "usbip_op" => {
            let list = [ExportedDevice {
                device: usb_device(),
                interfaces: vec![
                    UsbInterface {
                        class: 0xEF,
                        subclass: 0x05,
                        protocol: 0x00,
                    },
                    UsbInterface {
                        class: 0xEF,
                        subclass: 0x05,
                        protocol: 0x02,
                    },
                ],
            }];
            vec![
                usbip::encode_req_devlist().to_vec(),
                usbip::encode_rep_devlist(&list).expect("fits"),
                usbip::encode_req_import("1-1").expect("fits").to_vec(),
                usbip::encode_rep_import(Some(&usb_device()), 0).expect("fits"),
                usbip::encode_rep_import(None, usbip::op_status::NA).expect("fits"),
            ]
        }
        "usbip_device" => {
            let mut d = Vec::new();
            usb_device().encode_into(&mut d).expect("fits");
            let iso = IsoPacketDescriptor {
                offset: 0x10,
                length: 0x20,
                actual_length: 0x1F,
                status: -18,
            };
            vec![d, iso.encode().to_vec()]
        }
        "usbip_urb" => {
            let setup = usbip::SetupPacket {
                request_type: 0x80,
                request: 6,
                value: 0x0100,
                index: 0,
                length: 18,
            };
            let mut iso_ret = Header::ret_submit(4, 0, 4);
            if let Body::RetSubmit { number_of_packets, .. } = &mut iso_ret.body {
                *number_of_packets = 2;
            }
            let iso = IsoPacketDescriptor {
                offset: 0,
                length: 4,
                actual_length: 4,
                status: 0,
            };
            vec![
                Header::submit(1, 0x0001_0002, Direction::In, 0, 18, setup.to_bytes())
                    .encode()
                    .to_vec(),
                Message {
                    header: Header::submit(2, 0x0001_0002, Direction::Out, 1, 3, [0; 8]),
                    data: vec![1, 2, 3],
                    iso: vec![],
                }
                .encode(),
                Message {
                    header: Header::ret_submit(3, 0, 8),
                    data: vec![7; 8],
                    iso: vec![],
                }
                .encode(),
                Message {
                    header: iso_ret,
                    data: vec![9; 4],
                    iso: vec![iso, iso],
                }
                .encode(),
                Header {
                    seqnum: 5,
                    devid: 0x0001_0002,
                    direction: Direction::Out,
                    ep: 0,
                    body: Body::CmdUnlink { unlink_seqnum: 3 },
                }
                .encode()
                .to_vec(),
                Header::ret_submit(9, -usbip::errno::EPIPE, 0).encode().to_vec(),
            ]
        }
        "genicam_zip" => vec![
            genicam_file::zip_genicam("SF-VIS.xml", b"<RegisterDescription ModelName=\"SF-VIS\"/>"),
            genicam_file::zip_genicam("empty.xml", b""),
        ],
        "transfer_sizing" => vec![
            transfer_params(2_785_280, 52, 32, 1 << 20, 64, 0),
            transfer_params(2_785_280, 0, 0, 1 << 20, 6 << 24, 1),
            transfer_params(1, 1, 1, 1, 1, 0),
        ],
        "pfnc_unpack" => {
            let mut seeds = Vec::new();
            for (k, (w, h, pad)) in [
                (4u16, 2u8, 0u8),
                (5, 3, 2),
                (3, 1, 1),
                (8, 2, 0),
                (2, 2, 1),
                (6, 1, 0),
                (3, 3, 0),
            ]
            .into_iter()
            .enumerate()
            {
                let mut v = vec![k as u8];
                v.extend_from_slice(&w.to_le_bytes());
                v.extend_from_slice(&[h, pad]);
                let need = pfnc::image_size_bytes(FORMATS[k], w.into(), h.into(), pad.into()).expect("known");
                v.extend((0..need).map(|i| (i * 37) as u8));
                seeds.push(v);
            }
            seeds
        }
        _ => Vec::new(),
    }
}
