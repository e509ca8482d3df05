//! `std::io` adapters: the handshake, and framed message readers and writers over any
//! `Read`/`Write` (a `TcpStream` in practice). Buffers are reused across frames.

use std::format;
use std::io::{self, Read, Write};
use std::string::String;
use std::vec::Vec;

use crate::wire::{
    Decoder, Encoder, FrameHeader, Message, Preface, ProtoError, Role, StreamDescriptor, FRAME_HEADER_LEN, PREFACE_LEN,
};

fn io_err(what: impl Into<String>) -> impl FnOnce(io::Error) -> ProtoError {
    let what = what.into();
    move |source| ProtoError::Io { what, source }
}

/// Reads until `buf` is full or the stream ends; returns the bytes read.
fn read_full<R: Read + ?Sized>(r: &mut R, buf: &mut [u8]) -> io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

fn handshake<S: Read + Write>(s: &mut S, role: Role) -> Result<Preface, ProtoError> {
    s.write_all(&Preface::ours(role).to_bytes())
        .and_then(|_| s.flush())
        .map_err(io_err("sending the preface"))?;
    let mut b = [0u8; PREFACE_LEN];
    let n = read_full(s, &mut b).map_err(io_err("reading the peer's preface"))?;
    if n < PREFACE_LEN {
        return Err(ProtoError::Io {
            what: format!("reading the peer's preface: the peer closed after {n} of {PREFACE_LEN} bytes"),
            source: io::ErrorKind::UnexpectedEof.into(),
        });
    }
    Preface::check_peer(&b, role)
}

/// Edge (server) side of the handshake: sends our preface, reads and checks the host's.
/// Returns the peer's preface (its minor version may be newer than ours).
pub fn server_handshake<S: Read + Write>(s: &mut S) -> Result<Preface, ProtoError> {
    handshake(s, Role::Edge)
}

/// Host (client) side of the handshake: sends our preface, reads and checks the edge's.
pub fn client_handshake<S: Read + Write>(s: &mut S) -> Result<Preface, ProtoError> {
    handshake(s, Role::Host)
}

/// Writes framed messages; sends the descriptor on creation.
pub struct MessageWriter<W: Write> {
    w: W,
    enc: Encoder,
    buf: Vec<u8>,
    bytes_sent: u64,
}

impl<W: Write> MessageWriter<W> {
    /// Sends the Descriptor frame and returns the writer for the rest of the stream.
    pub fn new(w: W, descriptor: StreamDescriptor) -> Result<Self, ProtoError> {
        let mut mw = MessageWriter {
            w,
            enc: Encoder::new(descriptor)?,
            buf: Vec::new(),
            bytes_sent: 0,
        };
        mw.buf.clear();
        mw.enc.encode_descriptor(&mut mw.buf)?;
        mw.flush_buf()?;
        Ok(mw)
    }

    fn flush_buf(&mut self) -> Result<(), ProtoError> {
        let seq = self.enc.seq().wrapping_sub(1);
        self.w
            .write_all(&self.buf)
            .and_then(|_| self.w.flush())
            .map_err(io_err(format!("sending frame {seq}")))?;
        self.bytes_sent += self.buf.len() as u64;
        Ok(())
    }

    /// Encodes and sends one message (and flushes). A Descriptor replaces the one in force.
    pub fn send(&mut self, msg: &Message) -> Result<(), ProtoError> {
        self.buf.clear();
        self.enc.encode(msg, &mut self.buf)?;
        self.flush_buf()
    }

    /// Sends `End` and returns the inner writer.
    pub fn finish(mut self) -> Result<W, ProtoError> {
        self.send(&Message::End)?;
        Ok(self.w)
    }

    pub fn descriptor(&self) -> &StreamDescriptor {
        self.enc.descriptor()
    }

    /// Bytes written so far, frames included whole.
    pub fn bytes_sent(&self) -> u64 {
        self.bytes_sent
    }

    /// Size of the last frame sent, in bytes.
    pub fn last_frame_len(&self) -> usize {
        self.buf.len()
    }

    pub fn get_ref(&self) -> &W {
        &self.w
    }

    pub fn get_mut(&mut self) -> &mut W {
        &mut self.w
    }

    pub fn into_inner(self) -> W {
        self.w
    }
}

/// Reads framed messages; learns the descriptor from the stream.
pub struct MessageReader<R: Read> {
    r: R,
    dec: Decoder,
    buf: Vec<u8>,
    bytes_received: u64,
    last_frame_len: usize,
}

impl<R: Read> MessageReader<R> {
    pub fn new(r: R) -> Self {
        MessageReader {
            r,
            dec: Decoder::new(),
            buf: Vec::new(),
            bytes_received: 0,
            last_frame_len: 0,
        }
    }

    /// Reads the next message. The stream ending between frames before `End` is
    /// [`ProtoError::Closed`]; ending inside a frame is [`ProtoError::Truncated`].
    pub fn recv(&mut self) -> Result<Message, ProtoError> {
        let mut msg = Message::End;
        self.recv_into(&mut msg)?;
        Ok(msg)
    }

    /// [`MessageReader::recv`] into `msg`, reusing its sample buffers when it holds the
    /// same kind of message.
    pub fn recv_into(&mut self, msg: &mut Message) -> Result<(), ProtoError> {
        let seq = self.dec.next_seq();
        self.buf.clear();
        self.buf.resize(FRAME_HEADER_LEN, 0);
        let n = read_full(&mut self.r, &mut self.buf).map_err(io_err(format!("reading frame {seq} header")))?;
        if n == 0 {
            return Err(ProtoError::Closed {
                frames: self.dec.frames(),
            });
        }
        if n < FRAME_HEADER_LEN {
            return Err(ProtoError::Truncated {
                seq,
                part: "header",
                have: n,
                need: FRAME_HEADER_LEN,
            });
        }
        let mut hb = [0u8; FRAME_HEADER_LEN];
        hb.copy_from_slice(&self.buf);
        let h = FrameHeader::parse(&hb);
        self.dec.check_header(&h)?;
        let rest = (h.frame_len() - FRAME_HEADER_LEN) as u64;
        // Grow with what actually arrives (read_to_end), never by the announced length alone.
        let got = (&mut self.r)
            .take(rest)
            .read_to_end(&mut self.buf)
            .map_err(io_err(format!("reading frame {seq} payload")))?;
        self.bytes_received += (FRAME_HEADER_LEN + got) as u64;
        // A short read is reported as Truncated by the decoder.
        let used = self.dec.decode_into(&self.buf, msg)?;
        self.last_frame_len = used;
        Ok(())
    }

    /// The descriptor in force, once the first Descriptor has arrived.
    pub fn descriptor(&self) -> Option<&StreamDescriptor> {
        self.dec.descriptor()
    }

    pub fn decoder(&self) -> &Decoder {
        &self.dec
    }

    /// Bytes read so far.
    pub fn bytes_received(&self) -> u64 {
        self.bytes_received
    }

    /// Size of the last frame received, in bytes (header, payload, CRC).
    pub fn last_frame_len(&self) -> usize {
        self.last_frame_len
    }

    pub fn get_ref(&self) -> &R {
        &self.r
    }

    pub fn get_mut(&mut self) -> &mut R {
        &mut self.r
    }

    pub fn into_inner(self) -> R {
        self.r
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::{Codec, CubeFrame, MaskFrame, StreamStats, DEFAULT_SCALE};
    use std::io::Cursor;
    use std::net::{TcpListener, TcpStream};
    use std::thread;

    /// In-memory duplex: reads from `rx`, writes to `tx`.
    struct Duplex {
        rx: Cursor<Vec<u8>>,
        tx: Vec<u8>,
    }

    impl Read for Duplex {
        fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
            self.rx.read(buf)
        }
    }

    impl Write for Duplex {
        fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
            self.tx.write(buf)
        }
        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    fn peer(bytes: [u8; PREFACE_LEN]) -> Duplex {
        Duplex {
            rx: Cursor::new(bytes.to_vec()),
            tx: Vec::new(),
        }
    }

    fn with_version(role: Role, major: u16, minor: u16) -> [u8; PREFACE_LEN] {
        Preface { major, minor, role }.to_bytes()
    }

    fn descriptor() -> StreamDescriptor {
        StreamDescriptor {
            width: 6,
            height: 4,
            wavelength_nm: vec![500.0, 550.0, 600.0],
            fwhm_nm: vec![],
            scale: DEFAULT_SCALE,
            calibration_id: "cal".into(),
            codec: Codec::DeltaRice,
            description: String::new(),
        }
    }

    #[test]
    fn handshake_in_memory_both_sides() {
        let mut s = peer(Preface::ours(Role::Host).to_bytes());
        assert_eq!(server_handshake(&mut s).unwrap().role, Role::Host);
        assert_eq!(s.tx, Preface::ours(Role::Edge).to_bytes());

        let mut c = peer(Preface::ours(Role::Edge).to_bytes());
        assert_eq!(client_handshake(&mut c).unwrap().role, Role::Edge);
        assert_eq!(c.tx, Preface::ours(Role::Host).to_bytes());

        // Newer minor: accepted on both sides.
        let mut s = peer(with_version(Role::Host, 1, 4));
        assert_eq!(server_handshake(&mut s).unwrap().minor, 4);
        let mut c = peer(with_version(Role::Edge, 1, 7));
        assert_eq!(client_handshake(&mut c).unwrap().minor, 7);

        // Major mismatch: refused on both sides, and our preface still went out so the
        // peer can refuse too.
        let mut s = peer(with_version(Role::Host, 2, 0));
        let e = server_handshake(&mut s).unwrap_err();
        assert!(matches!(e, ProtoError::VersionMismatch { .. }), "{e}");
        assert!(e.to_string().contains("(the edge)"), "{e}");
        assert_eq!(s.tx.len(), PREFACE_LEN);
        let mut c = peer(with_version(Role::Edge, 2, 0));
        let e = client_handshake(&mut c).unwrap_err();
        assert!(e.to_string().contains("Upgrade the older side (the host)"), "{e}");

        // A peer that hangs up early.
        let mut c = Duplex {
            rx: Cursor::new(b"SPEC".to_vec()),
            tx: Vec::new(),
        };
        let e = client_handshake(&mut c).unwrap_err();
        assert!(e.to_string().contains("after 4 of 16 bytes"), "{e}");
    }

    fn pair() -> (TcpStream, TcpStream) {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        let a = TcpStream::connect(l.local_addr().unwrap()).unwrap();
        let (b, _) = l.accept().unwrap();
        (a, b)
    }

    #[test]
    fn version_mismatch_over_loopback_refused_on_both_sides() {
        // Our edge against a host of major 2.
        let (mut client, mut server) = pair();
        let t = thread::spawn(move || server_handshake(&mut server));
        client.write_all(&with_version(Role::Host, 2, 0)).unwrap();
        let mut theirs = [0u8; PREFACE_LEN];
        client.read_exact(&mut theirs).unwrap();
        assert_eq!(theirs, Preface::ours(Role::Edge).to_bytes());
        let e = t.join().unwrap().unwrap_err();
        assert!(e.to_string().contains("the host speaks 2.0"), "{e}");

        // Our host against an edge of major 0.
        let (mut client, mut server) = pair();
        let t = thread::spawn(move || {
            server.write_all(&with_version(Role::Edge, 0, 9)).unwrap();
            let mut theirs = [0u8; PREFACE_LEN];
            server.read_exact(&mut theirs).unwrap();
            theirs
        });
        let e = client_handshake(&mut client).unwrap_err();
        assert!(e.to_string().contains("the edge speaks 0.9"), "{e}");
        assert_eq!(t.join().unwrap(), Preface::ours(Role::Host).to_bytes());
    }

    #[test]
    fn stream_over_loopback() {
        let (mut client, mut server) = pair();
        let d = descriptor();
        let n = d.plane_len();
        let frames: Vec<Message> = (0..5u64)
            .flat_map(|i| {
                [
                    Message::Cube(CubeFrame {
                        frame_index: i,
                        samples: (0..n * 3).map(|k| (k as u16).wrapping_mul(7) + i as u16).collect(),
                        ..Default::default()
                    }),
                    Message::Mask(MaskFrame {
                        frame_index: i,
                        valid: vec![255; n],
                    }),
                ]
            })
            .chain([Message::Stats(StreamStats {
                frames_sent: 5,
                ..Default::default()
            })])
            .collect();
        let to_send = frames.clone();
        let d2 = d.clone();
        let t = thread::spawn(move || -> Result<u64, ProtoError> {
            server_handshake(&mut server)?;
            let mut w = MessageWriter::new(io::BufWriter::new(server), d2)?;
            for m in &to_send {
                w.send(m)?;
            }
            let sent = w.bytes_sent();
            w.finish()?;
            Ok(sent)
        });
        let p = client_handshake(&mut client).unwrap();
        assert_eq!(p.role, Role::Edge);
        let mut r = MessageReader::new(client);
        assert_eq!(r.recv().unwrap(), Message::Descriptor(d.clone()));
        assert_eq!(r.descriptor(), Some(&d));
        let mut msg = Message::End;
        for want in &frames {
            r.recv_into(&mut msg).unwrap();
            assert_eq!(&msg, want);
        }
        assert_eq!(r.recv().unwrap(), Message::End);
        let sent = t.join().unwrap().unwrap();
        assert!(r.bytes_received() > sent);
        // After End the peer closed: a further read says so.
        assert!(matches!(r.recv(), Err(ProtoError::Closed { frames: 13 })));
    }

    #[test]
    fn reader_reports_truncation_and_close() {
        let d = descriptor();
        let mut w = MessageWriter::new(Vec::new(), d.clone()).unwrap();
        let first = w.get_ref().len();
        w.send(&Message::Mask(MaskFrame {
            frame_index: 0,
            valid: vec![0; d.plane_len()],
        }))
        .unwrap();
        let bytes = w.into_inner();
        for cut in 0..=bytes.len() {
            let mut r = MessageReader::new(Cursor::new(&bytes[..cut]));
            let mut got = 0;
            let err = loop {
                match r.recv() {
                    Ok(_) => got += 1,
                    Err(e) => break e,
                }
            };
            if cut == 0 || cut == first || cut == bytes.len() {
                assert!(matches!(err, ProtoError::Closed { .. }), "cut {cut}: {err}");
            } else {
                assert!(matches!(err, ProtoError::Truncated { .. }), "cut {cut}: {err}");
            }
            assert_eq!(got, (cut >= first) as usize + (cut == bytes.len()) as usize);
        }
    }
}
