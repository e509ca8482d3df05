//! `specfuse-edge cameras list` and `specfuse-edge acquire`: USB3 Vision acquisition from the two
//! cameras through the `specfuse_u3v` transport seam.
//!
//! Sources: `usbip://HOST:PORT` (a USB/IP server such as `hil-sim serve`; [`UsbipTransport`]),
//! `usb` / `usb:SERIAL[,SERIAL]` (the cameras on this machine's USB bus, through libusb;
//! [`RusbTransport`]) and `inproc:SCENE[:SEED][:repeat=M]` (`hil-sim serve`'s two cameras started in
//! this process, [`hil_sim::serve::start_devices`], reached through [`SharedDevice`] without a
//! socket). Every backend goes through the same code from here on, as a boxed [`Transport`]; only
//! opening and re-finding a camera differ per source.
//!
//! Per camera: open the device, read the ABRM identity and the SBRM limits through
//! [`ControlClient`], fetch the GenICam XML from the manifest and look the SFNC features up by name
//! (`Width`, `Height`, `PixelFormat`, `PayloadSize`, `AcquisitionStart`, `AcquisitionStop`), set the
//! pixel format, size the payload transfers ([`StreamTransfers::compute`]) into the SIRM, enable the
//! stream and start the acquisition. A thread per camera keeps `queue` bulk transfers in flight on a
//! fixed pool of buffers, assembles leader / payload / trailer into frames ([`Assembler`]) and sends
//! finished frames to the pairing without ever blocking (a full channel drops the frame, counted).
//! Before streaming, [`CameraHandle::configure`] sets the rig up through SFNC features (exposure, gain,
//! frame rate; with `--sync trigger` the VIS camera's Line1 strobes the NIR camera's Line0 trigger),
//! the NIR camera is armed, then the VIS camera starts. Each camera's clock is latched
//! ([`ClockMap`]) so that [`acquire_pairs`] pairs VIS and NIR frames by host time (nearest, within
//! half a frame period) and hands each pair to a sink: `acquire` writes
//! `OUT/frame_NNNNNN/{vis,nir}_raw.pgm` (16-bit, maxval 1023) with metadata sidecars and
//! `OUT/stats.json`; `run` (`crate::live`) hands them to the pipeline.
//!
//! Recovery, per camera (counters in [`StreamCounters`] and [`ControlStats`]): the assembler resyncs on
//! missing / duplicate leaders, short payloads and bad trailers; a stall is counted once and cleared
//! with CLEAR_FEATURE(ENDPOINT_HALT); GenCP BUSY is retried and PENDING_ACKs followed; an unplug
//! re-opens the same serial, configures and restarts the camera in a new epoch ([`Rig`]: a slave back
//! from an unplug has the master restart). Frames no partner came close to in time are listed in
//! stats.json as unpaired, never merged.
//!
//! Run files (sensor XMLs, calibration, references): `--run-files DIR` copies them from a
//! `hil-sim render --frames 0` output (or any recording folder) into OUT, so OUT reads like a
//! `hil-sim render` folder for `specfuse-edge process`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicI64, Ordering};
use std::sync::{Arc, Mutex, Weak};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use crossbeam_channel::{bounded, Receiver, Sender, TrySendError};
use serde::Serialize;
use specfuse_core::pipeline::Camera;
use specfuse_u3v::emulator::SharedDevice;
use specfuse_u3v::genicam_file;
use specfuse_u3v::manifest::{self, FileType};
use specfuse_u3v::pfnc::{self, PixelFormat};
use specfuse_u3v::registers::{abrm, decode_string, sbrm, sirm, Register};
use specfuse_u3v::rusb_transport::{self, RusbDeviceInfo, RusbTransport};
use specfuse_u3v::stream::{self, Leader, Trailer, TransferKind};
use specfuse_u3v::transfer::{alignment_from_si_info, StreamTransfers};
use specfuse_u3v::transport::{
    Completion, ControlClient, ControlCounters, ControlError, Endpoint, Transport, TransportError,
};
use specfuse_u3v::usbip_client::{list_devices, u3v_devices, UsbipTransport};

/// Where the cameras are.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Source {
    /// A USB/IP server, `HOST:PORT`.
    Usbip(String),
    /// The U3V cameras on this machine's USB bus (libusb), all of them or only these serial numbers
    /// (comma-separated; the ABRM Serial_Number or the USB serial number string).
    Usb(Option<String>),
    /// `hil-sim serve`'s two emulated cameras in this process (no USB/IP server): the scene (a
    /// built-in name or a scene TOML file), its seed (default: the scene's) and
    /// [`hil_sim::serve::ServeOptions::repeat_frames`]. Started on first use, stopped when the last
    /// camera handle is gone; default serve options otherwise (30 frames/s, no faults).
    InProcess {
        scene: String,
        seed: Option<u64>,
        repeat_frames: Option<u64>,
    },
}

impl Source {
    pub fn parse(s: &str) -> Result<Self> {
        if let Some(a) = s.strip_prefix("usbip://") {
            if a.is_empty() {
                bail!("--source {s:?}: usbip:// needs HOST:PORT");
            }
            return Ok(Self::Usbip(a.trim_end_matches('/').to_string()));
        }
        if s == "usb" {
            return Ok(Self::Usb(None));
        }
        if let Some(serials) = s.strip_prefix("usb:") {
            if serials.split(',').all(|x| x.trim().is_empty()) {
                bail!("--source {s:?}: usb: needs a serial number (or use plain `usb` for every camera)");
            }
            return Ok(Self::Usb(Some(serials.to_string())));
        }
        if let Some(rest) = s.strip_prefix("inproc:") {
            let form = "inproc:SCENE[:SEED][:repeat=M], e.g. inproc:tissue:7 or inproc:colorchecker:repeat=1";
            let mut parts = rest.split(':');
            let scene = parts.next().unwrap_or_default().trim();
            if scene.is_empty() {
                bail!("--source {s:?}: inproc: needs a scene ({form})");
            }
            let (mut seed, mut repeat_frames) = (None, None);
            for p in parts {
                if let Some(m) = p.strip_prefix("repeat=") {
                    match m.parse::<u64>() {
                        Ok(m) if m >= 1 && repeat_frames.is_none() => repeat_frames = Some(m),
                        _ => bail!("--source {s:?}: repeat=M needs one whole number M >= 1 ({form})"),
                    }
                } else if seed.is_none() && repeat_frames.is_none() {
                    seed = Some(
                        p.parse::<u64>()
                            .map_err(|_| anyhow::anyhow!("--source {s:?}: {p:?} is not a seed ({form})"))?,
                    );
                } else {
                    bail!("--source {s:?}: unexpected {p:?} ({form})");
                }
            }
            return Ok(Self::InProcess {
                scene: scene.to_string(),
                seed,
                repeat_frames,
            });
        }
        bail!(
            "--source {s:?}: expected usb (the USB3 Vision cameras on this machine's USB bus), usb:SERIAL[,SERIAL] \
             (only those serial numbers), usbip://HOST:PORT (a USB/IP server: emulated cameras from \
             `hil-sim serve --listen 127.0.0.1:3240 --scene tissue`, then --source usbip://127.0.0.1:3240) or \
             inproc:SCENE[:SEED][:repeat=M] (the same emulated cameras in this process, no server)"
        )
    }

    /// The serial numbers `usb:SERIAL[,SERIAL]` asks for (`None`: every camera).
    fn serials(&self) -> Option<Vec<&str>> {
        match self {
            Self::Usb(Some(s)) => Some(s.split(',').map(str::trim).filter(|x| !x.is_empty()).collect()),
            _ => None,
        }
    }
}

/// Which camera of the rig.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum Role {
    Vis,
    Nir,
}

/// What the ABRM says about a camera.
#[derive(Debug, Clone, Serialize)]
pub struct Identity {
    pub busid: String,
    pub vendor: String,
    pub model: String,
    pub serial: String,
    pub user_defined_name: String,
}

impl Identity {
    /// VIS or NIR, from the model name, else the serial number, else the user-defined name.
    pub fn role(&self) -> Option<Role> {
        for s in [&self.model, &self.serial, &self.user_defined_name] {
            let u = s.to_ascii_uppercase();
            match (u.contains("VIS"), u.contains("NIR")) {
                (true, false) => return Some(Role::Vis),
                (false, true) => return Some(Role::Nir),
                _ => {}
            }
        }
        None
    }
}

/// Feature addresses from the device's GenICam XML (IntReg / StringReg / FloatReg registers, and the
/// Integer / Float / Enumeration / Command features pointing at them).
#[derive(Debug, Clone, Default)]
pub struct Features {
    regs: BTreeMap<String, (u64, usize)>,
    /// Features whose register is an IEEE 754 float (FloatReg).
    floats: std::collections::BTreeSet<String>,
    enums: BTreeMap<String, BTreeMap<String, u64>>,
    commands: BTreeMap<String, u64>,
}

fn parse_int(s: &str) -> Option<u64> {
    let s = s.trim();
    match s.strip_prefix("0x").or_else(|| s.strip_prefix("0X")) {
        Some(h) => u64::from_str_radix(h, 16).ok(),
        None => s.parse().ok(),
    }
}

impl Features {
    /// Reads the nodes the edge drives; `pValue` is followed one level (a feature pointing at a register).
    pub fn parse(xml: &str) -> Result<Self> {
        let doc = roxmltree::Document::parse(xml).context("parsing the GenICam XML")?;
        let child = |n: roxmltree::Node, name: &str| {
            n.children()
                .find(|c| c.tag_name().name() == name)
                .and_then(|c| c.text())
                .map(str::to_string)
        };
        let mut f = Self::default();
        let mut pvalues = BTreeMap::new();
        for n in doc.descendants().filter(|n| n.is_element()) {
            let Some(name) = n.attribute("Name") else { continue };
            match n.tag_name().name() {
                tag @ ("IntReg" | "StringReg" | "MaskedIntReg" | "FloatReg") => {
                    if let (Some(a), Some(l)) = (
                        child(n, "Address").and_then(|s| parse_int(&s)),
                        child(n, "Length").and_then(|s| parse_int(&s)),
                    ) {
                        f.regs.insert(name.into(), (a, l as usize));
                        if tag == "FloatReg" {
                            f.floats.insert(name.into());
                        }
                    }
                }
                "Integer" | "Float" => {
                    if let Some(p) = child(n, "pValue") {
                        pvalues.insert(name.to_string(), p);
                    }
                }
                "Enumeration" => {
                    let entries = n
                        .children()
                        .filter(|c| c.tag_name().name() == "EnumEntry")
                        .filter_map(|c| Some((c.attribute("Name")?.to_string(), parse_int(&child(c, "Value")?)?)))
                        .collect();
                    f.enums.insert(name.into(), entries);
                    if let Some(p) = child(n, "pValue") {
                        pvalues.insert(name.to_string(), p);
                    }
                }
                "Command" => {
                    f.commands.insert(
                        name.into(),
                        child(n, "CommandValue").and_then(|s| parse_int(&s)).unwrap_or(1),
                    );
                    if let Some(p) = child(n, "pValue") {
                        pvalues.insert(name.to_string(), p);
                    }
                }
                _ => {}
            }
        }
        for (name, p) in pvalues {
            if let Some(&r) = f.regs.get(&p) {
                f.regs.entry(name.clone()).or_insert(r);
                if f.floats.contains(&p) {
                    f.floats.insert(name);
                }
            }
        }
        Ok(f)
    }

    /// Whether the device offers feature `name`.
    pub fn has(&self, name: &str) -> bool {
        self.regs.contains_key(name) || self.commands.contains_key(name)
    }

    pub fn register(&self, name: &str) -> Result<(u64, usize)> {
        self.regs
            .get(name)
            .copied()
            .with_context(|| format!("the device's GenICam XML has no register for feature {name}"))
    }
}

/// Stream counters of one camera (public API; written to stats.json).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct StreamCounters {
    /// Blocks assembled complete (leader, full payload, trailer with status SUCCESS).
    pub completed: u64,
    /// Blocks begun but not delivered (short payload, bad trailer, missing trailer, overflow).
    pub incomplete: u64,
    /// Block ids never seen (gaps in the leaders' block ids).
    pub dropped: u64,
    /// Complete frames dropped because the writer was behind (acquisition never waits).
    pub dropped_by_consumer: u64,
    /// A leader with the block id of the previous one.
    pub duplicate_leaders: u64,
    /// Payload or trailer transfers with no leader before them.
    pub missing_leaders: u64,
    /// Blocks whose payload was shorter than the image (or the trailer's valid size).
    pub short_payloads: u64,
    /// Blocks ended by a trailer with a non-success status (DATA_DISCARDED, DATA_OVERRUN).
    pub trailer_errors: u64,
    /// Times the assembler threw away partial state to wait for the next leader.
    pub resyncs: u64,
    /// Reaps that timed out.
    pub timeouts: u64,
    /// Stream endpoint stalls (cleared with CLEAR_FEATURE(ENDPOINT_HALT)).
    pub stalls: u64,
    /// Transfers larger than their buffer.
    pub overflows: u64,
    /// Reconnects to the same serial after an unplug (each restarts the acquisition at block id 1).
    pub reconnects: u64,
    /// Stall completions of transfers queued before the clear-halt (part of a counted stall).
    pub stale_stalls: u64,
    /// Acquisition restarts of the master after the slave came back from an unplug.
    pub restarts: u64,
}

/// The state the rig's acquisition threads share. The VIS camera is the master (free running, its
/// Line1 strobes the NIR camera's trigger input); the NIR camera is the slave. When the slave comes
/// back after an unplug it is armed again and asks the master to restart its acquisition, so that a
/// `--frames N` acquisition still gets frames 0..N of one master acquisition; when the master comes
/// back it simply starts again at frame 0 while the slave stays armed. Frames pair by time, not by
/// block id ([`acquire_pairs`]), so the two cameras' block ids need not agree.
pub struct Rig {
    busids: Vec<String>,
    /// Host time zero of every camera's [`ClockMap`].
    t0: Instant,
    /// Set by the slave after it re-armed; the master restarts and clears it.
    restart_master: AtomicBool,
    /// Set by the slave while it is reconnecting (cleared after `restart_master` is set): the master
    /// does not end its acquisition meanwhile, since the frames it takes then have no partner.
    slave_away: AtomicBool,
    /// Set by the master when it has finished its last block (host ns of that frame + 1, 0: not yet).
    master_done: AtomicI64,
    /// Set to end every camera's stream (the sink said stop, it failed, or a camera failed): each
    /// stops its acquisition at its next turn.
    stop: AtomicBool,
    /// Frames pair when their host times are at most this far apart (half the master's period), ns.
    tolerance_ns: i64,
}

impl Rig {
    /// The rig of the cameras at these bus ids.
    pub fn new(busids: Vec<String>) -> Self {
        Self {
            busids,
            t0: Instant::now(),
            restart_master: AtomicBool::new(false),
            slave_away: AtomicBool::new(false),
            master_done: AtomicI64::new(0),
            stop: AtomicBool::new(false),
            tolerance_ns: 16_666_667,
        }
    }
}

/// One latch of a device clock: host time (ns since the rig's start, the middle of the latch
/// command's round trip), the device's reading, and the round trip (the bound on the host time's error).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct ClockSample {
    pub host_ns: i64,
    pub device: u64,
    pub round_trip_ns: u64,
}

/// Maps a camera's timestamps to host time: the offset from the latest latch, the rate (device ticks
/// per host ns) from the first and the latest once they are 10 s apart (1 tick = 1 ns before that:
/// over a shorter baseline the latches' own error, up to half a round trip each, would dominate).
/// The cameras latch again every second, so drift between the two clocks never accumulates: a clock
/// 100 ppm off moves 100 us between latches, far inside the pairing tolerance.
#[derive(Debug, Clone, Default)]
pub struct ClockMap {
    first: Option<ClockSample>,
    last: Option<ClockSample>,
    pub latches: u64,
    pub max_round_trip_ns: u64,
}

impl ClockMap {
    fn add(&mut self, s: ClockSample) {
        self.first.get_or_insert(s);
        self.last = Some(s);
        self.latches += 1;
        self.max_round_trip_ns = self.max_round_trip_ns.max(s.round_trip_ns);
    }

    /// Device ticks per host ns.
    pub fn rate(&self) -> f64 {
        match (self.first, self.last) {
            (Some(a), Some(b)) if b.host_ns - a.host_ns > RATE_BASELINE_NS && b.device > a.device => {
                (b.device - a.device) as f64 / (b.host_ns - a.host_ns) as f64
            }
            _ => 1.0,
        }
    }

    /// Host ns of device time `device` (None before the first latch).
    pub fn host_ns(&self, device: u64) -> Option<i64> {
        let l = self.last?;
        Some(l.host_ns + ((device as f64 - l.device as f64) / self.rate()).round() as i64)
    }

    /// A new connection: the device clock may have been reset (the latch counters carry on).
    fn reset(&mut self) {
        (self.first, self.last) = (None, None);
    }
}

/// The latches a clock rate is estimated from are at least this far apart, ns.
const RATE_BASELINE_NS: i64 = 10_000_000_000;

/// What the clock mapping of one camera looked like (stats.json).
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct ClockStats {
    pub latches: u64,
    /// Device clock rate against the host's, minus one, ppm (0 until two latches 10 s apart).
    pub drift_ppm: f64,
    /// The slowest latch round trip (the bound on a latch's error), us.
    pub max_latch_round_trip_us: f64,
}

/// Exposure, gain and sensor temperature of a frame, as the camera reported them (read with the clock
/// latches, once a second).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct FrameSettings {
    pub exposure_us: Option<f64>,
    pub gain_db: Option<f64>,
    pub temperature_c: Option<f64>,
}

/// How a stream continues after an unplug or when the rig moved on.
enum Resume {
    Restart,
    Reconnect,
}

fn is_disconnected(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        matches!(c.downcast_ref::<TransportError>(), Some(TransportError::Disconnected))
            || matches!(
                c.downcast_ref::<ControlError>(),
                Some(ControlError::Transport(TransportError::Disconnected))
            )
    })
}

/// GenCP counters of one camera, summed over its connections (written to stats.json).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct ControlStats {
    pub commands: u64,
    pub pending_acks: u64,
    pub stale_acks: u64,
    /// Commands answered BUSY and sent again.
    pub busy_retries: u64,
    /// Commands answered INVALID_ADDRESS (for a register the device's XML or the bootstrap map
    /// names) and sent again.
    pub invalid_address_retries: u64,
}

impl ControlStats {
    fn add(&mut self, c: ControlCounters) {
        self.commands += c.commands;
        self.pending_acks += c.pending_acks;
        self.stale_acks += c.stale_acks;
        self.busy_retries += c.busy_retries;
        self.invalid_address_retries += c.invalid_address_retries;
    }
}

/// A finished frame.
#[derive(Debug)]
pub struct Frame {
    /// Acquisition of the camera the frame came from (0, then +1 per reconnect or restart; each starts
    /// again at block id 1).
    pub epoch: u32,
    pub block_id: u64,
    /// The leader's timestamp (device clock).
    pub timestamp: u64,
    /// The timestamp in host time (ns since the rig's start, [`ClockMap`]).
    pub host_ns: i64,
    /// The camera's settings when the frame was taken.
    pub settings: FrameSettings,
    pub width: u32,
    pub height: u32,
    pub pixels: Vec<u16>,
}

enum State {
    Idle,
    InBlock { leader: Leader, got: usize, broken: bool },
}

/// Leader / payload / trailer assembly for one stream, into one reusable payload buffer.
pub struct Assembler {
    state: State,
    payload: Vec<u8>,
    last_block_id: Option<u64>,
    transfer_size: usize,
    stray: bool,
    pub counters: StreamCounters,
}

/// What one transfer finished.
pub enum Assembled<'a> {
    Nothing,
    /// A complete block: its leader and payload bytes.
    Block {
        leader: Leader,
        payload: &'a [u8],
    },
    /// A block that ended incomplete (counted).
    Incomplete {
        block_id: u64,
    },
}

impl Assembler {
    pub fn new(payload_capacity: usize, transfer_size: usize) -> Self {
        Self {
            state: State::Idle,
            payload: vec![0u8; payload_capacity],
            last_block_id: None,
            transfer_size,
            stray: false,
            counters: StreamCounters::default(),
        }
    }

    /// Forgets the stream position (a new acquisition): a block in progress is incomplete.
    pub fn reset(&mut self) {
        if let State::InBlock { .. } = std::mem::replace(&mut self.state, State::Idle) {
            self.counters.incomplete += 1;
            self.counters.resyncs += 1;
        }
        self.abandon();
    }

    /// A new acquisition the host started on purpose (a restart): a block in progress is dropped
    /// without counting it as incomplete (the device was not at fault).
    pub fn abandon(&mut self) {
        self.state = State::Idle;
        self.last_block_id = None;
        self.stray = false;
    }

    /// The block id of the last leader seen.
    pub fn last_block_id(&self) -> Option<u64> {
        self.last_block_id
    }

    fn begin(&mut self, leader: Leader) {
        match self.last_block_id {
            Some(last) if leader.block_id == last => self.counters.duplicate_leaders += 1,
            Some(last) if leader.block_id > last + 1 => self.counters.dropped += leader.block_id - last - 1,
            // An acquisition's block ids start at 0 or 1: a first leader above 1 means earlier blocks were lost.
            None if leader.block_id > 1 => self.counters.dropped += leader.block_id - 1,
            _ => {}
        }
        self.last_block_id = Some(leader.block_id);
        self.stray = false;
        self.state = State::InBlock {
            leader,
            got: 0,
            broken: false,
        };
    }

    fn is_small(&self, len: usize) -> bool {
        len < stream::IMAGE_LEADER_LEN.max(stream::IMAGE_EXTENDED_CHUNK_TRAILER_LEN) + 1 && len != self.transfer_size
    }

    /// Feeds one completed transfer `data` (its result already checked).
    pub fn push(&mut self, data: &[u8]) -> Assembled<'_> {
        let kind = if self.is_small(data.len()) {
            stream::classify(data)
        } else {
            TransferKind::Payload
        };
        if kind == TransferKind::Leader {
            if let Ok(leader) = Leader::decode(data) {
                // The same leader again before any payload: counted, the block goes on.
                if let State::InBlock {
                    leader: cur, got: 0, ..
                } = &self.state
                {
                    if *cur == leader {
                        self.counters.duplicate_leaders += 1;
                        return Assembled::Nothing;
                    }
                }
                let out = match std::mem::replace(&mut self.state, State::Idle) {
                    State::InBlock { leader: old, .. } => {
                        // The previous block never got its trailer.
                        self.counters.incomplete += 1;
                        self.counters.resyncs += 1;
                        Some(old.block_id)
                    }
                    State::Idle => None,
                };
                self.begin(leader);
                return match out {
                    Some(block_id) => Assembled::Incomplete { block_id },
                    None => Assembled::Nothing,
                };
            }
        }
        match &mut self.state {
            State::Idle => {
                if !self.stray {
                    self.counters.missing_leaders += 1;
                    self.counters.resyncs += 1;
                    self.stray = true;
                }
                // A stray trailer ends the leaderless block: the next stray transfer is another one.
                if kind == TransferKind::Trailer {
                    self.stray = false;
                }
                Assembled::Nothing
            }
            State::InBlock { leader, got, broken } => {
                if kind == TransferKind::Trailer {
                    let leader = *leader;
                    let (got, broken) = (*got, *broken);
                    self.state = State::Idle;
                    let fail = |s: &mut Self| {
                        s.counters.incomplete += 1;
                        Assembled::Incomplete {
                            block_id: leader.block_id,
                        }
                    };
                    let Ok(t) = Trailer::decode(data, leader.payload.payload_type()) else {
                        self.counters.resyncs += 1;
                        return fail(self);
                    };
                    if broken || t.block_id != leader.block_id {
                        self.counters.resyncs += 1;
                        return fail(self);
                    }
                    if !t.status.is_success() {
                        self.counters.trailer_errors += 1;
                        return fail(self);
                    }
                    let need = leader
                        .payload
                        .image()
                        .and_then(|i| pfnc::image_size_bytes(i.pixel_format, i.size_x, i.size_y, i.padding_x).ok());
                    let Some(need) = need else {
                        return fail(self);
                    };
                    if got < need || (got as u64) < t.valid_payload_size {
                        self.counters.short_payloads += 1;
                        return fail(self);
                    }
                    self.counters.completed += 1;
                    return Assembled::Block {
                        leader,
                        payload: &self.payload[..got],
                    };
                }
                if *got + data.len() > self.payload.len() {
                    if !*broken {
                        self.counters.overflows += 1;
                    }
                    *broken = true;
                } else {
                    self.payload[*got..*got + data.len()].copy_from_slice(data);
                    *got += data.len();
                }
                Assembled::Nothing
            }
        }
    }

    /// A failed transfer inside a block breaks the block.
    pub fn fail_current(&mut self) {
        if let State::InBlock { broken, .. } = &mut self.state {
            *broken = true;
        }
    }
}

/// Any backend: the acquisition below is the same for all of them.
type BoxedTransport = Box<dyn Transport + Send>;

/// An opened camera.
pub struct CameraHandle {
    pub identity: Identity,
    pub features: Features,
    ctl: ControlClient<BoxedTransport>,
    sirm_address: u64,
}

const CONTROL_TIMEOUT: Duration = Duration::from_secs(2);
/// A GenCP command answered INVALID_ADDRESS is sent again up to this many times (the edge only
/// addresses registers the device itself describes).
const INVALID_ADDRESS_RETRIES: u32 = 4;
/// A GenCP command answered BUSY is sent again up to this many times.
const BUSY_RETRIES: u32 = 32;

fn read_string(ctl: &mut ControlClient<BoxedTransport>, r: Register) -> Result<String> {
    let mut b = vec![0u8; r.len as usize];
    ctl.read_mem(r.offset, &mut b)
        .with_context(|| format!("reading {}", r.name))?;
    Ok(decode_string(&b, r.name)?.to_string())
}

impl CameraHandle {
    /// Imports `busid` from the USB/IP server `addr`, reads identity, limits and the GenICam XML.
    pub fn open(addr: &str, busid: &str) -> Result<Self> {
        let t = UsbipTransport::import(addr, busid).with_context(|| format!("importing {busid} from {addr}"))?;
        Self::with_transport(busid, Box::new(t))
    }

    /// Opens the camera on this machine's USB bus that enumeration found as `d`.
    pub fn open_usb(d: &RusbDeviceInfo) -> Result<Self> {
        let busid = d.busid();
        let t = RusbTransport::open(d.bus, d.address).with_context(|| format!("opening USB device {busid}"))?;
        Self::with_transport(&busid, Box::new(t))
    }

    /// Opens camera `c` of an `inproc:` source's devices (its transport keeps them running).
    fn open_in_process(devices: &Arc<hil_sim::serve::Devices>, c: Camera) -> Result<Self> {
        let dev = devices
            .device(c)
            .with_context(|| format!("the in-process cameras have no {c:?} camera"))?;
        let t = InProcessTransport {
            device: SharedDevice::new(Arc::clone(dev)),
            _devices: Arc::clone(devices),
        };
        Self::with_transport(in_process_busid(c), Box::new(t))
    }

    /// Reads identity, limits and the GenICam XML through an opened transport.
    fn with_transport(busid: &str, t: BoxedTransport) -> Result<Self> {
        let mut ctl = ControlClient::new(t, CONTROL_TIMEOUT);
        ctl.set_busy_retries(BUSY_RETRIES);
        ctl.set_invalid_address_retries(INVALID_ADDRESS_RETRIES);
        let sbrm_address = ctl
            .read_u64(abrm::SBRM_ADDRESS.offset)
            .context("reading SBRM_Address")?;
        let max_cmd = ctl.read_u32(sbrm_address + sbrm::MAXIMUM_COMMAND_TRANSFER_LENGTH.offset)?;
        let max_ack = ctl.read_u32(sbrm_address + sbrm::MAXIMUM_ACKNOWLEDGE_TRANSFER_LENGTH.offset)?;
        ctl.set_limits(max_cmd, max_ack);
        let sirm_address = ctl.read_u64(sbrm_address + sbrm::SIRM_ADDRESS.offset)?;
        let identity = Identity {
            busid: busid.to_string(),
            vendor: read_string(&mut ctl, abrm::MANUFACTURER_NAME)?,
            model: read_string(&mut ctl, abrm::MODEL_NAME)?,
            serial: read_string(&mut ctl, abrm::SERIAL_NUMBER)?,
            user_defined_name: read_string(&mut ctl, abrm::USER_DEFINED_NAME)?,
        };
        let table = ctl.read_u64(abrm::MANIFEST_TABLE_ADDRESS.offset)?;
        let count = ctl.read_u64(table)?;
        let mut tb = vec![0u8; manifest::table_len(count.min(16))?];
        ctl.read_mem(table, &mut tb).context("reading the manifest")?;
        let entries = manifest::decode_table(&tb)?;
        // The raw XML if the device offers it, else its ZIP.
        let entry = [FileType::UncompressedXml, FileType::Zip]
            .iter()
            .find_map(|t| entries.iter().find(|e| e.file_type() == Ok(*t)))
            .with_context(|| format!("{busid}: the manifest has no GenICam file (raw XML or ZIP)"))?;
        let mut file = vec![0u8; usize::try_from(entry.size).context("GenICam file size")?.min(16 << 20)];
        ctl.read_mem(entry.address, &mut file)
            .context("reading the GenICam file")?;
        let xml = genicam_file::genicam_xml(entry.file_type()?, &file)
            .with_context(|| format!("{busid}: the device's GenICam file"))?;
        let features = Features::parse(&String::from_utf8_lossy(&xml))?;
        Ok(Self {
            identity,
            features,
            ctl,
            sirm_address,
        })
    }

    fn write_feature(&mut self, name: &str, v: u64) -> Result<()> {
        let (a, len) = self.features.register(name)?;
        let b = v.to_le_bytes();
        self.ctl
            .write_mem(a, &b[..len.min(8)])
            .with_context(|| format!("writing {name}"))
    }

    fn read_feature(&mut self, name: &str) -> Result<u64> {
        let (a, len) = self.features.register(name)?;
        let mut b = [0u8; 8];
        self.ctl
            .read_mem(a, &mut b[..len.min(8)])
            .with_context(|| format!("reading {name}"))?;
        Ok(u64::from_le_bytes(b))
    }

    fn write_float(&mut self, name: &str, v: f64) -> Result<()> {
        let (a, len) = self.features.register(name)?;
        if !self.features.floats.contains(name) {
            bail!("{}: feature {name} is not a float register", self.identity.model);
        }
        let bytes = if len == 4 {
            (v as f32).to_le_bytes().to_vec()
        } else {
            v.to_le_bytes().to_vec()
        };
        self.ctl
            .write_mem(a, &bytes)
            .with_context(|| format!("{}: writing {name} = {v}", self.identity.model))
    }

    fn read_float(&mut self, name: &str) -> Result<f64> {
        let (a, len) = self.features.register(name)?;
        let mut b = [0u8; 8];
        let len = if len == 4 { 4 } else { 8 };
        self.ctl
            .read_mem(a, &mut b[..len])
            .with_context(|| format!("reading {name}"))?;
        Ok(if len == 4 {
            f64::from(f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        } else {
            f64::from_le_bytes(b)
        })
    }

    /// Sets enumeration `name` to its entry `entry`.
    fn set_enum(&mut self, name: &str, entry: &str) -> Result<()> {
        let v = self
            .features
            .enums
            .get(name)
            .and_then(|e| e.get(entry))
            .copied()
            .with_context(|| format!("{}: {name} has no entry {entry}", self.identity.model))?;
        self.write_feature(name, v)
            .with_context(|| format!("{}: setting {name} to {entry}", self.identity.model))
    }

    /// Latches the device clock (SFNC `TimestampLatch`, else the ABRM's `Timestamp_Latch`) and returns
    /// it with the host time (ns since `epoch`) at the middle of the latch command's round trip.
    pub fn latch_timestamp(&mut self, epoch: Instant) -> Result<ClockSample> {
        let t0 = epoch.elapsed();
        let sfnc = self.features.has("TimestampLatch");
        if sfnc {
            self.command("TimestampLatch")?;
        } else {
            self.ctl
                .write_u32(abrm::TIMESTAMP_LATCH.offset, 1)
                .context("writing Timestamp_Latch")?;
        }
        let t1 = epoch.elapsed();
        let device = if sfnc {
            self.read_feature("TimestampLatchValue")?
        } else {
            self.ctl.read_u64(abrm::TIMESTAMP.offset).context("reading Timestamp")?
        };
        Ok(ClockSample {
            host_ns: ((t0 + t1) / 2).as_nanos() as i64,
            device,
            round_trip_ns: (t1 - t0).as_nanos() as u64,
        })
    }

    /// Applies the rig settings of this camera's role: exposure, gain, frame rate, and the trigger wiring
    /// (the VIS camera free-runs and strobes Line1 on every exposure; the NIR camera's frames start on
    /// its Line0 trigger). Features the device lacks are skipped when not asked for explicitly.
    pub fn configure(&mut self, role: Role, cfg: &CameraSettings) -> Result<()> {
        if self.features.has("AcquisitionMode") {
            self.set_enum("AcquisitionMode", "Continuous")?;
        }
        for (name, v) in [("ExposureTime", cfg.exposure_us), ("Gain", cfg.gain_db)] {
            if let Some(v) = v {
                self.write_float(name, v)?;
            }
        }
        if let Some(f) = cfg.frame_rate_hz {
            if role == Role::Vis || cfg.sync == Sync::Free {
                self.write_float("AcquisitionFrameRate", f)?;
            }
        }
        if cfg.sync == Sync::Free && !self.features.has("TriggerMode") {
            return Ok(());
        }
        self.set_enum("TriggerSelector", "FrameStart")?;
        match (role, cfg.sync) {
            (Role::Nir, Sync::Trigger) => {
                self.set_enum("TriggerMode", "On")?;
                self.set_enum("TriggerSource", "Line0")?;
            }
            _ => self.set_enum("TriggerMode", "Off")?,
        }
        if role == Role::Vis && cfg.sync == Sync::Trigger {
            self.set_enum("LineSelector", "Line1")?;
            self.set_enum("LineMode", "Output")?;
            self.set_enum("LineSource", "ExposureActive")?;
        }
        Ok(())
    }

    /// Exposure, gain and sensor temperature now (None where the device lacks the feature).
    pub fn acquisition_meta(&mut self) -> (Option<f64>, Option<f64>, Option<f64>) {
        let mut get = |n: &str| {
            if self.features.has(n) {
                self.read_float(n).ok()
            } else {
                None
            }
        };
        (get("ExposureTime"), get("Gain"), get("DeviceTemperature"))
    }

    /// Stores the current configuration in UserSet1 and makes it the set loaded at power-on.
    pub fn save_user_set(&mut self) -> Result<()> {
        self.set_enum("UserSetSelector", "UserSet1")?;
        self.command("UserSetSave")
            .with_context(|| format!("{}: UserSetSave", self.identity.model))?;
        self.set_enum("UserSetDefault", "UserSet1")
    }

    /// "\texposure E us\tgain G dB\tT C\ttrigger M" for what the camera reports (empty parts left out).
    pub fn settings_summary(&mut self) -> String {
        let (e, g, t) = self.acquisition_meta();
        let mut out = String::new();
        if let Some(e) = e {
            out += &format!("\texposure {e} us");
        }
        if let Some(g) = g {
            out += &format!("\tgain {g} dB");
        }
        if let Some(t) = t {
            out += &format!("\t{t:.1} C");
        }
        if self.features.has("TriggerMode") {
            if let Ok(v) = self.read_feature("TriggerMode") {
                let name = self
                    .features
                    .enums
                    .get("TriggerMode")
                    .and_then(|m| m.iter().find(|(_, &x)| x == v).map(|(n, _)| n.clone()))
                    .unwrap_or_else(|| v.to_string());
                out += &format!("\ttrigger {name}");
            }
        }
        out
    }

    /// The free-running frame period the camera reports (AcquisitionFrameRate), ns.
    pub fn frame_period_ns(&mut self) -> Option<u64> {
        if !self.features.has("AcquisitionFrameRate") {
            return None;
        }
        let f = self.read_float("AcquisitionFrameRate").ok()?;
        (f > 0.0).then(|| (1e9 / f).round() as u64)
    }

    fn command(&mut self, name: &str) -> Result<()> {
        let v = *self
            .features
            .commands
            .get(name)
            .with_context(|| format!("the device's GenICam XML has no command {name}"))?;
        self.write_feature(name, v)
    }

    /// Sets the pixel format, sizes the transfers, enables the stream and starts the acquisition.
    pub fn start(&mut self, format: &str, max_transfer: u32) -> Result<(StreamTransfers, u32, u32)> {
        let value = self
            .features
            .enums
            .get("PixelFormat")
            .and_then(|e| e.get(format))
            .copied()
            .with_context(|| format!("{}: PixelFormat {format} is not offered", self.identity.model))?;
        self.write_feature("PixelFormat", value)?;
        let width = self.read_feature("Width")? as u32;
        let height = self.read_feature("Height")? as u32;
        let s = self.sirm_address;
        let info = self.ctl.read_u32(s + sirm::SI_INFO.offset)?;
        let alignment = alignment_from_si_info(info)?;
        // The device updates SI_Required_Payload_Size after a PixelFormat change; wait until it agrees.
        let want = pfnc::image_size_bytes(PixelFormat(value as u32), width, height, 0)? as u64;
        let t0 = Instant::now();
        let payload = loop {
            let p = self.ctl.read_u64(s + sirm::SI_REQUIRED_PAYLOAD_SIZE.offset)?;
            if p == want || t0.elapsed() > Duration::from_secs(2) {
                break p;
            }
            std::thread::sleep(Duration::from_millis(2));
        };
        let leader = self.ctl.read_u32(s + sirm::SI_REQUIRED_LEADER_SIZE.offset)?;
        let trailer = self.ctl.read_u32(s + sirm::SI_REQUIRED_TRAILER_SIZE.offset)?;
        let t = StreamTransfers::compute(payload, leader, trailer, max_transfer, alignment)?;
        for (r, v) in [
            (sirm::SI_MAXIMUM_LEADER_SIZE, t.leader_size),
            (sirm::SI_PAYLOAD_TRANSFER_SIZE, t.payload_transfer_size),
            (sirm::SI_PAYLOAD_TRANSFER_COUNT, t.payload_transfer_count),
            (sirm::SI_PAYLOAD_FINAL_TRANSFER1_SIZE, t.payload_final_transfer1_size),
            (sirm::SI_PAYLOAD_FINAL_TRANSFER2_SIZE, t.payload_final_transfer2_size),
            (sirm::SI_MAXIMUM_TRAILER_SIZE, t.trailer_size),
        ] {
            self.ctl
                .write_u32(s + r.offset, v)
                .with_context(|| format!("writing {}", r.name))?;
        }
        self.ctl
            .write_u32(s + sirm::SI_CONTROL.offset, sirm::CONTROL_STREAM_ENABLE)?;
        self.command("AcquisitionStart")?;
        Ok((t, width, height))
    }

    /// Stops the acquisition and disables the stream (best effort).
    pub fn stop(&mut self) {
        let _ = self.command("AcquisitionStop");
        let _ = self.ctl.write_u32(self.sirm_address + sirm::SI_CONTROL.offset, 0);
        let _ = self.ctl.transport_mut().stream_cancel_all();
    }
}

/// The transport to one in-process camera: the shared device, and the devices' producers kept
/// running while the handle lives.
struct InProcessTransport {
    device: SharedDevice,
    _devices: Arc<hil_sim::serve::Devices>,
}

impl Transport for InProcessTransport {
    fn control_out(&mut self, data: &[u8], timeout: Duration) -> Result<(), TransportError> {
        self.device.control_out(data, timeout)
    }

    fn control_in(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize, TransportError> {
        self.device.control_in(buf, timeout)
    }

    fn stream_submit(&mut self, buffer: Vec<u8>) -> Result<(), TransportError> {
        self.device.stream_submit(buffer)
    }

    fn stream_reap(&mut self, timeout: Duration) -> Result<Completion, TransportError> {
        self.device.stream_reap(timeout)
    }

    fn stream_cancel_all(&mut self) -> Vec<Vec<u8>> {
        self.device.stream_cancel_all()
    }

    fn clear_halt(&mut self, endpoint: Endpoint) -> Result<(), TransportError> {
        self.device.clear_halt(endpoint)
    }
}

/// The running `inproc:` sources of this process, by source: alive while a camera handle (or a
/// caller of [`in_process_devices`]) holds them.
static IN_PROCESS: Mutex<Vec<(Source, Weak<hil_sim::serve::Devices>)>> = Mutex::new(Vec::new());

/// The bus id an in-process camera reports (that of `hil-sim serve`).
fn in_process_busid(c: Camera) -> &'static str {
    match c {
        Camera::Vis => hil_sim::serve::VIS_BUSID,
        Camera::Nir => hil_sim::serve::NIR_BUSID,
    }
}

/// The devices of an `inproc:` source: the running ones, else freshly started (the scene rendered
/// from `shared/data`, [`hil_sim::serve::start_devices`]). Holding the result keeps them running
/// (and their frame caches warm) between acquisitions.
pub fn in_process_devices(source: &Source) -> Result<Arc<hil_sim::serve::Devices>> {
    let Source::InProcess {
        scene,
        seed,
        repeat_frames,
    } = source
    else {
        bail!("{source:?} is not an inproc: source");
    };
    let mut running = IN_PROCESS.lock().unwrap_or_else(|e| e.into_inner());
    running.retain(|(_, d)| d.strong_count() > 0);
    if let Some(d) = running.iter().find(|(s, _)| s == source).and_then(|(_, d)| d.upgrade()) {
        return Ok(d);
    }
    let data = hil_sim::data::locate(None)?;
    let mut sc = hil_sim::scene::Scene::resolve(scene)?;
    if let Some(s) = seed {
        sc.seed = *s;
    }
    let sim = hil_sim::render::Simulator::new(&sc, &data)?;
    let opts = hil_sim::serve::ServeOptions {
        seed: sc.seed,
        repeat_frames: *repeat_frames,
        ..Default::default()
    };
    let d = Arc::new(hil_sim::serve::start_devices(sim, &opts).context("starting the in-process cameras")?);
    running.push((source.clone(), Arc::downgrade(&d)));
    Ok(d)
}

/// The U3V cameras on this machine's USB bus: libusb's enumeration (which fails with a pointer to the
/// simulator where USB is not available).
fn usb_devices() -> Result<Vec<RusbDeviceInfo>> {
    rusb_transport::list_devices().context("listing the USB3 Vision cameras on this machine's USB bus")
}

/// The U3V devices a source exports, opened for identity.
pub fn discover(source: &Source) -> Result<Vec<CameraHandle>> {
    match source {
        Source::Usbip(addr) => {
            let list = list_devices(addr.as_str()).with_context(|| format!("listing USB/IP devices at {addr}"))?;
            u3v_devices(&list)
                .into_iter()
                .map(|d| CameraHandle::open(addr, &d.device.busid))
                .collect()
        }
        Source::InProcess { .. } => {
            let devices = in_process_devices(source)?;
            [Camera::Vis, Camera::Nir]
                .into_iter()
                .map(|c| CameraHandle::open_in_process(&devices, c))
                .collect()
        }
        Source::Usb(_) => {
            let wanted = source.serials();
            let (mut cams, mut failed) = (Vec::new(), Vec::new());
            for d in usb_devices()? {
                match CameraHandle::open_usb(&d) {
                    Ok(c) => {
                        let usb_serial = d.serial.as_deref().map(str::trim);
                        let keep = wanted.as_ref().is_none_or(|w| {
                            w.contains(&c.identity.serial.as_str()) || usb_serial.is_some_and(|s| w.contains(&s))
                        });
                        if keep {
                            cams.push(c);
                        }
                    }
                    Err(e) => failed.push(e),
                }
            }
            // A camera that cannot be opened (no permission, claimed by another program) fails the
            // discovery only when no camera could be opened at all.
            if cams.is_empty() && !failed.is_empty() {
                return Err(failed.swap_remove(0));
            }
            for e in failed {
                eprintln!("specfuse-edge: skipping a USB device: {e:#}");
            }
            Ok(cams)
        }
    }
}

/// `specfuse-edge cameras list`.
pub fn cameras_list(source: &str) -> Result<()> {
    let mut cams = discover(&Source::parse(source)?)?;
    if cams.is_empty() {
        say!("no USB3 Vision cameras at {source}");
    }
    for c in &mut cams {
        let settings = c.settings_summary();
        let i = &c.identity;
        say!(
            "{}\t{:?}\t{}\t{}\tserial {}{}",
            i.busid,
            i.role(),
            i.vendor,
            i.model,
            i.serial,
            settings
        );
    }
    Ok(())
}

/// `specfuse-edge cameras configure`: the rig's settings on every camera of `source` (by role, as
/// `acquire` applies them), and with `save` stored in UserSet1, which the camera loads at power-on.
pub fn cameras_configure(source: &str, settings: &CameraSettings, save: bool) -> Result<()> {
    let mut cams = discover(&Source::parse(source)?)?;
    if cams.is_empty() {
        bail!("no USB3 Vision cameras at {source}");
    }
    for c in &mut cams {
        let Some(role) = c.identity.role() else {
            eprintln!(
                "specfuse-edge: {}: neither VIS nor NIR, left as it is",
                c.identity.model
            );
            continue;
        };
        c.configure(role, settings)?;
        if save {
            c.save_user_set()?;
        }
        let summary = c.settings_summary();
        say!(
            "{}\t{role:?}\tserial {}{summary}{}",
            c.identity.busid,
            c.identity.serial,
            if save {
                "\tsaved to UserSet1 (loaded at power-on)"
            } else {
                ""
            }
        );
    }
    Ok(())
}

/// `specfuse-edge cameras ...`.
#[derive(Debug, clap::Subcommand)]
pub enum CamerasCmd {
    /// Apply the rig's settings (exposure, gain, frame rate, trigger wiring by role) to the
    /// cameras of a source; with --save store them in UserSet1 and make it the power-on set.
    Configure {
        /// As for `cameras list`.
        #[arg(long)]
        source: String,
        #[command(flatten)]
        stream: StreamArgs,
        /// Save into UserSet1 and set UserSetDefault to it.
        #[arg(long)]
        save: bool,
    },
    /// List the USB3 Vision cameras of a source (bus id, role, vendor, model, serial, and the
    /// exposure, gain, temperature and trigger mode where the camera reports them).
    List {
        /// `usb` / `usb:SERIAL[,SERIAL]` (cameras on this machine's USB bus), `usbip://HOST:PORT`
        /// (e.g. a `hil-sim serve`) or `inproc:SCENE[:SEED][:repeat=M]` (hil-sim's cameras in this
        /// process).
        #[arg(long)]
        source: String,
    },
}

impl CamerasCmd {
    pub fn run(&self) -> Result<()> {
        match self {
            Self::List { source } => cameras_list(source),
            Self::Configure { source, stream, save } => {
                cameras_configure(source, &stream.options(source, None).camera, *save)
            }
        }
    }
}

/// Camera stream settings shared by `acquire` and `run` (flattened into both commands).
#[derive(Debug, Clone, clap::Args)]
pub struct StreamArgs {
    /// Mono16 or Mono10p.
    #[arg(long, default_value = "Mono10p")]
    pub pixel_format: String,
    /// Largest bulk transfer, bytes.
    #[arg(long, default_value_t = 1 << 20)]
    pub max_transfer: u32,
    /// Stream transfers kept queued per camera.
    #[arg(long, default_value_t = 8)]
    pub queue: usize,
    /// Seconds without a completed frame before giving up.
    #[arg(long, default_value_t = 30.0)]
    pub timeout_s: f64,
    /// ExposureTime of both cameras, us (default: as the cameras are).
    #[arg(long)]
    pub exposure_us: Option<f64>,
    /// Gain of both cameras, dB (default: as the cameras are).
    #[arg(long)]
    pub gain_db: Option<f64>,
    /// AcquisitionFrameRate of the master (VIS) camera, frames/s (default: as it is).
    #[arg(long = "camera-fps")]
    pub camera_fps: Option<f64>,
    /// trigger: the VIS camera strobes the NIR camera's trigger input (Line1 -> Line0, the rig's
    /// cable); free: both free-run (rigs without the cable; pairs are the nearest frames in time).
    #[arg(long, value_enum, default_value = "trigger")]
    pub sync: Sync,
}

/// How the two cameras are synchronised.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Sync {
    /// Hardware trigger: VIS Line1 (ExposureActive) drives NIR Line0 (TriggerSource).
    Trigger,
    /// Both cameras free-run.
    Free,
}

/// The camera settings an acquisition applies ([`CameraHandle::configure`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraSettings {
    pub exposure_us: Option<f64>,
    pub gain_db: Option<f64>,
    pub frame_rate_hz: Option<f64>,
    pub sync: Sync,
}

impl Default for CameraSettings {
    fn default() -> Self {
        Self {
            exposure_us: None,
            gain_db: None,
            frame_rate_hz: None,
            sync: Sync::Trigger,
        }
    }
}

impl StreamArgs {
    /// The options of [`acquire_pairs`] for `source` and `frames` pairs (`None`: until stopped).
    pub fn options(&self, source: &str, frames: Option<u64>) -> AcquireOptions {
        AcquireOptions {
            source: source.to_string(),
            frames,
            pixel_format: self.pixel_format.clone(),
            max_transfer: self.max_transfer,
            queue: self.queue,
            timeout: Duration::from_secs_f64(self.timeout_s.max(0.1)),
            camera: CameraSettings {
                exposure_us: self.exposure_us,
                gain_db: self.gain_db,
                frame_rate_hz: self.camera_fps,
                sync: self.sync,
            },
        }
    }
}

/// `specfuse-edge acquire`: N frame pairs from the VIS and NIR cameras to `hil-sim render`'s layout.
#[derive(Debug, clap::Args)]
pub struct AcquireArgs {
    /// `usb` / `usb:SERIAL[,SERIAL]` (cameras on this machine's USB bus), `usbip://HOST:PORT`
    /// (e.g. a `hil-sim serve`) or `inproc:SCENE[:SEED][:repeat=M]` (hil-sim's cameras in this process).
    #[arg(long)]
    pub source: String,
    #[arg(long, default_value_t = 2)]
    pub frames: u64,
    #[arg(long)]
    pub out: PathBuf,
    /// Folder whose top-level files (sensor XMLs, calibration.toml, references) are copied into OUT,
    /// e.g. the output of `hil-sim render --frames 0` with the same scene and seed.
    #[arg(long)]
    pub run_files: Option<PathBuf>,
    #[command(flatten)]
    pub stream: StreamArgs,
}

impl AcquireArgs {
    pub fn run(&self) -> Result<()> {
        let s = acquire(
            &self.stream.options(&self.source, Some(self.frames)),
            &self.out,
            self.run_files.as_deref(),
        )?;
        say!(
            "specfuse-edge: {} pair(s) in {} ({:.1} s); VIS completed {} incomplete {} dropped {}; NIR completed {} incomplete {} dropped {}",
            s.pairs.len(),
            self.out.display(),
            s.seconds,
            s.vis.counters.completed,
            s.vis.counters.incomplete,
            s.vis.counters.dropped,
            s.nir.counters.completed,
            s.nir.counters.incomplete,
            s.nir.counters.dropped
        );
        Ok(())
    }
}

/// Options of the camera acquisition ([`acquire_pairs`]).
#[derive(Debug, Clone)]
pub struct AcquireOptions {
    pub source: String,
    /// Frame pairs per acquisition (block ids 1..=N); `None`: until the sink says stop (or an error).
    pub frames: Option<u64>,
    /// GenICam PixelFormat entry: Mono16 or Mono10p.
    pub pixel_format: String,
    /// Largest bulk transfer, bytes.
    pub max_transfer: u32,
    /// Transfers kept queued per camera.
    pub queue: usize,
    /// Give up when no frame completes for this long.
    pub timeout: Duration,
    /// Exposure, gain, frame rate and synchronisation applied to the cameras.
    pub camera: CameraSettings,
}

/// The result of one camera's stream.
#[derive(Debug, Clone, Serialize)]
pub struct CameraStats {
    pub identity: Identity,
    pub counters: StreamCounters,
    pub control: ControlStats,
    /// Per connection epoch, the block id of the last leader seen.
    pub last_block_ids: Vec<Option<u64>>,
    pub width: u32,
    pub height: u32,
    pub pixel_format: String,
    /// Its device clock against the host's.
    pub clock: ClockStats,
}

/// One paired frame: the master's (VIS) frame and the slave's (NIR) frame nearest to it in host time.
#[derive(Debug, Clone, Serialize)]
pub struct Pair {
    /// The frame index in the master's acquisition (its block id - 1).
    pub frame: u64,
    /// The master's acquisition (0, then +1 per reconnect or restart).
    pub epoch: u32,
    /// The master's block id.
    pub block_id: u64,
    /// The slave's block id and acquisition (they differ from the master's after a missed trigger or
    /// a reconnect).
    pub nir_block_id: u64,
    pub nir_epoch: u32,
    /// The leaders' timestamps (device clocks).
    pub vis_timestamp: u64,
    pub nir_timestamp: u64,
    /// NIR exposure start minus VIS exposure start, in host time, ns (the trigger latency plus the
    /// clock mapping's error).
    pub skew_ns: i64,
    pub vis_settings: FrameSettings,
    pub nir_settings: FrameSettings,
}

/// How well the pairs were synchronised (stats.json).
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct SyncStats {
    pub sync: Option<Sync>,
    /// Frames pair when their host times are at most this far apart, us.
    pub tolerance_us: f64,
    pub pairs: u64,
    pub skew_mean_us: f64,
    pub skew_std_us: f64,
    pub skew_max_abs_us: f64,
}

impl SyncStats {
    fn of(sync: Sync, tolerance_ns: i64, skews: &[i64]) -> Self {
        let n = skews.len().max(1) as f64;
        let mean = skews.iter().map(|&s| s as f64).sum::<f64>() / n;
        let var = skews.iter().map(|&s| (s as f64 - mean).powi(2)).sum::<f64>() / n;
        Self {
            sync: Some(sync),
            tolerance_us: tolerance_ns as f64 / 1e3,
            pairs: skews.len() as u64,
            skew_mean_us: mean / 1e3,
            skew_std_us: var.sqrt() / 1e3,
            skew_max_abs_us: skews.iter().map(|s| s.unsigned_abs()).max().unwrap_or(0) as f64 / 1e3,
        }
    }
}

/// `stats.json`.
#[derive(Debug, Clone, Serialize)]
pub struct AcquireStats {
    pub source: String,
    pub frames_requested: u64,
    pub vis: CameraStats,
    pub nir: CameraStats,
    pub pairs: Vec<Pair>,
    /// Block ids of frames no frame of the other camera came close enough in time to (never merged).
    pub unpaired_vis: Vec<u64>,
    pub unpaired_nir: Vec<u64>,
    pub sync: SyncStats,
    pub seconds: f64,
}

/// Re-opens the camera with `serial` after an unplug, until `deadline`, trying every 100 ms:
/// USB/IP, its old bus id first, then every U3V device of the source but the rig's other cameras
/// (`skip`, never opened from here); USB, a fresh enumeration (the address changes on every plug),
/// devices whose USB serial string matches first, the rig's other cameras skipped (a camera already
/// open elsewhere refuses the claim); in process, the same device once it answers again.
fn reconnect(
    source: &Source,
    old: &Identity,
    skip: &[String],
    deadline: Instant,
    stop: &AtomicBool,
) -> Result<CameraHandle> {
    // The devices an in-process source holds, and which of them this camera is.
    let in_process = match source {
        Source::InProcess { .. } => {
            let c = [Camera::Vis, Camera::Nir]
                .into_iter()
                .find(|&c| in_process_busid(c) == old.busid)
                .with_context(|| format!("{}: bus id {} is no in-process camera", old.model, old.busid))?;
            Some((in_process_devices(source)?, c))
        }
        _ => None,
    };
    // The first camera that answers with the old serial, trying them in order (each opened only
    // until one matches).
    let same = |c: &CameraHandle| c.identity.serial == old.serial;
    let find = || -> Option<CameraHandle> {
        match source {
            Source::Usbip(addr) => {
                let others = || {
                    list_devices(addr.as_str())
                        .map(|list| {
                            u3v_devices(&list)
                                .into_iter()
                                .map(|d| d.device.busid.clone())
                                .filter(|b| *b != old.busid && !skip.contains(b))
                                .collect::<Vec<_>>()
                        })
                        .unwrap_or_default()
                };
                std::iter::once(old.busid.clone())
                    .chain(std::iter::once(()).flat_map(|()| others()))
                    .filter_map(|b| CameraHandle::open(addr, &b).ok())
                    .find(same)
            }
            Source::Usb(_) => {
                let mut list = rusb_transport::list_devices().unwrap_or_default();
                list.sort_by_key(|d| d.serial.as_deref().map(str::trim) != Some(old.serial.as_str()));
                list.iter()
                    .filter(|d| !skip.contains(&d.busid()))
                    .filter_map(|d| CameraHandle::open_usb(d).ok())
                    .find(same)
            }
            Source::InProcess { .. } => in_process
                .as_ref()
                .and_then(|(devices, c)| CameraHandle::open_in_process(devices, *c).ok())
                .filter(same),
        }
    };
    let place = match source {
        Source::Usbip(addr) => format!("at {addr}"),
        Source::Usb(_) => "on this machine's USB bus".to_string(),
        Source::InProcess { .. } => "in process".to_string(),
    };
    loop {
        std::thread::sleep(Duration::from_millis(100));
        if stop.load(Ordering::SeqCst) {
            bail!(
                "{}: stopped while waiting for serial {} to come back",
                old.model,
                old.serial
            );
        }
        if let Some(c) = find() {
            return Ok(c);
        }
        if Instant::now() > deadline {
            bail!("{}: serial {} did not come back {place}", old.model, old.serial);
        }
    }
}

/// Latches the camera's clock into `clock` and reads its settings; a camera that cannot latch keeps
/// its old mapping (frames then fall back to their arrival time).
fn latch(cam: &mut CameraHandle, rig: &Rig, clock: &mut ClockMap, settings: &mut FrameSettings) {
    let best = (0..LATCH_TRIES)
        .map(|_| cam.latch_timestamp(rig.t0))
        .try_fold(None::<ClockSample>, |best, s| {
            s.map(|s| Some(best.filter(|b| b.round_trip_ns <= s.round_trip_ns).unwrap_or(s)))
        });
    match best {
        Ok(Some(s)) => clock.add(s),
        Ok(None) => {}
        Err(e) if clock.latches == 0 => eprintln!(
            "specfuse-edge: {}: cannot latch the device clock ({e:#}); pairing by arrival time",
            cam.identity.model
        ),
        Err(_) => {}
    }
    let (exposure_us, gain_db, temperature_c) = cam.acquisition_meta();
    *settings = FrameSettings {
        exposure_us,
        gain_db,
        temperature_c,
    };
}

/// The clock latches of a stream are this far apart.
const LATCH_INTERVAL: Duration = Duration::from_secs(1);
/// After the master's last frame, the slave waits at least this long for its own last one.
const SLAVE_GRACE: Duration = Duration::from_secs(5);
/// Latch attempts per clock sample: the one with the shortest round trip is kept.
const LATCH_TRIES: usize = 4;

/// The frames' pace within one epoch: their mean interval, from the first to the last arrival
/// (never the time waited since, which would grow the longer the last frame is awaited).
#[derive(Default)]
struct Pace {
    first: Option<Instant>,
    last: Option<Instant>,
    frames: u32,
}

impl Pace {
    fn frame(&mut self, now: Instant) {
        self.first.get_or_insert(now);
        self.last = Some(now);
        self.frames += 1;
    }

    /// The mean interval between frames once two have come.
    fn interval(&self) -> Option<Duration> {
        match (self.first, self.last) {
            (Some(first), Some(last)) if self.frames >= 2 => Some((last - first) / (self.frames - 1)),
            _ => None,
        }
    }
}

/// Streams one started camera (`started`: its transfer sizes and image size) until the acquisition is
/// over, the rig is told to stop ([`Rig::stop`]), or `timeout` passes without progress. The master (and
/// either camera when free running) is over after block `last_block`; the triggered slave once the
/// master is over and the slave has its frame of the master's last (or after a grace second).
///
/// Recovery: a stall is counted once and cleared with CLEAR_FEATURE(ENDPOINT_HALT) (the transfers
/// queued before the clear complete with stalls too: `stale_stalls`); an unplug (`Disconnected`)
/// re-opens the same serial ([`reconnect`]), configures and starts the camera again and continues with
/// a new epoch (a slave then asks the master to restart, [`Rig`]); everything else in the stream is the
/// assembler's resynchronisation. The device clock is latched at every start and once a second.
#[allow(clippy::too_many_arguments)]
fn stream_camera(
    mut cam: CameraHandle,
    started: (StreamTransfers, u32, u32),
    role: Role,
    opts: &AcquireOptions,
    last_block: u64,
    tx: Sender<Frame>,
    recycle: Receiver<Vec<u16>>,
    rig: &Rig,
    me: usize,
) -> Result<CameraStats> {
    let source = Source::parse(&opts.source)?;
    let others: Vec<String> = rig
        .busids
        .iter()
        .enumerate()
        .filter(|&(i, _)| i != me)
        .map(|(_, b)| b.clone())
        .collect();
    let slave = role == Role::Nir && opts.camera.sync == Sync::Trigger;
    let (t, width, height) = started;
    let format = PixelFormat(cam.read_feature("PixelFormat")? as u32);
    let mut clock = ClockMap::default();
    let mut settings = FrameSettings::default();
    latch(&mut cam, rig, &mut clock, &mut settings);
    let mut last_latch = Instant::now();
    let buf_len = t.payload_transfer_size.max(t.leader_size).max(t.trailer_size) as usize;
    let queue = opts.queue.max(2);
    let transport = cam.ctl.transport_mut();
    for _ in 0..queue {
        transport.stream_submit(vec![0u8; buf_len])?;
    }
    // Completions come back in submission order: `reaped` is the index of the next one, and stalls of
    // transfers submitted before `stale_until` belong to a stall already cleared.
    let (mut submitted, mut reaped, mut stale_until) = (queue as u64, 0u64, 0u64);
    let mut asm = Assembler::new(t.payload_capacity() as usize, t.payload_transfer_size as usize);
    let mut control = ControlStats::default();
    let mut epoch = 0u32;
    let mut last_block_ids = Vec::new();
    let mut last_progress = Instant::now();
    let mut last_host_ns = i64::MIN;
    let mut master_done_seen: Option<Instant> = None;
    // The slave's pace in this epoch.
    let mut pace = Pace::default();
    let n = (width * height) as usize;
    let mut resume: Option<(Resume, Vec<Vec<u8>>)> = None;
    let result = loop {
        if let Some((mut how, mut pool)) = resume.take() {
            pool.extend(cam.ctl.transport_mut().stream_cancel_all());
            let mut reconnected = false;
            let r: Result<()> = loop {
                match how {
                    Resume::Reconnect => {
                        if slave {
                            rig.slave_away.store(true, Ordering::SeqCst);
                        }
                        match reconnect(
                            &source,
                            &cam.identity,
                            &others,
                            Instant::now() + opts.timeout,
                            &rig.stop,
                        ) {
                            Ok(fresh) => {
                                control.add(cam.ctl.counters);
                                cam = fresh;
                                reconnected = true;
                                asm.counters.reconnects += 1;
                                clock.reset();
                            }
                            Err(e) => break Err(e),
                        }
                    }
                    Resume::Restart => {
                        cam.stop();
                        asm.counters.restarts += 1;
                    }
                }
                let start = cam
                    .configure(role, &opts.camera)
                    .and_then(|()| cam.start(&opts.pixel_format, opts.max_transfer));
                match start {
                    Ok((t2, w2, h2)) if t2 == t && (w2, h2) == (width, height) => break Ok(()),
                    Ok(_) => break Err(anyhow::anyhow!("{}: the stream layout changed", cam.identity.model)),
                    Err(e) if is_disconnected(&e) => how = Resume::Reconnect,
                    Err(e) => break Err(e.context("restarting the acquisition")),
                }
            };
            if rig.stop.load(Ordering::SeqCst) {
                break Ok(());
            }
            if let Err(e) = r {
                break Err(e);
            }
            if slave {
                // Armed again: the master restarts so that the acquisition's frames come again
                // (set before `slave_away` is cleared, so the master never sees neither).
                rig.restart_master.store(true, Ordering::SeqCst);
                rig.slave_away.store(false, Ordering::SeqCst);
            }
            latch(&mut cam, rig, &mut clock, &mut settings);
            last_latch = Instant::now();
            epoch += 1;
            // A reconnect's or restart's pause is no frame interval.
            pace = Pace::default();
            last_block_ids.push(asm.last_block_id());
            if reconnected {
                asm.reset();
            } else {
                asm.abandon();
            }
            pool.resize_with(queue, || vec![0u8; buf_len]);
            pool.truncate(queue);
            let transport = cam.ctl.transport_mut();
            for b in pool {
                transport.stream_submit(b)?;
            }
            (submitted, reaped, stale_until) = (queue as u64, 0, 0);
            last_progress = Instant::now();
            continue;
        }
        if rig.stop.load(Ordering::SeqCst) {
            break Ok(());
        }
        if !slave && opts.camera.sync == Sync::Trigger && rig.restart_master.swap(false, Ordering::SeqCst) {
            resume = Some((Resume::Restart, Vec::new()));
            continue;
        }
        if slave {
            let done = rig.master_done.load(Ordering::SeqCst);
            if done != 0 {
                let seen = *master_done_seen.get_or_insert_with(Instant::now);
                // The slave's frame of the master's last strobe may still be on its way (rendering,
                // transfer); a strobe lost on the cable ends the wait after a grace period.
                // Frames come as fast as the emulator or camera delivers them: wait three of the
                // slave's own frame intervals in this epoch, at least SLAVE_GRACE, at most half the
                // stall timeout (that long while the pace is unknown), so that the wait ends here
                // and the frames it lacks count as unpaired, not as a stall.
                let most = (opts.timeout / 2).max(SLAVE_GRACE);
                let grace = pace.interval().map_or(most, |i| (3 * i).clamp(SLAVE_GRACE, most));
                if last_host_ns >= done - 1 - rig.tolerance_ns || seen.max(last_progress).elapsed() > grace {
                    break Ok(());
                }
            }
        }
        if last_progress.elapsed() > opts.timeout && master_done_seen.is_none() {
            break Err(anyhow::anyhow!(
                "{}: no frame for {:?} (counters {:?})",
                cam.identity.model,
                opts.timeout,
                asm.counters
            ));
        }
        if last_latch.elapsed() > LATCH_INTERVAL {
            latch(&mut cam, rig, &mut clock, &mut settings);
            last_latch = Instant::now();
        }
        let transport = cam.ctl.transport_mut();
        let reap = match transport.stream_reap(Duration::from_millis(200)) {
            Ok(c) => match c.result {
                Err(TransportError::Disconnected) => Err(Some(c.buffer)),
                _ => Ok(c),
            },
            Err(TransportError::Timeout { .. }) => {
                asm.counters.timeouts += 1;
                continue;
            }
            Err(TransportError::Disconnected) => Err(None),
            Err(e) => break Err(anyhow::Error::new(e).context(format!("{}: stream", cam.identity.model))),
        };
        let c: Completion = match reap {
            Ok(c) => c,
            Err(buffer) => {
                // Unplugged: keep the pool, find the same serial again, start over (block id 1).
                resume = Some((Resume::Reconnect, buffer.into_iter().collect()));
                continue;
            }
        };
        let index = reaped;
        reaped += 1;
        let mut ended = None;
        match &c.result {
            Ok(()) => match asm.push(&c.buffer[..c.len]) {
                Assembled::Nothing => {}
                Assembled::Incomplete { block_id } => ended = Some(block_id),
                Assembled::Block { leader, payload } => {
                    let mut px = recycle.try_recv().unwrap_or_default();
                    px.resize(n, 0);
                    let info = leader.payload.image().copied();
                    let ok = info.is_some_and(|i| {
                        i.size_x == width
                            && i.size_y == height
                            && pfnc::u16_from_mono(payload, i.pixel_format, width, height, i.padding_x, &mut px).is_ok()
                    });
                    if ok {
                        let timestamp = info.map_or(0, |i| i.timestamp);
                        let host_ns = clock
                            .host_ns(timestamp)
                            .unwrap_or_else(|| rig.t0.elapsed().as_nanos() as i64);
                        last_host_ns = host_ns;
                        pace.frame(Instant::now());
                        let f = Frame {
                            epoch,
                            block_id: leader.block_id,
                            timestamp,
                            host_ns,
                            settings,
                            width,
                            height,
                            pixels: px,
                        };
                        if let Err(TrySendError::Full(_)) = tx.try_send(f) {
                            asm.counters.dropped_by_consumer += 1;
                        }
                    } else {
                        asm.counters.completed -= 1;
                        asm.counters.incomplete += 1;
                    }
                    last_progress = Instant::now();
                    ended = Some(leader.block_id);
                }
            },
            Err(TransportError::Stall { .. }) if index < stale_until => asm.counters.stale_stalls += 1,
            Err(TransportError::Stall { .. }) => {
                asm.counters.stalls += 1;
                asm.fail_current();
                let transport = cam.ctl.transport_mut();
                match transport.clear_halt(Endpoint::StreamIn) {
                    Ok(()) => stale_until = submitted,
                    Err(TransportError::Disconnected) => {}
                    Err(e) => break Err(anyhow::Error::new(e).context("clearing the stream halt")),
                }
            }
            Err(TransportError::Overflow { .. }) => {
                asm.counters.overflows += 1;
                asm.fail_current();
            }
            Err(TransportError::Timeout { .. }) => asm.counters.timeouts += 1,
            Err(e) => break Err(anyhow::Error::new(e.clone()).context(format!("{}: stream", cam.identity.model))),
        }
        let transport = cam.ctl.transport_mut();
        match transport.stream_submit(c.buffer) {
            Ok(()) => submitted += 1,
            // Seen as a Disconnected completion or reap on the next turn.
            Err(TransportError::Disconnected) => {}
            Err(e) => break Err(e.into()),
        }
        // The master keeps streaming past its last block while the slave is away or has asked
        // for a restart (the restart at the top of the loop then takes it back to frame 0).
        let slave_pending = opts.camera.sync == Sync::Trigger
            && role == Role::Vis
            && (rig.slave_away.load(Ordering::SeqCst) || rig.restart_master.load(Ordering::SeqCst));
        if !slave && !slave_pending && ended.is_some_and(|b| b >= last_block) {
            if role == Role::Vis {
                rig.master_done.store(last_host_ns.max(0) + 1, Ordering::SeqCst);
            }
            break Ok(());
        }
    };
    cam.stop();
    control.add(cam.ctl.counters);
    result?;
    Ok(CameraStats {
        identity: cam.identity.clone(),
        counters: asm.counters,
        control,
        last_block_ids: {
            last_block_ids.push(asm.last_block_id());
            last_block_ids
        },
        width,
        height,
        pixel_format: format.name().unwrap_or("?").to_string(),
        clock: ClockStats {
            latches: clock.latches,
            drift_ppm: (clock.rate() - 1.0) * 1e6,
            max_latch_round_trip_us: clock.max_round_trip_ns as f64 / 1e3,
        },
    })
}

/// Copies the once-per-run files (no frame folders) from `from` into `out`.
fn copy_run_files(from: &Path, out: &Path) -> Result<usize> {
    let mut n = 0;
    for e in std::fs::read_dir(from).with_context(|| format!("reading {}", from.display()))? {
        let e = e?;
        if e.file_type()?.is_file() && e.file_name() != "stats.json" {
            std::fs::copy(e.path(), out.join(e.file_name()))
                .with_context(|| format!("copying {}", e.path().display()))?;
            n += 1;
        }
    }
    Ok(n)
}

/// One VIS/NIR pair handed to an [`acquire_pairs`] sink: a VIS frame and the NIR frame nearest to it in
/// host time (the same trigger).
#[derive(Debug)]
pub struct PairedFrame {
    /// Pairs handed to the sink before this one (0, 1, 2, ...; a frame acquired again after a
    /// reconnect is a new pair).
    pub seq: u64,
    /// Frame index within the master's acquisition (`block_id - 1`), both block ids, epochs and timestamps.
    pub pair: Pair,
    pub vis: Frame,
    pub nir: Frame,
}

/// What the sink wants after a pair.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    Continue,
    /// End the stream: AcquisitionStop on both cameras, transfers cancelled.
    Stop,
}

/// What [`acquire_pairs`] saw.
#[derive(Debug, Clone)]
pub struct PairStats {
    pub vis: CameraStats,
    pub nir: CameraStats,
    /// Pairs handed to the sink.
    pub delivered: u64,
    /// Block ids of frames that found no partner close enough in time (never merged), in arrival order.
    pub unpaired_vis: Vec<u64>,
    pub unpaired_nir: Vec<u64>,
    pub sync: SyncStats,
    pub seconds: f64,
}

/// Frames of one camera kept waiting for a partner at most.
const PAIRING_DEPTH: usize = 16;

/// Streams both cameras of `opts.source` and hands every VIS/NIR pair to `sink` on the calling thread,
/// until `opts.frames` frames of the master's acquisition (block ids 1..=N) are through, the sink
/// returns [`Flow::Stop`] or an error, or a camera fails. Then both cameras stop (AcquisitionStop,
/// stream disabled, transfers cancelled).
///
/// Both cameras are configured ([`CameraHandle::configure`]: with `--sync trigger` the VIS camera
/// strobes the NIR camera's trigger input), the NIR camera is armed first, then the VIS camera
/// starts. Each camera's timestamps are mapped to host time through its clock latches
/// ([`ClockMap`]); a VIS frame and a NIR frame pair when they are the nearest in host time and at most
/// half a frame period apart. A frame no partner came close to is released and listed as unpaired:
/// frames are never merged by block id, so a missed trigger or a reconnect cannot shift the pairing.
///
/// The camera threads never wait for the sink: a frame that finds the pairing channel full is dropped
/// and counted (`dropped_by_consumer`). The sink borrows the pair; its pixel buffers go back to the
/// cameras' pools when it returns (a sink that keeps a frame copies it).
pub fn acquire_pairs(opts: &AcquireOptions, mut sink: impl FnMut(&PairedFrame) -> Result<Flow>) -> Result<PairStats> {
    let source = Source::parse(&opts.source)?;
    if opts.frames == Some(0) {
        bail!("--frames must be at least 1");
    }
    let t0 = Instant::now();
    let mut vis = None;
    let mut nir = None;
    for c in discover(&source)? {
        match c.identity.role() {
            Some(Role::Vis) if vis.is_none() => vis = Some(c),
            Some(Role::Nir) if nir.is_none() => nir = Some(c),
            _ => eprintln!("specfuse-edge: ignoring camera {:?}", c.identity),
        }
    }
    let (Some(mut vis), Some(mut nir)) = (vis, nir) else {
        bail!(
            "{}: need one VIS and one NIR camera (by model name or serial)",
            opts.source
        );
    };
    // The slave is armed before the master's first strobe.
    nir.configure(Role::Nir, &opts.camera)?;
    vis.configure(Role::Vis, &opts.camera)?;
    let period = vis.frame_period_ns().unwrap_or(33_333_333) as i64;
    let nir_started = nir.start(&opts.pixel_format, opts.max_transfer)?;
    let vis_started = vis.start(&opts.pixel_format, opts.max_transfer)?;
    let (vtx, vrx) = bounded::<Frame>(8);
    let (ntx, nrx) = bounded::<Frame>(8);
    let (vrec_tx, vrec_rx) = bounded::<Vec<u16>>(8);
    let (nrec_tx, nrec_rx) = bounded::<Vec<u16>>(8);
    let last = opts.frames.unwrap_or(u64::MAX);
    let mut rig = Rig::new(vec![vis.identity.busid.clone(), nir.identity.busid.clone()]);
    rig.tolerance_ns = period / 2;
    let tol = rig.tolerance_ns;
    let rig = &rig;
    // A camera that fails stops the other one too (it could never pair again).
    let camera = |cam, started, role, tx, recycle, me| {
        let r = stream_camera(cam, started, role, opts, last, tx, recycle, rig, me);
        if r.is_err() {
            rig.stop.store(true, Ordering::SeqCst);
        }
        r
    };
    std::thread::scope(|s| -> Result<PairStats> {
        let vh = s.spawn(move || camera(vis, vis_started, Role::Vis, vtx, vrec_rx, 0));
        let nh = s.spawn(move || camera(nir, nir_started, Role::Nir, ntx, nrec_rx, 1));
        let recycle = [&vrec_tx, &nrec_tx];
        // Each camera's frames arrive in increasing host time.
        let mut pending: [std::collections::VecDeque<Frame>; 2] = Default::default();
        let mut unpaired: [Vec<u64>; 2] = [Vec::new(), Vec::new()];
        let (mut open, mut delivered, mut stopped) = ([true, true], 0u64, false);
        let mut skews = Vec::new();
        let mut sink_err = None;
        while open[0] || open[1] {
            let (me, m) = crossbeam_channel::select! {
                recv(vrx) -> m => (0, m),
                recv(nrx) -> m => (1, m),
            };
            let Ok(f) = m else {
                open[me] = false;
                continue;
            };
            let other = 1 - me;
            // The other camera's frames too early for this frame are too early for every later one.
            while pending[other].front().is_some_and(|o| o.host_ns < f.host_ns - tol) {
                let o = pending[other].pop_front().expect("checked");
                unpaired[other].push(o.block_id);
                let _ = recycle[other].try_send(o.pixels);
            }
            let nearest = pending[other]
                .iter()
                .enumerate()
                .min_by_key(|(_, o)| (o.host_ns - f.host_ns).abs())
                .filter(|(_, o)| (o.host_ns - f.host_ns).abs() <= tol)
                .map(|(i, _)| i);
            let Some(i) = nearest else {
                pending[me].push_back(f);
                if pending[me].len() > PAIRING_DEPTH {
                    let old = pending[me].pop_front().expect("non-empty");
                    unpaired[me].push(old.block_id);
                    let _ = recycle[me].try_send(old.pixels);
                }
                continue;
            };
            for o in pending[other].drain(..i).collect::<Vec<_>>() {
                unpaired[other].push(o.block_id);
                let _ = recycle[other].try_send(o.pixels);
            }
            let partner = pending[other].pop_front().expect("index i is now first");
            let (v, n) = if me == 0 { (f, partner) } else { (partner, f) };
            let id = v.block_id;
            if (1..=last).contains(&id) && !stopped {
                skews.push(n.host_ns - v.host_ns);
                let p = PairedFrame {
                    seq: delivered,
                    pair: Pair {
                        frame: id - 1,
                        epoch: v.epoch,
                        block_id: id,
                        nir_block_id: n.block_id,
                        nir_epoch: n.epoch,
                        vis_timestamp: v.timestamp,
                        nir_timestamp: n.timestamp,
                        skew_ns: n.host_ns - v.host_ns,
                        vis_settings: v.settings,
                        nir_settings: n.settings,
                    },
                    vis: v,
                    nir: n,
                };
                delivered += 1;
                match sink(&p) {
                    Ok(Flow::Continue) => {}
                    Ok(Flow::Stop) => stopped = true,
                    Err(e) => {
                        sink_err = Some(e);
                        stopped = true;
                    }
                }
                if stopped {
                    rig.stop.store(true, Ordering::SeqCst);
                }
                let _ = vrec_tx.try_send(p.vis.pixels);
                let _ = nrec_tx.try_send(p.nir.pixels);
            } else {
                let _ = vrec_tx.try_send(v.pixels);
                let _ = nrec_tx.try_send(n.pixels);
            }
        }
        let vs = vh
            .join()
            .map_err(|_| anyhow::anyhow!("VIS acquisition thread panicked"))?;
        let ns = nh
            .join()
            .map_err(|_| anyhow::anyhow!("NIR acquisition thread panicked"))?;
        if let Some(e) = sink_err {
            return Err(e);
        }
        let (vs, ns) = (vs?, ns?);
        for (u, p) in unpaired.iter_mut().zip(&pending) {
            u.extend(p.iter().map(|f| f.block_id));
        }
        let [unpaired_vis, unpaired_nir] = unpaired;
        Ok(PairStats {
            vis: vs,
            nir: ns,
            delivered,
            unpaired_vis,
            unpaired_nir,
            sync: SyncStats::of(opts.camera.sync, tol, &skews),
            seconds: t0.elapsed().as_secs_f64(),
        })
    })
}

/// `specfuse-edge acquire`: `opts.frames` pairs into `out/frame_NNNNNN/{vis,nir}_raw.pgm` and
/// `out/stats.json` (a sink of [`acquire_pairs`]), with the run files of `run_files` copied beside them.
pub fn acquire(opts: &AcquireOptions, out: &Path, run_files: Option<&Path>) -> Result<AcquireStats> {
    Source::parse(&opts.source)?;
    let Some(frames) = opts.frames.filter(|&n| n > 0) else {
        bail!("--frames must be at least 1");
    };
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    if let Some(r) = run_files {
        copy_run_files(r, out)?;
    }
    // By frame: a frame acquired again after a reconnect is written again (same bytes), listed once.
    let mut pairs = BTreeMap::new();
    // Host times are ns since the rig started, about now.
    let started = std::time::SystemTime::now();
    let s = acquire_pairs(opts, |p| {
        let dir = hil_sim::output::frame_dir(out, p.pair.frame);
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        write_raw(&dir.join("vis_raw.pgm"), &p.vis)?;
        write_raw(&dir.join("nir_raw.pgm"), &p.nir)?;
        for (name, f) in [("vis_raw.pgm", &p.vis), ("nir_raw.pgm", &p.nir)] {
            write_sidecar(&dir.join(name), f, started)?;
        }
        pairs.insert(p.pair.frame, p.pair.clone());
        Ok(Flow::Continue)
    })?;
    let stats = AcquireStats {
        source: opts.source.clone(),
        frames_requested: frames,
        vis: s.vis,
        nir: s.nir,
        pairs: pairs.into_values().collect(),
        unpaired_vis: s.unpaired_vis,
        unpaired_nir: s.unpaired_nir,
        sync: s.sync,
        seconds: s.seconds,
    };
    let json = serde_json::to_string_pretty(&stats)?;
    specfuse_proto::files::write_atomic(&out.join("stats.json"), json.as_bytes())?;
    Ok(stats)
}

/// Writes the frame's metadata sidecar (`specfuse_core::reference`: exposure, gain and temperature as
/// the camera reported them, the exposure start in UTC) beside `image`, when the camera reported all
/// three settings. The sensor id is left empty: a camera does not know its sensor file.
fn write_sidecar(image: &Path, f: &Frame, started: std::time::SystemTime) -> Result<()> {
    let FrameSettings {
        exposure_us: Some(exposure_us),
        gain_db: Some(gain_db),
        temperature_c: Some(sensor_temperature_c),
    } = f.settings
    else {
        return Ok(());
    };
    let at = started + Duration::from_nanos(f.host_ns.max(0) as u64);
    let meta = specfuse_core::reference::FrameMeta {
        sensor_id: String::new(),
        exposure_us,
        gain_db,
        sensor_temperature_c,
        frames_averaged: 1,
        timestamp: rfc3339_utc(at),
    };
    let path = specfuse_core::reference::sidecar_path(image);
    specfuse_proto::files::write_atomic(&path, meta.to_toml().as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

/// `t` as an RFC 3339 UTC time with milliseconds (proleptic Gregorian calendar).
pub fn rfc3339_utc(t: std::time::SystemTime) -> String {
    let d = t.duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
    let secs = d.as_secs() as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil date from days since 1970-01-01 (H. Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}.{:03}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60,
        d.subsec_millis()
    )
}

fn write_raw(path: &Path, f: &Frame) -> Result<()> {
    specfuse_proto::files::write_pgm(path, f.width as usize, f.height as usize, 1023, &f.pixels)
        .with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rfc3339_of_known_instants() {
        let at = |s: u64, ms: u64| std::time::UNIX_EPOCH + Duration::from_millis(s * 1000 + ms);
        assert_eq!(rfc3339_utc(at(0, 0)), "1970-01-01T00:00:00.000Z");
        // `date -u -d @951782400` = Tue Feb 29 00:00:00 UTC 2000 (a leap day of a century leap year).
        assert_eq!(rfc3339_utc(at(951_782_400, 5)), "2000-02-29T00:00:00.005Z");
        // `date -u -d @1797292799` = 2026-12-14T23:59:59Z.
        assert_eq!(rfc3339_utc(at(1_797_292_799, 999)), "2026-12-14T23:59:59.999Z");
    }

    #[test]
    fn clock_map_follows_offset_and_rate() {
        let mut m = ClockMap::default();
        assert_eq!(m.host_ns(5), None);
        let s = |host_ns: i64, device: u64| ClockSample {
            host_ns,
            device,
            round_trip_ns: 100,
        };
        m.add(s(1_000, 7_000_000_000));
        assert_eq!(m.host_ns(7_000_000_500), Some(1_500));
        // A device clock 100 ppm fast, seen 2 s later: the baseline is too short for a rate.
        m.add(s(2_000_001_000, 7_000_000_000 + 2_000_200_000));
        assert_eq!(m.rate(), 1.0);
        assert_eq!(m.host_ns(7_000_000_000 + 2_000_200_000 + 1_000), Some(2_000_002_000));
        // 20 s later.
        m.add(s(20_000_001_000, 7_000_000_000 + 20_002_000_000));
        assert!((m.rate() - 1.0001).abs() < 1e-12, "{}", m.rate());
        let h = m.host_ns(7_000_000_000 + 20_002_000_000 + 1_000_100).unwrap();
        assert!((h - 20_001_001_000).abs() <= 1, "{h}");
    }

    #[test]
    fn sources_parse() {
        assert_eq!(
            Source::parse("usbip://127.0.0.1:1").unwrap(),
            Source::Usbip("127.0.0.1:1".into())
        );
        assert_eq!(Source::parse("usb").unwrap(), Source::Usb(None));
        let two = Source::parse("usb:XIV-1, XIN-2").unwrap();
        assert_eq!(two, Source::Usb(Some("XIV-1, XIN-2".into())));
        assert_eq!(two.serials(), Some(vec!["XIV-1", "XIN-2"]));
        assert!(Source::parse("usb:").is_err());
        let e = Source::parse("gige").unwrap_err().to_string();
        assert!(
            e.contains("usbip://") && e.contains("usb:SERIAL") && e.contains("inproc:SCENE"),
            "{e}"
        );
        let inproc = |scene: &str, seed, repeat_frames| Source::InProcess {
            scene: scene.into(),
            seed,
            repeat_frames,
        };
        assert_eq!(Source::parse("inproc:tissue").unwrap(), inproc("tissue", None, None));
        assert_eq!(
            Source::parse("inproc:tissue:7").unwrap(),
            inproc("tissue", Some(7), None)
        );
        assert_eq!(
            Source::parse("inproc:tissue:7:repeat=2").unwrap(),
            inproc("tissue", Some(7), Some(2))
        );
        assert_eq!(
            Source::parse("inproc:colorchecker:repeat=1").unwrap(),
            inproc("colorchecker", None, Some(1))
        );
        for (bad, why) in [
            ("inproc:", "needs a scene"),
            ("inproc:tissue:x", "not a seed"),
            ("inproc:tissue:repeat=0", "M >= 1"),
            ("inproc:tissue:repeat=1:7", "unexpected"),
        ] {
            let e = Source::parse(bad).unwrap_err().to_string();
            assert!(
                e.contains(why) && e.contains("inproc:SCENE[:SEED][:repeat=M]"),
                "{bad}: {e}"
            );
        }
    }

    #[test]
    fn in_process_source_reconnects_after_an_unplug() {
        // The slave unplugged once the first pair is through: it comes back (same device, same
        // serial), is armed again and has the master restart, as over USB/IP.
        let source = "inproc:colorchecker:9:repeat=1";
        let devices = in_process_devices(&Source::parse(source).unwrap()).unwrap();
        let opts = StreamArgs {
            pixel_format: "Mono10p".into(),
            max_transfer: 1 << 20,
            queue: 8,
            timeout_s: 30.0,
            exposure_us: Some(100.0),
            gain_db: None,
            camera_fps: Some(30.0),
            sync: Sync::Trigger,
        }
        // 90 frames at 30 frames/s: the master is still streaming when the slave is back, even
        // on a loaded host (with 30 a CI run saw the master finish first).
        .options(source, Some(90));
        let mut unplugger = None;
        let s = acquire_pairs(&opts, |p| {
            if p.seq == 0 {
                let d = Arc::clone(&devices);
                unplugger = Some(std::thread::spawn(move || {
                    d.unplug(Camera::Nir, Duration::from_millis(300))
                }));
            }
            Ok(Flow::Continue)
        })
        .unwrap();
        unplugger.unwrap().join().unwrap();
        assert_eq!((s.nir.counters.reconnects, s.vis.counters.restarts), (1, 1), "{s:?}");
        assert!(s.delivered >= 30, "{s:?}");
    }

    #[test]
    fn usb_source_without_usb_fails_cleanly() {
        // This machine has no /dev/bus/usb: discovery must fail with a pointer to the simulator, not
        // panic (rusb's global context would). Where USB exists, it lists the cameras (here: none).
        let source = Source::parse("usb").unwrap();
        match discover(&source) {
            Err(e) => {
                let e = format!("{e:#}");
                assert!(e.contains("usbip://") && e.contains("hil-sim serve"), "{e}");
            }
            Ok(cams) => eprintln!("USB is available here: {} camera(s)", cams.len()),
        }
    }

    #[test]
    fn genicam_features_follow_pvalue() {
        let f = Features::parse(&hil_sim::serve::genicam_xml(specfuse_core::pipeline::Camera::Nir)).unwrap();
        assert_eq!(f.register("Width").unwrap(), (hil_sim::serve::features::WIDTH, 4));
        assert_eq!(
            f.register("AcquisitionStart").unwrap().0,
            hil_sim::serve::features::ACQUISITION_START
        );
        assert_eq!(f.enums["PixelFormat"]["Mono10p"], u64::from(PixelFormat::MONO10P.0));
        assert_eq!(f.register("DeviceSerialNumber").unwrap(), (0x144, 64));
    }

    #[test]
    fn the_slave_pace_is_its_frame_interval_however_long_it_has_waited_since() {
        let t0 = Instant::now();
        let mut p = Pace::default();
        assert_eq!(p.interval(), None);
        p.frame(t0);
        assert_eq!(p.interval(), None, "one frame has no interval");
        for k in 1..=4u32 {
            p.frame(t0 + Duration::from_millis(100) * k);
        }
        assert_eq!(p.interval(), Some(Duration::from_millis(100)));
        std::thread::sleep(Duration::from_millis(30));
        assert_eq!(p.interval(), Some(Duration::from_millis(100)), "waiting is no interval");
    }

    #[test]
    fn assembler_counts_missing_duplicate_and_short() {
        let px: Vec<u16> = (0..64).collect();
        let blk = |id| hil_sim::serve::block_transfers(id, 0, PixelFormat::MONO16, 8, 8, &px, 64).unwrap();
        let mut a = Assembler::new(128, 64);
        let mut completed = 0;
        let feed = |a: &mut Assembler, ts: &[Vec<u8>], completed: &mut i32| {
            for t in ts {
                if let Assembled::Block { payload, .. } = a.push(t) {
                    assert_eq!(payload.len(), 128);
                    *completed += 1;
                }
            }
        };
        feed(&mut a, &blk(1), &mut completed);
        // Block 2 lost entirely, block 3 loses a payload piece (short), block 3 again (duplicate leader).
        let mut b3 = blk(3);
        b3.remove(1);
        feed(&mut a, &b3, &mut completed);
        feed(&mut a, &blk(3), &mut completed);
        // Block 4 without its leader.
        feed(&mut a, &blk(4)[1..], &mut completed);
        feed(&mut a, &blk(5), &mut completed);
        let c = a.counters;
        assert_eq!(completed, 3);
        assert_eq!((c.completed, c.incomplete, c.dropped), (3, 1, 2), "{c:?}");
        assert_eq!((c.short_payloads, c.duplicate_leaders, c.missing_leaders), (1, 1, 1));
    }
}
