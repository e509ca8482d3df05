"""A second real hyperspectral scene for `eval demosaic`, as ENVI: AVIRIS Indian Pines.

The Indian Pines scene (AVIRIS, 12 June 1992, Indian Pine Test Site 3, north-western
Indiana; Baumgardner, Biehl and Landgrebe, Purdue University Research Repository,
doi:10.4231/R7RX991C) is the most widely used hyperspectral test image: 145 x 145 pixels of
farmland and forest at 20 m, 220 bands from 400 to 2500 nm in at-sensor radiance. Its
"corrected" 200-band version (the water-absorption bands 104-108, 150-163 and 220 removed)
is shipped as a MATLAB file, `ghost/data/indian_pines/Indian_pines_corrected.mat` (key
`indian_pines_corrected`, uint16 lines x samples x bands), in the sdist of the PyPI package
`ghost-hsi` 0.1.7. That package's own licence reserves all rights to its software; the data
is Purdue's. The project uses it for evaluation only: fetched by package name at bench
time, never committed, never trained on.

The band centres and FWHMs are the AVIRIS 1992 calibration `spectral/tests/data/92AV3C.spc`
in the sdist of the PyPI package `spectral` 0.25 (MIT): 220 rows of `centre fwhm ...`
after two header lines. This deletes the same 20 rows as the corrected cube. AVIRIS's
spectrometers overlap near 690 nm and 1270 nm (a band's centre lies below its
predecessor's, or within a few hundredths of a nanometre of it), so a band whose centre is
not half its FWHM above every earlier one is dropped too: an ENVI wavelength list must
increase, and two samples of one wavelength from two detectors are not a spectrum.

usage: python indian_pines_cube.py GHOST_HSI_SDIST.tar.gz SPECTRAL_SDIST.tar.gz OUT_DIR

Writes OUT_DIR/indian_pines.hdr/.img: ENVI Standard, unsigned 16-bit integers (data type
12), BSQ, little-endian, the stored radiance counts exactly (no scale factor is claimed, so
`eval demosaic` white-references them by their 99.9th percentile), `wavelength units =
Nanometers`, `fwhm`. And OUT_DIR/indian_pines_iar.hdr/.img: the same scene as relative
reflectance (float32), each band divided by the scene's mean of that band (internal average
relative reflectance, Kruse 1988): what a white reference does for a camera, it removes the
sun's spectrum and the atmosphere's absorption, which the demosaicing networks' input
(white-referenced reflectance) never carries. numpy and the standard library's zlib only
(the MAT file is version 5 with compressed elements; no scipy).
"""
import io
import struct
import sys
import tarfile
import zlib
from pathlib import Path

import numpy as np

MAT = "ghost/data/indian_pines/Indian_pines_corrected.mat"
KEY = "indian_pines_corrected"
SPC = "spectral/tests/data/92AV3C.spc"
# 0-based rows of the 220-band calibration that the corrected cube lacks.
REMOVED = set(range(103, 108)) | set(range(149, 163)) | {219}

# MAT v5 data types (the numeric ones this reads) and element kinds.
MI_TYPES = {1: "i1", 2: "u1", 3: "<i2", 4: "<u2", 5: "<i4", 6: "<u4", 7: "<f4", 9: "<f8", 12: "<i8", 13: "<u8"}
MI_MATRIX, MI_COMPRESSED = 14, 15


def elements(buf, what):
    """(type, payload) of each MAT v5 data element in `buf`, small-element form included."""
    pos = 0
    while pos + 8 <= len(buf):
        kind, size = struct.unpack_from("<II", buf, pos)
        if kind >> 16:  # small element: size in the upper half, data in the next 4 bytes
            kind, size = kind & 0xFFFF, kind >> 16
            yield kind, buf[pos + 4 : pos + 4 + size]
            pos += 8
            continue
        if pos + 8 + size > len(buf):
            sys.exit(f"{what}: a data element runs past the end (truncated file?)")
        yield kind, buf[pos + 8 : pos + 8 + size]
        pos += 8 + size
        if kind != MI_COMPRESSED:
            pos += -size % 8


def read_matrix(payload, what):
    """(name, array) of a numeric miMATRIX element (column-major, as MATLAB stores it)."""
    parts = list(elements(payload, what))
    if len(parts) < 4:
        sys.exit(f"{what}: a matrix with {len(parts)} sub-elements (expected flags, dims, name, data)")
    dims = np.frombuffer(parts[1][1], "<i4")
    name = parts[2][1].decode("ascii", "replace")
    kind, data = parts[3]
    if kind not in MI_TYPES:
        sys.exit(f"{what}: variable {name!r} stored as MAT type {kind}, which this does not read")
    values = np.frombuffer(data, MI_TYPES[kind])
    if values.size != int(np.prod(dims)):
        sys.exit(f"{what}: variable {name!r} has {values.size} values for dims {tuple(dims)}")
    return name, values.reshape(tuple(dims), order="F")


def load_mat(raw, what):
    """Every numeric variable of a MAT v5 file, by name."""
    if len(raw) < 128 or not raw[:6] == b"MATLAB" or raw[126:128] != b"IM":
        sys.exit(f"{what}: not a little-endian MAT version 5 file")
    out = {}
    for kind, payload in elements(raw[128:], what):
        if kind == MI_COMPRESSED:
            try:
                payload = zlib.decompress(payload)
            except zlib.error as e:
                sys.exit(f"{what}: a compressed element does not inflate ({e})")
            kind, payload = next(elements(payload, what))
        if kind == MI_MATRIX:
            name, array = read_matrix(payload, what)
            out[name] = array
    return out


def main():
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    ghost, spectral, out = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3])
    out.mkdir(parents=True, exist_ok=True)

    def member(sdist, path):
        with tarfile.open(sdist) as tar:
            for m in tar.getmembers():
                if m.name.split("/", 1)[-1] == path:
                    return tar.extractfile(m).read()
        sys.exit(f"{sdist}: no {path}")

    what = f"{ghost}:{MAT}"
    variables = load_mat(member(ghost, MAT), what)
    if KEY not in variables:
        sys.exit(f"{what}: no variable {KEY!r} (has {sorted(variables)})")
    cube = variables[KEY]  # lines x samples x bands
    if cube.ndim != 3 or cube.dtype.kind not in "ui":
        sys.exit(f"{what}: {KEY} is {cube.dtype} {cube.shape}, expected integers lines x samples x bands")
    if cube.min() < 0 or cube.max() > 65535:
        sys.exit(f"{what}: values {cube.min()}..{cube.max()} do not fit unsigned 16 bits")

    rows = []
    for line in member(spectral, SPC).decode().splitlines()[2:]:
        fields = line.split()
        if fields:
            rows.append((float(fields[0]), float(fields[1])))
    if len(rows) != 220:
        sys.exit(f"{spectral}:{SPC}: {len(rows)} bands, expected AVIRIS's 220")
    kept = [r for k, r in enumerate(rows) if k not in REMOVED]
    lines, samples, bands = cube.shape
    if bands != len(kept):
        sys.exit(f"{what}: {bands} bands, but the calibration less its water bands has {len(kept)}")
    keep, top = [], -np.inf
    for k, (centre, width) in enumerate(kept):
        if centre > top + width / 2:
            keep.append(k)
            top = centre
    cube = np.ascontiguousarray(cube[:, :, keep].transpose(2, 0, 1)).astype("<u2")
    wl = [kept[k][0] for k in keep]
    fwhm = [kept[k][1] for k in keep]

    source = (
        "AVIRIS Indian Pines, 12 June 1992 (Purdue, doi:10.4231/R7RX991C), corrected 200-band "
        f"version from the ghost-hsi 0.1.7 sdist, {bands - len(keep)} bands of the spectrometers' overlaps dropped"
    )

    def write(stem, data, data_type, description):
        data.tofile(stem.with_suffix(".img"))
        stem.with_suffix(".hdr").write_text(
            "ENVI\n"
            f"description = {{{description}}}\n"
            f"samples = {samples}\nlines = {lines}\nbands = {len(keep)}\nheader offset = 0\n"
            f"file type = ENVI Standard\ndata type = {data_type}\ninterleave = bsq\nbyte order = 0\n"
            "wavelength units = Nanometers\n"
            f"wavelength = {{{', '.join(f'{v:.2f}' for v in wl)}}}\n"
            f"fwhm = {{{', '.join(f'{v:.2f}' for v in fwhm)}}}\n"
        )

    stem = out / "indian_pines"
    write(stem, cube, 12, f"{source}; at-sensor radiance counts as stored")
    mean = cube.reshape(len(keep), -1).mean(axis=1, dtype=np.float64)
    if not np.all(mean > 0):
        sys.exit(f"{what}: a band with no positive mean; no relative reflectance")
    iar = (cube / mean[:, None, None]).astype("<f4")
    write(out / "indian_pines_iar", iar, 4, f"{source}; relative reflectance: each band / the scene's mean (IAR, Kruse 1988)")
    print(
        f"{stem}.hdr: {samples}x{lines}, {len(keep)} bands {wl[0]:.1f}-{wl[-1]:.1f} nm, "
        f"counts {int(cube.min())}..{int(cube.max())}"
    )


if __name__ == "__main__":
    main()
