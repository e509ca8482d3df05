//! `specfuse-edge bench-acquire`: acquisition throughput of [`acquire_pairs`] over each transport.
//!
//! The cameras are `hil-sim serve`'s emulated pair with `repeat_frames` = 1 (the scene rendered once
//! per camera, then cached: frames cost the emulator what they cost a camera, packing and copying),
//! exposure 100 us, VIS frame rate 200 Hz (the readout, 1088 rows x 5 us, caps it at about 180 Hz),
//! the NIR camera triggered by the VIS strobe. Transports:
//!
//! - `inproc`: the devices in this process through [`specfuse_u3v::emulator::SharedDevice`] (no
//!   socket); the emulator's CPU is this process's too.
//! - `usbip-thread`: the same devices behind a USB/IP server on loopback, in this process.
//! - `usbip-process`: a `hil-sim serve` child process on loopback, so this process's CPU is the
//!   edge's alone (the child's is reported beside it).
//!
//! Per transport the devices start once and one short acquisition warms them up (the render); then
//! per pixel format one acquisition of `pairs + 1` pairs, measured from the first pair delivered to
//! the last, with a sink that only counts. CPU is user + system time from `/proc/PID/stat`.

use std::io::BufRead as _;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use specfuse_u3v::pfnc::{self, PixelFormat};

use crate::acquire_cmd::{acquire_pairs, in_process_devices, AcquireOptions, CameraSettings, Flow, Source, Sync};

/// `specfuse-edge bench-acquire`.
#[derive(Debug, clap::Args)]
pub struct BenchAcquireArgs {
    /// Frame pairs measured per row (one more is acquired: the clock starts at the first).
    #[arg(long, default_value_t = 200)]
    pub pairs: u64,
    /// Scene of the emulated cameras.
    #[arg(long, default_value = "colorchecker")]
    pub scene: String,
    /// Transports, comma-separated: inproc, usbip-thread, usbip-process.
    #[arg(long, value_delimiter = ',', default_value = "inproc,usbip-thread,usbip-process")]
    pub transports: Vec<String>,
    /// Pixel formats, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "Mono10p,Mono16")]
    pub formats: Vec<String>,
    /// Largest bulk transfer, bytes.
    #[arg(long, default_value_t = 1 << 20)]
    pub max_transfer: u32,
    /// Stream transfers kept queued per camera.
    #[arg(long, default_value_t = 8)]
    pub queue: usize,
    /// The `hil-sim` binary for `usbip-process` (default: beside this executable).
    #[arg(long)]
    pub hil_sim: Option<PathBuf>,
    /// Per row on stderr: the unpaired block ids, the skew and the clock latches.
    #[arg(long)]
    pub verbose: bool,
}

/// Camera settings of every row.
const EXPOSURE_US: f64 = 100.0;
const CAMERA_FPS: f64 = 200.0;

/// Clock ticks per second of /proc/PID/stat (`getconf CLK_TCK`; 100 if that fails).
fn clock_ticks_per_s() -> f64 {
    Command::new("getconf")
        .arg("CLK_TCK")
        .output()
        .ok()
        .and_then(|o| String::from_utf8_lossy(&o.stdout).trim().parse::<f64>().ok())
        .filter(|&t| t > 0.0)
        .unwrap_or(100.0)
}

/// User + system CPU time of process `pid` ("self" for this one), in clock ticks.
fn cpu_ticks(pid: &str) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // Fields after the command name (which may hold spaces): state is field 3, utime 14, stime 15.
    let rest = &stat[stat.rfind(')')? + 1..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    Some(f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?)
}

/// A `hil-sim serve` child process, killed when dropped.
struct Child(std::process::Child);

impl Drop for Child {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn hil_sim_bin(arg: Option<&PathBuf>) -> Result<PathBuf> {
    if let Some(p) = arg {
        return Ok(p.clone());
    }
    let exe = std::env::current_exe().context("locating this executable")?;
    let p = exe
        .parent()
        .context("this executable's folder")?
        .join(format!("hil-sim{}", std::env::consts::EXE_SUFFIX));
    if !p.exists() {
        bail!(
            "{} is missing: build it (`cargo build --release -p hil-sim`) or pass --hil-sim",
            p.display()
        );
    }
    Ok(p)
}

/// Starts `hil-sim serve` on a free loopback port; returns it and its address.
fn spawn_hil_sim(bin: &PathBuf, scene: &str) -> Result<(Child, String)> {
    let mut child = Child(
        Command::new(bin)
            .args([
                "serve",
                "--listen",
                "127.0.0.1:0",
                "--scene",
                scene,
                "--repeat-frames",
                "1",
            ])
            .args(["--fps", &CAMERA_FPS.to_string()])
            .stdout(Stdio::piped())
            .spawn()
            .with_context(|| format!("starting {}", bin.display()))?,
    );
    let mut line = String::new();
    std::io::BufReader::new(child.0.stdout.take().context("hil-sim's stdout")?)
        .read_line(&mut line)
        .context("reading hil-sim's address")?;
    let addr = line
        .split("listening on ")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .with_context(|| format!("hil-sim serve printed {line:?}, not its address"))?
        .to_string();
    Ok((child, addr))
}

/// One measured acquisition.
struct Row {
    transport: &'static str,
    format: String,
    pairs: u64,
    seconds: f64,
    bytes: u64,
    cpu_s: f64,
    emulator_cpu_s: Option<f64>,
    unpaired: usize,
    incomplete: u64,
    dropped: u64,
}

fn options(source: &str, format: &str, frames: u64, args: &BenchAcquireArgs) -> AcquireOptions {
    AcquireOptions {
        source: source.to_string(),
        frames: Some(frames),
        pixel_format: format.to_string(),
        max_transfer: args.max_transfer,
        queue: args.queue,
        timeout: Duration::from_secs(30),
        camera: CameraSettings {
            exposure_us: Some(EXPOSURE_US),
            gain_db: None,
            frame_rate_hz: Some(CAMERA_FPS),
            sync: Sync::Trigger,
        },
    }
}

/// Acquires `args.pairs + 1` pairs from `source` and measures from the first pair to the last.
fn measure(
    transport: &'static str,
    source: &str,
    format: &str,
    args: &BenchAcquireArgs,
    child: Option<u32>,
    ticks: f64,
) -> Result<Row> {
    let f = PixelFormat::from_name(format).with_context(|| format!("unknown pixel format {format}"))?;
    let child = child.map(|p| p.to_string());
    let sample = || {
        (
            Instant::now(),
            cpu_ticks("self").unwrap_or(0),
            child.as_deref().and_then(cpu_ticks),
        )
    };
    let (mut first, mut last) = (None, None);
    let (mut pairs, mut bytes) = (0u64, 0u64);
    let stats = acquire_pairs(&options(source, format, args.pairs + 1, args), |p| {
        let s = sample();
        if first.is_none() {
            first = Some(s);
        } else {
            pairs += 1;
            for fr in [&p.vis, &p.nir] {
                bytes += pfnc::image_size_bytes(f, fr.width, fr.height, 0)? as u64;
            }
            last = Some(s);
        }
        Ok(Flow::Continue)
    })
    .with_context(|| format!("{transport} {format}"))?;
    let (Some(a), Some(b)) = (first, last) else {
        bail!(
            "{transport} {format}: fewer than 2 pairs ({} delivered)",
            stats.delivered
        );
    };
    if args.verbose {
        let span = |v: &[u64]| match (v.first(), v.last()) {
            (Some(a), Some(b)) => format!("{} ({a}..={b})", v.len()),
            _ => "0".into(),
        };
        eprintln!(
            "bench-acquire: {transport} {format}: unpaired VIS {} NIR {}; skew mean {:.1} us, std {:.1} us, \
             max {:.1} us; worst latch round trip VIS {:.1} us, NIR {:.1} us",
            span(&stats.unpaired_vis),
            span(&stats.unpaired_nir),
            stats.sync.skew_mean_us,
            stats.sync.skew_std_us,
            stats.sync.skew_max_abs_us,
            stats.vis.clock.max_latch_round_trip_us,
            stats.nir.clock.max_latch_round_trip_us
        );
    }
    let c = |s: &crate::acquire_cmd::CameraStats| s.counters;
    let (v, n) = (c(&stats.vis), c(&stats.nir));
    Ok(Row {
        transport,
        format: format.to_string(),
        pairs,
        seconds: (b.0 - a.0).as_secs_f64(),
        bytes,
        cpu_s: b.1.saturating_sub(a.1) as f64 / ticks,
        emulator_cpu_s: a.2.zip(b.2).map(|(x, y)| y.saturating_sub(x) as f64 / ticks),
        unpaired: stats.unpaired_vis.len() + stats.unpaired_nir.len(),
        incomplete: v.incomplete + n.incomplete,
        dropped: v.dropped + n.dropped + v.dropped_by_consumer + n.dropped_by_consumer,
    })
}

/// A short acquisition that renders (and caches) both cameras' frame at the bench's settings.
fn warm_up(source: &str, args: &BenchAcquireArgs) -> Result<()> {
    acquire_pairs(&options(source, "Mono16", 3, args), |_| Ok(Flow::Continue))
        .map(|_| ())
        .with_context(|| format!("warming up {source}"))
}

/// memcpy of `bytes` (one pair's payload), MB/s (best of 5 rounds of 10 copies).
fn memcpy_mb_s(bytes: usize) -> f64 {
    let src = vec![0x5Au8; bytes];
    let mut dst = vec![0u8; bytes];
    let mut best = f64::MAX;
    for _ in 0..5 {
        let t = Instant::now();
        for _ in 0..10 {
            dst.copy_from_slice(std::hint::black_box(&src));
            std::hint::black_box(&mut dst);
        }
        best = best.min(t.elapsed().as_secs_f64());
    }
    10.0 * bytes as f64 / best / 1e6
}

pub fn run(args: &BenchAcquireArgs) -> Result<()> {
    if args.pairs == 0 {
        bail!("--pairs must be at least 1");
    }
    let ticks = clock_ticks_per_s();
    let threads = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    println!(
        "specfuse-edge bench-acquire: scene {}, full-size pairs (VIS 2048x1088, NIR 2045x1085), repeat-frames 1, \
         exposure {EXPOSURE_US} us, VIS {CAMERA_FPS} frames/s (readout-limited to about 180), NIR triggered, \
         {} pairs per row, --max-transfer {} --queue {}, {threads} hardware thread(s); MB = 1e6 bytes of payload, \
         both cameras",
        args.scene, args.pairs, args.max_transfer, args.queue
    );
    let mut rows = Vec::new();
    for t in &args.transports {
        match t.as_str() {
            "inproc" => {
                let source = format!("inproc:{}:repeat=1", args.scene);
                // Held across the rows: the devices (and their frame caches) stay up between them.
                let _devices = in_process_devices(&Source::parse(&source)?)?;
                warm_up(&source, args)?;
                for f in &args.formats {
                    rows.push(measure("inproc", &source, f, args, None, ticks)?);
                }
            }
            "usbip-thread" => {
                let data = hil_sim::data::locate(None)?;
                let scene = hil_sim::scene::Scene::resolve(&args.scene)?;
                let sim = hil_sim::render::Simulator::new(&scene, &data)?;
                let opts = hil_sim::serve::ServeOptions {
                    seed: scene.seed,
                    repeat_frames: Some(1),
                    ..Default::default()
                };
                let served = hil_sim::serve::start(sim, "127.0.0.1:0", &opts)?;
                let source = format!("usbip://{}", served.addr());
                warm_up(&source, args)?;
                for f in &args.formats {
                    rows.push(measure("usbip-thread", &source, f, args, None, ticks)?);
                }
            }
            "usbip-process" => {
                let (child, addr) = spawn_hil_sim(&hil_sim_bin(args.hil_sim.as_ref())?, &args.scene)?;
                let source = format!("usbip://{addr}");
                warm_up(&source, args)?;
                for f in &args.formats {
                    rows.push(measure("usbip-process", &source, f, args, Some(child.0.id()), ticks)?);
                }
            }
            other => bail!("--transports: unknown transport {other:?} (inproc, usbip-thread, usbip-process)"),
        }
    }
    println!(
        "| transport | format | pairs | s | pairs/s | MB/s | edge CPU ms/pair | emulator CPU ms/pair | unpaired | incomplete | dropped |"
    );
    println!("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for r in &rows {
        let per = |s: f64| 1e3 * s / r.pairs.max(1) as f64;
        let emu = match r.emulator_cpu_s {
            Some(s) => format!("{:.2}", per(s)),
            None => "in edge".into(),
        };
        println!(
            "| {} | {} | {} | {:.2} | {:.1} | {:.0} | {:.2} | {emu} | {} | {} | {} |",
            r.transport,
            r.format,
            r.pairs,
            r.seconds,
            r.pairs as f64 / r.seconds,
            r.bytes as f64 / r.seconds / 1e6,
            per(r.cpu_s),
            r.unpaired,
            r.incomplete,
            r.dropped
        );
    }
    println!(
        "edge CPU: user + system of this process over the measured pairs (all its threads; {ticks} ticks/s); \
         inproc and usbip-thread include the emulator's producers (and the server), usbip-process does not; \
         unpaired: frames of both cameras (--verbose lists them) go unpaired when one camera's stream falls more \
         than the pairing depth (16 frames, 89 ms at 180 frames/s) behind the other's"
    );
    for f in &args.formats {
        let Some(pf) = PixelFormat::from_name(f) else { continue };
        let bytes = pfnc::image_size_bytes(pf, 2048, 1088, 0)? + pfnc::image_size_bytes(pf, 2045, 1085, 0)?;
        let mb_s = memcpy_mb_s(bytes);
        println!(
            "memcpy bound, {f}: one pair's payload ({:.2} MB) copied at {mb_s:.0} MB/s ({:.0} pairs/s)",
            bytes as f64 / 1e6,
            mb_s * 1e6 / bytes as f64
        );
    }
    Ok(())
}
