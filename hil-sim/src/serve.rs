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
//!   about two blocks per camera are in memory. With `ServeOptions::repeat_frames` = M (`--repeat-frames`),
//!   frame `k` shows scene frame `k mod M`, rendered once per camera (and exposure, gain) and then taken
//!   from a cache, so frames cost what a camera's cost (packing, copying) and a benchmark measures the
//!   transport, not the renderer.
//! - With `frames_per_acquisition` set, the acquisition ends by itself after that many blocks.
//!
//! Timing ([`SyncOptions`]): one world clock (the simulator's start) for both cameras; each device
//! clock has its own offset and drift, and a block's timestamp is the device clock at the start of its
//! exposure. Free running, a frame starts every `max(1 / AcquisitionFrameRate, exposure + readout)`
//! (paced in real time; later if the host has no room for it); triggered (`TriggerMode On`), at the
//! trigger, and triggers while the sensor is busy are missed. Each camera's Line1, as an
//! ExposureActive output, is wired to the other's Line0 through a cable with latency and Gaussian
//! jitter; a triggered camera renders the scene frame of the strobe that started it. See
//! [`crate::sfnc`] for the features and [`TriggerCounters`] for what the lines saw.
//!
//! [`start`] serves the cameras on a USB/IP server; [`start_devices`] runs the same cameras and producers
//! without one, for an in-process host (`specfuse_u3v::emulator::SharedDevice` over [`Devices::devices`]).
//!
//! Faults ([`FaultSpec`], `--fault SPEC`, repeatable; [`parse_fault`] documents the syntax) apply to both
//! cameras, each with its own random stream seeded by `ServeOptions::seed` and the camera. Stream faults
//! are decided per block, at most one per block (an `at=blockN` spec first, else the first random spec
//! that fires, in command-line order); `at=blockN` fires once per serve, on the first acquisition that
//! reaches block N, on both cameras. Stall and disconnect
//! wait until the host has read everything queued, so they fall between blocks; both discard block N
//! (a stall halts the endpoint until CLEAR_FEATURE(ENDPOINT_HALT); a disconnect drops the link, and
//! 0.5 s later the camera re-enumerates with the same serial, acquisition stopped and stream disabled).
//! Control faults (pending-ack, busy, invalid-address) are drawn per GenCP command by the emulator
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

use crate::render::{RawFrame, Simulator};
use crate::rng::Rng;
use crate::sfnc::{self, DeviceClock};

pub use crate::sfnc::{features, genicam_xml, model_name};

/// Nominal frame period of the factory configuration (30 frames/s), ns.
pub const FRAME_PERIOD_NS: u64 = 33_333_333;

/// The cameras' frame rate, clocks and the trigger cable between them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SyncOptions {
    /// The power-on `AcquisitionFrameRate`, frames/s ([`sfnc::FRAME_RATE_HZ`]: 0.1..=200).
    pub frame_rate_hz: f64,
    /// Strobe-to-exposure delay of the cable and the trigger input, ns.
    pub trigger_latency_ns: u64,
    /// Standard deviation of that delay (Gaussian, seeded), ns.
    pub trigger_jitter_ns: u64,
    /// VIS, NIR device clocks: offset at the simulator's start, ns, and drift, ppm.
    pub clock_offset_ns: [u64; 2],
    pub clock_drift_ppm: [f64; 2],
}

impl Default for SyncOptions {
    fn default() -> Self {
        Self {
            frame_rate_hz: 30.0,
            trigger_latency_ns: 15_000,
            trigger_jitter_ns: 2_000,
            clock_offset_ns: [0, 3_600_000_000_000],
            clock_drift_ppm: [12.0, -30.0],
        }
    }
}

/// `hil-sim serve` options.
#[derive(Debug, Clone, Default)]
pub struct ServeOptions {
    /// Blocks per acquisition before the device stops by itself (None: until AcquisitionStop).
    pub frames_per_acquisition: Option<u64>,
    /// Injected faults (none: a fault-free device).
    pub faults: Vec<FaultSpec>,
    /// Seed of the fault streams and the trigger jitter.
    pub seed: u64,
    /// Clocks and trigger cable.
    pub sync: SyncOptions,
    /// Some(M): frame `k` shows scene frame `k mod M`, each rendered once per camera and cached (for
    /// benchmarks); None: every frame rendered, bit-exact with `hil-sim render`.
    pub repeat_frames: Option<u64>,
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
    /// A command answered INVALID_ADDRESS, not executed.
    InvalidAddress,
    /// The device unplugs before the block and re-enumerates 0.5 s later.
    Disconnect,
    /// The block's strobe (Line1, ExposureActive) never reaches the other camera's trigger input
    /// (a camera whose Line1 is not a strobe output ignores it).
    LoseStrobe,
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
                         stall, disconnect, lose-strobe (p=F or at=blockN), pending-ack, busy, invalid-address (p=F)";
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
        ("lose-strobe", None) => FaultKind::LoseStrobe,
        ("pending-ack", None) => FaultKind::PendingAck,
        ("busy", None) => FaultKind::Busy,
        ("invalid-address", None) => FaultKind::InvalidAddress,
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
        if matches!(
            kind,
            FaultKind::PendingAck | FaultKind::Busy | FaultKind::InvalidAddress
        ) {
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
                _ if matches!(
                    f.kind,
                    FaultKind::PendingAck | FaultKind::Busy | FaultKind::InvalidAddress
                ) => {}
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

fn size_of(sim: &Simulator, c: Camera) -> (u32, u32) {
    let m = match c {
        Camera::Vis => &sim.vis_cam.model,
        Camera::Nir => &sim.nir_cam.model,
    };
    (m.width as u32, m.height as u32)
}

/// Builds the emulated device of camera `c` (register map, manifest, GenICam XML, feature block with
/// its write semantics on `clock`).
pub fn emulated_camera(
    sim: &Simulator,
    c: Camera,
    clock: Arc<DeviceClock>,
    frame_rate_hz: f64,
) -> Result<EmulatedDevice> {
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
    // The VIS camera offers its GenICam XML raw, the NIR camera zipped (as many real cameras do), so
    // every acquisition reads both kinds of manifest entry.
    let xml = genicam_xml(c).into_bytes();
    let (file, file_type) = match c {
        Camera::Vis => (xml, FileType::UncompressedXml),
        Camera::Nir => (
            specfuse_u3v::genicam_file::zip_genicam(&format!("{}.xml", model_name(c).replace(' ', "_")), &xml),
            FileType::Zip,
        ),
    };
    let mut d = EmulatedDevice::new(&id, file, file_type).context("building the emulated camera")?;
    let (w, h) = size_of(sim, c);
    let factory = sfnc::factory_block(w, h, frame_rate_hz);
    d.registers
        .add_block(features::BASE, factory.clone(), sfnc::writable_ranges());
    d.write_hook = Some(sfnc::write_hook(clock, factory));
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
        FaultKind::Stall
        | FaultKind::Disconnect
        | FaultKind::PendingAck
        | FaultKind::Busy
        | FaultKind::InvalidAddress
        | FaultKind::LoseStrobe => {}
    }
    Ok(())
}

/// The device comes back after an unplug: same identity, its power-on configuration (the set
/// `UserSetDefault` names), acquisition stopped, stream disabled.
fn reenumerate(d: &mut EmulatedDevice, factory: &[u8]) {
    d.faults.disconnected = false;
    d.faults.stream_stalled = false;
    d.clear_stream_transfers();
    sfnc::power_on(&mut d.registers, factory);
    poke_u32(d, layout::SIRM_ADDRESS + sirm::SI_CONTROL.offset, 0);
}

/// One strobe on a trigger input: when it arrives (world ns) and the scene frame the strobing camera
/// exposed (the world the triggered camera sees at that moment).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Strobe {
    pub world_ns: u64,
    pub scene_frame: u64,
}

/// What a camera's trigger input saw.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TriggerCounters {
    /// Strobes sent on this camera's Line1 (its ExposureActive output).
    pub strobes_sent: u64,
    /// Strobes lost in the cable (`lose-strobe` faults; counted on the sender).
    pub strobes_lost: u64,
    /// Frame triggers (Line0 or software) that started a frame.
    pub accepted: u64,
    /// Triggers that came while the sensor was still exposing or reading out (ignored, as a real
    /// sensor does without trigger overlap).
    pub missed_busy: u64,
    /// Triggers that came while the camera was not armed (no acquisition, or trigger mode off).
    pub ignored: u64,
}

/// A camera's trigger input (Line0) and its counters, shared with the camera that strobes it.
#[derive(Debug, Default)]
struct TriggerLine {
    strobes: std::collections::VecDeque<Strobe>,
    counters: TriggerCounters,
}

/// Per-camera timing and wiring of a producer.
struct Wiring {
    clock: Arc<DeviceClock>,
    factory: Vec<u8>,
    /// This camera's Line0.
    input: Arc<Mutex<TriggerLine>>,
    /// The other camera's Line0 (driven by this camera's Line1).
    output: Arc<Mutex<TriggerLine>>,
    sync: SyncOptions,
    jitter: Rng,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// Sleeps until world time `t` (at most 1 ms per call, so the producer keeps watching its registers).
fn wait_until(clock: &DeviceClock, t: u64) -> bool {
    let now = clock.world_now_ns();
    if now >= t {
        return true;
    }
    thread::sleep(Duration::from_nanos((t - now).min(1_000_000)));
    false
}

/// Where a producer's frames come from: the renderer, or with `repeat_frames` = M its cache of scene
/// frames 0..M.
pub struct FrameSource {
    sim: Arc<Simulator>,
    repeat: Option<u64>,
    /// (scene frame, exposure bits, gain bits) and the frame; at most M entries.
    cache: Vec<((u64, u64, u64), Arc<RawFrame>)>,
    /// Frames rendered so far.
    pub renders: u64,
}

impl FrameSource {
    /// `repeat`: see [`ServeOptions::repeat_frames`] (Some(0) is taken as Some(1)).
    pub fn new(sim: Arc<Simulator>, repeat: Option<u64>) -> Self {
        Self {
            sim,
            repeat: repeat.map(|m| m.max(1)),
            cache: Vec::new(),
            renders: 0,
        }
    }

    /// Camera `c`'s raw frame of scene frame `scene_frame` (`scene_frame mod M` with a repeat, from
    /// the cache after its first render at these settings).
    pub fn frame(&mut self, c: Camera, scene_frame: u64, exposure_us: f64, gain_db: f64) -> Arc<RawFrame> {
        let Some(m) = self.repeat else {
            self.renders += 1;
            return Arc::new(self.sim.raw_frame_at(c, scene_frame, exposure_us, gain_db));
        };
        let key = (scene_frame % m, exposure_us.to_bits(), gain_db.to_bits());
        if let Some((_, f)) = self.cache.iter().find(|(k, _)| *k == key) {
            return Arc::clone(f);
        }
        self.renders += 1;
        let f = Arc::new(self.sim.raw_frame_at(c, key.0, exposure_us, gain_db));
        if self.cache.len() as u64 >= m {
            // Settings changed: the oldest entry goes.
            self.cache.remove(0);
        }
        self.cache.push((key, Arc::clone(&f)));
        f
    }
}

/// The frame's pixels within the ROI (borrowed for the full sensor).
fn crop<'a>(frame: &'a [u16], full_w: u32, cfg: &sfnc::Config) -> std::borrow::Cow<'a, [u16]> {
    let (x0, y0, w, h) = (
        cfg.offset_x as usize,
        cfg.offset_y as usize,
        cfg.width as usize,
        cfg.height as usize,
    );
    let fw = full_w as usize;
    if x0 == 0 && y0 == 0 && w == fw && frame.len() == w * h {
        return frame.into();
    }
    let mut out = Vec::with_capacity(w * h);
    for y in y0..y0 + h {
        out.extend_from_slice(&frame[y * fw + x0..y * fw + x0 + w]);
    }
    out.into()
}

/// Watches one camera's registers and feeds its stream endpoint until `stop`.
///
/// Timing, on the world clock: free running, frame `k + 1` starts one period after frame `k` (or as
/// soon as the host has room for it, if later: the emulated device buffers rather than drops); with
/// TriggerMode On it starts at the trigger (Line0: the strobe's arrival; Software: the command), and
/// a trigger that comes while the sensor is still busy (exposure + readout of the previous frame) is
/// missed. The block's timestamp is the device clock at the start of its exposure. With Line1 an
/// ExposureActive output, every frame start strobes the other camera's Line0 after the cable's
/// latency and jitter.
fn producer(
    mut frames: FrameSource,
    c: Camera,
    dev: Arc<Mutex<EmulatedDevice>>,
    opts: ServeOptions,
    mut plan: FaultPlan,
    mut wiring: Wiring,
    stop: Arc<AtomicBool>,
) {
    let (full_w, _) = size_of(&frames.sim, c);
    let clock = Arc::clone(&wiring.clock);
    let mut active = false;
    let mut generation = 0u64;
    let mut k = 0u64;
    let mut per_block = 3usize;
    // The next free-running frame start, the end of the sensor's busy time (world ns).
    let (mut next_start, mut busy_until) = (0u64, 0u64);
    // The frame start taken for block k + 1: (world ns, scene frame); kept while the producer waits.
    let mut taken: Option<(u64, u64)> = None;
    let mut software_frames = 0u64;
    // The fault decided for (generation, block id): drawn once, kept while the producer waits.
    let mut decided: Option<(u64, u64, Option<FaultKind>)> = None;
    while !stop.load(Ordering::Relaxed) {
        let now = clock.world_now_ns();
        let (cfg, transfer_size, want) = {
            let mut d = lock(&dev);
            let temp = sfnc::temperature_c(now);
            let _ = d.registers.poke(features::DEVICE_TEMPERATURE, &temp.to_le_bytes());
            let enabled =
                read_u32(&d, layout::SIRM_ADDRESS + sirm::SI_CONTROL.offset) & sirm::CONTROL_STREAM_ENABLE != 0;
            // Stopped from outside the producer (a re-enumeration after an unplug).
            if active && read_u32(&d, features::ACQUISITION_ACTIVE) == 0 {
                active = false;
                taken = None;
            }
            // A Stop then a Start written since the last turn: the acquisition restarts.
            if read_u32(&d, features::ACQUISITION_STOP) != 0 {
                poke_u32(&mut d, features::ACQUISITION_STOP, 0);
                d.clear_stream_transfers();
                active = false;
                taken = None;
            }
            if read_u32(&d, features::ACQUISITION_START) != 0 {
                poke_u32(&mut d, features::ACQUISITION_START, 0);
                poke_u32(&mut d, features::SOFTWARE_TRIGGERS, 0);
                d.clear_stream_transfers();
                active = true;
                generation += 1;
                (k, software_frames, next_start, taken) = (0, 0, now, None);
                // Strobes that came before the camera was armed started nothing.
                let mut line = lock(&wiring.input);
                let n = line.strobes.len() as u64;
                line.counters.ignored += n;
                line.strobes.clear();
            }
            if !enabled && d.stream_transfers_pending() > 0 {
                d.clear_stream_transfers();
            }
            let cfg = sfnc::config(&d.registers);
            let frames = opts.frames_per_acquisition.or(cfg.frames);
            if active && frames.is_some_and(|n| k >= n) && d.stream_transfers_pending() == 0 {
                active = false;
            }
            poke_u32(&mut d, features::ACQUISITION_ACTIVE, active.into());
            update_payload_size(&mut d, cfg.format, cfg.width, cfg.height);
            let ts = read_u32(&d, layout::SIRM_ADDRESS + sirm::SI_PAYLOAD_TRANSFER_SIZE.offset) as usize;
            let more = frames.is_none_or(|n| k < n);
            let want = active && enabled && more && d.stream_transfers_pending() < per_block;
            if !active || cfg.trigger != Some(0) {
                // Trigger input not armed: strobes are ignored.
                let mut line = lock(&wiring.input);
                let n = line.strobes.len() as u64;
                line.counters.ignored += n;
                line.strobes.clear();
            }
            (cfg, ts, want)
        };
        if !want {
            thread::sleep(Duration::from_millis(1));
            continue;
        }
        // When block k + 1 starts, and which scene frame it sees.
        if taken.is_none() {
            taken = match cfg.trigger {
                None => {
                    if !wait_until(&clock, next_start) {
                        continue;
                    }
                    Some((clock.world_now_ns().max(next_start), k))
                }
                Some(0) => {
                    let mut line = lock(&wiring.input);
                    let mut got = None;
                    while let Some(s) = line.strobes.pop_front() {
                        if s.world_ns < busy_until {
                            line.counters.missed_busy += 1;
                        } else {
                            line.counters.accepted += 1;
                            got = Some((s.world_ns, s.scene_frame));
                            break;
                        }
                    }
                    got
                }
                Some(_) => {
                    let mut d = lock(&dev);
                    let pending = read_u32(&d, features::SOFTWARE_TRIGGERS);
                    if pending > 0 {
                        poke_u32(&mut d, features::SOFTWARE_TRIGGERS, pending - 1);
                        let t = clock.world_now_ns();
                        let mut line = lock(&wiring.input);
                        if t < busy_until {
                            line.counters.missed_busy += 1;
                            None
                        } else {
                            line.counters.accepted += 1;
                            software_frames += 1;
                            Some((t, software_frames - 1))
                        }
                    } else {
                        None
                    }
                }
            };
            if taken.is_none() {
                thread::sleep(Duration::from_millis(1));
                continue;
            }
        }
        let (start, scene_frame) = taken.expect("set above");
        let block_id = k + 1;
        if decided.is_none_or(|(g, b, _)| g != generation || b != block_id) {
            decided = Some((generation, block_id, plan.decide(block_id)));
        }
        let fault = decided.and_then(|d| d.2);
        if let Some(kind @ (FaultKind::Stall | FaultKind::Disconnect)) = fault {
            let mut d = lock(&dev);
            if d.stream_transfers_pending() > 0 {
                drop(d);
                thread::sleep(Duration::from_millis(1));
                continue;
            }
            lock(&plan.log).push(Injection {
                generation,
                block_id,
                kind,
            });
            taken = None;
            if kind == FaultKind::Stall {
                d.faults.stream_stalled = true;
                k += 1;
                continue;
            }
            d.faults.disconnected = true;
            d.clear_stream_transfers();
            drop(d);
            thread::sleep(Duration::from_millis(500));
            reenumerate(&mut lock(&dev), &wiring.factory);
            active = false;
            continue;
        }
        let gen = generation;
        let full = frames.frame(c, scene_frame, cfg.exposure_us, cfg.gain_db);
        let pixels = crop(&full.data, full_w, &cfg);
        let ts = clock.device_ns(start);
        let transfers = match block_transfers(block_id, ts, cfg.format, cfg.width, cfg.height, &pixels, transfer_size)
            .and_then(|mut t| {
                if let Some(kind) = fault {
                    apply_block_fault(kind, &mut t, block_id, cfg.height, &mut plan.rng)?;
                }
                Ok(t)
            }) {
            Ok(t) => t,
            Err(e) => {
                eprintln!("hil-sim serve: {c:?} block {block_id}: {e:#}");
                thread::sleep(Duration::from_millis(10));
                continue;
            }
        };
        per_block = transfers.len();
        let mut d = lock(&dev);
        // An AcquisitionStart / Stop written while rendering is handled on the next turn; a restart
        // already seen there discards this block (`generation` changed only under the lock above).
        if gen == generation && read_u32(&d, features::ACQUISITION_STOP) == 0 {
            for t in transfers {
                d.push_stream_transfer(t);
            }
            drop(d);
            let lost = fault == Some(FaultKind::LoseStrobe) && cfg.strobe_out;
            if let Some(kind) = fault.filter(|&f| f != FaultKind::LoseStrobe || lost) {
                lock(&plan.log).push(Injection {
                    generation,
                    block_id,
                    kind,
                });
            }
            if cfg.strobe_out {
                let jitter = (wiring.jitter.normal() * wiring.sync.trigger_jitter_ns as f64).round() as i64;
                let arrive = (start + wiring.sync.trigger_latency_ns).saturating_add_signed(jitter);
                lock(&wiring.input).counters.strobes_sent += 1;
                if lost {
                    lock(&wiring.input).counters.strobes_lost += 1;
                } else {
                    lock(&wiring.output).strobes.push_back(Strobe {
                        world_ns: arrive,
                        scene_frame,
                    });
                }
            }
            k += 1;
            busy_until = start + cfg.busy_ns();
            next_start = start + cfg.period_ns();
            taken = None;
        }
    }
}

/// The two running cameras: their emulated devices and producer threads (no server). Dropping it
/// stops and joins the producers.
pub struct Devices {
    /// VIS and NIR, in that order.
    pub devices: Vec<(Camera, Arc<Mutex<EmulatedDevice>>)>,
    injections: Vec<(Camera, Arc<Mutex<Vec<Injection>>>)>,
    /// Each camera's trigger input (Line0), in `devices` order.
    lines: Vec<Arc<Mutex<TriggerLine>>>,
    /// Each camera's clock and power-on block, in `devices` order.
    clocks: Vec<Arc<DeviceClock>>,
    factories: Vec<Vec<u8>>,
    stop: Arc<AtomicBool>,
    producers: Vec<JoinHandle<()>>,
}

impl Devices {
    /// Camera `c`'s emulated device.
    pub fn device(&self, c: Camera) -> Option<&Arc<Mutex<EmulatedDevice>>> {
        self.devices.iter().find(|(cam, _)| *cam == c).map(|(_, d)| d)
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
        self.device(c)
            .map(|d| d.lock().unwrap_or_else(|e| e.into_inner()).counters)
            .unwrap_or_default()
    }

    /// Unplugs camera `c` now and re-enumerates it (same serial) after `gone` (blocks meanwhile).
    pub fn unplug(&self, c: Camera, gone: Duration) {
        let Some(dev) = self.device(c) else {
            return;
        };
        {
            let mut d = dev.lock().unwrap_or_else(|e| e.into_inner());
            d.faults.disconnected = true;
            d.clear_stream_transfers();
        }
        thread::sleep(gone);
        let i = self.index(c);
        reenumerate(&mut dev.lock().unwrap_or_else(|e| e.into_inner()), &self.factories[i]);
    }

    fn index(&self, c: Camera) -> usize {
        self.devices.iter().position(|(cam, _)| *cam == c).unwrap_or(0)
    }

    /// Camera `c`'s trigger counters (its Line0 input and its Line1 strobes).
    pub fn trigger_counters(&self, c: Camera) -> TriggerCounters {
        lock(&self.lines[self.index(c)]).counters
    }

    /// Camera `c`'s device clock (offset and drift against the simulator's world clock).
    pub fn clock(&self, c: Camera) -> DeviceClock {
        *self.clocks[self.index(c)]
    }
}

impl Drop for Devices {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for p in self.producers.drain(..) {
            let _ = p.join();
        }
    }
}

/// A running `hil-sim serve`: the cameras ([`Devices`], whose methods it offers through `Deref`) on a
/// USB/IP server.
pub struct Served {
    /// Declared first: dropped (producers stopped) before the server.
    pub cameras: Devices,
    pub server: ServerHandle,
}

impl std::ops::Deref for Served {
    type Target = Devices;

    fn deref(&self) -> &Devices {
        &self.cameras
    }
}

impl Served {
    pub fn addr(&self) -> std::net::SocketAddr {
        self.server.addr
    }

    /// Stops the producers, then the server (its handle stops it when dropped).
    pub fn stop(self) {
        drop(self);
    }
}

/// Starts both cameras on a USB/IP server bound to `listen` (port 0 picks a free port), as bus ids
/// [`VIS_BUSID`] and [`NIR_BUSID`]. Each camera's Line1 is wired to the other's Line0.
pub fn start(sim: Simulator, listen: &str, opts: &ServeOptions) -> Result<Served> {
    let cameras = start_devices(sim, opts)?;
    let served = cameras
        .devices
        .iter()
        .zip([VIS_BUSID, NIR_BUSID])
        .enumerate()
        .map(|(i, ((_, d), busid))| ServedDevice::new(busid, 1, 1 + i as u32, Arc::clone(d)))
        .collect();
    let server = UsbipServer::bind(listen, served)
        .with_context(|| format!("binding {listen}"))?
        .spawn()
        .context("starting the USB/IP server")?;
    Ok(Served { cameras, server })
}

/// Starts both cameras (VIS, NIR: emulated devices and their producers) without a server, for a host
/// in the same process. Each camera's Line1 is wired to the other's Line0.
pub fn start_devices(sim: Simulator, opts: &ServeOptions) -> Result<Devices> {
    let sim = Arc::new(sim);
    let world = std::time::Instant::now();
    let mut devices = Vec::new();
    let mut clocks = Vec::new();
    let mut factories = Vec::new();
    for (i, c) in [Camera::Vis, Camera::Nir].into_iter().enumerate() {
        let clock = Arc::new(DeviceClock {
            start: world,
            offset_ns: opts.sync.clock_offset_ns[i],
            drift_ppm: opts.sync.clock_drift_ppm[i],
        });
        let mut dev = emulated_camera(&sim, c, Arc::clone(&clock), opts.sync.frame_rate_hz)?;
        let (w, h) = size_of(&sim, c);
        factories.push(sfnc::factory_block(w, h, opts.sync.frame_rate_hz));
        clocks.push(clock);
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
        let (busy, pending, invalid) = (
            chance(FaultKind::Busy),
            chance(FaultKind::PendingAck),
            chance(FaultKind::InvalidAddress),
        );
        if busy > 0.0 || pending > 0.0 || invalid > 0.0 {
            dev.faults.pending_timeout_ms = 200;
            dev.faults.random = Some(RandomControlFaults {
                state: Rng::new(&[opts.seed, i as u64, 0xC0_47_20_15]).next_u64(),
                busy_ppm: ppm(busy),
                pending_ack_ppm: ppm(pending),
                invalid_address_ppm: ppm(invalid),
            });
        }
        devices.push((c, Arc::new(Mutex::new(dev))));
    }
    let stop = Arc::new(AtomicBool::new(false));
    let lines: Vec<Arc<Mutex<TriggerLine>>> = devices.iter().map(|_| Arc::default()).collect();
    let mut injections = Vec::new();
    let producers = devices
        .iter()
        .enumerate()
        .map(|(i, (c, d))| {
            let (d, s, o, c) = (Arc::clone(d), Arc::clone(&stop), opts.clone(), *c);
            let frames = FrameSource::new(Arc::clone(&sim), opts.repeat_frames);
            let log = Arc::new(Mutex::new(Vec::new()));
            injections.push((c, Arc::clone(&log)));
            let plan = FaultPlan {
                specs: opts.faults.clone(),
                fired: vec![false; opts.faults.len()],
                rng: Rng::new(&[opts.seed, i as u64, 0x5712_EA40]),
                log,
            };
            let wiring = Wiring {
                clock: Arc::clone(&clocks[i]),
                factory: factories[i].clone(),
                input: Arc::clone(&lines[i]),
                output: Arc::clone(&lines[1 - i]),
                sync: opts.sync,
                jitter: Rng::new(&[opts.seed, i as u64, 0x7819_6E12]),
            };
            thread::spawn(move || producer(frames, c, d, o, plan, wiring, s))
        })
        .collect();
    Ok(Devices {
        devices,
        injections,
        lines,
        clocks,
        factories,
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
    fn repeat_frames_returns_the_cached_frame_for_k_at_least_m() {
        let data = crate::data::locate(None).expect("shared/data");
        let scene = crate::scene::Scene::resolve("colorchecker").unwrap();
        let sim = Arc::new(Simulator::new(&scene, &data).unwrap());
        let (e, g) = (crate::output::EXPOSURE_US, crate::output::GAIN_DB);
        let mut f = FrameSource::new(Arc::clone(&sim), Some(1));
        let first = f.frame(Camera::Nir, 0, e, g);
        let later = f.frame(Camera::Nir, 5, e, g);
        assert!(Arc::ptr_eq(&first, &later));
        assert_eq!(f.renders, 1);
        assert!(first.data == sim.raw_frame(Camera::Nir, 0).data);
        // Other settings are another frame (rendered once, then cached in turn).
        let short = f.frame(Camera::Nir, 3, 100.0, g);
        assert!(!Arc::ptr_eq(&first, &short) && short.data != first.data);
        assert!(Arc::ptr_eq(&short, &f.frame(Camera::Nir, 4, 100.0, g)));
        assert_eq!(f.renders, 2);
        // Without a repeat every frame is rendered.
        let mut f = FrameSource::new(sim, None);
        let (a, b) = (f.frame(Camera::Nir, 0, e, g), f.frame(Camera::Nir, 0, e, g));
        assert!(!Arc::ptr_eq(&a, &b) && a.data == first.data && f.renders == 2);
    }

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
        assert_eq!(f("invalid-address:p=0.05").kind, FaultKind::InvalidAddress);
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
