//! The live mode (`specfuse-edge run`): acquisition -> pipeline -> stream, as threads
//! joined by bounded channels. Acquisition never blocks: when the pipeline is behind,
//! the oldest pending frame pair is dropped and counted.
//!
//! Only the acquisition thread depends on the source ([`LiveSource`]): the in-process
//! simulator renders pairs itself; cameras stream through the USB3 Vision path of
//! `specfuse-edge acquire` ([`acquire_pairs`]), whose sink copies each pair into reusable
//! buffers and hands it on with the same drop-oldest channel.

use std::io::BufWriter;
use std::net::{TcpListener, TcpStream};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use crossbeam_channel::{bounded, Receiver, Sender, TrySendError};
use hil_sim::render::Simulator;
use specfuse_core::pipeline::{Camera, FusedFrame, Pipeline};
use specfuse_core::sensor::SensorCalibration;
use specfuse_proto::net::{server_handshake, MessageWriter};
use specfuse_proto::{
    quantize_reflectance, Codec, CubeFrame, FloatFrame, MaskFrame, Message, StreamDescriptor, StreamStats,
    DEFAULT_SCALE,
};

use crate::acquire_cmd::{acquire_pairs, AcquireOptions, Flow, FrameSettings, PairedFrame};
use crate::recording::RunFiles;

/// A synchronised raw frame pair with its ids and timestamps.
///
/// From cameras: `index` counts the pairs acquired, the frame ids are
/// `epoch << 32 | block_id` (block ids restart at 1 on every reconnect; epoch 0 before any),
/// the timestamps are the cameras' (the U3V leaders', device ticks: ns for `hil-sim serve`).
pub struct FramePair {
    pub index: u64,
    pub vis_frame_id: u64,
    pub nir_frame_id: u64,
    pub vis_timestamp_ns: u64,
    pub nir_timestamp_ns: u64,
    pub vis: Vec<u16>,
    pub nir: Vec<u16>,
    /// The cameras' exposure times as they reported them (None: at the references' exposure, as
    /// the in-process simulator's frames are); the pipeline scales the references with them.
    pub exposure: specfuse_core::pipeline::FrameExposure,
}

/// Counters of the live path (public in the stream's stats).
#[derive(Default)]
pub struct Counters {
    pub acquired: AtomicU64,
    pub dropped: AtomicU64,
    pub processed: AtomicU64,
    pub sent: AtomicU64,
    /// Camera frames the acquisition dropped because its pairing was behind (both cameras).
    pub acquisition_dropped: AtomicU64,
    /// Camera frames that found no partner from the other camera (both cameras).
    pub pairing_failures: AtomicU64,
    /// Set when the stream ends; the other stages stop at their next frame. (Each stage
    /// holds a receiver clone for drop-oldest, so channel disconnection alone cannot
    /// stop them.)
    pub stop: AtomicBool,
}

/// Sends without blocking; when the channel is full, drops the oldest queued item.
fn send_dropping_oldest<T>(tx: &Sender<T>, rx: &Receiver<T>, mut item: T, dropped: &AtomicU64) -> bool {
    loop {
        match tx.try_send(item) {
            Ok(()) => return true,
            Err(TrySendError::Full(back)) => {
                if rx.try_recv().is_ok() {
                    dropped.fetch_add(1, Ordering::Relaxed);
                }
                item = back;
            }
            Err(TrySendError::Disconnected(_)) => return false,
        }
    }
}

/// Options of `specfuse-edge run`.
pub struct RunOptions {
    pub listen: String,
    /// Frame pairs to acquire; `None` streams until the host disconnects.
    pub frames: Option<u64>,
    /// Pace of the simulated cameras (cameras set their own).
    pub fps: Option<f64>,
    pub methods: crate::nn_cmd::PipelineArgs,
}

/// Where the frame pairs come from.
pub enum LiveSource {
    /// The in-process simulated cameras, rendered on the acquisition thread.
    Sim(Box<Simulator>),
    /// USB3 Vision cameras through [`acquire_pairs`] (`acquire.frames` is replaced by
    /// `RunOptions::frames`), the pipeline's inputs from the rig folder `rig_dir`.
    Cameras {
        acquire: AcquireOptions,
        rig: Box<RunFiles>,
        rig_dir: PathBuf,
    },
}

/// Serves one host: waits for it to connect, then acquires frame pairs from `source` and
/// streams the fused results (`frames` of them, or until the host disconnects).
pub fn run(source: LiveSource, opts: &RunOptions) -> Result<()> {
    let (vis_cal, nir_cal, rig, refs, what) = match &source {
        LiveSource::Sim(sim) => (
            sim.vis.cal.clone(),
            sim.nir.cal.clone(),
            sim.calibration(),
            sim.pipeline_references(),
            format!("simulated scene {}", sim.model.scene.name),
        ),
        LiveSource::Cameras { acquire, rig, rig_dir } => (
            rig.vis.clone(),
            rig.nir.clone(),
            rig.rig.clone(),
            rig.refs.clone(),
            format!("USB3 Vision cameras at {}, rig {}", acquire.source, rig_dir.display()),
        ),
    };
    let listener = TcpListener::bind(&opts.listen).with_context(|| format!("cannot listen on {}", opts.listen))?;
    let addr = listener.local_addr()?;
    println!("specfuse-edge: listening on {addr}");
    let calibration_id = rig.id.clone();
    let pipeline = Pipeline::new(vis_cal.clone(), nir_cal.clone(), rig, refs, opts.methods.config())
        .context("setting up the pipeline")?
        .with_join(crate::par::threads);
    let mut pipeline = opts.methods.apply(pipeline, &vis_cal, &nir_cal)?;
    let (width, height) = pipeline.size();
    let descriptor = StreamDescriptor {
        width: width as u32,
        height: height as u32,
        wavelength_nm: pipeline.bands().iter().map(|b| b.wavelength_nm as f32).collect(),
        fwhm_nm: pipeline.bands().iter().map(|b| b.fwhm_nm as f32).collect(),
        scale: DEFAULT_SCALE,
        calibration_id: calibration_id.clone(),
        codec: Codec::DeltaRice,
        description: format!("specfuse fused reflectance, {what}"),
    };
    let (stream, peer) = listener.accept().context("accepting a host connection")?;
    println!("specfuse-edge: host {peer} connected");
    let mut stream = stream;
    server_handshake(&mut stream).with_context(|| format!("handshake with host {peer}"))?;

    let counters = Arc::new(Counters::default());
    let (pair_tx, pair_rx) = bounded::<FramePair>(2);
    let (fused_tx, fused_rx) = bounded::<(FramePair, FusedFrame)>(2);
    // Pixel buffers of processed pairs, back to the camera sink (no allocation per frame).
    let (recycle_tx, recycle_rx) = bounded::<(Vec<u16>, Vec<u16>)>(4);
    let frames = opts.frames;
    let fps = opts.fps;
    std::thread::scope(|s| -> Result<()> {
        // Acquisition: the only stage that depends on the source.
        let c = counters.clone();
        let pair_rx_drop = pair_rx.clone();
        let source = &source;
        let sensors = (&vis_cal, &nir_cal);
        let acq = s.spawn(move || -> Result<()> {
            let r = match source {
                LiveSource::Sim(sim) => {
                    acquire_sim(sim, frames, fps, &pair_tx, &pair_rx_drop, &c);
                    Ok(())
                }
                LiveSource::Cameras { acquire, rig, .. } => {
                    let acquire = AcquireOptions {
                        frames,
                        ..acquire.clone()
                    };
                    acquire_cameras(&acquire, sensors, &rig.meta, &pair_tx, &pair_rx_drop, &recycle_rx, &c)
                }
            };
            // Closing the pairs channel ends the pipeline, then the stream (whose Stats
            // carry the acquisition's counters, stored above).
            drop(pair_tx);
            r
        });
        // Pipeline.
        let c = counters.clone();
        let fused_rx_drop = fused_rx.clone();
        let proc = s.spawn(move || -> Result<()> {
            for mut pair in pair_rx.iter() {
                if c.stop.load(Ordering::Relaxed) {
                    break;
                }
                let frame = pipeline
                    .process_exposed(&pair.vis, &pair.nir, pair.exposure)
                    .with_context(|| format!("processing frame {}", pair.index))?;
                let _ = recycle_tx.try_send((std::mem::take(&mut pair.vis), std::mem::take(&mut pair.nir)));
                c.processed.fetch_add(1, Ordering::Relaxed);
                let stages: Vec<String> = frame
                    .timings
                    .stages
                    .iter()
                    .map(|(n, ms)| format!("{n} {ms:.0}"))
                    .collect();
                eprintln!(
                    "specfuse-edge: frame {} processed ({} ms: {}), valid {:.1} %",
                    pair.index,
                    frame.timings.total_ms().round(),
                    stages.join(", "),
                    100.0 * frame.valid_fraction()
                );
                if !send_dropping_oldest(&fused_tx, &fused_rx_drop, (pair, frame), &c.dropped) {
                    break;
                }
            }
            Ok(())
        });
        // Network: the calling thread streams to the host. Without a frame count the
        // stream ends when the host leaves, which is then no error.
        let result = match stream_to_host(stream, descriptor, &fused_rx, &counters) {
            Err(e) if frames.is_none() && host_left(&e) => {
                println!("specfuse-edge: host left ({e:#})");
                Ok(())
            }
            r => r,
        };
        counters.stop.store(true, Ordering::Relaxed);
        drop(fused_rx);
        let processed = proc.join().expect("pipeline thread panicked");
        let acquired = acq.join().expect("acquisition thread panicked");
        result?;
        processed?;
        acquired.context("acquisition")
    })?;
    println!(
        "specfuse-edge: {} acquired, {} processed, {} sent, {} dropped, {} dropped by the camera pairing, {} unpaired",
        counters.acquired.load(Ordering::Relaxed),
        counters.processed.load(Ordering::Relaxed),
        counters.sent.load(Ordering::Relaxed),
        counters.dropped.load(Ordering::Relaxed),
        counters.acquisition_dropped.load(Ordering::Relaxed),
        counters.pairing_failures.load(Ordering::Relaxed)
    );
    Ok(())
}

/// The simulator's acquisition: renders `frames` pairs (or until stopped), paced at `fps`.
fn acquire_sim(
    sim: &Simulator,
    frames: Option<u64>,
    fps: Option<f64>,
    tx: &Sender<FramePair>,
    rx: &Receiver<FramePair>,
    c: &Counters,
) {
    let start = Instant::now();
    for k in 0..frames.unwrap_or(u64::MAX) {
        if c.stop.load(Ordering::Relaxed) {
            break;
        }
        if let Some(f) = fps {
            let due = start + Duration::from_secs_f64(k as f64 / f);
            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
        }
        let t_ns = start.elapsed().as_nanos() as u64;
        let pair = FramePair {
            index: k,
            vis_frame_id: k + 1,
            nir_frame_id: k + 1,
            vis_timestamp_ns: t_ns,
            nir_timestamp_ns: t_ns,
            vis: sim.raw_frame(Camera::Vis, k).data,
            nir: sim.raw_frame(Camera::Nir, k).data,
            exposure: Default::default(),
        };
        c.acquired.fetch_add(1, Ordering::Relaxed);
        if !send_dropping_oldest(tx, rx, pair, &c.dropped) {
            break;
        }
    }
}

/// The cameras' acquisition: [`acquire_pairs`] with a sink that copies each pair into
/// recycled buffers and hands it on without waiting; stores the acquisition's counters.
fn acquire_cameras(
    opts: &AcquireOptions,
    (vis_cal, nir_cal): (&SensorCalibration, &SensorCalibration),
    refs: &crate::recording::RefMeta,
    tx: &Sender<FramePair>,
    rx: &Receiver<FramePair>,
    recycle: &Receiver<(Vec<u16>, Vec<u16>)>,
    c: &Counters,
) -> Result<()> {
    let check = |name: &str, f: &crate::acquire_cmd::Frame, cal: &SensorCalibration| -> Result<()> {
        let fa = cal.filter_area;
        if (f.width as usize, f.height as usize) != (fa.width, fa.height) {
            anyhow::bail!(
                "the {name} camera sends {}x{} frames, but the rig's {name}_sensor.xml (sensor {}) has a {}x{} \
                 active area: is --rig the folder of these cameras?",
                f.width,
                f.height,
                cal.sensor_id,
                fa.width,
                fa.height
            );
        }
        Ok(())
    };
    let mut warned_for = None;
    let stats = acquire_pairs(opts, |p: &PairedFrame| {
        if c.stop.load(Ordering::Relaxed) {
            return Ok(Flow::Stop);
        }
        check("vis", &p.vis, vis_cal)?;
        check("nir", &p.nir, nir_cal)?;
        // The references against the cameras' settings: warned once per change of settings.
        let now = (p.pair.vis_settings, p.pair.nir_settings);
        if warned_for.is_none_or(|w| settings_moved(w, now)) {
            warned_for = Some(now);
            for w in stale_camera_references(&now, refs) {
                eprintln!("specfuse-edge: warning: {w}");
            }
        }
        let (mut vis, mut nir) = recycle.try_recv().unwrap_or_default();
        vis.clear();
        vis.extend_from_slice(&p.vis.pixels);
        nir.clear();
        nir.extend_from_slice(&p.nir.pixels);
        let id = (u64::from(p.pair.epoch) << 32) | p.pair.block_id;
        let pair = FramePair {
            index: p.seq,
            vis_frame_id: id,
            nir_frame_id: id,
            vis_timestamp_ns: p.pair.vis_timestamp,
            nir_timestamp_ns: p.pair.nir_timestamp,
            vis,
            nir,
            exposure: specfuse_core::pipeline::FrameExposure {
                vis_us: p.pair.vis_settings.exposure_us,
                nir_us: p.pair.nir_settings.exposure_us,
            },
        };
        c.acquired.fetch_add(1, Ordering::Relaxed);
        Ok(if send_dropping_oldest(tx, rx, pair, &c.dropped) {
            Flow::Continue
        } else {
            Flow::Stop
        })
    })?;
    c.acquisition_dropped.store(
        stats.vis.counters.dropped_by_consumer + stats.nir.counters.dropped_by_consumer,
        Ordering::Relaxed,
    );
    c.pairing_failures.store(
        (stats.unpaired_vis.len() + stats.unpaired_nir.len()) as u64,
        Ordering::Relaxed,
    );
    eprintln!(
        "specfuse-edge: cameras: {} pair(s) in {:.1} s; VIS completed {} incomplete {} dropped {}, NIR completed {} \
         incomplete {} dropped {}; unpaired VIS {:?} NIR {:?}",
        stats.delivered,
        stats.seconds,
        stats.vis.counters.completed,
        stats.vis.counters.incomplete,
        stats.vis.counters.dropped,
        stats.nir.counters.completed,
        stats.nir.counters.incomplete,
        stats.nir.counters.dropped,
        stats.unpaired_vis,
        stats.unpaired_nir
    );
    Ok(())
}

/// True if the error is the host closing its connection.
fn host_left(e: &anyhow::Error) -> bool {
    use std::io::ErrorKind::{BrokenPipe, ConnectionAborted, ConnectionReset};
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| matches!(io.kind(), BrokenPipe | ConnectionReset | ConnectionAborted))
    })
}

fn stream_to_host(
    stream: TcpStream,
    descriptor: StreamDescriptor,
    rx: &Receiver<(FramePair, FusedFrame)>,
    counters: &Counters,
) -> Result<()> {
    let peer = stream.peer_addr().map(|a| a.to_string()).unwrap_or_default();
    let mut w = MessageWriter::new(BufWriter::new(stream), descriptor).with_context(|| format!("host {peer}"))?;
    let mut samples = Vec::new();
    for (pair, frame) in rx.iter() {
        samples.resize(frame.cube.data.len(), 0);
        quantize_reflectance(&frame.cube.data, DEFAULT_SCALE, &mut samples);
        let n = frame.width * frame.height;
        let mut corr = Vec::with_capacity(2 * n);
        for i in 0..n {
            corr.push(frame.correspondence[3 * i]);
            corr.push(frame.correspondence[3 * i + 1]);
        }
        let k = pair.index;
        let msgs = [
            Message::Cube(CubeFrame {
                frame_index: k,
                vis_frame_id: pair.vis_frame_id,
                nir_frame_id: pair.nir_frame_id,
                vis_timestamp_ns: pair.vis_timestamp_ns,
                nir_timestamp_ns: pair.nir_timestamp_ns,
                samples: std::mem::take(&mut samples),
            }),
            Message::Mask(MaskFrame {
                frame_index: k,
                valid: frame.mask.clone(),
            }),
            Message::Correspondence(FloatFrame {
                frame_index: k,
                channels: 2,
                data: corr,
            }),
            Message::Depth(FloatFrame {
                frame_index: k,
                channels: 1,
                data: frame.depth_m.clone(),
            }),
        ];
        for m in &msgs {
            w.send(m)
                .with_context(|| format!("streaming frame {k} to host {peer}"))?;
        }
        if let Message::Cube(c) = msgs.into_iter().next().unwrap() {
            samples = c.samples;
        }
        counters.sent.fetch_add(1, Ordering::Relaxed);
    }
    // Dropped: pairs the live path dropped (drop-oldest before the pipeline and before the
    // network) plus camera frames the acquisition's pairing dropped; pairing failures: camera
    // frames without a partner (a block lost on the other camera included).
    w.send(&Message::Stats(StreamStats {
        frames_sent: counters.sent.load(Ordering::Relaxed),
        frames_dropped: counters.dropped.load(Ordering::Relaxed) + counters.acquisition_dropped.load(Ordering::Relaxed),
        pairing_failures: counters.pairing_failures.load(Ordering::Relaxed),
    }))?;
    w.finish()
        .with_context(|| format!("closing the stream to host {peer}"))?;
    Ok(())
}

/// Whether the cameras' settings moved enough since `then` to check the references again: exposure or
/// gain changed, or the sensor warmed or cooled by a degree.
fn settings_moved(then: (FrameSettings, FrameSettings), now: (FrameSettings, FrameSettings)) -> bool {
    let moved = |a: &FrameSettings, b: &FrameSettings| {
        a.exposure_us != b.exposure_us
            || a.gain_db != b.gain_db
            || match (a.temperature_c, b.temperature_c) {
                (Some(x), Some(y)) => (x - y).abs() >= 1.0,
                (x, y) => x.is_some() != y.is_some(),
            }
    };
    moved(&then.0, &now.0) || moved(&then.1, &now.1)
}

/// The stale-reference warnings for frames taken at the cameras' `settings` (VIS, NIR); a camera
/// that does not report all of exposure, gain and temperature is not checked.
fn stale_camera_references(settings: &(FrameSettings, FrameSettings), refs: &crate::recording::RefMeta) -> Vec<String> {
    let meta = |s: &FrameSettings| {
        Some(specfuse_core::reference::FrameMeta {
            sensor_id: String::new(),
            exposure_us: s.exposure_us?,
            gain_db: s.gain_db?,
            sensor_temperature_c: s.temperature_c?,
            frames_averaged: 1,
            timestamp: String::new(),
        })
    };
    let mut out = Vec::new();
    for (cam, s, dark, white) in [
        ("vis", &settings.0, &refs.vis_dark, &refs.vis_white),
        ("nir", &settings.1, &refs.nir_dark, &refs.nir_white),
    ] {
        if let Some(m) = meta(s) {
            out.extend(crate::recording::stale_warnings_of(
                &m,
                &[
                    (format!("{cam} dark"), dark.as_ref()),
                    (format!("{cam} white"), white.as_ref()),
                ],
            ));
        }
    }
    out
}
