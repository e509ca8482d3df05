//! The SFNC features of an emulated camera: register layout ([`features`]), GenICam XML
//! ([`genicam_xml`]), device-side semantics of writes ([`write_hook`]: range checks, selectors, user
//! sets, the timestamp latch, software triggers) and the device clock ([`DeviceClock`]).
//!
//! Every feature is a little-endian register in one block at [`features::BASE`] (integers u32,
//! floats f64, `TimestampLatchValue` u64). Selected features follow the common device pattern: the
//! `LineMode` / `LineSource` registers show the line named by `LineSelector`; the device keeps each
//! line's values in a private area and swaps them in when the selector changes. `UserSetSave` copies
//! the configuration (ROI, pixel format, acquisition, exposure, gain, trigger, lines) into the
//! selected user set, `UserSetLoad` restores it, and at power-on (and after re-enumeration) the device
//! loads the set named by `UserSetDefault`. `Default` is read-only, as SFNC requires.
//!
//! Writes the device cannot accept get a GenCP status, as a real device answers: a value out of range
//! is INVALID_PARAMETER, a ROI or pixel-format change while acquiring is ACCESS_DENIED, a write to
//! `Line0`'s mode (an input) or saving into `Default` is ACCESS_DENIED.

use std::sync::Arc;
use std::time::Instant;

use specfuse_core::pipeline::Camera;
use specfuse_u3v::emulator::{HookAction, RegisterMap, WriteHook};
use specfuse_u3v::gencp::Status;
use specfuse_u3v::pfnc::PixelFormat;
use specfuse_u3v::registers::abrm;

/// Feature register addresses (device addresses).
pub mod features {
    /// Base of the feature block.
    pub const BASE: u64 = 0x0004_0000;
    /// `Width` (RW while not acquiring): ROI width, pixels.
    pub const WIDTH: u64 = BASE;
    /// `Height` (RW while not acquiring): ROI height, pixels.
    pub const HEIGHT: u64 = BASE + 0x04;
    /// `PixelFormat` (RW while not acquiring): PFNC code, Mono16 (default) or Mono10p.
    pub const PIXEL_FORMAT: u64 = BASE + 0x08;
    /// `PayloadSize` (RO): bytes of one image payload in the current pixel format and ROI.
    pub const PAYLOAD_SIZE: u64 = BASE + 0x0C;
    /// `AcquisitionStart` (WO command): write 1.
    pub const ACQUISITION_START: u64 = BASE + 0x10;
    /// `AcquisitionStop` (WO command): write 1.
    pub const ACQUISITION_STOP: u64 = BASE + 0x14;
    /// `AcquisitionActive` (RO): 1 while an acquisition runs.
    pub const ACQUISITION_ACTIVE: u64 = BASE + 0x18;
    /// `OffsetX` (RW while not acquiring).
    pub const OFFSET_X: u64 = BASE + 0x1C;
    /// `OffsetY` (RW while not acquiring).
    pub const OFFSET_Y: u64 = BASE + 0x20;
    /// `WidthMax` (RO): sensor width.
    pub const WIDTH_MAX: u64 = BASE + 0x24;
    /// `HeightMax` (RO): sensor height.
    pub const HEIGHT_MAX: u64 = BASE + 0x28;
    /// `AcquisitionMode` (RW): 0 Continuous, 1 SingleFrame, 2 MultiFrame.
    pub const ACQUISITION_MODE: u64 = BASE + 0x2C;
    /// `AcquisitionFrameCount` (RW): frames of a MultiFrame acquisition, >= 1.
    pub const ACQUISITION_FRAME_COUNT: u64 = BASE + 0x30;
    /// `AcquisitionFrameRate` (RW, f64 Hz): free-running frame rate, 0.1..=200 ([`super::FRAME_RATE_HZ`]);
    /// the period is never shorter than exposure + readout.
    pub const ACQUISITION_FRAME_RATE: u64 = BASE + 0x38;
    /// `ExposureTime` (RW, f64 us): 10..=1_000_000.
    pub const EXPOSURE_TIME: u64 = BASE + 0x40;
    /// `Gain` (RW, f64 dB): 0..=24.
    pub const GAIN: u64 = BASE + 0x48;
    /// `TriggerSelector` (RW): 0 FrameStart (the only trigger).
    pub const TRIGGER_SELECTOR: u64 = BASE + 0x50;
    /// `TriggerMode` (RW): 0 Off (free running), 1 On.
    pub const TRIGGER_MODE: u64 = BASE + 0x54;
    /// `TriggerSource` (RW): 0 Line0 (the opto-isolated input), 1 Software.
    pub const TRIGGER_SOURCE: u64 = BASE + 0x58;
    /// `TriggerSoftware` (WO command).
    pub const TRIGGER_SOFTWARE: u64 = BASE + 0x5C;
    /// `LineSelector` (RW): 0 Line0 (input), 1 Line1 (output).
    pub const LINE_SELECTOR: u64 = BASE + 0x60;
    /// `LineMode` of the selected line (RW for Line1): 0 Input, 1 Output.
    pub const LINE_MODE: u64 = BASE + 0x64;
    /// `LineSource` of the selected line (RW for an output): 0 Off, 1 ExposureActive.
    pub const LINE_SOURCE: u64 = BASE + 0x68;
    /// `UserSetSelector` (RW): 0 Default, 1 UserSet1.
    pub const USER_SET_SELECTOR: u64 = BASE + 0x6C;
    /// `UserSetLoad` (WO command).
    pub const USER_SET_LOAD: u64 = BASE + 0x70;
    /// `UserSetSave` (WO command; not for Default).
    pub const USER_SET_SAVE: u64 = BASE + 0x74;
    /// `UserSetDefault` (RW): the set loaded at power-on, 0 Default or 1 UserSet1.
    pub const USER_SET_DEFAULT: u64 = BASE + 0x78;
    /// `DeviceTemperature` (RO, f64 degrees C): the sensor warms from 35 C towards 43 C after power-on.
    pub const DEVICE_TEMPERATURE: u64 = BASE + 0x80;
    /// `TimestampLatch` (WO command): copies the device clock into `TimestampLatchValue`.
    pub const TIMESTAMP_LATCH: u64 = BASE + 0x88;
    /// `TimestampLatchValue` (RO, u64 ns of the device clock).
    pub const TIMESTAMP_LATCH_VALUE: u64 = BASE + 0x90;
    /// Size of the public block.
    pub const LEN: usize = 0x98;

    /// Private device state (not in the XML): per-line (mode, source) pairs, 8 bytes per line.
    pub(crate) const LINES: u64 = BASE + 0x100;
    /// Private: software triggers written and not yet consumed (u32).
    pub(crate) const SOFTWARE_TRIGGERS: u64 = BASE + 0x180;
    /// Private: UserSet1's stored configuration (the [`super::CONFIGURATION`] registers in order).
    pub(crate) const USER_SET1: u64 = BASE + 0x200;
    /// Private: 1 once UserSet1 holds a saved configuration.
    pub(crate) const USER_SET1_VALID: u64 = BASE + 0x1F0;
    /// Size of the whole block, private parts included.
    pub(crate) const BLOCK_LEN: usize = 0x300;
}

/// Readout time per sensor row, ns (the period is at least exposure + rows x this): 1088 rows read
/// out in 5.44 ms, about 180 full frames/s at a short exposure, as a USB3 xiSpec-class camera.
pub const ROW_TIME_NS: u64 = 5_000;
/// The `AcquisitionFrameRate` range, frames/s (min, max).
pub const FRAME_RATE_HZ: (f64, f64) = (0.1, 200.0);
/// Sensor temperature at power-on and its asymptote, degrees C, and the warm-up time constant, s.
pub const TEMPERATURE_C: (f64, f64, f64) = (35.0, 43.0, 600.0);

/// The configuration registers a user set stores: (address, length).
pub const CONFIGURATION: [(u64, usize); 13] = [
    (features::WIDTH, 4),
    (features::HEIGHT, 4),
    (features::OFFSET_X, 4),
    (features::OFFSET_Y, 4),
    (features::PIXEL_FORMAT, 4),
    (features::ACQUISITION_MODE, 4),
    (features::ACQUISITION_FRAME_COUNT, 4),
    (features::ACQUISITION_FRAME_RATE, 8),
    (features::EXPOSURE_TIME, 8),
    (features::GAIN, 8),
    (features::TRIGGER_MODE, 4),
    (features::TRIGGER_SOURCE, 4),
    (features::LINES, 16),
];

/// A device's clock: `offset_ns + world * (1 + drift_ppm 1e-6)`, world time counted from the
/// simulator's start (one world clock for both cameras).
#[derive(Debug, Clone, Copy)]
pub struct DeviceClock {
    pub start: Instant,
    pub offset_ns: u64,
    pub drift_ppm: f64,
}

impl DeviceClock {
    /// World time now, ns since the simulator started.
    pub fn world_now_ns(&self) -> u64 {
        self.start.elapsed().as_nanos() as u64
    }

    /// The device's reading at world time `world_ns`.
    pub fn device_ns(&self, world_ns: u64) -> u64 {
        self.offset_ns + (world_ns as f64 * (1.0 + self.drift_ppm * 1e-6)).round() as u64
    }
}

/// The configuration the producer reads from the registers at each turn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Config {
    pub width: u32,
    pub height: u32,
    pub offset_x: u32,
    pub offset_y: u32,
    pub format: PixelFormat,
    /// Blocks per acquisition (None: continuous).
    pub frames: Option<u64>,
    pub frame_rate_hz: f64,
    pub exposure_us: f64,
    pub gain_db: f64,
    /// Some(source) with TriggerMode On: 0 Line0, 1 Software.
    pub trigger: Option<u32>,
    /// Line1 is an output driven by ExposureActive (the strobe to the other camera).
    pub strobe_out: bool,
}

impl Config {
    /// The frame period: the frame rate's, or exposure + readout if that is longer, ns.
    pub fn period_ns(&self) -> u64 {
        let rate = (1e9 / self.frame_rate_hz.max(FRAME_RATE_HZ.0)).round() as u64;
        rate.max(self.busy_ns())
    }

    /// Exposure plus readout: how long the sensor is busy after a frame starts, ns.
    pub fn busy_ns(&self) -> u64 {
        (self.exposure_us * 1e3).round() as u64 + u64::from(self.height) * ROW_TIME_NS
    }
}

pub(crate) fn get_u32(r: &RegisterMap, addr: u64) -> u32 {
    r.read(addr, 4)
        .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .unwrap_or(0)
}

pub(crate) fn get_f64(r: &RegisterMap, addr: u64) -> f64 {
    r.read(addr, 8)
        .map(|b| f64::from_le_bytes(b.try_into().unwrap_or([0; 8])))
        .unwrap_or(0.0)
}

pub(crate) fn set(r: &mut RegisterMap, addr: u64, bytes: &[u8]) {
    let _ = r.poke(addr, bytes);
}

/// Reads the configuration from the registers.
pub fn config(r: &RegisterMap) -> Config {
    let mode = get_u32(r, features::ACQUISITION_MODE);
    let line1 = features::LINES + 8;
    Config {
        width: get_u32(r, features::WIDTH),
        height: get_u32(r, features::HEIGHT),
        offset_x: get_u32(r, features::OFFSET_X),
        offset_y: get_u32(r, features::OFFSET_Y),
        format: PixelFormat(get_u32(r, features::PIXEL_FORMAT)),
        frames: match mode {
            1 => Some(1),
            2 => Some(u64::from(get_u32(r, features::ACQUISITION_FRAME_COUNT).max(1))),
            _ => None,
        },
        frame_rate_hz: get_f64(r, features::ACQUISITION_FRAME_RATE),
        exposure_us: get_f64(r, features::EXPOSURE_TIME),
        gain_db: get_f64(r, features::GAIN),
        trigger: (get_u32(r, features::TRIGGER_MODE) == 1).then(|| get_u32(r, features::TRIGGER_SOURCE)),
        strobe_out: get_u32(r, line1) == 1 && get_u32(r, line1 + 4) == 1,
    }
}

/// The factory configuration of a camera with a `w` x `h` sensor: full ROI, Mono16, continuous at
/// `frame_rate_hz`, 10 ms exposure (the simulator's nominal, see [`crate::output::EXPOSURE_US`]), 0 dB, free
/// running, Line1 off.
pub fn factory_block(w: u32, h: u32, frame_rate_hz: f64) -> Vec<u8> {
    let mut b = vec![0u8; features::BLOCK_LEN];
    let mut put = |addr: u64, bytes: &[u8]| {
        let o = (addr - features::BASE) as usize;
        b[o..o + bytes.len()].copy_from_slice(bytes);
    };
    put(features::WIDTH, &w.to_le_bytes());
    put(features::HEIGHT, &h.to_le_bytes());
    put(features::WIDTH_MAX, &w.to_le_bytes());
    put(features::HEIGHT_MAX, &h.to_le_bytes());
    put(features::PIXEL_FORMAT, &PixelFormat::MONO16.0.to_le_bytes());
    put(features::ACQUISITION_FRAME_COUNT, &1u32.to_le_bytes());
    put(
        features::ACQUISITION_FRAME_RATE,
        &frame_rate_hz.clamp(FRAME_RATE_HZ.0, FRAME_RATE_HZ.1).to_le_bytes(),
    );
    put(features::EXPOSURE_TIME, &crate::output::EXPOSURE_US.to_le_bytes());
    put(features::GAIN, &crate::output::GAIN_DB.to_le_bytes());
    put(features::DEVICE_TEMPERATURE, &TEMPERATURE_C.0.to_le_bytes());
    b
}

/// The writable byte ranges of the block (relative to its base), for [`RegisterMap::add_block`].
pub fn writable_ranges() -> Vec<std::ops::Range<usize>> {
    use features::*;
    let r = |a: u64, n: usize| (a - BASE) as usize..(a - BASE) as usize + n;
    let mut v = vec![
        r(WIDTH, 12),
        r(ACQUISITION_START, 8),
        r(OFFSET_X, 8),
        r(ACQUISITION_MODE, 8),
        r(ACQUISITION_FRAME_RATE, 0x50 - 0x38),
        r(TRIGGER_SELECTOR, 0x80 - 0x50),
        r(TIMESTAMP_LATCH, 4),
    ];
    v.retain(|x| !x.is_empty());
    v
}

fn loads(r: &mut RegisterMap, from: u64) {
    let mut at = from;
    for (addr, len) in CONFIGURATION {
        let bytes = r.read(at, len).map(<[u8]>::to_vec).unwrap_or_default();
        set(r, addr, &bytes);
        at += len as u64;
    }
    refresh_line_view(r);
}

fn saves(r: &mut RegisterMap, to: u64) {
    let mut at = to;
    for (addr, len) in CONFIGURATION {
        let bytes = r.read(addr, len).map(<[u8]>::to_vec).unwrap_or_default();
        set(r, at, &bytes);
        at += len as u64;
    }
}

fn refresh_line_view(r: &mut RegisterMap) {
    let line = u64::from(get_u32(r, features::LINE_SELECTOR).min(1));
    let mode = get_u32(r, features::LINES + line * 8);
    let source = get_u32(r, features::LINES + line * 8 + 4);
    set(r, features::LINE_MODE, &mode.to_le_bytes());
    set(r, features::LINE_SOURCE, &source.to_le_bytes());
}

fn load_factory(r: &mut RegisterMap, factory: &[u8]) {
    for (addr, len) in CONFIGURATION {
        let o = (addr - features::BASE) as usize;
        set(r, addr, &factory[o..o + len]);
    }
    refresh_line_view(r);
}

/// Power-on / re-enumeration: the set named by `UserSetDefault` is loaded (`factory`, the block of
/// [`factory_block`], for Default), commands and status cleared. User sets survive.
pub fn power_on(r: &mut RegisterMap, factory: &[u8]) {
    if get_u32(r, features::USER_SET_DEFAULT) == 1 && get_u32(r, features::USER_SET1_VALID) == 1 {
        loads(r, features::USER_SET1);
    } else {
        load_factory(r, factory);
    }
    for a in [
        features::ACQUISITION_START,
        features::ACQUISITION_STOP,
        features::ACQUISITION_ACTIVE,
        features::TRIGGER_SOFTWARE,
        features::SOFTWARE_TRIGGERS,
    ] {
        set(r, a, &0u32.to_le_bytes());
    }
}

fn u32_of(data: &[u8]) -> Option<u32> {
    Some(u32::from_le_bytes(data.get(..4)?.try_into().ok()?))
}

fn f64_of(data: &[u8]) -> Option<f64> {
    Some(f64::from_le_bytes(data.get(..8)?.try_into().ok()?))
}

/// The device-side semantics of writes to camera `c`'s feature block and ABRM timestamp latch.
pub fn write_hook(clock: Arc<DeviceClock>, factory: Vec<u8>) -> WriteHook {
    use features::*;
    WriteHook(Box::new(move |r: &mut RegisterMap, addr: u64, data: &[u8]| {
        let acquiring = get_u32(r, ACQUISITION_ACTIVE) == 1 || get_u32(r, ACQUISITION_START) == 1;
        let v = u32_of(data);
        let in_range = |ok: bool| {
            if ok {
                Ok(HookAction::Write)
            } else {
                Err(Status::INVALID_PARAMETER)
            }
        };
        match addr {
            // The ABRM latch and the SFNC one both latch the device clock.
            a if a == abrm::TIMESTAMP_LATCH.offset => {
                let now = clock.device_ns(clock.world_now_ns());
                set(r, abrm::TIMESTAMP.offset, &now.to_le_bytes());
                Ok(HookAction::Done)
            }
            TIMESTAMP_LATCH => {
                let now = clock.device_ns(clock.world_now_ns());
                set(r, TIMESTAMP_LATCH_VALUE, &now.to_le_bytes());
                Ok(HookAction::Done)
            }
            // Start and stop take effect at once for the host (the producer acts on them next turn).
            ACQUISITION_START | ACQUISITION_STOP => {
                let active = u32::from(addr == ACQUISITION_START);
                set(r, ACQUISITION_ACTIVE, &active.to_le_bytes());
                if addr == ACQUISITION_STOP {
                    set(r, ACQUISITION_START, &0u32.to_le_bytes());
                }
                Ok(HookAction::Write)
            }
            WIDTH | HEIGHT | OFFSET_X | OFFSET_Y | PIXEL_FORMAT if acquiring => Err(Status::ACCESS_DENIED),
            WIDTH | HEIGHT | OFFSET_X | OFFSET_Y => {
                let v = v.ok_or(Status::INVALID_PARAMETER)?;
                let (wmax, hmax) = (get_u32(r, WIDTH_MAX), get_u32(r, HEIGHT_MAX));
                let (w, h, x, y) = match addr {
                    WIDTH => (v, get_u32(r, HEIGHT), get_u32(r, OFFSET_X), get_u32(r, OFFSET_Y)),
                    HEIGHT => (get_u32(r, WIDTH), v, get_u32(r, OFFSET_X), get_u32(r, OFFSET_Y)),
                    OFFSET_X => (get_u32(r, WIDTH), get_u32(r, HEIGHT), v, get_u32(r, OFFSET_Y)),
                    _ => (get_u32(r, WIDTH), get_u32(r, HEIGHT), get_u32(r, OFFSET_X), v),
                };
                in_range(w >= 16 && h >= 16 && x as u64 + w as u64 <= wmax as u64 && y as u64 + h as u64 <= hmax as u64)
            }
            PIXEL_FORMAT => in_range(v.is_some_and(|f| f == PixelFormat::MONO16.0 || f == PixelFormat::MONO10P.0)),
            ACQUISITION_MODE => in_range(v.is_some_and(|m| m <= 2)),
            ACQUISITION_FRAME_COUNT => in_range(v.is_some_and(|n| n >= 1)),
            ACQUISITION_FRAME_RATE => {
                in_range(f64_of(data).is_some_and(|f| (FRAME_RATE_HZ.0..=FRAME_RATE_HZ.1).contains(&f)))
            }
            EXPOSURE_TIME => in_range(f64_of(data).is_some_and(|t| (10.0..=1e6).contains(&t))),
            GAIN => in_range(f64_of(data).is_some_and(|g| (0.0..=24.0).contains(&g))),
            TRIGGER_SELECTOR => in_range(v == Some(0)),
            TRIGGER_MODE | TRIGGER_SOURCE | LINE_SELECTOR | USER_SET_SELECTOR | USER_SET_DEFAULT => {
                if v.is_none_or(|x| x > 1) {
                    return Err(Status::INVALID_PARAMETER);
                }
                if addr == USER_SET_DEFAULT && v == Some(1) && get_u32(r, USER_SET1_VALID) != 1 {
                    return Err(Status::ACCESS_DENIED);
                }
                set(r, addr, data);
                if addr == LINE_SELECTOR {
                    refresh_line_view(r);
                }
                Ok(HookAction::Done)
            }
            LINE_MODE | LINE_SOURCE => {
                let v = v.filter(|&x| x <= 1).ok_or(Status::INVALID_PARAMETER)?;
                let line = u64::from(get_u32(r, LINE_SELECTOR).min(1));
                // Line0 is an input; only an output has a source.
                let mode = get_u32(r, LINES + line * 8);
                if line == 0 && v != 0 {
                    return Err(Status::ACCESS_DENIED);
                }
                if addr == LINE_SOURCE && mode != 1 && v != 0 {
                    return Err(Status::ACCESS_DENIED);
                }
                let slot = LINES + line * 8 + if addr == LINE_MODE { 0 } else { 4 };
                set(r, slot, &v.to_le_bytes());
                if addr == LINE_MODE && v == 0 {
                    set(r, LINES + line * 8 + 4, &0u32.to_le_bytes());
                }
                refresh_line_view(r);
                Ok(HookAction::Done)
            }
            TRIGGER_SOFTWARE => {
                let n = get_u32(r, SOFTWARE_TRIGGERS).saturating_add(1);
                set(r, SOFTWARE_TRIGGERS, &n.to_le_bytes());
                Ok(HookAction::Done)
            }
            USER_SET_SAVE => match get_u32(r, USER_SET_SELECTOR) {
                1 => {
                    saves(r, USER_SET1);
                    set(r, USER_SET1_VALID, &1u32.to_le_bytes());
                    Ok(HookAction::Done)
                }
                _ => Err(Status::ACCESS_DENIED),
            },
            USER_SET_LOAD if acquiring => Err(Status::ACCESS_DENIED),
            USER_SET_LOAD => {
                match get_u32(r, USER_SET_SELECTOR) {
                    1 if get_u32(r, USER_SET1_VALID) == 1 => loads(r, USER_SET1),
                    1 => return Err(Status::ACCESS_DENIED),
                    _ => load_factory(r, &factory),
                }
                Ok(HookAction::Done)
            }
            _ => Ok(HookAction::Write),
        }
    }))
}

/// The sensor temperature `world_ns` after power-on.
pub fn temperature_c(since_power_on_ns: u64) -> f64 {
    let (t0, t1, tau) = TEMPERATURE_C;
    t1 - (t1 - t0) * (-(since_power_on_ns as f64 * 1e-9) / tau).exp()
}

/// Model name of an emulated camera (the edge identifies the cameras by the `VIS` / `NIR` in it).
pub fn model_name(c: Camera) -> &'static str {
    match c {
        Camera::Vis => "specfuse-sim VIS 4x4",
        Camera::Nir => "specfuse-sim NIR 5x5",
    }
}

/// The GenICam XML of an emulated camera: the SFNC features above, the identity strings in the ABRM.
pub fn genicam_xml(c: Camera) -> String {
    use features::*;
    let int_reg = |name: &str, addr: u64, len: u32, access: &str| {
        format!(
            "  <IntReg Name=\"{name}\"><Address>{addr:#x}</Address><Length>{len}</Length><AccessMode>{access}</AccessMode>\
             <pPort>Device</pPort><Sign>Unsigned</Sign><Endianess>LittleEndian</Endianess></IntReg>\n"
        )
    };
    let integer = |name: &str, addr: u64, access: &str| {
        format!(
            "  <Integer Name=\"{name}\"><pValue>{name}Reg</pValue></Integer>\n{}",
            int_reg(&format!("{name}Reg"), addr, 4, access)
        )
    };
    let float = |name: &str, addr: u64, access: &str, min: f64, max: f64, unit: &str| {
        format!(
            "  <Float Name=\"{name}\"><pValue>{name}Reg</pValue><Min>{min}</Min><Max>{max}</Max><Unit>{unit}</Unit></Float>\n\
             \x20 <FloatReg Name=\"{name}Reg\"><Address>{addr:#x}</Address><Length>8</Length><AccessMode>{access}</AccessMode>\
             <pPort>Device</pPort><Endianess>LittleEndian</Endianess></FloatReg>\n"
        )
    };
    let string_reg = |name: &str, addr: u64| {
        format!(
            "  <StringReg Name=\"{name}\"><Address>{addr:#x}</Address><Length>64</Length><AccessMode>RO</AccessMode>\
             <pPort>Device</pPort></StringReg>\n"
        )
    };
    let command = |name: &str, addr: u64| {
        format!(
            "  <Command Name=\"{name}\"><pValue>{name}Reg</pValue><CommandValue>1</CommandValue></Command>\n{}",
            int_reg(&format!("{name}Reg"), addr, 4, "WO")
        )
    };
    let enumeration = |name: &str, addr: u64, entries: &[(&str, u32)]| {
        let e: String = entries
            .iter()
            .map(|(n, v)| format!("<EnumEntry Name=\"{n}\"><Value>{v:#x}</Value></EnumEntry>"))
            .collect();
        format!(
            "  <Enumeration Name=\"{name}\">{e}<pValue>{name}Reg</pValue></Enumeration>\n{}",
            int_reg(&format!("{name}Reg"), addr, 4, "RW")
        )
    };
    let mut x = format!(
        "<?xml version=\"1.0\" encoding=\"utf-8\"?>\n<RegisterDescription ModelName=\"{}\" VendorName=\"specfuse\" \
         StandardNameSpace=\"None\" SchemaMajorVersion=\"1\" SchemaMinorVersion=\"1\" SchemaSubMinorVersion=\"0\" \
         MajorVersion=\"1\" MinorVersion=\"1\" SubMinorVersion=\"0\" ProductGuid=\"00000000-0000-0000-0000-000000000000\" \
         VersionGuid=\"00000000-0000-0000-0000-000000000001\" xmlns=\"http://www.genicam.org/GenApi/Version_1_1\">\n",
        model_name(c)
    );
    x += &string_reg("DeviceVendorName", 0x0004);
    x += &string_reg("DeviceModelName", 0x0044);
    x += &string_reg("DeviceSerialNumber", 0x0144);
    x += &integer("Width", WIDTH, "RW");
    x += &integer("Height", HEIGHT, "RW");
    x += &integer("OffsetX", OFFSET_X, "RW");
    x += &integer("OffsetY", OFFSET_Y, "RW");
    x += &integer("WidthMax", WIDTH_MAX, "RO");
    x += &integer("HeightMax", HEIGHT_MAX, "RO");
    x += &enumeration(
        "PixelFormat",
        PIXEL_FORMAT,
        &[("Mono16", PixelFormat::MONO16.0), ("Mono10p", PixelFormat::MONO10P.0)],
    );
    x += &integer("PayloadSize", PAYLOAD_SIZE, "RO");
    x += &enumeration(
        "AcquisitionMode",
        ACQUISITION_MODE,
        &[("Continuous", 0), ("SingleFrame", 1), ("MultiFrame", 2)],
    );
    x += &integer("AcquisitionFrameCount", ACQUISITION_FRAME_COUNT, "RW");
    x += &float(
        "AcquisitionFrameRate",
        ACQUISITION_FRAME_RATE,
        "RW",
        FRAME_RATE_HZ.0,
        FRAME_RATE_HZ.1,
        "Hz",
    );
    x += &command("AcquisitionStart", ACQUISITION_START);
    x += &command("AcquisitionStop", ACQUISITION_STOP);
    x += &integer("AcquisitionActive", ACQUISITION_ACTIVE, "RO");
    x += &float("ExposureTime", EXPOSURE_TIME, "RW", 10.0, 1e6, "us");
    x += &float("Gain", GAIN, "RW", 0.0, 24.0, "dB");
    x += &enumeration("TriggerSelector", TRIGGER_SELECTOR, &[("FrameStart", 0)]);
    x += &enumeration("TriggerMode", TRIGGER_MODE, &[("Off", 0), ("On", 1)]);
    x += &enumeration("TriggerSource", TRIGGER_SOURCE, &[("Line0", 0), ("Software", 1)]);
    x += &command("TriggerSoftware", TRIGGER_SOFTWARE);
    x += &enumeration("LineSelector", LINE_SELECTOR, &[("Line0", 0), ("Line1", 1)]);
    x += &enumeration("LineMode", LINE_MODE, &[("Input", 0), ("Output", 1)]);
    x += &enumeration("LineSource", LINE_SOURCE, &[("Off", 0), ("ExposureActive", 1)]);
    x += &enumeration("UserSetSelector", USER_SET_SELECTOR, &[("Default", 0), ("UserSet1", 1)]);
    x += &command("UserSetLoad", USER_SET_LOAD);
    x += &command("UserSetSave", USER_SET_SAVE);
    x += &enumeration("UserSetDefault", USER_SET_DEFAULT, &[("Default", 0), ("UserSet1", 1)]);
    x += &float("DeviceTemperature", DEVICE_TEMPERATURE, "RO", -40.0, 125.0, "C");
    x += &command("TimestampLatch", TIMESTAMP_LATCH);
    x += &int_reg("TimestampLatchValue", TIMESTAMP_LATCH_VALUE, 8, "RO");
    x += "  <Port Name=\"Device\"/>\n</RegisterDescription>\n";
    x
}

#[cfg(test)]
mod tests {
    use super::*;

    fn device() -> (RegisterMap, WriteHook, Vec<u8>, Arc<DeviceClock>) {
        let factory = factory_block(2048, 1088, 30.0);
        let mut r = RegisterMap::new();
        r.add_block(features::BASE, factory.clone(), writable_ranges());
        let clock = Arc::new(DeviceClock {
            start: Instant::now(),
            offset_ns: 5_000_000_000,
            drift_ppm: 100.0,
        });
        let hook = write_hook(Arc::clone(&clock), factory.clone());
        (r, hook, factory, clock)
    }

    fn write(r: &mut RegisterMap, h: &mut WriteHook, addr: u64, data: &[u8]) -> Result<(), Status> {
        match (h.0)(r, addr, data)? {
            HookAction::Write => r.write(addr, data),
            HookAction::Done => Ok(()),
        }
    }

    #[test]
    fn ranges_and_acquisition_lock_are_gencp_statuses() {
        let (mut r, mut h, _, _) = device();
        use features::*;
        assert_eq!(
            write(&mut r, &mut h, EXPOSURE_TIME, &5.0f64.to_le_bytes()),
            Err(Status::INVALID_PARAMETER)
        );
        assert_eq!(write(&mut r, &mut h, EXPOSURE_TIME, &2500.0f64.to_le_bytes()), Ok(()));
        assert_eq!(config(&r).exposure_us, 2500.0);
        assert_eq!(
            write(&mut r, &mut h, ACQUISITION_FRAME_RATE, &200.5f64.to_le_bytes()),
            Err(Status::INVALID_PARAMETER)
        );
        assert_eq!(
            write(&mut r, &mut h, ACQUISITION_FRAME_RATE, &200.0f64.to_le_bytes()),
            Ok(())
        );
        assert_eq!(
            write(&mut r, &mut h, GAIN, &30.0f64.to_le_bytes()),
            Err(Status::INVALID_PARAMETER)
        );
        assert_eq!(
            write(&mut r, &mut h, WIDTH, &4096u32.to_le_bytes()),
            Err(Status::INVALID_PARAMETER)
        );
        assert_eq!(
            write(&mut r, &mut h, PIXEL_FORMAT, &0x0101_0008u32.to_le_bytes()),
            Err(Status::INVALID_PARAMETER)
        );
        assert_eq!(
            write(&mut r, &mut h, PAYLOAD_SIZE, &1u32.to_le_bytes()),
            Err(Status::WRITE_PROTECT)
        );
        assert_eq!(write(&mut r, &mut h, ACQUISITION_START, &1u32.to_le_bytes()), Ok(()));
        assert_eq!(
            write(&mut r, &mut h, WIDTH, &1024u32.to_le_bytes()),
            Err(Status::ACCESS_DENIED)
        );
        assert_eq!(write(&mut r, &mut h, ACQUISITION_STOP, &1u32.to_le_bytes()), Ok(()));
        assert_eq!(write(&mut r, &mut h, WIDTH, &1024u32.to_le_bytes()), Ok(()));
        // Exposure 2.5 ms + 1088 rows x 5 us readout (5.44 ms) = 7.94 ms: at 150 frames/s (6.67 ms) the
        // period is busy-limited, at 90 frames/s (11.1 ms) rate-limited.
        let c = Config {
            frame_rate_hz: 150.0,
            ..config(&r)
        };
        assert_eq!(c.busy_ns(), 7_940_000);
        assert_eq!(c.period_ns(), 7_940_000);
        assert_eq!(
            Config {
                frame_rate_hz: 90.0,
                ..c
            }
            .period_ns(),
            11_111_111
        );
        assert_eq!(
            Config {
                frame_rate_hz: 30.0,
                ..c
            }
            .period_ns(),
            33_333_333
        );
    }

    #[test]
    fn line_selector_shows_each_lines_mode_and_source() {
        let (mut r, mut h, _, _) = device();
        use features::*;
        // Line0 is an input.
        assert_eq!(
            write(&mut r, &mut h, LINE_MODE, &1u32.to_le_bytes()),
            Err(Status::ACCESS_DENIED)
        );
        write(&mut r, &mut h, LINE_SELECTOR, &1u32.to_le_bytes()).unwrap();
        // A source needs an output.
        assert_eq!(
            write(&mut r, &mut h, LINE_SOURCE, &1u32.to_le_bytes()),
            Err(Status::ACCESS_DENIED)
        );
        write(&mut r, &mut h, LINE_MODE, &1u32.to_le_bytes()).unwrap();
        write(&mut r, &mut h, LINE_SOURCE, &1u32.to_le_bytes()).unwrap();
        assert!(config(&r).strobe_out);
        write(&mut r, &mut h, LINE_SELECTOR, &0u32.to_le_bytes()).unwrap();
        assert_eq!((get_u32(&r, LINE_MODE), get_u32(&r, LINE_SOURCE)), (0, 0));
        write(&mut r, &mut h, LINE_SELECTOR, &1u32.to_le_bytes()).unwrap();
        assert_eq!((get_u32(&r, LINE_MODE), get_u32(&r, LINE_SOURCE)), (1, 1));
    }

    #[test]
    fn user_set_saved_loaded_and_used_at_power_on() {
        let (mut r, mut h, factory, _) = device();
        use features::*;
        // UserSet1 cannot be the default before it was saved; Default cannot be saved.
        assert_eq!(
            write(&mut r, &mut h, USER_SET_DEFAULT, &1u32.to_le_bytes()),
            Err(Status::ACCESS_DENIED)
        );
        assert_eq!(
            write(&mut r, &mut h, USER_SET_SAVE, &1u32.to_le_bytes()),
            Err(Status::ACCESS_DENIED)
        );
        write(&mut r, &mut h, EXPOSURE_TIME, &4000.0f64.to_le_bytes()).unwrap();
        write(&mut r, &mut h, TRIGGER_MODE, &1u32.to_le_bytes()).unwrap();
        write(&mut r, &mut h, USER_SET_SELECTOR, &1u32.to_le_bytes()).unwrap();
        write(&mut r, &mut h, USER_SET_SAVE, &1u32.to_le_bytes()).unwrap();
        write(&mut r, &mut h, EXPOSURE_TIME, &9000.0f64.to_le_bytes()).unwrap();
        write(&mut r, &mut h, USER_SET_LOAD, &1u32.to_le_bytes()).unwrap();
        assert_eq!(config(&r).exposure_us, 4000.0);
        // Power-on with Default as the default set: the factory configuration.
        power_on(&mut r, &factory);
        assert_eq!((config(&r).exposure_us, config(&r).trigger), (10_000.0, None));
        write(&mut r, &mut h, USER_SET_DEFAULT, &1u32.to_le_bytes()).unwrap();
        power_on(&mut r, &factory);
        assert_eq!((config(&r).exposure_us, config(&r).trigger), (4000.0, Some(0)));
    }

    #[test]
    fn timestamp_latch_reads_the_device_clock() {
        let (mut r, mut h, _, clock) = device();
        let before = clock.device_ns(clock.world_now_ns());
        write(&mut r, &mut h, features::TIMESTAMP_LATCH, &1u32.to_le_bytes()).unwrap();
        let after = clock.device_ns(clock.world_now_ns());
        let v = u64::from_le_bytes(r.read(features::TIMESTAMP_LATCH_VALUE, 8).unwrap().try_into().unwrap());
        assert!(before <= v && v <= after, "{before} <= {v} <= {after}");
        assert!(v >= 5_000_000_000);
        // The warm-up curve starts at 35 C and approaches 43 C.
        assert_eq!(temperature_c(0), 35.0);
        assert!((temperature_c(600_000_000_000) - (43.0 - 8.0 / std::f64::consts::E)).abs() < 1e-9);
    }
}
