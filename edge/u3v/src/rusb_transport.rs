//! The real-camera [`Transport`]: a USB3 Vision device on this machine's USB bus, through libusb
//! (`rusb`, libusb built from source by its `vendored` feature).
//!
//! Enumeration ([`list_devices`]) opens its own `rusb::Context` (never rusb's global context, whose
//! initialisation panics where libusb cannot start, e.g. without `/dev/bus/usb`) and keeps the devices
//! that have a U3V control interface by class codes (`bInterfaceClass` 0xEF, `bInterfaceSubClass`
//! 0x05, `bInterfaceProtocol` 0x00; [`U3vInterface::classify`]). [`RusbTransport::open`] (bus and
//! address) or [`RusbTransport::open_serial`] claims the control and streaming interfaces and takes
//! their bulk endpoints from the interface descriptors ([`find_endpoints`], pure, over plain numbers).
//!
//! Control: one GenCP command is one `write_bulk` on the control bulk-out endpoint, one acknowledge
//! one `read_bulk` on the control bulk-in endpoint, each with the caller's timeout.
//!
//! Stream: libusb's asynchronous transfers would keep several URBs queued in the kernel at once, so
//! the host controller starts the next transfer the moment one ends (the lowest latency between
//! transfers). rusb has no safe API for them, and the libusb FFI needs `unsafe`, which the workspace
//! lints forbid. The documented alternative used here: a dedicated reader thread performs blocking
//! `read_bulk` calls into the submitted buffers, one after the other, in submission order. Buffers go
//! in through one bounded crossbeam channel and come back as [`Completion`]s through another, so the
//! caller keeps several transfers' worth of buffers cycling (queued, being filled, completed, not yet
//! reaped) and nothing is allocated per frame. One transfer is in the kernel at a time, so a device
//! that sends faster than the host restarts a read may NAK for a moment between transfers (the device
//! buffers that; U3V cameras have frame memory). A read waits at most [`STREAM_POLL`] before it looks
//! whether it was cancelled and is then restarted on the same buffer; bytes that arrived before that
//! timeout complete the buffer as a short transfer (the host's assembler resynchronises on it).
//! [`Transport::stream_cancel_all`] stops the thread's work and returns every buffer (queued, in the
//! read, completed but not reaped). A stall completes the transfer with `Stall` (later reads stall too
//! until [`Transport::clear_halt`], like the kernel's queue); an unplug completes every transfer with
//! `Disconnected`.
//!
//! Errors ([`map_error`]): `Timeout` -> `Timeout`, `Pipe` -> `Stall`, `Overflow` -> `Overflow`,
//! `NoDevice` -> `Disconnected`, anything else -> `Other` with libusb's message.
//!
//! Permissions: the user needs read/write access to `/dev/bus/usb/BBB/AAA` (a udev rule; see the
//! README's "Real cameras"). Reconnect after an unplug: re-enumerate and open the same serial number.

use std::format;
use std::string::{String, ToString};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::{self, JoinHandle};
use std::time::Duration;
use std::vec::Vec;

use crossbeam_channel::{bounded, Receiver, RecvTimeoutError, Sender, TrySendError};
use rusb::UsbContext;

use crate::descriptors::U3vEndpoints;
use crate::transport::{Completion, Endpoint, Transport, TransportError};
use crate::usb::{DeviceInfoDescriptor, U3vInterface, DESCRIPTOR_SUBTYPE_DEVICE_INFO, DESCRIPTOR_TYPE_U3V_INTERFACE};

/// Longest one blocking stream read waits before the reader thread looks for a cancel.
pub const STREAM_POLL: Duration = Duration::from_millis(250);
/// Most stream transfers queued at once (the channels are bounded, so sending never allocates).
pub const MAX_STREAM_QUEUE: usize = 256;
/// How long [`Transport::stream_cancel_all`] waits for the reader thread to hand the buffers back.
const CANCEL_WAIT: Duration = Duration::from_secs(5);
/// `bmAttributes` transfer type of a bulk endpoint.
const TRANSFER_TYPE_BULK: u8 = 0x02;

/// The error when libusb cannot start (no `/dev/bus/usb`, no permission to list it, ...).
pub fn usb_unavailable(e: rusb::Error) -> TransportError {
    TransportError::Other {
        message: format!(
            "USB is not available on this machine (libusb: {e}): no /dev/bus/usb? Use the simulator: \
             hil-sim serve --listen 127.0.0.1:3240 --scene tissue, then --source usbip://127.0.0.1:3240"
        ),
    }
}

/// Maps a libusb error on `endpoint` (a transfer into a `capacity`-byte buffer) to a [`TransportError`].
pub fn map_error(e: rusb::Error, endpoint: Endpoint, capacity: usize) -> TransportError {
    match e {
        rusb::Error::Timeout => TransportError::Timeout { endpoint },
        rusb::Error::Pipe => TransportError::Stall { endpoint },
        rusb::Error::Overflow => TransportError::Overflow { endpoint, capacity },
        rusb::Error::NoDevice => TransportError::Disconnected,
        e => TransportError::Other {
            message: format!("{endpoint:?}: libusb: {e}"),
        },
    }
}

fn open_error(e: rusb::Error, what: &str) -> TransportError {
    let hint = match e {
        rusb::Error::Access => {
            " (no read/write access to /dev/bus/usb: add a udev rule, see the README's \"Real cameras\")"
        }
        rusb::Error::Busy => " (another program, or another handle of this one, has claimed it)",
        _ => "",
    };
    TransportError::Other {
        message: format!("{what}: libusb: {e}{hint}"),
    }
}

/// One alternate setting of one interface as plain numbers (what libusb's interface descriptors hold).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct InterfaceSetting {
    /// `bInterfaceNumber`.
    pub number: u8,
    /// `bAlternateSetting`.
    pub alt_setting: u8,
    pub class: u8,
    pub subclass: u8,
    pub protocol: u8,
    /// `(bEndpointAddress, bmAttributes)` of each endpoint.
    pub endpoints: Vec<(u8, u8)>,
    /// The class-specific descriptors after the interface descriptor (the U3V Device Info Descriptor
    /// follows the control interface).
    pub extra: Vec<u8>,
}

/// Whether a device with these interface class triples `(class, subclass, protocol)` is a U3V device:
/// it has a U3V control interface. (The device class EF/02/01 alone says only "interface association",
/// which webcams and other composite devices use too.)
pub fn is_u3v_device(interfaces: impl IntoIterator<Item = (u8, u8, u8)>) -> bool {
    interfaces
        .into_iter()
        .any(|(c, s, p)| U3vInterface::classify(c, s, p) == Some(U3vInterface::Control))
}

/// Where the U3V interfaces and endpoints are, and the alternate settings that carry them.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct U3vLayout {
    pub endpoints: U3vEndpoints,
    pub control_alt_setting: u8,
    pub stream_alt_setting: Option<u8>,
}

/// Finds the U3V control interface (a bulk-out and a bulk-in endpoint) and the streaming interface
/// (a bulk-in endpoint) of one configuration by class codes; the first alternate setting of an
/// interface that qualifies is taken. The Device Info Descriptor is read from the control interface's
/// class-specific descriptors when it is there.
pub fn find_endpoints(configuration_value: u8, settings: &[InterfaceSetting]) -> Result<U3vLayout, String> {
    let bulk = |s: &InterfaceSetting, input: bool| {
        s.endpoints
            .iter()
            .find(|&&(a, attr)| attr & 0x03 == TRANSFER_TYPE_BULK && (a & 0x80 != 0) == input)
            .map(|&(a, _)| a)
    };
    let of_kind = |k: U3vInterface| {
        settings
            .iter()
            .filter(move |s| U3vInterface::classify(s.class, s.subclass, s.protocol) == Some(k))
    };
    let control = of_kind(U3vInterface::Control)
        .find_map(|s| Some((s, bulk(s, false)?, bulk(s, true)?)))
        .ok_or_else(|| {
            if of_kind(U3vInterface::Control).next().is_some() {
                String::from("the U3V control interface lacks a bulk-out or a bulk-in endpoint")
            } else {
                String::from("no U3V control interface (class 0xEF, subclass 0x05, protocol 0x00)")
            }
        })?;
    let stream = of_kind(U3vInterface::Streaming).find_map(|s| Some((s, bulk(s, true)?)));
    let (c, control_out, control_in) = control;
    Ok(U3vLayout {
        endpoints: U3vEndpoints {
            configuration_value,
            control_interface: c.number,
            control_out,
            control_in,
            stream_interface: stream.map(|(s, _)| s.number),
            stream_in: stream.map(|(_, a)| a),
            device_info: device_info(&c.extra),
        },
        control_alt_setting: c.alt_setting,
        stream_alt_setting: stream.map(|(s, _)| s.alt_setting),
    })
}

/// The Device Info Descriptor among class-specific descriptors, if one is there and decodes.
fn device_info(mut extra: &[u8]) -> Option<DeviceInfoDescriptor> {
    while extra.len() >= 3 {
        let len = extra[0] as usize;
        if len < 2 || len > extra.len() {
            return None;
        }
        if extra[1] == DESCRIPTOR_TYPE_U3V_INTERFACE && extra[2] == DESCRIPTOR_SUBTYPE_DEVICE_INFO {
            return DeviceInfoDescriptor::decode(&extra[..len]).ok();
        }
        extra = &extra[len..];
    }
    None
}

/// A U3V device on the USB bus, as enumeration found it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RusbDeviceInfo {
    pub bus: u8,
    pub address: u8,
    pub vendor_id: u16,
    pub product_id: u16,
    /// The device descriptor's strings, when the device could be opened to read them.
    pub manufacturer: Option<String>,
    pub product: Option<String>,
    pub serial: Option<String>,
    /// Why the device could not be opened for its strings (e.g. no permission), if it could not.
    pub open_error: Option<String>,
}

impl RusbDeviceInfo {
    /// `BBB/AAA`, as in `/dev/bus/usb/BBB/AAA` (the address changes when the device is plugged again).
    pub fn busid(&self) -> String {
        format!("{:03}/{:03}", self.bus, self.address)
    }
}

fn context() -> Result<rusb::Context, TransportError> {
    rusb::Context::new().map_err(usb_unavailable)
}

fn settings_of(config: &rusb::ConfigDescriptor) -> Vec<InterfaceSetting> {
    config
        .interfaces()
        .flat_map(|i| i.descriptors())
        .map(|d| InterfaceSetting {
            number: d.interface_number(),
            alt_setting: d.setting_number(),
            class: d.class_code(),
            subclass: d.sub_class_code(),
            protocol: d.protocol_code(),
            endpoints: d
                .endpoint_descriptors()
                .map(|e| {
                    let t = match e.transfer_type() {
                        rusb::TransferType::Control => 0,
                        rusb::TransferType::Isochronous => 1,
                        rusb::TransferType::Bulk => 2,
                        rusb::TransferType::Interrupt => 3,
                    };
                    (e.address(), t)
                })
                .collect(),
            extra: d.extra().to_vec(),
        })
        .collect()
}

/// The active configuration, else the first one (an unconfigured device).
fn config_of<T: UsbContext>(device: &rusb::Device<T>) -> Result<(rusb::ConfigDescriptor, bool), rusb::Error> {
    match device.active_config_descriptor() {
        Ok(c) => Ok((c, true)),
        Err(_) => Ok((device.config_descriptor(0)?, false)),
    }
}

fn is_u3v<T: UsbContext>(device: &rusb::Device<T>) -> bool {
    config_of(device)
        .is_ok_and(|(c, _)| is_u3v_device(settings_of(&c).iter().map(|s| (s.class, s.subclass, s.protocol))))
}

fn info_of<T: UsbContext>(device: &rusb::Device<T>, handle: Option<&rusb::DeviceHandle<T>>) -> RusbDeviceInfo {
    let dd = device.device_descriptor().ok();
    let mut info = RusbDeviceInfo {
        bus: device.bus_number(),
        address: device.address(),
        vendor_id: dd.as_ref().map_or(0, |d| d.vendor_id()),
        product_id: dd.as_ref().map_or(0, |d| d.product_id()),
        manufacturer: None,
        product: None,
        serial: None,
        open_error: None,
    };
    let opened;
    let handle = match handle {
        Some(h) => Some(h),
        None => match device.open() {
            Ok(h) => {
                opened = h;
                Some(&opened)
            }
            Err(e) => {
                info.open_error = Some(open_error(e, &format!("opening USB device {}", info.busid())).to_string());
                None
            }
        },
    };
    if let (Some(h), Some(d)) = (handle, dd.as_ref()) {
        info.manufacturer = h.read_manufacturer_string_ascii(d).ok();
        info.product = h.read_product_string_ascii(d).ok();
        info.serial = h.read_serial_number_string_ascii(d).ok();
    }
    info
}

/// The U3V devices on this machine's USB bus (vendor / product ids, bus / address, strings where the
/// device could be opened). Fails with a message that points to the simulator where USB is not
/// available.
pub fn list_devices() -> Result<Vec<RusbDeviceInfo>, TransportError> {
    let ctx = context()?;
    let devices = ctx.devices().map_err(usb_unavailable)?;
    Ok(devices.iter().filter(is_u3v).map(|d| info_of(&d, None)).collect())
}

/// A message from the reader thread.
enum FromReader {
    Done(Completion),
    /// The buffers a cancel collected (the one in the read and every one still queued).
    Cancelled(Vec<Vec<u8>>),
}

enum ToReader {
    Buffer(Vec<u8>),
    /// Sent after setting the cancel flag: the reader hands back every buffer before it.
    Cancel,
}

struct StreamReader {
    to: Sender<ToReader>,
    from: Receiver<FromReader>,
    cancel: Arc<AtomicBool>,
    dead: Arc<AtomicBool>,
    /// Submitted and not yet reaped or cancelled.
    queued: usize,
    thread: Option<JoinHandle<()>>,
}

/// The reader thread: blocking reads (`read(buffer, timeout)`, `read_bulk` on the stream endpoint) into
/// the submitted buffers in order.
fn reader_loop(
    mut read: impl FnMut(&mut [u8], Duration) -> rusb::Result<usize>,
    poll: Duration,
    to: Receiver<ToReader>,
    from: Sender<FromReader>,
    cancel: Arc<AtomicBool>,
    dead: Arc<AtomicBool>,
) {
    // Hands back `held` and every buffer queued before the Cancel message (consumed unless `seen`).
    let cancelled = |mut held: Vec<Vec<u8>>, seen: bool| -> bool {
        if !seen {
            loop {
                match to.recv() {
                    Ok(ToReader::Buffer(b)) => held.push(b),
                    Ok(ToReader::Cancel) => break,
                    Err(_) => return false,
                }
            }
        }
        cancel.store(false, Ordering::SeqCst);
        from.send(FromReader::Cancelled(held)).is_ok()
    };
    loop {
        let mut buffer = match to.recv() {
            Ok(ToReader::Buffer(b)) => b,
            Ok(ToReader::Cancel) => {
                if !cancelled(Vec::new(), true) {
                    return;
                }
                continue;
            }
            Err(_) => return,
        };
        let done = loop {
            if cancel.load(Ordering::SeqCst) {
                break None;
            }
            match read(&mut buffer, poll) {
                Ok(len) => break Some((len, Ok(()))),
                Err(rusb::Error::Timeout) => continue,
                Err(e) => {
                    let e = map_error(e, Endpoint::StreamIn, buffer.len());
                    if e == TransportError::Disconnected {
                        dead.store(true, Ordering::SeqCst);
                    }
                    break Some((0, Err(e)));
                }
            }
        };
        let sent = match done {
            Some((len, result)) => from.send(FromReader::Done(Completion { buffer, len, result })).is_ok(),
            None => cancelled(std::vec![buffer], false),
        };
        if !sent {
            return;
        }
    }
}

impl StreamReader {
    fn start(read: impl FnMut(&mut [u8], Duration) -> rusb::Result<usize> + Send + 'static, poll: Duration) -> Self {
        let (to, to_rx) = bounded(MAX_STREAM_QUEUE + 1);
        let (from_tx, from) = bounded(MAX_STREAM_QUEUE + 1);
        let cancel = Arc::new(AtomicBool::new(false));
        let dead = Arc::new(AtomicBool::new(false));
        let thread = {
            let (c, d) = (Arc::clone(&cancel), Arc::clone(&dead));
            thread::Builder::new()
                .name(String::from("u3v-rusb-stream"))
                .spawn(move || reader_loop(read, poll, to_rx, from_tx, c, d))
                .ok()
        };
        Self {
            to,
            from,
            cancel,
            dead,
            queued: 0,
            thread,
        }
    }

    fn submit(&mut self, buffer: Vec<u8>) -> Result<(), TransportError> {
        if self.dead.load(Ordering::SeqCst) {
            return Err(TransportError::Disconnected);
        }
        match self.to.try_send(ToReader::Buffer(buffer)) {
            Ok(()) => {
                self.queued += 1;
                Ok(())
            }
            Err(TrySendError::Full(_)) => Err(TransportError::Other {
                message: format!("StreamIn: more than {MAX_STREAM_QUEUE} transfers queued"),
            }),
            Err(TrySendError::Disconnected(_)) => Err(TransportError::Disconnected),
        }
    }

    fn reap(&mut self, timeout: Duration) -> Result<Completion, TransportError> {
        let endpoint = Endpoint::StreamIn;
        if self.queued == 0 {
            return Err(TransportError::NothingQueued { endpoint });
        }
        loop {
            match self.from.recv_timeout(timeout) {
                Ok(FromReader::Done(c)) => {
                    self.queued -= 1;
                    return Ok(c);
                }
                // A late answer to a cancel that gave up waiting: those buffers were written off.
                Ok(FromReader::Cancelled(_)) => continue,
                Err(RecvTimeoutError::Timeout) => return Err(TransportError::Timeout { endpoint }),
                Err(RecvTimeoutError::Disconnected) => return Err(TransportError::Disconnected),
            }
        }
    }

    fn cancel_all(&mut self) -> Vec<Vec<u8>> {
        let mut out = Vec::new();
        if self.queued == 0 {
            return out;
        }
        self.cancel.store(true, Ordering::SeqCst);
        if self.to.send(ToReader::Cancel).is_ok() {
            loop {
                match self.from.recv_timeout(STREAM_POLL + CANCEL_WAIT) {
                    Ok(FromReader::Done(c)) => out.push(c.buffer),
                    Ok(FromReader::Cancelled(b)) => {
                        out.extend(b);
                        break;
                    }
                    Err(_) => break,
                }
            }
        }
        self.queued = 0;
        out
    }

    fn stop(&mut self) {
        self.cancel.store(true, Ordering::SeqCst);
        // Closing both channels ends the thread after its current read.
        let (closed, _) = bounded(0);
        self.to = closed;
        let (_, closed) = bounded(0);
        self.from = closed;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for StreamReader {
    fn drop(&mut self) {
        self.stop();
    }
}

/// The rusb [`Transport`] on an opened, claimed U3V device.
pub struct RusbTransport {
    handle: Arc<rusb::DeviceHandle<rusb::Context>>,
    layout: U3vLayout,
    info: RusbDeviceInfo,
    stream: Option<StreamReader>,
}

impl RusbTransport {
    /// Opens the U3V device at `bus` / `address` (as [`list_devices`] lists them).
    pub fn open(bus: u8, address: u8) -> Result<Self, TransportError> {
        let ctx = context()?;
        let devices = ctx.devices().map_err(usb_unavailable)?;
        let device = devices
            .iter()
            .find(|d| d.bus_number() == bus && d.address() == address)
            .ok_or_else(|| TransportError::Other {
                message: format!("no USB device at bus {bus:03} address {address:03}"),
            })?;
        let what = format!("opening USB device {bus:03}/{address:03}");
        let handle = device.open().map_err(|e| open_error(e, &what))?;
        Self::from_handle(device, handle)
    }

    /// Opens the U3V device whose serial number string (the device descriptor's iSerialNumber) is
    /// `serial`: how a camera is found again after it was unplugged (its address changes).
    pub fn open_serial(serial: &str) -> Result<Self, TransportError> {
        let ctx = context()?;
        let devices = ctx.devices().map_err(usb_unavailable)?;
        for device in devices.iter().filter(is_u3v) {
            let Ok(handle) = device.open() else { continue };
            let matches = device
                .device_descriptor()
                .ok()
                .and_then(|d| handle.read_serial_number_string_ascii(&d).ok())
                .is_some_and(|s| s.trim() == serial);
            if matches {
                return Self::from_handle(device, handle);
            }
        }
        Err(TransportError::Other {
            message: format!("no USB3 Vision device with serial number {serial:?} on this machine's USB bus"),
        })
    }

    fn from_handle(
        device: rusb::Device<rusb::Context>,
        handle: rusb::DeviceHandle<rusb::Context>,
    ) -> Result<Self, TransportError> {
        let what = format!("USB device {:03}/{:03}", device.bus_number(), device.address());
        let (config, active) = config_of(&device).map_err(|e| open_error(e, &format!("{what}: configuration")))?;
        let layout = find_endpoints(config.number(), &settings_of(&config)).map_err(|why| TransportError::Other {
            message: format!("{what} is not a USB3 Vision device: {why}"),
        })?;
        if !active {
            handle
                .set_active_configuration(config.number())
                .map_err(|e| open_error(e, &format!("{what}: selecting the configuration")))?;
        }
        // Not supported everywhere (and not needed where no kernel driver binds U3V interfaces).
        let _ = handle.set_auto_detach_kernel_driver(true);
        let e = &layout.endpoints;
        let claims = [
            Some((e.control_interface, layout.control_alt_setting)),
            e.stream_interface.zip(layout.stream_alt_setting),
        ];
        for (interface, alt) in claims.into_iter().flatten() {
            handle
                .claim_interface(interface)
                .map_err(|err| open_error(err, &format!("{what}: claiming interface {interface}")))?;
            if alt != 0 {
                handle
                    .set_alternate_setting(interface, alt)
                    .map_err(|err| open_error(err, &format!("{what}: interface {interface} setting {alt}")))?;
            }
        }
        let info = info_of(&device, Some(&handle));
        let handle = Arc::new(handle);
        let stream = layout.endpoints.stream_in.map(|ep| {
            let h = Arc::clone(&handle);
            StreamReader::start(move |buf, timeout| h.read_bulk(ep, buf, timeout), STREAM_POLL)
        });
        Ok(Self {
            handle,
            layout,
            info,
            stream,
        })
    }

    /// What enumeration found (vendor / product ids, bus / address, strings).
    pub fn device(&self) -> &RusbDeviceInfo {
        &self.info
    }

    /// The U3V interfaces and endpoints in use.
    pub fn layout(&self) -> &U3vLayout {
        &self.layout
    }

    /// Number of stream transfers submitted and not yet reaped.
    pub fn stream_queued(&self) -> usize {
        self.stream.as_ref().map_or(0, |s| s.queued)
    }

    fn address(&self, endpoint: Endpoint) -> Result<u8, TransportError> {
        let e = &self.layout.endpoints;
        match endpoint {
            Endpoint::ControlOut => Ok(e.control_out),
            Endpoint::ControlIn => Ok(e.control_in),
            Endpoint::StreamIn => e.stream_in.ok_or_else(|| TransportError::Other {
                message: String::from("the device has no U3V streaming interface"),
            }),
            Endpoint::EventIn => Err(TransportError::Other {
                message: String::from("the U3V event interface is not used by this transport"),
            }),
        }
    }

    fn stream(&mut self) -> Result<&mut StreamReader, TransportError> {
        self.address(Endpoint::StreamIn)?;
        self.stream.as_mut().ok_or_else(|| TransportError::Other {
            message: String::from("the stream reader thread could not be started"),
        })
    }
}

/// libusb reads a zero timeout as "wait forever"; a transport timeout is at least 1 ms.
fn at_least_1ms(t: Duration) -> Duration {
    t.max(Duration::from_millis(1))
}

impl Transport for RusbTransport {
    fn control_out(&mut self, data: &[u8], timeout: Duration) -> Result<(), TransportError> {
        let endpoint = Endpoint::ControlOut;
        let a = self.address(endpoint)?;
        let n = self
            .handle
            .write_bulk(a, data, at_least_1ms(timeout))
            .map_err(|e| map_error(e, endpoint, data.len()))?;
        if n != data.len() {
            return Err(TransportError::Other {
                message: format!("{endpoint:?}: the device took {n} of {} bytes", data.len()),
            });
        }
        Ok(())
    }

    fn control_in(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize, TransportError> {
        let endpoint = Endpoint::ControlIn;
        let a = self.address(endpoint)?;
        let capacity = buf.len();
        self.handle
            .read_bulk(a, buf, at_least_1ms(timeout))
            .map_err(|e| map_error(e, endpoint, capacity))
    }

    fn stream_submit(&mut self, buffer: Vec<u8>) -> Result<(), TransportError> {
        self.stream()?.submit(buffer)
    }

    fn stream_reap(&mut self, timeout: Duration) -> Result<Completion, TransportError> {
        self.stream()?.reap(timeout)
    }

    fn stream_cancel_all(&mut self) -> Vec<Vec<u8>> {
        self.stream.as_mut().map(StreamReader::cancel_all).unwrap_or_default()
    }

    fn clear_halt(&mut self, endpoint: Endpoint) -> Result<(), TransportError> {
        let a = self.address(endpoint)?;
        self.handle.clear_halt(a).map_err(|e| map_error(e, endpoint, 0))
    }
}

impl Drop for RusbTransport {
    fn drop(&mut self) {
        // The reader thread holds a reference to the handle: end it first, so that the handle (which
        // releases the claimed interfaces) goes with this transport.
        self.stream = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::usb::{
        INTERFACE_CLASS_MISCELLANEOUS as EF, INTERFACE_PROTOCOL_CONTROL, INTERFACE_PROTOCOL_EVENT,
        INTERFACE_PROTOCOL_STREAMING, INTERFACE_SUBCLASS_U3V,
    };
    use std::vec;

    fn setting(number: u8, protocol: u8, endpoints: &[(u8, u8)]) -> InterfaceSetting {
        InterfaceSetting {
            number,
            class: EF,
            subclass: INTERFACE_SUBCLASS_U3V,
            protocol,
            endpoints: endpoints.to_vec(),
            ..Default::default()
        }
    }

    #[test]
    fn rusb_errors_map_to_transport_errors() {
        let ep = Endpoint::StreamIn;
        assert_eq!(
            map_error(rusb::Error::Timeout, ep, 8),
            TransportError::Timeout { endpoint: ep }
        );
        assert_eq!(
            map_error(rusb::Error::Pipe, ep, 8),
            TransportError::Stall { endpoint: ep }
        );
        assert_eq!(
            map_error(rusb::Error::Overflow, ep, 8),
            TransportError::Overflow {
                endpoint: ep,
                capacity: 8
            }
        );
        assert_eq!(map_error(rusb::Error::NoDevice, ep, 8), TransportError::Disconnected);
        for e in [
            rusb::Error::Io,
            rusb::Error::Access,
            rusb::Error::Busy,
            rusb::Error::Other,
        ] {
            match map_error(e, Endpoint::ControlIn, 8) {
                TransportError::Other { message } => {
                    assert!(
                        message.contains("ControlIn") && message.contains(&e.to_string()),
                        "{message}"
                    )
                }
                other => panic!("{e:?} -> {other:?}"),
            }
        }
    }

    #[test]
    fn unavailable_usb_points_to_the_simulator() {
        let m = usb_unavailable(rusb::Error::Other).to_string();
        assert!(
            m.contains("/dev/bus/usb") && m.contains("hil-sim serve") && m.contains("usbip://"),
            "{m}"
        );
    }

    #[test]
    fn class_code_filter_needs_a_u3v_control_interface() {
        let u3v = |p| (EF, INTERFACE_SUBCLASS_U3V, p);
        assert!(is_u3v_device([
            u3v(INTERFACE_PROTOCOL_CONTROL),
            u3v(INTERFACE_PROTOCOL_STREAMING)
        ]));
        assert!(is_u3v_device([(0x03, 0x00, 0x00), u3v(INTERFACE_PROTOCOL_CONTROL)]));
        // Streaming or event alone, a UVC webcam (EF device class, video interfaces), wrong subclass: no.
        assert!(!is_u3v_device([
            u3v(INTERFACE_PROTOCOL_STREAMING),
            u3v(INTERFACE_PROTOCOL_EVENT)
        ]));
        assert!(!is_u3v_device([(0x0E, 0x01, 0x00), (0x0E, 0x02, 0x00)]));
        assert!(!is_u3v_device([(EF, 0x04, INTERFACE_PROTOCOL_CONTROL)]));
        assert!(!is_u3v_device([]));
    }

    #[test]
    fn endpoints_come_from_the_interface_descriptors() {
        let did = {
            let mut d = vec![20u8, DESCRIPTOR_TYPE_U3V_INTERFACE, DESCRIPTOR_SUBTYPE_DEVICE_INFO];
            d.extend_from_slice(&0x0001_0000u32.to_le_bytes());
            d.extend_from_slice(&0x0001_0000u32.to_le_bytes());
            d.extend_from_slice(&[1, 2, 3, 4, 5, 6, 7, 8, 0x0F]);
            d
        };
        let mut control = setting(0, INTERFACE_PROTOCOL_CONTROL, &[(0x81, 2), (0x01, 2), (0x83, 3)]);
        control.extra = did;
        let settings = [
            control,
            setting(1, INTERFACE_PROTOCOL_EVENT, &[(0x82, 2)]),
            // Alternate setting 0 without endpoints, 1 with the bulk-in.
            setting(2, INTERFACE_PROTOCOL_STREAMING, &[]),
            InterfaceSetting {
                alt_setting: 1,
                ..setting(2, INTERFACE_PROTOCOL_STREAMING, &[(0x03, 2), (0x84, 2)])
            },
        ];
        let l = find_endpoints(1, &settings).unwrap();
        let e = &l.endpoints;
        assert_eq!((e.configuration_value, e.control_interface), (1, 0));
        assert_eq!((e.control_out, e.control_in), (0x01, 0x81));
        assert_eq!((e.stream_interface, e.stream_in), (Some(2), Some(0x84)));
        assert_eq!((l.control_alt_setting, l.stream_alt_setting), (0, Some(1)));
        assert_eq!(e.device_info.map(|d| d.i_serial_number), Some(7));

        // No streaming interface: control only. No control bulk-in: not usable.
        let l = find_endpoints(1, &settings[..2]).unwrap();
        assert_eq!((l.endpoints.stream_in, l.stream_alt_setting), (None, None));
        let half = [setting(0, INTERFACE_PROTOCOL_CONTROL, &[(0x01, 2), (0x81, 3)])];
        assert!(find_endpoints(1, &half).unwrap_err().contains("bulk-in"));
        let none = [InterfaceSetting {
            class: 0x0E,
            ..setting(0, INTERFACE_PROTOCOL_CONTROL, &[(0x01, 2), (0x81, 2)])
        }];
        assert!(find_endpoints(1, &none)
            .unwrap_err()
            .contains("no U3V control interface"));
    }

    /// A device for the reader thread: scripted reads, then an idle device (each read times out after
    /// the poll); after `NoDevice` every read fails so, as after an unplug.
    fn fake_device(script: Vec<rusb::Result<Vec<u8>>>) -> impl FnMut(&mut [u8], Duration) -> rusb::Result<usize> {
        let mut script = std::collections::VecDeque::from(script);
        let mut gone = false;
        move |buf, timeout| {
            if gone {
                return Err(rusb::Error::NoDevice);
            }
            match script.pop_front() {
                Some(Ok(d)) if d.len() > buf.len() => Err(rusb::Error::Overflow),
                Some(Ok(d)) => {
                    buf[..d.len()].copy_from_slice(&d);
                    Ok(d.len())
                }
                Some(Err(e)) => {
                    gone = e == rusb::Error::NoDevice;
                    Err(e)
                }
                None => {
                    std::thread::sleep(timeout);
                    Err(rusb::Error::Timeout)
                }
            }
        }
    }

    const POLL: Duration = Duration::from_millis(5);
    const WAIT: Duration = Duration::from_secs(5);

    #[test]
    fn reader_thread_completes_in_order_into_the_same_buffers() {
        let mut r = StreamReader::start(
            fake_device(vec![
                Ok(vec![1; 8]),
                Ok(vec![2; 3]),
                Err(rusb::Error::Pipe),
                Ok(vec![4; 9]),
                Ok(vec![5; 8]),
            ]),
            POLL,
        );
        let bufs: Vec<Vec<u8>> = (0..3).map(|_| vec![0u8; 8]).collect();
        let ptrs: Vec<*const u8> = bufs.iter().map(|b| b.as_ptr()).collect();
        for b in bufs {
            r.submit(b).unwrap();
        }
        let a = r.reap(WAIT).unwrap();
        assert_eq!((a.len, &a.buffer[..], a.result), (8, &[1u8; 8][..], Ok(())));
        assert_eq!(a.buffer.as_ptr(), ptrs[0]);
        let b = r.reap(WAIT).unwrap();
        assert_eq!((b.len, &b.buffer[..3], b.result), (3, &[2u8; 3][..], Ok(())));
        assert_eq!(b.buffer.as_ptr(), ptrs[1]);
        let c = r.reap(WAIT).unwrap();
        let stall = Err(TransportError::Stall {
            endpoint: Endpoint::StreamIn,
        });
        assert_eq!((c.len, c.result), (0, stall));
        // Recycled buffers keep cycling: the next read overflows the 8-byte buffer, the one after fills it.
        r.submit(a.buffer).unwrap();
        r.submit(b.buffer).unwrap();
        let d = r.reap(WAIT).unwrap();
        let overflow = Err(TransportError::Overflow {
            endpoint: Endpoint::StreamIn,
            capacity: 8,
        });
        assert_eq!((d.len, d.result, d.buffer.as_ptr()), (0, overflow, ptrs[0]));
        let e = r.reap(WAIT).unwrap();
        assert_eq!((e.len, e.result, e.buffer.as_ptr()), (8, Ok(()), ptrs[1]));
        assert!(matches!(r.reap(WAIT), Err(TransportError::NothingQueued { .. })));
    }

    #[test]
    fn reader_thread_reap_times_out_and_cancel_returns_every_buffer() {
        let mut r = StreamReader::start(fake_device(vec![Ok(vec![7; 4])]), POLL);
        for _ in 0..4 {
            r.submit(vec![0u8; 16]).unwrap();
        }
        assert_eq!(r.reap(WAIT).unwrap().len, 4);
        // The device is idle: a reap times out and its transfer stays queued.
        assert!(matches!(
            r.reap(Duration::from_millis(20)),
            Err(TransportError::Timeout { .. })
        ));
        assert_eq!(r.queued, 3);
        let t0 = std::time::Instant::now();
        let back = r.cancel_all();
        assert!(t0.elapsed() < Duration::from_secs(2), "{:?}", t0.elapsed());
        assert_eq!(back.len(), 3);
        assert!(back.iter().all(|b| b.len() == 16));
        assert!(matches!(r.reap(WAIT), Err(TransportError::NothingQueued { .. })));
        // The thread goes on after a cancel, and a cancel with nothing queued returns nothing.
        assert!(r.cancel_all().is_empty());
        r.submit(vec![0u8; 16]).unwrap();
        assert_eq!(r.cancel_all().len(), 1);
    }

    #[test]
    fn reader_thread_reports_an_unplug_on_every_transfer() {
        let mut r = StreamReader::start(fake_device(vec![Ok(vec![1; 2]), Err(rusb::Error::NoDevice)]), POLL);
        for _ in 0..3 {
            r.submit(vec![0u8; 4]).unwrap();
        }
        assert_eq!(r.reap(WAIT).unwrap().result, Ok(()));
        for _ in 0..2 {
            let c = r.reap(WAIT).unwrap();
            assert_eq!((c.result, c.buffer.len()), (Err(TransportError::Disconnected), 4));
        }
        assert_eq!(r.submit(vec![0u8; 4]), Err(TransportError::Disconnected));
    }

    #[test]
    fn listing_without_usb_fails_cleanly_or_lists() {
        // Where libusb cannot start (no /dev/bus/usb) the error points to the simulator; where it can,
        // the list holds only U3V devices. Either way: no panic.
        match list_devices() {
            Err(e) => {
                let m = e.to_string();
                assert!(m.contains("hil-sim serve") && m.contains("usbip://"), "{m}");
            }
            Ok(list) => {
                for d in list {
                    assert_eq!(d.busid().len(), 7, "{d:?}");
                }
            }
        }
    }
}
