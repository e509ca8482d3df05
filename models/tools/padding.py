"""How a demosaicing CNN's input is padded to whole pattern periods, and where a frame's
error lies. numpy and onnxruntime only (the setup venv, .cache/venv), no torch.

    python models/tools/padding.py patches MODEL.onnx N DIR [DIR...]
        Validation patches of `hil-sim dataset --kind demosaic` folders (the last 10 % of
        each, every second one; all of a folder named with --all before it), cropped to
        P-1..P-4 pixels (P the patch side), padded back to P by each mode, run through the
        model: pooled PSNR of the last N rows and columns (where padding acts) and of the
        whole crop, per folder and mode. `phase` repeats the last whole N x N period (the
        edge's earlier padding), `edge` the last row and column (the edge's padding now).

    python models/tools/padding.py frame DIR METHOD [METHOD...]
        A frame written by `hil-sim mosaic` (DIR/ref_bands.hdr) and demosaicked by
        `specfuse-edge demosaic ... --out DIR/METHOD.hdr`: PSNR (peak = reference max) of
        the whole frame and 10 px in from its border, and the share of the squared error in
        the 8-pixel border.
"""

from __future__ import annotations

import os
import sys

import numpy as np


def psnr(mse: float, peak: float = 1.0) -> float:
    return 10 * np.log10(peak * peak / mse)


def phase_index(i: int, length: int, n: int) -> int:
    """The edge's earlier padding: the pixel of the same phase in the last whole period."""
    if i < length:
        return i
    periods = -(-(i + 1 - length) // n)
    return min(i - periods * n, length - 1)


def padded(x: np.ndarray, size: int, n: int, mode: str) -> np.ndarray:
    h, w = x.shape
    if mode == "phase":
        rows = [phase_index(i, h, n) for i in range(size)]
        cols = [phase_index(i, w, n) for i in range(size)]
        return x[np.ix_(rows, cols)]
    return np.pad(x, ((0, size - h), (0, size - w)), mode=mode)


def patches(model: str, n: int, dirs: list[str]) -> None:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    s = ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])
    if [i.name for i in s.get_inputs()] != ["mosaic"]:
        raise SystemExit(
            f"padding.py: {model} takes the edge's PPI (input ppi) beside the mosaic, which this tool does not "
            "compute; use a mosaic-only model (e.g. `git show 48924f9:models/demosaic_nir25/model.onnx`)"
        )
    modes = ["phase", "edge", "symmetric", "reflect", "constant"]
    print("| folder | padding | last rows/columns PSNR dB | crop PSNR dB |")
    print("|---|---|---:|---:|")
    take_all = False
    for d in dirs:
        if d == "--all":
            take_all = True
            continue
        mos = np.load(os.path.join(d, "mosaic.npy"), mmap_mode="r")
        cube = np.load(os.path.join(d, "cube.npy"), mmap_mode="r")
        count = mos.shape[0]
        val = range(count) if take_all else range(count - max(1, round(count * 0.1)), count, 2)
        side = mos.shape[-1]
        err = {m: [] for m in modes}
        for i in val:
            m = np.nan_to_num(np.asarray(mos[i], np.float32)).reshape(side, side)
            c = np.asarray(cube[i], np.float32)
            for crop in range(side - 4, side):
                x, t = m[:crop, :crop], c[:, :crop, :crop]
                strip = np.zeros((crop, crop), bool)
                strip[-n:] = True
                strip[:, -n:] = True
                for mode in modes:
                    inp = padded(x, side, n, mode)[None, None].astype(np.float32)
                    o = s.run(None, {"mosaic": inp})[0][0, :, :crop, :crop]
                    e = ((o - t) ** 2).mean(0)
                    err[mode].append((e[strip].mean(), e.mean()))
        for mode in modes:
            a = np.array(err[mode])
            print(f"| {os.path.basename(d)} | {mode} | {psnr(a[:, 0].mean()):.2f} | {psnr(a[:, 1].mean()):.2f} |")


def read_cube(hdr: str) -> np.ndarray:
    """An ENVI cube as (bands, lines, samples), read by Python's `spectral`."""
    import spectral

    return np.transpose(np.asarray(spectral.envi.open(hdr).load(), np.float32), (2, 0, 1))


def frame(d: str, methods: list[str]) -> None:
    ref = read_cube(os.path.join(d, "ref_bands.hdr"))
    peak = float(ref.max())
    border = np.zeros(ref.shape[1:], bool)
    border[:8] = border[-8:] = True
    border[:, :8] = border[:, -8:] = True
    print("| frame | method | PSNR dB | 10 px in, PSNR dB | error share in the 8-pixel border |")
    print("|---|---|---:|---:|---:|")
    for m in methods:
        e = ((read_cube(os.path.join(d, f"{m}.hdr")) - ref) ** 2).mean(0)
        inset = e[10:-10, 10:-10].mean()
        print(
            f"| {os.path.basename(os.path.normpath(d))} | {m} | {psnr(e.mean(), peak):.2f} | {psnr(inset, peak):.2f} "
            f"| {100 * e[border].sum() / e.sum():.0f} % |"
        )


def main() -> None:
    a = sys.argv[1:]
    if len(a) >= 4 and a[0] == "patches":
        patches(a[1], int(a[2]), a[3:])
    elif len(a) >= 3 and a[0] == "frame":
        frame(a[1], a[2:])
    else:
        raise SystemExit(__doc__)


if __name__ == "__main__":
    main()
