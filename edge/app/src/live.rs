//! The live mode (`specfuse-edge run`): acquisition -> pipeline -> stream, as threads
//! joined by bounded channels. Acquisition never blocks: when the pipeline is behind,
//! the oldest pending frame pair is dropped and counted.

use std::io::BufWriter;
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use crossbeam_channel::{bounded, Receiver, Sender, TrySendError};
use hil_sim::render::Simulator;
use specfuse_core::pipeline::{Camera, FusedFrame, Pipeline, PipelineConfig};
use specfuse_proto::net::{server_handshake, MessageWriter};
use specfuse_proto::{
    quantize_reflectance, Codec, CubeFrame, FloatFrame, MaskFrame, Message, StreamDescriptor, StreamStats,
    DEFAULT_SCALE,
};

/// A synchronised raw frame pair with its ids and timestamps.
pub struct FramePair {
    pub index: u64,
    pub vis_frame_id: u64,
    pub nir_frame_id: u64,
    pub vis_timestamp_ns: u64,
    pub nir_timestamp_ns: u64,
    pub vis: Vec<u16>,
    pub nir: Vec<u16>,
}

/// Counters of the live path (public in the stream's stats).
#[derive(Default)]
pub struct Counters {
    pub acquired: AtomicU64,
    pub dropped: AtomicU64,
    pub processed: AtomicU64,
    pub sent: AtomicU64,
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
    pub fps: Option<f64>,
    pub disparity: crate::nn_cmd::DisparityArgs,
}

/// Serves one host: waits for it to connect, then acquires frame pairs from the
/// in-process simulator and streams the fused results (`frames` of them, or until the
/// host disconnects).
pub fn run(sim: Simulator, opts: &RunOptions) -> Result<()> {
    let listener = TcpListener::bind(&opts.listen).with_context(|| format!("cannot listen on {}", opts.listen))?;
    let addr = listener.local_addr()?;
    println!("specfuse-edge: listening on {addr}");
    let refs = sim.pipeline_references();
    let rig = sim.calibration();
    let calibration_id = rig.id.clone();
    let pipeline = Pipeline::new(
        sim.vis.cal.clone(),
        sim.nir.cal.clone(),
        rig,
        refs,
        PipelineConfig::default(),
    )
    .context("setting up the pipeline")?
    .with_join(crate::par::threads);
    let (forward, reverse) = opts.disparity.methods()?;
    let mut pipeline = pipeline.with_disparity(forward, reverse);
    let (width, height) = pipeline.size();
    let descriptor = StreamDescriptor {
        width: width as u32,
        height: height as u32,
        wavelength_nm: pipeline.bands().iter().map(|b| b.wavelength_nm as f32).collect(),
        fwhm_nm: pipeline.bands().iter().map(|b| b.fwhm_nm as f32).collect(),
        scale: DEFAULT_SCALE,
        calibration_id: calibration_id.clone(),
        codec: Codec::DeltaRice,
        description: format!("specfuse fused reflectance, simulated scene {}", sim.model.scene.name),
    };
    let (stream, peer) = listener.accept().context("accepting a host connection")?;
    println!("specfuse-edge: host {peer} connected");
    let mut stream = stream;
    server_handshake(&mut stream).with_context(|| format!("handshake with host {peer}"))?;

    let counters = Arc::new(Counters::default());
    let (pair_tx, pair_rx) = bounded::<FramePair>(2);
    let (fused_tx, fused_rx) = bounded::<(FramePair, FusedFrame)>(2);
    let frames = opts.frames;
    let fps = opts.fps;
    std::thread::scope(|s| -> Result<()> {
        // Acquisition: renders frame pairs (the in-process simulated cameras).
        let c = counters.clone();
        let pair_rx_drop = pair_rx.clone();
        let sim = &sim;
        s.spawn(move || {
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
                };
                c.acquired.fetch_add(1, Ordering::Relaxed);
                if !send_dropping_oldest(&pair_tx, &pair_rx_drop, pair, &c.dropped) {
                    break;
                }
            }
        });
        // Pipeline.
        let c = counters.clone();
        let fused_rx_drop = fused_rx.clone();
        let proc = s.spawn(move || -> Result<()> {
            for pair in pair_rx.iter() {
                if c.stop.load(Ordering::Relaxed) {
                    break;
                }
                let frame = pipeline
                    .process(&pair.vis, &pair.nir)
                    .with_context(|| format!("processing frame {}", pair.index))?;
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
        proc.join().expect("pipeline thread panicked")?;
        result
    })?;
    println!(
        "specfuse-edge: {} acquired, {} processed, {} sent, {} dropped",
        counters.acquired.load(Ordering::Relaxed),
        counters.processed.load(Ordering::Relaxed),
        counters.sent.load(Ordering::Relaxed),
        counters.dropped.load(Ordering::Relaxed)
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
    w.send(&Message::Stats(StreamStats {
        frames_sent: counters.sent.load(Ordering::Relaxed),
        frames_dropped: counters.dropped.load(Ordering::Relaxed),
        pairing_failures: 0,
    }))?;
    w.finish()
        .with_context(|| format!("closing the stream to host {peer}"))?;
    Ok(())
}
