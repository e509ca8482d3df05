//! The emulated device served over USB/IP on 127.0.0.1 and read back through the USB/IP client
//! transport: enumeration, GenCP bootstrap to the GenICam file, queued stream transfers, stall and
//! clear-halt, unlink, disconnect.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use specfuse_u3v::emulator::{DeviceIdentity, EmulatedDevice};
use specfuse_u3v::gencp::Status;
use specfuse_u3v::manifest::{self, FileType};
use specfuse_u3v::pfnc::PixelFormat;
use specfuse_u3v::registers::{abrm, decode_string, sbrm};
use specfuse_u3v::stream::{payload_type, ImageInfo, Leader, LeaderPayload, Trailer};
use specfuse_u3v::transport::{ControlClient, ControlError, Endpoint, Transport, TransportError};
use specfuse_u3v::usbip_client::{list_devices, u3v_devices, UsbipError, UsbipTransport};
use specfuse_u3v::usbip_server::{ServedDevice, ServerHandle, UsbipServer};

fn xml() -> Vec<u8> {
    let mut x = b"<RegisterDescription ModelName=\"SF-VIS\">".to_vec();
    for i in 0..200 {
        x.extend_from_slice(format!("<Integer Name=\"F{i}\"/>").as_bytes());
    }
    x.extend_from_slice(b"</RegisterDescription>");
    x
}

fn serve() -> (Arc<Mutex<EmulatedDevice>>, ServerHandle) {
    let id = DeviceIdentity {
        manufacturer_name: "specfuse".into(),
        model_name: "SF-VIS".into(),
        family_name: "xiSpec-like".into(),
        device_version: "1.0".into(),
        manufacturer_info: "emulated".into(),
        serial_number: "SF-VIS-0001".into(),
        user_defined_name: "left".into(),
    };
    let dev = Arc::new(Mutex::new(
        EmulatedDevice::new(&id, xml(), FileType::UncompressedXml).unwrap(),
    ));
    let server = UsbipServer::bind("127.0.0.1:0", vec![ServedDevice::new("1-1", 1, 2, Arc::clone(&dev))])
        .unwrap()
        .spawn()
        .unwrap();
    (dev, server)
}

const T: Duration = Duration::from_secs(2);

#[test]
fn enumerate_bootstrap_and_read_the_genicam_file() {
    let (_dev, server) = serve();
    let list = list_devices(server.addr).unwrap();
    assert_eq!(list.len(), 1);
    assert_eq!(u3v_devices(&list).len(), 1, "found by class codes");
    assert_eq!(list[0].device.busid, "1-1");
    assert_eq!(
        list[0].interfaces.iter().map(|i| i.protocol).collect::<Vec<_>>(),
        [0, 2]
    );

    match UsbipTransport::import(server.addr, "9-9") {
        Err(UsbipError::Refused { status, .. }) => assert_ne!(status, 0),
        other => panic!("unknown bus id imported: {:?}", other.err()),
    }

    let t = UsbipTransport::import(server.addr, "1-1").unwrap();
    let d = t.device();
    assert_eq!(d.serial_number, "SF-VIS-0001");
    assert_eq!(
        (d.endpoints.control_out, d.endpoints.control_in, d.endpoints.stream_in),
        (0x01, 0x81, Some(0x82))
    );
    let did = d
        .endpoints
        .device_info
        .expect("Device Info Descriptor after the control interface");
    assert_eq!(did.i_serial_number, 3);
    // A second import of a device in use is refused.
    assert!(matches!(
        UsbipTransport::import(server.addr, "1-1"),
        Err(UsbipError::Refused { .. })
    ));

    let mut c = ControlClient::new(t, Duration::from_millis(500));
    let mut serial = [0u8; 64];
    c.read_mem(abrm::SERIAL_NUMBER.offset, &mut serial).unwrap();
    assert_eq!(decode_string(&serial, "Serial_Number").unwrap(), "SF-VIS-0001");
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
    let mut file = vec![0u8; entries[0].size as usize];
    assert!(file.len() > 2 * 1024, "several READMEMs");
    c.read_mem(entries[0].address, &mut file).unwrap();
    assert_eq!(file, xml());
    // Write protection answers through USB/IP too.
    assert!(matches!(
        c.write_u32(abrm::SERIAL_NUMBER.offset, 0),
        Err(ControlError::Status {
            status: Status::WRITE_PROTECT,
            ..
        })
    ));
}

fn block(block_id: u64) -> Vec<Vec<u8>> {
    let leader = Leader {
        block_id,
        payload: LeaderPayload::Image(ImageInfo {
            timestamp: 1000 * block_id,
            pixel_format: PixelFormat::MONO16,
            size_x: 32,
            size_y: 32,
            offset_x: 0,
            offset_y: 0,
            padding_x: 0,
        }),
    };
    let mut lb = vec![0u8; leader.encoded_len()];
    leader.encode_into(&mut lb).unwrap();
    let payload: Vec<u8> = (0..2048u32).map(|i| (i * 7 + block_id as u32) as u8).collect();
    let trailer = Trailer {
        block_id,
        status: Status::SUCCESS,
        valid_payload_size: 2048,
        size_y: Some(32),
        chunk_layout_id: None,
    };
    let mut tb = vec![0u8; trailer.encoded_len()];
    trailer.encode_into(&mut tb).unwrap();
    vec![lb, payload[..1024].to_vec(), payload[1024..].to_vec(), tb]
}

#[test]
fn queued_stream_stall_clear_halt_unlink_and_disconnect() {
    let (dev, server) = serve();
    let mut t = UsbipTransport::import(server.addr, "1-1").unwrap();

    // Four transfers queued before the device has data; the producer pushes a block later.
    for _ in 0..4 {
        t.stream_submit(vec![0u8; 1024]).unwrap();
    }
    assert_eq!(t.stream_queued(), 4);
    assert!(matches!(
        t.stream_reap(Duration::from_millis(50)),
        Err(TransportError::Timeout {
            endpoint: Endpoint::StreamIn
        })
    ));
    assert_eq!(t.stream_queued(), 4, "a timed-out reap stays queued");
    let producer = {
        let dev = Arc::clone(&dev);
        std::thread::spawn(move || {
            for b in 1..=3u64 {
                std::thread::sleep(Duration::from_millis(20));
                for x in block(b) {
                    dev.lock().unwrap().push_stream_transfer(x);
                }
            }
        })
    };
    for b in 1..=3u64 {
        let want = block(b);
        for (k, w) in want.iter().enumerate() {
            let c = t.stream_reap(T).unwrap();
            assert!(c.result.is_ok());
            assert_eq!(&c.buffer[..c.len], &w[..], "block {b} transfer {k}");
            if k == 0 {
                assert_eq!(Leader::decode(&c.buffer[..c.len]).unwrap().block_id, b);
            }
            if k == 3 {
                let tr = Trailer::decode(&c.buffer[..c.len], payload_type::IMAGE).unwrap();
                assert_eq!((tr.block_id, tr.valid_payload_size), (b, 2048));
            }
            t.stream_submit(c.buffer).unwrap(); // the pool goes round
        }
    }
    producer.join().unwrap();
    assert_eq!(t.stream_queued(), 4);

    // Stall: queued transfers fail with -EPIPE until CLEAR_FEATURE(ENDPOINT_HALT).
    dev.lock().unwrap().faults.stream_stalled = true;
    let c = t.stream_reap(T).unwrap();
    assert_eq!(
        c.result,
        Err(TransportError::Stall {
            endpoint: Endpoint::StreamIn
        })
    );
    assert_eq!(c.buffer.len(), 1024, "the buffer comes back");
    t.clear_halt(Endpoint::StreamIn).unwrap();
    assert!(!dev.lock().unwrap().faults.stream_stalled);
    // The other three failed with the stall as well (a halted endpoint fails everything queued).
    for _ in 0..3 {
        assert!(matches!(
            t.stream_reap(T).unwrap().result,
            Err(TransportError::Stall { .. })
        ));
    }
    for x in block(4) {
        dev.lock().unwrap().push_stream_transfer(x);
    }
    t.stream_submit(c.buffer).unwrap();
    let c = t.stream_reap(T).unwrap();
    assert!(c.result.is_ok());
    assert_eq!(Leader::decode(&c.buffer[..c.len]).unwrap().block_id, 4);

    // Overflow: a 64-byte buffer for the 1024-byte payload transfer.
    t.stream_submit(vec![0u8; 64]).unwrap();
    let c = t.stream_reap(T).unwrap();
    assert_eq!(
        c.result,
        Err(TransportError::Overflow {
            endpoint: Endpoint::StreamIn,
            capacity: 64
        })
    );

    // Cancel: unlinked buffers come back, and the server forgets them.
    t.stream_submit(vec![0u8; 1024]).unwrap();
    t.stream_submit(vec![0u8; 512]).unwrap();
    std::thread::sleep(Duration::from_millis(20));
    // Drain what the device still had (payload 2 and the trailer of block 4) with the first one.
    let c = t.stream_reap(T).unwrap();
    assert_eq!(c.len, 1024);
    let c = t.stream_reap(T).unwrap();
    assert!(c.result.is_ok());
    t.stream_submit(vec![0u8; 1024]).unwrap();
    t.stream_submit(vec![0u8; 512]).unwrap();
    let back = t.stream_cancel_all();
    assert_eq!(back.iter().map(Vec::len).collect::<Vec<_>>(), [1024, 512]);
    assert_eq!(t.stream_queued(), 0);
    assert!(matches!(t.stream_reap(T), Err(TransportError::NothingQueued { .. })));
    dev.lock().unwrap().push_stream_transfer(vec![5; 10]);
    t.stream_submit(vec![0u8; 64]).unwrap();
    let c = t.stream_reap(T).unwrap();
    assert_eq!(&c.buffer[..c.len], &[5; 10]);

    // Unplug: the server drops the link, the client reports Disconnected.
    dev.lock().unwrap().faults.disconnected = true;
    let mut c = ControlClient::new(t, Duration::from_millis(500));
    assert!(matches!(
        c.read_u32(abrm::GENCP_VERSION.offset),
        Err(ControlError::Transport(TransportError::Disconnected))
    ));
    drop(c);
    // Plugged back in: the same serial imports again.
    dev.lock().unwrap().faults.disconnected = false;
    std::thread::sleep(Duration::from_millis(50));
    let t = UsbipTransport::import(server.addr, "1-1").unwrap();
    assert_eq!(t.device().serial_number, "SF-VIS-0001");
}

/// An unplug loses only what was in flight: every answer the server wrote before it reaches the
/// host, also when the host reads late (its receive window full, the answers still queued on the
/// server) and its submissions still arrive while the server closes. Raw USB/IP on a socket, so the
/// test controls when the host reads.
#[test]
fn answers_written_before_an_unplug_reach_a_host_that_reads_late() {
    use specfuse_u3v::usbip::{self, Body, Direction, Header, HEADER_LEN, OP_HEADER_LEN, USB_DEVICE_LEN};
    use std::io::{Read, Write};
    use std::net::{Shutdown, TcpStream};
    use std::sync::atomic::{AtomicBool, Ordering};

    let (dev, server) = serve();
    let mut conn = TcpStream::connect(server.addr).unwrap();
    conn.write_all(&usbip::encode_req_import("1-1").unwrap()).unwrap();
    let mut rep = vec![0u8; OP_HEADER_LEN + USB_DEVICE_LEN];
    conn.read_exact(&mut rep).unwrap();
    let devid = usbip::decode_rep_import(&rep).unwrap().unwrap().devid();

    // 48 transfers of 256 KiB (12 MiB: more than both sockets buffer), numbered by their bytes.
    const N: usize = 48;
    const LEN: usize = 256 << 10;
    for k in 0..N {
        dev.lock().unwrap().push_stream_transfer(vec![k as u8 + 1; LEN]);
    }
    let submit = move |seq: u32| Header::submit(seq, devid, Direction::In, 2, LEN as u32, [0; 8]).encode();
    let mut burst = Vec::new();
    for seq in 1..=N as u32 {
        burst.extend_from_slice(&submit(seq));
    }
    conn.write_all(&burst).unwrap();
    // The server answers what fits into the sockets, then waits for the host to read.
    let t0 = std::time::Instant::now();
    while dev.lock().unwrap().stream_transfers_pending() > N - 8 {
        assert!(t0.elapsed() < T, "the server took no transfers");
        std::thread::sleep(Duration::from_millis(5));
    }
    std::thread::sleep(Duration::from_millis(100));
    let answered_before = N - dev.lock().unwrap().stream_transfers_pending();
    dev.lock().unwrap().faults.disconnected = true;

    // The host goes on submitting (it has not seen the unplug yet) while it reads.
    let done = Arc::new(AtomicBool::new(false));
    let sender = {
        let mut w = conn.try_clone().unwrap();
        let done = Arc::clone(&done);
        std::thread::spawn(move || {
            let mut seq = N as u32 + 1;
            while !done.load(Ordering::SeqCst) {
                if w.write_all(&submit(seq)).is_err() {
                    return;
                }
                seq += 1;
                std::thread::sleep(Duration::from_micros(200));
            }
        })
    };
    let mut got = Vec::new();
    let end = loop {
        let mut h = [0u8; HEADER_LEN];
        if let Err(e) = conn.read_exact(&mut h) {
            break e;
        }
        let header = Header::decode(&h).unwrap();
        let Body::RetSubmit {
            status, actual_length, ..
        } = header.body
        else {
            panic!("{header:?}")
        };
        assert_eq!((status, actual_length as usize), (0, LEN), "seqnum {}", header.seqnum);
        let mut data = vec![0u8; LEN];
        conn.read_exact(&mut data)
            .unwrap_or_else(|e| panic!("payload of seqnum {}: {e}", header.seqnum));
        assert!(
            data.iter().all(|&b| b == got.len() as u8 + 1),
            "seqnum {}",
            header.seqnum
        );
        got.push(header.seqnum);
    };
    done.store(true, Ordering::SeqCst);
    let _ = conn.shutdown(Shutdown::Both);
    sender.join().unwrap();
    assert_eq!(
        end.kind(),
        std::io::ErrorKind::UnexpectedEof,
        "the link should end after the last answer, not reset ({end}); answers read: {}",
        got.len()
    );
    assert!(
        got.len() >= answered_before,
        "{} answers read, {answered_before} taken before the unplug",
        got.len()
    );
    assert_eq!(got, (1..=got.len() as u32).collect::<Vec<_>>());
}
