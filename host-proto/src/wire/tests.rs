//! Tests of the wire format: golden bytes, round trips, corruption, truncation, fuzzing.

use alloc::string::ToString;
use alloc::vec;
use alloc::vec::Vec;

use super::test_rng::XorShift;
use super::*;

fn descriptor(w: u32, h: u32, bands: usize, codec: Codec) -> StreamDescriptor {
    StreamDescriptor {
        width: w,
        height: h,
        wavelength_nm: (0..bands).map(|b| 450.0 + 25.0 * b as f32).collect(),
        fwhm_nm: vec![12.5; bands],
        scale: DEFAULT_SCALE,
        calibration_id: "cal-2024-06-01".into(),
        codec,
        description: "unit test stream".into(),
    }
}

/// One full frame's worth of messages for `d`.
fn frame_messages(d: &StreamDescriptor, index: u64, rng: &mut XorShift) -> Vec<Message> {
    let (w, h, b) = (d.width as usize, d.height as usize, d.bands());
    let n = w * h;
    let samples = (0..n * b)
        .map(|i| {
            if rng.below(50) == 0 {
                NO_VALUE
            } else {
                (1000 + (i % w) * 13 + (i / n) * 100 + rng.below(5) as usize) as u16
            }
        })
        .collect();
    vec![
        Message::Cube(CubeFrame {
            frame_index: index,
            vis_frame_id: 100 + index,
            nir_frame_id: 200 + index,
            vis_timestamp_ns: 1_700_000_000_000_000_000 + index * 33_000_000,
            nir_timestamp_ns: 1_700_000_000_000_500_000 + index * 33_000_000,
            samples,
        }),
        Message::Mask(MaskFrame {
            frame_index: index,
            valid: (0..n).map(|i| if i % w < w / 2 { 255 } else { 0 }).collect(),
        }),
        Message::Correspondence(FloatFrame {
            frame_index: index,
            channels: 2,
            data: (0..2 * n).map(|i| i as f32 * 0.5 - 3.25).collect(),
        }),
        Message::Depth(FloatFrame {
            frame_index: index,
            channels: 1,
            data: (0..n).map(|i| 0.5 + i as f32 * 0.01).collect(),
        }),
    ]
}

fn full_stream(d: &StreamDescriptor, frames: u64) -> (Vec<Message>, Vec<u8>, Vec<usize>) {
    let mut rng = XorShift::new(1);
    let mut msgs = vec![Message::Descriptor(d.clone())];
    for i in 0..frames {
        msgs.extend(frame_messages(d, i, &mut rng));
    }
    msgs.push(Message::Stats(StreamStats {
        frames_sent: frames,
        frames_dropped: 1,
        pairing_failures: 2,
    }));
    msgs.push(Message::End);
    let mut enc = Encoder::new(d.clone()).unwrap();
    let mut bytes = Vec::new();
    let mut starts = Vec::new();
    for m in &msgs {
        starts.push(bytes.len());
        enc.encode(m, &mut bytes).unwrap();
    }
    (msgs, bytes, starts)
}

/// Decodes frames until the bytes run out or an error; returns what decoded and the error.
fn decode_all(bytes: &[u8]) -> (Vec<Message>, Option<ProtoError>) {
    let mut dec = Decoder::new();
    let mut out = Vec::new();
    let mut pos = 0;
    while pos < bytes.len() {
        match dec.decode(&bytes[pos..]) {
            Ok((m, n)) => {
                out.push(m);
                pos += n;
            }
            Err(e) => return (out, Some(e)),
        }
    }
    (out, None)
}

// ---------------------------------------------------------------------------------------
// Golden bytes, written from the layout tables, not by the encoder.
// ---------------------------------------------------------------------------------------

#[test]
fn golden_preface() {
    let edge = [b'S', b'P', b'E', b'C', b'F', b'U', b'S', b'E', 1, 0, 0, 0, 1, 0, 0, 0];
    assert_eq!(Preface::ours(Role::Edge).to_bytes(), edge);
    let mut host = edge;
    host[12] = 2;
    assert_eq!(Preface::ours(Role::Host).to_bytes(), host);
    assert_eq!(
        Preface::check_peer(&host, Role::Edge).unwrap(),
        Preface::ours(Role::Host)
    );
    assert_eq!(
        Preface::check_peer(&edge, Role::Host).unwrap(),
        Preface::ours(Role::Edge)
    );
}

fn tiny_descriptor() -> StreamDescriptor {
    StreamDescriptor {
        width: 2,
        height: 1,
        wavelength_nm: vec![550.0],
        fwhm_nm: vec![10.0],
        scale: DEFAULT_SCALE,
        calibration_id: "c1".into(),
        codec: Codec::Raw,
        description: "hi".into(),
    }
}

#[rustfmt::skip]
const GOLDEN_DESCRIPTOR: [u8; 52] = [
    // header: type 1 (Descriptor), flags 0, reserved 0, seq 0, length 36
    0x01, 0x00, 0x00, 0x00,  0x00, 0x00, 0x00, 0x00,  0x24, 0x00, 0x00, 0x00,
    0x02, 0x00, 0x00, 0x00, // width 2
    0x01, 0x00, 0x00, 0x00, // height 1
    0x01, 0x00,             // bands 1
    0x01, 0x00,             // fwhm count 1
    0x00,                   // codec Raw
    0x02,                   // calibration id length 2
    0x00, 0x00,             // reserved
    0x00, 0x00, 0x00, 0x38, // scale 2^-15
    0x00, 0x80, 0x09, 0x44, // 550.0 nm
    0x00, 0x00, 0x20, 0x41, // fwhm 10.0 nm
    b'c', b'1',             // calibration id
    0x02, 0x00, 0x00, 0x00, // description length 2
    b'h', b'i',             // description
    0xd4, 0xed, 0xbc, 0x8a, // CRC32C 0x8abcedd4 (computed independently)
];

#[rustfmt::skip]
const GOLDEN_CUBE: [u8; 64] = [
    // header: type 2 (Cube), flags 0, reserved 0, seq 1, length 48
    0x02, 0x00, 0x00, 0x00,  0x01, 0x00, 0x00, 0x00,  0x30, 0x00, 0x00, 0x00,
    7, 0, 0, 0, 0, 0, 0, 0,        // frame_index 7
    8, 0, 0, 0, 0, 0, 0, 0,        // vis_frame_id 8
    9, 0, 0, 0, 0, 0, 0, 0,        // nir_frame_id 9
    0xe8, 0x03, 0, 0, 0, 0, 0, 0,  // vis_timestamp_ns 1000
    0xd0, 0x07, 0, 0, 0, 0, 0, 0,  // nir_timestamp_ns 2000
    0x01, 0x00,                    // bands 1
    0x00,                          // codec Raw
    0x00,                          // reserved
    0x02, 0x01, 0xff, 0xff,        // samples 0x0102, 65535 (no value)
    0x7e, 0x6f, 0x3f, 0x1c,        // CRC32C 0x1c3f6f7e
];

fn tiny_cube() -> Message {
    Message::Cube(CubeFrame {
        frame_index: 7,
        vis_frame_id: 8,
        nir_frame_id: 9,
        vis_timestamp_ns: 1000,
        nir_timestamp_ns: 2000,
        samples: vec![0x0102, NO_VALUE],
    })
}

#[test]
fn golden_descriptor_and_cube_frames() {
    let mut enc = Encoder::new(tiny_descriptor()).unwrap();
    let mut out = Vec::new();
    enc.encode_descriptor(&mut out).unwrap();
    assert_eq!(out, GOLDEN_DESCRIPTOR);
    out.clear();
    enc.encode(&tiny_cube(), &mut out).unwrap();
    assert_eq!(out, GOLDEN_CUBE);

    let mut dec = Decoder::new();
    let (m, n) = dec.decode(&GOLDEN_DESCRIPTOR).unwrap();
    assert_eq!((m, n), (Message::Descriptor(tiny_descriptor()), 52));
    let (m, n) = dec.decode(&GOLDEN_CUBE).unwrap();
    assert_eq!((m, n), (tiny_cube(), 64));
}

#[test]
fn golden_delta_rice_bitstream() {
    // [5, 6, 6]: residuals 5, 1, 0 -> zigzag 10, 2, 0. Best k is 2 (11 bits):
    // mode 00010 | 10: q=2 "110" + "10" | 2: "0" + "10" | 0: "0" + "00"
    // = 0001 0110 1001 0000 -> 0x16 0x90.
    let mut out = Vec::new();
    encode_u16(3, 1, &[5, 6, 6], &mut out);
    assert_eq!(out, [0x16, 0x90]);
    let mut d = [0u16; 3];
    decode_u16(3, 1, &[0x16, 0x90], &mut d).unwrap();
    assert_eq!(d, [5, 6, 6]);
    // Raw block mode 16: 10000 then 16-bit zigzag values; 1x1 plane of 0xffff (zigzag 1)
    // would pick Rice, so decode a hand-made raw block: 10000 0000000000000001 + 3 pad bits.
    let mut d = [0u16; 1];
    decode_u16(1, 1, &[0b1000_0000, 0b0000_0000, 0b0000_1000], &mut d).unwrap();
    assert_eq!(d, [0xffff]);
    // Non-zero padding is refused.
    assert!(decode_u16(1, 1, &[0b1000_0000, 0b0000_0000, 0b0000_1001], &mut d).is_err());
}

#[test]
fn crc32c_test_vector() {
    assert_eq!(crc32c(b"123456789"), 0xE306_9283);
}

// ---------------------------------------------------------------------------------------
// Round trips
// ---------------------------------------------------------------------------------------

#[test]
fn every_message_round_trips_with_both_codecs() {
    for codec in [Codec::Raw, Codec::DeltaRice] {
        for &(w, h, b) in &[(1, 1, 1), (5, 3, 4), (70, 9, 3)] {
            let d = descriptor(w, h, b, codec);
            let (msgs, bytes, starts) = full_stream(&d, 3);
            let (got, err) = decode_all(&bytes);
            assert!(err.is_none(), "{codec:?} {w}x{h}x{b}: {}", err.unwrap());
            assert_eq!(got, msgs, "{codec:?} {w}x{h}x{b}");
            assert_eq!(starts.len(), msgs.len());
        }
    }
}

#[test]
fn nan_floats_survive_bit_exact() {
    let d = descriptor(2, 1, 1, Codec::DeltaRice);
    let msg = Message::Correspondence(FloatFrame {
        frame_index: 3,
        channels: 2,
        data: vec![f32::NAN, 1.0, -0.0, f32::INFINITY],
    });
    let mut enc = Encoder::new(d).unwrap();
    let mut bytes = Vec::new();
    enc.encode_descriptor(&mut bytes).unwrap();
    enc.encode(&msg, &mut bytes).unwrap();
    let (got, err) = decode_all(&bytes);
    assert!(err.is_none());
    let Message::Correspondence(f) = &got[1] else {
        panic!("{:?}", got[1])
    };
    let bits: Vec<u32> = f.data.iter().map(|v| v.to_bits()).collect();
    assert_eq!(
        bits,
        [
            f32::NAN.to_bits(),
            1f32.to_bits(),
            (-0f32).to_bits(),
            f32::INFINITY.to_bits()
        ]
    );
}

#[test]
fn decode_into_reuses_buffers() {
    let d = descriptor(8, 4, 3, Codec::DeltaRice);
    let (msgs, bytes, _) = full_stream(&d, 2);
    let mut dec = Decoder::new();
    let mut msg = Message::End;
    let mut pos = 0;
    for want in &msgs {
        pos += dec.decode_into(&bytes[pos..], &mut msg).unwrap();
        assert_eq!(&msg, want);
    }
    // Direct reuse: decoding a cube into a cube keeps the allocation.
    let mut dec = Decoder::new();
    let n0 = dec.decode_into(&bytes, &mut msg).unwrap();
    let mut cube = Message::Cube(CubeFrame {
        samples: Vec::with_capacity(8 * 4 * 3),
        ..Default::default()
    });
    let p = match &cube {
        Message::Cube(c) => c.samples.as_ptr(),
        _ => unreachable!(),
    };
    dec.decode_into(&bytes[n0..], &mut cube).unwrap();
    match &cube {
        Message::Cube(c) => assert_eq!(c.samples.as_ptr(), p),
        m => panic!("{m:?}"),
    }
}

#[test]
fn quantize_rounds_clamps_and_marks_nan() {
    let s = DEFAULT_SCALE;
    let src = [
        0.0,
        1.0,
        0.5,
        -0.1,
        3.0,
        f32::NAN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        1.4 * s,
        1.6 * s,
    ];
    let mut q = [0u16; 10];
    quantize_reflectance(&src, s, &mut q);
    assert_eq!(q, [0, 32768, 16384, 0, 65534, 65535, 65535, 65535, 1, 2]);
    let mut back = [0f32; 10];
    dequantize_reflectance(&q, s, &mut back);
    assert_eq!(&back[..3], &[0.0, 1.0, 0.5]);
    assert!(back[5].is_nan() && back[6].is_nan() && back[7].is_nan());
    assert_eq!(back[4], 65534.0 * s);
}

#[test]
fn encoder_refuses_inconsistent_messages() {
    let d = descriptor(4, 2, 3, Codec::DeltaRice);
    let mut enc = Encoder::new(d.clone()).unwrap();
    let mut out = vec![0xaa];
    let bad = [
        Message::Cube(CubeFrame {
            samples: vec![0; 4 * 2 * 2],
            ..Default::default()
        }),
        Message::Mask(MaskFrame {
            frame_index: 0,
            valid: vec![0; 7],
        }),
        Message::Depth(FloatFrame {
            frame_index: 0,
            channels: 2,
            data: vec![0.0; 16],
        }),
        Message::Descriptor(StreamDescriptor {
            calibration_id: "x".repeat(256),
            ..d.clone()
        }),
        Message::Descriptor(StreamDescriptor {
            fwhm_nm: vec![1.0],
            ..d.clone()
        }),
        Message::Descriptor(StreamDescriptor { width: 0, ..d.clone() }),
        Message::Descriptor(StreamDescriptor {
            scale: 0.0,
            ..d.clone()
        }),
    ];
    for m in &bad {
        let e = enc.encode(m, &mut out).unwrap_err();
        assert!(matches!(e, ProtoError::InvalidMessage { .. }), "{e}");
        assert_eq!(out, [0xaa], "output left as it was");
    }
    assert_eq!(enc.seq(), 0, "no sequence number spent on refused messages");
    assert!(Encoder::new(StreamDescriptor {
        wavelength_nm: vec![],
        ..d
    })
    .is_err());
}

#[test]
fn descriptor_change_mid_stream_resizes_planes() {
    let d1 = descriptor(4, 2, 2, Codec::DeltaRice);
    let d2 = descriptor(3, 3, 1, Codec::Raw);
    let mut enc = Encoder::new(d1.clone()).unwrap();
    let mut bytes = Vec::new();
    let mut rng = XorShift::new(5);
    enc.encode_descriptor(&mut bytes).unwrap();
    let mut msgs = vec![Message::Descriptor(d1.clone())];
    msgs.extend(frame_messages(&d1, 0, &mut rng));
    msgs.push(Message::Descriptor(d2.clone()));
    msgs.extend(frame_messages(&d2, 1, &mut rng));
    for m in &msgs[1..] {
        enc.encode(m, &mut bytes).unwrap();
    }
    let (got, err) = decode_all(&bytes);
    assert!(err.is_none(), "{}", err.unwrap());
    assert_eq!(got, msgs);
}

// ---------------------------------------------------------------------------------------
// Refusals
// ---------------------------------------------------------------------------------------

#[test]
fn plane_before_descriptor_is_refused() {
    let mut out = Vec::new();
    encode_message(&tiny_cube(), Codec::Raw, 2, 1, 0, &mut out).unwrap();
    let e = Decoder::new().decode(&out).unwrap_err();
    assert!(matches!(e, ProtoError::NoDescriptor { seq: 0, .. }), "{e}");
    assert!(e.to_string().contains("before any Descriptor"), "{e}");
}

#[test]
fn sequence_gap_unknown_type_and_oversize() {
    let mut bytes = GOLDEN_DESCRIPTOR.to_vec();
    let mut cube = Vec::new();
    encode_message(&tiny_cube(), Codec::Raw, 2, 1, 5, &mut cube).unwrap();
    bytes.extend_from_slice(&cube);
    let (got, err) = decode_all(&bytes);
    assert_eq!(got.len(), 1);
    let e = err.unwrap();
    assert!(
        matches!(
            e,
            ProtoError::SequenceGap {
                expected: 1,
                got: 5,
                ..
            }
        ),
        "{e}"
    );
    assert_eq!(
        e.to_string(),
        "frame 5 (type Cube): sequence gap, expected frame 1; frames were lost or reordered"
    );

    // Unknown type with a valid CRC.
    let mut f = vec![0x42, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0];
    let crc = crc32c(&f);
    f.extend_from_slice(&crc.to_le_bytes());
    let e = Decoder::new().decode(&f).unwrap_err();
    assert!(matches!(e, ProtoError::UnknownType { msg_type: 0x42, .. }), "{e}");

    // A length over the maximum is refused from the header alone.
    let f = [2u8, 0, 0, 0, 0, 0, 0, 0, 0xff, 0xff, 0xff, 0xff];
    let e = Decoder::new().decode(&f).unwrap_err();
    assert!(matches!(e, ProtoError::Oversize { len: 0xffff_ffff, .. }), "{e}");
    assert!(e.to_string().contains("type Cube"), "{e}");
}

#[test]
fn crc_error_message_names_frame_and_type() {
    let mut b = GOLDEN_CUBE;
    b[60] ^= 1;
    let mut dec = Decoder::new();
    dec.decode(&GOLDEN_DESCRIPTOR).unwrap();
    let e = dec.decode(&b).unwrap_err();
    let s = e.to_string();
    assert!(s.starts_with("frame 1 (type Cube): CRC32C mismatch"), "{s}");
}

#[test]
fn every_byte_flip_is_detected() {
    for codec in [Codec::Raw, Codec::DeltaRice] {
        let d = descriptor(3, 2, 2, codec);
        let (msgs, bytes, starts) = full_stream(&d, 1);
        let mut checked = 0;
        for (i, _) in bytes.iter().enumerate() {
            let frame = starts.iter().rposition(|&s| s <= i).unwrap();
            for mask in [0x01u8, 0x80, 0xff, 0x5a] {
                let mut bad = bytes.clone();
                bad[i] ^= mask;
                let (got, err) = decode_all(&bad);
                assert!(
                    err.is_some(),
                    "{codec:?}: flip 0x{mask:02x} at byte {i} (frame {frame}) went unnoticed"
                );
                assert_eq!(got.len(), frame, "byte {i}: decoding stopped at the wrong frame");
                assert_eq!(got[..], msgs[..frame], "byte {i}: a wrong message came out");
                checked += 1;
            }
        }
        assert_eq!(checked, bytes.len() * 4);
    }
}

#[test]
fn truncated_streams_are_errors_at_the_cut() {
    let d = descriptor(3, 2, 2, Codec::DeltaRice);
    let (msgs, bytes, starts) = full_stream(&d, 1);
    for cut in 0..bytes.len() {
        let (got, err) = decode_all(&bytes[..cut]);
        let whole = starts.iter().filter(|&&s| s < cut).count();
        if starts.contains(&cut) {
            // Cut between frames: everything before decodes, nothing is missing-looking.
            assert!(err.is_none());
            assert_eq!(got[..], msgs[..starts.iter().position(|&s| s == cut).unwrap()]);
        } else {
            let e = err.unwrap_or_else(|| panic!("cut at {cut} decoded"));
            assert!(matches!(e, ProtoError::Truncated { .. }), "cut {cut}: {e}");
            assert_eq!(got.len(), whole - 1, "cut {cut}");
        }
    }
}

#[test]
fn version_and_role_refusals() {
    let mut newer_major = Preface::ours(Role::Host).to_bytes();
    newer_major[8] = 2;
    newer_major[10] = 3;
    let e = Preface::check_peer(&newer_major, Role::Edge).unwrap_err();
    assert!(matches!(e, ProtoError::VersionMismatch { .. }), "{e}");
    let s = e.to_string();
    assert!(
        s.contains("this edge speaks specfuse protocol 1.0")
            && s.contains("the host speaks 2.3")
            && s.contains("Upgrade the older side (the edge)"),
        "{s}"
    );

    let mut older_major = Preface::ours(Role::Edge).to_bytes();
    older_major[8] = 0;
    let s = Preface::check_peer(&older_major, Role::Host).unwrap_err().to_string();
    assert!(s.contains("the edge speaks 0.0") && s.contains("(the edge)"), "{s}");

    // A newer minor is accepted and reported.
    let mut newer_minor = Preface::ours(Role::Edge).to_bytes();
    newer_minor[10] = 9;
    assert_eq!(Preface::check_peer(&newer_minor, Role::Host).unwrap().minor, 9);

    // Two hosts.
    let host = Preface::ours(Role::Host).to_bytes();
    let e = Preface::check_peer(&host, Role::Host).unwrap_err();
    assert!(matches!(e, ProtoError::UnexpectedRole { found: 2, .. }), "{e}");

    // Not specfuse at all.
    let http = *b"HTTP/1.1 200 OK\n";
    let e = Preface::check_peer(&http, Role::Host).unwrap_err();
    assert!(e.to_string().contains("HTTP/1."), "{e}");

    let mut reserved = host;
    reserved[15] = 1;
    assert!(matches!(
        Preface::check_peer(&reserved, Role::Edge),
        Err(ProtoError::BadPreface { .. })
    ));
}

// ---------------------------------------------------------------------------------------
// Fuzz-like: 10k seeded random inputs must never panic.
// ---------------------------------------------------------------------------------------

/// Recomputes the CRC of every frame whose header still parses, so mutations reach the
/// payload parsers instead of stopping at the CRC.
fn fix_crcs(bytes: &mut [u8]) {
    let mut pos = 0;
    while pos + FRAME_HEADER_LEN <= bytes.len() {
        let h = FrameHeader::parse(bytes[pos..pos + FRAME_HEADER_LEN].try_into().unwrap());
        let end = pos + h.frame_len();
        if h.len > MAX_PAYLOAD || end > bytes.len() {
            return;
        }
        let crc = crc32c(&bytes[pos..end - 4]);
        bytes[end - 4..end].copy_from_slice(&crc.to_le_bytes());
        pos = end;
    }
}

#[test]
fn fuzz_decoder_with_10k_seeded_inputs() {
    let mut rng = XorShift::new(0x5eed);
    let streams: Vec<Vec<u8>> = [Codec::Raw, Codec::DeltaRice]
        .iter()
        .map(|&c| full_stream(&descriptor(5, 3, 2, c), 2).1)
        .collect();
    let mut outcomes = [0u32; 3]; // errors, clean decodes, CRC-fixed clean decodes
    for i in 0..10_000u32 {
        let kind = i % 4;
        let mut input = match kind {
            0 => {
                let len = rng.below(400) as usize;
                (0..len).map(|_| rng.next_u32() as u8).collect()
            }
            _ => {
                let mut s = streams[rng.below(2) as usize].clone();
                for _ in 0..1 + rng.below(6) {
                    let at = rng.below(s.len() as u32) as usize;
                    match rng.below(4) {
                        0 => s[at] ^= 1 << rng.below(8),
                        1 => s[at] = rng.next_u32() as u8,
                        2 => s.truncate(at),
                        _ => s.insert(at, rng.next_u32() as u8),
                    }
                    if s.is_empty() {
                        break;
                    }
                }
                s
            }
        };
        if kind >= 2 {
            fix_crcs(&mut input);
        }
        let (_, err) = decode_all(&input);
        match err {
            Some(e) => {
                let _ = e.to_string();
                outcomes[0] += 1;
            }
            None if kind >= 2 => outcomes[2] += 1,
            None => outcomes[1] += 1,
        }
    }
    std::println!(
        "fuzz: {} errors, {} clean, {} clean after CRC repair (of 10000)",
        outcomes[0],
        outcomes[1],
        outcomes[2]
    );
    assert!(outcomes[0] > 5000);
}
