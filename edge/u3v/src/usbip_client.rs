//! A USB/IP client [`Transport`]: imports one device from a USB/IP server over TCP and moves the U3V
//! transfers as URBs (CMD_SUBMIT / RET_SUBMIT, CMD_UNLINK / RET_UNLINK).
//!
//! A reader thread parses the server's replies and reads each IN buffer straight into the buffer that
//! was submitted (stream buffers are moved in and handed back, so the stream runs on the caller's
//! pool). Stream transfers stay queued on the server, several in flight, and are reaped in submission
//! order. URB statuses map to [`TransportError`]: -EPIPE `Stall`, -EOVERFLOW `Overflow`, -ETIME /
//! -ETIMEDOUT `Timeout`, -ENODEV / -ESHUTDOWN `Disconnected`, anything else `Failed`; a closed
//! connection is `Disconnected`.

use std::collections::{HashMap, VecDeque};
use std::io::{self, Read, Write};
use std::net::{Shutdown, TcpStream, ToSocketAddrs};
use std::string::String;
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender};
use std::sync::{Arc, Mutex};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};
use std::vec;
use std::vec::Vec;

use crate::descriptors::{
    self, descriptor_type, request, request_type, DeviceDescriptor, U3vEndpoints, DEVICE_DESCRIPTOR_LEN,
    FEATURE_ENDPOINT_HALT, LANGID_EN_US,
};
use crate::transport::{Completion, Endpoint, Transport, TransportError};
use crate::usbip::{
    self, errno, Body, Direction, ExportedDevice, Header, SetupPacket, UsbDevice, HEADER_LEN, OP_HEADER_LEN,
    USB_DEVICE_LEN, USB_INTERFACE_LEN,
};

/// Largest IN transfer the client accepts from the server (a bound on garbage).
pub const MAX_URB_BUFFER: usize = 64 << 20;
/// How long enumeration requests, unlinks and clear-halt wait.
pub const SETUP_TIMEOUT: Duration = Duration::from_secs(2);

/// Why listing or importing failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum UsbipError {
    #[error("USB/IP connection: {0}")]
    Io(#[from] io::Error),
    #[error("USB/IP reply: {0}")]
    Wire(#[from] crate::Error),
    #[error("the server refused to import bus id {busid:?} (status {status})")]
    Refused { busid: String, status: u32 },
    #[error("device {busid:?} is not a USB3 Vision device: {why}")]
    NotU3v { busid: String, why: String },
    #[error("while enumerating: {0}")]
    Transport(#[from] TransportError),
}

fn read_devlist(s: &mut TcpStream) -> Result<Vec<ExportedDevice>, UsbipError> {
    let mut buf = vec![0u8; OP_HEADER_LEN + 4];
    s.read_exact(&mut buf)?;
    let n = u32::from_be_bytes([buf[8], buf[9], buf[10], buf[11]]);
    let h = usbip::OpHeader::decode(&buf)?;
    if h.code != usbip::op::REP_DEVLIST || h.status != usbip::op_status::OK {
        return Err(crate::Error::UnknownValue {
            what: "OP_REP_DEVLIST",
            field: if h.code != usbip::op::REP_DEVLIST {
                "code"
            } else {
                "status"
            },
            value: if h.code != usbip::op::REP_DEVLIST {
                h.code.into()
            } else {
                h.status.into()
            },
        }
        .into());
    }
    for _ in 0..n {
        let at = buf.len();
        buf.resize(at + USB_DEVICE_LEN, 0);
        s.read_exact(&mut buf[at..])?;
        let nif = buf[at + USB_DEVICE_LEN - 1] as usize;
        let at = buf.len();
        buf.resize(at + nif * USB_INTERFACE_LEN, 0);
        s.read_exact(&mut buf[at..])?;
    }
    Ok(usbip::decode_rep_devlist(&buf)?.0)
}

/// OP_REQ_DEVLIST: the devices a server exports.
pub fn list_devices(addr: impl ToSocketAddrs) -> Result<Vec<ExportedDevice>, UsbipError> {
    let mut s = TcpStream::connect(addr)?;
    s.set_read_timeout(Some(SETUP_TIMEOUT))?;
    s.write_all(&usbip::encode_req_devlist())?;
    read_devlist(&mut s)
}

/// The devices of a DEVLIST that are U3V devices by their class codes.
pub fn u3v_devices(list: &[ExportedDevice]) -> Vec<&ExportedDevice> {
    list.iter()
        .filter(|d| {
            crate::usb::is_u3v_device_class(
                d.device.device_class,
                d.device.device_subclass,
                d.device.device_protocol,
            ) || d
                .interfaces
                .iter()
                .any(|i| crate::usb::U3vInterface::classify(i.class, i.subclass, i.protocol).is_some())
        })
        .collect()
}

/// A URB the reader thread completes.
struct InFlight {
    direction: Direction,
    buffer: Vec<u8>,
}

enum Event {
    Submit {
        seqnum: u32,
        status: i32,
        len: usize,
        buffer: Vec<u8>,
    },
    Unlink {
        seqnum: u32,
        status: i32,
    },
}

struct Done {
    status: i32,
    len: usize,
    buffer: Vec<u8>,
}

enum Wait {
    Timeout,
    Disconnected,
}

type Shared = Arc<Mutex<HashMap<u32, InFlight>>>;

fn reader_loop(mut conn: TcpStream, shared: Shared, tx: Sender<Event>) {
    let fail = |conn: &TcpStream| {
        let _ = conn.shutdown(Shutdown::Both);
    };
    loop {
        let mut h = [0u8; HEADER_LEN];
        if conn.read_exact(&mut h).is_err() {
            return fail(&conn);
        }
        let Ok(header) = Header::decode(&h) else {
            return fail(&conn);
        };
        let event = match header.body {
            Body::RetSubmit { status, .. } => {
                let Some(mut f) = shared.lock().unwrap_or_else(|e| e.into_inner()).remove(&header.seqnum) else {
                    return fail(&conn);
                };
                let Ok((n, m)) = header.payload_len(f.direction, MAX_URB_BUFFER) else {
                    return fail(&conn);
                };
                if n > f.buffer.len() || conn.read_exact(&mut f.buffer[..n]).is_err() {
                    return fail(&conn);
                }
                if m > 0 && io::copy(&mut (&mut conn).take(m as u64), &mut io::sink()).ok() != Some(m as u64) {
                    return fail(&conn);
                }
                let len = match header.body {
                    Body::RetSubmit { actual_length, .. } if f.direction == Direction::Out => actual_length as usize,
                    _ => n,
                };
                Event::Submit {
                    seqnum: header.seqnum,
                    status,
                    len,
                    buffer: f.buffer,
                }
            }
            Body::RetUnlink { status } => Event::Unlink {
                seqnum: header.seqnum,
                status,
            },
            _ => return fail(&conn),
        };
        if tx.send(event).is_err() {
            return;
        }
    }
}

/// What enumeration found.
#[derive(Debug, Clone)]
pub struct ImportedDevice {
    pub record: UsbDevice,
    pub device_descriptor: DeviceDescriptor,
    pub endpoints: U3vEndpoints,
    /// iSerialNumber of the device descriptor (empty when it has none).
    pub serial_number: String,
}

/// The USB/IP [`Transport`].
pub struct UsbipTransport {
    conn: TcpStream,
    devid: u32,
    next_seqnum: u32,
    shared: Shared,
    events: Receiver<Event>,
    done: HashMap<u32, Done>,
    unlinked: HashMap<u32, i32>,
    stream: VecDeque<u32>,
    control_buf: Vec<u8>,
    reader: Option<JoinHandle<()>>,
    info: Option<ImportedDevice>,
    dead: bool,
}

fn map_status(status: i32, endpoint: Endpoint, capacity: usize) -> Result<(), TransportError> {
    match -status {
        0 => Ok(()),
        errno::EPIPE => Err(TransportError::Stall { endpoint }),
        errno::EOVERFLOW => Err(TransportError::Overflow { endpoint, capacity }),
        errno::ETIME | errno::ETIMEDOUT => Err(TransportError::Timeout { endpoint }),
        errno::ENODEV | errno::ESHUTDOWN => Err(TransportError::Disconnected),
        _ => Err(TransportError::Failed { endpoint, status }),
    }
}

impl UsbipTransport {
    /// Imports `busid`, enumerates it (device and configuration descriptors, serial string) and
    /// selects its configuration.
    pub fn import(addr: impl ToSocketAddrs, busid: &str) -> Result<Self, UsbipError> {
        let mut conn = TcpStream::connect(addr)?;
        conn.set_nodelay(true)?;
        conn.set_read_timeout(Some(SETUP_TIMEOUT))?;
        conn.write_all(&usbip::encode_req_import(busid)?)?;
        let mut rep = vec![0u8; OP_HEADER_LEN];
        conn.read_exact(&mut rep)?;
        if let Err(status) = usbip::decode_rep_import(&[&rep[..], &[0u8; USB_DEVICE_LEN]].concat())? {
            return Err(UsbipError::Refused {
                busid: busid.into(),
                status,
            });
        }
        rep.resize(OP_HEADER_LEN + USB_DEVICE_LEN, 0);
        conn.read_exact(&mut rep[OP_HEADER_LEN..])?;
        let record = usbip::decode_rep_import(&rep)?.map_err(|status| UsbipError::Refused {
            busid: busid.into(),
            status,
        })?;
        conn.set_read_timeout(None)?;
        let shared: Shared = Arc::default();
        let (tx, events) = mpsc::channel();
        let reader = {
            let (c, s) = (conn.try_clone()?, Arc::clone(&shared));
            thread::spawn(move || reader_loop(c, s, tx))
        };
        let mut t = Self {
            conn,
            devid: record.devid(),
            next_seqnum: 1,
            shared,
            events,
            done: HashMap::new(),
            unlinked: HashMap::new(),
            stream: VecDeque::new(),
            control_buf: vec![0u8; 64 * 1024],
            reader: Some(reader),
            info: None,
            dead: false,
        };
        let dd = t.control_read(request_type::IN_DEVICE, request::GET_DESCRIPTOR, 0x0100, 0, 18)?;
        let device_descriptor = DeviceDescriptor::decode(&dd[..dd.len().min(DEVICE_DESCRIPTOR_LEN)])?;
        let head = t.control_read(request_type::IN_DEVICE, request::GET_DESCRIPTOR, 0x0200, 0, 9)?;
        if head.len() < 4 {
            return Err(crate::Error::Truncated {
                what: "configuration descriptor",
                need: 9,
                got: head.len(),
            }
            .into());
        }
        let total = u16::from_le_bytes([head[2], head[3]]);
        let config = t.control_read(request_type::IN_DEVICE, request::GET_DESCRIPTOR, 0x0200, 0, total)?;
        let endpoints = U3vEndpoints::parse(&config).map_err(|e| UsbipError::NotU3v {
            busid: busid.into(),
            why: std::format!("{e}"),
        })?;
        let serial_number = match device_descriptor.i_serial_number {
            0 => String::new(),
            i => {
                let v = (u16::from(descriptor_type::STRING) << 8) | u16::from(i);
                let s = t.control_read(request_type::IN_DEVICE, request::GET_DESCRIPTOR, v, LANGID_EN_US, 255)?;
                descriptors::decode_string_descriptor(&s)?
            }
        };
        t.control_write(
            request_type::OUT_DEVICE,
            request::SET_CONFIGURATION,
            endpoints.configuration_value.into(),
            0,
            &[],
        )?;
        t.info = Some(ImportedDevice {
            record,
            device_descriptor,
            endpoints,
            serial_number,
        });
        Ok(t)
    }

    /// What enumeration found.
    pub fn device(&self) -> &ImportedDevice {
        self.info.as_ref().expect("set by import")
    }

    fn address(&self, endpoint: Endpoint) -> Result<u8, TransportError> {
        let e = &self.device().endpoints;
        match endpoint {
            Endpoint::ControlOut => Ok(e.control_out),
            Endpoint::ControlIn => Ok(e.control_in),
            Endpoint::StreamIn => e.stream_in.ok_or(TransportError::Stall { endpoint }),
            Endpoint::EventIn => Err(TransportError::Stall { endpoint }),
        }
    }

    fn submit(&mut self, address: u8, setup: [u8; 8], out: &[u8], buffer: Vec<u8>) -> Result<u32, TransportError> {
        if self.dead {
            return Err(TransportError::Disconnected);
        }
        let seqnum = self.next_seqnum;
        self.next_seqnum = self.next_seqnum.wrapping_add(1).max(1);
        let direction = if address & 0x80 != 0 {
            Direction::In
        } else {
            Direction::Out
        };
        let len = if direction == Direction::In {
            buffer.len()
        } else {
            out.len()
        };
        let h = Header::submit(
            seqnum,
            self.devid,
            direction,
            u32::from(address & 0x0F),
            len as u32,
            setup,
        );
        self.shared
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(seqnum, InFlight { direction, buffer });
        let mut msg = Vec::with_capacity(HEADER_LEN + out.len());
        msg.extend_from_slice(&h.encode());
        msg.extend_from_slice(out);
        if self.conn.write_all(&msg).is_err() {
            self.dead = true;
            return Err(TransportError::Disconnected);
        }
        Ok(seqnum)
    }

    fn pump(&mut self, deadline: Instant) -> Result<bool, Wait> {
        let left = deadline.saturating_duration_since(Instant::now());
        match self.events.recv_timeout(left) {
            Ok(Event::Submit {
                seqnum,
                status,
                len,
                buffer,
            }) => {
                self.done.insert(seqnum, Done { status, len, buffer });
                Ok(true)
            }
            Ok(Event::Unlink { seqnum, status }) => {
                self.unlinked.insert(seqnum, status);
                Ok(true)
            }
            Err(RecvTimeoutError::Timeout) => Err(Wait::Timeout),
            Err(RecvTimeoutError::Disconnected) => {
                self.dead = true;
                Err(Wait::Disconnected)
            }
        }
    }

    fn wait(&mut self, seqnum: u32, timeout: Duration) -> Result<Done, Wait> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(d) = self.done.remove(&seqnum) {
                return Ok(d);
            }
            self.pump(deadline)?;
        }
    }

    /// Unlinks `seqnum`; returns its buffer (whether it completed first or was unlinked) when the
    /// server answered in time.
    fn unlink(&mut self, seqnum: u32) -> Option<Vec<u8>> {
        if self.dead {
            return None;
        }
        let u = self.next_seqnum;
        self.next_seqnum = self.next_seqnum.wrapping_add(1).max(1);
        let h = Header {
            seqnum: u,
            devid: self.devid,
            direction: Direction::Out,
            ep: 0,
            body: Body::CmdUnlink { unlink_seqnum: seqnum },
        };
        if self.conn.write_all(&h.encode()).is_err() {
            self.dead = true;
            return None;
        }
        let deadline = Instant::now() + SETUP_TIMEOUT;
        loop {
            if let Some(status) = self.unlinked.remove(&u) {
                if let Some(d) = self.done.remove(&seqnum) {
                    return Some(d.buffer);
                }
                if status == -errno::ECONNRESET || status == -errno::ENOENT {
                    let f = self.shared.lock().unwrap_or_else(|e| e.into_inner()).remove(&seqnum);
                    return f.map(|f| f.buffer);
                }
                // Status 0: the RET_SUBMIT came first and is in `done` (or got lost with the link).
                return self.done.remove(&seqnum).map(|d| d.buffer);
            }
            if self.pump(deadline).is_err() {
                return None;
            }
        }
    }

    fn transfer(
        &mut self,
        endpoint: Endpoint,
        address: u8,
        setup: [u8; 8],
        out: &[u8],
        buffer: Vec<u8>,
        timeout: Duration,
    ) -> Result<Done, TransportError> {
        let seq = self.submit(address, setup, out, buffer)?;
        match self.wait(seq, timeout) {
            Ok(d) => Ok(d),
            Err(Wait::Disconnected) => Err(TransportError::Disconnected),
            Err(Wait::Timeout) => {
                if let Some(b) = self.unlink(seq) {
                    if endpoint == Endpoint::ControlIn {
                        self.control_buf = b;
                    }
                }
                Err(TransportError::Timeout { endpoint })
            }
        }
    }

    /// A control-IN request on ep 0; returns the data stage.
    pub fn control_read(
        &mut self,
        request_type: u8,
        request: u8,
        value: u16,
        index: u16,
        length: u16,
    ) -> Result<Vec<u8>, TransportError> {
        let setup = SetupPacket {
            request_type: request_type | 0x80,
            request,
            value,
            index,
            length,
        };
        let d = self.transfer(
            Endpoint::ControlIn,
            0x80,
            setup.to_bytes(),
            &[],
            vec![0u8; length.into()],
            SETUP_TIMEOUT,
        )?;
        map_status(d.status, Endpoint::ControlIn, length.into())?;
        let mut b = d.buffer;
        b.truncate(d.len);
        Ok(b)
    }

    /// A control-OUT request on ep 0 with `data` as the data stage.
    pub fn control_write(
        &mut self,
        request_type: u8,
        request: u8,
        value: u16,
        index: u16,
        data: &[u8],
    ) -> Result<(), TransportError> {
        let setup = SetupPacket {
            request_type: request_type & 0x7F,
            request,
            value,
            index,
            length: data.len() as u16,
        };
        let d = self.transfer(
            Endpoint::ControlOut,
            0x00,
            setup.to_bytes(),
            data,
            Vec::new(),
            SETUP_TIMEOUT,
        )?;
        map_status(d.status, Endpoint::ControlOut, data.len())
    }

    /// Number of stream transfers in flight.
    pub fn stream_queued(&self) -> usize {
        self.stream.len()
    }
}

impl Transport for UsbipTransport {
    fn control_out(&mut self, data: &[u8], timeout: Duration) -> Result<(), TransportError> {
        let a = self.address(Endpoint::ControlOut)?;
        let d = self.transfer(Endpoint::ControlOut, a, [0; 8], data, Vec::new(), timeout)?;
        map_status(d.status, Endpoint::ControlOut, data.len())
    }

    fn control_in(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize, TransportError> {
        let a = self.address(Endpoint::ControlIn)?;
        let mut b = std::mem::take(&mut self.control_buf);
        b.resize(buf.len(), 0);
        let d = self.transfer(Endpoint::ControlIn, a, [0; 8], &[], b, timeout)?;
        let r = map_status(d.status, Endpoint::ControlIn, buf.len());
        buf[..d.len].copy_from_slice(&d.buffer[..d.len]);
        self.control_buf = d.buffer;
        r.map(|()| d.len)
    }

    fn stream_submit(&mut self, buffer: Vec<u8>) -> Result<(), TransportError> {
        let a = self.address(Endpoint::StreamIn)?;
        let seq = self.submit(a, [0; 8], &[], buffer)?;
        self.stream.push_back(seq);
        Ok(())
    }

    fn stream_reap(&mut self, timeout: Duration) -> Result<Completion, TransportError> {
        let endpoint = Endpoint::StreamIn;
        let &seq = self.stream.front().ok_or(TransportError::NothingQueued { endpoint })?;
        match self.wait(seq, timeout) {
            Ok(d) => {
                self.stream.pop_front();
                let capacity = d.buffer.len();
                Ok(Completion {
                    result: map_status(d.status, endpoint, capacity),
                    len: d.len,
                    buffer: d.buffer,
                })
            }
            Err(Wait::Timeout) => Err(TransportError::Timeout { endpoint }),
            Err(Wait::Disconnected) => Err(TransportError::Disconnected),
        }
    }

    fn stream_cancel_all(&mut self) -> Vec<Vec<u8>> {
        let mut out = Vec::new();
        while let Some(seq) = self.stream.pop_front() {
            if let Some(d) = self.done.remove(&seq) {
                out.push(d.buffer);
            } else if let Some(b) = self.unlink(seq) {
                out.push(b);
            } else if let Some(f) = self.shared.lock().unwrap_or_else(|e| e.into_inner()).remove(&seq) {
                // The link is gone: the buffer never left this process.
                out.push(f.buffer);
            }
        }
        out
    }

    fn clear_halt(&mut self, endpoint: Endpoint) -> Result<(), TransportError> {
        let a = self.address(endpoint)?;
        self.control_write(
            request_type::OUT_ENDPOINT,
            request::CLEAR_FEATURE,
            FEATURE_ENDPOINT_HALT,
            a.into(),
            &[],
        )
    }
}

impl Drop for UsbipTransport {
    fn drop(&mut self) {
        let _ = self.conn.shutdown(Shutdown::Both);
        if let Some(r) = self.reader.take() {
            let _ = r.join();
        }
    }
}
