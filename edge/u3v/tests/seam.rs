//! The host side reads the device through the transport seam, against the in-process emulated device.

use core::time::Duration;

use specfuse_u3v::emulator::{layout, DeviceIdentity, EmulatedDevice};
use specfuse_u3v::gencp::Status;
use specfuse_u3v::manifest::{self, FileType};
use specfuse_u3v::registers::{abrm, decode_string, sbrm};
use specfuse_u3v::stream::{payload_type, Leader, LeaderPayload, Trailer};
use specfuse_u3v::transport::{ControlClient, ControlError, Endpoint, Transport, TransportError};

const XML: &[u8] = b"<RegisterDescription ModelName=\"SF-VIS\"/>";

fn device() -> EmulatedDevice {
    let id = DeviceIdentity {
        manufacturer_name: "specfuse".into(),
        model_name: "SF-VIS".into(),
        family_name: "xiSpec-like".into(),
        device_version: "1.0".into(),
        manufacturer_info: "emulated".into(),
        serial_number: "SF-VIS-0001".into(),
        user_defined_name: "left".into(),
    };
    EmulatedDevice::new(&id, XML.to_vec(), FileType::UncompressedXml).unwrap()
}

fn client(d: EmulatedDevice) -> ControlClient<EmulatedDevice> {
    ControlClient::new(d, Duration::from_millis(100))
}

#[test]
fn reads_abrm_serial_number_through_the_seam() {
    let mut c = client(device());
    let mut serial = [0u8; 64];
    c.read_mem(abrm::SERIAL_NUMBER.offset, &mut serial).unwrap();
    assert_eq!(decode_string(&serial, "Serial_Number").unwrap(), "SF-VIS-0001");
    assert_eq!(c.counters.commands, 1);
}

#[test]
fn bootstrap_to_the_genicam_file() {
    let mut c = client(device());
    let sbrm_addr = c.read_u64(abrm::SBRM_ADDRESS.offset).unwrap();
    let max_cmd = c
        .read_u32(sbrm_addr + sbrm::MAXIMUM_COMMAND_TRANSFER_LENGTH.offset)
        .unwrap();
    let max_ack = c
        .read_u32(sbrm_addr + sbrm::MAXIMUM_ACKNOWLEDGE_TRANSFER_LENGTH.offset)
        .unwrap();
    assert_eq!(
        (max_cmd, max_ack),
        (layout::MAX_TRANSFER_LENGTH, layout::MAX_TRANSFER_LENGTH)
    );
    c.set_limits(max_cmd, max_ack);
    let table_addr = c.read_u64(abrm::MANIFEST_TABLE_ADDRESS.offset).unwrap();
    let mut head = [0u8; 8];
    c.read_mem(table_addr, &mut head).unwrap();
    let mut table = vec![0u8; manifest::table_len(manifest::decode_entry_count(&head).unwrap()).unwrap()];
    c.read_mem(table_addr, &mut table).unwrap();
    let entries = manifest::decode_table(&table).unwrap();
    assert_eq!(entries[0].file_type().unwrap(), FileType::UncompressedXml);
    let mut xml = vec![0u8; entries[0].size as usize];
    c.read_mem(entries[0].address, &mut xml).unwrap();
    assert_eq!(xml, XML);
    // Whole ABRM in one read: split into chunks of at most max_ack - 12 bytes.
    let mut whole = vec![0u8; layout::ABRM_LEN];
    c.read_mem(0, &mut whole).unwrap();
    assert_eq!(&whole[0x144..0x14F], b"SF-VIS-0001");
}

#[test]
fn pending_acks_busy_and_write_protect() {
    let mut d = device();
    d.faults.pending_acks = 2;
    d.faults.pending_timeout_ms = 700;
    let mut c = client(d);
    c.write_mem(abrm::USER_DEFINED_NAME.offset, b"right\0").unwrap();
    let mut name = [0u8; 64];
    c.read_mem(abrm::USER_DEFINED_NAME.offset, &mut name).unwrap();
    assert_eq!(decode_string(&name, "User_Defined_Name").unwrap(), "right");
    assert_eq!(c.counters.pending_acks, 4);

    c.transport_mut().faults.next_status = Some(Status::BUSY);
    let e = c.write_u32(abrm::TIMESTAMP_LATCH.offset, 1).unwrap_err();
    assert_eq!(
        e,
        ControlError::Status {
            status: Status::BUSY,
            address: abrm::TIMESTAMP_LATCH.offset
        }
    );
    c.write_u32(abrm::TIMESTAMP_LATCH.offset, 1).unwrap();

    let e = c.write_mem(abrm::SERIAL_NUMBER.offset, b"evil").unwrap_err();
    assert!(matches!(
        e,
        ControlError::Status {
            status: Status::WRITE_PROTECT,
            ..
        }
    ));
    let e = c.read_u32(0xDEAD_0000).unwrap_err();
    assert!(matches!(
        e,
        ControlError::Status {
            status: Status::INVALID_ADDRESS,
            ..
        }
    ));
}

#[test]
fn disconnect_and_malformed_commands() {
    let mut d = device();
    d.control_out(b"not gencp", Duration::ZERO).unwrap();
    assert_eq!(d.counters.malformed_commands, 1);
    assert_eq!(
        d.control_in(&mut [0u8; 64], Duration::ZERO),
        Err(TransportError::Timeout {
            endpoint: Endpoint::ControlIn
        })
    );
    let mut c = client(d);
    c.transport_mut().faults.disconnected = true;
    assert_eq!(
        c.read_u32(0).unwrap_err(),
        ControlError::Transport(TransportError::Disconnected)
    );
}

#[test]
fn stream_queue_reuses_buffers_and_reports_overflow_and_stall() {
    let mut d = device();
    let leader = Leader {
        block_id: 1,
        payload: LeaderPayload::Chunk { timestamp: 5 },
    };
    let mut lb = vec![0u8; leader.encoded_len()];
    leader.encode_into(&mut lb).unwrap();
    d.push_stream_transfer(lb);
    d.push_stream_transfer(vec![0xAB; 100]); // longer than the 64-byte buffer below
    let trailer = Trailer {
        block_id: 1,
        status: Status::SUCCESS,
        valid_payload_size: 64,
        size_y: None,
        chunk_layout_id: Some(0),
    };
    let mut tb = vec![0u8; trailer.encoded_len()];
    trailer.encode_into(&mut tb).unwrap();
    d.push_stream_transfer(tb);

    for _ in 0..3 {
        d.stream_submit(vec![0u8; 64]).unwrap();
    }
    let c = d.stream_reap(Duration::ZERO).unwrap();
    assert!(c.result.is_ok());
    assert_eq!(Leader::decode(&c.buffer[..c.len]).unwrap(), leader);
    let c = d.stream_reap(Duration::ZERO).unwrap();
    assert_eq!(
        c.result,
        Err(TransportError::Overflow {
            endpoint: Endpoint::StreamIn,
            capacity: 64
        })
    );
    let recycled = c.buffer;
    assert_eq!(recycled.len(), 64);
    d.faults.stream_stalled = true;
    let c = d.stream_reap(Duration::ZERO).unwrap();
    assert_eq!(
        c.result,
        Err(TransportError::Stall {
            endpoint: Endpoint::StreamIn
        })
    );
    d.clear_halt(Endpoint::StreamIn).unwrap();
    d.stream_submit(recycled).unwrap();
    let c = d.stream_reap(Duration::ZERO).unwrap();
    assert_eq!(
        Trailer::decode(&c.buffer[..c.len], payload_type::CHUNK).unwrap(),
        trailer
    );
    assert_eq!(
        d.stream_reap(Duration::ZERO).unwrap_err(),
        TransportError::NothingQueued {
            endpoint: Endpoint::StreamIn
        }
    );
    d.stream_submit(vec![0; 8]).unwrap();
    assert_eq!(
        d.stream_reap(Duration::ZERO).unwrap_err(),
        TransportError::Timeout {
            endpoint: Endpoint::StreamIn
        }
    );
    assert_eq!(d.stream_cancel_all().len(), 1);
}

#[test]
fn random_control_faults_are_counted_and_busy_is_retried() {
    let mut d = device();
    d.faults.pending_timeout_ms = 50;
    d.faults.random = Some(specfuse_u3v::emulator::RandomControlFaults {
        state: 12345,
        busy_ppm: 100_000,
        pending_ack_ppm: 200_000,
        invalid_address_ppm: 0,
    });
    let mut c = client(d);
    // Without retries a BUSY comes back to the caller; with them, every read succeeds.
    let mut busy_seen = 0;
    for _ in 0..100 {
        match c.read_u32(abrm::GENCP_VERSION.offset) {
            Ok(_) => {}
            Err(ControlError::Status { status, .. }) if status == Status::BUSY => busy_seen += 1,
            Err(e) => panic!("{e}"),
        }
    }
    assert!(busy_seen > 0);
    c.set_busy_retries(16);
    for _ in 0..300 {
        c.read_u32(abrm::GENCP_VERSION.offset).unwrap();
    }
    let e = c.transport_mut().counters;
    assert!(e.injected_busy > busy_seen && e.injected_pending_acks > 0, "{e:?}");
    assert_eq!(c.counters.busy_retries + busy_seen, e.injected_busy);
    assert_eq!(c.counters.pending_acks, e.injected_pending_acks);
    assert_eq!(c.counters.commands, e.commands);
}

#[test]
fn injected_invalid_address_is_retried_then_reported() {
    let mut d = device();
    d.faults.random = Some(specfuse_u3v::emulator::RandomControlFaults {
        state: 777,
        busy_ppm: 0,
        pending_ack_ppm: 0,
        invalid_address_ppm: 150_000,
    });
    let mut c = client(d);
    let mut seen = 0;
    for _ in 0..100 {
        match c.read_u32(abrm::GENCP_VERSION.offset) {
            Ok(_) => {}
            Err(ControlError::Status { status, .. }) if status == Status::INVALID_ADDRESS => seen += 1,
            Err(e) => panic!("{e}"),
        }
    }
    assert!(seen > 0, "without retries the status reaches the caller");
    c.set_invalid_address_retries(8);
    for _ in 0..300 {
        c.read_u32(abrm::GENCP_VERSION.offset).unwrap();
    }
    let e = c.transport_mut().counters;
    assert_eq!(c.counters.invalid_address_retries + seen, e.injected_invalid_address);
    // A register the device really lacks still fails, after the retries.
    let err = c.read_u32(0x7FFF_0000).unwrap_err();
    assert!(
        matches!(err, ControlError::Status { status, .. } if status == Status::INVALID_ADDRESS),
        "{err}"
    );
}
