//! `record`: receive frames from an edge box and write them to files.

use std::io::{self, BufReader};
use std::net::{SocketAddr, TcpStream, ToSocketAddrs};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use specfuse_proto::files::{self, EnviHeader};
use specfuse_proto::net::{client_handshake, MessageReader};
use specfuse_proto::{
    dequantize_reflectance, CubeFrame, FloatFrame, MaskFrame, Message, ProtoError, StreamDescriptor, StreamStats,
};

use crate::render::{depth_rgb8, percentile_range, SpectralRenderer};

#[derive(clap::Args, Debug, Clone)]
pub struct RecordArgs {
    /// Address of the edge box, HOST:PORT (e.g. 127.0.0.1:7000).
    #[arg(long, value_name = "ADDR")]
    pub connect: String,
    /// Folder to write frames into (created if missing).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Stop after this many frames; without it, record until the edge ends the stream.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..))]
    pub frames: Option<u64>,
    /// Seconds to wait for the connection, and for each message once connected.
    #[arg(long = "timeout-s", value_name = "S", default_value_t = 60.0)]
    pub timeout_s: f64,
}

/// What a recording received.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Summary {
    /// Cube frames written.
    pub frames: u64,
    /// Bytes received after the preface.
    pub bytes: u64,
    /// `bands * height * width * 2` summed over cubes.
    pub cube_raw_bytes: u64,
    /// Wire bytes of the Cube frames (header, payload, CRC).
    pub cube_wire_bytes: u64,
    /// The edge sent End.
    pub ended: bool,
    /// The latest Stats message.
    pub stats: Option<StreamStats>,
}

impl Summary {
    pub fn compression_ratio(&self) -> f64 {
        if self.cube_wire_bytes == 0 {
            0.0
        } else {
            self.cube_raw_bytes as f64 / self.cube_wire_bytes as f64
        }
    }
}

/// The parts of one frame received so far.
#[derive(Default)]
struct Pending {
    index: u64,
    cube: Option<(CubeFrame, usize)>,
    mask: Option<MaskFrame>,
    corr: Option<FloatFrame>,
    depth: Option<FloatFrame>,
}

struct Recorder {
    dir: PathBuf,
    desc: Option<StreamDescriptor>,
    renderer: Option<SpectralRenderer>,
    pending: Option<Pending>,
    summary: Summary,
}

fn frame_path(dir: &Path, index: u64, suffix: &str) -> PathBuf {
    dir.join(format!("frame_{index:06}{suffix}"))
}

fn write_png_rgb(path: &Path, width: u32, height: u32, rgb: &[u8], srgb: bool, text: &[(&str, String)]) -> Result<()> {
    let mut buf = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut buf, width, height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        if srgb {
            enc.set_source_srgb(png::SrgbRenderingIntent::Perceptual);
        }
        for (k, v) in text {
            enc.add_text_chunk(k.to_string(), v.clone())
                .with_context(|| format!("{}: PNG text chunk {k:?}", path.display()))?;
        }
        let mut w = enc
            .write_header()
            .with_context(|| format!("{}: encoding PNG", path.display()))?;
        w.write_image_data(rgb)
            .with_context(|| format!("{}: encoding PNG", path.display()))?;
        w.finish()
            .with_context(|| format!("{}: encoding PNG", path.display()))?;
    }
    files::write_atomic(path, &buf)?;
    Ok(())
}

impl Recorder {
    fn new(dir: &Path) -> Result<Recorder> {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create output folder {}", dir.display()))?;
        Ok(Recorder {
            dir: dir.to_path_buf(),
            desc: None,
            renderer: None,
            pending: None,
            summary: Summary::default(),
        })
    }

    /// Takes one message; returns true when the frame count is reached.
    fn on_message(&mut self, msg: Message, wire_len: usize, limit: Option<u64>) -> Result<bool> {
        let index = msg.frame_index();
        if let Some(i) = index {
            // A new frame index, or a part we already have, closes the pending frame.
            let dup = self.pending.as_ref().is_some_and(|p| {
                p.index != i
                    || match &msg {
                        Message::Cube(_) => p.cube.is_some(),
                        Message::Mask(_) => p.mask.is_some(),
                        Message::Correspondence(_) => p.corr.is_some(),
                        _ => p.depth.is_some(),
                    }
            });
            if dup && self.flush()? && limit.is_some_and(|n| self.summary.frames >= n) {
                return Ok(true);
            }
        }
        let p = match index {
            Some(i) => self.pending.get_or_insert_with(|| Pending {
                index: i,
                ..Default::default()
            }),
            None => {
                // A descriptor change or the end closes the pending frame; Stats may come
                // between the parts of a frame and does not.
                if !matches!(msg, Message::Stats(_)) && self.flush()? && self.done(limit) {
                    return Ok(true);
                }
                match msg {
                    Message::Descriptor(d) => {
                        println!(
                            "stream: {}x{} px, {} bands {:.1}-{:.1} nm, codec {:?}, calibration {:?}{}",
                            d.width,
                            d.height,
                            d.bands(),
                            d.wavelength_nm.iter().copied().fold(f32::INFINITY, f32::min),
                            d.wavelength_nm.iter().copied().fold(f32::NEG_INFINITY, f32::max),
                            d.codec,
                            d.calibration_id,
                            if d.description.is_empty() {
                                String::new()
                            } else {
                                format!(", {:?}", d.description)
                            }
                        );
                        self.renderer = Some(SpectralRenderer::new(&d.wavelength_nm));
                        self.desc = Some(d);
                    }
                    Message::Stats(s) => {
                        println!(
                            "edge stats: {} frames sent, {} dropped, {} pairing failures",
                            s.frames_sent, s.frames_dropped, s.pairing_failures
                        );
                        self.summary.stats = Some(s);
                    }
                    Message::End => self.summary.ended = true,
                    _ => {}
                }
                return Ok(false);
            }
        };
        let last = matches!(msg, Message::Depth(_));
        match msg {
            Message::Cube(c) => p.cube = Some((c, wire_len)),
            Message::Mask(m) => p.mask = Some(m),
            Message::Correspondence(f) => p.corr = Some(f),
            Message::Depth(f) => p.depth = Some(f),
            _ => unreachable!("only per-frame messages carry a frame index"),
        }
        if last {
            self.flush()?;
        }
        Ok(self.done(limit))
    }

    fn done(&self, limit: Option<u64>) -> bool {
        limit.is_some_and(|n| self.summary.frames >= n)
    }

    /// Writes the pending frame's files; returns whether it counted as a frame (had a cube).
    fn flush(&mut self) -> Result<bool> {
        let Some(p) = self.pending.take() else {
            return Ok(false);
        };
        let (Some(d), Some(r)) = (self.desc.as_ref(), self.renderer.as_ref()) else {
            bail!("frame {} arrived before the stream descriptor", p.index);
        };
        let (w, h) = (d.width as usize, d.height as usize);
        let n = w * h;
        let dir = &self.dir;
        let mut notes = Vec::new();
        let mask_valid = |i: usize| p.mask.as_ref().is_none_or(|m| m.valid[i] != 0);

        if let Some(m) = &p.mask {
            let valid: Vec<u8> = m.valid.iter().map(|&v| if v != 0 { 255 } else { 0 }).collect();
            files::write_pgm8(&frame_path(dir, p.index, "_mask.pgm"), w, h, &valid)?;
            let count = valid.iter().filter(|&&v| v != 0).count();
            notes.push(format!("mask {:.1}% valid", 100.0 * count as f64 / n.max(1) as f64));
        }
        if let Some(c) = &p.corr {
            let mut flow = vec![0f32; 3 * n];
            for i in 0..n {
                let (x, y) = (c.data[2 * i], c.data[2 * i + 1]);
                let ok = x.is_finite() && y.is_finite() && mask_valid(i);
                flow[3 * i..3 * i + 3].copy_from_slice(&[x, y, if ok { 1.0 } else { 0.0 }]);
            }
            files::write_pfm(&frame_path(dir, p.index, "_flow.pfm"), w, h, 3, &flow)?;
            notes.push("flow".to_string());
        }
        if let Some(dep) = &p.depth {
            files::write_pfm(&frame_path(dir, p.index, "_depth.pfm"), w, h, 1, &dep.data)?;
            let range = percentile_range(&dep.data, 2.0, 98.0);
            let mut rgb = vec![0u8; 3 * n];
            depth_rgb8(&dep.data, range, &mut rgb);
            let text = match range {
                Some((lo, hi)) => format!("{lo:.4} {hi:.4}"),
                None => "none".to_string(),
            };
            write_png_rgb(
                &frame_path(dir, p.index, "_depth.png"),
                d.width,
                d.height,
                &rgb,
                false,
                &[
                    ("depth_range_m", text),
                    (
                        "Description",
                        "specfuse depth, turbo colormap over the 2nd-98th percentile of finite depth \
                         (depth_range_m, metres, near to far); black = unknown"
                            .to_string(),
                    ),
                ],
            )?;
            notes.push(match range {
                Some((lo, hi)) => format!("depth {lo:.2}-{hi:.2} m"),
                None => "depth all unknown".to_string(),
            });
        }
        let counted = if let Some((c, wire)) = &p.cube {
            let mut refl = vec![0f32; c.samples.len()];
            dequantize_reflectance(&c.samples, d.scale, &mut refl);
            let header = EnviHeader {
                samples: w,
                lines: h,
                bands: d.bands(),
                wavelength: d.wavelength_nm.iter().map(|&v| v as f64).collect(),
                fwhm: d.fwhm_nm.iter().map(|&v| v as f64).collect(),
                description: format!(
                    "specfuse reflectance cube, frame {}; calibration {}; VIS frame {} at {} ns; \
                     NIR frame {} at {} ns; NaN = no value{}",
                    c.frame_index,
                    d.calibration_id,
                    c.vis_frame_id,
                    c.vis_timestamp_ns,
                    c.nir_frame_id,
                    c.nir_timestamp_ns,
                    if d.description.is_empty() {
                        String::new()
                    } else {
                        format!("; {}", d.description)
                    }
                ),
                band_names: Vec::new(),
            };
            files::write_envi(&frame_path(dir, p.index, ".hdr"), &header, &refl)?;
            let mut rgb = vec![0u8; 3 * n];
            r.srgb8_from_cube(w, h, &refl, p.mask.as_ref().map(|m| m.valid.as_slice()), &mut rgb);
            write_png_rgb(
                &frame_path(dir, p.index, "_rgb.png"),
                d.width,
                d.height,
                &rgb,
                true,
                &[(
                    "Description",
                    format!(
                        "specfuse frame {}: sRGB rendering of the reflectance cube under D65 (CIE 1931 2-degree)",
                        c.frame_index
                    ),
                )],
            )?;
            let raw = (c.samples.len() * 2) as u64;
            self.summary.cube_raw_bytes += raw;
            self.summary.cube_wire_bytes += *wire as u64;
            notes.insert(
                0,
                format!(
                    "cube {} bands, {} wire bytes ({:.2}:1)",
                    d.bands(),
                    wire,
                    raw as f64 / (*wire).max(1) as f64
                ),
            );
            self.summary.frames += 1;
            true
        } else {
            notes.insert(0, "no cube".to_string());
            false
        };
        println!(
            "frame {:06}: {} -> {}",
            p.index,
            notes.join(", "),
            frame_path(dir, p.index, "*").display()
        );
        Ok(counted)
    }
}

fn connect(addr: &str, timeout: Duration) -> Result<(TcpStream, SocketAddr)> {
    let addrs: Vec<SocketAddr> = addr
        .to_socket_addrs()
        .with_context(|| format!("cannot resolve {addr:?} (expected HOST:PORT, e.g. 127.0.0.1:7000)"))?
        .collect();
    let mut last = None;
    for a in &addrs {
        match TcpStream::connect_timeout(a, timeout) {
            Ok(s) => return Ok((s, *a)),
            Err(e) => last = Some(e),
        }
    }
    let why = last.map_or_else(|| "no address".to_string(), |e| e.to_string().to_lowercase());
    bail!("cannot connect to {addr}: {why} — is specfuse-edge running and serving there?")
}

fn is_timeout(e: &ProtoError) -> bool {
    matches!(e, ProtoError::Io { source, .. }
        if matches!(source.kind(), io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut))
}

/// Runs `record`: returns what was received; files of every finished frame are complete.
pub fn record(args: &RecordArgs) -> Result<Summary> {
    if !(args.timeout_s.is_finite() && args.timeout_s > 0.0) {
        bail!("--timeout-s {} must be a positive number of seconds", args.timeout_s);
    }
    let timeout = Duration::from_secs_f64(args.timeout_s);
    let mut rec = Recorder::new(&args.out)?;
    let (mut stream, peer) = connect(&args.connect, timeout)?;
    stream
        .set_read_timeout(Some(timeout))
        .context("setting the read timeout")?;
    stream
        .set_write_timeout(Some(timeout))
        .context("setting the write timeout")?;
    let preface = client_handshake(&mut stream).with_context(|| format!("handshake with the edge at {peer}"))?;
    println!(
        "connected to {peer}: edge speaks specfuse protocol {}",
        preface.version()
    );
    let start = Instant::now();
    let mut reader = MessageReader::new(BufReader::with_capacity(1 << 20, stream));
    let result = loop {
        match reader.recv() {
            Ok(msg) => {
                let end = matches!(msg, Message::End);
                match rec.on_message(msg, reader.last_frame_len(), args.frames) {
                    Ok(true) => break Ok(()),
                    Ok(false) if end => break Ok(()),
                    Ok(false) => {}
                    Err(e) => break Err(e),
                }
            }
            Err(e) => {
                let seq = reader.decoder().next_seq();
                let err = if is_timeout(&e) {
                    anyhow!(
                        "no data from the edge at {peer} for {} s while waiting for frame {seq} \
                         — is it still streaming? (raise --timeout-s if frames are slow)",
                        args.timeout_s
                    )
                } else {
                    anyhow::Error::new(e).context(format!("receiving from the edge at {peer}"))
                };
                break Err(err);
            }
        }
    };
    // Frames whose parts all arrived are written even when the stream broke.
    let flushed = rec.flush();
    rec.summary.bytes = reader.bytes_received();
    result?;
    flushed?;
    let s = &rec.summary;
    let secs = start.elapsed().as_secs_f64();
    println!(
        "{}: {} frame(s) from {peer} in {secs:.1} s, {} bytes; cube stream {} raw u16 bytes in {} wire bytes, \
         compression ratio {:.2}:1",
        if s.ended { "stream ended" } else { "done" },
        s.frames,
        s.bytes,
        s.cube_raw_bytes,
        s.cube_wire_bytes,
        s.compression_ratio()
    );
    Ok(rec.summary)
}

#[cfg(test)]
mod tests {
    use super::*;
    use specfuse_proto::net::{server_handshake, MessageWriter};
    use specfuse_proto::{quantize_reflectance, Codec, Preface, Role, DEFAULT_SCALE, PREFACE_LEN};
    use std::io::{Read, Write};
    use std::net::TcpListener;
    use std::thread;

    /// An empty output folder, removed when the test passes.
    fn tmp(name: &str) -> specfuse_e2e::WorkDir {
        specfuse_e2e::WorkDir::new(std::env::temp_dir().join(format!("specfuse-host-{}-{name}", std::process::id())))
    }

    const W: u32 = 6;
    const H: u32 = 4;

    fn descriptor() -> StreamDescriptor {
        StreamDescriptor {
            width: W,
            height: H,
            wavelength_nm: vec![450.0, 550.0, 650.0],
            fwhm_nm: vec![20.0; 3],
            scale: DEFAULT_SCALE,
            calibration_id: "cal-test".into(),
            codec: Codec::DeltaRice,
            description: "fake edge".into(),
        }
    }

    /// Messages of frame `i`: a grey cube with one NaN sample, a mask with pixel 1
    /// invalid, flow with pixel 2 unknown, depth with pixel 3 unknown.
    fn frame(i: u64, with_depth: bool) -> Vec<Message> {
        let n = (W * H) as usize;
        let mut refl = vec![0.18f32; 3 * n];
        refl[5] = f32::NAN;
        let mut samples = vec![0u16; 3 * n];
        quantize_reflectance(&refl, DEFAULT_SCALE, &mut samples);
        let mut valid = vec![255u8; n];
        valid[1] = 0;
        let mut corr: Vec<f32> = (0..2 * n).map(|k| k as f32).collect();
        corr[4] = f32::NAN;
        let mut depth: Vec<f32> = (0..n).map(|k| 1.0 + k as f32 * 0.1).collect();
        depth[3] = f32::NAN;
        let mut v = vec![
            Message::Cube(CubeFrame {
                frame_index: i,
                vis_frame_id: 10 + i,
                nir_frame_id: 20 + i,
                samples,
                ..Default::default()
            }),
            Message::Mask(MaskFrame { frame_index: i, valid }),
            Message::Correspondence(FloatFrame {
                frame_index: i,
                channels: 2,
                data: corr,
            }),
        ];
        if with_depth {
            v.push(Message::Depth(FloatFrame {
                frame_index: i,
                channels: 1,
                data: depth,
            }));
        }
        v
    }

    /// Serves `frames` on a loopback port in a thread; returns the address.
    fn fake_edge(frames: u64, with_depth: bool, end: bool) -> (String, thread::JoinHandle<()>) {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = l.local_addr().unwrap().to_string();
        let t = thread::spawn(move || {
            let (mut s, _) = l.accept().unwrap();
            server_handshake(&mut s).unwrap();
            // The host may hang up once it has its frames: errors after that are fine.
            let Ok(mut w) = MessageWriter::new(s, descriptor()) else {
                return;
            };
            for i in 0..frames {
                for m in frame(i, with_depth) {
                    if w.send(&m).is_err() {
                        return;
                    }
                }
            }
            if end {
                let _ = w.finish();
            }
        });
        (addr, t)
    }

    fn args(addr: &str, out: &Path, frames: Option<u64>) -> RecordArgs {
        RecordArgs {
            connect: addr.to_string(),
            out: out.to_path_buf(),
            frames,
            timeout_s: 5.0,
        }
    }

    #[test]
    fn records_every_file_of_every_frame() {
        let (addr, t) = fake_edge(3, true, true);
        let out = tmp("all");
        let s = record(&args(&addr, &out, None)).unwrap();
        t.join().unwrap();
        assert_eq!(s.frames, 3);
        assert!(s.ended);
        assert!(s.compression_ratio() > 1.0, "{s:?}");
        for i in 0..3 {
            let hdr = frame_path(&out, i, ".hdr");
            let (h, data) = files::read_envi(&hdr).unwrap();
            assert_eq!((h.samples, h.lines, h.bands), (6, 4, 3));
            assert_eq!(h.wavelength, vec![450.0, 550.0, 650.0]);
            assert!(h.description.contains("cal-test") && h.description.contains(&format!("VIS frame {}", 10 + i)));
            assert!(data[5].is_nan());
            assert!((data[0] - 0.18).abs() < 1e-4);
            let m = files::read_pgm(&frame_path(&out, i, "_mask.pgm")).unwrap();
            assert_eq!((m.data[0], m.data[1]), (255, 0));
            let f = files::read_pfm(&frame_path(&out, i, "_flow.pfm")).unwrap();
            assert_eq!(f.channels, 3);
            // pixel 0 valid, 1 masked, 2 has unknown x.
            assert_eq!(&f.data[0..3], &[0.0, 1.0, 1.0]);
            assert_eq!(f.data[5], 0.0);
            assert!(f.data[6].is_nan() && f.data[8] == 0.0);
            let d = files::read_pfm(&frame_path(&out, i, "_depth.pfm")).unwrap();
            assert_eq!(d.channels, 1);
            assert!(d.data[3].is_nan());

            let dec = png::Decoder::new(std::fs::File::open(frame_path(&out, i, "_depth.png")).unwrap());
            let mut r = dec.read_info().unwrap();
            let text = &r.info().uncompressed_latin1_text;
            let range = text.iter().find(|t| t.keyword == "depth_range_m").unwrap();
            assert!(
                range.text.starts_with("1.") && range.text.contains(' '),
                "{}",
                range.text
            );
            let mut buf = vec![0u8; r.output_buffer_size()];
            r.next_frame(&mut buf).unwrap();
            assert_eq!(&buf[9..12], &[0, 0, 0], "unknown depth is black");

            let dec = png::Decoder::new(std::fs::File::open(frame_path(&out, i, "_rgb.png")).unwrap());
            let mut r = dec.read_info().unwrap();
            let mut buf = vec![0u8; r.output_buffer_size()];
            r.next_frame(&mut buf).unwrap();
            assert!(
                buf[0..3].iter().all(|&c| (c as i32 - 118).abs() <= 2),
                "{:?}",
                &buf[0..3]
            );
            assert_eq!(&buf[3..6], &crate::render::INVALID_RGB, "masked pixel");
        }
        // No partial files left.
        assert!(std::fs::read_dir(&out).unwrap().all(|e| !e
            .unwrap()
            .file_name()
            .to_string_lossy()
            .ends_with(".partial")));
    }

    #[test]
    fn stops_after_n_frames_without_depth() {
        let (addr, t) = fake_edge(5, false, false);
        let out = tmp("n");
        let s = record(&args(&addr, &out, Some(2))).unwrap();
        assert_eq!(s.frames, 2);
        assert!(frame_path(&out, 1, ".hdr").exists());
        assert!(frame_path(&out, 1, "_flow.pfm").exists());
        assert!(!frame_path(&out, 2, ".hdr").exists());
        drop(t);
    }

    #[test]
    fn stream_closed_without_end_is_an_error_after_writing_frames() {
        let (addr, t) = fake_edge(2, false, false);
        let out = tmp("closed");
        let e = record(&args(&addr, &out, None)).unwrap_err();
        t.join().unwrap();
        let s = format!("{e:#}");
        assert!(s.contains("without an End") && s.contains(&addr), "{s}");
        assert!(frame_path(&out, 0, ".hdr").exists() && frame_path(&out, 1, "_rgb.png").exists());
    }

    #[test]
    fn connection_refused_names_the_address() {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = l.local_addr().unwrap().to_string();
        drop(l);
        let e = record(&args(&addr, &tmp("refused"), Some(1))).unwrap_err();
        let s = format!("{e:#}");
        assert!(
            s.starts_with(&format!("cannot connect to {addr}: connection refused")),
            "{s}"
        );
        assert!(s.contains("is specfuse-edge running"), "{s}");
    }

    #[test]
    fn version_mismatch_is_refused_with_advice() {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = l.local_addr().unwrap().to_string();
        let t = thread::spawn(move || {
            let (mut s, _) = l.accept().unwrap();
            let p = Preface {
                major: 2,
                minor: 0,
                role: Role::Edge,
            };
            s.write_all(&p.to_bytes()).unwrap();
            let mut b = [0u8; PREFACE_LEN];
            let _ = s.read_exact(&mut b);
        });
        let e = record(&args(&addr, &tmp("version"), Some(1))).unwrap_err();
        t.join().unwrap();
        let s = format!("{e:#}");
        assert!(
            s.contains("handshake with the edge at") && s.contains("the edge speaks 2.0"),
            "{s}"
        );
        assert!(s.contains("Upgrade the older side (the host)"), "{s}");
    }

    #[test]
    fn silent_edge_times_out() {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = l.local_addr().unwrap().to_string();
        let (tx, rx) = std::sync::mpsc::channel::<()>();
        let t = thread::spawn(move || {
            let (mut s, _) = l.accept().unwrap();
            server_handshake(&mut s).unwrap();
            let _w = MessageWriter::new(s, descriptor()).unwrap();
            let _ = rx.recv();
        });
        let out = tmp("timeout");
        let mut a = args(&addr, &out, Some(1));
        a.timeout_s = 0.3;
        let e = record(&a).unwrap_err();
        tx.send(()).unwrap();
        t.join().unwrap();
        let s = format!("{e:#}");
        assert!(s.contains("no data from the edge") && s.contains("frame 1"), "{s}");
    }
}
