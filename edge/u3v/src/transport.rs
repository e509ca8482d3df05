//! The narrow seam between the U3V host code and a USB backend, and a GenCP client on top of it.
//!
//! A backend moves bytes: GenCP commands out and acknowledges in on the control interface's bulk
//! endpoints, and stream transfers in on the streaming interface's bulk-in endpoint, where several
//! transfers stay queued so the device never waits for the host. Buffers are owned by the caller and
//! handed back on completion, so a stream runs on a fixed pool without allocating per frame.
//!
//! Backends: the in-process [`EmulatedDevice`](crate::emulator::EmulatedDevice), the USB/IP client
//! `usbip_client::UsbipTransport` and, for cameras on this machine's USB bus, `rusb_transport::RusbTransport`
//! (libusb through rusb; feature `rusb`, on by default).

use alloc::boxed::Box;
use alloc::string::String;
use alloc::vec;
use alloc::vec::Vec;
use core::time::Duration;

use crate::gencp::{command_id, Ack, AckPacket, CommandPacket, RequestIdCounter, Status};

/// Which endpoint an operation or error concerns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Endpoint {
    /// Control interface bulk-out (commands).
    ControlOut,
    /// Control interface bulk-in (acknowledges).
    ControlIn,
    /// Event interface bulk-in.
    EventIn,
    /// Streaming interface bulk-in.
    StreamIn,
}

/// What can go wrong moving bytes, whatever the backend.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum TransportError {
    /// {endpoint:?}: no transfer completed in time
    #[error("{endpoint:?}: no transfer completed in time")]
    Timeout { endpoint: Endpoint },
    /// {endpoint:?}: the endpoint is halted (stalled); clear the halt before using it again
    #[error("{endpoint:?}: the endpoint is halted (stalled); clear the halt before using it again")]
    Stall { endpoint: Endpoint },
    /// {endpoint:?}: the device sent more than the {capacity}-byte buffer
    #[error("{endpoint:?}: the device sent more than the {capacity}-byte buffer (babble)")]
    Overflow { endpoint: Endpoint, capacity: usize },
    /// the device is disconnected
    #[error("the device is disconnected; re-enumerate and reopen it by serial number")]
    Disconnected,
    /// {endpoint:?}: the transfer failed with another USB status (a negative Linux errno)
    #[error("{endpoint:?}: the transfer failed with status {status}")]
    Failed { endpoint: Endpoint, status: i32 },
    /// {endpoint:?}: nothing is queued to complete
    #[error("{endpoint:?}: no transfer is queued, so none can complete")]
    NothingQueued { endpoint: Endpoint },
    /// Any other failure of the USB stack, with its message (e.g. a libusb error with no errno, or USB
    /// not being available on this machine).
    #[error("{message}")]
    Other { message: String },
}

/// A finished stream transfer: the buffer comes back with the number of bytes received.
#[derive(Debug)]
pub struct Completion {
    pub buffer: Vec<u8>,
    /// Bytes the device sent into `buffer[..len]` (less than `buffer.len()` for a short transfer).
    pub len: usize,
    /// `Err` for a transfer that failed (stall, overflow, ...); the buffer still comes back.
    pub result: Result<(), TransportError>,
}

/// The seam every backend implements.
pub trait Transport {
    /// Sends one GenCP command on the control bulk-out endpoint.
    fn control_out(&mut self, data: &[u8], timeout: Duration) -> Result<(), TransportError>;

    /// Receives one acknowledge on the control bulk-in endpoint into `buf`; returns its length.
    fn control_in(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize, TransportError>;

    /// Queues a bulk-in transfer of `buffer.len()` bytes on the stream endpoint. Transfers complete in
    /// the order they were queued (USB keeps order per endpoint).
    fn stream_submit(&mut self, buffer: Vec<u8>) -> Result<(), TransportError>;

    /// Waits up to `timeout` for the oldest queued transfer. On `Err(Timeout)` it stays queued.
    fn stream_reap(&mut self, timeout: Duration) -> Result<Completion, TransportError>;

    /// Cancels every queued stream transfer and returns their buffers (for the pool).
    fn stream_cancel_all(&mut self) -> Vec<Vec<u8>>;

    /// Clears a halt (stall) on `endpoint` (USB CLEAR_FEATURE(ENDPOINT_HALT)).
    fn clear_halt(&mut self, endpoint: Endpoint) -> Result<(), TransportError>;
}

/// A boxed backend is a backend, so the host code can pick one at run time (`Box<dyn Transport + Send>`).
impl<T: Transport + ?Sized> Transport for Box<T> {
    fn control_out(&mut self, data: &[u8], timeout: Duration) -> Result<(), TransportError> {
        (**self).control_out(data, timeout)
    }

    fn control_in(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize, TransportError> {
        (**self).control_in(buf, timeout)
    }

    fn stream_submit(&mut self, buffer: Vec<u8>) -> Result<(), TransportError> {
        (**self).stream_submit(buffer)
    }

    fn stream_reap(&mut self, timeout: Duration) -> Result<Completion, TransportError> {
        (**self).stream_reap(timeout)
    }

    fn stream_cancel_all(&mut self) -> Vec<Vec<u8>> {
        (**self).stream_cancel_all()
    }

    fn clear_halt(&mut self, endpoint: Endpoint) -> Result<(), TransportError> {
        (**self).clear_halt(endpoint)
    }
}

/// Why a register access through [`ControlClient`] failed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum ControlError {
    #[error(transparent)]
    Transport(#[from] TransportError),
    /// the acknowledge could not be decoded
    #[error("the acknowledge could not be decoded: {0}")]
    Wire(#[from] crate::Error),
    /// the device answered {status} at address {address:#x}
    #[error("the device answered {status} to the access at address {address:#x}")]
    Status { status: Status, address: u64 },
    /// acknowledge {got:#06x} for command {sent:#06x}
    #[error("acknowledge {got:#06x} does not answer command {sent:#06x}")]
    UnexpectedAck { sent: u16, got: u16 },
    /// READMEM returned {got} bytes, {asked} asked
    #[error("READMEM at {address:#x} returned {got} bytes, {asked} asked")]
    ShortRead { address: u64, asked: usize, got: usize },
    /// too many PENDING_ACKs
    #[error("the device sent {0} PENDING_ACKs for one command without answering")]
    TooManyPending(u32),
}

/// Counters of a [`ControlClient`], public so tests and stats can assert on them.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ControlCounters {
    pub commands: u64,
    pub pending_acks: u64,
    /// Acknowledges with an old request id, skipped (an answer to an earlier, timed-out command).
    pub stale_acks: u64,
    /// Commands answered BUSY and sent again (see [`ControlClient::set_busy_retries`]).
    pub busy_retries: u64,
    /// Commands answered INVALID_ADDRESS and sent again (see
    /// [`ControlClient::set_invalid_address_retries`]).
    pub invalid_address_retries: u64,
}

/// GenCP register access over a [`Transport`]: request ids, PENDING_ACK handling, and splitting long
/// accesses to the device's maximum command / acknowledge transfer lengths.
pub struct ControlClient<T> {
    transport: T,
    ids: RequestIdCounter,
    response_timeout: Duration,
    max_read: u16,
    max_write: u16,
    ack_buf: Vec<u8>,
    busy_retries: u32,
    invalid_address_retries: u32,
    pub counters: ControlCounters,
}

/// Limit on PENDING_ACKs for one command (each one extends the wait).
pub const MAX_PENDING_ACKS: u32 = 64;

impl<T: Transport> ControlClient<T> {
    /// A client with conservative transfer limits (1024-byte transfers) until [`Self::set_limits`].
    pub fn new(transport: T, response_timeout: Duration) -> Self {
        let mut c = Self {
            transport,
            ids: RequestIdCounter::new(),
            response_timeout,
            max_read: 0,
            max_write: 0,
            ack_buf: Vec::new(),
            busy_retries: 0,
            invalid_address_retries: 0,
            counters: ControlCounters::default(),
        };
        c.set_limits(1024, 1024);
        c
    }

    /// Applies the SBRM maximum command / acknowledge transfer lengths.
    pub fn set_limits(&mut self, max_command_transfer_length: u32, max_ack_transfer_length: u32) {
        self.max_read = crate::gencp::max_read_count(max_ack_transfer_length).max(1);
        self.max_write = crate::gencp::max_write_len(max_command_transfer_length).max(1);
        self.ack_buf = vec![0u8; crate::gencp::HEADER_LEN + self.max_read.max(4) as usize];
    }

    /// A command answered BUSY is sent again (new request id, after 1 ms with `std`) up to `n` times; 0 (the
    /// default) returns the BUSY status to the caller.
    pub fn set_busy_retries(&mut self, n: u32) {
        self.busy_retries = n;
    }

    /// A command answered INVALID_ADDRESS is sent again (new request id) up to `n` times; 0 (the
    /// default) returns the status at once. For addresses the caller knows to be valid (bootstrap
    /// registers, the device's own XML): on a noisy link a corrupted command gets this answer, and
    /// the same command sent again succeeds; a device that keeps answering it really lacks the
    /// register, and the caller gets the status after the retries.
    pub fn set_invalid_address_retries(&mut self, n: u32) {
        self.invalid_address_retries = n;
    }

    pub fn set_response_timeout(&mut self, t: Duration) {
        self.response_timeout = t;
    }

    pub fn transport_mut(&mut self) -> &mut T {
        &mut self.transport
    }

    pub fn into_transport(self) -> T {
        self.transport
    }

    /// Reads `buf.len()` bytes at `address`.
    pub fn read_mem(&mut self, address: u64, buf: &mut [u8]) -> Result<(), ControlError> {
        let step = self.max_read as usize;
        for (i, chunk) in buf.chunks_mut(step).enumerate() {
            let a = address + (i * step) as u64;
            let id = self.ids.next_id();
            let cmd = CommandPacket::read_mem(id, a, chunk.len() as u16);
            let got = self.transact(&cmd, a, |ack| match ack {
                Ack::ReadMem { data } if data.len() == chunk.len() => {
                    chunk.copy_from_slice(data);
                    Ok(())
                }
                Ack::ReadMem { data } => Err(ControlError::ShortRead {
                    address: a,
                    asked: chunk.len(),
                    got: data.len(),
                }),
                _ => unreachable!("transact checks the ack id"),
            });
            got?;
        }
        Ok(())
    }

    /// Writes `data` at `address`.
    pub fn write_mem(&mut self, address: u64, data: &[u8]) -> Result<(), ControlError> {
        let step = self.max_write as usize;
        for (i, chunk) in data.chunks(step).enumerate() {
            let a = address + (i * step) as u64;
            let id = self.ids.next_id();
            let cmd = CommandPacket::write_mem(id, a, chunk);
            self.transact(&cmd, a, |_| Ok(()))?;
        }
        Ok(())
    }

    pub fn read_u32(&mut self, address: u64) -> Result<u32, ControlError> {
        let mut b = [0u8; 4];
        self.read_mem(address, &mut b)?;
        Ok(u32::from_le_bytes(b))
    }

    pub fn read_u64(&mut self, address: u64) -> Result<u64, ControlError> {
        let mut b = [0u8; 8];
        self.read_mem(address, &mut b)?;
        Ok(u64::from_le_bytes(b))
    }

    pub fn write_u32(&mut self, address: u64, v: u32) -> Result<(), ControlError> {
        self.write_mem(address, &v.to_le_bytes())
    }

    fn transact(
        &mut self,
        cmd: &CommandPacket<'_>,
        address: u64,
        mut on_ack: impl FnMut(Ack<'_>) -> Result<(), ControlError>,
    ) -> Result<(), ControlError> {
        let mut cmd = *cmd;
        let (mut tries, mut invalid_tries) = (0u32, 0u32);
        loop {
            match self.transact_once(&cmd, address, &mut on_ack) {
                Err(ControlError::Status { status, .. }) if status == Status::BUSY && tries < self.busy_retries => {
                    tries += 1;
                    self.counters.busy_retries += 1;
                    #[cfg(feature = "std")]
                    std::thread::sleep(Duration::from_millis(1));
                    cmd.request_id = self.ids.next_id();
                }
                Err(ControlError::Status { status, .. })
                    if status == Status::INVALID_ADDRESS && invalid_tries < self.invalid_address_retries =>
                {
                    invalid_tries += 1;
                    self.counters.invalid_address_retries += 1;
                    cmd.request_id = self.ids.next_id();
                }
                r => return r,
            }
        }
    }

    fn transact_once(
        &mut self,
        cmd: &CommandPacket<'_>,
        address: u64,
        on_ack: &mut impl FnMut(Ack<'_>) -> Result<(), ControlError>,
    ) -> Result<(), ControlError> {
        let bytes = cmd.to_vec()?;
        self.counters.commands += 1;
        self.transport.control_out(&bytes, self.response_timeout)?;
        let mut timeout = self.response_timeout;
        let mut pending = 0u32;
        loop {
            let n = self.transport.control_in(&mut self.ack_buf, timeout)?;
            let ack = AckPacket::decode(&self.ack_buf[..n])?;
            if ack.request_id != cmd.request_id {
                self.counters.stale_acks += 1;
                continue;
            }
            if let Ack::Pending { timeout_ms } = ack.ack {
                self.counters.pending_acks += 1;
                pending += 1;
                if pending > MAX_PENDING_ACKS {
                    return Err(ControlError::TooManyPending(pending));
                }
                timeout = Duration::from_millis(timeout_ms.into());
                continue;
            }
            if ack.command_id() != cmd.ack_id() {
                return Err(ControlError::UnexpectedAck {
                    sent: cmd.command_id(),
                    got: ack.command_id(),
                });
            }
            if !ack.status.is_success() {
                return Err(ControlError::Status {
                    status: ack.status,
                    address,
                });
            }
            debug_assert!(matches!(
                cmd.ack_id(),
                command_id::READMEM_ACK | command_id::WRITEMEM_ACK
            ));
            return on_ack(ack.ack);
        }
    }
}
