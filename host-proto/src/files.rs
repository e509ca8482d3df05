//! File formats the project writes and reads: ENVI cubes (written float32 BSQ; read also
//! as cameras write them: integer or f64 samples, BIL/BIP), Netpbm PGM, PFM,
//! NumPy `.npy` arrays.
//!
//! Conventions, fixed here once:
//! - Images in memory are row-major, top row first, `index = y * width + x`.
//! - PGM: binary `P5`, 16-bit samples big-endian when `maxval > 255` (as Netpbm defines it).
//! - PFM: as Middlebury writes it: `Pf` (1 channel) or `PF` (3 channels), scale `-1`
//!   (little-endian), rows stored bottom to top. In memory channels are interleaved.
//! - ENVI: `.hdr` text header beside a `.raw` file of little-endian float32 samples in
//!   band-sequential order (`data[band * lines * samples + y * samples + x]`).
//! - NPY: NumPy's format version 1.0 (2.0 and 3.0 read too), C order, dtypes `<f4` and
//!   `|u1`; the header is padded so the data starts at a multiple of 64 bytes.

use std::fmt::Write as _;
use std::fs;
use std::io::{self, Write};
use std::path::{Path, PathBuf};

/// An error reading or writing one of the project's files; always names the file.
#[derive(Debug)]
#[non_exhaustive]
pub enum FileError {
    /// The file could not be opened, read or written.
    Io { path: PathBuf, source: io::Error },
    /// The file's contents do not follow the format.
    Format { path: PathBuf, what: String },
}

impl std::fmt::Display for FileError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            FileError::Io { path, source } => write!(f, "{}: {source}", path.display()),
            FileError::Format { path, what } => write!(f, "{}: {what}", path.display()),
        }
    }
}

impl std::error::Error for FileError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            FileError::Io { source, .. } => Some(source),
            FileError::Format { .. } => None,
        }
    }
}

fn io_err(path: &Path) -> impl FnOnce(io::Error) -> FileError + '_ {
    move |source| FileError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn fmt_err(path: &Path, what: impl Into<String>) -> FileError {
    FileError::Format {
        path: path.to_path_buf(),
        what: what.into(),
    }
}

/// Writes `bytes` to `path` through a temporary file in the same folder and a rename, so a
/// crash never leaves a half-written file under the final name.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), FileError> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".partial");
    let tmp = PathBuf::from(tmp);
    {
        let mut f = fs::File::create(&tmp).map_err(io_err(&tmp))?;
        f.write_all(bytes).map_err(io_err(&tmp))?;
        f.sync_data().map_err(io_err(&tmp))?;
    }
    fs::rename(&tmp, path).map_err(io_err(path))
}

// ---------------------------------------------------------------------------------------
// PGM
// ---------------------------------------------------------------------------------------

/// A grey image as read from a PGM file; 8-bit files are widened to `u16`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Pgm {
    pub width: usize,
    pub height: usize,
    pub maxval: u16,
    pub data: Vec<u16>,
}

/// Encodes a PGM (`P5`). `maxval > 255` writes 16-bit big-endian samples.
pub fn encode_pgm(width: usize, height: usize, maxval: u16, data: &[u16]) -> Vec<u8> {
    assert_eq!(data.len(), width * height, "PGM data length must be width*height");
    let mut out = format!("P5\n{width} {height}\n{maxval}\n").into_bytes();
    if maxval > 255 {
        out.reserve(data.len() * 2);
        for &v in data {
            out.extend_from_slice(&v.min(maxval).to_be_bytes());
        }
    } else {
        out.extend(data.iter().map(|&v| v.min(maxval) as u8));
    }
    out
}

/// Writes a 16-bit (or 8-bit when `maxval <= 255`) PGM atomically.
pub fn write_pgm(path: &Path, width: usize, height: usize, maxval: u16, data: &[u16]) -> Result<(), FileError> {
    write_atomic(path, &encode_pgm(width, height, maxval, data))
}

/// Writes an 8-bit PGM atomically.
pub fn write_pgm8(path: &Path, width: usize, height: usize, data: &[u8]) -> Result<(), FileError> {
    let wide: Vec<u16> = data.iter().map(|&v| v as u16).collect();
    write_pgm(path, width, height, 255, &wide)
}

/// Reads a binary PGM (`P5`), 8- or 16-bit.
pub fn read_pgm(path: &Path) -> Result<Pgm, FileError> {
    let bytes = fs::read(path).map_err(io_err(path))?;
    decode_pgm(&bytes).map_err(|what| fmt_err(path, what))
}

/// Parses PNM header tokens (skipping whitespace and `#` comments); returns the tokens and
/// the offset just after the single whitespace byte that ends the header.
fn pnm_header(bytes: &[u8], count: usize) -> Result<(Vec<&str>, usize), String> {
    let mut tokens = Vec::with_capacity(count);
    let mut i = 0;
    while tokens.len() < count {
        while i < bytes.len() && (bytes[i].is_ascii_whitespace() || bytes[i] == b'#') {
            if bytes[i] == b'#' {
                while i < bytes.len() && bytes[i] != b'\n' {
                    i += 1;
                }
            } else {
                i += 1;
            }
        }
        let start = i;
        while i < bytes.len() && !bytes[i].is_ascii_whitespace() {
            i += 1;
        }
        if start == i {
            return Err("header ends early".into());
        }
        tokens.push(std::str::from_utf8(&bytes[start..i]).map_err(|_| "header is not ASCII".to_string())?);
    }
    if i >= bytes.len() {
        return Err("no pixel data after header".into());
    }
    Ok((tokens, i + 1))
}

/// Parses a binary PGM from memory.
pub fn decode_pgm(bytes: &[u8]) -> Result<Pgm, String> {
    let (t, off) = pnm_header(bytes, 4)?;
    if t[0] != "P5" {
        return Err(format!("not a binary PGM (magic {:?}, expected P5)", t[0]));
    }
    let num = |s: &str, name: &str| s.parse::<usize>().map_err(|_| format!("bad {name} {s:?}"));
    let (width, height, maxval) = (num(t[1], "width")?, num(t[2], "height")?, num(t[3], "maxval")?);
    if width == 0 || height == 0 || width > 1 << 16 || height > 1 << 16 {
        return Err(format!("unsupported size {width}x{height}"));
    }
    if maxval == 0 || maxval > 65535 {
        return Err(format!("maxval {maxval} outside 1..=65535"));
    }
    let n = width * height;
    let bps = if maxval > 255 { 2 } else { 1 };
    let body = &bytes[off..];
    if body.len() < n * bps {
        return Err(format!(
            "truncated: {} bytes of pixel data, {width}x{height} at {bps} byte(s) needs {}",
            body.len(),
            n * bps
        ));
    }
    let data: Vec<u16> = if bps == 2 {
        body[..2 * n]
            .chunks_exact(2)
            .map(|c| u16::from_be_bytes([c[0], c[1]]))
            .collect()
    } else {
        body[..n].iter().map(|&v| v as u16).collect()
    };
    if let Some(v) = data.iter().find(|&&v| v as usize > maxval) {
        return Err(format!("sample {v} exceeds maxval {maxval}"));
    }
    Ok(Pgm {
        width,
        height,
        maxval: maxval as u16,
        data,
    })
}

// ---------------------------------------------------------------------------------------
// PFM
// ---------------------------------------------------------------------------------------

/// A float image as read from a PFM file: top row first, channels interleaved.
#[derive(Clone, Debug, PartialEq)]
pub struct Pfm {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    pub data: Vec<f32>,
}

/// Encodes a PFM the way Middlebury writes it (little-endian, rows bottom to top).
/// `data` is top row first with `channels` (1 or 3) interleaved samples per pixel.
pub fn encode_pfm(width: usize, height: usize, channels: usize, data: &[f32]) -> Vec<u8> {
    assert!(channels == 1 || channels == 3, "PFM has 1 or 3 channels");
    assert_eq!(data.len(), width * height * channels, "PFM data length");
    let magic = if channels == 3 { "PF" } else { "Pf" };
    let mut out = format!("{magic}\n{width} {height}\n-1\n").into_bytes();
    out.reserve(data.len() * 4);
    let row = width * channels;
    for y in (0..height).rev() {
        for v in &data[y * row..(y + 1) * row] {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

/// Writes a PFM atomically (see [`encode_pfm`]).
pub fn write_pfm(path: &Path, width: usize, height: usize, channels: usize, data: &[f32]) -> Result<(), FileError> {
    write_atomic(path, &encode_pfm(width, height, channels, data))
}

/// Reads a PFM (either byte order), returning rows top first.
pub fn read_pfm(path: &Path) -> Result<Pfm, FileError> {
    let bytes = fs::read(path).map_err(io_err(path))?;
    decode_pfm(&bytes).map_err(|what| fmt_err(path, what))
}

/// Parses a PFM from memory.
pub fn decode_pfm(bytes: &[u8]) -> Result<Pfm, String> {
    let (t, off) = pnm_header(bytes, 4)?;
    let channels = match t[0] {
        "Pf" => 1,
        "PF" => 3,
        m => return Err(format!("not a PFM (magic {m:?}, expected Pf or PF)")),
    };
    let width: usize = t[1].parse().map_err(|_| format!("bad width {:?}", t[1]))?;
    let height: usize = t[2].parse().map_err(|_| format!("bad height {:?}", t[2]))?;
    let scale: f64 = t[3].parse().map_err(|_| format!("bad scale {:?}", t[3]))?;
    if width == 0 || height == 0 || width > 1 << 16 || height > 1 << 16 || scale == 0.0 {
        return Err(format!("unsupported size {width}x{height} or zero scale"));
    }
    let n = width * height * channels;
    let body = &bytes[off..];
    if body.len() < 4 * n {
        return Err(format!("truncated: {} bytes of samples, need {}", body.len(), 4 * n));
    }
    let little = scale < 0.0;
    let row = width * channels;
    let mut data = vec![0f32; n];
    for (i, c) in body[..4 * n].chunks_exact(4).enumerate() {
        let b = [c[0], c[1], c[2], c[3]];
        let v = if little {
            f32::from_le_bytes(b)
        } else {
            f32::from_be_bytes(b)
        };
        let (file_row, col) = (i / row, i % row);
        data[(height - 1 - file_row) * row + col] = v;
    }
    Ok(Pfm {
        width,
        height,
        channels,
        data,
    })
}

// ---------------------------------------------------------------------------------------
// ENVI
// ---------------------------------------------------------------------------------------

/// The fields of an ENVI header that the project writes and reads.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct EnviHeader {
    pub samples: usize,
    pub lines: usize,
    pub bands: usize,
    /// Band centres in nanometres (empty if unknown).
    pub wavelength: Vec<f64>,
    /// Band full widths at half maximum in nanometres (empty if unknown).
    pub fwhm: Vec<f64>,
    /// Free text for the `description` field (no braces).
    pub description: String,
    /// Band names (empty to omit).
    pub band_names: Vec<String>,
}

/// The `.raw` data file that belongs to an ENVI `.hdr` path.
pub fn envi_data_path(hdr: &Path) -> PathBuf {
    hdr.with_extension("raw")
}

fn list(values: impl Iterator<Item = String>) -> String {
    let v: Vec<String> = values.collect();
    format!("{{{}}}", v.join(", "))
}

/// Renders the header text (float32, BSQ, little-endian).
pub fn encode_envi_header(h: &EnviHeader) -> String {
    let mut s = String::from("ENVI\n");
    if !h.description.is_empty() {
        let _ = writeln!(s, "description = {{{}}}", h.description.replace(['{', '}'], ""));
    }
    let _ = writeln!(s, "samples = {}", h.samples);
    let _ = writeln!(s, "lines = {}", h.lines);
    let _ = writeln!(s, "bands = {}", h.bands);
    s.push_str("header offset = 0\nfile type = ENVI Standard\ndata type = 4\ninterleave = bsq\nbyte order = 0\n");
    if !h.wavelength.is_empty() {
        s.push_str("wavelength units = Nanometers\n");
        let _ = writeln!(
            s,
            "wavelength = {}",
            list(h.wavelength.iter().map(|w| format!("{w:.4}")))
        );
    }
    if !h.fwhm.is_empty() {
        let _ = writeln!(s, "fwhm = {}", list(h.fwhm.iter().map(|w| format!("{w:.4}"))));
    }
    if !h.band_names.is_empty() {
        let _ = writeln!(
            s,
            "band names = {}",
            list(h.band_names.iter().map(|n| n.replace([',', '{', '}'], " ")))
        );
    }
    s
}

/// Writes an ENVI float32 BSQ cube: `hdr` and the `.raw` beside it. The data file is
/// written first and the header last, both atomically, so a reader that finds the
/// header finds complete data.
pub fn write_envi(hdr: &Path, header: &EnviHeader, data: &[f32]) -> Result<(), FileError> {
    let n = header.samples * header.lines * header.bands;
    if data.len() != n {
        return Err(fmt_err(
            hdr,
            format!("cube has {} samples, header says {n}", data.len()),
        ));
    }
    for (name, len) in [("wavelength", header.wavelength.len()), ("fwhm", header.fwhm.len())] {
        if len != 0 && len != header.bands {
            return Err(fmt_err(
                hdr,
                format!("{name} has {len} entries for {} bands", header.bands),
            ));
        }
    }
    let mut raw = Vec::with_capacity(4 * n);
    for v in data {
        raw.extend_from_slice(&v.to_le_bytes());
    }
    write_atomic(&envi_data_path(hdr), &raw)?;
    write_atomic(hdr, encode_envi_header(header).as_bytes())
}

/// Parses the ENVI header text: keys are lower-cased, `{...}` values may span lines.
pub fn parse_envi_header(text: &str) -> Result<Vec<(String, String)>, String> {
    let mut lines = text.lines();
    match lines.next() {
        Some(l) if l.trim() == "ENVI" => {}
        _ => return Err("first line is not \"ENVI\"".into()),
    }
    let mut out = Vec::new();
    let mut pending: Option<(String, String)> = None;
    for line in lines {
        if let Some((k, mut v)) = pending.take() {
            v.push(' ');
            v.push_str(line.trim());
            if v.contains('}') {
                out.push((k, v));
            } else {
                pending = Some((k, v));
            }
            continue;
        }
        let Some((k, v)) = line.split_once('=') else {
            continue;
        };
        let (k, v) = (k.trim().to_ascii_lowercase(), v.trim().to_string());
        if v.starts_with('{') && !v.contains('}') {
            pending = Some((k, v));
        } else {
            out.push((k, v));
        }
    }
    if let Some((k, _)) = pending {
        return Err(format!("field {k:?} has an unclosed '{{'"));
    }
    Ok(out)
}

fn brace_list(v: &str) -> Vec<String> {
    v.trim()
        .trim_start_matches('{')
        .trim_end_matches('}')
        .split(',')
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .collect()
}

/// The data file of the ENVI header `hdr` when reading: the first that exists of the
/// header's name without `.hdr` (`cube.img.hdr` -> `cube.img`, `cube.hdr` -> `cube`),
/// [`write_envi`]'s own ([`envi_data_path`]: `.hdr` -> `.raw`), and the header's name with
/// `.img`, `.dat`, `.bsq`, `.bil` or `.bip` in place of `.hdr`.
pub fn envi_data_file(hdr: &Path) -> Result<PathBuf, FileError> {
    let mut tried = vec![hdr.with_extension(""), envi_data_path(hdr)];
    tried.extend(
        ["img", "dat", "bsq", "bil", "bip"]
            .iter()
            .map(|e| hdr.with_extension(e)),
    );
    tried
        .iter()
        .find(|p| p.is_file() && p.as_path() != hdr)
        .cloned()
        .ok_or_else(|| {
            let names: Vec<String> = tried.iter().map(|p| p.display().to_string()).collect();
            fmt_err(
                hdr,
                format!("no data file beside the header (looked for {})", names.join(", ")),
            )
        })
}

/// Sample types of ENVI's `data type` field that [`read_envi`] reads: (code, bytes).
const ENVI_TYPES: [(u32, usize); 8] = [(1, 1), (2, 2), (3, 4), (4, 4), (5, 8), (12, 2), (13, 4), (14, 8)];

/// One sample of ENVI `data type` `code` from `b` (its size), as f64 (exact for every
/// type but i64, so that `data ignore value` compares before the f32 the cube holds).
fn envi_sample(code: u32, b: &[u8], big: bool) -> f64 {
    macro_rules! num {
        ($t:ty) => {{
            let a = b.try_into().expect("sample size");
            (if big {
                <$t>::from_be_bytes(a)
            } else {
                <$t>::from_le_bytes(a)
            }) as f64
        }};
    }
    match code {
        1 => b[0] as f64,
        2 => num!(i16),
        3 => num!(i32),
        4 => num!(f32),
        5 => num!(f64),
        12 => num!(u16),
        13 => num!(u32),
        14 => num!(i64),
        _ => unreachable!("checked against ENVI_TYPES"),
    }
}

/// Reads an ENVI cube: what [`write_envi`] writes (float32 BSQ) and what cameras and
/// ENVI write: `data type` 1, 2, 3, 4, 5, 12, 13 or 14 (u8, i16, i32, f32, f64, u16, u32,
/// i64), `interleave` bsq, bil or bip, either `byte order`, `header offset`. Samples equal
/// to `data ignore value` become NaN; with a `reflectance scale factor` the samples are
/// divided by it (reflectance 1 = 1.0). Wavelengths in micrometres (`wavelength units`)
/// are converted to nanometres. Returns the header and the samples in BSQ order.
pub fn read_envi(hdr: &Path) -> Result<(EnviHeader, Vec<f32>), FileError> {
    let text = fs::read_to_string(hdr).map_err(io_err(hdr))?;
    let fields = parse_envi_header(&text).map_err(|w| fmt_err(hdr, w))?;
    let get = |k: &str| fields.iter().find(|(key, _)| key == k).map(|(_, v)| v.as_str());
    let num = |k: &str| -> Result<usize, FileError> {
        let v = get(k).ok_or_else(|| fmt_err(hdr, format!("missing field \"{k}\"")))?;
        v.parse()
            .map_err(|_| fmt_err(hdr, format!("field \"{k}\" = {v:?} is not a number")))
    };
    let (samples, lines, bands) = (num("samples")?, num("lines")?, num("bands")?);
    let code: u32 = match get("data type") {
        None => return Err(fmt_err(hdr, "missing field \"data type\"")),
        Some(v) => v.parse().unwrap_or(0),
    };
    let Some(&(_, size)) = ENVI_TYPES.iter().find(|(c, _)| *c == code) else {
        return Err(fmt_err(
            hdr,
            format!(
                "\"data type = {}\" is not supported (1, 2, 3, 4, 5, 12, 13 or 14: u8, i16, i32, f32, f64, u16, u32, i64; \
                 complex types are not)",
                get("data type").unwrap_or_default()
            ),
        ));
    };
    let interleave = get("interleave").unwrap_or("bsq").to_ascii_lowercase();
    if !["bsq", "bil", "bip"].contains(&interleave.as_str()) {
        return Err(fmt_err(
            hdr,
            format!("\"interleave = {interleave}\" is not bsq, bil or bip"),
        ));
    }
    let big = match get("byte order") {
        None | Some("0") => false,
        Some("1") => true,
        Some(v) => return Err(fmt_err(hdr, format!("\"byte order = {v}\" is not 0 or 1"))),
    };
    let offset = match get("header offset") {
        None => 0usize,
        Some(v) => v
            .parse()
            .map_err(|_| fmt_err(hdr, format!("field \"header offset\" = {v:?} is not a number")))?,
    };
    let floats = |k: &str| -> Result<Vec<f64>, FileError> {
        get(k)
            .map(brace_list)
            .unwrap_or_default()
            .iter()
            .map(|s| {
                s.parse::<f64>()
                    .map_err(|_| fmt_err(hdr, format!("field \"{k}\" has non-number {s:?}")))
            })
            .collect()
    };
    let scalar = |k: &str| -> Result<Option<f64>, FileError> {
        get(k)
            .map(|v| {
                v.trim()
                    .parse::<f64>()
                    .map_err(|_| fmt_err(hdr, format!("field \"{k}\" = {v:?} is not a number")))
            })
            .transpose()
    };
    let micrometres = get("wavelength units").is_some_and(|u| {
        let u = u.trim().to_ascii_lowercase();
        u.starts_with("micro") || u == "um" || u == "\u{b5}m"
    });
    let to_nm = |v: Vec<f64>| -> Vec<f64> {
        if micrometres {
            v.into_iter().map(|w| w * 1000.0).collect()
        } else {
            v
        }
    };
    let header = EnviHeader {
        samples,
        lines,
        bands,
        wavelength: to_nm(floats("wavelength")?),
        fwhm: to_nm(floats("fwhm")?),
        description: get("description")
            .map(|d| d.trim_start_matches('{').trim_end_matches('}').trim().to_string())
            .unwrap_or_default(),
        band_names: get("band names").map(brace_list).unwrap_or_default(),
    };
    let ignore = scalar("data ignore value")?;
    let scale = match scalar("reflectance scale factor")? {
        Some(f) if !(f.is_finite() && f > 0.0) => {
            return Err(fmt_err(
                hdr,
                format!("\"reflectance scale factor = {f}\" must be a positive number"),
            ))
        }
        f => f,
    };
    let raw_path = envi_data_file(hdr)?;
    let raw = fs::read(&raw_path).map_err(io_err(&raw_path))?;
    let n = samples * lines * bands;
    if raw.len() < offset + size * n {
        return Err(fmt_err(
            &raw_path,
            format!("truncated: {} bytes, header needs {}", raw.len(), offset + size * n),
        ));
    }
    let raw = &raw[offset..offset + size * n];
    let value = |b: &[u8]| -> f32 {
        let v = envi_sample(code, b, big);
        if ignore.is_some_and(|g| v == g) {
            f32::NAN
        } else {
            (scale.map_or(v, |f| v / f)) as f32
        }
    };
    let samples_in_file = raw.chunks_exact(size);
    let data = if interleave == "bsq" {
        samples_in_file.map(value).collect()
    } else {
        // File order -> BSQ index (band, line, sample).
        let plane = samples * lines;
        let bil = interleave == "bil";
        let mut data = vec![0f32; n];
        for (i, b) in samples_in_file.enumerate() {
            let line = i / (samples * bands);
            let (band, sample) = if bil {
                ((i / samples) % bands, i % samples)
            } else {
                (i % bands, (i / bands) % samples)
            };
            data[band * plane + line * samples + sample] = value(b);
        }
        data
    };
    Ok((header, data))
}

// ---------------------------------------------------------------------------------------
// NPY
// ---------------------------------------------------------------------------------------

/// The magic string every `.npy` file starts with.
pub const NPY_MAGIC: &[u8; 6] = b"\x93NUMPY";
/// Alignment of the data: the preamble (magic, version, length, header) is padded to it.
const NPY_ALIGN: usize = 64;

/// The samples of an `.npy` array, C order (last axis fastest).
#[derive(Clone, Debug, PartialEq)]
pub enum NpyData {
    /// dtype `<f4` (read also from `>f4`).
    F32(Vec<f32>),
    /// dtype `|u1`.
    U8(Vec<u8>),
}

impl NpyData {
    /// Number of samples.
    pub fn len(&self) -> usize {
        match self {
            NpyData::F32(v) => v.len(),
            NpyData::U8(v) => v.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A NumPy array as read from a `.npy` file.
#[derive(Clone, Debug, PartialEq)]
pub struct Npy {
    /// Shape, outermost axis first (empty for a scalar).
    pub shape: Vec<usize>,
    pub data: NpyData,
}

impl Npy {
    /// The samples if the dtype is f32.
    pub fn as_f32(&self) -> Option<&[f32]> {
        match &self.data {
            NpyData::F32(v) => Some(v),
            NpyData::U8(_) => None,
        }
    }

    /// The samples if the dtype is u8.
    pub fn as_u8(&self) -> Option<&[u8]> {
        match &self.data {
            NpyData::U8(v) => Some(v),
            NpyData::F32(_) => None,
        }
    }
}

/// Number of elements of `shape` (1 for a scalar), `None` on overflow.
fn npy_count(shape: &[usize]) -> Option<usize> {
    shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d))
}

/// The version 1.0 preamble (magic, version, header length, padded header dict).
fn npy_preamble(descr: &str, shape: &[usize]) -> Vec<u8> {
    let dims = match shape {
        [] => String::new(),
        [n] => format!("{n},"),
        _ => shape.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", "),
    };
    let mut header = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': ({dims}), }}");
    // magic (6) + version (2) + length (2) + header + '\n' must be a multiple of 64.
    let unpadded = NPY_MAGIC.len() + 4 + header.len() + 1;
    header.extend(std::iter::repeat_n(
        ' ',
        unpadded.next_multiple_of(NPY_ALIGN) - unpadded,
    ));
    header.push('\n');
    let len = u16::try_from(header.len()).expect("an npy v1.0 header of a shape that fits in memory is short");
    let mut out = Vec::with_capacity(NPY_MAGIC.len() + 4 + header.len());
    out.extend_from_slice(NPY_MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&len.to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out
}

fn check_npy_len(shape: &[usize], len: usize) -> Result<(), String> {
    match npy_count(shape) {
        Some(n) if n == len => Ok(()),
        Some(n) => Err(format!("shape {shape:?} has {n} elements, data has {len}")),
        None => Err(format!("shape {shape:?} overflows")),
    }
}

/// Encodes an f32 array (`<f4`, C order). Panics if `data.len()` is not the product of `shape`.
pub fn encode_npy_f32(shape: &[usize], data: &[f32]) -> Vec<u8> {
    if let Err(e) = check_npy_len(shape, data.len()) {
        panic!("encode_npy_f32: {e}");
    }
    let mut out = npy_preamble("<f4", shape);
    out.reserve(4 * data.len());
    for v in data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// Encodes a u8 array (`|u1`, C order). Panics if `data.len()` is not the product of `shape`.
pub fn encode_npy_u8(shape: &[usize], data: &[u8]) -> Vec<u8> {
    if let Err(e) = check_npy_len(shape, data.len()) {
        panic!("encode_npy_u8: {e}");
    }
    let mut out = npy_preamble("|u1", shape);
    out.extend_from_slice(data);
    out
}

/// Writes an f32 `.npy` file atomically (see [`encode_npy_f32`]).
pub fn write_npy_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<(), FileError> {
    check_npy_len(shape, data.len()).map_err(|w| fmt_err(path, w))?;
    write_atomic(path, &encode_npy_f32(shape, data))
}

/// Writes a u8 `.npy` file atomically (see [`encode_npy_u8`]).
pub fn write_npy_u8(path: &Path, shape: &[usize], data: &[u8]) -> Result<(), FileError> {
    check_npy_len(shape, data.len()).map_err(|w| fmt_err(path, w))?;
    write_atomic(path, &encode_npy_u8(shape, data))
}

/// Reads an `.npy` file (`<f4`, `>f4` or `|u1`, C order; format versions 1.0, 2.0, 3.0).
pub fn read_npy(path: &Path) -> Result<Npy, FileError> {
    let bytes = fs::read(path).map_err(io_err(path))?;
    decode_npy(&bytes).map_err(|what| fmt_err(path, what))
}

/// A value of the header dict.
#[derive(Debug, PartialEq)]
enum PyValue {
    Str(String),
    Bool(bool),
    Tuple(Vec<usize>),
}

/// Parses the Python dict literal of an `.npy` header (string keys; string, bool and
/// tuple-of-int values; trailing commas allowed).
fn parse_npy_dict(text: &str) -> Result<Vec<(String, PyValue)>, String> {
    let b = text.as_bytes();
    let mut i = 0;
    let skip_ws = |i: &mut usize| {
        while *i < b.len() && b[*i].is_ascii_whitespace() {
            *i += 1;
        }
    };
    let string = |i: &mut usize| -> Result<String, String> {
        let q = b[*i];
        let start = *i + 1;
        let end = b[start..]
            .iter()
            .position(|&c| c == q)
            .ok_or("unterminated string in header")?;
        *i = start + end + 1;
        Ok(text[start..start + end].to_string())
    };
    skip_ws(&mut i);
    if b.get(i) != Some(&b'{') {
        return Err("header is not a dict (no '{')".into());
    }
    i += 1;
    let mut out = Vec::new();
    loop {
        skip_ws(&mut i);
        match b.get(i) {
            Some(b'}') => {
                i += 1;
                break;
            }
            Some(b'\'' | b'"') => {}
            _ => return Err("header dict: expected a quoted key or '}'".into()),
        }
        let key = string(&mut i)?;
        skip_ws(&mut i);
        if b.get(i) != Some(&b':') {
            return Err(format!("header dict: no ':' after key {key:?}"));
        }
        i += 1;
        skip_ws(&mut i);
        let value = match b.get(i) {
            Some(b'\'' | b'"') => PyValue::Str(string(&mut i)?),
            Some(b'(') => {
                i += 1;
                let mut dims = Vec::new();
                loop {
                    skip_ws(&mut i);
                    if b.get(i) == Some(&b')') {
                        i += 1;
                        break;
                    }
                    let start = i;
                    while i < b.len() && b[i].is_ascii_digit() {
                        i += 1;
                    }
                    let d: usize = text[start..i]
                        .parse()
                        .map_err(|_| format!("header dict: bad dimension in {key:?}"))?;
                    // Python 2 wrote long integers with an `L` suffix.
                    if b.get(i) == Some(&b'L') {
                        i += 1;
                    }
                    dims.push(d);
                    skip_ws(&mut i);
                    match b.get(i) {
                        Some(b',') => i += 1,
                        Some(b')') => {}
                        _ => return Err(format!("header dict: bad tuple for {key:?}")),
                    }
                }
                PyValue::Tuple(dims)
            }
            _ if text[i..].starts_with("True") => {
                i += 4;
                PyValue::Bool(true)
            }
            _ if text[i..].starts_with("False") => {
                i += 5;
                PyValue::Bool(false)
            }
            _ => return Err(format!("header dict: unsupported value for {key:?}")),
        };
        out.push((key, value));
        skip_ws(&mut i);
        match b.get(i) {
            Some(b',') => i += 1,
            Some(b'}') => {}
            _ => return Err("header dict: expected ',' or '}'".into()),
        }
    }
    skip_ws(&mut i);
    if i != b.len() {
        return Err("header: text after the dict".into());
    }
    Ok(out)
}

/// Parses an `.npy` file from memory.
pub fn decode_npy(bytes: &[u8]) -> Result<Npy, String> {
    if bytes.len() < NPY_MAGIC.len() + 2 || &bytes[..NPY_MAGIC.len()] != NPY_MAGIC {
        return Err("not an .npy file (bad magic, expected \\x93NUMPY)".into());
    }
    let (major, minor) = (bytes[6], bytes[7]);
    let (len_size, utf8) = match major {
        1 => (2, false),
        2 => (4, false),
        3 => (4, true),
        _ => {
            return Err(format!(
                "unsupported .npy format version {major}.{minor} (known: 1.0, 2.0, 3.0)"
            ))
        }
    };
    let start = 8 + len_size;
    if bytes.len() < start {
        return Err("truncated: the header length is missing".into());
    }
    let header_len = if len_size == 2 {
        u16::from_le_bytes([bytes[8], bytes[9]]) as usize
    } else {
        u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize
    };
    let data_start = start
        .checked_add(header_len)
        .filter(|&e| e <= bytes.len())
        .ok_or_else(|| {
            format!(
                "truncated: header of {header_len} bytes, file has {} after the preamble",
                bytes.len() - start
            )
        })?;
    let header = &bytes[start..data_start];
    let text = if utf8 {
        std::str::from_utf8(header).map_err(|_| "header is not UTF-8".to_string())?
    } else {
        if !header.is_ascii() {
            return Err("header is not ASCII".into());
        }
        std::str::from_utf8(header).expect("ASCII is UTF-8")
    };
    let dict = parse_npy_dict(text)?;
    let get = |k: &str| dict.iter().find(|(key, _)| key == k).map(|(_, v)| v);
    if let Some((k, _)) = dict
        .iter()
        .find(|(k, _)| !["descr", "fortran_order", "shape"].contains(&k.as_str()))
    {
        return Err(format!("header has an unknown key {k:?}"));
    }
    let descr = match get("descr") {
        Some(PyValue::Str(s)) => s.as_str(),
        Some(_) => return Err("header: 'descr' is not a string".into()),
        None => return Err("header has no 'descr'".into()),
    };
    match get("fortran_order") {
        Some(PyValue::Bool(false)) => {}
        Some(PyValue::Bool(true)) => return Err("Fortran-order arrays are not supported (write C order)".into()),
        Some(_) => return Err("header: 'fortran_order' is not a bool".into()),
        None => return Err("header has no 'fortran_order'".into()),
    }
    let shape = match get("shape") {
        Some(PyValue::Tuple(s)) => s.clone(),
        Some(_) => return Err("header: 'shape' is not a tuple".into()),
        None => return Err("header has no 'shape'".into()),
    };
    let item = match descr {
        "<f4" | ">f4" => 4,
        "|u1" | "<u1" | ">u1" | "=u1" | "u1" => 1,
        d => return Err(format!("unsupported dtype {d:?} (known: <f4, |u1)")),
    };
    let count = npy_count(&shape).ok_or_else(|| format!("shape {shape:?} overflows"))?;
    let body = &bytes[data_start..];
    let need = count
        .checked_mul(item)
        .ok_or_else(|| format!("shape {shape:?} overflows"))?;
    if body.len() != need {
        return Err(format!(
            "{}: shape {shape:?} of {descr} needs {need} data bytes, file has {}",
            if body.len() < need {
                "truncated"
            } else {
                "size mismatch"
            },
            body.len()
        ));
    }
    let data = if item == 1 {
        NpyData::U8(body.to_vec())
    } else {
        let big = descr.starts_with('>');
        NpyData::F32(
            body.chunks_exact(4)
                .map(|c| {
                    let b = [c[0], c[1], c[2], c[3]];
                    if big {
                        f32::from_be_bytes(b)
                    } else {
                        f32::from_le_bytes(b)
                    }
                })
                .collect(),
        )
    };
    Ok(Npy { shape, data })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("specfuse-proto-files-{}", std::process::id()));
        fs::create_dir_all(&d).unwrap();
        d.join(name)
    }

    #[test]
    fn pgm16_bytes_are_big_endian_netpbm() {
        let b = encode_pgm(2, 1, 1023, &[0x0102, 1023]);
        assert_eq!(b, b"P5\n2 1\n1023\n\x01\x02\x03\xff");
        let p = decode_pgm(&b).unwrap();
        assert_eq!(p.data, vec![0x0102, 1023]);
    }

    #[test]
    fn pgm_with_comments_and_truncation() {
        let p = decode_pgm(b"P5 # c\n# more\n2 2 255\n\x01\x02\x03\x04").unwrap();
        assert_eq!((p.width, p.height, p.data.clone()), (2, 2, vec![1, 2, 3, 4]));
        assert!(decode_pgm(b"P5\n2 2\n1023\n\x00\x01")
            .unwrap_err()
            .contains("truncated"));
        assert!(decode_pgm(b"P2\n1 1\n255\n1").is_err());
        assert!(decode_pgm(b"P5\n1 1\n1023\n\x04\x00").unwrap_err().contains("exceeds"));
    }

    #[test]
    fn pfm_rows_are_bottom_to_top() {
        // 1x2 image: top = 1.0, bottom = 2.0; file must store bottom row first.
        let b = encode_pfm(1, 2, 1, &[1.0, 2.0]);
        let hdr = b"Pf\n1 2\n-1\n";
        assert_eq!(&b[..hdr.len()], hdr);
        assert_eq!(&b[hdr.len()..hdr.len() + 4], &2.0f32.to_le_bytes());
        assert_eq!(decode_pfm(&b).unwrap().data, vec![1.0, 2.0]);
    }

    #[test]
    fn pfm_three_channels_roundtrip_and_big_endian() {
        let d: Vec<f32> = (0..12).map(|v| v as f32 * 0.5).collect();
        let p = decode_pfm(&encode_pfm(2, 2, 3, &d)).unwrap();
        assert_eq!(p.data, d);
        let mut be = b"Pf\n1 1\n1.0\n".to_vec();
        be.extend_from_slice(&3.5f32.to_be_bytes());
        assert_eq!(decode_pfm(&be).unwrap().data, vec![3.5]);
    }

    #[test]
    fn envi_roundtrip_and_header_fields() {
        let hdr = tmp("cube.hdr");
        let h = EnviHeader {
            samples: 3,
            lines: 2,
            bands: 2,
            wavelength: vec![500.0, 600.5],
            fwhm: vec![10.0, 12.0],
            description: "test".into(),
            band_names: vec![],
        };
        let d: Vec<f32> = (0..12).map(|v| v as f32).collect();
        write_envi(&hdr, &h, &d).unwrap();
        let text = fs::read_to_string(&hdr).unwrap();
        assert!(text.contains("wavelength units = Nanometers"));
        assert!(text.contains("interleave = bsq"));
        let (h2, d2) = read_envi(&hdr).unwrap();
        assert_eq!(h2, h);
        assert_eq!(d2, d);
        assert_eq!(fs::metadata(envi_data_path(&hdr)).unwrap().len(), 48);
        // A header named with two extensions: its data file is `cube.img.raw`, found again.
        let twice = tmp("twice.img.hdr");
        let d3: Vec<f32> = d.iter().map(|v| v + 0.5).collect();
        write_envi(&twice, &h, &d3).unwrap();
        assert_eq!(read_envi(&twice).unwrap().1, d3);
    }

    #[test]
    fn envi_errors_name_the_file() {
        let hdr = tmp("bad.hdr");
        fs::write(
            &hdr,
            "ENVI\nsamples = 2\nlines = 2\nbands = 1\ndata type = 4\ninterleave = bsq\n",
        )
        .unwrap();
        fs::write(envi_data_path(&hdr), [0u8; 7]).unwrap();
        let e = read_envi(&hdr).unwrap_err().to_string();
        assert!(e.contains("bad.raw") && e.contains("truncated"), "{e}");
        fs::write(&hdr, "ENVI\nsamples = x\n").unwrap();
        assert!(read_envi(&hdr).unwrap_err().to_string().contains("\"samples\""));
    }

    /// A camera's cube: u16 big-endian, BIL, after a 5-byte header offset, in a data file
    /// named like the header without `.hdr`, with an ignore value, a reflectance scale
    /// factor and wavelengths in micrometres; and the same samples as f64 BIP, little-endian,
    /// in a `.img` file. Both read back as the BSQ reflectance they encode.
    #[test]
    fn envi_camera_layouts_read_back_as_bsq_reflectance() {
        let (samples, lines, bands) = (3usize, 2usize, 4usize);
        // Sample value of (band, line, sample): distinct, and 65535 at one place (ignored).
        let value = |b: usize, l: usize, s: usize| -> u16 {
            if (b, l, s) == (2, 1, 0) {
                65535
            } else {
                (1000 * b + 100 * l + 10 * s + 7) as u16
            }
        };
        let mut bil = vec![0xAAu8; 5];
        for l in 0..lines {
            for b in 0..bands {
                for s in 0..samples {
                    bil.extend_from_slice(&value(b, l, s).to_be_bytes());
                }
            }
        }
        let hdr = tmp("camera.img.hdr");
        fs::write(tmp("camera.img"), &bil).unwrap();
        fs::write(
            &hdr,
            "ENVI\nsamples = 3\nlines = 2\nbands = 4\nheader offset = 5\ndata type = 12\n\
             interleave = BIL\nbyte order = 1\ndata ignore value = 65535\nreflectance scale factor = 10000\n\
             wavelength units = Micrometers\nwavelength = {0.45, 0.55,\n 0.65, 0.75}\n",
        )
        .unwrap();
        let (h, d) = read_envi(&hdr).unwrap();
        assert_eq!((h.samples, h.lines, h.bands), (samples, lines, bands));
        assert_eq!(h.wavelength, vec![450.0, 550.0, 650.0, 750.0]);
        let plane = samples * lines;
        for b in 0..bands {
            for l in 0..lines {
                for s in 0..samples {
                    let v = d[b * plane + l * samples + s];
                    if (b, l, s) == (2, 1, 0) {
                        assert!(v.is_nan(), "ignored sample read as {v}");
                    } else {
                        assert_eq!(v, (value(b, l, s) as f64 / 10000.0) as f32, "({b}, {l}, {s})");
                    }
                }
            }
        }
        let mut bip = Vec::new();
        for l in 0..lines {
            for s in 0..samples {
                for b in 0..bands {
                    bip.extend_from_slice(&(value(b, l, s) as f64).to_le_bytes());
                }
            }
        }
        let hdr2 = tmp("camera_bip.hdr");
        fs::write(tmp("camera_bip.img"), &bip).unwrap();
        fs::write(
            &hdr2,
            "ENVI\nsamples = 3\nlines = 2\nbands = 4\ndata type = 5\ninterleave = bip\nbyte order = 0\n",
        )
        .unwrap();
        let (_, d2) = read_envi(&hdr2).unwrap();
        for b in 0..bands {
            for l in 0..lines {
                for s in 0..samples {
                    assert_eq!(d2[b * plane + l * samples + s], value(b, l, s) as f32);
                }
            }
        }
        // Unsupported and missing pieces are errors that name the field or the files.
        fs::write(&hdr2, "ENVI\nsamples = 3\nlines = 2\nbands = 4\ndata type = 6\n").unwrap();
        let e = read_envi(&hdr2).unwrap_err().to_string();
        assert!(e.contains("camera_bip.hdr") && e.contains("data type = 6"), "{e}");
        let lone = tmp("lone.hdr");
        fs::write(&lone, "ENVI\nsamples = 1\nlines = 1\nbands = 1\ndata type = 4\n").unwrap();
        let e = read_envi(&lone).unwrap_err().to_string();
        assert!(e.contains("no data file") && e.contains("lone.raw"), "{e}");
    }

    /// `{'descr': '<f4', 'fortran_order': False, 'shape': (2,), }` is 57 characters; the
    /// preamble 10 + 57 + '\n' rounds up to 128, so 60 spaces, header length 118 (0x76).
    #[test]
    fn npy_golden_bytes_1d_f32() {
        let mut want = b"\x93NUMPY\x01\x00\x76\x00".to_vec();
        want.extend_from_slice(b"{'descr': '<f4', 'fortran_order': False, 'shape': (2,), }");
        want.extend_from_slice(&[b' '; 60]);
        want.push(b'\n');
        want.extend_from_slice(&[0x00, 0x00, 0x80, 0x3f, 0x00, 0x00, 0x00, 0x40]); // 1.0, 2.0
        assert_eq!(want.len(), 128 + 8);
        assert_eq!(encode_npy_f32(&[2], &[1.0, 2.0]), want);
        let a = decode_npy(&want).unwrap();
        assert_eq!(a.shape, vec![2]);
        assert_eq!(a.data, NpyData::F32(vec![1.0, 2.0]));
    }

    /// `{'descr': '|u1', 'fortran_order': False, 'shape': (2, 3), }` is 59 characters: 58
    /// spaces to 128 bytes.
    #[test]
    fn npy_golden_bytes_2d_u8() {
        let mut want = b"\x93NUMPY\x01\x00\x76\x00".to_vec();
        want.extend_from_slice(b"{'descr': '|u1', 'fortran_order': False, 'shape': (2, 3), }");
        want.extend_from_slice(&[b' '; 58]);
        want.push(b'\n');
        want.extend_from_slice(&[1, 2, 3, 4, 5, 6]);
        assert_eq!(encode_npy_u8(&[2, 3], &[1, 2, 3, 4, 5, 6]), want);
        let a = decode_npy(&want).unwrap();
        assert_eq!(
            (a.shape.clone(), a.as_u8().unwrap()),
            (vec![2, 3], &[1u8, 2, 3, 4, 5, 6][..])
        );
    }

    #[test]
    fn npy_roundtrip_shapes_and_files() {
        for shape in [vec![], vec![0], vec![5], vec![2, 1, 3, 4], vec![1, 1, 1, 1, 7]] {
            let n: usize = shape.iter().product();
            let f: Vec<f32> = (0..n).map(|i| i as f32 * 0.25 - 1.0).collect();
            let u: Vec<u8> = (0..n).map(|i| (i * 37) as u8).collect();
            for (bytes, item) in [(encode_npy_f32(&shape, &f), 4), (encode_npy_u8(&shape, &u), 1)] {
                let preamble = bytes.len() - item * n;
                assert_eq!(preamble % 64, 0, "shape {shape:?}");
                assert_eq!(bytes[preamble - 1], b'\n');
            }
            assert_eq!(
                decode_npy(&encode_npy_f32(&shape, &f)).unwrap(),
                Npy {
                    shape: shape.clone(),
                    data: NpyData::F32(f)
                }
            );
            assert_eq!(
                decode_npy(&encode_npy_u8(&shape, &u)).unwrap(),
                Npy {
                    shape,
                    data: NpyData::U8(u)
                }
            );
        }
        let p = tmp("a.npy");
        write_npy_f32(&p, &[2, 2], &[1.0, f32::NAN, -0.0, 3.5]).unwrap();
        let a = read_npy(&p).unwrap();
        let v = a.as_f32().unwrap();
        assert!(v[1].is_nan() && v[0] == 1.0 && v[3] == 3.5 && v[2].is_sign_negative());
        let e = write_npy_u8(&p, &[3], &[1, 2]).unwrap_err().to_string();
        assert!(e.contains("a.npy") && e.contains("3 elements"), "{e}");
        // A header numpy 2.x might write: version 2.0, extra spaces, big-endian floats.
        let dict = b"{ 'shape' : ( 1 , ) , 'descr':'>f4','fortran_order':False}";
        let mut v2 = b"\x93NUMPY\x02\x00".to_vec();
        v2.extend_from_slice(&(dict.len() as u32 + 1).to_le_bytes());
        v2.extend_from_slice(dict);
        v2.push(b'\n');
        v2.extend_from_slice(&2.5f32.to_be_bytes());
        assert_eq!(decode_npy(&v2).unwrap().data, NpyData::F32(vec![2.5]));
    }

    #[test]
    fn npy_rejects_bad_files_without_panicking() {
        let good = encode_npy_f32(&[2, 3], &[0.5; 6]);
        for cut in 0..good.len() {
            assert!(decode_npy(&good[..cut]).is_err(), "truncated at {cut} must fail");
        }
        let mut extra = good.clone();
        extra.push(0);
        assert!(decode_npy(&extra).unwrap_err().contains("size mismatch"));
        let with_header = |h: &str| {
            let mut b = b"\x93NUMPY\x01\x00".to_vec();
            b.extend_from_slice(&(h.len() as u16).to_le_bytes());
            b.extend_from_slice(h.as_bytes());
            b.extend_from_slice(&[0u8; 8]);
            b
        };
        let err = |h: &str| decode_npy(&with_header(h)).unwrap_err();
        assert!(err("{'descr': '<f4', 'fortran_order': True, 'shape': (2,), }\n").contains("Fortran"));
        assert!(err("{'descr': '<f8', 'fortran_order': False, 'shape': (1,), }\n").contains("dtype"));
        assert!(err("{'descr': '<f4', 'fortran_order': False, 'shape': (3,), }\n").contains("truncated"));
        assert!(err("{'descr': '<f4', 'fortran_order': False}\n").contains("shape"));
        assert!(err("{'descr': '<f4', 'fortran_order': False, 'shape': (2,), 'x': 1}\n").contains("unsupported value"));
        assert!(err("{'descr': '<f4', 'fortran_order': False, 'shape': (-2,), }\n").contains("dimension"));
        assert!(err("{'descr': '<f4', 'fortran_order': False, 'shape': (2,) ").contains("expected"));
        assert!(err("['descr']\n").contains("dict"));
        let mut bad = good.clone();
        bad[1] = b'X';
        assert!(decode_npy(&bad).unwrap_err().contains("magic"));
        let mut v9 = good.clone();
        v9[6] = 9;
        assert!(decode_npy(&v9).unwrap_err().contains("version"));
        let huge =
            with_header("{'descr': '<f4', 'fortran_order': False, 'shape': (4294967296, 4294967296, 4294967296), }");
        assert!(decode_npy(&huge).unwrap_err().contains("overflows"));
        let p = tmp("bad.npy");
        fs::write(&p, &good[..20]).unwrap();
        assert!(read_npy(&p).unwrap_err().to_string().contains("bad.npy"));
    }
}
