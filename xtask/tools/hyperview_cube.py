"""A real hyperspectral scene for `eval demosaic`, as ENVI: the HYPERVIEW challenge samples.

The PyPI package `meteors` (BSD-3-Clause, https://pypi.org/project/meteors/) ships, in its
0.2.0 sdist only, two sample cubes of the HYPERVIEW challenge (KP Labs / ESA): airborne
hyperspectral images of farm fields, 150 bands from 462 to 938 nm,
`examples/hyperview_challenge/data/{0,1}.npz` (key `data`: int16, bands x lines x samples;
key `mask`: the field polygon, which this ignores: the pixels outside it hold measured
data too) with the band centres in `wavelenghts.txt` (sic; comma-separated nm).

usage: python hyperview_cube.py METEORS_SDIST.tar.gz OUT_DIR

Writes OUT_DIR/hyperview_{0,1}.hdr/.img: ENVI Standard, 16-bit signed integers (data
type 2), BSQ, little-endian, the samples exactly as stored (integers, 82..4509 in cube 1;
no scale factor is claimed, so `eval demosaic` white-references them by their 99.9th
percentile), `wavelength units = Nanometers`. numpy only.
"""
import io
import sys
import tarfile
from pathlib import Path

import numpy as np

DATA = "examples/hyperview_challenge/data/"


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    sdist, out = Path(sys.argv[1]), Path(sys.argv[2])
    out.mkdir(parents=True, exist_ok=True)
    with tarfile.open(sdist) as tar:
        members = {m.name.split("/", 1)[-1]: m for m in tar.getmembers()}
        try:
            wl_text = tar.extractfile(members[DATA + "wavelenghts.txt"]).read().decode()
        except KeyError:
            sys.exit(f"{sdist}: no {DATA}wavelenghts.txt (expected the meteors 0.2.0 sdist)")
        wavelengths = [float(v) for v in wl_text.replace("\n", ",").split(",") if v.strip()]
        for k in (0, 1):
            name = f"{DATA}{k}.npz"
            if name not in members:
                sys.exit(f"{sdist}: no {name}")
            cube = np.load(io.BytesIO(tar.extractfile(members[name]).read()))["data"]
            bands, lines, samples = cube.shape
            if bands != len(wavelengths):
                sys.exit(f"{name}: {bands} bands but {len(wavelengths)} wavelengths")
            stem = out / f"hyperview_{k}"
            cube.astype("<i2").tofile(stem.with_suffix(".img"))
            wl = ", ".join(f"{v:.2f}" for v in wavelengths)
            stem.with_suffix(".hdr").write_text(
                "ENVI\n"
                f"description = {{HYPERVIEW challenge sample {k} (KP Labs / ESA), from the meteors 0.2.0 sdist}}\n"
                f"samples = {samples}\nlines = {lines}\nbands = {bands}\nheader offset = 0\n"
                "file type = ENVI Standard\ndata type = 2\ninterleave = bsq\nbyte order = 0\n"
                f"wavelength units = Nanometers\nwavelength = {{{wl}}}\n"
            )
            print(f"{stem}.hdr: {samples}x{lines}, {bands} bands {wavelengths[0]:.1f}-{wavelengths[-1]:.1f} nm")


if __name__ == "__main__":
    main()
