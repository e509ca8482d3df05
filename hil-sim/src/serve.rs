//! `hil-sim serve`: the two emulated cameras (VIS and NIR) of the rig as USB3 Vision devices on one
//! USB/IP server ([`specfuse_u3v::usbip_server::UsbipServer`]), streaming frames from the scene
//! renderer.
//!
//! Each camera is a [`specfuse_u3v::emulator::EmulatedDevice`] (bootstrap registers, manifest, one
//! uncompressed GenICam XML) plus a small block of SFNC feature registers, documented in [`features`]
//! and named in the XML ([`genicam_xml`]). A producer thread per camera watches the registers:
//!
//! - `AcquisitionStart` (write 1) starts an acquisition at the scene's frame 0; frame `k` of the
//!   acquisition is block id `k + 1` and is `Simulator::raw_frame(camera, k)`, so N fault-free frames
//!   equal `hil-sim render` of N frames with the same scene and seed.
//! - Blocks are produced only while `SI_Control` has stream enable set and the acquisition runs; each is
//!   a leader (52 bytes), the payload in `SI_Payload_Transfer_Size` pieces (one piece if the host left it
//!   0) and a trailer (32 bytes). `AcquisitionStop`, or clearing stream enable, drops queued blocks.
//! - Frames are rendered lazily: the next one only when less than one block is still queued, so at most
//!   about two blocks per camera are in memory.
//! - With `frames_per_acquisition` set, the acquisition ends by itself after that many blocks.
//!
//! Virtual clock: block `k` has timestamp `offset + k * 33_333_333` ns (30 frames/s); VIS offset 0, NIR
//! offset 250 µs (a fixed per-device offset; drift and trigger latency are not modelled yet).
//!
//! Faults ([`FaultSpec`], `--fault SPEC`, repeatable; [`parse_fault`] documents the syntax) apply to both
//! cameras, each with its own random stream seeded by `ServeOptions::seed` and the camera. Stream faults
//! are decided per block, at most one per block (an `at=blockN` spec first, else the first random spec
//! that fires, in command-line order); `at=blockN` fires once per serve, on the first acquisition that
//! reaches block N, on both cameras. Stall and disconnect
//! wait until the host has read everything queued, so they fall between blocks; both discard block N
//! (a stall halts the endpoint until CLEAR_FEATURE(ENDPOINT_HALT); a disconnect drops the link, and
//! 0.5 s later the camera re-enumerates with the same serial, acquisition stopped and stream disabled).
//! Control faults (pending-ack, busy) are drawn per GenCP command by the emulator
//! ([`specfuse_u3v::emulator::RandomControlFaults`]). Every injection is recorded ([`Injection`],
//! [`Served::injections`]; control ones in the device's `EmulatorCounters`).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::{self, JoinHandle};
use std::time::Duration;

use anyhow::{Context, Result};
use specfuse_core::pipeline::Camera;
use specfuse_u3v::emulator::{layout, DeviceIdentity, EmulatedDevice, RandomControlFaults};
use specfuse_u3v::gencp::Status;
use specfuse_u3v::manifest::FileType;
use specfuse_u3v::pfnc::{self, PixelFormat};
use specfuse_u3v::registers::sirm;
use specfuse_u3v::stream::{ImageInfo, Leader, LeaderPayload, Trailer, IMAGE_LEADER_LEN, IMAGE_TRAILER_LEN};
use specfuse_u3v::usbip_server::{ServedDevice, ServerHandle, UsbipServer};

use crate::render::Simulator;
use crate::rng::Rng;

/// The SFNC feature registers of an emulated camera (device addresses, u32 little endian each).
pub mod features {
    /// Base of the feature block.
    pub const BASE: u64 = 0x0004_0000;
    /// `Width` (RO): active-area width, pixels.
    pub const WIDTH: u64 = BASE;
    /// `Height` (RO): active-area height, pixels.
    pub const HEIGHT: u64 = BASE + 0x04;
    /// `PixelFormat` (RW): PFNC code, Mono16 (default) or Mono10p; anything else reverts to Mono16.
    pub const PIXEL_FORMAT: u64 = BASE + 0x08;
    /// `PayloadSize` (RO): bytes of one image payload in the current pixel format.
    pub const PAYLOAD_SIZE: u64 = BASE + 0x0C;
    /// `AcquisitionStart` (WO command): write 1.
    pub const ACQUISITION_START: u64 = BASE + 0x10;
    /// `AcquisitionStop` (WO command): write 1.
    pub const ACQUISITION_STOP: u64 = BASE + 0x14;
    /// `AcquisitionActive` (RO): 1 while an acquisition runs (the SFNC `AcquisitionStatus` of `AcquisitionActive`).
    pub const ACQUISITION_ACTIVE: u64 = BASE + 0x18;
    /// Size of the block.
    pub const LEN: usize = 0x1C;
}

/// Nominal frame period of the virtual clock, ns.
pub const FRAME_PERIOD_NS: u64 = 33_333_333;

/// `hil-sim serve` options.
#[derive(Debug, Clone, Default)]
pub struct ServeOptions {
    /// Blocks per acquisition before the device stops by itself (None: until AcquisitionStop).
    pub frames_per_acquisition: Option<u64>,
    /// Injected faults (none: a fault-free device).
    pub faults: Vec<FaultSpec>,
    /// Seed of the fault streams.
    pub seed: u64,
}

/// What a fault does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FaultKind {
    /// One payload transfer of the block is not sent.
    DropPayload,
    /// One payload transfer is sent with only its first half.
    TruncatePayload,
    /// The block's leader is not sent.
    LoseLeader,
    /// The block's leader is sent twice.
    DupLeader,
    /// The trailer carries this status (DATA_DISCARDED or DATA_OVERRUN) instead of SUCCESS.
    TrailerStatus(Status),
    /// The stream endpoint halts before the block (the block is discarded).
    Stall,
    /// A PENDING_ACK before a command's acknowledge.
    PendingAck,
    /// A command answered BUSY, not executed.
    Busy,
    /// The device unplugs before the block and re-enumerates 0.5 s later.
    Disconnect,
}

/// When a fault fires.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Trigger {
    /// With this probability per block (stream faults) or per command (control faults).
    Chance(f64),
    /// Once, at this block id.
    AtBlock(u64),
}

/// One `--fault` spec.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FaultSpec {
    pub kind: FaultKind,
    pub trigger: Trigger,
}

/// Parses a `--fault` spec: `KIND[:ARG]:TRIGGER` with TRIGGER `p=F` (0 <= F <= 1) or `at=blockN` (N >= 1).
/// Kinds: `drop-payload`, `truncate-payload`, `lose-leader`, `dup-leader`, `trailer-status:discarded`,
/// `trailer-status:overrun`, `stall`, `disconnect` (block faults: `p=` or `at=`); `pending-ack`, `busy`
/// (per command: `p=` only).
pub fn parse_fault(spec: &str) -> Result<FaultSpec> {
    const KINDS: &str = "drop-payload, truncate-payload, lose-leader, dup-leader, trailer-status:discarded|overrun, \
                         stall, disconnect (p=F or at=blockN), pending-ack, busy (p=F)";
    let bad = |why: String| anyhow::anyhow!("--fault {spec:?}: {why} (kinds: {KINDS}; e.g. drop-payload:p=0.05)");
    let parts: Vec<&str> = spec.trim().split(':').collect();
    let (name, arg, trig) = match parts.as_slice() {
        [n, t] => (*n, None, *t),
        [n, a, t] => (*n, Some(*a), *t),
        _ => return Err(bad("expected KIND[:ARG]:p=F or KIND:at=blockN".into())),
    };
    let kind = match (name, arg) {
        ("drop-payload", None) => FaultKind::DropPayload,
        ("truncate-payload", None) => FaultKind::TruncatePayload,
        ("lose-leader", None) => FaultKind::LoseLeader,
        ("dup-leader", None) => FaultKind::DupLeader,
        ("trailer-status", Some("discarded")) => FaultKind::TrailerStatus(Status::DATA_DISCARDED),
        ("trailer-status", Some("overrun")) => FaultKind::TrailerStatus(Status::DATA_OVERRUN),
        ("trailer-status", a) => return Err(bad(format!("trailer-status needs discarded or overrun, got {a:?}"))),
        ("stall", None) => FaultKind::Stall,
        ("disconnect", None) => FaultKind::Disconnect,
        ("pending-ack", None) => FaultKind::PendingAck,
        ("busy", None) => FaultKind::Busy,
        (n, Some(a)) if !n.is_empty() => return Err(bad(format!("{n} takes no argument, got {a:?}"))),
        (n, _) => return Err(bad(format!("unknown fault kind {n:?}"))),
    };
    let trigger = if let Some(p) = trig.strip_prefix("p=") {
        let p: f64 = p.parse().map_err(|_| bad(format!("{p:?} is not a probability")))?;
        if !(0.0..=1.0).contains(&p) {
            return Err(bad(format!("probability {p} outside 0..=1")));
        }
        Trigger::Chance(p)
    } else if let Some(n) = trig.strip_prefix("at=block") {
        let n: u64 = n.parse().map_err(|_| bad(format!("{n:?} is not a block number")))?;
        if n == 0 {
            return Err(bad("block ids start at 1".into()));
        }
        if matches!(kind, FaultKind::PendingAck | FaultKind::Busy) {
            return Err(bad("pending-ack and busy are drawn per command: use p=F".into()));
        }
        Trigger::AtBlock(n)
    } else {
        return Err(bad(format!("trigger {trig:?} is neither p=F nor at=blockN")));
    };
    Ok(FaultSpec { kind, trigger })
}

/// One injected stream fault: the acquisition (`generation`, counted from 1 per camera), block and kind.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Injection {
    pub generation: u64,
    pub block_id: u64,
    pub kind: FaultKind,
}

/// Per-camera fault state of the producer.
struct FaultPlan {
    specs: Vec<FaultSpec>,
    fired: Vec<bool>,
    rng: Rng,
    log: Arc<Mutex<Vec<Injection>>>,
}

impl FaultPlan {
    /// The stream fault of block `block_id` (draws once per block spec, so the stream is reproducible).
    /// An `at=blockN` spec wins over the random ones, so both cameras see it at the same block.
    fn decide(&mut self, block_id: u64) -> Option<FaultKind> {
        let mut at = None;
        let mut chance = None;
        for (i, f) in self.specs.iter().enumerate() {
            match f.trigger {
                _ if matches!(f.kind, FaultKind::PendingAck | FaultKind::Busy) => {}
                Trigger::Chance(p) => {
                    if self.rng.uniform() < p && chance.is_none() {
                        chance = Some(f.kind);
                    }
                }
                Trigger::AtBlock(n) => {
                    if n == block_id && !self.fired[i] && at.is_none() {
                        self.fired[i] = true;
                        at = Some(f.kind);
                    }
                }
            }
        }
        at.or(chance)
    }
}

fn ppm(p: f64) -> u32 {
    (p * 1e6).round().clamp(0.0, 1e6) as u32
}

/// Bus ids of the two cameras on the server.
pub const VIS_BUSID: &str = "1-1";
pub const NIR_BUSID: &str = "1-2";

/// Model name of an emulated camera (the edge identifies the cameras by the `VIS` / `NIR` in it).
pub fn model_name(c: Camera) -> &'static str {
    match c {
        Camera::Vis => "specfuse-sim VIS 4x4",
        Camera::Nir => "specfuse-sim NIR 5x5",
    }
}

/// The GenICam XML of an emulated camera: the SFNC features above, the identity strings in the ABRM.
pub fn genicam_xml(c: Camera) -> String {
    let int_reg = |name: &str, addr: u64, access: &str| {
        format!(
            "  <IntReg Name=\"{name}\"><Address>{addr:#x}</Address><Length>4</Length><AccessMode>{access}</AccessMode>\
             <pPort>Device</pPort><Sign>Unsigned</Sign><Endianess>LittleEndian</Endianess></IntReg>\n"
        )
    };
    let string_reg = |name: &str, addr: u64| {
        format!(
            "  <StringReg Name=\"{name}\"><Address>{addr:#x}</Address><Length>64</Length><AccessMode>RO</AccessMode>\
             <pPort>Device</pPort></StringReg>\n"
        )
    };
    let command = |name: &str, reg: &str| {
        format!("  <Command Name=\"{name}\"><pValue>{reg}</pValue><CommandValue>1</CommandValue></Command>\n")
    };
    let mut x = format!(
        "<?xml version=\"1.0\" encoding=\"utf-8\"?>\n<RegisterDescription ModelName=\"{}\" VendorName=\"specfuse\" \
         StandardNameSpace=\"None\" SchemaMajorVersion=\"1\" SchemaMinorVersion=\"1\" SchemaSubMinorVersion=\"0\" \
         MajorVersion=\"1\" MinorVersion=\"0\" SubMinorVersion=\"0\" ProductGuid=\"00000000-0000-0000-0000-000000000000\" \
         VersionGuid=\"00000000-0000-0000-0000-000000000000\" xmlns=\"http://www.genicam.org/GenApi/Version_1_1\">\n",
        model_name(c)
    );
    x += &string_reg("DeviceVendorName", 0x0004);
    x += &string_reg("DeviceModelName", 0x0044);
    x += &string_reg("DeviceSerialNumber", 0x0144);
    x += &int_reg("Width", features::WIDTH, "RO");
    x += &int_reg("Height", features::HEIGHT, "RO");
    x += &format!(
        "  <Enumeration Name=\"PixelFormat\"><EnumEntry Name=\"Mono16\"><Value>{:#x}</Value></EnumEntry>\
         <EnumEntry Name=\"Mono10p\"><Value>{:#x}</Value></EnumEntry><pValue>PixelFormatReg</pValue></Enumeration>\n",
        PixelFormat::MONO16.0,
        PixelFormat::MONO10P.0
    );
    x += &int_reg("PixelFormatReg", features::PIXEL_FORMAT, "RW");
    x += &int_reg("PayloadSize", features::PAYLOAD_SIZE, "RO");
    x += &command("AcquisitionStart", "AcquisitionStartReg");
    x += &int_reg("AcquisitionStartReg", features::ACQUISITION_START, "WO");
    x += &command("AcquisitionStop", "AcquisitionStopReg");
    x += &int_reg("AcquisitionStopReg", features::ACQUISITION_STOP, "WO");
    x += &int_reg("AcquisitionActive", features::ACQUISITION_ACTIVE, "RO");
    x += "  <Port Name=\"Device\"/>\n</RegisterDescription>\n";
    x
}

fn size_of(sim: &Simulator, c: Camera) -> (u32, u32) {
    let m = match c {
        Camera::Vis => &sim.vis_cam.model,
        Camera::Nir => &sim.nir_cam.model,
    };
    (m.width as u32, m.height as u32)
}

/// Builds the emulated device of camera `c` (register map, manifest, GenICam XML, feature block).
pub fn emulated_camera(sim: &Simulator, c: Camera) -> Result<EmulatedDevice> {
    let cal = match c {
        Camera::Vis => &sim.vis.cal,
        Camera::Nir => &sim.nir.cal,
    };
    let tag = match c {
        Camera::Vis => "VIS",
        Camera::Nir => "NIR",
    };
    let id = DeviceIdentity {
        manufacturer_name: "specfuse".into(),
        model_name: model_name(c).into(),
        family_name: "xiSpec-like (emulated)".into(),
        device_version: env!("CARGO_PKG_VERSION").into(),
        manufacturer_info: format!("hil-sim scene {}", sim.model.scene.name)
            .chars()
            .take(63)
            .collect(),
        serial_number: format!("SIM-{tag}-{}", cal.sensor_id).chars().take(63).collect(),
        user_defined_name: tag.into(),
    };
    let mut d = EmulatedDevice::new(&id, genicam_xml(c).into_bytes(), FileType::UncompressedXml)
        .context("building the emulated camera")?;
    let (w, h) = size_of(sim, c);
    let mut block = vec![0u8; features::LEN];
    let mut put = |addr: u64, v: u32| {
        let o = (addr - features::BASE) as usize;
        block[o..o + 4].copy_from_slice(&v.to_le_bytes());
    };
    put(features::WIDTH, w);
    put(features::HEIGHT, h);
    put(features::PIXEL_FORMAT, PixelFormat::MONO16.0);
    let rw = |addr: u64| (addr - features::BASE) as usize..(addr - features::BASE) as usize + 4;
    d.registers.add_block(
        features::BASE,
        block,
        vec![
            rw(features::PIXEL_FORMAT),
            rw(features::ACQUISITION_START),
            rw(features::ACQUISITION_STOP),
        ],
    );
    update_payload_size(&mut d, PixelFormat::MONO16, w, h);
    Ok(d)
}

fn read_u32(d: &EmulatedDevice, addr: u64) -> u32 {
    d.registers
        .read(addr, 4)
        .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .unwrap_or(0)
}

fn poke_u32(d: &mut EmulatedDevice, addr: u64, v: u32) {
    let _ = d.registers.poke(addr, &v.to_le_bytes());
}

fn update_payload_size(d: &mut EmulatedDevice, f: PixelFormat, w: u32, h: u32) -> usize {
    let n = pfnc::image_size_bytes(f, w, h, 0).unwrap_or(0);
    poke_u32(d, features::PAYLOAD_SIZE, n as u32);
    let _ = d.registers.poke(
        layout::SIRM_ADDRESS + sirm::SI_REQUIRED_PAYLOAD_SIZE.offset,
        &(n as u64).to_le_bytes(),
    );
    n
}

/// The transfers of one block: leader, payload pieces of `transfer_size` (all of it if 0), trailer.
pub fn block_transfers(
    block_id: u64,
    timestamp: u64,
    format: PixelFormat,
    width: u32,
    height: u32,
    pixels: &[u16],
    transfer_size: usize,
) -> Result<Vec<Vec<u8>>> {
    let leader = Leader {
        block_id,
        payload: LeaderPayload::Image(ImageInfo {
            timestamp,
            pixel_format: format,
            size_x: width,
            size_y: height,
            offset_x: 0,
            offset_y: 0,
            padding_x: 0,
        }),
    };
    let mut l = vec![0u8; IMAGE_LEADER_LEN];
    leader.encode_into(&mut l)?;
    let n = pfnc::image_size_bytes(format, width, height, 0)?;
    let mut payload = vec![0u8; n];
    pfnc::mono_from_u16(pixels, format, width, height, 0, &mut payload)?;
    let mut out = vec![l];
    if transfer_size == 0 || transfer_size >= n {
        out.push(payload);
    } else {
        out.extend(payload.chunks(transfer_size).map(<[u8]>::to_vec));
    }
    out.push(trailer_bytes(block_id, Status::SUCCESS, n as u64, height)?);
    Ok(out)
}

/// An image trailer.
pub fn trailer_bytes(block_id: u64, status: Status, valid_payload_size: u64, height: u32) -> Result<Vec<u8>> {
    let trailer = Trailer {
        block_id,
        status,
        valid_payload_size,
        size_y: Some(height),
        chunk_layout_id: None,
    };
    let mut t = vec![0u8; IMAGE_TRAILER_LEN];
    trailer.encode_into(&mut t)?;
    Ok(t)
}

/// Applies a block fault to the block's transfers (leader first, trailer last).
fn apply_block_fault(kind: FaultKind, t: &mut Vec<Vec<u8>>, block_id: u64, height: u32, rng: &mut Rng) -> Result<()> {
    let pieces = t.len() - 2;
    let pick = 1 + (rng.next_u64() % pieces.max(1) as u64) as usize;
    match kind {
        FaultKind::DropPayload => {
            t.remove(pick);
        }
        FaultKind::TruncatePayload => {
            let n = t[pick].len();
            t[pick].truncate(n / 2);
        }
        FaultKind::LoseLeader => {
            t.remove(0);
        }
        FaultKind::DupLeader => {
            let l = t[0].clone();
            t.insert(1, l);
        }
        FaultKind::TrailerStatus(status) => {
            let valid: usize = t[1..t.len() - 1].iter().map(Vec::len).sum();
            let last = t.len() - 1;
            t[last] = trailer_bytes(block_id, status, valid as u64, height)?;
        }
        FaultKind::Stall | FaultKind::Disconnect | FaultKind::PendingAck | FaultKind::Busy => {}
    }
    Ok(())
}

/// The device comes back after an unplug: same identity, acquisition stopped, stream disabled.
fn reenumerate(d: &mut EmulatedDevice) {
    d.faults.disconnected = false;
    d.faults.stream_stalled = false;
    d.clear_stream_transfers();
    for a in [
        features::ACQUISITION_START,
        features::ACQUISITION_STOP,
        features::ACQUISITION_ACTIVE,
    ] {
        poke_u32(d, a, 0);
    }
    poke_u32(d, layout::SIRM_ADDRESS + sirm::SI_CONTROL.offset, 0);
}

/// Watches one camera's registers and feeds its stream endpoint until `stop`.
fn producer(
    sim: Arc<Simulator>,
    c: Camera,
    dev: Arc<Mutex<EmulatedDevice>>,
    opts: ServeOptions,
    mut plan: FaultPlan,
    stop: Arc<AtomicBool>,
) {
    let (w, h) = size_of(&sim, c);
    let offset_ns = match c {
        Camera::Vis => 0,
        Camera::Nir => 250_000,
    };
    let mut active = false;
    let mut generation = 0u64;
    let mut k = 0u64;
    let mut per_block = 3usize;
    // The fault decided for (generation, block id): drawn once, kept while the producer waits.
    let mut decided: Option<(u64, u64, Option<FaultKind>)> = None;
    while !stop.load(Ordering::Relaxed) {
        let (format, transfer_size, want) = {
            let mut d = dev.lock().unwrap_or_else(|e| e.into_inner());
            let enabled =
                read_u32(&d, layout::SIRM_ADDRESS + sirm::SI_CONTROL.offset) & sirm::CONTROL_STREAM_ENABLE != 0;
            // A Stop then a Start written since the last turn: the acquisition restarts.
            if read_u32(&d, features::ACQUISITION_STOP) != 0 {
                poke_u32(&mut d, features::ACQUISITION_STOP, 0);
                d.clear_stream_transfers();
                active = false;
            }
            if read_u32(&d, features::ACQUISITION_START) != 0 {
                poke_u32(&mut d, features::ACQUISITION_START, 0);
                d.clear_stream_transfers();
                active = true;
                generation += 1;
                k = 0;
            }
            if !enabled && d.stream_transfers_pending() > 0 {
                d.clear_stream_transfers();
            }
            if active && opts.frames_per_acquisition.is_some_and(|n| k >= n) && d.stream_transfers_pending() == 0 {
                active = false;
            }
            poke_u32(&mut d, features::ACQUISITION_ACTIVE, active.into());
            let mut format = PixelFormat(read_u32(&d, features::PIXEL_FORMAT));
            if format != PixelFormat::MONO16 && format != PixelFormat::MONO10P {
                format = PixelFormat::MONO16;
                poke_u32(&mut d, features::PIXEL_FORMAT, format.0);
            }
            update_payload_size(&mut d, format, w, h);
            let ts = read_u32(&d, layout::SIRM_ADDRESS + sirm::SI_PAYLOAD_TRANSFER_SIZE.offset) as usize;
            let more = opts.frames_per_acquisition.is_none_or(|n| k < n);
            let want = active && enabled && more && d.stream_transfers_pending() < per_block;
            (format, ts, want)
        };
        if !want {
            thread::sleep(Duration::from_millis(1));
            continue;
        }
        let block_id = k + 1;
        if decided.is_none_or(|(g, b, _)| g != generation || b != block_id) {
            decided = Some((generation, block_id, plan.decide(block_id)));
        }
        let fault = decided.and_then(|d| d.2);
        if let Some(kind @ (FaultKind::Stall | FaultKind::Disconnect)) = fault {
            let mut d = dev.lock().unwrap_or_else(|e| e.into_inner());
            if d.stream_transfers_pending() > 0 {
                drop(d);
                thread::sleep(Duration::from_millis(1));
                continue;
            }
            plan.log.lock().unwrap_or_else(|e| e.into_inner()).push(Injection {
                generation,
                block_id,
                kind,
            });
            if kind == FaultKind::Stall {
                d.faults.stream_stalled = true;
                k += 1;
                continue;
            }
            d.faults.disconnected = true;
            d.clear_stream_transfers();
            drop(d);
            thread::sleep(Duration::from_millis(500));
            reenumerate(&mut dev.lock().unwrap_or_else(|e| e.into_inner()));
            active = false;
            continue;
        }
        let gen = generation;
        let frame = sim.raw_frame(c, k);
        let ts = offset_ns + k * FRAME_PERIOD_NS;
        let transfers = match block_transfers(k + 1, ts, format, w, h, &frame.data, transfer_size).and_then(|mut t| {
            if let Some(kind) = fault {
                apply_block_fault(kind, &mut t, block_id, h, &mut plan.rng)?;
            }
            Ok(t)
        }) {
            Ok(t) => t,
            Err(e) => {
                eprintln!("hil-sim serve: {c:?} block {}: {e:#}", k + 1);
                thread::sleep(Duration::from_millis(10));
                continue;
            }
        };
        per_block = transfers.len();
        let mut d = dev.lock().unwrap_or_else(|e| e.into_inner());
        // An AcquisitionStart / Stop written while rendering is handled on the next turn; a restart
        // already seen there discards this block (`generation` changed only under the lock above).
        if gen == generation && read_u32(&d, features::ACQUISITION_STOP) == 0 {
            for t in transfers {
                d.push_stream_transfer(t);
            }
            if let Some(kind) = fault {
                plan.log.lock().unwrap_or_else(|e| e.into_inner()).push(Injection {
                    generation,
                    block_id,
                    kind,
                });
            }
            k += 1;
        }
    }
}

/// A running `hil-sim serve`: the USB/IP server and the producer threads.
pub struct Served {
    pub server: ServerHandle,
    pub devices: Vec<(Camera, Arc<Mutex<EmulatedDevice>>)>,
    injections: Vec<(Camera, Arc<Mutex<Vec<Injection>>>)>,
    stop: Arc<AtomicBool>,
    producers: Vec<JoinHandle<()>>,
}

impl Served {
    pub fn addr(&self) -> std::net::SocketAddr {
        self.server.addr
    }

    /// The stream faults injected so far into camera `c`'s blocks, in order.
    pub fn injections(&self, c: Camera) -> Vec<Injection> {
        self.injections
            .iter()
            .filter(|(cam, _)| *cam == c)
            .flat_map(|(_, l)| l.lock().unwrap_or_else(|e| e.into_inner()).clone())
            .collect()
    }

    /// Camera `c`'s emulator counters (commands, injected BUSY and PENDING_ACKs).
    pub fn emulator_counters(&self, c: Camera) -> specfuse_u3v::emulator::EmulatorCounters {
        self.devices
            .iter()
            .find(|(cam, _)| *cam == c)
            .map(|(_, d)| d.lock().unwrap_or_else(|e| e.into_inner()).counters)
            .unwrap_or_default()
    }

    /// Unplugs camera `c` now and re-enumerates it (same serial) after `gone` (blocks meanwhile).
    pub fn unplug(&self, c: Camera, gone: Duration) {
        let Some((_, dev)) = self.devices.iter().find(|(cam, _)| *cam == c) else {
            return;
        };
        {
            let mut d = dev.lock().unwrap_or_else(|e| e.into_inner());
            d.faults.disconnected = true;
            d.clear_stream_transfers();
        }
        thread::sleep(gone);
        reenumerate(&mut dev.lock().unwrap_or_else(|e| e.into_inner()));
    }

    /// Stops the producers, then the server (its handle stops it when dropped).
    pub fn stop(self) {
        drop(self);
    }
}

impl Drop for Served {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for p in self.producers.drain(..) {
            let _ = p.join();
        }
    }
}

/// Starts both cameras on a USB/IP server bound to `listen` (port 0 picks a free port).
pub fn start(sim: Simulator, listen: &str, opts: &ServeOptions) -> Result<Served> {
    let sim = Arc::new(sim);
    let mut devices = Vec::new();
    let mut served = Vec::new();
    for (i, (c, busid)) in [(Camera::Vis, VIS_BUSID), (Camera::Nir, NIR_BUSID)]
        .into_iter()
        .enumerate()
    {
        let mut dev = emulated_camera(&sim, c)?;
        let chance = |k: FaultKind| {
            opts.faults
                .iter()
                .filter(|f| f.kind == k)
                .map(|f| match f.trigger {
                    Trigger::Chance(p) => p,
                    Trigger::AtBlock(_) => 0.0,
                })
                .fold(0.0, f64::max)
        };
        let (busy, pending) = (chance(FaultKind::Busy), chance(FaultKind::PendingAck));
        if busy > 0.0 || pending > 0.0 {
            dev.faults.pending_timeout_ms = 200;
            dev.faults.random = Some(RandomControlFaults {
                state: Rng::new(&[opts.seed, i as u64, 0xC0_47_20_15]).next_u64(),
                busy_ppm: ppm(busy),
                pending_ack_ppm: ppm(pending),
            });
        }
        let d = Arc::new(Mutex::new(dev));
        served.push(ServedDevice::new(busid, 1, 1 + i as u32, Arc::clone(&d)));
        devices.push((c, d));
    }
    let server = UsbipServer::bind(listen, served)
        .with_context(|| format!("binding {listen}"))?
        .spawn()
        .context("starting the USB/IP server")?;
    let stop = Arc::new(AtomicBool::new(false));
    let mut injections = Vec::new();
    let producers = devices
        .iter()
        .enumerate()
        .map(|(i, (c, d))| {
            let (sim, d, s, o, c) = (Arc::clone(&sim), Arc::clone(d), Arc::clone(&stop), opts.clone(), *c);
            let log = Arc::new(Mutex::new(Vec::new()));
            injections.push((c, Arc::clone(&log)));
            let plan = FaultPlan {
                specs: opts.faults.clone(),
                fired: vec![false; opts.faults.len()],
                rng: Rng::new(&[opts.seed, i as u64, 0x5712_EA40]),
                log,
            };
            thread::spawn(move || producer(sim, c, d, o, plan, s))
        })
        .collect();
    Ok(Served {
        server,
        devices,
        injections,
        stop,
        producers,
    })
}

/// `hil-sim serve`: serves until killed. Prints `hil-sim serve: listening on ADDR` once bound.
pub fn serve_forever(sim: Simulator, listen: &str, opts: &ServeOptions) -> Result<()> {
    let scene = sim.model.scene.name.clone();
    let served = start(sim, listen, opts)?;
    println!(
        "hil-sim serve: listening on {} (scene {scene:?}; VIS {VIS_BUSID}, NIR {NIR_BUSID})",
        served.addr()
    );
    use std::io::Write as _;
    let _ = std::io::stdout().flush();
    loop {
        thread::park();
    }
}

#[cfg(test)]
mod fault_tests {
    use super::*;

    #[test]
    fn parses_every_fault_kind() {
        let f = |s| parse_fault(s).unwrap();
        assert_eq!(
            f("drop-payload:p=0.05"),
            FaultSpec {
                kind: FaultKind::DropPayload,
                trigger: Trigger::Chance(0.05)
            }
        );
        assert_eq!(f("truncate-payload:p=0.02").kind, FaultKind::TruncatePayload);
        assert_eq!(f("lose-leader:p=0.02").kind, FaultKind::LoseLeader);
        assert_eq!(f("dup-leader:at=block3").trigger, Trigger::AtBlock(3));
        assert_eq!(
            f("trailer-status:discarded:p=0.02").kind,
            FaultKind::TrailerStatus(Status::DATA_DISCARDED)
        );
        assert_eq!(
            f("trailer-status:overrun:p=1").kind,
            FaultKind::TrailerStatus(Status::DATA_OVERRUN)
        );
        assert_eq!(
            f("stall:at=block5"),
            FaultSpec {
                kind: FaultKind::Stall,
                trigger: Trigger::AtBlock(5)
            }
        );
        assert_eq!(f("pending-ack:p=0.1").kind, FaultKind::PendingAck);
        assert_eq!(f("busy:p=0.05").kind, FaultKind::Busy);
        assert_eq!(f("disconnect:at=block8").kind, FaultKind::Disconnect);
    }

    #[test]
    fn bad_specs_are_clear_errors() {
        for (spec, want) in [
            ("explode:p=0.1", "unknown fault kind"),
            ("drop-payload:p=1.5", "outside 0..=1"),
            ("drop-payload:p=x", "not a probability"),
            ("stall:at=block0", "start at 1"),
            ("stall:at=5", "neither p=F nor at=blockN"),
            ("busy:at=block2", "per command"),
            ("trailer-status:p=0.1", "discarded or overrun"),
            ("trailer-status:weird:p=0.1", "discarded or overrun"),
            ("lose-leader:x:p=0.1", "takes no argument"),
            ("drop-payload", "expected KIND"),
        ] {
            let e = format!("{:#}", parse_fault(spec).unwrap_err());
            assert!(e.contains(want) && e.contains(spec), "{spec}: {e}");
        }
    }

    #[test]
    fn decisions_are_seeded_and_at_fires_once() {
        let specs = vec![
            parse_fault("drop-payload:p=0.3").unwrap(),
            parse_fault("stall:at=block4").unwrap(),
        ];
        let plan = |seed| FaultPlan {
            specs: specs.clone(),
            fired: vec![false; 2],
            rng: Rng::new(&[seed, 0, 0x5712_EA40]),
            log: Arc::default(),
        };
        let run = |mut p: FaultPlan| (1..=40).chain(1..=10).map(|b| p.decide(b)).collect::<Vec<_>>();
        assert_eq!(run(plan(7)), run(plan(7)));
        let r = run(plan(7));
        assert_eq!(r.iter().filter(|d| **d == Some(FaultKind::Stall)).count(), 1);
        assert!(r.iter().filter(|d| **d == Some(FaultKind::DropPayload)).count() > 3);
    }
}
