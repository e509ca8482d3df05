//! An in-process emulated U3V device behind the [`Transport`] seam: a register map with the bootstrap
//! registers, a GenCP responder, a manifest with one GenICam file, and a stream endpoint fed by the
//! caller. Faults are switches on the device (pending acks, one-shot error status, stall, disconnect).
//!
//! This is the device side the simulator (hil-sim) builds on; the host code talks to it through the
//! same [`Transport`] trait as to a real camera.

use alloc::boxed::Box;
use alloc::collections::VecDeque;
use alloc::string::String;
use alloc::vec;
use alloc::vec::Vec;
use core::ops::Range;
use core::time::Duration;

use crate::gencp::{Ack, AckPacket, Command, CommandPacket, Status};
use crate::manifest::{self, FileType, FileVersion, ManifestEntry};
use crate::registers::{abrm, capability, encode_string, sbrm, sirm, Register};
use crate::transport::{Completion, Endpoint, Transport, TransportError};
use crate::usb::Version;

/// One block of device memory with the byte ranges (relative to `base`) the host may write.
#[derive(Debug, Clone)]
struct Block {
    base: u64,
    data: Vec<u8>,
    writable: Vec<Range<usize>>,
}

/// Device memory: non-overlapping blocks. An access must lie inside one block.
#[derive(Debug, Clone, Default)]
pub struct RegisterMap {
    blocks: Vec<Block>,
}

impl RegisterMap {
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a block at `base`; `writable` ranges are relative to `base`. Panics on overlap (a bug in
    /// the emulator's layout, not an input).
    pub fn add_block(&mut self, base: u64, data: Vec<u8>, writable: Vec<Range<usize>>) {
        let end = base + data.len() as u64;
        assert!(
            self.blocks
                .iter()
                .all(|b| end <= b.base || base >= b.base + b.data.len() as u64),
            "emulator register blocks overlap at {base:#x}"
        );
        self.blocks.push(Block { base, data, writable });
    }

    fn find(&self, address: u64, len: usize) -> Result<(usize, usize), Status> {
        for (i, b) in self.blocks.iter().enumerate() {
            if address >= b.base && address < b.base + b.data.len() as u64 {
                let off = (address - b.base) as usize;
                return if off + len <= b.data.len() {
                    Ok((i, off))
                } else {
                    Err(Status::INVALID_ADDRESS)
                };
            }
        }
        Err(Status::INVALID_ADDRESS)
    }

    /// The bytes at `address`, or INVALID_ADDRESS.
    pub fn read(&self, address: u64, len: usize) -> Result<&[u8], Status> {
        let (i, off) = self.find(address, len)?;
        Ok(&self.blocks[i].data[off..off + len])
    }

    /// Host write: INVALID_ADDRESS outside the map, WRITE_PROTECT on a read-only byte.
    pub fn write(&mut self, address: u64, data: &[u8]) -> Result<(), Status> {
        let (i, off) = self.find(address, data.len())?;
        let b = &mut self.blocks[i];
        let end = off + data.len();
        if !data.is_empty() && !b.writable.iter().any(|r| r.start <= off && end <= r.end) {
            return Err(Status::WRITE_PROTECT);
        }
        b.data[off..end].copy_from_slice(data);
        Ok(())
    }

    /// Device-side write: ignores write protection (for the device's own state, e.g. a timestamp).
    pub fn poke(&mut self, address: u64, data: &[u8]) -> Result<(), Status> {
        let (i, off) = self.find(address, data.len())?;
        self.blocks[i].data[off..off + data.len()].copy_from_slice(data);
        Ok(())
    }
}

/// What the ABRM says about the device.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeviceIdentity {
    pub manufacturer_name: String,
    pub model_name: String,
    pub family_name: String,
    pub device_version: String,
    pub manufacturer_info: String,
    pub serial_number: String,
    pub user_defined_name: String,
}

/// Where the emulator puts its maps (device addresses).
pub mod layout {
    /// SBRM base.
    pub const SBRM_ADDRESS: u64 = 0x0001_0000;
    /// SIRM base (the one stream channel).
    pub const SIRM_ADDRESS: u64 = 0x0002_0000;
    /// Manifest table.
    pub const MANIFEST_TABLE_ADDRESS: u64 = 0x0003_0000;
    /// The GenICam file.
    pub const GENICAM_FILE_ADDRESS: u64 = 0x0010_0000;
    /// Size of the emulated ABRM block (through Device_Software_Interface_Version).
    pub const ABRM_LEN: usize = 0x0250;
    /// Largest command / acknowledge transfer the emulator accepts / sends.
    pub const MAX_TRANSFER_LENGTH: u32 = 1024;
}

/// Fault switches. All default to off.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Faults {
    /// Send this many PENDING_ACKs before each real acknowledge.
    pub pending_acks: u16,
    /// The timeout the PENDING_ACKs announce, in ms.
    pub pending_timeout_ms: u16,
    /// Answer the next command with this status instead of executing it (one shot: BUSY, ...).
    pub next_status: Option<Status>,
    /// The stream endpoint is halted: reaps fail with a stall until `clear_halt(StreamIn)`.
    pub stream_stalled: bool,
    /// Every operation fails with `Disconnected`.
    pub disconnected: bool,
    /// Seeded random control faults, drawn per command (see [`RandomControlFaults`]).
    pub random: Option<RandomControlFaults>,
}

/// Per-command random control faults: each command first draws BUSY (answered instead of executed),
/// else one PENDING_ACK (announcing `Faults::pending_timeout_ms`) before its acknowledge. Probabilities
/// are in parts per million; the generator is SplitMix64 seeded by `state`, so a run is reproducible.
/// What was injected is counted in [`EmulatorCounters`].
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RandomControlFaults {
    pub state: u64,
    pub busy_ppm: u32,
    pub pending_ack_ppm: u32,
    /// Commands answered INVALID_ADDRESS, not executed (as a command whose address a bit error
    /// corrupted on the way would be).
    pub invalid_address_ppm: u32,
}

impl RandomControlFaults {
    fn draw_ppm(&mut self, ppm: u32) -> bool {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        ppm > 0 && (z % 1_000_000) < u64::from(ppm)
    }
}

/// Counters of the emulated device.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EmulatorCounters {
    pub commands: u64,
    /// Command transfers that did not decode; they get no acknowledge (the host times out).
    pub malformed_commands: u64,
    /// BUSY answers injected by [`Faults::random`].
    pub injected_busy: u64,
    /// INVALID_ADDRESS answers injected by [`Faults::random`].
    pub injected_invalid_address: u64,
    /// PENDING_ACKs injected by [`Faults::random`].
    pub injected_pending_acks: u64,
}

/// What a [`WriteHook`] decided about a WRITEMEM.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HookAction {
    /// Store the bytes in the register map as usual (write protection applies).
    Write,
    /// The hook did everything (e.g. a command register that latches a value elsewhere): store nothing.
    Done,
}

/// Device-side semantics of register writes (features whose effect must be visible to the very next
/// command: a timestamp latch, a selector, a range check). Called with the register map, the address
/// and the bytes of every WRITEMEM before they are stored; an `Err(status)` is the acknowledge's status
/// and nothing is stored.
pub struct WriteHook(pub Box<WriteFn>);

/// The function of a [`WriteHook`]: register map, address, bytes.
pub type WriteFn = dyn FnMut(&mut RegisterMap, u64, &[u8]) -> Result<HookAction, Status> + Send;

impl core::fmt::Debug for WriteHook {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str("WriteHook(..)")
    }
}

/// An emulated U3V device.
#[derive(Debug)]
pub struct EmulatedDevice {
    pub registers: RegisterMap,
    pub faults: Faults,
    pub counters: EmulatorCounters,
    /// Device-side semantics of writes (None: plain memory).
    pub write_hook: Option<WriteHook>,
    acks: VecDeque<Vec<u8>>,
    queued: VecDeque<Vec<u8>>,
    device_transfers: VecDeque<Vec<u8>>,
}

fn put_reg(block: &mut [u8], r: Register, bytes: &[u8]) {
    assert_eq!(bytes.len(), r.len as usize, "register {} size", r.name);
    let o = r.offset as usize;
    block[o..o + bytes.len()].copy_from_slice(bytes);
}

fn range(r: Register) -> Range<usize> {
    r.offset as usize..r.offset as usize + r.len as usize
}

impl EmulatedDevice {
    /// A device with the given identity and one GenICam file (raw XML or ZIP bytes) in its manifest.
    /// Fails only when an identity string does not fit its 64-byte register.
    pub fn new(identity: &DeviceIdentity, genicam_file: Vec<u8>, file_type: FileType) -> Result<Self, crate::Error> {
        let mut a = vec![0u8; layout::ABRM_LEN];
        put_reg(
            &mut a,
            abrm::GENCP_VERSION,
            &Version { major: 1, minor: 0 }.to_u32().to_le_bytes(),
        );
        for (r, s) in [
            (abrm::MANUFACTURER_NAME, &identity.manufacturer_name),
            (abrm::MODEL_NAME, &identity.model_name),
            (abrm::FAMILY_NAME, &identity.family_name),
            (abrm::DEVICE_VERSION, &identity.device_version),
            (abrm::MANUFACTURER_INFO, &identity.manufacturer_info),
            (abrm::SERIAL_NUMBER, &identity.serial_number),
            (abrm::USER_DEFINED_NAME, &identity.user_defined_name),
        ] {
            put_reg(&mut a, r, &encode_string::<64>(s, r.name)?);
        }
        let caps = capability::USER_DEFINED_NAME
            | capability::TIMESTAMP
            | capability::FAMILY_NAME
            | capability::SBRM
            | capability::ENDIANNESS_REGISTER
            | capability::WRITTEN_LENGTH_FIELD;
        put_reg(&mut a, abrm::DEVICE_CAPABILITY, &caps.to_le_bytes());
        put_reg(&mut a, abrm::MAXIMUM_DEVICE_RESPONSE_TIME, &100u32.to_le_bytes());
        put_reg(
            &mut a,
            abrm::MANIFEST_TABLE_ADDRESS,
            &layout::MANIFEST_TABLE_ADDRESS.to_le_bytes(),
        );
        put_reg(&mut a, abrm::SBRM_ADDRESS, &layout::SBRM_ADDRESS.to_le_bytes());
        put_reg(&mut a, abrm::TIMESTAMP_INCREMENT, &1u64.to_le_bytes());
        let mut registers = RegisterMap::new();
        registers.add_block(
            0,
            a,
            vec![
                range(abrm::USER_DEFINED_NAME),
                abrm::DEVICE_CONFIGURATION.offset as usize..abrm::TIMESTAMP.offset as usize,
                range(abrm::TIMESTAMP_LATCH),
                range(abrm::ACCESS_PRIVILEGE),
            ],
        );

        let mut s = vec![0u8; 0x44];
        put_reg(
            &mut s,
            sbrm::U3V_VERSION,
            &Version { major: 1, minor: 0 }.to_u32().to_le_bytes(),
        );
        put_reg(
            &mut s,
            sbrm::MAXIMUM_COMMAND_TRANSFER_LENGTH,
            &layout::MAX_TRANSFER_LENGTH.to_le_bytes(),
        );
        put_reg(
            &mut s,
            sbrm::MAXIMUM_ACKNOWLEDGE_TRANSFER_LENGTH,
            &layout::MAX_TRANSFER_LENGTH.to_le_bytes(),
        );
        put_reg(&mut s, sbrm::NUMBER_OF_STREAM_CHANNELS, &1u32.to_le_bytes());
        put_reg(&mut s, sbrm::SIRM_ADDRESS, &layout::SIRM_ADDRESS.to_le_bytes());
        put_reg(&mut s, sbrm::SIRM_LENGTH, &0x30u32.to_le_bytes());
        registers.add_block(layout::SBRM_ADDRESS, s, vec![range(sbrm::U3VCP_CONFIGURATION)]);

        let mut si = vec![0u8; 0x30];
        put_reg(
            &mut si,
            sirm::SI_INFO,
            &(6u32 << sirm::INFO_ALIGNMENT_SHIFT).to_le_bytes(),
        ); // 64-byte alignment
        put_reg(
            &mut si,
            sirm::SI_REQUIRED_LEADER_SIZE,
            &(crate::stream::IMAGE_LEADER_LEN as u32).to_le_bytes(),
        );
        put_reg(
            &mut si,
            sirm::SI_REQUIRED_TRAILER_SIZE,
            &(crate::stream::IMAGE_TRAILER_LEN as u32).to_le_bytes(),
        );
        registers.add_block(layout::SIRM_ADDRESS, si, vec![range(sirm::SI_CONTROL), 0x18..0x30]);

        let entry = ManifestEntry {
            file_version: FileVersion {
                major: 1,
                minor: 0,
                subminor: 0,
            },
            file_format_info: ManifestEntry::format_info_with_type(0, file_type),
            address: layout::GENICAM_FILE_ADDRESS,
            size: genicam_file.len() as u64,
            sha1: [0; 20],
        };
        registers.add_block(layout::MANIFEST_TABLE_ADDRESS, manifest::encode_table(&[entry]), vec![]);
        if !genicam_file.is_empty() {
            registers.add_block(layout::GENICAM_FILE_ADDRESS, genicam_file, vec![]);
        }
        Ok(Self {
            registers,
            faults: Faults::default(),
            counters: EmulatorCounters::default(),
            acks: VecDeque::new(),
            queued: VecDeque::new(),
            device_transfers: VecDeque::new(),
            write_hook: None,
        })
    }

    /// Queues bytes the device will send on the stream endpoint (one transfer: a leader, a payload
    /// piece or a trailer).
    pub fn push_stream_transfer(&mut self, bytes: Vec<u8>) {
        self.device_transfers.push_back(bytes);
    }

    /// Stream transfers the device has queued and the host has not read yet (for a bounded producer).
    pub fn stream_transfers_pending(&self) -> usize {
        self.device_transfers.len()
    }

    /// Drops every stream transfer the device has queued (acquisition stop, stream disable).
    pub fn clear_stream_transfers(&mut self) {
        self.device_transfers.clear();
    }

    fn respond(&mut self, cmd: &CommandPacket<'_>) -> AckPacket<'static> {
        let status_ack = |status: Status, ack| AckPacket {
            status,
            request_id: cmd.request_id,
            ack,
        };
        if let Some(status) = self.faults.next_status.take() {
            let ack = match cmd.command {
                Command::ReadMem { .. } => Ack::ReadMem { data: &[] },
                Command::WriteMem { .. } => Ack::WriteMem { bytes_written: Some(0) },
            };
            return status_ack(status, ack);
        }
        match cmd.command {
            Command::ReadMem { .. } => status_ack(Status::SUCCESS, Ack::ReadMem { data: &[] }),
            Command::WriteMem { address, data } => match self.write(address, data) {
                Ok(()) => status_ack(
                    Status::SUCCESS,
                    Ack::WriteMem {
                        bytes_written: Some(data.len() as u16),
                    },
                ),
                Err(s) => status_ack(s, Ack::WriteMem { bytes_written: Some(0) }),
            },
        }
    }

    fn write(&mut self, address: u64, data: &[u8]) -> Result<(), Status> {
        let action = match self.write_hook.as_mut() {
            Some(WriteHook(hook)) => hook(&mut self.registers, address, data)?,
            None => HookAction::Write,
        };
        match action {
            HookAction::Write => self.registers.write(address, data),
            HookAction::Done => Ok(()),
        }
    }

    fn check_connected(&self) -> Result<(), TransportError> {
        if self.faults.disconnected {
            Err(TransportError::Disconnected)
        } else {
            Ok(())
        }
    }
}

impl Transport for EmulatedDevice {
    fn control_out(&mut self, data: &[u8], _timeout: Duration) -> Result<(), TransportError> {
        self.check_connected()?;
        if data.len() > layout::MAX_TRANSFER_LENGTH as usize {
            // Larger than the device's maximum command transfer: a real device would not accept it.
            self.counters.malformed_commands += 1;
            return Ok(());
        }
        let Ok(cmd) = CommandPacket::decode(data) else {
            self.counters.malformed_commands += 1;
            return Ok(());
        };
        self.counters.commands += 1;
        let mut extra_pending = 0;
        if let Some(r) = self.faults.random.as_mut() {
            let (busy, pending, invalid) = (r.busy_ppm, r.pending_ack_ppm, r.invalid_address_ppm);
            if self.faults.next_status.is_none() && r.draw_ppm(busy) {
                self.faults.next_status = Some(Status::BUSY);
                self.counters.injected_busy += 1;
            } else if self.faults.next_status.is_none() && r.draw_ppm(invalid) {
                self.faults.next_status = Some(Status::INVALID_ADDRESS);
                self.counters.injected_invalid_address += 1;
            } else if r.draw_ppm(pending) {
                extra_pending = 1;
                self.counters.injected_pending_acks += 1;
            }
        }
        for _ in 0..self.faults.pending_acks + extra_pending {
            let p = AckPacket {
                status: Status::SUCCESS,
                request_id: cmd.request_id,
                ack: Ack::Pending {
                    timeout_ms: self.faults.pending_timeout_ms,
                },
            };
            self.acks.push_back(p.to_vec().expect("a pending ack always encodes"));
        }
        let ack = self.respond(&cmd);
        let bytes = match (ack.status.is_success(), cmd.command) {
            // READMEM data borrows the register map, so it is encoded here rather than in `respond`.
            (true, Command::ReadMem { address, count }) => match self.registers.read(address, count as usize) {
                Ok(data) => AckPacket {
                    ack: Ack::ReadMem { data },
                    ..ack
                }
                .to_vec(),
                Err(s) => AckPacket { status: s, ..ack }.to_vec(),
            },
            _ => ack.to_vec(),
        };
        self.acks.push_back(bytes.expect("acks of at most 1024 bytes encode"));
        Ok(())
    }

    fn control_in(&mut self, buf: &mut [u8], _timeout: Duration) -> Result<usize, TransportError> {
        self.check_connected()?;
        let ack = self.acks.pop_front().ok_or(TransportError::Timeout {
            endpoint: Endpoint::ControlIn,
        })?;
        if ack.len() > buf.len() {
            return Err(TransportError::Overflow {
                endpoint: Endpoint::ControlIn,
                capacity: buf.len(),
            });
        }
        buf[..ack.len()].copy_from_slice(&ack);
        Ok(ack.len())
    }

    fn stream_submit(&mut self, buffer: Vec<u8>) -> Result<(), TransportError> {
        self.check_connected()?;
        self.queued.push_back(buffer);
        Ok(())
    }

    fn stream_reap(&mut self, _timeout: Duration) -> Result<Completion, TransportError> {
        self.check_connected()?;
        if self.queued.is_empty() {
            return Err(TransportError::NothingQueued {
                endpoint: Endpoint::StreamIn,
            });
        }
        if self.faults.stream_stalled {
            let buffer = self.queued.pop_front().expect("checked non-empty");
            return Ok(Completion {
                buffer,
                len: 0,
                result: Err(TransportError::Stall {
                    endpoint: Endpoint::StreamIn,
                }),
            });
        }
        let data = self.device_transfers.pop_front().ok_or(TransportError::Timeout {
            endpoint: Endpoint::StreamIn,
        })?;
        let mut buffer = self.queued.pop_front().expect("checked non-empty");
        let cap = buffer.len();
        let len = data.len().min(cap);
        buffer[..len].copy_from_slice(&data[..len]);
        let result = if data.len() > cap {
            Err(TransportError::Overflow {
                endpoint: Endpoint::StreamIn,
                capacity: cap,
            })
        } else {
            Ok(())
        };
        Ok(Completion { buffer, len, result })
    }

    fn stream_cancel_all(&mut self) -> Vec<Vec<u8>> {
        self.queued.drain(..).collect()
    }

    fn clear_halt(&mut self, endpoint: Endpoint) -> Result<(), TransportError> {
        self.check_connected()?;
        if endpoint == Endpoint::StreamIn {
            self.faults.stream_stalled = false;
        }
        Ok(())
    }
}

#[cfg(feature = "std")]
pub use shared::SharedDevice;

#[cfg(feature = "std")]
mod shared {
    use std::sync::{Arc, Mutex, MutexGuard};
    use std::time::Instant;

    use super::*;

    /// Longest sleep between two looks at the device while [`SharedDevice::stream_reap`] waits.
    const MAX_POLL: Duration = Duration::from_micros(200);

    /// The in-process transport to an [`EmulatedDevice`] that others share: a producer pushing stream
    /// transfers and flipping faults (hil-sim), as with the USB/IP server, but without the socket.
    /// Every call locks the device only for the operation itself; [`Transport::stream_reap`] waits
    /// (short sleeps, 10 us doubling up to 200 us) with the lock released, so the producer can push
    /// while the host waits.
    #[derive(Debug, Clone)]
    pub struct SharedDevice {
        device: Arc<Mutex<EmulatedDevice>>,
    }

    impl SharedDevice {
        pub fn new(device: Arc<Mutex<EmulatedDevice>>) -> Self {
            Self { device }
        }

        /// The shared device.
        pub fn device(&self) -> &Arc<Mutex<EmulatedDevice>> {
            &self.device
        }

        fn lock(&self) -> MutexGuard<'_, EmulatedDevice> {
            self.device.lock().unwrap_or_else(|e| e.into_inner())
        }
    }

    impl Transport for SharedDevice {
        fn control_out(&mut self, data: &[u8], timeout: Duration) -> Result<(), TransportError> {
            self.lock().control_out(data, timeout)
        }

        /// The emulator answers a command while it takes it, so an acknowledge is there at once or
        /// never: no waiting.
        fn control_in(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize, TransportError> {
            self.lock().control_in(buf, timeout)
        }

        fn stream_submit(&mut self, buffer: Vec<u8>) -> Result<(), TransportError> {
            self.lock().stream_submit(buffer)
        }

        fn stream_reap(&mut self, timeout: Duration) -> Result<Completion, TransportError> {
            let t0 = Instant::now();
            let mut wait = Duration::from_micros(10);
            loop {
                match self.lock().stream_reap(Duration::ZERO) {
                    Err(TransportError::Timeout { .. }) => {}
                    r => return r,
                }
                let left = timeout.saturating_sub(t0.elapsed());
                if left.is_zero() {
                    return Err(TransportError::Timeout {
                        endpoint: Endpoint::StreamIn,
                    });
                }
                std::thread::sleep(wait.min(left));
                wait = (wait * 2).min(MAX_POLL);
            }
        }

        fn stream_cancel_all(&mut self) -> Vec<Vec<u8>> {
            self.lock().stream_cancel_all()
        }

        fn clear_halt(&mut self, endpoint: Endpoint) -> Result<(), TransportError> {
            self.lock().clear_halt(endpoint)
        }
    }

    #[cfg(test)]
    mod tests {
        use super::*;
        use crate::registers::{abrm, decode_string};
        use crate::transport::ControlClient;

        fn shared() -> Arc<Mutex<EmulatedDevice>> {
            let id = DeviceIdentity {
                manufacturer_name: "specfuse".into(),
                model_name: "SF-VIS".into(),
                family_name: "xiSpec-like".into(),
                device_version: "1.0".into(),
                manufacturer_info: "emulated".into(),
                serial_number: "SF-VIS-0001".into(),
                user_defined_name: "left".into(),
            };
            let d = EmulatedDevice::new(&id, b"<RegisterDescription/>".to_vec(), FileType::UncompressedXml).unwrap();
            Arc::new(Mutex::new(d))
        }

        #[test]
        fn control_goes_through_the_shared_device() {
            let dev = shared();
            let mut c = ControlClient::new(SharedDevice::new(Arc::clone(&dev)), Duration::from_millis(100));
            let mut serial = [0u8; 64];
            c.read_mem(abrm::SERIAL_NUMBER.offset, &mut serial).unwrap();
            assert_eq!(decode_string(&serial, "Serial_Number").unwrap(), "SF-VIS-0001");
            assert_eq!(dev.lock().unwrap().counters.commands, 1);
        }

        #[test]
        fn reap_waits_unlocked_until_the_producer_pushes_or_the_timeout() {
            let dev = shared();
            let mut t = SharedDevice::new(Arc::clone(&dev));
            assert_eq!(
                t.stream_reap(Duration::from_millis(5)).unwrap_err(),
                TransportError::NothingQueued {
                    endpoint: Endpoint::StreamIn
                }
            );
            t.stream_submit(vec![0u8; 16]).unwrap();
            // Nothing to send: a timeout after (about) the timeout, the buffer stays queued.
            let t0 = Instant::now();
            assert_eq!(
                t.stream_reap(Duration::from_millis(20)).unwrap_err(),
                TransportError::Timeout {
                    endpoint: Endpoint::StreamIn
                }
            );
            let waited = t0.elapsed();
            assert!(
                waited >= Duration::from_millis(20) && waited < Duration::from_secs(2),
                "{waited:?}"
            );
            // A producer pushes while the host waits: it must get the lock (the reap does not hold it).
            let producer = {
                let dev = Arc::clone(&dev);
                std::thread::spawn(move || {
                    std::thread::sleep(Duration::from_millis(30));
                    dev.lock().unwrap().push_stream_transfer(vec![7u8; 10]);
                })
            };
            let t0 = Instant::now();
            let c = t.stream_reap(Duration::from_secs(5)).unwrap();
            assert!(t0.elapsed() < Duration::from_secs(1), "{:?}", t0.elapsed());
            producer.join().unwrap();
            assert_eq!((c.len, c.buffer.len(), c.result), (10, 16, Ok(())));
            assert_eq!(&c.buffer[..10], &[7u8; 10]);
            // Faults flipped from outside are seen at once.
            t.stream_submit(c.buffer).unwrap();
            dev.lock().unwrap().faults.stream_stalled = true;
            let c = t.stream_reap(Duration::from_secs(5)).unwrap();
            assert!(matches!(c.result, Err(TransportError::Stall { .. })));
            t.clear_halt(Endpoint::StreamIn).unwrap();
            assert!(!dev.lock().unwrap().faults.stream_stalled);
            dev.lock().unwrap().faults.disconnected = true;
            assert_eq!(t.stream_submit(vec![0u8; 4]).unwrap_err(), TransportError::Disconnected);
            assert_eq!(t.stream_cancel_all().len(), 0);
        }
    }
}
