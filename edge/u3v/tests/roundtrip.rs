//! Round trips, register-map invariants, transfer sizing, and a seeded garbage loop proving that no
//! decoder panics on arbitrary bytes.

use specfuse_u3v::gencp::{self, Ack, AckPacket, CommandPacket, EventPacket, RequestIdCounter, Status};
use specfuse_u3v::manifest::{self, ManifestEntry};
use specfuse_u3v::pfnc::{self, PixelFormat};
use specfuse_u3v::registers::{self, abrm, eirm, sbrm, sirm};
use specfuse_u3v::stream::{self, payload_type, ImageInfo, Leader, LeaderPayload, Trailer, TransferKind};
use specfuse_u3v::transfer::{alignment_from_si_info, StreamTransfers};
use specfuse_u3v::usb::{self, DeviceInfoDescriptor, U3vInterface};

/// xorshift64*, seeded: every failure is reproducible from the seed.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.0 = x;
        x.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    fn below(&mut self, n: u64) -> u64 {
        self.next() % n.max(1)
    }

    fn bytes(&mut self, len: usize) -> Vec<u8> {
        (0..len).map(|_| self.next() as u8).collect()
    }
}

#[test]
fn register_maps_are_ordered_and_do_not_overlap() {
    for map in [abrm::ALL, sbrm::ALL, sirm::ALL, eirm::ALL] {
        for w in map.windows(2) {
            assert!(
                w[0].offset + w[0].len as u64 <= w[1].offset,
                "{} overlaps {}",
                w[0].name,
                w[1].name
            );
        }
    }
    // ABRM is packed without gaps from 0x0000 to 0x0250.
    for w in abrm::ALL.windows(2) {
        assert_eq!(w[0].offset + w[0].len as u64, w[1].offset, "gap after {}", w[0].name);
    }
    assert_eq!(abrm::SERIAL_NUMBER.offset, 0x0144);
    assert_eq!(abrm::IMPLEMENTATION_ENDIANNESS.offset, 0x020C);
    assert_eq!(sbrm::CURRENT_SPEED.offset, 0x0040);
    assert_eq!(sirm::SI_MAXIMUM_TRAILER_SIZE.offset, 0x002C);
}

#[test]
fn strings() {
    let b = registers::encode_string::<64>("SF-VIS-0001", "Serial_Number").unwrap();
    assert_eq!(registers::decode_string(&b, "Serial_Number").unwrap(), "SF-VIS-0001");
    assert!(registers::encode_string::<64>(&"x".repeat(64), "Serial_Number").is_err());
    assert_eq!(registers::decode_string(&[b'a'; 64], "x").unwrap().len(), 64);
    assert!(registers::decode_string(&[0xFF, 0], "x").is_err());
}

#[test]
fn request_ids_skip_zero() {
    let mut c = RequestIdCounter::new();
    assert_eq!(c.next_id(), 1);
    for _ in 0..0xFFFD {
        c.next_id();
    }
    assert_eq!(c.next_id(), 0xFFFF);
    assert_eq!(c.next_id(), 1);
}

#[test]
fn ack_decoding_rejects_inconsistent_lengths() {
    let good = AckPacket {
        status: Status::SUCCESS,
        request_id: 1,
        ack: Ack::Pending { timeout_ms: 5 },
    }
    .to_vec()
    .unwrap();
    let mut longer = good.clone();
    longer.push(0);
    assert!(AckPacket::decode(&longer).is_err(), "trailing bytes");
    assert!(AckPacket::decode(&good[..good.len() - 1]).is_err(), "truncated");
    let mut bad_prefix = good.clone();
    bad_prefix[3] = 0x44;
    assert!(matches!(
        AckPacket::decode(&bad_prefix),
        Err(specfuse_u3v::Error::BadPrefix { .. })
    ));
    let empty_write = AckPacket {
        status: Status::INVALID_ADDRESS,
        request_id: 2,
        ack: Ack::WriteMem { bytes_written: None },
    };
    assert_eq!(AckPacket::decode(&empty_write.to_vec().unwrap()).unwrap(), empty_write);
}

#[test]
fn transfer_limits() {
    assert_eq!(gencp::max_read_count(1024), 1012);
    assert_eq!(gencp::max_write_len(1024), 1004);
    assert_eq!(gencp::max_read_count(1 << 20), u16::MAX);
    let big = vec![0u8; 70_000];
    assert!(CommandPacket::write_mem(1, 0, &big).to_vec().is_err());
}

#[test]
fn payload_transfers_full_frame() {
    // VIS frame, Mono10p 2048 x 1088 = 2 785 280 bytes; 1 MiB host transfers; 64-byte alignment.
    let t = StreamTransfers::compute(2_785_280, 52, 32, 1 << 20, 64).unwrap();
    assert_eq!(t.payload_transfer_size, 1_048_576);
    assert_eq!(t.payload_transfer_count, 2);
    assert_eq!(t.payload_final_transfer1_size, 688_128);
    assert_eq!(t.payload_final_transfer2_size, 0);
    assert_eq!(t.leader_size, 64);
    assert_eq!(t.trailer_size, 64);
    assert_eq!(t.payload_capacity(), 2_785_280);
    assert_eq!(
        t.payload_transfer_sizes().collect::<Vec<_>>(),
        vec![1_048_576, 1_048_576, 688_128]
    );
}

#[test]
fn payload_transfers_unaligned_remainder() {
    // 1000 bytes, 300-byte host limit, 64-byte alignment: 256-byte transfers, 3 of them, remainder 232
    // rounded up to 256.
    let t = StreamTransfers::compute(1000, 0, 0, 300, 64).unwrap();
    assert_eq!(
        (
            t.payload_transfer_size,
            t.payload_transfer_count,
            t.payload_final_transfer1_size
        ),
        (256, 3, 256)
    );
    assert_eq!(
        (t.leader_size, t.trailer_size),
        (256, 256),
        "0 required -> one transfer size (Aravis)"
    );
    assert!(t.payload_capacity() >= 1000);
    assert!(
        StreamTransfers::compute(1000, 0, 0, 32, 64).is_err(),
        "host limit below alignment"
    );
    assert!(
        StreamTransfers::compute(1000, 0, 0, 300, 48).is_err(),
        "alignment not a power of two"
    );
    assert_eq!(alignment_from_si_info(0x0600_0000).unwrap(), 64);
    assert_eq!(alignment_from_si_info(0).unwrap(), 1);
    assert!(alignment_from_si_info(0xFF00_0000).is_err());
}

#[test]
fn payload_transfers_property() {
    let mut rng = Rng(0x5EED_0001);
    for _ in 0..2000 {
        let align = 1u32 << rng.below(13);
        let max = rng.below(1 << 22) as u32;
        let req = rng.below(1 << 30);
        match StreamTransfers::compute(req, rng.next() as u32, rng.next() as u32, max, align) {
            Ok(t) => {
                assert!(t.payload_capacity() >= req);
                assert!(t.payload_capacity() < req + t.payload_transfer_size as u64 + align as u64);
                assert_eq!(t.payload_transfer_size % align, 0);
                assert_eq!(t.payload_final_transfer1_size % align, 0);
                assert!(t.payload_final_transfer1_size <= t.payload_transfer_size);
            }
            Err(_) => assert!(max < align),
        }
    }
}

#[test]
fn pixel_roundtrip_all_formats_and_padding() {
    let mut rng = Rng(0x5EED_0002);
    for f in [
        PixelFormat::MONO8,
        PixelFormat::MONO10,
        PixelFormat::MONO10P,
        PixelFormat::MONO12,
        PixelFormat::MONO12P,
        PixelFormat::MONO16,
    ] {
        let max = (1u32 << f.significant_bits().unwrap()) - 1;
        for (w, h, pad) in [(2045u32, 3u32, 0u16), (7, 5, 3), (2048, 2, 0), (1, 1, 0), (13, 4, 1)] {
            let src: Vec<u16> = (0..w * h).map(|_| (rng.next() as u32 & max) as u16).collect();
            let mut packed = vec![0u8; pfnc::image_size_bytes(f, w, h, pad).unwrap()];
            pfnc::mono_from_u16(&src, f, w, h, pad, &mut packed).unwrap();
            let mut back = vec![0u16; src.len()];
            pfnc::u16_from_mono(&packed, f, w, h, pad, &mut back).unwrap();
            assert_eq!(back, src, "{:?} {w}x{h} pad {pad}", f.name());
        }
    }
    assert!(matches!(
        pfnc::u16_from_mono(&[0; 8], PixelFormat::MONO10_PACKED, 1, 1, 0, &mut [0; 1]),
        Err(specfuse_u3v::Error::UnsupportedPixelFormat(_))
    ));
    assert_eq!(
        pfnc::image_size_bytes(PixelFormat::MONO10P, 2045, 1085, 0).unwrap(),
        2_773_532
    );
}

#[test]
fn packing_drops_bits_above_the_format() {
    // The 4-pixels-in-5-bytes fast path and the per-pixel tail both mask to 10 bits.
    let wide: Vec<u16> = (0..13u16).map(|i| 0xFC00 | (i * 77)).collect();
    let masked: Vec<u16> = wide.iter().map(|v| v & 0x3FF).collect();
    let (mut a, mut b) = (vec![0u8; 17], vec![0u8; 17]);
    pfnc::mono_from_u16(&wide, PixelFormat::MONO10P, 13, 1, 0, &mut a).unwrap();
    pfnc::mono_from_u16(&masked, PixelFormat::MONO10P, 13, 1, 0, &mut b).unwrap();
    assert_eq!(a, b);
    let mut back = vec![0u16; 13];
    pfnc::u16_from_mono(&a, PixelFormat::MONO10P, 13, 1, 0, &mut back).unwrap();
    assert_eq!(back, masked);
}

#[test]
fn stream_roundtrips() {
    let info = ImageInfo {
        timestamp: 42,
        pixel_format: PixelFormat::MONO16,
        size_x: 2045,
        size_y: 1085,
        offset_x: 3,
        offset_y: 1,
        padding_x: 2,
    };
    for payload in [
        LeaderPayload::Image(info),
        LeaderPayload::ImageExtendedChunk(info),
        LeaderPayload::Chunk { timestamp: 7 },
        LeaderPayload::Unknown { payload_type: 0x1234 },
    ] {
        let l = Leader {
            block_id: u64::MAX,
            payload,
        };
        let mut b = vec![0u8; l.encoded_len()];
        l.encode_into(&mut b).unwrap();
        assert_eq!(stream::classify(&b), TransferKind::Leader);
        assert_eq!(Leader::decode(&b).unwrap(), l);
    }
    for (ty, size_y, layout) in [
        (payload_type::IMAGE, Some(5), None),
        (payload_type::IMAGE_EXTENDED_CHUNK, Some(5), Some(9)),
        (payload_type::CHUNK, None, Some(9)),
        (payload_type::IMAGE, None, None),
    ] {
        let t = Trailer {
            block_id: 3,
            status: Status::DATA_OVERRUN,
            valid_payload_size: 10,
            size_y,
            chunk_layout_id: layout,
        };
        let mut b = vec![0u8; t.encoded_len()];
        t.encode_into(&mut b).unwrap();
        assert_eq!(stream::classify(&b), TransferKind::Trailer);
        assert_eq!(Trailer::decode(&b, ty).unwrap(), t);
    }
    assert_eq!(stream::classify(&[1, 2, 3]), TransferKind::Payload);
}

#[test]
fn event_roundtrip() {
    let e = EventPacket {
        flags: 0,
        request_id: 3,
        reserved: 0,
        event_id: gencp::EVENT_ID_TEST,
        timestamp: 99,
        data: b"xyz",
    };
    let mut b = vec![0u8; e.encoded_len()];
    e.encode_into(&mut b).unwrap();
    assert_eq!(&b[..4], b"U3VE");
    assert_eq!(EventPacket::decode(&b).unwrap(), e);
}

#[test]
fn class_codes() {
    assert!(usb::is_u3v_device_class(0xEF, 0x02, 0x01));
    assert_eq!(U3vInterface::classify(0xEF, 0x05, 0x00), Some(U3vInterface::Control));
    assert_eq!(U3vInterface::classify(0xEF, 0x05, 0x01), Some(U3vInterface::Event));
    assert_eq!(U3vInterface::classify(0xEF, 0x05, 0x02), Some(U3vInterface::Streaming));
    assert_eq!(U3vInterface::classify(0x0E, 0x01, 0x00), None, "UVC is not U3V");
}

/// Runs every decoder on `b` and round-trips whatever decodes.
fn decode_everything(b: &[u8], rng: &mut Rng) {
    if let Ok(c) = CommandPacket::decode(b) {
        // Reserved fields are ignored on read, so compare values, not bytes.
        assert_eq!(CommandPacket::decode(&c.to_vec().unwrap()).unwrap(), c);
    }
    if let Ok(a) = AckPacket::decode(b) {
        let v = a.to_vec().unwrap();
        assert_eq!(AckPacket::decode(&v).unwrap(), a);
    }
    if let Ok(e) = EventPacket::decode(b) {
        let mut v = vec![0u8; e.encoded_len()];
        e.encode_into(&mut v).unwrap();
        assert_eq!(EventPacket::decode(&v).unwrap(), e);
    }
    if let Ok(l) = Leader::decode(b) {
        let mut v = vec![0u8; l.encoded_len()];
        l.encode_into(&mut v).unwrap();
        assert_eq!(Leader::decode(&v).unwrap(), l);
    }
    for ty in [
        payload_type::IMAGE,
        payload_type::IMAGE_EXTENDED_CHUNK,
        payload_type::CHUNK,
        0x7777,
    ] {
        if let Ok(t) = Trailer::decode(b, ty) {
            let mut v = vec![0u8; t.encoded_len()];
            t.encode_into(&mut v).unwrap();
            assert_eq!(Trailer::decode(&v, ty).unwrap(), t);
        }
    }
    if let Ok(d) = DeviceInfoDescriptor::decode(b) {
        assert_eq!(DeviceInfoDescriptor::decode(&d.encode()).unwrap(), d);
    }
    let _ = DeviceInfoDescriptor::find_in(b);
    if let Ok(entries) = manifest::decode_table(b) {
        assert_eq!(
            manifest::decode_table(&manifest::encode_table(&entries)).unwrap(),
            entries
        );
    }
    if let Ok(e) = ManifestEntry::decode(b) {
        let _ = e.file_type();
        assert_eq!(ManifestEntry::decode(&e.encode()).unwrap(), e);
    }
    let _ = manifest::decode_entry_count(b);
    let _ = registers::decode_string(b, "fuzz");
    let formats = [
        PixelFormat::MONO8,
        PixelFormat::MONO10P,
        PixelFormat::MONO12P,
        PixelFormat::MONO16,
        PixelFormat(rng.next() as u32),
    ];
    let f = formats[rng.below(formats.len() as u64) as usize];
    let (w, h, pad) = (rng.below(40) as u32, rng.below(6) as u32, rng.below(3) as u16);
    let mut dst = vec![0u16; rng.below(300) as usize];
    let _ = pfnc::u16_from_mono(b, f, w, h, pad, &mut dst);
    let mut out = vec![0u8; rng.below(300) as usize];
    let _ = pfnc::mono_from_u16(&dst, f, w, h, pad, &mut out);
    let _ = pfnc::image_size_bytes(f, rng.next() as u32, rng.next() as u32, rng.next() as u16);
    let _ = alignment_from_si_info(rng.next() as u32);
    let _ = StreamTransfers::compute(
        rng.next(),
        rng.next() as u32,
        rng.next() as u32,
        rng.next() as u32,
        rng.next() as u32,
    );
}

#[test]
fn decoders_never_panic_on_garbage() {
    let mut rng = Rng(0xC0FF_EE00_D15E_A5E5);
    // Valid seeds, so that mutations reach past the prefix checks.
    let seeds: Vec<Vec<u8>> = vec![
        CommandPacket::read_mem(7, 0x144, 4).to_vec().unwrap(),
        CommandPacket::write_mem(9, 0x184, b"abcdef").to_vec().unwrap(),
        AckPacket {
            status: Status::SUCCESS,
            request_id: 7,
            ack: Ack::ReadMem { data: b"SF01" },
        }
        .to_vec()
        .unwrap(),
        AckPacket {
            status: Status::BUSY,
            request_id: 8,
            ack: Ack::WriteMem { bytes_written: Some(0) },
        }
        .to_vec()
        .unwrap(),
        AckPacket {
            status: Status::SUCCESS,
            request_id: 7,
            ack: Ack::Pending { timeout_ms: 700 },
        }
        .to_vec()
        .unwrap(),
        {
            let l = Leader {
                block_id: 1,
                payload: LeaderPayload::Chunk { timestamp: 1 },
            };
            let mut v = vec![0u8; l.encoded_len()];
            l.encode_into(&mut v).unwrap();
            v
        },
        {
            let t = Trailer {
                block_id: 1,
                status: Status::SUCCESS,
                valid_payload_size: 1,
                size_y: Some(1),
                chunk_layout_id: Some(2),
            };
            let mut v = vec![0u8; t.encoded_len()];
            t.encode_into(&mut v).unwrap();
            v
        },
        DeviceInfoDescriptor::decode(&[20, 0x24, 1, 0, 0, 1, 0, 0, 0, 1, 0, 1, 2, 3, 4, 5, 6, 7, 8, 0x0C])
            .unwrap()
            .encode()
            .to_vec(),
        manifest::encode_table(&[ManifestEntry::decode(&[0u8; 64]).unwrap()]),
    ];
    for i in 0..10_000 {
        let b = if i % 2 == 0 {
            let len = rng.below(130) as usize;
            rng.bytes(len)
        } else {
            let mut v = seeds[rng.below(seeds.len() as u64) as usize].clone();
            for _ in 0..=rng.below(4) {
                match rng.below(3) {
                    0 if !v.is_empty() => {
                        let k = rng.below(v.len() as u64) as usize;
                        v[k] = rng.next() as u8;
                    }
                    1 => v.truncate(rng.below(v.len() as u64 + 1) as usize),
                    _ => v.push(rng.next() as u8),
                }
            }
            v
        };
        decode_everything(&b, &mut rng);
    }
}
