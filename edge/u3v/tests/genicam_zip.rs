//! ZIP GenICam files: golden archives written by Python's `zipfile` (tests/data/make_golden_zips.py,
//! an encoder independent of this crate), round trips through `zip_genicam`, corrupted inputs, and the
//! zipped file read from an emulated device through `ControlClient`.

use core::time::Duration;

use specfuse_u3v::emulator::{DeviceIdentity, EmulatedDevice};
use specfuse_u3v::genicam_file::{crc32, genicam_xml, unzip_genicam, zip_genicam, MAX_XML_LEN};
use specfuse_u3v::manifest::{self, FileType};
use specfuse_u3v::registers::{abrm, sbrm};
use specfuse_u3v::transport::ControlClient;
use specfuse_u3v::Error;

const XML: &[u8] = include_bytes!("data/genicam.xml");
/// `docs/` (directory), `docs/readme.txt` (deflated), `SF-VIS.xml` (deflated), archive comment.
const DEFLATED: &[u8] = include_bytes!("data/genicam_deflated.zip");
/// `SF-VIS.xml` stored.
const STORED: &[u8] = include_bytes!("data/genicam_stored.zip");

fn le16(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}

fn le32(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().unwrap())
}

fn find_all(hay: &[u8], needle: &[u8]) -> Vec<usize> {
    (0..=hay.len().saturating_sub(needle.len()))
        .filter(|&i| hay[i..].starts_with(needle))
        .collect()
}

/// Offsets of the local header and central directory entry of `name` (names are unique here).
fn headers_of(zip: &[u8], name: &[u8]) -> (usize, usize) {
    let mut local = None;
    let mut central = None;
    for at in find_all(zip, name) {
        if at >= 30 && le32(zip, at - 30) == 0x0403_4B50 {
            local = Some(at - 30);
        }
        if at >= 46 && le32(zip, at - 46) == 0x0201_4B50 {
            central = Some(at - 46);
        }
    }
    (local.unwrap(), central.unwrap())
}

#[test]
fn golden_deflated_and_stored_archives() {
    assert_eq!(unzip_genicam(DEFLATED).unwrap(), XML);
    assert_eq!(unzip_genicam(STORED).unwrap(), XML);
    assert_eq!(genicam_xml(FileType::Zip, DEFLATED).unwrap(), XML);
    assert_eq!(genicam_xml(FileType::UncompressedXml, XML).unwrap(), XML);
    // The values Python wrote (crc, method) agree with this crate's CRC-32.
    let (local, central) = headers_of(DEFLATED, b"SF-VIS.xml");
    assert_eq!(le16(DEFLATED, local + 8), 8, "deflate");
    assert_eq!(le32(DEFLATED, central + 16), crc32(XML));
    assert_eq!(le32(DEFLATED, central + 24) as usize, XML.len());
    let (local, _) = headers_of(STORED, b"SF-VIS.xml");
    assert_eq!(le16(STORED, local + 8), 0, "stored");
}

#[test]
fn round_trips() {
    let mut state = 0x1234_5678_9ABC_DEF0u64;
    let mut noise = |n: usize| -> Vec<u8> {
        (0..n)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                state as u8
            })
            .collect()
    };
    let cases: Vec<(&str, Vec<u8>)> = vec![
        ("SF-VIS.xml", XML.to_vec()),
        ("empty.xml", vec![]),
        ("one.xml", b"<".to_vec()),
        ("noise.xml", noise(70_000)),
        ("kamera-\u{e4}.XML", XML.repeat(50)),
    ];
    for (name, xml) in cases {
        let z = zip_genicam(name, &xml);
        assert_eq!(unzip_genicam(&z).unwrap(), xml, "{name}");
        assert_eq!(genicam_xml(FileType::Zip, &z).unwrap(), xml, "{name}");
        assert_eq!(le32(&z, 0), 0x0403_4B50);
        assert_eq!(le16(&z, 8), 8, "one deflated entry");
        assert_eq!(le32(&z, 14), crc32(&xml));
        assert_eq!(le32(&z, 22) as usize, xml.len());
        assert_eq!(le16(&z, 6) & 0x0800 != 0, !name.is_ascii(), "UTF-8 flag");
    }
    // Compressible XML gets smaller.
    assert!(zip_genicam("SF-VIS.xml", XML).len() < XML.len());
}

#[test]
fn tolerates_padding_prefix_and_comments() {
    let mut padded = STORED.to_vec();
    padded.extend_from_slice(&[0u8; 512]);
    assert_eq!(
        unzip_genicam(&padded).unwrap(),
        XML,
        "zero padding after the end record"
    );
    let mut prefixed = b"#!/bin/sh self-extractor stub\n".to_vec();
    prefixed.extend_from_slice(DEFLATED);
    assert_eq!(unzip_genicam(&prefixed).unwrap(), XML, "bytes before the archive");
}

fn expect_err(zip: &[u8], what: &str) -> Error {
    match unzip_genicam(zip) {
        Ok(_) => panic!("{what}: decoded"),
        Err(e) => e,
    }
}

#[test]
fn truncations_are_errors() {
    for archive in [DEFLATED, STORED, &zip_genicam("a.xml", XML)[..]] {
        for n in 0..archive.len() {
            expect_err(&archive[..n], "truncated");
        }
        // Cut off the front instead: offsets no longer point at headers.
        for n in 1..archive.len() {
            let _ = unzip_genicam(&archive[n..]);
        }
    }
    let e = expect_err(&DEFLATED[..10], "short");
    assert_eq!(e.to_string(), "GenICam ZIP: no end of central directory record");
}

#[test]
fn crc_mismatch_is_reported() {
    // Flip a data byte of the stored entry: the central directory's CRC no longer matches.
    let (local, _) = headers_of(STORED, b"SF-VIS.xml");
    let mut z = STORED.to_vec();
    z[local + 30 + 10 + 100] ^= 0x01;
    let e = expect_err(&z, "data flipped");
    assert!(
        matches!(&e, Error::ZipCrc { entry, .. } if entry == "SF-VIS.xml"),
        "{e:?}"
    );
    assert!(e.to_string().contains("CRC mismatch in entry \"SF-VIS.xml\""), "{e}");

    // Flip the CRC in both headers of the deflated golden.
    let (local, central) = headers_of(DEFLATED, b"SF-VIS.xml");
    let mut z = DEFLATED.to_vec();
    z[local + 14] ^= 0x80;
    z[central + 16] ^= 0x80;
    let e = expect_err(&z, "crc flipped");
    assert_eq!(
        e,
        Error::ZipCrc {
            entry: "SF-VIS.xml".into(),
            expected: crc32(XML) ^ 0x80,
            found: crc32(XML),
        }
    );
    // Only in the central directory: the local header disagrees.
    let mut z = DEFLATED.to_vec();
    z[central + 16] ^= 0x80;
    assert!(matches!(expect_err(&z, "crc differs"), Error::ZipEntry { .. }));
}

#[test]
fn bad_method_sizes_and_names_are_errors() {
    let (local, central) = headers_of(DEFLATED, b"SF-VIS.xml");
    let mut z = DEFLATED.to_vec();
    z[local + 8] = 12; // bzip2
    z[central + 10] = 12;
    assert_eq!(
        expect_err(&z, "bzip2"),
        Error::ZipMethod {
            entry: "SF-VIS.xml".into(),
            method: 12
        }
    );
    // Encrypted.
    let mut z = DEFLATED.to_vec();
    z[local + 6] |= 1;
    z[central + 8] |= 1;
    assert!(expect_err(&z, "encrypted").to_string().contains("encrypted"));
    // Uncompressed size one less in both headers: the stream inflates to more.
    let mut z = DEFLATED.to_vec();
    for at in [local + 22, central + 24] {
        z[at..at + 4].copy_from_slice(&(XML.len() as u32 - 1).to_le_bytes());
    }
    let e = expect_err(&z, "short size");
    assert!(e.to_string().contains("inflates to another size"), "{e}");
    // One more: inflates to fewer.
    for at in [local + 22, central + 24] {
        z[at..at + 4].copy_from_slice(&(XML.len() as u32 + 1).to_le_bytes());
    }
    let e = expect_err(&z, "long size");
    assert!(e.to_string().contains("inflates to another size"), "{e}");
    // Huge announced size: refused before inflating.
    for at in [local + 22, central + 24] {
        z[at..at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
    }
    assert!(matches!(expect_err(&z, "huge"), Error::TooLarge { max, .. } if max == MAX_XML_LEN as u64));
    // Garbage deflate stream.
    let mut z = DEFLATED.to_vec();
    z[local + 30 + 10] = 0xFF; // reserved block type 3
    assert!(matches!(expect_err(&z, "garbage deflate"), Error::ZipEntry { .. }));
    // The local header names another file.
    let mut z = DEFLATED.to_vec();
    z[local + 30] = b'X';
    assert!(expect_err(&z, "renamed").to_string().contains("local header"));
}

#[test]
fn none_or_several_xml_entries() {
    let (local, central) = headers_of(DEFLATED, b"SF-VIS.xml");
    let mut z = DEFLATED.to_vec();
    for at in [local + 30, central + 46] {
        z[at + 7..at + 10].copy_from_slice(b"txt");
    }
    assert_eq!(
        expect_err(&z, "no xml").to_string(),
        "GenICam ZIP: no *.xml entry in the archive"
    );
    let (local, central) = headers_of(DEFLATED, b"docs/readme.txt");
    let mut z = DEFLATED.to_vec();
    for at in [local + 30, central + 46] {
        z[at + 12..at + 15].copy_from_slice(b"xml");
    }
    assert_eq!(
        expect_err(&z, "two xml"),
        Error::ZipSeveralXml {
            first: "docs/readme.xml".into(),
            second: "SF-VIS.xml".into()
        }
    );
}

#[test]
fn zip64_and_split_archives_are_refused() {
    let end = *find_all(DEFLATED, b"PK\x05\x06").last().unwrap();
    assert_eq!(end + 22 + le16(DEFLATED, end + 20) as usize, DEFLATED.len());
    let mut z = DEFLATED.to_vec();
    z[end + 10..end + 12].copy_from_slice(&[0xFF, 0xFF]);
    assert!(expect_err(&z, "zip64").to_string().contains("ZIP64"));
    let mut z = DEFLATED.to_vec();
    z[end + 4] = 1;
    assert!(expect_err(&z, "split").to_string().contains("multi-disk"));
}

#[test]
fn control_client_reads_a_zipped_genicam_file_from_the_emulator() {
    let id = DeviceIdentity {
        manufacturer_name: "specfuse".into(),
        model_name: "SF-VIS".into(),
        family_name: "xiSpec-like".into(),
        device_version: "1.0".into(),
        manufacturer_info: "emulated".into(),
        serial_number: "SF-VIS-0002".into(),
        user_defined_name: "right".into(),
    };
    let zip = zip_genicam("SF-VIS.xml", XML);
    let d = EmulatedDevice::new(&id, zip.clone(), FileType::Zip).unwrap();
    let mut c = ControlClient::new(d, Duration::from_millis(100));
    let sbrm_addr = c.read_u64(abrm::SBRM_ADDRESS.offset).unwrap();
    let max_cmd = c
        .read_u32(sbrm_addr + sbrm::MAXIMUM_COMMAND_TRANSFER_LENGTH.offset)
        .unwrap();
    let max_ack = c
        .read_u32(sbrm_addr + sbrm::MAXIMUM_ACKNOWLEDGE_TRANSFER_LENGTH.offset)
        .unwrap();
    c.set_limits(max_cmd, max_ack);
    let table_addr = c.read_u64(abrm::MANIFEST_TABLE_ADDRESS.offset).unwrap();
    let mut head = [0u8; 8];
    c.read_mem(table_addr, &mut head).unwrap();
    let mut table = vec![0u8; manifest::table_len(manifest::decode_entry_count(&head).unwrap()).unwrap()];
    c.read_mem(table_addr, &mut table).unwrap();
    let entries = manifest::decode_table(&table).unwrap();
    assert_eq!(entries.len(), 1);
    assert_eq!(entries[0].file_type().unwrap(), FileType::Zip);
    assert_eq!(entries[0].size as usize, zip.len());
    let mut file = vec![0u8; entries[0].size as usize];
    c.read_mem(entries[0].address, &mut file).unwrap();
    assert_eq!(file, zip);
    assert_eq!(genicam_xml(entries[0].file_type().unwrap(), &file).unwrap(), XML);
    // The Python-written golden served as is works the same.
    let d = EmulatedDevice::new(&id, DEFLATED.to_vec(), FileType::Zip).unwrap();
    let mut c = ControlClient::new(d, Duration::from_millis(100));
    let mut file = vec![0u8; DEFLATED.len()];
    c.read_mem(entries[0].address, &mut file).unwrap();
    assert_eq!(genicam_xml(FileType::Zip, &file).unwrap(), XML);
}
