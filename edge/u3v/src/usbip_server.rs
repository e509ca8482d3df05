//! A USB/IP server exporting [`EmulatedDevice`]s, so an emulated camera can run as its own process
//! and be reached by [`UsbipTransport`](crate::usbip_client::UsbipTransport) (or, where vhci-hcd
//! exists, by the kernel's `usbip attach`).
//!
//! Each connection answers one OP_REQ_DEVLIST, or one OP_REQ_IMPORT and then URBs until the client
//! closes. The device is shared (`Arc<Mutex<EmulatedDevice>>`), so a producer (hil-sim) can push
//! stream transfers and flip faults while a client is attached. URBs:
//!
//! - ep 0: the standard requests a host sends while enumerating (GET_DESCRIPTOR device,
//!   configuration, string, BOS; SET_CONFIGURATION; SET_INTERFACE; GET_STATUS; GET_CONFIGURATION) and
//!   CLEAR_FEATURE(ENDPOINT_HALT), which clears the emulator's halt on that endpoint; anything else
//!   stalls (-EPIPE).
//! - ep 1 out: one GenCP command per URB into [`Transport::control_out`].
//! - ep 1 in / ep 2 in: queued; completed in order as the emulator has an acknowledge / a stream
//!   transfer (a real device NAKs until then). A halted stream endpoint fails them with -EPIPE.
//! - CMD_UNLINK: a queued URB is dropped and answered -ECONNRESET; an already answered one 0.
//!
//! `faults.disconnected` on the device closes the connection (the host sees an unplug). As on a bus,
//! an unplug loses only the URBs in flight: the answers already written reach the host (the server
//! half-closes and reads on until the host closes, so the close never resets the connection).

use std::collections::VecDeque;
use std::io::{self, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream, ToSocketAddrs};
use std::string::{String, ToString};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};
use std::vec;
use std::vec::Vec;

use crate::descriptors::{
    self, descriptor_type, endpoint, request, DeviceDescriptor, FEATURE_ENDPOINT_HALT, LANGID_EN_US,
};
use crate::emulator::EmulatedDevice;
use crate::registers::{abrm, decode_string, Register};
use crate::transport::{Endpoint, Transport, TransportError};
use crate::usb::{DeviceInfoDescriptor, SpeedSupport, Version};
use crate::usbip::{
    self, errno, op, op_status, Body, Direction, ExportedDevice, Header, OpHeader, SetupPacket, UsbDevice,
    UsbInterface, HEADER_LEN, OP_HEADER_LEN,
};

/// Largest transfer buffer the server accepts in one CMD_SUBMIT.
pub const MAX_URB_BUFFER: usize = 64 << 20;

/// How long a closing connection waits for the host to read the answers already written and close its
/// end (it does so at once on reading the end; this bounds a host that hangs).
const LINGER: Duration = Duration::from_secs(3);

/// Vendor / product ids of the emulated cameras (a test id pair; no real vendor is claimed).
pub const EMULATED_VENDOR_ID: u16 = 0x1209;
pub const EMULATED_PRODUCT_ID: u16 = 0x5533;

/// One exported device: its USB identity and the emulator behind it.
pub struct ServedDevice {
    pub busid: String,
    pub busnum: u32,
    pub devnum: u32,
    pub device_descriptor: DeviceDescriptor,
    pub configuration: Vec<u8>,
    /// String descriptors 1.. (index 1 at position 0).
    pub strings: Vec<String>,
    pub device: Arc<Mutex<EmulatedDevice>>,
    in_use: AtomicBool,
}

fn abrm_string(d: &EmulatedDevice, r: Register) -> String {
    d.registers
        .read(r.offset, r.len as usize)
        .ok()
        .and_then(|b| decode_string(b, r.name).ok().map(String::from))
        .unwrap_or_default()
}

impl ServedDevice {
    /// Exports `device` as bus id `busid` (`busnum-devnum` by convention). The string descriptors
    /// (manufacturer, model, serial, GUID, family) come from the device's ABRM, so enumeration by class
    /// codes and serial number agrees with the register map.
    pub fn new(busid: &str, busnum: u32, devnum: u32, device: Arc<Mutex<EmulatedDevice>>) -> Self {
        let strings = {
            let d = device.lock().unwrap_or_else(|e| e.into_inner());
            let serial = abrm_string(&d, abrm::SERIAL_NUMBER);
            vec![
                abrm_string(&d, abrm::MANUFACTURER_NAME),
                abrm_string(&d, abrm::MODEL_NAME),
                serial.clone(),
                alloc_guid(&serial),
                abrm_string(&d, abrm::FAMILY_NAME),
            ]
        };
        let did = DeviceInfoDescriptor {
            gencp_version: Version { major: 1, minor: 0 },
            u3v_version: Version { major: 1, minor: 0 },
            i_device_guid: 4,
            i_vendor_name: 1,
            i_model_name: 2,
            i_family_name: 5,
            i_device_version: 0,
            i_manufacturer_info: 0,
            i_serial_number: 3,
            i_user_defined_name: 0,
            speed_support: SpeedSupport(SpeedSupport::HIGH_SPEED | SpeedSupport::SUPER_SPEED),
        };
        Self {
            busid: busid.to_string(),
            busnum,
            devnum,
            device_descriptor: DeviceDescriptor::u3v(EMULATED_VENDOR_ID, EMULATED_PRODUCT_ID, 0x0100),
            configuration: descriptors::u3v_configuration(&did, 1024),
            strings,
            device,
            in_use: AtomicBool::new(false),
        }
    }

    /// The DEVLIST / IMPORT record.
    pub fn record(&self) -> UsbDevice {
        let d = &self.device_descriptor;
        UsbDevice {
            path: std::format!("/sys/devices/specfuse/usbip/{}", self.busid),
            busid: self.busid.clone(),
            busnum: self.busnum,
            devnum: self.devnum,
            speed: usbip::speed::SUPER,
            id_vendor: d.id_vendor,
            id_product: d.id_product,
            bcd_device: d.bcd_device,
            device_class: d.device_class,
            device_subclass: d.device_subclass,
            device_protocol: d.device_protocol,
            configuration_value: 0,
            num_configurations: d.num_configurations,
            num_interfaces: 2,
        }
    }

    fn interfaces(&self) -> Vec<UsbInterface> {
        [
            crate::usb::INTERFACE_PROTOCOL_CONTROL,
            crate::usb::INTERFACE_PROTOCOL_STREAMING,
        ]
        .iter()
        .map(|&protocol| UsbInterface {
            class: crate::usb::INTERFACE_CLASS_MISCELLANEOUS,
            subclass: crate::usb::INTERFACE_SUBCLASS_U3V,
            protocol,
        })
        .collect()
    }
}

/// A device GUID string derived from the serial (stable across restarts).
fn alloc_guid(serial: &str) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in serial.bytes() {
        h = (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3);
    }
    std::format!("{h:016X}")
}

/// A bound server; [`UsbipServer::spawn`] runs it on a thread.
pub struct UsbipServer {
    listener: TcpListener,
    devices: Arc<Vec<ServedDevice>>,
}

/// A running server: its address, and `stop` to end it.
pub struct ServerHandle {
    pub addr: SocketAddr,
    stop: Arc<AtomicBool>,
    join: Option<JoinHandle<()>>,
}

impl ServerHandle {
    /// Stops accepting and joins the accept thread (open connections end when their client closes).
    pub fn stop(mut self) {
        self.stop_inner();
    }

    fn stop_inner(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        // Wake the blocking accept.
        let _ = TcpStream::connect(self.addr);
        if let Some(j) = self.join.take() {
            let _ = j.join();
        }
    }
}

impl Drop for ServerHandle {
    fn drop(&mut self) {
        self.stop_inner();
    }
}

impl UsbipServer {
    pub fn bind(addr: impl ToSocketAddrs, devices: Vec<ServedDevice>) -> io::Result<Self> {
        Ok(Self {
            listener: TcpListener::bind(addr)?,
            devices: Arc::new(devices),
        })
    }

    pub fn local_addr(&self) -> io::Result<SocketAddr> {
        self.listener.local_addr()
    }

    /// Accepts connections until `stop`, one thread each.
    pub fn run(self, stop: &AtomicBool) {
        for conn in self.listener.incoming() {
            if stop.load(Ordering::SeqCst) {
                break;
            }
            let Ok(conn) = conn else { continue };
            let devices = Arc::clone(&self.devices);
            thread::spawn(move || {
                let _ = serve_connection(conn, &devices);
            });
        }
    }

    pub fn spawn(self) -> io::Result<ServerHandle> {
        let addr = self.local_addr()?;
        let stop = Arc::new(AtomicBool::new(false));
        let s = Arc::clone(&stop);
        let join = thread::spawn(move || self.run(&s));
        Ok(ServerHandle {
            addr,
            stop,
            join: Some(join),
        })
    }
}

fn bad(e: crate::Error) -> io::Error {
    io::Error::new(io::ErrorKind::InvalidData, e)
}

fn serve_connection(mut conn: TcpStream, devices: &[ServedDevice]) -> io::Result<()> {
    conn.set_nodelay(true)?;
    let mut h = [0u8; OP_HEADER_LEN];
    conn.read_exact(&mut h)?;
    let header = OpHeader::decode(&h).map_err(bad)?;
    match header.code {
        op::REQ_DEVLIST => {
            let list: Vec<ExportedDevice> = devices
                .iter()
                .map(|d| ExportedDevice {
                    device: d.record(),
                    interfaces: d.interfaces(),
                })
                .collect();
            conn.write_all(&usbip::encode_rep_devlist(&list).map_err(bad)?)?;
            Ok(())
        }
        op::REQ_IMPORT => {
            let mut req = [0u8; usbip::REQ_IMPORT_LEN];
            req[..OP_HEADER_LEN].copy_from_slice(&h);
            conn.read_exact(&mut req[OP_HEADER_LEN..])?;
            let busid = usbip::decode_req_import(&req).map_err(bad)?;
            let Some(dev) = devices.iter().find(|d| d.busid == busid) else {
                conn.write_all(&usbip::encode_rep_import(None, op_status::NODEV).map_err(bad)?)?;
                return Ok(());
            };
            if dev.in_use.swap(true, Ordering::SeqCst) {
                conn.write_all(&usbip::encode_rep_import(None, op_status::DEV_BUSY).map_err(bad)?)?;
                return Ok(());
            }
            let r = conn
                .write_all(&usbip::encode_rep_import(Some(&dev.record()), op_status::OK).map_err(bad)?)
                .and_then(|()| serve_urbs(conn, dev));
            dev.in_use.store(false, Ordering::SeqCst);
            r
        }
        _ => Ok(()),
    }
}

/// A CMD_SUBMIT or CMD_UNLINK as the reader thread hands it over.
struct Incoming {
    header: Header,
    data: Vec<u8>,
}

fn read_urbs(mut conn: TcpStream, tx: mpsc::Sender<Incoming>) {
    loop {
        let mut h = [0u8; HEADER_LEN];
        if conn.read_exact(&mut h).is_err() {
            return;
        }
        let Ok(header) = Header::decode(&h) else { return };
        if !matches!(header.body, Body::CmdSubmit { .. } | Body::CmdUnlink { .. }) {
            return;
        }
        let Ok((n, m)) = header.payload_len(Direction::Out, MAX_URB_BUFFER) else {
            return;
        };
        let mut data = vec![0u8; n + m];
        if conn.read_exact(&mut data).is_err() {
            return;
        }
        data.truncate(n);
        if tx.send(Incoming { header, data }).is_err() {
            return;
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct Queued {
    seqnum: u32,
    len: usize,
}

struct Session<'a> {
    conn: TcpStream,
    dev: &'a ServedDevice,
    control_in: VecDeque<Queued>,
    stream_in: VecDeque<Queued>,
    ack_buf: Vec<u8>,
}

/// Why the URB loop ends.
enum End {
    Io(io::Error),
    Unplugged,
}

impl From<io::Error> for End {
    fn from(e: io::Error) -> Self {
        End::Io(e)
    }
}

fn serve_urbs(conn: TcpStream, dev: &ServedDevice) -> io::Result<()> {
    let (tx, rx) = mpsc::channel();
    let reader = conn.try_clone()?;
    let reader = thread::spawn(move || read_urbs(reader, tx));
    let mut s = Session {
        conn,
        dev,
        control_in: VecDeque::new(),
        stream_in: VecDeque::new(),
        ack_buf: vec![0u8; 64 * 1024],
    };
    let r = s.run(&rx);
    // An unplug loses only what was in flight: the answers already written must reach the host. Closing
    // a socket with unread input resets the connection and discards what is still queued for sending
    // (a host that reads late, still submitting), so half-close and read on until the host closes its
    // end, which it does on reading the end of the answers (or LINGER passes).
    let _ = s.conn.shutdown(Shutdown::Write);
    let deadline = Instant::now() + LINGER;
    while let Some(left) = deadline.checked_duration_since(Instant::now()) {
        // What the host still submits is dropped; the reader ends when the host has closed.
        if let Err(RecvTimeoutError::Disconnected) = rx.recv_timeout(left) {
            break;
        }
    }
    // The reader ends when the socket closes.
    let _ = s.conn.shutdown(Shutdown::Both);
    drop(rx);
    let _ = reader.join();
    // Forget the URBs of this connection in the emulator.
    let _ = s.lock().stream_cancel_all();
    match r {
        Ok(()) | Err(End::Unplugged) => Ok(()),
        Err(End::Io(e)) => Err(e),
    }
}

fn status_of(e: &TransportError) -> i32 {
    match e {
        TransportError::Stall { .. } => -errno::EPIPE,
        TransportError::Overflow { .. } => -errno::EOVERFLOW,
        TransportError::Timeout { .. } => -errno::ETIMEDOUT,
        TransportError::Disconnected => -errno::ENODEV,
        TransportError::Failed { status, .. } => *status,
        _ => -errno::EPROTO,
    }
}

impl Session<'_> {
    fn lock(&self) -> std::sync::MutexGuard<'_, EmulatedDevice> {
        self.dev.device.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn run(&mut self, rx: &mpsc::Receiver<Incoming>) -> Result<(), End> {
        loop {
            let wait = if self.control_in.is_empty() && self.stream_in.is_empty() {
                Duration::from_millis(20)
            } else {
                Duration::from_micros(500)
            };
            // Requests are taken in the order the host sent them, each followed by what the device
            // can answer then (an URB queued on a halted endpoint fails before a later
            // CLEAR_FEATURE(ENDPOINT_HALT) is seen, as on a bus).
            match rx.recv_timeout(wait) {
                Ok(m) => self.handle(m)?,
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => return Ok(()),
            }
            self.progress()?;
            while let Ok(m) = rx.try_recv() {
                self.handle(m)?;
                self.progress()?;
            }
        }
    }

    fn ret(&mut self, seqnum: u32, status: i32, data: &[u8]) -> io::Result<()> {
        let h = Header::ret_submit(seqnum, status, data.len() as u32).encode();
        self.conn.write_all(&h)?;
        if !data.is_empty() {
            self.conn.write_all(data)?;
        }
        Ok(())
    }

    fn handle(&mut self, m: Incoming) -> Result<(), End> {
        if self.lock().faults.disconnected {
            return Err(End::Unplugged);
        }
        let h = m.header;
        match h.body {
            Body::CmdUnlink { unlink_seqnum } => {
                let status = self.unlink(unlink_seqnum);
                let r = Header {
                    seqnum: h.seqnum,
                    devid: 0,
                    direction: Direction::Out,
                    ep: 0,
                    body: Body::RetUnlink { status },
                };
                self.conn.write_all(&r.encode())?;
            }
            Body::CmdSubmit {
                transfer_buffer_length,
                setup,
                ..
            } => {
                let len = transfer_buffer_length as usize;
                match (h.ep, h.direction) {
                    (0, _) => {
                        let (status, data) = self.standard_request(SetupPacket::from_bytes(setup), &m.data);
                        let data = if h.direction == Direction::In {
                            &data[..data.len().min(len)]
                        } else {
                            &[]
                        };
                        self.ret(h.seqnum, status, data)?;
                    }
                    (1, Direction::Out) => {
                        let r = self.lock().control_out(&m.data, Duration::ZERO);
                        match r {
                            Ok(()) => {
                                let hdr = Header::ret_submit(h.seqnum, 0, m.data.len() as u32).encode();
                                self.conn.write_all(&hdr)?;
                            }
                            Err(TransportError::Disconnected) => return Err(End::Unplugged),
                            Err(e) => self.ret(h.seqnum, status_of(&e), &[])?,
                        }
                    }
                    (1, Direction::In) => self.control_in.push_back(Queued { seqnum: h.seqnum, len }),
                    (2, Direction::In) => {
                        let r = self.lock().stream_submit(vec![0u8; len]);
                        match r {
                            Ok(()) => self.stream_in.push_back(Queued { seqnum: h.seqnum, len }),
                            Err(TransportError::Disconnected) => return Err(End::Unplugged),
                            Err(e) => self.ret(h.seqnum, status_of(&e), &[])?,
                        }
                    }
                    _ => self.ret(h.seqnum, -errno::EPIPE, &[])?,
                }
            }
            _ => {}
        }
        Ok(())
    }

    fn unlink(&mut self, seqnum: u32) -> i32 {
        if let Some(i) = self.control_in.iter().position(|q| q.seqnum == seqnum) {
            self.control_in.remove(i);
            return -errno::ECONNRESET;
        }
        if let Some(i) = self.stream_in.iter().position(|q| q.seqnum == seqnum) {
            self.stream_in.remove(i);
            // The emulator queues buffers in the same order: drop the i-th, requeue the rest.
            let mut d = self.lock();
            let mut bufs = d.stream_cancel_all();
            if i < bufs.len() {
                bufs.remove(i);
            }
            for b in bufs {
                let _ = d.stream_submit(b);
            }
            return -errno::ECONNRESET;
        }
        0
    }

    /// Completes queued IN URBs the emulator can answer now, oldest first per endpoint.
    fn progress(&mut self) -> Result<(), End> {
        if self.lock().faults.disconnected {
            return Err(End::Unplugged);
        }
        while let Some(q) = self.control_in.front().copied() {
            let mut buf = std::mem::take(&mut self.ack_buf);
            if buf.len() < q.len {
                buf.resize(q.len, 0);
            }
            let r = self.lock().control_in(&mut buf[..q.len], Duration::ZERO);
            let out = match r {
                Ok(n) => self.ret(q.seqnum, 0, &buf[..n]),
                Err(TransportError::Timeout { .. }) => {
                    self.ack_buf = buf;
                    break;
                }
                Err(TransportError::Disconnected) => return Err(End::Unplugged),
                Err(e) => self.ret(q.seqnum, status_of(&e), &[]),
            };
            self.ack_buf = buf;
            self.control_in.pop_front();
            out?;
        }
        while let Some(q) = self.stream_in.front().copied() {
            let r = self.lock().stream_reap(Duration::ZERO);
            match r {
                Ok(c) => {
                    let status = match &c.result {
                        Ok(()) => 0,
                        Err(e) => status_of(e),
                    };
                    debug_assert_eq!(c.buffer.len(), q.len);
                    self.stream_in.pop_front();
                    self.ret(q.seqnum, status, &c.buffer[..c.len])?;
                }
                Err(TransportError::Disconnected) => return Err(End::Unplugged),
                Err(_) => break,
            }
        }
        Ok(())
    }

    /// Answers a standard request on ep 0: (status, IN data).
    fn standard_request(&mut self, s: SetupPacket, _out: &[u8]) -> (i32, Vec<u8>) {
        let stall = (-errno::EPIPE, Vec::new());
        match (s.request_type, s.request) {
            (0x80, request::GET_DESCRIPTOR) => {
                let (ty, index) = ((s.value >> 8) as u8, s.value as u8);
                match ty {
                    descriptor_type::DEVICE => (0, self.dev.device_descriptor.encode().to_vec()),
                    descriptor_type::CONFIGURATION if index == 0 => (0, self.dev.configuration.clone()),
                    descriptor_type::STRING if index == 0 => (0, descriptors::string_descriptor_zero().to_vec()),
                    descriptor_type::STRING if s.index == LANGID_EN_US || s.index == 0 => {
                        match self.dev.strings.get(index as usize - 1) {
                            Some(t) => (0, descriptors::string_descriptor(t)),
                            None => stall,
                        }
                    }
                    descriptor_type::BOS => (0, bos()),
                    _ => stall,
                }
            }
            (0x80, request::GET_STATUS) | (0x81, request::GET_STATUS) | (0x82, request::GET_STATUS) => (0, vec![0, 0]),
            (0x80, request::GET_CONFIGURATION) => (0, vec![1]),
            (0x00, request::SET_CONFIGURATION) | (0x01, request::SET_INTERFACE) => (0, Vec::new()),
            (0x02, request::CLEAR_FEATURE) if s.value == FEATURE_ENDPOINT_HALT => {
                let ep = match s.index as u8 {
                    endpoint::CONTROL_OUT => Endpoint::ControlOut,
                    endpoint::CONTROL_IN => Endpoint::ControlIn,
                    endpoint::STREAM_IN => Endpoint::StreamIn,
                    _ => return stall,
                };
                let r = self.lock().clear_halt(ep);
                match r {
                    Ok(()) => (0, Vec::new()),
                    Err(e) => (status_of(&e), Vec::new()),
                }
            }
            _ => stall,
        }
    }
}

/// A BOS descriptor with one SuperSpeed USB device capability (USB 3.x sec. 9.6.2), which a USB 3
/// host asks for while enumerating.
fn bos() -> Vec<u8> {
    let mut b = vec![5, descriptor_type::BOS, 15, 0, 1];
    // bLength, DEVICE CAPABILITY, SUPERSPEED_USB, bmAttributes, wSpeedsSupported (full|high|super),
    // bFunctionalitySupport (full), bU1DevExitLat, wU2DevExitLat.
    b.extend_from_slice(&[10, 0x10, 0x03, 0, 0x0E, 0, 1, 0, 0, 0]);
    b
}
