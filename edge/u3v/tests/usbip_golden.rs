//! USB/IP wire format: byte vectors written by hand from the kernel's
//! Documentation/usb/usbip_protocol.rst (field tables and its captured HID example), and garbage input.

use specfuse_u3v::descriptors::{self, DeviceDescriptor, U3vEndpoints};
use specfuse_u3v::usbip::{
    self, Body, Direction, ExportedDevice, Header, IsoPacketDescriptor, Message, OpHeader, SetupPacket, UsbDevice,
    UsbInterface,
};

fn hex(s: &str) -> Vec<u8> {
    let s: String = s.split_whitespace().collect();
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
        .collect()
}

#[test]
fn op_req_devlist_and_import() {
    assert_eq!(usbip::encode_req_devlist().to_vec(), hex("0111 8005 00000000"));
    let mut want = hex("0111 8003 00000000 312d31");
    want.resize(8 + 32, 0);
    assert_eq!(usbip::encode_req_import("1-1").unwrap().to_vec(), want);
    assert_eq!(usbip::decode_req_import(&want).unwrap(), "1-1");
    assert!(
        usbip::encode_req_import(&"x".repeat(32)).is_err(),
        "32 bytes leave no NUL"
    );
    assert_eq!(usbip::decode_rep_import(&hex("0111 0003 00000001")).unwrap(), Err(1));
}

fn record() -> UsbDevice {
    UsbDevice {
        path: "/sys/x".into(),
        busid: "1-1".into(),
        busnum: 1,
        devnum: 2,
        speed: usbip::speed::SUPER,
        id_vendor: 0x1209,
        id_product: 0x5533,
        bcd_device: 0x0100,
        device_class: 0xEF,
        device_subclass: 0x02,
        device_protocol: 0x01,
        configuration_value: 0,
        num_configurations: 1,
        num_interfaces: 2,
    }
}

#[test]
fn device_record_and_devlist_offsets() {
    let mut b = Vec::new();
    record().encode_into(&mut b).unwrap();
    assert_eq!(b.len(), 312);
    let mut want = vec![0u8; 312];
    want[..6].copy_from_slice(b"/sys/x");
    want[256..259].copy_from_slice(b"1-1");
    want[288..312].copy_from_slice(&hex("00000001 00000002 00000005 1209 5533 0100 EF 02 01 00 01 02"));
    assert_eq!(b, want);
    assert_eq!(record().devid(), 0x0001_0002);

    let list = vec![ExportedDevice {
        device: record(),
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
    let rep = usbip::encode_rep_devlist(&list).unwrap();
    let mut want_rep = hex("0111 0005 00000000 00000001");
    want_rep.extend_from_slice(&want);
    want_rep.extend_from_slice(&hex("EF050000 EF050200"));
    assert_eq!(rep, want_rep);
    assert_eq!(usbip::decode_rep_devlist(&rep).unwrap(), (list, rep.len()));

    let mut imp = hex("0111 0003 00000000");
    imp.extend_from_slice(&want);
    assert_eq!(usbip::encode_rep_import(Some(&record()), 0).unwrap(), imp);
    assert_eq!(usbip::decode_rep_import(&imp).unwrap(), Ok(record()));
}

/// The interrupt-IN capture of the protocol document's EXAMPLE section (CmdIntrIN / RetIntrIn).
#[test]
fn kernel_document_capture() {
    let cmd = hex(
        "00000001 00000d05 0001000f 00000001 00000001 00000200 00000040 ffffffff 00000000 00000004 00000000 00000000",
    );
    let h = Header::decode(&cmd).unwrap();
    assert_eq!(
        (h.seqnum, h.devid, h.direction, h.ep),
        (0xd05, 0x0001_000f, Direction::In, 1)
    );
    assert_eq!(
        h.body,
        Body::CmdSubmit {
            transfer_flags: usbip::urb_flags::DIR_IN,
            transfer_buffer_length: 0x40,
            start_frame: -1,
            number_of_packets: 0,
            interval: 4,
            setup: [0; 8],
        }
    );
    assert_eq!(h.encode().to_vec(), cmd);
    assert_eq!(
        h.payload_len(Direction::In, 1 << 20).unwrap(),
        (0, 0),
        "IN submit carries no data"
    );

    let mut ret = hex(
        "00000003 00000d05 00000000 00000000 00000000 00000000 00000040 ffffffff 00000000 00000000 00000000 00000000",
    );
    let data = hex("ffffffff860011a784ce5ae2123763612891b10201000004000000000000");
    let mut data64 = data.clone();
    data64.resize(64, 0);
    ret.extend_from_slice(&data64);
    let (m, used) = Message::decode(&ret, Direction::In, 1 << 20).unwrap();
    assert_eq!(used, 48 + 64);
    assert_eq!(m.data, data64);
    assert_eq!(
        m.header.body,
        Body::RetSubmit {
            status: 0,
            actual_length: 0x40,
            start_frame: -1,
            number_of_packets: 0,
            error_count: 0
        }
    );
    assert_eq!(m.encode(), ret);
    // The same reply to an OUT submit carries no data.
    assert_eq!(Message::decode(&ret, Direction::Out, 1 << 20).unwrap().1, 48);
}

#[test]
fn control_submit_unlink_and_statuses() {
    let setup = SetupPacket {
        request_type: 0x80,
        request: 6,
        value: 0x0100,
        index: 0,
        length: 18,
    };
    assert_eq!(
        setup.to_bytes().to_vec(),
        hex("80 06 0001 0000 1200"),
        "setup stays little endian"
    );
    let h = Header::submit(1, 0x0001_0002, Direction::In, 0, 18, setup.to_bytes());
    assert_eq!(
        h.encode().to_vec(),
        hex("00000001 00000001 00010002 00000001 00000000 00000200 00000012 00000000 ffffffff 00000000 8006000100001200")
    );
    let out = Header::submit(2, 0x0001_0002, Direction::Out, 1, 3, [0; 8]);
    let m = Message {
        header: out,
        data: vec![1, 2, 3],
        iso: vec![],
    };
    let mut want = hex(
        "00000001 00000002 00010002 00000000 00000001 00000000 00000003 00000000 ffffffff 00000000 0000000000000000",
    );
    want.extend_from_slice(&[1, 2, 3]);
    assert_eq!(m.encode(), want);
    assert_eq!(Message::decode(&want, Direction::Out, 16).unwrap(), (m, 51));

    let unlink = Header {
        seqnum: 5,
        devid: 0x0001_0002,
        direction: Direction::Out,
        ep: 0,
        body: Body::CmdUnlink { unlink_seqnum: 3 },
    };
    let mut want = hex("00000002 00000005 00010002 00000000 00000000 00000003");
    want.resize(48, 0);
    assert_eq!(unlink.encode().to_vec(), want);
    let ret_unlink = Header {
        devid: 0,
        body: Body::RetUnlink { status: -104 },
        ..unlink
    };
    let mut want = hex("00000004 00000005 00000000 00000000 00000000 ffffff98");
    want.resize(48, 0);
    assert_eq!(ret_unlink.encode().to_vec(), want, "-ECONNRESET");
    let stall = Header::ret_submit(9, -usbip::errno::EPIPE, 0);
    assert_eq!(&stall.encode()[20..24], &hex("ffffffe0")[..], "-EPIPE");
    assert_eq!(usbip::errno::EOVERFLOW, 75);

    let iso = IsoPacketDescriptor {
        offset: 0x10,
        length: 0x20,
        actual_length: 0x1F,
        status: -18,
    };
    assert_eq!(iso.encode().to_vec(), hex("00000010 00000020 0000001f ffffffee"));
    // An ISO RET_SUBMIT: 2 packets, 4 bytes of data, then the descriptors.
    let mut h = Header::ret_submit(4, 0, 4);
    if let Body::RetSubmit { number_of_packets, .. } = &mut h.body {
        *number_of_packets = 2;
    }
    let m = Message {
        header: h,
        data: vec![9; 4],
        iso: vec![iso, iso],
    };
    let b = m.encode();
    assert_eq!(b.len(), 48 + 4 + 32);
    assert_eq!(Message::decode(&b, Direction::In, 64).unwrap(), (m, b.len()));
}

#[test]
fn refuses_bad_fields() {
    let mut b = Header::ret_submit(1, 0, 0).encode();
    b[3] = 9;
    assert!(Header::decode(&b).is_err(), "unknown command");
    let mut b = Header::ret_submit(1, 0, 0).encode();
    b[15] = 2;
    assert!(Header::decode(&b).is_err(), "direction 2");
    let b = Header::ret_submit(1, 0, 1 << 30).encode();
    assert!(
        Header::decode(&b).unwrap().payload_len(Direction::In, 1 << 20).is_err(),
        "huge length"
    );
    assert!(OpHeader::decode(&hex("0111 1234 00000000")).is_err());
    let mut l = hex("0111 0005 00000000 ffffffff");
    l.resize(400, 0);
    assert!(
        usbip::decode_rep_devlist(&l).is_err(),
        "a huge count fails on the bytes"
    );
}

struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> u64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        self.0 >> 33
    }
}

#[test]
fn garbage_and_mutations_never_panic() {
    let mut r = Lcg(0x5eed);
    let mut valid: Vec<Vec<u8>> = vec![
        usbip::encode_req_devlist().to_vec(),
        usbip::encode_req_import("1-1").unwrap().to_vec(),
        usbip::encode_rep_import(Some(&record()), 0).unwrap(),
        Header::submit(1, 2, Direction::In, 2, 4096, [0; 8]).encode().to_vec(),
        Message {
            header: Header::ret_submit(1, 0, 8),
            data: vec![7; 8],
            iso: vec![],
        }
        .encode(),
        descriptors::u3v_configuration(
            &specfuse_u3v::usb::DeviceInfoDescriptor::decode(&[
                20, 0x24, 1, 0, 0, 1, 0, 0, 0, 1, 0, 4, 1, 2, 5, 0, 0, 3, 0, 0x0C,
            ])
            .unwrap(),
            1024,
        ),
        DeviceDescriptor::u3v(1, 2, 3).encode().to_vec(),
        descriptors::string_descriptor("SF-VIS-0001"),
    ];
    let mut rep = Vec::new();
    rep.extend_from_slice(&hex("0111 0005 00000000 00000001"));
    record().encode_into(&mut rep).unwrap();
    rep.extend_from_slice(&[0xEF, 5, 0, 0, 0xEF, 5, 2, 0]);
    valid.push(rep);
    for i in 0..10_000 {
        let b: Vec<u8> = if i % 2 == 0 {
            let n = (r.next() % 400) as usize;
            (0..n).map(|_| r.next() as u8).collect()
        } else {
            let mut b = valid[(r.next() as usize) % valid.len()].clone();
            for _ in 0..1 + r.next() % 4 {
                if b.is_empty() {
                    break;
                }
                let at = (r.next() as usize) % b.len();
                b[at] = r.next() as u8;
            }
            if r.next() % 4 == 0 {
                let keep = (r.next() as usize) % (b.len() + 1);
                b.truncate(keep);
            }
            b
        };
        let _ = OpHeader::decode(&b);
        let _ = UsbDevice::decode(&b);
        let _ = usbip::decode_rep_devlist(&b);
        let _ = usbip::decode_req_import(&b);
        let _ = usbip::decode_rep_import(&b);
        let _ = IsoPacketDescriptor::decode(&b);
        let _ = U3vEndpoints::parse(&b);
        let _ = DeviceDescriptor::decode(&b);
        let _ = descriptors::decode_string_descriptor(&b);
        if let Ok(h) = Header::decode(&b) {
            assert_eq!(Header::decode(&h.encode()).unwrap(), h);
        }
        for dir in [Direction::In, Direction::Out] {
            if let Ok((m, used)) = Message::decode(&b, dir, 1 << 16) {
                assert!(used <= b.len());
                assert_eq!(Message::decode(&m.encode(), dir, 1 << 16).unwrap().0, m);
            }
        }
        if let Ok(d) = UsbDevice::decode(&b) {
            let mut e = Vec::new();
            if d.encode_into(&mut e).is_ok() {
                assert_eq!(UsbDevice::decode(&e).unwrap(), d);
            }
        }
    }
}
